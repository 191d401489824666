"""Learned controllers: a trained Stable-Baselines3 model behind the batched :class:`Policy` interface.

Contract
--------
* SB3 (and torch) are imported lazily inside functions, so ``import tunnel_marl`` and
  ``import tunnel_marl.learned`` never need the ``train`` extra.
* :class:`SB3Policy` flattens ``(B, N, OBS_DIM)`` observations to ``(B*N, OBS_DIM)``
  (slot ``b * N + i``, as in :mod:`tunnel_marl.sb3_vec_env`), calls
  ``model.predict(obs, deterministic=True)`` (with ``action_masks`` for MaskablePPO
  only) and reshapes back to ``(B, N)`` int64. Robots with no decision pending
  (action mask ``[1, 0]``) get ``Action.GO``. The policy is deterministic and
  stateless; its state is ``None``.
* :func:`load_policy` tries ``MaskablePPO.load`` then ``PPO.load`` and raises
  ``ValueError`` for a missing or unreadable file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .spaces import OBS_DIM, Action

__all__ = ["SB3Policy", "load_policy"]


def _is_maskable(model: Any) -> bool:
    try:
        from sb3_contrib import MaskablePPO
    except ImportError:
        return False
    return isinstance(model, MaskablePPO)


class SB3Policy:
    """A trained SB3 model (PPO or MaskablePPO) acting for every robot (parameter sharing)."""

    def __init__(self, model: Any, name: str = "learned") -> None:
        self.model = model
        self.name = name
        self.maskable = _is_maskable(model)

    def __repr__(self) -> str:
        return f"SB3Policy({type(self.model).__name__}, name={self.name!r})"

    def initial_state(self, num_envs: int, n_robots: int, seed: int | None = None) -> None:
        """No per-robot state: the policy is deterministic and memoryless."""
        return None

    def act(self, obs: np.ndarray, action_mask: np.ndarray, state: Any) -> tuple[np.ndarray, Any]:
        """Actions ``(B, N)`` int64; GO wherever no decision is pending."""
        obs = np.asarray(obs, dtype=np.float32)
        mask = np.asarray(action_mask)
        if obs.ndim != 3 or obs.shape[-1] != OBS_DIM:
            raise ValueError(f"obs must have shape (B, N, {OBS_DIM}), got {obs.shape}")
        B, N = obs.shape[:2]
        if mask.shape != (B, N, 2):
            raise ValueError(f"action_mask must have shape ({B}, {N}, 2), got {mask.shape}")
        flat_mask = mask.reshape(B * N, 2).astype(bool)
        kwargs: dict[str, Any] = {"deterministic": True}
        if self.maskable:
            kwargs["action_masks"] = flat_mask
        raw, _ = self.model.predict(obs.reshape(B * N, OBS_DIM), **kwargs)
        actions = np.asarray(raw, dtype=np.int64).reshape(B, N)
        pending = flat_mask[:, 1].reshape(B, N)
        actions[~pending] = int(Action.GO)
        return actions, state


def load_policy(path: str | Path) -> SB3Policy:
    """Load a saved SB3 model zip (MaskablePPO or PPO) as an :class:`SB3Policy` named ``learned:<stem>``."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"no model file at {p}")
    try:
        from stable_baselines3 import PPO
    except ImportError as exc:
        raise ValueError("loading a learned policy needs the train extra: pip install -e '.[train]'") from exc
    loaders: list[Any] = []
    try:
        from sb3_contrib import MaskablePPO
        loaders.append(MaskablePPO)
    except ImportError:
        pass
    loaders.append(PPO)
    errors = []
    for cls in loaders:
        try:
            model = cls.load(str(p), device="cpu")
        except Exception as exc:  # noqa: BLE001 - any failure means "not this algorithm / corrupt"
            errors.append(f"{cls.__name__}: {type(exc).__name__}: {exc}")
            continue
        return SB3Policy(model, name=f"learned:{p.stem}")
    raise ValueError(f"cannot load a MaskablePPO or PPO model from {p} ({'; '.join(errors)})")
