"""Fig. 5: the Adaptive rule's per-robot length estimate L(k), P_r and P_e against time.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python experiments/fig5_adaptive_traces.py --out runs/fig5
    python experiments/fig5_adaptive_traces.py --quick --out /tmp/fig5      # seconds
    python experiments/fig5_adaptive_traces.py --adaptive eta=0.3 --adaptive xi=0.1

The paper (Fig. 5, §4) shows, for one trial of the Adaptive rule, (A) each robot's
estimate L(k) of the tunnel length (Eq. 3, dashed; robots A red, B blue, C yellow)
with the true length (solid black), (B) each robot's reversal probability P_r (Eq. 1),
(C) each robot's entrance probability P_e (Eq. 2), which starts equal and spreads as
the tunnel grows. Here the Adaptive rule runs ``trials`` trials; the three panels show
**the median-mass trial** (the trial whose final excavated mass is the median; for an
even number of trials the lower of the two middle ones), recorded every
``record_every`` s (the controller updates its values when a robot is back home, so
they lag the grab by the trip out). Panel B also draws Eq. 1 of the true length for
reference. Finding 8 is measured over all trials (``findings.finding_8``). The
evaluation settings default to those of fig6 so the in-process cache serves both.

Writes into ``--out``: ``fig5.png`` and ``fig5.json`` (config, seed, model parameters,
the traces of the trial shown, finding 8).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tunnel_marl.evaluation import findings
from tunnel_marl.evaluation.evaluate import EvalResult
from tunnel_marl.experiments import common

FIGURE = "fig5.png"
DATA = "fig5.json"
ROBOT_COLORS = ("tab:red", "tab:blue", "gold", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:cyan")
"""Colour of robot A, B, C, ... (the paper's red, blue, yellow first)."""
TRACES = (("length_estimate", "A. estimated tunnel length L(k)", "tunnel length (BL)"),
          ("p_reverse", "B. reversal probability P_r", "P_r"),
          ("p_enter", "C. entrance probability P_e", "P_e"))
"""(trace name, panel title, y label) of the three panels."""


@dataclass
class Config(common.PaperFigureConfig):
    """Settings of the Fig. 5 run: Adaptive trials as in fig6; finding 8 is measured over all
    of them and the median-mass trial is drawn."""

    out: str = "runs/fig5"
    """Output directory for fig5.png and fig5.json (created if needed)."""


def median_mass_trial(result: EvalResult) -> int:
    """Index of the trial with the median final mass (the lower middle one for an even count)."""
    order = np.argsort(result.mass_g, kind="stable")
    return int(order[(order.size - 1) // 2])


def eq1(length: np.ndarray, alpha: float, L0: float) -> np.ndarray:
    """Eq. 1 of a length L: P_r = alpha sqrt(L0 / (L0 + dL)) with dL = max(L - L0, 0) (Eq. 4)."""
    delta = np.maximum(np.asarray(length, np.float64) - L0, 0.0)   # Eq. 4
    return alpha * np.sqrt(L0 / (L0 + delta))                       # Eq. 1


def traces(result: EvalResult, alpha: float, L0: float) -> dict[str, Any]:
    """The plotted numbers: the median-mass trial's true length and per-robot traces ((N, T) lists)."""
    if result.traces is None:
        raise ValueError("fig5 needs an Adaptive evaluation with traces")
    k = median_mass_trial(result)
    out: dict[str, Any] = {
        "trial": k, "trial_choice": "median final mass (lower middle one for an even count)",
        "trial_mass_g": float(result.mass_g[k]), "trial_length_bl": float(result.tunnel_length_bl[k]),
        "time_h": common.time_hours(result), "true_length_bl": result.length[k],
        "eq1_of_true_length": eq1(result.length[k], alpha, L0), "eq1": {"alpha": alpha, "L0": L0},
    }
    for name, _, _ in TRACES:
        out[name] = result.traces[name][k].T        # (N, T): one row per robot
    return out


def plot(data: dict[str, Any], path: Path) -> None:
    """Three panels against time: L(k) with the true length, P_r with Eq. 1, P_e; one colour per robot."""
    plt = common.pyplot()
    d = data["data"]
    t = np.asarray(d["time_h"])
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for ax, (name, title, ylabel) in zip(axes, TRACES, strict=True):
        for i, row in enumerate(d[name]):
            ax.plot(t, row, ls="--", lw=1.4, color=ROBOT_COLORS[i % len(ROBOT_COLORS)],
                    label=f"robot {chr(ord('A') + i) if i < 26 else i}", drawstyle="steps-post")
        ax.set_title(title, fontsize=10, loc="left")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].plot(t, d["true_length_bl"], color="black", lw=1.8, label="true length", drawstyle="steps-post")
    axes[1].plot(t, d["eq1_of_true_length"], color="black", lw=1.0, ls=":", drawstyle="steps-post",
                 label=f"Eq. 1 of the true length (alpha = {d['eq1']['alpha']:g})")
    axes[1].set_ylim(0.0, max(0.65, d["eq1"]["alpha"] + 0.05))
    axes[2].set_ylim(0.0, 1.05)
    for ax in axes:
        ax.legend(loc="best", fontsize=8, ncol=2)
    axes[-1].set_xlabel("time (h)")
    common.save_plot(fig, path,
                     f"Fig. 5: Adaptive rule, trial index {d['trial']} of {data['trials']} (median mass, "
                     f"{d['trial_mass_g']:.0f} g), {data['params']['n_robots']} robots, seed {data['seed']}",
                     fontsize=10)


def main(cfg: Config) -> dict[str, Any]:
    """Evaluate the Adaptive rule (or reuse the cache), write fig5.png and fig5.json; returns the JSON."""
    policy = common.adaptive_policy(cfg.adaptive)

    def analyse(params: Any, results: dict[str, EvalResult]) -> tuple[dict[str, Any], list[Any]]:
        result = results["adaptive"]
        measured = [findings.finding_8(result, alpha=policy.alpha, L0=policy.L0)]
        return traces(result, policy.alpha, policy.L0), measured

    return common.paper_figure(cfg, "fig5_adaptive_traces", ("adaptive",), FIGURE, DATA, analyse, plot)


if __name__ == "__main__":
    common.run_main(main, common.parse_config(Config, __doc__))
