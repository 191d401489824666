"""The policies a command runs by name: every controller of the registry, the shipped learned
policy and the user's model files, each loaded and labelled once (``benchmark`` and ``render``).

Contract
--------
* :func:`resolve_policies` returns a :class:`BenchPolicy` per policy, in this order: every
  controller of the registry (:data:`tunnel_marl.policies.POLICY_NAMES`, built by
  :func:`~tunnel_marl.policies.make_policy` with its defaults: a controller added there is
  benchmarked with no change here), the shipped learned policy :data:`SHIPPED_POLICY` as
  ``"shipped"`` (when asked for, the file exists and the ``train`` extra is installed;
  otherwise a note, and the run goes on), then each model file as ``"learned:<stem>"``, or
  ``"learned:<directory>"`` for the generic names :data:`GENERIC_MODEL_STEMS` of a training run
  (made unique with ``-2``, ``-3`` ...).
* Model files are data: they load through :func:`tunnel_marl.policies.load.load_policy` without
  running their code unless ``trust_models``; the shipped policy always loads that safe way. A
  model that is missing or cannot be loaded, or a shipped file that exists but cannot be loaded,
  is a one-line ``ValueError`` naming it, raised before any policy is evaluated (all the paths
  are checked before anything slow is loaded).
* Speed (:func:`compiled_form`): a loaded SB3 model whose actor is a plain ``MlpPolicy`` acting
  by argmax runs as its export :func:`tunnel_marl.policies.mlp.from_sb3`, inside the compiled
  trial loop (the same actions on the same observations, to float32 rounding: the tests); any
  other network runs through torch.
* A model file that records another environment version than the installed one
  (:func:`model_environment`: a JSON model's ``environment``, an SB3 zip's own record, or the
  ``config.json`` of the training run beside it) gets a note naming both: its rows measure it on
  the installed model.
* Names of files (:func:`model_source`): a policy records where it came from as ``"shipped"``
  for the shipped policy, and any other model by its path relative to the repository (or to
  the current directory outside it; :func:`tunnel_marl.util.formatting.shown_path`), never by
  an absolute path of the machine that ran it.
"""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._version import ENV_NAME
from ..util.formatting import shown_path
from . import POLICY_NAMES, make_policy
from .load import load_policy

__all__ = ["GENERIC_MODEL_STEMS", "SB3_EXAMPLE", "SHIPPED_LABEL", "SHIPPED_POLICY", "BenchPolicy",
           "compiled_form", "fixed_robot_count", "load_model_file", "model_environment", "model_label",
           "model_source", "resolve_policies", "train_extra_installed"]

SHIPPED_POLICY = Path(__file__).resolve().parent.parent / "data" / "shipped_policy.json"
"""The learned policy shipped as package data (run as ``"shipped"`` when present): a compiled
network policy (:class:`~tunnel_marl.policies.mlp.MLPPolicy`), which needs no extra."""
SB3_EXAMPLE = Path(__file__).resolve().parent.parent / "data" / "maskable_ppo.zip"
"""A trained MaskablePPO model shipped as package data (the shipped policy before the compiled
networks): the examples and tests of SB3 loading and of the SB3 export."""
SHIPPED_LABEL = "shipped"
"""The name of the shipped policy, in the records and as its source."""
GENERIC_MODEL_STEMS: tuple[str, ...] = ("model", "best", "checkpoint")
"""File names a training run gives its models; such a model is named after its directory."""


@dataclass
class BenchPolicy:
    """A policy under test, with its name in the records."""

    label: str
    """Its name in the records."""
    policy: Any
    """The controller (:class:`tunnel_marl.policies.Policy`)."""
    kind: str
    """``"scripted"`` or ``"learned"``."""
    source: str | None = None
    """Where a learned policy came from (:func:`model_source`: ``"shipped"`` or a relative path)."""
    robots: int | None = None
    """The only robot count it applies to (``best_unequal``: one entrance probability per robot);
    None: every count."""

    @property
    def learned(self) -> bool:
        return self.kind == "learned"


def train_extra_installed() -> bool:
    """torch and stable-baselines3 can be imported (the ``train`` extra), without importing them."""
    return all(importlib.util.find_spec(m) is not None for m in ("torch", "stable_baselines3"))


def compiled_form(policy: Any) -> Any:
    """``policy`` as a compiled :class:`~tunnel_marl.policies.mlp.MLPPolicy` when it is an SB3
    model with a plain MLP actor acting by argmax (module docstring), else ``policy`` itself."""
    model = getattr(policy, "model", None)
    if model is None or getattr(policy, "recurrent", True) or getattr(policy, "layout", None) is not None \
            or not getattr(policy, "deterministic", False):
        return policy
    from .mlp import from_sb3

    try:
        return from_sb3(model, policy.name, sample=False)
    except ValueError:   # a network the compiled family cannot hold
        return policy


def load_model_file(path: Path, what: str, trust: bool = False) -> Any:
    """The policy of the model file ``path`` (:func:`~tunnel_marl.policies.load.load_policy`), in
    its compiled form when it has one (:func:`compiled_form`); any failure is a one-line
    ValueError starting with ``what`` and the path."""
    try:
        return compiled_form(load_policy(path, trust=trust))
    except ValueError as exc:
        raise ValueError(f"{what} {path}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a corrupt zip may raise anything inside SB3
        raise ValueError(f"{what} {path} cannot be loaded: {type(exc).__name__}: {exc}") from None


def model_label(path: Path) -> str:
    """``runs/mppo/model.zip`` -> ``mppo``; ``runs/x/policy_a.zip`` -> ``policy_a``."""
    path = Path(path)
    if path.stem in GENERIC_MODEL_STEMS and path.parent.name:
        return path.parent.name
    return path.stem


def model_source(path: Path) -> str:
    """How the records name the model file ``path``: ``"shipped"`` for :data:`SHIPPED_POLICY`, else its
    path relative to the repository or the current directory
    (:func:`~tunnel_marl.util.formatting.shown_path`)."""
    if Path(path).resolve() == SHIPPED_POLICY.resolve():
        return SHIPPED_LABEL
    return shown_path(path)


def model_environment(path: Path) -> str | None:
    """The environment (``tunnel_marl_vN``) that the model file ``path`` records it was trained on:
    a JSON model's ``environment``; for an SB3 zip the one it records itself
    (:func:`tunnel_marl.policies.sb3_model.saved_environment`), else, as for an RLlib checkpoint
    directory, that of the training run's ``config.json`` beside it (or in the checkpoint's
    parent). None when none is recorded (a zip saved elsewhere and copied out of its run
    directory) or readable."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        sources = [path]
    else:
        if path.is_file():
            from .sb3_model import saved_environment

            recorded = saved_environment(path)
            if recorded is not None:
                return recorded
        sources = ([path / "config.json"] if path.is_dir() else []) + [path.parent / "config.json"]
    for source in sources:
        try:
            data = json.loads(source.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        env = data.get("environment") if isinstance(data, dict) else None
        if isinstance(env, str):
            return env
    return None


def fixed_robot_count(policy: Any) -> int | None:
    """The one robot count a learned policy can act for (separate networks per robot), else None."""
    layout = getattr(policy, "layout", None)
    return layout.n_heads if layout is not None and layout.n_heads > 1 else None


def resolve_policies(models: Sequence[str | Path] = (), shipped: bool = True,
                     note: Callable[[str], None] = print, trust_models: bool = False) -> list[BenchPolicy]:
    """Every policy of the run, loaded (module docstring; ValueError for a missing or unloadable model).

    The ``models`` are loaded without unpickling anything unless ``trust_models``
    (:func:`tunnel_marl.policies.load.load_policy`, which then runs their code); the shipped
    policy always loads the safe way.
    """
    paths = [Path(m) for m in models]
    for p in paths:   # check them all before loading anything slow
        if not (p.is_file() or p.is_dir()):   # a zip of SB3, or a checkpoint directory of RLlib
            raise ValueError(f"--model {p}: no such file or RLlib checkpoint directory")
    if any(p.suffix.lower() != ".json" for p in paths) and not train_extra_installed():
        raise ValueError("--model needs the train extra (torch, stable-baselines3): "
                         "pip install -e '.[train]'")
    scripted = [BenchPolicy(name, make_policy(name), "scripted") for name in POLICY_NAMES]
    labels = {b.label for b in scripted} | {SHIPPED_LABEL}
    models_ = []
    versions = []
    for p in paths:   # the user's models first: their errors come before any note
        base = label = f"learned:{model_label(p)}"
        i = 2
        while label in labels:
            label, i = f"{base}-{i}", i + 1
        labels.add(label)
        loaded = load_model_file(p, "--model", trust=trust_models)
        source = model_source(p)
        models_.append(BenchPolicy(label, loaded, "learned", source, robots=fixed_robot_count(loaded)))
        trained_on = model_environment(p)
        if trained_on is not None and trained_on != ENV_NAME:
            versions.append(f"note: --model {source} was trained on {trained_on}, not on the "
                            f"installed {ENV_NAME}: its rows measure it on {ENV_NAME}")
    for line in versions:
        note(line)
    ship: list[BenchPolicy] = []
    if shipped:
        if not SHIPPED_POLICY.is_file():
            note(f"note: no shipped learned policy at {SHIPPED_POLICY}; benchmarking without it")
        elif SHIPPED_POLICY.suffix != ".json" and not train_extra_installed():
            note("note: the shipped learned policy needs the train extra (torch, stable-baselines3): "
                 "pip install -e '.[train]'; benchmarking without it")
        else:
            loaded = load_model_file(SHIPPED_POLICY, "shipped policy")
            ship.append(BenchPolicy(SHIPPED_LABEL, loaded, "learned", SHIPPED_LABEL))
    return scripted + ship + models_
