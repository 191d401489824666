"""One evaluation loop for every controller: K trials of any :class:`~tunnel_marl.policies.Policy`.

:func:`evaluate` drives :mod:`tunnel_marl.core` directly, tick by tick, on batches of
independent tunnels and returns an :class:`EvalResult` of per-trial arrays (K trials,
N robots, T record times, H hours). Contract:

* Randomness: ``np.random.SeedSequence(seed)`` spawns one child per chunk of at most
  ``batch_size`` trials; each child spawns the core's generator (one
  :func:`core.draw_random` block per tick) and the policy's seed. Same ``seed`` and
  ``batch_size`` give identical results; changing ``batch_size`` regroups the trials
  and so changes the draws.
* The policy is called on every tick where at least one robot of the chunk has a
  decision pending; on other ticks every action is ``Action.GO`` (ignored by the
  core) and the call is skipped, which the policy contract allows.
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
  (:data:`DECISION_LOG_FIELDS`): ``kind`` (:class:`~tunnel_marl.spaces.Decision`),
  ``action`` (:class:`~tunnel_marl.spaces.Action`), ``length`` (true tunnel length of
  that tunnel, BL), ``time`` (s, at the start of the tick), ``trial`` and ``robot``.
  Entries are ordered by chunk, then tick, then trial and robot. Counts match the core's
  counters: per trial and robot, contact entries = ``contact_decisions`` and contact
  YIELDs = ``give_ups``; entry YIELDs = ``rests`` plus 1 for a robot still resting at the
  end, entry GOs = ``trips`` plus 1 for a robot still waiting at the entrance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import core
from .limits import MAX_TUNNELS, check_count, check_evaluation, check_seed
from .metrics import gini, mean_ci95
from .params import TunnelParams
from .policies import Policy, make_policy
from .spaces import Action, Decision, Mode

__all__ = ["evaluate", "EvalResult", "ON_TRIP_MODES", "unsuccessful_trips", "SECONDS_PER_HOUR",
           "DECISION_LOG_FIELDS"]

SECONDS_PER_HOUR = 3600.0

ON_TRIP_MODES: tuple[Mode, ...] = (Mode.GOING_IN, Mode.DIGGING, Mode.EXIT_FACE, Mode.GOING_OUT,
                                   Mode.DUMPING)
"""Modes of a robot whose current trip is counted in ``trips`` but has not ended."""

DECISION_LOG_FIELDS: dict[str, type] = {"kind": np.int8, "action": np.int8, "length": np.float64,
                                        "time": np.float64, "trial": np.int64, "robot": np.int64}
"""Arrays of :attr:`EvalResult.decisions` (``evaluate(..., log_decisions=True)``) and their dtypes."""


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
            return {"mean": _num(m), "ci95": _num(h)}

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
            "mass_g": stat(self.mass_g),
            "tunnel_length_bl": stat(self.tunnel_length_bl),
            "trips_per_robot": stat(self.trips.mean(axis=1)),
            "successful_trips_per_robot": stat(self.successful_trips.mean(axis=1)),
            "unsuccessful_trips_per_robot": stat(self.unsuccessful_trips.mean(axis=1)),
            "rests_per_robot": stat(self.rests.mean(axis=1)),
            "give_ups_per_trial": stat(self.give_ups.sum(axis=1)),
            "drops_per_trial": stat(self.drops.sum(axis=1)),
            "contact_decisions_per_trial": stat(self.contact_decisions.sum(axis=1)),
            "fraction_outside": stat(self.fraction_outside.mean(axis=1)),
            "fraction_outside_robot_sd": stat(self.fraction_outside.std(axis=1)),
            "fraction_contact": stat(self.fraction_contact.mean(axis=1)),
            "fraction_contact_robot_sd": stat(self.fraction_contact.std(axis=1)),
            "gini_trips": stat(self.gini_trips),
            "hour_edges_s": self.hour_edges.tolist(),
            "gini_trips_per_hour": per_hour,
            "jam_count_per_trial": [_num(v) for v in self.jam_count.mean(axis=0)],
            "jam_time_per_trial_s": [_num(v) for v in self.jam_time.mean(axis=0)],
            "record_times_s": self.times.tolist(),
            "mass_mean_g": [_num(v) for v in self.mass.mean(axis=0)],
            "length_mean_bl": [_num(v) for v in self.length.mean(axis=0)],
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


def _num(v: float) -> float | None:
    """A float for JSON: NaN and infinities become None."""
    v = float(v)
    return v if math.isfinite(v) else None


# ---------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------
def evaluate(policy: Policy | str, params: TunnelParams, num_trials: int, seed: int,
             duration: float | None = None, record_every: float = 60.0,
             batch_size: int | None = None, progress: bool = False,
             log_decisions: bool = False) -> EvalResult:
    """Run ``policy`` on ``num_trials`` independent tunnels for ``duration`` s each.

    ``policy`` is a :class:`Policy` or a name for :func:`make_policy`. ``duration``
    defaults to ``params.trial_duration`` and must lie in (0, trial_duration].
    ``batch_size`` caps how many tunnels are stepped at once (default: all).
    ``log_decisions`` records every decision taken in :attr:`EvalResult.decisions`
    (see the module docstring); it changes no other result. Sizes and the memory the
    run needs are checked first (:func:`tunnel_marl.limits.check_evaluation`).
    """
    if isinstance(policy, str):
        policy = make_policy(policy)
    if not (hasattr(policy, "act") and hasattr(policy, "initial_state")):
        raise ValueError(f"policy must implement initial_state() and act(), got {policy!r}")
    seed = check_seed(seed)
    duration = float(params.trial_duration if duration is None else duration)
    if not (0.0 < duration <= params.trial_duration + 1e-9) or not math.isfinite(duration):
        raise ValueError(f"duration must be in (0, trial_duration={params.trial_duration:g}] s, "
                         f"got {duration:g}")
    record_every = float(record_every)
    if not (record_every > 0.0 and math.isfinite(record_every)):
        raise ValueError(f"record_every must be > 0 s, got {record_every:g}")
    K = check_evaluation(params.n_robots, num_trials, duration, record_every,
                         traces=callable(getattr(policy, "traces", None)))
    batch = K if batch_size is None else check_count("batch_size", batch_size, MAX_TUNNELS)
    batch = min(batch, K)

    n_ticks = int(math.ceil(duration / params.dt - 1e-9))
    record_ticks = _schedule(np.arange(0.0, duration, record_every), duration, params.dt, n_ticks)
    n_hours = int(math.ceil(duration / SECONDS_PER_HOUR - 1e-9))
    hour_ticks = _schedule(SECONDS_PER_HOUR * np.arange(n_hours), duration, params.dt, n_ticks)

    sizes = [min(batch, K - start) for start in range(0, K, batch)]
    children = np.random.SeedSequence(int(seed)).spawn(len(sizes))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_ticks * len(sizes), desc=f"evaluate {getattr(policy, 'name', 'policy')}",
                   unit="tick")
    try:
        chunks = [_run_chunk(policy, params, B, ss, n_ticks, record_ticks, hour_ticks, bar,
                             log_decisions=bool(log_decisions))
                  for B, ss in zip(sizes, children, strict=True)]
    finally:
        if bar is not None:
            bar.close()
    return _assemble(policy, params, int(seed), duration, batch, chunks, record_ticks, hour_ticks)


def _schedule(times: np.ndarray, duration: float, dt: float, n_ticks: int) -> np.ndarray:
    """Tick indices (ticks completed) at which to record: first tick at or after each time, plus the end."""
    ticks = np.ceil(np.asarray(times, np.float64) / dt - 1e-9).astype(np.int64)
    ticks = np.clip(ticks, 0, n_ticks)
    return np.unique(np.append(ticks, n_ticks))


def _run_chunk(policy: Policy, params: TunnelParams, B: int, ss: np.random.SeedSequence,
               n_ticks: int, record_ticks: np.ndarray, hour_ticks: np.ndarray,
               bar: Any, log_decisions: bool = False) -> dict[str, Any]:
    """Simulate B tunnels; returns the recorded arrays and the final core state."""
    N = params.n_robots
    env_ss, policy_ss = ss.spawn(2)
    rng = np.random.default_rng(env_ss)
    pstate = policy.initial_state(B, N, seed=int(policy_ss.generate_state(1)[0]))
    state = core.init_state(params, B)
    go = np.full((B, N), Action.GO, np.int64)
    has_traces = callable(getattr(policy, "traces", None))

    T = record_ticks.size
    times = np.zeros(T)
    mass = np.zeros((B, T))
    length = np.zeros((B, T))
    traces: dict[str, np.ndarray] | None = None
    trips_at_edges = np.zeros((hour_ticks.size, B, N), np.int64)
    record_slot = {int(k): j for j, k in enumerate(record_ticks)}
    hour_slot = {int(k): j for j, k in enumerate(hour_ticks)}
    log: list[tuple[np.ndarray, ...]] | None = [] if log_decisions else None

    for k in range(n_ticks + 1):
        if k in record_slot:
            j = record_slot[k]
            times[j] = float(state.t[0])
            mass[:, j] = state.mass
            length[:, j] = state.length
            if has_traces:
                now = policy.traces(pstate)  # type: ignore[attr-defined]
                if traces is None:
                    traces = {name: np.zeros((B, T, N)) for name in now}
                for name, value in now.items():
                    traces[name][:, j] = value
        if k in hour_slot:
            trips_at_edges[hour_slot[k]] = state.trips
        if k == n_ticks:
            break
        if (state.decision != Decision.NONE).any():
            obs, mask = core.observe(params, state)
            actions, pstate = policy.act(obs, mask, pstate)
            actions = core.check_actions(actions, (B, N))
            if log is not None:
                b, i = np.nonzero(state.decision != Decision.NONE)
                log.append((state.decision[b, i], actions[b, i], state.length[b], state.t[b], b, i))
        else:
            actions = go
        core.tick(params, state, actions, core.draw_random(rng, B, N))
        if bar is not None and (k + 1) % 200 == 0:
            bar.update(200)
    if bar is not None:
        bar.update(n_ticks % 200)
    decisions = None
    if log is not None:
        decisions = {name: (np.concatenate([entry[j] for entry in log]) if log else np.zeros(0)).astype(dtype)
                     for j, (name, dtype) in enumerate(DECISION_LOG_FIELDS.items())}
    return {"state": state, "times": times, "mass": mass, "length": length, "traces": traces,
            "trips_at_edges": trips_at_edges, "unsuccessful": unsuccessful_trips(state),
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
        offsets = np.cumsum([0] + [c["state"].mass.shape[0] for c in chunks[:-1]])
        decisions = {name: np.concatenate([c["decisions"][name] + (off if name == "trial" else 0)
                                           for c, off in zip(chunks, offsets, strict=True)]).astype(dtype)
                     for name, dtype in DECISION_LOG_FIELDS.items()}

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
        traces=traces, decisions=decisions,
    )
