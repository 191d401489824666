"""Training throughput: SB3 PPO through the native VecEnv against PettingZoo + SuperSuit.

Contract
--------
:func:`run_train_bench` trains the same SB3 algorithm, with the same hyperparameters
(:data:`PPO_KWARGS`), the same number of slots (B tunnels x N robots) and the same
number of timesteps, through each setup of :data:`SETUPS`:

* ``"native"``: ``PPO("MlpPolicy")`` on :func:`tunnel_marl.vec_env` (``num_envs=B``);
* ``"supersuit"``: the same PPO on :func:`tunnel_marl.parallel_env` made an SB3 VecEnv by
  SuperSuit (``pettingzoo_env_to_vec_env_v1`` then ``concat_vec_envs_v1(..., num_vec_envs=B,
  num_cpus=0, base_class="stable_baselines3")``), with the observation reduced to the
  ``"observation"`` Box by :class:`ObservationOnly` (which also marks the end of a trial
  ``TimeLimit.truncated``, as the native VecEnv does, so PPO bootstraps it the same way);
* ``"native_maskable"``: sb3-contrib's ``MaskablePPO`` on the native VecEnv (the
  recommended recipe), with the same hyperparameters.

Both envs step event-driven (one step runs until some robot must decide) with the team
reward. The outermost VecEnv of each setup is wrapped in a timing ``VecEnvWrapper``
(:func:`timed_vec_env`) that sums the wall time spent inside ``reset``, ``step_async``,
``step_wait`` and ``env_method`` (MaskablePPO reads its action masks through it).

Each setup's model is built once (torch, numpy and random seeded with :data:`SEED`, the
envs too) and warmed up by a short ``learn``; then, in ``rounds`` interleaved rounds
(setup after setup), ``model.learn(timesteps, reset_num_timesteps=False)`` is timed. The
envs are not reset between the warm-up and the rounds, so the timed steps run on through
the trials (about 650 event-driven steps each) instead of repeating their first minutes.
SB3 rounds the work up to whole rollouts (``n_steps x slots``), so a round's steps (the
growth of ``model.num_timesteps``) is at least ``timesteps``. torch runs with
``torch.set_num_threads(threads)`` during the run (restored afterwards).

:func:`run_train_bench` returns one record (a JSON-ready dict) per setup: ``setup``,
``algo``, ``num_envs`` (tunnels B), ``n_robots``, ``slots``, ``timesteps`` (steps per
round), ``requested_timesteps``, and the medians over rounds of ``seconds`` (``learn``
wall time), ``steps_per_s``, ``env_s`` (time inside the env) and ``env_share``
(``env_s / seconds``); ``rounds`` (every round's figures), ``ratio`` (native steps/s
over this setup's; 1 for ``"native"``, None without a native record), ``torch_threads``
and ``hyperparameters``.

SB3, sb3-contrib and SuperSuit are imported when a measurement runs, never at import;
a missing one raises ``ValueError`` naming the extra to install. Every setup's env and model
are kept until the end of the run, and their memory (:func:`train_bench_bytes`) is checked
against the machine's (:func:`tunnel_marl.model.limits.check_memory`) before any is built.
"""

from __future__ import annotations

import copy
import math
import statistics
import time
import warnings
from functools import cache
from typing import Any

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from ..model.limits import SLOT_BYTES, check_memory, rollout_bytes, tunnels_bytes
from ..model.params import TunnelParams, make_params
from ..model.spaces import OBS_DIM
from .throughput import N_ROBOTS, format_targets, judge_targets

__all__ = ["SETUPS", "PPO_KWARGS", "DEFAULT_TIMESTEPS", "DEFAULT_NUM_ENVS", "ObservationOnly",
           "run_train_bench", "format_table", "check_dependencies", "check_train_bench_memory",
           "train_bench_bytes"]

SETUPS: tuple[str, ...] = ("native", "supersuit", "native_maskable")
"""Setups measured, in this order (the ratio column is native over each)."""
ALGOS = {"native": "PPO", "supersuit": "PPO", "native_maskable": "MaskablePPO"}
PPO_KWARGS: dict[str, Any] = {"n_steps": 64, "batch_size": 512, "n_epochs": 10,
                              "policy_kwargs": {"net_arch": [64, 64]}, "device": "cpu"}
"""Hyperparameters shared by every setup (the rest are SB3's defaults)."""
DEFAULT_NUM_ENVS = 16
"""Tunnels B of the default run (x 3 robots = 48 slots)."""
DEFAULT_TIMESTEPS = 12_288
"""Timesteps per timed ``learn`` of the default run (4 rollouts of 64 steps x 48 slots)."""
DEFAULT_ROUNDS = 3
DEFAULT_THREADS = 1
QUICK_NUM_ENVS, QUICK_TIMESTEPS, QUICK_ROUNDS = 4, 768, 1
"""``quick``: B = 4 (a rollout of 768 steps, which SB3 splits into a batch of 512 and one of 256)."""
WARMUP_ROLLOUTS = 1
"""Rollouts of the untimed warm-up ``learn`` of each model."""
SEED = 0
ROLLOUT_VALUES = 7
"""float32 values per slot and step of SB3's rollout buffer besides the observation: action, reward,
return, episode start, value, log-probability, advantage (MaskablePPO adds the 2 mask values)."""
SUPERSUIT_TUNNEL_BYTES = 50_000
"""Bytes per tunnel of the ``"supersuit"`` setup's env: one PettingZoo env of Python objects per
tunnel (measured: about 45 kB each with 3 robots)."""


def check_dependencies(setups: tuple[str, ...] = SETUPS) -> None:
    """ValueError naming what to install if torch, SB3, sb3-contrib or SuperSuit is missing."""
    needed = ["torch", "stable_baselines3"]
    if "native_maskable" in setups:
        needed.append("sb3_contrib")
    if "supersuit" in setups:
        needed.append("supersuit")
    for name in needed:
        try:
            __import__(name)
        except ImportError as exc:
            raise ValueError(
                f"the training benchmark needs torch, stable-baselines3, sb3-contrib and supersuit "
                f"({name} is missing: {exc}): pip install -e '.[train]'") from None


class ObservationOnly(BaseParallelWrapper):
    """A tunnel ParallelEnv whose observations are the ``"observation"`` Box only.

    The ``action_mask`` part is dropped (PPO does not use it; the env ignores actions where
    no decision is pending). When the trial ends (truncation) every agent's info gets
    ``"TimeLimit.truncated": True``, which SB3 reads to bootstrap the value of the last
    observation, as it does for the native VecEnv.
    """

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.metadata = env.metadata
        self._spaces = {agent: env.observation_space(agent)["observation"] for agent in env.possible_agents}

    def observation_space(self, agent: str) -> Any:
        return self._spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return {agent: o["observation"] for agent, o in obs.items()}, infos

    def step(self, actions: dict[str, Any]):
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        for agent, truncated in truncs.items():
            if truncated and not terms[agent]:
                infos[agent]["TimeLimit.truncated"] = True
        return {agent: o["observation"] for agent, o in obs.items()}, rewards, terms, truncs, infos


@cache
def _timer_class() -> type:
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class TimedVecEnv(VecEnvWrapper):
        """Sums the wall time spent inside the wrapped VecEnv (reset, step, env_method)."""

        def __init__(self, venv: Any) -> None:
            super().__init__(venv)
            self.clear()

        def clear(self) -> None:
            self.env_s = 0.0

        def reset(self) -> np.ndarray:
            t0 = time.perf_counter()
            try:
                return self.venv.reset()
            finally:
                self.env_s += time.perf_counter() - t0

        def step_async(self, actions: np.ndarray) -> None:
            t0 = time.perf_counter()
            try:
                self.venv.step_async(actions)
            finally:
                self.env_s += time.perf_counter() - t0

        def step_wait(self) -> Any:
            t0 = time.perf_counter()
            try:
                return self.venv.step_wait()
            finally:
                self.env_s += time.perf_counter() - t0

        def env_method(self, method_name: str, *method_args: Any, indices: Any = None,
                       **method_kwargs: Any) -> list[Any]:
            t0 = time.perf_counter()
            try:
                return self.venv.env_method(method_name, *method_args, indices=indices, **method_kwargs)
            finally:
                self.env_s += time.perf_counter() - t0

    return TimedVecEnv


def timed_vec_env(venv: Any) -> Any:
    """``venv`` wrapped in a VecEnvWrapper whose ``env_s`` sums the time spent inside it."""
    with warnings.catch_warnings():
        # SuperSuit's SB3 wrapper has no get_attr("render_mode") underneath; SB3 warns and uses None.
        warnings.filterwarnings("ignore", message="The `render_mode` attribute is not defined")
        return _timer_class()(venv)


def make_setup_env(setup: str, num_envs: int, params: TunnelParams, seed: int = SEED) -> Any:
    """The (untimed) SB3 VecEnv of ``setup``: ``num_envs`` tunnels x ``n_robots`` slots, seeded."""
    if setup in ("native", "native_maskable"):
        from ..envs.sb3_vec_env import make_vec_env

        venv = make_vec_env(num_envs, params=params, reward="team")
        venv.seed(seed)   # used by the next reset()
        return venv
    if setup == "supersuit":
        import supersuit as ss

        from ..envs.pettingzoo_env import parallel_env

        par = ObservationOnly(parallel_env(params=params, event_driven=True, reward="team"))
        markov = ss.pettingzoo_env_to_vec_env_v1(par)
        venv = ss.concat_vec_envs_v1(markov, num_vec_envs=num_envs, num_cpus=0,
                                     base_class="stable_baselines3")
        # SuperSuit's SB3 wrapper has no working seed() (it reaches the gymnasium-style
        # ConcatVecEnv, which has none): seed its tunnels by one reset of the inner env
        # (tunnel i gets seed + i); later resets continue their generators.
        venv.venv.reset(seed=seed)
        return venv
    raise ValueError(f"unknown setup {setup!r}; allowed: {', '.join(SETUPS)}")


def make_model(setup: str, venv: Any, seed: int = SEED) -> Any:
    """The model of ``setup`` on ``venv`` with :data:`PPO_KWARGS`.

    The global generators (random, numpy, torch) are seeded here, not through the model's
    ``seed=``: that also calls ``venv.seed()``, which SuperSuit's SB3 wrapper lacks.
    """
    from stable_baselines3.common.utils import set_random_seed

    if ALGOS[setup] == "MaskablePPO":
        from sb3_contrib import MaskablePPO as algo
    else:
        from stable_baselines3 import PPO as algo
    set_random_seed(seed)
    return algo("MlpPolicy", venv, verbose=0, **PPO_KWARGS)


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def train_bench_bytes(num_envs: int, n_robots: int, setups: tuple[str, ...] = SETUPS) -> float:
    """Estimated peak bytes of :func:`run_train_bench` on ``num_envs`` tunnels of ``n_robots``: each
    setup's rollout buffer (:func:`tunnel_marl.model.limits.rollout_bytes`) and env, all kept until the
    end of the run."""
    total = 0.0
    for setup in setups:
        values = OBS_DIM + ROLLOUT_VALUES + (2 if ALGOS[setup] == "MaskablePPO" else 0)
        total += rollout_bytes(num_envs * n_robots, PPO_KWARGS["n_steps"], values)
        total += (float(num_envs) * SUPERSUIT_TUNNEL_BYTES if setup == "supersuit"
                  else tunnels_bytes(num_envs, n_robots, SLOT_BYTES))
    return total


def check_train_bench_memory(num_envs: int, n_robots: int = N_ROBOTS, setups: tuple[str, ...] = SETUPS,
                             label: str = "num_envs") -> None:
    """ValueError naming ``label`` when :func:`train_bench_bytes` exceeds what the machine allows."""
    check_memory(train_bench_bytes(num_envs, n_robots, setups),
                 f"{label} {num_envs} with {n_robots} robots in {len(setups)} setup(s)")


def run_train_bench(quick: bool = False, timesteps: int | None = None, num_envs: int | None = None,
                    rounds: int | None = None, threads: int = DEFAULT_THREADS,
                    setups: tuple[str, ...] = SETUPS, params: TunnelParams | None = None,
                    progress: Any = None) -> list[dict[str, Any]]:
    """Training throughput of each setup (contract: module docstring); one record per setup.

    ``timesteps``, ``num_envs`` and ``rounds`` default to :data:`DEFAULT_TIMESTEPS`,
    :data:`DEFAULT_NUM_ENVS` and :data:`DEFAULT_ROUNDS` (much smaller with ``quick``).
    ``params`` defaults to the model defaults with 3 robots. ``progress``, if given, is
    called with a short label before each phase.
    """
    timesteps = _positive_int("timesteps", (QUICK_TIMESTEPS if quick else DEFAULT_TIMESTEPS)
                              if timesteps is None else timesteps)
    num_envs = _positive_int("num_envs", (QUICK_NUM_ENVS if quick else DEFAULT_NUM_ENVS)
                             if num_envs is None else num_envs)
    rounds = _positive_int("rounds", (QUICK_ROUNDS if quick else DEFAULT_ROUNDS)
                           if rounds is None else rounds)
    threads = _positive_int("threads", threads)
    unknown = [s for s in setups if s not in SETUPS]
    if unknown or not setups:
        raise ValueError(f"setups must be a non-empty subset of {', '.join(SETUPS)}, got {setups!r}")
    params = params or make_params(n_robots=N_ROBOTS)
    check_train_bench_memory(num_envs, params.n_robots, tuple(setups))
    check_dependencies(tuple(setups))
    import torch

    note = progress or (lambda label: None)
    slots = num_envs * params.n_robots
    rollout = PPO_KWARGS["n_steps"] * slots
    saved_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        models: dict[str, Any] = {}
        timers: dict[str, Any] = {}
        for setup in setups:
            note(f"{setup}: building {ALGOS[setup]} on {num_envs} tunnels x {params.n_robots} robots, "
                 f"warm-up ({WARMUP_ROLLOUTS} rollout of {rollout} steps)")
            timers[setup] = timed_vec_env(make_setup_env(setup, num_envs, params))
            with warnings.catch_warnings():
                if quick:   # the quick rollout (768 steps) is not a multiple of batch_size, on purpose
                    warnings.filterwarnings("ignore", message="You have specified a mini-batch size")
                models[setup] = make_model(setup, timers[setup])
            models[setup].learn(total_timesteps=WARMUP_ROLLOUTS * rollout)
        runs: dict[str, list[dict[str, float]]] = {s: [] for s in setups}
        for k in range(rounds):
            for setup in setups:
                note(f"{setup}: round {k + 1}/{rounds}, {timesteps:,} timesteps")
                model, timer = models[setup], timers[setup]
                timer.clear()
                before = int(model.num_timesteps)
                t0 = time.perf_counter()
                model.learn(total_timesteps=timesteps, reset_num_timesteps=False)
                seconds = time.perf_counter() - t0
                steps = int(model.num_timesteps) - before
                runs[setup].append({"timesteps": steps, "seconds": seconds, "steps_per_s": steps / seconds,
                                    "env_s": timer.env_s, "env_share": timer.env_s / seconds})
        for timer in timers.values():
            timer.close()
    finally:
        torch.set_num_threads(saved_threads)

    records = []
    for setup in setups:
        rs = runs[setup]
        med = {key: statistics.median(r[key] for r in rs) for key in ("seconds", "steps_per_s", "env_s",
                                                                      "env_share")}
        records.append({
            "setup": setup, "algo": ALGOS[setup], "num_envs": num_envs, "n_robots": params.n_robots,
            "slots": slots, "requested_timesteps": timesteps, "timesteps": min(r["timesteps"] for r in rs),
            **med, "rounds": rs, "torch_threads": threads, "hyperparameters": copy.deepcopy(PPO_KWARGS),
        })
    base = next((r["steps_per_s"] for r in records if r["setup"] == "native"), None)
    for r in records:
        r["ratio"] = None if base is None else base / r["steps_per_s"]
    return records


def format_table(records: list[dict[str, Any]]) -> str:
    """A plain-text table of the records (ratio: native steps/s over the setup's)."""
    head = ("setup", "algo", "slots", "timesteps", "seconds", "steps/s", "env share %", "native/setup")
    rows = [head]
    for r in records:
        ratio = r.get("ratio")
        rows.append((r["setup"], r["algo"], str(r["slots"]), f"{r['timesteps']:,}", f"{r['seconds']:.2f}",
                     f"{r['steps_per_s']:,.0f}", f"{100 * r['env_share']:.1f}",
                     "-" if ratio is None or not math.isfinite(ratio) else f"{ratio:.2f}x"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) if i < 2 else c.rjust(w)
                       for i, (c, w) in enumerate(zip(row, widths, strict=True))) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    if records:
        r = records[0]
        hp = r["hyperparameters"]
        n_rounds = len(r["rounds"])
        lines.append(f"B = {r['num_envs']} tunnels x {r['n_robots']} robots; n_steps={hp['n_steps']}, "
                     f"batch_size={hp['batch_size']}, n_epochs={hp['n_epochs']}, "
                     f"net_arch={hp['policy_kwargs']['net_arch']}, device={hp['device']}; "
                     f"torch threads {r['torch_threads']}; median of {n_rounds} interleaved round(s)")
        native = [x for x in records if x["setup"] == "native"]
        ss = [x for x in records if x["setup"] == "supersuit"]
        if native and ss:
            ratio = native[0]["steps_per_s"] / ss[0]["steps_per_s"]
            lines.append(f"native VecEnv / PettingZoo + SuperSuit: {ratio:.1f}x training steps/s")
            lines.append(f"  at most {ratio_bound(ss[0]):.2f}x with an env that took no time: the SuperSuit "
                         f"run spends {100 * (1 - ss[0]['env_share']):.0f}% of its time outside the env")
        lines += format_targets(check_targets(records))
    return "\n".join(lines)


TARGETS: dict[str, tuple[str, float, str]] = {
    "env_share": ("<=", 0.10, "share of native SB3 PPO training time spent in the env"),
    "native_over_supersuit": (">=", 10.0, "native VecEnv / PettingZoo + SuperSuit, training steps/s"),
}
"""name -> (comparison, target, what is measured): the training speed goals set for the compiled core."""


def ratio_bound(supersuit: dict[str, Any]) -> float:
    """The largest native / SuperSuit ratio possible: SuperSuit's time if the env cost nothing.

    Both setups run the same PPO updates, so a native run is at least as long as the part of
    the SuperSuit run spent outside the env: the ratio is at most ``1 / (1 - env_share)``.
    """
    outside = 1.0 - supersuit["env_share"]
    return math.inf if outside <= 0 else 1.0 / outside


def check_targets(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per :data:`TARGETS` entry: ``name``, ``what``, ``value`` (None if not measured),
    ``op``, ``target``, ``met`` (None if not measured)."""
    native = next((r for r in records if r["setup"] == "native"), None)
    ss = next((r for r in records if r["setup"] == "supersuit"), None)
    values = {"env_share": None if native is None else native["env_share"],
              "native_over_supersuit": (None if native is None or ss is None
                                        else native["steps_per_s"] / ss["steps_per_s"])}
    return judge_targets(TARGETS, values)
