"""Counter-based random numbers: one stream per (seed, trial), each number drawn on demand.

Contract
--------
* A trial's stream is named by a 64-bit **key**, :func:`stream_key` ``(seed, trial)``.
  Every number of the trial is a pure function of (key, counter, robot, use), so it does
  not depend on how many trials run in a batch, on the thread count or on the tunnels
  stepped beside it.
* The generator is SplitMix64's output function ``mix64`` (Steele, Lea and Flood 2014,
  the finaliser of ``java.util.SplittableRandom``), applied twice::

      word  = (counter << 20) | (robot << 4) | use          # counter < 2^44, robot < 2^16, use < 16
      h     = mix64(key XOR mix64(word * GOLDEN mod 2^64))
      u     = (h >> 11) * 2^-53                              # float64 uniform on [0, 1)

  The inner ``mix64(word * GOLDEN)`` is the ``word``-th output of a SplitMix64 sequence;
  XOR-ing the key and mixing again decorrelates the streams of different keys (two keys
  never share a run of numbers, unlike the additive SplitMix64 streams).
* Uses: the model's draws use ``counter = tick`` (ticks the tunnel has completed before
  this one) and ``use`` = a column of :class:`tunnel_marl.model.core.R`; the scripted
  controllers use ``counter`` = the robot's decision count and ``use`` =
  :data:`POLICY_USE`, so their numbers never collide with the model's.
* Two implementations of the same function: the compiled one (numba, for the core's
  kernel, :func:`uniform`, :func:`uniforms`, :func:`stream_keys`) and a plain-Python one
  on integers (:func:`uniform_py`, :func:`stream_key_py`) for the reference; the tests
  check they agree bit for bit.
* Seeds are checked by :func:`tunnel_marl.model.limits.check_seed` (the one bound,
  :data:`~tunnel_marl.model.limits.MAX_SEED`); the robot bound of a run is
  :data:`~tunnel_marl.model.limits.MAX_ROBOTS`, which the layout's :data:`ROBOT_CAPACITY` holds.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .jit_cache import ensure_fresh
from .limits import MAX_ROBOTS, MAX_SEED, check_seed

__all__ = ["POLICY_USE", "ROBOT_CAPACITY", "MAX_COUNTER", "uniform", "uniforms", "stream_keys",
           "uniform_py", "stream_key_py", "mix64_py", "keys_for"]

MASK64 = (1 << 64) - 1
GOLDEN_INT = 0x9E3779B97F4A7C15
"""2^64 / golden ratio, SplitMix64's increment."""
MIX1_INT, MIX2_INT = 0xBF58476D1CE4E5B9, 0x94D049BB133111EB
"""SplitMix64's multipliers (Stafford's variant 13)."""
ROBOT_BITS, USE_BITS = 16, 4
ROBOT_CAPACITY = 1 << ROBOT_BITS
"""Robots per tunnel the counter layout can name (a run has at most ``limits.MAX_ROBOTS``)."""
MAX_COUNTER = 1 << (64 - ROBOT_BITS - USE_BITS)
"""Ticks (or decisions) per robot the counter layout can name."""
assert MAX_ROBOTS <= ROBOT_CAPACITY, "every robot of a run needs its own field of the counter word"
assert MAX_SEED <= MASK64, "every seed must be a key of the generator (an unsigned 64-bit integer)"
POLICY_USE = 15
"""The ``use`` of the scripted controllers' draws (the model's uses are 0 .. len(R) - 1)."""
UNIT = 2.0 ** -53

_GOLDEN = np.uint64(GOLDEN_INT)
_MIX1, _MIX2 = np.uint64(MIX1_INT), np.uint64(MIX2_INT)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_SHIFT_COUNTER, _SHIFT_ROBOT = np.uint64(ROBOT_BITS + USE_BITS), np.uint64(USE_BITS)


# ---------------------------------------------------------------------------
# compiled
# ---------------------------------------------------------------------------
@njit(cache=True)
def mix64(z):
    """SplitMix64's output function on a uint64 (a bijection)."""
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@njit(cache=True)
def uniform(key, counter, robot, use):
    """float64 uniform on [0, 1): the number of (key, counter, robot, use); key uint64, others int."""
    word = (np.uint64(counter) << _SHIFT_COUNTER) | (np.uint64(robot) << _SHIFT_ROBOT) | np.uint64(use)
    h = mix64(key ^ mix64(word * _GOLDEN))
    return np.float64(h >> _S11) * UNIT


@njit(cache=True)
def stream_keys(seed, trials):
    """(K,) uint64 keys of trials ``trials`` (K,) int64 of ``seed`` (uint64)."""
    base = mix64(np.uint64(seed))
    out = np.empty(trials.size, np.uint64)
    for k in range(trials.size):
        out[k] = mix64(base + (np.uint64(trials[k]) + np.uint64(1)) * _GOLDEN)
    return out


@njit(cache=True)
def uniforms(keys, counters, robots, use):
    """(M,) float64: :func:`uniform` of each (keys[m], counters[m], robots[m], use)."""
    out = np.empty(keys.size)
    for m in range(keys.size):
        out[m] = uniform(keys[m], counters[m], robots[m], use)
    return out


# ---------------------------------------------------------------------------
# plain Python (the reference's copy)
# ---------------------------------------------------------------------------
def mix64_py(z: int) -> int:
    """SplitMix64's output function on a Python int in [0, 2^64)."""
    z = ((z ^ (z >> 30)) * MIX1_INT) & MASK64
    z = ((z ^ (z >> 27)) * MIX2_INT) & MASK64
    return z ^ (z >> 31)


def uniform_py(key: int, counter: int, robot: int, use: int) -> float:
    """Plain-Python :func:`uniform`."""
    word = (counter << (ROBOT_BITS + USE_BITS)) | (robot << USE_BITS) | use
    h = mix64_py(int(key) ^ mix64_py((word * GOLDEN_INT) & MASK64))
    return (h >> 11) * UNIT


def stream_key_py(seed: int, trial: int) -> int:
    """Plain-Python key of one trial (see :func:`stream_keys`)."""
    return mix64_py((mix64_py(int(seed)) + (int(trial) + 1) * GOLDEN_INT) & MASK64)


def keys_for(seed: int, trials: np.ndarray | list[int] | range) -> np.ndarray:
    """(K,) uint64 stream keys of the trials ``trials`` of ``seed`` (validated)."""
    seed = check_seed(seed)
    t = np.asarray(trials, np.int64).reshape(-1)
    if t.size and t.min() < 0:
        raise ValueError(f"trial indices must be >= 0, got {int(t.min())}")
    return stream_keys(np.uint64(seed), t)


ensure_fresh(stream_keys)   # this module's cache holds code of other files too (model/jit_cache.py)
