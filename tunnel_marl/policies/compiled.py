"""Controllers inside the compiled core: the whole-trial loop and the rules it calls.

Contract
--------
* A compiled rule is a controller's decision function in numba, written in the controller's own
  module beside its Python ``act`` (:mod:`tunnel_marl.policies.fixed`,
  :mod:`tunnel_marl.policies.adaptive`), with the same arithmetic and the same random numbers,
  so that the two forms give the same actions. Its parameters are a ``namedtuple`` of its own
  class (numbers and arrays); the class names the rule. :func:`register_rule` files the rule's
  two functions under that class:

  - ``decide(rule, b, M, Q, S, act)``: write ``act`` (N,) int64, the actions of tunnel ``b``'s
    pending decisions (``Action.GO`` for robots without one); ``M`` is the model's parameter
    tuple (read, e.g. the trial's duration for the time a robot observes); ``Q`` is the controller's state
    (a tuple of ``(B, N)`` arrays, :meth:`tunnel_marl.policies.base.ScriptedState.arrays` for the
    scripted ones), ``S`` the core's state tuple (read only what the robot observes);
  - ``trace(rule, b, M, Q, traces, rec)``: write the rule's per-robot traces of tunnel ``b`` into
    ``traces[:, b, rec, :]`` (``traces`` is (n_traces, B, T, N) float64; nothing for a rule
    without traces).

  :class:`CompiledRule` is what ``policy.compiled_controller()`` returns: the parameters and
  the names of the traces.
* :func:`run_trials` runs whole trials (a slice of the tunnels of a state for ``n_ticks`` ticks;
  :func:`tunnel_marl.model.core.on_threads` gives the slices of a batch to threads) with the rule
  chosen by the class of ``rule``: numba compiles one loop per rule, on first use, with the rule's
  ``decide`` inlined: a trial is the model's gliding loop of ticks
  (:func:`tunnel_marl.model.kernel.tick_loop`) with the records, the decisions and their log
  inlined at its stops. Calling it again continues from the state's tick count, so a long run can
  be cut into slices with the same result.
* Adding a controller: its module (the Python ``act``, the ``namedtuple``, ``decide``,
  ``trace``, one :func:`register_rule` call) and one line in
  :mod:`tunnel_marl.policies.registry`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numba import njit
from numba.extending import overload

from ..model.jit_cache import ensure_fresh
from ..model.kernel import (
    D_NONE,
    F_DECISION,
    F_LENGTH,
    F_LENGTH_MEAS,
    F_MASS,
    F_MODE,
    F_T,
    F_TICK,
    F_TRIPS,
    kjit,
    kjit_inline,
    pending,
    scratch,
    tick_loop,
)

__all__ = ["CompiledRule", "new_traces", "register_rule", "rule_functions", "run_trials"]


@dataclass(frozen=True)
class CompiledRule:
    """A controller's compiled form: ``params`` (an instance of the ``namedtuple`` class the rule
    was registered under) and the names of the traces its ``trace`` writes, in order."""

    params: NamedTuple
    traces: tuple[str, ...] = ()


_RULES: dict[type, tuple[Callable[..., Any], Callable[..., Any]]] = {}


def register_rule(params_class: type, decide: Callable[..., Any], trace: Callable[..., Any]) -> None:
    """File ``decide`` and ``trace`` (numba functions, module docstring) as the rule of
    ``params_class`` (a ``namedtuple`` class); a class is registered once."""
    if params_class in _RULES and _RULES[params_class] != (decide, trace):
        raise ValueError(f"a compiled rule is already registered for {params_class.__name__}")
    _RULES[params_class] = (decide, trace)


def rule_functions(params: Any) -> tuple[Callable[..., Any], Callable[..., Any]]:
    """The (decide, trace) of the rule whose parameters are ``params``; ValueError if none."""
    try:
        return _RULES[type(params)]
    except KeyError:
        raise ValueError(f"no compiled rule is registered for {type(params).__name__}") from None


def _rule_of(rule: Any) -> tuple[Callable[..., Any], Callable[..., Any]] | None:
    """The registered functions of a numba ``namedtuple`` type (None: not a rule's parameters)."""
    return _RULES.get(getattr(rule, "instance_class", None))


def decide(rule, b, M, Q, S, act):  # noqa: ARG001 - the compiled versions are below
    """``act`` (N,) for tunnel ``b``'s pending decisions, by the rule of ``rule``'s class."""
    raise NotImplementedError("decide is called from compiled code only")


def trace(rule, b, M, Q, traces, rec):  # noqa: ARG001
    """The rule's traces of tunnel ``b`` into ``traces[:, b, rec]``."""
    raise NotImplementedError("trace is called from compiled code only")


def _dispatch(stub: Callable[..., Any], index: int) -> None:
    """Overload ``stub`` (``decide`` or ``trace``, called as ``stub(rule, b, M, Q, x, y)``) in compiled
    code by function ``index`` of the rule registered for ``rule``'s class, inlined."""

    @overload(stub, inline="always")
    def typer(rule, b, M, Q, x, y):
        found = _rule_of(rule)
        if found is None:
            return None
        fn = found[index]

        def impl(rule, b, M, Q, x, y):
            fn(rule, b, M, Q, x, y)
        return impl


_dispatch(decide, 0)
_dispatch(trace, 1)


@njit(cache=True, nogil=True)
def run_trials(M, S, rule, Q, n_ticks, record_ticks, hour_ticks, mass, length, traces,
               trips_at_edges, log_offsets, log_kind, log_action, log_length, log_meas, log_time, log_robot,
               counts, lo, hi):
    """Whole trials of a compiled rule, tunnels ``lo`` to ``hi - 1`` for ``n_ticks`` ticks from their
    tick count now (the GIL released: :func:`tunnel_marl.model.core.on_threads` gives the slices
    of a batch to threads).

    Records at the ticks ``record_ticks`` (T,) (ticks done in this call, before that tick's
    decisions): ``mass``, ``length`` (B, T) and the rule's traces ``traces`` (n_traces, B, T, N);
    ``trips_at_edges`` (H, B, N) at ``hour_ticks``. Decisions: ``counts`` (B,) receives each
    tunnel's number of decisions; with ``log_offsets`` (B,) of size > 0 the decisions of tunnel b
    are written from ``log_offsets[b]`` into the ``log_*`` arrays (``log_length``: the true
    length; ``log_meas``: the deciding robot's L').
    """
    N = S[F_MODE].shape[1]
    W, actions, at = scratch(N), np.zeros(N, np.int64), np.zeros(_AT_SIZE, np.int64)
    C = (rule, Q, n_ticks, record_ticks, hour_ticks, mass, length, traces, trips_at_edges, log_offsets,
         log_kind, log_action, log_length, log_meas, log_time, log_robot, at)
    for b in range(lo, hi):
        for i in range(N):   # the work arrays hold nothing of the previous trial
            actions[i] = 0
        at[_REC] = at[_HOUR] = at[_N_LOG] = 0
        at[_T0] = S[F_TICK][b]
        _trial(b, M, S, actions, -1, W, C)
        counts[b] = at[_N_LOG]


_AT_SIZE = 4
_REC, _HOUR, _N_LOG, _T0 = range(_AT_SIZE)
"""Slots of the trial's cursor ``at`` (int64): the next record, the next hour edge, the decisions
logged, the tick count at the start of the call."""


@kjit_inline
def _at_stop(b, M, S, actions, C):
    """The stop of :func:`run_trials`'s loop of ticks (:func:`tunnel_marl.model.kernel.tick_loop`),
    before its first tick and at each stop after: the records due now, then the rule's decisions
    into ``actions`` (logged); returns the tick to stop at next (the next record or hour edge, or
    the end), or -1 when the call's ticks are done."""
    (rule, Q, n_ticks, record_ticks, hour_ticks, mass, length, traces, trips_at_edges, log_offsets,
     log_kind, log_action, log_length, log_meas, log_time, log_robot, at) = C
    N = S[F_MODE].shape[1]
    rec, hour, t0 = at[_REC], at[_HOUR], at[_T0]
    k = S[F_TICK][b] - t0   # ticks done in this call
    if rec < record_ticks.size and k == record_ticks[rec]:
        mass[b, rec] = S[F_MASS][b]
        length[b, rec] = S[F_LENGTH][b]
        trace(rule, b, M, Q, traces, rec)
        rec += 1
        at[_REC] = rec
    if hour < hour_ticks.size and k == hour_ticks[hour]:
        for i in range(N):
            trips_at_edges[hour, b, i] = S[F_TRIPS][b, i]
        hour += 1
        at[_HOUR] = hour
    if k >= n_ticks:
        return -1
    if pending(b, S):
        decide(rule, b, M, Q, S, actions)
        for i in range(N):
            d = S[F_DECISION][b, i]
            if d != D_NONE:
                if log_offsets.size > 0:
                    row = log_offsets[b] + at[_N_LOG]
                    log_kind[row] = d
                    log_action[row] = actions[i]
                    log_length[row] = S[F_LENGTH][b]
                    log_meas[row] = S[F_LENGTH_MEAS][b, i]
                    log_time[row] = S[F_T][b]
                    log_robot[row] = i
                at[_N_LOG] += 1
    stop = n_ticks   # the next record or hour tick, or the end
    if rec < record_ticks.size:
        stop = min(stop, record_ticks[rec])
    if hour < hour_ticks.size:
        stop = min(stop, hour_ticks[hour])
    return t0 + stop


_trial = kjit(tick_loop("_trial", True, _at_stop, """Trial b of :func:`run_trials`: the gliding loop of
    ticks with :func:`_at_stop` inlined at its stops; ``C`` is the trial's context (the rule, its
    state and the call's output arrays, see ``run_trials``), ``limit`` is not read. numba compiles
    one per rule (class of ``rule``), with the rule's ``decide`` inlined."""))


def new_traces(rule: CompiledRule, B: int, T: int, N: int) -> np.ndarray:
    """A zeroed (n_traces, B, T, N) float64 array for :func:`run_trials`'s ``traces``."""
    return np.zeros((len(rule.traces), B, T, N))


ensure_fresh(run_trials)   # this module's cache holds code of other files too (model/jit_cache.py)
