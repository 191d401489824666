"""The ``tunnel-marl`` command line: ``simulate``, ``reproduce``, ``info``, ``bench``, ``benchmark``,
``render`` and ``train``.

Contract
--------
* :func:`main` takes the arguments (``sys.argv[1:]`` by default) and returns the exit
  code; it never raises for a user error. A ``ValueError`` (a bad parameter value, an
  unknown parameter, protocol or policy argument, a malformed ``name=value``) prints
  ``tunnel-marl: error: <message>`` to stderr and returns 2, as argparse does for its
  own errors; an ``OSError`` while writing the output returns 1; Ctrl-C returns 130.
  None of these prints a traceback. Sizes, parameter ranges and the memory a run needs
  (:mod:`tunnel_marl.model.limits`) are checked before any work starts, and an error about a
  value set by a dedicated flag names that flag (``--robots``, not ``n_robots``).
* ``--out DIR`` of ``simulate``, ``reproduce``, ``benchmark`` and ``train`` is checked
  by :func:`tunnel_marl.util.outputs.check_out_dir` before any work starts (a usage error,
  status 2, when it cannot be written).
* ``simulate`` runs :func:`tunnel_marl.evaluation.evaluate.evaluate` and writes, in ``--out DIR``,
  one CSV time series per trial (``trial_000.csv``, ...) and ``summary.json`` (the
  config, the parameters actually used, the aggregate and the per-trial records). They
  are written into a staging directory that replaces DIR as one step
  (:class:`tunnel_marl.util.outputs.replace_dir`): DIR always holds one complete run, and
  of the previous run's files only those its manifest listed are dropped.
* ``reproduce`` runs every figure script (:func:`tunnel_marl.reproduce.run_reproduce`)
  into ``--out DIR`` and writes ``report.md`` and ``report.json`` there; it returns 1
  when a script failed (after writing everything it could). A rerun skips the scripts
  already complete for the same settings.
* ``--ray [ADDRESS]`` of ``simulate``, ``reproduce`` and ``benchmark``: :func:`main` checks the
  address before any work (:meth:`tunnel_marl.evaluation.ray_backend.RayBackend.at`) and the
  command passes that backend to each of its evaluations (``evaluate(..., backend=)``, the
  benchmark's config, ``run_reproduce(..., backend=)``); without the flag they run here.
* ``info`` prints the parameters (value and field docstring, read from the source of
  :mod:`tunnel_marl.model.params`), the observation layout, the actions at each decision
  point and the robot modes.
* ``bench`` prints the throughput measured by :func:`tunnel_marl.perf.throughput.run_bench`;
  ``bench --training`` the training throughput of
  :func:`tunnel_marl.perf.training_throughput.run_train_bench` (its memory checked first);
  ``bench --ray [ADDRESS]`` the evaluation throughput on Ray of
  :func:`tunnel_marl.perf.ray_scaling.run_ray_bench`. ``--ray`` with ``--training`` is a
  usage error (training is measured on this machine only).
* ``benchmark`` evaluates the scripted controllers, the best fixed unequal workload of a grid
  search on a selection seed (unless ``--no-headroom``), the shipped learned policy and each
  ``--model`` zip on held-out seeds (:func:`tunnel_marl.evaluation.benchmark.benchmark`) and writes
  ``benchmark.md``, ``mass_vs_time.png``, ``learned_behaviour.png`` and
  ``benchmark.json`` into ``--out DIR`` (swapped in as one step, like ``simulate``'s
  and ``reproduce``'s outputs); a missing or unloadable
  ``--model`` returns 2 before any evaluation. ``--model`` files are read without unpickling
  anything unless ``--trust-model`` (which runs code stored in them).
* ``render`` draws trial 0 of ``--seed`` of each ``--protocol`` (and ``--model``) into one
  animated ``--out FILE.gif`` (or ``.mp4``) (:mod:`tunnel_marl.evaluation.video`); every input
  (suffix, a writable file, ``--fps``, ``--every``, the window, the frames' memory) is checked first.
* ``train`` runs a recipe of :mod:`tunnel_marl.training.recipes` (part of the installed
  package; ``baselines/<name>.py`` are CleanRL-style files over the same recipes, whose
  entry :func:`run_guarded` gives the same one-line errors); an unknown recipe, missing
  training dependencies (the ``train`` extra), a ``--latent-dim`` over its bound, and a
  resume the run's journal refuses (:mod:`tunnel_marl.training.journal`: checkpoints it did
  not record, unless ``--trust-model``; other settings) return 2. ``--timesteps`` is
  required unless ``--quick``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ._version import __version__
from .evaluation.benchmark_config import BenchmarkConfig, check_values
from .evaluation.evaluate import MEASURE, EvalResult, evaluate
from .evaluation.video import FPS_RANGE
from .model.describe import format_info
from .model.limits import (
    MAX_LATENT_DIM,
    MAX_ROBOTS,
    MAX_TIMESTEPS,
    MAX_TRIALS,
    MAX_TUNNELS,
    PARAM_BOUNDS,
    check_count,
    check_evaluation,
    check_seed,
)
from .model.overrides import option, params_from_overrides
from .model.params import TunnelParams, parse_overrides
from .policies import POLICY_NAMES, make_policy
from .training.driver import RecipeConfig
from .training.recipes import RECIPE_NAMES, MaskablePPOConfig, get_recipe
from .util.config_flags import Flag, add_config_flags, given_flags
from .util.formatting import format_ci
from .util.outputs import check_out_dir, replace_dir, write_json_atomic, write_text_atomic
from .util.units import SECONDS_PER_HOUR

PROG = "tunnel-marl"
SIMULATE_DEFAULTS: dict[str, Any] = {"protocol": "adaptive", "robots": 3, "hours": 3.0, "trials": 10,
                                     "seed": 0, "record_every": 60.0}
"""Defaults of ``simulate`` (its own, independent of the model's parameter defaults)."""
SUMMARY_NAME = "summary.json"
TRIAL_CSV = "trial_{:03d}.csv"



# ---------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 1 I/O error, 2 usage error, 130 interrupted)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:   # --help (0) or an argparse error (2, message already printed)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)

    def run() -> int:
        if getattr(args, "ray", None) is not None:   # checked before any work, passed to every evaluation
            from .evaluation.ray_backend import RayBackend

            args.backend = RayBackend.at(args.ray)
        return int(args.func(args, argv) or 0)

    return run_guarded(run)


def run_guarded(func: Callable[[], int | None], prog: str = PROG) -> int:
    """``func()``'s exit code (None: 0), with the user errors of the module docstring turned into
    one line on stderr naming ``prog``: ValueError 2, OSError 1, Ctrl-C 130, a closed pipe 0.
    Also the entry of the recipe files ``baselines/*.py``."""
    try:
        return int(func() or 0)
    except ValueError as exc:
        _error(str(exc), prog)
        return 2
    except BrokenPipeError:   # the reader went away (e.g. `tunnel-marl info | head`): not an error
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # so the interpreter does not fail again at exit
        return 0
    except OSError as exc:
        _error(f"{exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else ""), prog)
        return 1
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted", file=sys.stderr)
        return 130


def _error(message: str, prog: str = PROG) -> None:
    print(f"{prog}: error: {message}", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description="Robots excavating a narrow tunnel (Aina et al. 2022): "
        "simulate the paper's controllers, reproduce its figures, inspect the model, measure throughput.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    d = SIMULATE_DEFAULTS
    sim = sub.add_parser(
        "simulate", help="run K trials of a controller and write summary.json and per-trial CSVs",
        description="Run K independent trials of one controller and write DIR/trial_000.csv ... "
        "(time series) and DIR/summary.json (config, parameters, aggregate, per-trial records).")
    sim.add_argument("--protocol", default=d["protocol"], metavar="NAME",
                     help=f"controller: {', '.join(POLICY_NAMES)} (default {d['protocol']})")
    sim.add_argument("--robots", type=int, default=None, metavar="N",
                     help=f"number of robots, sets n_robots (default {d['robots']})")
    sim.add_argument("--hours", type=float, default=None, metavar="H",
                     help=f"trial length in hours, sets trial_duration = H x 3600 s (default {d['hours']:g})")
    sim.add_argument("--trials", type=int, default=d["trials"], metavar="K",
                     help=f"number of independent trials (default {d['trials']})")
    sim.add_argument("--seed", type=int, default=d["seed"], metavar="S",
                     help=f"seed of the run (default {d['seed']})")
    sim.add_argument("--out", required=True, metavar="DIR", help="output directory (created if needed)")
    _add_param_arg(sim)
    sim.add_argument("--fixed-length", type=float, default=None, metavar="L",
                     help="keep the tunnel at L BL whatever is dug (sets fixed_length)")
    sim.add_argument("--record-every", type=float, default=d["record_every"], metavar="SECONDS",
                     help=f"interval of the CSV time series, s of robot time (default {d['record_every']:g})")
    sim.add_argument("--policy-arg", action="append", default=[], metavar="NAME=VALUE",
                     help="controller argument, e.g. p_reverse=0.3 or eta=0.3; VALUE is read as "
                          "JSON (numbers, lists, true/false/null), else as a string (repeatable)")
    sim.add_argument("--no-progress", action="store_true", help="do not show the progress bar")
    add_ray_arg(sim)
    sim.set_defaults(func=cmd_simulate)

    rep = sub.add_parser(
        "reproduce", help="run every figure script and write report.md and report.json",
        description="Run the figure scripts (Fig. 3A, 5, 6, 7, 8, 9) into DIR and write DIR/report.md "
        "(the findings table built from the measured data, each figure with one sentence) and "
        "DIR/report.json (the same content as data). Exits 1 if a script failed.")
    rep.add_argument("--out", required=True, metavar="DIR", help="output directory (created if needed)")
    rep.add_argument("--quick", action="store_true",
                     help="smoke run: each script's Config.quick() (seconds per script)")
    rep.add_argument("--seed", type=int, default=0, metavar="S", help="seed of every script (default 0)")
    rep.add_argument("--no-progress", action="store_true", help="do not show the progress bars")
    add_ray_arg(rep)
    rep.set_defaults(func=cmd_reproduce)

    info = sub.add_parser(
        "info", help="print the parameters, observation layout, actions and modes",
        description="Print every model parameter (value and meaning), the observation layout, "
        "the actions at each decision point and the robot modes.")
    info.add_argument("--robots", type=int, default=None, metavar="N", help="number of robots (n_robots)")
    _add_param_arg(info)
    info.set_defaults(func=cmd_info)

    bench = sub.add_parser(
        "bench", help="measure the throughput of the core, the reference and the PettingZoo env",
        description="Measure, side by side, robot-ticks per second of the compiled core (B = 1, 64, "
        "1024 tunnels) and the plain-loop reference, 200 x 3 h of the Adaptive rule through evaluate, "
        "the PettingZoo env (event-driven and per tick) against MPE's simple_spread (package mpe2), "
        "and the cold and warm first-use times; each figure with its target.")
    bench.add_argument("--json", action="store_true", help="print the records as a JSON list")
    bench.add_argument("--out", default=None, metavar="DIR",
                       help="also write the generated results page DIR/speed.md and its data "
                            "DIR/speed.json (replaced as one step, like simulate's --out)")
    bench.add_argument("--quick", action="store_true", help="very short measurements (smoke test)")
    bench.add_argument("--seconds", type=float, default=None, metavar="S",
                       help="wall seconds per measurement (default 1.5, or 0.05 with --quick)")
    bench.add_argument("--threads", type=int, default=None, metavar="T",
                       help="threads for the core (1 .. NUMBA_NUM_THREADS; default: numba's setting)")
    bench.add_argument("--training", action="store_true",
                       help="instead: SB3 PPO training steps/s through the native VecEnv, through "
                            "PettingZoo + SuperSuit, and MaskablePPO (needs the train extra)")
    # its own dest: bench --ray measures Ray itself, and checks ADDRESS after its other flags
    bench.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS", dest="bench_ray",
                       help="instead: evaluation throughput on Ray with 1, 2, ... workers against the local "
                            "run, on a local Ray or the cluster at ADDRESS (writes scaling.png with --out; "
                            "not with --training)")
    bench.add_argument("--timesteps", type=int, default=None, metavar="N",
                       help="with --training: timesteps per timed learn() (default 12288, 768 with --quick)")
    bench.add_argument("--num-envs", type=int, default=None, metavar="B",
                       help="with --training: tunnels B (B x 3 robots slots; default 16, or 4 with --quick)")
    bench.set_defaults(func=cmd_bench)

    bm = sub.add_parser(
        "benchmark", help="compare the scripted controllers and learned policies on held-out seeds",
        description="Evaluate Active, Reversal, Adaptive, Lorenz, random, the shipped learned policy and "
        "each --model on the same held-out seed (growing tunnel; generalization to 2, 5, 8 robots and "
        "fixed 5 and 15 BL tunnels), with the best fixed unequal workload of a grid search on a selection "
        "seed as best_unequal (unless --no-headroom), and write DIR/benchmark.json, benchmark.md, "
        "mass_vs_time.png and learned_behaviour.png.")
    bm.add_argument("--out", required=True, metavar="DIR", help="output directory (created if needed)")
    bm.add_argument("--model", action="append", default=[], metavar="PATH",
                    help="a trained model zip (MaskablePPO, RecurrentPPO or PPO) or RLlib checkpoint "
                         "directory to include (repeatable); read without running code unless --trust-model")
    bm.add_argument("--trust-model", action="store_true",
                    help="load the --model files with SB3's or RLlib's unpickling, which RUNS CODE in them: "
                         "only for files you trust (needed for models with custom classes)")
    add_config_flags(bm, BenchmarkConfig, BENCHMARK_FLAGS, only=BENCHMARK_FLAGS)
    bm.add_argument("--quick", action="store_true",
                    help="smoke run in seconds: 8 trials of 0.5 h, 4 per generalization setting and "
                         "per point of a tiny headroom grid")
    bm.add_argument("--no-progress", action="store_true", help="do not show the progress bar")
    bm.add_argument("--no-shipped", action="store_true", help="leave out the shipped learned policy")
    add_ray_arg(bm)
    bm.set_defaults(func=cmd_benchmark)

    ren = sub.add_parser(
        "render", help="draw one trial of each controller into an animated GIF (or MP4)",
        description="Run trial 0 of --seed for each --protocol (and --model) with the same random streams "
        "and write their frames (the tunnel, the robots coloured by mode, contacts, the clock, the length "
        "and a 1 BL scale), one panel per controller, to FILE.gif or FILE.mp4 (MP4 needs imageio-ffmpeg).")
    ren.add_argument("--protocol", action="append", default=[], metavar="NAME",
                     help=f"controller to draw, one panel each: {', '.join(POLICY_NAMES)} "
                          "(repeatable; default adaptive unless --model is given)")
    ren.add_argument("--model", action="append", default=[], metavar="PATH",
                     help="a trained model zip to draw as a panel too (repeatable); read without "
                          "unpickling anything unless --trust-model")
    ren.add_argument("--trust-model", action="store_true",
                     help="load the --model files with SB3's unpickling, which RUNS CODE stored in them")
    ren.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the trial (default 0)")
    ren.add_argument("--robots", type=int, default=None, metavar="N", help="number of robots (n_robots)")
    _add_param_arg(ren)
    ren.add_argument("--start", type=float, default=0.0, metavar="SECONDS",
                     help="robot time at which the video starts, s (default 0)")
    window = ren.add_mutually_exclusive_group()
    window.add_argument("--seconds", type=float, default=None, metavar="S",
                        help=f"robot time shown, s (default {RENDER_SECONDS:g})")
    window.add_argument("--hours", type=float, default=None, metavar="H", help="robot time shown, h")
    ren.add_argument("--every", type=int, default=RENDER_EVERY, metavar="TICKS",
                     help=f"ticks of the model per frame (default {RENDER_EVERY})")
    ren.add_argument("--fps", type=float, default=RENDER_FPS, metavar="F",
                     help=f"frames per second of the video, {FPS_RANGE[0]:g} to {FPS_RANGE[1]:g} "
                          f"(the fastest a GIF plays; default {RENDER_FPS:g})")
    ren.add_argument("--out", required=True, metavar="FILE",
                     help="FILE.gif or FILE.mp4 (its directory must exist)")
    ren.set_defaults(func=cmd_render)

    train = sub.add_parser(
        "train", help="train a learned controller with one of the training recipes (needs the train extra)",
        description="Train a shared policy with a recipe of tunnel_marl.training.recipes "
        f"({', '.join(RECIPE_NAMES)}); writes DIR/model.zip, DIR/config.json, DIR/curve.csv, "
        "DIR/curve.png, DIR/checkpoints/ and DIR/journal.json, and resumes from the latest checkpoint "
        "in DIR that the run recorded, with the run's settings (only the budget --timesteps and the "
        "progress bar may differ).")
    train.add_argument("--recipe", required=True, metavar="NAME",
                       help=f"training recipe: {', '.join(RECIPE_NAMES)}")
    add_config_flags(train, RecipeConfig, TRAIN_FLAGS, only=(*TRAIN_FLAGS, "seed"))
    add_config_flags(train, MaskablePPOConfig, only=METHOD_FLAGS)
    train.add_argument("--out", required=True, metavar="DIR", help="output directory (created if needed)")
    train.add_argument("--quick", action="store_true", help="the recipe's tiny smoke configuration")
    train.add_argument("--no-progress", action="store_true", help="do not show the progress bar")
    train.set_defaults(func=cmd_train)
    return parser


BENCHMARK_FLAGS: dict[str, Flag] = {
    "trials": Flag(("--trials",), {"type": int, "metavar": "K"},
                   help="trials per policy and setting (default 200; 8 with --quick)"),
    "seed": Flag(("--seed",), {"type": int, "metavar": "S"},
                 help="seed of every evaluation (default 1000: training runs use seeds 0-99, "
                      "so benchmark seeds are held out)"),
    "robots": Flag(("--robots",), {"type": int, "metavar": "N"},
                   help="robots in the main setting, the fixed tunnels and the headroom search (default 3)"),
    "fixed_lengths": Flag(("--fixed-lengths",), {"type": float, "nargs": "+", "metavar": "L"},
                          help="lengths of the fixed-tunnel settings, BL (default 5 15)"),
    "headroom": Flag(("--headroom",), {"action": argparse.BooleanOptionalAction},
                     help="search the best fixed unequal workload (Lorenz probs and p_reverse) on the "
                          "selection seed and benchmark it as best_unequal (default; --no-headroom: skip "
                          "it)"),
    "headroom_seed": Flag(("--headroom-seed",), {"type": int, "metavar": "S"},
                          help="selection seed of the headroom search (default 999; not --seed)"),
    "headroom_trials": Flag(("--headroom-trials",), {"type": int, "metavar": "K"},
                            help="trials per headroom grid point (default 100; 4 with --quick)"),
}
"""The flags of ``benchmark`` that set
:class:`~tunnel_marl.evaluation.benchmark_config.BenchmarkConfig` fields."""
TRAIN_FLAGS: dict[str, Flag] = {
    "timesteps": Flag(("--timesteps",), {"type": int, "metavar": "N"},
                      help="total timesteps (slot-steps over all tunnels x robots); required unless --quick "
                           f"(default then {RecipeConfig.QUICK['timesteps']})"),
    "n_robots": Flag(("--robots",), {"type": int, "metavar": "N"}, help="robots per tunnel (n_robots)"),
    "trust_model": Flag(("--trust-model",), {"action": "store_true"},
                        help="resume checkpoints in DIR that this run did not record (another program's, an "
                             "older version's, or changed since) with SB3's own loading, which runs code "
                             "stored in them: only for files you trust"),
}
"""The flags of ``train`` that set :class:`~tunnel_marl.training.driver.RecipeConfig` fields
(and ``--seed``)."""
METHOD_FLAGS: tuple[str, ...] = ("latent_dim", "separate_networks", "central_critic", "sample_actions")
"""The flags of ``train`` for the symmetry-breaking methods (fields of the maskable_ppo recipe only)."""


def add_ray_arg(p: argparse.ArgumentParser) -> None:
    """``--ray [ADDRESS]``: the command's evaluations as Ray tasks (:mod:`.evaluation.ray_backend`):
    :func:`main` makes ``args.backend`` of it (None without the flag), which the command passes on."""
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run the trials as Ray tasks: on a local Ray, or on the cluster whose head is at "
                        "ADDRESS (HOST:PORT, ray://HOST:PORT or auto); same results (needs the ray extra)")
    p.set_defaults(backend=None)


def _add_param_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="model parameter override, e.g. grab_success=0.5 (repeatable; "
                        "see `tunnel-marl info`)")


# ---------------------------------------------------------------------------
# parameters and controllers from the command line
# ---------------------------------------------------------------------------
MAX_HOURS = PARAM_BOUNDS["trial_duration"].high / SECONDS_PER_HOUR
"""Largest ``--hours`` (the bound of trial_duration, :data:`tunnel_marl.model.limits.PARAM_BOUNDS`)."""


def build_params(param_items: list[str], robots: int | None = None, hours: float | None = None,
                 fixed_length: float | None = None,
                 defaults: dict[str, Any] | None = None) -> TunnelParams:
    """TunnelParams from ``--param`` items and the dedicated flags (which must not contradict them).

    ``defaults`` are applied to fields that neither a flag nor ``--param`` sets. An error
    about a field set by a dedicated flag names the flag (``--robots``, not ``n_robots``)
    (:func:`tunnel_marl.model.overrides.params_from_overrides`).
    """
    set_by: dict[str, Any] = {}
    if robots is not None:
        set_by["n_robots"] = option("--robots", robots)
    if hours is not None:
        if not (math.isfinite(hours) and 0 < hours <= MAX_HOURS):
            raise ValueError(f"--hours must be in (0, {MAX_HOURS:g}] h, got {hours:g}")
        set_by["trial_duration"] = option("--hours", hours * SECONDS_PER_HOUR, float(hours))
    if fixed_length is not None:
        set_by["fixed_length"] = option("--fixed-length", fixed_length, float(fixed_length))
    return params_from_overrides(parse_overrides(param_items), set_by=set_by, defaults=defaults)


def parse_policy_args(items: list[str]) -> dict[str, Any]:
    """``name=value`` strings into keyword arguments; values are JSON if they parse, else strings."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, raw = item.partition("=")
        name, raw = name.strip(), raw.strip()
        if not sep or not name.isidentifier():
            raise ValueError(f"policy argument {item!r} must look like name=value")
        if name in out:
            raise ValueError(f"policy argument {name!r} is given twice")
        try:
            value = json.loads(raw, parse_constant=lambda c, n=name: _not_finite(n, c))
        except json.JSONDecodeError:
            value = {"none": None, "true": True, "false": False}.get(raw.lower(), raw)
        out[name] = value
    return out


def _not_finite(name: str, constant: str) -> None:
    """``json.loads`` hook for Infinity / NaN: a policy argument must be a finite number."""
    raise ValueError(f"policy argument {name} must be a finite number, got {constant}")


def build_policy(protocol: str, kwargs: dict[str, Any]):
    """The controller ``protocol`` with ``kwargs``; ValueError naming the protocol or the argument."""
    name = str(protocol).strip().lower()
    if name not in POLICY_NAMES:
        raise ValueError(f"unknown protocol {protocol!r}; allowed: {', '.join(POLICY_NAMES)}")
    try:
        return make_policy(name, **kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"bad --policy-arg for protocol {name!r}: {exc}") from None


# ---------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------
def cmd_simulate(args: argparse.Namespace, argv: list[str]) -> int:
    d = SIMULATE_DEFAULTS
    params = build_params(args.param, robots=args.robots, hours=args.hours, fixed_length=args.fixed_length,
                          defaults={"n_robots": d["robots"],
                                    "trial_duration": d["hours"] * SECONDS_PER_HOUR})
    kwargs = parse_policy_args(args.policy_arg)
    policy = build_policy(args.protocol, kwargs)
    check_seed(args.seed, "--seed")
    if not (math.isfinite(args.record_every) and args.record_every > 0):
        raise ValueError(f"--record-every must be > 0 s, got {args.record_every:g}")
    check_evaluation(params.n_robots, args.trials, params.trial_duration, args.record_every,
                     traces=callable(getattr(policy, "traces", None)), labels=SIMULATE_LABELS)
    out = check_out_dir(args.out, kind="simulate")

    start = time.perf_counter()
    result = evaluate(policy, params, num_trials=args.trials, seed=args.seed,
                      record_every=args.record_every, progress=not args.no_progress, backend=args.backend)
    wall = time.perf_counter() - start

    csv_names = [TRIAL_CSV.format(k) for k in range(result.num_trials)]
    payload = {
        "tunnel_marl_version": __version__,
        "command": [PROG, *argv],
        "protocol": policy.name,
        "seed": int(args.seed),
        "trials": result.num_trials,
        "hours": params.trial_duration / SECONDS_PER_HOUR,
        "record_every_s": float(args.record_every),
        "params": params.to_dict(),
        "policy": {"name": policy.name, "repr": repr(policy), "kwargs": kwargs},
        "wall_time_s": wall,
        "files": csv_names,
        "aggregate": result.summary(),
        "per_trial": result.trial_records(),
    }
    with replace_dir(out, "simulate") as tx:   # the new run replaces the old one as one step
        for k, name in enumerate(csv_names):
            write_text_atomic(tx.path / name, trial_csv(result, k))
        write_json_atomic(tx.path / SUMMARY_NAME, payload)
    print(format_aggregate(result))
    print(f"wrote {Path(args.out) / SUMMARY_NAME} and {len(csv_names)} trial CSV file(s) in {wall:.1f} s")
    return 0


SIMULATE_LABELS = {"num_trials": "--trials", "record_every": "--record-every"}
"""Flags of ``simulate`` and ``benchmark`` for the sizes of
:func:`tunnel_marl.model.limits.check_evaluation`."""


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



SIMULATE_MEASURES: tuple[str, ...] = ("mass_g", "tunnel_length_bl", "trips_per_robot", "gini_trips",
                                      "fraction_outside", "fraction_contact", "give_ups_per_trial")
"""The measures (:data:`tunnel_marl.evaluation.evaluate.MEASURES`) printed after a simulation."""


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


# ---------------------------------------------------------------------------
# reproduce
# ---------------------------------------------------------------------------
def cmd_reproduce(args: argparse.Namespace, argv: list[str]) -> int:
    from .reproduce import REPORT_JSON, REPORT_MD, findings_table, run_reproduce

    check_seed(args.seed, "--seed")
    report = run_reproduce(args.out, quick=args.quick, seed=args.seed, progress=not args.no_progress,
                           command=[PROG, *argv], backend=args.backend)   # --out as typed: Path("") is "."
    out = Path(args.out)
    print(findings_table(report["findings"]))
    for e in report["errors"]:
        _error(f"{e['script']} failed: {e['error']}")
    print(f"wrote {out / REPORT_MD} and {out / REPORT_JSON} in {report['wall_time_s']:.1f} s")
    return 0 if report["ok"] else 1


# ---------------------------------------------------------------------------
# info
# ---------------------------------------------------------------------------
def cmd_info(args: argparse.Namespace, argv: list[str]) -> int:
    print(format_info(build_params(args.param, robots=args.robots), prog=PROG))
    return 0


# ---------------------------------------------------------------------------
# bench
# ---------------------------------------------------------------------------
def cmd_bench(args: argparse.Namespace, argv: list[str]) -> int:
    from .perf.throughput import format_table, run_bench

    if args.training and args.bench_ray is not None:
        raise ValueError("--ray does not apply with --training (training is measured on this machine; "
                         "bench --ray measures evaluations on Ray)")
    if args.training:
        return cmd_bench_training(args, argv)
    if args.bench_ray is not None:
        return cmd_bench_ray(args, argv)
    for flag, value in (("--timesteps", args.timesteps), ("--num-envs", args.num_envs)):
        if value is not None:
            raise ValueError(f"{flag} applies only with --training")
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise ValueError(f"--seconds must be > 0, got {args.seconds:g}")
    out = None if args.out is None else check_out_dir(args.out, kind="bench")
    note = None if args.json else (lambda label: print(f"measuring {label} ...", file=sys.stderr, flush=True))
    records = run_bench(quick=args.quick, wall_s=args.seconds, progress=note, threads=args.threads)
    table = format_table(records)
    print(json.dumps(records, indent=1) if args.json else table)
    if out is not None:
        write_speed_page(out, "bench", "Speed of the core, the reference and the PettingZoo env",
                         [PROG, *argv], records, table)
    return 0


SPEED_MD, SPEED_JSON, SCALING_PNG = "speed.md", "speed.json", "scaling.png"
"""Names of the generated results page and its data written by ``bench --out DIR``."""


def speed_page(title: str, command: list[str], table: str) -> str:
    """The Markdown page of a bench run: its command and the table :func:`format_table` printed."""
    return (f"# {title}\n\nGenerated by `{' '.join(command)}` from `{SPEED_JSON}` beside this page; "
            f"rerun that command to measure again.\n\n```\n{table}\n```\n")


def write_speed_page(out: Path, kind: str, title: str, command: list[str], records: list[dict[str, Any]],
                     table: str, figure: Any = None) -> None:
    """Write ``speed.json`` (command, machine, records) and ``speed.md`` into ``out`` as one step;
    ``figure(path)`` draws ``scaling.png`` into the same step (linked from the page)."""
    import platform

    data = {"command": command, "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                            "python": platform.python_version()},
            "title": title, "records": records}
    with replace_dir(out, kind) as tx:
        write_json_atomic(tx.path / SPEED_JSON, data)
        page = speed_page(title, command, table)
        if figure is not None:
            figure(tx.path / SCALING_PNG)
            page += f"\n![trials per second against workers]({SCALING_PNG})\n"
        write_text_atomic(tx.path / SPEED_MD, page)
    print(f"wrote {Path(out) / SPEED_MD} and {SPEED_JSON}", file=sys.stderr)


def cmd_bench_ray(args: argparse.Namespace, argv: list[str]) -> int:
    """``bench --ray [ADDRESS]``: :func:`tunnel_marl.perf.ray_scaling.run_ray_bench`."""
    from .evaluation.ray_backend import check_ready
    from .perf.ray_scaling import format_table, plot_scaling, run_ray_bench

    for flag, value in (("--timesteps", args.timesteps), ("--num-envs", args.num_envs),
                        ("--seconds", args.seconds), ("--threads", args.threads)):
        if value is not None:
            raise ValueError(f"{flag} does not apply with --ray")
    address = check_ready(args.bench_ray or None)
    out = None if args.out is None else check_out_dir(args.out, kind="bench-ray")
    note = None if args.json else (lambda label: print(f"measuring {label} ...", file=sys.stderr, flush=True))
    records = run_ray_bench(address, quick=args.quick, progress=note)
    table = format_table(records)
    print(json.dumps(records, indent=1) if args.json else table)
    if out is not None:
        write_speed_page(out, "bench-ray", "Evaluation on Ray: 1 worker against 2", [PROG, *argv], records,
                         table, figure=lambda path: plot_scaling(records, path))
    return 0


def cmd_bench_training(args: argparse.Namespace, argv: list[str]) -> int:
    """``bench --training``: :func:`tunnel_marl.perf.training_throughput.run_train_bench`."""
    from .perf.training_throughput import (
        check_dependencies,
        check_train_bench_memory,
        format_table,
        run_train_bench,
    )

    if args.seconds is not None:
        raise ValueError("--seconds does not apply with --training (use --timesteps)")
    for flag, value, limit in (("--timesteps", args.timesteps, MAX_TIMESTEPS),
                               ("--num-envs", args.num_envs, MAX_TUNNELS)):
        if value is not None:
            check_count(flag, value, limit)
    if args.num_envs is not None:
        check_train_bench_memory(args.num_envs, label="--num-envs")
    out = None if args.out is None else check_out_dir(args.out, kind="bench-training")
    check_dependencies()
    note = None if args.json else (lambda label: print(f"training {label} ...", file=sys.stderr, flush=True))
    records = run_train_bench(quick=args.quick, timesteps=args.timesteps, num_envs=args.num_envs,
                              progress=note)
    table = format_table(records)
    print(json.dumps(records, indent=1) if args.json else table)
    if out is not None:
        write_speed_page(out, "bench-training",
                         "Training throughput: native VecEnv vs PettingZoo + SuperSuit",
                         [PROG, *argv], records, table)
    return 0


# ---------------------------------------------------------------------------
# benchmark
# ---------------------------------------------------------------------------
def cmd_benchmark(args: argparse.Namespace, argv: list[str]) -> int:
    from .evaluation.benchmark import benchmark
    from .evaluation.benchmark_report import JSON_NAME, MD_NAME, main_table

    given = given_flags(args, {}, BENCHMARK_FLAGS)
    if "seed" in given:
        check_seed(given["seed"], "--seed")
    if "robots" in given:
        check_count("--robots", given["robots"], MAX_ROBOTS)
    if "trials" in given:
        check_count("--trials", given["trials"], MAX_TRIALS)
    if "fixed_lengths" in given:
        check_values("--fixed-lengths", given["fixed_lengths"], PARAM_BOUNDS["fixed_length"])
    if "headroom_seed" in given:
        check_seed(given["headroom_seed"], "--headroom-seed")
    if "headroom_trials" in given:
        check_count("--headroom-trials", given["headroom_trials"], MAX_TRIALS)
    given["backend"] = args.backend
    cfg = BenchmarkConfig.quick_config(**given) if args.quick else BenchmarkConfig(**given)
    check_evaluation(max(cfg.robots, *cfg.generalization_robots), cfg.trials, cfg.duration, cfg.record_every,
                     traces=True, labels=SIMULATE_LABELS)
    if cfg.headroom:
        check_evaluation(cfg.robots, cfg.headroom_trials, cfg.duration, cfg.duration, traces=False,
                         labels={"num_trials": "--headroom-trials"})
    payload = benchmark(args.out, cfg, models=args.model, shipped=not args.no_shipped,
                        progress=not args.no_progress, note=lambda m: print(m, file=sys.stderr),
                        command=[PROG, *argv], trust_models=args.trust_model)
    print(main_table(payload["records"]))
    out = Path(args.out)
    print(f"wrote {out / MD_NAME}, {out / JSON_NAME} and the figures in {payload['wall_time_s']:.1f} s")
    return 0


# ---------------------------------------------------------------------------
# render
# ---------------------------------------------------------------------------
RENDER_SECONDS, RENDER_EVERY, RENDER_FPS = 600.0, 5, 12.0
"""Defaults of ``render``: 10 minutes of robot time, a frame every 5 ticks, 12 frames per second."""


def cmd_render(args: argparse.Namespace, argv: list[str]) -> int:
    from .evaluation.plotting import PROTOCOL_LABELS
    from .evaluation.video import check_render, render_video

    params = build_params(args.param, robots=args.robots)
    check_seed(args.seed, "--seed")
    protocols = args.protocol or ([] if args.model else ["adaptive"])
    runs = [(PROTOCOL_LABELS.get(policy.name, policy.name), policy)
            for policy in (build_policy(name, {}) for name in protocols)]
    if args.hours is not None:
        seconds = args.hours * SECONDS_PER_HOUR
    else:
        seconds = RENDER_SECONDS if args.seconds is None else args.seconds
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"--seconds/--hours must be > 0, got {seconds:g} s")
    start = float(args.start)
    out = check_render(args.out, params, start, start + seconds, args.fps, args.every,
                       len(runs) + len(args.model))
    if args.model:
        from .policies.catalog import resolve_policies

        loaded = resolve_policies(args.model, shipped=False, trust_models=args.trust_model)
        runs += [(b.label, b.policy) for b in loaded if b.learned]
    info = render_video(out, runs, params, args.seed, start, start + seconds, args.fps, args.every)
    print(f"wrote {out}: {info['frames']} frames of {info['width']} x {info['height']} px at "
          f"{args.fps:g} fps, {info['robot_seconds_per_frame']:g} s of robot time per frame")
    return 0


# ---------------------------------------------------------------------------
# train
# ---------------------------------------------------------------------------
def cmd_train(args: argparse.Namespace, argv: list[str]) -> int:
    given = given_flags(args, {}, (*TRAIN_FLAGS, "seed"))
    if "timesteps" in given:
        check_count("--timesteps", given["timesteps"], MAX_TIMESTEPS)
    elif not args.quick:
        raise ValueError("--timesteps N (the total budget) is required, unless --quick")
    check_seed(given.get("seed", 0), "--seed")
    if "n_robots" in given:
        check_count("--robots", given["n_robots"], MAX_ROBOTS)
    methods = given_flags(args, {}, METHOD_FLAGS)
    if methods and args.recipe != "maskable_ppo":
        flag = "--" + next(iter(methods)).replace("_", "-")
        raise ValueError(f"{flag} is a flag of the maskable_ppo recipe, not of {args.recipe}")
    if "latent_dim" in methods:
        check_count("--latent-dim", methods["latent_dim"], MAX_LATENT_DIM, low=0)
    given.update(methods)
    check_out_dir(args.out, kind="train", replaced=False)   # before torch is imported
    recipe = get_recipe(args.recipe)
    from .policies.learned import algorithm_class

    algorithm_class(recipe.name, purpose="training")   # the packages this recipe needs are there
    kw: dict[str, Any] = {**given, "out": args.out}
    if args.no_progress:
        kw["progress"] = False
    cfg = recipe.config.quick(**kw) if args.quick else recipe.config(**kw)
    path = recipe.main(cfg)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
