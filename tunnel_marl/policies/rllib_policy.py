"""The network of the RLlib recipe, and an RLlib checkpoint as a batched :class:`Policy`.

Contract
--------
* :class:`MaskedPolicyNet` is the torch network of the recipe's RLModule
  (:class:`tunnel_marl.training.rllib_ppo.MaskedPPOModule`): the observation times the fixed
  :func:`tunnel_marl.model.spaces.observation_scale` (a buffer ``scale``, saved with the
  weights), then two MLPs of tanh layers, ``pi`` (logits of GO, YIELD) and ``vf`` (value).
  Action masking, RLlib's pattern: ``log(mask)`` clamped at ``FLOAT_MIN`` is added to the
  logits, so a masked action has probability 0 and a robot with no decision pending
  (mask ``[1, 0]``) takes GO with probability 1: its log-probability and entropy are 0
  whatever the weights, so its steps give the policy no gradient.
* :func:`load_rllib_policy` reads an RLlib checkpoint directory (an Algorithm checkpoint
  of the recipe, ``algo.save_to_path``, or the RLModule directory inside it) and returns
  an :class:`RLlibPolicy`. Model files are data: by default nothing in the checkpoint is
  unpickled as code. The module's weights (``module_state.pkl``) are read by
  :class:`WeightsUnpickler`, which rebuilds numpy arrays and plain containers only and
  refuses any other global; the class the checkpoint names (``class_and_ctor_args.pkl``)
  is read with :mod:`pickletools` without running it and must be the recipe's module;
  the network is rebuilt from this file's code with the layer sizes the weights have.
  The arrays must fill no more memory than the file holds (an array a pickle makes
  without its data is refused). ``trust=True`` uses RLlib's own
  ``RLModule.from_checkpoint`` instead, which unpickles (runs) the checkpoint's code:
  for a trusted checkpoint of another module (it must take the recipe's observation
  dict, ``{"observations", "action_mask"}``, and output action logits).
* Either way the weights are checked
  (:func:`tunnel_marl.policies.network.check_weights`): ``module_state.pkl`` must hold
  exactly the tensors of the module's network (RLlib itself loads a partial state without
  a word), each with the network's dtype and shape and every value finite.
* :func:`read_state` reads any state file of a checkpoint the same way (plain data only),
  for a resumed training run (:func:`tunnel_marl.training.rllib_ppo.read_checkpoint`).
* A missing directory, a directory that is not such a checkpoint, unreadable or wrong
  weights (naming the tensor) and a bad argument are a one-line ``ValueError`` naming the
  path. torch is needed (the ``ray`` or ``train`` extra), ray is not.
* :class:`RLlibPolicy` is a :class:`tunnel_marl.policies.network.NetworkPolicy` (whose ``act`` it
  has, as :class:`tunnel_marl.policies.sb3_model.SB3Policy` does): only robots with a decision
  pending are computed, masked actions get probability 0, ``deterministic=True`` takes the most
  probable action and ``deterministic=False`` samples with the seeded generator of
  ``initial_state``. It gives the network's action probabilities.
"""

from __future__ import annotations

import io
import pickle
import pickletools
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..model.spaces import N_ACTIONS, OBS_DIM
from ..util.formatting import one_line
from .network import TRUST_HINT, NetworkPolicy, check_load_args, check_weights

__all__ = ["MODULE_CLASS", "MaskedPolicyNet", "RLlibPolicy", "RefusedGlobal", "WeightsUnpickler",
           "find_module_dir", "load_rllib_policy", "read_state", "read_weights"]

MODULE_CLASS = ("tunnel_marl.training.rllib_ppo", "MaskedPPOModule")
"""(module, class) of the recipe's RLModule, which a safe load accepts."""
FLOAT_MIN = float(torch.finfo(torch.float32).min)
"""Floor of ``log(mask)``: RLlib's ``FLOAT_MIN`` (masked logits become -3.4e38)."""
RECIPE_CHECKPOINT = "checkpoint"
"""Directory name of the recipe's checkpoint in its run directory (a policy is named after the run)."""
MODULE_STATE = "module_state.pkl"
CLASS_FILE = "class_and_ctor_args.pkl"


def _mlp(sizes: tuple[int, ...], out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip((OBS_DIM, *sizes[:-1]), sizes, strict=True):
        layers += [nn.Linear(a, b), nn.Tanh()]
    layers.append(nn.Linear(sizes[-1] if sizes else OBS_DIM, out))
    return nn.Sequential(*layers)


class MaskedPolicyNet(nn.Module):
    """Scaled observation -> ``pi`` logits (masked) and ``vf`` value (module docstring)."""

    def __init__(self, hidden: tuple[int, ...] = (64, 64)) -> None:
        super().__init__()
        from ..model.spaces import observation_scale

        self.hidden = tuple(int(h) for h in hidden)
        self.register_buffer("scale", torch.as_tensor(observation_scale()))
        self.pi = _mlp(self.hidden, N_ACTIONS)
        self.vf = _mlp(self.hidden, 1)

    def logits(self, obs: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
        """(M, N_ACTIONS) masked logits of (M, OBS_DIM) observations and (M, N_ACTIONS) 0/1 masks."""
        raw = self.pi(obs.float() * self.scale)
        return raw + torch.clamp(torch.log(action_mask.float()), min=FLOAT_MIN)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """(M,) value estimates."""
        return self.vf(obs.float() * self.scale).squeeze(-1)


# ---------------------------------------------------------------------------
# reading a checkpoint without running it
# ---------------------------------------------------------------------------
class WeightsUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays, numbers, strings and containers; refuses every other global."""

    ALLOWED = frozenset({
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict"),
        ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    })

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in self.ALLOWED:
            raise RefusedGlobal(f"refused global {module}.{name}")
        return super().find_class(module, name)


class RefusedGlobal(pickle.UnpicklingError):
    """A pickle names a global that :class:`WeightsUnpickler` does not allow."""


def read_weights(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a ``module_state.pkl`` (:class:`WeightsUnpickler`; ValueError otherwise)."""
    raw = path.read_bytes()
    try:
        state = WeightsUnpickler(io.BytesIO(raw)).load()
    except RefusedGlobal as exc:
        raise ValueError(one_line(f"{path} holds more than weights ({exc}); {TRUST_HINT}")) from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError,
            IndexError, KeyError, MemoryError) as exc:
        raise ValueError(one_line(f"{path} is not a readable pickle of weight arrays "
                                   f"({type(exc).__name__}: {exc})")) from None
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, np.ndarray)
                                              for k, v in state.items()):
        raise ValueError(f"{path} is not a dict of weight arrays named by strings; {TRUST_HINT}")
    size = sum(v.nbytes for v in state.values())
    if size > len(raw):
        raise ValueError(f"{path}: its arrays take {size} bytes of memory, more than the file's "
                         f"{len(raw)} bytes hold (arrays made without their data)")
    return state


def read_state(path: Path, hint: str = TRUST_HINT) -> Any:
    """The plain data (numpy arrays, numbers, strings, containers) of an RLlib state file, read by
    :class:`WeightsUnpickler`; a one-line ValueError naming the file (and ending in ``hint``) for
    anything else, so that no code in it runs."""
    try:
        return WeightsUnpickler(io.BytesIO(path.read_bytes())).load()
    except OSError as exc:
        raise ValueError(f"cannot read {path} ({exc.strerror or exc})") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError,
            IndexError, KeyError, MemoryError) as exc:
        raise ValueError(one_line(f"{path} holds more than plain data ({exc}); {hint}")) from None


def _named_class(path: Path) -> tuple[str, str] | None:
    """(module, name) of the first class a ``class_and_ctor_args.pkl`` names, read without unpickling."""
    try:
        ops = list(pickletools.genops(path.read_bytes()))
    except Exception:  # noqa: BLE001 - any malformed file is simply unreadable
        return None
    strings: list[str] = []
    for op, arg, _ in ops:
        if op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE"):
            strings.append(arg)
        elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
            return strings[-2], strings[-1]
        elif op.name == "GLOBAL":
            module, _, name = str(arg).partition(" ")
            return module, name
    return None


def find_module_dir(path: Path) -> Path:
    """The RLModule directory of a checkpoint: ``path`` itself or the single module under
    ``learner_group/learner/rl_module/``; ValueError naming ``path`` otherwise."""
    if not path.is_dir():
        raise ValueError(f"no RLlib checkpoint directory at {path}")
    if (path / MODULE_STATE).is_file():
        return path
    root = path / "learner_group" / "learner" / "rl_module"
    modules = sorted(p for p in root.iterdir() if (p / MODULE_STATE).is_file()) if root.is_dir() else []
    if len(modules) != 1:
        found = ", ".join(p.name for p in modules) or "none"
        raise ValueError(f"{path} is not an RLlib checkpoint of one shared policy "
                         f"(modules under learner_group/learner/rl_module: {found})")
    return modules[0]


_PI_WEIGHT = re.compile(r"^net\.pi\.(\d+)\.weight$")


def _hidden_sizes(weights: dict[str, np.ndarray], path: Path) -> tuple[int, ...]:
    """Hidden layer sizes of the ``pi`` MLP, from the shapes of its Linear weights (``net.pi.<i>.weight``)."""
    layers = sorted((int(m.group(1)), k) for k in weights if (m := _PI_WEIGHT.match(k)))
    shapes = [weights[k].shape for _, k in layers]
    ok = bool(shapes) and all(len(s) == 2 and s[0] > 0 for s in shapes) and shapes[0][1] == OBS_DIM \
        and shapes[-1][0] == N_ACTIONS and all(b[1] == a[0] for a, b in zip(shapes, shapes[1:], strict=False))
    if not ok:
        raise ValueError(f"{path}: the weights are not those of the recipe's network ({OBS_DIM} inputs, "
                         f"{N_ACTIONS} actions; pi layers {shapes})")
    return tuple(int(s[0]) for s in shapes[:-1])


class RLlibPolicy(NetworkPolicy):
    """A network of the RLlib recipe (or a trusted RLModule) acting for every robot (parameter sharing)."""

    def __init__(self, net: nn.Module, name: str = "rllib", deterministic: bool = True,
                 module: Any = None) -> None:
        self.model = None
        self.net = net.eval()
        self.module = module
        self.name = name
        self.deterministic = bool(deterministic)
        self.algo = "rllib_ppo"
        self.maskable = True

    def __repr__(self) -> str:
        return f"RLlibPolicy(name={self.name!r}, deterministic={self.deterministic})"

    def action_probs(self, obs: np.ndarray, action_mask: np.ndarray, lstm: Any = None,
                     episode_start: Any = None) -> tuple[np.ndarray, None]:
        """Action probabilities ``(M, N_ACTIONS)`` float64 of ``(M, OBS_DIM)`` observations."""
        with torch.no_grad():
            o = torch.as_tensor(np.asarray(obs, np.float32))
            m = torch.as_tensor(np.asarray(action_mask, np.float32))
            if self.module is None:
                logits = self.net.logits(o, m)
            else:
                logits = self.module.forward_inference({"obs": {"observations": o, "action_mask": m}})[
                    "action_dist_inputs"]
            probs = torch.softmax(logits.double(), dim=-1).numpy()
        return probs, None


def load_rllib_policy(path: str | Path, deterministic: bool | None = True,
                      trust: bool = False) -> RLlibPolicy:
    """An RLlib checkpoint directory as an :class:`RLlibPolicy` named ``rllib:<run>`` (module docstring;
    ``deterministic`` None is True); :func:`tunnel_marl.policies.load.load_policy` calls it for a
    directory."""
    p = check_load_args(path, deterministic, trust)
    deterministic = True if deterministic is None else bool(deterministic)
    module_dir = find_module_dir(p)
    run = p.resolve()
    name = f"rllib:{run.parent.name if run.name == RECIPE_CHECKPOINT else run.name}"
    if trust:
        try:
            from ray.rllib.core.rl_module.rl_module import RLModule

            module = RLModule.from_checkpoint(str(module_dir))
            saved = pickle.loads((module_dir / MODULE_STATE).read_bytes())   # trusted: may run its code
        except Exception as exc:  # noqa: BLE001 - any failure here means an unloadable checkpoint
            raise ValueError(one_line(f"cannot load the RLModule at {module_dir} "
                                       f"({type(exc).__name__}: {exc})")) from None
        if isinstance(module, nn.Module):
            check_weights(module_dir / MODULE_STATE, saved, module.state_dict())
        return RLlibPolicy(module, name=name, deterministic=deterministic, module=module)
    named = _named_class(module_dir / CLASS_FILE)
    if named != MODULE_CLASS:
        raise ValueError(f"{module_dir}: the module class {named or 'unreadable'} is not the recipe's "
                         f"{'.'.join(MODULE_CLASS)}; {TRUST_HINT}")
    weights = read_weights(module_dir / MODULE_STATE)
    net = MaskedPolicyNet(_hidden_sizes(weights, module_dir))
    check_weights(module_dir / MODULE_STATE, weights, {f"net.{k}": v for k, v in net.state_dict().items()})
    net.load_state_dict({k[len("net."):]: torch.as_tensor(v) for k, v in weights.items()}, strict=True)
    return RLlibPolicy(net, name=name, deterministic=deterministic)
