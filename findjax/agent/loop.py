"""FIND's persistent, reset-free loop over many workspaces, all inside jit.

Every control step, for every workspace: the policy acts, the workspace steps. A workspace whose episode ends
(the base policy signalled done, or the task's ``TIME_LIMIT`` passed) is judged from its (pre, post) scene
states; its outcome enters the curriculum history (workspace-index order); F(z) and the recovery checks read the
scene it left; the arm goes home with the gripper open (``home_between_episodes``, as the robot loop's
``go_home``; the objects keep their poses); the next task is sampled on that scene. Scene recovery (an
intervention) re-lays out only that workspace, when:

- no task is feasible;
- an object is off the table or outside the reachable area (category 2: outside the reachable workspace);
- an object was part of no feasible task for ``stale_episodes`` consecutive episodes: the mug (on its side) or a
  tilted cube -> category 0 (dropped in an unfavourable pose); a flat cube that still serves no task (wedged
  against the other cube or furniture) -> category 1 (difficult to separate);
- the physics went unstable (category 3).
With no feasible task and no other cause found, the category is 1 (objects difficult to separate).

``make_loop(...)`` returns pure ``init(key) -> LoopState`` and ``step(state, key, params) -> (state,
EpisodeEvents)``; the caller scans ``step``. ``LoopParams`` holds the traced values a sweep vmaps (eps,
curriculum on/off, judge and feasibility noise). With ``axis_name`` (inside ``shard_map``, see
``findjax.train.sharding``) each device runs its block of workspaces, the shared curriculum history is updated
with every device's outcomes (all-gathered in global order), and every random draw is per workspace
(``split(step_key, W_global)[g]``), so a workspace's trajectory does not depend on the device count.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from findjax.agent import curriculum as C
from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.sim import scene as L
from findjax.sim.layouts import LayoutConfig, sample_layout
from findjax.sim.workspace import Workspace, WorkspaceState
from findjax.tasks import TIME_LIMIT



class LoopParams(NamedTuple):
    eps: jax.Array = jnp.float32(C.DEFAULT_EPS)
    use_curriculum: jax.Array = jnp.bool_(True)
    judge_fp: jax.Array = jnp.float32(0.0)
    judge_fn: jax.Array = jnp.float32(0.0)
    feas_ff: jax.Array = jnp.float32(0.0)  # false feasible
    feas_fi: jax.Array = jnp.float32(0.0)  # false infeasible


class LoopState(NamedTuple):
    sim: WorkspaceState  # [W] batched
    policy: NamedTuple  # [W] base policy state
    task: jax.Array  # [W] int32 current task
    z_pre: jax.Array  # [W, Z] scene at the episode's start
    ep_t: jax.Array  # [W] int32 steps in the episode
    stale: jax.Array  # [W, 3] consecutive episodes each object (cube a, cube b, mug) served no feasible task
    curriculum: C.CurriculumState
    episodes: jax.Array  # [W] int32 episodes finished
    successes: jax.Array  # [W] int32 oracle-judged successes
    interventions: jax.Array  # [W, 4] int32 by category


class EpisodeEvents(NamedTuple):
    """Per step, per workspace: what ended (for logs, stats and the learner's rewards)."""

    ended: jax.Array  # [W] bool
    task: jax.Array  # [W] int32 the task that ended
    success: jax.Array  # [W] bool the oracle's verdict (exact)
    reward: jax.Array  # [W] float32 the (possibly noisy) judge's verdict, the learning signal
    intervention: jax.Array  # [W] bool scene recovery after this episode
    category: jax.Array  # [W] int32 recovery category (-1 none)
    ep_len: jax.Array  # [W] int32 length of the ended episode


def _object_involvement(z):
    """[..., 3] whether cube a, cube b and the mug each serve some feasible task."""
    s = F.scene(z)
    cube = (F.into_bowl_source(s) | F.out_of_bowl_source(s) | F.stack_source(s) | F.unstack_source(s)
            | F.other_cube(F.stack_source(s)) | F.other_cube(F.unstack_source(s)))
    mug = F.hang_source(s) | F.unhang_source(s)
    return jnp.concatenate([cube, mug[..., None]], axis=-1)


def _unreachable(z):
    return jnp.stack([
        (z[..., L.A_REACHABLE] < 0.5) | (z[..., L.A_OFF_TABLE] > 0.5),
        (z[..., L.B_REACHABLE] < 0.5) | (z[..., L.B_OFF_TABLE] > 0.5),
        (z[..., L.MUG_REACHABLE] < 0.5) | (z[..., L.MUG_OFF_TABLE] > 0.5),
    ], -1)


def make_loop(ws: Workspace, num_workspaces: int, policy_reset: Callable, policy_act: Callable,
              layout: LayoutConfig = LayoutConfig(), window: int = C.DEFAULT_WINDOW, stale_episodes: int = 5,
              per_workspace_history: bool = False, action_fn: Callable | None = None, axis_name=None,
              home_between_episodes: bool = True):
    """Build the loop's pure functions.

    ``policy_reset(key, task, z) -> pstate`` and ``policy_act(pstate, z, key) -> (action, pstate)`` are per
    workspace (the base policy). ``action_fn(base_action [W,8], z [W,Z], task [W], key, *action_args) -> action [W,8]``, if
    given, replaces the executed action batch-wide (the residual learner's gated correction); ``step``'s
    ``action_args`` are passed on to it (e.g. the learner's current parameters, which change every chunk).

    ``axis_name`` (default None): run inside ``shard_map`` over that mesh axis, ``num_workspaces`` being the
    workspaces of one device (see the module docstring); keys and ``params`` must be the same on every device.

    ``home_between_episodes`` (default True): after every ended episode, once it is judged and the recovery checks
    have read the scene it left, the arm and gripper go home (``Workspace.restart``, with the recovery's
    re-layout in the same pass), and the next task is drawn on the scene after that; False starts each episode
    where the last one left the arm.
    """
    W = num_workspaces
    sharded = axis_name is not None
    time_limit = jnp.asarray(TIME_LIMIT, jnp.int32)
    v_init = jax.vmap(lambda k: ws.init(sample_layout(k, layout)))
    v_scene = jax.vmap(ws.scene_state)
    v_step = jax.vmap(ws.step)
    v_preset = jax.vmap(policy_reset)
    v_act = jax.vmap(policy_act)

    def _ws_keys(key):
        """[W] keys, one per workspace of this device: its block of ``split(key, W_global)`` when sharded."""
        if not sharded:
            return jax.random.split(key, W)
        d = jax.lax.axis_size(axis_name)
        return jax.lax.dynamic_slice_in_dim(jax.random.split(key, W * d), jax.lax.axis_index(axis_name) * W, W)

    def _sample_task(curr, z, key, params):
        if not sharded:
            k_f, k_s = jax.random.split(key)
            feas = F.noisy_feasibility(F.feasibility(z), k_f, params.feas_ff, params.feas_fi)
            return C.sample(curr, feas, k_s, params.eps, params.use_curriculum)

        def one(feas, k, c):  # one workspace: feas [T], its key, its history (one scope)
            k_f, k_s = jax.random.split(k)
            feas = F.noisy_feasibility(feas, k_f, params.feas_ff, params.feas_fi)
            return C.sample(c, feas[None], k_s, params.eps, params.use_curriculum)[0]

        feas = F.feasibility(z)
        if per_workspace_history:
            rows = jax.tree.map(lambda x: x[:, None], curr)  # [W, 1, ...]: workspace w's own single scope
            return jax.vmap(one)(feas, _ws_keys(key), rows)
        return jax.vmap(one, in_axes=(0, 0, None))(feas, _ws_keys(key), curr)

    def _judge_noise(success, key, params):
        if not sharded:
            return J.noisy_judge(success, key, params.judge_fp, params.judge_fn)
        return jax.vmap(lambda s, k: J.noisy_judge(s, k, params.judge_fp, params.judge_fn))(success, _ws_keys(key))

    def _action(base_action, z, task, key, action_args):
        if action_fn is None:
            return base_action
        if not sharded:
            return action_fn(base_action, z, task, key, *action_args)

        def one(a, zz, t, k):
            return action_fn(a[None], zz[None], t[None], k, *action_args)[0]

        return jax.vmap(one)(base_action, z, task, _ws_keys(key))

    def init(key, params: LoopParams = LoopParams(), curriculum: C.CurriculumState | None = None) -> LoopState:
        k_l, k_t, k_p = jax.random.split(key, 3)
        sim = v_init(_ws_keys(k_l))
        z = v_scene(sim)
        curr = C.init(W if per_workspace_history else 1, window) if curriculum is None else curriculum
        task = _sample_task(curr, z, k_t, params)
        # a fresh layout always has a feasible task in practice; guard anyway (task -1 -> time out -> recovery)
        pol = v_preset(_ws_keys(k_p), task, z)
        zi = jnp.zeros((W,), jnp.int32)
        return LoopState(sim, pol, task, z, zi, jnp.zeros((W, 3), jnp.int32), curr, zi, zi,
                         jnp.zeros((W, 4), jnp.int32))

    def step(st: LoopState, key, params: LoopParams = LoopParams(), *action_args):
        k_act, k_res, k_judge, k_task, k_lay, k_task2, k_pol = jax.random.split(key, 7)
        z = v_scene(st.sim)
        base_action, pol = v_act(st.policy, z, _ws_keys(k_act))
        action = _action(base_action, z, st.task, k_res, action_args)
        if action_fn is not None and hasattr(pol, "executed"):  # a scripted base checks its waypoints against
            pol = pol.executed(base_action, action)                # the command executed (policy.scripted.follow)
        sim = v_step(st.sim, action)
        z_post = v_scene(sim)
        ep_t = st.ep_t + 1
        done = pol.expert.done if hasattr(pol, "expert") else pol.done
        ended = done | (ep_t >= time_limit[jnp.clip(st.task, 0, 7)]) | (st.task < 0)

        success = J.judge(st.z_pre, z_post, st.task) & ended
        reward = _judge_noise(success, k_judge, params)
        curr = C.update(st.curriculum, st.task, reward, ended & (st.task >= 0),
                        axis_name=None if per_workspace_history else axis_name)

        # the recovery checks on the scene the episode left (the arm where it stopped)
        next_task = _sample_task(curr, z_post, k_task, params)
        involved = _object_involvement(z_post)
        stale = jnp.where(ended[:, None], jnp.where(involved, 0, st.stale + 1), st.stale)
        unreach = jnp.any(_unreachable(z_post), -1)
        stale_hit = jnp.any(stale >= stale_episodes, -1)
        cube_tilted = jnp.stack([z_post[:, L.A_FLAT] < 0.5, z_post[:, L.B_FLAT] < 0.5], -1)
        stale_unfavourable = (stale[:, 2] >= stale_episodes) | jnp.any((stale[:, :2] >= stale_episodes) & cube_tilted, -1)
        recover = ended & ((next_task < 0) | unreach | stale_hit | sim.unstable)
        category = jnp.select(
            [sim.unstable, unreach, stale_hit & stale_unfavourable, stale_hit],
            [3, 2, 0, 1], 1)
        category = jnp.where(recover, category, -1)

        # scene recovery (fresh layouts where needed) and the arm home after every ended episode, in one pass
        # (Workspace.restart) under a batch-level cond; the next task is drawn on the scene as it is then
        restarted = ended if home_between_episodes else recover

        def do_restart(args):
            sim, z_next, next_task = args
            fresh = jax.vmap(lambda k: sample_layout(k, layout))(_ws_keys(k_lay))
            sim = jax.vmap(ws.restart)(sim, fresh, recover, restarted)
            z_new = v_scene(sim)
            t_new = _sample_task(curr, z_new, k_task2, params)
            return sim, jnp.where(restarted[:, None], z_new, z_next), jnp.where(restarted, t_new, next_task)

        sim, z_next, next_task = jax.lax.cond(jnp.any(restarted), do_restart, lambda a: a, (sim, z_post, next_task))
        stale = jnp.where(recover[:, None], 0, stale)

        new_pol = v_preset(_ws_keys(k_pol), next_task, z_next)
        pol = jax.tree.map(lambda n, o: jnp.where(jnp.reshape(ended, ended.shape + (1,) * (n.ndim - 1)), n, o), new_pol, pol)
        task = jnp.where(ended, next_task, st.task)
        z_pre = jnp.where(ended[:, None], z_next, st.z_pre)
        onehot = jax.nn.one_hot(jnp.maximum(category, 0), 4, dtype=jnp.int32) * recover[:, None]
        new = LoopState(
            sim=sim, policy=pol, task=task, z_pre=z_pre, ep_t=jnp.where(ended, 0, ep_t), stale=stale,
            curriculum=curr, episodes=st.episodes + ended, successes=st.successes + success,
            interventions=st.interventions + onehot,
        )
        ev = EpisodeEvents(ended, st.task, success, reward.astype(jnp.float32), recover, category,
                           jnp.where(ended, ep_t, 0))
        return new, ev, (z, base_action, action, z_post)

    return init, step
