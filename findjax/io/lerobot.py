"""LeRobot v3.0 datasets written and read with numpy + pyarrow only (no torch, no ``datasets``, no pandas).

Layout (LeRobot ``codebase_version`` "v3.0", as its own code defines it)::

    root/
      meta/info.json                                  codebase_version, robot_type, totals, chunks_size,
                                                      data_files_size_in_mb, video_files_size_in_mb, fps,
                                                      splits, data_path, video_path, features
      meta/stats.json                                 per feature: min, max, mean, std, count, q01 q10 q50 q90 q99
      meta/tasks.parquet                              one row per task: column ``task_index`` (int64), pandas
                                                      index ``task`` (the instruction string)
      meta/episodes/chunk-000/file-000.parquet        one row per episode: episode_index, tasks, length,
                                                      data/chunk_index, data/file_index, dataset_from_index,
                                                      dataset_to_index, stats/<feature>/<stat>...,
                                                      meta/episodes/chunk_index, meta/episodes/file_index
      data/chunk-000/file-000.parquet                 one row per frame, one row group per episode; columns are
                                                      the features in info.json order (user features, then
                                                      timestamp, frame_index, episode_index, index, task_index)

Features: numeric ``shape == [1]`` features are plain parquet scalar columns (HF ``Value``), numeric ``[n]``
features are ``fixed_size_list<n>`` columns (HF ``Sequence(length=n)``), ``"image"`` features are HF ``Image``
structs ``{bytes: PNG bytes, path: "frame-000000.png"}`` embedded in the parquet, ``"string"`` features are string
columns. Videos (``"video"`` dtype, mp4 files) are not encoded or decoded here.

Arrays in and out: a scalar feature is ``(T,)``, a vector feature ``(T, n)``, an image feature ``(T, H, W, C)``
uint8, one episode per dict. ``read_dataset`` returns each episode with every feature of ``info.json`` (the five
default ones included) and ``"task"``: the episode's instruction (a ``str``), or a ``(T,)`` array of strings when
the episode's frames carry several tasks.

Crash safety: :class:`DatasetWriter` persists each finished episode before ``add_episode`` returns. Every file is
replaced atomically (temporary file, fsync, ``os.replace``) and ``meta/info.json`` is written last: it is the
commit record. Rows of episodes or tasks beyond ``info.json``'s totals (an interrupted commit) are ignored by the
reader and trimmed by :meth:`DatasetWriter.resume`.

pyarrow is imported lazily, inside the functions that need it: ``import findjax.io.lerobot`` works without it.
"""
from __future__ import annotations

import json
import os
import shutil
import uuid

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from findjax.io.atomic import atomic_write, atomic_write_text, fsync_dir, tmp_name

__all__ = [
    "CODEBASE_VERSION",
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_DATA_FILE_SIZE_IN_MB",
    "DEFAULT_VIDEO_FILE_SIZE_IN_MB",
    "INFO_PATH",
    "STATS_PATH",
    "TASKS_PATH",
    "DEFAULT_EPISODES_PATH",
    "DEFAULT_DATA_PATH",
    "DEFAULT_VIDEO_PATH",
    "DEFAULT_FEATURES",
    "INFO_KEYS",
    "EPISODE_COLUMNS",
    "STAT_KEYS",
    "LeRobotFormatError",
    "DatasetWriter",
    "write_dataset",
    "read_dataset",
    "read_info",
    "read_tasks",
    "read_stats",
    "read_episodes_meta",
    "infer_features",
]

# ---------------------------------------------------------------------------------------------------------------
# v3.0 constants (values from lerobot/datasets/utils.py, lerobot/utils/constants.py, dataset_metadata.py)
# ---------------------------------------------------------------------------------------------------------------
CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000  # max number of files per chunk directory
DEFAULT_DATA_FILE_SIZE_IN_MB = 100  # max size of one data / episodes parquet file
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
DATA_DIR = "data"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DEFAULT_EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_DATA_PATH = DATA_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"
IMAGE_FILE_PATTERN = "frame-{frame_index:06d}.png"

# The five features every v3.0 dataset carries, appended after the user's features.
DEFAULT_FEATURES: dict[str, dict] = {
    "timestamp": {"dtype": "float32", "shape": (1,), "names": None},
    "frame_index": {"dtype": "int64", "shape": (1,), "names": None},
    "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
    "index": {"dtype": "int64", "shape": (1,), "names": None},
    "task_index": {"dtype": "int64", "shape": (1,), "names": None},
}

# meta/info.json keys, in the order LeRobot v3.0 (v0.4.0 create_empty_dataset_info) writes them.
INFO_KEYS = (
    "codebase_version",
    "robot_type",
    "total_episodes",
    "total_frames",
    "total_tasks",
    "chunks_size",
    "data_files_size_in_mb",
    "video_files_size_in_mb",
    "fps",
    "splits",
    "data_path",
    "video_path",
    "features",
)

# meta/episodes columns besides stats/<feature>/<stat> (and videos/<key>/... for video datasets).
EPISODE_COLUMNS = (
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
    "meta/episodes/chunk_index",
    "meta/episodes/file_index",
)

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)  # q01 q10 q50 q90 q99
STAT_KEYS = ("min", "max", "mean", "std", "count") + QUANTILE_KEYS

_NUMERIC_DTYPES = frozenset(
    "bool int8 int16 int32 int64 uint8 uint16 uint32 uint64 float16 float32 float64".split()
)
_MB = 1024**2


class LeRobotFormatError(ValueError):
    """A LeRobot dataset (or the data given to write one) does not follow the v3.0 format.

    ``file`` is the dataset file concerned (relative to the root where known), ``field`` the key/column/feature.
    """

    def __init__(self, message: str, *, file: str | os.PathLike | None = None, field: str | None = None):
        self.file = None if file is None else str(file)
        self.field = field
        where = []
        if self.file is not None:
            where.append(f"file {self.file}")
        if field is not None:
            where.append(f"field {field!r}")
        super().__init__(f"{message} ({', '.join(where)})" if where else message)


# ---------------------------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------------------------
def _arrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:  # pragma: no cover - pyarrow is installed in the test environment
        raise ImportError(
            "findjax.io.lerobot needs pyarrow to read or write parquet files: pip install 'findjax[data]'"
        ) from e
    return pa, pq


def _next_chunk_file(chunk_index: int, file_index: int, chunks_size: int) -> tuple[int, int]:
    """LeRobot's update_chunk_file_indices: the next file, rolling into a new chunk after chunks_size files."""
    if file_index == chunks_size - 1:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


_fsync_dir, _tmp_name, _atomic_write = fsync_dir, tmp_name, atomic_write


def _atomic_write_parquet(path: Path, tables: Sequence[Any]) -> None:
    """One parquet file, one row group per table (LeRobot writes one row group per episode)."""
    _, pq = _arrow()

    def write(tmp):
        writer = pq.ParquetWriter(str(tmp), tables[0].schema, compression="snappy", use_dictionary=True)
        try:
            for t in tables:
                writer.write_table(t)
        finally:
            writer.close()

    _atomic_write(path, write)


def _read_parquet(root: Path, rel: str, columns: Sequence[str] | None = None):
    """Read a parquet file, turning every failure (missing, truncated, not parquet) into LeRobotFormatError."""
    pa, pq = _arrow()
    path = root / rel
    if not path.is_file():
        raise LeRobotFormatError("missing parquet file", file=rel)
    try:
        pf = pq.ParquetFile(str(path))
    except (pa.ArrowException, OSError) as e:
        raise LeRobotFormatError(f"unreadable parquet file (truncated or corrupt: {e})", file=rel) from e
    names = pf.schema_arrow.names
    if columns is not None:
        missing = [c for c in columns if c not in names]
        if missing:
            raise LeRobotFormatError(f"missing column(s) {missing}; the file has {names}", file=rel, field=missing[0])
    try:
        return pf.read(columns=list(columns) if columns is not None else None)
    except (pa.ArrowException, OSError) as e:
        raise LeRobotFormatError(f"unreadable parquet data (truncated or corrupt: {e})", file=rel) from e


def _json_dumps(obj) -> str:
    return json.dumps(obj, indent=4, ensure_ascii=False, allow_nan=False)


def _is_numeric(dtype: str) -> bool:
    return dtype in _NUMERIC_DTYPES


# ---------------------------------------------------------------------------------------------------------------
# features
# ---------------------------------------------------------------------------------------------------------------
def _canonical_feature(key: str, ft: Mapping, *, for_write: bool, file: str | None = None) -> dict:
    if not isinstance(ft, Mapping):
        raise LeRobotFormatError("a feature must be a dict with 'dtype', 'shape', 'names'", file=file, field=key)
    for k in ("dtype", "shape"):
        if k not in ft:
            raise LeRobotFormatError(f"feature is missing its {k!r}", file=file, field=f"features.{key}.{k}")
    dtype = ft["dtype"]
    shape = ft["shape"]
    if not isinstance(shape, (list, tuple)) or not all(isinstance(s, (int, np.integer)) and s > 0 for s in shape):
        raise LeRobotFormatError(f"shape must be a list of positive ints, got {shape!r}", file=file,
                                 field=f"features.{key}.shape")
    shape = tuple(int(s) for s in shape)
    out = dict(ft)
    out["dtype"] = dtype
    out["shape"] = shape
    out.setdefault("names", None)
    if dtype in ("image", "video"):
        if len(shape) != 3:
            raise LeRobotFormatError(f"{dtype} features have a 3-D shape (height, width, channels), got {shape}",
                                     file=file, field=f"features.{key}.shape")
        if for_write:
            if dtype == "video":
                raise LeRobotFormatError("video features (mp4 encoding) are not supported by this writer; "
                                         "use dtype 'image'", file=file, field=key)
            if shape[2] not in (1, 3):
                raise LeRobotFormatError(f"image features are (height, width, 1 or 3), got {shape}", file=file,
                                         field=f"features.{key}.shape")
            if out["names"] is None:
                out["names"] = ["height", "width", "channels"]
    elif dtype == "language":  # lerobot's language columns: read as text when they are string columns
        if for_write:
            raise LeRobotFormatError("'language' features are read, not written, by this module; use dtype "
                                     "'string'", file=file, field=key)
    elif dtype == "string":
        if shape != (1,):
            raise LeRobotFormatError(f"string features have shape [1], got {shape}", file=file,
                                     field=f"features.{key}.shape")
    elif _is_numeric(dtype):
        if len(shape) != 1:
            raise LeRobotFormatError(
                f"numeric features must be shape [1] (scalar) or [n] (vector), got {shape}; LeRobot stores "
                "higher ranks as HF ArrayND extension columns, which this module does not handle",
                file=file, field=f"features.{key}.shape")
    else:
        raise LeRobotFormatError(f"unknown dtype {dtype!r}", file=file, field=f"features.{key}.dtype")
    return out


def _full_features(user_features: Mapping[str, Mapping]) -> dict[str, dict]:
    """User features (validated) followed by LeRobot's five default features, as LeRobot's create() does."""
    out: dict[str, dict] = {}
    for key, ft in user_features.items():
        if not isinstance(key, str) or not key:
            raise LeRobotFormatError("feature names must be non-empty strings", field=repr(key))
        if "/" in key:
            raise LeRobotFormatError("feature names must not contain '/'", field=key)
        if key == "task":
            raise LeRobotFormatError("'task' is reserved (pass tasks separately)", field=key)
        c = _canonical_feature(key, ft, for_write=True)
        if key in DEFAULT_FEATURES:
            d = DEFAULT_FEATURES[key]
            if c["dtype"] != d["dtype"] or c["shape"] != d["shape"]:
                raise LeRobotFormatError(f"default feature must be {d['dtype']} {list(d['shape'])}", field=key)
            continue
        out[key] = c
    for key, ft in DEFAULT_FEATURES.items():
        out[key] = dict(ft)
    return out


def infer_features(episode: Mapping[str, Any]) -> dict[str, dict]:
    """A features spec inferred from one episode's arrays (leading axis = time).

    ``(T,)`` -> shape [1]; ``(T, n)`` -> [n]; uint8 ``(T, H, W, C)`` with C in {1, 3} -> 'image'. Default features and
    'task' are skipped.
    """
    feats = {}
    for key, value in episode.items():
        if key in DEFAULT_FEATURES or key == "task":
            continue
        arr = np.asarray(value)
        if arr.dtype.kind in "US" or arr.dtype == object:
            feats[key] = {"dtype": "string", "shape": (1,), "names": None}
        elif arr.ndim == 1:
            feats[key] = {"dtype": arr.dtype.name, "shape": (1,), "names": None}
        elif arr.ndim == 2:
            feats[key] = {"dtype": arr.dtype.name, "shape": (arr.shape[1],), "names": None}
        elif arr.ndim == 4 and arr.dtype == np.uint8 and arr.shape[3] in (1, 3):
            feats[key] = {"dtype": "image", "shape": tuple(arr.shape[1:]), "names": ["height", "width", "channels"]}
        else:
            raise LeRobotFormatError(f"cannot infer a feature from an array of shape {arr.shape} dtype {arr.dtype}",
                                     field=key)
    return feats


def _hf_feature(ft: Mapping) -> dict:
    """The HF ``datasets`` feature dict (schema metadata) LeRobot's get_hf_features_from_features produces."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    if tuple(ft["shape"]) == (1,):
        return {"dtype": ft["dtype"], "_type": "Value"}
    return {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": int(ft["shape"][0]), "_type": "Sequence"}


def _data_schema(features: Mapping[str, Mapping]):
    pa, _ = _arrow()
    fields = []
    hf = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        fields.append(pa.field(key, _arrow_type(ft)))
        hf[key] = _hf_feature(ft)
    meta = {"huggingface": json.dumps({"info": {"features": hf}})}
    return pa.schema(fields, metadata=meta)


def _arrow_type(ft: Mapping):
    pa, _ = _arrow()
    dtype = ft["dtype"]
    if dtype == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    if dtype == "string":
        return pa.string()
    base = pa.from_numpy_dtype(np.dtype(dtype))
    if tuple(ft["shape"]) == (1,):
        return base
    return pa.list_(base, int(ft["shape"][0]))


# ---------------------------------------------------------------------------------------------------------------
# images (PNG, as LeRobot's image writer saves them before embedding the bytes)
# ---------------------------------------------------------------------------------------------------------------
def _encode_png(img: np.ndarray) -> bytes:
    try:
        import cv2
    except ImportError:  # pragma: no cover - opencv is a core dependency
        cv2 = None
    if cv2 is not None:
        x = img[..., 0] if img.shape[-1] == 1 else img[..., ::-1]  # RGB -> BGR for OpenCV
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(x), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:  # pragma: no cover
            raise LeRobotFormatError("PNG encoding failed")
        return buf.tobytes()
    import io  # pragma: no cover

    from PIL import Image  # pragma: no cover

    bio = io.BytesIO()  # pragma: no cover
    Image.fromarray(img[..., 0] if img.shape[-1] == 1 else img).save(bio, format="PNG", compress_level=1)
    return bio.getvalue()  # pragma: no cover


def _decode_image(data: bytes) -> np.ndarray | None:
    try:
        import cv2
    except ImportError:  # pragma: no cover
        cv2 = None
    if cv2 is not None:
        x = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if x is None:
            return None
        if x.ndim == 2:
            return x[..., None]
        if x.shape[2] == 4:
            x = cv2.cvtColor(x, cv2.COLOR_BGRA2RGB)
            return x
        return np.ascontiguousarray(x[..., ::-1])
    import io  # pragma: no cover

    from PIL import Image  # pragma: no cover

    try:  # pragma: no cover
        im = Image.open(io.BytesIO(data))
        x = np.asarray(im if im.mode in ("L", "RGB") else im.convert("RGB"))
    except Exception:  # pragma: no cover
        return None
    return x[..., None] if x.ndim == 2 else x  # pragma: no cover


# ---------------------------------------------------------------------------------------------------------------
# stats (LeRobot compute_stats: per-feature min/max/mean/std/count and quantiles q01 q10 q50 q90 q99)
# ---------------------------------------------------------------------------------------------------------------
def _vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """x: (N, d) -> stats of shape (d,), count (1,). Exact (np.quantile, linear interpolation)."""
    x = x.astype(np.float64)
    out = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([x.shape[0]], dtype=np.int64),
    }
    qs = np.quantile(x, QUANTILES, axis=0)
    for k, q in zip(QUANTILE_KEYS, qs):
        out[k] = q
    return out


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """frames: (T, H, W, C) uint8 -> per-channel stats of shape (C, 1, 1) in [0, 1], count (1,) = T."""
    t, h, w, c = frames.shape
    step = max(1, max(h, w) // 150) if max(h, w) >= 300 else 1  # LeRobot downsamples large images for stats
    px = frames[:, ::step, ::step, :].reshape(-1, c)
    s = _vector_stats(px)
    out = {k: (v.reshape(c, 1, 1) / 255.0 if k != "count" else np.array([t], dtype=np.int64)) for k, v in s.items()}
    return out


def _aggregate_stats(stats_list: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Count-weighted aggregation of episode stats (LeRobot v0.4.0 aggregate_feature_stats): exact for min, max,
    mean, std, count; quantiles are the count-weighted mean of the episodes' quantiles (an approximation)."""
    counts = np.stack([np.asarray(s["count"], np.float64) for s in stats_list])  # (E, 1)
    means = np.stack([s["mean"] for s in stats_list])
    var = np.stack([np.asarray(s["std"]) ** 2 for s in stats_list])
    total = counts.sum(axis=0)
    w = counts.reshape((counts.shape[0],) + (1,) * (means.ndim - 1))
    mean = (means * w).sum(axis=0) / total.reshape((1,) * (means.ndim - 1))
    var_t = ((var + (means - mean) ** 2) * w).sum(axis=0) / total.reshape((1,) * (means.ndim - 1))
    out = {
        "min": np.min(np.stack([s["min"] for s in stats_list]), axis=0),
        "max": np.max(np.stack([s["max"] for s in stats_list]), axis=0),
        "mean": mean,
        "std": np.sqrt(var_t),
        "count": total.astype(np.int64),
    }
    for k in QUANTILE_KEYS:
        out[k] = (np.stack([s[k] for s in stats_list]) * w).sum(axis=0) / total.reshape((1,) * (means.ndim - 1))
    return out


def _stats_to_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict:
    out = {}
    for key, st in stats.items():
        out[key] = {k: np.asarray(st[k]).tolist() for k in STAT_KEYS if k in st}
    return out


# ---------------------------------------------------------------------------------------------------------------
# episode -> columns
# ---------------------------------------------------------------------------------------------------------------
def _episode_tasks(episode: Mapping[str, Any], task, t: int, ep_no: int) -> list[str]:
    if task is None:
        task = episode.get("task")
    if task is None:
        raise LeRobotFormatError(f"episode {ep_no} has no task (pass tasks=[...] or an episode 'task' entry)",
                                 field="task")
    if isinstance(task, str):
        tasks = [task] * t
    else:
        tasks = [str(x) for x in np.asarray(task).reshape(-1).tolist()]
        if len(tasks) != t:
            raise LeRobotFormatError(f"episode {ep_no}: per-frame task list has {len(tasks)} entries for {t} frames",
                                     field="task")
    if any(not s for s in tasks):
        raise LeRobotFormatError(f"episode {ep_no}: empty task string", field="task")
    return tasks


def _episode_length(episode: Mapping[str, Any], features: Mapping[str, Mapping], ep_no: int) -> int:
    t = None
    for key in features:
        if key in DEFAULT_FEATURES:
            continue
        if key not in episode:
            raise LeRobotFormatError(f"episode {ep_no} lacks feature {key!r}", field=key)
        n = len(episode[key])
        if t is None:
            t = n
        elif n != t:
            raise LeRobotFormatError(f"episode {ep_no}: feature {key!r} has {n} frames, other features have {t}",
                                     field=key)
    if t is None:
        raise LeRobotFormatError("a dataset needs at least one feature besides the default ones")
    if t < 1:
        raise LeRobotFormatError(f"episode {ep_no} has no frames")
    extra = [k for k in episode if k not in features and k != "task"]
    if extra:
        raise LeRobotFormatError(f"episode {ep_no} has keys not in the features spec: {extra}", field=extra[0])
    return t


def _feature_array(key: str, ft: Mapping, value, t: int, ep_no: int, allow_nan: bool) -> np.ndarray:
    dtype = ft["dtype"]
    shape = tuple(ft["shape"])
    if dtype == "image":
        arr = np.asarray(value)
        if arr.dtype != np.uint8 or arr.shape != (t,) + shape:
            raise LeRobotFormatError(f"episode {ep_no}: image feature must be uint8 {(t,) + shape}, got "
                                     f"{arr.dtype} {arr.shape}", field=key)
        return arr
    if dtype == "string":
        arr = np.asarray(value).reshape(-1)
        if arr.shape != (t,):
            raise LeRobotFormatError(f"episode {ep_no}: string feature must be ({t},), got {arr.shape}", field=key)
        return arr.astype(str)
    arr = np.asarray(value)
    want = np.dtype(dtype)
    if shape == (1,):
        if arr.shape == (t, 1):
            arr = arr.reshape(t)
        if arr.shape != (t,):
            raise LeRobotFormatError(f"episode {ep_no}: scalar feature must be ({t},) or ({t}, 1), got {arr.shape}",
                                     field=key)
    elif arr.shape != (t,) + shape:
        raise LeRobotFormatError(f"episode {ep_no}: feature shape {arr.shape} does not match features spec "
                                 f"{list(shape)} (expected {(t,) + shape})", field=key)
    if arr.dtype != want:
        if not np.can_cast(arr.dtype, want, casting="same_kind"):
            raise LeRobotFormatError(f"episode {ep_no}: dtype {arr.dtype} cannot be stored as {dtype}", field=key)
        arr = arr.astype(want)
    if not allow_nan and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise LeRobotFormatError(f"episode {ep_no}: non-finite values (NaN/inf) in feature", field=key)
    return arr


def _to_arrow_column(ft: Mapping, arr: np.ndarray, frame_index: np.ndarray):
    pa, _ = _arrow()
    typ = _arrow_type(ft)
    dtype = ft["dtype"]
    if dtype == "image":
        blobs = [_encode_png(img) for img in arr]
        paths = [IMAGE_FILE_PATTERN.format(frame_index=int(i)) for i in frame_index]
        return pa.StructArray.from_arrays([pa.array(blobs, pa.binary()), pa.array(paths, pa.string())],
                                          fields=list(typ))
    if dtype == "string":
        return pa.array(arr.tolist(), pa.string())
    if tuple(ft["shape"]) == (1,):
        return pa.array(arr, typ)
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1), typ.value_type), int(ft["shape"][0]))


# ---------------------------------------------------------------------------------------------------------------
# metadata files
# ---------------------------------------------------------------------------------------------------------------
def _tasks_table(tasks: Sequence[str]):
    """meta/tasks.parquet as pandas' ``DataFrame({'task_index': ...}, index=Index(tasks, name='task')).to_parquet``
    lays it out: a ``task_index`` int64 column, the ``task`` index stored as a string column, pandas metadata."""
    pa, _ = _arrow()
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                       metadata={"pandas": json.dumps(pandas_meta)})
    return pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
                     "task": pa.array(list(tasks), pa.string())}, schema=schema)


def _nested_float_type(ndim: int):
    pa, _ = _arrow()
    t = pa.float64()
    for _ in range(max(ndim, 1)):
        t = pa.list_(t)
    return t


def _episodes_table(rows: Sequence[Mapping[str, Any]], stat_columns: Sequence[tuple[str, str, int]]):
    """One row per episode, columns in LeRobot's order: episode_index, tasks, length, data/..., dataset_*_index,
    stats/<feature>/<stat> (list<double>, count list<int64>), meta/episodes/chunk_index, meta/episodes/file_index."""
    pa, _ = _arrow()
    cols = {
        "episode_index": pa.array([r["episode_index"] for r in rows], pa.int64()),
        "tasks": pa.array([list(r["tasks"]) for r in rows], pa.list_(pa.string())),
        "length": pa.array([r["length"] for r in rows], pa.int64()),
        "data/chunk_index": pa.array([r["data/chunk_index"] for r in rows], pa.int64()),
        "data/file_index": pa.array([r["data/file_index"] for r in rows], pa.int64()),
        "dataset_from_index": pa.array([r["dataset_from_index"] for r in rows], pa.int64()),
        "dataset_to_index": pa.array([r["dataset_to_index"] for r in rows], pa.int64()),
    }
    for key, stat, ndim in stat_columns:
        name = f"stats/{key}/{stat}"
        typ = pa.list_(pa.int64()) if stat == "count" else _nested_float_type(ndim)
        cols[name] = pa.array([np.asarray(r["stats"][key][stat]).tolist() for r in rows], typ)
    cols["meta/episodes/chunk_index"] = pa.array([r["meta/episodes/chunk_index"] for r in rows], pa.int64())
    cols["meta/episodes/file_index"] = pa.array([r["meta/episodes/file_index"] for r in rows], pa.int64())
    return pa.table(cols)


def _info_dict(*, robot_type, total_episodes, total_frames, total_tasks, chunks_size, data_files_size_in_mb,
               video_files_size_in_mb, fps, features) -> dict:
    feats = {}
    for k, ft in features.items():
        f = dict(ft)
        f["shape"] = list(f["shape"])
        feats[k] = f
    has_video = any(ft["dtype"] == "video" for ft in features.values())
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": int(total_episodes),
        "total_frames": int(total_frames),
        "total_tasks": int(total_tasks),
        "chunks_size": int(chunks_size),
        "data_files_size_in_mb": data_files_size_in_mb,
        "video_files_size_in_mb": video_files_size_in_mb,
        "fps": int(fps),
        "splits": {"train": f"0:{int(total_episodes)}"} if total_episodes > 0 else {},
        "data_path": DEFAULT_DATA_PATH,
        "video_path": DEFAULT_VIDEO_PATH if has_video else None,
        "features": feats,
    }


# ---------------------------------------------------------------------------------------------------------------
# writer
# ---------------------------------------------------------------------------------------------------------------
class DatasetWriter:
    """Writes a LeRobot v3.0 dataset one episode at a time.

    With ``durable=True`` (the default) every :meth:`add_episode` commits: the episode's data file, the episodes
    metadata, tasks, stats and finally ``meta/info.json`` are replaced atomically before it returns, so a crash
    loses at most the episode being written. With ``durable=False`` files are written when a data file is full and
    at :meth:`close` (what :func:`write_dataset` uses inside its temporary directory).

    Data files are filled up to ``data_files_size_in_mb`` (estimated from the uncompressed arrow size, LeRobot's
    rule ``current + new >= limit`` starts the next file); in durable mode the current file is rewritten for each
    episode, so the cost per episode is bounded by that size.

    Dataset-level stats of numeric features are exact over all frames (their columns are kept in memory); image
    features' stats are aggregated from the episodes' stats.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        fps: int,
        features: Mapping[str, Mapping] | None = None,
        robot_type: str | None = None,
        *,
        overwrite: bool = False,
        durable: bool = True,
        chunks_size: int = DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
        video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        allow_nan: bool = False,
        _resuming: bool = False,
    ):
        _arrow()
        if not isinstance(fps, (int, np.integer)) or isinstance(fps, bool) or fps <= 0:
            raise LeRobotFormatError(f"fps must be a positive int, got {fps!r}", field="fps")
        if chunks_size < 1:
            raise LeRobotFormatError(f"chunks_size must be >= 1, got {chunks_size}", field="chunks_size")
        if not data_files_size_in_mb > 0:
            raise LeRobotFormatError("data_files_size_in_mb must be > 0", field="data_files_size_in_mb")
        self.root = Path(root)
        self.fps = int(fps)
        self.robot_type = robot_type
        self.durable = durable
        self.chunks_size = int(chunks_size)
        self.data_files_size_in_mb = data_files_size_in_mb
        self.video_files_size_in_mb = video_files_size_in_mb
        self.allow_nan = allow_nan
        self.features: dict[str, dict] | None = _full_features(features) if features is not None else None
        self._tasks: dict[str, int] = {}
        self._rows: list[dict] = []
        self._total_frames = 0
        self._numeric: dict[str, list[np.ndarray]] = {}
        self._data_loc = (0, 0)
        self._data_tables: list = []
        self._data_nbytes = 0
        self._meta_loc = (0, 0)
        self._meta_nbytes = 0
        self._closed = False
        self._committed_tasks = 0
        if _resuming:
            return
        if self.root.exists():
            if not self.root.is_dir():
                raise FileExistsError(f"{self.root} exists and is not a directory")
            if any(self.root.iterdir()):
                if not overwrite:
                    raise FileExistsError(f"{self.root} exists and is not empty (pass overwrite=True to replace it)")
                shutil.rmtree(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        if self.durable and self.features is not None:
            self._write_info()

    # -- public ---------------------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._rows)

    @property
    def num_frames(self) -> int:
        return self._total_frames

    @property
    def tasks(self) -> list[str]:
        return list(self._tasks)

    def add_episode(self, episode: Mapping[str, Any], task: str | Sequence[str] | None = None) -> int:
        """Append one episode (dict of arrays with time as the leading axis); returns its episode_index.

        ``task``: the episode's instruction, or one per frame; if None, ``episode['task']`` is used.
        """
        if self._closed:
            raise RuntimeError("DatasetWriter is closed (after a failed write, reopen it with DatasetWriter.resume)")
        if not isinstance(episode, Mapping):
            raise LeRobotFormatError("an episode must be a dict of arrays")
        pa, _ = _arrow()
        ep_index = len(self._rows)
        if self.features is None:
            self.features = _full_features(infer_features(episode))
        feats = self.features
        t = _episode_length(episode, feats, ep_index)
        frame_tasks = _episode_tasks(episode, task, t, ep_index)

        new_tasks = dict(self._tasks)
        for s in frame_tasks:
            if s not in new_tasks:
                new_tasks[s] = len(new_tasks)
        start = self._total_frames
        frame_index = np.arange(t, dtype=np.int64)
        defaults = {
            "timestamp": (frame_index / self.fps).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(t, ep_index, dtype=np.int64),
            "index": np.arange(start, start + t, dtype=np.int64),
            "task_index": np.array([new_tasks[s] for s in frame_tasks], dtype=np.int64),
        }
        if "timestamp" in episode:  # recorded timestamps may replace frame_index / fps
            defaults["timestamp"] = _feature_array("timestamp", feats["timestamp"], episode["timestamp"], t,
                                                   ep_index, False)
        # episode_index, index and task_index are assigned by the writer (given values are ignored);
        # a given frame_index must be 0..T-1.
        if "frame_index" in episode and not np.array_equal(np.asarray(episode["frame_index"]).reshape(-1),
                                                           frame_index):
            raise LeRobotFormatError(f"episode {ep_index}: frame_index must be 0..{t - 1}", field="frame_index")

        arrays: dict[str, np.ndarray] = {}
        for key, ft in feats.items():
            if key in DEFAULT_FEATURES:
                arrays[key] = defaults[key]
            else:
                arrays[key] = _feature_array(key, ft, episode[key], t, ep_index, self.allow_nan)

        columns = {key: _to_arrow_column(feats[key], arrays[key], frame_index) for key in feats}
        table = pa.table(columns, schema=_data_schema(feats))

        ep_stats = {}
        for key, ft in feats.items():
            if ft["dtype"] == "image":
                ep_stats[key] = _image_stats(arrays[key])
            elif _is_numeric(ft["dtype"]):
                ep_stats[key] = _vector_stats(arrays[key].reshape(t, -1))

        # where the episode goes: LeRobot's size rule for the data file
        if self._data_tables and (self._data_nbytes + table.nbytes) >= self.data_files_size_in_mb * _MB:
            self._flush_data()
            self._data_loc = _next_chunk_file(*self._data_loc, self.chunks_size)
            self._data_tables, self._data_nbytes = [], 0
        self._data_tables.append(table)
        self._data_nbytes += table.nbytes

        unique_tasks = list(dict.fromkeys(frame_tasks))
        row = {
            "episode_index": ep_index,
            "tasks": unique_tasks,
            "length": t,
            "data/chunk_index": self._data_loc[0],
            "data/file_index": self._data_loc[1],
            "dataset_from_index": start,
            "dataset_to_index": start + t,
            "stats": ep_stats,
        }
        row_bytes = _episodes_table([{**row, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}],
                                    self._stat_columns()).nbytes
        if self._meta_nbytes > 0 and self._meta_nbytes + row_bytes >= self.data_files_size_in_mb * _MB:
            self._flush_meta()
            self._meta_loc = _next_chunk_file(*self._meta_loc, self.chunks_size)
            self._meta_nbytes = 0
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = self._meta_loc
        self._meta_nbytes += row_bytes

        self._rows.append(row)
        self._tasks = new_tasks
        self._total_frames += t
        for key, ft in feats.items():
            if _is_numeric(ft["dtype"]):
                self._numeric.setdefault(key, []).append(arrays[key].reshape(t, -1))
        if self.durable:
            try:
                self._commit()
            except BaseException:
                self._closed = True  # in-memory state is ahead of the disk: reopen with DatasetWriter.resume
                raise
        return ep_index

    def close(self) -> None:
        """Write whatever is pending and the final metadata. Idempotent."""
        if self._closed:
            return
        if self.features is not None:
            self._commit()
        self._closed = True

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None or self.durable:
            self.close()
        else:
            self._closed = True

    @classmethod
    def resume(cls, root: str | os.PathLike, *, durable: bool = True, allow_nan: bool = False,
               episodes: int | None = None) -> "DatasetWriter":
        """Reopen an existing dataset to append episodes (after a crash or a finished session).

        Repairs an interrupted commit: data rows, episode rows and tasks beyond ``info.json``'s totals are dropped,
        orphaned files and leftover temporary files are removed, stats are recomputed. ``episodes``: keep only the
        first ``episodes`` committed episodes (a caller whose own record stops there); more than the dataset holds
        is an error. New episodes go to a new data file, as LeRobot does when it resumes recording.
        """
        pa, _ = _arrow()
        root = Path(root)
        info = read_info(root)
        feats = {k: _canonical_feature(k, ft, for_write=False, file=INFO_PATH) for k, ft in info["features"].items()}
        if any(ft["dtype"] == "video" for ft in feats.values()):
            raise LeRobotFormatError("cannot append to a dataset with video features", file=INFO_PATH)
        w = cls(root, info["fps"], None, info["robot_type"], durable=durable, chunks_size=info["chunks_size"],
                data_files_size_in_mb=info["data_files_size_in_mb"],
                video_files_size_in_mb=info["video_files_size_in_mb"], allow_nan=allow_nan, _resuming=True)
        w.features = feats
        for p in list(root.rglob(".*.tmp-*")):
            p.unlink()
        n = info["total_episodes"]
        if episodes is not None and not 0 <= int(episodes) <= n:
            raise LeRobotFormatError(f"cannot keep {episodes} episodes: the dataset holds {n}", file=INFO_PATH,
                                     field="total_episodes")
        tasks = read_tasks(root, info) if info["total_tasks"] > 0 else []
        rows = _read_episode_rows(root, info, with_stats=True) if n > 0 else []
        truncated = episodes is not None and int(episodes) < n
        if truncated:
            n = int(episodes)
            rows = rows[:n]
            ids = {s: i for i, s in enumerate(tasks)}  # task indices are given in order of first use: keep a prefix
            tasks = tasks[:max((ids[s] + 1 for r in rows for s in r["tasks"]), default=0)]
            if not tasks:
                (root / TASKS_PATH).unlink(missing_ok=True)
        w._tasks = {s: i for i, s in enumerate(tasks)}
        w._committed_tasks = len(tasks)
        w._rows = rows
        w._total_frames = int(rows[-1]["dataset_to_index"]) if rows else 0
        if not truncated and w._total_frames != info["total_frames"]:
            raise LeRobotFormatError(f"total_frames is {info['total_frames']} but the episodes sum to "
                                     f"{w._total_frames}", file=INFO_PATH, field="total_frames")
        numeric = [k for k, ft in feats.items() if _is_numeric(ft["dtype"])]
        referenced_data = sorted({(r["data/chunk_index"], r["data/file_index"]) for r in rows})
        for loc in referenced_data:
            rel = DEFAULT_DATA_PATH.format(chunk_index=loc[0], file_index=loc[1])
            tab = _read_parquet(root, rel, numeric)
            ei = tab.column("episode_index").to_numpy()
            keep = ei < n
            if not keep.all():  # uncommitted rows of an interrupted episode: rewrite the file without them
                full = _read_parquet(root, rel)
                idx = np.flatnonzero(keep)
                parts = [full.take(pa.array(idx[ei[idx] == e])) for e in np.unique(ei[idx])]
                _atomic_write_parquet(root / rel, parts)
                tab = tab.take(pa.array(idx))
            for key in numeric:
                a = _column_to_numpy(tab.column(key), feats[key], rel, key)
                w._numeric.setdefault(key, []).append(a.reshape(len(a), -1))
        # orphan files (an interrupted commit that started a new file) and the next locations
        last_data = referenced_data[-1] if referenced_data else None
        last_meta = (rows[-1]["meta/episodes/chunk_index"], rows[-1]["meta/episodes/file_index"]) if rows else None
        for sub, last in ((DATA_DIR, last_data), (EPISODES_DIR, last_meta)):
            for p in sorted((root / sub).glob("chunk-*/file-*.parquet")):
                loc = _parse_loc(p)
                if loc is not None and (last is None or loc > last):
                    p.unlink()
        w._data_loc = _next_chunk_file(*last_data, w.chunks_size) if last_data else (0, 0)
        w._data_tables, w._data_nbytes = [], 0
        w._meta_loc = last_meta if last_meta else (0, 0)
        w._meta_nbytes = sum(
            _episodes_table([r], w._stat_columns()).nbytes for r in rows if
            (r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) == w._meta_loc)
        w._committed_tasks = -1  # force tasks.parquet to be rewritten (trims uncommitted tasks)
        if w.durable:
            w._commit()
        return w

    # -- internals ------------------------------------------------------------------------------------------
    def _stat_columns(self) -> list[tuple[str, str, int]]:
        cols = []
        for key, ft in self.features.items():
            if ft["dtype"] == "image":
                cols += [(key, s, 3) for s in STAT_KEYS]
            elif _is_numeric(ft["dtype"]):
                cols += [(key, s, 1) for s in STAT_KEYS]
        return cols

    def _flush_data(self) -> None:
        if self._data_tables:
            rel = DEFAULT_DATA_PATH.format(chunk_index=self._data_loc[0], file_index=self._data_loc[1])
            _atomic_write_parquet(self.root / rel, self._data_tables)

    def _flush_meta(self) -> None:
        rows = [r for r in self._rows if (r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) ==
                self._meta_loc]
        if rows:
            rel = DEFAULT_EPISODES_PATH.format(chunk_index=self._meta_loc[0], file_index=self._meta_loc[1])
            _atomic_write_parquet(self.root / rel, [_episodes_table(rows, self._stat_columns())])

    def _dataset_stats(self) -> dict:
        stats = {}
        for key, ft in self.features.items():
            if _is_numeric(ft["dtype"]) and self._numeric.get(key):
                stats[key] = _vector_stats(np.concatenate(self._numeric[key], axis=0))
            elif ft["dtype"] == "image" and self._rows:
                stats[key] = _aggregate_stats([r["stats"][key] for r in self._rows])
        return stats

    def _write_info(self) -> None:
        info = _info_dict(robot_type=self.robot_type, total_episodes=len(self._rows),
                          total_frames=self._total_frames, total_tasks=len(self._tasks),
                          chunks_size=self.chunks_size, data_files_size_in_mb=self.data_files_size_in_mb,
                          video_files_size_in_mb=self.video_files_size_in_mb, fps=self.fps, features=self.features)
        atomic_write_text(self.root / INFO_PATH, _json_dumps(info))

    def _commit(self) -> None:
        """Data file -> episodes metadata -> tasks -> stats -> info.json (the commit record), each atomic."""
        self._flush_data()
        self._flush_meta()
        if self._tasks and (len(self._tasks) != self._committed_tasks):
            _atomic_write_parquet(self.root / TASKS_PATH, [_tasks_table(list(self._tasks))])
            self._committed_tasks = len(self._tasks)
        if self._rows:
            atomic_write_text(self.root / STATS_PATH, _json_dumps(_stats_to_json(self._dataset_stats())))
        self._write_info()


def write_dataset(
    root: str | os.PathLike,
    episodes: Sequence[Mapping[str, Any]],
    tasks: Sequence[str | Sequence[str]] | None,
    fps: int,
    features: Mapping[str, Mapping] | None = None,
    robot_type: str | None = None,
    *,
    overwrite: bool = False,
    chunks_size: int = DEFAULT_CHUNK_SIZE,
    data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
    allow_nan: bool = False,
) -> None:
    """Write ``episodes`` (dicts of arrays, time leading) as a LeRobot v3.0 dataset at ``root``, atomically.

    ``tasks``: one instruction (or one per frame) per episode; None takes each episode's ``'task'`` entry.
    ``features``: the user features spec ``{name: {"dtype", "shape", "names"}}`` (None: inferred from the first
    episode); the five default features are added. The dataset is built in a temporary sibling directory and
    renamed into place; an existing ``root`` is refused unless ``overwrite=True``.
    """
    root = Path(root)
    if tasks is not None and len(tasks) != len(episodes):
        raise LeRobotFormatError(f"{len(tasks)} tasks for {len(episodes)} episodes", field="tasks")
    if len(episodes) == 0:
        raise LeRobotFormatError("no episodes to write")
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} exists (pass overwrite=True to replace it)")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        w = DatasetWriter(tmp, fps, features, robot_type, durable=False, chunks_size=chunks_size,
                          data_files_size_in_mb=data_files_size_in_mb, allow_nan=allow_nan)
        for i, ep in enumerate(episodes):
            w.add_episode(ep, None if tasks is None else tasks[i])
        w.close()
        if root.exists():
            trash = root.parent / f".{root.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            os.replace(root, trash)
            os.replace(tmp, root)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, root)
        _fsync_dir(root.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# ---------------------------------------------------------------------------------------------------------------
# reader
# ---------------------------------------------------------------------------------------------------------------
def _parse_loc(p: Path) -> tuple[int, int] | None:
    try:
        return int(p.parent.name.removeprefix("chunk-")), int(p.stem.removeprefix("file-"))
    except ValueError:
        return None


def read_info(root: str | os.PathLike) -> dict:
    """meta/info.json, validated: all v3.0 keys present, codebase_version v3.x, features well formed."""
    root = Path(root)
    path = root / INFO_PATH
    if not path.is_file():
        raise LeRobotFormatError("missing meta/info.json (not a LeRobot dataset root?)", file=INFO_PATH)
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LeRobotFormatError(f"invalid JSON: {e}", file=INFO_PATH) from e
    if not isinstance(info, dict):
        raise LeRobotFormatError("info.json must hold a JSON object", file=INFO_PATH)
    for key in INFO_KEYS:
        if key not in info:
            raise LeRobotFormatError("missing key", file=INFO_PATH, field=key)
    version = info["codebase_version"]
    if not isinstance(version, str) or not version.startswith("v3."):
        raise LeRobotFormatError(f"codebase_version {version!r} is not v3.x (v2.1 datasets need LeRobot's "
                                 "convert_dataset_v21_to_v30 first)", file=INFO_PATH, field="codebase_version")
    for key in ("total_episodes", "total_frames", "total_tasks", "chunks_size", "fps"):
        v = info[key]
        if not isinstance(v, int) or isinstance(v, bool) or v < 0 or (key in ("chunks_size", "fps") and v == 0):
            raise LeRobotFormatError(f"must be a {'positive' if key in ('chunks_size', 'fps') else 'non-negative'} "
                                     f"integer, got {v!r}", file=INFO_PATH, field=key)
    if not isinstance(info["data_path"], str):
        raise LeRobotFormatError("must be a path template string", file=INFO_PATH, field="data_path")
    feats = info["features"]
    if not isinstance(feats, dict) or not feats:
        raise LeRobotFormatError("must be a non-empty object", file=INFO_PATH, field="features")
    for key, ft in feats.items():
        _canonical_feature(key, ft, for_write=False, file=INFO_PATH)
    for key, d in DEFAULT_FEATURES.items():
        if key not in feats:
            raise LeRobotFormatError("missing default feature", file=INFO_PATH, field=f"features.{key}")
        if feats[key].get("dtype") != d["dtype"] or tuple(feats[key]["shape"]) != d["shape"]:
            raise LeRobotFormatError(f"default feature must be {d['dtype']} {list(d['shape'])}", file=INFO_PATH,
                                     field=f"features.{key}")
    return info


def read_tasks(root: str | os.PathLike, info: Mapping | None = None) -> list[str]:
    """meta/tasks.parquet as a list: ``tasks[task_index] == task string`` (rows beyond total_tasks are ignored)."""
    root = Path(root)
    info = read_info(root) if info is None else info
    tab = _read_parquet(root, TASKS_PATH)
    names = tab.column_names
    if "task_index" not in names:
        raise LeRobotFormatError("missing column", file=TASKS_PATH, field="task_index")
    task_col = "task"
    if task_col not in names:
        meta = tab.schema.metadata or {}
        idx_cols = json.loads(meta.get(b"pandas", b"{}")).get("index_columns", []) if b"pandas" in meta else []
        cands = [c for c in idx_cols if isinstance(c, str) and c in names] + \
            [c for c in names if c.startswith("__index_level_")]
        if not cands:
            raise LeRobotFormatError("missing the 'task' index column", file=TASKS_PATH, field="task")
        task_col = cands[0]
    strings = tab.column(task_col).to_pylist()
    idx = tab.column("task_index").to_pylist()
    n = info["total_tasks"]
    by_index = {}
    for s, i in zip(strings, idx):
        if not isinstance(i, int) or not isinstance(s, str):
            raise LeRobotFormatError("task_index must be int and task a string", file=TASKS_PATH, field="task_index")
        if i < n:
            if i in by_index:
                raise LeRobotFormatError(f"task_index {i} appears twice", file=TASKS_PATH, field="task_index")
            by_index[i] = s
    if sorted(by_index) != list(range(n)):
        missing = sorted(set(range(n)) - set(by_index))
        raise LeRobotFormatError(f"info.json has total_tasks={n} but task_index {missing[:5]} is missing",
                                 file=TASKS_PATH, field="task_index")
    return [by_index[i] for i in range(n)]


def read_stats(root: str | os.PathLike) -> dict[str, dict[str, np.ndarray]] | None:
    """meta/stats.json as numpy arrays (None if the file is absent, as LeRobot's load_stats)."""
    root = Path(root)
    path = root / STATS_PATH
    if not path.is_file():
        return None
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LeRobotFormatError(f"invalid JSON: {e}", file=STATS_PATH) from e
    if not isinstance(raw, dict):
        raise LeRobotFormatError("stats.json must hold a JSON object", file=STATS_PATH)
    return {k: {s: np.atleast_1d(np.array(v)) for s, v in st.items()} for k, st in raw.items()}


def _read_episode_rows(root: Path, info: Mapping, *, with_stats: bool) -> list[dict]:
    n = info["total_episodes"]
    files = sorted((root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
    if not files:
        raise LeRobotFormatError(f"info.json has total_episodes={n} but there is no episodes parquet",
                                 file=DEFAULT_EPISODES_PATH.format(chunk_index=0, file_index=0))
    rows: dict[int, dict] = {}
    for p in files:
        rel = p.relative_to(root).as_posix()
        tab = _read_parquet(root, rel)
        missing = [c for c in EPISODE_COLUMNS if c not in tab.column_names]
        if missing:
            raise LeRobotFormatError("missing column", file=rel, field=missing[0])
        cols = EPISODE_COLUMNS if not with_stats else tab.column_names
        data = {c: tab.column(c).to_pylist() for c in cols}
        for j, e in enumerate(data["episode_index"]):
            if e is None or e >= n:
                continue  # an uncommitted row (interrupted write): ignored
            if e in rows:
                raise LeRobotFormatError(f"episode_index {e} appears twice", file=rel, field="episode_index")
            row = {c: data[c][j] for c in EPISODE_COLUMNS}
            row["_file"] = rel
            if with_stats:
                st: dict[str, dict] = {}
                for c in cols:
                    if c.startswith("stats/"):
                        _, key, stat = c.split("/", 2)
                        st.setdefault(key, {})[stat] = np.asarray(data[c][j])
                row["stats"] = st
            rows[e] = row
    missing_eps = sorted(set(range(n)) - set(rows))
    if missing_eps:
        raise LeRobotFormatError(f"info.json has total_episodes={n} but episode(s) {missing_eps[:5]} are missing "
                                 "from the episodes metadata", file=EPISODES_DIR, field="episode_index")
    out = []
    for e in range(n):
        r = rows[e]
        for c in EPISODE_COLUMNS:
            if c != "tasks" and not isinstance(r[c], int):
                raise LeRobotFormatError(f"episode {e}: {c} must be an int, got {r[c]!r}", file=r["_file"], field=c)
        if not isinstance(r["tasks"], list) or not r["tasks"]:
            raise LeRobotFormatError(f"episode {e}: tasks must be a non-empty list", file=r["_file"], field="tasks")
        if r["dataset_to_index"] - r["dataset_from_index"] != r["length"]:
            raise LeRobotFormatError(f"episode {e}: dataset_to_index - dataset_from_index != length",
                                     file=r["_file"], field="length")
        out.append(r)
    return out


def read_episodes_meta(root: str | os.PathLike, *, with_stats: bool = False) -> list[dict]:
    """The committed rows of meta/episodes/*/*.parquet, ordered by episode_index (stats under 'stats' if asked)."""
    root = Path(root)
    info = read_info(root)
    return _read_episode_rows(root, info, with_stats=with_stats) if info["total_episodes"] > 0 else []


def _column_to_numpy(col, ft: Mapping, rel: str, key: str) -> np.ndarray:
    """A data-file column -> (N,) or (N, n) numpy array of the feature's dtype, checking type and shape."""
    pa, _ = _arrow()
    if col.null_count:
        raise LeRobotFormatError(f"{col.null_count} null value(s)", file=rel, field=key)
    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    want = np.dtype(ft["dtype"])
    shape = tuple(ft["shape"])
    n = len(col)
    t = col.type
    if shape == (1,):
        if pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_large_list(t):
            arr = _list_to_numpy(col, 1, rel, key)
            arr = arr.reshape(n)
        else:
            arr = col.to_numpy(zero_copy_only=False)
    else:
        if not (pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_large_list(t)):
            raise LeRobotFormatError(f"column of type {t} for a feature of shape {list(shape)}", file=rel, field=key)
        arr = _list_to_numpy(col, shape[0], rel, key)
    if arr.dtype != want:
        raise LeRobotFormatError(f"column dtype {arr.dtype} does not match info.json dtype {want}", file=rel,
                                 field=key)
    return arr


def _list_to_numpy(col, width: int, rel: str, key: str) -> np.ndarray:
    pa, _ = _arrow()
    n = len(col)
    if pa.types.is_fixed_size_list(col.type):
        if col.type.list_size != width:
            raise LeRobotFormatError(f"fixed-size list of length {col.type.list_size} but info.json shape is "
                                     f"[{width}]", file=rel, field=key)
        values = col.values.slice(col.offset * width, n * width)
    else:
        lengths = np.diff(col.offsets.to_numpy())
        bad = np.flatnonzero(lengths != width)
        if bad.size:
            raise LeRobotFormatError(f"row {int(bad[0])} has {int(lengths[bad[0]])} values but info.json shape is "
                                     f"[{width}]", file=rel, field=key)
        values = col.flatten()
    if values.null_count:
        raise LeRobotFormatError("null values inside lists", file=rel, field=key)
    return values.to_numpy(zero_copy_only=False).reshape(n, width)


def _decode_images(col, ft: Mapping, rel: str, key: str, first_frame: int) -> np.ndarray:
    pa, _ = _arrow()
    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if not pa.types.is_struct(col.type) or col.type.get_field_index("bytes") < 0:
        raise LeRobotFormatError(f"image column must be an HF Image struct {{bytes, path}}, got {col.type}",
                                 file=rel, field=key)
    blobs = col.field("bytes").to_pylist()
    shape = tuple(ft["shape"])
    out = np.empty((len(blobs),) + shape, dtype=np.uint8)
    for i, b in enumerate(blobs):
        if b is None:
            raise LeRobotFormatError(f"frame {first_frame + i}: image bytes missing (only embedded images are "
                                     "supported)", file=rel, field=key)
        img = _decode_image(b)
        if img is None:
            raise LeRobotFormatError(f"frame {first_frame + i}: image bytes do not decode", file=rel, field=key)
        if img.shape != shape:
            raise LeRobotFormatError(f"frame {first_frame + i}: image of shape {img.shape}, info.json says "
                                     f"{list(shape)}", file=rel, field=key)
        if img.dtype not in _IMAGE_DTYPES:
            raise LeRobotFormatError(f"frame {first_frame + i}: image of dtype {img.dtype} is not read (uint8, "
                                     "uint16 and float32 images are)", file=rel, field=key)
        if i == 0 and img.dtype != out.dtype:  # depth maps (lerobot's is_depth_map: uint16 / float32 TIFF)
            out = np.empty(out.shape, img.dtype)
        elif img.dtype != out.dtype:
            raise LeRobotFormatError(f"frame {first_frame + i}: image of dtype {img.dtype} after frames of "
                                     f"{out.dtype}", file=rel, field=key)
        out[i] = img
    return out


_IMAGE_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))


def read_dataset(
    root: str | os.PathLike,
    *,
    episodes: Sequence[int] | None = None,
    decode_images: bool = True,
    skip_videos: bool = False,
) -> tuple[dict, list[dict[str, Any]]]:
    """Read a LeRobot v3.0 dataset: ``(info, episodes)``.

    ``info`` is meta/info.json as a dict. Each episode is a dict with every non-video feature as a numpy array
    (scalar features ``(T,)``, vectors ``(T, n)``, images ``(T, H, W, C)`` of their stored dtype: uint8, or uint16
    / float32 for lerobot's depth maps (TIFF), any other refused; or the raw bytes list if ``decode_images=False``;
    ``language`` string columns as object arrays of text) and ``'task'``. ``episodes`` selects episode indices. Video features raise
    :class:`LeRobotFormatError` unless ``skip_videos=True``. Every inconsistency raises LeRobotFormatError naming
    the file and the field.
    """
    pa, _ = _arrow()
    root = Path(root)
    info = read_info(root)
    feats = {k: _canonical_feature(k, ft, for_write=False, file=INFO_PATH) for k, ft in info["features"].items()}
    videos = [k for k, ft in feats.items() if ft["dtype"] == "video"]
    if videos and not skip_videos:
        raise LeRobotFormatError(f"video features {videos} (mp4) are not decoded by this reader; pass "
                                 "skip_videos=True to read the rest", file=INFO_PATH, field=videos[0])
    cols = [k for k, ft in feats.items() if ft["dtype"] != "video"]
    n = info["total_episodes"]
    if n == 0:
        return info, []
    tasks = read_tasks(root, info)
    rows = _read_episode_rows(root, info, with_stats=False)
    if rows[-1]["dataset_to_index"] != info["total_frames"]:
        raise LeRobotFormatError(f"total_frames={info['total_frames']} but the episodes end at frame "
                                 f"{rows[-1]['dataset_to_index']}", file=INFO_PATH, field="total_frames")
    wanted = range(n) if episodes is None else [int(e) for e in episodes]
    for e in wanted:
        if not 0 <= e < n:
            raise IndexError(f"episode {e} out of range [0, {n})")
    by_file: dict[str, list[int]] = {}
    for e in wanted:
        r = rows[e]
        try:
            rel = info["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
        except (KeyError, IndexError, ValueError) as err:
            raise LeRobotFormatError(f"bad data_path template: {err}", file=INFO_PATH, field="data_path") from err
        by_file.setdefault(rel, []).append(e)
    out: dict[int, dict] = {}
    for rel, eps in by_file.items():
        tab = _read_parquet(root, rel, cols)
        ei = tab.column("episode_index").to_numpy(zero_copy_only=False)
        for e in eps:
            r = rows[e]
            idx = np.flatnonzero(ei == e)
            if idx.size != r["length"]:
                raise LeRobotFormatError(f"episode {e} has {idx.size} rows, episodes metadata says length "
                                         f"{r['length']}", file=rel, field="episode_index")
            if idx.size and idx[-1] - idx[0] + 1 != idx.size:
                raise LeRobotFormatError(f"episode {e}'s rows are not contiguous", file=rel, field="episode_index")
            part = tab.slice(int(idx[0]), int(idx.size))
            ep: dict[str, Any] = {}
            for key in cols:
                ft = feats[key]
                col = part.column(key)
                if ft["dtype"] == "image":
                    if decode_images:
                        ep[key] = _decode_images(col, ft, rel, key, 0)
                    else:
                        ep[key] = col.combine_chunks().field("bytes").to_pylist()
                elif ft["dtype"] == "string":
                    ep[key] = np.asarray(col.to_pylist(), dtype=str)
                elif ft["dtype"] == "language":
                    if not (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)):
                        raise LeRobotFormatError(f"language feature stored as {col.type}: only string columns are "
                                                 "read", file=rel, field=key)
                    ep[key] = np.asarray(col.to_pylist(), dtype=object)
                else:
                    ep[key] = _column_to_numpy(col, ft, rel, key)
            if not np.array_equal(ep["index"], np.arange(r["dataset_from_index"], r["dataset_to_index"])):
                raise LeRobotFormatError(f"episode {e}: index column is not dataset_from_index..dataset_to_index",
                                         file=rel, field="index")
            ti = ep["task_index"]
            if ti.size and (ti.min() < 0 or ti.max() >= len(tasks)):
                raise LeRobotFormatError(f"episode {e}: task_index outside [0, {len(tasks)})", file=rel,
                                         field="task_index")
            frame_tasks = [tasks[i] for i in ti.tolist()]
            uniq = list(dict.fromkeys(frame_tasks))
            ep["task"] = uniq[0] if len(uniq) == 1 else np.asarray(frame_tasks, dtype=str)
            out[e] = ep
    return info, [out[e] for e in wanted]
