"""Exact resume after SIGKILL, and demonstrations that survive a resume, on the tiny training run (its own file,
so that the two test processes run it beside test_train.py)."""
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from findjax.train.config import ConfigError
from tiny_run import NO_EVAL, TINY, make_trainer, records, subprocess_env


@pytest.fixture(scope="module")
def trainer():
    return make_trainer()


def test_resume_after_sigkill_is_bit_identical(trainer, tmp_path):
    from findjax.io.checkpoint import load_checkpoint
    from findjax.train import run

    # the uninterrupted reference, in this process; without evaluation the module's chunk program is the same
    ref_out = tmp_path / "ref"
    ref_summary = run.run("cpu", NO_EVAL, out=str(ref_out), quiet=True, trainer=trainer)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "findjax.cli", "train", "--out", str(out)] + \
        [a for kv in NO_EVAL for a in ("--set", kv)]
    proc = subprocess.Popen(cmd, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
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
    run.run("cpu", NO_EVAL, out=str(out), resume=True, quiet=True, trainer=trainer)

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

    assert strip(records(out / "metrics.jsonl")) == strip(records(ref_out / "metrics.jsonl"))

    # the command line's --resume reaches the same checks: a changed configuration is refused, naming the section
    r = subprocess.run(cmd + ["--set", "run.chunks=4", "--resume"], env=subprocess_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode != 0 and "differs" in r.stdout + r.stderr and "run" in r.stdout + r.stderr, r.stderr[-2000:]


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
    bc = [r["learner/bc"] for r in records(out / "metrics.jsonl") if r.get("learner/bc") is not None]
    assert bc and np.all(np.isfinite(bc)) and max(bc) > 0
