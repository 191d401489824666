"""The ``tunnel-marl`` command line: ``simulate``, ``reproduce``, ``info``, ``bench``, ``benchmark``,
``render`` and ``train``. It parses flags and dispatches; the work and its files are the layers'.

Contract
--------
* :func:`main` takes the arguments (``sys.argv[1:]`` by default) and returns the exit
  code; it never raises for a user error. A ``ValueError`` (a bad parameter value, an
  unknown parameter, policy or policy argument, a malformed ``name=value``) prints
  ``tunnel-marl: error: <message>`` to stderr and returns 2, as argparse does for its
  own errors; an ``OSError`` while writing the output returns 1; Ctrl-C returns 130.
  None of these prints a traceback. Sizes, parameter ranges, seeds and the memory a run
  needs (:mod:`tunnel_marl.model.limits`) are checked before any work starts, and an error
  about a value set by a dedicated flag names that flag (``--robots``, not ``n_robots``).
* A flag of several subcommands is defined once, in :data:`SHARED_FLAGS` (its names, help
  and argparse options; a subcommand sets only its default, shown in its help, and whether
  it is required), so its help reads the same everywhere.
* ``--out DIR`` of ``simulate``, ``reproduce``, ``bench``, ``benchmark`` and ``train`` is
  checked by :func:`tunnel_marl.util.outputs.check_out_dir` before any work starts (a usage
  error, status 2, when it cannot be written).
* ``simulate`` runs :func:`tunnel_marl.evaluation.evaluate.evaluate` of ``--policy`` and writes,
  in ``--out DIR``, one CSV time series per trial and ``summary.json``
  (:func:`tunnel_marl.evaluation.records.write_simulation`: swapped in as one step). The old
  flag name ``--protocol`` (of ``simulate`` and ``render``) still works, unlisted.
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
  usage error (training is measured on this machine only). With ``--out DIR`` each writes
  its page (:func:`tunnel_marl.perf.pages.write_speed_page`).
* ``benchmark`` evaluates the scripted controllers, the best fixed unequal workload of a grid
  search on a selection seed (unless ``--no-headroom``), the shipped learned policy and each
  ``--model`` zip on held-out seeds (:func:`tunnel_marl.evaluation.benchmark.benchmark`) and writes
  ``benchmark.md``, ``mass_vs_time.png``, ``learned_behaviour.png`` and
  ``benchmark.json`` into ``--out DIR`` (swapped in as one step, like ``simulate``'s
  and ``reproduce``'s outputs); a missing or unloadable
  ``--model`` returns 2 before any evaluation. ``--model`` files are read without unpickling
  anything unless ``--trust-model`` (which runs code stored in them).
* ``render`` draws trial 0 of ``--seed`` of each ``--policy`` (and ``--model``) into one
  animated ``--out FILE.gif`` (or ``.mp4``) (:mod:`tunnel_marl.evaluation.video`); every input
  (suffix, a writable file, ``--fps``, ``--every``, the window, the frames' memory) is checked first.
* ``train`` runs a recipe of :mod:`tunnel_marl.training.recipes` (part of the installed
  package, RLlib's ``rllib_ppo`` included); every field of the recipe's config is a flag
  (:func:`train_config`), and a flag of another recipe's config is a usage error. An
  unknown recipe, missing training dependencies (the ``train`` extra, or ``ray`` for
  ``rllib_ppo``), a size over its bound, a training seed over 2**32 - 1, and a resume the
  run's journal refuses (:mod:`tunnel_marl.training.journal`: checkpoints it did not record,
  unless ``--trust-model``; other settings) return 2. The recipe's budget (``--timesteps``,
  ``--iterations``) is required unless ``--quick``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ._version import __version__
from .evaluation.benchmark_config import BenchmarkConfig, check_values
from .evaluation.evaluate import evaluate
from .evaluation.records import SUMMARY_NAME, format_aggregate, summary, write_simulation
from .evaluation.video import FPS_RANGE
from .model.describe import format_info
from .model.limits import (
    MAX_LATENT_DIM,
    MAX_ROBOTS,
    MAX_TIMESTEPS,
    MAX_TRAINING_SEED,
    MAX_TRIALS,
    MAX_TUNNELS,
    PARAM_BOUNDS,
    check_count,
    check_evaluation,
    check_seed,
)
from .model.overrides import flag_options, params_from_overrides
from .model.params import parse_overrides
from .perf.pages import write_speed_page
from .policies import POLICY_NAMES, make_policy
from .training.recipes import RECIPE_NAMES, RECIPES, get_recipe
from .util.config_flags import Flag, add_config_flags, default_text, given_flags
from .util.dataclass_docs import field_docs
from .util.outputs import check_out_dir
from .util.units import SECONDS_PER_HOUR

PROG = "tunnel-marl"
SIMULATE_DEFAULTS: dict[str, Any] = {"policy": "adaptive", "robots": 3, "hours": 3.0, "trials": 10,
                                     "seed": 0, "record_every": 60.0}
"""Defaults of ``simulate`` (its own, independent of the model's parameter defaults)."""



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
        args.backend = None   # where the command's evaluations run: here, unless --ray
        if getattr(args, "ray", None) is not None:   # checked before any work, passed to every evaluation
            from .evaluation.ray_backend import RayBackend

            args.backend = RayBackend.at(args.ray)
        return int(args.func(args, argv) or 0)

    return run_guarded(run)


def run_guarded(func: Callable[[], int | None], prog: str = PROG) -> int:
    """``func()``'s exit code (None: 0), with the user errors of the module docstring turned into
    one line on stderr naming ``prog``: ValueError 2, OSError 1, Ctrl-C 130, a closed pipe 0."""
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


# ---------------------------------------------------------------------------
# the flags several subcommands share
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class SharedFlag:
    """A flag of several subcommands: defined once, so its help reads the same in each."""

    names: tuple[str, ...]
    """The flag's option strings."""
    help: str
    """Its help, the same in every subcommand (each subcommand's default is shown after it)."""
    options: Mapping[str, Any] = field(default_factory=dict)
    """Further ``add_argument`` keywords (``type``, ``metavar``, ``action``, ...)."""


SHARED_FLAGS: dict[str, SharedFlag] = {
    "out": SharedFlag(("--out",), "where the command writes: its output directory (created if needed; the "
                      "command's description says what it holds), or render's video file",
                      {"metavar": "DIR"}),
    "seed": SharedFlag(("--seed",), "seed of the random streams: trial k of a seed is the same run "
                       "everywhere (an integer in [0, 2**64 - 1]; a training run's in [0, 2**32 - 1])",
                       {"type": int, "metavar": "S"}),
    "param": SharedFlag(("--param",), "model parameter override, e.g. grab_success=0.5 (repeatable; see "
                        "`tunnel-marl info`)", {"action": "append", "metavar": "NAME=VALUE"}),
    "robots": SharedFlag(("--robots",), "robots per tunnel (sets n_robots)", {"type": int, "metavar": "N"}),
    "hours": SharedFlag(("--hours",), "hours of robot time: the length of each trial (simulate: sets "
                        "trial_duration = H x 3600 s), or the time shown (render)",
                        {"type": float, "metavar": "H"}),
    "seconds": SharedFlag(("--seconds",), "seconds: of wall time per measurement (bench), or of robot time "
                          "shown (render)", {"type": float, "metavar": "S"}),
    "trials": SharedFlag(("--trials",), "independent trials (benchmark: per policy and setting)",
                         {"type": int, "metavar": "K"}),
    "quick": SharedFlag(("--quick",), "a smoke run of seconds: the command's smallest settings (its "
                        "description says which)", {"action": "store_true"}),
    "no_progress": SharedFlag(("--no-progress",), "do not show progress bars", {"action": "store_true"}),
    "policy": SharedFlag(("--policy",), f"controller: {', '.join(POLICY_NAMES)} (render: repeatable, one "
                         "panel each; default adaptive unless --model is given)", {"metavar": "NAME"}),
    "model": SharedFlag(("--model",), "a trained model to include beside the controllers: an SB3 zip "
                        "(MaskablePPO, RecurrentPPO or PPO) or an RLlib checkpoint directory (repeatable); "
                        "read without running code unless --trust-model",
                        {"action": "append", "default": [], "metavar": "PATH"}),
    "trust_model": SharedFlag(("--trust-model",), "read --model files and the checkpoints a training run "
                              "resumes with SB3's or RLlib's own loading, which RUNS CODE stored in them: "
                              "only for files you trust (a model with custom classes; a run this version did "
                              "not record)", {"action": "store_true"}),
    "ray": SharedFlag(("--ray",), "on Ray: a local Ray, or the cluster whose head is at ADDRESS (HOST:PORT, "
                      "ray://HOST:PORT or auto); the trials run as Ray tasks with the same results (bench: "
                      "measures that throughput instead; needs the ray extra)",
                      {"nargs": "?", "const": "", "default": None, "metavar": "ADDRESS"}),
    "timesteps": SharedFlag(("--timesteps",), "training timesteps (slot-steps over all tunnels x robots): "
                            "the total budget (train; required unless --quick), or per timed learn() "
                            "(bench --training)", {"type": int, "metavar": "N"}),
    "num_envs": SharedFlag(("--num-envs",), "tunnels stepped together (B: B x robots slots of the shared "
                           "policy)", {"type": int, "metavar": "B"}),
}
"""Every flag that more than one subcommand takes (tests/test_cli.py checks that no subcommand defines
one of its own)."""


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, with each shared flag's default for this subcommand after its help."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = super()._get_help_string(action)
        shown = getattr(action, "shown_default", None)
        return text if shown is None or text is None else f"{text} (default {shown})"


def add_flag(parser: Any, key: str, shown_default: Any = None, **options: Any) -> argparse.Action:
    """Add the shared flag ``key`` of :data:`SHARED_FLAGS` to ``parser`` (or an argument group), with
    ``options`` (``default``, ``required``, ``dest``, ...) over its own; ``shown_default`` is the
    default printed after its help."""
    flag = SHARED_FLAGS[key]
    action = parser.add_argument(*flag.names, help=flag.help, **{**flag.options, **options})
    if shown_default is not None:
        action.shown_default = shown_default   # type: ignore[attr-defined]
    return action


def add_flags(parser: Any, *keys: str, **options: Mapping[str, Any]) -> None:
    """Add the shared flags ``keys`` of :data:`SHARED_FLAGS` to ``parser``, in this order, each with
    the :func:`add_flag` keywords ``options[key]`` (``default``, ``required``, ``shown_default`` ...)
    when given."""
    unknown = sorted(set(options) - set(keys))
    if unknown:
        raise TypeError(f"options for flags not added: {', '.join(unknown)}")
    for key in keys:
        add_flag(parser, key, **options.get(key, {}))


def shown(value: Any, text: Any = None) -> dict[str, Any]:
    """The :func:`add_flag` keywords of a flag whose default is ``value``, shown after its help as
    ``text`` (default: the value itself)."""
    return {"default": value, "shown_default": value if text is None else text}


REQUIRED: Mapping[str, Any] = {"required": True}
"""The :func:`add_flag` keywords of a flag the subcommand requires."""


def add_policy_flag(parser: Any, **options: Any) -> None:
    """``--policy`` (:data:`SHARED_FLAGS`) and its old name ``--protocol``, unlisted, into the same dest."""
    add_flag(parser, "policy", **options)
    parser.add_argument("--protocol", dest="policy", default=argparse.SUPPRESS, help=argparse.SUPPRESS,
                        **{k: v for k, v in options.items() if k in ("action",)})


def _subcommand(sub: Any, name: str, func: Callable[..., int], help_: str,
                description: str) -> argparse.ArgumentParser:
    """The subcommand ``name``, run by ``func(args, argv)``."""
    parser = sub.add_parser(name, help=help_, description=description, formatter_class=HelpFormatter)
    parser.set_defaults(func=func)
    return parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description="Robots excavating a narrow tunnel (Aina et al. 2022): "
        "simulate the paper's controllers, reproduce its figures, inspect the model, measure throughput.",
        formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    d = SIMULATE_DEFAULTS
    sim = _subcommand(
        sub, "simulate", cmd_simulate,
        "run K trials of a controller and write summary.json and per-trial CSVs",
        "Run K independent trials of one controller and write DIR/trial_000.csv ... "
        "(time series) and DIR/summary.json (config, parameters, aggregate, per-trial records).")
    add_policy_flag(sim, default=d["policy"], shown_default=d["policy"])
    add_flags(sim, "robots", "hours", "trials", "seed", "out", "param", robots=shown(None, d["robots"]),
              hours=shown(None, f"{d['hours']:g}"), trials=shown(d["trials"]), seed=shown(d["seed"]),
              out=REQUIRED, param={"default": []})
    sim.add_argument("--fixed-length", type=float, default=None, metavar="L",
                     help="keep the tunnel at L BL whatever is dug (sets fixed_length)")
    sim.add_argument("--record-every", type=float, default=d["record_every"], metavar="SECONDS",
                     help=f"interval of the CSV time series, s of robot time (default {d['record_every']:g})")
    sim.add_argument("--policy-arg", action="append", default=[], metavar="NAME=VALUE",
                     help="controller argument, e.g. p_reverse=0.3 or eta=0.3; VALUE is read as "
                          "JSON (numbers, lists, true/false/null), else as a string (repeatable)")
    add_flags(sim, "no_progress", "ray")

    rep = _subcommand(
        sub, "reproduce", cmd_reproduce, "run every figure script and write report.md and report.json",
        "Run the figure scripts (Fig. 3A, 5, 6, 7, 8, 9) into DIR and write DIR/report.md "
        "(the findings table built from the measured data, each figure with one sentence) and "
        "DIR/report.json (the same content as data). Exits 1 if a script failed. --quick runs each "
        "script's Config.quick() (seconds per script).")
    add_flags(rep, "out", "quick", "seed", "no_progress", "ray", out=REQUIRED, seed=shown(0))

    _subcommand(
        sub, "compile", cmd_compile, "compile the kernels for this machine now (cached on disk)",
        "Compile every compiled function a session uses (the trial loop of each controller and of "
        "the shipped network policy, batched stepping, the PettingZoo env) for this machine, into "
        "numba's disk cache: about a minute the first time, about a second when the cache is "
        "current. `make` runs it when it installs; run it again after an upgrade, or on each "
        "machine of a cluster, so that no later run waits for a compile. A line on stderr names "
        "each function while it compiles.")

    info = _subcommand(
        sub, "info", cmd_info, "print the parameters, observation layout, actions and modes",
        "Print every model parameter (value and meaning), the observation layout, "
        "the actions at each decision point and the robot modes.")
    add_flags(info, "robots", "param", robots={"default": None}, param={"default": []})

    bench = _subcommand(
        sub, "bench", cmd_bench, "measure the throughput of the core, the reference and the PettingZoo env",
        "Measure, side by side, robot-ticks per second of the compiled core (B = 1, 64, "
        "1024 tunnels) and the plain-loop reference, 200 x 3 h of the Adaptive rule through evaluate, "
        "the PettingZoo env (event-driven and per tick) against MPE's simple_spread (package mpe2), "
        "and the cold and warm first-use times; each figure with its target. With --out DIR it also "
        "writes the generated results page DIR/speed.md and its data DIR/speed.json (replaced as one "
        "step, like simulate's --out). --quick: very short measurements.")
    bench.add_argument("--json", action="store_true", help="print the records as a JSON list")
    add_flags(bench, "out", "quick", "seconds", out={"default": None},
              seconds=shown(None, "1.5, or 0.05 with --quick"))
    bench.add_argument("--threads", type=int, default=None, metavar="T",
                       help="threads for the core (1 .. NUMBA_NUM_THREADS; default: numba's setting)")
    bench.add_argument("--training", action="store_true",
                       help="instead: SB3 PPO training steps/s through the native VecEnv, through "
                            "PettingZoo + SuperSuit, and MaskablePPO (needs the train extra)")
    # its own dest: bench --ray measures Ray itself, and checks ADDRESS after its other flags
    add_flags(bench, "ray", "timesteps", "num_envs", ray={"dest": "bench_ray"},
              timesteps=shown(None, "12288, or 768 with --quick; --training only"),
              num_envs=shown(None, "16, or 4 with --quick; --training only"))

    bm = _subcommand(
        sub, "benchmark", cmd_benchmark,
        "compare the scripted controllers and learned policies on held-out seeds",
        "Evaluate Active, Reversal, Adaptive, Lorenz, random, the shipped learned policy and "
        "each --model on the same held-out seed (growing tunnel; generalization to 2, 5, 8 robots and "
        "fixed 5 and 15 BL tunnels), with the best fixed unequal workload of a grid search on a selection "
        "seed as best_unequal (unless --no-headroom), and write DIR/benchmark.json, benchmark.md, "
        "mass_vs_time.png and learned_behaviour.png. --quick: a smoke run in seconds, 8 trials of 0.5 h, "
        "4 per generalization setting and per point of a tiny headroom grid.")
    add_flags(bm, "out", "model", "trust_model", "trials", "seed", "robots", out=REQUIRED,
              trials=shown(argparse.SUPPRESS, "200; 8 with --quick"),
              seed=shown(argparse.SUPPRESS,
                         "1000: SB3 training runs use seeds 0-99 and ES training trials seeds of 10,000 "
                         "and more, so benchmark seeds are held out"),
              robots=shown(argparse.SUPPRESS,
                           "3; the main setting, the fixed tunnels and the headroom search"))
    add_config_flags(bm, BenchmarkConfig, BENCHMARK_FLAGS, only=BENCHMARK_FLAGS)
    add_flags(bm, "quick", "no_progress")
    bm.add_argument("--no-shipped", action="store_true", help="leave out the shipped learned policy")
    add_flag(bm, "ray")

    ren = _subcommand(
        sub, "render", cmd_render, "draw one trial of each controller into an animated GIF (or MP4)",
        "Run trial 0 of --seed for each --policy (and --model) with the same random streams "
        "and write their frames (the tunnel, the robots coloured by mode, contacts, the clock, the length "
        "and a 1 BL scale), one panel per controller, to FILE.gif or FILE.mp4 (MP4 needs imageio-ffmpeg).")
    add_policy_flag(ren, action="append", default=[])
    add_flags(ren, "model", "trust_model", "seed", "robots", "param", seed=shown(0), robots={"default": None},
              param={"default": []})
    ren.add_argument("--start", type=float, default=0.0, metavar="SECONDS",
                     help="robot time at which the video starts, s (default 0)")
    window = ren.add_mutually_exclusive_group()
    add_flags(window, "seconds", "hours", seconds=shown(None, f"{RENDER_SECONDS:g}"), hours={"default": None})
    ren.add_argument("--every", type=int, default=RENDER_EVERY, metavar="TICKS",
                     help=f"ticks of the model per frame (default {RENDER_EVERY})")
    ren.add_argument("--fps", type=float, default=RENDER_FPS, metavar="F",
                     help=f"frames per second of the video, {FPS_RANGE[0]:g} to {FPS_RANGE[1]:g} "
                          f"(the fastest a GIF plays; default {RENDER_FPS:g})")
    add_flag(ren, "out", required=True, metavar="FILE")

    train = _subcommand(
        sub, "train", cmd_train,
        "train a learned controller with one of the training recipes (needs the train extra, "
        "or ray for rllib_ppo)",
        f"Train a shared policy with a recipe of tunnel_marl.training.recipes ({', '.join(RECIPE_NAMES)}). "
        "The SB3 recipes write DIR/model.zip, DIR/config.json, DIR/curve.csv, DIR/curve.png, "
        "DIR/checkpoints/ and DIR/journal.json; rllib_ppo writes DIR/checkpoint/, DIR/config.json, "
        "DIR/curve.csv and DIR/journal.json. A rerun resumes from the latest checkpoint in DIR that the run "
        "recorded, with the run's settings (only the budget, the progress display and how the run is "
        "saved and computed may differ). Every setting of the recipe's config is a flag; the budget "
        "(--timesteps, or --iterations for rllib_ppo) is required unless --quick, the recipe's tiny smoke "
        "configuration.")
    train.add_argument("--recipe", required=True, metavar="NAME",
                       help=f"training recipe: {', '.join(RECIPE_NAMES)}")
    add_flags(train, "out", "quick", "no_progress", out=REQUIRED)
    train.set_defaults(converters=add_train_flags(train))
    return parser


BENCHMARK_FLAGS: dict[str, Flag] = {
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
"""The flags of ``benchmark`` of its own that set :class:`~tunnel_marl.evaluation.benchmark.BenchmarkConfig`
fields (``--trials``, ``--seed`` and ``--robots`` are :data:`SHARED_FLAGS`)."""
BENCHMARK_FIELDS: tuple[str, ...] = ("trials", "seed", "robots", *BENCHMARK_FLAGS)
"""The :class:`~tunnel_marl.evaluation.benchmark.BenchmarkConfig` fields ``benchmark`` has flags for."""
TRAIN_SHARED: dict[str, tuple[str, Any]] = {
    "seed": ("seed", 0), "n_robots": ("robots", 3), "param_overrides": ("param", None),
    "trust_model": ("trust_model", None), "timesteps": ("timesteps", None), "num_envs": ("num_envs", 16)}
"""Recipe config fields whose flag is one of :data:`SHARED_FLAGS`: field -> (its key, the default shown)."""
TRAIN_OWN: tuple[str, ...] = ("out", "progress")
"""Recipe config fields set by ``train``'s own flags (``--out``, ``--no-progress``)."""


def _int_tuple(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


TRAIN_SPECIAL: dict[str, Flag] = {
    **{name: Flag((f"--{name.replace('_', '-')}",), {"type": _int_tuple, "metavar": "H1,H2,..."})
       for name in ("net_arch", "hidden")},
    "lambda_": Flag(("--lambda",), {"type": float, "metavar": "LAMBDA"})}
"""The recipe fields whose flag the default rule of :func:`tunnel_marl.util.config_flags.add_config_flags`
does not fit: hidden layer sizes, typed as ``64,64``, and RLlib's GAE ``lambda_``."""


def recipe_fields() -> dict[str, list[str]]:
    """Every field of a recipe's config -> the recipes whose config has it (in the order of ``RECIPES``)."""
    out: dict[str, list[str]] = {}
    for recipe in RECIPES.values():
        for f in dataclasses.fields(recipe.config):
            out.setdefault(f.name, []).append(recipe.name)
    return out


TRAIN_FIELDS: tuple[str, ...] = tuple(name for name in recipe_fields() if name not in TRAIN_OWN)
"""The recipe config fields that are flags of ``train``."""


def train_flag(name: str) -> str:
    """The flag of the recipe config field ``name`` (``--robots`` for ``n_robots``)."""
    if name in TRAIN_SHARED:
        return SHARED_FLAGS[TRAIN_SHARED[name][0]].names[0]
    if name in TRAIN_SPECIAL:
        return TRAIN_SPECIAL[name].names[0]
    return f"--{name.replace('_', '-')}"


def _field_help(name: str, owners: list[str]) -> dict[str, str]:
    """``helps`` of :func:`add_config_flags` for ``name``: none when every recipe that has it documents it
    alike, else each recipe's docstring and default; the budget field says it is required."""
    budget = any(RECIPES[r].budget == name for r in owners)
    variants: dict[tuple[str, str], list[str]] = {}
    for recipe in owners:
        config = RECIPES[recipe].config
        f = next(f for f in dataclasses.fields(config) if f.name == name)
        text = "" if name in TRAIN_SPECIAL or budget else default_text(f)
        variants.setdefault((field_docs(config).get(name, ""), text), []).append(recipe)
    if len(variants) == 1 and not budget:
        return {}
    parts = [f"{doc}{text}" if len(variants) == 1 else f"{', '.join(names)}: {doc}{text}"
             for (doc, text), names in variants.items()]
    return {name: "; ".join(parts) + (" Required unless --quick." if budget else "")}


def add_train_flags(train: argparse.ArgumentParser) -> dict[str, Callable[[Any], Any]]:
    """The flags of every recipe config field (:data:`TRAIN_FIELDS`) into ``train``: the shared ones, then
    one group per set of recipes with the fields only they have; returns the fields' converters."""
    fields = recipe_fields()
    converters: dict[str, Callable[[Any], Any]] = {"param_overrides": parse_overrides}
    for name, (key, shown) in TRAIN_SHARED.items():
        add_flag(train, key, dest=name, default=argparse.SUPPRESS, shown_default=shown)
    groups: dict[tuple[str, ...], list[str]] = {}
    for name in TRAIN_FIELDS:
        if name not in TRAIN_SHARED:
            groups.setdefault(tuple(fields[name]), []).append(name)
    for owners, names in groups.items():
        group = train.add_argument_group("settings of " + ("every recipe" if len(owners) == len(RECIPES)
                                                           else _recipes_text(list(owners))))
        for name in names:
            converters.update(add_config_flags(group, RECIPES[owners[0]].config, TRAIN_SPECIAL, only=[name],
                                               helps=_field_help(name, fields[name])))
    return converters


# ---------------------------------------------------------------------------
# controllers from the command line
# ---------------------------------------------------------------------------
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


def build_policy(policy: str, kwargs: dict[str, Any]):
    """The controller named ``policy`` with ``kwargs``; ValueError naming the policy or the argument."""
    name = str(policy).strip().lower()
    if name not in POLICY_NAMES:
        raise ValueError(f"unknown policy {policy!r}; allowed: {', '.join(POLICY_NAMES)}")
    try:
        return make_policy(name, **kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"bad --policy-arg for policy {name!r}: {exc}") from None


# ---------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------
def cmd_simulate(args: argparse.Namespace, argv: list[str]) -> int:
    d = SIMULATE_DEFAULTS
    params = params_from_overrides(
        parse_overrides(args.param), set_by=flag_options(args.robots, args.hours, args.fixed_length),
        defaults={"n_robots": d["robots"], "trial_duration": d["hours"] * SECONDS_PER_HOUR})
    kwargs = parse_policy_args(args.policy_arg)
    policy = build_policy(args.policy, kwargs)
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
    record = summary(result, {
        "command": [PROG, *argv], "seed": int(args.seed), "trials": result.num_trials,
        "hours": params.trial_duration / SECONDS_PER_HOUR, "record_every_s": float(args.record_every),
        "policy": {"name": policy.name, "repr": repr(policy), "kwargs": kwargs}, "wall_time_s": wall})
    write_simulation(out, result, record)
    print(format_aggregate(result))
    print(f"wrote {Path(args.out) / SUMMARY_NAME} and {result.num_trials} trial CSV file(s) in {wall:.1f} s")
    return 0


SIMULATE_LABELS = {"num_trials": "--trials", "record_every": "--record-every"}
"""Flags of ``simulate`` and ``benchmark`` for the sizes of
:func:`tunnel_marl.model.limits.check_evaluation`."""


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
# compile
# ---------------------------------------------------------------------------
def cmd_compile(args: argparse.Namespace, argv: list[str]) -> int:
    from .perf.throughput import compile_all

    t0 = time.perf_counter()
    parts = compile_all()
    print(f"compiled for this machine and cached: {', '.join(parts)} ({time.perf_counter() - t0:.1f} s)")
    return 0


# ---------------------------------------------------------------------------
# info
# ---------------------------------------------------------------------------
def cmd_info(args: argparse.Namespace, argv: list[str]) -> int:
    print(format_info(params_from_overrides(parse_overrides(args.param), set_by=flag_options(args.robots)),
                      prog=PROG))
    return 0


# ---------------------------------------------------------------------------
# bench
# ---------------------------------------------------------------------------
def _measuring_note(args: argparse.Namespace, verb: str = "measuring") -> Callable[[str], None] | None:
    """The progress line of a bench run on stderr (none with ``--json``)."""
    if args.json:
        return None
    return lambda label: print(f"{verb} {label} ...", file=sys.stderr, flush=True)


def _print_records(args: argparse.Namespace, records: list[dict[str, Any]], table: str) -> None:
    print(json.dumps(records, indent=1) if args.json else table)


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
    records = run_bench(quick=args.quick, wall_s=args.seconds, progress=_measuring_note(args),
                        threads=args.threads)
    table = format_table(records)
    _print_records(args, records, table)
    if out is not None:
        write_speed_page(out, "bench", "Speed of the core, the reference and the PettingZoo env",
                         [PROG, *argv], records, table)
    return 0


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
    records = run_ray_bench(address, quick=args.quick, progress=_measuring_note(args))
    table = format_table(records)
    _print_records(args, records, table)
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
    records = run_train_bench(quick=args.quick, timesteps=args.timesteps, num_envs=args.num_envs,
                              progress=_measuring_note(args, "training"))
    table = format_table(records)
    _print_records(args, records, table)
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

    given = given_flags(args, {}, BENCHMARK_FIELDS)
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
    from .evaluation.plotting import POLICY_LABELS
    from .evaluation.video import check_render, render_video

    params = params_from_overrides(parse_overrides(args.param), set_by=flag_options(args.robots))
    check_seed(args.seed, "--seed")
    names = args.policy or ([] if args.model else ["adaptive"])
    runs = [(POLICY_LABELS.get(policy.name, policy.name), policy)
            for policy in (build_policy(name, {}) for name in names)]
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
def _recipes_text(names: list[str]) -> str:
    return (f"the {names[0]} recipe" if len(names) == 1
            else f"the {', '.join(names[:-1])} and {names[-1]} recipes")


def train_config(args: argparse.Namespace) -> tuple[Any, Any]:
    """The recipe of ``--recipe`` and its config from the flags given (the rest the recipe's defaults,
    or its ``quick()`` ones), checked before any work: every flag given is a field of the recipe's
    config, the budget is given unless ``--quick``, sizes and the seed are in their bounds (errors
    naming the flag), ``--out`` can hold a training run, and the recipe exists (in that order)."""
    known = RECIPES.get(args.recipe)   # an unknown name is get_recipe's error, once --out is checked
    owners = recipe_fields()
    given = given_flags(args, args.converters, TRAIN_FIELDS)
    for name in given:
        if known is not None and known.name not in owners[name]:
            raise ValueError(f"{train_flag(name)} is a flag of {_recipes_text(owners[name])}, "
                             f"not of {known.name}")
    if known is not None and known.budget not in given and not args.quick:
        raise ValueError(f"{train_flag(known.budget)} N (the total budget) is required, unless --quick")
    for name, limit, low in (("timesteps", MAX_TIMESTEPS, 1), ("n_robots", MAX_ROBOTS, 1),
                             ("num_envs", MAX_TUNNELS, 1), ("latent_dim", MAX_LATENT_DIM, 0)):
        if name in given:
            check_count(train_flag(name), given[name], limit, low=low)
    check_seed(given.get("seed", 0), "--seed", high=MAX_TRAINING_SEED)
    check_out_dir(args.out, kind="train", replaced=False)   # before torch or ray is imported
    recipe = get_recipe(args.recipe)
    kw: dict[str, Any] = {**given, "out": args.out}
    if args.no_progress:
        kw["progress"] = False
    return recipe, recipe.config.quick(**kw) if args.quick else recipe.config(**kw)


def cmd_train(args: argparse.Namespace, argv: list[str]) -> int:
    recipe, cfg = train_config(args)
    recipe.check_dependencies()
    print(f"wrote {recipe.main(cfg)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
