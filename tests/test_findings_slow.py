"""Statistical checks of the calibrated defaults (slow: `make test-slow`)."""

from __future__ import annotations

import pytest

from tunnel_marl import TunnelParams
from tunnel_marl.evaluate import evaluate
from tunnel_marl.experiments import findings as F

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def protocols():
    params = TunnelParams()
    names = ("active", "reversal", "adaptive")
    return {name: evaluate(name, params, num_trials=64, seed=123) for name in names}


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
