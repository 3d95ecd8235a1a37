"""Reset-free runs of FIND's persistent loop: scene recoveries (interventions) and in-loop success, and the loop's speed.

    python experiments/reset_free.py --workspaces 1024 --episodes 50 --policy expert,base --out reset_free.json

For each policy (``expert``: the scripted expert without imperfection; ``base``: the default imperfect base policy)
the loop runs ``--workspaces`` persistent workspaces with the performance-aware curriculum (shared history, K = 20,
initialised empty) in jitted chunks of ``--chunk`` control steps until every workspace has finished ``--episodes``
episodes (or its ``--time-budget`` runs out: the run is then written with ``"complete": false``); each
workspace's first ``--episodes`` episodes are kept (so every workspace counts the same). Reported:
Table-1 autonomy statistics (intervention ratio beside the paper's 6.58 %), interventions by category, the
oracle's per-task success inside the loop with episode counts, and throughput (env-steps/s and episodes/s over the
chunks after the first, which compiles).

``--sampler uniform`` runs the loop with the "no curriculum" sampler (uniform over the feasible tasks). The
curriculum spends its episodes where the policy fails, so a task that is seldom reachable and seldom failed
(unstack, for a base policy that seldom stacks) gets few episodes in a run of any practical length; to measure a
policy inside the loop on every task, ``--min-per-task N`` runs until every task has ``N`` judged episodes (or the
budget runs out) and keeps every finished episode (workspaces then differ in their counts; the Table-1 statistics
take each workspace's run as it stands). The JSON is rewritten after every chunk, so a run cut short keeps its
chunks. ``--pool A.json B.json ...`` runs nothing: it pools the named runs of ``--policy`` (e.g. seeds run side by
side) into per-task in-loop success with standard errors and the intervention ratio.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import findjax  # noqa: F401
import jax
import numpy as np

from findjax.agent.loop import LoopParams, make_loop
from findjax.analysis.table1 import PAPER_TABLE1, autonomy_stats, format_table
from findjax.policy.base import Imperfection, make_base_policy
from findjax.sim.workspace import Workspace
from findjax.tasks import NAMES


def run_policy(ws: Workspace, which: str, W: int, episodes: int, chunk: int, seed: int, max_chunks: int,
               time_budget: float = float("inf"), sampler: str = "curriculum", min_per_task: int = 0,
               on_chunk=None) -> dict:
    """One policy's reset-free run; ``on_chunk(result)``, if given, receives the result so far after every chunk."""
    imp = Imperfection.perfect() if which == "expert" else Imperfection()
    reset, act = make_base_policy(imp)
    init, step = make_loop(ws, W, reset, act)
    params = LoopParams(use_curriculum=jax.numpy.bool_(sampler == "curriculum"))

    @jax.jit
    def start(key):
        return init(key, params)

    @jax.jit
    def run_chunk(st, key):
        def body(s, k):
            s, ev, _ = step(s, k, params)
            return s, (ev.ended, ev.task, ev.success, ev.intervention, ev.category, ev.ep_len)
        return jax.lax.scan(body, st, jax.random.split(key, chunk))

    key = jax.random.PRNGKey(seed)
    st = start(jax.random.fold_in(key, 0))
    recs = {k: [] for k in ("workspace", "step", "task", "success", "intervention", "category", "length")}
    times, t_total, n = [], 0.0, 0
    run = dict(which=which, W=W, episodes=episodes, chunk=chunk, imp=imp, sampler=sampler, min_per_task=min_per_task)
    while True:
        t0 = time.perf_counter()
        st, (ended, task, succ, interv, cat, length) = run_chunk(st, jax.random.fold_in(key, n + 1))
        ended = np.asarray(ended)  # [chunk, W]: blocks until the chunk is done
        dt = time.perf_counter() - t0
        times.append(dt)
        t_total += dt
        ti, wi = np.nonzero(ended)
        recs["workspace"].append(wi)
        recs["step"].append(ti + n * chunk)
        for name, arr in (("task", task), ("success", succ), ("intervention", interv), ("category", cat),
                          ("length", length)):
            recs[name].append(np.asarray(arr)[ti, wi])
        n += 1
        done_per_ws = np.asarray(st.episodes)
        seen = np.concatenate(recs["task"])
        per_task = np.bincount(seen[seen >= 0], minlength=8)  # task -1: no task was feasible, no attempt
        print(f"[{which}] chunk {n}: {dt:.1f} s, episodes per workspace min {done_per_ws.min()} "
              f"mean {done_per_ws.mean():.1f}, per task min {per_task.min()}", flush=True)
        through = per_task.min() >= min_per_task if min_per_task else done_per_ws.min() >= episodes
        # stop when every workspace (with min_per_task: every task) is through, or before a chunk that would pass the
        # time budget (the run is then reported with "complete": false and what finished so far)
        last = through or n >= max_chunks or t_total + times[-1] > time_budget
        if last:
            break
        if on_chunk is not None:
            on_chunk(_summarise(ws, recs, times, n, **run)[0])
    res, stats = _summarise(ws, recs, times, n, **run)
    print(format_table(stats, title=f"{which}, {W} workspaces, {sampler} sampler"), flush=True)
    return res


def _summarise(ws, recs, times, n, which, W, episodes, chunk, imp, sampler, min_per_task):
    r = {k: np.concatenate(v) for k, v in recs.items()}
    # each workspace's episodes in time order: its first `episodes`, or with min_per_task all of them
    order = np.lexsort((r["step"], r["workspace"]))
    r = {k: v[order] for k, v in r.items()}
    idx_in_ws = np.arange(len(order)) - np.searchsorted(r["workspace"], r["workspace"], side="left")
    if not min_per_task:
        keep = idx_in_ws < episodes
        r = {k: v[keep] for k, v in r.items()}
        idx_in_ws = idx_in_ws[keep]
    tasked = r["task"] >= 0  # an episode without a task (-1) counts in the autonomy table, not per task
    per_task_n = np.bincount(r["task"][tasked], minlength=8)
    if min_per_task:
        complete = bool(per_task_n.min() >= min_per_task)
    else:
        complete = int(np.bincount(r["workspace"], minlength=W).min()) >= episodes

    stats = autonomy_stats(r["intervention"], np.where(r["intervention"], r["category"], -1),
                           workspace=r["workspace"], episode_index=idx_in_ws, steps=r["length"],
                           seconds_per_step=ws.config.ctrl_dt)
    per_task_s = np.bincount(r["task"][tasked], weights=r["success"][tasked].astype(float), minlength=8)
    rate = np.where(per_task_n > 0, per_task_s / np.maximum(per_task_n, 1), np.nan)
    later = times[1:] if len(times) > 1 else times
    steps_timed = W * chunk * len(later)
    eps_timed = sum(len(w) for w in recs["workspace"][1:]) if len(times) > 1 else len(order)
    res = {
        "policy": which, "workspaces": W, "sampler": sampler,
        "episodes_per_workspace": None if min_per_task else episodes, "min_per_task": min_per_task or None,
        "complete": complete,
        "chunks": n, "chunk_steps": chunk, "first_chunk_s (compile + run)": round(times[0], 1),
        "wall_s": round(sum(times), 1),
        "env_steps_per_s": round(steps_timed / sum(later)), "episodes_per_s": round(eps_timed / sum(later), 1),
        "autonomy": stats.as_dict(), "paper_intervention_ratio": PAPER_TABLE1["intervention_ratio"],
        "in_loop_success": {NAMES[t]: {"episodes": int(per_task_n[t]), "success": None if np.isnan(rate[t])
                                       else round(float(rate[t]), 4)} for t in range(8)},
        "in_loop_mean_success": None if np.isnan(rate).all() else round(float(np.nanmean(rate)), 4),
        "episode_weighted_success": round(float(r["success"].mean()), 4) if len(r["success"]) else None,
        "imperfection": imp._asdict(),
    }
    return res, stats


def pool(results: list[dict]) -> dict:
    """Pool runs of one policy: per-task episodes and success, the mean over tasks with its standard error (binomial,
    tasks independent), interventions by category and their ratio."""
    n = np.zeros(8)
    k = np.zeros(8)
    cats = np.zeros(4, int)
    for r in results:
        for t, name in enumerate(NAMES):
            e = r["in_loop_success"][name]
            n[t] += e["episodes"]
            k[t] += round(e["episodes"] * (e["success"] or 0.0))  # the JSON rounds rates to 4 places
        cats += np.asarray(r["autonomy"]["by_category"], int)
    if (n == 0).any():
        raise ValueError(f"pool: no episodes of {[NAMES[t] for t in np.flatnonzero(n == 0)]}")
    p = k / n
    episodes = int(n.sum())
    return {"runs": len(results), "episodes": episodes,
            "per_task": {NAMES[t]: {"episodes": int(n[t]), "success": float(p[t]),
                                    "stderr": float(np.sqrt(p[t] * (1 - p[t]) / n[t]))} for t in range(8)},
            "mean_over_tasks": float(p.mean()), "mean_stderr": float(np.sqrt((p * (1 - p) / n).sum()) / 8),
            "episode_weighted_success": float(k.sum() / episodes),
            "interventions": int(cats.sum()), "by_category": cats.tolist(),
            "intervention_ratio": float(cats.sum() / episodes)}


def _print_pool(pooled: dict):
    print("| task | episodes | success | standard error |\n|---|---:|---:|---:|")
    for name, e in pooled["per_task"].items():
        print(f"| {name} | {e['episodes']:,} | {100 * e['success']:.1f} % | {100 * e['stderr']:.1f} |")
    print(f"| mean over tasks | {pooled['episodes']:,} | {100 * pooled['mean_over_tasks']:.1f} % | "
          f"{100 * pooled['mean_stderr']:.1f} |")
    print(f"interventions {pooled['interventions']} ({100 * pooled['intervention_ratio']:.2f} %), by category "
          f"{pooled['by_category']}; episode-weighted success {100 * pooled['episode_weighted_success']:.1f} %")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workspaces", default="1024", help="one number, or one per --policy (comma-separated)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per workspace")
    p.add_argument("--policy", default="expert,base")
    p.add_argument("--chunk", type=int, default=1000, help="control steps per jitted call")
    p.add_argument("--max-chunks", type=int, default=100)
    p.add_argument("--time-budget", default="inf",
                   help="seconds of chunks per policy (comma-separated, one per --policy, or one for all): no chunk "
                        "starts that would end past it; an incomplete run is reported as such")
    p.add_argument("--sampler", default="curriculum", choices=("curriculum", "uniform"),
                   help="the performance-aware curriculum (shared history, K = 20) or uniform over feasible tasks")
    p.add_argument("--min-per-task", type=int, default=0,
                   help="run until every task has this many judged episodes (keeping all of them) instead of until "
                        "every workspace has --episodes")
    p.add_argument("--pool", nargs="+", metavar="JSON", help="pool these runs' results of --policy; run nothing")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join(os.environ.get("OUT", "."), "reset_free.json"))
    a = p.parse_args(argv)
    policies = a.policy.split(",")
    if not set(policies) <= {"expert", "base"}:
        p.error(f"--policy: {a.policy!r}; the policies are expert and base")
    if a.pool:
        if len(policies) != 1:
            p.error(f"--pool: name one --policy to pool, not {a.policy!r}")
        runs = []
        for path in a.pool:
            with open(path) as f:
                d = json.load(f)
            if policies[0] not in d:
                p.error(f"--pool: {path} has no {policies[0]!r} run")
            runs.append(d[policies[0]])
        _print_pool(pool(runs))
        return
    if a.min_per_task < 0:
        p.error(f"--min-per-task: {a.min_per_task}; give a count >= 0 (0: run until every workspace has --episodes)")

    def per_policy(flag, text, kind, low):
        try:
            vals = [kind(v) for v in text.split(",")]
        except ValueError:
            p.error(f"{flag}: {text!r} is not a number or a comma-separated list of them")
        if len(vals) not in (1, len(policies)) or not all(v > low for v in vals):  # (NaN fails too)
            p.error(f"{flag}: {text!r}; give one value > {low}, or one per policy ({len(policies)})")
        return vals * len(policies) if len(vals) == 1 else vals

    sizes = per_policy("--workspaces", a.workspaces, int, 0)
    budgets = per_policy("--time-budget", a.time_budget, float, 0)
    ws = Workspace()
    res = {"device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind, "jax": jax.__version__}
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)

    def write(which, r):
        res[which] = r
        tmp = a.out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(res, f, indent=1)
        os.replace(tmp, a.out)  # a run cut short leaves the last whole file

    for which, W, budget in zip(policies, sizes, budgets):
        r = run_policy(ws, which, W, a.episodes, a.chunk, a.seed, a.max_chunks, budget, a.sampler, a.min_per_task,
                       on_chunk=lambda r, which=which: write(which, r))
        write(which, r)
        print(which, json.dumps({k: v for k, v in r.items() if k != "imperfection"}), flush=True)


if __name__ == "__main__":
    main()
