"""A deadlock in jaxlib 0.10's batched LAPACK kernels on CPU, and how findjax avoids it.

jaxlib 0.10's CPU kernels for Cholesky (``potrf``), LU (``getrf``) and triangular solves (``trsm``) split a batch
whose buffer is larger than 256 KiB into tasks on XLA:CPU's intra-op thread pool and then block, on a pool thread,
until those tasks finish. When as many such kernels run at once as the pool has threads (XLA runs independent
operations of one program concurrently; the pool has one thread per core), every thread waits on tasks that no
thread is left to run, and the process hangs with no CPU use. Measured on this project's 2-core machine: two
batched Cholesky factorisations of 84 x 28 x 28 float32 matrices in one jitted loop hang, 83 do not (the 256 KiB
line); two LU solves of 4096 x 6 x 6 hang too. MJX factors the mass matrix and the Newton solver's Hessian (both
nv x nv, nv = 28 for the workspace) with ``cho_factor``, and its step runs two of them side by side: the bare
simulator at 128 workspaces hung (``gdb``: both pool threads in ``ParallelBatchMap`` under
``CholeskyFactorization``), as did a training sweep's evaluation of 2 x 32 episodes.

:func:`apply` wraps the CPU lowerings of ``cholesky_p``, ``lu_p`` and ``triangular_solve_p``: a batch over the limit
runs as ``lax.map`` over slices of at most 256 KiB (padded with identity matrices and zero right-hand sides), each
of which the kernel runs inline. Numbers are unchanged (the same LAPACK routine on the same matrices; a test
checks bit equality); only the kernel's own fan-out over threads is given up, which a 2-core machine does not have
to spare. It is applied whatever the jaxlib version (jaxlib 0.11's open-source builds are reported to run these
kernels inline, which slicing leaves as it is; not checked here: no jaxlib 0.11 wheel for Python 3.11). GPU
lowerings are untouched. ``FINDJAX_KEEP_LAPACK=1`` leaves jax as it is. ``findjax.sim.workspace`` applies it on
import (``import findjax`` itself stays free of jax, for the robot host's adapters).
"""
from __future__ import annotations

import os

INLINE_BYTES = 1 << 18  # jaxlib 0.10 fans a batched LAPACK call out over threads above this many bytes
_MARK = "_findjax_sliced"


def needed() -> bool:
    return os.environ.get("FINDJAX_KEEP_LAPACK") != "1"


def slice_rows(avals) -> int:
    """Matrices per slice for operands batched alike (``shape[:-2]``): their matrices take at most INLINE_BYTES."""
    per = sum(a.shape[-2] * a.shape[-1] * a.dtype.itemsize for a in avals)
    return max(1, INLINE_BYTES // per)


def _sliced(prim, rule):
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax._src.interpreters import mlir

    def lowering(ctx, *args, **params):
        avals = ctx.avals_in
        batch_shape = avals[0].shape[:-2]
        batch = int(np.prod(batch_shape)) if batch_shape else 1
        rows = slice_rows(avals)
        if batch <= rows or any(a.shape[:-2] != batch_shape for a in avals):
            return rule(ctx, *args, **params)
        n_slices = -(-batch // rows)
        pad = n_slices * rows - batch

        def by_slices(*xs, **_):  # lower_fun passes the params again; the closure has them
            parts = []
            for i, x in enumerate(xs):
                mat = x.shape[-2:]
                flat = x.reshape((batch,) + mat)
                if pad:  # identity matrices for the factored operand, zeros for right-hand sides; dropped below
                    fill = jnp.eye(*mat, dtype=x.dtype) if i == 0 else jnp.zeros(mat, x.dtype)
                    flat = jnp.concatenate([flat, jnp.broadcast_to(fill, (pad,) + mat)])
                parts.append(flat.reshape((n_slices, rows) + mat))
            outs = jax.lax.map(lambda s: prim.bind(*s, **params), tuple(parts))
            outs = list(outs) if prim.multiple_results else [outs]
            res = [o.reshape((n_slices * rows,) + o.shape[2:])[:batch].reshape(batch_shape + o.shape[2:])
                   for o in outs]
            return res if prim.multiple_results else res[0]

        return mlir.lower_fun(by_slices, multiple_results=prim.multiple_results)(ctx, *args, **params)

    setattr(lowering, _MARK, True)
    return lowering


def apply() -> bool:
    """Wrap the CPU lowerings of batched Cholesky, LU and triangular solves (see the module docstring). True if they are wrapped."""
    if not needed():
        return False
    try:
        from jax._src.interpreters import mlir
        from jax._src.lax import linalg

        table = mlir._platform_specific_lowerings["cpu"]
        done = False
        for prim in (linalg.cholesky_p, linalg.lu_p, linalg.triangular_solve_p):
            entry = table.get(prim)
            if entry is None:  # pragma: no cover - jax without a CPU LAPACK lowering for it
                continue
            if not getattr(entry.rule, _MARK, False):
                mlir.register_lowering(prim, _sliced(prim, entry.rule), platform="cpu", inline=entry.inline)
            done = True
        return done
    except Exception:  # pragma: no cover - jax's private lowering tables moved: leave jax as it is
        return False
