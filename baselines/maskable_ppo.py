"""Train one shared MaskablePPO policy for every robot (parameter sharing) on the batched core.

CleanRL-style single file: the recipe's ``Config``, ``main(cfg)``, and flags::

    python baselines/maskable_ppo.py --timesteps 2000000 --out runs/mppo
    python baselines/maskable_ppo.py --quick --out runs/mppo_smoke      # a few hundred steps
    tunnel-marl train --recipe maskable_ppo --timesteps 1500000 --out runs/mppo   # the shipped policy

sb3-contrib's MaskablePPO with ``"MlpPolicy"``: the action masks of
``tunnel_marl.vec_env`` (``[1, 1]`` while a decision is pending, ``[1, 0]`` otherwise)
take the ignored YIELD out of every step without a decision, so only real decisions
carry gradient. Environment, reward scaling (grams -> kg), outputs (``model.zip``,
``config.json``, ``curve.csv``/``curve.png``, ``checkpoints/``, ``tb/``) and resume (``timesteps``
is the total budget) come from the shared driver :func:`tunnel_marl.training.driver.train`.

The recipe itself, its config with each default's reason, is
:class:`tunnel_marl.training.recipes.MaskablePPOConfig` (what ``tunnel-marl train --recipe maskable_ppo``
runs); this file is its CleanRL-style entry point.
"""

from __future__ import annotations

from tunnel_marl.training.recipes import RECIPES
from tunnel_marl.training.recipes import MaskablePPOConfig as Config

__all__ = ["Config", "main", "parse_args"]

RECIPE = RECIPES["maskable_ppo"]


def main(cfg: Config) -> str:
    """Train (or resume) and return the path of the final ``out/model.zip``."""
    return RECIPE.main(cfg)


def parse_args(argv: list[str] | None = None) -> Config:
    """A :class:`Config` from command-line flags (one per field; ``--quick`` for a smoke run)."""
    return RECIPE.parse_args(argv)


if __name__ == "__main__":   # bad settings, an unusable --out: one line on stderr, exit status 2
    import sys

    from tunnel_marl.cli import run_guarded

    sys.exit(run_guarded(lambda: print(main(parse_args())), "maskable_ppo.py"))
