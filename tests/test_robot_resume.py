"""``findjax robot --resume`` and bounded waits: a SimRobot run killed (SIGKILL) at a random moment and resumed
loses no finished episode; a clean stop keeps everything collected; a mute policy server, an absent person and
the last episode's intervention end as documented."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import findjax  # noqa: F401
from findjax.sim import render as RENDER  # noqa: I001  (first: headless GL default)

import numpy as np
import pytest

import fakes
from findjax.analysis import table1 as ST
from findjax.io import lerobot as LR
from findjax.robot import loop as RL
from findjax.robot.checkpoint import RobotCheckpoints

import test_robot_loop as T

BACKEND, WHY = RENDER.gl_backend()
pytestmark = pytest.mark.skipif(BACKEND is None, reason=WHY)
HERE = Path(__file__).resolve().parent


def _episodes(out):
    return [json.loads(s) for s in open(out / "audit.jsonl", encoding="utf-8") if '"type": "episode"' in s]


def _child(out, episodes, *extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE.parent), os.environ.get("PYTHONPATH", "")]))
    return subprocess.Popen([sys.executable, str(HERE / "robot_child.py"), str(out), str(episodes), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)


@pytest.mark.slow
def test_sigkill_at_a_random_moment_then_resume_loses_no_finished_episode(tmp_path):
    out, total = tmp_path / "run", 8
    seed = int(time.time()) % 100_000
    rng = np.random.default_rng(seed)
    p = _child(out, total, "--checkpoint-every", "3")
    ck = out / "checkpoints"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and p.poll() is None and not list(ck.glob("episode_*.npz")):
        time.sleep(0.05)
    assert p.poll() is None, p.stdout.read()
    time.sleep(float(rng.uniform(0.0, 2.0)))  # somewhere in episodes 1..n: rollout, judge, commit or checkpoint
    p.send_signal(signal.SIGKILL)
    p.wait(30)
    p.stdout.close()
    killed_at = RobotCheckpoints(out).episodes.latest()
    assert killed_at is not None and killed_at < total - 1, f"seed {seed}: the run ended before the kill"
    # resume to the same total
    p = _child(out, total, "--resume", "--checkpoint-every", "3")
    text, _ = p.communicate(timeout=400)
    assert p.returncode == 0, f"seed {seed}:\n{text[-3000:]}"
    summary = json.loads(text.split("SUMMARY ", 1)[1])
    assert summary["resumed_from"] >= killed_at + 1 and summary["error"] is None
    # every episode 0..total-1 once in the Table-1 arrays and in the dataset, and the dataset has no extra rows
    st = ST.stats_from_npz(out / "episodes.npz")
    assert st.episodes == total
    info, data = LR.read_dataset(out / "dataset", decode_images=False)
    assert info["total_episodes"] == total and len(data) == total
    assert [int(ep["episode_index"][0]) for ep in data] == list(range(total))
    # nothing learned from is lost: the replay holds every step of every judged episode, no more, no less
    ck = RobotCheckpoints(out)
    meta = ck.episodes.restore().meta
    recs = meta["records"]
    assert [r["episode"] for r in recs] == list(range(total))
    judged_steps = sum(r["steps"] for r in recs if r["judged"])
    assert summary["replay_size"] == judged_steps, f"seed {seed}"
    assert ck.learner.restore().meta["inserted"] == judged_steps
    # the audit holds the resume line; a finished episode's line appears again only if it was cut back
    lines = [json.loads(s) for s in open(out / "audit.jsonl", encoding="utf-8")]
    assert any(ln["type"] == "resume" for ln in lines)
    assert {e["episode"] for e in _episodes(out)} == set(range(total))


def test_quit_keeps_everything_collected_and_resume_goes_on(tmp_path, key):
    channel = RL.InterventionChannel()
    n_judge = [0]

    def responder(body):
        if not T._is_judge(body):
            return fakes.selection_answer(T.FEASIBLE)
        n_judge[0] += 1
        if n_judge[0] == 2:
            channel.post("q")
        return fakes.judge_answer(n_judge[0] % 2 == 1)

    summary, _, _ = T._run(tmp_path, [], episodes=5, responder=responder, channel=channel)
    assert summary["quit"] and summary["error"] is None and len(summary["records"]) == 2
    # every collected transition is in the checkpointed replay (none left in the FIFO)
    assert summary["replay_size"] == summary["env_steps"] == 2 * T.STEPS
    ck = RobotCheckpoints(tmp_path / "run")
    saved = ck.learner.restore()
    assert saved.meta["inserted"] == 2 * T.STEPS and saved.meta["pending"] == 0 and saved.meta["episode"] == 1
    # a second start into the same folder without --resume is refused with the next step named
    with pytest.raises(FileExistsError, match="--resume"):
        T._run(tmp_path, [], episodes=3)
    # resumed: episodes 2..3 follow, the curriculum and the replay carry on, the dataset grows in place
    summary2, _, _ = T._run(tmp_path, [], episodes=4, responder=lambda b: fakes.judge_answer(True) if T._is_judge(b)
                            else fakes.selection_answer(T.FEASIBLE), resume=True)
    recs = summary2["records"]
    assert [r["episode"] for r in recs] == [0, 1, 2, 3] and summary2["resumed_from"] == 2
    assert summary2["replay_size"] == 4 * T.STEPS
    assert sum(summary2["curriculum_total"]) == 4
    info, data = LR.read_dataset(summary2["dataset"], decode_images=False)
    assert info["total_episodes"] == 4 and [int(d["episode_index"][0]) for d in data] == [0, 1, 2, 3]


@pytest.fixture
def key(monkeypatch):
    monkeypatch.setenv(T.KEY_ENV, "sk-robot-test")


def test_intervention_in_the_last_episode_is_counted(tmp_path, key):
    channel = RL.InterventionChannel()
    n_judge = [0]

    def responder(body):
        if not T._is_judge(body):
            return fakes.selection_answer(T.FEASIBLE)
        n_judge[0] += 1
        if n_judge[0] == 2:  # during the last episode's judgement
            channel.post("i 1 cubes wedged together")
        return fakes.judge_answer(True)

    summary, _, _ = T._run(tmp_path, [], episodes=2, responder=responder, channel=channel)
    assert [r["intervention"] for r in summary["records"]] == [False, True]
    st = ST.stats_from_npz(summary["stats"])
    assert st.interventions == 1 and st.by_category == (0, 1, 0, 0)
    _, lines = T._audit(summary)
    (iv,) = [ln for ln in lines if ln["type"] == "intervention"]
    assert iv["after_episode"] == 1 and "wedged" in iv["note"]
    # and in the checkpoint a resume starts from
    assert RobotCheckpoints(tmp_path / "run").episodes.restore().meta["records"][1]["intervention"]


def test_mute_policy_server_ends_within_the_outage_bound(tmp_path, key):
    # the server accepts every connection and never answers: one outage, bounded by policy_outage_s in all
    script = [fakes.Ok(fakes.selection_answer(T.FEASIBLE)), fakes.Ok(fakes.judge_answer(True))] * 3
    with pytest.raises(RL.PolicyServerLost, match="no answer from the policy server for 1.5 s"):
        T._run(tmp_path, script, policy_script=[fakes.Ok()] * 2 + [fakes.Slow(60.0)] * 100, episodes=3,
               config_kw={"policy_outage_s": 1.5}, client_kw={"timeout": 0.2, "max_retries": 0})
    lines = [json.loads(s) for s in open(tmp_path / "run" / "audit.jsonl", encoding="utf-8")]
    (gave_up,) = [ln for ln in lines if ln["type"] == "gave_up"]
    assert "--resume" in gave_up["next"]
    assert [ln["type"] for ln in lines].count("policy_lost") >= 1
    # the run stopped cleanly: the summary names the next step and the checkpoint is there to resume from
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["error"].startswith("PolicyServerLost") and "--resume" in summary["next_step"]
    assert RobotCheckpoints(tmp_path / "run").learner.latest() is not None


def test_absorbed_outage_is_audited_with_its_length(tmp_path, key):
    # one dropped connection that the client's own reconnect absorbs: no policy_lost, but a policy_retried line
    policy_script = [fakes.Ok(), fakes.Hangup()]
    summary, _, _ = T._run(tmp_path, [], policy_script, episodes=1,
                           responder=lambda b: fakes.judge_answer(True) if T._is_judge(b)
                           else fakes.selection_answer(T.FEASIBLE))
    eps, lines = T._audit(summary)
    (retried,) = [ln for ln in lines if ln["type"] == "policy_retried"]
    assert retried["retries"] == 1 and retried["outage_s"] > 0 and "lost" in retried["errors"][0]
    assert eps[0]["policy"]["outages"] == 1 and eps[0]["policy"]["outage_s"] == pytest.approx(retried["outage_s"])
    assert not [ln for ln in lines if ln["type"] == "policy_lost"]


def test_absent_person_ends_within_the_wait_bound(tmp_path, key):
    # the VLM finds nothing feasible; nobody answers: the run stops after wait_for_person_s, checkpointed
    with pytest.raises(RL.NeedsPerson, match="waited 0.5 s"):
        T._run(tmp_path, [], episodes=2, responder=lambda b: fakes.selection_answer([]),
               config_kw={"wait_for_person_s": 0.5})
    lines = [json.loads(s) for s in open(tmp_path / "run" / "audit.jsonl", encoding="utf-8")]
    assert [ln["type"] for ln in lines][-2:] == ["needs_person", "gave_up"]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert "--resume" in summary["next_step"]
