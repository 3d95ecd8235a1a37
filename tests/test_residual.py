"""Residual combination (clip, quaternion renormalisation), the critic gate, and the residual policy's act()."""
import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.policy import residual
from findjax.rl import config, redq
from findjax.sim import scene as L
from findjax.sim.features import proprio_from_z
from findjax.train.encoding import learner_encoder

# the hand-worked numbers below use a whole unit of quaternion range; the default is EE_QUAT_DELTA_RANGE
SPACE = config.ee_pose_space((0.2, -0.4, 0.0), (0.8, 0.4, 0.6), delta_range=(0.3, 0.4, 0.3, 1, 1, 1, 1, 0.5))


def test_action_spaces():
    assert SPACE.dim == 8 and SPACE.renormalise_quat
    default = config.ee_pose_space((0.2, -0.4, 0.0), (0.8, 0.4, 0.6))
    np.testing.assert_allclose(default.delta_range, [0.3, 0.4, 0.3] + [config.EE_QUAT_DELTA_RANGE] * 4 + [0.5])
    droid = config.droid_joint_velocity_space()
    assert droid.dim == 8 and not droid.renormalise_quat and droid.low[7] == 0.0 and droid.high[7] == 1.0
    with pytest.raises(ValueError, match="8 dims"):
        config.ActionSpace("ee_pose", (0.0,) * 7, (1.0,) * 7)
    with pytest.raises(ValueError, match="low must be finite and < high"):
        config.box_space((0.0, 1.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="utd"):
        config.LearnerConfig(utd=10, actor_every=3)
    with pytest.raises(ValueError, match="unknown field"):
        config.default_hparams(learning_rate=1.0)


def test_combine_by_hand():
    base = jnp.array([0.5, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 0.5])
    # +0.1 * delta_range * u: x +0.03, y -0.04 (u = -1), quat qx +0.1, gripper +0.05
    u = jnp.array([1.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    a = redq.combine_actions(SPACE, base, u, 0.1)
    q = np.array([1.0, 0.1, 0.0, 0.0]) / np.sqrt(1.01)
    np.testing.assert_allclose(a, [0.53, -0.04, 0.3, *q, 0.55], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(a)[3:7]), 1.0, rtol=1e-6)
    # clipping to the workspace box and the gripper range
    edge = jnp.array([0.79, 0.39, 0.01, 0.0, 0.0, 0.0, 1.0, 0.98])
    a = redq.combine_actions(SPACE, edge, jnp.array([1.0, 1.0, -1.0, 0, 0, 0, 0, 1.0]), 0.5)
    np.testing.assert_allclose(np.asarray(a)[[0, 1, 2, 7]], [0.8, 0.4, 0.0, 1.0], atol=1e-7)
    # a quaternion that the residual cancels falls back to the base's
    a = redq.combine_actions(SPACE, base, jnp.array([0, 0, 0, -1.0, 0, 0, 0, 0]), 1.0)
    np.testing.assert_allclose(np.asarray(a)[3:7], [1, 0, 0, 0], atol=1e-7)
    # gripper_scale multiplies the gripper's (last) term alone: x 20 reaches the whole gripper range from 0.5
    hp = config.default_hparams(gripper_scale=20.0)
    scales = config.residual_scales(hp, 8)
    np.testing.assert_allclose(scales, [0.1] * 7 + [2.0], rtol=1e-6)
    a = redq.combine_actions(SPACE, base, u, scales)
    np.testing.assert_allclose(a, [0.53, -0.04, 0.3, *q, 1.0], rtol=1e-6, atol=1e-7)
    a = redq.combine_actions(SPACE, base, -u, scales)
    np.testing.assert_allclose(np.asarray(a)[[0, 7]], [0.47, 0.0], rtol=1e-6, atol=1e-7)
    # joint-velocity space: no renormalisation, only clipping
    droid = config.droid_joint_velocity_space()
    a = redq.combine_actions(droid, jnp.full(8, 0.5), jnp.ones(8), 0.2)
    np.testing.assert_allclose(a, [0.7] * 7 + [0.6], rtol=1e-6)


def test_gate_select_traced_and_vmappable():
    q_comb, q_base = jnp.array([1.0, 0.5, 0.2]), jnp.array([0.5, 0.5, 0.4])
    np.testing.assert_array_equal(redq.gate_select(q_comb, q_base, 0.0, 1.0), [True, False, False])
    np.testing.assert_array_equal(redq.gate_select(q_comb, q_base, 0.0, 0.0), [True, True, True])
    sweep = jax.jit(jax.vmap(redq.gate_select, in_axes=(None, None, 0, 0)))(
        q_comb, q_base, jnp.array([-0.3, 0.6, 0.0]), jnp.array([1.0, 1.0, 0.0]))
    np.testing.assert_array_equal(sweep, [[True, True, True], [False, False, False], [True, True, True]])


@pytest.fixture(scope="module")
def sim_policy():
    cfg = config.LearnerConfig(action_space=SPACE, hidden=(16,), num_q=3, lang_dim=4, batch_size=4, utd=1,
                               actor_every=1)
    learner = redq.make_learner(cfg, encoder=learner_encoder(cfg))
    hp = config.default_hparams(cfg)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0), hp)
    pol = residual.make_residual_policy(learner)
    return cfg, learner, hp, state, jax.jit(pol.act)


def _sim_inputs(n):
    z = jax.random.uniform(jax.random.PRNGKey(1), (n, L.Z_SIZE))
    base = jnp.tile(jnp.array([0.5, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0]), (n, 1))
    return z, proprio_from_z(z), jnp.arange(n) % 8, base


def test_act_at_init_executes_the_base(sim_policy):
    cfg, learner, hp, state, act = sim_policy
    z, proprio, task, base = _sim_inputs(6)
    a, info = act(state.params, z, proprio, task, base, jax.random.PRNGKey(2), hp, False)
    np.testing.assert_allclose(info.a_comb, base, atol=1e-7)  # zero mean residual
    np.testing.assert_allclose(a, base, atol=1e-7)
    a, info = act(state.params, z, proprio, task, base, jax.random.PRNGKey(2), hp, True)
    delta = np.asarray(info.a_comb - base)
    assert np.all(np.abs(delta[:, :3]) < 0.1 * 0.4) and np.any(delta != 0)  # small sampled exploration
    assert a.shape == (6, 8) and info.accepted.shape == (6,) and info.q_comb.shape == (6,)
    # hparams.gripper_scale widens the executed gripper term alone (same sample: same key)
    mid = base.at[:, 7].set(0.5)
    _, one = act(state.params, z, proprio, task, mid, jax.random.PRNGKey(2), hp, True)
    _, four = act(state.params, z, proprio, task, mid, jax.random.PRNGKey(2), hp._replace(gripper_scale=jnp.float32(4)),
                  True)
    np.testing.assert_array_equal(np.asarray(four.a_comb)[:, :7], np.asarray(one.a_comb)[:, :7])
    np.testing.assert_allclose(np.asarray(four.a_comb - mid)[:, 7], 4 * np.asarray(one.a_comb - mid)[:, 7], rtol=1e-4)
    assert np.all(np.asarray(one.a_comb - mid)[:, 7] != 0)
    # per-workspace explore flags: evaluation rows take the mean
    flags = jnp.array([True, False] * 3)
    a, info = act(state.params, z, proprio, task, base, jax.random.PRNGKey(2), hp, flags)
    np.testing.assert_allclose(info.a_comb[1::2], base[1::2], atol=1e-7)


def test_zero_residual_is_never_counted_accepted(sim_policy):
    """Where the residual is exactly zero (``residual_scale = 0``, or the actor's mean at init) the jitted policy
    executes the base and does not count the gate open, even where renormalising the base's quaternion moves
    a_comb by a rounding error and the critic's two values differ in their last bits."""
    cfg, learner, hp, state, act = sim_policy
    z, proprio, task, base = _sim_inputs(64)
    q = jax.random.normal(jax.random.PRNGKey(3), (64, 4))
    base = base.at[:, 3:7].set(q / jnp.linalg.norm(q, axis=-1, keepdims=True))
    for explore, scale in ((True, 0.0), (False, 0.1)):
        a, info = act(state.params, z, proprio, task, base, jax.random.PRNGKey(2),
                      hp._replace(residual_scale=jnp.float32(scale)), explore)
        assert int(np.sum(info.accepted)) == 0
        np.testing.assert_array_equal(a, base)


def test_gate_follows_the_critic(sim_policy):
    """With every head Q(x, a) = gripper command (a linear stand-in critic), a residual that opens the gripper is
    accepted and one that closes it is rejected; gate off executes both."""
    cfg, learner, hp, state, act = sim_policy
    z, proprio, task, base = _sim_inputs(4)
    base = base.at[:, 7].set(0.5)
    x_dim = learner.features(state.params.encoder, state.params.lang, z, proprio, task).shape[-1]
    w = jnp.zeros((3, x_dim + 8)).at[:, -1].set(1.0)

    def linear_q(p, x, a):
        return jnp.einsum("...i,ni->n...", jnp.concatenate([x, a], -1), p)

    pol = residual.make_residual_policy(learner._replace(q_values=linear_q))
    act_lin = jax.jit(pol.act)
    actor = state.params.actor
    for sign, expect in ((1.0, True), (-1.0, False)):
        mean_b = jnp.zeros(8).at[7].set(sign * 2.0)
        p = state.params._replace(critic=w, actor={**actor, "mean": {"w": actor["mean"]["w"], "b": mean_b}})
        a, info = act_lin(p, z, proprio, task, base, jax.random.PRNGKey(0), hp, False)
        assert np.all(np.asarray(info.accepted) == expect)
        np.testing.assert_allclose(a, info.a_comb if expect else base, atol=1e-7)
        np.testing.assert_allclose(info.q_comb - info.q_base, info.a_comb[:, 7] - 0.5, atol=1e-6)
        a_off, _ = act_lin(p, z, proprio, task, base, jax.random.PRNGKey(0), hp._replace(gate_on=jnp.float32(0.0)),
                           False)
        np.testing.assert_allclose(a_off, info.a_comb, atol=1e-7)
