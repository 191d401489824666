"""How values are written in tables, messages and generated files: one formatter of a value and of
"mean ± CI", one of a message on one line, and one of a file's path.

Contract
--------
* :func:`format_number` and :func:`format_ci` write numbers with a fixed number of decimals
  (``-`` for a value that is None).
* :func:`one_line` is how every one-line error message is made of a longer text (another
  library's message, a traceback's last line): whitespace runs collapsed, cut to a length.
* :func:`shown_path` is how a generated file (a benchmark page, a JSON record) names a file: by
  its path relative to the repository checkout this package runs from when it lies inside it,
  else relative to the current directory, so that no page holds an absolute path of the machine
  that made it.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["REPO_ROOT", "format_ci", "format_number", "one_line", "shown_path"]

REPO_ROOT: Path | None = (lambda root: root if (root / "pyproject.toml").is_file() else None)(
    Path(__file__).resolve().parents[2])
"""The repository checkout this package runs from (the directory holding ``pyproject.toml`` beside
the ``tunnel_marl`` package), None for an installed package."""


def format_number(value: float | None, decimals: int) -> str:
    """``value`` with ``decimals`` decimals, ``-`` for None (a measure that has no value)."""
    return "-" if value is None else f"{value:.{decimals}f}"


def format_ci(mean: float | None, half: float | None, decimals: int) -> str:
    """``mean ± half`` with ``decimals`` decimals each; just the mean when ``half`` is None,
    ``-`` when ``mean`` is None."""
    text = format_number(mean, decimals)
    return text if half is None or mean is None else f"{text} ± {half:.{decimals}f}"


def one_line(message: str, limit: int = 400) -> str:
    """``message`` on one line (whitespace runs collapsed), cut to ``limit`` characters."""
    text = " ".join(str(message).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def shown_path(path: str | os.PathLike[str]) -> str:
    """``path`` as a generated file names it (POSIX separators): relative to :data:`REPO_ROOT` when it
    lies inside the repository, else relative to the current directory (with ``..`` where needed)."""
    p = Path(os.fspath(path)).resolve()
    if REPO_ROOT is not None:
        try:
            return p.relative_to(REPO_ROOT).as_posix()
        except ValueError:
            pass
    try:
        return Path(os.path.relpath(p, Path.cwd().resolve())).as_posix()
    except ValueError:   # another drive (Windows): no relative path exists
        return p.as_posix()
