"""Checkpoints of arbitrary pytrees (jax / numpy arrays, NamedTuples, dicts, tuples, lists, PRNG keys), no pickle.

One checkpoint is one ``.npz`` file: every leaf is an ``.npy`` member (``leaf_00000``, ...) and the member
``__manifest__`` holds a UTF-8 JSON description of the tree (structure, leaf paths, kinds, dtypes, shapes) plus the
user's ``meta``. It is loaded with ``np.load(allow_pickle=False)``; nothing in the file is imported or executed.

Leaves, all restored bit for bit:
- jax arrays (restored as jax arrays, on ``like``'s sharding and as committed as ``like``'s leaf when a ``like``
  template is given) and numpy arrays;
- typed PRNG keys (``jax.random.key``): their ``jax.random.key_data`` and the impl name, re-wrapped with
  ``jax.random.wrap_key_data``; raw uint32 keys (``jax.random.PRNGKey``) are ordinary arrays;
- dtypes numpy cannot store without pickle (bfloat16, float8, int4 ...) are stored as raw unsigned views;
- Python scalars (bool, int, float — floats via ``float.hex``), strings and ``None``.

Containers: ``dict`` (str / int keys), ``list``, ``tuple``, NamedTuples. Without ``like`` a NamedTuple comes back as
a namedtuple class of the same name and fields made on the fly (no import from the file); with ``like`` the
template's own structure is used, so any registered pytree node (dataclasses, MJX / brax structs) restores too.
``like`` leaves may be arrays or ``jax.ShapeDtypeStruct``; every leaf's path, shape and dtype is checked and a
mismatch raises :class:`CheckpointError` naming the leaf path.

Writes are atomic: a temporary file in the same folder, fsync, ``os.replace``, fsync of the folder. A crash leaves
either the previous checkpoint or the new one, plus at most a ``.*.tmp-*`` file that :class:`CheckpointManager`
ignores (and deletes).
"""
from __future__ import annotations

import collections
import io
import json
import os
import re

import zipfile
import zlib
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from findjax.io.atomic import atomic_write, fsync_dir

__all__ = [
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint_meta",
    "CheckpointManager",
    "Restored",
]

FORMAT = "findjax-checkpoint"
VERSION = 1
_MANIFEST = "__manifest__"


class CheckpointError(ValueError):
    """A checkpoint cannot be written or does not match what is asked of it (names the file and leaf path)."""


class _UnreadableCheckpoint(CheckpointError):
    """The file itself cannot be read whole (truncated, bad CRC, not a findjax checkpoint); ``reason`` says how."""

    def __init__(self, file, reason: str):
        super().__init__(f"{file}: {reason}")
        self.reason = reason


class Restored(NamedTuple):
    step: int
    tree: Any
    meta: dict
    skipped: tuple = ()  # newer checkpoint files that could not be read, "name (why)"


# ---------------------------------------------------------------------------------------------------------------
# encoding
# ---------------------------------------------------------------------------------------------------------------
def _jax():
    import jax

    return jax


def _is_namedtuple(x) -> bool:
    return isinstance(x, tuple) and hasattr(type(x), "_fields") and isinstance(getattr(type(x), "_fields"), tuple)


def _is_jax_array(x) -> bool:
    try:
        jax = _jax()
    except ImportError:  # pragma: no cover
        return False
    return isinstance(x, jax.Array)


def _is_prng_key(x) -> bool:
    if not _is_jax_array(x):
        return False
    jax = _jax()
    return jax.numpy.issubdtype(x.dtype, jax.dtypes.prng_key)


def _np_storable(dtype: np.dtype) -> bool:
    return dtype.kind in "biufc" and dtype.fields is None and type(dtype).__module__ == "numpy" and \
        np.dtype(dtype.str) == dtype


def _path_str(path: tuple) -> str:
    out = []
    for p in path:
        out.append(f"[{p!r}]" if not isinstance(p, str) or not p.startswith(".") else p)
    return "".join(out) or "<root>"


class _Encoder:
    def __init__(self):
        self.arrays: dict[str, np.ndarray] = {}
        self.leaves: list[dict] = []

    def leaf(self, x, path: tuple) -> dict:
        key = f"leaf_{len(self.leaves):05d}"
        ps = _path_str(path)
        if x is None:
            return {"t": "none"}
        if isinstance(x, bool):
            d = {"t": "bool", "value": x}
        elif isinstance(x, int):
            d = {"t": "int", "value": str(x)}
        elif isinstance(x, float):
            d = {"t": "float", "value": x.hex()}
        elif isinstance(x, str):
            d = {"t": "str", "value": x}
        elif _is_prng_key(x):
            jax = _jax()
            data = np.asarray(jax.random.key_data(x))
            self.arrays[key] = data
            d = {"t": "prng_key", "key": key, "impl": str(jax.random.key_impl(x)), "shape": list(x.shape),
                 "data_dtype": data.dtype.str}
        elif _is_jax_array(x) or isinstance(x, (np.ndarray, np.generic)):
            kind = "jax" if _is_jax_array(x) else ("numpy" if isinstance(x, np.ndarray) else "numpy_scalar")
            a = np.asarray(x)
            if a.dtype == object:
                raise CheckpointError(f"leaf {ps}: object arrays cannot be saved without pickle")
            d = {"t": kind, "key": key, "dtype": a.dtype.name, "shape": list(a.shape)}
            if not _np_storable(a.dtype):
                a = a.view(np.dtype(f"u{a.dtype.itemsize}"))
                d["stored_as"] = a.dtype.str
            self.arrays[key] = a if a.flags.c_contiguous else np.ascontiguousarray(a)
        else:
            raise CheckpointError(f"leaf {ps}: cannot save a leaf of type {type(x).__name__}")
        d["path"] = ps
        self.leaves.append(d)
        return d

    def node(self, x, path: tuple = ()) -> dict:
        if x is None:
            return {"t": "none"}
        if type(x) is dict:
            keys = list(x.keys())
            if not all(isinstance(k, (str, int)) and not isinstance(k, bool) for k in keys):
                raise CheckpointError(f"node {_path_str(path)}: dict keys must be str or int, got {keys!r}")
            try:
                keys = sorted(keys)  # jax's flattening order
            except TypeError as e:
                raise CheckpointError(f"node {_path_str(path)}: dict keys must be sortable (all str or all int)") \
                    from e
            return {"t": "dict", "keys": [[type(k).__name__, k] for k in keys],
                    "children": [self.node(x[k], path + (k,)) for k in keys]}
        if _is_namedtuple(x):
            fields = list(type(x)._fields)
            return {"t": "namedtuple", "name": type(x).__name__, "fields": fields,
                    "children": [self.node(getattr(x, f), path + ("." + f,)) for f in fields]}
        if type(x) in (list, tuple):
            return {"t": type(x).__name__, "children": [self.node(c, path + (i,)) for i, c in enumerate(x)]}
        if isinstance(x, (bool, int, float, str, np.ndarray, np.generic)) or _is_jax_array(x):
            return self.leaf(x, path)
        # any other registered pytree node: record its children; restoring it needs a `like` template
        jax = _jax()
        children, treedef = jax.tree_util.tree_flatten(x, is_leaf=lambda y: y is not x)
        if treedef.num_nodes == 1 and treedef.num_leaves == 1:  # not a pytree node: an unknown leaf
            return self.leaf(x, path)
        return {"t": "opaque", "type": f"{type(x).__module__}.{type(x).__qualname__}",
                "children": [self.node(c, path + (f"<{i}>",)) for i, c in enumerate(children)]}


def _encode(tree) -> tuple[dict, dict[str, np.ndarray], list[dict]]:
    enc = _Encoder()
    structure = enc.node(tree)
    # name every leaf by jax's key path (the names `like` templates are compared with)
    jax = _jax()
    paths = [jax.tree_util.keystr(p) or "<root>" for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]
    if len(paths) != len(enc.leaves):  # pragma: no cover - would be a bug in the walk above
        raise CheckpointError(f"internal: {len(enc.leaves)} leaves encoded, jax flattens {len(paths)}")
    for d, p in zip(enc.leaves, paths):
        d["path"] = p
    return structure, enc.arrays, enc.leaves


# ---------------------------------------------------------------------------------------------------------------
# decoding
# ---------------------------------------------------------------------------------------------------------------
def _decode_leaf(d: dict, npz, file: str, want_kind: str | None = None):
    t = d["t"]
    if t == "none":
        return None
    if t == "bool":
        return bool(d["value"])
    if t == "int":
        return int(d["value"])
    if t == "float":
        return float.fromhex(d["value"])
    if t == "str":
        return str(d["value"])
    a = _member(npz, d["key"], file, d.get("path"))
    if t == "prng_key":
        jax = _jax()
        return jax.random.wrap_key_data(jax.numpy.asarray(a), impl=d["impl"])
    if "stored_as" in d:
        a = a.view(_dtype_from_name(d["dtype"]))
    if list(a.shape) != list(d["shape"]):
        raise CheckpointError(f"{file}: leaf {d['path']} stored with shape {a.shape}, manifest says {d['shape']}")
    kind = want_kind or t
    if kind == "jax":
        return _jax().numpy.asarray(a)
    if kind == "numpy_scalar":
        return a[()]
    return a


def _dtype_from_name(name: str) -> np.dtype:
    try:
        return np.dtype(name)
    except TypeError:
        import ml_dtypes  # noqa: F401  (registers bfloat16 & co with numpy; ships with jax)

        return np.dtype(getattr(ml_dtypes, name))


def _member(npz, key: str, file: str, path: str | None):
    try:
        return npz[key]
    except KeyError as e:
        raise _UnreadableCheckpoint(file, f"array {key} for leaf {path} is missing") from e
    except (ValueError, OSError, zipfile.BadZipFile, EOFError, zlib.error) as e:
        raise _UnreadableCheckpoint(file, f"array {key} for leaf {path} is unreadable: {e}") from e


def _build(node: dict, npz, file: str):
    t = node["t"]
    if t == "dict":
        keys = [int(v) if ty == "int" else str(v) for ty, v in node["keys"]]
        return {k: _build(c, npz, file) for k, c in zip(keys, node["children"])}
    if t == "namedtuple":
        cls = collections.namedtuple(node["name"], node["fields"])
        return cls(*[_build(c, npz, file) for c in node["children"]])
    if t == "list":
        return [_build(c, npz, file) for c in node["children"]]
    if t == "tuple":
        return tuple(_build(c, npz, file) for c in node["children"])
    if t == "opaque":
        raise CheckpointError(f"{file}: the tree holds a {node['type']} node; pass like=<a template tree> to "
                              "restore it")
    return _decode_leaf(node, npz, file)


# ---------------------------------------------------------------------------------------------------------------
# public functions
# ---------------------------------------------------------------------------------------------------------------
def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


_fsync_dir = fsync_dir


def save_checkpoint(path: str | os.PathLike, tree: Any, meta: dict | None = None, *, compress: bool = False) -> Path:
    """Save ``tree`` (and a JSON-serialisable ``meta`` dict) to ``path`` (.npz) atomically; returns the path."""
    path = Path(path)
    structure, arrays, leaves = _encode(tree)
    try:
        meta_json = json.loads(json.dumps(meta or {}, default=_json_default, allow_nan=True))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: meta is not JSON serialisable: {e}") from e
    manifest = {"format": FORMAT, "version": VERSION, "structure": structure, "leaves": leaves, "meta": meta_json}
    arrays = dict(arrays)
    arrays[_MANIFEST] = np.frombuffer(json.dumps(manifest).encode("utf-8"), dtype=np.uint8)
    def write(tmp):
        with open(tmp, "wb") as f:
            (np.savez_compressed if compress else np.savez)(f, **arrays)

    atomic_write(path, write)
    return path


def _open(path: Path):
    if not path.is_file():
        raise _UnreadableCheckpoint(path, "no such checkpoint")
    try:
        npz = np.load(path, allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile, EOFError, zlib.error) as e:
        raise _UnreadableCheckpoint(path, f"not a readable .npz checkpoint ({e})") from e
    if not hasattr(npz, "files") or _MANIFEST not in npz.files:
        raise _UnreadableCheckpoint(path, f"no {_MANIFEST} member (not a findjax checkpoint)")
    try:
        manifest = json.loads(bytes(npz[_MANIFEST]).decode("utf-8"))
    except (ValueError, UnicodeDecodeError, OSError, zipfile.BadZipFile, EOFError, zlib.error) as e:
        raise _UnreadableCheckpoint(path, f"unreadable manifest ({e})") from e
    if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise _UnreadableCheckpoint(path, f"unknown format {manifest.get('format')!r} "
                                          f"v{manifest.get('version')!r}")
    return npz, manifest


def read_checkpoint_meta(path: str | os.PathLike) -> dict:
    """The ``meta`` dict saved with a checkpoint (reads no arrays)."""
    npz, manifest = _open(Path(path))
    npz.close()
    return manifest["meta"]


def _like_leaf_spec(x):
    """(kind, shape, dtype-name or impl) of a template leaf."""
    if x is None:
        return ("none", None, None)
    if isinstance(x, bool):
        return ("bool", None, None)
    if isinstance(x, int):
        return ("int", None, None)
    if isinstance(x, float):
        return ("float", None, None)
    if isinstance(x, str):
        return ("str", None, None)
    jax = _jax()
    if _is_prng_key(x) or (isinstance(x, jax.ShapeDtypeStruct) and jax.numpy.issubdtype(x.dtype,
                                                                                         jax.dtypes.prng_key)):
        return ("prng_key", tuple(x.shape), None)
    if isinstance(x, jax.ShapeDtypeStruct):
        return ("jax", tuple(x.shape), np.dtype(x.dtype).name)
    if _is_jax_array(x):
        return ("jax", tuple(x.shape), np.dtype(x.dtype).name)
    if isinstance(x, np.ndarray):
        return ("numpy", x.shape, x.dtype.name)
    if isinstance(x, np.generic):
        return ("numpy_scalar", (), x.dtype.name)
    raise CheckpointError(f"like: unsupported template leaf of type {type(x).__name__}")


def load_checkpoint(path: str | os.PathLike, like: Any = None) -> tuple[Any, dict]:
    """Load ``(tree, meta)`` from ``path``.

    With ``like`` (a tree of the same structure: arrays, ShapeDtypeStructs, keys, scalars), the result has
    ``like``'s structure and leaf kinds (jax arrays land on ``like``'s sharding) and every leaf's path, shape and
    dtype must match, else :class:`CheckpointError` names the first leaf that differs.
    """
    path = Path(path)
    npz, manifest = _open(path)
    try:
        if like is None:
            tree = _build(manifest["structure"], npz, str(path))
        else:
            tree = _restore_like(path, npz, manifest, like)
    finally:
        npz.close()
    return tree, manifest["meta"]


def _restore_like(path: Path, npz, manifest: dict, like):
    jax = _jax()
    leaves = manifest["leaves"]
    # the template's leaves in jax's order, None kept as a leaf so the count matches the manifest's encoding
    like_paths, treedef = jax.tree_util.tree_flatten_with_path(like, is_leaf=lambda x: x is None)
    like_leaves = [(p, x) for p, x in like_paths if x is not None]
    if len(like_leaves) != len(leaves):
        raise CheckpointError(f"{path}: the checkpoint has {len(leaves)} leaves, like has {len(like_leaves)} "
                              f"(first checkpoint leaves: {[d['path'] for d in leaves[:4]]})")
    out = []
    it = iter(zip(leaves, like_leaves))
    for p, x in like_paths:
        if x is None:
            out.append(None)
            continue
        d, (lp, lx) = next(it)
        lps = jax.tree_util.keystr(lp) or "<root>"
        if lps != d["path"]:
            raise CheckpointError(f"{path}: leaf paths differ: the checkpoint has {d['path']} where like has {lps}")
        kind, shape, dtype = _like_leaf_spec(lx)
        t = d["t"]
        if kind in ("bool", "int", "float", "str"):
            if t != kind:
                raise CheckpointError(f"{path}: leaf {lps} is a {t} in the checkpoint ({d['path']}), like has a "
                                      f"Python {kind}")
            out.append(_decode_leaf(d, npz, str(path)))
            continue
        if kind == "prng_key":
            if t != "prng_key" or tuple(d["shape"]) != shape:
                raise CheckpointError(f"{path}: leaf {lps}: like expects a typed PRNG key array of shape {shape}, "
                                      f"the checkpoint has {t} {tuple(d.get('shape', ()))} ({d['path']})")
            if _is_prng_key(lx) and str(jax.random.key_impl(lx)) != d["impl"]:
                raise CheckpointError(f"{path}: leaf {lps}: PRNG impl {d['impl']} in the checkpoint, like uses "
                                      f"{jax.random.key_impl(lx)}")
            v = _decode_leaf(d, npz, str(path))
            out.append(_place(v, lx))
            continue
        if t not in ("jax", "numpy", "numpy_scalar"):
            raise CheckpointError(f"{path}: leaf {lps}: like expects an array, the checkpoint has a {t} "
                                  f"({d['path']})")
        if tuple(d["shape"]) != tuple(shape) or d["dtype"] != dtype:
            raise CheckpointError(f"{path}: leaf {lps}: checkpoint has shape {tuple(d['shape'])} dtype "
                                  f"{d['dtype']}, like expects shape {tuple(shape)} dtype {dtype}")
        v = _decode_leaf(d, npz, str(path), want_kind=kind)
        out.append(_place(v, lx) if kind == "jax" else v)
    return jax.tree_util.tree_unflatten(treedef, out)


def _place(v, like_leaf):
    jax = _jax()
    if _is_jax_array(like_leaf) and not like_leaf.committed:
        # an uncommitted template (the default device, as `init` returns it) gives an uncommitted array: jit keys
        # its cache on committedness, so a committed copy would retrace and recompile every program it meets (a
        # run resumed in the process that ran its first part spent 97 s on its chunk's first call, ~8 s to run)
        return v if _is_jax_array(v) and not v.committed else jax.numpy.asarray(v)
    sharding = getattr(like_leaf, "sharding", None)
    if sharding is not None and (_is_jax_array(like_leaf) or isinstance(like_leaf, jax.ShapeDtypeStruct)):
        return jax.device_put(v, sharding)
    return v


# ---------------------------------------------------------------------------------------------------------------
# run folder
# ---------------------------------------------------------------------------------------------------------------
class CheckpointManager:
    """Checkpoints of one run in ``directory`` as ``{prefix}_{step:010d}.npz``, keeping the newest ``keep``.

    Only completed files count: temporary files of an interrupted save are ignored and removed on start, and a
    file that cannot be opened is skipped by :meth:`latest` (with ``valid_only=True``). :meth:`restore` without a
    step falls back from a file that cannot be read (e.g. a bad CRC in one leaf) to the next older one, naming the
    files it skipped. The folder is created by the first :meth:`save`, not before.
    """

    def __init__(self, directory: str | os.PathLike, keep: int | None = 3, prefix: str = "ckpt"):
        if keep is not None and keep < 1:
            raise ValueError(f"keep must be >= 1 or None, got {keep}")
        if not re.fullmatch(r"[A-Za-z0-9_\-]+", prefix):
            raise ValueError(f"prefix must be [A-Za-z0-9_-]+, got {prefix!r}")
        self.directory = Path(directory)
        self.keep = keep
        self.prefix = prefix
        self._re = re.compile(rf"{re.escape(prefix)}_(\d+)\.npz")
        for p in self.directory.glob(f".{prefix}_*.npz.tmp-*"):
            try:
                p.unlink()
            except FileNotFoundError:  # pragma: no cover
                pass

    def path(self, step: int) -> Path:
        return self.directory / f"{self.prefix}_{int(step):010d}.npz"

    def steps(self) -> list[int]:
        """Steps of every checkpoint file in the folder, readable or not, oldest first."""
        if not self.directory.is_dir():
            return []
        out = []
        for p in self.directory.iterdir():
            m = self._re.fullmatch(p.name)
            if m and p.is_file():
                out.append(int(m.group(1)))
        return sorted(out)

    def _valid(self, step: int) -> bool:
        try:
            with zipfile.ZipFile(self.path(step)) as z:
                if f"{_MANIFEST}.npy" not in z.namelist():
                    return False
                json.loads(bytes(np.load(io.BytesIO(z.read(f"{_MANIFEST}.npy")), allow_pickle=False)))
            return True
        except (OSError, zipfile.BadZipFile, ValueError, KeyError):
            return False

    def latest(self, valid_only: bool = True) -> int | None:
        """The newest step saved (that opens, with ``valid_only``), or None."""
        for s in reversed(self.steps()):
            if not valid_only or self._valid(s):
                return s
        return None

    def save(self, step: int, tree: Any, meta: dict | None = None) -> Path:
        """Save ``tree`` at ``step`` (``meta['step']`` is set), then delete all but the newest ``keep``."""
        if int(step) < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        meta = dict(meta or {})
        meta["step"] = int(step)
        self.directory.mkdir(parents=True, exist_ok=True)
        p = save_checkpoint(self.path(step), tree, meta)
        if self.keep is not None:
            for s in self.steps()[: -self.keep]:
                try:
                    self.path(s).unlink()
                except FileNotFoundError:  # pragma: no cover
                    pass
        return p

    def restore(self, step: int | None = None, like: Any = None) -> Restored:
        """``Restored(step, tree, meta, skipped)`` of ``step``; without a step, of the newest checkpoint that
        reads whole, ``skipped`` naming the newer files that did not. A ``like`` mismatch is not skipped: it is
        the caller's template, not the file, that differs."""
        if step is not None:
            tree, meta = load_checkpoint(self.path(step), like=like)
            return Restored(int(step), tree, meta)
        found = self.steps()
        if not found:
            raise CheckpointError(f"{self.directory}: no checkpoint file to restore")
        skipped = []
        for s in reversed(found):
            try:
                tree, meta = load_checkpoint(self.path(s), like=like)
            except _UnreadableCheckpoint as e:
                skipped.append(f"{self.path(s).name} ({e.reason})")
                continue
            return Restored(int(s), tree, meta, tuple(skipped))
        raise CheckpointError(f"{self.directory}: {len(found)} checkpoint file(s), none readable: "
                              f"{'; '.join(skipped)}")
