"""Residual REDQ learner in pure JAX: ensemble critic, residual actor, automatic temperature, critic gate.

    learner = make_learner(cfg, encoder=enc)        # closes over the static LearnerConfig and the encoder
    hp = default_hparams(cfg)                       # traced hyperparameters
    state = learner.init(key, hp)                   # LearnerState (NamedTuple of arrays)
    state, metrics = learner.update(state, batch_fn, key, hp)   # batch_fn(key) -> Transition [B, ...]
    state, metrics = learner.update(state, batches, key, hp)    # or pre-sampled Transition [utd, B, ...]

``encoder=`` may be left out for ``cfg.encoder`` ``"image"`` or ``"identity"``; ``"state"`` (a function of the
simulator's scene vector) needs it passed in (:mod:`findjax.rl.encoders`).

One ``update`` call runs ``cfg.utd`` critic updates as a ``lax.scan``, with one actor + temperature update after
every ``cfg.actor_every`` of them (a nested scan, so no ``cond`` turns into both branches under ``vmap``). All of
``update``'s array arguments, ``hparams`` included, may carry a leading seed / sweep axis under ``jax.vmap``
(close over a ``batch_fn``: ``jax.vmap(lambda s, k, h: learner.update(s, batch_fn, k, h))``).

The residual (ResFiT): ``a_comb = clip(a_base + residual_scale * delta_range * u, low, high)`` with
``u = tanh(...)`` from the actor. The losses (REDQ's target, the critic's regression, the actor's Q + BC objective)
live in :mod:`findjax.rl.losses`; this module holds the state, the optimiser steps and the update schedule. With
``cfg.critic_microbatches = k`` each critic gradient is accumulated over k equal slices of the batch (the same
update, a k-th of the activations alive at once: for batches of tens of thousands of rows).

Data-parallel over devices (``make_learner(cfg, axis_name=...)``, run inside ``shard_map`` / ``pmap``): each device
holds a block of ``cfg.batch_size`` rows of the global minibatch (``D * cfg.batch_size`` rows in all); the critic,
actor and temperature gradients and the metrics are ``pmean``-ed over the axis before Adam, so every device applies
the same update to identical parameters and optimizer states. Since every device's loss is a mean over the same
number of rows, the averaged gradient is the gradient of the loss on the concatenated global batch. The policy's
noise is drawn for the whole global batch from the (replicated) key and each device takes its rows, and the
target's head subset comes from the same key everywhere, so an update on a given global batch equals the
single-device update on that batch up to float reduction order. Not the same: batches drawn by ``batch_fn``
(each device samples its own replay slice with ``fold_in(key, axis_index)``: a different global batch than one
device would draw), and the image encoder's random shifts (drawn per device, ``fold_in`` of the axis index).
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from findjax.rl import adam as adam_lib
from findjax.rl import losses as L
from findjax.rl import networks
from findjax.rl.config import ActionSpace, Hparams, LearnerConfig, default_hparams  # noqa: F401 (re-export)
from findjax.rl.encoders import Encoder, encoder_from_config
from findjax.rl.language import make_language_projection
from findjax.rl.losses import combine_actions, draw_heads  # noqa: F401 (re-export)
from findjax.rl.replay import Transition

Params = Any


class LearnerParams(NamedTuple):
    actor: Params
    critic: Params
    encoder: Params
    lang: Params


class CriticGroup(NamedTuple):
    """What the critic loss trains (and what has a Polyak target)."""

    critic: Params
    encoder: Params
    lang: Params


class LearnerState(NamedTuple):
    params: LearnerParams
    target: CriticGroup
    log_temp: jax.Array
    critic_opt: adam_lib.AdamState
    actor_opt: adam_lib.AdamState
    temp_opt: adam_lib.AdamState
    step: jax.Array        # int32, critic updates done
    actor_step: jax.Array  # int32, actor updates done


def gate_select(q_comb: jax.Array, q_base: jax.Array, gate_delta, gate_on) -> jax.Array:
    """True where the combined action is executed: ``q_comb - q_base > gate_delta``, or everywhere if gate off
    (``gate_on <= 0.5``). ``q_*`` are ensemble means; ``gate_delta`` and ``gate_on`` may be traced."""
    return (q_comb - q_base > gate_delta) | (jnp.asarray(gate_on) <= 0.5)


class Learner(NamedTuple):
    cfg: LearnerConfig
    init: Callable[..., LearnerState]          # (key, hparams=None) -> LearnerState
    update: Callable[..., tuple[LearnerState, dict]]
    features: Callable[..., jax.Array]        # (encoder_p, lang_p, obs, proprio, task, key=None) -> x
    actor_dist: Callable[..., tuple]          # (actor_p, x, a_base) -> (mean, log_std) pre-tanh
    sample_residual: Callable[..., tuple]     # (actor_p, x, a_base, key) -> (u, log_prob)
    mean_residual: Callable[..., jax.Array]   # (actor_p, x, a_base) -> u at the mean
    q_values: Callable[..., jax.Array]        # (critic_p, x, a) -> [num_q, ...]
    combine: Callable[..., jax.Array]         # (a_base, u, residual_scale) -> a_comb
    critic_loss: Callable[..., tuple]         # (group, target_y, batch, key) -> (loss, q)
    critic_target: Callable[..., jax.Array]   # (state, batch, key, hparams) -> y [B]
    actor_loss: Callable[..., tuple]          # (params, log_temp, batch, key, hparams) -> (loss, aux)
    critic_step: Callable[..., tuple]         # (state, batch, key, hparams) -> (state, metrics)
    actor_step: Callable[..., tuple]          # (state, batch, key, hparams) -> (state, metrics)


def polyak(target: Params, online: Params, tau) -> Params:
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def make_learner(cfg: LearnerConfig = LearnerConfig(), axis_name=None, encoder: Encoder | None = None) -> Learner:
    """The learner's pure functions. ``axis_name`` (default None: one device): average gradients and metrics over
    that mapped axis (see the module docstring); ``cfg.batch_size`` is then the rows per device. ``encoder``: the
    observation encoder (default: the one ``cfg`` names; ``cfg.encoder='state'`` needs it passed in)."""
    A = cfg.action_space.dim
    enc = encoder_from_config(cfg) if encoder is None else encoder
    lang = make_language_projection(cfg.lang_dim)
    x_dim = enc.feature_dim + cfg.proprio_dim + lang.out_dim
    actor_net = networks.make_residual_actor(
        x_dim + A, A, cfg.hidden, layer_norm=cfg.actor_layer_norm, init_std=cfg.init_std,
        log_std_min=cfg.log_std_min, log_std_max=cfg.log_std_max, fixed_std=cfg.fixed_std)
    critic_net = networks.make_critic(x_dim, A, cfg.hidden, cfg.num_q, layer_norm=cfg.critic_layer_norm,
                                      compute_dtype=None if cfg.critic_dtype == "float32" else cfg.critic_dtype)
    nets = L.Nets(cfg, enc, lang, actor_net, critic_net, axis_name)
    opt = adam_lib.adam(b1=cfg.adam_b1, b2=cfg.adam_b2, eps=cfg.adam_eps)
    G, K = cfg.utd // cfg.actor_every, cfg.actor_every
    sharded = axis_name is not None

    def _mean(tree):  # over devices (identity on one)
        return jax.lax.pmean(tree, axis_name) if sharded else tree

    # ---- pieces ------------------------------------------------------------------------------------------------
    def features(encoder_p, lang_p, obs, proprio, task, key=None):
        return L.features(nets, encoder_p, lang_p, obs, proprio, task, key)

    def actor_dist(actor_p, x, a_base):
        return L.actor_dist(nets, actor_p, x, a_base)

    def sample_residual(actor_p, x, a_base, key):
        mean, log_std = actor_dist(actor_p, x, a_base)
        return actor_net.sample(mean, log_std, key)

    def mean_residual(actor_p, x, a_base):
        return actor_net.mode(actor_dist(actor_p, x, a_base)[0])

    def combine(a_base, u, residual_scale):
        return L.combine_actions(cfg.action_space, a_base, u, residual_scale)

    def init(key, hparams: Hparams | None = None):
        hp = default_hparams(cfg) if hparams is None else hparams
        k_actor, k_critic, k_enc, k_lang = jax.random.split(key, 4)
        params = LearnerParams(actor_net.init(k_actor), critic_net.init(k_critic), enc.init(k_enc), lang.init(k_lang))
        group = CriticGroup(params.critic, params.encoder, params.lang)
        log_temp = jnp.log(jnp.asarray(hp.init_temperature, jnp.float32))
        zero = jnp.zeros((), jnp.int32)
        target = jax.tree.map(jnp.copy, group)  # own buffers, so the state can be donated
        return LearnerState(params, target, log_temp, opt.init(group), opt.init(params.actor), opt.init(log_temp),
                            zero, zero)

    # ---- critic ------------------------------------------------------------------------------------------------
    def critic_target(state, batch, key, hp):
        k_aug, k_pi, k_sub = jax.random.split(key, 3)
        return L.critic_target(nets, state.params, state.target, state.log_temp, batch, k_aug, k_pi, k_sub, hp)

    def critic_loss(group, y, batch, key):
        return L.critic_loss(nets, group, y, batch, key)

    def critic_step(state, batch, key, hp):
        return _critic_step(state, batch, jax.random.split(key, 4), hp)

    def _critic_step(state, batch, keys, hp):
        # keys [4]: target augmentation, next-action sample, target-head subset, online augmentation (one split
        # per step: on a GPU the update is launch-bound, and every split is a kernel)
        p = state.params
        y = L.critic_target(nets, p, state.target, state.log_temp, batch, keys[0], keys[1], keys[2], hp)
        k_aug = L.device_key(nets, keys[3]) if nets.augment else keys[3]
        group = CriticGroup(p.critic, p.encoder, p.lang)
        (loss, q), grads = L.critic_grads(nets, group, y, batch, k_aug, cfg.critic_microbatches)
        grads = _mean(grads)
        updates, copt = opt.update(grads, state.critic_opt, group, lr=hp.critic_lr,
                                   weight_decay=hp.critic_weight_decay if cfg.use_weight_decay else 0.0,
                                   max_grad_norm=hp.max_grad_norm if cfg.use_grad_clip else None)
        group = adam_lib.apply_updates(group, updates)
        target = polyak(state.target, group, hp.tau)
        state = state._replace(params=p._replace(critic=group.critic, encoder=group.encoder, lang=group.lang),
                               target=target, critic_opt=copt, step=state.step + 1)
        metrics = _mean({"critic_loss": loss, "q_mean": jnp.mean(q), "target_mean": jnp.mean(y)})
        if cfg.use_grad_clip:
            metrics["critic_grad_norm"] = adam_lib.global_norm(grads)
        return state, metrics

    # ---- actor and temperature ---------------------------------------------------------------------------------
    def actor_loss(params, log_temp, batch, key, hp):
        k_aug, k_pi = jax.random.split(key)
        return L.actor_loss(nets, params, log_temp, batch, k_aug, k_pi, hp)

    def actor_step(state, batch, key, hp):
        return _actor_step(state, batch, jax.random.split(key), hp)

    def _actor_step(state, batch, keys, hp):
        p = state.params

        def loss_of_actor(actor_p):
            return L.actor_loss(nets, p._replace(actor=actor_p), state.log_temp, batch, keys[0], keys[1], hp)

        (loss, aux), grads = jax.value_and_grad(loss_of_actor, has_aux=True)(p.actor)
        grads = _mean(grads)
        warm = state.step >= hp.actor_warmup  # critic updates so far: the actor waits for a trained critic
        updates, aopt = opt.update(grads, state.actor_opt, p.actor, lr=jnp.where(warm, hp.actor_lr, 0.0),
                                   weight_decay=hp.actor_weight_decay if cfg.use_weight_decay else 0.0,
                                   max_grad_norm=hp.max_grad_norm if cfg.use_grad_clip else None)
        actor_p = adam_lib.apply_updates(p.actor, updates)
        entropy = _mean(-jnp.mean(aux["log_prob"]))  # global-batch entropy: the same temperature step everywhere
        log_temp, topt = state.log_temp, state.temp_opt
        if cfg.learn_temperature:
            gap = jax.lax.stop_gradient(entropy - hp.target_entropy)
            g_temp = jnp.exp(log_temp) * gap  # d/d log_temp of exp(log_temp) * (entropy - target)
            t_updates, topt = opt.update(g_temp, topt, log_temp, lr=jnp.where(warm, hp.temp_lr, 0.0))
            log_temp = log_temp + t_updates
        state = state._replace(params=p._replace(actor=actor_p), log_temp=log_temp, actor_opt=aopt,
                               temp_opt=topt, actor_step=state.actor_step + 1)
        metrics = {"actor_loss": _mean(loss), "entropy": entropy, "temperature": jnp.exp(log_temp),
                   "q_pi": _mean(jnp.mean(aux["q_pi"])), "residual_abs": _mean(aux["residual_abs"]),
                   "bc": _mean(jnp.mean(aux["bc"]))}
        return state, metrics

    # ---- one update call: utd critic steps, an actor step after every actor_every ---------------------------------
    def update(state, batches, key, hp):
        sampled = callable(batches)
        if not sampled:
            if not isinstance(batches, Transition):
                raise TypeError("update: batches must be a Transition [utd, B, ...] or a callable key -> Transition")
            if batches.reward.ndim != 2 or batches.reward.shape[0] != cfg.utd:
                raise ValueError(f"update: pre-sampled batches need field 'reward' of shape [utd={cfg.utd}, B], "
                                 f"got {batches.reward.shape}")
            batches = jax.tree.map(lambda x: x.reshape((G, K) + x.shape[1:]), batches)
        # every key of the call in one split: [G, K + 1, 5] = per step (batch, then the step's 4 keys)
        keys = jax.random.split(key, G * (K + 1) * 5)
        keys = keys.reshape((G, K + 1, 5) + keys.shape[1:])

        def critic_body(st, xs):
            k, b = xs
            if sampled:
                b = batches(L.device_key(nets, k[0]))  # each device draws from its own replay slice
            return _critic_step(st, b, k[1:], hp)

        def group_body(st, xs):
            k, b = xs
            st, cm = jax.lax.scan(critic_body, st, (k[:K], b), unroll=min(cfg.scan_unroll, K))
            k_actor = k[K]
            if sampled:
                b_actor = batches(L.device_key(nets, k_actor[0]))
            else:
                b_actor = jax.tree.map(lambda x: x[-1], b)  # the group's last minibatch (as RLPD)
            st, am = _actor_step(st, b_actor, k_actor[1:3], hp)
            return st, (cm, am)

        xs = (keys, None if sampled else batches)
        state, (cm, am) = jax.lax.scan(group_body, state, xs)
        metrics = {k: jnp.mean(v) for k, v in cm.items()}
        metrics.update({k: jnp.mean(v) for k, v in am.items()})
        return state, metrics

    return Learner(cfg, init, update, features, actor_dist, sample_residual, mean_residual, critic_net.apply,
                   combine, critic_loss, critic_target, actor_loss, critic_step, actor_step)


__all__ = ["ActionSpace", "CriticGroup", "Hparams", "Learner", "LearnerConfig", "LearnerParams", "LearnerState",
           "combine_actions", "default_hparams", "draw_heads", "gate_select", "make_learner", "polyak"]
