"""Fig. 9: Lorenz curves of the workload (trips per robot) in each hour, Reversal vs Adaptive.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python experiments/fig9_workload.py --out runs/fig9
    python experiments/fig9_workload.py --quick --out /tmp/fig9      # seconds

The paper (Fig. 9, §4) draws, for the Reversal and the Adaptive protocol, the Lorenz
curve of the trips the robots took into the tunnel in each 1 h "epoch" of its 3 h trials
(1 h red, 2 h blue, 3 h green, the line of equality black): Reversal stays equal
(Gini ~0.06), Adaptive becomes unequal as the tunnel grows (Gini ~0.3). Here the
workload of hour h is ``EvalResult.trips_per_hour[:, h]`` (trips started in
[h, h + 1) h; the last window is partial when ``hours`` is not whole) and each curve is
the **mean Lorenz curve over trials**: the Lorenz curve of every trial (its robots
sorted by their own trips of that hour), averaged point by point. The Gini coefficient
is linear in the curve (G = 1 - 2 x area under it), so the Gini of the drawn curve equals
the mean per-trial Gini shown in the legend. The evaluation settings default to those
of fig6 so the in-process cache serves both.

Writes into ``--out``: ``fig9.png`` and ``fig9.json`` (config, seed, model parameters,
the curves, the per-trial Gini of every hour and finding 6).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tunnel_marl.evaluation import findings
from tunnel_marl.evaluation.evaluate import EvalResult
from tunnel_marl.evaluation.metrics import lorenz_curve, mean_ci95
from tunnel_marl.experiments import common
from tunnel_marl.util.units import SECONDS_PER_HOUR

FIGURE = "fig9.png"
DATA = "fig9.json"
PROTOCOLS = ("reversal", "adaptive")
HOUR_COLORS = ("red", "blue", "green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")
"""Colour of the curve of hour 1, 2, 3, ... (the paper's red, blue, green first)."""
CURVE = ("mean Lorenz curve over trials (each trial's robots sorted by that hour's trips, then averaged "
         "point by point); its Gini equals the mean per-trial Gini")


@dataclass
class Config(common.PaperFigureConfig):
    """Settings of the Fig. 9 run (as fig6): one Lorenz curve per started hour, the curves and
    Gini are means over the trials."""

    out: str = "runs/fig9"
    """Output directory for fig9.png and fig9.json (created if needed)."""


def workload(results: dict[str, EvalResult]) -> dict[str, Any]:
    """The plotted numbers: per protocol and hour, the mean Lorenz curve and the Gini over trials."""
    n = next(iter(results.values())).n_robots
    pop, _ = lorenz_curve(np.zeros(n))
    out: dict[str, Any] = {"curve": CURVE, "workload": "trips started (entries into the tunnel) per robot",
                           "population_fraction": pop, "protocols": {}}
    for name, r in results.items():
        hours = []
        for h in range(r.trips_per_hour.shape[1]):
            _, work = lorenz_curve(r.trips_per_hour[:, h])          # (K, N + 1)
            g = r.gini_trips_per_hour[:, h]
            m, half = mean_ci95(g)
            hours.append({
                "hour": h + 1,
                "window_h": [float(r.hour_edges[h] / SECONDS_PER_HOUR),
                             float(r.hour_edges[h + 1] / SECONDS_PER_HOUR)],
                "work_fraction_mean": work.mean(axis=0),
                "gini_mean": m, "gini_ci95": half, "gini_per_trial": g,
                "trips_per_robot_mean": r.trips_per_hour[:, h].mean(),
            })
        out["protocols"][name] = {"hours": hours}
    return out


def plot(data: dict[str, Any], path: Path) -> None:
    """One panel per protocol: the mean Lorenz curve of each hour and the line of equality."""
    plt = common.pyplot()
    d = data["data"]
    pop = np.asarray(d["population_fraction"])
    fig, axes = plt.subplots(1, len(d["protocols"]), figsize=(5.2 * len(d["protocols"]), 5.0), squeeze=False)
    for ax, (name, p) in zip(axes[0], d["protocols"].items(), strict=True):
        ax.plot([0, 1], [0, 1], color="black", lw=1.5, label="line of equality")
        for i, hour in enumerate(p["hours"]):
            lo, hi = hour["window_h"]
            ci = hour["gini_ci95"]
            g = f"G = {hour['gini_mean']:.3f}" + (f" ± {ci:.3f}" if ci is not None else "")
            ax.plot(pop, hour["work_fraction_mean"], "o-", color=HOUR_COLORS[i % len(HOUR_COLORS)], lw=1.6,
                    ms=4, label=f"hour {hour['hour']} ({lo:g}-{hi:g} h): {g}")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_aspect("equal")
        ax.set_xlabel("cumulative fraction of robots (fewest trips first)")
        ax.set_ylabel("cumulative fraction of trips")
        ax.set_title(f"{common.POLICY_LABELS[name]}: mean Lorenz curve over {data['trials']} trials",
                     fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8, title="Gini: mean ± 95% CI", title_fontsize=8)
    common.save_plot(fig, path,
                     f"Fig. 9: workload (trips per robot) per hour, {data['params']['n_robots']} robots, "
                     f"{data['trials']} trials x {data['hours']:g} h, seed {data['seed']}", fontsize=10)


def main(cfg: Config) -> dict[str, Any]:
    """Evaluate Reversal and Adaptive (or reuse the cache), write fig9.png and fig9.json; returns the JSON."""
    def analyse(params: Any, results: dict[str, EvalResult]) -> tuple[dict[str, Any], list[Any]]:
        measured = [findings.finding_6(results)]
        return workload(results), measured

    return common.paper_figure(cfg, "fig9_workload", PROTOCOLS, FIGURE, DATA, analyse, plot)


if __name__ == "__main__":
    common.run_main(main, common.parse_config(Config, __doc__))
