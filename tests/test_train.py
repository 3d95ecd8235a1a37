"""A tiny training run end to end on CPU: its files and schedules, config errors, evaluation of a checkpoint,
Table 1, the analysis notebook, the sweep table and a time budget. Resume after SIGKILL and demonstrations:
test_train_resume.py."""
import json
import os
import pathlib
import time

import numpy as np
import pytest

from findjax.tasks import TIME_LIMIT
from findjax.train.config import ConfigError, parse_overrides, resolve
from tiny_run import TINY, records, without_clock


@pytest.fixture(scope="module")
def trainer(tiny_trainer):
    return tiny_trainer  # conftest.py: one per process, shared with the other file of the tiny run


@pytest.fixture(scope="module")
def reference(tmp_path_factory, trainer):
    from findjax.train import run

    out = tmp_path_factory.mktemp("train") / "ref"
    summary = run.run("cpu", TINY, out=str(out), quiet=True, trainer=trainer)
    return out, summary


def test_tiny_training_end_to_end(reference):
    out, summary = reference
    assert {p.name for p in out.iterdir()} >= {"config.json", "metrics.jsonl", "evals.jsonl", "summary.json",
                                                "checkpoints"}
    recs = records(out / "metrics.jsonl")
    assert [r["chunk"] for r in recs] == [0, 1, 2]
    assert [r["online_steps"] for r in recs] == [200, 400, 600]  # 4 workspaces x 50 steps per chunk
    last = recs[-1]
    assert last["critic_updates"] > 0, "the learner never updated"
    assert last["online_replay"] > 64 and last["refused_transitions"] == 0
    assert last["episodes"] > 0
    losses = [v for r in recs for k, v in r.items() if k.startswith("learner/")]
    assert losses and np.all(np.isfinite(losses))
    # evaluations: at the start (the base policy), when 400 online steps are crossed, and at the end
    evals = records(out / "evals.jsonl")
    assert [e["online_steps"] for e in evals] == [0, 400, 600]
    for e in evals:
        rates = {k.split("/")[1]: v for k, v in e.items() if k.startswith("success/")}
        counts = {k.split("/")[1]: v for k, v in e.items() if k.startswith("episodes/")}
        assert len(rates) == 8 and set(rates) == set(counts) and all(0 <= v <= 1 for v in rates.values())
        assert e["mean_success"] == pytest.approx(np.mean(list(rates.values())))
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["train"]["num_workspaces"] == 4 and cfg["run"]["chunks"] == 3
    assert cfg["conventions"]["critic_updates_per_transition"] == pytest.approx(2 / 4)
    assert all(r["compile_s"] >= 0 and r["chunk_s"] > 0 for r in recs)  # throughput is over chunk_s: no compile
    st = summary["state"]
    assert int(st.env_steps[0]) == 150


def test_update_schedule_and_replay_ratio_bookkeeping_are_exact(reference):
    """config.json states the schedule (4 workspaces, batch 32, UTD 2 every step: 2 critic updates per vectorised
    step, 0.5 per transition, replay ratio 2 x 32 / 4 = 16, 564 B a row); every chunk's record counts the rows
    the learner sampled (critic updates x batch) against the transitions inserted; once the learner runs every
    step, a chunk of 50 steps adds exactly 100 critic updates and 3,200 sampled rows."""
    out, summary = reference
    sch = json.loads((out / "config.json").read_text())["conventions"]["schedule"]
    assert sch["critic_updates_per_vectorised_step"] == 2 and sch["critic_updates_per_transition"] == 0.5
    assert sch["replay_ratio"] == 16 and sch["batch_rows"] == 32 and sch["bytes_per_transition"] == 564
    recs = records(out / "metrics.jsonl")
    for r in recs:
        assert r["rows_sampled"] == r["critic_updates"] * 32
        assert r["replay_ratio_so_far"] == pytest.approx(r["rows_sampled"] / r["online_inserted"])
        assert r["online_inserted"] <= r["online_steps"]
    d_upd = recs[2]["critic_updates"] - recs[1]["critic_updates"]
    d_ins = recs[2]["online_inserted"] - recs[1]["online_inserted"]
    assert d_upd == 100 and recs[2]["rows_sampled"] - recs[1]["rows_sampled"] == 3200 and 0 < d_ins <= 200
    st = summary["state"]
    assert int(st.learner.step[0]) == 2 * int(st.updates[0]) == recs[-1]["critic_updates"]


def test_scale_preset_states_its_schedule():
    """The scale preset: one member of 4096 workspaces, batch 8192, 10 critic and 1 actor update per vectorised
    step, replay ratio 20 (the gpu preset's), K = 1024 judged outcomes per task, 2M rows of 564 B."""
    from findjax.train import fused

    res = resolve("scale")
    assert res.run.seeds == 1 and res.train.num_workspaces == 4096
    sch = fused.schedule(res.train)
    assert sch["replay_ratio"] == 20 == fused.schedule(resolve("gpu").train)["replay_ratio"]
    assert sch["critic_updates_per_vectorised_step"] == 10 and sch["actor_updates_per_vectorised_step"] == 1
    assert sch["curriculum_window_per_task"] == 1024 and sch["batch_rows"] == 8192
    assert res.train.online_capacity * sch["bytes_per_transition"] == 1_128_000_000


def test_a_replay_that_cannot_fit_fails_at_start_with_its_numbers(tmp_path):
    from findjax.train import run

    out = tmp_path / "huge"
    with pytest.raises(ValueError, match=r"replay does not fit: online \(1 x 2,000,000,000\) 2,000,000,000 rows "
                                         r"x 564 B = 1050.53 GiB"):
        run.run("cpu", TINY + ["train.online_capacity=2000000000"], out=str(out), quiet=True)
    assert not out.exists()


def test_chunk_episodes_leave_untasked_episodes_out_of_windows_and_counts():
    """An episode with task -1 (nothing marked feasible, e.g. under the feasibility study's false-infeasible
    noise) is counted on its own; the window, the per-task counts and the oracle's rate see only real tasks."""
    from findjax.train.run import chunk_episodes

    # 3 steps x 4 workspaces; ends: (0, 1) stack judged 1, (1, 0) untasked judged 0, (1, 3) stack judged 0,
    # (2, 2) open_drawer judged 1 but the oracle says 0
    ended = np.zeros((3, 4), bool)
    task = np.full((3, 4), 5, np.int32)
    judged, oracle = np.zeros((3, 4), np.float32), np.zeros((3, 4), bool)
    for (t, w), k, j, o in [((0, 1), 2, 1, True), ((1, 0), -1, 0, False), ((1, 3), 2, 0, False),
                            ((2, 2), 4, 1, False)]:
        ended[t, w], task[t, w], judged[t, w], oracle[t, w] = True, k, j, o
    task[0, 0] = -1  # a step that did not end: ignored whatever its task
    rec, window = chunk_episodes(ended, task, judged, oracle, [0, 0, 1], k=4)
    assert rec["episodes_this_chunk"] == 3 and rec["untasked_episodes_this_chunk"] == 1
    assert rec["tasks_sampled"] == [0, 0, 2, 0, 1, 0, 0, 0]
    assert rec["oracle_success_this_chunk"] == pytest.approx(1 / 3)
    assert window == [1, 1, 0, 1]  # the last 4 of [0, 0, 1] + [1, 0, 1], in time-major order
    none, same = chunk_episodes(ended & (task < 0), task, judged, oracle, [1], k=4)
    assert none == {"episodes_this_chunk": 0, "untasked_episodes_this_chunk": 1,
                    "oracle_success_this_chunk": None, "tasks_sampled": [0] * 8} and same == [1]


def test_config_errors_name_the_field():
    cases = {
        "train.window=0": "train.window: a positive integer",  # the field as typed, not the class's name
        "loop.eps=0": "loop.eps",
        "loop.eps=1.5": "loop.eps",
        "train.learner.nosuch=1": "train.learner.nosuch",
        "hparams.gamma=1.0": "hparams.gamma",
        "hparams.gripper_scale=-1": "hparams.gripper_scale",
        "train.num_workspaces=2.5": "train.num_workspaces",
        "run.eval_rollouts=-1": "run.eval_rollouts",
        "train.sim.matmul_precision=\"fast\"": "matmul_precision",
    }
    for item, field in cases.items():
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            resolve("cpu", parse_overrides([item]))
    with pytest.raises(ConfigError, match="preset"):
        resolve("tpu")
    with pytest.raises(ConfigError, match="section"):
        parse_overrides(["eps=0.1"])


def test_existing_run_folder_is_not_overwritten(reference):
    from findjax.train import run

    out, _ = reference
    with pytest.raises(ConfigError, match="already holds a run"):
        run.run("cpu", TINY, out=str(out), quiet=True)


def test_one_member_runs_the_vmapped_computation():
    """A run of one member skips the outer vmap (run._over_members): the same outputs as jax.vmap over a member
    axis of one, for pytree arguments with an absent (None) one, a leading axis given back on every output leaf."""
    import jax
    import jax.numpy as jnp

    from findjax.train import run

    def f(state, key, extra):
        assert extra is None
        x = state["x"] @ state["w"] + jax.random.normal(key, (3,))
        return {"y": x, "s": jnp.sum(x)}, state["w"].T

    k = jax.random.split(jax.random.PRNGKey(0), 2)
    args = ({"x": jax.random.normal(k[0], (1, 4)), "w": jax.random.normal(k[1], (1, 4, 3))},
            jax.random.split(jax.random.PRNGKey(1), 1), None)
    got, want = jax.jit(run._over_members(f))(*args), jax.jit(jax.vmap(f))(*args)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert a.shape == b.shape and a.shape[0] == 1
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


def test_a_shared_trainer_must_fit_the_run(trainer, tmp_path):
    """A trainer passed in (tests share one) is checked against the run: its evaluator's size, its members."""
    from findjax.train import run

    with pytest.raises(ValueError, match="eval_rollouts=2"):
        run.run("cpu", TINY + ["run.eval_rollouts=2"], out=str(tmp_path / "a"), quiet=True, trainer=trainer)
    with pytest.raises(ValueError, match="members"):
        run.run("cpu", TINY, out=str(tmp_path / "b"), quiet=True, trainer=trainer, variants={"x": {}, "y": {}})
    with pytest.raises(ValueError, match="train configuration"):
        run.run("cpu", TINY + ["train.num_workspaces=8"], out=str(tmp_path / "c"), quiet=True, trainer=trainer)
    assert not any((tmp_path / d).exists() for d in "abc")


def test_evaluations_pair_variants_on_the_seed_index():
    """The final and the checkpoint evaluations key a member by its seed index, as training's evaluations do, so
    variants of one seed are evaluated on the same layouts (a paired comparison) and the seeds on different ones."""
    import jax

    from findjax.train import run

    class Seen(Exception):
        pass

    class Keys:
        def evaluate(self, keys, params, hp):
            self.keys = np.asarray(keys)
            raise Seen

    rows = [{"variant": v, "seed_index": j} for v in ("full", "no_gate") for j in range(2)]
    t = Keys()
    with pytest.raises(Seen):
        run.evaluate_members(None, rows, None, None, rollouts=2, seed=7, trainer=t)
    want = [np.asarray(jax.random.fold_in(jax.random.PRNGKey(7), j)) for j in (0, 1, 0, 1)]
    np.testing.assert_array_equal(t.keys, np.stack(want))
    assert not np.array_equal(t.keys[0], t.keys[1])


def test_time_budget_stops_resumably_and_still_evaluates(trainer, tmp_path):
    """A deadline already passed: two chunks run (the first one's time is mostly its compile, so the second is
    the first whose time can be judged), a checkpoint is written at the stop, the final evaluation (here the run's
    own evaluator size, so nothing new compiles) still runs and is labelled with the online steps reached, and the
    run resumes to its end."""
    from findjax.train import run

    over = TINY + ["run.final_eval_rollouts=1", "run.checkpoint_every=0"]
    out = tmp_path / "budget"
    s = run.run("cpu", over, out=str(out), quiet=True, trainer=trainer, deadline=time.monotonic())
    assert s["stopped_by_budget"] and s["chunks_done"] == 2
    assert (out / "checkpoints" / "ckpt_0000000002.npz").exists()
    fe = json.loads((out / "final_eval.json").read_text())
    assert fe["online_steps"] == 400 and fe["chunks_done"] == 2 and fe["chunks_planned"] == 3
    m = fe["members"][0]
    assert m["mean_success"] == pytest.approx(np.mean(list(m["success"].values())))
    s2 = run.run("cpu", over, out=str(out), quiet=True, trainer=trainer, resume=True)
    assert s2["chunks_done"] == 3 and not s2["stopped_by_budget"]
    assert [r["chunk"] for r in records(out / "metrics.jsonl")] == [0, 1, 2]
    assert json.loads((out / "final_eval.json").read_text())["online_steps"] == 600


def test_eval_stats_plots_and_notebook_on_the_tiny_run(reference, trainer, tmp_path):
    from findjax.analysis.table1 import stats_from_run
    from findjax.train import run

    out, summary = reference
    # the last checkpoint evaluates on fresh keys
    ev = run.evaluate_checkpoint(str(out), trainer=trainer, seed=0)
    assert ev["checkpoint_chunk"] == 3 and len(ev["members"]) == 1
    assert 0.0 <= ev["members"][0]["mean_success"] <= 1.0
    # traced values overridden at evaluation: with residual_scale 0 every checkpoint is the base policy, so two
    # checkpoints give the same result on the same keys. These two run at full length (the trainer's evaluator
    # program to the longest time limit instead of tiny_run.EVAL_HORIZON), where the base succeeds: the same
    # successes, not two zeros. Shapes and unknown fields are refused by name
    seen = []
    evaluate = trainer.evaluate
    trainer.evaluate = lambda k, p, hp: seen.append(np.asarray(hp.residual_scale)) or evaluate(
        k, p, hp, horizon=max(TIME_LIMIT))
    try:
        base3 = run.evaluate_checkpoint(str(out), trainer=trainer, seed=0, overrides=["hparams.residual_scale=0"])
        base2 = run.evaluate_checkpoint(str(out), step=2, trainer=trainer, seed=0,
                                        overrides={"hparams": {"residual_scale": 0.0}})
    finally:
        trainer.evaluate = evaluate
    assert len(seen) == 2 and all(np.all(x == 0.0) for x in seen)  # the override reached the evaluator's hparams
    assert base3["checkpoint_chunk"] == 3 and base2["checkpoint_chunk"] == 2
    assert base3["overrides"] == {"hparams": {"residual_scale": 0}}
    assert base3["members"][0]["success"] == base2["members"][0]["success"]
    assert sum(base3["members"][0]["success"].values()) >= 1, base3["members"][0]["success"]
    with pytest.raises(ValueError, match="horizon 401"):
        trainer.evaluate(None, None, None, horizon=max(TIME_LIMIT) + 1)
    with pytest.raises(ConfigError, match="train"):
        run.evaluate_checkpoint(str(out), trainer=trainer, overrides=["train.num_workspaces=4"])
    with pytest.raises(ConfigError, match="gate_onn"):
        run.evaluate_checkpoint(str(out), trainer=trainer, overrides=["hparams.gate_onn=0"])
    # Table 1 from the run's episode records agrees with the run's own counters
    st = stats_from_run(str(out))
    last = records(out / "metrics.jsonl")[-1]
    assert st.episodes == last["episodes"]
    assert st.interventions == sum(v for k, v in last.items() if k.startswith("interventions/"))
    # the analysis notebook runs on the run folder and draws the figures
    import nbformat
    from nbclient import NotebookClient

    root = pathlib.Path(__file__).parent.parent
    nb = nbformat.read(str(root / "notebooks" / "analysis.ipynb"), as_version=4)
    # the kernel inherits this environment; the checkout goes first on its path, so the notebook imports the
    # findjax under test even where the package is not installed (or an editable install points elsewhere)
    saved = {k: os.environ.get(k) for k in ("FINDJAX_RUN", "PYTHONPATH")}
    saved["PWD"] = os.environ.get("PWD")
    os.environ["FINDJAX_RUN"] = os.path.relpath(out)  # relative to where "Jupyter" starts; the kernel runs elsewhere
    os.environ["PWD"] = os.getcwd()
    os.environ["PYTHONPATH"] = os.pathsep.join([str(root)] + ([saved["PYTHONPATH"]] if saved["PYTHONPATH"] else []))
    try:
        NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    for name in ("learning_curves.png", "task_sampling.png", "per_task.png"):
        assert (out / "figures" / name).stat().st_size > 1000


def test_plot_prints_strict_json_and_train_ends_in_a_summary_for_people(reference, tmp_path, capsys):
    from findjax import cli

    out, summary = reference
    assert cli.main(["plot", str(out), "--out", str(tmp_path / "fig")]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(("{", "[")))  # after the figures' paths
    table = "\n".join(lines[start:])

    def no_nan(c):
        raise AssertionError(f"plot printed {c}: not JSON")

    json.loads(table, parse_constant=no_nan)
    lines = cli.train_summary(summary).splitlines()
    assert lines[0].startswith(f"run folder: {out} (3 chunks")
    assert "base policy" in lines[1] and "trained" in lines[1] and "-" not in lines[1].split("base policy")[1][:3]
    assert any(f"findjax plot {out}" in ln for ln in lines) and any(f"findjax stats {out}" in ln for ln in lines)
    assert any(f"findjax notebook {out}" in ln for ln in lines) and not any("{" in ln for ln in lines)


def _snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_resume_of_a_finished_run_leaves_it_as_it_was(reference, trainer, tmp_path, capsys):
    import shutil

    from findjax.train import run

    src, _ = reference
    out = tmp_path / "done"
    shutil.copytree(src, out)
    before = _snapshot(out)
    s = run.run("cpu", TINY, out=str(out), resume=True, trainer=trainer)
    assert "already finished its 3 chunks" in capsys.readouterr().out
    assert _snapshot(out) == before  # summary.json keeps its last_metrics and last_eval
    assert s["already_finished"] and s["last_metrics"] and s["last_eval"] and s["chunks_done"] == 3


def test_resume_falls_back_from_a_corrupted_checkpoint(reference, trainer, tmp_path, capsys):
    """A bad CRC in the newest checkpoint: the run resumes from the one before, says which file it skipped, and
    ends where the uninterrupted run ended."""
    import shutil
    import zipfile

    from findjax.train import run

    src, _ = reference
    out = tmp_path / "bad_crc"
    shutil.copytree(src, out)
    ck = out / "checkpoints" / "ckpt_0000000003.npz"
    raw = bytearray(ck.read_bytes())
    with zipfile.ZipFile(ck) as z:
        info = z.getinfo("leaf_00001.npy")
    raw[info.header_offset + 30 + len(info.filename) + len(info.extra) + info.file_size - 1] ^= 0xFF
    ck.write_bytes(bytes(raw))
    run.run("cpu", TINY, out=str(out), resume=True, trainer=trainer)
    printed = capsys.readouterr().out
    assert "skipped unreadable checkpoint(s) ckpt_0000000003.npz (" in printed
    assert "continuing from ckpt_0000000002.npz" in printed

    assert without_clock(records(out / "metrics.jsonl")) == without_clock(records(src / "metrics.jsonl"))


def test_sweep_table_reads_the_run_folder_and_its_archive(reference, tmp_path, capsys):
    """experiments/sweep_table.py (the sweep tables of experiments/NOTES.md) on the tiny run: a column per requested
    evaluation, the last evaluations' mean, the last chunk's mean Q, executed correction and gate-open share; the
    same from a .tgz."""
    import importlib.util
    import tarfile

    out, _ = reference
    spec = importlib.util.spec_from_file_location(
        "sweep_table", pathlib.Path(__file__).parent.parent / "experiments" / "sweep_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main([str(out), "--at", "0,400", "--last", "2"]) == 0
    text = capsys.readouterr().out
    head, rule, row = text.strip().splitlines()
    assert [c.strip() for c in head.strip("|").split("|")] == [
        "variant", "seeds", "0", "400", "600", "mean of the last 2 points", "mean Q", "executed correction",
        "gate open"]
    evals = [e["mean_success"] for e in records(out / "evals.jsonl")]
    last_metrics = records(out / "metrics.jsonl")[-1]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == json.loads((out / "config.json").read_text())["members"][0]["variant"] and cells[1] == "1"
    assert [float(c) for c in cells[2:5]] == pytest.approx(evals, abs=5e-4)
    assert float(cells[-4]) == pytest.approx(np.mean(evals[-2:]), abs=5e-4)
    assert float(cells[-3]) == pytest.approx(last_metrics["learner/q_mean"], abs=5e-4)
    assert float(cells[-2]) == pytest.approx(last_metrics["residual_norm"], abs=5e-4)
    assert float(cells[-1]) == pytest.approx(last_metrics["gate_open"], abs=5e-4)
    assert 0.0 <= last_metrics["gate_open"] <= 1.0
    arch = tmp_path / "run.tgz"
    with tarfile.open(arch, "w:gz") as tf:
        tf.add(out, arcname="run")
    assert mod.main([str(arch), "--at", "0,400", "--last", "2"]) == 0
    assert capsys.readouterr().out == text
    with pytest.raises(SystemExit, match="--last"):
        mod.main([str(out), "--last", "0"])
    assert mod.main([str(out), "--curve"]) == 0  # one row per evaluation: process seconds, online steps, success
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in capsys.readouterr().out.splitlines()[2:]]
    rows = rows[:len(evals)]
    assert [r[0] for r in rows] == [f"{e['wall_s_process']:.0f}" for e in records(out / "evals.jsonl")]
    assert [float(r[2]) for r in rows] == pytest.approx(evals, abs=5e-4)


class _Clock:
    """A stand-in for ``time`` inside findjax.train.run: it stands still except where the trainer's programs run,
    each chunk taking ``chunk_s`` and each evaluation ``eval_s`` (so the budget's prediction is checked exactly).
    The budget reads only the clock, so after its first real call each program's result is handed back again
    (``_OUTPUTS``, shared by every clock): the cases below cost the run's bookkeeping, not its programs."""

    def __init__(self, chunk_s, eval_s):
        self.now, self.chunk_s, self.eval_s = 0.0, chunk_s, eval_s

    def perf_counter(self):
        return self.now

    monotonic = perf_counter

    def timed(self, trainer):
        clock = self

        class Timed:
            def __getattr__(self, name):
                return getattr(trainer, name)

            def chunk(self, *a):
                clock.now += clock.chunk_s
                return _once("chunk", trainer.chunk, *a)

            def evaluate(self, *a):
                clock.now += clock.eval_s
                return _once("evaluate", trainer.evaluate, *a)

        return Timed()


_OUTPUTS: dict = {}


def _once(name, fn, *args):
    if name not in _OUTPUTS:
        _OUTPUTS[name] = fn(*args)
    return _OUTPUTS[name]


@pytest.mark.parametrize("deadline, reserve, chunks_done", [(3350.0, 0.0, 3), (3350.0, 100.0, 2), (3250.0, 0.0, 2)])
def test_time_budget_predicts_the_next_chunk_and_its_evaluation(trainer, tmp_path, monkeypatch, deadline, reserve,
                                                                chunks_done):
    """Chunks of 100 s and evaluations of 1000 s on a clock that moves only with them: before the last chunk
    (t = 2200 s: evaluations at 0 and 400 online steps, two chunks) the run predicts 100 s for the chunk and
    1000 s for the evaluation due after it, so it goes on iff 3300 s <= deadline - final reserve; the reserve
    (``--final-reserve``) counts as a deadline that much earlier."""
    from findjax.train import run

    clock = _Clock(100.0, 1000.0)
    monkeypatch.setattr(run, "time", clock)
    over = TINY + ["run.final_eval_rollouts=0", "run.checkpoint_every=0"]
    s = run.run("cpu", over, out=str(tmp_path / "b"), quiet=True, trainer=clock.timed(trainer), deadline=deadline,
                final_reserve_s=reserve)
    assert s["chunks_done"] == chunks_done and s["stopped_by_budget"] == (chunks_done < 3)
    assert (tmp_path / "b" / "checkpoints" / f"ckpt_{chunks_done:010d}.npz").exists()


def test_gpu_preset_resolves_on_cpu():
    """``--preset gpu`` builds its configuration here without running: the sizes its comments and the README
    state, and a 3-variant x 5-seed study's members from it (``--seeds 5``; no program is traced)."""
    from findjax.train import run

    res = resolve("gpu")
    t, r = res.train, res.run
    assert (t.num_workspaces, t.chunk_steps, t.learner.utd, t.learner.batch_size, t.learner.hidden) == \
        (256, 100, 20, 256, (256, 256))
    assert r.chunks * t.num_workspaces * t.chunk_steps == 1_024_000
    assert (r.eval_rollouts, r.final_eval_rollouts, r.demos_per_task) == (20, 150, 50)
    assert r.chunks * t.num_workspaces * t.chunk_steps // r.eval_every + 1 == 21  # evaluation points
    rows, hp, lp = run.members_of(resolve("gpu", {"run": {"seeds": 5}}), {"full": {}, "no_curriculum": {"loop": {"use_curriculum": False}},
                                        "no_gate": {"hparams": {"gate_on": 0}}})
    assert len(rows) == 15 and hp.gate_on.shape == (15,)
    assert [bool(x) for x in lp.use_curriculum] == [True] * 5 + [False] * 5 + [True] * 5
    assert [float(x) for x in hp.gate_on] == [1.0] * 10 + [0.0] * 5


@pytest.mark.parametrize("argv, message", [
    (["--variant", "a:eps=0.1"], "section"),
    (["--variant", "a:loop.eps=1.5"], r"variant 'a'.*loop\.eps"),
    (["--variant", "a", "--variant", "b:train.num_workspaces=8"], r"variant 'b'.*hparams\.\* and loop\.\*"),
    (["--variant", "a:loop.nosuch=1"], r"loop\.nosuch"),
])
def test_sweep_variant_errors_are_named(tmp_path, capsys, argv, message):
    """``findjax sweep --variant`` errors: exit status 2 and one line naming the variant and field, before anything
    is compiled or written."""
    import re

    from findjax.cli import main

    out = tmp_path / "sweep"
    assert main(["sweep", "--out", str(out)] + argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(message, err[0]), err
    assert not out.exists()
