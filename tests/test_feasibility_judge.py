"""Feasibility F(z) and the oracle judge: hand-built scenes, agreement on sampled consistent scenes, noise."""
import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.sim import scene as L
from findjax.tasks import BY_NAME, INVERSE, NAMES

T = {n: BY_NAME[n].id for n in NAMES}

feas = jax.jit(F.feasibility)
judge_all = jax.jit(J.judge_all)
judge = jax.jit(J.judge)


# ---------------------------------------------------------------- a small generator of consistent scenes
# Discrete scene model: each cube at one place, the mug at one place, the drawer in one of three states. Flags
# are derived from it the way a simulator would: a cube in the bowl is reachable (the bowl sits in reach), a
# cube on the other cube shares its base's reach, an object off the table is out of reach, the gripper holds at
# most one object, a mug on the tree is reachable.
TABLE, CABINET, BOWL, ON_OTHER, LODGED, GRASPED, OFF = range(7)
MUG_UP, MUG_SIDE, MUG_TREE, MUG_GRASPED, MUG_OFF = range(5)
DRAWER = {0: (0.0, 0.0, 1.0), 1: (0.08, 0.0, 0.0), 2: (0.2, 1.0, 0.0)}  # state -> (opening, open, closed)


def _consistent(s):
    a, b = s["cube"]
    if a == ON_OTHER and b == ON_OTHER:
        return False
    for c, o in ((a, b), (b, a)):
        if c == ON_OTHER and o not in (TABLE, CABINET, BOWL):
            return False
    held = (a == GRASPED) + (b == GRASPED) + (s["mug"] == MUG_GRASPED)
    return held <= 1


def _sample_cube(rng, s, i):
    s["cube"][i] = rng.integers(7)
    s["flat"][i] = rng.random() < 0.7
    s["reach"][i] = rng.random() < 0.85
    s["rest"][i] = rng.random() < 0.85
    s["top_in_bowl"][i] = rng.random() < 0.5  # a cube on a cube in the bowl: the simulator may count it in the bowl


def _sample_mug(rng, s):
    s["mug"] = rng.integers(5)
    s["mug_reach"] = rng.random() < 0.85
    s["mug_rest"] = rng.random() < 0.85
    s["mug_upright_held"] = rng.random() < 0.5


def sample_scene(rng):
    while True:
        s = {"cube": [0, 0], "flat": [0, 0], "reach": [0, 0], "rest": [0, 0], "top_in_bowl": [0, 0]}
        _sample_cube(rng, s, 0)
        _sample_cube(rng, s, 1)
        _sample_mug(rng, s)
        s["drawer"] = rng.integers(3)
        if _consistent(s):
            return s


def mutate(rng, s):
    """A plausible episode outcome: one or two of (cube a, cube b, mug, drawer) change, the rest stays."""
    while True:
        t = {k: (list(v) if isinstance(v, list) else v) for k, v in s.items()}
        for part in rng.choice(4, size=rng.integers(1, 3), replace=False):
            if part < 2:
                _sample_cube(rng, t, part)
            elif part == 2:
                _sample_mug(rng, t)
            else:
                t["drawer"] = rng.integers(3)
        if _consistent(t):
            return t


def to_z(s, rng):
    z = rng.normal(size=L.Z_SIZE).astype(np.float32) * 0.3  # poses etc.: not read by the predicates
    z[L.FLAG0:] = 0.0
    for i, (p, o) in enumerate((("a", "b"), ("b", "a"))):
        loc, oloc = s["cube"][i], s["cube"][1 - i]
        base_in_bowl = loc == ON_OTHER and oloc == BOWL
        reach = s["reach"][i] if loc in (TABLE, CABINET, LODGED, GRASPED) else loc == BOWL
        if loc == ON_OTHER:
            reach = s["reach"][1 - i] if oloc != BOWL else True
        z[L.FLAG[f"{p}_in_bowl"]] = loc == BOWL or (base_in_bowl and s["top_in_bowl"][i])
        z[L.FLAG[f"{p}_on_{o}"]] = loc == ON_OTHER
        z[L.FLAG[f"{p}_on_table"]] = loc == TABLE
        z[L.FLAG[f"{p}_on_cabinet"]] = loc == CABINET
        z[L.FLAG[f"{p}_grasped"]] = loc == GRASPED
        z[L.FLAG[f"{p}_off_table"]] = loc == OFF
        z[L.FLAG[f"{p}_flat"]] = s["flat"][i]
        z[L.FLAG[f"{p}_reachable"]] = reach
        z[L.FLAG[f"{p}_at_rest"]] = s["rest"][i]
        if loc == LODGED:  # flat: in the drawer; tilted: on the bowl's rim, out of the drawer's reach
            z[L.CUBE_A_POS if p == "a" else L.CUBE_B_POS] = IN_DRAWER if s["flat"][i] else ON_BOWL_RIM
    m = s["mug"]
    z[L.MUG_ON_TREE] = m == MUG_TREE
    z[L.MUG_ON_TABLE] = m == MUG_UP
    z[L.MUG_UPRIGHT] = m in (MUG_UP, MUG_TREE) or (m == MUG_GRASPED and s["mug_upright_held"])
    z[L.MUG_GRASPED] = m == MUG_GRASPED
    z[L.MUG_OFF_TABLE] = m == MUG_OFF
    z[L.MUG_REACHABLE] = (m == MUG_TREE) or (m != MUG_OFF and s["mug_reach"])
    z[L.MUG_AT_REST] = s["mug_rest"]
    opening, is_open, is_closed = DRAWER[int(s["drawer"])]
    z[L.DRAWER_OPENING], z[L.DRAWER_OPEN], z[L.DRAWER_CLOSED] = opening, is_open, is_closed
    return z


@pytest.fixture(scope="module")
def pairs():
    rng = np.random.default_rng(0)
    pre, post = [], []
    for _ in range(12000):
        s = sample_scene(rng)
        t = mutate(rng, s) if rng.random() < 0.9 else sample_scene(rng)
        pre.append(to_z(s, rng))
        post.append(to_z(t, rng))
    return jnp.asarray(np.stack(pre)), jnp.asarray(np.stack(post))


# ---------------------------------------------------------------- hand-built scenes
def base_flags(**over):
    """Default scene: both cubes flat on the table, reachable, at rest; mug upright on the table; drawer closed."""
    f = dict(
        a_on_table=1, b_on_table=1, a_flat=1, b_flat=1, a_reachable=1, b_reachable=1, a_at_rest=1, b_at_rest=1,
        mug_on_table=1, mug_upright=1, mug_reachable=1, mug_at_rest=1, drawer_closed=1,
    )
    f.update(over)
    z = np.zeros(L.Z_SIZE, np.float32)
    for k, v in f.items():
        if k == "drawer_opening":
            z[L.DRAWER_OPENING] = v
        elif k in ("a_pos", "b_pos"):
            z[L.CUBE_A_POS if k == "a_pos" else L.CUBE_B_POS] = v
        else:
            z[L.FLAG[k]] = v
    return z


IN_DRAWER = (0.60, 0.27, 0.07)  # a cube centre inside the drawer's box
ON_BOWL_RIM = (0.45 + 0.087, -0.22, 0.05)  # a cube resting on the bowl's +x wall, far from the drawer


def mask(*names):
    m = np.zeros(8, bool)
    for n in names:
        m[T[n]] = True
    return m


SCENES = {
    "default": (base_flags(), mask("cube_into_bowl", "stack", "open_drawer", "hang_mug")),
    "both_in_bowl": (
        base_flags(a_on_table=0, b_on_table=0, a_in_bowl=1, b_in_bowl=1),
        mask("cube_out_of_bowl", "open_drawer", "hang_mug"),
    ),
    "one_in_bowl": (  # room for the other; the flat cube in the bowl may be the top of a stack on the other one
        base_flags(a_on_table=0, a_in_bowl=1),
        mask("cube_into_bowl", "cube_out_of_bowl", "stack", "open_drawer", "hang_mug"),
    ),
    "one_in_bowl_tilted": (  # tilted in the bowl: still out-of-bowl-able, no longer a stack top
        base_flags(a_on_table=0, a_in_bowl=1, a_flat=0),
        mask("cube_into_bowl", "cube_out_of_bowl", "open_drawer", "hang_mug"),
    ),
    "cube_on_cabinet": (  # a source for the bowl and a stack; not in the drawer's way
        base_flags(a_on_table=0, a_on_cabinet=1),
        mask("cube_into_bowl", "stack", "open_drawer", "hang_mug"),
    ),
    "a_on_b": (  # top cube free: unstack, and it may go into the bowl; b is covered
        base_flags(a_on_table=0, a_on_b=1),
        mask("cube_into_bowl", "unstack", "open_drawer", "hang_mug"),
    ),
    "a_on_b_moving": (base_flags(a_on_table=0, a_on_b=1, a_at_rest=0), mask("open_drawer", "hang_mug")),
    "mug_on_side": (base_flags(mug_on_table=0, mug_upright=0), mask("cube_into_bowl", "stack", "open_drawer")),
    "mug_on_tree": (
        base_flags(mug_on_table=0, mug_on_tree=1),
        mask("cube_into_bowl", "stack", "open_drawer", "unhang_mug"),
    ),
    "mug_on_tree_out_of_reach": (
        base_flags(mug_on_table=0, mug_on_tree=1, mug_reachable=0),
        mask("cube_into_bowl", "stack", "open_drawer"),
    ),
    "mug_grasped": (base_flags(mug_grasped=1), mask("cube_into_bowl", "stack", "open_drawer")),
    "half_open_drawer": (
        base_flags(drawer_closed=0, drawer_opening=0.08),
        mask("cube_into_bowl", "stack", "open_drawer", "close_drawer", "hang_mug"),
    ),
    "open_drawer": (
        base_flags(drawer_closed=0, drawer_open=1, drawer_opening=0.2),
        mask("cube_into_bowl", "stack", "close_drawer", "hang_mug"),
    ),
    "cube_lodged_in_drawer": (  # at rest on no known support: the drawer is blocked; b alone cannot be stacked
        base_flags(a_on_table=0, a_pos=IN_DRAWER, drawer_closed=0, drawer_opening=0.08),
        mask("cube_into_bowl", "close_drawer", "hang_mug"),
    ),
    "cube_on_bowl_rim": (  # on no known support but out of the drawer's reach: the drawer is free
        base_flags(a_on_table=0, a_pos=ON_BOWL_RIM, drawer_closed=0, drawer_opening=0.08),
        mask("cube_into_bowl", "open_drawer", "close_drawer", "hang_mug"),
    ),
    "cube_on_edge": (  # a cube not on a face can't be grasped from the top, nor serve as a base
        base_flags(a_flat=0),
        mask("cube_into_bowl", "open_drawer", "hang_mug"),
    ),
    "cube_off_table": (
        base_flags(a_on_table=0, a_off_table=1, a_reachable=0),
        mask("cube_into_bowl", "open_drawer", "hang_mug"),
    ),
    "cube_unreachable": (base_flags(a_reachable=0, b_reachable=0), mask("open_drawer", "hang_mug")),
    "cube_grasped": (base_flags(a_grasped=1, a_on_table=0), mask("cube_into_bowl", "open_drawer", "hang_mug")),
}


@pytest.mark.parametrize("name", list(SCENES))
def test_feasibility_scene(name):
    z, want = SCENES[name]
    got = np.asarray(feas(jnp.asarray(z)))
    diff = {NAMES[i]: (bool(got[i]), bool(want[i])) for i in range(8) if got[i] != want[i]}
    assert got.tolist() == want.tolist(), diff


def test_feasibility_batched_vmap_nan_and_shape():
    zs = np.stack([v[0] for v in SCENES.values()])
    want = np.stack([v[1] for v in SCENES.values()])
    np.testing.assert_array_equal(np.asarray(feas(jnp.asarray(zs))), want)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(F.feasibility))(jnp.asarray(zs))), want)
    # extra leading axes
    even = len(zs) // 2 * 2
    np.testing.assert_array_equal(np.asarray(feas(jnp.asarray(zs[:even].reshape(2, -1, L.Z_SIZE)))),
                                  want[:even].reshape(2, -1, 8))
    bad = zs[0].copy()
    bad[L.MUG_POS.start] = np.nan  # a NaN anywhere, even in a pose: no task is feasible
    assert not np.asarray(feas(jnp.asarray(bad))).any()
    with pytest.raises(ValueError, match="Z_SIZE"):
        F.feasibility(jnp.zeros((4, L.Z_SIZE - 1)))


# ---------------------------------------------------------------- judge, hand-built
def _j(pre, post, task):
    return bool(judge(jnp.asarray(pre), jnp.asarray(post), jnp.int32(T[task])))


def test_judge_cases():
    d = base_flags()
    a_bowl = base_flags(a_on_table=0, a_in_bowl=1)
    both = base_flags(a_on_table=0, b_on_table=0, a_in_bowl=1, b_in_bowl=1)
    assert _j(d, a_bowl, "cube_into_bowl")
    assert _j(a_bowl, both, "cube_into_bowl")
    assert not _j(d, base_flags(a_on_table=0, a_in_bowl=1, a_grasped=1), "cube_into_bowl")  # still held
    assert not _j(d, base_flags(a_on_table=0, a_in_bowl=1, a_at_rest=0), "cube_into_bowl")  # still moving
    # swap: one in, one out -> count did not increase
    b_bowl = base_flags(b_on_table=0, b_in_bowl=1)
    assert not _j(a_bowl, b_bowl, "cube_into_bowl")
    assert not _j(b_bowl, a_bowl, "cube_out_of_bowl")
    assert _j(a_bowl, d, "cube_out_of_bowl")
    assert _j(a_bowl, base_flags(a_on_table=0, a_on_cabinet=1), "cube_out_of_bowl")
    assert not _j(a_bowl, base_flags(a_flat=0), "cube_out_of_bowl")  # left on its edge
    assert not _j(a_bowl, base_flags(a_on_table=0, a_off_table=1, a_reachable=0), "cube_out_of_bowl")
    a_on_b = base_flags(a_on_table=0, a_on_b=1)
    assert _j(d, a_on_b, "stack")
    assert not _j(d, base_flags(a_on_table=0, a_on_b=1, a_grasped=1), "stack")
    assert not _j(a_on_b, a_on_b, "stack")  # was stacked already (infeasible)
    assert _j(a_on_b, d, "unstack")
    assert not _j(a_on_b, base_flags(b_flat=0), "unstack")  # knocked the lower cube over
    assert not _j(d, d, "unstack")
    half = base_flags(drawer_closed=0, drawer_opening=0.08)
    opened = base_flags(drawer_closed=0, drawer_open=1, drawer_opening=0.2)
    assert _j(d, opened, "open_drawer") and _j(half, opened, "open_drawer")
    assert not _j(d, half, "open_drawer")
    assert not _j(opened, opened, "open_drawer")
    assert _j(half, d, "close_drawer") and _j(opened, d, "close_drawer")
    assert not _j(d, d, "close_drawer")
    lodged_closed = base_flags(a_on_table=0, a_pos=IN_DRAWER)
    assert not _j(opened, lodged_closed, "close_drawer")  # a cube caught in the drawer
    rim_open = base_flags(a_on_table=0, a_pos=ON_BOWL_RIM, drawer_closed=0, drawer_open=1, drawer_opening=0.2)
    rim_closed = base_flags(a_on_table=0, a_pos=ON_BOWL_RIM)
    assert _j(rim_open, rim_closed, "close_drawer")  # a cube on the bowl's rim is not in the drawer
    assert _j(rim_closed, rim_open, "open_drawer")
    tree = base_flags(mug_on_table=0, mug_on_tree=1)
    assert _j(d, tree, "hang_mug")
    assert not _j(d, base_flags(mug_on_table=0, mug_on_tree=1, mug_grasped=1), "hang_mug")
    assert _j(tree, d, "unhang_mug")
    assert not _j(tree, base_flags(mug_on_table=0, mug_upright=0), "unhang_mug")  # put down on its side
    # invalid task id and NaN: failure
    assert not bool(judge(jnp.asarray(d), jnp.asarray(a_bowl), jnp.int32(-1)))
    nan = a_bowl.copy()
    nan[0] = np.nan
    assert not _j(d, nan, "cube_into_bowl")


def test_judge_broadcast_vmap_and_errors(pairs):
    pre, post = pairs
    pre, post = pre[:64], post[:64]
    tasks = jnp.arange(64, dtype=jnp.int32) % 8
    full = np.asarray(judge_all(pre, post))
    want = full[np.arange(64), np.asarray(tasks)]
    np.testing.assert_array_equal(np.asarray(judge(pre, post, tasks)), want)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(J.judge))(pre, post, tasks)), want)
    with pytest.raises(ValueError, match="z_post"):
        J.judge(pre, post[:, :10], tasks)
    with pytest.raises(ValueError, match="task"):
        J.judge(pre, post, tasks.astype(jnp.float32))


# ---------------------------------------------------------------- agreement properties (noise off)
def test_judge_agrees_with_feasibility(pairs):
    pre, post = pairs
    ok = np.asarray(judge_all(pre, post))
    f_pre = np.asarray(feas(pre))
    f_post = np.asarray(feas(post))
    counts = ok.sum(0)
    # the property must not hold vacuously: every task has successes among the sampled pairs
    assert (counts >= 30).all(), dict(zip(NAMES, counts.tolist()))
    # (a) no success from a scene where the task was infeasible
    bad = ok & ~f_pre
    assert not bad.any(), [(i, NAMES[t]) for i, t in zip(*np.nonzero(bad))][:5]
    # (b) after a success its inverse is feasible in the post scene
    inv_post = f_post[:, list(INVERSE)]
    bad = ok & ~inv_post
    assert not bad.any(), [(i, NAMES[t]) for i, t in zip(*np.nonzero(bad))][:5]
    # every task is feasible and infeasible somewhere in the sample (the generator covers the cases)
    assert f_pre.any(0).all() and (~f_pre).any(0).all()


def test_task_then_inverse_round_trip():
    """Hand-made round trip through all four pairs: each success makes its inverse feasible, and undoing it succeeds."""
    d = base_flags()
    pairs_ = [
        ("cube_into_bowl", base_flags(b_on_table=0, b_in_bowl=1)),
        ("stack", base_flags(b_on_table=0, b_on_a=1)),
        ("open_drawer", base_flags(drawer_closed=0, drawer_open=1, drawer_opening=0.2)),
        ("hang_mug", base_flags(mug_on_table=0, mug_on_tree=1)),
    ]
    for task, after in pairs_:
        inv = NAMES[INVERSE[T[task]]]
        assert _j(d, after, task)
        assert np.asarray(feas(jnp.asarray(after)))[T[inv]]
        assert _j(after, d, inv)


# ---------------------------------------------------------------- noise
def test_feasibility_noise_rates():
    key = jax.random.key(1)
    m = jnp.asarray(np.random.default_rng(2).random((4000, 8)) < 0.5)
    noisy = jax.jit(F.noisy_feasibility)
    np.testing.assert_array_equal(np.asarray(noisy(m, key, 0.0, 0.0)), np.asarray(m))
    np.testing.assert_array_equal(np.asarray(noisy(m, key, 1.0, 1.0)), ~np.asarray(m))
    out = np.asarray(noisy(m, key, 0.1, 0.3))
    mm = np.asarray(m)
    ff = out[~mm].mean()  # infeasible reported feasible
    fi = (~out[mm]).mean()  # feasible reported infeasible
    # n ~ 16000 each: 5 sigma of a Bernoulli(0.1) mean is 0.012, of 0.3 is 0.018
    assert abs(ff - 0.1) < 0.012 and abs(fi - 0.3) < 0.018, (ff, fi)
    # traced rates, vmapped over a sweep of values
    rates = jnp.array([0.0, 0.5])
    outs = np.asarray(jax.jit(jax.vmap(F.noisy_feasibility, in_axes=(None, None, 0, 0)))(m, key, rates, rates))
    np.testing.assert_array_equal(outs[0], mm)
    assert abs((outs[1] != mm).mean() - 0.5) < 0.02
    with pytest.raises(ValueError, match="false_feasible"):
        F.noisy_feasibility(m, key, 1.5, 0.0)


def test_judge_noise_rates():
    key = jax.random.key(3)
    s = jnp.asarray(np.random.default_rng(4).random(40000) < 0.5)
    noisy = jax.jit(J.noisy_judge)
    np.testing.assert_array_equal(np.asarray(noisy(s, key, 0.0, 0.0)), np.asarray(s))
    out, ss = np.asarray(noisy(s, key, 0.05, 0.02)), np.asarray(s)
    fp, fn = out[~ss].mean(), (~out[ss]).mean()
    # n ~ 20000 each: 5 sigma of Bernoulli(0.05) mean is 0.0077, of 0.02 is 0.005
    assert abs(fp - 0.05) < 0.0077 and abs(fn - 0.02) < 0.005, (fp, fn)
    with pytest.raises(ValueError, match="false_negative"):
        J.noisy_judge(s, key, 0.0, -0.1)
