"""One entry for a model file: :func:`load_policy` chooses the loader of what the path holds.

Contract
--------
* A ``.json`` file is a compiled network policy (:func:`tunnel_marl.policies.mlp.load_mlp`, an
  :class:`~tunnel_marl.policies.mlp.MLPPolicy`, which needs neither torch nor SB3).
* A directory is an RLlib checkpoint
  (:func:`tunnel_marl.policies.rllib_policy.load_rllib_policy`, an
  :class:`~tunnel_marl.policies.rllib_policy.RLlibPolicy`; that module, and torch with it, is
  imported only then); anything else is read as a Stable-Baselines3 zip
  (:func:`tunnel_marl.policies.sb3_model.load_sb3_policy`, an
  :class:`~tunnel_marl.policies.sb3_model.SB3Policy`). Both are
  :class:`~tunnel_marl.policies.network.NetworkPolicy` objects, batched policies that
  ``evaluate`` runs.
* Model files are data: neither loader runs code of the file unless ``trust=True``; both
  check the weights. A bad argument, a missing path or a file neither loader reads is a
  one-line ``ValueError`` naming it.
* Importing this module needs neither torch nor SB3 (``tunnel_marl.load_policy`` imports it
  when called); loading an SB3 zip without the ``train`` extra is a one-line ``ValueError``
  saying what to install.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .mlp import load_mlp
from .network import check_load_args
from .sb3_model import load_sb3_policy

__all__ = ["load_policy"]


def load_policy(path: str | Path, deterministic: bool | None = None, trust: bool = False) -> Any:
    """The model at ``path`` as a batched policy: a ``.json`` network policy as an ``MLPPolicy``
    (``deterministic`` True or False overrides its sampling), an SB3 zip as an ``SB3Policy`` named
    ``learned:<stem>``, an RLlib checkpoint directory as an ``RLlibPolicy`` named ``rllib:<run>``
    (module docstring).

    ``deterministic=False`` samples actions (reproducibly under ``initial_state``'s seed); None
    (the default) acts as the model was trained to (argmax, or sampling for an SB3
    ``TunnelPolicy`` trained with ``sample_actions``; argmax for an RLlib network).
    ``trust=True`` lets the framework unpickle the file, which runs any code it holds.
    """
    p = check_load_args(path, deterministic, trust)
    if p.suffix.lower() == ".json" and p.is_file():
        policy = load_mlp(p)
        if deterministic is not None:
            policy.sample = not deterministic
        return policy
    if p.is_dir():
        from .rllib_policy import load_rllib_policy  # imports torch

        return load_rllib_policy(p, deterministic=deterministic, trust=trust)
    return load_sb3_policy(p, deterministic=deterministic, trust=trust)
