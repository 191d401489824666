"""The compiled core equals the slow reference implementation, tick for tick, bit for bit."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

import numpy as np
import pytest

from tunnel_marl.model import core
from tunnel_marl.model.params import TunnelParams, make_params
from tunnel_marl.model.reference import ReferenceTunnel
from tunnel_marl.model.stream import stream_key_py


def random_params(rng: np.random.Generator, n_robots: int) -> TunnelParams:
    """Parameters drawn over wide ranges, so that every mechanism fires in a short run."""
    fixed = None if rng.random() < 0.6 else float(rng.uniform(1.0, 8.0))
    dt = float(rng.choice([0.5, 1.0, 2.0])) if rng.random() < 0.5 else 1.0
    speed_in, speed_out = float(rng.uniform(0.05, 0.25)), float(rng.uniform(0.05, 0.25))
    # robots of unequal speeds, the fastest still within 0.5 BL per tick
    spread = min(float(rng.uniform(0.0, 0.4)), 0.5 / (dt * max(speed_in, speed_out)) - 1.0)
    return TunnelParams(
        n_robots=n_robots,
        dt=dt,
        trial_duration=3600.0,
        fixed_length=fixed,
        face_capacity=int(rng.integers(1, 3)),
        grams_per_bl=float(rng.uniform(20.0, 150.0)),
        speed_in=speed_in,
        speed_out=speed_out,
        speed_spread=spread,
        drop_prob=float(rng.uniform(0.0, 0.5)),
        follow_gap=float(rng.uniform(0.0, 0.5)),
        dig_time=float(rng.uniform(2.0, 40.0)),
        grab_success=float(rng.uniform(0.3, 1.0)),
        load_mean=float(rng.uniform(5.0, 40.0)),
        exit_face_time=float(rng.uniform(1.0, 20.0)),
        dump_time=float(rng.uniform(1.0, 20.0)),
        exit_home_time=float(rng.uniform(1.0, 20.0)),
        turn_time=float(rng.uniform(0.5, 10.0)),
        rest_time=float(rng.uniform(5.0, 60.0)),
        contact_time=float(rng.uniform(1.0, 20.0)),
        pass_success=float(rng.uniform(0.2, 1.0)),
        jam_exponent=float(rng.uniform(0.0, 3.0)),
        wall_rate_move=float(rng.uniform(0.0, 0.1)),
        wall_rate_maneuver=float(rng.uniform(0.0, 0.5)),
        odometry_noise=float(rng.uniform(0.0, 0.2)),
        slip_noise=float(rng.uniform(0.0, 0.3)),
        face_push=float(rng.uniform(0.0, 0.8)) if rng.random() < 0.5 else 0.0,
        collision_time=float(rng.uniform(0.5, 15.0)) if rng.random() < 0.5 else 0.0,
    )


def assert_same(state: core.TunnelState, row: int, ref: ReferenceTunnel, when: str) -> None:
    expect = ref.to_state()
    for f in fields(core.TunnelState):
        got = getattr(state, f.name)[row]
        want = getattr(expect, f.name)[0]
        assert np.array_equal(got, want), f"{f.name} differs {when}: core {got} vs reference {want}"


@pytest.mark.parametrize("n_robots", [1, 3, 7, 16])
@pytest.mark.parametrize("case", range(3))
def test_core_matches_reference(n_robots: int, case: int) -> None:
    rng = np.random.default_rng(1000 * n_robots + case)
    run_against_reference(random_params(rng, n_robots), rng)


@pytest.mark.parametrize("n_robots", [3, 7])
def test_core_matches_reference_deciding_once_per_contact(n_robots: int) -> None:
    rng = np.random.default_rng(1000 * n_robots)    # the parameters of case 0 above
    params = random_params(rng, n_robots).replace(one_decision_per_contact=True)
    run_against_reference(params, rng)


def run_against_reference(params: TunnelParams, rng: np.random.Generator) -> core.TunnelState:
    """Tick B tunnels of the core and B reference tunnels of the same streams; compare every tick."""
    n_robots = params.n_robots
    B = 4
    seed = int(rng.integers(0, 2**63))
    state = core.init_state(params, B, seed=seed)
    refs = [ReferenceTunnel(params, key=stream_key_py(seed, b)) for b in range(B)]
    for b in range(B):   # the plain-Python stream keys equal the compiled ones
        assert_same(state, b, refs[b], "at t = 0")
    p_yield = rng.uniform(0.0, 0.9, size=B)   # each tunnel its own policy
    ticks = 1500 if n_robots < 16 else 600
    for k in range(ticks):
        actions = (rng.random((B, n_robots)) < p_yield[:, None]).astype(np.int64)
        core.tick(params, state, actions)
        for b in range(B):
            refs[b].tick(actions[b])
            assert_same(state, b, refs[b], f"at tick {k + 1}, tunnel {b}")
    # the comparison is meaningful only if the mechanisms fired
    assert state.successes.sum() > 0 and state.rests.sum() > 0
    if n_robots >= 2:
        assert state.time_contact.sum() > 0 and state.give_ups.sum() > 0
        assert state.jam_count[:, 2:].sum() > 0, "no jam happened"
    if n_robots >= 7 and state.length.min() >= 3.0:   # a shorter tunnel cannot hold three
        assert state.jam_count[:, 3:].sum() > 0, "no jam of 3+ robots happened"
    return state


def test_reference_from_state_continues_the_core() -> None:
    """A reference tunnel built from a mid-trial core row continues exactly as the core does."""
    rng = np.random.default_rng(7)
    params = random_params(rng, 3)
    state = core.init_state(params, 3, seed=11)
    for _ in range(900):
        core.tick(params, state, np.zeros((3, 3), np.int64))
    refs = [ReferenceTunnel.from_state(params, state, b) for b in range(3)]
    for b in range(3):
        assert_same(state, b, refs[b], "right after from_state")
    for _ in range(600):
        actions = (rng.random((3, 3)) < 0.5).astype(np.int64)
        core.tick(params, state, actions)
        for b in range(3):
            refs[b].tick(actions[b])
    for b in range(3):
        assert_same(state, b, refs[b], "600 ticks after from_state")


# ---------------------------------------------------------------------------
# the transcendental numbers: one function for the kernel and the reference, the same on every CPU
# ---------------------------------------------------------------------------
MODEL_SOURCES = ("core.py", "kernel.py", "reference.py", "params.py", "stream.py", "limits.py")
TRANSCENDENTAL = {"exp", "expm1", "exp2", "log", "log1p", "log2", "log10", "power", "float_power", "pow",
                  "sin", "cos", "tan", "arcsin", "arccos", "arctan", "arctan2", "sinh", "cosh", "tanh",
                  "cbrt", "hypot", "asin", "acos", "atan", "atan2", "erf", "erfc", "gamma", "lgamma"}
"""Functions whose numpy (SIMD, by CPU) and C-library (FMA variants) versions round differently on
different machines; sqrt is not among them (IEEE 754 rounds it correctly everywhere)."""


def _literal(node: Any) -> Any:
    """The value of a literal expression node (``-53``), None for any other node."""
    import ast

    try:
        return ast.literal_eval(node)
    except ValueError:
        return None


def test_the_model_evaluates_no_transcendental_function_but_through_exact() -> None:
    """Read from the source: no np./numpy./math. exp, log, pow, ... and no ``**`` of a non-integer in
    the model's modules (nor the scripted controllers) but in ``tunnel_marl/model/exact.py``."""
    import ast
    from pathlib import Path

    root = Path(core.__file__).parent
    sources = [root / name for name in MODEL_SOURCES] + sorted((root.parent / "policies").glob("*.py"))
    found = []
    for path in sources:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Attribute) and node.attr in TRANSCENDENTAL \
                    and isinstance(node.value, ast.Name) and node.value.id in ("np", "numpy", "math"):
                found.append(f"{path.name}:{node.lineno} {node.value.id}.{node.attr}")
            elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow) \
                    and not isinstance(_literal(node.right), int):   # 2.0 ** -53 is exact
                found.append(f"{path.name}:{node.lineno} ** {ast.unparse(node.right)}")
    assert not found, f"transcendental functions outside tunnel_marl/model/exact.py: {found}"


def test_kernel_and_reference_take_their_transcendental_numbers_from_one_function(monkeypatch) -> None:
    """Replace exact.one_minus_exp and exact.power by other functions: the kernel's arrays and the
    reference change alike, and still agree tick for tick (as they would not if either side computed
    an exp or a pow of its own)."""
    from tunnel_marl.model import exact

    calls = {"one_minus_exp": 0, "power": 0}
    real_ome, real_pow = exact.one_minus_exp, exact.power

    def ome(x: float) -> float:
        calls["one_minus_exp"] += 1
        return real_ome(x) * 0.75

    def pw(base: float, exponent: float) -> float:
        calls["power"] += 1
        return real_pow(base, exponent) * 1.5

    rng = np.random.default_rng(4242)
    params = random_params(rng, 3)
    monkeypatch.setattr(exact, "one_minus_exp", ome)
    monkeypatch.setattr(exact, "power", pw)
    try:
        _, _, _, p_end, p_wall, _ = core.model_arrays(params)
        assert p_end[3] == real_ome(params.dt / (params.contact_time * real_pow(2.0, params.jam_exponent)
                                                 * 1.5)) * 0.75
        assert p_wall[1] == real_ome(params.wall_rate_maneuver * params.dt) * 0.75
        before = dict(calls)
        run_against_reference(params, rng)
        assert calls["one_minus_exp"] > before["one_minus_exp"]   # the reference called it too
    finally:   # the kernel's arrays of these params were built with the replacements
        core._MODEL_CACHE.clear()
        core._build_model_arrays.cache_clear()


def _one_minus_exp_exact(x: float) -> float:
    """1 - exp(-x) to float64, from exact rational arithmetic (a Taylor series with a bound on its
    tail far below half an ulp), correctly rounded by ``float(Fraction)``."""
    from fractions import Fraction

    q = Fraction(x)
    term, total, k = Fraction(1), Fraction(0), 0
    while True:   # 1 - exp(-x) = -sum_{k >= 1} (-x)^k / k!
        k += 1
        term = term * -q / k
        total -= term
        if abs(term) * q < abs(total) * Fraction(1, 10**40):
            return float(total)


def test_exact_values_are_the_correctly_rounded_ones() -> None:
    """The two functions against oracles that use no floating-point library function: exact rational
    arithmetic for 1 - exp(-x), and pow's exact cases (integer powers; x^0.5 is the correctly
    rounded sqrt). numpy's expm1 misses the correctly rounded value for about one x in ten."""
    from fractions import Fraction

    from tunnel_marl.model import exact

    rng = np.random.default_rng(5)
    xs = [*rng.uniform(0.0, 3.0, 300), *(10.0 ** rng.uniform(-12, 0, 100)), 1e-300, 5e-324, 0.5, 1.0, 40.0]
    misses = [x for x in xs if exact.one_minus_exp(float(x)) != _one_minus_exp_exact(float(x))]
    assert not misses, misses[:5]
    assert exact.one_minus_exp(0.0) == 0.0 and exact.one_minus_exp(1e4) == 1.0
    for base in (1.0, 2.0, 3.0, 7.0, 999.0):
        for n in range(11):
            assert exact.power(base, float(n)) == float(Fraction(base) ** n), (base, n)
        assert exact.power(base, 0.5) == math.sqrt(base)
    for bad in ((-1.0, 2.0), (0.0, 1.0), (2.0, float("nan")), (1e300, 2.0)):
        with pytest.raises(ValueError):
            exact.power(*bad)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            exact.one_minus_exp(bad)


CASES = [(1, 0), (2, 1), (3, 2), (3, 3), (5, 4), (8, 5)]
"""(robots, case) of the whole-trial comparisons: each case draws its own parameters."""


def case_params(rng: np.random.Generator, n_robots: int, case: int) -> TunnelParams:
    """:func:`random_params` of a case; the odd cases decide once per contact."""
    params = random_params(rng, n_robots)
    return params.replace(one_decision_per_contact=True) if case % 2 else params


@pytest.mark.parametrize("n_robots, case", CASES)
def test_event_driven_stepping_equals_ticking(n_robots: int, case: int) -> None:
    """Stepping until a decision ends in the state that ticking one tick at a time gives, field for
    field, over whole trials of wide-ranging parameters (the reference test above checks ticking
    against the reference)."""
    rng = np.random.default_rng(500 + case)
    params = case_params(rng, n_robots, case)
    B = 8
    stepped, ticked = core.init_state(params, B, seed=case), core.init_state(params, B, seed=case)
    p_yield = rng.uniform(0.0, 0.9, size=B)
    multi = 0
    while not core.truncated(params, stepped).all():
        actions = (rng.random((B, n_robots)) < p_yield[:, None]).astype(np.int64)
        until = stepped.tick + rng.integers(1, 400, B) if rng.random() < 0.3 else None
        ticks = core.step_until_decision(params, stepped, actions, until=until)
        multi += int((ticks > 1).sum())
        for k in range(int(ticks.max())):
            core.tick(params, ticked, actions if k == 0 else np.zeros_like(actions), active=ticks > k)
        for f in fields(core.TunnelState):
            got, want = getattr(stepped, f.name), getattr(ticked, f.name)
            assert np.array_equal(got, want), f"{f.name} differs between stepping and ticking"
    assert multi > 0 and stepped.successes.sum() > 0


@pytest.mark.parametrize("n_robots, case", CASES)
def test_gliding_whole_trials_equal_ticking(n_robots: int, case: int) -> None:
    """Whole trials in compiled code, which glide over the ticks between events, end in the state of
    the Python loop, which does every tick, field for field, over wide-ranging parameters: the ticks
    the kernel glides over are ticks of the model."""
    from tunnel_marl.evaluation.trials import run_chunk
    from tunnel_marl.policies import Reversal

    rng = np.random.default_rng(700 + case)
    params = case_params(rng, n_robots, case)
    policy = Reversal(float(rng.uniform(0.1, 0.9)))
    n_ticks = int(round(params.trial_duration / params.dt))
    trials = np.arange(6)
    ticks = np.array([n_ticks // 3, n_ticks], np.int64)
    glided, ticked = (run_chunk(policy, params, case, trials, n_ticks, ticks, ticks[:1], compiled=c)
                      for c in (True, False))
    for f in fields(core.TunnelState):
        got, want = getattr(glided["state"], f.name), getattr(ticked["state"], f.name)
        assert np.array_equal(got, want), f"{f.name} differs between gliding and ticking"
    np.testing.assert_array_equal(glided["mass"], ticked["mass"])
    assert glided["state"].successes.sum() > 0 and (n_robots == 1 or glided["state"].give_ups.sum() > 0)


def test_a_collision_costs_each_robot_in_it_a_maneuver() -> None:
    """collision_time: a free robot in the lane whose contact starts stands still for
    collision_time x [0.5, 1.5] s; a digger whose contact starts has its dig lengthened by as much;
    0 leaves every tick as it was (the kernel equals the reference either way, above)."""
    from tunnel_marl.model.spaces import Action, Activity, Mode

    params = make_params(n_robots=3, collision_time=10.0, trial_duration=3600.0)
    ref = ReferenceTunnel(params, key=stream_key_py(5, 0))
    lane = (Mode.GOING_IN, Mode.GOING_OUT)
    stalled = interrupted = 0
    for _ in range(3000):
        before = [(r.contact, r.free, r.mode, r.timer) for r in ref.robots]
        ref.tick([int(Action.GO)] * 3)
        for (contact, free, mode, timer), r in zip(before, ref.robots, strict=True):
            if contact or not r.contact:
                continue   # only the robots whose contact starts in this tick
            if free and mode in lane and r.mode == mode and r.partner < 0:   # (asked or not)
                assert 5.0 <= r.stall <= 15.0
                stalled += 1
            elif mode == Mode.DIGGING and r.mode == Mode.DIGGING:
                assert r.timer >= timer - params.dt + 5.0 - 1e-9   # this tick's count, then the maneuver
                interrupted += 1
    assert stalled > 10 and interrupted > 10
    # and without it, the same start and stream stand still only for turns and head-on attempts
    off = ReferenceTunnel(make_params(n_robots=3, trial_duration=3600.0), key=stream_key_py(5, 0))
    for _ in range(3000):
        off.tick([int(Action.GO)] * 3)
    turning = int(Activity.TURN)
    assert sum(r.activity_time[turning] for r in off.robots) == 0.0   # the Active rule never turns
    assert sum(r.activity_time[turning] for r in ref.robots) >= 5.0 * stalled
