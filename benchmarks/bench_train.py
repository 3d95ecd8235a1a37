"""Training throughput with learning on beside the bare workspace, at several workspace counts, in one process.

    python benchmarks/bench_train.py --sizes 256,1024,4096,16384 --out bench_train.json          # the GPU table
    python benchmarks/bench_train.py --preset cpu --sizes 4 --chunk-steps 10 --chunks 2 --out /tmp/t.json   # CPU

Each size ``W``: the preset's training chunk (``findjax.train.fused``: the workspace step, the agentic loop, the
replay insert and the learner's update schedule) of one member at ``train.num_workspaces = W``, with the learner
updating from the first full batch on (``train.min_online = learner.batch_size``; no demonstrations, so every
row is online), timed over ``--chunks`` chunks after the one that compiles and fills the batch; and the bare
workspace (``benchmarks/bench_sim.py``'s scripted rollout, the same ``--chunk-steps`` control steps per call) at
the same ``W``. The ratio is training env-steps/s over bare env-steps/s. ``--set`` overrides apply to every size.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import findjax  # noqa: F401
import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_sim import bench_mjx  # noqa: E402

from findjax.train.config import parse_overrides  # noqa: E402
from findjax.train.run import (Trainer, empty_offline, fold_keys, member_keys, members_of,  # noqa: E402
                               resolve_run)
from findjax.sim.workspace import Workspace  # noqa: E402


def _overrides(base: dict, size: int, chunk_steps: int) -> dict:
    over = json.loads(json.dumps(base))
    train = over.setdefault("train", {})
    train["num_workspaces"] = size
    train["chunk_steps"] = chunk_steps
    over.setdefault("run", {}).update(demos_per_task=0, demos="", eval_rollouts=0, final_eval_rollouts=0)
    return over


def bench_train(preset: str, base: dict, size: int, chunk_steps: int, chunks: int) -> dict:
    """One member's training chunks at ``size`` workspaces: env-steps/s over ``chunks`` timed chunks."""
    res = resolve_run(preset, _overrides(base, size, chunk_steps))
    batch = res.train.learner.batch_size
    res = resolve_run(preset, _overrides(dict(base, train=dict(base.get("train", {}), min_online=batch)),
                                         size, chunk_steps))
    rows, hp, lp = members_of(res, None)
    tr = Trainer(res, 1)
    keys = member_keys(0, rows)
    state = tr.init(fold_keys(keys, 0), hp, lp, empty_offline(res.train, 1))
    t0 = time.perf_counter()
    state, m = tr.chunk(state, fold_keys(keys, 1), hp, lp)  # compiles; fills the first batch
    jax.block_until_ready(state)
    first_s = time.perf_counter() - t0
    warm_steps = -(-batch // size)  # vectorised steps before the learner's first update
    if warm_steps >= chunk_steps:
        raise SystemExit(f"size {size}: the learner starts after {warm_steps} vectorised steps (batch {batch}), "
                         f"not inside the first chunk of {chunk_steps}: raise --chunk-steps")
    times = []
    for c in range(chunks):
        t0 = time.perf_counter()
        state, m = tr.chunk(state, fold_keys(keys, 2 + c), hp, lp)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    dt = float(np.median(times))
    updates = int(np.asarray(state.updates).reshape(-1)[0])
    if not np.isfinite(np.asarray(jax.tree.leaves(state.learner.params)[0])).all():
        raise SystemExit(f"size {size}: the learner's parameters are not finite after {updates} update calls")
    return {"workspaces": size, "chunk_steps": chunk_steps, "first_chunk_s": round(first_s, 1),
            "run_s": [round(t, 4) for t in times], "env_steps_per_s": round(size * chunk_steps / dt),
            "update_calls": updates, "critic_updates_per_call": res.train.learner.utd, "batch_size": batch,
            "update_every": res.train.update_every}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="scale")
    p.add_argument("--sizes", default="256,1024,4096,16384")
    p.add_argument("--chunk-steps", type=int, default=50)
    p.add_argument("--chunks", type=int, default=3, help="timed chunks per size (after the compiling one)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--no-bare", action="store_true", help="skip the bare workspace")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    try:
        sizes = [int(s) for s in a.sizes.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--sizes: comma-separated workspace counts, got {a.sizes!r}")
    if not sizes or min(sizes) < 1 or a.chunks < 1 or a.chunk_steps < 1:
        raise SystemExit("--sizes, --chunks and --chunk-steps must be positive")
    base = parse_overrides(a.set)
    out = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "jax": jax.__version__,
           "preset": a.preset, "overrides": a.set, "rows": []}
    path = pathlib.Path(a.out)
    for n in sizes:
        row = {"workspaces": n, "train": bench_train(a.preset, base, n, a.chunk_steps, a.chunks)}
        if not a.no_bare:
            res = resolve_run(a.preset, _overrides(base, n, a.chunk_steps))
            row["bare"] = bench_mjx(Workspace(res.train.sim), n, a.chunk_steps, reps=a.chunks)
            row["ratio"] = round(row["train"]["env_steps_per_s"] / row["bare"]["env_steps_per_s"], 3)
        out["rows"].append(row)
        path.write_text(json.dumps(out, indent=1) + "\n")  # partial results survive a time limit
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
