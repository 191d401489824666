"""Evolution strategies over compiled network policies: ``tunnel-marl train --recipe es``.

Contract
--------
* The search: CMA-ES (the ``cmaes`` package, the ``es`` extra) over the flat parameters of an
  :class:`~tunnel_marl.policies.mlp.MLPPolicy` of :attr:`ESConfig.hidden` layers reading
  :attr:`ESConfig.senses`. ``cmaes`` because it is small (numpy only), maintained, the CMA
  backend of Optuna, and its whole optimizer state is plain numbers and arrays
  (its attributes), so a run's checkpoint is a JSON file that resuming reads as data.
* A generation: the population's candidates and the search mean (for the curve only) play the
  **same trials** (common random numbers: the same tunnels, the same model and controller
  streams; the rows of one compiled call, :meth:`MLPPolicy.initial_state`'s ``which``), in
  every scenario of :meth:`ESConfig.scenarios`: growing tunnels with each of
  :attr:`ESConfig.robot_counts` robots and fixed tunnels of :attr:`ESConfig.scenario_lengths` BL with
  ``n_robots`` robots. The Adaptive rule plays the same trials. A candidate's fitness is the
  weighted mean over the scenarios of ``log(mean mass / Adaptive's mean mass)`` (the
  ``n_robots`` growing scenario weighs :attr:`ESConfig.main_weight`), so every robot count
  counts by its ratio, not its grams; :attr:`ESConfig.floor_weight` weighs a shortfall below
  Adaptive in the other scenarios more than a gain.
* Seeds: generation g of a run of seed s plays the trials of model seed
  :func:`generation_seed` (s, g), at least :data:`TRAIN_SEED_BASE` (10,000): disjoint from the
  benchmark's (1000) and the headroom search's (999). CMA's own sampling is reseeded from (s, g)
  every generation, so a resumed run equals an uninterrupted one.
* The final model is the search mean after the last generation (``model.json``), with no
  candidate or checkpoint picked on any data. Files in ``out``: ``model.json``,
  ``es_state.json`` (the optimizer after the last finished generation, written atomically every
  :attr:`ESConfig.checkpoint_every` generations), ``curve.csv``, ``curve.png``,
  ``config.json``, ``journal.json``. A rerun resumes from ``es_state.json`` when the journal
  recorded it with the run's settings (:mod:`tunnel_marl.training.journal`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from .._version import provenance
from ..evaluation.trials import run_chunk
from ..model.limits import (
    MAX_ROBOTS,
    MAX_TRAINING_SEED,
    PARAM_BOUNDS,
    check_count,
    check_memory,
    check_real,
    check_seed,
    tunnels_bytes,
)
from ..model.params import TunnelParams, make_params
from ..model.spaces import OBS_DIM
from ..policies.adaptive import DEFAULT_XI, Adaptive
from ..policies.mlp import (
    ACTIVATIONS,
    INDEX_WIDTH,
    MAX_LAYERS,
    MAX_WIDTH,
    MLPPolicy,
    n_params,
    observation_columns,
)
from ..util.outputs import (
    atomic_path,
    check_out_dir,
    jsonable,
    remove_stale_temp_files,
    write_json_atomic,
    write_manifest,
)
from . import curves
from .config import TRAIN_SEED_BASE, TrainingConfig, training_stream_seed
from .journal import RunJournal, check_recipe, check_resume, run_settings

__all__ = ["CURVE_COLUMNS", "ESConfig", "TRAIN_SEED_BASE", "Scenario", "generation_seed", "train"]

RECIPE = "es"
ES_TAG = 0x45535F
"""The evolution strategies' tag in :func:`~tunnel_marl.training.config.training_stream_seed`."""
"""Smallest model seed a training generation plays (the benchmark plays 1000, the headroom 999)."""
STATE_NAME = "es_state.json"
MODEL_NAME = "model.json"
CURVE_COLUMNS = ("generation", "trials", "wall_s", "fitness_mean", "fitness_best", "mean_fitness",
                 "mean_ratio_main")
"""Columns of ``curve.csv``: per generation the population's mean and best fitness, the search
mean's fitness and its mass ratio to Adaptive in the main scenario (all on that generation's
training trials)."""
FILES = [MODEL_NAME, STATE_NAME, "curve.csv", "curve.png", "config.json"]
DEFAULT_SENSES = ("decision", "carrying", "length_measurement", "robot_index")


@dataclass(frozen=True)
class Scenario:
    """One training setting: ``robots`` robots, a growing (``fixed_length`` None) or fixed tunnel,
    ``trials`` trials of ``hours`` h, its ``weight`` in the fitness."""

    robots: int
    fixed_length: float | None
    trials: int
    hours: float
    weight: float

    def params(self, base: dict[str, Any]) -> TunnelParams:
        return make_params(**{**base, "n_robots": self.robots, "fixed_length": self.fixed_length,
                              "trial_duration": self.hours * 3600.0})

    @property
    def label(self) -> str:
        return f"{self.robots} robots" + ("" if self.fixed_length is None else f", {self.fixed_length:g} BL")


@dataclass
class ESConfig(TrainingConfig):
    """Settings of one evolution-strategies run (module docstring)."""

    generations: int = 300
    """Generations of CMA-ES (the budget)."""
    population: int = 0
    """Candidates per generation (0: CMA's default, 4 + 3 ln(parameters))."""
    sigma: float = 1.0
    """Initial step size of the search."""
    start_logit: float = -3.0
    """logit P(YIELD) of the search's starting network at every input (its weights 0, its output
    biases -+start_logit/2): -3 (P = 0.05) starts near the Active protocol (enter, rarely give up),
    the robots' behaviour before any rule. A start at 0 (P = 0.5) sits where the model's
    give-up trade-off is at its worst (medium P_r, docs/model.md), from which a search falls to
    either side by chance."""
    hidden: tuple[int, ...] = (4,)
    """Hidden layer widths of the network (none: a logistic policy)."""
    activation: str = "tanh"
    """Hidden activation: tanh or relu."""
    senses: tuple[str, ...] = DEFAULT_SENSES
    """What the policy reads: fields of its observation ('observation' for all of it) and, with
    'robot_index', its robot's index. The default: the pending decision, its load, its length
    estimate L' and its index (few inputs, a small search; the clock and the counters, whose
    meaning depends on the trial's length, are left out)."""
    robot_counts: tuple[int, ...] = (2, 3, 5, 8)
    """Robot counts of the growing-tunnel scenarios."""
    scenario_lengths: tuple[float, ...] = (5.0, 15.0)
    """Fixed tunnel lengths (BL) of the fixed-tunnel scenarios, with n_robots robots."""
    scenario_trials: int = 8
    """Trials per generation of every scenario but the main one."""
    main_trials: int = 32
    """Trials per generation of the main scenario (n_robots robots, growing tunnel, 3 h): the
    benchmark's headline setting, where a change of a few percent must stand out of the noise."""
    scenario_hours: float = 2.0
    """Hours per trial of the growing scenarios but the main one (which plays 3 h, the benchmark's)."""
    fixed_hours: float = 1.0
    """Hours per trial of the fixed-length scenarios."""
    main_weight: float = 20.0
    """Weight of the main scenario (n_robots robots, growing tunnel) in the fitness; the others 1.
    The robots' speeds are spread by index relative to the robot count (``speed_spread``: robot 0
    the slowest), so no rule of the index is best at every count: which robot should rest
    differs between 3 and 5 robots. The weight says which count the rule is for, the other
    scenarios keep it from failing elsewhere. (With weight 5 the search settled on robots 0 and 1
    working, the two slowest at every count: about 1.14x Adaptive with 3 robots, where resting
    robot 0 instead reaches about 1.19x.)"""
    floor_weight: float = 0.0
    """Weight of each other scenario's shortfall below the Adaptive rule, ``max(0, -log ratio)``,
    added to its weight in the fitness: 0 weighs a shortfall like a gain; a large weight asks for
    at least Adaptive's mass in every scenario first (the shipped policy's bar at 2, 5 and 8
    robots and on fixed tunnels) and for the main scenario's gain within that."""
    baseline_xi: float = DEFAULT_XI
    """xi of the Adaptive rule that the fitness compares with (its default; the other parameters
    are the rule's defaults). A setting of the run, recorded in ``config.json``, so that a resume
    cannot compare the generations of one search with two rules."""
    checkpoint_every: int = 10
    """Generations between two writes of es_state.json (and the last one)."""
    out: str = "runs/es"
    """Output directory (model.json, es_state.json, curve.csv, curve.png, config.json, journal.json)."""

    RESUME_MAY_DIFFER: ClassVar[tuple[str, ...]] = ("generations", "out", "progress", "checkpoint_every",
                                                    "trust_model")

    @classmethod
    def quick(cls, **kw: Any) -> ESConfig:
        """A smoke run of seconds: 3 generations, tiny trials."""
        base = dict(generations=3, population=4, hidden=(2,), robot_counts=(2, 3), scenario_lengths=(5.0,),
                    scenario_trials=2, main_trials=2, scenario_hours=0.05, fixed_hours=0.05, progress=False)
        base.update(kw)
        return cls(**base)

    def scenarios(self) -> list[Scenario]:
        main_hours = 3.0 if self.scenario_hours >= 2.0 else self.scenario_hours
        out = [Scenario(self.n_robots, None, self.main_trials, main_hours, self.main_weight)]
        out += [Scenario(n, None, self.scenario_trials, self.scenario_hours, 1.0)
                for n in self.robot_counts if n != self.n_robots]
        out += [Scenario(self.n_robots, float(L), self.scenario_trials, self.fixed_hours, 1.0)
                for L in self.scenario_lengths]
        return out

    def sizes(self) -> tuple[int, ...]:
        inputs = observation_columns(self.senses).size + (INDEX_WIDTH if "robot_index" in self.senses else 0)
        return (inputs, *self.hidden, 2)

    def validate(self) -> None:
        check_count("n_robots", self.n_robots, MAX_ROBOTS)
        check_seed(self.seed, "seed", high=MAX_TRAINING_SEED)
        check_count("generations", self.generations, 10**7, low=0)
        check_count("population", self.population, 100_000, low=0)
        if self.population == 1:
            raise ValueError("population must be 0 (CMA's default) or at least 2, got 1")
        check_count("scenario_trials", self.scenario_trials, 100_000)
        check_count("main_trials", self.main_trials, 100_000)
        check_count("checkpoint_every", self.checkpoint_every, 10**7)
        check_real("sigma", self.sigma, 1e-6, 1e3)
        check_real("main_weight", self.main_weight, 0.0, 1e3)
        check_real("floor_weight", self.floor_weight, 0.0, 1e3)
        check_real("baseline_xi", self.baseline_xi, 0.0, 1.0)
        check_real("start_logit", self.start_logit, -30.0, 30.0)
        duration = PARAM_BOUNDS["trial_duration"]
        for name in ("scenario_hours", "fixed_hours"):
            check_real(name, getattr(self, name), duration.low / 3600.0, duration.high / 3600.0,
                       low_open=duration.low_open, unit="h")
        if not self.robot_counts:
            raise ValueError("robot_counts must name at least one robot count")
        for n in self.robot_counts:
            check_count("robot_counts", n, MAX_ROBOTS)
        for L in self.scenario_lengths:
            bound = PARAM_BOUNDS["fixed_length"]
            check_real("scenario_lengths", L, bound.low, bound.high)
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {self.activation!r}")
        if len(self.hidden) > MAX_LAYERS or not all(isinstance(h, int) and 1 <= h <= MAX_WIDTH
                                                    for h in self.hidden):
            raise ValueError(f"hidden must be up to {MAX_LAYERS} widths in [1, {MAX_WIDTH}], "
                             f"got {list(self.hidden)}")
        observation_columns(self.senses)   # ValueError for unknown senses
        for s in self.scenarios():
            s.params(self.param_overrides)   # ValueError for a bad override
        lam = self.population or 4 + int(3 * math.log(n_params(self.sizes())))
        work = 8 * (2 * MAX_WIDTH + OBS_DIM)   # a tunnel's rows of the network's state
        largest = max(tunnels_bytes((lam + 1) * s.trials, s.robots, per_slot=work) for s in self.scenarios())
        check_memory(largest, f"es generations of {lam} candidates")

    def start_weights(self) -> np.ndarray:
        """The search's starting mean: zeros, the output biases (GO, YIELD) = (-1, 1) x start_logit / 2."""
        w = np.zeros(n_params(self.sizes()))
        w[-2:] = (-self.start_logit / 2.0, self.start_logit / 2.0)
        return w

    def policy_name(self) -> str:
        """``es-index`` or ``es-idfree``: the name says whether the policy reads its robot's index."""
        return "es-index" if "robot_index" in self.senses else "es-idfree"

    def make_policy(self, weights: np.ndarray) -> MLPPolicy:
        return MLPPolicy(self.sizes(), weights, self.senses, self.activation, sample=True,
                         name=self.policy_name(), meta={"trained_by": "es", "seed": self.seed})


def generation_seed(seed: int, generation: int) -> int:
    """The model seed of generation ``generation``'s trials in a run of ``seed`` (>= TRAIN_SEED_BASE)."""
    return training_stream_seed(seed, generation, ES_TAG)


def _cma_rng(seed: int, generation: int) -> np.random.RandomState:
    entropy = np.random.SeedSequence([int(seed), int(generation), 0x434D41]).generate_state(4)
    return np.random.RandomState(entropy)


class _Candidates:
    """The K candidates of a generation as one compiled controller: tunnel row r plays trial
    ``r % T`` with candidate ``r // T``."""

    def __init__(self, policy: MLPPolicy, T: int) -> None:
        self.policy, self.T = policy, T

    def compiled_controller(self) -> Any:
        return self.policy.compiled_controller()

    def initial_state(self, num_envs: int, n_robots: int, seed: int | None = None,
                      trials: np.ndarray | None = None) -> Any:
        which = np.arange(num_envs) // self.T
        return self.policy.initial_state(num_envs, n_robots, seed=seed, trials=trials, which=which)


def final_mass(policy: Any, params: TunnelParams, seed: int, trials: np.ndarray) -> np.ndarray:
    """(B,) mass at the end of trials ``trials`` of ``seed`` (compiled, no records beyond the end)."""
    n_ticks = int(round(params.trial_duration / params.dt))
    ends = np.array([n_ticks], np.int64)
    return run_chunk(policy, params, seed, trials, n_ticks, ends, ends)["mass"][:, -1]


def fitness(cfg: ESConfig, weights: np.ndarray, seed: int) -> tuple[np.ndarray, float]:
    """(K,) fitness of the candidates ``weights`` (K, P) on the trials of model seed ``seed``, and
    the mass ratio of candidate 0 to Adaptive in the main scenario: the weighted mean of the
    scenarios' log mass ratios, less :attr:`ESConfig.floor_weight` times each other scenario's
    shortfall below Adaptive (over the same sum of weights)."""
    K = weights.shape[0]
    policy = cfg.make_policy(weights)
    total = np.zeros(K)
    weight_sum = 0.0
    main_ratio = math.nan
    for j, sc in enumerate(cfg.scenarios()):
        params = sc.params(cfg.param_overrides)
        trials = np.arange(sc.trials, dtype=np.int64)
        base = final_mass(Adaptive(xi=cfg.baseline_xi), params, seed, trials).mean()
        mass = final_mass(_Candidates(policy, sc.trials), params, seed, np.tile(trials, K))
        ratio = mass.reshape(K, sc.trials).mean(axis=1) / max(base, 1e-9)
        log_ratio = np.log(np.maximum(ratio, 1e-9))
        total += sc.weight * log_ratio
        if j > 0:
            total -= cfg.floor_weight * np.maximum(-log_ratio, 0.0)
        weight_sum += sc.weight
        if j == 0:
            main_ratio = float(ratio[0])
    return total / max(weight_sum, 1e-12), main_ratio


# ---------------------------------------------------------------------------
# state files
# ---------------------------------------------------------------------------
def _to_json(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return {"ndarray": value.tolist(), "dtype": str(value.dtype)}
    if isinstance(value, np.generic):
        return value.item()
    return value


def _from_json(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) != {"ndarray", "dtype"} or value["dtype"] not in ("float64", "int64", "bool"):
            raise ValueError("an optimizer field is neither a number nor an array")
        return np.asarray(value["ndarray"], dtype=value["dtype"])
    if value is None or isinstance(value, (bool, int, float)):
        return value
    raise ValueError("an optimizer field is neither a number nor an array")


def save_state(path: Path, optimizer: Any, generation: int, trials: int, wall: float,
               journal: RunJournal) -> None:
    state = {k: _to_json(v) for k, v in vars(optimizer).items() if k != "_rng"}   # reseeded per generation
    text = json.dumps(jsonable({"format": "tunnel-marl-es-state", "generation": generation, "trials": trials,
                                "wall_s": wall, "optimizer": state}), allow_nan=False)
    with atomic_path(path) as tmp:
        tmp.write_text(text + "\n", encoding="utf-8")
        journal.record(path.name, tmp)   # the digest before the move (journal module docstring)


def load_state(path: Path, n_dim: int) -> tuple[Any, int, int, float]:
    """The optimizer, generation, trials and wall seconds of ``es_state.json`` (read as data)."""
    from cmaes import CMA

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        state = {str(k): _from_json(v) for k, v in data["optimizer"].items()}
        generation, trials, wall = int(data["generation"]), int(data["trials"]), float(data["wall_s"])
        popsize = state.get("_popsize")
        if isinstance(popsize, bool) or not isinstance(popsize, int) or not 2 <= popsize <= 100_000:
            raise ValueError("no population size")
        fresh = CMA(mean=np.zeros(n_dim), sigma=1.0, population_size=popsize)
        want = set(vars(fresh)) - {"_rng"}
        if data.get("format") != "tunnel-marl-es-state" or state.get("_n_dim") != n_dim or set(state) != want:
            raise ValueError(f"not the state of a search over {n_dim} parameters by this version of cmaes")
        for key, value in state.items():
            ref = vars(fresh)[key]
            if isinstance(ref, np.ndarray) and isinstance(value, np.ndarray) and ref.shape != value.shape \
                    or isinstance(ref, (int, float)) and not isinstance(value, (int, float)):
                raise ValueError(f"field {key} has the wrong kind or shape")
        vars(fresh).update(state)
        optimizer = fresh
    except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable ES state ({exc})") from None
    return optimizer, generation, trials, wall


def read_curve(path: Path) -> list[dict[str, float]]:
    """The rows of an ES run's ``curve.csv`` (every column as float; empty if absent)."""
    return curves.read_curve(path, CURVE_COLUMNS, "an ES curve")


def _write_curve(path: Path, rows: list[dict[str, float]]) -> None:
    curves.write_curve(path, CURVE_COLUMNS, rows, ints=("generation", "trials"))


def plot_curve(out: Path, rows: list[dict[str, float]], title: str) -> None:
    fig, ax = curves.curve_axes()
    if rows:
        g = [r["generation"] for r in rows]
        ax.plot(g, [math.exp(r["fitness_mean"]) for r in rows], label="population mean", alpha=0.7)
        ax.plot(g, [math.exp(r["mean_fitness"]) for r in rows], label="search mean (all scenarios)")
        ax.plot(g, [r["mean_ratio_main"] for r in rows], label="search mean, main scenario", alpha=0.7)
        ax.axhline(1.0, color="k", lw=0.8, ls=":")
        ax.legend(loc="lower right", fontsize=8)
    curves.save_curve(fig, ax, out / "curve.png", "generation", "mass / Adaptive's (training trials)", title)


# ---------------------------------------------------------------------------
# the trainer
# ---------------------------------------------------------------------------
def train(cfg: ESConfig) -> str:
    """Run (or resume) the search of ``cfg``; the path of the final ``out/model.json``."""
    if not isinstance(cfg, ESConfig):
        raise ValueError(f"cfg must be an ESConfig, got {type(cfg).__name__}")
    cfg.validate()
    from cmaes import CMA

    sizes = cfg.sizes()
    P = n_params(sizes)
    out = check_out_dir(cfg.out, kind="train", replaced=False)
    remove_stale_temp_files(out)
    state_path = out / STATE_NAME
    journal: RunJournal | None = None
    if state_path.is_file():
        journal = check_resume(out, RECIPE, cfg, [state_path])
        optimizer, start, trials_done, wall0 = load_state(state_path, P)
    else:
        check_recipe(out, RECIPE, cfg)
        optimizer = CMA(mean=cfg.start_weights(), sigma=cfg.sigma, seed=0,
                        population_size=cfg.population or None)
        start, trials_done, wall0 = 0, 0, 0.0
    out.mkdir(parents=True, exist_ok=True)
    if journal is None:
        journal = RunJournal.start(out, RECIPE, run_settings(cfg))
    else:
        journal.write()
    rows = [r for r in read_curve(out / "curve.csv") if r["generation"] <= start] if start else []
    complete = (start >= cfg.generations and journal.finished == start
                and all((out / f).is_file() for f in FILES))
    if start:
        print(f"resuming from {STATE_NAME} at generation {start}")
    lam = optimizer.population_size
    per_gen = sum(s.trials for s in cfg.scenarios()) * (lam + 1)
    bar = None
    if cfg.progress and start < cfg.generations:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.generations, initial=start, desc=f"es ({lam} candidates, {P} parameters)",
                   unit="gen")
    t0 = time.perf_counter()
    g = start
    if start < cfg.generations:
        journal.set_finished(None)
    try:
        while g < cfg.generations:
            optimizer._rng = _cma_rng(cfg.seed, g)
            xs = np.array([optimizer.ask() for _ in range(lam)])
            candidates = np.vstack([optimizer.mean[None], xs])
            fit, main_ratio = fitness(cfg, candidates, generation_seed(cfg.seed, g))
            optimizer.tell([(x, -float(f)) for x, f in zip(xs, fit[1:], strict=True)])
            g += 1
            trials_done += per_gen
            rows.append({"generation": g, "trials": trials_done, "wall_s": wall0 + time.perf_counter() - t0,
                         "fitness_mean": float(fit[1:].mean()), "fitness_best": float(fit[1:].max()),
                         "mean_fitness": float(fit[0]), "mean_ratio_main": main_ratio})
            if bar is not None:
                bar.update(1)
                bar.set_postfix(mean_ratio=f"{math.exp(fit[0]):.3f}")
            if g % cfg.checkpoint_every == 0 or g == cfg.generations:
                _write_curve(out / "curve.csv", rows)
                save_state(state_path, optimizer, g, trials_done, wall0 + time.perf_counter() - t0, journal)
    finally:
        if bar is not None:
            bar.close()
    wall = wall0 + time.perf_counter() - t0
    final = out / MODEL_NAME
    if complete:
        print(f"training already complete at generation {g} (budget {cfg.generations})")
    else:
        policy = cfg.make_policy(np.asarray(optimizer.mean))
        policy.meta.update(generations=g, trials=trials_done)
        policy.save(final)
        _write_curve(out / "curve.csv", rows)
        plot_curve(out, rows, f"es ({cfg.policy_name()}): search mean vs Adaptive, training trials")
        write_json_atomic(out / "config.json", {
            "recipe": RECIPE, **provenance(), "config": asdict(cfg), "sizes": list(sizes), "parameters": P,
            "population": lam, "generations": g, "trials": trials_done, "wall_time_s": wall,
            "scenarios": [asdict(s) for s in cfg.scenarios()], "files": FILES})
        journal.set_finished(g)
    write_manifest(out, "train", [f for f in FILES if (out / f).exists()])
    return str(final)
