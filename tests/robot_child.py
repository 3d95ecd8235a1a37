"""A small ``--sim`` robot run in its own process, for tests that kill it: SimRobot + fake pi0.5 and VLM servers on
loopback + the async learner, checkpointed every ``--checkpoint-every`` episodes.

    python tests/robot_child.py OUT EPISODES [--resume] [--checkpoint-every N] [--learner thread|process]

Prints the run's summary as one JSON line at the end.
"""
import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import findjax  # noqa: E402,F401
from findjax.sim import render as RENDER  # noqa: E402,F401,I001  (first: headless GL default)

import numpy as np  # noqa: E402

import fakes  # noqa: E402
from findjax.adapters.openpi import DROID_KEY_MAP, OpenPIClient  # noqa: E402
from findjax.adapters.vlm import VLMAgent, VLMConfig  # noqa: E402
from findjax.rl.config import default_hparams  # noqa: E402
from findjax.robot import loop as RL  # noqa: E402
from findjax.robot.learner import AsyncConfig  # noqa: E402
from findjax.robot.sim_robot import SimRobot  # noqa: E402

STEPS, HORIZON, CHUNK = 6, 3, 4
KEY_MAP = dict(DROID_KEY_MAP, **{"observation/cartesian_position": "ee_pose"})
LCFG = RL.robot_learner_config("proprio", "ee_pose", hidden=(16,), num_q=2, num_min_q=2, batch_size=8, utd=1,
                               actor_every=1)


def ee_policy(obs):
    ee = np.asarray(obs["observation/cartesian_position"], np.float32)
    chunk = np.repeat(ee[None], CHUNK, 0)
    chunk[:, 0] += 0.004 * np.arange(1, CHUNK + 1)
    return {"actions": np.concatenate([chunk, np.zeros((CHUNK, 1), np.float32)], 1)}


_judged = [0]


def responder(body):
    if body.get("response_format", {}).get("json_schema", {}).get("name") == "success_judgement":
        _judged[0] += 1
        return fakes.judge_answer(_judged[0] % 3 != 0)
    return fakes.selection_answer(["open_drawer", "close_drawer"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("episodes", type=int)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--checkpoint-every", type=int, default=1)
    ap.add_argument("--learner", choices=RL.LEARNER_MODES, default="thread")
    a = ap.parse_args()
    os.environ["FINDJAX_TEST_CHILD_VLM_KEY"] = "sk-child"
    robot = SimRobot(convention="ee_pose", image_size=(32, 32), seed=0, home_steps=5)
    cfg = RL.RobotLoopConfig(max_steps=STEPS, obs_mode="proprio", reconnect_backoff_s=0.01,
                             reconnect_backoff_max_s=0.02, policy_outage_s=20.0, checkpoint_every=a.checkpoint_every)
    with fakes.FakeOpenPIServer(ee_policy, lifetime_s=600) as pol, \
            fakes.FakeOpenAIServer(responder, lifetime_s=600) as vlm:
        client = OpenPIClient(pol.uri, port=None, key_map=KEY_MAP, action_convention="ee_pose",
                              open_loop_horizon=HORIZON, timeout=5.0)
        agent = VLMAgent(VLMConfig(model="fake-vlm", base_url=vlm.base_url, api_key_env="FINDJAX_TEST_CHILD_VLM_KEY",
                                   timeout_s=5.0, retry_backoff_s=0.01))
        s = RL.run_robot(robot, agent, client, a.out, a.episodes, config=cfg, learner_cfg=LCFG,
                         hparams=default_hparams(LCFG), async_config=AsyncConfig(max_ahead=2000), capacity=512,
                         min_replay=8, resume=a.resume, learner_mode=a.learner)
    s.pop("records", None)
    print("SUMMARY " + json.dumps(RL._jsonable(s)), flush=True)


if __name__ == "__main__":
    main()
