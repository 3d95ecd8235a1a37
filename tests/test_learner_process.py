"""The learner in its own process: transitions reach its replay in order, the collector runs with the parameters it
publishes, the max_ahead bound holds, a snapshot checkpoints and resumes, and a killed learner process is reported
(no hang). Two process starts in all (spawn start-up costs seconds)."""
import os
import signal
import threading

import findjax  # noqa: F401
import jax
import numpy as np
import pytest

from findjax.robot import learner as A
from findjax.robot import learner_process as P
from findjax.robot.checkpoint import RobotCheckpoints
from test_async_loop import CFG, HP, FakeEnv

N_EP, LEN, MAX_AHEAD = 12, 5, 12


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("proc")
    env = FakeEnv(length=LEN, sleep_s=0.003)
    learner = P.LearnerProcess(CFG, HP, capacity=256, min_replay=8, insert_chunk=16, start_timeout_s=300)
    loop = P.ProcessAsyncLoop(env, learner, A.AsyncConfig(max_ahead=MAX_AHEAD, steps_per_update=1))
    try:
        s = loop.run(episodes=N_EP)
        drained = loop.drain()
        snap = loop.snapshot()
        RobotCheckpoints(out).save_learner(N_EP - 1, snap)
    finally:
        loop.close()
    return {"out": out, "env": env, "loop": loop, "summary": s, "drained": drained, "snap": snap}


def test_process_learner_takes_every_transition_in_order_and_publishes(finished_run):
    s, snap, env, loop = (finished_run[k] for k in ("summary", "snap", "env", "loop"))
    n = N_EP * LEN
    assert s["episodes"] == N_EP and s["env_steps"] == n and s["consumed"] == n and s["queued"] == 0
    assert s["replay_size"] == n and finished_run["drained"] == 0 and snap["pending"] == []
    np.testing.assert_array_equal(np.asarray(snap["replay"].data.obs)[:, 0], np.arange(n))  # emission order
    assert s["updates"] >= 1 and s["updates"] == snap["updates"]
    assert all(np.isfinite(v) for v in s["learner"].values()) and s["learner"]
    # the collector ran with parameters the learner process published: versions rise and the sets differ from
    # the initial one
    v = s["param_versions"]
    assert v[0] == 0 and all(b >= a for a, b in zip(v, v[1:])) and v[-1] >= 1
    assert s["params_published"] >= v[-1]
    first = jax.tree.leaves(env.params_seen[0])
    later = jax.tree.leaves(env.params_seen[v.index(v[-1])])
    assert any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(first, later))
    assert all(np.isfinite(np.asarray(x)).all() for x in later)
    # the lag bound: every episode started at most max_ahead transitions ahead of the learner's consumption
    assert max(loop.ahead_at_episode_start) <= MAX_AHEAD
    assert not loop.learner.proc.is_alive()  # closed


def test_killed_learner_process_is_reported_and_resume_restores_it(finished_run):
    learner = P.LearnerProcess(CFG, HP, capacity=256, min_replay=8, insert_chunk=16, start_timeout_s=300,
                               resume_dir=finished_run["out"])
    loop = P.ProcessAsyncLoop(FakeEnv(length=LEN, sleep_s=0.01), learner, A.AsyncConfig(join_timeout_s=10))
    try:
        # the child restored the checkpoint written from the first process's snapshot
        assert learner.replay_size == N_EP * LEN and learner.updates == finished_run["summary"]["updates"]
        # Ctrl-C reaches the whole process group: the learner process leaves it to the parent and keeps answering
        os.kill(learner.proc.pid, signal.SIGINT)
        assert learner.snapshot()["updates"] == learner.updates == finished_run["summary"]["updates"]
        assert learner.proc.is_alive()
        threading.Timer(1.0, os.kill, (learner.proc.pid, signal.SIGKILL)).start()
        with pytest.raises(P.LearnerProcessDied, match="exited with code -9") as info:
            loop.run(episodes=10 ** 6, timeout_s=120)
        assert any("learner" in note for note in info.value.__notes__)
        assert not any(t.is_alive() for t in loop._threads)
        with pytest.raises(P.LearnerProcessDied):
            loop.snapshot()
        # a child killed while writing its parameters leaves their lock taken: reading them fails, never hangs
        learner._ch["params_lock"].acquire(timeout=1.0)
        with pytest.raises(P.LearnerProcessDied, match="exited"):
            learner.latest(newer_only=False)
    finally:
        loop.close()
