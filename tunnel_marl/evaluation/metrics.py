"""Workload inequality and summary statistics (numpy only).

* :func:`gini` -- Gini coefficient of non-negative workloads, vectorized over
  leading axes: input ``(..., N)``, output ``(...)``. Standard (population) formula
  ``G = sum_i sum_j |x_i - x_j| / (2 N^2 mean)``, equal to one minus twice the area
  under the piecewise-linear Lorenz curve; 0 for all-equal or all-zero workloads,
  ``(N - 1) / N`` when one individual does everything (2/3 for 3 robots).
* :func:`lorenz_curve` -- cumulative fraction of the population (poorest first)
  against cumulative fraction of the work, starting at (0, 0) and ending at (1, 1).
* :func:`mean_ci95` -- mean and half-width of a 95% confidence interval of the mean
  (Student t; uses scipy when installed, otherwise a built-in table of t quantiles).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["gini", "lorenz_curve", "mean_ci95", "t_quantile_975"]


def _workloads(x: np.ndarray | list) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0:
        raise ValueError("workloads must have at least one axis (..., N)")
    if a.shape[-1] == 0:
        raise ValueError("workloads need at least one individual (last axis is empty)")
    if not np.all(np.isfinite(a)):
        raise ValueError("workloads must be finite")
    if np.any(a < 0):
        raise ValueError("workloads must be non-negative")
    return a


def gini(x: np.ndarray | list) -> np.ndarray | float:
    """Gini coefficient over the last axis: ``(..., N)`` -> ``(...)`` float64 (a float for 1-D input).

    With the values sorted ascending, ``G = sum_i (2 i - N - 1) x_(i) / (N sum x)``
    (i = 1..N), which equals the mean-absolute-difference form. Zero total gives 0.
    """
    a = np.sort(_workloads(x), axis=-1)
    n = a.shape[-1]
    weights = 2.0 * np.arange(1, n + 1) - n - 1.0
    total = a.sum(axis=-1)
    num = (a * weights).sum(axis=-1)
    g = np.where(total > 0, num / (n * np.where(total > 0, total, 1.0)), 0.0)
    g = np.clip(g, 0.0, 1.0)  # rounding only; the formula lies in [0, (N-1)/N]
    return float(g) if g.ndim == 0 else g


def lorenz_curve(x: np.ndarray | list) -> tuple[np.ndarray, np.ndarray]:
    """Lorenz curve of workloads over the last axis.

    Returns ``pop_frac`` ``(N + 1,)`` = 0, 1/N, ..., 1 and ``work_frac`` ``(..., N + 1)``,
    the cumulative share of the work done by the poorest ``pop_frac`` of the population
    (sorted ascending), starting at 0 and ending at 1. All-zero workloads give the line
    of equality. The curve is convex and lies on or below the line of equality.
    """
    a = np.sort(_workloads(x), axis=-1)
    n = a.shape[-1]
    pop = np.arange(n + 1) / n
    total = a.sum(axis=-1, keepdims=True)
    cum = np.concatenate([np.zeros(a.shape[:-1] + (1,)), np.cumsum(a, axis=-1)], axis=-1)
    equal = np.broadcast_to(pop, cum.shape)
    work = np.where(total > 0, cum / np.where(total > 0, total, 1.0), equal)
    work[..., -1] = 1.0
    return pop, work


# Two-sided 95% Student t quantiles t_{0.975, df} for df = 1..30.
_T975 = (12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281,
         2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860,
         2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423)
_Z975 = 1.959963984540054


def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` >= 1 degrees of freedom.

    scipy when available; otherwise a table for df <= 30 and, beyond, the
    Cornish-Fisher expansion around the normal quantile (error < 1e-4).
    """
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    try:
        from scipy import stats  # optional
    except ImportError:
        stats = None
    if stats is not None:
        return float(stats.t.ppf(0.975, df))
    if df <= len(_T975):
        return _T975[df - 1]
    z, v = _Z975, float(df)
    return (z + (z**3 + z) / (4 * v) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * v**2)
            + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * v**3))


def mean_ci95(values: np.ndarray | list) -> tuple[float, float]:
    """Mean and 95% CI half-width ``t_{0.975, n-1} * s / sqrt(n)`` of the flattened values.

    The half-width is NaN for a single value (no spread can be estimated).
    """
    a = np.asarray(values, dtype=np.float64).ravel()
    if a.size == 0:
        raise ValueError("mean_ci95 needs at least one value")
    mean = float(a.mean())
    if a.size < 2:
        return mean, math.nan
    sd = float(a.std(ddof=1))
    return mean, t_quantile_975(a.size - 1) * sd / math.sqrt(a.size)
