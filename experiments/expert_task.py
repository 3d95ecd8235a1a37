"""One task's scripted expert on fresh layouts, in small batches: the CPU harness for diagnosing expert failures.

    python experiments/expert_task.py --task stack --batch 16 --repeats 6 --out stack.npz
    python experiments/expert_task.py --explain stack.npz    # one line per failed episode
    python experiments/expert_task.py --explain unhang.npz --task unhang_mug  # --task for files without it

Runs only the chosen task's plan (no ``lax.switch`` over the eight), so a batch of 16 compiles in about a minute
and then runs in about 10 s on 2 CPU cores; ``--repeats`` batches with fresh layouts reuse the compiled program.
Prints the oracle's success per batch and overall; ``--out`` keeps, per episode, the start and end scene states,
the verdict and the scene state and waypoint index at every control step (to see where a failure starts).
Batches above ~32 workspaces stalled XLA:CPU on this project's 2-core machines (jaxlib 0.10.2); use repeats.
"""
from __future__ import annotations

import argparse
import time

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from findjax.agent import feasibility as F
from findjax.agent import judge as J
from findjax.agent.evaluate import TASK_LAYOUTS
from findjax.tasks import TIME_LIMIT
from findjax.policy import scripted as S
from findjax.sim import scene as L
from findjax.sim.layouts import sample_layout
from findjax.sim.workspace import Workspace
from findjax.tasks import NAMES


def make_run(ws: Workspace, task: int, n: int, cfg: S.ExpertConfig = S.ExpertConfig()):
    T = TIME_LIMIT[task]

    def act(st, z):
        return S.follow(cfg, st, S.PLANS[task](cfg, z, st), z)

    def run(key):
        lay = jax.vmap(lambda k: sample_layout(k, TASK_LAYOUTS[task]))(jax.random.split(key, n))
        sim = jax.vmap(ws.init)(lay)
        z0 = jax.vmap(ws.scene_state)(sim)
        st = jax.vmap(lambda z: S.expert_reset(task, z))(z0)

        def body(c, _):
            sim, st, ended = c
            z = jax.vmap(ws.scene_state)(sim)
            a, st2 = jax.vmap(act)(st, z)
            a = jnp.where(ended[:, None], sim.last_action, a)  # a finished episode holds its last action
            st2 = jax.tree.map(lambda x, y: jnp.where(ended.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), st, st2)
            sim = jax.vmap(ws.step)(sim, a)
            return (sim, st2, ended | st2.done), (st2.idx, z)

        (sim, st, _), (idx, zs) = jax.lax.scan(body, (sim, st, jnp.zeros(n, bool)), None, length=T)
        z1 = jax.vmap(ws.scene_state)(sim)
        return dict(z0=z0, z1=z1, success=J.judge(z0, z1, jnp.full(n, task, jnp.int32)),
                    feasible=F.feasibility(z0)[:, task], steps=st.t, idx=idx, z=zs)

    return jax.jit(run)


UNHANG_OPEN_WP = 11  # unhang's open waypoint: the mug has been set down
PICK_OPEN_WP = 10  # a pick and place's first open command after the grasp (scripted._pick_and_place)


def explain(path: str, task: int | None = None) -> None:
    """One line per feasible episode the oracle failed: its length, the waypoint it ended on, whether the physics
    froze (the workspace's ``unstable`` guard holds the state: a step where nothing in z moved, arm included,
    before the end), how far any cube ended from the table's centre (the larger of |x - 0.45| and |y|), and the
    hand's largest sideways travel from where it stood when the first open command after the grasp
    (``PICK_OPEN_WP`` of a pick and place) began; for a cube task also how many picked cubes turned in the grasp
    (``lift_tilt``). For unhang (the file's task, or ``task`` for files without one) also where the mug
    was set down (its nearest put-down spot), how far it ended from the nearer cube and its final tilt, and at
    the end a tally of successes per put-down spot over the feasible episodes that set the mug down."""
    d = np.load(path)
    z, idx = d["z"], d["idx"]
    task = int(d["task"]) if "task" in d else task
    unhang = task == NAMES.index("unhang_mug")
    spots = np.asarray(S.PLACE_SPOTS)
    bad = np.flatnonzero(d["feasible"] & ~d["success"])
    print(f"{path}: {len(bad)} failed of {int(d['feasible'].sum())} feasible")
    if task is not None and task <= 3:
        lifted, tilted = lift_tilt(z, d["z0"])
        f = d["feasible"]
        print(f"  the picked cube tilted > 15 deg when 6 cm above its start: {int(np.sum(tilted & f))} of "
              f"{int(np.sum(lifted & f))} lifted")
    for e in bad:
        n = int(d["steps"][e])
        still = np.all(np.abs(np.diff(z[:n, e, :L.EE_POS.stop], axis=0)) < 1e-9, axis=1)
        ee = z[:, e, L.EE_POS]
        rel = np.flatnonzero(idx[:n, e] >= PICK_OPEN_WP)
        side = np.linalg.norm(ee[rel[0]:n, :2] - ee[rel[0], :2], axis=-1).max() if len(rel) else float("nan")
        cubes = np.stack([d["z1"][e, L.CUBE_A_POS], d["z1"][e, L.CUBE_B_POS]])
        far = np.abs(cubes[:, :2] - np.asarray([0.45, 0.0])).max()
        line = (f"  episode {e}: {n} steps, ended on waypoint {int(idx[n - 1, e])}, physics froze: "
                f"{bool(still.any())}, a cube ended {far:.2f} m from (0.45, 0), hand's sideways travel from the "
                f"release {side:.3f} m")
        if unhang:
            down = _set_down_xy(z, idx, e)
            mug = d["z1"][e, L.MUG_POS]
            near = np.linalg.norm(cubes[:, :2] - mug[:2], axis=-1).min()
            tilt = np.degrees(float(S.rot.tilt(d["z1"][e, L.MUG_QUAT])))
            line += (f"; mug set down at spot {_spot(spots, down)}, ended {near:.3f} m from the nearer cube, "
                     f"tilt {tilt:.0f} deg")
        print(line)
    if unhang:  # successes per put-down spot
        tally = {}
        for e in np.flatnonzero(d["feasible"]):
            down = _set_down_xy(z, idx, e)
            if down is not None:
                k = _spot(spots, down)
                ok, tot = tally.get(k, (0, 0))
                tally[k] = (ok + int(d["success"][e]), tot + 1)
        print("  successes per put-down spot: " + ", ".join(f"{k} {ok}/{tot}" for k, (ok, tot) in sorted(tally.items())))


def _set_down_xy(z, idx, e):
    """The mug's (x, y) at the first step of unhang's open waypoint, or None if the episode never got there."""
    t = np.flatnonzero(idx[:, e] >= UNHANG_OPEN_WP)
    return z[t[0], e, L.MUG_POS][:2] if len(t) else None


def _spot(spots, xy):
    return "none" if xy is None else str(tuple(float(v) for v in spots[np.argmin(np.linalg.norm(spots - xy, axis=-1))]))


def _tilt_deg(q):
    """[...] degrees between a cube's nearest-to-vertical axis and the vertical."""
    w, x, y, zq = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    col = np.stack([2 * (x * zq - y * w), 2 * (y * zq + x * w), 1 - 2 * (x * x + y * y)])  # third row of R
    return np.degrees(np.arccos(np.clip(np.max(np.abs(col), 0), -1.0, 1.0)))


def lift_tilt(z, z0, height=0.06, limit=15.0):
    """Per episode ([n] bool each): whether a cube rose ``height`` above its start, and whether it was tilted more
    than ``limit`` deg at the first step it was that high (a grasp that caught on something turns the cube in
    the hand). ``z``: [T, n, Z] per step, ``z0``: [n, Z] at the start."""
    lifted, tilted = np.zeros(z.shape[1], bool), np.zeros(z.shape[1], bool)
    for pos, quat in ((L.CUBE_A_POS, L.CUBE_A_QUAT), (L.CUBE_B_POS, L.CUBE_B_QUAT)):
        up = z[:, :, pos][..., 2] > z0[None, :, pos][..., 2] + height  # [T, n]
        t = np.argmax(up, 0)
        hit = up.any(0) & ~lifted
        tilted |= hit & (_tilt_deg(z[t, np.arange(z.shape[1]), quat]) > limit)
        lifted |= hit
    return lifted, tilted


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--explain", default=None, metavar="NPZ", help="describe the failures in a saved --out file")
    p.add_argument("--task", help="task name or id")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help=".npz with every episode's trajectory")
    a = p.parse_args(argv)
    if a.explain:
        t = None
        if a.task is not None:
            t = NAMES.index(a.task) if a.task in NAMES else int(a.task) if a.task.isdigit() else None
        return explain(a.explain, t)
    if a.task is None:
        p.error("--task is required (or --explain NPZ)")
    task = NAMES.index(a.task) if a.task in NAMES else int(a.task) if a.task.isdigit() else -1
    if not 0 <= task < len(NAMES):
        raise SystemExit(f"--task: one of {NAMES} or 0..7, got {a.task!r}")
    run = make_run(Workspace(), task, a.batch)
    outs = []
    for r in range(a.repeats):
        t0 = time.perf_counter()
        o = jax.device_get(run(jax.random.fold_in(jax.random.PRNGKey(a.seed), r)))
        f = np.asarray(o["feasible"])
        print(f"batch {r}: {np.asarray(o['success'])[f].mean():.3f} of {f.sum()} feasible "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)
        outs.append(o)
    cat = {k: np.concatenate([o[k] for o in outs], axis=1 if k in ("idx", "z") else 0) for k in outs[0]}
    f = cat["feasible"]
    print(f"{NAMES[task]}: {cat['success'][f].mean():.3f} over {f.sum()} feasible episodes")
    if task <= 3:
        lifted, tilted = lift_tilt(cat["z"], cat["z0"])
        print(f"  the picked cube tilted > 15 deg when 6 cm above its start: {int(np.sum(tilted & f))} of "
              f"{int(np.sum(lifted & f))} lifted")
    if a.out:
        np.savez_compressed(a.out, task=np.int32(task), **cat)


if __name__ == "__main__":
    main()
