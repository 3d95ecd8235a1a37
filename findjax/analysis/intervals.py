"""The 95 % confidence interval of a mean over seeds (Student's t), the one helper every report uses."""
from __future__ import annotations

import math

import numpy as np

_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262,
        10: 2.228, 12: 2.179, 15: 2.131, 20: 2.086, 25: 2.060}


def t95(df: int) -> float:
    """Two-sided 95 % Student-t quantile for ``df`` degrees of freedom (table; df >= 30 uses the normal 1.96)."""
    if df < 1:
        raise ValueError(f"t95: degrees of freedom must be >= 1, got {df}")
    if df >= 30:
        return 1.96
    return _T95.get(df) or _T95[max(k for k in _T95 if k <= df)]


def ci95(x, axis: int = 0) -> np.ndarray | float:
    """Half-width of the 95 % interval of the mean of ``x`` along ``axis`` (NaN with fewer than two values)."""
    x = np.asarray(x, np.float64)
    n = x.shape[axis]
    if n < 2:
        out = np.full(np.delete(x.shape, axis), np.nan)
        return float(out) if out.ndim == 0 else out
    out = t95(n - 1) * x.std(axis=axis, ddof=1) / math.sqrt(n)
    return float(out) if np.ndim(out) == 0 else out


def mean_ci95(x) -> tuple[float, float]:
    """``(mean, half-width of its 95 % interval)`` of a 1-D sample."""
    x = np.asarray(x, np.float64).ravel()
    return float(x.mean()), ci95(x)
