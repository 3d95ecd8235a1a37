"""Checkpoints: bit-identical pytree round trips without pickle, `like` checks, atomic writes, run folders."""
import dataclasses
import zipfile
from typing import NamedTuple

import numpy as np
import pytest

import findjax  # noqa: F401
import jax
import jax.numpy as jnp

from findjax.io import checkpoint as C


class Adam(NamedTuple):
    mu: dict
    nu: dict
    count: jax.Array


class Learner(NamedTuple):
    params: dict
    opt: Adam
    key: jax.Array  # typed key
    raw_key: jax.Array  # uint32 PRNGKey
    step: int


def make_tree():
    k = jax.random.key(7)
    params = {"w": jax.random.normal(jax.random.key(1), (3, 4)), "b": jnp.array([-0.0, jnp.nan, jnp.inf])}
    return {
        "learner": Learner(
            params=params,
            opt=Adam(mu=jax.tree.map(jnp.zeros_like, params), nu=jax.tree.map(jnp.ones_like, params),
                     count=jnp.array(3, jnp.int32)),
            key=jax.random.split(k, 4),
            raw_key=jax.random.PRNGKey(11),
            step=123456789012,
        ),
        "replay": {"obs": np.arange(24, dtype=np.float32).reshape(2, 3, 4), "ptr": np.int64(5)},
        "half": jnp.array([1.5, -2.25], jnp.bfloat16),
        "hist": [jnp.array([True, False]), (0.1, None, "x")],
        "by_task": {7: np.uint8(9), 2: 0.5},
    }


def bits(x):
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        return ("key", str(jax.random.key_impl(x)), np.asarray(jax.random.key_data(x)).tobytes())
    if isinstance(x, (jax.Array, np.ndarray, np.generic)):
        a = np.asarray(x)
        return (type(x).__name__ if not isinstance(x, jax.Array) else "jax", a.dtype.name, a.shape, a.tobytes())
    return (type(x).__name__, repr(x))


def same_bits(a, b):
    la, ta = jax.tree_util.tree_flatten(a, is_leaf=lambda x: x is None)
    lb, tb = jax.tree_util.tree_flatten(b, is_leaf=lambda x: x is None)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        assert bits(x) == bits(y), (x, y)


def test_round_trip_with_like_bit_identical(tmp_path):
    tree = make_tree()
    C.save_checkpoint(tmp_path / "c.npz", tree, {"config": {"lr": 3e-4}, "n": np.int32(2)})
    back, meta = C.load_checkpoint(tmp_path / "c.npz", like=tree)
    assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(tree)
    assert type(back["learner"]) is Learner and type(back["learner"].opt) is Adam
    same_bits(back, tree)
    assert meta == {"config": {"lr": 3e-4}, "n": 2}
    # the restored typed key continues the same random stream
    np.testing.assert_array_equal(jax.random.normal(back["learner"].key[2], (5,)),
                                  jax.random.normal(tree["learner"].key[2], (5,)))
    assert back["learner"].step == 123456789012 and isinstance(back["learner"].step, int)


def test_restored_like_an_uncommitted_state_reuses_the_compiled_program(tmp_path):
    """jit keys its cache on committedness: restoring ``init``'s uncommitted arrays as committed ones made a resumed
    training run retrace its chunk. Uncommitted in, uncommitted out; committed (explicitly placed) stays so."""
    state = {"w": jnp.arange(6.0).reshape(2, 3), "n": jnp.int32(4), "key": jax.random.key(1),
             "placed": jax.device_put(jnp.ones(2), jax.devices()[0])}
    assert not state["w"].committed and state["placed"].committed
    C.save_checkpoint(tmp_path / "c.npz", state)
    back, _ = C.load_checkpoint(tmp_path / "c.npz", like=state)
    assert [x.committed for x in jax.tree.leaves(back)] == [x.committed for x in jax.tree.leaves(state)]
    step = jax.jit(lambda s: {**s, "w": s["w"] * 2, "n": s["n"] + 1})
    step(state)
    step(back)
    assert step._cache_size() == 1
    same_bits(back, state)


def test_round_trip_without_like(tmp_path):
    tree = make_tree()
    C.save_checkpoint(tmp_path / "c.npz", tree)
    back, _ = C.load_checkpoint(tmp_path / "c.npz")
    lr = back["learner"]
    assert type(lr).__name__ == "Learner" and lr._fields == Learner._fields  # namedtuple rebuilt, not imported
    assert lr.opt._fields == ("mu", "nu", "count")
    assert isinstance(lr.params["w"], jax.Array) and isinstance(back["replay"]["obs"], np.ndarray)
    assert isinstance(back["replay"]["ptr"], np.int64) and isinstance(back["by_task"][7], np.uint8)
    assert back["hist"][1] == (0.1, None, "x") and isinstance(back["hist"], list)
    same_bits(back, tree)


def test_no_pickle_anywhere(tmp_path):
    C.save_checkpoint(tmp_path / "c.npz", make_tree())
    with np.load(tmp_path / "c.npz", allow_pickle=False) as z:  # every member loads without pickle
        for name in z.files:
            assert z[name].dtype != object
    with pytest.raises(C.CheckpointError, match=r"\['o'\].*pickle"):
        C.save_checkpoint(tmp_path / "o.npz", {"o": np.array([{}, 1], dtype=object)})


def test_like_mismatch_names_the_leaf(tmp_path):
    tree = make_tree()
    C.save_checkpoint(tmp_path / "c.npz", tree)
    like = jax.tree.map(lambda x: x, tree)
    like["replay"] = {"obs": np.zeros((2, 3, 5), np.float32), "ptr": np.int64(0)}
    with pytest.raises(C.CheckpointError, match=r"\['replay'\]\['obs'\].*\(2, 3, 4\).*\(2, 3, 5\)"):
        C.load_checkpoint(tmp_path / "c.npz", like=like)
    like["replay"] = {"obs": np.zeros((2, 3, 4), np.float64), "ptr": np.int64(0)}
    with pytest.raises(C.CheckpointError, match=r"\['replay'\]\['obs'\].*float32.*float64"):
        C.load_checkpoint(tmp_path / "c.npz", like=like)
    like["replay"] = {"obs": np.zeros((2, 3, 4), np.float32), "ptr": np.int64(0), "extra": np.zeros(1)}
    with pytest.raises(C.CheckpointError, match="leaves"):
        C.load_checkpoint(tmp_path / "c.npz", like=like)
    like["replay"] = {"obs": np.zeros((2, 3, 4), np.float32), "ptrx": np.int64(0)}
    with pytest.raises(C.CheckpointError, match=r"\['replay'\]\['ptr'\] where like has \['replay'\]\['ptrx'\]"):
        C.load_checkpoint(tmp_path / "c.npz", like=like)
    like = jax.tree.map(lambda x: x, tree)
    like["learner"] = like["learner"]._replace(key=jax.random.PRNGKey(0))  # raw key where a typed key was saved
    with pytest.raises(C.CheckpointError, match=r"\.key"):
        C.load_checkpoint(tmp_path / "c.npz", like=like)


def test_like_shape_dtype_structs(tmp_path):
    tree = make_tree()
    C.save_checkpoint(tmp_path / "c.npz", tree)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype) if isinstance(x, jax.Array) else x,
                            tree)
    back, _ = C.load_checkpoint(tmp_path / "c.npz", like=abstract)
    same_bits(back, tree)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class EnvState:
    qpos: jax.Array
    t: jax.Array


def test_registered_dataclass_needs_like(tmp_path):
    tree = {"env": EnvState(qpos=jnp.arange(4.0), t=jnp.array(2))}
    C.save_checkpoint(tmp_path / "c.npz", tree)
    back, _ = C.load_checkpoint(tmp_path / "c.npz", like=tree)
    assert isinstance(back["env"], EnvState)
    same_bits(back, tree)
    with pytest.raises(C.CheckpointError, match="EnvState.*like="):
        C.load_checkpoint(tmp_path / "c.npz")


def test_atomic_save_keeps_previous_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "c.npz"
    C.save_checkpoint(p, {"a": np.arange(3)})

    def boom(f, **arrays):
        f.write(b"PK\x03\x04 partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        C.save_checkpoint(p, {"a": np.arange(5)})
    monkeypatch.undo()
    back, _ = C.load_checkpoint(p)
    np.testing.assert_array_equal(back["a"], np.arange(3))
    assert [q.name for q in tmp_path.iterdir()] == ["c.npz"]  # the temporary file was removed


def test_manager_keep_latest_restore(tmp_path):
    m = C.CheckpointManager(tmp_path / "run", keep=2)
    assert m.latest() is None
    for s in (10, 20, 30, 40):
        m.save(s, {"x": jnp.full((2,), float(s))}, {"loss": 1.0 / s})
    assert m.steps() == [30, 40] and m.latest() == 40
    r = m.restore()
    assert r.step == 40 and r.meta == {"loss": 1.0 / 40, "step": 40}
    np.testing.assert_array_equal(r.tree["x"], [40.0, 40.0])
    r = m.restore(30, like={"x": jnp.zeros(2)})
    np.testing.assert_array_equal(r.tree["x"], [30.0, 30.0])
    with pytest.raises(C.CheckpointError, match="no such checkpoint"):
        m.restore(10)


def test_half_written_checkpoint_is_ignored(tmp_path):
    run = tmp_path / "run"
    m = C.CheckpointManager(run, keep=3)
    m.save(1, {"x": np.arange(3)})
    # a crash during save(2): the temporary file is left behind, never renamed into place
    tmp = run / ".ckpt_0000000002.npz.tmp-4242-deadbeef"
    tmp.write_bytes(b"PK\x03\x04 half a zip")
    assert m.steps() == [1] and m.latest() == 1
    # a final-named file that is not a readable checkpoint (e.g. copied in truncated) is skipped by latest()
    full = m.path(1).read_bytes()
    m.path(3).write_bytes(full[: len(full) // 2])
    assert m.latest() == 1 and m.latest(valid_only=False) == 3
    with pytest.raises(C.CheckpointError, match="ckpt_0000000003"):
        m.restore(3)
    r = C.CheckpointManager(run).restore()  # a new manager (the resumed run) removes the leftover temp file
    assert r.step == 1 and not tmp.exists()
    np.testing.assert_array_equal(r.tree["x"], np.arange(3))
    assert zipfile.is_zipfile(m.path(1))


def _flip_a_data_byte(path):
    """Corrupt one byte inside the first leaf's data (the zip's CRC no longer matches): "Bad CRC-32" on read."""
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("leaf_00000.npy")
    at = info.header_offset + 30 + len(info.filename) + len(info.extra) + info.file_size - 1
    raw[at] ^= 0xFF
    path.write_bytes(bytes(raw))


def test_restore_falls_back_from_a_bad_crc_naming_the_skipped_file(tmp_path):
    m = C.CheckpointManager(tmp_path / "ck", keep=None)
    assert not (tmp_path / "ck").exists()  # created by the first save, not by the manager
    for s in (1, 2, 3):
        m.save(s, {"x": np.full(4, s, np.float32)})
    _flip_a_data_byte(m.path(3))
    r = m.restore()
    assert r.step == 2 and len(r.skipped) == 1 and r.skipped[0].startswith("ckpt_0000000003.npz (")
    assert "CRC" in r.skipped[0]
    np.testing.assert_array_equal(r.tree["x"], np.full(4, 2, np.float32))
    with pytest.raises(C.CheckpointError, match="CRC"):  # asked for by step: no fallback
        m.restore(3)
    # every file unreadable: named, not "no checkpoint"
    _flip_a_data_byte(m.path(2))
    m.path(1).write_bytes(b"not a zip")
    with pytest.raises(C.CheckpointError, match=r"3 checkpoint file\(s\), none readable: ckpt_0000000003"):
        m.restore()
    with pytest.raises(C.CheckpointError, match="no checkpoint file"):
        C.CheckpointManager(tmp_path / "empty").restore()
