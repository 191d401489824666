"""What every figure shares: one label and one colour per controller, and ``matplotlib.pyplot``
on the non-interactive Agg backend (used by the benchmark's figures and the figure scripts).

Contract
--------
* The controllers are those of the registry (:data:`tunnel_marl.policies.POLICY_NAMES`):
  :data:`POLICY_LABELS` and :data:`POLICY_COLORS` hold an entry for each of them. A label is
  the name written as a word (:func:`policy_label`); a colour comes from :data:`COLORS`, the
  one table of the paper's colours, and a controller missing from it gets :data:`DEFAULT_COLOR`
  (:func:`policy_color`), so a controller added to the registry is drawn, never a KeyError.
* :func:`save_plot` is how every figure ends: its title, the layout tightened, the file written
  atomically (:func:`tunnel_marl.util.outputs.save_figure_atomic`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..policies import POLICY_NAMES
from ..util.outputs import save_figure_atomic

__all__ = ["COLORS", "DEFAULT_COLOR", "POLICY_COLORS", "POLICY_LABELS", "policy_color",
           "policy_label", "pyplot", "save_plot"]

COLORS: dict[str, str] = {"active": "tab:gray", "reversal": "tab:blue", "adaptive": "tab:red",
                          "lorenz": "tab:purple", "random": "tab:brown"}
"""The colour of a controller, the same in every figure (by its registry name)."""
DEFAULT_COLOR = "dimgray"
"""The colour of a controller :data:`COLORS` does not name."""


def policy_label(name: str) -> str:
    """How figures and tables name the controller ``name``: ``adaptive`` -> ``Adaptive``."""
    return str(name).replace("_", " ").capitalize()


def policy_color(name: str) -> str:
    """The colour of the controller ``name`` (:data:`COLORS`, else :data:`DEFAULT_COLOR`)."""
    return COLORS.get(str(name), DEFAULT_COLOR)


POLICY_LABELS: dict[str, str] = {name: policy_label(name) for name in POLICY_NAMES}
"""The label of every controller of the registry."""
POLICY_COLORS: dict[str, str] = {name: policy_color(name) for name in POLICY_NAMES}
"""The colour of every controller of the registry."""


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_plot(fig: Any, path: str | Path, title: str | None = None, dpi: int = 120, tight: bool = True,
              **title_options: Any) -> None:
    """The end of a figure: ``title`` over its panels (``fig.suptitle(title, **title_options)``, none
    when None), the layout tightened (unless ``tight`` is False: a figure that places its own colour
    bar), and the file written atomically at ``dpi`` (the figure is closed)."""
    if title is not None:
        fig.suptitle(title, **title_options)
    if tight:
        fig.tight_layout()
    save_figure_atomic(fig, path, dpi=dpi)
