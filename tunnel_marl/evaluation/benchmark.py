"""``tunnel-marl benchmark``: every scripted controller and the learned policies on held-out seeds.

Contract
--------
* Policies (:func:`tunnel_marl.policies.catalog.resolve_policies`): every controller of the
  registry (:data:`tunnel_marl.policies.POLICY_NAMES`, with its defaults), the headroom step's
  best grid point as ``best_unequal`` (:mod:`tunnel_marl.evaluation.headroom`), the shipped
  learned policy as ``"shipped"`` (when the file exists and the ``train`` extra is installed;
  otherwise a note is printed and the run goes on; ``shipped=False`` skips it) and each
  ``--model`` (an SB3 zip or an RLlib checkpoint directory) as ``"learned:<stem>"``. Model files
  load without unpickling anything unless ``trust_models`` (``--trust-model``). A ``--model``
  that is missing or cannot be loaded, or a shipped file that exists but cannot be loaded, is
  a ``ValueError`` raised before any evaluation starts.
* Evaluation: :func:`tunnel_marl.evaluation.evaluate.evaluate` with the same ``seed`` for every
  policy and setting (common random numbers: every policy meets the same tunnels'
  random streams), on the config's ``backend`` (this process, or Ray: the same numbers). The
  default seed 1000 is held out: SB3 training runs use seeds 0-99, ES training trials seeds
  of 10,000 and more. The settings are
  :func:`tunnel_marl.evaluation.benchmark_config.settings`; ``best_unequal`` is evaluated only
  in those with ``robots`` robots (its ``probs`` has one entry per robot): it has no record in
  the others, nor has a learned policy with separate networks for another robot count.
* Records (one per policy x setting): the means and 95% CIs of
  :meth:`EvalResult.summary` (per-robot measures averaged over a trial's robots first),
  and ``ratio_to_adaptive`` = mass mean / Adaptive's mass mean in the same setting and
  robot count (None if Adaptive dug nothing). Keys: :data:`RECORD_KEYS`. The payload lists
  every policy with its ``source``: ``"shipped"``, or a model's path relative to the repository
  (or the current directory), never an absolute path.
* Main setting only: ``mass_vs_time`` (mean mass and 95% CI at each record time) for
  every policy, and ``behaviour`` (:func:`behaviour_payload`): for each learned policy and
  Adaptive, from the decision log (``evaluate(..., log_decisions=True)``), the fraction of
  contact decisions that gave up and of entry decisions that rested per bin of 1 BL
  ``[L, L + 1)`` of the deciding robot's length estimate L' (its observation
  ``length_measurement``), and of entry decisions that rested per bin of the true tunnel
  length (only bins with at least ``min_bin_decisions`` decisions); for those policies and
  ``best_unequal``, the Gini of the trips over the robots in each hour of the trial, mean and
  95% CI over trials.
* Output, after every evaluation has finished (``out`` is checked by
  :func:`tunnel_marl.util.outputs.check_out_dir` before any):
  :func:`tunnel_marl.evaluation.benchmark_report.write_outputs` writes ``benchmark.md``,
  ``mass_vs_time.png``, ``learned_behaviour.png`` (all from the JSON payload only) and
  ``benchmark.json`` into a staging directory that replaces ``out`` as one step
  (:class:`tunnel_marl.util.outputs.replace_dir`). An interrupted run therefore leaves the
  previous outputs whole, and files the user put in ``out`` stay.
* Speed: while evaluating, torch (when a learned policy loaded it) runs on one thread
  (restored afterwards): the batches are small, and torch's intra-op threads cost more than
  they gain on them (docs/history.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._version import provenance
from ..model.spaces import Action, Decision
from ..policies.catalog import BenchPolicy, resolve_policies
from ..util.outputs import check_out_dir, finite_or_none, replace_dir
from ..util.units import SECONDS_PER_HOUR
from .benchmark_config import GROWING, HEADROOM_POLICY, BenchmarkConfig, Setting, settings
from .benchmark_report import write_outputs
from .evaluate import EvalResult, evaluate
from .headroom import best_unequal, run_headroom
from .metrics import mean_ci95

__all__ = [
    "BEHAVIOUR_CURVES", "RECORD_KEYS", "RECORD_MEASURES", "add_ratios", "behaviour_curves",
    "behaviour_payload", "benchmark", "gini_series", "make_record", "mass_series", "run_benchmark",
    "torch_single_thread", "yield_curve",
]

RECORD_MEASURES: tuple[str, ...] = ("mass_g", "fraction_contact", "gini_trips", "trips_per_robot",
                                    "tunnel_length_bl", "fraction_outside", "rests_per_robot",
                                    "give_ups_per_trial")
"""The measures (:data:`tunnel_marl.evaluation.evaluate.MEASURES`) of every record: ``<key>_mean`` and
``<key>_ci95``."""
RECORD_KEYS: tuple[str, ...] = (
    "policy", "kind", "setting", "main", "robots", "fixed_length_bl", "trials", "duration_s", "seed",
    *(f"{k}_{s}" for k in RECORD_MEASURES for s in ("mean", "ci95")), "ratio_to_adaptive", "wall_time_s",
)
"""Keys of every record of ``benchmark.json``."""
BEHAVIOUR_CURVES: dict[str, tuple[Decision, str]] = {
    "give_up_vs_estimate": (Decision.CONTACT, "length_measurement"),   # panel (a)
    "rest_vs_estimate": (Decision.ENTER, "length_measurement"),        # panel (b), solid
    "rest_vs_length": (Decision.ENTER, "length"),                      # panel (b), dashed
}
"""The decision curves of ``behaviour``: the decision kind and the length (a field of the decision
log, :data:`tunnel_marl.evaluation.trials.DECISION_LOG_FIELDS`) they are binned by."""


# ---------------------------------------------------------------------------
# records and derived data (pure functions of evaluation results)
# ---------------------------------------------------------------------------
def make_record(bp: BenchPolicy, setting: Setting, result: EvalResult,
                wall_time_s: float = 0.0) -> dict[str, Any]:
    """One record: means and 95% CIs from :meth:`EvalResult.summary` (ratio filled by :func:`add_ratios`)."""
    s = result.summary()
    rec: dict[str, Any] = {
        "policy": bp.label, "kind": bp.kind, "setting": setting.name, "main": setting.main,
        "robots": result.n_robots, "fixed_length_bl": setting.fixed_length, "trials": result.num_trials,
        "duration_s": float(result.duration), "seed": int(result.seed),
    }
    for key in RECORD_MEASURES:
        rec[f"{key}_mean"] = s[key]["mean"]
        rec[f"{key}_ci95"] = s[key]["ci95"]
    rec["ratio_to_adaptive"] = None
    rec["wall_time_s"] = float(wall_time_s)
    return rec


def add_ratios(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Set ``ratio_to_adaptive`` of every record from Adaptive's record of the same setting and robots."""
    ref = {(r["setting"], r["robots"]): r["mass_g_mean"] for r in records if r["policy"] == "adaptive"}
    for r in records:
        base = ref.get((r["setting"], r["robots"]))
        ok = base is not None and r["mass_g_mean"] is not None and base > 0
        r["ratio_to_adaptive"] = float(r["mass_g_mean"] / base) if ok else None
    return records


def mass_series(result: EvalResult) -> dict[str, list[float | None]]:
    """Mean mass and 95% CI half-width over trials at every record time."""
    stats = [mean_ci95(result.mass[:, j]) for j in range(result.times.size)]
    return {"times_s": result.times.tolist(), "mean_g": [finite_or_none(m) for m, _ in stats],
            "ci95_g": [finite_or_none(h) for _, h in stats]}


def yield_curve(decisions: dict[str, np.ndarray], kind: Decision, by: str, min_count: int,
                bin_width: float = 1.0) -> dict[str, list]:
    """The fraction of YIELD actions among the ``kind`` decisions per bin ``[L, L + bin_width)`` of the
    log's length field ``by`` (``"length"``: true length; ``"length_measurement"``: the robot's L').

    Only bins with at least ``min_count`` decisions are kept.
    """
    sel = decisions["kind"] == kind
    bins = np.floor(decisions[by][sel] / bin_width + 1e-9).astype(np.int64)
    yields = decisions["action"][sel] == Action.YIELD
    lengths, counts, p = [], [], []
    for b in np.unique(bins):
        in_bin = bins == b
        n = int(in_bin.sum())
        if n >= min_count:
            lengths.append(float(b * bin_width))
            counts.append(n)
            p.append(float(yields[in_bin].mean()))
    return {"length_bl": lengths, "decisions": counts, "p_yield": p}


SHORT_BL, LONG_BL = (1.0, 4.0), 8.0
"""The length estimates of :func:`give_up_by_estimate`: short L' in [1, 4) BL, long L' >= 8 BL."""


def give_up_by_estimate(decisions: dict[str, np.ndarray]) -> dict[str, Any]:
    """P(give up) at the contact decisions with a short and with a long length estimate L'
    (:data:`SHORT_BL`, :data:`LONG_BL`; None where there is none), their counts and the drop
    ``p_short - p_long``: whether a policy uses its length estimate."""
    contact = decisions["kind"] == Decision.CONTACT
    est, gave_up = decisions["length_measurement"], decisions["action"] == Action.YIELD
    out: dict[str, Any] = {"short_bl": list(SHORT_BL), "long_bl": LONG_BL}
    for name, sel in (("short", contact & (est >= SHORT_BL[0]) & (est < SHORT_BL[1])),
                      ("long", contact & (est >= LONG_BL))):
        n = int(sel.sum())
        out[f"n_{name}"] = n
        out[f"p_{name}"] = float(gave_up[sel].mean()) if n else None
    ok = out["p_short"] is not None and out["p_long"] is not None
    out["drop"] = out["p_short"] - out["p_long"] if ok else None
    return out


def behaviour_curves(decisions: dict[str, np.ndarray], min_count: int,
                     bin_width: float = 1.0) -> dict[str, dict[str, list]]:
    """Every curve of :data:`BEHAVIOUR_CURVES` (:func:`yield_curve`) of one decision log, and its
    :func:`give_up_by_estimate` as ``give_up_short_long``."""
    return {**{name: yield_curve(decisions, kind, by, min_count, bin_width)
               for name, (kind, by) in BEHAVIOUR_CURVES.items()},
            "give_up_short_long": give_up_by_estimate(decisions)}


def gini_series(result: EvalResult) -> dict[str, list[float | None]]:
    """The Gini of the trips over the robots in each hour of the trial (the last one may be partial):
    mean and 95% CI half-width over trials."""
    stats = [mean_ci95(result.gini_trips_per_hour[:, h]) for h in range(result.gini_trips_per_hour.shape[1])]
    edges = result.hour_edges / SECONDS_PER_HOUR
    return {"hour_start_h": edges[:-1].tolist(), "hour_end_h": edges[1:].tolist(),
            "mean": [finite_or_none(m) for m, _ in stats], "ci95": [finite_or_none(h) for _, h in stats]}


def behaviour_payload(cfg: BenchmarkConfig, curves: dict[str, dict[str, dict[str, list]]],
                      gini: dict[str, dict[str, list]]) -> dict[str, Any]:
    """``behaviour`` of the payload: the curves of each logged policy grouped by curve
    (:data:`BEHAVIOUR_CURVES`), and ``gini_per_hour`` of each policy of the Gini panel."""
    return {"setting": GROWING, "robots": cfg.robots, "trials": cfg.trials, "bin_width_bl": 1.0,
            "min_bin_decisions": cfg.min_bin_decisions,
            **{name: {label: c[name] for label, c in curves.items()} for name in BEHAVIOUR_CURVES},
            "give_up_short_long": {label: c["give_up_short_long"] for label, c in curves.items()},
            "gini_per_hour": gini}



# ---------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------
@contextlib.contextmanager
def torch_single_thread() -> Iterator[None]:
    """torch on one intra-op thread for the duration (only if torch is already imported)."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _with_best(policies: list[BenchPolicy], best: BenchPolicy) -> list[BenchPolicy]:
    """``best`` after the scripted controllers, before the learned policies."""
    i = max((k + 1 for k, b in enumerate(policies) if not b.learned), default=0)
    return [*policies[:i], best, *policies[i:]]


def _jobs(cfg: BenchmarkConfig, policies: list[BenchPolicy]) -> list[tuple[Setting, BenchPolicy]]:
    """Every (setting, policy) to evaluate: each policy in each setting of a robot count it applies to."""
    return [(s, bp) for s in settings(cfg) for bp in policies if bp.robots in (None, s.robots)]


def run_benchmark(cfg: BenchmarkConfig, policies: list[BenchPolicy], progress: bool = True) -> dict[str, Any]:
    """The headroom search (unless ``cfg.headroom`` is False), then every policy in every setting it
    applies to; returns the JSON payload (records, series, behaviour, headroom)."""
    if not any(b.label == "adaptive" for b in policies):
        raise ValueError("the benchmark needs the adaptive policy (ratios are relative to it)")
    start = time.perf_counter()
    duration = cfg.duration
    ticks = math.ceil(duration / cfg.params().dt - 1e-9)
    total = sum(s.trials * s.robots * ticks for s, _ in _jobs(cfg, policies))
    if cfg.headroom:   # the search (the grid and Adaptive), then best_unequal where it applies
        total += (cfg.headroom_size + 1) * cfg.headroom_trials * cfg.robots * ticks
        total += sum(s.trials * s.robots * ticks for s in settings(cfg) if s.robots == cfg.robots)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc="benchmark", unit="robot-tick", unit_scale=True)

    def tick(n: int, what: str) -> None:
        if bar is not None:
            bar.set_postfix_str(what, refresh=False)
            bar.update(n)

    records, series, curves, gini = [], {}, {}, {}
    headroom = None
    try:
        with torch_single_thread():
            if cfg.headroom:
                headroom = run_headroom(cfg, tick)
                policies = _with_best(policies, best_unequal(headroom))
            for setting, bp in _jobs(cfg, policies):
                log = setting.main and (bp.learned or bp.label == "adaptive")
                t0 = time.perf_counter()
                result = evaluate(bp.policy, cfg.params(setting.robots, setting.fixed_length),
                                  num_trials=setting.trials, seed=cfg.seed, duration=duration,
                                  record_every=cfg.record_every, log_decisions=log, backend=cfg.backend)
                records.append(make_record(bp, setting, result, time.perf_counter() - t0))
                if setting.main:
                    series[bp.label] = mass_series(result)
                    if log or bp.label == HEADROOM_POLICY:
                        gini[bp.label] = gini_series(result)
                if log:
                    assert result.decisions is not None
                    curves[bp.label] = behaviour_curves(result.decisions, cfg.min_bin_decisions)
                tick(setting.trials * setting.robots * ticks, f"{bp.label}, {setting.label}")
    finally:
        if bar is not None:
            bar.close()
    return {
        **provenance(),
        "config": cfg.to_dict(),
        "policies": [{"policy": b.label, "kind": b.kind, "repr": repr(b.policy), "source": b.source,
                      "robots": b.robots} for b in policies],
        "settings": [dataclasses.asdict(s) | {"label": s.label} for s in settings(cfg)],
        "records": add_ratios(records),
        "mass_vs_time": series,
        "behaviour": behaviour_payload(cfg, curves, gini),
        "headroom": headroom,
        "wall_time_s": time.perf_counter() - start,
    }


def benchmark(out: str | Path, cfg: BenchmarkConfig, models: Sequence[str | Path] = (), shipped: bool = True,
              progress: bool = True, note: Callable[[str], None] = print,
              command: list[str] | None = None, trust_models: bool = False) -> dict[str, Any]:
    """Resolve the policies (errors first), evaluate everything, write the outputs; returns the payload."""
    out = check_out_dir(out, kind="benchmark")
    policies = resolve_policies(models, shipped=shipped, note=note, trust_models=trust_models)
    payload = run_benchmark(cfg, policies, progress=progress)
    payload["command"] = command
    if not any(b.learned for b in policies):
        payload["notes"] = ["no learned policy was evaluated (no shipped policy, no --model)"]
    with replace_dir(out, "benchmark") as tx:   # the new outputs replace the old ones as one step
        write_outputs(tx.path, payload)
    return payload

