"""Seeds' means with 95 % intervals, RESULTS.md's tables for a run's evaluations across seeds.

    python experiments/paired_eval.py --evals RUN/evals.jsonl                 # each evaluation point, per variant
    python experiments/paired_eval.py TRAINED.json OFF.json                  # two `findjax eval RUN` results

With ``--evals``: per variant and online step, each seed's mean success, the mean over seeds and the half-width of
the 95 % interval (Student t over seeds). With two ``findjax eval`` JSON files of one checkpoint (e.g. as trained,
and with ``--set hparams.residual_scale=0`` on the same layouts): per variant, each seed's pair, both means with
their intervals and the paired difference's mean and interval, in points.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from findjax.analysis import _t95


def mean_ci(x) -> tuple[float, float]:
    """Mean and the 95 % interval's half-width over seeds (nan for one seed)."""
    x = np.asarray(x, float)
    if len(x) < 2:
        return float(x.mean()), math.nan
    return float(x.mean()), _t95(len(x) - 1) * float(np.std(x, ddof=1)) / math.sqrt(len(x))


def _by_variant(members) -> dict[str, dict[int, float]]:
    out: dict[str, dict[int, float]] = {}
    for m in members:
        out.setdefault(m["variant"], {})[int(m["seed_index"])] = float(m["mean_success"])
    return out


def evals_table(records) -> list[str]:
    rows = {}
    for r in records:
        rows.setdefault((r["variant"], int(r["online_steps"])), {})[int(r["seed_index"])] = float(r["mean_success"])
    lines = ["| variant | online steps | per seed | mean | 95 % interval |", "|---|---:|---|---:|---:|"]
    for (v, step), seeds in sorted(rows.items()):
        m, h = mean_ci([seeds[s] for s in sorted(seeds)])
        lines.append(f"| {v} | {step} | {', '.join(f'{seeds[s]:.3f}' for s in sorted(seeds))} | {m:.3f} | "
                     f"+- {h:.3f} |")
    return lines


def paired_table(a: dict, b: dict) -> list[str]:
    if a.get("checkpoint_chunk") != b.get("checkpoint_chunk"):
        raise ValueError(f"the two evaluations are of different checkpoints: {a.get('checkpoint_chunk')} and "
                         f"{b.get('checkpoint_chunk')}")
    va, vb = _by_variant(a["members"]), _by_variant(b["members"])
    lines = ["| variant | seed | first | second | difference (points) |", "|---|---:|---:|---:|---:|"]
    for v in va:
        if v not in vb or set(va[v]) != set(vb[v]):
            raise ValueError(f"variant {v!r}: the two evaluations do not hold the same seeds")
        seeds = sorted(va[v])
        x, y = np.array([va[v][s] for s in seeds]), np.array([vb[v][s] for s in seeds])
        for s, xi, yi in zip(seeds, x, y):
            lines.append(f"| {v} | {s} | {xi:.3f} | {yi:.3f} | {100 * (xi - yi):+.1f} |")
        (mx, hx), (my, hy), (md, hd) = mean_ci(x), mean_ci(y), mean_ci(100 * (x - y))
        lines.append(f"| {v} | mean, 95 % interval | {mx:.3f} +- {hx:.3f} | {my:.3f} +- {hy:.3f} | "
                     f"{md:+.1f} +- {hd:.1f} |")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("evals_json", nargs="*", help="two `findjax eval` JSON outputs of one checkpoint")
    p.add_argument("--evals", help="a run's evals.jsonl")
    a = p.parse_args(argv)
    if a.evals:
        with open(a.evals) as f:
            print("\n".join(evals_table([json.loads(line) for line in f if line.strip()])))
    if a.evals_json:
        if len(a.evals_json) != 2:
            p.error("give two `findjax eval` JSON files (e.g. as trained, and with the residual off)")
        docs = []
        for path in a.evals_json:
            with open(path) as f:
                docs.append(json.load(f))
        print("\n".join(paired_table(*docs)))
    if not a.evals and not a.evals_json:
        p.error("nothing to read: give --evals or two evaluation files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
