"""Named codes of the model: robot modes, actions, decisions, observation layout.

Shared by the dynamics core, the reference implementation, the adapters and the
controllers, so that nothing downstream uses a magic number.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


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


COUNTER_SCALE = 0.01
"""Factor of ``trips``, ``successful_trips`` and ``rests`` (a 3 h trial has tens to ~150 of each)."""
LENGTH_SCALE = 0.1
"""Factor of ``odometry`` and ``length_measurement`` (BL; tunnels reach ~10 BL in 3 h)."""


def observation_scale() -> np.ndarray:
    """(OBS_DIM,) float32 factors that bring the observation to O(1) inside a network
    (:class:`tunnel_marl.sb3_features.ScaledObservation`, the RLlib recipe's network)."""
    scale = np.ones(OBS_DIM, np.float32)
    for name in ("trips", "successful_trips", "rests"):
        scale[OBS[name]] = COUNTER_SCALE
    for name in ("odometry", "length_measurement"):
        scale[OBS[name]] = LENGTH_SCALE
    return scale


# Diagnostics (docs/model.md, "Diagnostics"): instrumentation only, never read by the dynamics.
class Activity(IntEnum):
    """What a robot spends a tick on, classified at the end of the tick (``TunnelState.activity_time``)."""

    TRAVEL = 0      # in the tunnel's lane (going in or out), free, and its position changed this tick
    WAITING = 1     # in the lane, free, and did not move (blocked behind or by another robot, queueing)
    HEAD_ON = 2     # in a head-on maneuver with a robot coming the other way
    TURN = 3        # turning round after a give-up
    ENTRANCE = 4    # decided to enter, waiting for room at the entrance
    DIG = 5         # at the face, grabbing pellets
    EXIT_FACE = 6   # turning maneuver that leaves the face (includes waiting for a clear lane)
    REST = 7        # in the resting bay
    HOME = 8        # dumping, leaving the deposit area, or at home deciding


N_ACTIVITIES = len(Activity)

LIFETIME_EDGES: tuple[float, ...] = tuple(2.0 ** k for k in range(-1, 14))
"""s, lower edges of the bins of jam lifetimes (``TunnelState.jam_lifetimes``): powers of 2 from 0.5 s
to 8192 s. Bin k holds lifetimes in [edge k, edge k+1); bin 0 also holds shorter ones and the last
bin everything from 8192 s on."""
N_LIFETIME_BINS = len(LIFETIME_EDGES)

N_LENGTH_BINS = 32
"""Bins of the tunnel length for ``TunnelState.jam_starts_by_length`` and ``time_at_length``: bin k
holds lengths in [k, k+1) BL, the last bin everything from 31 BL on."""
