"""Compiled per-tunnel loops of the model (numba, nopython, ``cache=True``); wrapped by :mod:`.core`.

Contract
--------
* Each function works on one tunnel ``b`` of the state tuple ``S`` (the arrays of
  :class:`tunnel_marl.model.core.TunnelState` in field order, indexed by the ``F_*``
  constants) and writes it in place; the threaded entry points step a slice ``[lo, hi)`` of the
  tunnels with the GIL released, and :func:`tunnel_marl.model.core.on_threads` gives the slices
  of a batch to threads. Tunnels never read each other, so a tunnel's result does not depend on
  the batch, the thread count or the order the threads take the tunnels in.
* ``M = (P, vin, vout, p_attempt_end, p_wall, p_grab)`` holds the model parameters, built once per
  :class:`~tunnel_marl.model.params.TunnelParams` by :func:`tunnel_marl.model.core.model_arrays`:
  ``P`` float64 scalars indexed by the ``P_*`` constants, ``vin``/``vout`` (N,) BL per
  tick by robot, ``p_attempt_end`` (N+1,) the per-tick probability that a head-on attempt
  ends, by the size of the cluster it is in,
  ``p_wall`` (2,) the per-tick wall-contact probability travelling / maneuvering,
  ``p_grab`` (N+1,) the probability that a grab succeeds, by the size of the digger's cluster.
* Random numbers are drawn on demand from the tunnel's stream
  (:func:`tunnel_marl.model.stream.uniform` of the row's key, its tick count, the robot and a
  column of :class:`tunnel_marl.model.core.R`).
* The phases are those of ``docs/model.md`` ("One tick") in the order and with the
  arithmetic of :mod:`tunnel_marl.model.reference`, which is the spec: the two agree bit for
  bit (no ``fastmath``; IEEE float64 throughout).
* No allocation inside the tick: the per-tunnel scratch ``W`` (:func:`scratch`) is
  allocated once per tunnel per call.
* The model only: the controllers' decisions (Python and compiled) and the compiled trial loop
  that calls them at the stops of a gliding :func:`tick_loop` live in :mod:`tunnel_marl.policies`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .jit_cache import ensure_fresh
from .spaces import LIFETIME_EDGES, N_LENGTH_BINS, OBS, Action, Activity, Decision, Mode, Outcome
from .stream import uniform

kjit = njit(cache=True, _nrt=False)
"""The decorator of the kernel's non-allocating functions: compiled without numba's reference
counting (``_nrt=False``). Passing the state tuple of ~40 arrays to a function with reference
counting costs an atomic increment and decrement per array per call, about 0.7 us, which is
more than a whole tick of one tunnel; these functions never allocate, so they need none."""

kjit_inline = njit(cache=True, _nrt=False, inline="always")
""":data:`kjit` for the phases of a tick and their helpers that take the state tuple, inlined (in
numba's IR) into the loops of ticks (:func:`tick_loop`): a call that passes the state tuple passes
its arrays' ~350 fields one by one, so a tick makes no such call (none per phase, none per random
number). The compiled trial loop's stop, with the controller's rule in it, uses it too
(:mod:`tunnel_marl.policies.compiled` inlines it into its loop of ticks), for the same reason.
Helpers of a few numbers (:func:`_in_tunnel`, the stream's ``uniform``) are plain :data:`kjit`
functions, which LLVM inlines by itself: numba's IR inlining copies the callee at every call site,
which costs compile time and buys no speed there."""

# --- state fields (order of TunnelState) -------------------------------------------------
STATE_FIELDS: tuple[str, ...] = (
    "t", "length", "mass", "key", "tick", "mode", "decision", "x", "timer", "stall", "partner",
    "carrying", "load", "odo", "length_meas", "measured_trip", "contact", "wall", "cluster",
    "last_outcome", "trips", "successes", "rests", "give_ups", "drops", "contact_decisions",
    "deposited", "time_outside", "time_in_tunnel", "time_contact", "jam_count", "jam_time",
    "activity_time", "give_up_time", "trip_start", "jam_since", "jam_lifetimes", "jam_starts_by_length",
    "time_at_length")
(F_T, F_LENGTH, F_MASS, F_KEY, F_TICK, F_MODE, F_DECISION, F_X, F_TIMER, F_STALL, F_PARTNER,
 F_CARRYING, F_LOAD, F_ODO, F_LENGTH_MEAS, F_MEASURED, F_CONTACT, F_WALL, F_CLUSTER,
 F_OUTCOME, F_TRIPS, F_SUCCESSES, F_RESTS, F_GIVE_UPS, F_DROPS, F_CONTACT_DECISIONS,
 F_DEPOSITED, F_TIME_OUTSIDE, F_TIME_IN, F_TIME_CONTACT, F_JAM_COUNT, F_JAM_TIME,
 F_ACTIVITY, F_GIVE_UP_TIME, F_TRIP_START, F_JAM_SINCE, F_JAM_LIFETIMES, F_JAM_STARTS,
 F_TIME_AT_LENGTH) = range(len(STATE_FIELDS))

# --- scalar parameters in P ---------------------------------------------------------------
PARAM_SLOTS: tuple[str, ...] = (
    "dt", "trial_duration", "initial_length", "grams_per_bl", "growing", "face_capacity",
    "follow_gap", "dig_time", "load_mean", "load_spread", "exit_face_time",
    "dump_time", "exit_home_time", "turn_time", "rest_time", "contact_time", "pass_success",
    "drop_prob", "one_decision_per_contact", "odometry_noise", "slip_noise", "collision_time")
(P_DT, P_DURATION, P_L0, P_GRAMS_PER_BL, P_GROWING, P_FACE_CAPACITY, P_FOLLOW_GAP, P_DIG,
 P_LOAD_MEAN, P_LOAD_SPREAD, P_EXIT_FACE, P_DUMP, P_EXIT_HOME, P_TURN, P_REST, P_CONTACT_TIME,
 P_PASS, P_DROP, P_ONCE, P_ODO_NOISE, P_SLIP_NOISE, P_COLLISION) = range(len(PARAM_SLOTS))

# --- named codes as plain ints (compile-time constants) ----------------------------------
HOME, RESTING, ENTERING, GOING_IN, DIGGING, EXIT_FACE, GOING_OUT, DUMPING, EXIT_HOME = (int(m) for m in Mode)
D_NONE, D_ENTER, D_CONTACT = (int(d) for d in Decision)
GO, YIELD = int(Action.GO), int(Action.YIELD)
(A_TRAVEL, A_WAITING, A_HEAD_ON, A_TURN, A_ENTRANCE, A_DIG, A_EXIT_FACE, A_REST,
 A_HOME) = (int(a) for a in Activity)
EDGES = np.array(LIFETIME_EDGES, np.float64)
"""s, lower edges of the jam-lifetime bins (a compile-time constant array)."""
LAST_LENGTH_BIN = N_LENGTH_BINS - 1
MODE_ACTIVITY = np.array([A_HOME if m == Mode.HOME else A_REST if m == Mode.RESTING
                          else A_ENTRANCE if m == Mode.ENTERING else A_DIG if m == Mode.DIGGING
                          else A_EXIT_FACE if m == Mode.EXIT_FACE
                          else A_TRAVEL if m in (Mode.GOING_IN, Mode.GOING_OUT) else A_HOME
                          for m in Mode], np.int64)
"""Activity of each Mode (a compile-time constant array); TRAVEL for the lane's modes is refined by
:func:`_activity` (HOME: dumping, leaving the deposit area, deciding at home)."""
O_SUCCESS, O_UNSUCCESSFUL, O_RESTED = int(Outcome.SUCCESS), int(Outcome.UNSUCCESSFUL), int(Outcome.RESTED)
# columns of tunnel_marl.model.core.R (asserted there)
U_DURATION, U_GRAB, U_MANEUVER, U_PASS, U_WALL, U_ODOMETRY = range(6)
TOUCH = 1e-6
OUTSIDE = -1.0
SQRT12 = float(np.sqrt(12.0))
NEVER = np.iinfo(np.int64).max
"""A tick limit that is never reached."""

# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------
@kjit_inline
def _u(S, b, i, use):
    """This tick's number of robot i of tunnel b for one use."""
    return uniform(S[F_KEY][b], S[F_TICK][b], i, use)


@kjit
def _in_tunnel(m):
    return m == GOING_IN or m == DIGGING or m == EXIT_FACE or m == GOING_OUT


@kjit
def _at_face(m):
    return m == DIGGING or m == EXIT_FACE


@kjit_inline
def _free(S, b, i):
    """Not in a turn or a head-on maneuver."""
    return S[F_STALL][b, i] <= 0.0 and S[F_PARTNER][b, i] < 0


ATTEMPT = 1.0
"""``stall`` of both robots of a head-on pair while an attempt is under way (a flag: an attempt
has no drawn duration, it ends by the hazard of :func:`_attempt_ends`)."""


@kjit
def _attempt_ends(M, size, u):
    """A head-on attempt in a cluster of ``size`` robots ends this tick: ``u`` below the per-tick
    end probability of that size (memoryless, so a cluster that shrinks dissolves faster at once)."""
    return u < M[3][size]


@njit(cache=True)
def scratch(n):
    """(order, inside, size) int64, (x0, new) float64, (inward, outward, arrived, exited, contact, ask)
    bool, each (N,); then the glide's (:func:`_glide_bound`): (kind, activity, jams) int64 and
    (velocity) float64, each (N,), ``meta`` (2,) int64: the number of robots in the tunnel
    (written by the contact phase) and of jams (clusters of 2 or more), and (leader) int64 (N,)."""
    return (np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64),
            np.empty(n), np.empty(n),
            np.empty(n, np.bool_), np.empty(n, np.bool_), np.empty(n, np.bool_), np.empty(n, np.bool_),
            np.empty(n, np.bool_), np.empty(n, np.bool_),
            np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n),
            np.zeros(2, np.int64), np.empty(n, np.int64))


# ---------------------------------------------------------------------------
# one tick of one tunnel
# ---------------------------------------------------------------------------
@kjit_inline
def _walls_account(b, M, S, W):
    """The wall contacts of phase 5, then phase 6 (time accounting, by where the robot is at the end
    of the tick), robot by robot in one pass: neither reads what the other writes. Returns whether
    a robot has a decision pending."""
    dt = M[0][P_DT]
    mode, decision = S[F_MODE], S[F_DECISION]
    asked = False
    for i in range(mode.shape[1]):
        if _in_tunnel(mode[b, i]):   # robot-wall contacts and wheel slip
            _wall(b, M, S, i)
        else:
            S[F_WALL][b, i] = False
        _account_robot(b, S, i, _activity(b, S, W, i), dt)
        if decision[b, i] != D_NONE:
            asked = True
    S[F_TIME_AT_LENGTH][b, _length_bin(S, b)] += dt
    return asked


@kjit_inline
def _account_robot(b, S, i, a, dt):
    """Robot i's share of phase 6: a tick of dt s in or outside the tunnel, in contact, at activity a."""
    if _in_tunnel(S[F_MODE][b, i]):
        S[F_TIME_IN][b, i] += dt
    else:
        S[F_TIME_OUTSIDE][b, i] += dt
    if S[F_CONTACT][b, i]:
        S[F_TIME_CONTACT][b, i] += dt
    S[F_ACTIVITY][b, i, a] += dt


@kjit_inline
def _length_bin(S, b):
    """Bin of tunnel b's current length: [k, k+1) BL is bin k, the last bin open-ended."""
    return min(int(S[F_LENGTH][b]), LAST_LENGTH_BIN)


@kjit_inline
def _activity(b, S, W, i):
    """Activity of robot i at the end of the tick (diagnostics only); W[3], W[4]: its position before
    and after this tick's move phase."""
    a = MODE_ACTIVITY[S[F_MODE][b, i]]
    if a == A_TRAVEL:   # in the lane
        if S[F_PARTNER][b, i] >= 0:
            a = A_HEAD_ON
        elif S[F_STALL][b, i] > 0.0:
            a = A_TURN
        elif W[4][i] == W[3][i]:
            a = A_WAITING
    return a


@kjit
def _lifetime_bin(life):
    """Bin of a jam lifetime (s) in EDGES: the last edge <= life (bin 0 for shorter ones)."""
    k = 0
    while k + 1 < EDGES.size and life >= EDGES[k + 1]:
        k += 1
    return k


@kjit_inline
def _jam_episodes(b, S, biggest):
    """Diagnostics of phase 5: for each k >= 2, an episode of size >= k lasts while the tunnel has a
    cluster of at least k robots (``biggest`` this tick); it starts (counted by the tunnel's length
    bin) in the first tick with one and ends, its lifetime binned, in the first tick without."""
    since = S[F_JAM_SINCE]
    if biggest < 2 and (since.shape[1] < 3 or since[b, 2] < 0.0):   # no jam, none open (most ticks)
        return
    t = S[F_T][b]
    for k in range(2, since.shape[1]):
        if biggest >= k:
            if since[b, k] < 0.0:
                since[b, k] = t
                S[F_JAM_STARTS][b, k, _length_bin(S, b)] += 1
        elif since[b, k] >= 0.0:
            S[F_JAM_LIFETIMES][b, k, _lifetime_bin(t - since[b, k])] += 1
            since[b, k] = -1.0


@kjit_inline
def _decide(b, M, S, act):
    """Phase 1: pending decisions take the robots' actions."""
    P = M[0]
    mode, decision, timer, stall, partner = S[F_MODE], S[F_DECISION], S[F_TIMER], S[F_STALL], S[F_PARTNER]
    for i in range(mode.shape[1]):
        d = decision[b, i]
        if d == D_NONE:
            continue
        a = act[i]
        if d == D_ENTER:
            if a == YIELD:
                mode[b, i] = RESTING
                timer[b, i] = P[P_REST]
            else:
                mode[b, i] = ENTERING
                timer[b, i] = 0.0   # counts the wait at the entrance
        else:   # contact decision, going in without pellets
            S[F_CONTACT_DECISIONS][b, i] += 1
            j = partner[b, i]       # >= 0 after a failed head-on attempt
            if a == YIELD:
                S[F_GIVE_UPS][b, i] += 1
                S[F_GIVE_UP_TIME][b, i] += S[F_T][b] - S[F_TRIP_START][b, i]   # s in, wasted
                mode[b, i] = GOING_OUT
                stall[b, i] = P[P_TURN] * (0.5 + _u(S, b, i, U_MANEUVER))
                if j >= 0:
                    partner[b, j] = -1
                    stall[b, j] = 0.0
                    partner[b, i] = -1
            elif j >= 0:            # try the maneuver again
                stall[b, i] = ATTEMPT
                stall[b, j] = ATTEMPT
        decision[b, i] = D_NONE


@kjit_inline
def _timers(b, M, S):
    """Phase 2: timed modes count down and end; in-tunnel maneuvers count down and resolve. Returns
    whether a robot dumped its pellets (the tunnel's mass changed)."""
    P = M[0]
    dt = P[P_DT]
    mode, decision, timer, x = S[F_MODE], S[F_DECISION], S[F_TIMER], S[F_X]
    carrying, load = S[F_CARRYING], S[F_LOAD]
    N = mode.shape[1]
    dumped = False
    for i in range(N):
        m = mode[b, i]
        if not (m == RESTING or m == DIGGING or m == EXIT_FACE or m == DUMPING or m == EXIT_HOME):
            continue
        timer[b, i] -= dt
        if timer[b, i] > 1e-9:
            continue
        if m == RESTING:
            S[F_RESTS][b, i] += 1
            S[F_OUTCOME][b, i] = O_RESTED
            mode[b, i] = HOME
            decision[b, i] = D_ENTER
            timer[b, i] = 0.0
        elif m == EXIT_HOME:
            mode[b, i] = HOME
            decision[b, i] = D_ENTER
            timer[b, i] = 0.0
        elif m == DIGGING:
            ug = _u(S, b, i, U_GRAB)
            p_grab = M[5][S[F_CLUSTER][b, i]]   # robots queued in contact behind it push
            if ug < p_grab:
                carrying[b, i] = True
                u_load = ug / p_grab   # uniform given the grab succeeded
                spread = P[P_LOAD_SPREAD] * (2.0 * u_load - 1.0)
                load[b, i] = P[P_LOAD_MEAN] * (1.0 + spread)
                S[F_LENGTH_MEAS][b, i] = S[F_ODO][b, i] + 0.5
                S[F_MEASURED][b, i] = True
                mode[b, i] = EXIT_FACE
                timer[b, i] = P[P_EXIT_FACE] * (0.5 + _u(S, b, i, U_DURATION))
            else:
                timer[b, i] = P[P_DIG] * (0.5 + _u(S, b, i, U_DURATION))
        elif m == EXIT_FACE:
            # leave the face only into a clear lane (no robot travelling in the last BL)
            lane = S[F_LENGTH][b] - 0.5 - 1.0 + TOUCH
            busy = False
            for q in range(N):
                mq = mode[b, q]
                if (mq == GOING_IN or mq == GOING_OUT) and x[b, q] > lane:
                    busy = True
            timer[b, i] = 0.0
            if not busy:
                mode[b, i] = GOING_OUT
        else:   # DUMPING
            dumped = True
            S[F_MASS][b] += load[b, i]
            S[F_DEPOSITED][b, i] += load[b, i]
            S[F_SUCCESSES][b, i] += 1
            S[F_OUTCOME][b, i] = O_SUCCESS
            carrying[b, i] = False
            load[b, i] = 0.0
            mode[b, i] = EXIT_HOME
            timer[b, i] = P[P_EXIT_HOME] * (0.5 + _u(S, b, i, U_DURATION))
    # in-tunnel maneuvers
    stall, partner, odo = S[F_STALL], S[F_PARTNER], S[F_ODO]
    for i in range(N):
        if partner[b, i] < 0:
            if stall[b, i] > 0.0:   # a turn after a give-up
                stall[b, i] -= dt
                if stall[b, i] <= 1e-9:
                    stall[b, i] = 0.0
        elif mode[b, i] == GOING_IN and stall[b, i] > 0.0:   # a head-on attempt, by the cluster's size now
            if _attempt_ends(M, S[F_CLUSTER][b, i], _u(S, b, i, U_MANEUVER)):
                stall[b, i] = 0.0
                stall[b, partner[b, i]] = 0.0
    for i in range(N):
        if partner[b, i] < 0 or mode[b, i] != GOING_IN or stall[b, i] > 0.0:
            continue
        j = partner[b, i]
        if _u(S, b, i, U_PASS) < P[P_PASS]:   # they squeeze past each other
            xi, xj = x[b, i], x[b, j]
            x[b, i] = xj
            x[b, j] = xi
            odo[b, i] += xj - xi
            odo[b, j] += xi - xj
            partner[b, i] = -1
            partner[b, j] = -1
        elif P[P_ONCE] != 0.0:                 # the pair tries again at once
            stall[b, i] = ATTEMPT
            stall[b, j] = ATTEMPT
        else:   # a failed attempt is a new collision: the robot going in decides again
            decision[b, i] = D_CONTACT
        if carrying[b, j] and _u(S, b, j, U_PASS) < P[P_DROP]:   # the loaded robot drops its pellets
            carrying[b, j] = False
            load[b, j] = 0.0
            S[F_DROPS][b, j] += 1
    return dumped


@kjit_inline
def _enter(b, M, S):
    """Phase 3: if the first BL is free, the robot that has waited longest enters (ties: jitter, index)."""
    P = M[0]
    dt = P[P_DT]
    mode, x, timer = S[F_MODE], S[F_X], S[F_TIMER]
    N = mode.shape[1]
    best = -1
    occupied = False
    for i in range(N):
        if _in_tunnel(mode[b, i]) and x[b, i] < 1.0 - TOUCH:
            occupied = True
    if not occupied:
        best_score = -np.inf
        for i in range(N):
            if mode[b, i] == ENTERING:
                score = timer[b, i] + 0.5 * dt * _u(S, b, i, U_DURATION)
                if best < 0 or score > best_score:
                    best, best_score = i, score
    if best >= 0:
        mode[b, best] = GOING_IN
        x[b, best] = 0.0
        S[F_ODO][b, best] = 0.0
        timer[b, best] = 0.0
        S[F_TRIPS][b, best] += 1
        S[F_MEASURED][b, best] = False
        S[F_TRIP_START][b, best] = S[F_T][b]
    for i in range(N):
        if mode[b, i] == ENTERING:
            timer[b, i] += dt


@kjit_inline
def _order(b, S, order):
    """Fill ``order`` with the robots in the chain by position (ties: index), then at the face, then
    outside (insertion sort on N elements). Returns the length of the chain."""
    mode, x = S[F_MODE], S[F_X]
    N = mode.shape[1]
    n_chain = 0
    for i in range(N):
        m = mode[b, i]
        g = 0 if (m == GOING_IN or m == GOING_OUT) else (1 if _at_face(m) else 2)
        if g == 0:
            n_chain += 1
        xi = x[b, i] if g == 0 else 0.0
        k = i
        while k > 0:
            j = order[k - 1]
            mj = mode[b, j]
            gj = 0 if (mj == GOING_IN or mj == GOING_OUT) else (1 if _at_face(mj) else 2)
            xj = x[b, j] if gj == 0 else 0.0
            if gj > g or (gj == g and xj > xi):
                order[k] = j
                k -= 1
            else:
                break
        order[k] = i
    return n_chain


@kjit_inline
def _odometry(b, M, S, i, dx):
    """Robot i's odometry counts a move of dx BL with this tick's relative error."""
    odo = S[F_ODO]
    odo[b, i] = odo[b, i] + dx * (1.0 + M[0][P_ODO_NOISE] * SQRT12 * (_u(S, b, i, U_ODOMETRY) - 0.5))


@kjit_inline
def _move(b, M, S, W):
    """Phase 4: travel along the tunnel with single-file blocking."""
    P, vin, vout = M[0], M[1], M[2]
    order, x0, new = W[0], W[3], W[4]
    inward, outward, arrived, exited = W[5], W[6], W[7], W[8]
    mode, x, odo, timer = S[F_MODE], S[F_X], S[F_ODO], S[F_TIMER]
    N = mode.shape[1]
    n = _order(b, S, order)   # the chain is order[:n]
    xf = S[F_LENGTH][b] - 0.5
    at_face = 0
    for i in range(N):
        if _at_face(mode[b, i]):
            at_face += 1
    room = at_face < P[P_FACE_CAPACITY]
    fg = P[P_FOLLOW_GAP]
    for i in range(N):
        free = _free(S, b, i)
        inward[i] = mode[b, i] == GOING_IN and free
        outward[i] = mode[b, i] == GOING_OUT and free
        arrived[i] = False
        exited[i] = False
        x0[i] = x[b, i]
        new[i] = x[b, i]
    # pass A: inward movers, the one nearest the face first
    for k in range(n - 1, -1, -1):
        i = order[k]
        if not inward[i]:
            continue
        xi = x0[i]
        has = k + 1 < n
        if has:
            a = order[k + 1]
            if inward[a]:     # keep follow_gap behind a robot moving the same way
                limit = new[a] - 1.0 - (fg if new[a] > x0[a] else 0.0)
            elif outward[a]:  # head-on: each may close half the gap
                limit = xi + max(x0[a] - xi - 1.0, 0.0) * 0.5
            else:
                limit = x0[a] - 1.0
        else:
            limit = xf if room else xf - 1.0
        cand = max(xi, min(xi + vin[i], limit))
        new[i] = cand
        if not has and room and cand >= xf - TOUCH:
            new[i] = xf
            arrived[i] = True
    # pass B: outward movers, the one nearest the entrance first
    for k in range(n):
        i = order[k]
        if not outward[i]:
            continue
        xi = x0[i]
        if k >= 1 and not exited[order[k - 1]]:
            a = order[k - 1]
            if outward[a]:
                limit = new[a] + 1.0 + (fg if new[a] < x0[a] else 0.0)
            elif inward[a]:
                limit = xi - max(xi - x0[a] - 1.0, 0.0) * 0.5
            else:
                limit = x0[a] + 1.0
        else:
            limit = -np.inf
        cand = min(xi, max(xi - vout[i], limit))
        new[i] = cand
        if cand <= TOUCH:
            exited[i] = True
    for k in range(n):
        i = order[k]
        if inward[i] or outward[i]:
            _odometry(b, M, S, i, new[i] - x0[i])
            x[b, i] = new[i]
        if arrived[i]:
            mode[b, i] = DIGGING
            timer[b, i] = P[P_DIG] * (0.5 + _u(S, b, i, U_DURATION))
        if exited[i]:
            if S[F_CARRYING][b, i]:
                mode[b, i] = DUMPING
                timer[b, i] = P[P_DUMP] * (0.5 + _u(S, b, i, U_DURATION))
            else:
                mode[b, i] = EXIT_HOME
                timer[b, i] = P[P_EXIT_HOME] * (0.5 + _u(S, b, i, U_DURATION))
                S[F_OUTCOME][b, i] = O_UNSUCCESSFUL
            x[b, i] = OUTSIDE
            odo[b, i] = 0.0


@kjit_inline
def _contacts(b, M, S, W):
    """Phase 5 but its wall contacts (:func:`_walls_account`): contact flags, clusters, jams, contact
    decisions, collision maneuvers, head-on maneuvers."""
    P = M[0]
    dt = P[P_DT]
    order, inside, size = W[0], W[1], W[2]
    contact_new, ask = W[9], W[10]
    mode, x, timer, stall, partner = S[F_MODE], S[F_X], S[F_TIMER], S[F_STALL], S[F_PARTNER]
    contact, cluster = S[F_CONTACT], S[F_CLUSTER]
    N = mode.shape[1]
    n = 0
    for k in range(N):   # same order as the move phase
        if _in_tunnel(mode[b, order[k]]):
            inside[n] = order[k]
            n += 1
        contact_new[k] = False   # (k as a robot index)
        size[k] = 0
    # clusters: runs of touching robots (touch: the next one is within 1 BL + TOUCH)
    start = 0
    biggest = 0
    while start < n:
        end = start
        while end + 1 < n and x[b, inside[end + 1]] - x[b, inside[end]] <= 1.0 + TOUCH:
            end += 1
        c = end - start + 1
        biggest = max(biggest, c)
        grew = False
        for k in range(start, end + 1):
            i = inside[k]
            size[i] = c
            contact_new[i] = c >= 2
            if cluster[b, i] < c:
                grew = True
        if c >= 2:
            S[F_JAM_TIME][b, c] += dt
            if grew:   # formed or grew this tick
                S[F_JAM_COUNT][b, c] += 1
        start = end + 1
    _jam_episodes(b, S, biggest)
    # a free robot going in is asked when a contact starts, and (unless it decides once per
    # contact) again every contact_time s that it stays blocked in contact (a new collision)
    once = P[P_ONCE] != 0.0
    for i in range(N):
        ask[i] = False
        if mode[b, i] != GOING_IN or not _free(S, b, i):
            continue
        if contact_new[i] and not contact[b, i]:
            timer[b, i] = 0.0
            ask[i] = True
        elif contact_new[i]:
            timer[b, i] += dt
            if timer[b, i] >= P[P_CONTACT_TIME] - 1e-9 and not once:
                timer[b, i] = 0.0
                ask[i] = True
        else:
            timer[b, i] = 0.0
    if P[P_COLLISION] > 0.0:   # a collision costs each robot in it a maneuver (none when 0)
        for i in range(N):
            if contact_new[i] and not contact[b, i]:   # its contact starts (the flags are last tick's)
                _collision(b, M, S, i)
    for i in range(N):
        contact[b, i] = contact_new[i]
        cluster[b, i] = size[i]
        if ask[i]:
            S[F_DECISION][b, i] = D_CONTACT
    # head-on maneuvers start between a free robot going in (not asked) and a free one coming out
    for k in range(n - 1):
        i, j = inside[k], inside[k + 1]
        if (x[b, j] - x[b, i] <= 1.0 + TOUCH and mode[b, i] == GOING_IN and _free(S, b, i)
                and not ask[i] and mode[b, j] == GOING_OUT and _free(S, b, j)):
            partner[b, i] = j
            partner[b, j] = i
            stall[b, i] = ATTEMPT
            stall[b, j] = ATTEMPT
    W[15][0] = n


@kjit_inline
def _collision(b, M, S, i):
    """Robot i's contact started this tick: it executes the turning maneuvers of a collision,
    collision_time x (0.5 + u) s with u its maneuver number of the tick. Free in the lane, it
    stands still for that long (its stall, counted down as a turn's); at the face, its dig or its
    exit maneuver is interrupted for that long (its timer). A robot already turning or in a head-on
    attempt does nothing more."""
    m = S[F_MODE][b, i]
    if (m == GOING_IN or m == GOING_OUT) and _free(S, b, i):
        S[F_STALL][b, i] = M[0][P_COLLISION] * (0.5 + _u(S, b, i, U_MANEUVER))
    elif m == DIGGING or m == EXIT_FACE:
        S[F_TIMER][b, i] += M[0][P_COLLISION] * (0.5 + _u(S, b, i, U_MANEUVER))


@kjit_inline
def _wall(b, M, S, i):
    """Robot i (in the tunnel) touches a wall this tick or not, by its hazard travelling or
    maneuvering; a contact adds the wheel slip's error to its odometry."""
    maneuvering = S[F_STALL][b, i] > 0.0 or S[F_PARTNER][b, i] >= 0 or S[F_MODE][b, i] == EXIT_FACE
    p_wall = M[4][1] if maneuvering else M[4][0]
    uw = _u(S, b, i, U_WALL)
    hit = uw < p_wall
    S[F_WALL][b, i] = hit
    if hit:   # the slip error reuses the wall draw: u / p_wall is uniform given a contact
        S[F_ODO][b, i] += M[0][P_SLIP_NOISE] * SQRT12 * (uw / p_wall - 0.5)


@kjit_inline
def _grow(b, M, S):
    """Phase 7: the face moves back 1 BL per grams_per_bl deposited; diggers follow it."""
    P = M[0]
    if P[P_GROWING] == 0.0:
        return
    new = P[P_L0] + np.floor(S[F_MASS][b] / P[P_GRAMS_PER_BL] + 1e-9)
    grown = new - S[F_LENGTH][b]
    if grown > 0:
        mode = S[F_MODE]
        for i in range(mode.shape[1]):
            if _at_face(mode[b, i]):
                S[F_X][b, i] += grown
                S[F_ODO][b, i] += grown
        S[F_LENGTH][b] = new


# ---------------------------------------------------------------------------
# gliding: the ticks between events, with the arithmetic of a tick and none of its decisions
# ---------------------------------------------------------------------------
G_TIMED, G_ENTERING, G_TURN, G_ATTEMPT_IN, G_ATTEMPT_OUT, G_FREE, G_IN, G_OUT, G_WAIT, G_FOLLOW = range(10)
"""What a robot does in a glide (:func:`_glide_bound`): counts its mode's timer down; waits to
enter; turns (counts its stall down); is the robot going in, or the one coming out, of a head-on
attempt (the one going in draws the attempt's end each tick); travels in or out at its full
speed; is free in the lane but blocked where it is (``G_FREE``: not yet classified); or
follows a slower robot travelling at its full speed the same way, follow_gap behind it."""
FOLLOWING = 1e-9
"""BL: a robot this close to follow_gap behind the robot ahead (of the last tick's rounding) follows it."""
GLIDE_TOL = 1e-7
"""BL (or s): the margin by which a glide stops short of a threshold (float error is ~1e-13)."""
GLIDE_MAX = 1 << 40


@kjit
def _span(d, rate):
    """The most whole ticks j >= 0 with j x rate <= d - GLIDE_TOL (rate > 0); -1 when d < GLIDE_TOL."""
    if d < GLIDE_TOL:
        return -1
    q = (d - GLIDE_TOL) / rate
    return GLIDE_MAX if q >= GLIDE_MAX else int(np.floor(q))


@kjit
def _behind(kind, leader, i, a, g, v, va, fg, travel, K):
    """Robot i, free, travelling the way ``travel`` (G_IN or G_OUT) at v BL per tick, g BL behind
    robot a that travels the same way at va: i follows a (G_FOLLOW) when it is follow_gap behind
    a that travels at full speed and a is the slower; else it travels at full speed, as long as
    it stays more than follow_gap behind. Returns the bound K lowered to that, -1 when i may
    not glide (closer than follow_gap, or following a robot that itself follows)."""
    if kind[a] == travel and abs(g - 1.0 - fg) <= FOLLOWING and v - va > GLIDE_TOL and fg > TOUCH + GLIDE_TOL:
        kind[i] = G_FOLLOW
        leader[i] = a
        return K
    if g - 1.0 - fg < GLIDE_TOL:
        return -1
    kind[i] = travel
    return min(K, _span(g - 1.0 - fg, v - va)) if v > va else K


@kjit_inline
def _glide_bound(b, M, S, W):
    """After a tick with no decision pending: the number of ticks from now in which, for certain,
    no event happens but a head-on attempt's end (a draw, which :func:`_glide` checks each tick):
    no timer or turn ends, no robot arrives at the face, leaves the tunnel, enters or is asked, no
    contact starts or ends, every robot of the lane travels at its full speed or stays where it
    is, and a robot waiting to enter finds the first BL occupied. 0 when the next tick may hold
    one. Fills the glide's scratch: each robot's kind and activity, the travellers' velocities
    (BL per tick, signed), and the sizes of the jams in the order of the contact phase."""
    P, vin, vout = M[0], M[1], M[2]
    dt = P[P_DT]
    mode, timer, stall, partner, x = S[F_MODE], S[F_TIMER], S[F_STALL], S[F_PARTNER], S[F_X]
    contact = S[F_CONTACT]
    inside, kind, act, jams, vel, meta = W[1], W[11], W[12], W[13], W[14], W[15]
    N = mode.shape[1]
    K = GLIDE_MAX
    entering = False
    at_face = 0
    for i in range(N):
        m = mode[b, i]
        vel[i] = 0.0
        act[i] = MODE_ACTIVITY[m]
        if m == RESTING or m == DIGGING or m == EXIT_FACE or m == DUMPING or m == EXIT_HOME:
            if timer[b, i] <= 1e-9:   # a robot at the face waiting for a clear lane
                return 0
            kind[i] = G_TIMED
            K = min(K, _span(timer[b, i] - 1e-9, dt))
            if _at_face(m):
                at_face += 1
        elif m == ENTERING:
            kind[i] = G_ENTERING
            entering = True
        elif m == GOING_IN or m == GOING_OUT:
            if partner[b, i] >= 0:
                if stall[b, i] <= 0.0:   # an attempt that ended (resolved in the next tick)
                    return 0
                kind[i] = G_ATTEMPT_IN if m == GOING_IN else G_ATTEMPT_OUT
                act[i] = A_HEAD_ON
            elif stall[b, i] > 0.0:
                kind[i] = G_TURN
                act[i] = A_TURN
                K = min(K, _span(stall[b, i] - 1e-9, dt))
            else:
                kind[i] = G_FREE
        else:   # at home, deciding
            return 0
    if K <= 0:
        return 0
    n = meta[0]   # inside[:n]: the robots in the tunnel by position (the lane's, then the face's)
    nc = 0
    while nc < n and (mode[b, inside[nc]] == GOING_IN or mode[b, inside[nc]] == GOING_OUT):
        nc += 1
    xf = S[F_LENGTH][b] - 0.5
    room = at_face < P[P_FACE_CAPACITY]
    fg = P[P_FOLLOW_GAP]
    # the lane's free robots going in, the one nearest the face first (the move phase's pass A)
    for k in range(nc - 1, -1, -1):
        i = inside[k]
        if kind[i] != G_FREE or mode[b, i] != GOING_IN:
            continue
        xi, v = x[b, i], vin[i]
        if k + 1 < nc:
            a = inside[k + 1]
            g = x[b, a] - xi
            if kind[a] == G_IN or kind[a] == G_FOLLOW:   # travelling in
                K = _behind(kind, W[16], i, a, g, v, vel[a], fg, G_IN, K)
                if K < 0:
                    return 0
            elif kind[a] == G_FREE:   # coming out, free: head-on, each may close half the gap
                K = min(K, _span(g - 1.0 - 2.0 * max(v, vout[a]), v + vout[a]) + 1)
                kind[i] = G_IN
            elif x[b, a] - 1.0 <= xi:   # blocked by a robot that stays
                kind[i] = G_WAIT
            else:
                K = min(K, _span(g - 1.0 - TOUCH, v))
                kind[i] = G_IN
        else:
            limit = xf if room else xf - 1.0
            if limit <= xi:
                kind[i] = G_WAIT
            else:
                K = min(K, _span(limit - TOUCH - xi, v))
                kind[i] = G_IN
        if kind[i] == G_IN:
            vel[i] = v
        elif kind[i] == G_FOLLOW:
            vel[i] = vin[W[16][i]]
        else:
            act[i] = A_WAITING
    # the lane's free robots coming out, the one nearest the entrance first (pass B)
    for k in range(nc):
        i = inside[k]
        if kind[i] != G_FREE:
            continue
        xi, v = x[b, i], vout[i]
        if k >= 1:
            a = inside[k - 1]
            g = xi - x[b, a]
            if kind[a] == G_OUT or (kind[a] == G_FOLLOW and mode[b, a] == GOING_OUT):   # travelling out
                K = _behind(kind, W[16], i, a, g, v, -vel[a], fg, G_OUT, K)
                if K < 0:
                    return 0
            elif kind[a] == G_IN:   # going in: head-on (bounded in pass A)
                kind[i] = G_OUT
            elif x[b, a] + 1.0 >= xi:
                kind[i] = G_WAIT
            else:
                K = min(K, _span(g - 1.0 - TOUCH, v))
                kind[i] = G_OUT
        else:
            K = min(K, _span(xi - TOUCH, v))
            kind[i] = G_OUT
        if kind[i] == G_OUT:
            vel[i] = -v
        elif kind[i] == G_FOLLOW:
            vel[i] = -vout[W[16][i]]
        else:
            act[i] = A_WAITING
    if K <= 0:
        return 0
    # contacts: touching neighbours stay where they are, the others do not close in to touch; the
    # runs of touching robots must be the clusters the contact phase found (a tick that grew the
    # tunnel moved the face's robots after it), and give the jams in that phase's order
    nj = 0
    start = 0
    for k in range(1, n + 1):
        touch = False
        if k < n:
            p, i = inside[k - 1], inside[k]
            g = x[b, i] - x[b, p]
            touch = g <= 1.0 + TOUCH
            if touch:
                if vel[i] != 0.0 or vel[p] != 0.0:
                    return 0
            elif vel[p] > vel[i]:
                K = min(K, _span(g - 1.0 - TOUCH, vel[p] - vel[i]))
        if not touch:   # the run inside[start:k] ends
            c = k - start
            for q in range(start, k):
                if S[F_CLUSTER][b, inside[q]] != c or contact[b, inside[q]] != (c >= 2):
                    return 0
            if c >= 2:
                jams[nj] = c
                nj += 1
            start = k
    meta[1] = nj
    # a free robot going in, blocked in contact, is asked again after contact_time s
    if P[P_ONCE] == 0.0:
        for i in range(N):
            if kind[i] == G_WAIT and mode[b, i] == GOING_IN and contact[b, i]:
                K = min(K, _span(P[P_CONTACT_TIME] - 1e-9 - timer[b, i], dt))
    if entering:   # the first BL stays occupied: by a robot that does not go in, or until it is past
        stays = False
        occupied = 0   # ticks that a robot going in keeps it occupied (0: no one is in it)
        for k in range(n):
            i = inside[k]
            if x[b, i] < 1.0 - TOUCH:
                if vel[i] <= 0.0:
                    stays = True
                else:
                    occupied = max(occupied, _span(1.0 - TOUCH - x[b, i], vel[i]) + 1)
        if not stays:
            K = min(K, occupied)
    return max(K, 0)


@kjit_inline
def _glide(b, M, S, W, k):
    """Up to ``k`` ticks of tunnel b in which :func:`_glide_bound` found no event: each does what
    a tick does then, the same arithmetic in the same order (timers count, travellers move and
    their odometry counts, walls are touched, time is accounted), and none of its decisions.
    Ends with the trial, and before a tick in which a head-on attempt ends; returns the ticks
    done. Robots do not read each other in a glide, so each runs all its ticks at once, its
    fields held in locals."""
    P = M[0]
    dt, duration = P[P_DT], P[P_DURATION]
    mode, timer, stall, x, odo = S[F_MODE], S[F_TIMER], S[F_STALL], S[F_X], S[F_ODO]
    kind, act, jams, vel, meta = W[11], W[12], W[13], W[14], W[15]
    N = mode.shape[1]
    key, tick0 = S[F_KEY][b], S[F_TICK][b]
    n = k   # the ticks to go: before a head-on attempt ends (most glides of an attempt are short)
    for i in range(N):
        if kind[i] == G_ATTEMPT_IN:
            size = S[F_CLUSTER][b, i]
            for j in range(n):
                if _attempt_ends(M, size, uniform(key, tick0 + j, i, U_MANEUVER)):
                    n = j
                    break
    t = S[F_T][b]
    m = 0   # and to the trial's end at most (t summed tick by tick, as the ticks sum it)
    while m < n:
        t += dt
        m += 1
        if t >= duration - 1e-9:
            break
    n = m
    if n == 0:
        return 0
    odo_noise, slip_noise = P[P_ODO_NOISE] * SQRT12, P[P_SLIP_NOISE] * SQRT12
    for i in range(N):   # the start positions, for the followers' leaders
        W[3][i] = x[b, i]
    for i in range(N):
        c = kind[i]
        m = mode[b, i]
        moving = c == G_IN or c == G_OUT
        following = c == G_FOLLOW
        v = vel[i]
        xa, back, gap = 0.0, 0.0, 0.0
        if following:   # the leader's track: it travels at its full speed (v), follow_gap ahead or behind
            xa = W[3][W[16][i]]
            back = 1.0 if m == GOING_IN else -1.0
            gap = P[P_FOLLOW_GAP] if m == GOING_IN else -P[P_FOLLOW_GAP]
        in_contact = S[F_CONTACT][b, i]
        count = (-dt if c == G_TIMED else
                 dt if c == G_ENTERING or (c == G_WAIT and m == GOING_IN and in_contact) else 0.0)
        turning = c == G_TURN
        walls = _in_tunnel(m)
        maneuvering = S[F_STALL][b, i] > 0.0 or S[F_PARTNER][b, i] >= 0 or m == EXIT_FACE
        p_wall = M[4][1] if maneuvering else M[4][0]
        xi, oi, ti, si = x[b, i], odo[b, i], timer[b, i], stall[b, i]
        where = S[F_TIME_IN][b, i] if walls else S[F_TIME_OUTSIDE][b, i]
        touching, doing = S[F_TIME_CONTACT][b, i], S[F_ACTIVITY][b, i, act[i]]
        hit = False
        for j in range(n):
            if moving:   # the move phase's arithmetic (_move, _odometry)
                x1 = xi + v
                oi = oi + (x1 - xi) * (1.0 + odo_noise * (uniform(key, tick0 + j, i, U_ODOMETRY) - 0.5))
                xi = x1
            elif following:   # pass A's (B's) limit: new[a] - 1 - follow_gap (new[a] + 1 + follow_gap)
                xa = xa + v
                x1 = xa - back - gap
                oi = oi + (x1 - xi) * (1.0 + odo_noise * (uniform(key, tick0 + j, i, U_ODOMETRY) - 0.5))
                xi = x1
            if count != 0.0:
                ti += count
            if turning:
                si -= dt
            if walls:   # the contact phase's (_wall)
                uw = uniform(key, tick0 + j, i, U_WALL)
                hit = uw < p_wall
                if hit:
                    oi += slip_noise * (uw / p_wall - 0.5)
            where += dt   # phase 6's (_account_robot)
            if in_contact:
                touching += dt
            doing += dt
        x[b, i], odo[b, i], timer[b, i], stall[b, i] = xi, oi, ti, si
        if walls:
            S[F_WALL][b, i] = hit
            S[F_TIME_IN][b, i] = where
        else:
            S[F_TIME_OUTSIDE][b, i] = where
        S[F_TIME_CONTACT][b, i] = touching
        S[F_ACTIVITY][b, i, act[i]] = doing
    length_bin = _length_bin(S, b)
    t = S[F_T][b]
    for _ in range(n):
        S[F_TIME_AT_LENGTH][b, length_bin] += dt
        for q in range(meta[1]):
            S[F_JAM_TIME][b, jams[q]] += dt
        t += dt
    S[F_T][b] = t
    S[F_TICK][b] = tick0 + n
    return n


@kjit_inline
def pending(b, S):
    """Some robot of tunnel b has a decision pending."""
    decision = S[F_DECISION]
    for i in range(decision.shape[1]):
        if decision[b, i] != D_NONE:
            return True
    return False


@kjit_inline
def _over(b, M, S):
    """Tunnel b's trial time is up."""
    return S[F_T][b] >= M[0][P_DURATION] - 1e-9


# ---------------------------------------------------------------------------
# batched entry points
# ---------------------------------------------------------------------------
@njit(cache=True)
def tick_rows(M, S, actions, active):
    """One tick of every tunnel with ``active`` (B,) bool True, on the calling thread."""
    W = scratch(S[F_MODE].shape[1])
    for b in range(S[F_MODE].shape[0]):
        if active[b]:
            advance(b, M, S, actions[b], S[F_TICK][b] + 1, W, 0)   # stops after one tick


@kjit_inline
def _no_stop(b, M, S, act, C):   # noqa: ARG001 - the stop of a loop without one (never compiled)
    return -1


def tick_loop(name, gliding, at_stop, doc):
    """The loop of ticks, named ``name`` with docstring ``doc``, called as
    ``loop(b, M, S, act, limit, W, C)``; one source for every loop of ticks, the phases of
    ``docs/model.md`` inlined in it. ``gliding`` (bool) and ``at_stop`` are constants of the
    compiled code: a loop without them compiles none of their code.

    * ``at_stop`` None: tick tunnel b (the first tick applies ``act`` (N,)) until one of its robots
      must decide, its tick count reaches ``limit`` or its trial ends; return the ticks done (at
      least one). ``C`` is not read.
    * ``at_stop`` a :data:`kjit_inline` function ``at_stop(b, M, S, act, C) -> int``, called before
      the first tick and at every stop (a robot must decide, the tick count reached the limit,
      the trial ended) with the loop's context ``C`` (any value): it writes ``act`` and returns the
      next limit tick, or a negative number to end the loop, which then returns the ticks done;
      ``limit`` is not read. This is how a whole trial under a compiled rule runs in one function
      (:func:`tunnel_marl.policies.compiled.run_trials`): the stop, small, is inlined (numba IR)
      into the loop, instead of the loop, large, into the trial. numba's IR inlining copies the
      callee's inlined body block by block, the scope with every block, so inlining the loop of
      every phase cost ~20 s of each rule's compilation; and a call per decision that passes the
      state tuple, the model's arrays and the scratch (~500 fields) costs ~150 ns, more than a tick.
    * ``gliding``: after each tick, glide over the ticks that :func:`_glide_bound` finds free of
      events (:func:`_glide`): the same ticks, done with their arithmetic only, so the same state
      bit for bit.
    """
    stops = at_stop is not None
    once = not stops
    stop = at_stop if stops else _no_stop

    def loop(b, M, S, act, limit, W, C):
        dt = M[0][P_DT]
        n = 0
        while True:
            if stops:
                limit = stop(b, M, S, act, C)
                if limit < 0:
                    return n
            first = True
            while True:   # one tick: the phases of docs/model.md, each inlined here (not via a tick
                # function inlined in turn, whose whole inlined body numba would copy again)
                _decide(b, M, S, act)
                dumped = _timers(b, M, S)
                _enter(b, M, S)
                _move(b, M, S, W)
                _contacts(b, M, S, W)
                asked = _walls_account(b, M, S, W)
                if dumped or first:   # the length follows the mass, which changes only at a dump
                    _grow(b, M, S)
                first = False
                S[F_T][b] += dt
                S[F_TICK][b] += 1
                n += 1
                if asked or S[F_TICK][b] >= limit or _over(b, M, S):
                    break
                if gliding:
                    glide = min(_glide_bound(b, M, S, W), limit - S[F_TICK][b])
                    if glide > 0:
                        n += _glide(b, M, S, W, glide)
                        if S[F_TICK][b] >= limit or _over(b, M, S):
                            break
            if once:
                return n

    loop.__name__ = loop.__qualname__ = name
    loop.__doc__ = doc
    return loop


advance = kjit(tick_loop("advance", False, None, """Tick tunnel b (the first tick applies ``act`` (N,))
    until one of its robots must decide, its tick count reaches ``limit`` or its trial ends; returns
    the ticks done (at least one). Every tick is done in full; ``C`` is not read (callers pass 0).

    The event-driven stepping's loop (:func:`step_rows`, :func:`tick_rows`), called once per tunnel
    per env step. Every caller passes the same argument types (``b`` int64), so that numba compiles
    it once per process for all of them: a literal flag argument, or another integer type of ``b``,
    would each make a separate specialisation of the whole tick, seconds of a cold start each. (A
    loop that goes on past the trial's end calls it again and gets one tick per call: the same
    ticks.) It does not glide: an env step takes ~16 us, ~2 us of it here, so gliding would save the
    env a few per cent and cost its compilation several seconds of a cold start."""))


@njit(cache=True, nogil=True)
def step_rows(M, S, actions, active, limit, ticks, lo, hi):
    """Event-driven stepping of tunnels ``lo`` to ``hi - 1``: each one that is active, whose trial is
    not over and whose tick count is below ``limit[b]`` ticks (the first tick applies
    ``actions[b]``) until one of its robots must decide, its trial ends or its tick count reaches
    ``limit[b]``; ``ticks[b]`` receives the ticks advanced (``limit`` (B,) int64, ``ticks`` (B,)
    int64 out). Releases the GIL: :func:`tunnel_marl.model.core.on_threads` runs slices of a batch
    on threads."""
    W = scratch(S[F_MODE].shape[1])
    for b in range(lo, hi):
        ticks[b] = 0
        if active[b] and not _over(b, M, S) and S[F_TICK][b] < limit[b]:
            ticks[b] = advance(b, M, S, actions[b], limit[b], W, 0)


@njit(cache=True)
def step_observe_rows(M, S, actions, active, limit, ticks, tick_only, duration, obs, mask):
    """:func:`step_rows` of every tunnel (or, with ``tick_only``, :func:`tick_rows`) on the calling
    thread, then :func:`observe_rows`: one call (one conversion of the state's arrays) per env step."""
    if tick_only:
        tick_rows(M, S, actions, active)
    else:
        # lo as int64, not a literal 0, which numba would compile a second step_rows for
        step_rows(M, S, actions, active, limit, ticks, np.int64(0), S[F_MODE].shape[0])
    observe_rows(S, duration, obs, mask)


# the observation's columns (spaces.OBS_FIELDS) and the state fields the writer reads
(O_MODE, O_DECISION, O_CONTACT, O_WALL, O_CARRYING, O_ODO, O_MEAS, O_MEASURED, O_OUTCOME, O_TRIPS,
 O_SUCCESSES, O_RESTS, O_TIME) = (OBS[name].start for name in (
    "mode", "decision", "robot_contact", "wall_contact", "carrying", "odometry", "length_measurement",
    "measured_this_trip", "last_outcome", "trips", "successful_trips", "rests", "time"))
assert len(OBS) == 13, "a new observation field needs its line in observe_rows"
assert (O_SUCCESS, O_UNSUCCESSFUL, O_RESTED) == (1, 2, 3), "last_outcome's one-hot is written as lo - 1"
OBSERVED_FIELDS: tuple[int, ...] = (F_T, F_MODE, F_DECISION, F_CONTACT, F_WALL, F_CARRYING, F_ODO,
                                    F_LENGTH_MEAS, F_MEASURED, F_OUTCOME, F_TRIPS, F_SUCCESSES, F_RESTS)
"""The state fields :func:`observe_rows` reads: all that a robot senses (a controller's compiled rule
reads no other field of the state)."""


@kjit_inline
def observe_robot(S, b, i, duration, o):
    """Write robot i of tunnel b's observation into ``o`` (OBS_DIM,) float32 (zeroed by the caller),
    in the layout of :data:`tunnel_marl.model.spaces.OBS_FIELDS` (the one writer of the
    observation: :func:`observe_rows` and the compiled network policies call it)."""
    o[O_MODE + S[F_MODE][b, i]] = 1.0
    d = S[F_DECISION][b, i]
    o[O_DECISION] = 1.0 if d == D_ENTER else 0.0
    o[O_DECISION + 1] = 1.0 if d == D_CONTACT else 0.0
    o[O_CONTACT] = 1.0 if S[F_CONTACT][b, i] else 0.0
    o[O_WALL] = 1.0 if S[F_WALL][b, i] else 0.0
    o[O_CARRYING] = 1.0 if S[F_CARRYING][b, i] else 0.0
    o[O_ODO] = S[F_ODO][b, i]
    o[O_MEAS] = S[F_LENGTH_MEAS][b, i]
    o[O_MEASURED] = 1.0 if S[F_MEASURED][b, i] else 0.0
    lo = S[F_OUTCOME][b, i]
    if lo == O_SUCCESS or lo == O_UNSUCCESSFUL or lo == O_RESTED:
        o[O_OUTCOME + lo - O_SUCCESS] = 1.0
    o[O_TRIPS] = S[F_TRIPS][b, i]
    o[O_SUCCESSES] = S[F_SUCCESSES][b, i]
    o[O_RESTS] = S[F_RESTS][b, i]
    o[O_TIME] = min(S[F_T][b] / duration, 1.0)


@kjit
def observe_rows(S, duration, obs, mask):
    """Fill ``obs`` (B, N, OBS_DIM) float32 (zeroed by the caller) and ``mask`` (B, N, 2) int8
    (:func:`observe_robot` for every robot; the mask is [1, 1] where a decision is pending)."""
    B, N = S[F_MODE].shape
    for b in range(B):
        for i in range(N):
            observe_robot(S, b, i, duration, obs[b, i])
            mask[b, i, GO] = 1
            mask[b, i, YIELD] = 1 if S[F_DECISION][b, i] != D_NONE else 0


ensure_fresh(advance)   # this module's cache holds code of other files too (model/jit_cache.py)
