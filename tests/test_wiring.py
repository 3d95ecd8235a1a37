"""What the learner is fed: the replay rows the fused chunk writes, checked field by field against the loop's own
per-step events (tests/tiny_run.py's compiled chunk, run directly for ten chunks), and the recovery counts of
a run's metrics against its episode records. The checker is shown rejecting copies shifted by one step."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.agent import judge as J
from findjax.sim import scene as L
from findjax.sim.features import proprio_from_z
from tiny_run import TINY, records

CHUNKS = 10  # 500 steps: every workspace ends an episode (time limits 200-400 steps)


@pytest.fixture(scope="module")
def fed(tiny_trainer):
    """Ten chunks of the tiny run's program from its init: the per-step metrics [T, W], the online replay's rows
    in insertion order and the transitions still pending after the last step."""
    from findjax.train import run

    tr = tiny_trainer
    res = run.resolve_run("cpu", TINY)
    rows, hp, lp = run.members_of(res, None)
    keys = run.member_keys(res.run.seed + 1, rows)
    state = tr.init(run.fold_keys(keys, run.INIT_STREAM), hp, lp, run.empty_offline(res.train, 1))
    ms = []
    for c in range(CHUNKS):
        state, m = tr.chunk(state, run.fold_keys(run.fold_keys(keys, run.CHUNK_STREAM), c), hp, lp)
        ms.append(jax.device_get(m))
    m = {k: np.concatenate([np.asarray(x[k])[0] for x in ms]) for k in ("ended", "task", "reward", "success",
                                                                       "intervention", "residual_norm", "gate_open",
                                                                       "updated")}
    online = jax.device_get(state.online)
    size = int(online.size[0])
    data = {k: np.asarray(v)[0, :size] for k, v in online.data._asdict().items()}
    pending = {k: np.asarray(v)[0] for k, v in jax.device_get(state.pending)._asdict().items()}
    return m, data, size, int(online.refused[0]), pending


def grid(m, data):
    """The replay's rows laid out [T-1, W] by the step and workspace they came from: the rows of step t are
    inserted on step t+1, in workspace order, one per workspace whose task is not -1. Raises if the count differs."""
    task = m["task"]
    T, W = task.shape
    have = task[:-1] >= 0  # the last step's transitions are still pending
    n = int(have.sum())
    assert len(data["reward"]) == n, f"{len(data['reward'])} rows in the replay, {n} expected"
    out = {}
    for k, v in data.items():
        g = np.zeros((T - 1, W) + v.shape[1:], v.dtype)
        g[have] = v  # row-major order of (t, w) is the insertion order
        out[k] = g
    return out, have


def check_rows(m, g, have, judge):
    """Assert each field of the rows ``g`` [T-1, W] is what the events ``m`` [T, W] say happened."""
    ended, task = m["ended"][:-1], m["task"][:-1]
    h = have
    np.testing.assert_array_equal(g["task"][h], task[h], err_msg="task")
    np.testing.assert_array_equal(g["done"][h], ended[h].astype(np.float32), err_msg="done: exactly at episode ends")
    np.testing.assert_array_equal(g["reward"][h], (m["reward"][:-1] * ended)[h],
                                  err_msg="reward: the judged verdict, on ended episodes only")
    np.testing.assert_allclose(g["proprio"][h], np.asarray(proprio_from_z(g["obs"][h])), err_msg="proprio")
    np.testing.assert_allclose(g["next_proprio"][h], np.asarray(proprio_from_z(g["next_obs"][h])),
                               err_msg="next_proprio")
    # within an episode, the scene after step t is the scene step t+1 acted on; its base action is t's next one
    cont = h[:-1] & h[1:] & ~ended[:-1]
    np.testing.assert_array_equal(g["next_obs"][:-1][cont], g["obs"][1:][cont], err_msg="next_obs: the scene after the step")
    np.testing.assert_array_equal(g["next_base_action"][:-1][cont], g["base_action"][1:][cont],
                                  err_msg="next_base_action: the next step's base action")
    last = h & ended
    np.testing.assert_array_equal(g["next_base_action"][last], g["base_action"][last],
                                  err_msg="next_base_action: the row's own where the episode ended")
    # after an end without recovery the objects stay where the episode left them (only the arm goes home)
    kept = h[:-1] & h[1:] & ended[:-1] & ~m["intervention"][:-2]
    np.testing.assert_allclose(g["next_obs"][:-1][kept][:, :L.DRAWER_OPENING + 1],
                               g["obs"][1:][kept][:, :L.DRAWER_OPENING + 1], atol=1e-5,
                               err_msg="next_obs of an ended episode: the scene it left")
    # the oracle's verdict recomputed from the rows: first row's scene of the episode -> the last row's next_obs
    T1, W = task.shape
    z_pre = np.zeros((W, g["obs"].shape[-1]), np.float32)
    start = np.ones(W, bool)
    pre, post, tk, want = [], [], [], []
    for t in range(T1):
        for w in range(W):
            if not h[t, w]:
                start[w] = True  # an untasked step: the next episode starts afresh
                continue
            if start[w]:
                z_pre[w], start[w] = g["obs"][t, w], False
            if ended[t, w]:
                pre.append(z_pre[w].copy()), post.append(g["next_obs"][t, w]), tk.append(task[t, w])
                want.append(m["success"][t, w])
                start[w] = True
    got = np.asarray(judge(np.stack(pre), np.stack(post), np.asarray(tk, np.int32)))
    np.testing.assert_array_equal(got, np.asarray(want), err_msg="the oracle's verdict from (first obs, last next_obs)")
    # the executed action: its distance from the base action is the chunk's residual_norm, per step
    full = h.all(1)
    norm = np.linalg.norm(g["action"] - g["base_action"], axis=-1).mean(1)
    np.testing.assert_allclose(norm[full], m["residual_norm"][:-1][full], rtol=1e-5, atol=1e-6,
                               err_msg="action: executed, not base")


def test_the_replay_holds_what_the_loop_did(fed):
    m, data, size, refused, pending = fed
    T, W = m["task"].shape
    assert T == CHUNKS * 50 and refused == 0
    g, have = grid(m, data)
    ended = m["ended"][:-1] & have
    assert ended.sum() >= 3 and (m["success"][:-1] & ended).any(), "too few episodes ended to check the labels"
    assert (~ended & have).any()
    check_rows(m, g, have, jax.jit(J.judge))
    # the transitions of the last step wait for the next base action; their fields are already the step's
    np.testing.assert_array_equal(pending["task"], np.maximum(m["task"][-1], 0))
    np.testing.assert_array_equal(pending["done"], m["ended"][-1].astype(np.float32))
    # the learner updates on every step (train.update_every=1) from the first on which the replay holds
    # train.min_online (64) rows: the rows of step t-1 enter on step t
    size = np.cumsum(np.r_[0, have.sum(1)])  # replay size after each step
    np.testing.assert_array_equal(m["updated"], size >= 64)
    assert 0 < m["updated"].sum() < T
    # the chunk boundaries (steps 49 -> 50, ...) are inside the checked range: rows of the last step of a
    # chunk are completed by the first step of the next
    assert all(have[c * 50 - 1].any() for c in range(1, CHUNKS))


def test_a_one_step_shift_is_caught(fed):
    """The checker fails on copies of the rows with one field moved by one step: reward and done a step early,
    next_obs not advanced, next_base_action the row's own everywhere, one row lost."""
    m, data, size, refused, pending = fed
    g, have = grid(m, data)
    judge = jax.jit(J.judge)

    def shifted(**fields):
        return {**g, **fields}

    early = lambda x: np.concatenate([x[1:], x[-1:]])  # step t gets step t+1's value
    bad = {
        "reward and done one step early": shifted(reward=early(g["reward"]), done=early(g["done"])),
        "next_obs = obs": shifted(next_obs=g["obs"], next_proprio=g["proprio"]),
        "next_base_action = base_action": shifted(next_base_action=g["base_action"]),
        "next_obs one step late": shifted(next_obs=early(g["next_obs"]), next_proprio=early(g["next_proprio"])),
    }
    for name, rows in bad.items():
        with pytest.raises(AssertionError):
            check_rows(m, rows, have, judge)
    lost = {k: v[1:] for k, v in data.items()}
    with pytest.raises(AssertionError, match="rows in the replay"):
        grid(m, lost)


def test_recovery_counts_in_metrics_match_the_episode_records(tiny_trainer, tmp_path):
    """A run in which no task is ever marked feasible (false-infeasible rate 1): every episode is untasked, ends
    after one step and is recovered (category 1 unless another cause is found). The metrics' intervention counts, the episode records, the loop's counters and Table 1 agree and are not
    zero; the learner is fed nothing."""
    from findjax.analysis.table1 import stats_from_run
    from findjax.io import runs
    from findjax.tasks import CATEGORIES
    from findjax.train import run

    out = tmp_path / "untasked"
    s = run.run("cpu", TINY + ["loop.feas_fi=1", "run.checkpoint_every=0", "run.eval_rollouts=0", "run.eval_every=0"],
                out=str(out), quiet=True, trainer=tiny_trainer)
    ep = runs.load_episodes(out)
    recs = records(out / "metrics.jsonl")
    last = recs[-1]
    counts = [int((ep["intervention"] & (ep["category"] == k)).sum()) for k in range(4)]
    assert [last[f"interventions/{c}"] for c in CATEGORIES] == counts
    assert len(ep["task"]) == 600 and (ep["task"] == -1).all() and ep["intervention"].all()
    # category 3: a fresh layout whose physics went unstable in its first step (2 of these 600 on 2 CPU cores)
    assert sum(counts) == 600 and counts[1] > 500 and counts[0] == 0 and counts[3] <= 12, counts
    assert int(np.asarray(s["state"].loop.interventions).sum()) == sum(counts)
    assert stats_from_run(str(out)).interventions == sum(counts)
    assert sum(r["untasked_episodes_this_chunk"] for r in recs) == 600
    assert sum(r["episodes_this_chunk"] for r in recs) == 0
    assert last["online_replay"] == 0 and last["critic_updates"] == 0  # no row for task -1
