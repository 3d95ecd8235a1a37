"""The persistent loop's recovery paths and switches, wired: scenes built to trigger each scene recovery (Table-1
category), and each LoopParams switch shown to act in the loop at its rate (eps and the curriculum on the sampled
task frequencies against the curriculum's formula, the judge's and the feasibility's noise). One jitted init and
step of 4 workspaces serve every test (conftest.py's ``loop_program``).

Rates are checked with a two-sided bound of Z standard deviations of the count's (Poisson-)binomial law, each
also shown to reject the value the count would have were the switch not wired (the default's)."""
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.agent import curriculum as C
from findjax.agent import feasibility as F
from findjax.agent.loop import LoopParams, _object_involvement, _unreachable
from findjax.sim import scene as L
from findjax.tasks import NUM_TASKS

Z = 4.5  # a correct loop fails one bound with probability < 7e-6 (normal approximation)


def within(count, mean, var, what):
    sd = math.sqrt(max(var, 1e-12))
    assert abs(count - mean) <= Z * sd + 0.5, f"{what}: {count} observed, {mean:.1f} +- {sd:.1f} expected"


def rejects(count, mean, var):
    return abs(count - mean) > Z * math.sqrt(max(var, 1e-12)) + 0.5


# ----------------------------------------------------------------------------- recovery
# object qpos (the layout, qpos[9:]): drawer, cube a (pos, quat), cube b (pos, quat), mug (pos, quat); a plain
# scene: drawer closed, both cubes flat on the table apart, the mug upright on the table, every object serving a task
PLAIN = np.array([0.0, 0.36, -0.06, 0.025, 1, 0, 0, 0, 0.50, -0.04, 0.025, 1, 0, 0, 0, 0.42, 0.08, 0.045, 1, 0, 0, 0],
                 np.float32)


def built_state(loop_program, sim, layouts, stale, qvel=None):
    """A loop state of the given object layouts [W, 22], stale counters [W, 3] and optional joint velocities, every
    workspace on task -1 (so its episode ends on the next step and the recovery checks read the scene)."""
    st = loop_program.init(jax.random.PRNGKey(3), LoopParams(), C.init(1))
    s = sim.init(jnp.asarray(layouts))
    if qvel is not None:
        s = s._replace(data=s.data.replace(qvel=jnp.asarray(qvel, s.data.qvel.dtype)))
    W = loop_program.W
    return st._replace(sim=s, z_pre=sim.scene_state(s), task=jnp.full((W,), -1, jnp.int32),
                       ep_t=jnp.zeros((W,), jnp.int32), stale=jnp.asarray(stale, jnp.int32))


def test_each_recovery_path_fires_with_its_category(loop_program, sim):
    """Workspace 0: cube a off the reachable box (category 2); 1: cube b thrown at 300 m/s, the physics flagged
    unstable (3); 2: the mug on its side, part of no task for the 5th episode running (0, unfavourable pose);
    3: the plain scene with every stale counter at 4: each object serves a task, so the counters reset and nothing
    recovers. The counters, the fresh layouts and the cleared instability follow."""
    lay = np.tile(PLAIN, (4, 1))
    lay[0, 1:4] = [0.45, -0.47, 0.025]  # y outside the reachable box (|y| <= 0.42)
    lay[2, 15:22] = [0.42, 0.08, 0.04, math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0]  # about x: on its side
    stale = [[0, 0, 0], [0, 0, 0], [0, 0, 4], [4, 4, 4]]
    s0 = sim.init(jnp.asarray(lay))
    qvel = np.asarray(s0.data.qvel).copy()
    qvel[1, 16:19] = [0.0, 0.0, 300.0]  # cube b's linear velocity (drawer 1 + cube a 6 dofs after the arm's 9)
    st = built_state(loop_program, sim, lay, stale, qvel)
    z0 = np.asarray(st.z_pre)
    assert z0[0, L.A_REACHABLE] < 0.5 and z0[2, L.MUG_UPRIGHT] < 0.5 and z0[3, L.MUG_UPRIGHT] > 0.5
    assert np.asarray(_object_involvement(jnp.asarray(z0[3]))).all()

    new, ev, (z, a_base, a, z_post) = loop_program.step(st, jax.random.PRNGKey(4), LoopParams())
    ev, new = jax.device_get((ev, new))
    assert ev.ended.all() and not ev.success.any()
    assert ev.category.tolist() == [2, 3, 0, -1], ev.category
    assert ev.intervention.tolist() == [True, True, True, False]
    onehot = np.zeros((4, 4), np.int32)
    onehot[[0, 1, 2], [2, 3, 0]] = 1
    np.testing.assert_array_equal(new.interventions, onehot)
    np.testing.assert_array_equal(new.stale, 0)  # recovered: reset; workspace 3: every object served a task
    assert not new.sim.unstable.any()  # the re-laid-out workspace is stable again
    zn = new.z_pre
    assert zn[0, L.A_REACHABLE] > 0.5 and zn[2, L.MUG_UPRIGHT] + zn[2, L.MUG_ON_TREE] > 0.5  # fresh layouts
    # without recovery the objects stay where the episode left them; only the arm went home
    np.testing.assert_allclose(zn[3, :L.DRAWER_OPENING + 1], np.asarray(z_post)[3, :L.DRAWER_OPENING + 1], atol=1e-5)
    assert (new.task >= 0).all() and new.episodes.tolist() == [1, 1, 1, 1]


def test_stale_counts_up_only_while_an_object_serves_no_task(loop_program, sim):
    """The mug on its side with its counter at 3: one more episode (4) does not recover, the next (5) does."""
    lay = np.tile(PLAIN, (4, 1))
    lay[:, 15:22] = [0.42, 0.08, 0.04, math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0]
    st = built_state(loop_program, sim, lay, [[0, 0, 3]] * 4)
    new, ev, _ = loop_program.step(st, jax.random.PRNGKey(5), LoopParams())
    assert not np.asarray(ev.intervention).any()
    np.testing.assert_array_equal(np.asarray(new.stale), [[0, 0, 4]] * 4)
    new = new._replace(task=jnp.full((4,), -1, jnp.int32))  # end the next episode at once, on the same scene
    new2, ev2, _ = loop_program.step(new, jax.random.PRNGKey(6), LoopParams())
    assert np.asarray(ev2.intervention).all() and np.asarray(ev2.category).tolist() == [0] * 4


@pytest.fixture(scope="module")
def untasked_run(loop_program):
    """100 steps with every feasible task marked infeasible (false-infeasible rate 1) and a judge that calls a
    failure a success 30 % of the time: every episode is untasked, ends after one step and is recovered."""
    lp = LoopParams(feas_fi=jnp.float32(1.0), judge_fp=jnp.float32(0.3))
    return loop_program.run(jax.random.PRNGKey(7), lp, steps=100)


def test_no_feasible_task_recovers_every_episode(untasked_run):
    st, ev, z_post, task, z_pre = untasked_run
    assert (ev.task == -1).all() and ev.ended.all() and ev.intervention.all()
    # no feasible task and no other cause: objects difficult to separate (1); a cause found ranks first: the
    # fresh layout's physics unstable in its first step (3, seen in 1 of these 400 steps), an object outside the
    # reachable box after the step (2)
    cat = ev.category
    unreach = np.asarray(_unreachable(jnp.asarray(z_post))).any(-1)
    assert set(np.unique(cat).tolist()) <= {1, 2, 3}
    assert (cat[unreach & (cat != 3)] == 2).all() and (cat[~unreach & (cat != 3)] == 1).all()
    assert (cat == 1).mean() > 0.9
    np.testing.assert_array_equal(np.asarray(st.interventions), np.stack([(cat == k).sum(0) for k in range(4)], -1))
    assert np.asarray(st.interventions).sum() == ev.intervention.sum() == 400
    assert int(np.asarray(st.curriculum.total).sum()) == 0  # untasked episodes are no attempts
    assert not ev.success.any()


def test_judge_false_positive_rate_in_the_loop(untasked_run):
    st, ev, *_ = untasked_run
    n, k = ev.ended.sum(), (ev.reward > 0.5).sum()
    within(k, 0.3 * n, 0.3 * 0.7 * n, "false positives")
    assert rejects(k, 0.0, 0.25 * n)  # not the default (no noise): a test with power


def test_judge_noise_rates_on_judged_episodes(loop_program, sim):
    """Open-drawer episodes at their time limit: in workspaces 0-1 the drawer was opened (a success), in 2-3 it
    stayed closed (a failure). 100 steps from that state, each a fresh draw of the judge's noise: successes
    reported as failures at judge_fn = 0.5, failures as successes at judge_fp = 0.2; the curriculum records the
    judged verdicts."""
    from findjax.tasks import NAMES, TIME_LIMIT

    task = NAMES.index("open_drawer")
    closed, opened = PLAIN.copy(), PLAIN.copy()
    opened[0] = 0.15
    st = built_state(loop_program, sim, np.stack([opened, opened, closed, closed]), np.zeros((4, 3)))
    z_closed = sim.scene_state(sim.init(jnp.asarray(np.tile(closed, (4, 1)))))
    st = st._replace(z_pre=z_closed, task=jnp.full((4,), task, jnp.int32),
                     ep_t=jnp.full((4,), TIME_LIMIT[task] - 1, jnp.int32))
    lp = LoopParams(judge_fp=jnp.float32(0.2), judge_fn=jnp.float32(0.5))
    succ, rew = [], []
    for i in range(100):
        new, ev, _ = loop_program.step(st, jax.random.PRNGKey(100 + i), lp)
        ev, total, outcomes = jax.device_get((ev, new.curriculum.total, new.curriculum.outcomes))
        assert ev.ended.all() and total[0, task] == 4 and total.sum() == 4
        np.testing.assert_array_equal(outcomes[0, task, :4], ev.reward > 0.5)  # workspace order
        succ.append(ev.success), rew.append(ev.reward > 0.5)
    succ, rew = np.stack(succ), np.stack(rew)
    assert succ[:, :2].all() and not succ[:, 2:].any()
    n = 200
    k_fn, k_fp = int((~rew[:, :2]).sum()), int(rew[:, 2:].sum())
    within(k_fn, 0.5 * n, 0.25 * n, "false negatives")
    within(k_fp, 0.2 * n, 0.16 * n, "false positives")
    assert rejects(k_fn, 0.0, 0.25 * n) and rejects(k_fp, 0.0, 0.16 * n)  # the default (no noise) gives 0


# ----------------------------------------------------------------------------- task sampling
SOLVED = np.array([1, 1, 1, 1, 0, 0, 0, 0], bool)  # tasks 0-3 always solved, 4-7 never (full windows)


def history(solved=SOLVED[None], window=C.DEFAULT_WINDOW):
    """Full windows, one per row of ``solved`` [S, 8] (a scope): task t always solved where ``solved[s, t]``, else
    never."""
    solved = np.asarray(solved, bool)
    S = len(solved)
    out = np.broadcast_to(solved[:, :, None], (S, NUM_TASKS, window)).copy()
    n = jnp.full((S, NUM_TASKS), window, jnp.int32)
    return C.CurriculumState(jnp.asarray(out), n, jnp.zeros((S, NUM_TASKS), jnp.int32), n)


def task_law(feasible, p, eps, use_curriculum, ff, fi):
    """[9] the probability of task -1, 0, ..., 7 given the true feasibility [8], the curriculum's p [8] and the
    switches, by enumerating the noisy masks: w_i = max(eps, 1 - p_i) on the marked tasks (1 without the
    curriculum), normalised, uniform over the marked tasks if all weights are 0, -1 if none is marked."""
    out = np.zeros(NUM_TASKS + 1)
    w_all = np.maximum(eps, 1.0 - p) if use_curriculum else np.ones(NUM_TASKS)
    for bits in itertools.product((False, True), repeat=NUM_TASKS):
        marked = np.array(bits)
        pm = np.prod(np.where(feasible, np.where(marked, 1 - fi, fi), np.where(marked, ff, 1 - ff)))
        if pm == 0:
            continue
        if not marked.any():
            out[0] += pm
            continue
        w = np.where(marked, w_all, 0.0)
        w = w if w.sum() > 0 else marked.astype(float)
        out[1:] += pm * w / w.sum()
    return out


@pytest.fixture(scope="module")
def feasibility_fn():
    return jax.jit(F.feasibility)


def sampled_tasks(loop_program, feasibility_fn, params, calls=32, seed=0):
    """``calls`` x W tasks drawn by the loop's init from the solved/unsolved history on fresh layouts, with
    each draw's true feasibility."""
    tasks, feas = [], []
    curr = history()
    for i in range(calls):
        st = loop_program.init(jax.random.PRNGKey(1000 * seed + i), params, curr)
        tasks.append(st.task), feas.append(feasibility_fn(st.z_pre))
    return np.concatenate(jax.device_get(tasks)), np.concatenate(jax.device_get(feas))


SETTINGS = {  # name: (eps, use_curriculum, false feasible, false infeasible)
    "eps 0.05": (0.05, True, 0.0, 0.0),
    "eps 0.6": (0.6, True, 0.0, 0.0),
    "no curriculum": (0.05, False, 0.0, 0.0),
    "false feasible 0.5": (0.05, False, 0.5, 0.0),
    "false infeasible 0.5": (0.05, False, 0.0, 0.5),
}


@pytest.mark.parametrize("name", list(SETTINGS))
def test_task_sampling_follows_the_switches(loop_program, feasibility_fn, name):
    """Each outcome's count (task -1, 0..7; for the noise settings also: a truly infeasible task drawn) within Z
    sd of its expectation under the formula with this setting's switches; and some count outside the bound of
    the default switches (eps 0.05, curriculum on, no noise), unless this is that setting."""
    eps, use, ff, fi = SETTINGS[name]
    lp = LoopParams(eps=jnp.float32(eps), use_curriculum=jnp.bool_(use), feas_ff=jnp.float32(ff),
                    feas_fi=jnp.float32(fi))
    tasks, feas = sampled_tasks(loop_program, feasibility_fn, lp, seed=list(SETTINGS).index(name))
    p = SOLVED.astype(float)
    laws = np.stack([task_law(f, p, eps, use, ff, fi) for f in feas])  # [n, 9]
    default = np.stack([task_law(f, p, *SETTINGS["eps 0.05"]) for f in feas])
    hit = np.stack([tasks == t for t in range(-1, NUM_TASKS)], -1)  # [n, 9]
    # grouped outcomes: untasked, a solved task, an unsolved one, a truly infeasible one
    infeasible = np.concatenate([np.zeros((len(feas), 1), bool), ~feas], -1)
    groups = {"untasked": np.eye(9, dtype=bool)[0][None].repeat(len(feas), 0),
              "solved": np.broadcast_to(np.r_[False, SOLVED], hit.shape),
              "unsolved": np.broadcast_to(np.r_[False, ~SOLVED], hit.shape), "infeasible": infeasible}
    power = False
    for g, sel in {**{f"task {t}": np.eye(9, dtype=bool)[t + 1][None].repeat(len(feas), 0)
                      for t in range(-1, NUM_TASKS)}, **groups}.items():
        q = (laws * sel).sum(1)
        within(int((hit & sel).any(1).sum()), q.sum(), (q * (1 - q)).sum(), f"{name}: {g}")
        q0 = (default * sel).sum(1)
        power |= rejects(int((hit & sel).any(1).sum()), q0.sum(), (q0 * (1 - q0)).sum())
    assert power or name == "eps 0.05", f"{name}: the counts do not tell this setting from the default"


# ----------------------------------------------------------------------------- one history per workspace


def test_per_workspace_history_keeps_each_workspaces_own_window(loop_program, loop_program_per_workspace):
    """The loop with ``per_workspace_history``, every episode cut at its time limit for 40 steps (each step ends
    and judges one episode per workspace), the judge's verdicts coin flips (false positives and negatives at 0.5)
    so that they vary: each workspace's window of each task holds exactly its own verdicts of that task, in order,
    none of the others'; so the windows differ."""
    from findjax.tasks import TIME_LIMIT

    W, K = loop_program.W, C.DEFAULT_WINDOW
    lp = LoopParams(judge_fp=jnp.float32(0.5), judge_fn=jnp.float32(0.5))
    st = loop_program.init(jax.random.PRNGKey(11), lp, C.init(1))._replace(curriculum=C.init(W))
    limit = np.asarray(TIME_LIMIT)
    evs = []
    for i in range(40):
        st = st._replace(ep_t=jnp.asarray(limit[np.clip(np.asarray(st.task), 0, 7)] - 1, jnp.int32))
        st, ev, _ = loop_program_per_workspace.step(st, jax.random.PRNGKey(500 + i), lp)
        evs.append(ev)
    ev = jax.tree.map(lambda *a: np.stack(a), *jax.device_get(evs))
    curr = jax.device_get(st.curriculum)
    assert curr.outcomes.shape == (W, NUM_TASKS, K) and ev.ended.all()
    judged = ev.task >= 0
    assert judged.sum(0).min() >= 30
    for w in range(W):
        for t in range(NUM_TASKS):
            mine = ev.reward[judged[:, w] & (ev.task[:, w] == t), w] > 0.5  # w's verdicts on task t, in time order
            ring = np.zeros(K, bool)
            for i, o in enumerate(mine):
                ring[i % K] = o
            assert curr.total[w, t] == len(mine) and curr.count[w, t] == min(len(mine), K), (w, t)
            np.testing.assert_array_equal(curr.outcomes[w, t], ring, err_msg=f"workspace {w}, task {t}")
    p = np.asarray(C.success_rate(st.curriculum))  # [W, 8]: what each workspace's next draws weigh
    assert len({p[w].tobytes() for w in range(W)}) == W  # four histories, not one


def test_per_workspace_history_samples_from_each_workspaces_own_window(loop_program, loop_program_per_workspace,
                                                                       feasibility_fn):
    """Workspaces 0-1 have solved tasks 0-3 and never 4-7, workspaces 2-3 the reverse (full windows). The task
    each draws after an untasked episode (the step's draw on the scene after the arm went home) follows the
    formula on its own window: each count within Z sd; and the counts reject the law of one shared history
    (every workspace reading workspace 0's window)."""
    W = loop_program.W
    solved = np.stack([SOLVED, SOLVED, ~SOLVED, ~SOLVED])
    curr = history(solved)
    lp = LoopParams()  # eps 0.05, the curriculum on, no noise
    tasks, feas = [], []
    for i in range(32):
        st = loop_program.init(jax.random.PRNGKey(2000 + i), lp, C.init(1))
        st = st._replace(curriculum=curr, task=jnp.full((W,), -1, jnp.int32))
        new, ev, _ = loop_program_per_workspace.step(st, jax.random.PRNGKey(3000 + i), lp)
        assert np.asarray(ev.ended).all()
        tasks.append(new.task), feas.append(feasibility_fn(new.z_pre))
        np.testing.assert_array_equal(np.asarray(new.curriculum.total), np.asarray(curr.total))  # no attempt
    tasks, feas = np.stack(jax.device_get(tasks)), np.stack(jax.device_get(feas))  # [32, W], [32, W, 8]
    ws = np.broadcast_to(np.arange(W), tasks.shape).ravel()
    tasks, feas = tasks.ravel(), feas.reshape(-1, NUM_TASKS)
    eps = float(C.DEFAULT_EPS)
    own = np.stack([task_law(f, solved[w].astype(float), eps, True, 0.0, 0.0) for f, w in zip(feas, ws)])
    shared = np.stack([task_law(f, solved[0].astype(float), eps, True, 0.0, 0.0) for f in feas])
    hit = np.stack([tasks == t for t in range(-1, NUM_TASKS)], -1)  # [n, 9]
    mine_solved = np.concatenate([np.zeros((len(ws), 1), bool), solved[ws]], -1)
    groups = {**{f"task {t}": np.eye(9, dtype=bool)[t + 1][None].repeat(len(ws), 0) for t in range(-1, NUM_TASKS)},
              "solved in its own window": mine_solved,
              "unsolved in its own window": np.concatenate([np.zeros((len(ws), 1), bool), ~solved[ws]], -1)}
    power = False
    for g, sel in groups.items():
        q = (own * sel).sum(1)
        within(int((hit & sel).any(1).sum()), q.sum(), (q * (1 - q)).sum(), g)
        q0 = (shared * sel).sum(1)
        power |= rejects(int((hit & sel).any(1).sum()), q0.sum(), (q0 * (1 - q0)).sum())
    assert power, "the counts do not tell each workspace's own window from one shared window"
