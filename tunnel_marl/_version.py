"""The package version and the environment version, in a module of their own so that every layer can
read them without importing the package's public facade (:mod:`tunnel_marl`).

Contract
--------
* :data:`__version__` is the package's version (the code). :data:`ENV_VERSION` is the
  environment's: it grows by one whenever a seed's results change (the model's rules, its
  defaults or its random numbers), as PettingZoo names its environments (``pursuit_v4``).
  docs/history.md lists what each version changed. :data:`ENV_NAME`
  (``tunnel_marl_v<ENV_VERSION>``) is the PettingZoo env's ``metadata["name"]``.
* :func:`require_env_version` is the one-line ``ValueError`` of whatever would mix versions: a
  resumed training run or calibration search, a finished run or a kept page reused.
* :func:`provenance` is what every results file records (``summary.json``,
  ``benchmark.json``, ``report.json``, ``speed.json``, ``methods.json``, the figure scripts'
  and calibration's JSON, a training run's ``config.json``); :func:`provenance_line` is the
  line a generated page prints from that record, nothing for a record without it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__version__ = "0.2.0"
ENV_VERSION = 4
"""The environment's version: 0 the first release, 1 the compiled core's per-trial random
streams, 2 the head-on hazard and the second calibration's defaults, 3 the collision mechanics
in which jams cost time (the queue's push at the face, one decision per collision event) and
the third calibration's defaults, 4 the defaults of that calibration's finalist that holds the
most findings at the report's protocol (docs/history.md)."""
ENV_NAME = f"tunnel_marl_v{ENV_VERSION}"
"""The environment's versioned name (the PettingZoo env's ``metadata["name"]``)."""


def provenance() -> dict[str, Any]:
    """``environment`` (:data:`ENV_NAME`), ``env_version`` and ``tunnel_marl_version``: the keys every
    results file records, so that a number can be traced to the model and the code that made it."""
    return {"environment": ENV_NAME, "env_version": ENV_VERSION, "tunnel_marl_version": __version__}


def provenance_line(record: Mapping[str, Any]) -> str:
    """``"environment tunnel_marl_vN, tunnel-marl X.Y.Z"`` from a record holding :func:`provenance`'s
    keys; ``""`` for a record without ``environment`` (written before the environment had a version)."""
    if "environment" not in record:
        return ""
    return f"environment {record['environment']}, tunnel-marl {record.get('tunnel_marl_version', '?')}"


def require_env_version(made: Any, what: str, remedy: str, unrecorded_ok: bool = False) -> None:
    """ValueError ``"<what> on tunnel_marl_v<made>, not on the installed tunnel_marl_v<N>:
    <remedy>"`` unless ``made`` (the version a stored result records) is :data:`ENV_VERSION`:
    results of two models must never mix. ``unrecorded_ok``: a record from before such files
    held the version (``made`` None) passes."""
    if made == ENV_VERSION or (made is None and unrecorded_ok):
        return
    raise ValueError(f"{what} on tunnel_marl_v{made}, not on the installed {ENV_NAME}: {remedy}")
