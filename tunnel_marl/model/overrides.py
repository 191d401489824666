"""Model parameters from overrides and from dedicated options: the one builder that the command
line (``--param`` with ``--robots``, ``--hours``, ``--fixed-length``), the figure scripts
(``params`` with ``robots``, ``hours``) and the training recipes (``param_overrides`` with
``n_robots``) share.

Contract: :func:`params_from_overrides` applies ``overrides`` (field name -> value), then
the fields ``set_by`` dedicated options, then ``defaults`` for fields neither sets, to
``base`` (the model's defaults when None). An option and an override that give one field
two different values are an error rather than a silent choice; a bad value of a field set
by an option is reported under the option's name (``--robots must be ...``), so a user
reads the flag they typed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .params import ParamError, TunnelParams, make_params

__all__ = ["params_from_overrides", "option"]

Option = tuple[str, Any, str]
"""(the option's name, the field value it sets, the value as the user typed it)."""


def option(label: str, value: Any, typed: Any = None) -> Option:
    """One entry of ``set_by``: option ``label`` sets its field to ``value`` (``typed``, shown in
    messages, defaults to ``value``: pass the hours for an option that sets seconds)."""
    shown = value if typed is None else typed
    return (label, value, f"{shown:g}" if isinstance(shown, float) else str(shown))


def params_from_overrides(overrides: Mapping[str, Any] | None = None, *,
                          set_by: Mapping[str, Option] | None = None,
                          defaults: Mapping[str, Any] | None = None,
                          base: TunnelParams | None = None) -> TunnelParams:
    """``base`` with ``overrides``, the fields ``set_by`` options and ``defaults`` (module docstring).

    ``ValueError`` for an unknown field, an option that disagrees with an override, or a bad
    value (:class:`~tunnel_marl.model.params.ParamError`, renamed after the option that set it).
    """
    changes = dict(overrides or {})
    set_by = dict(set_by or {})
    for name, (label, value, _) in set_by.items():
        if name in changes and changes[name] != value:
            raise ValueError(f"{label} and --param {name}={changes[name]} disagree; give only one")
        changes[name] = value
    for name, value in (defaults or {}).items():
        changes.setdefault(name, value)
    try:
        return make_params(base, **changes)
    except ParamError as exc:
        named = [n for n in exc.names if n in set_by]
        if not named:
            raise
        label, _, typed = set_by[named[0]]
        text = str(exc)
        if exc.names == (named[0],):   # "n_robots must be ..." -> "--robots must be ..."
            raise ValueError(label + text[len(named[0]):]) from None
        raise ValueError(f"{label} {typed}: {text}") from None
