"""Train one shared plain-PPO policy for every robot (parameter sharing), without action masks.

CleanRL-style single file: the recipe's ``Config``, ``main(cfg)``, and flags::

    python baselines/ppo.py --timesteps 2000000 --out runs/ppo
    python baselines/ppo.py --quick --out runs/ppo_smoke                # a few hundred steps
    tunnel-marl train --recipe ppo --timesteps 200000 --out runs/ppo

Stable-Baselines3's PPO with ``"MlpPolicy"`` sees no masks. Every VecEnv step asks all
B*N slots for an action, but only the robots with a decision pending act; on the other
steps the environment ignores the action (with 3 robots, most of the slot-steps). PPO
still samples and trains on those ignored actions: their log-probabilities get gradient
from advantages they did not cause, which only adds noise (and the entropy bonus keeps
pushing them towards 50/50), so plain PPO learns slower than MaskablePPO from the same
samples. It is the baseline that shows what the masks buy. The hyperparameters are
MaskablePPO's, so the two recipes differ only by masking. Environment, reward scaling,
outputs and resume: :func:`tunnel_marl.training.driver.train`.

The recipe itself, its config with each default's reason, is
:class:`tunnel_marl.training.recipes.PPOConfig` (what ``tunnel-marl train --recipe ppo``
runs); this file is its CleanRL-style entry point.
"""

from __future__ import annotations

from tunnel_marl.training.recipes import RECIPES
from tunnel_marl.training.recipes import PPOConfig as Config

__all__ = ["Config", "main", "parse_args"]

RECIPE = RECIPES["ppo"]


def main(cfg: Config) -> str:
    """Train (or resume) and return the path of the final ``out/model.zip``."""
    return RECIPE.main(cfg)


def parse_args(argv: list[str] | None = None) -> Config:
    """A :class:`Config` from command-line flags (one per field; ``--quick`` for a smoke run)."""
    return RECIPE.parse_args(argv)


if __name__ == "__main__":   # bad settings, an unusable --out: one line on stderr, exit status 2
    import sys

    from tunnel_marl.cli import run_guarded

    sys.exit(run_guarded(lambda: print(main(parse_args())), "ppo.py"))
