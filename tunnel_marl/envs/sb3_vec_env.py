"""Stable-Baselines3 adapter: B tunnels x N robots of :mod:`tunnel_marl.model.core` as one ``VecEnv``.

Contract
--------
* Thin adapter: every rule of the model lives in :mod:`tunnel_marl.model.core`. Imports SB3 at
  module level; :func:`tunnel_marl.vec_env` imports this module lazily.
* Slots: the B*N robots are flattened, slot ``b * N + i`` is robot ``i`` of tunnel ``b``.
  One policy acts for every slot (parameter sharing).
* Spaces: ``observation_space`` is ``Box(OBS_DIM,)`` float32 with the bounds of
  :func:`tunnel_marl.envs.shared.observation_bounds` (the ``"observation"`` part of the
  PettingZoo env); ``action_space`` is ``Discrete(2)`` (:class:`tunnel_marl.model.spaces.Action`).
* Stepping is event-driven: ``step`` applies the (B*N,) actions and advances every tunnel
  until one of its robots must decide or its trial ends (:func:`core.step_until_decision`).
* Rewards (B*N,) float32, grams deposited on the scale during the step: ``reward="team"``
  gives each robot its tunnel's grams, ``"individual"`` the grams that robot dumped.
* Auto-reset: when a tunnel's trial ends (:func:`core.truncated`) its N slots get
  ``dones = True``, ``infos[slot]["terminal_observation"]`` (the robot's last observation)
  and ``infos[slot]["TimeLimit.truncated"] = True`` (trials end by time only, so the
  value must be bootstrapped), and ``infos[slot]["terminal_state"]`` (its tunnel's last
  :func:`core.global_state` row, for a centralised critic); the tunnel is reset
  (:func:`core.reset_rows`) and the
  returned observation is the fresh one.
* ``action_masks()`` gives (B*N, 2) bool masks (``[True, True]`` while a decision is
  pending, ``[True, False]`` otherwise), for sb3-contrib's ``MaskablePPO``.
* Randomness: one stream per trial (:mod:`tunnel_marl.model.stream`). Episode e of tunnel b
  (e = 0, 1, ... counted from the last seeded reset) plays trial ``e * B + b`` of the
  seed, so every episode of every tunnel has its own trial. ``seed(s)`` stores ``s``;
  the next ``reset()`` starts episode 0 of every tunnel with seed s. A ``reset()``
  without a stored seed starts the next episode of every tunnel (a random 64-bit seed on
  the first reset). With ``num_envs=1`` episode e is trial e, as in
  :func:`tunnel_marl.parallel_env` (event-driven) after ``reset(seed=s)`` and e unseeded
  resets, so both give the same trajectory for the same actions.
* Attributes are shared by all slots: ``get_attr`` returns the same value for each
  requested slot, ``set_attr`` sets it for all slots (a subset raises ``ValueError``),
  ``env_method`` calls the method once (``"action_masks"`` is split per slot).
* Bad input raises ``ValueError`` naming the problem: ``num_envs`` not an integer in
  [1, :data:`tunnel_marl.model.limits.MAX_TUNNELS`] or needing more memory than the machine
  has (:func:`tunnel_marl.model.limits.check_memory`), an unknown parameter or option, a seed
  that is not None or a non-negative integer (at ``seed()``), actions of the wrong shape,
  not of an integer dtype (floats and strings are refused, as by the ParallelEnv) or out
  of range, and ``set_attr("reward_mode", ...)`` with an unknown mode.
"""

from __future__ import annotations

import dataclasses
import secrets
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import gymnasium
import numpy as np
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

from ..model import core
from ..model.limits import MAX_TUNNELS, SLOT_BYTES, check_count, check_memory, check_seed, tunnels_bytes
from ..model.params import TunnelParams
from ..model.spaces import N_ACTIONS, OBS_DIM
from .render import render_ansi, render_rgb
from .shared import build_params, check_reward_and_render, observation_bounds, step_rewards

VEC_ENV_OPTIONS: tuple[str, ...] = ("num_envs", "params", "reward", "render_mode")
"""Keyword arguments of :func:`make_vec_env` that are options rather than model parameters."""


class TunnelVecEnv(VecEnv):
    """B tunnels x N robots as B*N SB3 slots (contract: module docstring)."""

    _PER_SLOT_METHODS = ("action_masks",)

    def __init__(self, params: TunnelParams, num_envs: int = 1, *, reward: str = "team",
                 render_mode: str | None = None) -> None:
        num_envs = check_count("num_envs", num_envs, MAX_TUNNELS)
        if not isinstance(params, TunnelParams):
            raise ValueError(f"params must be a TunnelParams, got {type(params).__name__}")
        check_reward_and_render(reward, render_mode)
        check_memory(tunnels_bytes(num_envs, params.n_robots, SLOT_BYTES),
                     f"vec_env(num_envs={num_envs}) with {params.n_robots} robots")
        self.params = params
        self.num_tunnels = num_envs
        self.n_robots = params.n_robots
        self.reward_mode = reward
        self.render_mode = render_mode
        low, high = observation_bounds()
        super().__init__(
            num_envs=self.num_tunnels * self.n_robots,
            observation_space=gymnasium.spaces.Box(low, high, (OBS_DIM,), np.float32),
            action_space=gymnasium.spaces.Discrete(N_ACTIONS),
        )
        self._seed: int | None = None   # seed stored by seed() for the next reset()
        self._seed_pending = False
        self._stream_seed: int | None = None   # seed of the running episodes' streams
        self._episodes = np.zeros(self.num_tunnels, np.int64)   # episode index of each tunnel
        self._state: core.TunnelState | None = None
        self._actions: np.ndarray | None = None
        self._obs: np.ndarray | None = None    # (B*N, OBS_DIM) float32, current observations
        self._mask: np.ndarray | None = None   # (B*N, 2) bool, current action masks
        fresh_obs, fresh_mask = core.observe(params, core.init_state(params, 1))
        self._fresh_obs = fresh_obs[0]                 # (N, OBS_DIM), a just-reset tunnel
        self._fresh_mask = fresh_mask[0].astype(bool)  # (N, 2)

    @property
    def reward_mode(self) -> str:
        """``"team"`` or ``"individual"`` (see the module docstring); setting it checks the value."""
        return self._reward_mode

    @reward_mode.setter
    def reward_mode(self, value: str) -> None:
        check_reward_and_render(value, None)
        self._reward_mode = value

    # ---- state ------------------------------------------------------------
    @property
    def core_state(self) -> core.TunnelState:
        """The underlying core state (B tunnels); read it, do not change it."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state

    def _refresh_views(self) -> None:
        obs, mask = core.observe(self.params, self._state)
        self._obs = obs.reshape(self.num_envs, OBS_DIM)
        self._mask = mask.reshape(self.num_envs, N_ACTIONS).astype(bool)

    # ---- VecEnv API -------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Store ``seed`` for the next ``reset()`` (None: an unseeded generator then)."""
        self._seed = check_seed(seed, allow_none=True)
        self._seed_pending = True
        self._seeds = [self._seed] * self.num_envs
        return list(self._seeds)

    def reset(self) -> np.ndarray:
        if self._seed_pending or self._stream_seed is None:
            seed = self._seed if self._seed_pending else None
            self._stream_seed = secrets.randbits(63) if seed is None else seed
            self._seed_pending = False
            self._episodes[:] = 0
        else:
            self._episodes += 1
        self._reset_seeds()
        self._reset_options()
        self._state = core.init_state(self.params, self.num_tunnels, self._stream_seed, self._trials())
        self._stepper = core.Stepper(self.params, self._state)
        self._actions = None
        self._refresh_views()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._obs.copy()

    @property
    def stream_seed(self) -> int:
        """Seed of the running episodes' trial streams (set by ``reset()``)."""
        if self._stream_seed is None:
            raise RuntimeError("call reset() first")
        return self._stream_seed

    def snapshot(self) -> dict[str, np.ndarray]:
        """The running episodes as plain arrays (every core state field, the episode counters and the
        stream seed), for a trainer's checkpoint: :meth:`restore` continues them exactly."""
        state = self.core_state
        out = {f"state.{f.name}": np.array(getattr(state, f.name)) for f in dataclasses.fields(state)}
        out["episodes"] = self._episodes.copy()
        out["stream_seed"] = np.array(self.stream_seed, np.uint64)
        return out

    def restore(self, snap: Mapping[str, np.ndarray]) -> np.ndarray:
        """Continue the episodes of a :meth:`snapshot` of a vec env with the same parameters and
        sizes; the observations. A snapshot of other sizes or fields is a ValueError."""
        fresh = core.init_state(self.params, self.num_tunnels)
        names = {f"state.{f.name}" for f in dataclasses.fields(fresh)} | {"episodes", "stream_seed"}
        if set(snap) != names:
            raise ValueError(f"not a snapshot of this vec env: fields {sorted(set(snap) ^ names)} differ")
        for f in dataclasses.fields(fresh):
            ref, value = getattr(fresh, f.name), np.asarray(snap[f"state.{f.name}"])
            if value.shape != ref.shape or value.dtype != ref.dtype:
                raise ValueError(f"not a snapshot of this vec env: {f.name} is "
                                 f"{value.dtype}{list(value.shape)}, not {ref.dtype}{list(ref.shape)}")
        episodes = np.asarray(snap["episodes"])
        if episodes.shape != self._episodes.shape or episodes.dtype.kind not in "iu":
            raise ValueError("not a snapshot of this vec env: its episode counters differ in shape")
        self.seed(int(np.asarray(snap["stream_seed"])))
        self.reset()
        for f in dataclasses.fields(fresh):   # in place: the stepper keeps its views of the arrays
            getattr(self._state, f.name)[...] = snap[f"state.{f.name}"]
        self._episodes[:] = episodes
        self._refresh_views()
        return self._obs.copy()

    def trials(self, tunnels: np.ndarray | None = None) -> np.ndarray:
        """Trial index of the current episode of each tunnel (all, or ``tunnels``): e * B + b."""
        return self._trials(tunnels)

    def _trials(self, tunnels: np.ndarray | None = None) -> np.ndarray:
        b = np.arange(self.num_tunnels) if tunnels is None else tunnels
        return self._episodes[b] * self.num_tunnels + b

    def step_async(self, actions: np.ndarray) -> None:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions)
        if a.dtype.kind not in "iu":
            raise ValueError(f"actions must be integers 0 (GO) or 1 (YIELD), got an array of dtype {a.dtype}")
        if a.shape != (self.num_envs,):
            raise ValueError(
                f"actions must have shape ({self.num_envs},) (num_envs * n_robots = "
                f"{self.num_tunnels} * {self.n_robots}), got {a.shape}")
        self._actions = core.check_actions(a.reshape(self.num_tunnels, self.n_robots),
                                           (self.num_tunnels, self.n_robots))

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        s, B, N = self._state, self.num_tunnels, self.n_robots
        actions, self._actions = self._actions, None
        before = s.deposited.copy()
        _, obs, mask = self._stepper.step(actions)   # core.step_until_decision, then core.observe
        rewards = step_rewards(s.deposited - before, self.reward_mode).reshape(B * N).astype(np.float32)

        self._obs = obs.reshape(self.num_envs, OBS_DIM)
        self._mask = mask.reshape(self.num_envs, N_ACTIONS).astype(bool)
        done_tunnels = core.truncated(self.params, s)
        dones = np.repeat(done_tunnels, N)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if done_tunnels.any():
            done_slots = np.flatnonzero(dones)
            terminal = self._obs[done_slots].copy()
            last_state = core.global_state(self.params, s)
            for k, slot in enumerate(done_slots):
                infos[slot]["terminal_observation"] = terminal[k]
                infos[slot]["terminal_state"] = last_state[slot // N]
                infos[slot]["TimeLimit.truncated"] = True
            ended = np.flatnonzero(done_tunnels)
            self._episodes[ended] += 1
            core.reset_rows(self.params, s, done_tunnels, self._stream_seed, self._trials(ended))
            obs3 = self._obs.reshape(B, N, OBS_DIM)
            obs3[done_tunnels] = self._fresh_obs
            mask3 = self._mask.reshape(B, N, N_ACTIONS)
            mask3[done_tunnels] = self._fresh_mask
        return self._obs.copy(), rewards, dones, infos

    def action_masks(self) -> np.ndarray:
        """(B*N, 2) bool: which actions are valid in each slot."""
        if self._mask is None:
            raise RuntimeError("call reset() before action_masks()")
        return self._mask.copy()

    def close(self) -> None:
        """Nothing to release."""

    def _slot_indices(self, indices: VecEnvIndices) -> list[int]:
        idx = self._get_indices(indices)
        out = [int(i) for i in (idx if isinstance(idx, Iterable) else [idx])]
        bad = [i for i in out if not 0 <= i < self.num_envs]
        if bad:
            raise ValueError(f"slot indices must be in [0, {self.num_envs}), got {bad}")
        return out

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self, attr_name)
        return [value] * len(self._slot_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        if sorted(set(self._slot_indices(indices))) != list(range(self.num_envs)):
            raise ValueError(f"attributes are shared by all slots; cannot set {attr_name!r} on a subset")
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        slots = self._slot_indices(indices)
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        if method_name in self._PER_SLOT_METHODS:
            return [result[i] for i in slots]
        return [result] * len(slots)

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper],
                       indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._slot_indices(indices))

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One image per tunnel (not per slot), drawn by :func:`tunnel_marl.envs.render.render_rgb`."""
        if self._state is None:
            raise RuntimeError("call reset() before rendering")
        if self.render_mode != "rgb_array":
            return [None] * self.num_tunnels
        return [render_rgb(self.params, self._state, b) for b in range(self.num_tunnels)]

    def render(self, mode: str | None = None) -> np.ndarray | str | None:
        if (mode or self.render_mode) == "ansi" and self.render_mode == "ansi":
            if self._state is None:
                raise RuntimeError("call reset() before rendering")
            return "\n".join(render_ansi(self.params, self._state, b) for b in range(self.num_tunnels))
        return super().render(mode)


def make_vec_env(num_envs: int = 1, *, params: TunnelParams | None = None, reward: str = "team",
                 render_mode: str | None = None, **overrides: Any) -> TunnelVecEnv:
    """``num_envs`` tunnels as a :class:`TunnelVecEnv` of ``num_envs * n_robots`` slots.

    Keyword arguments: any :class:`TunnelParams` field, ``params`` (a base the overrides
    apply to), and the options ``reward`` and ``render_mode``.
    """
    model = build_params(params, overrides, f"options {', '.join(VEC_ENV_OPTIONS)}")
    return TunnelVecEnv(model, num_envs, reward=reward, render_mode=render_mode)
