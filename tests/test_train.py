"""A tiny training run end to end on CPU, config errors, and exact resume after SIGKILL."""
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from findjax.train.config import ConfigError, parse_overrides, resolve

# small enough to compile once and run in seconds: 4 workspaces, chunks of 100 steps, a tiny learner
TINY = [
    "run.chunks=3", "run.eval_rollouts=1", "run.eval_every=800", "run.checkpoint_every=1",
    "train.num_workspaces=4", "train.chunk_steps=100", "train.min_online=64",
    "train.learner.hidden=[32,32]", "train.learner.batch_size=32", "train.learner.utd=2",
    "train.learner.actor_every=2", "train.offline_capacity=4096",
]
# (an offline buffer of one size for every run here, with demonstrations or without: one chunk program)


# the resume test's killed process runs without the independent evaluation: it traces only the chunk
NO_EVAL = TINY + ["run.eval_rollouts=0", "run.eval_every=0"]


@pytest.fixture(scope="module")
def trainer():
    from findjax.train import run

    return run.Trainer(run.resolve_run("cpu", TINY), 1)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, trainer):
    from findjax.train import run

    out = tmp_path_factory.mktemp("train") / "ref"
    summary = run.run("cpu", TINY, out=str(out), quiet=True, trainer=trainer)
    return out, summary


def _records(path):
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def test_tiny_training_end_to_end(reference):
    out, summary = reference
    assert {p.name for p in out.iterdir()} >= {"config.json", "metrics.jsonl", "evals.jsonl", "summary.json",
                                                "checkpoints"}
    recs = _records(out / "metrics.jsonl")
    assert [r["chunk"] for r in recs] == [0, 1, 2]
    assert [r["online_steps"] for r in recs] == [400, 800, 1200]  # 4 workspaces x 100 steps per chunk
    last = recs[-1]
    assert last["critic_updates"] > 0, "the learner never updated"
    assert last["online_replay"] > 64 and last["refused_transitions"] == 0
    assert last["episodes"] > 0
    losses = [v for r in recs for k, v in r.items() if k.startswith("learner/")]
    assert losses and np.all(np.isfinite(losses))
    # evaluations: at the start (the base policy), when 800 online steps are crossed, and at the end
    evals = _records(out / "evals.jsonl")
    assert [e["online_steps"] for e in evals] == [0, 800, 1200]
    for e in evals:
        rates = {k.split("/")[1]: v for k, v in e.items() if k.startswith("success/")}
        counts = {k.split("/")[1]: v for k, v in e.items() if k.startswith("episodes/")}
        assert len(rates) == 8 and set(rates) == set(counts) and all(0 <= v <= 1 for v in rates.values())
        assert e["mean_success"] == pytest.approx(np.mean(list(rates.values())))
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["train"]["num_workspaces"] == 4 and cfg["run"]["chunks"] == 3
    assert cfg["conventions"]["critic_updates_per_transition"] == pytest.approx(2 / 4)
    st = summary["state"]
    assert int(st.env_steps[0]) == 300


def test_config_errors_name_the_field():
    cases = {
        "train.window=0": "window",
        "loop.eps=0": "loop.eps",
        "loop.eps=1.5": "loop.eps",
        "train.learner.nosuch=1": "train.learner.nosuch",
        "hparams.gamma=1.0": "hparams.gamma",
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


def _env():
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def test_resume_after_sigkill_is_bit_identical(trainer, tmp_path):
    import copy

    from findjax.io.checkpoint import load_checkpoint
    from findjax.train import run

    # the uninterrupted reference, in this process; without evaluation the module's chunk program is the same
    no_eval = copy.copy(trainer)
    no_eval.evaluate = None
    ref_out = tmp_path / "ref"
    ref_summary = run.run("cpu", NO_EVAL, out=str(ref_out), quiet=True, trainer=no_eval)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "findjax.cli", "train", "--out", str(out)] + \
        [a for kv in NO_EVAL for a in ("--set", kv)]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    ckpt1 = out / "checkpoints" / "ckpt_0000000001.npz"
    t0 = time.time()
    while not ckpt1.exists():
        assert proc.poll() is None, proc.stdout.read().decode()[-3000:]
        assert time.time() - t0 < 600, "no first checkpoint within 10 minutes"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # in chunk 2 or while its checkpoint is written
    proc.wait()
    assert not (out / "checkpoints" / "ckpt_0000000003.npz").exists()

    # resume here, with this module's compiled chunk (the CLI's --resume calls the same run.run(resume=True));
    # a third process would spend a minute tracing the same program again
    run.run("cpu", NO_EVAL, out=str(out), resume=True, quiet=True, trainer=no_eval)

    like = {"state": ref_summary["state"]}
    a, meta_a = load_checkpoint(ref_out / "checkpoints" / "ckpt_0000000003.npz", like=like)
    b, meta_b = load_checkpoint(out / "checkpoints" / "ckpt_0000000003.npz", like=like)
    import jax

    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert meta_a["windows"] == meta_b["windows"]

    def strip(rs):
        return [{k: v for k, v in r.items() if k not in ("time", "chunk_s", "env_steps_per_s", "eval_s")}
                for r in rs]

    assert strip(_records(out / "metrics.jsonl")) == strip(_records(ref_out / "metrics.jsonl"))

    # the command line's --resume reaches the same checks: a changed configuration is refused, naming the section
    r = subprocess.run(cmd + ["--set", "run.chunks=4", "--resume"], env=_env(), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode != 0 and "differs" in r.stdout + r.stderr and "run" in r.stdout + r.stderr, r.stderr[-2000:]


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
    assert fe["online_steps"] == 800 and fe["chunks_done"] == 2 and fe["chunks_planned"] == 3
    m = fe["members"][0]
    assert m["mean_success"] == pytest.approx(np.mean(list(m["success"].values())))
    s2 = run.run("cpu", over, out=str(out), quiet=True, trainer=trainer, resume=True)
    assert s2["chunks_done"] == 3 and not s2["stopped_by_budget"]
    assert [r["chunk"] for r in _records(out / "metrics.jsonl")] == [0, 1, 2]
    assert json.loads((out / "final_eval.json").read_text())["online_steps"] == 1200


def test_demonstrations_fill_the_offline_half_and_survive_resume(trainer, tmp_path):
    """``run.demos_per_task``: scripted-expert demonstrations recorded at the start, their base actions relabelled
    by the run's base policy at the demonstrator's phase, in every member's offline buffer; the actor's BC term
    reads them; a resumed run gets the buffer back from its checkpoint without recording again."""
    from findjax.policy import demos as D
    from findjax.train import run

    over = TINY + ["run.demos_per_task=1", "run.eval_rollouts=0", "run.eval_every=0", "hparams.bc_weight=1"]
    with pytest.raises(ConfigError, match="run.demos"):
        run.run("cpu", over + [f"run.demos=\"{tmp_path / 'nothing'}\""], out=str(tmp_path / "bad"), quiet=True,
                trainer=trainer)
    out = tmp_path / "demos"
    s1 = run.run("cpu", over, out=str(out), quiet=True, trainer=trainer, stop_after_chunks=1)
    info = json.loads((out / "demos.json").read_text())
    assert info["episodes"] == 8 and info["capacity"] == 4096 and 8 * 50 < info["transitions"] <= 4096
    assert [r["episodes"] for r in info["per_task"]] == [1] * 8
    off = s1["state"].offline
    n = info["transitions"]
    assert int(off.size[0]) == n and int(off.refused[0]) == 0
    base, act = np.asarray(off.data.base_action[0, :n]), np.asarray(off.data.action[0, :n])
    # relabelled by the imperfect base at the expert's phase: apart by its few-cm offsets, not by whole waypoints
    gap = np.linalg.norm(base[:, :3] - act[:, :3], axis=-1)
    assert 0.002 < np.median(gap) < 0.04, np.median(gap)
    # the gripper commands agree except where the base releases early (out of phase, on 16 CPU demonstrations,
    # they agreed on 61 % of the steps; in phase on 98 %)
    agree = np.mean((base[:, 7] > 0.5) == (act[:, 7] > 0.5))
    assert agree > 0.8, agree
    traces = D._TRACES["record"]
    s2 = run.run("cpu", over, out=str(out), quiet=True, trainer=trainer, resume=True)
    assert D._TRACES["record"] == traces, "resuming recorded the demonstrations again"
    assert s2["chunks_done"] == 3 and int(s2["state"].offline.size[0]) == n
    np.testing.assert_array_equal(np.asarray(s2["state"].offline.data.action[0, :n]), act)
    bc = [r["learner/bc"] for r in _records(out / "metrics.jsonl") if r.get("learner/bc") is not None]
    assert bc and np.all(np.isfinite(bc)) and max(bc) > 0


def test_eval_stats_plots_and_notebook_on_the_tiny_run(reference, trainer, tmp_path):
    from findjax.agent.stats import stats_from_run
    from findjax.train import run

    out, summary = reference
    # the last checkpoint evaluates on fresh keys
    ev = run.evaluate_checkpoint(str(out), trainer=trainer, seed=0)
    assert ev["checkpoint_chunk"] == 3 and len(ev["members"]) == 1
    assert 0.0 <= ev["members"][0]["mean_success"] <= 1.0
    # Table 1 from the run's episode records agrees with the run's own counters
    st = stats_from_run(str(out))
    last = _records(out / "metrics.jsonl")[-1]
    assert st.episodes == last["episodes"]
    assert st.interventions == sum(v for k, v in last.items() if k.startswith("interventions/"))
    # the analysis notebook runs on the run folder and draws the figures
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(str(pathlib.Path(__file__).parent.parent / "notebooks" / "analysis.ipynb"), as_version=4)
    os.environ["FINDJAX_RUN"] = str(out)
    try:
        NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    finally:
        os.environ.pop("FINDJAX_RUN", None)
    for name in ("learning_curves.png", "task_sampling.png", "per_task.png"):
        assert (out / "figures" / name).stat().st_size > 1000


def test_sweep_table_reads_the_run_folder_and_its_archive(reference, tmp_path, capsys):
    """experiments/sweep_table.py (the RESULTS.md sweep tables) on the tiny run: a column per requested
    evaluation, the last evaluations' mean, the last chunk's mean Q and executed correction; the same from a .tgz."""
    import importlib.util
    import tarfile

    out, _ = reference
    spec = importlib.util.spec_from_file_location(
        "sweep_table", pathlib.Path(__file__).parent.parent / "experiments" / "sweep_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main([str(out), "--at", "0,800", "--last", "2"]) == 0
    text = capsys.readouterr().out
    head, rule, row = text.strip().splitlines()
    assert [c.strip() for c in head.strip("|").split("|")] == [
        "variant", "seeds", "0", "800", "1200", "mean of the last 2 points", "mean Q", "executed correction"]
    evals = [e["mean_success"] for e in _records(out / "evals.jsonl")]
    last_metrics = _records(out / "metrics.jsonl")[-1]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == json.loads((out / "config.json").read_text())["members"][0]["variant"] and cells[1] == "1"
    assert [float(c) for c in cells[2:5]] == pytest.approx(evals, abs=5e-4)
    assert float(cells[-3]) == pytest.approx(np.mean(evals[-2:]), abs=5e-4)
    assert float(cells[-2]) == pytest.approx(last_metrics["learner/q_mean"], abs=5e-4)
    assert float(cells[-1]) == pytest.approx(last_metrics["residual_norm"], abs=5e-4)
    arch = tmp_path / "run.tgz"
    with tarfile.open(arch, "w:gz") as tf:
        tf.add(out, arcname="run")
    assert mod.main([str(arch), "--at", "0,800", "--last", "2"]) == 0
    assert capsys.readouterr().out == text
    with pytest.raises(SystemExit, match="--last"):
        mod.main([str(out), "--last", "0"])
