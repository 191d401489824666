"""Slow reference implementation: one tunnel, plain Python loops, written to be read.

It is the executable statement of the model in ``docs/model.md`` ("One tick"). Each tick
it draws its random block ``u`` (shape ``(N, N_RANDOM)``, columns named by
:class:`tunnel_marl.model.core.R`) from the tunnel's stream with the plain-Python generator of
:mod:`tunnel_marl.model.stream` (key, tick count, robot, use), and it produces exactly the
trajectory of the compiled core (:func:`tunnel_marl.model.core.tick`) for one row. The tests
check that tick for tick. Arithmetic goes through numpy float64 scalars so the two agree
to the last bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .core import (
    ATTEMPT,
    N_RANDOM,
    OUTSIDE,
    SQRT12,
    TOUCH,
    R,
    TunnelState,
    attempt_end_probability,
    grab_probability,
    wall_probability,
)
from .params import TunnelParams
from .spaces import (
    LIFETIME_EDGES,
    N_ACTIVITIES,
    N_LENGTH_BINS,
    N_LIFETIME_BINS,
    Action,
    Activity,
    Decision,
    Mode,
    Outcome,
)
from .stream import uniform_py

f64 = np.float64


@dataclass
class Robot:
    mode: Mode = Mode.HOME
    decision: Decision = Decision.ENTER
    x: float = OUTSIDE
    timer: float = 0.0
    stall: float = 0.0
    partner: int = -1
    carrying: bool = False
    load: float = 0.0
    odo: float = 0.0
    length_meas: float = 1.0
    measured_trip: bool = False
    contact: bool = False
    wall: bool = False
    cluster: int = 0
    last_outcome: Outcome = Outcome.NONE
    trips: int = 0
    successes: int = 0
    rests: int = 0
    give_ups: int = 0
    drops: int = 0
    contact_decisions: int = 0
    deposited: float = 0.0
    time_outside: float = 0.0
    time_in_tunnel: float = 0.0
    time_contact: float = 0.0
    # diagnostics (never read by the rules)
    activity_time: list[float] = field(default_factory=lambda: [f64(0.0)] * N_ACTIVITIES)
    give_up_time: float = 0.0
    trip_start: float = 0.0

    @property
    def in_tunnel(self) -> bool:
        return self.mode in (Mode.GOING_IN, Mode.DIGGING, Mode.EXIT_FACE, Mode.GOING_OUT)

    @property
    def at_face(self) -> bool:
        return self.mode in (Mode.DIGGING, Mode.EXIT_FACE)

    @property
    def free(self) -> bool:
        """Not in a turn or a head-on maneuver."""
        return self.stall <= 0.0 and self.partner < 0


@dataclass
class ReferenceTunnel:
    """One tunnel with N robots."""

    params: TunnelParams
    key: int = 0
    """The tunnel's random stream (:func:`tunnel_marl.model.stream.stream_key_py` of seed and trial)."""
    ticks: int = 0
    """Ticks completed (the counter of the stream)."""
    t: float = 0.0
    length: float = 0.0
    mass: float = 0.0
    robots: list[Robot] = field(default_factory=list)
    jam_count: list[int] = field(default_factory=list)
    jam_time: list[float] = field(default_factory=list)
    # diagnostics: episodes of a cluster of size >= k (index k), docs/model.md "Diagnostics"
    jam_since: list[float] = field(default_factory=list)
    jam_lifetimes: list[list[int]] = field(default_factory=list)
    jam_starts_by_length: list[list[int]] = field(default_factory=list)
    time_at_length: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = self.params.n_robots
        self.length = f64(self.params.start_length)
        self.t = f64(0.0)
        self.mass = f64(0.0)
        self.robots = [Robot(length_meas=f64(self.params.initial_length), x=f64(OUTSIDE)) for _ in range(n)]
        self.jam_count = [0] * (n + 1)
        self.jam_time = [f64(0.0)] * (n + 1)
        self.jam_since = [f64(-1.0)] * (n + 1)
        self.jam_lifetimes = [[0] * N_LIFETIME_BINS for _ in range(n + 1)]
        self.jam_starts_by_length = [[0] * N_LENGTH_BINS for _ in range(n + 1)]
        self.time_at_length = [f64(0.0)] * N_LENGTH_BINS

    # ------------------------------------------------------------------
    def random_block(self) -> np.ndarray:
        """This tick's numbers, (N, N_RANDOM) float64: u[i, use] of the stream at the tick count."""
        n = len(self.robots)
        return np.array([[uniform_py(self.key, self.ticks, i, use) for use in range(N_RANDOM)]
                         for i in range(n)])

    def tick(self, actions) -> None:
        """Advance one tick. ``actions``: N ints."""
        p = self.params
        dt = f64(p.dt)
        u = self.random_block()
        self._decide(actions, u)
        self._timers(u)
        self._enter(u)
        order = self._move(u)
        self._contacts(u, order)
        for i, r in enumerate(self.robots):
            if r.in_tunnel:
                r.time_in_tunnel += dt
            else:
                r.time_outside += dt
            if r.contact:
                r.time_contact += dt
            a = self._activity(i, r)
            r.activity_time = [v + dt if k == a else v for k, v in enumerate(r.activity_time)]
        self.time_at_length[self._length_bin()] += dt
        self._grow()
        self.t += dt
        self.ticks += 1

    # Diagnostics --------------------------------------------------------
    def _length_bin(self) -> int:
        """Bin of the current length: [k, k+1) BL is bin k, the last bin open-ended."""
        return min(int(self.length), N_LENGTH_BINS - 1)

    def _activity(self, i: int, r: Robot) -> Activity:
        """What robot i did this tick, from its state at the end of the tick and whether the move
        phase changed its position."""
        if r.mode in (Mode.GOING_IN, Mode.GOING_OUT):
            if r.partner >= 0:
                return Activity.HEAD_ON
            if r.stall > 0.0:
                return Activity.TURN
            return Activity.TRAVEL if i in self._moved else Activity.WAITING
        outside = {Mode.ENTERING: Activity.ENTRANCE, Mode.DIGGING: Activity.DIG,
                   Mode.EXIT_FACE: Activity.EXIT_FACE, Mode.RESTING: Activity.REST}
        return outside.get(r.mode, Activity.HOME)   # HOME: dumping, leaving the deposit area, deciding

    def _jam_episodes(self, biggest: int) -> None:
        """For each k >= 2: an episode of size >= k lasts while some cluster has at least k robots; it
        starts (counted in the current length bin) in the first tick with one, and ends (its
        lifetime, now minus start, counted in its bin of LIFETIME_EDGES) in the first tick without."""
        for k in range(2, len(self.jam_since)):
            if biggest >= k and self.jam_since[k] < 0.0:
                self.jam_since[k] = self.t
                self.jam_starts_by_length[k][self._length_bin()] += 1
            elif biggest < k and self.jam_since[k] >= 0.0:
                life = self.t - self.jam_since[k]
                bin_ = max([j for j, edge in enumerate(LIFETIME_EDGES) if life >= edge] or [0])
                self.jam_lifetimes[k][bin_] += 1
                self.jam_since[k] = f64(-1.0)

    # Phase 1 ----------------------------------------------------------
    def _decide(self, actions, u) -> None:
        p = self.params
        for i, r in enumerate(self.robots):
            if r.decision == Decision.NONE:
                continue
            a = int(actions[i])
            if r.decision == Decision.ENTER:
                if a == Action.YIELD:
                    r.mode = Mode.RESTING
                    r.timer = f64(p.rest_time)
                else:
                    r.mode = Mode.ENTERING
                    r.timer = f64(0.0)   # counts the wait at the entrance
            else:  # contact decision, going in without pellets
                r.contact_decisions += 1
                q = self.robots[r.partner] if r.partner >= 0 else None   # after a failed head-on attempt
                if a == Action.YIELD:
                    r.give_ups += 1
                    r.give_up_time += self.t - r.trip_start   # s in the tunnel, wasted
                    r.mode = Mode.GOING_OUT
                    r.stall = f64(p.turn_time) * (f64(0.5) + u[i, R.MANEUVER])
                    if q is not None:
                        q.partner, q.stall, r.partner = -1, f64(0.0), -1
                elif q is not None:   # try the maneuver again
                    r.stall = q.stall = f64(ATTEMPT)
            r.decision = Decision.NONE

    # Phase 2 ----------------------------------------------------------
    def _timers(self, u) -> None:
        p = self.params
        dt = f64(p.dt)
        start_modes = [r.mode for r in self.robots]
        for i, r in enumerate(self.robots):
            mode = start_modes[i]
            if mode not in (Mode.RESTING, Mode.DIGGING, Mode.EXIT_FACE, Mode.DUMPING, Mode.EXIT_HOME):
                continue
            r.timer -= dt
            if r.timer > 1e-9:
                continue
            ud = u[i, R.DURATION]
            if mode == Mode.RESTING:
                r.rests += 1
                r.last_outcome = Outcome.RESTED
                r.mode, r.decision, r.timer = Mode.HOME, Decision.ENTER, 0.0
            elif mode == Mode.EXIT_HOME:
                r.mode, r.decision, r.timer = Mode.HOME, Decision.ENTER, 0.0
            elif mode == Mode.DIGGING:
                p_grab = grab_probability(p, r.cluster)   # robots queued in contact behind it push
                if u[i, R.GRAB] < p_grab:
                    r.carrying = True
                    u_load = u[i, R.GRAB] / p_grab   # uniform given the grab succeeded
                    spread = f64(p.load_spread) * (f64(2.0) * u_load - 1.0)
                    r.load = f64(p.load_mean) * (f64(1.0) + spread)
                    r.length_meas = r.odo + f64(0.5)
                    r.measured_trip = True
                    r.mode = Mode.EXIT_FACE
                    r.timer = f64(p.exit_face_time) * (f64(0.5) + ud)
                else:
                    r.timer = f64(p.dig_time) * (f64(0.5) + ud)
            elif mode == Mode.EXIT_FACE:
                # leave the face only into a clear lane (no robot travelling in the last BL)
                lane = self.length - f64(0.5) - 1.0 + TOUCH
                busy = any(q.mode in (Mode.GOING_IN, Mode.GOING_OUT) and q.x > lane for q in self.robots)
                r.timer = 0.0
                if not busy:
                    r.mode = Mode.GOING_OUT
            elif mode == Mode.DUMPING:
                self.mass += r.load
                r.deposited += r.load
                r.successes += 1
                r.last_outcome = Outcome.SUCCESS
                r.carrying, r.load = False, 0.0
                r.mode = Mode.EXIT_HOME
                r.timer = f64(p.exit_home_time) * (f64(0.5) + ud)
        # in-tunnel maneuvers
        for i, r in enumerate(self.robots):
            if r.partner < 0:
                if r.stall > 0.0:   # a turn after a give-up
                    r.stall -= dt
                    if r.stall <= 1e-9:
                        r.stall = f64(0.0)
            elif r.mode == Mode.GOING_IN and r.stall > 0.0:   # a head-on attempt ends by its hazard
                if u[i, R.MANEUVER] < self._p_attempt_end(r.cluster):
                    r.stall = self.robots[r.partner].stall = f64(0.0)
        for i, r in enumerate(self.robots):
            if r.partner < 0 or r.mode != Mode.GOING_IN or r.stall > 0.0:
                continue
            j = r.partner
            q = self.robots[j]
            if u[i, R.PASS] < p.pass_success:   # they squeeze past each other
                xi, xj = r.x, q.x
                r.x, q.x = xj, xi
                r.odo += xj - xi
                q.odo += xi - xj
                r.partner = q.partner = -1
            elif p.one_decision_per_contact:   # the pair tries again at once
                r.stall = q.stall = f64(ATTEMPT)
            else:   # a failed attempt is a new collision: the robot going in decides again
                r.decision = Decision.CONTACT
            if q.carrying and u[j, R.PASS] < p.drop_prob:   # the loaded robot drops its pellets
                q.carrying, q.load = False, f64(0.0)
                q.drops += 1

    def _p_attempt_end(self, size: int) -> float:
        """Probability that a head-on attempt in a cluster of ``size`` ends in one tick."""
        return attempt_end_probability(self.params, size)

    # Phase 3 ----------------------------------------------------------
    def _enter(self, u) -> None:
        dt = f64(self.params.dt)
        waiting = [i for i, r in enumerate(self.robots) if r.mode == Mode.ENTERING]
        if waiting and not any(r.in_tunnel and r.x < 1.0 - TOUCH for r in self.robots):
            # longest wait first; equal waits broken by half a tick of random jitter
            score = {i: self.robots[i].timer + f64(0.5) * dt * u[i, R.DURATION] for i in waiting}
            best = max(waiting, key=lambda i: (score[i], -i))
            r = self.robots[best]
            r.mode, r.x, r.odo, r.timer = Mode.GOING_IN, f64(0.0), f64(0.0), f64(0.0)
            r.trips += 1
            r.measured_trip = False
            r.trip_start = self.t
        for r in self.robots:
            if r.mode == Mode.ENTERING:
                r.timer += dt

    # Phase 4 ----------------------------------------------------------
    def _order(self) -> list[int]:
        """Robots in the chain by position (ties: index), then those at the face, then outside."""
        def key(i: int):
            r = self.robots[i]
            group = 0 if (r.in_tunnel and not r.at_face) else (1 if r.at_face else 2)
            return (group, r.x if group == 0 else 0.0, i)
        return sorted(range(len(self.robots)), key=key)

    def _move(self, u) -> list[int]:
        p = self.params
        rs = self.robots
        order = self._order()
        chain = [i for i in order if rs[i].in_tunnel and not rs[i].at_face]
        xf = self.length - f64(0.5)
        room = sum(r.at_face for r in rs) < p.face_capacity
        factor = p.speed_factors
        fg = f64(p.follow_gap)
        x0 = {i: rs[i].x for i in chain}
        new = dict(x0)
        inward = {i for i in chain if rs[i].mode == Mode.GOING_IN and rs[i].free}
        outward = {i for i in chain if rs[i].mode == Mode.GOING_OUT and rs[i].free}
        arrived, exited = set(), set()
        self._moved: set[int] = set()   # diagnostics: robots whose position this phase changes
        # pass A: inward movers, the one nearest the face first
        for k in range(len(chain) - 1, -1, -1):
            i = chain[k]
            if i not in inward:
                continue
            x = x0[i]
            if k + 1 < len(chain):
                a = chain[k + 1]
                if a in inward:    # keep follow_gap behind a robot moving the same way
                    limit = new[a] - 1.0 - (fg if new[a] > x0[a] else 0.0)
                elif a in outward:   # head-on: each may close half the gap
                    limit = x + max(x0[a] - x - 1.0, 0.0) * 0.5
                else:
                    limit = x0[a] - 1.0
                has = True
            else:
                limit = xf if room else xf - 1.0
                has = False
            cand = max(x, min(x + f64(p.speed_in) * f64(p.dt) * f64(factor[i]), limit))
            new[i] = cand
            if not has and room and cand >= xf - TOUCH:
                new[i] = xf
                arrived.add(i)
        # pass B: outward movers, the one nearest the entrance first
        for k in range(len(chain)):
            i = chain[k]
            if i not in outward:
                continue
            x = x0[i]
            if k >= 1 and chain[k - 1] not in exited:
                a = chain[k - 1]
                if a in outward:
                    limit = new[a] + 1.0 + (fg if new[a] < x0[a] else 0.0)
                elif a in inward:
                    limit = x - max(x - x0[a] - 1.0, 0.0) * 0.5
                else:
                    limit = x0[a] + 1.0
            else:
                limit = -np.inf
            cand = min(x, max(x - f64(p.speed_out) * f64(p.dt) * f64(factor[i]), limit))
            new[i] = cand
            if cand <= TOUCH:
                exited.add(i)
        for i in chain:
            r = rs[i]
            if i in inward or i in outward:
                if new[i] != x0[i]:
                    self._moved.add(i)
                dx = new[i] - x0[i]
                r.odo = r.odo + dx * (f64(1.0) + f64(p.odometry_noise) * SQRT12 * (u[i, R.ODOMETRY] - 0.5))
                r.x = new[i]
            if i in arrived:
                r.mode = Mode.DIGGING
                r.timer = f64(p.dig_time) * (f64(0.5) + u[i, R.DURATION])
            if i in exited:
                if r.carrying:
                    r.mode = Mode.DUMPING
                    r.timer = f64(p.dump_time) * (f64(0.5) + u[i, R.DURATION])
                else:
                    r.mode = Mode.EXIT_HOME
                    r.timer = f64(p.exit_home_time) * (f64(0.5) + u[i, R.DURATION])
                    r.last_outcome = Outcome.UNSUCCESSFUL
                r.x, r.odo = f64(OUTSIDE), f64(0.0)
        return order

    # Phase 5 ----------------------------------------------------------
    def _contacts(self, u, order: list[int]) -> None:
        p = self.params
        rs = self.robots
        dt = f64(p.dt)
        inside = [i for i in order if rs[i].in_tunnel]   # same order as the move phase
        n = len(inside)
        touch = [rs[inside[k + 1]].x - rs[inside[k]].x <= 1.0 + TOUCH for k in range(n - 1)]
        contact = {i: False for i in range(len(rs))}
        for k in range(n - 1):
            if touch[k]:
                contact[inside[k]] = contact[inside[k + 1]] = True
        # clusters: runs of touching robots
        clusters: list[list[int]] = []
        for k, i in enumerate(inside):
            if k > 0 and touch[k - 1]:
                clusters[-1].append(i)
            else:
                clusters.append([i])
        onset = {i: contact[i] and not rs[i].contact for i in range(len(rs))}
        size = {i: 0 for i in range(len(rs))}
        for c in clusters:
            for i in c:
                size[i] = len(c)
            if len(c) >= 2:
                self.jam_time[len(c)] += dt
                if any(rs[i].cluster < len(c) for i in c):   # formed or grew this tick
                    self.jam_count[len(c)] += 1
        self._jam_episodes(max([len(c) for c in clusters] or [0]))
        # a free robot going in is asked when a contact starts, and (unless it decides once per
        # contact) again every contact_time s that it stays blocked in contact (a new collision)
        ask = {}
        for i, r in enumerate(rs):
            ask[i] = False
            if r.mode != Mode.GOING_IN or not r.free:
                continue
            if onset[i]:
                r.timer, ask[i] = f64(0.0), True
            elif contact[i]:
                r.timer += dt
                if r.timer >= p.contact_time - 1e-9 and not p.one_decision_per_contact:
                    r.timer, ask[i] = f64(0.0), True
            else:
                r.timer = f64(0.0)
        if p.collision_time > 0.0:   # a collision costs each robot in it a maneuver (none when 0)
            for i, r in enumerate(rs):
                if not onset[i]:
                    continue
                maneuver = f64(p.collision_time) * (f64(0.5) + u[i, R.MANEUVER])
                if r.mode in (Mode.GOING_IN, Mode.GOING_OUT) and r.free:
                    r.stall = maneuver
                elif r.at_face:
                    r.timer += maneuver
        starts = []
        for k in range(n - 1):
            lo, hi = rs[inside[k]], rs[inside[k + 1]]
            if (touch[k] and lo.mode == Mode.GOING_IN and lo.free and not ask[inside[k]]
                    and hi.mode == Mode.GOING_OUT and hi.free):
                starts.append((inside[k], inside[k + 1]))
        for i, r in enumerate(rs):
            r.contact = contact[i]
            r.cluster = size[i]
            if ask[i]:
                r.decision = Decision.CONTACT
        for i, j in starts:
            rs[i].partner, rs[j].partner = j, i
            rs[i].stall = rs[j].stall = f64(ATTEMPT)
        for i, r in enumerate(rs):
            maneuvering = r.stall > 0.0 or r.partner >= 0 or r.mode == Mode.EXIT_FACE
            p_wall = wall_probability(p, maneuvering)
            r.wall = bool(r.in_tunnel and u[i, R.WALL] < p_wall)
            if r.wall:   # the slip error reuses the wall draw: u / p_wall is uniform given a contact
                r.odo += f64(p.slip_noise) * SQRT12 * (u[i, R.WALL] / p_wall - 0.5)

    # Phase 6 ----------------------------------------------------------
    def _grow(self) -> None:
        p = self.params
        if not p.growing:
            return
        new = f64(p.initial_length) + np.floor(self.mass / f64(p.grams_per_bl) + 1e-9)
        grown = new - self.length
        if grown > 0:
            for r in self.robots:
                if r.at_face:
                    r.x += grown
                    r.odo += grown
            self.length = new

    # ------------------------------------------------------------------
    _ROBOT_FIELDS = ("mode", "decision", "x", "timer", "stall", "partner", "carrying", "load", "odo",
                     "length_meas", "measured_trip", "contact", "wall", "cluster", "last_outcome", "trips",
                     "successes", "rests", "give_ups", "drops", "contact_decisions", "deposited",
                     "time_outside", "time_in_tunnel", "time_contact", "activity_time", "give_up_time",
                     "trip_start")
    _TUNNEL_LISTS = ("jam_count", "jam_time", "jam_since", "jam_lifetimes", "jam_starts_by_length",
                     "time_at_length")

    @classmethod
    def from_state(cls, params: TunnelParams, state: TunnelState, row: int) -> ReferenceTunnel:
        """The tunnel in row ``row`` of a core state, as a reference tunnel."""
        t = cls(params, key=int(state.key[row]), ticks=int(state.tick[row]))
        t.t, t.length, t.mass = f64(state.t[row]), f64(state.length[row]), f64(state.mass[row])
        kinds = {"mode": Mode, "decision": Decision, "last_outcome": Outcome}
        for i, robot in enumerate(t.robots):
            for name in cls._ROBOT_FIELDS:
                value = getattr(state, name)[row, i]
                if name == "activity_time":
                    setattr(robot, name, [f64(v) for v in value])
                    continue
                value = kinds[name](int(value)) if name in kinds else value.item()
                setattr(robot, name, f64(value) if isinstance(value, float) else value)
        for name in cls._TUNNEL_LISTS:
            a = getattr(state, name)[row]
            setattr(t, name, a.tolist() if a.dtype.kind == "i" else [f64(v) for v in a])
        return t

    def to_state(self) -> TunnelState:
        """This tunnel as a one-row core state (for comparison with the compiled core)."""
        from .core import init_state

        s = init_state(self.params, 1)
        s.key[0], s.tick[0] = self.key, self.ticks
        s.t[0], s.length[0], s.mass[0] = self.t, self.length, self.mass
        for name in self._ROBOT_FIELDS:
            getattr(s, name)[0] = [getattr(r, name) for r in self.robots]
        for name in self._TUNNEL_LISTS:
            getattr(s, name)[0] = getattr(self, name)
        return s
