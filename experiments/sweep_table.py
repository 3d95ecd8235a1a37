"""The table the notes give for a sweep: per variant, independent-evaluation success at chosen online steps, the
mean of its last evaluations, and the learner's last mean Q and executed correction.

    python experiments/sweep_table.py sweep.tgz       # benchmarks/gpu.sh sweep's archive
    python experiments/sweep_table.py runs/sweep --at 0,102400,204800,409600,819200 --last 5
    python experiments/sweep_table.py runs/scale.tgz --curve   # success against the process's wall-clock

Reads a run folder (``findjax sweep`` / ``findjax train``) or a ``.tgz`` of one (``benchmarks/gpu.sh sweep``).
Columns: evaluation success (mean over the variant's seeds) at the evaluation nearest each ``--at`` value and at
the last one; the mean of the last ``--last`` evaluation points; ``learner/q_mean``, ``residual_norm`` (the norm of executed
minus base action, averaged over the chunk's steps) and ``gate_open`` (the share of steps the gate executed the
residual; "-" in runs logged before it existed) of the last chunk, averaged over seeds.

``--curve`` prints instead one row per evaluation: seconds since the training process started (compiles
included), online steps per member, and per variant the mean over seeds with its 95 % interval (t over seeds);
then the final evaluation (``final_eval.json``) the same way, with each seed's figure.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import tarfile
import tempfile

import numpy as np

from findjax.analysis.figures import learning_curves
from findjax.analysis.intervals import ci95
from findjax.io.runs import RunFolderError, load_run, read_json


def _open(path: str) -> tuple[pathlib.Path, tempfile.TemporaryDirectory | None]:
    p = pathlib.Path(path)
    if p.is_dir():
        return p, None
    if not p.exists():
        raise SystemExit(f"{p}: no such run folder or archive")
    tmp = tempfile.TemporaryDirectory()
    with tarfile.open(p) as tf:
        names = [m for m in tf.getmembers() if m.name.endswith("config.json") and m.name.count("/") <= 1]
        if not names:
            raise SystemExit(f"{p}: no run folder (config.json) at the archive's top")
        tf.extractall(tmp.name, members=[m for m in tf.getmembers() if "/checkpoints/" not in m.name
                                         and "/episodes/" not in m.name], filter="data")
    return pathlib.Path(tmp.name) / pathlib.Path(names[0].name).parent, tmp


def _steps_label(s: float) -> str:
    return f"{s / 1e6:.2f}M" if s >= 1e6 else f"{s / 1e3:.0f}k" if s >= 1e4 else f"{s:.0f}"


def table(run: dict, at: list[int], last: int) -> str:
    curves = learning_curves(run)
    first = next(iter(curves.values()))
    steps = np.asarray(first["online_steps"], float)
    cols = sorted({int(np.argmin(np.abs(steps - a))) for a in at} | {len(steps) - 1})
    head = ["variant", "seeds"] + [_steps_label(steps[i]) for i in cols] + [f"mean of the last {last} points",
                                                                              "mean Q", "executed correction",
                                                                              "gate open"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for v, c in curves.items():
        members = [m["member"] for m in run["members"] if m["variant"] == v]
        ev = np.asarray(c["eval_mean"], float)

        def last_of(field):
            vals = [run["metrics"][i][field][-1] for i in members if field in run["metrics"][i]]
            return f"{np.mean(vals):.3f}" if vals else "-"

        row = [v, str(c["seeds"])] + [f"{ev[i]:.3f}" for i in cols] + [f"{ev[-last:].mean():.3f}",
                                                                       last_of("learner/q_mean"),
                                                                       last_of("residual_norm"),
                                                                       last_of("gate_open")]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _mean_ci(x) -> str:
    x = np.asarray(x, float)
    return f"{x.mean():.3f}" + (f" +- {float(ci95(x)):.3f}" if len(x) > 1 else "")


def curve(run: dict) -> str:
    curves = learning_curves(run)
    variants = list(curves)
    first = curves[variants[0]]
    if first["online_steps"] is None:
        raise SystemExit(f"{run['path']}: no evaluations in evals.jsonl")
    ev0 = run["evals"][first["members"][0]]
    wall = [f"{w:.0f}" for w in ev0["wall_s_process"]] if "wall_s_process" in ev0 else None  # older runs: none
    head = ["process s", "online steps"] + variants
    lines = ["| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
    for j, steps in enumerate(np.asarray(first["online_steps"], float)):
        row = [wall[j] if wall else "-", _steps_label(steps)] + [_mean_ci(curves[v]["eval_per_seed"][:, j])
                                                          for v in variants]
        lines.append("| " + " | ".join(row) + " |")
    try:
        final = read_json(run["path"], "final_eval.json")
    except RunFolderError:  # no final evaluation (a run stopped before it)
        return "\n".join(lines)
    lines += ["", f"final evaluation at {_steps_label(final['online_steps'])} online steps per member, "
                  f"{final['rollouts_per_task']} fresh layouts per task:", "",
              "| variant | seeds | mean | per seed |", "|---|---:|---:|---|"]
    for v in variants:
        x = [m["mean_success"] for m in final["members"] if m["variant"] == v]
        lines.append(f"| {v} | {len(x)} | {_mean_ci(x)} | {', '.join(f'{y:.3f}' for y in x)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="run folder or .tgz of one")
    p.add_argument("--at", default="0,102400,204800,409600,819200",
                   help="online steps whose nearest evaluation gets a column (comma-separated)")
    p.add_argument("--last", type=int, default=5, help="evaluation points averaged in the last column")
    p.add_argument("--curve", action="store_true",
                   help="one row per evaluation against the process's wall-clock, then the final evaluation")
    a = p.parse_args(argv)
    try:
        at = [int(float(x)) for x in a.at.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--at: comma-separated online-step counts, got {a.at!r}")
    if a.last < 1:
        raise SystemExit(f"--last: at least 1, got {a.last}")
    folder, tmp = _open(a.run)
    try:
        run = load_run(folder)
        print(curve(run) if a.curve else table(run, at, a.last))
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
