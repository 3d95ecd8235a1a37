"""The learner in its own process: :class:`ProcessAsyncLoop` runs :class:`~findjax.robot.learner.AsyncLoop`'s
collector thread here and the learner (a :class:`~findjax.robot.learner.LearnerSide`) in a child process started
with ``spawn`` (JAX is not fork-safe), so the learner's XLA work and Python never share this process's XLA thread
pool or GIL with the collector.

    learner = LearnerProcess(learner_cfg, hparams, capacity=..., min_replay=...)
    loop = ProcessAsyncLoop(env, learner, AsyncConfig(max_ahead=2000))
    try:
        summary = loop.run(episodes=20)
    finally:
        loop.close()

Across the boundary only numpy arrays and plain Python values travel:

- transitions: a bounded FIFO (``multiprocessing.Queue(fifo_size)``) of ``(seq, Transition)``, in order; a full
  FIFO blocks the collector (checked against the child's liveness, at most ``put_timeout_s``);
- parameters: one shared-memory block holding the newest set (latest-only: the child overwrites it under a lock
  after every ``publish_every`` updates; the collector copies it out at an episode start when its version is new);
- counters (transitions taken in, replay size, updates) in shared memory; before :meth:`ProcessAsyncLoop.run`
  the child only takes transitions in (no updates); commands (snapshot, drain, metrics,
  close) on a pipe, answered by the child between two of its steps, each reply awaited at most ``reply_timeout_s``.

The collector keeps every transition it sent until the child reports it in the replay, so a snapshot's pending
transitions (for the checkpoint) are known here. The pause rule (``max_ahead``) is the thread version's, counted
with the child's consumption. A child that exits (crash, kill, an XLA abort) is reported by a watch thread within
``poll_s``, stops the collector, and raises :class:`LearnerProcessDied` from :meth:`ProcessAsyncLoop.run`; a
child whose parent died exits by itself. On CPU the child runs XLA single-threaded, pinned to the host's last core
(``cpu_cores``) and optionally at a lower priority (``nice``), so the collector keeps the other cores.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
import traceback
from collections import deque
from typing import Any

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import numpy as np

from findjax.rl import replay as R
from findjax.rl.config import Hparams, LearnerConfig
from findjax.robot.learner import AsyncConfig, AsyncLoop, EnvironmentSide

log = logging.getLogger(__name__)

CPU_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
_ENV_LOCK = threading.Lock()


class LearnerProcessDied(RuntimeError):
    """The learner process exited (or stopped answering) while the loop needed it."""


# ---------------------------------------------------------------------------------------------------------------
# the child
# ---------------------------------------------------------------------------------------------------------------
def _child_main(spec: dict, ch: dict) -> None:
    """The learner process: build the LearnerSide, publish version 0, then insert / update / publish, answering
    commands between steps, until ``close`` or the parent's death."""
    conn = ch["conn"]
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops the run, then closes this one
    try:
        if spec["cpu_cores"]:
            os.sched_setaffinity(0, spec["cpu_cores"])
        if spec["nice"]:
            os.nice(spec["nice"])
        _Child(spec, ch).run()
    except BaseException:  # noqa: BLE001 - reported to the parent, then the process ends
        try:
            ch["errors"].put(traceback.format_exc()[-4000:])
            ch["errors"].close()
            ch["errors"].join_thread()
        finally:
            conn.close()
        raise SystemExit(1)


class _Child:
    def __init__(self, spec: dict, ch: dict):
        from findjax.robot.learner import LearnerSide

        self.spec, self.ch = spec, ch
        self.ppid = os.getppid()
        self.L = LearnerSide(spec["cfg"], spec["hparams"], capacity=spec["capacity"], min_replay=spec["min_replay"],
                             insert_chunk=spec["insert_chunk"], seed=spec["seed"])
        if spec["resume_dir"] is not None:
            from findjax.robot.checkpoint import RobotCheckpoints

            RobotCheckpoints(spec["resume_dir"]).restore_learner(self.L)
        self.L.warm()  # compile before the robot moves: no compile stall once the replay fills
        self.buf = np.frombuffer(ch["params_buf"], np.uint8)
        self.next_seq = 0
        self._counters()
        self._publish(version=0)
        leaves = jax.tree_util.tree_leaves(self.L.params())
        ch["conn"].send(("ready", [(tuple(x.shape), str(x.dtype)) for x in leaves], os.getpid()))

    def _counters(self) -> None:
        c = self.ch
        c["consumed"].value = self.next_seq
        c["replay_size"].value = self.L.replay_size
        c["updates"].value = self.L.updates
        c["inserted"].value = self.L.inserted

    def _publish(self, version: int | None = None) -> None:
        leaves = jax.device_get(jax.tree_util.tree_leaves(self.L.params()))
        with self.ch["params_lock"]:
            off = 0
            for x in leaves:
                b = np.ascontiguousarray(x).view(np.uint8).reshape(-1)
                self.buf[off:off + b.size] = b
                off += b.size
            self.ch["version"].value = self.ch["version"].value + 1 if version is None else version

    def _take(self, limit: int | None, wait: bool, deadline: float | None = None, until: int | None = None) -> int:
        fifo, rows = self.ch["fifo"], []
        poll = self.spec["poll_s"]
        while limit is None or len(rows) < limit:
            if until is not None and self.next_seq + len(rows) >= until:
                break
            try:
                if until is not None:
                    seq, tr = fifo.get(timeout=max(0.0, min(poll, deadline - time.monotonic())))
                else:
                    seq, tr = fifo.get(timeout=poll) if (wait and not rows) else fifo.get_nowait()
            except queue.Empty:
                if until is not None and time.monotonic() < deadline:
                    continue
                break
            if seq != self.next_seq + len(rows):
                raise RuntimeError(f"transition FIFO out of order: got {seq}, expected {self.next_seq + len(rows)}")
            rows.append(tr)
        if rows:
            self.L.insert(rows)
            self.next_seq += len(rows)
            self._counters()
        return len(rows)

    def _command(self, msg) -> bool:
        """Answer one command; False on close."""
        conn, L = self.ch["conn"], self.L
        op = msg[0]
        if op == "close":
            conn.send(("closed",))
            return False
        if op == "snapshot":
            size = int(L.online.size)
            data = jax.device_get(jax.tree_util.tree_map(lambda x: x[:size], L.online.data))
            conn.send(("snapshot", {
                "state": [np.asarray(x) for x in jax.device_get(jax.tree_util.tree_leaves(L.state))],
                "replay": {"data": tuple(np.asarray(x) for x in data), "ptr": int(L.online.ptr), "size": size,
                           "inserted": int(L.online.inserted), "refused": int(L.online.refused)},
                "key": np.asarray(jax.device_get(L._key)), "updates": L.updates, "inserted": L.inserted,
                "consumed": self.next_seq}))
        elif op == "drain":  # take everything up to the collector's count (transitions may still be in flight)
            until, timeout_s = int(msg[1]), float(msg[2])
            n = self._take(None, wait=False, deadline=time.monotonic() + timeout_s, until=until)
            conn.send(("drained", n, self.next_seq))
        elif op == "metrics":
            conn.send(("metrics", L.last_metrics))
        else:
            raise ValueError(f"learner process: unknown command {op!r}")
        return True

    def run(self) -> None:
        ch, spec, L = self.ch, self.spec, self.L
        conn, poll = ch["conn"], spec["poll_s"]
        since_publish = 0
        while True:
            if os.getppid() != self.ppid:
                return  # the parent died: nothing to report to
            if conn.poll(0):
                if not self._command(conn.recv()):
                    return
                continue
            if ch["hold"].value:  # the run ended: only commands from now on
                ch["held"].value = 1
                conn.poll(poll)
                continue
            draining = bool(ch["draining"].value)
            if not L.ready() or draining or not ch["go"].value:  # no updates before the run starts
                self._take(None, wait=True)
                continue
            self._take(spec["steps_per_update"], wait=False)
            max_updates = ch["max_updates"].value
            if max_updates >= 0 and L.updates >= max_updates:
                ch["reached"].value = 1
                conn.poll(poll)
                continue
            L.update()
            ch["updates"].value = L.updates
            since_publish += 1
            if since_publish >= spec["publish_every"]:
                self._publish()
                since_publish = 0


# ---------------------------------------------------------------------------------------------------------------
# the parent's handle
# ---------------------------------------------------------------------------------------------------------------
def _default_cores() -> set[int] | None:
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    return {cores[-1]} if len(cores) > 1 else None


class LearnerProcess:
    """The learner's spec and, once :meth:`start` ran, its child process (see the module doc).

    ``cpu_cores``: the cores the child may use (``"auto"``: the last one of this process's, when it has several;
    None: no pinning). ``cpu_threads_flags``: appended to the child's ``XLA_FLAGS`` where jax runs on CPU (no GPU
    plugin installed). ``nice``: added to the child's scheduling niceness. ``resume_dir``: a robot run folder whose
    learner checkpoint the child restores (``RobotCheckpoints.restore_learner``).
    """

    def __init__(self, cfg: LearnerConfig, hparams: Hparams, *, capacity: int = 100_000,
                 min_replay: int | None = None, insert_chunk: int = 64, seed: int = 0, resume_dir=None,
                 fifo_size: int = 16384, cpu_cores: Any = "auto", cpu_threads_flags: str | None = CPU_THREAD_FLAGS,
                 nice: int = 0, start_timeout_s: float = 600.0, reply_timeout_s: float = 120.0,
                 put_timeout_s: float = 600.0):
        if fifo_size < 1:
            raise ValueError(f"LearnerProcess.fifo_size must be >= 1, got {fifo_size}")
        for name in ("start_timeout_s", "reply_timeout_s", "put_timeout_s"):
            if not locals()[name] > 0:
                raise ValueError(f"LearnerProcess.{name} must be > 0 (every wait is bounded), got {locals()[name]}")
        self.cfg, self.hparams = cfg, hparams
        self.min_replay = cfg.batch_size if min_replay is None else int(min_replay)
        self.capacity, self.insert_chunk, self.seed = int(capacity), int(insert_chunk), int(seed)
        self.resume_dir = None if resume_dir is None else str(resume_dir)
        self.fifo_size = int(fifo_size)
        self.cpu_cores = _default_cores() if cpu_cores == "auto" else (set(cpu_cores) if cpu_cores else None)
        self.cpu_threads_flags, self.nice = cpu_threads_flags, int(nice)
        self.start_timeout_s, self.reply_timeout_s, self.put_timeout_s = start_timeout_s, reply_timeout_s, \
            put_timeout_s
        from findjax.rl.redq import make_learner

        shapes = jax.eval_shape(make_learner(cfg).init, jax.random.PRNGKey(0), hparams)
        self._state_def = jax.tree_util.tree_structure(shapes)
        self._params_def = jax.tree_util.tree_structure(shapes.params)
        self._params_spec = [(tuple(x.shape), np.dtype(x.dtype)) for x in jax.tree_util.tree_leaves(shapes.params)]
        self.proc = None
        self._cmd_lock = threading.Lock()
        self._taken_version = -1
        self.takes = 0
        self._metrics: dict = {}
        self._closed = False

    # -- start / stop -----------------------------------------------------------------------------------------
    def start(self, config: AsyncConfig) -> None:
        from findjax import _xla

        ctx = mp.get_context("spawn")
        nbytes = sum(int(np.prod(s, dtype=np.int64)) * d.itemsize for s, d in self._params_spec)
        q = lambda: ctx.RawValue("q", 0)  # noqa: E731
        self._ch = {"fifo": ctx.Queue(self.fifo_size), "errors": ctx.Queue(),
                    "params_buf": ctx.RawArray("B", max(1, nbytes)), "params_lock": ctx.Lock(),
                    "max_updates": ctx.RawValue("q", -1),
                    **{k: q() for k in ("version", "consumed", "replay_size", "updates", "inserted", "go", "hold",
                                        "held", "draining", "reached")}}
        self._conn, child_conn = ctx.Pipe()
        hp = jax.tree_util.tree_map(np.asarray, self.hparams)
        spec = {"cfg": self.cfg, "hparams": hp, "capacity": self.capacity, "min_replay": self.min_replay,
                "insert_chunk": self.insert_chunk, "seed": self.seed, "resume_dir": self.resume_dir,
                "cpu_cores": self.cpu_cores, "nice": self.nice, "poll_s": float(config.poll_s),
                "steps_per_update": int(config.steps_per_update), "publish_every": int(config.publish_every)}
        env = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"}  # the collector's process holds the GPU's pool already
        if self.cpu_threads_flags and not _xla._gpu_plugin_installed():
            env["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + self.cpu_threads_flags).strip()
        self.proc = ctx.Process(target=_child_main, args=(spec, dict(self._ch, conn=child_conn)),
                                name="findjax-learner", daemon=True)
        with _ENV_LOCK:  # a spawned child takes this process's environment as it is at start()
            saved = {k: os.environ.get(k) for k in env}
            os.environ.update(env)
            try:
                self.proc.start()
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
        child_conn.close()
        t0 = time.monotonic()
        msg = self._reply("ready", self.start_timeout_s)
        got = [(tuple(s), np.dtype(d)) for s, d in msg[1]]
        if got != self._params_spec:
            self.close()
            raise RuntimeError(f"learner process: parameter leaves {got} differ from this side's {self._params_spec}")
        log.info("learner process %d ready in %.1f s (cores %s, XLA_FLAGS %r)", msg[2], time.monotonic() - t0,
                 self.cpu_cores, env.get("XLA_FLAGS", os.environ.get("XLA_FLAGS", "")))

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the child (a close command, then terminate / kill if it does not end within ``timeout_s``)."""
        if self.proc is None or self._closed:
            return
        self._closed = True
        if self.proc.is_alive():
            try:
                with self._cmd_lock:
                    self._conn.send(("close",))
            except (OSError, ValueError):
                pass
            self.proc.join(timeout_s)
        if self.proc.is_alive():
            log.warning("learner process %d did not stop within %g s: terminating", self.proc.pid, timeout_s)
            self.proc.terminate()
            self.proc.join(timeout_s)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(timeout_s)
        self._conn.close()
        self._ch["fifo"].cancel_join_thread()  # transitions never taken are in the snapshot's pending, not here
        self._ch["fifo"].close()

    # -- liveness ---------------------------------------------------------------------------------------------
    def check_alive(self) -> None:
        if self.proc is None:
            raise RuntimeError("LearnerProcess: start() was not called")
        if self.proc.exitcode is not None and not self._closed:
            why = ""
            try:
                why = self._ch["errors"].get(timeout=0.5)
            except (queue.Empty, OSError, ValueError, EOFError):
                pass
            raise LearnerProcessDied(f"the learner process (pid {self.proc.pid}) exited with code "
                                     f"{self.proc.exitcode}" + (f":\n{why}" if why else ""))
        if self._closed:
            raise LearnerProcessDied("the learner process was closed")

    def _reply(self, expect: str, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self._conn.poll(0.05):
                    msg = self._conn.recv()
                    if msg[0] != expect:
                        raise RuntimeError(f"learner process: expected {expect!r}, got {msg[0]!r}")
                    return msg
            except (EOFError, OSError):
                time.sleep(0.05)  # the pipe closed: the child is exiting; check_alive says how
            self.check_alive()
            if time.monotonic() > deadline:
                raise LearnerProcessDied(f"the learner process (pid {self.proc.pid}) did not answer {expect!r} "
                                         f"within {timeout_s:g} s")

    def _ask(self, msg: tuple, expect: str, timeout_s: float | None = None):
        with self._cmd_lock:
            self.check_alive()
            self._conn.send(msg)
            return self._reply(expect, self.reply_timeout_s if timeout_s is None else timeout_s)

    # -- the collector's side ---------------------------------------------------------------------------------
    def put(self, item) -> None:
        deadline = time.monotonic() + self.put_timeout_s
        while True:
            try:
                self._ch["fifo"].put(item, timeout=0.05)
                return
            except queue.Full:
                self.check_alive()
                if time.monotonic() > deadline:
                    raise LearnerProcessDied(f"the learner process took no transition for {self.put_timeout_s:g} s "
                                             f"(FIFO of {self.fifo_size} full)") from None

    @property
    def version(self) -> int:
        return int(self._ch["version"].value)

    def latest(self, newer_only: bool = True):
        """``(version, params)`` of the newest published set (device arrays), or None when it was taken already."""
        lock = self._ch["params_lock"]
        deadline = time.monotonic() + self.reply_timeout_s
        while not lock.acquire(timeout=0.05):  # a child killed while writing never releases it
            self.check_alive()
            if time.monotonic() > deadline:
                raise LearnerProcessDied(f"the learner process held its parameters for over {self.reply_timeout_s:g} s")
        try:
            v = int(self._ch["version"].value)
            if newer_only and v <= self._taken_version:
                return None
            raw = np.frombuffer(self._ch["params_buf"], np.uint8).copy()
        finally:
            lock.release()
        if newer_only:
            self._taken_version = v
            self.takes += v > 0
        leaves, off = [], 0
        for shape, dtype in self._params_spec:
            n = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            leaves.append(raw[off:off + n].view(dtype).reshape(shape))
            off += n
        return v, jax.device_put(jax.tree_util.tree_unflatten(self._params_def, leaves))

    def params(self):
        return self.latest(newer_only=False)[1]

    # -- counters and commands ------------------------------------------------------------------------------
    @property
    def consumed(self) -> int:
        return int(self._ch["consumed"].value)

    @property
    def updates(self) -> int:
        return int(self._ch["updates"].value) if self.proc is not None else 0

    @property
    def inserted(self) -> int:
        return int(self._ch["inserted"].value) if self.proc is not None else 0

    @property
    def replay_size(self) -> int:
        return int(self._ch["replay_size"].value) if self.proc is not None else 0

    @property
    def last_metrics(self) -> dict:
        if not self._closed and self.proc is not None and self.proc.is_alive():
            try:
                self._metrics = dict(self._ask(("metrics",), "metrics")[1])
            except LearnerProcessDied as err:
                log.warning("learner metrics unavailable: %s", err)
        return dict(self._metrics)

    def snapshot(self) -> dict:
        s = self._ask(("snapshot",), "snapshot")[1]
        rp = s["replay"]
        replay = R.ReplayState(R.Transition(*rp["data"]), rp["ptr"], rp["size"], rp["inserted"], rp["refused"])
        state = jax.tree_util.tree_unflatten(self._state_def, s["state"])
        return {"state": state, "replay": replay, "key": s["key"], "updates": s["updates"], "inserted": s["inserted"],
                "consumed": s["consumed"]}

    def drain(self, until: int, timeout_s: float) -> tuple[int, int]:
        msg = self._ask(("drain", int(until), float(timeout_s)), "drained", timeout_s + self.reply_timeout_s)
        return int(msg[1]), int(msg[2])

    def hold(self) -> None:
        """Stop the child's updates and wait (at most ``reply_timeout_s``) until it is between two steps."""
        if self.proc is None:
            return
        self._ch["hold"].value = 1
        deadline = time.monotonic() + self.reply_timeout_s
        while not self._ch["held"].value and self.proc.exitcode is None and time.monotonic() < deadline:
            time.sleep(0.005)

    def set(self, name: str, value: int) -> None:
        self._ch[name].value = int(value)

    def get(self, name: str) -> int:
        return int(self._ch[name].value)


class _SharedParams:
    """The collector's view of the child's latest-only parameters (``LatestQueue``'s ``get`` / counters)."""

    def __init__(self, proc: LearnerProcess):
        self.proc = proc

    def get(self, timeout: float | None = 0.0):
        return self.proc.latest()

    @property
    def version(self) -> int:
        return self.proc.version

    @property
    def dropped(self) -> int:  # sets published (version 0 is the initial one) that the collector never took
        return max(0, self.proc.version - self.proc.takes)


# ---------------------------------------------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------------------------------------------
class ProcessAsyncLoop(AsyncLoop):
    """:class:`~findjax.robot.learner.AsyncLoop` with the learner in a child process (see the module doc). The
    child starts here (its start-up, up to ``learner.start_timeout_s``, happens before :meth:`run`); one
    :meth:`run` per loop (the child holds still after it); call :meth:`close` when done (after the last
    :meth:`snapshot`)."""

    def __init__(self, env: EnvironmentSide, learner: LearnerProcess, config: AsyncConfig = AsyncConfig(),
                 on_episode=None, after_episode=None):
        super().__init__(env, learner, config, on_episode=on_episode, after_episode=after_episode)
        self._sent: deque = deque()  # (seq, transition) sent and not yet reported in the replay
        self._sent_lock = threading.Lock()
        learner.start(config)
        self.params_queue = _SharedParams(learner)

    def _emit(self, tr: R.Transition) -> None:
        with self._cond:
            seq = self.enqueued
            self.enqueued += 1
        tr = R.Transition(*(np.asarray(x) for x in tr))
        with self._sent_lock:
            self._sent.append((seq, tr))
        self.learner.put((seq, tr))

    def _sync(self) -> int:
        c = self.learner.consumed
        with self._cond:
            if c != self.consumed:
                self.consumed = c
                self._cond.notify_all()
        with self._sent_lock:
            while self._sent and self._sent[0][0] < c:
                self._sent.popleft()
        return c

    def _learner_loop(self) -> None:  # the watch thread: liveness, counters, the end of the run
        P = self.learner
        try:
            P.set("max_updates", -1 if self._targets.get("updates") is None else self._targets["updates"])
            P.set("go", 1)
            while not self.stop_event.is_set():
                P.check_alive()
                c = self._sync()
                if self._collector_done.is_set():
                    P.set("draining", 1)
                    with self._cond:
                        if c >= self.enqueued:
                            break  # the collector is done and everything it collected is in the replay
                if P.get("reached"):
                    self._finished.set()
                    if self._collector_done.is_set():
                        break
                self.stop_event.wait(self.config.poll_s)
        except BaseException as err:  # noqa: BLE001 - surfaced in the main thread by run()
            self._fail("learner", err)
        finally:
            P.set("hold", 1)  # no updates after the run (run() waits for the child to settle)
            self._finished.set()

    def _join(self) -> None:
        try:
            super()._join()
        finally:
            self.learner.hold()  # the child between two steps: the summary and snapshots see its final state
            self._sync()

    def snapshot(self) -> dict:
        """As :meth:`AsyncLoop.snapshot`, from the child (numpy arrays) plus the transitions it has not taken."""
        snap = self.learner.snapshot()
        c = snap.pop("consumed")
        with self._sent_lock:
            snap["pending"] = [tr for seq, tr in self._sent if seq >= c]
        return snap

    def preload(self, rows) -> None:
        for tr in rows:
            self._emit(tr)

    def drain(self, timeout_s: float | None = None) -> int:
        """Have the child insert everything sent so far into the replay (no updates); returns how many."""
        self.learner.hold()
        with self._cond:
            until = self.enqueued
        n, _ = self.learner.drain(until, self.config.join_timeout_s if timeout_s is None else timeout_s)
        self._sync()
        return n

    def close(self) -> None:
        self.learner.close()
