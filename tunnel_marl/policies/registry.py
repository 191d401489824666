"""The one list of controllers: name -> class. Every list of controller names (the command line,
the benchmark, the figures' colours) reads :data:`REGISTRY` or :data:`POLICY_NAMES`.

A new controller is written in its own module (its Python ``act`` and, for a compiled one, its
rule: :mod:`tunnel_marl.policies.compiled`) plus one line here.
"""

from __future__ import annotations

import inspect
from typing import Any

from .adaptive import Adaptive
from .base import Policy
from .fixed import Active, Lorenz, RandomPolicy, Reversal

__all__ = ["REGISTRY", "POLICY_NAMES", "make_policy"]

REGISTRY: dict[str, type] = {
    "active": Active,
    "reversal": Reversal,
    "adaptive": Adaptive,
    "lorenz": Lorenz,
    "random": RandomPolicy,
}
"""Controller name -> class (each class's ``name`` attribute is its key)."""
POLICY_NAMES: tuple[str, ...] = tuple(REGISTRY)
assert all(cls.name == name for name, cls in REGISTRY.items())


def make_policy(name: str, **kwargs: Any) -> Policy:
    """Build a controller by name; ValueError for an unknown name or a bad argument."""
    key = str(name).strip().lower()
    if key not in REGISTRY:
        raise ValueError(f"unknown policy {name!r}; allowed: {', '.join(POLICY_NAMES)}")
    cls = REGISTRY[key]
    allowed = tuple(inspect.signature(cls).parameters)
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise ValueError(f"unknown argument(s) {', '.join(unknown)} for policy {key!r}; "
                         f"allowed: {', '.join(allowed) if allowed else '(none)'}")
    return cls(**kwargs)
