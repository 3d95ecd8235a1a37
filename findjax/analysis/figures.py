"""The paper's figures from a run folder (host side; matplotlib imported lazily).

    run = findjax.io.runs.load_run("runs/study")  # config, per-member metrics and evals as numpy arrays
    curves = learning_curves(run)                 # {variant: {"online_steps", "eval_mean", "eval_ci95", ...}}
    figure_paths = plot_run(run, "runs/study/figures")

Figures (PNG), after the paper's Fig. 2, every line and panel named by variant and seed:
- ``learning_curves.png``: independent-evaluation success and online rolling success over training, per variant
  the mean over its seeds with the 95 % interval of that mean (Student t) and each seed as a thin line (Fig. 2a);
- ``task_sampling.png``: the share of each task among the episodes of each chunk (Fig. 2b);
- ``per_task.png``: per-task evaluation success, curriculum success estimate p_i and cumulative episodes over
  training (Fig. 2c).
The last two have one row per variant (its seeds pooled: shares and counts summed, success and p_i averaged), or
one row for the member chosen with ``member``. ``variant`` keeps only the named variants in every figure.
"""
from __future__ import annotations

import pathlib
import warnings

import numpy as np

from findjax.analysis import members as M
from findjax.analysis.intervals import ci95, nanmean_ci95
from findjax.tasks import NAMES


def _has_evals(run: dict, idx) -> bool:
    return all("mean_success" in run["evals"][i] for i in idx)


def learning_curves(run: dict, variant=None) -> dict[str, dict[str, np.ndarray]]:
    """Per variant (all, or the named ones): evaluation success over online steps (per seed, mean, std and 95 %
    interval half-width over seeds; None without evaluations) and rolling success (per seed, mean and 95 %
    interval over the seeds that have a value). Members of a variant share their schedules (one program)."""
    out = {}
    chosen = M.select(run["members"], variant=variant, where=run.get("path", "the run"))
    if any("online_steps" not in run["metrics"][m["member"]] for m in chosen):
        from findjax.io.runs import RunFolderError

        raise RunFolderError(f"{run.get('path', 'the run')}: no metrics records yet (the run has finished no "
                             f"chunk)")
    for v in M.variants(chosen):
        mine = [m for m in chosen if m["variant"] == v]
        idx = [m["member"] for m in mine]
        n = len(idx)
        ro = np.stack([run["metrics"][i]["rolling_success"] if "rolling_success" in run["metrics"][i]
                       else np.full(len(run["metrics"][i]["chunk"]), np.nan) for i in idx])
        ro_mean, ro_ci = nanmean_ci95(ro, 0)
        c = {"seeds": n, "seed_index": [m["seed_index"] for m in mine], "members": idx,
             "metric_steps": run["metrics"][idx[0]]["online_steps"], "rolling_per_seed": ro,
             "rolling_mean": ro_mean, "rolling_ci95": ro_ci,
             "online_steps": None, "eval_per_seed": None, "eval_mean": None, "eval_std": None, "eval_ci95": None,
             "final_eval_per_seed": None}
        if _has_evals(run, idx):
            ev = np.stack([run["evals"][i]["mean_success"] for i in idx])  # [seeds, evals]
            c.update(online_steps=run["evals"][idx[0]]["online_steps"], eval_per_seed=ev, eval_mean=ev.mean(0),
                     eval_std=ev.std(0, ddof=1) if n > 1 else np.zeros(ev.shape[1]), eval_ci95=ci95(ev, axis=0),
                     final_eval_per_seed=ev[:, -1])
        out[v] = c
    return out


def per_task(run: dict, member=0) -> dict[str, np.ndarray]:
    """For one member or several pooled (a variant's seeds): evaluation success per task and curriculum p_i
    (means over the members), episodes sampled per task and chunk (summed), cumulative and as shares."""
    idx = [member] if np.ndim(member) == 0 else list(member)
    mes = [run["metrics"][i] for i in idx]
    sampled = sum(np.stack([me[f"tasks_sampled/{t}"] for t in range(len(NAMES))], -1) for me in mes)  # [chunks, 8]
    with warnings.catch_warnings():  # a task's p_i is NaN until it has a judged outcome
        warnings.simplefilter("ignore", RuntimeWarning)
        p = np.nanmean(np.stack([np.stack([me[f"curriculum_p/{n}"] for n in NAMES], -1) for me in mes]), 0)
    out = {"metric_steps": mes[0]["online_steps"], "curriculum_p": p, "sampled": sampled,
           "cumulative": np.cumsum(sampled, 0), "share": sampled / np.maximum(sampled.sum(-1, keepdims=True), 1),
           "eval_steps": None, "eval_success": None}
    if _has_evals(run, idx):
        evs = [run["evals"][i] for i in idx]
        out["eval_steps"] = evs[0]["online_steps"]
        out["eval_success"] = np.mean([np.stack([ev[f"success/{n}"] for n in NAMES], -1) for ev in evs], 0)
    return out


def final_table(run: dict, variant=None) -> list[dict]:
    """One row per variant: final evaluation success, mean with a 95 % interval over seeds, and the start
    (no rows for a run without evaluations)."""
    rows = []
    for v, c in learning_curves(run, variant).items():
        if c["eval_mean"] is None:
            continue
        rows.append({"variant": v, "seeds": c["seeds"], "seed_index": c["seed_index"],
                     "start": float(c["eval_mean"][0]), "final_mean": float(c["eval_mean"][-1]),
                     "final_ci95": float(c["eval_ci95"][-1]), "final_std": float(c["eval_std"][-1]),
                     "final_per_seed": [round(float(x), 4) for x in c["final_eval_per_seed"]]})
    return rows


def _seeds(ids) -> str:
    return f"seed {ids[0]}" if len(ids) == 1 else f"seeds {', '.join(str(s) for s in ids)} pooled"


def groups(run: dict, member=None, variant=None) -> list[tuple[str, list[int]]]:
    """The rows of the per-member figures: ``(title, member indices)`` per selected variant (its seeds pooled),
    or the one chosen ``member``. SelectionError for a name or index the run does not hold."""
    where = run.get("path", "the run")
    if member is not None:
        m = M.select(run["members"], variant=variant, member=[member], where=where)[0]
        return [(M.label(m), [m["member"]])]
    chosen = M.select(run["members"], variant=variant, where=where)
    out = []
    for v in M.variants(chosen):
        mine = [m for m in chosen if m["variant"] == v]
        out.append((f"{v}, {_seeds([m['seed_index'] for m in mine])}", [m["member"] for m in mine]))
    return out


def draw(run: dict, member=None, variant=None) -> list[tuple[str, object]]:
    """The three figures as ``(file name, matplotlib Figure)``; the selection is checked before anything is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = learning_curves(run, variant)
    rows = groups(run, member, variant)
    name = pathlib.Path(run.get("path", "run")).name
    figs = []

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (v, c) in enumerate(curves.items()):
        col = colors[k % len(colors)]
        band = " +- 95 % interval" if c["seeds"] > 1 else ""
        lab = f"{v} ({_seeds(c['seed_index']).replace(' pooled', '')}; mean{band})"
        if c["eval_mean"] is not None:
            x = c["online_steps"]
            for s, y in zip(c["seed_index"], c["eval_per_seed"]):
                axes[0].plot(x, y, color=col, lw=0.7, alpha=0.45, label=f"{v}, seed {s}" if c["seeds"] > 1 else None)
            axes[0].plot(x, c["eval_mean"], color=col, lw=2, label=lab)
            if c["seeds"] > 1:
                axes[0].fill_between(x, c["eval_mean"] - c["eval_ci95"], c["eval_mean"] + c["eval_ci95"],
                                     color=col, alpha=0.2)
        xr = c["metric_steps"]
        for s, y in zip(c["seed_index"], c["rolling_per_seed"]):
            axes[1].plot(xr, y, color=col, lw=0.7, alpha=0.45, label=f"{v}, seed {s}" if c["seeds"] > 1 else None)
        axes[1].plot(xr, c["rolling_mean"], color=col, lw=2, label=lab)
        ok = np.isfinite(c["rolling_ci95"])
        if ok.any():
            axes[1].fill_between(xr, c["rolling_mean"] - c["rolling_ci95"], c["rolling_mean"] + c["rolling_ci95"],
                                 where=ok, color=col, alpha=0.2)
    if all(c["eval_mean"] is None for c in curves.values()):
        axes[0].text(0.5, 0.5, "no independent evaluation in this run\n(run.eval_rollouts = 0)",
                     ha="center", va="center", transform=axes[0].transAxes)
    axes[0].set(title=f"{name}: independent evaluation (oracle, fresh layouts)", xlabel="online steps",
                ylabel="mean success over 8 tasks", ylim=(0, 1))
    axes[1].set(title=f"{name}: online rolling success (last K judged)", xlabel="online steps", ylim=(0, 1))
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    figs.append(("learning_curves.png", fig))

    pts = [(title, per_task(run, idx)) for title, idx in rows]
    fig, axes = plt.subplots(len(pts), 1, figsize=(8, 3.6 * len(pts)), squeeze=False)
    for ax, (title, pt) in zip(axes[:, 0], pts):
        ax.stackplot(pt["metric_steps"], pt["share"].T, labels=NAMES)
        ax.set(title=f"task sampling over training: {title}", xlabel="online steps", ylabel="share of episodes",
               ylim=(0, 1))
    axes[0, 0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    figs.append(("task_sampling.png", fig))

    fig, axes = plt.subplots(len(pts), 3, figsize=(15, 3.8 * len(pts)), squeeze=False)
    for ax, (title, pt) in zip(axes, pts):
        for t, n in enumerate(NAMES):
            if pt["eval_success"] is not None:
                ax[0].plot(pt["eval_steps"], pt["eval_success"][:, t], label=n)
            ax[1].plot(pt["metric_steps"], pt["curriculum_p"][:, t], label=n)
            ax[2].plot(pt["metric_steps"], pt["cumulative"][:, t], label=n)
        if pt["eval_success"] is None:
            ax[0].text(0.5, 0.5, "no independent evaluation", ha="center", va="center", transform=ax[0].transAxes)
        ax[0].set(title=f"per-task evaluation success: {title}", xlabel="online steps", ylim=(0, 1))
        ax[1].set(title=f"curriculum estimate p_i (last K): {title}", xlabel="online steps", ylim=(0, 1))
        ax[2].set(title=f"cumulative episodes per task: {title}", xlabel="online steps")
    axes[0, 2].legend(fontsize=7)
    for ax in axes.ravel():
        ax.title.set_fontsize(9)
    fig.tight_layout()
    figs.append(("per_task.png", fig))
    return figs


def plot_run(run: dict, out_dir: str | pathlib.Path | None = None, member=None, variant=None) -> list[str]:
    """Draw the three figures into ``out_dir`` (default: the run's ``figures/``); returns the PNG paths.
    ``member`` (an index) or ``variant`` (names) select as :func:`groups` does; nothing is written for a
    selection the run does not hold (SelectionError)."""
    import matplotlib.pyplot as plt

    figs = draw(run, member, variant)
    out = pathlib.Path(out_dir or pathlib.Path(run["path"]) / "figures")
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for fname, fig in figs:
        paths.append(str(out / fname))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
