"""Learned policies inside the compiled core: a small network whose parameters are plain arrays.

Contract
--------
* :class:`MLPPolicy` is a multilayer perceptron over what a robot senses, one network shared by
  all robots. Its ``senses`` say what it reads: ``"observation"`` (the robot's whole own
  observation, :data:`tunnel_marl.model.spaces.OBS_FIELDS`) or the names of some of its fields
  (e.g. ``decision``, ``length_measurement``), each multiplied by its factor of
  :func:`~tunnel_marl.model.spaces.observation_scale`, in the table's order; and, with the sense
  ``"robot_index"``, the robot's index i as the last :data:`INDEX_WIDTH` inputs, one-hot (the
  agent indication of MAPPO: each index its own weights; robots of index INDEX_WIDTH and more
  read zeros there, as if they had no index). A policy without ``robot_index`` is ID-free:
  robots tell themselves apart only by what they sense. Its layers are ``sizes`` = (inputs,
  hidden..., 2): each hidden layer ``tanh(W h + b)`` (or ``relu``), the last one two logits
  (GO, YIELD). No hidden layer is a logistic policy: the probability of
  YIELD is ``sigmoid(w . x + c)`` with ``w, c`` the difference of the two output rows.
* At a pending decision the robot takes the most probable action (``sample=False``; a tie is
  GO, as ``torch.argmax`` takes the first) or samples it (``sample=True``): YIELD iff
  ``u < P(YIELD)``, ``u`` the robot's next number of the controller's stream (as the scripted
  controllers draw, :mod:`tunnel_marl.policies.base`). Everywhere else GO.
* Both forms: :meth:`MLPPolicy.act` (numpy, over the batched observation) and the compiled rule
  :class:`MLPRule` (:mod:`tunnel_marl.policies.compiled`), which writes the robot's observation
  with the core's own writer (:func:`tunnel_marl.model.kernel.observe_robot`) and computes the
  same network in the same order. Both use :func:`tunnel_marl.model.exact.det_tanh` and
  :func:`~tunnel_marl.model.exact.det_sigmoid` (basic IEEE arithmetic), so the two forms, and
  every machine, give the same actions bit for bit.
* A batch of candidates: ``weights`` may hold K parameter vectors (K, P) and the state's
  ``which`` (B,) says which one each tunnel runs (the evolution-strategies trainer evaluates a
  whole generation in one compiled call this way). A policy has K = 1.
* Files: :meth:`MLPPolicy.save` writes JSON (the layer sizes, activation, senses, sampling,
  the input scale and the weights as numbers, with the provenance the trainer adds);
  :func:`load_mlp` reads it back as data only (nothing is executed) and checks every field,
  a one-line ``ValueError`` naming the file and the field otherwise.
* :func:`from_sb3` turns a trained SB3 ``MlpPolicy`` (PPO, MaskablePPO; the actor's MLP and
  action head, tanh or ReLU) into an :class:`MLPPolicy` with the same actions on the same
  observations (float32 in torch, float64 here: logits agree to a few 1e-6, ``tests/test_mlp.py``
  allows 1e-5 and checks equal actions and equal trials).
"""

from __future__ import annotations

import json
import math
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .._version import provenance
from ..model.exact import det_sigmoid, det_tanh
from ..model.jit_cache import ensure_fresh
from ..model.kernel import D_NONE, F_DECISION, F_MODE, GO, P_DURATION, YIELD, kjit_inline, observe_robot
from ..model.spaces import OBS_DIM, OBS_FIELDS, observation_scale
from ..model.stream import POLICY_USE, keys_for, uniform
from .base import check_obs, check_shape, contact_pending, draw, entry_pending
from .compiled import CompiledRule, register_rule

__all__ = ["ACTIVATIONS", "INDEX_WIDTH", "MAX_WIDTH", "MLPPolicy", "MLPRule", "MLPState", "SENSES",
           "FORMAT", "from_sb3", "load_mlp", "n_params", "observation_columns"]

SENSES: tuple[str, ...] = ("observation", *(f.name for f in OBS_FIELDS), "robot_index")
"""What a network may read: its whole observation, or some of its fields, and its robot's index."""
ACTIVATIONS: tuple[str, ...] = ("tanh", "relu")
INDEX_WIDTH = 8
"""Inputs of the one-hot robot index (robots 0-7 each have one; the others read zeros)."""
MAX_WIDTH = 256
"""Widest layer a compiled network may have (its work row is 2 x this per tunnel)."""
MAX_LAYERS = 4
"""Most hidden layers."""
FORMAT = "tunnel-marl-mlp"
"""The ``format`` field of a network policy's JSON file."""


class MLPRule(NamedTuple):
    """Parameters of the compiled network rule (see the module docstring)."""

    weights: np.ndarray   # (K, P) float64: the candidates' flat parameters (layer by layer: W row-major, b)
    sizes: np.ndarray     # (L + 1,) int64: input width, hidden widths, 2
    columns: np.ndarray   # (D_obs,) int64: the observation's columns read, in order
    scale: np.ndarray     # (D_obs,) float64: input factors (observation_scale of those columns)
    use_index: int        # 1: the one-hot robot index is the last INDEX_WIDTH inputs
    sample: int           # 1: sample the action, 0: the most probable
    relu: int             # 1: ReLU hidden layers, 0: tanh


@dataclass
class MLPState:
    """The network policy's state: ``key`` (B,) uint64 stream, ``draws`` (B, N) int64 numbers drawn,
    ``which`` (B,) int64 candidate of each tunnel, ``work`` (B, 2 * MAX_WIDTH) float64 scratch of
    the compiled rule and ``obs`` (B, OBS_DIM) float32 its observation row."""

    key: np.ndarray
    draws: np.ndarray
    which: np.ndarray
    work: np.ndarray
    obs: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.draws.shape  # type: ignore[return-value]

    def arrays(self) -> tuple[np.ndarray, ...]:
        return (self.key, self.draws, self.which, self.work, self.obs)

    def copy(self) -> MLPState:
        return MLPState(*(a.copy() for a in self.arrays()))


Q_KEY, Q_DRAWS, Q_WHICH, Q_WORK, Q_OBS = range(5)


def observation_columns(senses: Sequence[str]) -> np.ndarray:
    """The observation's columns (int64, in the table's order) that ``senses`` read; ValueError for
    an unknown sense, a repeated one, or none of the observation."""
    senses = list(senses)
    unknown = [x for x in senses if x not in SENSES]
    if unknown or len(set(senses)) != len(senses):
        raise ValueError(f"senses must be distinct names of {', '.join(SENSES)}; got {senses}")
    fields = [x for x in senses if x != "robot_index"]
    if not fields or ("observation" in fields and len(fields) > 1):
        raise ValueError(f"senses must read the observation: 'observation' (all of it) or some of its "
                         f"fields, not both; got {senses}")
    cols, at = [], 0
    for f in OBS_FIELDS:
        if "observation" in fields or f.name in fields:
            cols += range(at, at + f.width)
        at += f.width
    return np.asarray(cols, np.int64)


def n_params(sizes: Sequence[int]) -> int:
    """Parameters of a network of layer widths ``sizes``."""
    return int(sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:], strict=True)))


# ---------------------------------------------------------------------------
# compiled form
# ---------------------------------------------------------------------------
@kjit_inline
def yield_logit(rule, k, x, h):
    """logit(YIELD) - logit(GO) of candidate k on the inputs ``x`` (D,) (``h``: work row)."""
    w = rule.weights[k]
    sizes = rule.sizes
    L = sizes.size - 1
    width = sizes[0]
    half = h.size // 2
    for j in range(width):
        h[j] = x[j]
    src, dst = 0, half
    at = 0
    for layer in range(L):
        n_in, n_out = sizes[layer], sizes[layer + 1]
        for o in range(n_out):
            z = 0.0
            row = at + o * n_in
            for j in range(n_in):
                z += w[row + j] * h[src + j]
            z += w[at + n_out * n_in + o]
            if layer < L - 1:
                z = (z if z > 0.0 else 0.0) if rule.relu else det_tanh(z)
            h[dst + o] = z
        at += n_out * n_in + n_out
        src, dst = dst, src
    return h[src + 1] - h[src]


@kjit_inline
def decide(rule, b, M, Q, S, act):
    """The network's actions ``act`` (N,) for tunnel b (GO where no decision is pending)."""
    decision = S[F_DECISION]
    N = S[F_MODE].shape[1]
    o = Q[Q_OBS][b]
    h = Q[Q_WORK][b]
    for i in range(N):
        d = decision[b, i]
        if d == D_NONE:
            act[i] = GO
            continue
        for j in range(o.size):
            o[j] = 0.0
        observe_robot(S, b, i, M[0][P_DURATION], o)
        for j in range(rule.columns.size):
            h[j] = np.float64(o[rule.columns[j]]) * rule.scale[j]
        if rule.use_index:
            at = rule.columns.size
            for j in range(INDEX_WIDTH):
                h[at + j] = 1.0 if j == i else 0.0
        z = yield_logit(rule, Q[Q_WHICH][b], h, h)
        if rule.sample:
            u = uniform(Q[Q_KEY][b], Q[Q_DRAWS][b, i], i, POLICY_USE)
            Q[Q_DRAWS][b, i] += 1
            act[i] = YIELD if u < det_sigmoid(z) else GO
        else:
            act[i] = YIELD if z > 0.0 else GO


@kjit_inline
def trace(rule, b, M, Q, traces, rec):
    """The network rule has no traces."""
    return


register_rule(MLPRule, decide, trace)


# ---------------------------------------------------------------------------
# the policy
# ---------------------------------------------------------------------------
class MLPPolicy:
    """A network policy whose parameters are plain arrays (module docstring)."""

    def __init__(self, sizes: Sequence[int], weights: Any, senses: Sequence[str] = ("observation",),
                 activation: str = "tanh", sample: bool = True, name: str = "mlp",
                 meta: dict[str, Any] | None = None) -> None:
        self.senses = tuple(str(x) for x in senses)
        self.columns = observation_columns(self.senses)
        self.use_index = "robot_index" in self.senses
        inputs = self.columns.size + (INDEX_WIDTH if self.use_index else 0)
        self.sizes = tuple(int(s) for s in sizes)
        if len(self.sizes) < 2 or self.sizes[0] != inputs or self.sizes[-1] != 2 or \
                len(self.sizes) - 2 > MAX_LAYERS or not all(1 <= s <= MAX_WIDTH for s in self.sizes):
            raise ValueError(f"sizes must be ({inputs}, up to {MAX_LAYERS} hidden widths in "
                             f"[1, {MAX_WIDTH}], 2) for the senses {list(self.senses)}, got {list(sizes)}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {activation!r}")
        self.activation = activation
        w = np.asarray(weights, np.float64)
        if w.ndim == 1:
            w = w[None]
        P = n_params(self.sizes)
        if w.ndim != 2 or w.shape[1] != P or w.shape[0] < 1:
            raise ValueError(f"weights must have {P} numbers per candidate for sizes {list(self.sizes)}, "
                             f"got shape {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError("weights must all be finite numbers")
        self.weights = np.ascontiguousarray(w)
        self.sample = bool(sample)
        self.name = str(name)
        self.meta = dict(meta or {})
        self.scale = observation_scale().astype(np.float64)[self.columns]

    # -- the compiled form -------------------------------------------------
    def compiled_controller(self) -> CompiledRule:
        return CompiledRule(MLPRule(self.weights, np.asarray(self.sizes, np.int64), self.columns, self.scale,
                                    int(self.use_index), int(self.sample), int(self.activation == "relu")))

    def initial_state(self, num_envs: int, n_robots: int, seed: int | None = None,
                      trials: np.ndarray | None = None, which: np.ndarray | None = None) -> MLPState:
        """Fresh state; row b plays trial ``trials[b]`` (default b) of ``seed`` and runs candidate
        ``which[b]`` (default 0) of the weights."""
        B, N = check_shape(num_envs, n_robots)
        index = np.arange(B) if trials is None else np.asarray(trials, np.int64).reshape(-1)
        if index.shape != (B,):
            raise ValueError(f"trials must have one entry per tunnel ({B}), got shape {index.shape}")
        w = np.zeros(B, np.int64) if which is None else np.asarray(which, np.int64).reshape(-1)
        if w.shape != (B,) or (w.size and (w.min() < 0 or w.max() >= self.weights.shape[0])):
            raise ValueError(f"which must give each of the {B} tunnels a candidate in "
                             f"[0, {self.weights.shape[0]})")
        seed = secrets.randbits(64) if seed is None else seed
        return MLPState(key=keys_for(seed, index), draws=np.zeros((B, N), np.int64), which=w,
                        work=np.zeros((B, 2 * MAX_WIDTH)), obs=np.zeros((B, OBS_DIM), np.float32))

    # -- the Python form ---------------------------------------------------
    def yield_logits(self, obs: np.ndarray, k: int = 0) -> np.ndarray:
        """(B, N) logit(YIELD) - logit(GO) of candidate k on observations (B, N, OBS_DIM), computed
        as the compiled rule does (float64, the same order of operations)."""
        B, N = obs.shape[:2]
        out = np.zeros((B, N))
        fn = yield_logit.py_func
        rule = self.compiled_controller().params
        h = np.zeros(2 * MAX_WIDTH)
        for b in range(B):
            for i in range(N):
                x = np.zeros(2 * MAX_WIDTH)
                D = self.columns.size
                x[:D] = obs[b, i, self.columns].astype(np.float64) * self.scale[:D]
                if self.use_index and i < INDEX_WIDTH:
                    x[D + i] = 1.0
                out[b, i] = fn(rule, k, x, h)
        return out

    def act(self, obs: np.ndarray, action_mask: np.ndarray, state: MLPState) -> tuple[np.ndarray, MLPState]:
        obs = check_obs(obs, action_mask, state.shape)
        pending = entry_pending(obs) | contact_pending(obs)
        actions = np.full(state.shape, GO, np.int64)
        b_idx, i_idx = np.nonzero(pending)
        if not b_idx.size:
            return actions, state
        z = np.zeros(state.shape)
        for b in np.unique(b_idx):
            z[b] = self.yield_logits(obs[b:b + 1], int(state.which[b]))[0]
        if self.sample:
            u = draw(state, pending)   # type: ignore[arg-type]
            p = np.vectorize(det_sigmoid.py_func)(z)
            actions[pending] = np.where(u[pending] < p[pending], YIELD, GO)
        else:
            actions[pending] = np.where(z[pending] > 0.0, YIELD, GO)
        return actions, state

    # -- files -------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "format_version": 1, "name": self.name, "senses": list(self.senses),
                "sizes": list(self.sizes), "activation": self.activation, "sample": self.sample,
                "weights": self.weights[0].tolist(), **provenance(), "meta": self.meta}

    def save(self, path: str | Path) -> None:
        from ..util.outputs import write_json_atomic

        write_json_atomic(path, self.to_dict())

    def __repr__(self) -> str:
        hidden = "x".join(str(s) for s in self.sizes[1:-1]) or "none"
        return (f"MLPPolicy(name={self.name!r}, senses={list(self.senses)}, hidden={hidden}, "
                f"activation={self.activation!r}, sample={self.sample})")


ensure_fresh(yield_logit)   # this module's cache holds code of other files too (model/jit_cache.py)


def load_mlp(path: str | Path) -> MLPPolicy:
    """The :class:`MLPPolicy` saved at ``path`` (JSON, read as data); one-line ValueError otherwise."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: not a readable network policy file ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{p}: not a {FORMAT} file (its format field is {str(data.get('format'))[:40]!r})"
                         if isinstance(data, dict) else f"{p}: not a {FORMAT} file")
    for key, kind in (("sizes", list), ("weights", list), ("senses", list), ("activation", str),
                      ("sample", bool), ("name", str)):
        if not isinstance(data.get(key), kind):
            raise ValueError(f"{p}: field {key!r} must be a {kind.__name__}")
    if len(data["weights"]) > n_params([OBS_DIM + INDEX_WIDTH, *[MAX_WIDTH] * MAX_LAYERS, 2]) or \
            not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                    for v in data["weights"]):
        raise ValueError(f"{p}: field 'weights' must be finite numbers, no more than a network of the "
                         "largest size holds")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in data["sizes"]):
        raise ValueError(f"{p}: field 'sizes' must be integers")
    try:
        meta = data.get("meta") if isinstance(data.get("meta"), dict) else {}
        return MLPPolicy(data["sizes"], data["weights"], data["senses"], data["activation"], data["sample"],
                         name=data["name"], meta=meta)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None


def from_sb3(model: Any, name: str, sample: bool = False) -> MLPPolicy:
    """The SB3 ``MlpPolicy`` of ``model`` (PPO or MaskablePPO, loaded) as an :class:`MLPPolicy`:
    the actor's MLP (``mlp_extractor.policy_net``) and action head; ValueError for a policy this
    family cannot hold (another features extractor than the observation's scaling, a recurrent
    or multi-input policy, another activation)."""
    import torch

    policy = model.policy
    extractor = type(policy.features_extractor).__name__
    if extractor not in ("ScaledObservation", "FlattenExtractor"):
        raise ValueError(f"{name}: its features extractor {extractor} has no compiled form")
    mods = list(policy.mlp_extractor.policy_net)
    layers = [m for m in mods if isinstance(m, torch.nn.Linear)]
    acts = {type(m).__name__ for m in mods if not isinstance(m, torch.nn.Linear)}
    if acts - {"Tanh", "ReLU"} or len(acts) > 1:
        raise ValueError(f"{name}: activations {sorted(acts)} have no compiled form (tanh or ReLU)")
    layers.append(policy.action_net)
    sizes = [layers[0].in_features] + [m.out_features for m in layers]
    if sizes[0] != OBS_DIM or sizes[-1] != 2:
        raise ValueError(f"{name}: a network of {sizes[0]} inputs and {sizes[-1]} outputs has no compiled "
                         "form")
    flat = []
    for m in layers:
        flat += [m.weight.detach().cpu().double().numpy().reshape(-1), m.bias.detach().cpu().double().numpy()]
    policy_pol = MLPPolicy(sizes, np.concatenate(flat), ("observation",),
                           "relu" if acts == {"ReLU"} else "tanh", sample, name=name)
    if extractor == "FlattenExtractor":   # no scaling: the raw observation
        policy_pol.scale = np.ones(OBS_DIM)
    policy_pol.meta["exported_from"] = "stable-baselines3 MlpPolicy"
    return policy_pol
