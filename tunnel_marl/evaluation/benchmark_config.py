"""The settings of ``tunnel-marl benchmark``: :class:`BenchmarkConfig` and the evaluation settings
(:func:`settings`) it makes.

Contract
--------
* :class:`BenchmarkConfig` checks every field when made: a wrong one is a one-line ``ValueError``
  naming it, before any work (a headroom grid over :data:`MAX_HEADROOM_POINTS` points, a
  headroom seed equal to the held-out seed ...).
* Settings (:func:`settings`): the main one, a growing tunnel with ``robots`` robots
  (``trials`` trials); then, with ``generalization_trials`` trials, growing tunnels with
  each of ``generalization_robots`` (2, 5, 8; the main robot count is not repeated) and
  a fixed tunnel of each of ``fixed_lengths`` BL (5 and 15), shortest first, with ``robots``
  robots. The model parameters are the defaults apart from ``n_robots`` and ``fixed_length``:
  trials keep the model's ``trial_duration`` (3 h), so the observation's ``time`` field means
  the same as in training, and a shorter ``duration_s`` (``--quick``) stops them early.
* Where the evaluations run: ``backend`` (None: in this process; a
  :class:`~tunnel_marl.evaluation.ray_backend.RayBackend`: as Ray tasks, the command line's
  ``--ray``) changes no number; ``benchmark.json`` records it with the rest of the config.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..model.limits import (
    MAX_ROBOTS,
    MAX_TICKS,
    MAX_TRIALS,
    PARAM_BOUNDS,
    Bound,
    check_count,
    check_flag,
    check_seed,
)
from ..model.params import TunnelParams, make_params
from ..util.units import SECONDS_PER_HOUR
from .ray_backend import RayBackend

__all__ = ["GROWING", "HEADROOM_POLICY", "MAX_HEADROOM_POINTS", "BenchmarkConfig", "Setting", "check_values",
           "fixed_setting_name", "settings"]

HEADROOM_POLICY = "best_unequal"
"""Name of the headroom step's best grid point among the policies."""
GROWING = "growing"
"""Name of the growing-tunnel settings."""
MAX_HEADROOM_POINTS = 10_000
"""Most grid points of the headroom search (a larger grid is a ValueError before any work)."""
PROBABILITY = Bound(0.0, 1.0)


def check_values(label: str, values: Any, bound: Bound, allow_empty: bool = False) -> tuple[float, ...]:
    """``values`` as a tuple of distinct floats inside ``bound``; a one-line ValueError naming ``label``."""
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        raise ValueError(f"{label} must be a sequence of numbers, got {values!r}")
    out: list[float] = []
    for v in values:
        number = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
        if not (number and math.isfinite(v) and bound.contains(float(v))):
            raise ValueError(f"{label} must each be in {bound}, got {v!r}")
        out.append(float(v))
    if not out and not allow_empty:
        raise ValueError(f"{label} must hold at least one value")
    twice = sorted({v for v in out if out.count(v) > 1})
    if twice:
        raise ValueError(f"{label} holds {twice[0]:g} more than once")
    return tuple(out)


@dataclass(frozen=True)
class BenchmarkConfig:
    """Settings of one benchmark run."""

    trials: int = 200
    """Trials per policy in the main setting."""
    seed: int = 1000
    """Seed of every evaluation (SB3 training runs use seeds 0-99, ES training trials seeds of
    10,000 and more, so this one is held out)."""
    robots: int = 3
    """Robots per tunnel in the main setting, the fixed tunnels and the headroom search."""
    duration_s: float | None = None
    """Simulated time per trial, s; None: the model's trial_duration (3 h)."""
    generalization_trials: int | None = None
    """Trials per policy in the other settings; None: ``trials``."""
    generalization_robots: tuple[int, ...] = (2, 5, 8)
    """Robot counts of the other growing-tunnel settings."""
    fixed_lengths: tuple[float, ...] = (5.0, 15.0)
    """Lengths of the fixed-tunnel settings, BL (one setting each)."""
    record_every: float = 60.0
    """Interval of the mass time series, s."""
    min_bin_decisions: int = 20
    """Fewest decisions for a length bin to be shown in the behaviour plot."""
    headroom: bool = True
    """Search the best fixed unequal workload and benchmark it as ``best_unequal``."""
    headroom_seed: int = 999
    """Seed of the headroom search (the selection seed; must differ from ``seed``, which stays held out)."""
    headroom_trials: int = 100
    """Trials per grid point of the headroom search."""
    headroom_grid: tuple[float, ...] = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0)
    """Entrance probabilities of the headroom grid (every sorted ``robots``-tuple of them but all zeros)."""
    headroom_p_reverse: tuple[float, ...] = (0.0, 0.3, 0.6, 1.0)
    """Give-up probabilities of the headroom grid."""
    quick: bool = False
    """Smoke configuration (:meth:`quick_config`)."""
    backend: RayBackend | None = None
    """Where the evaluations run: None in this process, a RayBackend on Ray (same results)."""

    @classmethod
    def quick_config(cls, **overrides: Any) -> BenchmarkConfig:
        """Seconds instead of minutes: 8 trials of 0.5 h, 4 trials per generalization setting and per
        point of a headroom grid of probs from (0, 0.5, 1) and p_reverse 0 or 1."""
        return cls(**{"trials": 8, "duration_s": 1800.0, "generalization_trials": 4, "headroom_trials": 4,
                      "headroom_grid": (0.0, 0.5, 1.0), "headroom_p_reverse": (0.0, 1.0), "quick": True,
                      **overrides})

    def __post_init__(self) -> None:
        if self.backend is not None and not isinstance(self.backend, RayBackend):
            raise ValueError(f"backend must be None or a RayBackend, got {self.backend!r:.100}")
        check_count("trials", self.trials, MAX_TRIALS)
        check_count("robots", self.robots, MAX_ROBOTS)
        check_count("min_bin_decisions", self.min_bin_decisions, MAX_TRIALS * MAX_TICKS)
        check_seed(self.seed)
        if self.generalization_trials is not None:
            check_count("generalization_trials", self.generalization_trials, MAX_TRIALS)
        for n in self.generalization_robots:
            check_count("generalization_robots", n, MAX_ROBOTS)
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be > 0 s, got {self.duration_s!r}")
        object.__setattr__(self, "fixed_lengths",
                           check_values("fixed_lengths", self.fixed_lengths, PARAM_BOUNDS["fixed_length"],
                                        allow_empty=True))
        check_flag("headroom", self.headroom)
        check_seed(self.headroom_seed, "headroom_seed")
        if self.headroom and self.headroom_seed == self.seed:
            raise ValueError(f"headroom_seed must differ from seed ({self.seed}): the headroom search "
                             "selects on its own seed so that the benchmark's seed stays held out")
        check_count("headroom_trials", self.headroom_trials, MAX_TRIALS)
        grid = check_values("headroom_grid", self.headroom_grid, PROBABILITY)
        if max(grid) == 0.0:
            raise ValueError("headroom_grid needs a value > 0 (all-zero probs are left out of the grid)")
        object.__setattr__(self, "headroom_grid", grid)
        object.__setattr__(self, "headroom_p_reverse",
                           check_values("headroom_p_reverse", self.headroom_p_reverse, PROBABILITY))
        points = self.headroom_size
        if self.headroom and points > MAX_HEADROOM_POINTS:
            raise ValueError(f"the headroom grid has {points} points for {self.robots} robots, more than "
                             f"the limit of {MAX_HEADROOM_POINTS}: give fewer headroom_grid values, "
                             "or no headroom")

    @property
    def gen_trials(self) -> int:
        return self.trials if self.generalization_trials is None else self.generalization_trials

    @property
    def headroom_size(self) -> int:
        """Number of grid points of the headroom search (:func:`headroom_points`)."""
        n = len(self.headroom_grid)
        probs = math.comb(n + self.robots - 1, self.robots) - (1 if 0.0 in self.headroom_grid else 0)
        return probs * len(self.headroom_p_reverse)

    def params(self, robots: int | None = None, fixed_length: float | None = None) -> TunnelParams:
        """Model parameters of a setting: the defaults apart from n_robots and fixed_length."""
        return make_params(n_robots=self.robots if robots is None else int(robots), fixed_length=fixed_length)

    @property
    def duration(self) -> float:
        return float(self.params().trial_duration if self.duration_s is None else self.duration_s)

    def to_dict(self) -> dict[str, Any]:
        """The config as recorded in ``benchmark.json``."""
        return {**dataclasses.asdict(self), "duration_s": self.duration,
                "hours": self.duration / SECONDS_PER_HOUR, "generalization_trials": self.gen_trials,
                "generalization_robots": list(self.generalization_robots),
                "fixed_lengths": list(self.fixed_lengths), "headroom_grid": list(self.headroom_grid),
                "headroom_p_reverse": list(self.headroom_p_reverse), "params": self.params().to_dict()}


@dataclass(frozen=True)
class Setting:
    """One evaluation setting: tunnel kind and robot count."""

    name: str
    """``"growing"`` or ``"fixed_<L>BL"``."""
    robots: int
    """Robots per tunnel."""
    fixed_length: float | None
    """BL, length of a fixed tunnel; None for a growing one."""
    trials: int
    """Trials per policy."""
    main: bool
    """The main setting (growing, ``robots`` robots)."""

    @property
    def label(self) -> str:
        where = "growing" if self.fixed_length is None else f"fixed {self.fixed_length:g} BL"
        return f"{where}, {self.robots} robots"


def fixed_setting_name(length: float) -> str:
    return f"fixed_{length:g}BL"


def settings(cfg: BenchmarkConfig) -> list[Setting]:
    """The main setting first, then growing tunnels with other robot counts, then the fixed tunnels."""
    out = [Setting(GROWING, cfg.robots, None, cfg.trials, True)]
    for n in sorted(set(cfg.generalization_robots) - {cfg.robots}):
        out.append(Setting(GROWING, int(n), None, cfg.gen_trials, False))
    for length in sorted(cfg.fixed_lengths):
        out.append(Setting(fixed_setting_name(length), cfg.robots, float(length), cfg.gen_trials, False))
    return out

