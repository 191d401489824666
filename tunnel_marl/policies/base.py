"""What every controller shares: the batched :class:`Policy` interface, the observation helpers,
the scripted controllers' state and their random numbers.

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
* Compiled form: a controller that also has ``compiled_controller()`` returns a
  :class:`tunnel_marl.policies.compiled.CompiledRule`, the same rule as a compiled decision
  function that :func:`tunnel_marl.policies.compiled.run_trials` calls inside the compiled
  trial loop; both forms work on the same state arrays and give the same actions.
* ``act`` may update the state arrays in place; always use the returned state.
* A caller may skip ``act`` on ticks where no robot of the batch has a decision
  pending. The adaptive rule is written to stay exact under such skipping (its
  updates are applied lazily from the counters in the observation).
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..model.limits import check_real
from ..model.spaces import OBS, OBS_DIM, Action
from ..model.stream import POLICY_USE, keys_for, uniforms

__all__ = ["Policy", "ScriptedState", "scripted_state", "entry_pending", "contact_pending",
           "check_prob", "check_obs", "check_shape", "draw", "choose", "scalar", "count",
           "last_success", "Q_KEY", "Q_DRAWS", "Q_LENGTH", "Q_P_ENTER", "Q_P_REVERSE", "Q_TRIPS_SEEN",
           "Q_RESTS_SEEN", "Q_UPDATES"]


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
def scalar(obs: np.ndarray, name: str) -> np.ndarray:
    """A width-1 observation field as ``(B, N)``."""
    return obs[..., OBS[name]][..., 0]


def count(obs: np.ndarray, name: str) -> np.ndarray:
    """An integer counter field as ``(B, N)`` int64."""
    return np.rint(scalar(obs, name)).astype(np.int64)


_DECISION = OBS["decision"]
_OUTCOME = OBS["last_outcome"]


def entry_pending(obs: np.ndarray) -> np.ndarray:
    """(B, N) bool: the robot is at home and must decide to enter or rest."""
    return obs[..., _DECISION][..., 0] > 0.5


def contact_pending(obs: np.ndarray) -> np.ndarray:
    """(B, N) bool: the robot just met another robot going in empty: continue or give up."""
    return obs[..., _DECISION][..., 1] > 0.5


def last_success(obs: np.ndarray) -> np.ndarray:
    """(B, N) bool: the last completed cycle was a successful trip."""
    return obs[..., _OUTCOME][..., 0] > 0.5


def check_obs(obs: np.ndarray, action_mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``obs`` as an array; ValueError unless it and ``action_mask`` fit a state of ``shape`` (B, N)."""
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


# ---------------------------------------------------------------------------
# argument checks and the scripted choice
# ---------------------------------------------------------------------------
def check_prob(name: str, value: float) -> float:
    """``value`` as a float; ValueError naming ``name`` unless it is a probability, in [0, 1]."""
    return check_real(name, value, 0.0, 1.0)


def choose(entry_u: np.ndarray, p_enter: np.ndarray | float, contact_u: np.ndarray,
           p_reverse: np.ndarray | float, obs: np.ndarray) -> np.ndarray:
    """Actions from one uniform block: enter iff u < P_e, give up iff u < P_r; GO elsewhere."""
    rest = entry_pending(obs) & ~(entry_u < p_enter)
    give_up = contact_pending(obs) & (contact_u < p_reverse)
    return np.where(rest | give_up, Action.YIELD, Action.GO).astype(np.int64)


# ---------------------------------------------------------------------------
# the scripted controllers' state (also the compiled rules' Q tuple)
# ---------------------------------------------------------------------------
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
        """The fields in order (indexed by the ``Q_*`` constants), for the compiled rules."""
        return tuple(getattr(self, f.name) for f in fields(self))

    def copy(self) -> ScriptedState:
        return ScriptedState(*(a.copy() for a in self.arrays()))


(Q_KEY, Q_DRAWS, Q_LENGTH, Q_P_ENTER, Q_P_REVERSE, Q_TRIPS_SEEN, Q_RESTS_SEEN,
 Q_UPDATES) = range(len(fields(ScriptedState)))
"""Positions of :class:`ScriptedState`'s fields in its :meth:`~ScriptedState.arrays` tuple."""


def check_shape(num_envs: int, n_robots: int) -> tuple[int, int]:
    """(B, N) as ints; ValueError unless both are >= 1."""
    B, N = int(num_envs), int(n_robots)
    if B < 1 or N < 1:
        raise ValueError(f"num_envs and n_robots must be >= 1, got {num_envs}, {n_robots}")
    return B, N


def scripted_state(num_envs: int, n_robots: int, seed: int | None, trials: np.ndarray | None,
                   length: float, p_enter: np.ndarray | float, p_reverse: np.ndarray | float,
                   ) -> ScriptedState:
    """A fresh :class:`ScriptedState`; ``seed`` None draws a random 64-bit seed."""
    B, N = check_shape(num_envs, n_robots)
    index = np.arange(B) if trials is None else np.asarray(trials, np.int64).reshape(-1)
    if index.shape != (B,):
        raise ValueError(f"trials must have one entry per tunnel ({B}), got shape {index.shape}")
    seed = secrets.randbits(64) if seed is None else seed
    full = lambda v: np.broadcast_to(np.asarray(v, np.float64), (B, N)).copy()  # noqa: E731
    zeros = lambda: np.zeros((B, N), np.int64)  # noqa: E731
    return ScriptedState(key=keys_for(seed, index), draws=zeros(), length=full(length),
                         p_enter=full(p_enter), p_reverse=full(p_reverse), trips_seen=zeros(),
                         rests_seen=zeros(), updates=zeros())


def draw(state: ScriptedState, pending: np.ndarray) -> np.ndarray:
    """(B, N) uniforms: robot i of row b with a decision pending gets its next number
    (uniform(key[b], draws[b, i], i, POLICY_USE)) and counts it; 1.0 elsewhere (unused)."""
    u = np.ones(state.shape)
    b, i = np.nonzero(pending)
    if b.size:
        u[b, i] = uniforms(state.key[b], state.draws[b, i], i.astype(np.int64), POLICY_USE)
        state.draws[b, i] += 1
    return u
