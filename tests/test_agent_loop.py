"""The imperfect base policy and the persistent loop, on small CPU batches (the scripted experts' success:
test_demos.py, on conftest.py's expert recording)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.agent import curriculum as C
from findjax.agent import feasibility as F
from findjax.agent.loop import make_loop
from findjax.policy.base import Imperfection, _bias_dirs, make_base_policy, task_bias
from findjax.sim import scene as L
from findjax.tasks import INVERSE

from conftest import LOOP_STEPS as T, LOOP_WORKSPACES as W  # 4 workspaces for 5 s


@pytest.fixture(scope="module")
def loop_run(loop_program):
    st, ev, z_post, _, _ = loop_program.run(jax.random.PRNGKey(0))
    return st, (ev, z_post)


def test_loop_episodes_feed_curriculum_in_order(loop_run):
    st, (ev, z_post) = loop_run
    ended = np.asarray(ev.ended)
    assert ended.sum() >= W, "every workspace should finish at least one episode in 5 s"
    assert np.isfinite(np.asarray(st.sim.data.qpos)).all()
    # every judged episode entered the shared history exactly once
    total = np.asarray(st.curriculum.total).sum()
    assert total == ended.sum() == np.asarray(st.episodes).sum()
    # replaying the events through the curriculum in step order gives the same windows
    replay = C.init(1)
    for t in range(T):
        replay = C.update(replay, ev.task[t], ev.reward[t] > 0.5, ev.ended[t])
    np.testing.assert_array_equal(np.asarray(replay.outcomes), np.asarray(st.curriculum.outcomes))


def test_loop_success_makes_inverse_feasible(loop_run):
    st, (ev, z_post) = loop_run
    ended, succ, task = np.asarray(ev.ended), np.asarray(ev.success), np.asarray(ev.task)
    feas = np.asarray(F.feasibility(z_post))
    t_idx, w_idx = np.nonzero(ended & succ & ~np.asarray(ev.intervention))
    assert len(t_idx) > 0
    for t, w in zip(t_idx, w_idx):
        assert feas[t, w, INVERSE[task[t, w]]], (t, w, task[t, w])


def test_loop_starts_every_episode_with_the_arm_home(sim, loop_run):
    """After an episode ends the arm goes home with the gripper open (make_loop's home_between_episodes), so the
    episode running now started there in every workspace that finished one; the scene the last episode left is
    what was judged (z_post keeps the arm where it stopped)."""
    st, (ev, z_post) = loop_run
    home = np.asarray(sim.scene_state(sim.init(jnp.stack([st.sim.data.qpos[w, 9:] for w in range(W)]))))
    started = np.asarray(st.episodes) >= 1
    assert started.any()
    z_pre = np.asarray(st.z_pre)
    np.testing.assert_allclose(z_pre[started][:, L.EE_POS], home[started][:, L.EE_POS], atol=1e-4)
    np.testing.assert_allclose(z_pre[started][:, L.GRIPPER_OPENING], 0.08, atol=1e-3)
    t_idx, w_idx = np.nonzero(np.asarray(ev.ended))
    ee_end = np.asarray(z_post)[t_idx, w_idx][:, L.EE_POS]
    assert np.linalg.norm(ee_end - home[w_idx][:, L.EE_POS], axis=-1).max() > 0.02  # judged where it stopped


def test_perfect_expert_needs_no_recovery_in_loop(loop_run):
    st, (ev, z_post) = loop_run
    assert np.asarray(ev.intervention).sum() == 0
    assert np.asarray(st.interventions).sum() == 0


def test_imperfection_is_seeded_configuration():
    d0, d1 = np.asarray(_bias_dirs(0)), np.asarray(_bias_dirs(1))
    np.testing.assert_allclose(np.linalg.norm(d0, axis=-1), 1.0, atol=1e-6)
    assert not np.allclose(d0, d1)
    np.testing.assert_array_equal(np.asarray(_bias_dirs(0)), d0)
    p = Imperfection.perfect()
    assert p.noise_m == 0 and max(p.bias_m) == 0 and max(p.early_release) == 0
    # the task's systematic part of an episode's offset: with the jitter off, every episode's offset is exactly it
    imp = Imperfection(jitter_m=(0.0,) * 8, seed=3)
    bias = np.asarray(task_bias(imp))
    np.testing.assert_allclose(bias, np.asarray(imp.bias_m)[:, None] * np.asarray(_bias_dirs(3)), atol=1e-7)
    reset, _ = make_base_policy(imp)
    z = np.zeros(L.Z_SIZE, np.float32)
    for t in (0, 5):
        np.testing.assert_allclose(np.asarray(reset(jax.random.PRNGKey(t), t, z).offset), bias[t], atol=1e-7)


def test_rollout_names_mismatched_layouts_and_tasks(sim):
    from findjax.agent.evaluate import make_rollout

    reset, act = make_base_policy(Imperfection.perfect())
    rollout = make_rollout(sim.ws, reset, act, 4)
    with pytest.raises(ValueError, match=r"layouts \[4, 22\] and task \[4\] expected"):
        rollout(jax.random.PRNGKey(0), jnp.zeros((3, 22)), jnp.zeros(3, jnp.int32))
