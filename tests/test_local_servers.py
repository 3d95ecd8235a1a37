"""``findjax robot --sim --local-servers``: the base-policy stand-in over openpi's protocol (the real
``openpi_client`` and findjax's client) and the oracle stand-in behind an OpenAI-compatible API (the real ``openai``
SDK through ``VLMAgent``)."""
import os

import findjax  # noqa: F401
from findjax.sim import render as RENDER  # noqa: I001  (first: headless GL default)

import numpy as np
import pytest

from findjax.adapters.openpi import DROID_KEY_MAP, OpenPIClient
from findjax.adapters.vlm import VLMAgent, VLMConfig
from findjax.agent.feasibility import feasibility
from findjax.agent.judge import judge
from findjax.robot.local_servers import LocalPolicyServer, LocalVLMServer
from findjax.robot.sim_robot import SimRobot
from findjax.tasks import TASKS

BACKEND, WHY = RENDER.gl_backend()
pytestmark = pytest.mark.skipif(BACKEND is None, reason=WHY)
KEY_MAP = dict(DROID_KEY_MAP, **{"observation/cartesian_position": "ee_pose"})


@pytest.fixture(scope="module")
def robot():
    return SimRobot(convention="ee_pose", image_size=(32, 32), seed=2, home_steps=5)


def test_policy_stand_in_speaks_openpi_and_drives_the_robot(robot):
    openpi_wcp = pytest.importorskip("openpi_client.websocket_client_policy",
                                     reason="openpi_client not installed (pip install --no-deps openpi-client)")
    with LocalPolicyServer(robot) as srv:
        real = openpi_wcp.WebsocketClientPolicy(host=srv.uri.removeprefix("ws://").split(":")[0], port=srv.port)
        assert real.get_server_metadata()["action_convention"] == "ee_pose"
        obs = robot.observe()
        client = OpenPIClient(srv.uri, port=None, key_map=KEY_MAP, action_convention="ee_pose", timeout=60.0)
        req = client.make_request(obs, TASKS[4].instruction)
        out = real.infer(req)
        assert out["actions"].shape == (8, 8) and out["actions"].dtype == np.float32
        assert np.isfinite(out["actions"]).all()
        # findjax's own client, executed on the SimRobot: the arm moves towards the drawer task's first waypoint
        policy = client.chunked()
        ee0 = robot.observe().ee_pose[:3].copy()
        for _ in range(16):
            robot.act(policy(robot.observe(), TASKS[4].instruction))
        assert np.linalg.norm(robot.observe().ee_pose[:3] - ee0) > 1e-3
        # an unknown prompt is an openpi error frame (the client raises it, never a silent action)
        from findjax.adapters.openpi import PolicyServerError

        with pytest.raises(PolicyServerError, match="unknown prompt"):
            client.infer_chunk(robot.observe(), "dance")
        client.close()


def test_vlm_stand_in_is_the_oracle(robot, monkeypatch):
    monkeypatch.setenv("FINDJAX_TEST_LOCAL_VLM_KEY", "any")
    with LocalVLMServer(robot) as srv:
        agent = VLMAgent(VLMConfig(model=srv.model, base_url=srv.base_url, api_key_env="FINDJAX_TEST_LOCAL_VLM_KEY",
                                   timeout_s=60.0, max_retries=0))
        z = robot.scene_state()
        img = robot.observe().images["exterior"]
        sel = agent.select_feasible(img)
        assert sel.valid and sel.attempts == 1
        np.testing.assert_array_equal(sel.feasible, np.asarray(feasibility(z)))
        # nothing moved since the selection: the oracle's verdict on (z, z), for a feasible and the first task
        for t in (int(np.flatnonzero(sel.feasible)[0]), 0):
            res = agent.judge(img, img, TASKS[t].instruction)
            assert res.valid and res.success is bool(judge(z, z, np.int32(t)))
    assert os.environ["FINDJAX_TEST_LOCAL_VLM_KEY"] == "any"


def test_robot_command_checks_its_servers_options():
    from findjax import cli

    with pytest.raises(SystemExit, match="--local-servers needs --sim"):
        cli.main(["robot", "--local-servers", "--no-stdin"])
    with pytest.raises(SystemExit, match="--vlm-model is required"):
        cli.main(["robot", "--sim", "--no-stdin"])
    args = cli.build_parser().parse_args(["robot", "--sim", "--local-servers", "--resume", "--checkpoint-every", "5",
                                          "--policy-outage", "60", "--wait-for-person", "600"])
    assert args.resume and args.checkpoint_every == 5 and args.policy_outage == 60 and args.wait_for_person == 600
