"""Learned controllers: a trained Stable-Baselines3 model behind the batched :class:`Policy` interface.

Contract
--------
* SB3 (and torch) are imported lazily inside functions, so ``import tunnel_marl`` and
  ``import tunnel_marl.policies.learned`` never need the ``train`` extra.
* :func:`load_policy` reads which algorithm saved a zip from the zip itself
  (:func:`saved_algorithm`: the module of the stored policy class, and the PPO-only
  ``clip_range`` entry) and loads it with that class: ``MaskablePPO``, ``RecurrentPPO``
  or ``PPO``. (Trying classes in turn is unsafe: ``PPO.load`` silently accepts a
  RecurrentPPO zip and would then act without the LSTM state.) A missing file, a file
  that is not an SB3 zip, a zip of another algorithm, or a failing load raise a
  one-line ``ValueError`` naming the file. So is a bad argument (``path`` not a str or
  ``os.PathLike``, ``deterministic`` not True, False or None, ``trust`` not True or False).
* The weights are checked after either load (:func:`check_weights`): ``policy.pth``, read
  with ``torch.load(weights_only=True)``, must hold exactly the tensors of the policy's
  network (SB3 itself would fall back to a partial load for a zip missing some of them),
  each with the network's dtype and shape and every value finite. Anything else (a
  missing, extra, misshapen or mistyped tensor, a NaN or an inf) is a one-line
  ``ValueError`` naming the file and the tensor, so a broken model never reaches a run.
* Model files are data: an SB3 zip stores most attributes as cloudpickle entries
  (``:serialized:`` in its ``data`` JSON), and unpickling one runs whatever code it
  holds. By default :func:`load_policy` unpickles nothing: it reads the ``data`` JSON
  and the tensors (SB3 reads the ``.pth`` files with ``torch.load(weights_only=True)``,
  also torch's own default since 2.6)
  and passes SB3 ``custom_objects`` for every pickled entry (:func:`safe_custom_objects`):
  the policy class of the algorithm (checked against the class the pickle names, read
  with :mod:`pickletools` without running it), the spaces of
  :mod:`tunnel_marl.envs.sb3_vec_env`, ``policy_kwargs`` rebuilt from their readable JSON
  copies (classes only from :data:`POLICY_KWARG_CLASSES`), constant schedules and empty
  training buffers. A zip with any other pickled entry is refused. Such a model acts
  exactly like the trusted load; its schedules are constants (learning rate 0), so it
  is not meant for further training. ``trust=True`` loads with SB3's own unpickling
  instead, which runs the file's code: only for files you trust.
* :func:`load_model` is the one SB3 load, behind :func:`load_policy` and a resumed training
  run (:mod:`tunnel_marl.training.driver`), which passes the values it trains on (learning
  rate, clip range) in place of the acting-only constants. Its errors are one line: torch's
  warnings while it reads the weights are not passed on, and torch's advice to read them
  with ``weights_only=False`` (running the file) is replaced by what the file holds.
* :class:`SB3Policy` flattens ``(B, N, OBS_DIM)`` observations to ``(B*N, OBS_DIM)``
  (slot ``b * N + i``, as in :mod:`tunnel_marl.envs.sb3_vec_env`) and computes the policy's
  action probabilities for the slots it must decide (MaskablePPO gets the action masks;
  for every model the probabilities of masked actions are set to 0 and the rest
  renormalised). ``deterministic=True`` takes the most probable action (ties: GO), as
  SB3's ``predict(deterministic=True)``; ``deterministic=False`` samples from the
  probabilities with the ``np.random.Generator`` that :meth:`SB3Policy.initial_state`
  seeds from its ``seed`` (torch's global RNG is never used, so evaluation is
  reproducible under a seed). Robots with no decision pending (action mask
  ``[1, 0]``) always get ``Action.GO``. Actions are ``(B, N)`` int64. Should the network
  still give no finite probabilities (finite weights whose outputs overflow), ``act`` raises
  a one-line ``ValueError`` naming the policy.
* A MaskablePPO model with :class:`tunnel_marl.envs.sb3_policy.TunnelPolicy` (the
  symmetry-breaking methods) carries its :class:`~tunnel_marl.envs.sb3_inputs.InputLayout`:
  ``act`` feeds it the rows of :func:`tunnel_marl.envs.sb3_inputs.network_inputs` (the
  observation, each robot's latent of the trial, its index for separate networks, zeros
  where the critic's global state goes), and acts by sampling when it was trained with
  ``sample_actions`` (unless ``deterministic`` says otherwise). A safe load rebuilds
  this policy class and its observation space from the layout stored readably in
  ``policy_kwargs``.
* State: :class:`SB3PolicyState`, the generator (stochastic mode), and for RecurrentPPO
  the actor's LSTM hidden and cell states of the B*N slots, ``(n_layers, B*N, hidden)``
  float32 each, plus per-slot episode-start flags (all True at first: SB3 resets a
  slot's LSTM state on an episode start). ``act`` returns a new state object (the
  generator is shared and advances). ``act(..., state=None)`` uses a fresh unseeded
  state.
* Recurrent timing: in training the event-driven VecEnv gives a tunnel's N slots an
  observation only when some robot *of that tunnel* must decide, while
  :func:`tunnel_marl.evaluation.evaluate.evaluate` calls ``act`` on every tick where any robot of
  the whole batch has a decision pending. So ``act`` advances the LSTM only for the
  tunnels where at least one robot has a decision pending (``action_mask[b, :, 1]``
  true for some robot), feeding all N slots of such a tunnel, and keeps the old state
  (and episode-start flags) of every other tunnel: each tunnel's LSTM then sees exactly
  the observation sequence it would see in training. Non-recurrent models are
  evaluated only on the slots with a pending decision.
"""

from __future__ import annotations

import base64
import contextlib
import importlib
import io
import json
import os
import pickletools
import re
import sys
import warnings
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..model.spaces import N_ACTIONS, OBS_DIM, Action

__all__ = ["ALGORITHM_CLASSES", "POLICY_KWARG_CLASSES", "SB3Policy", "SB3PolicyState", "algorithm_class",
           "check_load_args", "check_weights", "load_model", "load_policy", "safe_custom_objects",
           "saved_algorithm"]

ALGORITHM_CLASSES: dict[str, tuple[str, str]] = {
    "maskable_ppo": ("sb3_contrib", "MaskablePPO"),
    "ppo": ("stable_baselines3", "PPO"),
    "recurrent_ppo": ("sb3_contrib", "RecurrentPPO"),
}
"""Algorithm name -> (package, class) of the models :func:`load_policy` loads."""
_POLICY_MODULES = {
    "sb3_contrib.common.maskable.policies": "maskable_ppo",
    "tunnel_marl.envs.sb3_policy": "maskable_ppo",
    "sb3_contrib.common.recurrent.policies": "recurrent_ppo",
    "stable_baselines3.common.policies": "ppo",
}
_POLICY_CLASSES: dict[str, tuple[str, str]] = {
    "maskable_ppo": ("sb3_contrib.common.maskable.policies", "MaskableActorCriticPolicy"),
    "ppo": ("stable_baselines3.common.policies", "ActorCriticPolicy"),
    "recurrent_ppo": ("sb3_contrib.common.recurrent.policies", "RecurrentActorCriticPolicy"),
}
"""Algorithm -> (module, class) of the MLP policy a safe load rebuilds (``MlpPolicy`` / ``MlpLstmPolicy``)."""
_TUNNEL_POLICY = ("tunnel_marl.envs.sb3_policy", "TunnelPolicy")
"""The MaskablePPO policy of the symmetry-breaking methods, which a safe load also rebuilds."""

POLICY_KWARG_CLASSES: dict[str, tuple[str, str]] = {
    **{f"torch.nn.modules.activation.{n}": ("torch.nn", n)
       for n in ("ReLU", "Tanh", "ELU", "LeakyReLU", "GELU", "SiLU", "Sigmoid", "Softplus")},
    **{f"torch.optim.{m}.{n}": ("torch.optim", n)
       for m, n in (("adam", "Adam"), ("adamw", "AdamW"), ("rmsprop", "RMSprop"), ("sgd", "SGD"))},
    "tunnel_marl.envs.sb3_features.ScaledObservation": ("tunnel_marl.envs.sb3_features", "ScaledObservation"),
    # its name in model files saved before the package was split into layers (MOVED_MODULES)
    "tunnel_marl.sb3_features.ScaledObservation": ("tunnel_marl.envs.sb3_features", "ScaledObservation"),
    "stable_baselines3.common.torch_layers.FlattenExtractor":
        ("stable_baselines3.common.torch_layers", "FlattenExtractor"),
}
"""Classes a safe load accepts in ``policy_kwargs`` (JSON ``<class 'NAME'>``) -> (module, name)."""

MOVED_MODULES: dict[str, str] = {"tunnel_marl.sb3_features": "tunnel_marl.envs.sb3_features"}
"""Old -> new name of the project's modules that model files saved before the package was split
into layers name (the shipped policy among them); a trusted load resolves the old names."""

_ACTING_ONLY: dict[str, Any] = {
    "learning_rate": 0.0, "clip_range": 0.0, "clip_range_vf": None, "_last_obs": None,
    "_last_episode_starts": None, "_last_original_obs": None, "_last_lstm_states": None,
    "ep_info_buffer": None, "ep_success_buffer": None, "rollout_buffer_class": None,
    "action_noise": None, "env": None,
}
"""Pickled entries a safe load replaces by constants or empties (``lr_schedule`` is rebuilt too)."""
_TRUST_HINT = "load it with trust=True (benchmark --trust-model), which runs its code, only if you trust it"
_CLASS_REPR = re.compile(r"^<class '([\w.]+)'>$")


def saved_algorithm(path: str | Path) -> str:
    """Which algorithm saved the SB3 zip at ``path`` (a key of :data:`ALGORITHM_CLASSES`).

    Read from the zip's ``data`` entry without unpickling anything: the module of the
    stored policy class (the policy classes of MaskablePPO, RecurrentPPO and PPO live in
    different modules) and the PPO-family ``clip_range`` entry. ``ValueError`` otherwise.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"no model file (or RLlib checkpoint directory) at {p}")
    try:
        with zipfile.ZipFile(p) as zf:
            data = json.loads(zf.read("data"))
    except (zipfile.BadZipFile, KeyError, ValueError, OSError) as exc:
        raise ValueError(f"{p} is not a Stable-Baselines3 model zip ({type(exc).__name__}: {exc})") from None
    policy_class = data.get("policy_class") if isinstance(data, dict) else None
    module = policy_class.get("__module__") if isinstance(policy_class, dict) else None
    if module not in _POLICY_MODULES or "clip_range" not in data:
        raise ValueError(f"{p} holds no MaskablePPO, RecurrentPPO or PPO model with a standard policy "
                         f"(policy class from module {module!r})")
    return _POLICY_MODULES[module]


def algorithm_class(algo: str, purpose: str = "loading a learned policy") -> type:
    """The SB3 class of ``algo`` (a key of :data:`ALGORITHM_CLASSES`), with torch present.

    ``ValueError`` naming the missing package and the extra to install otherwise.
    """
    if algo not in ALGORITHM_CLASSES:
        raise ValueError(f"unknown algorithm {algo!r}; allowed: {', '.join(ALGORITHM_CLASSES)}")
    package, name = ALGORITHM_CLASSES[algo]
    try:
        import torch  # noqa: F401

        module = __import__(package, fromlist=[name])
    except ImportError as exc:
        raise ValueError(f"{purpose} with {algo} needs torch and {package.replace('_', '-')} "
                         f"({exc.name} is missing): pip install -e '.[train]'") from exc
    return getattr(module, name)


def _algo_of(model: Any) -> str:
    try:
        from sb3_contrib import MaskablePPO, RecurrentPPO
    except ImportError:
        return "ppo"
    if isinstance(model, MaskablePPO):
        return "maskable_ppo"
    if isinstance(model, RecurrentPPO):
        return "recurrent_ppo"
    return "ppo"


@dataclass
class SB3PolicyState:
    """Per-batch state of an :class:`SB3Policy` (see the module docstring)."""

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


class SB3Policy:
    """A trained SB3 model (MaskablePPO, RecurrentPPO or PPO) acting for every robot (parameter sharing)."""

    layout: Any = None
    """The model's :class:`~tunnel_marl.envs.sb3_inputs.InputLayout` (None: the observation alone)."""

    def __init__(self, model: Any, name: str = "learned", deterministic: bool | None = None) -> None:
        self.model = model
        self.name = name
        self.layout = getattr(getattr(model, "policy", None), "layout", None)
        if deterministic is None:
            deterministic = not (self.layout is not None and self.layout.sample_actions)
        self.deterministic = bool(deterministic)
        self.algo = _algo_of(model)
        self.maskable = self.algo == "maskable_ppo"
        self.recurrent = self.algo == "recurrent_ppo"

    def __repr__(self) -> str:
        return (f"SB3Policy({type(self.model).__name__}, name={self.name!r}, "
                f"deterministic={self.deterministic})")

    def initial_state(self, num_envs: int, n_robots: int, seed: int | None = None,
                      trials: np.ndarray | None = None) -> SB3PolicyState:
        """Fresh state for ``num_envs`` tunnels of ``n_robots`` robots; ``seed`` seeds the sampling
        (one generator for the batch). A policy with a latent input draws each robot's latent from
        (``seed``, trial, robot) (:func:`tunnel_marl.envs.sb3_inputs.latents`; ``trials`` default
        ``0 .. num_envs-1``, ``seed`` None: a random one). ValueError when the policy has separate
        networks for another number of robots."""
        state = SB3PolicyState(int(num_envs), int(n_robots))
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
            n_layers, _, hidden = self.model.policy.lstm_hidden_state_shape
            slots = state.num_envs * state.n_robots
            state.lstm = (np.zeros((n_layers, slots, hidden), np.float32),
                          np.zeros((n_layers, slots, hidden), np.float32))
            state.episode_start = np.ones(slots, bool)
        return state

    def action_probs(self, obs: np.ndarray, action_mask: np.ndarray,
                     lstm: tuple[np.ndarray, np.ndarray] | None = None,
                     episode_start: np.ndarray | None = None,
                     ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
        """The model's action probabilities ``(M, N_ACTIONS)`` float64 for ``(M, OBS_DIM)`` slots.

        RecurrentPPO: ``lstm`` ``(n_layers, M, hidden)`` states and ``(M,)`` episode
        starts go in, the advanced states come out; other models return ``None`` there.
        """
        import torch as th

        policy = self.model.policy
        policy.set_training_mode(False)
        with th.no_grad():
            obs_t, _ = policy.obs_to_tensor(obs)
            new_lstm = None
            if self.recurrent:
                dev = policy.device
                states = (th.as_tensor(lstm[0], device=dev), th.as_tensor(lstm[1], device=dev))
                starts = th.as_tensor(np.asarray(episode_start, np.float32), device=policy.device)
                dist, (h, c) = policy.get_distribution(obs_t, states, starts)
                new_lstm = (h.cpu().numpy(), c.cpu().numpy())
            elif self.maskable:
                dist = policy.get_distribution(obs_t, action_masks=np.asarray(action_mask, bool))
            else:
                dist = policy.get_distribution(obs_t)
            probs = dist.distribution.probs.cpu().numpy().astype(np.float64)
        return probs, new_lstm

    def act(self, obs: np.ndarray, action_mask: np.ndarray,
            state: SB3PolicyState | None) -> tuple[np.ndarray, SB3PolicyState]:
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
        elif not isinstance(state, SB3PolicyState) or (state.num_envs, state.n_robots) != (B, N):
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
            raise ValueError(_one_line(f"{self.name} cannot act: {exc}")) from None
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

        new = SB3PolicyState(B, N, state.rng, latent=state.latent)
        if self.recurrent:
            h, c = state.lstm[0].copy(), state.lstm[1].copy()
            h[:, slots], c[:, slots] = lstm_out
            new.lstm = (h, c)
            new.episode_start = state.episode_start.copy()
            new.episode_start[slots] = False
        return actions.reshape(B, N), new


def load_policy(path: str | Path, deterministic: bool | None = None, trust: bool = False) -> SB3Policy:
    """Load a saved MaskablePPO, RecurrentPPO or PPO zip as an :class:`SB3Policy` named ``learned:<stem>``,
    or an RLlib checkpoint directory (:func:`tunnel_marl.policies.rllib_policy.load_rllib_policy`).

    ``deterministic=False`` samples actions (reproducibly under ``initial_state``'s seed);
    None (the default) acts as the model was trained to: argmax, or sampling for a
    ``TunnelPolicy`` trained with ``sample_actions``.
    By default nothing in the file is unpickled (module docstring); ``trust=True`` lets
    SB3 unpickle the file's entries, which runs any code they hold. Either way the weights
    are checked (:func:`check_weights`). A one-line ``ValueError`` for a bad argument or file.
    """
    p = check_load_args(path, deterministic, trust)
    if p.is_dir():   # an RLlib checkpoint (tunnel_marl.policies.rllib_policy)
        from .rllib_policy import load_rllib_policy

        return load_rllib_policy(p, deterministic=True if deterministic is None else deterministic,
                                 trust=trust)
    algo = saved_algorithm(p)
    model = load_model(p, algo, trust=trust, device="cpu")
    return SB3Policy(model, name=f"learned:{p.stem}", deterministic=deterministic)


def load_model(path: str | Path, algo: str, trust: bool = False, training: dict[str, Any] | None = None,
               **load_kwargs: Any) -> Any:
    """The SB3 model of ``algo`` saved at ``path``, loaded as the module docstring says: nothing
    unpickled (:func:`safe_custom_objects`) unless ``trust``.

    ``training`` replaces acting-only entries of a safe load (``learning_rate``, ``clip_range``,
    ...: keys of ``_ACTING_ONLY``) by the values the model is to train on, so that a safely
    loaded model trains on (a resumed run). ``load_kwargs`` go to SB3's ``load`` (``env``,
    ``device``, ``tensorboard_log``); with an ``env`` its observation width must be the model's.
    Any failure is a one-line ``ValueError`` naming the file; torch's warnings while it reads the
    weights, and its advice to load them with ``weights_only=False``, are not passed on.
    """
    p = Path(path)
    cls = algorithm_class(algo)
    saved = _saved_weights(p, cls)
    try:
        with zipfile.ZipFile(p) as zf:
            data = json.loads(zf.read("data"))
    except Exception as exc:  # noqa: BLE001 - any failure here means a corrupt file
        raise ValueError(_one_line(f"cannot load a {cls.__name__} model from {p} (its data entry is "
                                   f"not readable JSON: {type(exc).__name__}: {exc})")) from None
    env = load_kwargs.get("env")
    space = data.get("observation_space") if isinstance(data, dict) else None
    shape = space.get("_shape") if isinstance(space, dict) else None
    if env is not None and shape is not None and list(env.observation_space.shape) != list(shape):
        raise ValueError(f"{p}: the model reads {shape[0] if shape else 0} inputs per robot, this "
                         f"environment gives {env.observation_space.shape[0]}")
    custom = None
    if not trust:
        extra = set(training or {}) - set(_ACTING_ONLY)
        if extra:
            raise ValueError(f"training may replace only {', '.join(sorted(_ACTING_ONLY))}, not "
                             f"{', '.join(sorted(extra))}")
        custom = {**safe_custom_objects(p, data, algo), **(training or {})}
    try:
        with warnings.catch_warnings(record=True) as caught, \
                (_moved_modules() if trust else contextlib.nullcontext()):
            warnings.simplefilter("always")
            model = cls.load(str(p), custom_objects=custom, **load_kwargs)
    except Exception as exc:  # noqa: BLE001 - any failure here means a corrupt or incompatible file
        raise ValueError(_one_line(f"cannot load a {cls.__name__} model from {p} "
                                   f"({_load_error(exc)})")) from None
    if _algo_of(model) != algo:
        raise ValueError(f"{p} loaded as {type(model).__name__}, expected {cls.__name__}")
    check_weights(f"{p} (policy.pth)", saved, model.policy.state_dict())
    for w in caught:   # SB3's warnings about a model that passed the checks (torch's are not passed on)
        if "torch" not in str(w.filename):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return model


_WEIGHTS_ONLY = re.compile(r"Weights only load failed.*?(WeightsUnpickler error:\s*(?P<why>.*?)\s*"
                           r"(Check the documentation|$)|$)", re.S)


def _load_error(exc: Exception) -> str:
    """What went wrong in a load, for a message: torch's refusal of a weights file that holds more
    than tensors is said as such (torch's own text advises ``weights_only=False``, i.e. running the
    file; SB3 reads weights as tensors only, so no trust would load it)."""
    m = _WEIGHTS_ONLY.search(str(exc))
    if m is None:
        return f"{type(exc).__name__}: {exc}"
    why = (m.group("why") or "").strip()
    return f"a weights file holds more than tensors{f': {why}' if why else ''}; it cannot be loaded"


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


def _saved_weights(path: Path, cls: type) -> Any:
    """The object in the zip's ``policy.pth`` (``torch.load(weights_only=True)``, which runs no code)."""
    import torch

    try:
        with zipfile.ZipFile(path) as zf:
            raw = zf.read("policy.pth")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # torch's warnings about the file are not passed on
            return torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure here means a corrupt weights entry
        raise ValueError(_one_line(f"cannot load a {cls.__name__} model from {path} (policy.pth is not "
                                   f"a readable weights file: {_load_error(exc)})")) from None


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


@contextlib.contextmanager
def _moved_modules() -> Iterator[None]:
    """While SB3 unpickles a trusted file: each old module name of :data:`MOVED_MODULES` is its new module."""
    added = [old for old in MOVED_MODULES if old not in sys.modules]
    for old in added:
        sys.modules[old] = importlib.import_module(MOVED_MODULES[old])
    try:
        yield
    finally:
        for old in added:
            sys.modules.pop(old, None)


def safe_custom_objects(path: Path, data: dict[str, Any], algo: str) -> dict[str, Any]:
    """SB3 ``custom_objects`` replacing every pickled entry of ``data`` (a zip's ``data`` JSON).

    Built from this project's code only (module docstring); ``ValueError`` naming the
    entry for one this function cannot rebuild, so that nothing is ever unpickled.
    """
    import gymnasium

    from ..envs.shared import observation_bounds

    module, name = _POLICY_CLASSES[algo]
    named = _pickled_global(data.get("policy_class"))
    allowed = [(module, name)] + ([_TUNNEL_POLICY] if algo == "maskable_ppo" else [])
    if named not in allowed:
        raise ValueError(f"{path}: policy class {named or 'unreadable'} is not the {module}.{name} "
                         f"of a standard MLP policy; {_TRUST_HINT}")
    module, name = named
    policy_kwargs = _policy_kwargs(path, data.get("policy_kwargs", {}))
    if named == _TUNNEL_POLICY:
        from ..envs.sb3_inputs import InputLayout

        try:
            low, high = InputLayout.from_dict(policy_kwargs.get("inputs")).bounds()
        except (TypeError, ValueError) as exc:
            raise ValueError(_one_line(f"{path}: policy_kwargs inputs is not an input layout "
                                       f"({exc})")) from None
    else:
        low, high = observation_bounds()
    _check_space(path, data, "observation_space", {"_shape": [low.size], "dtype": "float32"})
    _check_space(path, data, "action_space", {"n": str(N_ACTIONS)})
    custom: dict[str, Any] = {
        "policy_class": getattr(__import__(module, fromlist=[name]), name),
        "observation_space": gymnasium.spaces.Box(low, high, (low.size,), np.float32),
        "action_space": gymnasium.spaces.Discrete(N_ACTIONS),
        "policy_kwargs": policy_kwargs,
        "lr_schedule": _zero_schedule,
        **_ACTING_ONLY,
    }
    pickled = sorted(k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v)
    unknown = [k for k in pickled if k not in custom]
    if unknown:
        raise ValueError(f"{path} holds pickled entries {', '.join(unknown)} that a safe load cannot "
                         f"rebuild; {_TRUST_HINT}")
    return custom


def _zero_schedule(progress_remaining: float) -> float:
    """The learning-rate schedule of a safely loaded model: 0 throughout (it acts, it does not train)."""
    return 0.0


def _pickled_global(entry: Any) -> tuple[str, str] | None:
    """(module, name) when ``entry`` is a pickled reference to one global, read without unpickling."""
    if not isinstance(entry, dict) or not isinstance(entry.get(":serialized:"), str):
        return None
    try:
        ops = list(pickletools.genops(base64.b64decode(entry[":serialized:"], validate=True)))
    except Exception:  # noqa: BLE001 - any malformed payload is simply not a class reference
        return None
    codes = [op.name for op, _, _ in ops if op.name not in ("PROTO", "FRAME", "MEMOIZE")]
    strings = [arg for op, arg, _ in ops if op.name in ("SHORT_BINUNICODE", "BINUNICODE")]
    if codes != ["SHORT_BINUNICODE", "SHORT_BINUNICODE", "STACK_GLOBAL", "STOP"] or len(strings) != 2:
        return None
    return strings[0], strings[1]


def _check_space(path: Path, data: dict[str, Any], key: str, expected: dict[str, Any]) -> None:
    """ValueError unless the readable copy of ``data[key]`` shows the ``expected`` attributes."""
    entry = data.get(key)
    got = {k: entry.get(k) for k in expected} if isinstance(entry, dict) else None
    if got != expected:
        raise ValueError(f"{path}: {key} {got} does not match this environment's {expected}")


def _policy_kwargs(path: Path, entry: Any) -> dict[str, Any]:
    """``policy_kwargs`` from their readable JSON copy; classes only from :data:`POLICY_KWARG_CLASSES`."""
    if not isinstance(entry, dict):
        raise ValueError(f"{path}: policy_kwargs is {type(entry).__name__}, not a dict")
    out: dict[str, Any] = {}
    for key, value in entry.items():
        if key.startswith(":") or key == "device":
            continue
        m = _CLASS_REPR.match(value) if isinstance(value, str) else None
        if m:
            if m.group(1) not in POLICY_KWARG_CLASSES:
                raise ValueError(f"{path}: policy_kwargs {key} is the class {m.group(1)}, which a safe load "
                                 f"does not rebuild; {_TRUST_HINT}")
            module, name = POLICY_KWARG_CLASSES[m.group(1)]
            value = getattr(__import__(module, fromlist=[name]), name)
        elif isinstance(value, str) and value.startswith("<"):
            raise ValueError(f"{path}: policy_kwargs {key} holds code ({value[:60]}); "
                             f"{_TRUST_HINT}")
        out[key] = value
    return out


def _one_line(message: str, limit: int = 400) -> str:
    """``message`` on one line (whitespace runs collapsed), cut to ``limit`` characters."""
    text = " ".join(message.split())
    return text if len(text) <= limit else text[:limit - 3] + "..."
