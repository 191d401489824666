"""Controllers behind one batched interface: the paper's scripted rules
(:mod:`tunnel_marl.policies.scripted`, re-exported here) and learned SB3 policies
(:mod:`tunnel_marl.policies.learned`, which needs the ``train`` extra to run a model) and
RLlib ones (:mod:`tunnel_marl.policies.rllib_policy`, which needs torch). Those two are
imported on first access (``tunnel_marl.policies.learned``), not with this package."""

import importlib
from typing import Any

from .scripted import (
    POLICY_NAMES,
    Active,
    Adaptive,
    AdaptiveState,
    ControllerKind,
    Lorenz,
    Policy,
    RandomPolicy,
    Reversal,
    ScriptedState,
    contact_pending,
    entry_pending,
    make_policy,
    scripted_state,
)

__all__ = [
    "Policy", "Active", "Reversal", "Adaptive", "Lorenz", "RandomPolicy",
    "ScriptedState", "AdaptiveState", "ControllerKind", "make_policy", "POLICY_NAMES",
    "entry_pending", "contact_pending", "scripted_state",
]

LAZY_SUBMODULES: tuple[str, ...] = ("learned", "rllib_policy")
"""Modules of this package imported on first access as its attributes."""


def __getattr__(name: str) -> Any:
    """``tunnel_marl.policies.learned`` (or ``rllib_policy``) without importing it first (PEP 562)."""
    if name in LAZY_SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
