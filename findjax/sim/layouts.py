"""Fresh scene layouts: jittable sampling of object poses and the drawer, used at start and for scene recovery.

``sample_layout(key, cfg) -> object_qpos [22]`` = qpos[9:] of the workspace model: drawer opening (1), then
cube_a, cube_b and the mug as free joints (position 3 + quaternion 4 each). A layout is one of a few discrete
arrangements (cubes on the table, in the bowl, stacked, on the cabinet; mug on the table or hanging on the tree;
drawer closed, open or part open) with continuous poses. Objects on the table are placed without overlap by
drawing ``num_candidates`` sets of positions and keeping the first set that is clear (a fixed-size,
branch-free rejection sampler); objects start at rest, exactly on their support.

Regions (world frame, metres): cubes on the table x in [0.33, 0.53], y in [-0.08, 0.12]; mug on the table
x in [0.33, 0.47], y in [-0.06, 0.10], handle towards +y within +-0.3 rad; cabinet top x in [0.58, 0.74],
y in [0.20, 0.34]. These keep clear of the bowl (centre 0.45, -0.22), the drawer's travel and the mug tree.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from findjax.sim import rotations as rot

CUBE_HALF = 0.025
MUG_HALF_Z = 0.045
BOWL_CENTER = (0.45, -0.22)
# a cube's place in the bowl: two slots BOWL_SLOT either side of the centre along x, 72 mm apart (two cubes of any
# yaw, half-diagonal 35.4 mm, do not overlap; a cube's far corner stays inside the rim's 75 mm; the fingers close
# roughly along y and stay clear of the rim); one cube alone sits in the -x slot, where the scripted expert puts a
# first cube, leaving the other slot for a second
BOWL_SLOT = 0.036
CABINET_TOP = 0.14

# cube arrangements: (a_where, b_where) with where in {table, bowl, on_other, cabinet}
ARRANGEMENTS = (
    "both_table", "a_bowl", "b_bowl", "both_bowl", "a_on_b", "b_on_a", "a_cabinet", "b_cabinet",
)


class LayoutConfig(NamedTuple):
    """Probabilities of the discrete arrangements (normalised internally); traced values are fine."""

    cubes: tuple = (0.35, 0.12, 0.12, 0.06, 0.12, 0.12, 0.055, 0.055)
    mug_on_tree: float = 0.35
    drawer_closed: float = 0.4
    drawer_open: float = 0.3  # the rest is part open, uniform in (0.02, 0.12)
    num_candidates: int = 16


# The mug's rest pose hanging on the branch. Derived from the analytic pose (handle bar resting on the branch
# at 55 % of its length, COM straight below the bar) settled for 30 s in the simulator: the mug slides down the
# rising branch until it leans on the post, tilted about 62 deg about x; its handle wedges slowly (soft contacts)
# for the first ~20 s, then stays (0.2 mm over the next 5 s). tests/test_workspace.py checks it is at rest.
HANG_POS = (0.59285, -0.02374, 0.17697)
HANG_QUAT = (0.85353, 0.51241, 0.05142, -0.07923)


def hanging_mug_pose() -> tuple[np.ndarray, np.ndarray]:
    """The mug's rest pose hanging by its handle on the tree (position, unit quaternion)."""
    q = np.asarray(HANG_QUAT)
    return np.asarray(HANG_POS), q / np.linalg.norm(q)


def _free(pos, quat):
    return jnp.concatenate([pos, quat])


def sample_layout(key: jax.Array, cfg: LayoutConfig = LayoutConfig()) -> jax.Array:
    """One workspace's fresh layout (qpos[9:], length 22)."""
    k_arr, k_mug, k_dr, k_drv, k_xy, k_yaw, k_jit, k_cab = jax.random.split(key, 8)
    probs = jnp.asarray(cfg.cubes, jnp.float32)
    arr = jax.random.choice(k_arr, len(ARRANGEMENTS), p=probs / probs.sum())
    on_tree = jax.random.uniform(k_mug) < cfg.mug_on_tree

    # drawer
    u = jax.random.uniform(k_dr)
    part = jax.random.uniform(k_drv, minval=0.03, maxval=0.11)
    drawer = jnp.where(u < cfg.drawer_closed, 0.0, jnp.where(u < cfg.drawer_closed + cfg.drawer_open, 0.15, part))

    # candidate table positions: [C, 3 objects, 2]
    C = cfg.num_candidates
    lo = jnp.array([[0.33, -0.08], [0.33, -0.08], [0.33, -0.06]])
    hi = jnp.array([[0.53, 0.12], [0.53, 0.12], [0.47, 0.10]])
    xy = lo + (hi - lo) * jax.random.uniform(k_xy, (C, 3, 2))
    a_on_table = (arr == 0) | (arr == 2) | (arr == 5) | (arr == 7)  # a rests on the table (as base or alone)
    b_on_table = (arr == 0) | (arr == 1) | (arr == 4) | (arr == 6)
    mug_on_table = ~on_tree
    d_ab = jnp.linalg.norm(xy[:, 0] - xy[:, 1], axis=-1)
    d_am = jnp.linalg.norm(xy[:, 0] - xy[:, 2], axis=-1)
    d_bm = jnp.linalg.norm(xy[:, 1] - xy[:, 2], axis=-1)
    ok = (
        ((d_ab > 0.085) | ~(a_on_table & b_on_table))
        & ((d_am > 0.1) | ~(a_on_table & mug_on_table))
        & ((d_bm > 0.1) | ~(b_on_table & mug_on_table))
    )
    pick = jnp.argmax(ok)  # first clear candidate (candidate 0 if none is: vanishingly rare with 16)
    xa, xb, xm = xy[pick, 0], xy[pick, 1], xy[pick, 2]

    yaws = jax.random.uniform(k_yaw, (3,), minval=-0.785, maxval=0.785)
    jit = 0.004 * jax.random.normal(k_jit, (2,))
    bowl = jnp.asarray(BOWL_CENTER)
    cab = jnp.array([0.58, 0.20]) + jnp.array([0.16, 0.14]) * jax.random.uniform(k_cab, (2,))

    table_z = CUBE_HALF
    top_z = 3 * CUBE_HALF
    # cube a
    pa = jnp.select(
        [arr == 1, arr == 3, arr == 4, arr == 6],
        [
            jnp.concatenate([bowl + jnp.array([-BOWL_SLOT, 0.0]) + jit, jnp.array([table_z])]),
            jnp.concatenate([bowl + jnp.array([-BOWL_SLOT, 0.0]), jnp.array([table_z])]),
            jnp.concatenate([xb + jit, jnp.array([top_z])]),
            jnp.concatenate([cab, jnp.array([CABINET_TOP + CUBE_HALF])]),
        ],
        jnp.concatenate([xa, jnp.array([table_z])]),
    )
    pb = jnp.select(
        [arr == 2, arr == 3, arr == 5, arr == 7],
        [
            jnp.concatenate([bowl + jnp.array([-BOWL_SLOT, 0.0]) + jit, jnp.array([table_z])]),
            jnp.concatenate([bowl + jnp.array([BOWL_SLOT, 0.0]), jnp.array([table_z])]),
            jnp.concatenate([xa + jit, jnp.array([top_z])]),
            jnp.concatenate([cab, jnp.array([CABINET_TOP + CUBE_HALF])]),
        ],
        jnp.concatenate([xb, jnp.array([table_z])]),
    )
    qa, qb = rot.yaw(yaws[0]), rot.yaw(yaws[1])

    hang_p, hang_q = hanging_mug_pose()
    pm = jnp.where(on_tree, jnp.asarray(hang_p, jnp.float32), jnp.concatenate([xm, jnp.array([MUG_HALF_Z])]))
    qm = jnp.where(on_tree, jnp.asarray(hang_q, jnp.float32), rot.yaw(0.3 * yaws[2] / 0.785))
    return jnp.concatenate([drawer[None], _free(pa, qa), _free(pb, qb), _free(pm, qm)]).astype(jnp.float32)
