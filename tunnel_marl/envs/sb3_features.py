"""A features extractor that brings the local observation to O(1) inside the network.

The observation keeps its physical units (counters in trips, lengths in BL), which is what
the PettingZoo env documents and the scripted controllers read. A network, though, learns
badly from inputs of order 100 beside one-hot flags: :class:`ScaledObservation` multiplies
the observation by the fixed vector :func:`observation_scale` (counters / 100, lengths /
10, everything else x 1) before the MLP or LSTM. The scale is part of the saved model, so
a trained policy takes the env's observation as it is.

Imports torch and SB3 at module level: import it only when the ``train`` extra is
installed (the training driver does so lazily).
"""

from __future__ import annotations

import gymnasium
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from ..model.spaces import COUNTER_SCALE, LENGTH_SCALE, OBS_DIM, observation_scale

__all__ = ["ScaledObservation", "observation_scale", "COUNTER_SCALE", "LENGTH_SCALE"]

class ScaledObservation(BaseFeaturesExtractor):
    """Features = observation x :func:`observation_scale` (no learned weights)."""

    def __init__(self, observation_space: gymnasium.spaces.Box) -> None:
        if observation_space.shape != (OBS_DIM,):
            raise ValueError(f"ScaledObservation needs a ({OBS_DIM},) observation space, "
                             f"got {observation_space.shape}")
        super().__init__(observation_space, OBS_DIM)
        self.register_buffer("scale", torch.as_tensor(observation_scale()))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return observations.float() * self.scale
