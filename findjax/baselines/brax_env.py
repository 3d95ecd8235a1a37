"""A brax-compatible episodic environment on the FIND workspace: one task per env, or all eight, sparse judge reward.

``FindTaskEnv(task, episode_length=250, action_mode="delta")`` is a ``brax.envs.base.Env`` (reset / step /
observation_size / action_size / backend), so brax's trainers (SAC, PPO) run episodic baselines on the same
scene, physics and oracle judge as the reset-free FIND loop. ``task=None`` is the multi-task env: every reset
draws one of the eight tasks uniformly (``info["task"]``), as one FIND policy serves all eight. The task is a
traced argument of the env's programs either way, so envs of different tasks on one workspace share them.

Episode: ``reset(rng)`` samples ``num_candidates`` fresh layouts (``findjax.sim.layouts.sample_layout``, with the
arrangement probabilities biased towards the task's start condition when ``layout_bias`` is on), computes each
one's scene state z and keeps the first in which the task is feasible (``findjax.agent.feasibility``), chosen by
``jnp.argmax`` (no Python control flow on traced values). If none is, candidate 0 is kept and
``metrics["feasible"]`` is 0. The start scene ``info["z0"]`` is the judge's pre scene for the whole episode.

Step: reward = judge(z0, z_now, task) as 0/1 (``findjax.agent.judge``), plus, with ``dense=True``, the shaping
term ``-dense_scale * |gripper site - task object|`` (metres; the object is the cube that satisfied the task's
start condition at reset, the mug, or the drawer handle). done = success, or physics went unstable, or the
workspace's control-step counter reached ``episode_length`` (``info["truncation"]`` = 1 then, unless success).

Time limits and brax's wrappers: ``brax.envs.wrappers.training.wrap`` adds its own ``EpisodeWrapper`` time limit,
which marks truncation itself; give the env ``episode_length=None`` there (as ``smoke_train_sac`` does) so a time
limit is not mistaken for a terminal state. ``AutoResetWrapper`` restores each env's first state after done, so
``info["z0"]`` (never changed by step) stays the right pre scene.

Actions:
- ``"delta"`` (4-D in [-1, 1], the usual choice for SAC from scratch): gripper-site target = measured site position
  + ``delta_scale`` * a[:3] (default: the workspace's per-step motion bound), orientation fixed top-down,
  gripper command (a[3] + 1) / 2 in [0, 1] (0 open, 1 closed).
- ``"pose"`` (8-D): the paper's raw action [x, y, z, qw, qx, qy, qz, g], passed to ``Workspace.step`` (which
  clips to the workspace box and handles bad quaternions as documented there).

Observation (float32 [80]): proprio [16] (``Workspace.proprio``), scene state z [53] (``findjax.sim.scene``),
task object minus gripper site [3], the task as a one-hot [8] (constant in a single-task env).
"""
from __future__ import annotations

import contextlib

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State

from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.sim import scene as L
from findjax.sim import layouts as LO
from findjax.sim.workspace import DOWN_QUAT, SimConfig, Workspace, WorkspaceState
from findjax.tasks import NAMES, NUM_TASKS, task_id

ACTION_MODES = ("delta", "pose")
# task objects for the dense shaping term
OBJ_CUBE_A, OBJ_CUBE_B, OBJ_MUG, OBJ_DRAWER = range(4)
OBS_SIZE = 16 + L.Z_SIZE + 3 + NUM_TASKS

# Per-task layout bias: arrangement probabilities (order of layouts.ARRANGEMENTS: both_table, a_bowl, b_bowl,
# both_bowl, a_on_b, b_on_a, a_cabinet, b_cabinet), P(mug on tree), P(drawer closed), P(drawer fully open); the
# rest of the drawer mass is part open. Each row puts (almost) all mass on start scenes of its task.
_DEFAULT = LO.LayoutConfig()
_CUBES = np.array(
    [
        (0.40, 0.15, 0.15, 0.00, 0.10, 0.10, 0.05, 0.05),  # 0 into bowl: at least one cube out of the bowl
        (0.00, 0.40, 0.40, 0.20, 0.00, 0.00, 0.00, 0.00),  # 1 out of bowl: a cube in it
        (0.70, 0.00, 0.00, 0.00, 0.00, 0.00, 0.15, 0.15),  # 2 stack: both cubes out, no stack
        (0.00, 0.00, 0.00, 0.00, 0.50, 0.50, 0.00, 0.00),  # 3 unstack: a stack
    ]
    + [_DEFAULT.cubes] * 4,
    np.float32,
)
_MUG_ON_TREE = np.array([_DEFAULT.mug_on_tree] * 6 + [0.0, 1.0], np.float32)
_DRAWER_CLOSED = np.array([_DEFAULT.drawer_closed] * 4 + [0.6, 0.0] + [_DEFAULT.drawer_closed] * 2, np.float32)
_DRAWER_OPEN = np.array([_DEFAULT.drawer_open] * 4 + [0.0, 0.6] + [_DEFAULT.drawer_open] * 2, np.float32)


def task_layout_config(task: jax.Array, num_candidates: int = 16, bias: bool = True) -> LO.LayoutConfig:
    """The layout sampler's config for ``task`` (int, may be traced); ``bias=False``: the sampler's defaults."""
    if not bias:
        return _DEFAULT._replace(num_candidates=num_candidates)
    t = jnp.clip(jnp.asarray(task, jnp.int32), 0, NUM_TASKS - 1)
    return LO.LayoutConfig(
        cubes=jnp.asarray(_CUBES)[t],
        mug_on_tree=jnp.asarray(_MUG_ON_TREE)[t],
        drawer_closed=jnp.asarray(_DRAWER_CLOSED)[t],
        drawer_open=jnp.asarray(_DRAWER_OPEN)[t],
        num_candidates=num_candidates,
    )


def task_object(z0: jax.Array, task: jax.Array) -> jax.Array:
    """int32: the object the dense term measures to (OBJ_*): for cube tasks the first cube meeting the task's
    start condition in z0 (cube a if neither does), the drawer handle for drawer tasks, the mug for mug tasks."""
    s = F.scene(z0)
    src = jnp.stack(
        [F.into_bowl_source(s), F.out_of_bowl_source(s), F.stack_source(s), F.unstack_source(s)]
    )  # [4, 2]
    t = jnp.asarray(task, jnp.int32)
    cube = jnp.argmax(src[jnp.clip(t, 0, 3)]).astype(jnp.int32)  # first True; 0 if none
    return jnp.where(t < 4, cube, jnp.where(t < 6, OBJ_DRAWER, OBJ_MUG)).astype(jnp.int32)


def candidate_starts(
    ws: Workspace, key: jax.Array, task: jax.Array, num_candidates: int = 4, bias: bool = True
) -> tuple[WorkspaceState, jax.Array]:
    """``num_candidates`` fresh start states for ``task`` (int, may be traced) and their scene states
    ([K] state pytree, z [K, Z_SIZE]). One workspace; vmap for a batch."""
    if num_candidates < 1:
        raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
    cfg = task_layout_config(task, bias=bias)
    keys = jax.random.split(key, num_candidates)
    qpos = jax.vmap(lambda k: LO.sample_layout(k, cfg))(keys)  # [K, 22]
    states = jax.vmap(ws.init)(qpos)
    return states, jax.vmap(ws.scene_state)(states)


# one jitted candidate sampler per (workspace, K, bias), shared by every env on that workspace and by callers
# that vmap it over tasks: the MJX position stages inside are traced once (task and key are traced arguments)
_candidate_starts_jit = jax.jit(candidate_starts, static_argnums=(0, 3, 4))


def pick_feasible(states: WorkspaceState, zs: jax.Array, task: jax.Array):
    """(state, z, feasible): the first candidate in which ``task`` is feasible (``jnp.argmax`` of the mask), or
    candidate 0 with feasible False if none is."""
    t = jnp.clip(jnp.asarray(task, jnp.int32), 0, NUM_TASKS - 1)
    ok = F.feasibility(zs)[:, t]
    pick = jnp.argmax(ok)
    return jax.tree.map(lambda x: x[pick], states), zs[pick], ok[pick]


def sample_feasible_start(
    ws: Workspace, key: jax.Array, task: jax.Array, num_candidates: int = 4, bias: bool = True
) -> tuple[WorkspaceState, jax.Array, jax.Array]:
    """(state, z0, feasible): ``pick_feasible`` of ``candidate_starts``. One workspace; vmap for a batch."""
    states, zs = _candidate_starts_jit(ws, key, jnp.asarray(task, jnp.int32), int(num_candidates), bool(bias))
    return pick_feasible(states, zs, task)


class FindTaskEnv(Env):
    """One FIND task as an episodic brax environment (see the module docstring)."""

    def __init__(
        self,
        task: int | str | None,
        episode_length: int | None = 250,
        action_mode: str = "delta",
        dense: bool = False,
        dense_scale: float = 0.1,
        delta_scale: float | None = None,
        num_candidates: int = 4,
        layout_bias: bool = True,
        workspace: Workspace | None = None,
        sim_config: SimConfig | None = None,
    ):
        if isinstance(task, str):
            task = task_id(task)
        if task is not None and (isinstance(task, (bool, np.bool_)) or not isinstance(task, (int, np.integer))
                                 or not 0 <= task < NUM_TASKS):
            raise ValueError(f"task: an id in 0..{NUM_TASKS - 1}, a task name ({', '.join(NAMES)}) or None (all "
                             f"tasks), got {task!r}")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode: one of {ACTION_MODES}, got {action_mode!r}")
        if episode_length is not None and int(episode_length) < 1:
            raise ValueError(f"episode_length: a positive number of control steps or None, got {episode_length!r}")
        if num_candidates < 1:
            raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
        if not np.isfinite(dense_scale):
            raise ValueError(f"dense_scale must be finite, got {dense_scale}")
        self.task = None if task is None else int(task)
        self.episode_length = None if episode_length is None else int(episode_length)
        self.action_mode = action_mode
        self.dense = bool(dense)
        self.dense_scale = float(dense_scale)
        self.num_candidates = int(num_candidates)
        self.layout_bias = bool(layout_bias)
        if workspace is None:
            workspace = Workspace(sim_config or SimConfig())
        self.ws = workspace
        self.delta_scale = float(workspace.config.max_ee_step if delta_scale is None else delta_scale)
        m = workspace.mj_model
        self._drawer_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "drawer_handle")
        if self._drawer_site < 0:
            raise ValueError(f"{workspace.config.scene_xml}: no site named 'drawer_handle'")
        self._reset_core = jax.jit(self._reset_impl)
        self._step_core = jax.jit(self._step_impl)

    # ------------------------------------------------------------------ brax API
    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def action_size(self) -> int:
        return 4 if self.action_mode == "delta" else 8

    @property
    def backend(self) -> str:
        return "mjx"

    def reset(self, rng: jax.Array) -> State:
        spec = jnp.int32(-1 if self.task is None else self.task)
        ws_state, obs, z0, obj, feasible, dist, task = self._reset_core(rng, spec)
        zero = jnp.zeros((), jnp.float32)
        info = {"z0": z0, "task": task, "task_object": obj, "truncation": zero}
        metrics = {"success": zero, "distance": dist, "feasible": feasible.astype(jnp.float32), "unstable": zero}
        return State(ws_state, obs, zero, zero, metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        ws_state, obs, reward, done, success, dist, trunc = self._step_core(
            state.pipeline_state, state.info["z0"], state.info["task"], state.info["task_object"], action
        )
        info = dict(state.info)
        info["truncation"] = trunc
        metrics = dict(state.metrics)
        metrics.update(success=success, distance=dist, unstable=ws_state.unstable.astype(jnp.float32))
        return state.replace(pipeline_state=ws_state, obs=obs, reward=reward, done=done, metrics=metrics, info=info)

    # The physics and judge work, on arrays only, behind one jit each: brax's wrappers add their own keys to
    # State.info, and without this inner jit every wrapper combination (VmapWrapper, EpisodeWrapper, the SAC
    # trainer's prefill / training / eval programs) would re-trace the MJX step (seconds each on CPU).
    def _reset_impl(self, rng, spec):  # spec: the task id, or -1 for one drawn uniformly
        k_task, rng = jax.random.split(rng)
        task = jnp.where(spec < 0, jax.random.randint(k_task, (), 0, NUM_TASKS), spec).astype(jnp.int32)
        ws_state, z0, feasible = sample_feasible_start(self.ws, rng, task, self.num_candidates, self.layout_bias)
        obj = task_object(z0, task)
        obs = self._obs(ws_state, z0, obj, task)
        return ws_state, obs, z0, obj, feasible, self._distance(ws_state, obj), task

    def _step_impl(self, ws_state, z0, task, obj, action):
        ws_state = self.ws.step(ws_state, self.to_pose_action(ws_state, action))
        z = self.ws.scene_state(ws_state)
        success = J.judge(z0, z, task)
        dist = self._distance(ws_state, obj)
        if self.episode_length is None:
            time_up = jnp.zeros((), bool)
        else:
            time_up = ws_state.t >= self.episode_length
        done = success | time_up | ws_state.unstable
        trunc = time_up & ~success & ~ws_state.unstable
        f32 = lambda x: x.astype(jnp.float32)  # noqa: E731
        obs = self._obs(ws_state, z, obj, task)
        return ws_state, obs, self.reward(success, dist), f32(done), f32(success), dist, f32(trunc)

    # ------------------------------------------------------------------ helpers
    def reward(self, success: jax.Array, distance: jax.Array) -> jax.Array:
        """The judge's 0/1 verdict, minus ``dense_scale`` * distance (metres) to the task object if ``dense``."""
        r = success.astype(jnp.float32)
        if self.dense:
            r = r - jnp.float32(self.dense_scale) * distance
        return r

    def to_pose_action(self, ws_state: WorkspaceState, action: jax.Array) -> jax.Array:
        """The env action turned into the workspace's 8-D pose action."""
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (self.action_size,):
            raise ValueError(f"action: shape ({self.action_size},) for action_mode={self.action_mode!r}, got {action.shape}")
        if self.action_mode == "pose":
            return action
        a = jnp.clip(action, -1.0, 1.0)  # NaN passes through; the workspace holds the last valid action then
        ee, _ = self.ws.ee_pose(ws_state)
        pos = jnp.clip(ee + self.delta_scale * a[:3], self.ws.ee_low, self.ws.ee_high)
        g = 0.5 * (a[3:4] + 1.0)
        return jnp.concatenate([pos, jnp.asarray(DOWN_QUAT, jnp.float32), g])

    def object_position(self, ws_state: WorkspaceState, obj: jax.Array) -> jax.Array:
        q = ws_state.data.qpos
        qa = self.ws.obj_qadr
        cands = jnp.stack(
            [
                q[qa["cube_a"] : qa["cube_a"] + 3],
                q[qa["cube_b"] : qa["cube_b"] + 3],
                q[qa["mug"] : qa["mug"] + 3],
                ws_state.data.site_xpos[self._drawer_site],
            ]
        ).astype(jnp.float32)
        return cands[obj]

    def _distance(self, ws_state: WorkspaceState, obj: jax.Array) -> jax.Array:
        ee, _ = self.ws.ee_pose(ws_state)
        return jnp.linalg.norm(self.object_position(ws_state, obj) - ee).astype(jnp.float32)

    def _obs(self, ws_state: WorkspaceState, z: jax.Array, obj: jax.Array, task: jax.Array) -> jax.Array:
        ee, _ = self.ws.ee_pose(ws_state)
        rel = self.object_position(ws_state, obj) - ee
        onehot = jax.nn.one_hot(task, NUM_TASKS, dtype=jnp.float32)
        return jnp.concatenate([self.ws.proprio(ws_state), z, rel, onehot]).astype(jnp.float32)


def smoke_train_sac(
    task: int | str = "open_drawer",
    num_timesteps: int = 64,
    num_envs: int = 4,
    episode_length: int = 10,
    seed: int = 0,
    hidden: tuple = (32, 32),
    batch_size: int = 16,
    min_replay_size: int = 0,
    **env_kwargs,
):
    """Run brax's SAC for a few steps on ``FindTaskEnv`` (a compatibility check, not a baseline).

    Returns (make_policy, params, metrics) as ``brax.training.agents.sac.train`` does. The env is built with
    ``episode_length=None``; brax's EpisodeWrapper applies ``episode_length``.
    """
    import functools

    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    env = FindTaskEnv(task, episode_length=None, **env_kwargs)
    with brax_jax_compat():
        return sac.train(
            environment=env,
            num_timesteps=num_timesteps,
            episode_length=episode_length,
            num_envs=num_envs,
            num_eval_envs=num_envs,
            num_evals=1,
            batch_size=batch_size,
            min_replay_size=min_replay_size,
            max_replay_size=max(num_timesteps, 4 * batch_size),
            grad_updates_per_step=1,
            seed=seed,
            network_factory=functools.partial(
                sac_networks.make_sac_networks, hidden_layer_sizes=tuple(hidden)
            ),
        )


@contextlib.contextmanager
def brax_jax_compat():
    """Scoped shim for brax 0.14's trainers on jax >= 0.10, which removed ``jax.device_put_replicated``
    (google/brax#671). Inside the block ``jax.device_put_replicated(x, devices)`` stacks one copy of each leaf
    per device along a new leading axis, sharded over those devices (the jax migration guide's replacement).
    Nothing is changed where jax still has the function; the attribute is removed again on exit."""
    installed = False
    try:
        jax.device_put_replicated  # noqa: B018
    except AttributeError:
        jax.device_put_replicated = _device_put_replicated
        installed = True
    try:
        yield
    finally:
        if installed:
            del jax.device_put_replicated


def _device_put_replicated(x, devices):
    devices = list(devices)
    mesh = jax.sharding.Mesh(np.array(devices), ("replica",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("replica"))
    return jax.tree.map(lambda leaf: jax.device_put(jnp.stack([jnp.asarray(leaf)] * len(devices)), sharding), x)
