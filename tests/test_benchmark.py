"""`tunnel-marl benchmark` and the decision log of `evaluate`: small configurations only."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

import tunnel_marl
from tunnel_marl import cli
from tunnel_marl.evaluation import benchmark as bm
from tunnel_marl.evaluation.evaluate import DECISION_LOG_FIELDS, evaluate
from tunnel_marl.evaluation.metrics import mean_ci95
from tunnel_marl.model.params import make_params
from tunnel_marl.model.spaces import Action, Decision
from tunnel_marl.util.outputs import MANIFEST_NAME

TINY = bm.BenchmarkConfig(trials=3, duration_s=900.0, generalization_trials=2, min_bin_decisions=5)
SETTINGS = {("growing", 3), ("growing", 2), ("growing", 5), ("growing", 8), ("fixed_10BL", 3)}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark")
    payload = bm.benchmark(out, TINY, shipped=False, progress=False, note=lambda m: None)
    return out, payload, json.loads((out / bm.JSON_NAME).read_text())


# ---------------------------------------------------------------------------
# records
# ---------------------------------------------------------------------------
def test_json_records_match_a_direct_evaluate(run):
    _, _, data = run
    assert data["config"]["trials"] == 3 and data["config"]["seed"] == 1000
    assert data["config"]["params"]["n_robots"] == 3 and data["config"]["duration_s"] == 900.0
    records = data["records"]
    assert {r["policy"] for r in records} == set(bm.SCRIPTED)
    for r in records:
        assert set(bm.RECORD_KEYS) <= set(r), set(bm.RECORD_KEYS) - set(r)
    checked = 0
    for r in records:
        if r["policy"] not in ("reversal", "lorenz") or r["robots"] not in (3, 8):
            continue
        direct = evaluate(r["policy"], make_params(n_robots=r["robots"], fixed_length=r["fixed_length_bl"]),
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
    assert checked == 6   # 2 policies x (main, 8 robots, fixed tunnel)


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
            {"policy": "active", "setting": "fixed_10BL", "robots": 3, "mass_g_mean": 100.0}]
    assert [r["ratio_to_adaptive"] for r in bm.add_ratios(recs)] == [1.0, 0.5, 1.0, 2.0, None]


def test_generalization_records(run):
    _, payload, data = run
    records = data["records"]
    for name in bm.SCRIPTED:
        mine = [r for r in records if r["policy"] == name]
        assert {(r["setting"], r["robots"]) for r in mine} == SETTINGS
        for r in mine:
            assert r["main"] == ((r["setting"], r["robots"]) == ("growing", 3))
            assert r["trials"] == (3 if r["main"] else 2)
            if r["setting"] == "fixed_10BL":
                assert r["fixed_length_bl"] == 10.0 and r["tunnel_length_bl_mean"] == 10.0
            else:
                assert r["fixed_length_bl"] is None and r["tunnel_length_bl_mean"] < 10.0
    assert set(data["mass_vs_time"]) == set(bm.SCRIPTED)
    assert set(data["behaviour"]) == {"adaptive"}   # no learned policy in this run
    assert data == json.loads(json.dumps(payload, allow_nan=False))


def test_settings_skip_the_main_robot_count():
    s = bm.settings(bm.BenchmarkConfig(robots=5))
    assert [(x.name, x.robots, x.main) for x in s] == [
        ("growing", 5, True), ("growing", 2, False), ("growing", 8, False), ("fixed_10BL", 5, False)]
    q = bm.BenchmarkConfig.quick_config()
    assert (q.trials, q.duration, q.gen_trials, q.seed) == (8, 1800.0, 4, 1000)
    d = bm.BenchmarkConfig()
    assert (d.trials, d.duration, d.gen_trials, d.seed, d.robots) == (200, 10800.0, 200, 1000, 3)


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
    md = (out / bm.MD_NAME).read_text()
    main = {r["policy"]: r for r in data["records"] if r["main"]}
    rows = _table(md, "| policy | mass at 0.25 h")
    assert [row[0] for row in rows] == list(bm.SCRIPTED)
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
                    "fixed 10 BL, 3 robots"]
    where = [("growing", 2), ("growing", 3), ("growing", 5), ("growing", 8), ("fixed_10BL", 3)]
    by_key = {(r["policy"], r["setting"], r["robots"]): r for r in data["records"]}
    for row in gen:
        for cell, (setting, robots) in zip(row[1:], where, strict=True):
            rec = by_key[(row[0], setting, robots)]
            mass, ci, ratio = _shown(cell)
            assert _same(mass, rec["mass_g_mean"]) and _same(ci, rec["mass_g_ci95"])
            assert _same(ratio, rec["ratio_to_adaptive"])


def test_tables_follow_the_records():
    rec = {"policy": "p", "kind": "scripted", "setting": "growing", "main": True, "robots": 3, "trials": 2,
           "duration_s": 1800.0, "mass_g_mean": 1234.5678, "mass_g_ci95": 9.8765,
           "ratio_to_adaptive": 0.98765,
           "fraction_contact_mean": 0.1234, "fraction_contact_ci95": None, "gini_trips_mean": 0.3333,
           "gini_trips_ci95": 0.0444, "trips_per_robot_mean": 42.25, "tunnel_length_bl_mean": 5.125}
    table = bm.main_table([rec])
    assert "| p | 1234.6 ± 9.9 | 0.988 | 0.123 | 0.333 ± 0.044 | 42.2 | 5.12 |" in table
    assert "mass at 0.5 h" in table
    rec2 = {**rec, "mass_g_mean": 999.94, "ratio_to_adaptive": None}
    assert "| p | 999.9 ± 9.9 | - |" in bm.main_table([rec2])
    assert "999.9 ± 9.9 (-)" in bm.generalization_table([rec2])


# ---------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------
def test_files_written_atomically(run, tmp_path, monkeypatch):
    out, payload, _ = run
    for name in (bm.MASS_PNG, bm.BEHAVIOUR_PNG):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (out / name).stat().st_size > 5000
    assert sorted(p.name for p in out.iterdir()) == sorted([bm.JSON_NAME, bm.MD_NAME, bm.MASS_PNG,
                                                            bm.BEHAVIOUR_PNG, MANIFEST_NAME])
    # interrupted while writing: the previous outputs stay whole, no temporary files
    old = tmp_path / "old"
    old.mkdir()
    (old / bm.JSON_NAME).write_text("{}")
    (old / "notes.txt").write_text("mine")

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(bm, "run_benchmark", lambda *a, **k: dict(payload))
    monkeypatch.setattr(bm, "plot_behaviour", boom)
    with pytest.raises(KeyboardInterrupt):
        bm.benchmark(old, TINY, shipped=False, progress=False, note=lambda m: None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]
    assert sorted(p.name for p in old.iterdir()) == [bm.JSON_NAME, "notes.txt"]
    assert (old / bm.JSON_NAME).read_text() == "{}"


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


def test_behaviour_curves():
    d = {"kind": np.array([1, 1, 1, 1, 2, 2, 2, 1], np.int8),
         "action": np.array([1, 0, 0, 1, 1, 1, 0, 1], np.int8),
         "length": np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 3.0, 2.0])}
    c = bm.behaviour_curves(d, min_count=2)
    assert c["entry"] == {"length_bl": [1.0, 2.0], "decisions": [3, 2],
                          "p_yield": [pytest.approx(1 / 3), 1.0]}
    assert c["contact"] == {"length_bl": [2.0], "decisions": [2], "p_yield": [1.0]}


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
    monkeypatch.setattr(bm, "SHIPPED_POLICY", tmp_path / "missing.zip")
    notes: list[str] = []
    labels = [b.label for b in bm.resolve_policies(shipped=True, note=notes.append)]
    assert labels == list(bm.SCRIPTED)
    assert len(notes) == 1 and "no shipped learned policy" in notes[0] and "missing.zip" in notes[0]
    notes.clear()
    bm.resolve_policies(shipped=False, note=notes.append)
    assert notes == []


def test_model_and_shipped_policy_add_records(tmp_path, monkeypatch, capsys):
    pytest.importorskip("stable_baselines3")
    sb3_contrib = pytest.importorskip("sb3_contrib")
    import tunnel_marl

    venv = tunnel_marl.vec_env(num_envs=2)
    model = sb3_contrib.MaskablePPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0,
                                    verbose=0, device="cpu", policy_kwargs={"net_arch": [16]})
    model.learn(total_timesteps=96)
    path = tmp_path / "tiny.zip"
    model.save(str(path))

    monkeypatch.setattr(bm, "SHIPPED_POLICY", path)
    monkeypatch.setattr(bm.BenchmarkConfig, "quick_config",
                        classmethod(lambda cls, **kw: cls(**{**TINY.__dict__, "quick": True, **kw})))
    out = tmp_path / "out"
    assert cli.main(["benchmark", "--quick", "--out", str(out), "--model", str(path), "--no-progress"]) == 0
    stdout = capsys.readouterr().out
    data = json.loads((out / bm.JSON_NAME).read_text())
    assert data["config"]["quick"] is True and data["config"]["trials"] == 3
    learned = ["shipped", "learned:tiny"]
    assert [p["policy"] for p in data["policies"]] == [*bm.SCRIPTED, *learned]
    for label in learned:
        mine = [r for r in data["records"] if r["policy"] == label]
        assert {(r["setting"], r["robots"]) for r in mine} == SETTINGS
        assert all(r["kind"] == "learned" and r["ratio_to_adaptive"] is not None for r in mine)
        assert f"| {label} |" in stdout
        assert data["behaviour"][label]["entry"]["length_bl"]
    # the same model under two names acts the same on the same seed
    a = [r["mass_g_mean"] for r in data["records"] if r["policy"] == "shipped"]
    b = [r["mass_g_mean"] for r in data["records"] if r["policy"] == "learned:tiny"]
    assert a == b
    assert set(data["behaviour"]) == {"adaptive", *learned}
    md = (out / bm.MD_NAME).read_text()
    assert "| learned:tiny |" in md and str(path) in md
    for name in (bm.MASS_PNG, bm.BEHAVIOUR_PNG):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"


def test_cli_help_lists_benchmark(capsys):
    assert cli.main(["benchmark", "--help"]) == 0
    text = capsys.readouterr().out
    for flag in ("--out", "--model", "--trials", "--seed", "--robots", "--quick", "--no-progress",
                 "--no-shipped"):
        assert flag in text
    assert "0-99" in text


def test_benchmark_module_paths():
    assert bm.SHIPPED_POLICY == Path(tunnel_marl.__file__).resolve().parent / "data" / "shipped_policy.zip"


def test_model_labels_name_generic_run_files_after_their_directory():
    assert bm.model_label(Path("runs/mppo/model.zip")) == "mppo"
    assert bm.model_label(Path("runs/rppo/best.zip")) == "rppo"
    assert bm.model_label(Path("runs/x/policy_a.zip")) == "policy_a"
