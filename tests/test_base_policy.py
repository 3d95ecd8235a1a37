"""The base policy's premature release on the experts' real plans (no physics: plans are pure functions of z)."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from findjax.agent.evaluate import sample_task_layouts
from findjax.policy import scripted as S
from findjax.policy.base import release_early
from findjax.sim import scene as L


def _z_for(task):
    """A scene-state vector with the poses of a fresh layout where ``task`` is feasible (flags unused by plans)."""
    lay = np.asarray(sample_task_layouts(jax.random.PRNGKey(0), 1))[task]
    z = np.zeros(L.Z_SIZE, np.float32)
    z[:L.DRAWER_OPENING] = lay[1:22]  # the layout is qpos[9:]: the drawer's slide first, then the three bodies
    z[L.DRAWER_OPENING] = lay[0]
    z[L.EE_POS] = (0.45, 0.0, 0.3)
    return z


def _plan(wps, hold, tol, n, still=None, slow=None):
    """A hand-made ``S.Plan`` (nothing still or slow unless given)."""
    none = np.zeros(S.K, bool)
    return S.Plan(*(jax.numpy.asarray(x) for x in (wps, hold, tol, np.int32(n), none if still is None else still,
                                                   none if slow is None else slow)))


def test_release_early_drops_from_above_the_place_and_never_regrips():
    cfg = S.ExpertConfig()
    for task in (0, 1, 2, 3):  # pick and place: ... lower (closed), loosen (RELAX), open, retreat
        z = _z_for(task)
        st = S.expert_reset(task, z)._replace(obj=np.int32(0), place_xy=np.asarray([0.38, 0.0], np.float32))
        wps, hold, tol, n, _, _ = (np.asarray(x) for x in S.PLANS[task](cfg, z, st))
        out = np.asarray(release_early(wps, n, 0.05))
        g = wps[:, 7]
        lower = int(np.nonzero(g == S.CLOSED)[0].max())
        assert g[lower + 1] == S.RELAX and g[lower + 2] == S.OPEN
        for k in (lower, lower + 1):  # both become an open command 5 cm above the lowering point
            np.testing.assert_allclose(out[k, :3], wps[lower, :3] + [0, 0, 0.05], atol=1e-6)
            assert out[k, 7] == S.OPEN
        np.testing.assert_array_equal(out[:lower], wps[:lower])  # approach, grasp, carry, guarded descent kept
        np.testing.assert_array_equal(out[lower + 2:], wps[lower + 2:])
        assert not np.any(out[lower:n, 7] >= 0.5), "after the early release nothing closes again"


def test_release_early_leaves_plans_without_a_release_alone():
    wps = np.zeros((S.K, 8), np.float32)
    wps[:, 7] = S.OPEN
    np.testing.assert_array_equal(np.asarray(release_early(wps, 6, 0.05)), wps)


def test_last_waypoint_waits_for_the_scene_to_rest():
    """``done`` only after every object was at rest ``final_steps`` consecutive steps (the loop judges then)."""
    cfg = S.ExpertConfig()
    z = _z_for(7)
    for f in ("a_at_rest", "b_at_rest", "mug_at_rest"):
        z[L.FLAG[f]] = 1.0
    wps = np.zeros((S.K, 8), np.float32)
    wps[:, :3] = z[L.EE_POS]  # every waypoint reached where the hand is
    hold, tol, n = np.zeros(S.K, np.int32), np.full(S.K, 0.01, np.float32), 3
    st = S.expert_reset(7, z)._replace(idx=np.int32(n - 1))
    plan = _plan(wps, hold, tol, n)
    follow = jax.jit(lambda st, z: S.follow(cfg, st, plan, z)[1])

    def steps_to_done(z, limit=100):
        s = st
        for t in range(1, limit + 1):
            s = follow(s, z)
            if bool(s.done):
                return t
        return None

    assert steps_to_done(z) == cfg.final_steps
    moving = z.copy()
    moving[L.FLAG["mug_at_rest"]] = 0.0
    assert steps_to_done(moving) == cfg.max_wp_steps  # capped, as every waypoint is
    # a mug rocking (at rest every other step) never counts as at rest: capped
    s, t = st, 0
    while not bool(s.done):
        t += 1
        s = follow(s, z if t % 2 else moving)
    assert t == cfg.max_wp_steps
    # an earlier waypoint does not wait for the scene
    s = follow(st._replace(idx=np.int32(0)), moving)
    assert int(s.idx) == 1 and not bool(s.done)


def test_waypoint_counts_as_reached_against_the_executed_command():
    """A residual that shifts the command by its correction: the waypoint is reached where the arm reached the
    shifted command (``ExpertState.executed``), not where the base policy proposed; without the note the base
    waits out ``max_wp_steps`` (the correction would be punished with a time-out)."""
    cfg = S.ExpertConfig()
    z = _z_for(0)
    wps = np.zeros((S.K, 8), np.float32)
    wps[:, :3] = z[L.EE_POS] + np.asarray([0.012, 0.0, 0.0], np.float32)  # proposed 12 mm beside the hand
    hold, tol, n = np.zeros(S.K, np.int32), np.full(S.K, 0.004, np.float32), 3
    plan = _plan(wps, hold, tol, n)
    follow = jax.jit(lambda st, z: S.follow(cfg, st, plan, z)[1])
    st = S.expert_reset(0, z)
    assert int(follow(st, z).idx) == 0  # the arm is not at the proposal
    proposed = np.concatenate([wps[0, :3], [1, 0, 0, 0, 0]]).astype(np.float32)
    executed = proposed.copy()
    executed[:3] = z[L.EE_POS]  # the residual moved the command onto the hand
    noted = st.executed(proposed, executed)
    np.testing.assert_allclose(noted.shift, [-0.012, 0.0, 0.0], atol=1e-7)
    assert int(follow(noted, z).idx) == 1
    # the base policy's state forwards the note to its expert's
    from findjax.policy.base import make_base_policy

    reset, _ = make_base_policy()
    b = reset(jax.random.PRNGKey(0), 0, z).executed(proposed, executed)
    np.testing.assert_allclose(b.expert.shift, noted.shift)


def test_still_waypoint_is_not_reached_while_the_hand_is_moving():
    """A waypoint marked ``still`` counts as reached only with the site moved under ``still_speed`` since the last
    step; an unmarked one is reached at any speed. The unhang marks its approach and its grasp."""
    cfg = S.ExpertConfig()
    z = _z_for(7)
    wps = np.zeros((S.K, 8), np.float32)
    wps[:, :3] = z[L.EE_POS]  # the hand is at every waypoint
    hold, tol, n = np.zeros(S.K, np.int32), np.full(S.K, 0.004, np.float32), 3
    still = np.zeros(S.K, bool)
    still[0] = True
    follow = jax.jit(lambda st, z, still: S.follow(cfg, st, _plan(wps, hold, tol, n, still), z)[1])
    st = S.expert_reset(7, z)
    coming = st._replace(ee_prev=st.ee_prev - np.asarray([0.003, 0.0, 0.0], np.float32))  # 3 mm in the last step
    assert int(follow(coming, z, still).idx) == 0, "passed at 3 mm per step: not reached"
    assert int(follow(coming, z, np.zeros(S.K, bool)).idx) == 1, "unmarked: reached at any speed"
    s = follow(coming, z, still)  # the hand stayed put for one step: now at rest
    np.testing.assert_allclose(s.ee_prev, z[L.EE_POS])
    assert int(follow(s, z, still).idx) == 1
    unhang = np.asarray(S.PLANS[7](cfg, z, S.expert_reset(7, z)).still)
    assert unhang[:3].tolist() == [False, True, True]


def test_slow_waypoint_is_commanded_at_slow_speed_and_reached_against_itself():
    """A ``slow`` waypoint's command is the gripper site moved ``slow_speed`` towards it (a far one at full speed
    otherwise); it is reached against the waypoint, not the command. Every pick and place lifts slowly first,
    straight above the cube's start position, then lifts at speed."""
    cfg = S.ExpertConfig()
    z = _z_for(1)
    ee = z[L.EE_POS].copy()
    wps = np.zeros((S.K, 8), np.float32)
    wps[:, :3] = ee + np.asarray([0.0, 0.0, 0.1], np.float32)  # 10 cm above the hand
    hold, tol, n = np.zeros(S.K, np.int32), np.full(S.K, 0.004, np.float32), 3
    slow = np.zeros(S.K, bool)
    slow[0] = True
    st = S.expert_reset(1, z)
    a, s = S.follow(cfg, st, _plan(wps, hold, tol, n, slow=slow), z)
    np.testing.assert_allclose(np.asarray(a[:3]), ee + [0, 0, cfg.slow_speed], atol=1e-6)
    assert int(s.idx) == 0
    a, _ = S.follow(cfg, st, _plan(wps, hold, tol, n), z)
    np.testing.assert_allclose(np.asarray(a[:3]), wps[0, :3], atol=1e-6)  # unmarked: the waypoint itself
    near = z.copy()
    near[L.EE_POS] = wps[0, :3] - [0, 0, 0.002]  # within tolerance of the waypoint
    a, s = S.follow(cfg, st, _plan(wps, hold, tol, n, slow=slow), near)
    np.testing.assert_allclose(np.asarray(a[:3]), wps[0, :3], atol=1e-6)  # a step shorter than slow_speed
    assert int(s.idx) == 1
    # the pick-and-place plans: waypoint 3 (after closing) is slow, extract_dz above the start height
    for task in (0, 1, 2, 3):
        zt = _z_for(task)
        p = S.PLANS[task](cfg, zt, S.expert_reset(task, zt))
        assert np.asarray(p.slow).tolist() == [k == 3 for k in range(S.K)]
        held = zt.copy()
        for sl in (L.CUBE_A_POS, L.CUBE_B_POS):
            held[sl.start + 2] += 0.03  # the cube rising with the hand: the slow lift's height stays put
        st_t = S.expert_reset(task, zt)
        assert float(np.asarray(S.PLANS[task](cfg, held, st_t).wps)[3, 2]) == pytest.approx(
            float(st_t.obj_p0[2]) + cfg.extract_dz, abs=1e-6)
        np.testing.assert_allclose(np.asarray(S.PLANS[task](cfg, held, st_t).wps)[3, :2], np.asarray(st_t.obj_p0)[:2],
                                   atol=1e-6)  # straight above where the cube stood


def test_lift_height_is_fixed_at_the_start_not_chasing_the_held_cube():
    """The lift after the grasp goes to a height fixed from the cube's start height: with the cube held and
    rising, a height taken from the cube as it is now rose with it (the arm flew to 0.6 m)."""
    cfg = S.ExpertConfig()
    z = _z_for(1)
    st = S.expert_reset(1, z)
    lift = lambda z: float(np.asarray(S.PLANS[1](cfg, z, st).wps)[4, 2])  # noqa: E731  waypoint 4: the lift
    assert lift(z) == pytest.approx(cfg.carry_z)
    held = z.copy()
    for sl in (L.CUBE_A_POS, L.CUBE_B_POS):
        held[sl.start + 2] += 0.15  # the cube carried 15 cm up with the hand
    assert lift(held) == pytest.approx(cfg.carry_z)
    # a cube starting on a high support (the cabinet top) lifts 6 cm above where it started
    high = z.copy()
    for sl in (L.CUBE_A_POS, L.CUBE_B_POS):
        high[sl.start + 2] = 0.165
    assert float(np.asarray(S.PLANS[1](cfg, high, S.expert_reset(1, high)).wps)[4, 2]) == pytest.approx(0.225)


def _yaw_quat(deg):
    a = np.radians(deg) / 2
    return np.asarray([np.cos(a), 0.0, 0.0, np.sin(a)], np.float32)


def _hand_yaw(q):
    R = np.asarray(S.rot.to_mat(q))
    return np.degrees(np.arctan2(R[1, 0], R[0, 0]))


def test_stack_hand_turns_by_the_smallest_yaw_across_the_45_degree_line():
    """The stack's place orientation turns the hand from its grasp yaw by at most 45 deg: a lower cube knocked from
    -35 to -71 deg (across the -45 deg line of its 90-deg symmetry) under a cube held at -34 deg asks for a 37-deg
    turn, not the 53-deg turn the other way that its own grasp orientation (yaw modulo 90 deg) gave; a held cube
    fluttering across the line does not flip the hand."""
    grasp = np.radians(-34.0)
    down_yaw = _hand_yaw(np.asarray(S.DOWN_QUAT, np.float32))
    for held, lower in ((-34.0, -35.5), (-34.0, -71.0), (-44.0, 44.0), (46.0, 44.0)):
        q = S.stack_place_quat(np.float32(grasp), _yaw_quat(held), _yaw_quat(lower))
        turn = (_hand_yaw(q) - down_yaw - np.degrees(grasp) + 180) % 360 - 180
        expect = (lower - held + 45) % 90 - 45
        assert abs(turn - expect) < 1e-3 and abs(turn) <= 45, (held, lower, turn)
    # the alternative rule on the knocked cube, the lower cube's own grasp orientation, +19 deg (53 deg the other way)
    old = (_hand_yaw(S.cube_grasp_quat(_yaw_quat(-71.0))) - down_yaw + 180) % 360 - 180
    assert old == pytest.approx(19.0, abs=1e-3)


def test_stack_lets_go_over_the_cube_centre_frozen_at_the_last_held_step():
    """``follow`` records the chosen cube's centre while the hand holds it (closed or loosened grip) and stops
    recording once the hand opens; the stack's opening and retreat waypoints stand over that point however far
    the cube is pushed afterwards (centred on the cube as it is now, the hand followed a finger's push)."""
    cfg = S.ExpertConfig()
    z = _z_for(2)
    st = S.expert_reset(2, z)._replace(obj=np.int32(0))
    plan = S.PLANS[2](cfg, z, st)
    g = np.asarray(plan.wps)[:, 7]
    relax = int(np.argmax(g == S.RELAX))
    held = z.copy()
    held[L.CUBE_A_POS] = (0.41, 0.02, 0.08)
    _, st_h = S.follow(cfg, st._replace(idx=np.int32(relax)), plan, held)
    np.testing.assert_allclose(np.asarray(st_h.grip_xy), (0.41, 0.02), atol=1e-6)
    pushed = held.copy()
    pushed[L.CUBE_A_POS] = (0.44, 0.03, 0.08)  # a finger pushed it 3 cm while opening
    st_o = st_h._replace(idx=np.int32(relax + 1))
    _, st_o2 = S.follow(cfg, st_o, plan, pushed)
    np.testing.assert_allclose(np.asarray(st_o2.grip_xy), (0.41, 0.02), atol=1e-6)
    w_open = np.asarray(S.PLANS[2](cfg, pushed, st_o2).wps)
    for k in (relax + 1, relax + 2):  # open, retreat
        np.testing.assert_allclose(w_open[k, :2], (0.41, 0.02), atol=1e-6)


def test_mug_put_down_spot_avoids_both_cubes_and_the_branch_tip():
    """Unhang's put-down spot keeps clear of both cubes and of the tip of the branch the mug comes down past; a
    cube task's spot keeps clear of the other cube and the mug (not only one cube and the mug's own place, which
    set the mug down on the other cube)."""
    z = _z_for(7)
    spots = np.asarray(S.PLACE_SPOTS, np.float32)
    # the mug on the tree, cube a on the spot farthest from the mug and cube b (the one-cube rule's choice), cube b on
    # the spot under the tip: the mug goes to neither
    z[L.MUG_POS] = (0.593, -0.024, 0.177)
    z[L.CUBE_A_POS] = (*spots[2], 0.025)
    z[L.CUBE_B_POS] = (*spots[3], 0.025)
    got = np.asarray(S.choose_place(7, z, np.int32(0)))
    tip = np.asarray(S.BRANCH_B[:2])
    for c in (spots[2], spots[3]):
        assert np.linalg.norm(got - c) > 0.05
    assert np.linalg.norm(got - tip) > 0.05
    # the cube task with the same scene moves cube a: it avoids cube b and the mug, not cube a's own place
    got_cube = np.asarray(S.choose_place(1, z, np.int32(0)))
    assert np.linalg.norm(got_cube - spots[3]) > 0.05 and np.linalg.norm(got_cube - z[L.MUG_POS][:2]) > 0.05


def test_cube_grasp_turns_away_from_a_mug_its_fingers_would_hit():
    """``grasp_turn``: a mug 6.4 cm from the cube along the closing direction (world y at yaw 0) turns the grasp to
    the cube's other faces, fixed in the episode's state and used by the plan; the same mug along x, or 15 cm away,
    or a cube task's mug hanging on the tree does not; the turned yaw stays within +-90 deg."""
    cfg = S.ExpertConfig()
    z = _z_for(0)
    z[L.CUBE_A_POS], z[L.CUBE_A_QUAT] = (0.41, 0.02, 0.025), (1.0, 0.0, 0.0, 0.0)
    z[L.CUBE_B_POS] = (0.55, -0.15, 0.025)
    z[L.MUG_QUAT] = (1.0, 0.0, 0.0, 0.0)
    cases = {(0.41, 0.084, 0.045): True, (0.474, 0.02, 0.045): False, (0.41, 0.17, 0.045): False,
             (0.41, 0.084, 0.18): False}
    for mug, expect in cases.items():
        z[L.MUG_POS] = mug
        assert bool(S.grasp_turn(jax.numpy.asarray(z), np.int32(0))) is expect, mug
        st = S.expert_reset(0, z)._replace(obj=np.int32(0))
        st = st._replace(grasp_turn=S.grasp_turn(jax.numpy.asarray(z), np.int32(0)))
        yaw = _hand_yaw(np.asarray(S.PLANS[0](cfg, z, st).wps)[1, 3:7]) - _hand_yaw(np.asarray(S.DOWN_QUAT))
        assert abs((yaw + 180) % 360 - 180) == pytest.approx(90.0 if expect else 0.0, abs=1e-3), (mug, yaw)
    for deg in (-44.0, -10.0, 0.0, 30.0, 44.0):  # either side of 0: the turn goes the short way
        y = float(S._turned(np.float32(np.radians(deg)), True))
        assert abs(np.degrees(y)) <= 90.0 + 1e-4 and abs(abs(np.degrees(y) - deg) - 90.0) < 1e-3
    # a drawer or mug task never turns a cube grasp
    z[L.MUG_POS] = (0.41, 0.084, 0.045)
    assert not bool(S.expert_reset(4, z).grasp_turn)
