"""What each method for breaking the robots' symmetry reached: trained alike, measured alike.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python experiments/methods.py --runs runs/methods-train --out docs/methods   # hours on 2 cores
    python experiments/methods.py --methods es_index es_idfree --keep docs/methods/methods.json \
        --runs runs/methods-train --out docs/methods                               # ~1 h: ES only
    python experiments/methods.py --measure-only --keep docs/methods/methods.json \
        --out docs/methods                                                        # minutes: no training
    python experiments/methods.py --quick --out /tmp/methods                       # a minute

Robots that share one policy and start alike have nothing in their observations that tells
them apart, while the best fixed split of the work (one robot idle, two that never give
up) digs far more than the Adaptive rule (the benchmark's ``best_unequal`` row). Each
method of :data:`METHODS` is one training recipe with its flags, trained once per seed of
``seeds`` with the same budget (``timesteps`` for the SB3 recipes, ``generations`` for
``es``); a run directory (``runs/<method>-s<seed>``) that already holds a finished run is not
trained again (and a killed run resumes, as ``tunnel-marl train`` does). Nothing is selected:
the model of a method and seed is its final model. A row gives the mean over the seeds and
their spread (the sample standard deviation of the per-seed ratios), and each seed's ratio.
``--keep FILE ...`` keeps the trained seeds (model files and training records) of earlier
``methods.json`` files that are not trained this time: the other methods' rows, and a rerun
method's other seeds, so that seeds trained in separate runs (on separate machines) make one row.
A kept model is measured again beside this run's Adaptive rule, never shown with numbers measured
against another one; ``--measure-only`` trains nothing and measures the kept seeds again (after a
change of the Adaptive rule, or of the held-out trials' code).

Every final model then plays ``trials`` trials of 3 h on the held-out ``eval_seed``
(the benchmark's), beside the Adaptive rule and the best fixed unequal workload found on
the benchmark's selection seed (:func:`tunnel_marl.evaluation.headroom.run_headroom`), all with the same
seed (common random numbers), on the config's ``backend`` (``--ray [ADDRESS]``: the same numbers).
Directories are recorded relative to the repository (or the current directory): never an absolute
path. Writes into ``--out``: ``methods.json`` (config, for each
method its recipe, flags, training wall time, training curve and held-out measures),
``methods.md`` (the table, generated from the JSON by :func:`render`), ``curves.png``
(every method's training curve) and ``models/<method>-s<seed>.<zip|json>`` (each final model,
a copy).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tunnel_marl._version import provenance, provenance_line, require_env_version
from tunnel_marl.evaluation.benchmark import torch_single_thread
from tunnel_marl.evaluation.benchmark_config import BenchmarkConfig
from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.evaluation.headroom import best_unequal, run_headroom
from tunnel_marl.experiments import common
from tunnel_marl.model.params import make_params
from tunnel_marl.policies.catalog import compiled_form
from tunnel_marl.policies.load import load_policy
from tunnel_marl.training.driver import read_curve
from tunnel_marl.training.es import DEFAULT_SENSES
from tunnel_marl.training.recipes import get_recipe
from tunnel_marl.util.formatting import shown_path
from tunnel_marl.util.outputs import atomic_path

DATA = "methods.json"
TABLE = "methods.md"
FIGURE = "curves.png"
MODELS = "models"
HEAD = ("name", "what", "kind", "recipe", "flags", "budget")
"""The keys of a method's row that describe it (the rest are its measures and seeds)."""
MEASURED = ("mass_g", "gini_trips", "rests_per_robot", "give_ups_per_trial", "fraction_contact")
"""Held-out measures of each row (keys of :data:`tunnel_marl.evaluation.evaluate.MEASURES`)."""


@dataclass(frozen=True)
class Method:
    """One way of training the robots: a recipe and the flags that make the method."""

    name: str
    recipe: str
    flags: dict[str, Any]
    what: str
    shared: bool = True
    """One policy for every robot (False: separate networks, a different claim)."""


INDEX_SENSES = DEFAULT_SENSES
"""What the ES methods with the robot index read: the recipe's default senses."""
IDFREE_SENSES = ("decision", "carrying", "length_measurement", "last_outcome", "trips", "successful_trips",
                 "rests")
"""What the ID-free ES methods read: the robot's own senses and history, no index."""

METHODS: dict[str, Method] = {m.name: m for m in (
    Method("shared", "maskable_ppo", {}, "one shared MLP, argmax actions (the recipe's defaults)"),
    Method("entropy", "maskable_ppo", {"sample_actions": True, "ent_coef": 0.03},
           "stochastic: a 3x entropy bonus, and the robots act by sampling (evaluation included)"),
    Method("recurrent", "recurrent_ppo", {}, "memory: a shared LSTM policy (RecurrentPPO; no action masks)"),
    Method("latent", "maskable_ppo", {"latent_dim": 4},
           "a per-robot random latent (4 numbers) drawn at each trial start, read by the shared policy"),
    Method("central_critic", "maskable_ppo", {"central_critic": True},
           "MAPPO-style: a critic on the tunnel's global state, local actors"),
    Method("latent_critic", "maskable_ppo", {"latent_dim": 4, "central_critic": True, "sample_actions": True,
                                             "ent_coef": 0.03},
           "latent, central critic and sampled actions together"),
    Method("separate_networks", "maskable_ppo", {"separate_networks": True},
           "heterogeneous: one actor network per robot index (not one shared policy)", shared=False),
    Method("es_index", "es", {"senses": INDEX_SENSES, "hidden": (4,)},
           "CMA-ES over a compiled shared network (4 tanh units) reading its decision, load, L' and its "
           "robot index (one-hot), trained on 2, 3, 5 and 8 robots and fixed 5 and 15 BL tunnels; samples "
           "its actions"),
    Method("es_idfree", "es", {"senses": IDFREE_SENSES, "hidden": (4,)},
           "ID-free CMA-ES: the same search, the network reads only its own senses and history (decision, "
           "load, L', last outcome, its trip, success and rest counts), no index"),
    Method("es_floor", "es", {"senses": INDEX_SENSES, "hidden": (4,), "floor_weight": 20.0},
           "es_index's search with a floor in its fitness: a shortfall below Adaptive with 2, 5 or 8 robots "
           "or on a fixed tunnel counts 21 times a gain there (floor_weight 20 on top of its weight 1), so "
           "the main scenario's gain is sought among rules that lose nowhere"),
    Method("es_idfree_floor", "es", {"senses": IDFREE_SENSES, "hidden": (4,), "floor_weight": 20.0},
           "es_idfree's ID-free search with es_floor's floor in its fitness (floor_weight 20)"),
    Method("mappo_index", "mappo", {"robot_index": True},
           "PPO the MAPPO way (one sample per robot decision, discount per second of robot time, value "
           "normalisation, time-aware trial end) with the robot index one-hot as agent indication, trained "
           "on 2, 3, 5 and 8 robots"),
    Method("mappo_idfree", "mappo", {"robot_index": False},
           "ID-free MAPPO: the same trainer and robot counts, the network reads only the robot's own "
           "observation"),
)}
"""The methods, in the order of the table."""


@dataclass
class Config(common.RunsOn):
    """Settings of the methods comparison."""

    out: str = "runs/methods"
    """Output directory for methods.json, methods.md and curves.png."""
    runs: str = "runs/methods-train"
    """Directory of the training runs, one subdirectory per method (kept, resumed)."""
    methods: tuple[str, ...] = tuple(METHODS)
    """Methods to train and measure (names of METHODS)."""
    timesteps: int = 2_000_000
    """Training budget of every SB3 method, timesteps."""
    generations: int = 200
    """Training budget of every evolution-strategies method, generations."""
    updates: int = 600
    """Training budget of every MAPPO-style method, PPO updates."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds of every method (one run and one final model per seed)."""
    keep: tuple[str, ...] = ()
    """Earlier methods.json files whose seeds not trained now are kept, with their model files and
    training records (a later file's seed replaces an earlier one's); each kept model is measured
    again, beside the Adaptive rule of this run."""
    measure_only: bool = False
    """Train nothing: measure the seeds of the ``--keep`` files again (every seed of the chosen
    methods must be among them)."""
    trials: int = 200
    """Held-out trials per row."""
    eval_seed: int = 1000
    """Seed of the held-out trials (the benchmark's)."""
    headroom_trials: int = 100
    """Trials per grid point of the best-fixed-unequal-workload search (on the benchmark's selection seed)."""
    hours: float = 3.0
    """Trial length of the evaluations, hours (training trials keep the model's 3 h)."""
    robots: int = 3
    """Robots per tunnel (training and evaluation)."""
    train_overrides: dict[str, Any] = field(default_factory=dict)
    """Extra recipe settings for every method (the quick run's small sizes)."""
    progress: bool = True
    """Show the training progress bars."""

    @classmethod
    def quick(cls, out: str | None = None) -> Config:
        """A smoke run: every method's recipe in its tiny ``--quick`` form, 4 trials of 10 minutes."""
        return cls(out=out or "runs/methods-quick", runs=f"{out or 'runs/methods-quick'}-train",
                   timesteps=300, generations=2, updates=2, seeds=(0, 1), trials=4, headroom_trials=2,
                   hours=1 / 6,
                   train_overrides={"quick": True},
                   progress=False)


def check(cfg: Config) -> None:
    """ValueError naming the first bad setting, before any work."""
    unknown = [m for m in cfg.methods if m not in METHODS]
    if unknown or not cfg.methods:
        raise ValueError(f"unknown method(s) {', '.join(unknown) or '(none given)'}; "
                         f"methods: {', '.join(METHODS)}")
    if not cfg.seeds or len(set(cfg.seeds)) != len(cfg.seeds) or \
            not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in cfg.seeds):
        raise ValueError(f"seeds must be distinct integers >= 0, got {list(cfg.seeds)}")
    for name in cfg.keep:
        if not Path(name).is_file():
            raise ValueError(f"--keep {name}: no such file")
    if cfg.measure_only and not cfg.keep:
        raise ValueError("--measure-only measures the seeds of --keep files: give at least one --keep FILE")
    for name in ("timesteps", "generations", "trials", "headroom_trials", "robots"):
        value = getattr(cfg, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if not (0 < cfg.hours <= 3.0):
        raise ValueError(f"hours must be in (0, 3], got {cfg.hours!r}")


def headroom_config(cfg: Config) -> BenchmarkConfig:
    """The benchmark settings of the best-fixed-unequal-workload search (its grid; the quick grid for a
    quick run), on the benchmark's selection seed."""
    kw = dict(seed=cfg.eval_seed, robots=cfg.robots, headroom_trials=cfg.headroom_trials,
              duration_s=cfg.hours * common.SECONDS_PER_HOUR, backend=cfg.backend)
    return BenchmarkConfig.quick_config(**kw) if cfg.train_overrides.get("quick") else BenchmarkConfig(**kw)


def budget(cfg: Config, method: Method) -> tuple[str, int]:
    """The budget field of ``method``'s recipe and its value under ``cfg``."""
    name = get_recipe(method.recipe).budget
    return name, int(getattr(cfg, name))


def recipe_config(cfg: Config, method: Method, seed: int) -> Any:
    """The recipe config of ``method`` and ``seed`` under ``cfg`` (the quick form for a quick run)."""
    recipe = get_recipe(method.recipe)
    extra = dict(cfg.train_overrides)
    quick = extra.pop("quick", False)
    field_, value = budget(cfg, method)
    kw = {**method.flags, **extra, field_: value, "seed": seed, "n_robots": cfg.robots,
          "out": str(Path(cfg.runs) / f"{method.name}-s{seed}"), "progress": cfg.progress}
    if recipe.budget == "timesteps":
        kw["select_trials"] = 0
    return recipe.config.quick(**kw) if quick else recipe.config(**kw)


def _jsonish(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def train_method(cfg: Config, method: Method, seed: int) -> Path:
    """Train ``method`` with ``seed`` unless its run directory holds a finished run of this budget;
    its final model file.

    A run directory trained with another recipe, seed, robot count or method flags is a ValueError."""
    rc = recipe_config(cfg, method, seed)
    final = Path(rc.out) / ("model.json" if method.recipe in ("es", "mappo") else "model.zip")
    done = Path(rc.out) / "config.json"
    if done.is_file():
        info = json.loads(done.read_text())
        wanted = {k: _jsonish(getattr(rc, k)) for k in ("seed", "n_robots", *method.flags)}
        found = {k: info.get("config", {}).get(k) for k in wanted}
        if info.get("recipe") != method.recipe or found != wanted:
            raise ValueError(f"{rc.out} holds a {info.get('recipe')} run with {found}, not the method "
                             f"{method.name} ({method.recipe}, {wanted}): use another --runs directory")
        # a model trained on another model version is not this page's
        require_env_version(info.get("env_version"), f"{rc.out} holds a run trained", "use another --runs")
        field_, value = budget(cfg, method)
        if final.is_file() and info.get(field_) == value:
            return final
    return Path(get_recipe(method.recipe).main(rc))


def measures(result: Any) -> dict[str, Any]:
    """The :data:`MEASURED` of an evaluation (mean and 95% CI) and its per-hour workload Gini."""
    summary = result.summary()
    return {**{k: summary[k] for k in MEASURED}, "gini_trips_per_hour": summary["gini_trips_per_hour"]}


def moving_mean(values: np.ndarray, weights: np.ndarray, k: int) -> np.ndarray:
    """The ``weights``-weighted mean of every ``k`` consecutive ``values`` (a curve's rows, weighted by
    their finished trials)."""
    return np.convolve(values * weights, np.ones(k), "valid") / np.convolve(weights, np.ones(k), "valid")


def training_record(run_dir: Path) -> dict[str, Any]:
    """Wall time, budget and curve of a finished run, and how the end of its curve compares with its
    peak. SB3 runs: mass per finished training trial against timesteps; ES runs
    (``es_state.json`` present): the search mean's mass ratio to Adaptive on the training trials
    of the main scenario, against generations."""
    info = json.loads((run_dir / "config.json").read_text())
    record: dict[str, Any]
    if info.get("recipe") == "mappo":
        from tunnel_marl.training.mappo import read_curve as read_mappo_curve

        rows = [r for r in read_mappo_curve(run_dir / "curve.csv") if r["trials"] > 0]
        x = np.array([r["update"] for r in rows], float)
        m = np.array([r["mass_g_mean"] for r in rows], float)
        w = np.array([r["trials"] for r in rows], float)
        record = {"wall_time_s": info["wall_time_s"], "updates": info["updates"],
                  "curve": {"update": x.tolist(), "mass_g_mean": m.tolist(), "trials": w.tolist()}}
    elif (run_dir / "es_state.json").is_file():
        from tunnel_marl.training.es import read_curve as read_es_curve

        rows = read_es_curve(run_dir / "curve.csv")
        x = np.array([r["generation"] for r in rows], float)
        m = np.array([r["mean_ratio_main"] for r in rows], float)
        w = np.ones_like(m)
        record = {"wall_time_s": info["wall_time_s"], "generations": info["generations"],
                                  "curve": {"generation": x.tolist(), "ratio_main": m.tolist()}}
    else:
        rows = read_curve(run_dir / "curve.csv")
        t = np.array([r["timesteps"] for r in rows], float)
        m = np.array([r["mass_g_mean"] for r in rows], float)
        w = np.array([r["episodes"] for r in rows], float)
        record = {"wall_time_s": info["wall_time_s"], "timesteps": info["num_timesteps"],
                  "curve": {"timesteps": t.tolist(), "mass_g_mean": m.tolist(), "episodes": w.tolist()}}
    if rows:
        k = max(len(rows) // 10, 1)
        smooth = moving_mean(m, w, k)
        record["curve_peak"] = float(smooth.max())
        record["curve_last"] = float(smooth[-1])
    return record


def random_roles(cfg: Config, params: Any, duration: float, base: float) -> dict[str, Any]:
    """The most a shared policy can dig by drawing roles at random: each robot, from its latent alone,
    works (enters always) with probability ``a`` and idles otherwise, independently of the others.

    ``m_k``, the mass when k robots work and the rest idle, is measured (``Lorenz`` with k ones, the better
    of never and always giving up, on the held-out trials); the expected mass for ``a`` is then
    ``sum_k C(N, k) a^k (1 - a)^(N - k) m_k``, maximised over ``a`` in steps of 0.01.
    """
    from math import comb

    from tunnel_marl.policies import Lorenz

    n = cfg.robots
    m_k = [0.0]
    for k in range(1, n + 1):
        probs = [0.0] * (n - k) + [1.0] * k
        m_k.append(max(float(evaluate(Lorenz(probs, p), params, cfg.trials, cfg.eval_seed,
                                      duration=duration, backend=cfg.backend).mass_g.mean())
                       for p in (0.0, 1.0)))
    a = np.linspace(0.0, 1.0, 101)
    expected = sum(comb(n, k) * a**k * (1 - a)**(n - k) * m_k[k] for k in range(n + 1))
    best = int(np.argmax(expected))
    return {"name": "random_roles", "kind": "bound", "mass_k_working_g": m_k, "p_work": float(a[best]),
            "mass_g": {"mean": float(expected[best]), "ci95": None},
            "ratio_to_adaptive": float(expected[best]) / base,
            "what": (f"bound: the best a shared policy gets by drawing roles from a latent (each robot "
                     f"works with probability {a[best]:.2f}, idles otherwise); computed from the measured "
                     f"mass with k robots working, "
                     + ", ".join(f"k={k}: {m:.0f} g" for k, m in enumerate(m_k) if k))}


def measure_all(cfg: Config, chosen: list[Method], paths: dict[str, Path],
                kept: dict[str, dict[str, Any]] | None = None) -> tuple[list[dict[str, Any]],
                                                                      dict[str, Any],
                                                                      dict[str, list[dict[str, Any]]]]:
    """Adaptive, the best fixed unequal workload, the random-roles bound and every method's final model on
    the held-out trials; the rows of the table, the headroom search, and the records of the ``kept``
    seeds (:func:`kept_seeds`) not trained now, each measured again from its model file (its training
    record kept), so that every ratio compares with the Adaptive rule measured here."""
    params = make_params(n_robots=cfg.robots)
    duration = cfg.hours * common.SECONDS_PER_HOUR
    adaptive = evaluate(common.adaptive_policy(), params, cfg.trials, cfg.eval_seed, duration=duration,
                        backend=cfg.backend)
    base = float(adaptive.mass_g.mean())
    rows: list[dict[str, Any]] = [{"name": "adaptive", "what": "the paper's Adaptive rule (reference)",
                                   "kind": "scripted", **measures(adaptive), "ratio_to_adaptive": 1.0}]
    headroom = run_headroom(headroom_config(cfg))
    unequal = best_unequal(headroom).policy
    r = evaluate(unequal, params, cfg.trials, cfg.eval_seed, duration=duration, backend=cfg.backend)
    rows.append({"name": "best_unequal", "what": f"best fixed unequal workload: {unequal!r}",
                 "kind": "scripted",
                 **measures(r), "ratio_to_adaptive": float(r.mass_g.mean()) / base})
    rows.append(random_roles(cfg, params, duration, base))

    def measured(name: str, seed: int, path: Path) -> dict[str, Any]:
        r = evaluate(compiled_form(load_policy(path)), params, cfg.trials, cfg.eval_seed,
                     duration=duration, backend=cfg.backend)
        return {"seed": seed, **measures(r), "ratio_to_adaptive": float(r.mass_g.mean()) / base,
                "model": f"{MODELS}/{name}-s{seed}{path.suffix}"}

    for m in chosen:
        seeds = [{**measured(m.name, seed, path), "training": training_record(path.parent)}
                 for seed, path in paths[m.name].items()]
        head = {"name": m.name, "what": m.what, "kind": "shared" if m.shared else "separate",
                "recipe": m.recipe, "flags": m.flags, "budget": dict([budget(cfg, m)])}
        rows.append(method_row(head, seeds))
    again = {name: [{**record, **measured(name, seed, source / record["model"])}
                    for seed, (record, source) in entry["seeds"].items() if seed not in paths.get(name, {})]
             for name, entry in (kept or {}).items()}
    return rows, headroom, again


def over_seeds(seeds: list[dict[str, Any]]) -> dict[str, Any]:
    """A method's row from its per-seed measures: each measure's mean over the seeds (``ci95``:
    None; ``spread``: the sample standard deviation over the seeds, None for one seed), the mean
    ratio, its spread and range, and the seeds' records."""
    n = len(seeds)

    def cell(values: list[float]) -> dict[str, Any]:
        v = np.asarray(values, float)
        return {"mean": float(v.mean()), "ci95": None, "spread": float(v.std(ddof=1)) if n > 1 else None}

    out: dict[str, Any] = {k: cell([s[k]["mean"] for s in seeds]) for k in MEASURED}
    ratios = [s["ratio_to_adaptive"] for s in seeds]
    out.update(ratio_to_adaptive=float(np.mean(ratios)), ratio=cell(ratios), ratio_min=float(min(ratios)),
               ratio_max=float(max(ratios)), seeds=seeds)
    return out


def kept_seeds(cfg: Config) -> dict[str, dict[str, Any]]:
    """The methods of the ``--keep`` files, each as ``{"row": its description, "seeds": {seed: (record,
    directory of its model file)}}``; a later file's seed replaces an earlier one's. A row of a
    one-seed page becomes one seed (its model ``models/<method>.zip``). A file measured on other trials,
    a seed trained with other flags or another budget than the method's now, or a seed whose model
    file is missing (it is measured again), is a ValueError."""
    kept: dict[str, dict[str, Any]] = {}
    for name in cfg.keep:
        path = Path(name)
        data = json.loads(path.read_text())
        require_env_version(data.get("env_version"), f"--keep {name}: measured", "use another --keep file")
        old = data.get("config", {})
        for key in ("trials", "eval_seed", "hours", "robots"):
            if old.get(key) != getattr(cfg, key):
                raise ValueError(f"--keep {name}: measured with {key}={old.get(key)!r}, "
                                 f"not {getattr(cfg, key)!r}")
        for r in data.get("rows", []):
            if r.get("recipe") is None or r["name"] not in METHODS:
                continue
            m = METHODS[r["name"]]
            if "seeds" not in r:   # a page of one seed per method
                seed = {k: r[k] for k in (*MEASURED, "ratio_to_adaptive", "training") if k in r}
                seed.update(seed=old.get("seed", 0), model=f"{MODELS}/{r['name']}.zip")
                r = {**{k: r[k] for k in ("name", "what", "kind", "recipe", "flags")},
                     "budget": {"timesteps": old.get("timesteps")}, "seeds": [seed]}
            if r["flags"] != common.jsonable(m.flags) or r["budget"] != dict([budget(cfg, m)]):
                raise ValueError(f"--keep {name}: {m.name} was trained with flags {r['flags']} and budget "
                                 f"{r['budget']}, not {m.flags} and {dict([budget(cfg, m)])}")
            entry = kept.setdefault(m.name, {"row": {k: r[k] for k in HEAD}, "seeds": {}})
            for s in r["seeds"]:
                if not (path.parent / s["model"]).is_file():
                    raise ValueError(f"--keep {name}: the model file {s['model']} of {m.name} seed "
                                     f"{s['seed']} is missing beside it (kept seeds are measured again)")
                entry["seeds"][int(s["seed"])] = (s, path.parent)
    return kept


def method_row(head: dict[str, Any], seeds: list[dict[str, Any]]) -> dict[str, Any]:
    """A method's row: its description ``head`` and its seeds' records, in seed order (one seed: each
    measure with its 95% CI over trials)."""
    seeds = sorted(seeds, key=lambda s: s["seed"])
    row = {**head, **over_seeds(seeds)}
    if len(seeds) == 1:
        for k in MEASURED:
            row[k] = seeds[0][k]
    return row


def main(cfg: Config) -> dict[str, Any]:
    """Train what is missing, measure every method; write methods.json, methods.md, curves.png."""
    check(cfg)
    started = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    chosen = [METHODS[m] for m in cfg.methods]
    kept = kept_seeds(cfg)
    if cfg.measure_only:
        absent = [f"{m.name} seed {seed}" for m in chosen for seed in cfg.seeds
                  if seed not in kept.get(m.name, {}).get("seeds", {})]
        if absent:
            raise ValueError(f"--measure-only trains nothing, and the --keep files lack {', '.join(absent)}")
        chosen = []
    paths = {m.name: {seed: train_method(cfg, m, seed) for seed in cfg.seeds} for m in chosen}
    import torch  # noqa: F401 - loaded now, so that the evaluations below run it on one thread

    with torch_single_thread():
        rows, headroom, again = measure_all(cfg, chosen, paths, kept)
    (out / MODELS).mkdir(exist_ok=True)
    for m in chosen:   # each final model beside the table, for `tunnel-marl benchmark --model`
        for seed, path in paths[m.name].items():
            with atomic_path(out / MODELS / f"{m.name}-s{seed}{path.suffix}") as tmp:
                shutil.copyfile(path, tmp)
    by_name = {r["name"]: r for r in rows[3:]}
    for name, entry in kept.items():   # the kept seeds of every method, beside the ones trained now
        now = by_name.get(name)
        seeds = list(now["seeds"]) if now else []
        for record in again[name]:   # measured again; its model file copied beside this page
            given = entry["seeds"][record["seed"]][1] / entry["seeds"][record["seed"]][0]["model"]
            if given.resolve() != (out / record["model"]).resolve():
                with atomic_path(out / record["model"]) as tmp:
                    shutil.copyfile(given, tmp)
            seeds.append(record)
        head = {k: now[k] for k in HEAD} if now else entry["row"]
        by_name[name] = method_row(head, seeds)
    order = list(METHODS)
    rows = rows[:3] + sorted(by_name.values(), key=lambda r: order.index(r["name"]))
    config = common.config_dict(cfg)
    config.update(runs=shown_path(config["runs"]), keep=[shown_path(k) for k in cfg.keep])
    data = common.jsonable({"script": "methods", **provenance(), "config": config, "rows": rows,
                            "headroom": headroom, "wall_time_s": time.perf_counter() - started})
    data["table"] = render(data)
    common.write_text_atomic(out / TABLE, data["table"])
    plot(data, out / FIGURE)
    common.write_json_atomic(out / DATA, data)
    print(data["table"])
    return data


def _ci(cell: dict[str, Any] | None, digits: int) -> str:
    if cell is None:
        return ""
    if cell.get("ci95") is not None:
        return f"{cell['mean']:.{digits}f} ± {cell['ci95']:.{digits}f}"
    if cell.get("spread") is not None:
        return f"{cell['mean']:.{digits}f} ± {cell['spread']:.{digits}f}"
    return f"{cell['mean']:.{digits}f}"


def _drift(training: dict[str, Any]) -> float | None:
    """The end of a training curve over its peak (runs of one seed recorded them in grams)."""
    peak = training.get("curve_peak", training.get("curve_peak_g"))
    last = training.get("curve_last", training.get("curve_last_g"))
    return None if not peak or last is None else last / peak


def _budget(r: dict[str, Any]) -> str:
    b = r.get("budget") or {}
    return ", ".join(f"{v:,} {k}" for k, v in b.items() if v is not None)


def _methods_flag(cfg: dict[str, Any]) -> str:
    """`` --methods A B`` when the page's run chose some of :data:`METHODS`, ``""`` for all of them."""
    chosen = list(cfg.get("methods", METHODS))
    return "" if chosen == list(METHODS) else " --methods " + " ".join(chosen)


def render(data: dict[str, Any]) -> str:
    """``methods.md`` from ``methods.json``'s content (nothing else)."""
    cfg = data["config"]
    lines = [
        "# Methods for breaking the robots' symmetry",
        "",
        *([provenance_line(data), ""] if provenance_line(data) else []),
        "Every method is trained with its budget, once per training seed, and measured by its final models "
        f"(no checkpoint selection) on {cfg['trials']} held-out trials of {cfg['hours']:g} h "
        f"(seed {cfg['eval_seed']}), {cfg['robots']} robots, growing tunnel, paired with the Adaptive rule "
        "(common random numbers). A method's row is the mean over its seeds ± the standard deviation over "
        "the seeds (a method of one seed: ± the 95% CI over trials); `ratio per seed` lists each final "
        "model's ratio. `best_unequal` is the best fixed unequal workload of a grid searched on another "
        "seed: the headroom that robots telling themselves apart could reach.",
        "",
        "| method | kind | seeds | mass at end (g) | ratio to Adaptive | ratio per seed | Gini of trips "
        "| rests per robot | give-ups per trial | budget | training wall time (min) | curve: last / peak |",
        "|---|---|---:|---:|---:|---|---:|---:|---:|---|---:|---:|",
    ]
    for r in data["rows"]:
        seeds = r.get("seeds") or []
        walls = [s["training"]["wall_time_s"] / 60 for s in seeds if s.get("training")]
        drifts = [_drift(s["training"]) for s in seeds if s.get("training") and _drift(s["training"])]
        ratio = (f"{r['ratio']['mean']:.3f} ± {r['ratio']['spread']:.3f}" if r.get("ratio", {}).get("spread")
                 is not None else f"{r['ratio_to_adaptive']:.3f}")
        per_seed = ", ".join(f"{s['ratio_to_adaptive']:.3f}" for s in seeds)
        wall = f"{np.mean(walls):.1f}" if walls else ""
        drift = f"{np.mean(drifts):.3f}" if drifts else ""
        lines.append(f"| `{r['name']}` | {r['kind']} | {len(seeds) or ''} | {_ci(r['mass_g'], 0)} | "
                     f"{ratio} | "
                     f"{per_seed} | {_ci(r.get('gini_trips'), 3)} | {_ci(r.get('rests_per_robot'), 1)} | "
                     f"{_ci(r.get('give_ups_per_trial'), 0)} | {_budget(r)} | {wall} | {drift} |")
    lines += ["", "What each row is:", ""]
    lines += [f"* `{r['name']}`: {r['what']}" + (f" (recipe `{r['recipe']}`, flags `{r['flags']}`)"
                                                  if r.get("recipe") else "") for r in data["rows"]]
    lines += ["", f"Each method's final model of seed k is `{MODELS}/<method>-s<k>.zip` (SB3) or `.json` "
              "(a compiled network) beside this page (`tunnel-marl benchmark --model ...` runs it in every "
              "setting).", "",
              "Curve: the training curve's moving mean (a tenth of its rows) at the end, over its peak "
              "(SB3: mass per training trial; ES: the search mean's ratio to Adaptive on the training "
              "trials); 1 means no drift down from the best point of training.", "",
              f"![training curves]({FIGURE})", "",
              ("Command: `python experiments/methods.py --measure-only "
               + " ".join(f"--keep {k}" for k in cfg["keep"]) + f" --out {cfg['out']}`: this page trained "
               "no method and measured again every seed of the kept pages (`--keep`); "
               "`python experiments/methods.py --runs DIR --out DIR` trains what a runs directory lacks, "
               "then measures every method"
               if cfg.get("measure_only") else
               f"Command: `python experiments/methods.py{_methods_flag(cfg)}"
               + "".join(f" --keep {k}" for k in cfg.get("keep") or ())
               + f" --runs {cfg['runs']} --out "
               f"{cfg['out']}` (trains what the runs directory lacks, then measures every method of the "
               "page)"
               + (". This page measured " + ", ".join(f"`{m}`" for m in cfg["methods"]) + " (seeds "
                 + ", ".join(str(x) for x in cfg["seeds"]) + ") and kept the other seeds from "
                 + ", ".join(f"`{k}`" for k in cfg["keep"]) + " (`--keep`; measured again)"
                 if cfg.get("keep") else "")),
              ""]
    return "\n".join(lines)


def plot(data: dict[str, Any], path: Path) -> None:
    """Every method's training curves: the SB3 methods' mass per finished training trial (moving mean)
    against timesteps, with Adaptive's level; the ES methods' ratio of the search mean against generations."""
    plt = common.pyplot()
    fig, (ax, ax3, ax2) = plt.subplots(1, 3, figsize=(15.0, 4.2))
    colour = {}   # a method's seeds in one colour, a colour per method of each panel
    for unit in ("timesteps", "updates", "generations"):
        names = [r["name"] for r in data["rows"] if r.get("budget", {}).get(unit)]
        colour.update({name: f"C{i % 10}" for i, name in enumerate(names)})
    for r in data["rows"]:
        if r["kind"] == "scripted":
            ax.axhline(r["mass_g"]["mean"], ls="--" if r["name"] == "adaptive" else ":", color="grey",
                       lw=1, label=f"{r['name']} (held-out)")
            continue
        for j, s in enumerate(r.get("seeds") or []):
            c = (s.get("training") or {}).get("curve") or {}
            label = r["name"] if j == 0 else None
            if "generation" in c and c["generation"]:
                ax2.plot(c["generation"], c["ratio_main"], lw=1.0, label=label, color=colour.get(r["name"]),
                         alpha=0.8)
            elif "update" in c and c["update"]:
                ax3.plot(c["update"], c["mass_g_mean"], lw=1.0, label=label, color=colour.get(r["name"]),
                         alpha=0.8)
            elif c.get("mass_g_mean"):
                m, w = np.asarray(c["mass_g_mean"]), np.asarray(c["episodes"])
                k = max(m.size // 20, 1)
                ax.plot(np.asarray(c["timesteps"])[k - 1:], moving_mean(m, w, k), lw=1.1, label=label,
                        color=colour.get(r["name"]), alpha=0.85)
    ax.set_xlabel("timesteps")
    ax.set_ylabel("excavated mass per training trial (g)")
    ax.set_title("SB3 methods, every seed (moving mean over finished trials)", fontsize=10)
    adaptive = next((r["mass_g"]["mean"] for r in data["rows"] if r["name"] == "adaptive"), None)
    if adaptive is not None:
        ax3.axhline(adaptive, ls="--", color="grey", lw=1, label="adaptive (held-out)")
    ax3.set_xlabel("update")
    ax3.set_ylabel("mass per finished training trial (g)")
    ax3.set_title("MAPPO methods, every seed", fontsize=10)
    ax2.axhline(1.0, color="grey", ls="--", lw=1)
    ax2.set_xlabel("generation")
    ax2.set_ylabel("search mean / Adaptive (training trials, 3 robots)")
    ax2.set_title("ES methods, every seed", fontsize=10)
    for a in (ax, ax3, ax2):
        a.grid(alpha=0.3)
        a.legend(fontsize=7, ncol=2)
    common.save_plot(fig, path)


if __name__ == "__main__":
    common.run_main(main, common.parse_config(Config, __doc__))
