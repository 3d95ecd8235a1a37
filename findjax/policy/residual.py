"""The residual policy at execution: frozen base action + learned residual, behind FIND's critic gate.

    policy = make_residual_policy(learner)        # learner = findjax.rl.redq.make_learner(cfg)
    a_exec, info = policy.act(params, obs, proprio, task, a_base, key, hparams, explore)

- ``explore`` (bool, traced, broadcast over the batch): True samples the residual from the tanh-Gaussian (collection),
  False takes its mean (evaluation), so training and evaluation workspaces can share one vmapped step.
- ``a_comb = clip(a_base + residual_scale * delta_range * u, low, high)`` (quaternion renormalised for ``ee_pose``),
  the gripper's term also times ``gripper_scale``.
- gate: execute ``a_comb`` where ``meanQ(x, a_comb) - meanQ(x, a_base) > gate_delta``, else ``a_base``;
  ``hparams.gate_on = 0`` executes ``a_comb`` always. ``residual_scale``, ``gripper_scale``, ``gate_delta``, ``gate_on`` are traced.
  Where the residual ``residual_scale * delta_range * u`` is exactly zero, ``a_base`` is executed and ``accepted``
  is False.

Works on any leading batch shape of ``obs`` / ``a_base`` (the learner's networks broadcast); pure and jittable.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from findjax.rl.config import residual_scales
from findjax.rl.networks import tanh_gaussian_sample
from findjax.rl.redq import Learner, LearnerParams, gate_select


class ActInfo(NamedTuple):
    a_comb: jax.Array     # base + residual, before the gate
    u: jax.Array          # the actor's unit residual in (-1, 1)^A
    accepted: jax.Array   # bool: the gate let a_comb through
    q_comb: jax.Array     # ensemble-mean Q at a_comb
    q_base: jax.Array     # ensemble-mean Q at a_base


class ResidualPolicy(NamedTuple):
    act: Callable[..., tuple[jax.Array, ActInfo]]
    gate: Callable[..., tuple[jax.Array, jax.Array, jax.Array, jax.Array]]


def make_residual_policy(learner: Learner) -> ResidualPolicy:
    def gate(params: LearnerParams, x, a_base, a_comb, gate_delta, gate_on):
        """-> (a_exec, accepted, q_comb, q_base). Both actions go through the critic in one call."""
        q = jnp.mean(learner.q_values(params.critic, jnp.stack([x, x]), jnp.stack([a_comb, a_base])), axis=0)
        q_comb, q_base = q[0], q[1]
        accepted = gate_select(q_comb, q_base, gate_delta, gate_on)
        a_exec = jnp.where(accepted[..., None], a_comb, a_base)
        return a_exec, accepted, q_comb, q_base

    def act(params: LearnerParams, obs, proprio, task, a_base, key, hparams, explore=True):
        a_base = jnp.asarray(a_base, jnp.float32)
        x = learner.features(params.encoder, params.lang, obs, proprio, task, None)
        mean, log_std = learner.actor_dist(params.actor, x, a_base)
        u_sample, _ = tanh_gaussian_sample(mean, log_std + jnp.log(hparams.explore_scale), key)
        explore = jnp.asarray(explore, bool)
        u = jnp.where(explore[..., None] if explore.ndim else explore, u_sample, jnp.tanh(mean))
        scales = residual_scales(hparams, learner.cfg.action_space.dim)
        a_comb = learner.combine(a_base, u, scales)
        _, accepted, q_comb, q_base = gate(params, x, a_base, a_comb, hparams.gate_delta, hparams.gate_on)
        # a residual that is exactly zero executes the base and opens no gate (renormalising a_comb's quaternion
        # can move it by a rounding error, which the critic's two values then differ by)
        dr = jnp.asarray(learner.cfg.action_space.delta_range, jnp.float32)
        accepted = accepted & jnp.any(scales * dr * u != 0, axis=-1)
        a_exec = jnp.where(accepted[..., None], a_comb, a_base)
        return a_exec, ActInfo(a_comb, u, accepted, q_comb, q_base)

    return ResidualPolicy(act, gate)
