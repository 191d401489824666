"""Model parameters: one frozen, validated value passed into every call.

Units: space in body lengths (BL), time in seconds of robot time, mass in grams.
Derived quantities are properties, never stored fields. Every field is
documented in ``docs/model.md`` with the paper passage it rests on.

Validation (``__post_init__``): each numeric field must lie in its range of
:data:`tunnel_marl.model.limits.PARAM_BOUNDS` (so every number of a run stays finite) and is
stored as a Python ``int`` or ``float`` (numpy scalars and 0-d arrays are converted;
bools, strings and floats for integer fields are refused); a trial has at most
:data:`tunnel_marl.model.limits.MAX_TICKS` ticks. A bad value raises :class:`ParamError`, a
``ValueError`` whose ``names`` are the fields it concerns. Nothing of size
``n_robots`` is built before ``n_robots`` has passed its bound.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from .limits import MAX_TICKS, PARAM_BOUNDS, count_of


@dataclass(frozen=True, kw_only=True)
class TunnelParams:
    """Parameters of the tunnel excavation model (units in each field's comment)."""

    n_robots: int = 3
    """Number of robots sharing the tunnel (1 to 1000)."""
    dt: float = 1.0
    """Length of one simulation tick, s."""
    trial_duration: float = 10800.0
    """Length of a trial, s (the paper's trials last 3 h)."""

    initial_length: float = 1.0
    """L0: tunnel length at the start of a trial, BL (paper §3)."""
    grams_per_bl: float = 300.0
    """Deposited mass that moves the face back by 1 BL, g (paper §3)."""
    fixed_length: float | None = None
    """If set, the tunnel keeps this length, BL, whatever is dug (Fig. 3A sweep)."""
    face_capacity: int = 1
    """How many robots can dig at the face at once."""

    speed_in: float = 0.289
    """Travel speed into the tunnel, BL/s."""
    speed_out: float = 0.289
    """Travel speed out of the tunnel, BL/s."""
    follow_gap: float = 0.483
    """Distance a robot keeps behind a robot moving the same way, BL (it touches only a stopped one)."""

    dig_time: float = 7.22
    """Mean duration of one grab attempt at the face, s (uniform on [0.5, 1.5] x mean)."""
    grab_success: float = 0.602
    """Probability that a grab attempt gets pellets; a failed grab is retried."""
    face_push: float = 0.636
    """Probability that each robot queued in contact behind a digger spoils its grab attempt."""
    load_mean: float = 18.07
    """Mean mass of pellets carried out per successful trip, g."""
    load_spread: float = 0.5
    """Relative half-width of the uniform load distribution (load in mean x [1 -/+ spread])."""

    exit_face_time: float = 24.44
    """Mean duration of the turning maneuver that leaves the face, s."""
    dump_time: float = 5.23
    """Mean duration of dumping the pellets in the bin at home, s."""
    exit_home_time: float = 8.63
    """Mean duration of the maneuver that leaves the deposit area, s."""
    turn_time: float = 2.96
    """Mean duration of the turn-around when a robot gives up in the tunnel, s."""
    rest_time: float = 60.0
    """T_r: time spent in the resting bay after deciding to rest, s (paper Alg. 1)."""

    contact_time: float = 3.83
    """Mean head-on attempt of two robots alone, s (ends each tick with probability 1 - exp(-dt / mean))."""
    pass_success: float = 0.574
    """Probability that a head-on maneuver attempt lets the robots pass; else it is retried."""
    jam_exponent: float = 1.163
    """Jam cost: an attempt in a cluster of n robots takes (n - 1)^jam_exponent times longer (>= 0)."""
    collision_time: float = 0.0
    """Mean collision maneuver, s: a robot whose contact starts stalls (at the face: pauses) 0.5-1.5 x it."""
    drop_prob: float = 0.0
    """Probability that a loaded robot loses its pellets in one head-on maneuver attempt (off by default)."""
    one_decision_per_contact: bool = True
    """Ask a robot going in once per contact (P_r per collision event), not after each failed attempt."""
    speed_spread: float = 0.092
    """Hardware spread of the robots' speeds: robot i moves at speed x (1 + spread x (2i/(N-1) - 1))."""

    wall_rate_move: float = 0.01
    """Rate of robot-wall contacts while travelling, 1/s."""
    wall_rate_maneuver: float = 0.2
    """Rate of robot-wall contacts while maneuvering (turning, head-on, exit face), 1/s."""
    odometry_noise: float = 0.05
    """Relative standard deviation of the odometry error on each tick's travel."""
    slip_noise: float = 0.15
    """Standard deviation of the odometry error added by one wall contact (wheel slip), BL."""

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "one_decision_per_contact":
                continue
            if f.name == "fixed_length" and self.fixed_length is None:
                continue
            value = _as_int(f.name, getattr(self, f.name)) if f.name in INT_FIELDS \
                else _as_real(f.name, getattr(self, f.name))
            bound = PARAM_BOUNDS[f.name]
            if not bound.contains(value):
                shown = value if f.name in INT_FIELDS else f"{value:g}"
                raise ParamError(f"{f.name} must be in {bound}, got {shown}", f.name)
            object.__setattr__(self, f.name, value)   # numpy scalars and 0-d arrays become Python numbers
        if not isinstance(self.one_decision_per_contact, (bool, np.bool_)):
            raise ParamError(f"one_decision_per_contact must be True or False, "
                             f"got {self.one_decision_per_contact!r}", "one_decision_per_contact")
        object.__setattr__(self, "one_decision_per_contact", bool(self.one_decision_per_contact))
        if self.dt > self.trial_duration:
            raise ParamError(f"dt ({self.dt:g} s) must not exceed trial_duration ({self.trial_duration:g} s)",
                             "dt", "trial_duration")
        ticks = count_of(self.trial_duration, self.dt)
        if ticks > MAX_TICKS:
            raise ParamError(f"trial_duration {self.trial_duration:g} s at dt {self.dt:g} s is "
                             f"{ticks:.3g} ticks per trial, more than the limit of {MAX_TICKS}; "
                             "raise dt or shorten the trial",
                             "trial_duration", "dt")
        fastest = max(self.speed_in, self.speed_out) * self.max_speed_factor
        if fastest * self.dt > 0.5:
            raise ParamError(
                f"speed x dt must be <= 0.5 BL per tick for the fastest robot "
                f"(got {fastest * self.dt:g}); lower dt, the speeds or speed_spread",
                "speed_in", "speed_out", "dt", "speed_spread")

    # ---- derived values -------------------------------------------------
    @property
    def max_ticks(self) -> int:
        """Number of ticks in a trial."""
        return count_of(self.trial_duration, self.dt)

    @property
    def max_speed_factor(self) -> float:
        """The largest of :attr:`speed_factors` (1 + speed_spread with two robots or more)."""
        return 1.0 if self.n_robots == 1 else 1.0 + self.speed_spread

    @property
    def speed_factors(self) -> tuple[float, ...]:
        """Each robot's speed relative to speed_in / speed_out (1 for all when speed_spread = 0)."""
        n = self.n_robots
        if n == 1 or self.speed_spread == 0.0:
            return (1.0,) * n
        return tuple(1.0 + self.speed_spread * (2.0 * i / (n - 1) - 1.0) for i in range(n))

    @property
    def growing(self) -> bool:
        """True when the tunnel grows with the deposited mass."""
        return self.fixed_length is None

    @property
    def start_length(self) -> float:
        """Tunnel length at t = 0, BL."""
        return self.initial_length if self.fixed_length is None else float(self.fixed_length)

    # ---- construction helpers -------------------------------------------
    def replace(self, **changes: Any) -> TunnelParams:
        """A copy with some fields changed (validated); unknown names raise ValueError."""
        return make_params(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in fields(TunnelParams))


def make_params(base: TunnelParams | None = None, **changes: Any) -> TunnelParams:
    """Build parameters from keyword overrides, with a clear error for unknown names."""
    unknown = sorted(set(changes) - set(PARAM_NAMES))
    if unknown:
        raise ValueError(
            f"unknown parameter(s) {', '.join(unknown)}; allowed: {', '.join(PARAM_NAMES)}")
    base = base or TunnelParams()
    return dataclasses.replace(base, **changes)


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """Parse ``name=value`` strings (from the command line) into typed overrides.

    Integer fields need an integer literal, the others a number (or ``none`` for an
    optional one); a name given twice is an error, as for ``--policy-arg``.
    """
    types = {f.name: str(f.type) for f in fields(TunnelParams)}
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"parameter override {item!r} must look like name=value")
        name, _, raw = item.partition("=")
        name, raw = name.strip(), raw.strip()
        if name not in types:
            raise ValueError(f"unknown parameter {name!r}; allowed: {', '.join(PARAM_NAMES)}")
        if name in out:
            raise ValueError(f"parameter {name} is given twice")
        kind = types[name]
        if kind.startswith("bool"):
            out[name] = _parse_bool(name, raw)
        elif raw.lower() in ("none", "null") and "None" in kind:
            out[name] = None
        elif name in INT_FIELDS:
            try:
                out[name] = int(raw)
            except ValueError:
                raise ValueError(f"parameter {name} needs an integer, got {raw!r}") from None
        else:
            try:
                out[name] = float(raw)
            except ValueError:
                raise ValueError(f"parameter {name} needs a number, got {raw!r}") from None
    return out


def _parse_bool(name: str, raw: str) -> bool:
    words = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
    if raw.lower() not in words:
        raise ValueError(f"parameter {name} needs true or false, got {raw!r}")
    return words[raw.lower()]


def params_from_mapping(data: Mapping[str, Any]) -> TunnelParams:
    """Rebuild parameters from a dict such as the one stored in summary.json."""
    return make_params(None, **dict(data))


class ParamError(ValueError):
    """A bad parameter value; ``names`` are the fields the message (which starts with the first) is about."""

    def __init__(self, message: str, *names: str) -> None:
        super().__init__(message)
        self.names = names


INT_FIELDS: tuple[str, ...] = ("n_robots", "face_capacity")
"""Fields that take integers; the other numeric fields take real numbers."""


def _as_int(name: str, v: Any) -> int:
    """``v`` as a Python int (ints, numpy integers, 0-d integer arrays); ParamError otherwise."""
    if isinstance(v, np.ndarray) and v.shape == () and np.issubdtype(v.dtype, np.integer):
        v = v[()]
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise ParamError(f"{name} must be an integer, got {v!r}", name)
    return int(v)


def _as_real(name: str, v: Any) -> float:
    """``v`` as a finite Python float (ints, floats, numpy numbers, 0-d arrays); ParamError otherwise."""
    if isinstance(v, np.ndarray) and v.shape == () and (np.issubdtype(v.dtype, np.integer)
                                                        or np.issubdtype(v.dtype, np.floating)):
        v = v[()]
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ParamError(f"{name} must be a number, got {v!r}", name)
    v = float(v)
    if not math.isfinite(v):
        raise ParamError(f"{name} must be finite, got {v}", name)
    return v
