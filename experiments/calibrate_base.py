"""Success rates of the scripted expert and of the default imperfect base policy on fresh layouts.

    python experiments/calibrate_base.py --episodes 1000 --out experiments/results/base_policy.json

Every task gets ``--episodes`` episodes from layouts where it is feasible (findjax.agent.evaluate), judged by
the exact oracle. Prints per-task rates and the mean; the JSON records the card, the counts and the config.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np

from findjax.agent.evaluate import make_evaluator, success_rates
from findjax.policy.base import Imperfection, make_base_policy
from findjax.sim.workspace import Workspace
from findjax.tasks import NAMES


def scaled(imp: Imperfection, s) -> Imperfection:
    """Every imperfection multiplied by ``s`` (early-release probabilities capped at 1). ``s`` may be a traced
    scalar, so one compiled evaluator serves a whole sweep."""
    s = jnp.asarray(s, jnp.float32)
    return imp._replace(bias_m=jnp.asarray(imp.bias_m, jnp.float32) * s,
                        jitter_m=jnp.asarray(imp.jitter_m, jnp.float32) * s,
                        early_release=jnp.minimum(1.0, jnp.asarray(imp.early_release, jnp.float32) * s),
                        noise_m=imp.noise_m * s)


def _json_imp(imp: Imperfection) -> dict:
    return {k: (np.asarray(v, np.float64).round(5).tolist() if not isinstance(v, (int, float)) else v) for k, v in imp._asdict().items()}


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=16, help="episodes per task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--which", default="expert,base")
    p.add_argument("--scales", default="1", help="base policy only: multiply every imperfection (offsets, jitter, "
                   "early-release probability, noise) by each of these, e.g. 0.5,1,1.5 (a calibration sweep)")
    p.add_argument("--expert-episodes", type=int, default=None, help="episodes per task for the expert "
                   "(default: --episodes)")
    p.add_argument("--repeats", type=int, default=1, help="run every compiled evaluator this many times on fresh "
                   "keys and pool the episodes (episodes per task = repeats x the batch; one compile)")
    p.add_argument("--expert-repeats", type=int, default=None, help="--repeats for the expert (default: --repeats)")
    p.add_argument("--out", default=os.path.join(os.environ.get("OUT", "."), "base_policy.json"))
    a = p.parse_args(argv)
    ws = Workspace()
    res = {"device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind, "jax": jax.__version__,
           "tasks": list(NAMES)}
    runs = []  # (name, episodes, evaluate(key) -> EvalResult, imperfection for the record, repeats)
    for which in a.which.split(","):
        if which == "expert":
            n = a.expert_episodes or a.episodes
            reset, act = make_base_policy(Imperfection.perfect())
            ev = jax.jit(make_evaluator(ws, reset, act, n))
            runs.append(("expert", n, ev, Imperfection.perfect(), a.expert_repeats or a.repeats))
        else:
            # one program for the whole sweep: the scale is an argument
            def ev_scaled(key, sc, n=a.episodes):
                reset, act = make_base_policy(scaled(Imperfection(), sc))
                return make_evaluator(ws, reset, act, n)(key)

            ev_s = jax.jit(ev_scaled)
            for sc in (float(x) for x in a.scales.split(",")):
                runs.append(("base" if sc == 1.0 else f"base_x{sc:g}", a.episodes,
                             lambda key, sc=sc: ev_s(key, sc), scaled(Imperfection(), sc), a.repeats))
    def record(which, episodes, outs, imp, repeats, dt, t_first):
        out = jax.tree.map(lambda *x: np.concatenate(x, axis=1), *outs)
        rate, mean = success_rates(out)
        res[which] = {"episodes_per_task": episodes * len(outs), "batches": len(outs), "batches_planned": repeats,
                      "per_task": [round(float(r), 4) for r in rate], "mean": round(mean, 4),
                      "feasible": np.asarray(out.feasible).sum(1).tolist(),
                      "mean_length": np.asarray(out.length).mean(1).round(1).tolist(),
                      "wall_s (compile + run)": round(dt, 1),
                      "wall_s first batch (compile + run)": round(t_first, 1), "imperfection": _json_imp(imp)}
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:  # after every batch, so a run cut short keeps every batch that finished
            json.dump(res, f, indent=1)

    for which, episodes, ev, imp, repeats in runs:
        t0 = time.perf_counter()
        outs = []
        for r in range(repeats):
            o = ev(jax.random.fold_in(jax.random.PRNGKey(a.seed), r))
            outs.append(jax.device_get(o))
            if r == 0:
                t_first = time.perf_counter() - t0
            record(which, episodes, outs, imp, repeats, time.perf_counter() - t0, t_first)
            if repeats > 1 and r + 1 < repeats:
                print(f"{which}: batch {r + 1}/{repeats}, mean so far {res[which]['mean']:.4f} "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)
        print(which, json.dumps(res[which]), flush=True)


if __name__ == "__main__":
    main()
