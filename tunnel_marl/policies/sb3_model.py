"""A trained Stable-Baselines3 model zip as a batched policy: reading it safely, and acting.

Contract
--------
* SB3 (and torch) are imported lazily inside functions, so importing this module never needs
  the ``train`` extra.
* :func:`load_sb3_policy` (behind :func:`tunnel_marl.policies.load.load_policy` for a file) reads
  which algorithm saved a zip from the zip itself (:func:`saved_algorithm`: the module of the
  stored policy class, and the PPO-only ``clip_range`` entry) and loads it with that class:
  ``MaskablePPO``, ``RecurrentPPO`` or ``PPO``. (Trying classes in turn is unsafe: ``PPO.load``
  silently accepts a RecurrentPPO zip and would then act without the LSTM state.) A missing
  file, a file that is not an SB3 zip, a zip of another algorithm, or a failing load raise a
  one-line ``ValueError`` naming the file. So is a bad argument
  (:func:`tunnel_marl.policies.network.check_load_args`).
* The weights are checked after either load
  (:func:`tunnel_marl.policies.network.check_weights`): ``policy.pth``, read with
  ``torch.load(weights_only=True)``, must hold exactly the tensors of the policy's network
  (SB3 itself would fall back to a partial load for a zip missing some of them), each with the
  network's dtype and shape and every value finite. Anything else (a missing, extra, misshapen
  or mistyped tensor, a NaN or an inf) is a one-line ``ValueError`` naming the file and the
  tensor, so a broken model never reaches a run.
* Model files are data: an SB3 zip stores most attributes as cloudpickle entries
  (``:serialized:`` in its ``data`` JSON), and unpickling one runs whatever code it
  holds. By default :func:`load_sb3_policy` unpickles nothing: it reads the ``data`` JSON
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
* :func:`load_model` is the one SB3 load, behind :func:`load_sb3_policy` and a resumed training
  run (:mod:`tunnel_marl.training.driver`), which passes the values it trains on (learning
  rate, clip range) in place of the acting-only constants. Its errors are one line: torch's
  warnings while it reads the weights are not passed on, and torch's advice to read them
  with ``weights_only=False`` (running the file) is replaced by what the file holds.
* :class:`SB3Policy` acts as every :class:`~tunnel_marl.policies.network.NetworkPolicy` does
  (masks, argmax or seeded sampling, the state, the recurrent timing: that module's docstring);
  it gives the model's action probabilities (MaskablePPO gets the action masks; RecurrentPPO
  its LSTM states).
* A MaskablePPO model with :class:`tunnel_marl.envs.sb3_policy.TunnelPolicy` (the
  symmetry-breaking methods) carries its :class:`~tunnel_marl.envs.sb3_inputs.InputLayout`
  (``layout``), and acts by sampling when it was trained with ``sample_actions`` (unless
  ``deterministic`` says otherwise). A safe load rebuilds this policy class and its
  observation space from the layout stored readably in ``policy_kwargs``.
"""

from __future__ import annotations

import base64
import contextlib
import importlib
import io
import json
import pickletools
import re
import sys
import warnings
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..model.spaces import N_ACTIONS
from ..util.formatting import one_line
from .network import TRUST_HINT, NetworkPolicy, check_load_args, check_weights

__all__ = ["ALGORITHM_CLASSES", "ENVIRONMENT_ATTRIBUTE", "MOVED_MODULES", "POLICY_KWARG_CLASSES", "SB3Policy",
           "algorithm_class", "load_model", "load_sb3_policy", "safe_custom_objects", "saved_algorithm",
           "saved_environment"]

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
_CLASS_REPR = re.compile(r"^<class '([\w.]+)'>$")
ENVIRONMENT_ATTRIBUTE = "tunnel_marl_environment"
"""The model attribute in which the project's training records the environment (``tunnel_marl_vN``)
it trained on (:func:`tunnel_marl.training.driver.save_model`); SB3 stores a string attribute as
plain JSON in the zip's ``data`` entry, so :func:`saved_environment` reads it without unpickling."""


def _zip_data(p: Path) -> Any:
    """The parsed JSON of the SB3 zip ``p``'s ``data`` entry (exceptions of zipfile and json pass on)."""
    with zipfile.ZipFile(p) as zf:
        return json.loads(zf.read("data"))


def saved_environment(path: str | Path) -> str | None:
    """The environment the SB3 zip at ``path`` records it was trained on (:data:`ENVIRONMENT_ATTRIBUTE`),
    read without unpickling anything; None when it records none (a zip saved outside the project's
    training, or before it recorded one) or is not a readable zip."""
    try:
        data = _zip_data(Path(path))
    except Exception:  # noqa: BLE001 - an unreadable file records nothing; loading it reports why
        return None
    env = data.get(ENVIRONMENT_ATTRIBUTE) if isinstance(data, dict) else None
    return env if isinstance(env, str) else None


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
        data = _zip_data(p)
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


class SB3Policy(NetworkPolicy):
    """A trained SB3 model (MaskablePPO, RecurrentPPO or PPO) acting for every robot (parameter sharing)."""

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

    def lstm_shape(self) -> tuple[int, int]:
        """(layers, hidden size) of a RecurrentPPO actor's LSTM."""
        n_layers, _, hidden = self.model.policy.lstm_hidden_state_shape
        return int(n_layers), int(hidden)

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


def load_sb3_policy(path: str | Path, deterministic: bool | None = None, trust: bool = False) -> SB3Policy:
    """A saved MaskablePPO, RecurrentPPO or PPO zip as an :class:`SB3Policy` named ``learned:<stem>``.

    ``deterministic=False`` samples actions (reproducibly under ``initial_state``'s seed);
    None (the default) acts as the model was trained to: argmax, or sampling for a
    ``TunnelPolicy`` trained with ``sample_actions``.
    By default nothing in the file is unpickled (module docstring); ``trust=True`` lets
    SB3 unpickle the file's entries, which runs any code they hold. Either way the weights
    are checked (:func:`~tunnel_marl.policies.network.check_weights`). A one-line ``ValueError``
    for a bad argument or file.
    """
    p = check_load_args(path, deterministic, trust)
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
        data = _zip_data(p)
    except Exception as exc:  # noqa: BLE001 - any failure here means a corrupt file
        raise ValueError(one_line(f"cannot load a {cls.__name__} model from {p} (its data entry is "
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
        raise ValueError(one_line(f"cannot load a {cls.__name__} model from {p} "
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
        raise ValueError(one_line(f"cannot load a {cls.__name__} model from {path} (policy.pth is not "
                                   f"a readable weights file: {_load_error(exc)})")) from None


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
                         f"of a standard MLP policy; {TRUST_HINT}")
    module, name = named
    policy_kwargs = _policy_kwargs(path, data.get("policy_kwargs", {}))
    if named == _TUNNEL_POLICY:
        from ..envs.sb3_inputs import InputLayout

        try:
            low, high = InputLayout.from_dict(policy_kwargs.get("inputs")).bounds()
        except (TypeError, ValueError) as exc:
            raise ValueError(one_line(f"{path}: policy_kwargs inputs is not an input layout "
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
                         f"rebuild; {TRUST_HINT}")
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
                                 f"does not rebuild; {TRUST_HINT}")
            module, name = POLICY_KWARG_CLASSES[m.group(1)]
            value = getattr(__import__(module, fromlist=[name]), name)
        elif isinstance(value, str) and value.startswith("<"):
            raise ValueError(f"{path}: policy_kwargs {key} holds code ({value[:60]}); "
                             f"{TRUST_HINT}")
        out[key] = value
    return out
