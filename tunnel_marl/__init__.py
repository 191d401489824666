"""tunnel-marl: robots excavating a narrow tunnel, as a multi-agent RL environment.

The dynamics live in :mod:`tunnel_marl.core` (numpy only); :func:`parallel_env` and
:func:`env` are PettingZoo adapters over it; :mod:`tunnel_marl.policies` holds the
paper's controllers as batched policies.
"""

from __future__ import annotations

from typing import Any

from .params import TunnelParams, make_params
from .spaces import OBS, OBS_DIM, OBS_FIELDS, Action, Decision, Mode, Outcome

__version__ = "0.1.0"

__all__ = [
    "TunnelParams", "make_params", "Action", "Decision", "Mode", "Outcome",
    "OBS", "OBS_DIM", "OBS_FIELDS", "parallel_env", "env", "__version__",
]


def parallel_env(**kwargs: Any):
    """PettingZoo ParallelEnv; keyword arguments are model parameters or env options."""
    from .env import parallel_env as _parallel_env

    return _parallel_env(**kwargs)


def env(**kwargs: Any):
    """PettingZoo AEC env (PettingZoo's conversion of :func:`parallel_env`)."""
    from .env import env as _env

    return _env(**kwargs)
