"""The benchmark's headroom step: the best fixed unequal workload, searched on a selection seed.

Contract
--------
* :func:`run_headroom` (unless ``headroom=False``, ``--no-headroom``) runs, before the
  policies are evaluated, a grid search over the fixed unequal workloads
  ``Lorenz(probs, p_reverse)`` (:class:`tunnel_marl.policies.Lorenz`) in the main setting on the
  *selection* seed ``headroom_seed`` (not ``seed``, which stays held out), ``headroom_trials``
  trials per grid point (:func:`headroom_points`: every non-decreasing ``robots``-tuple of
  ``headroom_grid`` values but all zeros, times each of ``headroom_p_reverse``), and Adaptive on
  the same seed for reference, each evaluation on the config's ``backend``.
* The grid point of the highest mean mass (the first one on a tie) becomes the policy
  :data:`~tunnel_marl.evaluation.benchmark_config.HEADROOM_POLICY` (``best_unequal``, kind
  ``"scripted"``; :func:`best_unequal`), which applies only to the settings with ``robots``
  robots (its ``probs`` has one entry per robot).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..policies import Lorenz, make_policy
from ..policies.catalog import BenchPolicy
from ..util.outputs import finite_or_none
from .benchmark_config import HEADROOM_POLICY, BenchmarkConfig
from .evaluate import evaluate
from .metrics import mean_ci95

__all__ = ["best_unequal", "headroom_points", "run_headroom"]


def headroom_points(cfg: BenchmarkConfig) -> list[tuple[tuple[float, ...], float]]:
    """The grid of the headroom search, in search order: (probs, p_reverse) for every non-decreasing
    ``robots``-tuple ``probs`` of ``headroom_grid`` values but all zeros, times each of
    ``headroom_p_reverse``."""
    probs = [p for p in itertools.combinations_with_replacement(sorted(cfg.headroom_grid), cfg.robots)
             if max(p) > 0.0]
    return [(p, r) for p in probs for r in cfg.headroom_p_reverse]


def run_headroom(cfg: BenchmarkConfig, tick: Callable[[int, str], None] | None = None) -> dict[str, Any]:
    """Evaluate every grid point and Adaptive in the main setting on the selection seed; returns
    ``headroom`` of the payload (``best`` is the index of the highest mean mass, the first on a tie).

    ``tick(robot_ticks, what)`` is called after each evaluation (progress).
    """
    start = time.perf_counter()
    params, duration = cfg.params(), cfg.duration
    ticks = cfg.headroom_trials * cfg.robots * math.ceil(duration / params.dt - 1e-9)

    def mass(policy: Any) -> tuple[float | None, float | None]:
        result = evaluate(policy, params, num_trials=cfg.headroom_trials, seed=cfg.headroom_seed,
                          duration=duration, record_every=duration, backend=cfg.backend)
        m, h = mean_ci95(result.mass_g)
        if tick is not None:
            tick(ticks, f"headroom, {policy!r}")
        return finite_or_none(m), finite_or_none(h)

    ada_mean, ada_ci = mass(make_policy("adaptive"))
    grid = []
    for probs, p_reverse in headroom_points(cfg):
        m, h = mass(Lorenz(probs, p_reverse))
        grid.append({"probs": list(probs), "p_reverse": p_reverse, "mass_g_mean": m, "mass_g_ci95": h})
    means = np.array([-np.inf if g["mass_g_mean"] is None else g["mass_g_mean"] for g in grid])
    return {"policy": HEADROOM_POLICY, "seed": cfg.headroom_seed, "trials": cfg.headroom_trials,
            "robots": cfg.robots, "duration_s": duration, "grid_values": list(cfg.headroom_grid),
            "p_reverse_values": list(cfg.headroom_p_reverse),
            "adaptive_mass_g_mean": ada_mean, "adaptive_mass_g_ci95": ada_ci,
            "best": int(np.argmax(means)), "grid": grid, "wall_time_s": time.perf_counter() - start}


def best_unequal(headroom: dict[str, Any]) -> BenchPolicy:
    """The best grid point of :func:`run_headroom` as the policy ``best_unequal`` (its robot count only)."""
    best = headroom["grid"][headroom["best"]]
    return BenchPolicy(HEADROOM_POLICY, Lorenz(best["probs"], best["p_reverse"]), "scripted",
                       robots=int(headroom["robots"]))

