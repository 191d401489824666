"""How a chunk of trials is simulated: the one runner behind every evaluation, local or on Ray.

:func:`run_chunk` simulates the trials ``trials`` of a seed with one policy and returns what
:func:`tunnel_marl.evaluation.evaluate.evaluate` assembles into an
:class:`~tunnel_marl.evaluation.evaluate.EvalResult`: the recorded arrays and the final state of
the core. :func:`evaluate` runs it in this process and :mod:`tunnel_marl.evaluation.ray_backend`
in Ray workers; neither of those modules is imported here. Contract:

* Randomness: trial k runs the model's stream of (``seed``, k) and the controller's
  stream of (``seed``, k) (:mod:`tunnel_marl.model.stream`; the two use different counters).
  So trial k's result is the same whatever chunk it is in and wherever the chunk runs.
* Controllers with a compiled form (``compiled_controller()`` and a state with ``arrays()``: the
  scripted ones and the network policies of :mod:`tunnel_marl.policies.mlp`) run whole trials in compiled code
  (:func:`tunnel_marl.policies.compiled.run_trials`, called by :func:`run_compiled`), a slice of
  ticks at a time: each call resumes the state where the last one stopped and takes about
  :data:`SLICE_SECONDS`, so Ctrl-C (``KeyboardInterrupt``, raised between calls) lands within
  about a second and the progress bar moves; the slices change no number (a trial's random
  numbers are keyed by its tick count, and a slice ends where a record tick would stop the
  loop anyway). ``compiled=False`` forces the Python loop (:func:`run_python`), which gives the
  same numbers. Any other policy (a torch network) runs in the Python loop: the policy is called
  whenever some robot of the chunk has a decision pending (it sees the whole batch; robots
  without a decision get ``Action.GO``, which the core ignores), and between decisions the
  core steps event-driven (:func:`core.step_until_decision`, stopping at the record times too).
* Recording: at the record ticks (:func:`schedule`: every ``record_every`` seconds from t = 0,
  plus the end of the trial): time, mass, true tunnel length and, when the policy has
  ``traces(state)``, its per-robot traces (the compiled rule's ``traces``, e.g. those of the Adaptive
  rule). The ``trips`` counter is snapshotted at every hour tick (each full hour and the end),
  so trips per hour are the differences of the snapshots.
* Unsuccessful trips (:func:`unsuccessful_trips`) are trips that have *ended* without pellets:
  ``trips - successful_trips - on_trip``, where ``on_trip`` is 1 for a robot whose
  current trip has been counted (it entered the tunnel) but has not ended yet: modes
  GOING_IN, DIGGING, EXIT_FACE, GOING_OUT, and DUMPING (see :data:`ON_TRIP_MODES`).
  A robot in ENTERING is waiting at the entrance and has not started a trip (a trip
  is counted at entry into the tunnel).
* Decision log (``log_decisions=True`` only; the results are the same either way): every
  decision taken, i.e. every robot with a decision pending on a tick where the policy was
  called (the core applies it on that tick), becomes one entry of flat arrays of equal length
  (:data:`DECISION_LOG_FIELDS`): ``kind`` (:class:`~tunnel_marl.model.spaces.Decision`),
  ``action`` (:class:`~tunnel_marl.model.spaces.Action`), ``length`` (true tunnel length of
  that tunnel, BL), ``length_measurement`` (the deciding robot's L', BL: its observation field
  ``length_measurement`` before the float32 rounding of the observation), ``time`` (s, at the
  start of the tick), ``trial`` and ``robot``. Entries are ordered by time, then trial, then
  robot (:func:`sorted_log`). Counts match the core's counters: per trial and robot, contact
  entries = ``contact_decisions`` and contact YIELDs = ``give_ups``; entry YIELDs = ``rests``
  plus 1 for a robot still resting at the end, entry GOs = ``trips`` plus 1 for a robot still
  waiting at the entrance.
* Per-tick recorder (``recorder=``, a :data:`Recorder`): ``recorder(state, trials)`` is called
  after every tick with the core's state of the chunk (:class:`~tunnel_marl.model.core.TunnelState`,
  read it, never change it) and the trial index of each of its rows ((B,) int64). It runs the
  Python loop one tick at a time (scripted controllers too); the results are the same as
  without it.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from ..model import core
from ..model.params import TunnelParams
from ..model.spaces import Action, Decision, Mode
from ..policies import Policy, compiled

__all__ = ["DECISION_LOG_FIELDS", "FIRST_SLICE", "ON_TRIP_MODES", "Progress", "Recorder", "SLICE_SECONDS",
           "SLICE_TICKS", "initial_policy_state", "record_times", "run_chunk",
           "run_compiled", "run_python", "schedule", "slices", "sorted_log", "unsuccessful_trips"]


ON_TRIP_MODES: tuple[Mode, ...] = (Mode.GOING_IN, Mode.DIGGING, Mode.EXIT_FACE, Mode.GOING_OUT,
                                   Mode.DUMPING)
"""Modes of a robot whose current trip is counted in ``trips`` but has not ended."""

DECISION_LOG_FIELDS: dict[str, type] = {"kind": np.int8, "action": np.int8, "length": np.float64,
                                        "length_measurement": np.float64, "time": np.float64,
                                        "trial": np.int64, "robot": np.int64}
"""Arrays of the decision log (module docstring) and their dtypes: the keys of
:attr:`tunnel_marl.evaluation.evaluate.EvalResult.decisions`."""


Recorder = Callable[[core.TunnelState, np.ndarray], None]
"""``recorder(state, trials)``, called after every tick (module docstring)."""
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


def schedule(times: np.ndarray, duration: float, dt: float, n_ticks: int) -> np.ndarray:
    """Tick indices (ticks completed) at which to record: first tick at or after each time, plus the end."""
    ticks = np.ceil(np.asarray(times, np.float64) / dt - 1e-9).astype(np.int64)
    ticks = np.clip(ticks, 0, n_ticks)
    return np.unique(np.append(ticks, n_ticks))


def run_chunk(policy: Policy, params: TunnelParams, seed: int, trials: np.ndarray, n_ticks: int,
              record_ticks: np.ndarray, hour_ticks: np.ndarray, log_decisions: bool = False,
              compiled: bool = True, recorder: Recorder | None = None,
              progress: Progress | None = None) -> dict[str, Any]:
    """Simulate the trials ``trials`` (B,) of ``seed``; returns the recorded arrays and the final state.
    ``progress(done)`` is called as the work goes on."""
    B, N = trials.size, params.n_robots
    state = core.init_state(params, B, seed, trials)
    pstate = initial_policy_state(policy, B, N, seed, trials)
    has_rule = callable(getattr(policy, "compiled_controller", None)) and \
        callable(getattr(pstate, "arrays", None))
    if compiled and has_rule:
        out = run_compiled(policy, params, state, pstate, n_ticks, record_ticks, hour_ticks, log_decisions,
                            progress)
    else:
        each_tick = None if recorder is None else (lambda s: recorder(s, trials))
        out = run_python(policy, params, state, pstate, n_ticks, record_ticks, hour_ticks, log_decisions,
                          each_tick, progress)
    if out["decisions"] is not None:
        out["decisions"]["trial"] = trials[out["decisions"]["trial"]]
    out.update(state=state, times=record_times(params, record_ticks), unsuccessful=unsuccessful_trips(state))
    return out


def initial_policy_state(policy: Policy, B: int, N: int, seed: int, trials: np.ndarray) -> Any:
    """``policy.initial_state`` with the trial indices, or without them for a policy whose
    ``initial_state`` does not take ``trials`` (written before the per-trial streams)."""
    try:
        takes_trials = "trials" in inspect.signature(policy.initial_state).parameters
    except (TypeError, ValueError):
        takes_trials = False
    if takes_trials:
        return policy.initial_state(B, N, seed=seed, trials=trials)
    return policy.initial_state(B, N, seed=seed)


def record_times(params: TunnelParams, record_ticks: np.ndarray) -> np.ndarray:
    """(T,) s, the clock at each record tick (the core's t: dt added once per tick)."""
    t = np.zeros(int(record_ticks[-1]) + 1)
    t[1:] = params.dt
    return np.cumsum(t)[record_ticks]


def sorted_log(kind, action, length, length_measurement, time, trial, robot) -> dict[str, np.ndarray]:
    """The decision log as arrays of :data:`DECISION_LOG_FIELDS`, ordered by time, trial, robot."""
    cols = (kind, action, length, length_measurement, time, trial, robot)
    order = np.lexsort((robot, trial, time))
    return {name: np.asarray(col)[order].astype(dtype)
            for (name, dtype), col in zip(DECISION_LOG_FIELDS.items(), cols, strict=True)}


def run_compiled(policy: Policy, params: TunnelParams, state: core.TunnelState, pstate: Any,
                 n_ticks: int, record_ticks: np.ndarray, hour_ticks: np.ndarray,
                 log_decisions: bool, progress: Progress | None = None) -> dict[str, Any]:
    """Whole trials of a controller with a compiled form in compiled code, in slices of ticks
    (:func:`slices`), each
    call resuming the state of the last (two passes with the decision log: one counts each trial's
    decisions, the second, from the same start, writes them)."""
    B, N = state.num_envs, state.n_robots
    rule = policy.compiled_controller()  # type: ignore[attr-defined]
    T, H = record_ticks.size, hour_ticks.size
    record_ticks, hour_ticks = np.asarray(record_ticks, np.int64), np.asarray(hour_ticks, np.int64)
    start, pstart = (state.copy(), pstate.copy()) if log_decisions else (None, None)
    M = core.model_arrays(params)
    passes = 2 if log_decisions else 1

    def run(s: core.TunnelState, q: Any, log_at: np.ndarray, logs: tuple, pass_: int) -> tuple:
        """One pass; ``log_at`` (B,): where each trial's next decision is written (empty: none)."""
        mass, length = np.zeros((B, T)), np.zeros((B, T))
        traces = compiled.new_traces(rule, B, T, N)
        edges = np.zeros((H, B, N), np.int64)
        counts = np.zeros(B, np.int64)
        S, Q = s.arrays(), q.arrays()
        for a, b in slices(n_ticks, B * N):
            # the record and hour ticks of [a, b) (and the end, in the last slice), from a
            r0, r1 = np.searchsorted(record_ticks, a), T if b == n_ticks else np.searchsorted(record_ticks, b)
            h0, h1 = np.searchsorted(hour_ticks, a), H if b == n_ticks else np.searchsorted(hour_ticks, b)
            m, ln = np.zeros((B, r1 - r0)), np.zeros((B, r1 - r0))
            tr = compiled.new_traces(rule, B, r1 - r0, N)
            e = np.zeros((h1 - h0, B, N), np.int64)
            c = np.zeros(B, np.int64)
            core.on_threads(compiled.run_trials, B, M, S, rule.params, Q, int(b - a),
                            record_ticks[r0:r1] - a, hour_ticks[h0:h1] - a, m, ln, tr, e, log_at, *logs, c)
            mass[:, r0:r1], length[:, r0:r1], edges[h0:h1] = m, ln, e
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
        decisions = sorted_log(logs[0], logs[1], logs[2], logs[3], logs[4], trial, logs[5])
    trace_dict = None
    if rule.traces:
        trace_dict = {name: traces[j] for j, name in enumerate(rule.traces)}
    return {"mass": mass, "length": length, "traces": trace_dict, "trips_at_edges": edges,
            "decisions": decisions}


def slices(n_ticks: int, robots: int) -> Iterator[tuple[int, int]]:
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


def run_python(policy: Policy, params: TunnelParams, state: core.TunnelState, pstate: Any,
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
        decisions = sorted_log(*cols)
    return {"mass": mass, "length": length, "traces": traces, "trips_at_edges": edges,
            "decisions": decisions}


