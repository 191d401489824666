"""``calibrate.py search --ray [ADDRESS]``: the calibration search with its candidates as Ray Tune trials.

The same search as :func:`calibrate.search` (the same ranges, the current defaults and the
earlier searches' best scored first, Optuna's TPE with the search's seed and random
startup), run by :func:`tunnel_marl.evaluation.tune_sweep.run_sweep`: TPE is Tune's search
algorithm, and each candidate is scored by :func:`calibrate.candidate_record` in a Ray
worker (one CPU, one thread), ``workers`` at a time, on a local Ray or the cluster at
``address``.

Files in ``OUT``, as ``calibrate.py search`` writes them: ``search.json`` (the settings),
``candidates-ray.jsonl`` (one scored candidate a line, numbered in the order TPE drew them,
rewritten when a run ends), then ``calibration.json`` and ``candidates.jsonl.gz`` by
:func:`calibrate.summarize`. Tune's own state is ``OUT/tune/``: run the same command again
after an interruption and it resumes there (:func:`~tunnel_marl.evaluation.tune_sweep.run_sweep`),
keeping the scored candidates. A directory that holds a search run without ``--ray`` (an
Optuna journal), or one with other settings, is refused.
"""

from __future__ import annotations

import functools
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from tunnel_marl.experiments import calibrate as C
from tunnel_marl.experiments import common
from tunnel_marl.util.outputs import check_out_dir

__all__ = ["CANDIDATES", "TUNE_DIR", "search"]

CANDIDATES = "candidates-ray.jsonl"
TUNE_DIR = "tune"


def _score(fidelity: C.Fidelity, seed: int, values: dict[str, float]) -> dict[str, Any]:
    """One candidate in a Ray worker: its score, and its whole record as JSON text."""
    rec = C.candidate_record(-1, values, fidelity, seed, threads=1)
    return {"score": rec["score"], "record": json.dumps(common.jsonable(rec))}


def _first_points(settings: C.Search) -> list[dict[str, float]]:
    """The current defaults, then the earlier searches' best candidates, as points of the space."""
    points = [C.defaults_as_values()]
    for rec in C.earlier_best(settings.start_from, settings.start_top):
        model, adaptive = rec["model"], rec["adaptive"]
        values = {k: model["speed_in"] if k == "speed" else model[k] for k in C.MODEL_RANGES}
        values.update({k: adaptive[k] for k in C.POLICY_RANGES})
        points.append({k: C.in_range(k, v) for k, v in values.items()})
    return points


def _check_out(outdir: Path, settings: C.Search) -> None:
    """ValueError unless ``outdir`` is new, empty, or holds a Ray search with these settings (and
    can be written: :func:`tunnel_marl.util.outputs.check_out_dir`)."""
    check_out_dir(outdir, kind="calibrate", replaced=False)
    if (outdir / C.JOURNAL).exists():
        raise ValueError(f"{outdir} holds a search run without --ray: resume it without --ray, "
                         "or choose another --out")
    stored = outdir / C.SETTINGS
    saved = json.loads(stored.read_text(encoding="utf-8")) if stored.exists() else None
    if saved is not None and saved.get("fingerprint") != settings.fingerprint():
        raise ValueError(f"{outdir} holds a search with other settings; use another --out or the same "
                         "settings to resume it")
    if saved is None and outdir.is_dir() and any(outdir.iterdir()):
        raise ValueError(f"--out {outdir} exists and holds no calibration search: choose another directory")


def search(out: str, settings: C.Search, workers: int = 2, progress: bool = True,
           address: str | None = None) -> dict[str, Any]:
    """Run (or resume) the search in ``out`` on Ray Tune until ``settings.candidates`` are scored."""
    from tunnel_marl.evaluation.ray_backend import check_ready
    from tunnel_marl.evaluation.tune_sweep import run_sweep

    outdir = Path(out)
    _check_out(outdir, settings)
    address = check_ready(address)   # an unreachable cluster fails before any file is written
    started = time.time()
    outdir.mkdir(parents=True, exist_ok=True)
    common.write_json_atomic(outdir / C.SETTINGS, {"settings": asdict(settings),
                                                   "fingerprint": settings.fingerprint(), "backend": "ray"})
    objective = functools.partial(_score, settings.fidelity, settings.seed)
    result = run_sweep(objective, {**C.MODEL_RANGES, **C.POLICY_RANGES}, settings.candidates, outdir,
                       seed=settings.seed, name=TUNE_DIR, n_startup_trials=settings.startup,
                       points_to_evaluate=_first_points(settings), max_concurrent=workers, address=address)
    lines = []
    for cand in sorted(result.candidates, key=lambda c: c["index"]):
        rec = json.loads(cand["results"]["record"])
        rec["number"] = cand["index"]
        lines.append(json.dumps(rec) + "\n")
    common.write_text_atomic(outdir / CANDIDATES, "".join(lines))
    if progress:
        rest = f" ({result.unfinished} to go: run the command again to resume)" if result.unfinished else ""
        print(f"{len(lines)} of {settings.candidates} candidates scored on Ray{rest}")
    return C.summarize(str(outdir), elapsed_s=time.time() - started)
