"""Whether two versions of the model give the same distributions of results.

A revision that changes the random numbers but not the model (drawing per-tick hazards as
waiting times, jumping over ticks) must leave every result the same in distribution, not in
value. This module measures per-trial samples of the quantities behind the findings and the
benchmark, stores them, and compares a later version's samples with the stored ones.

Contract
--------
* :data:`SETTINGS`: the runs sampled, each :data:`TRIALS` trials of the defaults: Active,
  Reversal, Adaptive and the shipped network policy over :data:`HOURS` h (findings 1, 4, 5, 6
  and the benchmark's ratios), and Reversal at fixed lengths of 2 and 10 BL with P_r = 0, 0.5
  and 1 over 1 h (the shape of Fig. 3A).
* :data:`METRICS`: per trial, the mass dug (g), the mean over robots of the time outside and of
  the contact while in the tunnel, and the give-ups per trip.
* :func:`collect` ``(seed)`` returns ``{"setting/metric": (TRIALS,) float64}``; :func:`save` and
  :func:`load` write and read them as JSON with the environment's version (plain numbers, no
  code).
* :func:`compare` tests each quantity two ways, at the family-wise level ``alpha`` over all of
  them (Bonferroni): the difference of the means against its Welch standard error (a normal
  quantile), and the two-sample Kolmogorov-Smirnov statistic against its asymptotic null
  distribution. A row holds when both tests pass. Samples of the same model with other seeds
  hold with probability at least 1 - ``alpha``.
* ``python -m tunnel_marl.evaluation.equivalence --out FILE`` writes the samples of the
  installed version (seed :data:`STORED_SEED`). ``tests/data/distributions.json`` holds those
  of the version that the slow test ``tests/test_equivalence.py`` compares with.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .._version import ENV_VERSION, provenance
from ..model.params import TunnelParams, make_params
from ..util.outputs import write_json_atomic
from .evaluate import EvalResult, evaluate

__all__ = ["HOURS", "METRICS", "SETTINGS", "STORED_SEED", "TRIALS", "collect", "compare", "ks_2samp",
           "load", "save"]

TRIALS = 200
"""Trials per setting."""
HOURS = 3.0
"""Trial length of the settings at the defaults, h."""
STORED_SEED = 1000
"""The seed of the stored samples; a comparison collects with another seed."""
FIXED_LENGTHS = (2.0, 10.0)
FIXED_P_REVERSE = (0.0, 0.5, 1.0)


def _settings() -> dict[str, tuple[Any, dict[str, Any], float]]:
    """name -> (a policy's name, or ``("reversal", P_r)``, parameter overrides, hours)."""
    out: dict[str, tuple[Any, dict[str, Any], float]] = {
        name: (name, {}, HOURS) for name in ("active", "reversal", "adaptive", "shipped")}
    for length in FIXED_LENGTHS:
        for p in FIXED_P_REVERSE:
            out[f"fixed{length:g}_pr{p:g}"] = (("reversal", p), {"fixed_length": length}, 1.0)
    return out


SETTINGS = _settings()
METRICS: dict[str, Callable[[EvalResult], np.ndarray]] = {
    "mass_g": lambda r: r.mass_g,
    "outside": lambda r: r.fraction_outside.mean(axis=1),
    "contact": lambda r: r.fraction_contact.mean(axis=1),
    "give_ups_per_trip": lambda r: r.give_ups.sum(axis=1) / np.maximum(r.trips.sum(axis=1), 1),
}


def _policy(spec: Any) -> Any:
    from ..policies import Reversal, make_policy
    from ..policies.catalog import SHIPPED_POLICY
    from ..policies.load import load_policy

    if spec == "shipped":
        return load_policy(SHIPPED_POLICY)
    if isinstance(spec, tuple):
        return Reversal(spec[1])
    return make_policy(spec)


def collect(seed: int, trials: int = TRIALS, overrides: dict[str, Any] | None = None,
            settings: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """Per-trial samples of every setting and metric (module docstring); ``overrides`` change the
    model's parameters in every setting (a perturbed model, for the test that this check can fail)."""
    out: dict[str, np.ndarray] = {}
    for name in settings or tuple(SETTINGS):
        spec, extra, hours = SETTINGS[name]
        params: TunnelParams = make_params(**{**extra, **(overrides or {})})
        r = evaluate(_policy(spec), params, trials, seed=seed, duration=hours * 3600.0)
        for metric, f in METRICS.items():
            out[f"{name}/{metric}"] = np.asarray(f(r), np.float64)
    return out


def save(path: str | Path, samples: dict[str, np.ndarray], seed: int) -> None:
    """Write ``samples`` with the version, the seed and the command that makes them (JSON)."""
    write_json_atomic(path, {**provenance(), "seed": int(seed), "trials": TRIALS,
                             "command": "python -m tunnel_marl.evaluation.equivalence --out FILE",
                             "samples": {k: [float(x) for x in v] for k, v in samples.items()}})


def load(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The samples of a file written by :func:`save`, and its header; ValueError naming what is wrong."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a samples file ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("samples"), dict):
        raise ValueError(f"{path}: not a samples file (no 'samples' object)")
    samples = {}
    for k, v in data["samples"].items():
        a = np.asarray(v, np.float64) if isinstance(v, list) else None
        if a is None or a.ndim != 1 or a.size < 2 or not np.isfinite(a).all():
            raise ValueError(f"{path}: samples of {k!r} must be a list of at least 2 finite numbers")
        samples[k] = a
    return samples, {k: v for k, v in data.items() if k != "samples"}


def ks_2samp(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Two-sample Kolmogorov-Smirnov statistic D and its asymptotic p-value (the Kolmogorov
    distribution at ``sqrt(n m / (n + m)) D``, with Stephens' small-sample correction)."""
    a, b = np.sort(np.asarray(a, np.float64)), np.sort(np.asarray(b, np.float64))
    grid = np.concatenate([a, b])
    d = float(np.max(np.abs(np.searchsorted(a, grid, side="right") / a.size
                            - np.searchsorted(b, grid, side="right") / b.size)))
    en = math.sqrt(a.size * b.size / (a.size + b.size))
    lam = (en + 0.12 + 0.11 / en) * d
    if lam < 1e-3:
        return d, 1.0
    p = 2.0 * sum((-1) ** (k - 1) * math.exp(-2.0 * k * k * lam * lam) for k in range(1, 101))
    return d, min(max(p, 0.0), 1.0)


def compare(reference: dict[str, np.ndarray], other: dict[str, np.ndarray],
            alpha: float = 0.01) -> list[dict[str, Any]]:
    """One row per quantity of ``reference``: the means, the difference and its Welch standard
    error, z, the KS statistic and p-value, and ``holds`` (module docstring); KeyError naming a
    quantity that ``other`` lacks."""
    missing = sorted(set(reference) - set(other))
    if missing:
        raise KeyError(f"the samples lack {', '.join(missing)}")
    per_test = alpha / max(len(reference), 1)
    z_max = statistics.NormalDist().inv_cdf(1.0 - per_test / 2.0)
    rows = []
    for k, a in reference.items():
        b = other[k]
        diff = float(b.mean() - a.mean())
        se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
        z = diff / se if se > 0 else (0.0 if diff == 0 else math.inf)
        d, p = ks_2samp(a, b)
        rows.append({"quantity": k, "reference_mean": float(a.mean()), "mean": float(b.mean()),
                     "diff": diff, "se": se, "z": z, "z_max": z_max, "ks_d": d, "ks_p": p,
                     "holds": abs(z) <= z_max and p >= per_test})
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    """The rows of :func:`compare` as a plain-text table, the failing ones marked."""
    lines = [f"{'quantity':34s} {'reference':>11s} {'now':>11s} {'z':>7s} {'KS p':>8s}"]
    for r in rows:
        lines.append(f"{r['quantity']:34s} {r['reference_mean']:11.4g} {r['mean']:11.4g} {r['z']:7.2f} "
                     f"{r['ks_p']:8.3g}{'' if r['holds'] else '  DIFFERS'}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tunnel_marl.evaluation.equivalence",
                                 description="Write this version's samples (--out), or compare them "
                                             "with a stored file (--against).")
    ap.add_argument("--out", type=Path, help="write the samples of seed STORED_SEED here")
    ap.add_argument("--against", type=Path, help="compare samples of another seed with this file")
    args = ap.parse_args(argv)
    if (args.out is None) == (args.against is None):
        ap.error("give one of --out or --against")
    if args.out is not None:
        save(args.out, collect(STORED_SEED), STORED_SEED)
        print(f"wrote {args.out} (env version {ENV_VERSION}, seed {STORED_SEED}, {TRIALS} trials a setting)")
        return 0
    try:
        reference, header = load(args.against)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = compare(reference, collect(STORED_SEED + 1))
    print(f"against env version {header.get('env_version')} (seed {header.get('seed')}); now version "
          f"{ENV_VERSION} (seed {STORED_SEED + 1})")
    print(format_rows(rows))
    return 0 if all(r["holds"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
