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


def nanmean_ci95(x, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and 95 % half-width along ``axis`` over the finite values only (a curve whose seeds start logging at
    different points): the mean is NaN where no value is finite, the half-width where fewer than two are."""
    x = np.moveaxis(np.asarray(x, np.float64), axis, 0)
    ok = np.isfinite(x)
    n = ok.sum(0)
    xs = np.where(ok, x, 0.0)
    mean = np.divide(xs.sum(0), n, out=np.full(n.shape, np.nan), where=n > 0)
    dev = np.where(ok, x - mean, 0.0)
    var = np.divide((dev ** 2).sum(0), n - 1, out=np.full(n.shape, np.nan), where=n > 1)
    t = np.array([t95(int(k) - 1) if k > 1 else np.nan for k in np.ravel(n)]).reshape(n.shape)
    half = np.where(n > 1, t * np.sqrt(var) / np.sqrt(np.maximum(n, 1)), np.nan)
    return mean, half
