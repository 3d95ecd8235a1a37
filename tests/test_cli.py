"""The command line with ordinary mistakes: one line naming the file or field, exit status 2, nothing left behind;
the compilation cache, the log of XLA's messages, the notebook command. Nothing here compiles a simulator program."""
import json
import os
import sys
import time

import numpy as np
import pytest

from findjax import cli


def _fails(capsys, argv, *needles):
    """``findjax argv`` exits 2 with one line on stderr (after MJX's import notice) holding every needle."""
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith(f"findjax {argv[0]}:")]
    assert len(lines) == 1 and "Traceback" not in err, err[-3000:]
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def _run_folder(path, config=None):
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(config if config is not None else {"preset": "cpu"}))
    return path


def test_config_file_missing_or_malformed(tmp_path, capsys):
    out = tmp_path / "run"
    _fails(capsys, ["train", "--config", str(tmp_path / "nope.json"), "--out", str(out)], "nope.json",
           "no such file")
    bad = tmp_path / "bad.json"
    bad.write_text('{"train": {"num_workspaces": 8,}}')
    _fails(capsys, ["train", "--config", str(bad), "--out", str(out)], "bad.json", "not valid JSON", "line 1")
    bad.write_text("[1, 2]")
    _fails(capsys, ["train", "--config", str(bad), "--out", str(out)], "bad.json", "JSON object of sections")
    _fails(capsys, ["train", "--set", "train.window=0", "--out", str(out)], "train.window: a positive integer")
    _fails(capsys, ["train", "--fresh", "--out", str(out)], "--fresh goes with --resume")
    assert not out.exists()


def test_missing_folders_for_eval_plot_stats_and_notebook(tmp_path, capsys):
    gone = str(tmp_path / "no_such_run")
    _fails(capsys, ["eval", gone], "no_such_run", "no such folder")
    _fails(capsys, ["plot", gone], "no_such_run", "no such folder")
    _fails(capsys, ["stats", gone], "no_such_run")
    _fails(capsys, ["notebook", gone], "no_such_run", "no such folder")
    _fails(capsys, ["eval", str(tmp_path)], "not a run folder")


def test_eval_with_a_bad_set(tmp_path, capsys):
    run = _run_folder(tmp_path / "run", {"preset": "cpu", "overrides": {}, "members": [
        {"member": 0, "variant": "default", "seed_index": 0, "overrides": {}}], "train": {"offline_capacity": 1}})
    _fails(capsys, ["eval", str(run), "--set", "gate_on=0"], "gate_on=0", "section and a field")
    _fails(capsys, ["eval", str(run), "--set", "train.num_workspaces=8"], "hparams.* and loop.*")
    _fails(capsys, ["eval", str(run), "--set", "hparams.gate_onn=0"], "hparams.gate_onn")


def test_resume_without_a_usable_checkpoint_stops(tmp_path, capsys):
    run = _run_folder(tmp_path / "run")
    _fails(capsys, ["train", "--resume", "--out", str(run)], "holds no checkpoint", "--fresh")
    assert sorted(p.name for p in run.iterdir()) == ["config.json"]  # no empty checkpoints/ left behind
    ck = run / "checkpoints"
    ck.mkdir()
    (ck / "ckpt_0000000002.npz").write_bytes(b"PK\x03\x04 not a whole zip")
    _fails(capsys, ["train", "--resume", "--out", str(run)], "none of its 1 checkpoint file(s) can be read",
           "--fresh")
    # a new run into a folder whose checkpoints cannot be read still counts as an existing run
    _fails(capsys, ["train", "--out", str(run)], "already holds a run")


def test_corrupted_parquet_is_one_line_and_leaves_no_folder(tmp_path, capsys):
    from findjax.io import demos as DS
    from findjax.policy import record as REC
    from findjax.sim import scene as L

    n, T = 2, 6
    rec = REC.Recording(
        z=np.zeros((n, T, L.Z_SIZE), np.float32), proprio=np.ones((n, T, 16), np.float32),
        action=np.tile(np.array([0.5, 0, 0.3, 0, 1, 0, 0, 0], np.float32), (n, T, 1)),
        success=np.ones((n, T), bool), length=np.full(n, 4, np.int32), feasible=np.ones(n, bool),
        unstable=np.zeros(n, bool), task=np.arange(n, dtype=np.int32))
    root = tmp_path / "demos"
    DS.save_demos(root, REC.episodes_from_recording(rec))
    data = sorted((root / "data").rglob("*.parquet"))[0]
    raw = data.read_bytes()
    data.write_bytes(raw[: len(raw) // 2])  # truncated
    out = tmp_path / "run"
    line = _fails(capsys, ["train", "--set", f'run.demos="{root}"', "--out", str(out)], "parquet")
    assert "data/chunk-000/file-000.parquet" in line
    assert not out.exists()


def test_native_stderr_goes_to_the_log_and_python_messages_stay(tmp_path, capfd):
    log = tmp_path / "xla.log"
    with cli.native_stderr_to(log):
        os.write(2, b"[Compiling module jit_chunk] Very slow compile? If you want to file a bug...\n")
        print("findjax: a message for the user", file=sys.stderr)
    print("after", file=sys.stderr)
    err = capfd.readouterr().err
    assert "Very slow compile" not in err and "a message for the user" in err and "after" in err
    assert "Very slow compile" in log.read_text()


def test_compile_cache_folder_and_the_flag_that_turns_it_off(tmp_path, monkeypatch, capsys):
    import jax

    from findjax import _compile

    before = jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("FINDJAX_CACHE_DIR", str(tmp_path / "cache"))
    try:
        assert cli.main(["eval", str(tmp_path / "none"), "--no-compile-cache"]) == 2
        assert not (tmp_path / "cache" / "jax").exists()
        assert cli.main(["eval", str(tmp_path / "none")]) == 2
        assert (tmp_path / "cache" / "jax").is_dir()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "cache" / "jax")
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))  # the user's own setting is kept
        assert _compile.enable_cache() == str(tmp_path / "mine")
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
    capsys.readouterr()


def test_compile_seconds_count_a_new_program():
    import jax
    import jax.numpy as jnp

    from findjax import _compile

    inner = jax.jit(lambda y: jnp.sin(y) * 3.0)

    @jax.jit
    def outer(x):  # traces nest: inner's trace and lowering run inside outer's
        for _ in range(5):
            x = inner(x) + jnp.cos(x)
        return x

    t0, w0 = _compile.seconds(), time.perf_counter()
    jax.block_until_ready(outer(jnp.arange(7.0)))
    spent, wall = _compile.seconds() - t0, time.perf_counter() - w0
    assert 0 < spent <= wall  # nested events count once: never more than the time that passed


def test_notebook_command_names_the_run_absolutely(tmp_path, capsys):
    run = _run_folder(tmp_path / "run")
    rel = os.path.relpath(run)
    assert cli.main(["notebook", rel, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert f"FINDJAX_RUN={run.resolve()}" in out and "analysis.ipynb" in out and "jupyter lab" in out


def test_every_option_has_help():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "cmd")
    for name, p in sub.choices.items():
        for a in p._actions:
            if a.dest != "help":
                assert a.help, f"findjax {name} {a.option_strings or a.dest}: no help text"
        assert "``" not in p.format_help(), f"findjax {name} --help shows raw markup"
