"""Controllers behind one batched interface (:mod:`tunnel_marl.policies.base`).

* The paper's scripted rules, each in its module with its compiled form
  (:mod:`~tunnel_marl.policies.fixed`, :mod:`~tunnel_marl.policies.adaptive`; the compiled trial
  loop in :mod:`~tunnel_marl.policies.compiled`), listed once in
  :mod:`~tunnel_marl.policies.registry`.
* Learned ones with a compiled form: :class:`~tunnel_marl.policies.mlp.MLPPolicy`, a small
  network (or, with no hidden layer, a logistic policy) whose parameters are plain arrays, run
  inside the compiled trial loop and stored as JSON (:func:`~tunnel_marl.policies.mlp.load_mlp`);
  the evolution-strategies trainer searches it, and trained SB3 networks export into it.
* Learned ones through torch, network policies (:mod:`tunnel_marl.policies.network`) loaded from a model file
  by :func:`tunnel_marl.policies.load.load_policy`: SB3 zips (:mod:`tunnel_marl.policies.sb3_model`,
  which needs the ``train`` extra to run a model) and RLlib checkpoints
  (:mod:`tunnel_marl.policies.rllib_policy`, which needs torch); :mod:`tunnel_marl.policies.learned`
  holds their names in one place, and :mod:`tunnel_marl.policies.catalog` the policies that
  ``benchmark`` and ``render`` run by name. Those modules are imported on first access
  (``tunnel_marl.policies.learned``), not with this package.
"""

import importlib
from typing import Any

from .adaptive import Adaptive
from .base import Policy, ScriptedState, contact_pending, entry_pending, scripted_state
from .compiled import CompiledRule
from .fixed import Active, Lorenz, RandomPolicy, Reversal
from .mlp import MLPPolicy, load_mlp
from .registry import POLICY_NAMES, REGISTRY, make_policy

__all__ = [
    "Policy", "Active", "Reversal", "Adaptive", "Lorenz", "RandomPolicy", "ScriptedState",
    "CompiledRule", "make_policy", "POLICY_NAMES", "REGISTRY", "entry_pending", "contact_pending",
    "scripted_state", "MLPPolicy", "load_mlp",
]

LAZY_SUBMODULES: tuple[str, ...] = ("catalog", "learned", "load", "network", "rllib_policy", "sb3_model")
"""Modules of this package imported on first access as its attributes."""


def __getattr__(name: str) -> Any:
    """``tunnel_marl.policies.learned`` (or another of :data:`LAZY_SUBMODULES`) without importing it
    first (PEP 562)."""
    if name in LAZY_SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
