"""Ray backend of :func:`tunnel_marl.evaluation.evaluate.evaluate`: chunks of trials as Ray tasks.

Contract
--------
* ``ray`` is imported inside functions only: ``import tunnel_marl`` (and this module)
  never needs the ``ray`` extra. Without it, :func:`connect` raises a one-line
  ``ValueError`` naming the extra.
* Where the tasks run (:func:`connect`): ``address`` None or ``""`` starts a local Ray
  on this machine (or uses the Ray this process is already connected to);
  ``"auto"`` joins the cluster this machine belongs to (``ray start`` was run here);
  ``"HOST:PORT"`` joins the cluster whose head listens there (``ray start --head``
  prints it) and ``"ray://HOST:PORT"`` connects through Ray Client. Before Ray is asked,
  a TCP connection to HOST:PORT must open within :data:`CONNECT_TIMEOUT_S`, so an
  unreachable address is a one-line ``ValueError`` at once, not a hang. A process
  connects once; a later call with another address is an error.
* :func:`use` sets the backend of every ``evaluate(..., backend=None)`` inside a
  ``with`` block (the command line's ``--ray [ADDRESS]`` wraps a whole command in it,
  so every figure script of ``reproduce`` runs its trials on Ray without knowing it).
* Results (:func:`run_chunks`): each chunk is the trial indices ``trials`` of one seed,
  run by the same :func:`tunnel_marl.evaluation.evaluate._run_chunk` as a local run, and trial k
  of a seed is the same run wherever it runs (per-trial random streams,
  :mod:`tunnel_marl.model.stream`). The chunks come back in order and are assembled by the
  local code, so a Ray run equals the local run bit for bit, whatever the chunk size.
* Failures: a task whose worker process dies (killed, out of memory, node lost) is
  re-run from its trial indices, up to :data:`MAX_RETRIES` times (Ray's ``max_retries``);
  its result is the one it would have had, and each chunk is gathered once, so no trial
  is lost or counted twice. An exception raised by the simulation itself is not retried
  (it would fail again) and is raised by :func:`run_chunks` as raised in the task.
* Resources: each task asks for ``threads`` CPUs (default 1) and runs its kernels on
  that many numba threads; chunks default to about :data:`CHUNKS_PER_CPU` per CPU of
  the cluster (:func:`chunk_size`). Every node needs this package installed, in the same
  version, with the ``ray`` extra.
"""

from __future__ import annotations

import contextlib
import math
import socket
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import numpy as np

__all__ = ["BACKENDS", "CHUNKS_PER_CPU", "CONNECT_TIMEOUT_S", "MAX_RETRIES", "active_backend",
           "check_address", "check_ready", "chunk_size", "cluster_cpus", "connect", "run_chunks", "use"]

BACKENDS: tuple[str, ...] = ("local", "ray")
"""Values of ``evaluate(..., backend=)``."""
CONNECT_TIMEOUT_S = 5.0
"""Seconds a TCP connection to a cluster address may take before it counts as unreachable."""
MAX_RETRIES = 3
"""Re-runs of a chunk whose worker died (Ray's task ``max_retries``)."""
CHUNKS_PER_CPU = 2
"""Default chunks per CPU of the cluster: enough to even out unequal chunks, few enough
that a learned policy still sees large batches."""

_USE: list[str | None] = []
"""Addresses of the :func:`use` blocks entered, innermost last."""
_CONNECTED: list[str | None] = []
"""The address this process connected to (one entry once :func:`connect` has run)."""


def active_backend(backend: str | None) -> str:
    """``backend`` validated, or the one a :func:`use` block sets ("local" outside any)."""
    if backend is None:
        return "ray" if _USE else "local"
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    return backend


@contextlib.contextmanager
def use(address: str | None = None) -> Iterator[None]:
    """Inside the block, ``evaluate(..., backend=None)`` runs on Ray at ``address`` (see :func:`connect`).

    The address is checked on entry (:func:`check_address`, so an unreachable one fails
    before any work); Ray itself starts or is joined at the first evaluation."""
    _USE.append(check_ready(address))
    try:
        yield
    finally:
        _USE.pop()


def check_ready(address: str | None = None) -> str | None:
    """``address`` checked (:func:`check_address`) with the ``ray`` extra installed; starts nothing."""
    _ray()
    return check_address(address)


def check_address(address: str | None) -> str | None:
    """``address`` normalised (None for a local Ray); ValueError unless it can be reached.

    ``HOST:PORT`` and ``ray://HOST:PORT`` must accept a TCP connection within
    :data:`CONNECT_TIMEOUT_S`; ``auto`` and ``local`` are passed to Ray as they are.
    """
    if address is None or not str(address).strip():
        return None
    address = str(address).strip()
    if address in ("auto", "local"):
        return address
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        host, port = None, None
    if not host or port is None or parts.scheme not in ("tcp", "ray") or parts.path not in ("", "/"):
        raise ValueError(f"Ray address must be HOST:PORT, ray://HOST:PORT or auto, got {address!r}")
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ValueError(f"cannot reach a Ray cluster at {address} ({reason}): start one with "
                         "`ray start --head` there, or leave out the address for a local Ray") from None
    return address


def _ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ValueError(f"running on Ray needs the ray extra ({exc.name} is missing): "
                         "pip install -e '.[ray]'") from None
    return ray


def connect(address: str | None = None) -> Any:
    """The ``ray`` module, connected to the cluster at ``address`` (module docstring); idempotent.

    ``None`` inside a :func:`use` block means the block's address."""
    ray = _ray()
    address = check_address(_USE[-1] if address is None and _USE else address)
    if ray.is_initialized():
        if _CONNECTED and address is not None and _CONNECTED[0] != address:
            raise ValueError(f"this process is already connected to Ray at {_CONNECTED[0] or 'a local Ray'}; "
                             f"it cannot also join {address}")
        return ray
    quiet: dict[str, Any] = {"log_to_driver": False, "logging_level": "WARNING"}
    if not (address or "").startswith("ray://"):   # Ray Client takes fewer options
        quiet["include_dashboard"] = False
    try:
        ray.init(address=address, **quiet)
    except (ConnectionError, RuntimeError, TimeoutError) as exc:
        raise ValueError(" ".join(f"cannot connect to Ray at {address or 'a local Ray'}: {exc}".split())[:400]
                         ) from None
    _CONNECTED[:] = [address]
    return ray


def cluster_cpus() -> int:
    """CPUs of the connected cluster (at least 1)."""
    return max(1, int(connect().cluster_resources().get("CPU", 1)))


def chunk_size(num_trials: int, batch_size: int | None) -> int:
    """Trials per task: ``batch_size`` when given, else about :data:`CHUNKS_PER_CPU` chunks per CPU."""
    if batch_size is not None:
        return min(int(batch_size), int(num_trials))
    return max(1, math.ceil(num_trials / (CHUNKS_PER_CPU * cluster_cpus())))


def _chunk_task(policy: Any, params: Any, seed: int, trials: np.ndarray, threads: int, args: dict[str, Any]
                ) -> dict[str, Any]:
    """One chunk in a Ray worker: :func:`~tunnel_marl.evaluation.evaluate._run_chunk` on ``threads``."""
    from ..model import core
    from .evaluate import _run_chunk

    with core.threads(min(threads, _max_threads())):
        return _run_chunk(policy, params, seed, trials, **args)


def _max_threads() -> int:
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


def run_chunks(policy: Any, params: Any, seed: int, chunks: list[np.ndarray], threads: int | None,
               args: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """The results of ``_run_chunk(policy, params, seed, trials, **args)`` for each ``trials`` of
    ``chunks``, in order, computed as Ray tasks of ``threads`` CPUs (default 1) each."""
    ray = connect()
    cpus = 1 if threads is None else int(threads)
    task = ray.remote(_chunk_task).options(num_cpus=cpus, max_retries=MAX_RETRIES, retry_exceptions=False)
    policy_ref, params_ref = ray.put(policy), ray.put(params)
    refs = [task.remote(policy_ref, params_ref, int(seed), trials, cpus, args) for trials in chunks]
    gathered = 0
    try:
        for ref in refs:
            try:
                yield ray.get(ref)
            except ray.exceptions.RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                raise (cause if isinstance(cause, Exception) else exc) from None
            gathered += 1
    finally:
        for ref in refs[gathered:]:   # stopped early (an error, Ctrl-C): drop the rest
            with contextlib.suppress(Exception):
                ray.cancel(ref)
