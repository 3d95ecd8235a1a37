"""LeRobot v3.0 datasets: round trip, the v3.0 layout, crash safety and clear errors on bad files."""
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import findjax  # noqa: F401
from findjax.io import lerobot as L

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

REPO = Path(__file__).resolve().parent.parent
FPS = 15
TASKS = ["Put a cube into the bowl", "Open the drawer", "Put a cube into the bowl"]
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "g"]},
    "action": {"dtype": "float32", "shape": [8], "names": None},
    "next.reward": {"dtype": "float32", "shape": [1], "names": None},
    "next.done": {"dtype": "bool", "shape": [1], "names": None},
    "observation.images.front": {"dtype": "image", "shape": [6, 8, 3], "names": ["height", "width", "channels"]},
}


def make_episode(rng, t):
    return {
        "observation.state": rng.normal(size=(t, 4)).astype(np.float32),
        "action": rng.normal(size=(t, 8)).astype(np.float32),
        "next.reward": (np.arange(t) == t - 1).astype(np.float32),
        "next.done": np.arange(t) == t - 1,
        "observation.images.front": rng.integers(0, 256, size=(t, 6, 8, 3), dtype=np.uint8),
    }


@pytest.fixture(scope="module")
def episodes():
    rng = np.random.default_rng(0)
    return [make_episode(rng, t) for t in (5, 7, 4)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, episodes):
    root = tmp_path_factory.mktemp("lr") / "demo"
    L.write_dataset(root, episodes, TASKS, FPS, FEATURES, robot_type="panda")
    return root


def test_round_trip_identical(dataset, episodes):
    info, back = L.read_dataset(dataset)
    assert len(back) == 3
    start = 0
    for i, (ep, rb) in enumerate(zip(episodes, back)):
        t = len(ep["action"])
        for k, v in ep.items():
            assert rb[k].dtype == v.dtype, k
            np.testing.assert_array_equal(rb[k], v, err_msg=k)
        assert rb["task"] == TASKS[i]
        np.testing.assert_array_equal(rb["frame_index"], np.arange(t))
        np.testing.assert_array_equal(rb["episode_index"], np.full(t, i))
        np.testing.assert_array_equal(rb["index"], np.arange(start, start + t))
        np.testing.assert_array_equal(rb["task_index"], np.full(t, [0, 1, 0][i]))
        np.testing.assert_array_equal(rb["timestamp"], (np.arange(t) / FPS).astype(np.float32))
        assert rb["timestamp"].dtype == np.float32
        start += t
    # written again from what was read (default features and 'task' included): identical files' content
    _, sub = L.read_dataset(dataset, episodes=[2, 0])
    np.testing.assert_array_equal(sub[0]["action"], episodes[2]["action"])
    np.testing.assert_array_equal(sub[1]["action"], episodes[0]["action"])


def test_rewrite_from_read(tmp_path, dataset, episodes):
    info, back = L.read_dataset(dataset)
    L.write_dataset(tmp_path / "copy", back, None, info["fps"], robot_type="panda",
                    features={k: v for k, v in info["features"].items() if k not in L.DEFAULT_FEATURES})
    info2, back2 = L.read_dataset(tmp_path / "copy")
    assert info2 == info
    for a, b in zip(back, back2):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])


def test_layout_info_json(dataset):
    files = sorted(p.relative_to(dataset).as_posix() for p in dataset.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/stats.json", "meta/tasks.parquet"]
    info = json.loads((dataset / "meta/info.json").read_text())
    assert list(info) == list(L.INFO_KEYS) == [
        "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
        "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features"]
    assert info["codebase_version"] == "v3.0"
    assert info["robot_type"] == "panda"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 16, 2)
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (1000, 100, 200)
    assert info["fps"] == FPS
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    feats = info["features"]
    assert list(feats) == list(FEATURES) + ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    for k, ft in FEATURES.items():
        assert feats[k] == ft, k
    assert feats["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        assert feats[k] == {"dtype": "int64", "shape": [1], "names": None}


def test_layout_data_parquet(dataset):
    pf = pq.ParquetFile(dataset / "data/chunk-000/file-000.parquet")
    s = pf.schema_arrow
    assert s.names == list(FEATURES) + ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert s.field("observation.state").type == pa.list_(pa.float32(), 4)  # HF Sequence(length=4)
    assert s.field("action").type == pa.list_(pa.float32(), 8)
    assert s.field("next.reward").type == pa.float32()  # HF Value: shape [1] is a scalar column
    assert s.field("next.done").type == pa.bool_()
    assert s.field("observation.images.front").type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert s.field("timestamp").type == pa.float32()
    for k in ("frame_index", "episode_index", "index", "task_index"):
        assert s.field(k).type == pa.int64()
    hf = json.loads(s.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.images.front"] == {"_type": "Image"}
    assert hf["action"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 8, "_type": "Sequence"}
    assert hf["next.done"] == {"dtype": "bool", "_type": "Value"}
    assert pf.metadata.num_row_groups == 3  # one row group per episode
    img = pf.read(columns=["observation.images.front"]).column(0).combine_chunks()
    assert img.field("bytes")[0].as_py()[:8] == b"\x89PNG\r\n\x1a\n"
    assert img.field("path").to_pylist()[:2] == ["frame-000000.png", "frame-000001.png"]


def test_layout_tasks_parquet(dataset):
    t = pq.read_table(dataset / "meta/tasks.parquet")
    assert t.schema.field("task_index").type == pa.int64()
    assert t.schema.field("task").type == pa.string()
    assert t.column("task").to_pylist() == ["Put a cube into the bowl", "Open the drawer"]
    assert t.column("task_index").to_pylist() == [0, 1]
    pandas_meta = json.loads(t.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["task"]  # pd.read_parquet gives a DataFrame indexed by `task`
    assert [c["name"] for c in pandas_meta["columns"]] == ["task_index", "task"]
    assert L.read_tasks(dataset) == ["Put a cube into the bowl", "Open the drawer"]


def test_layout_episodes_parquet(dataset, episodes):
    t = pq.read_table(dataset / "meta/episodes/chunk-000/file-000.parquet")
    names = t.column_names
    assert names[:7] == ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                         "dataset_from_index", "dataset_to_index"]
    assert names[-2:] == ["meta/episodes/chunk_index", "meta/episodes/file_index"]
    stats_cols = [c for c in names if c.startswith("stats/")]
    want = [f"stats/{k}/{s}" for k in list(FEATURES) + list(L.DEFAULT_FEATURES) for s in L.STAT_KEYS]
    assert stats_cols == want
    assert L.STAT_KEYS == ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
    assert t.column("episode_index").to_pylist() == [0, 1, 2]
    assert t.column("tasks").to_pylist() == [[TASKS[0]], [TASKS[1]], [TASKS[2]]]
    assert t.column("length").to_pylist() == [5, 7, 4]
    assert t.column("dataset_from_index").to_pylist() == [0, 5, 12]
    assert t.column("dataset_to_index").to_pylist() == [5, 12, 16]
    assert t.column("data/chunk_index").to_pylist() == [0, 0, 0]
    assert t.column("data/file_index").to_pylist() == [0, 0, 0]
    assert t.column("meta/episodes/file_index").to_pylist() == [0, 0, 0]
    for c in ("episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index"):
        assert t.schema.field(c).type == pa.int64(), c
    # episode 1's stats, against numpy
    a = episodes[1]["action"].astype(np.float64)
    np.testing.assert_allclose(t.column("stats/action/min")[1].as_py(), a.min(0), rtol=0, atol=0)
    np.testing.assert_allclose(t.column("stats/action/mean")[1].as_py(), a.mean(0), rtol=1e-12)
    np.testing.assert_allclose(t.column("stats/action/std")[1].as_py(), a.std(0), rtol=1e-12)
    np.testing.assert_allclose(t.column("stats/action/q50")[1].as_py(), np.median(a, 0), rtol=1e-12)
    assert t.column("stats/action/count")[1].as_py() == [7]
    assert t.column("stats/next.reward/max")[1].as_py() == [1.0]
    img = np.asarray(t.column("stats/observation.images.front/mean")[1].as_py())
    assert img.shape == (3, 1, 1)  # per channel, channel first, in [0, 1]
    np.testing.assert_allclose(img[:, 0, 0], episodes[1]["observation.images.front"].mean((0, 1, 2)) / 255,
                               rtol=1e-12)


def test_stats_json(dataset, episodes):
    stats = json.loads((dataset / "meta/stats.json").read_text())
    assert set(stats) == set(FEATURES) | set(L.DEFAULT_FEATURES)
    for k in stats:
        assert list(stats[k]) == list(L.STAT_KEYS), k
    allact = np.concatenate([e["action"] for e in episodes]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], allact.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["action"]["std"], allact.std(0), rtol=1e-12)
    np.testing.assert_allclose(stats["action"]["q01"], np.quantile(allact, 0.01, axis=0), rtol=1e-12)
    np.testing.assert_allclose(stats["action"]["q99"], np.quantile(allact, 0.99, axis=0), rtol=1e-12)
    assert stats["action"]["count"] == [16]
    assert stats["index"]["min"] == [0.0] and stats["index"]["max"] == [15.0]
    assert stats["next.done"]["mean"] == [3 / 16]
    # image stats aggregated over episodes: mean is exact
    allimg = np.concatenate([e["observation.images.front"] for e in episodes]).astype(np.float64) / 255
    np.testing.assert_allclose(np.asarray(stats["observation.images.front"]["mean"])[:, 0, 0],
                               allimg.mean((0, 1, 2)), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(stats["observation.images.front"]["std"])[:, 0, 0],
                               allimg.std((0, 1, 2)), rtol=1e-10)
    assert L.read_stats(dataset)["action"]["mean"].shape == (8,)


def test_file_and_chunk_rollover(tmp_path):
    rng = np.random.default_rng(1)
    eps = [{"action": rng.normal(size=(20, 8)).astype(np.float32)} for _ in range(4)]
    # ~700 bytes per episode, limit ~1 KB: one episode per file; chunks_size=2 -> chunk-000 holds 2 files
    L.write_dataset(tmp_path / "d", eps, ["t"] * 4, 10, chunks_size=2, data_files_size_in_mb=0.001)
    files = sorted(p.relative_to(tmp_path / "d").as_posix() for p in (tmp_path / "d/data").rglob("*.parquet"))
    assert files == ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                     "data/chunk-001/file-000.parquet", "data/chunk-001/file-001.parquet"]
    rows = L.read_episodes_meta(tmp_path / "d")
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    _, back = L.read_dataset(tmp_path / "d")
    for a, b in zip(eps, back):
        np.testing.assert_array_equal(a["action"], b["action"])
    np.testing.assert_array_equal(back[3]["index"], np.arange(60, 80))


def test_overwrite_and_atomic(tmp_path, episodes):
    root = tmp_path / "d"
    L.write_dataset(root, episodes[:1], TASKS[:1], FPS, FEATURES)
    with pytest.raises(FileExistsError):
        L.write_dataset(root, episodes[:2], TASKS[:2], FPS, FEATURES)
    bad = dict(episodes[1])
    bad["action"] = bad["action"][:, :7]
    with pytest.raises(L.LeRobotFormatError, match="action"):
        L.write_dataset(root, [episodes[0], bad], TASKS[:2], FPS, FEATURES, overwrite=True)
    assert L.read_info(root)["total_episodes"] == 1  # the failed write left the old dataset untouched
    L.write_dataset(root, episodes[:2], TASKS[:2], FPS, FEATURES, overwrite=True)
    assert L.read_info(root)["total_episodes"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]  # no temporary directories left


def test_write_input_errors(tmp_path, episodes):
    ep = dict(episodes[0])
    ep["action"] = ep["action"].copy()
    ep["action"][2, 3] = np.nan
    with pytest.raises(L.LeRobotFormatError, match="non-finite.*'action'"):
        L.write_dataset(tmp_path / "a", [ep], ["t"], FPS, FEATURES)
    with pytest.raises(L.LeRobotFormatError, match="no task"):
        L.write_dataset(tmp_path / "b", [episodes[0]], None, FPS, FEATURES)
    with pytest.raises(L.LeRobotFormatError, match="complex128 cannot be stored as float32"):
        L.write_dataset(tmp_path / "c", [{**episodes[0], "action": np.ones((5, 8), complex)}], ["t"], FPS,
                        FEATURES)
    ep = {k: v for k, v in episodes[0].items() if k != "next.done"}
    with pytest.raises(L.LeRobotFormatError, match="lacks feature 'next.done'"):
        L.write_dataset(tmp_path / "d", [ep], ["t"], FPS, FEATURES)
    with pytest.raises(L.LeRobotFormatError, match="'/'"):
        L.write_dataset(tmp_path / "e", [{"a/b": np.zeros(3)}], ["t"], FPS)
    assert not any(tmp_path.iterdir())


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_bad_file_truncated_parquet(tmp_path, dataset):
    root = _copy(dataset, tmp_path / "d")
    p = root / "data/chunk-000/file-000.parquet"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(L.LeRobotFormatError, match=r"truncated or corrupt.*file data/chunk-000/file-000\.parquet"):
        L.read_dataset(root)
    p = root / "meta/episodes/chunk-000/file-000.parquet"
    p.write_bytes(p.read_bytes()[:-10])
    with pytest.raises(L.LeRobotFormatError, match=r"file meta/episodes/chunk-000/file-000\.parquet"):
        L.read_dataset(root)


def test_bad_file_missing_key(tmp_path, dataset):
    root = _copy(dataset, tmp_path / "d")
    info = json.loads((root / "meta/info.json").read_text())
    del info["fps"]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(L.LeRobotFormatError, match=r"missing key \(file meta/info.json, field 'fps'\)"):
        L.read_dataset(root)
    info["fps"] = FPS
    del info["features"]["action"]["dtype"]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(L.LeRobotFormatError, match=r"features.action.dtype"):
        L.read_dataset(root)
    info["features"]["action"]["dtype"] = "float32"
    info["codebase_version"] = "v2.1"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(L.LeRobotFormatError, match="codebase_version"):
        L.read_dataset(root)


def test_bad_file_wrong_shape(tmp_path, dataset):
    root = _copy(dataset, tmp_path / "d")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["action"]["shape"] = [7]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(L.LeRobotFormatError, match=r"\[7\].*file data/chunk-000/file-000.parquet, field 'action'"):
        L.read_dataset(root)
    info["features"]["action"]["shape"] = [8]
    info["features"]["observation.images.front"]["shape"] = [8, 6, 3]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(L.LeRobotFormatError, match=r"image of shape.*field 'observation.images.front'"):
        L.read_dataset(root)
    info["features"]["observation.images.front"]["shape"] = [6, 8, 3]
    info["features"]["next.reward"]["dtype"] = "float64"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(L.LeRobotFormatError, match=r"float32 does not match.*float64.*'next.reward'"):
        L.read_dataset(root)


def test_bad_file_missing_files(tmp_path, dataset):
    root = _copy(dataset, tmp_path / "d")
    (root / "data/chunk-000/file-000.parquet").unlink()
    with pytest.raises(L.LeRobotFormatError, match=r"missing parquet file \(file data/chunk-000/file-000"):
        L.read_dataset(root)
    (root / "meta/tasks.parquet").unlink()
    with pytest.raises(L.LeRobotFormatError, match=r"file meta/tasks.parquet"):
        L.read_dataset(root)
    (root / "meta/info.json").unlink()
    with pytest.raises(L.LeRobotFormatError, match=r"meta/info.json"):
        L.read_dataset(root)
    # inconsistent totals
    root = _copy(dataset, tmp_path / "e")
    info = json.loads((root / "meta/info.json").read_text())
    info["total_episodes"] = 4
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(L.LeRobotFormatError, match=r"episode\(s\) \[3\] are missing"):
        L.read_dataset(root)


def test_incremental_writer_each_episode_persisted(tmp_path, episodes):
    root = tmp_path / "live"
    w = L.DatasetWriter(root, FPS, FEATURES, robot_type="panda")
    assert L.read_info(root)["total_episodes"] == 0  # a valid empty dataset from the start
    assert L.read_dataset(root)[1] == []
    w.add_episode(episodes[0], TASKS[0])
    w.add_episode(episodes[1], TASKS[1])
    # not closed: both finished episodes are readable already
    _, back = L.read_dataset(root)
    assert len(back) == 2 and back[1]["task"] == TASKS[1]
    np.testing.assert_array_equal(back[1]["action"], episodes[1]["action"])
    w.add_episode(episodes[2], TASKS[2])
    w.close()
    _, back = L.read_dataset(root)
    assert [len(b["action"]) for b in back] == [5, 7, 4]
    assert pq.ParquetFile(root / "data/chunk-000/file-000.parquet").metadata.num_row_groups == 3
    with pytest.raises(FileExistsError):
        L.DatasetWriter(root, FPS, FEATURES)


CRASH_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    sys.path.insert(0, {repo!r})
    from findjax.io import lerobot as L
    rng = np.random.default_rng(5)
    w = L.DatasetWriter({root!r}, 10, {{"action": {{"dtype": "float32", "shape": [3], "names": None}}}})
    for i in range(2):
        w.add_episode({{"action": rng.normal(size=(6 + i, 3)).astype(np.float32)}}, "task %d" % i)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_sigkill_then_resume(tmp_path):
    root = tmp_path / "crash"
    r = subprocess.run([sys.executable, "-c", CRASH_SCRIPT.format(repo=str(REPO), root=str(root))],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == -signal.SIGKILL, r.stderr
    rng = np.random.default_rng(5)
    want = [rng.normal(size=(6 + i, 3)).astype(np.float32) for i in range(2)]
    _, back = L.read_dataset(root)
    assert len(back) == 2
    for a, b in zip(want, back):
        np.testing.assert_array_equal(a, b["action"])
    w = L.DatasetWriter.resume(root)
    w.add_episode({"action": np.ones((3, 3), np.float32)}, "task 0")
    w.close()
    info, back = L.read_dataset(root)
    assert info["total_episodes"] == 3 and info["total_frames"] == 16 and info["total_tasks"] == 2
    np.testing.assert_array_equal(back[2]["action"], np.ones((3, 3), np.float32))
    np.testing.assert_array_equal(back[2]["index"], np.arange(13, 16))
    np.testing.assert_array_equal(back[2]["task_index"], [0, 0, 0])
    # as LeRobot does on resume, the new episode went to the next data file
    assert [r["data/file_index"] for r in L.read_episodes_meta(root)] == [0, 0, 1]
    stats = L.read_stats(root)
    allact = np.concatenate(want + [np.ones((3, 3), np.float32)]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], allact.mean(0), rtol=1e-12)


def test_interrupted_commit_is_ignored_then_repaired(tmp_path, episodes, monkeypatch):
    root = tmp_path / "d"
    w = L.DatasetWriter(root, FPS, FEATURES)
    w.add_episode(episodes[0], "a")
    w.add_episode(episodes[1], "a")
    real = L.atomic_write_text

    def failing(path, text):
        if Path(path).name == "info.json":
            raise OSError("simulated crash before the commit record")
        real(path, text)

    monkeypatch.setattr(L, "atomic_write_text", failing)
    with pytest.raises(OSError, match="simulated"):
        w.add_episode(episodes[2], "a new task")
    monkeypatch.setattr(L, "atomic_write_text", real)
    with pytest.raises(RuntimeError, match="resume"):
        w.add_episode(episodes[2], "a")
    # data file, episodes parquet and tasks.parquet already hold episode 2 / its task; info.json does not
    assert pq.read_metadata(root / "data/chunk-000/file-000.parquet").num_rows == 16
    assert pq.read_table(root / "meta/tasks.parquet").num_rows == 2
    info, back = L.read_dataset(root)
    assert info["total_episodes"] == 2 and len(back) == 2
    np.testing.assert_array_equal(back[1]["action"], episodes[1]["action"])
    w2 = L.DatasetWriter.resume(root)
    assert pq.read_metadata(root / "data/chunk-000/file-000.parquet").num_rows == 12  # uncommitted rows dropped
    assert pq.read_table(root / "meta/tasks.parquet").column("task").to_pylist() == ["a"]
    assert pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").num_rows == 2
    w2.add_episode(episodes[2], "b")
    w2.close()
    info, back = L.read_dataset(root)
    assert info["total_episodes"] == 3 and L.read_tasks(root) == ["a", "b"]
    np.testing.assert_array_equal(back[2]["observation.images.front"], episodes[2]["observation.images.front"])
    assert back[2]["task"] == "b"


def test_per_frame_tasks(tmp_path):
    ep = {"action": np.arange(8, dtype=np.float32).reshape(4, 2)}
    frame_tasks = ["Open the drawer", "Open the drawer", "Close the drawer", "Close the drawer"]
    L.write_dataset(tmp_path / "d", [ep], [frame_tasks], 5)
    _, back = L.read_dataset(tmp_path / "d")
    np.testing.assert_array_equal(back[0]["task"], frame_tasks)
    np.testing.assert_array_equal(back[0]["task_index"], [0, 0, 1, 1])
    assert L.read_episodes_meta(tmp_path / "d")[0]["tasks"] == ["Open the drawer", "Close the drawer"]


def test_import_without_pyarrow():
    code = ("import sys; sys.modules['pyarrow'] = None; sys.modules['pyarrow.parquet'] = None\n"
            f"sys.path.insert(0, {str(REPO)!r})\n"
            "import findjax.io.lerobot as L\n"
            "try:\n    L.read_dataset('/nonexistent')\nexcept ImportError as e:\n    print('IMPORTERROR', e)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert r.returncode == 0, r.stderr
    assert "IMPORTERROR" in r.stdout and "pyarrow" in r.stdout


def test_reads_variable_length_list_columns(tmp_path):
    """Datasets converted by LeRobot through pandas store vectors as list<float>, not fixed_size_list."""
    rng = np.random.default_rng(3)
    ep = {"action": rng.normal(size=(3, 2)).astype(np.float32),
          "observation.images.depth": rng.integers(0, 256, (3, 4, 5, 1), dtype=np.uint8)}
    L.write_dataset(tmp_path / "d", [ep], ["t"], 5)
    p = tmp_path / "d/data/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    i = t.column_names.index("action")
    pq.write_table(t.set_column(i, "action", pa.array(t.column("action").to_pylist(), pa.list_(pa.float32()))), p)
    _, back = L.read_dataset(tmp_path / "d")
    np.testing.assert_array_equal(back[0]["action"], ep["action"])
    np.testing.assert_array_equal(back[0]["observation.images.depth"], ep["observation.images.depth"])
    ragged = pa.array([[1.0, 2.0], [1.0], [3.0, 4.0]], pa.list_(pa.float32()))
    pq.write_table(t.set_column(i, "action", ragged), p)
    with pytest.raises(L.LeRobotFormatError, match=r"row 1 has 1 values.*\[2\].*field 'action'"):
        L.read_dataset(tmp_path / "d")


def _rewrite_image_column(root, key, frames_bytes, info_update):
    p = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    i = t.column_names.index(key)
    col = pa.array([{"bytes": b, "path": f"frame-{k:06d}.tiff"} for k, b in enumerate(frames_bytes)],
                   t.schema.field(key).type)
    pq.write_table(t.set_column(i, key, col), p)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"][key].update(info_update)
    (root / "meta/info.json").write_text(json.dumps(info))


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_depth_maps_read_with_their_dtype_and_values(tmp_path, dtype):
    import cv2

    rng = np.random.default_rng(4)
    t = 3
    ep = {"action": rng.normal(size=(t, 2)).astype(np.float32),
          "observation.images.depth": np.zeros((t, 4, 5, 1), np.uint8)}
    root = tmp_path / "d"
    L.write_dataset(root, [ep], ["t"], 5)
    depth = (rng.uniform(0, 3.0, (t, 4, 5)) * (1000 if dtype == np.uint16 else 1)).astype(dtype)
    if dtype == np.uint16:
        depth[0, 0, 0] = 60000  # far beyond uint8: a reader that wraps mod 256 or truncates is caught
    blobs = [cv2.imencode(".tiff", d)[1].tobytes() for d in depth]
    _rewrite_image_column(root, "observation.images.depth", blobs, {"info": {"is_depth_map": True}})
    _, back = L.read_dataset(root)
    got = back[0]["observation.images.depth"]
    assert got.dtype == dtype and got.shape == (t, 4, 5, 1)
    np.testing.assert_array_equal(got[..., 0], depth)
    # a depth map whose frames change dtype is refused, naming the frame
    blobs[1] = cv2.imencode(".png", np.zeros((4, 5), np.uint8))[1].tobytes()
    _rewrite_image_column(root, "observation.images.depth", blobs, {})
    with pytest.raises(L.LeRobotFormatError, match="frame 1: image of dtype uint8 after frames of"):
        L.read_dataset(root)


def test_language_columns_read_or_refused_by_name(tmp_path):
    ep = {"action": np.zeros((2, 2), np.float32)}
    root = tmp_path / "d"
    L.write_dataset(root, [ep], ["t"], 5)
    p = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    pq.write_table(t.append_column("language.instruction", pa.array(["open it", "now close it"])), p)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["language.instruction"] = {"dtype": "language", "shape": [1], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info))
    _, back = L.read_dataset(root)
    assert list(back[0]["language.instruction"]) == ["open it", "now close it"]
    t = pq.read_table(p)
    i = t.column_names.index("language.instruction")
    pq.write_table(t.set_column(i, "language.instruction", pa.array([[1, 2], [3]])), p)
    with pytest.raises(L.LeRobotFormatError, match=r"language feature stored as list<.*int64>.*language\.instr"):
        L.read_dataset(root)
    with pytest.raises(L.LeRobotFormatError, match="'language' features are read, not written"):
        L.DatasetWriter(tmp_path / "w", 5, {"language.x": {"dtype": "language", "shape": [1]}})


def test_resume_keeps_only_the_first_episodes_asked_for(tmp_path):
    rng = np.random.default_rng(5)
    eps = [make_episode(rng, 3 + i) for i in range(3)]
    root = tmp_path / "d"
    with L.DatasetWriter(root, FPS, FEATURES) as w:
        for e, task in zip(eps, ["a", "b", "c"]):
            w.add_episode(e, task)
    with pytest.raises(L.LeRobotFormatError, match="cannot keep 4 episodes: the dataset holds 3"):
        L.DatasetWriter.resume(root, episodes=4)
    w = L.DatasetWriter.resume(root, episodes=1)  # a caller whose own record ends after episode 0
    assert w.num_episodes == 1 and w.num_frames == 3 and w.tasks == ["a"]
    info, back = L.read_dataset(root)  # cut back on disk already: plain readers see one episode, one task
    assert info["total_episodes"] == 1 and info["total_frames"] == 3 and L.read_tasks(root) == ["a"]
    assert sum(pq.read_metadata(f).num_rows for f in root.glob("data/*/*.parquet")) == 3
    w.add_episode(eps[2], "c")
    w.close()
    info, back = L.read_dataset(root)
    assert info["total_episodes"] == 2 and [b["task"] for b in back] == ["a", "c"]
    np.testing.assert_array_equal(back[1]["action"], eps[2]["action"])


def test_cross_check_with_the_real_lerobot(tmp_path):
    """Where the real ``lerobot`` is installed (Python >= 3.12 with torch): it loads what findjax writes."""
    pytest.importorskip("lerobot", reason="the real lerobot package is not installed here (it needs Python >= 3.12 "
                                          "and torch; not part of the CPU suite)")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(6)
    eps = [make_episode(rng, 4), make_episode(rng, 3)]
    root = tmp_path / "d"
    L.write_dataset(root, eps, TASKS[:2], FPS, features=FEATURES)
    ds = LeRobotDataset("local/findjax-cross-check", root=root)
    assert ds.num_episodes == 2 and ds.num_frames == 7 and ds.fps == FPS
    item = ds[4]  # episode 1, frame 0
    np.testing.assert_allclose(np.asarray(item["action"]), eps[1]["action"][0])
    assert item["task"] == TASKS[1]
