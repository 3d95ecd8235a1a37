"""The residual REDQ learner's losses: the critic's REDQ target and regression, the actor's Q + BC objective.

Pure functions of a :class:`Nets` (the networks, encoder, language projection and the static switches they need)
and arrays; ``findjax.rl.redq`` builds one ``Nets`` per learner and runs these inside its update step.

Critic target (REDQ, with the entropy backup of SAC / RLPD):
    y = r + gamma (1 - done) (min_{i in S} Q_targ_i(x', a') - temperature * log pi(u' | x', a_base')),
    a' = combine(a_base', u'), S = M of the N heads drawn without replacement (only those M heads are evaluated).
Critic loss: every head regresses to the same ``y`` (mean squared error over heads and rows).
Actor loss: ``E[temperature * log pi - mean_i Q_i(x, a_comb)] + bc_weight * E_demo[|a_comb - a_demo|^2]``, the
features under ``stop_gradient`` (encoder and projection learn from the critic loss only).

Sharded (``Nets.axis_name`` set, inside ``shard_map`` / ``pmap``): the policy noise is drawn for the global batch
and each device takes its rows; augmentation keys are folded with the device index.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from findjax.rl import networks
from findjax.rl.config import ActionSpace, LearnerConfig, residual_scales
from findjax.rl.replay import Transition


class Nets(NamedTuple):
    cfg: LearnerConfig
    enc: Any             # encoder (findjax.rl.encoders)
    lang: Any            # language projection (findjax.rl.language)
    actor: Any           # residual actor (findjax.rl.networks.make_residual_actor)
    critic: Any          # ensemble critic (findjax.rl.networks.make_critic)
    axis_name: Any = None

    @property
    def augment(self) -> bool:
        return self.cfg.encoder == "image"

    @property
    def space(self) -> ActionSpace:
        return self.cfg.action_space


def combine_actions(space: ActionSpace, a_base: jax.Array, u: jax.Array, residual_scale) -> jax.Array:
    """``clip(a_base + residual_scale * delta_range * u, low, high)``; for ``ee_pose`` the quaternion (3:7) is then
    renormalised (falling back to the base's quaternion if the sum is ~0). ``residual_scale``: a scalar or one per
    dimension (``rl.config.residual_scales``), traced or not."""
    low = jnp.asarray(space.low, jnp.float32)
    high = jnp.asarray(space.high, jnp.float32)
    dr = jnp.asarray(space.delta_range, jnp.float32)
    a = jnp.clip(a_base + residual_scale * dr * u, low, high)
    if space.renormalise_quat:
        q = a[..., 3:7]
        n = jnp.linalg.norm(q, axis=-1, keepdims=True)
        qb = a_base[..., 3:7]
        qb = qb / jnp.maximum(jnp.linalg.norm(qb, axis=-1, keepdims=True), 1e-12)
        q = jnp.where(n > 1e-6, q / jnp.maximum(n, 1e-12), qb)
        a = jnp.concatenate([a[..., :3], q, a[..., 7:]], axis=-1)
    return a


def draw_heads(key: jax.Array, n: int, m: int) -> jax.Array:
    """``m`` distinct indices of ``range(n)``, every subset (in every order) equally likely: the first ``m`` of a
    random permutation, found by ranking ``n`` random words (ties broken by index) instead of sorting them. On a
    GPU ``jax.random.permutation`` is a sort kernel in every critic step; the ranks are a compare and a sum over an
    ``[n, n]`` array, which XLA fuses with their neighbours."""
    bits = jax.random.bits(key, (n,), jnp.uint32)
    i = jnp.arange(n)
    before = (bits[None, :] < bits[:, None]) | ((bits[None, :] == bits[:, None]) & (i[None, :] < i[:, None]))
    rank = jnp.sum(before, axis=1)  # a permutation of range(n)
    return jnp.sum(jnp.where(rank[None, :] == jnp.arange(m)[:, None], i[None, :], 0), axis=1)


def device_key(nets: Nets, key):
    """A per-device key where draws should be independent across devices (the key itself on one device)."""
    return key if nets.axis_name is None else jax.random.fold_in(key, jax.lax.axis_index(nets.axis_name))


def features(nets: Nets, encoder_p, lang_p, obs, proprio, task, key=None):
    """``[encoder(obs), proprio, projection(task)]`` (each part only where configured)."""
    parts = [nets.enc.apply(encoder_p, obs, key if nets.augment else None)]
    if nets.cfg.proprio_dim:
        parts.append(proprio.astype(jnp.float32))
    if nets.lang.out_dim:
        parts.append(nets.lang.apply(lang_p, task))
    return jnp.concatenate(parts, axis=-1)


def actor_dist(nets: Nets, actor_p, x, a_base):
    return nets.actor.apply(actor_p, jnp.concatenate([x, a_base], axis=-1))


def sample_batch(nets: Nets, actor_p, x, a_base, key):
    """Policy sample for the learner's [B] rows; sharded: this device's rows of the global batch's draw."""
    mean, log_std = actor_dist(nets, actor_p, x, a_base)
    if nets.axis_name is None:
        return nets.actor.sample(mean, log_std, key)
    ax = nets.axis_name
    n = mean.shape[0]
    off = jax.lax.axis_index(ax) * n
    n_all = n * jax.lax.axis_size(ax)

    def place(v):  # this device's rows at their global offset (the other rows' values are never used)
        return jax.lax.dynamic_update_slice_in_dim(jnp.zeros((n_all,) + v.shape[1:], v.dtype), v, off, 0)

    u, logp = nets.actor.sample(place(mean), place(log_std), key)
    return jax.lax.dynamic_slice_in_dim(u, off, n, 0), jax.lax.dynamic_slice_in_dim(logp, off, n, 0)


def critic_target(nets: Nets, params, target, log_temp, batch: Transition, k_aug, k_pi, k_sub, hp) -> jax.Array:
    """REDQ's target ``y`` [B] (under ``stop_gradient``): online actor at the next state, M target heads' min."""
    cfg = nets.cfg
    k_aug = device_key(nets, k_aug) if nets.augment else k_aug
    x_next = jax.lax.stop_gradient(features(nets, params.encoder, params.lang, batch.next_obs, batch.next_proprio,
                                            batch.task, k_aug))
    u_next, logp_next = sample_batch(nets, params.actor, x_next, batch.next_base_action, k_pi)
    a_next = combine_actions(nets.space, batch.next_base_action, u_next, residual_scales(hp, nets.space.dim))
    xt_next = features(nets, target.encoder, target.lang, batch.next_obs, batch.next_proprio, batch.task, k_aug)
    heads = draw_heads(k_sub, cfg.num_q, cfg.num_min_q)  # M of N without replacement
    q_next = jnp.min(nets.critic.apply(networks.subset_heads(target.critic, heads), xt_next, a_next), axis=0)
    if cfg.backup_entropy:
        q_next = q_next - jnp.exp(log_temp) * logp_next
    y = batch.reward + hp.gamma * (1.0 - batch.done) * q_next
    return jax.lax.stop_gradient(y)


def critic_loss(nets: Nets, group, y, batch: Transition, key):
    """Mean squared error of every head against ``y``; returns (loss, q [N, B])."""
    x = features(nets, group.encoder, group.lang, batch.obs, batch.proprio, batch.task, key)
    q = nets.critic.apply(group.critic, x, batch.action)  # [N, B]
    return jnp.mean(jnp.square(q - y)), q


def actor_loss(nets: Nets, params, log_temp, batch: Transition, k_aug, k_pi, hp):
    """The actor's loss and its aux (log_prob, q_pi, residual_abs, bc).

    TD3+BC on the demonstration rows: the squared distance to the demonstrated action, in units of the largest
    correction per dimension. Those rows are the batch's first round(offline_fraction * B) (replay.sample_mixed's
    layout; the caller passes the fraction it sampled with); sharded, B is a device's share, sampled on that device
    in the same layout. The demonstrated action is first clipped to what the residual can reach from the row's
    base action (+- one largest correction per dimension): a demonstrated step the residual cannot produce (the
    simulator's base releasing the gripper early, 2 % of the demonstration steps, a gripper difference of 20
    largest corrections) would otherwise weigh ~400x a reachable one in the squared distance and push the residual
    to its bound on those rows instead of teaching the reachable rest.
    """
    k_aug = device_key(nets, k_aug) if nets.augment else k_aug
    x = jax.lax.stop_gradient(features(nets, params.encoder, params.lang, batch.obs, batch.proprio, batch.task,
                                       k_aug))
    u, logp = sample_batch(nets, params.actor, x, batch.base_action, k_pi)
    scales = residual_scales(hp, nets.space.dim)
    a = combine_actions(nets.space, batch.base_action, u, scales)
    q = jnp.mean(nets.critic.apply(jax.lax.stop_gradient(params.critic), x, a), axis=0)
    temp = jax.lax.stop_gradient(jnp.exp(log_temp))
    reach = scales * jnp.asarray(nets.space.delta_range, jnp.float32)
    unit = reach + 1e-6
    target = jnp.clip(batch.action, batch.base_action - reach, batch.base_action + reach)
    bc = jnp.mean(jnp.square((a - target) / unit), axis=-1)
    n = bc.shape[0]
    demo = (jnp.arange(n) < jnp.round(hp.offline_fraction * n)).astype(bc.dtype)
    loss = jnp.mean(temp * logp - q + hp.bc_weight * demo * bc)
    return loss, {"log_prob": logp, "q_pi": q, "residual_abs": jnp.mean(jnp.abs(a - batch.base_action)),
                  "bc": jnp.sum(demo * bc) / jnp.maximum(jnp.sum(demo), 1.0)}


def critic_grads(nets: Nets, group, y, batch: Transition, key, microbatches: int = 1):
    """``((loss, q), grads)`` of :func:`critic_loss` on ``batch``; with ``microbatches = k > 1`` the batch is cut
    into k equal consecutive slices whose gradients and losses are averaged in a ``lax.scan``: the same mean over
    the same rows (up to float summation order) with a k-th of the activations alive at once. ``q`` comes back
    [N, B] either way."""
    grad_fn = jax.value_and_grad(lambda g, yy, b, k: critic_loss(nets, g, yy, b, k), has_aux=True)
    if microbatches == 1:
        return grad_fn(group, y, batch, key)
    n = y.shape[0]
    if n % microbatches:
        raise ValueError(f"critic_grads: batch of {n} rows is not a multiple of microbatches={microbatches}")
    cut = lambda v: v.reshape((microbatches, n // microbatches) + v.shape[1:])  # noqa: E731
    if nets.augment:  # one augmentation key per slice
        keys = jax.random.split(key, microbatches)
    else:
        keys = jnp.broadcast_to(key, (microbatches,) + key.shape)

    def body(acc, xs):
        yy, b, k = xs
        (loss, q), g = grad_fn(group, yy, b, k)
        return jax.tree.map(jnp.add, acc, (loss, g)), q

    zero = (jnp.zeros((), jnp.float32), jax.tree.map(jnp.zeros_like, group))
    (loss, grads), q = jax.lax.scan(body, zero, (cut(y), jax.tree.map(cut, batch), keys))
    inv = 1.0 / microbatches
    q = jnp.moveaxis(q, 0, 1).reshape((q.shape[1], n))  # [k, N, B/k] -> [N, B]
    return (loss * inv, q), jax.tree.map(lambda x: x * inv, grads)
