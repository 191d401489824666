"""Reproduce the paper: run every figure script and write one report of findings 1-8.

Contract
--------
:func:`run_reproduce` imports the figure scripts, the sensitivity study and the trade-off
runs (``misses``) of ``tunnel_marl.experiments`` (:data:`SCRIPTS`), runs each ``main(cfg)``
with ``cfg = Config.quick(out=out)`` (quick) or ``Config(out=out)`` (full), the seed and
progress flag set on both, and ``backend`` (where the trials run: None in this process, a
:class:`~tunnel_marl.evaluation.ray_backend.RayBackend` on Ray, as ``--ray`` gives) on every
config that has that field (fig7 has none: it records every tick in this process), one after the
other in one process (so fig5, fig6, fig8 and fig9
share the protocol evaluations through ``common.evaluate_policies``' cache; the
sensitivity study and ``misses`` measure their variants in child processes), and writes
into ``out`` (flat):

* each script's own ``figN.png`` and ``figN.json`` (and any other file it writes);
* ``report.json``: the command, the mode, the seed, each script's config, figure,
  wall time and error (if any), and one row per finding of
  :data:`tunnel_marl.evaluation.findings.FINDINGS` in id order, copied from the
  ``findings`` list the scripts returned (``measured`` False, ``value`` "not measured"
  for a finding no script measured);
* ``report.md``: a rendering of ``report.json`` only (:func:`render_markdown`): title,
  command, config summary, the findings table, for each missed finding the explanation
  ``misses`` measured, each figure with one sentence (and its script's table), the
  errors. Nothing in it is typed by hand: change a script's finding and the table
  changes.

* ``completed.json`` (:data:`COMPLETED_JSON`): one record per script that completed,
  with its settings' :func:`fingerprint` (module, version, the model's defaults and rules,
  config without ``out``) and
  the ``files`` it wrote.

A script that raises does not stop the others: its error (with the end of the
traceback) goes in both reports and ``report["ok"]`` is False, which the
``tunnel-marl reproduce`` command turns into a non-zero exit code after writing
everything it could.

Every file goes into a staging directory beside ``out`` that replaces ``out`` as one
step at the end (:class:`tunnel_marl.util.outputs.replace_dir`), so ``out`` always holds one
complete run: the report never describes figures of other settings. An interrupted run
(Ctrl-C, a kill) leaves ``out`` as it was and its staging directory, which a rerun with
the same quick/seed settings adopts. A script whose record, in that staging directory or
in ``out``'s ``completed.json``, has the fingerprint of the current settings and code
(:func:`fingerprint`: the model's defaults and the source of the package and of the
scripts) is not run again (its files are reused and one line says so).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ._version import __version__, provenance, provenance_line
from .evaluation.ray_backend import RayBackend
from .util.outputs import (
    MANIFEST_NAME,
    check_out_dir,
    config_dict,
    final_path,
    jsonable,
    replace_dir,
    write_json_atomic,
    write_text_atomic,
)

__all__ = ["SCRIPTS", "Script", "run_reproduce", "render_markdown", "findings_table", "md_cell",
           "REPORT_MD", "REPORT_JSON"]

REPORT_MD = "report.md"
REPORT_JSON = "report.json"
COMPLETED_JSON = "completed.json"
"""Completion records: ``{"scripts": {module: record}}``, each record with its settings'
``fingerprint`` and the ``files`` the script wrote."""
TITLE = "Reproduction of Aina et al. 2022, \"Learning to Avoid Clogging\", in the tunnel-marl simulator"


@dataclass(frozen=True)
class Script:
    """One figure script of ``tunnel_marl.experiments`` and the sentence shown under its figure."""

    module: str
    """Module name inside ``tunnel_marl.experiments``."""
    label: str
    """The paper's figure, e.g. ``Fig. 6``."""
    caption: str
    """One sentence saying what the figure shows (its numbers are in the table and the JSON)."""


SCRIPTS: tuple[Script, ...] = (
    Script("fig3a_reversal_sweep", "Fig. 3A",
           "Excavation rate on fixed-length tunnels against the reversal probability P_r and the tunnel "
           "length, with the best P_r per length (95% bootstrap band) and Eq. 1 (alpha = 0.6, L0 = 1) "
           "overlaid."),
    Script("fig5_adaptive_traces", "Fig. 5",
           "The Adaptive rule's per-robot length estimate, reversal probability and entrance probability "
           "against time in one trial, with the true tunnel length."),
    Script("fig6_excavation", "Fig. 6",
           "Excavated mass against time for Active, Reversal and Adaptive: single trials, the mean with a "
           "±1 sd band, and the tunnel length."),
    Script("fig7_space_time", "Fig. 7",
           "Space-time occupancy of the tunnel by the robots in one trial per protocol (face side left, "
           "home right), with the tunnel face as a white line."),
    Script("fig8_time_budget", "Fig. 8",
           "Fraction of time each robot spends outside the tunnel and, while in it, in contact with "
           "another robot, per protocol."),
    Script("fig9_workload", "Fig. 9",
           "Lorenz curves and Gini coefficients of the trips per robot in each hour, Reversal and Adaptive."),
    Script("fig_diagnostics", "Diagnostics",
           "Jam dissolution times by size and protocol, excavation rate against the mean number of robots "
           "in the tunnel (with fixed entrance probabilities), 3-robot clogs begun per hour against the "
           "tunnel length, and each protocol's time per robot by activity (docs/model.md, Diagnostics)."),
    Script("sensitivity", "Sensitivity",
           "How the measures behind findings 1-6 move when eta, xi, alpha, the jam cost, the pellet loss, "
           "the robots' speed spread or the number of robots changes, one at a time."),
    Script("misses", "Why the misses",
           "Which findings hold when the defaults move: the collision costs behind finding 7 (pellet loss, "
           "maneuver time, one decision per contact), longer home maneuvers (finding 4), slower robots "
           "(finding 2)."),
)
"""The scripts, in the order they run and appear in the report."""

EXPECTED: dict[str, tuple[int, ...]] = {
    "fig3a_reversal_sweep": (7,), "fig5_adaptive_traces": (8,), "fig6_excavation": (1, 2, 3),
    "fig7_space_time": (), "fig8_time_budget": (4, 5), "fig9_workload": (6,), "fig_diagnostics": (),
    "sensitivity": (),
    "misses": (),
}
"""Which findings each script measures (used only to explain a "not measured" row)."""

FINDING_KEYS = ("id", "statement", "source", "paper", "value", "holds", "numbers", "note")
TRACEBACK_LINES = 12


# ---------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------
def _config(module: Any, out: Path, quick: bool, seed: int, progress: bool,
            backend: RayBackend | None = None) -> Any:
    cfg = module.Config.quick(out=str(out)) if quick else module.Config(out=str(out), seed=seed)
    cfg = dataclasses.replace(cfg, seed=seed, progress=progress)
    if any(f.name == "backend" for f in dataclasses.fields(cfg)):
        cfg = dataclasses.replace(cfg, backend=backend)
    return cfg


def _check_findings(data: Any) -> list[dict[str, Any]]:
    """The ``findings`` list of a script's returned dict, checked against the contract."""
    if not isinstance(data, dict) or "findings" not in data or "figure" not in data:
        raise ValueError("main(cfg) must return a dict with 'figure' and 'findings'")
    rows = data["findings"]
    if not isinstance(rows, list):
        raise ValueError("'findings' must be a list of Measured.to_dict() dicts")
    for row in rows:
        missing = [k for k in FINDING_KEYS if k not in row]
        if missing:
            raise ValueError(f"a finding lacks the key(s) {', '.join(missing)}")
    return rows


def code_identity() -> str:
    """16 hex digits identifying the model a script runs and the code that measures it: the
    default parameters, the Adaptive rule's defaults and the source of the package and of the
    figure scripts (``experiments/``), so that a figure computed before a change of the defaults,
    of the rules or of a script's own measurement is never reused."""
    from . import experiments
    from .model.params import TunnelParams
    from .policies import Adaptive

    root = Path(__file__).resolve().parent
    scripts = Path(experiments.__file__).resolve().parent   # installed inside the package, or experiments/
    sources = sorted({*root.rglob("*.py"), *scripts.glob("*.py")})
    h = hashlib.sha256()
    adaptive = Adaptive()
    h.update(json.dumps({"params": jsonable(dataclasses.asdict(TunnelParams())),
                         "adaptive": [adaptive.alpha, adaptive.gamma, adaptive.eta, adaptive.xi]},
                        sort_keys=True).encode())
    for path in sources:
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def fingerprint(script: str, cfg: Any) -> str:
    """16 hex digits identifying what a script computes: its module, the package version, the
    model and the code (:func:`code_identity`) and its config without ``out``, ``progress`` and
    ``backend``, which change no number (seed, trials, hours, params, quick budgets ...)."""
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("out", "progress", "backend")}
    blob = json.dumps({"script": script, "version": __version__, "code": code_identity(),
                       "config": jsonable(settings)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _entries(directory: Path) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in directory.iterdir() if p.is_file()}


def _run_script(script: Script, out: Path, quick: bool, seed: int, progress: bool,
                done: dict[str, dict[str, Any]], previous: Path,
                note: Callable[[str], None], backend: RayBackend | None = None) -> dict[str, Any]:
    """Run one script into the staging directory ``out`` unless its record in ``done`` (this
    staging directory) or in ``previous``'s completion records has the same fingerprint; a record
    of what it did (never raises for the script's own errors)."""
    record: dict[str, Any] = {"script": script.module, "label": script.label, "caption": script.caption,
                              "figure": None, "json": None, "config": None, "ok": False, "error": None,
                              "finding_ids": [], "wall_time_s": None, "fingerprint": None, "files": []}
    start = time.perf_counter()
    try:
        module = importlib.import_module(f"tunnel_marl.experiments.{script.module}")
        cfg = _config(module, out, quick, seed, progress, backend)
        record.update(config=config_dict(cfg), fingerprint=fingerprint(script.module, cfg))
        if _reuse(record["fingerprint"], done.get(script.module), out, out):
            note(f"{script.module}: already complete for these settings (resumed), skipped")
            return done[script.module]
        old = read_completed(previous).get(script.module)
        if _reuse(record["fingerprint"], old, previous, out):
            note(f"{script.module}: already complete for these settings in {final_path(out)}, skipped")
            return old
        before = _entries(out)
        data = module.main(cfg)
        rows = _check_findings(data)
        figure = str(data["figure"])
        json_name = Path(figure).with_suffix(".json").name
        for name in (figure, json_name):
            if not (out / name).is_file():
                raise FileNotFoundError(f"{script.module} did not write {name} in {final_path(out)}")
        files = sorted(n for n, key in _entries(out).items() if before.get(n) != key)
        record.update(figure=figure, json=json_name, ok=True, findings=rows, files=files,
                      finding_ids=[int(r["id"]) for r in rows], table=data.get("table"),
                      explanations=data.get("explanations"))
    except Exception as exc:   # a failing script is reported, the others still run
        tail = traceback.format_exc().strip().splitlines()[-TRACEBACK_LINES:]
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = tail
    record["wall_time_s"] = time.perf_counter() - start
    return record


def _reuse(fp: str, record: dict[str, Any] | None, source: Path, out: Path) -> bool:
    """Whether ``record`` is a complete run with fingerprint ``fp`` whose files are all in ``source``;
    when ``source`` is not ``out``, its files are hard-linked (or copied) into ``out``."""
    if not record or not record.get("ok") or record.get("fingerprint") != fp or not record.get("files"):
        return False
    if not all((source / name).is_file() for name in record["files"]):
        return False
    if source != out:
        for name in record["files"]:
            (out / name).unlink(missing_ok=True)
            try:
                os.link(source / name, out / name)
            except OSError:
                shutil.copy2(source / name, out / name)
    return True


def read_completed(directory: Path) -> dict[str, dict[str, Any]]:
    """``{script: record}`` of the scripts complete in ``directory`` (its :data:`COMPLETED_JSON`)."""
    try:
        data = json.loads((Path(directory) / COMPLETED_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data.get("scripts", {}) if isinstance(data, dict) else {}


def _finding_rows(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per finding of FINDINGS, in id order, from the scripts' findings (first one wins)."""
    from tunnel_marl.evaluation.findings import FINDINGS

    measured: dict[int, dict[str, Any]] = {}
    for rec in records:
        for row in rec.get("findings", []):
            fid = int(row["id"])
            if fid in measured:
                measured[fid].setdefault("also_measured_by", []).append(rec["script"])
                continue
            measured[fid] = {**{k: row[k] for k in FINDING_KEYS}, "measured": True, "script": rec["script"]}
    rows = []
    for fid in sorted(FINDINGS):
        if fid in measured:
            rows.append(measured[fid])
            continue
        f = FINDINGS[fid]
        failed = [r["script"] for r in records if fid in EXPECTED.get(r["script"], ()) and not r["ok"]]
        rows.append({"id": fid, "statement": f.statement, "source": f.source, "paper": f.paper,
                     "value": "not measured", "holds": None, "numbers": {}, "measured": False,
                     "script": failed[0] if failed else None,
                     "note": f"{failed[0]} failed" if failed else "no script measured it"})
    unknown = sorted(set(measured) - set(FINDINGS))
    for fid in unknown:
        rows.append(measured[fid])
    return rows


def run_reproduce(out: str, quick: bool = False, seed: int = 0, progress: bool = True,
                  command: list[str] | None = None, note: Callable[[str], None] | None = None,
                  backend: RayBackend | None = None) -> dict[str, Any]:
    """Run every script of :data:`SCRIPTS` into ``out`` and write report.md and report.json.

    Returns the content of report.json; ``report["ok"]`` is False when a script failed.
    ``command`` is the command line recorded in the report (by default the equivalent
    ``tunnel-marl reproduce`` call). Scripts already complete for the same settings, in
    ``out`` or in the staging directory an interrupted run left, are skipped, each with one
    line to ``note`` (default: stderr). ``backend`` is where every script's trials run (None: in this
    process; a :class:`~tunnel_marl.evaluation.ray_backend.RayBackend`: on Ray, the same numbers).
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if backend is not None and not isinstance(backend, RayBackend):
        raise ValueError(f"backend must be None or a RayBackend, got {backend!r:.100}")
    target = check_out_dir(out, kind="reproduce")
    if command is None:
        command = ["tunnel-marl", "reproduce", "--out", str(out), *(["--quick"] if quick else []),
                   "--seed", str(seed)]

    from tqdm.auto import tqdm

    if note is None:
        def note(message: str) -> None:
            tqdm.write(message, file=sys.stderr)

    start = time.perf_counter()
    records: list[dict[str, Any]] = []
    run_key = fingerprint("reproduce", _RunSettings(quick=bool(quick), seed=int(seed)))
    with replace_dir(target, "reproduce", resume_key=run_key, keep_on_error=True) as tx:
        stage = tx.path
        done = read_completed(stage)
        bar = tqdm(SCRIPTS, desc="reproduce", unit="script", disable=not progress)
        try:
            for script in bar:
                bar.set_postfix_str(script.module)
                record = _run_script(script, stage, quick, seed, progress, done, target, note, backend)
                records.append(record)
                if record["ok"]:
                    done[script.module] = record
                    write_json_atomic(stage / COMPLETED_JSON, {"scripts": done})
        finally:
            bar.close()
        _keep_only(stage, [r for r in records if r["ok"]])
        report = _report(records, command, quick, seed, time.perf_counter() - start)
        write_json_atomic(stage / REPORT_JSON, report)
        write_text_atomic(stage / REPORT_MD, render_markdown(report))
    return report


def _keep_only(stage: Path, complete: list[dict[str, Any]]) -> None:
    """Leave in ``stage`` only the files of the ``complete`` records and their completion records:
    what failed or interrupted attempts (or other settings) left there must not reach the report's
    directory."""
    write_json_atomic(stage / COMPLETED_JSON, {"scripts": {r["script"]: r for r in complete}})
    keep = {COMPLETED_JSON, MANIFEST_NAME, *(name for r in complete for name in r["files"])}
    for p in stage.iterdir():
        if p.name not in keep and p.is_file():
            p.unlink()


@dataclass(frozen=True)
class _RunSettings:
    """What a whole reproduce run depends on (its resume key)."""

    quick: bool
    seed: int


def _report(records: list[dict[str, Any]], command: list[str], quick: bool, seed: int,
            wall: float) -> dict[str, Any]:
    """The content of report.json from the scripts' records (all of this run's settings)."""
    rows = _finding_rows(records)
    errors = [{"script": r["script"], "error": r["error"], "traceback": r.get("traceback", [])}
              for r in records if not r["ok"]]
    return {
        "title": TITLE,
        **provenance(),
        "command": list(command),
        "mode": "quick" if quick else "full",
        "quick": bool(quick),
        "seed": int(seed),
        "scripts": [{k: v for k, v in r.items() if k != "findings"} for r in records],
        "findings": rows,
        "errors": errors,
        "ok": not errors,
        "wall_time_s": wall,
    }


# ---------------------------------------------------------------------------
# rendering (from the report's data only)
# ---------------------------------------------------------------------------
def md_cell(value: Any) -> str:
    """Text of a markdown table cell: one line, pipes escaped."""
    return " ".join(str(value).split()).replace("|", "\\|")


def holds_mark(holds: bool | None) -> str:
    """✓ when the finding holds, ✗ when it does not, – when it was not measured."""
    return "–" if holds is None else ("✓" if holds else "✗")


QUICK_NOTE = (" This is a quick run (smoke-test budgets, mostly short trials): its holds column says "
              "little about the model; run without `--quick` for the measured findings.")
FINDINGS_HEADER = ("#", "finding", "source", "paper", "simulator (95% CI)", "holds")


def findings_table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of findings: one line per row of ``report["findings"]``."""
    lines = ["| " + " | ".join(FINDINGS_HEADER) + " |", "|---:|---|---|---|---|:---:|"]
    for r in rows:
        cells = [str(r["id"]), r["statement"], r["source"], r["paper"], r["value"], holds_mark(r["holds"])]
        lines.append("| " + " | ".join(md_cell(c) for c in cells) + " |")
    return "\n".join(lines)


def _config_table(report: dict[str, Any]) -> str:
    lines = ["| figure | script | trials | hours | robots | seed |", "|---|---|---:|---:|---:|---:|"]
    for s in report["scripts"]:
        cfg = s["config"] or {}
        cells = [s["label"], f"`{s['script']}`", cfg.get("trials", "–"), cfg.get("hours", "–"),
                 cfg.get("robots", "–"), cfg.get("seed", "–")]
        lines.append("| " + " | ".join(md_cell(c) for c in cells) + " |")
    return "\n".join(lines)


def _why_the_misses(report: dict[str, Any]) -> list[str]:
    """Lines explaining each missed finding, from the explanations a script returned (none: no lines)."""
    missed = {int(r["id"]) for r in report["findings"] if r["holds"] is False}
    lines: list[str] = []
    for s in report["scripts"]:
        why = {int(k): v for k, v in (s.get("explanations") or {}).items() if int(k) in missed}
        if why:
            lines += ["", f"Why the misses (measured by `{s['script']}`, its table is under "
                          f"\"{s['label']}\" below):", ""]
            lines += [f"- **Finding {fid}.** {md_cell(text)}" for fid, text in sorted(why.items())]
    return lines


def render_markdown(report: dict[str, Any]) -> str:
    """report.md from report.json's content (no other input)."""
    n_hold = sum(1 for r in report["findings"] if r["holds"])
    n_meas = sum(1 for r in report["findings"] if r["measured"])
    parts = [
        f"# {report['title']}",
        "",
        "Command:",
        "",
        "```",
        " ".join(report["command"]),
        "```",
        "",
        *([provenance_line(report), ""] if provenance_line(report) else []),
        f"tunnel-marl {report['tunnel_marl_version']}, {report['mode']} run, seed {report['seed']}. "
        "Each script's settings (trials per protocol or per cell, hours of robot time per trial):",
        "",
        _config_table(report),
        "",
        "## Findings",
        "",
        f"{n_hold} of {len(report['findings'])} findings hold ({n_meas} measured). The simulator's value is "
        "mean ± 95% CI over trials unless the cell says otherwise; each finding's test is in "
        "`tunnel_marl/evaluation/findings.py` and its numbers in `report.json`."
        + (QUICK_NOTE if report["quick"] else ""),
        "",
        findings_table(report["findings"]),
        *_why_the_misses(report),
        "",
        "## Figures",
    ]
    for s in report["scripts"]:
        data = f", data in `{s['json']}`" if s["ok"] else ""
        parts += ["", f"### {s['label']} (`{s['script']}`{data})", ""]
        if s["ok"]:
            parts += [f"![]({s['figure']})", "", s["caption"]]
            if s.get("table"):
                parts += ["", s["table"].rstrip()]
        else:
            parts += [f"Not produced: the script failed ({s['error']})."]
    if report["errors"]:
        parts += ["", "## Errors", ""]
        for e in report["errors"]:
            parts += [f"**{e['script']}**: {e['error']}", "", "```", *e["traceback"], "```", ""]
    return "\n".join(parts).rstrip() + "\n"
