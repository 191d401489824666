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
  the address is checked (:func:`check_address`): a TCP connection to HOST:PORT must open
  within :data:`CONNECT_TIMEOUT_S`, and the peer must then answer one Ray call within
  :data:`PROBE_TIMEOUT_S` (the head's GCS its cluster id; a Ray Client server its ping),
  so an address that is unreachable, or where something other than Ray listens, is a
  one-line ``ValueError`` within :data:`CHECK_BOUND_S` and nothing of Ray is printed, not
  a hang (Ray itself retries such an address for minutes, logging each try). A process
  connects once; a later call with another address is an error.
* Choosing Ray is the caller's: ``evaluate(..., backend=RayBackend(address))`` (or
  ``backend="ray"``, a :class:`RayBackend` without an address) runs that call's trials on Ray;
  nothing else does. The command line's ``--ray [ADDRESS]`` builds one with
  :meth:`RayBackend.at` (which checks the address before any work) and passes it to every
  evaluation of the command: ``simulate``'s, ``benchmark``'s
  (:class:`~tunnel_marl.evaluation.benchmark_config.BenchmarkConfig` ``backend``) and those of
  the figure scripts ``reproduce`` runs (their configs' ``backend``).
* Results (:func:`run_chunks`): each chunk is the trial indices ``trials`` of one seed,
  run by the same :func:`tunnel_marl.evaluation.trials.run_chunk` as a local run, and trial k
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
import os
import socket
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from ..model import core
from ..util.formatting import one_line
from .trials import run_chunk

__all__ = ["BACKENDS", "CHECK_BOUND_S", "CHUNKS_PER_CPU", "CONNECT_TIMEOUT_S", "MAX_RETRIES",
           "PROBE_TIMEOUT_S", "RayBackend", "check_address", "check_ready", "chunk_size", "cluster_cpus",
           "connect", "resolve", "run_chunks"]

BACKENDS: tuple[str, ...] = ("local", "ray")
"""The names ``evaluate(..., backend=)`` takes besides a :class:`RayBackend` (:func:`resolve`)."""
CONNECT_TIMEOUT_S = 5.0
"""Seconds a TCP connection to a cluster address may take before it counts as unreachable."""
PROBE_TIMEOUT_S = 10.0
"""Seconds the peer at a cluster address has to answer a Ray call (:func:`check_address`) before it
counts as no Ray cluster (a Ray head answers in milliseconds)."""
CHECK_BOUND_S = CONNECT_TIMEOUT_S + PROBE_TIMEOUT_S
"""Seconds :func:`check_address` takes at most for an address that is not a reachable Ray cluster."""
MAX_RETRIES = 3
"""Re-runs of a chunk whose worker died (Ray's task ``max_retries``)."""
CHUNKS_PER_CPU = 2
"""Default chunks per CPU of the cluster: enough to even out unequal chunks, few enough
that a learned policy still sees large batches."""

_CONNECTED: list[str | None] = []
"""The address this process connected to (one entry once :func:`connect` has run)."""


@dataclass(frozen=True)
class RayBackend:
    """Where ``evaluate(..., backend=)`` runs its chunks of trials: as Ray tasks on the cluster at
    ``address`` (:func:`connect`; None: a local Ray, or the Ray this process is connected to).

    Making one checks nothing but the address's type (it may be sent to another process); use
    :meth:`at` to check that a Ray cluster answers there before any work."""

    address: str | None = None
    """``HOST:PORT``, ``ray://HOST:PORT``, ``auto``, or None (``""`` is None)."""

    def __post_init__(self) -> None:
        if self.address is not None and not isinstance(self.address, str):
            raise ValueError(f"a Ray address must be a str or None, got {self.address!r:.100}")
        if self.address is not None and not self.address.strip():
            object.__setattr__(self, "address", None)

    @classmethod
    def at(cls, address: str | None = None) -> RayBackend:
        """A backend at ``address``, checked now (:func:`check_ready`: the ``ray`` extra is installed
        and a Ray cluster answers there), so that a wrong address fails before any work."""
        return cls(check_ready(address))


def resolve(backend: Any) -> RayBackend | None:
    """``backend`` of ``evaluate`` as where it runs: None (this process) for None and ``"local"``, a
    :class:`RayBackend` for ``"ray"`` (no address) and for a RayBackend; a one-line ValueError otherwise."""
    if backend is None or isinstance(backend, RayBackend):
        return backend
    if isinstance(backend, str) and backend in BACKENDS:
        return None if backend == "local" else RayBackend()
    raise ValueError(f"backend must be {' or '.join(BACKENDS)} or a RayBackend, got {backend!r:.100}")


def check_ready(address: str | None = None) -> str | None:
    """``address`` checked (:func:`check_address`) with the ``ray`` extra installed; starts nothing."""
    _ray()
    return check_address(address)


def check_address(address: str | None) -> str | None:
    """``address`` normalised (None for a local Ray); ValueError unless a Ray cluster answers there.

    ``HOST:PORT`` and ``ray://HOST:PORT`` must accept a TCP connection within
    :data:`CONNECT_TIMEOUT_S`, then answer a Ray call within :data:`PROBE_TIMEOUT_S`
    (:func:`_probe`); ``auto`` and ``local`` are passed to Ray as they are.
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
        raise ValueError(f"cannot reach a Ray cluster at {address} ({reason}): {_START_ONE}") from None
    why = _probe(f"[{host}]:{port}" if ":" in host else f"{host}:{port}", client=parts.scheme == "ray")
    if why is not None:
        message = f"cannot reach a Ray cluster at {address}: {why}; {_START_ONE}"
        raise ValueError(one_line(message))
    return address


_START_ONE = "start one with `ray start --head` there, or leave out the address for a local Ray"


def _probe(target: str, client: bool) -> str | None:
    """None when the peer at ``target`` (host:port) answers as Ray: a Ray head's GCS returns its cluster
    id (the first call of every Ray driver), a Ray Client server (``client``) its ping; else why not.

    One gRPC call with a deadline of :data:`PROBE_TIMEOUT_S`, on a channel made as Ray makes its own
    (TLS and token authentication from Ray's settings); gRPC's own log lines are silenced meanwhile."""
    _ray()   # the ray extra, or its one-line error
    import grpc
    from ray._private.grpc_utils import init_grpc_channel
    from ray.core.generated import gcs_service_pb2, ray_client_pb2

    if client:
        what = "a Ray Client server"
        method, request = "/ray.rpc.RayletDriver/ClusterInfo", ray_client_pb2.ClusterInfoRequest(
            type=ray_client_pb2.ClusterInfoType.PING)
        reply_type: Any = ray_client_pb2.ClusterInfoResponse
    else:
        what = "a Ray head (its GCS)"
        method, request = "/ray.rpc.NodeInfoGcsService/GetClusterId", gcs_service_pb2.GetClusterIdRequest()
        reply_type = gcs_service_pb2.GetClusterIdReply
    with _quiet_stderr():
        channel = init_grpc_channel(target)
        try:
            call = channel.unary_unary(method, request_serializer=type(request).SerializeToString,
                                       response_deserializer=reply_type.FromString)
            reply = call(request, timeout=PROBE_TIMEOUT_S)
        except grpc.RpcError as exc:
            code = exc.code()
            if code == grpc.StatusCode.DEADLINE_EXCEEDED:
                return f"the port is open, but nothing answered as {what} within {PROBE_TIMEOUT_S:g} s"
            return f"the peer did not answer as {what} ({getattr(code, 'name', code)}: {exc.details()})"
        finally:
            channel.close()
    if not client and (reply.status.code != 0 or not reply.cluster_id):
        return f"the GCS there has no cluster id yet ({reply.status.message or reply.status.code})"
    return None


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """File descriptor 2 on /dev/null inside the block (what gRPC's C core logs goes there)."""
    try:
        saved = os.dup(2)
    except OSError:   # no stderr to silence
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ValueError(f"running on Ray needs the ray extra ({exc.name} is missing): "
                         "pip install -e '.[ray]'") from None
    return ray


def connect(address: str | None = None) -> Any:
    """The ``ray`` module, connected to the cluster at ``address`` (module docstring); idempotent."""
    ray = _ray()
    address = check_address(address)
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
        raise ValueError(one_line(f"cannot connect to Ray at {address or 'a local Ray'}: {exc}")) from None
    _CONNECTED[:] = [address]
    return ray


def cluster_cpus(address: str | None = None) -> int:
    """CPUs of the cluster at ``address`` (:func:`connect`; at least 1)."""
    return max(1, int(connect(address).cluster_resources().get("CPU", 1)))


def chunk_size(num_trials: int, batch_size: int | None, address: str | None = None) -> int:
    """Trials per task: ``batch_size`` when given, else about :data:`CHUNKS_PER_CPU` chunks per CPU of
    the cluster at ``address``."""
    if batch_size is not None:
        return min(int(batch_size), int(num_trials))
    return max(1, math.ceil(num_trials / (CHUNKS_PER_CPU * cluster_cpus(address))))


def _chunk_task(policy: Any, params: Any, seed: int, trials: np.ndarray, threads: int, args: dict[str, Any]
                ) -> dict[str, Any]:
    """One chunk in a Ray worker: :func:`~tunnel_marl.evaluation.trials.run_chunk` on ``threads``."""
    with core.threads(min(threads, _max_threads())):
        return run_chunk(policy, params, seed, trials, **args)


def _max_threads() -> int:
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


def run_chunks(policy: Any, params: Any, seed: int, chunks: list[np.ndarray], threads: int | None,
               args: dict[str, Any], address: str | None = None) -> Iterator[dict[str, Any]]:
    """The results of ``run_chunk(policy, params, seed, trials, **args)`` for each ``trials`` of
    ``chunks``, in order, computed as Ray tasks of ``threads`` CPUs (default 1) each on the cluster at
    ``address`` (:func:`connect`)."""
    ray = connect(address)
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
