"""The paper's controllers as batched policies over local observations.

Contract
--------
Every controller, scripted or learned, implements :class:`Policy`::

    state = policy.initial_state(num_envs, n_robots, seed, trials=None)
    actions, state = policy.act(obs, action_mask, state)

* ``obs`` is ``(B, N, OBS_DIM)`` float32 laid out by :data:`tunnel_marl.model.spaces.OBS`
  and ``action_mask`` is ``(B, N, 2)`` int8, both from :func:`tunnel_marl.model.core.observe`.
  A policy reads these arrays only, never the simulator's state: everything a rule
  needs must be in the observation.
* ``actions`` is ``(B, N)`` int64 of :class:`~tunnel_marl.model.spaces.Action` values. Only
  robots with a decision pending (obs field ``decision``) are acted for; every other
  robot gets ``Action.GO`` (the core ignores it).
* Randomness (scripted controllers): a counter-based stream per trial. Row b of the
  batch plays trial ``trials[b]`` (default ``b``) of ``seed``; its key is
  :func:`tunnel_marl.model.stream.stream_key` ``(seed, trial)``, and robot i's n-th decision
  uses the number ``uniform(key, n, i, POLICY_USE)`` (:mod:`tunnel_marl.model.stream`). Only
  robots with a decision pending draw, one number per decision, so a robot's action
  depends neither on which other robots are deciding nor on the batch it runs in.
  Convention (Algorithm 1): enter iff ``u < P_e``; give up iff ``u < P_r``.
  ``initial_state`` takes ``trials=`` ((B,) int, the trial index of each row); a learned
  policy may ignore it.
* Compiled path: the scripted controllers also offer ``compiled_controller()``, the
  kind and parameters of the same rule compiled in :func:`tunnel_marl.model.kernel.decide_row`,
  which :func:`tunnel_marl.evaluation.evaluate.evaluate` uses to run whole trials in compiled code.
  Both work on the same state (:class:`ScriptedState`) and give the same actions.
* ``act`` may update the state arrays in place; always use the returned state.
* A caller may skip ``act`` on ticks where no robot of the batch has a decision
  pending. The adaptive rule is written to stay exact under such skipping (its
  updates are applied lazily from the counters in the observation).

Controllers: :class:`Active`, :class:`Reversal`, :class:`Adaptive` (paper Eqs. 1-4,
Algorithm 1), :class:`Lorenz` (fixed unequal entrance probabilities, the protocol of
Aguilar et al. 2018) and :class:`RandomPolicy`. :func:`make_policy` builds one by name.
"""

from __future__ import annotations

import inspect
import math
import secrets
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..model.spaces import OBS, OBS_DIM, Action
from ..model.stream import POLICY_USE, keys_for, uniforms

__all__ = [
    "Policy", "Active", "Reversal", "Adaptive", "Lorenz", "RandomPolicy",
    "ScriptedState", "AdaptiveState", "ControllerKind", "make_policy", "POLICY_NAMES",
    "entry_pending", "contact_pending",
]


@runtime_checkable
class Policy(Protocol):
    """A batched controller: one call decides for B tunnels x N robots."""

    name: str

    def initial_state(self, num_envs: int, n_robots: int, seed: int | None = None,
                      trials: np.ndarray | None = None) -> Any:
        """Fresh per-robot state for ``num_envs`` tunnels of ``n_robots`` robots; row b plays
        trial ``trials[b]`` (default b) of ``seed``."""
        ...

    def act(self, obs: np.ndarray, action_mask: np.ndarray, state: Any) -> tuple[np.ndarray, Any]:
        """Actions ``(B, N)`` int64 for observations ``(B, N, OBS_DIM)`` and the new state."""
        ...


# ---------------------------------------------------------------------------
# observation helpers (named slices only)
# ---------------------------------------------------------------------------
def _scalar(obs: np.ndarray, name: str) -> np.ndarray:
    """A width-1 observation field as ``(B, N)``."""
    return obs[..., OBS[name]][..., 0]


def _count(obs: np.ndarray, name: str) -> np.ndarray:
    """An integer counter field as ``(B, N)`` int64."""
    return np.rint(_scalar(obs, name)).astype(np.int64)


_DECISION = OBS["decision"]
_OUTCOME = OBS["last_outcome"]


def entry_pending(obs: np.ndarray) -> np.ndarray:
    """(B, N) bool: the robot is at home and must decide to enter or rest."""
    return obs[..., _DECISION][..., 0] > 0.5


def contact_pending(obs: np.ndarray) -> np.ndarray:
    """(B, N) bool: the robot just met another robot going in empty: continue or give up."""
    return obs[..., _DECISION][..., 1] > 0.5


def _last_success(obs: np.ndarray) -> np.ndarray:
    """(B, N) bool: the last completed cycle was a successful trip."""
    return obs[..., _OUTCOME][..., 0] > 0.5


def _check_obs(obs: np.ndarray, action_mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    obs = np.asarray(obs)
    if obs.ndim != 3 or obs.shape[2] != OBS_DIM:
        raise ValueError(f"obs must have shape (B, N, {OBS_DIM}), got {obs.shape}")
    if obs.shape[:2] != shape:
        raise ValueError(f"obs is for {obs.shape[:2]} (num_envs, n_robots) but the policy state "
                         f"was made for {shape}")
    mask = np.asarray(action_mask)
    if mask.shape != (*shape, 2):
        raise ValueError(f"action_mask must have shape {(*shape, 2)}, got {mask.shape}")
    return obs


def _check_prob(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    v = float(value)
    if not (0.0 <= v <= 1.0):
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
    return v


def _check_real(name: str, value: float, low: float, high: float, low_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if v > high or (v <= low if low_open else v < low):
        left = "(" if low_open else "["
        raise ValueError(f"{name} must be in {left}{low:g}, {high:g}], got {value!r}")
    return v


def _choose(entry_u: np.ndarray, p_enter: np.ndarray | float, contact_u: np.ndarray,
            p_reverse: np.ndarray | float, obs: np.ndarray) -> np.ndarray:
    """Actions from one uniform block: enter iff u < P_e, give up iff u < P_r; GO elsewhere."""
    rest = entry_pending(obs) & ~(entry_u < p_enter)
    give_up = contact_pending(obs) & (contact_u < p_reverse)
    return np.where(rest | give_up, Action.YIELD, Action.GO).astype(np.int64)


# ---------------------------------------------------------------------------
# fixed-probability controllers
# ---------------------------------------------------------------------------
class ControllerKind(IntEnum):
    """Which compiled decision function runs a scripted controller (tunnel_marl.model.kernel)."""

    FIXED = 0      # constant P_e per robot and P_r
    ADAPTIVE = 1   # Eqs. 1-4, Algorithm 1


@dataclass
class ScriptedState:
    """State of a scripted controller, ``(B, N)`` arrays unless noted (also the compiled rule's)."""

    key: np.ndarray          # (B,) uint64, the controller's stream of each row (seed, trial)
    draws: np.ndarray        # int64, numbers drawn (decisions taken) per robot
    length: np.ndarray       # float64, BL, L(k): filtered estimate of the tunnel length (Eq. 3; adaptive)
    p_enter: np.ndarray      # float64, P_e(k) (Eq. 2; constant for the fixed controllers)
    p_reverse: np.ndarray    # float64, P_r(k) (Eq. 1; constant for the fixed controllers)
    trips_seen: np.ndarray   # int64, the ``trips`` counter at the last update (adaptive)
    rests_seen: np.ndarray   # int64, the ``rests`` counter at the last update (adaptive)
    updates: np.ndarray      # int64, number of completed cycles learned from (k - 1; adaptive)

    @property
    def shape(self) -> tuple[int, int]:
        return self.length.shape  # type: ignore[return-value]

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The fields in order, for the compiled rule (tunnel_marl.model.kernel ``Q_*``)."""
        return (self.key, self.draws, self.length, self.p_enter, self.p_reverse, self.trips_seen,
                self.rests_seen, self.updates)


AdaptiveState = ScriptedState
"""The adaptive rule's state is a :class:`ScriptedState`."""


def scripted_state(num_envs: int, n_robots: int, seed: int | None, trials: np.ndarray | None,
                   length: float, p_enter: np.ndarray | float, p_reverse: np.ndarray | float,
                   ) -> ScriptedState:
    """A fresh :class:`ScriptedState`; ``seed`` None draws a random 64-bit seed."""
    B, N = _check_shape(num_envs, n_robots)
    index = np.arange(B) if trials is None else np.asarray(trials, np.int64).reshape(-1)
    if index.shape != (B,):
        raise ValueError(f"trials must have one entry per tunnel ({B}), got shape {index.shape}")
    seed = secrets.randbits(64) if seed is None else seed
    full = lambda v: np.broadcast_to(np.asarray(v, np.float64), (B, N)).copy()  # noqa: E731
    zeros = lambda: np.zeros((B, N), np.int64)  # noqa: E731
    return ScriptedState(key=keys_for(seed, index), draws=zeros(), length=full(length),
                         p_enter=full(p_enter), p_reverse=full(p_reverse), trips_seen=zeros(),
                         rests_seen=zeros(), updates=zeros())


def _draw(state: ScriptedState, pending: np.ndarray) -> np.ndarray:
    """(B, N) uniforms: robot i of row b with a decision pending gets its next number
    (uniform(key[b], draws[b, i], i, POLICY_USE)) and counts it; 1.0 elsewhere (unused)."""
    u = np.ones(state.shape)
    b, i = np.nonzero(pending)
    if b.size:
        u[b, i] = uniforms(state.key[b], state.draws[b, i], i.astype(np.int64), POLICY_USE)
        state.draws[b, i] += 1
    return u


# ---------------------------------------------------------------------------
# fixed-probability controllers
# ---------------------------------------------------------------------------
class _FixedProbabilities:
    """Base of the controllers with constant P_e (per robot) and P_r."""

    name = "fixed"

    def __init__(self, p_enter: float, p_reverse: float) -> None:
        self.p_enter = _check_prob("p_enter", p_enter)
        self.p_reverse = _check_prob("p_reverse", p_reverse)

    def _entry_probs(self, n_robots: int) -> np.ndarray | float:
        return self.p_enter

    def initial_state(self, num_envs: int, n_robots: int, seed: int | None = None,
                      trials: np.ndarray | None = None) -> ScriptedState:
        shape = _check_shape(num_envs, n_robots)
        probs = self._entry_probs(shape[1])  # validates per-robot settings against N
        return scripted_state(num_envs, n_robots, seed, trials, 0.0, probs, self.p_reverse)

    def act(self, obs: np.ndarray, action_mask: np.ndarray,
            state: ScriptedState) -> tuple[np.ndarray, ScriptedState]:
        obs = _check_obs(obs, action_mask, state.shape)
        u = _draw(state, entry_pending(obs) | contact_pending(obs))
        return _choose(u, state.p_enter, u, state.p_reverse, obs), state

    def compiled_controller(self) -> tuple[int, np.ndarray]:
        """(kind, parameters) of the compiled rule: P_e and P_r live in the state."""
        return int(ControllerKind.FIXED), np.zeros(0)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(p_enter={self.p_enter}, p_reverse={self.p_reverse})"


def _check_shape(num_envs: int, n_robots: int) -> tuple[int, int]:
    B, N = int(num_envs), int(n_robots)
    if B < 1 or N < 1:
        raise ValueError(f"num_envs and n_robots must be >= 1, got {num_envs}, {n_robots}")
    return B, N


class Active(_FixedProbabilities):
    """Active protocol (paper §2.2): always enter (P_e = 1), never give up (P_r = 0)."""

    name = "active"

    def __init__(self) -> None:
        super().__init__(p_enter=1.0, p_reverse=0.0)

    def __repr__(self) -> str:
        return "Active()"


class Reversal(_FixedProbabilities):
    """Reversal protocol (paper §2.2, §3): always enter, give up on contact with P_r (0.8 in the paper)."""

    name = "reversal"

    def __init__(self, p_reverse: float = 0.8) -> None:
        super().__init__(p_enter=1.0, p_reverse=p_reverse)

    def __repr__(self) -> str:
        return f"Reversal(p_reverse={self.p_reverse})"


class RandomPolicy(_FixedProbabilities):
    """Coin flips at both decision points: enter with ``p_enter``, give up with ``p_reverse``."""

    name = "random"

    def __init__(self, p_enter: float = 0.5, p_reverse: float = 0.5) -> None:
        super().__init__(p_enter=p_enter, p_reverse=p_reverse)


class Lorenz(_FixedProbabilities):
    """Fixed unequal entrance probabilities per robot (Aguilar et al. 2018's protocol).

    ``probs`` gives P_e for each robot (length N, checked at :meth:`initial_state`);
    by default it is linearly spaced from 1 (robot 0, the most active) down to 1/N.
    Robots give up on contact with the fixed ``p_reverse`` (0 by default).
    """

    name = "lorenz"

    def __init__(self, probs: Any = None, p_reverse: float = 0.0) -> None:
        super().__init__(p_enter=1.0, p_reverse=p_reverse)
        if probs is None:
            self.probs: np.ndarray | None = None
        else:
            arr = np.asarray(probs, dtype=np.float64)
            if arr.ndim != 1 or arr.size == 0:
                raise ValueError(f"probs must be a non-empty 1-D sequence (one P_e per robot), got {probs!r}")
            if not np.all(np.isfinite(arr)) or arr.min() < 0.0 or arr.max() > 1.0:
                raise ValueError(f"probs must all be probabilities in [0, 1], got {probs!r}")
            self.probs = arr

    @staticmethod
    def default_probs(n_robots: int) -> np.ndarray:
        """(N,) linearly spaced from 1 down to 1/N."""
        return np.linspace(1.0, 1.0 / n_robots, n_robots)

    def _entry_probs(self, n_robots: int) -> np.ndarray:
        if self.probs is None:
            return self.default_probs(n_robots)
        if self.probs.size != n_robots:
            raise ValueError(f"Lorenz probs has {self.probs.size} entries but there are {n_robots} robots")
        return self.probs

    def __repr__(self) -> str:
        probs = None if self.probs is None else self.probs.tolist()
        return f"Lorenz(probs={probs}, p_reverse={self.p_reverse})"


# ---------------------------------------------------------------------------
# the adaptive rule
# ---------------------------------------------------------------------------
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

    Defaults for eta and xi (the paper does not give them): ``eta = 0.88`` and ``xi = 0.007``,
    chosen by the calibration (``experiments/calibrate.py``, which searched eta in
    [0.05, 1] and xi in [0.005, 0.2] together with the model's free parameters; results
    in ``docs/calibration/``). Their roles:

    * eta sets how fast an unsuccessful robot retreats to rest in a long tunnel, where
      dPe -> 1 (dPe = 0.44 at 3 BL, 0.64 at 5 BL, 0.81 at 10 BL). With 0.88 one failed trip
      (a give-up, or pellets lost in a collision) in a 5 BL tunnel costs 0.56 of P_e, so a
      robot that keeps meeting the others soon rests most of the time, while in a 2 BL
      tunnel a failure costs 0.22 and the workload stays nearly equal, as the paper wants
      (§2.3). The searches settled on large eta: their 20 best-scored candidates each
      have eta between 0.64 and 0.95, which gives the last-hour Gini of 0.2-0.3 the paper
      reports.
    * xi is how fast a rester returns: each 60 s rest adds xi. From the floor (0.01), P_e
      rises by 0.007 per rest, so a sidelined robot tries again after about 15 min on
      average: it keeps exploring (the paper's purpose for xi, and its estimate of the
      length stays fresh) without undoing eta's retreat.

    The sensitivity of the findings to eta, xi and alpha is measured by
    ``experiments/sensitivity.py`` (in the ``tunnel-marl reproduce`` report).
    """

    name = "adaptive"

    def __init__(self, alpha: float = 0.6, gamma: float = 0.9, eta: float = 0.88, xi: float = 0.007,
                 L0: float = 1.0, pe_init: float = 1.0, pe_floor: float | None = None) -> None:
        self.alpha = _check_real("alpha", alpha, 0.0, 1.0)
        self.gamma = _check_real("gamma", gamma, 0.0, 1.0, low_open=True)
        self.eta = _check_real("eta", eta, 0.0, 1.0)
        self.xi = _check_real("xi", xi, 0.0, 1.0)
        self.L0 = _check_real("L0", L0, 0.0, math.inf, low_open=True)
        floor = max(self.xi, 0.01) if pe_floor is None else pe_floor
        self.pe_floor = _check_real("pe_floor", floor, 0.0, 1.0, low_open=True)
        self.pe_init = _check_real("pe_init", pe_init, 0.0, 1.0)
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
        obs = _check_obs(obs, action_mask, state.shape)
        self._learn(obs, state)
        u = _draw(state, entry_pending(obs) | contact_pending(obs))
        return _choose(u, state.p_enter, u, state.p_reverse, obs), state

    def compiled_controller(self) -> tuple[int, np.ndarray]:
        """(kind, parameters) of the compiled rule (tunnel_marl.model.kernel ``A_*`` order)."""
        return int(ControllerKind.ADAPTIVE), np.array(
            [self.alpha, self.gamma, self.eta, self.xi, self.L0, self.pe_floor], np.float64)

    def _learn(self, obs: np.ndarray, s: ScriptedState) -> None:
        """Apply the updates of the cycle that ended, where an entry decision is pending."""
        at_home = entry_pending(obs)
        if not at_home.any():
            return
        trips, rests = _count(obs, "trips"), _count(obs, "rests")
        new_trips = at_home & (trips > s.trips_seen)
        new_rests = at_home & (rests > s.rests_seen)

        # Trip cycle: Eq. 3 (if pellets were grabbed), Eq. 4, Eq. 2, Eq. 1.
        measured = new_trips & (_scalar(obs, "measured_this_trip") > 0.5)
        l_meas = _scalar(obs, "length_measurement").astype(np.float64)
        s.length = np.where(measured, s.length + self.gamma * (l_meas - s.length), s.length)  # Eq. 3
        delta_l = self.delta_length(s.length)                                                # Eq. 4
        sign = np.where(_last_success(obs), 1.0, -1.0)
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
        return {"length_estimate": state.length.copy(), "p_reverse": state.p_reverse.copy(),
                "p_enter": state.p_enter.copy()}

    def __repr__(self) -> str:
        return (f"Adaptive(alpha={self.alpha}, gamma={self.gamma}, eta={self.eta}, xi={self.xi}, "
                f"L0={self.L0}, pe_init={self.pe_init}, pe_floor={self.pe_floor})")


# ---------------------------------------------------------------------------
# construction by name
# ---------------------------------------------------------------------------
_REGISTRY: dict[str, type] = {
    "active": Active,
    "reversal": Reversal,
    "adaptive": Adaptive,
    "lorenz": Lorenz,
    "random": RandomPolicy,
}
POLICY_NAMES: tuple[str, ...] = tuple(_REGISTRY)


def make_policy(name: str, **kwargs: Any) -> Policy:
    """Build a controller by name; ValueError for an unknown name or a bad argument."""
    key = str(name).strip().lower()
    if key not in _REGISTRY:
        raise ValueError(f"unknown policy {name!r}; allowed: {', '.join(POLICY_NAMES)}")
    cls = _REGISTRY[key]
    allowed = tuple(inspect.signature(cls).parameters)
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise ValueError(f"unknown argument(s) {', '.join(unknown)} for policy {key!r}; "
                         f"allowed: {', '.join(allowed) if allowed else '(none)'}")
    return cls(**kwargs)
