"""Workspace throughput: env-steps/s and physics steps/s of the MJX workspace at several batch sizes, and a
multi-threaded native MuJoCo rollout of the same scene on all CPU cores (the CPU baseline).

    python benchmarks/bench_sim.py --sizes 1024,4096,16384 --steps 50 --out results.json

Each size: one jitted call = ``steps`` control steps (20 ms each, 4 physics substeps of 5 ms) of every workspace
under the demo's waypoint policy (IK included), scanned; timed on the 3rd call (the 1st compiles). MuJoCo
Playground's PandaPickCube is timed by the anchor script in the same device command (see BENCHMARKS.md).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from findjax.sim.rollout import fresh_states, make_rollout
from findjax.sim.layouts import sample_layout
from findjax.sim.workspace import Workspace


def bench_mjx(ws: Workspace, n: int, steps: int, reps: int = 3) -> dict:
    states = fresh_states(ws, n)
    rollout = make_rollout(ws, steps)
    t0 = time.perf_counter()
    states, _ = rollout(states, jnp.int32(0))
    jax.block_until_ready(states)
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(reps):
        t0 = time.perf_counter()
        states, _ = rollout(states, jnp.int32((r + 1) * steps))
        jax.block_until_ready(states)
        times.append(time.perf_counter() - t0)
    dt = float(np.median(times))
    sps = n * steps / dt
    return {
        "workspaces": n, "control_steps": steps, "compile_s": round(compile_s, 1), "run_s": [round(t, 4) for t in times],
        "env_steps_per_s": round(sps), "physics_steps_per_s": round(sps * ws.n_substeps),
        "unstable": int(states.unstable.sum()),
    }


def bench_native(ws: Workspace, batch: int = 256, nstep: int = 200) -> dict:
    from mujoco import rollout

    m = ws.mj_model
    nth = os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(nth)]
    d = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    s0 = np.zeros((batch, mujoco.mj_stateSize(m, spec)))
    rng = np.random.default_rng(0)
    for b in range(batch):
        d.qpos[:] = ws.home_qpos
        d.qpos[9:] = np.asarray(sample_layout(jax.random.PRNGKey(b)))
        mujoco.mj_forward(m, d)
        mujoco.mj_getState(m, d, s0[b], spec)
    ctrl = np.tile(ws.home_ctrl, (batch, nstep, 1)) + rng.normal(0, 0.05, (batch, nstep, m.nu)) * (np.arange(m.nu) < 7)
    rollout.rollout(m, datas, s0[:8], ctrl[:8, :10])  # warm up the thread pool
    t0 = time.perf_counter()
    rollout.rollout(m, datas, s0, ctrl)
    dt = time.perf_counter() - t0
    return {"threads": nth, "batch": batch, "steps": nstep, "physics_steps_per_s": round(batch * nstep / dt),
            "env_steps_per_s_equiv": round(batch * nstep / dt / ws.n_substeps)}


def make_variant(spec: str) -> Workspace:
    """A workspace for a variant: "max_contact_points=24,iterations=2,matmul_precision=highest" (SimConfig fields,
    the model's custom numerics or its opt fields)."""
    import dataclasses

    from mujoco import mjx

    from findjax.sim.workspace import SimConfig

    defaults = {f.name: f.default for f in dataclasses.fields(SimConfig)}
    sim_kw, model_kv = {}, []
    for kv in filter(None, spec.split(",")):
        k, v = kv.split("=")
        if k not in defaults:
            model_kv.append((k, v))
        elif v == "None" or defaults[k] is None:
            sim_kw[k] = None if v == "None" else v
        else:
            sim_kw[k] = type(defaults[k])(v)
    ws = Workspace(SimConfig(**sim_kw))
    m = ws.mj_model
    for k, v in model_kv:
        nid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, k)
        if nid >= 0:
            m.numeric_data[m.numeric_adr[nid]] = float(v)
        else:
            setattr(m.opt, k, type(getattr(m.opt, k))(float(v)))
    ws.model = mjx.put_model(m, impl="jax")
    return ws


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", default="1024,4096,16384")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--out", default=os.path.join(os.environ.get("OUT", "."), "bench_sim.json"))
    p.add_argument("--no-native", action="store_true")
    p.add_argument("--variants", default="", help='e.g. "cp24:max_contact_points=24;it2:iterations=2"')
    p.add_argument("--variant-sizes", default="4096")
    a = p.parse_args(argv)
    ws = Workspace()
    m = ws.mj_model
    res = {"device": str(jax.devices()[0]), "jax": jax.__version__, "mujoco": mujoco.__version__,
           "model": {"nq": m.nq, "nv": m.nv, "ngeom": m.ngeom, "timestep": m.opt.timestep,
                     "substeps": ws.n_substeps, "solver_iterations": m.opt.iterations,
                     "ls_iterations": m.opt.ls_iterations}}
    for n in [int(s) for s in a.sizes.split(",")]:
        res[f"mjx_N{n}"] = r = bench_mjx(ws, n, a.steps)
        print(json.dumps(r), flush=True)
    for var in filter(None, a.variants.split(";")):
        label, spec = var.split(":")
        wv = make_variant(spec)
        for n in [int(s) for s in a.variant_sizes.split(",")]:
            res[f"variant_{label}_N{n}"] = r = dict(bench_mjx(wv, n, a.steps), overrides=spec)
            print(json.dumps(r), flush=True)
    if not a.no_native:
        res["native_cpu"] = r = bench_native(ws)
        print(json.dumps(r), flush=True)
    with open(a.out, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
