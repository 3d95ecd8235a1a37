"""Runs of several members (``findjax sweep``, ``run.seeds > 1``): the vmapped branch of train/run.py on the tiny
run's shapes (tests/tiny_run.py: one sweep of 2 variants x 2 seeds, 4 members in one program, the program
test_study.py's study runs on), each variant's seed 0 against the same configuration run alone on the 1-member
program (its own process: the 1-member chunk's XLA compile comes from the persistent cache, so only its tracing is
paid twice, and the two test processes share the work). The runs alone go first: a program's lowering, and so
its cache key, depends on the programs its process lowered before (the 4-member chunk renumbers the 1-member's
private functions), and a fresh process's 1-member chunk is the one the tiny run's process has compiled.
Variant parse errors: test_train.py."""
import json

import numpy as np
import pytest

from tiny_run import TINY, records

# no independent evaluation (the vmapped evaluator is not compiled); two chunks; no checkpoints but the last
BASE = TINY + ["run.eval_rollouts=0", "run.eval_every=0", "run.chunks=2", "run.checkpoint_every=0"]
# variant b: the residual off (the executed action is the base's) and no task ever marked feasible (every episode
# untasked, one step long, recovered; the learner is fed nothing)
B = {"hparams": {"residual_scale": 0.0}, "loop": {"feas_fi": 1.0}}
EXACT = ("vectorised_steps", "critic_updates", "episodes", "episodes_this_chunk", "online_replay",
         "refused_transitions") + tuple(f"tasks_sampled/{t}" for t in range(8))
CLOSE = ("residual_norm", "gate_open")
# float metrics: a program of another member count rounds differently (README, "the same run": parameters drift
# apart as the updates and the contacts amplify the last bits), so they are only close, the counters exact. The
# learner's losses: up to ~12 % apart after these two chunks' 168 critic updates (2 CPU cores). The behaviour
# metrics (CLOSE) on the first chunk only: once the actor has moved, the gate's near-ties (the combined action's Q
# against the base's) fall either way by rounding, and a mean over 4 workspaces follows them (on an AMD EPYC host,
# chunk 2's residual_norm 0.0018 in the sweep against 0.0033 alone while the critic's loss agreed to 3e-4)
CLOSE_REL = 0.25
LEARNER = ("learner/critic_loss", "learner/q_mean")


SEEDS = 2
VARIANT = ("a", "a", "b", "b")  # the members' variants and seeds: variant-major
SEED = (0, 1, 0, 1)


@pytest.fixture(scope="module")
def sweep(tiny_sweep_trainer, tmp_path_factory):
    from findjax.train import run

    out = tmp_path_factory.mktemp("sweep") / "ab"
    run.run("cpu", BASE + [f"run.seeds={SEEDS}"], out=str(out), quiet=True, trainer=tiny_sweep_trainer,
            variants={"a": {}, "b": B})
    return out


@pytest.fixture(scope="module")
def alone(tiny_trainer, tmp_path_factory):
    from findjax.train import run

    root = tmp_path_factory.mktemp("alone")
    run.run("cpu", BASE, out=str(root / "a"), quiet=True, trainer=tiny_trainer)
    over = BASE + ["hparams.residual_scale=0", "loop.feas_fi=1"]
    run.run("cpu", over, out=str(root / "b"), quiet=True, trainer=tiny_trainer)
    return root


def member(recs, i):
    return [r for r in recs if r["member"] == i]


def same(got, want, what, close=CLOSE):
    """Counters exactly; the learner's float metrics to ``CLOSE_REL`` (a vmapped program of the same computation,
    rounded apart), the behaviour metrics ``close`` so on the first chunk."""
    assert len(got) == len(want) == 2, what
    for chunk, (g, w) in enumerate(zip(got, want)):
        for k in EXACT:
            assert g[k] == w[k], (what, k, g[k], w[k])
        for k in close if chunk == 0 else ():
            assert g.get(k) == pytest.approx(w.get(k), rel=CLOSE_REL, abs=1e-6), (what, k)
        for k in LEARNER:
            if w.get(k) is None:  # no update yet
                assert g.get(k) is None, (what, k)
            else:
                assert g.get(k) == pytest.approx(w.get(k), rel=CLOSE_REL), (what, k)


def test_sweep_members_match_their_configuration_run_alone(alone, sweep):  # alone first: see the docstring
    recs = records(sweep / "metrics.jsonl")
    same(member(recs, 0), records(alone / "a" / "metrics.jsonl"), "variant a, seed 0")
    # with the residual scaled to 0 the executed action is the base's renormalised (its quaternion): the share of
    # workspaces whose action differs from the base in any bit (gate_open) is decided by rounding
    same(member(recs, 2), records(alone / "b" / "metrics.jsonl"), "variant b, seed 0",
         close=[k for k in CLOSE if k != "gate_open"])


def test_each_variant_reaches_its_own_members_only(sweep):
    cfg = json.loads((sweep / "config.json").read_text())
    assert [(m["member"], m["variant"], m["seed_index"]) for m in cfg["members"]] == list(zip(range(4), VARIANT, SEED))
    scale = cfg["hparams"][0]["residual_scale"]
    assert scale > 0 and [h["residual_scale"] for h in cfg["hparams"]] == [pytest.approx(scale)] * 2 + [0.0] * 2
    assert [p["feas_fi"] for p in cfg["loop_params"]] == [0.0, 0.0, 1.0, 1.0]
    recs = records(sweep / "metrics.jsonl")
    assert len(recs) == 4 * 2
    assert all(r["variant"] == VARIANT[r["member"]] and r["seed_index"] == SEED[r["member"]] for r in recs)
    for m in range(4):
        mine = member(recs, m)
        if VARIANT[m] == "a":
            assert all(r["residual_norm"] > 1e-3 for r in mine)
            # no feasibility noise: no untasked episode, a replay filling up
            assert sum(r["untasked_episodes_this_chunk"] for r in mine) == 0 and mine[-1]["online_replay"] > 0
        else:
            assert all(r["residual_norm"] < 1e-5 for r in mine)
            # b's feasibility noise: every one of its 4 x 100 steps an untasked episode, nothing in its replay
            assert sum(r["untasked_episodes_this_chunk"] for r in mine) == 400 and mine[-1]["online_replay"] == 0
    from findjax.io import runs

    ep = runs.load_episodes(sweep)  # each member's episode records: as many as its metrics count, b's untasked
    for m in range(4):
        mine = ep["task"][ep["member"] == m]
        assert len(mine) == sum(r["episodes_this_chunk"] + r["untasked_episodes_this_chunk"] for r in member(recs, m))
        assert (mine == -1).all() if VARIANT[m] == "b" else (mine >= 0).all()


def test_seeds_of_one_variant_differ(sweep):
    """Variant a's seeds 0 and 1 (members 0 and 1: the same configuration, other keys) sample other tasks or learn
    otherwise; seed 0 is the run alone (above). Without variants, the seeds are members of the variant "default"."""
    from findjax.train import run

    recs = records(sweep / "metrics.jsonl")
    s0, s1 = member(recs, 0), member(recs, 1)
    tasks = lambda r: [r[f"tasks_sampled/{t}"] for t in range(8)]
    assert any(tasks(x) != tasks(y) or x["learner/critic_loss"] != y["learner/critic_loss"] for x, y in zip(s0, s1))
    rows, hp, lp = run.members_of(run.resolve_run("cpu", BASE + ["run.seeds=2"]), None)
    assert [(m["member"], m["variant"], m["seed_index"]) for m in rows] == [(0, "default", 0), (1, "default", 1)]
    assert np.asarray(hp.residual_scale).shape == (2,)
