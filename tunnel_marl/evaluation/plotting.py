"""What every figure shares: one label and one colour per controller, and ``matplotlib.pyplot``
on the non-interactive Agg backend (used by the benchmark's figures and the figure scripts)."""

from __future__ import annotations

__all__ = ["PROTOCOL_COLORS", "PROTOCOL_LABELS", "pyplot"]

PROTOCOL_LABELS: dict[str, str] = {"active": "Active", "reversal": "Reversal", "adaptive": "Adaptive",
                                   "lorenz": "Lorenz", "random": "Random"}
PROTOCOL_COLORS: dict[str, str] = {"active": "tab:gray", "reversal": "tab:blue", "adaptive": "tab:red",
                                   "lorenz": "tab:purple", "random": "tab:brown"}
"""One colour per controller, the same in every figure."""


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
