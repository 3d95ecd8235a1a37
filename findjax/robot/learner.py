"""FIND's asynchronous mode: a collector thread and a learner thread, as the paper runs it on the robot.

    learner = LearnerSide(learner_cfg, hparams, capacity=..., min_replay=...)
    env = SimEnvSide(learner_cfg, hparams)            # or findjax.robot.loop.RobotEnvSide(...)
    summary = AsyncLoop(env, learner, AsyncConfig(max_ahead=2000)).run(episodes=20)

Threads and queues:

- the **collector** runs whole episodes on the environment side (:class:`EnvironmentSide`) with the newest
  parameters it holds; every transition the episode produces goes, in order, into an unbounded FIFO
  (``queue.Queue``). Before each episode it takes the newest parameters from the latest-only queue, if any came;
- the **learner** takes transitions out of the FIFO in order and inserts them host-side into the replay buffer
  (fixed-size, padded, one jitted insert program), then runs one jitted ``learner.update`` (``cfg.utd`` critic
  updates) and publishes its parameters (device arrays: immutable, and the update does not donate its inputs,
  so a published set stays valid while the learner moves on) into a :class:`LatestQueue` of size 1: a newer set
  replaces an unread older one.
  Before ``min_replay`` transitions it only drains the FIFO; from then on it takes at most ``steps_per_update``
  new transitions per update (the update-to-data ratio), and keeps updating on the replay when none arrive;
- "ahead" = transitions the collector put into the FIFO minus transitions the learner has taken out of it. At
  the end of each episode, while the collector is more than ``max_ahead`` (the paper's 2000) env steps ahead, it
  waits; so every episode starts at most ``max_ahead`` ahead (within an episode it may run further);
- shutdown: a stop event, checked by both threads between steps; :meth:`AsyncLoop.run` returns when the requested
  number of episodes / env steps / updates is reached (the learner first drains what is still queued, so nothing
  collected is lost), joins both threads with ``join_timeout_s`` and calls ``env.safe_stop()``. An exception in
  either thread stops both and is re-raised in the calling thread (the original exception, with a note naming the
  thread); a thread that does not end within the timeout raises :class:`ThreadJoinTimeout`. Ctrl-C
  (``KeyboardInterrupt``) in the calling thread stops both threads, holds the environment still, and propagates.
  After a stop, :meth:`AsyncLoop.drain` inserts what is still queued into the replay;
- checkpoints: :meth:`AsyncLoop.snapshot` takes the learner's state, replay, key and the queued transitions
  between two learner steps (``learner_lock``); ``after_episode(loop, records)`` runs in the collector thread after
  each episode; :meth:`AsyncLoop.preload` queues a resumed run's transitions before the threads start.

``findjax.robot.learner_process.ProcessAsyncLoop`` is this loop with the learner in its own process (what
``findjax robot`` uses): the same collector, FIFO order, latest-only parameters and pause rule.

The environment side decides what an "episode" is and what a transition holds: :class:`SimEnvSide` (here) drives
one or a few MJX workspaces through the reset-free loop of ``findjax.agent.loop`` (the default imperfect base
policy, the gated residual policy, the exact oracle judge and the curriculum, all inside one jitted chunk);
``findjax.robot.loop.RobotEnvSide`` drives a :class:`~findjax.adapters.robot.Robot` with the pi0.5 client
and the VLM agent.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol, runtime_checkable

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from findjax.rl import replay as R
from findjax.rl.config import Hparams, LearnerConfig
from findjax.rl.redq import make_learner
from findjax.train.encoding import learner_encoder

log = logging.getLogger(__name__)

Emit = Callable[[R.Transition], None]


class ThreadJoinTimeout(RuntimeError):
    """A collector or learner thread did not end within ``AsyncConfig.join_timeout_s`` after the stop."""


@runtime_checkable
class EnvironmentSide(Protocol):
    """What the collector drives. ``run_episode`` runs (at least) one episode with ``params`` (host pytree of the
    learner's ``LearnerParams``), calls ``emit(transition)`` for each transition in order (a
    :class:`~findjax.rl.replay.Transition` of numpy arrays without a batch axis), returns one record (a dict) per
    episode that ended, and returns early when ``stop`` is set. ``safe_stop`` holds the environment still."""

    def run_episode(self, params: Any, emit: Emit, stop: threading.Event) -> Sequence[dict]: ...

    def safe_stop(self) -> None: ...


class LatestQueue:
    """A latest-only queue of size 1: ``put`` replaces an unread item; ``get`` returns the newest unread item
    as ``(version, item)`` (``None`` if nothing new came within ``timeout``). ``dropped`` counts replaced items."""

    def __init__(self):
        self._cond = threading.Condition()
        self._item: Any = None
        self._version = 0
        self._taken = 0
        self.dropped = 0

    def put(self, item: Any) -> int:
        with self._cond:
            if self._version > self._taken:
                self.dropped += 1
            self._item = item
            self._version += 1
            self._cond.notify_all()
            return self._version

    def get(self, timeout: float | None = 0.0) -> tuple[int, Any] | None:
        with self._cond:
            if self._version <= self._taken and timeout:
                self._cond.wait_for(lambda: self._version > self._taken, timeout)
            if self._version <= self._taken:
                return None
            self._taken = self._version
            return self._version, self._item

    @property
    def version(self) -> int:
        return self._version


class AsyncConfig(NamedTuple):
    max_ahead: int = 2000  # env steps the collector may be ahead of the learner's consumption (the paper's 2000)
    steps_per_update: int = 1  # new transitions the learner takes per update, at most (after warm-up)
    publish_every: int = 1  # learner updates between parameter publications
    join_timeout_s: float = 30.0
    poll_s: float = 0.02  # how often blocked threads look at the stop event


# ---------------------------------------------------------------------------------------------------------------
# learner side: replay (host-side insertion) + jitted REDQ updates
# ---------------------------------------------------------------------------------------------------------------
def stack_transitions(rows: Sequence[R.Transition]) -> R.Transition:
    """[n] numpy Transition from n per-step rows (field by field)."""
    return R.Transition(*(np.stack([np.asarray(r[i]) for r in rows]) for i in range(len(R.Transition._fields))))


class LearnerSide:
    """The learner thread's state: online replay, optional offline (demonstration) replay, REDQ learner state.

    ``insert(rows)`` appends host rows through one jitted insert of ``insert_chunk`` rows (padded, masked);
    ``update()`` runs one jitted ``learner.update`` on mixed batches (``hparams.offline_fraction`` of offline rows
    when an offline buffer with data is given, else online only). ``params()`` gives the current parameters (on
    device, no copy); ``last_metrics`` the last update's metrics, fetched to host when read.
    """

    def __init__(self, cfg: LearnerConfig, hparams: Hparams, *, capacity: int = 100_000, min_replay: int | None = None,
                 insert_chunk: int = 64, seed: int = 0, offline: R.ReplayState | None = None,
                 spec: R.Transition | None = None):
        if insert_chunk < 1:
            raise ValueError(f"LearnerSide.insert_chunk must be >= 1, got {insert_chunk}")
        self.cfg, self.hparams = cfg, hparams
        self.min_replay = cfg.batch_size if min_replay is None else int(min_replay)
        if self.min_replay < 1:
            raise ValueError(f"LearnerSide.min_replay must be >= 1, got {min_replay}")
        self.insert_chunk = int(insert_chunk)
        encoder = learner_encoder(cfg)
        self.learner = make_learner(cfg, encoder=encoder)
        self.spec = R.spec_from_config(cfg, encoder) if spec is None else spec
        self.online = R.init(self.spec, int(capacity))
        self.offline = R.init(self.spec, 1) if offline is None else offline
        key = jax.random.PRNGKey(seed)
        self._key, k_init = jax.random.split(key)
        self.state = jax.jit(self.learner.init)(k_init, hparams)
        self.updates = 0
        self.inserted = 0
        self._metrics = None
        self._insert = jax.jit(R.insert)
        batch_size = cfg.batch_size
        learner = self.learner

        def update(state, offline, online, key, hp):
            hp = hp._replace(offline_fraction=jnp.where(offline.size > 0, hp.offline_fraction, 0.0))
            return learner.update(state, R.make_batch_fn(offline, online, batch_size, hp.offline_fraction), key, hp)

        self._update = jax.jit(update)

    @property
    def replay_size(self) -> int:
        return int(self.online.size)

    def ready(self) -> bool:
        return self.inserted >= self.min_replay

    def insert(self, rows: Sequence[R.Transition]) -> None:
        n, c = len(rows), self.insert_chunk
        for i in range(0, n, c):
            part = list(rows[i:i + c])
            m = len(part)
            batch = stack_transitions(part)
            if m < c:  # pad to the one compiled size; the padding rows are masked out
                batch = R.Transition(*(np.concatenate([x, np.zeros((c - m,) + x.shape[1:], x.dtype)]) for x in batch))
            batch = R.Transition(*(np.asarray(x, s.dtype) for x, s in zip(batch, self.spec)))
            valid = np.arange(c) < m
            self.online = self._insert(self.online, batch, valid)
            self.inserted += m

    def warm(self) -> None:
        """Compile the insert and update programs now (one call each, results discarded; nothing changes)."""
        c = self.insert_chunk
        zeros = R.Transition(*(np.zeros((c,) + tuple(x.shape), x.dtype) for x in self.spec))
        jax.block_until_ready(self._insert(self.online, zeros, np.zeros(c, bool)))
        jax.block_until_ready(self._update(self.state, self.offline, self.online, self._key, self.hparams))

    def update(self) -> dict:
        self._key, k = jax.random.split(self._key)
        self.state, metrics = self._update(self.state, self.offline, self.online, k, self.hparams)
        self.updates += 1
        self._metrics = metrics  # left on the device: fetching every update would stall the learner thread
        return metrics

    @property
    def last_metrics(self) -> dict[str, float]:
        if self._metrics is None:
            return {}
        return {k: float(v) for k, v in jax.device_get(self._metrics).items()}

    def params(self):
        """The current parameters (device arrays; no copy: nothing donates or mutates them)."""
        return self.state.params


# ---------------------------------------------------------------------------------------------------------------
# the two threads
# ---------------------------------------------------------------------------------------------------------------
class AsyncLoop:
    """Collector + learner threads around an environment side and a :class:`LearnerSide` (see the module doc)."""

    def __init__(self, env: EnvironmentSide, learner: LearnerSide, config: AsyncConfig = AsyncConfig(),
                 on_episode: Callable[[dict], None] | None = None,
                 after_episode: Callable[["AsyncLoop", Sequence[dict]], None] | None = None):
        if config.max_ahead < 0 or config.steps_per_update < 1 or config.publish_every < 1:
            raise ValueError(f"AsyncConfig: max_ahead >= 0, steps_per_update >= 1, publish_every >= 1; got {config}")
        self.env, self.learner, self.config = env, learner, config
        self.on_episode = on_episode
        self.transitions: queue.Queue = queue.Queue()
        self.params_queue = LatestQueue()
        self.stop_event = threading.Event()
        self._collector_done = threading.Event()
        self._finished = threading.Event()
        self._cond = threading.Condition()
        self._errors: list[tuple[str, BaseException]] = []
        self.enqueued = 0  # transitions the collector put into the FIFO (its env steps)
        self.consumed = 0  # transitions the learner took out of it
        self.episodes: list[dict] = []
        self.param_versions: list[int] = []  # version of the parameters each collector episode ran with
        self.ahead_at_episode_start: list[int] = []
        self.pauses = 0
        self._targets: dict[str, int | None] = {}
        self._threads: list[threading.Thread] = []
        self.learner_lock = threading.Lock()  # held by the learner thread around each insert / update / publish
        self.after_episode = after_episode

    # -- helpers --------------------------------------------------------------------------------------------------
    @property
    def ahead(self) -> int:
        with self._cond:
            return self.enqueued - self.consumed

    def _fail(self, name: str, err: BaseException) -> None:
        with self._cond:
            self._errors.append((name, err))
            self._cond.notify_all()
        log.error("async loop: %s thread failed: %s: %s", name, type(err).__name__, err)
        self.stop_event.set()
        self._finished.set()

    def _emit(self, tr: R.Transition) -> None:
        with self._cond:
            seq = self.enqueued
            self.enqueued += 1
        self.transitions.put((seq, tr))

    def _target_reached(self) -> bool:
        t = self._targets
        return ((t.get("episodes") is not None and len(self.episodes) >= t["episodes"])
                or (t.get("env_steps") is not None and self.enqueued >= t["env_steps"]))

    # -- collector ------------------------------------------------------------------------------------------------
    def _collector(self, params0) -> None:
        try:
            version, params = 0, params0
            cfg = self.config
            while not self.stop_event.is_set():
                got = self.params_queue.get(timeout=0.0)
                if got is not None:
                    version, params = got
                with self._cond:
                    self.ahead_at_episode_start.append(self.enqueued - self.consumed)
                self.param_versions.append(version)
                records = self.env.run_episode(params, self._emit, self.stop_event)
                for rec in records:
                    rec = dict(rec, param_version=version)
                    self.episodes.append(rec)
                    if self.on_episode is not None:
                        self.on_episode(rec)
                if records and self.after_episode is not None:
                    self.after_episode(self, records)
                if self._target_reached():
                    break
                # the pause rule: at the end of an episode, wait while more than max_ahead steps ahead
                with self._cond:
                    if self.enqueued - self.consumed > cfg.max_ahead:
                        self.pauses += 1
                        log.info("collector: %d steps ahead of the learner (max %d): waiting",
                                 self.enqueued - self.consumed, cfg.max_ahead)
                    while self.enqueued - self.consumed > cfg.max_ahead and not self.stop_event.is_set():
                        self._cond.wait(cfg.poll_s)
        except BaseException as err:  # noqa: BLE001 - surfaced in the main thread by run()
            self._fail("collector", err)
        finally:
            self._collector_done.set()

    # -- learner --------------------------------------------------------------------------------------------------
    def _take(self, limit: int | None, wait: bool) -> list[R.Transition]:
        rows, seqs = [], []
        while limit is None or len(rows) < limit:
            try:
                seq, tr = self.transitions.get(timeout=self.config.poll_s) if (wait and not rows) else \
                    self.transitions.get_nowait()
            except queue.Empty:
                break
            rows.append(tr)
            seqs.append(seq)
        if rows:
            if seqs != list(range(seqs[0], seqs[0] + len(seqs))):
                raise RuntimeError(f"transition FIFO out of order: {seqs}")
            self.learner.insert(rows)
            with self._cond:
                self.consumed += len(rows)
                self._cond.notify_all()
        return rows

    def _learner_loop(self) -> None:
        try:
            cfg, L = self.config, self.learner
            max_updates = self._targets.get("updates")
            since_publish = 0
            while not self.stop_event.is_set():
                draining = self._collector_done.is_set()
                if not L.ready() or draining:
                    if not draining and self.transitions.empty():
                        time.sleep(cfg.poll_s)
                        continue
                    with self.learner_lock:
                        rows = self._take(None, wait=False)
                    if draining and not rows and self.transitions.empty():
                        break  # the collector is done and everything it collected is in the replay
                    if not L.ready():
                        continue
                else:
                    with self.learner_lock:
                        self._take(cfg.steps_per_update, wait=False)
                if max_updates is not None and L.updates >= max_updates:
                    self._finished.set()
                    if self._collector_done.is_set():
                        break
                    time.sleep(cfg.poll_s)
                    continue
                with self.learner_lock:
                    L.update()
                    since_publish += 1
                    if since_publish >= cfg.publish_every:
                        self.params_queue.put(L.params())
                        since_publish = 0
        except BaseException as err:  # noqa: BLE001 - surfaced in the main thread by run()
            self._fail("learner", err)
        finally:
            self._finished.set()

    # -- checkpoints ----------------------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """A consistent view for a checkpoint: the learner's state, replay and key, its counters, and every
        transition collected but not yet in the replay (in order). The arrays are immutable device arrays: the
        learner goes on while they are written. Call between episodes (from the collector or after the run)."""
        L = self.learner
        with self.learner_lock:
            with self.transitions.mutex:
                pending = [tr for _, tr in self.transitions.queue]
            return {"state": L.state, "replay": L.online, "key": L._key, "updates": L.updates,
                    "inserted": L.inserted, "pending": pending}

    def preload(self, rows: Sequence[R.Transition]) -> None:
        """Queue transitions collected before this loop started (a resumed run's), ahead of any new ones."""
        for tr in rows:
            self._emit(tr)

    def drain(self) -> int:
        """After :meth:`run`: insert every transition still queued into the replay (no updates); returns how many."""
        with self.learner_lock:
            return len(self._take(None, wait=False))

    def close(self) -> None:
        """Nothing to release (the threads end with :meth:`run`); ``ProcessAsyncLoop.close`` stops its process."""

    # -- driver ---------------------------------------------------------------------------------------------------
    def run(self, episodes: int | None = None, env_steps: int | None = None, updates: int | None = None,
            timeout_s: float | None = None) -> dict:
        """Run both threads until ``episodes`` episodes / ``env_steps`` transitions were collected (then the learner
        drains the FIFO), or ``updates`` learner updates ran, or ``timeout_s`` passed. Returns a summary dict."""
        if episodes is None and env_steps is None and updates is None and timeout_s is None:
            raise ValueError("AsyncLoop.run: give episodes, env_steps, updates or timeout_s")
        self._targets = {"episodes": episodes, "env_steps": env_steps, "updates": updates}
        params0 = self.learner.params()
        col = threading.Thread(target=self._collector, args=(params0,), name="findjax-collector", daemon=True)
        lrn = threading.Thread(target=self._learner_loop, name="findjax-learner", daemon=True)
        self._threads = [col, lrn]
        t0 = time.monotonic()
        lrn.start()
        col.start()
        interrupted = False
        try:
            while not self._finished.is_set():
                if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                    break
                self._finished.wait(self.config.poll_s * 5)
        except KeyboardInterrupt:
            interrupted = True
            log.warning("async loop: interrupted, stopping both threads")
        finally:
            # a normal end (targets met) has both threads finishing on their own; anything else stops them
            if interrupted or self._errors or not self._collector_done.is_set() or updates is not None:
                self.stop_event.set()
            self._join()
            self.env.safe_stop()
        if self._errors:
            name, err = self._errors[0]
            err.add_note(f"(raised in the async loop's {name} thread)")
            raise err
        if interrupted:
            raise KeyboardInterrupt
        return self.summary(time.monotonic() - t0)

    def _join(self) -> None:
        deadline = time.monotonic() + self.config.join_timeout_s
        for th in self._threads:
            th.join(max(0.0, deadline - time.monotonic()))
        alive = [th.name for th in self._threads if th.is_alive()]
        if alive:
            self.stop_event.set()
            raise ThreadJoinTimeout(f"thread(s) {alive} did not stop within {self.config.join_timeout_s:g} s")

    def summary(self, wall_s: float | None = None) -> dict:
        L = self.learner
        return {
            "episodes": len(self.episodes), "env_steps": self.enqueued, "consumed": self.consumed,
            "queued": self.enqueued - self.consumed, "updates": L.updates, "replay_size": L.replay_size,
            "param_versions": list(self.param_versions), "params_published": self.params_queue.version,
            "params_dropped": self.params_queue.dropped, "pauses": self.pauses,
            "max_ahead_at_episode_start": max(self.ahead_at_episode_start, default=0),
            "learner": dict(L.last_metrics), "wall_s": None if wall_s is None else round(wall_s, 3),
        }


# ---------------------------------------------------------------------------------------------------------------
# environment side (a): one or a few simulated workspaces through findjax's reset-free loop
# ---------------------------------------------------------------------------------------------------------------
class SimEnvSide:
    """A faithful single-robot run in simulation: ``num_workspaces`` MJX workspaces (1 = the paper's one robot)
    through ``findjax.agent.loop`` with the default imperfect base policy, the gated residual policy (exploring),
    the exact oracle judge (noise per ``loop_params``) and the curriculum; ``chunk_steps`` control steps per jitted
    call. An "episode" for the collector ends with the first chunk in which some workspace's episode ended (with
    several workspaces the others pause mid-episode meanwhile; simulated time does not pass while paused).

    Transitions are those of ``findjax.train.fused``: obs = z, proprio from z, the judge's verdict as the reward at
    the episode's last step, done there, next base action known one step later (held per workspace across chunks).
    """

    def __init__(self, learner_cfg: LearnerConfig, hparams: Hparams, *, num_workspaces: int = 1,
                 chunk_steps: int = 25, seed: int = 0, loop_params=None, imperfection=None, layout=None, ws=None,
                 curriculum=None, window: int | None = None):
        from findjax.agent import curriculum as C
        from findjax.agent.loop import LoopParams, make_loop
        from findjax.policy.base import Imperfection, make_base_policy
        from findjax.policy.residual import make_residual_policy
        from findjax.sim import scene as L
        from findjax.sim.features import proprio_from_z
        from findjax.sim.layouts import LayoutConfig
        from findjax.sim.workspace import Workspace

        if learner_cfg.encoder != "state":
            raise ValueError(f"SimEnvSide: learner_cfg.encoder must be 'state' (z observations), got "
                             f"{learner_cfg.encoder!r}")
        if chunk_steps < 1 or num_workspaces < 1:
            raise ValueError(f"SimEnvSide: chunk_steps and num_workspaces must be >= 1, got {chunk_steps}, "
                             f"{num_workspaces}")
        self.W, self.T = int(num_workspaces), int(chunk_steps)
        self.hparams = hparams
        self.loop_params = LoopParams() if loop_params is None else loop_params
        ws = Workspace() if ws is None else ws
        self.ws = ws
        policy = make_residual_policy(make_learner(learner_cfg, encoder=learner_encoder(learner_cfg)))
        base_reset, base_act = make_base_policy(Imperfection() if imperfection is None else imperfection)

        def action_fn(a_base, z, task, key, params, hp):
            a_exec, _ = policy.act(params, z, proprio_from_z(z), jnp.maximum(task, 0), a_base, key, hp, True)
            return a_exec

        loop_init, loop_step = make_loop(ws, self.W, base_reset, base_act,
                                         layout=LayoutConfig() if layout is None else layout,
                                         window=C.DEFAULT_WINDOW if window is None else window,
                                         action_fn=action_fn)

        def chunk(state, key, lp, params, hp):
            def body(st, k):
                st, ev, (z, a_base, a_exec, z_post) = loop_step(st, k, lp, params, hp)
                return st, (z, a_base, a_exec, z_post, ev)

            return jax.lax.scan(body, state, jax.random.split(key, self.T))

        self._chunk = jax.jit(chunk)
        ee, g = L.EE_POS, L.GRIPPER_OPENING
        self._proprio_from_z = lambda z: np.concatenate([z[..., ee], z[..., g:g + 1]], axis=-1)
        key = jax.random.PRNGKey(seed)
        self._key, k0 = jax.random.split(key)
        self.state = jax.jit(loop_init)(k0, self.loop_params, curriculum)
        self._pending: list[R.Transition | None] = [None] * self.W
        self.steps = 0
        self.episode_index = 0

    @property
    def curriculum(self):
        return self.state.curriculum

    def run_episode(self, params, emit: Emit, stop: threading.Event) -> list[dict]:
        records: list[dict] = []
        while not records and not stop.is_set():
            self._key, k = jax.random.split(self._key)
            self.state, out = self._chunk(self.state, k, self.loop_params, params, self.hparams)
            z, a_base, a_exec, z_post, ev = jax.device_get(out)
            for t in range(self.T):
                for w in range(self.W):
                    p = self._pending[w]
                    if p is not None:
                        emit(p._replace(next_base_action=np.asarray(a_base[t, w], np.float32)))
                        self._pending[w] = None
                    task = int(ev.task[t, w])
                    ended = bool(ev.ended[t, w])
                    if task >= 0:
                        zt, zp = z[t, w], z_post[t, w]
                        tr = R.Transition(
                            obs=zt.astype(np.float32), proprio=self._proprio_from_z(zt).astype(np.float32),
                            task=np.int32(task), base_action=a_base[t, w].astype(np.float32),
                            action=a_exec[t, w].astype(np.float32),
                            reward=np.float32(ev.reward[t, w] * ended), done=np.float32(ended),
                            next_obs=zp.astype(np.float32), next_proprio=self._proprio_from_z(zp).astype(np.float32),
                            next_base_action=a_base[t, w].astype(np.float32))
                        if ended:  # complete now: nothing bootstraps across an episode's end
                            emit(tr)
                        else:
                            self._pending[w] = tr
                    self.steps += 1
                    if ended:
                        records.append({
                            "episode": self.episode_index, "workspace": w, "task": task,
                            "success": bool(ev.success[t, w]), "reward": float(ev.reward[t, w]),
                            "steps": int(ev.ep_len[t, w]), "intervention": bool(ev.intervention[t, w]),
                            "category": int(ev.category[t, w]),
                        })
                        self.episode_index += 1
        return records

    def safe_stop(self) -> None:
        """Nothing to hold still in simulation."""
