"""Throughput of the model and its adapters, measured side by side in one run, with targets.

Contract
--------
:func:`run_bench` returns a list of records (JSON-ready dicts), one per measurement:

* ``impl="core"``: the compiled core on B tunnels at once (B in :data:`CORE_SIZES`): every
  tunnel runs :data:`WINDOW_TICKS` ticks from a mid-trial state (t = :data:`START_S`)
  under the Reversal rule (P_r = :data:`P_REVERSE`), in one call of the compiled
  whole-trial loop (:func:`tunnel_marl.policies.compiled.run_trials`), on ``threads`` threads.
  With more than one thread, the largest batch is measured on one thread too (``mode`` "1
  thread", in the same rounds): the speed per thread, which a shared machine's load changes
  less than the speed of two threads.
* ``impl="reference"``: :class:`tunnel_marl.model.reference.ReferenceTunnel` (plain loops) on the
  same work, one tunnel at a time, the same rule in Python. Core and reference are
  measured in interleaved rounds and each keeps its best round.
* ``impl="events"``: :func:`bench_events`, the share of the core rows' ticks that hold an event
  (counted on the reference), the floor of the ticks that a core gliding between events does in
  full; the table prints it beside the core's time per tunnel-tick and the time the ratio
  target leaves it.
* ``impl="evaluate"``: :func:`tunnel_marl.evaluation.evaluate.evaluate` of the Adaptive rule,
  :data:`EVAL_TRIALS` trials x :data:`EVAL_HOURS` h of the default model (``wall_s``), the best
  of :data:`ROUNDS` runs.
  Then the pair (``pair`` set): the Adaptive rule and the shipped network policy
  (``policy="shipped"``, compiled) on :data:`LEARNED_TRIALS` trials x :data:`LEARNED_HOURS` h
  each, in interleaved rounds, the best of each; their ratio is the ``learned_over_adaptive``
  target.
* ``impl="pettingzoo"``: :func:`tunnel_marl.parallel_env` with random legal actions,
  ``mode="event_driven"`` (one step per decision) and ``mode="per_tick"``.
* ``impl="mpe2"``: the Farama MPE ``simple_spread`` ParallelEnv (package ``mpe2``, the
  highest version of it that the package has) with random actions, for comparison; a
  record with ``missing`` set when the package is not installed.
* ``impl="startup"``: the first use of the library in a fresh process (import, one small
  evaluation of each kind, one env step; see :func:`first_use`): ``cold_s`` with an empty
  ``NUMBA_CACHE_DIR`` (everything compiles), ``warm_s`` with the cache it left;
  ``import_s`` for ``import tunnel_marl`` alone (compiles nothing). Skipped with ``quick``.

Throughput records have ``robot_ticks_per_s`` (ticks x tunnels x robots per wall second),
``ticks`` and ``wall_s``; env records add ``env_steps_per_s``. :func:`check_targets`
compares the figures with :data:`TARGETS`; :func:`format_table` prints both.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from typing import Any

import numba
import numpy as np

from ..model import core
from ..model.jit_cache import compile_notices
from ..model.params import TunnelParams, make_params
from ..model.spaces import Action, Decision, Mode
from ..model.stream import keys_for
from ..util.units import SECONDS_PER_HOUR

__all__ = ["CORE_SIZES", "WALL_S", "QUICK_WALL_S", "TARGETS", "run_bench", "format_table",
           "core_reference_ratio", "check_targets", "first_use", "compile_all", "bench_events"]

CORE_SIZES: tuple[int, ...] = (1, 64, 1024)
"""Batch sizes (tunnels stepped at once) of the core measurements."""
N_ROBOTS = 3
"""Robots per tunnel in every throughput measurement, of the core and of training (the paper's 3)."""
P_REVERSE = 0.8
"""Give-up probability of the Reversal rule (the paper's value)."""
WALL_S = 1.5
"""Wall seconds per env measurement (after the warm-up)."""
WARMUP_S = 0.2
QUICK_WALL_S = 0.05
QUICK_WARMUP_S = 0.01
START_S = SECONDS_PER_HOUR
"""Core and reference are timed from mid-trial states, one hour into a trial."""
START_TUNNELS = 64
"""Distinct start states, repeated to fill a batch (each copy with its own stream)."""
WINDOW_TICKS = 2000
"""Ticks timed per core measurement."""
REFERENCE_TICKS = 300
"""Ticks timed per reference tunnel."""
ROUNDS = 3
"""Interleaved rounds of the core and reference measurements; the best round counts."""
REFERENCE_TUNNELS = 8
"""Tunnels the reference runs (one after the other) per round."""
QUICK_START_S, QUICK_WINDOW_TICKS, QUICK_REFERENCE_TICKS = 300.0, 20, 20
EVAL_TRIALS, EVAL_HOURS = 200, 3.0
QUICK_EVAL_TRIALS, QUICK_EVAL_HOURS = 4, 0.1
LEARNED_TRIALS, LEARNED_HOURS = 64, 1.0
"""The learned-against-scripted pair: the shipped network and the Adaptive rule, each through
``evaluate`` (compiled), the best of :data:`ROUNDS` interleaved rounds."""

TARGETS: dict[str, tuple[str, float, str]] = {
    "core_robot_ticks_per_s": (">=", 50e6, "core robot-ticks/s at B = 1024 x 3 robots"),
    "core_over_reference": (">=", 3000.0, "core (B = 1024) / reference, robot-ticks/s"),
    "evaluate_s": ("<=", 0.1, f"{EVAL_TRIALS} trials x {EVAL_HOURS:g} h of Adaptive through evaluate, s"),
    "pettingzoo_over_mpe2": (">=", 2.0, "PettingZoo env event-driven steps/s / MPE simple_spread steps/s"),
    "learned_over_adaptive": ("<=", 5.0, f"shipped network / Adaptive, wall time of {LEARNED_TRIALS} "
                                         f"trials x {LEARNED_HOURS:g} h through evaluate"),
    "cold_s": ("<=", 60.0, "first use in a fresh process with an empty numba cache (everything compiles), s"),
}
"""name -> (comparison, target, what is measured): the speed goals set for the compiled core."""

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


def _run(params: TunnelParams, state: core.TunnelState, ticks: int, seed: int) -> None:
    """``ticks`` ticks of every tunnel of ``state`` under the Reversal rule (its stream: ``seed``),
    in one call of the compiled whole-trial loop (evaluate's)."""
    from ..evaluation.trials import run_compiled
    from ..policies import Reversal

    policy = Reversal(P_REVERSE)
    q = policy.initial_state(state.num_envs, state.n_robots, seed=seed)
    sched = np.array([0, ticks], np.int64)
    run_compiled(policy, params, state, q, ticks, sched, sched, log_decisions=False)


def start_state(params: TunnelParams, num_tunnels: int, start_s: float, seed: int = 0) -> core.TunnelState:
    """``num_tunnels`` tunnels run for ``start_s`` s under the Reversal rule (mid-trial states)."""
    state = core.init_state(params, num_tunnels, seed)
    _run(params, state, int(round(start_s / params.dt)), seed)
    return state


def bench_core(params: TunnelParams, start: core.TunnelState, num_envs: int, window: int,
               seed: int = 0) -> dict[str, Any]:
    """Robot-ticks per second of the compiled core on ``num_envs`` tunnels for ``window`` ticks.

    The tunnels start from the rows of ``start``, repeated to fill the batch; each row gets
    its own stream (trial b of ``seed`` + 1).
    """
    state = start.rows(np.arange(num_envs) % start.num_envs)
    state.key[:] = keys_for(seed + 1, np.arange(num_envs))
    B, N = num_envs, params.n_robots
    t0 = time.perf_counter()
    _run(params, state, window, seed)
    elapsed = time.perf_counter() - t0
    return {"impl": "core", "num_envs": B, "n_robots": N, "ticks": window, "wall_s": elapsed,
            "ticks_per_s": window / elapsed, "robot_ticks_per_s": window * B * N / elapsed}


def _reversal_tick(tunnel: Any, key: int, draws: list[int]) -> None:
    """One tick of a reference tunnel under the Reversal rule in Python: the robots asked at a
    contact give up with probability :data:`P_REVERSE`, their ``draws``-th number of stream ``key``."""
    from ..model.stream import POLICY_USE, uniform_py

    actions = [_GO] * len(tunnel.robots)
    for i, robot in enumerate(tunnel.robots):
        if robot.decision == _CONTACT:
            actions[i] = _YIELD if uniform_py(key, draws[i], i, POLICY_USE) < P_REVERSE else _GO
            draws[i] += 1
    tunnel.tick(actions)


def bench_reference(params: TunnelParams, start: core.TunnelState, tunnels: int, window: int,
                    seed: int = 0) -> dict[str, Any]:
    """Robot-ticks per second of the plain-loop reference: ``tunnels`` rows of ``start``, one
    after the other, each for ``window`` ticks, under the same Reversal rule in Python."""
    from ..model.reference import ReferenceTunnel
    from ..model.stream import stream_key_py

    N = params.n_robots
    ticks = 0
    elapsed = 0.0
    for b in range(tunnels):
        tunnel = ReferenceTunnel.from_state(params, start, b % start.num_envs)
        key, draws = stream_key_py(seed, b), [0] * N
        t0 = time.perf_counter()
        for _ in range(window):
            _reversal_tick(tunnel, key, draws)
        elapsed += time.perf_counter() - t0
        ticks += window
    return {"impl": "reference", "num_envs": 1, "n_robots": N, "ticks": ticks, "wall_s": elapsed,
            "ticks_per_s": ticks / elapsed, "robot_ticks_per_s": ticks * N / elapsed}


EVENT_KINDS: tuple[str, ...] = ("contact starts or ends", "decision asked", "mode changes",
                                "head-on pair forms or parts", "attempt or turn ends", "dig restarts")
"""What makes a tick an event tick (:func:`bench_events`), in the order the page lists them."""
EVENT_TUNNELS, EVENT_TICKS = 16, 600
"""Reference tunnels (rows of the core's start states) and ticks each, counted by :func:`bench_events`."""


def _tick_events(before: tuple[Any, ...], robot: Any) -> set[str]:
    """The kinds of :data:`EVENT_KINDS` that one robot's tick holds: ``before`` is its
    (mode, partner, contact, stall > 0, timer) before the tick, ``robot`` the robot after it."""
    mode, partner, contact, stalled, timer = before
    kinds = set()
    if robot.contact != contact:
        kinds.add("contact starts or ends")
    if robot.decision != int(Decision.NONE):
        kinds.add("decision asked")
    if robot.mode != mode:
        kinds.add("mode changes")
    elif robot.mode == int(Mode.DIGGING) and robot.timer > timer:
        kinds.add("dig restarts")   # a failed grab draws a new dig
    if robot.partner != partner:
        kinds.add("head-on pair forms or parts")
    elif stalled and not robot.stall > 0.0:
        kinds.add("attempt or turn ends")
    return kinds


def bench_events(params: TunnelParams, start: core.TunnelState, tunnels: int = EVENT_TUNNELS,
                 window: int = EVENT_TICKS, seed: int = 0) -> dict[str, Any]:
    """How many ticks of the core rows' work hold an event, counted on the reference (tick by
    tick, the same work as :func:`bench_reference`): a tick in which some robot's contact flag
    flips, a decision is asked, its mode changes, a head-on pair forms or parts, an attempt or a
    turn ends, or a dig restarts after a failed grab. Between two such ticks nothing happens but
    timers, travel, wall contacts and time accounting, the ticks a gliding core does with their
    arithmetic only; an event tick it does in full. Returns ``event_fraction`` (event ticks per
    tick) and ``kinds`` (kind -> the fraction of ticks holding it)."""
    from ..model.reference import ReferenceTunnel
    from ..model.stream import stream_key_py

    ticks = event_ticks = 0
    counts = dict.fromkeys(EVENT_KINDS, 0)
    for b in range(tunnels):
        tunnel = ReferenceTunnel.from_state(params, start, b % start.num_envs)
        key, draws = stream_key_py(seed, b), [0] * params.n_robots
        for _ in range(window):
            before = [(r.mode, r.partner, r.contact, r.stall > 0.0, r.timer) for r in tunnel.robots]
            _reversal_tick(tunnel, key, draws)
            kinds = set().union(*(_tick_events(was, r) for was, r in zip(before, tunnel.robots, strict=True)))
            for kind in kinds:
                counts[kind] += 1
            event_ticks += bool(kinds)
            ticks += 1
    return {"impl": "events", "num_envs": tunnels, "n_robots": params.n_robots, "ticks": ticks,
            "event_ticks": event_ticks, "event_fraction": event_ticks / ticks,
            "kinds": {kind: counts[kind] / ticks for kind in EVENT_KINDS}}


def bench_evaluate(params: TunnelParams, trials: int, hours: float, threads: int | None,
                   policy: str = "adaptive") -> dict[str, Any]:
    """Wall seconds of :func:`evaluate` of ``policy`` (a controller's name, or ``"shipped"``: the
    shipped network policy, compiled) on ``trials`` trials of ``hours`` h."""
    from ..evaluation.evaluate import evaluate

    runs: Any = policy
    if policy == "shipped":
        from ..policies.catalog import SHIPPED_POLICY
        from ..policies.load import load_policy

        runs = load_policy(SHIPPED_POLICY)
    duration = min(hours * SECONDS_PER_HOUR, params.trial_duration)
    t0 = time.perf_counter()
    r = evaluate(runs, params, trials, seed=0, duration=duration, threads=threads)
    elapsed = time.perf_counter() - t0
    ticks = int(np.ceil(duration / params.dt - 1e-9))
    return {"impl": "evaluate", "policy": policy, "num_envs": trials, "n_robots": params.n_robots,
            "hours": duration / SECONDS_PER_HOUR, "ticks": ticks, "wall_s": elapsed,
            "robot_ticks_per_s": ticks * trials * params.n_robots / elapsed,
            "mass_g_mean": float(r.mass_g.mean())}


def bench_pettingzoo(params: TunnelParams, event_driven: bool, wall_s: float, warmup_s: float,
                     seed: int = 0) -> dict[str, Any]:
    """Env steps and robot-ticks per second of the PettingZoo ParallelEnv, random legal actions."""
    from ..envs.pettingzoo_env import parallel_env

    env = parallel_env(params=params, event_driven=event_driven)
    coin = np.random.default_rng(seed).integers(0, 2, 1 << 16).tolist()
    N = params.n_robots
    box = [env.reset(seed=seed)[0], 0]

    def step() -> int:
        if not env.agents:
            box[0] = env.reset()[0]
        obs, k = box[0], box[1]
        actions = {agent: coin[(k + i) & 0xFFFF] if o["action_mask"][_YIELD] else _GO
                   for i, (agent, o) in enumerate(obs.items())}
        obs, _, _, _, infos = env.step(actions)
        box[0], box[1] = obs, k + N
        return int(infos["robot_0"]["ticks"])

    steps, ticks, elapsed = _timed_loop(step, wall_s, warmup_s)
    return {"impl": "pettingzoo", "mode": "event_driven" if event_driven else "per_tick",
            "num_envs": 1, "n_robots": N, "ticks": ticks, "wall_s": elapsed, "env_steps": steps,
            "env_steps_per_s": steps / elapsed, "ticks_per_s": ticks / elapsed,
            "robot_ticks_per_s": ticks * N / elapsed}


def _mpe_module() -> tuple[Any, str] | None:
    """The newest ``simple_spread`` module of package ``mpe2`` and its name, or None."""
    import importlib

    for version in (3, 4, 5, 6):
        name = f"simple_spread_v{version}"
        try:
            return importlib.import_module(f"mpe2.{name}"), name
        except ImportError:
            continue
    return None


def bench_mpe(wall_s: float, warmup_s: float, seed: int = 0) -> dict[str, Any]:
    """Steps per second of MPE's ``simple_spread`` ParallelEnv with random actions (package mpe2)."""
    found = _mpe_module()
    if found is None:
        return {"impl": "mpe2", "missing": True,
                "note": "package mpe2 (with simple_spread) is not installed: pip install mpe2"}
    module, name = found
    env = module.parallel_env()
    env.reset(seed=seed)
    n_actions = int(env.action_space(env.agents[0]).n)
    moves = np.random.default_rng(seed).integers(0, n_actions, 1 << 16).tolist()
    box = [0]

    def step() -> int:
        if not env.agents:
            env.reset()
        k = box[0]
        env.step({agent: moves[(k + i) & 0xFFFF] for i, agent in enumerate(env.agents)})
        box[0] = k + 3
        return 1

    steps, _, elapsed = _timed_loop(step, wall_s, warmup_s)
    return {"impl": "mpe2", "env": name, "env_steps": steps, "wall_s": elapsed,
            "env_steps_per_s": steps / elapsed}


def first_use() -> None:
    """What a first session does: one small evaluation of a scripted controller (compiled whole
    trials) and of the Python loop, event-driven stepping of a batch, and a PettingZoo step."""
    from ..envs.pettingzoo_env import parallel_env
    from ..evaluation.evaluate import evaluate

    params = make_params(trial_duration=120.0)
    evaluate("adaptive", params, 2, seed=0)
    evaluate("reversal", params, 2, seed=0, compiled=False)
    state = core.init_state(params, 2 * core.PARALLEL_MIN)
    core.step_until_decision(params, state, np.zeros(state.mode.shape, np.int64))
    env = parallel_env(params=params)
    env.reset(seed=0)
    env.step({})


def compile_all() -> list[str]:
    """Compile, or load from numba's cache, every compiled function a session uses: the trial loop
    of each registered controller and of the shipped network policy, then :func:`first_use` (the
    Python loop, batched stepping, a PettingZoo step). Returns the parts' labels."""
    from ..evaluation.evaluate import evaluate
    from ..policies.catalog import SHIPPED_POLICY
    from ..policies.load import load_policy
    from ..policies.registry import POLICY_NAMES

    params = make_params(trial_duration=120.0)
    for policy in (*POLICY_NAMES, load_policy(SHIPPED_POLICY)):
        evaluate(policy, params, 2, seed=0)
    first_use()
    return [*POLICY_NAMES, "the shipped network policy", "stepping and the PettingZoo env"]


def _fresh_process(code: str, env: dict[str, str]) -> tuple[float, list[list[Any]]]:
    """Seconds printed by ``code`` run in a fresh interpreter with ``env``, and the compilations
    its compile notice reported on stderr, ``[name, s]`` each (whole seconds)."""
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return (float(out.stdout.strip().splitlines()[-1]),
            [[name, int(s)] for name, s in compile_notices(out.stderr)])


def bench_startup() -> dict[str, Any]:
    """Cold (empty NUMBA_CACHE_DIR) and warm first-use times and the import time, fresh processes;
    ``compiled``: what the cold run compiled, in order, with the seconds of each."""
    timed = ("import time; t = time.perf_counter(); {body}; print(time.perf_counter() - t)")
    use = timed.format(body="from tunnel_marl.perf.throughput import first_use; first_use()")
    with tempfile.TemporaryDirectory(prefix="tunnel-marl-numba-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        cold, compiled = _fresh_process(use, env)
        warm, _ = _fresh_process(use, env)
    imp, _ = _fresh_process(timed.format(body="import tunnel_marl"), dict(os.environ))
    return {"impl": "startup", "cold_s": cold, "warm_s": warm, "import_s": imp, "compiled": compiled}


def run_bench(quick: bool = False, wall_s: float | None = None, sizes: tuple[int, ...] = CORE_SIZES,
              params: TunnelParams | None = None, progress: Any = None, threads: int | None = None,
              startup: bool | None = None) -> list[dict[str, Any]]:
    """All measurements (module docstring), on ``threads`` threads (default: numba's setting).

    ``quick``: tiny sizes (a smoke test) and no start-up measurement unless ``startup``.
    ``params`` defaults to the model defaults with 3 robots. ``progress``, if given, is
    called with a short label before each measurement.
    """
    wall = (QUICK_WALL_S if quick else WALL_S) if wall_s is None else float(wall_s)
    if not wall > 0:
        raise ValueError(f"wall time per measurement must be > 0 s, got {wall_s!r}")
    threads = core.check_threads(threads)
    warmup = QUICK_WARMUP_S if quick else WARMUP_S
    params = params or make_params(n_robots=N_ROBOTS)
    if params.n_robots != N_ROBOTS:
        raise ValueError(f"the bench runs {N_ROBOTS} robots, got params with {params.n_robots}")
    note = progress or (lambda label: None)
    start_s, window, ref_window, rounds, ref_tunnels = (
        (QUICK_START_S, QUICK_WINDOW_TICKS, QUICK_REFERENCE_TICKS, 1, 2) if quick else
        (START_S, WINDOW_TICKS, REFERENCE_TICKS, ROUNDS, REFERENCE_TUNNELS))
    records: list[dict[str, Any]] = []
    with core.threads(threads):
        note(f"mid-trial start states (t = {start_s:g} s)")
        start = start_state(params, START_TUNNELS, start_s)
        best: dict[Any, dict[str, Any]] = {}

        def keep(key: Any, record: dict[str, Any]) -> None:
            if key not in best or record["robot_ticks_per_s"] > best[key]["robot_ticks_per_s"]:
                best[key] = record

        one_thread = numba.get_num_threads() > 1 and max(sizes) >= core.PARALLEL_MIN
        for k in range(rounds):
            for B in sizes:
                note(f"core B={B} (round {k + 1}/{rounds})")
                keep(("core", B), bench_core(params, start, int(B), window, seed=k))
            if one_thread:   # the same work on one thread: the speed per thread, and the threads' gain
                note(f"core B={max(sizes)} on one thread (round {k + 1}/{rounds})")
                with core.threads(1):
                    keep("core1", {**bench_core(params, start, int(max(sizes)), window, seed=k),
                                   "mode": "1 thread"})
            note(f"reference (round {k + 1}/{rounds})")
            keep("reference", bench_reference(params, start, ref_tunnels, ref_window, seed=k))
        records += [best[("core", int(B))] for B in sizes] + ([best["core1"]] if one_thread else [])
        records.append(best["reference"])
        note("event ticks of the core's work (reference)")
        event_work = (2, ref_window) if quick else (EVENT_TUNNELS, EVENT_TICKS)
        records.append(bench_events(params, start, *event_work))
        trials, hours = (QUICK_EVAL_TRIALS, QUICK_EVAL_HOURS) if quick else (EVAL_TRIALS, EVAL_HOURS)
        for k in range(rounds):   # the best run counts, as for the core
            note(f"evaluate adaptive, {trials} trials x {hours:g} h (run {k + 1}/{rounds})")
            keep("evaluate", bench_evaluate(params, trials, hours, threads))
        records.append(best["evaluate"])
        pair_trials, pair_hours = ((QUICK_EVAL_TRIALS, QUICK_EVAL_HOURS) if quick else
                                   (LEARNED_TRIALS, LEARNED_HOURS))
        pair: dict[str, dict[str, Any]] = {}
        for k in range(rounds):   # interleaved, the best round of each counts
            for name in ("adaptive", "shipped"):
                note(f"evaluate {name}, {pair_trials} trials x {pair_hours:g} h (round {k + 1}/{rounds})")
                rec = bench_evaluate(params, pair_trials, pair_hours, threads, policy=name)
                rec["pair"] = True
                if name not in pair or rec["wall_s"] < pair[name]["wall_s"]:
                    pair[name] = rec
        records += [pair["adaptive"], pair["shipped"]]
        for event_driven in (True, False):
            note(f"pettingzoo {'event_driven' if event_driven else 'per_tick'}")
            records.append(bench_pettingzoo(params, event_driven, wall, warmup))
        note("mpe2 simple_spread")
        records.append(bench_mpe(wall, warmup))
    if startup if startup is not None else not quick:
        note("start-up in fresh processes (cold: empty numba cache, compiles everything)")
        records.append(bench_startup())
    return records


def _find(records: list[dict[str, Any]], impl: str, **match: Any) -> dict[str, Any] | None:
    return next((r for r in records if r["impl"] == impl and all(r.get(k) == v for k, v in match.items())),
                None)


def core_reference_ratio(records: list[dict[str, Any]], num_envs: int = 1024) -> float | None:
    """robot-ticks/s of the core at ``num_envs`` over that of the reference (None if either is missing)."""
    c, r = _find(records, "core", num_envs=num_envs, mode=None), _find(records, "reference")
    return None if c is None or r is None else c["robot_ticks_per_s"] / r["robot_ticks_per_s"]


def check_targets(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per :data:`TARGETS` entry: ``name``, ``what``, ``value`` (None if not measured),
    ``op``, ``target``, ``met`` (None if not measured)."""
    c = _find(records, "core", num_envs=1024, mode=None)
    ev = next((r for r in records if r["impl"] == "evaluate" and not r.get("pair")), None)
    pa, ps = _find(records, "evaluate", pair=True, policy="adaptive"), _find(records, "evaluate", pair=True,
                                                                            policy="shipped")
    full_pair = pa is not None and ps is not None and pa["num_envs"] == LEARNED_TRIALS
    pz, mpe = _find(records, "pettingzoo", mode="event_driven"), _find(records, "mpe2")
    up = next((r for r in records if r["impl"] == "startup"), None)
    full_eval = ev is not None and ev["num_envs"] == EVAL_TRIALS and abs(ev["hours"] - EVAL_HOURS) < 1e-9
    values = {
        "core_robot_ticks_per_s": None if c is None else c["robot_ticks_per_s"],
        "core_over_reference": core_reference_ratio(records),
        "evaluate_s": ev["wall_s"] if full_eval else None,
        "pettingzoo_over_mpe2": (pz["env_steps_per_s"] / mpe["env_steps_per_s"]
                                 if pz is not None and mpe is not None and not mpe.get("missing") else None),
        "learned_over_adaptive": ps["wall_s"] / pa["wall_s"] if full_pair else None,
        "cold_s": None if up is None else up["cold_s"],
    }
    return judge_targets(TARGETS, values)


def judge_targets(targets: dict[str, tuple[str, float, str]],
                  values: dict[str, float | None]) -> list[dict[str, Any]]:
    """One row per entry of ``targets`` (name -> (``">="`` or ``"<="``, target, what)):
    ``name``, ``what``, ``value`` (``values[name]``, None if not measured), ``op``, ``target``,
    ``met`` (None if not measured)."""
    rows = []
    for name, (op, target, what) in targets.items():
        v = values[name]
        met = None if v is None else (v >= target if op == ">=" else v <= target)
        rows.append({"name": name, "what": what, "value": v, "op": op, "target": target, "met": met})
    return rows


def format_targets(rows: list[dict[str, Any]]) -> list[str]:
    """The lines that print the rows of :func:`judge_targets`, each with met or MISSED."""
    lines = ["targets:"]
    for t in rows:
        value = "not measured" if t["value"] is None else f"{t['value']:,.3g}"
        verdict = "-" if t["met"] is None else ("met" if t["met"] else "MISSED")
        lines.append(f"  {t['what']}: {value} (target {t['op']} {t['target']:,.3g}): {verdict}")
    return lines


def _event_lines(records: list[dict[str, Any]]) -> list[str]:
    """The lines of the ``events`` record: its fraction of event ticks by kind, and the time per
    tunnel-tick of the core at B = 1024 beside the time that the ratio target leaves it."""
    ev = _find(records, "events")
    if ev is None:
        return []
    kinds = ", ".join(f"{kind} {share:.0%}" for kind, share in ev["kinds"].items())
    lines = [f"ticks holding an event in the core's work (counted on the reference, {ev['ticks']:,} ticks): "
             f"{ev['event_fraction']:.0%} ({kinds}); a gliding core does these ticks in full"]
    c, r = _find(records, "core", num_envs=1024, mode=None), _find(records, "reference")
    if c is not None and r is not None:
        now = 1e9 * c["n_robots"] / c["robot_ticks_per_s"]
        goal = TARGETS["core_over_reference"][1]
        budget = 1e9 * r["n_robots"] / (goal * r["robot_ticks_per_s"])
        lines.append(f"  core at B = 1024: {now:.1f} ns per tunnel-tick (wall, all threads); "
                     f"{goal:,.0f}x the reference leaves {budget:.1f} ns")
    return lines


def format_table(records: list[dict[str, Any]]) -> str:
    """A plain-text table of the throughput records, the start-up times and the targets."""
    head = ("impl", "mode", "envs", "robots", "robot-ticks/s", "env steps/s", "ticks", "wall s")
    rows = [head]
    for r in records:
        if r["impl"] in ("startup", "events") or r.get("missing"):
            continue
        steps, rate = r.get("env_steps_per_s"), r.get("robot_ticks_per_s")
        rows.append((r["impl"], r.get("mode", r.get("env", r.get("policy", "-"))), str(r.get("num_envs", 1)),
                     str(r.get("n_robots", "-")), "-" if rate is None else f"{rate:,.0f}",
                     "-" if steps is None else f"{steps:,.0f}", str(r.get("ticks", "-")),
                     f"{r['wall_s']:.3f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = ["  ".join(c.rjust(w) if i >= 2 else c.ljust(w)
                       for i, (c, w) in enumerate(zip(row, widths, strict=True))) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    ratio = core_reference_ratio(records)
    if ratio is not None:
        lines.append(f"core (B=1024) / reference: {ratio:,.0f}x robot-ticks/s")
    lines += _event_lines(records)
    for r in records:
        if r.get("missing"):
            lines.append(f"{r['impl']}: not measured, {r['note']}")
    up = _find(records, "startup")
    if up is not None:
        lines.append(f"first use in a fresh process: cold {up['cold_s']:.1f} s (empty numba cache: "
                     f"compiles the kernels), warm {up['warm_s']:.2f} s (cached); "
                     f"import tunnel_marl {up['import_s']:.2f} s")
        if up.get("compiled"):   # the compile notice's lines, longest first
            big = [f"{name} {s}" for name, s in sorted(up["compiled"], key=lambda c: -c[1]) if s >= 1]
            small = len(up["compiled"]) - len(big)
            lines.append("  compiled in the cold run (s): " + ", ".join(big)
                         + (f"; {small} more under 1 s each" if small else ""))
    lines += format_targets(check_targets(records))
    return "\n".join(lines)
