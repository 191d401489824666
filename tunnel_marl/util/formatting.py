"""How numbers are written in tables and messages: one formatter of a value and of "mean ± CI"."""

from __future__ import annotations

__all__ = ["format_number", "format_ci"]


def format_number(value: float | None, decimals: int) -> str:
    """``value`` with ``decimals`` decimals, ``-`` for None (a measure that has no value)."""
    return "-" if value is None else f"{value:.{decimals}f}"


def format_ci(mean: float | None, half: float | None, decimals: int) -> str:
    """``mean ± half`` with ``decimals`` decimals each; just the mean when ``half`` is None,
    ``-`` when ``mean`` is None."""
    text = format_number(mean, decimals)
    return text if half is None or mean is None else f"{text} ± {half:.{decimals}f}"
