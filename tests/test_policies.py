"""The scripted controllers on synthetic observation arrays (no simulator involved)."""

from __future__ import annotations

import ast
import inspect
import math
from pathlib import Path

import numpy as np
import pytest

from tunnel_marl.model.spaces import OBS, OBS_DIM, Action, Mode
from tunnel_marl.policies import (
    POLICY_NAMES,
    Active,
    Adaptive,
    Lorenz,
    Policy,
    RandomPolicy,
    Reversal,
    adaptive,
    base,
    fixed,
    make_policy,
    registry,
)

B, N = 2, 3  # odd sizes so axis mix-ups fail

ONE_HOT = {"mode": None, "decision": None, "last_outcome": None}
OUTCOME_INDEX = {"success": 0, "unsuccessful": 1, "rest": 2}


def make_obs(b: int = B, n: int = N, **fields) -> np.ndarray:
    """Observations (b, n, OBS_DIM) with named fields set; values broadcast over (b, n).

    One-hot fields take an index array (or -1 for none): ``decision`` 0 = entry,
    1 = contact; ``last_outcome`` 0 = success, 1 = unsuccessful, 2 = rest; ``mode`` a Mode.
    """
    obs = np.zeros((b, n, OBS_DIM), np.float32)
    for name, value in fields.items():
        sl = OBS[name]
        if name in ONE_HOT:
            idx = np.broadcast_to(np.asarray(value), (b, n))
            for k in range(sl.stop - sl.start):
                obs[..., sl.start + k] = idx == k
        else:
            obs[..., sl.start] = np.broadcast_to(np.asarray(value, np.float32), (b, n))
    return obs


def mask_for(obs: np.ndarray) -> np.ndarray:
    m = np.ones(obs.shape[:2] + (2,), np.int8)
    m[..., 1] = obs[..., OBS["decision"]].any(axis=-1)
    return m


def act(policy, obs, state):
    return policy.act(obs, mask_for(obs), state)


ENTRY, CONTACT, NONE = 0, 1, -1


# ---------------------------------------------------------------------------
# interface
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", POLICY_NAMES)
def test_every_policy_follows_the_interface(name):
    policy = make_policy(name)
    assert isinstance(policy, Policy)
    assert policy.name == name
    state = policy.initial_state(B, N, seed=0)
    obs = make_obs(decision=np.array([[ENTRY, CONTACT, NONE], [NONE, ENTRY, CONTACT]]),
                   mode=Mode.HOME)
    actions, state = act(policy, obs, state)
    assert actions.shape == (B, N) and actions.dtype == np.int64
    assert set(np.unique(actions)) <= {Action.GO, Action.YIELD}
    assert list(inspect.signature(policy.act).parameters) == ["obs", "action_mask", "state"]


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_go_wherever_no_decision_is_pending(name):
    # Settings that would yield at every decision: any YIELD here is a misread decision field.
    kwargs = {"random": {"p_enter": 0.0, "p_reverse": 1.0}, "reversal": {"p_reverse": 1.0},
              "lorenz": {"probs": [0.0, 0.0, 0.0], "p_reverse": 1.0},
              "adaptive": {"alpha": 1.0}}.get(name, {})
    policy = make_policy(name, **kwargs)
    state = policy.initial_state(B, N, seed=1)
    rng = np.random.default_rng(0)
    for mode in Mode:
        obs = rng.random((B, N, OBS_DIM)).astype(np.float32)
        obs[..., OBS["decision"]] = 0.0
        obs[..., OBS["mode"]] = 0.0
        obs[..., OBS["mode"].start + int(mode)] = 1.0
        actions, state = act(policy, obs, state)
        np.testing.assert_array_equal(actions, Action.GO)


def _imports(module) -> dict[str, set[str]]:
    """module -> names imported from it, read from the source of ``module``."""
    tree = ast.parse(Path(module.__file__).read_text())
    out: dict[str, set[str]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            out.setdefault("." * node.level + (node.module or ""), set()).update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            out.update({a.name: set() for a in node.names})
    return out


@pytest.mark.parametrize("module", [base, fixed, adaptive, registry], ids=lambda m: m.__name__.split(".")[-1])
def test_controllers_read_what_the_robot_observes_only(module):
    """The Python forms read observations only; a compiled rule reads only the state fields the
    observation is written from (kernel.OBSERVED_FIELDS), never the privileged rest of the state."""
    from tunnel_marl.model import kernel

    imported = _imports(module)
    assert not any("core" in m or "reference" in m or "env" in m for m in imported), imported
    tree = ast.parse(Path(module.__file__).read_text())
    assert "TunnelState" not in {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
    fields_used = {name for name in imported.get("..model.kernel", set()) if name.startswith("F_")}
    allowed = {name for name in dir(kernel) if name.startswith("F_") and getattr(kernel, name)
               in kernel.OBSERVED_FIELDS}
    assert fields_used <= allowed, fields_used - allowed
    assert module is not adaptive or fields_used   # the check sees the compiled rule's reads


def test_shape_mismatch_is_rejected():
    policy = Reversal()
    state = policy.initial_state(B, N, seed=0)
    with pytest.raises(ValueError, match="n_robots"):
        act(policy, make_obs(B, N + 1), state)
    with pytest.raises(ValueError, match="OBS_DIM|shape"):
        policy.act(np.zeros((B, N, OBS_DIM - 1), np.float32), np.ones((B, N, 2), np.int8), state)


# ---------------------------------------------------------------------------
# fixed controllers
# ---------------------------------------------------------------------------
def test_active_never_yields():
    policy = Active()
    state = policy.initial_state(500, N, seed=2)
    for decision in (ENTRY, CONTACT):
        for _ in range(20):
            actions, state = act(policy, make_obs(500, N, decision=decision), state)
            np.testing.assert_array_equal(actions, Action.GO)


def _binomial_ok(count: int, trials: int, p: float, sigmas: float = 4.0) -> bool:
    sd = math.sqrt(trials * p * (1 - p))
    return abs(count - trials * p) <= sigmas * sd + 1e-9


def test_reversal_gives_up_with_p_r_and_always_enters():
    policy = Reversal()
    assert policy.p_reverse == 0.8
    b = 4000
    state = policy.initial_state(b, N, seed=3)
    actions, state = act(policy, make_obs(b, N, decision=CONTACT, mode=Mode.GOING_IN), state)
    assert _binomial_ok(int((actions == Action.YIELD).sum()), b * N, 0.8)
    actions, state = act(policy, make_obs(b, N, decision=ENTRY), state)
    np.testing.assert_array_equal(actions, Action.GO)


def test_random_policy_frequencies():
    policy = RandomPolicy(p_enter=0.3, p_reverse=0.6)
    b = 4000
    state = policy.initial_state(b, N, seed=4)
    actions, state = act(policy, make_obs(b, N, decision=ENTRY), state)
    assert _binomial_ok(int((actions == Action.GO).sum()), b * N, 0.3)
    actions, state = act(policy, make_obs(b, N, decision=CONTACT), state)
    assert _binomial_ok(int((actions == Action.YIELD).sum()), b * N, 0.6)


def test_lorenz_default_probs_and_per_robot_entry_frequency():
    np.testing.assert_allclose(Lorenz.default_probs(3), [1.0, 2 / 3, 1 / 3])
    np.testing.assert_allclose(Lorenz.default_probs(1), [1.0])
    policy = Lorenz()
    b = 6000
    state = policy.initial_state(b, N, seed=5)
    actions, state = act(policy, make_obs(b, N, decision=ENTRY), state)
    enter = (actions == Action.GO).sum(axis=0)
    for i, p in enumerate(Lorenz.default_probs(N)):
        assert _binomial_ok(int(enter[i]), b, p), (i, enter[i], p)
    assert enter[0] == b and enter[0] > enter[1] > enter[2]
    actions, state = act(policy, make_obs(b, N, decision=CONTACT), state)
    np.testing.assert_array_equal(actions, Action.GO)  # p_reverse = 0 by default


def test_lorenz_validates_probs():
    with pytest.raises(ValueError, match="3 robots"):
        Lorenz(probs=[1.0, 0.5]).initial_state(B, 3)
    with pytest.raises(ValueError, match="probabilit"):
        Lorenz(probs=[1.0, 1.5, 0.2])
    assert Lorenz(probs=[0.9, 0.1, 0.5]).initial_state(B, 3) is not None


def test_actions_do_not_depend_on_which_robots_decide():
    b = 300
    everyone = make_obs(b, N, decision=CONTACT)
    few_idx = np.full((b, N), NONE)
    few_idx[::3, 1] = CONTACT
    few = make_obs(b, N, decision=few_idx)
    for policy in (Reversal(0.5), RandomPolicy(), Adaptive()):
        a_all, _ = act(policy, everyone, policy.initial_state(b, N, seed=11))
        a_few, _ = act(policy, few, policy.initial_state(b, N, seed=11))
        deciding = few_idx == CONTACT
        np.testing.assert_array_equal(a_all[deciding], a_few[deciding])
        assert (a_few[~deciding] == Action.GO).all()


def test_same_seed_same_actions_other_seed_differs():
    obs = make_obs(200, N, decision=CONTACT)
    for name in ("reversal", "random", "adaptive", "lorenz"):
        policy = make_policy(name, **({"p_reverse": 0.5} if name == "lorenz" else {}))
        a1, _ = act(policy, obs, policy.initial_state(200, N, seed=7))
        a2, _ = act(policy, obs, policy.initial_state(200, N, seed=7))
        a3, _ = act(policy, obs, policy.initial_state(200, N, seed=8))
        np.testing.assert_array_equal(a1, a2)
        assert (a1 != a3).any(), name


# ---------------------------------------------------------------------------
# the adaptive rule: Eqs. 1-4 against hand-computed values
# ---------------------------------------------------------------------------
ETA, XI = 0.3, 0.07  # not the defaults, so the test sees the arguments being used


def home(trips=0, successes=0, rests=0, outcome=NONE, measured=0, l_meas=1.0, b=1, n=1):
    return make_obs(b, n, mode=Mode.HOME, decision=ENTRY, trips=trips, successful_trips=successes,
                    rests=rests, last_outcome=outcome, measured_this_trip=measured,
                    length_measurement=l_meas)


def traced(policy, state):
    t = policy.traces(state)
    return float(t["length_estimate"][0, 0]), float(t["p_reverse"][0, 0]), float(t["p_enter"][0, 0])


def test_adaptive_initial_state():
    policy = Adaptive(eta=ETA, xi=XI)
    state = policy.initial_state(B, N, seed=0)
    t = policy.traces(state)
    assert set(t) == {"length_estimate", "p_reverse", "p_enter"}
    for v in t.values():
        assert v.shape == (B, N)
    np.testing.assert_allclose(t["length_estimate"], 1.0)
    np.testing.assert_allclose(t["p_reverse"], 0.6)   # P_r(1) = alpha
    np.testing.assert_allclose(t["p_enter"], 1.0)     # P_e(1) = 1


def test_adaptive_equations_on_a_synthetic_cycle_sequence():
    policy = Adaptive(eta=ETA, xi=XI)
    s = policy.initial_state(1, 1, seed=0)
    _, s = act(policy, home(), s)                       # first decision: nothing completed
    assert traced(policy, s) == pytest.approx((1.0, 0.6, 1.0))

    # Successful trip with L' = 3: Eq. 3, 4, 2 (+, clipped at 1), 1.
    _, s = act(policy, home(trips=1, successes=1, outcome=OUTCOME_INDEX["success"], measured=1,
                            l_meas=3.0), s)
    L = 1.0 + 0.9 * (3.0 - 1.0)
    dL = L - 1.0
    dpe = (dL / (1.0 + dL)) ** 2
    pr = 0.6 * math.sqrt(1.0 / L)
    assert L == pytest.approx(2.8) and dL == pytest.approx(1.8)
    assert traced(policy, s) == pytest.approx((2.8, pr, 1.0))

    # Same observation again: the cycle is learned exactly once.
    _, s = act(policy, home(trips=1, successes=1, outcome=OUTCOME_INDEX["success"], measured=1,
                            l_meas=3.0), s)
    assert traced(policy, s) == pytest.approx((2.8, pr, 1.0))

    # Unsuccessful trip (gave up, no measurement): P_e -= eta dPe; L and P_r unchanged.
    _, s = act(policy, home(trips=2, successes=1, outcome=OUTCOME_INDEX["unsuccessful"]), s)
    pe = 1.0 - ETA * dpe
    assert traced(policy, s) == pytest.approx((2.8, pr, pe))

    # A rest: P_e += xi.
    _, s = act(policy, home(trips=2, successes=1, rests=1, outcome=OUTCOME_INDEX["rest"]), s)
    pe += XI
    assert traced(policy, s) == pytest.approx((2.8, pr, pe))

    # Successful trip with L' = 6: L = 2.8 + 0.9 (6 - 2.8), P_e += eta dPe (not clipped here).
    _, s = act(policy, home(trips=3, successes=2, rests=1, outcome=OUTCOME_INDEX["success"],
                            measured=1, l_meas=6.0), s)
    L2 = 2.8 + 0.9 * (6.0 - 2.8)
    dpe2 = ((L2 - 1.0) / L2) ** 2
    pe = min(1.0, pe + ETA * dpe2)
    assert traced(policy, s) == pytest.approx((L2, 0.6 * math.sqrt(1.0 / L2), pe))
    assert int(s.updates[0, 0]) == 4


def test_adaptive_unsuccessful_trip_with_measurement_updates_length():
    # A loaded robot that lost its pellets: L' was measured, the trip still counts as unsuccessful.
    policy = Adaptive(eta=ETA, xi=XI)
    s = policy.initial_state(1, 1, seed=0)
    _, s = act(policy, home(trips=1, outcome=OUTCOME_INDEX["unsuccessful"], measured=1, l_meas=4.0), s)
    L = 1.0 + 0.9 * 3.0
    assert traced(policy, s) == pytest.approx((L, 0.6 / math.sqrt(L), 1.0 - ETA * ((L - 1) / L) ** 2))


def test_adaptive_learns_only_at_the_entry_decision():
    policy = Adaptive(eta=ETA, xi=XI)
    s = policy.initial_state(1, 1, seed=0)
    # Counters changed but the robot is in the tunnel with a contact decision: no update yet.
    away = make_obs(1, 1, mode=Mode.GOING_IN, decision=CONTACT, trips=1, successful_trips=1,
                    last_outcome=OUTCOME_INDEX["success"], measured_this_trip=1, length_measurement=5.0)
    _, s = act(policy, away, s)
    assert traced(policy, s) == pytest.approx((1.0, 0.6, 1.0))
    _, s = act(policy, home(trips=1, successes=1, outcome=OUTCOME_INDEX["success"], measured=1,
                            l_meas=5.0), s)
    assert traced(policy, s)[0] == pytest.approx(1.0 + 0.9 * 4.0)


def test_adaptive_p_enter_stays_within_floor_and_one():
    policy = Adaptive(eta=0.5, xi=0.05)
    assert policy.pe_floor == 0.05
    s = policy.initial_state(1, 1, seed=0)
    _, s = act(policy, home(trips=1, successes=1, outcome=0, measured=1, l_meas=20.0), s)
    seen = []
    for k in range(2, 12):  # ten unsuccessful trips in a long tunnel
        _, s = act(policy, home(trips=k, successes=1, outcome=OUTCOME_INDEX["unsuccessful"]), s)
        seen.append(traced(policy, s)[2])
    assert min(seen) == pytest.approx(0.05) and all(0.05 - 1e-12 <= p <= 1.0 for p in seen)
    for r in range(1, 40):  # many rests: P_e climbs by xi and is clipped at 1
        _, s = act(policy, home(trips=11, successes=1, rests=r, outcome=OUTCOME_INDEX["rest"]), s)
        assert 0.05 <= traced(policy, s)[2] <= 1.0
    assert traced(policy, s)[2] == 1.0
    with pytest.raises(ValueError, match="pe_floor"):
        Adaptive(pe_floor=0.0)


@pytest.mark.parametrize("value", [math.inf, math.nan])
def test_a_non_finite_argument_is_called_non_finite(value):
    with pytest.raises(ValueError, match=r"^L0 must be a finite number, got (inf|nan)$"):
        Adaptive(L0=value)


def test_adaptive_noisy_short_measurement_keeps_p_r_at_most_alpha():
    policy = Adaptive(eta=ETA, xi=XI)
    s = policy.initial_state(1, 1, seed=0)
    _, s = act(policy, home(trips=1, successes=1, outcome=0, measured=1, l_meas=0.4), s)
    L, pr, pe = traced(policy, s)
    assert L == pytest.approx(1.0 + 0.9 * (0.4 - 1.0))  # raw estimate kept
    assert pr == pytest.approx(0.6) and pe == 1.0       # dL floored at 0


def test_adaptive_batch_rows_are_independent():
    policy = Adaptive(eta=ETA, xi=XI, pe_init=0.5)
    s = policy.initial_state(B, N, seed=0)
    trips = np.array([[1, 0, 1], [0, 1, 0]])
    rests = np.array([[0, 1, 0], [0, 0, 0]])
    outcome = np.array([[0, 2, 1], [NONE, 0, NONE]])
    decision = np.array([[ENTRY, ENTRY, ENTRY], [ENTRY, CONTACT, ENTRY]])  # [1, 1] not at home
    obs = make_obs(B, N, decision=decision, trips=trips, successful_trips=(outcome == 0) * trips,
                   rests=rests, last_outcome=outcome, measured_this_trip=(outcome == 0),
                   length_measurement=4.0)
    _, s = act(policy, obs, s)
    t = policy.traces(s)
    L = 1.0 + 0.9 * 3.0
    np.testing.assert_allclose(t["length_estimate"], [[L, 1, 1], [1, 1, 1]])
    np.testing.assert_allclose(t["p_reverse"], [[0.6 / math.sqrt(L), 0.6, 0.6], [0.6, 0.6, 0.6]])
    pe_success = 0.5 + ETA * ((L - 1.0) / L) ** 2
    # [0, 2] gave up with no measurement: dL = 0 so dPe = 0; row 1 has no completed cycle at home.
    np.testing.assert_allclose(t["p_enter"], [[pe_success, 0.5 + XI, 0.5], [0.5, 0.5, 0.5]])
    assert s.updates.tolist() == [[1, 1, 1], [0, 0, 0]]


def test_adaptive_samples_entry_with_p_e_and_gives_up_with_p_r():
    b = 6000
    policy = Adaptive(eta=0.5, xi=0.05)
    s = policy.initial_state(b, 1, seed=9)
    _, s = act(policy, home(trips=1, successes=1, outcome=0, measured=1, l_meas=5.0, b=b), s)
    _, s = act(policy, home(trips=2, successes=1, outcome=1, b=b), s)
    L = 1.0 + 0.9 * 4.0
    pe = 1.0 - 0.5 * ((L - 1) / L) ** 2
    np.testing.assert_allclose(s.p_enter, pe)
    actions, s = act(policy, home(trips=2, successes=1, outcome=1, b=b), s)  # no new cycle
    assert _binomial_ok(int((actions == Action.GO).sum()), b, pe)
    contact = make_obs(b, 1, mode=Mode.GOING_IN, decision=CONTACT, trips=3, successful_trips=1)
    actions, s = act(policy, contact, s)
    assert _binomial_ok(int((actions == Action.YIELD).sum()), b, 0.6 / math.sqrt(L))


# ---------------------------------------------------------------------------
# construction and validation
# ---------------------------------------------------------------------------
def test_make_policy_names_and_kwargs():
    assert POLICY_NAMES == ("active", "reversal", "adaptive", "lorenz", "random")
    assert isinstance(make_policy("Adaptive", eta=0.1), Adaptive)
    assert make_policy("reversal", p_reverse=0.3).p_reverse == 0.3
    with pytest.raises(ValueError, match="active, reversal, adaptive, lorenz, random"):
        make_policy("greedy")
    with pytest.raises(ValueError, match="unknown argument.*beta"):
        make_policy("adaptive", beta=1.0)
    with pytest.raises(ValueError, match="unknown argument"):
        make_policy("active", p_reverse=0.5)


@pytest.mark.parametrize("name, kwargs, word", [
    ("reversal", {"p_reverse": 1.2}, "p_reverse"),
    ("random", {"p_enter": -0.1}, "p_enter"),
    ("random", {"p_reverse": "high"}, "p_reverse"),
    ("adaptive", {"alpha": 1.5}, "alpha"),
    ("adaptive", {"gamma": 0.0}, "gamma"),
    ("adaptive", {"gamma": 1.1}, "gamma"),
    ("adaptive", {"eta": -0.1}, "eta"),
    ("adaptive", {"xi": 2.0}, "xi"),
    ("adaptive", {"L0": 0.0}, "L0"),
    ("adaptive", {"pe_init": 1.5}, "pe_init"),
    ("adaptive", {"pe_init": 0.001}, "pe_init"),   # below the floor max(xi, 0.01)
    ("lorenz", {"p_reverse": 1.01}, "p_reverse"),
])
def test_bad_arguments_raise_value_error_naming_the_problem(name, kwargs, word):
    with pytest.raises(ValueError, match=word):
        make_policy(name, **kwargs)
