"""Tunnel dynamics: B independent tunnels x N robots, stepped by a compiled kernel.

Contract
--------
* This module imports neither gymnasium, pettingzoo nor torch; the rules run in
  :mod:`tunnel_marl.model.kernel` (numba, compiled on first use and cached on disk), one tunnel per
  loop iteration, slices of a batch on threads (:func:`on_threads`: numba's thread count,
  ``NUMBA_NUM_THREADS``, or :func:`threads` around a call). The cache goes to
  ``tunnel_marl/model/__pycache__`` (an editable install), or, where the package directory is not
  writable, to numba's user-wide cache directory; ``NUMBA_CACHE_DIR`` overrides both. The first use
  with an empty cache compiles for about a minute (``tunnel-marl bench`` reports it; a line on
  stderr names each function while it compiles); later processes load the cache in about a second.
* State is a struct of arrays shaped ``(B,)`` or ``(B, N)`` (:class:`TunnelState`); it is
  updated in place.
* Randomness: every tunnel (row) has its own stream, named by ``state.key`` (B,) uint64,
  the key of (seed, trial) from :func:`tunnel_marl.model.stream.stream_key`. The number a rule
  needs is drawn on demand, a pure function of (key, the row's tick count, robot, use),
  with the uses named by :class:`R`. So trial k of seed s is the same run however many
  trials are in the batch, however many threads run, and whichever tunnels step beside
  it. :mod:`tunnel_marl.model.reference` (plain loops, one tunnel at a time) computes the same
  numbers and produces the same trajectory, bit for bit. The few numbers that need an
  ``exp`` or a ``pow`` (:func:`attempt_mean`, :func:`attempt_end_probability`,
  :func:`wall_probability`) come from :mod:`tunnel_marl.model.exact`, for the kernel and
  the reference alike, and are the same on every machine; so is a trial of a seed.
* The core never resets by itself: :func:`truncated` says when a trial is over and
  :func:`reset_rows` resets only the rows of a mask (with the streams of new trials).
* :func:`step_until_decision` is the event-driven loop: one compiled call advances every
  tunnel that needs it to its next pending decision or the end of its trial.

The rules of one tick are written out in ``docs/model.md`` ("One tick") and in the
same order in the kernel and in the reference implementation.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields
from enum import IntEnum
from typing import Any

import numba
import numpy as np

from . import exact, kernel
from .params import TunnelParams
from .spaces import (
    N_ACTIVITIES,
    N_LENGTH_BINS,
    N_LIFETIME_BINS,
    N_MODES,
    OBS_DIM,
    Action,
    Decision,
    Mode,
)
from .stream import ROBOT_CAPACITY, keys_for

TOUCH = kernel.TOUCH
"""Two robots touch when their centres are at most 1 BL + TOUCH apart."""
OUTSIDE = kernel.OUTSIDE
"""Position stored for robots that are not in the tunnel."""
ATTEMPT = kernel.ATTEMPT
"""``stall`` of the two robots of a head-on pair while an attempt is under way."""


class R(IntEnum):
    """The model's uses of random numbers (uniform on [0, 1)), one number per (tick, robot, use)."""

    DURATION = 0   # duration of the timed mode the robot enters this tick
    GRAB = 1       # does a grab attempt succeed; if it does, u / grab_success sets the load
    MANEUVER = 2   # does a head-on attempt end this tick (lower robot of the pair); a turn's duration
    PASS = 3       # does a head-on maneuver attempt succeed (lower robot of the pair)
    WALL = 4       # robot-wall contact this tick; if one, u / p_wall sets the slip error
    ODOMETRY = 5   # odometry error on this tick's travel


N_RANDOM = len(R)
SQRT12 = kernel.SQRT12
assert [int(r) for r in R] == [kernel.U_DURATION, kernel.U_GRAB, kernel.U_MANEUVER, kernel.U_PASS,
                               kernel.U_WALL, kernel.U_ODOMETRY]


@dataclass
class TunnelState:
    """State of B tunnels with N robots each. Shapes and units per field."""

    t: np.ndarray              # (B,) float64, s of robot time elapsed
    length: np.ndarray         # (B,) float64, BL, true tunnel length (face position)
    mass: np.ndarray           # (B,) float64, g deposited on the scale
    key: np.ndarray            # (B,) uint64, the row's random stream (stream_key(seed, trial))
    tick: np.ndarray           # (B,) int64, ticks completed (the counter of the row's stream)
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
    # diagnostics (docs/model.md, "Diagnostics"): written by the rules, never read by them
    activity_time: np.ndarray  # (B, N, N_ACTIVITIES) float64, s spent on each Activity (sums to t)
    give_up_time: np.ndarray   # (B, N) float64, s in the tunnel before each give-up, summed (wasted)
    trip_start: np.ndarray     # (B, N) float64, s, t at the start of the tick of the last entry
    jam_since: np.ndarray      # (B, N+1) float64, s, start of the open episode of a cluster >= k, -1 if none
    jam_lifetimes: np.ndarray  # (B, N+1, N_LIFETIME_BINS) int64, ended episodes of size >= k by lifetime bin
    jam_starts_by_length: np.ndarray  # (B, N+1, N_LENGTH_BINS) int64, episodes >= k begun by length bin
    time_at_length: np.ndarray  # (B, N_LENGTH_BINS) float64, s of trial time at each length bin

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

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The fields in :data:`tunnel_marl.model.kernel.STATE_FIELDS` order, for the kernel."""
        return tuple(getattr(self, name) for name in kernel.STATE_FIELDS)


assert tuple(f.name for f in fields(TunnelState)) == kernel.STATE_FIELDS


_MODEL_CACHE: dict[int, tuple[TunnelParams, tuple[np.ndarray, ...]]] = {}


def model_arrays(p: TunnelParams) -> tuple[np.ndarray, ...]:
    """:func:`build_model_arrays` of ``p``, cached by identity (hashing the params costs more than
    a tick); the cache holds a reference to ``p``, so an id is never reused while cached."""
    hit = _MODEL_CACHE.get(id(p))
    if hit is not None and hit[0] is p:
        return hit[1]
    if len(_MODEL_CACHE) >= 256:
        _MODEL_CACHE.clear()
    arrays = _build_model_arrays(p)
    _MODEL_CACHE[id(p)] = (p, arrays)
    return arrays


def attempt_mean(p: TunnelParams, size: int) -> np.float64:
    """Mean duration, s, of a head-on attempt in a cluster of ``size`` robots:
    contact_time x (max(size, 2) - 1)^jam_exponent (a pair: contact_time; the power from
    :func:`tunnel_marl.model.exact.power`)."""
    f64 = np.float64
    return f64(p.contact_time) * f64(exact.power(max(size, 2) - 1.0, p.jam_exponent))


def attempt_end_probability(p: TunnelParams, size: int) -> np.float64:
    """Probability per tick that a head-on attempt in a cluster of ``size`` robots ends:
    1 - exp(-dt / :func:`attempt_mean`) (:func:`tunnel_marl.model.exact.one_minus_exp`)."""
    return np.float64(exact.one_minus_exp(np.float64(p.dt) / attempt_mean(p, size)))


def grab_probability(p: TunnelParams, size: int) -> np.float64:
    """Probability that a grab attempt succeeds for a digger in a cluster of ``size`` robots:
    grab_success x (1 - face_push)^(size - 1), each of the size - 1 robots queued in contact
    behind it spoiling the grab with probability face_push (by repeated products, so
    face_push = 0 gives grab_success exactly)."""
    f64 = np.float64
    g = f64(p.grab_success)
    for _ in range(max(int(size), 1) - 1):
        g = g * (f64(1.0) - f64(p.face_push))
    return g


def wall_probability(p: TunnelParams, maneuvering: bool) -> np.float64:
    """Probability per tick of a wall contact, 1 - exp(-rate dt), with ``rate`` the
    maneuvering or the travelling one (:func:`tunnel_marl.model.exact.one_minus_exp`)."""
    rate = p.wall_rate_maneuver if maneuvering else p.wall_rate_move
    return np.float64(exact.one_minus_exp(np.float64(rate) * np.float64(p.dt)))


@functools.lru_cache(maxsize=64)
def _build_model_arrays(p: TunnelParams) -> tuple[np.ndarray, ...]:
    """The kernel's view of the parameters, built once per TunnelParams (read-only arrays).

    ``(P, vin, vout, p_attempt_end, p_wall, p_grab)``: ``P`` float64 by :data:`kernel.PARAM_SLOTS`;
    ``vin``, ``vout`` (N,) BL travelled per tick going in / out, by robot; ``p_attempt_end``
    (N+1,) probability per tick that a head-on attempt in a cluster of that size ends,
    1 - exp(-dt / mean) with mean = contact_time x (max(size, 2) - 1)^jam_exponent s (the
    attempt lasts a geometric number of ticks with about that mean); ``p_wall`` (2,)
    probability of a wall contact per
    tick travelling and maneuvering, 1 - exp(-rate dt); ``p_grab`` (N+1,) probability that a
    grab attempt succeeds, by the size of the digger's cluster. All by the functions the
    reference calls (:func:`attempt_end_probability`, :func:`wall_probability`,
    :func:`grab_probability`), so the kernel and the reference share these numbers exactly, on
    every machine.
    """
    values = {name: getattr(p, name) for name in kernel.PARAM_SLOTS if hasattr(p, name)}
    values["growing"] = p.growing
    P = np.array([float(values[name]) for name in kernel.PARAM_SLOTS], np.float64)
    factor = np.asarray(p.speed_factors, np.float64)
    vin, vout = p.speed_in * p.dt * factor, p.speed_out * p.dt * factor
    p_attempt_end = np.array([attempt_end_probability(p, size) for size in range(p.n_robots + 1)])
    p_wall = np.array([wall_probability(p, False), wall_probability(p, True)])
    p_grab = np.array([grab_probability(p, size) for size in range(p.n_robots + 1)])
    out = (P, vin, vout, p_attempt_end, p_wall, p_grab)
    for a in out:
        a.flags.writeable = False
    return out


def init_state(params: TunnelParams, num_envs: int, seed: int = 0,
               trials: np.ndarray | None = None) -> TunnelState:
    """B fresh tunnels at t = 0: every robot at home with an entry decision pending.

    Row b runs trial ``trials[b]`` (default ``b``) of the stream of ``seed`` (an integer in
    [0, 2^64)).
    """
    if isinstance(num_envs, bool) or int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    B, N = int(num_envs), params.n_robots
    if N > ROBOT_CAPACITY:
        raise ValueError(f"n_robots must be <= {ROBOT_CAPACITY} (the random stream's robot field), got {N}")
    trial_index = np.arange(B) if trials is None else np.asarray(trials, np.int64)
    if trial_index.shape != (B,):
        raise ValueError(f"trials must have shape ({B},) (one per tunnel), got {trial_index.shape}")
    f8 = lambda: np.zeros((B, N), np.float64)  # noqa: E731
    i8 = lambda: np.zeros((B, N), np.int64)  # noqa: E731
    b1 = lambda: np.zeros((B, N), bool)  # noqa: E731
    state = TunnelState(
        t=np.zeros(B), length=np.full(B, params.start_length), mass=np.zeros(B),
        key=keys_for(seed, trial_index), tick=np.zeros(B, np.int64),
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
        activity_time=np.zeros((B, N, N_ACTIVITIES)), give_up_time=f8(), trip_start=f8(),
        jam_since=np.full((B, N + 1), -1.0),
        jam_lifetimes=np.zeros((B, N + 1, N_LIFETIME_BINS), np.int64),
        jam_starts_by_length=np.zeros((B, N + 1, N_LENGTH_BINS), np.int64),
        time_at_length=np.zeros((B, N_LENGTH_BINS)),
    )
    return state


def reset_rows(params: TunnelParams, state: TunnelState, mask: np.ndarray, seed: int,
               trials: np.ndarray) -> None:
    """Reset the tunnels where ``mask`` (B,) bool is True; other rows are untouched.

    The reset rows start trials ``trials`` (one per True entry of ``mask``, in row order)
    of the stream of ``seed``.
    """
    mask = np.asarray(mask, bool)
    if mask.shape != (state.num_envs,):
        raise ValueError(f"reset mask must have shape ({state.num_envs},), got {mask.shape}")
    if mask.any():
        idx = np.flatnonzero(mask)
        state.set_rows(idx, init_state(params, idx.size, seed, np.asarray(trials, np.int64).reshape(-1)))


def truncated(params: TunnelParams, state: TunnelState) -> np.ndarray:
    """(B,) bool: the trial's time is up."""
    return state.t >= params.trial_duration - 1e-9


def check_actions(actions: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Validate a (B, N) integer action array; ValueError naming the problem otherwise.

    Returns it as a C-contiguous int64 array (the kernel's type)."""
    a = np.asarray(actions)
    if a.shape != shape:
        raise ValueError(f"actions must have shape {shape} (num_envs, n_robots), got {a.shape}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        if not np.all(np.mod(a, 1) == 0):
            raise ValueError("actions must be integers: 0 (GO) or 1 (YIELD)")
    if a.size and (a.min() < 0 or a.max() >= len(Action)):
        raise ValueError(f"actions must be 0 (GO) or 1 (YIELD); got values in [{a.min()}, {a.max()}]")
    return np.ascontiguousarray(a, np.int64)


def face_position(length: np.ndarray) -> np.ndarray:
    """Centre of a robot digging at the face, BL."""
    return length - 0.5


# ---------------------------------------------------------------------------
# threads
# ---------------------------------------------------------------------------
def check_threads(threads: int | None) -> int | None:
    """``threads`` validated: None, or an integer in 1 .. numba.config.NUMBA_NUM_THREADS."""
    if threads is None:
        return None
    import numba

    top = int(numba.config.NUMBA_NUM_THREADS)
    if isinstance(threads, (bool, np.bool_)) or not isinstance(threads, (int, np.integer)) \
            or not 1 <= int(threads) <= top:
        raise ValueError(f"threads must be an integer in [1, {top}] (NUMBA_NUM_THREADS), got {threads!r}")
    return int(threads)


@contextlib.contextmanager
def threads(n: int | None) -> Iterator[None]:
    """Run the kernels inside the block on ``n`` threads (None: leave the setting alone).

    The results do not depend on the thread count; only the speed does."""
    n = check_threads(n)
    if n is None:
        yield
        return
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(before)


# ---------------------------------------------------------------------------
# stepping
# ---------------------------------------------------------------------------
PARALLEL_MIN = 32
"""Batches of fewer tunnels run on the calling thread (handing work to threads would cost more)."""


@functools.lru_cache(maxsize=1)
def _pool() -> concurrent.futures.ThreadPoolExecutor:
    """The worker threads of :func:`on_threads`, started on first use (NUMBA_NUM_THREADS of them)."""
    return concurrent.futures.ThreadPoolExecutor(int(numba.config.NUMBA_NUM_THREADS),
                                                 thread_name_prefix="tunnel-marl")


def on_threads(fn: Callable[..., Any], B: int, *args: Any) -> None:
    """``fn(*args, lo, hi)`` over the tunnels ``[0, B)``: one slice per thread of numba's thread
    count (:func:`threads`), each on a worker thread (``fn`` is a compiled function that
    releases the GIL); a batch of fewer than :data:`PARALLEL_MIN` tunnels, or one thread, runs
    as one call on the calling thread. The tunnels never read each other, so the slices do not
    change the results. The worker threads are started once per process."""
    n = min(numba.get_num_threads(), B) if B >= PARALLEL_MIN else 1
    if n <= 1:
        fn(*args, 0, B)
        return
    edges = [B * k // n for k in range(n + 1)]
    futures = [_pool().submit(fn, *args, lo, hi) for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
    for f in futures:
        f.result()


def _active_mask(state: TunnelState, active: np.ndarray | None) -> np.ndarray:
    if active is None:
        return np.ones(state.num_envs, bool)
    a = np.asarray(active, bool)
    if a.shape != (state.num_envs,):
        raise ValueError(f"active must have shape ({state.num_envs},), got {a.shape}")
    return a


def tick(params: TunnelParams, state: TunnelState, actions: np.ndarray,
         active: np.ndarray | None = None) -> None:
    """Advance every tunnel (or those with ``active`` (B,) True) by one tick of ``dt`` seconds.

    ``actions`` (B, N) int: Action per robot, read only where a decision is pending.
    Inactive rows are left exactly as they were.
    """
    a = check_actions(actions, state.mode.shape)
    kernel.tick_rows(model_arrays(params), state.arrays(), a, _active_mask(state, active))


def step_until_decision(params: TunnelParams, state: TunnelState, actions: np.ndarray,
                        active: np.ndarray | None = None,
                        until: np.ndarray | int | None = None) -> np.ndarray:
    """Apply ``actions`` and advance each active tunnel until a robot must decide or time is up.

    The first tick applies the actions (B, N); later ticks run with no decision pending in
    that tunnel. A tunnel stops after the tick in which any of its robots gets a decision,
    when its trial ends, or when its tick count reaches ``until`` ((B,) or one int; default
    never). Tunnels that are inactive, over, or at ``until`` do not move. One compiled call,
    tunnels on threads. Returns (B,) int64, ticks advanced per tunnel.
    """
    B = state.num_envs
    a = check_actions(actions, state.mode.shape)
    limit = np.full(B, kernel.NEVER, np.int64) if until is None else \
        np.array(np.broadcast_to(np.asarray(until, np.int64), (B,)))   # a writable copy: one signature
    ticks = np.zeros(B, np.int64)
    on_threads(kernel.step_rows, B, model_arrays(params), state.arrays(), a, _active_mask(state, active),
               limit, ticks)
    return ticks


class Stepper:
    """The stepping functions bound to one state object, for adapters that step a few tunnels
    very often (the PettingZoo env): the kernel's views of the parameters and of the state,
    and the work arrays, are made once, so a step costs one compiled call.

    The state's arrays must not be replaced while the stepper is used (they may change in
    place); ``actions`` must already be valid (B, N) C-contiguous int64 (:func:`check_actions`).
    """

    def __init__(self, params: TunnelParams, state: TunnelState) -> None:
        B = state.num_envs
        self.params, self.state = params, state
        self._M, self._S = model_arrays(params), state.arrays()
        self._all = np.ones(B, bool)
        self._never = np.full(B, kernel.NEVER, np.int64)
        self._ticks = np.zeros(B, np.int64)
        self._obs_shape = (B, state.n_robots, OBS_DIM)
        self._duration = float(params.trial_duration)
        self._call = self._first_call

    def _first_call(self, *args: object) -> None:
        """The first step goes through numba's dispatcher (compiling or loading the kernel); later
        steps call the compiled function's entry point directly, which skips the dispatcher's
        typing of ~20 arguments (about half the cost of a one-tunnel step)."""
        kernel.step_observe_rows(*args)
        call = kernel.step_observe_rows
        try:
            types = tuple(numba.typeof(a) for a in args)
            self._call = call.overloads[types].entry_point
        except (KeyError, AttributeError):   # another numba: keep the dispatcher
            self._call = call

    def step(self, actions: np.ndarray, event_driven: bool = True,
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`step_until_decision` (or, with ``event_driven=False``, :func:`tick`) of every
        tunnel, then :func:`observe`: (B,) int64 ticks advanced (a work array), and the
        observations and masks in new arrays. One compiled call."""
        obs, mask = self._new_views()
        if event_driven:
            self._ticks[:] = 0
        else:
            self._ticks[:] = 1
        self._call(self._M, self._S, actions, self._all, self._never, self._ticks, not event_driven,
                   self._duration, obs, mask)
        return self._ticks, obs, mask

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`observe`, in new arrays."""
        obs, mask = self._new_views()
        kernel.observe_rows(self._S, self._duration, obs, mask)
        return obs, mask

    def _new_views(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(self._obs_shape, np.float32), np.empty(self._obs_shape[:2] + (2,), np.int8)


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
    mask = np.empty((B, N, 2), np.int8)
    kernel.observe_rows(state.arrays(), float(params.trial_duration), obs, mask)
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
