"""Fig. 8: each robot's time budget (outside the tunnel; in contact while in it) per protocol.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python experiments/fig8_time_budget.py --out runs/fig8
    python experiments/fig8_time_budget.py --quick --out /tmp/fig8      # seconds

The paper (Fig. 8, §4) box-plots, per protocol, each robot's (A) fraction of time spent
outside the tunnel (resting and deposition areas) and (B) fraction of its in-tunnel
time spent in contact with another robot: boxes from the 25th to the 75th percentile,
whiskers from the minimum to the maximum, the median as a line, the mean as x, and the
data points. Here one data point is one robot of one trial (``trials x robots`` points
per box; the points are jittered horizontally, the jitter drawn from ``seed``):
``EvalResult.fraction_outside`` and ``EvalResult.fraction_contact``. The evaluation
settings default to those of fig6 so the in-process cache serves both.

Writes into ``--out``: ``fig8.png`` and ``fig8.json`` (config, seed, model parameters,
every robot's fractions, the box statistics, findings 4 and 5).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tunnel_marl.evaluation import findings
from tunnel_marl.evaluation.evaluate import EvalResult
from tunnel_marl.experiments import common

FIGURE = "fig8.png"
DATA = "fig8.json"
PROTOCOLS = common.PROTOCOLS
MEASURES = (("fraction_outside", "A. time outside the tunnel (resting + deposit)",
             "time outside the tunnel (% of trial time)"),
            ("fraction_contact", "B. time in contact while in the tunnel",
             "time in robot-robot contact (% of in-tunnel time)"))
"""(EvalResult field, panel title, y label) of the two panels."""


@dataclass
class Config(common.PaperFigureConfig):
    """Settings of the Fig. 8 run (as fig6): every robot of every trial is a box-plot point, and
    the seed also seeds the jitter of the points."""

    out: str = "runs/fig8"
    """Output directory for fig8.png and fig8.json (created if needed)."""


def box_stats(values: np.ndarray) -> dict[str, float]:
    """What a box shows: min, 25th percentile, median, 75th percentile, max and mean of all values."""
    v = np.asarray(values, np.float64).ravel()
    q25, med, q75 = np.percentile(v, [25.0, 50.0, 75.0])
    return {"n": int(v.size), "min": float(v.min()), "q25": float(q25), "median": float(med),
            "q75": float(q75), "max": float(v.max()), "mean": float(v.mean())}


def budget(results: dict[str, EvalResult]) -> dict[str, Any]:
    """The plotted numbers: per measure and protocol, every robot's fraction (K, N) and the box statistics."""
    out: dict[str, Any] = {"points": "one per robot per trial, (trials, robots) nested lists", "measures": {}}
    for key, _, _ in MEASURES:
        out["measures"][key] = {name: {"per_robot": getattr(r, key), "box": box_stats(getattr(r, key))}
                                for name, r in results.items()}
    return out


def plot(data: dict[str, Any], path: Path, seed: int) -> None:
    """Two panels of box plots (whiskers min-max, x for the mean) with every robot's point jittered."""
    plt = common.pyplot()
    rng = np.random.default_rng(seed)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    for ax, (key, title, ylabel) in zip(axes, MEASURES, strict=True):
        per_protocol = data["data"]["measures"][key]
        names = list(per_protocol)
        values = [100.0 * np.asarray(per_protocol[n]["per_robot"], np.float64).ravel() for n in names]
        box = ax.boxplot(values, whis=(0, 100), showmeans=True, widths=0.5, patch_artist=True,
                         medianprops={"color": "black", "lw": 1.5},
                         meanprops={"marker": "x", "markeredgecolor": "black", "markersize": 9, "mew": 2})
        for patch, name in zip(box["boxes"], names, strict=True):
            patch.set_facecolor(common.POLICY_COLORS[name])
            patch.set_alpha(0.35)
        for i, (name, v) in enumerate(zip(names, values, strict=True), start=1):
            x = i + rng.uniform(-0.18, 0.18, v.size)
            ax.scatter(x, v, s=7, facecolors="none", edgecolors=common.POLICY_COLORS[name], linewidths=0.5,
                       alpha=0.5, zorder=3)
        ax.set_xticks(range(1, len(names) + 1), [common.POLICY_LABELS[n] for n in names])
        ax.set_xlabel("protocol")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    handles = [plt.Line2D([], [], color="black", lw=1.5, label="median"),
               plt.Line2D([], [], color="black", marker="x", ls="none", mew=2, label="mean"),
               plt.Line2D([], [], color="gray", marker="o", mfc="none", ls="none",
                          label="one robot of one trial")]
    axes[1].legend(handles=handles, loc="upper right", fontsize=8)
    common.save_plot(fig, path,
                     f"Fig. 8: time budget per robot, {data['params']['n_robots']} robots x "
                     f"{data['trials']} trials x {data['hours']:g} h (box 25-75%, whiskers min-max), "
                     f"seed {data['seed']}", fontsize=10)


def main(cfg: Config) -> dict[str, Any]:
    """Evaluate the three protocols (or reuse the cache), write fig8.png and fig8.json; returns the JSON."""
    def analyse(params: Any, results: dict[str, EvalResult]) -> tuple[dict[str, Any], list[Any]]:
        measured = [findings.finding_4(results), findings.finding_5(results)]
        return budget(results), measured

    return common.paper_figure(cfg, "fig8_time_budget", PROTOCOLS, FIGURE, DATA, analyse,
                                  lambda data, path: plot(data, path, cfg.seed))


if __name__ == "__main__":
    common.run_main(main, common.parse_config(Config, __doc__))
