"""One task's scripted expert on fresh layouts, in small batches: the CPU harness for diagnosing expert failures.

    python experiments/expert_task.py --task stack --batch 16 --repeats 6 --out stack.npz

Runs only the chosen task's plan (no ``lax.switch`` over the eight), so a batch of 16 compiles in about a minute
and then runs in about 10 s on 2 CPU cores; ``--repeats`` batches with fresh layouts reuse the compiled program.
Prints the oracle's success per batch and overall; ``--out`` keeps, per episode, the start and end scene states,
the verdict and the scene state and waypoint index at every control step (to see where a failure starts).
Batches above ~32 workspaces stalled XLA:CPU on this project's 2-core machines (jaxlib 0.10.2); use repeats.
"""
from __future__ import annotations

import argparse
import time

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.agent.evaluate import TASK_LAYOUTS
from findjax.agent.loop import TIME_LIMIT
from findjax.policy import scripted as S
from findjax.sim.layouts import sample_layout
from findjax.sim.workspace import Workspace
from findjax.tasks import NAMES


def make_run(ws: Workspace, task: int, n: int, cfg: S.ExpertConfig = S.ExpertConfig()):
    T = TIME_LIMIT[task]

    def act(st, z):
        w, h, tol, k = S.PLANS[task](cfg, z, st)
        return S.follow(cfg, st, w, h, tol, k, z)

    def run(key):
        lay = jax.vmap(lambda k: sample_layout(k, TASK_LAYOUTS[task]))(jax.random.split(key, n))
        sim = jax.vmap(ws.init)(lay)
        z0 = jax.vmap(ws.scene_state)(sim)
        st = jax.vmap(lambda z: S.expert_reset(task, z))(z0)

        def body(c, _):
            sim, st, ended = c
            z = jax.vmap(ws.scene_state)(sim)
            a, st2 = jax.vmap(act)(st, z)
            a = jnp.where(ended[:, None], sim.last_action, a)  # a finished episode holds its last action
            st2 = jax.tree.map(lambda x, y: jnp.where(ended.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), st, st2)
            sim = jax.vmap(ws.step)(sim, a)
            return (sim, st2, ended | st2.done), (st2.idx, z)

        (sim, st, _), (idx, zs) = jax.lax.scan(body, (sim, st, jnp.zeros(n, bool)), None, length=T)
        z1 = jax.vmap(ws.scene_state)(sim)
        return dict(z0=z0, z1=z1, success=J.judge(z0, z1, jnp.full(n, task, jnp.int32)),
                    feasible=F.feasibility(z0)[:, task], steps=st.t, idx=idx, z=zs)

    return jax.jit(run)


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--task", required=True, help="task name or id")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help=".npz with every episode's trajectory")
    a = p.parse_args(argv)
    task = NAMES.index(a.task) if a.task in NAMES else int(a.task)
    if not 0 <= task < len(NAMES):
        raise SystemExit(f"--task: one of {NAMES} or 0..7, got {a.task!r}")
    run = make_run(Workspace(), task, a.batch)
    outs = []
    for r in range(a.repeats):
        t0 = time.perf_counter()
        o = jax.device_get(run(jax.random.fold_in(jax.random.PRNGKey(a.seed), r)))
        f = np.asarray(o["feasible"])
        print(f"batch {r}: {np.asarray(o['success'])[f].mean():.3f} of {f.sum()} feasible "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)
        outs.append(o)
    cat = {k: np.concatenate([o[k] for o in outs], axis=1 if k in ("idx", "z") else 0) for k in outs[0]}
    f = cat["feasible"]
    print(f"{NAMES[task]}: {cat['success'][f].mean():.3f} over {f.sum()} feasible episodes")
    if a.out:
        np.savez_compressed(a.out, **cat)


if __name__ == "__main__":
    main()
