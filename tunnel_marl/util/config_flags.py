"""Command-line flags built from a config dataclass: the one builder behind the figure scripts'
flags, the training recipes' flags and the ``benchmark`` and ``train`` commands.

Contract
--------
:func:`add_config_flags` adds one flag per field of a dataclass to an ``argparse`` parser:
``--field-name VALUE`` for ``int``, ``float`` and ``str`` fields (and their optional forms),
``--field/--no-field`` for booleans, ``--field V1 V2 ...`` for tuples, each with the field's
docstring (:func:`tunnel_marl.util.dataclass_docs.field_docs`) and its default as help. A
field the default rule does not fit (a dict of overrides, a tuple typed as ``64,64``, a flag
of another name) takes a :class:`Flag`; fields without a rule or a :class:`Flag` get no flag.
Every flag defaults to ``argparse.SUPPRESS``, so only the flags given appear in the parsed
namespace and a config keeps its own defaults for the rest. :func:`parse_config` parses a
command line into the dataclass, with ``--quick`` starting from ``config_cls.quick()`` when
the class has one; a value a converter refuses is a usage error (:func:`usage_error`: one
line ``<prog>: error: <message>`` on stderr, exit status 2, as the ``tunnel-marl`` command).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NoReturn, TypeVar

from .dataclass_docs import field_docs

__all__ = ["Flag", "add_config_flags", "default_text", "given_flags", "parse_config", "usage_error"]

C = TypeVar("C")
_SCALARS = (int, float, str)


@dataclass(frozen=True)
class Flag:
    """How one field is given on the command line when the default rule does not fit it."""

    names: tuple[str, ...]
    """The flag and its aliases, e.g. ``("--n-robots", "--robots")``."""
    options: Mapping[str, Any] = field(default_factory=dict)
    """Further ``add_argument`` keywords (``action``, ``type``, ``metavar``, ``required`` ...)."""
    convert: Callable[[Any], Any] | None = None
    """Applied to the parsed value (e.g. ``name=value`` items into a dict); may raise ValueError."""
    help: str | None = None
    """Help text; default: the field's docstring."""


def _scalar(hint: Any) -> type | None:
    """``int``, ``float`` or ``str`` for a field of that type or its optional form, else None."""
    if hint in _SCALARS:
        return hint
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and args[0] in _SCALARS:
            return args[0]
    return None


def default_text(f: dataclasses.Field) -> str:
    """`` (default V)`` of a field with a plain default (tuples shown as ``64 64``), else ``""``."""
    if f.default is dataclasses.MISSING:
        return ""
    value = f.default
    if isinstance(value, tuple):
        value = " ".join(map(str, value))
    return f" (default {value:g})" if isinstance(value, float) else f" (default {value})"


def add_config_flags(parser: Any, config_cls: type, special: Mapping[str, Flag] | None = None,
                     only: Collection[str] | None = None,
                     helps: Mapping[str, str] | None = None) -> dict[str, Callable[[Any], Any]]:
    """Add the flags of ``config_cls``'s fields (``only`` these, when given) to ``parser`` (an
    ``argparse`` parser or argument group); returns the converters of the fields that have one
    (module docstring). ``helps`` replaces the help (docstring and default) of the fields it names."""
    hints = typing.get_type_hints(config_cls)
    docs = field_docs(config_cls)
    special = dict(special or {})
    helps = dict(helps or {})
    converters: dict[str, Callable[[Any], Any]] = {}
    for f in dataclasses.fields(config_cls):
        name = f.name
        if only is not None and name not in only:
            continue
        doc = helps.get(name, docs.get(name, "")).replace("%", "%%")
        hint = hints[name]
        spec = special.get(name)
        if spec is not None:
            parser.add_argument(*spec.names, dest=name, default=argparse.SUPPRESS,
                                help=doc if spec.help is None else spec.help, **dict(spec.options))
            if spec.convert is not None:
                converters[name] = spec.convert
            continue
        flag = "--" + name.replace("_", "-")
        help_ = doc if name in helps else doc + default_text(f)
        if hint is bool:
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction,
                                default=argparse.SUPPRESS, help=help_)
        elif typing.get_origin(hint) is tuple and typing.get_args(hint):
            parser.add_argument(flag, dest=name, nargs="+", type=typing.get_args(hint)[0],
                                default=argparse.SUPPRESS, help=help_)
            converters[name] = tuple
        elif (kind := _scalar(hint)) is not None:
            parser.add_argument(flag, dest=name, type=kind, default=argparse.SUPPRESS, help=help_)
    return converters


def given_flags(namespace: argparse.Namespace | Mapping[str, Any], converters: Mapping[str, Callable],
                names: Collection[str] | None = None) -> dict[str, Any]:
    """The fields given on the command line (``names`` only, when given), converted."""
    ns = vars(namespace) if isinstance(namespace, argparse.Namespace) else dict(namespace)
    return {k: converters.get(k, _same)(v) for k, v in ns.items() if names is None or k in names}


def _same(v: Any) -> Any:
    return v


def usage_error(prog: str, message: str) -> NoReturn:
    """Print ``<prog>: error: <message>`` as one line to stderr and exit with status 2 (a bad input)."""
    print(f"{prog}: error: {' '.join(message.split())}", file=sys.stderr)
    raise SystemExit(2)


def parse_config(config_cls: type[C], argv: Sequence[str] | None = None, description: str | None = None,
                 special: Mapping[str, Flag] | None = None,
                 start: Callable[[bool, dict[str, Any]], C] | None = None) -> C:
    """A ``config_cls`` from the command line ``argv`` (default ``sys.argv[1:]``).

    ``start(quick, given)`` builds the config from the flags given; by default
    ``dataclasses.replace(config_cls.quick() if quick else config_cls(), **given)``. A
    converter's ValueError is a usage error (:func:`usage_error`).
    """
    text = (description or config_cls.__doc__ or "").strip().splitlines()
    p = argparse.ArgumentParser(description=text[0] if text else None)
    converters = add_config_flags(p, config_cls, special)
    if callable(getattr(config_cls, "quick", None)):
        p.add_argument("--quick", action="store_true", help="smoke run of a few seconds (Config.quick())")
    ns = vars(p.parse_args(None if argv is None else list(argv)))
    quick = bool(ns.pop("quick", False))
    try:
        given = given_flags(ns, converters)
    except ValueError as e:
        usage_error(p.prog, str(e))
    if start is not None:
        return start(quick, given)
    base = config_cls.quick() if quick else config_cls()  # type: ignore[attr-defined]
    return dataclasses.replace(base, **given)  # type: ignore[type-var]
