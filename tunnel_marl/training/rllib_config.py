"""The settings of the RLlib recipe ``rllib_ppo``, in a module of their own that needs no Ray, so that
:mod:`tunnel_marl.training.recipes` lists the recipe and ``tunnel-marl train`` checks its flags without
the ``ray`` extra (:mod:`tunnel_marl.training.rllib_ppo` trains it).

Contract: :class:`RLlibConfig` derives from :class:`~tunnel_marl.training.config.TrainingConfig` (the
settings of every recipe); :meth:`RLlibConfig.validate` raises a one-line ``ValueError`` naming the
first bad setting, with the checks the SB3 recipes use (:func:`~tunnel_marl.training.driver.check_int`,
:func:`~tunnel_marl.model.limits.check_real`, :func:`~tunnel_marl.model.limits.check_seed` with the
training bound, and the model parameters by :func:`~tunnel_marl.model.overrides.params_from_overrides`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from ..model.limits import MAX_ROBOTS, MAX_TRAINING_SEED, check_count, check_real, check_seed
from ..model.overrides import option, params_from_overrides
from .config import TrainingConfig
from .driver import check_int, check_layers

__all__ = ["RLlibConfig"]


@dataclass
class RLlibConfig(TrainingConfig):
    """Settings of one RLlib PPO run (multi-agent, one shared policy): the ``rllib_ppo`` recipe
    (:mod:`tunnel_marl.training.rllib_ppo`), whose sampling runs on Ray actors, locally or on the
    cluster at ``address``."""

    iterations: int = 200
    """PPO training iterations; each samples ``train_batch_size`` env steps and updates."""
    num_env_runners: int = 1
    """Remote sampling actors (0: sample in the driver); raise it on a cluster."""
    num_envs_per_env_runner: int = 1
    """Tunnels each env runner steps."""
    train_batch_size: int = 4000
    """Env steps per iteration (each step is one decision point of some robot, event-driven)."""
    minibatch_size: int = 500
    """SGD minibatch (agent steps)."""
    num_epochs: int = 10
    """PPO epochs per iteration."""
    lr: float = 3e-4
    """Adam step."""
    gamma: float = 0.999
    """High discount: grams come only at dumps, tens of decisions apart (as the SB3 recipes)."""
    lambda_: float = 0.95
    """GAE lambda."""
    clip_param: float = 0.2
    """PPO ratio clipping."""
    vf_loss_coeff: float = 0.5
    """Weight of the value loss."""
    entropy_coeff: float = 0.01
    """Entropy bonus keeps YIELD explored."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layers of the policy and value MLPs."""
    reward: str = "team"
    """``team`` or ``individual`` (the env's ``reward`` option)."""
    out: str = "runs/rllib_ppo"
    """Output directory (checkpoint/, config.json, curve.csv)."""
    checkpoint_every: int = 10
    """Iterations between checkpoints (and at the end)."""
    address: str = ""
    """Ray cluster to run on (HOST:PORT, ray://HOST:PORT or auto); empty: a local Ray."""

    RESUME_MAY_DIFFER: ClassVar[tuple[str, ...]] = (
        "iterations", "out", "checkpoint_every", "address", "num_env_runners", "progress", "trust_model")
    """The fields a resume may change: the budget, where and how often it is saved and shown, and where
    and on how many actors it samples. Every other field must be the run's (:mod:`.journal`)."""

    @classmethod
    def quick(cls, **kw: Any) -> RLlibConfig:
        """A tiny run for smoke tests: 2 iterations of 64 env steps on 10-minute trials, in the driver."""
        base: dict[str, Any] = {"iterations": 2, "num_env_runners": 0, "train_batch_size": 64,
                                "minibatch_size": 32, "num_epochs": 1, "hidden": (16,), "checkpoint_every": 1,
                                "param_overrides": {"trial_duration": 600.0}, "progress": False,
                                "out": "runs/rllib_ppo_quick"}
        base.update(kw)
        return cls(**base)

    def validate(self) -> None:
        """``ValueError`` naming the first bad setting."""
        for name, low in (("iterations", 1), ("num_env_runners", 0), ("num_envs_per_env_runner", 1),
                          ("train_batch_size", 2), ("minibatch_size", 1), ("num_epochs", 1),
                          ("checkpoint_every", 1)):
            check_int(name, getattr(self, name), low)
        check_count("n_robots", self.n_robots, MAX_ROBOTS)
        check_seed(self.seed, "seed", high=MAX_TRAINING_SEED)
        if self.seed + self.num_env_runners > MAX_TRAINING_SEED:   # env runner i seeds numpy with seed + i
            raise ValueError(f"seed + num_env_runners must be <= 2**32 - 1 (each env runner seeds numpy's "
                             f"generator with seed + its index), got {self.seed} + {self.num_env_runners}")
        if self.minibatch_size > self.train_batch_size:
            raise ValueError(f"minibatch_size={self.minibatch_size} must be <= train_batch_size="
                             f"{self.train_batch_size}")
        check_real("lr", self.lr, 0.0, None, low_open=True)
        check_real("gamma", self.gamma, 0.0, 1.0)
        check_real("lambda_", self.lambda_, 0.0, 1.0)
        check_real("clip_param", self.clip_param, 0.0, None, low_open=True)
        check_real("vf_loss_coeff", self.vf_loss_coeff, 0.0, None)
        check_real("entropy_coeff", self.entropy_coeff, 0.0, None)
        check_layers("hidden", self.hidden, empty=False)
        if self.reward not in ("team", "individual"):
            raise ValueError(f"reward must be team or individual, got {self.reward!r}")
        if not isinstance(self.param_overrides, dict):
            raise ValueError(f"param_overrides must be a dict, got {type(self.param_overrides).__name__}")
        params_from_overrides(self.param_overrides, set_by={"n_robots": option("n_robots", self.n_robots)})

    def env_config(self) -> dict[str, Any]:
        """Keyword arguments of :func:`tunnel_marl.parallel_env` for this run."""
        return {**self.param_overrides, "n_robots": self.n_robots, "reward": self.reward}
