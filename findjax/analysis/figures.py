"""The paper's figures from a run folder (host side; matplotlib imported lazily).

    run = findjax.io.runs.load_run("runs/study")  # config, per-member metrics and evals as numpy arrays
    curves = learning_curves(run)                 # {variant: {"online_steps", "eval_mean", "eval_std", ...}}
    figure_paths = plot_run(run, "runs/study/figures")

Figures (PNG), after the paper's Fig. 2:
- ``learning_curves.png``: independent-evaluation success (mean +- std over seeds) and online rolling success over
  training, one line per variant (Fig. 2a);
- ``task_sampling.png``: the share of each task among the episodes of each chunk, for one member (Fig. 2b);
- ``per_task.png``: per-task evaluation success, curriculum success estimate p_i and cumulative samples over
  training, for one member (Fig. 2c).
"""
from __future__ import annotations

import pathlib
import warnings

import numpy as np

from findjax.analysis.intervals import ci95
from findjax.tasks import NAMES


def learning_curves(run: dict) -> dict[str, dict[str, np.ndarray]]:
    """Per variant: evaluation success over online steps (mean, std, 95 % interval half-width over seeds) and
    rolling success (mean, std). Members of a variant must share their evaluation schedule (they do: one program)."""
    out = {}
    variants = sorted({m["variant"] for m in run["members"]}, key=[m["variant"] for m in run["members"]].index)
    for v in variants:
        idx = [m["member"] for m in run["members"] if m["variant"] == v]
        ev = np.stack([run["evals"][i]["mean_success"] for i in idx])          # [seeds, evals]
        ro = np.stack([run["metrics"][i]["rolling_success"] if "rolling_success" in run["metrics"][i]
                       else np.full(len(run["metrics"][i]["chunk"]), np.nan) for i in idx])
        n = len(idx)
        with warnings.catch_warnings():  # a chunk before any judged episode has no rolling value: it stays NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            ro_mean, ro_std = np.nanmean(ro, 0), np.nanstd(ro, 0)
        out[v] = {
            "online_steps": run["evals"][idx[0]]["online_steps"], "eval_mean": ev.mean(0),
            "eval_std": ev.std(0, ddof=1) if n > 1 else np.zeros(ev.shape[1]),
            "eval_ci95": ci95(ev, axis=0),
            "metric_steps": run["metrics"][idx[0]]["online_steps"],
            "rolling_mean": ro_mean if np.isfinite(ro).any() else ro[0],
            "rolling_std": ro_std if np.isfinite(ro).any() else ro[0],
            "seeds": n, "final_eval_per_seed": ev[:, -1],
        }
    return out


def per_task(run: dict, member: int = 0) -> dict[str, np.ndarray]:
    """For one member: evaluation success per task, curriculum p_i, sampled episodes per chunk and cumulative."""
    ev, me = run["evals"][member], run["metrics"][member]
    sampled = np.stack([me[f"tasks_sampled/{t}"] for t in range(8)], -1)  # [chunks, 8]
    return {
        "eval_steps": ev["online_steps"], "eval_success": np.stack([ev[f"success/{n}"] for n in NAMES], -1),
        "metric_steps": me["online_steps"], "curriculum_p": np.stack([me[f"curriculum_p/{n}"] for n in NAMES], -1),
        "sampled": sampled, "cumulative": np.cumsum(sampled, 0),
        "share": sampled / np.maximum(sampled.sum(-1, keepdims=True), 1),
    }


def final_table(run: dict) -> list[dict]:
    """One row per variant: final evaluation success, mean with a 95 % interval over seeds, and the start."""
    rows = []
    for v, c in learning_curves(run).items():
        rows.append({"variant": v, "seeds": c["seeds"], "start": float(c["eval_mean"][0]),
                     "final_mean": float(c["eval_mean"][-1]), "final_ci95": float(c["eval_ci95"][-1]),
                     "final_std": float(c["eval_std"][-1]),
                     "final_per_seed": [round(float(x), 4) for x in c["final_eval_per_seed"]]})
    return rows


def plot_run(run: dict, out_dir: str | pathlib.Path | None = None, member: int = 0) -> list[str]:
    """Draw the three figures into ``out_dir`` (default: the run's ``figures/``); returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = pathlib.Path(out_dir or pathlib.Path(run["path"]) / "figures")
    out.mkdir(parents=True, exist_ok=True)
    paths = []

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for v, c in learning_curves(run).items():
        x = c["online_steps"]
        axes[0].plot(x, c["eval_mean"], label=f"{v} ({c['seeds']} seeds)")
        axes[0].fill_between(x, c["eval_mean"] - c["eval_std"], c["eval_mean"] + c["eval_std"], alpha=0.2)
        xr = c["metric_steps"]
        axes[1].plot(xr, c["rolling_mean"], label=v)
        axes[1].fill_between(xr, c["rolling_mean"] - c["rolling_std"], c["rolling_mean"] + c["rolling_std"],
                             alpha=0.2)
    axes[0].set(title="independent evaluation (oracle, fresh layouts)", xlabel="online steps",
                ylabel="mean success over 8 tasks", ylim=(0, 1))
    axes[1].set(title="online rolling success (last K judged)", xlabel="online steps", ylim=(0, 1))
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    paths.append(str(out / "learning_curves.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    pt = per_task(run, member)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.stackplot(pt["metric_steps"], pt["share"].T, labels=NAMES)
    ax.set(title=f"task sampling over training (member {member})", xlabel="online steps", ylabel="share of episodes",
           ylim=(0, 1))
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    paths.append(str(out / "task_sampling.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for t, n in enumerate(NAMES):
        axes[0].plot(pt["eval_steps"], pt["eval_success"][:, t], label=n)
        axes[1].plot(pt["metric_steps"], pt["curriculum_p"][:, t], label=n)
        axes[2].plot(pt["metric_steps"], pt["cumulative"][:, t], label=n)
    axes[0].set(title="per-task evaluation success", xlabel="online steps", ylim=(0, 1))
    axes[1].set(title="curriculum estimate p_i (last K)", xlabel="online steps", ylim=(0, 1))
    axes[2].set(title="cumulative episodes per task", xlabel="online steps")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    paths.append(str(out / "per_task.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
