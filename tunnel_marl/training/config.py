"""The settings every training recipe has, whatever trains it: :class:`TrainingConfig`.

Contract: :class:`TrainingConfig` holds the fields that ``tunnel-marl train`` gives every recipe
through its shared flags (``--robots``, ``--seed``, ``--param``, ``--trust-model``) and its own
(``--out``, ``--no-progress``), and that the run journal (:mod:`tunnel_marl.training.journal`)
reads (``out``, ``trust_model``). The SB3 recipes' :class:`~tunnel_marl.training.driver.RecipeConfig`
and RLlib's :class:`~tunnel_marl.training.rllib_config.RLlibConfig` derive from it, so these
fields come first in every recipe's config; a recipe redeclares a field to give it its own
default (each its ``out``). Importing this module needs neither SB3 nor Ray.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["TRAIN_SEED_BASE", "TrainingConfig", "training_stream_seed"]

TRAIN_SEED_BASE = 10_000
"""Every trainer's own trials draw from model seeds of at least this: disjoint from the benchmark's
and the experiments' seeds (all below it)."""


def training_stream_seed(seed: int, index: int, tag: int) -> int:
    """The model seed (>= :data:`TRAIN_SEED_BASE`) of the trials numbered ``index`` (a generation, a
    group of tunnels) of a run of ``seed``, for the trainer named by ``tag``: distinct per (seed,
    index, tag) but for a 2^-62 chance."""
    state = np.random.SeedSequence([int(seed), int(index), int(tag)]).generate_state(2, np.uint32)
    return TRAIN_SEED_BASE + (int(state[0]) << 31 | int(state[1]) >> 1) % (2**62)


@dataclass
class TrainingConfig:
    """Settings of a training run that every recipe shares (module docstring)."""

    n_robots: int = 3
    """Robots per tunnel (the paper's 3); all share one policy."""
    seed: int = 0
    """Seed of the run: the networks' initialisation, the tunnels' generators and the sampling."""
    param_overrides: dict[str, Any] = field(default_factory=dict)
    """Model parameter overrides (TunnelParams fields), e.g. ``{"trial_duration": 1800}``."""
    out: str = "runs/train"
    """Output directory (the recipe's files; a rerun resumes the run in it)."""
    progress: bool = True
    """Show the run's progress (the SB3 recipes: a tqdm bar of timesteps; rllib_ppo: a line per
    iteration)."""
    trust_model: bool = False
    """Resume checkpoints in ``out`` that this run did not record (another program's, an older version's,
    or changed since) with SB3's or RLlib's own loading, which runs code stored in them: only for files
    you trust."""
