"""``findjax robot``: FIND's loop on a robot (real, or :class:`~findjax.robot.sim_robot.SimRobot`).

Per episode (the collector thread of :mod:`findjax.robot.learner`, through :class:`RobotEnvSide`):

1. the person's pending commands are handled (interventions, pause, quit; see :class:`InterventionChannel`);
2. the exterior camera's image is the *pre* image; the VLM agent selects the feasible tasks from it
   (``findjax.adapters.vlm``; an invalid answer falls back to the last valid set; with none, or with nothing
   feasible, the robot holds still and waits for a person);
3. the curriculum (``findjax.agent.curriculum``: per-task windows of the last K judged outcomes, w = max(eps, 1-p),
   infeasible tasks masked) draws the task;
4. rollout for at most ``max_steps`` control steps: pi0.5 over the openpi protocol is the frozen base policy
   (``ChunkedPolicy``: one query per ``open_loop_horizon`` steps of a chunk, per the client's config), the learner's
   residual policy adds its gated correction (``findjax.policy.residual``, exploring), and every command passes the
   safety limits (``findjax.adapters.robot.apply_safety``: residual bound, workspace box, joint and velocity
   limits) before it reaches the robot;
5. the robot goes home (a clear view), the exterior image is the *post* image, the VLM judges (pre, post,
   instruction); a valid verdict is the sparse reward of the episode's last transition and enters the curriculum;
   an **unjudged** episode (no valid verdict after the retries) stays out of both: its transitions are not sent
   to the learner and it is never counted as a failure;
6. the episode is logged: one line in ``audit.jsonl`` (task, feasible set, verdict, reasons, raw answers'
   validity, latencies of every VLM and policy call, safety engagements, policy outages, pre/post image files
   under ``images/``, intervention), one LeRobot v3.0 episode in ``dataset/`` (``findjax.io.lerobot``, committed
   before the next episode starts), and the Table-1 arrays in ``episodes.npz`` (``findjax stats out/episodes.npz``).

Every step is paced to the robot's control period (``control_period_s``; the episode's periods are audited).

A lost policy server (``PolicyServerLost`` after the client's own re-sends and reconnects): the robot is stopped
and held still, the loop reconnects with exponential backoff (``reconnect_backoff_s`` doubling up to
``reconnect_backoff_max_s``) and resumes the same episode with a fresh chunk; after ``policy_outage_s`` without an
answer (counted from the first unanswered request: a server that accepts connections and never answers counts)
it gives up: a ``gave_up`` audit line and ``PolicyServerLost`` from :func:`run_robot`, the robot stopped and the
run checkpointed. An outage the client absorbs in its own retries is audited as ``policy_retried`` with its length.
A policy-server error frame or a malformed reply ends the episode early (logged; the verdict is still asked for).
A person who does not answer within ``wait_for_person_s``: ``gave_up`` and :class:`NeedsPerson`, checkpointed.
Commands still pending after the last episode are recorded (an intervention reaches the audit and Table 1).
Ctrl-C or ``q``: both threads stop, the robot is stopped, every collected transition goes into the replay, the
run is checkpointed and the dataset and logs are closed; :func:`run_robot` returns with ``interrupted`` /
``quit``. Checkpoints and ``resume=True``: :mod:`findjax.robot.checkpoint`.
"""
from __future__ import annotations

import json
import logging
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from findjax.adapters.openpi import PolicyProtocolError, PolicyServerError, PolicyServerLost
from findjax.adapters.robot import SafeRobot, SafetyLimits
from findjax.agent import curriculum as C
from findjax.tasks import ROBOT_CATEGORIES
from findjax.io.atomic import atomic_write
from findjax.rl import replay as R
from findjax.rl.config import LearnerConfig, droid_joint_velocity_space, ee_pose_space
from findjax.tasks import NUM_TASKS, TASKS

log = logging.getLogger(__name__)

OBS_MODES = ("proprio", "image")


# ---------------------------------------------------------------------------------------------------------------
# the person's commands
# ---------------------------------------------------------------------------------------------------------------
class Command(NamedTuple):
    kind: str  # "intervene", "resume", "pause", "quit"
    category: int | None = None  # intervene: index into ROBOT_CATEGORIES
    note: str = ""
    time: float = 0.0


COMMAND_HELP = (
    "commands (one per line): 'i CAT [note]' / 'intervene CAT [note]' = a scene-recovery intervention, CAT = "
    + ", ".join(f"{i} ({c})" for i, c in enumerate(ROBOT_CATEGORIES))
    + "; 'r' / 'resume' = scene fixed, go on; 'p' / 'pause' = hold after this episode; 'q' / 'quit' = stop cleanly"
)


def parse_command(line: str) -> Command | None:
    """A command from one line of text (``None`` for a blank line); ValueError with the help text otherwise."""
    parts = line.strip().split(maxsplit=2)
    if not parts:
        return None
    word = parts[0].lower()
    now = time.time()
    if word in ("i", "intervene", "intervention"):
        if len(parts) < 2:
            raise ValueError(f"intervention without a category. {COMMAND_HELP}")
        cat = parts[1].lower()
        if cat.isdigit() and int(cat) < len(ROBOT_CATEGORIES):
            idx = int(cat)
        else:
            hits = [i for i, c in enumerate(ROBOT_CATEGORIES) if c.startswith(cat) or cat in c.split()]
            if len(hits) != 1:
                raise ValueError(f"unknown intervention category {parts[1]!r}. {COMMAND_HELP}")
            idx = hits[0]
        return Command("intervene", idx, parts[2] if len(parts) > 2 else "", now)
    kinds = {"r": "resume", "resume": "resume", "p": "pause", "pause": "pause", "q": "quit", "quit": "quit"}
    if word in kinds:
        return Command(kinds[word], None, " ".join(parts[1:]), now)
    raise ValueError(f"unknown command {line.strip()!r}. {COMMAND_HELP}")


class InterventionChannel:
    """Commands from a person: :meth:`post` (tests, other code), a stdin reader thread (:meth:`start_stdin`) and/or
    a command file that is followed like ``tail -f`` (:meth:`watch_file`: append lines to it from any terminal).
    Bad lines are logged with the help text and ignored."""

    def __init__(self):
        self._q: queue.Queue[Command] = queue.Queue()
        self._stop = threading.Event()
        self.rejected: list[str] = []

    def post(self, line: str | Command) -> Command | None:
        try:
            cmd = line if isinstance(line, Command) else parse_command(line)
        except ValueError as err:
            log.warning("%s", err)
            self.rejected.append(str(line))
            return None
        if cmd is not None:
            self._q.put(cmd)
        return cmd

    def get(self, timeout: float | None = None) -> Command | None:
        try:
            return self._q.get(timeout=timeout) if timeout else self._q.get_nowait()
        except queue.Empty:
            return None

    def start_stdin(self, stream=None) -> threading.Thread:
        stream = sys.stdin if stream is None else stream

        def read():
            for line in stream:
                if self._stop.is_set():
                    break
                self.post(line)

        th = threading.Thread(target=read, name="findjax-stdin", daemon=True)
        th.start()
        return th

    def watch_file(self, path: str | os.PathLike, poll_s: float = 0.2) -> threading.Thread:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch()

        def follow():
            with open(path, encoding="utf-8") as f:
                buf = ""
                while not self._stop.is_set():
                    chunk = f.readline()
                    if not chunk:
                        self._stop.wait(poll_s)
                        continue
                    buf += chunk
                    if buf.endswith("\n"):
                        self.post(buf)
                        buf = ""

        th = threading.Thread(target=follow, name="findjax-commands", daemon=True)
        th.start()
        return th

    def close(self) -> None:
        self._stop.set()


# ---------------------------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------------------------
class RobotLoopConfig(NamedTuple):
    max_steps: int = 300  # control steps per episode (its time limit)
    obs_mode: str = "image"  # learner's observation: "image" (both views, resized) or "proprio" (state vector only)
    obs_image_size: tuple[int, int] = (64, 64)  # "image": views resized to this for the learner
    record_images: bool = True  # camera views in the LeRobot dataset (every frame)
    go_home: bool = True  # after each rollout, before the post image
    eps: float = C.DEFAULT_EPS
    use_curriculum: bool = True
    window: int = C.DEFAULT_WINDOW
    explore: bool = True  # sample the residual (training); False: its mean
    policy_outage_s: float = 300.0  # give up after this long without a policy server
    reconnect_backoff_s: float = 0.5
    reconnect_backoff_max_s: float = 8.0
    auto_recover: bool = False  # SimRobot only: no feasible task -> re-lay out the scene itself (category 1)
    sim_recover_on_intervention: bool = True  # SimRobot: an intervention command re-lays out the scene
    wait_for_person_s: float = 1800.0  # a person who does not answer within this: stop cleanly (NeedsPerson)
    checkpoint_every: int = 10  # episodes between learner checkpoints (episode files: every episode)
    control_period_s: float | None = None  # pace each step to this wall-clock period; None: the robot's
    # ``ctrl_dt`` (SimRobot: 0.02 s) if it has one; 0: unpaced
    fps: int | None = None  # dataset fps; None: from the robot's control period (SimRobot) or 15 (DROID)
    seed: int = 0


class NeedsPerson(RuntimeError):
    """The loop waited ``wait_for_person_s`` for a person who did not come."""


NEXT_STEP = {
    "PolicyServerLost": "the robot is held still and the run is checkpointed: bring the policy server back, then "
                        "run the same command with --resume",
    "NeedsPerson": "the robot is held still and the run is checkpointed: fix the scene, then run the same command "
                   "with --resume",
}


def robot_learner_config(obs_mode: str = "image", convention: str = "ee_pose", image_size=(64, 64),
                         **overrides) -> LearnerConfig:
    """The residual learner for the robot path: ``"image"`` = DrQ encoder over the two views + proprio (7 joints +
    gripper); ``"proprio"`` = identity encoder over [joints 7, gripper 1, ee pose 7]. Action space per convention."""
    if obs_mode not in OBS_MODES:
        raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
    space = ee_pose_space() if convention == "ee_pose" else droid_joint_velocity_space()
    if obs_mode == "image":
        kw = dict(encoder="image", image_shape=(2, int(image_size[0]), int(image_size[1]), 3), proprio_dim=8)
    else:
        kw = dict(encoder="identity", obs_dim=15, proprio_dim=0)
    kw.update(overrides)
    return LearnerConfig(action_space=space, **kw)


def _features(obs, mode: str, size) -> tuple[np.ndarray, np.ndarray]:
    state = np.concatenate([obs.joint_position, obs.gripper]).astype(np.float32)
    if mode == "proprio":
        return np.concatenate([state, np.asarray(obs.ee_pose, np.float32)]), np.zeros(0, np.float32)
    import cv2

    views = []
    for cam in ("exterior", "wrist"):
        img = np.asarray(obs.images[cam])
        if img.shape[:2] != tuple(size):
            img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)
        views.append(img)
    return np.stack(views).astype(np.uint8), state


def _period_stats(periods: list[float], nominal: float) -> dict:
    """Median / p99 / max of an episode's control periods (s), the nominal period and the periods over it by 10 %."""
    if not periods:
        return {"nominal_s": nominal, "steps": 0}
    x = np.asarray(periods)
    return {"nominal_s": nominal, "steps": int(x.size), "median_s": float(np.median(x)),
            "p99_s": float(np.quantile(x, 0.99)), "max_s": float(x.max()),
            "over_10pct": int((x > 1.1 * nominal).sum()) if nominal else None, "periods_s": x.round(6).tolist()}


def _repair_jsonl(path: Path) -> None:
    """Cut a JSON-lines file back to its last complete line (a write cut off by a kill)."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def _png(path: Path, img: np.ndarray) -> None:
    import cv2

    def write(tmp):
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(np.asarray(img)[..., ::-1]))
        if not ok:
            raise RuntimeError(f"{path}: could not encode the PNG")
        Path(tmp).write_bytes(buf.tobytes())

    atomic_write(path, write)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    return x


# ---------------------------------------------------------------------------------------------------------------
# the environment side
# ---------------------------------------------------------------------------------------------------------------
class RobotEnvSide:
    """A Robot + VLM agent + pi0.5 client as the collector's environment side (see the module docstring).

    ``robot``: anything with the Robot protocol. A robot with its own safety layer (``SimRobot``: ``act(action,
    base_action)`` returning the ``SafeAction``) is used directly; any other is wrapped in ``SafeRobot(limits)``.
    ``agent``: a ``VLMAgent`` (or anything with ``select_feasible`` / ``judge``). ``client``: an ``OpenPIClient``.
    """

    def __init__(self, robot, agent, client, learner_cfg: LearnerConfig, hparams, out: str | os.PathLike, *,
                 config: RobotLoopConfig = RobotLoopConfig(), channel: InterventionChannel | None = None,
                 limits: SafetyLimits | None = None, curriculum: C.CurriculumState | None = None,
                 resume: dict | None = None, checkpoints=None):
        from findjax.robot.sim_robot import SimRobot
        from findjax.io.lerobot import DatasetWriter
        from findjax.policy.residual import make_residual_policy
        from findjax.rl.redq import make_learner
        from findjax.train.encoding import learner_encoder

        if config.obs_mode not in OBS_MODES:
            raise ValueError(f"RobotLoopConfig.obs_mode must be one of {OBS_MODES}, got {config.obs_mode!r}")
        if config.max_steps < 1:
            raise ValueError(f"RobotLoopConfig.max_steps must be >= 1, got {config.max_steps}")
        if not all(isinstance(x, (int, float)) and x > 0 for x in (config.wait_for_person_s, config.policy_outage_s)):
            raise ValueError(f"RobotLoopConfig.wait_for_person_s and policy_outage_s must be > 0 (every wait is "
                             f"bounded), got {config.wait_for_person_s}, {config.policy_outage_s}")
        self.cfg = config
        self.robot = robot
        self.is_sim = isinstance(robot, SimRobot)
        self.safe = robot if self.is_sim else SafeRobot(robot, limits or SafetyLimits(), client.action_convention)
        self.agent, self.client = agent, client
        self.policy = client.chunked()
        self.hparams = hparams
        self.channel = channel or InterventionChannel()
        self.out = Path(out)
        (self.out / "images").mkdir(parents=True, exist_ok=True)
        self.audit_path = self.out / "audit.jsonl"
        if resume is not None:
            _repair_jsonl(self.audit_path)
        self._audit = open(self.audit_path, "a", encoding="utf-8")
        fps = config.fps or (int(round(1.0 / robot.ctrl_dt)) if hasattr(robot, "ctrl_dt") else 15)
        root = self.out / "dataset"
        self.curriculum = C.init(1, config.window) if curriculum is None else curriculum
        self.records: list[dict] = []
        self.paused = False
        self._rng = np.random.default_rng(config.seed)
        self._key = jax.random.PRNGKey(config.seed + 1)
        self._relayouts = 0
        self.checkpoints = checkpoints
        self.last_transitions: list[R.Transition] = []
        self._unanswered_since: float | None = None  # first policy failure not yet followed by an answer
        self.quit_requested = False
        if resume is None:
            if root.exists() and any(root.iterdir()):
                raise FileExistsError(f"{self.out} already holds a robot run: pass --resume (resume=...) to go on "
                                      "with it, or choose another run folder")
            self.writer = DatasetWriter(root, fps=fps, robot_type="franka_panda_sim" if self.is_sim
                                        else "franka_panda")
        else:
            self._restore(resume, root, fps)
        rpol = make_residual_policy(make_learner(learner_cfg, encoder=learner_encoder(learner_cfg)))
        explore = bool(config.explore)

        def act(params, obs, proprio, task, a_base, key, hp):
            a, info = rpol.act(params, obs[None], proprio[None], task[None], a_base[None], key, hp, explore)
            return a[0], info.accepted[0]

        self._act = jax.jit(act)

    @property
    def control_period(self) -> float:
        p = self.cfg.control_period_s
        if p is None:
            p = float(getattr(self.robot, "ctrl_dt", 0.0) or 0.0)
        return float(p)

    # -- checkpoints ------------------------------------------------------------------------------------------
    def _restore(self, resume: dict, root: Path, fps: int) -> None:
        from findjax.io.lerobot import INFO_PATH, DatasetWriter

        env, meta = resume.get("env"), resume.get("meta") or {}
        keep = int(meta.get("dataset_episodes", 0))
        if (root / INFO_PATH).is_file():
            self.writer = DatasetWriter.resume(root, episodes=keep)
        else:
            if keep:
                raise FileNotFoundError(f"{root}: the checkpoint counts {keep} dataset episodes but the dataset "
                                        "has no meta/info.json")
            self.writer = DatasetWriter(root, fps=fps, robot_type="franka_panda_sim" if self.is_sim
                                        else "franka_panda", overwrite=True)
        if env is not None:
            self.curriculum = C.CurriculumState(*(jnp.asarray(x) for x in env["curriculum"]))
            self._key = jnp.asarray(env["key"], jnp.uint32)
            self.records = [dict(r) for r in meta["records"]]
            self._rng.bit_generator.state = meta["rng_state"]
            self._relayouts = int(meta.get("relayouts", 0))
            if self.is_sim and env.get("sim_qpos") is not None:
                self.robot.reset(object_qpos=np.asarray(env["sim_qpos"])[9:])
        self._log({"type": "resume", "time": time.time(), "episodes": len(self.records),
                   "dataset_episodes": keep, "learner_episode": resume.get("learner_episode"),
                   "requeued_transitions": len(resume.get("requeue", ()))})
        self.write_stats()

    def checkpoint_state(self) -> tuple[dict, dict]:
        """(arrays, JSON meta) of this side's state after its last finished episode."""
        tree = {"curriculum": tuple(self.curriculum), "key": self._key,
                "sim_qpos": np.asarray(self.robot.qpos) if self.is_sim else None}
        meta = {"records": _jsonable(self.records), "rng_state": self._rng.bit_generator.state,
                "relayouts": self._relayouts, "dataset_episodes": self.writer.num_episodes}
        return tree, meta

    def save_checkpoint(self) -> None:
        """The episode file of the last finished episode (``findjax.robot.checkpoint``)."""
        if self.checkpoints is None or not self.records:
            return
        tree, meta = self.checkpoint_state()
        self.checkpoints.save_episode(len(self.records) - 1, tree, self.last_transitions, meta)

    # -- logging ----------------------------------------------------------------------------------------------
    def _log(self, entry: dict) -> None:
        self._audit.write(json.dumps(_jsonable(entry)) + "\n")
        self._audit.flush()
        os.fsync(self._audit.fileno())

    def write_stats(self) -> Path:
        """Table-1 arrays of every finished episode to ``episodes.npz`` (atomically)."""
        recs = self.records
        arrays = {
            "intervention": np.array([r["intervention"] for r in recs], bool),
            "category": np.array([r["category"] for r in recs], np.int64),
            "workspace": np.zeros(len(recs), np.int64),
            "episode_index": np.array([r["episode"] for r in recs], np.int64),
            "steps": np.array([r["steps"] for r in recs], np.int64),
            "start_time": np.array([r["start_time"] for r in recs], np.float64),
            "end_time": np.array([r["end_time"] for r in recs], np.float64),
        }
        path = self.out / "episodes.npz"

        def write(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)

        atomic_write(path, write)
        return path

    # -- the person -------------------------------------------------------------------------------------------
    def _record_intervention(self, cmd: Command) -> None:
        """An intervention against the last finished episode: audit line, Table-1 arrays, episode file."""
        self.robot.stop()
        target = self.records[-1] if self.records else None
        if target is not None and not target["intervention"]:
            target["intervention"], target["category"] = True, int(cmd.category)
        self._log({"type": "intervention", "time": cmd.time, "after_episode": None if target is None else
                   target["episode"], "category": int(cmd.category), "category_name": ROBOT_CATEGORIES[cmd.category],
                   "note": cmd.note})
        self.write_stats()
        self.save_checkpoint()

    def finish(self) -> None:
        """After the last episode: the commands still pending are recorded (interventions reach the audit and
        Table 1; nothing waits for a person any more)."""
        while True:
            cmd = self.channel.get()
            if cmd is None:
                return
            if cmd.kind == "intervene":
                self._record_intervention(cmd)
            else:
                self._log({"type": cmd.kind, "time": cmd.time, "after_run": True})

    def _intervene(self, cmd: Command, stop: threading.Event) -> None:
        """Record an intervention after the last finished episode; hold the robot until the scene is fixed."""
        self._record_intervention(cmd)
        if self.is_sim and self.cfg.sim_recover_on_intervention:
            self._relayouts += 1
            self.robot.relayout(self.cfg.seed * 100_003 + self._relayouts)
            return
        log.warning("intervention recorded (%s): fix the scene, then send 'resume'", ROBOT_CATEGORIES[cmd.category])
        self._wait_for("resume", stop)

    def _wait_for(self, kind: str, stop: threading.Event, why: str = "") -> Command | None:
        t0 = time.monotonic()
        while not stop.is_set():
            if time.monotonic() - t0 > self.cfg.wait_for_person_s:
                self.robot.stop()
                msg = f"waited {self.cfg.wait_for_person_s:g} s for a person ({why or kind})"
                self._log({"type": "gave_up", "time": time.time(), "why": msg, "next": NEXT_STEP["NeedsPerson"]})
                raise NeedsPerson(msg)
            cmd = self.channel.get(timeout=0.05)
            if cmd is None:
                continue
            if cmd.kind == "quit":
                self._log({"type": "quit", "time": cmd.time})
                self.quit_requested = True
                stop.set()
                return cmd
            if cmd.kind == "intervene":
                self._intervene(cmd, stop)
                if kind == "resume" or self.is_sim:
                    return cmd
                continue
            if cmd.kind == kind or cmd.kind == "resume":
                return cmd
        return None

    def _handle_commands(self, stop: threading.Event) -> None:
        while not stop.is_set():
            cmd = self.channel.get()
            if cmd is None:
                break
            if cmd.kind == "quit":
                self._log({"type": "quit", "time": cmd.time})
                self.quit_requested = True
                stop.set()
            elif cmd.kind == "intervene":
                self._intervene(cmd, stop)
            elif cmd.kind == "pause":
                self.robot.stop()
                self._log({"type": "pause", "time": cmd.time})
                self._wait_for("resume", stop, "paused")

    def _needs_person(self, why: str, stop: threading.Event) -> None:
        self.robot.stop()
        self._log({"type": "needs_person", "time": time.time(), "why": why})
        if self.is_sim and self.cfg.auto_recover:
            self._intervene(Command("intervene", 1, f"auto: {why}", time.time()), stop)
            return
        log.warning("the loop needs a person: %s. %s", why, COMMAND_HELP)
        self._wait_for("resume", stop, why)

    # -- policy server outages --------------------------------------------------------------------------------
    def _reconnect(self, stop: threading.Event, err: BaseException) -> float:
        """Hold still and reconnect with backoff; returns the outage's length. Raises after policy_outage_s."""
        self.robot.stop()
        t0 = time.monotonic()
        if self._unanswered_since is None:
            self._unanswered_since = t0
        delay = self.cfg.reconnect_backoff_s
        self._log({"type": "policy_lost", "time": time.time(), "error": f"{type(err).__name__}: {err}",
                   "unanswered_s": t0 - self._unanswered_since})
        while not stop.is_set():
            # the bound counts from the first failure without an answer since: a server that accepts the
            # connection and never answers is an outage too
            if time.monotonic() - self._unanswered_since > self.cfg.policy_outage_s:
                msg = f"no answer from the policy server for {self.cfg.policy_outage_s:g} s: {err}"
                self._log({"type": "gave_up", "time": time.time(), "why": msg,
                           "next": NEXT_STEP["PolicyServerLost"]})
                raise PolicyServerLost(msg) from err
            if stop.wait(delay):
                break
            try:
                self.client.connect()
                break
            except PolicyServerLost as again:
                log.warning("policy server still unreachable: %s", again)
                delay = min(self.cfg.reconnect_backoff_max_s, delay * 2)
        outage = time.monotonic() - t0
        self._log({"type": "policy_back", "time": time.time(), "outage_s": outage})
        return outage

    # -- one episode ------------------------------------------------------------------------------------------
    def run_episode(self, params, emit, stop: threading.Event) -> list[dict]:
        self._handle_commands(stop)
        if stop.is_set():
            return []
        cfg = self.cfg
        ep = len(self.records)
        start = time.time()
        obs = self.robot.observe()
        pre = np.array(obs.images["exterior"])
        try:
            sel = self.agent.select_feasible(pre)
        except Exception as err:  # noqa: BLE001 - NeedsHuman or a broken agent: a person decides
            self._needs_person(f"feasible-task selection failed: {err}", stop)
            return []
        feasible = np.asarray(sel.feasible, bool)
        if not feasible.any():
            self._needs_person("no feasible task in the scene", stop)
            return []
        probs = np.asarray(C.probabilities(self.curriculum, feasible[None], cfg.eps, cfg.use_curriculum))[0]
        task = int(self._rng.choice(NUM_TASKS, p=probs / probs.sum()))
        instruction = TASKS[task].instruction

        self.policy.reset()
        frames: list[dict] = []
        outages, outage_s, policy_errors = 0, 0.0, []
        lat: list[float] = []
        engaged: dict[str, int] = {}
        accepted = 0
        t = 0
        period = self.control_period
        periods: list[float] = []
        tick = time.perf_counter()
        while t < cfg.max_steps and not stop.is_set():
            if period:  # the robot's control rate: a late step starts at once, the next one a period later
                now = time.perf_counter()
                if t and now < tick + period:
                    time.sleep(tick + period - now)
                now = time.perf_counter()
                if t:
                    periods.append(now - tick)
                tick = now
            obs = self.robot.observe()
            query = self.policy.needs_query(instruction)
            try:
                a_base = self.policy(obs, instruction)
                if query:
                    self._unanswered_since = None
                    if self.client.last_retries:  # an outage the client absorbed: audited with its length
                        outages += 1
                        outage_s += self.client.last_retry_s
                        self._log({"type": "policy_retried", "time": time.time(), "episode": ep,
                                   "outage_s": self.client.last_retry_s, "retries": self.client.last_retries,
                                   "errors": list(self.client.last_retry_errors)})
            except PolicyServerLost as err:
                outages += 1
                outage_s += self._reconnect(stop, err)
                self.policy.reset()
                continue
            except (PolicyServerError, PolicyProtocolError) as err:
                self.robot.stop()
                policy_errors.append(f"{type(err).__name__}: {err}"[:500])
                log.error("policy server error, episode %d ends early: %s", ep, err)
                break
            if query and self.client.last_latency_s is not None:
                lat.append(self.client.last_latency_s)
            x, prop = _features(obs, cfg.obs_mode, cfg.obs_image_size)
            self._key, k = jax.random.split(self._key)
            a_exec, acc = self._act(params, x, prop, np.int32(task), np.asarray(a_base, np.float32), k, self.hparams)
            a_exec = np.asarray(a_exec, np.float64)
            safe = self.safe.act(a_exec, base_action=np.asarray(a_base, np.float64))
            for name in safe.engaged:
                engaged[name] = engaged.get(name, 0) + 1
            accepted += int(acc)
            frame = {"x": x, "proprio": prop, "a_base": np.asarray(a_base, np.float32),
                     "action": np.asarray(safe.action, np.float32), "state": np.concatenate(
                         [obs.joint_position, obs.gripper]).astype(np.float32),
                     "ee_pose": np.asarray(obs.ee_pose, np.float32)}
            if cfg.record_images:
                frame["exterior"] = np.asarray(obs.images["exterior"])
                frame["wrist"] = np.asarray(obs.images["wrist"])
            frames.append(frame)
            t += 1
        self.robot.stop()
        if cfg.go_home and not stop.is_set():
            self.robot.go_home()
        final = self.robot.observe()
        post = np.array(final.images["exterior"])
        verdict = self.agent.judge(pre, post, instruction)
        judged = verdict.success is not None
        success = bool(verdict.success) if judged else None
        if judged:
            self.curriculum = C.update(self.curriculum, jnp.array([task], jnp.int32), jnp.array([success]),
                                       jnp.array([True]))
        end = time.time()

        # transitions to the learner (judged episodes only), in order
        n = len(frames)
        sent: list[R.Transition] = []
        if judged and n:
            xf, pf = _features(final, cfg.obs_mode, cfg.obs_image_size)
            for i, f in enumerate(frames):
                last = i == n - 1
                nxt = frames[i + 1] if not last else None
                tr = R.Transition(
                    obs=f["x"], proprio=f["proprio"], task=np.int32(task), base_action=f["a_base"],
                    action=f["action"], reward=np.float32(success and last), done=np.float32(last),
                    next_obs=xf if last else nxt["x"], next_proprio=pf if last else nxt["proprio"],
                    next_base_action=f["a_base"] if last else nxt["a_base"])
                sent.append(tr)
                emit(tr)

        pre_path, post_path = self.out / "images" / f"ep{ep:06d}_pre.png", self.out / "images" / f"ep{ep:06d}_post.png"
        _png(pre_path, pre)
        _png(post_path, post)
        if n:
            reward = np.zeros(n, np.float32)
            reward[-1] = float(bool(success))
            done = np.zeros(n, bool)
            done[-1] = True
            data = {"observation.state": np.stack([f["state"] for f in frames]),
                    "observation.ee_pose": np.stack([f["ee_pose"] for f in frames]),
                    "action": np.stack([f["action"] for f in frames]),
                    "action.base": np.stack([f["a_base"] for f in frames]),
                    "next.reward": reward, "next.done": done, "next.judged": np.full(n, judged)}
            if cfg.record_images:
                data["observation.images.exterior"] = np.stack([f["exterior"] for f in frames])
                data["observation.images.wrist"] = np.stack([f["wrist"] for f in frames])
            dataset_index = self.writer.add_episode(data, task=instruction)
        else:
            dataset_index = None
        rec = {"episode": ep, "task": task, "task_name": TASKS[task].name, "success": success, "judged": judged,
               "steps": n, "start_time": start, "end_time": end, "intervention": False, "category": -1}
        self.records.append(rec)
        p = self.curriculum
        self._log({
            "type": "episode", **rec, "instruction": instruction, "dataset_episode": dataset_index,
            "pre_image": str(pre_path.relative_to(self.out)), "post_image": str(post_path.relative_to(self.out)),
            "task_probabilities": probs.round(6).tolist(),
            "feasible": {"names": list(sel.names), "valid": sel.valid, "fallback": sel.fallback,
                         "dropped": list(sel.dropped), "latency_s": sel.latency_s, "attempts": sel.attempts,
                         "attempt_latencies_s": list(sel.attempt_latencies_s), "error": sel.error,
                         "reasoning": sel.reasoning},
            "verdict": {"success": success, "valid": verdict.valid, "unjudged": not judged, "reason": verdict.reason,
                        "latency_s": verdict.latency_s, "attempts": verdict.attempts,
                        "attempt_latencies_s": list(verdict.attempt_latencies_s), "error": verdict.error},
            "policy": {"queries": len(lat), "latency_mean_s": float(np.mean(lat)) if lat else None,
                       "latency_max_s": float(np.max(lat)) if lat else None, "outages": outages,
                       "outage_s": outage_s, "errors": policy_errors},
            "residual_accepted": accepted, "safety_engaged": engaged,
            "control": _period_stats(periods, period),
            "curriculum_success_rate": np.asarray(C.success_rate(p))[0].round(4).tolist(),
        })
        self.write_stats()
        self.last_transitions = sent
        self.save_checkpoint()
        return [dict(rec)]

    def safe_stop(self) -> None:
        try:
            self.robot.stop()
        finally:
            self._audit.flush()

    def close(self) -> None:
        self.channel.close()
        try:
            self.writer.close()
        finally:
            if not self._audit.closed:
                self._audit.close()


# ---------------------------------------------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------------------------------------------
def _summary_after_stop(loop) -> dict:
    if loop is None:
        return {}
    try:
        return loop.summary()
    except Exception as err:  # noqa: BLE001 - a dead learner process: the counters it left
        log.error("summary after the stop incomplete: %s: %s", type(err).__name__, err)
        return {}


LEARNER_MODES = ("thread", "process")


def run_robot(robot, agent, client, out: str | os.PathLike, episodes: int, *,
              config: RobotLoopConfig = RobotLoopConfig(), learner_cfg: LearnerConfig | None = None,
              hparams=None, async_config=None, channel: InterventionChannel | None = None,
              capacity: int = 100_000, min_replay: int | None = None, seed: int = 0,
              limits: SafetyLimits | None = None, resume: bool = False, learner_mode: str = "thread",
              learner_process: dict | None = None) -> dict:
    """Run the robot loop until ``episodes`` episodes (in all: a resumed run counts those it already has) through
    the async collector/learner loop; returns a summary (also written to ``out/summary.json``). Ctrl-C or ``q``
    stops safely and returns ``interrupted: true`` / ``quit: true``. Every finished episode and every stop
    (clean or not) is checkpointed under ``out/checkpoints`` (``findjax.robot.checkpoint``); ``resume=True``
    goes on from there. ``learner_mode``: ``"thread"`` (the learner in a thread of this process) or ``"process"``
    (in its own process, ``findjax.robot.learner_process``; ``learner_process``: keyword arguments of its
    ``LearnerProcess``)."""
    from findjax.rl.config import default_hparams
    from findjax.robot.checkpoint import RobotCheckpoints
    from findjax.robot.learner import AsyncConfig, AsyncLoop, LearnerSide

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    convention = client.action_convention
    learner_cfg = learner_cfg or robot_learner_config(config.obs_mode, convention, config.obs_image_size)
    hparams = default_hparams(learner_cfg) if hparams is None else hparams
    if learner_mode not in LEARNER_MODES:
        raise ValueError(f"learner_mode must be one of {LEARNER_MODES}, got {learner_mode!r}")
    ckpt = RobotCheckpoints(out, every=config.checkpoint_every)
    if learner_mode == "process":
        from findjax.robot.learner_process import LearnerProcess

        learner = LearnerProcess(learner_cfg, hparams, capacity=capacity, min_replay=min_replay, seed=seed,
                                 resume_dir=out if resume else None, **(learner_process or {}))
    else:
        learner = LearnerSide(learner_cfg, hparams, capacity=capacity, min_replay=min_replay, seed=seed)
    restored = None
    if resume:  # the learner process restores its own half (RobotCheckpoints.restore_learner) when it starts
        restored = (ckpt.load(learner if learner_mode == "thread" else None)
                    or {"env": None, "meta": {}, "requeue": [], "learner_episode": -1})
        if not (out / "dataset").exists() and not ckpt.exists():
            log.warning("--resume: %s holds no run yet; starting one", out)
    elif ckpt.exists():
        raise FileExistsError(f"{out} already holds a robot run: pass --resume to go on with it, or choose another "
                              "run folder")
    env = RobotEnvSide(robot, agent, client, learner_cfg, hparams, out, config=config, channel=channel,
                       limits=limits, resume=restored, checkpoints=ckpt)
    done = len(env.records)

    def after_episode(loop, records) -> None:
        k = len(env.records) - 1
        if (k + 1) % config.checkpoint_every == 0:
            ckpt.save_learner(k, loop.snapshot())

    loop = None
    interrupted, error = False, None
    remaining = max(0, int(episodes) - done)
    try:
        if learner_mode == "process":
            from findjax.robot.learner_process import ProcessAsyncLoop

            loop = ProcessAsyncLoop(env, learner, async_config or AsyncConfig(), after_episode=after_episode)
        else:
            loop = AsyncLoop(env, learner, async_config or AsyncConfig(), after_episode=after_episode)
        if restored is not None:
            loop.preload(restored["requeue"])
        summary = loop.run(episodes=remaining) if remaining else loop.summary(0.0)
    except KeyboardInterrupt:
        interrupted = True
        summary = _summary_after_stop(loop)
        log.warning("interrupted: robot stopped, logs and dataset closed")
    except BaseException as err:
        error = err
        summary = _summary_after_stop(loop)
    finally:
        env.safe_stop()
        kept = 0
        try:
            env.finish()
            if loop is not None:
                kept = loop.drain()  # a stop before the learner drained: every collected transition into the replay
            env.save_checkpoint()
            if loop is not None:
                ckpt.save_learner(len(env.records) - 1, loop.snapshot())
        except Exception as err:  # noqa: BLE001 - the run's own error (if any) matters more
            log.error("final checkpoint failed: %s: %s", type(err).__name__, err)
            if error is None:
                error = err
        finally:
            if loop is not None:
                loop.close()
            env.close()
    summary.update(interrupted=interrupted, quit=env.quit_requested, error=None if error is None else f"{type(error).__name__}: {error}",
                   next_step=None if error is None else NEXT_STEP.get(type(error).__name__),
                   records=env.records, out=str(out), audit=str(env.audit_path), dataset=str(out / "dataset"),
                   stats=str(out / "episodes.npz"), resumed_from=None if restored is None else done,
                   requeued=0 if restored is None else len(restored["requeue"]), drained_at_stop=kept,
                   replay_size=learner.replay_size, updates=learner.updates,
                   checkpoint=str(ckpt.dir),
                   curriculum_success_rate=np.asarray(C.success_rate(env.curriculum))[0].tolist(),
                   curriculum_total=np.asarray(env.curriculum.total)[0].tolist())
    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=1))
    if error is not None:
        raise error
    return summary
