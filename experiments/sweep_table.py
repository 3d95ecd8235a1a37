"""The table the notes give for a sweep: per variant, independent-evaluation success at chosen online steps, the
mean of its last evaluations, and the learner's last mean Q and executed correction.

    python experiments/sweep_table.py sweep.tgz       # benchmarks/gpu.sh sweep's archive
    python experiments/sweep_table.py runs/sweep --at 0,102400,204800,409600,819200 --last 5

Reads a run folder (``findjax sweep`` / ``findjax train``) or a ``.tgz`` of one (``benchmarks/gpu.sh sweep``).
Columns: evaluation success (mean over the variant's seeds) at the evaluation nearest each ``--at`` value and at
the last one; the mean of the last ``--last`` evaluation points; ``learner/q_mean``, ``residual_norm`` (the norm of executed
minus base action, averaged over the chunk's steps) and ``gate_open`` (the share of steps the gate executed the
residual; "-" in runs logged before it existed) of the last chunk, averaged over seeds.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import tarfile
import tempfile

import numpy as np

from findjax.analysis.figures import learning_curves
from findjax.io.runs import load_run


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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="run folder or .tgz of one")
    p.add_argument("--at", default="0,102400,204800,409600,819200",
                   help="online steps whose nearest evaluation gets a column (comma-separated)")
    p.add_argument("--last", type=int, default=5, help="evaluation points averaged in the last column")
    a = p.parse_args(argv)
    try:
        at = [int(float(x)) for x in a.at.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--at: comma-separated online-step counts, got {a.at!r}")
    if a.last < 1:
        raise SystemExit(f"--last: at least 1, got {a.last}")
    folder, tmp = _open(a.run)
    try:
        print(table(load_run(folder), at, a.last))
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
