"""``SimRobot``: the :class:`~findjax.adapters.robot.Robot` interface on one simulated workspace, so the whole
real-robot loop (pi0.5 client, VLM agent, safety, async learner, audit log, dataset) runs end to end on a CPU.

Why C MuJoCo and not MJX with a batch of 1: a robot is driven one command at a time from a host-side Python loop
(observe -> query pi0.5 -> act), so every step would pay a jit dispatch and a device round trip, and the first
call a compile of the physics (tens of seconds on a CPU); C MuJoCo steps one workspace in microseconds with no
compile, is the reference implementation that MJX mirrors (same MJCF, ``findjax/mjcf/workspace.xml``), and it owns
the ``MjData`` that MuJoCo's renderer draws anyway. What the batched trainer shares with it is the model file, the
control law and the scene-state vector z: :meth:`SimRobot.scene_state` evaluates
``findjax.sim.workspace.Workspace.scene_state`` (jitted, from this robot's positions, velocities and sites), so
the oracle judge and F(z) read the same flags as in training.

Control: ``act`` advances the simulation by one control period (``SimConfig.ctrl_dt`` = 20 ms, ``n_substeps``
physics steps). Two action conventions (``findjax.adapters.robot``):

- ``"ee_pose"`` (the simulation's own 8-D action, world = robot base frame): target gripper-site position,
  hand quaternion w-x-y-z, gripper closure; one damped-least-squares IK iteration per control step with the
  Workspace's gains and per-step bounds (a numpy transcription of ``Workspace.ik_targets``) sets the joint servo
  targets;
- ``"joint_velocity"`` (openpi DROID): 7 joint velocities in action units (``SafetyLimits.joint_velocity_scale``
  rad/s each) integrated over one control period into the servo targets, + gripper closure.

Safety (``findjax.adapters.robot.apply_safety``) is applied inside :meth:`act` before any command reaches the
servos, with this robot's own forward kinematics (the MJCF's gripper site) for the workspace box and
``dt = ctrl_dt``; ``act(action, base_action)`` also enforces the residual bound. The limits engaged are kept in
``last_safety``. :meth:`stop` holds the arm where it is (servo targets = current joints); :meth:`go_home` servos
the arm back to the home posture with the gripper open (objects are not touched: reset-free).

Cameras: ``third_person`` -> ``images["exterior"]`` and ``wrist`` -> ``images["wrist"]``, HxWx3 uint8 RGB at
``image_size`` (default 224x224, what openpi's DROID keys take; smaller sizes are padded-resized by the client).
Rendering uses MuJoCo's offscreen renderer (EGL headless, see ``findjax.sim.render``); a GL context belongs to
the thread that made it current: with EGL the context is released after each frame, so one renderer serves
every thread (the collector renders, the main thread frees); other backends get one renderer per thread. ``render=False`` returns black images
(tests of the control path). Shadows and reflections are off by default (``shadows=True`` turns them on): with
Mesa's software GL they cost ~90 % of a frame (about 80 ms against 9 ms per view here).

``observe()`` snapshots the state and returns images that are rendered when first read (a lazy mapping), so a
loop that sends images to pi0.5 only once per open-loop horizon pays for rendering only then.
"""
from __future__ import annotations

import atexit
import os
import threading
import weakref
from collections.abc import Mapping
from typing import NamedTuple

from findjax.sim import render as _render  # noqa: F401  (first: sets the headless MUJOCO_GL default)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from findjax.adapters.robot import ACTION_CONVENTIONS, Observation, SafeAction, SafetyLimits, apply_safety  # noqa: E402
from findjax.sim.workspace import ARM_JOINTS, FINGER_OPEN, HOME_ARM, SimConfig  # noqa: E402

CAMERAS = {"exterior": "third_person", "wrist": "wrist"}
DROID_IMAGE = (224, 224)


class _Data(NamedTuple):
    qpos: np.ndarray
    qvel: np.ndarray
    site_xpos: np.ndarray


class _State(NamedTuple):
    data: _Data


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _rotvec(q):
    q = q / max(np.linalg.norm(q), 1e-12)
    if q[0] < 0:
        q = -q
    s = np.linalg.norm(q[1:])
    if s < 1e-9:
        return 2.0 * q[1:]
    return 2.0 * np.arctan2(s, q[0]) * q[1:] / s


def _egl_backend() -> bool:
    return os.environ.get("MUJOCO_GL", "egl").strip().lower() in ("", "egl")


def _egl_release() -> None:
    """Unbind the current EGL context from this thread, so another thread may use (or free) it."""
    try:
        from mujoco import egl as _egl
        from OpenGL import EGL

        if _egl.EGL_DISPLAY is not None:
            EGL.eglMakeCurrent(_egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
    except Exception:  # noqa: BLE001 - best effort; a failure only means the context stays bound
        pass


_LIVE: "weakref.WeakSet[SimRobot]" = weakref.WeakSet()


@atexit.register
def _close_all() -> None:  # free GL contexts before the interpreter tears mujoco down
    for robot in list(_LIVE):
        robot.close()


class _LazyImages(Mapping):
    """The camera views of one snapshot, rendered on first access (both at once) and kept."""

    def __init__(self, robot: "SimRobot", qpos: np.ndarray):
        self._robot, self._qpos, self._views = robot, qpos, None

    def _get(self) -> dict[str, np.ndarray]:
        if self._views is None:
            self._views = self._robot.render_views(self._qpos)
        return self._views

    def __getitem__(self, key):
        if key not in CAMERAS:
            raise KeyError(key)
        return self._get()[key]

    def __iter__(self):
        return iter(CAMERAS)

    def __len__(self):
        return len(CAMERAS)


class SimRobot:
    """One simulated Franka workspace behind the ``Robot`` protocol (see the module docstring)."""

    def __init__(self, *, convention: str = "ee_pose", limits: SafetyLimits | None = None,
                 image_size: tuple[int, int] = DROID_IMAGE, render: bool = True, shadows: bool = False, seed: int | None = 0,
                 object_qpos: np.ndarray | None = None, sim_config: SimConfig = SimConfig(), home_steps: int = 30,
                 workspace=None):
        if convention not in ACTION_CONVENTIONS:
            raise ValueError(f"SimRobot.convention must be one of {ACTION_CONVENTIONS}, got {convention!r}")
        h, w = (int(v) for v in image_size)
        if h < 1 or w < 1:
            raise ValueError(f"SimRobot.image_size must be positive (height, width), got {image_size}")
        self.convention = convention
        self.cfg = sim_config
        self.image_size = (h, w)
        self.render = bool(render)
        self.shadows = bool(shadows)
        self.home_steps = int(home_steps)
        self.m = mujoco.MjModel.from_xml_path(sim_config.scene_xml)
        m = self.m
        self.d = mujoco.MjData(m)
        self._scratch = mujoco.MjData(m)
        self._render_data = mujoco.MjData(m)
        self.n_substeps = int(round(sim_config.ctrl_dt / m.opt.timestep))
        self.ctrl_dt = self.n_substeps * m.opt.timestep
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        self.arm_q = np.array([m.jnt_qposadr[jid(j)] for j in ARM_JOINTS])
        self.arm_v = np.array([m.jnt_dofadr[jid(j)] for j in ARM_JOINTS])
        self.arm_range = m.jnt_range[[jid(j) for j in ARM_JOINTS]].copy()
        self.finger_q = np.array([m.jnt_qposadr[jid(j)] for j in ("finger_left", "finger_right")])
        self.ee_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ee")
        self.hand_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
        key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
        self.home_qpos = m.key_qpos[key].copy()
        self.home_ctrl = m.key_ctrl[key].copy()
        if limits is None:
            limits = SafetyLimits(workspace_low=np.asarray(sim_config.ee_low), workspace_high=np.asarray(sim_config.ee_high),
                                  joint_low=self.arm_range[:, 0], joint_high=self.arm_range[:, 1], dt=self.ctrl_dt)
        self.limits = limits
        self._renderers: dict[int, mujoco.Renderer] = {}
        self._ws = workspace
        self._z_fn = None
        self._lock = threading.RLock()
        self.last_safety: SafeAction | None = None
        self.stopped = False
        self.n_act = 0
        self.n_home = 0
        self.n_stop = 0
        self.reset(object_qpos=object_qpos, seed=seed)
        _LIVE.add(self)

    # -- scene ----------------------------------------------------------------------------------------------------
    def reset(self, object_qpos: np.ndarray | None = None, seed: int | None = None) -> None:
        """Arm home, objects at ``object_qpos`` (qpos[9:]), or a fresh layout sampled with ``seed``, or the keyframe."""
        with self._lock:
            if object_qpos is None and seed is not None:
                object_qpos = self.sample_layout(seed)
            qpos = self.home_qpos.copy()
            if object_qpos is not None:
                obj = np.asarray(object_qpos, np.float64).reshape(-1)
                if obj.shape != (self.m.nq - 9,) or not np.all(np.isfinite(obj)):
                    raise ValueError(f"SimRobot: object_qpos must be {self.m.nq - 9} finite values, got {obj.shape}")
                qpos[9:] = obj
            mujoco.mj_resetData(self.m, self.d)
            self.d.qpos[:] = qpos
            self.d.ctrl[:] = self.home_ctrl
            mujoco.mj_forward(self.m, self.d)
            self.stopped = False

    def sample_layout(self, seed: int) -> np.ndarray:
        """A fresh layout of the objects (``findjax.sim.layouts.sample_layout``), qpos[9:] as numpy."""
        import jax

        from findjax.sim.layouts import sample_layout

        return np.asarray(jax.jit(sample_layout)(jax.random.PRNGKey(int(seed))), np.float64)

    def relayout(self, seed: int) -> None:
        """Scene recovery in simulation (what a person does on the robot): new object layout, arm home."""
        self.reset(seed=seed)

    def scene_state(self) -> np.ndarray:
        """The scene-state vector z (``findjax.sim.scene``) of the current state, as training computes it."""
        if self._z_fn is None:
            import jax

            from findjax.sim.workspace import Workspace

            ws = self._ws if self._ws is not None else Workspace(self.cfg)
            self._ws = ws
            self._z_fn = jax.jit(lambda q, v, s: ws.scene_state(_State(_Data(q, v, s))))
        with self._lock:
            q, v, s = self.d.qpos.astype(np.float32), self.d.qvel.astype(np.float32), self.d.site_xpos.astype(np.float32)
        return np.asarray(self._z_fn(q, v, s))

    @property
    def qpos(self) -> np.ndarray:
        return self.d.qpos.copy()

    # -- Robot protocol -------------------------------------------------------------------------------------------
    def observe(self) -> Observation:
        with self._lock:
            d = self.d
            images = _LazyImages(self, d.qpos.copy())
            closure = 1.0 - float(np.sum(d.qpos[self.finger_q])) / (2 * FINGER_OPEN)
            return Observation(
                images=images,
                joint_position=d.qpos[self.arm_q].copy(),
                joint_velocity=d.qvel[self.arm_v].copy(),
                gripper=np.array([np.clip(closure, 0.0, 1.0)]),
                ee_pose=np.concatenate([d.site_xpos[self.ee_site], d.xquat[self.hand_body]]).astype(np.float64),
                timestamp=float(d.time),
            )

    def act(self, action: np.ndarray, base_action: np.ndarray | None = None) -> SafeAction:
        """Apply the safety limits, then command the servos for one control period. Returns what was sent."""
        with self._lock:
            obs = Observation({}, self.d.qpos[self.arm_q].copy(), self.d.qvel[self.arm_v].copy(),
                              np.zeros(1), np.concatenate([self.d.site_xpos[self.ee_site], self.d.xquat[self.hand_body]]))
            safe = apply_safety(action, obs, self.limits, base_action=base_action, convention=self.convention,
                                fk=self._tool_position)
            a = safe.action
            if self.convention == "ee_pose":
                q_target = self._ik_targets(a)
            else:
                v = a[:7] * self.limits.joint_velocity_scale
                q_target = np.clip(self.d.qpos[self.arm_q] + v * self.ctrl_dt, self.arm_range[:, 0], self.arm_range[:, 1])
            self.d.ctrl[:7] = q_target
            self.d.ctrl[7] = FINGER_OPEN * (1.0 - float(np.clip(a[7], 0.0, 1.0)))
            self._advance(1)
            self.stopped = False
            self.last_safety = safe
            self.n_act += 1
            return safe

    def go_home(self) -> None:
        """Servo to the home posture with the gripper open over ``home_steps`` control periods."""
        with self._lock:
            self.d.ctrl[7] = FINGER_OPEN
            q0 = self.d.qpos[self.arm_q].copy()
            home = np.asarray(HOME_ARM)
            for k in range(1, self.home_steps + 1):
                self.d.ctrl[:7] = q0 + (home - q0) * min(1.0, k / max(1, self.home_steps - 5))
                self._advance(1)
            self.n_home += 1

    def stop(self) -> None:
        """Hold still: servo targets at the current joint positions (the gripper keeps its command)."""
        with self._lock:
            self.d.ctrl[:7] = self.d.qpos[self.arm_q]
            self.stopped = True
            self.n_stop += 1

    def hold(self, steps: int = 1) -> None:
        """Let simulated time pass with the servos holding their targets (e.g. while the policy server is down)."""
        with self._lock:
            self._advance(int(steps))

    def close(self) -> None:
        for r in self._renderers.values():
            try:
                r.close()
            except Exception:  # noqa: BLE001 - a context of another thread may refuse; it dies with the process
                pass
        self._renderers.clear()

    # -- internals ------------------------------------------------------------------------------------------------
    def _advance(self, control_steps: int) -> None:
        for _ in range(control_steps * self.n_substeps):
            mujoco.mj_step(self.m, self.d)
        if not (np.all(np.isfinite(self.d.qpos)) and np.all(np.isfinite(self.d.qvel))):
            raise FloatingPointError("SimRobot: the physics went non-finite")

    def render_views(self, qpos: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Both camera views at ``qpos`` (default: now), HxWx3 uint8 RGB."""
        h, w = self.image_size
        if not self.render:
            return {name: np.zeros((h, w, 3), np.uint8) for name in CAMERAS}
        with self._lock:
            egl = _egl_backend()
            tid = 0 if egl else threading.get_ident()  # an EGL context released after use serves every thread
            r = self._renderers.get(tid)
            if r is None:
                _render._require_gl()
                scale = min(1.0, self.m.vis.global_.offheight / h, self.m.vis.global_.offwidth / w)
                r = mujoco.Renderer(self.m, max(1, int(h * scale)), max(1, int(w * scale)))
                if not self.shadows:
                    r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                    r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
                self._renderers[tid] = r
            s = self._render_data
            s.qpos[:] = self.d.qpos if qpos is None else qpos
            mujoco.mj_forward(self.m, s)
            try:
                return self._draw(r, s)
            finally:
                if egl:
                    _egl_release()

    def _draw(self, r, s) -> dict[str, np.ndarray]:
        h, w = self.image_size
        out = {}
        for name, cam in CAMERAS.items():
            r.update_scene(s, camera=cam)
            img = r.render()
            if img.shape[:2] != (h, w):
                import cv2

                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
            out[name] = np.ascontiguousarray(img)
        return out

    def _tool_position(self, q: np.ndarray) -> np.ndarray:
        s = self._scratch
        s.qpos[:] = self.d.qpos
        s.qpos[self.arm_q] = q
        mujoco.mj_kinematics(self.m, s)
        return s.site_xpos[self.ee_site].copy()

    def _ik_targets(self, a: np.ndarray) -> np.ndarray:
        """One DLS IK iteration towards the ee_pose action (numpy transcription of ``Workspace.ik_targets``)."""
        cfg, d, m = self.cfg, self.d, self.m
        pos = np.clip(a[:3], cfg.ee_low, cfg.ee_high)
        quat = a[3:7] / max(np.linalg.norm(a[3:7]), 1e-9)
        ee, cur_q = d.site_xpos[self.ee_site], d.xquat[self.hand_body]
        dp = pos - ee
        dp = dp * min(1.0, cfg.max_ee_step / max(np.linalg.norm(dp), 1e-9))
        dr = _rotvec(_quat_mul(quat, cur_q * np.array([1.0, -1.0, -1.0, -1.0])))
        dr = dr * min(1.0, cfg.max_rot_step / max(np.linalg.norm(dr), 1e-9))
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jacp, jacr, ee, self.hand_body)
        J = np.concatenate([jacp[:, self.arm_v], jacr[:, self.arm_v]], axis=0)
        err = np.concatenate([dp, dr])
        Jpinv = J.T @ np.linalg.solve(J @ J.T + cfg.ik_damping ** 2 * np.eye(6), np.eye(6))
        q = d.qpos[self.arm_q]
        dq = Jpinv @ err + cfg.nullspace_gain * (np.eye(7) - Jpinv @ J) @ (np.asarray(HOME_ARM) - q)
        dq = np.clip(cfg.servo_lead * dq, -cfg.max_joint_step, cfg.max_joint_step)
        return np.clip(q + dq, self.arm_range[:, 0], self.arm_range[:, 1])

    def __repr__(self) -> str:
        return f"SimRobot(convention={self.convention!r}, image_size={self.image_size}, t={self.d.time:.2f} s)"

