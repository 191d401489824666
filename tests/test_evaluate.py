"""The evaluation loop on the real core: short trials of every controller."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from tunnel_marl.evaluation import evaluate as evaluate_module
from tunnel_marl.evaluation import trials as trials_module
from tunnel_marl.evaluation.evaluate import ON_TRIP_MODES, EvalResult, evaluate, unsuccessful_trips
from tunnel_marl.evaluation.metrics import gini
from tunnel_marl.model import core
from tunnel_marl.model.params import make_params
from tunnel_marl.model.spaces import Mode
from tunnel_marl.policies import POLICY_NAMES, Adaptive, Reversal, compiled, make_policy

PARAMS = make_params(trial_duration=1800.0)
K = 4
SEED = 5


@pytest.fixture(scope="module")
def results() -> dict[str, EvalResult]:
    return {name: evaluate(make_policy(name), PARAMS, num_trials=K, seed=SEED, record_every=60.0)
            for name in POLICY_NAMES}


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_shapes(results, name):
    r = results[name]
    N, T, H = PARAMS.n_robots, 31, 1
    assert r.policy_name == name and r.num_trials == K
    np.testing.assert_allclose(r.times, np.arange(T) * 60.0)
    assert r.mass.shape == r.length.shape == (K, T)
    for f in ("trips", "successful_trips", "unsuccessful_trips", "rests", "give_ups",
              "contact_decisions", "fraction_outside", "fraction_contact", "deposited"):
        assert getattr(r, f).shape == (K, N), f
    assert r.mass_g.shape == r.tunnel_length_bl.shape == r.gini_trips.shape == (K,)
    assert r.trips_per_hour.shape == (K, H, N) and r.gini_trips_per_hour.shape == (K, H)
    assert r.jam_count.shape == r.jam_time.shape == (K, N + 1)
    if name == "adaptive":
        assert set(r.traces) == {"length_estimate", "p_reverse", "p_enter"}
        assert all(v.shape == (K, T, N) for v in r.traces.values())
    else:
        assert r.traces is None


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_records_are_consistent(results, name):
    r = results[name]
    for f in ("fraction_outside", "fraction_in_tunnel", "fraction_contact"):
        v = getattr(r, f)
        assert np.all((v >= 0) & (v <= 1)), f
    np.testing.assert_allclose(r.fraction_outside + r.fraction_in_tunnel, 1.0)
    # every robot is somewhere at every tick
    np.testing.assert_allclose(r.time_outside + r.time_in_tunnel, r.times[-1])
    assert np.all(r.time_contact <= r.time_in_tunnel + 1e-9)
    np.testing.assert_allclose(r.deposited.sum(axis=1), r.mass_g)
    np.testing.assert_allclose(r.mass[:, -1], r.mass_g)
    assert np.all(np.diff(r.mass, axis=1) >= 0)
    np.testing.assert_allclose(r.length, 1.0 + np.floor(r.mass / PARAMS.grams_per_bl + 1e-9))
    assert np.all(r.unsuccessful_trips >= 0)
    assert np.all(r.successful_trips + r.unsuccessful_trips <= r.trips)
    assert np.all(r.trips - r.successful_trips - r.unsuccessful_trips <= 1)  # at most the current trip
    assert np.all(r.give_ups <= r.contact_decisions)
    # a trip ends empty after a give-up or a load lost in a collision (one may still be under way)
    assert np.all(r.unsuccessful_trips <= r.give_ups + r.drops)
    assert np.all(r.give_ups + r.drops <= r.unsuccessful_trips + 1)
    np.testing.assert_array_equal(r.trips_per_hour.sum(axis=1), r.trips)
    np.testing.assert_allclose(r.gini_trips, gini(r.trips))
    assert np.all(r.successful_trips.sum(axis=1) > 0)  # the controllers do the task
    assert np.all(r.mass_g > 0)


def test_protocol_signatures(results):
    active, reversal, lorenz = results["active"], results["reversal"], results["lorenz"]
    assert active.give_ups.sum() == 0 and active.rests.sum() == 0
    assert reversal.rests.sum() == 0 and reversal.give_ups.sum() > 0
    # the core counts the give-ups the policy chose: P_r = 0.8 of the contact decisions
    n, g = reversal.contact_decisions.sum(), reversal.give_ups.sum()
    assert abs(g - 0.8 * n) <= 4 * math.sqrt(n * 0.8 * 0.2)
    assert lorenz.give_ups.sum() == 0
    assert lorenz.rests[:, 0].sum() == 0 and lorenz.rests[:, 2].sum() > lorenz.rests[:, 1].sum()
    assert lorenz.trips[:, 0].sum() > lorenz.trips[:, 2].sum()


def test_adaptive_traces_follow_eq1_and_stay_probabilities(results):
    r = results["adaptive"]
    policy = Adaptive()
    L, pr, pe = (r.traces[k] for k in ("length_estimate", "p_reverse", "p_enter"))
    np.testing.assert_allclose(pr, 0.6 * np.sqrt(1.0 / np.maximum(L, 1.0)))  # Eq. 1
    assert np.all((pe >= policy.pe_floor - 1e-12) & (pe <= 1.0))
    np.testing.assert_allclose(L[:, 0], 1.0)
    np.testing.assert_allclose(pe[:, 0], 1.0)
    assert np.any(L[:, -1] > 1.2)  # the robots measured a grown tunnel


def test_same_seed_identical_other_seed_differs():
    a = evaluate(make_policy("adaptive"), PARAMS, num_trials=3, seed=11, duration=900.0)
    b = evaluate(make_policy("adaptive"), PARAMS, num_trials=3, seed=11, duration=900.0)
    c = evaluate(make_policy("adaptive"), PARAMS, num_trials=3, seed=12, duration=900.0)
    for f in ("mass", "trips", "give_ups", "time_contact", "jam_time"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    for k in a.traces:
        np.testing.assert_array_equal(a.traces[k], b.traces[k])
    assert not np.array_equal(a.mass, c.mass)


def test_batch_size_chunks_are_deterministic_and_complete():
    full = evaluate("reversal", PARAMS, num_trials=5, seed=3, duration=600.0)
    same = evaluate("reversal", PARAMS, num_trials=5, seed=3, duration=600.0, batch_size=5)
    chunked = evaluate("reversal", PARAMS, num_trials=5, seed=3, duration=600.0, batch_size=2)
    again = evaluate("reversal", PARAMS, num_trials=5, seed=3, duration=600.0, batch_size=2)
    np.testing.assert_array_equal(full.mass, same.mass)
    np.testing.assert_array_equal(chunked.trips, again.trips)
    assert chunked.mass.shape == (5, full.times.size) and chunked.batch_size == 2
    # trial k is keyed by (seed, k): regrouping the trials changes no number
    for f in ("mass", "trips", "give_ups", "time_contact", "jam_time", "trips_per_hour"):
        np.testing.assert_array_equal(getattr(chunked, f), getattr(full, f))
    # trials within a chunk and across chunks are different tunnels
    assert len({tuple(row) for row in chunked.trips.tolist()}) > 1


def test_per_hour_windows_and_irregular_recording():
    r = evaluate("active", make_params(trial_duration=5400.0), num_trials=2, seed=0, record_every=700.0)
    np.testing.assert_allclose(r.hour_edges, [0.0, 3600.0, 5400.0])
    assert r.trips_per_hour.shape == (2, 2, 3)
    np.testing.assert_allclose(r.times, [0, 700, 1400, 2100, 2800, 3500, 4200, 4900, 5400])
    np.testing.assert_array_equal(r.trips_per_hour.sum(axis=1), r.trips)
    assert np.all(r.trips_per_hour[:, 1] > 0)


def test_unsuccessful_trips_counts_only_ended_trips():
    state = core.init_state(PARAMS, 1)
    state.trips[:] = [[3, 2, 1]]
    state.successes[:] = [[1, 1, 0]]  # successes count when the dump ends
    state.mode[:] = [[Mode.GOING_IN, Mode.EXIT_HOME, Mode.DUMPING]]
    np.testing.assert_array_equal(unsuccessful_trips(state), [[1, 1, 0]])
    assert Mode.ENTERING not in ON_TRIP_MODES and Mode.DUMPING in ON_TRIP_MODES


def test_json_views(results):
    for r in results.values():
        s = r.summary()
        text = json.dumps(s, allow_nan=False)
        assert s["mass_g"]["mean"] == pytest.approx(float(r.mass_g.mean()))
        assert s["policy"] == r.policy_name and json.loads(text)["num_trials"] == K
        recs = r.trial_records()
        json.dumps(recs, allow_nan=False)
        assert len(recs) == K
        for k, rec in enumerate(recs):
            assert rec["mass_g"] == pytest.approx(float(r.mass_g[k]))
            assert rec["trips"] == r.trips[k].tolist()
            assert rec["give_ups"] == int(r.give_ups[k].sum()) and isinstance(rec["give_ups"], int)
            assert len(rec["fraction_outside"]) == len(rec["fraction_contact"]) == PARAMS.n_robots


def test_single_trial_summary_has_no_nan():
    r = evaluate(Reversal(), PARAMS, num_trials=1, seed=0, duration=300.0)
    s = r.summary()
    assert s["mass_g"]["ci95"] is None
    json.dumps(s, allow_nan=False)


@pytest.mark.parametrize("kwargs, word", [
    ({"duration": 0.0}, "duration"),
    ({"duration": 1800.5}, "duration"),
    ({"record_every": 0.0}, "record_every"),
    ({"num_trials": 0}, "num_trials"),
    ({"batch_size": 0}, "batch_size"),
    ({"seed": -1}, "seed"),
])
def test_bad_arguments(kwargs, word):
    args = {"num_trials": 2, "seed": 0, **kwargs}
    with pytest.raises(ValueError, match=word):
        evaluate("active", PARAMS, **args)


BAD_TYPES = [
    ("params", None), ("params", {"n_robots": 3}), ("num_trials", 2.0), ("num_trials", "2"),
    ("seed", 1.5), ("duration", "600"), ("duration", float("nan")), ("record_every", "60"),
    ("record_every", None), ("batch_size", 2.5), ("batch_size", True), ("threads", "1"),
    ("threads", 1.0), ("backend", 5), ("backend", ["ray"]), ("progress", "yes"), ("progress", None),
    ("log_decisions", 1), ("log_decisions", "no"), ("compiled", None), ("compiled", 0), ("recorder", 5),
    ("recorder", "print"),
]


@pytest.mark.parametrize("name, value", BAD_TYPES, ids=[f"{n}={v!r}" for n, v in BAD_TYPES])
def test_a_wrong_argument_is_a_one_line_value_error_naming_it_before_any_work(name, value, monkeypatch):
    def no_work(*args, **kwargs):
        raise AssertionError("a chunk ran before the arguments were checked")

    monkeypatch.setattr(evaluate_module, "run_chunk", no_work)
    args = {"policy": "adaptive", "params": PARAMS, "num_trials": 2, "seed": 0, name: value}
    with pytest.raises(ValueError, match=rf"^{name} must ") as exc:
        evaluate(**args)
    assert "\n" not in str(exc.value)


def test_progress_bar_runs(capsys):
    r = evaluate("random", PARAMS, num_trials=2, seed=0, duration=450.0, progress=True)
    assert r.times[-1] == 450.0
    assert "evaluate random" in capsys.readouterr().err


def test_every_scripted_controller_excavates_and_only_active_never_gives_up(results):
    """What the deleted baselines/evaluate_scripted.py smoke run checked of the library: every
    controller runs and digs; Active never gives up on contact, Reversal does."""
    assert all(results[name].mass_g.mean() > 0 for name in POLICY_NAMES)
    assert results["active"].give_ups.sum() == 0 and results["reversal"].give_ups.sum() > 0


EVAL_FIELDS = ("times", "mass", "length", "mass_g", "tunnel_length_bl", "trips", "successful_trips",
               "unsuccessful_trips", "rests", "give_ups", "drops", "contact_decisions", "time_outside",
               "time_in_tunnel", "time_contact", "gini_trips", "trips_per_hour", "jam_count", "jam_time",
               "deposited")


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_compiled_controllers_equal_their_python_act(name):
    """Whole trials in compiled code give the numbers of the Python act() loop, with any batching."""
    kwargs = {"lorenz": {"p_reverse": 0.3}}.get(name, {})
    policy = make_policy(name, **kwargs)
    fast = evaluate(policy, PARAMS, num_trials=5, seed=21, record_every=120.0, log_decisions=True)
    slow = evaluate(policy, PARAMS, num_trials=5, seed=21, record_every=120.0, log_decisions=True,
                    compiled=False, batch_size=2)
    for f in EVAL_FIELDS:
        np.testing.assert_array_equal(getattr(fast, f), getattr(slow, f), err_msg=f)
    assert (fast.traces is None) == (slow.traces is None) == (name != "adaptive")
    for k in fast.traces or {}:
        np.testing.assert_array_equal(fast.traces[k], slow.traces[k], err_msg=k)
    assert fast.decisions.keys() == slow.decisions.keys()
    for k in fast.decisions:
        np.testing.assert_array_equal(fast.decisions[k], slow.decisions[k], err_msg=k)
        assert fast.decisions[k].dtype == slow.decisions[k].dtype
    assert fast.decisions["kind"].size > 50 and fast.trips.sum() > 0


@pytest.mark.parametrize("protocol", ["adaptive", "reversal"])
def test_recorder_sees_every_tick_and_changes_no_result(protocol):
    """``recorder`` is called after every tick of every chunk; the results are the same bit for bit."""
    params = make_params(trial_duration=600.0)
    calls: list[tuple[int, tuple[int, ...]]] = []

    def record(state, trials):
        assert np.all(state.tick == state.tick[0])
        calls.append((int(state.tick[0]), tuple(int(k) for k in trials)))

    plain = evaluate(protocol, params, 3, seed=2, batch_size=2)
    recorded = evaluate(protocol, params, 3, seed=2, batch_size=2, recorder=record)
    ticks = params.max_ticks
    assert calls == [(t, (0, 1)) for t in range(1, ticks + 1)] + [(t, (2,)) for t in range(1, ticks + 1)]
    assert_same_result(plain, recorded)


def assert_same_result(a: EvalResult, b: EvalResult) -> None:
    """Every field of two results equal, bit for bit (arrays with their dtypes; the traces and the
    decision log array by array)."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        elif isinstance(x, dict):
            assert x.keys() == y.keys(), f.name
            for k in x:
                assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), f"{f.name}[{k}]"
        else:
            assert x == y, f.name


@pytest.mark.parametrize("protocol", ["adaptive", "reversal"])
@pytest.mark.parametrize("ticks", [1, 7, 100])
def test_compiled_trials_in_slices_of_ticks_equal_one_call(protocol, ticks, monkeypatch):
    """The compiled loop run a slice of ticks at a time (resuming the same state) gives the result of one
    call bit for bit: record and hour ticks on and off the slices' edges, the traces, the decision log."""
    params = make_params(trial_duration=5400.0)
    calls = count_calls(monkeypatch)
    monkeypatch.setattr(trials_module, "SLICE_TICKS", params.max_ticks)
    kw = {"record_every": 700.0, "log_decisions": True, "batch_size": 2}
    whole = evaluate(protocol, params, 3, seed=4, **kw)
    assert calls == [params.max_ticks] * 4            # 2 chunks x 2 passes (count, then write the log)
    calls.clear()
    monkeypatch.setattr(trials_module, "SLICE_TICKS", ticks)
    sliced = evaluate(protocol, params, 3, seed=4, **kw)
    assert len(calls) == 4 * math.ceil(params.max_ticks / ticks) and sum(calls) == 4 * params.max_ticks
    assert_same_result(whole, sliced)
    assert sliced.decisions["kind"].size > 50 and (sliced.traces is not None) == (protocol == "adaptive")


def count_calls(monkeypatch) -> list[int]:
    """The ticks of each slice of ticks run by the compiled whole-trial loop from now on (one
    entry per slice, however many threads share its tunnels)."""
    calls: list[int] = []
    real = compiled.run_trials

    def counted(*args):
        if args[-2] == 0:   # the thread with the first tunnels (lo = 0)
            calls.append(args[4])   # n_ticks
        return real(*args)

    monkeypatch.setattr(compiled, "run_trials", counted)
    return calls


def test_default_slicing_equals_one_call_on_a_long_run(monkeypatch):
    """The slices sized by their speed (the default) change no number either."""
    params = make_params(trial_duration=20 * 3600.0)
    calls = count_calls(monkeypatch)
    sliced = evaluate("adaptive", params, 40, seed=1, record_every=600.0, log_decisions=True)
    assert len(calls) > 2 * 2 and sum(calls) == 2 * params.max_ticks   # both passes in several slices
    monkeypatch.setattr(trials_module, "SLICE_TICKS", params.max_ticks)
    whole = evaluate("adaptive", params, 40, seed=1, record_every=600.0, log_decisions=True)
    assert_same_result(whole, sliced)


def test_ctrl_c_stops_a_long_compiled_evaluation_at_once_and_the_bar_moves(tmp_path):
    """SIGINT once the bar shows part of the work done: the CLI stops (130) long before the run's end."""
    argv = [sys.executable, "-m", "tunnel_marl.cli", "simulate", "--trials", "1000", "--hours", "20",
            "--record-every", "3600", "--out", str(tmp_path / "o")]
    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}   # about 10 s of work on one thread
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, env=env)
    seen = bytearray()
    moved, ended = threading.Event(), threading.Event()

    def read() -> None:
        while chunk := proc.stderr.read1(4096):
            seen.extend(chunk)
            if any(0 < int(p) < 100 for p in re.findall(rb"(\d+)%\|", bytes(seen))):
                moved.set()
        ended.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        for _ in range(6000):   # 300 s, generous: the start of Python and numba, a busy machine
            if moved.is_set() or ended.wait(0.05):
                break
        assert moved.is_set(), f"the bar never showed part of the work done: {bytes(seen)[-1500:]!r}"
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)   # generous: the slice under way ends within about a second
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10)
    assert code == 130, bytes(seen)[-1500:]
    assert b"tunnel-marl: interrupted" in bytes(seen)
    assert not (tmp_path / "o").exists()
