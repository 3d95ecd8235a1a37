"""The run folder: the one module that writes and reads what ``findjax train`` / ``findjax sweep`` leave behind.

- ``config.json``     the resolved configuration, the members (variant x seed) and the scale conventions;
- ``metrics.jsonl``   one record per chunk and member (online steps, episodes, rolling success, curriculum p_i,
                      interventions by category, learner losses, throughput);
- ``evals.jsonl``     one record per independent evaluation and member (per-task and mean oracle success);
- ``episodes/``       ``chunk_NNNNNN.npz``: one row per ended episode (``EPISODE_FIELDS``), the Table-1 record;
- ``checkpoints/``    the whole training state (``findjax.io.checkpoint``);
- ``final_eval.json`` the final evaluation, ``demos.json`` what demonstrations went in, ``summary.json`` the last
                      records and the wall time.
"""
from __future__ import annotations

import json
import math
import pathlib
from typing import Any, Mapping

import numpy as np

from findjax.io.atomic import atomic_write, atomic_write_text
from findjax.io.metrics import read_records

CONFIG = "config.json"
METRICS = "metrics.jsonl"
EVALS = "evals.jsonl"
SUMMARY = "summary.json"
FINAL_EVAL = "final_eval.json"
DEMOS = "demos.json"
EPISODES = "episodes"
CHECKPOINTS = "checkpoints"

EPISODE_FIELDS = ("member", "workspace", "step", "task", "success", "reward", "intervention", "category", "steps")


class RunFolderError(FileNotFoundError):
    """A path that is not a (complete enough) run folder; the message names the path and what is missing."""


def _dir(run_dir) -> pathlib.Path:
    return pathlib.Path(run_dir)


def is_run(run_dir) -> bool:
    return (_dir(run_dir) / CONFIG).is_file()


def require_run(run_dir) -> pathlib.Path:
    """The folder as a path, or RunFolderError naming what is missing."""
    p = _dir(run_dir)
    if not p.exists():
        raise RunFolderError(f"{p}: no such folder")
    if not p.is_dir():
        raise RunFolderError(f"{p}: not a folder")
    if not (p / CONFIG).is_file():
        raise RunFolderError(f"{p}: not a run folder (no {CONFIG})")
    return p


def jsonable(obj: Any) -> Any:
    """``obj`` with numpy scalars and arrays as Python values and non-finite floats as the strings ``"NaN"``,
    ``"Infinity"``, ``"-Infinity"`` (strict JSON; ``float()`` reads them back; the metric logs' convention)."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return "NaN" if math.isnan(obj) else ("Infinity" if obj > 0 else "-Infinity")
    return obj


def write_json(run_dir, name: str, obj: Any) -> None:
    """Write ``name`` in the run folder atomically, as strict JSON (see :func:`jsonable`)."""
    atomic_write_text(_dir(run_dir) / name, json.dumps(jsonable(obj), indent=1, allow_nan=False))


def read_json(run_dir, name: str) -> Any:
    path = _dir(run_dir) / name
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RunFolderError(f"{path}: not found") from None
    except json.JSONDecodeError as e:
        raise RunFolderError(f"{path}: not valid JSON ({e})") from None


def read_config(run_dir) -> dict:
    return read_json(require_run(run_dir), CONFIG)


def read_metrics(run_dir) -> list[dict]:
    path = _dir(run_dir) / METRICS
    return read_records(path) if path.exists() else []


def read_evals(run_dir) -> list[dict]:
    path = _dir(run_dir) / EVALS
    return read_records(path) if path.exists() else []


def episodes_path(run_dir, chunk: int) -> pathlib.Path:
    return _dir(run_dir) / EPISODES / f"chunk_{chunk:06d}.npz"


def save_episodes(run_dir, chunk: int, m: Mapping, step0: int) -> None:
    """Every episode that ended in chunk ``chunk`` (``m``: the chunk's per-step arrays ``[S, T, W]``), one row each.

    ``step`` is the vectorised step at which it ended, ``steps`` its length, ``reward`` the judge's verdict and
    ``success`` the oracle's; ``intervention``/``category`` the scene recovery after it (category -1 if none)."""
    ended = np.asarray(m["ended"])
    s_i, t_i, w_i = np.nonzero(ended)
    cols = {"member": s_i, "workspace": w_i, "step": t_i + step0 + 1}
    for k, src in (("task", "task"), ("success", "success"), ("reward", "reward"), ("intervention", "intervention"),
                   ("category", "category"), ("steps", "ep_len")):
        cols[k] = np.asarray(m[src])[s_i, t_i, w_i]
    path = episodes_path(run_dir, chunk)
    atomic_write(path, lambda tmp: np.savez(open(tmp, "wb"), **{k: cols[k] for k in EPISODE_FIELDS}))


def load_episodes(run_dir) -> dict[str, np.ndarray]:
    """All episode rows of a run folder, in chunk order."""
    files = sorted(_dir(run_dir).joinpath(EPISODES).glob("chunk_*.npz"))
    if not files:
        raise RunFolderError(f"{run_dir}: no {EPISODES}/chunk_*.npz (the run has finished no chunk)")
    parts = [dict(np.load(f, allow_pickle=False)) for f in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in EPISODE_FIELDS}


def _columns(records: list[dict]) -> dict[str, np.ndarray]:
    keys = sorted({k for r in records for k in r})
    cols = {}
    for k in keys:
        vals = [r.get(k) for r in records]
        if all(isinstance(v, (int, float)) or v is None for v in vals):
            cols[k] = np.array([np.nan if v is None else float(v) for v in vals])
        else:
            cols[k] = np.array(vals, dtype=object)
    return cols


def load_run(run_dir) -> dict[str, Any]:
    """``{"path", "config", "members", "metrics": [per member: {field: array over chunks}],
    "evals": [per member: {field: array over evaluations}]}``. Fields are the flattened record keys
    (``success/stack``, ``curriculum_p/open_drawer``, ...)."""
    p = require_run(run_dir)
    config = read_config(p)
    members = config["members"]

    def split(records):
        per = [[] for _ in members]
        for r in records:
            per[int(r["member"])].append(r)
        return [_columns(rs) for rs in per]

    return {"path": str(p), "config": config, "members": members,
            "metrics": split(read_metrics(p)), "evals": split(read_evals(p))}
