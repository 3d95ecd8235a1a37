"""Asynchronous collector/learner: FIFO order into the replay, latest-only parameters, the max_ahead pause, clean
shutdown and exceptions surfacing in the main thread; and one short simulated run through SimEnvSide."""
import os
import threading
import time

import findjax  # noqa: F401
import jax
import numpy as np
import pytest

from findjax.rl import replay as R
from findjax.rl.config import LearnerConfig, box_space, default_hparams
from findjax.robot import learner as A

OBS = 3
CFG = LearnerConfig(action_space=box_space((-1.0, -1.0), (1.0, 1.0)), encoder="identity", obs_dim=OBS,
                    proprio_dim=0, lang_dim=0, hidden=(8,), num_q=2, num_min_q=2, batch_size=4, utd=1,
                    actor_every=1)
HP = default_hparams(CFG)


def _row(seq: int, done: bool) -> R.Transition:
    obs = np.array([seq, 0.0, 1.0], np.float32)
    a = np.zeros(2, np.float32)
    return R.Transition(obs=obs, proprio=np.zeros(0, np.float32), task=np.int32(seq % 8), base_action=a, action=a,
                        reward=np.float32(done), done=np.float32(done), next_obs=obs + 1,
                        next_proprio=np.zeros(0, np.float32), next_base_action=a)


class FakeEnv:
    """Episodes of ``length`` transitions emitted at once; obs[0] numbers them; ``fail_at`` raises in an episode."""

    def __init__(self, length=10, fail_at=None, sleep_s=0.0):
        self.length, self.fail_at, self.sleep_s = length, fail_at, sleep_s
        self.seq = 0
        self.n = 0
        self.params_seen = []
        self.safe_stops = 0

    def run_episode(self, params, emit, stop):
        if self.fail_at is not None and self.n == self.fail_at:
            raise ValueError("env side broke in episode %d" % self.n)
        self.params_seen.append(params)
        for t in range(self.length):
            if stop.is_set():
                return []
            emit(_row(self.seq, t == self.length - 1))
            self.seq += 1
            if self.sleep_s:
                time.sleep(self.sleep_s)
        self.n += 1
        return [{"episode": self.n - 1, "steps": self.length}]

    def safe_stop(self):
        self.safe_stops += 1


@pytest.fixture(scope="module")
def learner_factory():
    made = []

    def make(**kw):
        kw.setdefault("capacity", 4096)
        kw.setdefault("min_replay", 8)
        kw.setdefault("insert_chunk", 16)
        side = A.LearnerSide(CFG, HP, **kw)
        if made:  # share the compiled programs (same shapes): no recompiles between tests
            side._insert, side._update = made[0]._insert, made[0]._update
        made.append(side)
        return side

    return make


def test_latest_queue_keeps_only_the_newest():
    q = A.LatestQueue()
    assert q.get() is None
    for p in ("p1", "p2", "p3"):
        q.put(p)
    assert q.get() == (3, "p3") and q.dropped == 2
    assert q.get() is None and q.get(timeout=0.01) is None
    q.put("p4")
    assert q.get(timeout=1.0) == (4, "p4") and q.dropped == 2
    # a blocked get wakes up on put from another thread
    threading.Timer(0.05, q.put, args=("p5",)).start()
    assert q.get(timeout=5.0) == (5, "p5")


def test_fifo_order_all_transitions_reach_the_replay(learner_factory):
    env = FakeEnv(length=7)
    side = learner_factory()
    loop = A.AsyncLoop(env, side, A.AsyncConfig(max_ahead=10_000, steps_per_update=4))
    s = loop.run(episodes=9)
    n = 9 * 7
    assert s["episodes"] == 9 and s["env_steps"] == n and s["consumed"] == n and s["queued"] == 0
    assert s["replay_size"] == n == side.inserted
    obs0 = np.asarray(side.online.data.obs[:n, 0])
    np.testing.assert_array_equal(obs0, np.arange(n))  # the replay holds every transition, in emission order
    np.testing.assert_array_equal(np.asarray(side.online.data.done[:n]), [(i % 7) == 6 for i in range(n)])
    assert s["updates"] >= 1 and env.safe_stops == 1
    assert all(np.isfinite(v) for v in s["learner"].values())


def test_parameters_latest_only_and_versions_increase(learner_factory):
    env = FakeEnv(length=5, sleep_s=0.002)
    side = learner_factory()
    loop = A.AsyncLoop(env, side, A.AsyncConfig(max_ahead=10_000, steps_per_update=1, publish_every=1))
    s = loop.run(episodes=12)
    v = s["param_versions"]
    assert v[0] == 0 and all(b >= a for a, b in zip(v, v[1:])) and v[-1] >= 1
    assert s["params_published"] == s["updates"] >= 1
    # the collector picked up fewer sets than were published: the rest were replaced unread
    assert len(set(v)) - 1 + s["params_dropped"] <= s["params_published"]
    assert s["params_dropped"] >= 1
    # parameters handed to the collector are the learner's device arrays, still alive and intact after the
    # learner moved on (nothing donates or overwrites a published set)
    leaves = jax.tree.leaves(env.params_seen[-1])
    assert leaves and all(isinstance(x, jax.Array) and not x.is_deleted() for x in leaves)
    assert all(np.isfinite(np.asarray(x)).all() for x in leaves)


def test_collector_pauses_when_too_far_ahead(learner_factory):
    env = FakeEnv(length=6)
    side = learner_factory(min_replay=4)
    slow = side.update

    def slow_update():  # a learner much slower than the collector
        time.sleep(0.004)
        return slow()

    side.update = slow_update
    loop = A.AsyncLoop(env, side, A.AsyncConfig(max_ahead=15, steps_per_update=1))
    s = loop.run(episodes=14)
    assert s["pauses"] >= 1
    # every episode started at most max_ahead steps ahead; within an episode it may run on by one episode
    assert max(loop.ahead_at_episode_start) <= 15
    assert s["max_ahead_at_episode_start"] <= 15
    assert s["replay_size"] == s["env_steps"] == 14 * 6  # nothing lost: drained at the end


def test_exception_in_collector_surfaces_and_threads_stop(learner_factory):
    env = FakeEnv(length=4, fail_at=3)
    loop = A.AsyncLoop(env, learner_factory(), A.AsyncConfig(join_timeout_s=10))
    with pytest.raises(ValueError, match="broke in episode 3") as info:
        loop.run(episodes=50)
    assert any("collector" in n for n in getattr(info.value, "__notes__", []))
    assert not any(t.is_alive() for t in loop._threads) and env.safe_stops == 1


def test_exception_in_learner_surfaces(learner_factory):
    side = learner_factory(min_replay=4)

    def broken_update():
        raise FloatingPointError("learner blew up")

    side.update = broken_update
    env = FakeEnv(length=4, sleep_s=0.001)
    loop = A.AsyncLoop(env, side, A.AsyncConfig(join_timeout_s=10))
    with pytest.raises(FloatingPointError, match="blew up") as info:
        loop.run(episodes=1000)
    assert any("learner" in n for n in info.value.__notes__)
    assert not any(t.is_alive() for t in loop._threads)


def test_stuck_thread_is_reported_not_hung(learner_factory):
    class StuckEnv(FakeEnv):
        def run_episode(self, params, emit, stop):
            time.sleep(1.5)  # ignores the stop event for a while
            return []

    loop = A.AsyncLoop(StuckEnv(), learner_factory(), A.AsyncConfig(join_timeout_s=0.2))
    with pytest.raises(A.ThreadJoinTimeout, match="collector"):
        loop.run(timeout_s=0.1)


def test_config_errors_name_the_field(learner_factory):
    with pytest.raises(ValueError, match="max_ahead"):
        A.AsyncLoop(FakeEnv(), learner_factory(), A.AsyncConfig(max_ahead=-1))
    with pytest.raises(ValueError, match="give episodes"):
        A.AsyncLoop(FakeEnv(), learner_factory()).run()


@pytest.mark.skipif(not os.environ.get("FINDJAX_SLOW_TESTS"),
                    reason="~50 s warm on 2 CPU cores (traces the MJX loop chunk); set FINDJAX_SLOW_TESTS=1")
def test_sim_env_side_single_robot_run(monkeypatch):
    import findjax.agent.loop as LP
    from findjax.rl.config import ee_pose_space
    from findjax.sim.workspace import SimConfig

    monkeypatch.setattr(LP, "TIME_LIMIT", (12,) * 8)  # short episodes (read when the loop is built)
    cfg = LearnerConfig(action_space=ee_pose_space(SimConfig().ee_low, SimConfig().ee_high), hidden=(16,),
                        num_q=2, batch_size=8, utd=1, actor_every=1, lang_dim=4)
    hp = default_hparams(cfg)
    env = A.SimEnvSide(cfg, hp, num_workspaces=1, chunk_steps=6)
    side = A.LearnerSide(cfg, hp, capacity=512, min_replay=8, insert_chunk=16)
    s = A.AsyncLoop(env, side, A.AsyncConfig(max_ahead=2000)).run(episodes=3)
    assert s["episodes"] == 3 and s["replay_size"] == s["env_steps"] == s["consumed"] > 0 and s["updates"] >= 1
    total = np.asarray(env.curriculum.total)[0]
    assert total.sum() == 3  # every ended episode was judged by the oracle and entered the curriculum
    done = np.asarray(side.online.data.done[: s["replay_size"]])
    assert done.sum() == 3  # each episode's last transition (done) reached the replay
