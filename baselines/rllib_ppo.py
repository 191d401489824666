"""Train one shared PPO policy for every robot with RLlib, over the PettingZoo env.

CleanRL-style single file: the config below, ``main(cfg)``, and flags::

    python baselines/rllib_ppo.py --iterations 200 --out runs/rllib_ppo
    python baselines/rllib_ppo.py --quick --out runs/rllib_smoke           # 2 tiny iterations
    python baselines/rllib_ppo.py --address HEAD:6379 --num-env-runners 8 --out runs/rllib_ppo
    tunnel-marl benchmark --out runs/bench --model runs/rllib_ppo/checkpoint

Multi-agent PPO (RLlib's new API stack) over ``tunnel_marl.parallel_env`` through RLlib's
``ParallelPettingZooEnv``, every robot mapped to one module (parameter sharing). The
module masks actions the way RLlib's action-masking RLModule does (observations become
``{"observations", "action_mask"}``), so robots with no decision pending give no gradient.
Sampling runs on ``num_env_runners`` Ray actors, on a local Ray or the cluster at
``--address``. Everything reusable lives in :mod:`tunnel_marl.rllib_ppo` (env wrapper,
module, training loop, checkpoint and resume); ``out/checkpoint`` loads as a batched
policy (:func:`tunnel_marl.learned.load_policy`) without unpickling code. Needs the
``ray`` extra.
"""

from __future__ import annotations

from dataclasses import dataclass

from tunnel_marl.rllib_ppo import RLlibConfig, train
from tunnel_marl.training import parse_args as _parse_args

__all__ = ["Config", "main", "parse_args"]


@dataclass
class Config(RLlibConfig):
    """Settings of one RLlib PPO run: the defaults of :class:`tunnel_marl.rllib_ppo.RLlibConfig`
    (each with its reason there): 4000 env steps per iteration, minibatches of 500, 10 epochs,
    lr 3e-4, gamma 0.999, GAE lambda 0.95, clip 0.2, entropy 0.01, tanh MLPs of (64, 64) on the
    scaled observation, team reward in kg, one env runner."""

    out: str = "runs/rllib_ppo"
    """Output directory (checkpoint/, config.json, curve.csv)."""


def main(cfg: Config) -> str:
    """Train (or resume) and return the path of ``out/checkpoint``."""
    return str(train(cfg))


def parse_args(argv: list[str] | None = None) -> Config:
    """A :class:`Config` from command-line flags (one per field; ``--quick`` for a smoke run)."""
    return _parse_args(Config, argv, __doc__)


if __name__ == "__main__":
    import sys

    try:
        print(main(parse_args()))
    except ValueError as exc:   # bad settings, an unreachable --address: one line, no traceback
        print(f"rllib_ppo.py: error: {exc}", file=sys.stderr)
        sys.exit(2)
