"""FIND's performance-aware curriculum: per-task rolling windows of judged outcomes, sampled inside jit.

For task i, p_i is the mean of the last K judged outcomes of that task (K = 20 by default), w_i = max(eps, 1 - p_i),
infeasible tasks get weight 0 and the rest are normalised: P(tau_i | z) = w_i / sum_{j feasible} w_j. With
``use_curriculum`` off (the "no curriculum" ablation) every feasible task has weight 1, i.e. uniform over the
feasible tasks. ``eps`` and ``use_curriculum`` are traced values, so both arms of an ablation can run in one
vmapped call.

State (``CurriculumState``, arrays only): a window buffer ``outcomes[S, 8, K]`` used as a ring per (scope, task),
the number of filled entries ``count[S, 8]`` (<= K), the next write slot ``pos[S, 8]`` and the number of outcomes
ever inserted ``total[S, 8]``. The scope S is read from the state's shape: S = 1 is one history shared by all
workspaces (the default: one policy, one competence estimate); S = W is one history per workspace.

Definitions that the paper leaves open, decided here:
- An empty window (no outcome yet) has p = 0, so w = 1: an untried task is treated as unsolved.
- A partly filled window (fewer than K outcomes) has p = mean over its filled entries only.
- Initialisation from base-policy evaluation rollouts keeps, per task, the last K of the given outcomes in their
  given order (later = more recent); with fewer than K the window is partly filled (as above) and the next online
  outcomes fill it up before any is dropped.
- Several outcomes in one ``update``: they enter in workspace-index order, so for one task the outcome of the
  highest-index workspace is the most recent. If more than K land for one task at once, only the last K
  (highest workspace indices) remain. Entries with ``valid`` False (unjudged episodes), a task id outside 0..7
  or a NaN outcome do not enter; a numeric outcome counts as success when > 0.5.
- eps = 0 and every feasible task at p = 1 would give all-zero weights; then P falls back to uniform over the
  feasible tasks. A workspace with no feasible task gets P = 0 everywhere and ``sample`` returns -1 for it
  (the loop then recovers the scene).
- eps is clipped to [0, 1] when traced; a concrete eps outside [0, 1] raises ValueError.
"""
from __future__ import annotations

from typing import NamedTuple

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from findjax.tasks import NUM_TASKS

DEFAULT_WINDOW = 20
# The paper does not state its eps; 0.05 keeps a solved task sampled ~1/20 as often as an unsolved one.
DEFAULT_EPS = 0.05


class CurriculumState(NamedTuple):
    outcomes: jax.Array  # bool [S, T, K] ring buffer of judged outcomes per (scope, task)
    count: jax.Array  # int32 [S, T] filled entries, <= K
    pos: jax.Array  # int32 [S, T] next slot to write
    total: jax.Array  # int32 [S, T] outcomes ever inserted (initialisation included)


def init(num_scopes: int = 1, window: int = DEFAULT_WINDOW, num_tasks: int = NUM_TASKS) -> CurriculumState:
    """Empty histories. ``num_scopes`` = 1 shares one history across workspaces; = W gives one per workspace."""
    if int(num_scopes) < 1:
        raise ValueError(f"num_scopes: at least 1, got {num_scopes}")
    if int(window) < 1:
        raise ValueError(f"window: at least 1, got {window}")
    s, t, k = int(num_scopes), int(num_tasks), int(window)
    z = jnp.zeros((s, t), jnp.int32)
    return CurriculumState(outcomes=jnp.zeros((s, t, k), bool), count=z, pos=z, total=z)


def _check_eps(eps) -> jax.Array:
    if isinstance(eps, (int, float)) and not (0.0 <= float(eps) <= 1.0):
        raise ValueError(f"eps: a weight floor in [0, 1], got {eps!r}")
    return jnp.clip(jnp.asarray(eps, jnp.float32), 0.0, 1.0)


def update(
    state: CurriculumState, task_ids: jax.Array, outcomes: jax.Array, valid: jax.Array | None = None,
    axis_name=None,
) -> CurriculumState:
    """Insert the judged outcomes of W episodes (``task_ids``, ``outcomes``, ``valid``: each [W]).

    Shared scope (S = 1): every valid outcome enters its task's window in workspace-index order.
    Per-workspace scope (S = W): workspace w's outcome enters its own history.

    ``axis_name`` (shared scope only; default None = the single-device update above): the workspaces are split
    over a mapped axis (``shard_map`` / ``pmap``), each device passing the [W / D] outcomes of its own block of
    consecutive workspaces. The blocks are all-gathered in axis-index order (= global workspace-index order) and
    the update above runs on the whole [W] batch on every device, so every device ends with the same history,
    equal to the single-device update of all W outcomes. With one device the gather is the identity.
    """
    s, t, k = state.outcomes.shape
    task = jnp.asarray(task_ids)
    if task.ndim != 1:
        raise ValueError(f"task_ids: shape [W] expected, got {task.shape}")
    if not jnp.issubdtype(task.dtype, jnp.integer):
        raise ValueError(f"task_ids: integer task ids expected, got dtype {task.dtype}")
    w = task.shape[0]
    outcome = jnp.asarray(outcomes)
    if outcome.shape != (w,):
        raise ValueError(f"outcomes: shape ({w},) expected to match task_ids, got {outcome.shape}")
    valid = jnp.ones((w,), bool) if valid is None else jnp.asarray(valid, bool)
    if valid.shape != (w,):
        raise ValueError(f"valid: shape ({w},) expected to match task_ids, got {valid.shape}")
    if outcome.dtype != bool:
        valid = valid & ~jnp.isnan(outcome.astype(jnp.float32))  # a NaN outcome is no verdict: it does not enter
        outcome = outcome > 0.5
    if axis_name is not None:
        if s != 1:
            raise ValueError(f"update: axis_name is for a shared history (1 scope), got {s} scopes; per-workspace "
                             "histories stay on their workspace's device and need no axis_name")
        # every device's block, in axis-index order: the global workspace order
        task, outcome, valid = (jax.lax.all_gather(x, axis_name, tiled=True) for x in (task, outcome, valid))
        w = task.shape[0]
    if s not in (1, w):
        raise ValueError(f"state: {s} history scopes, neither 1 (shared) nor W={w} (per workspace)")

    task = task.astype(jnp.int32)
    valid = valid & (task >= 0) & (task < t)
    tc = jnp.clip(task, 0, t - 1)
    onehot = (task[:, None] == jnp.arange(t)[None, :]) & valid[:, None]  # [W, T]

    if s == 1 and w > 1:
        n = jnp.sum(onehot, axis=0, dtype=jnp.int32)  # [T] outcomes per task in this update
        before = jnp.cumsum(onehot, axis=0, dtype=jnp.int32) - onehot  # [W, T] same-task outcomes at lower index
        rank = jnp.take_along_axis(before, tc[:, None], axis=1)[:, 0]  # order of this outcome within its task
        keep = valid & (rank >= n[tc] - k)  # of more than K at once only the last K survive: slots stay unique
        slot = (state.pos[0, tc] + rank) % k
        t_idx = jnp.where(keep, tc, t)  # out of range -> dropped by the scatter
        buf = state.outcomes.at[0, t_idx, slot].set(outcome, mode="drop")
        n = n[None, :]
    else:
        scope = jnp.arange(w)
        slot = state.pos[scope, tc]
        t_idx = jnp.where(valid, tc, t)
        buf = state.outcomes.at[scope, t_idx, slot].set(outcome, mode="drop")
        n = onehot.astype(jnp.int32)
    return CurriculumState(
        outcomes=buf,
        count=jnp.minimum(state.count + n, k),
        pos=(state.pos + n) % k,
        total=state.total + n,
    )


def init_from_outcomes(
    outcomes, valid=None, *, num_scopes: int = 1, window: int = DEFAULT_WINDOW
) -> CurriculumState:
    """Histories initialised from base-policy evaluation rollouts.

    ``outcomes`` is either an array [T, N] (0/1 or bool, row = task, column order = time order) with an optional
    ``valid`` [T, N] mask (jittable when given as arrays), or, host side, a sequence of T sequences of outcomes of
    different lengths. Each task keeps its last K valid outcomes; with fewer the window is partly filled and p is
    their mean; a task without any outcome has p = 0 (w = 1). Every scope starts from the same histories.
    """
    if not hasattr(outcomes, "shape"):
        rows = list(outcomes)
        if len(rows) != NUM_TASKS:
            raise ValueError(f"outcomes: one sequence per task ({NUM_TASKS}) expected, got {len(rows)}")
        n = max([len(r) for r in rows] + [1])
        arr = np.zeros((NUM_TASKS, n), np.float32)
        msk = np.zeros((NUM_TASKS, n), bool)
        for i, r in enumerate(rows):
            r = np.asarray(r, np.float32).reshape(-1)
            if not np.all(np.isin(r, (0.0, 1.0))):
                raise ValueError(f"outcomes[{i}]: binary outcomes (0/1) expected, got {r}")
            arr[i, : len(r)], msk[i, : len(r)] = r, True
        outcomes, valid = jnp.asarray(arr), jnp.asarray(msk)
    outcomes = jnp.asarray(outcomes)
    if outcomes.ndim != 2 or outcomes.shape[0] != NUM_TASKS:
        raise ValueError(f"outcomes: shape [{NUM_TASKS}, N] expected, got {outcomes.shape}")
    t, n = outcomes.shape
    valid = jnp.ones((t, n), bool) if valid is None else jnp.asarray(valid, bool)
    if valid.shape != outcomes.shape:
        raise ValueError(f"valid: shape {outcomes.shape} expected to match outcomes, got {valid.shape}")
    # row-major flattening keeps each task's outcomes in column (time) order: the ordered insert does the rest
    task_ids = jnp.repeat(jnp.arange(t, dtype=jnp.int32), n)
    one = update(init(1, window), task_ids, outcomes.reshape(-1), valid.reshape(-1))
    return jax.tree.map(lambda x: jnp.repeat(x, int(num_scopes), axis=0), one)


def success_rate(state: CurriculumState) -> jax.Array:
    """p[S, T]: mean of each filled window; 0 for an empty one."""
    wins = jnp.sum(state.outcomes, axis=-1, dtype=jnp.float32)
    return jnp.where(state.count > 0, wins / jnp.maximum(state.count, 1), 0.0)


def weights(state: CurriculumState, eps) -> jax.Array:
    """w[S, T] = max(eps, 1 - p)."""
    return jnp.maximum(_check_eps(eps), 1.0 - success_rate(state))


def probabilities(state: CurriculumState, feasible: jax.Array, eps=DEFAULT_EPS, use_curriculum=True) -> jax.Array:
    """P[W, T] over tasks for each workspace's feasibility mask ``feasible`` [W, T] (zeros where none is feasible)."""
    feasible = jnp.asarray(feasible, bool)
    s, t, _ = state.outcomes.shape
    if feasible.ndim != 2 or feasible.shape[1] != t:
        raise ValueError(f"feasible: shape [W, {t}] expected, got {feasible.shape}")
    if s not in (1, feasible.shape[0]):
        raise ValueError(f"state: {s} history scopes, neither 1 (shared) nor W={feasible.shape[0]} (per workspace)")
    w = jnp.where(jnp.asarray(use_curriculum, bool), weights(state, eps), 1.0)
    wm = jnp.where(feasible, jnp.broadcast_to(w, feasible.shape), 0.0)
    tot = jnp.sum(wm, axis=-1, keepdims=True)
    wm = jnp.where(tot > 0, wm, feasible.astype(jnp.float32))  # eps = 0 and all feasible solved: uniform fallback
    tot = jnp.sum(wm, axis=-1, keepdims=True)
    return jnp.where(tot > 0, wm / jnp.maximum(tot, 1e-30), 0.0)


def sample(
    state: CurriculumState, feasible: jax.Array, key: jax.Array, eps=DEFAULT_EPS, use_curriculum=True
) -> jax.Array:
    """int32[W]: a task per workspace drawn from P; -1 where no task is feasible."""
    p = probabilities(state, feasible, eps, use_curriculum)
    logits = jnp.where(p > 0, jnp.log(jnp.where(p > 0, p, 1.0)), -jnp.inf)
    idx = jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)
    return jnp.where(jnp.any(p > 0, axis=-1), idx, -1)
