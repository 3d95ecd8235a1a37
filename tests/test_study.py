"""A sweep read as a study: variant names checked before anything is written, Table 1 and the figures per variant
and seed on a real 2-variant x 2-seed run folder, selections that match nothing refused in one line."""
import json

import numpy as np
import pytest

from findjax import cli
from findjax.analysis.intervals import nanmean_ci95, t95
from findjax.train.config import ConfigError, parse_variants
from tiny_run import TINY, records

# ----------------------------------------------------------------------------- names, before anything is written


def test_parse_variants_keeps_list_values_and_names_each_variant():
    got = parse_variants(["full", "no_gate:hparams.gate_on=0, loop.eps=0.1", "x:hparams.gate_on=[0,1]",
                          "y:loop.eps=\"a,b\""])
    assert got == {"full": {}, "no_gate": {"hparams": {"gate_on": 0}, "loop": {"eps": 0.1}},
                   "x": {"hparams": {"gate_on": [0, 1]}}, "y": {"loop": {"eps": "a,b"}}}
    assert list(got) == ["full", "no_gate", "x", "y"]  # the order given is the members' order
    assert parse_variants([]) is None and parse_variants(None) is None


@pytest.mark.parametrize("specs, words", [
    (["a", "a:hparams.gate_on=0"], ["'a'", "given twice", "'a:hparams.gate_on=0'"]),
    ([":hparams.gate_on=0"], ["name is empty", "':hparams.gate_on=0'"]),
    ([""], ["name is empty"]),
    (["hparams.gate_on=0"], ["no name", "'hparams.gate_on=0'"]),
    (["a b"], ["'a b'", "letters, digits"]),
    (["a:"], ["'a'", "nothing after"]),
    (["a:hparams.gate_on=[0,1"], ["'a'", "'a:hparams.gate_on=[0,1'", "does not close"]),
    (["a:hparams.gate_on=0,,loop.eps=0.1"], ["'a'", "empty override"]),
    (["a:loop.eps=0.1,loop.eps=0.2"], ["'a'", "loop.eps is set twice"]),
    (["ok", "a:train.num_workspaces=2"], ["'a'", "train.num_workspaces", "only hparams.* and loop.*"]),
    (["a:gate_on=0"], ["'a'", "'a:gate_on=0'", "section and a field"]),
])
def test_parse_variants_refuses_in_one_line(specs, words):
    with pytest.raises(ConfigError) as e:
        parse_variants(specs)
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg


@pytest.mark.parametrize("variants, words", [
    (["a", "a:hparams.gate_on=0"], ["'a'", "given twice"]),
    (["", "b"], ["name is empty"]),
    (["a", "x:hparams.gate_on=[0,1]"], ["variant 'x'", "hparams.gate_on", "[0, 1]"]),
])
def test_sweep_refuses_bad_variants_before_writing(tmp_path, capsys, variants, words):
    out = tmp_path / "sweep"
    argv = ["sweep", "--out", str(out)] + [x for v in variants for x in ("--variant", v)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("findjax sweep: ")
    for w in words:
        assert w in err
    assert not out.exists()


def test_nanmean_ci95_over_the_seeds_that_have_a_value():
    x = np.array([[np.nan, 0.2, 0.4, 0.5], [np.nan, np.nan, 0.6, 0.7], [np.nan, 0.4, 0.5, 0.9]])
    mean, half = nanmean_ci95(x, 0)
    assert np.isnan(mean[0]) and np.isnan(half[0])
    assert mean[1] == pytest.approx(0.3) and half[1] == pytest.approx(t95(1) * np.std([0.2, 0.4], ddof=1) / 2 ** .5)
    assert mean[3] == pytest.approx(0.7) and half[3] == pytest.approx(t95(2) * 0.2 / 3 ** .5)


# ----------------------------------------------------------------------------- a real study folder

# two variants x two seeds in one program (4 members) of the tiny run's 4 workspaces each, 8 chunks of 50 steps:
# every workspace ends its first episode by step 400 (the longest time limit). No independent evaluation: its
# program would add compiling that Table 1 and the figures' reading do not need. The chunk and init are
# test_sweep.py's (conftest.py's tiny_sweep_trainer, one process for both files).
CHUNKS = 8
STUDY = [o for o in TINY if not o.startswith(("run.chunks", "run.eval", "run.checkpoint"))] + [
    f"run.chunks={CHUNKS}", "run.seeds=2", "run.eval_rollouts=0", "run.eval_every=0", "run.checkpoint_every=0"]
VARIANTS = {"full": {}, "no_gate": {"hparams": {"gate_on": 0}}}


@pytest.fixture(scope="module")
def study(tiny_sweep_trainer, tmp_path_factory):
    from findjax.train import run

    out = tmp_path_factory.mktemp("study") / "run"
    run.run("cpu", STUDY, out=str(out), variants=VARIANTS, quiet=True, trainer=tiny_sweep_trainer)
    return out


def _last(out):
    last = {}
    for r in records(out / "metrics.jsonl"):
        last[r["member"]] = r
    return last


def _interventions(rec):
    return sum(v for k, v in rec.items() if k.startswith("interventions/"))


def test_stats_per_variant_pool_the_seeds_and_per_seed_match_the_run(study):
    from findjax.analysis import table1 as S

    last = _last(study)
    assert all(r["episodes"] >= 4 for r in last.values())  # a first episode in every workspace (see STUDY)
    rows = S.study_stats(str(study))
    assert [(r["variant"], r["seeds"], r["members"]) for r in rows] == [("full", [0, 1], [0, 1]),
                                                                        ("no_gate", [0, 1], [2, 3])]
    per = S.study_stats(str(study), per_seed=True)
    assert [(r["variant"], r["seeds"], r["members"]) for r in per] == [
        ("full", [0], [0]), ("full", [1], [1]), ("no_gate", [0], [2]), ("no_gate", [1], [3])]
    for r in per:  # each seed's line is the run's own counters of that member
        m = r["members"][0]
        assert r["stats"].episodes == last[m]["episodes"]
        assert r["stats"].interventions == _interventions(last[m])
        assert r["stats"] == S.stats_from_run(str(study), m)
    for r in rows:  # pooled: every seed's episodes and workspaces
        mine = [p for p in per if p["variant"] == r["variant"]]
        assert r["stats"].episodes == sum(p["stats"].episodes for p in mine)
        assert r["stats"].interventions == sum(p["stats"].interventions for p in mine)
        assert r["stats"].workspaces == sum(p["stats"].workspaces for p in mine)
        assert r["stats"].total_steps == sum(p["stats"].total_steps for p in mine)
        assert r["stats"].longest_run_episodes == max(p["stats"].longest_run_episodes for p in mine)
        assert r["ratio_per_seed"] == [p["stats"].intervention_ratio for p in mine]
    assert [r["members"] for r in S.study_stats(str(study), variant=["no_gate"])] == [[2, 3]]
    assert [r["members"] for r in S.study_stats(str(study), member=[3, 0])] == [[0], [3]]


def test_stats_command_names_variant_and_seed(study, capsys):
    assert cli.main(["stats", str(study)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("| variant | seeds | members | workspaces |")
    assert lines[2].startswith("| full | 0, 1 (pooled) | 0, 1 |")
    assert lines[3].startswith("| no_gate | 0, 1 (pooled) | 2, 3 |")
    assert lines[4].startswith("| paper (Table 1) | - | - | 1 | 6 h | 456 | 426 | 30 | 21 | 7 | 2 | - | 6.58% |")
    assert cli.main(["stats", str(study), "--variant", "no_gate", "--per-seed", "--no-paper"]) == 0
    body = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| no_gate")]
    assert [ln.split(" | ")[1:3] for ln in body] == [["0", "2"], ["1", "3"]]
    assert cli.main(["stats", str(study), "--member", "1"]) == 0
    assert "| full | 1 | 1 |" in capsys.readouterr().out


@pytest.mark.parametrize("argv, words", [
    (["--member", "9"], ["no member 9", "full: members 0, 1 (seeds 0, 1)", "no_gate: members 2, 3"]),
    (["--variant", "no_curriculum"], ["no variant 'no_curriculum'", "full: members 0, 1"]),
    (["--variant", "full", "--member", "2"], ["no member is both", "'full'", "member 2"]),
])
def test_stats_selection_that_matches_nothing_is_one_line(study, capsys, argv, words):
    assert cli.main(["stats", str(study)] + argv) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and len(cap.err.strip().splitlines()) == 1 and cap.err.startswith("findjax stats: ")
    for w in words:
        assert w in cap.err


def test_learning_curves_are_the_seeds_mean_and_interval(study):
    from findjax.analysis import figures
    from findjax.io.runs import load_run

    run = load_run(study)
    curves = figures.learning_curves(run)
    assert list(curves) == ["full", "no_gate"]
    recs = records(study / "metrics.jsonl")
    for v, members in (("full", (0, 1)), ("no_gate", (2, 3))):
        c = curves[v]
        assert c["seeds"] == 2 and c["seed_index"] == [0, 1] and c["members"] == list(members)
        assert c["eval_mean"] is None  # this run has no independent evaluation
        for chunk in range(CHUNKS):
            ys = [r.get("rolling_success") for r in recs if r["chunk"] == chunk and r["member"] in members]
            ys = [y for y in ys if y is not None]
            if not ys:
                assert np.isnan(c["rolling_mean"][chunk])
                continue
            assert c["rolling_mean"][chunk] == pytest.approx(np.mean(ys))
            if len(ys) == 2:
                assert c["rolling_ci95"][chunk] == pytest.approx(t95(1) * np.std(ys, ddof=1) / 2 ** .5)
            else:
                assert np.isnan(c["rolling_ci95"][chunk])
    assert list(figures.learning_curves(run, ["no_gate"])) == ["no_gate"]


def test_figures_are_titled_and_legended_by_variant_and_seed(study, tmp_path, capsys):
    import matplotlib.pyplot as plt

    from findjax.analysis import figures
    from findjax.io.runs import load_run

    run = load_run(study)
    figs = dict(figures.draw(run))
    assert list(figs) == ["learning_curves.png", "task_sampling.png", "per_task.png"]
    legend = [t.get_text() for t in figs["learning_curves.png"].axes[1].get_legend().get_texts()]
    for want in ("full, seed 0", "full, seed 1", "full (seeds 0, 1; mean +- 95 % interval)", "no_gate, seed 1",
                 "no_gate (seeds 0, 1; mean +- 95 % interval)"):
        assert want in legend
    titles = [ax.get_title() for ax in figs["task_sampling.png"].axes if ax.get_title()]
    assert titles == ["task sampling over training: full, seeds 0, 1 pooled",
                      "task sampling over training: no_gate, seeds 0, 1 pooled"]
    titles = [ax.get_title() for ax in figs["per_task.png"].axes]
    assert sum("no_gate, seeds 0, 1 pooled" in t for t in titles) == 3
    for f in figs.values():
        plt.close(f)
    one = dict(figures.draw(run, member=3))
    assert [ax.get_title() for ax in one["task_sampling.png"].axes if ax.get_title()] == [
        "task sampling over training: no_gate, seed 1 (member 3)"]
    for f in one.values():
        plt.close(f)
    # the command writes the three figures; a run without evaluations has no final table
    out = tmp_path / "figs"
    assert cli.main(["plot", str(study), "--out", str(out), "--variant", "full"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[:3] == [str(out / n) for n in ("learning_curves.png", "task_sampling.png", "per_task.png")]
    assert json.loads("\n".join(printed[3:])) == []
    assert all((out / n).stat().st_size > 1000 for n in ("learning_curves.png", "task_sampling.png", "per_task.png"))


@pytest.mark.parametrize("argv, words", [
    (["--member", "9"], ["no member 9", "no_gate: members 2, 3 (seeds 0, 1)"]),
    (["--member", "-1"], ["no member -1"]),
    (["--variant", "nope"], ["no variant 'nope'"]),
    (["--variant", "no_gate", "--member", "0"], ["no member is both"]),
])
def test_plot_selection_out_of_range_is_one_line_and_writes_nothing(study, tmp_path, capsys, argv, words):
    out = tmp_path / "figs"
    assert cli.main(["plot", str(study), "--out", str(out)] + argv) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and len(cap.err.strip().splitlines()) == 1 and cap.err.startswith("findjax plot: ")
    for w in words:
        assert w in cap.err
    assert not out.exists()


# ----------------------------------------------------------------------------- a GPU sweep's run folder


@pytest.fixture(scope="module")
def gpu_sweep(tmp_path_factory):
    """tests/data/sweep1_h100.tgz: 4 variants x 2 seeds of 256 workspaces with evaluations (H100), the run folder
    less its checkpoints, as `findjax sweep` wrote it."""
    import pathlib
    import tarfile

    root = tmp_path_factory.mktemp("gpu_sweep")
    src = pathlib.Path(__file__).parent / "data" / "sweep1_h100.tgz"
    with tarfile.open(src) as tf:
        tf.extractall(root, members=[m for m in tf.getmembers() if "/checkpoints/" not in m.name], filter="data")
    return root / "sweep"


def test_sweep_table_curve_gives_each_evaluation_with_the_seeds_interval(gpu_sweep, capsys):
    """experiments/sweep_table.py --curve on the GPU sweep: a row per evaluation, per variant the mean over its two
    seeds +- the t interval; "-" for the process seconds that this older run did not log."""
    import importlib.util
    import pathlib

    spec = importlib.util.spec_from_file_location(
        "sweep_table", pathlib.Path(__file__).parent.parent / "experiments" / "sweep_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main([str(gpu_sweep), "--curve"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [c.strip() for c in lines[0].strip("|").split("|")] == [
        "process s", "online steps", "sac", "lowent", "td3", "td3slow"]
    evals = records(gpu_sweep / "evals.jsonl")
    steps = sorted({r["online_steps"] for r in evals})
    rows = [line for line in lines[2:] if line.startswith("| -")]
    assert len(rows) == len(steps)
    last = [c.strip() for c in rows[-1].strip("|").split("|")]
    ys = [r["mean_success"] for r in evals if r["variant"] == "td3" and r["online_steps"] == steps[-1]]
    mean, half = (float(x) for x in last[4].split("+-"))
    assert mean == pytest.approx(np.mean(ys), abs=5e-4)
    assert half == pytest.approx(t95(1) * np.std(ys, ddof=1) / 2 ** .5, abs=5e-4)


def test_a_gpu_sweep_reads_per_variant_with_the_seeds_interval(gpu_sweep, capsys):
    import matplotlib.pyplot as plt

    from findjax.analysis import figures
    from findjax.analysis import table1 as S
    from findjax.io.runs import load_run

    run = load_run(gpu_sweep)
    curves = figures.learning_curves(run)
    assert list(curves) == ["sac", "lowent", "td3", "td3slow"]
    evals = records(gpu_sweep / "evals.jsonl")
    for v, c in curves.items():
        assert c["seed_index"] == [0, 1]
        for k, step in enumerate(c["online_steps"]):
            ys = [r["mean_success"] for r in evals if r["variant"] == v and r["online_steps"] == step]
            assert len(ys) == 2
            assert c["eval_mean"][k] == pytest.approx(np.mean(ys))
            assert c["eval_ci95"][k] == pytest.approx(t95(1) * np.std(ys, ddof=1) / 2 ** .5)
    table = figures.final_table(run, ["td3"])
    assert [(r["variant"], r["seed_index"]) for r in table] == [("td3", [0, 1])]
    figs = dict(figures.draw(run, variant=["sac", "td3"]))
    legend = [t.get_text() for t in figs["learning_curves.png"].axes[0].get_legend().get_texts()]
    assert "td3 (seeds 0, 1; mean +- 95 % interval)" in legend and "sac, seed 1" in legend
    assert not any(t.startswith("lowent") for t in legend)
    assert sum(ax.get_title().endswith("td3, seeds 0, 1 pooled") for ax in figs["per_task.png"].axes) == 3
    for f in figs.values():
        plt.close(f)
    rows = S.study_stats(str(gpu_sweep))
    per = S.study_stats(str(gpu_sweep), per_seed=True)
    assert [r["variant"] for r in rows] == ["sac", "lowent", "td3", "td3slow"] and len(per) == 8
    for r in rows:
        mine = [p["stats"] for p in per if p["variant"] == r["variant"]]
        assert r["stats"].episodes == sum(m.episodes for m in mine) > 0
        assert r["stats"].interventions == sum(m.interventions for m in mine)
        assert r["stats"].workspaces == 512
    assert cli.main(["stats", str(gpu_sweep), "--variant", "td3", "--no-paper"]) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| td3 |")][0]
    mean, half = np.mean(rows[2]["ratio_per_seed"]), t95(1) * np.std(rows[2]["ratio_per_seed"], ddof=1) / 2 ** .5
    assert f"| {100 * mean:.2f}% +- {100 * half:.2f} |" in line
