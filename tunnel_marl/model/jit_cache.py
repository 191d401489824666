"""numba's disk cache kept in step with every compiled source file of the package.

numba checks a cached function against the source file that defines it only. The compiled code of
the package calls across files (the trial loop of :mod:`tunnel_marl.policies.compiled` is the
kernel's :func:`tunnel_marl.model.kernel.tick_loop` with the controllers' rules inlined, and it
inlines the stream of :mod:`tunnel_marl.model.stream`), so after an edit of one file the cache of
another would still hold the old code, silently. :func:`ensure_fresh`, called by each compiled
module when it is imported, compares a fingerprint of all compiled sources (every ``.py`` file of
the package that holds numba code) with the one stamped in the cache directory, and on a
difference empties that directory's numba files first, so everything compiles again from the
current sources.

While numba compiles a function of the package (a first use, or the first after an edit or an
upgrade; later runs load it from the cache), :func:`install_compile_notice` (installed by
:func:`ensure_fresh`) tells the user on stderr: one line per top-level compilation, naming the
function, ended by its duration, so that a cold start of a minute or more is never silent.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["STAMP_NAME", "compile_notices", "compiled_sources", "ensure_fresh", "install_compile_notice",
           "sources_fingerprint"]

STAMP_NAME = "tunnel-marl-sources.sha256"
"""The file in a cache directory that holds the fingerprint its cached code was compiled from."""
PACKAGE = Path(__file__).resolve().parents[1]
_MARKERS = (b"@njit", b"@kjit", b"njit(", b"@overload(")


def compiled_sources() -> list[Path]:
    """The package's ``.py`` files that hold numba code (by the decorators they use), sorted."""
    return sorted(p for p in PACKAGE.rglob("*.py")
                  if "__pycache__" not in p.parts and any(m in p.read_bytes() for m in _MARKERS))


@functools.lru_cache(maxsize=1)
def sources_fingerprint() -> str:
    """sha256 over the relative path and the bytes of every :func:`compiled_sources` file."""
    h = hashlib.sha256()
    for path in compiled_sources():
        h.update(path.relative_to(PACKAGE).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def install_compile_notice() -> None:
    """Register (once per process) numba's ``numba:compile`` listener of the module docstring: a
    compilation of a function of this package that no other compilation encloses writes
    ``tunnel-marl: compiling NAME for this machine (first use; cached afterwards) ...`` on
    stderr, and `` done in S s`` when it ends. Loads from the cache fire no such event."""
    from numba.core import event

    class Notice(event.Listener):
        def __init__(self) -> None:
            self.depth, self.start = 0, 0.0

        def on_start(self, ev: Any) -> None:
            self.depth += 1
            func = getattr(ev.data.get("dispatcher"), "py_func", None)
            if self.depth == 1 and str(getattr(func, "__module__", "")).startswith("tunnel_marl."):
                self.start = time.perf_counter()
                name = f"{func.__module__.removeprefix('tunnel_marl.')}.{func.__name__}"
                print(f"tunnel-marl: compiling {name} for this machine (first use; cached afterwards) ...",
                      end="", file=sys.stderr, flush=True)
            elif self.depth == 1:
                self.start = 0.0

        def on_end(self, ev: Any) -> None:
            self.depth -= 1
            if self.depth == 0 and self.start:
                print(f" done in {time.perf_counter() - self.start:.0f} s", file=sys.stderr, flush=True)
                self.start = 0.0

    event.register("numba:compile", Notice())


_NOTICE = re.compile(r"tunnel-marl: compiling (\S+) for this machine .*? done in (\d+) s")
"""A whole line of the notice of :func:`install_compile_notice` (name, whole seconds)."""


def compile_notices(text: str) -> list[tuple[str, str]]:
    """The (name, seconds) of every compile notice in ``text`` (a process's stderr)."""
    return _NOTICE.findall(text)


def ensure_fresh(dispatcher: Any) -> None:
    """Empty the cache directory of ``dispatcher`` (a ``numba`` function with ``cache=True``) of its
    numba files unless it was stamped with the current :func:`sources_fingerprint`; then stamp it.
    Installs the compile notice (:func:`install_compile_notice`)."""
    install_compile_notice()
    cache = getattr(dispatcher, "_cache", None)
    directory = getattr(cache, "_cache_path", None)
    if directory is None:   # caching off (e.g. NUMBA_DISABLE_JIT)
        return
    directory = Path(directory)
    stamp = directory / STAMP_NAME
    want = sources_fingerprint()
    try:
        if stamp.read_text().strip() == want:
            return
    except OSError:
        pass
    try:
        for path in directory.glob("*.nb[ic]"):
            path.unlink(missing_ok=True)
        directory.mkdir(parents=True, exist_ok=True)
        tmp = directory / f".{STAMP_NAME}.{os.getpid()}"
        tmp.write_text(want + "\n")
        os.replace(tmp, stamp)
    except OSError:   # a read-only cache directory: numba falls back to compiling in memory
        pass
