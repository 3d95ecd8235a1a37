"""Demonstrations into the offline replay buffer, base actions relabelled by querying the frozen base policy
(the paper's "offline demonstrations, base actions relabelled").

Storage (:func:`save_demos` / :func:`load_demos`): ``findjax.io.lerobot`` at 50 fps (the control rate),
``robot_type = "franka_panda_sim"``; features carry names (z's from ``scene.NAMES``).

Relabelling (:func:`relabel_base_actions`, :func:`relabel_and_fill`): for every episode the base policy (a state
machine) is reset on the episode's first z with the episode's task, then fed the recorded z sequence step by step;
its actions are the base actions. A stateful base must be kept at the demonstration's phase, or it waits out each
waypoint's time cap at its own offset target and runs whole waypoints behind the demonstrator. The scripted base
(``BaseState.in_phase_with``) is stepped at the phase of the scripted expert replayed on the same states, so a
base action differs from the demonstrated one by this episode's errors only (offset, early release, noise); any
other policy state with ``executed(proposed, executed)`` is told the recorded action as the one executed, as the
training loop does after a residual acts. On 16 CPU demonstrations (2 per task) the mean squared difference in
units of the default residual's largest correction was 95 with no phase keeping, 13 with ``executed`` and 0.9
in phase (then only the early releases leave the gripper commands apart, on 2 % of the steps).
All episodes go through one jitted program (episodes vmapped in fixed-size chunks, time scanned over a fixed padded
length), not a Python loop over steps. Randomness of the base policy
(per-episode jitter and early release drawn at reset, action noise per step) comes from a per-episode key
``fold_in(key, episode_number)``, so relabelling is deterministic; ``Imperfection.perfect()`` has none (its
relabelled actions equal the expert's recorded actions), and ``Imperfection(noise_m=0.0)`` drops only the action
noise (the policy's mean action). Transitions: ``base_action[t]`` at z_t, ``next_base_action[t] = base_action[t+1]``,
``next_obs[t]`` = z_{t+1}; at the last step (done = 1, nothing bootstraps) next_obs / next_base_action repeat the
last frame's, because a LeRobot episode has no frame after its last action.

"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

import jax
import jax.numpy as jnp

from findjax.io.demos import ACT_DIM, PROPRIO_DIM, check_episode
from findjax.policy.record import DEFAULT_HORIZON, _Programs, default_policy
from findjax.rl import replay as R
from findjax.sim import features as SF
from findjax.sim import scene as L
from findjax.tasks import NUM_TASKS, task_id

_TRACES = {"relabel": 0, "fill": 0}  # trace counters (tests check that programs compile once)
_PROGRAMS = _Programs()


def _pad_len(n: int) -> int:
    return max(DEFAULT_HORIZON, int(math.ceil(n / 100.0)) * 100)


def _relabel_program(policy, chunk: int, t_pad: int):
    return _PROGRAMS.get(("relabel", policy[0], policy[1], chunk, t_pad), lambda: _make_relabel(policy, chunk, t_pad))


def _make_relabel(policy, chunk: int, t_pad: int):
    reset, act = policy

    ex_reset, ex_act = default_policy()

    def one(z, a_rec, task, k):
        k_reset, k_act = jax.random.split(k)
        st = reset(k_reset, task, z[0])
        phased = hasattr(st, "in_phase_with")  # the scripted base: follow the scripted demonstrator's phase
        ex = ex_reset(k_reset, task, z[0]) if phased else None

        def body(carry, inp):
            st, ex = carry
            zt, at, kt = inp
            if phased:
                a, st = act(st.in_phase_with(ex), zt, kt)
                _, ex = ex_act(ex, zt, kt)
            else:
                a, st = act(st, zt, kt)
                if hasattr(st, "executed"):  # the demonstrator's command was executed, not the base's proposal
                    st = st.executed(a, at)
            return (st, ex), a

        _, a = jax.lax.scan(body, (st, ex), (z, a_rec, jax.random.split(k_act, t_pad)))
        return a

    def run(z, a_rec, task, keys):  # [C, T_pad, Z], [C, T_pad, A], [C], [C, 2]
        _TRACES["relabel"] += 1
        return jax.vmap(one)(z, a_rec, task, keys)

    return jax.jit(run)


def relabel_base_actions(episodes: Sequence[dict], base_policy: tuple[Callable, Callable], key=None, *,
                         chunk_episodes: int = 32) -> list[np.ndarray]:
    """The frozen base policy's action at every recorded state: one ``[T, 8]`` float32 array per episode.

    ``base_policy = (reset, act)`` per workspace (``findjax.policy.base.make_base_policy``). Episode ``i`` uses
    the key ``fold_in(key, i)`` (default key ``PRNGKey(0)``); see the module docstring."""
    key = jax.random.PRNGKey(0) if key is None else key
    lens = [check_episode(ep, i) for i, ep in enumerate(episodes)]
    if not lens:
        return []
    t_pad = _pad_len(max(lens))
    C = int(chunk_episodes)
    prog = _relabel_program(base_policy, C, t_pad)
    keys = np.asarray(jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(len(episodes))))
    out = []
    for c0 in range(0, len(episodes), C):
        idx = list(range(c0, min(c0 + C, len(episodes))))
        z = np.zeros((C, t_pad, L.Z_SIZE), np.float32)
        a_rec = np.zeros((C, t_pad, ACT_DIM), np.float32)
        task = np.zeros(C, np.int32)
        ks = np.zeros((C,) + keys.shape[1:], keys.dtype)
        for j, i in enumerate(idx):
            zi = np.asarray(episodes[i]["observation.state"], np.float32)
            ai = np.asarray(episodes[i]["action"], np.float32)
            z[j, :len(zi)], a_rec[j, :len(ai)] = zi, ai
            z[j, len(zi):], a_rec[j, len(ai):] = zi[-1], ai[-1]  # padding: hold the last frame (outputs ignored)
            task[j] = task_id(episodes[i]["task"])
            ks[j] = keys[i]
        for j in range(len(idx), C):  # unused rows of the last chunk: copies of its first episode
            z[j], a_rec[j], task[j], ks[j] = z[0], a_rec[0], task[0], ks[0]
        a = np.asarray(prog(jnp.asarray(z), jnp.asarray(a_rec), jnp.asarray(task), jnp.asarray(ks)))
        out += [a[j, :lens[i]].astype(np.float32) for j, i in enumerate(idx)]
    return out


def _obs_mode(mode, width: int) -> str:
    if mode == "auto":
        if width == L.Z_SIZE:
            return "z"
        if width == SF.STATE_FEATURE_SIZE:
            return "features"
        raise ValueError(f"relabel_and_fill: replay obs width {width} is neither z ({L.Z_SIZE}, the state "
                         f"encoder's input) nor state features ({SF.STATE_FEATURE_SIZE}); pass obs='z'|'features'")
    if mode not in ("z", "features"):
        raise ValueError(f"relabel_and_fill: obs must be 'auto', 'z' or 'features', got {mode!r}")
    want = L.Z_SIZE if mode == "z" else SF.STATE_FEATURE_SIZE
    if width != want:
        raise ValueError(f"relabel_and_fill: obs={mode!r} gives width {want}, the replay buffer holds {width}")
    return mode


def _proprio_mode(mode, width: int) -> str:
    if mode == "auto":
        if width == SF.Z_PROPRIO_DIM:
            return "z"
        if width == PROPRIO_DIM:
            return "recorded"
        raise ValueError(f"relabel_and_fill: replay proprio width {width} is neither {SF.Z_PROPRIO_DIM} "
                         f"(proprio_from_z) nor {PROPRIO_DIM} (observation.proprio); pass proprio='z'|'recorded'")
    want = {"z": SF.Z_PROPRIO_DIM, "recorded": PROPRIO_DIM}.get(mode)
    if want is None:
        raise ValueError(f"relabel_and_fill: proprio must be 'auto', 'z' or 'recorded', got {mode!r}")
    if width != want:
        raise ValueError(f"relabel_and_fill: proprio={mode!r} gives width {want}, the replay buffer holds {width}")
    return mode


def _fill_program(obs_mode: str, proprio_mode: str, num_tasks: int | None):
    return _PROGRAMS.get(("fill", obs_mode, proprio_mode, num_tasks), lambda: _make_fill(obs_mode, proprio_mode,
                                                                                          num_tasks))


def _make_fill(obs_mode: str, proprio_mode: str, num_tasks: int | None):

    def fill(state, z, nz, prop, nprop, task, base, nbase, action, reward, done, valid):
        _TRACES["fill"] += 1
        ob = (lambda x: x) if obs_mode == "z" else SF.state_features
        if proprio_mode == "z":
            prop, nprop = SF.proprio_from_z(z), SF.proprio_from_z(nz)
        tr = R.Transition(obs=ob(z), proprio=prop, task=task, base_action=base, action=action, reward=reward,
                          done=done, next_obs=ob(nz), next_proprio=nprop, next_base_action=nbase)
        return R.insert(state, tr, valid, num_tasks)

    return jax.jit(fill)


def relabel_and_fill(episodes: Sequence[dict], base_policy: tuple[Callable, Callable], replay_state: R.ReplayState,
                     key=None, *, obs: str = "auto", proprio: str = "auto", chunk_episodes: int = 32,
                     block_rows: int = 8192, num_tasks: int | None = NUM_TASKS) -> R.ReplayState:
    """Relabel every episode's base actions with the frozen ``base_policy`` and insert all ``sum(T)``
    transitions into ``replay_state`` (the offline buffer); returns the new state.

    ``obs``: what ``Transition.obs`` holds, ``"z"`` (the state encoder's input, what ``spec_from_config`` gives)
    or ``"features"`` (``sim.features.state_features(z)``); ``"auto"`` picks by the buffer's obs width.
    ``proprio``: ``"z"`` (``sim.features.proprio_from_z``, 4-D) or ``"recorded"`` (``observation.proprio``, 16-D);
    ``"auto"`` by width. Rows are inserted in jitted blocks of ``min(block_rows, capacity)`` (one program).
    A buffer smaller than the data keeps the newest rows (ring buffer). Raises if any row was refused."""
    spec = replay_state.data
    om = _obs_mode(obs, int(spec.obs.shape[-1]) if spec.obs.ndim == 2 else -1)
    pm = _proprio_mode(proprio, int(spec.proprio.shape[-1]))
    if int(spec.base_action.shape[-1]) != ACT_DIM:
        raise ValueError(f"relabel_and_fill: replay action width {spec.base_action.shape[-1]}, demos have {ACT_DIM}")
    if pm == "recorded" and not all("observation.proprio" in ep for ep in episodes):
        raise ValueError("relabel_and_fill: proprio='recorded' but some episodes lack 'observation.proprio'")
    base = relabel_base_actions(episodes, base_policy, key, chunk_episodes=chunk_episodes)
    if not base:
        return replay_state

    def shift(x):  # x[t+1], the last row repeated
        return np.concatenate([x[1:], x[-1:]], 0)

    cols: dict[str, list] = {k: [] for k in ("z", "nz", "prop", "nprop", "task", "base", "nbase", "action",
                                             "reward", "done")}
    for ep, b in zip(episodes, base):
        z = np.asarray(ep["observation.state"], np.float32)
        prop = np.asarray(ep["observation.proprio"], np.float32) if pm == "recorded" else np.zeros((len(z), 0),
                                                                                                      np.float32)
        cols["z"].append(z)
        cols["nz"].append(shift(z))
        cols["prop"].append(prop)
        cols["nprop"].append(shift(prop))
        cols["task"].append(np.full(len(z), task_id(ep["task"]), np.int32))
        cols["base"].append(b)
        cols["nbase"].append(shift(b))
        cols["action"].append(np.asarray(ep["action"], np.float32))
        cols["reward"].append(np.asarray(ep["next.reward"], np.float32))
        cols["done"].append(np.asarray(ep["next.done"]).astype(np.float32))
    flat = {k: np.concatenate(v, 0) for k, v in cols.items()}
    M = flat["reward"].shape[0]
    B = min(int(block_rows), R.capacity(replay_state))
    prog = _fill_program(om, pm, num_tasks)
    refused0 = int(replay_state.refused)
    st = replay_state
    order = ("z", "nz", "prop", "nprop", "task", "base", "nbase", "action", "reward", "done")
    for r0 in range(0, M, B):
        n = min(B, M - r0)
        blk = []
        for k in order:
            x = flat[k][r0:r0 + n]
            if n < B:
                x = np.concatenate([x, np.zeros((B - n,) + x.shape[1:], x.dtype)], 0)
            blk.append(jnp.asarray(x))
        st = prog(st, *blk, jnp.asarray(np.arange(B) < n))
    refused = int(st.refused) - refused0
    if refused:
        raise ValueError(f"relabel_and_fill: {refused} transition(s) refused by the replay buffer (non-finite "
                         "values or task ids out of range)")
    return st


def offline_buffer(episodes: Sequence[dict], base_policy, spec: R.Transition | None = None, capacity: int | None = None,
                   key=None, **kw) -> R.ReplayState:
    """A fresh offline buffer (default spec: z observations with ``LearnerConfig()``'s proprio and action widths,
    what the ``"state"`` encoder reads; capacity = all transitions) filled by :func:`relabel_and_fill`."""
    if spec is None:
        from findjax.rl.config import LearnerConfig

        cfg = LearnerConfig()
        spec = R.transition_spec((L.Z_SIZE,), cfg.proprio_dim, cfg.act_dim)
    n = sum(len(ep["next.done"]) for ep in episodes)
    return relabel_and_fill(episodes, base_policy, R.init(spec, capacity or max(n, 1)), key, **kw)


# ---------------------------------------------------------------------------------------------------------------
# command line: findjax demos --episodes-per-task 50 --out DIR
# ---------------------------------------------------------------------------------------------------------------
