"""Where a policy fails inside the persistent loop: every ended episode's task, verdict and scenes, kept for study.

    python experiments/loop_failures.py --workspaces 16 --steps 3000 --out loop_failures.npz
    python experiments/loop_failures.py --explain loop_failures.npz   # the tables again, and the failed unhangs
    python experiments/loop_failures.py --workspaces 32 --steps 6000 --seed 3 --trace --out lf.npz
        # also every step of every workspace (~15 MB for this size): each failed hang's waypoints and how far its
        # fingers were off the grasp as it came down, each hang that knocked the mug over step by step in the mug's
        # frame, each failed unhang's waypoints (how long each took, which were given up), and each recovery for
        # unstable physics or an object out of reach (when and on which waypoint)
    python experiments/loop_failures.py --explain lf.npz --episode 7   # one episode of a --trace file, step by step

Runs FIND's loop (shared curriculum, K = 20) with the scripted expert (``--policy expert``, the default) or the
default base policy, like experiments/reset_free.py, and keeps for every ended episode: the task, the oracle's
verdict, the length, whether a recovery followed and its category, the scene state at its start (``z_pre``) and
at its last step (``z_end``), the gripper site at its start and the task of the episode before it in that
workspace. Prints the in-loop success per task and, per task, the success split by the task that came before
(the scene the loop left is what fresh layouts do not have), the recoveries by category, and the episodes that
knocked the mug over. Small batches (16) on CPU; the same on a GPU at any size.
"""
from __future__ import annotations

import argparse
import os
import time

import findjax  # noqa: F401
import jax
import numpy as np

from findjax.agent import feasibility as F
from findjax.agent.loop import LoopParams, make_loop
from findjax.tasks import CATEGORIES, UNSTABLE_PHYSICS
from findjax.policy.base import Imperfection, make_base_policy
from findjax.policy.scripted import ExpertConfig
from findjax.sim import scene as L
from findjax.sim import rotations as rot
from findjax.sim.workspace import Thresholds, Workspace
from findjax.tasks import NAMES


def collect(which: str, W: int, steps: int, chunk: int, seed: int, trace: bool = False,
            sampler: str = "curriculum") -> dict:
    ws = Workspace()
    reset, act = make_base_policy(Imperfection.perfect() if which == "expert" else Imperfection())
    init, step = make_loop(ws, W, reset, act)
    params = LoopParams(use_curriculum=jax.numpy.bool_(sampler == "curriculum"))

    @jax.jit
    def run_chunk(st, key):
        def body(s, k):
            z_pre = s.z_pre
            if trace:  # before the step: the expert's waypoint index and the hand's orientation
                ex = s.policy.expert if hasattr(s.policy, "expert") else s.policy
                extra = (ex.idx, jax.vmap(ws.ee_pose)(s.sim)[1])
            s, ev, (z, _, action, _) = step(s, k, params)
            out = (ev.ended, ev.task, ev.success, ev.intervention, ev.category, ev.ep_len, z_pre, z)
            # --trace: every step of every workspace (the scene before the step, the executed action, the expert's
            # waypoint index and the hand's orientation)
            return s, out + ((z, action) + extra if trace else ())
        return jax.lax.scan(body, st, jax.random.split(key, chunk))

    key = jax.random.PRNGKey(seed)
    st = jax.jit(lambda k: init(k, params))(jax.random.fold_in(key, 0))
    out = {k: [] for k in ("workspace", "step", "task", "success", "intervention", "category", "length", "z_pre",
                           "z_end")}
    tr = {k: [] for k in ("trace_z", "trace_action", "trace_wp", "trace_hand_quat")} if trace else {}
    for n in range(-(-steps // chunk)):
        t0 = time.perf_counter()
        st, res = jax.device_get(run_chunk(st, jax.random.fold_in(key, n + 1)))
        ended, task, succ, interv, cat, length, z_pre, z = res[:8]
        for name, arr in zip(tr, res[8:]):
            tr[name].append(arr)
        ti, wi = np.nonzero(ended)
        for name, arr in (("task", task), ("success", succ), ("intervention", interv), ("category", cat),
                          ("length", length), ("z_pre", z_pre), ("z_end", z)):
            out[name].append(arr[ti, wi])
        out["workspace"].append(wi)
        out["step"].append(ti + n * chunk)
        print(f"chunk {n}: {time.perf_counter() - t0:.1f} s, {len(ti)} episodes ended", flush=True)
    r = {k: np.concatenate(v) for k, v in out.items()}
    order = np.lexsort((r["step"], r["workspace"]))
    r = {k: v[order] for k, v in r.items()}
    first = np.r_[True, r["workspace"][1:] != r["workspace"][:-1]]
    # the task before, in the same workspace (-1: the first episode, or the one after a recovery)
    prev = np.where(first, -1, np.r_[-1, r["task"][:-1]])
    prev = np.where(~first & np.r_[False, r["intervention"][:-1]], -1, prev)
    r["prev_task"] = prev
    r["ee_start"] = r["z_pre"][:, L.EE_POS]
    r.update({k: np.concatenate(v) for k, v in tr.items()})  # [steps, W, ...]
    return r


def summarize(r: dict) -> None:
    print("task: in-loop success (episodes); by the task before (-1 = fresh layout)")
    for t in range(8):
        m = r["task"] == t
        if not m.any():
            continue
        parts = []
        for p in np.unique(r["prev_task"][m]):
            mp = m & (r["prev_task"] == p)
            parts.append(f"{'fresh' if p < 0 else NAMES[p]} {r['success'][mp].mean():.0%} ({mp.sum()})")
        print(f"  {NAMES[t]}: {r['success'][m].mean():.1%} ({m.sum()}) | " + ", ".join(parts))
    per_task = [r["success"][r["task"] == t].mean() for t in range(8) if (r["task"] == t).any()]
    n, k = len(r["task"]), int(r["intervention"].sum())
    print(f"episodes {n}, mean of the per-task rates {np.mean(per_task):.1%}, scene recoveries after {k} "
          f"({k / max(n, 1):.2%})")
    if "category" in r:  # files written before the category was kept lack it
        for c, name in enumerate(CATEGORIES):
            m = r["intervention"] & (r["category"] == c)
            if m.any():
                after = ", ".join(f"{NAMES[t]} {int(np.sum(m & (r['task'] == t)))}" for t in range(8)
                                  if np.any(m & (r["task"] == t)))
                print(f"  {name}: {int(m.sum())} ({m.sum() / max(n, 1):.2%}); after {after}")
    # the episodes that knocked the mug over (_knocked_over)
    if "z_pre" in r and "z_end" in r:
        over = _knocked_over(r)
        by = ", ".join(f"{NAMES[t]} {int(np.sum(over & (r['task'] == t)))}" for t in range(8)
                       if np.any(over & (r["task"] == t)))
        print(f"episodes that left the mug neither upright nor hanging: {int(over.sum())}" + (f" ({by})" if by else ""))


def scene_features(r: dict) -> dict:
    """[episodes] boolean features of each episode's start scene (``z_pre``) that fresh layouts
    (``findjax.sim.layouts.sample_layout``) never or seldom have, by task family. Cube tasks read the cube the
    expert acts on (``choose_object``'s rule: cube a when both are sources) and the other cube; thresholds are the
    layout sampler's (cubes on the table at least 85 mm apart and 100 mm from the mug, inside x 0.33-0.53,
    y -0.08-0.12; a cube in the bowl on a slot 36 mm either side of its centre; a stack's top cube off by 4 mm
    (standard deviation) per axis; the mug within +-0.3 rad of its yaw)."""
    from findjax.sim.layouts import BOWL_CENTER, BOWL_SLOT

    z = np.asarray(r["z_pre"], np.float32)
    s = F.scene(z)
    task = r["task"]
    src = np.stack([np.asarray(f(s)) for f in (F.into_bowl_source, F.out_of_bowl_source, F.stack_source,
                                                F.unstack_source)])  # [4, N, 2]
    row = src[np.clip(task, 0, 3), np.arange(len(task))]
    obj = np.where(row[:, 0] | ~row[:, 1], 0, 1)
    pa, pb, pm = z[:, L.CUBE_A_POS], z[:, L.CUBE_B_POS], z[:, L.MUG_POS]
    pc = np.where(obj[:, None] == 0, pa, pb)  # the cube acted on
    po = np.where(obj[:, None] == 0, pb, pa)  # the other cube
    in_bowl = np.asarray(s.in_bowl)
    c_in_bowl = np.where(obj == 0, in_bowl[:, 0], in_bowl[:, 1])
    o_in_bowl = np.where(obj == 0, in_bowl[:, 1], in_bowl[:, 0])
    on_table = np.asarray(s.on_table)
    c_on_table = np.where(obj == 0, on_table[:, 0], on_table[:, 1])
    bowl = np.asarray(BOWL_CENTER, np.float32)
    slot = np.min(np.linalg.norm(pc[:, None, :2] - (bowl + np.array([[-BOWL_SLOT, 0], [BOWL_SLOT, 0]]))[None],
                                 axis=-1), axis=1)
    in_region = (pc[:, 0] >= 0.33) & (pc[:, 0] <= 0.53) & (pc[:, 1] >= -0.08) & (pc[:, 1] <= 0.12)
    d_cubes = np.linalg.norm(pc[:, :2] - po[:, :2], axis=-1)
    d_mug = np.linalg.norm(pc[:, :2] - pm[:, :2], axis=-1)
    qw, qx, qy, qz = z[:, L.MUG_QUAT].T
    yaw_m = np.degrees(np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy ** 2 + qz ** 2)))
    drawer = z[:, L.DRAWER_OPENING]
    cube = {
        "cube on the table outside the fresh region": c_on_table & ~in_region,
        "cube within 85 mm of the other (xy)": d_cubes < 0.085,
        "cube within 100 mm of the mug (xy)": d_mug < 0.1,
        "other cube in the bowl": o_in_bowl & ~c_in_bowl,
        "cube in the bowl > 10 mm off a slot": c_in_bowl & (slot > 0.01),
        "both cubes in the bowl": c_in_bowl & o_in_bowl,
        "stack > 8 mm off-centre": np.any(np.asarray(s.on_other), -1)
        & (np.linalg.norm(pa[:, :2] - pb[:, :2], axis=-1) > 0.008),
        "gripper not open at the start (< 70 mm)": z[:, L.GRIPPER_OPENING] < 0.07,
    }
    drawer_f = {
        "drawer part-open (0.02-0.12 m)": (drawer > 0.02) & (drawer < 0.12),
        "a cube on the cabinet": np.any(np.asarray(s.on_cabinet), -1),
        "gripper not open at the start (< 70 mm)": z[:, L.GRIPPER_OPENING] < 0.07,
    }
    mug = {
        "mug outside the fresh region": ~((pm[:, 0] >= 0.33) & (pm[:, 0] <= 0.47) & (pm[:, 1] >= -0.06)
                                          & (pm[:, 1] <= 0.10)),
        "mug's yaw more than 17 deg off (+-0.3 rad fresh)": np.abs(yaw_m) > 17.2,
        "a cube within 100 mm of the mug": np.min(np.stack([np.linalg.norm(pa[:, :2] - pm[:, :2], axis=-1),
                                                             np.linalg.norm(pb[:, :2] - pm[:, :2], axis=-1)]), 0)
        < 0.1,
        "gripper not open at the start (< 70 mm)": z[:, L.GRIPPER_OPENING] < 0.07,
    }
    unstack = {k: v for k, v in cube.items() if "of the other" not in k}  # a stack's cubes always are
    unhang = {k: v for k, v in mug.items() if k.startswith(("a cube", "gripper"))}  # the mug hangs on the tree
    return {0: cube, 1: cube, 2: cube, 3: unstack, 4: drawer_f, 5: drawer_f, 6: mug, 7: unhang}


def explain_scenes(r: dict) -> None:
    """Per task: the success of episodes whose start scene has each ``scene_features`` feature against those
    without it (episodes in brackets), and the success of the episodes with none of them."""
    feats = scene_features(r)
    print("in-loop success by a feature of the start scene: with it (episodes) | without it (episodes)")
    for t in range(8):
        m = r["task"] == t
        if not m.any():
            continue
        print(f"  {NAMES[t]}: {r['success'][m].mean():.1%} ({m.sum()})")
        none = m.copy()
        for name, f in feats[t].items():
            w, wo = m & f, m & ~f
            none &= ~f
            if w.any():
                print(f"    {name}: {r['success'][w].mean():.0%} ({w.sum()}) | "
                      f"{r['success'][wo].mean() if wo.any() else float('nan'):.0%} ({wo.sum()})")
        if none.any():
            print(f"    none of these: {r['success'][none].mean():.0%} ({none.sum()})")


def replay(r: dict, which: str, batch: int, seed: int, per_task: int | None = None) -> np.ndarray:
    """[episodes] success of ``which`` (the perfect expert or the default base policy) on each recorded episode's
    task from that episode's start scene (objects and drawer as ``z_pre`` has them, at rest), the arm at home: a
    fresh start from the loop's scene. ``per_task``: only the first that many episodes of each task (the rest
    -1). Runs ``batch`` episodes per compiled call (the last batch padded)."""
    from findjax.agent.evaluate import layout_from_z, make_rollout

    ws = Workspace()
    reset, act = make_base_policy(Imperfection.perfect() if which == "expert" else Imperfection())
    rollout = jax.jit(make_rollout(ws, reset, act, batch))
    sel = np.arange(len(r["task"]))
    if per_task is not None:
        sel = np.concatenate([np.flatnonzero(r["task"] == t)[:per_task] for t in range(8)])
    out = np.full(len(r["task"]), -1, np.int8)
    layouts = np.asarray(layout_from_z(r["z_pre"]))
    key = jax.random.PRNGKey(seed)
    for n, i0 in enumerate(range(0, len(sel), batch)):
        t0 = time.perf_counter()
        idx = sel[i0:i0 + batch]
        pad = np.concatenate([idx, np.repeat(idx[-1:], batch - len(idx))])
        res = jax.device_get(rollout(jax.random.fold_in(key, n), layouts[pad], r["task"][pad]))
        k = len(idx)
        out[idx] = np.where(res.feasible[:k], res.success[:k], -1)  # -1: infeasible from the arm's home start
        print(f"replay {which} batch {n}: {k} episodes, {time.perf_counter() - t0:.1f} s", flush=True)
    return out


def explain_replay(r: dict) -> None:
    """Per task: the in-loop success beside the replays' (``replay_expert``, ``replay_base``) on the same start
    scenes with the arm at home, over the episodes replayed."""
    cols = [k for k in ("replay_base", "replay_expert") if k in r]
    if not cols:
        return
    print("the loop's start scenes again, arm at home: in-loop success | " + " | ".join(cols) + " (episodes)")
    rates = {c: [] for c in ["loop"] + cols}
    for t in range(8):
        m = (r["task"] == t) & np.all([r[c] >= 0 for c in cols], axis=0)
        if not m.any():
            continue
        vals = [r["success"][m].mean()] + [(r[c][m] == 1).mean() for c in cols]
        for c, v in zip(["loop"] + cols, vals):
            rates[c].append(v)
        print(f"  {NAMES[t]}: " + " | ".join(f"{v:.1%}" for v in vals) + f" ({m.sum()})")
    print("  mean over tasks: " + " | ".join(f"{np.mean(v):.1%}" for v in rates.values()))


def _tilt_deg(q):
    return np.degrees(np.asarray(rot.tilt(np.asarray(q, np.float32))))


def _knocked_over(r: dict) -> np.ndarray:
    """[episodes] the mug started upright or hanging and ended neither, by the workspace's thresholds (upright: its
    axis within ``Thresholds.upright_cos`` of vertical; hanging, roughly: its centre above
    ``Thresholds.hang_min_z``)."""
    th = Thresholds()
    up_deg = float(np.degrees(np.arccos(th.upright_cos)))
    ok = [(_tilt_deg(zz[:, L.MUG_QUAT]) < up_deg) | (zz[:, L.MUG_POS][:, 2] > th.hang_min_z)
          for zz in (r["z_pre"], r["z_end"])]
    return ok[0] & ~ok[1]


def _episode(r: dict, i: int):
    """(workspace, [steps] trace indices) of episode ``i`` of a ``--trace`` record."""
    end, n = int(r["step"][i]), int(r["length"][i])
    return int(r["workspace"][i]), np.arange(end - n + 1, end + 1)


def _mm(v) -> str:
    return "(" + ", ".join(f"{x * 1000:.0f}" for x in v) + ")"


def _misalignment_deg(hand_quat, mug_quat):
    """Angle (deg, 0-90) between the fingers' closing axis (the hand's y) and the mug grasp's (the mug's x, level):
    the pads clear the mug's 6 cm body when it is small, and land on its rim near 45 deg."""
    closing = np.asarray(rot.to_mat(np.asarray(hand_quat, np.float32)))[:, 1]
    mx = np.asarray(rot.to_mat(np.asarray(mug_quat, np.float32)))[:, 0]
    a = np.degrees(np.arctan2(closing[1], closing[0]) - np.arctan2(mx[1], mx[0])) % 180.0
    return min(a, 180.0 - a)


def explain_unhang(r: dict, near_deg: float = 15.0) -> None:
    """The failed unhangs: the task before, the mug's tilt at the start beside the settled hang pose's, and where
    the mug ended (still on the tree or not); then how many started at least ``near_deg`` from the settled tilt."""
    from findjax.sim.layouts import HANG_QUAT

    settled = float(_tilt_deg(HANG_QUAT))
    fail = np.flatnonzero((r["task"] == NAMES.index("unhang_mug")) & ~r["success"])
    tilt0 = _tilt_deg(r["z_pre"][fail][:, L.MUG_QUAT])
    on_tree = r["z_end"][fail][:, L.FLAG["mug_on_tree"]] > 0.5
    print(f"failed unhangs: {len(fail)}; the settled hang pose's tilt {settled:.0f} deg")
    for i, t0, tree in zip(fail, tilt0, on_tree):
        p = r["prev_task"][i]
        print(f"  episode {i}: after {'a fresh layout' if p < 0 else NAMES[p]}, mug tilt at the start {t0:.0f} deg, "
              f"ended {'on the tree' if tree else 'off the tree'}")
    far = np.abs(tilt0 - settled) >= near_deg
    print(f"  on the tree at the end: {int(on_tree.sum())} of {len(fail)}; started >= {near_deg:.0f} deg from the "
          f"settled tilt: {int(far.sum())} (tilt {tilt0[far].min() if far.any() else float('nan'):.0f}-"
          f"{tilt0[far].max() if far.any() else float('nan'):.0f} deg), within: {int((~far).sum())}")
    every = np.flatnonzero(r["task"] == NAMES.index("unhang_mug"))
    away = np.abs(_tilt_deg(r["z_pre"][every][:, L.MUG_QUAT]) - settled) >= near_deg
    won = r["success"][every]
    print(f"  every unhang: {int(won[away].sum())} of {int(away.sum())} succeeded from >= {near_deg:.0f} deg off "
          f"the settled tilt, {int(won[~away].sum())} of {int((~away).sum())} from within")


def explain_hang(r: dict, moved_mm: float = 5.0) -> None:
    """With ``--trace``: every failed hang, one line each: its waypoints and, where the trace has the hand's
    orientation, the fingers' misalignment with the grasp (``_misalignment_deg``) as the final descent began
    (waypoint 2). Then the hangs that knocked the mug over, step by step: the waypoint during which the mug first
    moved ``moved_mm`` from where it stood, and around it, in the mug's frame at the episode's start (x: the fingers'
    closing direction of the grasp, y: towards the handle), the gripper site relative to the mug, the command, the
    site's speed, the grip, the fingers' misalignment, and which way the mug was pushed."""
    hang = NAMES.index("hang_mug")
    tz, ta, twp = r["trace_z"], r["trace_action"], r["trace_wp"]
    th = r.get("trace_hand_quat")
    fail = np.flatnonzero((r["task"] == hang) & ~r["success"])
    print(f"failed hangs: {len(fail)}")
    for i in fail:
        w, t = _episode(r, i)
        wp = twp[t, w]
        descent = np.flatnonzero(wp == 2)
        mis = ("" if th is None or not len(descent) else
               f"; fingers {_misalignment_deg(th[t[descent[0]], w], tz[t[0], w, L.MUG_QUAT]):.0f} deg off the "
               f"grasp as the final descent began")
        prev = "a fresh layout" if r["prev_task"][i] < 0 else NAMES[r["prev_task"][i]]
        print(f"  episode {i}: after {prev}, mug at {_mm(tz[t[0], w, L.MUG_POS])} mm{mis}; waypoints {_timeline(wp)}")
    over = np.flatnonzero((r["task"] == hang) & _knocked_over(r))
    print(f"hangs that left the mug neither upright nor hanging: {len(over)}")
    for i in over:
        w, t = _episode(r, i)
        z = tz[t, w]
        d = np.linalg.norm(z[:, L.MUG_POS] - z[0, L.MUG_POS], axis=-1)
        k = int(np.argmax(d > moved_mm / 1000)) if (d > moved_mm / 1000).any() else len(t) - 1
        print(f"  episode {i} (workspace {w}, steps {t[0]}-{t[-1]}, after "
              f"{'a fresh layout' if r['prev_task'][i] < 0 else NAMES[r['prev_task'][i]]}): mug moved "
              f"{moved_mm:.0f} mm at episode step {k}, waypoint {int(twp[t[k], w])}")
        print_steps(r, i, max(0, k - 6), k + 4)


def print_steps(r: dict, i: int, first: int = 0, last: int | None = None) -> None:
    """Episode ``i`` of a ``--trace`` record, steps ``first`` to ``last`` (exclusive; default: to its end), one line
    each, in the mug's frame at the episode's start (x: the fingers' closing direction of a mug grasp, y: towards the
    handle): the gripper site relative to the mug, the command, the site's speed, the grip, the gripper opening,
    the fingers' misalignment with the mug grasp (where the trace has the hand's orientation), where the mug has
    moved to and its tilt."""
    tz, ta, twp = r["trace_z"], r["trace_action"], r["trace_wp"]
    th = r.get("trace_hand_quat")
    w, t = _episode(r, i)
    z = tz[t, w]
    m0, q0 = z[0, L.MUG_POS], z[0, L.MUG_QUAT]
    R0 = np.asarray(rot.to_mat(np.asarray(q0, np.float32)))
    for j in range(first, min(len(t), len(t) if last is None else last)):
        rel = R0.T @ (z[j, L.EE_POS] - m0) * 1000
        push = R0.T @ (z[j, L.MUG_POS] - m0) * 1000
        v = np.linalg.norm(z[j, L.EE_POS] - z[max(j - 1, 0), L.EE_POS]) * 1000
        cmd = R0.T @ (ta[t[j], w, :3] - m0) * 1000
        mis = "" if th is None else f", fingers {_misalignment_deg(th[t[j], w], q0):4.1f} deg off"
        print(f"    step {j:3d} wp {int(twp[t[j], w]):2d}: site - mug ({rel[0]:6.1f}, {rel[1]:6.1f}, "
              f"{rel[2]:6.1f}) mm, command ({cmd[0]:6.1f}, {cmd[1]:6.1f}, {cmd[2]:6.1f}), speed {v:4.1f} "
              f"mm/step, grip {ta[t[j], w, 7]:.1f}, opening {z[j, L.GRIPPER_OPENING]:.3f}{mis}, mug moved "
              f"({push[0]:5.1f}, {push[1]:5.1f}, {push[2]:5.1f}) mm, tilt {_tilt_deg(z[j, L.MUG_QUAT]):4.1f} deg")


def _timeline(wp, give_up: int = ExpertConfig().max_wp_steps) -> str:
    """"waypoint:steps" for each waypoint of one episode's trace, in order (``*``: held until ``give_up``, the
    expert's ``max_wp_steps``)."""
    cut = np.flatnonzero(np.diff(wp)) + 1
    runs = np.split(wp, cut)
    return " ".join(f"{int(r[0])}:{len(r)}{'*' if len(r) >= give_up else ''}" for r in runs)


def explain_unhang_trace(r: dict) -> None:
    """With ``--trace``: each failed unhang's waypoints (index:steps spent, ``*`` where it was given up), the mug's
    position and tilt at the start and the end, and the gripper site at the start."""
    fail = np.flatnonzero((r["task"] == NAMES.index("unhang_mug")) & ~r["success"])
    print(f"failed unhangs, step by step: {len(fail)}")
    tz, twp = r["trace_z"], r["trace_wp"]
    for i in fail:
        w, t = _episode(r, i)
        z0, z1 = tz[t[0], w], tz[t[-1], w]
        print(f"  episode {i}: mug {_mm(z0[L.MUG_POS])} mm tilt {_tilt_deg(z0[L.MUG_QUAT]):.0f} -> "
              f"{_mm(z1[L.MUG_POS])} tilt {_tilt_deg(z1[L.MUG_QUAT]):.0f}; site at the start {_mm(z0[L.EE_POS])}; "
              f"waypoints {_timeline(twp[t, w])}")


def explain_recoveries(r: dict) -> None:
    """With ``--trace``: the recoveries for unstable physics and for an object outside the reachable box, each with
    its episode's waypoints. Unstable: the step from which the scene stopped changing (the workspace holds its last
    good state once the physics blew up) with the waypoint, the grip and every object there and 3 steps before.
    Outside reach: which object left the box (``Thresholds.reach_lo`` / ``reach_hi``, or the table), when, on which
    waypoint, and how fast it was moving."""
    th = Thresholds()
    lo, hi = np.asarray(th.reach_lo), np.asarray(th.reach_hi)
    objs = (("cube a", L.CUBE_A_POS, L.CUBE_A_QUAT), ("cube b", L.CUBE_B_POS, L.CUBE_B_QUAT),
            ("mug", L.MUG_POS, L.MUG_QUAT))
    tz, twp, ta = r["trace_z"], r["trace_wp"], r["trace_action"]
    reach, unstable = CATEGORIES.index("object outside reachable workspace"), UNSTABLE_PHYSICS
    sel = np.flatnonzero(r["intervention"] & np.isin(r["category"], (reach, unstable)))
    print(f"recoveries for an object out of reach or unstable physics, step by step: {len(sel)}")
    for i in sel:
        w, t = _episode(r, i)
        n = len(t)
        z, wp = tz[t, w], twp[t, w]
        prev = "a fresh layout" if r["prev_task"][i] < 0 else NAMES[r["prev_task"][i]]
        print(f"  episode {i}: {NAMES[r['task'][i]]} after {prev}, {CATEGORIES[r['category'][i]]}; waypoints "
              f"{_timeline(wp)}")
        if r["category"][i] == unstable:
            same = np.all(z[1:] == z[:-1], axis=1)
            k = n - 1
            while k > 0 and same[k - 1]:
                k -= 1
            print(f"    frozen from episode step {k} (waypoint {int(wp[k])}), grip {ta[t[k], w, 7]:.1f}, opening "
                  f"{z[k, L.GRIPPER_OPENING] * 1000:.0f} mm, site {_mm(z[k, L.EE_POS])}")
            for name, p, q in objs:
                j = max(k - 3, 0)
                print(f"      {name}: {_mm(z[k, p])} mm, tilt {_tilt_deg(z[k, q]):.0f} deg; 3 steps before "
                      f"{_mm(z[j, p])}, tilt {_tilt_deg(z[j, q]):.0f}")
        else:
            for name, p, _ in objs:
                pos = z[:, p]
                out = np.any((pos < lo) | (pos > hi), axis=1)
                if out.any():
                    k = int(np.argmax(out))
                    v = np.linalg.norm(pos[k] - pos[max(k - 1, 0)]) * 1000
                    print(f"    {name} left the box at episode step {k} (waypoint {int(wp[k])}), grip "
                          f"{ta[t[k], w, 7]:.1f}, at {_mm(pos[k])} mm moving {v:.0f} mm per step; it started at "
                          f"{_mm(pos[0])}, the site was at {_mm(z[k, L.EE_POS])}")


def load(paths) -> dict:
    """One record from one or more saved --out files: the per-episode arrays concatenated, each file's workspaces
    numbered after the previous file's. A --trace file's step-by-step arrays are kept only when it is alone."""
    if len(paths) == 1:
        d = np.load(paths[0])
        return {k: d[k] for k in d}
    recs, offset = [], 0
    for path in paths:
        d = np.load(path)
        rec = {k: d[k] for k in d if not k.startswith("trace_")}
        rec["workspace"] = rec["workspace"] + offset
        offset = int(rec["workspace"].max()) + 1
        recs.append(rec)
    keys = set.intersection(*(set(x) for x in recs))
    return {k: np.concatenate([x[k] for x in recs]) for k in sorted(keys)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--explain", nargs="+", default=None, metavar="NPZ", help="print the tables of saved --out "
                   "files (several: pooled, without the step-by-step tables), and their failed unhangs")
    p.add_argument("--policy", default="expert", choices=("expert", "base"))
    p.add_argument("--workspaces", type=int, default=16)
    p.add_argument("--steps", type=int, default=3000, help="control steps (every workspace)")
    p.add_argument("--chunk", type=int, default=250)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sampler", default="curriculum", choices=("curriculum", "uniform"),
                   help="the loop's task sampler: FIND's curriculum (shared history, K = 20) or uniform over the "
                   "feasible tasks (every task gets episodes)")
    p.add_argument("--out", default=os.path.join(os.environ.get("OUT", "."), "loop_failures.npz"))
    p.add_argument("--episode", type=int, default=None, metavar="I", help="with --explain of a --trace file: "
                   "print episode I step by step instead of the tables")
    p.add_argument("--replay", default=None, metavar="NPZ", help="replay the episodes of a saved --out file from "
                   "their start scenes with the arm at home, with the perfect expert and the default base policy, "
                   "and write the file back with replay_expert / replay_base added")
    p.add_argument("--replay-per-task", type=int, default=None, metavar="N",
                   help="with --replay: only the first N episodes of each task")
    p.add_argument("--replay-batch", type=int, default=64, help="with --replay: episodes per compiled call")
    p.add_argument("--trace", action="store_true", help="keep every step of every workspace in the file (about "
                   "0.3 kB per workspace-step before compression) and explain from it the hangs that knocked the mug "
                   "over, the failed unhangs and the recoveries for unstable physics or objects out of reach")
    a = p.parse_args(argv)
    if a.replay:
        d = np.load(a.replay)
        r = {k: d[k] for k in d}
        for which in ("base", "expert"):
            r[f"replay_{which}"] = replay(r, which, a.replay_batch, a.seed, a.replay_per_task)
            np.savez_compressed(a.replay, **r)  # after each policy, so a run cut short keeps the first
        explain_replay(r)
        return print("wrote", a.replay)
    if a.explain:
        r = load(a.explain)
        if a.episode is not None:
            w, t = _episode(r, a.episode)
            print(f"episode {a.episode}: {NAMES[r['task'][a.episode]]}, workspace {w}, steps {t[0]}-{t[-1]}, "
                  f"{'success' if r['success'][a.episode] else 'failure'}")
            return print_steps(r, a.episode)
        summarize(r)
        explain_scenes(r)
        explain_replay(r)
        explain_unhang(r)
        if "trace_z" in r:
            explain_hang(r)
            explain_unhang_trace(r)
            explain_recoveries(r)
        return None
    r = collect(a.policy, a.workspaces, a.steps, a.chunk, a.seed, a.trace, a.sampler)
    summarize(r)
    explain_scenes(r)
    if a.trace:
        explain_hang(r)
        explain_unhang_trace(r)
        explain_recoveries(r)
    np.savez_compressed(a.out, **r)
    print("wrote", a.out)


if __name__ == "__main__":
    main()
