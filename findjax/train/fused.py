"""The fused training loop: one jitted, scanned chunk steps every workspace (base + gated residual, judge,
curriculum, next task), inserts the transitions into the on-device replay, and runs the learner's updates.

    train_init, train_chunk = make_train(cfg)
    state = jax.jit(train_init)(key, hparams, loop_params)
    state, metrics = jax.jit(train_chunk, donate_argnums=0)(state, key, hparams, loop_params)

``hparams`` (learner: learning rates, residual scale, gate delta / gate on, offline fraction, ...) and
``loop_params`` (curriculum eps and on/off, judge and feasibility noise) are pytrees of arrays: ``jax.vmap`` of
both functions over seeds and over those values runs a sweep in one program. Shapes and loop lengths (number of
workspaces, K, batch size, UTD, chunk length) live in the static ``TrainConfig``: one program per value.

Scale conventions (written into every results file by the caller, :func:`schedule`): an "online step" is one
transition of one workspace, so one vectorised step adds ``num_workspaces`` online steps; the learner runs ``utd``
critic updates every ``update_every`` vectorised steps, i.e. ``utd / (update_every * num_workspaces)`` updates per
transition, and samples ``utd * batch_size / (update_every * num_workspaces)`` rows per transition inserted (the
replay ratio; offline and online rows together).

The curriculum's shared window: ``window`` judged outcomes per task, or with ``window_episodes = e > 0`` the last
``max(window, ceil(e * num_workspaces / 8))`` per task, i.e. about the last ``e`` episodes of every workspace, a
span of time that does not shrink as the workspaces grow (:func:`curriculum_window`).

Transitions: (z, base action, executed action) at step t, the judge's (possibly noisy) verdict as a sparse reward
at the episode's last step, done at every episode end (the next task is another MDP), and the base action at t+1
(known one step later, so each transition is completed and inserted on the following step). Transitions whose
task is -1 (no feasible task, awaiting recovery) are not inserted; the replay refuses non-finite rows.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from findjax.agent import curriculum as C
from findjax.agent.loop import LoopParams, LoopState, make_loop
from findjax.policy.base import Imperfection, make_base_policy
from findjax.policy.residual import make_residual_policy
from findjax.rl import replay as R
from findjax.rl.config import Hparams, LearnerConfig, ee_pose_space
from findjax.rl.redq import LearnerState, make_learner
from findjax.sim import scene as L
from findjax.sim.features import proprio_from_z
from findjax.sim.layouts import LayoutConfig
from findjax.sim.workspace import SimConfig, Workspace
from findjax.tasks import NUM_TASKS
from findjax.train.encoding import learner_encoder


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    num_workspaces: int = 4
    chunk_steps: int = 50  # vectorised env steps per jitted call
    update_every: int = 1  # vectorised env steps between learner updates (each: ``learner.utd`` critic updates)
    min_online: int = 256  # online transitions before the learner starts
    online_capacity: int = 100_000
    offline_capacity: int = 1  # >1 when demonstrations are loaded (see findjax.policy.relabel)
    window: int = C.DEFAULT_WINDOW  # K of the curriculum (the least K with window_episodes)
    window_episodes: float = 0.0  # > 0: the shared window holds ~this many episodes of every workspace
    stale_episodes: int = 5
    per_workspace_history: bool = False
    learner: LearnerConfig = dataclasses.field(default_factory=lambda: LearnerConfig(
        action_space=ee_pose_space(pos_low=SimConfig().ee_low, pos_high=SimConfig().ee_high)))
    imperfection: Imperfection = Imperfection()
    layout: LayoutConfig = LayoutConfig()
    sim: SimConfig = SimConfig()

    def __post_init__(self):
        for name in ("num_workspaces", "chunk_steps", "update_every", "online_capacity", "offline_capacity", "window"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TrainConfig.{name}: a positive integer, got {v!r}")
        if not (self.window_episodes >= 0 and math.isfinite(self.window_episodes)):
            raise ValueError(f"TrainConfig.window_episodes: finite and >= 0, got {self.window_episodes!r}")
        if self.window_episodes > 0 and self.per_workspace_history:
            raise ValueError("TrainConfig.window_episodes sizes the shared window; per_workspace_history keeps one "
                             "window per workspace: set one of them")
        if self.online_capacity > R.MAX_CAPACITY:
            raise ValueError(f"TrainConfig.online_capacity ({self.online_capacity}) exceeds {R.MAX_CAPACITY} rows "
                             "(int32 pointers)")
        if self.min_online < self.learner.batch_size:
            raise ValueError(f"TrainConfig.min_online ({self.min_online}) must be >= learner.batch_size "
                             f"({self.learner.batch_size})")


def curriculum_window(cfg: TrainConfig) -> int:
    """K, the judged outcomes per task in the curriculum's window(s)."""
    if cfg.window_episodes <= 0:
        return cfg.window
    return max(cfg.window, math.ceil(cfg.window_episodes * cfg.num_workspaces / NUM_TASKS))


def transition_spec(cfg: TrainConfig) -> R.Transition:
    return R.transition_spec((L.Z_SIZE,), cfg.learner.proprio_dim, cfg.learner.act_dim)


def schedule(cfg: TrainConfig, devices: int = 1) -> dict:
    """The update schedule in the units a reader compares across sizes (``devices``: the data-parallel shards,
    ``cfg`` being one device's share; the batch is then ``devices * batch_size`` rows)."""
    lc = cfg.learner
    W, B = cfg.num_workspaces * devices, lc.batch_size * devices
    per_step = lc.utd / cfg.update_every
    return {
        "online_steps_per_vectorised_step": W,
        "batch_rows": B,
        "critic_updates_per_vectorised_step": per_step,
        "actor_updates_per_vectorised_step": per_step / lc.actor_every,
        "critic_updates_per_transition": per_step / W,
        "replay_ratio": per_step * B / W,  # rows sampled (offline + online) per transition inserted
        "curriculum_window_per_task": curriculum_window(cfg),
        "bytes_per_transition": R.bytes_per_transition(transition_spec(cfg)),
    }


def check_replay_fits(cfg: TrainConfig, members: int = 1, device=None) -> dict:
    """ValueError naming the numbers if the members' online and offline buffers would not fit the device."""
    return R.check_fits({f"online ({members} x {cfg.online_capacity:,})": members * cfg.online_capacity,
                         f"offline ({members} x {cfg.offline_capacity:,})": members * cfg.offline_capacity},
                        transition_spec(cfg), device)


class TrainState(NamedTuple):
    loop: LoopState
    learner: LearnerState
    online: R.ReplayState
    offline: R.ReplayState
    pending: R.Transition  # [W] this step's transitions, completed by the next step's base action
    has_pending: jax.Array  # [W] bool
    env_steps: jax.Array  # int32 vectorised steps so far
    updates: jax.Array  # int32 learner update calls so far


def make_train(cfg: TrainConfig, ws: Workspace | None = None, axis_name=None):
    """``axis_name`` (default None: one device): build the per-device program for ``shard_map`` over that mesh
    axis, ``cfg`` being one device's share; handed to ``make_loop`` and ``make_learner``. Use
    ``findjax.train.sharding.make_sharded_train`` rather than calling this with an axis name yourself."""
    ws = Workspace(cfg.sim) if ws is None else ws
    W = cfg.num_workspaces
    learner = make_learner(cfg.learner, axis_name=axis_name, encoder=learner_encoder(cfg.learner))
    policy = make_residual_policy(learner)
    base_reset, base_act = make_base_policy(cfg.imperfection)

    def action_fn(a_base, z, task, key, params, hp):
        a_exec, info = policy.act(params, z, proprio_from_z(z), jnp.maximum(task, 0), a_base, key, hp, True)
        return a_exec

    loop_init, loop_step = make_loop(ws, W, base_reset, base_act, layout=cfg.layout, window=curriculum_window(cfg),
                                     stale_episodes=cfg.stale_episodes,
                                     per_workspace_history=cfg.per_workspace_history, action_fn=action_fn,
                                     axis_name=axis_name)
    spec = transition_spec(cfg)

    def init(key, hp: Hparams, lp: LoopParams, offline: R.ReplayState | None = None,
             curriculum: C.CurriculumState | None = None) -> TrainState:
        k_loop, k_learn = jax.random.split(key)
        loop = loop_init(k_loop, lp, curriculum)
        lstate = learner.init(k_learn, hp)
        online = R.init(spec, cfg.online_capacity)
        off = R.init(spec, cfg.offline_capacity) if offline is None else offline
        pending = jax.tree.map(lambda x: jnp.zeros((W,) + x.shape, x.dtype), spec)
        zero = jnp.zeros((), jnp.int32)
        return TrainState(loop, lstate, online, off, pending, jnp.zeros((W,), bool), zero, zero)

    def env_step(st: TrainState, key, hp, lp):
        k_loop, k_upd = jax.random.split(key)
        loop, ev, (z, a_base, a_exec, z_post) = loop_step(st.loop, k_loop, lp, st.learner.params, hp)
        # complete last step's transitions with this step's base action, insert them
        done_prev = st.pending.done > 0.5
        completed = st.pending._replace(next_base_action=jnp.where(done_prev[:, None], st.pending.base_action, a_base))
        online = R.insert(st.online, completed, st.has_pending)
        # this step's transitions (reward and done known now; next base action next step)
        pending = R.Transition(
            obs=z, proprio=proprio_from_z(z), task=jnp.maximum(ev.task, 0), base_action=a_base, action=a_exec,
            reward=ev.reward * ev.ended, done=ev.ended.astype(jnp.float32), next_obs=z_post,
            next_proprio=proprio_from_z(z_post), next_base_action=a_base,
        )
        st = st._replace(loop=loop, online=online, pending=pending, has_pending=ev.task >= 0,
                         env_steps=st.env_steps + 1)

        # learner: utd critic updates every update_every vectorised steps, once enough data is in
        size = online.size if axis_name is None else jax.lax.pmin(online.size, axis_name)
        # sharded: every device starts updating on the same step (the smallest replay slice decides), or the
        # devices' gradient all-reduce inside the update would wait on a device that skipped it
        ready = (size >= cfg.min_online) & (st.env_steps % cfg.update_every == 0)
        # the fraction sampled from the demonstrations (none while their buffer is empty); the actor's BC term
        # reads it to find those rows
        hp_upd = hp._replace(offline_fraction=jnp.where(st.offline.size > 0, hp.offline_fraction, 0.0))
        batch_fn = R.make_batch_fn(st.offline, online, cfg.learner.batch_size, hp_upd.offline_fraction)

        def do_update(ls):
            ls, m = learner.update(ls, batch_fn, k_upd, hp_upd)
            return ls, jax.tree.map(jnp.mean, m)

        empty = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype),
                             jax.eval_shape(lambda ls: do_update(ls)[1], st.learner))
        lstate, lm = jax.lax.cond(ready, do_update, lambda ls: (ls, empty), st.learner)
        st = st._replace(learner=lstate, updates=st.updates + ready)
        metrics = {"ended": ev.ended, "task": ev.task, "success": ev.success, "reward": ev.reward,
                   "intervention": ev.intervention, "category": ev.category, "ep_len": ev.ep_len, "updated": ready,
                   "learner": lm, "residual_norm": jnp.linalg.norm(a_exec - a_base, axis=-1).mean(),
                   # the share of workspaces whose executed action is not the base's (the critic gate let the
                   # residual through; 1 with the gate off)
                   "gate_open": jnp.mean(jnp.any(a_exec != a_base, axis=-1).astype(jnp.float32))}
        return st, metrics

    def chunk(st: TrainState, key, hp: Hparams, lp: LoopParams):
        return jax.lax.scan(lambda s, k: env_step(s, k, hp, lp), st, jax.random.split(key, cfg.chunk_steps))

    return init, chunk
