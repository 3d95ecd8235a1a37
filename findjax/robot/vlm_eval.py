"""The paper's VLM evaluation (its Table 2): accuracy and latency of feasible-task selection over scene images and
of success judgement over pre/post image pairs, against labels; and a labelled set rendered from simulation.

A labelled set is a folder with ``manifest.json`` and PNG images::

    manifest.json   {"format": "findjax-vlm-eval", "version": 1, "labels": "oracle (simulation)", "image_size",
                     "scenes": [{"image": "scenes/scene_00000.png", "feasible": [short names]}, ...],
                     "pairs":  [{"pre": "pairs/pair_00000_pre.png", "post": "pairs/pair_00000_post.png",
                                 "task": short name, "instruction": ..., "success": bool}, ...]}

Any folder in that shape can be scored (real-robot images labelled by people, too). :func:`make_labelled_set`
writes one from simulation with oracle labels: scene images of fresh layouts (``findjax.sim.layouts``, arm at home) with the
feasible sets of ``findjax.agent.feasibility.feasibility(z)``, and pre/post pairs from scripted-expert episodes
(``findjax.policy.record.record_demos``, failures kept) labelled by the exact oracle judge
``findjax.agent.judge.judge(z_first, z_last, task)`` on the two states that are drawn. Images are the third-person
view (what the robot loop sends to the VLM), rendered with ``findjax.sim.render``.

Scores (:func:`evaluate`):

- selection: ``exact_accuracy`` = share of scenes whose feasible set is exactly the label; ``task_accuracy`` = share
  of (scene, task) decisions that are right (8 per scene); precision and recall of "feasible"; ``invalid`` = calls
  with no valid answer (scored as the empty set: the agent's fallback set is not the model's answer);
- judgement: ``accuracy`` over all pairs with an unjudged answer counted as wrong, ``accuracy_judged`` over the
  judged ones, ``unjudged`` count;
- latency of every call (all attempts included), mean and standard deviation (population, ddof = 0), in seconds.
"""
from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from findjax.tasks import NAMES, NUM_TASKS, TASKS, task_id

log = logging.getLogger(__name__)
MANIFEST = "manifest.json"
FORMAT = "findjax-vlm-eval"


# ---------------------------------------------------------------------------------------------------------------
# images and manifest
# ---------------------------------------------------------------------------------------------------------------
def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(np.asarray(img)[..., ::-1])):
        raise RuntimeError(f"{path}: could not write the PNG")


def read_image(path: str | os.PathLike) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"{path}: not a readable image")
    return np.ascontiguousarray(bgr[..., ::-1])


def load_manifest(folder: str | os.PathLike) -> dict:
    """The manifest of a labelled set, validated (ValueError naming the entry and field)."""
    folder = Path(folder)
    path = folder / MANIFEST
    try:
        man = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise FileNotFoundError(f"{path}: no manifest (make one with `findjax vlm-dataset`)") from err
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not JSON: {err}") from err
    if not isinstance(man, dict) or man.get("format") != FORMAT:
        raise ValueError(f"{path}: field 'format' must be {FORMAT!r}")
    for i, s in enumerate(man.get("scenes", [])):
        if not isinstance(s.get("image"), str) or not isinstance(s.get("feasible"), list):
            raise ValueError(f"{path}: scenes[{i}] needs 'image' (str) and 'feasible' (list of task names)")
        for name in s["feasible"]:
            if name not in NAMES:
                raise ValueError(f"{path}: scenes[{i}].feasible: unknown task {name!r}")
    for i, p in enumerate(man.get("pairs", [])):
        for f in ("pre", "post", "task"):
            if not isinstance(p.get(f), str):
                raise ValueError(f"{path}: pairs[{i}].{f} must be a string")
        if p["task"] not in NAMES:
            raise ValueError(f"{path}: pairs[{i}].task: unknown task {p['task']!r}")
        if not isinstance(p.get("success"), bool):
            raise ValueError(f"{path}: pairs[{i}].success must be true or false")
    return man


# ---------------------------------------------------------------------------------------------------------------
# generator (simulation, oracle labels)
# ---------------------------------------------------------------------------------------------------------------
def qpos_from_state(z: np.ndarray, proprio: np.ndarray, nq: int = 31) -> np.ndarray:
    """Full qpos [nq] from a scene-state vector z and ``Workspace.proprio`` (arm joints, gripper opening): enough
    to draw the scene (qpos order: arm 7, fingers 2, drawer, cube a, cube b, mug)."""
    from findjax.sim import scene as L

    z, p = np.asarray(z, np.float64), np.asarray(proprio, np.float64)
    q = np.zeros(nq)
    q[:7] = p[:7]
    q[7:9] = p[7] / 2.0
    q[9] = z[L.DRAWER_OPENING]
    q[10:17] = z[0:7]
    q[17:24] = z[7:14]
    q[24:31] = z[14:21]
    return q


_PROGRAMS: dict = {}


def programs(ws):
    """Jitted ``(layouts(keys) -> objects [N, nq-9], z_fn(qpos, qvel, site_xpos) -> z [N, Z])`` for ``ws``, built
    once per workspace object. z is ``Workspace.scene_state`` of positions whose kinematics C MuJoCo computed
    (:func:`scene_states`): tracing MJX's own forward pass takes ~15 s on a CPU, and z only reads positions,
    velocities and site positions."""
    import jax

    from findjax.robot.sim_robot import _Data, _State
    from findjax.sim.layouts import sample_layout

    key = id(ws)
    if key not in _PROGRAMS:
        z_fn = jax.jit(jax.vmap(lambda q, v, s: ws.scene_state(_State(_Data(q, v, s)))))
        _PROGRAMS[key] = (ws, (jax.jit(jax.vmap(sample_layout)), z_fn))
    return _PROGRAMS[key][1]


def scene_states(ws, qpos: np.ndarray) -> np.ndarray:
    """z [N, Z] of scenes at rest with positions ``qpos`` [N, nq] (kinematics by C MuJoCo)."""
    import mujoco

    m = ws.mj_model
    d = mujoco.MjData(m)
    qpos = np.asarray(qpos, np.float64).reshape(-1, m.nq)
    sites = np.empty((len(qpos), m.nsite, 3), np.float32)
    for i, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        sites[i] = d.site_xpos
    _, z_fn = programs(ws)
    return np.asarray(z_fn(qpos.astype(np.float32), np.zeros((len(qpos), m.nv), np.float32), sites))


def layout_qpos(ws, objects: np.ndarray) -> np.ndarray:
    """Full qpos [N, nq]: the arm at home (the keyframe), the objects and drawer at ``objects`` [N, nq - 9]."""
    objects = np.asarray(objects, np.float64)
    q = np.repeat(np.asarray(ws.home_qpos, np.float64)[None], len(objects), 0)
    q[:, 9:] = objects
    return q


def make_labelled_set(out: str | os.PathLike, *, scenes: int = 64, pairs_per_task: int = 8, seed: int = 0,
                      size: tuple[int, int] = (224, 224), ws=None, episodes: Sequence[dict] | None = None,
                      num_workspaces: int = 32, overwrite: bool = False) -> dict:
    """Render a labelled set into ``out`` (see the module docstring) and return its manifest.

    ``episodes``: recorded episodes (dicts with ``observation.state``, ``observation.proprio``, ``task``) to take
    the pairs from; default: ``pairs_per_task`` scripted-expert episodes per task, failures kept.
    """
    import jax

    import findjax  # noqa: F401
    from findjax.agent import feasibility as F
    from findjax.agent import judge as J
    from findjax.sim import render as RENDER
    from findjax.sim.workspace import Workspace

    out = Path(out)
    if (out / MANIFEST).exists() and not overwrite:
        raise FileExistsError(f"{out / MANIFEST} exists (pass overwrite=True / --overwrite)")
    if scenes < 0 or pairs_per_task < 0:
        raise ValueError(f"scenes and pairs_per_task must be >= 0, got {scenes}, {pairs_per_task}")
    ws = Workspace() if ws is None else ws
    key = jax.random.PRNGKey(seed)
    k_scene, k_demo = jax.random.split(key)
    man: dict = {"format": FORMAT, "version": 1, "labels": "oracle (simulation): findjax.agent.feasibility and "
                 "findjax.agent.judge", "image_size": list(size), "camera": "third_person", "seed": seed,
                 "scenes": [], "pairs": []}
    if scenes:
        layouts, _ = programs(ws)
        qpos = layout_qpos(ws, layouts(jax.random.split(k_scene, scenes)))
        z = scene_states(ws, qpos)
        feas = np.asarray(F.feasibility(z))
        imgs = RENDER.render_frames(ws, qpos, cameras=("third_person",), size=size)
        for i in range(scenes):
            rel = f"scenes/scene_{i:05d}.png"
            _write_png(out / rel, imgs[i])
            man["scenes"].append({"image": rel, "feasible": [NAMES[t] for t in range(NUM_TASKS) if feas[i, t]]})
    if episodes is None and pairs_per_task:
        import warnings

        from findjax.policy import record as demos

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            episodes = demos.record_demos(ws, k_demo, pairs_per_task, num_workspaces=num_workspaces,
                                          keep_failed=True)
    episodes = list(episodes or [])
    if episodes:
        z0 = np.stack([np.asarray(e["observation.state"])[0] for e in episodes])
        z1 = np.stack([np.asarray(e["observation.state"])[-1] for e in episodes])
        tasks = np.array([task_id(e["task"]) for e in episodes], np.int32)
        labels = np.asarray(J.judge(z0, z1, tasks))
        q = []
        for e in episodes:
            z, p = np.asarray(e["observation.state"]), np.asarray(e["observation.proprio"])
            q += [qpos_from_state(z[0], p[0], ws.mj_model.nq), qpos_from_state(z[-1], p[-1], ws.mj_model.nq)]
        imgs = RENDER.render_frames(ws, np.stack(q), cameras=("third_person",), size=size)
        for i, t in enumerate(tasks):
            pre, post = f"pairs/pair_{i:05d}_pre.png", f"pairs/pair_{i:05d}_post.png"
            _write_png(out / pre, imgs[2 * i])
            _write_png(out / post, imgs[2 * i + 1])
            man["pairs"].append({"pre": pre, "post": post, "task": NAMES[t], "instruction": TASKS[t].instruction,
                                 "success": bool(labels[i])})
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).write_text(json.dumps(man, indent=1), encoding="utf-8")
    return man


# ---------------------------------------------------------------------------------------------------------------
# scoring
# ---------------------------------------------------------------------------------------------------------------
def _lat(xs: Sequence[float]) -> dict:
    a = np.asarray(xs, np.float64)
    return {"mean_s": float(a.mean()) if a.size else None, "std_s": float(a.std()) if a.size else None, "n": int(a.size)}


def evaluate(agent, folder: str | os.PathLike, *, limit: int | None = None, what: str = "both") -> dict:
    """Score ``agent`` (``select_feasible(image)`` / ``judge(pre, post, instruction)``) on a labelled set."""
    if what not in ("both", "selection", "judge"):
        raise ValueError(f"what must be 'both', 'selection' or 'judge', got {what!r}")
    folder = Path(folder)
    man = load_manifest(folder)
    res: dict = {"set": str(folder), "labels": man.get("labels")}
    if what in ("both", "selection"):
        items = man.get("scenes", [])[:limit]
        exact, correct, tp, fp, fn, invalid, lat, per = 0, 0, 0, 0, 0, 0, [], []
        for s in items:
            label = np.zeros(NUM_TASKS, bool)
            label[[task_id(n) for n in s["feasible"]]] = True
            agent.last_feasible = None  # score this call's answer only: no fallback to another scene's set
            try:
                r = agent.select_feasible(read_image(folder / s["image"]))
                got, valid, latency, names = np.asarray(r.feasible, bool), bool(r.valid), r.latency_s, list(r.names)
            except Exception as err:  # noqa: BLE001 - NeedsHuman (no valid answer): scored as the empty set
                res_r = getattr(err, "result", None)
                got, valid = np.zeros(NUM_TASKS, bool), False
                latency, names = (res_r.latency_s if res_r is not None else float("nan")), []
            if not valid:
                got = np.zeros(NUM_TASKS, bool)
                invalid += 1
            exact += int(np.array_equal(got, label))
            correct += int((got == label).sum())
            tp += int((got & label).sum())
            fp += int((got & ~label).sum())
            fn += int((~got & label).sum())
            if np.isfinite(latency):
                lat.append(latency)
            per.append({"image": s["image"], "label": s["feasible"], "answer": names, "valid": valid,
                        "latency_s": latency})
        n = len(items)
        res["selection"] = {
            "n": n, "exact_accuracy": exact / n if n else None, "task_accuracy": correct / (n * NUM_TASKS) if n else None,
            "precision": tp / (tp + fp) if tp + fp else None, "recall": tp / (tp + fn) if tp + fn else None,
            "invalid": invalid, "latency": _lat(lat), "items": per}
    if what in ("both", "judge"):
        items = man.get("pairs", [])[:limit]
        right, judged, lat, per = 0, 0, [], []
        for p in items:
            r = agent.judge(read_image(folder / p["pre"]), read_image(folder / p["post"]), p["task"])
            ok = r.success is not None and bool(r.success) == p["success"]
            judged += int(r.success is not None)
            right += int(ok)
            lat.append(r.latency_s)
            per.append({"pre": p["pre"], "task": p["task"], "label": p["success"], "answer": r.success,
                        "latency_s": r.latency_s})
        n = len(items)
        res["judge"] = {"n": n, "accuracy": right / n if n else None,
                        "accuracy_judged": right / judged if judged else None, "unjudged": n - judged,
                        "latency": _lat(lat), "items": per}
    return res


def format_table(res: dict) -> str:
    """Markdown rows like the paper's Table 2."""
    rows = ["| | accuracy | latency (s) | n |", "|---|---:|---:|---:|"]

    def cell(acc, lat):
        a = "-" if acc is None else f"{100 * acc:.1f}%"
        t = "-" if lat["mean_s"] is None else f"{lat['mean_s']:.2f} +- {lat['std_s']:.2f}"
        return a, t

    if "selection" in res:
        s = res["selection"]
        a, t = cell(s["exact_accuracy"], s["latency"])
        rows.append(f"| task selection (exact set) | {a} | {t} | {s['n']} |")
        rows.append(f"| task selection (per task) | {cell(s['task_accuracy'], s['latency'])[0]} | | |")
    if "judge" in res:
        j = res["judge"]
        a, t = cell(j["accuracy"], j["latency"])
        rows.append(f"| success judgement | {a} | {t} | {j['n']} |")
    return "\n".join(rows)
