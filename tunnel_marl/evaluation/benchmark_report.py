"""The benchmark's report: ``benchmark.md`` and its figures, from the JSON payload alone.

Contract
--------
* Everything here is a function of the payload :func:`tunnel_marl.evaluation.benchmark.run_benchmark`
  returns (what ``benchmark.json`` holds): the page (:func:`markdown_report`: the config, the
  main table, the generalization table, the headroom search, the figures, the policies and
  where each came from, the notes, the command), ``mass_vs_time.png`` and
  ``learned_behaviour.png``. A report can so be rebuilt from a ``benchmark.json`` at any time.
* A policy's source is listed as the payload names it (a path relative to the repository or the
  current directory, or ``shipped``: :func:`tunnel_marl.policies.catalog.model_source`).
* Colours: each controller its own (:func:`tunnel_marl.evaluation.plotting.policy_color`),
  ``best_unequal`` gold, the learned policies in turn from a fixed list.
* :func:`write_outputs` writes the four files, each atomically, into a directory (the benchmark
  gives it its staging directory).
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._version import provenance_line
from ..policies import POLICY_NAMES
from ..policies.catalog import SHIPPED_LABEL
from ..util.formatting import format_ci, format_number
from ..util.outputs import write_json_atomic, write_text_atomic
from ..util.units import SECONDS_PER_HOUR
from .benchmark_config import GROWING, HEADROOM_POLICY
from .evaluate import MEASURE
from .plotting import policy_color, pyplot, save_plot

__all__ = ["BEHAVIOUR_PNG", "HEADROOM_SHOWN", "JSON_NAME", "MASS_PNG", "MD_NAME", "RATIO_DECIMALS",
           "generalization_table", "headroom_table", "main_table", "markdown_report", "plot_behaviour",
           "plot_mass_vs_time", "write_outputs"]

JSON_NAME, MD_NAME = "benchmark.json", "benchmark.md"
MASS_PNG, BEHAVIOUR_PNG = "mass_vs_time.png", "learned_behaviour.png"
RATIO_DECIMALS = 3
"""Decimals of the ratio to Adaptive in the tables."""
HEADROOM_SHOWN = 5
"""Grid points listed in the markdown's headroom table (the best ones)."""


# ---------------------------------------------------------------------------
# markdown
# ---------------------------------------------------------------------------
def _cell(r: dict[str, Any], key: str, ci: bool = True) -> str:
    """A record's measure ``key`` as a table cell, with the measure's decimals (and its 95% CI)."""
    decimals = MEASURE[key].decimals
    return format_ci(r[f"{key}_mean"], r[f"{key}_ci95"] if ci else None, decimals)


def _main_records(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in records if r["main"]]


def main_table(records: list[dict[str, Any]]) -> str:
    """Markdown table of the main setting: one row per policy, the record's numbers only."""
    rows = _main_records(records)
    if not rows:
        return "(no records of the main setting)"
    hours = rows[0]["duration_s"] / SECONDS_PER_HOUR
    lines = [f"| policy | mass at {hours:g} h (g) | ratio to Adaptive | contact fraction | Gini of trips "
             "| trips per robot | final tunnel length (BL) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(" | ".join([
            f"| {r['policy']}",
            _cell(r, "mass_g"),
            format_number(r["ratio_to_adaptive"], RATIO_DECIMALS),
            _cell(r, "fraction_contact"),
            _cell(r, "gini_trips"),
            _cell(r, "trips_per_robot", ci=False),
            _cell(r, "tunnel_length_bl", ci=False),
        ]) + " |")
    return "\n".join(lines)


def _setting_key(r: dict[str, Any]) -> tuple[str, int]:
    return (r["setting"], int(r["robots"]))


def _setting_order(r: dict[str, Any]) -> tuple[bool, float, int]:
    """Growing tunnels first, then the fixed ones, shortest first; fewer robots first."""
    return (r["setting"] != GROWING, r.get("fixed_length_bl") or 0.0, int(r["robots"]))


def _setting_label(setting: str, robots: int) -> str:
    where = "growing" if setting == GROWING else setting.replace("fixed_", "fixed ").replace("BL", " BL")
    return f"{where}, {robots} robots"


def generalization_table(records: list[dict[str, Any]]) -> str:
    """Markdown table: mass ± 95% CI (ratio to Adaptive) for each policy x setting (``n/a``: no record,
    a policy that does not apply to that robot count)."""
    keys: list[tuple[str, int]] = []
    for r in sorted(records, key=_setting_order):
        if _setting_key(r) not in keys:
            keys.append(_setting_key(r))
    main = {_setting_key(r) for r in _main_records(records)}
    policies = list(dict.fromkeys(r["policy"] for r in records))
    cell = {(r["policy"], _setting_key(r)): r for r in records}
    header = ["policy"] + [_setting_label(*k) + (" (main)" if k in main else "") for k in keys]
    lines = ["| " + " | ".join(header) + " |", "|---" + "|---:" * len(keys) + "|"]
    for p in policies:
        cells = [p]
        for k in keys:
            r = cell.get((p, k))
            cells.append("n/a" if r is None else f"{_cell(r, 'mass_g')} "
                         f"({format_number(r['ratio_to_adaptive'], RATIO_DECIMALS)})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _values(values: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:g}" for v in values) + ")"


def _ratio(mass: float | None, base: float | None) -> float | None:
    return None if mass is None or base is None or base <= 0 else mass / base


def headroom_table(headroom: dict[str, Any], shown: int = HEADROOM_SHOWN) -> str:
    """Markdown table of the ``shown`` best grid points of the headroom search (selection seed)."""
    mass, grid, base = MEASURE["mass_g"].decimals, headroom["grid"], headroom["adaptive_mass_g_mean"]
    order = sorted(range(len(grid)), key=lambda i: (grid[i]["mass_g_mean"] is None,
                                                    -(grid[i]["mass_g_mean"] or 0.0), i))
    lines = ["| probs | p_reverse | mass on the selection seed (g) | ratio to Adaptive (selection seed) |",
             "|---|---:|---:|---:|"]
    for i in order[:shown]:
        g = grid[i]
        ratio = format_number(_ratio(g["mass_g_mean"], base), RATIO_DECIMALS)
        lines.append(f"| {_values(g['probs'])} | {g['p_reverse']:g} | "
                     f"{format_ci(g['mass_g_mean'], g['mass_g_ci95'], mass)} | {ratio} |")
    return "\n".join(lines)


def _headroom_lines(payload: dict[str, Any]) -> list[str]:
    """The section "Headroom" (none for a payload from before the headroom step)."""
    if "headroom" not in payload:
        return []
    h = payload["headroom"]
    if h is None:
        return ["## Headroom", "", "Not measured in this run (`--no-headroom`).", ""]
    c, best = payload["config"], h["grid"][h["best"]]
    main = next((r for r in payload["records"] if r["main"] and r["policy"] == h["policy"]), None)
    held_out = format_number(None if main is None else main["ratio_to_adaptive"], RATIO_DECIMALS)
    selection = format_number(_ratio(best["mass_g_mean"], h["adaptive_mass_g_mean"]), RATIO_DECIMALS)
    mass, hours = MEASURE["mass_g"].decimals, h["duration_s"] / SECONDS_PER_HOUR
    return [
        "## Headroom", "",
        f"The best fixed unequal workload, searched in this run: `Lorenz(probs, p_reverse)` (a fixed "
        f"entrance probability per robot, a fixed give-up probability) for every sorted {h['robots']}-tuple "
        f"probs of {_values(h['grid_values'])} but all zeros, times p_reverse in "
        f"{_values(h['p_reverse_values'])}: {len(h['grid'])} grid points, each on {h['trials']} trials of "
        f"{hours:g} h of the selection seed {h['seed']}, not the held-out seed {c['seed']}.", "",
        f"Best grid point: probs {_values(best['probs'])}, p_reverse {best['p_reverse']:g}, "
        f"{format_ci(best['mass_g_mean'], best['mass_g_ci95'], mass)} g on the selection seed "
        f"({selection} of Adaptive's {format_number(h['adaptive_mass_g_mean'], mass)} g there). "
        f"Evaluated as `{h['policy']}` on the held-out seed like every policy above: ratio to Adaptive "
        f"{held_out} in the main setting.", "",
        f"The {min(HEADROOM_SHOWN, len(h['grid']))} best grid points on the selection seed:", "",
        headroom_table(h), "",
    ]


def _behaviour_lines(payload: dict[str, Any]) -> list[str]:
    """The figure of the decisions and the Gini over time, and what it shows."""
    b = payload["behaviour"]
    learned = [p["policy"] for p in payload["policies"] if p["kind"] == "learned"]
    who = ", ".join(learned) or "no learned policy"
    gini_also = [p for p in b["gini_per_hour"] if p not in b["give_up_vs_estimate"]]
    extra = f" (and {', '.join(f'`{p}`' for p in gini_also)} in (c))" if gini_also else ""
    alt = "giving up and resting against the robot's length estimate, workload Gini over time"
    return [f"![{alt}]({BEHAVIOUR_PNG})", "",
            f"Behaviour in the main setting ({b['trials']} trials), for {who} and Adaptive{extra}: "
            f"(a) the fraction of contact decisions that gave up, per bin of {b['bin_width_bl']:g} BL of "
            f"the deciding robot's length estimate L' (its observation `length_measurement`); (b) the "
            f"fraction of entry decisions that rested, per bin of L' (solid) and of the true tunnel length "
            f"(dashed); bins with >= {b['min_bin_decisions']} decisions; (c) the Gini of the trips over the "
            f"robots in each hour of the trial, mean ± 95% CI over trials.",
            *_give_up_table(b)]


def _give_up_table(b: dict[str, Any]) -> list[str]:
    """Whether each logged policy uses its length estimate: P(give up) at contact decisions with a
    short and a long L' (nothing for a payload without it)."""
    rows = b.get("give_up_short_long") or {}
    if not rows:
        return []
    first = next(iter(rows.values()))
    lo, hi = first["short_bl"]

    def cell(p: float | None, n: int) -> str:
        return "no decision" if p is None else f"{p:.3f} ({n:,})"

    lines = ["", "Give-up probability at contact decisions by the deciding robot's L' (main setting; "
                 "decisions in brackets):", "",
             f"| policy | L' in [{lo:g}, {hi:g}) BL | L' >= {first['long_bl']:g} BL | drop |",
             "|---|---:|---:|---:|"]
    for label, r in rows.items():
        drop = "" if r["drop"] is None else f"{r['drop']:.3f}"
        short, long_ = cell(r["p_short"], r["n_short"]), cell(r["p_long"], r["n_long"])
        lines.append(f"| {label} | {short} | {long_} | {drop} |")
    return lines


def _source(source: str | None) -> str:
    """Where a policy of the list came from (nothing for a scripted one)."""
    if not source:
        return ""
    return " (shipped with the package)" if source == SHIPPED_LABEL else f" from `{source}`"


def markdown_report(payload: dict[str, Any]) -> str:
    """``benchmark.md``: the config, the main table, the generalization table, the headroom search,
    the figures, notes."""
    c = payload["config"]
    records = payload["records"]
    policies = payload["policies"]
    partial = [p["policy"] for p in policies if p["policy"] == HEADROOM_POLICY]
    na = (f" `{partial[0]}` has one entrance probability per robot of the main setting, so it is n/a with "
          f"other robot counts." if partial else "")
    na += "".join(f" `{p['policy']}` has a separate network for each of {p['robots']} robots, so it is "
                  "n/a with other robot counts." for p in policies
                  if p.get("robots") is not None and p["policy"] != HEADROOM_POLICY)
    lines = [
        "# tunnel-marl benchmark", "", *([provenance_line(payload), ""] if provenance_line(payload) else []),
        f"Every policy on the same seed {c['seed']} (common random numbers; SB3 training runs use seeds "
        f"0-99 and ES training trials seeds of 10,000 and more, so these are held out), trials of "
        f"{c['hours']:g} h, mean ± 95% CI over trials.",
        "",
        f"## Main setting: growing tunnel, {c['robots']} robots, {c['trials']} trials", "",
        main_table(records), "",
        "Contact fraction: share of a robot's in-tunnel time touching another robot (mean over its "
        "robots, then over trials); Gini of the trips over the robots; ratio = mass / Adaptive's mass.", "",
        "## Generalization", "",
        f"Mass at {c['hours']:g} h (g, mean ± 95% CI) and, in brackets, the ratio to Adaptive in the same "
        f"setting; {c['generalization_trials']} trials per cell ({c['trials']} in the main setting).{na}", "",
        generalization_table(records), "",
        *_headroom_lines(payload),
        "## Figures", "",
        f"![mean excavated mass against time, 95% CI band]({MASS_PNG})", "",
        *_behaviour_lines(payload),
    ]
    lines += ["", "## Policies", ""]
    lines += [f"* `{p['policy']}`: `{p['repr']}`" + _source(p["source"]) for p in policies]
    for n in payload.get("notes", []):
        lines += ["", f"Note: {n}"]
    if payload.get("command"):
        lines += ["", f"Command: `{' '.join(payload['command'])}`"]
    return "\n".join(lines) + "\n"



# ---------------------------------------------------------------------------
# figures and files
# ---------------------------------------------------------------------------
_LEARNED_COLORS = ("tab:green", "tab:orange", "tab:cyan", "tab:olive", "tab:pink", "black")
_BEST_COLOR = "goldenrod"


def policy_family(label: str) -> str:
    """The method a learned policy's label names: ``learned:es_index-s1`` -> ``es_index`` (the models
    of one method's training seeds share a colour); other labels are their own family."""
    return re.sub(r"-s\d+$", "", label.removeprefix("learned:"))


def _colors(payload: dict[str, Any]) -> dict[str, str]:
    """A colour per policy of the payload: a controller's own
    (:func:`~tunnel_marl.evaluation.plotting.policy_color`), gold for ``best_unequal``, the learned
    ones one per family (:func:`policy_family`), in turn."""
    out: dict[str, str] = {}
    family: dict[str, str] = {}
    for p in payload["policies"]:
        if p["kind"] == "scripted" and p["policy"] in POLICY_NAMES:
            out[p["policy"]] = policy_color(p["policy"])
        elif p["policy"] == HEADROOM_POLICY:
            out[p["policy"]] = _BEST_COLOR
        else:
            f = policy_family(p["policy"])
            out[p["policy"]] = family.setdefault(f, _LEARNED_COLORS[len(family) % len(_LEARNED_COLORS)])
    return out


def _legend_labels(labels: Sequence[str]) -> dict[str, str]:
    """The legend entry of each label: a family's first member stands for all of them
    (``es_index (2 models)``), the others get none."""
    counts = Counter(policy_family(label) for label in labels)
    out, seen = {}, set()
    for label in labels:
        f = policy_family(label)
        if f in seen:
            out[label] = "_nolegend_"
        else:
            seen.add(f)
            out[label] = f"{f} ({counts[f]} models)" if counts[f] > 1 else f
    return out


def _weight(label: str) -> dict[str, float]:
    """Line width and opacity of a curve: a learned model's thin and light, a reference's bold."""
    return {"lw": 0.9, "alpha": 0.75} if label.startswith("learned:") else {"lw": 1.6, "alpha": 1.0}


def _array(values: Sequence[float | None]) -> np.ndarray:
    """A JSON list with None (an undefined value) as a float array with NaN."""
    return np.asarray([np.nan if v is None else v for v in values], dtype=float)


def plot_mass_vs_time(payload: dict[str, Any], path: Path) -> None:
    """Mean mass against time with a 95% CI band for every policy (main setting)."""
    plt = pyplot()
    c, colors = payload["config"], _colors(payload)
    fig, ax = plt.subplots(figsize=(8, 5))
    for label, s in payload["mass_vs_time"].items():
        t = np.asarray(s["times_s"]) / SECONDS_PER_HOUR
        mean = np.asarray(s["mean_g"], dtype=float)
        ci = np.nan_to_num(_array(s["ci95_g"]))
        ax.plot(t, mean, color=colors[label], lw=1.6, label=label)
        ax.fill_between(t, mean - ci, mean + ci, color=colors[label], alpha=0.2, linewidth=0)
    ax.set_xlabel("time (h)")
    ax.set_ylabel("excavated mass (g)")
    ax.set_title(f"mean ± 95% CI over {c['trials']} trials, growing tunnel, {c['robots']} robots, "
                 f"seed {c['seed']}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    save_plot(fig, path)


def plot_behaviour(payload: dict[str, Any], path: Path) -> None:
    """(a) P(give up | contact decision) and (b) P(rest | entry decision) against the robot's L' (and the
    true length, dashed), (c) the workload Gini in each hour: all from ``payload["behaviour"]``."""
    plt = pyplot()
    b, colors = payload["behaviour"], _colors(payload)
    width = b["bin_width_bl"]
    fig, axes = plt.subplots(1, 3, figsize=(17, 4.8))
    # the true-length curves of the references only: one per learned model would hide the rest
    references = {p["policy"] for p in payload["policies"] if p["kind"] != "learned"} | {SHIPPED_LABEL}
    panels = ((axes[0], "(a) P(give up) at a contact decision", (("give_up_vs_estimate", "-", ""),)),
              (axes[1], "(b) P(rest) at an entry decision",
               (("rest_vs_estimate", "-", ""), ("rest_vs_length", "--", ", true length"))))
    names = _legend_labels(list(b["give_up_vs_estimate"]) + [k for k in b["gini_per_hour"]
                                                             if k not in b["give_up_vs_estimate"]])
    handles: dict[str, Any] = {}
    for ax, title, curves in panels:
        for name, style, suffix in curves:
            for label, cur in b[name].items():
                if suffix and label not in references:
                    continue
                (line,) = ax.plot(cur["length_bl"], cur["p_yield"], marker="o",
                                  ms=2.5 if label.startswith("learned:") else 3, ls=style,
                                  color=colors[label], **_weight(label))
                if not suffix:
                    handles.setdefault(names.get(label, label), line)
        ax.set_xlabel(f"robot's length estimate L' (BL; bin [L', L' + {width:g}))"
                      + ("; dashed: true length L (references)" if len(curves) > 1 else ""))
        ax.set_ylabel("probability")
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    ax = axes[2]
    end = max((max(g["hour_end_h"], default=0.0) for g in b["gini_per_hour"].values()), default=0.0)
    ax.set_xlim(0.0, end or 1.0)
    for label, g in b["gini_per_hour"].items():
        mid = (np.asarray(g["hour_start_h"]) + np.asarray(g["hour_end_h"])) / 2
        line = ax.errorbar(mid, _array(g["mean"]), yerr=np.nan_to_num(_array(g["ci95"])), marker="o",
                           ms=3 if label.startswith("learned:") else 4, capsize=3, color=colors[label],
                           **_weight(label))
        handles.setdefault(names.get(label, label), line)
    ax.set_xlabel("hour of the trial (h)")
    ax.set_ylabel("Gini of the trips over the robots")
    ax.set_ylim(-0.03, 1.03)
    ax.set_title("(c) workload Gini per hour, mean ± 95% CI", fontsize=10)
    ax.grid(alpha=0.3)
    handles.pop("_nolegend_", None)   # a family's other models
    fig.legend(list(handles.values()), list(handles), loc="center right", fontsize=8, frameon=False)
    fig.tight_layout(rect=(0.0, 0.0, 0.89, 0.95))
    learned = [p["policy"] for p in payload["policies"] if p["kind"] == "learned"]
    none = "" if learned else " (no learned policy evaluated)"
    save_plot(fig, path, f"decisions and workload, main setting ({b['robots']} robots, {b['trials']} "
              f"trials), bins with >= {b['min_bin_decisions']} decisions{none}", fontsize=10, tight=False)


def write_outputs(out: str | Path, payload: dict[str, Any]) -> None:
    """Write benchmark.md, the two PNGs and benchmark.json (each atomically) into the directory ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / MD_NAME, markdown_report(payload))
    plot_mass_vs_time(payload, out / MASS_PNG)
    plot_behaviour(payload, out / BEHAVIOUR_PNG)
    write_json_atomic(out / JSON_NAME, payload)
