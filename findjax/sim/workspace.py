"""The persistent Franka workspace in MJX: model loading, per-workspace reset / step, IK control, scene state.

Every function here acts on ONE workspace and is pure; batch with ``jax.vmap`` (see ``Workspace.batched``).
State is a pytree (``WorkspaceState``). Control runs at ``ctrl_dt`` = 20 ms (50 Hz) with ``n_substeps`` physics
steps of the model's 5 ms timestep.

Action (the paper's 8-D end-effector action): ``[x, y, z, qw, qx, qy, qz, g]`` = target gripper-site position
(world, metres), target hand orientation (unit quaternion, w first) and gripper command g in [0, 1]
(0 = open, 1 = closed). A differential IK (damped least squares on MJX's site Jacobian, one iteration per control
step from the measured joint state, with a null-space pull to the home posture) turns it into joint position
targets for the servos. The motion per control step is bounded (``max_ee_step``, ``max_rot_step``), so a far
target is approached at a bounded speed rather than jumped to.

Bad input, documented clamps (never a NaN in the state):
- any non-finite action entry: the whole action is replaced by the last valid one (hold), ``bad_action`` counts it;
- a quaternion of (near) zero norm: the current hand orientation is kept, ``bad_action`` counts it;
- a quaternion whose float32 norm overflows: normalised after scaling by its largest entry, ``bad_action`` counts it;
- positions are clipped to the workspace box, the gripper command to [0, 1], quaternions renormalised.
Host code that wants an exception instead calls ``check_action`` first.

Unstable physics (a non-finite or exploding state after a step) is detected per workspace: the step is undone
(the pre-step state is kept), ``unstable`` is set and stays set until the workspace is re-laid out.

Two MJX implementations (``SimConfig.impl``): ``"jax"`` (XLA; every allowed contact slot computed every step) and
``"warp"`` (MuJoCo Warp's CUDA kernels through MJX, needs warp-lang: ``pip install findjax[warp]``). Warp holds
contacts and constraint rows in fixed budgets (``naconmax`` contacts shared by all workspaces of a batch,
``njmax`` rows per workspace), sized here from the scene (``Workspace.warp_budgets``). A step that overflows a
budget is treated as unstable physics (undone, ``unstable`` set) and counted in ``overflow``: never silent.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# MJX prints "Failed to import warp" to stdout when warp-lang is absent (findjax runs impl="jax"): on stderr
# instead, so that the commands whose output is JSON (findjax eval, ...) stay parseable
with contextlib.redirect_stdout(sys.stderr):
    from mujoco import mjx

from findjax import _lapack
from findjax.sim import scene as L
from findjax.sim import rotations as rot

# MJX's step factors two batched 28 x 28 matrices side by side; with jaxlib 0.10 on CPU that can deadlock XLA's
# thread pool (seen at 64 and 128 workspaces on 2 cores) unless each kernel call gets one matrix (findjax/_lapack.py)
_lapack.apply()

MJCF_DIR = pathlib.Path(os.environ.get("FINDJAX_MJCF_DIR", pathlib.Path(__file__).resolve().parents[1] / "mjcf"))
SCENE_XML = MJCF_DIR / "workspace.xml"

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
HOME_ARM = (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785398)
FINGER_OPEN = 0.04
# top-down grasp, fingers closing along world y: the hand orientation at the home posture
DOWN_QUAT = (0.0, 1.0, 0.0, 0.0)


class WarpUnavailable(RuntimeError):
    """``SimConfig.impl="warp"`` where warp-lang does not import (the commands report it in one line)."""


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulation settings (closed over by the jitted functions; change them -> one new program)."""

    ctrl_dt: float = 0.02  # control period (s): 50 Hz, as MuJoCo Playground's Panda envs
    ik_damping: float = 0.05  # DLS damping lambda (m / rad scale)
    max_ee_step: float = 0.015  # metres of end-effector motion per control step (0.75 m/s)
    max_rot_step: float = 0.12  # radians of hand rotation per control step (6 rad/s)
    max_joint_step: float = 0.12  # radians per joint per control step
    nullspace_gain: float = 0.05  # pull towards the home posture inside the Jacobian's null space
    servo_lead: float = 3.0  # joint targets lead the measured joints by this times the IK step (servo lag)
    unstable_qvel: float = 100.0  # |qvel| above this (rad/s or m/s) counts as exploding physics
    # precision of the float32 matrix products inside the physics and IK (jax.default_matmul_precision): None keeps
    # JAX's default, which on NVIDIA Ampere/Hopper GPUs is TF32 (10-bit mantissa) and "highest" forces true float32.
    # XLA:CPU computes float32 either way. BENCHMARKS.md has the GPU throughput and instability of both.
    matmul_precision: str | None = None
    impl: str = "jax"  # MJX implementation: "jax" or "warp" (MuJoCo Warp; needs warp-lang)
    # Warp budgets (impl="warp" only): contacts per workspace and constraint rows per workspace (None: sized from
    # the scene, see Workspace.warp_budgets); max_workspaces sizes the contact pool the batch shares
    warp_contacts: int | None = None
    warp_njmax: int | None = None
    warp_max_workspaces: int = 16384
    # workspace box for end-effector targets (world frame, metres)
    ee_low: tuple = (0.2, -0.45, 0.0)
    ee_high: tuple = (0.85, 0.45, 0.55)
    scene_xml: str = str(SCENE_XML)

    def __post_init__(self):
        ok = (None, "default", "high", "highest", "tensorfloat32", "float32", "bfloat16", "bfloat16_3x", "fastest")
        if self.matmul_precision not in ok:
            raise ValueError(f"SimConfig.matmul_precision: one of {ok}, got {self.matmul_precision!r}")
        if self.impl not in ("jax", "warp"):
            raise ValueError(f"SimConfig.impl: 'jax' or 'warp', got {self.impl!r}")
        for k in ("warp_contacts", "warp_njmax"):
            if getattr(self, k) is not None and int(getattr(self, k)) < 1:
                raise ValueError(f"SimConfig.{k}: a positive count or None, got {getattr(self, k)!r}")
        if int(self.warp_max_workspaces) < 1:
            raise ValueError(f"SimConfig.warp_max_workspaces: a positive count, got {self.warp_max_workspaces!r}")


class WorkspaceState(NamedTuple):
    data: mjx.Data
    last_action: jax.Array  # [8] last valid action (held on bad input)
    unstable: jax.Array  # bool: physics went non-finite / exploded; the workspace needs re-layout
    bad_action: jax.Array  # int32: count of actions replaced or clamped for being invalid
    t: jax.Array  # int32: control steps since reset
    overflow: jax.Array  # int32: control steps undone for a Warp contact / constraint budget overflow (jax: 0)


class Thresholds(NamedTuple):
    """Scene-relation thresholds (metres / radians / m/s), written once here and documented in layout.py."""

    cube_half: float = 0.025
    mug_half_z: float = 0.045
    bowl_center: tuple = (0.45, -0.22)
    bowl_inner: float = 0.072  # |dx|, |dy| of a cube centre from the bowl centre for "in bowl"
    in_bowl_max_z: float = 0.09  # a cube higher than this is above the bowl, not in it
    stack_xy: float = 0.03  # centre offset for "on the other cube"
    stack_dz: tuple = (0.04, 0.062)  # height of the top cube's centre above the lower one's
    rest_z_tol: float = 0.008  # a resting cube's centre within this of its supporting height
    flat_cos: float = 0.966  # cos(15 deg): a face is down when a cube axis is this close to vertical
    upright_cos: float = 0.94  # cos(20 deg): the mug's axis within 20 deg of vertical
    cabinet_lo: tuple = (0.545, 0.165)
    cabinet_hi: tuple = (0.775, 0.375)
    cabinet_top: float = 0.14
    drawer_open: float = 0.12  # opening (m) at or above which the drawer is "open"
    drawer_closed: float = 0.02  # opening at or below which it is "closed"
    branch_a: tuple = (0.63, -0.02, 0.22)  # branch segment (world), from the post ...
    branch_b: tuple = (0.53, -0.02, 0.25)  # ... to the tip
    hang_dist: float = 0.03  # handle loop centre within this of the branch axis
    hang_min_z: float = 0.12  # and the mug's centre this high: hanging, not standing
    reach_lo: tuple = (0.25, -0.42, -0.01)
    reach_hi: tuple = (0.8, 0.42, 0.42)
    table_lo: tuple = (-0.2, -0.55)
    table_hi: tuple = (0.9, 0.55)
    grasp_dist: float = 0.035  # object centre within this of the gripper site
    rest_lin: float = 0.05
    rest_ang: float = 0.8


def check_action(action) -> np.ndarray:
    """Host-side validation: raise ValueError naming what is wrong with an 8-D action (or a batch of them)."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape[-1:] != (8,):
        raise ValueError(f"action must have last dimension 8 (pos 3, quat 4, gripper 1), got shape {a.shape}")
    names = ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]
    bad = ~np.isfinite(a)
    if bad.any():
        idx = sorted({names[i] for i in np.nonzero(bad)[-1]})
        raise ValueError(f"action has non-finite entries in {', '.join(idx)}")
    qn = np.linalg.norm(a[..., 3:7], axis=-1)
    if (qn < 1e-6).any():
        raise ValueError("action quaternion (qw, qx, qy, qz) has zero norm")
    g = a[..., 7]
    if ((g < 0) | (g > 1)).any():
        raise ValueError(f"gripper command must be in [0, 1] (0 open, 1 closed), got {g.min()}..{g.max()}")
    return a


class Workspace:
    """One workspace's model and pure functions. Build once; share across jitted programs."""

    def __init__(self, config: SimConfig = SimConfig(), thresholds: Thresholds = Thresholds()):
        self.config = config
        self.th = thresholds
        self.mj_model = mujoco.MjModel.from_xml_path(config.scene_xml)
        m = self.mj_model
        self.n_substeps = int(round(config.ctrl_dt / m.opt.timestep))
        if abs(self.n_substeps * m.opt.timestep - config.ctrl_dt) > 1e-9:
            raise ValueError(f"ctrl_dt={config.ctrl_dt} is not a multiple of the timestep {m.opt.timestep}")
        self.impl = config.impl
        if self.impl == "warp":
            from mujoco.mjx import warp as mjxw

            if not mjxw.WARP_INSTALLED:
                raise WarpUnavailable("SimConfig.impl='warp' needs warp-lang (pip install 'findjax[warp]'), which "
                                      "does not import here")
            import warp

            # no banner or per-kernel load lines on stdout (commands print JSON there); warnings still show
            warp.config.quiet = True
            warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)
            self.warp_contacts, self.warp_njmax = self.warp_budgets()
            self._warp_template = self._warp_data_template()
        self.model = self.put_model()
        name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
        self.arm_qadr = np.array([m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, j)] for j in ARM_JOINTS])
        self.arm_dadr = np.array([m.jnt_dofadr[name(mujoco.mjtObj.mjOBJ_JOINT, j)] for j in ARM_JOINTS])
        self.arm_range = m.jnt_range[[name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in ARM_JOINTS]].astype(np.float32)
        self.finger_qadr = np.array([m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, j)] for j in ("finger_left", "finger_right")])
        self.drawer_qadr = int(m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, "drawer")])
        self.obj_qadr = {o: int(m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, o)]) for o in ("cube_a", "cube_b", "mug")}
        self.obj_dadr = {o: int(m.jnt_dofadr[name(mujoco.mjtObj.mjOBJ_JOINT, o)]) for o in ("cube_a", "cube_b", "mug")}
        self.ee_site = name(mujoco.mjtObj.mjOBJ_SITE, "ee")
        self.handle_site = name(mujoco.mjtObj.mjOBJ_SITE, "mug_handle")
        self.hand_body = name(mujoco.mjtObj.mjOBJ_BODY, "hand")
        self.key_home = name(mujoco.mjtObj.mjOBJ_KEY, "home")
        self.home_qpos = m.key_qpos[self.key_home].astype(np.float32).copy()
        self.home_ctrl = m.key_ctrl[self.key_home].astype(np.float32).copy()
        self.ee_low = np.asarray(config.ee_low, np.float32)
        self.ee_high = np.asarray(config.ee_high, np.float32)
        # Traced once per process: a program that vmaps or scans these (the loop, the evaluator, a training chunk,
        # the recovery inside the chunk) reuses the traced jaxpr instead of tracing MJX's position stages and step
        # again, seconds of Python each on CPU. XLA inlines them, so the compiled programs are unchanged.
        self.init = jax.jit(self.init)
        self.step = jax.jit(self.step)

    def put_model(self) -> mjx.Model:
        """``mj_model`` on the device for this workspace's impl (call again after editing ``mj_model``)."""
        model = mjx.put_model(self.mj_model, impl=self.impl)
        if self.impl == "warp":
            # Warp prints every overflow from its kernels: keep the budget ones (also counted, ``overflow``), not
            # the solver's iteration-limit notices (a few Newton iterations per step is this scene's design)
            from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType as O

            quiet = int(O.ALL & ~(O.ITERATIONS | O.LS_ITERATIONS))
            model = model.replace(opt=model.opt.replace(_impl=model.opt._impl.replace(warn_overflow=quiet)))
        return model

    def warp_budgets(self) -> tuple[int, int]:
        """(contacts, constraint rows) per workspace for impl="warp": the config's, else sized from the scene.

        Contacts: the JAX path's contact slots (the allowed geom pairs' contacts under ``max_geom_pairs`` /
        ``max_contact_points``), and at least one per allowed pair (Warp's broad phase keeps a candidate slot for
        each overlapping pair). Rows: the JAX path's row count for that many contacts (pyramidal cones: 2 (condim
        - 1) rows a contact, plus the joint limits and equality rows it allocates)."""
        cfg, m = self.config, self.mj_model
        dj = mjx.make_data(mjx.put_model(m, impl="jax"), impl="jax")
        ncon_jax, nefc_jax = int(dj._impl.contact.dist.shape[0]), int(dj._impl.efc_J.shape[0])
        pairs = 0
        for a in range(m.ngeom):
            for b in range(a + 1, m.ngeom):
                allowed = (m.geom_contype[a] & m.geom_conaffinity[b]) | (m.geom_contype[b] & m.geom_conaffinity[a])
                if allowed and m.body_weldid[m.geom_bodyid[a]] != m.body_weldid[m.geom_bodyid[b]]:
                    pairs += 1
        pairs += m.npair
        contacts = int(cfg.warp_contacts or max(ncon_jax, pairs))
        rows_per_contact = 2 * (int(m.geom_condim.max()) - 1) if m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL \
            else int(m.geom_condim.max())
        other_rows = max(0, nefc_jax - rows_per_contact * ncon_jax)
        njmax = int(cfg.warp_njmax or rows_per_contact * contacts + other_rows)
        return contacts, njmax

    def _warp_data_template(self):
        """One workspace's Warp Data on the host, as numpy leaves; the contact pool (shared by the batch,
        ``naconmax`` long) as (shape, dtype, fill) so that programs fill it on the device instead of carrying
        it as a constant."""
        with contextlib.redirect_stdout(sys.stderr):
            d = mjx.make_data(self.mj_model, impl="warp", njmax=self.warp_njmax, device=jax.devices("cpu")[0],
                              naconmax=self.warp_contacts * int(self.config.warp_max_workspaces))

        def leaf(x):
            x = np.asarray(x)
            if x.size > 4096 and (x.size == 0 or np.all(x == x.flat[0])):
                return ("fill", x.shape, x.dtype, x.flat[0] if x.size else 0)
            return x

        return jax.tree.map(leaf, d)

    def _warp_make_data(self) -> mjx.Data:
        fill = lambda x: jnp.full(x[1], x[3], x[2]) if isinstance(x, tuple) and x and x[0] == "fill" else jnp.asarray(x)  # noqa: E731
        return jax.tree.map(fill, self._warp_template, is_leaf=lambda x: isinstance(x, tuple) and x[:1] == ("fill",))

    # ------------------------------------------------------------------ state
    def make_data(self, qpos: jax.Array) -> mjx.Data:
        """Data at ``qpos`` at rest, with every position-dependent quantity the observations read (body, geom,
        site and camera poses, the Jacobians' ``cdof`` and ``subtree_com``, the mass matrix, actuator lengths).

        Not contacts, constraints, forces or accelerations: the next ``mjx.step`` computes all of them from qpos
        and qvel before it integrates (its solver starts from ``qacc_warmstart``, zero here either way), and
        nothing reads them before that step. The collision and constraint stages are most of what XLA compiles
        for an init, and the scene recovery inside every loop and training chunk carries the same stages:
        leaving them out took the cold test suite from 1076 s to 767 s on 2 cores (``python -m pytest``). The
        poses agree with a full ``mjx.forward`` to float rounding (tests/test_workspace.py checks them against
        C MuJoCo)."""
        m = self.model
        if self.impl == "warp":
            # Warp: data built per workspace (inside the caller's vmap, as Playground's resets do); the contact
            # pool is shared by the batch. Warp's MJX exposes no separate position stages: a full forward.
            d = self._warp_make_data()
            d = d.replace(qpos=qpos.astype(d.qpos.dtype), ctrl=jnp.asarray(self.home_ctrl, d.ctrl.dtype))
            return mjx.forward(m, d)
        d = mjx.make_data(self.model)
        d = d.replace(qpos=qpos.astype(d.qpos.dtype), ctrl=jnp.asarray(self.home_ctrl, d.ctrl.dtype))
        with jax.default_matmul_precision(self.config.matmul_precision):
            for stage in (mjx.kinematics, mjx.com_pos, mjx.camlight, mjx.tendon, mjx.crb, mjx.factor_m,
                          mjx.transmission):
                d = stage(m, d)
            return d

    def init(self, object_qpos: jax.Array | None = None) -> WorkspaceState:
        """A workspace with the arm at home and the objects at ``object_qpos`` (qpos[9:], default: the keyframe)."""
        qpos = jnp.asarray(self.home_qpos)
        if object_qpos is not None:
            qpos = qpos.at[9:].set(object_qpos)
        d = self.make_data(qpos)
        ee = d.site_xpos[self.ee_site]
        a0 = jnp.concatenate([ee, jnp.asarray(DOWN_QUAT, ee.dtype), jnp.zeros((1,), ee.dtype)])
        zero = jnp.array(0, jnp.int32)
        return WorkspaceState(d, a0, jnp.array(False), zero, zero, zero)

    def restart(self, state: WorkspaceState, object_qpos: jax.Array, relayout: jax.Array,
                home: jax.Array) -> WorkspaceState:
        """Between episodes, both of the loop's resets in one pass (one ``make_data``):

        - ``relayout`` (scene recovery): the objects and drawer replaced by ``object_qpos`` (qpos[9:]) at rest,
          the arm home, the workspace's counters reset: exactly ``init(object_qpos)``;
        - ``home`` (the arm home between episodes): the arm and fingers at the home posture, at rest, the gripper
          open, the held action home; the objects and the drawer keep their positions and velocities, so an
          object still in the hand is let go where it is, and the counters (``unstable``, ``bad_action``, ``t``)
          are kept. The way home is not simulated: a robot's retract (up, then home;
          ``findjax.robot.sim_robot.SimRobot.go_home`` servos it) is assumed to touch nothing.

        Neither: the workspace untouched. ``relayout`` wins where both are set."""
        d = state.data
        arm = relayout | home
        qpos = jnp.where(relayout, d.qpos.at[9:].set(object_qpos.astype(d.qpos.dtype)), d.qpos)
        qpos = jnp.where(arm, qpos.at[:9].set(jnp.asarray(self.home_qpos[:9], d.qpos.dtype)), qpos)
        qvel = jnp.where(relayout, jnp.zeros_like(d.qvel), d.qvel.at[:9].set(0.0))
        dn = self.make_data(qpos).replace(qvel=qvel)
        ee = dn.site_xpos[self.ee_site]
        a0 = jnp.concatenate([ee, jnp.asarray(DOWN_QUAT, ee.dtype), jnp.zeros((1,), ee.dtype)]).astype(
            state.last_action.dtype)
        zero = jnp.zeros_like(state.t)
        fresh = WorkspaceState(dn, a0, jnp.where(relayout, False, state.unstable),
                               jnp.where(relayout, zero, state.bad_action), jnp.where(relayout, zero, state.t),
                               jnp.where(relayout, zero, state.overflow))
        out = jax.tree.map(lambda a, b: jnp.where(arm, a, b), fresh._replace(data=None), state._replace(data=None))
        return out._replace(data=state.data.where(arm, dn))  # Data.where: Warp's shared contact pool kept whole

    def relayout(self, state: WorkspaceState, object_qpos: jax.Array, where: jax.Array) -> WorkspaceState:
        """Scene recovery: where ``where`` is true, replace the objects and drawer (qpos[9:]), zero their
        velocities and send the arm home; elsewhere leave the workspace untouched (``restart``)."""
        return self.restart(state, object_qpos, where, jnp.zeros_like(where))

    def home_arm(self, state: WorkspaceState, where: jax.Array) -> WorkspaceState:
        """Where ``where`` is true, the arm home between episodes, the objects as they are (``restart``)."""
        return self.restart(state, state.data.qpos[9:], jnp.zeros_like(where), where)

    # ---------------------------------------------------------------- control
    def sanitize(self, state: WorkspaceState, action: jax.Array):
        """Documented clamps for bad input (see module docstring). Returns (action, n_bad)."""
        finite = jnp.all(jnp.isfinite(action))
        a = jnp.where(finite, action, state.last_action)
        q = a[3:7]
        q_max = jnp.max(jnp.abs(q))
        # scaled first, so the norm of a huge quaternion does not overflow; by 1/sqrt twice, as 1/q_max of a huge
        # q_max is a denormal that XLA:CPU flushes to zero
        r = jax.lax.rsqrt(jnp.maximum(q_max, 1e-30))
        qs = q * r * r
        cur_q = state.data.xquat[self.hand_body]
        zero_q = q_max * jnp.linalg.norm(qs) < 1e-6
        overflow = ~jnp.isfinite(jnp.linalg.norm(q)) & finite
        quat = jnp.where(zero_q, cur_q, qs / jnp.maximum(jnp.linalg.norm(qs), 1e-9))
        pos = jnp.clip(a[:3], self.ee_low, self.ee_high)
        g = jnp.clip(a[7:8], 0.0, 1.0)
        n_bad = (~finite).astype(jnp.int32) + (zero_q | overflow).astype(jnp.int32)
        return jnp.concatenate([pos, quat, g]), n_bad

    def ik_targets(self, d: mjx.Data, action: jax.Array) -> jax.Array:
        """One damped-least-squares IK iteration: joint targets (7) moving the gripper site towards ``action``."""
        cfg = self.config
        ee = d.site_xpos[self.ee_site]
        cur_q = d.xquat[self.hand_body]
        dp = action[:3] - ee
        dp = dp * jnp.minimum(1.0, cfg.max_ee_step / jnp.maximum(jnp.linalg.norm(dp), 1e-9))
        dr = rot.to_rotvec(rot.mul(action[3:7], rot.conj(cur_q)))
        dr = dr * jnp.minimum(1.0, cfg.max_rot_step / jnp.maximum(jnp.linalg.norm(dr), 1e-9))
        jacp, jacr = mjx.jac(self.model, d, ee, self.hand_body)
        J = jnp.concatenate([jacp[self.arm_dadr].T, jacr[self.arm_dadr].T], axis=0)  # [6, 7]
        err = jnp.concatenate([dp, dr])
        JJt = J @ J.T + (cfg.ik_damping**2) * jnp.eye(6, dtype=J.dtype)
        Jpinv = J.T @ jnp.linalg.solve(JJt, jnp.eye(6, dtype=J.dtype))  # [7, 6]
        q = d.qpos[self.arm_qadr]
        null = jnp.eye(7, dtype=J.dtype) - Jpinv @ J
        dq = Jpinv @ err + cfg.nullspace_gain * null @ (jnp.asarray(HOME_ARM, q.dtype) - q)
        dq = jnp.clip(cfg.servo_lead * dq, -cfg.max_joint_step, cfg.max_joint_step)
        return jnp.clip(q + dq, self.arm_range[:, 0], self.arm_range[:, 1])

    def step(self, state: WorkspaceState, action: jax.Array) -> WorkspaceState:
        """One control step (``n_substeps`` physics steps) of one workspace."""
        action, n_bad = self.sanitize(state, action.astype(state.last_action.dtype))
        d0 = state.data
        with jax.default_matmul_precision(self.config.matmul_precision):
            with jax.named_scope("findjax_ik"):
                q_target = self.ik_targets(d0, action)
                finger = FINGER_OPEN * (1.0 - action[7:8])
                ctrl = jnp.concatenate([q_target, finger]).astype(d0.ctrl.dtype)
            d = d0.replace(ctrl=ctrl)
            d = jax.lax.fori_loop(0, self.n_substeps, lambda _, x: mjx.step(self.model, x), d)
        ok = (
            jnp.all(jnp.isfinite(d.qpos))
            & jnp.all(jnp.isfinite(d.qvel))
            & (jnp.max(jnp.abs(d.qvel)) < self.config.unstable_qvel)
        )
        over = self.budget_overflow(d)
        ok = ok & ~over
        good = ok & ~state.unstable
        d = d0.where(good, d)
        return WorkspaceState(
            data=d,
            last_action=action,
            unstable=state.unstable | ~ok,
            bad_action=state.bad_action + n_bad,
            t=state.t + 1,
            overflow=state.overflow + (over & ~state.unstable).astype(jnp.int32),
        )

    def budget_overflow(self, d: mjx.Data) -> jax.Array:
        """bool: the step ran out of a Warp contact or constraint budget (contacts or rows were dropped);
        always False for impl="jax", whose buffers hold every allowed contact. The solver's iteration-limit
        notices are not overflows."""
        if self.impl != "warp":
            return jnp.array(False)
        from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType as O

        mask = int(O.ALL & ~(O.ITERATIONS | O.LS_ITERATIONS))
        return (d._impl.overflow & mask) != 0

    # ------------------------------------------------------------ observation
    def proprio(self, state: WorkspaceState) -> jax.Array:
        """[16]: 7 joint positions, gripper opening, gripper-site position (3), hand quaternion (4), gripper cmd."""
        d = state.data
        return jnp.concatenate(
            [
                d.qpos[self.arm_qadr],
                jnp.sum(d.qpos[self.finger_qadr], keepdims=True),
                d.site_xpos[self.ee_site],
                d.xquat[self.hand_body],
                state.last_action[7:8],
            ]
        )

    def ee_pose(self, state: WorkspaceState):
        return state.data.site_xpos[self.ee_site], state.data.xquat[self.hand_body]

    def scene_state(self, state: WorkspaceState) -> jax.Array:
        """The scene-state vector z (layout in ``findjax.sim.scene``)."""
        th = self.th
        d = state.data
        q = d.qpos
        pa, qa = q[self.obj_qadr["cube_a"] : self.obj_qadr["cube_a"] + 3], q[self.obj_qadr["cube_a"] + 3 : self.obj_qadr["cube_a"] + 7]
        pb, qb = q[self.obj_qadr["cube_b"] : self.obj_qadr["cube_b"] + 3], q[self.obj_qadr["cube_b"] + 3 : self.obj_qadr["cube_b"] + 7]
        pm, qm = q[self.obj_qadr["mug"] : self.obj_qadr["mug"] + 3], q[self.obj_qadr["mug"] + 3 : self.obj_qadr["mug"] + 7]
        drawer = q[self.drawer_qadr]
        grip = jnp.sum(q[self.finger_qadr])
        ee = d.site_xpos[self.ee_site]
        handle = d.site_xpos[self.handle_site]

        def vel(o):
            v = d.qvel[self.obj_dadr[o] : self.obj_dadr[o] + 6]
            return (jnp.linalg.norm(v[:3]) < th.rest_lin) & (jnp.linalg.norm(v[3:]) < th.rest_ang)

        bc = jnp.asarray(th.bowl_center)
        in_bowl = lambda p: jnp.all(jnp.abs(p[:2] - bc) < th.bowl_inner) & (p[2] < th.in_bowl_max_z)  # noqa: E731

        def on_top(p_top, p_low):
            dz = p_top[2] - p_low[2]
            return (jnp.linalg.norm(p_top[:2] - p_low[:2]) < th.stack_xy) & (dz > th.stack_dz[0]) & (dz < th.stack_dz[1])

        def flat(qc):
            R = rot.to_mat(qc)
            return jnp.max(jnp.abs(R[2, :])) > th.flat_cos

        def inside(p, lo, hi):
            return jnp.all(p >= jnp.asarray(lo)) & jnp.all(p <= jnp.asarray(hi))

        def on_table_footprint(p):
            return inside(p[:2], th.table_lo, th.table_hi)

        def on_cabinet(p, half):
            return inside(p[:2], th.cabinet_lo, th.cabinet_hi) & (jnp.abs(p[2] - (th.cabinet_top + half)) < th.rest_z_tol + 0.004)

        def grasped(p, width):
            return (jnp.linalg.norm(p - ee) < th.grasp_dist) & (grip < width + 0.004) & (grip > width - 0.015)

        a_in, b_in = in_bowl(pa), in_bowl(pb)
        a_on_b, b_on_a = on_top(pa, pb), on_top(pb, pa)
        mug_up = rot.to_mat(qm)[2, 2] > th.upright_cos
        # distance of the handle loop centre from the branch axis segment
        A, B = jnp.asarray(th.branch_a), jnp.asarray(th.branch_b)
        s = jnp.clip(jnp.dot(handle - A, B - A) / jnp.dot(B - A, B - A), 0.0, 1.0)
        hang = (jnp.linalg.norm(handle - (A + s * (B - A))) < th.hang_dist) & (pm[2] > th.hang_min_z)
        cube_rest_z = lambda p: jnp.abs(p[2] - th.cube_half) < th.rest_z_tol  # noqa: E731
        a_tab = cube_rest_z(pa) & ~a_in & on_table_footprint(pa)
        b_tab = cube_rest_z(pb) & ~b_in & on_table_footprint(pb)
        mug_tab = mug_up & (jnp.abs(pm[2] - th.mug_half_z) < th.rest_z_tol) & on_table_footprint(pm)
        off = lambda p: (p[2] < -0.05) | ~on_table_footprint(p)  # noqa: E731
        flags = {
            "a_in_bowl": a_in, "b_in_bowl": b_in, "a_on_b": a_on_b, "b_on_a": b_on_a,
            "mug_on_tree": hang, "mug_upright": mug_up,
            "a_reachable": inside(pa, th.reach_lo, th.reach_hi), "b_reachable": inside(pb, th.reach_lo, th.reach_hi),
            "mug_reachable": inside(pm, th.reach_lo, th.reach_hi),
            "a_on_table": a_tab, "b_on_table": b_tab, "mug_on_table": mug_tab,
            "drawer_open": drawer >= th.drawer_open, "drawer_closed": drawer <= th.drawer_closed,
            "a_flat": flat(qa), "b_flat": flat(qb),
            "a_on_cabinet": on_cabinet(pa, th.cube_half), "b_on_cabinet": on_cabinet(pb, th.cube_half),
            "a_grasped": grasped(pa, 2 * th.cube_half), "b_grasped": grasped(pb, 2 * th.cube_half),
            "mug_grasped": grasped(pm, 0.06),
            "a_off_table": off(pa), "b_off_table": off(pb), "mug_off_table": off(pm),
            "a_at_rest": vel("cube_a"), "b_at_rest": vel("cube_b"), "mug_at_rest": vel("mug"),
        }
        f = jnp.stack([flags[n] for n in L.FLAG_NAMES]).astype(jnp.float32)
        base = jnp.concatenate([pa, qa, pb, qb, pm, qm, drawer[None], grip[None], ee]).astype(jnp.float32)
        return jnp.concatenate([base, f])

    # ---------------------------------------------------------------- batching
    def batched(self):
        """(init, step, scene_state) vmapped over a leading workspace axis, not jitted (callers jit chunks)."""
        return jax.vmap(self.init), jax.vmap(self.step), jax.vmap(self.scene_state)
