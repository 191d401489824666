"""Bounds on every size a run takes and on every model parameter, and the checks that enforce them.

Contract
--------
* :data:`SIZE_LIMITS` bounds the sizes of a run: robots per tunnel, tunnels stepped at
  once, trials, ticks per trial (``trial_duration / dt``) and record times per trial
  (``duration / record_every``). :data:`PARAM_BOUNDS` gives each real model parameter
  of :class:`tunnel_marl.model.params.TunnelParams` a finite range, so that every number of a
  run (masses, lengths, durations) stays finite.
* Seeds (:func:`check_seed`): an integer in [0, :data:`MAX_SEED`] = [0, 2**64 - 1], every key the
  random stream names; a training run's in [0, :data:`MAX_TRAINING_SEED`] = [0, 2**32 - 1], what
  the generators SB3 and RLlib seed take.
* Memory: :func:`check_memory` refuses a run whose estimated memory exceeds
  :data:`MEMORY_FRACTION` of the memory available (``MemAvailable`` of
  ``/proc/meminfo``, else ``os.sysconf``; no check when neither is known). The
  estimates are :func:`evaluation_bytes`, :func:`tunnels_bytes` and :func:`rollout_bytes`.
* Every check raises ``ValueError`` on one line that names the quantity as the caller
  calls it (``label``: ``"--trials"`` on the command line, ``"num_trials"`` in Python),
  the limit and the value.
* This module imports nothing else of the package (it sits at the bottom, under params).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..util.units import SECONDS_PER_HOUR

__all__ = ["Bound", "PARAM_BOUNDS", "SIZE_LIMITS", "MEMORY_FRACTION", "MAX_ROBOTS", "MAX_TUNNELS",
           "MAX_TRIALS", "MAX_TICKS", "MAX_RECORDS", "MAX_SEED", "MAX_TRAINING_SEED", "MAX_TIMESTEPS",
           "MAX_LATENT_DIM", "available_memory", "check_count", "check_evaluation", "check_flag",
           "check_memory", "check_real", "check_seed", "count_of", "evaluation_bytes", "rollout_bytes",
           "tunnels_bytes"]

MAX_ROBOTS = 1000
MAX_TUNNELS = 1_000_000
MAX_TRIALS = 1_000_000
MAX_TICKS = 10_000_000
MAX_RECORDS = 1_000_000
MAX_SEED = 2**64 - 1
"""Largest seed: a seed names a trial's random stream, whose key is an unsigned 64-bit integer
(:mod:`tunnel_marl.model.stream`); numpy's generators take any such seed."""
MAX_TRAINING_SEED = 2**32 - 1
"""Largest seed of a training run: SB3 and RLlib seed numpy's legacy global generator
(``np.random.seed``), which takes 32 bits, and Optuna's samplers do the same."""
MAX_TIMESTEPS = 10**10
MAX_LATENT_DIM = 1000

SIZE_LIMITS: dict[str, tuple[int, str]] = {
    "n_robots": (MAX_ROBOTS, "robots per tunnel (--robots)"),
    "num_envs": (MAX_TUNNELS, "tunnels stepped at once (vec_env num_envs, evaluate batch_size)"),
    "num_trials": (MAX_TRIALS, "trials of one evaluation (--trials)"),
    "ticks": (MAX_TICKS, "ticks per trial, trial_duration / dt (--hours, --param dt)"),
    "records": (MAX_RECORDS, "record times per trial, duration / record_every (--record-every)"),
    "timesteps": (MAX_TIMESTEPS, "training timesteps (train and bench --training --timesteps)"),
    "latent_dim": (MAX_LATENT_DIM, "random latent inputs per robot (train --latent-dim)"),
}
"""Size -> (largest value, what it counts). Memory is checked on top (:func:`check_memory`)."""

MEMORY_FRACTION = 0.5
"""A run may use at most this fraction of the memory available when it starts."""


@dataclass(frozen=True)
class Bound:
    """A closed range ``[low, high]``, open at ``low`` when ``low_open``; ``unit`` for messages."""

    low: float
    high: float
    unit: str = ""
    low_open: bool = False
    high_open: bool = False

    def __str__(self) -> str:
        left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
        return f"{left}{self.low:g}, {self.high:g}{right}" + (f" {self.unit}" if self.unit else "")

    def contains(self, v: float) -> bool:
        above = v > self.low if self.low_open else v >= self.low
        below = v < self.high if self.high_open else v <= self.high
        return above and below


_DURATION = Bound(0.0, 1e7, "s", low_open=True)
_UNIT = Bound(0.0, 1.0)
PARAM_BOUNDS: dict[str, Bound] = {
    "n_robots": Bound(1, MAX_ROBOTS),
    "face_capacity": Bound(1, MAX_ROBOTS),
    "dt": Bound(0.0, 3600.0, "s", low_open=True),
    "trial_duration": _DURATION,
    "initial_length": Bound(1.0, 1e4, "BL"),
    "grams_per_bl": Bound(0.01, 1e6, "g/BL"),
    "fixed_length": Bound(1.0, 1e4, "BL"),
    "speed_in": Bound(0.0, 100.0, "BL/s", low_open=True),
    "speed_out": Bound(0.0, 100.0, "BL/s", low_open=True),
    "follow_gap": Bound(0.0, 1.0, "BL"),
    "dig_time": _DURATION,
    "grab_success": Bound(0.0, 1.0, low_open=True),
    "face_push": Bound(0.0, 1.0, high_open=True),
    "load_mean": Bound(0.0, 1e6, "g", low_open=True),
    "load_spread": _UNIT,
    "exit_face_time": _DURATION,
    "dump_time": _DURATION,
    "exit_home_time": _DURATION,
    "turn_time": _DURATION,
    "rest_time": _DURATION,
    "contact_time": _DURATION,
    "pass_success": Bound(0.0, 1.0, low_open=True),
    "jam_exponent": Bound(0.0, 10.0),
    "collision_time": Bound(0.0, 1e7, "s"),
    "drop_prob": _UNIT,
    "speed_spread": Bound(0.0, 1.0, high_open=True),
    "wall_rate_move": Bound(0.0, 1000.0, "1/s"),
    "wall_rate_maneuver": Bound(0.0, 1000.0, "1/s"),
    "odometry_noise": Bound(0.0, 10.0),
    "slip_noise": Bound(0.0, 1000.0, "BL"),
}
"""Range of each numeric TunnelParams field (one_decision_per_contact is a bool)."""


def check_count(label: str, value: Any, limit: int, low: int = 1) -> int:
    """``value`` as an int in [low, limit]; ValueError naming ``label`` otherwise (bools refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{label} must be an integer in [{low}, {limit}], got {value!r}")
    if not low <= int(value) <= limit:
        raise ValueError(f"{label} must be in [{low}, {limit}], got {value}")
    return int(value)


def check_flag(label: str, value: Any) -> bool:
    """``value`` as a bool: True or False (numpy bools too); ValueError naming ``label`` otherwise."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{label} must be True or False, got {value!r}")
    return bool(value)


def check_real(label: str, value: Any, low: float | None = None, high: float | None = None, *,
               low_open: bool = False, high_open: bool = False, unit: str = "") -> float:
    """``value`` as a finite float (ints, floats, numpy numbers; bools and strings refused) in the range
    from ``low`` to ``high`` (None: no end; open at an end when ``low_open`` / ``high_open``);
    ValueError naming ``label`` (and ``unit``) otherwise: ``"<label> must be a finite number, got
    'x'"`` or ``"<label> must be in (0, 1], got 2"``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value):
        raise ValueError(f"{label} must be a finite number{f' of {unit}' if unit else ''}, got {value!r}")
    v = float(value)
    above = low is None or (v > low if low_open else v >= low)
    below = high is None or (v < high if high_open else v <= high)
    if not (above and below):
        left = "(-inf" if low is None else f"{'(' if low_open else '['}{low:g}"
        right = "inf)" if high is None else f"{high:g}{')' if high_open else ']'}"
        raise ValueError(f"{label} must be in {left}, {right}{f' {unit}' if unit else ''}, got {value!r}")
    return v


def check_seed(value: Any, label: str = "seed", allow_none: bool = False, high: int = MAX_SEED) -> int | None:
    """A seed: an integer in [0, ``high``] (:data:`MAX_SEED`, or :data:`MAX_TRAINING_SEED` for a
    training run; numpy integers too; bool, float, str refused); ValueError naming ``label`` otherwise.

    ``None`` passes through when ``allow_none`` (an unseeded generator).
    """
    if value is None and allow_none:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) \
            or not 0 <= int(value) <= high:
        bits = (high + 1).bit_length() - 1
        bound = f"2**{bits} - 1" if high + 1 == 1 << bits else f"{high}"
        raise ValueError(f"{label} must be {'None or ' if allow_none else ''}a non-negative integer "
                         f"<= {bound}, got {value!r}")
    return int(value)


def count_of(duration: float, step: float) -> float:
    """How many steps of ``step`` cover ``duration`` (a float: it may exceed every int limit)."""
    return math.ceil(duration / step - 1e-9)


def available_memory() -> int | None:
    """Bytes of memory available now (``MemAvailable``, else free physical pages); None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def check_memory(nbytes: float, what: str) -> None:
    """ValueError when ``nbytes`` exceed MEMORY_FRACTION of the available memory; ``what`` names the run."""
    avail = available_memory()
    if avail is None:
        return
    limit = MEMORY_FRACTION * avail
    if nbytes > limit:
        raise ValueError(f"{what} needs about {_gb(nbytes)} of memory, more than the {_gb(limit)} allowed "
                         f"({MEMORY_FRACTION:g} of the {_gb(avail)} available)")


def _gb(nbytes: float) -> str:
    return f"{nbytes / 1e9:.3g} GB"


STATE_BYTES_PER_ROBOT = 260
"""Bytes of core state per robot (about 30 (B, N) arrays of 8 bytes), plus one tick's random block."""
SLOT_BYTES = 3 * 4 * 24 + 64
"""Bytes per VecEnv slot for observations (current, fresh, returned copy; OBS_DIM float32) and masks."""


def tunnels_bytes(num_envs: int, n_robots: int, per_slot: int = 0) -> float:
    """Estimated bytes of ``num_envs`` tunnels of ``n_robots`` (state, plus ``per_slot`` per robot)."""
    return float(num_envs) * (n_robots + 1) * (STATE_BYTES_PER_ROBOT + per_slot)


def rollout_bytes(slots: int, n_steps: int, values_per_step: int) -> float:
    """Estimated bytes of an on-policy rollout buffer (SB3's) of ``n_steps`` steps of ``slots`` agents,
    ``values_per_step`` float32 each (observation, action, reward, value, ...), counted twice: the
    buffer and the flattened copies its update makes."""
    return 2.0 * 4 * float(slots) * n_steps * values_per_step


def evaluation_bytes(num_trials: int, n_robots: int, records: float, hours: float, traces: int) -> float:
    """Estimated peak bytes of an evaluation and the files written from it.

    Kept per trial: mass and length at each record time, ``traces`` per-robot series
    (``traces`` x N values per record time), trips per hour and robot, and the core
    state. Counted four times: the chunks, the assembled result, and the JSON and CSV
    text built from them (Python lists take about three times the bytes of an array).
    """
    per_trial = 8.0 * (records * (2 + traces * n_robots) + 2 * (hours + 1) * n_robots)
    return num_trials * (4 * per_trial + (n_robots + 1) * STATE_BYTES_PER_ROBOT)


TRACE_SERIES = 3
"""Per-robot trace series counted for a policy with ``traces()`` (Adaptive records 3)."""


def check_evaluation(n_robots: int, num_trials: Any, duration: float, record_every: float,
                     traces: bool, labels: dict[str, str] | None = None) -> int:
    """Check the sizes and the memory of an evaluation before it allocates; returns ``num_trials``.

    ``labels`` renames ``num_trials`` and ``record_every`` in the messages (the CLI's flags).
    """
    label = {"num_trials": "num_trials", "record_every": "record_every", **(labels or {})}
    trials = check_count(label["num_trials"], num_trials, MAX_TRIALS)
    records = count_of(duration, record_every) + 1
    if records > MAX_RECORDS:
        raise ValueError(f"{label['record_every']} {record_every:g} s gives {records:.4g} record times in "
                         f"{duration:g} s, more than the limit of {MAX_RECORDS}; record less often")
    hours = count_of(duration, SECONDS_PER_HOUR)
    nbytes = evaluation_bytes(trials, n_robots, records, hours, TRACE_SERIES if traces else 0)
    check_memory(nbytes, f"{label['num_trials']} {trials} with {n_robots} robots and {records} record times "
                         f"({label['record_every']} {record_every:g} s)")
    return trials
