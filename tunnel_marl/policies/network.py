"""What the learned controllers share: a torch network acting for every robot over the batched
observation, and the checks of a network loaded from a file.

Contract
--------
* :class:`NetworkPolicy` is the base of :class:`tunnel_marl.policies.sb3_model.SB3Policy` (an SB3
  model) and :class:`tunnel_marl.policies.rllib_policy.RLlibPolicy` (an RLlib network). A subclass
  gives :meth:`NetworkPolicy.action_probs` (the network's action probabilities of the rows it is
  given) and, when recurrent, :meth:`NetworkPolicy.lstm_shape`; this class does the rest, the
  same for both. Nothing here loads a file or imports torch.
* ``act`` flattens ``(B, N, OBS_DIM)`` observations to ``(B*N, OBS_DIM)`` (slot ``b * N + i``,
  as in :mod:`tunnel_marl.envs.sb3_vec_env`) and asks for the action probabilities of the slots
  it must decide; the probabilities of masked actions are set to 0 and the rest renormalised.
  ``deterministic=True`` takes the most probable action (ties: GO), as SB3's
  ``predict(deterministic=True)``; ``deterministic=False`` samples from the probabilities with
  the ``np.random.Generator`` that :meth:`NetworkPolicy.initial_state` seeds from its ``seed``
  (torch's global RNG is never used, so evaluation is reproducible under a seed). Robots with
  no decision pending (action mask ``[1, 0]``) always get ``Action.GO``. Actions are ``(B, N)``
  int64. Should the network give no finite probabilities (finite weights whose outputs
  overflow), ``act`` raises a one-line ``ValueError`` naming the policy.
* A policy with an :class:`~tunnel_marl.envs.sb3_inputs.InputLayout` (``layout``; the
  symmetry-breaking methods) is fed the rows of :func:`tunnel_marl.envs.sb3_inputs.network_inputs`
  (the observation, each robot's latent of the trial, its index for separate networks, zeros
  where the critic's global state goes).
* State: :class:`NetworkPolicyState`, the generator (stochastic mode), and for a recurrent
  network the actor's LSTM hidden and cell states of the B*N slots, ``(n_layers, B*N, hidden)``
  float32 each, plus per-slot episode-start flags (all True at first: SB3 resets a slot's LSTM
  state on an episode start). ``act`` returns a new state object (the generator is shared and
  advances). ``act(..., state=None)`` uses a fresh unseeded state.
* Recurrent timing: in training the event-driven VecEnv gives a tunnel's N slots an
  observation only when some robot *of that tunnel* must decide, while
  :func:`tunnel_marl.evaluation.evaluate.evaluate` calls ``act`` on every tick where any robot of
  the whole batch has a decision pending. So ``act`` advances the LSTM only for the
  tunnels where at least one robot has a decision pending (``action_mask[b, :, 1]``
  true for some robot), feeding all N slots of such a tunnel, and keeps the old state
  (and episode-start flags) of every other tunnel: each tunnel's LSTM then sees exactly
  the observation sequence it would see in training. Non-recurrent networks are
  evaluated only on the slots with a pending decision.
* Loading checks shared by both loaders: :func:`check_load_args` (the arguments' types) and
  :func:`check_weights` (a saved state holds exactly the network's tensors, each of its dtype
  and shape and finite), each a one-line ``ValueError``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..model.spaces import N_ACTIONS, OBS_DIM, Action
from ..util.formatting import one_line

__all__ = ["TRUST_HINT", "NetworkPolicy", "NetworkPolicyState", "check_load_args", "check_weights"]

TRUST_HINT = "load it with trust=True (benchmark --trust-model), which runs its code, only if you trust it"
"""The end of every message refusing a model file that only a trusted load (running its code) could read."""


@dataclass
class NetworkPolicyState:
    """Per-batch state of a :class:`NetworkPolicy` (module docstring)."""

    num_envs: int
    n_robots: int
    rng: np.random.Generator | None = None
    """Sampling generator (``deterministic=False``), seeded by ``initial_state``."""
    lstm: tuple[np.ndarray, np.ndarray] | None = None
    """RecurrentPPO: actor LSTM (hidden, cell) states, ``(n_layers, B*N, hidden)`` float32 each."""
    episode_start: np.ndarray | None = None
    """RecurrentPPO: ``(B*N,)`` bool, True until the slot's tunnel has been fed an observation."""
    latent: np.ndarray | None = None
    """A policy with a latent input: ``(B, N, latent_dim)`` float32, the robots' latents of these trials."""


class NetworkPolicy:
    """A network acting for every robot (parameter sharing), over the batched observation (module
    docstring); subclasses give :meth:`action_probs`."""

    name: str = "network"
    """Its name in results and messages."""
    deterministic: bool = True
    """Take the most probable action (False: sample)."""
    recurrent: bool = False
    """The network has an LSTM state (:meth:`lstm_shape`)."""
    layout: Any = None
    """The network's :class:`~tunnel_marl.envs.sb3_inputs.InputLayout` (None: the observation alone)."""

    def initial_state(self, num_envs: int, n_robots: int, seed: int | None = None,
                      trials: np.ndarray | None = None) -> NetworkPolicyState:
        """Fresh state for ``num_envs`` tunnels of ``n_robots`` robots; ``seed`` seeds the sampling
        (one generator for the batch). A policy with a latent input draws each robot's latent from
        (``seed``, trial, robot) (:func:`tunnel_marl.envs.sb3_inputs.latents`; ``trials`` default
        ``0 .. num_envs-1``, ``seed`` None: a random one). ValueError when the policy has separate
        networks for another number of robots."""
        state = NetworkPolicyState(int(num_envs), int(n_robots))
        if not self.deterministic:
            state.rng = np.random.default_rng(seed)
        if self.layout is not None:
            from ..envs.sb3_inputs import latents

            self.layout.check_robots(state.n_robots)
            if self.layout.latent_dim:
                trials = np.arange(state.num_envs) if trials is None else np.asarray(trials)
                latent_seed = np.random.SeedSequence().entropy if seed is None else seed
                state.latent = latents(self.layout, int(latent_seed) % 2**63, trials, state.n_robots)
        if self.recurrent:
            n_layers, hidden = self.lstm_shape()
            slots = state.num_envs * state.n_robots
            state.lstm = (np.zeros((n_layers, slots, hidden), np.float32),
                          np.zeros((n_layers, slots, hidden), np.float32))
            state.episode_start = np.ones(slots, bool)
        return state

    def lstm_shape(self) -> tuple[int, int]:
        """(layers, hidden size) of the actor's LSTM of a recurrent network."""
        raise NotImplementedError(f"{type(self).__name__} is recurrent but gives no LSTM shape")

    def action_probs(self, obs: np.ndarray, action_mask: np.ndarray,
                     lstm: tuple[np.ndarray, np.ndarray] | None = None,
                     episode_start: np.ndarray | None = None,
                     ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
        """The network's action probabilities ``(M, N_ACTIONS)`` float64 for ``(M, width)`` rows and their
        ``(M, N_ACTIONS)`` masks; a recurrent network takes and returns the LSTM states of the rows
        (``(n_layers, M, hidden)`` each) and their ``(M,)`` episode starts, others return None there."""
        raise NotImplementedError(f"{type(self).__name__} gives no action probabilities")

    def act(self, obs: np.ndarray, action_mask: np.ndarray,
            state: NetworkPolicyState | None) -> tuple[np.ndarray, NetworkPolicyState]:
        """Actions ``(B, N)`` int64 and the new state; GO wherever no decision is pending."""
        obs = np.asarray(obs, dtype=np.float32)
        mask = np.asarray(action_mask)
        if obs.ndim != 3 or obs.shape[-1] != OBS_DIM:
            raise ValueError(f"obs must have shape (B, N, {OBS_DIM}), got {obs.shape}")
        B, N = obs.shape[:2]
        if mask.shape != (B, N, N_ACTIONS):
            raise ValueError(f"action_mask must have shape ({B}, {N}, {N_ACTIONS}), got {mask.shape}")
        if state is None:
            state = self.initial_state(B, N)
        elif not isinstance(state, NetworkPolicyState) or (state.num_envs, state.n_robots) != (B, N):
            raise ValueError(f"state must come from initial_state({B}, {N}), got {state!r:.200}")
        flat_mask = mask.reshape(B * N, N_ACTIONS).astype(bool)
        pending = flat_mask[:, 1].reshape(B, N)
        actions = np.full(B * N, int(Action.GO), np.int64)
        if self.recurrent:
            slots = np.flatnonzero(np.repeat(pending.any(axis=1), N))   # every slot of a deciding tunnel
        else:
            slots = np.flatnonzero(pending)
        if slots.size == 0:
            return actions.reshape(B, N), state

        lstm_in = None if state.lstm is None else (state.lstm[0][:, slots], state.lstm[1][:, slots])
        starts = None if state.episode_start is None else state.episode_start[slots]
        if self.layout is not None and self.layout.extended:
            from ..envs.sb3_inputs import network_inputs

            rows = network_inputs(self.layout, obs, state.latent).reshape(B * N, self.layout.width)[slots]
        else:
            rows = obs.reshape(B * N, OBS_DIM)[slots]
        try:
            probs, lstm_out = self.action_probs(rows, flat_mask[slots], lstm_in, starts)
        except ValueError as exc:   # torch's distributions refuse non-finite logits, in several lines
            raise ValueError(one_line(f"{self.name} cannot act: {exc}")) from None
        if not np.isfinite(probs).all():
            raise ValueError(f"{self.name} cannot act: its network gives non-finite action probabilities "
                             f"(its outputs overflow)")
        probs = probs * flat_mask[slots]
        total = probs.sum(axis=1, keepdims=True)
        valid = total[:, 0] > 0
        probs = np.where(valid[:, None], probs / np.where(total > 0, total, 1.0), 0.0)
        if self.deterministic:
            chosen = probs.argmax(axis=1)
        else:
            u = state.rng.random(slots.size)
            chosen = (u[:, None] >= np.cumsum(probs, axis=1)[:, :-1]).sum(axis=1)
        chosen = np.where(valid, chosen, int(Action.GO))
        actions[slots] = chosen
        actions[~pending.reshape(B * N)] = int(Action.GO)

        new = NetworkPolicyState(B, N, state.rng, latent=state.latent)
        if self.recurrent:
            h, c = state.lstm[0].copy(), state.lstm[1].copy()
            h[:, slots], c[:, slots] = lstm_out
            new.lstm = (h, c)
            new.episode_start = state.episode_start.copy()
            new.episode_start[slots] = False
        return actions.reshape(B, N), new


def check_load_args(path: Any, deterministic: Any, trust: Any) -> Path:
    """``path`` as a Path; a one-line ValueError unless ``path`` is a str or os.PathLike,
    ``deterministic`` True, False or None and ``trust`` True or False (the arguments of the loaders)."""
    if not isinstance(path, (str, os.PathLike)) or not isinstance(os.fspath(path), str):
        raise ValueError(f"path must be a str or os.PathLike naming a model file, got {path!r:.100}")
    if deterministic is not None and not isinstance(deterministic, (bool, np.bool_)):
        raise ValueError(f"deterministic must be True, False or None, got {deterministic!r:.100}")
    if not isinstance(trust, (bool, np.bool_)):
        raise ValueError(f"trust must be True or False, got {trust!r:.100}")
    return Path(path)


def check_weights(source: str | Path, saved: Any, expected: Mapping[str, Any]) -> None:
    """A one-line ValueError naming ``source`` (the file) and the tensor unless ``saved`` is a
    dict holding exactly the tensors of ``expected`` (a network's ``state_dict()``), each a torch
    tensor or numpy array of the same dtype and shape as the network's, with every value finite.
    A tensor the network shares under two names (SB3 before 1.7 saved a shared features
    extractor once) may be saved under one of them."""
    import torch

    if not isinstance(saved, Mapping):
        raise ValueError(f"{source} holds {type(saved).__name__}, not a dict of weight tensors")
    for key in saved:
        if not isinstance(key, str):
            raise ValueError(f"{source} names a tensor {key!r:.60}, not by a string")
    present = {(t.data_ptr(), tuple(t.shape)) for k, t in expected.items()
               if k in saved and isinstance(t, torch.Tensor)}
    missing = [k for k, t in expected.items() if k not in saved   # a tensor shared under two names
               and not (isinstance(t, torch.Tensor) and (t.data_ptr(), tuple(t.shape)) in present)]
    if missing:
        raise ValueError(f"{source} has no tensor {missing[0]} of the network"
                         + (f" (nor {len(missing) - 1} more)" if len(missing) > 1 else ""))
    extra = [k for k in saved if k not in expected]
    if extra:
        raise ValueError(f"{source}: tensor {extra[0]:.100} is not one of the network's")
    for key, want in expected.items():
        if key not in saved:   # shared with a saved tensor, checked under that name
            continue
        got = saved[key]
        if not isinstance(got, (torch.Tensor, np.ndarray)):
            raise ValueError(f"{source}: tensor {key} is a {type(got).__name__}, not a tensor")
        dtype, want_dtype = (str(t.dtype).removeprefix("torch.") for t in (got, want))
        if dtype != want_dtype:
            raise ValueError(f"{source}: tensor {key} is {dtype}, the network's is {want_dtype}")
        if tuple(got.shape) != tuple(want.shape):
            raise ValueError(f"{source}: tensor {key} has shape {tuple(got.shape)}, the network's "
                             f"{tuple(want.shape)}")
        finite = torch.isfinite(got).all() if isinstance(got, torch.Tensor) else np.isfinite(got).all()
        if not finite:
            raise ValueError(f"{source}: tensor {key} holds NaN or infinite values; a model with "
                             f"non-finite weights cannot act")

