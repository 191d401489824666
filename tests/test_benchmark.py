"""`tunnel-marl benchmark` and the decision log of `evaluate`: small configurations only."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

import tunnel_marl
from tunnel_marl import cli
from tunnel_marl._version import provenance, provenance_line
from tunnel_marl.evaluation import benchmark as bm
from tunnel_marl.evaluation import benchmark_config as bc
from tunnel_marl.evaluation import benchmark_report as report
from tunnel_marl.evaluation import headroom
from tunnel_marl.evaluation.evaluate import DECISION_LOG_FIELDS, evaluate
from tunnel_marl.evaluation.metrics import mean_ci95
from tunnel_marl.model.params import make_params
from tunnel_marl.model.spaces import Action, Decision
from tunnel_marl.policies import POLICY_NAMES, Lorenz, catalog
from tunnel_marl.util.formatting import REPO_ROOT, shown_path
from tunnel_marl.util.outputs import MANIFEST_NAME

TINY = bc.BenchmarkConfig(trials=3, duration_s=900.0, generalization_trials=2, min_bin_decisions=5,
                          headroom_trials=2, headroom_grid=(0.0, 1.0), headroom_p_reverse=(0.0, 1.0))
WHERE = [("growing", 2), ("growing", 3), ("growing", 5), ("growing", 8), ("fixed_5BL", 3), ("fixed_15BL", 3)]
"""The settings of TINY, in table order."""
SETTINGS = set(WHERE)
MAIN_COUNT = {("growing", 3), ("fixed_5BL", 3), ("fixed_15BL", 3)}
"""The settings with the main robot count: the only ones of best_unequal."""
POLICIES = (*POLICY_NAMES, bc.HEADROOM_POLICY)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark")
    payload = bm.benchmark(out, TINY, shipped=False, progress=False, note=lambda m: None)
    return out, payload, json.loads((out / report.JSON_NAME).read_text())


# ---------------------------------------------------------------------------
# records
# ---------------------------------------------------------------------------
def test_json_records_match_a_direct_evaluate(run):
    out, _, data = run
    assert data["config"]["trials"] == 3 and data["config"]["seed"] == 1000
    assert {k: data[k] for k in provenance()} == provenance()
    assert f"\n{provenance_line(data)}\n" in (out / report.MD_NAME).read_text()
    assert data["config"]["params"]["n_robots"] == 3 and data["config"]["duration_s"] == 900.0
    records = data["records"]
    assert {r["policy"] for r in records} == set(POLICIES)
    for r in records:
        assert set(bm.RECORD_KEYS) <= set(r), set(bm.RECORD_KEYS) - set(r)
    best = data["headroom"]["grid"][data["headroom"]["best"]]
    checked = 0
    for r in records:
        if r["policy"] not in ("reversal", "lorenz", bc.HEADROOM_POLICY) or r["robots"] not in (3, 8):
            continue
        policy = r["policy"]
        if policy == bc.HEADROOM_POLICY:
            policy = Lorenz(best["probs"], best["p_reverse"])
        direct = evaluate(policy, make_params(n_robots=r["robots"], fixed_length=r["fixed_length_bl"]),
                          num_trials=r["trials"], seed=1000, duration=900.0)
        expect = {
            "mass_g": direct.mass_g, "fraction_contact": direct.fraction_contact.mean(axis=1),
            "gini_trips": direct.gini_trips, "trips_per_robot": direct.trips.mean(axis=1),
            "tunnel_length_bl": direct.tunnel_length_bl,
        }
        for key, values in expect.items():
            mean, half = mean_ci95(values)
            assert r[f"{key}_mean"] == pytest.approx(mean, rel=1e-12, abs=1e-12), (r["policy"], key)
            assert r[f"{key}_ci95"] == pytest.approx(half, rel=1e-12, abs=1e-12), (r["policy"], key)
        checked += 1
    assert checked == 11   # 2 policies x (main, 8 robots, 2 fixed tunnels) + best_unequal x 3


def test_ratio_to_adaptive(run):
    records = run[2]["records"]
    ada = {(r["setting"], r["robots"]): r["mass_g_mean"] for r in records if r["policy"] == "adaptive"}
    assert set(ada) == SETTINGS
    for r in records:
        if r["policy"] == "adaptive":
            assert r["ratio_to_adaptive"] == 1.0
        else:
            base = ada[(r["setting"], r["robots"])]
            assert r["ratio_to_adaptive"] == pytest.approx(r["mass_g_mean"] / base)
    assert len({round(r["ratio_to_adaptive"], 9) for r in records}) > 2


def test_add_ratios_uses_the_same_setting_only():
    recs = [{"policy": "adaptive", "setting": "growing", "robots": 3, "mass_g_mean": 200.0},
            {"policy": "active", "setting": "growing", "robots": 3, "mass_g_mean": 100.0},
            {"policy": "adaptive", "setting": "growing", "robots": 5, "mass_g_mean": 50.0},
            {"policy": "active", "setting": "growing", "robots": 5, "mass_g_mean": 100.0},
            {"policy": "active", "setting": "fixed_5BL", "robots": 3, "mass_g_mean": 100.0}]
    assert [r["ratio_to_adaptive"] for r in bm.add_ratios(recs)] == [1.0, 0.5, 1.0, 2.0, None]


def test_generalization_records(run):
    _, payload, data = run
    records = data["records"]
    for name in POLICIES:
        mine = [r for r in records if r["policy"] == name]
        assert {(r["setting"], r["robots"]) for r in mine} == \
            (MAIN_COUNT if name == bc.HEADROOM_POLICY else SETTINGS)
        for r in mine:
            assert r["main"] == ((r["setting"], r["robots"]) == ("growing", 3))
            assert r["trials"] == (3 if r["main"] else 2)
            if r["setting"].startswith("fixed_"):
                assert r["setting"] == f"fixed_{r['fixed_length_bl']:g}BL"
                assert r["fixed_length_bl"] in (5.0, 15.0)
                assert r["tunnel_length_bl_mean"] == r["fixed_length_bl"]
            else:
                assert r["fixed_length_bl"] is None and r["tunnel_length_bl_mean"] < 5.0
    assert set(data["mass_vs_time"]) == set(POLICIES)
    assert set(data["behaviour"]["give_up_vs_estimate"]) == {"adaptive"}   # no learned policy in this run
    assert set(data["behaviour"]["gini_per_hour"]) == {"adaptive", bc.HEADROOM_POLICY}
    assert data == json.loads(json.dumps(payload, allow_nan=False))


def test_settings_skip_the_main_robot_count():
    s = bc.settings(bc.BenchmarkConfig(robots=5))
    assert [(x.name, x.robots, x.main) for x in s] == [
        ("growing", 5, True), ("growing", 2, False), ("growing", 8, False), ("fixed_5BL", 5, False),
        ("fixed_15BL", 5, False)]
    s = bc.settings(bc.BenchmarkConfig(fixed_lengths=[12, 2.5]))   # shortest first, as floats
    fixed = [(x.name, x.fixed_length) for x in s if x.fixed_length]
    assert fixed == [("fixed_2.5BL", 2.5), ("fixed_12BL", 12.0)]
    assert [x.name for x in bc.settings(bc.BenchmarkConfig(fixed_lengths=()))] == ["growing"] * 4
    q = bc.BenchmarkConfig.quick_config()
    assert (q.trials, q.duration, q.gen_trials, q.seed) == (8, 1800.0, 4, 1000)
    assert q.headroom and q.headroom_size == 18 and q.headroom_seed != q.seed
    d = bc.BenchmarkConfig()
    assert (d.trials, d.duration, d.gen_trials, d.seed, d.robots) == (200, 10800.0, 200, 1000, 3)
    assert (d.fixed_lengths, d.headroom, d.headroom_seed, d.headroom_trials) == ((5.0, 15.0), True, 999, 100)
    assert d.headroom_size == len(headroom.headroom_points(d)) == 55 * 4


@pytest.mark.parametrize("kw, message", [
    ({"fixed_lengths": (0.5,)}, "fixed_lengths must each be in [1, 10000] BL, got 0.5"),
    ({"fixed_lengths": (5.0, float("nan"))}, "fixed_lengths must each be in [1, 10000] BL, got nan"),
    ({"fixed_lengths": ("5",)}, "fixed_lengths must each be in [1, 10000] BL, got '5'"),
    ({"fixed_lengths": (True,)}, "fixed_lengths must each be in [1, 10000] BL, got True"),
    ({"fixed_lengths": (5, 15, 5.0)}, "fixed_lengths holds 5 more than once"),
    ({"fixed_lengths": 10.0}, "fixed_lengths must be a sequence of numbers, got 10.0"),
    ({"headroom_seed": 1000}, "headroom_seed must differ from seed (1000)"),
    ({"headroom_trials": 0}, "headroom_trials must be in [1, "),
    ({"headroom_grid": (0.0,)}, "headroom_grid needs a value > 0"),
    ({"headroom_grid": ()}, "headroom_grid must hold at least one value"),
    ({"headroom_p_reverse": (0.0, 1.5)}, "headroom_p_reverse must each be in [0, 1], got 1.5"),
    ({"robots": 16, "headroom_grid": tuple(np.linspace(0.1, 1, 10))}, "the headroom grid has"),
])
def test_config_errors_are_one_line(kw, message):
    with pytest.raises(ValueError) as exc:
        bc.BenchmarkConfig(**kw)
    assert str(exc.value).startswith(message) and "\n" not in str(exc.value)


def test_config_without_headroom_skips_its_checks():
    cfg = bc.BenchmarkConfig(headroom=False, headroom_seed=1000, robots=16,
                             headroom_grid=tuple(np.linspace(0.1, 1, 10)))
    assert not cfg.headroom and cfg.headroom_size > bc.MAX_HEADROOM_POINTS


def test_cli_config_errors(tmp_path, capsys):
    out = tmp_path / "out"
    cases = ((["--fixed-lengths", "0.5"], "--fixed-lengths must each be in [1, 10000] BL, got 0.5"),
             (["--fixed-lengths", "5", "5"], "--fixed-lengths holds 5 more than once"),
             (["--headroom-trials", "0"], "--headroom-trials must be in [1, "),
             (["--headroom-seed", "1000"], "headroom_seed must differ from seed (1000)"))
    for argv, message in cases:
        assert cli.main(["benchmark", "--out", str(out), "--no-progress", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"tunnel-marl: error: {message}") and err.count("\n") == 1, err
    assert not out.exists()


# ---------------------------------------------------------------------------
# headroom
# ---------------------------------------------------------------------------
def test_headroom_grid_points():
    points = headroom.headroom_points(TINY)
    assert points == [((0.0, 0.0, 1.0), 0.0), ((0.0, 0.0, 1.0), 1.0), ((0.0, 1.0, 1.0), 0.0),
                      ((0.0, 1.0, 1.0), 1.0), ((1.0, 1.0, 1.0), 0.0), ((1.0, 1.0, 1.0), 1.0)]
    q = bc.BenchmarkConfig.quick_config(robots=2, headroom_grid=(1.0, 0.5, 0.0))
    probs = [p for p, r in headroom.headroom_points(q) if r == 0.0]
    assert probs == [(0.0, 0.5), (0.0, 1.0), (0.5, 0.5), (0.5, 1.0), (1.0, 1.0)]
    assert q.headroom_size == len(headroom.headroom_points(q)) == 10


def test_headroom_picks_the_argmax_of_its_grid(run):
    out, _, data = run
    h = data["headroom"]
    assert (h["seed"], h["trials"], h["robots"], h["policy"]) == (999, 2, 3, bc.HEADROOM_POLICY)
    assert [(tuple(g["probs"]), g["p_reverse"]) for g in h["grid"]] == headroom.headroom_points(TINY)
    means = [g["mass_g_mean"] for g in h["grid"]]
    assert len(set(means)) > 1 and h["best"] == int(np.argmax(means))
    best = h["grid"][h["best"]]
    listed = {p["policy"]: p for p in data["policies"]}
    assert listed[bc.HEADROOM_POLICY]["repr"] == repr(Lorenz(best["probs"], best["p_reverse"]))
    assert listed[bc.HEADROOM_POLICY]["kind"] == "scripted"
    assert [p["policy"] for p in data["policies"]] == list(POLICIES)
    # the grid ran on the selection seed, not the held-out one
    params = make_params(n_robots=3)
    best_policy = Lorenz(best["probs"], best["p_reverse"])
    direct = evaluate(best_policy, params, num_trials=2, seed=999, duration=900.0)
    assert best["mass_g_mean"] == pytest.approx(mean_ci95(direct.mass_g)[0], rel=1e-12)
    ada = evaluate("adaptive", params, num_trials=2, seed=999, duration=900.0)
    assert h["adaptive_mass_g_mean"] == pytest.approx(mean_ci95(ada.mass_g)[0], rel=1e-12)
    # the markdown: the best point, its held-out ratio, the best grid points in order
    md = (out / report.MD_NAME).read_text()
    section = md[md.index("## Headroom"):md.index("## Figures")]
    main = next(r for r in data["records"] if r["main"] and r["policy"] == bc.HEADROOM_POLICY)
    assert f"ratio to Adaptive {main['ratio_to_adaptive']:.3f} in the main setting" in section
    assert "6 grid points, each on 2 trials of 0.25 h of the selection seed 999" in section
    rows = _table(section, "| probs | p_reverse |")
    order = sorted(range(len(means)), key=lambda i: (-means[i], i))[:report.HEADROOM_SHOWN]
    assert len(rows) == report.HEADROOM_SHOWN
    for row, i in zip(rows, order, strict=True):
        g = h["grid"][i]
        assert row[0] == "(" + ", ".join(f"{v:g}" for v in g["probs"]) + ")"
        assert float(row[1]) == g["p_reverse"]
        assert _same(_shown(row[2])[0], g["mass_g_mean"])
        assert _same(_shown(row[3])[0], g["mass_g_mean"] / h["adaptive_mass_g_mean"])
    assert "n/a with other robot counts" in md


def test_no_headroom_skips_it(tmp_path, monkeypatch):
    monkeypatch.setattr(bc.BenchmarkConfig, "quick_config",
                        classmethod(lambda cls, **kw: cls(**{**TINY.__dict__, "quick": True, "trials": 2,
                                                             "generalization_robots": (2,), **kw})))
    monkeypatch.setattr(bm, "run_headroom", lambda *a, **k: pytest.fail("the headroom step ran"))
    out = tmp_path / "out"
    assert cli.main(["benchmark", "--quick", "--no-headroom", "--no-shipped", "--no-progress",
                     "--fixed-lengths", "6", "--out", str(out)]) == 0
    data = json.loads((out / report.JSON_NAME).read_text())
    assert data["config"]["headroom"] is False and data["headroom"] is None
    assert data["config"]["fixed_lengths"] == [6.0]
    assert [p["policy"] for p in data["policies"]] == list(POLICY_NAMES)
    assert {r["policy"] for r in data["records"]} == set(POLICY_NAMES)
    assert {(r["setting"], r["robots"]) for r in data["records"]} == {("growing", 3), ("growing", 2),
                                                                      ("fixed_6BL", 3)}
    assert set(data["behaviour"]["gini_per_hour"]) == {"adaptive"}
    md = (out / report.MD_NAME).read_text()
    assert "## Headroom\n\nNot measured in this run (`--no-headroom`)." in md and "n/a" not in md


# ---------------------------------------------------------------------------
# markdown
# ---------------------------------------------------------------------------
_NUM = re.compile(r"-?\d+\.\d+")


def _table(md: str, header_start: str) -> list[list[str]]:
    lines = md.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[i + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def _shown(cell: str) -> list[tuple[float, int]]:
    """The numbers of a cell with their number of decimals."""
    return [(float(m), len(m.split(".")[1])) for m in _NUM.findall(cell)]


def _same(shown: tuple[float, int], value: float) -> bool:
    number, decimals = shown
    return number == float(f"{value:.{decimals}f}")


def test_markdown_tables_are_the_records(run):
    out, _, data = run
    md = (out / report.MD_NAME).read_text()
    main = {r["policy"]: r for r in data["records"] if r["main"]}
    rows = _table(md, "| policy | mass at 0.25 h")
    assert [row[0] for row in rows] == list(POLICIES)
    keys = [("mass_g_mean", "mass_g_ci95"), ("ratio_to_adaptive",),
            ("fraction_contact_mean", "fraction_contact_ci95"), ("gini_trips_mean", "gini_trips_ci95"),
            ("trips_per_robot_mean",), ("tunnel_length_bl_mean",)]
    for row in rows:
        rec = main[row[0]]
        for cell, ks in zip(row[1:], keys, strict=True):
            nums = _shown(cell)
            assert len(nums) == len(ks), cell
            for shown, k in zip(nums, ks, strict=True):
                assert _same(shown, rec[k]), (row[0], k, cell, rec[k])

    gen = _table(md, "| policy | growing, 2 robots")
    header = next(line for line in md.splitlines() if line.startswith("| policy | growing, 2 robots"))
    cols = [c.strip() for c in header.strip("|").split("|")][1:]
    assert cols == ["growing, 2 robots", "growing, 3 robots (main)", "growing, 5 robots", "growing, 8 robots",
                    "fixed 5 BL, 3 robots", "fixed 15 BL, 3 robots"]
    by_key = {(r["policy"], r["setting"], r["robots"]): r for r in data["records"]}
    assert [row[0] for row in gen] == list(POLICIES)
    for row in gen:
        for cell, (setting, robots) in zip(row[1:], WHERE, strict=True):
            rec = by_key.get((row[0], setting, robots))
            if row[0] == bc.HEADROOM_POLICY and robots != 3:
                assert rec is None and cell == "n/a"
                continue
            mass, ci, ratio = _shown(cell)
            assert _same(mass, rec["mass_g_mean"]) and _same(ci, rec["mass_g_ci95"])
            assert _same(ratio, rec["ratio_to_adaptive"])


def test_tables_follow_the_records():
    rec = {"policy": "p", "kind": "scripted", "setting": "growing", "main": True, "robots": 3, "trials": 2,
           "duration_s": 1800.0, "mass_g_mean": 1234.5678, "mass_g_ci95": 9.8765,
           "ratio_to_adaptive": 0.98765,
           "fraction_contact_mean": 0.1234, "fraction_contact_ci95": None, "gini_trips_mean": 0.3333,
           "gini_trips_ci95": 0.0444, "trips_per_robot_mean": 42.25, "tunnel_length_bl_mean": 5.125}
    table = report.main_table([rec])
    assert "| p | 1234.6 ± 9.9 | 0.988 | 0.123 | 0.333 ± 0.044 | 42.2 | 5.12 |" in table
    assert "mass at 0.5 h" in table
    rec2 = {**rec, "mass_g_mean": 999.94, "ratio_to_adaptive": None}
    assert "| p | 999.9 ± 9.9 | - |" in report.main_table([rec2])
    assert "999.9 ± 9.9 (-)" in report.generalization_table([rec2])


# ---------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------
def test_files_written_atomically(run, tmp_path, monkeypatch):
    out, payload, _ = run
    for name in (report.MASS_PNG, report.BEHAVIOUR_PNG):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (out / name).stat().st_size > 5000
    assert sorted(p.name for p in out.iterdir()) == sorted([report.JSON_NAME, report.MD_NAME, report.MASS_PNG,
                                                            report.BEHAVIOUR_PNG, MANIFEST_NAME])
    # interrupted while writing: the previous outputs stay whole, no temporary files
    old = tmp_path / "old"
    old.mkdir()
    (old / report.JSON_NAME).write_text("{}")
    (old / "notes.txt").write_text("mine")

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(bm, "run_benchmark", lambda *a, **k: dict(payload))
    monkeypatch.setattr(report, "plot_behaviour", boom)
    with pytest.raises(KeyboardInterrupt):
        bm.benchmark(old, TINY, shipped=False, progress=False, note=lambda m: None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]
    assert sorted(p.name for p in old.iterdir()) == [report.JSON_NAME, "notes.txt"]
    assert (old / report.JSON_NAME).read_text() == "{}"


# ---------------------------------------------------------------------------
# decision log of evaluate
# ---------------------------------------------------------------------------
def _counts(d: dict[str, np.ndarray], shape: tuple[int, int], kind: Decision,
            action: Action | None = None) -> np.ndarray:
    sel = d["kind"] == kind
    if action is not None:
        sel &= d["action"] == action
    out = np.zeros(shape, np.int64)
    np.add.at(out, (d["trial"][sel], d["robot"][sel]), 1)
    return out


@pytest.mark.parametrize("name", ["adaptive", "reversal", "lorenz"])
def test_decision_log_matches_counters_and_changes_nothing(name):
    params = make_params(n_robots=3)
    plain = evaluate(name, params, num_trials=5, seed=7, duration=1200.0, batch_size=2)
    logged = evaluate(name, params, num_trials=5, seed=7, duration=1200.0, batch_size=2, log_decisions=True)
    assert plain.decisions is None
    for f in ("times", "mass", "length", "trips", "successful_trips", "rests", "give_ups",
              "contact_decisions", "time_outside", "time_contact", "gini_trips", "trips_per_hour", "jam_time",
              "deposited"):
        np.testing.assert_array_equal(getattr(plain, f), getattr(logged, f), err_msg=f)
    if plain.traces is not None:
        for k in plain.traces:
            np.testing.assert_array_equal(plain.traces[k], logged.traces[k])

    d = logged.decisions
    assert set(d) == set(DECISION_LOG_FIELDS)
    assert len({v.size for v in d.values()}) == 1 and d["kind"].size > 100
    assert all(d[k].dtype == dt for k, dt in DECISION_LOG_FIELDS.items())
    assert set(np.unique(d["kind"])) <= {Decision.ENTER, Decision.CONTACT}
    assert set(np.unique(d["trial"])) == set(range(5))   # trial offsets of the chunks
    assert np.all((d["time"] >= 0) & (d["time"] < 1200.0))
    K, N = logged.trips.shape
    np.testing.assert_array_equal(_counts(d, (K, N), Decision.CONTACT), logged.contact_decisions)
    np.testing.assert_array_equal(_counts(d, (K, N), Decision.CONTACT, Action.YIELD), logged.give_ups)
    # rests count when the rest ends, trips when the robot enters the tunnel: at most one pending each
    extra_rests = _counts(d, (K, N), Decision.ENTER, Action.YIELD) - logged.rests
    extra_entries = _counts(d, (K, N), Decision.ENTER, Action.GO) - logged.trips
    assert extra_rests.min() >= 0 and extra_rests.max() <= 1
    assert extra_entries.min() >= 0 and extra_entries.max() <= 1
    if name == "reversal":
        assert _counts(d, (K, N), Decision.ENTER, Action.YIELD).sum() == 0 and logged.give_ups.sum() > 0
    # the logged length is the true length of that tunnel at that time
    at_record = np.isin(d["time"], logged.times)
    j = np.searchsorted(logged.times, d["time"][at_record])
    np.testing.assert_array_equal(d["length"][at_record], logged.length[d["trial"][at_record], j])
    assert at_record.sum() > 10
    # L' is the robot's: L0 until its first grab, then what it measured (finite, changing)
    lm = d["length_measurement"]
    assert np.all(np.isfinite(lm)) and np.unique(lm).size > 10
    first = np.unique(np.stack([d["trial"], d["robot"]]), axis=1, return_index=True)[1]
    np.testing.assert_array_equal(lm[first], params.initial_length)


def test_behaviour_curves():
    assert (int(Decision.ENTER), int(Decision.CONTACT), int(Action.YIELD)) == (1, 2, 1)
    d = {"kind": np.array([1, 1, 1, 1, 2, 2, 2, 1], np.int8),
         "action": np.array([1, 0, 0, 1, 1, 1, 0, 1], np.int8),
         "length": np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 3.0, 2.0]),
         "length_measurement": np.array([1.0, 1.0, 2.5, 2.0, 0.9, 1.2, 1.9, 2.2])}
    c = bm.behaviour_curves(d, min_count=2)
    assert set(c) == {*bm.BEHAVIOUR_CURVES, "give_up_short_long"}
    assert c["rest_vs_length"] == {"length_bl": [1.0, 2.0], "decisions": [3, 2],
                                   "p_yield": [pytest.approx(1 / 3), 1.0]}
    assert c["rest_vs_estimate"] == {"length_bl": [1.0, 2.0], "decisions": [2, 3],
                                     "p_yield": [0.5, pytest.approx(2 / 3)]}
    assert c["give_up_vs_estimate"] == {"length_bl": [1.0], "decisions": [2], "p_yield": [0.5]}
    assert bm.yield_curve(d, Decision.CONTACT, "length", 2) == {"length_bl": [2.0], "decisions": [2],
                                                                "p_yield": [1.0]}


def test_behaviour_payload_has_its_three_panels(run):
    _, _, data = run
    b = data["behaviour"]
    assert (b["setting"], b["robots"], b["trials"], b["min_bin_decisions"]) == ("growing", 3, 3, 5)
    for name in bm.BEHAVIOUR_CURVES:   # panels (a) and (b)
        assert set(b[name]) == {"adaptive"}
        cur = b[name]["adaptive"]
        assert cur["length_bl"] and len(cur["length_bl"]) == len(cur["decisions"]) == len(cur["p_yield"])
        assert all(n >= 5 for n in cur["decisions"])
        assert all(np.isfinite(p) and 0.0 <= p <= 1.0 for p in cur["p_yield"])
    assert set(b["gini_per_hour"]) == {"adaptive", bc.HEADROOM_POLICY}   # panel (c)
    for g in b["gini_per_hour"].values():
        assert g["hour_start_h"] == [0.0] and g["hour_end_h"] == [0.25]
        assert all(np.isfinite(v) and 0.0 <= v <= 1.0 for v in g["mean"])
        assert all(np.isfinite(v) and v >= 0.0 for v in g["ci95"])
    direct = evaluate("adaptive", make_params(n_robots=3), num_trials=3, seed=1000, duration=900.0)
    assert b["gini_per_hour"]["adaptive"]["mean"][0] == pytest.approx(direct.gini_trips_per_hour[:, 0].mean())


def test_gini_series_hours():
    result = evaluate("adaptive", make_params(n_robots=3), num_trials=2, seed=3, duration=5400.0)
    g = bm.gini_series(result)
    assert g["hour_start_h"] == [0.0, 1.0] and g["hour_end_h"] == [1.0, 1.5]
    for h in range(2):
        m, half = mean_ci95(result.gini_trips_per_hour[:, h])
        assert g["mean"][h] == pytest.approx(m) and g["ci95"][h] == pytest.approx(half)


# ---------------------------------------------------------------------------
# command line and learned policies
# ---------------------------------------------------------------------------
def test_missing_or_corrupt_model_is_a_usage_error(tmp_path, capsys):
    out = tmp_path / "out"
    missing = tmp_path / "nope.zip"
    assert cli.main(["benchmark", "--out", str(out), "--model", str(missing), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tunnel-marl: error: --model") and str(missing) in err and "no such file" in err
    assert not out.exists()
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"not a zip at all")
    assert cli.main(["benchmark", "--out", str(out), "--model", str(bad), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tunnel-marl: error: ") and str(bad) in err and "Traceback" not in err
    assert not out.exists()
    assert cli.main(["benchmark", "--out", str(out), "--trials", "0"]) == 2
    assert "--trials" in capsys.readouterr().err


def test_shipped_policy_absent_gives_a_note(tmp_path, monkeypatch):
    monkeypatch.setattr(catalog, "SHIPPED_POLICY", tmp_path / "missing.zip")
    notes: list[str] = []
    labels = [b.label for b in catalog.resolve_policies(shipped=True, note=notes.append)]
    assert labels == list(POLICY_NAMES)
    assert len(notes) == 1 and "no shipped learned policy" in notes[0] and "missing.zip" in notes[0]
    notes.clear()
    catalog.resolve_policies(shipped=False, note=notes.append)
    assert notes == []


def test_a_model_of_another_environment_version_gets_a_note(tmp_path):
    from tunnel_marl._version import ENV_NAME

    shipped = json.loads(catalog.SHIPPED_POLICY.read_text())
    assert shipped["environment"] == ENV_NAME
    old, same = tmp_path / "old.json", tmp_path / "same.json"
    old.write_text(json.dumps({**shipped, "environment": "tunnel_marl_v2"}))
    same.write_text(json.dumps(shipped))
    notes: list[str] = []
    labels = [b.label for b in catalog.resolve_policies([same, old], shipped=False, note=notes.append)]
    assert labels[-2:] == ["learned:same", "learned:old"]
    assert notes == [f"note: --model {catalog.model_source(old)} was trained on tunnel_marl_v2, not on the "
                     f"installed {ENV_NAME}: its rows measure it on {ENV_NAME}"]
    # a zip or a checkpoint directory: the config.json of its run; a copied-out zip records none
    run = tmp_path / "run"
    (run / "ckpt").mkdir(parents=True)
    (run / "model.zip").write_bytes(b"")
    assert catalog.model_environment(run / "model.zip") is None
    (run / "config.json").write_text(json.dumps({"environment": "tunnel_marl_v1"}))
    assert catalog.model_environment(run / "model.zip") == "tunnel_marl_v1"
    assert catalog.model_environment(run / "ckpt") == "tunnel_marl_v1"
    (run / "config.json").write_text("not json")
    assert catalog.model_environment(run / "model.zip") is None


def test_a_zip_saved_by_training_records_its_environment(tmp_path):
    pytest.importorskip("stable_baselines3")
    sb3_contrib = pytest.importorskip("sb3_contrib")
    import tunnel_marl
    from tunnel_marl._version import ENV_NAME
    from tunnel_marl.policies import sb3_model
    from tunnel_marl.policies.load import load_policy
    from tunnel_marl.training.driver import save_model

    model = sb3_contrib.MaskablePPO("MlpPolicy", tunnel_marl.vec_env(num_envs=2), n_steps=16,
                                    batch_size=32, n_epochs=1, seed=0, verbose=0, device="cpu",
                                    policy_kwargs={"net_arch": [8]})
    run = tmp_path / "run"
    run.mkdir()
    save_model(model, run / "model.zip")
    copied = tmp_path / "copied.zip"   # out of its run: no config.json beside it
    copied.write_bytes((run / "model.zip").read_bytes())
    assert sb3_model.saved_environment(copied) == ENV_NAME
    assert catalog.model_environment(copied) == ENV_NAME
    loaded = load_policy(copied)   # the record is plain JSON: the safe load takes it, and keeps it
    assert getattr(loaded.model, sb3_model.ENVIRONMENT_ATTRIBUTE) == ENV_NAME
    # the zip's own record comes before its run's config.json, and an old one gets the note
    setattr(model, sb3_model.ENVIRONMENT_ATTRIBUTE, "tunnel_marl_v2")
    model.save(str(run / "old.zip"))
    (run / "config.json").write_text(json.dumps({"environment": ENV_NAME}))
    assert catalog.model_environment(run / "old.zip") == "tunnel_marl_v2"
    notes: list[str] = []
    catalog.resolve_policies([run / "old.zip"], shipped=False, note=notes.append)
    assert len(notes) == 1 and "trained on tunnel_marl_v2" in notes[0]
    # a zip saved without the project's training, or not a zip, records nothing
    model.__dict__.pop(sb3_model.ENVIRONMENT_ATTRIBUTE)
    model.save(str(copied))
    (tmp_path / "bad.zip").write_bytes(b"not a zip")
    assert sb3_model.saved_environment(copied) is None
    assert sb3_model.saved_environment(tmp_path / "bad.zip") is None
    assert catalog.model_environment(copied) is None


def test_model_and_shipped_policy_add_records(tmp_path, monkeypatch, capsys):
    pytest.importorskip("stable_baselines3")
    sb3_contrib = pytest.importorskip("sb3_contrib")
    import tunnel_marl

    venv = tunnel_marl.vec_env(num_envs=2)
    model = sb3_contrib.MaskablePPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0,
                                    verbose=0, device="cpu", policy_kwargs={"net_arch": [16]})
    model.learn(total_timesteps=96)
    path = tmp_path / "models" / "tiny.zip"
    path.parent.mkdir()
    model.save(str(path))
    shipped = tmp_path / "data" / "shipped_policy.zip"   # the same model as the shipped one
    shipped.parent.mkdir()
    shipped.write_bytes(path.read_bytes())

    monkeypatch.setattr(catalog, "SHIPPED_POLICY", shipped)
    monkeypatch.setattr(cli.BenchmarkConfig, "quick_config",
                        classmethod(lambda cls, **kw: cls(**{**TINY.__dict__, "quick": True, **kw})))
    monkeypatch.chdir(tmp_path)   # outside the repository: paths are named from here
    out = tmp_path / "out"
    assert cli.main(["benchmark", "--quick", "--out", str(out), "--model", str(path), "--no-progress"]) == 0
    stdout = capsys.readouterr().out
    data = json.loads((out / report.JSON_NAME).read_text())
    assert data["config"]["quick"] is True and data["config"]["trials"] == 3
    learned = ["shipped", "learned:tiny"]
    assert [p["policy"] for p in data["policies"]] == [*POLICIES, *learned]
    for label in learned:
        mine = [r for r in data["records"] if r["policy"] == label]
        assert {(r["setting"], r["robots"]) for r in mine} == SETTINGS
        assert all(r["kind"] == "learned" and r["ratio_to_adaptive"] is not None for r in mine)
        assert f"| {label} |" in stdout
        assert data["behaviour"]["rest_vs_estimate"][label]["length_bl"]
    # the same model under two names acts the same on the same seed
    a = [r["mass_g_mean"] for r in data["records"] if r["policy"] == "shipped"]
    b = [r["mass_g_mean"] for r in data["records"] if r["policy"] == "learned:tiny"]
    assert a == b
    for name in bm.BEHAVIOUR_CURVES:
        assert set(data["behaviour"][name]) == {"adaptive", *learned}
    assert set(data["behaviour"]["gini_per_hour"]) == {"adaptive", bc.HEADROOM_POLICY, *learned}
    assert set(data["behaviour"]["give_up_short_long"]) == {"adaptive", *learned}
    md = (out / report.MD_NAME).read_text()
    assert "| learned:tiny |" in md
    # the shipped policy is named "shipped", a model by its path from the current directory, never an
    # absolute path of this machine
    assert {p["policy"]: p["source"] for p in data["policies"] if p["kind"] == "learned"} == \
        {"shipped": "shipped", "learned:tiny": "models/tiny.zip"}
    assert "* `learned:tiny`: `MLPPolicy(" in md   # run through its compiled export
    assert "from `models/tiny.zip`" in md
    assert "(shipped with the package)" in md
    listed = md[md.index("## Policies"):md.index("Command: ")]   # the command is recorded as typed
    assert str(tmp_path) not in listed and str(tmp_path) not in json.dumps(data["policies"])
    for name in (report.MASS_PNG, report.BEHAVIOUR_PNG):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"


def test_models_are_named_relative_to_the_repository_or_the_current_directory(tmp_path, monkeypatch):
    assert catalog.model_source(catalog.SHIPPED_POLICY) == "shipped"
    assert REPO_ROOT is not None   # the tests run from a checkout
    inside = REPO_ROOT / "docs" / "methods" / "models" / "latent.zip"
    monkeypatch.chdir(tmp_path)
    assert catalog.model_source(inside) == "docs/methods/models/latent.zip"   # whatever the directory
    (tmp_path / "m").mkdir()
    assert catalog.model_source(tmp_path / "m" / "x.zip") == "m/x.zip"
    assert catalog.model_source(Path("m/x.zip")) == "m/x.zip"
    outside = catalog.model_source(tmp_path.parent / "elsewhere" / "y.zip")
    assert outside == "../elsewhere/y.zip" and not Path(outside).is_absolute()
    monkeypatch.chdir(REPO_ROOT / "docs")
    assert shown_path(inside) == "docs/methods/models/latent.zip"   # the repository's path, not docs/'s


def test_cli_help_lists_benchmark(capsys):
    assert cli.main(["benchmark", "--help"]) == 0
    text = capsys.readouterr().out
    for flag in ("--out", "--model", "--trials", "--seed", "--robots", "--quick", "--no-progress",
                 "--no-shipped", "--fixed-lengths", "--no-headroom", "--headroom-seed", "--headroom-trials"):
        assert flag in text
    assert "0-99" in text


def test_benchmark_module_paths():
    shipped = Path(tunnel_marl.__file__).resolve().parent / "data" / "shipped_policy.json"
    assert catalog.SHIPPED_POLICY == shipped


def test_model_labels_name_generic_run_files_after_their_directory():
    assert catalog.model_label(Path("runs/mppo/model.zip")) == "mppo"
    assert catalog.model_label(Path("runs/rppo/best.zip")) == "rppo"
    assert catalog.model_label(Path("runs/x/policy_a.zip")) == "policy_a"


def test_every_controller_of_the_registry_has_a_label_and_a_colour():
    from tunnel_marl.evaluation import plotting

    assert list(plotting.POLICY_LABELS) == list(plotting.POLICY_COLORS) == list(POLICY_NAMES)
    assert plotting.POLICY_LABELS["adaptive"] == "Adaptive"
    assert plotting.POLICY_COLORS["adaptive"] == "tab:red"
    assert plotting.policy_label("a_new_rule") == "A new rule"   # a controller the table does not know:
    assert plotting.policy_color("a_new_rule") == plotting.DEFAULT_COLOR   # drawn, in the default colour
    assert len(set(plotting.POLICY_COLORS.values())) == len(POLICY_NAMES)   # the table's are distinct


def test_give_up_by_estimate_counts_contact_decisions_by_their_estimate():
    from tunnel_marl.model.spaces import Action, Decision

    C, E, Y, G = int(Decision.CONTACT), int(Decision.ENTER), int(Action.YIELD), int(Action.GO)
    log = {"kind": np.array([C, C, C, C, E, C, C]),
           "action": np.array([Y, Y, G, G, Y, G, Y]),
           "length_measurement": np.array([1.0, 3.9, 2.0, 8.0, 2.0, 12.0, 4.0])}
    r = bm.give_up_by_estimate(log)
    assert (r["n_short"], r["p_short"]) == (3, pytest.approx(2 / 3))   # 1.0, 3.9, 2.0 (4.0 is not short)
    assert (r["n_long"], r["p_long"]) == (2, 0.0)
    assert r["drop"] == pytest.approx(2 / 3)
    none = bm.give_up_by_estimate({k: v[4:5] for k, v in log.items()})
    assert none["p_short"] is None and none["drop"] is None


def test_behaviour_figure_gives_one_colour_and_one_legend_entry_per_method() -> None:
    from tunnel_marl.evaluation import benchmark_report as rep

    assert rep.policy_family("learned:es_index-s12") == "es_index"
    assert rep.policy_family("adaptive") == "adaptive" and rep.policy_family("learned:m-s1x") == "m-s1x"
    payload = {"policies": [{"policy": p, "kind": "learned"} for p in
                            ("learned:a-s0", "learned:a-s1", "learned:b-s0")]}
    colors = rep._colors(payload)
    assert colors["learned:a-s0"] == colors["learned:a-s1"] != colors["learned:b-s0"]
    names = rep._legend_labels(["adaptive", "learned:a-s0", "learned:a-s1", "learned:b-s0"])
    assert names == {"adaptive": "adaptive", "learned:a-s0": "a (2 models)", "learned:a-s1": "_nolegend_",
                     "learned:b-s0": "b"}
