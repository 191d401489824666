"""The model's few transcendental numbers, the same bits on every machine.

Contract
--------
* The model needs ``exp`` and ``pow`` only for numbers fixed by the parameters: the
  per-tick probability that a head-on attempt ends, ``1 - exp(-dt / mean)`` with
  ``mean = contact_time x (size - 1)^jam_exponent``, and that a robot touches a wall,
  ``1 - exp(-rate dt)`` (:func:`tunnel_marl.model.core.attempt_end_probability`,
  :func:`tunnel_marl.model.core.wall_probability`). The compiled core and the reference
  both take them from :func:`one_minus_exp` and :func:`power`, and no other code of the
  model evaluates an ``exp``, ``log`` or ``pow`` (``tests/test_reference.py`` checks both).
* numpy's and the C library's ``exp``, ``expm1`` and ``pow`` are not the same function on
  every x86-64 machine: numpy dispatches to SIMD code by CPU (AVX-512, AVX2, ...) and
  glibc to FMA variants, and their results differ in the last bit. These two functions
  are computed in decimal arithmetic (Python's :mod:`decimal`, integer arithmetic in
  software) with 40 significant digits more than the result needs, then rounded once to
  the nearest float64: the correctly rounded value (up to a double rounding at 40 digits,
  never met in practice) and the same on every machine and Python.
* The remaining floating-point arithmetic of a trial is +, -, x, / and ``sqrt``, which
  IEEE 754 defines to the last bit (numba compiles without ``fastmath``, so nothing is
  fused), so a seed gives the same trial on every machine.
* Both functions are cached (they are called once per parameter set by the core, per
  tick by the reference).
"""

from __future__ import annotations

import decimal
import functools
import math

__all__ = ["DIGITS", "one_minus_exp", "power"]

DIGITS = 40
"""Significant decimal digits of the intermediate results (float64 needs 17)."""
_LARGE = 800.0
"""Above this x, exp(-x) < 2^-1100 and 1 - exp(-x) rounds to 1.0."""


def _context(extra_digits: int = 0) -> decimal.Context:
    return decimal.Context(prec=DIGITS + extra_digits, rounding=decimal.ROUND_HALF_EVEN,
                           Emax=decimal.MAX_EMAX, Emin=decimal.MIN_EMIN)


@functools.lru_cache(maxsize=4096)
def one_minus_exp(x: float) -> float:
    """``1 - exp(-x)`` for a finite ``x >= 0``, correctly rounded (module docstring)."""
    x = float(x)
    if not (math.isfinite(x) and x >= 0.0):
        raise ValueError(f"one_minus_exp needs a finite x >= 0, got {x!r}")
    if x == 0.0 or x > _LARGE:
        return 0.0 if x == 0.0 else 1.0
    d = decimal.Decimal(x)   # exact
    # 1 - exp(-x) loses about -log10(x) digits to cancellation for a small x: carry that many more
    ctx = _context(max(0, -d.adjusted()))
    return float(ctx.subtract(decimal.Decimal(1), ctx.exp(ctx.minus(d))))


@functools.lru_cache(maxsize=4096)
def power(base: float, exponent: float) -> float:
    """``base ** exponent`` for a finite ``base > 0`` and a finite ``exponent``, correctly rounded."""
    base, exponent = float(base), float(exponent)
    if not (math.isfinite(base) and base > 0.0 and math.isfinite(exponent)):
        raise ValueError(f"power needs a finite base > 0 and a finite exponent, got {base!r}, {exponent!r}")
    ctx = _context()
    result = ctx.power(decimal.Decimal(base), decimal.Decimal(exponent))
    if result.adjusted() > 308:
        raise ValueError(f"power({base!r}, {exponent!r}) overflows float64")
    return float(result)
