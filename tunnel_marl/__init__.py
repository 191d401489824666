"""tunnel-marl: robots excavating a narrow tunnel, as a multi-agent RL environment.

The dynamics live in :mod:`tunnel_marl.model.core` (a numba kernel, compiled on first use and
cached on disk; importing this package compiles nothing); :func:`parallel_env` and
:func:`env` are PettingZoo adapters over it (module :mod:`tunnel_marl.envs.pettingzoo_env`, named
apart from the function ``env`` so that importing the module never rebinds it),
:func:`vec_env` a Stable-Baselines3 one (imported lazily: it needs the ``train`` extra);
:mod:`tunnel_marl.policies` holds the paper's controllers as batched policies, and
:func:`load_policy` loads a trained model (:func:`tunnel_marl.policies.load.load_policy`,
imported when called, so ``import tunnel_marl`` needs neither torch nor SB3). The subpackages
are attributes of the package once imported, and on first access too
(``tunnel_marl.policies.learned`` after a bare ``import tunnel_marl``).

The subpackages are layers; each imports only from the layers below it (checked by
``tests/test_layering.py``): :mod:`~tunnel_marl.util` (output files, docstrings) <
:mod:`~tunnel_marl.model` (parameters, spaces, random streams, the compiled core and its
reference) < :mod:`~tunnel_marl.envs` (PettingZoo and SB3 adapters, rendering) <
:mod:`~tunnel_marl.policies` (scripted and learned controllers) < :mod:`~tunnel_marl.evaluation`
(the evaluation loop, metrics, the paper's findings, the policy benchmark) <
:mod:`~tunnel_marl.training` (the SB3 driver and its recipes) < :mod:`~tunnel_marl.perf`
(throughput measurements) < :mod:`tunnel_marl.cli` and :mod:`tunnel_marl.reproduce` (the
commands; ``reproduce`` alone imports the experiment scripts, lazily).
"""

from __future__ import annotations

import importlib
from typing import Any

from ._version import __version__
from .model.params import TunnelParams, make_params
from .model.spaces import OBS, OBS_DIM, OBS_FIELDS, Action, Decision, Mode, Outcome

__all__ = [
    "TunnelParams", "make_params", "Action", "Decision", "Mode", "Outcome",
    "OBS", "OBS_DIM", "OBS_FIELDS", "parallel_env", "env", "vec_env", "load_policy", "__version__",
]
SUBPACKAGES: tuple[str, ...] = ("util", "model", "envs", "policies", "evaluation", "training", "perf")
"""The layers (module docstring), imported on first access as attributes of the package."""


def parallel_env(**kwargs: Any):
    """PettingZoo ParallelEnv; keyword arguments are model parameters or env options."""
    from .envs.pettingzoo_env import parallel_env as _parallel_env

    return _parallel_env(**kwargs)


def env(**kwargs: Any):
    """PettingZoo AEC env (PettingZoo's conversion of :func:`parallel_env`)."""
    from .envs.pettingzoo_env import env as _env

    return _env(**kwargs)


def vec_env(num_envs: int = 1, **kwargs: Any):
    """Stable-Baselines3 VecEnv of ``num_envs`` tunnels x N robots (needs the ``train`` extra).

    Keyword arguments are model parameters or the options ``params``, ``reward`` and
    ``render_mode``; see :mod:`tunnel_marl.envs.sb3_vec_env`.
    """
    from .envs.sb3_vec_env import make_vec_env

    return make_vec_env(num_envs=num_envs, **kwargs)


def load_policy(path: Any, deterministic: bool | None = None, trust: bool = False):
    """A trained model zip or RLlib checkpoint as a batched policy, read without running its code
    unless ``trust`` (:func:`tunnel_marl.policies.load.load_policy`; an SB3 zip needs the ``train``
    extra)."""
    from .policies.load import load_policy as _load_policy

    return _load_policy(path, deterministic=deterministic, trust=trust)


def __getattr__(name: str) -> Any:
    """``tunnel_marl.<subpackage>`` without importing it first (PEP 562)."""
    if name in SUBPACKAGES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
