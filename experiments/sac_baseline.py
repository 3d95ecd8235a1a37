"""The baseline a user would reach for (the training issue's study (f)): brax's SAC from scratch, with resets, on
FIND's tasks, on the same card and for the same wall-clock as a FIND run.

    python experiments/sac_baseline.py --time-budget 450 --out sac.json             # all eight tasks, one policy
    python experiments/sac_baseline.py --task open_drawer --dense --time-budget 120 --out sac_drawer.json

The environment is ``findjax.baselines.brax_env.FindTaskEnv``: the same scene, MJX physics and exact oracle judge as the
FIND loop, a fresh feasible start at every reset (biased towards the task's start condition), the sparse judge
reward (``--dense`` adds the shaping term, minus 0.1 x the gripper's distance to the task object in metres), the
4-D delta action (gripper-site motion bounded by the workspace's per-step limit, gripper command). ``--task all``
(default) is one policy for the eight tasks, each reset drawing one uniformly, the task as a one-hot in the
observation: the counterpart of FIND's one residual policy. No base policy, no demonstrations: this is SAC on its
own.

brax's trainer runs ``--timesteps`` environment steps and evaluates ``--evals`` times on ``--eval-envs`` fresh
episodes (brax's evaluator: ``eval/episode_success`` is the share of evaluation episodes the judge called a
success; with ``--task all`` the tasks of those episodes are drawn uniformly, so it estimates the mean over
tasks). ``--time-budget S`` ends the run at the first evaluation after S seconds of wall-clock (compiles included,
as they are in a FIND run's time); the report keeps every evaluation with its wall-clock. The JSON: the
configuration, the device, each evaluation (env steps, seconds, success, reward, SAC's losses) and the last
success.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import time

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import numpy as np

from findjax.tasks import TIME_LIMIT
from findjax.tasks import NAMES, task_id


class _OutOfTime(Exception):
    pass


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="all", help=f"'all' (default: one policy, a task drawn per reset) or one of {', '.join(NAMES)}")
    p.add_argument("--timesteps", type=int, default=20_000_000, help="environment steps (summed over envs)")
    p.add_argument("--time-budget", type=float, default=math.inf, help="seconds; stop at the first evaluation past it")
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--eval-envs", type=int, default=1024)
    p.add_argument("--evals", type=int, default=20, help="evaluations over the run (brax's num_evals)")
    p.add_argument("--episode-length", type=int, default=None,
                   help="time limit in control steps (default: the task's FIND time limit; with --task all the longest, 400)")
    p.add_argument("--dense", action="store_true", help="add the distance shaping term to the judge's reward")
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--updates-per-step", type=int, default=8, help="gradient updates per vectorised env step")
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--discount", type=float, default=0.99)
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--replay", type=int, default=2_000_000, help="replay capacity (transitions)")
    p.add_argument("--min-replay", type=int, default=8192)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON results file")
    a = p.parse_args(argv)
    if a.task != "all":
        try:
            task_id(a.task)
        except (KeyError, ValueError):
            p.error(f"--task: 'all' or one of {', '.join(NAMES)}, got {a.task!r}")
    for name in ("timesteps", "num_envs", "eval_envs", "evals", "batch_size", "updates_per_step", "replay"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(a, name)}")
    if a.episode_length is not None and a.episode_length < 1:
        p.error(f"--episode-length must be >= 1, got {a.episode_length}")
    if a.min_replay >= a.timesteps:
        p.error(f"--min-replay ({a.min_replay}) must be below --timesteps ({a.timesteps}): no training otherwise")
    try:
        a.hidden = tuple(int(h) for h in a.hidden.split(","))
    except ValueError:
        p.error(f"--hidden: comma-separated layer widths, got {a.hidden!r}")
    if not (a.time_budget > 0):
        p.error(f"--time-budget must be > 0 seconds, got {a.time_budget}")
    return a


def run(a: argparse.Namespace) -> dict:
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    from findjax.baselines.brax_env import FindTaskEnv, brax_jax_compat

    task = None if a.task == "all" else task_id(a.task)
    length = a.episode_length or (max(TIME_LIMIT) if task is None else TIME_LIMIT[task])
    # brax's EpisodeWrapper applies the time limit (and marks it as truncation, not a terminal state)
    env = FindTaskEnv(task, episode_length=None, dense=a.dense)
    rec = {"experiment": "sac_baseline", "task": a.task, "episode_length": length, "dense": a.dense,
           "num_envs": a.num_envs, "eval_envs": a.eval_envs, "timesteps": a.timesteps, "batch_size": a.batch_size,
           "updates_per_step": a.updates_per_step, "learning_rate": a.learning_rate, "discount": a.discount,
           "hidden": list(a.hidden), "replay": a.replay, "min_replay": a.min_replay, "seed": a.seed,
           "time_budget_s": a.time_budget, "device": str(jax.devices()[0].device_kind),
           "jax": jax.__version__, "evals": [], "stopped_by_budget": False}
    t0 = time.perf_counter()

    def write():
        if a.out:
            tmp = a.out + ".tmp"
            with open(tmp, "w") as f:
                json.dump(rec, f, indent=1)
            os.replace(tmp, a.out)

    def progress(step, metrics):
        m = {k: float(np.asarray(v)) for k, v in metrics.items() if np.size(v) == 1}
        e = {"env_steps": int(step), "wall_s": round(time.perf_counter() - t0, 1),
             "success": m.get("eval/episode_success"), "reward": m.get("eval/episode_reward"),
             "episode_length": m.get("eval/avg_episode_length"),
             "critic_loss": m.get("training/critic_loss"), "actor_loss": m.get("training/actor_loss"),
             "alpha": m.get("training/alpha")}
        for k in ("success", "reward", "critic_loss", "actor_loss"):
            if e[k] is not None and not np.isfinite(e[k]):
                raise FloatingPointError(f"SAC reported a non-finite {k} at {step} env steps: {e[k]}")
        rec["evals"].append(e)
        write()
        print(f"{step:>11d} env steps  {e['wall_s']:7.1f} s  success {e['success']:.3f}  reward {e['reward']:.3f}",
              flush=True)
        if e["wall_s"] >= a.time_budget:
            raise _OutOfTime

    try:
        with brax_jax_compat():
            sac.train(
                environment=env, num_timesteps=a.timesteps, episode_length=length, num_envs=a.num_envs,
                num_eval_envs=a.eval_envs, num_evals=a.evals, batch_size=a.batch_size,
                grad_updates_per_step=a.updates_per_step, learning_rate=a.learning_rate, discounting=a.discount,
                min_replay_size=a.min_replay, max_replay_size=a.replay, seed=a.seed, progress_fn=progress,
                deterministic_eval=True,
                network_factory=functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=a.hidden))
    except _OutOfTime:
        rec["stopped_by_budget"] = True
    rec["wall_s"] = round(time.perf_counter() - t0, 1)
    rec["final_success"] = rec["evals"][-1]["success"] if rec["evals"] else None
    write()
    return rec


def main(argv=None) -> int:
    rec = run(parse(argv))
    print(f"SAC from scratch on {rec['task']}: success {rec['final_success']:.3f} after "
          f"{rec['evals'][-1]['env_steps']} env steps, {rec['wall_s']} s on {rec['device']}"
          + (" (stopped by the time budget)" if rec["stopped_by_budget"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
