"""findjax.rl.replay: ring-buffer insert with a validity mask, NaN refusal, wrap-around, mixed sampling."""
import functools

import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.rl import replay

SPEC = replay.transition_spec((3,), proprio_dim=2, act_dim=2)


def make_batch(n, start=0):
    """Rows whose every field encodes the row number, so rows can be traced through the buffer."""
    i = jnp.arange(start, start + n, dtype=jnp.float32)

    def fill(s):
        x = jnp.broadcast_to(i.reshape((n,) + (1,) * len(s.shape)), (n,) + tuple(s.shape))
        return x.astype(s.dtype)

    return jax.tree.map(fill, SPEC)


insert = jax.jit(replay.insert)


@pytest.fixture(scope="module")
def sample_mixed():
    traces = []

    def f(off, on, key, frac):
        traces.append(1)
        return replay.sample_mixed(off, on, key, 64, frac)

    return jax.jit(f), traces


def test_insert_wraps_and_overwrites_oldest():
    s = replay.init(SPEC, 5)
    s = insert(s, make_batch(3, 0))
    assert (int(s.ptr), int(s.size), int(s.inserted)) == (3, 3, 3)
    s = insert(s, make_batch(4, 3))  # rows 3..6 -> slots 3, 4, 0, 1
    assert (int(s.ptr), int(s.size), int(s.inserted)) == (2, 5, 7)
    np.testing.assert_array_equal(np.asarray(s.data.reward), [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(np.asarray(s.data.next_obs)[:, 0], [5, 6, 2, 3, 4])
    assert s.data.task.dtype == jnp.int32 and list(np.asarray(s.data.task)) == [5, 6, 2, 3, 4]


def test_nonfinite_rows_refused_and_counted_and_mask_respected():
    s = replay.init(SPEC, 8)
    b = make_batch(5, 10)
    b = b._replace(reward=b.reward.at[1].set(jnp.nan), next_obs=b.next_obs.at[3, 2].set(jnp.inf))
    valid = jnp.array([True, True, True, True, False])
    s = insert(s, b, valid)
    assert (int(s.size), int(s.refused), int(s.inserted)) == (2, 2, 2)
    np.testing.assert_array_equal(np.asarray(s.data.reward[:2]), [10, 12])  # contiguous, no gap
    assert np.all(np.isfinite(np.asarray(s.data.next_obs))) and np.all(np.isfinite(np.asarray(s.data.reward)))
    # an out-of-range task id is refused when num_tasks is given
    s2 = replay.insert(s, make_batch(1, 9), num_tasks=8)
    assert (int(s2.size), int(s2.refused)) == (2, 3)


def test_bad_batches_name_the_field():
    s = replay.init(SPEC, 4)
    b = make_batch(2)
    with pytest.raises(ValueError, match="'proprio'"):
        replay.insert(s, b._replace(proprio=jnp.zeros((2, 3))))
    with pytest.raises(ValueError, match="exceeds capacity"):
        replay.insert(s, make_batch(5))
    with pytest.raises(TypeError, match="Transition"):
        replay.insert(s, dict(b._asdict()))


def test_sample_only_filled_rows():
    s = insert(replay.init(SPEC, 100), make_batch(7, 1))
    b = jax.jit(functools.partial(replay.sample, batch_size=500))(s, jax.random.PRNGKey(0))
    r = np.asarray(b.reward)
    assert set(r.tolist()) == set(range(1, 8))
    np.testing.assert_array_equal(np.asarray(b.obs)[:, 0], r)  # fields of one row stay together


def test_mixed_fraction_traced(sample_mixed):
    f, traces = sample_mixed
    off = insert(replay.init(SPEC, 50), make_batch(20, 100))   # offline rows: reward >= 100
    on = insert(replay.init(SPEC, 50), make_batch(20, 0))      # online rows: reward < 100
    for frac, expect in [(0.5, 32), (0.25, 16), (1.0, 64), (0.0, 0)]:
        b = f(off, on, jax.random.PRNGKey(1), jnp.float32(frac))
        n_off = int(np.sum(np.asarray(b.reward) >= 100))
        assert n_off == expect, (frac, n_off)
    assert len(traces) == 1  # one compile for every fraction
    empty = replay.init(SPEC, 50)
    b = f(off, empty, jax.random.PRNGKey(2), jnp.float32(0.5))
    assert np.all(np.asarray(b.reward) >= 100)  # no online data yet: all offline
    b = f(empty, on, jax.random.PRNGKey(2), jnp.float32(0.5))
    assert np.all(np.asarray(b.reward) < 100)


def test_spec_from_config():
    from findjax.rl.config import LearnerConfig
    from findjax.train.encoding import learner_encoder

    spec = replay.spec_from_config(LearnerConfig(), learner_encoder(LearnerConfig()))
    assert spec.obs.shape == (53,) and spec.base_action.shape == (8,) and spec.next_base_action.shape == (8,)
    img = replay.spec_from_config(LearnerConfig(encoder="image", image_shape=(2, 16, 16, 3)))
    assert img.obs.shape == (2, 16, 16, 3) and img.obs.dtype == jnp.uint8


def test_bytes_per_transition_and_an_impossible_size_fails_with_its_numbers():
    """The state encoder's row is 564 B (2 x 53 z floats, 2 x 4 proprio, 3 x 8 actions, task, reward, done); a
    buffer larger than the device fails at once, naming rows, bytes and the limit; int32 pointers cap capacity."""
    from findjax.sim import scene as L

    spec = replay.transition_spec((L.Z_SIZE,), proprio_dim=4, act_dim=8)
    assert replay.bytes_per_transition(spec) == 4 * (2 * 53 + 2 * 4 + 3 * 8 + 3) == 564
    fp = replay.check_fits({"online": 1000}, spec)
    assert fp["total_bytes"] == 564_000 and fp["device_bytes"] > fp["total_bytes"]
    with pytest.raises(ValueError, match=r"online 10,000,000,000,000 rows x 564 B = .* GiB in all > 80% of"):
        replay.check_fits({"online": 10**13}, spec)
    with pytest.raises(ValueError, match="int32"):
        replay.init(SPEC, 2**31)
