"""RLlib training: multi-agent PPO, one shared policy, over the PettingZoo env through RLlib's wrapper.

The trainer of the recipe ``rllib_ppo`` (``tunnel-marl train --recipe rllib_ppo``; its config is
:class:`~tunnel_marl.training.rllib_config.RLlibConfig`). Imports ray and torch at module level:
import it only with the ``ray`` extra (``tunnel_marl.policies.learned.load_policy`` never imports
it, and :mod:`tunnel_marl.training.recipes` only when the recipe trains).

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
* :func:`train` validates the config first (one-line ``ValueError``: the checks of the SB3
  recipes, :func:`~tunnel_marl.training.driver.check_int` and
  :func:`~tunnel_marl.model.limits.check_real`, and ``cfg.out``
  by the output-directory rule of :func:`tunnel_marl.util.outputs.check_out_dir`), connects to Ray
  (:func:`tunnel_marl.evaluation.ray_backend.connect`: a local Ray, or the cluster at
  ``cfg.address``), builds PPO, runs ``cfg.iterations`` training iterations and writes,
  in ``cfg.out``: ``checkpoint/`` (``Algorithm.save_to_path`` into a staging directory
  swapped into place by :class:`tunnel_marl.util.outputs.replace_dir`, every
  ``checkpoint_every`` iterations and at the end), ``config.json`` (the recipe, the
  :func:`~tunnel_marl._version.provenance` of the run and its ``config``), ``curve.csv``
  (iteration, env steps, episode return mean in kg, wall s), the run's
  :mod:`~tunnel_marl.training.journal` and last the manifest of :mod:`tunnel_marl.util.outputs`.
* Resume: a run finding ``out/checkpoint`` resumes from it up to ``iterations`` in all,
  only when the journal recorded that checkpoint (its digest) and the settings are the
  run's (:func:`tunnel_marl.training.journal.check_resume`; :attr:`RLlibConfig.RESUME_MAY_DIFFER`
  may change), checked before Ray starts. The checkpoint is then read without unpickling
  code (:func:`read_checkpoint`: every state file by
  :class:`~tunnel_marl.policies.rllib_policy.WeightsUnpickler`, the class files not at all)
  into a PPO built from ``cfg`` (:func:`restore`). ``trust_model`` resumes any checkpoint
  with RLlib's own ``Algorithm.from_checkpoint``, which runs code stored in it.
* ``out/checkpoint`` loads as a batched policy:
  ``tunnel_marl.policies.learned.load_policy("out/checkpoint")``, and ``tunnel-marl benchmark
  --model out/checkpoint``, read without unpickling code
  (:func:`tunnel_marl.policies.rllib_policy.load_rllib_policy`).
"""

from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.apis.value_function_api import ValueFunctionAPI
from ray.rllib.core.rl_module.torch import TorchRLModule

from .._version import provenance
from ..model.spaces import N_ACTIONS
from ..policies.rllib_policy import RECIPE_CHECKPOINT, MaskedPolicyNet, read_state
from ..util.formatting import one_line
from ..util.outputs import check_out_dir, replace_dir, write_json_atomic, write_manifest, write_text_atomic
from .driver import REWARD_SCALE
from .journal import (
    JOURNAL_NAME,
    TRUST_HINT,
    RunJournal,
    check_recipe,
    check_resume,
    recorded_config,
    run_settings,
)
from .rllib_config import RLlibConfig

__all__ = ["CHECKPOINT_DIR", "CURVE_CSV", "ENV_NAME", "POLICY_ID", "MaskedPPOModule", "RLlibConfig",
           "RLlibObservations", "make_env", "read_checkpoint", "restore", "train"]

ENV_NAME = "tunnel_marl"
"""Name the env is registered under (``ray.tune.register_env``)."""
POLICY_ID = "shared"
"""The one module every robot maps to."""
CHECKPOINT_DIR = RECIPE_CHECKPOINT
CURVE_CSV = "curve.csv"
CURVE_COLUMNS = ("iteration", "env_steps", "episode_return_mean_kg", "wall_s")
RECIPE = "rllib_ppo"
"""The recipe's name in the run's journal."""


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
    cfg.validate()
    out = check_out_dir(cfg.out, kind="train", replaced=False)
    ckpt = out / CHECKPOINT_DIR
    journal: RunJournal | None = None
    state: dict[str, Any] | None = None
    if ckpt.exists():   # only what this run recorded, with its settings, read before Ray starts
        legacy = recorded_config(out, "config") or recorded_config(out)   # a config.json of before provenance
        journal = check_resume(out, RECIPE, cfg, [ckpt], legacy=legacy)
        if not cfg.trust_model:
            state = read_checkpoint(ckpt)
    else:
        check_recipe(out, RECIPE, cfg)

    from ray import tune

    from ..evaluation.ray_backend import connect

    connect(cfg.address or None)
    tune.register_env(ENV_NAME, make_env)
    out.mkdir(parents=True, exist_ok=True)
    if journal is None:
        journal = RunJournal.start(out, RECIPE, run_settings(cfg))
    else:
        journal.write()   # what a trusted resume adopted
    if ckpt.exists() and cfg.trust_model:
        algo = _trusted_algorithm(ckpt)
    else:
        algo = build_config(cfg).build_algo()
        if state is not None:
            restore(algo, state)
    try:
        write_json_atomic(out / "config.json", {"recipe": RECIPE, **provenance(), "config": asdict(cfg)})
        rows = [r for r in _read_curve(out / CURVE_CSV) if int(r["iteration"]) <= algo.iteration]
        started = time.perf_counter()
        if algo.iteration < cfg.iterations:
            journal.set_finished(None)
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
                with replace_dir(ckpt, "rllib-checkpoint") as tx:   # swapped in whole: never half-written
                    algo.save_to_path(str(tx.path))
                    journal.record(CHECKPOINT_DIR, tx.path)
                _write_curve(out / CURVE_CSV, rows)
        journal.set_finished(int(algo.iteration))
    finally:
        algo.stop()
    write_manifest(out, "train", [CHECKPOINT_DIR, "config.json", CURVE_CSV, JOURNAL_NAME])
    return ckpt


def read_checkpoint(path: Path) -> dict[str, Any]:
    """The state of the Algorithm checkpoint directory ``path``, as the nested dict ``get_state`` gives,
    read without unpickling code: each directory's state file (named by its ``rllib_checkpoint.json``
    or ``metadata.json``) by :func:`~tunnel_marl.policies.rllib_policy.read_state`, each
    subdirectory with a ``metadata.json`` as the component of its name. ValueError on one line otherwise."""
    def read(directory: Path, meta_name: str) -> dict[str, Any]:
        try:
            meta = json.loads((directory / meta_name).read_text(encoding="utf-8"))
            state_file = directory / f"{meta['state_file']}.pkl"
        except (OSError, ValueError, TypeError, KeyError) as exc:
            raise ValueError(one_line(f"{path} is not an RLlib checkpoint of this recipe "
                                       f"({directory / meta_name}: {type(exc).__name__}: {exc})")) from None
        state = read_state(state_file, TRUST_HINT)
        if not isinstance(state, dict):
            raise ValueError(f"{state_file} holds {type(state).__name__}, not an RLlib component's state")
        for sub in sorted(directory.iterdir()):
            if sub.is_dir() and (sub / "metadata.json").is_file():
                if sub.name in state:
                    raise ValueError(f"{path}: {sub.name} is a component and an entry of {state_file.name}")
                state[sub.name] = read(sub, "metadata.json")
        return state

    if not path.is_dir():
        raise ValueError(f"{path} is not an RLlib checkpoint directory")
    return read(path, "rllib_checkpoint.json")


def restore(algo: Any, state: dict[str, Any]) -> None:
    """Set ``algo`` (a PPO of this recipe built from the run's config) to the checkpoint ``state`` of
    :func:`read_checkpoint`: its learner (weights, optimizer), env runner and counters; the env runners get
    the weights. ValueError on one line when the state does not fit."""
    try:
        algo.set_state(state)
    except Exception as exc:  # noqa: BLE001 - a state of another network or RLlib version
        raise ValueError(one_line(f"the checkpoint's state does not fit this run's PPO "
                                   f"({type(exc).__name__}: {exc})")) from None


def _trusted_algorithm(ckpt: Path) -> Any:
    """RLlib's own ``Algorithm.from_checkpoint`` (unpickles, i.e. runs, the checkpoint's code)."""
    from ray.rllib.algorithms.algorithm import Algorithm

    try:
        return Algorithm.from_checkpoint(str(ckpt.resolve()))
    except Exception as exc:  # noqa: BLE001 - any failure means an unloadable checkpoint
        raise ValueError(one_line(f"cannot resume the RLlib checkpoint {ckpt} ({type(exc).__name__}: {exc})")
                         ) from None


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
