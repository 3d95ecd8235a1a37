"""The real-robot loop end to end on loopback and CPU: SimRobot + fake pi0.5 server + fake VLM through the async
collector/learner loop; the fake servers' failure cases; interventions and Table 1; the LeRobot dataset."""
import json

import findjax  # noqa: F401
from findjax.sim import render as RENDER  # noqa: I001  (first: headless GL default)

import numpy as np
import pytest

import fakes
from findjax import tasks
from findjax.robot import loop as RL
from findjax.adapters.openpi import DROID_KEY_MAP, OpenPIClient
from findjax.robot.sim_robot import SimRobot
from findjax.adapters.vlm import VLMAgent, VLMConfig
from findjax.analysis import table1 as ST
from findjax.io import lerobot as LR
from findjax.rl.config import default_hparams
from findjax.tasks import INSTRUCTIONS, TASKS
from findjax.robot.learner import AsyncConfig

BACKEND, WHY = RENDER.gl_backend()
pytestmark = pytest.mark.skipif(BACKEND is None, reason=WHY)

KEY_ENV = "FINDJAX_TEST_ROBOT_VLM_KEY"
STEPS, HORIZON, CHUNK = 6, 3, 4
IMG = (32, 32)
KEY_MAP = dict(DROID_KEY_MAP, **{"observation/cartesian_position": "ee_pose"})
LCFG = RL.robot_learner_config("proprio", "ee_pose", hidden=(16,), num_q=2, num_min_q=2, batch_size=8, utd=1,
                               actor_every=1)
HP = default_hparams(LCFG)
FEASIBLE = ["open_drawer", "close_drawer"]


def ee_policy(obs):
    """A stand-in for an end-effector-pose fine-tune of pi0.5: hover around the current pose, gripper open."""
    ee = np.asarray(obs["observation/cartesian_position"], np.float32)
    chunk = np.repeat(ee[None], CHUNK, 0)
    chunk[:, 0] += 0.004 * np.arange(1, CHUNK + 1)
    return {"actions": np.concatenate([chunk, np.zeros((CHUNK, 1), np.float32)], 1)}


@pytest.fixture
def key(monkeypatch):
    monkeypatch.setenv(KEY_ENV, "sk-robot-test")


def _client(srv, **kw):
    kw = dict(dict(timeout=2.0, max_retries=1, reconnect_attempts=2, backoff_initial_s=0.01, backoff_max_s=0.02),
              **kw)
    return OpenPIClient(srv.uri, port=None, key_map=KEY_MAP, action_convention="ee_pose", open_loop_horizon=HORIZON,
                        **kw)


def _agent(srv):
    return VLMAgent(VLMConfig(model="fake-vlm", base_url=srv.base_url, api_key_env=KEY_ENV, timeout_s=2.0,
                              max_retries=2, retry_backoff_s=0.01))


def _is_judge(body):
    return body.get("response_format", {}).get("json_schema", {}).get("name") == "success_judgement"


def _run(tmp_path, vlm_script, policy_script=(), episodes=4, responder=None, channel=None, seed=0, resume=False,
         config_kw=None, client_kw=None):
    robot = SimRobot(convention="ee_pose", image_size=IMG, seed=seed, home_steps=5)
    cfg = RL.RobotLoopConfig(max_steps=STEPS, obs_mode="proprio", reconnect_backoff_s=0.01,
                             reconnect_backoff_max_s=0.02, policy_outage_s=20.0, seed=seed)._replace(
                                 **(config_kw or {}))
    with fakes.FakeOpenPIServer(ee_policy, script=list(policy_script), lifetime_s=120) as pol, \
            fakes.FakeOpenAIServer(responder, script=list(vlm_script), lifetime_s=120) as vlm:
        summary = RL.run_robot(robot, _agent(vlm), _client(pol, **(client_kw or {})), tmp_path / "run", episodes,
                               config=cfg, learner_cfg=LCFG, hparams=HP, async_config=AsyncConfig(max_ahead=2000),
                               channel=channel, capacity=256, min_replay=8, seed=seed, resume=resume)
        requests = list(pol.requests)
    return summary, robot, requests


def _audit(summary):
    lines = [json.loads(s) for s in open(summary["audit"], encoding="utf-8")]
    return [e for e in lines if e["type"] == "episode"], lines


def test_end_to_end_sim_robot_fake_servers(tmp_path, key):
    verdicts = [True, False, True, True]
    script = []
    for v in verdicts:
        script += [fakes.Ok(fakes.selection_answer(FEASIBLE)), fakes.Ok(fakes.judge_answer(v))]
    summary, robot, requests = _run(tmp_path, script)
    assert summary["error"] is None and not summary["interrupted"]
    recs = summary["records"]
    assert [r["success"] for r in recs] == verdicts and all(r["judged"] for r in recs)
    assert all(r["steps"] == STEPS for r in recs)
    assert {TASKS[r["task"]].name for r in recs} <= set(FEASIBLE)
    # transitions reached the learner: every step of every judged episode is in the replay, and it trained
    assert summary["env_steps"] == summary["replay_size"] == len(verdicts) * STEPS
    assert summary["updates"] >= 1 and np.isfinite(summary["learner"]["critic_loss"])
    # the curriculum holds exactly the VLM's verdicts, per task
    total = np.zeros(8, int)
    wins = np.zeros(8)
    for r, v in zip(recs, verdicts):
        total[r["task"]] += 1
        wins[r["task"]] += v
    np.testing.assert_array_equal(summary["curriculum_total"], total)
    np.testing.assert_allclose(summary["curriculum_success_rate"], np.where(total > 0, wins / np.maximum(total, 1), 0),
                               atol=1e-6)
    # pi0.5 got DROID-shaped requests: 224x224x3 uint8 views, the instruction as prompt; 2 queries per episode
    assert len(requests) == len(verdicts) * (STEPS // HORIZON)
    for req in requests:
        assert req["observation/exterior_image_1_left"].shape == (224, 224, 3)
        assert req["observation/wrist_image_left"].dtype == np.uint8
        assert req["observation/joint_position"].shape == (7,) and req["prompt"] in INSTRUCTIONS
    assert [r["prompt"] for r in requests[::2]] == [TASKS[r["task"]].instruction for r in recs]
    # the audit log: one line per episode, with images, verdicts and latencies
    eps, _ = _audit(summary)
    assert [e["episode"] for e in eps] == [0, 1, 2, 3]
    for e, v in zip(eps, verdicts):
        assert e["verdict"]["success"] is v and e["verdict"]["latency_s"] > 0 and e["feasible"]["valid"]
        assert e["policy"]["queries"] == 2 and e["policy"]["latency_mean_s"] > 0
        assert (tmp_path / "run" / e["pre_image"]).stat().st_size > 0
        assert (tmp_path / "run" / e["post_image"]).exists()
    # the LeRobot v3.0 dataset reads back: one episode per rollout, frames, images, reward at the end
    info, data = LR.read_dataset(summary["dataset"])
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50 and info["total_episodes"] == 4
    for ep, r, v in zip(data, recs, verdicts):
        assert ep["task"] == TASKS[r["task"]].instruction
        assert ep["observation.images.exterior"].shape == (STEPS,) + IMG + (3,)
        assert ep["action"].shape == (STEPS, 8) and ep["action.base"].shape == (STEPS, 8)
        np.testing.assert_array_equal(ep["next.reward"], [0] * (STEPS - 1) + [float(v)])
        assert ep["next.done"][-1] and not ep["next.done"][:-1].any()
        q = ep["action"][:, 3:7]
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)  # safe ee_pose commands


def test_failure_cases_end_in_documented_outcomes(tmp_path, key):
    sel = fakes.selection_answer
    script = [
        # ep 0: an unknown task name (dropped); the verdict arrives only after a slow attempt timed out
        fakes.Ok(sel(FEASIBLE + ["juggle the cubes"])), fakes.Slow(4.0, fakes.Ok(fakes.judge_answer(True))),
        fakes.Ok(fakes.judge_answer(True)),
        # ep 1: HTTP 500 then a good selection; the judge answers malformed JSON every time -> unjudged
        fakes.Fail(500), fakes.Ok(sel(FEASIBLE)), fakes.Ok("not json"), fakes.Ok("{\"success\": \"yes\"}"),
        fakes.Ok("```json\n{oops\n```"),
        # ep 2: the selection fails 3 times (503) -> the last valid set; judge: 500 then a verdict
        fakes.Fail(503), fakes.Fail(503), fakes.Fail(503), fakes.Fail(500), fakes.Ok(fakes.judge_answer(False)),
        # ep 3: the VLM drops the connection, then answers
        fakes.Hangup(), fakes.Ok(sel(FEASIBLE)), fakes.Ok(fakes.judge_answer(True)),
    ]
    # the policy server drops the connection at the 2nd query and stays down for 3 handshakes: more than the
    # client's own 2 reconnects, so the loop holds the robot and reconnects with backoff
    policy_script = [fakes.Ok(), fakes.Hangup(refuse_next=3)]
    summary, robot, _ = _run(tmp_path, script, policy_script)
    assert summary["error"] is None
    recs = summary["records"]
    assert len(recs) == 4 and [r["success"] for r in recs] == [True, None, False, True]
    assert [r["judged"] for r in recs] == [True, False, True, True]
    assert all(r["steps"] == STEPS for r in recs)  # the outage did not cut the episode
    eps, lines = _audit(summary)
    assert len(eps) == 4  # nothing lost from the episode log
    e0, e1, e2, e3 = eps
    assert e0["feasible"]["dropped"] == ["juggle the cubes"] and e0["feasible"]["names"] == FEASIBLE
    assert e0["verdict"]["attempts"] == 2 and e0["verdict"]["attempt_latencies_s"][0] >= 2.0
    assert e0["policy"]["outages"] == 1 and e0["policy"]["outage_s"] > 0
    assert [ln["type"] for ln in lines if ln["type"].startswith("policy")] == ["policy_lost", "policy_back"]
    assert e1["feasible"]["valid"] and e1["feasible"]["attempts"] == 2
    assert e1["verdict"]["unjudged"] and e1["verdict"]["success"] is None and e1["verdict"]["attempts"] == 3
    assert "invalid answer" in e1["verdict"]["error"]
    assert not e2["feasible"]["valid"] and e2["feasible"]["fallback"] and e2["feasible"]["names"] == FEASIBLE
    assert e2["verdict"]["success"] is False and e2["verdict"]["attempts"] == 2
    assert e3["feasible"]["attempts"] == 2 and e3["verdict"]["success"] is True
    # the unjudged episode stays out of the curriculum and out of the learner's data
    assert sum(summary["curriculum_total"]) == 3
    assert summary["env_steps"] == summary["replay_size"] == 3 * STEPS
    # ... but is in the dataset, marked unjudged
    info, data = LR.read_dataset(summary["dataset"], decode_images=False)
    assert info["total_episodes"] == 4 and not data[1]["next.judged"].any() and data[0]["next.judged"].all()
    assert robot.n_stop >= 1


def test_interventions_recorded_with_category_table1(tmp_path, key):
    channel = RL.InterventionChannel()
    n_judge = [0]

    def responder(body):
        if not _is_judge(body):
            return fakes.selection_answer(FEASIBLE)
        n_judge[0] += 1
        if n_judge[0] == 2:  # a person saw the scene after episode 1 and steps in
            channel.post("i 1 cubes wedged together")
        return fakes.judge_answer(n_judge[0] % 2 == 1)

    summary, robot, _ = _run(tmp_path, [], episodes=3, responder=responder, channel=channel, seed=3)
    recs = summary["records"]
    assert [r["intervention"] for r in recs] == [False, True, False] and recs[1]["category"] == 1
    st = ST.stats_from_npz(summary["stats"])
    assert st.episodes == 3 and st.interventions == 1 and st.by_category == (0, 1, 0, 0)
    assert st.longest_run_episodes == 2 and st.total_steps == 3 * STEPS
    _, lines = _audit(summary)
    (iv,) = [ln for ln in lines if ln["type"] == "intervention"]
    assert iv["after_episode"] == 1 and iv["category_name"] == tasks.CATEGORIES[1] and "wedged" in iv["note"]
    assert "interventions" in ST.format_table(st)


def test_command_parsing_and_file_channel(tmp_path):
    assert RL.parse_command("i 2")[:3] == ("intervene", 2, "")
    assert RL.parse_command("intervene dropped the red cube fell").category == 0
    assert RL.parse_command("  r ").kind == "resume" and RL.parse_command("") is None
    for bad in ("i", "i 7", "dance"):
        with pytest.raises(ValueError, match="commands"):
            RL.parse_command(bad)
    ch = RL.InterventionChannel()
    path = tmp_path / "cmds.txt"
    ch.watch_file(path, poll_s=0.01)
    with open(path, "a") as f:
        f.write("bogus\ni 0 mug on its side\nq\n")
    got = [ch.get(timeout=5.0), ch.get(timeout=5.0)]
    ch.close()
    assert [c.kind for c in got] == ["intervene", "quit"] and got[0].category == 0 and ch.rejected == ["bogus\n"]


def test_sim_robot_safety_and_views():
    r = SimRobot(convention="ee_pose", image_size=IMG, seed=1)
    o = r.observe()
    assert o.images["exterior"].shape == IMG + (3,) and o.images["wrist"].dtype == np.uint8
    assert o.joint_position.shape == (7,) and o.ee_pose.shape == (7,) and 0 <= o.gripper[0] <= 1
    z = r.scene_state()
    assert z.shape == (53,) and np.allclose(z[23:26], o.ee_pose[:3], atol=1e-5)
    far = np.concatenate([o.ee_pose[:3] + [0.0, 0.0, 5.0], o.ee_pose[3:], [0.0]])  # far above the box
    safe = r.act(far, base_action=np.concatenate([o.ee_pose, [0.0]]))
    assert "residual" in safe.engaged and safe.action[2] - o.ee_pose[2] <= 0.1 + 1e-9
    with pytest.raises(ValueError):
        r.act(np.full(8, np.nan))
    r.stop()
    q = r.observe().joint_position
    r.hold(5)
    np.testing.assert_allclose(r.observe().joint_position, q, atol=5e-3)
