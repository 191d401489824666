"""Compare the paper's three controllers (Active, Reversal, Adaptive) on a growing tunnel.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python experiments/compare_protocols.py --out runs/demo          # what `make demo` runs
    python experiments/compare_protocols.py --quick --out /tmp/demo  # smoke run: 4 trials of 1 h
    python experiments/compare_protocols.py --trials 48 --param jam_exponent=1.5

Every protocol runs the same number of trials with the same seed (so the tunnels see
the same stream of random numbers: common random numbers). Writes to ``--out``:

* ``comparison.md``: one row per protocol: excavated mass at the end, final tunnel
  length, trips per robot, Gini of trips over robots, fraction of time outside the
  tunnel, fraction of in-tunnel time spent in robot-robot contact, give-ups per trial;
  each mean ± 95% CI over trials (Student t). The table is built from the numbers
  stored in ``comparison.json``, with the decimals listed there per column.
* ``comparison.json``: the config, seed, model parameters, the same numbers (mean,
  ci95, sd, per-trial values) and the mean/sd time series behind the figure.
* ``mass_vs_time.png``: mean excavated mass against time (band: ±1 sd over trials) per
  protocol, and the mean tunnel length in a second panel.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tunnel_marl import __version__
from tunnel_marl.evaluate import EvalResult, evaluate
from tunnel_marl.experiments.common import pyplot, save_figure_atomic, write_text_atomic
from tunnel_marl.metrics import mean_ci95
from tunnel_marl.params import make_params, parse_overrides
from tunnel_marl.policies import make_policy


@dataclass
class Config:
    """Settings of one comparison run."""

    protocols: tuple[str, ...] = ("active", "reversal", "adaptive")
    """Controllers to compare, by name (``tunnel_marl.policies.POLICY_NAMES``)."""
    n_robots: int = 3
    """Number of robots sharing the tunnel."""
    hours: float = 3.0
    """Length of each trial, hours of robot time (the paper's trials last 3 h)."""
    trials: int = 24
    """Independent trials per protocol (~20 s for all three protocols on one core at 3 h)."""
    seed: int = 0
    """Seed of the run; every protocol is evaluated with this same seed."""
    record_every: float = 60.0
    """Interval of the recorded time series (mass, length), s of robot time."""
    param_overrides: dict[str, Any] = field(default_factory=dict)
    """Model parameter overrides (``--param name=value``); n_robots and hours are set above."""
    out: str = "runs/demo"
    """Output directory for comparison.md, comparison.json and mass_vs_time.png."""
    progress: bool = True
    """Show a tqdm progress bar per protocol."""
    quick: bool = False
    """Smoke run: 4 trials of 1 h (overrides trials and hours)."""


QUICK_TRIALS = 4
QUICK_HOURS = 1.0
SECONDS_PER_HOUR = 3600.0

COLUMNS: tuple[tuple[str, str, int], ...] = (
    ("mass_g", "mass at end (g)", 0),
    ("tunnel_length_bl", "final length (BL)", 2),
    ("trips_per_robot", "trips per robot", 1),
    ("gini_trips", "Gini of trips", 3),
    ("fraction_outside", "fraction of time outside", 3),
    ("fraction_contact", "fraction of in-tunnel time in contact", 3),
    ("give_ups", "give-ups per trial", 1),
)
"""(key in comparison.json, column title, decimals) of the table."""


def per_trial_measures(r: EvalResult) -> dict[str, np.ndarray]:
    """(K,) per-trial values of each table column (per-robot measures averaged over robots)."""
    return {
        "mass_g": r.mass_g,
        "tunnel_length_bl": r.tunnel_length_bl,
        "trips_per_robot": r.trips.mean(axis=1),
        "gini_trips": r.gini_trips,
        "fraction_outside": r.fraction_outside.mean(axis=1),
        "fraction_contact": r.fraction_contact.mean(axis=1),
        "give_ups": r.give_ups.sum(axis=1).astype(np.float64),
    }


def _finite(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def describe(r: EvalResult, wall_s: float) -> dict[str, Any]:
    """JSON-ready numbers of one protocol: table measures and the figure's time series."""
    measures = {}
    for key, values in per_trial_measures(r).items():
        mean, half = mean_ci95(values)
        sd = float(values.std(ddof=1)) if values.size > 1 else math.nan
        measures[key] = {"mean": _finite(mean), "ci95": _finite(half), "sd": _finite(sd),
                         "per_trial": [float(v) for v in values]}
    ddof = 1 if r.num_trials > 1 else 0
    return {
        "policy": r.policy_name, "policy_repr": r.policy_repr, "num_trials": r.num_trials,
        "wall_time_s": wall_s, "measures": measures,
        "series": {
            "time_h": (r.times / SECONDS_PER_HOUR).tolist(),
            "mass_mean_g": r.mass.mean(axis=0).tolist(),
            "mass_sd_g": r.mass.std(axis=0, ddof=ddof).tolist(),
            "length_mean_bl": r.length.mean(axis=0).tolist(),
            "length_sd_bl": r.length.std(axis=0, ddof=ddof).tolist(),
        },
    }


def format_cell(stat: dict[str, Any], decimals: int) -> str:
    """``mean ± ci95`` with ``decimals`` decimals (``-`` for a missing value)."""
    mean, half = stat["mean"], stat["ci95"]
    text = "-" if mean is None else f"{mean:.{decimals}f}"
    return text if half is None else f"{text} ± {half:.{decimals}f}"


def markdown_table(results: dict[str, dict[str, Any]]) -> str:
    """The comparison table (markdown) built from :func:`describe` output, one row per protocol."""
    head = ["protocol", *(title for _, title, _ in COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * len(COLUMNS)) + "|"]
    for name, res in results.items():
        cells = [name] + [format_cell(res["measures"][key], dec) for key, _, dec in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(results: dict[str, dict[str, Any]], path: Path, title: str) -> None:
    """Mass (±1 sd band) and tunnel length against time, one line per protocol."""
    plt = pyplot()
    fig, (ax_m, ax_l) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True,
                                     gridspec_kw={"height_ratios": [2, 1]})
    for name, res in results.items():
        s = {k: np.asarray(v) for k, v in res["series"].items()}
        (line,) = ax_m.plot(s["time_h"], s["mass_mean_g"], label=name)
        ax_m.fill_between(s["time_h"], s["mass_mean_g"] - s["mass_sd_g"], s["mass_mean_g"] + s["mass_sd_g"],
                          color=line.get_color(), alpha=0.2, linewidth=0)
        ax_l.plot(s["time_h"], s["length_mean_bl"], color=line.get_color(), label=name)
    ax_m.set_ylabel("excavated mass (g)")
    ax_m.set_title(title)
    ax_m.legend(loc="upper left")
    ax_m.grid(alpha=0.3)
    ax_l.set_ylabel("tunnel length (BL)")
    ax_l.set_xlabel("time (h)")
    ax_l.grid(alpha=0.3)
    fig.tight_layout()
    save_figure_atomic(fig, path)


def main(cfg: Config) -> dict[str, Any]:
    """Evaluate each protocol, print the table, write the three files; returns comparison.json's content."""
    trials = QUICK_TRIALS if cfg.quick else cfg.trials
    hours = QUICK_HOURS if cfg.quick else cfg.hours
    params = make_params(**{**cfg.param_overrides, "n_robots": cfg.n_robots,
                            "trial_duration": hours * SECONDS_PER_HOUR})
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)

    results: dict[str, dict[str, Any]] = {}
    start = time.perf_counter()
    for name in cfg.protocols:
        t0 = time.perf_counter()
        r = evaluate(make_policy(name), params, num_trials=trials, seed=cfg.seed,
                     record_every=cfg.record_every, progress=cfg.progress)
        results[name] = describe(r, time.perf_counter() - t0)
    wall = time.perf_counter() - start

    table = markdown_table(results)
    header = (f"{trials} trials x {hours:g} h per protocol, {cfg.n_robots} robots, growing tunnel, "
              f"seed {cfg.seed}; mean ± 95% CI over trials")
    payload = {
        "tunnel_marl_version": __version__, "config": asdict(cfg), "seed": cfg.seed,
        "trials": trials, "hours": hours, "params": params.to_dict(), "wall_time_s": wall,
        "columns": [{"key": k, "title": t, "decimals": d} for k, t, d in COLUMNS],
        "protocols": results,
    }
    write_text_atomic(out / "comparison.json", json.dumps(payload, indent=1, allow_nan=False) + "\n")
    write_text_atomic(out / "comparison.md", f"# Protocol comparison\n\n{header}\n\n{table}\n\n"
                                  f"Figure: `mass_vs_time.png`. Numbers: `comparison.json`.\n")
    plot(results, out / "mass_vs_time.png",
         f"{trials} trials x {hours:g} h, {cfg.n_robots} robots (band: ±1 sd)")
    print(header)
    print(table)
    print(f"wrote {out}/comparison.md, comparison.json, mass_vs_time.png in {wall:.1f} s")
    return payload


def parse_args(argv: list[str] | None = None) -> Config:
    d = Config()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--protocols", nargs="+", default=list(d.protocols), help="controllers to compare")
    p.add_argument("--robots", type=int, default=d.n_robots, help="number of robots")
    p.add_argument("--hours", type=float, default=d.hours, help="trial length, hours")
    p.add_argument("--trials", type=int, default=d.trials, help="trials per protocol")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--record-every", type=float, default=d.record_every, help="s between records")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="model parameter override (repeatable)")
    p.add_argument("--out", default=d.out, help="output directory")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.add_argument("--quick", action="store_true",
                   help=f"smoke run: {QUICK_TRIALS} trials of {QUICK_HOURS:g} h")
    a = p.parse_args(argv)
    return Config(protocols=tuple(a.protocols), n_robots=a.robots, hours=a.hours, trials=a.trials,
                  seed=a.seed, record_every=a.record_every, param_overrides=parse_overrides(a.param),
                  out=a.out, progress=not a.no_progress, quick=a.quick)


if __name__ == "__main__":
    main(parse_args())
