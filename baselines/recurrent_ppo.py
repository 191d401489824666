"""Train one shared recurrent policy (sb3-contrib RecurrentPPO, ``"MlpLstmPolicy"``) for every robot.

CleanRL-style single file: the config below, ``main(cfg)``, and flags::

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
tunnel's decision events (a 3-h trial is about 700 steps, a 10-minute one about 25).
Environment, reward scaling, outputs and resume: :func:`tunnel_marl.training.train`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from tunnel_marl.training import CHECKPOINT_PREFIX, REWARD_SCALE, RecipeConfig, latest_checkpoint, train
from tunnel_marl.training import parse_args as _parse_args

__all__ = ["ALGO", "CHECKPOINT_PREFIX", "REWARD_SCALE", "Config", "latest_checkpoint", "main", "parse_args"]

ALGO = "recurrent_ppo"


@dataclass
class Config(RecipeConfig):
    """Settings of one RecurrentPPO run (each default that differs from RecipeConfig's gives its reason)."""

    n_steps: int = 128
    """BPTT window: 128 steps of a slot are about 30 minutes of a 3-h trial (~700 steps), several trips."""
    batch_size: int = 1024
    """Steps per minibatch (not sequences): ~8 whole 128-step slot sequences; divides 128 x 16 x N, any N."""
    n_epochs: int = 5
    """Half the MLP recipes' 10: every epoch re-runs the LSTM over all sequences, the dominant cost."""
    net_arch: tuple[int, ...] = (64,)
    """One layer on top of the LSTM, which already supplies a lstm_hidden_size-dim feature."""
    lstm_hidden_size: int = 64
    """LSTM units; SB3's 256 is far more than the few numbers per robot (P_e, a length estimate) to carry."""
    n_lstm_layers: int = 1
    """Stacked LSTM layers; one suffices for slowly updated running estimates."""
    enable_critic_lstm: bool = True
    """A separate LSTM for the value: the return also depends on history (how long the tunnel has grown)."""
    shared_lstm: bool = False
    """Share the actor's LSTM with the critic (exclusive with enable_critic_lstm); off, as in SB3."""
    out: str = "runs/recurrent_ppo"
    """Output directory (model.zip, config.json, curve.csv, curve.png, checkpoints/, tb/)."""

    QUICK = dict(lstm_hidden_size=8)

    def policy_kwargs(self) -> dict[str, Any]:
        """``net_arch`` plus the LSTM settings of ``MlpLstmPolicy``."""
        return {**super().policy_kwargs(), "lstm_hidden_size": self.lstm_hidden_size,
                "n_lstm_layers": self.n_lstm_layers, "enable_critic_lstm": self.enable_critic_lstm,
                "shared_lstm": self.shared_lstm}

    def validate(self) -> None:
        super().validate()
        for name in ("lstm_hidden_size", "n_lstm_layers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.shared_lstm and self.enable_critic_lstm:
            raise ValueError("shared_lstm and enable_critic_lstm exclude each other: set one of them False")


def main(cfg: Config) -> str:
    """Train (or resume) and return the path of the final ``out/model.zip``."""
    return train(cfg, ALGO)


def parse_args(argv: list[str] | None = None) -> Config:
    """A :class:`Config` from command-line flags (one per field; ``--quick`` for a smoke run)."""
    return _parse_args(Config, argv, __doc__)


if __name__ == "__main__":
    print(main(parse_args()))
