"""Calibrate the model's free parameters against the paper's findings (MODEL.md table).

Each candidate is a full parameter set (speeds, maneuver and jam times, dig time and grab
failure, load per trip, home maneuvers, pellet loss, eta and xi of the Adaptive rule),
drawn by Optuna's TPE sampler inside ranges kept physically plausible for a small wheeled
robot (``MODEL_RANGES``, ``POLICY_RANGES``). Every candidate is scored on all eight
findings, measured by the report's own functions (``experiments/findings.py``):
``trials`` trials of 3 h of each of Active, Reversal and Adaptive on a growing tunnel
(findings 1-6 and 8), and a fixed-length sweep of P_r over ``sweep_lengths`` (finding 7,
``sweep_trials`` trials of ``sweep_hours`` per cell). Each candidate records which findings
hold (their confidence-interval tests at those trials), the measured values, and a loss
per finding (0 when it holds at the stated tolerance, growing with the distance); the
search minimizes the weighted sum of squared losses.

    python experiments/calibrate.py search --candidates 10000 --workers 2 --out runs/cal
    python experiments/calibrate.py search --quick --out /tmp/cal       # seconds
    python experiments/calibrate.py summarize runs/cal
    python experiments/calibrate.py validate runs/cal --top 5 --trials 200 --seed 100

``search --ray [ADDRESS]`` is the same search with its candidates as Ray Tune trials, on a local
Ray or the cluster at ADDRESS (:func:`search_on_ray`, whose section below says what it writes).

``search`` stores its trials in an Optuna journal (``OUT/study.journal``) and every scored
candidate as one JSON line (``OUT/candidates-<worker>.jsonl``, appended and flushed per
candidate): run the same command again after an interruption and it resumes, counting only
the candidates that were scored; a search with other settings in OUT, or scored on another
version of the environment (search.json records it), is refused. A search
directory kept without its journal (``search.json`` and ``candidates.jsonl.gz``, as in
``docs/calibration``, copied to OUT) resumes too: its candidates are replayed into a new
journal first (:func:`replay`). At the
end it writes ``OUT/calibration.json`` (the settings, how many candidates hold each finding,
the best candidates) and ``OUT/candidates.jsonl.gz`` (every candidate). ``validate``
re-scores the best candidates of finished searches on a seed no search used, with more
trials and the report's full Fig. 3A sweep (1-20 BL x 11 P_r), into a directory that
replaces its ``--out`` as one step, as the figure scripts' (files of yours there are kept,
under a new name when ``validate`` writes one of that name:
:class:`tunnel_marl.util.outputs.replace_dir`). ``--out`` of both is checked before any work
(:func:`tunnel_marl.util.outputs.check_out_dir`); a bad input is one line on stderr and exit
status 2.
"""

from __future__ import annotations

import argparse
import functools
import gzip
import hashlib
import importlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numba
import numpy as np

from tunnel_marl._version import provenance, require_env_version
from tunnel_marl.evaluation import findings as F
from tunnel_marl.evaluation.evaluate import SECONDS_PER_HOUR, EvalResult, evaluate
from tunnel_marl.experiments import common
from tunnel_marl.model.limits import check_real
from tunnel_marl.model.params import TunnelParams, make_params
from tunnel_marl.policies import Adaptive, make_policy
from tunnel_marl.util.config_flags import usage_error
from tunnel_marl.util.formatting import shown_path
from tunnel_marl.util.outputs import atomic_path, check_out_dir, replace_dir

# (low, high, log scale) of each searched model parameter; the paper's fixed values
# (L0 = 1 BL, 300 g per BL, T_r = 60 s, 3 robots, 3 h, alpha = 0.6, gamma = 0.9) are not searched.
MODEL_RANGES: dict[str, tuple[float, float, bool]] = {
    "speed": (0.05, 0.3, False),          # BL/s, in and out: 1-6 cm/s for a 15-20 cm robot
    "dig_time": (5.0, 60.0, True),        # s per grab attempt
    "grab_success": (0.3, 1.0, False),
    "load_mean": (5.0, 40.0, False),      # g per successful trip
    "exit_face_time": (3.0, 30.0, True),  # s
    "dump_time": (5.0, 60.0, True),       # s
    "exit_home_time": (5.0, 90.0, True),  # s
    "turn_time": (2.0, 15.0, True),       # s
    "contact_time": (2.0, 40.0, True),    # s, mean head-on attempt of a pair ("seconds to tens of seconds")
    "pass_success": (0.1, 0.9, False),
    "jam_exponent": (1.0, 4.0, False),    # MODEL.md: jam resolution grows steeply with size (3-robot >= 2x)
    "follow_gap": (0.0, 0.5, False),      # BL
    "face_push": (0.0, 0.9, False),       # a grab spoiled per robot queued in contact behind the digger
    "speed_spread": (0.0, 0.3, False),    # hardware spread of the robots' speeds
    "collision_time": (0.0, 40.0, False),  # s, the Collision state's turning maneuvers (0: none)
}
POLICY_RANGES: dict[str, tuple[float, float, bool]] = {
    "eta": (0.05, 1.0, False),
    "xi": (0.0005, 0.2, True),
}
PROTOCOLS = common.PROTOCOLS   # the paper's three controllers
WEIGHTS = {"1_ordering": 100.0, "7_sweep": 100.0, "3_adaptive_length": 10.0, "6_gini": 10.0,
           "8_traces": 10.0, "7_shape": 10.0, "5_contact": 1.0, "2_early_alike": 1.0, "4_outside": 1.0}
"""MODEL.md's priority in three tiers, a factor 10 apart: findings 1 and 7 (the ordering and the
trade-off behind Eq. 1) first; then 3, 6, 8 and the shape of finding 7 (steeper below 5 BL, low
but not zero at 10 BL);
then 5, 2 and 4. (The first search, seed 30, weighted 1 and 7 by 3, 3, 6 and 8 by 1 and 2, 4
and 5 by 0.5, on squared losses: findings 4 and 5, which no candidate came near, drove it.)"""


@dataclass(frozen=True)
class Fidelity:
    """How many trials score one candidate."""

    trials: int = 16
    """Trials of ``hours`` per protocol on the growing tunnel (findings 1-6, 8)."""
    hours: float = 3.0
    sweep_lengths: tuple[float, ...] = (2.0, 3.0, 5.0, 8.0, 10.0, 12.0, 15.0)
    """Fixed tunnel lengths (BL) of the finding-7 sweep."""
    sweep_p: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
    """Reversal probabilities swept at each length."""
    sweep_trials: int = 8
    sweep_hours: float = 0.5


REPORT_FIDELITY = Fidelity(trials=200, sweep_lengths=tuple(float(v) for v in range(1, 21)),
                           sweep_p=tuple(round(0.1 * i, 10) for i in range(11)), sweep_trials=200,
                           sweep_hours=1.0)
"""What ``tunnel-marl reproduce`` measures (200 trials of 3 h; Fig. 3A, 1-20 BL x 11 P_r x 200
trials of 1 h): ``validate`` uses it, with its own trial count for the growing tunnel."""


def in_range(name: str, value: float) -> float:
    """``value`` clipped to the searched range of parameter ``name``."""
    lo, hi, _ = {**MODEL_RANGES, **POLICY_RANGES}[name]
    return float(min(max(float(value), lo), hi))


def split(values: dict[str, float]) -> tuple[dict[str, float], dict[str, float]]:
    """Candidate values -> (TunnelParams overrides, Adaptive kwargs)."""
    model = {k: v for k, v in values.items() if k in MODEL_RANGES}
    speed = model.pop("speed", None)
    if speed is not None:
        model["speed_in"] = model["speed_out"] = speed
    policy = {k: v for k, v in values.items() if k in POLICY_RANGES}
    return model, policy


def _defaults() -> dict[str, float]:
    d = TunnelParams()
    values = {name: float(getattr(d, name)) for name in MODEL_RANGES if name != "speed"}
    values["speed"] = float(d.speed_in)
    a = Adaptive()
    values.update(eta=float(a.eta), xi=float(a.xi))
    return values


def defaults_as_values() -> dict[str, float]:
    """The current defaults as a point of the search space: each clipped to its searched range
    (:func:`defaults_outside_ranges` names the ones that are)."""
    return {k: in_range(k, v) for k, v in _defaults().items()}


def defaults_outside_ranges() -> str:
    """``""``, or a line naming every default that lies outside its searched range and the value the
    search's first candidate (the defaults) takes instead; printed when a search starts, so that the
    first candidate is never taken for the defaults themselves."""
    clipped = [f"{k} = {v:g} (searched {lo:g}-{hi:g}; the candidate takes {in_range(k, v):g})"
               for k, v in _defaults().items()
               for lo, hi, _ in [{**MODEL_RANGES, **POLICY_RANGES}[k]] if in_range(k, v) != v]
    return ("calibrate: defaults outside the searched ranges, clipped in the first candidate: "
            + "; ".join(clipped)) if clipped else ""


def _note_clipped_defaults() -> None:
    note = defaults_outside_ranges()
    if note:
        print(note, file=sys.stderr)


# ---------------------------------------------------------------------------
# measuring one candidate
# ---------------------------------------------------------------------------
def run_protocols(params: TunnelParams, trials: int, seed: int, adaptive: dict[str, float] | None,
                  threads: int | None = None) -> dict[str, EvalResult]:
    """Active, Reversal and Adaptive (``adaptive``: its kwargs) on ``trials`` trials of ``seed``."""
    return {name: evaluate(make_policy(name, **(adaptive or {}) if name == "adaptive" else {}), params,
                           num_trials=trials, seed=seed, record_every=300.0, threads=threads)
            for name in PROTOCOLS}


def run_sweep(model: dict[str, float], fid: Fidelity, seed: int,
              threads: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Fig. 3A sweep of :mod:`fig3a_reversal_sweep` at the fidelity ``fid``."""
    from tunnel_marl.experiments import fig3a_reversal_sweep as fig3a

    cfg = fig3a.Config(trials=fid.sweep_trials, hours=fid.sweep_hours, seed=seed, progress=False,
                       lengths=tuple(fid.sweep_lengths), p_grid=tuple(fid.sweep_p), params=dict(model))
    return fig3a.run_sweep(cfg, threads=threads)


def measure(model: dict[str, float], adaptive: dict[str, float], fid: Fidelity, seed: int,
            threads: int | None = None) -> list[F.Measured]:
    """Findings 1-8 of one candidate, measured as the report measures them (at ``fid``)."""
    params = make_params(trial_duration=fid.hours * SECONDS_PER_HOUR, **model)
    results = run_protocols(params, fid.trials, seed, adaptive, threads)
    measured = F.protocol_findings(results)
    measured.append(F.finding_7(*run_sweep(model, fid, seed, threads)))
    measured.append(F.finding_8(results["adaptive"]))
    return measured


def losses_of(measured: list[F.Measured]) -> dict[str, float]:
    """A loss per finding from its measured numbers: 0 when the finding holds at the stated
    tolerance, else the distance outside it in units of that tolerance."""
    m = {x.finding.id: x.numbers for x in measured}
    relu = lambda v: max(float(v), 0.0)  # noqa: E731

    def off(value: float, target: float, tol: float) -> float:
        """Distance outside target +/- tol, in units of tol."""
        return relu(abs(value - target) - tol) / tol

    n1, n4, n5, n6, n7, n8 = m[1], m[4], m[5], m[6], m[7], m[8]
    # 1: both differences above their 95% half-widths, in units of 5% of the lower mass
    (d_ra, h_ra), (d_ar, h_ar) = n1["reversal_minus_active"], n1["adaptive_minus_reversal"]
    ordering = (relu(h_ra - d_ra) / max(0.05 * n1["active"][0], 1.0)
                + relu(h_ar - d_ar) / max(0.05 * n1["reversal"][0], 1.0))
    out = {p: v[0] for p, v in n4["mean"].items()}
    contact = {p: v[0] for p, v in n5["mean"].items()}
    best, lengths = np.asarray(n7["best_p_reverse"]), np.asarray(n7["lengths"])
    i_short = int(np.argmin(np.abs(lengths - F.SHORT_BL)))
    i_long = int(np.argmin(np.abs(lengths - F.LONG_BL)))
    rise = float(np.maximum(np.diff(best), 0.0).sum())
    i_mid = int(np.argmin(np.abs(lengths - F.MID_BL)))
    sweep = (relu(F.SHORT_MIN_P - best[i_short]) / 0.2 + relu(best[i_long] - F.LONG_MAX_P) / 0.2
             + rise / 0.2 + (0.0 if n7["falls_beyond_noise"] else 0.5) + 0.5 * len(n7["valleys_at"]))
    mid = relu(F.MID_P[0] - best[i_mid]) / 0.2 + relu(best[i_mid] - F.MID_P[1]) / 0.2
    return {
        "1_ordering": ordering,
        "2_early_alike": relu(m[2]["early_spread"] - F.EARLY_SPREAD) / 0.1,
        "3_adaptive_length": relu(F.LENGTH_TARGET - m[3]["length"][0]) / 2.0,
        "4_outside": (off(out["active"], F.OUTSIDE_TARGET, F.OUTSIDE_TOL)
                      + off(out["reversal"], F.OUTSIDE_TARGET, F.OUTSIDE_TOL)
                      + relu(max(out["active"], out["reversal"]) + 0.02 - out["adaptive"]) / 0.05),
        "5_contact": (relu(F.CONTACT_MIN - contact["active"]) / 0.05
                      + relu(F.CONTACT_MIN - contact["reversal"]) / 0.05
                      + off(contact["adaptive"], F.ADAPTIVE_CONTACT_TARGET, F.ADAPTIVE_CONTACT_TOL)),
        "6_gini": (off(n6["reversal"][0], F.GINI_REVERSAL_TARGET, F.GINI_REVERSAL_TOL)
                   + off(n6["adaptive_last_hour"][0], F.GINI_ADAPTIVE_TARGET, F.GINI_ADAPTIVE_TOL)),
        "7_sweep": sweep,
        "7_shape": (0.0 if n7["steeper_below_5"] else 1.0) + mid,
        "8_traces": (relu(n8["relative_error"][0] - 0.25) / 0.1
                     + relu(n8["pe_spread_start"][0] - n8["pe_spread_end"][0] + 0.01) / 0.05),
    }


UNMEASURED_LOSS = 10.0
"""The loss of a finding the run could not measure (a NaN, e.g. a statistic over no trials)."""


def score(losses: dict[str, float]) -> float:
    """Weighted sum of the losses (a NaN loss counts as :data:`UNMEASURED_LOSS`)."""
    return float(sum(WEIGHTS[k] * (UNMEASURED_LOSS if math.isnan(v) else v) for k, v in losses.items()))


def candidate_record(number: int, values: dict[str, float], fid: Fidelity, seed: int,
                     threads: int | None = None) -> dict[str, Any]:
    """Everything one scored candidate leaves: its parameters, the findings that hold, every loss,
    the score and each finding's measured value."""
    model, adaptive = split(values)
    measured = measure(model, adaptive, fid, seed, threads)
    losses = losses_of(measured)
    return {"number": int(number), "score": score(losses), "losses": losses,
            "holds": sorted(x.finding.id for x in measured if x.holds),
            "values": {x.finding.id: x.value for x in measured},
            "model": model, "adaptive": adaptive}


# ---------------------------------------------------------------------------
# the search: Optuna TPE over a journal, resumable, in worker processes
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Search:
    """Settings of one search (what its storage was made with)."""

    candidates: int = 10000
    seed: int = 30
    """Seed of the sampler and of every simulation of the search."""
    fidelity: Fidelity = Fidelity()
    startup: int = 200
    """Random candidates before TPE takes over."""
    start_from: tuple[str, ...] = ()
    """Directories of earlier searches: their ``start_top`` best candidates (by this search's
    score of their stored losses) are scored first, after the current defaults."""
    start_top: int = 20

    def fingerprint(self) -> str:
        """What a resumed search must share with the stored one (the candidate count may grow)."""
        d = asdict(self)
        d.pop("candidates")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


SETTINGS = "search.json"
JOURNAL = "study.journal"


def _check_model(saved: dict[str, Any], outdir: Path) -> None:
    """A stored search resumes only on the environment version its candidates were scored on
    (``saved``: its search.json; one written before search.json held the version passes)."""
    require_env_version(saved.get("env_version"), f"{outdir} holds a search scored",
                        "its candidates would mix two models; use another --out", unrecorded_ok=True)


def _settings_record(settings: Search, **extra: Any) -> dict[str, Any]:
    """search.json's content: the settings, their fingerprint and the environment version."""
    return {"settings": asdict(settings), "fingerprint": settings.fingerprint(), **provenance(), **extra}


def _storage(out: Path):
    import optuna
    from optuna.storages.journal import JournalFileBackend

    return optuna.storages.JournalStorage(JournalFileBackend(str(out / JOURNAL)))


def _study(out: Path, search: Search, create: bool):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.samplers.TPESampler(seed=search.seed + (os.getpid() if not create else 0),
                                         n_startup_trials=search.startup)
    return optuna.create_study(study_name="calibration", storage=_storage(out), sampler=sampler,
                               direction="minimize", load_if_exists=True)


def scored(out: Path) -> dict[int, dict[str, Any]]:
    """Every candidate scored so far in ``out``, by trial number: those of its packed
    ``candidates.jsonl.gz`` (all a finished search holds, or a kept one as in ``docs/calibration``)
    and of its per-worker files (the last line of each may be cut by an interruption and is
    skipped)."""
    found: dict[int, dict[str, Any]] = {}
    packed = out / "candidates.jsonl.gz"
    texts = [gzip.decompress(packed.read_bytes()).decode("utf-8")] if packed.exists() else []
    texts += [path.read_text(encoding="utf-8") for path in sorted(out.glob("candidates-*.jsonl"))]
    for text in texts:
        for line in text.splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            found[int(rec["number"])] = rec
    return found


def current_losses(rec: dict[str, Any]) -> dict[str, float]:
    """A stored candidate's losses under the current :data:`WEIGHTS` keys. Records of the first
    search (seed 30) have no ``7_shape``: their ``7_sweep`` added 0.25 when the best P_r did not
    fall more steeply below 5 BL than beyond, which their finding-7 value states."""
    losses = dict(rec["losses"])
    if "7_shape" not in losses:
        shape = 1.0 if "not steeper below 5 BL" in rec["values"]["7"] else 0.0
        losses["7_shape"] = shape
        losses["7_sweep"] = max(losses["7_sweep"] - 0.25 * shape, 0.0)
    return losses


def earlier_best(paths: tuple[str, ...], top: int) -> list[dict[str, Any]]:
    """The ``top`` candidates of the searches in ``paths`` with the lowest current score."""
    pool = [rec for path in paths for rec in scored(Path(path)).values()]
    if paths and not pool:
        raise ValueError(f"no scored candidates in {', '.join(paths)}")
    return sorted(pool, key=lambda r: score(current_losses(r)))[:top]


def _worker(args: tuple[str, Search, int, int]) -> int:
    """One search process: TPE trials until the study holds ``search.candidates`` complete ones."""
    import optuna

    out_s, search, worker, threads = args
    out = Path(out_s)
    study = _study(out, search, create=False)
    log = open(out / f"candidates-{worker}.jsonl", "a", encoding="utf-8")   # noqa: SIM115
    space = {**MODEL_RANGES, **POLICY_RANGES}

    def objective(trial: optuna.Trial) -> float:
        values = {name: trial.suggest_float(name, lo, hi, log=lg) for name, (lo, hi, lg) in space.items()}
        rec = candidate_record(trial.number, values, search.fidelity, search.seed, threads)
        log.write(json.dumps(common.jsonable(rec)) + "\n")
        log.flush()
        os.fsync(log.fileno())
        return rec["score"]

    stop = optuna.study.MaxTrialsCallback(search.candidates, states=(optuna.trial.TrialState.COMPLETE,))
    try:
        study.optimize(objective, callbacks=[stop], gc_after_trial=False)
    finally:
        log.close()
    return worker


def _logged(out: Path) -> int:
    """Complete lines in the per-worker candidate files of ``out`` (the progress bar's cheap count
    of scored candidates)."""
    return sum(path.read_bytes().count(b"\n") for path in out.glob("candidates-*.jsonl"))


def candidate_values(rec: dict[str, Any]) -> dict[str, float]:
    """A scored candidate as a point of the search space (the inverse of :func:`split`)."""
    values = {k: float(v) for k, v in rec["model"].items() if k in MODEL_RANGES}
    values["speed"] = float(rec["model"]["speed_in"])
    values.update({k: float(v) for k, v in rec["adaptive"].items() if k in POLICY_RANGES})
    return values


def replay(study: Any, records: dict[int, dict[str, Any]]) -> None:
    """Give a new study the scored candidates of a search kept without its journal (as
    ``docs/calibration`` keeps them), as complete trials of the same numbers and scores, so that
    TPE goes on from their history and new candidates are numbered after them (a number no record
    holds becomes a failed trial)."""
    import optuna
    from optuna.distributions import FloatDistribution

    space = {**MODEL_RANGES, **POLICY_RANGES}
    dists = {name: FloatDistribution(lo, hi, log=lg) for name, (lo, hi, lg) in space.items()}
    trials = []
    for number in range(max(records, default=-1) + 1):
        rec = records.get(number)
        if rec is None:
            trials.append(optuna.trial.create_trial(state=optuna.trial.TrialState.FAIL))
            continue
        values = candidate_values(rec)
        if set(values) != set(space):
            raise ValueError(f"candidate {number} does not have this search's parameters")
        params = {k: in_range(k, values[k]) for k in space}
        trials.append(optuna.trial.create_trial(params=params, distributions=dists,
                                                value=float(rec["score"])))
    study.add_trials(trials)


def search(out: str, settings: Search, workers: int = 2, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) a search in ``out`` until ``settings.candidates`` candidates are scored. A
    search directory kept without its journal (``search.json`` and ``candidates.jsonl.gz``, as in
    ``docs/calibration``, copied elsewhere) resumes too: its candidates are replayed into a new
    journal first (:func:`replay`)."""
    import optuna

    check_out_dir(out, kind="calibrate", replaced=False)   # a search resumes in place
    outdir = Path(out)
    stored = outdir / SETTINGS
    if stored.exists():
        try:
            saved = json.loads(stored.read_text(encoding="utf-8"))
        except ValueError:
            raise ValueError(f"{stored} is not a readable search settings file") from None
        if saved.get("fingerprint") != settings.fingerprint():
            raise ValueError(f"{outdir} holds a search with other settings ({saved.get('settings')}); "
                             f"use another --out or the same settings to resume it")
        _check_model(saved, outdir)
    elif outdir.exists() and any(outdir.iterdir()):
        raise ValueError(f"--out {outdir} exists and holds no calibration search: choose another directory")
    outdir.mkdir(parents=True, exist_ok=True)
    common.write_json_atomic(stored, _settings_record(settings))
    journal_missing = not (outdir / JOURNAL).exists()   # a new search, or a kept one to replay
    study = _study(outdir, settings, create=True)
    if journal_missing:
        replay(study, scored(outdir))
    done = {t.number for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE}
    if not done:
        _note_clipped_defaults()
        study.enqueue_trial(defaults_as_values(), skip_if_exists=True)   # the current defaults first
        for rec in earlier_best(settings.start_from, settings.start_top):
            values = candidate_values(rec)
            study.enqueue_trial({k: in_range(k, v) for k, v in values.items()}, skip_if_exists=True)
    # trials cut by an interruption never completed: mark them failed so they are not counted
    storage = _storage(outdir)
    for t in study.get_trials(deepcopy=False):
        if t.state == optuna.trial.TrialState.RUNNING:
            storage.set_trial_state_values(t._trial_id, optuna.trial.TrialState.FAIL)
    remaining = settings.candidates - len(done)
    started = time.time()
    if remaining > 0:
        # the threads numba may use here (an affinity mask or NUMBA_NUM_THREADS may allow fewer
        # than the machine's CPUs), shared among the workers
        threads = max(1, int(numba.config.NUMBA_NUM_THREADS) // max(1, workers))
        from tqdm.auto import tqdm

        with tqdm(total=settings.candidates, initial=len(done), desc="candidates", unit="cand",
                  disable=not progress) as bar:
            jobs = [(str(outdir), settings, w, threads) for w in range(workers)]
            if workers == 1:
                _worker(jobs[0])
            else:
                with common.process_pool(workers) as pool:
                    futures = [pool.submit(_worker, j) for j in jobs]
                    kept = len(done) - _logged(outdir)
                    while not all(f.done() for f in futures):
                        time.sleep(2.0)
                        bar.update(max(0, kept + _logged(outdir) - bar.n))
                    for f in futures:
                        f.result()
            bar.update(max(0, len(scored(outdir)) - bar.n))
    return summarize(str(outdir), elapsed_s=time.time() - started)


def summarize(out: str, top: int = 50, elapsed_s: float | None = None) -> dict[str, Any]:
    """Write ``OUT/calibration.json`` (settings, counts, the ``top`` best by the current score) and
    ``OUT/candidates.jsonl.gz`` from the candidates scored in ``out``; returns the summary."""
    outdir = Path(out)
    try:
        settings = json.loads((outdir / SETTINGS).read_text(encoding="utf-8"))["settings"]
    except (OSError, ValueError, KeyError):
        raise ValueError(f"{outdir} holds no calibration search (no readable {SETTINGS})") from None
    records = sorted(scored(outdir).values(), key=lambda r: score(current_losses(r)))
    holds = {str(k): sum(k in r["holds"] for r in records) for k in range(1, 9)}
    key = {"1 and 7": (1, 7), "1, 3 and 7": (1, 3, 7), "1, 3, 6, 7 and 8": (1, 3, 6, 7, 8)}
    together = {name: sum(all(k in r["holds"] for k in ks) for r in records) for name, ks in key.items()}
    summary = {**provenance(), "settings": settings, "scored": len(records), "weights": WEIGHTS,
               "model_ranges": MODEL_RANGES, "policy_ranges": POLICY_RANGES,
               "holds_count": holds, "holds_together": together, "best": records[:top]}
    if elapsed_s is not None:
        summary["elapsed_s_this_run"] = elapsed_s
    common.write_json_atomic(outdir / "calibration.json", summary)
    with atomic_path(outdir / "candidates.jsonl.gz") as tmp, gzip.open(tmp, "wt", encoding="utf-8") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
    return summary


# ---------------------------------------------------------------------------
# validation on a seed no search used
# ---------------------------------------------------------------------------
TIERS = ((1, 7), (3, 6, 8), (2, 4, 5))
"""MODEL.md's priority of the findings, tier by tier (the order in which conflicts are decided)."""
RANKS = ("score", "priority")


def priority_key(rec: dict[str, Any]) -> tuple[float, ...]:
    """Sort key of a candidate by MODEL.md's priority: more findings of the first tier held, then of
    the second, then of the third; ties by the current score."""
    held = set(rec["holds"])
    return (*(-float(sum(k in held for k in tier)) for tier in TIERS), score(current_losses(rec)))


def finalists(paths: list[str], top: int, rank: str = "score") -> list[dict[str, Any]]:
    """The ``top`` candidates over the searches (directories or their calibration.json files), by
    ``rank``: ``"score"``, the lowest current score (each calibration.json holds its best 50 by its
    own score); ``"priority"``, :func:`priority_key` over every candidate a search directory holds
    (its candidates files)."""
    if rank not in RANKS:
        raise ValueError(f"rank must be one of {', '.join(RANKS)}, got {rank!r}")
    pool = []
    for path in paths:
        p = Path(path)
        file = p / "calibration.json" if p.is_dir() else p
        if rank == "priority":
            if not p.is_dir():
                raise ValueError(f"--rank priority reads every candidate of a search directory; "
                                 f"{p} is not one")
            pool += [dict(c, source=str(file)) for c in scored(p).values()]
            continue
        try:
            saved = json.loads(file.read_text(encoding="utf-8"))
            pool += [dict(c, source=str(file)) for c in saved["best"]]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{file} is not a readable calibration.json "
                             f"({type(exc).__name__}: {exc})") from None
    if not pool:
        raise ValueError(f"no candidates in {', '.join(map(str, paths))}")
    key = (lambda c: score(current_losses(c))) if rank == "score" else priority_key
    return sorted(pool, key=key)[:top]


def validate(paths: list[str], top: int = 5, trials: int = 200, seed: int = 100,
             out: str = "runs/calibration-validation", progress: bool = True,
             fidelity: Fidelity | None = None, rank: str = "score",
             xi: float | None = None) -> dict[str, Any]:
    """Re-score the best candidates of finished searches (:func:`finalists` by ``rank``) on ``seed``
    (which no search used), with all eight findings measured as the report measures them
    (``fidelity``; default the report's, with ``trials`` trials per protocol); ``xi``, when given,
    replaces every finalist's Adaptive xi (as the defaults' xi was set below the searched range),
    and each entry records the Adaptive settings measured. Writes
    ``validation.json`` after each finalist into a staging directory that replaces ``out`` as one
    step at the end (:class:`tunnel_marl.util.outputs.replace_dir`), ``out`` checked first."""
    xi = None if xi is None else check_real("xi", xi, 0.0, 1.0)   # Adaptive's own check, before any work
    target = check_out_dir(out, kind="calibrate-validate")
    fid = fidelity or replace(REPORT_FIDELITY, trials=trials)
    chosen = finalists(paths, top, rank)
    report: dict[str, Any] = {**provenance(), "sources": [str(p) for p in paths], "seed": seed,
                              "rank": rank, "xi": xi, "fidelity": asdict(fid), "finalists": []}
    with replace_dir(target, "calibrate-validate") as tx:
        for cand in chosen:
            adaptive = cand["adaptive"] if xi is None else {**cand["adaptive"], "xi": float(xi)}
            measured = measure(cand["model"], adaptive, fid, seed)
            losses = losses_of(measured)
            entry = {"number": cand["number"], "source": cand["source"],
                     "search_score": score(current_losses(cand)),
                     "search_holds": cand["holds"], "score": score(losses), "losses": losses,
                     "model": cand["model"], "adaptive": adaptive,
                     "holds": sorted(m.finding.id for m in measured if m.holds),
                     "findings": F.as_dicts(measured)}
            report["finalists"].append(entry)
            common.write_json_atomic(tx.path / "validation.json", report)
            if progress:
                marks = " ".join(f"{m.finding.id}{'+' if m.holds else '-'}" for m in measured)
                print(f"candidate {cand['number']} of {cand['source']}: {len(entry['holds'])} hold ({marks})",
                      flush=True)
    return report


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------
# ---------------------------------------------------------------------------
# the same search on Ray Tune (calibrate.py search --ray [ADDRESS])
# ---------------------------------------------------------------------------
# The same search as :func:`search` (the same ranges, the current defaults and the earlier
# searches' best scored first, Optuna's TPE with the search's seed and random startup), run by
# :func:`tunnel_marl.evaluation.tune_sweep.run_sweep`: TPE is Tune's search algorithm, and each
# candidate is scored by :func:`candidate_record` in a Ray worker (one CPU, one thread),
# ``workers`` at a time, on a local Ray or the cluster at ``address``. Files in ``OUT``, as
# ``search`` writes them: ``search.json`` (the settings), ``candidates-ray.jsonl`` (one scored
# candidate a line, numbered in the order TPE drew them, rewritten when a run ends), then
# ``calibration.json`` and ``candidates.jsonl.gz`` by :func:`summarize`. Tune's own state is
# ``OUT/tune/``: run the same command again after an interruption and it resumes there, keeping
# the scored candidates. A directory that holds a search run without ``--ray`` (an Optuna
# journal), or one with other settings, is refused.
RAY_CANDIDATES = "candidates-ray.jsonl"
"""The scored candidates of a search on Ray Tune, one a line (rewritten when a run ends)."""
TUNE_DIR = "tune"
"""Ray Tune's own state of a search on it, inside its directory."""


def ray_trial_score(fidelity: Fidelity, seed: int, values: dict[str, float]) -> dict[str, Any]:
    """One candidate in a Ray worker: its score, and its whole record as JSON text."""
    rec = candidate_record(-1, values, fidelity, seed, threads=1)
    return {"score": rec["score"], "record": json.dumps(common.jsonable(rec))}


def _first_points(settings: Search) -> list[dict[str, float]]:
    """The current defaults, then the earlier searches' best candidates, as points of the space."""
    _note_clipped_defaults()
    points = [defaults_as_values()]
    for rec in earlier_best(settings.start_from, settings.start_top):
        model, adaptive = rec["model"], rec["adaptive"]
        values = {k: model["speed_in"] if k == "speed" else model[k] for k in MODEL_RANGES}
        values.update({k: adaptive[k] for k in POLICY_RANGES})
        points.append({k: in_range(k, v) for k, v in values.items()})
    return points


def _check_ray_out(outdir: Path, settings: Search) -> None:
    """ValueError unless ``outdir`` is new, empty, or holds a Ray search with these settings (and
    can be written: :func:`tunnel_marl.util.outputs.check_out_dir`)."""
    check_out_dir(outdir, kind="calibrate", replaced=False)
    if (outdir / JOURNAL).exists():
        raise ValueError(f"{outdir} holds a search run without --ray: resume it without --ray, "
                         "or choose another --out")
    stored = outdir / SETTINGS
    saved = json.loads(stored.read_text(encoding="utf-8")) if stored.exists() else None
    if saved is not None and saved.get("fingerprint") != settings.fingerprint():
        raise ValueError(f"{outdir} holds a search with other settings; use another --out or the same "
                         "settings to resume it")
    if saved is not None:
        _check_model(saved, outdir)
    if saved is None and outdir.is_dir() and any(outdir.iterdir()):
        raise ValueError(f"--out {outdir} exists and holds no calibration search: choose another directory")


def search_on_ray(out: str, settings: Search, workers: int = 2, progress: bool = True,
                  address: str | None = None) -> dict[str, Any]:
    """Run (or resume) the search in ``out`` on Ray Tune until ``settings.candidates`` are scored."""
    from tunnel_marl.evaluation.ray_backend import check_ready
    from tunnel_marl.evaluation.tune_sweep import run_sweep

    outdir = Path(out)
    _check_ray_out(outdir, settings)
    address = check_ready(address)   # an unreachable cluster fails before any file is written
    started = time.time()
    outdir.mkdir(parents=True, exist_ok=True)
    common.write_json_atomic(outdir / SETTINGS, _settings_record(settings, backend="ray"))
    # the scoring function of this file under its installed name: run as a script, this module is
    # __main__, which a Ray worker cannot import by name
    installed = importlib.import_module("tunnel_marl.experiments.calibrate")
    objective = functools.partial(installed.ray_trial_score, settings.fidelity, settings.seed)
    result = run_sweep(objective, {**MODEL_RANGES, **POLICY_RANGES}, settings.candidates, outdir,
                       seed=settings.seed, name=TUNE_DIR, n_startup_trials=settings.startup,
                       points_to_evaluate=_first_points(settings), max_concurrent=workers, address=address)
    lines = []
    for cand in sorted(result.candidates, key=lambda c: c["index"]):
        rec = json.loads(cand["results"]["record"])
        rec["number"] = cand["index"]
        lines.append(json.dumps(rec) + "\n")
    common.write_text_atomic(outdir / RAY_CANDIDATES, "".join(lines))
    if progress:
        rest = f" ({result.unfinished} to go: run the command again to resume)" if result.unfinished else ""
        print(f"{len(lines)} of {settings.candidates} candidates scored on Ray{rest}")
    return summarize(str(outdir), elapsed_s=time.time() - started)


QUICK = Search(candidates=3, seed=0, startup=2,
               fidelity=Fidelity(trials=3, hours=1.0, sweep_lengths=(2.0, 5.0, 15.0, 20.0),
                                 sweep_p=(0.0, 0.5, 1.0), sweep_trials=2, sweep_hours=0.1))
"""A smoke search of a few seconds."""


def _or_usage_error(ap: argparse.ArgumentParser, fn: Any, *args: Any, **kwargs: Any) -> Any:
    """``fn(*args)``, with a bad input (ValueError) reported as a one-line usage error of ``ap``."""
    try:
        return fn(*args, **kwargs)
    except ValueError as exc:
        usage_error(ap.prog, str(exc))


def run_search(argv: list[str]) -> dict[str, Any]:
    """``calibrate.py search ...``: parse ``argv`` and run :func:`search`."""
    d, fd = Search(), Fidelity()
    ap = argparse.ArgumentParser(prog="calibrate.py search",
                                 description=(search.__doc__ or "").split("\n")[0])
    ap.add_argument("--candidates", type=int, default=d.candidates, help="candidates to score in all")
    ap.add_argument("--seed", type=int, default=d.seed, help="seed of the sampler and the simulations")
    ap.add_argument("--startup", type=int, default=d.startup, help="random candidates before TPE")
    ap.add_argument("--trials", type=int, default=fd.trials, help="trials per protocol per candidate")
    ap.add_argument("--sweep-trials", type=int, default=fd.sweep_trials, help="trials per sweep cell")
    ap.add_argument("--sweep-hours", type=float, default=fd.sweep_hours, help="hours per sweep trial")
    ap.add_argument("--workers", type=int, default=2, help="search processes")
    ap.add_argument("--start-from", nargs="+", default=(), metavar="DIR",
                    help="earlier search directories: score their best candidates first")
    ap.add_argument("--start-top", type=int, default=d.start_top, help="how many of them")
    ap.add_argument("--out", default="runs/calibration", help="search directory (resumed if it holds one)")
    ap.add_argument("--quick", action="store_true", help="smoke run of a few seconds")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                    help="score the candidates as Ray Tune trials (--workers at once), on a local Ray "
                         "or the cluster at ADDRESS (search_on_ray)")
    a = ap.parse_args(argv)
    run = search
    if a.ray is not None:   # the same search on Ray Tune, TPE as its search algorithm
        run = lambda *args, **kw: search_on_ray(*args, address=a.ray or None, **kw)
    if a.candidates < 1 or a.trials < 2 or a.sweep_trials < 2 or a.workers < 1 or a.startup < 1:
        ap.error("--candidates, --startup and --workers must be >= 1, --trials and --sweep-trials >= 2")
    if not (0 < a.sweep_hours <= 3 and math.isfinite(a.sweep_hours)):
        ap.error("--sweep-hours must be in (0, 3]")
    settings = QUICK if a.quick else Search(
        candidates=a.candidates, seed=a.seed, startup=a.startup,
        start_from=tuple(shown_path(p) for p in a.start_from), start_top=a.start_top,
        fidelity=replace(fd, trials=a.trials, sweep_trials=a.sweep_trials, sweep_hours=a.sweep_hours))
    summary = _or_usage_error(ap, run, a.out, settings, workers=a.workers, progress=not a.no_progress)
    print(f"{summary['scored']} candidates in {a.out}; findings held (of 8) by count: "
          f"{summary['holds_count']}; together: {summary['holds_together']}")
    return summary


def run_summarize(argv: list[str]) -> dict[str, Any]:
    """``calibrate.py summarize OUT``: rewrite the summary files of a (possibly running) search."""
    ap = argparse.ArgumentParser(prog="calibrate.py summarize")
    ap.add_argument("out", help="search directory")
    ap.add_argument("--top", type=int, default=50, help="best candidates kept in calibration.json")
    a = ap.parse_args(argv)
    summary = _or_usage_error(ap, summarize, a.out, a.top)
    print(json.dumps({k: summary[k] for k in ("scored", "holds_count", "holds_together")}))
    return summary


def run_validate(argv: list[str]) -> dict[str, Any]:
    """``calibrate.py validate ...``: parse ``argv`` and run :func:`validate`."""
    ap = argparse.ArgumentParser(prog="calibrate.py validate",
                                 description=(validate.__doc__ or "").split("\n")[0])
    ap.add_argument("paths", nargs="+", help="search directories or their calibration.json")
    ap.add_argument("--top", type=int, default=5, help="finalists to re-score")
    ap.add_argument("--trials", type=int, default=200, help="trials per protocol per finalist")
    ap.add_argument("--seed", type=int, default=100, help="seed no search used")
    ap.add_argument("--out", default="runs/calibration-validation", help="output directory")
    ap.add_argument("--rank", choices=RANKS, default="score",
                    help="finalists by score, or by MODEL.md's priority of the findings they hold")
    ap.add_argument("--xi", type=float, default=None,
                    help="the Adaptive rule's xi for every finalist (default: each finalist's own)")
    a = ap.parse_args(argv)
    if a.top < 1 or a.trials < 2:
        ap.error("--top must be >= 1 and --trials >= 2")
    return _or_usage_error(ap, validate, a.paths, a.top, a.trials, a.seed, a.out, rank=a.rank, xi=a.xi)


COMMANDS = {"search": run_search, "summarize": run_summarize, "validate": run_validate}


def main(argv: list[str] | None = None) -> Any:
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in COMMANDS:
        print(f"usage: calibrate.py {{{','.join(COMMANDS)}}} ...  (see -h of each)")
        raise SystemExit(2)
    return COMMANDS[argv[0]](argv[1:])


if __name__ == "__main__":
    main()
