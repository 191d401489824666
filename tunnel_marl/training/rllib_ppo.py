"""RLlib training: multi-agent PPO, one shared policy, over the PettingZoo env through RLlib's wrapper.

The recipe ``baselines/rllib_ppo.py`` is a thin entry over this module (so it works from
an installed wheel too). Imports ray and torch at module level: import it only with the
``ray`` extra (``tunnel_marl.policies.learned.load_policy`` never imports it).

Contract
--------
* Environment: :func:`tunnel_marl.parallel_env` (event-driven, team or individual
  reward) wrapped by :class:`RLlibObservations`, which renames each robot's observation
  dict to RLlib's action-masking layout, ``{"observations": Box(24), "action_mask":
  Box(0, 1, (2,), float32)}``, and scales rewards to kg
  (:data:`tunnel_marl.training.driver.REWARD_SCALE`), then by RLlib's
  ``ParallelPettingZooEnv``, registered as :data:`ENV_NAME`.
* Policy: every robot maps to the one module :data:`POLICY_ID` (parameter sharing), a
  :class:`MaskedPPOModule`: :class:`tunnel_marl.policies.rllib_policy.MaskedPolicyNet` behind
  RLlib's ``TorchRLModule`` and ``ValueFunctionAPI`` (the action-masking RLModule
  pattern of RLlib's examples, with this project's network). Robots without a pending
  decision take GO with probability 1, so they give the policy no gradient.
* :func:`train` validates the config first (one-line ``ValueError``), connects to Ray
  (:func:`tunnel_marl.evaluation.ray_backend.connect`: a local Ray, or the cluster at
  ``cfg.address``), builds PPO, runs ``cfg.iterations`` training iterations and writes,
  in ``cfg.out``: ``checkpoint/`` (``Algorithm.save_to_path``, every
  ``checkpoint_every`` iterations and at the end), ``config.json`` and ``curve.csv``
  (iteration, env steps, episode return mean in kg, wall s). A run finding
  ``out/checkpoint`` resumes from it up to ``iterations`` in all.
* ``out/checkpoint`` loads as a batched policy:
  ``tunnel_marl.policies.learned.load_policy("out/checkpoint")``, and ``tunnel-marl benchmark
  --model out/checkpoint``, read without unpickling code
  (:func:`tunnel_marl.policies.rllib_policy.load_rllib_policy`).
"""

from __future__ import annotations

import csv
import io
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.apis.value_function_api import ValueFunctionAPI
from ray.rllib.core.rl_module.torch import TorchRLModule

from ..model.spaces import N_ACTIONS
from ..policies.rllib_policy import RECIPE_CHECKPOINT, MaskedPolicyNet
from ..util.outputs import write_json_atomic, write_text_atomic
from .driver import REWARD_SCALE

__all__ = ["CHECKPOINT_DIR", "CURVE_CSV", "ENV_NAME", "POLICY_ID", "MaskedPPOModule", "RLlibConfig",
           "RLlibObservations", "make_env", "train"]

ENV_NAME = "tunnel_marl"
"""Name the env is registered under (``ray.tune.register_env``)."""
POLICY_ID = "shared"
"""The one module every robot maps to."""
CHECKPOINT_DIR = RECIPE_CHECKPOINT
CURVE_CSV = "curve.csv"
CURVE_COLUMNS = ("iteration", "env_steps", "episode_return_mean_kg", "wall_s")


class RLlibObservations(BaseParallelWrapper):
    """Observations in RLlib's action-masking layout, rewards in kg (module docstring)."""

    def __init__(self, env: Any, reward_scale: float = REWARD_SCALE) -> None:
        super().__init__(env)
        self.reward_scale = float(reward_scale)
        inner = env.observation_space(env.possible_agents[0])["observation"]
        self._space = gymnasium.spaces.Dict({
            "observations": inner,
            "action_mask": gymnasium.spaces.Box(0.0, 1.0, (N_ACTIONS,), np.float32)})

    def observation_space(self, agent: str) -> gymnasium.spaces.Dict:
        return self._space

    def _convert(self, obs: dict[str, Any]) -> dict[str, dict[str, np.ndarray]]:
        return {a: {"observations": o["observation"], "action_mask": o["action_mask"].astype(np.float32)}
                for a, o in obs.items()}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._convert(obs), infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        return (self._convert(obs), {a: r * self.reward_scale for a, r in rewards.items()}, terms, truncs,
                infos)


def make_env(env_config: dict[str, Any]) -> Any:
    """The RLlib env of ``env_config`` (keyword arguments of :func:`tunnel_marl.parallel_env`)."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from ..envs.pettingzoo_env import parallel_env

    return ParallelPettingZooEnv(RLlibObservations(parallel_env(**dict(env_config))))


class MaskedPPOModule(TorchRLModule, ValueFunctionAPI):
    """PPO's RLModule: :class:`~tunnel_marl.policies.rllib_policy.MaskedPolicyNet` over the obs dict."""

    def setup(self) -> None:
        self.net = MaskedPolicyNet(tuple(self.model_config.get("hidden", (64, 64))))

    def _forward(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        obs = batch[Columns.OBS]
        return {Columns.ACTION_DIST_INPUTS: self.net.logits(obs["observations"], obs["action_mask"])}

    def _forward_train(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._forward(batch, **kwargs)

    def compute_values(self, batch: dict[str, Any], embeddings: Any = None) -> Any:
        return self.net.value(batch[Columns.OBS]["observations"])


@dataclass
class RLlibConfig:
    """Settings of one RLlib PPO run (multi-agent, one shared policy)."""

    iterations: int = 200
    """PPO training iterations; each samples ``train_batch_size`` env steps and updates."""
    n_robots: int = 3
    """Robots per tunnel (the paper's 3); all share one policy."""
    seed: int = 0
    """Seed of RLlib (network initialisation, env seeds, sampling)."""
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
    param_overrides: dict[str, Any] = field(default_factory=dict)
    """Model parameter overrides (TunnelParams fields), e.g. ``{"trial_duration": 1800}``."""
    out: str = "runs/rllib_ppo"
    """Output directory (checkpoint/, config.json, curve.csv)."""
    checkpoint_every: int = 10
    """Iterations between checkpoints (and at the end)."""
    address: str = ""
    """Ray cluster to run on (HOST:PORT, ray://HOST:PORT or auto); empty: a local Ray."""
    progress: bool = True
    """Print one line per iteration."""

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
        from ..model.limits import MAX_ROBOTS, check_count, check_seed
        from ..model.params import make_params

        for name, low in (("iterations", 1), ("num_env_runners", 0), ("num_envs_per_env_runner", 1),
                          ("train_batch_size", 2), ("minibatch_size", 1), ("num_epochs", 1),
                          ("checkpoint_every", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        check_count("n_robots", self.n_robots, MAX_ROBOTS)
        check_seed(self.seed)
        if self.minibatch_size > self.train_batch_size:
            raise ValueError(f"minibatch_size={self.minibatch_size} must be <= train_batch_size="
                             f"{self.train_batch_size}")
        for name in ("lr", "gamma", "lambda_", "clip_param", "vf_loss_coeff", "entropy_coeff"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not self.hidden or any(not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ValueError(f"hidden must be positive layer sizes, got {self.hidden!r}")
        if self.reward not in ("team", "individual"):
            raise ValueError(f"reward must be team or individual, got {self.reward!r}")
        make_params(**{"n_robots": self.n_robots, **self.param_overrides})

    def env_config(self) -> dict[str, Any]:
        """Keyword arguments of :func:`tunnel_marl.parallel_env` for this run."""
        return {**self.param_overrides, "n_robots": self.n_robots, "reward": self.reward}


def build_config(cfg: RLlibConfig) -> Any:
    """The ``PPOConfig`` of ``cfg``: one shared :class:`MaskedPPOModule` for every robot."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    return (
        PPOConfig()
        .environment(ENV_NAME, env_config=cfg.env_config())
        .multi_agent(policies={POLICY_ID}, policy_mapping_fn=_to_shared)
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={POLICY_ID: RLModuleSpec(
            module_class=MaskedPPOModule, model_config={"hidden": list(cfg.hidden)})}))
        .env_runners(num_env_runners=cfg.num_env_runners, num_envs_per_env_runner=cfg.num_envs_per_env_runner)
        .training(train_batch_size_per_learner=cfg.train_batch_size, minibatch_size=cfg.minibatch_size,
                  num_epochs=cfg.num_epochs, lr=cfg.lr, gamma=cfg.gamma, lambda_=cfg.lambda_,
                  clip_param=cfg.clip_param, vf_loss_coeff=cfg.vf_loss_coeff, entropy_coeff=cfg.entropy_coeff)
        .debugging(seed=cfg.seed)
    )


def _to_shared(agent_id: Any, *args: Any, **kwargs: Any) -> str:
    """Policy mapping: every robot -> :data:`POLICY_ID`."""
    return POLICY_ID


def _episode_return(result: dict[str, Any]) -> float:
    value = result.get("env_runners", {}).get("episode_return_mean")
    return float("nan") if value is None else float(value)


def train(cfg: RLlibConfig) -> Path:
    """Train (or resume) per the module docstring; returns the path of ``out/checkpoint``."""
    from ray import tune
    from ray.rllib.algorithms.algorithm import Algorithm

    from ..evaluation.ray_backend import connect

    cfg.validate()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    connect(cfg.address or None)
    tune.register_env(ENV_NAME, make_env)
    ckpt = out / CHECKPOINT_DIR
    algo = Algorithm.from_checkpoint(str(ckpt.resolve())) if ckpt.is_dir() else build_config(cfg).build_algo()
    write_json_atomic(out / "config.json", asdict(cfg))
    rows = _read_curve(out / CURVE_CSV)
    started = time.perf_counter()
    try:
        while algo.iteration < cfg.iterations:
            result = algo.train()
            rows.append({"iteration": algo.iteration,
                         "env_steps": int(result.get("num_env_steps_sampled_lifetime", 0) or 0),
                         "episode_return_mean_kg": _episode_return(result),
                         "wall_s": round(time.perf_counter() - started, 3)})
            if cfg.progress:
                print(f"iteration {algo.iteration}/{cfg.iterations}: return "
                      f"{rows[-1]['episode_return_mean_kg']:.3f} kg", flush=True)
            if algo.iteration % cfg.checkpoint_every == 0 or algo.iteration >= cfg.iterations:
                algo.save_to_path(str(ckpt.resolve()))
                _write_curve(out / CURVE_CSV, rows)
    finally:
        algo.stop()
    return ckpt


def _read_curve(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _write_curve(path: Path, rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CURVE_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, buf.getvalue())
