"""The analysis commands of experiments/ that RESULTS.md and NOTES.md quote, on small synthetic records."""
import importlib.util
import pathlib

import numpy as np
import pytest

from findjax.sim import scene as L
from findjax.sim import rotations as rot
from findjax.sim.layouts import HANG_QUAT
from findjax.tasks import NAMES

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _unhang_file(tmp_path):
    """Three feasible unhangs, T = 6 steps: episode 0 set the mug down at (0.5, -0.04) and failed with the physics
    frozen from step 3; episode 1 succeeded at (0.38, 0.1); episode 2 failed before it set the mug down."""
    T, E = 6, 3
    rng = np.random.default_rng(0)
    z = rng.normal(size=(T, E, L.Z_SIZE)).astype(np.float32)  # everything moves every step ...
    z[3:, 0] = z[3, 0]  # ... except episode 0 from step 3 on
    idx = np.zeros((T, E), np.int32)
    idx[2:, 0] = 11
    idx[1:, 1] = 11
    z[2, 0, L.MUG_POS] = (0.51, -0.05, 0.05)
    z[1, 1, L.MUG_POS] = (0.37, 0.1, 0.05)
    z1 = np.zeros((E, L.Z_SIZE), np.float32)
    z1[:, L.MUG_QUAT] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0)  # on its side: tilt 90 deg
    z1[:, L.CUBE_A_POS] = (0.45, 0.0, 0.025)
    z1[:, L.CUBE_B_POS] = (0.45, 1.2, 0.025)  # flung 1.2 m
    z1[:, L.MUG_POS] = (0.45, 0.05, 0.045)
    path = tmp_path / "unhang.npz"
    np.savez(path, z=z, idx=idx, z1=z1, z0=z1, steps=np.full(E, T), feasible=np.ones(E, bool),
             success=np.asarray([False, True, False]), task=np.int32(NAMES.index("unhang_mug")))
    return path


def test_expert_task_explain_lines_and_spot_tally(tmp_path, capsys):
    et = _load("expert_task")
    capsys.readouterr()  # what importing MJX printed
    et.explain(str(_unhang_file(tmp_path)))
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("2 failed of 3 feasible")
    e0, e2 = out[1], out[2]
    assert e0.startswith("  episode 0: 6 steps, ended on waypoint 11, physics froze: True")
    assert "a cube ended 1.20 m" in e0 and "spot (0.5, -0.04)" in e0 and "0.050 m from the nearer cube" in e0
    assert "tilt 90 deg" in e0
    assert "physics froze: False" in e2 and "spot none" in e2
    assert out[3] == "  successes per put-down spot: (0.38, 0.1) 1/1, (0.5, -0.04) 0/1"


def test_loop_failures_explain_counts_twisted_mugs(capsys):
    lf = _load("loop_failures")
    capsys.readouterr()

    def quat_tilted(deg):  # the settled hang pose turned further about world x
        turn = rot.from_axis_angle(np.asarray([1.0, 0.0, 0.0]), np.radians(deg))
        return np.asarray(rot.mul(turn, np.asarray(HANG_QUAT)))

    n = 4
    z_pre = np.zeros((n, L.Z_SIZE), np.float32)
    z_end = np.zeros((n, L.Z_SIZE), np.float32)
    for i, d in enumerate((0.0, 40.0, 5.0, 40.0)):
        z_pre[i, L.MUG_QUAT] = quat_tilted(d)
    z_end[:3, L.FLAG["mug_on_tree"]] = 1.0
    r = {"task": np.asarray([7, 7, 7, 0]), "success": np.asarray([False, False, False, False]),
         "prev_task": np.asarray([-1, 7, 2, 7]), "z_pre": z_pre, "z_end": z_end}
    lf.explain_unhang(r)
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("failed unhangs: 3;")
    assert "after unhang_mug" in out[2] and "ended on the tree" in out[2]
    assert out[-2].startswith("  on the tree at the end: 3 of 3; started >= 15 deg from the settled tilt: 1")
    assert "within: 2" in out[-2]
    assert out[-1] == "  every unhang: 0 of 1 succeeded from >= 15 deg off the settled tilt, 0 of 2 from within"


def test_loop_failures_summary_line_counts_episodes_and_recoveries(capsys):
    """The summary's lines quoted in RESULTS.md: episodes, the mean of the per-task rates (tasks that occurred) and
    the recoveries; the recoveries by category and the episodes that knocked the mug over, where the record has
    them."""
    lf = _load("loop_failures")
    capsys.readouterr()
    # unhang 1 of 2, stack 2 of 2, cube into bowl 0 of 1: per-task mean (0.5 + 1 + 0) / 3; one recovery in 5
    r = {"task": np.asarray([7, 7, 2, 2, 0]), "success": np.asarray([True, False, True, True, False]),
         "prev_task": np.asarray([-1, 7, -1, 2, -1]), "intervention": np.asarray([False, False, False, True, False])}
    lf.summarize(r)
    last = capsys.readouterr().out.splitlines()[-1]
    assert last == "episodes 5, mean of the per-task rates 50.0%, scene recoveries after 1 (20.00%)"
    # with the recovery's category and the scenes: the category line, and the episode that knocked the mug over
    # (the first unhang: hanging at its start, lying on its side at its end; the others keep it upright)
    from findjax.sim import scene as L

    z = np.zeros((5, L.Z_SIZE), np.float32)
    z[:, L.MUG_QUAT] = (1.0, 0.0, 0.0, 0.0)
    z[:, L.MUG_POS] = (0.4, 0.1, 0.045)
    z_pre, z_end = z.copy(), z.copy()
    z_pre[0, L.MUG_POS] = (0.59, -0.02, 0.18)
    z_end[0, L.MUG_QUAT] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # 90 deg about x
    lf.summarize({**r, "category": np.asarray([-1, -1, -1, 2, -1]), "z_pre": z_pre, "z_end": z_end})
    out = capsys.readouterr().out.splitlines()
    assert out[-2] == "  object outside reachable workspace: 1 (20.00%); after stack 1"
    assert out[-1] == "episodes that left the mug neither upright nor hanging: 1 (unhang_mug 1)"


def test_residual_probe_problem_base_expert_and_waypoints():
    """experiments/residual_probe.py's problem (experiments/NOTES.md): the biased base succeeds on
    part of the episodes, the unbiased command on nearly all; ``approach`` adds a waypoint 6 cm above the
    object, which the hand must reach before the grasp (longer episodes, the same kind of outcome); ``obs_base``
    appends the base's command to the observation."""
    import jax
    import jax.numpy as jnp

    probe = _load("residual_probe")
    n, T = 256, 100

    def rates(approach):
        space, new_episode, base_action, expert_action, obs, step = probe.make_probe(
            0.012, approach, True, gain=0.15, t_max=T)
        assert space.dim == 3 and obs(new_episode(jax.random.PRNGKey(0))).shape == (9,)

        @jax.jit
        def rollout(key, expert):
            eps = jax.vmap(new_episode)(jax.random.split(key, n))

            def body(c, k):
                eps, alive, succ, length = c
                act = jnp.where(expert, jax.vmap(expert_action)(eps, jax.random.split(k, n)),
                                jax.vmap(base_action)(eps))
                nxt, r, d = jax.vmap(step)(eps, act, jax.random.split(jax.random.fold_in(k, 1), n))
                eps = jax.tree.map(lambda x, y: jnp.where(alive.reshape(alive.shape + (1,) * (x.ndim - 1)), y, x),
                                   eps, nxt)
                return (eps, alive & ~d, succ + alive * r, length + alive), None

            init = (eps, jnp.ones(n, bool), jnp.zeros(n), jnp.zeros(n))
            (_, alive, succ, length), _ = jax.lax.scan(body, init, jax.random.split(key, T))
            return jnp.mean(succ), jnp.mean(length), jnp.mean(alive)

        return [[float(x) for x in rollout(jax.random.PRNGKey(1), e)] for e in (False, True)]

    (base, base_len, _), (expert, expert_len, _) = rates(False)
    (base2, base2_len, unfinished), _ = rates(True)
    assert 0.25 < base < 0.75 and 0.25 < base2 < 0.75, (base, base2)
    assert expert > 0.8 and expert > base + 0.2, (expert, base)
    assert base2_len > base_len + 5 and unfinished == 0.0, (base_len, base2_len, unfinished)
    variants = probe.parse_variants("a:actor_lr=1e-5,bc_weight=1;b")
    assert variants == [("a", {"actor_lr": 1e-5, "bc_weight": 1.0}), ("b", {})]


def test_reset_free_arguments_are_checked_before_anything_runs(capsys):
    import pytest

    rf = _load("reset_free")
    for argv, flag in ((["--workspaces", "4,2,1"], "--workspaces"), (["--workspaces", "four"], "--workspaces"),
                       (["--time-budget", "0"], "--time-budget"), (["--time-budget", "nan"], "--time-budget"),
                       (["--policy", "expert,oracle"], "--policy"), (["--sampler", "greedy"], "--sampler"),
                       (["--min-per-task", "-1"], "--min-per-task")):
        with pytest.raises(SystemExit) as e:
            rf.main(argv)
        assert e.value.code == 2
        assert flag in capsys.readouterr().err, argv


def test_reset_free_pool_hand_worked():
    """Two runs pooled: task 0 has 3/4 and 1/4 -> 4/8; every other task 1 of 2; interventions 1 + 2 of 20 episodes."""
    import pytest

    rf = _load("reset_free")

    def run(first, episodes_first, cats):
        per = {name: {"episodes": 2, "success": 0.5} for name in NAMES}
        per[NAMES[0]] = {"episodes": episodes_first, "success": first}
        return {"in_loop_success": per, "autonomy": {"by_category": cats}}

    pooled = rf.pool([run(0.75, 4, [1, 0, 0, 0]), run(0.25, 4, [0, 0, 1, 1])])
    assert pooled["episodes"] == 8 + 2 * 7 * 2 and pooled["interventions"] == 3
    assert pooled["per_task"][NAMES[0]] == {"episodes": 8, "success": 0.5, "stderr": pytest.approx(np.sqrt(0.25 / 8))}
    assert pooled["mean_over_tasks"] == pytest.approx(0.5)
    assert pooled["mean_stderr"] == pytest.approx(np.sqrt(0.25 / 8 + 7 * 0.25 / 4) / 8)
    assert pooled["intervention_ratio"] == pytest.approx(3 / 36) and pooled["by_category"] == [1, 0, 1, 1]
    empty = run(0.5, 4, [0, 0, 0, 0])
    empty["in_loop_success"][NAMES[3]] = {"episodes": 0, "success": None}
    with pytest.raises(ValueError, match=NAMES[3]):
        rf.pool([empty])


def test_loop_failures_trace_explainers(capsys):
    """``--trace``'s readers: the waypoint timeline (index:steps, ``*`` at ``max_wp_steps``), the hang that knocked
    the mug over (the step and waypoint where the mug first moved 5 mm, the site in the mug's frame), and the
    failed unhang's waypoints. One workspace, 70 steps: a hang on steps 0-9, an unhang on steps 10-69."""
    lf = _load("loop_failures")
    capsys.readouterr()
    assert lf._timeline(np.asarray([0, 0, 1, 2, 2, 2])) == "0:2 1:1 2:3"
    assert lf._timeline(np.r_[np.zeros(60, int), [1]]) == "0:60* 1:1"
    T = 70
    z = np.zeros((T, 1, L.Z_SIZE), np.float32)
    z[:, 0, L.MUG_QUAT] = (1.0, 0.0, 0.0, 0.0)
    z[:, 0, L.MUG_POS] = (0.4, 0.0, 0.045)
    z[:10, 0, L.EE_POS] = (0.39, 0.0, 0.1)  # the site 1 cm behind the mug's centre along x (the mug frame's x)
    z[6:10, 0, L.MUG_POS] = (0.41, 0.0, 0.045)  # pushed 1 cm along +x from step 6
    z[6:10, 0, L.MUG_QUAT] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # and on its side
    wp = np.zeros((T, 1), np.int32)
    wp[4:10] = 2
    wp[20:] = 5
    z_end = z[[9, 69], 0]
    r = {"task": np.asarray([NAMES.index("hang_mug"), NAMES.index("unhang_mug")]),
         "success": np.asarray([False, False]), "prev_task": np.asarray([-1, 6]), "workspace": np.asarray([0, 0]),
         "step": np.asarray([9, 69]), "length": np.asarray([10, 60]), "z_pre": z[[0, 10], 0], "z_end": z_end,
         "trace_z": z, "trace_action": np.zeros((T, 1, 8), np.float32), "trace_wp": wp,
         # the hand turned 60 deg about z from its identity: its y (the closing axis) 30 deg off the mug's x
         "trace_hand_quat": np.tile(np.asarray(rot.yaw(np.radians(-60.0)), np.float32), (T, 1, 1))}
    lf.explain_hang(r)
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "failed hangs: 1"
    assert out[1] == ("  episode 0: after a fresh layout, mug at (400, 0, 45) mm; fingers 30 deg off the grasp as the "
                      "final descent began; waypoints 0:4 2:6")
    assert out[2] == "hangs that left the mug neither upright nor hanging: 1"
    assert "mug moved 5 mm at episode step 6, waypoint 2" in out[3]
    assert out[4].startswith("    step   0 wp  0: site - mug ( -10.0,    0.0,   55.0) mm")
    assert "fingers 30.0 deg off" in out[4]
    lf.explain_unhang_trace(r)
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "failed unhangs, step by step: 1"
    assert out[1].endswith("waypoints 0:10 5:50")


def test_loop_failures_explains_unstable_and_unreachable_recoveries(capsys):
    """The recoveries' reader of ``--trace``: the step from which an unstable workspace's scene stopped changing,
    and the step at which an object left the reachable box. One workspace, two episodes of 5 steps."""
    lf = _load("loop_failures")
    capsys.readouterr()
    T = 10
    rng = np.random.default_rng(1)
    z = np.zeros((T, 1, L.Z_SIZE), np.float32)
    z[:, 0, L.CUBE_A_QUAT] = z[:, 0, L.CUBE_B_QUAT] = z[:, 0, L.MUG_QUAT] = (1.0, 0.0, 0.0, 0.0)
    z[:, 0, L.CUBE_A_POS] = (0.4, 0.0, 0.025)
    z[:, 0, L.CUBE_B_POS] = (0.45, 0.05, 0.025)
    z[:, 0, L.MUG_POS] = (0.4, 0.1, 0.045)
    z[:3, 0, L.EE_POS] = rng.uniform(0.3, 0.4, (3, 3))  # the first episode moves for 3 steps, then is frozen
    z[3:5, 0] = z[2, 0]
    z[5:, 0, L.EE_POS] = (0.4, 0.0, 0.2)
    z[8:, 0, L.CUBE_B_POS] = (0.45, 0.5, 0.025)  # the second: cube b thrown past y = 0.42 at its step 3
    wp = np.asarray([0, 1, 1, 1, 1, 0, 0, 3, 3, 3], np.int32)[:, None]
    r = {"task": np.asarray([0, 2]), "success": np.asarray([False, False]), "prev_task": np.asarray([-1, 0]),
         "workspace": np.asarray([0, 0]), "step": np.asarray([4, 9]), "length": np.asarray([5, 5]),
         "intervention": np.asarray([True, True]), "category": np.asarray([3, 2]),
         "trace_z": z, "trace_action": np.zeros((T, 1, 8), np.float32), "trace_wp": wp}
    lf.explain_recoveries(r)
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "recoveries for an object out of reach or unstable physics, step by step: 2"
    assert out[1] == "  episode 0: cube_into_bowl after a fresh layout, unstable physics (simulation only); waypoints 0:1 1:4"
    assert out[2].startswith("    frozen from episode step 2 (waypoint 1)")
    assert out[6] == "  episode 1: stack after cube_into_bowl, object outside reachable workspace; waypoints 0:2 3:3"
    assert out[7].startswith("    cube b left the box at episode step 3 (waypoint 3)")
    assert "at (450, 500, 25) mm moving 450 mm per step" in out[7]


def test_residual_ceiling_checks_its_imperfection_arguments_before_building_anything(capsys):
    mod = _load("residual_ceiling")
    for argv, msg in ((["--bias-m", "0.01,0.02"], "1 or 8 values"), (["--jitter-m", "a"], "numbers expected"),
                      (["--bias-m", "-0.01"], "1 or 8 values >= 0"), (["--rows", "base,nonsense"], "unknown row"),
                      # a comma and a space belong to a row's name: only the last one is unknown
                      (["--rows", "base,offset cancelled, no early release,nonsense"], "unknown row(s) ['nonsense']"),
                      (["--bounded", "0.1"], "rs:gs pairs"), (["--bounded", "0.1:1,0:20"], "rs must be in (0, 1]"),
                      (["--bounded", "0.2:inf"], "gs finite")):
        try:
            mod.main(argv)
        except SystemExit as e:
            assert e.code == 2
        else:
            raise AssertionError(f"{argv} was accepted")
        assert msg in capsys.readouterr().err


def test_residual_regression_scores_and_inputs():
    """The per-task-mean baseline and R^2 by hand; the ``actor+rel`` inputs are the base action's position minus the
    gripper's and each object's, appended to the actor's own inputs."""
    import jax
    import jax.numpy as jnp

    from findjax.rl.redq import make_learner
    from findjax.train.encoding import learner_encoder
    from findjax.train.run import resolve_run

    mod = _load("residual_regression")
    tgt = np.zeros((4, 8), np.float32)
    tgt[:, 0] = [1.0, 3.0, -1.0, 1.0]
    train = {"task": np.asarray([0, 0, 1, 1]), "target": tgt}  # task means on x: 2 and 0
    test = {"task": np.asarray([0, 1]), "target": tgt[[0, 2]]}  # x: 1 (task 0), -1 (task 1); mean 0, SS = 2
    # predictions 2 and 0: squared errors 1 + 1 = 2 against a total sum of squares of 2 -> R^2 = 0
    assert abs(mod.per_task_mean_r2(train, test)) < 1e-6
    exact = {"task": np.asarray([0, 1]), "target": np.zeros((2, 8), np.float32)}
    exact["target"][:, 0] = [2.0, 0.0]  # exactly the task means: R^2 = 1
    assert abs(mod.per_task_mean_r2(train, exact) - 1.0) < 1e-6
    exact["target"][:, 0] = [0.0, 2.0]  # the means swapped: errors 2 + 2 squared = 8 against SS 2 -> R^2 = -3
    assert abs(mod.per_task_mean_r2(train, exact) + 3.0) < 1e-6
    lcfg = resolve_run("cpu").train.learner
    learner = make_learner(lcfg, encoder=learner_encoder(lcfg))
    lang_p = learner.init(jax.random.PRNGKey(0)).params.lang
    rng = np.random.default_rng(0)
    z = jnp.asarray(rng.uniform(0, 0.5, (3, L.Z_SIZE)), jnp.float32)
    a_base = jnp.asarray(rng.uniform(0, 0.5, (3, 8)), jnp.float32)
    task = jnp.asarray([0, 3, 7])
    dim0, plain = mod.make_inputs(learner, "actor")
    dim1, rel = mod.make_inputs(learner, "actor+rel")
    x0, x1 = np.asarray(plain(lang_p, z, a_base, task)), np.asarray(rel(lang_p, z, a_base, task))
    assert x0.shape == (3, dim0) and x1.shape == (3, dim1) and dim1 == dim0 + 12
    np.testing.assert_array_equal(x1[:, :dim0], x0)
    p = np.asarray(a_base)[:, :3]
    zz = np.asarray(z)
    want = np.concatenate([p - zz[:, L.EE_POS], p - zz[:, L.CUBE_A_POS], p - zz[:, L.CUBE_B_POS],
                           p - zz[:, L.MUG_POS]], -1)
    np.testing.assert_allclose(x1[:, dim0:], want, atol=1e-6)
    init, mean_u = mod.make_actor(learner, dim1)
    u = np.asarray(mean_u(init(jax.random.PRNGKey(1)), jnp.asarray(x1)))
    np.testing.assert_array_equal(u, 0.0)  # the mean head starts at zero, as the learner's actor does
    fit, predict, opt_init = mod.make_fit(rel, mean_u, lr=1e-2, batch=3, steps=200)
    rows = {"z": z, "a_base": a_base, "task": task,
            "target": jnp.zeros((3, 8)).at[:, 0].set(jnp.asarray([0.3, -0.2, 0.1]))}
    ap = init(jax.random.PRNGKey(1))
    ap, _, losses = fit(jax.random.PRNGKey(2), ap, opt_init(ap), lang_p, rows)
    assert float(losses[-1]) < 0.1 * float(losses[0])
    s = mod.score(predict, ap, lang_p, {k: np.asarray(v) for k, v in rows.items()})
    assert s["r2_pos"] > 0.9 and s["mse"] < s["zero_mse"]


def test_paired_eval_tables_by_hand():
    """experiments/paired_eval.py (RESULTS.md's across-seed intervals): hand-worked means and t intervals."""
    mod = _load("paired_eval")
    m, h = mod.mean_ci95([0.6, 0.8])  # sd 0.1414, standard error 0.1, t(1) = 12.706
    assert m == pytest.approx(0.7) and h == pytest.approx(1.2706, rel=1e-4)
    assert np.isnan(mod.mean_ci95([0.5])[1])
    recs = [{"variant": "full", "seed_index": s, "online_steps": 0, "mean_success": v} for s, v in ((1, 0.8), (0, 0.6))]
    assert mod.evals_table(recs)[-1] == "| full | 0 | 0.600, 0.800 | 0.700 | +- 1.271 |"
    mem = lambda vals: [{"variant": "full", "seed_index": s, "mean_success": v} for s, v in enumerate(vals)]  # noqa: E731
    a, b = {"checkpoint_chunk": 7, "members": mem([0.7, 0.8])}, {"checkpoint_chunk": 7, "members": mem([0.5, 0.7])}
    # differences +20 and +10 points: mean 15, sd 7.071, standard error 5 -> +- 63.5
    assert mod.paired_table(a, b)[-1] == "| full | mean, 95 % interval | 0.750 +- 0.635 | 0.600 +- 1.271 | +15.0 +- 63.5 |"
    with pytest.raises(ValueError, match="different checkpoints"):
        mod.paired_table(a, {**b, "checkpoint_chunk": 6})
    with pytest.raises(ValueError, match="same seeds"):
        mod.paired_table(a, {**b, "members": mem([0.5])})


def test_loop_failures_scene_features_split_success(capsys):
    """explain_scenes: per task, the success with and without each start-scene feature; here four cube-into-bowl
    episodes, two starting with the gripper closed (both failed), two open (one succeeded), every cube inside the
    fresh layouts' region and far from the other cube and the mug."""
    lf = _load("loop_failures")
    capsys.readouterr()
    n = 4
    z = np.zeros((n, L.Z_SIZE), np.float32)
    z[:, L.CUBE_A_POS] = (0.40, 0.0, 0.025)
    z[:, L.CUBE_B_POS] = (0.50, 0.10, 0.025)
    z[:, L.MUG_POS] = (0.60, -0.30, 0.045)
    for q in (L.CUBE_A_QUAT, L.CUBE_B_QUAT, L.MUG_QUAT):
        z[:, q] = (1.0, 0.0, 0.0, 0.0)
    z[:, [L.FLAG["a_on_table"], L.FLAG["b_on_table"]]] = 1.0
    z[:, L.GRIPPER_OPENING] = (0.0, 0.02, 0.08, 0.08)
    r = {"task": np.zeros(n, np.int64), "success": np.asarray([False, False, True, False]), "z_pre": z}
    feats = lf.scene_features(r)
    np.testing.assert_array_equal(feats[0]["gripper not open at the start (< 70 mm)"], [True, True, False, False])
    assert not feats[0]["cube on the table outside the fresh region"].any()
    assert not feats[0]["cube within 85 mm of the other (xy)"].any()  # 141 mm apart
    lf.explain_scenes(r)
    out = capsys.readouterr().out.splitlines()
    assert out[1] == "  cube_into_bowl: 25.0% (4)"
    assert "    gripper not open at the start (< 70 mm): 0% (2) | 50% (2)" in out
    assert out[-1] == "    none of these: 50% (2)"


def test_loop_failures_replay_table_and_pooled_files(tmp_path, capsys):
    """explain_replay: per task, the in-loop success beside the replays' over the episodes replayed (-1: not
    replayed); load pools several files, numbering the second file's workspaces after the first's."""
    lf = _load("loop_failures")
    capsys.readouterr()
    r = {"task": np.asarray([0, 0, 0, 4]), "success": np.asarray([True, False, False, True]),
         "replay_base": np.asarray([1, 1, -1, 0], np.int8), "replay_expert": np.asarray([1, 1, 1, 1], np.int8)}
    lf.explain_replay(r)
    out = capsys.readouterr().out.splitlines()
    assert out[1] == "  cube_into_bowl: 50.0% | 100.0% | 100.0% (2)"
    assert out[2] == "  open_drawer: 100.0% | 0.0% | 100.0% (1)"
    assert out[3] == "  mean over tasks: 75.0% | 50.0% | 100.0%"
    paths = []
    for i, ws in enumerate(([0, 1, 1], [0, 2])):
        p = tmp_path / f"r{i}.npz"
        np.savez(p, workspace=np.asarray(ws), task=np.arange(len(ws)), trace_z=np.zeros((2, 3)))
        paths.append(str(p))
    pooled = lf.load(paths)
    np.testing.assert_array_equal(pooled["workspace"], [0, 1, 1, 2, 4])
    np.testing.assert_array_equal(pooled["task"], [0, 1, 2, 0, 1])
    assert "trace_z" not in pooled


def test_paired_eval_study_variants_and_loop_by_hand():
    """paired_eval.py --final / --metrics (RESULTS.md's study tables): variants paired by seed against the first,
    per-task means, and the loop's ranges, on hand-worked numbers."""
    mod = _load("paired_eval")

    def mem(v, seed, mean, a, b):
        return {"variant": v, "seed_index": seed, "mean_success": mean, "success": {"t0": a, "t1": b}}

    final = {"members": [mem("full", 0, 0.5, 0.4, 0.6), mem("full", 1, 0.7, 0.6, 0.8),
                         mem("other", 1, 0.8, 0.7, 0.9), mem("other", 0, 0.7, 0.5, 0.9)]}
    out = mod.variants_table(final)
    # differences +20 and +10 points: mean +15, t(1) 12.706 x std 7.071 / sqrt 2 = 63.5
    assert out[3] == "| other | 0.750 +- 0.635 | +15.0 +- 63.5 | 0.700, 0.800 |"
    assert out[2].startswith("| full | 0.600 +- 1.271 | +0.0 +- 0.0 |")
    assert out[-1] == "| other | 0.60 | 0.90 |" and out[-2] == "| full | 0.50 | 0.70 |"
    with pytest.raises(ValueError, match="same seeds"):
        mod.variants_table({"members": final["members"][:3]})
    recs = [{"member": 0, "variant": "full", "episodes": 5, "interventions/a": 9, "gate_open": 0.1},
            {"member": 0, "variant": "full", "episodes": 10, "interventions/a": 1, "interventions/b": 1,
             "gate_open": 0.5},
            {"member": 1, "variant": "full", "episodes": 20, "interventions/a": 1, "gate_open": 0.7}]
    assert mod.loop_table(recs)[2] == "| full | 10-20 | 5.0-20.0 % | 0.50-0.70 |"


def test_sac_baseline_arguments_are_checked_before_anything_runs(capsys):
    """experiments/sac_baseline.py refuses bad arguments by name before brax or the simulator start."""
    mod = _load("sac_baseline")
    for argv, name in ((["--task", "fly"], "--task"), (["--num-envs", "0"], "--num-envs"),
                       (["--episode-length", "0"], "--episode-length"), (["--hidden", "256,x"], "--hidden"),
                       (["--timesteps", "100", "--min-replay", "100"], "--min-replay"),
                       (["--time-budget", "0"], "--time-budget")):
        with pytest.raises(SystemExit):
            mod.parse(argv)
        assert name in capsys.readouterr().err, argv
    a = mod.parse(["--task", "stack", "--hidden", "64,64", "--dense"])
    assert a.task == "stack" and a.hidden == (64, 64) and a.dense and a.time_budget == float("inf")


def test_compile_log_summary_sums_per_file_and_lists_the_longest(tmp_path, capsys):
    """scripts/compile_log_summary.py (the README's account of where the suite's time goes) on hand-made logs of
    two workers: per-file sums of tracing / lowering / compiling, the total, the compilations over --min-s."""
    spec = importlib.util.spec_from_file_location("cls", ROOT / "scripts" / "compile_log_summary.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    a = "tests/test_a.py::t1"
    (tmp_path / "gw0.tsv").write_text(
        f"1.0\t{a}\tFinished tracing chunk for jit in 2.5 sec\n"
        f"2.0\t{a}\tFinished jaxpr to MLIR module conversion jit(chunk) in 1.0 sec\n"
        f"3.0\t{a}\tFinished XLA compilation of jit(chunk) in 40.0 sec\n"
        f"4.0\t{a}\tCompiling jit(chunk) with global shapes and types (...)\n"  # not a timing: ignored
        "bad line\n")
    (tmp_path / "gw1.tsv").write_text("5.0\ttests/test_b.py::t2\tFinished XLA compilation of jit(step) in 3.5 sec\n")
    assert mod.main([str(tmp_path), "--top", "2", "--min-s", "5"]) == 0
    out = capsys.readouterr().out.splitlines()
    row = {ln.split()[0]: [float(x) for x in ln.split()[1:]] for ln in out[1:4]}
    assert row["tests/test_a.py"] == [2.5, 1.0, 40.0, 43.5] and row["tests/test_b.py"] == [0.0, 0.0, 3.5, 3.5]
    assert row["total"] == [2.5, 1.0, 43.5, 47.0]
    assert out[5].startswith("1 XLA compilations of >= 5 s (40.0 s)")
    assert "jit(chunk)" in out[6] and "gw0" in out[6] and "jit(step)" in out[7]
    with pytest.raises(SystemExit, match="no .tsv files"):
        mod.main([str(tmp_path / "empty")])


def test_profile_sim_attributes_warp_kernels_to_their_module():
    """benchmarks/profile_sim.py --impl warp (BENCHMARKS.md's Warp profile): a MuJoCo Warp kernel's CUDA name,
    as the GPU trace reports it, goes to the stage of the module that defines the function it was built from
    (read from the vendored sources, no warp import); XLA's own kernels and copies go to none."""
    spec = importlib.util.spec_from_file_location("profile_sim", ROOT / "benchmarks" / "profile_sim.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    modules = mod.warp_kernel_modules()
    assert modules["efc_contact_jac_dense"] == "constraint" and modules["crb_accumulate"] == "smooth"
    want = {  # names from benchmarks/results/profile_sim_warp_h100.json
        "ccd_kernel_builder__locals__ccd_kernel_e62c85eb_cuda_kernel_forward": "collision",
        "_nxn_broadphase__locals__kernel_0fbdb685_cuda_kernel_forward": "collision",
        "_efc_contact_jac_dense__locals__kernel_4179614b_cuda_kernel_forward": "constraint rows",
        "_update_gradient_JTDAJ_dense_tiled__locals__kernel_425eff6a_cuda_kernel_forward": "constraint solve",
        "_crb_accumulate_073a11b8_cuda_kernel_forward": "kinematics, mass matrix, rne",
        "_gravity_force_7c63ac28_cuda_kernel_forward": "velocity (rne, passive)",
        "_implicit_free_body_8223d975_cuda_kernel_forward": "actuation, acceleration, integrate",
        "memset32": None,
        "loop_select_fusion_2": None,
    }
    assert {k: mod.warp_stage(k, modules) for k in want} == want
