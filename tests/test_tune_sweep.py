"""Sweeps on Ray Tune with Optuna's TPE (tunnel_marl.evaluation.tune_sweep): bad input, and a 4-candidate
sweep that is stopped by Ctrl-C after two candidates and resumed from its storage.

The two sweep runs are driver processes of their own (Ctrl-C stops a driver), joined to the
test session's local Ray (xdist group "ray", fixture ``local_ray``)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tunnel_marl.evaluation.tune_sweep import SWEEP_JSON, check_space, run_sweep

WAIT_S = 600
"""s a step of the sweep may take: seconds alone, generous for a busy 2-core machine."""

SCRIPT = '''
import os, sys, time
from pathlib import Path
from tunnel_marl.evaluation.tune_sweep import from_optuna, run_sweep

LOG = Path(sys.argv[1])


def hold():
    """While the file LOG/hold exists (the first run), the candidates after the first two wait until
    the driver is stopped, so that exactly two finish however slow the machine is. (A file, not an
    environment variable: the objective runs in the workers of the test's Ray, which do not see
    the driver's environment.)"""
    if not (LOG / "hold").exists():
        return
    k = 0
    while True:   # claim the next slot, one file each, whichever process gets there first
        try:
            os.close(os.open(LOG / f"slot-{k}", os.O_CREAT | os.O_EXCL))
            break
        except FileExistsError:
            k += 1
    if k >= 2:
        time.sleep(600)   # Tune stops this trial when the driver is stopped (Ctrl-C)


def objective(trial):
    """An Optuna objective, as calibrate.py writes them."""
    x = trial.suggest_float("x", 0.0, 2.0)
    y = trial.suggest_float("y", 0.01, 1.0, log=True)
    tag = f"{x:.12g},{y:.12g}"
    with open(LOG / "started", "a") as f:
        f.write(tag + "\\n")
    hold()
    with open(LOG / "finished", "a") as f:
        f.write(tag + "\\n")
    trial.set_user_attr("tag", tag)
    return (x - 1.0) ** 2 + y


r = run_sweep(from_optuna(objective), {"x": (0.0, 2.0, False), "y": (0.01, 1.0, True)}, 4, LOG / "store",
              seed=3, address=sys.argv[2], max_concurrent=2, points_to_evaluate=[{"x": 1.0, "y": 0.5}])
print("SWEEP", len(r.candidates), r.unfinished, flush=True)
'''


@pytest.mark.parametrize("space, word", [({}, "empty"), ({"a": (1.0, 1.0, False)}, "low < high"),
                                         ({"a": (0.0, 1.0, True)}, "low > 0"),
                                         ({"a": (0, 1)}, "low, high, log")])
def test_bad_space_is_refused(space, word):
    with pytest.raises(ValueError, match=word):
        check_space(space)


def test_bad_sizes_are_refused_before_ray_starts(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)   # nothing may reach Ray
    with pytest.raises(ValueError, match="num_samples"):
        run_sweep(lambda c: 0.0, {"a": (0.0, 1.0, False)}, 0, tmp_path)
    with pytest.raises(ValueError, match="mode must be min or max"):
        run_sweep(lambda c: 0.0, {"a": (0.0, 1.0, False)}, 2, tmp_path, mode="best")


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def _recorded(sweep: Path) -> int:
    """Candidates that the driver's saved experiment state holds as finished (what a resume keeps).
    A candidate whose objective has returned is finished for the driver only once the driver has
    processed its result, which on a busy machine can come after a Ctrl-C sent at once."""
    best = 0
    for state in sweep.glob("experiment_state-*.json"):
        try:
            trials = json.loads(state.read_text())["trial_data"]
        except (OSError, ValueError, KeyError):
            continue   # being written
        best = max(best, sum(json.loads(t[0]).get("status") == "TERMINATED" for t in trials))
    return best


@pytest.mark.xdist_group("ray")
def test_sweep_of_4_runs_stops_and_resumes(local_ray, tmp_path):
    address = local_ray.get_runtime_context().gcs_address
    script = tmp_path / "sweep.py"
    script.write_text(SCRIPT)
    cmd = [sys.executable, str(script), str(tmp_path), address]

    (tmp_path / "hold").touch()
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + WAIT_S
    while ((len(_lines(tmp_path / "finished")) < 2 or _recorded(tmp_path / "store" / "sweep") < 2)
           and time.monotonic() < deadline and first.poll() is None):
        time.sleep(0.2)   # until two candidates finished, as the driver saved them (the others are held)
    first.send_signal(signal.SIGINT)             # Ctrl-C: Tune saves its state and stops
    out, _ = first.communicate(timeout=WAIT_S)
    done_first = _lines(tmp_path / "finished")
    assert len(done_first) == 2, out[-2000:]
    saved = json.loads((tmp_path / "store" / "sweep" / SWEEP_JSON).read_text())
    assert len(saved["candidates"]) == len(done_first) and saved["unfinished"] == 4 - len(done_first)

    (tmp_path / "hold").unlink()
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=WAIT_S)
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-2000:]
    assert "SWEEP 4 0" in second.stdout
    finished = _lines(tmp_path / "finished")
    assert len(finished) == 4 and len(set(finished)) == 4           # no candidate finished twice
    assert finished[:len(done_first)] == done_first
    saved = json.loads((tmp_path / "store" / "sweep" / SWEEP_JSON).read_text())
    tags = [c["results"]["tag"] for c in saved["candidates"]]
    assert sorted(tags) == sorted(finished)
    assert {"x": 1.0, "y": 0.5} in [c["config"] for c in saved["candidates"]]   # points_to_evaluate ran
    scores = [c["results"]["score"] for c in saved["candidates"]]
    assert scores == sorted(scores) and saved["best"] == saved["candidates"][0]
    for c in saved["candidates"]:
        x, y = c["config"]["x"], c["config"]["y"]
        assert 0.0 <= x <= 2.0 and 0.01 <= y <= 1.0
        assert c["results"]["score"] == pytest.approx((x - 1.0) ** 2 + y)
    with pytest.raises(ValueError, match="already holds a sweep"):
        run_sweep(lambda c: 0.0, {"x": (0.0, 2.0, False)}, 4, tmp_path / "store", resume=False)
    with pytest.raises(ValueError, match=r"started with other num_samples, space \(num_samples=4, space="):
        run_sweep(lambda c: 0.0, {"x": (0.0, 2.0, False)}, 5, tmp_path / "store", seed=3)
