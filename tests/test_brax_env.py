"""The brax env on the FIND workspace: shapes, jit + vmap, reward = the oracle judge, time limit, brax's wrappers,
feasible starts for every task, and (slow) brax's SAC for a few steps.

One env (open_drawer, 3-step time limit) and one pair of jitted reset / step serve most tests, so the module
compiles the workspace step a few times only.
"""
import os

import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.baselines import brax_env as B
from findjax.sim import scene as L
from findjax.sim import layouts as LO
from findjax.sim.workspace import DOWN_QUAT
from findjax.tasks import NUM_TASKS, task_id

OPEN = task_id("open_drawer")
NB = 2  # workspaces per batch
HOLD = jnp.array([0.0, 0.0, 0.0, -1.0])  # delta mode: stay, gripper open


@pytest.fixture(scope="module")
def fx():
    env = B.FindTaskEnv("open_drawer", episode_length=3)

    class F_:
        pass

    f = F_()
    f.env = env
    f.reset = jax.jit(jax.vmap(env.reset))
    f.step = jax.jit(jax.vmap(env.step))
    f.s0 = f.reset(jax.random.split(jax.random.PRNGKey(0), NB))
    f.zs = jax.jit(jax.vmap(env.ws.scene_state))
    return f


def test_sizes_and_bad_arguments(fx):
    env = fx.env
    assert env.observation_size == B.OBS_SIZE == 80
    assert env.action_size == 4 and env.backend == "mjx"
    pose = B.FindTaskEnv(7, action_mode="pose", workspace=env.ws)
    assert pose.action_size == 8 and pose.task == 7
    with pytest.raises(ValueError, match="task"):
        B.FindTaskEnv("fly", workspace=env.ws)
    with pytest.raises(ValueError, match="task"):
        B.FindTaskEnv(NUM_TASKS, workspace=env.ws)
    assert B.FindTaskEnv(None, workspace=env.ws).task is None
    with pytest.raises(ValueError, match="action_mode"):
        B.FindTaskEnv(0, action_mode="joint", workspace=env.ws)
    with pytest.raises(ValueError, match="episode_length"):
        B.FindTaskEnv(0, episode_length=0, workspace=env.ws)


def test_multi_task_env_draws_every_task_and_says_which(fx):
    """task=None: each reset draws a task uniformly; the start is feasible for it, info["task"] names it and the
    observation's last 8 entries are its one-hot; a single-task env's one-hot is its own task."""
    multi = B.FindTaskEnv(None, workspace=fx.env.ws)
    n = 16
    s = jax.jit(jax.vmap(multi.reset))(jax.random.split(jax.random.PRNGKey(5), n))
    task = np.asarray(s.info["task"])
    assert task.shape == (n,) and task.min() >= 0 and task.max() < NUM_TASKS
    assert len(set(task.tolist())) >= 5, task  # 16 uniform draws from 8: at least 5 distinct but for ~0.2 %
    np.testing.assert_array_equal(np.asarray(s.obs[:, -NUM_TASKS:]), np.eye(NUM_TASKS)[task])
    z0 = np.asarray(s.info["z0"])
    feas = np.asarray(F.feasibility(jnp.asarray(z0)))
    assert feas[np.arange(n), task].mean() >= 0.9  # layout bias + 4 candidates (the single-task test: all)
    np.testing.assert_array_equal(np.asarray(fx.s0.obs[:, -NUM_TASKS:]), np.eye(NUM_TASKS)[[OPEN] * NB])


def test_reset_is_a_feasible_start(fx):
    s = fx.s0
    assert s.obs.shape == (NB, 80) and s.obs.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(s.obs)))
    np.testing.assert_array_equal(s.reward, 0.0)
    np.testing.assert_array_equal(s.done, 0.0)
    z0 = s.info["z0"]
    # z0 is the start state's scene, and the task is feasible there
    np.testing.assert_array_equal(np.asarray(z0), np.asarray(fx.zs(s.pipeline_state)))
    assert np.all(np.asarray(F.feasibility(z0))[:, OPEN])
    np.testing.assert_array_equal(s.metrics["feasible"], 1.0)
    # observation layout: proprio 16, z 53, drawer handle minus gripper site 3, the task's one-hot 8
    np.testing.assert_array_equal(np.asarray(s.obs[:, 16:69]), np.asarray(z0))
    np.testing.assert_array_equal(s.info["task_object"], B.OBJ_DRAWER)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(s.obs[:, 69:72]), axis=-1), s.metrics["distance"], rtol=1e-5)
    # different keys -> different layouts
    assert not np.allclose(np.asarray(z0[0, :21]), np.asarray(z0[1, :21]))


def test_reward_is_the_judge_and_done_at_success(fx):
    env, s0 = fx.env, fx.s0
    act = jnp.broadcast_to(HOLD, (NB, 4))
    s1 = fx.step(s0, act)
    ref = J.judge(s0.info["z0"], fx.zs(s1.pipeline_state), OPEN)
    np.testing.assert_array_equal(np.asarray(s1.reward), np.asarray(ref, np.float32))
    np.testing.assert_array_equal(s1.reward, 0.0)  # holding still opens no drawer
    np.testing.assert_array_equal(s1.done, 0.0)
    # teleport workspace 1's drawer fully open: the next step is a success, reward exactly 1, done
    ps = s0.pipeline_state
    qpos = ps.data.qpos.at[1, env.ws.drawer_qadr].set(0.15)
    s_tp = s0.replace(pipeline_state=ps._replace(data=ps.data.replace(qpos=qpos)))
    s2 = fx.step(s_tp, act)
    ref2 = J.judge(s0.info["z0"], fx.zs(s2.pipeline_state), OPEN)
    np.testing.assert_array_equal(np.asarray(ref2), [False, True])
    np.testing.assert_array_equal(np.asarray(s2.reward), [0.0, 1.0])
    np.testing.assert_array_equal(np.asarray(s2.done), [0.0, 1.0])
    np.testing.assert_array_equal(np.asarray(s2.metrics["success"]), [0.0, 1.0])
    np.testing.assert_array_equal(s2.info["truncation"], 0.0)
    # the judge's pre scene stays the episode's start scene
    np.testing.assert_array_equal(np.asarray(s2.info["z0"]), np.asarray(s0.info["z0"]))


def test_done_at_time_limit(fx):
    s = fx.s0
    act = jnp.broadcast_to(HOLD, (NB, 4))
    dones, truncs = [], []
    for _ in range(3):
        s = fx.step(s, act)
        dones.append(np.asarray(s.done))
        truncs.append(np.asarray(s.info["truncation"]))
    np.testing.assert_array_equal(np.stack(dones), [[0, 0], [0, 0], [1, 1]])
    np.testing.assert_array_equal(np.stack(truncs), [[0, 0], [0, 0], [1, 1]])
    np.testing.assert_array_equal(s.pipeline_state.t, 3)
    np.testing.assert_array_equal(s.reward, 0.0)


def test_dense_shaping_and_delta_mapping(fx):
    env = fx.env
    ps = jax.tree.map(lambda x: x[0], fx.s0.pipeline_state)
    ee, _ = env.ws.ee_pose(ps)
    a = env.to_pose_action(ps, jnp.array([1.0, -0.5, 3.0, -1.0]))  # 3.0 is clipped to 1
    np.testing.assert_allclose(np.asarray(a[:3]), np.asarray(ee) + 0.015 * np.array([1.0, -0.5, 1.0]), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(a[3:7]), DOWN_QUAT)
    assert float(a[7]) == 0.0
    assert float(env.to_pose_action(ps, jnp.array([0.0, 0.0, 0.0, 1.0]))[7]) == 1.0
    with pytest.raises(ValueError, match="action"):
        env.to_pose_action(ps, jnp.zeros(8))
    # dense: reward = judge - scale * distance; sparse: exactly the judge
    dense = B.FindTaskEnv("open_drawer", dense=True, dense_scale=0.5, workspace=env.ws)
    r = dense.reward(jnp.array([False, True]), jnp.array([0.2, 0.1]))
    np.testing.assert_allclose(np.asarray(r), [-0.1, 0.95], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(env.reward(jnp.array([False, True]), jnp.array([0.2, 0.1]))), [0.0, 1.0])


def test_feasible_start_for_every_task(fx):
    ws = fx.env.ws
    K = 4

    def cands(key, task):
        return B._candidate_starts_jit(ws, key, task, K, True)[1]  # the env's own jitted sampler (shared trace)

    nk = 3
    keys = jnp.tile(jax.random.split(jax.random.PRNGKey(3), nk), (NUM_TASKS, 1))  # [task * key, 2]
    tasks = jnp.repeat(jnp.arange(NUM_TASKS), nk)
    zs = jax.jit(jax.vmap(cands))(keys, tasks).reshape(NUM_TASKS, nk, K, 53)  # one vmap level: one batching pass
    fz = np.asarray(F.feasibility(zs))  # [task, key, candidate, 8]
    cand_ok = np.stack([fz[t, ..., t] for t in range(NUM_TASKS)])  # [task, key, candidate]
    # the per-task bias makes (nearly) every candidate a start of its task; every reset finds one
    assert cand_ok.any(-1).all(), cand_ok
    assert cand_ok.mean() > 0.9, cand_ok.mean()
    # the first feasible candidate is kept; candidate 0 (flag False) when none is
    # pick_feasible on hand-made scenes: close_drawer (5) is feasible exactly where drawer_closed is 0
    states = jnp.arange(4.0) * 10.0  # stand-in "states": candidate i is 10 * i
    for row, want_pick, want_ok in (((1, 0, 1, 0), 0, True), ((0, 0, 0, 0), 0, False), ((0, 0, 1, 1), 2, True)):
        zz = np.zeros((4, 53), np.float32)
        zz[:, 0] = np.arange(4)
        zz[:, L.DRAWER_CLOSED] = 1.0 - np.asarray(row, np.float32)
        st, zp, okp = B.pick_feasible(states, jnp.asarray(zz), task_id("close_drawer"))
        assert float(st) == 10.0 * want_pick and float(zp[0]) == want_pick and bool(okp) == want_ok
    # unbiased config = the sampler's defaults
    assert B.task_layout_config(3, bias=False) == LO.LayoutConfig()


def test_brax_training_wrappers(fx):
    from brax.envs.wrappers import training

    env = training.wrap(fx.env, episode_length=2)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    s = reset(jax.random.split(jax.random.PRNGKey(1), NB))
    assert s.obs.shape == (NB, 80)
    act = jnp.broadcast_to(HOLD, (NB, 4))
    s1 = step(s, act)
    np.testing.assert_array_equal(s1.done, 0.0)
    np.testing.assert_array_equal(s1.pipeline_state.t, 1)
    s2 = step(s1, act)
    # EpisodeWrapper's limit (2) comes first: done and truncated; AutoResetWrapper restores the first state
    np.testing.assert_array_equal(s2.done, 1.0)
    np.testing.assert_array_equal(s2.info["truncation"], 1.0)
    np.testing.assert_array_equal(s2.pipeline_state.t, 0)
    np.testing.assert_array_equal(np.asarray(s2.obs), np.asarray(s.obs))
    np.testing.assert_array_equal(s2.info["episode_metrics"]["length"], 2.0)


def test_brax_jax_compat_shim():
    x = {"a": jnp.arange(3.0), "b": jnp.ones((2, 2))}
    devs = jax.local_devices()[:1]
    with B.brax_jax_compat():
        r = jax.device_put_replicated(x, devs)
        from brax.training import pmap

        pmap.assert_is_replicated(r)
    assert r["a"].shape == (1, 3) and r["b"].shape == (1, 2, 2)
    np.testing.assert_array_equal(np.asarray(r["a"][0]), [0.0, 1.0, 2.0])
    if not hasattr(jax, "device_put_replicated"):  # jax >= 0.10: the shim is gone again after the block
        with pytest.raises(AttributeError):
            jax.device_put_replicated  # noqa: B018


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("FINDJAX_SAC_SMOKE") != "1",
    reason="brax SAC smoke run takes ~3-4 min on 2 CPU cores (MJX tracing of ~5 programs dominates, even with a warm "
    "compile cache); "
    "set FINDJAX_SAC_SMOKE=1 to run it",
)
def test_brax_sac_runs():
    """brax's SAC for a handful of steps (a compatibility check, not a baseline)."""
    make_policy, params, metrics = B.smoke_train_sac("open_drawer", num_timesteps=16, num_envs=4, episode_length=10)
    assert metrics["eval/avg_episode_length"] == 10.0
    assert np.isfinite(metrics["training/critic_loss"])
    policy = make_policy(params, deterministic=True)
    env = B.FindTaskEnv("open_drawer")
    obs = jnp.zeros((env.observation_size,))
    a, _ = policy(obs, jax.random.PRNGKey(0))
    assert a.shape == (env.action_size,) and np.all(np.abs(np.asarray(a)) <= 1.0)


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("FINDJAX_SAC_SMOKE") != "1",
                    reason="brax SAC on the multi-task env, a few steps: minutes of MJX tracing on 2 CPU cores; "
                    "set FINDJAX_SAC_SMOKE=1 to run it")
def test_sac_baseline_script_runs_on_the_multi_task_env(tmp_path):
    """experiments/sac_baseline.py end to end for a few steps: brax's evaluations before and after training in the
    JSON with their wall-clock, success shares in [0, 1], finite losses."""
    import importlib.util
    import json
    import pathlib

    path = pathlib.Path(__file__).resolve().parent.parent / "experiments" / "sac_baseline.py"
    spec = importlib.util.spec_from_file_location("sac_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "sac.json"
    argv = ["--num-envs", "4", "--eval-envs", "4", "--timesteps", "64", "--evals", "3", "--episode-length", "10",
            "--min-replay", "0", "--batch-size", "16", "--hidden", "32,32", "--replay", "256",
            "--updates-per-step", "1", "--out", str(out)]
    assert mod.main(argv) == 0
    rec = json.loads(out.read_text())
    assert rec["task"] == "all" and not rec["stopped_by_budget"] and len(rec["evals"]) == 3  # at 0, 32, 64 steps
    first, last = rec["evals"][0], rec["evals"][-1]
    assert first["env_steps"] == 0 and last["env_steps"] >= 64 and last["wall_s"] >= first["wall_s"] > 0
    assert all(0.0 <= e["success"] <= 1.0 and e["episode_length"] == 10.0 for e in rec["evals"])
    assert np.isfinite(last["critic_loss"]) and rec["final_success"] == last["success"]
