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
        "unstable": int(states.unstable.sum()), "overflow_steps": int(states.overflow.sum()), "impl": ws.impl,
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


def _number_or_str(v: str):
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def make_variant(spec: str, impl: str = "jax") -> Workspace:
    """A workspace for a variant: "max_contact_points=24,iterations=2,matmul_precision=highest" (SimConfig fields,
    the model's custom numerics or its opt fields), on ``impl`` unless the spec names one."""
    import dataclasses

    from findjax.sim.workspace import SimConfig

    defaults = {f.name: f.default for f in dataclasses.fields(SimConfig)}
    sim_kw, model_kv = {}, []
    for kv in filter(None, spec.split(",")):
        k, v = kv.split("=")
        if k not in defaults:
            model_kv.append((k, v))
        elif v == "None" or defaults[k] is None:
            sim_kw[k] = None if v == "None" else _number_or_str(v)
        else:
            sim_kw[k] = type(defaults[k])(v)
    sim_kw.setdefault("impl", impl)
    ws = Workspace(SimConfig(**sim_kw))
    m = ws.mj_model
    for k, v in model_kv:
        nid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, k)
        if nid >= 0:
            m.numeric_data[m.numeric_adr[nid]] = float(v)
        else:
            setattr(m.opt, k, type(getattr(m.opt, k))(float(v)))
    ws.model = ws.put_model()
    return ws


def pick_variant(res: dict) -> tuple[str, str]:
    """(label, overrides) of the fastest variant in a results file whose unstable count stays within the
    default's (at most 1.5x + 5 of the same size's default row); ("default", "") when none beats the default."""
    best, best_sps = ("default", ""), 0.0
    for k, r in res.items():
        if not k.startswith("variant_") or "env_steps_per_s" not in r:
            continue
        n = r["workspaces"]
        ref = next((v for kk, v in res.items() if kk.startswith("mjx_") and kk.endswith(f"_N{n}")), None)
        if not ref or "env_steps_per_s" not in ref:
            continue
        stable = r["unstable"] <= 1.5 * ref["unstable"] + 5
        if stable and r["env_steps_per_s"] > max(best_sps, 1.02 * ref["env_steps_per_s"]):
            best, best_sps = (k[len("variant_"):].rsplit("_N", 1)[0], r["overrides"]), r["env_steps_per_s"]
    print("picked", best, flush=True)
    return best


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", default="1024,4096,16384")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--out", default=os.path.join(os.environ.get("OUT", "."), "bench_sim.json"))
    p.add_argument("--no-native", action="store_true")
    p.add_argument("--variants", default="", help='e.g. "cp24:max_contact_points=24;it2:iterations=2"')
    p.add_argument("--variant-sizes", default="4096")
    p.add_argument("--impl", default="jax", help="the MJX implementation of the main rows and the variants")
    p.add_argument("--label", default="", help="a prefix for the result keys (several runs in one file)")
    p.add_argument("--pick-from", default="", help="a bench_sim JSON: time its fastest variant at --sizes instead")
    a = p.parse_args(argv)
    if a.pick_from:
        label, spec = pick_variant(json.load(open(a.pick_from)))  # the default's rows are in that file already
        a.variants, a.variant_sizes, a.sizes = (f"{label}:{spec}", a.sizes, "") if spec else ("", "", a.sizes)
    sizes = [int(s) for s in a.sizes.split(",") if s]
    vsizes = [int(s) for s in a.variant_sizes.split(",") if s]
    base = f"warp_max_workspaces={max(sizes + vsizes)}" if a.impl == "warp" else ""
    ws = make_variant(base, a.impl)
    m = ws.mj_model
    res = {"device": str(jax.devices()[0]), "jax": jax.__version__, "mujoco": mujoco.__version__, "impl": a.impl,
           "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "model": {"nq": m.nq, "nv": m.nv, "ngeom": m.ngeom, "timestep": m.opt.timestep,
                     "substeps": ws.n_substeps, "solver_iterations": m.opt.iterations,
                     "ls_iterations": m.opt.ls_iterations,
                     "warp_budgets": [ws.warp_contacts, ws.warp_njmax] if a.impl == "warp" else None}}

    def record(key, fn):
        try:
            res[key] = r = fn()
        except Exception as e:  # a failed row is reported, the others still run
            res[key] = r = {"error": repr(e)[:2000]}
        print(key, json.dumps(r), flush=True)
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)

    for n in sizes:
        record(f"{a.label}mjx_{a.impl}_N{n}", lambda: bench_mjx(ws, n, a.steps))
    for var in filter(None, a.variants.split(";")):
        label, spec = var.split(":")
        wv = make_variant(",".join(filter(None, [base, spec])), a.impl)
        for n in vsizes:
            record(f"{a.label}variant_{label}_N{n}", lambda: dict(bench_mjx(wv, n, a.steps), overrides=spec))
    if not a.no_native:
        record("native_cpu", lambda: bench_native(ws))
    print(json.dumps(res))


if __name__ == "__main__":
    main()
