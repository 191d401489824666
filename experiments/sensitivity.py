"""Sensitivity of the findings to eta, xi, alpha, the collision costs and the number of robots.

One parameter at a time is moved away from the calibrated defaults (eta and xi halved and
doubled, a value the range [0, 1] would clip to the default's left out, alpha 0.4 and 0.8, the
jam exponent -1 and +1, no and twice the pellet loss in collisions when the defaults have it (a
loss of 0.1 when they do not), no and half the push at the face, a contact decision once per
contact or after every failed attempt (the other of the defaults' choice), identical robots
when the defaults have unequal ones, 2 and 5 robots); for each variant Active, Reversal and
Adaptive run on the same seeds and findings 1-6 are checked by the report's own functions
(``experiments/findings.py``). Writes ``sensitivity.md`` (the table), ``sensitivity.json`` and
``sensitivity.png``.

    python experiments/sensitivity.py --out runs/sensitivity
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from tunnel_marl._version import provenance
from tunnel_marl.evaluation import findings as F
from tunnel_marl.experiments import common
from tunnel_marl.model.overrides import params_from_overrides
from tunnel_marl.model.params import make_params
from tunnel_marl.policies import Adaptive

FIGURE = "sensitivity.png"


@dataclass
class Config(common.RunsOnConfig):
    """Settings of the sensitivity run."""

    out: str = "runs/sensitivity"
    """Output directory for sensitivity.md, sensitivity.json and sensitivity.png."""
    seed: int = 0
    """Seed of every evaluation (all variants see the same seeds)."""
    trials: int = 20
    """Trials per protocol per variant."""
    robots: int = 3
    """Number of robots of the baseline (the robot-count variants replace it)."""
    params: dict[str, float] = field(default_factory=dict)
    """Model parameter overrides of the baseline."""
    workers: int = 2
    """Variants measured at once, one process each (1: all in this process; on Ray always 1, Ray
    spreading each variant's trials)."""
    progress: bool = True
    """Show progress bars."""

    QUICK: ClassVar[dict[str, Any]] = {"trials": 3, "hours": 0.5, "workers": 1}
    """A smoke run of a few seconds."""


def variants(cfg: Config) -> list[tuple[str, dict[str, Any], dict[str, float]]]:
    """(label, model overrides, Adaptive kwargs) of each variant, the baseline first."""
    base = Adaptive()
    model = make_params(**cfg.params)
    jam = model.jam_exponent
    out: list[tuple[str, dict[str, Any], dict[str, float]]] = [("baseline", {}, {})]
    for name, value in (("eta", base.eta), ("xi", base.xi)):
        for f in (0.5, 2.0):
            moved = min(value * f, 1.0)
            if moved != value:      # eta = 1 doubled is eta = 1, the baseline again
                out.append((f"{name} x{f:g}", {}, {name: moved}))
    for a in (0.4, 0.8):
        out.append((f"alpha {a:g}", {}, {"alpha": a}))
    for d in (-1.0, 1.0):
        out.append((f"jam exponent {max(jam + d, 0.0):g}", {"jam_exponent": max(jam + d, 0.0)}, {}))
    if model.drop_prob > 0.0:   # what the pellet loss in collisions contributes
        out.append(("no pellet loss", {"drop_prob": 0.0}, {}))
        out.append(("pellet loss x2", {"drop_prob": min(2.0 * model.drop_prob, 1.0)}, {}))
    else:                       # what a small pellet loss would change
        out.append(("pellet loss 0.1", {"drop_prob": 0.1}, {}))
    if model.face_push > 0.0:   # what the queue's pushing at the face contributes
        out.append(("no push at the face", {"face_push": 0.0}, {}))
        out.append(("push at the face x0.5", {"face_push": 0.5 * model.face_push}, {}))
    once = model.one_decision_per_contact   # P_r per contact, or again after every failed attempt
    out.append(("asked once per contact" if not once else "asked after every failed attempt",
                {"one_decision_per_contact": not once}, {}))
    if model.speed_spread > 0.0:
        out.append(("identical robots", {"speed_spread": 0.0}, {}))
    for n in (2, 5):
        out.append((f"{n} robots", {"n_robots": n}, {}))
    return out


COLUMNS = (("mass_active_g", "Active (g)", 0), ("mass_reversal_g", "Reversal (g)", 0),
           ("mass_adaptive_g", "Adaptive (g)", 0), ("contact_active", "contact Act", 2),
           ("contact_reversal", "contact Rev", 2), ("contact_adaptive", "contact Ada", 2),
           ("outside_adaptive", "outside Ada", 2), ("gini_reversal", "Gini Rev", 3),
           ("gini_adaptive_last_hour", "Gini Ada (last h)", 3))


def main(cfg: Config) -> dict[str, Any]:
    started = time.time()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = common.map_in_processes(measure, [(cfg, v) for v in variants(cfg)], common.local_workers(cfg),
                                   "sensitivity variants", cfg.progress)
    text = render(cfg, rows)
    common.write_text_atomic(out / "sensitivity.md", text)
    plot(rows, out / FIGURE)
    data = common.jsonable({"figure": FIGURE, "script": "sensitivity", **provenance(), "config": _asdict(cfg),
                            "seed": cfg.seed, "rows": rows, "table": text, "findings": [],
                            "wall_time_s": time.time() - started})
    common.write_json_atomic(out / "sensitivity.json", data)
    return data


def measure(job: tuple[Config, tuple[str, dict[str, Any], dict[str, float]]]) -> dict[str, Any]:
    """One variant's row: Active, Reversal and Adaptive on its parameters, scored for findings 1-6."""
    cfg, (label, model, adaptive) = job
    model = dict(model)
    robots = int(model.pop("n_robots", cfg.robots))
    params = params_from_overrides({**cfg.params, **model},
                                   set_by=common.script_options(dataclasses.replace(cfg, robots=robots)))
    results = common.evaluate_policies(params, cfg.trials, cfg.seed, adaptive_kwargs=adaptive or None,
                                        record_every=300.0, progress=False, backend=cfg.backend)
    measured = F.protocol_measures(results)
    checked = F.protocol_findings(results)
    return {"variant": label, "model": {"n_robots": robots, **model}, "adaptive": adaptive,
            "measured": measured, "findings": F.as_dicts(checked),
            "holds": [str(m.finding.id) for m in checked if m.holds]}


def _asdict(cfg: Config) -> dict[str, Any]:
    return common.config_dict(cfg)


def render(cfg: Config, rows: list[dict[str, Any]]) -> str:
    head = "| variant | " + " | ".join(t for _, t, _ in COLUMNS) + " | findings holding |"
    sep = "|---|" + "---:|" * len(COLUMNS) + "---|"
    lines = [f"Sensitivity: {cfg.trials} trials x {cfg.hours:g} h per protocol per variant, seed {cfg.seed}; "
             "means over trials. The last column lists the findings (1-6) that hold, by the report's "
             "checks.", "", head, sep]
    for r in rows:
        cells = [f"{r['measured'][k]:.{d}f}" for k, _, d in COLUMNS]
        lines.append(f"| {r['variant']} | " + " | ".join(cells) + f" | {', '.join(r['holds']) or 'none'} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    plt = common.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    labels = [r["variant"] for r in rows]
    x = np.arange(len(rows))
    for p, color in (("active", "tab:blue"), ("reversal", "tab:orange"), ("adaptive", "tab:green")):
        axes[0].plot(x, [r["measured"][f"mass_{p}_g"] for r in rows], "o-", color=color, label=p)
        axes[1].plot(x, [r["measured"][f"contact_{p}"] for r in rows], "o-", color=color, label=p)
    axes[0].set_ylabel("excavated mass at the end (g)")
    axes[1].set_ylabel("fraction of in-tunnel time in contact")
    for ax in axes:
        ax.set_xticks(x, labels, rotation=45, ha="right")
        ax.grid(alpha=0.3)
        ax.legend()
    common.save_plot(fig, path, "One parameter at a time, away from the defaults")


if __name__ == "__main__":
    common.run_main(main, common.parse_config(Config, __doc__))
