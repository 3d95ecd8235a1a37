"""Device-resident ring buffers of residual-RL transitions, and mixed offline/online sampling in one jitted call.

A buffer is a :class:`ReplayState` NamedTuple: a :class:`Transition` of arrays with a leading ``capacity`` axis, a
write pointer, the number of valid rows, and counters. All functions are pure and jittable; ``capacity`` and
``batch_size`` are static (array shapes), the offline fraction is traced.

Residual RL needs, per transition: the observation and its task, the base action the frozen policy proposed, the
action actually executed (base + gated residual, or the demonstrator's action for demos: the critic learns
``Q(x, a_exec)``), the sparse judge reward (non-zero only at the episode's last step), ``done`` at the episode end
(the next task is another MDP, so nothing bootstraps across episodes), and at the next state its observation,
proprioception and the *next base action* ``a_base'``: the target needs ``a' = clip(a_base' + alpha * delta(x',
a_base'))``, and the frozen base cannot be queried inside the learner.

No non-finite transition is stored: :func:`insert` drops any row with a NaN/inf in any float field (or a task id
outside ``[0, num_tasks)`` when given) and adds it to ``refused``.
"""
from __future__ import annotations

import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Transition(NamedTuple):
    obs: jax.Array               # [..., *obs_shape] encoder input (z for the state encoder, uint8 views for images)
    proprio: jax.Array           # [..., P]
    task: jax.Array              # [...] int32 task id (language conditioning)
    base_action: jax.Array       # [..., A] frozen base policy's action at obs
    action: jax.Array            # [..., A] executed action
    reward: jax.Array            # [...] float32
    done: jax.Array              # [...] float32, 1.0 at the episode's end
    next_obs: jax.Array
    next_proprio: jax.Array
    next_base_action: jax.Array  # [..., A] base action at next_obs


class ReplayState(NamedTuple):
    data: Transition             # leading axis = capacity
    ptr: jax.Array               # int32, next row to write
    size: jax.Array              # int32, rows holding data (<= capacity)
    inserted: jax.Array          # int32, transitions accepted so far
    refused: jax.Array           # int32, transitions refused for non-finite values / bad task ids


def transition_spec(obs_shape, proprio_dim: int, act_dim: int, obs_dtype=jnp.float32) -> Transition:
    """Per-transition shapes and dtypes as ``jax.ShapeDtypeStruct`` (what :func:`init` allocates)."""
    S = jax.ShapeDtypeStruct
    obs_shape = tuple(obs_shape)
    f32 = jnp.float32
    return Transition(
        obs=S(obs_shape, obs_dtype), proprio=S((proprio_dim,), f32), task=S((), jnp.int32),
        base_action=S((act_dim,), f32), action=S((act_dim,), f32), reward=S((), f32), done=S((), f32),
        next_obs=S(obs_shape, obs_dtype), next_proprio=S((proprio_dim,), f32), next_base_action=S((act_dim,), f32),
    )


def spec_from_config(cfg, encoder=None) -> Transition:
    """The transition spec a :class:`findjax.rl.config.LearnerConfig` implies (``encoder``: as ``make_learner``'s)."""
    from findjax.rl.encoders import encoder_from_config

    enc = encoder_from_config(cfg) if encoder is None else encoder
    return transition_spec(enc.obs_shape, cfg.proprio_dim, cfg.act_dim, enc.obs_dtype)


MAX_CAPACITY = 2**31 - 1  # the write pointer and the counts are int32


def bytes_per_transition(spec: Transition) -> int:
    """Bytes one stored row takes (every field of ``spec``; the state encoder's z: 564 B)."""
    return int(sum(math.prod(s.shape) * jnp.dtype(s.dtype).itemsize for s in spec))


def device_memory_bytes(device=None) -> tuple[int, str]:
    """(bytes a program may allocate on ``device``, where the number comes from): the allocator's limit where
    the backend reports one (GPU), else the host's physical memory (CPU)."""
    dev = jax.devices()[0] if device is None else device
    try:
        stats = dev.memory_stats() or {}
    except Exception:  # noqa: BLE001 (backends without memory statistics)
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), f"{dev.platform}:{getattr(dev, 'device_kind', '')} bytes_limit"
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")), "host physical memory"


def check_fits(rows: dict, spec: Transition, device=None, share: float = 0.8) -> dict:
    """Raise ValueError naming the numbers if the buffers ``rows`` ({name: rows in all, members included}) of
    ``spec`` would take more than ``share`` of the device's memory (the rest: the simulator, the learner, XLA's
    workspace). Returns the footprint (bytes per transition, bytes per buffer, total, the limit)."""
    per = bytes_per_transition(spec)
    need = {k: int(n) * per for k, n in rows.items()}
    total = sum(need.values())
    limit, source = device_memory_bytes(device)
    out = {"bytes_per_transition": per, "rows": {k: int(n) for k, n in rows.items()}, "bytes": need,
           "total_bytes": total, "device_bytes": limit, "device_bytes_source": source, "share": share}
    if total > share * limit:
        parts = ", ".join(f"{k} {int(rows[k]):,} rows x {per} B = {need[k] / 2**30:.2f} GiB" for k in rows)
        raise ValueError(f"replay does not fit: {parts}; {total / 2**30:.2f} GiB in all > {share:.0%} of "
                         f"{limit / 2**30:.2f} GiB ({source}); lower train.online_capacity or the members")
    return out


def init(spec: Transition, capacity: int) -> ReplayState:
    if capacity <= 0 or capacity > MAX_CAPACITY:
        raise ValueError(f"replay.init: capacity must be in [1, {MAX_CAPACITY}] (int32 pointers), got {capacity}")
    data = jax.tree.map(lambda s: jnp.zeros((capacity,) + tuple(s.shape), s.dtype), spec)
    z = jnp.zeros((), jnp.int32)
    return ReplayState(data, z, z, z, z)


def capacity(state: ReplayState) -> int:
    return int(state.data.reward.shape[0])


def finite_rows(batch: Transition) -> jax.Array:
    """``[n]`` bool: True where every float field of the row is finite."""
    n = batch.reward.shape[0]
    ok = jnp.ones((n,), bool)
    for x in batch:
        if jnp.issubdtype(x.dtype, jnp.floating):
            ok = ok & jnp.all(jnp.isfinite(x.reshape(n, -1)), axis=1)
    return ok


def _check_batch(state: ReplayState, batch: Transition) -> int:
    if not isinstance(batch, Transition):
        raise TypeError(f"replay.insert: batch must be a Transition, got {type(batch).__name__}")
    n = batch.reward.shape[0] if batch.reward.ndim == 1 else None
    if n is None:
        raise ValueError(f"replay.insert: field 'reward' must be [n], got shape {batch.reward.shape}")
    for name, x, buf in zip(Transition._fields, batch, state.data):
        if tuple(x.shape) != (n,) + tuple(buf.shape[1:]):
            raise ValueError(f"replay.insert: field {name!r} must have shape {(n,) + tuple(buf.shape[1:])}, "
                             f"got {tuple(x.shape)}")
    if n > capacity(state):
        raise ValueError(f"replay.insert: batch of {n} rows exceeds capacity {capacity(state)}")
    return n


def insert(state: ReplayState, batch: Transition, valid: jax.Array | None = None,
           num_tasks: int | None = None) -> ReplayState:
    """Append the rows of ``batch`` ([n, ...], n <= capacity) where ``valid`` (default all) and finite.

    ``valid=False`` rows (e.g. workspaces whose step is not a transition) are skipped silently; valid rows with a
    non-finite float (or a task outside ``[0, num_tasks)``) are refused and counted in ``refused``. Accepted rows
    are written contiguously at ``ptr`` (wrapping around), overwriting the oldest data when full.
    """
    n = _check_batch(state, batch)
    cap = capacity(state)
    valid = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool).reshape(n)
    ok = finite_rows(batch)
    if num_tasks is not None:
        ok = ok & (batch.task >= 0) & (batch.task < num_tasks)
    accept = valid & ok
    offset = jnp.cumsum(accept.astype(jnp.int32)) - 1
    rows = jnp.where(accept, (state.ptr + offset) % cap, cap)  # cap = out of bounds -> dropped
    data = jax.tree.map(lambda buf, x: buf.at[rows].set(x.astype(buf.dtype), mode="drop"), state.data, batch)
    n_acc = jnp.sum(accept.astype(jnp.int32))
    return ReplayState(
        data=data,
        ptr=(state.ptr + n_acc) % cap,
        size=jnp.minimum(state.size + n_acc, cap),
        inserted=state.inserted + n_acc,
        refused=state.refused + jnp.sum((valid & ~ok).astype(jnp.int32)),
    )


def sample_indices(state: ReplayState, key: jax.Array, batch_size: int) -> jax.Array:
    return jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))


def gather(state: ReplayState, idx: jax.Array) -> Transition:
    return jax.tree.map(lambda buf: buf[idx], state.data)


def sample(state: ReplayState, key: jax.Array, batch_size: int) -> Transition:
    """Uniform sample with replacement over the filled rows (all-zero rows if the buffer is empty)."""
    return gather(state, sample_indices(state, key, batch_size))


def sample_mixed(offline: ReplayState, online: ReplayState, key: jax.Array, batch_size: int,
                 offline_fraction=0.5) -> Transition:
    """A batch whose first ``round(offline_fraction * batch_size)`` rows come from ``offline``, the rest from
    ``online`` (RLPD's symmetric sampling at 0.5). ``offline_fraction`` may be traced. If one buffer is empty the
    whole batch comes from the other."""
    if jax.tree.structure(offline.data) != jax.tree.structure(online.data) or any(
            a.shape[1:] != b.shape[1:] or a.dtype != b.dtype for a, b in zip(offline.data, online.data)):
        raise ValueError("replay.sample_mixed: offline and online buffers must hold the same transition spec")
    k_off, k_on = jax.random.split(key)
    frac = jnp.asarray(offline_fraction, jnp.float32)
    frac = jnp.where(online.size == 0, 1.0, jnp.where(offline.size == 0, 0.0, jnp.clip(frac, 0.0, 1.0)))
    n_off = jnp.round(frac * batch_size).astype(jnp.int32)
    from_off = jnp.arange(batch_size) < n_off
    b_off = sample(offline, k_off, batch_size)
    b_on = sample(online, k_on, batch_size)

    def pick(a, b):
        m = from_off.reshape((batch_size,) + (1,) * (a.ndim - 1))
        return jnp.where(m, a, b)

    return jax.tree.map(pick, b_off, b_on)


def make_batch_fn(offline: ReplayState, online: ReplayState, batch_size: int, offline_fraction=0.5):
    """``batch_fn(key) -> Transition`` for ``Learner.update`` (sampling happens inside the learner's scan)."""
    return lambda key: sample_mixed(offline, online, key, batch_size, offline_fraction)
