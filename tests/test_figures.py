"""The figure scripts (fig5, fig6, fig8, fig9) run end to end on their quick configs.

Each script's plotted data is checked against an independent recomputation from a
direct :func:`tunnel_marl.evaluation.evaluate.evaluate` of the same settings (not through the
shared cache of ``experiments/common.py``).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tunnel_marl.evaluation import findings
from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.evaluation.metrics import lorenz_curve
from tunnel_marl.experiments import common
from tunnel_marl.experiments import fig5_adaptive_traces as fig5
from tunnel_marl.experiments import fig6_excavation as fig6
from tunnel_marl.experiments import fig8_time_budget as fig8
from tunnel_marl.experiments import fig9_workload as fig9
from tunnel_marl.model.params import make_params
from tunnel_marl.util.formatting import shown_path

WAIT_S = 600
"""s a subprocess of a test may take: about 10 s alone, generous for a busy 2-core machine."""

ROOT = Path(__file__).resolve().parents[1]
PROTOCOLS = ("active", "reversal", "adaptive")
SCRIPTS = {"fig6": (fig6, [1, 2, 3]), "fig8": (fig8, [4, 5]), "fig9": (fig9, [6]), "fig5": (fig5, [8])}
"""Script module and the finding ids its JSON must hold."""
QUICK = fig6.Config.quick()
SHARED = ("seed", "trials", "hours", "robots", "record_every", "adaptive", "params")
"""Config fields that make up the evaluation (they must agree for the cache to be shared)."""


@pytest.fixture(scope="module")
def direct():
    """The quick evaluation of the three protocols, run with evaluate() itself."""
    params = make_params(trial_duration=QUICK.hours * 3600.0, n_robots=QUICK.robots)
    return {name: evaluate(name, params, QUICK.trials, QUICK.seed, record_every=QUICK.record_every)
            for name in PROTOCOLS}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``main(Config.quick())`` of every script in one process, as ``reproduce`` runs them."""
    common.clear_cache()
    base = tmp_path_factory.mktemp("figures")
    out = {}
    for key in ("fig6", "fig8", "fig9", "fig5"):
        mod = SCRIPTS[key][0]
        cfg = mod.Config.quick(out=str(base / key))
        cfg = dataclasses.replace(cfg, progress=False)
        out[key] = {"cfg": cfg, "result": mod.main(cfg), "dir": base / key, "mod": mod}
    out["cache"] = common.cache_info()
    return out


def test_configs_share_the_evaluation_settings():
    for attr in ("quick", None):
        cfgs = [mod.Config.quick() if attr else mod.Config() for mod, _ in SCRIPTS.values()]
        for name in SHARED:
            assert len({json.dumps(getattr(c, name)) for c in cfgs}) == 1, (attr, name)
    assert QUICK.trials <= 8 and QUICK.hours <= 1.0
    assert fig6.Config().trials == 200 and fig6.Config().hours == 3.0 and fig6.Config().robots == 3


@pytest.mark.parametrize("key", list(SCRIPTS))
def test_outputs_and_json(runs, key):
    run = runs[key]
    mod, ids = SCRIPTS[key]
    png, js = run["dir"] / mod.FIGURE, run["dir"] / mod.DATA
    assert mod.FIGURE == f"{key}.png" and mod.DATA == f"{key}.json"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert sorted(p.name for p in run["dir"].iterdir()) == sorted([mod.FIGURE, mod.DATA])  # no temp files
    data = json.loads(js.read_text())
    assert data == run["result"]                        # main returns exactly the JSON
    assert data["figure"] == mod.FIGURE
    written = {**dataclasses.asdict(run["cfg"]), "out": shown_path(run["cfg"].out)}   # no machine path
    assert data["config"] == json.loads(json.dumps(written))
    assert data["seed"] == run["cfg"].seed == 0
    params = data["params"]
    assert params == common.model_params(run["cfg"]).to_dict()
    assert params["trial_duration"] == 3600.0 and params["n_robots"] == 3
    assert [f["id"] for f in data["findings"]] == ids
    for f in data["findings"]:
        assert isinstance(f["paper"], str) and f["paper"]
        assert isinstance(f["value"], str) and f["value"]
        assert isinstance(f["holds"], bool)
    assert data["data"]


def test_protocols_evaluated_once(runs):
    # fig6 evaluates the three protocols; fig8 (3), fig9 (2) and fig5 (1) are served by the cache
    assert runs["cache"] == {"size": 3, "hits": 6, "misses": 3}
    assert runs["fig5"]["result"]["policies"]["adaptive"] == runs["fig6"]["result"]["policies"]["adaptive"]


def test_fig6_series_match_evaluate(runs, direct):
    data = runs["fig6"]["result"]
    d = data["data"]
    np.testing.assert_allclose(d["time_h"], direct["active"].times / 3600.0, rtol=0, atol=1e-12)
    assert d["time_h"][-1] == 1.0
    assert list(d["protocols"]) == list(PROTOCOLS)
    for name, r in direct.items():
        s = d["protocols"][name]
        np.testing.assert_allclose(s["mass_mean_g"], r.mass.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(s["mass_sd_g"], r.mass.std(axis=0, ddof=1), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(s["length_mean_bl"], r.length.mean(axis=0), rtol=1e-12)
        assert s["single_trials"] == [0, 1, 2]
        np.testing.assert_array_equal(s["single_mass_g"], r.mass[:3])
        np.testing.assert_array_equal(s["single_length_bl"], r.length[:3])
        assert s["mass_mean_g"][-1] == pytest.approx(r.mass_g.mean(), rel=1e-12) and s["mass_mean_g"][-1] > 0
    expected = [findings.finding_1(direct), findings.finding_2(direct), findings.finding_3(direct)]
    assert data["findings"] == json.loads(json.dumps(findings.as_dicts(expected)))


def test_fig8_boxes_are_the_per_robot_fractions(runs, direct):
    data = runs["fig8"]["result"]
    for key in ("fraction_outside", "fraction_contact"):
        per = data["data"]["measures"][key]
        assert list(per) == list(PROTOCOLS)
        for name, r in direct.items():
            values = getattr(r, key)
            np.testing.assert_array_equal(per[name]["per_robot"], values)
            box = per[name]["box"]
            flat = np.sort(values.ravel())
            assert box["n"] == QUICK.trials * QUICK.robots == flat.size
            assert box["min"] == flat[0] and box["max"] == flat[-1]
            assert box["median"] == pytest.approx(np.median(flat), abs=1e-15)
            assert box["mean"] == pytest.approx(flat.mean(), rel=1e-12)
            assert box["min"] <= box["q25"] <= box["median"] <= box["q75"] <= box["max"]
            assert 0.0 <= box["min"] and box["max"] <= 1.0
    expected = [findings.finding_4(direct), findings.finding_5(direct)]
    assert data["findings"] == json.loads(json.dumps(findings.as_dicts(expected)))


def test_fig9_curves_are_mean_lorenz_curves(runs, direct):
    data = runs["fig9"]["result"]
    d = data["data"]
    assert list(d["protocols"]) == ["reversal", "adaptive"]
    pop = np.asarray(d["population_fraction"])
    np.testing.assert_allclose(pop, np.arange(QUICK.robots + 1) / QUICK.robots)
    for name, p in d["protocols"].items():
        r = direct[name]
        assert len(p["hours"]) == r.trips_per_hour.shape[1] == 1
        for h, hour in enumerate(p["hours"]):
            curve = np.asarray(hour["work_fraction_mean"])
            expected = lorenz_curve(r.trips_per_hour[:, h])[1].mean(axis=0)
            np.testing.assert_allclose(curve, expected, rtol=1e-12)
            assert curve[0] == 0.0 and curve[-1] == pytest.approx(1.0) and np.all(curve <= pop + 1e-12)
            np.testing.assert_allclose(hour["gini_per_trial"], r.gini_trips_per_hour[:, h], rtol=1e-12)
            assert hour["gini_mean"] == pytest.approx(r.gini_trips_per_hour[:, h].mean(), rel=1e-12)
            # the drawn curve's Gini (1 - 2 x area under it) is the mean Gini of the legend
            area = float(np.sum((curve[1:] + curve[:-1]) * np.diff(pop)) / 2.0)
            assert 1.0 - 2.0 * area == pytest.approx(hour["gini_mean"], abs=1e-12)
            assert hour["window_h"] == [0.0, 1.0]
    assert data["findings"] == json.loads(json.dumps(findings.as_dicts([findings.finding_6(direct)])))


def test_fig5_shows_the_median_mass_trial(runs, direct):
    data = runs["fig5"]["result"]
    d = data["data"]
    r = direct["adaptive"]
    k = d["trial"]
    assert r.mass_g[k] == np.sort(r.mass_g)[(QUICK.trials - 1) // 2] == d["trial_mass_g"]
    np.testing.assert_array_equal(d["true_length_bl"], r.length[k])
    for name in ("length_estimate", "p_reverse", "p_enter"):
        rows = np.asarray(d[name])
        assert rows.shape == (QUICK.robots, r.times.size)
        np.testing.assert_array_equal(rows, r.traces[name][k].T)
    assert np.all(np.asarray(d["p_enter"])[:, 0] == 1.0)          # P_e(1) = 1 for every robot
    pol = common.adaptive_policy()
    eq1_est = pol.reversal_probability(pol.delta_length(np.asarray(d["length_estimate"])))
    np.testing.assert_allclose(d["p_reverse"], eq1_est, rtol=1e-12)
    np.testing.assert_allclose(d["eq1_of_true_length"], fig5.eq1(r.length[k], pol.alpha, pol.L0))
    assert data["findings"] == json.loads(json.dumps(findings.as_dicts([findings.finding_8(r)])))


def test_fig9_hour_windows(tmp_path):
    """One curve per started hour; the last window is partial when the trial is not whole hours."""
    common.clear_cache()
    cfg = dataclasses.replace(fig9.Config.quick(out=str(tmp_path)), hours=1.25, trials=3, progress=False)
    data = fig9.main(cfg)
    assert common.cache_info()["misses"] == 2
    for name in ("reversal", "adaptive"):
        hours = data["data"]["protocols"][name]["hours"]
        assert [h["window_h"] for h in hours] == [[0.0, 1.0], [1.0, 1.25]]
        assert [h["hour"] for h in hours] == [1, 2]
        assert all(len(h["gini_per_trial"]) == 3 for h in hours)
    g_last = data["findings"][0]["numbers"]["adaptive_last_hour"][0]
    assert g_last == pytest.approx(hours[-1]["gini_mean"], rel=1e-12)   # finding 6 reads the last window


def test_cache_key():
    common.clear_cache()
    params = make_params(trial_duration=120.0)
    first = common.evaluate_policies(params, 2, 0, ("reversal", "adaptive"), progress=False)
    again = common.evaluate_policies(params, 2, 0, ("adaptive", "reversal"), progress=False)
    assert again["adaptive"] is first["adaptive"] and again["reversal"] is first["reversal"]
    assert list(again) == ["adaptive", "reversal"]
    other = common.evaluate_policies(params, 2, 0, ("reversal", "adaptive"),
                                      adaptive_kwargs={"eta": 0.5}, progress=False)
    assert other["reversal"] is first["reversal"]                 # adaptive kwargs only key Adaptive
    assert other["adaptive"] is not first["adaptive"] and "eta=0.5" in other["adaptive"].policy_repr
    seeded = common.evaluate_policies(params, 2, 1, ("reversal",), progress=False)
    assert seeded["reversal"] is not first["reversal"]
    assert common.cache_info() == {"size": 4, "hits": 3, "misses": 4}
    common.clear_cache()
    assert common.cache_info() == {"size": 0, "hits": 0, "misses": 0}


def test_parse_config_flags():
    cfg = common.parse_config(fig6.Config, argv=[
        "--quick", "--out", "x", "--seed", "3", "--robots", "4", "--param", "jam_exponent=2",
        "--param", "face_capacity=2", "--adaptive", "eta=0.3", "--no-progress", "--single-trials", "1"])
    assert (cfg.out, cfg.seed, cfg.robots, cfg.trials, cfg.hours) == ("x", 3, 4, QUICK.trials, QUICK.hours)
    assert cfg.params == {"jam_exponent": 2.0, "face_capacity": 2}
    assert isinstance(cfg.params["face_capacity"], int)
    assert cfg.adaptive == {"eta": 0.3} and cfg.progress is False and cfg.single_trials == 1
    full = common.parse_config(fig8.Config, argv=["--trials", "12", "--hours", "0.5"])
    assert (full.trials, full.hours, full.out, full.progress) == (12, 0.5, "runs/fig8", True)
    with pytest.raises(SystemExit):
        common.parse_config(fig9.Config, argv=["--param", "no_such_param=1"])
    with pytest.raises(ValueError, match="n_robots"):
        common.model_params(fig6.Config(params={"n_robots": 4}))


def test_fig6_runs_as_a_script_with_the_same_json(tmp_path, runs):
    """A fresh process with the same seed writes the same JSON as the in-process run (but out and time)."""
    out = tmp_path / "fig6"
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "fig6_excavation.py"), "--quick",
                           "--no-progress", "--out", str(out)], capture_output=True, text=True,
                          timeout=WAIT_S, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((out / "fig6.json").read_text())
    assert (out / "fig6.png").stat().st_size > 10_000
    assert [f["id"] for f in data["findings"]] == [1, 2, 3]
    assert "finding 1" in proc.stdout
    mine = json.loads((runs["fig6"]["dir"] / "fig6.json").read_text())
    assert data["config"]["out"] == "fig6" and mine["config"]["out"] != "fig6"   # relative to the cwd
    for d in (data, mine):
        d.pop("wall_time_s")
        d["config"].pop("out")
    assert data == mine
