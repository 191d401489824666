"""What the two adapters (:mod:`tunnel_marl.envs.pettingzoo_env` and
:mod:`tunnel_marl.envs.sb3_vec_env`) share: the bounds of the global state (those of the
observation come from the observation table, :func:`tunnel_marl.model.spaces.observation_bounds`),
the reward and render modes, building model parameters from keyword arguments, and the step
rewards of a reward mode."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..model import core
from ..model.overrides import params_from_overrides
from ..model.params import TunnelParams
from ..model.spaces import Mode, observation_bounds

__all__ = ["REWARD_MODES", "RENDER_MODES", "STATE_BOUNDS", "observation_bounds", "state_bounds",
           "build_params", "check_reward_and_render", "step_rewards"]

REWARD_MODES: tuple[str, ...] = ("team", "individual")
RENDER_MODES: tuple[str, ...] = ("ansi", "rgb_array")

_UNIT = (0.0, 1.0)
STATE_BOUNDS: dict[str, tuple[float, float]] = {
    "time_fraction": _UNIT, "tunnel_length": (0.0, np.inf), "mass_kg": (0.0, np.inf),
    "x": (core.OUTSIDE, np.inf), "carrying": _UNIT, "in_contact": _UNIT,
    **{f"mode_{m.name.lower()}": _UNIT for m in Mode},
}
"""(low, high) of each field of the global state (:func:`tunnel_marl.model.core.global_state`)."""
_missing = sorted(set(core.GLOBAL_PER_TUNNEL + core.GLOBAL_PER_ROBOT) - set(STATE_BOUNDS))
if _missing:
    raise ValueError(f"global state fields without bounds: {', '.join(_missing)}")


def state_bounds(n_robots: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), each (global_state_dim(N),) float32, of the global state."""
    names = [*core.GLOBAL_PER_TUNNEL, *(name for _ in range(n_robots) for name in core.GLOBAL_PER_ROBOT)]
    low = np.array([STATE_BOUNDS[n][0] for n in names], np.float32)
    high = np.array([STATE_BOUNDS[n][1] for n in names], np.float32)
    assert low.shape == (core.global_state_dim(n_robots),)
    return low, high


def build_params(params: TunnelParams | None, overrides: dict[str, Any], options: str) -> TunnelParams:
    """Model parameters of an adapter: ``params`` (or the defaults) with ``overrides`` applied.

    ``options`` names the adapter's own keyword options for the error on an unknown name
    (:func:`tunnel_marl.model.overrides.params_from_overrides`).
    """
    return params_from_overrides(overrides, base=params, options=options)


def check_reward_and_render(reward: str, render_mode: str | None) -> None:
    """ValueError unless ``reward`` is a reward mode and ``render_mode`` None or a render mode."""
    if reward not in REWARD_MODES:
        raise ValueError(f"reward must be one of {', '.join(REWARD_MODES)}, got {reward!r}")
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(
            f"render_mode must be None or one of {', '.join(RENDER_MODES)}, got {render_mode!r}")


def step_rewards(gained: np.ndarray, reward: str) -> np.ndarray:
    """Rewards from ``gained`` (B, N) float64, grams each robot dumped this step: with
    ``reward="team"`` every robot gets its tunnel's total, with ``"individual"`` its own."""
    if reward == "team":
        return np.repeat(gained.sum(axis=1, keepdims=True), gained.shape[1], axis=1)
    return gained
