"""VLM evaluation (the paper's Table 2) against a fake OpenAI-compatible server, and the labelled-set generator
(scene images with F(z) labels, pre/post pairs with the oracle judge's labels)."""
import json

import findjax  # noqa: F401
from findjax.sim import render as RENDER  # noqa: I001

import jax
import numpy as np
import pytest

import fakes
from findjax import cli
from findjax.robot import vlm_eval as VE
from findjax.adapters.vlm import VLMAgent, VLMConfig
from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.agent.evaluate import TASK_LAYOUTS
from findjax.sim.layouts import sample_layout
from findjax.tasks import NAMES

BACKEND, WHY = RENDER.gl_backend()
pytestmark = pytest.mark.skipif(BACKEND is None, reason=WHY)
KEY_ENV = "FINDJAX_TEST_VLMEVAL_KEY"
SIZE = (32, 32)


def _proprio(q):
    """The first 8 entries of Workspace.proprio (arm joints, gripper opening) from qpos; the rest unused here."""
    return np.concatenate([q[:, :7], q[:, 7:8] + q[:, 8:9], np.zeros((len(q), 8))], 1).astype(np.float32)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory, sim):
    """4 scenes and 3 pairs: cube put into the bowl (pre: both on the table, post: red cube in the bowl), the same
    scene twice for that task, and an unchanged scene for 'open the drawer'."""
    ws = sim.ws
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    layout = lambda cfg: jax.jit(jax.vmap(lambda k: sample_layout(k, cfg)))(keys)  # noqa: E731
    q_t, q_b = VE.layout_qpos(ws, layout(TASK_LAYOUTS[0])), VE.layout_qpos(ws, layout(TASK_LAYOUTS[1]))
    z_t, z_b = VE.scene_states(ws, q_t), VE.scene_states(ws, q_b)
    prop = _proprio(q_t)
    ep = lambda z0, z1, task: {"observation.state": np.stack([z0, z1]), "observation.proprio": np.stack([prop[0]] * 2),  # noqa: E731
                               "task": task}
    episodes = [ep(z_t[0], z_b[0], "Put a cube into the bowl"), ep(z_t[1], z_t[1], "Put a cube into the bowl"),
                ep(z_t[2], z_t[2], "Open the drawer")]
    out = tmp_path_factory.mktemp("vlmset") / "set"
    man = VE.make_labelled_set(out, scenes=4, seed=3, size=SIZE, ws=ws, episodes=episodes)
    return out, man, episodes


def _agent(srv, **kw):
    return VLMAgent(VLMConfig(model="fake-vlm", base_url=srv.base_url, api_key_env=KEY_ENV, timeout_s=1.0,
                              retry_backoff_s=0.01, max_retries=kw.pop("max_retries", 1), **kw))


def test_generator_labels_are_the_oracles(labelled, sim):
    out, man, episodes = labelled
    assert man == VE.load_manifest(out)
    assert len(man["scenes"]) == 4 and len(man["pairs"]) == 3
    # scene labels: F(z) of the same layouts the generator drew
    layouts, _ = VE.programs(sim.ws)
    objs = layouts(jax.random.split(jax.random.split(jax.random.PRNGKey(3))[0], 4))
    feas = np.asarray(F.feasibility(VE.scene_states(sim.ws, VE.layout_qpos(sim.ws, objs))))
    assert [s["feasible"] for s in man["scenes"]] == [[NAMES[t] for t in range(8) if f[t]] for f in feas]
    # pair labels: the oracle judge; the cube really went into the bowl in the first pair only
    z0 = np.stack([e["observation.state"][0] for e in episodes])
    z1 = np.stack([e["observation.state"][-1] for e in episodes])
    want = np.asarray(J.judge(z0, z1, np.array([0, 0, 4])))
    assert [p["success"] for p in man["pairs"]] == want.tolist() == [True, False, False]
    assert [p["task"] for p in man["pairs"]] == ["cube_into_bowl", "cube_into_bowl", "open_drawer"]
    img = VE.read_image(out / man["pairs"][0]["pre"])
    assert img.shape == SIZE + (3,) and img.dtype == np.uint8 and img.std() > 5  # a rendered scene, not blank
    post = VE.read_image(out / man["pairs"][0]["post"])
    assert np.abs(post.astype(int) - img.astype(int)).sum() > 0  # the cube moved


def test_qpos_from_state_round_trip_and_z_matches_mjx(sim):
    layouts, _ = VE.programs(sim.ws)
    objs = layouts(jax.random.split(jax.random.PRNGKey(1), 4))
    q = VE.layout_qpos(sim.ws, objs)
    z = VE.scene_states(sim.ws, q)
    for i in range(4):
        np.testing.assert_allclose(VE.qpos_from_state(z[i], _proprio(q)[i]), q[i], atol=1e-6)
    # z from C MuJoCo's kinematics is the z of MJX's forward pass (the session's shared program)
    z_mjx = np.asarray(sim.scene_state(sim.init(objs)))
    np.testing.assert_allclose(z, z_mjx, atol=2e-5)


def test_scores_accuracy_and_latency(labelled, monkeypatch):
    monkeypatch.setenv(KEY_ENV, "sk-eval")
    out, man, _ = labelled
    labels = [s["feasible"] for s in man["scenes"]]
    wrong = ["hang_mug"] if labels[1] != ["hang_mug"] else ["stack"]
    sel = [fakes.Ok(fakes.selection_answer(labels[0])), fakes.Ok(fakes.selection_answer(wrong)),
           fakes.Fail(500), fakes.Ok(fakes.selection_answer(labels[2])),  # 5xx then the right answer
           fakes.Ok("not json"), fakes.Ok("still not json")]  # no valid answer: scored as the empty set
    judge = [fakes.Ok(fakes.judge_answer(True)), fakes.Ok(fakes.judge_answer(True)),  # right, wrong
             fakes.Slow(1.5, fakes.Ok(fakes.judge_answer(True))), fakes.Ok("nope")]  # unjudged
    with fakes.FakeOpenAIServer(script=sel + judge, lifetime_s=60) as srv:
        res = VE.evaluate(_agent(srv), out)
    s, j = res["selection"], res["judge"]
    exact = 1 + 0 + 1 + int(labels[3] == [])
    assert s["n"] == 4 and s["exact_accuracy"] == exact / 4 and s["invalid"] == 1
    sets = [set(labels[0]), set(wrong), set(labels[2]), set()]
    correct = sum(8 - len(a ^ set(b)) for a, b in zip(sets, labels))
    assert s["task_accuracy"] == correct / 32
    lat = [it["latency_s"] for it in s["items"]]
    assert s["latency"]["mean_s"] == pytest.approx(np.mean(lat)) and s["latency"]["std_s"] == pytest.approx(np.std(lat))
    assert j["n"] == 3 and j["accuracy"] == 1 / 3 and j["accuracy_judged"] == 1 / 2 and j["unjudged"] == 1
    assert j["latency"]["mean_s"] > 0.3  # the slow attempt (1 s timeout) counts in the latency
    table = VE.format_table(res)
    assert "success judgement" in table and "33.3%" in table


def test_cli_and_manifest_errors(labelled, tmp_path, monkeypatch):
    out, _, _ = labelled
    ap = cli.build_parser()
    monkeypatch.setenv(KEY_ENV, "sk-eval")
    answers = [fakes.Ok(fakes.judge_answer(False))] * 3
    with fakes.FakeOpenAIServer(script=answers, lifetime_s=60) as srv:
        args = ap.parse_args(["vlm-eval", "--set", str(out), "--vlm-model", "m", "--vlm-base-url", srv.base_url,
                              "--vlm-api-key-env", KEY_ENV, "--what", "judge", "--out", str(tmp_path / "r.json")])
        assert args.fn(args) == 0
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["judge"]["accuracy"] == 2 / 3 and res["model"] == "m"
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "manifest.json").write_text(json.dumps({"format": VE.FORMAT, "pairs": [{"pre": "a", "post": "b",
                                                                                    "task": "fly", "success": True}]}))
    with pytest.raises(ValueError, match=r"pairs\[0\].task"):
        VE.load_manifest(bad)
    with pytest.raises(FileExistsError):
        VE.make_labelled_set(out, scenes=0, pairs_per_task=0)
