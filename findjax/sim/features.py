"""Features of the scene-state vector z for the learner: object poses relative to the gripper, and proprioception.

The learner's ``"state"`` encoder applies :func:`state_features` to z (``findjax.train.encoding`` builds it);
:func:`proprio_from_z` is the simulation's proprioception input (``LearnerConfig.proprio_dim = Z_PROPRIO_DIM``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from findjax.sim import scene as L

STATE_FEATURE_NAMES = (
    [f"cube_a_rel_{c}" for c in "xyz"] + [f"cube_b_rel_{c}" for c in "xyz"] + [f"mug_rel_{c}" for c in "xyz"]
    + [f"cube_a_quat_{c}" for c in "wxyz"] + [f"cube_b_quat_{c}" for c in "wxyz"] + [f"mug_quat_{c}" for c in "wxyz"]
    + ["drawer_opening", "gripper_opening"] + list(L.FLAG_NAMES)
)
STATE_FEATURE_SIZE = len(STATE_FEATURE_NAMES)  # 9 + 12 + 2 + 27 = 50
Z_PROPRIO_DIM = 4  # proprio_from_z: ee_pos (3) + gripper_opening (1)


def state_features(z: jax.Array) -> jax.Array:
    """``z [..., Z_SIZE] -> [..., STATE_FEATURE_SIZE]``: poses relative to the gripper, openings, relation flags.

    Order (see ``STATE_FEATURE_NAMES``): cube A, cube B, mug positions minus ``ee_pos``; their quaternions (wxyz);
    drawer opening; gripper opening; the 27 relation flags of z in layout order.
    """
    if z.shape[-1] != L.Z_SIZE:
        raise ValueError(f"state_features: z must have last dimension Z_SIZE={L.Z_SIZE}, got shape {z.shape}")
    ee = z[..., L.EE_POS]
    return jnp.concatenate([
        z[..., L.CUBE_A_POS] - ee, z[..., L.CUBE_B_POS] - ee, z[..., L.MUG_POS] - ee,
        z[..., L.CUBE_A_QUAT], z[..., L.CUBE_B_QUAT], z[..., L.MUG_QUAT],
        z[..., L.DRAWER_OPENING:L.DRAWER_OPENING + 1], z[..., L.GRIPPER_OPENING:L.GRIPPER_OPENING + 1],
        z[..., L.FLAG0:L.Z_SIZE],
    ], axis=-1)


def proprio_from_z(z: jax.Array) -> jax.Array:
    """Simulation proprioception ``[ee_pos (3), gripper_opening (1)]`` (``Z_PROPRIO_DIM`` values)."""
    return jnp.concatenate([z[..., L.EE_POS], z[..., L.GRIPPER_OPENING:L.GRIPPER_OPENING + 1]], axis=-1)
