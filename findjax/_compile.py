"""Compile time and JAX's persistent compilation cache, for the command line and the run loop.

``seconds()`` is the process's total time spent tracing, lowering, compiling and loading programs from the cache
(JAX's own monitoring events), so a loop can subtract it from a call's wall time. ``enable_cache()`` points JAX's
persistent compilation cache at ``cache_dir()``: ``$FINDJAX_CACHE_DIR/jax``, default ``~/.cache/findjax/jax``.
"""
from __future__ import annotations

import os
import pathlib
import threading
import time

_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
    "/jax/compilation_cache/cache_retrieval_time_sec",
)
_covered = 0.0  # seconds covered by the union of the events' intervals so far
_open: list[list[float]] = []  # recent intervals [start, end], merged, sorted by start
_lock = threading.Lock()
_installed = False


def _listen(event: str, duration: float, **_) -> None:
    """Events nest (a trace inside a trace) and overlap (a cache load inside a compile): count their union."""
    global _covered
    if event not in _EVENTS:
        return
    end = time.perf_counter()
    start = end - float(duration)
    with _lock:
        keep = []
        for a, b in _open:
            if b < start or a > end:
                keep.append([a, b])
            else:  # overlaps the new interval: merge into it
                _covered -= b - a
                start, end = min(start, a), max(end, b)
        keep.append([start, end])
        _covered += end - start
        keep.sort()
        _open[:] = keep[-64:]  # older intervals can no longer be overlapped by a new event's span in practice


def seconds() -> float:
    """Seconds of wall time this process has spent tracing, lowering, compiling or loading compiled programs so
    far (the union of those events' intervals, so nested or overlapping events count once)."""
    global _installed
    if not _installed:
        import jax

        jax.monitoring.register_event_duration_secs_listener(_listen)
        _installed = True
    return _covered


def root_dir() -> pathlib.Path:
    """findjax's user cache folder: ``$FINDJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/findjax`` or ~/.cache/findjax."""
    env = os.environ.get("FINDJAX_CACHE_DIR")
    if env:
        return pathlib.Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (pathlib.Path(xdg).expanduser() if xdg else pathlib.Path.home() / ".cache") / "findjax"


def cache_dir() -> pathlib.Path:
    return root_dir() / "jax"


def enable_cache(path: str | os.PathLike | None = None, min_compile_s: float = 1.0) -> str | None:
    """Turn on JAX's persistent compilation cache at ``path`` (default ``cache_dir()``) for programs that took at
    least ``min_compile_s`` to compile. A cache the user configured (``JAX_COMPILATION_CACHE_DIR``) is kept.
    Returns the folder in use, or None if it cannot be created (the run goes on without a cache)."""
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    p = pathlib.Path(path) if path is not None else cache_dir()
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(p))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    return str(p)
