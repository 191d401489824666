"""The MaskablePPO policy of the symmetry-breaking methods: decentralised actors, optional central critic.

:class:`TunnelPolicy` is sb3-contrib's ``MaskableActorCriticPolicy`` with its MLP extractor
replaced by :class:`SplitNetworks`, configured by an
:class:`~tunnel_marl.envs.sb3_inputs.InputLayout` passed as ``policy_kwargs["inputs"]`` (a
plain dict, stored readably in the model file, so that a safe load rebuilds it without
unpickling anything):

* the row (:mod:`tunnel_marl.envs.sb3_inputs`) is scaled to O(1) by ``layout.scale()``;
* the actor reads the first ``layout.actor_dim`` columns only (the local observation and
  the robot's latent): it never sees the global state, so each robot acts on its own
  senses. With ``n_heads > 1`` there is one actor MLP per robot index, and the actor's
  output is the concatenation of ``onehot_k * mlp_k(x)``: only robot k's network is
  non-zero for robot k, and the shared linear action layer on top of it is, block by
  block, a separate output layer per robot (heterogeneous agents, no shared weights but
  the two output biases);
* the critic reads the whole row (with ``central_critic``, the tunnel's global state:
  centralised training with decentralised execution, as in MAPPO) through one MLP.

Imports torch and SB3 at module level: import it only with the ``train`` extra.
"""

from __future__ import annotations

from typing import Any

import torch
from sb3_contrib.common.maskable.policies import MaskableActorCriticPolicy
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from .sb3_inputs import InputLayout

__all__ = ["SplitNetworks", "TunnelPolicy"]


def _mlp(n_in: int, arch: list[int], activation: type[nn.Module]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in arch:
        layers += [nn.Linear(n_in, h), activation()]
        n_in = h
    return nn.Sequential(*layers)


class SplitNetworks(nn.Module):
    """Actor and critic bodies of :class:`TunnelPolicy` (module docstring); SB3's ``MlpExtractor`` API."""

    def __init__(self, layout: InputLayout, net_arch: list[int], activation_fn: type[nn.Module]) -> None:
        super().__init__()
        if not net_arch:
            raise ValueError("TunnelPolicy needs at least one hidden layer (net_arch)")
        self.layout = layout
        self.register_buffer("scale", torch.as_tensor(layout.scale()))
        self.actors = nn.ModuleList(_mlp(layout.actor_dim, net_arch, activation_fn)
                                    for _ in range(layout.n_heads))
        self.critic = _mlp(layout.width, net_arch, activation_fn)
        self.latent_dim_pi = net_arch[-1] * layout.n_heads
        self.latent_dim_vf = net_arch[-1]
        self._ids = slice(layout.actor_dim, layout.actor_dim + layout.id_dim)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        x = features.float() * self.scale
        own = x[:, :self.layout.actor_dim]
        if self.layout.n_heads == 1:
            return self.actors[0](own)
        ids = x[:, self._ids]
        return torch.cat([ids[:, k:k + 1] * actor(own) for k, actor in enumerate(self.actors)], dim=1)

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        return self.critic(features.float() * self.scale)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)


class TunnelPolicy(MaskableActorCriticPolicy):
    """``MaskableActorCriticPolicy`` with :class:`SplitNetworks` (``inputs``: an InputLayout as a dict)."""

    def __init__(self, *args: Any, inputs: dict[str, Any] | None = None, **kwargs: Any) -> None:
        self.layout = InputLayout.from_dict(inputs or {})
        kwargs["features_extractor_class"] = FlattenExtractor
        super().__init__(*args, **kwargs)

    def _build_mlp_extractor(self) -> None:
        arch = self.net_arch if isinstance(self.net_arch, list) else list(self.net_arch.get("pi", []))
        if self.features_dim != self.layout.width:
            raise ValueError(f"the observation has {self.features_dim} columns, the input layout "
                             f"{self.layout.width}")
        self.mlp_extractor = SplitNetworks(self.layout, list(arch), self.activation_fn).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["inputs"] = self.layout.to_dict()
        return data
