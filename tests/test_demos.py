"""Demonstrations: expert recording in one jitted program, LeRobot v3.0 round trip and layout, relabelling base
actions by querying the frozen base policy, filling the offline replay buffer, clear errors on bad datasets."""
import json
import shutil

import numpy as np
import pytest

import findjax  # noqa: F401
import jax
import jax.numpy as jnp

from findjax import cli
from findjax.tasks import TIME_LIMIT
from findjax.io import lerobot as LR
from findjax.policy import record as REC
from findjax.io import demos as DS
from findjax.policy import relabel as REL
from findjax import tasks as TK
from findjax.policy.base import Imperfection
from findjax.rl import replay as R
from findjax.rl.config import LearnerConfig
from findjax.sim import features as SF
from findjax.sim import scene as L
from findjax.tasks import INSTRUCTIONS, NUM_TASKS
from findjax.train.encoding import learner_encoder

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

HORIZON = REC.DEFAULT_HORIZON  # the recording's length (conftest.py's expert_rollouts: the longest time limit)
N_WS = 8  # episodes per relabelling chunk of the perfect expert's tests (the demonstrations: one per task)


@pytest.fixture(scope="module")
def recorded(expert_rollouts):
    """EXPERT_EPISODES per task (8 x EXPERT_EPISODES workspaces, one jitted program of HORIZON steps), failures
    kept (conftest.py)."""
    return expert_rollouts


@pytest.fixture(scope="module")
def episodes(expert_recording):
    """The demonstrations of the tests below: the first recorded episode of each task."""
    return expert_recording[0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, episodes):
    root = tmp_path_factory.mktemp("demos") / "ds"
    DS.save_demos(root, episodes)
    return root


# --------------------------------------------------------------------------------------------- recording
def test_recorded_episodes(recorded):
    from conftest import EXPERT_EPISODES as E

    eps, stats, traces = recorded
    assert traces <= 1  # one program for every task mix (0 if an earlier test built it)
    got = [TK.task_id(e["task"]) for e in eps]
    assert got == sorted(got)  # task-major
    for t in range(NUM_TASKS):  # only an unstable / infeasible start may leave a task short
        st = stats[TK.NAMES[t]]
        assert got.count(t) == st["kept"] == st["attempts"] == E - st["unstable"] - st["infeasible"], (t, st)
    assert len(eps) >= NUM_TASKS * E - 2
    for t, e in zip(got, eps):
        n = len(e["next.done"])
        assert 0 < n <= min(TIME_LIMIT[t], HORIZON)
        assert e["observation.state"].shape == (n, L.Z_SIZE) and e["observation.state"].dtype == np.float32
        assert e["observation.proprio"].shape == (n, 16) and e["observation.proprio"].dtype == np.float32
        assert e["action"].shape == (n, 8) and e["action"].dtype == np.float32
        assert e["next.reward"].dtype == np.float32 and e["next.done"].dtype == np.bool_
        np.testing.assert_array_equal(e["next.done"], np.arange(n) == n - 1)
        assert np.all(e["next.reward"][:-1] == 0) and e["next.reward"][-1] in (0.0, 1.0)
        assert all(np.all(np.isfinite(e[k])) for k in ("observation.state", "observation.proprio", "action"))
        # the proprio's gripper-site position is z's ee_pos; its last entry is the previous gripper command
        np.testing.assert_allclose(e["observation.proprio"][:, 8:11], e["observation.state"][:, L.EE_POS], atol=1e-6)
        np.testing.assert_allclose(e["observation.proprio"][1:, 15], e["action"][:-1, 7], atol=1e-6)
    for t in range(NUM_TASKS):
        wins = sum(int(e["next.reward"][-1]) for tt, e in zip(got, eps) if tt == t)
        assert stats[TK.NAMES[t]]["successes"] == wins
    # the scripted expert solves the drawer tasks reliably (99.8-99.9 % on 4096 layouts), and stops (done) well
    # before the time limit: the first episode of each
    for t in (4, 5):
        e = eps[got.index(t)]
        assert e["next.reward"][-1] == 1.0 and len(e["next.done"]) < TIME_LIMIT[t]


# Every task's expert is >= 95 % on 4096 fresh layouts per task (H200, experiments/RESULTS.md): that is where the
# per-task bar is measured. 3 layouts per task cannot show 95 % per task; the physics is chaotic, so which of them
# fail changes with the CPU's float code (an AMD EPYC without AVX-512 failed unhang on one of these 3 layouts, the
# machines before it none, the same commit). What 24 episodes can show: no task broken (at least 2 of its 3) and
# no broad regression (at most 2 failures in 24). At a true rate of 98 % on every task that fails by chance with
# probability ~2 %, at the worst measured task's 96.2 % ~9 %; a task at 50 % fails it in at least half of the
# layout draws and a task at 0 % always. A failure is a prompt to measure (experiments/calibrate_base.py).
# The episodes are conftest.py's recording: the recorder is the expert's rollout from fresh layouts where each
# task is feasible, judged by the exact oracle at the episode's end (an unstable start counts as a failure).
@pytest.mark.parametrize("task", range(NUM_TASKS))
def test_scripted_expert_solves_every_task(recorded, task):
    from conftest import EXPERT_EPISODES as E

    eps, stats, _ = recorded
    assert stats[TK.NAMES[task]]["infeasible"] == 0  # every start was a start of its task
    wins = {t: stats[TK.NAMES[t]]["successes"] for t in range(NUM_TASKS)}
    assert wins[task] >= E - 1, wins
    assert NUM_TASKS * E - sum(wins.values()) <= 2, wins


def _fake_recording(task, length, success_last, feasible=None, unstable=None, T=6):
    n = len(task)
    z = np.arange(n * T * L.Z_SIZE, dtype=np.float32).reshape(n, T, L.Z_SIZE)
    succ = np.zeros((n, T), bool)
    for i, (ln, s) in enumerate(zip(length, success_last)):
        succ[i, ln - 1] = s
        succ[i, ln:] = not s  # what happens after the cut must not matter
    return REC.Recording(z=z, proprio=np.ones((n, T, 16), np.float32), action=np.full((n, T, 8), 0.5, np.float32),
                       success=succ, length=np.asarray(length, np.int32),
                       feasible=np.ones(n, bool) if feasible is None else np.asarray(feasible),
                       unstable=np.zeros(n, bool) if unstable is None else np.asarray(unstable),
                       task=np.asarray(task, np.int32))


def test_episodes_from_recording_cuts_and_filters():
    rec = _fake_recording([0, 1, 2, 3], [3, 5, 2, 4], [True, False, True, True], feasible=[1, 1, 0, 1],
                          unstable=[0, 0, 0, 1])
    kept = REC.episodes_from_recording(rec)  # default: successes only; infeasible / unstable always dropped
    assert [e["task"] for e in kept] == [INSTRUCTIONS[0]]
    e = kept[0]
    np.testing.assert_array_equal(e["observation.state"], rec.z[0, :3])
    np.testing.assert_array_equal(e["next.reward"], [0, 0, 1])
    np.testing.assert_array_equal(e["next.done"], [False, False, True])
    both = REC.episodes_from_recording(rec, keep_failed=True)
    assert [e["task"] for e in both] == [INSTRUCTIONS[0], INSTRUCTIONS[1]]
    assert len(both[1]["action"]) == 5 and both[1]["next.reward"].sum() == 0


def test_allocate_slots():
    # remaining 4 and 2 episodes, success rates 0.5 and 1.0 -> weights 8 : 2 over 10 workspaces
    rem, rate = np.array([4.0, 2, 0, 0, 0, 0, 0, 0]), np.array([0.5, 1, 1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(REC._allocate(rem, rate, 10), [8, 2, 0, 0, 0, 0, 0, 0])
    # every needy task gets at least one workspace
    s = REC._allocate(np.array([100.0, 1, 1, 0, 0, 0, 0, 0]), np.ones(8), 8)
    assert s.sum() == 8 and s[1] >= 1 and s[2] >= 1 and s[3:].sum() == 0


def test_record_rounds_until_counts(monkeypatch):
    """The round loop with a fake recorder: workspaces of task 0 succeed every second call, others always."""
    calls = []

    def fake(key, task):
        task = np.asarray(task)
        k = len(calls)
        calls.append(task.copy())
        ok = np.where(task == 0, k % 2 == 1, True)
        return _fake_recording(task, [3] * len(task), ok)

    monkeypatch.setattr(REC, "_recorder", lambda ws, policy, n, h, opts=None: fake)
    eps, stats = REC.record_demos(None, jax.random.PRNGKey(0), 2, policy=(None, None), num_workspaces=4, tasks=[0, 5],
                                return_stats=True)
    assert [TK.task_id(e["task"]) for e in eps] == [0, 0, 5, 5]
    assert len(calls) == 2 and all(len(c) == 4 for c in calls)
    # round 1: 2 + 2 workspaces, task 0 fails; round 2: all 4 to task 0 (rate prior 1/4), all succeed
    assert stats["cube_into_bowl"]["successes"] == 4 and stats["cube_into_bowl"]["attempts"] == 6
    assert stats["close_drawer"]["kept"] == 2
    with pytest.warns(RuntimeWarning, match="cube_into_bowl"):
        calls.clear()
        eps = REC.record_demos(None, jax.random.PRNGKey(0), 9, policy=(None, None), num_workspaces=4, tasks=[0],
                             max_rounds=1)
    assert len(eps) == 0


# -------------------------------------------------------------------------------------- LeRobot round trip
def test_round_trip_identical(dataset, episodes):
    back = DS.load_demos(dataset)
    assert len(back) == len(episodes)
    for a, b in zip(episodes, back):
        assert set(a) == set(b) == set(DS.FEATURES) | {"task"}
        assert a["task"] == b["task"]
        for k in DS.FEATURES:
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            np.testing.assert_array_equal(a[k], b[k])


def test_lerobot_v30_layout(dataset, episodes):
    files = sorted(p.relative_to(dataset).as_posix() for p in dataset.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/stats.json", "meta/tasks.parquet"]
    info = json.loads((dataset / "meta/info.json").read_text())
    assert list(info) == list(LR.INFO_KEYS)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50 and info["robot_type"] == "franka_panda_sim"
    n_frames = sum(len(e["next.done"]) for e in episodes)
    tasks = [e["task"] for e in episodes]
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (len(tasks), n_frames, len(tasks))
    feats = info["features"]
    assert list(feats) == list(DS.FEATURES) + ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert feats["observation.state"] == {"dtype": "float32", "shape": [53], "names": list(L.NAMES)}
    assert feats["observation.proprio"]["dtype"] == "float32" and feats["observation.proprio"]["shape"] == [16]
    assert feats["action"] == {"dtype": "float32", "shape": [8], "names": DS.ACTION_NAMES}
    assert feats["next.reward"] == {"dtype": "float32", "shape": [1], "names": None}
    assert feats["next.done"] == {"dtype": "bool", "shape": [1], "names": None}
    s = pq.ParquetFile(dataset / "data/chunk-000/file-000.parquet").schema_arrow
    assert s.field("observation.state").type == pa.list_(pa.float32(), 53)
    assert s.field("action").type == pa.list_(pa.float32(), 8)
    assert s.field("next.reward").type == pa.float32() and s.field("next.done").type == pa.bool_()
    t = pq.read_table(dataset / "meta/tasks.parquet")
    assert json.loads(t.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert t.column("task").to_pylist() == tasks and t.column("task_index").to_pylist() == list(range(len(tasks)))
    assert LR.read_tasks(dataset) == tasks
    meta = LR.read_episodes_meta(dataset)
    assert [m["length"] for m in meta] == [len(e["next.done"]) for e in episodes]
    assert [m["tasks"] for m in meta] == [[s] for s in tasks]


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_bad_dataset_errors(tmp_path, dataset):
    root = _copy(dataset, tmp_path / "a")
    info = json.loads((root / "meta/info.json").read_text())
    del info["features"]["observation.state"]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LR.LeRobotFormatError, match=r"missing feature 'observation.state'.*file meta/info.json, "
                                                     r"field 'features.observation.state'"):
        DS.load_demos(root)
    root = _copy(dataset, tmp_path / "b")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [52]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LR.LeRobotFormatError, match=r"expected float32 \[53\].*field 'features.observation.state'"):
        DS.load_demos(root)
    # the column missing from the data file although info.json lists it
    root = _copy(dataset, tmp_path / "c")
    p = root / "data/chunk-000/file-000.parquet"
    tab = pq.read_table(p)
    pq.write_table(tab.drop(["observation.state"]), p)
    with pytest.raises(LR.LeRobotFormatError, match=r"data/chunk-000/file-000.parquet.*observation.state"):
        DS.load_demos(root)
    # truncated data file
    root = _copy(dataset, tmp_path / "d")
    p = root / "data/chunk-000/file-000.parquet"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(LR.LeRobotFormatError, match=r"file data/chunk-000/file-000\.parquet"):
        DS.load_demos(root)


def test_bad_episode_errors(tmp_path, episodes):
    ep = dict(episodes[1])
    ep["action"] = ep["action"].copy()
    ep["action"][3, 0] = np.nan
    with pytest.raises(ValueError, match=r"episode 1: non-finite values.*field 'action'"):
        DS.save_demos(tmp_path / "x", [episodes[0], ep])
    bad = {k: v for k, v in episodes[0].items() if k != "observation.state"}
    with pytest.raises(ValueError, match=r"missing feature 'observation.state'"):
        DS.save_demos(tmp_path / "y", [bad])
    with pytest.raises(ValueError, match=r"unknown task.*field 'task'"):
        DS.save_demos(tmp_path / "z", [dict(episodes[0], task="Juggle")])
    with pytest.raises(ValueError, match=r"shape \(\d+, 7\).*field 'action'"):
        DS.save_demos(tmp_path / "w", [dict(episodes[0], action=episodes[0]["action"][:, :7])])
    assert not any(tmp_path.iterdir())


# ------------------------------------------------------------------------------------------ relabelling
def test_relabel_with_the_same_expert_gives_the_recorded_actions(episodes):
    base = REL.relabel_base_actions(episodes, REC.default_policy(), chunk_episodes=N_WS)
    for e, b in zip(episodes, base):
        assert b.shape == e["action"].shape and b.dtype == np.float32
        np.testing.assert_allclose(b, e["action"], atol=1e-6, rtol=0)


@pytest.fixture(scope="module")
def imperfect(tiny_trainer):
    """The default base policy (``Imperfection()``) as the tiny run's trainer holds it: a relabelling program is
    keyed by the policy's functions and the chunk size, so with prepare_demos' chunk size (the default) these tests
    and test_train_resume.py's run with demonstrations (same process: conftest.py's groups) share one."""
    assert tiny_trainer.cfg.imperfection == Imperfection()
    return tiny_trainer.base_policy


def test_relabel_with_the_imperfect_policy_differs(episodes, imperfect):
    k = jax.random.PRNGKey(3)
    base = REL.relabel_base_actions(episodes, imperfect, k)
    again = REL.relabel_base_actions(episodes, imperfect, k)
    for e, b, b2 in zip(episodes, base, again):
        np.testing.assert_array_equal(b, b2)  # deterministic given the key
        # a per-task bias of >= 4 mm (plus jitter and noise) on every commanded position
        assert np.abs(b[:, :3] - e["action"][:, :3]).mean() > 1e-3


def test_fill_offline_buffer(episodes):
    n = sum(len(e["next.done"]) for e in episodes)
    spec = R.spec_from_config(LearnerConfig(), learner_encoder(LearnerConfig()))
    assert spec.obs.shape == (L.Z_SIZE,) and spec.proprio.shape == (4,)
    st = REL.relabel_and_fill(episodes, REC.default_policy(), R.init(spec, n + 37), block_rows=512,
                            chunk_episodes=N_WS)
    assert int(st.inserted) == n and int(st.size) == n and int(st.refused) == 0 and int(st.ptr) == n
    d = jax.tree.map(np.asarray, st.data)
    for x in d:
        assert np.all(np.isfinite(x))
        assert not np.any(x[n:])  # untouched rows beyond the data
    z = np.concatenate([e["observation.state"] for e in episodes])
    act = np.concatenate([e["action"] for e in episodes])
    np.testing.assert_array_equal(d.obs[:n], z)
    np.testing.assert_allclose(d.proprio[:n], np.asarray(SF.proprio_from_z(z)), atol=0)
    np.testing.assert_array_equal(d.action[:n], act)
    np.testing.assert_allclose(d.base_action[:n], act, atol=1e-6)  # perfect expert relabels its own demos
    np.testing.assert_array_equal(d.task[:n], np.repeat([TK.task_id(e["task"]) for e in episodes],
                                                        [len(e["action"]) for e in episodes]))
    ends = np.cumsum([len(e["action"]) for e in episodes]) - 1
    np.testing.assert_array_equal(np.flatnonzero(d.done[:n]), ends)
    np.testing.assert_array_equal(d.reward[:n][ends], [e["next.reward"][-1] for e in episodes])
    assert d.reward[:n].sum() == sum(e["next.reward"].sum() for e in episodes)
    inner = np.setdiff1d(np.arange(n - 1), ends)
    np.testing.assert_array_equal(d.next_obs[inner], d.obs[inner + 1])
    np.testing.assert_array_equal(d.next_base_action[inner], d.base_action[inner + 1])
    np.testing.assert_array_equal(d.next_obs[ends], d.obs[ends])  # done: the last frame repeated


def test_fill_features_and_recorded_proprio(episodes, imperfect):
    n = sum(len(e["next.done"]) for e in episodes)
    spec = R.transition_spec((SF.STATE_FEATURE_SIZE,), 16, 8)
    traces0 = REL._TRACES["fill"]
    st = REL.relabel_and_fill(episodes, imperfect, R.init(spec, n), block_rows=1024)
    assert REL._TRACES["fill"] - traces0 == 1  # every block (the padded last one too) runs one program
    assert int(st.inserted) == n and int(st.refused) == 0
    z = np.concatenate([e["observation.state"] for e in episodes])
    np.testing.assert_allclose(np.asarray(st.data.obs), np.asarray(SF.state_features(jnp.asarray(z))), atol=0)
    np.testing.assert_array_equal(np.asarray(st.data.proprio),
                                  np.concatenate([e["observation.proprio"] for e in episodes]))
    assert np.abs(np.asarray(st.data.base_action) - np.asarray(st.data.action)).max() > 1e-3
    with pytest.raises(ValueError, match="obs width 7"):
        REL.relabel_and_fill(episodes, imperfect, R.init(R.transition_spec((7,), 4, 8), 10))


def test_main_writes_the_dataset(tmp_path, monkeypatch, episodes, capsys):
    """The `findjax demos` entry point (recording stubbed with the fixture's episodes: no second sim compile)."""
    seen = {}

    def fake_record(ws, key, n, **kw):
        seen.update(kw, n=n)
        stats = {TK.NAMES[t]: {"attempts": 2, "successes": 1, "kept": 1, "infeasible": 0, "unstable": 0}
                 for t in range(NUM_TASKS)}
        return episodes, stats

    monkeypatch.setattr(REC, "record_demos", fake_record)
    out = tmp_path / "demos"
    assert cli.main(["demos", "--episodes-per-task", "1", "--out", str(out), "--num-workspaces", "8"]) == 0
    assert seen["n"] == 1 and seen["num_workspaces"] == 8 and seen["keep_failed"] is False
    back = DS.load_demos(out)
    assert len(back) == len(episodes)
    text = capsys.readouterr().out
    assert "open_drawer" in text and f"wrote {len(episodes)} episodes" in text
    assert cli.main(["demos", "--out", str(out)]) == 2  # exists, no --overwrite
    assert cli.main(["demos", "--out", str(out), "--overwrite", "--tasks", "open_drawer,close_drawer"]) == 0
    assert seen["tasks"] == [4, 5]
