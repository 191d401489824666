"""Controllers behind one batched interface (:mod:`tunnel_marl.policies.base`): the paper's
scripted rules, each in its module with its compiled form (:mod:`~tunnel_marl.policies.fixed`,
:mod:`~tunnel_marl.policies.adaptive`; the compiled trial loop in
:mod:`~tunnel_marl.policies.compiled`), listed once in :mod:`~tunnel_marl.policies.registry`, and
learned policies (:mod:`tunnel_marl.policies.learned`, which needs the ``train`` extra to run a model)."""

from .adaptive import Adaptive
from .base import Policy, ScriptedState, contact_pending, entry_pending, scripted_state
from .compiled import CompiledRule
from .fixed import Active, Lorenz, RandomPolicy, Reversal
from .registry import POLICY_NAMES, REGISTRY, make_policy

__all__ = [
    "Policy", "Active", "Reversal", "Adaptive", "Lorenz", "RandomPolicy", "ScriptedState",
    "CompiledRule", "make_policy", "POLICY_NAMES", "REGISTRY", "entry_pending", "contact_pending",
    "scripted_state",
]
