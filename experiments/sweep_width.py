"""What "the same run" means for a sweep: one member's trained parameters and episode records in programs of
different member counts, on the cpu preset (the README's numbers).

    python experiments/sweep_width.py --chunks 8 --json experiments/results/sweep_width_cpu.json

Runs, without independent evaluation (only the training program is compared): the study ``a`` (defaults) and
``b`` (``hparams.gate_on=0``) x 2 seeds in one program (4 members); the same with the variants in the other order
(4 members); each variant's 2 seeds alone (2 members); and variant ``a``'s first seed as a single run (1 member,
traced without vmap). For every pair of runs that hold a member of the same variant and seed: the largest absolute
difference of its learner parameters after the last chunk, its episode counts, and how many of its episode rows
(workspace, end step, task, oracle success, judge verdict, intervention, category, length) are in one run only.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import platform
import sys
import tempfile

import jax
import numpy as np

from findjax.io import runs
from findjax.train import run as R

GATE_OFF = {"hparams": {"gate_on": 0}}


def _rows(out: str, member: int) -> set[tuple]:
    ep = runs.load_episodes(out)
    sel = ep["member"] == member
    cols = [ep[k][sel] for k in runs.EPISODE_FIELDS if k != "member"]
    return {tuple(float(c[i]) for c in cols) for i in range(int(sel.sum()))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--chunks", type=int, default=8, help="chunks of 50 steps per run")
    p.add_argument("--json", default=None, help="write the comparison here")
    p.add_argument("--out", default=None, help="folder for the run folders (default: a temporary one)")
    a = p.parse_args(argv)
    over = [f"run.chunks={a.chunks}", "run.eval_rollouts=0", "run.eval_every=0", "run.checkpoint_every=0"]
    root = pathlib.Path(a.out or tempfile.mkdtemp(prefix="sweep_width_"))
    plans = {  # name: (variants, seeds)
        "ab_4": ({"a": {}, "b": GATE_OFF}, 2),
        "ba_4": ({"b": GATE_OFF, "a": {}}, 2),
        "a_2": ({"a": {}}, 2),
        "b_2": ({"b": GATE_OFF}, 2),
        "a_1": ({"a": {}}, 1),
    }
    trainers: dict[int, R.Trainer] = {}
    got = {}
    for name, (variants, seeds) in plans.items():
        o = over + [f"run.seeds={seeds}"]
        res = R.resolve_run("cpu", o)
        n = len(variants) * seeds
        if n not in trainers:
            trainers[n] = R.Trainer(res, n)
        out = str(root / name)
        s = R.run("cpu", o, out=out, variants=variants, quiet=True, trainer=trainers[n])
        params = jax.device_get(s["state"].learner.params)
        got[name] = {"out": out, "members": s["members"], "params": params}
        print(f"{name}: {n} members, {s['chunks_done']} chunks", flush=True)

    def member(name, variant, seed):
        for m in got[name]["members"]:
            if m["variant"] == variant and m["seed_index"] == seed:
                return m["member"]
        return None

    pairs = [("ab_4", "ba_4"), ("ab_4", "a_2"), ("ab_4", "b_2"), ("ab_4", "a_1"), ("a_2", "a_1")]
    rows = []
    for x, y in pairs:
        for variant in ("a", "b"):
            for seed in (0, 1):
                i, j = member(x, variant, seed), member(y, variant, seed)
                if i is None or j is None:
                    continue
                leaves = zip(jax.tree.leaves(got[x]["params"]), jax.tree.leaves(got[y]["params"]))
                dmax = max(float(np.max(np.abs(np.asarray(u[i], np.float64) - np.asarray(v[j], np.float64))))
                           for u, v in leaves)
                ex, ey = _rows(got[x]["out"], i), _rows(got[y]["out"], j)
                rows.append({"runs": [x, y], "members_of_runs": [len(got[x]["members"]), len(got[y]["members"])],
                             "variant": variant, "seed_index": seed, "max_abs_param_diff": dmax,
                             "bit_identical_params": dmax == 0.0, "episodes": [len(ex), len(ey)],
                             "episode_rows_in_one_run_only": len(ex ^ ey)})
                print(json.dumps(rows[-1]), flush=True)
    result = {"command": "python experiments/sweep_width.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "device": str(jax.devices()[0]), "machine": platform.processor() or platform.machine(),
              "preset": "cpu", "overrides": over, "variants": {"a": {}, "b": GATE_OFF}, "chunks": a.chunks,
              "comparisons": rows}
    if a.json:
        pathlib.Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(a.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
