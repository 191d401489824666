"""Scaling of the evaluation path on Ray: 1 worker against 2 (and more), side by side in one run.

Contract
--------
:func:`run_ray_bench` connects to Ray (:func:`tunnel_marl.evaluation.ray_backend.connect`: a local
Ray of this machine's CPUs, or the cluster at ``address``) and times
:func:`tunnel_marl.evaluation.evaluate.evaluate` on two workloads (:data:`WORKLOADS`): the Adaptive
rule in compiled code, and the shipped learned policy (MaskablePPO, the Python loop with
torch inference; skipped with a note when the ``train`` extra or the file is missing).
For each workload, in one run:

* ``backend="local"``: no Ray, on 1 and on 2 numba threads (the speed one machine gives);
* ``backend="ray"`` with w workers for w = 1, 2, 4, ... up to the cluster's CPUs: the
  trials split into exactly w chunks (``batch_size = ceil(K / w)``), each a task of one
  CPU and one thread, so at most w workers are busy.

The learned policy's torch runs on one thread in every run (Ray's workers get
``OMP_NUM_THREADS=1`` from Ray; the local runs set ``torch.set_num_threads(1)``, as the
benchmark does: for a network this small it is also the fastest). Before a workload's timed runs, one untimed
run on the largest w starts the workers and loads the kernels, so no timed run pays for
either. Every run has the same seed, and the
timed runs' results are checked to be equal (``ValueError`` otherwise). Records: workload,
backend, workers (threads for local), trials, hours, ``wall_s``, ``trials_per_s`` and
``speedup`` (trials/s over the 1-worker Ray run of the workload; local runs too), and the
machine's load average before and after the workload (``load``) and its CPUs (``cpus``): the
CPUs other processes take are not the run's, and :func:`format_table` says so when the load
before a workload exceeds :data:`BUSY_LOAD`. :func:`plot_scaling` draws trials/s against workers.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["WORKLOADS", "QUICK_WORKLOADS", "format_table", "plot_scaling", "run_ray_bench"]

WORKLOADS: dict[str, tuple[int, float]] = {"adaptive": (2000, 3.0), "learned": (96, 1.0)}
"""Workload -> (trials, hours per trial): a few seconds per run on one core."""
QUICK_WORKLOADS: dict[str, tuple[int, float]] = {"adaptive": (8, 0.25), "learned": (2, 0.05)}
BUSY_LOAD = 1.0
"""A load average above this before a workload means other processes held CPUs the workers needed."""


def _policy(workload: str) -> Any:
    """The policy of a workload, or None when it cannot be loaded here."""
    if workload == "adaptive":
        return "adaptive"
    from ..policies.catalog import SHIPPED_POLICY, train_extra_installed
    from ..policies.load import load_policy

    if not (SHIPPED_POLICY.is_file() and (SHIPPED_POLICY.suffix == ".json" or train_extra_installed())):
        return None
    return load_policy(SHIPPED_POLICY)


def _timed(policy: Any, trials: int, hours: float, **kw: Any) -> tuple[float, Any]:
    from ..evaluation.benchmark import torch_single_thread
    from ..evaluation.evaluate import evaluate
    from ..model.params import TunnelParams

    with torch_single_thread():
        start = time.perf_counter()
        result = evaluate(policy, TunnelParams(), trials, seed=0, duration=hours * 3600.0, **kw)
        return time.perf_counter() - start, result



def worker_counts(cpus: int) -> list[int]:
    """1, 2, 4, ... up to ``cpus`` (and ``cpus`` itself)."""
    counts = [1]
    while counts[-1] * 2 <= cpus:
        counts.append(counts[-1] * 2)
    if counts[-1] != cpus:
        counts.append(cpus)
    return counts


def run_ray_bench(address: str | None = None, quick: bool = False,
                  progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """The records of the module docstring, measured now."""
    import numba

    from ..evaluation.ray_backend import cluster_cpus, connect

    connect(address)
    counts = worker_counts(cluster_cpus())
    local_threads = [t for t in (1, 2) if t <= int(numba.config.NUMBA_NUM_THREADS)]
    records: list[dict[str, Any]] = []
    for workload, (trials, hours) in (QUICK_WORKLOADS if quick else WORKLOADS).items():
        policy = _policy(workload)
        if policy is None:
            records.append({"workload": workload, "missing": True,
                            "note": "needs the train extra and the shipped policy"})
            continue
        if progress:
            progress(f"{workload}: {trials} trials x {hours:g} h")
        load_before = os.getloadavg()[0]
        _timed(policy, trials, hours, backend="ray", batch_size=math.ceil(trials / counts[-1]))   # warm-up
        _timed(policy, min(trials, 4), hours, backend="local", threads=local_threads[-1])
        runs: list[tuple[str, int, float, Any]] = []
        for t in local_threads:
            runs.append(("local", t, *_timed(policy, trials, hours, backend="local", threads=t)))
        for w in counts:   # w chunks: at most w workers busy
            chunk = math.ceil(trials / w)
            wall, result = _timed(policy, trials, hours, backend="ray", batch_size=chunk, threads=1)
            runs.append(("ray", w, wall, result))
        first = runs[0][3]
        for _, _, _, result in runs[1:]:
            if not np.array_equal(result.mass, first.mass) or not np.array_equal(result.trips, first.trips):
                raise ValueError(f"{workload}: a run's results differ from the others (same seed)")
        base = next(trials / wall for backend, w, wall, _ in runs if backend == "ray" and w == 1)
        load = [round(load_before, 2), round(os.getloadavg()[0], 2)]
        for backend, w, wall, _ in runs:
            records.append({"workload": workload, "backend": backend, "workers": w, "trials": trials,
                            "hours": hours, "wall_s": wall, "trials_per_s": trials / wall,
                            "speedup": trials / wall / base, "load": load, "cpus": os.cpu_count()})
    return records


def format_table(records: list[dict[str, Any]]) -> str:
    """A plain-text table of the records, then each workload's 2-worker / 1-worker ratio on Ray."""
    head = ("workload", "backend", "workers", "trials", "hours", "wall s", "trials/s", "vs 1 Ray worker")
    rows = [head]
    for r in records:
        if not r.get("missing"):
            unit = " thr" if r["backend"] == "local" else ""
            rows.append((r["workload"], r["backend"], f"{r['workers']}{unit}", str(r["trials"]),
                         f"{r['hours']:g}", f"{r['wall_s']:.2f}", f"{r['trials_per_s']:,.1f}",
                         f"{r['speedup']:.2f}x"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = ["  ".join(c.rjust(w) if i >= 2 else c.ljust(w)
                       for i, (c, w) in enumerate(zip(row, widths, strict=True))) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    busy = False
    for r in records:
        if r.get("missing"):
            lines.append(f"{r['workload']}: not measured, {r['note']}")
        elif r["backend"] == "ray" and r["workers"] == 2:
            lines.append(f"{r['workload']}: 2 Ray workers run {r['speedup']:.2f}x the trials/s of 1 "
                         f"(load average {r['load'][0]:g} before, {r['load'][1]:g} after, "
                         f"on {r.get('cpus', os.cpu_count())} CPUs)")
            busy = busy or r["load"][0] > BUSY_LOAD
    if busy:
        lines.append(f"note: other processes held the CPUs (load average above {BUSY_LOAD:g} before a "
                     "workload): a second worker can add only the CPU time they leave, so these ratios "
                     "understate the scaling of an idle machine")
    return "\n".join(lines)


def plot_scaling(records: list[dict[str, Any]], path: Path) -> None:
    """Trials/s against workers (Ray) and threads (local), one panel per workload, saved to ``path``."""
    from ..evaluation.plotting import pyplot, save_plot

    plt = pyplot()
    measured = [r for r in records if not r.get("missing")]
    workloads = list(dict.fromkeys(r["workload"] for r in measured))
    panels = max(1, len(workloads))
    fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 3.4), squeeze=False)
    styles = (("ray", "o-", "Ray tasks (workers)"), ("local", "s--", "local (threads)"))
    for ax, workload in zip(axes[0], workloads, strict=False):
        for backend, marker, label in styles:
            rs = [r for r in measured if r["workload"] == workload and r["backend"] == backend]
            ax.plot([r["workers"] for r in rs], [r["trials_per_s"] for r in rs], marker, label=label)
        r0 = next(r for r in measured if r["workload"] == workload)
        ax.set_title(f"{workload}: {r0['trials']} trials x {r0['hours']:g} h\n(load average "
                     f"{r0['load'][0]:g}-{r0['load'][1]:g} on {r0.get('cpus', '?')} CPUs)", fontsize=10)
        ax.set_xlabel("workers / threads")
        ax.set_ylabel("trials per second")
        ax.set_ylim(bottom=0)
        ax.set_xticks(sorted({r["workers"] for r in measured}))
        ax.legend(fontsize=8)
    save_plot(fig, path)
