"""The random stream per trial: the generator, and trial k the same whatever runs beside it."""

from __future__ import annotations

import math
from dataclasses import fields

import numba
import numpy as np
import pytest
from numba import njit

from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.model import core, stream
from tunnel_marl.model.params import make_params
from tunnel_marl.policies import make_policy

SHORT = make_params(trial_duration=900.0)
PER_TRIAL = ("mass_g", "tunnel_length_bl", "trips", "rests", "give_ups", "drops", "contact_decisions",
             "time_outside", "time_contact", "jam_count", "jam_time", "mass", "length", "trips_per_hour")


def test_compiled_generator_equals_the_plain_python_one() -> None:
    rng = np.random.default_rng(0)
    seeds = [0, 1, 2**64 - 1, *rng.integers(0, 2**63, 5).tolist()]
    trials = np.array([0, 1, 5, 999, 2**40])
    for seed in seeds:
        keys = stream.keys_for(seed, trials)
        assert keys.dtype == np.uint64
        assert [int(k) for k in keys] == [stream.stream_key_py(seed, int(t)) for t in trials]
    keys = rng.integers(0, 2**63, 200).astype(np.uint64) * np.uint64(2) + np.uint64(1)
    counters = rng.integers(0, stream.MAX_COUNTER, 200)
    robots = rng.integers(0, stream.ROBOT_CAPACITY, 200)
    for use in (0, 3, stream.POLICY_USE):
        got = stream.uniforms(keys, counters, robots, use)
        want = [stream.uniform_py(int(k), int(c), int(r), use) for k, c, r in zip(keys, counters, robots,
                                                                                   strict=True)]
        assert got.tolist() == want


def test_numbers_are_uniform_and_distinct_across_counters_robots_uses() -> None:
    key = stream.keys_for(3, [0])[0]
    n = 20_000
    u = stream.uniforms(np.full(n, key), np.arange(n), np.zeros(n, np.int64), 0)
    assert u.min() >= 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.01 and abs(u.var() - 1 / 12) < 0.003
    counts = np.histogram(u, bins=20, range=(0.0, 1.0))[0]
    assert counts.min() > 0.8 * n / 20 and counts.max() < 1.2 * n / 20
    # neighbouring counters, robots, uses and trials give unrelated numbers
    base = stream.uniform_py(int(key), 10, 1, 2)
    others = [stream.uniform_py(int(key), 11, 1, 2), stream.uniform_py(int(key), 10, 2, 2),
              stream.uniform_py(int(key), 10, 1, 3), stream.uniform_py(stream.stream_key_py(3, 1), 10, 1, 2)]
    assert len({base, *others}) == 5
    lag = np.corrcoef(u[:-1], u[1:])[0, 1]
    assert abs(lag) < 0.03


def test_numba_sqrt_equals_numpys_and_maths() -> None:
    """The compiled rule's np.sqrt (Eq. 1) and the Python Adaptive's vectorised np.sqrt are the same
    function on every machine: IEEE 754 rounds sqrt correctly, in SIMD code as in scalar code (unlike
    numpy's exp, expm1, log1p or power, which the model therefore never uses: tests/test_reference.py)."""
    @njit
    def compiled(x):
        out = np.empty(x.size)
        for k in range(x.size):
            out[k] = np.sqrt(x[k])
        return out

    x = np.random.default_rng(1).random(100_000)
    scalar = np.array([math.sqrt(v) for v in x])
    assert np.array_equal(compiled(x), scalar) and np.array_equal(np.sqrt(x), scalar)


@pytest.mark.parametrize("bad", [-1, 2**64, 1.5, "3", True, None])
def test_seeds_are_checked(bad) -> None:
    with pytest.raises(ValueError, match=r"seed must be a non-negative integer <= 2\*\*64 - 1"):
        core.init_state(SHORT, 2, seed=bad)


@pytest.mark.parametrize("name", ["adaptive", "reversal"])
def test_trial_alone_equals_the_trial_in_a_batch_of_1000(name: str) -> None:
    params = SHORT.replace(trial_duration=300.0)
    big = evaluate(name, params, num_trials=1000, seed=11)
    alone = evaluate(name, params, num_trials=6, seed=11, batch_size=1)   # trial 5 in a chunk of its own
    for f in PER_TRIAL:
        assert np.array_equal(getattr(big, f)[5], getattr(alone, f)[5]), f
    assert big.trips[5].sum() > 0
    assert not np.array_equal(big.mass[5], big.mass[6]) or not np.array_equal(big.trips[5], big.trips[6])


def test_trials_differ() -> None:
    r = evaluate("reversal", SHORT, num_trials=20, seed=2)
    assert len(set(r.mass_g.tolist())) >= 15
    other = evaluate("reversal", SHORT, num_trials=20, seed=3)
    assert not np.array_equal(r.mass_g, other.mass_g)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 threads")
def test_one_and_two_threads_give_identical_runs() -> None:
    one = evaluate("adaptive", SHORT, num_trials=64, seed=4, threads=1, log_decisions=True)
    two = evaluate("adaptive", SHORT, num_trials=64, seed=4, threads=2, log_decisions=True)
    for f in PER_TRIAL:
        assert np.array_equal(getattr(one, f), getattr(two, f)), f
    for name in one.decisions:
        assert np.array_equal(one.decisions[name], two.decisions[name]), name
    # the event-driven stepping of the core too (numba.set_num_threads)
    states = []
    for n in (1, 2):
        before = numba.get_num_threads()
        numba.set_num_threads(n)
        try:
            s = core.init_state(SHORT, 64, seed=9)
            policy = make_policy("random")
            q = policy.initial_state(64, 3, seed=9)
            while not core.truncated(SHORT, s).all():
                obs, mask = core.observe(SHORT, s)
                actions, q = policy.act(obs, mask, q)
                core.step_until_decision(SHORT, s, actions)
            states.append(s)
        finally:
            numba.set_num_threads(before)
    for f in fields(core.TunnelState):
        assert np.array_equal(getattr(states[0], f.name), getattr(states[1], f.name)), f.name


@pytest.mark.parametrize("bad", [0, -1, 10**6, 1.0, True])
def test_threads_are_checked(bad) -> None:
    with pytest.raises(ValueError, match="threads must be an integer in"):
        evaluate("active", SHORT, num_trials=1, seed=0, threads=bad)
