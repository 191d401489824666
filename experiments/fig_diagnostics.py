"""Diagnostics: jam dissolution times, flux against density, 3-robot clogs against length, time lost.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python experiments/fig_diagnostics.py --out runs/diagnostics
    python experiments/fig_diagnostics.py --quick --out /tmp/diag      # seconds

Four panels, each defined in ``docs/model.md`` ("Diagnostics"), all read from the core's
counters through :func:`tunnel_marl.evaluation.evaluate.evaluate` (no extra simulation logic here):

* A. Dissolution times: ended jam episodes of size >= k (k = 2 and 3) by lifetime, per trial,
  per protocol (``EvalResult.jam_lifetimes``, log-2 bins of ``spaces.LIFETIME_EDGES``).
* B. Flux against density: each trial's excavation rate (g/h) against its mean number of robots
  in the tunnel (sum of the robots' in-tunnel time / trial time), for the protocols and for fixed
  entrance probabilities P_e (``RandomPolicy(p_enter=P_e, p_reverse=sweep_p_reverse)``).
* C. Clogs against length: episodes of size >= ``clog_size`` begun per hour spent at each tunnel
  length, on the growing tunnel (binned by the current length) and on fixed-length tunnels.
* D. Where the time goes: seconds per robot by :class:`tunnel_marl.model.spaces.Activity`, stacked per
  protocol, with the in-tunnel time of trips that ended in a give-up beside it.

The protocol evaluations use fig6's settings, so ``reproduce`` serves them from the cache.
Writes into ``--out``: ``diagnostics.png`` and ``diagnostics.json`` (config, seed, model
parameters, every plotted number, and the markdown table shown in the report).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from tunnel_marl.evaluation.evaluate import EvalResult, evaluate
from tunnel_marl.evaluation.metrics import mean_ci95
from tunnel_marl.experiments import common
from tunnel_marl.model.spaces import LIFETIME_EDGES, N_LENGTH_BINS, Activity
from tunnel_marl.policies import make_policy
from tunnel_marl.util.units import SECONDS_PER_HOUR

FIGURE = "diagnostics.png"
DATA = "diagnostics.json"
PROTOCOLS = common.PROTOCOLS
SIZES = (2, 3)
"""Jam sizes k whose episodes (a cluster of at least k robots) panel A shows."""
ACTIVITY_COLORS = {Activity.TRAVEL: "tab:green", Activity.WAITING: "tab:red", Activity.HEAD_ON: "tab:orange",
                   Activity.TURN: "gold", Activity.ENTRANCE: "tab:pink", Activity.DIG: "tab:brown",
                   Activity.EXIT_FACE: "tab:olive", Activity.REST: "tab:cyan", Activity.HOME: "tab:gray"}
MIN_HOURS_AT_LENGTH = 0.5
"""Lengths of the growing tunnel with less than this many hours (summed over trials) are not plotted."""


@dataclass
class Config(common.PaperFigureConfig):
    """Settings of the diagnostics run: the protocols as in fig6, plus a sweep of fixed entrance
    probabilities and runs on fixed-length tunnels."""

    out: str = "runs/diagnostics"
    """Output directory for diagnostics.png and diagnostics.json (created if needed)."""
    entrance_probs: tuple[float, ...] = (0.05, 0.1, 0.2, 0.4, 0.7)
    """Fixed entrance probabilities P_e of the flux-density sweep (panel B)."""
    sweep_p_reverse: float = 0.8
    """Reversal probability of the robots of the P_e sweep (Reversal's)."""
    sweep_trials: int = 50
    """Trials per point of the P_e sweep and per fixed length."""
    fixed_lengths: tuple[float, ...] = (2.0, 5.0, 10.0, 15.0)
    """BL, lengths of the fixed-length tunnels of panel C."""
    clog_size: int = 3
    """Robots of a clog (panel C counts episodes of a cluster of at least this many)."""

    QUICK: ClassVar[dict[str, Any]] = {**common.PaperFigureConfig.QUICK, "sweep_trials": 4,
                                       "entrance_probs": (0.2, 0.7), "fixed_lengths": (2.0, 6.0)}
    """A smoke run of a few seconds: 6 trials of 1 h per protocol, 4 per sweep point, 2 lengths."""


def _stat(values: np.ndarray) -> dict[str, float]:
    """``{"mean", "ci95"}`` over trials (:func:`tunnel_marl.evaluation.metrics.mean_ci95`)."""
    mean, ci = mean_ci95(values)
    return {"mean": mean, "ci95": ci}


def _per_hour(count: np.ndarray, seconds: np.ndarray) -> float | None:
    """``count`` per hour of ``seconds`` (None without time)."""
    return None if seconds <= 0 else float(count / (seconds / SECONDS_PER_HOUR))


def dissolution(r: EvalResult) -> dict[str, Any]:
    """Per size k of :data:`SIZES`: ended episodes per trial by lifetime bin, episodes begun per hour,
    and the mean lifetime (time with a cluster >= k over episodes begun, open ones included)."""
    hours = r.duration / SECONDS_PER_HOUR
    out = {}
    for k in SIZES:
        if k > r.n_robots:
            continue
        begun = r.jam_starts_by_length[:, k].sum(axis=1)        # (K,)
        seconds = r.jam_time[:, k:].sum(axis=1)                  # (K,) s with a cluster >= k
        out[str(k)] = {"ended_per_trial_by_bin": r.jam_lifetimes[:, k].mean(axis=0).tolist(),
                       "begun_per_hour": _stat(begun / hours),
                       "mean_lifetime_s": (float(seconds.sum() / begun.sum()) if begun.sum() else None)}
    return out


def flux_density(r: EvalResult) -> dict[str, list[float]]:
    """Per trial: mean robots in the tunnel (in-tunnel robot-seconds / trial s) and excavation, g/h."""
    return {"robots_in_tunnel": (r.time_in_tunnel.sum(axis=1) / r.duration).tolist(),
            "excavation_g_per_h": (r.mass_g / (r.duration / SECONDS_PER_HOUR)).tolist()}


def clogs_by_length(r: EvalResult, size: int) -> dict[str, list[float | None]]:
    """Episodes of a cluster >= ``size`` begun per hour at each length bin (all trials pooled), and
    the hours spent there."""
    starts = r.jam_starts_by_length[:, size:size + 1].sum(axis=(0, 1)) if size <= r.n_robots \
        else np.zeros(N_LENGTH_BINS)
    seconds = r.time_at_length.sum(axis=0)
    return {"length_bl": list(range(N_LENGTH_BINS)), "hours": (seconds / SECONDS_PER_HOUR).tolist(),
            "per_hour": [_per_hour(c, s) for c, s in zip(starts, seconds, strict=True)]}


def time_lost(r: EvalResult) -> dict[str, Any]:
    """Mean s per robot (over trials and robots) by Activity, and of give-up trips."""
    per = r.activity_time.mean(axis=(0, 1))
    return {"activity_s": {a.name.lower(): float(per[a]) for a in Activity},
            "give_up_trip_s": float(r.give_up_time.mean()), "total_s": float(per.sum())}


def fixed_length_rates(cfg: Config, params: Any) -> dict[str, Any]:
    """Clog episodes (cluster >= clog_size) begun per hour on fixed tunnels, per protocol and length."""
    out: dict[str, Any] = {}
    for name in PROTOCOLS:
        rows = []
        for length in cfg.fixed_lengths:
            r = evaluate(make_policy(name, **(cfg.adaptive if name == "adaptive" else {})),
                         params.replace(fixed_length=float(length)), cfg.sweep_trials, cfg.seed,
                         record_every=cfg.record_every, backend=cfg.backend)
            size = cfg.clog_size
            begun = r.jam_starts_by_length[:, size:size + 1].sum(axis=(1, 2)) if size <= r.n_robots \
                else np.zeros(r.num_trials)
            rows.append({"length_bl": float(length),
                         "per_hour": _stat(begun / (r.duration / SECONDS_PER_HOUR)),
                         "excavation_g_per_h": _stat(r.mass_g / (r.duration / SECONDS_PER_HOUR))})
        out[name] = rows
    return out


def entrance_sweep(cfg: Config, params: Any) -> dict[str, Any]:
    """Flux against density of fixed entrance probabilities (growing tunnel)."""
    out = {}
    for pe in cfg.entrance_probs:
        policy = make_policy("random", p_enter=float(pe), p_reverse=cfg.sweep_p_reverse)
        out[f"{pe:g}"] = flux_density(evaluate(policy, params, cfg.sweep_trials, cfg.seed,
                                               record_every=cfg.record_every, backend=cfg.backend))
    return out


def diagnostics(cfg: Config, params: Any, results: dict[str, EvalResult]) -> dict[str, Any]:
    """The plotted numbers (see the module docstring)."""
    return {
        "lifetime_edges_s": list(LIFETIME_EDGES),
        "sizes": [k for k in SIZES if k <= params.n_robots],
        "clog_size": cfg.clog_size,
        "dissolution": {n: dissolution(r) for n, r in results.items()},
        "flux_density": {n: flux_density(r) for n, r in results.items()},
        "entrance_sweep": entrance_sweep(cfg, params),
        "clogs_growing": {n: clogs_by_length(r, cfg.clog_size) for n, r in results.items()},
        "clogs_fixed": fixed_length_rates(cfg, params),
        "time_lost": {n: time_lost(r) for n, r in results.items()},
    }


def _fmt(v: Any, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def table(data: dict[str, Any]) -> str:
    """The report's markdown table, from the data only: one row per protocol."""
    lines = ["| protocol | excavation (g/h) | robots in tunnel | jams >= 2 / h | mean life >= 2 (s) | "
             "clogs >= 3 / h | mean life >= 3 (s) | travel | waiting | head-on | rest | give-up trips |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, d in data["dissolution"].items():
        fd = data["flux_density"][name]
        tl = data["time_lost"][name]
        share = {k: 100.0 * v / tl["total_s"] for k, v in tl["activity_s"].items()}
        two, three = d.get("2", {}), d.get("3", {})
        cells = [common.POLICY_LABELS.get(name, name), f"{np.mean(fd['excavation_g_per_h']):.0f}",
                 f"{np.mean(fd['robots_in_tunnel']):.2f}",
                 _fmt(two.get("begun_per_hour", {}).get("mean"), ".1f"),
                 _fmt(two.get("mean_lifetime_s"), ".1f"),
                 _fmt(three.get("begun_per_hour", {}).get("mean"), ".2f"),
                 _fmt(three.get("mean_lifetime_s"), ".1f"),
                 f"{share['travel']:.0f}%", f"{share['waiting']:.0f}%", f"{share['head_on']:.0f}%",
                 f"{share['rest']:.0f}%", f"{100.0 * tl['give_up_trip_s'] / tl['total_s']:.1f}%"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Jams >= k / h: episodes begun with a cluster of at least k robots per hour of trial time "
              "(mean over trials); mean life: time with such a cluster over the episodes begun. Shares are "
              "of each robot's time; give-up trips: in-tunnel time before a give-up (it overlaps travel "
              "and waiting)."]
    return "\n".join(lines) + "\n"


def _label(ax: Any, xlabel: str | None, ylabel: str, title: str, **legend: Any) -> None:
    """A panel's axis labels (no x label when None), its title and its legend (``legend`` over the
    panels' common options)."""
    if xlabel is not None:
        ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(**{"fontsize": 7, **legend})


def plot(data: dict[str, Any], path: Path) -> None:
    """Four panels: dissolution times, flux-density, clogs against length, stacked time budget."""
    plt = common.pyplot()
    d = data["data"]
    fig, axes = plt.subplots(2, 2, figsize=(13, 9))
    ax = axes[0, 0]
    edges = np.asarray(d["lifetime_edges_s"])
    for name, per_size in d["dissolution"].items():
        for k, style in zip(d["sizes"], ("-", "--"), strict=False):
            ax.step(edges, per_size[str(k)]["ended_per_trial_by_bin"], where="post", ls=style,
                    color=common.POLICY_COLORS[name], label=f"{common.POLICY_LABELS[name]}, size >= {k}")
    ax.set_xscale("log")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_ylim(bottom=0.0)
    _label(ax, "jam lifetime (s, log-2 bins)", "ended episodes per trial", "A. dissolution times by jam size")
    ax = axes[0, 1]
    for pe, fd in d["entrance_sweep"].items():
        ax.scatter(fd["robots_in_tunnel"], fd["excavation_g_per_h"], s=8, marker="s", color="0.6", alpha=0.6)
        ax.annotate(f"P_e={pe}", (np.mean(fd["robots_in_tunnel"]), np.mean(fd["excavation_g_per_h"])),
                    fontsize=7)
    for name, fd in d["flux_density"].items():
        ax.scatter(fd["robots_in_tunnel"], fd["excavation_g_per_h"], s=8, alpha=0.6,
                   color=common.POLICY_COLORS[name], label=common.POLICY_LABELS[name])
    _label(ax, "mean robots in the tunnel", "excavation rate (g/h)",
           "B. flux against density (one point per trial; grey: fixed P_e)")
    ax = axes[1, 0]
    for name, c in d["clogs_growing"].items():
        keep = [i for i, h in enumerate(c["hours"])
                if h >= MIN_HOURS_AT_LENGTH and c["per_hour"][i] is not None]
        ax.plot([c["length_bl"][i] + 0.5 for i in keep], [c["per_hour"][i] for i in keep], "-",
                color=common.POLICY_COLORS[name], label=f"{common.POLICY_LABELS[name]}, growing")
    for name, rows in d["clogs_fixed"].items():
        ax.errorbar([r["length_bl"] for r in rows], [r["per_hour"]["mean"] for r in rows],
                    yerr=[r["per_hour"]["ci95"] for r in rows], fmt="o", ms=4, capsize=2,
                    color=common.POLICY_COLORS[name], label=f"{common.POLICY_LABELS[name]}, fixed")
    _label(ax, "tunnel length (BL)", f"clogs (>= {d['clog_size']} robots) begun per hour",
           "C. clog frequency against tunnel length")
    ax = axes[1, 1]
    names = list(d["time_lost"])
    bottom = np.zeros(len(names))
    for a in Activity:
        v = np.array([d["time_lost"][n]["activity_s"][a.name.lower()] for n in names]) / SECONDS_PER_HOUR
        ax.bar(range(len(names)), v, bottom=bottom, width=0.55, color=ACTIVITY_COLORS[a],
               label=a.name.lower())
        bottom += v
    gu = np.array([d["time_lost"][n]["give_up_trip_s"] for n in names]) / SECONDS_PER_HOUR
    ax.bar(np.arange(len(names)) + 0.38, gu, width=0.18, color="black", label="give-up trips (in tunnel)")
    ax.set_xticks(range(len(names)), [common.POLICY_LABELS[n] for n in names])
    _label(ax, None, "hours per robot", "D. where the time goes, per robot", loc="upper left",
           bbox_to_anchor=(1.0, 1.0))
    common.save_plot(fig, path,
                     f"Diagnostics: {data['params']['n_robots']} robots x {data['trials']} trials x "
                     f"{data['hours']:g} h per protocol, seed {data['seed']}", fontsize=10)


def main(cfg: Config) -> dict[str, Any]:
    """Evaluate (or reuse) the protocols and the sweeps, write diagnostics.png and .json; returns the JSON."""
    def annotate(data: dict[str, Any]) -> list[str]:
        data["table"] = table(data["data"])
        return [data["table"]]

    def analyse(params: Any, results: dict[str, Any]) -> tuple[dict[str, Any], list[Any]]:
        return diagnostics(cfg, params, results), []

    return common.paper_figure(cfg, "fig_diagnostics", PROTOCOLS, FIGURE, DATA, analyse, plot, annotate)


if __name__ == "__main__":
    common.run_main(main, common.parse_config(Config, __doc__))
