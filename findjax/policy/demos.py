"""Demonstrations: scripted-expert episodes recorded in simulation, stored as a LeRobot v3.0 dataset, and read back
into the offline replay buffer with base actions relabelled by querying the frozen base policy (the paper's
"offline demonstrations, base actions relabelled").

Recording (:func:`record_demos`): ``num_workspaces`` workspaces run in ONE jitted, vmapped, scanned program
(:func:`make_recorder`); the task of every workspace is a traced ``[N]`` array, so every round reuses the same
compiled program whatever the task mix. Each workspace starts from a fresh layout where its task is feasible
(``findjax.agent.evaluate.TASK_LAYOUTS``, selected by the traced task), the policy acts until it signals ``done``
or the task's time limit (``findjax.tasks.TIME_LIMIT``, capped at ``horizon``) passes; the program runs to
the horizon (a finished workspace holds its last action) and the host cuts each episode at its end. The episode is
judged as the reset-free loop judges it: the exact oracle ``judge(z_first, z_after_last_action, task)``. Rounds
are repeated, with the workspaces re-assigned to the tasks still short of ``episodes_per_task`` (weighted by their
observed success rate), until every task has its count or ``max_rounds`` is spent. By default only successful
episodes are kept (the paper's demonstrations are successful teleoperation); episodes whose start was infeasible
or whose physics went unstable are always dropped.

Per-episode arrays (one dict per episode, time leading, ``T`` = steps until the policy's done):

=====================  ===============  ===============================================================================
key                    dtype, shape     meaning
=====================  ===============  ===============================================================================
observation.state      float32 [T, 53]  the scene-state vector z before each action (``findjax.sim.scene``)
observation.proprio    float32 [T, 16]  ``Workspace.proprio``: 7 joint positions, gripper opening, gripper-site
                                        position (3), hand quaternion (4), last gripper command. The full robot
                                        proprioception a real recording would hold; the learner's 4-D sim proprio
                                        (``encoders.proprio_from_z``) is recomputed from z when filling the buffer.
action                 float32 [T, 8]   the commanded action sent to ``Workspace.step`` (position, quaternion w-first,
                                        gripper); ``step`` applies its documented clamps (box clip, renormalised
                                        quaternion) on top, as a robot's controller would.
next.reward            float32 [T]      1.0 at the last step if the oracle judged the episode a success, else 0
next.done              bool [T]         True at the last step only
task                   str              the task's instruction (``findjax.tasks.INSTRUCTIONS``)
=====================  ===============  ===============================================================================

Storage (:func:`save_demos` / :func:`load_demos`): ``findjax.io.lerobot`` at 50 fps (the control rate),
``robot_type = "franka_panda_sim"``; features carry names (z's from ``layout.NAMES``).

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
import time
import warnings
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp

from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.agent.evaluate import TASK_LAYOUTS
from findjax.tasks import TIME_LIMIT
from findjax.rl import encoders as E
from findjax.rl import replay as R
from findjax.sim import scene as L
from findjax.sim.layouts import LayoutConfig, sample_layout
from findjax.tasks import INSTRUCTIONS, NAMES, NUM_TASKS, task_id

FPS = 50  # control rate of the workspace (ctrl_dt = 20 ms)
ROBOT_TYPE = "franka_panda_sim"
PROPRIO_DIM = 16
ACT_DIM = 8
DEFAULT_HORIZON = max(TIME_LIMIT)

PROPRIO_NAMES = ([f"joint{i}" for i in range(1, 8)] + ["gripper_opening", "ee_x", "ee_y", "ee_z", "hand_qw",
                 "hand_qx", "hand_qy", "hand_qz", "gripper_cmd"])
ACTION_NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (L.Z_SIZE,), "names": list(L.NAMES)},
    "observation.proprio": {"dtype": "float32", "shape": (PROPRIO_DIM,), "names": PROPRIO_NAMES},
    "action": {"dtype": "float32", "shape": (ACT_DIM,), "names": ACTION_NAMES},
    "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    "next.done": {"dtype": "bool", "shape": (1,), "names": None},
}
REQUIRED = ("observation.state", "action", "next.reward", "next.done")  # observation.proprio is optional on read
_NP_DTYPE = {"float32": np.float32, "bool": np.bool_}


# ---------------------------------------------------------------------------------------------------------------
# recording
# ---------------------------------------------------------------------------------------------------------------
class Recording(NamedTuple):
    """One recording round, device arrays, ``N`` workspaces, ``T`` = horizon."""

    z: jax.Array         # [N, T, Z] scene state before each action
    proprio: jax.Array   # [N, T, 16]
    action: jax.Array    # [N, T, 8] commanded action (held after the episode's end)
    success: jax.Array   # [N, T] bool: judge(z_first, z after the action of step t, task)
    length: jax.Array    # [N] int32 steps until done / time limit
    feasible: jax.Array  # [N] bool: the task was feasible at the start
    unstable: jax.Array  # [N] bool: the physics went unstable during the episode
    task: jax.Array      # [N] int32


def _stacked_task_layouts():
    cubes = jnp.asarray([c.cubes for c in TASK_LAYOUTS], jnp.float32)
    f = lambda name: jnp.asarray([getattr(c, name) for c in TASK_LAYOUTS], jnp.float32)  # noqa: E731
    nc = {c.num_candidates for c in TASK_LAYOUTS}
    if len(nc) != 1:
        raise ValueError("TASK_LAYOUTS must share num_candidates (a static shape)")
    return cubes, f("mug_on_tree"), f("drawer_closed"), f("drawer_open"), nc.pop()


def _policy_done(pstate):
    return pstate.expert.done if hasattr(pstate, "expert") else pstate.done


_TRACES = {"record": 0, "relabel": 0, "fill": 0}  # trace counters (tests check that programs compile once)
_PROGRAMS: dict = {}


def default_policy():
    """The scripted expert: ``make_base_policy(Imperfection.perfect())`` as (reset, act)."""
    key = ("expert",)
    if key not in _PROGRAMS:
        from findjax.policy.base import Imperfection, make_base_policy

        _PROGRAMS[key] = make_base_policy(Imperfection.perfect())
    return _PROGRAMS[key]


def make_recorder(ws, policy_reset: Callable, policy_act: Callable, num_workspaces: int,
                  horizon: int = DEFAULT_HORIZON, compiler_options: dict | None = None):
    """``record(key, task [N] int32) -> Recording``, jitted (with XLA ``compiler_options``, e.g.
    ``{"xla_backend_optimization_level": 2}`` in a process that compiles at a lower level); one program for every
    task mix."""
    N, T = int(num_workspaces), int(horizon)
    if N <= 0 or T <= 0:
        raise ValueError(f"num_workspaces and horizon must be positive, got {N}, {T}")
    cubes, mug_tree, dr_closed, dr_open, n_cand = _stacked_task_layouts()
    limits = jnp.asarray(TIME_LIMIT, jnp.int32)
    v_scene, v_step, v_prop = jax.vmap(ws.scene_state), jax.vmap(ws.step), jax.vmap(ws.proprio)

    def layout(key, task):
        cfg = LayoutConfig(cubes=cubes[task], mug_on_tree=mug_tree[task], drawer_closed=dr_closed[task],
                           drawer_open=dr_open[task], num_candidates=n_cand)
        return sample_layout(key, cfg)

    def record(key, task):
        _TRACES["record"] += 1
        task = jnp.clip(task.astype(jnp.int32), 0, NUM_TASKS - 1)
        k_l, k_p, k_run = jax.random.split(key, 3)
        sim = jax.vmap(ws.init)(jax.vmap(layout)(jax.random.split(k_l, N), task))
        z0 = v_scene(sim)
        pol = jax.vmap(policy_reset)(jax.random.split(k_p, N), task, z0)
        limit = jnp.minimum(limits[task], T)

        def body(carry, k):
            sim, pol, ended, length, unstable = carry
            z = v_scene(sim)
            prop = v_prop(sim)
            a, pol = jax.vmap(policy_act)(pol, z, jax.random.split(k, N))
            a = jnp.where(ended[:, None], sim.last_action, a)
            sim = v_step(sim, a)
            succ = J.judge(z0, v_scene(sim), task)
            unstable = unstable | (sim.unstable & ~ended)
            length = jnp.where(ended, length, length + 1)
            ended = ended | _policy_done(pol) | (length >= limit)
            return (sim, pol, ended, length, unstable), (z, prop, a, succ)

        zeros_b = jnp.zeros(N, bool)
        init = (sim, pol, zeros_b, jnp.zeros(N, jnp.int32), zeros_b)
        (_, _, _, length, unstable), (z, prop, a, succ) = jax.lax.scan(body, init, jax.random.split(k_run, T))
        sw = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  [T, N, ...] -> [N, T, ...]
        feas = jnp.take_along_axis(F.feasibility(z0), task[:, None], 1)[:, 0]
        return Recording(sw(z), sw(prop), sw(a), sw(succ), length, feas, unstable, task)

    return jax.jit(record, compiler_options=compiler_options)


def _recorder(ws, policy, num_workspaces, horizon, compiler_options=None):
    opts = tuple(sorted((compiler_options or {}).items()))
    key = ("record", id(ws), policy[0], policy[1], num_workspaces, horizon, opts)
    if key not in _PROGRAMS:
        _PROGRAMS[key] = (ws, make_recorder(ws, policy[0], policy[1], num_workspaces, horizon, compiler_options))
    return _PROGRAMS[key][1]


def _allocate(remaining: np.ndarray, rate: np.ndarray, n: int) -> np.ndarray:
    """Workspace slots per task: proportional to remaining / success rate, at least one per needy task."""
    need = remaining > 0
    w = np.where(need, remaining / np.maximum(rate, 1e-3), 0.0)
    share = n * w / w.sum()
    slots = np.floor(share).astype(int)
    if n >= need.sum():
        slots = np.maximum(slots, need.astype(int))
    while slots.sum() > n:
        slots[np.argmax(slots)] -= 1
    while slots.sum() < n:
        slots[np.argmax(np.where(need, share - slots, -np.inf))] += 1
    return slots


def episodes_from_recording(rec: Recording, keep_failed: bool = False) -> list[dict]:
    """Cut a round's workspaces at their episode ends (host side); drops infeasible / unstable starts."""
    z, prop, act, succ = (np.asarray(x) for x in (rec.z, rec.proprio, rec.action, rec.success))
    length, feas, unst, task = (np.asarray(x) for x in (rec.length, rec.feasible, rec.unstable, rec.task))
    out = []
    for i in range(z.shape[0]):
        n = int(length[i])
        if n <= 0 or not feas[i] or unst[i]:
            continue
        ok = bool(succ[i, n - 1])
        if not ok and not keep_failed:
            continue
        reward = np.zeros(n, np.float32)
        reward[-1] = float(ok)
        done = np.zeros(n, bool)
        done[-1] = True
        out.append({
            "observation.state": z[i, :n].astype(np.float32),
            "observation.proprio": prop[i, :n].astype(np.float32),
            "action": act[i, :n].astype(np.float32),
            "next.reward": reward,
            "next.done": done,
            "task": INSTRUCTIONS[int(task[i])],
        })
    return out


def record_demos(ws, key, episodes_per_task: int = 50, policy: tuple[Callable, Callable] | None = None, *,
                 num_workspaces: int = 64, horizon: int = DEFAULT_HORIZON, keep_failed: bool = False,
                 tasks: Sequence[int] | None = None, max_rounds: int | None = None, return_stats: bool = False,
                 log: Callable[[str], Any] | None = None, compiler_options: dict | None = None):
    """Record ``episodes_per_task`` episodes of each task (default all eight) with ``policy`` = (reset, act)
    (default: the scripted expert). Returns the episodes (dicts, see the module docstring), task-major in
    recording order; with ``return_stats`` also ``{task name: {attempts, successes, kept, infeasible, unstable}}``.

    A task that does not reach its count within ``max_rounds`` rounds (default: enough for a 5 % success rate)
    is returned short, with a warning. ``compiler_options``: XLA options of the recording program
    (``make_recorder``)."""
    if episodes_per_task <= 0:
        raise ValueError(f"episodes_per_task must be positive, got {episodes_per_task}")
    policy = default_policy() if policy is None else policy
    task_list = list(range(NUM_TASKS)) if tasks is None else sorted({int(t) for t in tasks})
    if not task_list or min(task_list) < 0 or max(task_list) >= NUM_TASKS:
        raise ValueError(f"tasks must be ids in [0, {NUM_TASKS}), got {tasks}")
    N = int(num_workspaces)
    rec = _recorder(ws, policy, N, int(horizon), compiler_options)
    want = np.zeros(NUM_TASKS, int)
    want[task_list] = episodes_per_task
    if max_rounds is None:
        max_rounds = max(3, math.ceil(want.sum() / N / 0.05))
    kept: list[list[dict]] = [[] for _ in range(NUM_TASKS)]
    stats = {NAMES[t]: {"attempts": 0, "successes": 0, "kept": 0, "infeasible": 0, "unstable": 0} for t in task_list}
    attempts = np.zeros(NUM_TASKS)
    succ = np.zeros(NUM_TASKS)
    for rnd in range(max_rounds):
        have = np.array([len(k) for k in kept])
        remaining = np.maximum(want - have, 0)
        if remaining.sum() == 0:
            break
        rate = np.ones(NUM_TASKS) if keep_failed else (succ + 1.0) / (attempts + 2.0)
        slots = _allocate(remaining.astype(float), rate, N)
        task_arr = np.repeat(np.arange(NUM_TASKS, dtype=np.int32), slots)
        t0 = time.perf_counter()
        r = rec(jax.random.fold_in(key, rnd), jnp.asarray(task_arr))
        r = jax.device_get(r)
        length = np.asarray(r.length)
        s_last = np.asarray(r.success)[np.arange(N), np.maximum(length - 1, 0)]
        feas, unst = np.asarray(r.feasible), np.asarray(r.unstable)
        for t in np.unique(task_arr):
            m = task_arr == t
            st = stats[NAMES[t]]
            st["infeasible"] += int((~feas[m]).sum())
            st["unstable"] += int((feas[m] & unst[m]).sum())
            valid = m & feas & ~unst
            attempts[t] += valid.sum()
            succ[t] += (valid & s_last).sum()
            st["attempts"] = int(attempts[t])
            st["successes"] = int(succ[t])
        for ep in episodes_from_recording(r, keep_failed):
            t = task_id(ep["task"])
            if len(kept[t]) < want[t]:
                kept[t].append(ep)
        if log is not None:
            log(f"round {rnd}: {N} workspaces, {time.perf_counter() - t0:.1f} s, kept "
                + " ".join(f"{NAMES[t]}={len(kept[t])}/{want[t]}" for t in task_list))
    for t in task_list:
        stats[NAMES[t]]["kept"] = len(kept[t])
        if len(kept[t]) < want[t]:
            warnings.warn(f"record_demos: task {NAMES[t]!r} has {len(kept[t])} of {want[t]} episodes after "
                          f"{max_rounds} rounds ({int(succ[t])} successes in {int(attempts[t])} attempts)",
                          RuntimeWarning, stacklevel=2)
    episodes = [ep for t in range(NUM_TASKS) for ep in kept[t]]
    return (episodes, stats) if return_stats else episodes


# ---------------------------------------------------------------------------------------------------------------
# validation, storage
# ---------------------------------------------------------------------------------------------------------------
def check_episode(ep, i: int = 0, *, file: str | None = None) -> int:
    """Validate one episode dict (keys, dtypes, shapes, finiteness, known task); returns its length.
    Raises ``LeRobotFormatError`` (a ValueError) naming the episode, the field and, if given, the file."""
    from findjax.io.lerobot import LeRobotFormatError

    def err(msg, field):
        raise LeRobotFormatError(f"episode {i}: {msg}", file=file, field=field)

    if not hasattr(ep, "keys"):
        err("must be a dict of arrays", None)
    for k in REQUIRED:
        if k not in ep:
            err(f"missing feature {k!r}", k)
    if "task" not in ep or not isinstance(ep["task"], str):
        err("'task' must be the episode's instruction (one string)", "task")
    try:
        task_id(ep["task"])
    except ValueError as e:
        err(str(e), "task")
    n = None
    for k, ft in FEATURES.items():
        if k not in ep:
            continue
        a = np.asarray(ep[k])
        shape = ft["shape"]
        want = None if a.ndim == 0 else (a.shape[0],) if shape == (1,) else (a.shape[0], shape[0])
        if a.shape != want:
            err(f"shape {a.shape}, expected (T,{'' if shape == (1,) else ' ' + str(shape[0])})", k)
        if a.dtype != _NP_DTYPE[ft["dtype"]]:
            err(f"dtype {a.dtype}, expected {ft['dtype']}", k)
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            err(f"length {a.shape[0]} differs from the other features' {n}", k)
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            err("non-finite values", k)
    if n == 0:
        err("empty episode", "observation.state")
    done = np.asarray(ep["next.done"])
    if not done[-1] or done[:-1].any():
        err("next.done must be True at the last step only", "next.done")
    return int(n)


def save_demos(root, episodes: Sequence[dict], *, overwrite: bool = False) -> None:
    """Write ``episodes`` as a LeRobot v3.0 dataset at ``root`` (atomically; ``findjax.io.lerobot``)."""
    from findjax.io.lerobot import write_dataset

    for i, ep in enumerate(episodes):
        check_episode(ep, i)
    feats = {k: dict(v) for k, v in FEATURES.items()}
    if not all("observation.proprio" in ep for ep in episodes):
        feats.pop("observation.proprio")
    eps = [{k: ep[k] for k in feats} for ep in episodes]
    write_dataset(root, eps, [ep["task"] for ep in episodes], FPS, feats, ROBOT_TYPE, overwrite=overwrite)


def load_demos(root) -> list[dict]:
    """Read a demonstration dataset (LeRobot v3.0) back: episode dicts with the keys of :func:`record_demos`
    (``observation.proprio`` only if the dataset has it). Errors name the file and the field."""
    from findjax.io.lerobot import INFO_PATH, LeRobotFormatError, read_dataset, read_info

    info = read_info(root)
    feats = info["features"]
    for k in REQUIRED + ("observation.proprio",):
        ft = feats.get(k)
        if ft is None:
            if k in REQUIRED:
                raise LeRobotFormatError(f"missing feature {k!r}: not a findjax demonstration dataset",
                                         file=INFO_PATH, field=f"features.{k}")
            continue
        want = FEATURES[k]
        if ft.get("dtype") != want["dtype"] or tuple(ft.get("shape", ())) != tuple(want["shape"]):
            raise LeRobotFormatError(f"feature {k!r} is {ft.get('dtype')} {ft.get('shape')}, expected "
                                     f"{want['dtype']} {list(want['shape'])}", file=INFO_PATH, field=f"features.{k}")
    _, raw = read_dataset(root)
    keys = [k for k in FEATURES if k in feats]
    out = []
    for i, ep in enumerate(raw):
        d = {k: ep[k] for k in keys}
        d["task"] = ep["task"] if isinstance(ep["task"], str) else None
        check_episode(d, i, file=str(root))
        out.append(d)
    return out


# ---------------------------------------------------------------------------------------------------------------
# relabelling and the offline buffer
# ---------------------------------------------------------------------------------------------------------------
def _pad_len(n: int) -> int:
    return max(DEFAULT_HORIZON, int(math.ceil(n / 100.0)) * 100)


def _relabel_program(policy, chunk: int, t_pad: int):
    key = ("relabel", policy[0], policy[1], chunk, t_pad)
    if key in _PROGRAMS:
        return _PROGRAMS[key]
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

    _PROGRAMS[key] = jax.jit(run)
    return _PROGRAMS[key]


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
        if width == E.STATE_FEATURE_SIZE:
            return "features"
        raise ValueError(f"relabel_and_fill: replay obs width {width} is neither z ({L.Z_SIZE}, the state "
                         f"encoder's input) nor state features ({E.STATE_FEATURE_SIZE}); pass obs='z'|'features'")
    if mode not in ("z", "features"):
        raise ValueError(f"relabel_and_fill: obs must be 'auto', 'z' or 'features', got {mode!r}")
    want = L.Z_SIZE if mode == "z" else E.STATE_FEATURE_SIZE
    if width != want:
        raise ValueError(f"relabel_and_fill: obs={mode!r} gives width {want}, the replay buffer holds {width}")
    return mode


def _proprio_mode(mode, width: int) -> str:
    if mode == "auto":
        if width == 4:
            return "z"
        if width == PROPRIO_DIM:
            return "recorded"
        raise ValueError(f"relabel_and_fill: replay proprio width {width} is neither 4 (proprio_from_z) nor "
                         f"{PROPRIO_DIM} (observation.proprio); pass proprio='z'|'recorded'")
    want = {"z": 4, "recorded": PROPRIO_DIM}.get(mode)
    if want is None:
        raise ValueError(f"relabel_and_fill: proprio must be 'auto', 'z' or 'recorded', got {mode!r}")
    if width != want:
        raise ValueError(f"relabel_and_fill: proprio={mode!r} gives width {want}, the replay buffer holds {width}")
    return mode


def _fill_program(obs_mode: str, proprio_mode: str, num_tasks: int | None):
    key = ("fill", obs_mode, proprio_mode, num_tasks)
    if key in _PROGRAMS:
        return _PROGRAMS[key]

    def fill(state, z, nz, prop, nprop, task, base, nbase, action, reward, done, valid):
        _TRACES["fill"] += 1
        ob = (lambda x: x) if obs_mode == "z" else E.state_features
        if proprio_mode == "z":
            prop, nprop = E.proprio_from_z(z), E.proprio_from_z(nz)
        tr = R.Transition(obs=ob(z), proprio=prop, task=task, base_action=base, action=action, reward=reward,
                          done=done, next_obs=ob(nz), next_proprio=nprop, next_base_action=nbase)
        return R.insert(state, tr, valid, num_tasks)

    _PROGRAMS[key] = jax.jit(fill)
    return _PROGRAMS[key]


def relabel_and_fill(episodes: Sequence[dict], base_policy: tuple[Callable, Callable], replay_state: R.ReplayState,
                     key=None, *, obs: str = "auto", proprio: str = "auto", chunk_episodes: int = 32,
                     block_rows: int = 8192, num_tasks: int | None = NUM_TASKS) -> R.ReplayState:
    """Relabel every episode's base actions with the frozen ``base_policy`` and insert all ``sum(T)``
    transitions into ``replay_state`` (the offline buffer); returns the new state.

    ``obs``: what ``Transition.obs`` holds, ``"z"`` (the state encoder's input, what ``spec_from_config`` gives)
    or ``"features"`` (``encoders.state_features(z)``); ``"auto"`` picks by the buffer's obs width.
    ``proprio``: ``"z"`` (``encoders.proprio_from_z``, 4-D) or ``"recorded"`` (``observation.proprio``, 16-D);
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
    """A fresh offline buffer (default spec: ``spec_from_config(LearnerConfig())``, capacity = all transitions)
    filled by :func:`relabel_and_fill`."""
    if spec is None:
        from findjax.rl.config import LearnerConfig

        spec = R.spec_from_config(LearnerConfig())
    n = sum(len(ep["next.done"]) for ep in episodes)
    return relabel_and_fill(episodes, base_policy, R.init(spec, capacity or max(n, 1)), key, **kw)


# ---------------------------------------------------------------------------------------------------------------
# command line: findjax demos --episodes-per-task 50 --out DIR
# ---------------------------------------------------------------------------------------------------------------
def summarize(episodes: Sequence[dict], stats: dict | None = None) -> list[dict]:
    """Per-task rows of the dataset table: episodes, transitions, mean length (and attempts / success rate)."""
    rows = []
    for t, name in enumerate(NAMES):
        eps = [ep for ep in episodes if ep["task"] == INSTRUCTIONS[t]]
        if not eps and (stats is None or name not in stats):
            continue
        lens = [len(ep["next.done"]) for ep in eps]
        row = {"task": name, "episodes": len(eps), "transitions": int(sum(lens)),
               "mean_length": round(float(np.mean(lens)), 1) if lens else 0.0}
        if stats is not None and name in stats:
            s = stats[name]
            row.update(attempts=s["attempts"], success_rate=round(s["successes"] / max(s["attempts"], 1), 3))
        rows.append(row)
    return rows
