"""Controllers behind one batched interface: the paper's scripted rules
(:mod:`tunnel_marl.policies.scripted`, re-exported here) and learned SB3 policies
(:mod:`tunnel_marl.policies.learned`, which needs the ``train`` extra to run a model)."""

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
