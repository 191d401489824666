"""The model described in words, for ``tunnel-marl info``: every parameter (value, range, meaning),
the sizes a run may take, the observation table, the actions at each decision point and the modes.

Everything is read from the tables where it is defined (the parameters' field docstrings, the
bounds of :mod:`tunnel_marl.model.limits`, the observation table and the described enums of
:mod:`tunnel_marl.model.spaces`); nothing here is a second copy of a meaning.
"""

from __future__ import annotations

import inspect
from typing import Any

from .._version import __version__
from ..util.dataclass_docs import field_docs
from .limits import MEMORY_FRACTION, PARAM_BOUNDS, SIZE_LIMITS
from .params import PARAM_NAMES, TunnelParams
from .spaces import ACTION_MEANINGS, N_ACTIONS, OBS, OBS_DIM, OBS_FIELDS, Action, Decision, Mode

__all__ = ["format_info"]


def _fmt_value(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def format_info(params: TunnelParams, prog: str = "tunnel-marl") -> str:
    """The description of the model with ``params``, as ``tunnel-marl info`` prints it."""
    docs = field_docs(TunnelParams)
    lines = [f"{prog} {__version__}", "",
             "Parameters (TunnelParams; change with --param NAME=VALUE): value, allowed range, meaning"]
    values = params.to_dict()
    width = max(len(n) for n in PARAM_NAMES)
    vwidth = max(len(_fmt_value(v)) for v in values.values())
    allowed = {name: str(PARAM_BOUNDS.get(name, "True/False")) for name in PARAM_NAMES}
    awidth = max(len(a) for a in allowed.values())
    for name in PARAM_NAMES:
        lines.append(f"  {name.ljust(width)}  {_fmt_value(values[name]).ljust(vwidth)}  "
                     f"{allowed[name].ljust(awidth)}  {docs.get(name, '')}")
    lines += ["", "Sizes (tunnel_marl.model.limits; a run may also use at most "
              f"{MEMORY_FRACTION:g} of the available memory)"]
    lines += [f"  {name.ljust(width)}  <= {limit:<{vwidth + awidth - 1}}  {meaning}"
              for name, (limit, meaning) in SIZE_LIMITS.items()]
    lines += ["", "Derived"]
    for name in ("max_ticks", "growing", "start_length"):
        doc = inspect.getdoc(getattr(TunnelParams, name)) or ""
        lines.append(f"  {name.ljust(width)}  {_fmt_value(getattr(params, name)).ljust(vwidth)}  {doc}")

    lines += ["", f"Observation per robot: {OBS_DIM} float32 values (spaces.OBS_FIELDS)"]
    rows = [("index", "name", "range", "meaning")]
    for f in OBS_FIELDS:
        s = OBS[f.name]
        index = str(s.start) if f.width == 1 else f"{s.start}-{s.stop - 1}"
        rows.append((index, f.name, f"[{f.low:g}, {f.high:g}]", f.meaning))
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    lines += [f"  {a.ljust(w[0])}  {b.ljust(w[1])}  {c.ljust(w[2])}  {d}" for a, b, c, d in rows]

    lines += ["", f"Actions: Discrete({N_ACTIONS}), read only where a decision is pending"]
    lines += [f"  {int(a)} = {a.name}" for a in Action]
    for dec in Decision:
        if dec not in ACTION_MEANINGS:
            lines.append(f"  decision {dec.name} ({int(dec)}): {dec.description} (action mask [1, 0]: "
                         "send GO)")
            continue
        lines.append(f"  decision {dec.name} ({int(dec)}): {dec.description}")
        for a in Action:
            lines.append(f"    {a.name} ({int(a)}): {ACTION_MEANINGS[dec][a]}")

    mwidth = max(len(m.name) for m in Mode)
    lines += ["", "Modes (spaces.Mode)"]
    lines += [f"  {int(m)}  {m.name.ljust(mwidth)}  {m.description}" for m in Mode]
    return "\n".join(lines)
