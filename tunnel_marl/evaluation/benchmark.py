"""``tunnel-marl benchmark``: every scripted controller and the learned policies on held-out seeds.

Contract
--------
* Policies: the scripted controllers :data:`SCRIPTED` (built by
  :func:`tunnel_marl.policies.make_policy` with their defaults), the shipped learned
  policy :data:`SHIPPED_POLICY` as ``"shipped"`` (when the file exists and the ``train``
  extra is installed; otherwise a note is printed and the run goes on; ``shipped=False``
  skips it) and each ``--model`` zip as ``"learned:<stem>"``, or ``"learned:<directory>"``
  for the generic names ``model.zip`` / ``best.zip`` of a training run (made unique with ``-2``,
  ``-3`` ...). Model files load without unpickling anything unless ``trust_models``
  (``--trust-model``; see :func:`tunnel_marl.policies.learned.load_policy`). A ``--model`` that is
  missing or cannot be loaded, or a shipped file that
  exists but cannot be loaded, is a ``ValueError`` raised by :func:`resolve_policies`
  before any evaluation starts.
* Evaluation: :func:`tunnel_marl.evaluation.evaluate.evaluate` with the same ``seed`` for every
  policy and setting (common random numbers: every policy meets the same tunnels'
  random streams). The default seed 1000 is held out: training runs use seeds 0-99.
  Settings (:func:`settings`): the main one, a growing tunnel with ``robots`` robots
  (``trials`` trials); then, with ``generalization_trials`` trials, growing tunnels with
  each of ``generalization_robots`` (2, 5, 8; the main robot count is not repeated) and
  a fixed tunnel of ``fixed_length`` BL (10) with ``robots`` robots. The model
  parameters are the defaults apart from ``n_robots`` and ``fixed_length``: trials keep
  the model's ``trial_duration`` (3 h), so the observation's ``time`` field means the
  same as in training, and a shorter ``duration_s`` (``--quick``) stops them early.
* Records (one per policy x setting): the means and 95% CIs of
  :meth:`EvalResult.summary` (per-robot measures averaged over a trial's robots first),
  and ``ratio_to_adaptive`` = mass mean / Adaptive's mass mean in the same setting and
  robot count (None if Adaptive dug nothing). Keys: :data:`RECORD_KEYS`.
* Main setting only: ``mass_vs_time`` (mean mass and 95% CI at each record time) for
  every policy, and ``behaviour`` for each learned policy and Adaptive, from the decision
  log (``evaluate(..., log_decisions=True)``): the fraction of entry decisions that
  rested and of contact decisions that gave up, per bin of 1 BL of the true tunnel
  length ``[L, L + 1)``, only bins with at least ``min_bin_decisions`` decisions.
* Output, after every evaluation has finished (``out`` is checked by
  :func:`tunnel_marl.util.outputs.check_out_dir` before any): :func:`write_outputs` writes
  ``benchmark.md`` (:func:`markdown_report`, built from the JSON payload only),
  ``mass_vs_time.png``, ``learned_behaviour.png`` and ``benchmark.json`` into a staging
  directory that replaces ``out`` as one step (:class:`tunnel_marl.util.outputs.replace_dir`).
  An interrupted run therefore leaves the previous outputs whole, and files the user put
  in ``out`` stay.
* Speed: while evaluating, torch (when a learned policy loaded it) runs on one thread
  (restored afterwards): the batches are small, and torch's intra-op threads cost more than
  they gain on them (docs/history.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._version import __version__
from ..model.limits import MAX_ROBOTS, MAX_TICKS, MAX_TRIALS, check_count, check_seed
from ..model.params import TunnelParams, make_params
from ..model.spaces import Action, Decision
from ..policies import make_policy
from ..util.formatting import format_ci, format_number
from ..util.outputs import finite_or_none
from ..util.units import SECONDS_PER_HOUR
from .evaluate import MEASURE, EvalResult, evaluate
from .metrics import mean_ci95

__all__ = [
    "SHIPPED_POLICY", "SCRIPTED", "BenchmarkConfig", "BenchPolicy", "Setting", "settings",
    "resolve_policies", "run_benchmark", "benchmark", "make_record", "add_ratios", "behaviour_curves",
    "mass_series", "main_table", "generalization_table", "markdown_report", "write_outputs",
    "RECORD_KEYS", "JSON_NAME", "MD_NAME", "MASS_PNG", "BEHAVIOUR_PNG",
]

SHIPPED_POLICY = Path(__file__).resolve().parent.parent / "data" / "shipped_policy.zip"
"""The learned policy shipped as package data (evaluated as ``"shipped"`` when present)."""
SCRIPTED: tuple[str, ...] = ("active", "reversal", "adaptive", "lorenz", "random")
"""The scripted controllers of every benchmark, in table order."""
JSON_NAME, MD_NAME = "benchmark.json", "benchmark.md"
MASS_PNG, BEHAVIOUR_PNG = "mass_vs_time.png", "learned_behaviour.png"
GROWING = "growing"
RATIO_DECIMALS = 3
"""Decimals of the ratio to Adaptive in the tables."""

RECORD_MEASURES: tuple[str, ...] = ("mass_g", "fraction_contact", "gini_trips", "trips_per_robot",
                                    "tunnel_length_bl", "fraction_outside", "rests_per_robot",
                                    "give_ups_per_trial")
"""The measures (:data:`tunnel_marl.evaluation.evaluate.MEASURES`) of every record: ``<key>_mean`` and
``<key>_ci95``."""
RECORD_KEYS: tuple[str, ...] = (
    "policy", "kind", "setting", "main", "robots", "fixed_length_bl", "trials", "duration_s", "seed",
    *(f"{k}_{s}" for k in RECORD_MEASURES for s in ("mean", "ci95")), "ratio_to_adaptive", "wall_time_s",
)
"""Keys of every record of ``benchmark.json``."""


# ---------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class BenchmarkConfig:
    """Settings of one benchmark run."""

    trials: int = 200
    """Trials per policy in the main setting."""
    seed: int = 1000
    """Seed of every evaluation (training runs use seeds 0-99, so this one is held out)."""
    robots: int = 3
    """Robots per tunnel in the main setting and the fixed tunnel."""
    duration_s: float | None = None
    """Simulated time per trial, s; None: the model's trial_duration (3 h)."""
    generalization_trials: int | None = None
    """Trials per policy in the other settings; None: ``trials``."""
    generalization_robots: tuple[int, ...] = (2, 5, 8)
    """Robot counts of the other growing-tunnel settings."""
    fixed_length: float = 10.0
    """Length of the fixed-tunnel setting, BL."""
    record_every: float = 60.0
    """Interval of the mass time series, s."""
    min_bin_decisions: int = 20
    """Fewest decisions for a length bin to be shown in the behaviour plot."""
    quick: bool = False
    """Smoke configuration (:meth:`quick_config`)."""

    @classmethod
    def quick_config(cls, **overrides: Any) -> BenchmarkConfig:
        """Seconds instead of minutes: 8 trials of 0.5 h, 4 trials per generalization setting."""
        return cls(**{"trials": 8, "duration_s": 1800.0, "generalization_trials": 4, "quick": True,
                      **overrides})

    def __post_init__(self) -> None:
        check_count("trials", self.trials, MAX_TRIALS)
        check_count("robots", self.robots, MAX_ROBOTS)
        check_count("min_bin_decisions", self.min_bin_decisions, MAX_TRIALS * MAX_TICKS)
        check_seed(self.seed)
        if self.generalization_trials is not None:
            check_count("generalization_trials", self.generalization_trials, MAX_TRIALS)
        for n in self.generalization_robots:
            check_count("generalization_robots", n, MAX_ROBOTS)
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be > 0 s, got {self.duration_s!r}")
        make_params(n_robots=self.robots, fixed_length=self.fixed_length)  # validates fixed_length

    @property
    def gen_trials(self) -> int:
        return self.trials if self.generalization_trials is None else self.generalization_trials

    def params(self, robots: int | None = None, fixed_length: float | None = None) -> TunnelParams:
        """Model parameters of a setting: the defaults apart from n_robots and fixed_length."""
        return make_params(n_robots=self.robots if robots is None else int(robots), fixed_length=fixed_length)

    @property
    def duration(self) -> float:
        return float(self.params().trial_duration if self.duration_s is None else self.duration_s)

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "duration_s": self.duration,
                "hours": self.duration / SECONDS_PER_HOUR, "generalization_trials": self.gen_trials,
                "generalization_robots": list(self.generalization_robots), "params": self.params().to_dict()}


@dataclass(frozen=True)
class Setting:
    """One evaluation setting: tunnel kind and robot count."""

    name: str                  # "growing" or "fixed_<L>BL"
    robots: int
    fixed_length: float | None
    trials: int
    main: bool

    @property
    def label(self) -> str:
        where = "growing" if self.fixed_length is None else f"fixed {self.fixed_length:g} BL"
        return f"{where}, {self.robots} robots"


def fixed_setting_name(length: float) -> str:
    return f"fixed_{length:g}BL"


def settings(cfg: BenchmarkConfig) -> list[Setting]:
    """The main setting first, then growing tunnels with other robot counts, then the fixed tunnel."""
    out = [Setting(GROWING, cfg.robots, None, cfg.trials, True)]
    for n in sorted(set(cfg.generalization_robots) - {cfg.robots}):
        out.append(Setting(GROWING, int(n), None, cfg.gen_trials, False))
    out.append(Setting(fixed_setting_name(cfg.fixed_length), cfg.robots, float(cfg.fixed_length),
                       cfg.gen_trials, False))
    return out


# ---------------------------------------------------------------------------
# policies
# ---------------------------------------------------------------------------
@dataclass
class BenchPolicy:
    """A policy under test, with its name in the records."""

    label: str
    policy: Any
    kind: str                  # "scripted" or "learned"
    source: str | None = None  # the zip of a learned policy

    @property
    def learned(self) -> bool:
        return self.kind == "learned"


def _train_extra_installed() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("torch", "stable_baselines3"))


def _load(path: Path, what: str, trust: bool = False) -> Any:
    from ..policies.learned import load_policy

    try:
        return load_policy(path, trust=trust)
    except ValueError as exc:
        raise ValueError(f"{what} {path}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a corrupt zip may raise anything inside SB3
        raise ValueError(f"{what} {path} cannot be loaded: {type(exc).__name__}: {exc}") from None


GENERIC_MODEL_STEMS: tuple[str, ...] = ("model", "best", "checkpoint")
"""File names a training run gives its models; such a model is named after its directory."""


def model_label(path: Path) -> str:
    """``runs/mppo/model.zip`` -> ``mppo``; ``runs/x/policy_a.zip`` -> ``policy_a``."""
    path = Path(path)
    if path.stem in GENERIC_MODEL_STEMS and path.parent.name:
        return path.parent.name
    return path.stem


def resolve_policies(models: Sequence[str | Path] = (), shipped: bool = True,
                     note: Callable[[str], None] = print, trust_models: bool = False) -> list[BenchPolicy]:
    """Every policy of the run, loaded (ValueError for a missing or unloadable model).

    The ``models`` are loaded without unpickling anything unless ``trust_models``
    (:func:`tunnel_marl.policies.learned.load_policy`, which then runs their code); the shipped
    policy always loads the safe way.
    """
    paths = [Path(m) for m in models]
    for p in paths:   # check them all before loading anything slow
        if not (p.is_file() or p.is_dir()):   # a zip of SB3, or a checkpoint directory of RLlib
            raise ValueError(f"--model {p}: no such file or RLlib checkpoint directory")
    if paths and not _train_extra_installed():
        raise ValueError("--model needs the train extra (torch, stable-baselines3): "
                         "pip install -e '.[train]'")
    scripted = [BenchPolicy(name, make_policy(name), "scripted") for name in SCRIPTED]
    labels = {b.label for b in scripted} | {"shipped"}
    models_ = []
    for p in paths:   # the user's models first: their errors come before any note
        base = label = f"learned:{model_label(p)}"
        i = 2
        while label in labels:
            label, i = f"{base}-{i}", i + 1
        labels.add(label)
        models_.append(BenchPolicy(label, _load(p, "--model", trust=trust_models), "learned", str(p)))
    ship: list[BenchPolicy] = []
    if shipped:
        if not SHIPPED_POLICY.is_file():
            note(f"note: no shipped learned policy at {SHIPPED_POLICY}; benchmarking without it")
        elif not _train_extra_installed():
            note("note: the shipped learned policy needs the train extra (torch, stable-baselines3): "
                 "pip install -e '.[train]'; benchmarking without it")
        else:
            ship.append(BenchPolicy("shipped", _load(SHIPPED_POLICY, "shipped policy"), "learned",
                                    str(SHIPPED_POLICY)))
    return scripted + ship + models_


# ---------------------------------------------------------------------------
# records and derived data (pure functions of evaluation results)
# ---------------------------------------------------------------------------
def make_record(bp: BenchPolicy, setting: Setting, result: EvalResult,
                wall_time_s: float = 0.0) -> dict[str, Any]:
    """One record: means and 95% CIs from :meth:`EvalResult.summary` (ratio filled by :func:`add_ratios`)."""
    s = result.summary()
    rec: dict[str, Any] = {
        "policy": bp.label, "kind": bp.kind, "setting": setting.name, "main": setting.main,
        "robots": result.n_robots, "fixed_length_bl": setting.fixed_length, "trials": result.num_trials,
        "duration_s": float(result.duration), "seed": int(result.seed),
    }
    for key in RECORD_MEASURES:
        rec[f"{key}_mean"] = s[key]["mean"]
        rec[f"{key}_ci95"] = s[key]["ci95"]
    rec["ratio_to_adaptive"] = None
    rec["wall_time_s"] = float(wall_time_s)
    return rec


def add_ratios(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Set ``ratio_to_adaptive`` of every record from Adaptive's record of the same setting and robots."""
    ref = {(r["setting"], r["robots"]): r["mass_g_mean"] for r in records if r["policy"] == "adaptive"}
    for r in records:
        base = ref.get((r["setting"], r["robots"]))
        ok = base is not None and r["mass_g_mean"] is not None and base > 0
        r["ratio_to_adaptive"] = float(r["mass_g_mean"] / base) if ok else None
    return records


def mass_series(result: EvalResult) -> dict[str, list[float | None]]:
    """Mean mass and 95% CI half-width over trials at every record time."""
    stats = [mean_ci95(result.mass[:, j]) for j in range(result.times.size)]
    return {"times_s": result.times.tolist(), "mean_g": [finite_or_none(m) for m, _ in stats],
            "ci95_g": [finite_or_none(h) for _, h in stats]}


def behaviour_curves(decisions: dict[str, np.ndarray], min_count: int,
                     bin_width: float = 1.0) -> dict[str, dict[str, list]]:
    """Per decision kind, the fraction of YIELD actions per bin ``[L, L + bin_width)`` of the true length.

    ``entry``: rests among entry decisions; ``contact``: give-ups among contact decisions.
    Only bins with at least ``min_count`` decisions are kept.
    """
    out: dict[str, dict[str, list]] = {}
    for key, kind in (("entry", Decision.ENTER), ("contact", Decision.CONTACT)):
        sel = decisions["kind"] == kind
        bins = np.floor(decisions["length"][sel] / bin_width + 1e-9).astype(np.int64)
        yields = decisions["action"][sel] == Action.YIELD
        lengths, counts, p = [], [], []
        for b in np.unique(bins):
            in_bin = bins == b
            n = int(in_bin.sum())
            if n >= min_count:
                lengths.append(float(b * bin_width))
                counts.append(n)
                p.append(float(yields[in_bin].mean()))
        out[key] = {"length_bl": lengths, "decisions": counts, "p_yield": p}
    return out


# ---------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------
@contextlib.contextmanager
def _torch_single_thread() -> Iterator[None]:
    """torch on one intra-op thread for the duration (only if torch is already imported)."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def run_benchmark(cfg: BenchmarkConfig, policies: list[BenchPolicy], progress: bool = True) -> dict[str, Any]:
    """Evaluate every policy in every setting; returns the JSON payload (records, series, behaviour)."""
    if not any(b.label == "adaptive" for b in policies):
        raise ValueError("the benchmark needs the adaptive policy (ratios are relative to it)")
    start = time.perf_counter()
    duration = cfg.duration
    jobs = [(s, bp) for s in settings(cfg) for bp in policies]
    ticks = math.ceil(duration / cfg.params().dt - 1e-9)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(s.trials * s.robots * ticks for s, _ in jobs), desc="benchmark",
                   unit="robot-tick", unit_scale=True)
    records, series, behaviour = [], {}, {}
    try:
        with _torch_single_thread():
            for setting, bp in jobs:
                if bar is not None:
                    bar.set_postfix_str(f"{bp.label}, {setting.label}")
                log = setting.main and (bp.learned or bp.label == "adaptive")
                t0 = time.perf_counter()
                result = evaluate(bp.policy, cfg.params(setting.robots, setting.fixed_length),
                                  num_trials=setting.trials, seed=cfg.seed, duration=duration,
                                  record_every=cfg.record_every, log_decisions=log)
                records.append(make_record(bp, setting, result, time.perf_counter() - t0))
                if setting.main:
                    series[bp.label] = mass_series(result)
                if log:
                    assert result.decisions is not None
                    behaviour[bp.label] = behaviour_curves(result.decisions, cfg.min_bin_decisions)
                if bar is not None:
                    bar.update(setting.trials * setting.robots * ticks)
    finally:
        if bar is not None:
            bar.close()
    return {
        "tunnel_marl_version": __version__,
        "config": cfg.to_dict(),
        "policies": [{"policy": b.label, "kind": b.kind, "repr": repr(b.policy), "source": b.source}
                     for b in policies],
        "settings": [dataclasses.asdict(s) | {"label": s.label} for s in settings(cfg)],
        "records": add_ratios(records),
        "mass_vs_time": series,
        "behaviour": behaviour,
        "wall_time_s": time.perf_counter() - start,
    }


def benchmark(out: str | Path, cfg: BenchmarkConfig, models: Sequence[str | Path] = (), shipped: bool = True,
              progress: bool = True, note: Callable[[str], None] = print,
              command: list[str] | None = None, trust_models: bool = False) -> dict[str, Any]:
    """Resolve the policies (errors first), evaluate everything, write the outputs; returns the payload."""
    from ..util.outputs import check_out_dir, replace_dir

    out = check_out_dir(out, kind="benchmark")
    policies = resolve_policies(models, shipped=shipped, note=note, trust_models=trust_models)
    payload = run_benchmark(cfg, policies, progress=progress)
    payload["command"] = command
    if not any(b.learned for b in policies):
        payload["notes"] = ["no learned policy was evaluated (no shipped policy, no --model)"]
    with replace_dir(out, "benchmark") as tx:   # the new outputs replace the old ones as one step
        write_outputs(tx.path, payload)
    return payload


# ---------------------------------------------------------------------------
# markdown (pure functions of the payload)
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


def _setting_label(setting: str, robots: int) -> str:
    where = "growing" if setting == GROWING else setting.replace("fixed_", "fixed ").replace("BL", " BL")
    return f"{where}, {robots} robots"


def generalization_table(records: list[dict[str, Any]]) -> str:
    """Markdown table: mass ± 95% CI (ratio to Adaptive) for each policy x setting."""
    keys: list[tuple[str, int]] = []
    for r in sorted(records, key=lambda r: (r["setting"] != GROWING, r["setting"], r["robots"])):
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
            cells.append("-" if r is None else f"{_cell(r, 'mass_g')} "
                         f"({format_number(r['ratio_to_adaptive'], RATIO_DECIMALS)})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_report(payload: dict[str, Any]) -> str:
    """``benchmark.md``: the config, the main table, the generalization table, the figures, notes."""
    c = payload["config"]
    records = payload["records"]
    learned = [p for p in payload["policies"] if p["kind"] == "learned"]
    lines = [
        "# tunnel-marl benchmark", "",
        f"Every policy on the same seed {c['seed']} (common random numbers; training runs use seeds 0-99, "
        f"so these are held out), trials of {c['hours']:g} h, mean ± 95% CI over trials.",
        "",
        f"## Main setting: growing tunnel, {c['robots']} robots, {c['trials']} trials", "",
        main_table(records), "",
        "Contact fraction: share of a robot's in-tunnel time touching another robot (mean over its "
        "robots, then over trials); Gini of the trips over the robots; ratio = mass / Adaptive's mass.", "",
        "## Generalization", "",
        f"Mass at {c['hours']:g} h (g, mean ± 95% CI) and, in brackets, the ratio to Adaptive in the same "
        f"setting; {c['generalization_trials']} trials per cell ({c['trials']} in the main setting).", "",
        generalization_table(records), "",
        "## Figures", "",
        f"![mean excavated mass against time, 95% CI band]({MASS_PNG})", "",
        f"![probability of resting and of giving up against the true tunnel length]({BEHAVIOUR_PNG})", "",
        f"Behaviour: per bin of 1 BL of the true tunnel length, the fraction of entry decisions that "
        f"rested and of contact decisions that gave up (bins with >= {c['min_bin_decisions']} decisions), "
        f"main setting, for {', '.join(p['policy'] for p in learned) or 'no learned policy'} and Adaptive.",
    ]
    policies = payload["policies"]
    lines += ["", "## Policies", ""]
    lines += [f"* `{p['policy']}`: `{p['repr']}`" + (f" from `{p['source']}`" if p["source"] else "")
              for p in policies]
    for n in payload.get("notes", []):
        lines += ["", f"Note: {n}"]
    if payload.get("command"):
        lines += ["", f"Command: `{' '.join(payload['command'])}`"]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# figures and files
# ---------------------------------------------------------------------------
_LEARNED_COLORS = ("tab:green", "tab:orange", "tab:cyan", "tab:olive", "tab:pink", "black")


def _colors(payload: dict[str, Any]) -> dict[str, str]:
    from .plotting import PROTOCOL_COLORS

    out, i = {}, 0
    for p in payload["policies"]:
        if p["policy"] in PROTOCOL_COLORS:
            out[p["policy"]] = PROTOCOL_COLORS[p["policy"]]
        else:
            out[p["policy"]] = _LEARNED_COLORS[i % len(_LEARNED_COLORS)]
            i += 1
    return out


def plot_mass_vs_time(payload: dict[str, Any], path: Path) -> None:
    """Mean mass against time with a 95% CI band for every policy (main setting)."""
    from ..util.outputs import save_figure_atomic
    from .plotting import pyplot

    plt = pyplot()
    c, colors = payload["config"], _colors(payload)
    fig, ax = plt.subplots(figsize=(8, 5))
    for label, s in payload["mass_vs_time"].items():
        t = np.asarray(s["times_s"]) / SECONDS_PER_HOUR
        mean = np.asarray(s["mean_g"], dtype=float)
        ci = np.nan_to_num(np.asarray([np.nan if v is None else v for v in s["ci95_g"]], dtype=float))
        ax.plot(t, mean, color=colors[label], lw=1.6, label=label)
        ax.fill_between(t, mean - ci, mean + ci, color=colors[label], alpha=0.2, linewidth=0)
    ax.set_xlabel("time (h)")
    ax.set_ylabel("excavated mass (g)")
    ax.set_title(f"mean ± 95% CI over {c['trials']} trials, growing tunnel, {c['robots']} robots, "
                 f"seed {c['seed']}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path)


def plot_behaviour(payload: dict[str, Any], path: Path) -> None:
    """P(rest | entry decision) and P(give up | contact decision) against the true tunnel length."""
    from ..util.outputs import save_figure_atomic
    from .plotting import pyplot

    plt = pyplot()
    c, colors = payload["config"], _colors(payload)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, key, title in ((axes[0], "entry", "P(rest) at an entry decision"),
                           (axes[1], "contact", "P(give up) at a contact decision")):
        for label, curves in payload["behaviour"].items():
            cur = curves[key]
            ax.plot(cur["length_bl"], cur["p_yield"], marker="o", color=colors[label],
                    ls="--" if label == "adaptive" else "-", label=label)
        ax.set_xlabel("true tunnel length L (BL; bin [L, L + 1))")
        ax.set_ylabel("probability")
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    learned = [p["policy"] for p in payload["policies"] if p["kind"] == "learned"]
    none = "" if learned else " (no learned policy evaluated)"
    fig.suptitle(f"decisions by tunnel length, main setting ({c['robots']} robots), bins with >= "
                 f"{c['min_bin_decisions']} decisions{none}", fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, path)


def write_outputs(out: str | Path, payload: dict[str, Any]) -> None:
    """Write benchmark.md, the two PNGs and benchmark.json (each atomically) into the directory ``out``."""
    from ..util.outputs import write_json_atomic, write_text_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / MD_NAME, markdown_report(payload))
    plot_mass_vs_time(payload, out / MASS_PNG)
    plot_behaviour(payload, out / BEHAVIOUR_PNG)
    write_json_atomic(out / JSON_NAME, payload)
