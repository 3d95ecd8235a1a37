"""Configuration of the residual REDQ learner: static config (shapes, loop lengths) and traced hyperparameters.

Two kinds of setting, kept apart on purpose:

- :class:`LearnerConfig` (frozen, hashable) is closed over by ``make_learner``: network sizes, ensemble size, UTD,
  which encoder, the action space. Changing it means a new compile.
- :class:`Hparams` is a NamedTuple of float32 scalars that crosses the jit boundary: learning rates, discount,
  Polyak rate, ``residual_scale`` (and ``gripper_scale``), ``gate_delta``, ``gate_on``, target entropy, offline fraction, weight decay,
  clipping. ``jax.vmap`` over a stacked ``Hparams`` runs a sweep in one call.

Every default names its source in :data:`SOURCES`. REDQ = Chen, Wang, Zhou, Ross, "Randomized Ensembled Double
Q-Learning", ICLR 2021. RLPD = Ball, Smith, Kostrikov, Levine, "Efficient Online RL with Offline Data", ICML 2023.
ResFiT = Ankile et al., "Residual Off-Policy RL for Finetuning Behavior Cloning Policies", 2025. SAC = Haarnoja et al.
2018. DrQ = Kostrikov, Yarats, Fergus 2020. FIND = the paper this project mirrors (docs/DESIGN.md).
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp

# ---------------------------------------------------------------------------------------------------------------
# action spaces
# ---------------------------------------------------------------------------------------------------------------
ACTION_KINDS = ("ee_pose", "joint_velocity", "box")

# Default end-effector position box (metres, world frame of the simulated workspace, robot base at the origin).
# The simulator's own workspace box should be passed to ``ee_pose_space`` where it is known.
DEFAULT_EE_POS_LOW = (0.20, -0.45, 0.00)
DEFAULT_EE_POS_HIGH = (0.85, 0.45, 0.60)


@dataclasses.dataclass(frozen=True)
class ActionSpace:
    """Per-dimension bounds of the base policy's action space, which the residual acts in.

    ``kind="ee_pose"``: 8-D ``[x, y, z, qw, qx, qy, qz, gripper]``; the quaternion (dims 3:7) is renormalised after
    the residual is added. ``kind="joint_velocity"``: openpi DROID's 7 joint velocities + gripper. ``kind="box"``:
    any box, no post-processing. ``delta_range``: action units of one unit of the actor's tanh output, so the
    largest correction per dimension is ``residual_scale * delta_range`` (default: half the bound width).
    """

    kind: str
    low: tuple[float, ...]
    high: tuple[float, ...]
    delta_range: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.kind not in ACTION_KINDS:
            raise ValueError(f"ActionSpace.kind must be one of {ACTION_KINDS}, got {self.kind!r}")
        low, high = tuple(float(x) for x in self.low), tuple(float(x) for x in self.high)
        if len(low) != len(high) or not low:
            raise ValueError(f"ActionSpace.low/high must have the same non-zero length, got {len(low)}, {len(high)}")
        if any(not (math.isfinite(a) and math.isfinite(b) and a < b) for a, b in zip(low, high)):
            raise ValueError(f"ActionSpace.low must be finite and < high in every dimension: low={low}, high={high}")
        if self.kind == "ee_pose" and len(low) != 8:
            raise ValueError(f"ActionSpace(kind='ee_pose') needs 8 dims (xyz, quat wxyz, gripper), got {len(low)}")
        dr = self.delta_range
        dr = tuple(0.5 * (b - a) for a, b in zip(low, high)) if dr is None else tuple(float(x) for x in dr)
        if len(dr) != len(low) or any(not (math.isfinite(x) and x >= 0) for x in dr):
            raise ValueError(f"ActionSpace.delta_range must be {len(low)} finite values >= 0, got {dr}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "delta_range", dr)

    @property
    def dim(self) -> int:
        return len(self.low)

    @property
    def renormalise_quat(self) -> bool:
        return self.kind == "ee_pose"


# The residual's range on the quaternion's components (action units per unit of the actor's output). Half the
# bound width (1.0) let an untrained actor, following its critic's still random action gradient, drive the
# quaternion's components near their limit within ~200 actor updates, turning the hand by degrees, and grasps
# failed (H100 sweep: success 0.58 -> 0.15 in 51k online steps); the simulated base policy's errors
# are positional, and 0.05 bounds the turn at the default residual scale 0.1 to about half a degree.
EE_QUAT_DELTA_RANGE = 0.05


def ee_pose_space(pos_low=DEFAULT_EE_POS_LOW, pos_high=DEFAULT_EE_POS_HIGH, delta_range=None) -> ActionSpace:
    """The simulation's 8-D action: ee position inside the workspace box, unit quaternion wxyz, gripper in [0, 1].
    Default ``delta_range``: half the box on position, ``EE_QUAT_DELTA_RANGE`` on the quaternion, 0.5 on the
    gripper."""
    if delta_range is None:
        delta_range = tuple(0.5 * (b - a) for a, b in zip(pos_low, pos_high)) + (EE_QUAT_DELTA_RANGE,) * 4 + (0.5,)
    return ActionSpace("ee_pose", tuple(pos_low) + (-1.0,) * 4 + (0.0,), tuple(pos_high) + (1.0,) * 4 + (1.0,),
                       delta_range)


def droid_joint_velocity_space(max_joint_velocity: float = 1.0, delta_range=None) -> ActionSpace:
    """openpi ``pi05_droid``'s 8-D action: 7 joint velocities in [-v, v] (DROID's normalised units) + gripper [0, 1]."""
    v = float(max_joint_velocity)
    return ActionSpace("joint_velocity", (-v,) * 7 + (0.0,), (v,) * 7 + (1.0,), delta_range)


def box_space(low, high, delta_range=None) -> ActionSpace:
    return ActionSpace("box", tuple(low), tuple(high), delta_range)


# ---------------------------------------------------------------------------------------------------------------
# static learner configuration
# ---------------------------------------------------------------------------------------------------------------
ENCODER_KINDS = ("state", "image", "identity")
CRITIC_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    action_space: ActionSpace = dataclasses.field(default_factory=ee_pose_space)
    # observation side
    encoder: str = "state"                        # "state" (z -> object poses rel. gripper), "image", "identity"
    obs_dim: int = 0                              # identity encoder: feature size of the raw obs
    image_shape: tuple[int, int, int, int] = (2, 64, 64, 3)  # image encoder: (views, H, W, C) uint8
    image_channels: tuple[int, ...] = (32, 32, 32, 32)       # DrQ's encoder: 4 conv layers of 32 channels
    image_strides: tuple[int, ...] = (2, 1, 1, 1)
    image_feature_dim: int = 50                   # DrQ: linear -> 50, LayerNorm, tanh
    image_shift: int = 4                          # DrQ random shift: pad 4, random crop
    proprio_dim: int = 4                          # sim default: ee position (3) + gripper opening (1)
    lang_dim: int = 32                            # trainable projection of the frozen 384-D SBERT embedding; 0 = off
    num_tasks: int = 8
    # networks
    hidden: tuple[int, ...] = (256, 256)
    critic_layer_norm: bool = True
    critic_dtype: str = "float32"                 # the critic's matmuls and activations: "float32" or "bfloat16"
                                                  # (parameters, optimizer, LayerNorm moments and Q stay float32)
    actor_layer_norm: bool = False
    num_q: int = 10
    num_min_q: int = 2
    init_std: float = 0.05
    fixed_std: float | None = None
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    # update schedule
    batch_size: int = 256
    utd: int = 20                                 # critic updates per ``update`` call
    actor_every: int = 20                         # one actor + temperature update per this many critic updates
    scan_unroll: int = 1                          # critic steps per iteration of the update's scan (lax.scan's
                                                  # unroll): fewer loop iterations, a longer compile; same numbers
    critic_microbatches: int = 1                  # each critic gradient accumulated over this many equal slices of
                                                  # the batch: the same update, a k-th of the activations at once
    backup_entropy: bool = True
    learn_temperature: bool = True
    use_weight_decay: bool = False                # apply Hparams.*_weight_decay (AdamW); off: plain Adam
    use_grad_clip: bool = False                   # apply Hparams.max_grad_norm (global-norm clipping)
    adam_b1: float = 0.9
    adam_b2: float = 0.999
    adam_eps: float = 1e-8

    def __post_init__(self):
        def need(cond, msg):
            if not cond:
                raise ValueError(f"LearnerConfig: {msg}")

        need(isinstance(self.action_space, ActionSpace), "action_space must be an ActionSpace")
        need(self.encoder in ENCODER_KINDS, f"encoder must be one of {ENCODER_KINDS}, got {self.encoder!r}")
        need(self.encoder != "identity" or self.obs_dim > 0, "encoder='identity' needs obs_dim > 0")
        need(len(self.image_shape) == 4 and all(int(s) > 0 for s in self.image_shape),
             f"image_shape must be (views, H, W, C), got {self.image_shape}")
        need(len(self.image_channels) == len(self.image_strides) and len(self.image_channels) > 0,
             "image_channels and image_strides must have the same non-zero length")
        need(self.proprio_dim >= 0 and self.lang_dim >= 0 and self.num_tasks > 0,
             "proprio_dim, lang_dim >= 0 and num_tasks > 0")
        need(len(self.hidden) > 0 and all(h > 0 for h in self.hidden), f"hidden must be positive, got {self.hidden}")
        need(self.num_q >= 1 and 1 <= self.num_min_q <= self.num_q,
             f"need 1 <= num_min_q <= num_q, got num_min_q={self.num_min_q}, num_q={self.num_q}")
        need(self.batch_size > 0 and self.utd > 0 and self.actor_every > 0, "batch_size, utd, actor_every > 0")
        need(self.critic_dtype in CRITIC_DTYPES, f"critic_dtype must be one of {CRITIC_DTYPES}, got "
             f"{self.critic_dtype!r}")
        need(self.scan_unroll >= 1, f"scan_unroll must be >= 1, got {self.scan_unroll}")
        need(self.critic_microbatches >= 1 and self.batch_size % self.critic_microbatches == 0,
             f"batch_size ({self.batch_size}) must be a multiple of critic_microbatches ({self.critic_microbatches})")
        need(self.utd % self.actor_every == 0, f"utd ({self.utd}) must be a multiple of actor_every "
             f"({self.actor_every})")

    @property
    def act_dim(self) -> int:
        return self.action_space.dim


class Hparams(NamedTuple):
    """Traced hyperparameters (float32 scalars, or stacked along a leading axis for a vmapped sweep)."""

    critic_lr: jnp.ndarray          # also trains the encoder and the language projection
    actor_lr: jnp.ndarray
    temp_lr: jnp.ndarray
    gamma: jnp.ndarray
    tau: jnp.ndarray                # Polyak: target <- (1 - tau) target + tau online
    target_entropy: jnp.ndarray
    residual_scale: jnp.ndarray     # alpha in a_comb = clip(a_base + alpha * delta)
    gripper_scale: jnp.ndarray      # the gripper (last) dimension's residual is alpha * gripper_scale * delta
    gate_delta: jnp.ndarray         # execute a_comb only where meanQ(a_comb) - meanQ(a_base) > gate_delta
    gate_on: jnp.ndarray            # 1.0 gate on, 0.0 always execute a_comb
    offline_fraction: jnp.ndarray   # share of each batch drawn from the demonstrations
    critic_weight_decay: jnp.ndarray  # used where LearnerConfig.use_weight_decay
    actor_weight_decay: jnp.ndarray
    max_grad_norm: jnp.ndarray      # used where LearnerConfig.use_grad_clip; inf = no clipping
    init_temperature: jnp.ndarray   # read by ``init`` only (so a sweep can vmap it too)
    actor_warmup: jnp.ndarray       # critic updates before the actor (and temperature) start to move
    explore_scale: jnp.ndarray      # multiplies the actor's std (fixed or learned) for the residual sampled while
                                    # collecting; 1: as configured (the actor loss and the target use the std itself)
    bc_weight: jnp.ndarray          # TD3+BC term in the actor loss: weight of the squared distance, in residual
                                    # units, from the demonstrated action (clipped to what the residual can reach
                                    # from the row's base action) on the batch's offline rows; 0: off


def default_hparams(cfg: LearnerConfig | None = None, **overrides) -> Hparams:
    """Defaults (see SOURCES); ``overrides`` replace fields by name. Every field becomes a float32 array."""
    cfg = cfg or LearnerConfig()
    values = dict(
        critic_lr=3e-4, actor_lr=3e-4, temp_lr=3e-4, gamma=0.99, tau=0.005,
        target_entropy=-0.5 * cfg.act_dim, residual_scale=0.1, gripper_scale=1.0, gate_delta=0.0, gate_on=1.0,
        offline_fraction=0.5, critic_weight_decay=0.0, actor_weight_decay=0.0, max_grad_norm=float("inf"),
        init_temperature=0.01, actor_warmup=0.0, explore_scale=1.0, bc_weight=0.0,
    )
    unknown = set(overrides) - set(values)
    if unknown:
        raise ValueError(f"default_hparams: unknown field(s) {sorted(unknown)}; known: {list(Hparams._fields)}")
    values.update(overrides)
    return Hparams(**{k: jnp.asarray(values[k], jnp.float32) for k in Hparams._fields})


def residual_scales(hp: Hparams, dim: int) -> jnp.ndarray:
    """The residual's scale per action dimension, ``[dim]``: ``residual_scale`` everywhere, times ``gripper_scale``
    on the last dimension (the gripper of both the ``ee_pose`` and the ``joint_velocity`` action). Times
    ``delta_range``: the largest correction per dimension."""
    gain = jnp.ones((dim,), jnp.float32).at[-1].set(hp.gripper_scale)
    return hp.residual_scale * gain


SOURCES = {
    "num_q": "REDQ: ensemble N = 10 (also RLPD's num_qs = 10, ResFiT's 10-head critic, FIND's 10 Q heads)",
    "num_min_q": "REDQ: in-target minimisation over M = 2 heads drawn without replacement (RLPD num_min_qs = 2)",
    "utd": "REDQ: update-to-data ratio G = 20 (RLPD utd_ratio = 20)",
    "actor_every": "REDQ: one policy update per G critic updates (RLPD: one actor update per UTD block)",
    "hidden": "REDQ / RLPD: two hidden layers of 256",
    "critic_layer_norm": "RLPD: LayerNorm in the critic (ResFiT uses it too and ablates it)",
    "critic_dtype": "findjax: float32; bfloat16 halves the critic's activation traffic (BENCHMARKS.md, 'Learner: "
                    "samples per second against the batch')",
    "batch_size": "REDQ / RLPD: 256",
    "critic_lr/actor_lr/temp_lr": "REDQ / RLPD: 3e-4, Adam",
    "actor_warmup": "ResFiT: 10k critic-only updates before the actor trains (default 0 here, as REDQ / RLPD)",
    "explore_scale": "findjax: 1 (the configured std, ResFiT's 0.05); traced so a sweep can widen the collection "
                     "noise without a new program",
    "bc_weight": "TD3+BC (Fujimoto & Gu 2021): a behaviour-cloning term beside the actor's Q; default 0 (off), "
                 "as REDQ, RLPD, ResFiT and FIND train the actor on Q alone",
    "gamma": "REDQ / RLPD: 0.99",
    "tau": "REDQ / RLPD: Polyak 0.005",
    "target_entropy": "RLPD: -|A| / 2 (REDQ and SAC use -|A|)",
    "init_temperature": "findjax: 0.01, learned (SAC's automatic tuning). RLPD starts at 1.0 for dense rewards; "
                        "with FIND's sparse 0/1 judge reward an entropy bonus of 1.0 per step would swamp it",
    "backup_entropy": "RLPD / SAC: the entropy term enters the target",
    "offline_fraction": "RLPD: symmetric sampling, 50% offline / 50% online",
    "residual zero init": "ResFiT: the residual's last layer starts at zero, so the first policy equals the base",
    "init_std": "ResFiT: small exploration noise, a std of 0.025-0.05 of the action range; 0.05 here (learned)",
    "residual_scale": "findjax's default 0.1 of each dim's delta_range (ResFiT bounds the residual by a scale)",
    "gripper_scale": "findjax: 1 (the gripper bounded like every other dimension); traced, so a sweep can widen the "
                     "gripper's reach alone (experiments/RESULTS.md, 'FIND at scale')",
    "gate_delta": "FIND: gate threshold delta; 0.0 here, a sweepable value",
    "image encoder": "DrQ: 4 conv 3x3 layers of 32 channels (stride 2, 1, 1, 1), linear 50, LayerNorm, tanh; "
                     "random shift of 4 pixels",
    "lang_dim": "findjax's choice (FIND: trainable projection of the frozen Sentence-BERT embedding)",
}
