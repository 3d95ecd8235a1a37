"""Scripted experts: a waypoint state machine per task in end-effector space (the frozen base policy's source).

``plan(task, obj, place_xy, z)`` gives, for the scene z *now*, a fixed-length list of ``K`` waypoints
(8-D actions: position, hand quaternion, gripper), a minimum hold per waypoint (control steps), a position
tolerance per waypoint, the number of valid waypoints, which waypoints must be reached with the hand at
rest and which are approached slowly (a ``Plan``); one ``lax.switch`` on the task picks the plan. Waypoints are
recomputed every step from the current z, so an approach follows an object that moved; the object (which cube),
the free table spot for a put-down and the grasp's turn are fixed at the episode's start.

The policy (``expert_step``) holds the current waypoint until the gripper site is within its tolerance and its
hold time has passed (and, where marked, the hand is at rest), or ``max_wp_steps`` ran out, then moves on; it
reports ``done`` after the last waypoint.

Grasp conventions: the hand points down (``DOWN_QUAT``: fingers closing along world y), rotated about z by the
cube's yaw (taken modulo 90 deg) so the pads meet two faces; the mug is grasped across its body (fingers along the
mug's x axis, the handle on its +y side). Heights are those of the gripper site (between the fingertip pads).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from findjax.agent import feasibility as F
from findjax.sim import scene as L
from findjax.sim import rotations as rot
from findjax.sim.layouts import BOWL_CENTER as BOWL, BOWL_SLOT, HANG_QUAT
from findjax.sim.workspace import DOWN_QUAT

K = 13  # waypoints per plan (padded)
OPEN, CLOSED = 0.0, 1.0
# a loosened grip before letting go of a cube (finger target 16 mm: the 5 cm cube is still held, with ~40 % of the
# closed grip's force), a softer release than opening from the full squeeze (its own effect was not isolated: it
# came with the stack fixes in experiments/NOTES.md)
RELAX = 0.6

BOWL_MAX_X = 0.04  # a cube's centre at most this far off the bowl's centre along x (the rim at 75 mm)
HANDLE_Y, HANDLE_Z, HANDLE_X0 = 0.27, 0.075, 0.475  # drawer handle centre when closed (x decreases as it opens)
DRAWER_MAX = 0.15
BRANCH_A = (0.63, -0.02, 0.22)  # branch axis (world): post end ...
BRANCH_B = (0.53, -0.02, 0.25)  # ... tip end
HANDLE_LOCAL = (0.0, 0.046, 0.0025)  # mug handle loop centre in the mug frame
MUG_GRASP_DZ = 0.015  # gripper site above the mug centre when grasping
HANG_TURN_Z = 0.17  # site height the taken mug rises to before it turns: its bottom 1 cm over a stack of two cubes
# the handle loop's opening (inner rectangle) centre in the mug frame: inner y 0.030..0.056, z -0.024..0.029
LOOP_LOCAL = (0.0, 0.043, 0.0025)
LOOP_TIP_X, LOOP_TIP_Z = 0.535, 0.2575  # loop centre passing the upturned tip: 11 mm clear of its top and the branch's underside
LOOP_PRE_X = 0.47  # loop centre before threading (clear of the tip)
LOOP_ABOVE_AXIS = 0.0075  # loop centre above the branch axis while sliding along it
LOOP_RELEASE_X = 0.595  # where the hung mug is let go (it then slides to the post and tilts)
LOOP_REST_BELOW = 0.0175  # loop centre this far below the branch axis: the loop's top bar just over the branch
UNHANG_LOOP_X = 0.57  # loop centre while the taken mug turns upright (its body well clear of the post)
UNHANG_TURN_RATE = 0.15  # rad: the commanded turn runs at most this far ahead of the mug
UNHANG_GRASP_DZ = 0.006  # grasp the hanging mug close to its centre of mass: less twist on the pads
UNHANG_TURN_STEPS = 15
UNHANG_GRASP_DY = 0.0086  # the mug's centre of mass lies this far towards the handle (mug frame y)
UNHANG_SLIDE_TILT = 0.15  # rad about world x: the mug's tilt while its loop passes the tip
UNHANG_MAX_TURN = 0.26  # rad (15 deg): the grasp follows the mug's start orientation at most this far from HANG_QUAT
UNHANG_CLEAR_Z = 0.33  # gripper-site height over the approach point before coming down to it (the post ends at 0.32)
SERVO_TRUST = 0.02  # metres
STACK_DZ = 0.057  # gripper site above the lower cube's centre at release (resting cube centres: 0.050)
# gripper site at a cube's release on the table (a resting cube's centre: 0.025): 7 mm over the resting height, as
# STACK_DZ; at 0.027 a held cube hanging tilted 2-5 mm below the site was pressed into the table
TABLE_PLACE_Z = 0.032
# a finger pad of the open hand (box 18 mm wide, 16 mm thick along the closing direction): its centre PAD_REACH
# from the hand's axis, PAD_HALF its half thickness
PAD_REACH, PAD_HALF = 0.048, 0.008
CUBE_RADIUS, MUG_RADIUS = 0.0354, 0.0424  # half-diagonals of the 5 cm cube and the 6 cm mug body (mjcf)
# a cube grasp turns to its other faces where a pad's outer face would come down closer than this to an obstacle's
# bounding circle: 0 turns for a cube up to 9.1 cm away along the closing direction (a cube of any yaw can be hit
# there), not at the 10 cm fresh layouts keep between a cube and the mug
GRASP_CLEAR = 0.0
PLACE_SPOTS = ((0.38, 0.0), (0.46, 0.06), (0.38, 0.1), (0.5, -0.04), (0.44, -0.06))


class ExpertConfig(NamedTuple):
    max_wp_steps: int = 60  # a waypoint not reached in this many steps is given up (the plan moves on)
    carry_z: float = 0.16  # transport height of the gripper site
    grip_steps: int = 10  # steps to hold a close / open command (0.2 s)
    relax_steps: int = 5  # steps to hold the loosened grip before a cube is let go
    # steps held above the mug before descending onto it: the hand's turn to the grasp yaw (up to 90 deg at the
    # IK's 0.12 rad per step) finishes there; descending while still turning drifts the fingers onto the rim
    settle_steps: int = 12
    # the hang's wait 5 cm above the mug before its final descent, counted from leaving the point 10 cm above: the
    # hang grasp has one yaw (the mug's handle must end towards +y), so the hand may have to turn by up to 180 deg,
    # and in the loop it turned at 1-5.5 deg per control step (the joint step limit and the servos' lag). A hand
    # still turning as it came down put a pad on the rim and pushed the mug over: in the loop, after a cube task
    # had left the hand at a cube's yaw, hangs succeeded 70-94 % of the time (experiments/NOTES.md)
    hang_turn_steps: int = 30
    # the last waypoint is left only after every object has been at rest this many consecutive steps (``follow``)
    final_steps: int = 5
    # a waypoint marked ``still`` counts as reached only while the gripper site moved less than this in the last
    # control step (1 mm per 20 ms step, 5 cm/s). Reached at speed, a waypoint hands the next segment the arm's
    # momentum: in the loop the unhang's approach and grasp were passed at 6-9 mm per step, and the open fingers
    # ran into the hanging mug or closed 1 cm off its centre (experiments/NOTES.md)
    still_speed: float = 0.001
    # a waypoint marked ``slow`` is commanded at most this far from the gripper site per control step (0.25 m/s;
    # the arm's own limit is ``SimConfig.max_ee_step``, 15 mm). The first lift after a grasp is slow, to
    # ``extract_dz`` straight above the cube's start position: lifted at full speed the hand drifted ~1 cm sideways
    # (towards the robot) in the first few steps, and a cube taken from the bowl caught on its rim (the wall's
    # top is 32 mm up) and turned in the grasp (experiments/NOTES.md)
    slow_speed: float = 0.005
    extract_dz: float = 0.045


class ExpertState(NamedTuple):
    task: jax.Array  # int32
    obj: jax.Array  # int32: which cube (0 = a, 1 = b); unused for the drawer and mug
    place_xy: jax.Array  # [2] free table spot for a put-down
    idx: jax.Array  # int32 waypoint index
    t_wp: jax.Array  # int32 steps spent on the current waypoint
    t: jax.Array  # int32 steps since the episode started
    done: jax.Array  # bool
    mug_quat0: jax.Array  # [4] the mug's orientation at the episode's start (unhang: the hand's grasp orientation)
    rest_t: jax.Array  # int32 consecutive steps with every object at rest
    # [3] executed minus proposed position of the last step (a residual's correction; 0 without one): a waypoint
    # counts as reached where the arm reached the command it was given (``follow``)
    shift: jax.Array
    # [3] the chosen cube's centre at the episode's start: the lifts after the grasp go above it (a height taken
    # from the held cube as it rises would rise with it, and the arm chased it up to 0.6 m until the waypoint timed
    # out), the slow first lift straight above it (``_pick_and_place``)
    obj_p0: jax.Array
    # [2] the chosen cube's centre (x, y) at the last step the hand held it (a closed or loosened grip), written by
    # ``follow``: a stack lets go and retreats over this frozen point. Centred on the cube as it is *now*, a finger
    # that pushed the cube while opening moved the target with it, and the hand walked 2.5-9 cm sideways and
    # dragged the upper cube off (experiments/NOTES.md)
    grip_xy: jax.Array
    # the hand's yaw for grasping the chosen cube, from the cube's yaw at the episode's start (modulo 90 deg, turned
    # by 90 deg where ``grasp_turn``): a stack turns the hand from it (``stack_place_quat``)
    grasp_yaw: jax.Array
    # bool: the chosen cube is grasped by its other pair of faces (``grasp_turn``), fixed at the episode's start
    grasp_turn: jax.Array
    # [3] the gripper site at the last step (``follow`` writes it): the hand's speed for ``still`` waypoints
    ee_prev: jax.Array

    def executed(self, proposed, executed) -> "ExpertState":
        """This state told what was executed instead of its proposal (any batch shape): ``shift = (executed -
        proposed)[..., :3]``. The loop and the evaluator call it after a residual (``action_fn``) acts."""
        return self._replace(shift=(jnp.asarray(executed) - jnp.asarray(proposed))[..., :3].astype(jnp.float32))


def _cube(z, obj):
    pos = jnp.where(obj == 0, z[L.CUBE_A_POS], z[L.CUBE_B_POS])
    quat = jnp.where(obj == 0, z[L.CUBE_A_QUAT], z[L.CUBE_B_QUAT])
    other = jnp.where(obj == 0, z[L.CUBE_B_POS], z[L.CUBE_A_POS])
    return pos, quat, other


def _yaw(quat):
    R = rot.to_mat(quat)
    return jnp.arctan2(R[1, 0], R[0, 0])


def _wrap90(angle):
    """An angle modulo 90 deg, in [-45, 45) deg (a cube's yaw symmetry)."""
    return jnp.mod(angle + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4


def cube_grasp_quat(cube_quat, turn=0):
    """Top-down hand orientation whose fingers meet two faces of a cube: the hand's yaw is the cube's yaw modulo
    90 deg, turned by 90 deg where ``turn`` (``grasp_turn``: the other pair of faces)."""
    return rot.mul(rot.yaw(_turned(_wrap90(_yaw(cube_quat)), turn)), jnp.asarray(DOWN_QUAT, cube_quat.dtype))


def _turned(yaw90, turn):
    """A grasp yaw in [-45, 45) deg turned by 90 deg where ``turn``, kept within +-90 deg (the hand is symmetric
    under a half turn; the wrist's joint limits leave no room for 135 deg)."""
    return jnp.where(turn, yaw90 - jnp.sign(yaw90 + 1e-9) * (jnp.pi / 2), yaw90)


def _pad_clearance(pos, yaw, obstacles, radii, valid):
    """Smallest gap (m) between an open finger pad (``PAD_REACH`` from the hand's axis along the closing
    direction of a hand at ``yaw``) and an obstacle (centre xy, radius) around a grasp at ``pos``."""
    close = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw)])
    pads = pos[:2][None] + jnp.asarray([[1.0], [-1.0]], pos.dtype) * PAD_REACH * close[None]
    gap = jnp.linalg.norm(pads[:, None] - obstacles[None], axis=-1) - radii[None] - PAD_HALF
    return jnp.min(jnp.where(valid[None], gap, jnp.inf))


def grasp_turn(z, obj):
    """Whether the chosen cube is grasped by its other pair of faces (the hand turned 90 deg from its yaw modulo 90
    deg): where a finger pad coming down beside it would land within ``GRASP_CLEAR`` of the other cube or the
    mug and the other pair has more room. Fixed at the episode's start (``ExpertState.grasp_turn``). In the loop
    the open fingers knocked a mug standing 6-7 cm beside the cube over (experiments/NOTES.md); fresh layouts
    keep objects 8.5-10 cm apart."""
    pos, quat, other = _cube(z, obj)
    mug = z[L.MUG_POS]
    obstacles = jnp.stack([other[:2], mug[:2]])
    radii = jnp.asarray([CUBE_RADIUS, MUG_RADIUS], z.dtype)
    # only what stands where the pads come down: not a cube under or on this one, not a mug hanging on the tree
    valid = jnp.stack([jnp.abs(other[2] - pos[2]) < 0.04, mug[2] < pos[2] + 0.08])
    yaw90 = _wrap90(_yaw(quat))
    c0 = _pad_clearance(pos, yaw90, obstacles, radii, valid)
    c1 = _pad_clearance(pos, _turned(yaw90, True), obstacles, radii, valid)
    return (c0 < GRASP_CLEAR) & (c1 > c0)


def stack_place_quat(grasp_yaw, held_quat, lower_quat):
    """Hand orientation that sets the held cube on the lower one face to face: the hand's yaw at the grasp
    (``grasp_yaw``, fixed at the episode's start) turned by the smallest yaw (at most 45 deg) that aligns the two
    cubes as they are now. The lower cube's own grasp orientation would do for an undisturbed cube, but a yaw
    modulo 90 deg jumps by 90 deg where it crosses +-45 deg: a lower cube knocked across that line as the held one
    came down turned the hand (and the held cube) by up to 90 deg on top of it, and a held cube near the line made
    the hand flip back and forth while it let go."""
    turn = _wrap90(_yaw(lower_quat) - _yaw(held_quat))
    return rot.mul(rot.yaw(grasp_yaw + turn), jnp.asarray(DOWN_QUAT, held_quat.dtype))


def _wp(pos, quat, g):
    return jnp.concatenate([pos, quat, jnp.asarray([g], pos.dtype)])


class Plan(NamedTuple):
    """One workspace's plan for the scene as it is now, padded to ``K`` waypoints with its last one."""

    wps: jax.Array  # [K, 8] waypoints (actions)
    hold: jax.Array  # [K] int32 minimum steps on each
    tol: jax.Array  # [K] float32 position tolerance (m)
    n: jax.Array  # int32 valid waypoints
    still: jax.Array  # [K] bool: reached only with the hand at rest (``ExpertConfig.still_speed``)
    slow: jax.Array  # [K] bool: approached at ``ExpertConfig.slow_speed``


def _pad(wps, hold, tol, still=(), slow=()):
    """The ``Plan`` of these waypoints; ``still`` and ``slow`` list waypoint indices (``follow``)."""
    n = len(wps)
    w = jnp.stack(wps + [wps[-1]] * (K - n))
    h = jnp.asarray(hold + [0] * (K - n), jnp.int32)
    t = jnp.asarray(tol + [1.0] * (K - n), jnp.float32)
    flags = lambda idx: jnp.asarray([i in idx for i in range(K)], bool)  # noqa: E731
    return Plan(w, h, t, jnp.int32(n), flags(still), flags(slow))


def held_offset(z, held_pos):
    """Horizontal offset of the gripper site from the held object's centre (world frame), as measured now, trusted
    only within ``SERVO_TRUST`` (the nominal grasp has the site at the centre): placing the *object's* centre over a
    target means sending the site to target + this offset, so a grasp that sits several millimetres off centre does
    not put the object on its support's edge. Horizontal only: the vertical slip in the grasp (0-5 mm) fed back
    through the arm's servo lag makes the held object bob; the place heights leave room for it instead."""
    d = (z[L.EE_POS] - held_pos) * jnp.asarray([1.0, 1.0, 0.0], z.dtype)
    return d * jnp.minimum(1.0, SERVO_TRUST / jnp.maximum(jnp.linalg.norm(d), 1e-9))


def _pick_and_place(cfg, grasp_pos, grasp_quat, place_pos, lift_from, place_quat=None, offset=None,
                    release_xy=None):
    """Approach above, descend, close, lift (slowly, then at speed), carry, lower, open, retreat. ``place_pos`` is
    where the object's centre goes; ``lift_from`` is the cube's centre at the episode's start: the lift after the
    grasp goes slowly to ``extract_dz`` straight above it, then to ``carry_z`` or 6 cm above its height,
    whichever is higher. With ``offset`` (``held_offset``, measured from the object at
    ``grasp_pos``) the waypoints that carry the object add it, and the opening and the retreat centre the hand
    over ``release_xy``, the object's centre frozen at the last held step (``ExpertState.grip_xy``): a target
    that follows the offset or the object while the fingers open and slide walks the hand sideways, and a finger
    then drags the released object off its support."""
    place_quat = grasp_quat if place_quat is None else place_quat
    up = lambda p, h: p.at[2].set(h)  # noqa: E731
    above = up(grasp_pos, grasp_pos[2] + 0.1)
    site = place_pos if offset is None else place_pos + offset
    let_go = site if offset is None else jnp.concatenate([release_xy, site[2:]])
    wps = [
        _wp(above, grasp_quat, OPEN),
        _wp(grasp_pos, grasp_quat, OPEN),
        _wp(grasp_pos, grasp_quat, CLOSED),
        # straight above where the cube stood, not above the held cube as it is now: a grasp that closed off the
        # cube's centre (the base policy's offset) pushes the cube along the fingers, and a target over the
        # cube plus that offset ran ahead of the hand as it followed, until the waypoint timed out
        _wp(up(lift_from, lift_from[2] + cfg.extract_dz), grasp_quat, CLOSED),
        _wp(up(grasp_pos, jnp.maximum(cfg.carry_z, lift_from[2] + 0.06)), grasp_quat, CLOSED),
        _wp(up(site, jnp.maximum(cfg.carry_z, place_pos[2] + 0.06)), place_quat, CLOSED),
        # a guarded, slowing descent (3 cm and 1.2 cm above, each reached within 4 mm): lowered in one move at
        # full speed, the held object hits its support and bounces in the grasp
        _wp(site.at[2].add(0.03), place_quat, CLOSED),
        _wp(site.at[2].add(0.012), place_quat, CLOSED),
        _wp(site, place_quat, CLOSED),
        _wp(site, place_quat, RELAX),
        _wp(let_go, place_quat, OPEN),
        _wp(up(let_go, place_pos[2] + 0.1), place_quat, OPEN),
    ]
    hold = [0, 3, cfg.grip_steps, 0, 0, 0, 2, 2, 3, cfg.relax_steps, cfg.grip_steps, 0]
    tol = [0.01, 0.004, 1.0, 0.008, 0.02, 0.015, 0.004, 0.004, 0.005, 1.0, 1.0, 0.02]
    # at rest: above the cube before descending, at the grasp before closing, at the place before loosening;
    # slow: the first lift
    return wps, hold, tol, (0, 1, 8), (3,)


def _plan_into_bowl(cfg, z, st):
    pos, quat, other = _cube(z, st.obj)
    q = cube_grasp_quat(quat, st.grasp_turn)
    bowl = jnp.asarray(BOWL, z.dtype)
    # two cubes fit side by side along world x (findjax.sim.layouts.BOWL_SLOT): a first cube goes to the -x slot,
    # a second one 2 * BOWL_SLOT along x from the other cube (at most BOWL_MAX_X off centre); aimed at the centre, a
    # second cube would land on a first one there
    other_in = jnp.all(jnp.abs(other[:2] - bowl) < 0.072)
    away = jnp.where(other[0] > bowl[0], -1.0, 1.0)
    x2 = jnp.clip(other[0] + away * 2 * BOWL_SLOT, bowl[0] - BOWL_MAX_X, bowl[0] + BOWL_MAX_X)
    target_xy = jnp.where(other_in, jnp.stack([x2, bowl[1]]), bowl - jnp.asarray([BOWL_SLOT, 0.0], z.dtype))
    place = jnp.concatenate([target_xy, jnp.asarray([0.03], z.dtype)])
    return _pad(*_pick_and_place(cfg, pos, q, place, st.obj_p0))


def _plan_out_of_bowl(cfg, z, st):
    pos, quat, other = _cube(z, st.obj)
    q = cube_grasp_quat(quat, st.grasp_turn)
    place = jnp.concatenate([st.place_xy, jnp.asarray([TABLE_PLACE_Z], z.dtype)])
    return _pad(*_pick_and_place(cfg, pos, q, place, st.obj_p0))


def _plan_stack(cfg, z, st):
    pos, quat, other = _cube(z, st.obj)
    q = cube_grasp_quat(quat, st.grasp_turn)
    other_q = jnp.where(st.obj == 0, z[L.CUBE_B_QUAT], z[L.CUBE_A_QUAT])
    # the site 7 mm above the held cube's resting height on the other cube (centres 50 mm apart; the cube hangs
    # 0-5 mm below the site in the grasp), over the lower cube's centre with the measured horizontal grasp offset:
    # pressed onto the lower cube, the contact stores energy that throws both on release
    place = other + jnp.asarray([0.0, 0.0, STACK_DZ], z.dtype)
    place_quat = stack_place_quat(st.grasp_yaw.astype(z.dtype), quat, other_q)
    return _pad(*_pick_and_place(cfg, pos, q, place, st.obj_p0, place_quat, held_offset(z, pos),
                                 st.grip_xy.astype(z.dtype)))


def _plan_unstack(cfg, z, st):
    pos, quat, other = _cube(z, st.obj)
    q = cube_grasp_quat(quat, st.grasp_turn)
    place = jnp.concatenate([st.place_xy, jnp.asarray([TABLE_PLACE_Z], z.dtype)])
    return _pad(*_pick_and_place(cfg, pos, q, place, st.obj_p0))


def _drawer_plan(cfg, z, target_opening):
    opening = z[L.DRAWER_OPENING]
    # fingers close along world x across the handle bar: the hand turned 90 deg about z
    q = rot.mul(rot.yaw(jnp.asarray(jnp.pi / 2, z.dtype)), jnp.asarray(DOWN_QUAT, z.dtype))
    hx = HANDLE_X0 - opening
    handle = jnp.asarray([0.0, HANDLE_Y, HANDLE_Z], z.dtype).at[0].set(hx)
    goal = handle.at[0].set(HANDLE_X0 - target_opening)
    wps = [
        _wp(handle.at[2].add(0.1), q, OPEN),
        _wp(handle, q, OPEN),
        _wp(handle, q, CLOSED),
        _wp(goal, q, CLOSED),
        _wp(goal, q, OPEN),
        _wp(goal.at[2].add(0.1), q, OPEN),
    ]
    return _pad(wps, [0, 3, cfg.grip_steps, 3, cfg.grip_steps, 0], [0.01, 0.004, 1.0, 0.006, 1.0, 0.02], still=(0, 1))


def _plan_open(cfg, z, st):
    return _drawer_plan(cfg, z, DRAWER_MAX + 0.004)


def _plan_close(cfg, z, st):
    return _drawer_plan(cfg, z, -0.004)


def _branch_z(x):
    a, b = BRANCH_A, BRANCH_B
    return a[2] + (b[2] - a[2]) * (x - a[0]) / (b[0] - a[0])


def _mug_hand_quat(mug_quat):
    """Hand orientation grasping the mug across its body (fingers along the mug's x axis), from its top."""
    return rot.mul(mug_quat, rot.mul(rot.yaw(jnp.asarray(jnp.pi / 2, mug_quat.dtype)), jnp.asarray(DOWN_QUAT, mug_quat.dtype)))


def _upright_yaw_quat(mug_quat):
    """The upright orientation with the mug's current yaw (its tilt dropped)."""
    R = rot.to_mat(mug_quat)
    return rot.yaw(jnp.arctan2(R[1, 0], R[0, 0]))


def _toward(q_now, q_goal, max_angle):
    """Orientation at most ``max_angle`` (rad) from ``q_now`` on the way to ``q_goal`` (a rate limit)."""
    rv = rot.to_rotvec(rot.mul(q_goal, rot.conj(q_now)))
    ang = jnp.linalg.norm(rv)
    step = rv * jnp.minimum(1.0, max_angle / jnp.maximum(ang, 1e-9))
    return rot.mul(rot.from_axis_angle(step, jnp.linalg.norm(step)), q_now)


def _servo(z, point_local, point_des, mug_quat_des, grasp_dz=MUG_GRASP_DZ):
    """Gripper-site target that puts a point of the held mug (mug frame) at ``point_des`` (world) with the mug
    at ``mug_quat_des``, for the grasp as it is now: the site's place in the mug frame is measured from z, so a
    grasp that slipped is corrected for (closed loop on the mug). The measurement is trusted only within
    ``SERVO_TRUST`` of the nominal grasp, so a mug that is lost does not send the arm chasing it."""
    dt = z.dtype
    pm, R = z[L.MUG_POS], rot.to_mat(z[L.MUG_QUAT])
    nominal = jnp.asarray([0.0, 0.0, grasp_dz], dt)
    d = R.T @ (z[L.EE_POS] - pm) - nominal
    d = d * jnp.minimum(1.0, SERVO_TRUST / jnp.maximum(jnp.linalg.norm(d), 1e-9))
    return point_des + rot.to_mat(mug_quat_des) @ (nominal + d - jnp.asarray(point_local, dt))


def _loop_at(x, lz, dtype):
    return jnp.asarray([x, BRANCH_A[1], lz], dtype)


def _plan_hang(cfg, z, st):
    pm, qm = z[L.MUG_POS], z[L.MUG_QUAT]
    # grasp: across the body, top-down, yaw taken from the mug (upright on the table)
    q_grasp = _mug_hand_quat(_upright_yaw_quat(qm))
    grasp = pm + jnp.asarray([0.0, 0.0, MUG_GRASP_DZ], z.dtype)
    # carrying and hanging: mug upright with yaw 0 (handle +y), the loop's opening along the branch (x)
    q_hang = _mug_hand_quat(jnp.asarray([1.0, 0.0, 0.0, 0.0], z.dtype))
    dt = z.dtype
    lx_on = LOOP_RELEASE_X
    l_high = _loop_at(LOOP_PRE_X, 0.30, dt)
    l_pre = _loop_at(LOOP_PRE_X, LOOP_TIP_Z, dt)
    l_tip = _loop_at(LOOP_TIP_X, LOOP_TIP_Z, dt)
    l_on = _loop_at(lx_on, _branch_z(lx_on) + LOOP_ABOVE_AXIS, dt)
    l_rest = _loop_at(lx_on, _branch_z(lx_on) - LOOP_REST_BELOW, dt)
    # nominal site for the retreat (upright mug, site MUG_GRASP_DZ above its centre)
    site_rest = l_rest + jnp.asarray([0.0, -LOOP_LOCAL[1], MUG_GRASP_DZ - LOOP_LOCAL[2]], dt)
    up = jnp.asarray([1.0, 0.0, 0.0, 0.0], dt)
    sv = lambda p: _servo(z, LOOP_LOCAL, p, up)  # noqa: E731
    wps = [
        _wp(grasp.at[2].add(0.1), q_grasp, OPEN),
        # a guarded descent: stop 5 cm above the grasp (the pads still clear the rim) until the site is within
        # 4 mm, then go down; near the robot's base the arm's path drifts centimetres along the fingers while
        # descending in one go, and a finger lands on the rim
        _wp(grasp.at[2].add(0.05), q_grasp, OPEN),
        _wp(grasp, q_grasp, OPEN),
        _wp(grasp, q_grasp, CLOSED),
        # straight up before turning to the hang orientation: turned low, the handle swept a cube standing
        # beside the mug off the table (experiments/NOTES.md)
        _wp(grasp.at[2].set(HANG_TURN_Z), q_grasp, CLOSED),
        _wp(grasp.at[2].set(0.3), q_hang, CLOSED),
        _wp(sv(l_high), q_hang, CLOSED),
        _wp(sv(l_pre), q_hang, CLOSED),
        _wp(sv(l_tip), q_hang, CLOSED),
        _wp(sv(l_on), q_hang, CLOSED),
        _wp(sv(l_rest), q_hang, CLOSED),
        _wp(z[L.EE_POS], q_hang, OPEN),
        _wp(site_rest.at[2].add(0.12), q_hang, OPEN),
    ]
    hold = [cfg.settle_steps, cfg.hang_turn_steps, 3, cfg.grip_steps, 0, 0, 0, 3, 2, 2, 3, cfg.grip_steps, 0]
    tol = [0.004, 0.004, 0.004, 1.0, 0.01, 0.02, 0.015, 0.004, 0.004, 0.004, 0.004, 1.0, 0.02]
    # the final descent onto the mug is ``slow``: commanded in one 5 cm step, the arm's path curved ~1 cm along the
    # fingers' closing direction on the way down, a pad came down on the rim and pushed the mug over (the plan,
    # following the mug, then chased it) or sat on its top. Moved 5 mm at a time the path stays straight. In the
    # loop on CPU, hangs that left the mug neither upright nor hanging: 10 in 560 before, 6 in 293 with this alone
    # (most of them hands still turning), 0 in 293 with ``hang_turn_steps`` too (experiments/NOTES.md)
    return _pad(wps, hold, tol, slow=(2,))


def _plan_unhang(cfg, z, st):
    pm, qm = z[L.MUG_POS], z[L.MUG_QUAT]
    mug_quat0, place_xy = st.mug_quat0, st.place_xy
    dt = z.dtype
    R = rot.to_mat(qm)
    # hand from the mug's pose at the episode's start, held fixed: a hand that followed the measured mug would
    # follow its slip during the grasp, and the settled hang pose of fresh layouts (HANG_QUAT) is not where the
    # loop leaves the mug (a hang leaves it 5-12 deg from it, a failed unhang up to 50 deg); at most
    # UNHANG_MAX_TURN from HANG_QUAT, since the hand for a mug twisted far round the branch is out of the arm's reach
    q_hang = jnp.asarray(HANG_QUAT, dt) / jnp.linalg.norm(jnp.asarray(HANG_QUAT, dt))
    q0 = mug_quat0 / jnp.maximum(jnp.linalg.norm(mug_quat0), 1e-9)
    q_grasp = _mug_hand_quat(_toward(q_hang, q0 * jnp.sign(jnp.dot(q0, q_hang) + 1e-9), UNHANG_MAX_TURN))
    # grasp straight above the mug's centre of mass (offset towards the handle): no gravity twist on the pads
    grasp = pm + R @ jnp.asarray([0.0, UNHANG_GRASP_DY, UNHANG_GRASP_DZ], dt)
    approach = pm + R @ jnp.asarray([0.0, 0.0, 0.11], dt)
    up = jnp.asarray([1.0, 0.0, 0.0, 0.0], dt)
    q_up = _mug_hand_quat(up)
    # the loop's opening stays in the world y-z plane under a tilt about x; the tip (a vertical stadium 16 x 31 mm)
    # passes through the 26 x 53 mm opening for a tilt up to ~40 deg, so the mug is only turned part way (to
    # UNHANG_SLIDE_TILT) on the branch, slid off over the tip at that tilt and righted in the air
    q_part = rot.from_axis_angle(jnp.asarray([1.0, 0.0, 0.0], dt), jnp.asarray(UNHANG_SLIDE_TILT, dt))
    q_hpart = _mug_hand_quat(q_part)
    lx = UNHANG_LOOP_X
    l_axis = _loop_at(lx, _branch_z(lx), dt)
    q_turn_m = _toward(qm, q_part, UNHANG_TURN_RATE)
    l_tip = _loop_at(LOOP_TIP_X, LOOP_TIP_Z, dt)
    l_off = _loop_at(LOOP_PRE_X, LOOP_TIP_Z, dt)
    l_high = _loop_at(LOOP_PRE_X - 0.02, 0.30, dt)
    place_c = jnp.concatenate([place_xy, jnp.asarray([0.045 + 0.003], dt)])
    # servo on the mug as it is held now (its measured tilt): the grasp can slip about the fingers' axis, and the
    # nominal hand-mug rotation would then misplace the loop by centimetres at the tip
    sv = lambda p, q=qm: _servo(z, LOOP_LOCAL, p, q, UNHANG_GRASP_DZ)  # noqa: E731
    sc = lambda p: _servo(z, (0.0, 0.0, 0.0), p, qm, UNHANG_GRASP_DZ)  # noqa: E731
    site_place = place_c + jnp.asarray([0.0, 0.0, UNHANG_GRASP_DZ], dt)
    wps = [
        # over the approach point first: in the loop the arm starts wherever the last episode left it, often low
        # on the table's far side, and the straight path to the approach point (beside the tilted mug) ran
        # through the tree
        _wp(approach.at[2].max(UNHANG_CLEAR_Z), q_grasp, OPEN),
        _wp(approach, q_grasp, OPEN),
        _wp(grasp, q_grasp, OPEN),
        _wp(z[L.EE_POS], q_grasp, CLOSED),  # close where the hand is (a target following the mug would drag it)
        _wp(sv(l_axis, qm), q_grasp, CLOSED),
        _wp(sv(l_axis, q_turn_m), _mug_hand_quat(q_turn_m), CLOSED),
        _wp(sv(l_tip), q_hpart, CLOSED),
        _wp(sv(l_off), q_hpart, CLOSED),
        _wp(sv(l_high), q_hpart, CLOSED),
        _wp(sc(place_c.at[2].set(0.25)), q_up, CLOSED),
        _wp(sc(place_c), q_up, CLOSED),
        _wp(z[L.EE_POS], q_up, OPEN),
        _wp(site_place.at[2].add(0.12), q_up, OPEN),
    ]
    hold = [0, 0, 3, cfg.grip_steps, 3, UNHANG_TURN_STEPS, 2, 2, 0, 10, 3, cfg.grip_steps, 0]
    tol = [0.03, 0.01, 0.004, 1.0, 0.004, 0.004, 0.004, 0.005, 0.015, 0.015, 0.004, 1.0, 0.02]
    # the approach and the grasp are left with the hand at rest: the fingers come down beside the hanging mug along
    # its axis, and a hand still moving from the last segment hit it or closed off its centre of mass. The descent
    # from the approach to the grasp (11 cm along the mug's axis) is ``slow``: commanded in one step, the path
    # curved ~1 cm along the fingers even from rest, a pad hit the mug's top and swung it round the branch (in
    # the loop on CPU, unhangs succeeded 82-85 % of the time in three runs before, 93-99 % in four after;
    # experiments/NOTES.md)
    return _pad(wps, hold, tol, still=(1, 2), slow=(2,))


PLANS = (_plan_into_bowl, _plan_out_of_bowl, _plan_stack, _plan_unstack, _plan_open, _plan_close, _plan_hang,
         _plan_unhang)


def plan(cfg: ExpertConfig, st: ExpertState, z) -> Plan:
    """The ``Plan`` of ``st.task`` for one workspace and the scene ``z`` as it is now, with what was fixed at the
    episode's start read from ``st`` (the cube, the put-down spot, the mug's start orientation, the cube's start
    position, the grasp's turn)."""
    branches = [lambda z, st, f=f: f(cfg, z, st) for f in PLANS]
    return jax.lax.switch(jnp.clip(st.task, 0, len(PLANS) - 1), branches, z, st)


def choose_object(task, z):
    """Which cube a cube task acts on: the first cube that is a valid source (cube a when both are)."""
    s = F.scene(z)
    src = jnp.stack([F.into_bowl_source(s), F.out_of_bowl_source(s), F.stack_source(s), F.unstack_source(s)])
    row = src[jnp.clip(task, 0, 3)]
    return jnp.where(row[0] | ~row[1], 0, 1).astype(jnp.int32)


def choose_place(task, z, obj):
    """The free table spot for a put-down, farthest from what is in the way: for a cube task, the other cube and
    the mug; for a mug task (unhang), both cubes and the branch's tip (``BRANCH_B``), since the mug comes down
    from 0.25 m, the tip's height, and a mug 8 cm wide lowered within 4 cm of the tip's footprint hits it."""
    a, b, mug = z[L.CUBE_A_POS][:2], z[L.CUBE_B_POS][:2], z[L.MUG_POS][:2]
    tip = jnp.asarray(BRANCH_B[:2], z.dtype)
    mug_task = task >= 6
    obstacles = jnp.stack([jnp.where(mug_task, a, jnp.where(obj == 0, b, a)), jnp.where(mug_task, b, mug),
                           jnp.where(mug_task, tip, mug)])
    spots = jnp.asarray(PLACE_SPOTS, z.dtype)
    clear = jnp.min(jnp.linalg.norm(spots[:, None] - obstacles[None], axis=-1), axis=1)
    return spots[jnp.argmax(clear)]


def expert_reset(task, z) -> ExpertState:
    obj = choose_object(task, z)
    turn = (jnp.asarray(task) <= 3) & grasp_turn(z, obj)
    return ExpertState(
        task=jnp.asarray(task, jnp.int32), obj=obj, place_xy=choose_place(task, z, obj), idx=jnp.int32(0),
        t_wp=jnp.int32(0), t=jnp.int32(0), done=jnp.asarray(False), mug_quat0=z[L.MUG_QUAT],
        rest_t=jnp.int32(0), shift=jnp.zeros(3, jnp.float32),
        obj_p0=jnp.where(obj == 0, z[L.CUBE_A_POS], z[L.CUBE_B_POS]),
        grip_xy=jnp.where(obj == 0, z[L.CUBE_A_POS][:2], z[L.CUBE_B_POS][:2]).astype(jnp.float32),
        grasp_yaw=_turned(_wrap90(_yaw(jnp.where(obj == 0, z[L.CUBE_A_QUAT], z[L.CUBE_B_QUAT]))),
                          turn).astype(jnp.float32),
        grasp_turn=turn,
        ee_prev=z[L.EE_POS].astype(jnp.float32),
    )


def follow(cfg: ExpertConfig, st: ExpertState, p: Plan, z):
    """Hold the current waypoint of a plan until reached (and held), then move on: (action [8], next state).

    The last waypoint is left (``done``) only after every object has been at rest for ``final_steps`` consecutive
    steps: the judge needs a scene at rest, and the loop judges the scene the moment the policy signals done. A
    released mug still slides along the branch to the post, and a mug set down rocks: its velocity passes under
    the rest threshold for a step at a turning point, so one at-rest step is not enough. ``max_wp_steps`` caps the
    wait as it caps every waypoint.

    "Reached" compares the arm with the waypoint as executed: shifted by the correction the last executed action
    made to this policy's proposal (``st.shift``, set by ``ExpertState.executed``). Without it, a residual that
    cancels a base policy's offset keeps the arm away from the biased waypoint, every waypoint waits out
    ``max_wp_steps``, and the episode times out exactly when the correction is right.

    While the commanded grip is closed or loosened (the hand holds the chosen cube) the cube's centre is recorded
    in ``st.grip_xy``; it stays frozen once the hand opens (a stack lets go over it).

    A waypoint marked in ``p.still`` counts as reached only while the site moved less than ``cfg.still_speed``
    since the last step: passed at speed, the next segment starts with the arm's momentum in the old direction.

    A waypoint marked in ``p.slow`` is approached at ``cfg.slow_speed``: the action's position is the gripper site
    moved at most that far towards the waypoint (reaching is still judged against the waypoint itself)."""
    wps, hold, tol, n, still = p.wps, p.hold, p.tol, p.n, p.still
    i = jnp.minimum(st.idx, K - 1)
    action = wps[i]
    ee = z[L.EE_POS]
    err = jnp.linalg.norm(ee - (action[:3] + st.shift))
    t_wp = st.t_wp + 1
    at_rest = (z[L.A_AT_REST] > 0.5) & (z[L.B_AT_REST] > 0.5) & (z[L.MUG_AT_REST] > 0.5)
    rest_t = jnp.where(at_rest, st.rest_t + 1, 0)
    resting = jnp.linalg.norm(ee - st.ee_prev.astype(ee.dtype)) < cfg.still_speed
    calm = resting | ~still[i]
    reached = (err < tol[i]) & calm & ((rest_t >= cfg.final_steps) | (st.idx < n - 1))
    advance = (t_wp >= hold[i]) & (reached | (t_wp >= cfg.max_wp_steps))
    idx = jnp.where(advance, jnp.minimum(st.idx + 1, n), st.idx)
    cube_xy = jnp.where(st.obj == 0, z[L.CUBE_A_POS][:2], z[L.CUBE_B_POS][:2]).astype(st.grip_xy.dtype)
    grip_xy = jnp.where(action[7] >= 0.5, cube_xy, st.grip_xy)
    to_wp = action[:3] + st.shift - ee
    step = to_wp * jnp.minimum(1.0, cfg.slow_speed / jnp.maximum(jnp.linalg.norm(to_wp), 1e-9))
    action = jnp.where(p.slow[i], action.at[:3].set(ee + step - st.shift), action)
    nxt = st._replace(idx=idx, t_wp=jnp.where(advance, 0, t_wp), t=st.t + 1, done=st.done | (idx >= n), rest_t=rest_t,
                      grip_xy=grip_xy, ee_prev=ee.astype(st.ee_prev.dtype))
    return action, nxt


def expert_step(cfg: ExpertConfig, st: ExpertState, z):
    """(action [8], next state). The action holds the current waypoint; ``done`` after the last one."""
    return follow(cfg, st, plan(cfg, st, z), z)
