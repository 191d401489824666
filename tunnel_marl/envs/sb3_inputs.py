"""What a learned robot's network reads beyond its local observation, in training and in evaluation.

The methods that break the symmetry between robots sharing one policy add inputs
to the network; :class:`InputLayout` says which, and :func:`network_inputs` builds them, so
that the training wrapper :class:`AugmentInputs` and the evaluation policy
(:class:`tunnel_marl.policies.learned.SB3Policy`) feed a network the same numbers.

Contract
--------
* Row layout (``InputLayout.width(N)`` float32 columns, in this order): the local
  observation (``OBS_DIM``, unchanged), the robot's latent (``latent_dim``), the one-hot of
  the robot's index (``n_heads`` columns, only when ``n_heads > 1``), the global state of
  its tunnel (:func:`tunnel_marl.model.core.global_state`, ``state_dim`` columns, only when
  ``central_critic``). The actor of :class:`tunnel_marl.envs.sb3_policy.TunnelPolicy`
  reads the observation and the latent only, and the index only to pick its network; the
  global state reaches the critic alone (centralised training, decentralised execution).
* Latent: the robot's own "temperament", ``latent_dim`` numbers uniform in [0, 1), drawn
  once per trial: robot i of trial t of seed s gets row i of
  ``np.random.default_rng([LATENT_STREAM, s, t]).random((N, latent_dim))``
  (:func:`latents`). It depends on (seed, trial, robot) only, not on the batch, so an
  evaluation gives the same result for any batch size, and training and evaluation use
  the same rule. Nothing in the tunnel depends on it.
* In evaluation the global state is not available to a robot: :func:`network_inputs` fills
  its columns with zeros, which the actor never reads (``tests/test_methods.py`` checks it).
* :class:`AugmentInputs` (SB3 ``VecEnvWrapper`` over a
  :class:`tunnel_marl.envs.sb3_vec_env.TunnelVecEnv`): observations, and the
  ``terminal_observation`` of a finished tunnel (with that trial's latent and its
  ``terminal_state``), become the rows above; the latents of a tunnel are redrawn when its
  next trial starts; ``action_masks`` pass through.
* Bad input (a negative size, ``n_heads`` that does not match the robots it must act for)
  is a one-line ``ValueError``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..model import core
from ..model.spaces import OBS_DIM, observation_scale
from .shared import observation_bounds, state_bounds

__all__ = ["LATENT_STREAM", "InputLayout", "latents", "network_inputs"]

LATENT_STREAM = 0x7A7E
"""First word of the latents' generator seed, so they never coincide with a tunnel's stream."""


@dataclass(frozen=True)
class InputLayout:
    """Which inputs a network reads beyond the local observation (module docstring)."""

    latent_dim: int = 0
    """Per-robot random numbers drawn at each trial start (0: none)."""
    n_heads: int = 1
    """Separate actor networks, one per robot index (1: one network shared by every robot)."""
    central_critic: bool = False
    """Give the critic the tunnel's global state (MAPPO-style); the actor never sees it."""
    n_robots: int = 3
    """Robots of the training tunnels: fixes the width of the global state."""
    sample_actions: bool = False
    """Act by sampling the policy's probabilities (its entropy is part of the behaviour), not by argmax."""

    def __post_init__(self) -> None:
        for name, low in (("latent_dim", 0), ("n_heads", 1), ("n_robots", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if self.n_heads > 1 and self.n_heads != self.n_robots:
            raise ValueError(f"separate networks need one per robot: n_heads={self.n_heads} "
                             f"but n_robots={self.n_robots}")

    @classmethod
    def from_dict(cls, data: Any) -> InputLayout:
        """The layout stored in a model's ``policy_kwargs["inputs"]`` (ValueError if malformed)."""
        if not isinstance(data, dict) or set(data) - set(cls.__dataclass_fields__):
            raise ValueError(f"not an input layout: {data!r:.200}")
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (stored in the model's ``policy_kwargs``)."""
        return asdict(self)

    @property
    def state_dim(self) -> int:
        """Columns of global state (0 without a central critic)."""
        return core.global_state_dim(self.n_robots) if self.central_critic else 0

    @property
    def id_dim(self) -> int:
        """Columns of robot-index one-hot (0 for a shared network)."""
        return self.n_heads if self.n_heads > 1 else 0

    @property
    def actor_dim(self) -> int:
        """Leading columns the actor reads: the observation and the latent."""
        return OBS_DIM + self.latent_dim

    @property
    def width(self) -> int:
        """Columns of a row."""
        return self.actor_dim + self.id_dim + self.state_dim

    @property
    def extended(self) -> bool:
        """True when the rows are more than the local observation."""
        return self.width != OBS_DIM

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high), each (width,) float32."""
        low, high = observation_bounds()
        parts_lo = [low, np.zeros(self.latent_dim + self.id_dim, np.float32)]
        parts_hi = [high, np.ones(self.latent_dim + self.id_dim, np.float32)]
        if self.central_critic:
            slo, shi = state_bounds(self.n_robots)
            parts_lo.append(slo)
            parts_hi.append(shi)
        return np.concatenate(parts_lo), np.concatenate(parts_hi)

    def scale(self) -> np.ndarray:
        """(width,) float32 factors bringing a row to O(1) inside the network: the observation's
        :func:`observation_scale`, 1 for latent and index, lengths and positions of the state / 10."""
        parts = [observation_scale(), np.ones(self.latent_dim + self.id_dim, np.float32)]
        if self.central_critic:
            s = np.ones(self.state_dim, np.float32)
            s[core.GLOBAL_PER_TUNNEL.index("tunnel_length")] = 0.1
            per = len(core.GLOBAL_PER_ROBOT)
            s[len(core.GLOBAL_PER_TUNNEL) + core.GLOBAL_PER_ROBOT.index("x")::per] = 0.1
            parts.append(s)
        return np.concatenate(parts).astype(np.float32)

    def check_robots(self, n_robots: int) -> None:
        """ValueError unless the layout can act for tunnels of ``n_robots`` robots."""
        if self.n_heads > 1 and n_robots != self.n_heads:
            raise ValueError(f"this policy has a separate network for each of {self.n_heads} robots; "
                             f"it cannot act for {n_robots} robots")


def latents(layout: InputLayout, seed: int, trials: np.ndarray, n_robots: int) -> np.ndarray:
    """(B, N, latent_dim) float32: the latents of robots 0..N-1 in each of ``trials`` (module docstring)."""
    trials = np.asarray(trials, np.int64).reshape(-1)
    out = np.empty((trials.size, n_robots, layout.latent_dim), np.float32)
    for b, t in enumerate(trials):
        rng = np.random.default_rng([LATENT_STREAM, int(seed), int(t)])
        out[b] = rng.random((n_robots, layout.latent_dim))
    return out


def network_inputs(layout: InputLayout, obs: np.ndarray, latent: np.ndarray | None = None,
                   state: np.ndarray | None = None) -> np.ndarray:
    """(B, N, width) float32 rows from ``obs`` (B, N, OBS_DIM), ``latent`` (B, N, latent_dim)
    and the global ``state`` (B, state_dim; zeros when None)."""
    B, N = obs.shape[:2]
    parts = [np.asarray(obs, np.float32)]
    if layout.latent_dim:
        parts.append(np.asarray(latent, np.float32))
    if layout.id_dim:
        layout.check_robots(N)
        parts.append(np.broadcast_to(np.eye(N, dtype=np.float32), (B, N, N)))
    if layout.state_dim:
        s = np.zeros((B, layout.state_dim), np.float32) if state is None else np.asarray(state, np.float32)
        parts.append(np.broadcast_to(s[:, None, :], (B, N, layout.state_dim)))
    return np.concatenate(parts, axis=2)


def augment_inputs_cls() -> type:
    """:class:`AugmentInputs` (built on first use: it subclasses SB3's ``VecEnvWrapper``)."""
    global _AUGMENT
    if _AUGMENT is None:
        import gymnasium
        from stable_baselines3.common.vec_env import VecEnvWrapper

        class AugmentInputs(VecEnvWrapper):
            """A TunnelVecEnv whose observations are the rows of ``layout`` (module docstring)."""

            def __init__(self, venv: Any, layout: InputLayout) -> None:
                base = venv.unwrapped if hasattr(venv, "unwrapped") else venv
                layout.check_robots(base.n_robots)
                low, high = layout.bounds()
                super().__init__(venv, observation_space=gymnasium.spaces.Box(low, high, (layout.width,),
                                                                              np.float32))
                self.base = base
                self.layout = layout
                self._latent: np.ndarray | None = None

            def _rows(self, obs: np.ndarray, state: np.ndarray | None) -> np.ndarray:
                B, N = self.base.num_tunnels, self.base.n_robots
                rows = network_inputs(self.layout, obs.reshape(B, N, OBS_DIM), self._latent, state)
                return rows.reshape(B * N, self.layout.width)

            def _state(self) -> np.ndarray | None:
                if not self.layout.central_critic:
                    return None
                return core.global_state(self.base.params, self.base.core_state)

            def reset(self) -> np.ndarray:
                obs = self.venv.reset()
                B, N = self.base.num_tunnels, self.base.n_robots
                self._latent = latents(self.layout, self.base.stream_seed, self.base.trials(), N)
                assert self._latent.shape[0] == B
                return self._rows(obs, self._state())

            def step_wait(self) -> Any:
                obs, rewards, dones, infos = self.venv.step_wait()
                N = self.base.n_robots
                if dones.any():   # a tunnel's N slots end together; their terminal rows by network_inputs
                    ended = np.flatnonzero(dones.reshape(-1, N).any(axis=1))
                    slots = (ended[:, None] * N + np.arange(N)).reshape(-1)
                    last_obs = np.stack([infos[s]["terminal_observation"] for s in slots])
                    last_state = (np.stack([infos[b * N]["terminal_state"] for b in ended])
                                  if self.layout.state_dim else None)
                    rows = network_inputs(self.layout, last_obs.reshape(ended.size, N, OBS_DIM),
                                          self._latent[ended], last_state)
                    for s, row in zip(slots, rows.reshape(slots.size, self.layout.width), strict=True):
                        infos[s]["terminal_observation"] = row
                    if self.layout.latent_dim:
                        self._latent[ended] = latents(self.layout, self.base.stream_seed,
                                                      self.base.trials(ended), N)
                return self._rows(obs, self._state()), rewards, dones, infos

        AugmentInputs.__module__ = __name__
        _AUGMENT = AugmentInputs
    return _AUGMENT


_AUGMENT: type | None = None
