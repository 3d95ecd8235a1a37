"""Curriculum: hand-worked windows, weights, masking, eps floor, initialisation, ordering, and sampling statistics."""
import collections

import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.agent import curriculum as C

update = jax.jit(C.update)
probs = jax.jit(C.probabilities)
sample = jax.jit(C.sample)


def outcomes_of(state, scope=0):
    """Window contents per task in insertion order (oldest first), from the ring buffer."""
    buf, cnt, pos = (np.asarray(x)[scope] for x in (state.outcomes, state.count, state.pos))
    k = buf.shape[-1]
    out = []
    for t in range(buf.shape[0]):
        start = (pos[t] - cnt[t]) % k
        out.append([int(buf[t, (start + i) % k]) for i in range(cnt[t])])
    return out


class RefCurriculum:
    """Straightforward reference: one deque of maxlen K per task, appended one outcome at a time."""

    def __init__(self, k=20):
        self.win = [collections.deque(maxlen=k) for _ in range(8)]

    def add(self, tasks, outs, valid):
        for t, o, v in zip(tasks, outs, valid):
            if v and 0 <= t < 8:
                self.win[t].append(int(o))

    def p(self):
        return np.array([np.mean(w) if w else 0.0 for w in self.win])


def test_empty_state_is_uniform_over_feasible():
    s = C.init()
    assert s.outcomes.shape == (1, 8, 20)
    np.testing.assert_array_equal(np.asarray(C.success_rate(s)), np.zeros((1, 8)))
    feas = jnp.asarray([[1, 1, 0, 0, 1, 0, 0, 0]], bool)
    want = [[1 / 3, 1 / 3, 0, 0, 1 / 3, 0, 0, 0]]
    np.testing.assert_allclose(np.asarray(probs(s, feas, 0.05, True)), want, atol=1e-7)


def test_hand_worked_window_weights_masking_and_floor():
    s = C.init()
    # task 0: 1,1,0,1 -> p = 0.75, w = 0.25; task 1: twenty 1s -> p = 1, w = eps; task 2: nothing -> w = 1
    # task 3: 0,0 -> p = 0, w = 1 (but masked)
    tasks = [0, 0, 0, 0] + [1] * 20 + [3, 3]
    outs = [1, 1, 0, 1] + [1] * 20 + [0, 0]
    for t, o in zip(tasks, outs):  # one at a time, W = 1
        s = update(s, jnp.array([t], jnp.int32), jnp.array([o]), jnp.array([True]))
    np.testing.assert_allclose(np.asarray(C.success_rate(s))[0, :4], [0.75, 1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(C.weights(s, 0.05))[0, :4], [0.25, 0.05, 1.0, 1.0])
    feas = jnp.asarray([[1, 1, 1, 0, 0, 0, 0, 0]], bool)
    want = [0.25 / 1.3, 0.05 / 1.3, 1 / 1.3, 0, 0, 0, 0, 0]
    np.testing.assert_allclose(np.asarray(probs(s, feas, 0.05, True))[0], want, rtol=1e-6)
    # eps floor raised to 0.3: task 0 goes to 0.3 as well
    np.testing.assert_allclose(np.asarray(probs(s, feas, 0.3, True))[0, :3], np.array([0.3, 0.3, 1.0]) / 1.6, rtol=1e-6)
    # eps = 0: a solved task is never picked
    np.testing.assert_allclose(np.asarray(probs(s, feas, 0.0, True))[0, :3], [0.2, 0.0, 0.8], rtol=1e-6)
    # eps = 0 and only the solved task feasible: uniform fallback over feasible
    only1 = jnp.asarray([[0, 1, 0, 0, 0, 0, 0, 0]], bool)
    np.testing.assert_allclose(np.asarray(probs(s, only1, 0.0, True))[0], np.eye(8)[1])
    # curriculum off: uniform over feasible
    np.testing.assert_allclose(np.asarray(probs(s, feas, 0.05, False))[0, :3], [1 / 3] * 3, rtol=1e-6)
    # nothing feasible: zeros, and sample says -1
    none = jnp.zeros((1, 8), bool)
    np.testing.assert_array_equal(np.asarray(probs(s, none, 0.05, True)), np.zeros((1, 8)))
    assert int(sample(s, none, jax.random.key(0), 0.05, True)[0]) == -1


def test_ring_overwrites_oldest():
    s = C.init()
    one = lambda s, o: update(s, jnp.array([5], jnp.int32), jnp.array([o]), jnp.array([True]))  # noqa: E731
    for _ in range(5):
        s = one(s, 1)
    for _ in range(20):
        s = one(s, 0)
    assert float(C.success_rate(s)[0, 5]) == 0.0  # the five 1s fell out of the window of 20
    assert int(s.count[0, 5]) == 20 and int(s.total[0, 5]) == 25 and int(s.pos[0, 5]) == 5
    s = one(s, 1)
    assert float(C.success_rate(s)[0, 5]) == pytest.approx(1 / 20)


def test_several_at_once_in_workspace_order():
    s = C.init(window=4)
    # two earlier outcomes of task 0 (1, 1): pos = 2
    s = update(s, jnp.array([0, 0], jnp.int32), jnp.array([1, 1]), jnp.array([True, True]))
    # seven workspaces finish at once, all task 0 (more than K = 4 at once), plus noise entries that must not enter
    tasks = jnp.array([0, 0, 0, 2, 0, 0, 0, -1, 0, 0], jnp.int32)
    outs = jnp.array([1, 1, 1, 1, 0, 0, 1, 1, 0, 1])
    valid = jnp.array([True, True, True, True, True, True, True, True, True, False])
    s = update(s, tasks, outs, valid)
    # task 0's valid outcomes in workspace order: 1,1,1,0,0,1,0 -> the last four: 0,0,1,0
    assert outcomes_of(s)[0] == [0, 0, 1, 0]
    assert float(C.success_rate(s)[0, 0]) == 0.25
    # hand-worked ring slots: pos 2, ranks 3..6 kept -> slots 1,2,3,0 hold 0,0,1,0
    assert np.asarray(s.outcomes)[0, 0].astype(int).tolist() == [0, 0, 0, 1]
    assert int(s.pos[0, 0]) == (2 + 7) % 4 and int(s.count[0, 0]) == 4 and int(s.total[0, 0]) == 9
    assert outcomes_of(s)[2] == [1]
    assert int(s.total.sum()) == 10  # -1 task and valid=False did not enter


def test_matches_sequential_reference_random_batches():
    rng = np.random.default_rng(0)
    traces = []
    upd = jax.jit(lambda *a: (traces.append(1), C.update(*a))[1])
    s, ref = C.init(), RefCurriculum()
    for _ in range(30):
        w = 16
        tasks = rng.integers(-1, 8, size=w).astype(np.int32)
        tasks[: rng.integers(0, 12)] = 3  # often many of one task at once, sometimes more than K over a few steps
        outs = rng.random(w) < 0.6
        valid = rng.random(w) < 0.8
        s = upd(s, jnp.asarray(tasks), jnp.asarray(outs), jnp.asarray(valid))
        ref.add(tasks, outs, valid)
        assert outcomes_of(s) == [list(w_) for w_ in ref.win]
    np.testing.assert_allclose(np.asarray(C.success_rate(s))[0], ref.p(), rtol=1e-6)
    assert len(traces) == 1  # 30 updates of the same shapes trace once


def test_more_than_k_at_once_matches_reference():
    w = 50
    tasks = np.array([1] * 30 + [6] * 20, np.int32)[np.random.default_rng(1).permutation(w)]
    outs = np.random.default_rng(2).random(w) < 0.5
    s = update(C.init(), jnp.asarray(tasks), jnp.asarray(outs), jnp.ones(w, bool))
    ref = RefCurriculum()
    ref.add(tasks, outs, np.ones(w, bool))
    assert outcomes_of(s) == [list(x) for x in ref.win]


def test_per_workspace_scope():
    s = C.init(num_scopes=3)
    s = update(s, jnp.array([0, 0, 1], jnp.int32), jnp.array([1, 0, 1]), jnp.array([True, True, False]))
    s = update(s, jnp.array([0, 2, 1], jnp.int32), jnp.array([1, 1, 0]), jnp.array([True, True, True]))
    p = np.asarray(C.success_rate(s))
    np.testing.assert_allclose(p[0, :3], [1.0, 0.0, 0.0])  # workspace 0: task 0 -> 1, 1
    np.testing.assert_allclose(p[1, :3], [0.0, 0.0, 1.0])  # workspace 1: task 0 -> 0; task 2 -> 1
    np.testing.assert_allclose(p[2, :3], [0.0, 0.0, 0.0])  # workspace 2: first invalid, then task 1 -> 0
    assert np.asarray(s.count)[2].tolist() == [0, 1, 0, 0, 0, 0, 0, 0]
    feas = jnp.ones((3, 8), bool)
    P = np.asarray(probs(s, feas, 0.05, True))
    np.testing.assert_allclose(P[0, 0], 0.05 / 7.05, rtol=1e-6)  # own history only
    np.testing.assert_allclose(P[1, 0], 1 / 7.05, rtol=1e-6)
    with pytest.raises(ValueError, match="scopes"):
        C.update(s, jnp.zeros(4, jnp.int32), jnp.zeros(4), jnp.ones(4, bool))
    with pytest.raises(ValueError, match="scopes"):
        C.probabilities(s, jnp.ones((4, 8), bool))


def test_init_from_outcomes():
    rows = [[1, 1, 0], [], [1] * 5 + [0] * 20, [0, 1], [1], [0], [1, 0, 1, 1], [0] * 20]
    s = C.init_from_outcomes(rows)
    p = np.asarray(C.success_rate(s))[0]
    # fewer than K: mean over the filled part; none: 0; more than K: the last K (twenty 0s)
    np.testing.assert_allclose(p, [2 / 3, 0, 0, 0.5, 1, 0, 0.75, 0], rtol=1e-6)
    assert np.asarray(s.count)[0].tolist() == [3, 0, 20, 2, 1, 1, 4, 20]
    assert outcomes_of(s)[0] == [1, 1, 0]
    np.testing.assert_allclose(np.asarray(C.weights(s, 0.05))[0, 1], 1.0)
    # the padded-array path, jitted, gives the same state
    n = 25
    arr = np.zeros((8, n), np.float32)
    msk = np.zeros((8, n), bool)
    for i, r in enumerate(rows):
        arr[i, : len(r)], msk[i, : len(r)] = r, True
    s2 = jax.jit(C.init_from_outcomes)(jnp.asarray(arr), jnp.asarray(msk))
    for a, b in zip(s, s2):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # online outcomes after a partial init fill the window up before dropping any
    s3 = update(s, jnp.array([0] * 17, jnp.int32), jnp.ones(17), jnp.ones(17, bool))
    assert int(s3.count[0, 0]) == 20 and float(C.success_rate(s3)[0, 0]) == pytest.approx(19 / 20)
    # per-workspace scopes all start from the evaluation
    s4 = C.init_from_outcomes(rows, num_scopes=5)
    np.testing.assert_allclose(np.asarray(C.success_rate(s4)), np.tile(p, (5, 1)), rtol=1e-6)
    with pytest.raises(ValueError, match="outcomes"):
        C.init_from_outcomes([[1]] * 7)
    with pytest.raises(ValueError, match=r"outcomes\[1\]"):
        C.init_from_outcomes([[1], [2]] + [[]] * 6)


def test_traced_eps_and_switch_vmapped():
    s = C.init_from_outcomes([[1] * 10, [0] * 10, [1, 0]] + [[]] * 5)
    feas = jnp.asarray([[1, 1, 1, 0, 0, 0, 0, 0]], bool)
    f = jax.jit(jax.vmap(C.probabilities, in_axes=(None, None, 0, 0)))
    P = np.asarray(f(s, feas, jnp.array([0.05, 0.5, 0.05]), jnp.array([True, True, False])))[:, 0, :3]
    np.testing.assert_allclose(P[0], np.array([0.05, 1.0, 0.5]) / 1.55, rtol=1e-6)
    np.testing.assert_allclose(P[1], np.array([0.5, 1.0, 0.5]) / 2.0, rtol=1e-6)
    np.testing.assert_allclose(P[2], [1 / 3] * 3, rtol=1e-6)
    # sample and update vmapped over runs (keys, eps, switch, and stacked states)
    feas4 = jnp.tile(feas, (4, 1))
    ids = jax.jit(jax.vmap(C.sample, in_axes=(None, None, 0, 0, 0)))(
        s, feas4, jax.random.split(jax.random.key(0), 3), jnp.array([0.05, 0.5, 0.05]), jnp.array([True, True, False])
    )
    assert ids.shape == (3, 4) and bool(jnp.all((ids >= 0) & (ids <= 2)))
    states = jax.tree.map(lambda x: jnp.stack([x, x]), s)
    out = jax.jit(jax.vmap(C.update))(
        states, jnp.array([[0], [1]], jnp.int32), jnp.array([[0], [1]]), jnp.ones((2, 1), bool)
    )
    np.testing.assert_allclose(np.asarray(C.success_rate(out))[:, 0, :2], [[10 / 11, 0.0], [1.0, 1 / 11]], rtol=1e-6)
    with pytest.raises(ValueError, match="eps"):
        C.probabilities(s, feas, 1.5)


def test_sampled_frequencies_match_P():
    s = C.init_from_outcomes([[1] * 10, [0] * 10, [1, 0], [1, 1, 1, 0], [], [1] * 19 + [0], [0, 0, 1], [1] * 3])
    w = 40000
    # two feasibility patterns across the workspaces; one workspace with none
    feas = np.zeros((w, 8), bool)
    feas[: w // 2] = [1, 1, 1, 1, 1, 1, 0, 1]
    feas[w // 2:] = [1, 0, 1, 0, 1, 0, 1, 0]
    feas[-1] = False
    feas = jnp.asarray(feas)
    P = np.asarray(probs(s, feas, 0.05, True))
    ids = np.asarray(sample(s, feas, jax.random.key(7), 0.05, True))
    assert ids[-1] == -1 and (ids[:-1] >= 0).all()
    assert np.asarray(feas)[np.arange(w - 1), ids[:-1]].all()  # never an infeasible task
    # chi-square goodness of fit per pattern; bound = the 99.99% quantile of chi2 (df 6: 27.86, df 3: 21.11),
    # and every task within 5 binomial sigma
    for rows, df, crit in ((slice(0, w // 2), 6, 27.86), (slice(w // 2, w - 1), 3, 21.11)):
        n = ids[rows].size
        p = P[rows][0]
        counts = np.bincount(ids[rows], minlength=8)
        m = p > 0
        assert m.sum() == df + 1
        exp = n * p[m]
        chi2 = float(((counts[m] - exp) ** 2 / exp).sum())
        assert chi2 < crit, (chi2, counts, exp)
        assert (np.abs(counts[m] - exp) < 5 * np.sqrt(exp * (1 - p[m]))).all()
        assert counts[~m].sum() == 0
    # uniform when off
    ids = np.asarray(sample(s, feas[: w // 2], jax.random.key(8), 0.05, False))
    counts = np.bincount(ids, minlength=8)[[0, 1, 2, 3, 4, 5, 7]]
    exp = (w // 2) / 7
    assert ((counts - exp) ** 2 / exp).sum() < 27.86


def test_window_in_episodes_scales_with_the_workspaces():
    """train.window_episodes = e: the shared window holds max(window, ceil(e W / 8)) outcomes per task, about e
    episodes of every workspace; 0 keeps K = window; it excludes per-workspace windows; the schedule reports K."""
    from findjax.train import fused

    cfg = fused.TrainConfig(num_workspaces=4096, window_episodes=2.0, min_online=256)
    assert fused.curriculum_window(cfg) == 1024
    assert fused.curriculum_window(fused.TrainConfig(num_workspaces=32, window_episodes=2.0)) == 20
    assert fused.curriculum_window(fused.TrainConfig(num_workspaces=4096)) == C.DEFAULT_WINDOW
    assert fused.schedule(cfg)["curriculum_window_per_task"] == 1024
    with pytest.raises(ValueError, match="per_workspace_history"):
        fused.TrainConfig(window_episodes=1.0, per_workspace_history=True)
    with pytest.raises(ValueError, match="window_episodes"):
        fused.TrainConfig(window_episodes=-1.0)
    # a window that large still keeps the last K in workspace order
    st = C.update(C.init(1, 1024), jnp.zeros(3000, jnp.int32), jnp.arange(3000) >= 1976)
    assert int(st.count[0, 0]) == 1024 and float(C.success_rate(st)[0, 0]) == 1.0
