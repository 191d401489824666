"""Sweeps on Ray Tune with Optuna's TPE as the search algorithm, resumable from their storage.

:func:`run_sweep` is generic: any objective of a candidate's values (a calibration
score, a training run's return) over a box of ranges.

Contract
--------
* ``objective(config) -> float | dict``: ``config`` maps each name of ``space`` to a
  float; a float return is the metric, a dict must hold the metric (``metric``, default
  ``"score"``) and may hold other JSON values, all kept in the results. It runs in a Ray
  worker (one Tune trial per candidate, ``cpus_per_trial`` CPUs each), so it must be
  picklable and must return what it wants kept: changes it makes to objects of the
  calling process are lost. :func:`from_optuna` turns an Optuna objective (one that calls
  ``trial.suggest_float(name, ...)``) into such a function, with ``trial.user_attrs``
  added to its results.
* Search: :class:`ray.tune.search.optuna.OptunaSearch` with an
  ``optuna.samplers.TPESampler(seed=seed)``; ``space`` maps a name to ``(low, high, log)``
  and ``points_to_evaluate`` are tried first (as ``study.enqueue_trial``). At most
  ``max_concurrent`` candidates run at once (default: as many as the cluster's CPUs
  allow), which is what TPE's suggestions are conditioned on.
* Storage: Tune's own layout (Ray Tune user guide, "How to Configure Persistent Storage
  in Ray Tune"): ``storage_dir/name/`` holds ``experiment_state-*.json``, the searcher's
  state and one directory per candidate, ``candidate_<n>`` (n = 1, 2, ... as drawn), with its
  ``params.json``, ``result.json`` and ``progress.csv``. Beside them run_sweep writes
  ``storage_dir/name/sweep.json`` (the call's settings, every finished candidate with
  its config and results, the best), atomically, when a run ends. On a cluster of
  several machines ``storage_dir`` must be a directory every node sees (NFS) or a
  cloud URI's local mirror, as that guide says.
* Resume ("How to Enable Fault Tolerance in Ray Tune": ``Tuner.can_restore`` /
  ``Tuner.restore``): a sweep stopped mid-way (Ctrl-C, a killed driver) is continued by
  calling run_sweep again with the same ``storage_dir`` and ``name`` (``resume=True``):
  ``Tuner.restore`` reloads the finished candidates and the searcher's state, re-runs the
  candidates that were running and draws the rest, up to ``num_samples`` in all. A
  finished candidate is never run again. ``resume=False`` on an existing sweep, or a
  resume with other settings than ``sweep-settings.json`` holds (Tune restores a sweep as
  it was started), is a ``ValueError`` (choose another name or directory).
* Bad input (empty space, a range with low >= high or a log range with low <= 0,
  ``num_samples`` < 1) is a one-line ``ValueError`` before Ray starts.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..util.outputs import write_json_atomic

__all__ = ["SWEEP_JSON", "SweepResult", "from_optuna", "run_sweep"]

SWEEP_JSON = "sweep.json"
"""Results file run_sweep writes beside Tune's files in ``storage_dir/name/``."""
SETTINGS_JSON = "sweep-settings.json"
"""What a sweep was started with (``num_samples``, ``seed``, ``metric``, ``mode``, ``space``); a
resume with other settings is refused."""

Range = tuple[float, float, bool]
"""(low, high, log scale) of one searched value."""


@dataclass
class SweepResult:
    """The finished candidates of a sweep (this run's and the resumed ones), best first."""

    path: Path
    """``storage_dir/name``: Tune's experiment directory, with ``sweep.json``."""
    metric: str
    mode: str
    candidates: list[dict[str, Any]] = field(default_factory=list)
    """``{"index", "trial_id", "config", "results"}`` per finished candidate, best first; ``index``
    is the 0-based order in which the searcher drew it (``points_to_evaluate`` first)."""
    unfinished: int = 0
    """Of the ``num_samples``, how many have not finished (a stopped run: resume to finish them)."""

    @property
    def best(self) -> dict[str, Any] | None:
        return self.candidates[0] if self.candidates else None


def check_space(space: Mapping[str, Range]) -> dict[str, Range]:
    """``space`` validated: a non-empty map of name -> (low, high, log), low < high, log ranges > 0."""
    if not space:
        raise ValueError("the search space is empty")
    out: dict[str, Range] = {}
    for name, spec in space.items():
        try:
            low, high, log = float(spec[0]), float(spec[1]), bool(spec[2])
        except (TypeError, ValueError, IndexError):
            raise ValueError(f"range of {name!r} must be (low, high, log), got {spec!r}") from None
        if not (math.isfinite(low) and math.isfinite(high) and low < high) or (log and low <= 0):
            raise ValueError(f"range of {name!r} must have finite low < high (and low > 0 on a log scale), "
                             f"got ({low:g}, {high:g}, log={log})")
        out[str(name)] = (low, high, log)
    return out


def from_optuna(objective: Callable[[Any], float]) -> Callable[[dict[str, float]], dict[str, Any]]:
    """An objective of a config from an Optuna objective of a trial (``optuna.trial.FixedTrial``
    answers its ``suggest_*`` calls with the config's values); results: ``score`` and the
    trial's user attributes."""
    return functools.partial(_run_optuna_objective, objective)


def _run_optuna_objective(objective: Callable[[Any], float], config: dict[str, float]) -> dict[str, Any]:
    import optuna

    trial = optuna.trial.FixedTrial(dict(config))
    return {"score": float(objective(trial)), **trial.user_attrs}


def _trial_dirname(trial: Any) -> str:
    """Directory of a candidate under the sweep's: ``candidate_<n>``, n = 1, 2, ... in the order the
    searcher drew them (Tune's experiment tag starts with that counter)."""
    counter = str(getattr(trial, "experiment_tag", "")).split("_", 1)[0]
    return f"candidate_{int(counter):05d}" if counter.isdigit() else f"candidate_{trial.trial_id}"


def _index(result: Any) -> int | None:
    """0-based order in which the searcher drew a finished candidate (from its directory name)."""
    name = Path(str(result.path)).name
    counter = name.removeprefix("candidate_")
    return int(counter) - 1 if name.startswith("candidate_") and counter.isdigit() else None


def _trainable(objective: Callable[[dict[str, float]], Any], metric: str, config: dict[str, float]
               ) -> dict[str, Any]:
    """One Tune trial: the objective's results, as Tune's final report."""
    out = objective(dict(config))
    results = dict(out) if isinstance(out, Mapping) else {metric: out}
    if metric not in results:
        raise ValueError(f"the objective returned no {metric!r} (got keys {sorted(results)})")
    results[metric] = float(results[metric])
    return results


def run_sweep(objective: Callable[[dict[str, float]], Any], space: Mapping[str, Range], num_samples: int,
              storage_dir: str | Path, seed: int = 0, resume: bool = True, *, name: str = "sweep",
              metric: str = "score", mode: str = "min",
              points_to_evaluate: list[dict[str, float]] | None = None, max_concurrent: int | None = None,
              cpus_per_trial: float = 1.0, n_startup_trials: int = 10,
              address: str | None = None) -> SweepResult:
    """Search ``space`` for the best ``metric`` of ``objective`` with ``num_samples`` candidates
    (module docstring); ``address`` as :func:`tunnel_marl.evaluation.ray_backend.connect`."""
    from ..model.limits import check_count, check_seed
    from .ray_backend import connect

    space = check_space(space)
    num_samples = check_count("num_samples", num_samples, 10**7)
    seed = check_seed(seed)
    if mode not in ("min", "max"):
        raise ValueError(f"mode must be min or max, got {mode!r}")
    path = Path(storage_dir).resolve() / name
    connect(address)
    import optuna
    from ray import tune
    from ray.tune.search import ConcurrencyLimiter
    from ray.tune.search.optuna import OptunaSearch

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    trainable = tune.with_resources(functools.partial(_trainable, objective, metric), {"cpu": cpus_per_trial})
    started = time.time()
    settings = {"num_samples": num_samples, "seed": seed, "metric": metric, "mode": mode,
                "space": {n: list(r) for n, r in space.items()}}
    if tune.Tuner.can_restore(str(path)):
        if not resume:
            raise ValueError(f"{path} already holds a sweep: resume it (resume=True) or choose another "
                             "name or storage directory")
        _check_same(path, settings)
        tuner = tune.Tuner.restore(str(path), trainable, resume_unfinished=True, resume_errored=True)
    else:
        path.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path / SETTINGS_JSON, settings)
        dists = {n: optuna.distributions.FloatDistribution(lo, hi, log=log)
                 for n, (lo, hi, log) in space.items()}
        sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=min(n_startup_trials, num_samples))
        search = OptunaSearch(dists, metric=metric, mode=mode, sampler=sampler,
                              points_to_evaluate=[dict(p) for p in points_to_evaluate or []])
        if max_concurrent is not None:
            search = ConcurrencyLimiter(search, max_concurrent=check_count("max_concurrent", max_concurrent,
                                                                           10**5))
        tuner = tune.Tuner(
            trainable,
            tune_config=tune.TuneConfig(search_alg=search, num_samples=num_samples, metric=metric, mode=mode,
                                        trial_dirname_creator=_trial_dirname),
            run_config=tune.RunConfig(name=name, storage_path=str(path.parent), verbose=0),
        )
    grid = tuner.fit()   # Ctrl-C: Tune saves its state and returns what has finished
    result = _collect(grid, path, metric, mode, num_samples)
    write_json_atomic(path / SWEEP_JSON, {
        "storage": str(path), **settings, "wall_time_s": time.time() - started,
        "unfinished": result.unfinished, "best": result.best, "candidates": result.candidates})
    return result


def _check_same(path: Path, settings: dict[str, Any]) -> None:
    """ValueError unless the stored sweep was started with ``settings`` (Tune resumes a sweep as it was)."""
    try:
        stored = json.loads((path / SETTINGS_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        raise ValueError(f"{path} holds a sweep without a readable {SETTINGS_JSON}") from None
    changed = [k for k in settings if stored.get(k) != settings[k]]
    if changed:
        raise ValueError(f"{path} holds a sweep started with other {', '.join(changed)} "
                         f"({', '.join(f'{k}={stored.get(k)!r}' for k in changed)}); a sweep resumes as it "
                         "was started: give the same settings or another storage directory")


def _collect(grid: Any, path: Path, metric: str, mode: str, num_samples: int) -> SweepResult:
    """The finished candidates of a Tune ResultGrid, best first."""
    done = []
    for r in grid:
        metrics = r.metrics or {}
        if r.error is not None or metric not in metrics:
            continue
        kept = {k: v for k, v in metrics.items() if k == metric or not _tune_bookkeeping(k)}
        done.append({"index": _index(r), "trial_id": metrics.get("trial_id"), "config": dict(r.config),
                     "results": kept})
    sign = 1.0 if mode == "min" else -1.0
    done.sort(key=lambda c: sign * c["results"][metric])
    return SweepResult(path=path, metric=metric, mode=mode, candidates=done,
                       unfinished=num_samples - len(done))


_TUNE_KEYS = frozenset({"timestamp", "checkpoint_dir_name", "done", "training_iteration", "trial_id", "date",
                        "time_this_iter_s", "time_total_s", "pid", "hostname", "node_ip", "config",
                        "time_since_restore", "iterations_since_restore", "experiment_tag"})


def _tune_bookkeeping(key: str) -> bool:
    """Keys Tune adds to every result (not the objective's)."""
    return key in _TUNE_KEYS
