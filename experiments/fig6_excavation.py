"""Fig. 6: excavated mass against time for the Active, Reversal and Adaptive controllers.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python experiments/fig6_excavation.py --out runs/fig6
    python experiments/fig6_excavation.py --quick --out /tmp/fig6      # seconds
    python -m tunnel_marl.experiments.fig6_excavation --trials 400 --param jam_exponent=2

The paper (Fig. 6, §4) shows three 3 h trials per protocol: (A) the individual trials,
(B) their mean with a ±1 sd band; all protocols dig alike while the tunnel is short and
diverge as it grows, Adaptive ending highest. Here every protocol runs ``trials``
simulated trials with the same seed (common random numbers) on a growing tunnel, and
the figure has three panels: (A) ``single_trials`` individual trials per protocol (the
first ones of the seed, thin lines), (B) the mean over all trials with a ±1 sd band
(sd over trials, ddof = 1), (C) the mean true tunnel length (±1 sd).

Writes into ``--out``: ``fig6.png`` and ``fig6.json`` (config, seed, model parameters,
the plotted series and findings 1-3 of ``tunnel_marl/evaluation/findings.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tunnel_marl.evaluation import findings
from tunnel_marl.evaluation.evaluate import EvalResult
from tunnel_marl.experiments import common

FIGURE = "fig6.png"
DATA = "fig6.json"
PROTOCOLS = common.PROTOCOLS


@dataclass
class Config(common.PaperFigureConfig):
    """Settings of the Fig. 6 run."""

    out: str = "runs/fig6"
    """Output directory for fig6.png and fig6.json (created if needed)."""
    single_trials: int = 3
    """Individual trials drawn per protocol in panel A (trials 0, 1, ...; at most ``trials``)."""


def series(results: dict[str, EvalResult], single_trials: int) -> dict[str, Any]:
    """The plotted numbers: per protocol, mean/sd of mass and length over trials and the single trials."""
    first = next(iter(results.values()))
    out: dict[str, Any] = {"time_h": common.time_hours(first), "band": "±1 sd over trials (ddof = 1)",
                           "protocols": {}}
    for name, r in results.items():
        ddof = 1 if r.num_trials > 1 else 0
        shown = list(range(min(single_trials, r.num_trials)))
        out["protocols"][name] = {
            "mass_mean_g": r.mass.mean(axis=0),
            "mass_sd_g": r.mass.std(axis=0, ddof=ddof),
            "length_mean_bl": r.length.mean(axis=0),
            "length_sd_bl": r.length.std(axis=0, ddof=ddof),
            "single_trials": shown,
            "single_mass_g": r.mass[shown],
            "single_length_bl": r.length[shown],
        }
    return out


def plot(data: dict[str, Any], path: Path) -> None:
    """Three panels: single trials, mean ± 1 sd of the mass, mean ± 1 sd of the true length."""
    plt = common.pyplot()
    d = data["data"]
    t = np.asarray(d["time_h"])
    fig, (ax_a, ax_b, ax_c) = plt.subplots(1, 3, figsize=(15, 4.6))
    for name, s in d["protocols"].items():
        color, label = common.POLICY_COLORS[name], common.POLICY_LABELS[name]
        for i in range(len(s["single_trials"])):
            ax_a.plot(t, s["single_mass_g"][i], color=color, lw=0.9, alpha=0.85,
                      label=label if i == 0 else None)
        for ax, key, unit in ((ax_b, "mass", "g"), (ax_c, "length", "bl")):
            mean, sd = np.asarray(s[f"{key}_mean_{unit}"]), np.asarray(s[f"{key}_sd_{unit}"])
            ax.plot(t, mean, color=color, lw=1.8, label=label)
            ax.fill_between(t, mean - sd, mean + sd, color=color, alpha=0.2, linewidth=0)
    shown = next(iter(d["protocols"].values()))["single_trials"]
    ax_a.set_title(f"A. individual trials ({', '.join(map(str, shown))})")
    ax_b.set_title(f"B. mean ± 1 sd over {data['trials']} trials")
    ax_c.set_title("C. true tunnel length, mean ± 1 sd")
    ax_c.axhline(10.0, color="black", lw=0.8, ls=":", label="10 BL (Fig. 4C, 2700 g)")
    for ax, ylabel in ((ax_a, "excavated mass (g)"), (ax_b, "excavated mass (g)"),
                       (ax_c, "tunnel length (BL)")):
        ax.set_xlabel("time (h)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    common.save_plot(fig, path,
                     f"Fig. 6: excavated pellets vs time, {data['params']['n_robots']} robots, "
                     f"{data['trials']} trials x {data['hours']:g} h per protocol, seed {data['seed']}",
                     fontsize=11)


def main(cfg: Config) -> dict[str, Any]:
    """Evaluate the three protocols (or reuse the cache), write fig6.png and fig6.json; returns the JSON."""
    def analyse(params: Any, results: dict[str, EvalResult]) -> tuple[dict[str, Any], list[Any]]:
        measured = [findings.finding_1(results), findings.finding_2(results), findings.finding_3(results)]
        return series(results, cfg.single_trials), measured

    return common.paper_figure(cfg, "fig6_excavation", PROTOCOLS, FIGURE, DATA, analyse, plot)


if __name__ == "__main__":
    common.run_main(main, common.parse_config(Config, __doc__))
