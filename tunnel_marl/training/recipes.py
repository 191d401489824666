"""The training recipes ``tunnel-marl train --recipe NAME`` runs, importable from the installed package.

Contract
--------
* A recipe is a config dataclass, whose defaults are the recipe's, each with its reason,
  and the trainer that runs it. :data:`RECIPES` maps each name to its :class:`Recipe`;
  :func:`get_recipe` looks one up (``ValueError`` for an unknown name).
* The SB3 recipes (``maskable_ppo``, ``ppo``, ``recurrent_ppo``) subclass
  :class:`~tunnel_marl.training.driver.RecipeConfig` and train with the driver
  :func:`~tunnel_marl.training.driver.train` (the ``train`` extra); ``rllib_ppo``'s config is
  :class:`~tunnel_marl.training.rllib_config.RLlibConfig`, trained by
  :func:`tunnel_marl.training.rllib_ppo.train` (the ``ray`` extra). Importing this module
  needs neither: each trainer is imported when it runs, and
  :meth:`Recipe.check_dependencies` says in one line what is missing.
* Every field of a recipe's config is a flag of ``tunnel-marl train --recipe NAME``; the
  recipe's :attr:`Recipe.budget` field (``timesteps``, ``iterations``) must be given unless
  ``--quick``.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import Any

from ..model.limits import MAX_LATENT_DIM, check_count
from ..model.spaces import OBS_DIM
from .driver import RecipeConfig, train
from .es import ESConfig
from .mappo import MAPPOConfig
from .rllib_config import RLlibConfig

__all__ = ["RECIPES", "RECIPE_NAMES", "MaskablePPOConfig", "PPOConfig", "RLlibConfig", "Recipe",
           "RecurrentPPOConfig", "get_recipe"]


@dataclass
class MaskablePPOConfig(RecipeConfig):
    """Settings of one MaskablePPO training run.

    The shared defaults of :class:`~tunnel_marl.training.driver.RecipeConfig` are this recipe's
    (each with its reason there): 16 tunnels x 3 robots, ``n_steps=64`` (a 3072-sample
    rollout), ``batch_size=512``, 10 epochs, ``learning_rate=3e-4``, ``gamma=0.999``,
    ``gae_lambda=0.95``, ``clip_range=0.2``, ``ent_coef=0.01``, ``net_arch=(64, 64)``,
    the observation scaled to O(1) inside the network, a learning rate decaying linearly to
    0, and the best of the checkpoints on 48 held-out trials copied to ``best.zip``.

    ``tunnel_marl/data/maskable_ppo.zip`` (the shipped policy before the compiled networks) is the
    final ``model.zip`` (no checkpoint
    selection) of ``tunnel-marl train --recipe maskable_ppo --timesteps 2000000 --out DIR --seed 0``
    (docs/training/maskable_ppo: its curve, config, and the checkpoints' scores, the last one
    the best). The flags ``latent_dim``, ``separate_networks``, ``central_critic`` and
    ``sample_actions`` are the symmetry-breaking methods of docs/methods/methods.md. The
    measurements behind these choices are in docs/history.md.
    """

    out: str = "runs/maskable_ppo"
    """Output directory (model.zip, config.json, curve.csv, curve.png, checkpoints/, tb/)."""
    latent_dim: int = 0
    """Per-robot random latent ("temperament") of this many numbers, drawn at each trial start and
    read by the policy (0: none; :mod:`tunnel_marl.envs.sb3_inputs`)."""
    separate_networks: bool = False
    """One actor network per robot index instead of one shared by all (heterogeneous agents)."""
    central_critic: bool = False
    """A critic that reads the tunnel's global state (``env.state()``); actors stay local (MAPPO-style)."""
    sample_actions: bool = False
    """The trained policy acts by sampling its probabilities (evaluation included), not by argmax."""

    def input_layout(self) -> Any:
        """The :class:`~tunnel_marl.envs.sb3_inputs.InputLayout` of these settings (None: plain MlpPolicy)."""
        from tunnel_marl.envs.sb3_inputs import InputLayout

        if not (self.latent_dim or self.separate_networks or self.central_critic or self.sample_actions):
            return None
        return InputLayout(latent_dim=self.latent_dim, n_heads=self.n_robots if self.separate_networks else 1,
                           central_critic=self.central_critic, n_robots=self.n_robots,
                           sample_actions=self.sample_actions)

    def policy_kwargs(self) -> dict[str, Any]:
        """The plain recipe's, or ``net_arch`` and the input layout of :class:`TunnelPolicy`."""
        layout = self.input_layout()
        if layout is None:
            return super().policy_kwargs()
        return {"net_arch": list(self.net_arch), "inputs": layout.to_dict()}

    def validate(self) -> None:
        super().validate()
        check_count("latent_dim", self.latent_dim, MAX_LATENT_DIM, low=0)
        if self.input_layout() is not None and not self.net_arch:
            raise ValueError("latent_dim, separate_networks, central_critic and sample_actions need "
                             "at least one hidden layer (net_arch)")


@dataclass
class PPOConfig(RecipeConfig):
    """Settings of one plain-PPO run: MaskablePPO's hyperparameters, for a like-for-like comparison."""

    out: str = "runs/ppo"
    """Output directory (model.zip, config.json, curve.csv, curve.png, checkpoints/, tb/)."""


@dataclass
class RecurrentPPOConfig(RecipeConfig):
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

    def network_params(self) -> int:
        """The MLPs' parameters (on the LSTM's output) and the actor's and the critic's LSTMs."""
        h, layers = int(self.lstm_hidden_size), int(self.n_lstm_layers)
        lstm = 4 * h * (OBS_DIM + h + 2) + (layers - 1) * 4 * h * (2 * h + 2)
        return super().network_params() + (2 if self.enable_critic_lstm else 1) * lstm

    def validate(self) -> None:
        super().validate()
        for name in ("lstm_hidden_size", "n_lstm_layers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.shared_lstm and self.enable_critic_lstm:
            raise ValueError("shared_lstm and enable_critic_lstm exclude each other: set one of them False")


@dataclass(frozen=True)
class Recipe:
    """One training recipe: its name, config class, summary, budget and trainer."""

    name: str
    """Recipe name; an SB3 recipe's is its algorithm (a key of :data:`tunnel_marl.training.driver.ALGOS`)."""
    config: type[Any]
    """The recipe's settings, with its defaults."""
    summary: str
    """One line saying what the recipe trains."""
    budget: str = "timesteps"
    """The config field of the total budget, required on the command line unless ``--quick``."""

    @property
    def on_ray(self) -> bool:
        """Whether the recipe trains with RLlib (the ``ray`` extra) rather than SB3 (the ``train`` extra)."""
        return self.config is RLlibConfig

    @property
    def evolution(self) -> bool:
        """Whether the recipe is the evolution-strategies search (the ``es`` extra)."""
        return self.config is ESConfig

    @property
    def single_file(self) -> bool:
        """Whether the recipe is the single-file MAPPO-style trainer (torch, the ``train`` extra)."""
        return self.config is MAPPOConfig

    def check_dependencies(self) -> None:
        """``ValueError`` naming the missing package and the extra to install, when one is missing."""
        if self.evolution:
            if importlib.util.find_spec("cmaes") is None:
                raise ValueError(f"training with {self.name} needs cmaes: pip install -e '.[es]'")
            return
        if self.single_file:
            missing = [m for m in ("torch", "stable_baselines3") if importlib.util.find_spec(m) is None]
            if missing:
                raise ValueError(f"training with {self.name} needs torch and stable-baselines3 (the VecEnv; "
                                 f"{missing[0]} is missing): pip install -e '.[train]'")
            return
        if self.on_ray:
            missing = [m for m in ("ray", "torch") if importlib.util.find_spec(m) is None]
            if missing:
                raise ValueError(f"training with {self.name} needs ray[rllib] and torch ({missing[0]} is "
                                 "missing): pip install -e '.[ray]'")
            return
        from ..policies.learned import algorithm_class

        algorithm_class(self.name, purpose="training")

    def main(self, cfg: Any) -> str:
        """Train (or resume) ``cfg``; the path of the final ``out/model.zip`` (RLlib: ``out/checkpoint``;
        es: ``out/model.json``)."""
        if self.evolution:
            from .es import train as train_es

            return train_es(cfg)
        if self.single_file:
            from .mappo import train as train_mappo

            return train_mappo(cfg)
        if self.on_ray:
            from .rllib_ppo import train as train_rllib

            return str(train_rllib(cfg))
        return train(cfg, self.name)


RECIPES: dict[str, Recipe] = {r.name: r for r in (
    Recipe("maskable_ppo", MaskablePPOConfig,
           "Train one shared MaskablePPO policy for every robot (parameter sharing) on the batched core."),
    Recipe("ppo", PPOConfig,
           "Train one shared plain-PPO policy for every robot (parameter sharing), without action masks."),
    Recipe("recurrent_ppo", RecurrentPPOConfig,
           'Train one shared recurrent policy (sb3-contrib RecurrentPPO, "MlpLstmPolicy") for every robot.'),
    Recipe("rllib_ppo", RLlibConfig,
           "Train one shared PPO policy for every robot with RLlib over the PettingZoo env, locally or on a "
           "Ray cluster.", budget="iterations"),
    Recipe("es", ESConfig,
           "Search a compiled network policy (tunnel_marl.policies.mlp) with CMA-ES on a mix of robot counts "
           "and tunnels, against the Adaptive rule on the same trials.", budget="generations"),
    Recipe("mappo", MAPPOConfig,
           "PPO the MAPPO way in one file: one sample per robot decision, semi-MDP discount per second, "
           "value normalisation, optional one-hot robot index; exports a compiled network policy.",
           budget="updates"),
)}
RECIPE_NAMES: tuple[str, ...] = tuple(RECIPES)
"""Names of the recipes, in the order of :data:`RECIPES`."""


def get_recipe(name: str) -> Recipe:
    """The recipe called ``name`` (ValueError if there is none)."""
    try:
        return RECIPES[name]
    except KeyError:
        raise ValueError(f"unknown recipe {name!r}; recipes: {', '.join(RECIPE_NAMES)}") from None
