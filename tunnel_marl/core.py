"""Vectorized tunnel dynamics: B independent tunnels x N robots stepped at once.

Contract
--------
* numpy only: this module imports neither gymnasium, pettingzoo nor torch.
* State is a struct of arrays shaped ``(B,)`` or ``(B, N)``; it is updated in place.
* Randomness is explicit: each tick consumes one block ``u`` of uniforms shaped
  ``(B, N, N_RANDOM)`` (columns named by :class:`R`), drawn by :func:`draw_random`
  from a ``np.random.Generator``. Given the same block, :mod:`tunnel_marl.reference`
  (plain loops, one tunnel at a time) produces the same trajectory.
* The core never resets by itself: :func:`truncated` says when a trial is over and
  :func:`reset_rows` resets only the rows of a mask.
* Loops run over robots (ranks along the tunnel), never over environments.

The rules of one tick are written out in ``docs/model.md`` ("One tick") and in the
same order in :func:`tick` and in the reference implementation.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from enum import IntEnum

import numpy as np

from .params import TunnelParams
from .spaces import N_MODES, OBS, OBS_DIM, Action, Decision, Mode, Outcome

TOUCH = 1e-6
"""Two robots touch when their centres are at most 1 BL + TOUCH apart."""
OUTSIDE = -1.0
"""Position stored for robots that are not in the tunnel."""


class R(IntEnum):
    """Columns of the per-tick random block ``u[b, i, :]`` (uniform on [0, 1))."""

    DURATION = 0   # duration of the timed mode the robot enters this tick
    GRAB = 1       # does a grab attempt succeed
    LOAD = 2       # mass of a successful grab
    MANEUVER = 3   # duration of a head-on maneuver attempt (lower robot of the pair) or a turn
    PASS = 4       # does a head-on maneuver attempt succeed (lower robot of the pair)
    WALL = 5       # robot-wall contact this tick
    ODOMETRY = 6   # odometry error on this tick's travel
    SLIP = 7       # odometry error of a wall contact


N_RANDOM = len(R)
SQRT12 = float(np.sqrt(12.0))


@dataclass
class TunnelState:
    """State of B tunnels with N robots each. Shapes and units per field."""

    t: np.ndarray              # (B,) float64, s of robot time elapsed
    length: np.ndarray         # (B,) float64, BL, true tunnel length (face position)
    mass: np.ndarray           # (B,) float64, g deposited on the scale
    mode: np.ndarray           # (B, N) int8, Mode
    decision: np.ndarray       # (B, N) int8, Decision pending for the next tick
    x: np.ndarray              # (B, N) float64, BL, centre position (OUTSIDE when not in the tunnel)
    timer: np.ndarray          # (B, N) float64, s left in the current timed mode
    stall: np.ndarray          # (B, N) float64, s left of an in-tunnel maneuver (turn or head-on)
    partner: np.ndarray        # (B, N) int64, robot in a head-on maneuver with this one, -1 if none
    carrying: np.ndarray       # (B, N) bool, gripper holds pellets
    load: np.ndarray           # (B, N) float64, g of pellets carried
    odo: np.ndarray            # (B, N) float64, BL, odometry distance since entering
    length_meas: np.ndarray    # (B, N) float64, BL, L' at the last grab
    measured_trip: np.ndarray  # (B, N) bool, L' measured on the current/most recent trip
    contact: np.ndarray        # (B, N) bool, touching another robot (end of last tick)
    wall: np.ndarray           # (B, N) bool, robot-wall contact during the last tick
    cluster: np.ndarray        # (B, N) int64, size of the contact cluster the robot is in (1 alone, 0 outside)
    last_outcome: np.ndarray   # (B, N) int8, Outcome of the last completed cycle
    trips: np.ndarray          # (B, N) int64, entries into the tunnel
    successes: np.ndarray      # (B, N) int64, trips that dumped pellets
    rests: np.ndarray          # (B, N) int64, rests taken
    give_ups: np.ndarray       # (B, N) int64, give-ups (reversals)
    contact_decisions: np.ndarray  # (B, N) int64, contact decisions taken (continue or give up)
    deposited: np.ndarray      # (B, N) float64, g this robot dumped on the scale
    time_outside: np.ndarray   # (B, N) float64, s outside the tunnel (home, resting, dumping, ...)
    time_in_tunnel: np.ndarray  # (B, N) float64, s in the tunnel
    time_contact: np.ndarray   # (B, N) float64, s in the tunnel touching another robot
    jam_count: np.ndarray      # (B, N+1) int64, jams formed, by size (index = number of robots)
    jam_time: np.ndarray       # (B, N+1) float64, s of cluster presence, by cluster size

    @property
    def num_envs(self) -> int:
        return self.mode.shape[0]

    @property
    def n_robots(self) -> int:
        return self.mode.shape[1]

    def copy(self) -> "TunnelState":
        return TunnelState(**{f.name: getattr(self, f.name).copy() for f in fields(self)})

    def rows(self, index: np.ndarray | slice | int) -> "TunnelState":
        """A copy of some tunnels (rows) as a new state."""
        if isinstance(index, (int, np.integer)):
            index = slice(int(index), int(index) + 1)
        return TunnelState(**{f.name: getattr(self, f.name)[index].copy() for f in fields(self)})

    def set_rows(self, index: np.ndarray | slice, other: "TunnelState") -> None:
        """Overwrite some rows with the rows of ``other`` (same order)."""
        for f in fields(self):
            getattr(self, f.name)[index] = getattr(other, f.name)


def draw_random(rng: np.random.Generator, num_envs: int, n_robots: int) -> np.ndarray:
    """One tick's random block, ``(B, N, N_RANDOM)`` float64 uniforms on [0, 1)."""
    return rng.random((num_envs, n_robots, N_RANDOM))


def init_state(params: TunnelParams, num_envs: int) -> TunnelState:
    """B fresh tunnels at t = 0: every robot at home with an entry decision pending."""
    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    B, N = int(num_envs), params.n_robots
    f8 = lambda: np.zeros((B, N), np.float64)  # noqa: E731
    i8 = lambda: np.zeros((B, N), np.int64)  # noqa: E731
    b1 = lambda: np.zeros((B, N), bool)  # noqa: E731
    state = TunnelState(
        t=np.zeros(B), length=np.full(B, params.start_length), mass=np.zeros(B),
        mode=np.full((B, N), Mode.HOME, np.int8),
        decision=np.full((B, N), Decision.ENTER, np.int8),
        x=np.full((B, N), OUTSIDE), timer=f8(), stall=f8(),
        partner=np.full((B, N), -1, np.int64), carrying=b1(), load=f8(), odo=f8(),
        length_meas=np.full((B, N), params.initial_length), measured_trip=b1(),
        contact=b1(), wall=b1(), cluster=i8(),
        last_outcome=np.zeros((B, N), np.int8), trips=i8(), successes=i8(), rests=i8(),
        give_ups=i8(), contact_decisions=i8(), deposited=f8(), time_outside=f8(),
        time_in_tunnel=f8(), time_contact=f8(),
        jam_count=np.zeros((B, N + 1), np.int64), jam_time=np.zeros((B, N + 1)),
    )
    return state


def reset_rows(params: TunnelParams, state: TunnelState, mask: np.ndarray) -> None:
    """Reset the tunnels where ``mask`` (B,) bool is True; other rows are untouched."""
    mask = np.asarray(mask, bool)
    if mask.shape != (state.num_envs,):
        raise ValueError(f"reset mask must have shape ({state.num_envs},), got {mask.shape}")
    if mask.any():
        idx = np.flatnonzero(mask)
        state.set_rows(idx, init_state(params, idx.size))


def truncated(params: TunnelParams, state: TunnelState) -> np.ndarray:
    """(B,) bool: the trial's time is up."""
    return state.t >= params.trial_duration - 1e-9


def check_actions(actions: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Validate a (B, N) integer action array; ValueError naming the problem otherwise."""
    a = np.asarray(actions)
    if a.shape != shape:
        raise ValueError(f"actions must have shape {shape} (num_envs, n_robots), got {a.shape}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        if not np.all(np.mod(a, 1) == 0):
            raise ValueError("actions must be integers: 0 (GO) or 1 (YIELD)")
        a = a.astype(np.int64)
    if a.size and (a.min() < 0 or a.max() >= len(Action)):
        raise ValueError(f"actions must be 0 (GO) or 1 (YIELD); got values in [{a.min()}, {a.max()}]")
    return a


def face_position(length: np.ndarray) -> np.ndarray:
    """Centre of a robot digging at the face, BL."""
    return length - 0.5


# ---------------------------------------------------------------------------
# one tick
# ---------------------------------------------------------------------------
def tick(params: TunnelParams, state: TunnelState, actions: np.ndarray, u: np.ndarray,
         active: np.ndarray | None = None) -> None:
    """Advance every tunnel (or those with ``active`` True) by one tick of ``dt`` seconds.

    ``actions`` (B, N) int: Action per robot, read only where a decision is pending.
    ``u`` (B, N, N_RANDOM) float64: this tick's random block.
    Inactive rows are left exactly as they were.
    """
    if active is not None:
        active = np.asarray(active, bool)
        if not active.all():
            idx = np.flatnonzero(active)
            if idx.size:
                sub = state.rows(idx)
                _tick(params, sub, actions[idx], u[idx])
                state.set_rows(idx, sub)
            return
    _tick(params, state, actions, u)


def _tick(params: TunnelParams, s: TunnelState, actions: np.ndarray, u: np.ndarray) -> None:
    """One tick on every row of ``s``; the phases follow docs/model.md "One tick"."""
    p = params
    B, N = s.mode.shape
    dt = p.dt
    _decide(p, s, actions, u)
    _timers(p, s, u)
    _enter(s)
    order, xs, nx, exited_s, arrived_s = _move(p, s, u)
    _contacts(p, s, u, order, nx, exited_s)
    # time accounting (end-of-tick location)
    inside = _in_tunnel(s.mode)
    s.time_in_tunnel += np.where(inside, dt, 0.0)
    s.time_outside += np.where(inside, 0.0, dt)
    s.time_contact += np.where(s.contact, dt, 0.0)
    _grow(p, s)
    s.t += dt


def _in_tunnel(mode: np.ndarray) -> np.ndarray:
    return (mode >= Mode.GOING_IN) & (mode <= Mode.GOING_OUT)


def _at_face(mode: np.ndarray) -> np.ndarray:
    return (mode == Mode.DIGGING) | (mode == Mode.EXIT_FACE)


def _uniform_duration(mean: float, u: np.ndarray) -> np.ndarray:
    """Routine durations: uniform on [0.5, 1.5] x mean."""
    return mean * (0.5 + u)


def _maneuver_duration(p: TunnelParams, size: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Head-on maneuver attempt: exponential, mean contact_time x jam_factor^(size - 2)."""
    mean = p.contact_time * np.power(p.jam_factor, np.maximum(size, 2) - 2)
    return -mean * np.log1p(-u)


def _decide(p: TunnelParams, s: TunnelState, actions: np.ndarray, u: np.ndarray) -> None:
    """Phase 1: pending decisions take the robots' actions."""
    pending = s.decision != Decision.NONE
    if not pending.any():
        return
    yield_ = actions == Action.YIELD
    enter = s.decision == Decision.ENTER
    contact = s.decision == Decision.CONTACT
    s.mode[enter & ~yield_] = Mode.ENTERING
    rest = enter & yield_
    s.mode[rest] = Mode.RESTING
    s.timer[rest] = p.rest_time
    s.contact_decisions += contact
    give_up = contact & yield_
    s.give_ups += give_up
    s.mode[give_up] = Mode.GOING_OUT
    s.stall[give_up] = _uniform_duration(p.turn_time, u[..., R.MANEUVER][give_up])
    s.decision[pending] = Decision.NONE


def _timers(p: TunnelParams, s: TunnelState, u: np.ndarray) -> None:
    """Phase 2: timed modes count down and end; in-tunnel maneuvers count down and resolve."""
    dt = p.dt
    mode = s.mode.copy()  # modes at the start of the phase
    timed = (mode == Mode.RESTING) | _at_face(mode) | (mode == Mode.DUMPING) | (mode == Mode.EXIT_HOME)
    s.timer -= np.where(timed, dt, 0.0)
    done = timed & (s.timer <= 1e-9)
    if done.any():
        ud = u[..., R.DURATION]
        rested = done & (mode == Mode.RESTING)
        s.rests += rested
        s.last_outcome[rested] = Outcome.RESTED
        home = rested | (done & (mode == Mode.EXIT_HOME))
        s.mode[home] = Mode.HOME
        s.decision[home] = Decision.ENTER
        s.timer[home] = 0.0

        dig = done & (mode == Mode.DIGGING)
        grab = dig & (u[..., R.GRAB] < p.grab_success)
        retry = dig & ~grab
        s.timer[retry] = _uniform_duration(p.dig_time, ud[retry])
        s.carrying[grab] = True
        s.load[grab] = p.load_mean * (1.0 + p.load_spread * (2.0 * u[..., R.LOAD][grab] - 1.0))
        s.length_meas[grab] = s.odo[grab] + 0.5
        s.measured_trip[grab] = True
        s.timer[grab] = _uniform_duration(p.exit_face_time, ud[grab])

        left_face = done & (mode == Mode.EXIT_FACE)
        s.mode[left_face] = Mode.GOING_OUT
        s.timer[left_face] = 0.0
        s.mode[grab] = Mode.EXIT_FACE

        dumped = done & (mode == Mode.DUMPING)
        if dumped.any():
            for i in range(mode.shape[1]):  # robot order: the scale adds loads in index order
                s.mass += np.where(dumped[:, i], s.load[:, i], 0.0)
            s.deposited += np.where(dumped, s.load, 0.0)
            s.successes += dumped
            s.last_outcome[dumped] = Outcome.SUCCESS
            s.carrying[dumped] = False
            s.load[dumped] = 0.0
            s.mode[dumped] = Mode.EXIT_HOME
            s.timer[dumped] = _uniform_duration(p.exit_home_time, ud[dumped])

    stalled = s.stall > 0.0
    paired = s.partner >= 0
    if not (stalled.any() or paired.any()):
        return
    s.stall -= np.where(stalled | paired, dt, 0.0)
    over = (stalled | paired) & (s.stall <= 1e-9)
    s.stall[over] = 0.0
    resolve = over & paired & (s.mode == Mode.GOING_IN)   # the lower robot of each pair
    if resolve.any():
        b, i = np.nonzero(resolve)
        j = s.partner[b, i]
        passed = u[b, i, R.PASS] < p.pass_success
        bp, ip, jp = b[passed], i[passed], j[passed]
        xi, xj = s.x[bp, ip].copy(), s.x[bp, jp].copy()
        s.x[bp, ip], s.x[bp, jp] = xj, xi
        s.odo[bp, ip] += xj - xi
        s.odo[bp, jp] += xi - xj
        s.partner[bp, ip] = -1
        s.partner[bp, jp] = -1
        bf, if_, jf = b[~passed], i[~passed], j[~passed]
        again = _maneuver_duration(p, s.cluster[bf, if_], u[bf, if_, R.MANEUVER])
        s.stall[bf, if_] = again
        s.stall[bf, jf] = again


def _enter(s: TunnelState) -> None:
    """Phase 3: the lowest-index waiting robot enters if the first BL of the tunnel is free."""
    waiting = s.mode == Mode.ENTERING
    if not waiting.any():
        return
    inside = _in_tunnel(s.mode)
    free = ~(inside & (s.x < 1.0 - TOUCH)).any(axis=1)
    first = np.argmax(waiting, axis=1)
    rows = np.flatnonzero(free & waiting.any(axis=1))
    i = first[rows]
    s.mode[rows, i] = Mode.GOING_IN
    s.x[rows, i] = 0.0
    s.odo[rows, i] = 0.0
    s.trips[rows, i] += 1
    s.measured_trip[rows, i] = False


_BIG_FACE = 1e12
_BIG_OUT = 2e12


def _move(p: TunnelParams, s: TunnelState, u: np.ndarray):
    """Phase 4: travel along the tunnel with single-file blocking (docs/model.md)."""
    B, N = s.mode.shape
    mode = s.mode
    inside = _in_tunnel(mode)
    face = _at_face(mode)
    chain = inside & ~face
    key = np.where(chain, s.x, np.where(face, _BIG_FACE, _BIG_OUT))
    order = np.argsort(key, axis=1, kind="stable")
    take = lambda a: np.take_along_axis(a, order, axis=1)  # noqa: E731
    xs = take(s.x)
    ms = take(mode)
    free = (s.stall <= 0.0) & (s.partner < 0)
    chain_s = take(chain)
    inward_s = chain_s & (ms == Mode.GOING_IN) & take(free)
    outward_s = chain_s & (ms == Mode.GOING_OUT) & take(free)
    xf = face_position(s.length)
    n_face = face.sum(axis=1)
    room = n_face < p.face_capacity
    vin, vout = p.speed_in * p.dt, p.speed_out * p.dt
    nx = xs.copy()
    arrived_s = np.zeros((B, N), bool)
    exited_s = np.zeros((B, N), bool)
    # pass A: inward movers, from the face towards the entrance (ahead = next rank up)
    for r in range(N - 1, -1, -1):
        sel = inward_s[:, r]
        if not sel.any():
            continue
        x = xs[:, r]
        if r + 1 < N:
            has = chain_s[:, r + 1]
            xa = xs[:, r + 1]
            head_on = x + np.maximum(xa - x - 1.0, 0.0) * 0.5
            lim_ahead = np.where(inward_s[:, r + 1], nx[:, r + 1] - 1.0,
                                 np.where(outward_s[:, r + 1], head_on, xa - 1.0))
        else:
            has = np.zeros(B, bool)
            lim_ahead = xf
        limit = np.where(has, lim_ahead, np.where(room, xf, xf - 1.0))
        cand = np.maximum(x, np.minimum(x + vin, limit))
        nx[:, r] = np.where(sel, cand, nx[:, r])
        arrive = sel & ~has & room & (cand >= xf - TOUCH)
        nx[:, r] = np.where(arrive, xf, nx[:, r])
        arrived_s[:, r] = arrive
    # pass B: outward movers, from the entrance towards the face (ahead = next rank down)
    for r in range(N):
        sel = outward_s[:, r]
        if not sel.any():
            continue
        x = xs[:, r]
        if r >= 1:
            has = chain_s[:, r - 1] & ~exited_s[:, r - 1]
            xa = xs[:, r - 1]
            head_on = x - np.maximum(x - xa - 1.0, 0.0) * 0.5
            lim_ahead = np.where(outward_s[:, r - 1], nx[:, r - 1] + 1.0,
                                 np.where(inward_s[:, r - 1], head_on, xa + 1.0))
        else:
            has = np.zeros(B, bool)
            lim_ahead = np.zeros(B)
        limit = np.where(has, lim_ahead, -np.inf)
        cand = np.minimum(x, np.maximum(x - vout, limit))
        nx[:, r] = np.where(sel, cand, nx[:, r])
        exited_s[:, r] = sel & (cand <= TOUCH)
    moved_s = (inward_s | outward_s)
    if moved_s.any():
        dx = np.where(moved_s, nx - xs, 0.0)
        noise = 1.0 + p.odometry_noise * SQRT12 * (take(u[..., R.ODOMETRY]) - 0.5)
        odo_s = take(s.odo) + dx * noise
        np.put_along_axis(s.odo, order, odo_s, axis=1)
        np.put_along_axis(s.x, order, nx, axis=1)
        arrived = np.zeros((B, N), bool)
        exited = np.zeros((B, N), bool)
        np.put_along_axis(arrived, order, arrived_s, axis=1)
        np.put_along_axis(exited, order, exited_s, axis=1)
        if arrived.any():
            s.mode[arrived] = Mode.DIGGING
            s.timer[arrived] = _uniform_duration(p.dig_time, u[..., R.DURATION][arrived])
        if exited.any():
            loaded = exited & s.carrying
            empty = exited & ~s.carrying
            s.mode[loaded] = Mode.DUMPING
            s.timer[loaded] = _uniform_duration(p.dump_time, u[..., R.DURATION][loaded])
            s.mode[empty] = Mode.EXIT_HOME
            s.timer[empty] = _uniform_duration(p.exit_home_time, u[..., R.DURATION][empty])
            s.last_outcome[empty] = Outcome.UNSUCCESSFUL
            s.x[exited] = OUTSIDE
            s.odo[exited] = 0.0
    return order, xs, nx, exited_s, arrived_s


def _contacts(p: TunnelParams, s: TunnelState, u: np.ndarray, order: np.ndarray,
              nx: np.ndarray, exited_s: np.ndarray) -> None:
    """Phase 5: contact flags, clusters, jams, contact decisions, head-on maneuvers, wall contacts."""
    B, N = s.mode.shape
    dt = p.dt
    take = lambda a: np.take_along_axis(a, order, axis=1)  # noqa: E731
    ms = take(s.mode)
    in_s = _in_tunnel(ms)
    xpos = take(s.x)
    touch = in_s[:, :-1] & in_s[:, 1:] & (xpos[:, 1:] - xpos[:, :-1] <= 1.0 + TOUCH)
    false_col = np.zeros((B, 1), bool)
    left = np.concatenate([false_col, touch], axis=1)    # touching the robot below
    right = np.concatenate([touch, false_col], axis=1)   # touching the robot above
    contact_s = left | right
    prev_s = take(s.contact)
    onset_s = contact_s & ~prev_s
    start_s = in_s & ~left
    cid = np.cumsum(start_s, axis=1)
    same = (cid[:, :, None] == cid[:, None, :]) & in_s[:, None, :] & in_s[:, :, None]
    size_s = same.sum(axis=2)
    jam_start = start_s & (size_s >= 2)
    if jam_start.any():
        rows = np.broadcast_to(np.arange(B)[:, None], (B, N))
        flat = (rows * (N + 1) + size_s)[jam_start]
        s.jam_time += np.bincount(flat, minlength=B * (N + 1)).reshape(B, N + 1) * dt
        grew = jam_start & (same & onset_s[:, None, :]).any(axis=2)
        if grew.any():
            s.jam_count += np.bincount((rows * (N + 1) + size_s)[grew],
                                       minlength=B * (N + 1)).reshape(B, N + 1)
    # contact decision: going in (never loaded), just touched another robot, not maneuvering
    stall_s = take(s.stall)
    partner_s = take(s.partner)
    free_s = (stall_s <= 0.0) & (partner_s < 0)
    ask_s = onset_s & (ms == Mode.GOING_IN) & free_s
    # head-on maneuvers start between a free inward robot and the free outward robot just above it
    lower_ok = (ms[:, :-1] == Mode.GOING_IN) & free_s[:, :-1] & ~ask_s[:, :-1]
    upper_ok = (ms[:, 1:] == Mode.GOING_OUT) & free_s[:, 1:]
    start = touch & lower_ok & upper_ok
    np.put_along_axis(s.contact, order, contact_s, axis=1)
    np.put_along_axis(s.cluster, order, np.where(in_s, size_s, 0), axis=1)
    decision = take(s.decision)
    decision[ask_s] = Decision.CONTACT
    np.put_along_axis(s.decision, order, decision, axis=1)
    if start.any():
        b, r = np.nonzero(start)
        i, j = order[b, r], order[b, r + 1]
        dur = _maneuver_duration(p, size_s[b, r], u[b, i, R.MANEUVER])
        s.partner[b, i] = j
        s.partner[b, j] = i
        s.stall[b, i] = dur
        s.stall[b, j] = dur
    # robot-wall contacts and wheel slip
    inside = _in_tunnel(s.mode)
    maneuvering = (s.stall > 0.0) | (s.partner >= 0) | (s.mode == Mode.EXIT_FACE)
    rate = np.where(maneuvering, p.wall_rate_maneuver, p.wall_rate_move)
    s.wall = inside & (u[..., R.WALL] < -np.expm1(-rate * dt))
    if s.wall.any():
        s.odo += np.where(s.wall, p.slip_noise * SQRT12 * (u[..., R.SLIP] - 0.5), 0.0)


def _grow(p: TunnelParams, s: TunnelState) -> None:
    """Phase 6: the face moves back 1 BL per grams_per_bl deposited; diggers follow it."""
    if not p.growing:
        return
    new = p.initial_length + np.floor(s.mass / p.grams_per_bl + 1e-9)
    grown = new - s.length
    if (grown > 0).any():
        follow = _at_face(s.mode) & (grown > 0)[:, None]
        shift = np.broadcast_to(grown[:, None], follow.shape)
        s.x[follow] += shift[follow]
        s.odo[follow] += shift[follow]
        s.length[:] = new


# ---------------------------------------------------------------------------
# event-driven stepping
# ---------------------------------------------------------------------------
def step_until_decision(params: TunnelParams, state: TunnelState, actions: np.ndarray,
                        rng: np.random.Generator, active: np.ndarray | None = None) -> np.ndarray:
    """Apply ``actions`` and advance each active tunnel until a robot must decide or time is up.

    The first tick applies the actions; later ticks run with no decision pending in
    that tunnel. A tunnel stops after the tick in which any of its robots gets a
    decision, or when its trial ends. Returns (B,) int64, ticks advanced per tunnel.
    """
    B, N = state.num_envs, state.n_robots
    go = np.full((B,), True) if active is None else np.asarray(active, bool).copy()
    go &= ~truncated(params, state)
    ticks = np.zeros(B, np.int64)
    first = True
    noop = np.zeros((B, N), np.int64)
    while go.any():
        u = draw_random(rng, B, N)
        tick(params, state, actions if first else noop, u, active=go)
        ticks += go
        first = False
        go &= ~(state.decision != Decision.NONE).any(axis=1) & ~truncated(params, state)
    return ticks


# ---------------------------------------------------------------------------
# observation, action mask, global state
# ---------------------------------------------------------------------------
def observe(params: TunnelParams, state: TunnelState) -> tuple[np.ndarray, np.ndarray]:
    """Local observations ``(B, N, OBS_DIM)`` float32 and action masks ``(B, N, 2)`` int8.

    The mask is [1, 1] where a decision is pending and [1, 0] elsewhere (only the
    no-op GO is meaningful between decisions).
    """
    B, N = state.num_envs, state.n_robots
    obs = np.zeros((B, N, OBS_DIM), np.float32)
    m = OBS["mode"].start
    np.put_along_axis(obs, (m + state.mode.astype(np.int64))[..., None], 1.0, axis=2)
    d = OBS["decision"].start
    obs[..., d] = state.decision == Decision.ENTER
    obs[..., d + 1] = state.decision == Decision.CONTACT
    obs[..., OBS["robot_contact"].start] = state.contact
    obs[..., OBS["wall_contact"].start] = state.wall
    obs[..., OBS["carrying"].start] = state.carrying
    obs[..., OBS["odometry"].start] = state.odo
    obs[..., OBS["length_measurement"].start] = state.length_meas
    obs[..., OBS["measured_this_trip"].start] = state.measured_trip
    o = OBS["last_outcome"].start
    for k, outcome in enumerate((Outcome.SUCCESS, Outcome.UNSUCCESSFUL, Outcome.RESTED)):
        obs[..., o + k] = state.last_outcome == outcome
    obs[..., OBS["trips"].start] = state.trips
    obs[..., OBS["successful_trips"].start] = state.successes
    obs[..., OBS["rests"].start] = state.rests
    obs[..., OBS["time"].start] = (np.minimum(state.t / params.trial_duration, 1.0))[:, None]
    mask = np.ones((B, N, 2), np.int8)
    mask[..., Action.YIELD] = state.decision != Decision.NONE
    return obs, mask


GLOBAL_PER_TUNNEL = ("time_fraction", "tunnel_length", "mass_kg")
GLOBAL_PER_ROBOT = ("x", "carrying", "in_contact") + tuple(f"mode_{m.name.lower()}" for m in Mode)


def global_state_dim(n_robots: int) -> int:
    return len(GLOBAL_PER_TUNNEL) + n_robots * len(GLOBAL_PER_ROBOT)


def global_state(params: TunnelParams, state: TunnelState) -> np.ndarray:
    """Privileged state for centralized critics, ``(B, global_state_dim(N))`` float32.

    Per tunnel: elapsed fraction of the trial, true length (BL), deposited mass (kg);
    per robot: position (BL, -1 outside), carrying, in contact, one-hot mode.
    """
    B, N = state.num_envs, state.n_robots
    per_robot = np.zeros((B, N, len(GLOBAL_PER_ROBOT)), np.float32)
    per_robot[..., 0] = state.x
    per_robot[..., 1] = state.carrying
    per_robot[..., 2] = state.contact
    np.put_along_axis(per_robot, (3 + state.mode.astype(np.int64))[..., None], 1.0, axis=2)
    head = np.stack([np.minimum(state.t / params.trial_duration, 1.0), state.length,
                     state.mass / 1000.0], axis=1).astype(np.float32)
    return np.concatenate([head, per_robot.reshape(B, N * len(GLOBAL_PER_ROBOT))], axis=1)


assert N_MODES == len(Mode)
