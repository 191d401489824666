"""Model parameters: one frozen, validated value passed into every call.

Units: space in body lengths (BL), time in seconds of robot time, mass in grams.
Derived quantities are properties, never stored fields. Every field is
documented in ``docs/model.md`` with the paper passage it rests on.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any


@dataclass(frozen=True, kw_only=True)
class TunnelParams:
    """Parameters of the tunnel excavation model (units in each field's comment)."""

    n_robots: int = 3
    """Number of robots sharing the tunnel (>= 1)."""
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

    speed_in: float = 0.175
    """Travel speed into the tunnel, BL/s."""
    speed_out: float = 0.175
    """Travel speed out of the tunnel, BL/s."""
    follow_gap: float = 0.2
    """Distance a robot keeps behind a robot moving the same way, BL (it touches only a stopped one)."""

    dig_time: float = 12.0
    """Mean duration of one grab attempt at the face, s (uniform on [0.5, 1.5] x mean)."""
    grab_success: float = 0.52
    """Probability that a grab attempt gets pellets; a failed grab is retried."""
    load_mean: float = 28.0
    """Mean mass of pellets carried out per successful trip, g."""
    load_spread: float = 0.5
    """Relative half-width of the uniform load distribution (load in mean x [1 -/+ spread])."""

    exit_face_time: float = 3.0
    """Mean duration of the turning maneuver that leaves the face, s."""
    dump_time: float = 12.6
    """Mean duration of dumping the pellets in the bin at home, s."""
    exit_home_time: float = 5.0
    """Mean duration of the maneuver that leaves the deposit area, s."""
    turn_time: float = 2.9
    """Mean duration of the turn-around when a robot gives up in the tunnel, s."""
    rest_time: float = 60.0
    """T_r: time spent in the resting bay after deciding to rest, s (paper Alg. 1)."""

    contact_time: float = 2.0
    """Mean duration of one head-on maneuver attempt between two robots, s (exponential)."""
    pass_success: float = 0.73
    """Probability that a head-on maneuver attempt lets the robots pass; else it is retried."""
    jam_exponent: float = 2.0
    """Jam cost: a maneuver in a cluster of n robots takes (n - 1)^jam_exponent times longer (>= 0)."""
    drop_prob: float = 0.46
    """Probability that a loaded robot loses its pellets in one head-on maneuver attempt."""
    one_decision_per_contact: bool = False
    """Ask the robot going in once per contact, not again after failed attempts or while blocked."""
    speed_spread: float = 0.3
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
        _check_int(self, "n_robots", low=1)
        _check_int(self, "face_capacity", low=1)
        for name in ("dt", "trial_duration", "initial_length", "grams_per_bl",
                     "speed_in", "speed_out", "dig_time", "load_mean",
                     "exit_face_time", "dump_time", "exit_home_time", "turn_time",
                     "rest_time", "contact_time"):
            _check_real(self, name, positive=True)
        _check_real(self, "follow_gap", positive=False, high=1.0)
        for name in ("wall_rate_move", "wall_rate_maneuver", "odometry_noise", "slip_noise"):
            _check_real(self, name, positive=False)
        for name in ("grab_success", "pass_success"):
            _check_real(self, name, positive=False, high=1.0)
            if getattr(self, name) == 0.0:
                raise ValueError(f"{name} must be in (0, 1] (0 would never end the task), got 0")
        _check_real(self, "load_spread", positive=False, high=1.0)
        _check_real(self, "jam_exponent", positive=False)
        _check_real(self, "drop_prob", positive=False, high=1.0)
        _check_real(self, "speed_spread", positive=False)
        if not isinstance(self.one_decision_per_contact, bool):
            raise ValueError(f"one_decision_per_contact must be True or False, "
                             f"got {self.one_decision_per_contact!r}")
        if self.speed_spread >= 1.0:
            raise ValueError(f"speed_spread must be in [0, 1) (the slowest robot must move), "
                             f"got {self.speed_spread}")
        if self.initial_length < 1.0:
            raise ValueError(f"initial_length must be >= 1 BL (a robot is 1 BL), got {self.initial_length}")
        if self.fixed_length is not None:
            _check_real(self, "fixed_length", positive=True)
            if self.fixed_length < 1.0:
                raise ValueError(f"fixed_length must be >= 1 BL, got {self.fixed_length}")
        if self.dt > self.trial_duration:
            raise ValueError(f"dt ({self.dt} s) must not exceed trial_duration ({self.trial_duration} s)")
        fastest = max(self.speed_in, self.speed_out) * max(self.speed_factors)
        if fastest * self.dt > 0.5:
            raise ValueError(
                f"speed x dt must be <= 0.5 BL per tick for the fastest robot "
                f"(got {fastest * self.dt:g}); lower dt, the speeds or speed_spread")

    # ---- derived values -------------------------------------------------
    @property
    def max_ticks(self) -> int:
        """Number of ticks in a trial."""
        return int(math.ceil(self.trial_duration / self.dt - 1e-9))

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
    """Parse ``name=value`` strings (from the command line) into typed overrides."""
    types = {f.name: f.type for f in fields(TunnelParams)}
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"parameter override {item!r} must look like name=value")
        name, _, raw = item.partition("=")
        name, raw = name.strip(), raw.strip()
        if name not in types:
            raise ValueError(f"unknown parameter {name!r}; allowed: {', '.join(PARAM_NAMES)}")
        kind = str(types[name])
        if kind.startswith("bool"):
            out[name] = _parse_bool(name, raw)
            continue
        try:
            if raw.lower() in ("none", "null") and "None" in kind:
                out[name] = None
            elif kind.startswith("int"):
                out[name] = int(raw)
            else:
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


def _check_int(p: TunnelParams, name: str, low: int) -> None:
    v = getattr(p, name)
    if isinstance(v, bool) or not isinstance(v, (int,)) and not (hasattr(v, "__index__")):
        raise ValueError(f"{name} must be an integer, got {v!r}")
    if int(v) < low:
        raise ValueError(f"{name} must be >= {low}, got {v}")


def _check_real(p: TunnelParams, name: str, positive: bool, high: float | None = None) -> None:
    v = getattr(p, name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) and not hasattr(v, "__float__"):
        raise ValueError(f"{name} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    if positive and v <= 0:
        raise ValueError(f"{name} must be > 0, got {v}")
    if not positive and v < 0:
        raise ValueError(f"{name} must be >= 0, got {v}")
    if high is not None and v > high:
        raise ValueError(f"{name} must be in [0, {high:g}], got {v}")
