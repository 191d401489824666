"""The paper's Adaptive rule (Eqs. 1-4, Algorithm 1), in both forms: Python ``act`` and compiled.

Contract
--------
* :class:`Adaptive` is the batched Python form over observations (:mod:`tunnel_marl.policies.base`):
  each robot keeps L (its filtered length estimate), P_e and P_r in a
  :class:`~tunnel_marl.policies.base.ScriptedState` and learns once per completed cycle, at its
  next entry decision (:meth:`Adaptive._learn`).
* :func:`learn` and :func:`decide` are the compiled form (rule :class:`AdaptiveRule`), called
  inside the compiled trial loop (:mod:`tunnel_marl.policies.compiled`). They read only what the
  robot observes (its counters, ``measured_this_trip``, ``length_measurement`` rounded to
  float32 as in the observation, ``last_outcome``) and do the same arithmetic in the same order
  as the Python form, so the two give the same actions and traces, bit for bit.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..model.jit_cache import ensure_fresh
from ..model.kernel import (
    D_ENTER,
    D_NONE,
    F_DECISION,
    F_LENGTH_MEAS,
    F_MEASURED,
    F_OUTCOME,
    F_RESTS,
    F_TRIPS,
    GO,
    O_SUCCESS,
    kjit_inline,
)
from ..model.limits import check_real
from .base import (
    Q_LENGTH,
    Q_P_ENTER,
    Q_P_REVERSE,
    Q_RESTS_SEEN,
    Q_TRIPS_SEEN,
    Q_UPDATES,
    ScriptedState,
    check_obs,
    choose,
    contact_pending,
    count,
    draw,
    entry_pending,
    last_success,
    scalar,
    scripted_state,
)
from .compiled import CompiledRule, register_rule
from .fixed import draw_and_choose

__all__ = ["Adaptive", "AdaptiveRule", "DEFAULT_XI", "TRACE_NAMES"]

TRACE_NAMES: tuple[str, ...] = ("length_estimate", "p_reverse", "p_enter")
"""The per-robot traces of the rule (:meth:`Adaptive.traces`, the compiled :func:`trace`), in order."""
_TRACE_FIELDS = ("length", "p_reverse", "p_enter")
DEFAULT_XI = 0.001
"""The Adaptive rule's default xi, the P_e a rest adds (:class:`Adaptive`'s docstring says why)."""
"""The :class:`~tunnel_marl.policies.base.ScriptedState` field of each trace (the compiled
:func:`trace` writes the same three, in this order)."""


class AdaptiveRule(NamedTuple):
    """Parameters of the compiled adaptive rule (the :class:`Adaptive` arguments of the same names)."""

    alpha: float
    gamma: float
    eta: float
    xi: float
    L0: float
    pe_floor: float


@kjit_inline
def learn(rule, b, i, Q, S):
    """The adaptive rule's update at robot i's entry decision (Eqs. 3, 4, 2, 1; Algorithm 1), with
    the arithmetic of :meth:`Adaptive._learn`."""
    trips, rests = S[F_TRIPS][b, i], S[F_RESTS][b, i]
    trips_seen, rests_seen = Q[Q_TRIPS_SEEN], Q[Q_RESTS_SEEN]
    new_trip = trips > trips_seen[b, i]
    new_rest = rests > rests_seen[b, i]
    pe = Q[Q_P_ENTER][b, i]
    if new_trip:
        L = Q[Q_LENGTH][b, i]
        if S[F_MEASURED][b, i]:
            l_meas = np.float64(np.float32(S[F_LENGTH_MEAS][b, i]))
            L = L + rule.gamma * (l_meas - L)                           # Eq. 3
            Q[Q_LENGTH][b, i] = L
        dl = max(L - rule.L0, 0.0)                                      # Eq. 4
        sign = 1.0 if S[F_OUTCOME][b, i] == O_SUCCESS else -1.0
        r = dl / (rule.L0 + dl)
        pe = pe + sign * rule.eta * (r * r)                             # Eq. 2
        Q[Q_P_REVERSE][b, i] = rule.alpha * np.sqrt(rule.L0 / (rule.L0 + dl))   # Eq. 1
    if new_rest:
        pe = pe + rule.xi * (rests - rests_seen[b, i])                  # Eq. 2, third case
    if new_trip or new_rest:
        Q[Q_P_ENTER][b, i] = min(max(pe, rule.pe_floor), 1.0)
    Q[Q_UPDATES][b, i] += np.int64(new_trip) + np.int64(new_rest)
    trips_seen[b, i] = max(trips, trips_seen[b, i])
    rests_seen[b, i] = max(rests, rests_seen[b, i])


@kjit_inline
def decide(rule, b, M, Q, S, act):
    """The adaptive rule's actions ``act`` (N,) for tunnel b: learn at an entry decision, then
    enter iff u < P_e, give up iff u < P_r (GO where no decision is pending)."""
    decision = S[F_DECISION]
    for i in range(decision.shape[1]):
        d = decision[b, i]
        if d == D_NONE:
            act[i] = GO
            continue
        if d == D_ENTER:
            learn(rule, b, i, Q, S)
        act[i] = draw_and_choose(b, i, d, Q[Q_P_ENTER][b, i], Q[Q_P_REVERSE][b, i], Q)


@kjit_inline
def trace(rule, b, M, Q, traces, rec):
    """The traces of tunnel b at record ``rec``: L, P_r and P_e of each robot (:data:`TRACE_NAMES`)."""
    for i in range(traces.shape[3]):
        traces[0, b, rec, i] = Q[Q_LENGTH][b, i]
        traces[1, b, rec, i] = Q[Q_P_REVERSE][b, i]
        traces[2, b, rec, i] = Q[Q_P_ENTER][b, i]


register_rule(AdaptiveRule, decide, trace)


class Adaptive:
    """The Adaptive protocol: paper Eqs. 1-4 and Algorithm 1, one copy per robot.

    Per robot: L (tunnel length estimate, starts at L0), P_e (starts at ``pe_init``),
    P_r (starts at alpha). Learning happens once per completed cycle, applied lazily at
    the robot's next entry decision, when the observation's ``trips`` or ``rests``
    counter differs from the value stored at the previous update:

    * last cycle was a trip: if ``measured_this_trip`` is 1 (pellets were grabbed),
      L <- L + gamma (L' - L) with L' = ``length_measurement`` (Eq. 3) and
      dL = L - L0 (Eq. 4); then P_e <- P_e +/- eta dPe(dL) with
      dPe = (dL / (L0 + dL))^2, + for a successful trip (``last_outcome`` says pellets
      reached home), - otherwise (Eq. 2); then P_r <- alpha sqrt(L0 / (L0 + dL)) (Eq. 1).
    * last cycle was a rest: P_e <- P_e + xi (Eq. 2, third case).

    This is Algorithm 1: there L changes at the grab and P_e, P_r at the end of the
    trip, but a loaded robot never gives up and the robot takes no decision in between,
    so applying all three at the next entry decision changes no action. Then the entry
    is sampled with P_e and, on a contact decision, the robot gives up with P_r.

    Two guards keep the rule well defined on noisy odometry, both documented choices:
    P_e is clipped to [``pe_floor``, 1] (it must stay a probability; the floor, by
    default ``max(xi, 0.01)``, keeps it off zero so a rester always comes back), and
    dL is taken as max(L - L0, 0) in Eqs. 1-2 (the tunnel never gets shorter than L0;
    an estimate below L0 would otherwise give P_r > alpha and a spurious large dPe).
    The raw estimate L is kept and reported by :meth:`traces`.

    Defaults for eta and xi (the paper does not give them): ``eta = 1.0`` and ``xi = 0.001``.
    eta was chosen by the calibration of tunnel_marl_v3 (``experiments/calibrate.py``, which
    searched eta in [0.05, 1] and xi in [0.005, 0.2] together with the model's free parameters;
    results in ``docs/calibration/``): the defaults of tunnel_marl_v4 are its candidate 7730,
    whose eta is 0.9995, rounded. The calibration put xi at the lower edge of its range,
    0.005, where no finalist held finding 6 (the Adaptive Gini of about 0.3 in the last hour):
    xi was then scanned below the range at the calibrated model (0.005 to 0, 200 trials on seeds
    0, 100 and 123). Of the values that hold findings 1, 2, 3, 6 and 8 on all three seeds (0.002,
    0.0015 and 0.001), 0.001 gives the Gini nearest the paper's 0.3; it was validated on seeds
    200, 300 and 400, and the finalists were validated again with it (docs/model.md). Their roles:

    * eta sets how fast an unsuccessful robot retreats to rest in a long tunnel, where
      dPe -> 1 (dPe = 0.25 at 2 BL, 0.64 at 5 BL, 0.81 at 10 BL). With 1.0 one failed trip
      (a give-up) in a 5 BL tunnel costs 0.64 of P_e, so a robot that keeps meeting the others
      soon rests most of the time, while in a 2 BL tunnel a failure costs 0.25 and the workload
      stays nearly equal, as the paper wants (§2.3).
    * xi is how fast a rester returns: each 60 s rest adds xi, so from the floor (0.01) a
      sidelined robot tries again after about 31 rests (31 min) on average (16 with xi = 0.005):
      it keeps exploring (the paper's purpose for xi, and its estimate of the length stays
      fresh) without undoing eta's retreat, and the robots that eta sidelined stay sidelined
      long enough for the workload to become unequal (finding 6).

    The sensitivity of the findings to eta, xi and alpha is measured by
    ``experiments/sensitivity.py`` (in the ``tunnel-marl reproduce`` report).
    """

    name = "adaptive"

    def __init__(self, alpha: float = 0.6, gamma: float = 0.9, eta: float = 1.0, xi: float = DEFAULT_XI,
                 L0: float = 1.0, pe_init: float = 1.0, pe_floor: float | None = None) -> None:
        self.alpha = check_real("alpha", alpha, 0.0, 1.0)
        self.gamma = check_real("gamma", gamma, 0.0, 1.0, low_open=True)
        self.eta = check_real("eta", eta, 0.0, 1.0)
        self.xi = check_real("xi", xi, 0.0, 1.0)
        self.L0 = check_real("L0", L0, 0.0, math.inf, low_open=True)
        floor = max(self.xi, 0.01) if pe_floor is None else pe_floor
        self.pe_floor = check_real("pe_floor", floor, 0.0, 1.0, low_open=True)
        self.pe_init = check_real("pe_init", pe_init, 0.0, 1.0)
        if self.pe_init < self.pe_floor:
            raise ValueError(f"pe_init ({self.pe_init}) must be >= pe_floor ({self.pe_floor})")

    # -- equations -------------------------------------------------------
    def delta_length(self, length: np.ndarray) -> np.ndarray:
        """Eq. 4, dL = L - L0, floored at 0 (the tunnel never shrinks below L0)."""
        return np.maximum(np.asarray(length, np.float64) - self.L0, 0.0)

    def reversal_probability(self, delta_l: np.ndarray) -> np.ndarray:
        """Eq. 1, P_r = alpha sqrt(L0 / (L0 + dL))."""
        return self.alpha * np.sqrt(self.L0 / (self.L0 + delta_l))

    def entrance_update(self, delta_l: np.ndarray) -> np.ndarray:
        """dPe(dL) = (dL / (L0 + dL))^2, the update value of Eq. 2 (squared as r * r)."""
        r = delta_l / (self.L0 + delta_l)
        return r * r

    # -- policy API ------------------------------------------------------
    def initial_state(self, num_envs: int, n_robots: int, seed: int | None = None,
                      trials: np.ndarray | None = None) -> ScriptedState:
        # Alg. 1: P_r(1) = alpha
        p_reverse = self.reversal_probability(self.delta_length(np.float64(self.L0)))
        return scripted_state(num_envs, n_robots, seed, trials, self.L0,
                              self.pe_init, p_reverse)                         # Alg. 1: P_e(1)

    def act(self, obs: np.ndarray, action_mask: np.ndarray,
            state: ScriptedState) -> tuple[np.ndarray, ScriptedState]:
        obs = check_obs(obs, action_mask, state.shape)
        self._learn(obs, state)
        u = draw(state, entry_pending(obs) | contact_pending(obs))
        return choose(u, state.p_enter, u, state.p_reverse, obs), state

    def compiled_controller(self) -> CompiledRule:
        """The compiled form: :class:`AdaptiveRule` of these parameters, with the traces of
        :meth:`traces`."""
        rule = AdaptiveRule(self.alpha, self.gamma, self.eta, self.xi, self.L0, self.pe_floor)
        return CompiledRule(rule, TRACE_NAMES)

    def _learn(self, obs: np.ndarray, s: ScriptedState) -> None:
        """Apply the updates of the cycle that ended, where an entry decision is pending."""
        at_home = entry_pending(obs)
        if not at_home.any():
            return
        trips, rests = count(obs, "trips"), count(obs, "rests")
        new_trips = at_home & (trips > s.trips_seen)
        new_rests = at_home & (rests > s.rests_seen)

        # Trip cycle: Eq. 3 (if pellets were grabbed), Eq. 4, Eq. 2, Eq. 1.
        measured = new_trips & (scalar(obs, "measured_this_trip") > 0.5)
        l_meas = scalar(obs, "length_measurement").astype(np.float64)
        s.length = np.where(measured, s.length + self.gamma * (l_meas - s.length), s.length)  # Eq. 3
        delta_l = self.delta_length(s.length)                                                # Eq. 4
        sign = np.where(last_success(obs), 1.0, -1.0)
        pe = s.p_enter + np.where(new_trips, sign * self.eta * self.entrance_update(delta_l), 0.0)  # Eq. 2
        s.p_reverse = np.where(new_trips, self.reversal_probability(delta_l), s.p_reverse)    # Eq. 1

        # Rest cycle: Eq. 2, third case (one xi per completed rest).
        pe = pe + np.where(new_rests, self.xi * (rests - s.rests_seen), 0.0)
        s.p_enter = np.where(new_trips | new_rests, np.clip(pe, self.pe_floor, 1.0), s.p_enter)

        s.updates += new_trips.astype(np.int64) + new_rests.astype(np.int64)
        s.trips_seen = np.where(at_home, np.maximum(trips, s.trips_seen), s.trips_seen)
        s.rests_seen = np.where(at_home, np.maximum(rests, s.rests_seen), s.rests_seen)

    def traces(self, state: ScriptedState) -> dict[str, np.ndarray]:
        """Current per-robot values for Fig. 5, each ``(B, N)`` float64 (copies).

        ``length_estimate`` is L (BL), ``p_reverse`` is P_r, ``p_enter`` is P_e. They
        change when the robot is next at home after a cycle (lazy update), so they lag
        the grab by the trip back.
        """
        return {name: getattr(state, field).copy() for name, field in zip(TRACE_NAMES, _TRACE_FIELDS,
                                                                         strict=True)}

    def __repr__(self) -> str:
        return (f"Adaptive(alpha={self.alpha}, gamma={self.gamma}, eta={self.eta}, xi={self.xi}, "
                f"L0={self.L0}, pe_init={self.pe_init}, pe_floor={self.pe_floor})")


ensure_fresh(decide)   # this module's cache holds code of other files too (model/jit_cache.py)
