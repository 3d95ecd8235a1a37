"""The residual REDQ learner on probe problems with known answers, REDQ's target, determinism, vmapped sweeps.

All probes share one small config (identity encoder on a one-hot state, 2-D box action, one-step episodes) and one
jitted update, so the module compiles it once.
"""
import dataclasses
import subprocess
import sys

import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.policy import residual
from findjax.rl import config, networks, redq, replay

CFG = config.LearnerConfig(action_space=config.box_space((-1.0, -1.0), (1.0, 1.0)), encoder="identity", obs_dim=4,
                           proprio_dim=0, lang_dim=0, hidden=(32, 32), num_q=10, num_min_q=2, utd=10, actor_every=5,
                           batch_size=64)
NS = 4  # one-hot states


@pytest.fixture(scope="module")
def fx():
    learner = redq.make_learner(CFG)
    policy = residual.make_residual_policy(learner)
    spec = replay.spec_from_config(CFG)
    traces = []

    def update(state, off, on, key, hp):
        traces.append(1)
        return learner.update(state, replay.make_batch_fn(off, on, CFG.batch_size, hp.offline_fraction), key, hp)

    class F:
        pass

    f = F()
    f.learner, f.policy, f.spec, f.traces = learner, policy, spec, traces
    f.update = jax.jit(update)
    f.init = jax.jit(learner.init)
    f.act = jax.jit(policy.act)
    f.insert = jax.jit(replay.insert)
    f.q = jax.jit(learner.q_values)
    return f


def one_step(obs, base, action, reward, next_base=None):
    """Transitions of one-step episodes (done = 1: the target is the reward)."""
    n = obs.shape[0]
    return replay.Transition(obs, jnp.zeros((n, 0)), jnp.zeros(n, jnp.int32), base, action, reward, jnp.ones(n), obs,
                             jnp.zeros((n, 0)), base if next_base is None else next_base)


def filled(fx, batch, capacity=None):
    return fx.insert(replay.init(fx.spec, capacity or batch.reward.shape[0]), batch)


def train(fx, state, off, on, key, hp, calls):
    for k in jax.random.split(key, calls):
        state, m = fx.update(state, off, on, k, hp)
    return state, m


def test_bandit_each_head_converges_to_known_q(fx):
    """One-step bandit: 4 states x 2 actions with known rewards; every head's Q(s, a) -> r(s, a)."""
    s = jnp.repeat(jnp.arange(NS), 2)
    acts = jnp.tile(jnp.array([[0.5, 0.0], [-0.5, 0.2]]), (NS, 1))
    r = jnp.array([1.0, 0.0, 0.3, 0.7, -0.5, 0.2, 0.0, 1.0])
    obs = jax.nn.one_hot(s, NS)
    data = filled(fx, one_step(obs, acts, acts, r))
    hp = config.default_hparams(CFG, critic_lr=3e-3)
    state = fx.init(jax.random.PRNGKey(0), hp)
    q0 = fx.q(state.params.critic, obs, acts)
    state, m = train(fx, state, data, replay.init(fx.spec, 1), jax.random.PRNGKey(1), hp, 40)  # 400 updates
    q = np.asarray(fx.q(state.params.critic, obs, acts))  # [num_q, 8]
    assert q.shape == (10, 8)
    assert np.max(np.abs(np.asarray(q0) - np.asarray(r))) > 0.3  # it started far away
    np.testing.assert_allclose(q, np.broadcast_to(np.asarray(r), q.shape), atol=0.05)


A_STAR = jnp.array([[0.2, -0.1], [-0.3, 0.1], [0.0, 0.3], [0.1, 0.0]])
BIAS = jnp.array([0.3, -0.25])


def test_residual_cancels_constant_base_bias(fx):
    """Base = a*(s) + b. Online collection with the sampled residual (gate off) + expert demos relabelled with the
    biased base; the mean residual's error |a_comb - a*| must fall below 10% of |b| in every state."""
    def reward(s, a):
        return -4.0 * jnp.sum(jnp.square(a - A_STAR[s]), -1)

    hp = config.default_hparams(CFG, residual_scale=0.5, gate_on=0.0, critic_lr=1e-3, actor_lr=1e-3)

    @jax.jit
    def collect(params, on, key):
        k_s, k_a = jax.random.split(key)
        s = jax.random.randint(k_s, (64,), 0, NS)
        obs, base = jax.nn.one_hot(s, NS), A_STAR[s] + BIAS
        a, _ = fx.policy.act(params, obs, None, None, base, k_a, hp, True)
        return replay.insert(on, one_step(obs, base, a, reward(s, a)))

    s = jax.random.randint(jax.random.PRNGKey(1), (256,), 0, NS)
    a_demo = A_STAR[s] + 0.05 * jax.random.normal(jax.random.PRNGKey(2), (256, 2))
    demos = filled(fx, one_step(jax.nn.one_hot(s, NS), A_STAR[s] + BIAS, a_demo, reward(s, a_demo)))
    online = replay.init(fx.spec, 8192)
    state = fx.init(jax.random.PRNGKey(0), hp)
    eval_obs, eval_base = jax.nn.one_hot(jnp.arange(NS), NS), A_STAR + BIAS
    _, info0 = fx.act(state.params, eval_obs, None, None, eval_base, jax.random.PRNGKey(0), hp, False)
    np.testing.assert_array_equal(info0.a_comb, eval_base)  # zero-initialised residual: exactly the base at first
    key = jax.random.PRNGKey(3)
    for _ in range(100):
        key, k_c, k_u = jax.random.split(key, 3)
        online = collect(state.params, online, k_c)
        state, m = fx.update(state, demos, online, k_u, hp)
    _, info = fx.act(state.params, eval_obs, None, None, eval_base, jax.random.PRNGKey(0), hp, False)
    err = np.linalg.norm(np.asarray(info.a_comb - A_STAR), axis=-1)
    assert np.all(err < 0.1 * float(jnp.linalg.norm(BIAS))), err
    assert int(online.size) == 100 * 64 and int(online.refused) == 0


def test_gate_never_worse_than_base_or_ungated(fx):
    """A fixed residual (u = 0.6 everywhere) helps in states 0, 1 (a* = base + c) and hurts in 2, 3 (a* = base - c).
    With a critic trained on covering data, the gated return >= the ungated one and >= the base's."""
    hp = config.default_hparams(CFG, residual_scale=0.5, critic_lr=3e-3, actor_lr=0.0, temp_lr=0.0)
    state = fx.init(jax.random.PRNGKey(4), hp)
    actor = state.params.actor
    actor = {**actor, "mean": {"w": actor["mean"]["w"], "b": jnp.full((2,), jnp.arctanh(0.6))}}
    state = state._replace(params=state.params._replace(actor=actor))
    c = 0.5 * 0.6
    a_star = jnp.array([[c, c], [c, c], [-c, -c], [-c, -c]])

    def ret(s, a):
        return -jnp.sum(jnp.square(a - a_star[s]), -1)

    s = jax.random.randint(jax.random.PRNGKey(5), (1024,), 0, NS)
    a = jax.random.uniform(jax.random.PRNGKey(6), (1024, 2), minval=-0.7, maxval=0.7)
    data = filled(fx, one_step(jax.nn.one_hot(s, NS), jnp.zeros((1024, 2)), a, ret(s, a)))
    state, _ = train(fx, state, data, replay.init(fx.spec, 1), jax.random.PRNGKey(7), hp, 40)
    np.testing.assert_array_equal(state.params.actor["mean"]["b"], actor["mean"]["b"])  # actor_lr = 0: frozen

    obs, base, states = jax.nn.one_hot(jnp.arange(NS), NS), jnp.zeros((NS, 2)), jnp.arange(NS)
    gated, info = fx.act(state.params, obs, None, None, base, jax.random.PRNGKey(0), hp, False)
    ungated, info_off = fx.act(state.params, obs, None, None, base, jax.random.PRNGKey(0),
                               hp._replace(gate_on=jnp.float32(0.0)), False)
    r_gated, r_ungated, r_base = (float(jnp.mean(ret(states, x))) for x in (gated, ungated, base))
    np.testing.assert_array_equal(np.asarray(info.accepted), [True, True, False, False])
    assert np.all(np.asarray(info_off.accepted))
    assert r_gated >= r_ungated + 0.1 and r_gated >= r_base + 0.05, (r_gated, r_ungated, r_base)
    # a huge threshold rejects every correction: the base's return exactly
    strict, _ = fx.act(state.params, obs, None, None, base, jax.random.PRNGKey(0),
                       hp._replace(gate_delta=jnp.float32(1e3)), False)
    np.testing.assert_array_equal(strict, base)


def _toy_transitions(n, key, done):
    ks = jax.random.split(key, 4)
    obs = jax.random.normal(ks[0], (n, 4))
    base = jax.random.uniform(ks[1], (n, 2), minval=-0.5, maxval=0.5)
    act = jnp.clip(base + 0.1 * jax.random.normal(ks[2], (n, 2)), -1, 1)
    t = one_step(obs, base, act, jax.random.normal(ks[3], (n,)), next_base=jnp.roll(base, 1, axis=0))
    return t._replace(done=jnp.full((n,), done, jnp.float32), next_obs=jnp.roll(obs, 1, axis=0))


def test_target_is_min_over_two_distinct_heads(fx):
    """y = r + gamma * min over M = 2 heads drawn without replacement of Q_targ(x', a'), with residual_scale 0
    (a' = a_base') and a ~0 temperature so that only the critic part remains."""
    hp = config.default_hparams(CFG, residual_scale=0.0, init_temperature=1e-30)
    state = fx.init(jax.random.PRNGKey(8), hp)
    batch = _toy_transitions(64, jax.random.PRNGKey(9), done=0.0)
    batch = batch._replace(next_obs=3.0 * batch.next_obs)
    target = jax.jit(fx.learner.critic_target)
    q_all = np.asarray(fx.q(state.target.critic, batch.next_obs, batch.next_base_action))  # [10, 64]
    r = np.asarray(batch.reward)
    for k in range(10):  # every row is the min of one pair of heads (the same pair for the whole batch)
        y = np.asarray(target(state, batch, jax.random.PRNGKey(100 + k), hp))
        assert any(np.allclose(y, r + 0.99 * np.minimum(q_all[i], q_all[j]), atol=1e-5)
                   for i in range(10) for j in range(i + 1, 10)), f"key {k}"
    # heads made constant, Q_i = i: the min of 2 distinct heads is rank k with probability (9 - k) / 45 and
    # never 9 (drawing with replacement would give 9 in 1% of draws)
    critic = state.target.critic
    critic = {**critic, "out": {"w": jnp.zeros_like(critic["out"]["w"]),
                                "b": jnp.arange(10, dtype=jnp.float32)[:, None]}}
    const = state._replace(target=state.target._replace(critic=critic))
    one = jax.tree.map(lambda x: x[:1], batch)._replace(reward=jnp.zeros(1))
    ys = jax.jit(jax.vmap(fx.learner.critic_target, in_axes=(None, None, 0, None)))(
        const, one, jax.random.split(jax.random.PRNGKey(0), 4000), hp)
    mins = np.rint(np.asarray(ys)[:, 0] / 0.99).astype(int)
    freq = np.bincount(mins, minlength=10) / len(mins)
    assert freq[9] == 0.0
    np.testing.assert_allclose(freq[:9], (9 - np.arange(9)) / 45, atol=0.025)
    # done = 1: nothing bootstraps
    y = target(state, batch._replace(done=jnp.ones(64)), jax.random.PRNGKey(0), hp)
    np.testing.assert_allclose(y, batch.reward, atol=1e-6)


def test_draw_heads_is_uniform_without_replacement():
    """REDQ's subset: m distinct heads, every ordered m-subset equally likely; m = n gives a permutation."""
    pairs = np.asarray(jax.jit(jax.vmap(lambda k: redq.draw_heads(k, 10, 2)))(
        jax.random.split(jax.random.PRNGKey(0), 18000)))
    assert np.all(pairs[:, 0] != pairs[:, 1]) and pairs.min() >= 0 and pairs.max() <= 9
    counts = np.bincount(pairs[:, 0] * 10 + pairs[:, 1], minlength=100).reshape(10, 10)
    assert np.all(np.diag(counts) == 0)
    off = counts[~np.eye(10, dtype=bool)]  # 90 ordered pairs, 200 expected each (sd ~14)
    assert off.min() > 140 and off.max() < 260, (off.min(), off.max())
    perms = np.asarray(jax.jit(jax.vmap(lambda k: redq.draw_heads(k, 4, 4)))(
        jax.random.split(jax.random.PRNGKey(1), 4800)))
    assert np.all(np.sort(perms, axis=1) == np.arange(4))
    _, n = np.unique(perms, axis=0, return_counts=True)
    assert len(n) == 24 and n.min() > 140 and n.max() < 260, n  # 200 expected each


def _train_100(fx, seed, hp, data):
    state = fx.init(jax.random.PRNGKey(seed), hp)
    return train(fx, state, data, data, jax.random.PRNGKey(seed + 1), hp, 10)[0]  # 10 calls x utd 10


def test_determinism_same_seed_same_params_after_100_updates(fx):
    hp = config.default_hparams(CFG)
    data = filled(fx, _toy_transitions(256, jax.random.PRNGKey(10), done=0.0))
    a, b, c = (_train_100(fx, seed, hp, data) for seed in (0, 0, 1))
    assert int(a.step) == 100 and int(a.actor_step) == 20
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert any(not np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(c.params)))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(a))


def test_hparams_are_traced_and_vmappable(fx):
    """Changing hyperparameter values reuses the compiled update; vmap over seeds x hparams == separate runs."""
    data = filled(fx, _toy_transitions(256, jax.random.PRNGKey(11), done=0.0))
    hp_a = config.default_hparams(CFG, critic_lr=1e-3, residual_scale=0.2, gamma=0.9)
    hp_b = config.default_hparams(CFG, critic_lr=1e-4, residual_scale=0.05, tau=0.01)
    n0 = len(fx.traces)
    s_a, m_a = fx.update(fx.init(jax.random.PRNGKey(0), hp_a), data, data, jax.random.PRNGKey(5), hp_a)
    s_b, m_b = fx.update(fx.init(jax.random.PRNGKey(1), hp_b), data, data, jax.random.PRNGKey(6), hp_b)
    assert len(fx.traces) - n0 <= 1
    hps = jax.tree.map(lambda x, y: jnp.stack([x, y]), hp_a, hp_b)
    states = jax.vmap(fx.learner.init)(jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)]), hps)
    vupdate = jax.jit(jax.vmap(lambda s, k, h: fx.learner.update(
        s, replay.make_batch_fn(data, data, CFG.batch_size, h.offline_fraction), k, h)))
    sv, mv = vupdate(states, jnp.stack([jax.random.PRNGKey(5), jax.random.PRNGKey(6)]), hps)
    for i, single in enumerate((s_a, s_b)):
        for x, y in zip(jax.tree.leaves(single.params), jax.tree.leaves(sv.params)):
            np.testing.assert_allclose(np.asarray(y[i]), np.asarray(x), rtol=2e-4, atol=2e-5)
    assert float(mv["critic_loss"][0]) != float(mv["critic_loss"][1])


def test_actor_waits_for_its_warmup_then_moves(fx):
    """``hparams.actor_warmup`` (traced, so a sweep can vary it in one program): the actor and the temperature stay
    exactly at their initial values for that many critic updates while the critic trains, then move."""
    data = filled(fx, _toy_transitions(256, jax.random.PRNGKey(13), done=0.0))
    hp = config.default_hparams(CFG, actor_warmup=21.0)  # the 4th actor step comes after critic update 20
    s0 = fx.init(jax.random.PRNGKey(0), hp)
    s1, _ = train(fx, s0, data, data, jax.random.PRNGKey(1), hp, 2)  # 20 critic updates, 4 actor steps, all idle
    assert int(s1.step) == 20 and int(s1.actor_step) == 4
    for x, y in zip(jax.tree.leaves(s0.params.actor), jax.tree.leaves(s1.params.actor)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert float(s1.log_temp) == float(s0.log_temp)
    assert any(not np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree.leaves(s0.params.critic), jax.tree.leaves(s1.params.critic)))
    s2, _ = train(fx, s1, data, data, jax.random.PRNGKey(2), hp, 1)
    assert any(not np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree.leaves(s1.params.actor), jax.tree.leaves(s2.params.actor)))


def test_bc_term_pulls_the_residual_to_the_demonstrated_action(fx):
    """``hparams.bc_weight`` (TD3+BC): with a reward that says nothing (always 0), the residual still learns to
    cancel the base's bias from the demonstrations' actions; at weight 0 the actor loss has no such term."""
    s = jax.random.randint(jax.random.PRNGKey(4), (256,), 0, NS)
    obs, base = jax.nn.one_hot(s, NS), A_STAR[s] + BIAS
    demos = filled(fx, one_step(obs, base, A_STAR[s], jnp.zeros(256)))
    hp = config.default_hparams(CFG, residual_scale=0.5, bc_weight=10.0, actor_lr=1e-2, offline_fraction=1.0)
    state = fx.init(jax.random.PRNGKey(0), hp)
    batch = replay.sample(demos, jax.random.PRNGKey(5), 64)
    k = jax.random.PRNGKey(6)
    l1, aux = fx.learner.actor_loss(state.params, state.log_temp, batch, k, hp)
    l0, _ = fx.learner.actor_loss(state.params, state.log_temp, batch, k, hp._replace(bc_weight=jnp.float32(0)))
    # zero mean residual at init: the distance is the bias in units of the largest correction (0.5 * delta_range
    # 1.0), blurred by the sampled exploration (std 0.05)
    np.testing.assert_allclose(float(aux["bc"]), float(np.mean(np.square(BIAS / 0.5))), rtol=0.05)
    np.testing.assert_allclose(float(l1 - l0), 10.0 * float(aux["bc"]), rtol=1e-3)
    # only the offline rows count: at an offline fraction of 0.25 a quarter of the batch carries the term
    l_q, _ = fx.learner.actor_loss(state.params, state.log_temp, batch, k, hp._replace(offline_fraction=jnp.float32(.25)))
    np.testing.assert_allclose(float(l_q - l0), 0.25 * 10.0 * float(np.mean(
        np.square((np.asarray(batch.base_action) - np.asarray(batch.action)) / 0.5), -1)[:16].mean()), rtol=0.1)
    state, _ = train(fx, state, demos, replay.init(fx.spec, 1), jax.random.PRNGKey(7), hp, 100)
    eval_obs, eval_base = jax.nn.one_hot(jnp.arange(NS), NS), A_STAR + BIAS
    _, info = fx.act(state.params, eval_obs, None, None, eval_base, jax.random.PRNGKey(0),
                     hp._replace(gate_on=jnp.float32(0)), False)
    err = np.abs(np.asarray(info.a_comb) - np.asarray(A_STAR))
    assert err.max() < 0.1 * float(np.abs(BIAS).min()), err


def test_bc_term_counts_an_unreachable_demonstration_at_the_residuals_bound(fx):
    """A demonstrated action farther from the base action than the residual reaches (residual_scale * delta_range
    per dimension) is clipped to that bound before the squared distance: the term cannot exceed what the bound
    gives, and a demonstration just inside the bound counts as it is."""
    hp = config.default_hparams(CFG, residual_scale=0.5, bc_weight=1.0, offline_fraction=1.0)
    state = fx.init(jax.random.PRNGKey(0), hp)
    obs = jax.nn.one_hot(jnp.zeros(8, jnp.int32), NS)
    base = jnp.zeros((8, 2))
    k = jax.random.PRNGKey(3)

    def bc_of(demo):
        batch = one_step(obs, base, jnp.broadcast_to(jnp.asarray(demo, jnp.float32), (8, 2)), jnp.zeros(8))
        return float(fx.learner.actor_loss(state.params, state.log_temp, batch, k, hp)[1]["bc"])

    at_bound = bc_of([0.5, 0.0])  # one largest correction (0.5 * 1.0) away in the first dimension
    np.testing.assert_allclose(bc_of([0.9, 0.0]), at_bound, rtol=1e-5)   # past the bound: clipped to it
    assert bc_of([0.45, 0.0]) < at_bound                                  # inside: the distance itself
    # with the residual at ~0 (zero mean, std 0.05), at the bound the first dimension's distance is ~1 unit
    np.testing.assert_allclose(at_bound, 0.5 * 1.0 + 0.5 * 0.0, atol=0.02)
    # gripper_scale widens the last dimension's bound alone: 0.9 is then inside it (reach 1.0), 1.5 past it
    hp2 = hp._replace(gripper_scale=jnp.float32(2.0))

    def bc2(demo):
        batch = one_step(obs, base, jnp.broadcast_to(jnp.asarray(demo, jnp.float32), (8, 2)), jnp.zeros(8))
        return float(fx.learner.actor_loss(state.params, state.log_temp, batch, k, hp2)[1]["bc"])

    np.testing.assert_allclose(bc2([0.0, 0.9]), 0.5 * 0.9 ** 2, atol=0.02)  # in units of the wider reach (1.0)
    np.testing.assert_allclose(bc2([0.0, 1.5]), bc2([0.0, 1.0]), rtol=1e-5)
    np.testing.assert_allclose(bc2([0.9, 0.0]), at_bound, rtol=1e-5)  # the first dimension as before


def test_explore_scale_widens_only_the_collection_noise(fx):
    """``hparams.explore_scale`` multiplies the std of the residual sampled while collecting (traced: one program
    for any scale); the deterministic action does not move."""
    hp = config.default_hparams(CFG, gate_on=0.0, residual_scale=1.0)
    state = fx.init(jax.random.PRNGKey(0), hp)
    obs, base = jnp.tile(jax.nn.one_hot(jnp.arange(NS), NS), (512, 1)), jnp.zeros((512 * NS, 2))
    spread = {}
    for scale in (1.0, 4.0):
        h = hp._replace(explore_scale=jnp.float32(scale))
        a, _ = fx.act(state.params, obs, None, None, base, jax.random.PRNGKey(1), h, True)
        spread[scale] = float(np.std(np.asarray(a)))
        a_det, _ = fx.act(state.params, obs, None, None, base, jax.random.PRNGKey(1), h, False)
        np.testing.assert_array_equal(np.asarray(a_det), np.asarray(base))
    assert spread[1.0] == pytest.approx(0.05, rel=0.1)  # the actor's initial std (pre-tanh), at residual scale 1
    assert 3.6 < spread[4.0] / spread[1.0] < 4.05


def test_presampled_batches_path(fx):
    """update(state, Transition[utd, B], ...) runs the same algorithm on given minibatches."""
    hp = config.default_hparams(CFG)
    state = fx.init(jax.random.PRNGKey(0), hp)
    batches = jax.tree.map(lambda x: x.reshape((10, 32) + x.shape[1:]),
                           _toy_transitions(320, jax.random.PRNGKey(12), done=0.0))
    new, m = jax.jit(fx.learner.update)(state, batches, jax.random.PRNGKey(1), hp)
    assert int(new.step) == 10 and int(new.actor_step) == 2 and np.isfinite(float(m["critic_loss"]))
    with pytest.raises(ValueError, match="utd=10"):
        fx.learner.update(state, jax.tree.map(lambda x: x[:3], batches), jax.random.PRNGKey(1), hp)


def _same_update(fx, change: dict, rows_per_update: int, seed: int, rtol: float, atol: float):
    """One update (10 critic + 2 actor steps) of the fixture's learner and of one built with ``change`` applied to
    its config, on the same rows and keys: every leaf of the new state and the metrics agree to the tolerance, and
    the update moved the critic (else the comparison would be empty)."""
    hp = config.default_hparams(CFG)
    state = fx.init(jax.random.PRNGKey(0), hp)
    batches = jax.tree.map(lambda x: x.reshape((10, rows_per_update) + x.shape[1:]),
                           _toy_transitions(10 * rows_per_update, jax.random.PRNGKey(seed), done=0.0))
    ref, m1 = jax.jit(fx.learner.update)(state, batches, jax.random.PRNGKey(seed), hp)
    other = redq.make_learner(dataclasses.replace(CFG, **change))
    new, m2 = jax.jit(other.update)(state, batches, jax.random.PRNGKey(seed), hp)
    assert int(new.step) == 10 and int(new.actor_step) == 2
    moved = [float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(state.params.critic),
                                                              jax.tree.leaves(ref.params.critic))]
    assert max(moved) > 1e-4, "the update did not move the critic: the comparison would be empty"
    for x, y in zip(jax.tree.leaves(ref), jax.tree.leaves(new)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)
    for k in ("critic_loss", "q_mean", "target_mean"):
        np.testing.assert_allclose(float(m1[k]), float(m2[k]), rtol=1e-5)


def test_scan_unroll_changes_the_program_not_the_updates(fx):
    """LearnerConfig.scan_unroll (critic steps per scan iteration) gives the same update as the rolled scan, up to
    float rounding; 0 is refused."""
    _same_update(fx, {"scan_unroll": 3}, 32, 13, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="scan_unroll"):
        config.LearnerConfig(scan_unroll=0)


def test_microbatched_critic_gradient_is_the_same_update(fx):
    """LearnerConfig.critic_microbatches = 8 (the large-batch path: each critic gradient summed over 8 slices of
    the batch in a scan) gives the same full update (10 critic + 2 actor steps, targets, optimiser states) as the
    one-shot gradient on the same rows, up to float rounding; a batch that does not split evenly is refused."""
    _same_update(fx, {"critic_microbatches": 8}, 64, 14, rtol=2e-5, atol=2e-6)
    with pytest.raises(ValueError, match="critic_microbatches"):
        dataclasses.replace(CFG, critic_microbatches=3)


def test_bfloat16_critic_tracks_the_float32_update(fx):
    """LearnerConfig.critic_dtype = "bfloat16": the critic's matmuls run in bfloat16 (in the lowered program), its Q
    comes back float32 and within bfloat16's rounding of the float32 critic's; one update (10 critic + 2 actor
    steps) on the same rows keeps every parameter and optimiser leaf float32 and moves each critic leaf as the
    float32 update does, to a few percent; an unknown dtype is refused."""
    net32 = networks.make_critic(6, 2, (32, 32), 10)
    net16 = networks.make_critic(6, 2, (32, 32), 10, compute_dtype="bfloat16")
    p = net32.init(jax.random.PRNGKey(5))
    x, a = jax.random.normal(jax.random.PRNGKey(6), (64, 6)), jax.random.uniform(jax.random.PRNGKey(7), (64, 2))
    q32, q16 = net32.apply(p, x, a), jax.jit(net16.apply)(p, x, a)
    assert q16.dtype == jnp.float32 and "bf16" in jax.jit(net16.apply).lower(p, x, a).as_text()
    err = float(jnp.max(jnp.abs(q16 - q32)) / jnp.max(jnp.abs(q32)))
    assert 0.0 < err < 3e-2, err

    hp = config.default_hparams(CFG)
    state = fx.init(jax.random.PRNGKey(0), hp)
    batches = jax.tree.map(lambda v: v.reshape((10, 64) + v.shape[1:]),
                           _toy_transitions(640, jax.random.PRNGKey(3), done=0.0))
    ref, m32 = jax.jit(fx.learner.update)(state, batches, jax.random.PRNGKey(3), hp)
    new, m16 = jax.jit(redq.make_learner(dataclasses.replace(CFG, critic_dtype="bfloat16")).update)(
        state, batches, jax.random.PRNGKey(3), hp)
    assert {x.dtype for x in jax.tree.leaves(new)} <= {jnp.dtype("float32"), jnp.dtype("int32")}
    for k in ("critic_loss", "q_mean", "target_mean"):
        np.testing.assert_allclose(float(m16[k]), float(m32[k]), rtol=1e-2)
    for s0, r, n in zip(*(jax.tree.leaves(t.params.critic) for t in (state, ref, new))):
        step32, step16 = r - s0, n - s0
        assert float(jnp.linalg.norm(step32)) > 0
        assert float(jnp.linalg.norm(step16 - step32) / jnp.linalg.norm(step32)) < 0.1
    with pytest.raises(ValueError, match="critic_dtype"):
        dataclasses.replace(CFG, critic_dtype="float16")


def test_image_encoder_learns_through_critic_only():
    cfg = config.LearnerConfig(encoder="image", image_shape=(2, 8, 8, 3), image_channels=(2,), image_strides=(2,),
                               image_feature_dim=4, image_shift=1, lang_dim=0, hidden=(8,), num_q=2, num_min_q=2,
                               batch_size=4, utd=1, actor_every=1)
    learner = redq.make_learner(cfg)
    hp = config.default_hparams(cfg)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0), hp)
    spec = replay.spec_from_config(cfg)
    keys = jax.random.split(jax.random.PRNGKey(1), len(spec))
    batch = replay.Transition(*[(jax.random.uniform(k, (4,) + s.shape) * (255 if s.dtype == jnp.uint8 else 1))
                                .astype(s.dtype) for k, s in zip(keys, spec)])
    batch = batch._replace(task=jnp.zeros(4, jnp.int32))
    new, m = jax.jit(learner.critic_step)(state, batch, jax.random.PRNGKey(2), hp)
    moved = [not np.array_equal(np.asarray(x), np.asarray(y))
             for x, y in zip(jax.tree.leaves(state.params.encoder), jax.tree.leaves(new.params.encoder))]
    assert all(moved)
    g = jax.jit(jax.grad(lambda p: learner.actor_loss(p, state.log_temp, batch, jax.random.PRNGKey(3), hp)[0]))(
        state.params)
    assert all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(g.encoder))


def test_rl_imports_without_mujoco_or_torch():
    code = ("import sys, findjax.rl.redq, findjax.rl.replay, findjax.policy.residual; "
            "bad = [m for m in ('mujoco', 'torch', 'pyarrow', 'flax', 'optax') if m in sys.modules]; "
            "bad += [m for m in sys.modules if m.startswith(('findjax.sim', 'findjax.agent', 'findjax.train'))]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})


def test_rl_imports_only_itself_and_the_task_vocabulary():
    """Every import statement in findjax/rl (lazy ones included) names findjax.rl, findjax.tasks or findjax itself:
    the learner never reaches the simulator, agent, policy, training or robot floors."""
    import ast
    from pathlib import Path

    rl = Path(redq.__file__).parent
    bad = []
    for path in sorted(rl.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level > 1:  # above findjax/rl
                names = [f"findjax.{node.module or '?'}"]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module] if node.module != "findjax" else [f"findjax.{a.name}" for a in node.names]
            else:
                continue
            bad += [f"{path.name}:{node.lineno} {n}" for n in names if n.split(".")[0] == "findjax"
                    and n != "findjax" and not n.startswith(("findjax.rl", "findjax.tasks"))]
    assert len(list(rl.glob("*.py"))) >= 8 and not bad, bad


def test_weight_decay_and_clipping_switches():
    """use_weight_decay: AdamW's -lr * wd * p shows up exactly; use_grad_clip: Adam's first moment is 0.1 * the
    clipped gradient, whose global norm is max_grad_norm."""
    cfg = config.LearnerConfig(action_space=config.box_space((-1.0,), (1.0,)), encoder="identity", obs_dim=2,
                               proprio_dim=0, lang_dim=0, hidden=(8,), num_q=2, batch_size=8, utd=1, actor_every=1,
                               use_weight_decay=True, use_grad_clip=True)
    learner = redq.make_learner(cfg)
    step = jax.jit(learner.critic_step)
    hp = config.default_hparams(cfg, critic_lr=0.1)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0), hp)
    n = 8
    batch = replay.Transition(jax.random.normal(jax.random.PRNGKey(1), (n, 2)), jnp.zeros((n, 0)),
                              jnp.zeros(n, jnp.int32), jnp.zeros((n, 1)), jnp.full((n, 1), 0.5), jnp.ones(n) * 3,
                              jnp.ones(n), jnp.zeros((n, 2)), jnp.zeros((n, 0)), jnp.zeros((n, 1)))
    plain, _ = step(state, batch, jax.random.PRNGKey(2), hp)
    decayed, _ = step(state, batch, jax.random.PRNGKey(2), hp._replace(critic_weight_decay=jnp.float32(0.5)))
    w0 = np.asarray(state.params.critic["hidden"][0]["w"])
    np.testing.assert_allclose(np.asarray(decayed.params.critic["hidden"][0]["w"])
                               - np.asarray(plain.params.critic["hidden"][0]["w"]), -0.1 * 0.5 * w0, atol=1e-6)
    clipped, m = step(state, batch, jax.random.PRNGKey(2), hp._replace(max_grad_norm=jnp.float32(1e-3)))
    assert float(m["critic_grad_norm"]) > 1e-2
    group_mu = clipped.critic_opt.mu
    np.testing.assert_allclose(float(jax.tree.reduce(lambda a, b: a + b, jax.tree.map(
        lambda x: jnp.sum(x ** 2), group_mu))) ** 0.5, 0.1 * 1e-3, rtol=1e-4)
