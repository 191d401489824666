"""Named codes of the model: robot modes, actions, decisions, observation layout.

Shared by the dynamics core, the reference implementation, the adapters and the
controllers, so that nothing downstream uses a magic number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class DescribedEnum(IntEnum):
    """An ``IntEnum`` whose members carry what they mean: ``NAME = value, "description"``
    (``member.description``; ``tunnel-marl info`` prints them)."""

    description: str

    def __new__(cls, value: int, description: str) -> DescribedEnum:
        member = int.__new__(cls, value)
        member._value_ = value
        member.description = description
        return member


class Mode(DescribedEnum):
    """Where a robot is in its cycle (paper Fig. 2)."""

    HOME = 0, "at home, deciding whether to enter (decision point 1)"
    RESTING = 1, "in the resting bay for T_r seconds"
    ENTERING = 2, "decided to enter, waiting for room at the entrance"
    GOING_IN = 3, "travelling towards the face"
    DIGGING = 4, "at the face, attempting to grab pellets"
    EXIT_FACE = 5, "turning maneuver that leaves the face"
    GOING_OUT = 6, "travelling home (with or without pellets)"
    DUMPING = 7, "dumping pellets in the bin on the scale"
    EXIT_HOME = 8, "maneuver that leaves the deposit area"


N_MODES = len(Mode)
TUNNEL_MODES = (Mode.GOING_IN, Mode.DIGGING, Mode.EXIT_FACE, Mode.GOING_OUT)
FACE_MODES = (Mode.DIGGING, Mode.EXIT_FACE)


class Action(DescribedEnum):
    """The two choices at every decision point. Between decisions the action is ignored."""

    GO = 0, "at home: enter the tunnel; on contact: continue to the face"
    YIELD = 1, "at home: rest for T_r; on contact: give up and go home empty"


N_ACTIONS = len(Action)


class Decision(DescribedEnum):
    """Which decision, if any, a robot must take now."""

    NONE = 0, "no decision pending (the action is ignored)"
    ENTER = 1, "at home: enter or rest"
    CONTACT = 2, "going in without pellets, just met another robot: continue or give up"


ACTION_MEANINGS: dict[Decision, dict[Action, str]] = {
    Decision.ENTER: {Action.GO: "enter the tunnel (wait at the entrance until there is room)",
                     Action.YIELD: "rest in the resting bay for rest_time s, then decide again"},
    Decision.CONTACT: {Action.GO: "continue towards the face",
                       Action.YIELD: "give up: turn around (turn_time) and go home empty"},
}
"""What each action does at each decision point (``Decision.NONE``: the action is ignored)."""


class Outcome(DescribedEnum):
    """How a robot's last completed cycle ended."""

    NONE = 0, "nothing completed yet"
    SUCCESS = 1, "came home with pellets and dumped them"
    UNSUCCESSFUL = 2, "came home without pellets (gave up)"
    RESTED = 3, "rested in the bay"


# ---------------------------------------------------------------------------
# the observation table: every field a robot senses, defined once
# ---------------------------------------------------------------------------
COUNTER_SCALE = 0.01
"""Network scale of ``trips``, ``successful_trips`` and ``rests`` (a 3 h trial has tens to ~150 of each)."""
LENGTH_SCALE = 0.1
"""Network scale of ``odometry`` and ``length_measurement`` (BL; tunnels reach ~10 BL in 3 h)."""


@dataclass(frozen=True)
class ObsField:
    """One field of a robot's observation: ``width`` float32 columns in [``low``, ``high``],
    multiplied by ``scale`` inside a network (:func:`observation_scale`), and what it means."""

    name: str
    width: int
    low: float
    high: float
    scale: float
    meaning: str

    def __post_init__(self) -> None:
        if not (self.name.isidentifier() and isinstance(self.width, int) and self.width >= 1):
            raise ValueError(f"observation field {self.name!r}: needs an identifier name and a width >= 1")
        for what in ("low", "high", "scale"):
            if not isinstance(getattr(self, what), (int, float)) or math.isnan(getattr(self, what)):
                raise ValueError(f"observation field {self.name!r}: {what} must be a number, "
                                 f"got {getattr(self, what)!r}")
        if not self.low < self.high:
            raise ValueError(f"observation field {self.name!r}: low {self.low} must be below high "
                             f"{self.high}")
        if not (0.0 < self.scale < math.inf) or not self.meaning.strip():
            raise ValueError(f"observation field {self.name!r}: needs a finite scale > 0 and a meaning")


def _mode_names() -> str:
    return ", ".join(m.name.lower().replace("_", " ") for m in Mode)


OBS_FIELDS: tuple[ObsField, ...] = (
    ObsField("mode", N_MODES, 0.0, 1.0, 1.0, f"one-hot of its own controller state: {_mode_names()}"),
    ObsField("decision", 2, 0.0, 1.0, 1.0, "one-hot: entry decision pending, contact decision pending"),
    ObsField("robot_contact", 1, 0.0, 1.0, 1.0, "touching another robot (capacitive shell, copper-copper)"),
    ObsField("wall_contact", 1, 0.0, 1.0, 1.0, "touched a wall this tick (copper-velostat)"),
    ObsField("carrying", 1, 0.0, 1.0, 1.0, "the gripper holds pellets"),
    ObsField("odometry", 1, -math.inf, math.inf, LENGTH_SCALE,
             "BL into the tunnel since entering, from wheel odometry (noisy: may be slightly negative or "
             "beyond the length); 0 outside"),
    ObsField("length_measurement", 1, -math.inf, math.inf, LENGTH_SCALE,
             "L': tunnel length measured by odometry at its last grab, BL (L0 before any; noisy)"),
    ObsField("measured_this_trip", 1, 0.0, 1.0, 1.0, "L' was measured on the current or most recent trip"),
    ObsField("last_outcome", 3, 0.0, 1.0, 1.0,
             "one-hot of its last completed cycle: successful trip, unsuccessful trip, rest"),
    ObsField("trips", 1, 0.0, math.inf, COUNTER_SCALE, "its trips into the tunnel so far"),
    ObsField("successful_trips", 1, 0.0, math.inf, COUNTER_SCALE, "its trips that brought pellets home"),
    ObsField("rests", 1, 0.0, math.inf, COUNTER_SCALE, "its rests taken"),
    ObsField("time", 1, 0.0, 1.0, 1.0, "elapsed fraction of the trial (its clock), in [0, 1]"),
)
"""The observation of one robot, in column order: everything a real robot could sense, nothing of
the others, the true length or the scale. The spaces (:func:`observation_bounds`), the network
scale (:func:`observation_scale`), the kernel's writer (its column constants), ``tunnel-marl info``
and the tables of the README and docs/model.md (:func:`observation_markdown`) all come from it."""


def _slices() -> dict[str, slice]:
    out, start = {}, 0
    for f in OBS_FIELDS:
        if f.name in out:
            raise ValueError(f"observation field {f.name!r} is defined twice")
        out[f.name] = slice(start, start + f.width)
        start += f.width
    return out


OBS: dict[str, slice] = _slices()
"""Field name -> its columns."""
OBS_DIM: int = sum(f.width for f in OBS_FIELDS)
OBS_FIELD: dict[str, ObsField] = {f.name: f for f in OBS_FIELDS}


def obs_index(name: str) -> int:
    """Index of a width-1 observation field."""
    s = OBS[name]
    if s.stop - s.start != 1:
        raise ValueError(f"observation field {name!r} is {s.stop - s.start} wide; use OBS[{name!r}]")
    return s.start


def _per_column(attr: str) -> np.ndarray:
    return np.concatenate([np.full(f.width, getattr(f, attr), np.float32) for f in OBS_FIELDS])


def observation_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(low, high), each (OBS_DIM,) float32, of the local observation (the table's bounds)."""
    return _per_column("low"), _per_column("high")


def observation_scale() -> np.ndarray:
    """(OBS_DIM,) float32 factors that bring the observation to O(1) inside a network
    (:class:`tunnel_marl.envs.sb3_features.ScaledObservation`, the RLlib recipe's network)."""
    return _per_column("scale")


def observation_markdown() -> str:
    """The observation table as Markdown (index, field, meaning), as the README and docs/model.md show it."""
    rows = ["| index | field | meaning |", "|---|---|---|"]
    for f in OBS_FIELDS:
        s = OBS[f.name]
        index = str(s.start) if f.width == 1 else f"{s.start}-{s.stop - 1}"
        rows.append(f"| {index} | `{f.name}` | {f.meaning} |")
    return "\n".join(rows)


# Diagnostics (docs/model.md, "Diagnostics"): instrumentation only, never read by the dynamics.
class Activity(DescribedEnum):
    """What a robot spends a tick on, classified at the end of the tick (``TunnelState.activity_time``)."""

    TRAVEL = 0, "in the tunnel's lane (going in or out), free, and its position changed this tick"
    WAITING = 1, "in the lane, free, and did not move (blocked behind or by another robot, queueing)"
    HEAD_ON = 2, "in a head-on maneuver with a robot coming the other way"
    TURN = 3, "turning round after a give-up"
    ENTRANCE = 4, "decided to enter, waiting for room at the entrance"
    DIG = 5, "at the face, grabbing pellets"
    EXIT_FACE = 6, "turning maneuver that leaves the face (includes waiting for a clear lane)"
    REST = 7, "in the resting bay"
    HOME = 8, "dumping, leaving the deposit area, or at home deciding"


N_ACTIVITIES = len(Activity)

LIFETIME_EDGES: tuple[float, ...] = tuple(2.0 ** k for k in range(-1, 14))
"""s, lower edges of the bins of jam lifetimes (``TunnelState.jam_lifetimes``): powers of 2 from 0.5 s
to 8192 s. Bin k holds lifetimes in [edge k, edge k+1); bin 0 also holds shorter ones and the last
bin everything from 8192 s on."""
N_LIFETIME_BINS = len(LIFETIME_EDGES)

N_LENGTH_BINS = 32
"""Bins of the tunnel length for ``TunnelState.jam_starts_by_length`` and ``time_at_length``: bin k
holds lengths in [k, k+1) BL, the last bin everything from 31 BL on."""
