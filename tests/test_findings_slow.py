"""Statistical checks of the calibrated defaults (slow: `make test-slow`)."""

from __future__ import annotations

import pytest

from tunnel_marl import TunnelParams
from tunnel_marl.evaluation import findings as F
from tunnel_marl.evaluation.evaluate import evaluate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def protocols():
    params = TunnelParams()
    names = ("active", "reversal", "adaptive")
    return {name: evaluate(name, params, num_trials=200, seed=123) for name in names}


def test_the_papers_ordering_adaptive_reversal_active(protocols):
    """Finding 1 on trials the calibration and the report never ran (seed 123)."""
    m = F.finding_1(protocols)
    assert m.holds, m.value


def test_the_adaptive_tunnel_reaches_the_papers_length(protocols):
    """Finding 3: about 10 BL in 3 h (2700 g)."""
    m = F.finding_3(protocols)
    assert m.holds, m.value


def test_contact_time_above_15_percent_for_active_and_reversal(protocols):
    """The half of finding 5 the defaults hold (Adaptive stays at about 12%, not 5%: docs/model.md)."""
    for name in ("active", "reversal"):
        c = protocols[name].fraction_contact.mean(axis=1)
        m, h = F.ci(c)
        assert m - h > F.CONTACT_MIN, f"{name} contact {m:.3f} ± {h:.3f}"


def test_alike_early_and_the_workload_gini(protocols):
    """Findings 2 and 6 on unseen trials."""
    for m in (F.finding_2(protocols), F.finding_6(protocols)):
        assert m.holds, m.value


def test_the_best_reversal_probability_falls_with_length():
    """Finding 7 on a sweep no calibration or report ran (seed 123, 200 trials per cell as the
    report's): at least 0.6 at 2 BL, at most 0.4 at 15 BL, no rise with length beyond noise, a
    fall beyond noise, one peak in P_r at every length. On this grid it held on every one of
    seeds 120 to 139 at the defaults of tunnel_marl_v4; at v3's the best P_r rose from 2 to 3 BL
    beyond noise on 8 of them."""
    from tunnel_marl.experiments import fig3a_reversal_sweep as fig3a

    cfg = fig3a.Config(seed=123, trials=200, hours=1.0, lengths=(2.0, 3.0, 5.0, 8.0, 12.0, 15.0),
                       p_grid=(0.0, 0.2, 0.4, 0.6, 0.8, 1.0), progress=False)
    n = F.finding_7(*fig3a.run_sweep(cfg))
    m = n.numbers
    assert m["short_holds"] and m["long_holds"], n.value
    assert not m["rises"], n.value
    assert m["falls_beyond_noise"], n.value
    assert m["single_peaked"], n.value
    assert n.holds, n.value


def test_reversal_beats_active_on_a_growing_tunnel(protocols):
    d, h = F.diff_ci(protocols["reversal"].mass_g, protocols["active"].mass_g)
    assert d - h > 0, f"Reversal - Active = {d:.0f} ± {h:.0f} g"


def test_adaptive_cuts_contact_time_and_spreads_workload(protocols):
    c_act = protocols["active"].fraction_contact.mean(axis=1)
    c_ada = protocols["adaptive"].fraction_contact.mean(axis=1)
    d, h = F.diff_ci(c_act, c_ada)
    assert d - h > 0, "the Adaptive rule should spend less in-tunnel time in contact than Active"
    g_rev = protocols["reversal"].gini_trips_per_hour[:, -1]
    g_ada = protocols["adaptive"].gini_trips_per_hour[:, -1]
    d, h = F.diff_ci(g_ada, g_rev)
    assert d - h > 0, "the Adaptive rule should make the last hour's workload less equal than Reversal"


def test_adaptive_traces_finding_holds(protocols):
    assert F.finding_8(protocols["adaptive"]).holds


@pytest.mark.parametrize("robots", [3, 2, 5, 8])
def test_shipped_policy_at_least_matches_the_adaptive_rule(protocols, robots):
    """The learned policy shipped in tunnel_marl/data digs more than the Adaptive rule, on trials the
    benchmark never ran (seed 123), with 3 robots and, without retraining, with 2, 5 and 8."""
    pytest.importorskip("sb3_contrib")
    from tunnel_marl.policies.catalog import SHIPPED_POLICY
    from tunnel_marl.policies.learned import load_policy

    assert SHIPPED_POLICY.is_file(), f"no shipped policy at {SHIPPED_POLICY}"
    params = TunnelParams(n_robots=robots)
    adaptive = (protocols["adaptive"] if robots == 3
                else evaluate("adaptive", params, num_trials=200, seed=123))
    learned = evaluate(load_policy(SHIPPED_POLICY), params, num_trials=200, seed=123)
    d, h = F.diff_ci(learned.mass_g, adaptive.mass_g)
    assert d - h > 0, f"{robots} robots: shipped - Adaptive = {d:.0f} ± {h:.0f} g"
