"""Sharding over devices (findjax.train.sharding) on 4 forced CPU host devices, in one subprocess that prints JSON.

Checks: (1) a 4-device learner update on a fixed global batch equals the 1-device update on that batch; (2) the
4-device curriculum update of 8 workspaces' outcomes equals the 1-device update, exactly (and a 1-device mesh
reduces to the plain update); (3) a sharded training chunk (8 workspaces, 4 devices, learner on after a few steps)
is finite, keeps the learner identical on every device, no device holds the whole workspace batch, and its learner
updates only on the steps ``train.update_every`` = 2 allows (one update call where every step would give two); (4a) the
4-device run starts exactly where a 1-device sharded run of the same size starts (every workspace's scene, task and
policy state, the learner, the curriculum); (4b, with FINDJAX_SHARDING_FULL=1 only) the 4-device chunk equals the
1-device sharded chunk on every transition before the learner starts. (4b) costs a second MJX training program,
~1.5 minutes on 2 cores (the whole suite: ~7), for what (4a) and (2) check at their source: per-workspace keys
``split(key, W)[g]`` whatever the device count, the curriculum's outcomes in global order. Run it when changing
the loop's random draws or the sharding. Cold, the subprocess compiles one MJX training program; warm, the
persistent compilation cache (inherited from the parent's environment, see conftest.py) makes it fast.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

D, W, T = 4, 8, 8  # devices, workspaces, chunk steps
FULL = os.environ.get("FINDJAX_SHARDING_FULL") == "1"  # also run the 1-device sharded chunk: check (4b)
MIN_ONLINE = 48  # 2 rows per device and step from step 2: the replay holds enough from step 7 (12 rows per device)
UPDATE_EVERY = 2  # learner updates on even steps only: with enough rows from step 7, the first (and only) is step 8
CAP = 64


# ---------------------------------------------------------------------------------------------------------------
# the subprocess
# ---------------------------------------------------------------------------------------------------------------
def _learner_check(S, jax, jnp):
    from findjax.rl import config as rc
    from findjax.rl import redq
    from findjax.rl import replay as R

    A, B, OBS = 8, 16, 6
    cfg = rc.LearnerConfig(action_space=rc.box_space((-1.0,) * A, (1.0,) * A), encoder="identity", obs_dim=OBS,
                           proprio_dim=0, lang_dim=0, hidden=(16, 16), num_q=4, num_min_q=2, batch_size=B, utd=4,
                           actor_every=2, use_grad_clip=True)
    # every row a demonstration row (offline fraction 1), so the BC term's rows are the same on 1 and 4 devices
    hp = rc.default_hparams(cfg, max_grad_norm=1.0, bc_weight=0.5, offline_fraction=1.0)
    k = jax.random.split(jax.random.PRNGKey(0), 8)
    U = cfg.utd
    z = jnp.zeros((U, B, 0))
    uni = lambda kk: jax.random.uniform(kk, (U, B, A), minval=-0.9, maxval=0.9)  # noqa: E731
    batches = R.Transition(jax.random.normal(k[0], (U, B, OBS)), z, jnp.zeros((U, B), jnp.int32), uni(k[1]),
                           uni(k[2]), (jax.random.uniform(k[3], (U, B)) < 0.3).astype(jnp.float32),
                           (jax.random.uniform(k[4], (U, B)) < 0.2).astype(jnp.float32),
                           jax.random.normal(k[5], (U, B, OBS)), z, uni(k[6]))
    one = redq.make_learner(cfg)
    st0 = one.init(jax.random.PRNGKey(1), hp)
    s1, m1 = jax.jit(one.update)(st0, batches, jax.random.PRNGKey(2), hp)
    s4, m4 = jax.jit(S.make_sharded_update(cfg, S.make_mesh(jax.devices()[:D])))(st0, batches,
                                                                                  jax.random.PRNGKey(2), hp)
    def flat(s):  # every float leaf (parameters, targets, Adam moments, temperature)
        return np.concatenate([np.ravel(x) for x in jax.tree.leaves(S.to_host(s)) if x.dtype.kind == "f"])

    a, b, c = flat(s1), flat(s4), flat(st0)
    return {
        "max_param_diff": float(np.abs(a - b).max()), "param_scale": float(np.abs(a).max()),
        "max_update": float(np.abs(a - c).max()),
        "metric_diff": max(abs(float(m1[key]) - float(m4[key])) for key in m1),
        "replicas_identical": S.replicas_identical(s4),
        "devices": len({sh.device for sh in jax.tree.leaves(s4)[0].addressable_shards}),
    }


def _curriculum_check(S, jax, jnp):
    from jax.sharding import PartitionSpec as P

    from findjax.agent import curriculum as C

    K, R_ = 3, 6  # a short window (several updates overwrite it), 6 rounds of 8 outcomes
    k = jax.random.split(jax.random.PRNGKey(3), 3)
    task = jax.random.randint(k[0], (R_, W), -1, 3).astype(jnp.int32)  # few tasks: many land on one at once
    outcome = jax.random.uniform(k[1], (R_, W)) < 0.5
    valid = jax.random.uniform(k[2], (R_, W)) < 0.85
    start = C.init_from_outcomes([[1, 0], [], [0, 0, 1, 1], [1], [], [0], [], [1, 1]], window=K)

    def run(axis_name):
        def body(c, xs):
            return C.update(c, *xs, axis_name=axis_name), None
        return lambda c, t, o, v: jax.lax.scan(body, c, (t, o, v))[0]

    ref = jax.jit(run(None))(start, task, outcome, valid)
    out = {}
    for d in (D, 1):
        mesh = S.make_mesh(jax.devices()[:d])
        f = jax.shard_map(run(S.AXIS), mesh=mesh, in_specs=(P(), P(None, S.AXIS), P(None, S.AXIS), P(None, S.AXIS)),
                          out_specs=P(), check_vma=False)
        got = jax.jit(f)(start, task, outcome, valid)
        out[f"equal_{d}dev"] = all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(ref, got))
        out[f"replicas_identical_{d}dev"] = S.replicas_identical(got)
    out["total_inserted"] = int(np.asarray(ref.total).sum())
    # the order matters: the same outcomes gathered in a different device order give another window
    perm = jnp.arange(W)[::-1]
    other = jax.jit(run(None))(start, task[:, perm], outcome[:, perm], valid[:, perm])
    out["order_sensitive"] = not np.array_equal(np.asarray(other.outcomes), np.asarray(ref.outcomes))
    return out


def _chunk_check(S, jax, jnp):
    from findjax.agent.loop import LoopParams
    from findjax.rl.config import LearnerConfig, default_hparams, ee_pose_space
    from findjax.sim.workspace import SimConfig, Workspace
    from findjax.train.fused import TrainConfig

    space = ee_pose_space(pos_low=SimConfig().ee_low, pos_high=SimConfig().ee_high)
    cfg = TrainConfig(num_workspaces=W, chunk_steps=T, min_online=MIN_ONLINE, online_capacity=CAP,
                      update_every=UPDATE_EVERY,
                      learner=LearnerConfig(action_space=space, hidden=(16, 16), num_q=2, batch_size=8, utd=2,
                                            actor_every=2, lang_dim=8))
    hp, lp = default_hparams(cfg.learner), LoopParams()
    ws = Workspace(cfg.sim)
    runs, starts = {}, {}
    for d in (D, 1) if FULL else (D,):
        mesh = S.make_mesh(jax.devices()[:d])
        init, chunk = S.make_sharded_train(cfg, mesh, ws)
        st = jax.jit(init)(jax.random.PRNGKey(0), hp, lp)
        starts[d] = S.to_host(st)  # (before the chunk: it donates the state)
        st, m = jax.jit(chunk, donate_argnums=0)(st, jax.random.PRNGKey(1), hp, lp)
        runs[d] = (st, m)
    if not FULL:  # the 1-device sharded run's start only: its init program, not a second chunk
        init1, _ = S.make_sharded_train(cfg, S.make_mesh(jax.devices()[:1]), ws)
        starts[1] = S.to_host(jax.jit(init1)(jax.random.PRNGKey(0), hp, lp))
    out = {}
    # (4a) the start of the 4-device run equals the 1-device sharded run's: every workspace's scene, task, base
    # policy state and counters, the learner and the shared curriculum (the replay is empty in both)
    start_diff, start_exact = 0.0, True
    for a4, a1 in zip(jax.tree.leaves((starts[D].loop, starts[D].learner)),
                      jax.tree.leaves((starts[1].loop, starts[1].learner))):
        assert a4.shape == a1.shape, (a4.shape, a1.shape)
        if np.issubdtype(a1.dtype, np.floating):
            start_diff = max(start_diff, float(np.abs(a4 - a1).max())) if a1.size else start_diff
        else:
            start_exact &= bool(np.array_equal(a4, a1))
    out["start_max_diff"], out["start_exact"] = start_diff, start_exact
    out["start_leaves"] = len(jax.tree.leaves(starts[D].loop))
    out["start_tasks"] = np.asarray(starts[D].loop.task).tolist()
    st4, m4 = runs[D]
    h4 = S.to_host(runs[D])
    # (3) the 4-device chunk
    floats = [x for x in jax.tree.leaves(h4) if np.issubdtype(x.dtype, np.floating)]
    out["finite"] = all(bool(np.isfinite(x).all()) for x in floats)
    out["updated_steps"] = np.asarray(h4[1]["updated"]).astype(int).tolist()
    out["learner_metrics_finite"] = all(bool(np.isfinite(x).all()) for x in jax.tree.leaves(h4[1]["learner"]))
    out["learner_replicas_identical"] = S.replicas_identical(st4.learner)
    out["curriculum_replicas_identical"] = S.replicas_identical(st4.loop.curriculum)
    out["learner_steps"] = int(h4[0].learner.step)
    ws_leaves = [x for x in jax.tree.leaves((st4.loop.sim, st4.loop.policy, st4.loop.task, st4.pending))
                 if x.size > 0]  # empty MJX fields (no tendons, no mocap: [W, 0]) hold no data and stay whole
    out["workspace_leaves"] = len(ws_leaves)
    out["workspace_rows_per_device"] = sorted({s[0] for x in ws_leaves for s in S.device_shapes(x)})
    out["workspace_devices"] = sorted({len(x.addressable_shards) for x in ws_leaves})
    out["replay_rows_per_device"] = sorted({s[0] for x in jax.tree.leaves(st4.online.data)
                                            for s in S.device_shapes(x)})
    out["online_size"] = np.asarray(h4[0].online.size).tolist()
    if not FULL:
        return out
    # (4b, FINDJAX_SHARDING_FULL=1) 4 devices vs 1: every transition inserted before the learner's first update,
    # in global order
    h1 = S.to_host(runs[1])
    out["online_size_1dev"] = np.asarray(h1[0].online.size).tolist()
    n = int(np.asarray(h1[0].online.size)[0]) // W  # steps inserted
    per = CAP // D

    def glob4(x):  # device d row s*2+j -> (step s, workspace 2d+j)
        x = x.reshape((D, per) + x.shape[1:])[:, : n * (W // D)]
        x = x.reshape((D, n, W // D) + x.shape[2:]).swapaxes(0, 1)
        return x.reshape((n * W,) + x.shape[3:])

    diffs, exact = {}, {}
    for name, a4, a1 in zip(h4[0].online.data._fields, h4[0].online.data, h1[0].online.data):
        a4, a1 = glob4(a4), a1[: n * W]
        if np.issubdtype(a1.dtype, np.floating):
            diffs[name] = float(np.abs(a4 - a1).max())
        else:
            exact[name] = bool(np.array_equal(a4, a1))
    out["steps_compared"] = n
    out["transition_max_diff"] = diffs
    out["transition_exact"] = exact
    first = out["updated_steps"].index(1) if 1 in out["updated_steps"] else T
    out["task_metrics_equal"] = bool(np.array_equal(h4[1]["task"][:first], h1[1]["task"][:first]))
    out["residual_norm_diff"] = float(np.abs(h4[1]["residual_norm"][:first] - h1[1]["residual_norm"][:first]).max())
    return out


def worker():
    import findjax  # noqa: F401
    import jax
    import jax.numpy as jnp

    from findjax.train import sharding as S

    res = {"device_count": jax.device_count()}
    res["learner"] = _learner_check(S, jax, jnp)
    res["curriculum"] = _curriculum_check(S, jax, jnp)
    res["chunk"] = _chunk_check(S, jax, jnp)
    print("RESULT " + json.dumps(res), flush=True)


# ---------------------------------------------------------------------------------------------------------------
# the tests (parent side)
# ---------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def result():
    env = dict(os.environ)  # keeps XLA_FLAGS and the compilation cache variables set by conftest
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={D}").strip()
    env["JAX_PLATFORMS"] = "cpu"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.run([sys.executable, os.path.abspath(__file__)], env=env, cwd=root, capture_output=True,
                       text=True, timeout=1800)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    assert p.returncode == 0 and lines, f"worker failed (rc {p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-5000:]}"
    res = json.loads(lines[-1][len("RESULT "):])
    print(json.dumps(res, indent=1))  # shown with -s
    return res


def test_forced_host_devices(result):
    assert result["device_count"] == D


def test_learner_update_equals_one_device_on_fixed_batch(result):
    r = result["learner"]
    assert r["devices"] == D and r["replicas_identical"]
    assert r["max_update"] > 1e-4  # the update moved the parameters
    assert r["max_param_diff"] <= 1e-6 * max(1.0, r["param_scale"]), r
    assert r["metric_diff"] <= 1e-5, r


def test_curriculum_update_equals_one_device_exactly(result):
    r = result["curriculum"]
    assert r["total_inserted"] > 0 and r["order_sensitive"]
    assert r[f"equal_{D}dev"] and r["equal_1dev"], r
    assert r[f"replicas_identical_{D}dev"]


def test_sharded_chunk_runs_finite_identical_learner_split_workspaces(result):
    r = result["chunk"]
    assert r["finite"] and r["learner_metrics_finite"]
    # the replay holds min_online rows from step 7 on (update_every = 1 updates on steps 7 and 8: two calls, 4
    # critic updates); update_every = 2 skips the odd step 7: one call on step 8, utd = 2 critic updates
    assert r["updated_steps"] == [0] * 7 + [1], r["updated_steps"]
    assert r["learner_steps"] == 1 * 2
    assert r["learner_replicas_identical"] and r["curriculum_replicas_identical"]
    assert r["workspace_leaves"] > 10
    assert r["workspace_rows_per_device"] == [W // D], r  # no device holds the whole batch
    assert r["workspace_devices"] == [D]
    assert r["replay_rows_per_device"] == [CAP // D]
    assert r["online_size"] == [14] * D


def test_four_devices_start_like_one_device(result):
    """The keys of every per-workspace draw are ``split(key, W)[g]`` for global workspace g, so the 4-device run
    starts where the 1-device sharded run does, to float rounding of differently-sized batches."""
    r = result["chunk"]
    assert r["start_leaves"] > 10 and min(r["start_tasks"]) >= 0, r
    assert r["start_exact"], r  # tasks, counters, policy phases, PRNG-derived integers
    assert r["start_max_diff"] <= 1e-5, r["start_max_diff"]


@pytest.mark.skipif(not FULL, reason="the 1-device sharded chunk is a second MJX training program (~1.5 min on 2 "
                    "cores); set FINDJAX_SHARDING_FULL=1 to compare the whole chunk before learning")
def test_four_devices_equal_one_device_before_learning(result):
    r = result["chunk"]
    assert r["online_size_1dev"] == [56]
    assert r["steps_compared"] == 7
    assert all(r["transition_exact"].values()), r["transition_exact"]  # task ids
    # the same keys per workspace: the physics agrees up to float differences of differently-sized batches
    assert max(r["transition_max_diff"].values()) <= 1e-4, r["transition_max_diff"]
    assert r["task_metrics_equal"]
    assert r["residual_norm_diff"] <= 1e-5


if __name__ == "__main__":
    worker()
