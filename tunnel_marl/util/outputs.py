"""How every command writes its results: one atomic file writer and one directory swap.

Contract
--------
* Files. :func:`write_text_atomic`, :func:`write_json_atomic`, :func:`save_figure_atomic`
  and, for any other writer (``model.save``, ``shutil.copyfile``), the context manager
  :func:`atomic_path` write to a new temporary file ``.<name>.tmp-<pid>-<8 hex><suffix>``
  in the target's directory, flush it to disk and ``os.replace`` it into place: a reader
  never sees a half-written file. On an error the temporary file is removed; one a killed
  process left behind is recognised by that name (:func:`remove_stale_temp_files`).
* The output directory rule. :func:`check_out_dir` is called before any work starts and
  raises ``ValueError`` (one line naming the flag) when ``--out`` is empty, is or lies
  under an existing file, cannot be written (its parent, and the directory itself when it
  exists: a probe entry is made and removed in each), is a mount point, the current
  directory or one of its parents, or holds the results of another command.
  :func:`check_out_file` is the same check for a command that writes one file.
* One run replaces the previous one as one step. :class:`replace_dir` is a context
  manager over the directory ``DIR`` that yields a transaction whose ``path`` is a fresh
  staging directory ``.<DIR name>.tmp-<pid>-<8 hex>`` beside ``DIR``; the run writes
  all its outputs there. On a normal exit the staging directory receives the manifest
  :data:`MANIFEST_NAME` (``files``: the entries the run wrote) and a hard link (a copy
  where links fail) of every entry of the old ``DIR`` that the old manifest did not list
  (files the user put there; every entry when ``DIR`` has no manifest of tunnel-marl's),
  under its own name or, when the run wrote an entry of that name, kept aside under
  ``<stem>.kept<suffix>`` (``.kept-2``, ... when taken): the manifest's ``kept_aside`` maps
  the old names to the new, ``replace_dir.kept_aside`` too, and one line on stderr says so.
  No file the project did not write is ever replaced. Then the two directories are
  exchanged in one ``renameat2(RENAME_EXCHANGE)`` (two renames where the system lacks
  it) and the old one is deleted. Only the project's own files, as listed by its
  previous manifest, are ever dropped. On an exception the staging directory is
  deleted (or, with ``keep_on_error``, kept for a resuming rerun) and ``DIR`` is not
  touched. A killed run therefore leaves ``DIR`` complete, old or new.
* Staging directories are recognised by their name and the manifest inside (``state``
  ``"staging"`` with the writer's pid and host, ``"interrupted"``, or ``"trash"``);
  the next :class:`replace_dir` on the same ``DIR`` deletes those whose process is gone,
  or adopts one with the same ``resume_key`` (its ``resumed`` is then True). Other
  hidden directories are never touched.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import json
import math
import os
import re
import secrets
import shutil
import socket
import stat
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .formatting import shown_path

__all__ = ["MANIFEST_NAME", "atomic_path", "write_text_atomic", "write_json_atomic", "save_figure_atomic",
           "jsonable", "finite_or_none", "check_out_dir", "check_out_file", "read_manifest", "write_manifest",
           "replace_dir", "final_path", "config_dict", "remove_stale_temp_files", "in_progress"]

MANIFEST_NAME = ".tunnel-marl-manifest.json"
"""The manifest of a result (or staging) directory: who wrote it and which entries it owns."""
WRITTEN_BY = "tunnel-marl"
_TMP_INFIX = ".tmp-"
_STAGING_RE = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)-[0-9a-f]{8}$")
_TMP_FILE_RE = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)-[0-9a-f]{8}(\.[^.]*)?$")


# ---------------------------------------------------------------------------
# single files
# ---------------------------------------------------------------------------
def _tmp_name(path: Path) -> Path:
    """``.<name>.tmp-<pid>-<hex><suffix>`` beside ``path`` (the suffix kept: writers infer the format)."""
    return path.with_name(f".{path.name}{_TMP_INFIX}{os.getpid()}-{secrets.token_hex(4)}{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on a normal exit fsync it and ``os.replace`` it onto
    ``path``, on an exception remove it. The caller writes the file by any means."""
    path = Path(path)
    tmp = _tmp_name(path)
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically: the file is never seen half-written."""
    with atomic_path(path) as tmp, open(tmp, "x", encoding="utf-8", newline="") as fh:
        fh.write(text)


def finite_or_none(value: Any) -> float | None:
    """``value`` as a float for JSON: NaN and infinities (an undefined measure) become None."""
    value = float(value)
    return value if math.isfinite(value) else None


def jsonable(x: Any) -> Any:
    """``x`` with numpy arrays and scalars, tuples and non-finite floats (-> None) made JSON-ready."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return finite_or_none(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_json_atomic(path: str | os.PathLike[str], data: Any) -> None:
    """Write ``data`` as indented JSON (numpy types converted, NaN -> null), atomically."""
    write_text_atomic(path, json.dumps(jsonable(data), indent=1, allow_nan=False) + "\n")


def save_figure_atomic(fig: Any, path: str | os.PathLike[str], dpi: int = 120) -> None:
    """Save a matplotlib figure atomically (format from the suffix of ``path``), then close it."""
    import matplotlib.pyplot as plt

    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        plt.close(fig)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def in_progress(name: str) -> bool:
    """``name`` is that of a write under way: a temporary file of :func:`atomic_path` or a staging
    directory of :class:`replace_dir` (``.<name>.tmp-<pid>-<hex>[<suffix>]``)."""
    return _TMP_FILE_RE.match(name) is not None


def remove_stale_temp_files(directory: str | os.PathLike[str]) -> list[str]:
    """Delete the temporary files of :func:`atomic_path` in ``directory`` whose process is gone;
    returns their names. Nothing else is touched."""
    removed = []
    directory = Path(directory)
    if not directory.is_dir():
        return removed
    for p in directory.iterdir():
        m = _TMP_FILE_RE.match(p.name)
        if m and p.is_file() and not p.is_symlink() and not _pid_alive(int(m.group("pid"))):
            p.unlink(missing_ok=True)
            removed.append(p.name)
    return removed


# ---------------------------------------------------------------------------
# manifests and the --out check
# ---------------------------------------------------------------------------
def read_manifest(directory: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The manifest of ``directory`` if it has one written by tunnel-marl, else None."""
    try:
        data = json.loads((Path(directory) / MANIFEST_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("written_by") == WRITTEN_BY else None


def _nearest_existing(path: Path) -> Path:
    while not (path.exists() or path.is_symlink()) and path != path.parent:
        path = path.parent
    return path


def _probe(directory: Path, flag: str, text: str, file: bool = False) -> None:
    """``ValueError`` unless a new entry (a directory, or a file when ``file``) can be made in
    ``directory`` and removed again: what a run does there, tried before any work."""
    try:
        if file:
            fd, name = tempfile.mkstemp(prefix=".tunnel-marl-probe-", dir=directory)
            os.close(fd)
            os.unlink(name)
        else:
            Path(tempfile.mkdtemp(prefix=".tunnel-marl-probe-", dir=directory)).rmdir()
    except OSError as exc:
        raise ValueError(f"{flag} {text}: cannot write in {directory} ({exc.strerror or exc})") from None


def check_out_file(out: str | os.PathLike[str], flag: str = "--out") -> Path:
    """``out``, the file a command writes (atomically, :func:`atomic_path`), checked before any work.

    ``ValueError`` (``"<flag> <out>: <reason>"``) when ``out`` is empty, an existing directory,
    in a directory that does not exist, in one that accepts no new file (the temporary file is
    made there), or an existing file that cannot be replaced (opened for appending, which
    changes nothing). Nothing is left behind.
    """
    text = os.fspath(out)
    if not text.strip():
        raise ValueError(f"{flag} must name a file, got an empty string")
    path = Path(text)
    if path.is_dir():
        raise ValueError(f"{flag} {text}: is a directory; give a file name")
    if not path.parent.is_dir():
        raise ValueError(f"{flag} {text}: the directory {path.parent} does not exist")
    _probe(path.parent, flag, text, file=True)
    if path.exists():
        try:
            open(path, "ab").close()   # noqa: SIM115 (a probe: nothing is written)
        except OSError as exc:
            raise ValueError(f"{flag} {text}: cannot be replaced ({exc.strerror or exc})") from None
    return path


def check_out_dir(out: str | os.PathLike[str], kind: str, flag: str = "--out", replaced: bool = True) -> Path:
    """The absolute, symlink-resolved output directory ``out`` of a ``kind`` run, checked up front.

    ``ValueError`` (``"<flag> <out>: <reason>"``) when ``out`` is empty, an existing file,
    under a file, not writable (its nearest existing ancestor must accept a new entry, and
    so must ``out`` itself when it exists: the run writes, renames or deletes there),
    the current directory or one of its parents (a run would replace it, or mix its files
    into yours), a mount point (only when ``replaced``, i.e. the run goes through
    :class:`replace_dir` and replaces the directory as a whole), or a directory whose
    manifest says another kind of run wrote it. Nothing is created.
    """
    text = os.fspath(out)
    if not text.strip():
        raise ValueError(f"{flag} must name a directory, got an empty string")
    path = Path(os.path.realpath(text))
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {text}: exists and is not a directory")
    base = _nearest_existing(path.parent)
    if not base.is_dir():
        raise ValueError(f"{flag} {text}: {base} is a file, not a directory")
    if replaced and path.is_dir() and os.path.ismount(path):
        raise ValueError(f"{flag} {text}: is a mount point; give a directory inside it")
    cwd = Path(os.path.realpath(os.curdir))
    if path == cwd or path in cwd.parents:
        why = ("a run replaces its output directory as a whole" if replaced
               else "a run writes its files and folders there, beside yours")
        raise ValueError(f"{flag} {text}: is the current directory or one of its parents; give a "
                         f"subdirectory ({why})")
    _probe(base, flag, text)
    if path.is_dir():
        _probe(path, flag, text)
    manifest = read_manifest(path)
    if manifest is not None and manifest.get("kind") != kind:
        raise ValueError(f"{flag} {text}: holds the results of `tunnel-marl {manifest.get('kind')}`; "
                         f"give another directory for {kind}")
    return path


def config_dict(cfg: Any) -> dict[str, Any]:
    """``dataclasses.asdict(cfg)`` with ``out`` naming the final directory, not a staging one
    (:func:`final_path`), by its path relative to the repository (or the current directory;
    :func:`tunnel_marl.util.formatting.shown_path`): the config a run records beside its outputs,
    which names no path of the machine that ran it."""
    d = dataclasses.asdict(cfg)
    if "out" in d:
        d["out"] = shown_path(final_path(d["out"]))
    return d


def final_path(path: str | os.PathLike[str]) -> Path:
    """``path`` with every staging directory component replaced by the directory it will become
    (for messages and recorded configs written while a run is staged)."""
    parts = [m.group("name") if (m := _STAGING_RE.match(part)) else part for part in Path(path).parts]
    return Path(*parts) if parts else Path(path)


# ---------------------------------------------------------------------------
# directory swap
# ---------------------------------------------------------------------------
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap the directories ``a`` and ``b`` in one step; False when the system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _link_tree(src: Path, dst: Path) -> None:
    """``dst`` = ``src`` by hard links (symlinks recreated, directories recursed; a copy where a
    link fails): the user's entry survives the swap without being moved."""
    st = src.lstat()
    if stat.S_ISDIR(st.st_mode):
        dst.mkdir()
        for child in src.iterdir():
            _link_tree(child, dst / child.name)
        shutil.copystat(src, dst)
    elif stat.S_ISLNK(st.st_mode):
        os.symlink(os.readlink(src), dst)
    else:
        try:
            os.link(src, dst, follow_symlinks=False)
        except OSError:
            shutil.copy2(src, dst, follow_symlinks=False)


def _remove_marked(directory: Path) -> None:
    """Delete a staging (or swapped-out) directory, its manifest last, so that the remains of an
    interrupted deletion are still recognised."""
    if read_manifest(directory) is None:
        _write_manifest(directory, {"state": "trash"})
    for child in directory.iterdir():
        if child.name == MANIFEST_NAME:
            continue
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()
    (directory / MANIFEST_NAME).unlink(missing_ok=True)
    directory.rmdir()


def _write_manifest(directory: Path, fields: dict[str, Any]) -> None:
    from tunnel_marl._version import __version__

    write_text_atomic(directory / MANIFEST_NAME, json.dumps(
        {"written_by": WRITTEN_BY, "tunnel_marl_version": __version__, **fields}, indent=1) + "\n")


def write_manifest(directory: str | os.PathLike[str], kind: str, files: list[str]) -> None:
    """Mark ``directory`` as a complete ``kind`` result owning ``files`` (for runs that write in place,
    like ``train``, whose directory a later run resumes rather than replaces)."""
    _write_manifest(Path(directory), {"state": "complete", "kind": kind, "files": sorted(files)})


class replace_dir(contextlib.AbstractContextManager):  # noqa: N801 (used like a function)
    """A run's outputs written beside ``target`` and swapped into place as one step (module docstring).

    ``with replace_dir(out, "simulate") as tx:`` write into ``tx.path``. ``resume_key``
    lets a rerun adopt the staging directory an interrupted run with the same key left
    (``keep_on_error`` keeps it on an exception for that purpose).
    """

    def __init__(self, target: str | os.PathLike[str], kind: str, resume_key: str | None = None,
                 keep_on_error: bool = False) -> None:
        self.target = Path(os.path.realpath(os.fspath(target)))
        self.kind = kind
        self.resume_key = resume_key
        self.keep_on_error = keep_on_error
        self.resumed = False
        self.kept_aside: dict[str, str] = {}
        """After the swap: the user's entries of names the run wrote, old name -> the name kept under."""
        self.path = self.target.with_name(
            f".{self.target.name}{_TMP_INFIX}{os.getpid()}-{secrets.token_hex(4)}")

    def _marker(self, state: str) -> dict[str, Any]:
        return {"state": state, "kind": self.kind, "target": str(self.target), "pid": os.getpid(),
                "host": socket.gethostname(), "resume_key": self.resume_key}

    def __enter__(self) -> replace_dir:
        parent = self.target.parent
        parent.mkdir(parents=True, exist_ok=True)
        self._recover_fallback_swap()
        for sibling in sorted(parent.glob(f".{glob_escape(self.target.name)}{_TMP_INFIX}*")):
            self._clean_or_adopt(sibling)
        if not self.resumed:
            self.path.mkdir()
        _write_manifest(self.path, self._marker("staging"))
        return self

    def _clean_or_adopt(self, sibling: Path) -> None:
        m = _STAGING_RE.match(sibling.name)
        if m is None or m.group("name") != self.target.name or not sibling.is_dir() or sibling.is_symlink():
            return
        manifest = read_manifest(sibling)
        if manifest is None:   # not ours, or an interrupted deletion's empty remains
            with contextlib.suppress(OSError):
                sibling.rmdir()
            return
        state = manifest.get("state")
        live = (state == "staging" and manifest.get("host") == socket.gethostname()
                and _pid_alive(int(manifest.get("pid", 0))))
        if live or (state == "staging" and manifest.get("host") != socket.gethostname()):
            return   # another run is writing there
        if (not self.resumed and self.resume_key is not None and state in ("staging", "interrupted")
                and manifest.get("resume_key") == self.resume_key):
            os.rename(sibling, self.path)
            self.resumed = True
            return
        _remove_marked(sibling)

    def _recover_fallback_swap(self) -> None:
        """After a two-rename swap killed between its renames, put the old directory back."""
        if self.target.exists():
            return
        for old in self.target.parent.glob(f".{glob_escape(self.target.name)}.old-*"):
            manifest = read_manifest(old)
            if manifest is not None and manifest.get("state") == "complete":
                os.rename(old, self.target)
                return

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                self.commit()
            except BaseException:
                if self.path.is_dir():   # staging (or, after the swap, the previous run): not results
                    _remove_marked(self.path)
                raise
        elif self.keep_on_error and self.path.is_dir():
            _write_manifest(self.path, self._marker("interrupted"))
        elif self.path.is_dir():
            _remove_marked(self.path)
        return None

    def commit(self) -> None:
        """Write the manifest, carry the user's entries over (those of a name the run wrote kept
        aside under a new name) and swap the staging directory into place."""
        owned = sorted(p.name for p in self.path.iterdir() if p.name != MANIFEST_NAME)
        old = read_manifest(self.target) if self.target.is_dir() else None
        listed = set(old.get("files", [])) if old else set()
        entries = sorted(self.target.iterdir()) if self.target.is_dir() else []
        taken = {MANIFEST_NAME, *owned, *(entry.name for entry in entries)}
        carried, aside = [], {}
        for entry in entries:
            if entry.name in listed or (entry.name == MANIFEST_NAME and old is not None):
                continue   # the project's own: replaced
            name = entry.name
            if name in owned or name == MANIFEST_NAME:   # a name the run wrote: kept aside
                name = _aside_name(name, taken)
                taken.add(name)
                aside[entry.name] = name
            _link_tree(entry, self.path / name)
            carried.append(name)
        _write_manifest(self.path, {"state": "complete", "kind": self.kind, "files": owned,
                                    "kept_from_before": carried, "kept_aside": aside})
        if self.target.exists():
            self._swap()
        else:
            os.rename(self.path, self.target)
        self.kept_aside = aside
        if aside:
            pairs = [f"{a} -> {b}" for a, b in aside.items()]
            shown = ", ".join(pairs[:_SHOWN_ASIDE]) + (
                f", and {len(pairs) - _SHOWN_ASIDE} more (kept_aside in {MANIFEST_NAME})"
                if len(pairs) > _SHOWN_ASIDE else "")
            print(f"tunnel-marl: kept {len(pairs)} file(s) that tunnel-marl did not write in {self.target} "
                  f"under new names, as this run wrote files of those names: {shown}", file=sys.stderr)

    def _swap(self) -> None:
        """Exchange the staging directory and the existing target, then delete the previous run."""
        if not _exchange(self.path, self.target):
            old_dir = self.target.with_name(f".{self.target.name}.old-{os.getpid()}-{secrets.token_hex(4)}")
            os.rename(self.target, old_dir)
            os.rename(self.path, self.target)
            os.rename(old_dir, self.path)
        _remove_marked(self.path)   # now the previous directory


_SHOWN_ASIDE = 5
"""How many kept-aside names the line on stderr shows (the manifest lists them all)."""


def _aside_name(name: str, taken: set[str]) -> str:
    """``<stem>.kept<suffix>`` (``summary.json`` -> ``summary.kept.json``), or ``.kept-2``, ``.kept-3``, ...
    for the first not in ``taken``."""
    p = Path(name)
    stem, suffix = (p.stem, p.suffix) if p.suffix else (name, "")
    n = 1
    while (candidate := f"{stem}.kept{'' if n == 1 else f'-{n}'}{suffix}") in taken:
        n += 1
    return candidate


def glob_escape(name: str) -> str:
    """``name`` with glob metacharacters escaped."""
    return re.sub(r"([*?\[])", r"[\1]", name)
