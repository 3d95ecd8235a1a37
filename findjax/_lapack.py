"""Avoid a deadlock of jaxlib 0.10's batched LAPACK kernels on CPU.

jaxlib 0.10's CPU kernels for Cholesky (``potrf``), LU (``getrf``) and triangular solves (``trsm``) may split a
batch into tasks on XLA:CPU's intra-op thread pool and block a pool thread until they finish. When as many such
kernels run at once as the pool has threads, every thread waits on tasks no thread is left to run and the process
hangs. MJX's step runs two batched ``cho_factor`` calls side by side (mass matrix and Newton Hessian, 28 x 28), so
on 2 cores the simulator hung at 128 workspaces and a 2 x 32-workspace training chunk in its second chunk
(``gdb``: both pool threads in ``ParallelBatchMap`` under ``CholeskyFactorization``); no batch size is safe.

:func:`apply` wraps the CPU lowerings of ``cholesky_p``, ``lu_p`` and ``triangular_solve_p``: a batch of more than
one matrix runs as ``lax.map`` over its matrices, one kernel call each. Numbers are unchanged (the same routine on
the same matrices; a test checks bit equality); the kernel's own fan-out over threads is given up (its cost on the
simulator: experiments/NOTES.md). GPU lowerings are untouched; ``FINDJAX_KEEP_LAPACK=1`` leaves jax as it is.
``findjax.sim.workspace`` applies it on import (``import findjax`` itself stays free of jax).
"""
from __future__ import annotations

import os

_MARK = "_findjax_sliced"


def needed() -> bool:
    return os.environ.get("FINDJAX_KEEP_LAPACK") != "1"


def _sliced(prim, rule):
    import jax
    import numpy as np
    from jax._src.interpreters import mlir

    def lowering(ctx, *args, **params):
        avals = ctx.avals_in
        batch_shape = avals[0].shape[:-2]
        batch = int(np.prod(batch_shape)) if batch_shape else 1
        if batch <= 1 or any(a.shape[:-2] != batch_shape for a in avals):
            return rule(ctx, *args, **params)

        def one_by_one(*xs, **_):  # lower_fun passes the params again; the closure has them
            flat = tuple(x.reshape((batch,) + x.shape[-2:]) for x in xs)
            outs = jax.lax.map(lambda m: prim.bind(*m, **params), flat)  # each call: one unbatched matrix
            outs = list(outs) if prim.multiple_results else [outs]
            res = [o.reshape(batch_shape + o.shape[1:]) for o in outs]
            return res if prim.multiple_results else res[0]

        return mlir.lower_fun(one_by_one, multiple_results=prim.multiple_results)(ctx, *args, **params)

    setattr(lowering, _MARK, True)
    return lowering


def apply() -> bool:
    """Wrap the CPU lowerings of batched Cholesky, LU and triangular solves (module docstring); True if wrapped."""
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
