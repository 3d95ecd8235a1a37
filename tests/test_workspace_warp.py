"""The workspace on MJX-Warp (SimConfig.impl="warp"): budgets sized from the scene, overflow counted and undone,
physics beside the JAX path, resets. Runs where warp-lang imports (the `warp` extra; Warp also runs on CPU);
skipped elsewhere. Without warp-lang, asking for it is a clear error (last test)."""
import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from findjax.sim.layouts import sample_layout
from findjax.sim.workspace import DOWN_QUAT, SimConfig, Workspace

HAS_WARP = importlib.util.find_spec("warp") is not None
needs_warp = pytest.mark.skipif(not HAS_WARP, reason="warp-lang is not installed (pip install 'findjax[warp]')")
pytestmark = pytest.mark.xdist_group("warp")
N = 2


@pytest.fixture(scope="module")
def wsw():
    return Workspace(SimConfig(impl="warp", warp_max_workspaces=N))


def _action(ws, target):
    return jnp.asarray(np.concatenate([target, DOWN_QUAT, [0.0]]), jnp.float32)


@needs_warp
def test_budgets_are_sized_from_the_scene(wsw):
    m = wsw.mj_model
    allowed = sum(
        1 for a in range(m.ngeom) for b in range(a + 1, m.ngeom)
        if ((m.geom_contype[a] & m.geom_conaffinity[b]) | (m.geom_contype[b] & m.geom_conaffinity[a]))
        and m.body_weldid[m.geom_bodyid[a]] != m.body_weldid[m.geom_bodyid[b]])
    assert wsw.warp_contacts >= allowed  # a broad-phase slot per allowed pair
    assert wsw.warp_njmax >= 4 * wsw.warp_contacts  # pyramidal condim-3 rows for every contact
    d = wsw.init().data
    assert d._impl.naconmax == wsw.warp_contacts * N and d._impl.njmax == wsw.warp_njmax


@needs_warp
def test_warp_tracks_the_jax_path_and_reports_no_overflow(wsw):
    """The same IK targets on both impls, 25 control steps (0.5 s, the arm moving, the objects resting): the
    gripper lands within 2 mm of where the JAX path puts it and the resting objects stay within 2 mm."""
    wsj = Workspace(SimConfig(impl="jax"))
    keys = jax.random.split(jax.random.PRNGKey(3), N)
    layouts = jax.vmap(sample_layout)(keys)
    targets = np.array([[0.5, 0.1, 0.2], [0.4, -0.15, 0.25]], np.float32)
    acts = jnp.stack([_action(wsw, t) for t in targets])
    out = {}
    for name, ws in (("warp", wsw), ("jax", wsj)):
        def run(lay, a, ws=ws):
            s = jax.vmap(ws.init)(lay)
            s = jax.lax.fori_loop(0, 25, lambda _, x: jax.vmap(ws.step)(x, a), s)
            return s
        out[name] = jax.jit(run)(layouts, acts)
    sw, sj = out["warp"], out["jax"]
    assert not np.any(np.asarray(sw.unstable)) and not np.any(np.asarray(sw.overflow))
    assert np.all(np.isfinite(np.asarray(sw.data.qpos)))
    ee_w, ee_j = np.asarray(sw.data.site_xpos[:, wsw.ee_site]), np.asarray(sj.data.site_xpos[:, wsj.ee_site])
    np.testing.assert_allclose(ee_w, ee_j, atol=2e-3)
    objs = np.asarray(sw.data.qpos[:, 9:]), np.asarray(sj.data.qpos[:, 9:])
    np.testing.assert_allclose(objs[0], objs[1], atol=2e-3)
    assert np.linalg.norm(ee_w - targets, axis=-1).max() < 0.05  # on its way: 25 steps of at most 15 mm


@needs_warp
def test_contact_overflow_is_counted_and_undone():
    """One contact slot per workspace for a scene resting on ~12: the step overflows, is undone and counted."""
    ws = Workspace(SimConfig(impl="warp", warp_contacts=1, warp_max_workspaces=N))
    s0 = jax.jit(jax.vmap(ws.init))(jnp.tile(jnp.asarray(ws.home_qpos[9:]), (N, 1)))
    a = jnp.tile(jnp.concatenate([s0.data.site_xpos[0, ws.ee_site], jnp.asarray(DOWN_QUAT), jnp.zeros(1)]), (N, 1))
    s1 = jax.jit(jax.vmap(ws.step))(s0, a)
    assert np.all(np.asarray(s1.overflow) == 1) and np.all(np.asarray(s1.unstable))
    np.testing.assert_array_equal(np.asarray(s1.data.qpos), np.asarray(s0.data.qpos))  # undone
    s2 = jax.jit(jax.vmap(ws.step))(s1, a)
    assert np.all(np.asarray(s2.overflow) == 1)  # counted once: the workspace waits for its re-layout
    back = jax.jit(jax.vmap(ws.relayout))(s2, s2.data.qpos[:, 9:], jnp.array([True, False]))
    assert np.asarray(back.overflow).tolist() == [0, 1] and np.asarray(back.unstable).tolist() == [False, True]


@needs_warp
def test_restart_on_warp_touches_only_selected_workspaces(wsw):
    keys = jax.random.split(jax.random.PRNGKey(5), N)
    s = jax.jit(jax.vmap(lambda k: wsw.init(sample_layout(k))))(keys)
    a = jnp.stack([_action(wsw, [0.45, 0.1, 0.2])] * N)
    s = jax.jit(lambda x: jax.lax.fori_loop(0, 5, lambda _, y: jax.vmap(wsw.step)(y, a), x))(s)
    new_obj = jax.vmap(sample_layout)(jax.random.split(jax.random.PRNGKey(9), N))
    r = jax.jit(jax.vmap(wsw.restart))(s, new_obj, jnp.array([True, False]), jnp.array([False, False]))
    np.testing.assert_allclose(np.asarray(r.data.qpos[0, 9:]), np.asarray(new_obj[0]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.data.qpos[0, :9]), wsw.home_qpos[:9], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(r.data.qpos[1]), np.asarray(s.data.qpos[1]))
    assert np.asarray(r.t).tolist() == [0, 5]


@pytest.mark.skipif(HAS_WARP, reason="warp-lang is installed here")
def test_asking_for_warp_without_warp_lang_is_a_clear_error(tmp_path, capsys):
    """The library raises WarpUnavailable naming warp-lang; a command reports it in one line, exit status 2."""
    from findjax import cli
    from findjax.sim.workspace import WarpUnavailable

    with pytest.raises(WarpUnavailable, match="warp-lang"):
        Workspace(SimConfig(impl="warp"))
    assert cli.main(["train", "--no-compile-cache", "--out", str(tmp_path / "run"),
                     "--set", "train.sim.impl=warp"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("findjax train: SimConfig.impl='warp' needs warp-lang"), err
    assert not any("Traceback" in line for line in err)


def test_bad_impl_and_budgets_are_rejected():
    with pytest.raises(ValueError, match="SimConfig.impl"):
        SimConfig(impl="cuda")
    with pytest.raises(ValueError, match="SimConfig.warp_contacts"):
        SimConfig(impl="warp", warp_contacts=0)
