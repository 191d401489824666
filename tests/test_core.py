"""The compiled core on its own: invariants, batching, resets, determinism, stepping, observations.

Every check is a property of the model stated in ``tunnel_marl.model.core``'s docstrings (or the
brief in MODEL.md); parameters that a check relies on are set explicitly, so that the
owner's tuning of the defaults cannot make a check vacuous or wrong. Odd sizes (B = 5,
N in {1, 3, 7, 16}) make axis mix-ups fail.
"""

from __future__ import annotations

import math
import threading
from dataclasses import fields

import numba
import numpy as np
import pytest

from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.model import core, exact
from tunnel_marl.model.params import PARAM_NAMES, TunnelParams, make_params, parse_overrides
from tunnel_marl.model.spaces import OBS, OBS_DIM, OBS_FIELDS, Action, Decision, Mode, Outcome
from tunnel_marl.model.stream import stream_key_py, uniform_py
from tunnel_marl.policies import make_policy

B = 5
SIZES = [1, 3, 7, 16]
FIELDS = [f.name for f in fields(core.TunnelState)]


def mode_table(*modes: Mode) -> np.ndarray:
    """Lookup table: ``table[state.mode]`` is True where the mode is one of ``modes``."""
    table = np.zeros(len(Mode), bool)
    table[list(modes)] = True
    return table


CHAIN = mode_table(Mode.GOING_IN, Mode.GOING_OUT)
AT_FACE = mode_table(Mode.DIGGING, Mode.EXIT_FACE)
IN_TUNNEL = mode_table(Mode.GOING_IN, Mode.DIGGING, Mode.EXIT_FACE, Mode.GOING_OUT)
CAN_CARRY = mode_table(Mode.EXIT_FACE, Mode.GOING_OUT, Mode.DUMPING)
AFTER_ENTRY_DECISION = mode_table(Mode.ENTERING, Mode.GOING_IN, Mode.DIGGING, Mode.EXIT_FACE, Mode.GOING_OUT)
ON_TRIP = mode_table(Mode.GOING_IN, Mode.DIGGING, Mode.EXIT_FACE, Mode.GOING_OUT, Mode.DUMPING)
COUNTERS = ("trips", "successes", "rests", "give_ups", "contact_decisions", "deposited", "time_outside",
            "time_in_tunnel", "time_contact", "jam_count", "jam_time", "mass", "length")


def fast_params(n_robots: int, *, face_capacity: int = 1, growing: bool = True, duration: float = 1500.0,
                **changes) -> TunnelParams:
    """Short timed modes and a quickly growing (or a short fixed) tunnel, so every mechanism fires; with
    v2's collision rules (no push at the face, a decision after every failed attempt), which these
    tests of the mechanisms pin (tests/test_reference.py steps v3's against the reference)."""
    kw = dict(n_robots=n_robots, face_capacity=face_capacity, dt=1.0, trial_duration=duration,
              speed_in=0.2, speed_out=0.2, follow_gap=0.25, dig_time=10.0, grab_success=0.7, load_mean=15.0,
              load_spread=0.5, exit_face_time=5.0, dump_time=5.0, exit_home_time=5.0, turn_time=4.0,
              rest_time=20.0, contact_time=5.0, pass_success=0.5, jam_exponent=2.0, drop_prob=0.1,
              speed_spread=0.2, face_push=0.0, one_decision_per_contact=False)   # v2's collision rules
    if growing:
        kw.update(grams_per_bl=40.0, fixed_length=None)
    else:
        kw.update(fixed_length=4.0)
    kw.update(changes)
    return make_params(**kw)


def mixed_actions(rng: np.random.Generator, state: core.TunnelState, n_random: int) -> np.ndarray:
    """Rows < n_random: uniform random 0/1 for every robot (also where nothing is pending, which the
    core must ignore). Other rows Reversal-like: enter always, give up on contact with P = 0.8."""
    Bn, N = state.mode.shape
    a = rng.integers(0, 2, size=(Bn, N))
    rev = np.where(state.decision == Decision.CONTACT, (rng.random((Bn, N)) < 0.8).astype(np.int64),
                   int(Action.GO))
    a[n_random:] = rev[n_random:]
    return a


def close(a, b, at: str, what: str, tol: float = 1e-9) -> None:
    """|a - b| <= tol (1 + |b|) everywhere (cheaper than np.testing in a per-tick loop)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    bad = np.abs(a - b) > tol * (1.0 + np.abs(b))
    assert not bad.any(), f"{what} {at}: {a[bad][:4]} vs {np.broadcast_to(b, a.shape)[bad][:4]}"


def same(a, b, at: str, what: str) -> None:
    assert np.array_equal(a, b), f"{what} {at}"


def assert_states_equal(a: core.TunnelState, b: core.TunnelState, when: str = "") -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), f"field {name} differs {when}"


# ---------------------------------------------------------------------------
# invariants, every tick
# ---------------------------------------------------------------------------
def min_chain_gap(s: core.TunnelState) -> np.ndarray:
    """(B,) smallest distance between two robots travelling in the tunnel (inf with fewer than two)."""
    chain = CHAIN[s.mode]
    filler = 1e6 + 10.0 * np.arange(s.n_robots)     # distinct, far beyond any tunnel
    gaps = np.diff(np.sort(np.where(chain, s.x, filler), axis=1), axis=1)
    gaps = np.where(gaps > 1e5, np.inf, gaps)
    return gaps.min(axis=1) if s.n_robots > 1 else np.full(s.num_envs, np.inf)


def check_tick(p: TunnelParams, prev: core.TunnelState, s: core.TunnelState, actions: np.ndarray,
               k: int, single_file: bool = True) -> None:
    """All invariants of one tick ``prev -> s`` under ``actions`` (k: ticks done before this one)."""
    at = f"after tick {k + 1}"
    N = s.n_robots
    dt = p.dt
    inside = IN_TUNNEL[s.mode]
    chain = CHAIN[s.mode]
    face = AT_FACE[s.mode]
    xf = (s.length - 0.5)[:, None]

    # time
    close(s.t, prev.t + dt, at, "t")
    same(core.truncated(p, s), np.full(s.num_envs, k + 1 >= p.max_ticks), at, "truncated")
    close(s.time_outside + s.time_in_tunnel, s.t[:, None], at, "time_outside + time_in_tunnel vs t")
    assert np.all(s.time_contact <= s.time_in_tunnel + 1e-9), at
    close(s.time_in_tunnel - prev.time_in_tunnel, np.where(inside, dt, 0.0), at, "time_in_tunnel step")
    close(s.time_contact - prev.time_contact, np.where(s.contact, dt, 0.0), at, "time_contact step")

    # counters never decrease
    for name in COUNTERS:
        assert np.all(getattr(s, name) >= getattr(prev, name)), f"{name} decreased {at}"

    # mass: grows only when a DUMPING ends, by the load of the robot that dumped
    ended_dump = (prev.mode == Mode.DUMPING) & (s.mode == Mode.EXIT_HOME)
    d_dep = s.deposited - prev.deposited
    assert np.all(d_dep[~ended_dump] == 0.0), f"deposited changed without a dump {at}"
    close(d_dep[ended_dump], prev.load[ended_dump], at, "deposited step vs load")
    no_dump_rows = ~ended_dump.any(axis=1)
    assert np.array_equal(s.mass[no_dump_rows], prev.mass[no_dump_rows]), f"mass changed without a dump {at}"
    close(s.mass, s.deposited.sum(axis=1), at, "mass vs deposited")
    same(s.successes - prev.successes, ended_dump, at, "successes step")
    assert np.all(s.last_outcome[ended_dump] == Outcome.SUCCESS), at

    # length follows the mass exactly (growing) or stays put (fixed)
    if p.growing:
        ratio = s.mass / p.grams_per_bl
        want = p.initial_length + np.floor(ratio)
        near_integer = np.abs(ratio - np.rint(ratio)) < 1e-9
        assert np.all((s.length == want) | near_integer), f"length {s.length} vs {want} {at}"
    else:
        assert np.all(s.length == p.fixed_length), at

    # positions
    assert np.all(s.x[~inside] == core.OUTSIDE), f"robot outside the tunnel not at OUTSIDE {at}"
    assert np.all(s.x[inside] >= 0.0), at
    assert np.all(s.x <= xf + 1e-9), f"robot beyond the face {at}"
    close(s.x[face], np.broadcast_to(xf, s.x.shape)[face], at, "face robot x vs length - 0.5")
    assert np.all(face.sum(axis=1) <= p.face_capacity), f"face over capacity {at}"
    assert np.all(s.odo[~inside] == 0.0), f"odometry not 0 outside {at}"
    if single_file:
        gap = min_chain_gap(s)
        assert np.all(gap >= 1.0 - 1e-9), f"chain robots closer than 1 BL ({gap.min()}) {at}"
        # a robot going in stays 1 BL short of a full face (a robot that has just left a shared
        # face may still be beside the other digger)
        going_in = s.mode == Mode.GOING_IN
        top = np.where(going_in, s.x, -np.inf).max(axis=1)
        rows = (face.sum(axis=1) == p.face_capacity) & going_in.any(axis=1)
        assert np.all(xf[rows, 0] - top[rows] >= 1.0 - 1e-9), f"robot going in too near a full face {at}"

    # carrying and loads
    assert np.all(CAN_CARRY[s.mode[s.carrying]]), f"carrying outside EXIT_FACE/GOING_OUT/DUMPING {at}"
    assert np.all(s.load[~s.carrying] == 0.0) and np.all(s.load[s.carrying] > 0.0), at
    assert np.all(s.measured_trip[s.carrying]), at
    left_empty = (prev.mode == Mode.GOING_OUT) & (s.mode == Mode.EXIT_HOME)
    assert np.all(s.last_outcome[left_empty] == Outcome.UNSUCCESSFUL), at
    assert np.all(prev.carrying[(prev.mode == Mode.GOING_OUT) & (s.mode == Mode.DUMPING)]), at

    # decisions: ENTER exactly for robots at home; CONTACT only for empty robots going in, in contact,
    # either free (a new contact) or paired with a stalled-out partner (a failed head-on attempt)
    assert np.array_equal(s.decision == Decision.ENTER, s.mode == Mode.HOME), f"ENTER decision mismatch {at}"
    c = s.decision == Decision.CONTACT
    assert np.all(s.mode[c] == Mode.GOING_IN), f"CONTACT decision for a robot not going in {at}"
    assert np.all(s.contact[c] & ~s.carrying[c] & (s.stall[c] == 0.0)), at
    b_c, i_c = np.nonzero(c & (s.partner >= 0))
    j_c = s.partner[b_c, i_c]
    assert np.all(s.partner[b_c, j_c] == i_c) and np.all(s.stall[b_c, j_c] == 0.0), at
    assert np.all(s.mode[b_c, j_c] == Mode.GOING_OUT), f"failed head-on partner not going out {at}"
    assert np.all((s.decision >= 0) & (s.decision < len(Decision))), at

    # actions are read exactly where a decision was pending
    was_contact = prev.decision == Decision.CONTACT
    was_enter = prev.decision == Decision.ENTER
    yield_ = actions == Action.YIELD
    same(s.contact_decisions - prev.contact_decisions, was_contact, at, "contact_decisions step")
    same(s.give_ups - prev.give_ups, was_contact & yield_, at, "give_ups step")
    assert np.all(s.mode[was_contact & yield_] == Mode.GOING_OUT), at
    assert np.all(IN_TUNNEL[s.mode[was_contact & ~yield_]]), at
    assert np.all(s.mode[was_enter & yield_] == Mode.RESTING), at      # rest_time > dt here
    assert np.all(AFTER_ENTRY_DECISION[s.mode[was_enter & ~yield_]]), at
    entered = ((prev.mode == Mode.ENTERING) | (was_enter & ~yield_)) & inside   # decide, then enter
    same(s.trips - prev.trips, entered, at, "trips step")
    assert np.all(entered.sum(axis=1) <= 1), f"two robots entered one tunnel in one tick {at}"
    same(s.rests - prev.rests, (prev.mode == Mode.RESTING) & (s.mode == Mode.HOME), at, "rests step")

    # partner links: symmetric, between a robot going in and one going out, same maneuver clock
    has = s.partner >= 0
    j = np.where(has, s.partner, 0)
    back = np.take_along_axis(s.partner, j, axis=1)
    own = np.broadcast_to(np.arange(N), s.partner.shape)
    assert np.all(back[has] == own[has]), f"asymmetric partner link {at}"
    assert np.all(chain[has]), at
    assert np.all(np.take_along_axis(s.mode, j, axis=1)[has] != s.mode[has]), at
    assert np.all(np.take_along_axis(s.stall, j, axis=1)[has] == s.stall[has]), at
    assert np.all(s.stall >= 0.0) and np.all(s.partner >= -1) and np.all(s.partner < N), at

    # contact flags and clusters
    assert not s.contact[~inside].any(), f"contact flag on a robot outside {at}"
    assert np.all(s.cluster[~inside] == 0) and np.all(s.cluster[inside] >= 1), at
    assert np.array_equal(s.contact[inside], s.cluster[inside] >= 2), at
    assert np.all(s.cluster <= N), at
    assert np.all(s.jam_count[:, :2] == 0) and np.all(s.jam_time[:, :2] == 0.0), at
    sizes = np.arange(N + 1)
    close(((s.jam_time - prev.jam_time) * sizes).sum(axis=1), dt * s.contact.sum(axis=1), at,
          "jam_time step x size vs robots in contact")

    # per-robot totals
    assert np.all(s.give_ups <= s.contact_decisions) and np.all(s.successes <= s.trips), at


def run_checked(p: TunnelParams, seed: int, ticks: int, n_random: int,
                single_file: bool) -> tuple[core.TunnelState, dict[str, int]]:
    """Run B tunnels checking every tick; returns the state and counts of what was seen."""
    rng = np.random.default_rng(seed)
    state = core.init_state(p, B)
    seen = {"maneuver_ticks": 0, "full_face_ticks": 0, "growth_ticks": 0}
    for k in range(ticks):
        prev = state.copy()
        actions = mixed_actions(rng, state, n_random)
        core.tick(p, state, actions)
        check_tick(p, prev, state, actions, k, single_file=single_file)
        seen["maneuver_ticks"] += int((state.partner >= 0).any())
        seen["full_face_ticks"] += int((AT_FACE[state.mode].sum(axis=1) == p.face_capacity).any())
        seen["growth_ticks"] += int((state.length > prev.length).any())
    return state, seen


@pytest.mark.parametrize("n_robots", SIZES)
@pytest.mark.parametrize("growing, face_capacity", [(True, 1), (False, 1), (True, 2), (False, 2)])
def test_invariants_every_tick(n_robots: int, growing: bool, face_capacity: int) -> None:
    p = fast_params(n_robots, face_capacity=face_capacity, growing=growing, duration=1200.0)
    assert p.rest_time > p.dt
    state, seen = run_checked(p, seed=100 * n_robots + 10 * face_capacity + growing, ticks=p.max_ticks,
                              n_random=2, single_file=True)
    # the run is meaningful only if the mechanisms fired
    assert core.truncated(p, state).all()
    dug = state.successes.sum(axis=1) > 0
    # 16 robots in a 4 BL tunnel can gridlock a tunnel for the whole run; fewer never do
    assert (dug.all() if n_robots <= 7 else dug.any()) and state.rests[:2].sum() > 0
    assert state.rests[2:].sum() == 0          # Reversal-like rows always enter
    if n_robots >= face_capacity:
        assert seen["full_face_ticks"] > 0     # with face_capacity 2, two robots did share the face
    if growing:
        assert np.all(state.length > p.initial_length) and seen["growth_ticks"] > 0
    if n_robots >= 3:
        assert state.give_ups[2:].sum() > 0 and state.jam_count[:, 2:].sum() > 0
        assert seen["maneuver_ticks"] > 0     # head-on maneuvers happened
    if n_robots == 1:
        assert state.time_contact.sum() == 0 and state.contact_decisions.sum() == 0
        assert seen["maneuver_ticks"] == 0


def corruptible_tick() -> tuple[TunnelParams, core.TunnelState, core.TunnelState, np.ndarray, int, int]:
    """A real tick (prev -> state) whose row r has two robots travelling, one at the face and one at home."""
    p = fast_params(7, growing=False, duration=1000.0)
    rng = np.random.default_rng(8)
    s = core.init_state(p, B)
    for k in range(p.max_ticks):
        prev = s.copy()
        actions = mixed_actions(rng, s, 2)
        core.tick(p, s, actions)
        ok = ((CHAIN[s.mode] & (s.partner < 0)).sum(axis=1) >= 2) & AT_FACE[s.mode].any(axis=1) \
            & (s.mode == Mode.HOME).any(axis=1)
        if k > 100 and ok.any():
            return p, prev, s, actions, k, int(np.flatnonzero(ok)[0])
    raise AssertionError("no suitable tick found")


def corrupt(s: core.TunnelState, r: int, what: str) -> None:
    """Break one invariant in row r of ``s`` (in place)."""
    home = int(np.flatnonzero(s.mode[r] == Mode.HOME)[0])
    face = int(np.flatnonzero(AT_FACE[s.mode[r]])[0])
    i, j = np.flatnonzero(CHAIN[s.mode[r]] & (s.partner[r] < 0))[:2]
    if what == "home robot inside":
        s.x[r, home] = 0.5
    elif what == "mass without a dump":
        s.mass[r] += 1.0
    elif what == "length off":
        s.length[r] += 1.0
    elif what == "chain overlap":
        s.x[r, j] = s.x[r, i] + 0.5 if s.x[r, i] + 0.5 <= s.length[r] - 0.5 else s.x[r, i] - 0.5
    elif what == "face robot off the face":
        s.x[r, face] -= 0.5
    elif what == "carrying at home":
        s.carrying[r, home] = True
    elif what == "contact decision at the face":
        s.decision[r, face] = Decision.CONTACT
    elif what == "one-sided partner":
        s.partner[r, i] = j
    elif what == "contact time over tunnel time":
        s.time_contact[r, 0] = s.time_in_tunnel[r, 0] + 5.0
    elif what == "lost trip":
        s.trips[r, 0] -= 1
    else:
        raise KeyError(what)


CORRUPTIONS = ["home robot inside", "mass without a dump", "length off", "chain overlap",
               "face robot off the face", "carrying at home", "contact decision at the face",
               "one-sided partner", "contact time over tunnel time", "lost trip"]


@pytest.mark.parametrize("corruption", CORRUPTIONS)
def test_invariant_checker_catches(corruption: str) -> None:
    """The per-tick checker is not vacuous: it passes on the real tick and fails on a corrupted copy."""
    p, prev, s, actions, k, r = corruptible_tick()
    check_tick(p, prev, s, actions, k)
    bad = s.copy()
    corrupt(bad, r, corruption)
    with pytest.raises(AssertionError):
        check_tick(p, prev, bad, actions, k)


def test_shared_face_keeps_single_file() -> None:
    p = fast_params(3, face_capacity=2, growing=False, duration=600.0)
    rng = np.random.default_rng(0)
    s = core.init_state(p, B)
    smallest = np.inf
    for _ in range(p.max_ticks):
        core.tick(p, s, mixed_actions(rng, s, 2))
        smallest = min(smallest, float(min_chain_gap(s).min()))
    # robots leave a shared face one at a time, into a clear lane: they never overlap
    assert smallest >= 1.0 - 1e-9, f"two robots travelling in the tunnel {smallest:g} BL apart"


def mass_at_half_and_end(face_capacity: int) -> tuple[np.ndarray, np.ndarray]:
    """Active (everyone always GO) in 8 fixed 4 BL tunnels with 3 robots: mass at half time and at the end."""
    p = fast_params(3, face_capacity=face_capacity, growing=False, duration=2400.0)
    K = 8
    s = core.init_state(p, K, seed=3)
    go = np.zeros((K, 3), np.int64)
    half = p.max_ticks // 2
    for _ in range(half):
        core.tick(p, s, go)
    mass_half = s.mass.copy()
    for _ in range(half, p.max_ticks):
        core.tick(p, s, go)
    return mass_half, s.mass


def test_tunnels_keep_excavating() -> None:
    """Control for the shared-face test below: one place at the face, every tunnel digs in both halves."""
    mass_half, mass_end = mass_at_half_and_end(face_capacity=1)
    assert np.all(mass_half > 0) and np.all(mass_end > mass_half), (mass_half, mass_end)


def test_shared_face_tunnels_keep_excavating() -> None:
    mass_half, mass_end = mass_at_half_and_end(face_capacity=2)
    assert np.all(mass_end > mass_half), (mass_half, mass_end)


# ---------------------------------------------------------------------------
# batching: a row is its tunnel alone; active masks
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("n_robots", SIZES)
def test_batch_row_equals_tunnel_alone(n_robots: int) -> None:
    p = fast_params(n_robots, face_capacity=1 + n_robots % 2, growing=n_robots != 7, dt=0.5, duration=400.0)
    rng = np.random.default_rng(n_robots)
    batch = core.init_state(p, B, seed=n_robots)
    alone = [core.init_state(p, 1, seed=n_robots, trials=np.array([b])) for b in range(B)]
    p_yield = np.linspace(0.1, 0.9, B)[:, None]      # each tunnel its own policy
    for k in range(p.max_ticks):
        actions = (rng.random((B, n_robots)) < p_yield).astype(np.int64)
        core.tick(p, batch, actions)
        for b in range(B):
            core.tick(p, alone[b], actions[b:b + 1])
        for name in FIELDS:
            stacked = np.concatenate([getattr(a, name) for a in alone])
            assert np.array_equal(getattr(batch, name), stacked), f"{name} differs at tick {k + 1}"
    assert batch.successes.sum() > 0 and len({float(m) for m in batch.mass}) > 1   # rows did differ


@pytest.mark.parametrize("n_robots", [3, 16])
def test_tick_active_mask(n_robots: int) -> None:
    p = fast_params(n_robots, growing=True, duration=1000.0)
    rng = np.random.default_rng(7)
    state = core.init_state(p, B)
    masks = [np.ones(B, bool), np.zeros(B, bool)]
    for k in range(600):
        actions = rng.integers(0, 2, size=(B, n_robots))
        mask = masks[k] if k < len(masks) else rng.random(B) < 0.6
        before = state.copy()
        full = state.copy()
        core.tick(p, full, actions)
        core.tick(p, state, actions, active=mask)
        for name in FIELDS:
            got = getattr(state, name)
            assert np.array_equal(got[~mask], getattr(before, name)[~mask]), f"inactive {name} changed"
            assert np.array_equal(got[mask], getattr(full, name)[mask]), f"active {name} != full tick"
    assert not np.array_equal(state.t, np.full(B, state.t[0]))   # rows did advance unevenly
    assert state.successes.sum() > 0


# ---------------------------------------------------------------------------
# masked reset
# ---------------------------------------------------------------------------
def test_reset_rows_touches_only_its_rows() -> None:
    p = fast_params(7, growing=True, duration=1000.0)
    rng = np.random.default_rng(1)
    state = core.init_state(p, B)
    for _ in range(400):
        core.tick(p, state, rng.integers(0, 2, (B, 7)))
    fresh = core.init_state(p, B, seed=5, trials=np.arange(10, 10 + B))
    mask = np.array([True, False, True, False, False])
    before = state.copy()
    assert not any(np.array_equal(getattr(before, n)[mask], getattr(fresh, n)[mask]) for n in ("t", "mass"))
    core.reset_rows(p, state, mask, seed=5, trials=np.array([10, 12]))
    for name in FIELDS:
        got = getattr(state, name)
        assert np.array_equal(got[mask], getattr(fresh, name)[mask]), f"reset row {name} is not fresh"
        assert np.array_equal(got[~mask], getattr(before, name)[~mask]), f"untouched row {name} changed"
        assert got.dtype == getattr(before, name).dtype
    # a reset row then evolves exactly like a fresh tunnel
    actions = rng.integers(0, 2, (B, 7))
    core.tick(p, state, actions)
    lone = core.init_state(p, 1, seed=5, trials=np.array([12]))
    core.tick(p, lone, actions[2:3])
    assert_states_equal(state.rows(2), lone, "after a tick from the reset row")
    # all-False mask: nothing changes
    snap = state.copy()
    core.reset_rows(p, state, np.zeros(B, bool), seed=5, trials=np.zeros(0, np.int64))
    assert_states_equal(state, snap, "after an all-False reset")


@pytest.mark.parametrize("mask", [np.ones(B - 1, bool), np.ones((B, 1), bool), np.ones(B + 2, bool), True])
def test_reset_rows_rejects_bad_mask_shape(mask) -> None:
    p = fast_params(3)
    state = core.init_state(p, B)
    snap = state.copy()
    with pytest.raises(ValueError, match=r"mask must have shape \(5,\)"):
        core.reset_rows(p, state, mask, seed=0, trials=np.arange(B))
    assert_states_equal(state, snap, "after a rejected reset")


# ---------------------------------------------------------------------------
# determinism
# ---------------------------------------------------------------------------
def test_same_seed_same_trajectory_other_seed_differs() -> None:
    p = fast_params(3, growing=True, duration=2500.0)
    seeds = (42, 42, 43)
    rngs = [np.random.default_rng(seed) for seed in seeds]   # the actions
    states = [core.init_state(p, 3, seed=seed) for seed in seeds]
    ticks_differing = 0
    for k in range(p.max_ticks):
        for rng, s in zip(rngs, states, strict=True):
            core.tick(p, s, rng.integers(0, 2, (3, 3)))
        assert_states_equal(states[0], states[1], f"at tick {k + 1} for the same seed")
        ticks_differing += any(not np.array_equal(getattr(states[0], n), getattr(states[2], n))
                               for n in FIELDS)
    assert p.max_ticks >= 2000 and states[0].successes.sum() > 0
    assert ticks_differing > p.max_ticks // 2
    assert not np.array_equal(states[0].mass, states[2].mass)


# ---------------------------------------------------------------------------
# controllers through the core: Active never gives up, Reversal gives up with P_r
# ---------------------------------------------------------------------------
def run_policy(name: str, p: TunnelParams, num: int, seed: int, **kwargs) -> core.TunnelState:
    policy = make_policy(name, **kwargs)
    pstate = policy.initial_state(num, p.n_robots, seed=seed + 1)
    s = core.init_state(p, num, seed=seed)
    for _ in range(p.max_ticks):
        obs, mask = core.observe(p, s)
        actions, pstate = policy.act(obs, mask, pstate)
        actions = core.check_actions(actions, (num, p.n_robots))
        core.tick(p, s, actions)
    return s


def test_active_never_gives_up_nor_rests() -> None:
    p = fast_params(3, growing=False, duration=1200.0, drop_prob=0.0)
    s = run_policy("active", p, 8, seed=0)
    assert s.contact_decisions.sum() > 50        # it had many chances to give up
    assert s.give_ups.sum() == 0 and s.rests.sum() == 0
    # without pellet loss every ended trip was successful
    assert np.all(s.successes == s.trips - ON_TRIP[s.mode])
    # with it, some loaded robots came home empty (and an Active robot never gives up)
    lossy = run_policy("active", p.replace(drop_prob=0.5), 8, seed=0)
    assert lossy.give_ups.sum() == 0
    assert np.any(lossy.successes < lossy.trips - ON_TRIP[lossy.mode])


@pytest.mark.parametrize("p_reverse", [0.2, 0.8])
def test_reversal_gives_up_on_the_fraction_p_r(p_reverse: float) -> None:
    p = fast_params(3, growing=False, duration=1500.0)
    s = run_policy("reversal", p, 10, seed=int(10 * p_reverse), p_reverse=p_reverse)
    n, g = int(s.contact_decisions.sum()), int(s.give_ups.sum())
    assert n >= 300, n
    assert abs(g - p_reverse * n) <= 4.0 * math.sqrt(n * p_reverse * (1 - p_reverse)), (g, n)
    assert s.rests.sum() == 0


def test_reversal_with_p_one_gives_up_on_every_contact_decision() -> None:
    p = fast_params(3, growing=False, duration=1200.0)
    s = run_policy("reversal", p, 6, seed=5, p_reverse=1.0)
    assert s.contact_decisions.sum() > 20
    np.testing.assert_array_equal(s.give_ups, s.contact_decisions)


# ---------------------------------------------------------------------------
# event-driven stepping
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("n_robots", [1, 3, 7])
def test_step_until_decision(n_robots: int) -> None:
    p = fast_params(n_robots, growing=True, duration=900.0)
    policy = make_policy("random")
    pstate = policy.initial_state(B, n_robots, seed=1)
    mask_rng = np.random.default_rng(3)
    s = core.init_state(p, B, seed=2)
    calls, saw_multi_tick = 0, False
    while not core.truncated(p, s).all():
        obs, amask = core.observe(p, s)
        actions, pstate = policy.act(obs, amask, pstate)
        active = mask_rng.random(B) < 0.7 if calls % 3 else None
        before = s.copy()
        ticks = core.step_until_decision(p, s, actions, active=active)
        calls += 1
        assert ticks.shape == (B,) and ticks.dtype == np.int64
        moved = np.ones(B, bool) if active is None else active.copy()
        moved &= ~core.truncated(p, before)
        np.testing.assert_allclose(s.t - before.t, ticks * p.dt)
        assert np.all(ticks[moved] >= 1) and np.all(ticks[~moved] == 0)
        for name in FIELDS:
            assert np.array_equal(getattr(s, name)[~moved], getattr(before, name)[~moved]), name
        pending = (s.decision != Decision.NONE).any(axis=1)
        assert np.all((pending | core.truncated(p, s))[moved]), "a tunnel stopped with no decision pending"
        assert np.all(s.t <= p.trial_duration + 1e-9)
        saw_multi_tick |= bool((ticks > 1).any())
        assert calls < 10 * p.max_ticks
    assert saw_multi_tick and s.successes.sum() > 0
    assert core.step_until_decision(p, s, np.zeros((B, n_robots), np.int64)).sum() == 0


def test_step_until_decision_matches_a_tick_loop() -> None:
    """Same streams, same trajectory as ticking each tunnel until its first decision (actions on tick 1)."""
    p = fast_params(3, growing=False, duration=600.0)
    act_rng = np.random.default_rng(10)
    a, b = core.init_state(p, B, seed=9), core.init_state(p, B, seed=9)
    calls = 0
    while not core.truncated(p, a).all():
        actions = act_rng.integers(0, 2, (B, 3))
        # every other call steps only some tunnels (the rest must stay untouched)
        active = act_rng.random(B) < 0.6 if calls % 2 else None
        calls += 1
        ticks = core.step_until_decision(p, a, actions, active=active)
        go = ~core.truncated(p, b) if active is None else active & ~core.truncated(p, b)
        n = np.zeros(B, np.int64)
        first = True
        while go.any():
            now = actions if first else np.zeros_like(actions)
            core.tick(p, b, now, active=go)
            n += go
            first = False
            go &= ~(b.decision != Decision.NONE).any(axis=1) & ~core.truncated(p, b)
        np.testing.assert_array_equal(ticks, n)
        assert_states_equal(a, b, "between event-driven and tick-by-tick stepping")


# ---------------------------------------------------------------------------
# observations
# ---------------------------------------------------------------------------
def busy_state(n_robots: int = 7, ticks: int = 300) -> tuple[TunnelParams, core.TunnelState]:
    p = fast_params(n_robots, growing=True, duration=1200.0)
    rng = np.random.default_rng(4)
    s = core.init_state(p, B)
    for _ in range(ticks):
        core.tick(p, s, mixed_actions(rng, s, 2))
    return p, s


def test_observe_shapes_and_fields() -> None:
    assert OBS_DIM == sum(f.width for f in OBS_FIELDS) and list(OBS) == [f.name for f in OBS_FIELDS]
    p, s = busy_state()
    N = s.n_robots
    rng = np.random.default_rng(5)
    saw = set()
    for _ in range(300):
        obs, mask = core.observe(p, s)
        assert obs.shape == (B, N, OBS_DIM) and obs.dtype == np.float32
        assert mask.shape == (B, N, 2) and mask.dtype == np.int8
        onehot = obs[..., OBS["mode"]]
        assert np.all(onehot.sum(axis=-1) == 1.0) and np.array_equal(onehot.argmax(axis=-1), s.mode)
        dec = obs[..., OBS["decision"]]
        assert np.array_equal(dec[..., 0] == 1.0, s.decision == Decision.ENTER)
        assert np.array_equal(dec[..., 1] == 1.0, s.decision == Decision.CONTACT)
        assert np.all(mask[..., Action.GO] == 1)
        assert np.array_equal(mask[..., Action.YIELD] == 1, dec.sum(axis=-1) == 1.0)
        for name, value in (("robot_contact", s.contact), ("wall_contact", s.wall), ("carrying", s.carrying),
                            ("measured_this_trip", s.measured_trip), ("odometry", s.odo),
                            ("length_measurement", s.length_meas), ("trips", s.trips),
                            ("successful_trips", s.successes), ("rests", s.rests)):
            np.testing.assert_array_equal(obs[..., OBS[name]][..., 0], value.astype(np.float32), err_msg=name)
        time = obs[..., OBS["time"]][..., 0]
        assert np.all((time >= 0) & (time <= 1)) and np.allclose(time, (s.t / p.trial_duration)[:, None])
        outcome = obs[..., OBS["last_outcome"]]
        assert np.all(outcome.sum(axis=-1) == (s.last_outcome != Outcome.NONE))
        saw |= {int(d) for d in np.unique(s.decision)}
        core.tick(p, s, mixed_actions(rng, s, 2))
    assert saw == {int(d) for d in Decision}     # both kinds of decision were observed


def test_observation_layout_has_no_privileged_field() -> None:
    names = [f.name for f in OBS_FIELDS]
    privileged = set(core.GLOBAL_PER_TUNNEL) | {"x", "position", "mass", "length", "tunnel_length", "partner",
                                                "cluster", "load"}
    assert not privileged & set(names)
    assert not any("mass" in n or n.startswith("tunnel") for n in names)
    assert [n for n in names if "length" in n] == ["length_measurement"]   # L' is measured, not told


def test_no_observation_column_tracks_true_length_or_mass() -> None:
    p = fast_params(3, growing=True, duration=1500.0, odometry_noise=0.05, slip_noise=0.15)
    rng = np.random.default_rng(6)
    s = core.init_state(p, 2 * B, seed=6)   # enough tunnels that their lengths differ
    equal_length = np.ones(OBS_DIM, bool)
    equal_mass = np.ones(OBS_DIM, bool)
    for _ in range(p.max_ticks):
        core.tick(p, s, mixed_actions(rng, s, 0))
        obs, _ = core.observe(p, s)
        equal_length &= np.all(obs == s.length.astype(np.float32)[:, None, None], axis=(0, 1))
        equal_mass &= np.all(obs == s.mass.astype(np.float32)[:, None, None], axis=(0, 1))
    assert s.length.max() >= 3.0 and len(set(s.length.tolist())) > 1
    assert not equal_length.any() and not equal_mass.any()


def test_observe_ignores_privileged_state_and_is_local() -> None:
    p, s = busy_state()
    obs, mask = core.observe(p, s)
    other = s.copy()
    other.length += 3.0
    other.mass += 1000.0
    other.x = np.where(other.x >= 0, other.x + 0.37, other.x)   # everyone's true position
    other.timer += 5.0
    other.stall += 2.0
    other.partner[:] = -1
    other.load *= 1.5
    other.cluster += 1
    other.deposited += 1.0
    other.time_outside += 3.0
    other.time_in_tunnel += 3.0
    other.time_contact += 1.0
    other.give_ups += 2
    other.contact_decisions += 2
    other.jam_count += 1
    other.jam_time += 1.0
    obs2, mask2 = core.observe(p, other)
    assert np.array_equal(obs, obs2) and np.array_equal(mask, mask2)
    # a robot's observation depends on its own state only (no communication), and on it
    poked = s.copy()
    poked.odo[:, 2] += 0.5
    poked.contact[:, 2] = ~poked.contact[:, 2]
    poked.mode[:, 2] = np.where(poked.mode[:, 2] == Mode.HOME, Mode.RESTING, Mode.HOME)
    poked.decision[:, 2] = np.where(poked.mode[:, 2] == Mode.HOME, Decision.ENTER, Decision.NONE)
    obs3, mask3 = core.observe(p, poked)
    keep = np.arange(s.n_robots) != 2
    assert np.array_equal(obs3[:, keep], obs[:, keep]) and np.array_equal(mask3[:, keep], mask[:, keep])
    assert np.all(np.any(obs3[:, 2] != obs[:, 2], axis=-1))


def test_global_state_holds_the_privileged_values() -> None:
    p, s = busy_state(3)
    g = core.global_state(p, s)
    assert g.shape == (B, core.global_state_dim(3)) and g.dtype == np.float32
    head = len(core.GLOBAL_PER_TUNNEL)
    np.testing.assert_allclose(g[:, core.GLOBAL_PER_TUNNEL.index("tunnel_length")], s.length)
    np.testing.assert_allclose(g[:, core.GLOBAL_PER_TUNNEL.index("mass_kg")], s.mass / 1000.0, rtol=1e-6)
    per = g[:, head:].reshape(B, 3, len(core.GLOBAL_PER_ROBOT))
    np.testing.assert_allclose(per[..., core.GLOBAL_PER_ROBOT.index("x")], s.x, rtol=1e-6)


# ---------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("actions, pattern", [
    (np.zeros((B, 2), np.int64), r"shape \(5, 3\)"),
    (np.zeros((3, B), np.int64), r"shape \(5, 3\)"),
    (np.zeros(B * 3, np.int64), r"shape \(5, 3\)"),
    (np.full((B, 3), 2), r"0 \(GO\) or 1 \(YIELD\)"),
    (np.full((B, 3), -1), r"0 \(GO\) or 1 \(YIELD\)"),
    (np.full((B, 3), 0.5), r"integers"),
])
def test_check_actions_rejects(actions, pattern) -> None:
    with pytest.raises(ValueError, match=pattern):
        core.check_actions(actions, (B, 3))


def test_check_actions_accepts_integral_values() -> None:
    a = core.check_actions(np.array([[0.0, 1.0, 1.0]] * B), (B, 3))
    assert np.issubdtype(a.dtype, np.integer) and a.tolist() == [[0, 1, 1]] * B
    assert core.check_actions(np.ones((B, 3), np.int8), (B, 3)).shape == (B, 3)


@pytest.mark.parametrize("num_envs", [0, -2])
def test_init_state_rejects_no_tunnels(num_envs: int) -> None:
    with pytest.raises(ValueError, match="num_envs"):
        core.init_state(fast_params(3), num_envs)


@pytest.mark.parametrize("changes, name", [
    ({"n_robots": 0}, "n_robots"),
    ({"n_robots": 2.5}, "n_robots"),
    ({"n_robots": True}, "n_robots"),
    ({"face_capacity": 0}, "face_capacity"),
    ({"grab_success": 1.5}, "grab_success"),
    ({"pass_success": -0.1}, "pass_success"),
    ({"pass_success": 0.0}, "pass_success"),
    ({"load_spread": 1.2}, "load_spread"),
    ({"dt": -1.0}, "dt"),
    ({"dt": 0.0}, "dt"),
    ({"trial_duration": 0.0}, "trial_duration"),
    ({"rest_time": -5.0}, "rest_time"),
    ({"contact_time": math.nan}, "contact_time"),
    ({"dig_time": math.inf}, "dig_time"),
    ({"wall_rate_move": -0.1}, "wall_rate_move"),
    ({"dt": 10.0, "trial_duration": 5.0, "speed_in": 0.01, "speed_out": 0.01}, r"dt .*trial_duration"),
    ({"speed_in": 0.6, "dt": 1.0}, "speed"),
    ({"speed_out": 0.3, "dt": 2.0}, "speed"),
    ({"initial_length": 0.5}, "initial_length"),
    ({"fixed_length": 0.5}, "fixed_length"),
    ({"fixed_length": -3.0}, "fixed_length"),
    ({"jam_exponent": -1.0}, "jam_exponent"),
    ({"drop_prob": 1.5}, "drop_prob"),
    ({"speed_spread": 1.0}, "speed_spread"),
    ({"speed_spread": -0.1}, "speed_spread"),
    ({"speed_in": 0.4, "speed_spread": 0.5}, "fastest robot"),
])
def test_bad_parameter_names_itself(changes: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        make_params(**changes)
    with pytest.raises(ValueError, match=name):
        TunnelParams(**changes)


def test_unknown_parameter_and_bad_overrides() -> None:
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) speed"):
        make_params(speed=0.1)
    with pytest.raises(ValueError, match="unknown parameter 'speed'"):
        parse_overrides(["speed=0.1"])
    with pytest.raises(ValueError, match=r"'dt' must look like name=value"):
        parse_overrides(["dt"])
    with pytest.raises(ValueError, match=r"dt needs a number, got 'abc'"):
        parse_overrides(["dt=abc"])
    with pytest.raises(ValueError, match=r"n_robots needs an integer"):
        parse_overrides(["n_robots=2.5"])
    got = parse_overrides(["dt=0.5", " n_robots = 7", "fixed_length=none"])
    assert got == {"dt": 0.5, "n_robots": 7, "fixed_length": None} and isinstance(got["n_robots"], int)
    assert make_params(**got).n_robots == 7 and set(got) <= set(PARAM_NAMES)
    with pytest.raises(ValueError, match="speed"):
        fast_params(3).replace(speed=1.0)


# ---------------------------------------------------------------------------
# robot counts, jams
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("n_robots", SIZES)
def test_robot_counts_run_an_hour_and_excavate(n_robots: int) -> None:
    p = make_params(n_robots=n_robots, trial_duration=3600.0)
    r = evaluate("active", p, num_trials=2, seed=n_robots)
    assert r.trips.shape == (2, n_robots) and r.times[-1] == 3600.0
    assert np.all(r.mass_g > 0)
    np.testing.assert_allclose(r.time_outside + r.time_in_tunnel, 3600.0)
    if n_robots == 1:
        assert r.time_contact.sum() == 0 and r.contact_decisions.sum() == 0
        assert r.jam_count.sum() == 0 and r.jam_time.sum() == 0


def test_jams_of_three_in_a_short_fixed_tunnel() -> None:
    p = make_params(n_robots=3, fixed_length=6.0, trial_duration=3600.0)
    r = evaluate("active", p, num_trials=12, seed=0)
    assert r.time_contact.sum() > 0 and r.jam_time[:, 2:].sum() > 0
    assert np.any(r.jam_count[:, 3] > 0), "no 3-robot jam in 12 hours of Active in a 6 BL tunnel"
    # with 3 robots a 3-robot cluster can only form by a robot newly touching: every one is counted
    np.testing.assert_array_equal(r.jam_count[:, 3] > 0, r.jam_time[:, 3] > 0)
    assert np.all(r.jam_time[r.jam_count > 0] > 0)
    # jam time is cluster presence: summed over cluster sizes, robot-seconds in contact
    sizes = np.arange(4)
    np.testing.assert_allclose((r.jam_time * sizes).sum(axis=1), r.time_contact.sum(axis=1))
    assert np.all(r.jam_count[:, :2] == 0)


def merging_clusters() -> tuple[TunnelParams, core.TunnelState]:
    """Two touching pairs in a fixed 8 BL tunnel: {0, 1} going in, {2 waiting, 3 digging at the face}.
    Robot 1 closes the 0.25 BL gap to robot 2 in one tick while robot 0 follows it (follow_gap 0)."""
    p = make_params(n_robots=4, fixed_length=8.0, face_capacity=1, dt=1.0, trial_duration=100.0,
                    speed_in=0.25, speed_out=0.25, speed_spread=0.0, follow_gap=0.0, dig_time=1000.0,
                    wall_rate_move=0.0, wall_rate_maneuver=0.0)
    s = core.init_state(p, 1)
    xf = p.fixed_length - 0.5
    s.mode[0] = [Mode.GOING_IN, Mode.GOING_IN, Mode.GOING_IN, Mode.DIGGING]
    s.decision[0] = Decision.NONE
    s.x[0] = [xf - 3.25, xf - 2.25, xf - 1.0, xf]
    s.odo[0] = s.x[0]
    s.timer[0, 3] = 500.0
    s.contact[0] = True
    s.cluster[0] = 2
    s.trips[0] = 1
    s.jam_count[0, 2] = 2
    return p, s


def test_jam_formed_by_merging_clusters_is_counted() -> None:
    p, s = merging_clusters()
    core.tick(p, s, np.zeros((1, 4), np.int64))
    assert np.all(s.cluster[0] == 4) and s.jam_time[0, 4] == p.dt   # the 4-robot jam exists
    assert s.jam_count[0, 4] == 1


def test_merging_clusters_setup_forms_a_four_jam() -> None:
    """The scenario of the test above does form a 4-robot cluster (so that it tests the counter only)."""
    p, s = merging_clusters()
    core.tick(p, s, np.zeros((1, 4), np.int64))
    np.testing.assert_allclose(np.diff(s.x[0]), 1.0)
    assert np.all(s.contact[0]) and np.all(s.cluster[0] == 4) and s.jam_time[0, 4] == p.dt


# ---------------------------------------------------------------------------
# pellet loss in collisions, unequal robots
# ---------------------------------------------------------------------------
def trial_where(want, n_robots: int, seed: int = 0) -> int:
    """The first trial of ``seed`` whose first-tick numbers ``u`` (N, N_RANDOM) satisfy ``want(u)``
    (computed with the reference generator), so that a test can pick the draws it needs."""
    for trial in range(10_000):
        key = stream_key_py(seed, trial)
        u = np.array([[uniform_py(key, 0, i, use) for use in range(core.N_RANDOM)] for i in range(n_robots)])
        if want(u):
            return trial
    raise AssertionError("no trial with the wanted draws")


def head_on_pair(drop_prob: float, want=lambda u: True) -> tuple[TunnelParams, core.TunnelState]:
    """Robot 0 going in and robot 1 coming out loaded, in a head-on maneuver that ends this tick;
    the tunnel runs the first trial whose first-tick draws satisfy ``want``."""
    p = make_params(n_robots=2, fixed_length=6.0, pass_success=0.5, drop_prob=drop_prob,
                    wall_rate_move=0.0, wall_rate_maneuver=0.0, one_decision_per_contact=False)
    ends = core.model_arrays(p)[3][2]   # the attempt of a pair ends this tick: robot 0's MANEUVER draw

    def ending(u):
        return u[0, core.R.MANEUVER] < ends and want(u)

    s = core.init_state(p, 1, seed=0, trials=np.array([trial_where(ending, 2)]))
    s.mode[0] = [Mode.GOING_IN, Mode.GOING_OUT]
    s.decision[0] = Decision.NONE
    s.x[0] = [2.0, 3.0]
    s.partner[0] = [1, 0]
    s.stall[0] = [core.ATTEMPT, core.ATTEMPT]
    s.carrying[0, 1] = True
    s.load[0, 1] = 17.0
    s.contact[0] = True
    s.cluster[0] = 2
    return p, s


@pytest.mark.parametrize("lost", [True, False])
def test_loaded_robot_drops_its_pellets_in_a_head_on_maneuver(lost: bool) -> None:
    # robot 0's PASS draw: the attempt fails; the loaded partner's PASS draw decides the drop
    p, s = head_on_pair(drop_prob=0.3, want=lambda u: u[0, core.R.PASS] >= 0.5
                        and bool(u[1, core.R.PASS] < 0.3) == lost)
    core.tick(p, s, np.zeros((1, 2), np.int64))
    assert s.decision[0, 0] == Decision.CONTACT          # the failed attempt asks again
    assert bool(s.carrying[0, 1]) is not lost
    assert s.load[0, 1] == (0.0 if lost else 17.0)


def test_dropped_load_makes_an_unsuccessful_trip() -> None:
    p, s = head_on_pair(drop_prob=1.0, want=lambda u: u[0, core.R.PASS] < 0.5)   # the attempt passes
    core.tick(p, s, np.zeros((1, 2), np.int64))
    assert s.x[0, 1] < s.x[0, 0] and not s.carrying[0, 1]   # and the load is lost
    for _ in range(60):   # it travels home empty: no dump
        core.tick(p, s, np.zeros((1, 2), np.int64))
        assert s.mode[0, 1] != Mode.DUMPING
        if s.mode[0, 1] == Mode.EXIT_HOME:
            break
    assert s.mode[0, 1] == Mode.EXIT_HOME and s.mass[0] == 0.0 and s.successes[0, 1] == 0
    assert s.last_outcome[0, 1] == Outcome.UNSUCCESSFUL


def test_no_drops_without_drop_prob() -> None:
    p, s = head_on_pair(drop_prob=0.0, want=lambda u: u[1, core.R.PASS] < 0.05)   # a draw that would drop
    core.tick(p, s, np.zeros((1, 2), np.int64))
    assert s.carrying[0, 1] and s.load[0, 1] == 17.0


def test_speed_spread_orders_the_robots() -> None:
    p = make_params(n_robots=3, speed_spread=0.2)
    assert p.speed_factors == pytest.approx((0.8, 1.0, 1.2))
    assert make_params(n_robots=1, speed_spread=0.2).speed_factors == (1.0,)
    # alone in the tunnel (the others rest), the faster robot makes more trips
    trips = []
    for robot in (0, 2):
        q = make_params(n_robots=3, speed_spread=0.2, fixed_length=5.0, trial_duration=3600.0)
        probs = [0.0, 0.0, 0.0]
        probs[robot] = 1.0
        r = evaluate(make_policy("lorenz", probs=probs), q, num_trials=4, seed=0)
        trips.append(r.trips[:, robot].mean())
    assert trips[1] > trips[0] * 1.15


@pytest.mark.parametrize("once", [False, True])
def test_one_decision_per_contact_asks_only_when_a_contact_starts(once):
    params = TunnelParams(fixed_length=6.0, trial_duration=3600.0, one_decision_per_contact=once)
    B, N = 8, params.n_robots
    state = core.init_state(params, B, seed=5)
    go = np.zeros((B, N), np.int64)          # always continue: the contacts last
    at_onset = elsewhere = 0
    for _ in range(3000):
        before = state.contact.copy()
        core.tick(params, state, go)
        asked = state.decision == core.Decision.CONTACT
        at_onset += int((asked & ~before).sum())
        elsewhere += int((asked & before).sum())
    assert at_onset > 50
    if once:
        assert elsewhere == 0
    else:                                    # failed attempts and blocked robots are asked again
        assert elsewhere > 50


def test_robots_queued_behind_a_digger_spoil_its_grabs():
    """A grab succeeds with grab_success x (1 - face_push)^(n - 1) for a digger in a cluster of n:
    counted over the grabs of Active robots on a fixed tunnel of 8 BL, where robots queue at the face."""
    params = TunnelParams(fixed_length=8.0, trial_duration=7200.0, grab_success=0.8, face_push=0.5)
    expected = {1: 0.8, 2: 0.4, 3: 0.2}
    assert core.model_arrays(params)[5].tolist() == [0.8, 0.8, 0.4, 0.2]
    assert core.model_arrays(params.replace(face_push=0.0))[5].tolist() == [0.8] * 4
    B, N = 16, params.n_robots
    state = core.init_state(params, B, seed=3)
    go = np.zeros((B, N), np.int64)
    grabs = {n: [0, 0] for n in expected}    # cluster size -> [attempts ending, successes]
    for _ in range(6000):
        ending = (state.mode == core.Mode.DIGGING) & (state.timer - params.dt <= 1e-9)
        size = np.maximum(state.cluster, 1)
        core.tick(params, state, go)
        for n in expected:
            sel = ending & (size == n)
            grabs[n][0] += int(sel.sum())
            grabs[n][1] += int((sel & state.carrying).sum())
    for n, p in expected.items():
        tries, wins = grabs[n]
        assert tries > 200, (n, tries)
        assert abs(wins / tries - p) < 4.0 * np.sqrt(p * (1.0 - p) / tries), (n, wins, tries)


def test_face_push_must_leave_a_grab_possible():
    with pytest.raises(ValueError, match="face_push must be in"):
        TunnelParams(face_push=1.0)


def test_one_decision_per_contact_must_be_a_bool():
    with pytest.raises(ValueError, match="one_decision_per_contact must be True or False"):
        TunnelParams(one_decision_per_contact=1)
    assert parse_overrides(["one_decision_per_contact=true"]) == {"one_decision_per_contact": True}
    with pytest.raises(ValueError, match="needs true or false"):
        parse_overrides(["one_decision_per_contact=maybe"])


@pytest.mark.parametrize("third_in_cluster", [False, True])
def test_head_on_attempt_ends_by_the_hazard_of_its_cluster_now(third_in_cluster):
    """A head-on attempt has no drawn duration: each tick it ends with probability
    1 - exp(-dt / (contact_time (n - 1)^jam_exponent)) for the size n of its cluster at that
    moment, so a jam whose third member has left dissolves at the pair's rate at once."""
    p = make_params(n_robots=3, fixed_length=10.0, contact_time=4.0, jam_exponent=2.0, dt=1.0,
                    one_decision_per_contact=False)
    K = 20000
    s = core.init_state(p, K, seed=3)
    s.decision[:] = Decision.NONE
    s.mode[:, 0], s.x[:, 0] = Mode.GOING_IN, 4.0
    s.mode[:, 1], s.x[:, 1] = Mode.GOING_OUT, 5.0
    s.partner[:, 0], s.partner[:, 1] = 1, 0
    s.stall[:, :2] = core.ATTEMPT
    if third_in_cluster:   # a third robot touching the pair from behind, waiting
        s.mode[:, 2], s.x[:, 2] = Mode.GOING_IN, 3.0
    else:                  # the third robot is resting outside
        s.mode[:, 2], s.timer[:, 2] = Mode.RESTING, 1000.0
    n = 3 if third_in_cluster else 2
    s.cluster[:, :n] = n
    s.contact[:, :n] = True
    core.tick(p, s, np.zeros((K, 3), np.int64))
    ended = s.stall[:, 0] == 0.0
    expected = exact.one_minus_exp(p.dt / (p.contact_time * (n - 1) ** p.jam_exponent))   # 1 - exp(-x)
    assert core.model_arrays(p)[3][n] == expected
    half = 4.0 * math.sqrt(expected * (1 - expected) / K)
    assert abs(ended.mean() - expected) < half, (ended.mean(), expected)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 threads")
def test_on_threads_hands_out_each_tunnel_once() -> None:
    """One slice per thread, covering every tunnel once, on worker threads; a small batch is one
    call on the calling thread; an error in a slice reaches the caller."""
    seen: list[tuple[int, int, str]] = []

    def record(tag, lo, hi):
        seen.append((lo, hi, threading.current_thread().name))

    with core.threads(2):
        core.on_threads(record, 101, "x")
        slices = sorted(seen)
        assert [(lo, hi) for lo, hi, _ in slices] == [(0, 50), (50, 101)]
        assert all(name.startswith("tunnel-marl") for _, _, name in slices)
        seen.clear()
        core.on_threads(record, core.PARALLEL_MIN - 1, "x")
        assert seen == [(0, core.PARALLEL_MIN - 1, threading.current_thread().name)]

    def fail(lo, hi):
        raise RuntimeError(f"slice {lo}:{hi}")

    with core.threads(2), pytest.raises(RuntimeError, match="slice 0:32"):
        core.on_threads(fail, 64)
