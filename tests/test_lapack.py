"""findjax._lapack: batched Cholesky / LU / triangular solves on CPU in slices that cannot deadlock XLA's pool."""
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import findjax.sim.workspace  # noqa: F401  (applies the slicing, as every simulator program does)
from findjax import _lapack

pytestmark = pytest.mark.skipif(not _lapack.needed(), reason="FINDJAX_KEEP_LAPACK=1: jax's lowerings as shipped")


def _spd(key, batch, n):
    k = jax.random.normal(key, (batch, n, n))
    return k @ jnp.swapaxes(k, -1, -2) + n * jnp.eye(n)


def test_the_lowerings_are_wrapped_and_call_the_kernel_one_matrix_at_a_time():
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg

    for prim in (linalg.cholesky_p, linalg.lu_p, linalg.triangular_solve_p):
        assert getattr(mlir._platform_specific_lowerings["cpu"][prim].rule, _lapack._MARK, False), prim
    a = jnp.zeros((2, 32, 28, 28))
    hlo = jax.jit(jnp.linalg.cholesky).lower(a).as_text()
    calls = [line for line in hlo.splitlines() if "lapack_spotrf" in line and "custom_call" in line]
    assert calls and all("tensor<28x28xf32>" in c and "32x28x28" not in c for c in calls), calls


@pytest.mark.parametrize("batch", [83, 200, (3, 70)])
def test_a_sliced_batch_gives_the_same_numbers_as_the_kernel_on_each_slice(batch):
    shape = batch if isinstance(batch, tuple) else (batch,)
    n_total = int(np.prod(shape))
    a = _spd(jax.random.PRNGKey(n_total), n_total, 28)
    rhs = jax.random.normal(jax.random.PRNGKey(1), (n_total, 28))
    chol = jax.jit(lambda m: jnp.linalg.cholesky(m))
    solve = jax.jit(lambda m, v: jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(m), True), v[..., None])[..., 0])
    lu_solve = jax.jit(lambda m, v: jnp.linalg.solve(m, v[..., None])[..., 0])
    whole = [f(a.reshape(shape + (28, 28)), *([rhs.reshape(shape + (28,))] if f is not chol else []))
             for f in (chol, solve, lu_solve)]
    # one matrix at a time, as jax ships the kernel for an unbatched call
    parts = [[f(a[i:i + 1], *([rhs[i:i + 1]] if f is not chol else [])) for i in range(0, n_total, 25)]
             for f in (chol, solve, lu_solve)]
    for w, p in zip(whole, parts):
        w = np.asarray(w).reshape((n_total,) + np.asarray(p[0]).shape[1:])[::25]
        np.testing.assert_array_equal(w, np.concatenate(p))
    ref = np.linalg.cholesky(np.asarray(a, np.float64))
    np.testing.assert_allclose(np.asarray(whole[0]).reshape(ref.shape), ref, rtol=1e-4, atol=1e-4)
    x = np.linalg.solve(np.asarray(a, np.float64), np.asarray(rhs, np.float64)[..., None])[..., 0]
    for w in whole[1:]:
        np.testing.assert_allclose(np.asarray(w).reshape(x.shape), x, rtol=1e-3, atol=1e-4)


def test_gradients_and_vmap_pass_through_the_sliced_lowering():
    a = _spd(jax.random.PRNGKey(3), 120, 28)
    g = jax.jit(jax.grad(lambda m: jnp.sum(jnp.linalg.cholesky(m))))(a)
    assert g.shape == a.shape and bool(jnp.isfinite(g).all())
    v = jax.jit(jax.vmap(jnp.linalg.cholesky))(a.reshape(4, 30, 28, 28))
    np.testing.assert_array_equal(np.asarray(v).reshape(a.shape), np.asarray(jax.jit(jnp.linalg.cholesky)(a)))


def test_two_batched_factorisations_side_by_side_finish():
    """The program that hung jaxlib 0.10 on 2 cores: two independent 256 x 28 x 28 Cholesky loops in one jit."""
    code = textwrap.dedent("""
        import findjax.sim.workspace, jax, jax.numpy as jnp  # the import applies the slicing
        k = jax.random.normal(jax.random.PRNGKey(0), (256, 28, 28))
        a = k @ jnp.swapaxes(k, -1, -2) + 28 * jnp.eye(28)
        def f(x, y):
            def body(i, c):
                x, y = c
                return (x + 0 * jnp.linalg.cholesky(x), y + 0 * jnp.linalg.solve(y, jnp.eye(28)))
            return jax.lax.fori_loop(0, 20, body, (x, y))
        jax.block_until_ready(jax.jit(f)(a, a + 1.0))
        print("finished")
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu")  # the session's XLA flags and compilation cache (conftest.py)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240, env=env, cwd=root)
    assert out.returncode == 0 and "finished" in out.stdout, out.stderr[-2000:]
