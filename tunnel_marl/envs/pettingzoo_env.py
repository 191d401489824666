"""PettingZoo adapter: one tunnel of :mod:`tunnel_marl.model.core` as a ``ParallelEnv``.

Contract
--------
* Thin adapter: every rule of the model lives in :mod:`tunnel_marl.model.core`; this module
  only translates between its ``(B=1, N, ...)`` arrays and PettingZoo's dicts.
* Agents ``robot_0 .. robot_{N-1}``; ``possible_agents`` never changes. All agents
  leave together when the trial ends.
* Observation per agent: ``{"observation": (OBS_DIM,) float32, "action_mask": (2,) int8}``.
  The layout of ``"observation"`` is :data:`tunnel_marl.model.spaces.OBS_FIELDS` (names,
  widths, units), sliced by :data:`tunnel_marl.model.spaces.OBS`. The mask is ``[1, 1]``
  exactly when the robot has a decision pending (the ``decision`` field is set),
  ``[1, 0]`` otherwise.
* Actions: ``Discrete(2)``, :class:`tunnel_marl.model.spaces.Action`: ``0 = GO`` (at home:
  enter the tunnel; on contact: continue to the face), ``1 = YIELD`` (at home: rest
  for ``rest_time``; on contact: give up and go home empty). Actions are read only
  where a decision is pending. An agent missing from the action dict plays ``GO``.
  An action must be an integer (Python or numpy) in {0, 1}; anything else, or an
  unknown agent name, raises ``ValueError``.
* Stepping: with ``event_driven=True`` (default) one ``step`` applies the actions and
  advances the tunnel until some robot must decide or the trial ends
  (:func:`core.step_until_decision`); with ``event_driven=False`` one ``step`` is one
  tick of ``dt`` seconds (:func:`core.tick`).
* Rewards, grams deposited on the scale during the step: ``reward="team"`` gives every
  agent the group's grams; ``reward="individual"`` gives each robot the grams it
  dumped itself. Over an episode the team reward sums to the final scale mass.
* Terminations are always False (a trial ends by time only). Truncations are True for
  every agent when the trial's time is up (:func:`core.truncated`) or when
  ``max_cycles`` steps have been taken (read from ``self.max_cycles`` at each step);
  then ``agents`` becomes ``[]`` and ``reset`` must be called before stepping again.
* Infos per agent: ``{"decision": Decision pending (int), "ticks": ticks advanced by
  this step, "time_s": elapsed robot time, s}``.
* ``state()`` is :func:`core.global_state` of the tunnel, within ``state_space``.
* Randomness: one stream per trial (:mod:`tunnel_marl.model.stream`). ``reset(seed=s)``
  starts trial 0 of seed s; each later reset without a seed starts the next trial (1,
  2, ...) of the same seed. A first reset without a seed picks a random seed. A seed
  must be None or an integer in [0, 2**64 - 1] (:func:`tunnel_marl.model.limits.check_seed`;
  bool, float and str raise ``ValueError``).
  ``options`` of ``reset`` are accepted and ignored.
* Name: ``metadata["name"]`` is :data:`tunnel_marl._version.ENV_NAME` (``tunnel_marl_v<N>``),
  whose version grows whenever a seed's results change (docs/history.md).
* Rendering (``render_mode``): ``"ansi"`` returns a text view, ``"rgb_array"`` an
  ``(H, W, 3)`` uint8 image; both drawn by :mod:`tunnel_marl.envs.render`.

Keyword arguments of :func:`parallel_env` / :func:`env` / :class:`TunnelParallelEnv`:
any :class:`tunnel_marl.model.params.TunnelParams` field, ``params`` (a base
``TunnelParams`` the field overrides apply to), and the options ``event_driven``,
``reward``, ``render_mode``, ``max_cycles``.
"""

from __future__ import annotations

import secrets
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from .._version import ENV_NAME
from ..model import core
from ..model.limits import check_flag, check_seed
from ..model.params import TunnelParams
from ..model.spaces import N_ACTIONS, OBS_DIM, Action
from .render import render_ansi, render_rgb
from .shared import (
    RENDER_MODES,
    build_params,
    check_reward_and_render,
    observation_bounds,
    state_bounds,
)

ENV_OPTIONS: tuple[str, ...] = ("params", "event_driven", "reward", "render_mode", "max_cycles")
"""Keyword arguments that are options of the adapter rather than model parameters."""


_ALLOWED_ACTIONS = ", ".join(f"{int(a)} ({a.name})" for a in Action)


def _as_action(agent: str, value: Any) -> int:
    """One agent's action as an int in {0, 1}; ValueError naming the agent otherwise."""
    if type(value) is int and 0 <= value < N_ACTIONS:   # the common case, checked first
        return value
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not ok and isinstance(value, np.ndarray) and value.shape == ():
        ok = bool(np.issubdtype(value.dtype, np.integer))
    if not ok or not 0 <= int(value) < N_ACTIONS:
        raise ValueError(f"invalid action {value!r} for agent {agent}; allowed: {_ALLOWED_ACTIONS}")
    return int(value)


class TunnelParallelEnv(ParallelEnv):
    """One tunnel with N robots as a PettingZoo ``ParallelEnv`` (contract: module docstring)."""

    metadata = {
        "name": ENV_NAME,
        "render_modes": list(RENDER_MODES),
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(self, *, params: TunnelParams | None = None, event_driven: bool = True,
                 reward: str = "team", render_mode: str | None = None,
                 max_cycles: int | None = None, **overrides: Any) -> None:
        self.params: TunnelParams = build_params(params, overrides, f"env options {', '.join(ENV_OPTIONS)}")
        check_flag("event_driven", event_driven)
        check_reward_and_render(reward, render_mode)
        self._check_max_cycles(max_cycles)

        self.event_driven = bool(event_driven)
        self.reward_mode = reward
        self.render_mode = render_mode
        self.max_cycles = max_cycles

        n = self.params.n_robots
        self.possible_agents: list[str] = [f"robot_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        low, high = observation_bounds()
        self.observation_spaces = {
            agent: gymnasium.spaces.Dict({
                "observation": gymnasium.spaces.Box(low, high, (OBS_DIM,), np.float32),
                "action_mask": gymnasium.spaces.Box(0, 1, (N_ACTIONS,), np.int8),
            }) for agent in self.possible_agents}
        self.action_spaces = {agent: gymnasium.spaces.Discrete(N_ACTIONS) for agent in self.possible_agents}
        s_low, s_high = state_bounds(n)
        self.state_space = gymnasium.spaces.Box(s_low, s_high, s_low.shape, np.float32)

        self._seed: int | None = None   # the stream's seed
        self._trial = 0                 # trial index of the current episode
        self._state: core.TunnelState | None = None
        self._steps = 0
        self._ticks = 0

    # ---- spaces ---------------------------------------------------------
    def _check_agent(self, agent: Any) -> int:
        if agent not in self._index:
            raise ValueError(f"unknown agent {agent!r}; allowed: {', '.join(self.possible_agents)}")
        return self._index[agent]

    def observation_space(self, agent: str) -> gymnasium.spaces.Dict:
        self._check_agent(agent)
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        self._check_agent(agent)
        return self.action_spaces[agent]

    @staticmethod
    def _check_max_cycles(max_cycles: Any) -> None:
        if max_cycles is None:
            return
        if isinstance(max_cycles, bool) or not isinstance(max_cycles, (int, np.integer)) or max_cycles < 1:
            raise ValueError(f"max_cycles must be None or an integer >= 1, got {max_cycles!r}")

    @property
    def core_state(self) -> core.TunnelState:
        """The underlying core state (B = 1); read it, do not change it."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state

    # ---- episode --------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None,
              ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict[str, Any]]]:
        seed = check_seed(seed, allow_none=True)
        if seed is not None:
            self._seed, self._trial = seed, 0
        elif self._seed is None:
            self._seed, self._trial = secrets.randbits(63), 0
        else:
            self._trial += 1
        self._state = core.init_state(self.params, 1, self._seed, np.array([self._trial]))
        self._stepper = core.Stepper(self.params, self._state)
        self._steps = 0
        self._ticks = 0
        self.agents = list(self.possible_agents)
        return self._observations(), self._infos()

    def step(self, actions: dict[str, Any]) -> tuple[
            dict[str, dict[str, np.ndarray]], dict[str, float], dict[str, bool],
            dict[str, bool], dict[str, dict[str, Any]]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("the episode is over (all agents truncated); call reset() before step()")
        a = self._action_array(actions)
        s = self._state
        before = s.deposited[0].tolist()
        ticks, obs, mask = self._stepper.step(a, self.event_driven)
        self._ticks = int(ticks[0])
        self._steps += 1

        gained = [after - was for after, was in zip(s.deposited[0].tolist(), before, strict=True)]  # g
        if self.reward_mode == "team":
            gained = [sum(gained)] * len(gained)
        rewards = {agent: gained[self._index[agent]] for agent in self.agents}
        self._check_max_cycles(self.max_cycles)
        done = float(s.t[0]) >= self.params.trial_duration - 1e-9   # core.truncated, one tunnel
        done |= self.max_cycles is not None and self._steps >= self.max_cycles
        terminations = dict.fromkeys(self.agents, False)
        truncations = dict.fromkeys(self.agents, done)
        observations, infos = self._observations(obs, mask), self._infos()
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _action_array(self, actions: dict[str, Any]) -> np.ndarray:
        """(1, N) int64 actions; missing agents play GO."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict keyed by agent, got {type(actions).__name__}")
        a = np.zeros((1, len(self.possible_agents)), np.int64)   # Action.GO
        for agent, value in actions.items():
            a[0, self._check_agent(agent)] = _as_action(agent, value)
        return a

    # ---- views ----------------------------------------------------------
    def _observations(self, obs: np.ndarray | None = None, mask: np.ndarray | None = None,
                      ) -> dict[str, dict[str, np.ndarray]]:
        if obs is None:
            obs, mask = self._stepper.observe()   # new arrays each call: the rows can be handed out
        return {agent: {"observation": obs[0, i], "action_mask": mask[0, i]}
                for i, agent in enumerate(self.possible_agents)}

    def _infos(self) -> dict[str, dict[str, Any]]:
        decision, t, ticks = self._state.decision[0].tolist(), float(self._state.t[0]), self._ticks
        return {agent: {"decision": decision[i], "ticks": ticks, "time_s": t}
                for i, agent in enumerate(self.possible_agents)}

    def state(self) -> np.ndarray:
        """Global state, (global_state_dim(N),) float32 (see :func:`core.global_state`)."""
        if self._state is None:
            raise RuntimeError("call reset() before state()")
        return core.global_state(self.params, self._state)[0]

    def render(self) -> str | np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; "
                                  f"pass render_mode={'|'.join(RENDER_MODES)} to the env")
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        if self.render_mode == "ansi":
            return render_ansi(self.params, self._state, 0)
        return render_rgb(self.params, self._state, 0)

    def close(self) -> None:
        """Nothing to release (rendering keeps no window)."""


def parallel_env(**kwargs: Any) -> TunnelParallelEnv:
    """The native ParallelEnv; keyword arguments as in the module docstring."""
    return TunnelParallelEnv(**kwargs)


class _CheckedAEC(wrappers.BaseWrapper):
    """AEC wrapper: ``ValueError`` for a bad action (at once) and for an unknown agent in ``observe``."""

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        done = self.terminations[agent] or self.truncations[agent]
        if not (action is None and done):
            _as_action(agent, action)
        super().step(action)

    def observe(self, agent: str) -> Any:
        if agent not in self.possible_agents:
            raise ValueError(f"unknown agent {agent!r}; allowed: {', '.join(self.possible_agents)}")
        return super().observe(agent)

    def __str__(self) -> str:
        return str(self.env)


def env(**kwargs: Any) -> AECEnv:
    """The AEC env: PettingZoo's conversion of :func:`parallel_env`, with its order wrapper.

    Agents act in turn; the parallel step runs when the last live agent has acted. An
    action that the ParallelEnv would refuse fails at once with the same ``ValueError``
    (``None`` only for an agent that is done), and so does ``observe`` of an unknown agent.
    """
    aec = _CheckedAEC(parallel_to_aec(parallel_env(**kwargs)))
    return wrappers.OrderEnforcingWrapper(aec)
