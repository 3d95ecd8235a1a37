"""What a residual could reach: the default base policy with its errors cancelled by an oracle, per task.

    python experiments/residual_ceiling.py --tasks 0,1,2,3,4,5,6,7 --batch 16 --repeats 2

For each task, fresh layouts where it is feasible (``agent.evaluate.TASK_LAYOUTS``), judged by the exact oracle at
the end of the episode (the policy's done or the task's time limit), three rows on the same layouts and keys:

- ``base``: the default base policy (``policy.base``), as the training starts from;
- ``offset cancelled``: every executed position is the base's minus this episode's offset (systematic bias +
  jitter): the best a position-only residual can do; noise and the premature release stay;
- ``bias cancelled``: only the task's systematic part of the offset (``policy.base.task_bias``) is taken off, the
  episode's jitter stays: what a residual that knows the task but not the episode could do (a constant
  correction per task, the easiest thing for the learner to find);
- ``offset cancelled, no early release``: also without the premature release, however far the residual would
  have to move the command for it (the ``--bounded`` rows keep it inside a residual's box);
- with ``--bounded 0.1:1,0.1:20``: ``bounded rs:gs, offset cancelled, release held``, the oracle inside a
  residual's box: its target is the plan without the premature release, minus the episode's offset; the executed
  action is the base's moved towards it by at most ``residual_scales`` (``rs`` on every dimension, ``rs * gs`` on
  the gripper) times ``delta_range``, then clipped to the action box. The presets' box (0.1:1) allows 3.0-4.5 cm
  of position and 0.05 of the gripper command. The row is the ceiling of a residual with those bounds;
- with ``--bias-scales 0.5,2``: ``base, bias x k``, the base policy with its systematic offset scaled by k (the
  oracle's bias term run backwards), for calibrating an imperfection without recompiling per value;
- with ``--explore-scales 1,6``: ``base, collection noise x k``, the base policy with the noise the training loop
  adds while collecting before the actor has learnt anything: ``u = tanh(N(0, (k * fixed_std)^2))`` per
  dimension, combined as the learner does (``findjax.rl.redq.combine_actions``, the presets' residual scale and
  fixed std). ``hparams.explore_scale = k`` widens it; this row says what that costs the episodes themselves.

The corrected rows tell the base policy what was executed (``BaseState.executed``), as the training loop does, so
its waypoints count as reached where the arm reached the corrected command. Runs one task's episodes at a time on
CPU (batches above ~32 workspaces stalled XLA:CPU on 2 cores); ``--repeats`` reuses the compiled program.
"""
from __future__ import annotations

import argparse
import json
import re
import time

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.agent.evaluate import TASK_LAYOUTS
from findjax.tasks import TIME_LIMIT
from findjax.policy.base import Imperfection, make_base_policy, task_bias
from findjax.policy.scripted import ExpertConfig
from findjax.rl import config as rl_config
from findjax.rl.redq import combine_actions
from findjax.sim.layouts import sample_layout
from findjax.sim.workspace import Workspace
from findjax.tasks import NAMES
from findjax.train.config import RESIDUAL_LEARNER

UNBOUNDED = (float("inf"),) * 8  # a row's reach per dimension: the oracle's target executed as it is
# (name, imperfection, cancel the episode's whole offset, cancel only the task's bias)
ROWS = (("base", Imperfection(), 0.0, 0.0), ("offset cancelled", Imperfection(), 1.0, 0.0),
        ("bias cancelled", Imperfection(), 0.0, 1.0),
        ("offset cancelled, no early release", Imperfection(early_release=(0.0,) * 8), 1.0, 0.0))


def make_run(ws: Workspace, task: int, n: int, imp: Imperfection, expert: ExpertConfig = ExpertConfig()):
    """``run(key, cancel, cancel_bias, noise, hold=False, reach=UNBOUNDED) -> (success, feasible, length)``, each [n];
    ``cancel`` in [0, 1] scales the oracle's correction of the whole offset, ``cancel_bias`` of the task's bias
    alone, ``noise`` the collection noise's std in the actor's units (0: none); ``hold``: the oracle's target is the
    plan without the premature release; ``reach`` [8]: the residual's scale per dimension (``residual_scales``),
    the executed action then the base's moved towards the target by at most ``reach * delta_range`` and clipped to
    the action box (``UNBOUNDED``: the target itself); all traced, so every row shares one program."""
    reset, act = make_base_policy(imp, expert)
    T = TIME_LIMIT[task]
    space = rl_config.ee_pose_space(pos_low=ws.config.ee_low, pos_high=ws.config.ee_high)
    scale = float(rl_config.default_hparams().residual_scale)
    low, high = jnp.asarray(space.low, jnp.float32), jnp.asarray(space.high, jnp.float32)
    dr = jnp.asarray(space.delta_range, jnp.float32)

    bias = task_bias(imp)[task]

    def run(key, cancel, cancel_bias, noise, hold=False, reach=UNBOUNDED):
        r = jnp.asarray(reach, jnp.float32) * dr
        k_lay, k_pol, k_run = jax.random.split(key, 3)
        lay = jax.vmap(lambda k: sample_layout(k, TASK_LAYOUTS[task]))(jax.random.split(k_lay, n))
        sim = jax.vmap(ws.init)(lay)
        z0 = jax.vmap(ws.scene_state)(sim)
        tasks = jnp.full(n, task, jnp.int32)
        st = jax.vmap(reset)(jax.random.split(k_pol, n), tasks, z0)

        def body(c, k):
            sim, st, ended, length = c
            z = jax.vmap(ws.scene_state)(sim)
            k_act, k_u = jax.random.split(k)
            keys = jax.random.split(k_act, n)
            proposed, st2 = jax.vmap(act)(st, z, keys)
            held, _ = jax.vmap(act)(st._replace(early=jnp.zeros_like(st.early)), z, keys)  # same noise
            a = jnp.where(hold, held, proposed).at[:, :3].add(-cancel * st.offset - cancel_bias * bias)
            bounded = proposed + jnp.clip(a - proposed, -r, r)
            a = jnp.where(jnp.all(jnp.isfinite(r)), jnp.clip(bounded, low, high), a)
            u = jnp.tanh(noise * jax.random.normal(k_u, a.shape))
            a = jnp.where(noise > 0, combine_actions(space, a, u, scale), a)  # noise 0: the rows as before
            st2 = st2.executed(proposed, a)
            a = jnp.where(ended[:, None], sim.last_action, a)  # a finished episode holds its last action
            st2 = jax.tree.map(lambda x, y: jnp.where(ended.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), st, st2)
            sim = jax.vmap(ws.step)(sim, a)
            length = jnp.where(ended, length, length + 1)
            return (sim, st2, ended | st2.expert.done | (length >= T), length), None

        init = (sim, st, jnp.zeros(n, bool), jnp.zeros(n, jnp.int32))
        (sim, st, _, length), _ = jax.lax.scan(body, init, jax.random.split(k_run, T))
        z1 = jax.vmap(ws.scene_state)(sim)
        return J.judge(z0, z1, tasks), F.feasibility(z0)[:, task], length

    return jax.jit(run)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="0,1,2,3,4,5,6,7", help="task ids or names, comma-separated")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--explore-scales", default="", help="comma-separated k: add a row of the base policy with "
                   "the training loop's collection noise at hparams.explore_scale = k (e.g. 1,6)")
    p.add_argument("--still-speed", type=float, default=ExpertConfig().still_speed,
                   help="metres per step under which a still waypoint counts as reached (ExpertConfig.still_speed; "
                        "a large value turns the rule off)")
    p.add_argument("--no-oracle", action="store_true", help="skip the oracle rows (offset / bias cancelled)")
    p.add_argument("--imperfection", default="default", choices=("default", "jitter_dominant"),
                   help="the base policy's errors to start from: policy.base's default or "
                        "Imperfection.jitter_dominant() (most of the offset drawn per episode)")
    p.add_argument("--bias-m", default="", help="the systematic offset per task in metres, 8 comma-separated values "
                   "(or one for all), replacing policy.base.DEFAULT_BIAS in every row")
    p.add_argument("--jitter-m", default="", help="the per-episode jitter's std per task, as --bias-m")
    p.add_argument("--bias-scales", default="", help="comma-separated k: add a row of the base policy with its "
                   "systematic offset times k (one compiled program for all k: the oracle's bias term at 1 - k)")
    p.add_argument("--bounded", default="", help="comma-separated rs:gs: add a row of the oracle inside a "
                   "residual's box (residual_scale rs, gripper_scale gs) that cancels the offset and holds the "
                   "gripper through the premature release (e.g. 0.1:1,0.1:20)")
    p.add_argument("--rows", default="", help="comma-separated row names to run (default: all; "
                   "a comma followed by a space is part of a name, as in 'offset cancelled, no early release')")
    p.add_argument("--out", default=None, help="JSON with the table")
    a = p.parse_args(argv)
    tasks = [NAMES.index(t) if t in NAMES else int(t) for t in a.tasks.split(",")]
    change = {}
    for name, arg in (("bias_m", a.bias_m), ("jitter_m", a.jitter_m)):
        if arg:
            try:
                v = tuple(float(x) for x in arg.split(","))
            except ValueError:
                p.error(f"--{name.replace('_', '-')}: numbers expected, got {arg!r}")
            if len(v) not in (1, 8) or min(v) < 0:
                p.error(f"--{name.replace('_', '-')}: 1 or 8 values >= 0 expected, got {arg!r}")
            change[name] = v * 8 if len(v) == 1 else v
    std = RESIDUAL_LEARNER["fixed_std"]  # the presets' exploration std (actor units)
    rows = [r + (0.0, False, UNBOUNDED) for r in (ROWS[:1] if a.no_oracle else ROWS)]
    if a.rows:
        keep = re.split(r",(?! )", a.rows)  # a comma and a space belong to a row's name
        unknown = [r for r in keep if r not in [row[0] for row in ROWS]]
        if unknown:
            p.error(f"--rows: unknown row(s) {unknown}; rows are {[row[0] for row in ROWS]}")
        rows = [r for r in rows if r[0] in keep]
    rows += [(f"base, collection noise x {k}", Imperfection(), 0.0, 0.0, float(k) * std, False, UNBOUNDED)
             for k in filter(None, a.explore_scales.split(","))]
    rows += [(f"base, bias x {k}", Imperfection(), 0.0, 1.0 - float(k), 0.0, False, UNBOUNDED)
             for k in filter(None, a.bias_scales.split(","))]
    for spec in filter(None, a.bounded.split(",")):
        try:
            rs, gs = (float(x) for x in spec.split(":"))
        except ValueError:
            p.error(f"--bounded: rs:gs pairs of numbers expected, got {spec!r}")
        if not (0 < rs <= 1 and 0 <= gs < float("inf")):
            p.error(f"--bounded: rs must be in (0, 1] and gs finite and >= 0, got {spec!r}")
        hp = rl_config.default_hparams(residual_scale=rs, gripper_scale=gs)
        reach = tuple(float(x) for x in rl_config.residual_scales(hp, 8))
        rows.append((f"bounded {rs:g}:{gs:g}, offset cancelled, release held", Imperfection(), 1.0, 0.0, 0.0,
                     True, reach))
    if a.imperfection == "jitter_dominant":
        jd = Imperfection.jitter_dominant()
        change = {"bias_m": jd.bias_m, "jitter_m": jd.jitter_m, **change}
    rows = [(name, imp._replace(**change), *rest) for name, imp, *rest in rows]
    ws = Workspace()
    table = []
    for task in tasks:
        runs = {}  # rows with the same imperfection share one compiled program (``cancel`` is traced)
        for name, imp, cancel, cancel_bias, noise, hold, reach in rows:
            if imp not in runs:
                runs[imp] = make_run(ws, task, a.batch, imp, ExpertConfig(still_speed=a.still_speed))
            run = runs[imp]
            t0 = time.perf_counter()
            succ, lens = [], []
            for r in range(a.repeats):
                out = run(jax.random.PRNGKey(100 + r), cancel, cancel_bias, noise, hold, reach)
                s, f, n = jax.device_get(out)
                succ.append(np.asarray(s)[np.asarray(f)])
                lens.append(np.asarray(n))
            s, n = np.concatenate(succ), np.concatenate(lens)
            row = {"task": NAMES[task], "row": name, "success": float(s.mean()), "episodes": int(s.size),
                   "mean_length": float(n.mean())}
            table.append(row)
            print(f"{NAMES[task]:18s} {name:36s} {row['success']:.3f} ({s.size} episodes, mean length "
                  f"{row['mean_length']:.0f}; {time.perf_counter() - t0:.0f} s)", flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(table, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
