"""Where a control step of the workspace spends its GPU time: the demo rollout of ``bench_sim.py``, traced with
``jax.profiler``, each kernel's time attributed to the MJX stage (collision, constraint rows, solver, ...) or the
workspace's own work (IK, checks) whose HLO op it ran.

    XLA_FLAGS=--xla_gpu_enable_command_buffer= python benchmarks/profile_sim.py --sizes 4096,16384 --steps 20

XLA replays most kernels of a loop body as CUDA graphs, whose kernels the trace does not name: run with command
buffers off (the flag above) so that every kernel carries its HLO op. The stages are told apart by named scopes
that this script wraps around MJX's stage functions for the trace (MJX names only its top-level stages).
Under ``--impl warp`` MJX hands the physics to MuJoCo Warp's kernels, which run inside one XLA custom call and carry
no HLO op of their own: each is attributed by its kernel name to the MuJoCo Warp module that defines it
(collision, constraint, solver, smooth, forward, ...); XLA's own kernels (the IK, the loop's checks) still go by op.
Output: one JSON (``--out``) with, per size, kernel milliseconds per category, their shares, the largest kernels,
and the traced and untraced wall time of one call.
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


# MuJoCo Warp's modules -> the stage their kernels count under (``--impl warp``)
WARP_STAGES = {
    "collision": "collision", "broadphase": "collision", "ray": "collision",
    "constraint": "constraint rows",
    "solver": "constraint solve", "block_cholesky": "constraint solve",
    "smooth": "kinematics, mass matrix, rne", "support": "kinematics, mass matrix, rne",
    "passive": "velocity (rne, passive)",
    "forward": "actuation, acceleration, integrate",
    "sensor": "sensors", "sleep": "sleep / islands", "island": "sleep / islands",
}


def warp_kernel_modules() -> dict:
    """Function name -> MuJoCo Warp module (``solver``, ``collision_primitive``, ...) for every ``def`` in its
    sources: a Warp kernel's CUDA name starts with the name of the function (or kernel factory) it came from."""
    import importlib.util

    mjx = os.path.dirname(importlib.util.find_spec("mujoco.mjx").origin)  # no import of warp itself
    where = collections.defaultdict(set)
    for path in sorted(glob.glob(os.path.join(mjx, "third_party", "mujoco_warp", "_src", "*.py"))):
        mod = os.path.basename(path)[:-3]
        if mod.endswith("_test"):
            continue
        for name in re.findall(r"^\s*def\s+(\w+)\s*\(", open(path).read(), flags=re.M):
            where[name.strip("_")].add(mod)
    return {k: next(iter(m)) for k, m in where.items() if len(m) == 1 and len(k) >= 4}  # names of one module only


def warp_stage(kernel: str, modules: dict) -> str | None:
    """The stage of a Warp kernel from its CUDA name (``<function>_<hash>_cuda_kernel_forward``): the longest run of
    its underscore-separated words that names a function of exactly one MuJoCo Warp module; None if none does."""
    core = re.sub(r"(_[0-9a-f]{6,})?_cuda_kernel_(forward|backward)$", "", kernel)
    words = [w for w in core.split("_") if w]
    best = None
    for i in range(len(words)):
        for j in range(len(words), i, -1):
            cand = "_".join(words[i:j])
            if cand in modules and len(cand) > len(best or ""):
                best = cand
    if best is None:
        return None
    mod = modules[best]
    for key, stage in WARP_STAGES.items():
        if mod.startswith(key):
            return stage
    return f"other warp ({mod})"


def kernel_times(trace_dir: str) -> tuple[dict, dict]:
    """(hlo_op -> summed GPU kernel ns, kernel name -> ns of the kernels that carry no hlo_op or a custom call's) from the newest
    xplane under ``trace_dir``."""
    from jax.profiler import ProfileData

    path = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))[-1]
    pd = ProfileData.from_file(path)
    per_line = collections.defaultdict(lambda: collections.Counter())
    unnamed = collections.defaultdict(lambda: collections.Counter())
    for plane in pd.planes:
        for line in plane.lines:
            for ev in line.events:
                op = dict(ev.stats).get("hlo_op")
                if op:
                    per_line[(plane.name, line.name)][op] += ev.duration_ns
                if "GPU" in plane.name and (not op or "ffi_call" in op or "custom-call" in op):
                    # Warp's kernels run inside XLA's custom call and carry its op: keep their own names
                    unnamed[(plane.name, line.name)][ev.name] += ev.duration_ns
    gpu = {k: v for k, v in per_line.items() if "GPU" in k[0]}
    per_line = {k[1]: v for k, v in (gpu or per_line).items()}  # the host's ops only where no GPU ran (a CPU check)
    streams = [n for n in per_line if n.lower().startswith("stream")] or list(per_line)
    total = collections.Counter()
    for n in streams:
        total.update(per_line[n])
    kernels = collections.Counter()
    for (_, line), c in unnamed.items():
        if line.lower().startswith("stream"):
            kernels.update(c)
    return dict(total), dict(kernels)


def profile_size(ws, n: int, steps: int, warp_modules: dict | None = None) -> dict:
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
    kt, by_name = kernel_times(tdir)
    cats = collections.Counter()
    unknown = 0
    loop_ops = collections.Counter()
    top_warp = collections.Counter()
    if warp_modules is not None:
        for name, ns in by_name.items():
            stage = warp_stage(name, warp_modules) or "(warp kernel of no known module)"
            cats[stage] += ns
            top_warp[f"{stage}: {name[:100]}"] += ns
    for op, ns in kt.items():
        if warp_modules is not None and ("ffi_call" in op or "custom-call" in op):
            continue  # counted kernel by kernel above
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
        "top_warp_kernels_ms": {k: round(v / 1e6, 3) for k, v in top_warp.most_common(25)},
        "kernels_without_op": len(by_name),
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
    warp_modules = warp_kernel_modules() if a.impl == "warp" else None
    res = {"device": str(jax.devices()[0]), "jax": jax.__version__, "impl": a.impl,
           "xla_flags": os.environ.get("XLA_FLAGS", "")}
    for n in [int(s) for s in a.sizes.split(",")]:
        try:
            res[f"N{n}"] = r = profile_size(ws, n, a.steps, warp_modules)
        except Exception as e:  # keep the other sizes
            res[f"N{n}"] = r = {"error": repr(e)}
        print(json.dumps(r), flush=True)
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
