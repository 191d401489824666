"""One evaluation loop for every controller: K trials of any :class:`~tunnel_marl.policies.Policy`.

:func:`evaluate` drives :mod:`tunnel_marl.model.core` on batches of independent tunnels and
returns an :class:`EvalResult` of per-trial arrays (K trials, N robots, T record times,
H hours). Contract:

* Arguments: each argument of :func:`evaluate` is checked, type and value, before any
  work starts (sizes and memory by :func:`tunnel_marl.model.limits.check_evaluation`); a
  wrong one is a one-line ``ValueError`` naming it (``params must be a TunnelParams ...``,
  ``progress must be True or False, got 'yes'``).
* Chunks: the trials are split into chunks of ``batch_size`` trials (default: all, or about
  two per CPU on Ray), each simulated by :func:`tunnel_marl.evaluation.trials.run_chunk`
  (which says how scripted and learned controllers run, what is recorded, the decision log
  and the per-tick recorder), and assembled in order. Trial k runs the model's and the
  controller's streams of (``seed``, k), so trial k's result is the same whatever
  ``batch_size``, ``threads``, the backend and the other trials of the call.
* Where: in this process, or as Ray tasks when the caller passes ``backend="ray"`` or a
  :class:`~tunnel_marl.evaluation.ray_backend.RayBackend` (nothing else moves a call onto
  Ray); the results are the same bit for bit. A ``recorder`` is called in this process, so
  it cannot run on Ray (a ValueError).
* Recording: every ``record_every`` seconds from t = 0, plus the end of the trial. The
  ``trips`` counter is snapshotted at every full hour and at the end, so
  ``trips_per_hour[k, h]`` counts the trips started (entries into the tunnel) in hour h:
  [3600 h, min(3600 (h + 1), duration)); the last "hour" is partial when the duration is not
  a whole number of hours. ``unsuccessful_trips`` are the trips that have *ended* without
  pellets (:func:`tunnel_marl.evaluation.trials.unsuccessful_trips`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..model import core
from ..model.limits import MAX_TUNNELS, check_count, check_evaluation, check_flag, check_real, check_seed
from ..model.params import TunnelParams
from ..policies import Policy, make_policy
from ..util.outputs import finite_or_none
from ..util.units import SECONDS_PER_HOUR
from . import ray_backend
from .metrics import gini, mean_ci95
from .ray_backend import RayBackend
from .trials import (
    DECISION_LOG_FIELDS,
    ON_TRIP_MODES,
    Progress,
    Recorder,
    run_chunk,
    schedule,
    sorted_log,
    unsuccessful_trips,
)

__all__ = ["evaluate", "EvalResult", "Measure", "MEASURES", "MEASURE", "ON_TRIP_MODES", "unsuccessful_trips",
           "SECONDS_PER_HOUR", "DECISION_LOG_FIELDS", "TRIAL_RECORD"]


@dataclass
class EvalResult:
    """Per-trial results of :func:`evaluate` (K trials, N robots, T record times, H hours)."""

    params: TunnelParams
    policy_name: str
    policy_repr: str
    """The controller with its arguments, e.g. ``Adaptive(alpha=0.6, ...)``."""
    seed: int
    duration: float
    """s, simulated time per trial."""
    batch_size: int
    times: np.ndarray            # (T,) float64, s, record times
    mass: np.ndarray             # (K, T) float64, g on the scale at each record time
    length: np.ndarray           # (K, T) float64, BL, true tunnel length at each record time
    mass_g: np.ndarray           # (K,) float64, g excavated at the end
    tunnel_length_bl: np.ndarray  # (K,) float64, BL, tunnel length at the end
    trips: np.ndarray            # (K, N) int64, entries into the tunnel
    successful_trips: np.ndarray  # (K, N) int64, trips that dumped pellets
    unsuccessful_trips: np.ndarray  # (K, N) int64, ended trips without pellets
    rests: np.ndarray            # (K, N) int64, rests taken
    give_ups: np.ndarray         # (K, N) int64, reversals
    drops: np.ndarray            # (K, N) int64, loads lost in head-on maneuvers
    contact_decisions: np.ndarray  # (K, N) int64, contact decisions taken
    time_outside: np.ndarray     # (K, N) float64, s outside the tunnel
    time_in_tunnel: np.ndarray   # (K, N) float64, s in the tunnel
    time_contact: np.ndarray     # (K, N) float64, s in the tunnel touching another robot
    fraction_outside: np.ndarray  # (K, N) float64, time_outside / (time_outside + time_in_tunnel)
    fraction_in_tunnel: np.ndarray  # (K, N) float64, time_in_tunnel / (time_outside + time_in_tunnel)
    fraction_contact: np.ndarray  # (K, N) float64, time_contact / time_in_tunnel (0 if never in)
    gini_trips: np.ndarray       # (K,) float64, Gini of trips over robots
    hour_edges: np.ndarray       # (H + 1,) float64, s, boundaries of the per-hour windows
    trips_per_hour: np.ndarray   # (K, H, N) int64, trips started in each hour
    gini_trips_per_hour: np.ndarray  # (K, H) float64
    jam_count: np.ndarray        # (K, N + 1) int64, jams formed, by size
    jam_time: np.ndarray         # (K, N + 1) float64, s of cluster presence, by size
    deposited: np.ndarray        # (K, N) float64, g dumped by each robot
    activity_time: np.ndarray    # (K, N, N_ACTIVITIES) float64, s per Activity (docs/model.md, Diagnostics)
    give_up_time: np.ndarray     # (K, N) float64, s in the tunnel on trips that ended in a give-up
    jam_lifetimes: np.ndarray    # (K, N + 1, N_LIFETIME_BINS) int64, ended episodes of size >= k by lifetime
    jam_starts_by_length: np.ndarray  # (K, N + 1, N_LENGTH_BINS) int64, episodes >= k begun by length
    time_at_length: np.ndarray   # (K, N_LENGTH_BINS) float64, s of trial time at each length bin
    traces: dict[str, np.ndarray] | None = field(default=None)
    """Policy traces (e.g. ``length_estimate``, ``p_reverse``, ``p_enter``), each (K, T, N)."""
    decisions: dict[str, np.ndarray] | None = field(default=None)
    """Decision log (``log_decisions=True``): flat arrays named by :data:`DECISION_LOG_FIELDS`."""

    @property
    def num_trials(self) -> int:
        return int(self.mass_g.shape[0])

    @property
    def n_robots(self) -> int:
        return int(self.trips.shape[1])

    # -- JSON views --------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """JSON-ready aggregate over trials: ``{"mean", "ci95"}`` per measure.

        Per-robot measures are averaged over the robots of a trial first, then over
        trials (trials are the independent samples). ``*_robot_sd`` is the spread
        across robots (standard deviation within a trial, averaged over trials).
        """
        def stat(values: np.ndarray) -> dict[str, float | None]:
            m, h = mean_ci95(values)
            return {"mean": finite_or_none(m), "ci95": finite_or_none(h)}

        per_hour = [stat(self.gini_trips_per_hour[:, h]) for h in range(self.gini_trips_per_hour.shape[1])]
        return {
            "policy": self.policy_name,
            "policy_repr": self.policy_repr,
            "seed": int(self.seed),
            "num_trials": self.num_trials,
            "n_robots": self.n_robots,
            "duration_s": float(self.duration),
            "batch_size": int(self.batch_size),
            "params": self.params.to_dict(),
            **{m.key: stat(m.values(self)) for m in MEASURES},
            "hour_edges_s": self.hour_edges.tolist(),
            "gini_trips_per_hour": per_hour,
            "jam_count_per_trial": [finite_or_none(v) for v in self.jam_count.mean(axis=0)],
            "jam_time_per_trial_s": [finite_or_none(v) for v in self.jam_time.mean(axis=0)],
            "record_times_s": self.times.tolist(),
            "mass_mean_g": [finite_or_none(v) for v in self.mass.mean(axis=0)],
            "length_mean_bl": [finite_or_none(v) for v in self.length.mean(axis=0)],
        }

    def trial_records(self) -> list[dict[str, Any]]:
        """One JSON-ready dict per trial (:data:`TRIAL_RECORD`: lists per robot; time series under
        ``*_series``)."""
        records = []
        for k in range(self.num_trials):
            rec: dict[str, Any] = {"trial": k}
            for key, name in TRIAL_RECORD.items():
                value = getattr(self, name)[k]
                if key == "give_ups":
                    rec[key] = int(value.sum())
                else:
                    rec[key] = value.tolist() if np.ndim(value) else float(value)
            records.append(rec)
        return records


TRIAL_RECORD: dict[str, str] = {
    "mass_g": "mass_g", "tunnel_length_bl": "tunnel_length_bl", "trips": "trips",
    "successful_trips": "successful_trips", "unsuccessful_trips": "unsuccessful_trips", "rests": "rests",
    "give_ups": "give_ups", "give_ups_per_robot": "give_ups", "drops_per_robot": "drops",
    "contact_decisions": "contact_decisions", "gini_trips": "gini_trips",
    "fraction_outside": "fraction_outside", "fraction_in_tunnel": "fraction_in_tunnel",
    "fraction_contact": "fraction_contact", "time_outside_s": "time_outside",
    "time_in_tunnel_s": "time_in_tunnel", "time_contact_s": "time_contact",
    "trips_per_hour": "trips_per_hour",
    "gini_trips_per_hour": "gini_trips_per_hour", "jam_count": "jam_count", "jam_time_s": "jam_time",
    "deposited_g": "deposited", "mass_series_g": "mass", "length_series_bl": "length",
}
"""The keys of a trial's record (:meth:`EvalResult.trial_records`) after ``trial``, in order, and the
:class:`EvalResult` field of each: the value is trial k's entry of the field, a float for a per-trial
number and a list otherwise, except ``give_ups``: the trial's total over the robots
(``give_ups_per_robot`` lists them)."""


@dataclass(frozen=True)
class Measure:
    """One measure of an evaluation: a value per trial, summarised as mean and 95% CI over trials."""

    key: str
    """Its key in :meth:`EvalResult.summary` and the benchmark's records (``<key>_mean``, ``<key>_ci95``)."""
    label: str
    """What it is, with its unit, for tables."""
    decimals: int
    """Decimals it is written with."""
    values: Callable[[EvalResult], np.ndarray]
    """(K,) float64, its value in each trial."""


MEASURES: tuple[Measure, ...] = (
    Measure("mass_g", "mass excavated, g", 1, lambda r: r.mass_g),
    Measure("tunnel_length_bl", "final tunnel length, BL", 2, lambda r: r.tunnel_length_bl),
    Measure("trips_per_robot", "trips per robot", 1, lambda r: r.trips.mean(axis=1)),
    Measure("successful_trips_per_robot", "successful trips per robot", 1,
            lambda r: r.successful_trips.mean(axis=1)),
    Measure("unsuccessful_trips_per_robot", "unsuccessful trips per robot", 1,
            lambda r: r.unsuccessful_trips.mean(axis=1)),
    Measure("rests_per_robot", "rests per robot", 1, lambda r: r.rests.mean(axis=1)),
    Measure("give_ups_per_trial", "give-ups per trial", 1, lambda r: r.give_ups.sum(axis=1)),
    Measure("drops_per_trial", "loads dropped per trial", 1, lambda r: r.drops.sum(axis=1)),
    Measure("contact_decisions_per_trial", "contact decisions per trial", 1,
            lambda r: r.contact_decisions.sum(axis=1)),
    Measure("fraction_outside", "fraction of time outside", 3, lambda r: r.fraction_outside.mean(axis=1)),
    Measure("fraction_outside_robot_sd", "sd across robots of the fraction outside", 3,
            lambda r: r.fraction_outside.std(axis=1)),
    Measure("fraction_contact", "fraction of in-tunnel time in contact", 3,
            lambda r: r.fraction_contact.mean(axis=1)),
    Measure("fraction_contact_robot_sd", "sd across robots of the contact fraction", 3,
            lambda r: r.fraction_contact.std(axis=1)),
    Measure("gini_trips", "Gini of trips", 3, lambda r: r.gini_trips),
)
"""The measures of every evaluation, in the order of :meth:`EvalResult.summary`: the one table that
``simulate``'s printout, the benchmark's records and the summaries read. Per-robot measures
are averaged over the robots of a trial first (trials are the independent samples)."""
MEASURE: dict[str, Measure] = {m.key: m for m in MEASURES}
""":data:`MEASURES` by key."""


# ---------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------
def evaluate(policy: Policy | str, params: TunnelParams, num_trials: int, seed: int,
             duration: float | None = None, record_every: float = 60.0,
             batch_size: int | None = None, progress: bool = False,
             log_decisions: bool = False, threads: int | None = None,
             compiled: bool = True, recorder: Recorder | None = None,
             backend: str | RayBackend | None = None) -> EvalResult:
    """Run ``policy`` on ``num_trials`` independent tunnels for ``duration`` s each.

    ``policy`` is a :class:`Policy` or a name for :func:`make_policy`. ``duration``
    defaults to ``params.trial_duration`` and must lie in (0, trial_duration].
    ``batch_size`` caps how many tunnels are stepped at once (default: all); it changes
    no result. ``log_decisions`` records every decision taken in
    :attr:`EvalResult.decisions` (:mod:`tunnel_marl.evaluation.trials`); it changes no other result.
    ``threads`` (1 .. ``numba.config.NUMBA_NUM_THREADS``; default: numba's setting) is how
    many threads step the tunnels; it changes no result. ``compiled=False`` runs a scripted
    controller through its Python ``act`` (same numbers, slower). ``recorder`` is called after
    every tick (:mod:`tunnel_marl.evaluation.trials`); it implies the Python loop. Sizes and the memory the
    run needs are checked first (:func:`tunnel_marl.model.limits.check_evaluation`).
    ``backend`` None or ``"local"`` runs the chunks of trials in this process; ``"ray"`` or a
    :class:`~tunnel_marl.evaluation.ray_backend.RayBackend` (its address) runs them as Ray tasks
    (:mod:`tunnel_marl.evaluation.ray_backend`); same results.
    """
    if isinstance(policy, str):
        policy = make_policy(policy)
    if not (hasattr(policy, "act") and hasattr(policy, "initial_state")):
        raise ValueError(f"policy must implement initial_state() and act(), got {policy!r}")
    if not isinstance(params, TunnelParams):
        raise ValueError(f"params must be a TunnelParams (see make_params), got {params!r}"[:300])
    seed = check_seed(seed)
    threads = core.check_threads(threads)
    duration = params.trial_duration if duration is None else check_real("duration", duration, unit="s")
    if not 0.0 < duration <= params.trial_duration + 1e-9:
        raise ValueError(f"duration must be in (0, trial_duration={params.trial_duration:g}] s, "
                         f"got {duration:g}")
    record_every = check_real("record_every", record_every, unit="s")
    if not record_every > 0.0:
        raise ValueError(f"record_every must be > 0 s, got {record_every:g}")
    progress, log_decisions, compiled = (check_flag(name, value) for name, value in (
        ("progress", progress), ("log_decisions", log_decisions), ("compiled", compiled)))
    if recorder is not None and not callable(recorder):
        raise ValueError(f"recorder must be None or a function recorder(state, trials), got {recorder!r}")
    K = check_evaluation(params.n_robots, num_trials, duration, record_every,
                         traces=callable(getattr(policy, "traces", None)))
    if batch_size is not None:
        batch_size = check_count("batch_size", batch_size, MAX_TUNNELS)
    ray = ray_backend.resolve(backend)
    if ray is not None and recorder is not None:
        raise ValueError("a recorder is called in this process: it cannot run with backend='ray'")
    batch = ray_backend.chunk_size(K, batch_size, ray.address) if ray is not None else min(batch_size or K, K)

    n_ticks = int(math.ceil(duration / params.dt - 1e-9))
    record_ticks = schedule(np.arange(0.0, duration, record_every), duration, params.dt, n_ticks)
    n_hours = int(math.ceil(duration / SECONDS_PER_HOUR - 1e-9))
    hour_ticks = schedule(SECONDS_PER_HOUR * np.arange(n_hours), duration, params.dt, n_ticks)

    starts = list(range(0, K, batch))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        # the count is of trials' worth of work, fractional while a chunk runs (shown rounded)
        bar = tqdm(total=K, desc=f"evaluate {getattr(policy, 'name', 'policy')}", unit="trial",
                   bar_format="{l_bar}{bar}| {n:.0f}/{total_fmt} [{elapsed}<{remaining}, "
                              "{rate_fmt}{postfix}]")

    def show(trials_done: float) -> None:
        if bar is not None:
            bar.update(trials_done - bar.n)

    def chunk_progress(start: int, size: int) -> Progress | None:
        return None if bar is None else (lambda done: show(start + done * size))

    args = {"n_ticks": n_ticks, "record_ticks": record_ticks, "hour_ticks": hour_ticks,
            "log_decisions": log_decisions, "compiled": compiled and recorder is None}
    trial_chunks = [np.arange(start, min(start + batch, K)) for start in starts]
    try:
        with core.threads(threads):
            if ray is not None:
                runs = ray_backend.run_chunks(policy, params, int(seed), trial_chunks, threads, args,
                                              ray.address)
            else:
                runs = (run_chunk(policy, params, int(seed), trials, **args, recorder=recorder,
                                  progress=chunk_progress(int(trials[0]), trials.size))
                        for trials in trial_chunks)
            chunks = []
            for trials, chunk in zip(trial_chunks, runs, strict=True):
                chunks.append(chunk)
                show(int(trials[-1]) + 1)
    finally:
        if bar is not None:
            bar.close()
    return _assemble(policy, params, int(seed), duration, batch, chunks, record_ticks, hour_ticks)


def _assemble(policy: Policy, params: TunnelParams, seed: int, duration: float, batch: int,
              chunks: list[dict[str, Any]], record_ticks: np.ndarray,
              hour_ticks: np.ndarray) -> EvalResult:
    """Concatenate the chunks along the trial axis and derive the per-trial measures."""
    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(c["state"], name) for c in chunks], axis=0)

    time_outside, time_in = cat("time_outside"), cat("time_in_tunnel")
    time_contact = cat("time_contact")
    total = time_outside + time_in
    safe_total = np.where(total > 0, total, 1.0)
    fraction_outside = np.where(total > 0, time_outside / safe_total, 0.0)
    fraction_in = np.where(total > 0, time_in / safe_total, 0.0)
    fraction_contact = np.where(time_in > 0, time_contact / np.where(time_in > 0, time_in, 1.0), 0.0)

    trips = cat("trips")
    edges_trips = np.concatenate([c["trips_at_edges"] for c in chunks], axis=1)  # (H+1, K, N)
    trips_per_hour = np.diff(edges_trips, axis=0).transpose(1, 0, 2)            # (K, H, N)
    hour_edges = np.minimum(np.append(SECONDS_PER_HOUR * np.arange(hour_ticks.size - 1), duration),
                            duration)

    traces = None
    if chunks[0]["traces"] is not None:
        traces = {name: np.concatenate([c["traces"][name] for c in chunks], axis=0)
                  for name in chunks[0]["traces"]}

    decisions = None
    if chunks[0]["decisions"] is not None:
        decisions = sorted_log(*(np.concatenate([c["decisions"][name] for c in chunks])
                                  for name in DECISION_LOG_FIELDS))

    mass_end = cat("mass")
    length_end = cat("length")
    return EvalResult(
        params=params, policy_name=str(getattr(policy, "name", type(policy).__name__)),
        policy_repr=repr(policy), seed=seed, duration=duration, batch_size=batch,
        times=chunks[0]["times"],
        mass=np.concatenate([c["mass"] for c in chunks], axis=0),
        length=np.concatenate([c["length"] for c in chunks], axis=0),
        mass_g=mass_end, tunnel_length_bl=length_end,
        trips=trips, successful_trips=cat("successes"),
        unsuccessful_trips=np.concatenate([c["unsuccessful"] for c in chunks], axis=0),
        rests=cat("rests"), give_ups=cat("give_ups"), drops=cat("drops"),
        contact_decisions=cat("contact_decisions"),
        time_outside=time_outside, time_in_tunnel=time_in, time_contact=time_contact,
        fraction_outside=fraction_outside, fraction_in_tunnel=fraction_in,
        fraction_contact=fraction_contact,
        gini_trips=np.asarray(gini(trips), np.float64).reshape(-1),
        hour_edges=hour_edges, trips_per_hour=trips_per_hour,
        gini_trips_per_hour=np.asarray(gini(trips_per_hour), np.float64).reshape(trips_per_hour.shape[:2]),
        jam_count=cat("jam_count"), jam_time=cat("jam_time"), deposited=cat("deposited"),
        activity_time=cat("activity_time"), give_up_time=cat("give_up_time"),
        jam_lifetimes=cat("jam_lifetimes"), jam_starts_by_length=cat("jam_starts_by_length"),
        time_at_length=cat("time_at_length"),
        traces=traces, decisions=decisions,
    )
