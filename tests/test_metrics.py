"""Gini, Lorenz curve and confidence intervals on known vectors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tunnel_marl.evaluation.metrics import _T975, gini, lorenz_curve, mean_ci95, t_quantile_975


@pytest.mark.parametrize("x, expected", [
    ([1, 1, 1], 0.0),
    ([0, 0, 0], 0.0),
    ([5], 0.0),
    ([0, 0, 1], 2.0 / 3.0),          # one robot does everything: (N - 1) / N
    ([0, 1], 0.5),
    ([1, 2, 3], 2.0 / 9.0),          # sum |xi - xj| = 8, / (2 * 9 * 2)
    ([3, 1, 2], 2.0 / 9.0),          # order does not matter
    ([0, 0, 0, 0, 1], 0.8),
])
def test_gini_known_values(x, expected):
    assert gini(x) == pytest.approx(expected, abs=1e-12)


def _gini_pairs(x: np.ndarray) -> float:
    """Mean-absolute-difference definition, written out."""
    n = x.size
    return float(np.abs(x[:, None] - x[None, :]).sum() / (2 * n * n * x.mean())) if x.sum() else 0.0


def test_gini_matches_pairwise_definition_and_lorenz_area():
    rng = np.random.default_rng(3)
    for _ in range(50):
        x = rng.integers(0, 40, size=rng.integers(1, 8)).astype(float)
        pop, work = lorenz_curve(x)
        area = float(np.sum((work[1:] + work[:-1]) / 2 * np.diff(pop)))
        assert gini(x) == pytest.approx(_gini_pairs(x), abs=1e-12)
        assert gini(x) == pytest.approx(1.0 - 2.0 * area if x.sum() else 0.0, abs=1e-12)


def test_gini_vectorized_over_leading_axes_and_scale_invariant():
    rng = np.random.default_rng(0)
    x = rng.integers(0, 20, size=(2, 5, 3)).astype(float)
    x[1, 2] = 0.0  # an all-zero row inside the batch
    g = gini(x)
    assert g.shape == (2, 5)
    for i in range(2):
        for j in range(5):
            assert g[i, j] == pytest.approx(gini(x[i, j]), abs=1e-12)
    assert g[1, 2] == 0.0
    np.testing.assert_allclose(gini(7.5 * x), g, atol=1e-12)


def test_gini_rejects_bad_input():
    with pytest.raises(ValueError, match="non-negative"):
        gini([1, -1, 2])
    with pytest.raises(ValueError, match="empty"):
        gini(np.zeros((2, 0)))
    with pytest.raises(ValueError, match="finite"):
        gini([1.0, np.nan])


def test_lorenz_endpoints_monotone_convex_below_equality():
    rng = np.random.default_rng(1)
    x = rng.integers(0, 30, size=(20, 7)).astype(float)
    pop, work = lorenz_curve(x)
    assert pop.shape == (8,) and work.shape == (20, 8)
    assert pop[0] == 0.0 and pop[-1] == 1.0
    np.testing.assert_array_equal(work[:, 0], 0.0)
    np.testing.assert_allclose(work[:, -1], 1.0)
    assert np.all(np.diff(work, axis=-1) >= -1e-12)          # non-decreasing
    assert np.all(np.diff(work, n=2, axis=-1) >= -1e-12)     # convex
    assert np.all(work <= pop + 1e-12)                       # on or below the line of equality


def test_lorenz_known_curve_and_all_zero():
    pop, work = lorenz_curve([3, 1, 2])
    np.testing.assert_allclose(pop, [0, 1 / 3, 2 / 3, 1])
    np.testing.assert_allclose(work, [0, 1 / 6, 3 / 6, 1])
    _, flat = lorenz_curve([0, 0, 0, 0])
    np.testing.assert_allclose(flat, [0, 0.25, 0.5, 0.75, 1.0])


def test_mean_ci95_known_values():
    mean, half = mean_ci95([1.0, 2.0, 3.0])
    assert mean == pytest.approx(2.0)
    assert half == pytest.approx(4.3027 * 1.0 / math.sqrt(3), rel=1e-4)  # t_{0.975, 2}, s = 1
    mean1, half1 = mean_ci95([4.0])
    assert mean1 == 4.0 and math.isnan(half1)
    m2, h2 = mean_ci95(np.full(10, 3.0))
    assert m2 == pytest.approx(3.0) and h2 == 0.0
    with pytest.raises(ValueError):
        mean_ci95([])


def test_t_quantiles_decrease_towards_normal():
    qs = [t_quantile_975(df) for df in range(1, 200)]
    assert qs[0] == pytest.approx(12.706, abs=1e-3)
    assert qs[29] == pytest.approx(_T975[29], abs=1e-3)
    assert all(a > b for a, b in zip(qs[:-1], qs[1:], strict=True))
    assert t_quantile_975(60) == pytest.approx(2.0003, abs=1e-3)
    assert t_quantile_975(120) == pytest.approx(1.9799, abs=1e-3)
    assert 1.96 < t_quantile_975(10_000) < 1.961
    with pytest.raises(ValueError):
        t_quantile_975(0)
