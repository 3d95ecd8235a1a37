"""findjax.rl.networks and findjax.rl.encoders, and the state encoder over findjax.sim.features: shapes,
hand-checked values, zero-init residual, ensembles."""
import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.rl import encoders, networks, redq, replay
from findjax.rl.config import LearnerConfig
from findjax.sim import features as SF
from findjax.sim import scene as L
from findjax.train.encoding import learner_encoder


def test_layer_norm_matches_numpy():
    x = np.random.default_rng(0).normal(size=(4, 7)).astype(np.float32) * 3 + 1
    scale, bias = np.linspace(0.5, 2, 7).astype(np.float32), np.linspace(-1, 1, 7).astype(np.float32)
    ref = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-6) * scale + bias
    np.testing.assert_allclose(networks.layer_norm(jnp.asarray(x), scale, bias), ref, rtol=1e-5, atol=1e-5)


def test_mlp_by_hand():
    net = networks.make_mlp(2, (3,), 1)
    p = net.init(jax.random.PRNGKey(0))
    p = {"hidden": ({"w": jnp.array([[1.0, -1.0, 0.5], [2.0, 0.0, -1.0]]), "b": jnp.array([0.0, 1.0, 0.0])},),
         "out": {"w": jnp.array([[1.0], [2.0], [3.0]]), "b": jnp.array([0.5])}}
    # x = (1, 1): hidden = relu(3, 0, -0.5) = (3, 0, 0); out = 3 + 0.5
    np.testing.assert_allclose(net.apply(p, jnp.array([1.0, 1.0])), [3.5])
    with pytest.raises(ValueError, match="in_dim"):
        networks.make_mlp(0, (3,), 1)


def test_ensemble_members_independent_and_vmapped():
    critic = networks.make_critic(5, 2, (16, 16), num_q=4, layer_norm=True)
    p = jax.jit(critic.init)(jax.random.PRNGKey(1))
    assert p["hidden"][0]["w"].shape == (4, 7, 16)
    x, a = jnp.ones((3, 5)), jnp.zeros((3, 2))
    q = jax.jit(critic.apply)(p, x, a)
    assert q.shape == (4, 3)
    head = networks.make_mlp(7, (16, 16), 1, layer_norm=True)
    head_apply = jax.jit(head.apply)
    for i in range(4):
        pi = jax.tree.map(lambda t: t[i], p)
        np.testing.assert_allclose(q[i], head_apply(pi, jnp.concatenate([x, a], -1))[:, 0], rtol=1e-5, atol=1e-6)
    assert len(set(np.round(np.asarray(q[:, 0]), 5))) == 4  # different initialisations
    sub = networks.subset_heads(p, jnp.array([2, 0]))
    np.testing.assert_allclose(critic.apply(sub, x, a), q[jnp.array([2, 0])], rtol=1e-6)


def test_residual_actor_starts_at_zero_mean_and_small_std():
    actor = networks.make_residual_actor(6, 3, (32, 32), init_std=0.05)
    p = jax.jit(actor.init)(jax.random.PRNGKey(2))
    x = jax.random.normal(jax.random.PRNGKey(3), (10, 6)) * 5
    mean, log_std = jax.jit(actor.apply)(p, x)
    assert np.all(np.asarray(actor.mode(mean)) == 0.0)  # exactly zero mean correction
    np.testing.assert_allclose(np.exp(log_std), 0.05, rtol=1e-6)
    u, logp = actor.sample(mean, log_std, jax.random.PRNGKey(4))
    assert np.all(np.abs(np.asarray(u)) < 0.5) and 0.01 < float(jnp.std(u)) < 0.1
    # gradients reach the zero-initialised mean head
    g = jax.jit(jax.grad(lambda q: jnp.sum(actor.sample(*actor.apply(q, x), jax.random.PRNGKey(4))[0])))(p)
    assert float(jnp.abs(g["mean"]["w"]).sum()) > 0
    fixed = networks.make_residual_actor(6, 3, (8,), fixed_std=0.03)
    fp = fixed.init(jax.random.PRNGKey(0))
    assert "log_std" not in fp
    np.testing.assert_allclose(np.exp(fixed.apply(fp, x)[1]), 0.03, rtol=1e-6)


def test_tanh_gaussian_log_prob():
    mean = jnp.array([[0.3, -1.0]]) * jnp.ones((2000, 1))
    log_std = jnp.log(jnp.array([[0.5, 0.2]])) * jnp.ones((2000, 1))
    u, logp = networks.tanh_gaussian_sample(mean, log_std, jax.random.PRNGKey(0))
    # independent change of variables: log N(atanh u; m, s) - log(1 - u^2)
    u64 = np.asarray(u, np.float64)
    pre = np.arctanh(u64)
    s = np.exp(np.asarray(log_std, np.float64))
    ref = (-0.5 * ((pre - np.asarray(mean)) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi) - np.log(1 - u64 ** 2))
    ok = np.all(np.abs(u64) < 0.999, axis=1)
    np.testing.assert_allclose(np.asarray(logp)[ok], ref.sum(1)[ok], rtol=1e-3, atol=2e-3)
    # that density integrates to 1 over (-1, 1) (1-D, midpoint rule)
    grid = np.linspace(-1, 1, 200001)[1:-1]
    pre = np.arctanh(grid)
    dens = np.exp(-0.5 * ((pre - 0.3) / 0.5) ** 2) / (0.5 * np.sqrt(2 * np.pi)) / (1 - grid ** 2)
    assert abs(dens.sum() * (grid[1] - grid[0]) - 1.0) < 1e-3


def test_state_features_by_hand():
    z = np.zeros(L.Z_SIZE, np.float32)
    z[L.EE_POS] = [0.5, 0.0, 0.3]
    z[L.CUBE_A_POS] = [0.6, 0.1, 0.02]
    z[L.CUBE_B_POS] = [0.4, -0.1, 0.02]
    z[L.MUG_POS] = [0.5, 0.3, 0.05]
    z[L.CUBE_A_QUAT] = [1, 0, 0, 0]
    z[L.MUG_QUAT] = [0, 0, 0, 1]
    z[L.DRAWER_OPENING] = 0.12
    z[L.GRIPPER_OPENING] = 0.08
    z[L.A_IN_BOWL] = 1.0
    z[L.MUG_AT_REST] = 1.0
    f = np.asarray(SF.state_features(jnp.asarray(z)))
    assert f.shape == (SF.STATE_FEATURE_SIZE,) == (50,)
    named = dict(zip(SF.STATE_FEATURE_NAMES, f))
    np.testing.assert_allclose([named["cube_a_rel_x"], named["cube_a_rel_y"], named["cube_a_rel_z"]],
                               [0.1, 0.1, -0.28], atol=1e-6)
    np.testing.assert_allclose([named["cube_b_rel_x"], named["mug_rel_y"], named["mug_rel_z"]], [-0.1, 0.3, -0.25],
                               atol=1e-6)
    assert named["cube_a_quat_w"] == 1 and named["mug_quat_z"] == 1
    np.testing.assert_allclose([named["drawer_opening"], named["gripper_opening"]], [0.12, 0.08], atol=1e-7)
    assert named["a_in_bowl"] == 1 and named["mug_at_rest"] == 1 and named["b_in_bowl"] == 0
    batched = SF.state_features(jnp.stack([jnp.asarray(z)] * 3).reshape(3, 1, -1))
    assert batched.shape == (3, 1, 50)
    np.testing.assert_allclose(SF.proprio_from_z(jnp.asarray(z)), [0.5, 0.0, 0.3, 0.08], atol=1e-7)
    with pytest.raises(ValueError, match="Z_SIZE"):
        SF.state_features(jnp.zeros(10))


def test_encoder_interface():
    enc = learner_encoder(LearnerConfig())
    assert enc.obs_shape == (L.Z_SIZE,) and enc.feature_dim == 50 and enc.init(jax.random.PRNGKey(0)) == {}
    z = jax.random.uniform(jax.random.PRNGKey(1), (3, L.Z_SIZE))
    np.testing.assert_array_equal(enc.apply({}, z), SF.state_features(z))
    ident = encoders.make_encoder("identity", obs_dim=7)
    assert ident.apply({}, jnp.ones((2, 7))).shape == (2, 7)
    with pytest.raises(ValueError, match="unknown kind"):
        encoders.make_encoder("resnet")


def test_state_encoder_must_be_passed_in():
    """The learner does not know z's layout: asked for "state" without an encoder it says where to get one."""
    with pytest.raises(ValueError, match="learner_encoder"):
        encoders.make_encoder("state")
    with pytest.raises(ValueError, match="LearnerConfig.encoder='state'.*learner_encoder"):
        redq.make_learner(LearnerConfig())
    with pytest.raises(ValueError, match="LearnerConfig.encoder='state'"):
        replay.spec_from_config(LearnerConfig())
    cfg = LearnerConfig(encoder="identity", obs_dim=5)
    assert learner_encoder(cfg).feature_dim == 5 and replay.spec_from_config(cfg).obs.shape == (5,)


def test_random_shift_is_a_crop_of_the_padded_image():
    img = jnp.arange(2 * 1 * 6 * 6 * 1, dtype=jnp.float32).reshape(2, 1, 6, 6, 1)
    out = encoders.random_shift(img, jax.random.PRNGKey(0), 2)
    assert out.shape == img.shape
    padded = np.pad(np.asarray(img), ((0, 0), (0, 0), (2, 2), (2, 2), (0, 0)), mode="edge")
    for n in range(2):
        hits = [(i, j) for i in range(5) for j in range(5)
                if np.array_equal(padded[n, :, i:i + 6, j:j + 6], np.asarray(out[n]))]
        assert hits, "output is not a crop of the edge-padded image"
    outs = {tuple(np.asarray(encoders.random_shift(img, jax.random.PRNGKey(k), 2))[0, 0, 0, :, 0])
            for k in range(10)}
    assert len(outs) > 1  # it does shift


def test_image_encoder_shapes_and_gradients():
    enc = encoders.make_encoder("image", image_shape=(2, 12, 12, 3), channels=(4, 4), strides=(2, 1),
                                feature_dim=6, shift=2)
    p = jax.jit(enc.init)(jax.random.PRNGKey(0))
    obs = jax.random.randint(jax.random.PRNGKey(1), (5, 2, 12, 12, 3), 0, 256).astype(jnp.uint8)
    apply = jax.jit(enc.apply)
    f = apply(p, obs)
    assert f.shape == (5, 6) and np.all(np.abs(np.asarray(f)) <= 1.0)
    assert jax.eval_shape(enc.apply, p, obs[None]).shape == (1, 5, 6)
    f_aug = apply(p, obs, jax.random.PRNGKey(2))
    assert not np.allclose(f, f_aug)  # augmentation changes the input
    np.testing.assert_array_equal(f, apply(p, obs))  # deterministic without a key
    g = jax.jit(jax.grad(lambda q: jnp.sum(enc.apply(q, obs, jax.random.PRNGKey(2)) ** 2)))(p)
    assert all(float(jnp.abs(x).sum()) > 0 for x in jax.tree.leaves(g["towers"]))
    with pytest.raises(ValueError, match="views, H, W, C"):
        enc.apply(p, obs[:, :, :10])
