"""A training run's curve: the one writer and reader of its ``curve.csv`` and the frame of its
``curve.png``, for the SB3 driver, the evolution-strategies search and the MAPPO-style trainer
(each with its own columns).

Contract: :func:`write_curve` writes ``columns`` in order, atomically: the ``ints`` columns as
integers, the ``fixed`` ones with three decimals, every other one as ``repr(float)`` (exact).
:func:`read_curve` reads the file back (empty when it is absent; ``ints`` columns as int, the
others as float) and refuses, in one line naming ``what``, a file of other columns.
:func:`curve_axes` and :func:`save_curve` give every curve the same figure (6 x 3.6 in, 110 dpi,
a grid) and save it atomically. Importing this module needs no matplotlib.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..evaluation.plotting import save_plot
from ..util.outputs import write_text_atomic

__all__ = ["curve_axes", "read_curve", "save_curve", "write_curve"]


def write_curve(path: Path, columns: Sequence[str], rows: Sequence[Mapping[str, Any]],
                ints: Collection[str] = (), fixed: Collection[str] = ()) -> None:
    """``rows`` as ``path``'s CSV of ``columns`` (module docstring)."""
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(columns)
    for r in rows:
        w.writerow([int(r[c]) if c in ints else f"{r[c]:.3f}" if c in fixed else repr(float(r[c]))
                    for c in columns])
    write_text_atomic(path, buf.getvalue())


def read_curve(path: str | Path, columns: Sequence[str], what: str,
               ints: Collection[str] = ()) -> list[dict[str, Any]]:
    """The rows of ``path`` (module docstring); ValueError ``"<path> is not <what> (columns ...)"``."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        if tuple(reader.fieldnames or ()) != tuple(columns):
            raise ValueError(f"{path} is not {what} (columns {reader.fieldnames})")
        return [{k: (int(v) if k in ints else float(v)) for k, v in row.items()} for row in reader]


def curve_axes() -> tuple[Any, Any]:
    """A fresh (figure, axes) of a training curve."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 3.6), dpi=110)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def save_curve(fig: Any, ax: Any, path: Path, xlabel: str, ylabel: str, title: str) -> Path:
    """Label ``ax``, add the grid and save ``fig`` to ``path`` atomically; ``path``."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    save_plot(fig, path, dpi=110)
    return path
