"""The training driver shared by the SB3 recipes of :mod:`tunnel_marl.training.recipes` (MaskablePPO,
PPO, RecurrentPPO).

Contract
--------
* Torch, Stable-Baselines3 and sb3-contrib are imported lazily inside functions, so
  ``import tunnel_marl.training.driver`` works without the ``train`` extra (:data:`ScaleReward`
  is built on first access).
* :class:`RecipeConfig` holds the settings every SB3 recipe shares, one docstring line per
  field, after those of every recipe (:class:`tunnel_marl.training.config.TrainingConfig`:
  ``n_robots``, ``seed``, ``param_overrides``, ``out``, ``progress``, ``trust_model``); a recipe
  subclasses it, overriding defaults (each with a docstring giving the reason) and adding its
  own fields. :meth:`RecipeConfig.validate` raises ``ValueError``
  for values SB3 would reject deep inside (or silently mishandle).
* :func:`train` ``(cfg, algo)`` with ``algo`` in :data:`ALGOS` builds the environment
  ``ScaleReward(VecMonitor(tunnel_marl.vec_env(...)))``: B tunnels x N robots = B*N slots,
  episode returns monitored in grams (with the team reward a slot's return is its
  tunnel's excavated mass at the end of the trial), learning rewards in kilograms
  (x :data:`REWARD_SCALE`) so value targets stay O(1); ``action_masks()`` passes through
  both wrappers, so MaskablePPO sees the masks. Models: MaskablePPO ``"MlpPolicy"``,
  PPO ``"MlpPolicy"``, RecurrentPPO ``"MlpLstmPolicy"``, with the config's
  hyperparameters and ``cfg.policy_kwargs()``. A config whose ``input_layout()`` is not
  None (MaskablePPO's latent, separate networks, central critic or sampled actions)
  trains :class:`tunnel_marl.envs.sb3_policy.TunnelPolicy` instead, on the rows of
  :class:`tunnel_marl.envs.sb3_inputs.AugmentInputs` (``ScaleReward(VecMonitor(AugmentInputs(...)))``).
* Before any work: :meth:`RecipeConfig.validate`, the packages of the algorithm, the
  memory of the networks and the rollout buffer (:meth:`RecipeConfig.memory_bytes`,
  :func:`tunnel_marl.model.limits.check_memory`) and ``cfg.out``
  (:func:`tunnel_marl.util.outputs.check_out_dir`), each a one-line ``ValueError``.
* Outputs in ``cfg.out``: ``model.zip`` (final model, saved to a temporary name then
  moved with ``os.replace``), ``config.json`` (recipe, the
  :func:`~tunnel_marl._version.provenance` of the run, config, parameters, timesteps, wall
  time; atomic), ``checkpoints/model_<T>_steps.zip`` every ``checkpoint_every``
  timesteps and at the end, ``curve.csv`` and ``curve.png`` (below), the run's
  :mod:`~tunnel_marl.training.journal` ``journal.json`` (settings; the digest of every
  checkpoint and model, recorded before the file is moved into place; ``finished``),
  ``tb/`` TensorBoard logs when enabled and installed (otherwise a note is printed), and
  last the manifest of :mod:`tunnel_marl.util.outputs` (so that no other command mistakes
  the directory for its own). Every file, checkpoints included, is written atomically,
  and the temporary files a killed run left are removed. Unlike the other commands'
  outputs the directory is written in place: a rerun resumes it.
* Resume: ``cfg.timesteps`` is the *total* budget. When ``out/checkpoints`` holds
  checkpoints, :func:`tunnel_marl.training.journal.check_resume` first checks that the
  journal recorded every one of them unchanged (``cfg.trust_model``: records them instead),
  that the run is of the same algorithm and that ``cfg`` has the run's settings (only
  :attr:`RecipeConfig.RESUME_MAY_DIFFER` may change), each a one-line ``ValueError``
  naming what differs. Then the latest is loaded by
  :func:`tunnel_marl.policies.learned.load_model`: without unpickling anything, its
  learning-rate schedule and clip range rebuilt from ``cfg`` (``trust_model``: SB3's own
  loading), and training continues with ``reset_num_timesteps=False`` until
  ``model.num_timesteps >= timesteps`` (SB3 overshoots by less than one rollout,
  ``n_steps * num_envs * n_robots`` timesteps).
* Complete: a run whose budget is reached is complete when the journal's ``finished`` is
  its last checkpoint's timesteps and every file of :data:`FINAL_FILES` is there (a rerun
  says so and writes nothing but the checkpoint selection); otherwise the rerun writes
  the final checkpoint, ``model.zip``, ``curve.png`` and ``config.json``, then ``finished``.
* Training curve ``out/curve.csv``, columns :data:`CURVE_COLUMNS`: one row per rollout
  (written at the rollout's end) in which at least one trial finished since the
  previous row; rollouts without a finished trial add no row, so every value is
  finite. ``episodes`` counts the trials (tunnels) finished since the previous row,
  ``mass_g_mean`` / ``mass_g_std`` (population std) are over those trials' excavated
  mass in grams, read from the VecMonitor episode returns of their slots (team reward:
  the slots' common return; individual reward: the sum over the tunnel's slots).
  ``wall_s`` is the wall time of training up to the row; a resumed run continues from
  the last kept row's ``wall_s``. The file is rewritten atomically for each row. On
  resume the rows with ``timesteps`` <= the checkpoint's are kept and new rows
  appended; a fresh run starts a new file. :func:`plot_curve` draws ``curve.png`` at the
  end of training.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from tunnel_marl._version import ENV_NAME, provenance
from tunnel_marl.model.limits import MAX_TRAINING_SEED, check_memory, check_real, check_seed, rollout_bytes
from tunnel_marl.model.spaces import N_ACTIONS, OBS_DIM
from tunnel_marl.policies.learned import ALGORITHM_CLASSES, algorithm_class, load_model, saved_algorithm
from tunnel_marl.policies.sb3_model import ENVIRONMENT_ATTRIBUTE
from tunnel_marl.training import curves
from tunnel_marl.training.config import TrainingConfig
from tunnel_marl.training.journal import (
    JOURNAL_NAME,
    RunJournal,
    check_recipe,
    check_resume,
    recorded_config,
    run_settings,
)
from tunnel_marl.util.outputs import (
    atomic_path,
    check_out_dir,
    remove_stale_temp_files,
    write_json_atomic,
    write_manifest,
)

__all__ = ["ALGOS", "CHECKPOINT_PREFIX", "CURVE_COLUMNS", "REWARD_SCALE", "RecipeConfig",  # noqa: F822
           "ScaleReward", "check_int", "check_layers", "latest_checkpoint", "make_env", "plot_curve",
           "read_curve", "train"]

ALGOS: tuple[str, ...] = tuple(ALGORITHM_CLASSES)
"""Algorithms :func:`train` builds (the names of the SB3 recipes)."""
REWARD_SCALE = 1e-3
"""Learning reward = grams x REWARD_SCALE (kg)."""
CHECKPOINT_PREFIX = "model"
"""Checkpoints are ``checkpoints/<prefix>_<timesteps>_steps.zip``."""
CURVE_COLUMNS: tuple[str, ...] = ("timesteps", "wall_s", "episodes", "mass_g_mean", "mass_g_std")
"""Columns of ``curve.csv``."""
FINAL_FILES: tuple[str, ...] = ("model.zip", "config.json", "curve.csv", "curve.png")
"""The files a run writes when its training ends: it is complete only when all are there."""
TRAIN_FILES: list[str] = [*FINAL_FILES, "checkpoints/", JOURNAL_NAME]
"""What a finished training run writes in its output directory (``tb/`` too when logging)."""
_CKPT_RE = re.compile(rf"^{CHECKPOINT_PREFIX}_(\d+)_steps\.zip$")
_POLICIES = {"maskable_ppo": "MlpPolicy", "ppo": "MlpPolicy", "recurrent_ppo": "MlpLstmPolicy"}


# ---------------------------------------------------------------------------
# config
# ---------------------------------------------------------------------------
@dataclass
class RecipeConfig(TrainingConfig):
    """Settings every SB3 training recipe shares (a recipe subclasses this and overrides defaults), after
    those of every recipe (:class:`~tunnel_marl.training.config.TrainingConfig`)."""

    timesteps: int = 1_000_000
    """Total timesteps (slot-steps, summed over all B*N slots); a resumed run stops at this total."""
    num_envs: int = 16
    """Tunnels stepped together; 16 x 3 robots = 48 slots gives diverse rollouts at numpy speed."""
    n_steps: int = 64
    """Steps per slot per rollout; small because a rollout is n_steps x B*N (64 x 48 = 3072) samples."""
    batch_size: int = 512
    """Minibatch size; must divide the rollout n_steps x num_envs x n_robots (~6 minibatches per epoch)."""
    n_epochs: int = 10
    """PPO epochs per rollout; SB3's default, fine for a 2-action policy."""
    learning_rate: float = 3e-4
    """Adam step; the standard PPO value, the task is low-dimensional."""
    lr_schedule: str = "linear"
    """``linear`` (from learning_rate down to 0 at the end of the timesteps budget) or ``constant``;
    a decaying step keeps the late updates small (docs/history.md)."""
    gamma: float = 0.999
    """High discount: rewards are sparse (grams only at dumps, tens of decisions apart)."""
    gae_lambda: float = 0.95
    """GAE smoothing; standard bias/variance trade-off."""
    clip_range: float = 0.2
    """PPO clipping of the probability ratio; SB3's default."""
    vf_coef: float = 0.5
    """Weight of the value loss; SB3's default."""
    ent_coef: float = 0.01
    """Entropy bonus keeps YIELD explored: resting/giving up pays off only through fewer jams later."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layers of the policy and value MLPs; 24 inputs and 2 actions need little capacity."""
    scale_obs: bool = True
    """Scale the observation to O(1) inside the network (counters / 100, lengths / 10;
    :class:`tunnel_marl.envs.sb3_features.ScaledObservation`)."""
    reward: str = "team"
    """``team`` (each robot gets its tunnel's grams, cooperative) or ``individual``."""
    out: str = "runs/train"
    """Output directory (model.zip, config.json, curve.csv, curve.png, checkpoints/, journal.json, tb/)."""
    checkpoint_every: int = 100_000
    """Timesteps between checkpoints (rounded to whole vec-env steps); also used to resume."""
    tensorboard: bool = True
    """Log to out/tb (skipped with a note when tensorboard is not installed)."""
    device: str = "cpu"
    """Torch device; networks this small are fastest on CPU."""
    torch_threads: int = 1
    """Torch intra-op threads; tiny nets gain nothing from more (docs/history.md)."""
    select_trials: int = 48
    """After training, evaluate every checkpoint on this many trials (seed ``select_seed``, deterministic
    actions) and copy the best to ``best.zip``; 0 skips. Runs can peak before their end
    (docs/history.md), so the last checkpoint is not always the best."""
    select_seed: int = 999
    """Seed of the selection trials: not a training seed (0-99) and not the benchmark's (1000)."""

    RESUME_MAY_DIFFER: ClassVar[tuple[str, ...]] = (
        "timesteps", "out", "progress", "tensorboard", "checkpoint_every", "select_trials", "select_seed",
        "device", "torch_threads", "trust_model")
    """The fields a resume may change: the budget, where and how the run is shown, saved and
    selected, and how fast it computes. Every other field must be the run's (:mod:`.journal`)."""

    QUICK: ClassVar[dict[str, Any]] = dict(
        timesteps=300, num_envs=2, n_steps=16, n_epochs=2, net_arch=(16,), checkpoint_every=96,
        select_trials=2, tensorboard=False, progress=False, param_overrides={"trial_duration": 600.0})
    """Settings of :meth:`quick` (a subclass may extend them with its own ``QUICK``)."""

    @classmethod
    def quick(cls, **kw: Any) -> RecipeConfig:
        """A tiny run for smoke tests: a few hundred timesteps on 2 tunnels of 10-minute trials.

        ``batch_size`` defaults to half the rollout (so it divides it for any ``n_robots``).
        """
        base: dict[str, Any] = {}
        for klass in reversed(cls.__mro__):
            base.update(getattr(klass, "QUICK", None) or {})
        base["param_overrides"] = dict(base.get("param_overrides", {}))
        base.update(kw)
        if "batch_size" not in base:
            d = cls()
            rollout = (base.get("n_steps", d.n_steps) * base.get("num_envs", d.num_envs)
                       * base.get("n_robots", d.n_robots))
            base["batch_size"] = max(2, rollout // 2)
        return cls(**base)

    @property
    def rollout_size(self) -> int:
        """Samples per rollout: n_steps x num_envs x n_robots."""
        return self.n_steps * self.num_envs * self.n_robots

    def input_layout(self) -> Any:
        """The network's inputs beyond the local observation
        (:class:`tunnel_marl.envs.sb3_inputs.InputLayout`); None: the observation alone."""
        return None

    def policy_kwargs(self) -> dict[str, Any]:
        """``policy_kwargs`` of the SB3 model."""
        kwargs: dict[str, Any] = {"net_arch": list(self.net_arch)}
        if self.scale_obs:
            from tunnel_marl.envs.sb3_features import ScaledObservation

            kwargs["features_extractor_class"] = ScaledObservation
        return kwargs

    def network_params(self) -> int:
        """About how many parameters the trained networks have: an actor MLP per head and a critic MLP
        over the input rows (an upper bound: actors read fewer columns), and their output layers."""
        layout = self.input_layout()
        width, heads = (OBS_DIM, 1) if layout is None else (layout.width, layout.n_heads)
        sizes = [width, *(int(h) for h in self.net_arch)]
        mlp = sum((a + 1) * b for a, b in zip(sizes, sizes[1:], strict=False))
        return (heads + 1) * mlp + (heads * sizes[-1] + 1) * N_ACTIONS + sizes[-1] + 1

    def memory_bytes(self) -> float:
        """Estimated bytes of training: the parameters four times (weights, gradients and Adam's two
        moments, float32), the rollout buffer (:func:`~tunnel_marl.model.limits.rollout_bytes` of each
        sample's input row and a few scalars) and a minibatch's activations (forward and backward)."""
        layout = self.input_layout()
        width, heads = (OBS_DIM, 1) if layout is None else (layout.width, layout.n_heads)
        return (16.0 * self.network_params() + rollout_bytes(self.num_envs * self.n_robots, self.n_steps,
                                                             width + 16)
                + 24.0 * self.batch_size * (heads + 1) * sum(int(h) for h in self.net_arch))

    def validate(self) -> None:
        """``ValueError`` naming the first bad setting."""
        for name, low in (("timesteps", 1), ("num_envs", 1), ("n_robots", 1), ("n_steps", 1),
                          ("batch_size", 2), ("n_epochs", 1), ("checkpoint_every", 1),
                          ("torch_threads", 1), ("select_trials", 0)):
            check_int(name, getattr(self, name), low)
        check_seed(self.seed, "seed", high=MAX_TRAINING_SEED)
        check_seed(self.select_seed, "select_seed")
        if self.rollout_size < 2:
            raise ValueError("a rollout (n_steps x num_envs x n_robots) needs at least 2 samples, "
                             f"got {self.rollout_size}")
        if self.batch_size > self.rollout_size or self.rollout_size % self.batch_size:
            raise ValueError(
                f"batch_size={self.batch_size} must divide the rollout n_steps x num_envs x n_robots = "
                f"{self.n_steps} x {self.num_envs} x {self.n_robots} = {self.rollout_size}")
        check_real("learning_rate", self.learning_rate, 0.0, None, low_open=True)
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, "
                             f"got {self.lr_schedule!r}")
        check_real("gamma", self.gamma, 0.0, 1.0)
        check_real("gae_lambda", self.gae_lambda, 0.0, 1.0)
        check_real("clip_range", self.clip_range, 0.0, None, low_open=True)
        check_real("vf_coef", self.vf_coef, 0.0, None)
        check_real("ent_coef", self.ent_coef, 0.0, None)
        check_layers("net_arch", self.net_arch)
        if self.reward not in ("team", "individual"):
            raise ValueError(f"reward must be 'team' or 'individual', got {self.reward!r}")
        if not isinstance(self.param_overrides, dict):
            raise ValueError(f"param_overrides must be a dict, got {type(self.param_overrides).__name__}")
        if not isinstance(self.out, (str, os.PathLike)) or not str(self.out):
            raise ValueError(f"out must be a directory path, got {self.out!r}")


LR_SCHEDULES: tuple[str, ...] = ("linear", "constant")
"""Values of :attr:`RecipeConfig.lr_schedule`."""


def learning_rate_schedule(cfg: RecipeConfig) -> float | Any:
    """SB3 ``learning_rate``: a float, or a function of the remaining progress (1 -> 0).

    SB3 computes the progress from the total budget also in a resumed run
    (``reset_num_timesteps=False``), so the decay runs over ``cfg.timesteps`` as a whole.
    """
    if cfg.lr_schedule == "constant":
        return cfg.learning_rate
    lr = float(cfg.learning_rate)
    return lambda progress_remaining: lr * progress_remaining


def check_int(name: str, value: Any, low: int) -> None:
    """``ValueError`` unless ``value`` is an integer >= ``low`` (bools refused); shared by the recipes."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def check_layers(name: str, value: Any, empty: bool = True) -> None:
    """``ValueError`` unless ``value`` lists positive integer layer sizes (or () if ``empty``)."""
    ok = isinstance(value, (tuple, list)) and (empty or len(value) > 0) and all(
        isinstance(h, (int, np.integer)) and not isinstance(h, (bool, np.bool_)) and h >= 1 for h in value)
    if not ok:
        raise ValueError(f"{name} must be positive integer layer sizes, got {value!r}")


# ---------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------
def checkpoints(ckpt_dir: Path) -> list[Path]:
    """The checkpoints in ``ckpt_dir``, fewest timesteps first (empty if there are none)."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in ckpt_dir.iterdir() if (m := _CKPT_RE.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(ckpt_dir: Path) -> Path | None:
    """The checkpoint with the most timesteps in ``ckpt_dir`` (None if there is none)."""
    found = checkpoints(ckpt_dir)
    return found[-1] if found else None


def save_model(model: Any, path: Path, journal: RunJournal | None = None) -> None:
    """Save ``model`` to ``path`` atomically, its digest recorded in ``journal`` before the move.
    The file records the installed environment (``tunnel_marl_vN``) as the model's
    :data:`~tunnel_marl.policies.sb3_model.ENVIRONMENT_ATTRIBUTE`, so that a zip copied out of its
    run still says what it was trained on; it leaves out ``tensorboard_log``, an absolute path of
    the machine that trained it (a resume passes the run's own, :func:`train`)."""
    setattr(model, ENVIRONMENT_ATTRIBUTE, ENV_NAME)
    with atomic_path(path) as tmp:
        model.save(str(tmp), exclude=["tensorboard_log"])
        if journal is not None:
            journal.record(path.relative_to(journal.out).as_posix(), tmp)


def save_checkpoint(model: Any, ckpt_dir: Path, journal: RunJournal | None = None) -> Path:
    """Save ``model`` to ``ckpt_dir/<prefix>_<num_timesteps>_steps.zip`` atomically (kept if it exists),
    recorded in ``journal`` (:func:`save_model`)."""
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    path = ckpt_dir / f"{CHECKPOINT_PREFIX}_{model.num_timesteps}_steps.zip"
    if not path.exists():
        save_model(model, path, journal)
    return path


def _write_curve(path: Path, rows: list[dict[str, float]]) -> None:
    curves.write_curve(path, CURVE_COLUMNS, rows, ints=("timesteps", "episodes"), fixed=("wall_s",))


def read_curve(path: str | Path) -> list[dict[str, float]]:
    """Rows of a ``curve.csv`` (empty if absent); ``timesteps`` and ``episodes`` as int."""
    return curves.read_curve(path, CURVE_COLUMNS, "a training curve", ints=("timesteps", "episodes"))


def plot_curve(out_dir: str | Path, title: str | None = None) -> Path:
    """Draw ``out_dir/curve.csv`` (mass vs timesteps, mean +- std band) into ``out_dir/curve.png``."""
    out_dir = Path(out_dir)
    rows = read_curve(out_dir / "curve.csv")
    fig, ax = curves.curve_axes()
    if rows:
        t = np.array([r["timesteps"] for r in rows], float)
        m = np.array([r["mass_g_mean"] for r in rows])
        s = np.array([r["mass_g_std"] for r in rows])
        ax.fill_between(t, m - s, m + s, alpha=0.25, linewidth=0, label="± std over trials")
        ax.plot(t, m, marker="o" if len(rows) < 30 else None, markersize=3, label="mean")
        ax.legend(loc="lower right", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no trial finished yet", ha="center", va="center", transform=ax.transAxes)
    return curves.save_curve(fig, ax, out_dir / "curve.png", "timesteps (slot-steps)",
                             "excavated mass per trial (g)", title or f"training curve: {out_dir.name}")


# ---------------------------------------------------------------------------
# environment and callbacks (SB3 imported lazily)
# ---------------------------------------------------------------------------
_SCALE_REWARD: type | None = None


def _scale_reward_cls() -> type:
    global _SCALE_REWARD
    if _SCALE_REWARD is None:
        from stable_baselines3.common.vec_env import VecEnvWrapper

        class ScaleReward(VecEnvWrapper):
            """Rewards x ``scale`` (grams -> kg by default); ``action_masks`` pass through ``env_method``."""

            def __init__(self, venv: Any, scale: float = REWARD_SCALE) -> None:
                super().__init__(venv)
                self.scale = np.float32(scale)

            def reset(self) -> np.ndarray:
                return self.venv.reset()

            def step_wait(self) -> Any:
                obs, rew, dones, infos = self.venv.step_wait()
                return obs, rew * self.scale, dones, infos

        ScaleReward.__module__ = __name__
        _SCALE_REWARD = ScaleReward
    return _SCALE_REWARD


def __getattr__(name: str) -> Any:
    if name == "ScaleReward":
        return _scale_reward_cls()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_env(cfg: RecipeConfig) -> Any:
    """``ScaleReward(VecMonitor(tunnel_marl.vec_env(...)))`` for ``cfg`` (needs the train extra)."""
    from stable_baselines3.common.vec_env import VecMonitor

    from tunnel_marl.envs.sb3_vec_env import make_vec_env
    from tunnel_marl.model.overrides import option, params_from_overrides

    params = params_from_overrides(cfg.param_overrides, set_by={"n_robots": option("n_robots", cfg.n_robots)})
    venv = make_vec_env(num_envs=cfg.num_envs, params=params, reward=cfg.reward)
    layout = cfg.input_layout()
    if layout is not None and layout.extended:
        from tunnel_marl.envs.sb3_inputs import augment_inputs_cls

        venv = augment_inputs_cls()(venv, layout)
    return _scale_reward_cls()(VecMonitor(venv))


def _make_callbacks(cfg: RecipeConfig, algo: str, n_slots: int, ckpt_dir: Path, start: int,
                    curve_path: Path, curve_rows: list[dict[str, float]], journal: RunJournal) -> list[Any]:
    from stable_baselines3.common.callbacks import BaseCallback

    n_robots = cfg.n_robots
    team = cfg.reward == "team"
    wall0 = curve_rows[-1]["wall_s"] if curve_rows else 0.0

    class CurveCallback(BaseCallback):
        """One ``curve.csv`` row per rollout with finished trials (module docstring)."""

        def _on_training_start(self) -> None:
            self.t0 = time.perf_counter()
            self.masses: list[float] = []

        def _on_step(self) -> bool:
            dones = np.asarray(self.locals["dones"])
            if dones.any():
                infos = self.locals["infos"]
                per_tunnel: dict[int, list[float]] = {}
                for slot in np.flatnonzero(dones):
                    ep = infos[slot].get("episode")
                    if ep is not None:
                        per_tunnel.setdefault(int(slot) // n_robots, []).append(float(ep["r"]))
                for returns in per_tunnel.values():
                    self.masses.append(float(np.mean(returns)) if team else float(np.sum(returns)))
            return True

        def _on_rollout_end(self) -> None:
            if not self.masses:
                return
            m = np.asarray(self.masses)
            curve_rows.append({"timesteps": int(self.num_timesteps),
                               "wall_s": wall0 + time.perf_counter() - self.t0,
                               "episodes": int(m.size), "mass_g_mean": float(m.mean()),
                               "mass_g_std": float(m.std())})
            self.masses = []
            _write_curve(curve_path, curve_rows)

    class AtomicCheckpoint(BaseCallback):
        """``checkpoints/<prefix>_<timesteps>_steps.zip`` every ``save_freq`` calls, written atomically
        (a killed run never leaves a truncated checkpoint for the resume to load)."""

        def __init__(self, save_freq: int) -> None:
            super().__init__()
            self.save_freq = save_freq

        def _on_step(self) -> bool:
            if self.n_calls % self.save_freq == 0:
                save_checkpoint(self.model, ckpt_dir, journal)
            return True

    callbacks: list[Any] = [AtomicCheckpoint(max(cfg.checkpoint_every // n_slots, 1)), CurveCallback()]
    if cfg.progress:
        from tqdm.auto import tqdm

        class TqdmCallback(BaseCallback):
            """Progress bar of total timesteps (SB3's own bar needs rich, which may be missing)."""

            def _on_training_start(self) -> None:
                self.bar = tqdm(total=cfg.timesteps, initial=start, unit="step", desc=algo)

            def _on_step(self) -> bool:
                self.bar.n = min(self.num_timesteps, cfg.timesteps)
                self.bar.refresh()
                return True

            def _on_training_end(self) -> None:
                self.bar.close()

        callbacks.append(TqdmCallback())
    return callbacks


# ---------------------------------------------------------------------------
# the driver
# ---------------------------------------------------------------------------
def train(cfg: RecipeConfig, algo: str, callbacks: Sequence[Any] = ()) -> str:
    """Train (or resume) ``algo`` with ``cfg``; returns the path of the final ``out/model.zip``.

    ``callbacks`` are extra SB3 callbacks run after the driver's own (checkpoints, curve,
    progress bar).
    """
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; allowed: {', '.join(ALGOS)}")
    if not isinstance(cfg, RecipeConfig):
        raise ValueError(f"cfg must be a RecipeConfig, got {type(cfg).__name__}")
    cfg.validate()
    cls = algorithm_class(algo, purpose="training")
    check_memory(cfg.memory_bytes(), f"training {algo} networks of about {cfg.network_params():,} parameters "
                                     f"(net_arch {','.join(map(str, cfg.net_arch))})")
    import torch

    out = check_out_dir(cfg.out, kind="train", replaced=False)
    ckpt_dir = out / "checkpoints"
    for d in (out, ckpt_dir):   # temporary files of a killed run
        remove_stale_temp_files(d)
    found = checkpoints(ckpt_dir)
    resume = found[-1] if found else None
    journal: RunJournal | None = None
    if resume is not None:   # only what this run recorded, with its settings, before anything is loaded
        journal = check_resume(out, algo, cfg, found, legacy=recorded_config(out, "config"))
        if (saved := saved_algorithm(resume)) != algo:
            raise ValueError(f"checkpoint {resume} was trained with {saved}, not {algo}: "
                             "use another --out directory or the matching recipe")
    else:
        check_recipe(out, algo, cfg)
    venv = make_env(cfg)   # validates the model parameters before anything is written
    params = venv.unwrapped.params
    out.mkdir(parents=True, exist_ok=True)
    if journal is None:
        journal = RunJournal.start(out, algo, run_settings(cfg))
    else:
        journal.write()   # what a trusted resume adopted
    n_slots = venv.num_envs

    tb_dir: str | None = None
    if cfg.tensorboard:
        try:
            import tensorboard  # noqa: F401
            tb_dir = str(out / "tb")
        except ImportError:
            print("note: tensorboard is not installed; TensorBoard logging skipped")

    torch.set_num_threads(cfg.torch_threads)
    if resume is not None:
        model = load_model(resume, algo, trust=cfg.trust_model, env=venv, device=cfg.device,
                           tensorboard_log=tb_dir, training={"learning_rate": learning_rate_schedule(cfg),
                                                             "clip_range": cfg.clip_range})
        # a fresh stream of tunnels, not a replay of the first run's (within numpy's 32-bit seeds)
        model.set_random_seed((cfg.seed + int(model.num_timesteps)) % (MAX_TRAINING_SEED + 1))
        print(f"resuming from {resume} at {model.num_timesteps} timesteps")
    else:
        policy: Any = _POLICIES[algo]
        if cfg.input_layout() is not None:
            from tunnel_marl.envs.sb3_policy import TunnelPolicy

            policy = TunnelPolicy
        model = cls(policy, venv, n_steps=cfg.n_steps, batch_size=cfg.batch_size,
                    n_epochs=cfg.n_epochs, learning_rate=learning_rate_schedule(cfg), gamma=cfg.gamma,
                    gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, vf_coef=cfg.vf_coef,
                    ent_coef=cfg.ent_coef, policy_kwargs=cfg.policy_kwargs(), seed=cfg.seed,
                    device=cfg.device, tensorboard_log=tb_dir, verbose=0)
    start = int(model.num_timesteps)
    remaining = cfg.timesteps - start
    complete = remaining <= 0 and journal.finished == start and all((out / f).is_file() for f in FINAL_FILES)

    curve_path = out / "curve.csv"
    curve_rows = [r for r in read_curve(curve_path) if r["timesteps"] <= start] if resume is not None else []
    _write_curve(curve_path, curve_rows)

    t0 = time.perf_counter()
    if remaining > 0:
        journal.set_finished(None)
        model.learn(total_timesteps=remaining, reset_num_timesteps=resume is None,
                    callback=[*_make_callbacks(cfg, algo, n_slots, ckpt_dir, start, curve_path, curve_rows,
                                               journal), *callbacks], tb_log_name=algo)
    wall = time.perf_counter() - t0
    final = out / "model.zip"
    if complete:
        print(f"training already complete at {model.num_timesteps} timesteps (budget {cfg.timesteps})")
    else:   # also the end of a run interrupted while it wrote these files
        save_checkpoint(model, ckpt_dir, journal)
        save_model(model, final, journal)
        plot_curve(out, title=f"{algo}: excavated mass per finished training trial")
        write_json_atomic(out / "config.json", {
            "recipe": algo, **provenance(), "algorithm": cls.__name__,
            "policy": _POLICIES[algo] if cfg.input_layout() is None else "TunnelPolicy",
            "config": asdict(cfg),
            "seed": cfg.seed, "params": params.to_dict(), "reward_scale": REWARD_SCALE,
            "resumed_from": None if resume is None else str(resume), "start_timesteps": start,
            "timesteps": cfg.timesteps, "num_timesteps": int(model.num_timesteps), "wall_time_s": wall,
            "curve_rows": len(curve_rows),
            "files": TRAIN_FILES + (["tb/"] if tb_dir else [])})
        journal.set_finished(int(model.num_timesteps))
    venv.close()
    if cfg.select_trials > 0:
        select_checkpoint(out, params, cfg.select_trials, cfg.select_seed, progress=cfg.progress)
    owned = [name.rstrip("/") for name in (*TRAIN_FILES, "tb/", BEST_NAME, SELECTION_NAME)]
    write_manifest(out, "train", [name for name in owned if (out / name).exists()])
    return str(final)


SELECTION_NAME = "selection.json"
BEST_NAME = "best.zip"


def select_checkpoint(out: str | Path, params: Any, trials: int, seed: int, progress: bool = False) -> Path:
    """Evaluate every checkpoint of ``out/checkpoints`` and copy the best to ``out/best.zip``.

    Each checkpoint plays ``trials`` trials of ``params`` acting as it was trained to (argmax,
    or sampling for ``sample_actions``)
    (:func:`tunnel_marl.evaluation.evaluate.evaluate`, seed ``seed``, the same tunnels for all); the
    one with the highest mean excavated mass is copied (tmp file + ``os.replace``) to
    ``best.zip``. ``selection.json`` (written atomically, last) lists every checkpoint's
    mean and 95% CI and names the best.
    """
    import shutil

    import torch

    from tunnel_marl.evaluation.evaluate import evaluate
    from tunnel_marl.evaluation.metrics import mean_ci95
    from tunnel_marl.policies.learned import load_policy

    out = Path(out)
    found = sorted((int(m.group(1)), p) for p in (out / "checkpoints").glob("*.zip")
                   if (m := _CKPT_RE.match(p.name)))
    if not found:
        raise ValueError(f"no checkpoints to select from in {out / 'checkpoints'}")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows: list[dict[str, Any]] = []
    try:
        iterator: Any = found
        if progress:
            from tqdm.auto import tqdm

            iterator = tqdm(found, desc="select checkpoint", unit="ckpt")
        for steps, path in iterator:
            result = evaluate(load_policy(path), params, num_trials=trials, seed=seed)
            mean, half = mean_ci95(result.mass_g)
            rows.append({"checkpoint": f"checkpoints/{path.name}", "timesteps": steps,
                         "mass_g_mean": float(mean), "mass_g_ci95": float(half)})
    finally:
        torch.set_num_threads(threads)
    best = max(rows, key=lambda r: r["mass_g_mean"])
    with atomic_path(out / BEST_NAME) as tmp:
        shutil.copyfile(out / best["checkpoint"], tmp)
    write_json_atomic(out / SELECTION_NAME, {"trials": trials, "seed": seed,
                                              "best": best, "candidates": rows})
    print(f"best checkpoint: {best['checkpoint']} ({best['mass_g_mean']:.0f} ± {best['mass_g_ci95']:.0f} g "
          f"on {trials} trials, seed {seed}) -> {out / BEST_NAME}")
    return out / BEST_NAME
