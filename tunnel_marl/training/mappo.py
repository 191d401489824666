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
* Inputs: the observation, scaled (:func:`tunnel_marl.model.spaces.observation_scale`), and,
  with ``robot_index``, the robot's index one-hot over
  :data:`tunnel_marl.policies.mlp.INDEX_WIDTH` inputs (MAPPO's agent indication). Actor and
  critic are separate tanh MLPs; the critic reads the same inputs (a local critic).
* The final model is the actor after the last update, exported as a compiled network policy
  (:class:`tunnel_marl.policies.mlp.MLPPolicy`, ``model.json``, sampling its actions as it was
  trained to), named ``mappo-index`` or ``mappo-idfree``. Files in ``out``: ``model.json``,
  ``curve.csv`` (per update: decisions, finished trials, their mean mass; rewritten every 10
  updates), ``curve.png``,
  ``config.json``. There is no resume: a run of ``updates`` takes minutes; a rerun into a
  finished ``out`` says so and changes nothing, into an unfinished one starts afresh.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from .._version import provenance
from ..model.limits import MAX_ROBOTS, MAX_TRAINING_SEED, check_count, check_real, check_seed
from ..model.spaces import OBS, OBS_DIM, observation_scale
from ..policies.mlp import INDEX_WIDTH, MLPPolicy
from ..util.outputs import check_out_dir, write_json_atomic, write_manifest
from . import curves
from .config import TrainingConfig

__all__ = ["CURVE_COLUMNS", "MAPPOConfig", "chain_advantages", "train"]

RECIPE = "mappo"
CURVE_COLUMNS = ("update", "decisions", "trials", "wall_s", "mass_g_mean")
FILES = ["model.json", "curve.csv", "curve.png", "config.json"]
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
    out: str = "runs/mappo"
    """Output directory (model.json, curve.csv, curve.png, config.json)."""

    QUICK: ClassVar[dict[str, Any]] = dict(updates=2, num_envs=2, steps=16, epochs=1, minibatches=2, hidden=4,
                                           progress=False, param_overrides={"trial_duration": 300.0})

    @classmethod
    def quick(cls, **kw: Any) -> MAPPOConfig:
        """A smoke run of seconds."""
        return cls(**{**cls.QUICK, **kw})

    def validate(self) -> None:
        check_count("n_robots", self.n_robots, MAX_ROBOTS)
        check_seed(self.seed, "seed", high=MAX_TRAINING_SEED)
        for name, high in (("updates", 10**7), ("num_envs", 4096), ("steps", 10**6), ("epochs", 1000),
                           ("minibatches", 10**4), ("hidden", 256)):
            check_count(name, getattr(self, name), high)
        check_real("learning_rate", self.learning_rate, 0.0, 1.0, low_open=True)
        check_real("gamma", self.gamma, 0.0, 1.0, low_open=True)
        for name in ("lam", "clip", "ent_coef", "vf_coef"):
            check_real(name, getattr(self, name), 0.0, 10.0)

    def policy_name(self) -> str:
        return "mappo-index" if self.robot_index else "mappo-idfree"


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


def train(cfg: MAPPOConfig) -> str:
    """Train ``cfg`` (module docstring); the path of ``out/model.json``."""
    if not isinstance(cfg, MAPPOConfig):
        raise ValueError(f"cfg must be a MAPPOConfig, got {type(cfg).__name__}")
    cfg.validate()
    out = check_out_dir(cfg.out, kind="train", replaced=False)
    if all((out / f).is_file() for f in FILES):
        print(f"training already complete in {cfg.out}")
        return str(out / "model.json")
    import torch

    from ..envs.sb3_vec_env import make_vec_env

    venv = make_vec_env(num_envs=cfg.num_envs, n_robots=cfg.n_robots, **cfg.param_overrides)
    duration = float(venv.params.trial_duration)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(1)
    rng = np.random.default_rng(cfg.seed)
    N, S = cfg.n_robots, cfg.num_envs * cfg.n_robots
    d_in = OBS_DIM + (INDEX_WIDTH if cfg.robot_index else 0)
    actor, critic = _mlp(torch, d_in, cfg.hidden, 2), _mlp(torch, d_in, cfg.hidden, 1)
    opt = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=cfg.learning_rate, eps=1e-5)
    norm = RunningNorm()
    venv.seed(int(cfg.seed))
    obs = venv.reset()
    open_k = np.full(S, -1, np.int64)     # each slot's open decision in the buffer
    open_t = np.zeros(S)                  # its time
    acc = np.zeros(S)                     # kg since it
    tunnel_mass = np.zeros(cfg.num_envs)
    carried: _Buffer | None = None
    rows: list[dict[str, float]] = []
    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.updates, desc=f"mappo ({cfg.policy_name()})", unit="update")
    t0 = time.perf_counter()
    try:
        for update in range(1, cfg.updates + 1):
            buf = _Buffer()
            if carried is not None:   # the decisions still open at the end of the last rollout
                for k in np.flatnonzero(open_k >= 0):
                    old = int(open_k[k])
                    open_k[k] = buf.add(carried.x[old], carried.action[old], carried.logp[old],
                                        carried.value[old])
            finished: list[float] = []
            for _ in range(cfg.steps):
                pending = np.flatnonzero(venv.action_masks()[:, 1])
                actions = np.zeros(S, np.int64)
                now = obs[:, TIME_COLUMN].astype(np.float64) * duration
                if pending.size:
                    x = inputs(obs[pending], pending, N, cfg.robot_index)
                    with torch.no_grad():
                        xt = torch.as_tensor(x)
                        logits = actor(xt)
                        value = norm.denormalize(critic(xt)[:, 0].double().numpy())
                        probs = torch.softmax(logits.double(), dim=1).numpy()
                    a = (rng.random(pending.size) < probs[:, 1]).astype(np.int64)
                    logp = np.log(np.maximum(probs[np.arange(pending.size), a], 1e-12))
                    for j, s in enumerate(pending):
                        k_new = buf.add(x[j], int(a[j]), float(logp[j]), float(value[j]))
                        k_old = open_k[s]
                        if k_old >= 0:
                            buf.close(int(k_old), acc[s], now[s] - open_t[s], float(value[j]), False, k_new)
                        open_k[s], open_t[s], acc[s] = k_new, now[s], 0.0
                    actions[pending] = a
                obs, rewards, dones, infos = venv.step(actions)
                acc += rewards / 1000.0
                tunnel_mass += rewards.reshape(cfg.num_envs, N)[:, 0]
                for s in np.flatnonzero(dones):
                    if open_k[s] >= 0:
                        t_end = float(infos[s]["terminal_observation"][TIME_COLUMN]) * duration
                        buf.close(int(open_k[s]), acc[s], t_end - open_t[s], 0.0, True, -1)
                    open_k[s], acc[s] = -1, 0.0
                    if s % N == 0:
                        finished.append(float(tunnel_mass[s // N]))
                        tunnel_mass[s // N] = 0.0
            carried = buf
            closed = np.flatnonzero(np.asarray(buf.closed))
            if closed.size >= 2:
                _ppo_update(torch, cfg, actor, critic, opt, norm, buf, closed, rng)
            rows.append({"update": update, "decisions": int(closed.size), "trials": len(finished),
                         "wall_s": time.perf_counter() - t0,
                         "mass_g_mean": float(np.mean(finished)) if finished else float("nan")})
            if bar is not None:
                bar.update(1)
                if finished:
                    bar.set_postfix(mass_g=f"{np.mean(finished):.0f}")
            if update % 10 == 0:
                _write_curve(out / "curve.csv", rows)
    finally:
        if bar is not None:
            bar.close()
        venv.close()
    wall = time.perf_counter() - t0
    policy = export(actor, cfg, {"trained_by": RECIPE, "seed": cfg.seed, "updates": cfg.updates})
    policy.save(out / "model.json")
    _write_curve(out / "curve.csv", rows)
    _plot(out, rows, f"mappo ({cfg.policy_name()}): mass per finished training trial")
    write_json_atomic(out / "config.json", {"recipe": RECIPE, **provenance(), "config": asdict(cfg),
                                            "updates": cfg.updates, "wall_time_s": wall, "files": FILES})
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
