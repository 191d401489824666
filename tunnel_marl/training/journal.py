"""The journal of a training run: what the run saved and with which settings, so that a rerun
resumes only that.

Contract
--------
* ``out/journal.json`` (:data:`JOURNAL_NAME`, written atomically) holds the run's recipe,
  its settings (the config minus the fields a resume may change, which the config class
  names in ``RESUME_MAY_DIFFER``), the sha256 :func:`digest` of every checkpoint and model
  the run saved (``saved``: path relative to ``out`` -> digests, the last
  :data:`KEEP_DIGESTS` of a path that is rewritten), and ``finished``: the timesteps (or
  iterations) at which the run last wrote all its final files, None while it trains. A
  digest is recorded before the file is moved into place, so that a run killed in between
  leaves nothing unrecorded behind.
* :func:`digest` of a file is the sha256 of its bytes; of a directory, the sha256 of the
  sorted list of its files' relative paths and digests (the manifest of
  :mod:`tunnel_marl.util.outputs` left out: it is written after the digest).
* :func:`check_recipe` refuses a run into a directory whose journal is another recipe's, resumed
  or not. :func:`check_resume` runs before anything of ``out`` is loaded. Without ``trust`` it
  raises a one-line ``ValueError`` naming the file when a checkpoint to resume is not
  recorded (no journal, an unknown file) or does not match its recorded digest
  (tampered with); with ``trust`` it records them instead (the user vouches for them).
  Either way it refuses a run of another recipe, a run trained on another environment version
  (``env_version``, recorded by journals since they hold it) and a resume whose settings
  differ from the run's, naming each differing setting with both values. It writes nothing: the
  caller writes the journal once the rest of its input is checked.
* The digests tell what the run wrote from what it did not; they are no protection against
  someone who crafts a whole run directory, journal included. That is the job of the loads
  themselves, which unpickle no code unless trusted (the drivers' docstrings).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .._version import ENV_VERSION, require_env_version
from ..util.outputs import MANIFEST_NAME, jsonable, write_json_atomic

__all__ = ["JOURNAL_NAME", "KEEP_DIGESTS", "RunJournal", "check_recipe", "check_resume", "digest",
           "recorded_config", "run_settings"]

JOURNAL_NAME = "journal.json"
"""The journal's file name in a training run's output directory."""
KEEP_DIGESTS = 2
"""Digests kept per path: a checkpoint directory rewritten in place is recorded before it is swapped
in, so the previous one must still count until the swap is done."""
TRUST_HINT = "pass --trust-model (trust_model=True) to resume it anyway, which runs code stored in it, " \
             "only if you trust it"


def digest(path: str | Path) -> str:
    """sha256 (hex) of the file at ``path``, or of a directory's files (module docstring)."""
    p = Path(path)
    h = hashlib.sha256()
    if p.is_dir():
        for f in sorted(q for q in p.rglob("*") if q.is_file() and q.name != MANIFEST_NAME):
            h.update(f"{f.relative_to(p).as_posix()}\0{digest(f)}\n".encode())
        return h.hexdigest()
    with p.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def run_settings(cfg: Any, values: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The settings of the config ``cfg`` a resume must keep: every field but its class's
    ``RESUME_MAY_DIFFER``, as JSON values (tuples as lists), so that a recorded and a current
    config compare equal. ``values``: those of a recorded config (``config.json``) instead of ``cfg``'s."""
    skip = set(getattr(cfg, "RESUME_MAY_DIFFER", ()))
    values = asdict(cfg) if values is None else values
    return json.loads(json.dumps(jsonable({k: v for k, v in values.items() if k not in skip})))


@dataclass
class RunJournal:
    """The journal of the run in ``out`` (module docstring)."""

    out: Path
    """The run's output directory."""
    recipe: str
    """The recipe (algorithm) that trains the run."""
    settings: dict[str, Any]
    """:func:`run_settings` of the run's config."""
    saved: dict[str, list[str]] = field(default_factory=dict)
    """Path relative to ``out`` -> the digests recorded for it, oldest first."""
    finished: int | None = None
    """Timesteps (iterations) at which all the final files were last written; None while training."""
    env_version: int | None = ENV_VERSION
    """The environment version the run trains on (None: a journal written before journals held it)."""

    @property
    def path(self) -> Path:
        """``out/journal.json``."""
        return self.out / JOURNAL_NAME

    @classmethod
    def read(cls, out: str | Path) -> RunJournal | None:
        """The journal of ``out``, None if it has none; ValueError if it is not one."""
        path = Path(out) / JOURNAL_NAME
        if not path.is_file():
            return None
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            journal = cls(Path(out), str(data["recipe"]), dict(data["settings"]),
                          {str(k): [str(d) for d in v] for k, v in dict(data["saved"]).items()},
                          None if data.get("finished") is None else int(data["finished"]),
                          None if data.get("env_version") is None else int(data["env_version"]))
        except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
            raise ValueError(f"{path} is not the journal of a training run ({type(exc).__name__}: "
                             f"{' '.join(str(exc).split())[:200]})") from None
        return journal

    @classmethod
    def start(cls, out: str | Path, recipe: str, settings: Mapping[str, Any]) -> RunJournal:
        """A new journal for a fresh run in ``out``, written (it replaces any earlier one)."""
        journal = cls(Path(out), recipe, dict(settings))
        journal.write()
        return journal

    def write(self) -> None:
        """Write the journal atomically."""
        write_json_atomic(self.path, {"recipe": self.recipe, "settings": self.settings, "saved": self.saved,
                                      "finished": self.finished, "env_version": self.env_version})

    def record(self, rel: str, path: str | Path) -> None:
        """Record the digest of the file or directory ``path`` as what the run saved at ``rel``; written."""
        new = digest(path)
        self.saved[rel] = ([d for d in self.saved.get(rel, []) if d != new] + [new])[-KEEP_DIGESTS:]
        self.write()

    def set_finished(self, steps: int | None) -> None:
        """Record that all the final files were written at ``steps`` (None: not yet); written."""
        if self.finished != steps:
            self.finished = steps
            self.write()

    def check_saved(self, rel: str, where: str = "--out") -> None:
        """ValueError (``where`` names the directory) unless ``out/rel`` is a file (or directory) the run
        recorded, unchanged."""
        recorded = self.saved.get(rel)
        if not recorded:
            raise ValueError(f"{where}: {rel} was not recorded by this run; {TRUST_HINT}")
        if digest(self.out / rel) not in recorded:
            raise ValueError(f"{where}: {rel} does not match the sha256 the run recorded when it saved it "
                             f"(changed since); {TRUST_HINT}")


def recorded_config(out: Path, key: str | None = None) -> dict[str, Any] | None:
    """The config that ``out/config.json`` records (its entry ``key``, or the whole file), None if there
    is no readable one: the settings of a run from before journals, for a trusted resume."""
    try:
        config = json.loads((Path(out) / "config.json").read_text(encoding="utf-8"))
        config = config if key is None else config.get(key)
    except (OSError, ValueError, AttributeError):
        return None
    return config if isinstance(config, dict) else None


def _differences(recorded: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    names = sorted(set(recorded) | set(current))
    missing = "(none)"
    return [f"{n} {json.dumps(current.get(n, missing))} (the run: {json.dumps(recorded.get(n, missing))})"
            for n in names if recorded.get(n, missing) != current.get(n, missing)]


def check_recipe(out: Path, recipe: str, cfg: Any, flag: str = "--out") -> RunJournal | None:
    """The journal of ``out`` (None if it has none); ValueError when it is the journal of a run of
    another recipe, which a run of ``recipe`` must neither resume nor overwrite (even one without
    checkpoints of its kind: an RLlib run has no ``checkpoints/``, an SB3 run no ``checkpoint/``)."""
    journal = RunJournal.read(out)
    if journal is not None and journal.recipe != recipe:
        raise ValueError(f"{flag} {cfg.out}: holds a run trained with {journal.recipe}, not {recipe}: "
                         f"use another {flag} directory or the matching recipe")
    return journal


def check_resume(out: Path, recipe: str, cfg: Any, resumed: Iterable[Path],
                 legacy: Mapping[str, Any] | None = None, flag: str = "--out") -> RunJournal:
    """The journal of the run in ``out`` that a resume of ``resumed`` (its checkpoints) with the
    config ``cfg`` continues, once every check of the module docstring has passed; nothing is
    loaded before. ``cfg.trust_model`` is the trust; ``legacy`` the recorded config of a run
    without a journal (its ``config.json``), whose settings a trusted resume must keep. The
    digests a trusted resume adopts are in the returned journal, which is not written here.
    """
    trust = bool(cfg.trust_model)
    where = f"{flag} {cfg.out}"
    settings = run_settings(cfg)
    journal = check_recipe(out, recipe, cfg, flag)
    rels = [p.relative_to(out).as_posix() for p in resumed]
    if journal is None:
        if not trust:
            raise ValueError(f"{where}: {rels[-1]} was not recorded by this run (no {JOURNAL_NAME}: "
                             f"written by another program or an older version); {TRUST_HINT}")
        journal = RunJournal(out, recipe, settings if legacy is None else run_settings(cfg, legacy))
    require_env_version(journal.env_version, f"{where}: holds a run trained",
                        f"a resume would train one model on two; give another {flag} directory",
                        unrecorded_ok=True)
    journal.env_version = ENV_VERSION   # a journal from before journals held the version adopts it
    differ = _differences(journal.settings, settings)
    if differ:
        allowed = ", ".join(sorted(getattr(cfg, "RESUME_MAY_DIFFER", ())))
        raise ValueError(f"{where}: a resume must keep the run's settings (only {allowed} may change), "
                         f"but here {'; '.join(differ)}: give another {flag} directory for other settings")
    for rel in rels:
        if trust:
            journal.saved[rel] = [digest(out / rel)]
        else:
            journal.check_saved(rel, where)
    return journal
