"""The controllers with fixed probabilities, in both forms: Active, Reversal, Lorenz and random.

Contract
--------
* Each robot enters with a constant P_e (its own with :class:`Lorenz`) and gives up at a contact
  decision with a constant P_r: enter iff ``u < P_e``, give up iff ``u < P_r``, with ``u`` the
  robot's next number of the controller's stream (:mod:`tunnel_marl.policies.base`).
* The Python form is ``act``; the compiled form is :func:`decide` (rule :class:`FixedRule`),
  which reads P_e and P_r from the same :class:`~tunnel_marl.policies.base.ScriptedState` and
  draws the same numbers, so both give the same actions.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from ..model.jit_cache import ensure_fresh
from ..model.kernel import D_ENTER, D_NONE, F_DECISION, GO, YIELD, kjit_inline
from ..model.stream import POLICY_USE, uniform
from .base import (
    Q_DRAWS,
    Q_KEY,
    Q_P_ENTER,
    Q_P_REVERSE,
    ScriptedState,
    check_obs,
    check_prob,
    check_shape,
    choose,
    contact_pending,
    draw,
    entry_pending,
    scripted_state,
)
from .compiled import CompiledRule, register_rule

__all__ = ["Active", "Reversal", "Lorenz", "RandomPolicy", "FixedRule"]


class FixedRule(NamedTuple):
    """Parameters of the compiled fixed-probability rule: none beyond the state's P_e and P_r."""

    unused: float = 0.0


@kjit_inline
def draw_and_choose(b, i, d, p_enter, p_reverse, Q):
    """The action of robot i of tunnel b at its pending decision ``d``: its next number of the
    controller's stream (counted) against P_e (entry) or P_r (contact)."""
    u = uniform(Q[Q_KEY][b], Q[Q_DRAWS][b, i], i, POLICY_USE)
    Q[Q_DRAWS][b, i] += 1
    if d == D_ENTER:
        return GO if u < p_enter else YIELD
    return YIELD if u < p_reverse else GO


@kjit_inline
def decide(rule, b, M, Q, S, act):
    """The fixed rule's actions ``act`` (N,) for tunnel b (GO where no decision is pending)."""
    decision = S[F_DECISION]
    for i in range(decision.shape[1]):
        d = decision[b, i]
        act[i] = GO if d == D_NONE else draw_and_choose(b, i, d, Q[Q_P_ENTER][b, i], Q[Q_P_REVERSE][b, i], Q)


@kjit_inline
def trace(rule, b, M, Q, traces, rec):
    """The fixed rule has no traces."""
    return


register_rule(FixedRule, decide, trace)


class FixedProbabilities:
    """Base of the controllers with constant P_e (per robot) and P_r."""

    name = "fixed"

    def __init__(self, p_enter: float, p_reverse: float) -> None:
        self.p_enter = check_prob("p_enter", p_enter)
        self.p_reverse = check_prob("p_reverse", p_reverse)

    def _entry_probs(self, n_robots: int) -> np.ndarray | float:
        return self.p_enter

    def initial_state(self, num_envs: int, n_robots: int, seed: int | None = None,
                      trials: np.ndarray | None = None) -> ScriptedState:
        shape = check_shape(num_envs, n_robots)
        probs = self._entry_probs(shape[1])  # validates per-robot settings against N
        return scripted_state(num_envs, n_robots, seed, trials, 0.0, probs, self.p_reverse)

    def act(self, obs: np.ndarray, action_mask: np.ndarray,
            state: ScriptedState) -> tuple[np.ndarray, ScriptedState]:
        obs = check_obs(obs, action_mask, state.shape)
        u = draw(state, entry_pending(obs) | contact_pending(obs))
        return choose(u, state.p_enter, u, state.p_reverse, obs), state

    def compiled_controller(self) -> CompiledRule:
        """The compiled form: :class:`FixedRule` (P_e and P_r live in the state)."""
        return CompiledRule(FixedRule())

    def __repr__(self) -> str:
        return f"{type(self).__name__}(p_enter={self.p_enter}, p_reverse={self.p_reverse})"


class Active(FixedProbabilities):
    """Active protocol (paper §2.2): always enter (P_e = 1), never give up (P_r = 0)."""

    name = "active"

    def __init__(self) -> None:
        super().__init__(p_enter=1.0, p_reverse=0.0)

    def __repr__(self) -> str:
        return "Active()"


class Reversal(FixedProbabilities):
    """Reversal protocol (paper §2.2, §3): always enter, give up on contact with P_r (0.8 in the paper)."""

    name = "reversal"

    def __init__(self, p_reverse: float = 0.8) -> None:
        super().__init__(p_enter=1.0, p_reverse=p_reverse)

    def __repr__(self) -> str:
        return f"Reversal(p_reverse={self.p_reverse})"


class RandomPolicy(FixedProbabilities):
    """Coin flips at both decision points: enter with ``p_enter``, give up with ``p_reverse``."""

    name = "random"

    def __init__(self, p_enter: float = 0.5, p_reverse: float = 0.5) -> None:
        super().__init__(p_enter=p_enter, p_reverse=p_reverse)


class Lorenz(FixedProbabilities):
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


ensure_fresh(decide)   # this module's cache holds code of other files too (model/jit_cache.py)
