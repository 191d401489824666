"""Learned controllers, under the names the project has always given them: :func:`load_policy`
(:mod:`tunnel_marl.policies.load`, which chooses the loader of a model file) and the
Stable-Baselines3 side (:mod:`tunnel_marl.policies.sb3_model`: :class:`SB3Policy`, the one SB3
load :func:`load_model`, the safe-load tables) with the checks both loaders share
(:mod:`tunnel_marl.policies.network`).

Contract
--------
* Nothing is defined here: every name is the object of the module named above, so
  ``tunnel_marl.policies.learned.load_policy is tunnel_marl.policies.load.load_policy``.
* Importing this module needs neither torch nor SB3 (the ``train`` extra); the RLlib policy
  (:mod:`tunnel_marl.policies.rllib_policy`, which imports torch) is not imported with it.
* ``SB3PolicyState`` is :class:`~tunnel_marl.policies.network.NetworkPolicyState`, the state of
  every network policy, by the name it had when only SB3 models were loaded.
"""

from __future__ import annotations

from .load import load_policy
from .network import NetworkPolicyState, check_load_args, check_weights
from .sb3_model import (
    ALGORITHM_CLASSES,
    MOVED_MODULES,
    POLICY_KWARG_CLASSES,
    SB3Policy,
    algorithm_class,
    load_model,
    load_sb3_policy,
    safe_custom_objects,
    saved_algorithm,
)

SB3PolicyState = NetworkPolicyState
"""The state of an :class:`SB3Policy` (module docstring)."""

__all__ = ["ALGORITHM_CLASSES", "MOVED_MODULES", "POLICY_KWARG_CLASSES", "SB3Policy", "SB3PolicyState",
           "algorithm_class", "check_load_args", "check_weights", "load_model", "load_policy",
           "load_sb3_policy", "safe_custom_objects", "saved_algorithm"]
