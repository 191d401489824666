"""Experiment scripts run end to end on a tiny budget (CleanRL-style smoke tests)."""

from __future__ import annotations

import dataclasses
import json
import runpy
import sys
from pathlib import Path

import pytest


def test_calibration_names_the_defaults_its_first_candidate_clips(monkeypatch):
    from tunnel_marl.experiments import calibrate as C
    from tunnel_marl.policies import Adaptive

    # every default lies in its searched range: the first candidate is the defaults themselves
    assert C.defaults_outside_ranges() == "" and C.defaults_as_values()["xi"] == Adaptive().xi
    lo, hi = 2 * Adaptive().xi, 0.2   # a range that starts above the default xi clips it
    monkeypatch.setitem(C.POLICY_RANGES, "xi", (lo, hi, True))
    note = C.defaults_outside_ranges()
    assert f"xi = {Adaptive().xi:g} (searched {lo:g}-{hi:g}; the candidate takes {lo:g})" in note
    assert C.defaults_as_values()["xi"] == lo


def test_calibrate_search_scores_every_finding_and_resumes(tmp_path):
    from tunnel_marl._version import provenance
    from tunnel_marl.experiments import calibrate as C

    out = tmp_path / "cal"
    quick = dataclasses.replace(C.QUICK, candidates=2)
    summary = C.search(str(out), quick, workers=1, progress=False)
    records = C.scored(out)
    assert summary["scored"] == len(records) == 2
    for rec in records.values():
        assert set(rec["losses"]) == set(C.WEIGHTS)
        assert sorted(rec["values"]) == [str(k) for k in range(1, 9)]   # all eight findings measured
        assert set(rec["holds"]) <= set(range(1, 9))
        assert rec["score"] == pytest.approx(C.score(rec["losses"]))
        for name, (lo, hi, _) in C.MODEL_RANGES.items():   # inside the plausible ranges
            assert lo <= rec["model"]["speed_in" if name == "speed" else name] <= hi
    # the first candidate is the current defaults
    assert records[0]["model"] == pytest.approx(C.split(C.defaults_as_values())[0])
    saved = json.loads((out / "calibration.json").read_text())
    assert {k: saved[k] for k in provenance()} == provenance()
    assert saved["best"][0]["score"] == min(r["score"] for r in records.values())
    counts = {str(k): sum(k in r["holds"] for r in records.values()) for k in range(1, 9)}
    assert saved["holds_count"] == counts

    # a search is resumed: the scored candidates are kept, only the missing ones run
    before = {n: r["score"] for n, r in records.items()}
    C.search(str(out), dataclasses.replace(quick, candidates=3), workers=1, progress=False)
    after = C.scored(out)
    assert len(after) == 3 and {n: after[n]["score"] for n in before} == before
    # a cut last line (an interrupted write) is skipped, not fatal
    with open(out / "candidates-0.jsonl", "a") as f:
        f.write('{"number": 99, "sco')
    assert len(C.scored(out)) == 3

    # a search kept without its journal (search.json and candidates.jsonl.gz, as docs/calibration
    # keeps it) resumes: its candidates are replayed into a new journal, the new ones numbered after
    kept = tmp_path / "kept"
    kept.mkdir()
    for name in (C.SETTINGS, "candidates.jsonl.gz"):
        (kept / name).write_bytes((out / name).read_bytes())
    C.search(str(kept), dataclasses.replace(quick, candidates=4), workers=1, progress=False)
    extended = C.scored(kept)
    assert sorted(extended) == [0, 1, 2, 3]
    assert {n: extended[n]["score"] for n in after} == {n: r["score"] for n, r in after.items()}
    import optuna
    study = optuna.load_study(study_name="calibration", storage=C._storage(kept))
    complete = {t.number: t for t in study.get_trials() if t.state == optuna.trial.TrialState.COMPLETE}
    assert sorted(complete) == [0, 1, 2, 3]
    assert complete[1].value == after[1]["score"]
    assert C.split(complete[1].params)[0] == pytest.approx(after[1]["model"])
    assert json.loads((kept / "calibration.json").read_text())["scored"] == 4

    # a search started from an earlier one scores the defaults, then the earlier best candidate
    refine = dataclasses.replace(quick, candidates=2, seed=2, start_from=(str(out),), start_top=1)
    C.search(str(tmp_path / "refine"), refine, workers=1, progress=False)
    best = min(after.values(), key=lambda r: C.score(C.current_losses(r)))
    first_two = C.scored(tmp_path / "refine")
    assert first_two[0]["model"] == pytest.approx(records[0]["model"])   # (the same point is not re-run)
    assert any(first_two[n]["model"] == pytest.approx(best["model"]) for n in (0, 1))

    # other settings in the same directory, or a directory that holds something else: refused
    with pytest.raises(ValueError, match="other settings"):
        C.search(str(out), dataclasses.replace(quick, seed=1), workers=1, progress=False)
    stored = json.loads((out / C.SETTINGS).read_text())   # scored on another model version: refused
    assert stored["env_version"] == provenance()["env_version"]
    (out / C.SETTINGS).write_text(json.dumps({**stored, "env_version": stored["env_version"] - 1}))
    with pytest.raises(ValueError, match=f"scored on tunnel_marl_v{stored['env_version'] - 1}, not on"):
        C.search(str(out), dataclasses.replace(quick, candidates=5), workers=1, progress=False)
    (out / C.SETTINGS).write_text(json.dumps(stored))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds no calibration search"):
        C.search(str(tmp_path / "other"), quick, workers=1, progress=False)

    # validate re-scores the best candidate on another seed, all eight findings; a validation.json
    # it did not write is kept aside, as by every command that writes a result directory
    fid = dataclasses.replace(quick.fidelity, trials=3)
    (tmp_path / "val").mkdir()
    (tmp_path / "val" / "validation.json").write_text("mine")
    val = C.validate([str(out)], top=1, seed=5, out=str(tmp_path / "val"), progress=False, fidelity=fid)
    assert (tmp_path / "val" / "validation.kept.json").read_text() == "mine"
    validation = json.loads((tmp_path / "val" / "validation.json").read_text())
    assert {k: validation[k] for k in provenance()} == provenance()
    (entry,) = validation["finalists"]
    # the best of the search as it stands now (3 candidates; the resumed run may have found a better one)
    current = json.loads((out / "calibration.json").read_text())
    assert entry["number"] == current["best"][0]["number"]
    assert entry == json.loads(json.dumps(val["finalists"][0]))
    assert [f["id"] for f in entry["findings"]] == list(range(1, 9))
    assert entry["holds"] == [f["id"] for f in entry["findings"] if f["holds"]]
    assert validation["xi"] is None and entry["adaptive"] == current["best"][0]["adaptive"]
    # --xi measures every finalist with that Adaptive xi and records it; a wrong one is refused first
    with_xi = C.validate([str(out)], top=1, seed=5, out=str(tmp_path / "val-xi"), progress=False,
                         fidelity=fid, xi=0.0123)
    assert with_xi["xi"] == 0.0123 and with_xi["finalists"][0]["adaptive"]["xi"] == 0.0123
    assert {k: v for k, v in with_xi["finalists"][0]["adaptive"].items() if k != "xi"} == \
        {k: v for k, v in entry["adaptive"].items() if k != "xi"}
    with pytest.raises(ValueError, match=r"xi must be in \[0, 1\], got 1.5"):
        C.validate([str(out)], top=1, seed=5, out=str(tmp_path / "val-bad"), progress=False, xi=1.5)
    assert not (tmp_path / "val-bad").exists()


def test_calibrate_losses_and_bad_inputs(tmp_path, capsys):
    from tunnel_marl.experiments import calibrate as C

    assert C.score({k: 0.0 for k in C.WEIGHTS}) == 0.0
    nan = dict.fromkeys(C.WEIGHTS, 0.0) | {"8_traces": float("nan")}
    assert C.score(nan) == C.WEIGHTS["8_traces"] * C.UNMEASURED_LOSS
    bad = tmp_path / "calibration.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not a readable calibration.json"):
        C.finalists([str(bad)], 3)
    with pytest.raises(ValueError, match="not a readable calibration.json"):
        C.finalists([str(tmp_path / "missing.json")], 3)
    for argv in (["search", "--candidates", "0"], ["search", "--sweep-hours", "9"], ["nothing"]):
        with pytest.raises(SystemExit) as exc:
            C.main(argv)
        assert exc.value.code == 2
    with pytest.raises(SystemExit):
        C.main(["summarize", str(tmp_path)])
    assert "holds no calibration search" in capsys.readouterr().err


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


def _square(x: int) -> int:
    return x * x


def test_map_in_processes_keeps_the_order_of_the_items():
    from tunnel_marl.experiments import common

    items = list(range(7))
    serial = common.map_in_processes(_square, items, 1, "squares", progress=False)
    pooled = common.map_in_processes(_square, items, 2, "squares", progress=False)
    assert serial == pooled == [x * x for x in items]
    assert common.map_in_processes(_square, [], 2, "squares", progress=False) == []


def test_map_in_processes_rejects_a_bad_worker_count():
    from tunnel_marl.experiments import common

    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers must be a positive integer"):
            common.map_in_processes(_square, [1, 2], bad, "squares", progress=False)


ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p for p in (ROOT / "experiments").glob("*.py") if "common.run_main(" in p.read_text())
"""Every script of experiments/ that runs through ``common.run_main`` (the figure scripts and the
studies beside them)."""


def bad_script_inputs(tmp_path: Path, script: Path) -> dict[str, tuple[list[str], str]]:
    """name -> (flags, the flag the message must name)."""
    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory\n")
    fields = {f.name for f in dataclasses.fields(runpy.run_path(str(script))["Config"])}
    cases = {"current directory": (["--out", "."], "--out"), "a file": (["--out", str(a_file)], "--out"),
             "under a file": (["--out", str(a_file / "B")], "--out"), "empty": (["--out", ""], "--out"),
             "negative seed": (["--seed", "-1"], "--seed"), "no trials": (["--trials", "0"], "--trials"),
             "negative hours": (["--hours", "-1"], "--hours"), "no robots": (["--robots", "0"], "--robots")}
    if "params" in fields:
        cases["unknown parameter"] = (["--param", "no_such_param=1"], "no_such_param")
    if "seeds" in fields:   # several training seeds instead of one
        cases["negative seed"] = (["--seeds", "0", "-1"], "--seeds")
    return cases


BAD_CASES = ["current directory", "a file", "under a file", "empty", "negative seed", "no trials",
             "negative hours", "no robots", "unknown parameter", "immutable"]


def run_script(script: Path, argv: list[str], monkeypatch) -> int:
    """Run ``script`` as ``python script argv`` in this process; its exit status."""
    monkeypatch.setattr(sys, "argv", [str(script), *argv])
    with pytest.raises(SystemExit) as exc:
        runpy.run_path(str(script), run_name="__main__")
    return exc.value.code


@pytest.mark.parametrize("case", BAD_CASES)
@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_script_bad_input_is_one_line_and_exit_2_before_any_work(tmp_path, monkeypatch, capsys, immutable,
                                                                 script, case):
    from tunnel_marl.experiments import common

    def no_work(*args, **kwargs):
        raise AssertionError("work started before the flags and --out were checked")

    monkeypatch.setattr(common, "replace_dir", no_work)   # main(cfg) runs only inside it
    monkeypatch.chdir(tmp_path)
    if case == "immutable":
        locked = tmp_path / "D"
        locked.mkdir()
        immutable(locked)
        argv, flag = ["--out", str(locked)], "--out"
    else:
        cases = bad_script_inputs(tmp_path, script)
        if case not in cases:
            pytest.skip(f"{script.name} has no such flag")
        argv, flag = cases[case]
        argv = (["--out", str(tmp_path / "out")] if "--out" not in argv else []) + argv
    before = sorted(p.name for p in tmp_path.iterdir())
    assert run_script(script, ["--quick", "--no-progress", *argv], monkeypatch) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"{script.name}: error: ") and flag in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.parametrize("argv", [["search", "--quick", "--out", "a_file"],
                                  ["search", "--quick", "--out", ""],
                                  ["validate", "cal", "--out", "a_file"]], ids=" ".join)
def test_calibrate_bad_out_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, argv):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file").write_text("not a directory\n")
    assert run_script(ROOT / "experiments" / "calibrate.py", argv, monkeypatch) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"calibrate.py {argv[0]}: error: --out"), err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_calibrate_validate_bad_xi_is_one_line_and_exit_2_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["validate", "cal", "--xi", "2", "--out", "val"]
    assert run_script(ROOT / "experiments" / "calibrate.py", argv, monkeypatch) == 2
    err = capsys.readouterr().err
    assert err == "calibrate.py validate: error: xi must be in [0, 1], got 2.0\n", err
    assert list(tmp_path.iterdir()) == []
