"""Experiment scripts run end to end on a tiny budget (CleanRL-style smoke tests)."""

from __future__ import annotations

import dataclasses
import json

import pytest


def test_calibrate_quick_scores_every_finding(tmp_path):
    from tunnel_marl.experiments import calibrate

    report = calibrate.main(calibrate.Config.quick(out=str(tmp_path / "cal")))
    saved = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert len(saved["candidates"]) == calibrate.Config.quick().candidates
    for cand in saved["candidates"]:
        assert set(cand["losses"]) == set(calibrate.WEIGHTS)
        assert all(v >= 0.0 for v in cand["losses"].values())
        assert cand["score"] == pytest.approx(calibrate.score(cand["losses"]))
        # every searched parameter stayed inside its plausible range
        for name, (lo, hi, _) in calibrate.MODEL_RANGES.items():
            value = cand["model"]["speed_in" if name == "speed" else name]
            assert lo <= value <= hi
    assert saved["best"]["score"] == min(c["score"] for c in saved["candidates"])
    assert report["best"]["score"] == saved["best"]["score"]
    assert {"rate_2bl_pr0", "rate_8bl_pr0.8"} <= set(saved["best"]["measured"])

    # a refining search starts from the best candidates of the first
    refine = dataclasses.replace(calibrate.Config.quick(out=str(tmp_path / "refine")),
                                 start_from=(str(tmp_path / "cal" / "calibration.json"),), start_top=1)
    first = calibrate.main(refine)["candidates"][0]
    assert first["model"] == pytest.approx(saved["best"]["model"])
    assert first["adaptive"] == pytest.approx(saved["best"]["adaptive"])

    # validate re-scores the best candidate on another seed with all seven findings
    val = calibrate.validate([str(tmp_path / "cal" / "calibration.json")], top=1, trials=3, seed=5,
                             out=str(tmp_path / "val"), progress=False, hours=0.5, sweep_trials=2,
                             sweep_hours=0.1)
    (entry,) = json.loads((tmp_path / "val" / "validation.json").read_text())["finalists"]
    assert entry["number"] == saved["best"]["number"] and entry == json.loads(json.dumps(val["finalists"][0]))
    assert [f["id"] for f in entry["findings"]] == list(range(1, 8))
    assert entry["holds"] == sum(f["holds"] for f in entry["findings"])


def test_calibrate_sweep_loss_and_bad_inputs(tmp_path):
    from tunnel_marl.experiments import calibrate

    pays_short = {"rate_2bl_pr0": 100.0, "rate_2bl_pr0.8": 110.0,
                  "rate_8bl_pr0": 100.0, "rate_8bl_pr0.8": 90.0}
    assert calibrate.sweep_loss(pays_short) == 0.0
    never_pays = dict(pays_short, **{"rate_2bl_pr0.8": 95.0})
    assert calibrate.sweep_loss(never_pays) == pytest.approx((0.03 + 0.05) / 0.05)
    bad = tmp_path / "calibration.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not a readable calibration.json"):
        calibrate.finalists([str(bad)], 3)
    with pytest.raises(ValueError, match="not a readable calibration.json"):
        calibrate.finalists([str(tmp_path / "missing.json")], 3)


def test_sensitivity_quick_table_from_data(tmp_path):
    from tunnel_marl import make_params
    from tunnel_marl.evaluation.evaluate import evaluate
    from tunnel_marl.experiments import sensitivity

    cfg = sensitivity.Config.quick(out=str(tmp_path / "sens"))
    data = sensitivity.main(cfg)
    saved = json.loads((tmp_path / "sens" / "sensitivity.json").read_text())
    assert saved["rows"] == data["rows"]
    labels = [v[0] for v in sensitivity.variants(cfg)]
    assert [r["variant"] for r in saved["rows"]] == labels
    table = (tmp_path / "sens" / "sensitivity.md").read_text()
    for row in saved["rows"]:
        line = next(ln for ln in table.splitlines() if ln.startswith(f"| {row['variant']} |"))
        assert f"{row['measured']['mass_adaptive_g']:.0f}" in line
    # the baseline row is what an independent evaluation gives
    params = make_params(n_robots=cfg.robots, trial_duration=cfg.hours * 3600.0)
    active = evaluate("active", params, num_trials=cfg.trials, seed=cfg.seed, record_every=300.0)
    assert saved["rows"][0]["measured"]["mass_active_g"] == pytest.approx(float(active.mass_g.mean()))
    assert (tmp_path / "sens" / "sensitivity.png").stat().st_size > 0


def test_sensitivity_varies_the_collision_losses_when_the_model_has_them():
    from tunnel_marl.experiments import sensitivity

    plain = sensitivity.Config(params={"drop_prob": 0.0, "speed_spread": 0.0})
    labels = [v[0] for v in sensitivity.variants(plain)]
    assert "no pellet loss" not in labels and "identical robots" not in labels
    lossy = sensitivity.Config(params={"drop_prob": 0.3, "speed_spread": 0.1})
    by_label = {v[0]: v[1] for v in sensitivity.variants(lossy)}
    assert by_label["no pellet loss"] == {"drop_prob": 0.0}
    assert by_label["pellet loss x2"] == {"drop_prob": 0.6}
    assert by_label["identical robots"] == {"speed_spread": 0.0}


def test_calibrate_rescale_runs_the_model_faster_within_its_ranges(tmp_path):
    from tunnel_marl.experiments import calibrate

    base = {"model": {"dig_time": 21.0, "exit_face_time": 3.7, "dump_time": 22.0, "exit_home_time": 6.4,
                      "turn_time": 5.0, "contact_time": 2.9, "speed_in": 0.1, "speed_out": 0.1,
                      "load_mean": 16.0},
            "adaptive": {"eta": 0.88, "xi": 0.007}}
    fast = calibrate.rescaled(base["model"], 2.0, 30.0)
    assert fast["dig_time"] == pytest.approx(10.5) and fast["dump_time"] == pytest.approx(11.0)
    assert fast["turn_time"] == pytest.approx(2.5) and fast["speed_in"] == pytest.approx(0.2)
    # no maneuver shorter than its plausible range
    assert fast["exit_face_time"] == calibrate.MODEL_RANGES["exit_face_time"][0] == 3.0
    assert fast["contact_time"] == 2.0 and fast["exit_home_time"] == 5.0
    assert fast["load_mean"] == 30.0
    assert calibrate.rescaled(base["model"], 1.0, 16.0) == pytest.approx(base["model"])

    path = tmp_path / "base.json"
    path.write_text(json.dumps(base))
    report = calibrate.rescale(str(path), [1.0, 2.0], [16.0], trials=2, seed=3, out=str(tmp_path / "r"),
                               workers=1, progress=False, hours=0.2)
    saved = json.loads((tmp_path / "r" / "rescale.json").read_text())
    assert saved == json.loads(json.dumps(report))
    assert [(c["scale"], c["load_mean"]) for c in saved["cells"]] == [(1.0, 16.0), (2.0, 16.0)]
    slow, quick = (c["findings"][0]["numbers"] for c in saved["cells"])
    assert quick["adaptive"][0] > 1.3 * slow["adaptive"][0]     # twice as fast digs more in the same time
    assert [f["id"] for f in saved["cells"][0]["findings"]] == list(range(1, 7))
    assert saved["cells"][1]["model"]["dig_time"] == pytest.approx(10.5)
    # the rescale file names its base, so it can be the base of the next run
    again = calibrate.rescale(str(tmp_path / "r" / "rescale.json"), [1.0], [16.0], trials=2, seed=3,
                              out=str(tmp_path / "r2"), workers=1, progress=False, hours=0.2)
    assert again["cells"][0]["findings"] == saved["cells"][0]["findings"]

    with pytest.raises(ValueError, match="outside the searched range"):
        calibrate.rescale(str(path), [1.0], [80.0], trials=2, out=str(tmp_path / "bad"), progress=False)
    with pytest.raises(ValueError, match="positive number"):
        calibrate.rescale(str(path), [0.0], [16.0], trials=2, out=str(tmp_path / "bad"), progress=False)
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable base parameter file"):
        calibrate.rescale(str(tmp_path / "broken.json"), [1.0], [16.0], trials=2, progress=False)
    assert not (tmp_path / "bad").exists()


def test_calibrate_subcommands_reject_bad_arguments_with_a_message(tmp_path, capsys):
    from tunnel_marl.experiments import calibrate

    base = tmp_path / "base.json"
    base.write_text(json.dumps({"model": {"load_mean": 16.0}}))
    for argv, message in [([str(base), "--load", "80"], "outside the searched range"),
                          ([str(base), "--trials", "1"], "--trials must be >= 2"),
                          ([str(tmp_path / "missing.json")], "not a readable base parameter file")]:
        with pytest.raises(SystemExit) as exc:
            calibrate.run_rescale(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        calibrate.run_validate([str(tmp_path / "missing.json")])
    assert "not a readable calibration.json" in capsys.readouterr().err


def _square(x: int) -> int:
    return x * x


def test_map_in_processes_keeps_the_order_of_the_items():
    from tunnel_marl.experiments import common

    items = list(range(7))
    serial = common.map_in_processes(_square, items, 1, "squares", progress=False)
    pooled = common.map_in_processes(_square, items, 2, "squares", progress=False)
    assert serial == pooled == [x * x for x in items]
    assert common.map_in_processes(_square, [], 2, "squares", progress=False) == []


def test_calibrate_focus_scores_only_the_chosen_findings():
    from tunnel_marl.experiments import calibrate

    losses = {"1_ordering": 1.0, "2_early_alike": 2.0, "3_adaptive_length": 0.0, "4_outside": 3.0,
              "5_contact": 0.0, "6_gini": 0.0, "7_sweep_probe": 0.5}
    assert calibrate.score(losses) == pytest.approx(2 * 1 + 4 + 9 + 0.25)
    assert calibrate.score(losses, (1, 7)) == pytest.approx(2 * 1 + 0.25)
    cfg = calibrate.parse_args(["--focus", "7", "1", "7", "--one-decision-per-contact"])
    assert cfg.focus == (1, 7) and cfg.one_decision_per_contact
    with pytest.raises(SystemExit):
        calibrate.parse_args(["--focus", "8"])


def test_calibrate_quick_search_with_one_decision_per_contact(tmp_path):
    import dataclasses

    from tunnel_marl.experiments import calibrate

    cfg = dataclasses.replace(calibrate.Config.quick(out=str(tmp_path)), focus=(1, 7),
                              one_decision_per_contact=True)
    report = calibrate.main(cfg)
    saved = json.loads((tmp_path / "calibration.json").read_text())
    assert saved["config"]["focus"] == [1, 7]
    for cand in saved["candidates"]:
        assert cand["model"]["one_decision_per_contact"] is True
        assert cand["score"] == pytest.approx(calibrate.score(cand["losses"], (1, 7)))
    assert report["best"]["score"] == min(c["score"] for c in saved["candidates"])


def test_map_in_processes_rejects_a_bad_worker_count():
    from tunnel_marl.experiments import common

    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers must be a positive integer"):
            common.map_in_processes(_square, [1, 2], bad, "squares", progress=False)
