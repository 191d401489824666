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
* Code that needs ``exp`` at run time inside compiled code (the compiled network policies'
  ``tanh`` and logistic, :mod:`tunnel_marl.policies.mlp`) uses :func:`det_exp` and
  :func:`det_tanh`: fdlibm's ``exp`` (range reduction by ln 2 and a degree-5 minimax
  polynomial, within 1 ulp of the correctly rounded value) written in +, -, x, /, ``floor`` and
  ``ldexp`` only, so it too gives the same bits on every machine, in numba and in plain Python
  (``det_exp.py_func``).
"""

from __future__ import annotations

import decimal
import functools
import math

from numba import njit

__all__ = ["DIGITS", "one_minus_exp", "power", "det_exp", "det_tanh", "det_sigmoid"]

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


# ---------------------------------------------------------------------------
# exp at run time, in basic IEEE arithmetic (fdlibm's e_exp.c)
# ---------------------------------------------------------------------------
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e+00
_P1, _P2, _P3 = 1.66666666666666019037e-01, -2.77777777770155933842e-03, 6.61375632143793436117e-05
_P4, _P5 = -1.65339022054652515390e-06, 4.13813679705723846039e-08


@njit(cache=True, inline="always")
def det_exp(x):
    """``exp(x)`` (float64) within 1 ulp, the same bits on every machine (module docstring)."""
    if x != x:
        return x
    if x > 709.78:
        return math.inf
    if x < -745.2:
        return 0.0
    k = math.floor(x * _INV_LN2 + 0.5)
    hi = x - k * _LN2_HI
    lo = k * _LN2_LO
    r = hi - lo
    t = r * r
    c = r - t * (_P1 + t * (_P2 + t * (_P3 + t * (_P4 + t * _P5))))
    y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
    return math.ldexp(y, int(k))


@njit(cache=True, inline="always")
def det_tanh(x):
    """``tanh(x)`` from :func:`det_exp` (absolute error below 4e-16), the same bits everywhere."""
    if x > 20.0:
        return 1.0
    if x < -20.0:
        return -1.0
    e = det_exp(2.0 * x)
    return (e - 1.0) / (e + 1.0)


@njit(cache=True, inline="always")
def det_sigmoid(x):
    """``1 / (1 + exp(-x))`` from :func:`det_exp`, the same bits everywhere."""
    return 1.0 / (1.0 + det_exp(-x))
