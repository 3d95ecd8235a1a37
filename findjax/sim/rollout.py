"""A short batched rollout of the workspace: throughput and a rendered clip (``findjax rollout``).

The arm visits a cycle of end-effector waypoints above the table (the same cycle in every workspace, shifted in
time), opening and closing the gripper, while every workspace keeps its own sampled layout. It measures the
jitted, scanned, vmapped step, then renders workspace 0 from the third-person and wrist cameras.
"""
from __future__ import annotations

import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from findjax.sim.layouts import sample_layout
from findjax.sim.workspace import DOWN_QUAT, SimConfig, Workspace

WAYPOINTS = np.array(
    [
        [0.45, 0.00, 0.30, 0.0],
        [0.42, 0.10, 0.12, 0.0],
        [0.42, 0.10, 0.12, 1.0],
        [0.55, -0.10, 0.25, 1.0],
        [0.45, -0.22, 0.15, 0.0],
        [0.50, 0.05, 0.35, 0.0],
    ],
    np.float32,
)


def waypoint_action(t: jax.Array, phase: jax.Array, hold_steps: int = 25) -> jax.Array:
    """The demo's 8-D action at control step ``t`` for a workspace whose cycle is shifted by ``phase``."""
    i = ((t + phase) // hold_steps) % len(WAYPOINTS)
    w = jnp.asarray(WAYPOINTS)[i]
    return jnp.concatenate([w[:3], jnp.asarray(DOWN_QUAT, jnp.float32), w[3:]])


def fresh_states(ws: Workspace, num_workspaces: int, seed: int = 0):
    """Batched workspaces with sampled layouts, built inside jit (so the rollout that follows compiles once)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), num_workspaces)
    return jax.jit(jax.vmap(lambda k: ws.init(sample_layout(k))))(keys)


def make_rollout(ws: Workspace, steps: int):
    """jitted (states, t0) -> (states, qpos of workspace 0 per step); vmapped over workspaces."""

    def rollout(states, t0):
        n = states.t.shape[0]
        phase = jnp.arange(n, dtype=jnp.int32) * 7

        def body(s, t):
            a = jax.vmap(waypoint_action, in_axes=(None, 0))(t, phase)
            s = jax.vmap(ws.step)(s, a)
            return s, s.data.qpos[0]

        return jax.lax.scan(body, states, t0 + jnp.arange(steps, dtype=jnp.int32))

    return jax.jit(rollout, donate_argnums=0)


def run(num_workspaces: int = 8, steps: int = 150, seed: int = 0, out: str = "runs/rollout", render: bool = True,
        fps: int = 25, impl: str = "jax") -> dict:
    ws = Workspace(SimConfig(impl=impl, warp_max_workspaces=max(1, num_workspaces)))
    states = fresh_states(ws, num_workspaces, seed)
    rollout = make_rollout(ws, steps)
    t0 = time.perf_counter()
    states, qpos0 = rollout(states, jnp.int32(0))
    jax.block_until_ready(states)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    states, qpos1 = rollout(states, jnp.int32(steps))
    jax.block_until_ready(states)
    run_s = time.perf_counter() - t0
    env_steps = num_workspaces * steps
    result = {
        "device": str(jax.devices()[0]),
        "impl": ws.impl,
        "num_workspaces": num_workspaces,
        "control_steps": steps,
        "ctrl_dt_s": ws.config.ctrl_dt,
        "physics_substeps": ws.n_substeps,
        "first_call_s (compile + run)": round(compile_s, 2),
        "env_steps_per_s": round(env_steps / run_s, 1),
        "physics_steps_per_s": round(env_steps * ws.n_substeps / run_s, 1),
        "realtime_factor": round(env_steps * ws.config.ctrl_dt / run_s, 2),
        "unstable_workspaces": int(states.unstable.sum()),
        "budget_overflow_steps": int(states.overflow.sum()),
    }
    outdir = pathlib.Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    if render:
        from findjax.sim import render as R  # lazy: OpenCV and OpenGL only when a picture is wanted

        traj = np.concatenate([np.asarray(qpos0), np.asarray(qpos1)])[:: max(1, round(1 / (fps * ws.config.ctrl_dt)))]
        frames = R.render_frames(ws, traj)
        clip = outdir / "rollout.mp4"
        R.write_video(clip, frames, fps=fps)
        R.write_pngs(outdir / "frames", frames[:: max(1, len(frames) // 4)])
        result["clip"] = str(clip)
    (outdir / "rollout.json").write_text(json.dumps(result, indent=1))
    return result
