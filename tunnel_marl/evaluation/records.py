"""The files of a simulation run: one CSV time series per trial and ``summary.json``, from an
:class:`~tunnel_marl.evaluation.evaluate.EvalResult`.

Contract
--------
* :func:`trial_csv` is trial k's time series as CSV text: ``time_s``, ``mass_g``,
  ``tunnel_length_bl`` and one ``<trace>_<i>`` column per robot i of each trace the
  controller recorded (Adaptive's length estimate, P_r, P_e).
* :func:`summary` is the content of ``summary.json``: the
  :func:`~tunnel_marl._version.provenance` of the run, the given ``run`` fields (command,
  controller, seed, ...), the parameters actually used, the CSV files, the aggregate
  (:meth:`EvalResult.summary`) and the per-trial records.
* :func:`write_simulation` writes both into ``out`` through one
  :class:`~tunnel_marl.util.outputs.replace_dir` (the new run replaces the old one as one
  step; of the previous run's files only those its manifest listed are dropped).
* :func:`format_aggregate` is the table printed after a simulation: the measures of
  :data:`SIMULATE_MEASURES`, mean ± 95% CI over trials.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from .._version import provenance
from ..util.formatting import format_ci
from ..util.outputs import replace_dir, write_json_atomic, write_text_atomic
from ..util.units import SECONDS_PER_HOUR
from .evaluate import MEASURE, EvalResult

__all__ = ["SIMULATE_MEASURES", "SUMMARY_NAME", "TRIAL_CSV", "format_aggregate", "summary", "trial_csv",
           "write_simulation"]

SUMMARY_NAME = "summary.json"
"""The run's summary in the output directory."""
TRIAL_CSV = "trial_{:03d}.csv"
"""File name of trial k's time series (``TRIAL_CSV.format(k)``)."""
SIMULATE_MEASURES: tuple[str, ...] = ("mass_g", "tunnel_length_bl", "trips_per_robot", "gini_trips",
                                      "fraction_outside", "fraction_contact", "give_ups_per_trial")
"""The measures (:data:`tunnel_marl.evaluation.evaluate.MEASURES`) printed after a simulation."""


def trial_csv(result: EvalResult, k: int) -> str:
    """CSV text of trial ``k``: time_s, mass_g, tunnel_length_bl and ``<trace>_<i>`` per robot."""
    header = ["time_s", "mass_g", "tunnel_length_bl"]
    traces = result.traces or {}
    for name in traces:
        header += [f"{name}_{i}" for i in range(result.n_robots)]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for j, t in enumerate(result.times):
        row: list[float] = [float(t), float(result.mass[k, j]), float(result.length[k, j])]
        for values in traces.values():
            row += [float(v) for v in values[k, j]]
        writer.writerow(row)
    return buf.getvalue()


def csv_names(result: EvalResult) -> list[str]:
    """The trial CSV file names of ``result``, one per trial."""
    return [TRIAL_CSV.format(k) for k in range(result.num_trials)]


def summary(result: EvalResult, run: dict[str, Any]) -> dict[str, Any]:
    """The content of ``summary.json`` (module docstring); ``run`` holds the fields the caller knows
    (``command``, ``seed``, ``policy``, ``wall_time_s``, ...), in its order."""
    return {**provenance(), **run, "params": result.params.to_dict(), "files": csv_names(result),
            "aggregate": result.summary(), "per_trial": result.trial_records()}


def write_simulation(out: str | Path, result: EvalResult, record: dict[str, Any]) -> None:
    """Write the trial CSVs of ``result`` and ``record`` (:func:`summary`) as ``summary.json`` into
    ``out``, replacing the previous run as one step."""
    with replace_dir(out, "simulate") as tx:
        for k, name in enumerate(csv_names(result)):
            write_text_atomic(tx.path / name, trial_csv(result, k))
        write_json_atomic(tx.path / SUMMARY_NAME, record)


def format_aggregate(result: EvalResult) -> str:
    """A short table of the aggregate: mean ± 95% CI over trials."""
    s = result.summary()
    hours = result.duration / SECONDS_PER_HOUR
    lines = [f"{result.policy_repr}: {result.num_trials} trial(s) x {hours:g} h, "
             f"{result.n_robots} robots, seed {result.seed} (mean ± 95% CI over trials)"]
    rows = [MEASURE[key] for key in SIMULATE_MEASURES]
    width = max(len(m.label) for m in rows)
    for m in rows:
        text = format_ci(s[m.key]["mean"], s[m.key]["ci95"], m.decimals)
        lines.append(f"  {m.label.ljust(width)}  {text}")
    return "\n".join(lines)
