"""Model parameters from overrides and from dedicated options: the one builder that the command
line (``--param`` with ``--robots``, ``--hours``, ``--fixed-length``), the figure scripts
(``params`` with ``robots``, ``hours``), the training recipes (``param_overrides`` with
``n_robots``) and the env adapters (keyword arguments beside their own options) share.

Contract: :func:`params_from_overrides` applies ``overrides`` (field name -> value), then
the fields ``set_by`` dedicated options, then ``defaults`` for fields neither sets, to
``base`` (the model's defaults when None; anything but a ``TunnelParams`` is an error). An
option and an override that give one field two different values are an error rather than
a silent choice; a bad value of a field set by an option is reported under the option's
name (``--robots must be ...``), so a user reads the flag they typed. ``options`` names the
caller's own keyword options in the error for an unknown name (an adapter's
``event_driven``, ``reward``, ...). :func:`flag_options` is the ``set_by`` of the command
line's dedicated flags.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from ..util.units import SECONDS_PER_HOUR
from .limits import PARAM_BOUNDS
from .params import PARAM_NAMES, ParamError, TunnelParams, make_params

__all__ = ["MAX_HOURS", "flag_options", "option", "params_from_overrides"]

MAX_HOURS = PARAM_BOUNDS["trial_duration"].high / SECONDS_PER_HOUR
"""Largest ``--hours`` (the bound of trial_duration, :data:`tunnel_marl.model.limits.PARAM_BOUNDS`)."""

Option = tuple[str, Any, str]
"""(the option's name, the field value it sets, the value as the user typed it)."""


def option(label: str, value: Any, typed: Any = None) -> Option:
    """One entry of ``set_by``: option ``label`` sets its field to ``value`` (``typed``, shown in
    messages, defaults to ``value``: pass the hours for an option that sets seconds)."""
    shown = value if typed is None else typed
    return (label, value, f"{shown:g}" if isinstance(shown, float) else str(shown))


def flag_options(robots: int | None = None, hours: float | None = None,
                 fixed_length: float | None = None) -> dict[str, Option]:
    """The ``set_by`` of the flags ``--robots`` (n_robots), ``--hours`` (trial_duration, checked to lie
    in (0, :data:`MAX_HOURS`]) and ``--fixed-length`` (fixed_length) that were given (not None)."""
    set_by: dict[str, Option] = {}
    if robots is not None:
        set_by["n_robots"] = option("--robots", robots)
    if hours is not None:
        if not (math.isfinite(hours) and 0 < hours <= MAX_HOURS):
            raise ValueError(f"--hours must be in (0, {MAX_HOURS:g}] h, got {hours:g}")
        set_by["trial_duration"] = option("--hours", hours * SECONDS_PER_HOUR, float(hours))
    if fixed_length is not None:
        set_by["fixed_length"] = option("--fixed-length", fixed_length, float(fixed_length))
    return set_by


def params_from_overrides(overrides: Mapping[str, Any] | None = None, *,
                          set_by: Mapping[str, Option] | None = None,
                          defaults: Mapping[str, Any] | None = None,
                          base: TunnelParams | None = None, options: str | None = None) -> TunnelParams:
    """``base`` with ``overrides``, the fields ``set_by`` options and ``defaults`` (module docstring).

    ``ValueError`` for an unknown field (naming ``options`` beside the model parameters when
    given), a ``base`` that is not a ``TunnelParams``, an option that disagrees with an override,
    or a bad value (:class:`~tunnel_marl.model.params.ParamError`, renamed after the option that set it).
    """
    changes = dict(overrides or {})
    unknown = sorted(set(changes) - set(PARAM_NAMES))
    if unknown and options is not None:
        raise ValueError(f"unknown argument(s) {', '.join(unknown)}; allowed: {options} "
                         f"and model parameters {', '.join(PARAM_NAMES)}")
    if base is not None and not isinstance(base, TunnelParams):
        raise ValueError(f"params must be a TunnelParams, got {type(base).__name__}")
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
