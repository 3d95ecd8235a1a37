"""Where a control step of the workspace spends its GPU time: the demo rollout of ``bench_sim.py``, traced with
``jax.profiler``, each kernel's time attributed to the MJX stage (collision, constraint rows, solver, ...) or the
workspace's own work (IK, checks) whose HLO op it ran.

    XLA_FLAGS=--xla_gpu_enable_command_buffer= python benchmarks/profile_sim.py --sizes 4096,16384 --steps 20

XLA replays most kernels of a loop body as CUDA graphs, whose kernels the trace does not name: run with command
buffers off (the flag above) so that every kernel carries its HLO op. The stages are told apart by named scopes
that this script wraps around MJX's stage functions for the trace (MJX names only its top-level stages).
Output: one JSON (``--out``) with, per size, kernel milliseconds per category, their shares, and the traced and
untraced wall time of one call.
"""
from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import re
import tempfile
import time

import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np

# the innermost of these scopes in an op's name decides its category (order: inner stages first)
CATEGORIES = {
    "collision": "collision",
    "make_constraint": "constraint rows",
    "solve": "constraint solve",
    "factor_m": "mass matrix",
    "crb": "mass matrix",
    "kinematics": "kinematics",
    "com_pos": "kinematics",
    "transmission": "kinematics",
    "fwd_velocity": "velocity (rne, passive)",
    "fwd_actuation": "actuation + smooth acc",
    "fwd_acceleration": "actuation + smooth acc",
    "implicit": "integrate",
    "euler": "integrate",
    "findjax_ik": "IK (per control step)",
}


def _scope_mjx_stages():
    """Wrap MJX's position-stage functions in named scopes (they are looked up on their modules at call time)."""
    from mujoco.mjx._src import collision_driver, constraint, smooth

    def scoped(mod, name):
        fn = getattr(mod, name)

        def wrapper(*a, **k):
            with jax.named_scope(name):
                return fn(*a, **k)

        setattr(mod, name, wrapper)

    scoped(collision_driver, "collision")
    scoped(constraint, "make_constraint")
    for n in ("kinematics", "com_pos", "crb", "factor_m", "transmission"):
        scoped(smooth, n)


def op_scopes(hlo_text: str) -> dict:
    """HLO instruction name -> its op_name (the jax scope path) from a compiled module's text."""
    out = {}
    pat = re.compile(r'^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{[^}]*op_name="([^"]*)"')
    for line in hlo_text.splitlines():
        m = pat.match(line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def categorize(op_name: str) -> str:
    parts = op_name.split("/")
    for p in reversed(parts):
        for key, cat in CATEGORIES.items():
            if p == key or p.startswith(key + "("):
                return cat
    return "loop (sanitize, checks, select, scan)"


def kernel_times(trace_dir: str) -> dict:
    """hlo_op -> summed GPU kernel ns, from the newest xplane under ``trace_dir``."""
    from jax.profiler import ProfileData

    path = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))[-1]
    pd = ProfileData.from_file(path)
    per_line = collections.defaultdict(lambda: collections.Counter())
    for plane in pd.planes:
        for line in plane.lines:
            for ev in line.events:
                op = dict(ev.stats).get("hlo_op")
                if op:
                    per_line[(plane.name, line.name)][op] += ev.duration_ns
    gpu = {k: v for k, v in per_line.items() if "GPU" in k[0]}
    per_line = {k[1]: v for k, v in (gpu or per_line).items()}  # the host's ops only where no GPU ran (a CPU check)
    streams = [n for n in per_line if n.lower().startswith("stream")] or list(per_line)
    total = collections.Counter()
    for n in streams:
        total.update(per_line[n])
    return dict(total)


def profile_size(ws, n: int, steps: int) -> dict:
    from findjax.sim.rollout import fresh_states, make_rollout

    states = fresh_states(ws, n)
    rollout = make_rollout(ws, steps)
    t0 = time.perf_counter()
    compiled = rollout.lower(states, jnp.int32(0)).compile()
    compile_s = time.perf_counter() - t0
    scopes = op_scopes(compiled.as_text())
    for r in range(2):
        states, _ = compiled(states, jnp.int32(r * steps))
    jax.block_until_ready(states)
    times = []
    for r in range(3):
        t0 = time.perf_counter()
        states, _ = compiled(states, jnp.int32((r + 2) * steps))
        jax.block_until_ready(states)
        times.append(time.perf_counter() - t0)
    tdir = tempfile.mkdtemp(prefix="findjax_trace_")
    jax.profiler.start_trace(tdir)
    t0 = time.perf_counter()
    states, _ = compiled(states, jnp.int32(5 * steps))
    jax.block_until_ready(states)
    traced_s = time.perf_counter() - t0
    jax.profiler.stop_trace()
    kt = kernel_times(tdir)
    cats = collections.Counter()
    unknown = 0
    loop_ops = collections.Counter()
    for op, ns in kt.items():
        if op in scopes:
            cat = categorize(scopes[op])
            if cat.startswith("loop"):
                loop_ops[f"{op}: {scopes[op][-120:]}"] += ns
        else:
            cat = "(op not in module text)"
            loop_ops[f"{op}: ?"] += ns
            unknown += 1
        cats[cat] += ns
    total_ns = sum(cats.values())
    env_steps = n * steps
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        cost = {"flops_per_env_step": float(ca.get("flops", 0)) / env_steps,
                "bytes_accessed_per_env_step": float(ca.get("bytes accessed", 0)) / env_steps}
    except Exception as e:  # cost analysis is optional on some backends
        cost = {"error": repr(e)}
    return {
        "workspaces": n, "control_steps": steps, "compile_s": round(compile_s, 1),
        "run_s": [round(t, 4) for t in times], "env_steps_per_s": round(env_steps / float(np.median(times))),
        "traced_run_s": round(traced_s, 4), "kernel_ms_total": round(total_ns / 1e6, 2),
        "kernel_us_per_control_step": round(total_ns / 1e3 / steps, 1),
        "kernel_ms": {k: round(v / 1e6, 2) for k, v in cats.most_common()},
        "share": {k: round(v / max(total_ns, 1), 4) for k, v in cats.most_common()},
        "n_kernel_ops": len(kt), "ops_not_in_module_text": unknown,
        "top_loop_ops_ms": {k: round(v / 1e6, 3) for k, v in loop_ops.most_common(12)},
        "unstable": int(states.unstable.sum()), **cost,
    }


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", default="4096,16384")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--impl", default="jax")
    p.add_argument("--out", default=os.path.join(os.environ.get("OUT", "."), "profile_sim.json"))
    a = p.parse_args(argv)
    from findjax.sim.workspace import SimConfig, Workspace

    _scope_mjx_stages()
    ws = Workspace(SimConfig(impl=a.impl))
    res = {"device": str(jax.devices()[0]), "jax": jax.__version__, "impl": a.impl,
           "xla_flags": os.environ.get("XLA_FLAGS", "")}
    for n in [int(s) for s in a.sizes.split(",")]:
        try:
            res[f"N{n}"] = r = profile_size(ws, n, a.steps)
        except Exception as e:  # keep the other sizes
            res[f"N{n}"] = r = {"error": repr(e)}
        print(json.dumps(r), flush=True)
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
