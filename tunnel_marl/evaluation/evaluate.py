"""One evaluation loop for every controller: K trials of any :class:`~tunnel_marl.policies.Policy`.

:func:`evaluate` drives :mod:`tunnel_marl.model.core` on batches of independent tunnels and
returns an :class:`EvalResult` of per-trial arrays (K trials, N robots, T record times,
H hours). Contract:

* Arguments: each argument of :func:`evaluate` is checked, type and value, before any
  work starts (sizes and memory by :func:`tunnel_marl.model.limits.check_evaluation`); a
  wrong one is a one-line ``ValueError`` naming it (``params must be a TunnelParams ...``,
  ``progress must be True or False, got 'yes'``).
* Randomness: trial k runs the model's stream of (``seed``, k) and the controller's
  stream of (``seed``, k) (:mod:`tunnel_marl.model.stream`; the two use different counters).
  So trial k's result is the same whatever ``batch_size``, ``threads`` and the other
  trials of the call.
* Scripted controllers (those with ``compiled_controller()``, see
  :mod:`tunnel_marl.policies`) run whole trials in compiled code
  (:func:`tunnel_marl.model.kernel.run_trials`), a slice of ticks at a time: each call
  resumes the state where the last one stopped and takes about :data:`SLICE_SECONDS`,
  so Ctrl-C (``KeyboardInterrupt``, raised between calls) lands within about a second and
  the progress bar moves; the slices change no number (a trial's random numbers are keyed
  by its tick count, and a slice ends where a record tick would stop the loop anyway).
  ``compiled=False`` forces the Python loop below, which gives the same numbers. Any
  other policy (learned ones) runs in the Python loop: the policy is called whenever
  some robot of the chunk has a decision pending (it sees the whole batch; robots
  without a decision get ``Action.GO``, which the core ignores), and between decisions
  the core steps event-driven (:func:`core.step_until_decision`, stopping at the record
  times too).
* Recording: every ``record_every`` seconds from t = 0, plus the end of the trial:
  time, mass, true tunnel length and, when the policy has ``traces(state)``, its
  per-robot traces. The ``trips`` counter is snapshotted at every full hour and at the
  end, so ``trips_per_hour[k, h]`` counts the trips started (entries into the tunnel)
  in hour h: [3600 h, min(3600 (h + 1), duration)); the last "hour" is partial when
  the duration is not a whole number of hours.
* Unsuccessful trips are trips that have *ended* without pellets:
  ``trips - successful_trips - on_trip``, where ``on_trip`` is 1 for a robot whose
  current trip has been counted (it entered the tunnel) but has not ended yet: modes
  GOING_IN, DIGGING, EXIT_FACE, GOING_OUT, and DUMPING (see :data:`ON_TRIP_MODES`).
  A robot in ENTERING is waiting at the entrance and has not started a trip (a trip
  is counted at entry into the tunnel).
* Decision log (``log_decisions=True`` only; off by default, and the results are the
  same either way): every decision taken, i.e. every robot with a decision pending on
  a tick where the policy was called (the core applies it on that tick), becomes one
  entry of :attr:`EvalResult.decisions`, flat arrays of equal length
  (:data:`DECISION_LOG_FIELDS`): ``kind`` (:class:`~tunnel_marl.model.spaces.Decision`),
  ``action`` (:class:`~tunnel_marl.model.spaces.Action`), ``length`` (true tunnel length of
  that tunnel, BL), ``length_measurement`` (the deciding robot's L', BL: its observation field
  ``length_measurement`` before the float32 rounding of the observation), ``time`` (s, at the
  start of the tick), ``trial`` and ``robot``.
  Entries are ordered by time, then trial, then robot. Counts match the core's
  counters: per trial and robot, contact entries = ``contact_decisions`` and contact
  YIELDs = ``give_ups``; entry YIELDs = ``rests`` plus 1 for a robot still resting at the
  end, entry GOs = ``trips`` plus 1 for a robot still waiting at the entrance.
* Per-tick recorder (``recorder=``; off by default): ``recorder(state, trials)`` is called
  after every tick with the core's state of the chunk (:class:`~tunnel_marl.model.core.TunnelState`,
  read it, never change it) and the trial index of each of its rows ((B,) int64), so a
  caller can keep what it needs of every tick (positions, say). It runs the Python loop
  one tick at a time (scripted controllers too); the results are the same as without it.
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..model import core, kernel
from ..model.limits import MAX_TUNNELS, check_count, check_evaluation, check_flag, check_real, check_seed
from ..model.params import TunnelParams
from ..model.spaces import Action, Decision, Mode
from ..policies import ControllerKind, Policy, ScriptedState, make_policy
from ..util.outputs import finite_or_none
from ..util.units import SECONDS_PER_HOUR
from . import ray_backend
from .metrics import gini, mean_ci95

assert (int(ControllerKind.FIXED), int(ControllerKind.ADAPTIVE)) == (kernel.FIXED, kernel.ADAPTIVE)
TRACE_NAMES: tuple[str, ...] = ("length_estimate", "p_reverse", "p_enter")
"""Traces of the compiled adaptive rule, in the order of :func:`tunnel_marl.model.kernel.run_trials`."""

__all__ = ["evaluate", "EvalResult", "Measure", "MEASURES", "MEASURE", "ON_TRIP_MODES", "unsuccessful_trips",
           "SECONDS_PER_HOUR", "DECISION_LOG_FIELDS"]

ON_TRIP_MODES: tuple[Mode, ...] = (Mode.GOING_IN, Mode.DIGGING, Mode.EXIT_FACE, Mode.GOING_OUT,
                                   Mode.DUMPING)
"""Modes of a robot whose current trip is counted in ``trips`` but has not ended."""

DECISION_LOG_FIELDS: dict[str, type] = {"kind": np.int8, "action": np.int8, "length": np.float64,
                                        "length_measurement": np.float64, "time": np.float64,
                                        "trial": np.int64, "robot": np.int64}
"""Arrays of :attr:`EvalResult.decisions` (``evaluate(..., log_decisions=True)``) and their dtypes."""


Recorder = Callable[[core.TunnelState, np.ndarray], None]
"""``recorder(state, trials)`` of :func:`evaluate`, called after every tick."""
Progress = Callable[[float], None]
"""``progress(done)``: the fraction of a chunk's work done so far, in [0, 1]."""

SLICE_SECONDS = 0.25
"""Wall seconds each call of the compiled whole-trial loop aims at (the first one runs
:data:`FIRST_SLICE` robot-ticks; each next one is sized from the speed of the last, at most
4 times longer): how late a Ctrl-C may land, and how often the bar moves."""
FIRST_SLICE = 1_000_000
"""Robot-ticks (tunnels x robots x ticks) of the first call of the compiled loop."""
SLICE_TICKS: int | None = None
"""Ticks per call of the compiled loop when set (tests set it); None: sized by :data:`SLICE_SECONDS`."""


def unsuccessful_trips(state: core.TunnelState) -> np.ndarray:
    """(B, N) int64: trips that have ended without pellets reaching the scale."""
    on_trip = np.isin(state.mode, np.asarray(ON_TRIP_MODES, np.int8))
    return state.trips - state.successes - on_trip.astype(np.int64)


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
        """One JSON-ready dict per trial (lists per robot; time series under ``*_series``)."""
        records = []
        for k in range(self.num_trials):
            rec: dict[str, Any] = {
                "trial": k,
                "mass_g": float(self.mass_g[k]),
                "tunnel_length_bl": float(self.tunnel_length_bl[k]),
                "trips": self.trips[k].tolist(),
                "successful_trips": self.successful_trips[k].tolist(),
                "unsuccessful_trips": self.unsuccessful_trips[k].tolist(),
                "rests": self.rests[k].tolist(),
                "give_ups": int(self.give_ups[k].sum()),
                "give_ups_per_robot": self.give_ups[k].tolist(),
                "drops_per_robot": self.drops[k].tolist(),
                "contact_decisions": self.contact_decisions[k].tolist(),
                "gini_trips": float(self.gini_trips[k]),
                "fraction_outside": self.fraction_outside[k].tolist(),
                "fraction_in_tunnel": self.fraction_in_tunnel[k].tolist(),
                "fraction_contact": self.fraction_contact[k].tolist(),
                "time_outside_s": self.time_outside[k].tolist(),
                "time_in_tunnel_s": self.time_in_tunnel[k].tolist(),
                "time_contact_s": self.time_contact[k].tolist(),
                "trips_per_hour": self.trips_per_hour[k].tolist(),
                "gini_trips_per_hour": self.gini_trips_per_hour[k].tolist(),
                "jam_count": self.jam_count[k].tolist(),
                "jam_time_s": self.jam_time[k].tolist(),
                "deposited_g": self.deposited[k].tolist(),
                "mass_series_g": self.mass[k].tolist(),
                "length_series_bl": self.length[k].tolist(),
            }
            records.append(rec)
        return records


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
             backend: str | None = None) -> EvalResult:
    """Run ``policy`` on ``num_trials`` independent tunnels for ``duration`` s each.

    ``policy`` is a :class:`Policy` or a name for :func:`make_policy`. ``duration``
    defaults to ``params.trial_duration`` and must lie in (0, trial_duration].
    ``batch_size`` caps how many tunnels are stepped at once (default: all); it changes
    no result. ``log_decisions`` records every decision taken in
    :attr:`EvalResult.decisions` (see the module docstring); it changes no other result.
    ``threads`` (1 .. ``numba.config.NUMBA_NUM_THREADS``; default: numba's setting) is how
    many threads step the tunnels; it changes no result. ``compiled=False`` runs a scripted
    controller through its Python ``act`` (same numbers, slower). ``recorder`` is called after
    every tick (module docstring); it implies the Python loop. Sizes and the memory the
    run needs are checked first (:func:`tunnel_marl.model.limits.check_evaluation`).
    ``backend="ray"`` runs the chunks of trials as Ray tasks (:mod:`tunnel_marl.evaluation.ray_backend`;
    ``None``: "ray" inside a ``ray_backend.use()`` block, else "local"); same results.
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
    on_ray = ray_backend.active_backend(backend) == "ray"
    if on_ray and recorder is not None:
        raise ValueError("a recorder is called in this process: it cannot run with backend='ray'")
    batch = ray_backend.chunk_size(K, batch_size) if on_ray else min(batch_size or K, K)

    n_ticks = int(math.ceil(duration / params.dt - 1e-9))
    record_ticks = _schedule(np.arange(0.0, duration, record_every), duration, params.dt, n_ticks)
    n_hours = int(math.ceil(duration / SECONDS_PER_HOUR - 1e-9))
    hour_ticks = _schedule(SECONDS_PER_HOUR * np.arange(n_hours), duration, params.dt, n_ticks)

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
            if on_ray:
                runs = ray_backend.run_chunks(policy, params, int(seed), trial_chunks, threads, args)
            else:
                runs = (_run_chunk(policy, params, int(seed), trials, **args, recorder=recorder,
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


def _schedule(times: np.ndarray, duration: float, dt: float, n_ticks: int) -> np.ndarray:
    """Tick indices (ticks completed) at which to record: first tick at or after each time, plus the end."""
    ticks = np.ceil(np.asarray(times, np.float64) / dt - 1e-9).astype(np.int64)
    ticks = np.clip(ticks, 0, n_ticks)
    return np.unique(np.append(ticks, n_ticks))


def _run_chunk(policy: Policy, params: TunnelParams, seed: int, trials: np.ndarray, n_ticks: int,
               record_ticks: np.ndarray, hour_ticks: np.ndarray, log_decisions: bool = False,
               compiled: bool = True, recorder: Recorder | None = None,
               progress: Progress | None = None) -> dict[str, Any]:
    """Simulate the trials ``trials`` (B,) of ``seed``; returns the recorded arrays and the final state.
    ``progress(done)`` is called as the work goes on."""
    B, N = trials.size, params.n_robots
    state = core.init_state(params, B, seed, trials)
    pstate = _initial_state(policy, B, N, seed, trials)
    scripted = callable(getattr(policy, "compiled_controller", None)) and isinstance(pstate, ScriptedState)
    if compiled and scripted:
        out = _run_compiled(policy, params, state, pstate, n_ticks, record_ticks, hour_ticks, log_decisions,
                            progress)
    else:
        each_tick = None if recorder is None else (lambda s: recorder(s, trials))
        out = _run_python(policy, params, state, pstate, n_ticks, record_ticks, hour_ticks, log_decisions,
                          each_tick, progress)
    if out["decisions"] is not None:
        out["decisions"]["trial"] = trials[out["decisions"]["trial"]]
    out.update(state=state, times=_record_times(params, record_ticks), unsuccessful=unsuccessful_trips(state))
    return out


def _initial_state(policy: Policy, B: int, N: int, seed: int, trials: np.ndarray) -> Any:
    """``policy.initial_state`` with the trial indices, or without them for a policy whose
    ``initial_state`` does not take ``trials`` (written before the per-trial streams)."""
    try:
        takes_trials = "trials" in inspect.signature(policy.initial_state).parameters
    except (TypeError, ValueError):
        takes_trials = False
    if takes_trials:
        return policy.initial_state(B, N, seed=seed, trials=trials)
    return policy.initial_state(B, N, seed=seed)


def _record_times(params: TunnelParams, record_ticks: np.ndarray) -> np.ndarray:
    """(T,) s, the clock at each record tick (the core's t: dt added once per tick)."""
    t = np.zeros(int(record_ticks[-1]) + 1)
    t[1:] = params.dt
    return np.cumsum(t)[record_ticks]


def _sorted_log(kind, action, length, length_measurement, time, trial, robot) -> dict[str, np.ndarray]:
    """The decision log as arrays of :data:`DECISION_LOG_FIELDS`, ordered by time, trial, robot."""
    cols = (kind, action, length, length_measurement, time, trial, robot)
    order = np.lexsort((robot, trial, time))
    return {name: np.asarray(col)[order].astype(dtype)
            for (name, dtype), col in zip(DECISION_LOG_FIELDS.items(), cols, strict=True)}


def _run_compiled(policy: Policy, params: TunnelParams, state: core.TunnelState, pstate: ScriptedState,
                  n_ticks: int, record_ticks: np.ndarray, hour_ticks: np.ndarray,
                  log_decisions: bool, progress: Progress | None = None) -> dict[str, Any]:
    """Whole trials of a scripted controller in compiled code, in slices of ticks (:func:`_slices`), each
    call resuming the state of the last (two passes with the decision log: one counts each trial's
    decisions, the second, from the same start, writes them)."""
    B, N = state.num_envs, state.n_robots
    kind, A = policy.compiled_controller()  # type: ignore[attr-defined]
    T, H = record_ticks.size, hour_ticks.size
    record_ticks, hour_ticks = np.asarray(record_ticks, np.int64), np.asarray(hour_ticks, np.int64)
    start, pstart = (state.copy(), _copy_scripted(pstate)) if log_decisions else (None, None)
    M, A = core.model_arrays(params), np.asarray(A, np.float64)
    passes = 2 if log_decisions else 1

    def run(s: core.TunnelState, q: ScriptedState, log_at: np.ndarray, logs: tuple, pass_: int) -> tuple:
        """One pass; ``log_at`` (B,): where each trial's next decision is written (empty: none)."""
        mass, length = np.zeros((B, T)), np.zeros((B, T))
        traces = np.zeros((3, B, T, N) if kind == kernel.ADAPTIVE else (3, 1, 1, 1))
        edges = np.zeros((H, B, N), np.int64)
        counts = np.zeros(B, np.int64)
        S, Q = s.arrays(), q.arrays()
        for a, b in _slices(n_ticks, B * N):
            # the record and hour ticks of [a, b) (and the end, in the last slice), from a
            r0, r1 = np.searchsorted(record_ticks, a), T if b == n_ticks else np.searchsorted(record_ticks, b)
            h0, h1 = np.searchsorted(hour_ticks, a), H if b == n_ticks else np.searchsorted(hour_ticks, b)
            m, ln = np.zeros((B, r1 - r0)), np.zeros((B, r1 - r0))
            tr = np.zeros((3, B, r1 - r0, N)) if kind == kernel.ADAPTIVE else traces
            e = np.zeros((h1 - h0, B, N), np.int64)
            c = np.zeros(B, np.int64)
            kernel.run_trials(M, S, int(kind), A, Q, int(b - a), record_ticks[r0:r1] - a,
                              hour_ticks[h0:h1] - a, m, ln, tr, e, log_at, *logs, c)
            mass[:, r0:r1], length[:, r0:r1], edges[h0:h1] = m, ln, e
            if kind == kernel.ADAPTIVE:
                traces[:, :, r0:r1] = tr
            counts += c
            if log_at.size:
                log_at += c
            if progress is not None:
                progress((pass_ + b / n_ticks) / passes)
        return mass, length, traces, edges, counts

    empty = (np.zeros(0, np.int8), np.zeros(0, np.int8), np.zeros(0), np.zeros(0), np.zeros(0),
             np.zeros(0, np.int64))
    mass, length, traces, edges, counts = run(state, pstate, np.zeros(0, np.int64), empty, 0)
    decisions = None
    if log_decisions:
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        total = int(counts.sum())
        logs = (np.zeros(total, np.int8), np.zeros(total, np.int8), np.zeros(total), np.zeros(total),
                np.zeros(total), np.zeros(total, np.int64))
        run(start, pstart, offsets, logs, 1)
        trial = np.repeat(np.arange(B), counts)
        decisions = _sorted_log(logs[0], logs[1], logs[2], logs[3], logs[4], trial, logs[5])
    trace_dict = None
    if kind == kernel.ADAPTIVE:
        trace_dict = {name: traces[j] for j, name in enumerate(TRACE_NAMES)}
    return {"mass": mass, "length": length, "traces": trace_dict, "trips_at_edges": edges,
            "decisions": decisions}


def _slices(n_ticks: int, robots: int) -> Iterator[tuple[int, int]]:
    """Tick ranges [a, b) that cover [0, n_ticks) in order, for a batch of ``robots`` robots in all:
    :data:`SLICE_TICKS` ticks each when set, else a first one of :data:`FIRST_SLICE` robot-ticks and
    each next one sized from the wall time the consumer took for the last (about :data:`SLICE_SECONDS`)."""
    a = 0
    size = SLICE_TICKS or max(1, FIRST_SLICE // max(robots, 1))
    while a < n_ticks:
        b = min(n_ticks, a + size)
        began = time.perf_counter()
        yield a, b
        if SLICE_TICKS is None:
            took = max(time.perf_counter() - began, 1e-6)
            size = max(1, min(4 * size, int(size * SLICE_SECONDS / took)))
        a = b


def _copy_scripted(q: ScriptedState) -> ScriptedState:
    return ScriptedState(*(a.copy() for a in q.arrays()))


def _run_python(policy: Policy, params: TunnelParams, state: core.TunnelState, pstate: Any,
                n_ticks: int, record_ticks: np.ndarray, hour_ticks: np.ndarray,
                log_decisions: bool, each_tick: Callable[[core.TunnelState], None] | None = None,
                progress: Progress | None = None) -> dict[str, Any]:
    """The Python loop: the policy acts at decisions, the core steps event-driven in between
    (each tunnel stops at its decisions and at the record and hour ticks), or one tick at a
    time with ``each_tick`` called after each; ``progress`` gets the ticks done by the slowest tunnel."""
    B, N = state.num_envs, state.n_robots
    T, H = record_ticks.size, hour_ticks.size
    has_traces = callable(getattr(policy, "traces", None))
    mass, length = np.zeros((B, T)), np.zeros((B, T))
    traces: dict[str, np.ndarray] | None = None
    edges = np.zeros((H, B, N), np.int64)
    rec = np.zeros(B, np.int64)    # next record slot of each tunnel
    hour = np.zeros(B, np.int64)   # next hour slot
    go = np.full((B, N), Action.GO, np.int64)
    log: list[tuple[np.ndarray, ...]] | None = [] if log_decisions else None
    while True:
        due = (rec < T) & (state.tick == record_ticks[np.minimum(rec, T - 1)])
        if due.any():
            b = np.flatnonzero(due)
            mass[b, rec[b]] = state.mass[b]
            length[b, rec[b]] = state.length[b]
            if has_traces:
                now = policy.traces(pstate)  # type: ignore[attr-defined]
                if traces is None:
                    traces = {name: np.zeros((B, T, N)) for name in now}
                for name, value in now.items():
                    traces[name][b, rec[b]] = value[b]
            rec[b] += 1
        due = (hour < H) & (state.tick == hour_ticks[np.minimum(hour, H - 1)])
        if due.any():
            b = np.flatnonzero(due)
            edges[hour[b], b] = state.trips[b]
            hour[b] += 1
        live = state.tick < n_ticks
        if not live.any():
            break
        if progress is not None:
            progress(float(state.tick.min()) / n_ticks)
        pending = (state.decision != Decision.NONE) & live[:, None]
        actions = go
        if pending.any():
            obs, mask = core.observe(params, state)
            actions, pstate = policy.act(obs, mask, pstate)
            actions = core.check_actions(actions, (B, N))
            if log is not None:
                b, i = np.nonzero(pending)
                log.append((state.decision[b, i], actions[b, i], state.length[b], state.length_meas[b, i],
                            state.t[b], b, i))
        until = np.minimum(record_ticks[np.minimum(rec, T - 1)], hour_ticks[np.minimum(hour, H - 1)])
        if each_tick is not None:
            until = state.tick
        core.step_until_decision(params, state, actions, active=live, until=np.maximum(until, state.tick + 1))
        if each_tick is not None:
            each_tick(state)
    decisions = None
    if log is not None:
        cols = [np.concatenate([entry[j] for entry in log]) if log else np.zeros(0)
                for j in range(len(DECISION_LOG_FIELDS))]
        decisions = _sorted_log(*cols)
    return {"mass": mass, "length": length, "traces": traces, "trips_at_edges": edges,
            "decisions": decisions}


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
        decisions = _sorted_log(*(np.concatenate([c["decisions"][name] for c in chunks])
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
