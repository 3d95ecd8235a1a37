"""Independent evaluation on fresh layouts: every task, a number of episodes each, the exact oracle judge.

Used for the scripted expert's and the base policy's success rates, for initialising the curriculum from
base-policy rollouts, and for the training loop's periodic evaluation (excluded from replay and curriculum).
Each task's episodes start from layouts drawn from ``TASK_LAYOUTS[task]``, where that task is feasible (episodes
whose start is infeasible anyway are reported and left out of the rate). All ``8 x episodes`` workspaces run in
one vmapped, scanned program for the longest time limit; a workspace whose episode ended holds its last action.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.tasks import TIME_LIMIT
from findjax.sim import scene as L
from findjax.sim.layouts import ARRANGEMENTS, LayoutConfig, sample_layout
from findjax.sim.workspace import Workspace


def _mix(**weights):
    return tuple(float(weights.get(a, 0.0)) for a in ARRANGEMENTS)


# fresh layouts in which each task is feasible (the other objects still vary); the cube tasks include the scenes
# the loop reaches where the other cube is already in the bowl (a second cube goes in beside it) or both are
TASK_LAYOUTS = (
    LayoutConfig(cubes=_mix(both_table=0.5, a_bowl=0.25, b_bowl=0.25), mug_on_tree=0.5),
    LayoutConfig(cubes=_mix(a_bowl=0.5, b_bowl=0.25, both_bowl=0.25), mug_on_tree=0.5),
    LayoutConfig(cubes=_mix(both_table=1.0), mug_on_tree=0.5),
    LayoutConfig(cubes=_mix(a_on_b=0.5, b_on_a=0.5), mug_on_tree=0.5),
    LayoutConfig(drawer_closed=0.7, drawer_open=0.0, mug_on_tree=0.5),
    LayoutConfig(drawer_closed=0.0, drawer_open=0.7, mug_on_tree=0.5),
    LayoutConfig(mug_on_tree=0.0),
    LayoutConfig(mug_on_tree=1.0),
)


class EvalResult(NamedTuple):
    success: jax.Array  # [8, E] bool
    feasible: jax.Array  # [8, E] bool: the task was feasible at the start
    length: jax.Array  # [8, E] int32 steps until the policy signalled done (or the time limit)


def sample_task_layouts(key, episodes: int) -> jax.Array:
    """[8 * episodes, 22] fresh layouts, task-major."""
    keys = jax.random.split(key, 8 * episodes).reshape(8, episodes, -1)
    per_task = [jax.vmap(lambda k, c=c: sample_layout(k, c))(keys[t]) for t, c in enumerate(TASK_LAYOUTS)]
    return jnp.concatenate(per_task)


def make_rollout(ws: Workspace, policy_reset: Callable, policy_act: Callable, n: int,
                 action_fn: Callable | None = None, horizon: int | None = None):
    """``rollout(key, layouts [n, 22], task [n], *action_args) -> EvalResult`` (fields [n]): one episode of
    ``task[i]`` from object layout ``layouts[i]`` (``sample_layout``'s qpos[9:], e.g. a scene the loop left, read
    back from its z with ``layout_from_z``), the arm at home, judged by the exact oracle. ``action_fn`` as in
    ``make_evaluator``. The program runs ``horizon`` steps (default: the longest time limit); ``rollout.run``'s
    ``steps`` (a traced int) stops it after that many instead, the same steps on the same keys, so one compiled
    program serves several episode cuts."""
    T = max(TIME_LIMIT) if horizon is None else horizon
    all_limits = jnp.asarray(TIME_LIMIT, jnp.int32)

    def run(k_p, k_run, layouts, task, *action_args, steps=None):
        task = jnp.asarray(task, jnp.int32)
        if layouts.shape[0] != n or task.shape != (n,):
            raise ValueError(f"rollout: layouts [{n}, 22] and task [{n}] expected, got {layouts.shape} and "
                             f"{task.shape}")
        limit = all_limits[jnp.clip(task, 0, 7)]
        sim = jax.vmap(ws.init)(layouts)
        z0 = jax.vmap(ws.scene_state)(sim)
        pol = jax.vmap(policy_reset)(jax.random.split(k_p, n), task, z0)

        def body(carry, k):
            sim, pol, ended, length, last = carry
            z = jax.vmap(ws.scene_state)(sim)
            k_a, k_r = jax.random.split(k)
            a, pol2 = jax.vmap(policy_act)(pol, z, jax.random.split(k_a, n))
            if action_fn is not None:
                a_base, a = a, action_fn(a, z, task, k_r, *action_args)
                if hasattr(pol2, "executed"):  # a scripted base checks its waypoints against the command executed
                    pol2 = pol2.executed(a_base, a)
            a = jnp.where(ended[:, None], last, a)
            sim = jax.vmap(ws.step)(sim, a)
            done = pol2.expert.done if hasattr(pol2, "expert") else pol2.done
            length = jnp.where(ended, length, length + 1)
            ended = ended | done | (length >= limit)
            return (sim, pol2, ended, length, a), None

        init = (sim, pol, jnp.zeros(n, bool), jnp.zeros(n, jnp.int32), sim.last_action)
        keys = jax.random.split(k_run, T)
        if steps is None:
            (sim, pol, ended, length, _), _ = jax.lax.scan(body, init, keys)
        else:  # the first ``steps`` of the same scan (split(k, T)[i] does not depend on T)
            stop = jnp.clip(jnp.asarray(steps, jnp.int32), 0, T)
            _, (sim, pol, ended, length, _) = jax.lax.while_loop(
                lambda c: c[0] < stop, lambda c: (c[0] + 1, body(c[1], keys[c[0]])[0]), (jnp.int32(0), init))
        z1 = jax.vmap(ws.scene_state)(sim)
        feas = jnp.take_along_axis(F.feasibility(z0), jnp.clip(task, 0, 7)[:, None], 1)[:, 0] & (task >= 0)
        return EvalResult(J.judge(z0, z1, task), feas, length)

    def rollout(key, layouts, task, *action_args):
        k_p, k_run = jax.random.split(key)
        return run(k_p, k_run, layouts, task, *action_args)

    rollout.run = run  # (policy-reset key, run key, ...): make_evaluator's keys, kept as they were
    return rollout


def layout_from_z(z) -> jax.Array:
    """[..., 22] the object layout (``sample_layout``'s qpos[9:]: drawer opening, then cube a, cube b and the mug
    as position + quaternion) of scene-state vectors z [..., Z_SIZE]; the objects' velocities are not in z."""
    z = jnp.asarray(z, jnp.float32)
    return jnp.concatenate([z[..., L.DRAWER_OPENING:L.DRAWER_OPENING + 1], z[..., L.CUBE_A_POS.start:L.MUG_QUAT.stop]],
                           axis=-1)


def make_evaluator(ws: Workspace, policy_reset: Callable, policy_act: Callable, episodes: int,
                   action_fn: Callable | None = None, horizon: int | None = None):
    """``evaluate(key, *action_args, steps=None) -> EvalResult``. ``action_fn(base [N,8], z [N,Z], task [N], key,
    *action_args)`` replaces the executed actions (the residual policy, deterministic at evaluation). ``horizon``
    and ``steps``: as in ``make_rollout``."""
    N = 8 * episodes
    task = jnp.repeat(jnp.arange(8, dtype=jnp.int32), episodes)
    rollout = make_rollout(ws, policy_reset, policy_act, N, action_fn, horizon)

    def evaluate(key, *action_args, steps=None):
        k_l, k_p, k_run = jax.random.split(key, 3)
        res = rollout.run(k_p, k_run, sample_task_layouts(k_l, episodes), task, *action_args, steps=steps)
        return EvalResult(*(x.reshape(8, episodes) for x in res))

    return evaluate


def task_rates(success, feasible):
    """Per-task success over feasible episodes and the feasible counts (numpy), for arrays [..., 8, E]."""
    import numpy as np

    s, f = np.asarray(success), np.asarray(feasible)
    n = f.sum(-1)
    return (s & f).sum(-1) / np.maximum(n, 1), n


def success_rates(res: EvalResult):
    """Per-task success over feasible episodes [8] and their mean (numpy)."""
    rate, _ = task_rates(res.success, res.feasible)
    return rate, float(rate.mean())
