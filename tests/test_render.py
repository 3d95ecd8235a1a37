"""Rendering: camera views with the objects where the geometry says, batch/index selection, PNG and MP4 round trips,
the headless GL default. Skipped (with the reason) where no OpenGL context can be made."""
import os
import subprocess
import sys

import findjax  # noqa: F401
from findjax.sim import render as R  # noqa: I001  (first: sets the MUJOCO_GL default)

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from findjax.sim.workspace import SimConfig, Workspace, WorkspaceState

BACKEND, WHY = R.gl_backend()
pytestmark = pytest.mark.skipif(BACKEND is None, reason=WHY)
SIZE = (120, 160)


@pytest.fixture(scope="module")
def ws():
    return Workspace(SimConfig())


def _qa(ws):
    return ws.obj_qadr["cube_a"]


def _red(img):
    img = img.astype(int)
    return (img[..., 0] > 140) & (img[..., 1] < 90) & (img[..., 2] < 90)


def _red_near(img, rc, half=5):
    r, c = (int(round(v)) for v in rc)
    return int(_red(img[max(r - half, 0) : r + half + 1, max(c - half, 0) : c + half + 1]).sum())


def test_third_person_shows_the_red_cube_where_it_is(ws):
    q0 = ws.home_qpos.astype(np.float64)
    q1 = q0.copy()
    q1[_qa(ws) : _qa(ws) + 3] = (0.30, -0.08, 0.025)  # move the red cube nearer the robot, beside cube b
    frames = R.render_frames(ws, np.stack([q0, q1]), cameras=("third_person",), size=SIZE)
    assert frames.shape == (2, *SIZE, 3) and frames.dtype == np.uint8
    assert frames.std() > 20  # not a blank or uniform image
    p0, p1 = (R.project(ws.mj_model, q, "third_person", [q[_qa(ws) : _qa(ws) + 3]], SIZE)[0] for q in (q0, q1))
    assert np.linalg.norm(p0 - p1) > 8  # the move is visible at this resolution
    for t, (here, there) in enumerate(((p0, p1), (p1, p0))):
        assert _red_near(frames[t], here) >= 6, (t, here)
        assert _red_near(frames[t], there) <= 1, (t, there)
        # red pixels are few (one small cube), i.e. the view is not dominated by a colour
        assert 6 <= _red(frames[t]).sum() < 0.05 * frames[t].shape[0] * frames[t].shape[1]


def test_both_cameras_side_by_side(ws):
    f = R.render_frames(ws, ws.home_qpos, size=SIZE)
    assert f.shape == (1, SIZE[0], 2 * SIZE[1], 3)
    third, wrist = f[0, :, : SIZE[1]], f[0, :, SIZE[1] :]
    assert wrist.std() > 3 and third.std() > 20
    assert np.abs(third.astype(int) - wrist.astype(int)).mean() > 10
    # single-camera renders are the halves of the side-by-side frame
    np.testing.assert_array_equal(R.render_frames(ws, ws.home_qpos, cameras=("wrist",), size=SIZE)[0], wrist)


def test_wrist_camera_looks_past_the_fingers(ws):
    m = ws.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = ws.home_qpos
    mujoco.mj_forward(m, d)
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
    forward = -d.cam_xmat[cid].reshape(3, 3)[:, 2]
    assert forward[2] < -0.7  # with the hand pointing down, the wrist view looks down at the table
    # and the table (its checker colours, r > g > b, warm) fills much of the view
    img = R.render_frames(ws, ws.home_qpos, cameras=("wrist",), size=SIZE)[0].astype(int)
    warm = (img[..., 0] > img[..., 2] + 25) & (img[..., 1] > img[..., 2])
    assert warm.mean() > 0.3


def test_state_inputs_batches_and_errors(ws):
    nq = ws.mj_model.nq
    q0 = ws.home_qpos.astype(np.float32)
    q1 = q0.copy()
    q1[_qa(ws) : _qa(ws) + 3] = (0.30, -0.08, 0.025)
    batch = np.stack([q0, q1])  # [B=2, nq]

    def state(qpos):
        d = mjx.make_data(ws.model).replace(qpos=jnp.asarray(qpos))
        z = jnp.zeros(qpos.shape[:-1])
        return WorkspaceState(d, jnp.zeros(qpos.shape[:-1] + (8,)), z.astype(bool), *[z.astype(jnp.int32)] * 3)

    ref = R.render_frames(ws, np.stack([q0, q1]), cameras=("third_person",), size=SIZE)
    one = R.render_frames(ws, state(batch), cameras=("third_person",), size=SIZE, index=1)
    np.testing.assert_array_equal(one[0], ref[1])
    # a [T, B, nq] rollout of a batch, workspace 0 -> T frames; a list of single states
    seq = R.render_frames(ws, state(np.stack([batch, batch[::-1], batch])), cameras=("third_person",), size=SIZE, index=0)
    np.testing.assert_array_equal(seq, ref[[0, 1, 0]])
    lst = R.render_frames(ws, [state(q1), state(q0)], cameras=("third_person",), size=SIZE)
    np.testing.assert_array_equal(lst, ref[::-1])
    # bigger than the offscreen buffer: rendered smaller, resized
    big = R.render_frames(ws, q0, cameras=(0,), size=(600, 800))
    assert big.shape == (1, 600, 800, 3) and big.std() > 20
    with pytest.raises(ValueError, match="nq"):
        R.render_frames(ws, np.zeros(nq - 1))
    with pytest.raises(ValueError, match="non-finite"):
        R.render_frames(ws, np.full(nq, np.nan))
    with pytest.raises(ValueError, match="third_person"):
        R.render_frames(ws, q0, cameras=("top",))
    with pytest.raises(ValueError, match="batch axis"):
        R.render_frames(ws, q0, index=0)
    with pytest.raises(ValueError, match="out of range"):
        R.render_frames(ws, batch, index=2)
    with pytest.raises(ValueError, match="frames"):
        R.write_pngs("/nonexistent-never-written", np.zeros((2, 4, 4), np.float32))


def test_png_and_mp4_round_trip(ws, tmp_path):
    import cv2

    q = np.repeat(ws.home_qpos[None].astype(np.float64), 5, 0)
    q[:, _qa(ws)] += np.linspace(0.0, 0.1, 5)  # the red cube slides along x
    frames = R.render_frames(ws, q, size=(64, 80))
    assert frames.shape == (5, 64, 160, 3)
    assert not np.array_equal(frames[0], frames[-1])
    paths = R.write_pngs(tmp_path / "png", frames)
    assert [p.name for p in paths] == [f"frame_{t:05d}.png" for t in range(5)]
    np.testing.assert_array_equal(cv2.imread(str(paths[3]))[..., ::-1], frames[3])  # PNG is lossless
    mp4 = R.write_video(tmp_path / "clip.mp4", frames, fps=10)
    cap = cv2.VideoCapture(str(mp4))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    assert (int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))) == (64, 160)
    read = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        read.append(img[..., ::-1])
    cap.release()
    assert len(read) == 5
    assert np.abs(np.stack(read).astype(int) - frames.astype(int)).mean() < 12  # lossy codec, same pictures
    # render_rollout dispatches on the path
    out = R.render_rollout(ws, q[:2], tmp_path / "roll.mp4", size=(64, 80))
    assert int(cv2.VideoCapture(str(out)).get(cv2.CAP_PROP_FRAME_COUNT)) == 2
    png = R.render_rollout(ws, q[:1], tmp_path / "still.png", size=(64, 80))
    assert png.name == "still.png" and cv2.imread(str(png)).shape == (64, 160, 3)
    assert len(R.render_rollout(ws, q[:3], tmp_path / "dir", size=(64, 80))) == 3


def _fresh_python(code: str):
    """``code`` in a new interpreter with MUJOCO_GL unset (this checkout first on its path); it must exit 0."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return r


def test_headless_default_when_mujoco_was_imported_first(tmp_path):
    """MUJOCO_GL unset and mujoco imported before findjax.sim.render: rendering still works (EGL)."""
    code = (
        "import mujoco, numpy as np\n"
        "from findjax.sim import render as R\n"
        "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos=\"0 0 2\"/>"
        "<geom type=\"box\" size=\".1 .1 .1\" rgba=\"1 0 0 1\"/></worldbody></mujoco>')\n"
        "f = R.render_frames(m, np.zeros(0), cameras=(-1,), size=(32, 32))\n"
        "import os; print(os.environ['MUJOCO_GL'], f.shape, int(f[0, ..., 0].max()))\n"
    )
    r = _fresh_python(code)
    gl, shape, red = r.stdout.split(" ", 1)[0], r.stdout.split("(")[1].split(")")[0], int(r.stdout.split()[-1])
    assert gl == "egl" and shape == "1, 32, 32, 3" and red > 100


def test_no_gl_library_leaves_mujoco_importable():
    """MUJOCO_GL unset on a host with neither libEGL nor libOSMesa (GPU images often ship without them): importing
    findjax.sim.render names no backend, so ``import mujoco`` still works, and gl_backend() says what to install."""
    code = (
        "import ctypes.util\n"
        "ctypes.util.find_library = lambda name: None\n"
        "from findjax.sim import render as R\n"
        "import mujoco, os\n"
        "name, msg = R.gl_backend()\n"
        "print(repr(os.environ.get('MUJOCO_GL')), name, msg)\n"
    )
    r = _fresh_python(code)
    assert r.stdout.startswith("None None no OpenGL backend: MUJOCO_GL is unset"), r.stdout
    assert "libegl1" in r.stdout and "libosmesa6" in r.stdout
