"""PPO the way MAPPO does it (Yu et al. 2022), in one file: ``tunnel-marl train --recipe mappo``.

The whole algorithm is here, readable top to bottom, over the package's native VecEnv
(:func:`tunnel_marl.vec_env`, event-driven: a step ends when some robot must decide). A
single file rather than a custom SB3 rollout because the sample is not SB3's: SB3 stores one
sample per slot and step, while here a sample is one robot *decision*, with a reward and a
discount that span the robot time until that robot's next decision.

Contract
--------
* Samples: one per robot decision (an entry or contact decision pending). Slots without a
  decision are not in the batch and not in the loss.
* Reward of a decision: the team's grams (kg) deposited from that decision to the robot's next
  one. Discount: ``gamma ** dt`` with ``dt`` the robot time between the two decisions, in
  seconds (semi-MDP), read from the observation's clock (``time`` x trial duration).
* The end of a trial is a terminal for the value (no bootstrap): the clock is in the
  observation, so the time limit is part of the state (Pardo et al. 2018).
* A decision still open when a rollout ends (its next decision not yet made) is carried into
  the next rollout and trained there, with the log-probability and value it was made with.
* Advantages: GAE along each robot's chain of decisions (``(gamma ** dt) * lam`` per link),
  normalised over the batch's decisions. Values: the critic predicts returns normalised by
  running statistics (MAPPO's value normalisation) and is denormalised for GAE.
* Tunnels: ``num_envs`` growing tunnels of ``n_robots`` robots (the curve's), and ``count_envs``
  tunnels of each other robot count of ``robot_counts``, stepped side by side into one batch, so
  that the policy meets every robot count (and every robot index) it is measured on.
* Inputs: the observation, scaled (:func:`tunnel_marl.model.spaces.observation_scale`), and,
  with ``robot_index``, the robot's index one-hot over
  :data:`tunnel_marl.policies.mlp.INDEX_WIDTH` inputs (MAPPO's agent indication). Actor and
  critic are separate tanh MLPs; the critic reads the same inputs (a local critic).
* The final model is the actor after the last update, exported as a compiled network policy
  (:class:`tunnel_marl.policies.mlp.MLPPolicy`, ``model.json``, sampling its actions as it was
  trained to), named ``mappo-index`` or ``mappo-idfree``. Files in ``out``: ``model.json``,
  ``curve.csv`` (per update: decisions, finished ``n_robots`` trials, their mean mass),
  ``curve.png``, ``config.json``, ``mappo_state.npz`` and ``journal.json``
  (:mod:`tunnel_marl.training.journal`).
* Resume: every ``checkpoint_every`` updates the whole run is written to ``mappo_state.npz``
  (atomically): the networks and Adam's moments, the value statistics, the generator's state,
  the curve, every tunnel's state (:meth:`~tunnel_marl.envs.sb3_vec_env.TunnelVecEnv.snapshot`)
  and the decisions still open. Plain arrays and JSON text only: loading it runs no code
  (``numpy.load`` without pickles). A rerun into ``out`` continues from it, checked against the
  run's journal (a file the run did not record, or other settings, is refused), and gives the
  same model as an uninterrupted run; a finished run says so and changes nothing.
"""

from __future__ import annotations

import json
import math
import time
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from .._version import provenance
from ..model.limits import MAX_ROBOTS, MAX_TRAINING_SEED, check_count, check_real, check_seed
from ..model.spaces import OBS, OBS_DIM, observation_scale
from ..policies.mlp import INDEX_WIDTH, MLPPolicy
from ..util.outputs import (
    atomic_path,
    check_out_dir,
    jsonable,
    remove_stale_temp_files,
    write_json_atomic,
    write_manifest,
)
from . import curves
from .config import TrainingConfig, training_stream_seed
from .journal import RunJournal, check_recipe, check_resume, run_settings

__all__ = ["CURVE_COLUMNS", "MAPPOConfig", "chain_advantages", "train"]

RECIPE = "mappo"
MAPPO_TAG = 0x4D4150
"""MAPPO's tag in :func:`~tunnel_marl.training.config.training_stream_seed`: group j's tunnels run the
trials of model seed ``training_stream_seed(seed, j, MAPPO_TAG)`` (>= 10,000, disjoint from the
benchmark's)."""
CURVE_COLUMNS = ("update", "decisions", "trials", "wall_s", "mass_g_mean")
STATE_NAME = "mappo_state.npz"
FILES = ["model.json", "curve.csv", "curve.png", "config.json", STATE_NAME]
TIME_COLUMN = OBS["time"].start
"""The observation's column of the clock."""


@dataclass
class MAPPOConfig(TrainingConfig):
    """Settings of one MAPPO-style run (module docstring)."""

    updates: int = 300
    """PPO updates (the budget)."""
    num_envs: int = 32
    """Tunnels stepped together."""
    steps: int = 256
    """Vec-env steps (each until some robot decides) per rollout."""
    epochs: int = 4
    """Passes over a rollout's decisions per update."""
    minibatches: int = 4
    """Minibatches per pass."""
    learning_rate: float = 3e-4
    """Adam's step size (actor and critic)."""
    gamma: float = 0.9995
    """Discount per second of robot time: a credit horizon of about 2000 s (half a trial's
    hour), spanning many trips, where a per-event 0.999 spans about five minutes."""
    lam: float = 0.95
    """GAE's lambda, per decision."""
    clip: float = 0.2
    """PPO's clip range."""
    ent_coef: float = 0.01
    """Entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    hidden: int = 64
    """Width of the actor's and the critic's two hidden layers."""
    robot_index: bool = True
    """The robot's index, one-hot, as an input of actor and critic (agent indication)."""
    robot_counts: tuple[int, ...] = (2, 3, 5, 8)
    """Robot counts trained on: ``n_robots`` in ``num_envs`` tunnels, each other one in ``count_envs``
    tunnels (the benchmark's counts, so that no robot index goes untrained)."""
    count_envs: int = 8
    """Tunnels of each robot count of ``robot_counts`` other than ``n_robots``."""
    checkpoint_every: int = 25
    """Updates between two writes of ``mappo_state.npz`` (the resume point)."""
    out: str = "runs/mappo"
    """Output directory (model.json, curve.csv, curve.png, config.json, mappo_state.npz)."""

    RESUME_MAY_DIFFER: ClassVar[tuple[str, ...]] = ("updates", "out", "progress", "checkpoint_every",
                                                    "trust_model")
    QUICK: ClassVar[dict[str, Any]] = dict(updates=2, num_envs=2, steps=16, epochs=1, minibatches=2, hidden=4,
                                           robot_counts=(2,), count_envs=1, progress=False,
                                           param_overrides={"trial_duration": 300.0})

    @classmethod
    def quick(cls, **kw: Any) -> MAPPOConfig:
        """A smoke run of seconds."""
        return cls(**{**cls.QUICK, **kw})

    def validate(self) -> None:
        check_count("n_robots", self.n_robots, MAX_ROBOTS)
        check_seed(self.seed, "seed", high=MAX_TRAINING_SEED)
        for name, high in (("updates", 10**7), ("num_envs", 4096), ("steps", 10**6), ("epochs", 1000),
                           ("minibatches", 10**4), ("hidden", 256), ("count_envs", 4096),
                           ("checkpoint_every", 10**7)):
            check_count(name, getattr(self, name), high)
        if not isinstance(self.robot_counts, (tuple, list)):
            raise ValueError(f"robot_counts must be a list of robot counts, got {self.robot_counts!r}")
        for n in self.robot_counts:
            check_count("robot_counts", n, MAX_ROBOTS)
        check_real("learning_rate", self.learning_rate, 0.0, 1.0, low_open=True)
        check_real("gamma", self.gamma, 0.0, 1.0, low_open=True)
        for name in ("lam", "clip", "ent_coef", "vf_coef"):
            check_real(name, getattr(self, name), 0.0, 10.0)

    def policy_name(self) -> str:
        return "mappo-index" if self.robot_index else "mappo-idfree"

    def groups(self) -> list[tuple[int, int]]:
        """(robots, tunnels) of each group of tunnels, ``n_robots``'s first."""
        return [(self.n_robots, self.num_envs)] + [(int(n), self.count_envs) for n in dict.fromkeys(
            self.robot_counts) if n != self.n_robots]


def inputs(obs: np.ndarray, slots: np.ndarray, n_robots: int, use_index: bool) -> np.ndarray:
    """(M, D) float32 network inputs of the (M, OBS_DIM) observations of the slots ``slots``
    (slot b * N + i is robot i of tunnel b), as :class:`~tunnel_marl.policies.mlp.MLPPolicy` reads them."""
    x = obs.astype(np.float32) * observation_scale()
    if not use_index:
        return x
    onehot = np.zeros((obs.shape[0], INDEX_WIDTH), np.float32)
    index = np.asarray(slots) % n_robots
    rows = np.flatnonzero(index < INDEX_WIDTH)
    onehot[rows, index[rows]] = 1.0
    return np.concatenate([x, onehot], axis=1)


def chain_advantages(reward: np.ndarray, dt: np.ndarray, value: np.ndarray, next_value: np.ndarray,
                     terminal: np.ndarray, next_index: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    """GAE of closed decisions along each robot's chain (module docstring): sample k's next decision
    is ``next_index[k]`` (> k; -1: none in the batch, its λ-return ends with ``next_value[k]``)."""
    adv = np.zeros(reward.size)
    discount = gamma ** dt
    for k in range(reward.size - 1, -1, -1):
        delta = reward[k] + discount[k] * next_value[k] * (1.0 - terminal[k]) - value[k]
        j = next_index[k]
        adv[k] = delta + (discount[k] * lam * adv[j] if j >= 0 and not terminal[k] else 0.0)
    return adv


class RunningNorm:
    """Running mean and variance of the returns (MAPPO's value normalisation)."""

    def __init__(self) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x: np.ndarray) -> None:
        n, m, v = x.size, float(x.mean()), float(x.var())
        total = self.count + n
        delta = m - self.mean
        self.mean += delta * n / total
        self.var = (self.var * self.count + v * n + delta**2 * self.count * n / total) / total
        self.count = total

    def normalize(self, x: Any) -> Any:
        return (x - self.mean) / math.sqrt(self.var + 1e-8)

    def denormalize(self, x: Any) -> Any:
        return x * math.sqrt(self.var + 1e-8) + self.mean


def _mlp(torch: Any, d_in: int, hidden: int, d_out: int) -> Any:
    nn = torch.nn
    return nn.Sequential(nn.Linear(d_in, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                         nn.Linear(hidden, d_out))


def export(actor: Any, cfg: MAPPOConfig, meta: dict[str, Any]) -> MLPPolicy:
    """The actor as a compiled network policy (the same network, float64)."""
    layers = [m for m in actor if hasattr(m, "weight")]
    sizes = [layers[0].in_features] + [m.out_features for m in layers]
    flat = np.concatenate([np.concatenate([m.weight.detach().double().numpy().reshape(-1),
                                           m.bias.detach().double().numpy()]) for m in layers])
    senses = ("observation", "robot_index") if cfg.robot_index else ("observation",)
    return MLPPolicy(sizes, flat, senses, "tanh", sample=True, name=cfg.policy_name(), meta=meta)


class _Buffer:
    """The decisions of a rollout (and those carried from the last one), as growing lists."""

    FIELDS = ("x", "action", "logp", "value", "reward", "dt", "next_value", "terminal", "next_index",
              "closed")

    def __init__(self) -> None:
        for f in self.FIELDS:
            setattr(self, f, [])

    def add(self, x: np.ndarray, action: int, logp: float, value: float) -> int:
        self.x.append(x)
        self.action.append(action)
        self.logp.append(logp)
        self.value.append(value)
        self.reward.append(0.0)
        self.dt.append(0.0)
        self.next_value.append(0.0)
        self.terminal.append(0.0)
        self.next_index.append(-1)
        self.closed.append(False)
        return len(self.x) - 1

    def close(self, k: int, reward: float, dt: float, next_value: float, terminal: bool, nxt: int) -> None:
        self.reward[k], self.dt[k], self.next_value[k] = reward, dt, next_value
        self.terminal[k], self.next_index[k], self.closed[k] = float(terminal), nxt, True


def _write_curve(path: Path, rows: list[dict[str, float]]) -> None:
    curves.write_curve(path, CURVE_COLUMNS, rows, ints=("update", "decisions", "trials"), fixed=("wall_s",))


def read_curve(path: Path) -> list[dict[str, float]]:
    """Rows of a run's ``curve.csv`` (every column as float; empty if absent)."""
    return curves.read_curve(path, CURVE_COLUMNS, "a MAPPO curve")


def _plot(out: Path, rows: list[dict[str, float]], title: str) -> None:
    fig, ax = curves.curve_axes()
    done = [r for r in rows if r["trials"] > 0]
    if done:
        ax.plot([r["update"] for r in done], [r["mass_g_mean"] for r in done], lw=1.2)
    curves.save_curve(fig, ax, out / "curve.png", "update", "mass per finished training trial (g)", title)


class _Group:
    """The tunnels of one robot count, stepped together: the vec env, its observations, and per slot
    the open decision (its row in the buffer, its time, the kg since)."""

    def __init__(self, venv: Any, seed: int) -> None:
        self.venv, self.N, self.S = venv, venv.n_robots, venv.num_envs
        self.duration = float(venv.params.trial_duration)
        venv.seed(seed)
        self.obs = venv.reset()
        self.open_k = np.full(self.S, -1, np.int64)
        self.open_t = np.zeros(self.S)
        self.acc = np.zeros(self.S)
        self.tunnel_mass = np.zeros(venv.num_tunnels)

    SLOT_FIELDS = ("open_k", "open_t", "acc", "tunnel_mass")

    def step(self, cfg: MAPPOConfig, torch: Any, actor: Any, critic: Any, norm: RunningNorm, buf: _Buffer,
             rng: np.random.Generator, finished: list[float] | None) -> None:
        """One vec-env step: every pending decision sampled and added to ``buf`` (closing the slot's
        previous one); finished trials' masses appended to ``finished`` (None: not counted)."""
        venv, N = self.venv, self.N
        pending = np.flatnonzero(venv.action_masks()[:, 1])
        actions = np.zeros(self.S, np.int64)
        now = self.obs[:, TIME_COLUMN].astype(np.float64) * self.duration
        if pending.size:
            x = inputs(self.obs[pending], pending, N, cfg.robot_index)
            with torch.no_grad():
                xt = torch.as_tensor(x)
                logits = actor(xt)
                value = norm.denormalize(critic(xt)[:, 0].double().numpy())
                probs = torch.softmax(logits.double(), dim=1).numpy()
            a = (rng.random(pending.size) < probs[:, 1]).astype(np.int64)
            logp = np.log(np.maximum(probs[np.arange(pending.size), a], 1e-12))
            for j, s in enumerate(pending):
                k_new = buf.add(x[j], int(a[j]), float(logp[j]), float(value[j]))
                k_old = self.open_k[s]
                if k_old >= 0:
                    buf.close(int(k_old), self.acc[s], now[s] - self.open_t[s], float(value[j]), False, k_new)
                self.open_k[s], self.open_t[s], self.acc[s] = k_new, now[s], 0.0
            actions[pending] = a
        self.obs, rewards, dones, infos = venv.step(actions)
        self.acc += rewards / 1000.0
        self.tunnel_mass += rewards.reshape(venv.num_tunnels, N)[:, 0]
        for s in np.flatnonzero(dones):
            if self.open_k[s] >= 0:
                t_end = float(infos[s]["terminal_observation"][TIME_COLUMN]) * self.duration
                buf.close(int(self.open_k[s]), self.acc[s], t_end - self.open_t[s], 0.0, True, -1)
            self.open_k[s], self.acc[s] = -1, 0.0
            if s % N == 0:
                if finished is not None:
                    finished.append(float(self.tunnel_mass[s // N]))
                self.tunnel_mass[s // N] = 0.0

    def carry(self, old: _Buffer, buf: _Buffer) -> None:
        """Move the slots' open decisions of the last rollout's buffer ``old`` into ``buf``."""
        for s in np.flatnonzero(self.open_k >= 0):
            k = int(self.open_k[s])
            self.open_k[s] = buf.add(old.x[k], old.action[k], old.logp[k], old.value[k])


def _new_buffer(groups: list[_Group], carried: _Buffer | None) -> _Buffer:
    buf = _Buffer()
    if carried is not None:   # the decisions still open at the end of the last rollout
        for g in groups:
            g.carry(carried, buf)
    return buf


def save_state(path: Path, journal: RunJournal, update: int, wall: float, rows: list[dict[str, float]],
               actor: Any, critic: Any, opt: Any, norm: RunningNorm, rng: np.random.Generator,
               groups: list[_Group], carried: _Buffer) -> None:
    """The whole run after ``update`` updates, as ``mappo_state.npz`` (module docstring), atomically and
    recorded in the journal."""
    arrays: dict[str, np.ndarray] = {}
    for name, net in (("actor", actor), ("critic", critic)):
        for k, v in net.state_dict().items():
            arrays[f"{name}.{k}"] = v.detach().numpy().copy()
    params = [*actor.parameters(), *critic.parameters()]
    steps = []
    for i, prm in enumerate(params):
        st = opt.state.get(prm, {})
        steps.append(float(st["step"]) if st else 0.0)
        if st:
            arrays[f"adam.{i}.exp_avg"] = st["exp_avg"].numpy().copy()
            arrays[f"adam.{i}.exp_avg_sq"] = st["exp_avg_sq"].numpy().copy()
    for j, g in enumerate(groups):
        for k, v in g.venv.snapshot().items():
            arrays[f"group{j}.{k}"] = v
        for f in _Group.SLOT_FIELDS:
            arrays[f"group{j}.{f}"] = getattr(g, f).copy()
        open_rows = g.open_k[g.open_k >= 0]
        arrays[f"group{j}.open.x"] = np.asarray([carried.x[k] for k in open_rows], np.float32).reshape(
            open_rows.size, actor[0].in_features)
        for f in ("action", "logp", "value"):
            arrays[f"group{j}.open.{f}"] = np.asarray([getattr(carried, f)[k] for k in open_rows], float)
    meta = {"format": "tunnel-marl-mappo-state", "update": update, "wall_s": wall, "rows": rows,
            "adam_steps": steps, "norm": [norm.mean, norm.var, norm.count], "rng": rng.bit_generator.state,
            "groups": len(groups)}
    arrays["meta"] = np.array(json.dumps(jsonable(meta), allow_nan=True))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        journal.record(path.name, tmp)   # the digest before the move (journal module docstring)


def load_state(path: Path, torch: Any, actor: Any, critic: Any, opt: Any, norm: RunningNorm,
               rng: np.random.Generator, groups: list[_Group]) -> tuple[int, float, list[dict[str, float]],
                                                                         _Buffer]:
    """Restore a run from ``mappo_state.npz`` (read as data, no pickles) into the fresh networks,
    optimizer, statistics, generator and groups; the update, wall seconds, curve rows and the buffer
    of the decisions still open. A file of another run's shape is a one-line ValueError."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("format") != "tunnel-marl-mappo-state" or meta.get("groups") != len(groups):
            raise ValueError("not the state of a MAPPO run of these settings")
        for name, net in (("actor", actor), ("critic", critic)):
            fresh = net.state_dict()
            loaded = {k: torch.as_tensor(arrays[f"{name}.{k}"]) for k in fresh}
            if any(loaded[k].shape != v.shape for k, v in fresh.items()):
                raise ValueError(f"its {name} has other layer sizes")
            net.load_state_dict(loaded)
        params = [*actor.parameters(), *critic.parameters()]
        for i, prm in enumerate(params):
            if f"adam.{i}.exp_avg" in arrays:
                opt.state[prm] = {"step": torch.tensor(float(meta["adam_steps"][i])),
                                  "exp_avg": torch.as_tensor(arrays[f"adam.{i}.exp_avg"]).clone(),
                                  "exp_avg_sq": torch.as_tensor(arrays[f"adam.{i}.exp_avg_sq"]).clone()}
        norm.mean, norm.var, norm.count = (float(v) for v in meta["norm"])
        rng.bit_generator.state = meta["rng"]
        carried = _Buffer()
        for j, g in enumerate(groups):
            prefix = f"group{j}."
            mine = {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
            g.obs = g.venv.restore({k: v for k, v in mine.items()   # the observations of the state
                                    if k.split(".")[0] in ("state", "episodes", "stream_seed")})
            for f in _Group.SLOT_FIELDS:
                value = arrays[prefix + f]
                if value.shape != getattr(g, f).shape:
                    raise ValueError(f"its group {j} has other sizes")
                getattr(g, f)[...] = value
            rows_open = np.flatnonzero(g.open_k >= 0)
            xs, acts = arrays[prefix + "open.x"], arrays[prefix + "open.action"]
            logps, values = arrays[prefix + "open.logp"], arrays[prefix + "open.value"]
            if len(xs) != rows_open.size:
                raise ValueError(f"its group {j} has {len(xs)} open decisions for {rows_open.size} slots")
            for r, s in enumerate(rows_open):
                g.open_k[s] = carried.add(xs[r], int(acts[r]), float(logps[r]), float(values[r]))
        return int(meta["update"]), float(meta["wall_s"]), [dict(r) for r in meta["rows"]], carried
    except (OSError, ValueError, KeyError, TypeError, IndexError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path} cannot be resumed: {' '.join(str(exc).split())[:200]}") from None


def train(cfg: MAPPOConfig) -> str:
    """Train (or resume) ``cfg`` (module docstring); the path of ``out/model.json``."""
    if not isinstance(cfg, MAPPOConfig):
        raise ValueError(f"cfg must be a MAPPOConfig, got {type(cfg).__name__}")
    cfg.validate()
    out = check_out_dir(cfg.out, kind="train", replaced=False)
    remove_stale_temp_files(out)
    state_path = out / STATE_NAME
    journal = check_resume(out, RECIPE, cfg, [state_path]) if state_path.is_file() else None
    if journal is None:
        check_recipe(out, RECIPE, cfg)
    import torch

    from ..envs.sb3_vec_env import make_vec_env

    groups = [_Group(make_vec_env(num_envs=b, n_robots=n, **cfg.param_overrides),
                     training_stream_seed(cfg.seed, j, MAPPO_TAG)) for j, (n, b) in enumerate(cfg.groups())]
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(1)
    rng = np.random.default_rng(cfg.seed)
    d_in = OBS_DIM + (INDEX_WIDTH if cfg.robot_index else 0)
    actor, critic = _mlp(torch, d_in, cfg.hidden, 2), _mlp(torch, d_in, cfg.hidden, 1)
    opt = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=cfg.learning_rate, eps=1e-5)
    norm = RunningNorm()
    start, wall0, rows, carried = 0, 0.0, [], None
    out.mkdir(parents=True, exist_ok=True)
    if journal is not None:
        start, wall0, rows, carried = load_state(state_path, torch, actor, critic, opt, norm, rng, groups)
        journal.write()
    else:
        journal = RunJournal.start(out, RECIPE, run_settings(cfg))
    if start >= cfg.updates and journal.finished == start and all((out / f).is_file() for f in FILES):
        print(f"training already complete in {cfg.out} at update {start} (budget {cfg.updates})")
        for g in groups:
            g.venv.close()
        return str(out / "model.json")
    if start:
        print(f"resuming from {STATE_NAME} at update {start}")
    journal.set_finished(None)
    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.updates, initial=start, desc=f"mappo ({cfg.policy_name()})", unit="update")
    t0 = time.perf_counter()
    update = start
    try:
        while update < cfg.updates:
            update += 1
            buf = _new_buffer(groups, carried)
            finished: list[float] = []
            for _ in range(cfg.steps):
                for j, g in enumerate(groups):
                    g.step(cfg, torch, actor, critic, norm, buf, rng, finished if j == 0 else None)
            carried = buf
            closed = np.flatnonzero(np.asarray(buf.closed))
            if closed.size >= 2:
                _ppo_update(torch, cfg, actor, critic, opt, norm, buf, closed, rng)
            rows.append({"update": update, "decisions": int(closed.size), "trials": len(finished),
                         "wall_s": wall0 + time.perf_counter() - t0,
                         "mass_g_mean": float(np.mean(finished)) if finished else float("nan")})
            if bar is not None:
                bar.update(1)
                if finished:
                    bar.set_postfix(mass_g=f"{np.mean(finished):.0f}")
            if update % cfg.checkpoint_every == 0 or update == cfg.updates:
                _write_curve(out / "curve.csv", rows)
                save_state(state_path, journal, update, wall0 + time.perf_counter() - t0, rows, actor, critic,
                           opt, norm, rng, groups, carried)
    finally:
        if bar is not None:
            bar.close()
        for g in groups:
            g.venv.close()
    wall = wall0 + time.perf_counter() - t0
    policy = export(actor, cfg, {"trained_by": RECIPE, "seed": cfg.seed, "updates": update})
    policy.save(out / "model.json")
    _write_curve(out / "curve.csv", rows)
    _plot(out, rows, f"mappo ({cfg.policy_name()}): mass per finished training trial")
    write_json_atomic(out / "config.json", {"recipe": RECIPE, **provenance(), "config": asdict(cfg),
                                            "updates": update, "groups": cfg.groups(), "wall_time_s": wall,
                                            "files": FILES})
    journal.set_finished(update)
    write_manifest(out, "train", FILES)
    return str(out / "model.json")


def _ppo_update(torch: Any, cfg: MAPPOConfig, actor: Any, critic: Any, opt: Any, norm: RunningNorm,
                buf: _Buffer, closed: np.ndarray, rng: np.random.Generator) -> None:
    """One PPO update on the closed decisions ``closed`` of ``buf``."""
    sel = closed
    pos = -np.ones(len(buf.x), np.int64)
    pos[sel] = np.arange(sel.size)
    nxt = np.asarray(buf.next_index)[sel]
    nxt_closed = np.where(nxt >= 0, pos[np.maximum(nxt, 0)], -1)
    nxt_closed = np.where((nxt >= 0) & (nxt_closed >= 0), nxt_closed, -1)
    value = np.asarray(buf.value)[sel]
    adv = chain_advantages(np.asarray(buf.reward)[sel], np.asarray(buf.dt)[sel], value,
                           np.asarray(buf.next_value)[sel], np.asarray(buf.terminal)[sel], nxt_closed,
                           cfg.gamma, cfg.lam)
    returns = adv + value
    norm.update(returns)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    x = torch.as_tensor(np.asarray(buf.x, np.float32)[sel])
    a = torch.as_tensor(np.asarray(buf.action)[sel])
    old_logp = torch.as_tensor(np.asarray(buf.logp)[sel], dtype=torch.float32)
    adv_t = torch.as_tensor(adv, dtype=torch.float32)
    target = torch.as_tensor(norm.normalize(returns), dtype=torch.float32)
    n = sel.size
    size = max(1, n // cfg.minibatches)
    for _ in range(cfg.epochs):
        order = rng.permutation(n)
        for start in range(0, n, size):
            mb = torch.as_tensor(order[start:start + size])
            dist = torch.distributions.Categorical(logits=actor(x[mb]))
            logp = dist.log_prob(a[mb])
            ratio = torch.exp(logp - old_logp[mb])
            surr = torch.min(ratio * adv_t[mb], torch.clamp(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv_t[mb])
            v_loss = ((critic(x[mb])[:, 0] - target[mb]) ** 2).mean()
            loss = -surr.mean() + cfg.vf_coef * v_loss - cfg.ent_coef * dist.entropy().mean()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_([*actor.parameters(), *critic.parameters()], 0.5)
            opt.step()
