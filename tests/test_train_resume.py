"""Exact resume after SIGKILL, and demonstrations that survive a resume, on the tiny training run (the trainer is
conftest.py's tiny_trainer, shared with test_train.py in one process)."""
import json
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from findjax.train.config import ConfigError
from tiny_run import NO_EVAL, TINY, records, subprocess_env, without_clock


@pytest.fixture(scope="module")
def trainer(tiny_trainer):
    return tiny_trainer  # conftest.py: one per process, shared with the other file of the tiny run


def test_resume_after_sigkill_is_bit_identical(trainer, tmp_path, capsys):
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

    assert without_clock(records(out / "metrics.jsonl")) == without_clock(records(ref_out / "metrics.jsonl"))

    # the command line's --resume reaches the same checks: a changed configuration is refused, naming the section
    # (in this process: the refusal comes before anything is traced, and a process start costs ~10 s here)
    from findjax import cli

    assert cli.main(cmd[3:] + ["--set", "run.chunks=4", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "differs" in err and "run" in err, err[-2000:]


def test_demonstrations_fill_the_offline_half_and_survive_resume(trainer, expert_recording, tmp_path):
    """``run.demos``: a LeRobot v3.0 dataset of scripted-expert episodes (conftest.py's recording, one per task),
    their base actions relabelled by the run's base policy at the demonstrator's phase, in every member's offline
    buffer; the actor's BC term reads them; a resumed run gets the buffer back from its checkpoint (the dataset is
    gone by then) without reading the dataset again."""
    import shutil

    from findjax.io import demos as DS
    from findjax.train import run

    eps = expert_recording[0]
    data = tmp_path / "expert"
    DS.save_demos(data, eps)
    over = TINY + [f"run.demos=\"{data}\"", "run.eval_rollouts=0", "run.eval_every=0", "hparams.bc_weight=1"]
    with pytest.raises(ConfigError, match="run.demos"):
        run.run("cpu", TINY + [f"run.demos=\"{tmp_path / 'nothing'}\""], out=str(tmp_path / "bad"), quiet=True,
                trainer=trainer)
    out = tmp_path / "demos"
    s1 = run.run("cpu", over, out=str(out), quiet=True, trainer=trainer, stop_after_chunks=1)
    info = json.loads((out / "demos.json").read_text())
    n = sum(len(e["next.done"]) for e in eps)
    assert info["source"] == str(data) and info["episodes"] == len(eps) >= 7  # an unstable start may drop one
    assert info["capacity"] == 4096 and info["transitions"] == n and 7 * 50 < n <= 4096
    off = s1["state"].offline
    assert int(off.size[0]) == n and int(off.refused[0]) == 0
    base, act = np.asarray(off.data.base_action[0, :n]), np.asarray(off.data.action[0, :n])
    np.testing.assert_array_equal(act, np.concatenate([e["action"] for e in eps]))  # in dataset order
    # relabelled by the imperfect base at the expert's phase: apart by its few-cm offsets, not by whole waypoints
    gap = np.linalg.norm(base[:, :3] - act[:, :3], axis=-1)
    assert 0.002 < np.median(gap) < 0.04, np.median(gap)
    # the gripper commands agree except where the base releases early (out of phase, on 16 CPU demonstrations,
    # they agreed on 61 % of the steps; in phase on 98 %)
    agree = np.mean((base[:, 7] > 0.5) == (act[:, 7] > 0.5))
    assert agree > 0.8, agree
    shutil.rmtree(data)  # resuming must not read the dataset again (it would refuse the missing path): the buffer
    s2 = run.run("cpu", over, out=str(out), quiet=True, trainer=trainer, resume=True)  # is in the checkpoint
    assert s2["chunks_done"] == 3 and int(s2["state"].offline.size[0]) == n
    np.testing.assert_array_equal(np.asarray(s2["state"].offline.data.action[0, :n]), act)
    bc = [r["learner/bc"] for r in records(out / "metrics.jsonl") if r.get("learner/bc") is not None]
    assert bc and np.all(np.isfinite(bc)) and max(bc) > 0


def test_demos_per_task_records_with_the_trainers_workspace(trainer, expert_recording, monkeypatch):
    """``run.demos_per_task``: prepare_demos records n per task with the run's workspace on 8 x ceil(1.15 n)
    workspaces (one round at the expert's ~97 % success), keyed by the run's seed; the recorder itself is
    test_demos.py's (here it hands back conftest.py's recording instead of running the simulator again)."""
    from findjax.policy import record as REC
    from findjax.train import run

    calls = []

    def record(ws, key, n, **kw):
        calls.append((ws, np.asarray(key), n, kw))
        return expert_recording[0], expert_recording[1]

    monkeypatch.setattr(REC, "record_demos", record)
    res = run.resolve_run("cpu", TINY + ["run.demos_per_task=3", "run.seed=4"])
    res2, buf, info = run.prepare_demos(res, trainer)
    (ws, key, n, kw), = calls
    assert ws is trainer.ws and n == 3 and kw == {"num_workspaces": 8 * 4, "return_stats": True}
    want = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(4), run.DEMO_STREAM), 0)
    np.testing.assert_array_equal(key, np.asarray(want))
    assert info["source"] == "scripted expert, 3 per task" and info["episodes"] == len(expert_recording[0])
    assert int(buf.size) == info["transitions"] and res2.train.offline_capacity == 4096
