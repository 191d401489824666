"""Why the misses: the measured trade-off behind each finding the defaults do not reproduce.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python experiments/misses.py --out runs/misses
    python experiments/misses.py --quick --out /tmp/misses   # seconds

Each variant moves the defaults along one trade-off: the collision costs behind finding 7
(no or more push at the face, a decision after every failed attempt, dearer maneuvers, pellet
loss), longer rests for finding 5 (Adaptive robots rest twice as long, so fewer are in the tunnel
at once; T_r is the paper's 60 s, so this variant leaves the paper), longer home maneuvers for
finding 4 (more time outside), slower robots for finding 2 (a tunnel that stays short longer). Every
variant runs Active, Reversal and Adaptive on growing tunnels, scored with the report's
own tests of findings 1-6 (``findings.protocol_findings``), and the collision-cost
variants also run a small fixed-length sweep scored with finding 7's test
(``findings.finding_7`` on ``sweep_lengths`` x ``sweep_p``). Nothing is concluded by hand:
for each finding the defaults miss, :func:`explain` lists the variants in which it holds
and the findings the defaults hold that each of them loses.

Writes into ``--out``: ``misses.png`` (which findings hold in which variant),
``misses.json`` (config, every variant's parameters, measures and holds, the
explanations) and ``misses.md`` (the table and the explanations).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from tunnel_marl._version import provenance
from tunnel_marl.evaluation import findings
from tunnel_marl.experiments import calibrate, common
from tunnel_marl.experiments import fig3a_reversal_sweep as fig3a
from tunnel_marl.model.params import TunnelParams, make_params

FIGURE = "misses.png"
DATA = "misses.json"
TABLE = "misses.md"
FINDING_IDS = tuple(range(1, 8))   # findings 1-7 (8 is the Adaptive rule's traces, not a trade-off)


@dataclass
class Config(common.RunsOnConfig):
    """Settings of the trade-off runs."""

    out: str = "runs/misses"
    """Output directory for misses.png, misses.json and misses.md (created if needed)."""
    seed: int = 0
    """Seed of every evaluation (all variants see the same seeds)."""
    trials: int = 100
    """Trials per protocol per variant on the growing tunnel. Finding 1's test needs about 100
    to separate Adaptive from Reversal at the defaults (with 20 it does not)."""
    hours: float = 3.0
    """Length of each growing-tunnel trial, hours."""
    sweep_trials: int = 200
    """Trials per (length, P_r) cell of the fixed-length sweep of the collision-cost variants: the
    report's Fig. 3A count, so that a variant's finding 7 is measured as the report measures it."""
    sweep_hours: float = 1.0
    """Length of each fixed-length trial, hours."""
    sweep_lengths: tuple[float, ...] = (2.0, 3.0, 5.0, 8.0, 12.0, 15.0)
    """Fixed tunnel lengths of the sweep, BL (finding 7's test needs >= 4: it compares the two
    shortest with the two longest, and the slopes up to and beyond 5 BL)."""
    sweep_p: tuple[float, ...] = (0.0, 0.5, 1.0)
    """Reversal probabilities of the sweep."""
    slower: float = 1.75
    """The finding-2 variant runs every robot this many times slower (speeds divided, maneuver
    and dig durations multiplied, each kept in its calibration range)."""
    params: dict[str, Any] = field(default_factory=dict)
    """Model parameter overrides of the defaults (``--param name=value``)."""
    workers: int = 2
    """Variants measured at once, one process each (1: all in this process; on Ray always 1, Ray
    spreading each variant's trials)."""
    progress: bool = True
    """Show progress bars."""

    QUICK: ClassVar[dict[str, Any]] = {"trials": 3, "hours": 0.5, "sweep_trials": 2, "sweep_hours": 0.1,
                                       "workers": 1}
    """A smoke run of a few seconds."""


@dataclass(frozen=True)
class Variant:
    """One parameter set: its label, the missed finding it is aimed at, its overrides."""

    label: str
    aims_at: int | None
    """The finding the variant moves towards (None: the defaults)."""
    model: dict[str, Any]
    """Model parameter overrides on top of ``Config.params``."""
    sweep: bool
    """Also run the fixed-length sweep (finding 7)."""
    departs: str = ""
    """Where the variant leaves what the paper states ("": nowhere it states): why a variant
    that holds more findings is not the defaults."""


def check(cfg: Config) -> None:
    """Raise ValueError naming the first setting of ``cfg`` the runs cannot use."""
    for name in ("trials", "sweep_trials", "robots"):   # workers: checked by map_in_processes
        value = getattr(cfg, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    for name in ("hours", "sweep_hours", "slower"):
        value = getattr(cfg, name)
        if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    if len(cfg.sweep_lengths) < 4:
        raise ValueError(f"sweep_lengths needs >= 4 lengths (finding 7 compares the two shortest with the "
                         f"two longest), got {tuple(cfg.sweep_lengths)}")
    if len(cfg.sweep_p) < 2:
        raise ValueError(f"sweep_p needs >= 2 reversal probabilities, got {tuple(cfg.sweep_p)}")
    if not all(0.0 <= float(p) <= 1.0 for p in cfg.sweep_p):
        raise ValueError(f"sweep_p must hold probabilities in [0, 1], got {tuple(cfg.sweep_p)}")


TIME_FIELDS = ("dig_time", "exit_face_time", "dump_time", "exit_home_time", "turn_time", "contact_time")
"""The durations a time scale divides (the rest time T_r = 60 s and the 3 h trial are the paper's)."""


def rescaled(model: dict[str, float], scale: float) -> dict[str, float]:
    """``model`` run ``scale`` times faster: speeds multiplied and the durations of ``TIME_FIELDS``
    divided by ``scale``, each kept inside the calibration's searched range
    (``calibrate.MODEL_RANGES``), so no robot becomes faster, and no maneuver shorter, than a
    small wheeled robot allows."""
    out = dict(model)
    for name in TIME_FIELDS:
        out[name] = calibrate.in_range(name, float(model[name]) / scale)
    for name in ("speed_in", "speed_out"):
        out[name] = calibrate.in_range("speed", float(model[name]) * scale)
    return out


def variants(cfg: Config) -> list[Variant]:
    """The defaults first, then the variants aimed at findings 7, 4 and 2."""
    base = make_params(**cfg.params)
    names = (*TIME_FIELDS, "speed_in", "speed_out")
    time_and_speed = {name: float(getattr(base, name)) for name in names}
    slower = rescaled(time_and_speed, 1.0 / cfg.slower)
    return [
        Variant("defaults", None, {}, True),
        # finding 7: what carries the trade-off: the queue's push at the face, one decision per
        # collision event, dearer maneuvers, or pellet loss
        Variant("no push at the face", 7, {"face_push": 0.0}, True),
        Variant("push at the face x1.5", 7, {"face_push": min(1.5 * base.face_push, 0.9)}, True),
        Variant("asked after every failed attempt", 7,
                {"one_decision_per_contact": not base.one_decision_per_contact}, True),
        Variant("maneuvers x2", 7,
                {"contact_time": calibrate.in_range("contact_time", 2.0 * base.contact_time)}, True),
        Variant("pellet loss 0.2", 7, {"drop_prob": 0.2}, True),
        # finding 5: less contact for Adaptive robots, which rest longer between trips
        Variant("Adaptive rests x2", 5, {"rest_time": 2.0 * base.rest_time}, False,
                f"T_r = {2.0 * base.rest_time:g} s, twice the paper's 1 minute of rest, §3"),
        # finding 4: more time outside the tunnel
        Variant("home maneuvers x5", 4, {"dump_time": 5.0 * base.dump_time,
                                         "exit_home_time": 5.0 * base.exit_home_time}, False),
        # finding 2: a tunnel that stays short for longer
        Variant(f"robots {cfg.slower:g}x slower", 2, {k: v for k, v in slower.items()
                                                       if v != time_and_speed[k]}, False),
    ]


def variant_params(cfg: Config, variant: Variant) -> TunnelParams:
    """Growing-tunnel parameters of a variant."""
    return make_params(**{**cfg.params, **variant.model, "n_robots": int(cfg.robots),
                          "trial_duration": float(cfg.hours) * 3600.0})


def sweep(cfg: Config, variant: Variant) -> findings.Measured:
    """Finding 7's test on the variant's small fixed-length sweep; its numbers also hold the mean
    rate of each P_r on the longest tunnel (``rate_mean_longest``, g/h)."""
    sweep_cfg = fig3a.Config(out=cfg.out, seed=cfg.seed, trials=cfg.sweep_trials, hours=cfg.sweep_hours,
                             robots=cfg.robots, lengths=tuple(cfg.sweep_lengths), p_grid=tuple(cfg.sweep_p),
                             params={**cfg.params, **variant.model}, progress=False, backend=cfg.backend)
    lengths, p_grid, rate = fig3a.run_sweep(sweep_cfg)
    f7 = findings.finding_7(lengths, p_grid, rate)
    f7.numbers["rate_mean_longest"] = rate[-1].mean(axis=1).tolist()
    return f7


def measure(cfg: Config, variant: Variant) -> dict[str, Any]:
    """One variant's row: its measures, each finding's value and whether it holds."""
    results = common.evaluate_policies(variant_params(cfg, variant), cfg.trials, cfg.seed,
                                        record_every=300.0, progress=False, backend=cfg.backend)
    measured = findings.protocol_measures(results)
    rows = findings.protocol_findings(results)
    measured["early_spread"] = next(m for m in rows if m.finding.id == 2).numbers["early_spread"]
    if variant.sweep:
        f7 = sweep(cfg, variant)
        rows.append(f7)
        measured["best_p_reverse"] = dict(zip(cfg.sweep_lengths, f7.numbers["best_p_reverse"].tolist(),
                                              strict=True))
        measured["rate_longest_g_per_h"] = f7.numbers["rate_mean_longest"]
    return {"variant": variant.label, "aims_at": variant.aims_at, "departs": variant.departs,
            "model": variant.model,
            "measured": measured, "holds": {m.finding.id: bool(m.holds) for m in rows},
            "values": {m.finding.id: m.value for m in rows}}


def measure_all(cfg: Config, chosen: list[Variant]) -> list[dict[str, Any]]:
    """The rows of ``chosen``, in order, measured ``cfg.workers`` at a time (:func:`common.local_workers`),
    with a progress bar."""
    return common.map_in_processes(_measure, [(cfg, v) for v in chosen], common.local_workers(cfg),
                                   "misses variants", cfg.progress)


def _measure(job: tuple[Config, Variant]) -> dict[str, Any]:
    return measure(*job)


def explain(rows: list[dict[str, Any]]) -> dict[int, str]:
    """For each finding the defaults miss: the variants aimed at it, whether it holds in each,
    and which findings held by the defaults each one loses; a variant that holds it with all of
    those is named with where it leaves the paper (``departs``). Built from ``rows`` only."""
    holds = [{int(f): bool(h) for f, h in r["holds"].items()} for r in rows]   # JSON keys are strings
    kept = [f for f, h in holds[0].items() if h]
    out = {}
    for fid in sorted(f for f, h in holds[0].items() if not h):
        parts = []
        for r, held in zip(rows[1:], holds[1:], strict=True):
            if fid not in held:
                continue
            lost = [f for f in kept if not held.get(f, True)]
            verdict = "holds" if held[fid] else "still misses"
            cost = f"loses {_ids(lost)}" if lost else "keeps every finding the defaults hold"
            if r["aims_at"] == fid or held[fid]:
                parts.append(f"{r['variant']}: finding {fid} {verdict}, and it {cost}")
        together = [r["variant"] + (f" ({r['departs']})" if r.get("departs") else "")
                    for r, held in zip(rows[1:], holds[1:], strict=True)
                    if held.get(fid) and all(held.get(f, True) for f in kept)]
        summary = (f"Holding finding {fid} together with every finding the defaults hold: "
                   + (", ".join(together) if together else "no variant") + ".")
        out[fid] = ("; ".join(parts) + ". " if parts else "No variant is aimed at it. ") + summary
    return out


def _ids(ids: list[int]) -> str:
    if len(ids) == 1:
        return f"finding {ids[0]}"
    return "findings " + ", ".join(str(i) for i in ids[:-1]) + f" and {ids[-1]}"


def _trio(measured: dict[str, Any], key: str, unit: str, digits: int) -> str:
    """``measured[key_<protocol><unit>]`` for Active, Reversal and Adaptive, slash-separated."""
    return " / ".join(f"{measured[f'{key}_{p}{unit}']:.{digits}f}" for p in calibrate.PROTOCOLS)


def render(cfg: Config, rows: list[dict[str, Any]], why: dict[int, str]) -> str:
    """misses.md: the table of measures and holds, then the explanations."""
    lengths = "/".join(f"{v:g}" for v in cfg.sweep_lengths)
    head = ("| variant | aimed at | Act / Rev / Ada (g) | spread at 0.5 h | Ada length (BL) | "
            "outside Act / Rev / Ada | contact Act / Rev / Ada | best P_r at " + lengths + " BL | "
            f"rate at {cfg.sweep_lengths[-1]:g} BL, P_r " + "/".join(f"{p:g}" for p in cfg.sweep_p)
            + " (g/h) | holds |")
    lines = [f"Trade-offs: {cfg.trials} trials x {cfg.hours:g} h per protocol per variant; fixed-length "
             f"sweep {cfg.sweep_trials} trials x {cfg.sweep_hours:g} h per cell; seed {cfg.seed}; means "
             "over trials; holds: the report's tests of findings 1-6 and, where the sweep ran, 7 on this "
             f"sweep's {len(cfg.sweep_lengths)} lengths x {len(cfg.sweep_p)} P_r (coarser than the report's "
             "Fig. 3A, whose finding 7 is the report's).", "",
             head, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        m = r["measured"]
        best = ("/".join(f"{v:g}" for v in m["best_p_reverse"].values()) if "best_p_reverse" in m else "–")
        longest = ("/".join(f"{v:.0f}" for v in m["rate_longest_g_per_h"]) if "rate_longest_g_per_h" in m
                   else "–")
        holds = ", ".join(str(f) for f, h in sorted(r["holds"].items()) if h) or "none"
        lines.append(f"| {r['variant']} | {r['aims_at'] or '–'} | {_trio(m, 'mass', '_g', 0)} | "
                     f"{m['early_spread']:.1%} | {m['adaptive_length_bl']:.1f} | "
                     f"{_trio(m, 'outside', '', 2)} | {_trio(m, 'contact', '', 2)} | {best} | {longest} | "
                     f"{holds} |")
    lines += ["", "Why the defaults miss each finding they miss (from the rows above):", ""]
    lines += [f"- **Finding {fid}.** {text}" for fid, text in why.items()] or ["- The defaults miss none."]
    return "\n".join(lines) + "\n"


def plot(cfg: Config, rows: list[dict[str, Any]], path: Path) -> None:
    """A variants x findings grid: green holds, red misses, grey not measured."""
    plt = common.pyplot()
    grid = np.full((len(rows), len(FINDING_IDS)), np.nan)
    for i, r in enumerate(rows):
        held = {int(f): h for f, h in r["holds"].items()}   # JSON keys are strings
        for j, fid in enumerate(FINDING_IDS):
            if fid in held:
                grid[i, j] = float(held[fid])
    fig, ax = plt.subplots(figsize=(10.5, 0.5 * len(rows) + 1.8))
    cmap = plt.get_cmap("RdYlGn").with_extremes(bad="lightgrey")
    ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, vmin=-0.3, vmax=1.3, aspect="auto")
    for i in range(len(rows)):
        for j in range(len(FINDING_IDS)):
            mark = "–" if np.isnan(grid[i, j]) else ("✓" if grid[i, j] else "✗")
            ax.text(j, i, mark, ha="center", va="center", fontsize=11)
    ax.set_xticks(range(len(FINDING_IDS)), [f"finding {f}" for f in FINDING_IDS], rotation=30, ha="right")
    ax.set_yticks(range(len(rows)), [r["variant"] + (f"  (→ {r['aims_at']})" if r["aims_at"] else "")
                                     for r in rows], fontsize=9)
    ax.set_title(f"Findings that hold as the defaults move towards a missed one (→ N)\n"
                 f"{cfg.trials} trials x {cfg.hours:g} h per protocol, seed {cfg.seed}", fontsize=10)
    common.save_plot(fig, path)


def main(cfg: Config) -> dict[str, Any]:
    """Run every variant; write misses.png, misses.json and misses.md; returns misses.json's content."""
    check(cfg)
    started = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    chosen = variants(cfg)
    rows = measure_all(cfg, chosen)
    why = explain(rows)
    text = render(cfg, rows, why)
    common.write_text_atomic(out / TABLE, text)
    plot(cfg, rows, out / FIGURE)
    data = common.jsonable({"figure": FIGURE, "script": "misses", **provenance(),
                            "config": common.config_dict(cfg), "seed": cfg.seed,
                            "rows": rows, "explanations": why, "table": text, "findings": [],
                            "wall_time_s": time.perf_counter() - started})
    common.write_json_atomic(out / DATA, data)
    print(text)
    return data


if __name__ == "__main__":
    common.run_main(main, common.parse_config(Config, __doc__))
