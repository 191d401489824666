"""Train one shared recurrent policy (sb3-contrib RecurrentPPO, ``"MlpLstmPolicy"``) for every robot.

CleanRL-style single file: the recipe's ``Config``, ``main(cfg)``, and flags::

    python baselines/recurrent_ppo.py --timesteps 2000000 --out runs/rppo
    python baselines/recurrent_ppo.py --quick --out runs/rppo_smoke     # a few hundred steps
    tunnel-marl train --recipe recurrent_ppo --timesteps 200000 --out runs/rppo

Why a memory: the paper's Adaptive rule is not a function of the current observation.
Each robot carries an entrance probability P_e, nudged after every trip, and an estimate
of the tunnel length built from its odometry, and those decide whether it rests. An LSTM
over each robot's own observation sequence can carry such quantities; the MLP recipes
see only the current observation (which holds the last length measurement and the last
outcome, but not their history). RecurrentPPO has no action masks, so, as in plain PPO,
the actions of robots without a pending decision are sampled, ignored by the
environment, and add gradient noise.

Layout of the data: each of the B*N slots has its own LSTM state; a rollout is
``n_steps`` consecutive steps of every slot (``n_steps x num_envs x n_robots`` samples).
RecurrentPPO stores it slot-major (each slot's ``n_steps`` steps contiguous) and cuts a
minibatch of ``batch_size`` *steps* (not sequences) from that order, split into
sequences at slot boundaries and episode starts, each sequence starting from the LSTM
state stored at collection. So ``n_steps`` bounds how far back gradients flow (truncated
backpropagation through time), and ``batch_size / n_steps`` is about the number of
whole slot sequences per minibatch. A tunnel's slots get an observation only at the
tunnel's decision events.
Environment, reward scaling, outputs and resume: :func:`tunnel_marl.training.driver.train`.

The recipe itself, its config with each default's reason, is
:class:`tunnel_marl.training.recipes.RecurrentPPOConfig` (what ``tunnel-marl train --recipe recurrent_ppo``
runs); this file is its CleanRL-style entry point.
"""

from __future__ import annotations

from tunnel_marl.training.recipes import RECIPES
from tunnel_marl.training.recipes import RecurrentPPOConfig as Config

__all__ = ["Config", "main", "parse_args"]

RECIPE = RECIPES["recurrent_ppo"]


def main(cfg: Config) -> str:
    """Train (or resume) and return the path of the final ``out/model.zip``."""
    return RECIPE.main(cfg)


def parse_args(argv: list[str] | None = None) -> Config:
    """A :class:`Config` from command-line flags (one per field; ``--quick`` for a smoke run)."""
    return RECIPE.parse_args(argv)


if __name__ == "__main__":   # bad settings, an unusable --out: one line on stderr, exit status 2
    import sys

    from tunnel_marl.cli import run_guarded

    sys.exit(run_guarded(lambda: print(main(parse_args())), "recurrent_ppo.py"))
