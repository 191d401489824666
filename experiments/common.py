"""Code shared by the experiment scripts (``tunnel_marl.experiments.common``).

Contract:

* :func:`evaluate_policies` evaluates named controllers with one seed (common random
  numbers) and keeps every :class:`~tunnel_marl.evaluation.evaluate.EvalResult` in an in-process
  cache keyed on (protocol, params, trials, seed, record_every, and for ``adaptive``
  its keyword arguments). Scripts run in one process with the same settings (the
  ``reproduce`` command running fig6, fig8, fig9 and fig5) therefore evaluate each
  protocol once. Cached results are shared objects: read them, never modify them.
  :func:`clear_cache` empties the cache.
* :func:`write_json_atomic`, :func:`write_text_atomic`, :func:`save_figure_atomic` and
  :func:`jsonable` are :mod:`tunnel_marl.util.outputs`' (the project's one writer), re-exported.
  :func:`run_main` runs a script's ``main`` from its command line into a staging
  directory that replaces ``--out`` as one step (:class:`tunnel_marl.util.outputs.replace_dir`),
  after checking the shared flags (:func:`check_config`) and ``--out``
  (:func:`tunnel_marl.util.outputs.check_out_dir`). A bad input, there or later, is one line
  ``<script>.py: error: <message>`` and exit status 2; a failed write exit status 1, Ctrl-C
  130; none prints a traceback (the ``tunnel-marl`` command's rules).
  :data:`POLICY_LABELS`, :data:`POLICY_COLORS`, :func:`pyplot` and :func:`save_plot` (how
  every figure ends: title, tight layout, atomic write) are :mod:`tunnel_marl.evaluation.plotting`'s
  and :func:`field_docs` is :mod:`tunnel_marl.util.dataclass_docs`' (the library uses them too),
  re-exported.
* :func:`parse_config` builds the command line of a script from its ``Config``
  dataclass: the common flags (``--out``, ``--seed``, ``--trials``, ``--hours``,
  ``--robots``, ``--param NAME=VALUE``, ``--adaptive NAME=VALUE``, ``--quick``,
  ``--no-progress``) and one flag per other scalar or tuple field, with the field's
  docstring as help. ``--quick`` starts from ``Config.quick()``; flags given
  explicitly override it.
* :func:`model_params` turns a config's ``robots``, ``hours`` and ``params`` into
  :class:`~tunnel_marl.model.params.TunnelParams` (defaults for everything else).
* Every figure script's ``Config`` derives from :class:`ScriptConfig` (``out``, ``seed``,
  ``trials``, ``hours``, ``robots`` and ``quick()``, the smoke run of its ``QUICK`` settings);
  :class:`PaperFigureConfig` holds the settings of the protocol figures (fig5, fig6, fig8, fig9,
  diagnostics). The end of a figure script's ``main`` is :func:`finish_figure` (the JSON written,
  the findings printed), and :func:`paper_figure` is the whole ``main`` of a protocol figure.
* Where the trials run is the config's: every script config that evaluates (fig7's records
  every tick in this process, so it has none) derives from :class:`RunsOnConfig`, whose ``backend``
  (None: in this process; a :class:`~tunnel_marl.evaluation.ray_backend.RayBackend`: as Ray
  tasks, the same numbers) the script passes to each evaluation (:func:`evaluate_policies`,
  :func:`figure_inputs` and its own ``evaluate`` calls). It is set by the script's
  ``--ray [ADDRESS]`` flag (the address checked while parsing, before any work) or by
  ``tunnel-marl reproduce --ray``; :func:`local_workers` keeps a script's variants in this
  process then (Ray spreads their trials; a child process would start a Ray of its own).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np

from tunnel_marl._version import provenance
from tunnel_marl.evaluation.evaluate import EvalResult, evaluate
from tunnel_marl.evaluation.plotting import POLICY_COLORS, POLICY_LABELS, pyplot, save_plot
from tunnel_marl.evaluation.ray_backend import RayBackend
from tunnel_marl.model.limits import MAX_TRIALS, check_count, check_seed
from tunnel_marl.model.overrides import option, params_from_overrides
from tunnel_marl.model.params import TunnelParams, parse_overrides
from tunnel_marl.policies import make_policy
from tunnel_marl.util import config_flags
from tunnel_marl.util.config_flags import Flag
from tunnel_marl.util.dataclass_docs import field_docs
from tunnel_marl.util.outputs import (
    check_out_dir,
    config_dict,
    final_path,
    jsonable,
    replace_dir,
    save_figure_atomic,
    write_json_atomic,
    write_text_atomic,
)
from tunnel_marl.util.units import SECONDS_PER_HOUR

__all__ = [
    "PROTOCOLS", "POLICY_COLORS", "POLICY_LABELS", "SECONDS_PER_HOUR", "PaperFigureConfig", "RunsOn",
    "RunsOnConfig", "ScriptConfig",
    "check_workers", "local_workers",
    "evaluate_policies", "figure_inputs", "clear_cache", "cache_info", "model_params", "script_options",
    "adaptive_policy",
    "jsonable",
    "write_json_atomic", "write_text_atomic", "save_figure_atomic", "pyplot", "save_plot", "parse_config",
    "parse_float_overrides", "field_docs", "time_hours", "payload", "finish_figure", "paper_figure",
    "run_main",
    "config_dict", "final_path", "check_config",
]

PROTOCOLS: tuple[str, ...] = ("active", "reversal", "adaptive")
"""The paper's three controllers, in the order of its figures."""


# ---------------------------------------------------------------------------
# evaluation with an in-process cache
# ---------------------------------------------------------------------------
_CacheKey = tuple[str, TunnelParams, int, int, float, tuple[tuple[str, float], ...]]
_CACHE: dict[_CacheKey, EvalResult] = {}
_STATS = {"hits": 0, "misses": 0}


def _kwargs_key(kwargs: dict[str, Any] | None) -> tuple[tuple[str, float], ...]:
    return tuple(sorted((str(k), float(v)) for k, v in (kwargs or {}).items()))


def adaptive_policy(adaptive_kwargs: dict[str, Any] | None = None):
    """The Adaptive controller with ``adaptive_kwargs`` (e.g. ``{"eta": 0.3}``) over its defaults."""
    return make_policy("adaptive", **dict(adaptive_kwargs or {}))


def evaluate_policies(params: TunnelParams, trials: int, seed: int,
                      policies: Sequence[str] = PROTOCOLS,
                       adaptive_kwargs: dict[str, Any] | None = None,
                       record_every: float = 60.0, progress: bool = True,
                       backend: RayBackend | None = None) -> dict[str, EvalResult]:
    """``{protocol: EvalResult}``: each protocol run on ``trials`` trials with the same ``seed``.

    ``adaptive_kwargs`` go to the ``adaptive`` controller only. Results come from the
    in-process cache when the same protocol was evaluated before with the same params,
    trials, seed, record_every (and adaptive kwargs, for ``adaptive``), wherever it ran
    (``backend``, as in :func:`~tunnel_marl.evaluation.evaluate.evaluate`: the same numbers).
    """
    out: dict[str, EvalResult] = {}
    for name in policies:
        key_name = str(name).strip().lower()
        kw = dict(adaptive_kwargs or {}) if key_name == "adaptive" else {}
        key: _CacheKey = (key_name, params, int(trials), int(seed), float(record_every), _kwargs_key(kw))
        if key in _CACHE:
            _STATS["hits"] += 1
        else:
            _STATS["misses"] += 1
            _CACHE[key] = evaluate(make_policy(key_name, **kw), params, num_trials=int(trials),
                                   seed=int(seed), record_every=float(record_every), progress=progress,
                                   backend=backend)
        out[key_name] = _CACHE[key]
    return out


def figure_inputs(cfg: Any, policies: Sequence[str] = PROTOCOLS) -> tuple[Path, TunnelParams,
                                                                          dict[str, EvalResult]]:
    """What a protocol figure script starts from: ``cfg.out`` (created), the parameters of ``cfg``
    (:func:`model_params`) and ``policies`` evaluated on them (:func:`evaluate_policies`, with
    ``cfg``'s trials, seed, Adaptive kwargs, record interval, progress setting and backend)."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    params = model_params(cfg)
    results = evaluate_policies(params, cfg.trials, cfg.seed, policies, adaptive_kwargs=cfg.adaptive,
                                 record_every=cfg.record_every, progress=cfg.progress, backend=cfg.backend)
    return out, params, results


def clear_cache() -> None:
    """Forget every cached evaluation (and reset the hit/miss counters)."""
    _CACHE.clear()
    _STATS.update(hits=0, misses=0)


def cache_info() -> dict[str, int]:
    """``{"size", "hits", "misses"}`` of the evaluation cache."""
    return {"size": len(_CACHE), **_STATS}


def process_pool(workers: int) -> Any:
    """A ``ProcessPoolExecutor`` of ``workers`` processes started by a fork server: a child
    forked from this process would inherit numba's thread pool half-alive (its OpenMP threads
    do not survive a fork) and crash at its first threaded kernel."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("forkserver"))


def map_in_processes(fn: Any, items: Sequence[Any], workers: int, desc: str, progress: bool) -> list[Any]:
    """``[fn(item) for item in items]``, ``workers`` at a time in child processes (1: in this
    process), in the order of ``items``, with one progress bar over the items. ``fn`` must be a
    module-level function; the results do not depend on ``workers``."""
    from concurrent.futures import as_completed

    check_workers(workers)

    from tqdm.auto import tqdm

    out: list[Any] = [None] * len(items)
    with tqdm(total=len(items), desc=desc, unit="run", disable=not progress) as bar:
        if workers == 1 or len(items) <= 1:
            for i, item in enumerate(items):
                out[i] = fn(item)
                bar.update(1)
            return out
        with process_pool(workers) as pool:
            futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
            for done in as_completed(futures):
                out[futures[done]] = done.result()
                bar.update(1)
    return out


def check_workers(workers: Any) -> int:
    """``workers``, a positive integer (a one-line ValueError otherwise)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    return workers


def local_workers(cfg: Any) -> int:
    """The processes a script measures its variants in: ``cfg.workers`` (checked), or 1 (this process)
    when its trials run on Ray (``cfg.backend``): Ray spreads them, and a child process would start a
    Ray of its own."""
    workers = check_workers(cfg.workers)
    return 1 if getattr(cfg, "backend", None) is not None else workers


def model_params(cfg: Any, **fixed: Any) -> TunnelParams:
    """Parameters of a figure config: ``robots`` robots, trials of ``hours`` h, ``params`` overrides.

    ``fixed`` are further fields set by the script. A field that ``cfg.params`` sets to another
    value than the script (or ``robots``/``hours``) is an error rather than a silent choice
    (:func:`tunnel_marl.model.overrides.params_from_overrides`).
    """
    return params_from_overrides(cfg.params, set_by=script_options(cfg, **fixed))


def script_options(cfg: Any, **fixed: Any) -> dict[str, Any]:
    """The fields a script's own options set: ``n_robots`` from ``robots``, ``trial_duration`` from
    ``hours`` and each of ``fixed`` (the ``set_by`` of :func:`params_from_overrides`)."""
    return {"n_robots": option("--robots", int(cfg.robots)),
            "trial_duration": option("--hours", float(cfg.hours) * SECONDS_PER_HOUR, float(cfg.hours)),
            **{name: option(name, value) for name, value in fixed.items()}}


# ---------------------------------------------------------------------------
# output (the project's one writer, re-exported for the scripts)
# ---------------------------------------------------------------------------
def check_config(cfg: Any) -> None:
    """The fields the scripts share, checked before any work; ``ValueError`` naming the flag: the
    seeds (``seed``, ``eval_seed``, each of ``seeds``), ``trials``, ``hours`` and ``record_every`` > 0,
    the Adaptive controller's arguments (``adaptive``) and the model parameters of ``robots``,
    ``hours`` and ``params`` (:func:`model_params`)."""
    fields = {f.name for f in dataclasses.fields(cfg)}
    for name in ("seed", "eval_seed"):
        if name in fields:
            check_seed(getattr(cfg, name), "--" + name.replace("_", "-"))
    if "seeds" in fields:   # several training seeds (methods)
        seeds = list(cfg.seeds)
        if not seeds or len(set(map(str, seeds))) != len(seeds):
            raise ValueError(f"--seeds must be distinct seeds, at least one, got {seeds}")
        for value in seeds:
            check_seed(value, "--seeds")
    if "trials" in fields:
        check_count("--trials", cfg.trials, MAX_TRIALS)
    for name in ("hours", "record_every"):
        value = getattr(cfg, name, 1.0)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {value!r}")
    if "adaptive" in fields:
        try:
            adaptive_policy(cfg.adaptive)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"--adaptive: {exc}") from None
    params_from_overrides(getattr(cfg, "params", None), set_by=script_options(cfg))


def run_main(main: Any, cfg: Any) -> Any:
    """``main(cfg)`` of a script run from its command line: the shared flags (:func:`check_config`)
    and ``cfg.out`` are checked before any work, ``main`` writes into a staging directory, and that
    replaces ``cfg.out`` as one step (:class:`tunnel_marl.util.outputs.replace_dir`; the kind is
    the script's module name). Errors end the process as the module docstring says."""
    script = Path(inspect.getfile(main))
    kind = script.stem
    try:
        check_config(cfg)
        target = check_out_dir(cfg.out, kind=kind)
        with replace_dir(target, kind) as tx:
            result = main(dataclasses.replace(cfg, out=str(tx.path)))
    except ValueError as exc:
        config_flags.usage_error(script.name, str(exc))
    except OSError as exc:
        print(f"{script.name}: error: {exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else ""),
              file=sys.stderr)
        raise SystemExit(1) from None
    except KeyboardInterrupt:
        print(f"\n{script.name}: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    print(f"results in {target}")
    return result


# ---------------------------------------------------------------------------
# command line from a Config dataclass
# ---------------------------------------------------------------------------
C = TypeVar("C")


@dataclasses.dataclass
class RunsOn:
    """The field of every script config whose trials may run on Ray (module docstring)."""

    backend: RayBackend | None = None
    """Where the trials run: None in this process, a RayBackend on Ray (``--ray [ADDRESS]``); the same
    numbers either way."""


@dataclasses.dataclass
class ScriptConfig:
    """The settings every figure script's config starts with, which :func:`check_config`,
    :func:`model_params` and :func:`payload` read. A script redeclares a field to give it a default
    or a docstring of its own, and sets its smoke run in ``QUICK``."""

    out: str = "runs/experiment"
    """Output directory (created if needed)."""
    seed: int = 0
    """Seed of the run; every protocol is evaluated with this same seed."""
    trials: int = 200
    """Independent trials per protocol (the paper ran 3)."""
    hours: float = 3.0
    """Length of each trial, hours of robot time (the paper's trials last 3 h)."""
    robots: int = 3
    """Number of robots sharing the tunnel."""

    QUICK: ClassVar[dict[str, Any]] = {}
    """The settings of :meth:`quick` that differ from the defaults."""

    @classmethod
    def quick(cls: type[C], out: str | None = None) -> C:
        """The script's smoke run of a few seconds (``QUICK``), into ``<out>-quick`` by default."""
        return cls(out=f"{cls.out}-quick" if out is None else out, **cls.QUICK)  # type: ignore[attr-defined, call-arg]


@dataclasses.dataclass
class RunsOnConfig(ScriptConfig, RunsOn):
    """The config of a script whose trials may run on Ray: :class:`RunsOn`'s ``backend`` first,
    then :class:`ScriptConfig`'s fields."""


@dataclasses.dataclass
class PaperFigureConfig(RunsOnConfig):
    """Settings shared by the figure scripts that evaluate the protocols on growing tunnels
    (fig5, fig6, fig8, fig9): the same defaults, so that ``reproduce`` evaluates each protocol
    once and every figure reads the same trials."""

    out: str = "runs/protocols"
    record_every: float = 60.0
    """Interval of the recorded time series, s of robot time (part of the evaluation cache key)."""
    adaptive: dict[str, float] = dataclasses.field(default_factory=dict)
    """Arguments of the Adaptive controller (``--adaptive eta=0.3``); its defaults otherwise."""
    params: dict[str, float] = dataclasses.field(default_factory=dict)
    """Model parameter overrides (``--param name=value``); n_robots and trial_duration come from
    ``robots`` and ``hours``."""
    progress: bool = True
    """Show a tqdm progress bar per evaluated protocol."""

    QUICK: ClassVar[dict[str, Any]] = {"trials": 6, "hours": 1.0}
    """A smoke run of a few seconds: 6 trials of 1 h per protocol."""


def parse_float_overrides(items: Sequence[str]) -> dict[str, float]:
    """``["eta=0.3", ...]`` -> ``{"eta": 0.3}`` (ValueError on a malformed item)."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"override {item!r} must look like name=value")
        try:
            out[name.strip()] = float(raw)
        except ValueError:
            raise ValueError(f"override {name.strip()} needs a number, got {raw.strip()!r}") from None
    return out


SCRIPT_FLAGS: dict[str, Flag] = {
    "params": Flag(("--param",), {"action": "append", "metavar": "NAME=VALUE"}, parse_overrides,
                   "model parameter override NAME=VALUE (repeatable)"),
    "adaptive": Flag(("--adaptive",), {"action": "append", "metavar": "NAME=VALUE"},
                     parse_float_overrides,
                     "Adaptive controller argument NAME=VALUE, e.g. eta=0.3 (repeatable)"),
    "progress": Flag(("--no-progress",), {"action": "store_false"}, None, "hide the progress bars"),
    "backend": Flag(("--ray",), {"nargs": "?", "const": "", "metavar": "ADDRESS"}, RayBackend.at,
                    "run the trials as Ray tasks: on a local Ray, or on the cluster at ADDRESS (HOST:PORT, "
                    "ray://HOST:PORT or auto); same results (needs the ray extra)"),
}
"""The flags of the fields every script shares that the default rule of
:func:`tunnel_marl.util.config_flags.add_config_flags` does not fit."""


def parse_config(config_cls: type[C], doc: str | None = None, argv: Sequence[str] | None = None) -> C:
    """Parse the command line into a ``config_cls`` instance (see the module docstring)."""
    return config_flags.parse_config(config_cls, argv, doc, special=SCRIPT_FLAGS)


def time_hours(result: EvalResult) -> np.ndarray:
    """(T,) record times of an evaluation, hours."""
    return result.times / SECONDS_PER_HOUR


def finish_figure(data: dict[str, Any], out: Path, figure: str, data_name: str, measured: Sequence[Any],
                  start: float, notes: Sequence[str] = ()) -> dict[str, Any]:
    """The end of every figure script's ``main``, after its figure is plotted: record the wall
    time since ``start`` (``time.perf_counter()``), write ``out / data_name`` atomically, print
    each measured finding and ``notes``, then where the files went; returns ``data``."""
    data["wall_time_s"] = time.perf_counter() - start
    write_json_atomic(out / data_name, data)
    for m in measured:
        print(f"finding {m.finding.id} ({'holds' if m.holds else 'does not hold'}): {m.value}")
    for line in notes:
        print(line)
    print(f"wrote {final_path(out / figure)} and {final_path(out / data_name)} "
          f"in {data['wall_time_s']:.1f} s")
    return data


def paper_figure(cfg: Any, script: str, protocols: Sequence[str], figure: str, data_name: str,
                    analyse: Any, plot: Any, annotate: Any = None) -> dict[str, Any]:
    """The ``main`` of a figure script that plots evaluations of the protocols (fig5, fig6, fig8, fig9,
    diagnostics): ``protocols`` evaluated on ``cfg`` (:func:`figure_inputs`, cached), ``analyse(params,
    results)`` -> (the plotted numbers, the measured findings), the figure's JSON content
    (:func:`payload`), ``annotate(data)`` (when given: adds its own keys to it and returns the lines to
    print), ``plot(data, out / figure)``, then :func:`finish_figure`; returns the JSON content."""
    start = time.perf_counter()
    out, params, results = figure_inputs(cfg, protocols)
    plotted, measured = analyse(params, results)
    data = payload(script, figure, cfg, params, results, plotted, measured, 0.0)
    notes = annotate(data) if annotate is not None else ()
    plot(data, out / figure)
    return finish_figure(data, out, figure, data_name, measured, start, notes=notes)


def payload(script: str, figure: str, cfg: Any, params: TunnelParams, results: dict[str, EvalResult],
            data: dict[str, Any], measured: Sequence[Any], wall_time_s: float) -> dict[str, Any]:
    """The JSON-ready content of a figure's JSON file (the same keys for every figure script).

    ``figure`` is the PNG file name (beside the JSON), ``params`` the full model
    parameters used, ``policies`` each controller's repr (with its arguments), ``data``
    the plotted numbers and ``findings`` the :class:`~findings.Measured` dicts.
    ``wall_time_s`` is the time of this ``main`` call (cached evaluations cost nothing).
    """
    return jsonable({
        "figure": figure,
        "script": script,
        **provenance(),
        "config": config_dict(cfg),
        "seed": int(cfg.seed),
        "trials": int(cfg.trials),
        "hours": float(cfg.hours),
        "params": params.to_dict(),
        "policies": {name: r.policy_repr for name, r in results.items()},
        "data": data,
        "findings": [m.to_dict() for m in measured],
        "wall_time_s": float(wall_time_s),
    })
