"""Train one shared MaskablePPO policy for every robot (parameter sharing) on the batched core.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python baselines/maskable_ppo.py --timesteps 2000000 --out runs/mppo
    python baselines/maskable_ppo.py --quick --out runs/mppo_smoke      # a few hundred steps
    tunnel-marl train --recipe maskable_ppo --timesteps 200000 --out runs/mppo

Environment: ``tunnel_marl.vec_env(num_envs, n_robots)``, B tunnels x N robots = B*N SB3
slots, wrapped in ``VecMonitor`` (episode returns logged in grams: with the team reward
each slot's return is its tunnel's excavated mass) and then scaled to **kilograms**
(reward x 1e-3) for learning, so value targets stay O(1).

Outputs in ``out``: ``model.zip`` (final model, written to a temporary name then moved
with ``os.replace``), ``config.json`` (this config, the seed, the model parameters used,
the timesteps reached), ``checkpoints/model_<T>_steps.zip`` every ``checkpoint_every``
timesteps and at the end, and ``tb/`` TensorBoard logs when enabled and installed.

Resume: ``timesteps`` is the *total* budget. When ``out/checkpoints`` holds a checkpoint,
the latest is loaded and training continues with ``reset_num_timesteps=False`` until
``model.num_timesteps >= timesteps`` (SB3 overshoots by less than one rollout,
``n_steps * num_envs * n_robots`` timesteps).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REWARD_SCALE = 1e-3
"""Learning reward = grams x REWARD_SCALE (kg)."""
CHECKPOINT_PREFIX = "model"
_CKPT_RE = re.compile(rf"^{CHECKPOINT_PREFIX}_(\d+)_steps\.zip$")


@dataclass
class Config:
    """Settings of one MaskablePPO training run."""

    timesteps: int = 1_000_000
    """Total timesteps (slot-steps, summed over all B*N slots); a resumed run stops at this total."""
    num_envs: int = 16
    """Tunnels stepped together; 16 x 3 robots = 48 slots gives diverse rollouts at numpy speed."""
    n_robots: int = 3
    """Robots per tunnel (the paper's 3); all share one policy."""
    seed: int = 0
    """Seed of the policy initialisation and of the tunnels' generator."""
    n_steps: int = 64
    """Steps per slot per rollout; small because a rollout is n_steps x B*N (64 x 48 = 3072) samples."""
    batch_size: int = 512
    """Minibatch size; divides the rollout into ~6 minibatches per epoch."""
    n_epochs: int = 10
    """PPO epochs per rollout; SB3's default, fine for a 2-action policy."""
    learning_rate: float = 3e-4
    """Adam step; the standard PPO value, the task is low-dimensional."""
    gamma: float = 0.999
    """High discount: rewards are sparse (grams only at dumps, tens of decisions apart)."""
    gae_lambda: float = 0.95
    """GAE smoothing; standard bias/variance trade-off."""
    ent_coef: float = 0.01
    """Entropy bonus keeps YIELD explored: resting/giving up pays off only through fewer jams later."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layers of the policy and value MLPs; 24 inputs and 2 actions need little capacity."""
    reward: str = "team"
    """``team`` (each robot gets its tunnel's grams, cooperative) or ``individual``."""
    param_overrides: dict[str, Any] = field(default_factory=dict)
    """Model parameter overrides (TunnelParams fields), e.g. ``{"trial_duration": 1800}``."""
    out: str = "runs/maskable_ppo"
    """Output directory (model.zip, config.json, checkpoints/, tb/)."""
    checkpoint_every: int = 100_000
    """Timesteps between checkpoints (rounded to whole vec-env steps); also used to resume."""
    tensorboard: bool = True
    """Log to out/tb (skipped with a note when tensorboard is not installed)."""
    progress: bool = True
    """Show a tqdm progress bar of timesteps."""
    device: str = "cpu"
    """Torch device; an MLP this small is fastest on CPU."""

    @classmethod
    def quick(cls, **kw: Any) -> Config:
        """A tiny run for smoke tests: a few hundred timesteps on 2 tunnels of short trials."""
        base: dict[str, Any] = dict(timesteps=300, num_envs=2, n_steps=16, batch_size=48, n_epochs=2,
                                    net_arch=(16,), checkpoint_every=96, tensorboard=False,
                                    progress=False, param_overrides={"trial_duration": 600.0})
        base.update(kw)
        return cls(**base)


def latest_checkpoint(ckpt_dir: Path) -> Path | None:
    """The checkpoint with the most timesteps in ``ckpt_dir`` (None if there is none)."""
    if not ckpt_dir.is_dir():
        return None
    found = [(int(m.group(1)), p) for p in ckpt_dir.iterdir() if (m := _CKPT_RE.match(p.name))]
    return max(found)[1] if found else None


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, default=str))
    os.replace(tmp, path)


def _make_callbacks(cfg: Config, n_slots: int, ckpt_dir: Path, start: int) -> list[Any]:
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback

    callbacks: list[Any] = [CheckpointCallback(save_freq=max(cfg.checkpoint_every // n_slots, 1),
                                               save_path=str(ckpt_dir), name_prefix=CHECKPOINT_PREFIX)]
    if cfg.progress:
        from tqdm.auto import tqdm

        class TqdmCallback(BaseCallback):
            """Progress bar of total timesteps (SB3's own bar needs rich, which may be missing)."""

            def _on_training_start(self) -> None:
                self.bar = tqdm(total=cfg.timesteps, initial=start, unit="step", desc="maskable_ppo")

            def _on_step(self) -> bool:
                self.bar.n = min(self.num_timesteps, cfg.timesteps)
                self.bar.refresh()
                return True

            def _on_training_end(self) -> None:
                self.bar.close()

        callbacks.append(TqdmCallback())
    return callbacks


def main(cfg: Config) -> str:
    """Train (or resume) and return the path of the final ``out/model.zip``."""
    try:
        import torch
        from sb3_contrib import MaskablePPO
        from stable_baselines3.common.vec_env import VecEnvWrapper, VecMonitor
    except ImportError as exc:
        raise ImportError(f"training needs the train extra (pip install -e '.[train]'): {exc}") from exc

    import tunnel_marl
    from tunnel_marl.params import make_params

    if cfg.timesteps < 1:
        raise ValueError(f"timesteps must be >= 1, got {cfg.timesteps}")
    out = Path(cfg.out)
    ckpt_dir = out / "checkpoints"
    out.mkdir(parents=True, exist_ok=True)
    params = make_params(None, n_robots=cfg.n_robots, **cfg.param_overrides)

    class ScaleReward(VecEnvWrapper):
        """Rewards x REWARD_SCALE (grams -> kg); masks pass through ``env_method``."""

        def reset(self) -> np.ndarray:
            return self.venv.reset()

        def step_wait(self):
            obs, rew, dones, infos = self.venv.step_wait()
            return obs, rew * np.float32(REWARD_SCALE), dones, infos

    venv = ScaleReward(VecMonitor(tunnel_marl.vec_env(num_envs=cfg.num_envs, params=params,
                                                      reward=cfg.reward)))
    n_slots = venv.num_envs

    tb_dir: str | None = None
    if cfg.tensorboard:
        try:
            import tensorboard  # noqa: F401
            tb_dir = str(out / "tb")
        except ImportError:
            print("note: tensorboard is not installed; TensorBoard logging skipped")

    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    resume = latest_checkpoint(ckpt_dir)
    if resume is not None:
        model = MaskablePPO.load(str(resume), env=venv, device=cfg.device, tensorboard_log=tb_dir)
        # a fresh stream of tunnels, not a replay of the first run's
        model.set_random_seed(cfg.seed + int(model.num_timesteps))
        print(f"resuming from {resume} at {model.num_timesteps} timesteps")
    else:
        model = MaskablePPO("MlpPolicy", venv, n_steps=cfg.n_steps, batch_size=cfg.batch_size,
                            n_epochs=cfg.n_epochs, learning_rate=cfg.learning_rate, gamma=cfg.gamma,
                            gae_lambda=cfg.gae_lambda, ent_coef=cfg.ent_coef,
                            policy_kwargs={"net_arch": list(cfg.net_arch)}, seed=cfg.seed,
                            device=cfg.device, tensorboard_log=tb_dir, verbose=0)
    start = int(model.num_timesteps)
    remaining = cfg.timesteps - start
    t0 = time.perf_counter()
    if remaining > 0:
        model.learn(total_timesteps=remaining, reset_num_timesteps=resume is None,
                    callback=_make_callbacks(cfg, n_slots, ckpt_dir, start), tb_log_name="maskable_ppo")
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    final_ckpt = ckpt_dir / f"{CHECKPOINT_PREFIX}_{model.num_timesteps}_steps.zip"
    if not final_ckpt.exists():
        model.save(str(final_ckpt))

    tmp = out / f".model.tmp-{os.getpid()}.zip"
    model.save(str(tmp))
    final = out / "model.zip"
    os.replace(tmp, final)
    _write_json_atomic(out / "config.json", {
        "recipe": "maskable_ppo", "config": asdict(cfg), "seed": cfg.seed, "params": params.to_dict(),
        "reward_scale": REWARD_SCALE, "resumed_from": None if resume is None else str(resume),
        "start_timesteps": start, "num_timesteps": int(model.num_timesteps),
        "wall_time_s": time.perf_counter() - t0})
    venv.close()
    return str(final)


def parse_args(argv: list[str] | None = None) -> Config:
    d = Config()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--timesteps", type=int, default=None, help=f"total timesteps (default {d.timesteps})")
    p.add_argument("--num-envs", type=int, default=None, help=f"tunnels (default {d.num_envs})")
    p.add_argument("--robots", type=int, default=None, help=f"robots per tunnel (default {d.n_robots})")
    p.add_argument("--seed", type=int, default=None, help=f"seed (default {d.seed})")
    p.add_argument("--n-steps", type=int, default=None, help=f"steps per slot per rollout ({d.n_steps})")
    p.add_argument("--batch-size", type=int, default=None, help=f"minibatch size ({d.batch_size})")
    p.add_argument("--learning-rate", type=float, default=None, help=f"({d.learning_rate:g})")
    p.add_argument("--gamma", type=float, default=None, help=f"discount ({d.gamma})")
    p.add_argument("--ent-coef", type=float, default=None, help=f"entropy bonus ({d.ent_coef})")
    p.add_argument("--checkpoint-every", type=int, default=None, help=f"({d.checkpoint_every})")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="model parameter override (repeatable)")
    p.add_argument("--out", default=None, help=f"output directory (default {d.out})")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--quick", action="store_true", help="tiny smoke run (Config.quick())")
    a = p.parse_args(argv)
    from tunnel_marl.params import parse_overrides

    kw: dict[str, Any] = {k: v for k, v in {
        "timesteps": a.timesteps, "num_envs": a.num_envs, "n_robots": a.robots, "seed": a.seed,
        "n_steps": a.n_steps, "batch_size": a.batch_size, "learning_rate": a.learning_rate,
        "gamma": a.gamma, "ent_coef": a.ent_coef, "checkpoint_every": a.checkpoint_every,
        "out": a.out}.items() if v is not None}
    if a.param:
        kw["param_overrides"] = parse_overrides(a.param)
    if a.no_tensorboard:
        kw["tensorboard"] = False
    if a.no_progress:
        kw["progress"] = False
    return Config.quick(**kw) if a.quick else Config(**kw)


if __name__ == "__main__":
    print(main(parse_args()))
