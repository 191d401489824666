"""Train one shared MaskablePPO policy for every robot (parameter sharing) on the batched core.

CleanRL-style single file: the config below, ``main(cfg)``, and flags::

    python baselines/maskable_ppo.py --timesteps 2000000 --out runs/mppo
    python baselines/maskable_ppo.py --quick --out runs/mppo_smoke      # a few hundred steps
    tunnel-marl train --recipe maskable_ppo --timesteps 1500000 --out runs/mppo   # the shipped policy

sb3-contrib's MaskablePPO with ``"MlpPolicy"``: the action masks of
``tunnel_marl.vec_env`` (``[1, 1]`` while a decision is pending, ``[1, 0]`` otherwise)
take the ignored YIELD out of every step without a decision, so only real decisions
carry gradient. Environment, reward scaling (grams -> kg), outputs (``model.zip``,
``config.json``, ``curve.csv``/``curve.png``, ``checkpoints/``, ``tb/``) and resume (``timesteps``
is the total budget) come from the shared driver :func:`tunnel_marl.training.train`.
"""

from __future__ import annotations

from dataclasses import dataclass

from tunnel_marl.training import CHECKPOINT_PREFIX, REWARD_SCALE, RecipeConfig, latest_checkpoint, train
from tunnel_marl.training import parse_args as _parse_args

__all__ = ["ALGO", "CHECKPOINT_PREFIX", "REWARD_SCALE", "Config", "latest_checkpoint", "main", "parse_args"]

ALGO = "maskable_ppo"


@dataclass
class Config(RecipeConfig):
    """Settings of one MaskablePPO training run.

    The shared defaults of :class:`~tunnel_marl.training.RecipeConfig` are this recipe's
    (each with its reason there): 16 tunnels x 3 robots, ``n_steps=64`` (a 3072-sample
    rollout), ``batch_size=512``, 10 epochs, ``learning_rate=3e-4``, ``gamma=0.999``,
    ``gae_lambda=0.95``, ``clip_range=0.2``, ``ent_coef=0.01``, ``net_arch=(64, 64)``,
    the observation scaled to O(1) inside the network, a learning rate decaying linearly to
    0, and the best of the checkpoints on 48 held-out trials copied to ``best.zip``.

    What was measured before fixing them, on the model's earlier calibration (48 trials of
    3 h, seed 999, deterministic actions): scaling the observation gave 1855 ± 9 g against
    1846 ± 7 g without it at 0.75M steps; at a constant learning rate a 2M-step run peaked
    near 1M steps (1850 ± 9 g) and ended at 1822 ± 9 g; with the linear decay a 1.5M-step
    run also peaked before 1M steps and ended lower, hence the selection.
    ``tunnel_marl/data/shipped_policy.zip`` is the ``best.zip`` of
    ``tunnel-marl train --recipe maskable_ppo --timesteps 1500000 --out DIR --seed 0`` on the
    current defaults (docs/training/maskable_ppo: its curve, config and selection; best
    checkpoint at 0.7M steps, 2974 ± 18 g on the selection trials; later checkpoints fall
    to 2702 ± 44 g at 1.5M).
    """

    out: str = "runs/maskable_ppo"
    """Output directory (model.zip, config.json, curve.csv, curve.png, checkpoints/, tb/)."""


def main(cfg: Config) -> str:
    """Train (or resume) and return the path of the final ``out/model.zip``."""
    return train(cfg, ALGO)


def parse_args(argv: list[str] | None = None) -> Config:
    """A :class:`Config` from command-line flags (one per field; ``--quick`` for a smoke run)."""
    return _parse_args(Config, argv, __doc__)


if __name__ == "__main__":
    print(main(parse_args()))
