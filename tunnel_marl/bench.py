"""Throughput of the three ways to step the model, measured in one run.

Contract
--------
:func:`run_bench` returns a list of records (JSON-ready dicts), one per measurement:

* ``impl="core"``: :func:`tunnel_marl.core.tick` on B tunnels at once (B in
  :data:`CORE_SIZES`), one :func:`core.draw_random` block per tick, driven by the
  Reversal rule computed inline from the state (YIELD with probability 0.8 where a
  CONTACT decision is pending, GO everywhere else, so every robot enters), for
  :data:`WINDOW_TICKS` ticks from mid-trial states (t = :data:`START_S`).
* ``impl="reference"``: :class:`tunnel_marl.reference.ReferenceTunnel` (one tunnel,
  plain loops) on the same work: the same start states and window, one tunnel at a
  time, one ``(N, N_RANDOM)`` block per tick. Core and reference are measured in
  interleaved rounds and each keeps its best round.
* ``impl="pettingzoo"``: :func:`tunnel_marl.parallel_env` with random legal actions
  drawn from the action masks, ``mode="event_driven"`` (the default: one step runs
  until a robot must decide; ticks counted from ``infos[agent]["ticks"]``) and
  ``mode="per_tick"`` (one step is one tick).

Every record has ``impl``, ``num_envs``, ``n_robots``, ``robot_ticks_per_s`` (ticks x
tunnels x robots per wall second), ``ticks`` and ``wall_s``; the pettingzoo records
add ``mode`` and ``env_steps_per_s``. The PettingZoo measurements run for a fixed wall
time after a short warm-up, resetting the env when its trial ends.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from . import core
from .params import TunnelParams, make_params
from .spaces import Action, Decision

__all__ = ["CORE_SIZES", "WALL_S", "QUICK_WALL_S", "run_bench", "format_table", "core_reference_ratio"]

CORE_SIZES: tuple[int, ...] = (1, 64, 1024, 8192)
"""Batch sizes (tunnels stepped at once) of the core measurements."""
N_ROBOTS = 3
P_REVERSE = 0.8
"""Give-up probability of the inline Reversal rule (the paper's value)."""
WALL_S = 1.5
"""Wall seconds per PettingZoo measurement (after the warm-up)."""
WARMUP_S = 0.2
QUICK_WALL_S = 0.05
QUICK_WARMUP_S = 0.01
START_S = 3600.0
"""Core and reference are timed from mid-trial states, one hour into a trial."""
START_TUNNELS = 64
"""Distinct start states, repeated to fill a batch."""
WINDOW_TICKS = 400
"""Ticks timed per core or reference measurement."""
ROUNDS = 3
"""Interleaved rounds of the core and reference measurements; the best round counts."""
REFERENCE_TUNNELS = 16
"""Tunnels the reference runs (one after the other) per round."""
QUICK_START_S, QUICK_WINDOW_TICKS = 300.0, 20

_YIELD, _GO = int(Action.YIELD), int(Action.GO)
_CONTACT = int(Decision.CONTACT)


def _timed_loop(step, wall_s: float, warmup_s: float) -> tuple[int, int, float]:
    """Call ``step()`` (returns ticks advanced) for ``warmup_s`` then for ``wall_s`` seconds.

    Returns (calls, ticks, elapsed seconds) of the measured part; at least one call.
    """
    end = time.perf_counter() + warmup_s
    while time.perf_counter() < end:
        step()
    calls = ticks = 0
    start = time.perf_counter()
    end = start + wall_s
    now = start
    while calls == 0 or now < end:
        ticks += step()
        calls += 1
        now = time.perf_counter()
    return calls, ticks, now - start


def _reversal_actions(rng: np.random.Generator, decision: np.ndarray) -> np.ndarray:
    """(B, N) int64: YIELD with probability P_REVERSE where a contact decision is pending, else GO."""
    give_up = (decision == _CONTACT) & (rng.random(decision.shape) < P_REVERSE)
    return np.where(give_up, _YIELD, _GO).astype(np.int64)


def start_state(params: TunnelParams, num_tunnels: int, start_s: float, seed: int = 0) -> core.TunnelState:
    """``num_tunnels`` tunnels run under the Reversal rule from t = 0 to ``start_s`` seconds.

    Core and reference are timed from these states, on the same window of a trial, so that
    both do the same work (a fresh trial's first minutes, with a 1 BL tunnel that holds a
    single robot, are not representative).
    """
    rng = np.random.default_rng(seed)
    state = core.init_state(params, num_tunnels)
    for _ in range(int(round(start_s / params.dt))):
        core.tick(params, state, _reversal_actions(rng, state.decision),
                  core.draw_random(rng, num_tunnels, params.n_robots))
    return state


def bench_core(params: TunnelParams, start: core.TunnelState, num_envs: int, window: int,
               seed: int = 0) -> dict[str, Any]:
    """Robot-ticks per second of :func:`core.tick` on ``num_envs`` tunnels for ``window`` ticks.

    The tunnels start from the rows of ``start``, repeated to fill the batch.
    """
    rng = np.random.default_rng(seed)
    state = start.rows(np.arange(num_envs) % start.num_envs)
    B, N = num_envs, params.n_robots
    t0 = time.perf_counter()
    for _ in range(window):
        actions = _reversal_actions(rng, state.decision)
        core.tick(params, state, actions, core.draw_random(rng, B, N))
    elapsed = time.perf_counter() - t0
    return {"impl": "core", "num_envs": B, "n_robots": N, "ticks": window, "wall_s": elapsed,
            "ticks_per_s": window / elapsed, "robot_ticks_per_s": window * B * N / elapsed}


def bench_reference(params: TunnelParams, start: core.TunnelState, tunnels: int, window: int,
                    seed: int = 0) -> dict[str, Any]:
    """Robot-ticks per second of the plain-loop reference: ``tunnels`` rows of ``start``, one
    after the other, each for ``window`` ticks (the same work as the core, one tunnel at a time)."""
    from .reference import ReferenceTunnel

    rng = np.random.default_rng(seed)
    N = params.n_robots
    ticks = 0
    elapsed = 0.0
    for b in range(tunnels):
        tunnel = ReferenceTunnel.from_state(params, start, b % start.num_envs)
        t0 = time.perf_counter()
        for _ in range(window):
            decision = np.array([int(r.decision) for r in tunnel.robots])[None, :]
            actions = _reversal_actions(rng, decision)[0].tolist()
            tunnel.tick(actions, core.draw_random(rng, 1, N)[0])
        elapsed += time.perf_counter() - t0
        ticks += window
    return {"impl": "reference", "num_envs": 1, "n_robots": N, "ticks": ticks, "wall_s": elapsed,
            "ticks_per_s": ticks / elapsed, "robot_ticks_per_s": ticks * N / elapsed}


def bench_pettingzoo(params: TunnelParams, event_driven: bool, wall_s: float, warmup_s: float,
                     seed: int = 0) -> dict[str, Any]:
    """Env steps and robot-ticks per second of the PettingZoo ParallelEnv, random legal actions."""
    from .pettingzoo_env import parallel_env

    env = parallel_env(params=params, event_driven=event_driven)
    rng = np.random.default_rng(seed)
    N = params.n_robots
    box = [env.reset(seed=seed)[0]]

    def step() -> int:
        if not env.agents:
            box[0] = env.reset()[0]
        obs = box[0]
        actions = {agent: int(rng.choice(np.flatnonzero(obs[agent]["action_mask"])))
                   for agent in env.agents}
        obs, _, _, _, infos = env.step(actions)
        box[0] = obs
        return int(next(iter(infos.values()))["ticks"])

    steps, ticks, elapsed = _timed_loop(step, wall_s, warmup_s)
    return {"impl": "pettingzoo", "mode": "event_driven" if event_driven else "per_tick",
            "num_envs": 1, "n_robots": N, "ticks": ticks, "wall_s": elapsed, "env_steps": steps,
            "env_steps_per_s": steps / elapsed, "ticks_per_s": ticks / elapsed,
            "robot_ticks_per_s": ticks * N / elapsed}


def run_bench(quick: bool = False, wall_s: float | None = None, sizes: tuple[int, ...] = CORE_SIZES,
              params: TunnelParams | None = None, progress: Any = None) -> list[dict[str, Any]]:
    """All measurements: the core at each size, the reference, the PettingZoo env (both modes).

    Core and reference: ``ROUNDS`` interleaved rounds of the same trial window
    (:data:`WINDOW_TICKS` ticks from t = :data:`START_S`), keeping each one's best round, so
    that a slow moment of the machine does not bias their ratio. PettingZoo: ``wall_s``
    seconds per mode (default :data:`WALL_S`, or :data:`QUICK_WALL_S` with ``quick``).
    ``params`` defaults to the model defaults with 3 robots. ``progress``, if given, is
    called with a short label before each measurement.
    """
    wall = (QUICK_WALL_S if quick else WALL_S) if wall_s is None else float(wall_s)
    if not wall > 0:
        raise ValueError(f"wall time per measurement must be > 0 s, got {wall_s!r}")
    warmup = QUICK_WARMUP_S if quick else WARMUP_S
    params = params or make_params(n_robots=N_ROBOTS)
    note = progress or (lambda label: None)
    start_s, window, rounds, ref_tunnels = ((QUICK_START_S, QUICK_WINDOW_TICKS, 1, 2) if quick else
                                            (START_S, WINDOW_TICKS, ROUNDS, REFERENCE_TUNNELS))
    note(f"mid-trial start states (t = {start_s:g} s)")
    start = start_state(params, START_TUNNELS, start_s)
    best: dict[Any, dict[str, Any]] = {}

    def keep(key: Any, record: dict[str, Any]) -> None:
        if key not in best or record["robot_ticks_per_s"] > best[key]["robot_ticks_per_s"]:
            best[key] = record

    for k in range(rounds):
        for B in sizes:
            note(f"core B={B} (round {k + 1}/{rounds})")
            keep(("core", B), bench_core(params, start, int(B), window, seed=k))
        note(f"reference (round {k + 1}/{rounds})")
        keep("reference", bench_reference(params, start, ref_tunnels, window, seed=k))
    records = [best[("core", int(B))] for B in sizes] + [best["reference"]]
    for event_driven in (True, False):
        note(f"pettingzoo {'event_driven' if event_driven else 'per_tick'}")
        records.append(bench_pettingzoo(params, event_driven, wall, warmup))
    return records


def core_reference_ratio(records: list[dict[str, Any]], num_envs: int = 1024) -> float | None:
    """robot-ticks/s of the core at ``num_envs`` over that of the reference (None if either is missing)."""
    core_rate = [r["robot_ticks_per_s"] for r in records if r["impl"] == "core" and r["num_envs"] == num_envs]
    ref_rate = [r["robot_ticks_per_s"] for r in records if r["impl"] == "reference"]
    if not core_rate or not ref_rate:
        return None
    return core_rate[0] / ref_rate[0]


def format_table(records: list[dict[str, Any]]) -> str:
    """A plain-text table of the records plus the core/reference ratio line."""
    head = ("impl", "mode", "envs", "robots", "robot-ticks/s", "env steps/s", "ticks")
    rows = [head]
    for r in records:
        steps = r.get("env_steps_per_s")
        rows.append((r["impl"], r.get("mode", "-"), str(r["num_envs"]), str(r["n_robots"]),
                     f"{r['robot_ticks_per_s']:,.0f}", "-" if steps is None else f"{steps:,.0f}",
                     str(r["ticks"])))
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    right = {2, 3, 4, 5, 6}
    lines = ["  ".join(c.rjust(w) if i in right else c.ljust(w)
                       for i, (c, w) in enumerate(zip(row, widths, strict=True))) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    ratio = core_reference_ratio(records)
    if ratio is not None:
        lines.append(f"core (B=1024) / reference: {ratio:,.0f}x robot-ticks/s")
    return "\n".join(lines)
