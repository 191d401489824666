"""Evaluate the paper's scripted controllers on K simulated trials and print a table.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python baselines/evaluate_scripted.py --num-trials 50 --seed 1
    python baselines/evaluate_scripted.py --quick               # smoke run
    python baselines/evaluate_scripted.py --param fixed_length=5 --policies reversal active
    python baselines/evaluate_scripted.py --output runs/scripted.json

The table shows, per controller: excavated mass at the end (mean +/- 95% CI over
trials), final tunnel length, trips per robot, Gini of trips over robots, fraction
of in-tunnel time spent in robot-robot contact, fraction of time outside the
tunnel, and give-ups per trial. With ``--output`` the summaries (with this config
and seed) and the per-trial records are written as JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tunnel_marl.evaluate import EvalResult, evaluate
from tunnel_marl.params import make_params, parse_overrides
from tunnel_marl.policies import POLICY_NAMES, make_policy


@dataclass
class Config:
    """Settings of one evaluation run."""

    policies: tuple[str, ...] = POLICY_NAMES
    """Controllers to evaluate, by name (see ``tunnel_marl.policies.POLICY_NAMES``)."""
    num_trials: int = 30
    """Number of independent simulated trials per controller."""
    seed: int = 0
    """Seed of the run; every controller is evaluated with this same seed."""
    duration: float | None = None
    """Simulated seconds per trial; None means the model's trial_duration (3 h)."""
    batch_size: int | None = None
    """Tunnels stepped at once (caps memory); None steps all trials together."""
    param_overrides: dict[str, Any] = field(default_factory=dict)
    """Model parameter overrides (``name=value`` on the command line)."""
    output: str | None = None
    """Optional JSON file for the config, the summaries and the per-trial records."""
    progress: bool = False
    """Show a tqdm progress bar per controller."""
    quick: bool = False
    """Smoke run: 3 trials of 30 simulated minutes (overrides num_trials and duration)."""


QUICK_TRIALS = 3
QUICK_DURATION = 1800.0


def _pm(stat: dict[str, float | None], fmt: str = "{:.1f}") -> str:
    mean, half = stat["mean"], stat["ci95"]
    text = fmt.format(mean) if mean is not None else "-"
    return text + (" ± " + fmt.format(half) if half is not None else "")


def format_table(summaries: list[dict[str, Any]]) -> str:
    """A plain-text table with one row per controller."""
    head = ("policy", "mass g", "length BL", "trips/robot", "gini trips", "contact frac",
            "outside frac", "give-ups")
    rows = [head]
    for s in summaries:
        rows.append((
            s["policy"], _pm(s["mass_g"], "{:.0f}"), _pm(s["tunnel_length_bl"], "{:.2f}"),
            _pm(s["trips_per_robot"], "{:.1f}"), _pm(s["gini_trips"], "{:.3f}"),
            _pm(s["fraction_contact"], "{:.3f}"), _pm(s["fraction_outside"], "{:.3f}"),
            _pm(s["give_ups_per_trial"], "{:.1f}"),
        ))
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main(cfg: Config) -> list[EvalResult]:
    """Evaluate every controller of ``cfg``; print the table; optionally write JSON."""
    num_trials = QUICK_TRIALS if cfg.quick else cfg.num_trials
    duration = QUICK_DURATION if cfg.quick else cfg.duration
    params = make_params(**cfg.param_overrides)
    results, summaries = [], []
    for name in cfg.policies:
        start = time.perf_counter()
        result = evaluate(make_policy(name), params, num_trials=num_trials, seed=cfg.seed,
                          duration=duration, batch_size=cfg.batch_size, progress=cfg.progress)
        summary = result.summary()
        summary["wall_time_s"] = time.perf_counter() - start
        results.append(result)
        summaries.append(summary)
    hours = results[0].duration / 3600.0 if results else 0.0
    print(f"{num_trials} trials x {hours:g} h, seed {cfg.seed}, mean ± 95% CI over trials")
    print(format_table(summaries))
    if cfg.output:
        path = Path(cfg.output)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {"config": asdict(cfg), "summaries": summaries,
                   "trials": {r.policy_name: r.trial_records() for r in results}}
        path.write_text(json.dumps(payload, indent=1))
        print(f"wrote {path}")
    return results


def parse_args(argv: list[str] | None = None) -> Config:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policies", nargs="+", default=list(Config.policies), choices=POLICY_NAMES)
    p.add_argument("--num-trials", type=int, default=Config.num_trials)
    p.add_argument("--seed", type=int, default=Config.seed)
    p.add_argument("--duration", type=float, default=None, help="simulated seconds per trial")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="model parameter override (repeatable)")
    p.add_argument("--output", default=None, help="JSON file for summaries and per-trial records")
    p.add_argument("--progress", action="store_true")
    p.add_argument("--quick", action="store_true",
                   help=f"smoke run: {QUICK_TRIALS} trials of {QUICK_DURATION:g} s")
    a = p.parse_args(argv)
    return Config(policies=tuple(a.policies), num_trials=a.num_trials, seed=a.seed,
                  duration=a.duration, batch_size=a.batch_size,
                  param_overrides=parse_overrides(a.param), output=a.output,
                  progress=a.progress, quick=a.quick)


if __name__ == "__main__":
    main(parse_args())
