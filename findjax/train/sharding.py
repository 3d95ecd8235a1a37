"""The fused training chunk over a 1-D device mesh: workspaces sharded, the learner replicated.

    from findjax.train import sharding as S
    mesh = S.make_mesh()                              # 1-D mesh over jax.devices()
    init, chunk = S.make_sharded_train(cfg, mesh)     # cfg: the global TrainConfig (totals over all devices)
    state = jax.jit(init)(key, hp, lp)
    state, metrics = jax.jit(chunk, donate_argnums=0)(state, key, hp, lp)
    host_metrics = S.to_host(metrics)                 # numpy, also when shards live on other hosts

``jax.shard_map`` around ``fused.make_train(local_config(cfg, D), axis_name=AXIS)``. Each device holds W / D
consecutive workspaces (sim, policy and loop state, pending transitions) and its own slice of the online replay
(``ptr`` / ``size`` / ``inserted`` / ``refused`` become [D] arrays); the offline replay, the learner and the shared
curriculum history are replicated. Each device samples ``batch_size / D`` rows with ``fold_in(key, axis_index)``
and the gradients are ``pmean``-ed before Adam, so on a given global batch the D-device update equals the 1-device
one (``tests/test_sharding.py``). The curriculum all-gathers the judged outcomes each step and applies them in
global workspace order. Per-workspace draws use ``split(key, W)[g]``, so a workspace's trajectory does not depend
on D until the learner starts. The learner's ``lax.cond`` takes ``ready`` from ``lax.pmin`` over the mesh, so every
device updates on the same step (hence ``check_vma=False``). Multi-host: call ``jax.distributed.initialize`` first;
``make_mesh`` orders devices by (process, id); read outputs with ``to_host``. Only one host is tested.
"""
from __future__ import annotations

import dataclasses
import math

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from findjax.agent.loop import LoopState
from findjax.rl import replay as R
from findjax.rl.config import LearnerConfig
from findjax.rl.redq import make_learner
from findjax.train.encoding import learner_encoder
from findjax.train.fused import TrainConfig, TrainState, curriculum_window, make_train

AXIS = "workspaces"


# ---------------------------------------------------------------------------------------------------------------
# mesh and per-device configuration
# ---------------------------------------------------------------------------------------------------------------
def make_mesh(devices=None, axis_name: str = AXIS) -> Mesh:
    """A 1-D mesh over ``devices`` (default: ``jax.devices()``, every host's after ``jax.distributed``), ordered by
    (process index, device id) so each host's devices hold consecutive workspace blocks."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("make_mesh: no devices")
    devs.sort(key=lambda d: (d.process_index, d.id))
    return Mesh(np.array(devs), (axis_name,))


def _axis(mesh: Mesh) -> tuple[str, int]:
    if len(mesh.axis_names) != 1:
        raise ValueError(f"mesh: a 1-D mesh expected (make_mesh), got axes {mesh.axis_names}")
    name = mesh.axis_names[0]
    return name, int(mesh.shape[name])


def local_learner_config(cfg: LearnerConfig, num_devices: int) -> LearnerConfig:
    """One device's share of a learner config: ``batch_size / D`` rows per device."""
    d = int(num_devices)
    if d < 1:
        raise ValueError(f"num_devices: at least 1, got {num_devices}")
    if cfg.batch_size % d:
        raise ValueError(f"LearnerConfig.batch_size ({cfg.batch_size}) must be a multiple of the device count ({d})")
    return dataclasses.replace(cfg, batch_size=cfg.batch_size // d)


def local_config(cfg: TrainConfig, num_devices: int) -> TrainConfig:
    """One device's share of the global ``cfg``: W / D workspaces, online_capacity / D replay rows, batch_size / D
    learner rows, ceil(min_online / D) rows of its own slice before the learner starts, the global curriculum
    window."""
    d = int(num_devices)
    if d < 1:
        raise ValueError(f"num_devices: at least 1, got {num_devices}")
    for name in ("num_workspaces", "online_capacity"):
        v = getattr(cfg, name)
        if v % d:
            raise ValueError(f"TrainConfig.{name} ({v}) must be a multiple of the device count ({d})")
    return dataclasses.replace(cfg, num_workspaces=cfg.num_workspaces // d,
                               online_capacity=cfg.online_capacity // d,
                               min_online=math.ceil(cfg.min_online / d),
                               # the shared curriculum window gathers every device's outcomes: the global K
                               window=curriculum_window(cfg), window_episodes=0.0,
                               learner=local_learner_config(cfg.learner, d))


def state_specs(cfg: TrainConfig, axis_name: str = AXIS) -> TrainState:
    """PartitionSpecs (a pytree prefix of ``TrainState``) of the global training state."""
    w, rep = P(axis_name), P()
    loop = LoopState(sim=w, policy=w, task=w, z_pre=w, ep_t=w, stale=w,
                     curriculum=w if cfg.per_workspace_history else rep, episodes=w, successes=w, interventions=w)
    online = R.ReplayState(data=w, ptr=w, size=w, inserted=w, refused=w)  # counters: one per device, [D]
    return TrainState(loop=loop, learner=rep, online=online, offline=rep, pending=w, has_pending=w, env_steps=rep,
                      updates=rep)


def state_shardings(cfg: TrainConfig, mesh: Mesh) -> TrainState:
    """``NamedSharding`` per field prefix (for ``jax.device_put`` of a loaded state, or ``jit`` out_shardings)."""
    name, _ = _axis(mesh)
    return jax.tree.map(lambda s: NamedSharding(mesh, s), state_specs(cfg, name),
                        is_leaf=lambda x: isinstance(x, P))


def _pack(st: TrainState) -> TrainState:  # per-device scalars of the replay -> [1] blocks of a [D] global array
    o = st.online
    return st._replace(online=o._replace(ptr=o.ptr[None], size=o.size[None], inserted=o.inserted[None],
                                         refused=o.refused[None]))


def _unpack(st: TrainState) -> TrainState:
    o = st.online
    return st._replace(online=o._replace(ptr=o.ptr[0], size=o.size[0], inserted=o.inserted[0],
                                         refused=o.refused[0]))


# ---------------------------------------------------------------------------------------------------------------
# the sharded training program
# ---------------------------------------------------------------------------------------------------------------
def make_sharded_train(cfg: TrainConfig, mesh: Mesh, ws=None):
    """``(init, chunk)`` like ``fused.make_train(cfg)``, over the devices of ``mesh`` (``cfg`` = global totals).

    ``init(key, hp, lp, offline=None, curriculum=None) -> TrainState`` (global arrays laid out by
    ``state_specs``; ``offline`` replicated, ``curriculum`` of 1 scope or, per workspace, of W scopes) and
    ``chunk(state, key, hp, lp) -> (state, metrics)``; jit both (donate the state to ``chunk``). ``metrics`` has
    fused's structure: per-workspace entries [T, W] (sharded), the per-step entries [T] (``residual_norm``,
    ``learner``: averaged over devices; ``updated``: all devices updated). Keys, ``hp`` and ``lp`` must be the
    same on every device (pass them unsharded).
    """
    name, d = _axis(mesh)
    lcfg = local_config(cfg, d)
    init_local, chunk_local = make_train(lcfg, ws, axis_name=name)
    specs = state_specs(cfg, name)
    curr_spec = specs.loop.curriculum

    def init(key, hp, lp, offline=None, curriculum=None):
        args, in_specs = [key, hp, lp], [P(), P(), P()]
        if offline is not None:
            args.append(offline)
            in_specs.append(P())
        if curriculum is not None:
            args.append(curriculum)
            in_specs.append(curr_spec)

        def body(*a):
            rest = list(a[3:])
            off = rest.pop(0) if offline is not None else None
            cur = rest.pop(0) if curriculum is not None else None
            return _pack(init_local(a[0], a[1], a[2], off, cur))

        # check_vma off: fused's learner cond has a per-device predicate (see the module docstring)
        return jax.shard_map(body, mesh=mesh, in_specs=tuple(in_specs), out_specs=specs, check_vma=False)(*args)

    per_device = {}  # filled at trace time: which metric leaves are per-device scalars per step

    def body(st, key, hp, lp):
        st, m = chunk_local(_unpack(st), key, hp, lp)
        leaves, tdef = jax.tree.flatten(m)
        flags = tuple(x.ndim == 1 for x in leaves)  # [T]: one value per device and step; [T, W/D]: per workspace
        per_device["tree"], per_device["flags"] = tdef, flags
        leaves = [x[:, None] if f else x for x, f in zip(leaves, flags)]
        return _pack(st), leaves

    sharded_chunk = jax.shard_map(body, mesh=mesh, in_specs=(specs, P(), P(), P()),
                                  out_specs=(specs, P(None, name)), check_vma=False)

    def chunk(state, key, hp, lp):
        state, leaves = sharded_chunk(state, key, hp, lp)
        out = []
        for x, f in zip(leaves, per_device["flags"]):
            if f:  # [T, D] -> [T]
                x = jnp.all(x, axis=1) if x.dtype == bool else jnp.mean(x, axis=1)
            out.append(x)
        return state, jax.tree.unflatten(per_device["tree"], out)

    return init, chunk


def make_sharded_update(cfg: LearnerConfig, mesh: Mesh):
    """The learner's update with the minibatch rows split over the mesh: ``update(state, batches, key, hp)`` with
    ``state`` replicated and pre-sampled ``batches`` [utd, B, ...] of the global batch size B (rows sharded), or a
    ``batch_fn`` is not supported here (inside the training chunk each device samples its own replay)."""
    name, d = _axis(mesh)
    lcfg = local_learner_config(cfg, d)
    learner = make_learner(lcfg, axis_name=name, encoder=learner_encoder(lcfg))

    def update(state, batches, key, hp):
        if not isinstance(batches, R.Transition):
            raise TypeError("make_sharded_update: batches must be a pre-sampled Transition [utd, B, ...]")
        return jax.shard_map(lambda s, b, k, h: learner.update(s, b, k, h), mesh=mesh,
                             in_specs=(P(), P(None, name), P(), P()), out_specs=(P(), P()),
                             check_vma=False)(state, batches, key, hp)

    return update


# ---------------------------------------------------------------------------------------------------------------
# host side
# ---------------------------------------------------------------------------------------------------------------
def to_host(tree):
    """numpy copies of a pytree of global arrays; arrays with shards on other hosts are all-gathered first
    (``multihost_utils.process_allgather``: every process must call this together)."""
    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(jax.device_get(x))

    return jax.tree.map(get, tree)


def replicas_identical(tree) -> bool:
    """True when every leaf's addressable shards that cover the same index hold bit-identical values (a check that
    the replicated learner state did not drift apart across devices)."""
    for x in jax.tree.leaves(tree):
        groups: dict = {}
        for sh in x.addressable_shards:
            groups.setdefault(str(sh.index), []).append(np.asarray(sh.data))
        for arrs in groups.values():
            if any(a.shape != arrs[0].shape or not np.array_equal(a, arrs[0], equal_nan=True) for a in arrs[1:]):
                return False
    return True


def device_shapes(x: jax.Array) -> list[tuple[int, ...]]:
    """The shape each addressable device holds of ``x``."""
    return [tuple(sh.data.shape) for sh in x.addressable_shards]


__all__ = ["AXIS", "device_shapes", "local_config", "local_learner_config", "make_mesh", "make_sharded_train",
           "make_sharded_update", "replicas_identical", "state_shardings", "state_specs", "to_host"]
