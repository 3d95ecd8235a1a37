"""The robot side of the real-robot path: a small ``Robot`` interface, and the safety layer every command passes.

Pure numpy, no I/O: importing this module starts nothing and needs no robot driver.

Conventions (shared with ``findjax.sim.scene``):

- poses are position (metres) + quaternion **w-x-y-z**, in the robot base frame;
- ``Observation.gripper`` is the gripper *closure* in [0, 1] (0 = open, 1 = closed), which is DROID's
  ``observation/gripper_position``;
- an action is 8-D. ``"joint_velocity"``: 7 joint velocities in *action units* (DROID's are normalised: one unit is
  ``DROID_MAX_JOINT_DELTA_RAD`` = 0.2 rad per 15 Hz tick, i.e. 3 rad/s, set by ``SafetyLimits.joint_velocity_scale``)
  + gripper closure command. ``"ee_pose"``: target position (3) + quaternion w-x-y-z (4) + gripper closure command.

Safety (:func:`apply_safety`) runs on the host before any command reaches a robot, in this order:

1. non-finite action / observation -> :class:`UnsafeActionError` (nothing moves; the caller stops the robot);
2. residual bound: ``|a - a_base| <= residual_bound`` per dimension (when the base action is given);
3. ``joint_velocity``: velocity limit (uniform scaling that keeps the direction, as DROID's controller does), then
   joint-position limits one tick ahead (per joint; a joint past a limit may only move back), then the workspace
   box one tick ahead through forward kinematics (uniform scaling by bisection; outside the box only motions that
   do not move the tool further out are kept);
   ``ee_pose``: per-tick translation and rotation step limits around the current pose, then the workspace box;
4. gripper command clipped to [0, 1].

The result names every limit that changed the action, so the episode log shows when safety engaged.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

log = logging.getLogger(__name__)

ACTION_CONVENTIONS = ("joint_velocity", "ee_pose")
ACTION_DIM = 8

# Franka Emika Panda limits (Franka's published datasheet values).
FRANKA_Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
FRANKA_Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
FRANKA_DQ_MAX = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])
FRANKA_READY_Q = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])
FRANKA_HAND_TCP_M = 0.1034  # flange -> point between the fingertips of the Franka Hand

# DROID's joint-velocity controller: normalised velocity 1.0 = 0.2 rad per tick at 15 Hz.
DROID_CONTROL_HZ = 15.0
DROID_MAX_JOINT_DELTA_RAD = 0.2

# Franka's modified Denavit-Hartenberg parameters (a, d, alpha) for joints 1..7, then the flange.
_FRANKA_MDH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
_FRANKA_FLANGE_D = 0.107


class Observation(NamedTuple):
    """One robot observation. ``images`` maps camera names (``"exterior"``, ``"wrist"``) to HxWx3 uint8 RGB."""

    images: Mapping[str, np.ndarray]
    joint_position: np.ndarray  # (7,) rad
    joint_velocity: np.ndarray  # (7,) rad/s
    gripper: np.ndarray  # (1,) closure in [0, 1], 1 = closed
    ee_pose: np.ndarray  # (7,) position + quaternion w-x-y-z, robot base frame
    timestamp: float = 0.0


@runtime_checkable
class Robot(Protocol):
    """What the robot loop needs from a robot (real or simulated). ``act`` must not block for long."""

    def observe(self) -> Observation: ...

    def act(self, action: np.ndarray) -> None: ...

    def go_home(self) -> None: ...

    def stop(self) -> None: ...


class UnsafeActionError(ValueError):
    """An action or observation that cannot be made safe (non-finite, wrong shape, degenerate quaternion)."""


class SafetyLimits(NamedTuple):
    """Limits applied by :func:`apply_safety`. Arrays broadcast per dimension; ``None`` disables a limit.

    Defaults: Franka Panda joint limits with a 0.05 rad margin, its full joint-velocity limits, DROID's
    normalised joint-velocity units at 15 Hz, and a table-top box in front of the robot base.
    """

    residual_bound: float | np.ndarray | None = 0.1  # max |a - a_base| per action dimension (action units)
    workspace_low: np.ndarray | None = np.array([0.25, -0.45, 0.02])  # tool position box, metres, base frame
    workspace_high: np.ndarray | None = np.array([0.80, 0.45, 0.70])
    joint_low: np.ndarray | None = FRANKA_Q_MIN
    joint_high: np.ndarray | None = FRANKA_Q_MAX
    joint_margin: float = 0.05  # rad kept clear of each joint limit
    joint_velocity_max: np.ndarray | None = FRANKA_DQ_MAX  # rad/s
    joint_velocity_scale: float = DROID_MAX_JOINT_DELTA_RAD * DROID_CONTROL_HZ  # rad/s per action unit
    dt: float = 1.0 / DROID_CONTROL_HZ  # control period, s (for the one-tick-ahead checks)
    ee_max_step_m: float | None = 0.05  # ee_pose: max translation per command from the current pose
    ee_max_rot_step_rad: float | None = 0.35  # ee_pose: max rotation per command from the current pose
    gripper_low: float = 0.0
    gripper_high: float = 1.0


class SafeAction(NamedTuple):
    action: np.ndarray  # (8,) float64, safe to send
    engaged: tuple[str, ...]  # names of the limits that changed the action, in order of application


def franka_fk(q: np.ndarray, tcp_offset: float = FRANKA_HAND_TCP_M, hand_yaw: float = -math.pi / 4) -> np.ndarray:
    """Forward kinematics of the Franka Panda: 4x4 pose of the tool point in the base frame.

    Modified DH parameters from Franka's documentation; the tool frame is the flange turned by ``hand_yaw`` about
    its z axis and moved ``tcp_offset`` along it (Franka Hand: -pi/4 and 0.1034 m, the point between the
    fingertips). At the ready pose ``FRANKA_READY_Q`` the tool point is (0.3069, 0, 0.4869), pointing down.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (7,):
        raise ValueError(f"franka_fk: q must have shape (7,), got {q.shape}")
    t = np.eye(4)
    for (a, d, alpha), theta in zip(_FRANKA_MDH + ((0.0, _FRANKA_FLANGE_D + tcp_offset, 0.0),), (*q, hand_yaw)):
        ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
        link = np.array(
            [[ct, -st, 0.0, a], [st * ca, ct * ca, -sa, -d * sa], [st * sa, ct * sa, ca, d * ca], [0.0, 0.0, 0.0, 1.0]]
        )
        t = t @ link
    return t


def franka_tool_position(q: np.ndarray) -> np.ndarray:
    """Tool-point position (3,) for joint positions ``q`` (the default ``fk`` of :func:`apply_safety`)."""
    return franka_fk(q)[:3, 3]


def _finite(name: str, x: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != shape:
        raise UnsafeActionError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise UnsafeActionError(f"{name} contains non-finite values: {arr}")
    return arr


def _box_distance(p: np.ndarray, low: np.ndarray, high: np.ndarray) -> float:
    return float(np.linalg.norm(p - np.clip(p, low, high)))


def _quat_normalise(name: str, q: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(q))
    if n < 1e-6:
        raise UnsafeActionError(f"{name} quaternion has near-zero norm {n}")
    return q / n


def _slerp(q0: np.ndarray, q1: np.ndarray, frac: float) -> np.ndarray:
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    dot = min(dot, 1.0)
    theta = math.acos(dot)
    if theta < 1e-9:
        return q1
    s = math.sin(theta)
    return (math.sin((1 - frac) * theta) * q0 + math.sin(frac * theta) * q1) / s


def quat_angle(q0: np.ndarray, q1: np.ndarray) -> float:
    """Rotation angle (rad, in [0, pi]) between two unit quaternions (either sign)."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q0, q1)))))


def _limit_joint_velocity(
    v_action: np.ndarray, obs_q: np.ndarray, lim: SafetyLimits, fk: Callable[[np.ndarray], np.ndarray] | None,
    engaged: list[str],
) -> np.ndarray:
    scale = float(lim.joint_velocity_scale)
    if scale <= 0:
        raise ValueError(f"SafetyLimits.joint_velocity_scale must be > 0, got {scale}")
    v = v_action * scale  # rad/s
    n_engaged = len(engaged)
    if lim.joint_velocity_max is not None:
        vmax = np.broadcast_to(np.asarray(lim.joint_velocity_max, dtype=np.float64), (7,))
        ratio = float(np.max(np.abs(v) / vmax))
        if ratio > 1.0:
            v = v / ratio
            engaged.append("joint_velocity")
    if lim.joint_low is not None and lim.joint_high is not None:
        lo_q = np.asarray(lim.joint_low, dtype=np.float64) + lim.joint_margin
        hi_q = np.asarray(lim.joint_high, dtype=np.float64) - lim.joint_margin
        lo_v = np.minimum((lo_q - obs_q) / lim.dt, 0.0)  # past the low limit: only v >= 0
        hi_v = np.maximum((hi_q - obs_q) / lim.dt, 0.0)  # past the high limit: only v <= 0
        clipped = np.clip(v, lo_v, hi_v)
        if not np.array_equal(clipped, v):
            v = clipped
            engaged.append("joint_position")
    if fk is not None and lim.workspace_low is not None and lim.workspace_high is not None:
        low = np.asarray(lim.workspace_low, dtype=np.float64)
        high = np.asarray(lim.workspace_high, dtype=np.float64)
        d_now = _box_distance(fk(obs_q), low, high)
        d_next = _box_distance(fk(obs_q + v * lim.dt), low, high)
        if d_now > 0.0:
            if d_next > d_now:  # outside the box: never move further out
                v = np.zeros(7)
                engaged.append("workspace")
        elif d_next > 0.0:  # inside now, would leave: largest uniform fraction that stays inside
            s_lo, s_hi = 0.0, 1.0
            for _ in range(20):
                s = 0.5 * (s_lo + s_hi)
                if _box_distance(fk(obs_q + s * v * lim.dt), low, high) > 0.0:
                    s_hi = s
                else:
                    s_lo = s
            v = v * s_lo
            engaged.append("workspace")
    return v / scale if len(engaged) > n_engaged else v_action  # untouched actions come back bit-exact


def _limit_ee_pose(target: np.ndarray, ee_pose: np.ndarray, lim: SafetyLimits, engaged: list[str]) -> np.ndarray:
    pos, quat = target[:3].copy(), _quat_normalise("action", target[3:7])
    cur_pos, cur_quat = ee_pose[:3], _quat_normalise("obs.ee_pose", ee_pose[3:7])
    if lim.ee_max_step_m is not None:
        step = pos - cur_pos
        n = float(np.linalg.norm(step))
        if n > lim.ee_max_step_m:
            pos = cur_pos + step * (lim.ee_max_step_m / n)
            engaged.append("ee_step")
    if lim.ee_max_rot_step_rad is not None:
        ang = quat_angle(cur_quat, quat)
        if ang > lim.ee_max_rot_step_rad:
            quat = _slerp(cur_quat, quat, lim.ee_max_rot_step_rad / ang)
            engaged.append("ee_rotation_step")
    if lim.workspace_low is not None and lim.workspace_high is not None:
        boxed = np.clip(pos, lim.workspace_low, lim.workspace_high)
        if not np.array_equal(boxed, pos):
            pos = boxed
            engaged.append("workspace")
    return np.concatenate([pos, quat / np.linalg.norm(quat)])


def apply_safety(
    action: np.ndarray,
    obs: Observation,
    limits: SafetyLimits = SafetyLimits(),
    *,
    base_action: np.ndarray | None = None,
    convention: str = "joint_velocity",
    fk: Callable[[np.ndarray], np.ndarray] | None = franka_tool_position,
) -> SafeAction:
    """Make ``action`` safe to send, given the latest observation. Pure: returns a new array.

    ``base_action`` (the frozen policy's action) enables the residual bound. ``fk`` maps joint positions to the
    tool position for the workspace box under ``joint_velocity`` (``None`` skips that check; default: Panda FK).
    Raises :class:`UnsafeActionError` for non-finite or misshapen inputs and never returns NaN.
    """
    if convention not in ACTION_CONVENTIONS:
        raise ValueError(f"convention must be one of {ACTION_CONVENTIONS}, got {convention!r}")
    a = _finite("action", action, (ACTION_DIM,)).copy()
    engaged: list[str] = []
    if base_action is not None and limits.residual_bound is not None:
        base = _finite("base_action", base_action, (ACTION_DIM,))
        bound = np.broadcast_to(np.asarray(limits.residual_bound, dtype=np.float64), (ACTION_DIM,))
        delta = np.clip(a - base, -bound, bound)
        if not np.array_equal(base + delta, a):
            a = base + delta
            engaged.append("residual")
    if convention == "joint_velocity":
        q = _finite("obs.joint_position", obs.joint_position, (7,))
        a[:7] = _limit_joint_velocity(a[:7], q, limits, fk, engaged)
    else:
        ee = _finite("obs.ee_pose", obs.ee_pose, (7,))
        a[:7] = _limit_ee_pose(a[:7], ee, limits, engaged)
    g = float(np.clip(a[7], limits.gripper_low, limits.gripper_high))
    if g != a[7]:
        a[7] = g
        engaged.append("gripper")
    if engaged:
        log.debug("safety engaged: %s", ", ".join(engaged))
    return SafeAction(a, tuple(engaged))


class SafeRobot:
    """Wraps a :class:`Robot` so that every ``act`` goes through :func:`apply_safety` with the latest observation.

    ``act`` returns the :class:`SafeAction` actually sent. If no observation was taken yet it observes first.
    An :class:`UnsafeActionError` stops the robot and propagates.
    """

    def __init__(self, robot: Robot, limits: SafetyLimits = SafetyLimits(), convention: str = "joint_velocity",
                 fk: Callable[[np.ndarray], np.ndarray] | None = franka_tool_position):
        if convention not in ACTION_CONVENTIONS:
            raise ValueError(f"convention must be one of {ACTION_CONVENTIONS}, got {convention!r}")
        self.robot, self.limits, self.convention, self.fk = robot, limits, convention, fk
        self.last_obs: Observation | None = None

    def observe(self) -> Observation:
        self.last_obs = self.robot.observe()
        return self.last_obs

    def act(self, action: np.ndarray, base_action: np.ndarray | None = None) -> SafeAction:
        obs = self.last_obs if self.last_obs is not None else self.observe()
        try:
            safe = apply_safety(action, obs, self.limits, base_action=base_action, convention=self.convention,
                                fk=self.fk)
        except UnsafeActionError:
            self.robot.stop()
            raise
        self.robot.act(safe.action)
        return safe

    def go_home(self) -> None:
        self.robot.go_home()

    def stop(self) -> None:
        self.robot.stop()


class FrankyRobot:
    """Example :class:`Robot` for a Franka through ``franky-control`` (``pip install franky-control``).

    UNTESTED here (no robot, no real-time kernel): a documented starting point, to be checked at low speed with
    the user stop at hand. It follows franky's README API: ``franky.Robot(ip)``, ``relative_dynamics_factor``,
    ``current_joint_state.position/.velocity``, ``current_cartesian_state.pose.end_effector_pose`` (an ``Affine``
    whose ``quaternion`` is x-y-z-w), ``JointVelocityMotion(v, duration=Duration(ms))``, ``CartesianMotion(Affine)``,
    ``robot.move(motion, asynchronous=True)``, ``JointMotion(q)``, ``JointVelocityStopMotion`` /
    ``CartesianStopMotion``, and ``franky.Gripper(ip)`` with ``width``, ``move_async(width, speed)``.

    ``cameras`` maps camera names (``"exterior"``, ``"wrist"``) to zero-argument callables returning HxWx3 uint8
    RGB frames (franky has no cameras). Send it only actions that went through :func:`apply_safety`
    (wrap it in :class:`SafeRobot`).
    """

    def __init__(
        self,
        ip: str,
        cameras: Mapping[str, Callable[[], np.ndarray]],
        *,
        convention: str = "joint_velocity",
        joint_velocity_scale: float = DROID_MAX_JOINT_DELTA_RAD * DROID_CONTROL_HZ,
        control_hz: float = DROID_CONTROL_HZ,
        home_q: np.ndarray = FRANKA_READY_Q,
        relative_dynamics_factor: float = 0.1,
        gripper_max_width_m: float = 0.08,
        gripper_speed_mps: float = 0.05,
        gripper_threshold: float = 0.5,
    ):
        try:
            import franky  # noqa: PLC0415  (optional driver, imported only when a real robot is used)
        except ImportError as err:  # pragma: no cover - needs the driver
            raise ImportError("FrankyRobot needs the optional driver: pip install franky-control") from err
        if convention not in ACTION_CONVENTIONS:
            raise ValueError(f"convention must be one of {ACTION_CONVENTIONS}, got {convention!r}")
        self._franky = franky
        self._robot = franky.Robot(ip)
        self._robot.recover_from_errors()
        self._robot.relative_dynamics_factor = relative_dynamics_factor
        self._gripper = franky.Gripper(ip)
        self.cameras = dict(cameras)
        self.convention = convention
        self.joint_velocity_scale = float(joint_velocity_scale)
        self.control_hz = float(control_hz)
        self.home_q = np.asarray(home_q, dtype=np.float64)
        self.gripper_max_width_m = float(gripper_max_width_m)
        self.gripper_speed_mps = float(gripper_speed_mps)
        self.gripper_threshold = float(gripper_threshold)
        self._gripper_closed: bool | None = None

    def observe(self) -> Observation:  # pragma: no cover - needs a robot
        js = self._robot.current_joint_state
        pose = self._robot.current_cartesian_state.pose.end_effector_pose
        x, y, z, w = np.asarray(pose.quaternion, dtype=np.float64)
        width = float(self._gripper.width)
        closure = float(np.clip(1.0 - width / self.gripper_max_width_m, 0.0, 1.0))
        return Observation(
            images={name: np.asarray(cam()) for name, cam in self.cameras.items()},
            joint_position=np.asarray(js.position, dtype=np.float64),
            joint_velocity=np.asarray(js.velocity, dtype=np.float64),
            gripper=np.array([closure]),
            ee_pose=np.concatenate([np.asarray(pose.translation, dtype=np.float64), [w, x, y, z]]),
        )

    def act(self, action: np.ndarray) -> None:  # pragma: no cover - needs a robot
        f = self._franky
        a = np.asarray(action, dtype=np.float64)
        if self.convention == "joint_velocity":
            # hold the velocity for two ticks; the next command preempts it, a lost loop stops the arm
            hold_ms = int(round(2000.0 / self.control_hz))
            motion = f.JointVelocityMotion((a[:7] * self.joint_velocity_scale).tolist(), duration=f.Duration(hold_ms))
        else:
            w, x, y, z = a[3:7]
            motion = f.CartesianMotion(f.Affine(a[:3].tolist(), [x, y, z, w]))
        self._robot.move(motion, asynchronous=True)
        close = bool(a[7] > self.gripper_threshold)
        if close != self._gripper_closed:
            self._gripper.move_async(0.0 if close else self.gripper_max_width_m, self.gripper_speed_mps)
            self._gripper_closed = close

    def go_home(self) -> None:  # pragma: no cover - needs a robot
        self.stop()
        self._robot.move(self._franky.JointMotion(self.home_q.tolist()))
        self._gripper.move_async(self.gripper_max_width_m, self.gripper_speed_mps)
        self._gripper_closed = False

    def stop(self) -> None:  # pragma: no cover - needs a robot
        f = self._franky
        stop = f.JointVelocityStopMotion() if self.convention == "joint_velocity" else f.CartesianStopMotion()
        self._robot.move(stop)


def opencv_camera(index: str):
    """A camera read through OpenCV (device index or path/URL): ``read() -> uint8 [H, W, 3]`` RGB."""
    import cv2

    cap = cv2.VideoCapture(int(index) if index.isdigit() else index)
    if not cap.isOpened():
        raise RuntimeError(f"camera {index!r} could not be opened")

    def read():
        ok, bgr = cap.read()
        if not ok:
            raise RuntimeError(f"camera {index!r} gave no frame")
        return bgr[..., ::-1].copy()

    return read
