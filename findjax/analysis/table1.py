"""Autonomy statistics in the shape of the paper's Table 1, from per-episode records of any run (host side, numpy).

Input: one entry per episode, any order. Episodes are grouped by ``workspace`` and ordered within a workspace by
``episode_index`` (stable; given order when absent). ``intervention[k]`` says that after episode k the scene
needed a recovery by intervention (a person on the robot, ``findjax`` scene recovery in simulation), with
``category[k]`` one of ``CATEGORIES``.

Definitions:
- episodes: all episodes; episodes without intervention: those not flagged; interventions: flagged episodes.
- intervention ratio = interventions / episodes (the paper: 30 / 456 = 6.58%).
- an uninterrupted run is a maximal stretch of one workspace's episodes between two interventions: it starts with
  the first episode after an intervention (or the workspace's first episode) and ends with the next flagged
  episode (included: the robot ran that one on its own, the person came after it) or the workspace's last episode.
  Its length is counted in episodes, in env steps (sum of ``steps``) and in seconds (``end_time`` of its last
  episode minus ``start_time`` of its first, or, without timestamps, steps x ``seconds_per_step``).
- robot time: the seconds summed over workspaces (the paper's one robot ran 6 h).
- a variant's seeds pooled: every seed's workspaces are workspaces of their own (counts and robot time add up,
  the longest run is the longest of any seed's); the seeds' own intervention ratios give the spread over seeds.

``findjax stats RUN.npz`` prints the table for a run saved with these field names as arrays; ``findjax stats RUN``
prints a run folder's, one line per variant (its seeds pooled) or per seed (:func:`study_stats`).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from findjax.tasks import CATEGORIES


# The paper's Table 1 (6 h autonomous run). Unstable physics has no real-robot counterpart.
PAPER_TABLE1 = {
    "robot_hours": 6.0,
    "episodes": 456,
    "episodes_without_intervention": 426,
    "interventions": 30,
    "by_category": (21, 7, 2, None),
    "intervention_ratio": 30 / 456,
    "longest_run_minutes": 48.0,
}


@dataclasses.dataclass(frozen=True)
class AutonomyStats:
    episodes: int
    episodes_without_intervention: int
    interventions: int
    by_category: tuple[int, int, int, int]
    intervention_ratio: float
    longest_run_episodes: int
    longest_run_steps: int | None  # None without ``steps``
    longest_run_seconds: float | None  # None without timestamps or seconds_per_step
    workspaces: int
    total_steps: int | None
    robot_seconds: float | None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _field(name: str, x, n: int | None, dtype) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1:
        raise ValueError(f"{name}: one value per episode (1-D) expected, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name}: {a.shape[0]} entries, but intervention has {n}")
    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: non-finite values")
    return a.astype(dtype)


def autonomy_stats(
    intervention,
    category=None,
    *,
    workspace=None,
    episode_index=None,
    steps=None,
    start_time=None,
    end_time=None,
    seconds_per_step: float | None = None,
) -> AutonomyStats:
    """Table-1 statistics from per-episode arrays (see the module docstring for the definitions)."""
    flag = np.asarray(intervention)
    if flag.ndim != 1:
        raise ValueError(f"intervention: one value per episode (1-D) expected, got shape {flag.shape}")
    n = flag.shape[0]
    if flag.dtype != bool:
        if not np.all(np.isin(flag, (0, 1))):
            raise ValueError("intervention: 0/1 or bool flags expected")
        flag = flag.astype(bool)
    cat = np.full(n, -1, np.int64) if category is None else _field("category", category, n, np.int64)
    if category is None and flag.any():
        raise ValueError("category: required when there are interventions")
    bad = flag & ((cat < 0) | (cat >= len(CATEGORIES)))
    if bad.any():
        raise ValueError(
            f"category: flagged episodes need a category in 0..{len(CATEGORIES) - 1}, got {np.unique(cat[bad])}"
        )
    ws = np.zeros(n, np.int64) if workspace is None else _field("workspace", workspace, n, np.int64)
    ep = np.arange(n) if episode_index is None else _field("episode_index", episode_index, n, np.int64)
    st = None if steps is None else _field("steps", steps, n, np.int64)
    if st is not None and (st < 0).any():
        raise ValueError("steps: negative episode length")
    if (start_time is None) != (end_time is None):
        raise ValueError("start_time/end_time: give both or neither")
    t0 = None if start_time is None else _field("start_time", start_time, n, np.float64)
    t1 = None if end_time is None else _field("end_time", end_time, n, np.float64)
    if t0 is not None and (t1 < t0).any():
        raise ValueError("end_time: an episode ends before it starts")
    if seconds_per_step is not None and not (np.isfinite(seconds_per_step) and seconds_per_step > 0):
        raise ValueError(f"seconds_per_step: a positive number, got {seconds_per_step!r}")

    order = np.lexsort((ep, ws))  # by workspace, then episode index (stable)
    flag, ws = flag[order], ws[order]
    st = None if st is None else st[order]
    if t0 is not None:
        t0, t1 = t0[order], t1[order]

    best_ep, best_steps, best_sec = 0, None if st is None else 0, None
    robot_sec = None
    has_time = t0 is not None or (st is not None and seconds_per_step is not None)
    if has_time:
        best_sec, robot_sec = 0.0, 0.0
    for w in np.unique(ws):
        idx = np.nonzero(ws == w)[0]
        f = flag[idx]
        # run id: a run ends with (and includes) a flagged episode
        run = np.concatenate([[0], np.cumsum(f[:-1])]) if idx.size else np.zeros(0, np.int64)
        for r in np.unique(run):
            m = idx[run == r]
            best_ep = max(best_ep, int(m.size))
            if st is not None:
                best_steps = max(best_steps, int(st[m].sum()))
            if t0 is not None:
                best_sec = max(best_sec, float(t1[m[-1]] - t0[m[0]]))
            elif has_time:
                best_sec = max(best_sec, float(st[m].sum()) * seconds_per_step)
        if t0 is not None:
            robot_sec += float(t1[idx[-1]] - t0[idx[0]])
        elif has_time:
            robot_sec += float(st[idx].sum()) * seconds_per_step

    n_int = int(flag.sum())
    by_cat = tuple(int(np.sum(flag & (cat[order] == c))) for c in range(len(CATEGORIES)))
    return AutonomyStats(
        episodes=n,
        episodes_without_intervention=n - n_int,
        interventions=n_int,
        by_category=by_cat,
        intervention_ratio=(n_int / n) if n else 0.0,
        longest_run_episodes=best_ep,
        longest_run_steps=best_steps,
        longest_run_seconds=best_sec,
        workspaces=int(np.unique(ws).size),
        total_steps=None if st is None else int(st.sum()),
        robot_seconds=robot_sec,
    )


def _dur(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    if seconds >= 3600:
        return f"{seconds / 3600:.2f} h"
    if seconds >= 60:
        return f"{seconds / 60:.1f} min"
    return f"{seconds:.1f} s"


def format_table(stats: AutonomyStats, paper: bool = True, title: str = "this run") -> str:
    """Markdown table of ``stats``, with the paper's Table 1 numbers in a second column when ``paper``."""
    p = PAPER_TABLE1
    rows = [
        ("robot time", _dur(stats.robot_seconds), f"{p['robot_hours']:g} h"),
        ("workspaces", str(stats.workspaces), "1"),
        ("episodes", str(stats.episodes), str(p["episodes"])),
        ("episodes without intervention", str(stats.episodes_without_intervention),
         str(p["episodes_without_intervention"])),
        ("interventions", str(stats.interventions), str(p["interventions"])),
    ]
    for name, mine, theirs in zip(CATEGORIES, stats.by_category, p["by_category"]):
        rows.append((f"- {name}", str(mine), "-" if theirs is None else str(theirs)))
    rows += [
        ("intervention ratio", f"{100 * stats.intervention_ratio:.2f}%", f"{100 * p['intervention_ratio']:.2f}%"),
        ("longest uninterrupted run", _dur(stats.longest_run_seconds), f"{p['longest_run_minutes']:g} min"),
        ("longest run (episodes)", str(stats.longest_run_episodes), "-"),
        ("longest run (env steps)", "-" if stats.longest_run_steps is None else str(stats.longest_run_steps), "-"),
    ]
    if paper:
        out = [f"| | {title} | paper (Table 1) |", "|---|---:|---:|"]
        out += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    else:
        out = [f"| | {title} |", "|---|---:|"]
        out += [f"| {a} | {b} |" for a, b, _ in rows]
    return "\n".join(out)


FIELDS = ("intervention", "category", "workspace", "episode_index", "steps", "start_time", "end_time")


def stats_from_npz(path: str, seconds_per_step: float | None = None) -> AutonomyStats:
    """Load a run's per-episode arrays (names in ``FIELDS``; ``intervention`` required) and compute the stats."""
    with np.load(path) as f:
        if "intervention" not in f:
            raise ValueError(f"{path}: no 'intervention' array (fields: {', '.join(FIELDS)})")
        kw = {k: f[k] for k in FIELDS if k in f}
    flags = kw.pop("intervention")
    category = kw.pop("category", None)
    return autonomy_stats(flags, category, seconds_per_step=seconds_per_step, **kw)


def _run_episodes(run_dir):
    from findjax.io import runs

    config = runs.read_config(run_dir)
    return config, runs.load_episodes(run_dir)


def _stats_of(ep: dict, member_ids, ctrl_dt: float) -> AutonomyStats:
    """Pooled statistics of the members ``member_ids``: each member's workspaces count as workspaces of their own."""
    sel = np.isin(ep["member"], list(member_ids))
    e = {k: v[sel] for k, v in ep.items()}
    ws = e["member"].astype(np.int64) * (int(ep["workspace"].max(initial=0)) + 1) + e["workspace"]
    return autonomy_stats(e["intervention"].astype(bool), e["category"], workspace=ws, episode_index=e["step"],
                          steps=e["steps"], seconds_per_step=ctrl_dt)


def stats_from_run(run_dir: str, member: int = 0) -> AutonomyStats:
    """Table-1 statistics of one member of a ``findjax train`` run folder (its ``episodes/`` records); a member
    the run does not hold raises SelectionError listing its members."""
    from findjax.analysis.members import select

    config, ep = _run_episodes(run_dir)
    select(config["members"], member=[member], where=str(run_dir))
    return _stats_of(ep, [member], config["train"]["sim"]["ctrl_dt"])


def study_stats(run_dir: str, variant=None, member=None, per_seed: bool = False) -> list[dict]:
    """Table 1 of a run per variant, its seeds pooled (or per seed with ``per_seed`` or ``member``).

    Rows ``{"variant", "seeds", "members", "stats", "ratio_per_seed"}``, in the run's order; ``variant`` (names)
    and ``member`` (indices) select, and a selection that matches nothing raises SelectionError listing what the
    run holds. A pooled row's workspaces are every seed's; ``ratio_per_seed`` holds each seed's intervention
    ratio (for the spread over seeds)."""
    from findjax.analysis.members import select

    config, ep = _run_episodes(run_dir)
    chosen = select(config["members"], variant=variant, member=member, where=str(run_dir))
    dt = config["train"]["sim"]["ctrl_dt"]
    groups: list[list[dict]] = []
    if per_seed or member is not None:
        groups = [[m] for m in chosen]
    else:
        for m in chosen:
            g = next((g for g in groups if g[0]["variant"] == m["variant"]), None)
            if g is None:
                groups.append([m])
            else:
                g.append(m)
    rows = []
    for g in groups:
        ids = [m["member"] for m in g]
        rows.append({"variant": g[0]["variant"], "seeds": [m["seed_index"] for m in g], "members": ids,
                     "stats": _stats_of(ep, ids, dt),
                     "ratio_per_seed": [_stats_of(ep, [i], dt).intervention_ratio for i in ids]})
    return rows


_SHORT_CATEGORIES = ("dropped", "hard to separate", "out of reach", "unstable")


def format_study(rows: list[dict], paper: bool = True) -> str:
    """Markdown table, one line per row of :func:`study_stats` naming its variant and seeds, and the paper's
    Table 1 as the last line when ``paper``. A pooled line's ratio is over all its episodes; "over seeds" is the
    mean of the seeds' ratios with the 95 % interval of that mean."""
    from findjax.analysis.intervals import mean_ci95

    head = (["variant", "seeds", "members", "workspaces", "robot time", "episodes", "without intervention",
             "interventions"] + list(_SHORT_CATEGORIES)
            + ["intervention ratio", "ratio over seeds (95 %)", "longest run", "longest (episodes)",
               "longest (env steps)"])
    lines = ["| " + " | ".join(head) + " |", "|---|---|---|" + "---:|" * (len(head) - 3)]
    for r in rows:
        st = r["stats"]
        seeds = ", ".join(str(s) for s in r["seeds"])
        over = "-"
        if len(r["ratio_per_seed"]) > 1:
            mean, half = mean_ci95(r["ratio_per_seed"])
            over = f"{100 * mean:.2f}% +- {100 * half:.2f}"
        cells = ([r["variant"], seeds + (" (pooled)" if len(r["seeds"]) > 1 else ""),
                  ", ".join(str(i) for i in r["members"]), str(st.workspaces), _dur(st.robot_seconds),
                  str(st.episodes), str(st.episodes_without_intervention), str(st.interventions)]
                 + [str(c) for c in st.by_category]
                 + [f"{100 * st.intervention_ratio:.2f}%", over, _dur(st.longest_run_seconds),
                    str(st.longest_run_episodes), "-" if st.longest_run_steps is None else str(st.longest_run_steps)])
        lines.append("| " + " | ".join(cells) + " |")
    if paper:
        p = PAPER_TABLE1
        cells = (["paper (Table 1)", "-", "-", "1", f"{p['robot_hours']:g} h", str(p["episodes"]),
                  str(p["episodes_without_intervention"]), str(p["interventions"])]
                 + ["-" if c is None else str(c) for c in p["by_category"]]
                 + [f"{100 * p['intervention_ratio']:.2f}%", "-", f"{p['longest_run_minutes']:g} min", "-", "-"])
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("categories: " + "; ".join(f"{a} = {b}" for a, b in zip(_SHORT_CATEGORIES, CATEGORIES)))
    return "\n".join(lines)
