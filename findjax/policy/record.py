"""Recording demonstrations in simulation: scripted-expert episodes from fresh layouts where each task is
feasible (stored by ``findjax.io.demos``).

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
"""
from __future__ import annotations

import collections
import math
import time
import warnings
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

import jax
import jax.numpy as jnp

from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.agent.evaluate import TASK_LAYOUTS
from findjax.sim.layouts import LayoutConfig, sample_layout
from findjax.tasks import INSTRUCTIONS, NAMES, NUM_TASKS, TIME_LIMIT, task_id

DEFAULT_HORIZON = max(TIME_LIMIT)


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


_TRACES = {"record": 0}  # trace counter (tests check that the program compiles once)


class _Programs:
    """A small least-recently-used cache of compiled programs (bounded: a long-lived process that builds many
    workspaces or policies keeps at most ``size`` programs alive)."""

    def __init__(self, size: int = 8):
        self.size, self._d = size, collections.OrderedDict()

    def get(self, key, make: Callable):
        if key in self._d:
            self._d.move_to_end(key)
            return self._d[key]
        value = self._d[key] = make()
        while len(self._d) > self.size:
            self._d.popitem(last=False)
        return value

    def clear(self) -> None:
        self._d.clear()


_PROGRAMS = _Programs()
_EXPERT: list = []


def default_policy():
    """The scripted expert: ``make_base_policy(Imperfection.perfect())`` as (reset, act)."""
    if not _EXPERT:
        from findjax.policy.base import Imperfection, make_base_policy

        _EXPERT.append(make_base_policy(Imperfection.perfect()))
    return _EXPERT[0]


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
    key = (id(ws), policy[0], policy[1], num_workspaces, horizon, opts)
    # the entry keeps ws alive, so its id cannot be reused while the entry exists
    return _PROGRAMS.get(key, lambda: (ws, make_recorder(ws, policy[0], policy[1], num_workspaces, horizon,
                                                          compiler_options)))[1]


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
