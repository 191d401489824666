"""Named codes of the model: robot modes, actions, decisions, observation layout.

Shared by the dynamics core, the reference implementation, the adapters and the
controllers, so that nothing downstream uses a magic number.
"""

from __future__ import annotations

from enum import IntEnum


class Mode(IntEnum):
    """Where a robot is in its cycle (paper Fig. 2)."""

    HOME = 0        # at home, deciding whether to enter (decision point 1)
    RESTING = 1     # in the resting bay for T_r seconds
    ENTERING = 2    # decided to enter, waiting for room at the entrance
    GOING_IN = 3    # travelling towards the face
    DIGGING = 4     # at the face, attempting to grab pellets
    EXIT_FACE = 5   # turning maneuver that leaves the face
    GOING_OUT = 6   # travelling home (with or without pellets)
    DUMPING = 7     # dumping pellets in the bin on the scale
    EXIT_HOME = 8   # maneuver that leaves the deposit area


N_MODES = len(Mode)
TUNNEL_MODES = (Mode.GOING_IN, Mode.DIGGING, Mode.EXIT_FACE, Mode.GOING_OUT)
FACE_MODES = (Mode.DIGGING, Mode.EXIT_FACE)


class Action(IntEnum):
    """The two choices at every decision point. Between decisions the action is ignored."""

    GO = 0      # at home: enter the tunnel; on contact: continue to the face
    YIELD = 1   # at home: rest for T_r; on contact: give up and go home empty


N_ACTIONS = len(Action)


class Decision(IntEnum):
    """Which decision, if any, a robot must take now."""

    NONE = 0
    ENTER = 1     # at home: enter or rest
    CONTACT = 2   # going in without pellets, just met another robot: continue or give up


class Outcome(IntEnum):
    """How a robot's last completed cycle ended."""

    NONE = 0          # nothing completed yet
    SUCCESS = 1       # came home with pellets and dumped them
    UNSUCCESSFUL = 2  # came home without pellets (gave up)
    RESTED = 3        # rested in the bay


# Observation layout: (name, width, unit/meaning). Everything a real robot could sense.
OBS_FIELDS: tuple[tuple[str, int, str], ...] = (
    ("mode", N_MODES, "one-hot of the robot's own controller state (Mode)"),
    ("decision", 2, "one-hot: [entry decision pending, contact decision pending]"),
    ("robot_contact", 1, "1 if touching another robot (capacitive shell, copper-copper)"),
    ("wall_contact", 1, "1 if a robot-wall contact occurred this tick (copper-velostat)"),
    ("carrying", 1, "1 if the gripper holds pellets"),
    ("odometry", 1, "BL, odometry estimate of the distance into the tunnel since entering (noisy); "
                 "0 outside"),
    ("length_measurement", 1, "BL, L': tunnel length measured by odometry at the last grab (L0 before any)"),
    ("measured_this_trip", 1, "1 if L' was measured on the current or most recent trip"),
    ("last_outcome", 3, "one-hot of the last completed cycle: [successful trip, unsuccessful trip, rest]"),
    ("trips", 1, "number of trips into the tunnel so far"),
    ("successful_trips", 1, "number of trips that brought pellets home"),
    ("rests", 1, "number of rests taken"),
    ("time", 1, "elapsed fraction of the trial, in [0, 1]"),
)


def _slices() -> dict[str, slice]:
    out, start = {}, 0
    for name, width, _ in OBS_FIELDS:
        out[name] = slice(start, start + width)
        start += width
    return out


OBS: dict[str, slice] = _slices()
OBS_DIM: int = sum(w for _, w, _ in OBS_FIELDS)


def obs_index(name: str) -> int:
    """Index of a width-1 observation field."""
    s = OBS[name]
    if s.stop - s.start != 1:
        raise ValueError(f"observation field {name!r} is {s.stop - s.start} wide; use OBS[{name!r}]")
    return s.start
