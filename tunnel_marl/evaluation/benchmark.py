"""``tunnel-marl benchmark``: every scripted controller and the learned policies on held-out seeds.

Contract
--------
* Policies: the scripted controllers :data:`SCRIPTED` (built by
  :func:`tunnel_marl.policies.make_policy` with their defaults), the headroom step's
  best grid point as :data:`HEADROOM_POLICY` (below), the shipped learned policy
  :data:`SHIPPED_POLICY` as ``"shipped"`` (when the file exists and the ``train``
  extra is installed; otherwise a note is printed and the run goes on; ``shipped=False``
  skips it) and each ``--model`` zip as ``"learned:<stem>"``, or ``"learned:<directory>"``
  for the generic names ``model.zip`` / ``best.zip`` of a training run (made unique with ``-2``,
  ``-3`` ...). Model files load without unpickling anything unless ``trust_models``
  (``--trust-model``; see :func:`tunnel_marl.policies.learned.load_policy`). A ``--model`` that is
  missing or cannot be loaded, or a shipped file that
  exists but cannot be loaded, is a ``ValueError`` raised by :func:`resolve_policies`
  before any evaluation starts.
* Evaluation: :func:`tunnel_marl.evaluation.evaluate.evaluate` with the same ``seed`` for every
  policy and setting (common random numbers: every policy meets the same tunnels'
  random streams). The default seed 1000 is held out: training runs use seeds 0-99.
  Settings (:func:`settings`): the main one, a growing tunnel with ``robots`` robots
  (``trials`` trials); then, with ``generalization_trials`` trials, growing tunnels with
  each of ``generalization_robots`` (2, 5, 8; the main robot count is not repeated) and
  a fixed tunnel of each of ``fixed_lengths`` BL (5 and 15), shortest first, with ``robots``
  robots. The model parameters are the defaults apart from ``n_robots`` and ``fixed_length``:
  trials keep the model's ``trial_duration`` (3 h), so the observation's ``time`` field means
  the same as in training, and a shorter ``duration_s`` (``--quick``) stops them early.
* Headroom (:func:`run_headroom`, unless ``headroom=False``, ``--no-headroom``): before the
  policies are evaluated, a grid search over the fixed unequal workloads
  ``Lorenz(probs, p_reverse)`` (:class:`tunnel_marl.policies.scripted.Lorenz`) in the main
  setting on the *selection* seed ``headroom_seed`` (not ``seed``, which stays held out),
  ``headroom_trials`` trials per grid point (:func:`headroom_points`: every non-decreasing
  ``robots``-tuple of ``headroom_grid`` values but all zeros, times each of
  ``headroom_p_reverse``), and Adaptive on the same seed for reference. The grid point of the
  highest mean mass (the first one on a tie) is then evaluated like every other policy, as
  ``best_unequal`` (kind ``"scripted"``), but only in the settings with ``robots`` robots
  (its ``probs`` has one entry per robot): it has no record in the others.
* Records (one per policy x setting): the means and 95% CIs of
  :meth:`EvalResult.summary` (per-robot measures averaged over a trial's robots first),
  and ``ratio_to_adaptive`` = mass mean / Adaptive's mass mean in the same setting and
  robot count (None if Adaptive dug nothing). Keys: :data:`RECORD_KEYS`.
* Main setting only: ``mass_vs_time`` (mean mass and 95% CI at each record time) for
  every policy, and ``behaviour`` (:func:`behaviour_payload`): for each learned policy and
  Adaptive, from the decision log (``evaluate(..., log_decisions=True)``), the fraction of
  contact decisions that gave up and of entry decisions that rested per bin of 1 BL
  ``[L, L + 1)`` of the deciding robot's length estimate L' (its observation
  ``length_measurement``), and of entry decisions that rested per bin of the true tunnel
  length (only bins with at least ``min_bin_decisions`` decisions); for those policies and
  ``best_unequal``, the Gini of the trips over the robots in each hour of the trial, mean and
  95% CI over trials.
* Output, after every evaluation has finished (``out`` is checked by
  :func:`tunnel_marl.util.outputs.check_out_dir` before any): :func:`write_outputs` writes
  ``benchmark.md`` (:func:`markdown_report`, built from the JSON payload only),
  ``mass_vs_time.png``, ``learned_behaviour.png`` (both drawn from the payload only) and
  ``benchmark.json`` into a staging
  directory that replaces ``out`` as one step (:class:`tunnel_marl.util.outputs.replace_dir`).
  An interrupted run therefore leaves the previous outputs whole, and files the user put
  in ``out`` stay.
* Speed: while evaluating, torch (when a learned policy loaded it) runs on one thread
  (restored afterwards): the batches are small, and torch's intra-op threads cost more than
  they gain on them (docs/history.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import itertools
import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._version import provenance, provenance_line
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
from ..model.spaces import Action, Decision
from ..policies import make_policy
from ..policies.scripted import Lorenz
from ..util.formatting import format_ci, format_number
from ..util.outputs import finite_or_none
from ..util.units import SECONDS_PER_HOUR
from .evaluate import MEASURE, EvalResult, evaluate
from .metrics import mean_ci95

__all__ = [
    "SHIPPED_POLICY", "SCRIPTED", "HEADROOM_POLICY", "BenchmarkConfig", "BenchPolicy", "Setting", "settings",
    "check_values", "headroom_points", "run_headroom", "best_unequal",
    "resolve_policies", "run_benchmark", "benchmark", "make_record", "add_ratios", "yield_curve",
    "behaviour_curves", "gini_series", "mass_series", "main_table", "generalization_table", "headroom_table",
    "markdown_report", "write_outputs", "RECORD_KEYS", "BEHAVIOUR_CURVES", "JSON_NAME", "MD_NAME",
    "MASS_PNG", "BEHAVIOUR_PNG",
]

SHIPPED_POLICY = Path(__file__).resolve().parent.parent / "data" / "shipped_policy.zip"
"""The learned policy shipped as package data (evaluated as ``"shipped"`` when present)."""
SCRIPTED: tuple[str, ...] = ("active", "reversal", "adaptive", "lorenz", "random")
"""The scripted controllers of every benchmark, in table order."""
HEADROOM_POLICY = "best_unequal"
"""Name of the headroom step's best grid point among the policies."""
JSON_NAME, MD_NAME = "benchmark.json", "benchmark.md"
MASS_PNG, BEHAVIOUR_PNG = "mass_vs_time.png", "learned_behaviour.png"
GROWING = "growing"
RATIO_DECIMALS = 3
"""Decimals of the ratio to Adaptive in the tables."""
HEADROOM_SHOWN = 5
"""Grid points listed in the markdown's headroom table (the best ones)."""
MAX_HEADROOM_POINTS = 10_000
"""Most grid points of the headroom search (a larger grid is a ValueError before any work)."""
PROBABILITY = Bound(0.0, 1.0)

RECORD_MEASURES: tuple[str, ...] = ("mass_g", "fraction_contact", "gini_trips", "trips_per_robot",
                                    "tunnel_length_bl", "fraction_outside", "rests_per_robot",
                                    "give_ups_per_trial")
"""The measures (:data:`tunnel_marl.evaluation.evaluate.MEASURES`) of every record: ``<key>_mean`` and
``<key>_ci95``."""
RECORD_KEYS: tuple[str, ...] = (
    "policy", "kind", "setting", "main", "robots", "fixed_length_bl", "trials", "duration_s", "seed",
    *(f"{k}_{s}" for k in RECORD_MEASURES for s in ("mean", "ci95")), "ratio_to_adaptive", "wall_time_s",
)
"""Keys of every record of ``benchmark.json``."""
BEHAVIOUR_CURVES: dict[str, tuple[Decision, str]] = {
    "give_up_vs_estimate": (Decision.CONTACT, "length_measurement"),   # panel (a)
    "rest_vs_estimate": (Decision.ENTER, "length_measurement"),        # panel (b), solid
    "rest_vs_length": (Decision.ENTER, "length"),                      # panel (b), dashed
}
"""The decision curves of ``behaviour``: the decision kind and the length (a field of the decision
log, :data:`tunnel_marl.evaluation.evaluate.DECISION_LOG_FIELDS`) they are binned by."""


# ---------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------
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
    """Seed of every evaluation (training runs use seeds 0-99, so this one is held out)."""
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

    @classmethod
    def quick_config(cls, **overrides: Any) -> BenchmarkConfig:
        """Seconds instead of minutes: 8 trials of 0.5 h, 4 trials per generalization setting and per
        point of a headroom grid of probs from (0, 0.5, 1) and p_reverse 0 or 1."""
        return cls(**{"trials": 8, "duration_s": 1800.0, "generalization_trials": 4, "headroom_trials": 4,
                      "headroom_grid": (0.0, 0.5, 1.0), "headroom_p_reverse": (0.0, 1.0), "quick": True,
                      **overrides})

    def __post_init__(self) -> None:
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


# ---------------------------------------------------------------------------
# policies
# ---------------------------------------------------------------------------
@dataclass
class BenchPolicy:
    """A policy under test, with its name in the records."""

    label: str
    """Its name in the records."""
    policy: Any
    """The controller (:class:`tunnel_marl.policies.Policy`)."""
    kind: str
    """``"scripted"`` or ``"learned"``."""
    source: str | None = None
    """The zip of a learned policy."""
    robots: int | None = None
    """The only robot count it applies to (``best_unequal``: one entrance probability per robot);
    None: every count."""

    @property
    def learned(self) -> bool:
        return self.kind == "learned"


def _train_extra_installed() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("torch", "stable_baselines3"))


def _load(path: Path, what: str, trust: bool = False) -> Any:
    from ..policies.learned import load_policy

    try:
        return load_policy(path, trust=trust)
    except ValueError as exc:
        raise ValueError(f"{what} {path}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a corrupt zip may raise anything inside SB3
        raise ValueError(f"{what} {path} cannot be loaded: {type(exc).__name__}: {exc}") from None


GENERIC_MODEL_STEMS: tuple[str, ...] = ("model", "best", "checkpoint")
"""File names a training run gives its models; such a model is named after its directory."""


def model_label(path: Path) -> str:
    """``runs/mppo/model.zip`` -> ``mppo``; ``runs/x/policy_a.zip`` -> ``policy_a``."""
    path = Path(path)
    if path.stem in GENERIC_MODEL_STEMS and path.parent.name:
        return path.parent.name
    return path.stem


def fixed_robot_count(policy: Any) -> int | None:
    """The one robot count a learned policy can act for (separate networks per robot), else None."""
    layout = getattr(policy, "layout", None)
    return layout.n_heads if layout is not None and layout.n_heads > 1 else None


def resolve_policies(models: Sequence[str | Path] = (), shipped: bool = True,
                     note: Callable[[str], None] = print, trust_models: bool = False) -> list[BenchPolicy]:
    """Every policy of the run, loaded (ValueError for a missing or unloadable model).

    The ``models`` are loaded without unpickling anything unless ``trust_models``
    (:func:`tunnel_marl.policies.learned.load_policy`, which then runs their code); the shipped
    policy always loads the safe way.
    """
    paths = [Path(m) for m in models]
    for p in paths:   # check them all before loading anything slow
        if not (p.is_file() or p.is_dir()):   # a zip of SB3, or a checkpoint directory of RLlib
            raise ValueError(f"--model {p}: no such file or RLlib checkpoint directory")
    if paths and not _train_extra_installed():
        raise ValueError("--model needs the train extra (torch, stable-baselines3): "
                         "pip install -e '.[train]'")
    scripted = [BenchPolicy(name, make_policy(name), "scripted") for name in SCRIPTED]
    labels = {b.label for b in scripted} | {"shipped"}
    models_ = []
    for p in paths:   # the user's models first: their errors come before any note
        base = label = f"learned:{model_label(p)}"
        i = 2
        while label in labels:
            label, i = f"{base}-{i}", i + 1
        labels.add(label)
        loaded = _load(p, "--model", trust=trust_models)
        models_.append(BenchPolicy(label, loaded, "learned", str(p), robots=fixed_robot_count(loaded)))
    ship: list[BenchPolicy] = []
    if shipped:
        if not SHIPPED_POLICY.is_file():
            note(f"note: no shipped learned policy at {SHIPPED_POLICY}; benchmarking without it")
        elif not _train_extra_installed():
            note("note: the shipped learned policy needs the train extra (torch, stable-baselines3): "
                 "pip install -e '.[train]'; benchmarking without it")
        else:
            ship.append(BenchPolicy("shipped", _load(SHIPPED_POLICY, "shipped policy"), "learned",
                                    str(SHIPPED_POLICY)))
    return scripted + ship + models_


# ---------------------------------------------------------------------------
# records and derived data (pure functions of evaluation results)
# ---------------------------------------------------------------------------
def make_record(bp: BenchPolicy, setting: Setting, result: EvalResult,
                wall_time_s: float = 0.0) -> dict[str, Any]:
    """One record: means and 95% CIs from :meth:`EvalResult.summary` (ratio filled by :func:`add_ratios`)."""
    s = result.summary()
    rec: dict[str, Any] = {
        "policy": bp.label, "kind": bp.kind, "setting": setting.name, "main": setting.main,
        "robots": result.n_robots, "fixed_length_bl": setting.fixed_length, "trials": result.num_trials,
        "duration_s": float(result.duration), "seed": int(result.seed),
    }
    for key in RECORD_MEASURES:
        rec[f"{key}_mean"] = s[key]["mean"]
        rec[f"{key}_ci95"] = s[key]["ci95"]
    rec["ratio_to_adaptive"] = None
    rec["wall_time_s"] = float(wall_time_s)
    return rec


def add_ratios(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Set ``ratio_to_adaptive`` of every record from Adaptive's record of the same setting and robots."""
    ref = {(r["setting"], r["robots"]): r["mass_g_mean"] for r in records if r["policy"] == "adaptive"}
    for r in records:
        base = ref.get((r["setting"], r["robots"]))
        ok = base is not None and r["mass_g_mean"] is not None and base > 0
        r["ratio_to_adaptive"] = float(r["mass_g_mean"] / base) if ok else None
    return records


def mass_series(result: EvalResult) -> dict[str, list[float | None]]:
    """Mean mass and 95% CI half-width over trials at every record time."""
    stats = [mean_ci95(result.mass[:, j]) for j in range(result.times.size)]
    return {"times_s": result.times.tolist(), "mean_g": [finite_or_none(m) for m, _ in stats],
            "ci95_g": [finite_or_none(h) for _, h in stats]}


def yield_curve(decisions: dict[str, np.ndarray], kind: Decision, by: str, min_count: int,
                bin_width: float = 1.0) -> dict[str, list]:
    """The fraction of YIELD actions among the ``kind`` decisions per bin ``[L, L + bin_width)`` of the
    log's length field ``by`` (``"length"``: true length; ``"length_measurement"``: the robot's L').

    Only bins with at least ``min_count`` decisions are kept.
    """
    sel = decisions["kind"] == kind
    bins = np.floor(decisions[by][sel] / bin_width + 1e-9).astype(np.int64)
    yields = decisions["action"][sel] == Action.YIELD
    lengths, counts, p = [], [], []
    for b in np.unique(bins):
        in_bin = bins == b
        n = int(in_bin.sum())
        if n >= min_count:
            lengths.append(float(b * bin_width))
            counts.append(n)
            p.append(float(yields[in_bin].mean()))
    return {"length_bl": lengths, "decisions": counts, "p_yield": p}


def behaviour_curves(decisions: dict[str, np.ndarray], min_count: int,
                     bin_width: float = 1.0) -> dict[str, dict[str, list]]:
    """Every curve of :data:`BEHAVIOUR_CURVES` (:func:`yield_curve`) of one decision log."""
    return {name: yield_curve(decisions, kind, by, min_count, bin_width)
            for name, (kind, by) in BEHAVIOUR_CURVES.items()}


def gini_series(result: EvalResult) -> dict[str, list[float | None]]:
    """The Gini of the trips over the robots in each hour of the trial (the last one may be partial):
    mean and 95% CI half-width over trials."""
    stats = [mean_ci95(result.gini_trips_per_hour[:, h]) for h in range(result.gini_trips_per_hour.shape[1])]
    edges = result.hour_edges / SECONDS_PER_HOUR
    return {"hour_start_h": edges[:-1].tolist(), "hour_end_h": edges[1:].tolist(),
            "mean": [finite_or_none(m) for m, _ in stats], "ci95": [finite_or_none(h) for _, h in stats]}


def behaviour_payload(cfg: BenchmarkConfig, curves: dict[str, dict[str, dict[str, list]]],
                      gini: dict[str, dict[str, list]]) -> dict[str, Any]:
    """``behaviour`` of the payload: the curves of each logged policy grouped by curve
    (:data:`BEHAVIOUR_CURVES`), and ``gini_per_hour`` of each policy of the Gini panel."""
    return {"setting": GROWING, "robots": cfg.robots, "trials": cfg.trials, "bin_width_bl": 1.0,
            "min_bin_decisions": cfg.min_bin_decisions,
            **{name: {label: c[name] for label, c in curves.items()} for name in BEHAVIOUR_CURVES},
            "gini_per_hour": gini}


# ---------------------------------------------------------------------------
# headroom: the best fixed unequal workload, on a selection seed
# ---------------------------------------------------------------------------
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
                          duration=duration, record_every=duration)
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


# ---------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------
@contextlib.contextmanager
def torch_single_thread() -> Iterator[None]:
    """torch on one intra-op thread for the duration (only if torch is already imported)."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _with_best(policies: list[BenchPolicy], best: BenchPolicy) -> list[BenchPolicy]:
    """``best`` after the scripted controllers, before the learned policies."""
    i = max((k + 1 for k, b in enumerate(policies) if not b.learned), default=0)
    return [*policies[:i], best, *policies[i:]]


def _jobs(cfg: BenchmarkConfig, policies: list[BenchPolicy]) -> list[tuple[Setting, BenchPolicy]]:
    """Every (setting, policy) to evaluate: each policy in each setting of a robot count it applies to."""
    return [(s, bp) for s in settings(cfg) for bp in policies if bp.robots in (None, s.robots)]


def run_benchmark(cfg: BenchmarkConfig, policies: list[BenchPolicy], progress: bool = True) -> dict[str, Any]:
    """The headroom search (unless ``cfg.headroom`` is False), then every policy in every setting it
    applies to; returns the JSON payload (records, series, behaviour, headroom)."""
    if not any(b.label == "adaptive" for b in policies):
        raise ValueError("the benchmark needs the adaptive policy (ratios are relative to it)")
    start = time.perf_counter()
    duration = cfg.duration
    ticks = math.ceil(duration / cfg.params().dt - 1e-9)
    total = sum(s.trials * s.robots * ticks for s, _ in _jobs(cfg, policies))
    if cfg.headroom:   # the search (the grid and Adaptive), then best_unequal where it applies
        total += (cfg.headroom_size + 1) * cfg.headroom_trials * cfg.robots * ticks
        total += sum(s.trials * s.robots * ticks for s in settings(cfg) if s.robots == cfg.robots)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc="benchmark", unit="robot-tick", unit_scale=True)

    def tick(n: int, what: str) -> None:
        if bar is not None:
            bar.set_postfix_str(what, refresh=False)
            bar.update(n)

    records, series, curves, gini = [], {}, {}, {}
    headroom = None
    try:
        with torch_single_thread():
            if cfg.headroom:
                headroom = run_headroom(cfg, tick)
                policies = _with_best(policies, best_unequal(headroom))
            for setting, bp in _jobs(cfg, policies):
                log = setting.main and (bp.learned or bp.label == "adaptive")
                t0 = time.perf_counter()
                result = evaluate(bp.policy, cfg.params(setting.robots, setting.fixed_length),
                                  num_trials=setting.trials, seed=cfg.seed, duration=duration,
                                  record_every=cfg.record_every, log_decisions=log)
                records.append(make_record(bp, setting, result, time.perf_counter() - t0))
                if setting.main:
                    series[bp.label] = mass_series(result)
                    if log or bp.label == HEADROOM_POLICY:
                        gini[bp.label] = gini_series(result)
                if log:
                    assert result.decisions is not None
                    curves[bp.label] = behaviour_curves(result.decisions, cfg.min_bin_decisions)
                tick(setting.trials * setting.robots * ticks, f"{bp.label}, {setting.label}")
    finally:
        if bar is not None:
            bar.close()
    return {
        **provenance(),
        "config": cfg.to_dict(),
        "policies": [{"policy": b.label, "kind": b.kind, "repr": repr(b.policy), "source": b.source,
                      "robots": b.robots} for b in policies],
        "settings": [dataclasses.asdict(s) | {"label": s.label} for s in settings(cfg)],
        "records": add_ratios(records),
        "mass_vs_time": series,
        "behaviour": behaviour_payload(cfg, curves, gini),
        "headroom": headroom,
        "wall_time_s": time.perf_counter() - start,
    }


def benchmark(out: str | Path, cfg: BenchmarkConfig, models: Sequence[str | Path] = (), shipped: bool = True,
              progress: bool = True, note: Callable[[str], None] = print,
              command: list[str] | None = None, trust_models: bool = False) -> dict[str, Any]:
    """Resolve the policies (errors first), evaluate everything, write the outputs; returns the payload."""
    from ..util.outputs import check_out_dir, replace_dir

    out = check_out_dir(out, kind="benchmark")
    policies = resolve_policies(models, shipped=shipped, note=note, trust_models=trust_models)
    payload = run_benchmark(cfg, policies, progress=progress)
    payload["command"] = command
    if not any(b.learned for b in policies):
        payload["notes"] = ["no learned policy was evaluated (no shipped policy, no --model)"]
    with replace_dir(out, "benchmark") as tx:   # the new outputs replace the old ones as one step
        write_outputs(tx.path, payload)
    return payload


# ---------------------------------------------------------------------------
# markdown (pure functions of the payload)
# ---------------------------------------------------------------------------
def _cell(r: dict[str, Any], key: str, ci: bool = True) -> str:
    """A record's measure ``key`` as a table cell, with the measure's decimals (and its 95% CI)."""
    decimals = MEASURE[key].decimals
    return format_ci(r[f"{key}_mean"], r[f"{key}_ci95"] if ci else None, decimals)


def _main_records(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in records if r["main"]]


def main_table(records: list[dict[str, Any]]) -> str:
    """Markdown table of the main setting: one row per policy, the record's numbers only."""
    rows = _main_records(records)
    if not rows:
        return "(no records of the main setting)"
    hours = rows[0]["duration_s"] / SECONDS_PER_HOUR
    lines = [f"| policy | mass at {hours:g} h (g) | ratio to Adaptive | contact fraction | Gini of trips "
             "| trips per robot | final tunnel length (BL) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(" | ".join([
            f"| {r['policy']}",
            _cell(r, "mass_g"),
            format_number(r["ratio_to_adaptive"], RATIO_DECIMALS),
            _cell(r, "fraction_contact"),
            _cell(r, "gini_trips"),
            _cell(r, "trips_per_robot", ci=False),
            _cell(r, "tunnel_length_bl", ci=False),
        ]) + " |")
    return "\n".join(lines)


def _setting_key(r: dict[str, Any]) -> tuple[str, int]:
    return (r["setting"], int(r["robots"]))


def _setting_order(r: dict[str, Any]) -> tuple[bool, float, int]:
    """Growing tunnels first, then the fixed ones, shortest first; fewer robots first."""
    return (r["setting"] != GROWING, r.get("fixed_length_bl") or 0.0, int(r["robots"]))


def _setting_label(setting: str, robots: int) -> str:
    where = "growing" if setting == GROWING else setting.replace("fixed_", "fixed ").replace("BL", " BL")
    return f"{where}, {robots} robots"


def generalization_table(records: list[dict[str, Any]]) -> str:
    """Markdown table: mass ± 95% CI (ratio to Adaptive) for each policy x setting (``n/a``: no record,
    a policy that does not apply to that robot count)."""
    keys: list[tuple[str, int]] = []
    for r in sorted(records, key=_setting_order):
        if _setting_key(r) not in keys:
            keys.append(_setting_key(r))
    main = {_setting_key(r) for r in _main_records(records)}
    policies = list(dict.fromkeys(r["policy"] for r in records))
    cell = {(r["policy"], _setting_key(r)): r for r in records}
    header = ["policy"] + [_setting_label(*k) + (" (main)" if k in main else "") for k in keys]
    lines = ["| " + " | ".join(header) + " |", "|---" + "|---:" * len(keys) + "|"]
    for p in policies:
        cells = [p]
        for k in keys:
            r = cell.get((p, k))
            cells.append("n/a" if r is None else f"{_cell(r, 'mass_g')} "
                         f"({format_number(r['ratio_to_adaptive'], RATIO_DECIMALS)})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _values(values: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:g}" for v in values) + ")"


def _ratio(mass: float | None, base: float | None) -> float | None:
    return None if mass is None or base is None or base <= 0 else mass / base


def headroom_table(headroom: dict[str, Any], shown: int = HEADROOM_SHOWN) -> str:
    """Markdown table of the ``shown`` best grid points of the headroom search (selection seed)."""
    mass, grid, base = MEASURE["mass_g"].decimals, headroom["grid"], headroom["adaptive_mass_g_mean"]
    order = sorted(range(len(grid)), key=lambda i: (grid[i]["mass_g_mean"] is None,
                                                    -(grid[i]["mass_g_mean"] or 0.0), i))
    lines = ["| probs | p_reverse | mass on the selection seed (g) | ratio to Adaptive (selection seed) |",
             "|---|---:|---:|---:|"]
    for i in order[:shown]:
        g = grid[i]
        ratio = format_number(_ratio(g["mass_g_mean"], base), RATIO_DECIMALS)
        lines.append(f"| {_values(g['probs'])} | {g['p_reverse']:g} | "
                     f"{format_ci(g['mass_g_mean'], g['mass_g_ci95'], mass)} | {ratio} |")
    return "\n".join(lines)


def _headroom_lines(payload: dict[str, Any]) -> list[str]:
    """The section "Headroom" (none for a payload from before the headroom step)."""
    if "headroom" not in payload:
        return []
    h = payload["headroom"]
    if h is None:
        return ["## Headroom", "", "Not measured in this run (`--no-headroom`).", ""]
    c, best = payload["config"], h["grid"][h["best"]]
    main = next((r for r in payload["records"] if r["main"] and r["policy"] == h["policy"]), None)
    held_out = format_number(None if main is None else main["ratio_to_adaptive"], RATIO_DECIMALS)
    selection = format_number(_ratio(best["mass_g_mean"], h["adaptive_mass_g_mean"]), RATIO_DECIMALS)
    mass, hours = MEASURE["mass_g"].decimals, h["duration_s"] / SECONDS_PER_HOUR
    return [
        "## Headroom", "",
        f"The best fixed unequal workload, searched in this run: `Lorenz(probs, p_reverse)` (a fixed "
        f"entrance probability per robot, a fixed give-up probability) for every sorted {h['robots']}-tuple "
        f"probs of {_values(h['grid_values'])} but all zeros, times p_reverse in "
        f"{_values(h['p_reverse_values'])}: {len(h['grid'])} grid points, each on {h['trials']} trials of "
        f"{hours:g} h of the selection seed {h['seed']}, not the held-out seed {c['seed']}.", "",
        f"Best grid point: probs {_values(best['probs'])}, p_reverse {best['p_reverse']:g}, "
        f"{format_ci(best['mass_g_mean'], best['mass_g_ci95'], mass)} g on the selection seed "
        f"({selection} of Adaptive's {format_number(h['adaptive_mass_g_mean'], mass)} g there). "
        f"Evaluated as `{h['policy']}` on the held-out seed like every policy above: ratio to Adaptive "
        f"{held_out} in the main setting.", "",
        f"The {min(HEADROOM_SHOWN, len(h['grid']))} best grid points on the selection seed:", "",
        headroom_table(h), "",
    ]


def _behaviour_lines(payload: dict[str, Any]) -> list[str]:
    """The figure of the decisions and the Gini over time, and what it shows."""
    b = payload["behaviour"]
    learned = [p["policy"] for p in payload["policies"] if p["kind"] == "learned"]
    who = ", ".join(learned) or "no learned policy"
    gini_also = [p for p in b["gini_per_hour"] if p not in b["give_up_vs_estimate"]]
    extra = f" (and {', '.join(f'`{p}`' for p in gini_also)} in (c))" if gini_also else ""
    alt = "giving up and resting against the robot's length estimate, workload Gini over time"
    return [f"![{alt}]({BEHAVIOUR_PNG})", "",
            f"Behaviour in the main setting ({b['trials']} trials), for {who} and Adaptive{extra}: "
            f"(a) the fraction of contact decisions that gave up, per bin of {b['bin_width_bl']:g} BL of "
            f"the deciding robot's length estimate L' (its observation `length_measurement`); (b) the "
            f"fraction of entry decisions that rested, per bin of L' (solid) and of the true tunnel length "
            f"(dashed); bins with >= {b['min_bin_decisions']} decisions; (c) the Gini of the trips over the "
            f"robots in each hour of the trial, mean ± 95% CI over trials."]


def markdown_report(payload: dict[str, Any]) -> str:
    """``benchmark.md``: the config, the main table, the generalization table, the headroom search,
    the figures, notes."""
    c = payload["config"]
    records = payload["records"]
    policies = payload["policies"]
    partial = [p["policy"] for p in policies if p["policy"] == HEADROOM_POLICY]
    na = (f" `{partial[0]}` has one entrance probability per robot of the main setting, so it is n/a with "
          f"other robot counts." if partial else "")
    na += "".join(f" `{p['policy']}` has a separate network for each of {p['robots']} robots, so it is "
                  "n/a with other robot counts." for p in policies
                  if p.get("robots") is not None and p["policy"] != HEADROOM_POLICY)
    lines = [
        "# tunnel-marl benchmark", "", *([provenance_line(payload), ""] if provenance_line(payload) else []),
        f"Every policy on the same seed {c['seed']} (common random numbers; training runs use seeds 0-99, "
        f"so these are held out), trials of {c['hours']:g} h, mean ± 95% CI over trials.",
        "",
        f"## Main setting: growing tunnel, {c['robots']} robots, {c['trials']} trials", "",
        main_table(records), "",
        "Contact fraction: share of a robot's in-tunnel time touching another robot (mean over its "
        "robots, then over trials); Gini of the trips over the robots; ratio = mass / Adaptive's mass.", "",
        "## Generalization", "",
        f"Mass at {c['hours']:g} h (g, mean ± 95% CI) and, in brackets, the ratio to Adaptive in the same "
        f"setting; {c['generalization_trials']} trials per cell ({c['trials']} in the main setting).{na}", "",
        generalization_table(records), "",
        *_headroom_lines(payload),
        "## Figures", "",
        f"![mean excavated mass against time, 95% CI band]({MASS_PNG})", "",
        *_behaviour_lines(payload),
    ]
    lines += ["", "## Policies", ""]
    lines += [f"* `{p['policy']}`: `{p['repr']}`" + (f" from `{p['source']}`" if p["source"] else "")
              for p in policies]
    for n in payload.get("notes", []):
        lines += ["", f"Note: {n}"]
    if payload.get("command"):
        lines += ["", f"Command: `{' '.join(payload['command'])}`"]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# figures and files
# ---------------------------------------------------------------------------
_LEARNED_COLORS = ("tab:green", "tab:orange", "tab:cyan", "tab:olive", "tab:pink", "black")
_BEST_COLOR = "goldenrod"


def _colors(payload: dict[str, Any]) -> dict[str, str]:
    from .plotting import PROTOCOL_COLORS

    out, i = {}, 0
    for p in payload["policies"]:
        if p["policy"] in PROTOCOL_COLORS:
            out[p["policy"]] = PROTOCOL_COLORS[p["policy"]]
        elif p["policy"] == HEADROOM_POLICY:
            out[p["policy"]] = _BEST_COLOR
        else:
            out[p["policy"]] = _LEARNED_COLORS[i % len(_LEARNED_COLORS)]
            i += 1
    return out


def _array(values: Sequence[float | None]) -> np.ndarray:
    """A JSON list with None (an undefined value) as a float array with NaN."""
    return np.asarray([np.nan if v is None else v for v in values], dtype=float)


def plot_mass_vs_time(payload: dict[str, Any], path: Path) -> None:
    """Mean mass against time with a 95% CI band for every policy (main setting)."""
    from ..util.outputs import save_figure_atomic
    from .plotting import pyplot

    plt = pyplot()
    c, colors = payload["config"], _colors(payload)
    fig, ax = plt.subplots(figsize=(8, 5))
    for label, s in payload["mass_vs_time"].items():
        t = np.asarray(s["times_s"]) / SECONDS_PER_HOUR
        mean = np.asarray(s["mean_g"], dtype=float)
        ci = np.nan_to_num(_array(s["ci95_g"]))
        ax.plot(t, mean, color=colors[label], lw=1.6, label=label)
        ax.fill_between(t, mean - ci, mean + ci, color=colors[label], alpha=0.2, linewidth=0)
    ax.set_xlabel("time (h)")
    ax.set_ylabel("excavated mass (g)")
    ax.set_title(f"mean ± 95% CI over {c['trials']} trials, growing tunnel, {c['robots']} robots, "
                 f"seed {c['seed']}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path)


def plot_behaviour(payload: dict[str, Any], path: Path) -> None:
    """(a) P(give up | contact decision) and (b) P(rest | entry decision) against the robot's L' (and the
    true length, dashed), (c) the workload Gini in each hour: all from ``payload["behaviour"]``."""
    from ..util.outputs import save_figure_atomic
    from .plotting import pyplot

    plt = pyplot()
    b, colors = payload["behaviour"], _colors(payload)
    width = b["bin_width_bl"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    panels = ((axes[0], "(a) P(give up) at a contact decision", (("give_up_vs_estimate", "-", ""),)),
              (axes[1], "(b) P(rest) at an entry decision",
               (("rest_vs_estimate", "-", ""), ("rest_vs_length", "--", ", true length"))))
    for ax, title, curves in panels:
        for name, style, suffix in curves:
            for label, cur in b[name].items():
                ax.plot(cur["length_bl"], cur["p_yield"], marker="o", ms=3, ls=style, color=colors[label],
                        label=label + suffix)
        ax.set_xlabel(f"robot's length estimate L' (BL; bin [L', L' + {width:g}))"
                      + ("; dashed: true length L" if len(curves) > 1 else ""))
        ax.set_ylabel("probability")
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[2]
    end = max((max(g["hour_end_h"], default=0.0) for g in b["gini_per_hour"].values()), default=0.0)
    ax.set_xlim(0.0, end or 1.0)
    for label, g in b["gini_per_hour"].items():
        mid = (np.asarray(g["hour_start_h"]) + np.asarray(g["hour_end_h"])) / 2
        ax.errorbar(mid, _array(g["mean"]), yerr=np.nan_to_num(_array(g["ci95"])), marker="o", ms=4,
                    capsize=3, color=colors[label], label=label)
    ax.set_xlabel("hour of the trial (h)")
    ax.set_ylabel("Gini of the trips over the robots")
    ax.set_ylim(-0.03, 1.03)
    ax.set_title("(c) workload Gini per hour, mean ± 95% CI", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    learned = [p["policy"] for p in payload["policies"] if p["kind"] == "learned"]
    none = "" if learned else " (no learned policy evaluated)"
    fig.suptitle(f"decisions and workload, main setting ({b['robots']} robots, {b['trials']} trials), bins "
                 f"with >= {b['min_bin_decisions']} decisions{none}", fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, path)


def write_outputs(out: str | Path, payload: dict[str, Any]) -> None:
    """Write benchmark.md, the two PNGs and benchmark.json (each atomically) into the directory ``out``."""
    from ..util.outputs import write_json_atomic, write_text_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / MD_NAME, markdown_report(payload))
    plot_mass_vs_time(payload, out / MASS_PNG)
    plot_behaviour(payload, out / BEHAVIOUR_PNG)
    write_json_atomic(out / JSON_NAME, payload)
