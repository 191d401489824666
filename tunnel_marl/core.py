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

import functools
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
    GRAB = 1       # does a grab attempt succeed; if it does, u / grab_success sets the load
    MANEUVER = 2   # duration of a head-on maneuver attempt (lower robot of the pair) or a turn
    PASS = 3       # does a head-on maneuver attempt succeed (lower robot of the pair)
    WALL = 4       # robot-wall contact this tick; if one, u / p_wall sets the slip error
    ODOMETRY = 5   # odometry error on this tick's travel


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
    timer: np.ndarray          # (B, N) float64, s left in a timed mode; s waited if ENTERING or blocked
    stall: np.ndarray          # (B, N) float64, s left of an in-tunnel maneuver (turn or head-on)
    partner: np.ndarray        # (B, N) int64, robot in a head-on maneuver with this one, -1 if none
    carrying: np.ndarray       # (B, N) bool, gripper holds pellets
    load: np.ndarray           # (B, N) float64, g of pellets carried
    odo: np.ndarray            # (B, N) float64, BL, odometry distance since entering
    length_meas: np.ndarray    # (B, N) float64, BL, L' at the last grab
    measured_trip: np.ndarray  # (B, N) bool, L' measured on the current/most recent trip
    contact: np.ndarray        # (B, N) bool, touching another robot (end of last tick)
    wall: np.ndarray           # (B, N) bool, robot-wall contact during the last tick
    cluster: np.ndarray        # (B, N) int64, size of the robot's contact cluster (1 alone, 0 outside)
    last_outcome: np.ndarray   # (B, N) int8, Outcome of the last completed cycle
    trips: np.ndarray          # (B, N) int64, entries into the tunnel
    successes: np.ndarray      # (B, N) int64, trips that dumped pellets
    rests: np.ndarray          # (B, N) int64, rests taken
    give_ups: np.ndarray       # (B, N) int64, give-ups (reversals)
    drops: np.ndarray          # (B, N) int64, loads lost in head-on maneuvers
    contact_decisions: np.ndarray  # (B, N) int64, contact decisions taken (continue or give up)
    deposited: np.ndarray      # (B, N) float64, g this robot dumped on the scale
    time_outside: np.ndarray   # (B, N) float64, s outside the tunnel (home, resting, dumping, ...)
    time_in_tunnel: np.ndarray  # (B, N) float64, s in the tunnel
    time_contact: np.ndarray   # (B, N) float64, s in the tunnel touching another robot
    jam_count: np.ndarray      # (B, N+1) int64, jams formed or grown, by size (index = robots)
    jam_time: np.ndarray       # (B, N+1) float64, s of cluster presence, by cluster size

    @property
    def num_envs(self) -> int:
        return self.mode.shape[0]

    @property
    def n_robots(self) -> int:
        return self.mode.shape[1]

    def copy(self) -> TunnelState:
        return TunnelState(**{f.name: getattr(self, f.name).copy() for f in fields(self)})

    def rows(self, index: np.ndarray | slice | int) -> TunnelState:
        """A copy of some tunnels (rows) as a new state."""
        if isinstance(index, (int, np.integer)):
            index = slice(int(index), int(index) + 1)
        return TunnelState(**{f.name: getattr(self, f.name)[index].copy() for f in fields(self)})

    def set_rows(self, index: np.ndarray | slice, other: TunnelState) -> None:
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
        give_ups=i8(), drops=i8(), contact_decisions=i8(), deposited=f8(), time_outside=f8(),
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


# Plain ints and lookup tables for the hot path (IntEnum attribute access is slow).
_HOME, _RESTING, _ENTERING, _GOING_IN, _DIGGING, _EXIT_FACE, _GOING_OUT, _DUMPING, _EXIT_HOME = (
    int(m) for m in Mode)
_D_NONE, _D_ENTER, _D_CONTACT = (int(d) for d in Decision)
_YIELD = int(Action.YIELD)
_O_SUCCESS, _O_UNSUCCESSFUL, _O_RESTED = int(Outcome.SUCCESS), int(Outcome.UNSUCCESSFUL), int(Outcome.RESTED)
assert [_GOING_IN, _DIGGING, _EXIT_FACE, _GOING_OUT] == list(range(_GOING_IN, _GOING_OUT + 1))
assert _DUMPING + 1 == _EXIT_HOME == N_MODES - 1
_R_DUR, _R_GRAB, _R_MAN, _R_PASS, _R_WALL, _R_ODO = (int(c) for c in R)
_BIG_FACE = 1e12   # sort key of robots at the face: after the chain
_BIG_OUT = 2e12    # sort key of robots outside: last


def _tick(params: TunnelParams, s: TunnelState, actions: np.ndarray, u: np.ndarray) -> None:
    """One tick on every row of ``s``; the phases follow docs/model.md "One tick"."""
    p = params
    B, N = s.mode.shape
    uf = np.ascontiguousarray(u).reshape(B * N, N_RANDOM)
    _decide(p, s, np.ascontiguousarray(actions).reshape(-1), uf)
    _timers(p, s, uf)
    _enter(p, s, uf)
    inside = _contacts(p, s, uf, *_move(p, s, uf))
    # Phase 6: time accounting, by where the robot is at the end of the tick
    dt = p.dt
    s.time_in_tunnel += inside * dt
    s.time_outside += ~inside * dt
    s.time_contact += s.contact * dt
    _grow(p, s)
    s.t += dt


def _in_tunnel(mode: np.ndarray) -> np.ndarray:
    """Bool mask: the robot is in the tunnel (going in, at the face, going out)."""
    return (mode >= _GOING_IN) & (mode <= _GOING_OUT)


def _at_face(mode: np.ndarray) -> np.ndarray:
    """Bool mask: the robot is at the face (digging or turning to leave)."""
    return (mode >= _DIGGING) & (mode <= _EXIT_FACE)


def _timed(mode: np.ndarray) -> np.ndarray:
    """Bool mask: the robot is in a mode that ends when its timer runs out."""
    return (mode == _RESTING) | _at_face(mode) | (mode >= _DUMPING)


def _row_any(a: np.ndarray) -> np.ndarray:
    """(B, N) bool -> (B,): any along robots (column loop: numpy's short-axis reductions are slow)."""
    if a.shape[1] > 8:
        return a.any(axis=1)
    out = a[:, 0].copy()
    for i in range(1, a.shape[1]):
        out |= a[:, i]
    return out


def _uniform_duration(mean: float, u: np.ndarray) -> np.ndarray:
    """Routine durations: uniform on [0.5, 1.5] x mean."""
    return mean * (0.5 + u)


def _maneuver_duration(p: TunnelParams, size: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Head-on maneuver attempt: exponential, mean contact_time x (size - 1)^jam_exponent."""
    mean = p.contact_time * np.power(np.maximum(size, 2) - 1.0, p.jam_exponent)
    return -mean * np.log1p(-u)


def _decide(p: TunnelParams, s: TunnelState, actions: np.ndarray, uf: np.ndarray) -> None:
    """Phase 1: pending decisions take the robots' actions."""
    dec = s.decision.reshape(-1)
    k = np.flatnonzero(dec)
    if k.size == 0:
        return
    mode = s.mode.reshape(-1)
    yield_ = actions[k] == _YIELD
    enter = dec[k] == _D_ENTER
    go = k[enter & ~yield_]
    mode[go] = _ENTERING
    s.timer.reshape(-1)[go] = 0.0   # the timer of an entering robot counts its wait
    rest = k[enter & yield_]
    mode[rest] = _RESTING
    s.timer.reshape(-1)[rest] = p.rest_time
    kc = k[~enter]
    s.contact_decisions.reshape(-1)[kc] += 1
    stall = s.stall.reshape(-1)
    partner = s.partner.reshape(-1)
    give_up = k[~enter & yield_]
    if give_up.size:
        s.give_ups.reshape(-1)[give_up] += 1
        mode[give_up] = _GOING_OUT
        stall[give_up] = _uniform_duration(p.turn_time, uf[give_up, _R_MAN])
        left = give_up[partner[give_up] >= 0]     # gave up after a failed head-on attempt
        j = (left // s.mode.shape[1]) * s.mode.shape[1] + partner[left]
        partner[j] = -1
        stall[j] = 0.0
        partner[left] = -1
    retry = k[~enter & ~yield_]
    retry = retry[partner[retry] >= 0]            # continue after a failed head-on attempt
    if retry.size:
        j = (retry // s.mode.shape[1]) * s.mode.shape[1] + partner[retry]
        again = _maneuver_duration(p, s.cluster.reshape(-1)[retry], uf[retry, _R_MAN])
        stall[retry] = again
        stall[j] = again
    dec[k] = _D_NONE


def _timers(p: TunnelParams, s: TunnelState, uf: np.ndarray) -> None:
    """Phase 2: timed modes count down and end; in-tunnel maneuvers count down and resolve."""
    dt = p.dt
    B, N = s.mode.shape
    mode = s.mode.reshape(-1)
    timer = s.timer.reshape(-1)
    timed = _timed(mode)
    timer -= timed * dt
    k = np.flatnonzero(timed & (timer <= 1e-9))
    if k.size:
        m = mode[k]                     # modes at the start of the phase
        ud = uf[k, _R_DUR]
        rested = m == _RESTING
        kr = k[rested]
        s.rests.reshape(-1)[kr] += 1
        s.last_outcome.reshape(-1)[kr] = _O_RESTED
        home = k[rested | (m == _EXIT_HOME)]
        mode[home] = _HOME
        s.decision.reshape(-1)[home] = _D_ENTER
        timer[home] = 0.0

        dig = m == _DIGGING
        if dig.any():
            grab = dig & (uf[k, _R_GRAB] < p.grab_success)
            retry = dig & ~grab
            timer[k[retry]] = _uniform_duration(p.dig_time, ud[retry])
            kg = k[grab]
            s.carrying.reshape(-1)[kg] = True
            u_load = uf[kg, _R_GRAB] / p.grab_success   # uniform on [0, 1) given the grab succeeded
            s.load.reshape(-1)[kg] = p.load_mean * (1.0 + p.load_spread * (2.0 * u_load - 1.0))
            s.length_meas.reshape(-1)[kg] = s.odo.reshape(-1)[kg] + 0.5
            s.measured_trip.reshape(-1)[kg] = True
            timer[kg] = _uniform_duration(p.exit_face_time, ud[grab])
            mode[kg] = _EXIT_FACE

        turned = k[m == _EXIT_FACE]
        if turned.size:
            # it leaves the face only into a clear lane: no robot travelling in the last BL
            # (one at a time, lowest index first); otherwise it waits at the face
            rows = turned // N
            first = np.ones(turned.size, bool)
            first[1:] = rows[1:] != rows[:-1]
            lane = (s.length[rows] - 0.5)[:, None] - 1.0 + TOUCH
            travelling = (s.mode[rows] == _GOING_IN) | (s.mode[rows] == _GOING_OUT)
            busy = _row_any(travelling & (s.x[rows] > lane))
            mode[turned[first & ~busy]] = _GOING_OUT
            timer[turned] = 0.0

        dumped = m == _DUMPING
        if dumped.any():
            kd = k[dumped]
            load = s.load.reshape(-1)
            np.add.at(s.mass, kd // N, load[kd])   # in robot order, as the scale adds them
            s.deposited.reshape(-1)[kd] += load[kd]
            s.successes.reshape(-1)[kd] += 1
            s.last_outcome.reshape(-1)[kd] = _O_SUCCESS
            s.carrying.reshape(-1)[kd] = False
            load[kd] = 0.0
            mode[kd] = _EXIT_HOME
            timer[kd] = _uniform_duration(p.exit_home_time, ud[dumped])

    stall = s.stall.reshape(-1)
    partner = s.partner.reshape(-1)
    ka = np.flatnonzero((stall > 0.0) | (partner >= 0))
    if ka.size == 0:
        return
    stall[ka] -= dt
    over = ka[stall[ka] <= 1e-9]
    stall[over] = 0.0
    res = over[(partner[over] >= 0) & (mode[over] == _GOING_IN)]   # the lower robot of each pair
    if res.size:
        j = (res // N) * N + partner[res]
        passed = uf[res, _R_PASS] < p.pass_success
        x = s.x.reshape(-1)
        odo = s.odo.reshape(-1)
        ip, jp = res[passed], j[passed]
        xi, xj = x[ip], x[jp]
        x[ip], x[jp] = xj, xi
        odo[ip] += xj - xi
        odo[jp] += xi - xj
        partner[ip] = -1
        partner[jp] = -1
        if p.drop_prob > 0.0:   # the loaded partner may lose its pellets in the maneuver
            carrying = s.carrying.reshape(-1)
            lost = j[carrying[j] & (uf[j, _R_PASS] < p.drop_prob)]
            carrying[lost] = False
            s.load.reshape(-1)[lost] = 0.0
            s.drops.reshape(-1)[lost] += 1
        failed = res[~passed]
        if p.one_decision_per_contact:   # the pair tries again at once
            jf = (failed // N) * N + partner[failed]
            again = _maneuver_duration(p, s.cluster.reshape(-1)[failed], uf[failed, _R_MAN])
            stall[failed] = again
            stall[jf] = again
        else:   # a failed attempt is a new collision: the robot going in decides again (phase 1)
            s.decision.reshape(-1)[failed] = _D_CONTACT


def _enter(p: TunnelParams, s: TunnelState, uf: np.ndarray) -> None:
    """Phase 3: if the first BL of the tunnel is free, the robot that has waited longest enters.

    Equal waits are broken at random (half a tick of jitter from the DURATION column), then
    by robot index. The timer of a robot waiting at the entrance counts its wait.
    """
    B, N = s.mode.shape
    waiting = np.flatnonzero(s.mode == _ENTERING)
    if waiting.size == 0:
        return
    occupied = _row_any(_in_tunnel(s.mode) & (s.x < 1.0 - TOUCH))
    cand = waiting[~occupied[waiting // N]]
    timer = s.timer.reshape(-1)
    chosen = cand
    if cand.size:
        rows = cand // N
        score = timer[cand] + 0.5 * p.dt * uf[cand, _R_DUR]
        o = np.lexsort((cand, -score, rows))          # by tunnel, longest wait first
        first = np.ones(o.size, bool)
        first[1:] = rows[o][1:] != rows[o][:-1]
        chosen = cand[o[first]]
    timer[waiting] += p.dt
    if chosen.size:
        s.mode.reshape(-1)[chosen] = _GOING_IN
        timer[chosen] = 0.0
        s.x.reshape(-1)[chosen] = 0.0
        s.odo.reshape(-1)[chosen] = 0.0
        s.trips.reshape(-1)[chosen] += 1
        s.measured_trip.reshape(-1)[chosen] = False


@functools.lru_cache(maxsize=16)
def _robot_steps(p: TunnelParams) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's travel per tick going in and going out, BL, (N,) by robot index (read-only)."""
    factor = np.asarray(p.speed_factors)
    vin, vout = p.speed_in * p.dt * factor, p.speed_out * p.dt * factor
    vin.flags.writeable = vout.flags.writeable = False
    return vin, vout


@functools.lru_cache(maxsize=16)
def _rank_constants(B: int, N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-shape constants of the rank sort: row offsets of flat indices and the sort keys
    of robots at the face and outside (read-only)."""
    offsets = np.repeat((np.arange(B, dtype=np.int64) * N)[:, None], N, axis=1)
    face_key = np.full((B, N), _BIG_FACE)
    out_key = np.full((B, N), _BIG_OUT)
    for a in (offsets, face_key, out_key):
        a.setflags(write=False)
    return offsets, face_key, out_key


def _sorted_index(s: TunnelState) -> np.ndarray:
    """(N, B) flat indices of the robots by rank: the chain by position, then the face, then outside.

    The chain is the robots travelling in the tunnel (going in or out); ties keep robot order.
    """
    B, N = s.mode.shape
    offsets, face_key, out_key = _rank_constants(B, N)
    mode = s.mode
    chain = (mode == _GOING_IN) | (mode == _GOING_OUT)
    key = np.where(chain, s.x, np.where(_at_face(mode), face_key, out_key))
    order = np.argsort(key, axis=1, kind="stable")
    order += offsets
    return np.ascontiguousarray(order.T)


def _move(p: TunnelParams, s: TunnelState, uf: np.ndarray):
    """Phase 4: travel along the tunnel with single-file blocking (docs/model.md).

    Returns, for the contact phase, the (N, B) rank-ordered flat robot indices and, in
    rank order, the robots' modes and positions after the move and whether they are free
    (not in a turn or a head-on maneuver).
    """
    B, N = s.mode.shape
    fo = _sorted_index(s)
    x = s.x.reshape(-1)
    mode = s.mode.reshape(-1)
    ms = mode[fo]
    xs = x[fo]
    free = ((s.stall <= 0.0) & (s.partner < 0)).reshape(-1)[fo]
    going_in = ms == _GOING_IN
    going_out = ms == _GOING_OUT
    chain = going_in | going_out
    inward = going_in & free
    outward = going_out & free
    if not (inward.any() or outward.any()):
        return fo, ms, xs, free
    xf = s.length - 0.5
    room = _at_face(ms).sum(axis=0) < p.face_capacity
    face_limit = np.where(room, xf, xf - 1.0)
    arrive_at = xf - TOUCH
    vin, vout = _robot_steps(p)
    if p.speed_spread > 0.0:   # per-robot speeds, (N, B) in rank order
        robot = fo % N
        vin, vout = vin[robot], vout[robot]
    # else every robot moves alike: rank r reads robot r's (equal) step
    fg = p.follow_gap
    nx = xs.copy()
    arrived = np.zeros(B, bool)
    exited = np.zeros(B, bool)
    arrived_rank = np.zeros(B, np.int64)
    # pass A: inward movers, from the face towards the entrance (ahead = next rank up)
    for r in range(N - 1, -1, -1):
        sel = inward[r]
        if not sel.any():
            continue
        xr = xs[r]
        if r + 1 < N:
            has = chain[r + 1]
            xa = xs[r + 1]
            # behind a robot moving the same way keep follow_gap; behind a stopped one, touch
            lim = np.where(inward[r + 1], nx[r + 1] - 1.0 - (nx[r + 1] > xa) * fg, xa - 1.0)
            if outward[r + 1].any():   # head-on: each may close half the gap
                np.copyto(lim, xr + np.maximum(xa - xr - 1.0, 0.0) * 0.5, where=outward[r + 1])
            limit = np.where(has, lim, face_limit)
            cand = np.maximum(xr, np.minimum(xr + vin[r], limit))
            arrive = sel & ~has & room & (cand >= arrive_at)
        else:
            cand = np.maximum(xr, np.minimum(xr + vin[r], face_limit))
            arrive = sel & room & (cand >= arrive_at)
        nx[r] = np.where(sel, np.where(arrive, xf, cand), nx[r])
        if arrive.any():
            arrived |= arrive
            arrived_rank[arrive] = r
    # pass B: outward movers, from the entrance towards the face (ahead = next rank down)
    for r in range(N):
        sel = outward[r]
        if not sel.any():
            continue
        xr = xs[r]
        if r >= 1:
            has = chain[r - 1] & ~exited if r == 1 else chain[r - 1]   # only rank 0 can leave
            xa = xs[r - 1]
            lim = np.where(outward[r - 1], nx[r - 1] + 1.0 + (nx[r - 1] < xa) * fg, xa + 1.0)
            if inward[r - 1].any():
                np.copyto(lim, xr - np.maximum(xr - xa - 1.0, 0.0) * 0.5, where=inward[r - 1])
            cand = np.minimum(xr, np.where(has, np.maximum(xr - vout[r], lim), xr - vout[r]))
        else:
            cand = xr - vout[r]
            exited = sel & (cand <= TOUCH)
        nx[r] = np.where(sel, cand, nx[r])
    # odometry registers each mover's displacement with a multiplicative error
    x_old = s.x.copy()
    x[fo] = nx
    noise = 1.0 + p.odometry_noise * SQRT12 * (uf[:, _R_ODO].reshape(B, N) - 0.5)
    s.odo += (s.x - x_old) * noise
    if arrived.any():
        rows = np.flatnonzero(arrived)
        k = fo[arrived_rank[rows], rows]
        mode[k] = _DIGGING
        ms[arrived_rank[rows], rows] = _DIGGING
        s.timer.reshape(-1)[k] = _uniform_duration(p.dig_time, uf[k, _R_DUR])
    if exited.any():
        k = fo[0, exited]
        carrying = s.carrying.reshape(-1)[k]
        timer = s.timer.reshape(-1)
        kl, ke = k[carrying], k[~carrying]
        mode[kl] = _DUMPING
        timer[kl] = _uniform_duration(p.dump_time, uf[kl, _R_DUR])
        mode[ke] = _EXIT_HOME
        timer[ke] = _uniform_duration(p.exit_home_time, uf[ke, _R_DUR])
        s.last_outcome.reshape(-1)[ke] = _O_UNSUCCESSFUL
        ms[0, exited] = mode[k]
        x[k] = OUTSIDE
        s.odo.reshape(-1)[k] = 0.0
    return fo, ms, nx, free


def _cluster_sizes(touch: np.ndarray, in_s: np.ndarray, prev_size: np.ndarray):
    """Clusters of touching robots in rank order.

    ``touch`` (N-1, B): rank r touches rank r + 1; ``in_s``, ``prev_size`` (N, B): in the
    tunnel, cluster size at the previous tick. Returns the (N, B) int64 size of each robot's
    cluster (0 outside the tunnel) and, at every rank, whether some robot from that rank up
    to the top of its cluster is in a larger cluster than before (read at the lowest rank
    of a cluster, it says whether the cluster formed or grew this tick).
    """
    N, B = in_s.shape
    if N <= 8:   # run lengths, one rank at a time
        below = np.ones((N, B), np.int64)
        above = np.ones((N, B), np.int64)
        for r in range(1, N):
            below[r] += touch[r - 1] * below[r - 1]
        for r in range(N - 2, -1, -1):
            above[r] += touch[r] * above[r + 1]
        size = (below + above - 1) * in_s
        grew = size > prev_size
        for r in range(N - 2, -1, -1):
            grew[r] |= touch[r] & grew[r + 1]
        return size, grew
    start = np.ones((N, B), bool)
    start[1:] = ~touch
    cid = np.cumsum(start & in_s, axis=0)             # cluster number within the tunnel
    cell = cid * B + np.arange(B)
    size = np.bincount(cell[in_s], minlength=(N + 1) * B)[cell] * in_s
    grew = np.bincount(cell[size > prev_size], minlength=(N + 1) * B)[cell] > 0
    return size, grew


def _contacts(p: TunnelParams, s: TunnelState, uf: np.ndarray, fo: np.ndarray, ms: np.ndarray,
              xs: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Phase 5: contact flags, clusters, jams, contact decisions, head-on maneuvers, wall contacts.

    ``fo``, ``ms``, ``xs``, ``free``: (N, B) rank order, modes, positions, free flags from the move.
    Returns the (B, N) mask of robots in the tunnel at the end of the tick.
    """
    B, N = s.mode.shape
    dt = p.dt
    contact = s.contact.reshape(-1)
    stall = s.stall.reshape(-1)
    partner = s.partner.reshape(-1)
    in_s = _in_tunnel(ms)
    touch = in_s[:-1] & in_s[1:] & (xs[1:] - xs[:-1] <= 1.0 + TOUCH)     # (N-1, B)
    if touch.any():
        false_row = np.zeros((1, B), bool)
        left = np.concatenate([false_row, touch])     # touching the robot one rank down
        contact_s = left | np.concatenate([touch, false_row])
        onset = contact_s & ~contact[fo]
        start = in_s & ~left                          # lowest robot of each cluster
        size_s, grew_s = _cluster_sizes(touch, in_s, s.cluster.reshape(-1)[fo])
        jam = start & (size_s >= 2)
        if jam.any():
            r, b = np.nonzero(jam)
            jam_cell = b * (N + 1) + size_s[r, b]
            np.add.at(s.jam_time.reshape(-1), jam_cell, dt)
            grew = grew_s[r, b]
            np.add.at(s.jam_count.reshape(-1), jam_cell[grew], 1)
        going_in = ms == _GOING_IN
        # a free robot going in is asked when a contact starts, and (unless it decides once per
        # contact) again every contact_time s that it stays blocked in contact (each bump is a new
        # collision); its timer counts that
        gi = going_in & free
        waiting = gi & contact_s & ~onset
        timer = s.timer.reshape(-1)
        wait = np.where(waiting, timer[fo] + dt, 0.0)
        again = waiting & (wait >= p.contact_time - 1e-9) & (not p.one_decision_per_contact)
        ask = (onset & gi) | again
        timer[fo[gi]] = np.where(again, 0.0, wait)[gi]
        starts = touch & going_in[:-1] & free[:-1] & ~ask[:-1] & (ms[1:] == _GOING_OUT) & free[1:]
        contact[fo] = contact_s
        s.cluster.reshape(-1)[fo] = size_s
        s.decision.reshape(-1)[fo[ask]] = _D_CONTACT
        if starts.any():
            r, b = np.nonzero(starts)
            i, j = fo[r, b], fo[r + 1, b]
            dur = _maneuver_duration(p, size_s[r, b], uf[i, _R_MAN])
            partner[i] = j - b * N
            partner[j] = i - b * N
            stall[i] = dur
            stall[j] = dur
    else:
        contact[:] = False
        s.cluster.reshape(-1)[fo] = in_s
        gi = (ms == _GOING_IN) & free
        s.timer.reshape(-1)[fo[gi]] = 0.0
    # robot-wall contacts and wheel slip
    inside = _in_tunnel(s.mode)
    maneuvering = (s.stall > 0.0) | (s.partner >= 0) | (s.mode == _EXIT_FACE)
    p_man = -np.expm1(-np.float64(p.wall_rate_maneuver) * dt)
    p_move = -np.expm1(-np.float64(p.wall_rate_move) * dt)
    uw = uf[:, _R_WALL].reshape(B, N)
    p_wall = np.where(maneuvering, p_man, p_move)
    s.wall[...] = inside & (uw < p_wall)
    if s.wall.any():
        w = np.flatnonzero(s.wall)   # u / p_wall is uniform on [0, 1) given a wall contact
        s.odo.reshape(-1)[w] += p.slip_noise * SQRT12 * (uw.reshape(-1)[w] / p_wall.reshape(-1)[w] - 0.5)
    return inside


def _grow(p: TunnelParams, s: TunnelState) -> None:
    """Phase 7: the face moves back 1 BL per grams_per_bl deposited; diggers follow it."""
    if not p.growing:
        return
    new = p.initial_length + np.floor(s.mass / p.grams_per_bl + 1e-9)
    rows = np.flatnonzero(new > s.length)
    if rows.size:
        grown = (new[rows] - s.length[rows])[:, None]
        follow = _at_face(s.mode[rows])
        s.x[rows] += np.where(follow, grown, 0.0)
        s.odo[rows] += np.where(follow, grown, 0.0)
        s.length[rows] = new[rows]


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
    idx = np.flatnonzero(go)
    if not idx.size:
        return ticks
    # The running tunnels are ticked as one compact sub-state, copied out of ``state`` once
    # and written back when they stop; every tick still draws the full (B, N) random block,
    # so a tunnel sees the same numbers as with tick(..., active=...) on the whole batch.
    whole = idx.size == B
    sub = state if whole else state.rows(idx)
    act = np.asarray(actions)[idx]
    noop = np.zeros((idx.size, N), np.int64)
    first = True
    while idx.size:
        u = draw_random(rng, B, N)
        _tick(params, sub, act if first else noop[:idx.size], u if whole else u[idx])
        ticks[idx] += 1
        first = False
        stop = (sub.decision != Decision.NONE).any(axis=1) | truncated(params, sub)
        if stop.any():
            if not whole:
                state.set_rows(idx[stop], sub.rows(np.flatnonzero(stop)))
            keep = np.flatnonzero(~stop)
            idx = idx[keep]
            if idx.size:
                sub = sub.rows(keep)
                whole = False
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
