"""The paper's study in simulation: one command per question, each one vmapped training program.

    python experiments/study.py ablation    --preset gpu --seeds 5 --out runs/ablation   # Fig. 2a-c, Table 1
    python experiments/study.py judge       --preset gpu --seeds 5 --out runs/judge      # judge accuracy
    python experiments/study.py feasibility --preset gpu --seeds 5 --out runs/feasibility
    python experiments/study.py ablation ... --time-budget 540 --final-reserve 110   # fit a 10-minute command
    python experiments/study.py ablation ... --resume        # continue a study cut by a time limit
    python experiments/study.py ablation --preset scale --seeds 3 --out /tmp/ablation_scale \
        --time-budget 540 --final-reserve 60                     # 3 variants x 3 seeds x 4096 workspaces

Studies (variants x seeds run as members of one program, on paired seeds):
- ``ablation``: full FIND, no curriculum (uniform over feasible tasks), no critic gate (always execute the
  combined action): the paper's Fig. 2a; plus the task-sampling distribution and per-task curves of the first seed of
  full FIND (Fig. 2b-c) and its autonomy table (Table 1).
- ``judge``: full FIND with a judge of accuracy 100 / 98 / 97 / 96 / 95 % (symmetric false positive and negative
  rates of 1 - accuracy), the paper's VLM judging accuracies.
- ``feasibility``: full FIND with the vision-language agent's feasibility marks wrong at 0 / 5 / 10 / 20 % (false
  feasible and false infeasible at that rate).

Writes into ``--out``: the run folder (``findjax train``'s layout), ``figures/*.png``, and ``results.json`` +
``results.md`` (final independent-evaluation success per variant: mean, 95 % interval over seeds, per seed; the
start; Table 1 of full FIND's first seed).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

_T0 = time.monotonic()  # --time-budget counts from the process's start (imports and compiles included)
_T0_PERF = time.perf_counter()  # the records' wall_s_process count from here too

import findjax  # noqa: F401

STUDIES = {
    "ablation": {
        "full": {},
        "no_curriculum": {"loop": {"use_curriculum": False}},
        "no_gate": {"hparams": {"gate_on": 0.0}},
    },
    "judge": {f"judge_{a}": {"loop": {"judge_fp": round(1 - a / 100, 4), "judge_fn": round(1 - a / 100, 4)}}
              for a in (100, 98, 97, 96, 95)},
    "feasibility": {f"feas_err_{e}": {"loop": {"feas_ff": e / 100, "feas_fi": e / 100}} for e in (0, 5, 10, 20)},
}


def final_eval_table(rec: dict) -> list[dict]:
    """One row per variant from ``final_eval.json``: mean over seeds, 95 % interval (t over seeds), per seed."""
    import numpy as np
    from findjax.analysis.intervals import ci95

    by: dict[str, list[float]] = {}
    for m in rec["members"]:
        by.setdefault(m["variant"], []).append(m["mean_success"])
    return [{"variant": v, "seeds": len(x), "mean": float(np.mean(x)), "ci95": ci95(x),
             "per_seed": [round(float(y), 4) for y in x]} for v, x in by.items()]


def write_results(out: pathlib.Path, study: str, figures: bool = True) -> dict:
    from findjax.analysis import figures as analysis
    from findjax.io.runs import load_run
    from findjax.analysis.table1 import format_table, stats_from_run

    run = load_run(out)
    figures = analysis.plot_run(run, out / "figures") if figures else []
    table = analysis.final_table(run)
    try:
        st = stats_from_run(str(out), member=0)
    except ValueError:  # no episode ended yet (a run cut very short)
        st = None
    res = {"study": study, "run": str(out), "device": run["config"].get("device"), "final": table,
           "figures": figures, "autonomy_member0": st.as_dict() if st else None,
           "online_steps": float(run["evals"][0]["online_steps"][-1]),
           "conventions": run["config"]["conventions"]}
    lines = [f"# {study}: final independent-evaluation success (oracle, fresh layouts)", "",
             "| variant | seeds | start | final mean | 95% interval | per seed |", "|---|---:|---:|---:|---:|---|"]
    for r in table:
        lines.append(f"| {r['variant']} | {r['seeds']} | {r['start']:.3f} | {r['final_mean']:.3f} | "
                     f"+- {r['final_ci95']:.3f} | {', '.join(f'{x:.3f}' for x in r['final_per_seed'])} |")
    fe_path = out / "final_eval.json"  # run.final_eval_rollouts > 0 (the gpu preset: 150 per task)
    if fe_path.exists():
        fe = json.loads(fe_path.read_text())
        res["final_eval"] = final_eval_table(fe)
        res["final_eval_rollouts"] = fe["rollouts_per_task"]
        lines += ["", f"Final evaluation of the trained policies at {fe['online_steps']} online steps per member, "
                  f"{fe['rollouts_per_task']} fresh layouts per task and seed (final_eval.json):", "",
                  "| variant | seeds | mean | 95% interval | per seed |", "|---|---:|---:|---:|---|"]
        lines += [f"| {r['variant']} | {r['seeds']} | {r['mean']:.3f} | +- {r['ci95']:.3f} | "
                  f"{', '.join(f'{x:.3f}' for x in r['per_seed'])} |" for r in res["final_eval"]]
    (out / "results.json").write_text(json.dumps(res, indent=1))
    lines += ["", f"Online steps per member: {res['online_steps']:.0f}.", "",
              format_table(st, title=f"{table[0]['variant']}, seed 0") if st else "(no episode ended)"]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("study", choices=sorted(STUDIES))
    p.add_argument("--preset", default="cpu")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--chunks", type=int, default=None)
    p.add_argument("--set", action="append", default=[], help="section.field=value overrides (as findjax train)")
    p.add_argument("--out", default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--time-budget", type=float, default=None,
                   help="wall-clock seconds for this process: no chunk starts that would pass it less --final-reserve "
                        "(the final evaluation still runs; the run stays resumable)")
    p.add_argument("--final-reserve", type=float, default=0.0, help="seconds kept for the final evaluation")
    p.add_argument("--report", action="store_true",
                   help="only (re)write results and figures from the run in --out (e.g. one fetched from a GPU)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNGs (e.g. where matplotlib is missing)")
    p.add_argument("--stop-after-chunks", type=int, default=None,
                   help="stop this process after that many chunks (to fit a time limit); --resume continues")
    a = p.parse_args(argv)
    from findjax.train import run as run_mod
    from findjax.train.config import merge, parse_overrides

    over = merge(parse_overrides(a.set), {"run": {"seeds": a.seeds}})
    if a.chunks is not None:
        over = merge(over, {"run": {"chunks": a.chunks}})
    out = pathlib.Path(a.out or f"runs/{a.study}")
    if a.report:
        res = write_results(out, a.study, figures=not a.no_figures)
        print((out / "results.md").read_text())
        return 0
    summary = run_mod.run(a.preset, over, out=str(out), variants=STUDIES[a.study], resume=a.resume,
                          stop_after_chunks=a.stop_after_chunks,
                          deadline=None if a.time_budget is None else _T0 + a.time_budget, t_origin=_T0_PERF,
                          final_reserve_s=a.final_reserve)
    cfg = json.loads((out / "config.json").read_text())
    if summary["stopped_by_budget"]:
        print(f"stopped by the time budget after chunk {summary['chunks_done']} of {cfg['run']['chunks']} "
              f"(--resume continues); results written for the online steps reached")
    elif summary["chunks_done"] < cfg["run"]["chunks"]:
        print(f"stopped after chunk {summary['chunks_done']} of {cfg['run']['chunks']}; continue with --resume")
        return 0
    res = write_results(out, a.study, figures=not a.no_figures)
    print((out / "results.md").read_text())
    print(json.dumps({k: res[k] for k in ("run", "figures")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
