"""The diagnostic counters of the core (docs/model.md, "Diagnostics") and the diagnostics figure.

The counters are instrumentation only: a fixed seed's trajectories are those recorded on main
before they existed. Their bookkeeping identities are checked on a busy model (7 robots, fast
cycles, give-ups); their equality with the reference is checked field by field, tick by tick,
in test_reference.py and test_core.py.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.experiments import common
from tunnel_marl.experiments import fig_diagnostics as diag
from tunnel_marl.model.params import make_params
from tunnel_marl.model.spaces import LIFETIME_EDGES, N_LENGTH_BINS, N_LIFETIME_BINS, Activity
from tunnel_marl.policies import make_policy

IN_TUNNEL = [Activity.TRAVEL, Activity.WAITING, Activity.HEAD_ON, Activity.TURN, Activity.DIG,
             Activity.EXIT_FACE]
OUTSIDE = [Activity.ENTRANCE, Activity.REST, Activity.HOME]

# mass_g, trips and give-ups per trial at fixed parameters (the defaults of tunnel_marl_v1), pinned
# on tunnel_marl_v2 (the head-on hazard): the diagnostics counters are never read by the rules, so
# adding or changing a counter leaves these exactly equal; a change of the rules changes them
# (and docs/model.md says so). tunnel_marl_v3's mechanisms are switched off here (no push at the
# face, a contact decision after every failed attempt), which gives v2's trials exactly.
PINNED = dict(speed_in=0.175, speed_out=0.175, dig_time=12.0, grab_success=0.52, load_mean=28.0,
              exit_face_time=3.0, dump_time=12.6, exit_home_time=5.0, turn_time=2.9, contact_time=2.0,
              pass_success=0.73, jam_exponent=2.0, drop_prob=0.46, follow_gap=0.2, speed_spread=0.3,
              face_push=0.0, one_decision_per_contact=False)
PINNED_ADAPTIVE = {"eta": 0.88, "xi": 0.007}
PINNED_1H_SEED_123 = {
    "active": ([947.071803775578, 1059.1560607702172, 1322.700455828976, 1049.0205882579896],
               [100, 106, 109, 106], [0, 0, 0, 0]),
    "reversal": ([1598.0020897015652, 1306.8863647060543, 1335.1808891178703, 1627.8220437451678],
                 [246, 251, 258, 242], [183, 195, 200, 183]),
    "adaptive": ([1293.303442823428, 1414.0677684583516, 1410.5832072533208, 1410.5730551109777],
                 [78, 77, 75, 72], [27, 25, 25, 22]),
}
PINNED_FIXED6_REVERSAL_SEED_7 = ([397.4701318988375, 350.02047401605336, 367.6673479718681],
                                 [91, 92, 93], [72, 74, 77])


@pytest.mark.parametrize("name", list(PINNED_1H_SEED_123))
def test_trajectories_are_the_pinned_ones(name: str) -> None:
    policy = make_policy(name, **(PINNED_ADAPTIVE if name == "adaptive" else {}))
    r = evaluate(policy, make_params(trial_duration=3600.0, **PINNED), 4, 123)
    mass, trips, give_ups = PINNED_1H_SEED_123[name]
    assert r.mass_g.tolist() == mass
    assert r.trips.sum(axis=1).tolist() == trips and r.give_ups.sum(axis=1).tolist() == give_ups


def test_fixed_length_trajectory_is_the_pinned_one() -> None:
    params = make_params(trial_duration=1800.0, fixed_length=6.0, **PINNED)
    r = evaluate(make_policy("reversal"), params, 3, 7)
    mass, trips, give_ups = PINNED_FIXED6_REVERSAL_SEED_7
    assert r.mass_g.tolist() == mass
    assert r.trips.sum(axis=1).tolist() == trips and r.give_ups.sum(axis=1).tolist() == give_ups


@pytest.fixture(scope="module")
def busy():
    """7 robots on a quickly growing tunnel, entering and giving up at random, 40 min x 24 trials."""
    p = make_params(n_robots=7, dt=1.0, trial_duration=2400.0, speed_in=0.2, speed_out=0.2, dig_time=10.0,
                    exit_face_time=5.0, dump_time=5.0, exit_home_time=5.0, turn_time=4.0, rest_time=20.0,
                    contact_time=5.0, pass_success=0.5, grams_per_bl=40.0)
    return evaluate(make_policy("random", p_enter=0.7, p_reverse=0.4), p, 24, 5)


def test_activities_partition_each_robots_time(busy) -> None:
    r = busy
    K, N = r.trips.shape
    assert r.activity_time.shape == (K, N, len(Activity))
    np.testing.assert_allclose(r.activity_time.sum(axis=2), r.duration, rtol=1e-9)
    np.testing.assert_allclose(r.activity_time[..., IN_TUNNEL].sum(axis=2), r.time_in_tunnel, rtol=1e-9)
    np.testing.assert_allclose(r.activity_time[..., OUTSIDE].sum(axis=2), r.time_outside, rtol=1e-9)
    for a in Activity:   # every activity occurs in this busy model
        assert r.activity_time[..., a].sum() > 0, a.name
    # turning happens only after give-ups, and the time of give-up trips only on robots that gave up
    np.testing.assert_array_equal(r.activity_time[..., Activity.TURN] > 0, r.give_ups > 0)
    np.testing.assert_array_equal(r.give_up_time > 0, r.give_ups > 0)
    assert np.all(r.give_up_time <= r.time_in_tunnel)
    # waiting, head-on and queueing at the face are spent in contact (or before the lane clears)
    assert np.all(r.activity_time[..., Activity.HEAD_ON] <= r.time_contact + 1e-9)


def test_jam_episodes_are_consistent_with_the_cluster_times(busy) -> None:
    r = busy
    K, N = r.trips.shape
    assert r.jam_lifetimes.shape == (K, N + 1, N_LIFETIME_BINS)
    assert r.jam_starts_by_length.shape == (K, N + 1, N_LENGTH_BINS)
    np.testing.assert_allclose(r.time_at_length.sum(axis=1), r.duration, rtol=1e-12)
    assert np.all(r.jam_lifetimes[:, :2] == 0) and np.all(r.jam_starts_by_length[:, :2] == 0)
    ended, begun = r.jam_lifetimes.sum(axis=2), r.jam_starts_by_length.sum(axis=2)
    assert np.all((begun - ended >= 0) & (begun - ended <= 1))   # at most one open episode per k
    assert np.all((begun[:, 3:] == 0) | (begun[:, 2:-1] > 0))   # an episode >= k+1 lies in one >= k
    assert begun[:, 3].sum() > 0
    # the lifetimes lie in their bins: the ended episodes of size >= k last at least sum(count x lower
    # edge) and at most the time with such a cluster
    edges = np.asarray(LIFETIME_EDGES)
    for k in range(2, N + 1):
        present = r.jam_time[:, k:].sum(axis=1)
        assert np.all((r.jam_lifetimes[:, k] * edges).sum(axis=1) <= present + 1e-9), k
        np.testing.assert_array_equal(begun[:, k] > 0, present > 0)
    # starts are counted where the tunnel has been
    assert np.all(r.jam_starts_by_length[..., r.time_at_length.sum(axis=0) == 0] == 0)


def test_diagnostics_figure_quick(tmp_path) -> None:
    common.clear_cache()
    cfg = dataclasses.replace(diag.Config.quick(out=str(tmp_path)), progress=False)
    data = diag.main(cfg)
    assert sorted(p.name for p in tmp_path.iterdir()) == [diag.DATA, diag.FIGURE]
    assert (tmp_path / diag.FIGURE).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / diag.DATA).read_text()) == data
    d = data["data"]
    direct = {n: evaluate(n, common.model_params(cfg), cfg.trials, cfg.seed) for n in diag.PROTOCOLS}
    for name, r in direct.items():
        tl = d["time_lost"][name]
        assert tl["total_s"] == pytest.approx(3600.0)
        assert tl["activity_s"]["rest"] == pytest.approx(r.activity_time[..., Activity.REST].mean())
        np.testing.assert_allclose(d["flux_density"][name]["excavation_g_per_h"], r.mass_g)   # 1 h trials
        ended = d["dissolution"][name]["2"]["ended_per_trial_by_bin"]
        assert ended == r.jam_lifetimes[:, 2].mean(axis=0).tolist()
    assert d["time_lost"]["active"]["activity_s"]["rest"] == 0.0          # Active never rests
    assert d["time_lost"]["active"]["give_up_trip_s"] == 0.0              # nor gives up
    assert d["time_lost"]["reversal"]["give_up_trip_s"] > 0.0
    # more robots enter with a higher fixed P_e
    dens = [np.mean(d["entrance_sweep"][f"{pe:g}"]["robots_in_tunnel"]) for pe in cfg.entrance_probs]
    assert dens == sorted(dens) and dens[0] < dens[-1]
    assert [row["length_bl"] for row in d["clogs_fixed"]["reversal"]] == list(cfg.fixed_lengths)
    rows = [line for line in data["table"].splitlines() if line.startswith("| ") and "protocol" not in line]
    assert [row.split("|")[1].strip() for row in rows] == ["Active", "Reversal", "Adaptive"]
