"""The paper's study in simulation: one command per question, each one vmapped training program.

    python experiments/study.py ablation    --preset gpu --seeds 5 --out runs/ablation   # Fig. 2a-c, Table 1
    python experiments/study.py judge       --preset gpu --seeds 5 --out runs/judge      # judge accuracy
    python experiments/study.py feasibility --preset gpu --seeds 5 --out runs/feasibility
    python experiments/study.py ablation ... --resume        # continue a study cut by a time limit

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


def write_results(out: pathlib.Path, study: str) -> dict:
    from findjax import analysis
    from findjax.agent.stats import format_table, stats_from_run

    run = analysis.load_run(out)
    figures = analysis.plot_run(run, out / "figures")
    table = analysis.final_table(run)
    st = stats_from_run(str(out), member=0)
    res = {"study": study, "run": str(out), "device": run["config"].get("device"), "final": table,
           "figures": figures, "autonomy_member0": st.as_dict(),
           "online_steps": float(run["evals"][0]["online_steps"][-1]),
           "conventions": run["config"]["conventions"]}
    (out / "results.json").write_text(json.dumps(res, indent=1))
    lines = [f"# {study}: final independent-evaluation success (oracle, fresh layouts)", "",
             "| variant | seeds | start | final mean | 95% interval | per seed |", "|---|---:|---:|---:|---:|---|"]
    for r in table:
        lines.append(f"| {r['variant']} | {r['seeds']} | {r['start']:.3f} | {r['final_mean']:.3f} | "
                     f"+- {r['final_ci95']:.3f} | {', '.join(f'{x:.3f}' for x in r['final_per_seed'])} |")
    lines += ["", f"Online steps per member: {res['online_steps']:.0f}.", "",
              format_table(st, title=f"{table[0]['variant']}, seed 0")]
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
    p.add_argument("--stop-after-chunks", type=int, default=None,
                   help="stop this process after that many chunks (to fit a time limit); --resume continues")
    a = p.parse_args(argv)
    from findjax.train import run as run_mod
    from findjax.train.config import merge, parse_overrides

    over = merge(parse_overrides(a.set), {"run": {"seeds": a.seeds}})
    if a.chunks is not None:
        over = merge(over, {"run": {"chunks": a.chunks}})
    out = pathlib.Path(a.out or f"runs/{a.study}")
    summary = run_mod.run(a.preset, over, out=str(out), variants=STUDIES[a.study], resume=a.resume,
                          stop_after_chunks=a.stop_after_chunks)
    cfg = json.loads((out / "config.json").read_text())
    if summary["chunks_done"] < cfg["run"]["chunks"]:
        print(f"stopped after chunk {summary['chunks_done']} of {cfg['run']['chunks']}; continue with --resume")
        return 0
    res = write_results(out, a.study)
    print((out / "results.md").read_text())
    print(json.dumps({k: res[k] for k in ("run", "figures")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
