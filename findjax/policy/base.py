"""The default frozen base policy: the scripted expert with the errors a learned policy makes.

The stand-in for the paper's fine-tuned pi0.5 (about 55 % mean success over the eight tasks, some tasks easy,
some hard). Its imperfection is configuration (``Imperfection``), seeded, and of four kinds:

- systematic offset: every waypoint of a task's episode is shifted by a fixed per-task vector (a perception bias
  of that task: the policy reaches consistently a little to one side), magnitude ``bias_m[task]`` in a direction
  drawn once from ``seed`` (``task_bias``);
- per-episode jitter: an extra shift drawn per episode (std ``jitter_m[task]`` per horizontal axis), so outcomes
  vary episode to episode rather than all failing or all passing;
- timing: with probability ``early_release[task]`` an episode opens the gripper ``early_dz`` above the place
  point (a premature release: the object drops and may tumble or miss);
- noise: Gaussian noise of std ``noise_m`` on every commanded position.

``Imperfection.perfect()`` turns all of them off, giving the scripted expert itself.

The default mix is mostly systematic, so that a residual can learn it from a few hundred episodes, as the paper's
residual did for pi0.5. ``Imperfection.jitter_dominant()`` puts most of the offset in the per-episode jitter
(6-10 mm per axis beside biases of 8-16 mm); there only the per-task bias is learnable at this scale
(experiments/NOTES.md, "Which of the base policy's errors a residual can learn").
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from findjax.policy import scripted as S

# task order: into_bowl, out_of_bowl, stack, unstack, open, close, hang, unhang
DEFAULT_BIAS = (0.015, 0.018, 0.014, 0.010, 0.010, 0.008, 0.010, 0.006)
DEFAULT_JITTER = (0.002, 0.0016, 0.002, 0.0016, 0.0016, 0.0012, 0.0016, 0.0016)  # a fifth of jitter_dominant's
DEFAULT_EARLY = (0.25, 0.2, 0.35, 0.2, 0.3, 0.2, 0.3, 0.2)
# Imperfection.jitter_dominant(): most of the offset drawn per episode
JITTER_DOMINANT_BIAS = (0.012, 0.010, 0.016, 0.010, 0.010, 0.008, 0.010, 0.008)
JITTER_DOMINANT_JITTER = (0.010, 0.008, 0.010, 0.008, 0.008, 0.006, 0.008, 0.008)


class Imperfection(NamedTuple):
    bias_m: tuple = DEFAULT_BIAS
    jitter_m: tuple = DEFAULT_JITTER
    early_release: tuple = DEFAULT_EARLY
    early_dz: float = 0.05
    noise_m: float = 0.003
    seed: int = 0

    @staticmethod
    def perfect() -> "Imperfection":
        z8 = (0.0,) * 8
        return Imperfection(bias_m=z8, jitter_m=z8, early_release=z8, noise_m=0.0)

    @staticmethod
    def jitter_dominant() -> "Imperfection":
        """Most of the offset drawn per episode (from the config:
        ``--set train.imperfection.bias_m=[...]`` and ``jitter_m`` with ``JITTER_DOMINANT_*``)."""
        return Imperfection(bias_m=JITTER_DOMINANT_BIAS, jitter_m=JITTER_DOMINANT_JITTER)


class BaseState(NamedTuple):
    expert: S.ExpertState
    offset: jax.Array  # [3] this episode's shift of every waypoint
    early: jax.Array  # bool: this episode releases early

    def executed(self, proposed, executed) -> "BaseState":
        """See ``ExpertState.executed``: waypoints count as reached against the executed command."""
        return self._replace(expert=self.expert.executed(proposed, executed))

    def in_phase_with(self, other: "BaseState") -> "BaseState":
        """This policy at ``other``'s place in the task (its plan's waypoint, hold and rest counters), keeping this
        episode's own errors (offset, early release). Relabelling demonstrations of the scripted expert uses it:
        the base action at a recorded step is what this policy commands at the phase the demonstrator was in."""
        return self._replace(expert=other.expert)


def _bias_dirs(seed: int) -> jax.Array:
    """[8, 3] one fixed horizontal direction per task (the policy's systematic error)."""
    ang = jax.random.uniform(jax.random.PRNGKey(seed), (8,), minval=0, maxval=2 * jnp.pi)
    return jnp.stack([jnp.cos(ang), jnp.sin(ang), jnp.zeros_like(ang)], -1)


def task_bias(imp: Imperfection) -> jax.Array:
    """[8, 3] each task's systematic offset (metres): the part of an episode's shift that is the same in every
    episode of the task, and so the part a residual that knows only the task could cancel."""
    return jnp.asarray(imp.bias_m, jnp.float32)[:, None] * _bias_dirs(imp.seed)


def release_early(wps, n, dz):
    """A plan with a premature release: the last lowering before the hand lets go (the last closed waypoint before
    the first open one after a grasp) becomes an open command ``dz`` higher. A loosened-grip step (``S.RELAX``)
    between them is replaced as well, or the hand would close again on the object it dropped. Plans without a
    release are returned unchanged."""
    wps = jnp.asarray(wps)
    g = wps[:, 7]
    k = jnp.arange(S.K)
    held = g >= 0.5  # closed or loosened: the object is still in the hand
    release = ~held & jnp.roll(held, 1) & (k > 2) & (k < n)
    first = jnp.argmax(release)
    lower = jnp.max(jnp.where((g == S.CLOSED) & (k < first), k, 0))
    w_low = wps[lower].at[2].add(dz).at[7].set(S.OPEN)
    early = jnp.any(release) & (k >= lower) & (k < first)
    return jnp.where(early[:, None], w_low, wps)


def make_base_policy(imp: Imperfection = Imperfection(), cfg: S.ExpertConfig = S.ExpertConfig()):
    """Returns (reset(key, task, z) -> BaseState, act(state, z, key) -> (action [8], state)), per workspace."""
    bias = task_bias(imp)
    jitter = jnp.asarray(imp.jitter_m, jnp.float32)
    early_p = jnp.asarray(imp.early_release, jnp.float32)

    def reset(key, task, z) -> BaseState:
        k_j, k_e = jax.random.split(key)
        t = jnp.clip(task, 0, 7)
        j = jitter[t] * jax.random.normal(k_j, (3,)) * jnp.array([1.0, 1.0, 0.0])
        return BaseState(S.expert_reset(task, z), bias[t] + j, jax.random.uniform(k_e) < early_p[t])

    def act(st: BaseState, z, key):
        ex = st.expert
        p = S.plan(cfg, ex, z)
        wps = p.wps.at[:, :3].add(st.offset)
        wps = jnp.where(st.early, release_early(wps, p.n, imp.early_dz), wps)
        action, ex = S.follow(cfg, ex, p._replace(wps=wps), z)
        noise = imp.noise_m * jax.random.normal(key, (3,))
        action = action.at[:3].add(noise)
        return action, st._replace(expert=ex)

    # jitted so that every program built from this pair (a training chunk, an evaluator, a relabelling) reuses one
    # trace of the scripted policy (~1.5-2 s of Python each on CPU); XLA inlines them, the programs are unchanged
    return jax.jit(reset), jax.jit(act)
