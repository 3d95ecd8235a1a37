"""Seeds' means with 95 % intervals, RESULTS.md's tables for a run's evaluations across seeds.

    python experiments/paired_eval.py --evals RUN/evals.jsonl                 # each evaluation point, per variant
    python experiments/paired_eval.py TRAINED.json OFF.json                  # two `findjax eval RUN` results

With ``--evals``: per variant and online step, each seed's mean success, the mean over seeds and the half-width of
the 95 % interval (Student t over seeds). With two ``findjax eval`` JSON files of one checkpoint (e.g. as trained,
and with ``--set hparams.residual_scale=0`` on the same layouts): per variant, each seed's pair, both means with
their intervals and the paired difference's mean and interval, in points. With ``--final`` (a study's
final_eval.json): every variant against the first (full FIND), paired by seed on the same layouts, and each
variant's per-task mean over seeds; with ``--metrics`` (its metrics.jsonl): per variant, the range over seeds of
the last chunk's episodes, intervention ratio and gate-open fraction.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from findjax.analysis.intervals import mean_ci95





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
        m, h = mean_ci95([seeds[s] for s in sorted(seeds)])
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
        (mx, hx), (my, hy), (md, hd) = mean_ci95(x), mean_ci95(y), mean_ci95(100 * (x - y))
        lines.append(f"| {v} | mean, 95 % interval | {mx:.3f} +- {hx:.3f} | {my:.3f} +- {hy:.3f} | "
                     f"{md:+.1f} +- {hd:.1f} |")
    return lines


def variants_table(final: dict) -> list[str]:
    """Every variant of ``final``'s members against the first variant, paired by seed index, in points; then each
    variant's per-task success, the mean over its seeds."""
    by = _by_variant(final["members"])
    names = list(by)
    ref = by[names[0]]
    lines = [f"| variant | mean, 95 % interval | against {names[0]}, paired (points) | per seed |",
             "|---|---:|---:|---|"]
    for v in names:
        seeds = sorted(by[v])
        if set(seeds) != set(ref):
            raise ValueError(f"variant {v!r}: not the same seeds as {names[0]!r}")
        x = np.array([by[v][s] for s in seeds])
        (m, h), (md, hd) = mean_ci95(x), mean_ci95(100 * (x - np.array([ref[s] for s in seeds])))
        lines.append(f"| {v} | {m:.3f} +- {h:.3f} | {md:+.1f} +- {hd:.1f} | "
                     f"{', '.join(f'{y:.3f}' for y in x)} |")
    tasks = list(final["members"][0]["success"])
    lines += ["", "| variant | " + " | ".join(tasks) + " |", "|---|" + "---:|" * len(tasks)]
    for v in names:
        rows = [m["success"] for m in final["members"] if m["variant"] == v]
        lines.append(f"| {v} | " + " | ".join(f"{np.mean([r[t] for r in rows]):.2f}" for t in tasks) + " |")
    return lines


def loop_table(records) -> list[str]:
    """Per variant, min-max over its members of the last record's episodes, interventions per episode and
    ``gate_open`` (the fraction of the last chunk's steps that executed a corrected action)."""
    last = {}
    for r in records:
        last[int(r["member"])] = r
    by: dict[str, list[tuple[float, float, float]]] = {}
    for r in last.values():
        iv = sum(v for k, v in r.items() if k.startswith("interventions/"))
        by.setdefault(r["variant"], []).append((r["episodes"], iv / max(r["episodes"], 1), r["gate_open"]))
    lines = ["| variant | episodes per member | interventions | gate open |", "|---|---:|---:|---:|"]
    for v, x in by.items():
        a = np.array(x, float)
        lines.append(f"| {v} | {a[:, 0].min():.0f}-{a[:, 0].max():.0f} | {100 * a[:, 1].min():.1f}-"
                     f"{100 * a[:, 1].max():.1f} % | {a[:, 2].min():.2f}-{a[:, 2].max():.2f} |")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("evals_json", nargs="*", help="two `findjax eval` JSON outputs of one checkpoint")
    p.add_argument("--evals", help="a run's evals.jsonl")
    p.add_argument("--final", help="a study's final_eval.json: variants paired against the first, per task")
    p.add_argument("--metrics", help="a run's metrics.jsonl: episodes, interventions, gate open per variant")
    a = p.parse_args(argv)
    if a.final:
        with open(a.final) as f:
            print("\n".join(variants_table(json.load(f))))
    if a.metrics:
        if a.final:
            print()
        with open(a.metrics) as f:
            print("\n".join(loop_table([json.loads(line) for line in f if line.strip()])))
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
    if not (a.evals or a.evals_json or a.final or a.metrics):
        p.error("nothing to read: give --evals, --final, --metrics or two evaluation files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
