"""Calibrate the model's free parameters against the paper's findings (MODEL.md table).

Each candidate is a full parameter set (speeds, maneuver and jam times, dig time and grab
failure, load per trip, home maneuvers, eta and xi of the Adaptive rule, ...), drawn by
Optuna's TPE sampler inside ranges kept physically plausible for a small wheeled robot
(below). It is scored on ``trials`` simulated 3 h trials of each of Active, Reversal and
Adaptive on a growing tunnel (the batched core runs them at once), by how far findings
1-6 of MODEL.md are from the paper, plus a short probe of finding 7 (does giving up pay on a
fixed 2 BL tunnel and not on an 8 BL one): a loss per finding, 0 when it holds. The score of
every finding is written for every candidate, so a miss is visible, not averaged away.

Output: ``OUT/calibration.json`` (the config, the ranges, every candidate with its
parameters and per-finding losses, the best candidate), rewritten atomically after each
candidate so an interrupted run loses nothing.

    python experiments/calibrate.py --candidates 80 --out runs/calibration
    python experiments/calibrate.py --start-from runs/calibration/calibration.json --out runs/refined
    python experiments/calibrate.py --focus 1 7 --one-decision-per-contact --out runs/focus
    python experiments/calibrate.py validate runs/calibration/calibration.json --top 5
    python experiments/calibrate.py rescale base.json --scale 1 1.5 2 --load 16 24 32

``validate`` re-scores the best candidates of finished searches on a seed no search used,
with more trials and with every finding measured as the report measures it. ``rescale`` measures a chosen
candidate run faster and with larger loads (how far the tunnel grows in 3 h).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tunnel_marl.evaluate import EvalResult
from tunnel_marl.experiments import common
from tunnel_marl.params import TunnelParams, make_params
from tunnel_marl.policies import Adaptive

# (low, high, log scale) of each searched model parameter; the paper's fixed values
# (L0 = 1 BL, 300 g per BL, T_r = 60 s, 3 robots, 3 h, alpha = 0.6, gamma = 0.9) are not searched.
MODEL_RANGES: dict[str, tuple[float, float, bool]] = {
    "speed": (0.05, 0.3, False),          # BL/s, in and out: 1-6 cm/s for a 15-20 cm robot
    "dig_time": (5.0, 60.0, True),        # s per grab attempt
    "grab_success": (0.3, 1.0, False),
    "load_mean": (5.0, 40.0, False),      # g per successful trip
    "exit_face_time": (3.0, 30.0, True),  # s
    "dump_time": (5.0, 60.0, True),       # s
    "exit_home_time": (5.0, 90.0, True),  # s
    "turn_time": (2.0, 15.0, True),       # s
    "contact_time": (2.0, 30.0, True),    # s per head-on maneuver attempt
    "pass_success": (0.1, 0.9, False),
    "jam_exponent": (1.0, 4.0, False),    # MODEL.md: jam resolution grows steeply with size (3-robot >= 2x)
    "follow_gap": (0.0, 0.5, False),      # BL
    "drop_prob": (0.0, 0.5, False),       # pellets lost per head-on maneuver attempt of a loaded robot
    "speed_spread": (0.0, 0.3, False),    # hardware spread of the robots' speeds
}
POLICY_RANGES: dict[str, tuple[float, float, bool]] = {
    "eta": (0.05, 1.0, False),
    "xi": (0.005, 0.2, True),
}
PROTOCOLS = ("active", "reversal", "adaptive")
SWEEP_LENGTHS = (2.0, 8.0)
"""Fixed tunnel lengths (BL) of the short probe of finding 7: does giving up pay at 2 BL, not at 8?"""
SWEEP_P_REVERSE = (0.0, 0.8)
SWEEP_HOURS = 1.0


def in_range(name: str, value: float) -> float:
    """``value`` clipped to the searched range of parameter ``name``."""
    lo, hi, _ = {**MODEL_RANGES, **POLICY_RANGES}[name]
    return float(min(max(float(value), lo), hi))


def run_protocols(params: TunnelParams, trials: int, seed: int,
                  adaptive: dict[str, float] | None) -> dict[str, EvalResult]:
    """Active, Reversal and Adaptive (``adaptive``: its kwargs), scored as every step scores them."""
    return common.evaluate_protocols(params, trials, seed, PROTOCOLS, adaptive_kwargs=adaptive,
                                     record_every=300.0, progress=False)


@dataclass
class Config:
    """Calibration run settings."""

    candidates: int = 80
    """Number of parameter sets Optuna evaluates."""
    trials: int = 48
    """Simulated trials per protocol per candidate."""
    hours: float = 3.0
    """Trial length, hours (the paper's 3 h)."""
    seed: int = 0
    """Seed of the sampler and of the simulations (every candidate sees the same seeds)."""
    timeout_s: float | None = None
    """Stop after this many seconds even if not all candidates ran."""
    out: str = "runs/calibration"
    """Output directory."""
    progress: bool = True
    """Show a progress bar."""
    start_from: tuple[str, ...] = ()
    """calibration.json files of earlier searches: their ``start_top`` best candidates are
    evaluated first (instead of the current defaults), so the search refines them."""
    start_top: int = 8
    """How many of the earlier searches' best candidates to start from."""
    focus: tuple[int, ...] = ()
    """Findings (1-7) whose losses make the score; empty: all of them. Every loss is still
    written, so a focused search shows what the others pay."""
    one_decision_per_contact: bool = False
    """The model option of that name, fixed for every candidate (it is not searched)."""

    @classmethod
    def quick(cls, out: str = "runs/calibration-quick") -> Config:
        """A smoke-test configuration (seconds)."""
        return cls(candidates=2, trials=3, hours=0.5, out=out, progress=False)


def split(values: dict[str, float]) -> tuple[dict[str, float], dict[str, float]]:
    """Candidate values -> (TunnelParams overrides, Adaptive kwargs)."""
    model = {k: v for k, v in values.items() if k in MODEL_RANGES}
    speed = model.pop("speed", None)
    if speed is not None:
        model["speed_in"] = model["speed_out"] = speed
    policy = {k: v for k, v in values.items() if k in POLICY_RANGES}
    return model, policy


def finding_losses(results: dict[str, EvalResult]) -> tuple[dict[str, float], dict[str, float]]:
    """Per-finding losses (0 when the finding holds at the stated tolerance) and the measured values."""
    from tunnel_marl.experiments import findings as F

    m = {p: float(results[p].mass_g.mean()) for p in PROTOCOLS}
    early_hours = min(F.EARLY_HOURS, results["active"].times[-1] / 3600.0)
    k = {p: int(np.argmin(np.abs(results[p].times - early_hours * 3600.0))) for p in PROTOCOLS}
    early = np.array([results[p].mass[:, k[p]].mean() for p in PROTOCOLS])
    out = {p: float(results[p].fraction_outside.mean()) for p in PROTOCOLS}
    contact = {p: float(results[p].fraction_contact.mean()) for p in PROTOCOLS}
    g_rev = float(results["reversal"].gini_trips.mean())
    g_ada = float(results["adaptive"].gini_trips_per_hour[:, -1].mean())
    length = float(results["adaptive"].tunnel_length_bl.mean())
    relu = lambda x: max(float(x), 0.0)  # noqa: E731
    d1 = m["reversal"] / max(m["active"], 1e-9) - 1.0
    d2 = m["adaptive"] / max(m["reversal"], 1e-9) - 1.0
    def off(value: float, target: float, tol: float) -> float:
        """Distance outside target +/- tol/2, in units of tol."""
        return relu(abs(value - target) - tol / 2) / tol

    spread_early = (early.max() - early.min()) / max(early.mean(), 1e-9)
    losses = {
        "1_ordering": relu(0.05 - d1) / 0.05 + relu(0.05 - d2) / 0.05,
        "2_early_alike": relu(spread_early - F.EARLY_SPREAD) / 0.1,
        "3_adaptive_length": relu(F.LENGTH_TARGET - length) / 2.0,
        "4_outside": (off(out["active"], F.OUTSIDE_TARGET, F.OUTSIDE_TOL)
                      + off(out["reversal"], F.OUTSIDE_TARGET, F.OUTSIDE_TOL)
                      + relu(max(out["active"], out["reversal"]) + 0.02 - out["adaptive"]) / 0.05),
        "5_contact": (relu(F.CONTACT_MIN - contact["active"]) / 0.05
                      + relu(F.CONTACT_MIN - contact["reversal"]) / 0.05
                      + off(contact["adaptive"], F.ADAPTIVE_CONTACT_TARGET, F.ADAPTIVE_CONTACT_TOL)),
        "6_gini": (off(g_rev, F.GINI_REVERSAL_TARGET, F.GINI_REVERSAL_TOL)
                   + off(g_ada, F.GINI_ADAPTIVE_TARGET, F.GINI_ADAPTIVE_TOL)),
    }
    measured = {f"mass_{p}_g": m[p] for p in PROTOCOLS}
    measured.update({f"outside_{p}": out[p] for p in PROTOCOLS})
    measured.update({f"contact_{p}": contact[p] for p in PROTOCOLS})
    measured.update(adaptive_length_bl=length, gini_reversal=g_rev, gini_adaptive_last_hour=g_ada)
    return losses, measured


WEIGHTS = {"1_ordering": 2.0, "2_early_alike": 1.0, "3_adaptive_length": 1.0, "4_outside": 1.0,
           "5_contact": 1.0, "6_gini": 1.0, "7_sweep_probe": 1.0}
"""Finding 1 (the ranking) is the paper's headline result and counts double."""


def sweep_probe(params: TunnelParams, trials: int, seed: int, hours: float = SWEEP_HOURS) -> dict[str, float]:
    """Finding 7 in brief: excavation rate (g/h) of Reversal, P_r 0 and 0.8, on fixed 2 and 8 BL tunnels."""
    from tunnel_marl.evaluate import evaluate
    from tunnel_marl.policies import make_policy

    rate = {}
    for length in SWEEP_LENGTHS:
        q = params.replace(fixed_length=length, trial_duration=hours * 3600.0)
        for pr in SWEEP_P_REVERSE:
            r = evaluate(make_policy("reversal", p_reverse=pr), q, num_trials=trials, seed=seed,
                         record_every=hours * 3600.0)
            rate[f"rate_{length:g}bl_pr{pr:g}"] = float(r.mass_g.mean()) / hours
    return rate


def sweep_loss(rate: dict[str, float]) -> float:
    """0 when giving up (P_r 0.8 against 0) gains >= 3% on the short tunnel and loses >= 3% on the long."""
    (short, long_), (lo, hi) = SWEEP_LENGTHS, SWEEP_P_REVERSE
    gain_short = rate[f"rate_{short:g}bl_pr{hi:g}"] / max(rate[f"rate_{short:g}bl_pr{lo:g}"], 1e-9) - 1.0
    gain_long = rate[f"rate_{long_:g}bl_pr{hi:g}"] / max(rate[f"rate_{long_:g}bl_pr{lo:g}"], 1e-9) - 1.0
    return max(0.03 - gain_short, 0.0) / 0.05 + max(gain_long + 0.03, 0.0) / 0.05


def score(losses: dict[str, float], focus: tuple[int, ...] = ()) -> float:
    """Weighted sum of squared losses, over the findings in ``focus`` (all when empty)."""
    return float(sum(WEIGHTS[k] * v * v for k, v in losses.items()
                     if not focus or int(k.split("_")[0]) in focus))


def main(cfg: Config) -> dict[str, Any]:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    duration = cfg.hours * 3600.0
    records: list[dict[str, Any]] = []
    report: dict[str, Any] = {"config": asdict(cfg), "model_ranges": MODEL_RANGES,
                              "policy_ranges": POLICY_RANGES, "weights": WEIGHTS, "candidates": records,
                              "best": None}
    started = time.time()

    def objective(trial: optuna.Trial) -> float:
        values = {name: trial.suggest_float(name, lo, hi, log=log)
                  for name, (lo, hi, log) in {**MODEL_RANGES, **POLICY_RANGES}.items()}
        model, policy = split(values)
        params = make_params(trial_duration=duration, one_decision_per_contact=cfg.one_decision_per_contact,
                             **model)
        results = run_protocols(params, cfg.trials, cfg.seed, policy)
        losses, measured = finding_losses(results)
        rate = sweep_probe(params, max(cfg.trials // 2, 2), cfg.seed, min(SWEEP_HOURS, cfg.hours))
        losses["7_sweep_probe"] = sweep_loss(rate)
        measured.update(rate)
        s = score(losses, cfg.focus)
        if cfg.one_decision_per_contact:
            model = {**model, "one_decision_per_contact": True}
        records.append({"number": trial.number, "score": s, "losses": losses, "measured": measured,
                        "model": model, "adaptive": policy})
        best = min(records, key=lambda r: r["score"])
        report["best"] = best
        report["elapsed_s"] = time.time() - started
        common.write_json_atomic(out / "calibration.json", report)
        return s

    sampler = optuna.samplers.TPESampler(seed=cfg.seed, n_startup_trials=min(16, cfg.candidates))
    study = optuna.create_study(direction="minimize", sampler=sampler)

    def enqueue(values: dict[str, float]) -> None:
        study.enqueue_trial({k: in_range(k, v) for k, v in values.items()})

    if cfg.start_from:
        # refine earlier searches: their best candidates first
        for cand in finalists(list(cfg.start_from), cfg.start_top):
            values = {k: v for k, v in cand["model"].items() if k in MODEL_RANGES}
            values["speed"] = cand["model"]["speed_in"]
            values.update({k: v for k, v in cand["adaptive"].items() if k in POLICY_RANGES})
            enqueue(values)
    elif cfg.candidates > 2:
        # start from the current defaults, so the search can only improve on them
        defaults = TunnelParams()
        start = {name: getattr(defaults, name) for name in MODEL_RANGES if name != "speed"}
        start["speed"] = defaults.speed_in
        adaptive = Adaptive()
        start.update(eta=adaptive.eta, xi=adaptive.xi)
        enqueue(start)
    study.optimize(objective, n_trials=cfg.candidates, timeout=cfg.timeout_s,
                   show_progress_bar=cfg.progress)
    best = report["best"]
    if cfg.progress and best is not None:
        print(f"best score {best['score']:.3f}")
        for k, v in best["losses"].items():
            print(f"  finding {k:20s} loss {v:.3f}")
        for k, v in {**best["model"], **best["adaptive"]}.items():
            print(f"  {k:16s} {v:.4g}")
    return report


def finalists(paths: list[str], top: int) -> list[dict[str, Any]]:
    """The ``top`` best-scored candidates over the calibration.json files at ``paths``."""
    pool = []
    for path in paths:
        try:
            saved = json.loads(Path(path).read_text(encoding="utf-8"))
            pool += [dict(c, source=str(path)) for c in saved["candidates"]]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path} is not a readable calibration.json "
                             f"({type(exc).__name__}: {exc})") from None
    if not pool:
        raise ValueError(f"no candidates in {', '.join(map(str, paths))}")
    return sorted(pool, key=lambda c: c["score"])[:top]


def validate(paths: list[str], top: int = 5, trials: int = 100, seed: int = 100,
             out: str = "runs/calibration-validation", progress: bool = True, hours: float = 3.0,
             sweep_trials: int = 16, sweep_hours: float = 1.0) -> dict[str, Any]:
    """Re-score the best candidates of finished searches on fresh seeds, with every finding.

    Each finalist is evaluated on ``trials`` trials of ``hours`` per protocol (seed ``seed``,
    which no search used) and on the Fig. 3A sweep of 1-20 BL (``sweep_trials`` trials of
    ``sweep_hours`` per cell), and findings 1-7 are measured as the report measures them
    (``experiments/findings.py``). Writes ``OUT/validation.json`` atomically after each finalist.
    """
    from tunnel_marl.experiments import fig3a_reversal_sweep as fig3a
    from tunnel_marl.experiments import findings as F

    chosen = finalists(paths, top)
    outdir = Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"sources": [str(p) for p in paths], "trials": trials, "hours": hours,
                              "seed": seed, "sweep_trials": sweep_trials, "sweep_hours": sweep_hours,
                              "finalists": []}
    for cand in chosen:
        params = make_params(trial_duration=hours * 3600.0, **cand["model"])
        results = run_protocols(params, trials, seed, cand["adaptive"])
        measured = F.protocol_findings(results)
        sweep = fig3a.Config(trials=sweep_trials, hours=sweep_hours, seed=seed, progress=False,
                             params=dict(cand["model"]))
        measured.append(F.finding_7(*fig3a.run_sweep(sweep)))
        entry = {"number": cand["number"], "source": cand["source"], "search_score": cand["score"],
                 "model": cand["model"], "adaptive": cand["adaptive"],
                 "holds": sum(m.holds for m in measured), "findings": F.as_dicts(measured)}
        report["finalists"].append(entry)
        common.write_json_atomic(outdir / "validation.json", report)
        if progress:
            marks = " ".join(f"{m.finding.id}{'+' if m.holds else '-'}" for m in measured)
            print(f"candidate {cand['number']} of {cand['source']}: {entry['holds']} hold ({marks})")
    return report


TIME_FIELDS = ("dig_time", "exit_face_time", "dump_time", "exit_home_time", "turn_time", "contact_time")
"""The durations a time scale divides (the rest time T_r = 60 s and the 3 h trial are the paper's)."""


def rescaled(model: dict[str, float], scale: float, load: float) -> dict[str, float]:
    """``model`` run ``scale`` times faster, ``load`` grams per trip.

    Speeds are multiplied and the durations of ``TIME_FIELDS`` divided by ``scale``, each
    kept inside its searched range (``MODEL_RANGES``): no maneuver becomes shorter, and no
    robot faster, than the range a small wheeled robot allows.
    """
    out = dict(model)
    for name in TIME_FIELDS:
        out[name] = in_range(name, float(model[name]) / scale)
    for name in ("speed_in", "speed_out"):
        out[name] = in_range("speed", float(model[name]) * scale)
    lo, hi, _ = MODEL_RANGES["load_mean"]
    if not lo <= load <= hi:
        raise ValueError(f"load {load:g} g is outside the searched range {lo:g}-{hi:g} g")
    out["load_mean"] = float(load)
    return out


def _rescale_cell(args: tuple[dict[str, float], dict[str, float], float, float, int, int, float]
                  ) -> dict[str, Any]:
    from tunnel_marl.experiments import findings as F
    model, adaptive, scale, load, trials, seed, hours = args
    values = rescaled(model, scale, load)
    params = make_params(trial_duration=hours * 3600.0, **values)
    measured = F.protocol_findings(run_protocols(params, trials, seed, adaptive))
    return {"scale": scale, "load_mean": load, "model": values,
            "holds": [m.finding.id for m in measured if m.holds], "findings": F.as_dicts(measured)}


def rescale(base: str, scales: list[float], loads: list[float], trials: int = 100, seed: int = 300,
            out: str = "runs/calibration-rescale", workers: int = 2, progress: bool = True,
            hours: float = 3.0) -> dict[str, Any]:
    """Findings 1-6 of a base parameter set run faster (time scale) and with larger loads.

    The searches fix the ratios of the model's times; how fast the robots do everything
    (their speed against every duration) and how many grams a trip brings set how far the
    tunnel grows in 3 h (finding 3). ``base`` is a JSON file with ``model`` (TunnelParams
    overrides; fields it leaves out are the current defaults) and ``adaptive`` (Adaptive
    kwargs), e.g. a ``rescale.json`` written by this command (its ``base``). Every
    (scale, load) cell is measured on ``trials`` trials per protocol (seed ``seed``);
    ``OUT/rescale.json`` is rewritten atomically after each cell.
    """
    try:
        saved = json.loads(Path(base).read_text(encoding="utf-8"))
        saved = saved.get("base", saved)
        model, adaptive = dict(saved["model"]), dict(saved.get("adaptive", {}))
        resolved = make_params(**model)
        # fields the base leaves out are the current defaults; the report records them all
        for name in (*TIME_FIELDS, "speed_in", "speed_out", "load_mean"):
            model.setdefault(name, getattr(resolved, name))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{base} is not a readable base parameter file with a 'model' "
                         f"({type(exc).__name__}: {exc})") from None
    for s in scales:
        if not (s > 0 and math.isfinite(s)):
            raise ValueError(f"time scale {s!r} must be a positive number")
    jobs = [(model, adaptive, float(s), float(ld), trials, seed, hours) for s in scales for ld in loads]
    for load in loads:
        rescaled(model, 1.0, float(load))    # a bad load fails before any run
    outdir = Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"base": {"model": model, "adaptive": adaptive, "source": str(base)},
                              "trials": trials, "hours": hours, "seed": seed, "cells": []}
    with common.process_pool(max(1, workers)) as pool:
        for cell in pool.map(_rescale_cell, jobs):
            report["cells"].append(cell)
            common.write_json_atomic(outdir / "rescale.json", report)
            if progress:
                print(f"scale {cell['scale']:g} load {cell['load_mean']:g} g: holds "
                      f"{','.join(map(str, cell['holds'])) or 'none'}", flush=True)
    return report


def parse_args(argv: list[str] | None = None) -> Config:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    d = Config()
    ap.add_argument("--candidates", type=int, default=d.candidates, help="parameter sets to evaluate")
    ap.add_argument("--trials", type=int, default=d.trials, help="trials per protocol per candidate")
    ap.add_argument("--hours", type=float, default=d.hours, help="trial length, hours")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
    ap.add_argument("--out", default=d.out, help="output directory")
    ap.add_argument("--quick", action="store_true", help="smoke run (seconds)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--start-from", nargs="+", default=(), metavar="CALIBRATION_JSON",
                    help="refine earlier searches: evaluate their best candidates first")
    ap.add_argument("--start-top", type=int, default=d.start_top, help="how many of them")
    ap.add_argument("--focus", type=int, nargs="+", default=(), metavar="FINDING",
                    help="score only these findings (1-7); all losses are still written")
    ap.add_argument("--one-decision-per-contact", action="store_true",
                    help="run every candidate with the model option one_decision_per_contact")
    ap.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                    help="run each candidate's trials as Ray tasks: local Ray, or the cluster at ADDRESS")
    a = ap.parse_args(argv)
    if a.ray is not None:   # same results, evaluated on Ray
        from tunnel_marl.ray_backend import use_from_now_on

        _or_usage_error(ap, use_from_now_on, a.ray or None)
    if a.quick:
        return Config.quick(out=a.out if a.out != d.out else Config.quick().out)
    if a.candidates < 1 or a.trials < 2 or not (a.hours > 0 and math.isfinite(a.hours)):
        ap.error("--candidates must be >= 1, --trials >= 2 and --hours > 0")
    if a.start_top < 1:
        ap.error("--start-top must be >= 1")
    bad = [f for f in a.focus if not 1 <= f <= 7]
    if bad:
        ap.error(f"--focus takes findings 1-7 (8 is not scored), got {', '.join(map(str, bad))}")
    return Config(candidates=a.candidates, trials=a.trials, hours=a.hours, seed=a.seed, timeout_s=a.timeout,
                  out=a.out, progress=not a.no_progress, start_from=tuple(a.start_from),
                  start_top=a.start_top, focus=tuple(sorted(set(a.focus))),
                  one_decision_per_contact=a.one_decision_per_contact)


def _or_usage_error(ap: argparse.ArgumentParser, fn: Any, *args: Any) -> Any:
    """``fn(*args)``, with a bad input (ValueError) reported as a usage error of ``ap``."""
    try:
        return fn(*args)
    except ValueError as exc:
        ap.error(str(exc))


def run_validate(argv: list[str]) -> dict[str, Any]:
    """``calibrate.py validate ...``: parse ``argv`` and run :func:`validate`."""
    ap = argparse.ArgumentParser(prog="calibrate.py validate",
                                 description=(validate.__doc__ or "").split("\n\n")[0])
    ap.add_argument("paths", nargs="+", help="calibration.json files of finished searches")
    ap.add_argument("--top", type=int, default=5, help="finalists to re-score")
    ap.add_argument("--trials", type=int, default=100, help="trials per protocol per finalist")
    ap.add_argument("--seed", type=int, default=100, help="seed no search used")
    ap.add_argument("--out", default="runs/calibration-validation", help="output directory")
    a = ap.parse_args(argv)
    if a.top < 1 or a.trials < 2:
        ap.error("--top must be >= 1 and --trials >= 2")
    return _or_usage_error(ap, validate, a.paths, a.top, a.trials, a.seed, a.out)


def run_rescale(argv: list[str]) -> dict[str, Any]:
    """``calibrate.py rescale ...``: parse ``argv`` and run :func:`rescale`."""
    ap = argparse.ArgumentParser(prog="calibrate.py rescale",
                                 description=(rescale.__doc__ or "").split("\n\n")[0])
    ap.add_argument("base", help="JSON with 'model' and 'adaptive' (or a rescale.json: its base)")
    ap.add_argument("--scale", type=float, nargs="+", default=[1.0, 1.5, 2.0], help="time scales")
    ap.add_argument("--load", type=float, nargs="+", default=[16.0, 24.0, 32.0], help="grams per trip")
    ap.add_argument("--trials", type=int, default=100, help="trials per protocol per cell")
    ap.add_argument("--seed", type=int, default=300, help="seed no search used")
    ap.add_argument("--workers", type=int, default=2, help="cells measured at once")
    ap.add_argument("--out", default="runs/calibration-rescale", help="output directory")
    a = ap.parse_args(argv)
    if a.trials < 2 or a.workers < 1:
        ap.error("--trials must be >= 2 and --workers >= 1")
    return _or_usage_error(ap, rescale, a.base, a.scale, a.load, a.trials, a.seed, a.out, a.workers)


if __name__ == "__main__":
    import sys

    commands = {"validate": run_validate, "rescale": run_rescale}
    if sys.argv[1:2] and sys.argv[1] in commands:
        commands[sys.argv[1]](sys.argv[2:])
    else:
        main(parse_args())
