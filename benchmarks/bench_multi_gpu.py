"""Multi-device scaling of the fused training chunk (findjax.train.sharding): env-steps/s with learning on.

Weak scaling: a fixed number of workspaces per device (``--per-device``, default 2048) and a fixed learner batch per
device (``--batch-per-device``, default 256), on 1, 2, 4, 8 devices (every count in ``--devices`` that
``jax.devices()`` offers), each in the same process. So with D devices: W = D * per_device workspaces, a global
minibatch of D * batch_per_device rows, UTD critic updates per vectorised step as on one device (so critic updates
per transition fall as 1/D while each update sees D times the rows: gradient samples per transition are constant).

Measured per device count: one warm-up chunk (compile, and the replay filled past ``min_online`` = one global
batch), then ``--chunks`` timed chunks in which the learner updates at every step (checked: ``updated_fraction``).
env-steps/s = chunk_steps * W / seconds per chunk (median). Scaling efficiency(D) = sps(D) / (D * sps(1)).
Writes ``bench_multi_gpu.json`` (card name, platform, versions, every row) to ``--out`` (default $OUT or /tmp).

    python benchmarks/bench_multi_gpu.py                  # the GPUs of this host
    python benchmarks/bench_multi_gpu.py --quick          # CPU smoke run: 4 forced host devices, tiny sizes
                                                          # (a check that it runs, not a scaling result)
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="CPU smoke run: forced host devices, tiny sizes")
    ap.add_argument("--host-devices", type=int, default=4, help="--quick: number of forced CPU host devices")
    ap.add_argument("--devices", default="1,2,4,8", help="device counts to measure (those available are run)")
    ap.add_argument("--per-device", type=int, default=None, help="workspaces per device (default 2048; quick 2)")
    ap.add_argument("--batch-per-device", type=int, default=None, help="learner rows per device (256; quick 8)")
    ap.add_argument("--chunk-steps", type=int, default=None, help="vectorised steps per chunk (default 50; quick 6)")
    ap.add_argument("--chunks", type=int, default=None, help="timed chunks per device count (default 3; quick 1)")
    ap.add_argument("--utd", type=int, default=None, help="critic updates per vectorised step (default 20; quick 2)")
    ap.add_argument("--out", default=os.environ.get("OUT", "/tmp"))
    return ap.parse_args(argv)


ARGS = parse()
if ARGS.quick:  # before jax starts: CPU with forced host devices (keeps the user's other XLA flags)
    os.environ["JAX_PLATFORMS"] = "cpu"
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    os.environ["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={ARGS.host_devices}"])

import findjax  # noqa: E402,F401  (CPU XLA flag before jax starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from findjax.agent.loop import LoopParams  # noqa: E402
from findjax.rl.config import LearnerConfig, default_hparams, ee_pose_space  # noqa: E402
from findjax.sim.workspace import SimConfig, Workspace  # noqa: E402
from findjax.train import sharding as S  # noqa: E402
from findjax.train.fused import TrainConfig  # noqa: E402


def pick(value, full, quick):
    return value if value is not None else (quick if ARGS.quick else full)


PER_DEVICE = pick(ARGS.per_device, 2048, 2)
BATCH = pick(ARGS.batch_per_device, 256, 8)
STEPS = pick(ARGS.chunk_steps, 50, 6)
CHUNKS = pick(ARGS.chunks, 3, 1)
UTD = pick(ARGS.utd, 20, 2)
HIDDEN = (16, 16) if ARGS.quick else (256, 256)
NUM_Q = 2 if ARGS.quick else 10
CAP_PER_DEVICE = 64 if ARGS.quick else 200_000


def config(d: int) -> TrainConfig:
    w = PER_DEVICE * d
    space = ee_pose_space(pos_low=SimConfig().ee_low, pos_high=SimConfig().ee_high)
    learner = LearnerConfig(action_space=space, hidden=HIDDEN, num_q=NUM_Q, batch_size=BATCH * d, utd=UTD,
                            actor_every=UTD)
    # the learner starts once each device's slice holds one local batch: during the warm-up chunk
    min_online = max(BATCH * d, w)
    if min_online > w * (STEPS - 1):
        raise SystemExit(f"chunk of {STEPS} steps too short to fill {min_online} rows in the warm-up chunk")
    return TrainConfig(num_workspaces=w, chunk_steps=STEPS, min_online=min_online,
                       online_capacity=CAP_PER_DEVICE * d, learner=learner)


def measure(d: int, ws: Workspace) -> dict:
    cfg = config(d)
    mesh = S.make_mesh(jax.devices()[:d])
    init, chunk = S.make_sharded_train(cfg, mesh, ws)
    hp, lp = default_hparams(cfg.learner), LoopParams()
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    state = jax.jit(init)(key, hp, lp)
    step = jax.jit(chunk, donate_argnums=0)
    state, m = step(state, jax.random.fold_in(key, 1), hp, lp)
    jax.block_until_ready(state)
    warm_s = time.perf_counter() - t0
    times, updated = [], []
    for c in range(CHUNKS):
        tc = time.perf_counter()
        state, m = step(state, jax.random.fold_in(key, 2 + c), hp, lp)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - tc)
        updated.append(float(np.asarray(m["updated"]).mean()))
    med = statistics.median(times)
    h = S.to_host(state.online.size)
    return {
        "devices": d, "workspaces": cfg.num_workspaces, "workspaces_per_device": PER_DEVICE,
        "batch_global": cfg.learner.batch_size, "batch_per_device": BATCH, "utd": UTD, "chunk_steps": STEPS,
        "chunk_s": [round(t, 4) for t in times], "warmup_compile_s": round(warm_s, 1),
        "env_steps_per_s": round(STEPS * cfg.num_workspaces / med, 1),
        "critic_updates_per_s": round(STEPS * UTD * float(np.mean(updated)) / med, 1),
        "updated_fraction": float(np.mean(updated)), "online_rows": int(np.sum(h)),
        "learner_identical_on_devices": S.replicas_identical(state.learner),
    }


def main():
    wanted = [int(x) for x in ARGS.devices.split(",") if x.strip()]
    avail = jax.device_count()
    counts = [d for d in wanted if d <= avail]
    if 1 not in counts:
        raise SystemExit("the 1-device baseline is needed for the scaling efficiency")
    dev = jax.devices()[0]
    print(f"devices: {avail} x {dev.device_kind} ({dev.platform}); measuring {counts}", flush=True)
    ws = Workspace(SimConfig())
    rows = []
    for d in counts:
        r = measure(d, ws)
        rows.append(r)
        print(json.dumps(r), flush=True)
    base = rows[0]["env_steps_per_s"]
    for r in rows:
        r["scaling_efficiency"] = round(r["env_steps_per_s"] / (r["devices"] * base), 3)
    out = {
        "benchmark": "bench_multi_gpu", "quick": ARGS.quick, "card": dev.device_kind, "platform": dev.platform,
        "device_count": avail, "jax": jax.__version__, "python": sys.version.split()[0],
        "scaling": "weak: fixed workspaces and learner rows per device", "rows": rows,
        "note": ("CPU smoke run with forced host devices: not a scaling result" if ARGS.quick or dev.platform == "cpu"
                 else "env-steps/s with learning on at every step of the timed chunks"),
    }
    print("scaling efficiency: " + ", ".join(f"{r['devices']}: {r['scaling_efficiency']:.3f}" for r in rows))
    os.makedirs(ARGS.out, exist_ok=True)
    path = os.path.join(ARGS.out, "bench_multi_gpu.json")
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
