"""Controllers behind one batched interface: the paper's scripted rules
(:mod:`tunnel_marl.policies.scripted`, re-exported here) and learned ones, network policies
(:mod:`tunnel_marl.policies.network`) loaded from a model file by
:func:`tunnel_marl.policies.load.load_policy`: SB3 zips (:mod:`tunnel_marl.policies.sb3_model`,
which needs the ``train`` extra to run a model) and RLlib checkpoints
(:mod:`tunnel_marl.policies.rllib_policy`, which needs torch); :mod:`tunnel_marl.policies.learned`
holds their names in one place, and :mod:`tunnel_marl.policies.catalog` the policies that
``benchmark`` and ``render`` run by name. Those modules are imported on first access
(``tunnel_marl.policies.learned``), not with this package."""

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

LAZY_SUBMODULES: tuple[str, ...] = ("catalog", "learned", "load", "network", "rllib_policy", "sb3_model")
"""Modules of this package imported on first access as its attributes."""


def __getattr__(name: str) -> Any:
    """``tunnel_marl.policies.learned`` (or another of :data:`LAZY_SUBMODULES`) without importing it
    first (PEP 562)."""
    if name in LAZY_SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
