"""The demonstration dataset: scripted-expert (or any recorded) episodes as a LeRobot v3.0 dataset.

Per-episode arrays (one dict per episode, time leading, ``T`` = steps until the policy's done):

=====================  ===============  ===============================================================================
key                    dtype, shape     meaning
=====================  ===============  ===============================================================================
observation.state      float32 [T, 53]  the scene-state vector z before each action (``findjax.sim.scene``)
observation.proprio    float32 [T, 16]  ``Workspace.proprio``: 7 joint positions, gripper opening, gripper-site
                                        position (3), hand quaternion (4), last gripper command. The full robot
                                        proprioception a real recording would hold; the learner's 4-D sim proprio
                                        (``sim.features.proprio_from_z``) is recomputed from z when filling the buffer.
action                 float32 [T, 8]   the commanded action sent to ``Workspace.step`` (position, quaternion w-first,
                                        gripper); ``step`` applies its documented clamps (box clip, renormalised
                                        quaternion) on top, as a robot's controller would.
next.reward            float32 [T]      1.0 at the last step if the oracle judged the episode a success, else 0
next.done              bool [T]         True at the last step only
task                   str              the task's instruction (``findjax.tasks.INSTRUCTIONS``)
=====================  ===============  ===============================================================================
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from findjax.sim import scene as L
from findjax.tasks import task_id

FPS = 50  # control rate of the workspace (ctrl_dt = 20 ms)
ROBOT_TYPE = "franka_panda_sim"
PROPRIO_DIM = 16
ACT_DIM = 8

PROPRIO_NAMES = ([f"joint{i}" for i in range(1, 8)] + ["gripper_opening", "ee_x", "ee_y", "ee_z", "hand_qw",
                 "hand_qx", "hand_qy", "hand_qz", "gripper_cmd"])
ACTION_NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (L.Z_SIZE,), "names": list(L.NAMES)},
    "observation.proprio": {"dtype": "float32", "shape": (PROPRIO_DIM,), "names": PROPRIO_NAMES},
    "action": {"dtype": "float32", "shape": (ACT_DIM,), "names": ACTION_NAMES},
    "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    "next.done": {"dtype": "bool", "shape": (1,), "names": None},
}
REQUIRED = ("observation.state", "action", "next.reward", "next.done")  # observation.proprio is optional on read
_NP_DTYPE = {"float32": np.float32, "bool": np.bool_}


def check_episode(ep, i: int = 0, *, file: str | None = None) -> int:
    """Validate one episode dict (keys, dtypes, shapes, finiteness, known task); returns its length.
    Raises ``LeRobotFormatError`` (a ValueError) naming the episode, the field and, if given, the file."""
    from findjax.io.lerobot import LeRobotFormatError

    def err(msg, field):
        raise LeRobotFormatError(f"episode {i}: {msg}", file=file, field=field)

    if not hasattr(ep, "keys"):
        err("must be a dict of arrays", None)
    for k in REQUIRED:
        if k not in ep:
            err(f"missing feature {k!r}", k)
    if "task" not in ep or not isinstance(ep["task"], str):
        err("'task' must be the episode's instruction (one string)", "task")
    try:
        task_id(ep["task"])
    except ValueError as e:
        err(str(e), "task")
    n = None
    for k, ft in FEATURES.items():
        if k not in ep:
            continue
        a = np.asarray(ep[k])
        shape = ft["shape"]
        want = None if a.ndim == 0 else (a.shape[0],) if shape == (1,) else (a.shape[0], shape[0])
        if a.shape != want:
            err(f"shape {a.shape}, expected (T,{'' if shape == (1,) else ' ' + str(shape[0])})", k)
        if a.dtype != _NP_DTYPE[ft["dtype"]]:
            err(f"dtype {a.dtype}, expected {ft['dtype']}", k)
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            err(f"length {a.shape[0]} differs from the other features' {n}", k)
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            err("non-finite values", k)
    if n == 0:
        err("empty episode", "observation.state")
    done = np.asarray(ep["next.done"])
    if not done[-1] or done[:-1].any():
        err("next.done must be True at the last step only", "next.done")
    return int(n)


def save_demos(root, episodes: Sequence[dict], *, overwrite: bool = False) -> None:
    """Write ``episodes`` as a LeRobot v3.0 dataset at ``root`` (atomically; ``findjax.io.lerobot``)."""
    from findjax.io.lerobot import write_dataset

    for i, ep in enumerate(episodes):
        check_episode(ep, i)
    feats = {k: dict(v) for k, v in FEATURES.items()}
    if not all("observation.proprio" in ep for ep in episodes):
        feats.pop("observation.proprio")
    eps = [{k: ep[k] for k in feats} for ep in episodes]
    write_dataset(root, eps, [ep["task"] for ep in episodes], FPS, feats, ROBOT_TYPE, overwrite=overwrite)


def load_demos(root) -> list[dict]:
    """Read a demonstration dataset (LeRobot v3.0) back: episode dicts with the keys of :func:`findjax.policy.record.record_demos`
    (``observation.proprio`` only if the dataset has it). Errors name the file and the field."""
    from findjax.io.lerobot import INFO_PATH, LeRobotFormatError, read_dataset, read_info

    info = read_info(root)
    feats = info["features"]
    for k in REQUIRED + ("observation.proprio",):
        ft = feats.get(k)
        if ft is None:
            if k in REQUIRED:
                raise LeRobotFormatError(f"missing feature {k!r}: not a findjax demonstration dataset",
                                         file=INFO_PATH, field=f"features.{k}")
            continue
        want = FEATURES[k]
        if ft.get("dtype") != want["dtype"] or tuple(ft.get("shape", ())) != tuple(want["shape"]):
            raise LeRobotFormatError(f"feature {k!r} is {ft.get('dtype')} {ft.get('shape')}, expected "
                                     f"{want['dtype']} {list(want['shape'])}", file=INFO_PATH, field=f"features.{k}")
    _, raw = read_dataset(root)
    keys = [k for k in FEATURES if k in feats]
    out = []
    for i, ep in enumerate(raw):
        d = {k: ep[k] for k in keys}
        d["task"] = ep["task"] if isinstance(ep["task"], str) else None
        check_episode(d, i, file=str(root))
        out.append(d)
    return out
