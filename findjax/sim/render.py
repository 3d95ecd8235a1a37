"""Rendering for people: one workspace from the third-person and wrist cameras, to PNG frames or an MP4.

MuJoCo's offscreen renderer (C MuJoCo, on the host) draws each camera; OpenCV (imported lazily) resizes and
encodes. Frames are uint8 RGB ``[T, H, W * n_cameras, 3]``, the cameras side by side in the order given.

What can be rendered (``states_or_qpos``): a ``WorkspaceState`` (or an ``mjx.Data``, or anything with
``.data.qpos`` / ``.qpos``), a list of them, or a qpos array. The last axis is the model's ``nq``. Without
``index`` there is no batch axis: ``[nq]`` is one frame, ``[T, nq]`` (e.g. a ``lax.scan`` rollout of one
workspace) is T frames. With ``index=i`` the axis just before ``nq`` is the workspace batch and workspace i is
drawn: ``[B, nq]`` -> one frame, ``[T, B, nq]`` -> T frames. Only positions are needed (velocities do not change
a picture); each frame runs ``mj_forward`` on a host ``MjData``.

Headless OpenGL: MuJoCo picks its GL backend from ``MUJOCO_GL`` when ``mujoco`` is first imported. If the user
has not set ``MUJOCO_GL``, this module sets it to ``egl`` where libEGL is installed (Mesa's software EGL works on
machines without a GPU; NVIDIA's EGL on GPU machines), else to ``osmesa`` where libOSMesa is, else leaves it unset
(``import mujoco`` then still works, and ``gl_backend()`` says why nothing renders); and if ``mujoco`` was already
imported without a backend choice, it points MuJoCo's renderer at the EGL context class before the first context
is created. A user's own ``MUJOCO_GL``
(``egl``, ``osmesa``, ``glfw``) is always kept. ``gl_backend()`` says whether a context can be made.
Debian/Ubuntu packages for EGL without a GPU: ``libegl1 libegl-mesa0 libgl1-mesa-dri`` (or ``libosmesa6`` with
``MUJOCO_GL=osmesa``).
"""
from __future__ import annotations

import os

_USER_GL = os.environ.get("MUJOCO_GL", "").strip()


def _headless_default() -> str | None:
    """``egl`` where libEGL is installed, else ``osmesa`` where libOSMesa is, else None. MuJoCo imports the chosen
    backend's library when ``mujoco`` is imported, so naming one that is absent would break ``import mujoco``."""
    import ctypes.util

    for name, lib in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(lib):
            return name
    return None


_DEFAULT_GL = None if _USER_GL else _headless_default()
if _DEFAULT_GL:
    os.environ["MUJOCO_GL"] = _DEFAULT_GL  # takes effect if mujoco is imported after this module

import pathlib  # noqa: E402
from typing import Sequence  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

DEFAULT_CAMERAS = ("third_person", "wrist")
DEFAULT_SIZE = (240, 320)  # (height, width) of each camera's view

_backend: dict = {}


def _install_default_backend() -> None:
    """Point MuJoCo's renderer at EGL when mujoco was imported before MUJOCO_GL had a value."""
    if _USER_GL or _DEFAULT_GL != "egl":
        return
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # pragma: no cover - older mujoco layouts read MUJOCO_GL at import only
        return
    if getattr(gl_context, "_MUJOCO_GL", "egl") == "":
        from mujoco.egl import GLContext as EGLContext

        gl_context.GLContext = EGLContext


def gl_backend() -> tuple[str | None, str]:
    """(backend, message): the OpenGL backend rendering will use, or None and why no context could be made.
    Probes once per process by creating a tiny offscreen context."""
    if "result" in _backend:
        return _backend["result"]
    name = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not name:
        result = (None, "no OpenGL backend: MUJOCO_GL is unset and neither libEGL nor libOSMesa is installed. "
                        "Headless Linux: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri (MUJOCO_GL=egl) "
                        "or libosmesa6 (MUJOCO_GL=osmesa).")
        _backend["result"] = result
        return result
    try:
        _install_default_backend()
        from mujoco.rendering.classic import gl_context

        if getattr(gl_context, "GLContext", None) is None:
            raise RuntimeError("MuJoCo has no GL context class (MUJOCO_GL disabled?)")
        ctx = gl_context.GLContext(8, 8)
        ctx.make_current()
        ctx.free()
        result = (name, f"MUJOCO_GL={name} works")
    except Exception as e:  # noqa: BLE001 - any GL failure means "cannot render here"
        result = (None, f"no OpenGL context with MUJOCO_GL={name}: {type(e).__name__}: {e}. "
                        "Headless Linux: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri (MUJOCO_GL=egl) "
                        "or libosmesa6 (MUJOCO_GL=osmesa).")
    _backend["result"] = result
    return result


def _require_gl() -> None:
    name, msg = gl_backend()
    if name is None:
        raise RuntimeError(msg)


def _cv2():
    try:
        import cv2
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("findjax.sim.render needs OpenCV: pip install opencv-python-headless") from e
    return cv2


# --------------------------------------------------------------------------- inputs
def qpos_sequence(mj_model: mujoco.MjModel, states_or_qpos, index: int | None = None) -> np.ndarray:
    """float64 [T, nq] positions to draw (rules in the module docstring); raises ValueError on bad input."""
    x = states_or_qpos
    if _has_qpos(x):  # first: a WorkspaceState is itself a (named) tuple
        q = _qpos_of(x)
    elif isinstance(x, (list, tuple)) and len(x) and _has_qpos(x[0]):
        q = np.stack([_qpos_of(s) for s in x])
    else:
        q = np.asarray(x, dtype=np.float64)
    nq = mj_model.nq
    if q.ndim == 0 or q.shape[-1] != nq:
        raise ValueError(f"states_or_qpos: last axis must be the model's nq={nq}, got shape {q.shape}")
    if index is not None:
        if q.ndim < 2:
            raise ValueError(f"index={index} given but qpos of shape {q.shape} has no batch axis")
        B = q.shape[-2]
        if not -B <= int(index) < B:
            raise ValueError(f"index={index} out of range for a batch of {B} workspaces")
        q = q[..., int(index), :]
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2:
        raise ValueError(
            f"states_or_qpos: expected [nq] or [T, nq] (or a batch axis before nq with index=...), got shape {q.shape}"
        )
    if q.shape[0] == 0:
        raise ValueError("states_or_qpos: no frames to render")
    if not np.all(np.isfinite(q)):
        bad = np.nonzero(~np.all(np.isfinite(q), axis=-1))[0]
        raise ValueError(f"states_or_qpos: non-finite qpos in frame(s) {bad[:10].tolist()}")
    return q.astype(np.float64)


def _has_qpos(x) -> bool:
    return hasattr(x, "qpos") or hasattr(getattr(x, "data", None), "qpos")


def _qpos_of(x) -> np.ndarray:
    d = x.data if hasattr(getattr(x, "data", None), "qpos") else x
    return np.asarray(d.qpos, dtype=np.float64)


def _camera_ids(mj_model: mujoco.MjModel, cameras: Sequence) -> list[int]:
    if isinstance(cameras, (str, int)):
        cameras = (cameras,)
    if len(cameras) == 0:
        raise ValueError("cameras: at least one camera")
    names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(mj_model.ncam)]
    ids = []
    for c in cameras:
        cid = c if isinstance(c, (int, np.integer)) else mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, c)
        if not -1 <= cid < mj_model.ncam or (isinstance(c, str) and cid < 0):
            raise ValueError(f"camera {c!r} not in the model; cameras: {names} (or -1 for the free camera)")
        ids.append(int(cid))
    return ids


def _model_of(ws_or_model) -> mujoco.MjModel:
    if isinstance(ws_or_model, mujoco.MjModel):
        return ws_or_model
    m = getattr(ws_or_model, "mj_model", None)
    if not isinstance(m, mujoco.MjModel):
        raise ValueError("ws: a findjax Workspace (with .mj_model) or a mujoco.MjModel")
    return m


# --------------------------------------------------------------------------- rendering
def render_frames(
    ws,
    states_or_qpos,
    cameras: Sequence = DEFAULT_CAMERAS,
    size: tuple[int, int] = DEFAULT_SIZE,
    index: int | None = None,
) -> np.ndarray:
    """uint8 [T, H, W * len(cameras), 3] RGB: each frame's camera views side by side.

    ``ws``: a ``Workspace`` (or an ``MjModel``); ``size``: (height, width) of one view. Views larger than the
    model's offscreen buffer (``<visual><global offwidth/offheight>``) are rendered at the largest size that fits
    with the same aspect ratio and resized with OpenCV.
    """
    m = _model_of(ws)
    H, W = (int(v) for v in size)
    if H < 1 or W < 1:
        raise ValueError(f"size: (height, width) of positive pixels, got {size}")
    q = qpos_sequence(m, states_or_qpos, index)
    cam_ids = _camera_ids(m, cameras)
    _require_gl()
    scale = min(1.0, m.vis.global_.offheight / H, m.vis.global_.offwidth / W)
    rh, rw = max(1, int(H * scale)), max(1, int(W * scale))
    d = mujoco.MjData(m)
    out = np.empty((q.shape[0], H, W * len(cam_ids), 3), np.uint8)
    cv2 = _cv2() if (rh, rw) != (H, W) else None
    with mujoco.Renderer(m, rh, rw) as r:
        for t in range(q.shape[0]):
            d.qpos[:] = q[t]
            d.qvel[:] = 0.0
            mujoco.mj_forward(m, d)
            for k, cid in enumerate(cam_ids):
                r.update_scene(d, camera=cid)
                img = r.render()
                if cv2 is not None:
                    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_LINEAR)
                out[t, :, k * W : (k + 1) * W] = img
    return out


def _check_frames(frames) -> np.ndarray:
    f = np.asarray(frames)
    if f.ndim == 3:
        f = f[None]
    if f.ndim != 4 or f.shape[-1] != 3 or f.dtype != np.uint8 or f.shape[0] == 0:
        raise ValueError(f"frames: uint8 [T, H, W, 3] RGB expected, got {f.dtype} {f.shape}")
    return f


def write_video(path, frames, fps: float = 50.0) -> pathlib.Path:
    """Write RGB frames to an MP4 (OpenCV's 'mp4v' codec). Returns the path."""
    cv2 = _cv2()
    f = _check_frames(frames)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    H, W = f.shape[1:3]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (W, H))
    if not vw.isOpened():
        raise RuntimeError(f"{path}: OpenCV could not open an mp4v video writer")
    try:
        for img in f:
            vw.write(np.ascontiguousarray(img[..., ::-1]))
    finally:
        vw.release()
    return path


def write_pngs(directory, frames, prefix: str = "frame") -> list[pathlib.Path]:
    """Write RGB frames as ``{prefix}_{t:05d}.png`` into ``directory`` (created). Returns the paths."""
    cv2 = _cv2()
    f = _check_frames(frames)
    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for t, img in enumerate(f):
        p = directory / f"{prefix}_{t:05d}.png"
        if not cv2.imwrite(str(p), np.ascontiguousarray(img[..., ::-1])):
            raise RuntimeError(f"{p}: OpenCV could not write the PNG")
        paths.append(p)
    return paths


def render_rollout(
    ws,
    qpos_trajectory,
    path,
    fps: float | None = None,
    cameras: Sequence = DEFAULT_CAMERAS,
    size: tuple[int, int] = DEFAULT_SIZE,
    index: int | None = None,
):
    """Render a rollout and write it: ``path`` ending in ``.mp4`` -> a video (``fps`` defaults to the control
    rate, 1 / ctrl_dt), ending in ``.png`` -> the first frame as one image, anything else -> a directory of
    PNG frames. Returns what ``write_video`` / ``write_pngs`` return."""
    frames = render_frames(ws, qpos_trajectory, cameras=cameras, size=size, index=index)
    path = pathlib.Path(path)
    if path.suffix.lower() == ".mp4":
        if fps is None:
            cfg = getattr(ws, "config", None)
            fps = 1.0 / cfg.ctrl_dt if cfg is not None else 50.0
        return write_video(path, frames, fps)
    if path.suffix.lower() == ".png":
        return write_pngs(path.parent, frames[:1], prefix=path.stem)[0].rename(path)
    return write_pngs(path, frames)


def project(mj_model: mujoco.MjModel, qpos, camera, points, size: tuple[int, int] = DEFAULT_SIZE) -> np.ndarray:
    """Pixel (row, col) of world ``points`` [N, 3] in ``camera``'s view of size (H, W) at ``qpos`` (pinhole model
    with MuJoCo's vertical field of view); a point behind the camera gets NaN. For tests and overlays."""
    m = _model_of(mj_model)
    cid = _camera_ids(m, (camera,))[0]
    if cid < 0:
        raise ValueError("project: a model camera, not the free camera")
    d = mujoco.MjData(m)
    d.qpos[:] = qpos_sequence(m, qpos)[0]
    mujoco.mj_forward(m, d)
    H, W = size
    R = d.cam_xmat[cid].reshape(3, 3)  # columns: camera x (right), y (up), z (backwards) in world
    rel = (np.asarray(points, np.float64).reshape(-1, 3) - d.cam_xpos[cid]) @ R
    f = 0.5 * H / np.tan(np.deg2rad(m.cam_fovy[cid]) / 2)
    depth = -rel[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        col = W / 2 + f * rel[:, 0] / depth
        row = H / 2 - f * rel[:, 1] / depth
    px = np.stack([row, col], -1)
    px[depth <= 0] = np.nan
    return px


def main(argv=None) -> int:  # pragma: no cover - exercised by hand / the README
    """``python -m findjax.sim.render OUT.mp4|OUT.png|OUT_DIR [--layouts N] [--seed S]``: render N freshly
    sampled layouts of the workspace (no physics) from both cameras."""
    import argparse

    import findjax  # noqa: F401
    import jax

    from findjax.sim import layouts
    from findjax.sim.workspace import SimConfig, Workspace

    ap = argparse.ArgumentParser(prog="python -m findjax.sim.render", description=main.__doc__)
    ap.add_argument("out")
    ap.add_argument("--layouts", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fps", type=float, default=1.0)
    args = ap.parse_args(argv)
    ws = Workspace(SimConfig())
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.layouts)
    obj = np.asarray(jax.jit(jax.vmap(layouts.sample_layout))(keys))
    q = np.repeat(ws.home_qpos[None].astype(np.float64), args.layouts, 0)
    q[:, 9:] = obj
    print(render_rollout(ws, q, args.out, fps=args.fps))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
