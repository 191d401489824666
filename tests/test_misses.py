"""The trade-off runs behind the report's explanation of each missed finding."""

from __future__ import annotations

import dataclasses
import json

import pytest

from tunnel_marl import make_params
from tunnel_marl.evaluation import findings
from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.experiments import calibrate, common, misses
from tunnel_marl.experiments import fig3a_reversal_sweep as fig3a
from tunnel_marl.reproduce import _why_the_misses


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("misses")
    cfg = misses.Config.quick(out=str(out))
    return cfg, out, misses.main(cfg)


def test_quick_run_writes_table_and_explanations_from_the_rows(quick_run):
    cfg, out, data = quick_run
    saved = json.loads((out / misses.DATA).read_text())
    assert saved["rows"] == json.loads(json.dumps(common.jsonable(data["rows"])))
    assert [r["variant"] for r in saved["rows"]] == [v.label for v in misses.variants(cfg)]
    table = (out / misses.TABLE).read_text()
    assert table == data["table"]
    for row in data["rows"]:
        line = next(ln for ln in table.splitlines() if ln.startswith(f"| {row['variant']} |"))
        assert f"{row['measured']['mass_adaptive_g']:.0f}" in line
        held = ", ".join(str(f) for f, h in sorted(row["holds"].items()) if h) or "none"
        assert line.endswith(f"| {held} |")
    why = {int(f): text for f, text in data["explanations"].items()}   # JSON keys are strings
    assert why == misses.explain(data["rows"])
    missed = [int(f) for f, h in data["rows"][0]["holds"].items() if not h]
    assert sorted(why) == sorted(missed)
    for fid in missed:
        assert f"- **Finding {fid}.** {why[fid]}" in table
    assert (out / misses.FIGURE).stat().st_size > 0


def test_defaults_row_is_an_independent_evaluation(quick_run):
    cfg, _, data = quick_run
    common.clear_cache()
    params = make_params(n_robots=cfg.robots, trial_duration=cfg.hours * 3600.0)
    results = {p: evaluate(p, params, num_trials=cfg.trials, seed=cfg.seed, record_every=300.0)
               for p in calibrate.PROTOCOLS}
    row = data["rows"][0]
    assert row["measured"]["mass_reversal_g"] == pytest.approx(float(results["reversal"].mass_g.mean()))
    expected = {m.finding.id: m.holds for m in findings.protocol_findings(results)}
    assert {int(f): h for f, h in row["holds"].items() if f != "7"} == expected
    sweep_cfg = fig3a.Config(seed=cfg.seed, trials=cfg.sweep_trials, hours=cfg.sweep_hours,
                             lengths=cfg.sweep_lengths, p_grid=cfg.sweep_p, progress=False)
    f7 = findings.finding_7(*fig3a.run_sweep(sweep_cfg))
    assert row["holds"]["7"] == f7.holds
    assert list(row["measured"]["best_p_reverse"].values()) == f7.numbers["best_p_reverse"].tolist()


def test_rows_do_not_depend_on_the_number_of_workers(quick_run, tmp_path):
    cfg, _, data = quick_run
    chosen = misses.variants(cfg)[:2]
    pooled = misses.measure_all(dataclasses.replace(cfg, workers=2, progress=False), chosen)
    assert json.loads(json.dumps(common.jsonable(pooled))) == data["rows"][:2]


def test_variants_move_the_defaults_as_labelled():
    cfg = misses.Config()
    base = make_params()
    by_label = {v.label: v for v in misses.variants(cfg)}
    assert by_label["defaults"].model == {} and by_label["defaults"].aims_at is None
    home = by_label["home maneuvers x5"].model
    assert home == {"dump_time": pytest.approx(5 * base.dump_time),
                    "exit_home_time": pytest.approx(5 * base.exit_home_time)}
    slow = by_label["robots 1.75x slower"].model
    assert slow["speed_in"] == pytest.approx(base.speed_in / 1.75)
    assert slow["dig_time"] == pytest.approx(min(base.dig_time * 1.75, calibrate.MODEL_RANGES["dig_time"][1]))
    assert "load_mean" not in slow                      # the same load per trip
    assert by_label["no push at the face"].model == {"face_push": 0.0}
    assert by_label["asked after every failed attempt"].model == {"one_decision_per_contact": False}
    assert by_label["Adaptive rests x2"].model == {"rest_time": pytest.approx(2 * base.rest_time)}
    assert {v.aims_at for v in by_label.values()} == {None, 2, 4, 5, 7}
    assert all(v.sweep for v in by_label.values() if v.aims_at in (None, 7))


def _row(label, aims_at, holds, departs=""):
    return {"variant": label, "aims_at": aims_at, "holds": holds, "departs": departs}


def test_explain_names_what_each_variant_gains_and_loses():
    rows = [_row("defaults", None, {1: True, 2: False, 3: True, 7: False}),
            _row("fast", 2, {1: True, 2: True, 3: False}),
            _row("cheap", 7, {1: False, 2: False, 3: True, 7: True}),
            _row("free", 7, {1: True, 2: False, 3: True, 7: True})]
    why = misses.explain(rows)
    assert sorted(why) == [2, 7]                          # only what the defaults miss
    assert "fast: finding 2 holds, and it loses finding 3" in why[2]
    assert why[2].endswith("every finding the defaults hold: no variant.")
    assert "cheap: finding 7 holds, and it loses finding 1" in why[7]
    assert "free: finding 7 holds, and it keeps every finding the defaults hold" in why[7]
    assert why[7].endswith("every finding the defaults hold: free.")
    assert "fast" not in why[7]                           # it neither aims at 7 nor measures it
    rows[0]["holds"][2] = True
    assert 2 not in misses.explain(rows)
    rows[0]["holds"][2] = False
    rows[3]["departs"] = "T_r = 120 s, where the paper's robots rest 1 minute"
    assert misses.explain(rows)[7].endswith(
        "every finding the defaults hold: free (T_r = 120 s, where the paper's robots rest 1 minute).")


def test_report_lists_the_explanations_of_the_missed_findings_only():
    report = {"findings": [{"id": 1, "holds": True}, {"id": 7, "holds": False}, {"id": 8, "holds": None}],
              "scripts": [{"script": "fig6_excavation", "label": "Fig. 6"},
                          {"script": "misses", "label": "Why the misses",
                           "explanations": {"1": "one", "7": "seven | costs", "8": "eight"}}]}
    lines = _why_the_misses(report)
    assert lines[-1] == "- **Finding 7.** seven \\| costs"
    assert not any("one" in ln or "eight" in ln for ln in lines)
    assert _why_the_misses({"findings": [{"id": 7, "holds": True}], "scripts": report["scripts"]}) == []


@pytest.mark.parametrize("change, message", [
    ({"sweep_lengths": (2.0, 4.0, 8.0)}, "sweep_lengths needs >= 4 lengths"),
    ({"sweep_p": (0.5,)}, "sweep_p needs >= 2"),
    ({"sweep_p": (0.0, 1.5)}, "sweep_p must hold probabilities"),
    ({"trials": 0}, "trials must be a positive integer"),
    ({"sweep_trials": 0}, "sweep_trials must be a positive integer"),
    ({"slower": 0.0}, "slower must be a positive number"),
    ({"workers": 0}, "workers must be a positive integer"),
])
def test_bad_config_is_a_clear_error(tmp_path, change, message):
    cfg = dataclasses.replace(misses.Config.quick(out=str(tmp_path)), **change)
    with pytest.raises(ValueError, match=message):
        misses.main(cfg)
    assert not (tmp_path / misses.DATA).exists()
