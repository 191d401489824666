"""What the two adapters (:mod:`tunnel_marl.envs.pettingzoo_env` and
:mod:`tunnel_marl.envs.sb3_vec_env`) share: the bounds of the observation and of the global
state, the reward and render modes, building model parameters from keyword arguments, and
the step rewards of a reward mode."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..model import core
from ..model.overrides import params_from_overrides
from ..model.params import TunnelParams
from ..model.spaces import OBS_DIM, OBS_FIELDS

REWARD_MODES: tuple[str, ...] = ("team", "individual")
RENDER_MODES: tuple[str, ...] = ("ansi", "rgb_array")

_UNIT = (0.0, 1.0)
_REAL = (-np.inf, np.inf)
_COUNT = (0.0, np.inf)
OBS_BOUNDS: dict[str, tuple[float, float]] = {
    "mode": _UNIT, "decision": _UNIT, "robot_contact": _UNIT, "wall_contact": _UNIT,
    "carrying": _UNIT,
    "odometry": _REAL,            # noisy: may be slightly negative or exceed the length
    "length_measurement": _REAL,  # derived from noisy odometry
    "measured_this_trip": _UNIT, "last_outcome": _UNIT,
    "trips": _COUNT, "successful_trips": _COUNT, "rests": _COUNT,
    "time": _UNIT,
}
"""(low, high) of each observation field; a field not listed here is unbounded."""

STATE_BOUNDS: dict[str, tuple[float, float]] = {
    "time_fraction": _UNIT, "tunnel_length": (0.0, np.inf), "mass_kg": (0.0, np.inf),
    "x": (core.OUTSIDE, np.inf), "carrying": _UNIT, "in_contact": _UNIT,
}
"""(low, high) of each global-state field; ``mode_*`` one-hots are in [0, 1], others unbounded."""


def _field_bounds(names_widths: list[tuple[str, int]], table: dict[str, tuple[float, float]],
                  ) -> tuple[np.ndarray, np.ndarray]:
    low, high = [], []
    for name, width in names_widths:
        lo, hi = table.get(name, _UNIT if name.startswith("mode_") else _REAL)
        low += [lo] * width
        high += [hi] * width
    return np.array(low, np.float32), np.array(high, np.float32)


def observation_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(low, high), each (OBS_DIM,) float32, of the local observation."""
    low, high = _field_bounds([(name, width) for name, width, _ in OBS_FIELDS], OBS_BOUNDS)
    assert low.shape == (OBS_DIM,)
    return low, high


def state_bounds(n_robots: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), each (global_state_dim(N),) float32, of the global state."""
    layout = [(name, 1) for name in core.GLOBAL_PER_TUNNEL]
    layout += [(name, 1) for _ in range(n_robots) for name in core.GLOBAL_PER_ROBOT]
    low, high = _field_bounds(layout, STATE_BOUNDS)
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
