"""Feasibility F(z): which of the eight tasks can start from a scene, as a vectorised, jittable boolean mask.

F reads only the scene-state vector z (layout in ``findjax.sim.scene``): the relation flags, and the cubes' positions
for whether a cube lies where the drawer moves. The simulator (or a robot's
perception) computes the 0/1 relation flags with its own geometric thresholds (``findjax.sim.workspace.Thresholds``);
here they are combined into predicates. A flag counts as set when its value is > 0.5. The drawer uses the
simulator's two flags ``drawer_open`` (opening >= open threshold) and ``drawer_closed`` (opening <= closed
threshold): a half-open drawer has neither flag, so both "Open the drawer" and "Close the drawer" are feasible.

Building blocks, for a cube c whose other cube is o (the same definitions serve the oracle judge in
``findjax.agent.judge``):

| predicate      | definition | meaning |
|----------------|------------|---------|
| settled(c)     | c_at_rest & ~c_grasped & ~c_off_table | released, still, on the table area |
| avail(c)       | settled(c) & c_reachable | the arm can get to it |
| clear(c)       | ~o_on_c | nothing rests on top of it |
| pickable(c)    | avail(c) & clear(c) & c_flat | a top-down grasp is possible (a face up, not under the other cube) |
| placed_out(c)  | (c_on_table or c_on_cabinet) & ~c_in_bowl | rests on a flat support outside the bowl |
| top(c)         | pickable(c) & (placed_out(c) or c_in_bowl) | may be the upper cube of a stack (a cube in the bowl may) |
| base(c)        | pickable(c) & placed_out(c) | may be the lower cube of a stack (not in the bowl: its curved floor) |
| lodged(c)      | settled(c) & ~(c_on_table or c_on_cabinet or c_in_bowl or c_on_o) & c_pos in the drawer's reach | at rest on none of the known supports, inside the box the drawer sweeps (``scene.DRAWER_REACH_LO/HI``): in or against the drawer; a cube on the bowl's rim or leaning elsewhere is not in its way |
| blocked        | lodged(a) or lodged(b) | a cube may be in the drawer's way |
| no_stack       | ~a_on_b & ~b_on_a | neither cube on the other |
| mug_avail      | mug_at_rest & ~mug_grasped & ~mug_off_table & mug_reachable | |

Feasibility per task (index = ``findjax.tasks`` id):

| id | task             | feasible iff |
|----|------------------|--------------|
| 0  | cube_into_bowl   | some cube c: ~c_in_bowl & pickable(c) & (c_on_table or c_on_cabinet or c_on_o). With one cube inside the bowl there is still room; both inside makes it infeasible (no candidate). |
| 1  | cube_out_of_bowl | some cube c: c_in_bowl & avail(c) & clear(c) (no flatness needed: cubes tilt on the bowl's curved floor) |
| 2  | stack            | no_stack & some ordered pair (c, o), c != o: top(c) & base(o) |
| 3  | unstack          | some cube c: c_on_o & avail(c) (the top cube is released, still and reachable) |
| 4  | open_drawer      | ~drawer_open & ~blocked (a half-open drawer is still openable) |
| 5  | close_drawer     | ~drawer_closed |
| 6  | hang_mug         | mug_on_table & mug_upright & ~mug_on_tree & mug_avail (a mug on its side: infeasible) |
| 7  | unhang_mug       | mug_on_tree & mug_avail |

Scenes the loop can reach, and what F says: both cubes in the bowl -> 1 feasible, 0 and 2 infeasible (a stack
needs its base outside the bowl); a cube on the cabinet top -> a source for 0 and either cube of 2, and the drawer
is not blocked by it; the mug on its side -> 6 and 7 infeasible; a half-open drawer -> 4 and 5 both feasible.

A z with any non-finite entry is infeasible for every task (the loop then sees "no feasible task" and recovers
the scene), so a NaN never turns into a silent decision. A grasped object is never a task's object: the loop is
expected to open the gripper and let the scene settle before computing F.
"""
from __future__ import annotations

from typing import NamedTuple

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp

from findjax.sim import scene as L
from findjax.tasks import NUM_TASKS

assert NUM_TASKS == 8


def check_z(z: jax.Array, name: str = "z") -> jax.Array:
    """Return z as a float array; raise ValueError naming ``name`` if its last axis is not ``Z_SIZE``."""
    z = jnp.asarray(z)
    if z.ndim < 1 or z.shape[-1] != L.Z_SIZE:
        raise ValueError(f"{name}: last axis must be the scene-state size Z_SIZE={L.Z_SIZE}, got shape {z.shape}")
    if not jnp.issubdtype(z.dtype, jnp.floating):
        z = z.astype(jnp.float32)
    return z


class Scene(NamedTuple):
    """Boolean relation flags of z (each [...]) and per-cube building blocks, indexed cube 0 = a (red), 1 = b (blue).

    Cube-indexed fields have a trailing axis of 2: ``f[..., c]`` is cube c's value, ``o`` is the other cube.
    """

    finite: jax.Array  # [...] every entry of z is finite
    in_bowl: jax.Array  # [..., 2]
    on_other: jax.Array  # [..., 2] cube c rests on the other cube (a_on_b for c=0, b_on_a for c=1)
    on_table: jax.Array
    on_cabinet: jax.Array
    flat: jax.Array
    reachable: jax.Array
    grasped: jax.Array
    off_table: jax.Array
    at_rest: jax.Array
    settled: jax.Array
    avail: jax.Array
    clear: jax.Array
    pickable: jax.Array
    placed_out: jax.Array
    top: jax.Array
    base: jax.Array
    lodged: jax.Array
    no_stack: jax.Array  # [...]
    blocked: jax.Array  # [...]
    n_in_bowl: jax.Array  # [...] int32
    drawer_open: jax.Array
    drawer_closed: jax.Array
    mug_on_tree: jax.Array
    mug_upright: jax.Array
    mug_on_table: jax.Array
    mug_avail: jax.Array


def _flag(z: jax.Array, idx: int) -> jax.Array:
    return z[..., idx] > 0.5


def _pair(z: jax.Array, ia: int, ib: int) -> jax.Array:
    return jnp.stack([_flag(z, ia), _flag(z, ib)], axis=-1)


def other_cube(x: jax.Array) -> jax.Array:
    """Swap the cube axis: value of the other cube."""
    return x[..., ::-1]


def scene(z: jax.Array) -> Scene:
    """Decode z[..., Z_SIZE] into boolean predicates (see the module table)."""
    z = check_z(z)
    finite = jnp.all(jnp.isfinite(z), axis=-1)
    in_bowl = _pair(z, L.A_IN_BOWL, L.B_IN_BOWL)
    on_other = _pair(z, L.A_ON_B, L.B_ON_A)
    on_table = _pair(z, L.A_ON_TABLE, L.B_ON_TABLE)
    on_cabinet = _pair(z, L.A_ON_CABINET, L.B_ON_CABINET)
    flat = _pair(z, L.A_FLAT, L.B_FLAT)
    reachable = _pair(z, L.A_REACHABLE, L.B_REACHABLE)
    grasped = _pair(z, L.A_GRASPED, L.B_GRASPED)
    off_table = _pair(z, L.A_OFF_TABLE, L.B_OFF_TABLE)
    at_rest = _pair(z, L.A_AT_REST, L.B_AT_REST)

    settled = at_rest & ~grasped & ~off_table
    avail = settled & reachable
    clear = ~other_cube(on_other)
    pickable = avail & clear & flat
    placed_out = (on_table | on_cabinet) & ~in_bowl
    top = pickable & (placed_out | in_bowl)
    base = pickable & placed_out
    cube_pos = jnp.stack([z[..., L.CUBE_A_POS], z[..., L.CUBE_B_POS]], axis=-2)  # [..., 2, 3]
    in_reach = jnp.all((cube_pos >= jnp.asarray(L.DRAWER_REACH_LO)) & (cube_pos <= jnp.asarray(L.DRAWER_REACH_HI)),
                       axis=-1)
    lodged = settled & ~(on_table | on_cabinet | in_bowl | on_other) & in_reach
    no_stack = ~jnp.any(on_other, axis=-1)
    blocked = jnp.any(lodged, axis=-1)

    mug_avail = (
        _flag(z, L.MUG_AT_REST) & ~_flag(z, L.MUG_GRASPED) & ~_flag(z, L.MUG_OFF_TABLE) & _flag(z, L.MUG_REACHABLE)
    )
    return Scene(
        finite=finite, in_bowl=in_bowl, on_other=on_other, on_table=on_table, on_cabinet=on_cabinet, flat=flat,
        reachable=reachable, grasped=grasped, off_table=off_table, at_rest=at_rest, settled=settled, avail=avail,
        clear=clear, pickable=pickable, placed_out=placed_out, top=top, base=base, lodged=lodged,
        no_stack=no_stack, blocked=blocked, n_in_bowl=jnp.sum(in_bowl, axis=-1, dtype=jnp.int32),
        drawer_open=_flag(z, L.DRAWER_OPEN), drawer_closed=_flag(z, L.DRAWER_CLOSED),
        mug_on_tree=_flag(z, L.MUG_ON_TREE), mug_upright=_flag(z, L.MUG_UPRIGHT),
        mug_on_table=_flag(z, L.MUG_ON_TABLE), mug_avail=mug_avail,
    )


# ---- per-object source conditions (shared with the judge: a success needs its object to satisfy them in pre) ----

def into_bowl_source(s: Scene) -> jax.Array:
    """[..., 2] cube c can be put into the bowl."""
    return ~s.in_bowl & s.pickable & (s.on_table | s.on_cabinet | s.on_other)


def out_of_bowl_source(s: Scene) -> jax.Array:
    """[..., 2] cube c can be taken out of the bowl."""
    return s.in_bowl & s.avail & s.clear


def stack_source(s: Scene) -> jax.Array:
    """[..., 2] cube c can go on top of the other cube (ordered pair: c top, other base)."""
    return s.no_stack[..., None] & s.top & other_cube(s.base)


def unstack_source(s: Scene) -> jax.Array:
    """[..., 2] cube c is the top cube of a stack and can be lifted off."""
    return s.on_other & s.avail


def open_source(s: Scene) -> jax.Array:
    return ~s.drawer_open & ~s.blocked


def close_source(s: Scene) -> jax.Array:
    return ~s.drawer_closed


def hang_source(s: Scene) -> jax.Array:
    return s.mug_on_table & s.mug_upright & ~s.mug_on_tree & s.mug_avail


def unhang_source(s: Scene) -> jax.Array:
    return s.mug_on_tree & s.mug_avail


def feasibility_from_scene(s: Scene) -> jax.Array:
    f = jnp.stack(
        [
            jnp.any(into_bowl_source(s), axis=-1),
            jnp.any(out_of_bowl_source(s), axis=-1),
            jnp.any(stack_source(s), axis=-1),
            jnp.any(unstack_source(s), axis=-1),
            open_source(s),
            close_source(s),
            hang_source(s),
            unhang_source(s),
        ],
        axis=-1,
    )
    return f & s.finite[..., None]


def feasibility(z: jax.Array) -> jax.Array:
    """bool[..., 8]: task i can start from scene z[..., Z_SIZE] (predicates in the module docstring)."""
    return feasibility_from_scene(scene(z))


def noisy_feasibility(
    mask: jax.Array, key: jax.Array, false_feasible: jax.Array | float, false_infeasible: jax.Array | float
) -> jax.Array:
    """Corrupt a feasibility mask like an imperfect vision-language agent.

    Each infeasible entry becomes feasible with probability ``false_feasible``; each feasible entry becomes
    infeasible with probability ``false_infeasible``; entries are independent (one uniform draw each from ``key``).
    The rates may be traced (and vmapped); they are clipped to [0, 1]. Rates 0 return ``mask`` unchanged.
    """
    check_rate("false_feasible", false_feasible)
    check_rate("false_infeasible", false_infeasible)
    mask = jnp.asarray(mask, bool)
    u = jax.random.uniform(key, mask.shape)
    ff = jnp.clip(jnp.asarray(false_feasible, jnp.float32), 0.0, 1.0)
    fi = jnp.clip(jnp.asarray(false_infeasible, jnp.float32), 0.0, 1.0)
    return jnp.where(mask, u >= fi, u < ff)


def check_rate(name: str, value) -> None:
    """Raise for a concrete rate outside [0, 1] or NaN; traced rates are clipped by the caller."""
    if isinstance(value, (int, float)) and not (0.0 <= float(value) <= 1.0):
        raise ValueError(f"{name}: a probability in [0, 1], got {value!r}")
