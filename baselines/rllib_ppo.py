"""Train one shared PPO policy for every robot with RLlib, over the PettingZoo env.

CleanRL-style single file: the config, ``main(cfg)``, and flags::

    python baselines/rllib_ppo.py --iterations 200 --out runs/rllib_ppo
    python baselines/rllib_ppo.py --quick --out runs/rllib_smoke           # 2 tiny iterations
    python baselines/rllib_ppo.py --address HEAD:6379 --num-env-runners 8 --out runs/rllib_ppo
    tunnel-marl benchmark --out runs/bench --model runs/rllib_ppo/checkpoint

Multi-agent PPO (RLlib's new API stack) over ``tunnel_marl.parallel_env`` through RLlib's
``ParallelPettingZooEnv``, every robot mapped to one module (parameter sharing). The
module masks actions the way RLlib's action-masking RLModule does (observations become
``{"observations", "action_mask"}``), so robots with no decision pending give no gradient.
Sampling runs on ``num_env_runners`` Ray actors, on a local Ray or the cluster at
``--address``. The recipe itself, its config with each default's reason, the env wrapper,
the module, the training loop, checkpoints and resume, is
:mod:`tunnel_marl.training.rllib_ppo` (so it works from an installed wheel); this file is
its CleanRL-style entry point. ``out/checkpoint`` loads as a batched policy
(:func:`tunnel_marl.policies.learned.load_policy`) without unpickling code. Needs the
``ray`` extra.
"""

from __future__ import annotations

from tunnel_marl.training.driver import parse_args as _parse_args
from tunnel_marl.training.rllib_ppo import RLlibConfig as Config
from tunnel_marl.training.rllib_ppo import train

__all__ = ["Config", "main", "parse_args"]


def main(cfg: Config) -> str:
    """Train (or resume) and return the path of ``out/checkpoint``."""
    return str(train(cfg))


def parse_args(argv: list[str] | None = None) -> Config:
    """A :class:`Config` from command-line flags (one per field; ``--quick`` for a smoke run)."""
    return _parse_args(Config, argv, __doc__)


if __name__ == "__main__":   # bad settings, an unusable --out, an unreachable --address: one line, exit 2
    import sys

    from tunnel_marl.cli import run_guarded

    sys.exit(run_guarded(lambda: print(main(parse_args())), "rllib_ppo.py"))
