"""Session set-up: compile (or load from numba's disk cache) the core's kernels once per test
process before any test runs, so that no test's time limit, and no subprocess a test starts,
pays for the first compilation (one to two minutes on a clean clone)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    from tunnel_marl.perf.throughput import first_use

    first_use()
