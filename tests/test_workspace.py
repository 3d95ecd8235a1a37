"""The MJX workspace: physics against C MuJoCo, IK accuracy, resting contacts, bad input, recompiles."""
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import findjax
from findjax.sim import scene as L
from findjax.sim import rotations as rot
from findjax.sim.layouts import ARRANGEMENTS, LayoutConfig, hanging_mug_pose, sample_layout
from findjax.sim.workspace import DOWN_QUAT, check_action

N = 4


def _layouts(arrangement: str, mug_on_tree: float, drawer_closed=1.0, drawer_open=0.0, seed=0):
    probs = tuple(1.0 if a == arrangement else 0.0 for a in ARRANGEMENTS)
    cfg = LayoutConfig(cubes=probs, mug_on_tree=mug_on_tree, drawer_closed=drawer_closed, drawer_open=drawer_open)
    keys = jax.random.split(jax.random.PRNGKey(seed), N)
    return jax.jit(jax.vmap(lambda k: sample_layout(k, cfg)))(keys)


def test_cpu_flag_in_effect_after_import():
    assert findjax._xla.CPU_FLAG in os.environ["XLA_FLAGS"].split()
    # in a fresh process: the user's own flags are kept, and the flag reaches XLA (device count takes effect)
    code = "import findjax, jax, os; print(os.environ['XLA_FLAGS']); print(jax.device_count())"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=3", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    flags, count = out.strip().splitlines()[-2:]
    assert "--xla_force_host_platform_device_count=3" in flags.split()
    assert "--xla_cpu_use_fusion_emitters=false" in flags.split()
    assert count == "3"


def test_importing_the_workspace_prints_nothing_on_stdout():
    """MJX's notice that warp-lang is missing goes to stderr: commands that print JSON (findjax eval) stay
    parseable when piped."""
    out = subprocess.run([sys.executable, "-c", "import findjax.sim.workspace"], env=dict(os.environ,
                         JAX_PLATFORMS="cpu"), capture_output=True, text=True, check=True).stdout
    assert out == ""


def test_cpu_flag_respects_user_choice():
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true --foo"}
    assert findjax._xla.apply_cpu_flags(env, force=True) == "--xla_cpu_use_fusion_emitters=true --foo"
    env = {}
    assert findjax._xla.apply_cpu_flags(env, force=True) == findjax._xla.CPU_FLAG
    assert findjax._xla.apply_cpu_flags(env, force=True) == findjax._xla.CPU_FLAG  # idempotent
    env = {"FINDJAX_KEEP_XLA_FLAGS": "1", "XLA_FLAGS": "--foo"}
    assert findjax._xla.apply_cpu_flags(env, force=True) == "--foo"
    # this machine (jaxlib 0.7-0.10 on CPU) needs it; the GPU machines' jaxlib 0.11 CUDA build rejects it
    assert findjax._xla.needs_cpu_flag()


def _committed(jitted):
    """``jitted`` with its inputs placed on the device first: jit keys its cache on whether an array is committed
    to a device (``put_data``'s and jitted outputs are, a slice or a fresh ``jnp`` array is not), so calls with
    mixed inputs would compile one program each."""
    dev = jax.devices()[0]
    return lambda *args: jitted(*jax.device_put(args, dev))


@pytest.fixture(scope="module")
def physics_200(sim):
    """jitted: 200 physics steps of one unbatched MjData with a force ``f`` held on the drawer's joint (0: none).
    One program for the C MuJoCo comparison and the drawer test (the data of ``put_data`` and of
    ``Workspace.init`` have the same structure)."""
    ws = sim.ws
    return _committed(jax.jit(lambda x, f: jax.lax.fori_loop(0, 200, lambda i, y: mjx.step(ws.model, y.replace(
        qfrc_applied=y.qfrc_applied.at[ws.drawer_qadr].set(f))), x)))


def test_mjx_matches_c_mujoco_200_steps(sim, physics_200):
    """Same state, same controls, 200 physics steps (1 s): arm moving, cubes stacked, mug hanging."""
    ws = sim.ws
    m = ws.mj_model
    qp = np.asarray(_layouts("a_on_b", 1.0)[0])
    d = mujoco.MjData(m)
    d.qpos[:] = ws.home_qpos
    d.qpos[9:] = qp
    d.ctrl[:] = ws.home_ctrl
    d.ctrl[:7] += np.array([0.3, 0.2, -0.2, 0.3, 0.2, -0.2, 0.3])
    d.ctrl[7] = 0.01
    mujoco.mj_forward(m, d)
    dx = mjx.put_data(m, d, impl="jax")
    out = physics_200(dx, jnp.float32(0.0))  # no force on the drawer: plain mjx.step
    for _ in range(200):
        mujoco.mj_step(m, d)
    # stated tolerance: float32 MJX vs float64 C MuJoCo; measured 6e-7 rad (arm) and 1.3e-4 (objects)
    np.testing.assert_allclose(np.asarray(out.qpos)[:9], d.qpos[:9], atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.qpos)[9:], d.qpos[9:], atol=1e-3)
    np.testing.assert_allclose(np.asarray(out.qvel), d.qvel, atol=5e-3)
    assert np.linalg.norm(d.qpos[:7] - ws.home_qpos[:7]) > 0.3  # the arm really moved


def test_init_has_c_mujocos_positions(sim):
    """``Workspace.init`` runs the position stages without collision (see ``make_data``): every pose, Jacobian
    ingredient, mass matrix and actuator length the observations and IK read is C MuJoCo's ``mj_forward``'s."""
    ws = sim.ws
    m = ws.mj_model
    lay = _layouts("a_on_b", 1.0)
    st = sim.init(lay)
    d = mujoco.MjData(m)
    for i in range(N):
        d.qpos[:] = ws.home_qpos
        d.qpos[9:] = np.asarray(lay[i])
        d.ctrl[:] = ws.home_ctrl
        mujoco.mj_forward(m, d)
        x = jax.tree.map(lambda a: np.asarray(a[i]), st.data)
        for name in ("xpos", "xquat", "site_xpos", "geom_xpos", "cam_xpos", "subtree_com", "cdof",
                     "actuator_length"):
            np.testing.assert_allclose(getattr(x, name), getattr(d, name), atol=2e-5, err_msg=name)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        np.testing.assert_allclose(x._impl.M, full, atol=2e-5, rtol=1e-4, err_msg="mass matrix")


def test_ik_reaches_random_targets(sim):
    rng = np.random.default_rng(0)
    pos = rng.uniform([0.35, -0.25, 0.16], [0.65, 0.25, 0.4], size=(N, 3))
    # orientations: top-down, random yaw within +-60 deg, random tilt up to 20 deg
    yaw = rot.from_axis_angle(jnp.array([0.0, 0.0, 1.0]), jnp.asarray(rng.uniform(-1.05, 1.05, N)))
    axis = jnp.asarray(np.c_[rng.normal(size=(N, 2)), np.zeros(N)])
    tilt = rot.from_axis_angle(axis, jnp.asarray(rng.uniform(0, 0.35, N)))
    quat = rot.mul(tilt, rot.mul(yaw, jnp.asarray(DOWN_QUAT)))
    target = jnp.concatenate([jnp.asarray(pos, jnp.float32), quat.astype(jnp.float32), jnp.zeros((N, 1))], -1)
    states = sim.init(_layouts("both_bowl", 0.0))
    states, z, (ee, q) = sim.drive(states, target, 100)
    pos_err = np.linalg.norm(np.asarray(ee[-1]) - pos, axis=-1)
    ang_err = np.degrees(np.asarray(rot.angle_between(q[-1], quat)))
    assert (pos_err < 0.005).all(), pos_err
    assert (ang_err < 3.0).all(), ang_err
    assert not bool(states.unstable.any())


@pytest.mark.parametrize("arrangement,on_tree,flags", [
    ("a_on_b", 0.0, ("a_on_b",)),
    ("a_bowl", 1.0, ("a_in_bowl", "mug_on_tree")),
])
def test_resting_objects_stay_put(sim, arrangement, on_tree, flags):
    """A cube on the other cube, a cube in the bowl and the mug on the tree drift < 2 mm over 5 s."""
    states = sim.init(_layouts(arrangement, on_tree))
    z0 = np.asarray(sim.scene_state(states))
    states, z = sim.hold(states, 250)
    z1 = np.asarray(z[-1])
    for sl in (L.CUBE_A_POS, L.CUBE_B_POS, L.MUG_POS):
        drift = np.linalg.norm(z1[:, sl] - z0[:, sl], axis=-1)
        assert (drift < 0.002).all(), (arrangement, sl, drift)
    for f in flags:
        assert (z0[:, L.FLAG[f]] == 1).all() and (z1[:, L.FLAG[f]] == 1).all(), f
    assert not bool(states.unstable.any())
    # nothing interpenetrates at rest: deepest contact above -2 mm
    dist = np.asarray(states.data._impl.contact.dist)
    assert dist.min() > -0.002, dist.min()


def test_hanging_pose_is_at_rest(sim):
    pos, quat = hanging_mug_pose()
    states = sim.init(_layouts("both_table", 1.0))
    np.testing.assert_allclose(np.asarray(states.data.qpos[:, 24:27]), np.broadcast_to(pos, (N, 3)), atol=1e-6)
    states, z = sim.hold(states, 50)
    z = np.asarray(z[-1])
    assert (z[:, L.MUG_ON_TREE] == 1).all() and (z[:, L.MUG_AT_REST] == 1).all()
    assert (np.linalg.norm(z[:, L.MUG_POS] - pos, axis=-1) < 0.003).all()


def test_drawer_opens_and_closes_full_range(sim, physics_200):
    ws = sim.ws
    states = sim.init(_layouts("both_table", 0.0))
    d = jax.tree.map(lambda x: x[0], states.data)
    push = physics_200  # one program for both pushes (the force is an argument) and the C MuJoCo comparison
    opened = push(d, jnp.float32(30.0))
    assert float(opened.qpos[ws.drawer_qadr]) == pytest.approx(0.15, abs=0.003)
    closed = push(opened, jnp.float32(-30.0))
    assert float(closed.qpos[ws.drawer_qadr]) == pytest.approx(0.0, abs=0.003)


def test_bad_actions_are_clamped_never_nan(sim):
    ws = sim.ws
    states = sim.init(_layouts("both_table", 0.0))
    good = states.last_action
    bad = good.at[0, 0].set(jnp.nan)  # NaN position
    bad = bad.at[1, 3:7].set(0.0)  # zero-norm quaternion
    bad = bad.at[2, 7].set(7.0)  # gripper out of range -> clamped to 1
    bad = bad.at[3, 4].set(jnp.inf)  # inf in the quaternion
    states2, z, ee = sim.drive(states, bad, 25)
    assert bool(jnp.all(jnp.isfinite(states2.data.qpos))) and bool(jnp.all(jnp.isfinite(z)))
    np.testing.assert_array_equal(np.asarray(states2.bad_action), [25, 25, 0, 25])
    assert float(states2.last_action[2, 7]) == 1.0
    np.testing.assert_allclose(np.asarray(states2.last_action[0]), np.asarray(good[0]), atol=1e-6)
    with pytest.raises(ValueError, match="non-finite.*x"):
        check_action(np.asarray(bad[0]))
    with pytest.raises(ValueError, match="zero norm"):
        check_action(np.asarray(bad[1]))
    with pytest.raises(ValueError, match="gripper"):
        check_action(np.asarray(bad[2]))
    with pytest.raises(ValueError, match="last dimension 8"):
        check_action(np.zeros(7))
    check_action(np.asarray(good))


def test_quaternion_with_overflowing_norm_is_scaled_and_counted(sim):
    """(3e38, 3e38, 0, 0) has a float32 norm of inf: it is normalised after scaling (not turned into a zero
    quaternion) and counted as a clamped action; an ordinary unnormalised quaternion is not counted."""
    states = sim.init(_layouts("both_table", 0.0))
    s0 = jax.tree.map(lambda x: x[0], states)
    sanitize = jax.jit(sim.ws.sanitize)
    huge = s0.last_action.at[3:7].set(jnp.array([3e38, 3e38, 0.0, 0.0]))
    a, n_bad = sanitize(s0, huge)
    np.testing.assert_allclose(np.asarray(a[3:7]), [2 ** -0.5, 2 ** -0.5, 0.0, 0.0], rtol=1e-6)
    assert int(n_bad) == 1
    a, n_bad = sanitize(s0, s0.last_action.at[3:7].set(jnp.array([0.0, 0.0, 3.0, 4.0])))
    np.testing.assert_allclose(np.asarray(a[3:7]), [0.0, 0.0, 0.6, 0.8], rtol=1e-6)
    assert int(n_bad) == 0


def test_exploding_physics_is_caught_and_undone(sim):
    states = sim.init(_layouts("both_table", 0.0))
    qvel = states.data.qvel.at[1, 10].set(1e7)  # cube a flung absurdly fast in workspace 1
    states = states._replace(data=states.data.replace(qvel=qvel))
    states2, z = sim.hold(states, 25)
    np.testing.assert_array_equal(np.asarray(states2.unstable), [False, True, False, False])
    assert bool(jnp.all(jnp.isfinite(states2.data.qpos)))
    assert bool(jnp.all(jnp.isfinite(z)))


def test_step_traces_once(sim):
    """Stepping again with the same shapes reuses the compiled program: the shared rollout traced once."""
    states = sim.init(_layouts("both_table", 0.0))
    sim.hold(states, 50)  # two calls of the session's rollout
    traces = sim.rollout_traces
    sim.hold(states, 50)
    assert sim.rollout_traces == traces == 1


def test_scene_state_relations(sim):
    states = sim.init(_layouts("both_bowl", 1.0, drawer_closed=0.0, drawer_open=1.0))
    z = np.asarray(sim.scene_state(states))
    assert z.shape == (N, L.Z_SIZE) and z.dtype == np.float32
    f = lambda n: z[:, L.FLAG[n]]  # noqa: E731
    assert (f("a_in_bowl") == 1).all() and (f("b_in_bowl") == 1).all()
    assert (f("a_on_table") == 0).all() and (f("mug_on_tree") == 1).all() and (f("mug_upright") == 0).all()
    assert (f("drawer_open") == 1).all() and (f("drawer_closed") == 0).all()
    assert (f("a_grasped") == 0).all() and (f("a_off_table") == 0).all()
    np.testing.assert_allclose(z[:, L.DRAWER_OPENING], 0.15, atol=1e-6)
    np.testing.assert_allclose(z[:, L.GRIPPER_OPENING], 0.08, atol=1e-4)


def test_layout_from_z_reads_back_the_layout(sim):
    """A scene's object layout read back from its z (findjax.agent.evaluate.layout_from_z, how a scene the loop
    left is replayed from the arm's home) is the layout the workspace was built from, and builds the same z."""
    from findjax.agent.evaluate import layout_from_z

    lay = _layouts("a_on_b", 0.0, drawer_closed=0.0, drawer_open=0.0, seed=3)  # stacked, mug on the table, part open
    z = np.asarray(sim.scene_state(sim.init(lay)))
    back = np.asarray(layout_from_z(z))
    assert back.shape == (N, 22)
    np.testing.assert_allclose(back, np.asarray(lay), atol=1e-6)
    np.testing.assert_allclose(np.asarray(sim.scene_state(sim.init(jnp.asarray(back)))), z, atol=1e-6)


@pytest.fixture(scope="module")
def restart(sim):
    """jitted, batched ``Workspace.restart(state, object_qpos, relayout, home)``: what the loop runs between
    episodes, and what ``home_arm`` (relayout off) and ``relayout`` (home off) call; one program for both tests."""
    return _committed(jax.jit(jax.vmap(sim.ws.restart)))


def test_home_arm_moves_only_the_arm_of_selected_workspaces(sim, restart):
    """Between episodes the loop sends the arm home (Workspace.restart's ``home``, as Workspace.home_arm): the arm
    and fingers at the home posture at rest, the gripper open, the held action home; the objects' positions and
    velocities as they were; unselected workspaces untouched."""
    ws = sim.ws
    states = sim.init(_layouts("both_table", 0.0, seed=2))
    low = jnp.tile(jnp.asarray([[0.45, 0.05, 0.08, *DOWN_QUAT, 1.0]], jnp.float32), (N, 1))  # low, closed
    states, _, _ = sim.drive(states, low, 25)
    where = jnp.array([True, False, True, False])
    out = restart(states, states.data.qpos[:, 9:], jnp.zeros_like(where), where)  # = vmap(ws.home_arm)
    q0, q1 = np.asarray(states.data.qpos), np.asarray(out.data.qpos)
    v0, v1 = np.asarray(states.data.qvel), np.asarray(out.data.qvel)
    for w in (1, 3):
        for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[w], states)),
                        jax.tree.leaves(jax.tree.map(lambda x: x[w], out))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    home = sim.scene_state(sim.init(_layouts("both_table", 0.0, seed=2)))
    z = np.asarray(sim.scene_state(out))
    for w in (0, 2):
        assert np.abs(q0[w, :7] - ws.home_qpos[:7]).max() > 0.05  # the drive moved it
        np.testing.assert_allclose(q1[w, :9], ws.home_qpos[:9], atol=1e-6)
        np.testing.assert_array_equal(v1[w, :9], 0.0)
        np.testing.assert_allclose(q1[w, 9:], q0[w, 9:], atol=1e-6)  # (quaternions renormalised)
        np.testing.assert_array_equal(v1[w, 9:], v0[w, 9:])
        np.testing.assert_allclose(z[w, L.EE_POS], np.asarray(home)[w, L.EE_POS], atol=1e-5)
        np.testing.assert_allclose(z[w, L.GRIPPER_OPENING], 0.08, atol=1e-4)
        assert float(out.last_action[w, 7]) == 0.0
        np.testing.assert_allclose(np.asarray(out.last_action[w, :3]), z[w, L.EE_POS], atol=1e-5)


def test_relayout_only_touches_selected_workspaces(sim, restart):
    """Scene recovery (Workspace.restart's ``relayout``, as Workspace.relayout): the new layout at rest, the arm
    home, only where selected."""
    states = sim.init(_layouts("both_table", 0.0))
    new = _layouts("both_bowl", 1.0, seed=5)
    where = jnp.array([False, True, False, True])
    out = restart(states, new, where, jnp.zeros_like(where))  # = vmap(ws.relayout)
    q0, q1 = np.asarray(states.data.qpos), np.asarray(out.data.qpos)
    np.testing.assert_array_equal(q1[[0, 2]], q0[[0, 2]])
    np.testing.assert_allclose(q1[[1, 3], 9:], np.asarray(new)[[1, 3]], atol=1e-6)
