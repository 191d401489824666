"""Session set-up: compile (or load from numba's disk cache) the core's kernels once per test
process before any test runs, so that no test's time limit, and no subprocess a test starts,
pays for the first compilation (one to two minutes on a clean clone)."""

from __future__ import annotations

import signal

import pytest


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    from tunnel_marl.perf.throughput import first_use

    first_use()


@pytest.fixture(scope="session")
def local_ray(request):
    """A local Ray of 2 CPUs for this test process (the Ray tests share one xdist group, so one
    process starts it), shut down at the end of the session."""
    import ray

    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


@pytest.fixture(autouse=True)
def _ray_pickles_test_modules_by_value(request):
    """Ray workers cannot import test modules: send the classes they define by value."""
    import sys

    if "local_ray" in request.fixturenames:
        from ray import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[request.module.__name__])
    yield


@pytest.fixture
def free_port() -> int:
    """A TCP port of 127.0.0.1 nothing listens on (an unreachable Ray address)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def immutable():
    """``immutable(path)``: ``chattr +i path`` for the rest of the test (undone at its end), a
    directory that nothing can be written in or renamed, even by root, which directory modes do
    not stop; the test is skipped where chattr is missing or the file system refuses the flag."""
    import shutil
    import subprocess

    locked = []

    def lock(path) -> None:
        if shutil.which("chattr") is None:
            pytest.skip("chattr is not installed, and root writes through directory modes")
        proc = subprocess.run(["chattr", "+i", str(path)], capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip(f"chattr +i does not work on this file system ({proc.stderr.strip()})")
        locked.append(path)

    yield lock
    for path in locked:
        subprocess.run(["chattr", "-i", str(path)], check=True)


@pytest.fixture(autouse=True)
def ctrl_c_reaches_subprocesses():
    """Every test starts with SIGINT handled as Python's default (KeyboardInterrupt), as in a user's
    shell. A library loaded earlier in the same worker may leave SIGINT ignored, and an ignored
    signal stays ignored across exec: a subprocess that a test interrupts with SIGINT would then
    ignore it and finish, as if the program had no Ctrl-C handling."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
