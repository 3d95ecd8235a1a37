"""findjax: massively parallel simulation trainer for FIND (agentic reset-free residual RL for VLA policies).

The design (data flow sim -> agent -> policy -> rl -> train, the state pytrees, the jit boundaries, where the
robot adapters plug in) is written down in docs/DESIGN.md.

Importing findjax appends ``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` (see ``findjax._xla``),
before jax starts, so vmapped MJX runs at full speed on CPU. Import findjax before anything starts jax.
"""
from findjax import _xla

_xla.apply_cpu_flags()
if _xla.backends_started():  # pragma: no cover - depends on import order in the user's program
    import warnings

    warnings.warn(
        "jax started its backends before findjax was imported, so XLA_FLAGS="
        f"{_xla.CPU_FLAG} may not be in effect; vmapped MJX on CPU can be ~1000x slower. "
        "Import findjax first or export the flag yourself.",
        RuntimeWarning,
        stacklevel=2,
    )

__version__ = "0.1.0"
