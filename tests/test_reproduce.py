"""Fig. 3A and Fig. 7 scripts, the reproduce report and its command (fast: quick configs only)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from tunnel_marl import cli, reproduce
from tunnel_marl._version import provenance, provenance_line
from tunnel_marl.evaluation import findings
from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.evaluation.findings import FINDINGS
from tunnel_marl.experiments import fig3a_reversal_sweep as fig3a
from tunnel_marl.experiments import fig6_excavation
from tunnel_marl.experiments import fig7_space_time as fig7
from tunnel_marl.model import core
from tunnel_marl.model.params import make_params
from tunnel_marl.model.spaces import OBS, OBS_DIM, Action
from tunnel_marl.model.stream import POLICY_USE, stream_key_py, uniform_py
from tunnel_marl.util.outputs import MANIFEST_NAME

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CONTRACT_KEYS = {"figure", "findings", "config", "seed", "trials", "hours", "params"}
FINDING_KEYS = {"id", "statement", "source", "paper", "value", "holds", "numbers", "note"}


def check_outputs(out: Path, data: dict, png: str, js: str) -> dict:
    """PNG and JSON written, JSON equal to what main returned, contract keys present."""
    assert data["figure"] == png
    assert (out / png).read_bytes()[:8] == PNG_MAGIC and (out / png).stat().st_size > 5_000
    stored = json.loads((out / js).read_text())
    assert CONTRACT_KEYS <= set(stored)
    assert stored["findings"] == data["findings"]
    for f in stored["findings"]:
        assert set(f) == FINDING_KEYS
    assert not [p for p in out.iterdir() if p.name.startswith(".")]   # no temporary files left
    return stored


# ---------------------------------------------------------------------------
# Fig. 3A
# ---------------------------------------------------------------------------
def test_fig3a_quick_writes_finding_7_consistent_with_rate_grid(tmp_path):
    cfg = fig3a.Config.quick(out=str(tmp_path))
    cfg.progress = False
    data = fig3a.main(cfg)
    stored = check_outputs(tmp_path, data, "fig3a.png", "fig3a.json")
    assert [f["id"] for f in stored["findings"]] == [7]
    assert isinstance(stored["findings"][0]["holds"], bool)

    d = stored["data"]
    lengths, p_grid = np.asarray(d["lengths_bl"]), np.asarray(d["p_grid"])
    rate = np.asarray(d["rate_g_per_h"])
    assert lengths.tolist() == list(cfg.lengths) and p_grid.tolist() == list(cfg.p_grid)
    assert rate.shape == (lengths.size, p_grid.size, cfg.trials)
    assert np.all(rate >= 0) and rate.max() > 0
    assert np.allclose(d["rate_mean_g_per_h"], rate.mean(axis=2))
    best = p_grid[np.argmax(rate.mean(axis=2), axis=1)]
    assert np.array_equal(d["best_p_reverse"], best)
    assert np.array_equal(stored["findings"][0]["numbers"]["best_p_reverse"], best)
    band = np.asarray(d["best_ci95"])
    assert band.shape == (lengths.size, 2) and np.all(band[:, 0] <= band[:, 1])
    assert np.allclose(d["eq1"]["p_reverse"], 0.6 * np.sqrt(1.0 / lengths))
    assert stored["hours"] == cfg.hours and stored["config"]["trials"] == cfg.trials


def test_fig3a_tunnel_layout_round_trips():
    p_grid = np.array([0.0, 0.3, 0.7, 1.0])
    tunnel_p = fig3a.tunnel_p_reverse(p_grid, 5)
    assert tunnel_p.shape == (20,)
    cells = fig3a.by_cell(tunnel_p, p_grid.size, 5)   # the rate array is laid out the same way
    assert np.array_equal(cells, np.repeat(p_grid[:, None], 5, axis=1))


def test_fig3a_names_the_measured_reason_of_a_miss_of_the_10_bl_band():
    lengths, p_grid = np.arange(1.0, 13.0), np.array([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    best = np.where(lengths < 8, 0.8, 0.0)   # giving up pays up to 7 BL, insisting from 8 BL on
    spread = np.array([-3.0, -1.0, 1.0, 3.0])   # sd of a cell 2.58 g/h, the same in every cell
    rate = 100.0 - 50.0 * np.abs(p_grid[None, :, None] - best[:, None, None]) + spread
    text = fig3a.mid_band_reason(lengths, p_grid, rate)
    # at 10 BL: P_r 0 digs 100 g/h, the band's best (0.2) 90 g/h; 1.96 x sqrt(2 x 2.58^2 / 4) = 3.6
    assert text == ("at 10 BL the best P_r, 0.0, digs 100 g/h, and the best P_r in the band, 0.2, digs "
                    "90 g/h, 10 ± 4 g/h less (95% CI, beyond noise); the best P_r is outside the band "
                    "from 8 BL on (0.8 at 7 BL, 0.0 at 8 BL).")
    numbers = {"lengths": lengths, "best_p_reverse": best, "valleys_at": [], "short_holds": True,
               "mid_holds": False, "long_holds": True, "steeper_below_5": False, "rises": [],
               "falls_beyond_noise": True,
               "slope_below_5": 0.0, "slope_above_5": -0.1,
               "eq1_rms": 0.3, "eq1_max": 0.6}
    table = fig3a.shape_table(numbers, 0.0, 0.6, 1.0, (lengths, p_grid, rate))
    assert "Why the 10 BL check misses: " + text in table
    assert "Why the" not in fig3a.shape_table({**numbers, "mid_holds": True}, 0.0, 0.6, 1.0,
                                              (lengths, p_grid, rate))


def test_finding_7_names_a_rise_of_the_best_reversal_probability_and_its_measured_reason():
    lengths, p_grid = np.arange(1.0, 13.0), np.array([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    best = np.where(lengths < 8, 0.8, 0.0)
    best[2] = 1.0   # 3 BL: insisting less than at 2 BL
    spread = np.array([-3.0, -1.0, 1.0, 3.0])   # the same in every cell: every resample's argmax is the best
    rate = 100.0 - 50.0 * np.abs(p_grid[None, :, None] - best[:, None, None]) + spread
    f7 = findings.finding_7(lengths, p_grid, rate)
    assert not f7.holds
    assert f7.numbers["rises"] == [(1.0, 3.0), (2.0, 3.0)]
    assert "rises beyond noise: 0.8 at 1 BL -> 1.0 at 3 BL, 0.8 at 2 BL -> 1.0 at 3 BL;" in f7.value
    assert f7.numbers["short_holds"] and f7.numbers["long_holds"] and f7.numbers["falls_beyond_noise"]
    reason = fig3a.rise_reason(lengths, p_grid, rate, (2.0, 3.0))
    # 1.96 x sqrt(2 x var(spread) / 4) = 3.6 g/h
    assert reason == ("at 2 BL P_r 0.8 digs 100 g/h, 10 ± 4 g/h more than 1.0 (90 g/h); "
                      "at 3 BL P_r 1.0 digs 100 g/h, 10 ± 4 g/h more than 0.8 (90 g/h).")
    why = fig3a.miss_reason(f7.numbers, (lengths, p_grid, rate))
    assert why.startswith("The best P_r rises from 1 to 3 BL beyond noise (2 rises in all): at 1 BL")
    table = fig3a.shape_table(f7.numbers, 0.0, 0.6, 1.0, (lengths, p_grid, rate))
    assert "| 1 -> 3 BL, 2 -> 3 BL | ✗ |" in table
    assert "Why the best P_r rises from 1 to 3 BL: at 1 BL" in table
    without = findings.finding_7(np.delete(lengths, 2), p_grid, np.delete(rate, 2, axis=0))   # no 3 BL
    assert without.holds and fig3a.miss_reason(without.numbers, ()) == ""


def synthetic_obs(B: int, N: int, contact: np.ndarray, entry: np.ndarray) -> np.ndarray:
    obs = np.zeros((B, N, OBS_DIM), np.float32)
    d = OBS["decision"].start
    obs[..., d] = entry
    obs[..., d + 1] = contact
    return obs


def test_per_tunnel_policy_gives_up_at_its_tunnels_p_exactly():
    p = np.array([0.0, 0.25, 0.5, 1.0])
    B, N = p.size, 5
    policy = fig3a.PerTunnelReversal(p)
    state = policy.initial_state(B, N, seed=7)
    mask = np.ones((B, N, 2), np.int8)
    contact = np.zeros((B, N), bool)
    contact[:, :3] = True                       # robots 0-2 at a contact decision
    entry = ~contact                            # robots 3-4 at an entry decision
    keys = [stream_key_py(7, b) for b in range(B)]   # row b plays trial b of seed 7
    for call in range(20):
        # every robot decides at every call: its n-th decision draws number n of its stream
        u = np.array([[uniform_py(keys[b], call, i, POLICY_USE) for i in range(N)] for b in range(B)])
        actions, state = policy.act(synthetic_obs(B, N, contact, entry), mask, state)
        expect = np.where(contact & (u < p[:, None]), Action.YIELD, Action.GO)
        assert np.array_equal(actions, expect)
        assert np.all(actions[entry] == Action.GO)        # always enter
        assert np.all(actions[0] == Action.GO) and np.all(actions[3, :3] == Action.YIELD)


def test_per_tunnel_policy_rates_and_trial_order_in_evaluate():
    # statistically: over many calls, the give-up rate of each tunnel is its P_r
    p = np.array([0.1, 0.6, 0.9])
    policy = fig3a.PerTunnelReversal(p)
    state = policy.initial_state(3, 4, seed=1)
    obs = synthetic_obs(3, 4, np.ones((3, 4), bool), np.zeros((3, 4), bool))
    mask = np.ones((3, 4, 2), np.int8)
    yields = np.mean([policy.act(obs, mask, state)[0] for _ in range(2000)], axis=(0, 2))
    assert np.allclose(yields, p, atol=0.03)
    # in evaluate, trial k is tunnel k (one chunk): P_r = 0 never gives up, P_r = 1 always does
    per_tunnel = np.array([0.0, 0.0, 1.0, 1.0])
    params = make_params(fixed_length=6.0, trial_duration=1800.0)
    r = evaluate(fig3a.PerTunnelReversal(per_tunnel), params, num_trials=4, seed=3, batch_size=4)
    assert np.all(r.give_ups[:2] == 0) and r.contact_decisions[:2].sum() > 0
    assert np.array_equal(r.give_ups[2:], r.contact_decisions[2:]) and r.give_ups[2:].sum() > 0
    with pytest.raises(ValueError, match="batch_size"):
        evaluate(fig3a.PerTunnelReversal(per_tunnel), params, num_trials=4, seed=3, batch_size=2)


# ---------------------------------------------------------------------------
# Fig. 7
# ---------------------------------------------------------------------------
def test_occupancy_bins_robot_centres_by_time_and_cell():
    x = np.array([[[0.1, np.nan]], [[0.3, 1.9]], [[0.3, np.nan]]])   # (T=3, K=1, N=2)
    t = np.array([0.0, 1.0, 2.0])
    occ = fig7.occupancy(x, t, np.array([0.0, 2.0, 4.0]), np.arange(0.0, 2.25, 0.25))
    assert occ.shape == (2, 8) and occ.sum() == 4
    assert occ[0, 0] == 1 and occ[0, 1] == 1 and occ[0, 7] == 1 and occ[1, 1] == 1
    with pytest.raises(ValueError, match="cover"):
        fig7.occupancy(x, t, np.array([0.0, 4.0]), np.array([0.0, 1.0]))


def test_fig7_quick_occupancy_sums_to_robot_ticks_in_tunnel(tmp_path):
    cfg = fig7.Config.quick(out=str(tmp_path))
    cfg.progress = False
    data = fig7.main(cfg)
    stored = check_outputs(tmp_path, data, "fig7.png", "fig7.json")
    assert stored["findings"] == []
    d = stored["data"]
    assert list(d["protocols"]) == ["active", "reversal", "adaptive"]
    n_bins = len(d["time_edges_min"]) - 1
    assert d["time_edges_min"][-1] == pytest.approx(cfg.hours * 60)
    for name, panel in d["protocols"].items():
        occ = np.asarray(panel["occupancy"])
        assert occ.shape == (n_bins, len(d["x_edges_bl"]) - 1)
        s = panel["summary"]
        # the core's own in-tunnel time accounting (time_in_tunnel / dt) equals the binned count
        assert occ.sum() == s["robot_ticks_in_tunnel"] == s["core_robot_ticks_in_tunnel"] > 0, name
        face = np.asarray(panel["face_bl"])
        assert face.shape == (n_bins, cfg.trials) and np.all(np.diff(face[:, 0]) >= 0)
        assert face[-1, 0] == s["final_length_bl"][0] <= d["x_edges_bl"][-1]
        # robot centres are never beyond the face: the cell at or beyond the final face is empty
        assert occ[:, np.asarray(d["x_edges_bl"][:-1]) >= face[-1, 0]].sum() == 0
        assert 0 <= s["fraction_time_3plus_in_tunnel"] <= s["fraction_time_2plus_in_tunnel"] <= 1
        n_ticks = cfg.hours * 3600 / stored["params"]["dt"]
        assert s["mean_robots_in_tunnel"] == pytest.approx(occ.sum() / n_ticks)


def test_fig7_simulate_matches_evaluate_trajectory():
    """Driving the core by hand gives the same trial as evaluate (same seed scheme)."""
    params = make_params(trial_duration=900.0)
    sim = fig7.simulate(params, "reversal", 2, seed=4)
    r = evaluate("reversal", params, num_trials=2, seed=4)
    assert np.array_equal(sim["mass_g"], r.mass_g)
    assert np.array_equal(sim["robot_ticks_in_tunnel"], np.rint(r.time_in_tunnel.sum(axis=1) / params.dt))
    assert np.all(np.isnan(sim["x"]) | (sim["x"] >= 0)) and core.OUTSIDE < 0


# ---------------------------------------------------------------------------
# the report
# ---------------------------------------------------------------------------
def table_rows(md: str) -> list[list[str]]:
    """Cells of the findings table (rows after the header whose first cell is a number)."""
    rows = []
    for line in md.splitlines():
        if line.startswith("| ") and re.match(r"^\| \d+ \|", line):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
            if len(cells) == len(reproduce.FINDINGS_HEADER):
                rows.append(cells)
    return rows


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    report = reproduce.run_reproduce(str(out), quick=True, seed=0, progress=False)
    return out, report


def test_reproduce_quick_writes_report_built_from_the_data(quick_report):
    out, report = quick_report
    md = (out / "report.md").read_text()
    stored = json.loads((out / "report.json").read_text())
    assert stored == json.loads(json.dumps(report))
    assert report["ok"] and report["errors"] == [] and report["quick"] and report["seed"] == 0
    assert md.startswith("# ") and "tunnel-marl reproduce --out" in md and "quick run, seed 0" in md
    assert {k: stored[k] for k in provenance()} == provenance() and f"\n{provenance_line(stored)}\n" in md

    rows = table_rows(md)
    assert [int(r[0]) for r in rows] == list(range(1, 9)) == [f["id"] for f in stored["findings"]]
    per_figure = {}
    for s in stored["scripts"]:
        assert s["ok"] and (out / s["figure"]).is_file()
        assert f"![]({s['figure']})" in md
        figure = json.loads((out / s["json"]).read_text())
        assert {k: figure[k] for k in provenance()} == provenance(), s["json"]
        per_figure.update({f["id"]: f for f in figure["findings"]})
    assert sorted(per_figure) == list(range(1, 9))
    for cells, f in zip(rows, stored["findings"], strict=True):
        assert f["measured"] is True
        assert cells[1] == reproduce.md_cell(f["statement"]) == reproduce.md_cell(FINDINGS[f["id"]].statement)
        assert cells[4] == reproduce.md_cell(f["value"]) == reproduce.md_cell(per_figure[f["id"]]["value"])
        assert cells[5] == ("✓" if f["holds"] else "✗")
        assert f["holds"] == per_figure[f["id"]]["holds"]
    # config summary: one line per script with its trials and hours
    for s in stored["scripts"]:
        assert f"| `{s['script']}` | {s['config']['trials']} | {s['config']['hours']} |" in md
    assert "2026" not in md and "2025" not in md     # date-free


def test_a_changed_finding_changes_the_report(tmp_path, monkeypatch, quick_report):
    _, before = quick_report
    original = fig3a.main

    def patched(cfg):
        data = original(cfg)
        f = data["findings"][0]
        f["value"] = "PATCHED best P_r 0.42 | 0.17"
        f["holds"] = not f["holds"]
        return data

    monkeypatch.setattr(fig3a, "main", patched)
    report = reproduce.run_reproduce(str(tmp_path), quick=True, seed=0, progress=False)
    row = next(r for r in report["findings"] if r["id"] == 7)
    old = next(r for r in before["findings"] if r["id"] == 7)
    assert row["value"] == "PATCHED best P_r 0.42 | 0.17" and row["holds"] is (not old["holds"])
    cells = next(c for c in table_rows((tmp_path / "report.md").read_text()) if c[0] == "7")
    assert cells[4] == "PATCHED best P_r 0.42 \\| 0.17"
    assert cells[5] == ("✓" if row["holds"] else "✗") != ("✓" if old["holds"] else "✗")


def test_cli_reproduce_quick_and_help(tmp_path, capsys):
    assert cli.main(["reproduce", "--help"]) == 0
    assert "--quick" in capsys.readouterr().out
    assert cli.main(["reproduce", "--out", str(tmp_path / "bad"), "--seed", "-1"]) == 2
    assert "seed" in capsys.readouterr().err
    assert cli.main(["reproduce"]) == 2                       # --out is required
    out = tmp_path / "demo"
    assert cli.main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert report["command"] == ["tunnel-marl", "reproduce", "--quick", "--out", str(out), "--no-progress"]
    assert (out / "report.md").is_file() and report["ok"]
    assert reproduce.findings_table(report["findings"]) in printed


def test_failing_script_is_reported_and_exits_nonzero(tmp_path, monkeypatch, capsys):
    def boom(cfg):
        raise RuntimeError("boom in fig6")

    monkeypatch.setattr(fig6_excavation, "main", boom)
    out = tmp_path / "failed"
    assert cli.main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 1
    assert "fig6_excavation failed" in capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()
    assert not report["ok"] and [e["script"] for e in report["errors"]] == ["fig6_excavation"]
    missing = {r["id"] for r in report["findings"] if not r["measured"]}
    assert missing == {1, 2, 3}
    rows = {int(c[0]): c for c in table_rows(md)}
    assert sorted(rows) == list(range(1, 9))
    for fid in (1, 2, 3):
        assert rows[fid][4] == "not measured" and rows[fid][5] == "–"
    assert rows[7][4] != "not measured" and rows[7][5] in ("✓", "✗")
    assert "## Errors" in md and "boom in fig6" in md
    assert (out / "fig3a.png").is_file() and (out / "fig9.json").is_file()   # the others still ran


# ---------------------------------------------------------------------------
# resuming, and never mixing runs
# ---------------------------------------------------------------------------
class FakeFigure:
    """A figure script's ``main`` that writes a tiny figure and JSON naming its seed, and counts calls."""

    def __init__(self, name: str, fail: type[BaseException] | None = None) -> None:
        self.name, self.fail, self.calls = name, fail, 0

    def __call__(self, cfg):
        self.calls += 1
        out = Path(cfg.out)
        (out / f"{self.name}.png").write_bytes(PNG_MAGIC + f"seed {cfg.seed}".encode())
        if self.fail is not None:   # stopped after writing the figure, before its JSON
            raise self.fail(f"{self.name} stopped")
        (out / f"{self.name}.json").write_text(json.dumps({"seed": cfg.seed, "findings": []}))
        return {"figure": f"{self.name}.png", "findings": []}


@pytest.fixture()
def two_figures(monkeypatch):
    """reproduce limited to fig3a and fig7, each replaced by a FakeFigure; returns a setter."""
    scripts = tuple(s for s in reproduce.SCRIPTS if s.module in ("fig3a_reversal_sweep", "fig7_space_time"))
    monkeypatch.setattr(reproduce, "SCRIPTS", scripts)

    def use(fig3a_fail=None, fig7_fail=None) -> tuple[FakeFigure, FakeFigure]:
        a, b = FakeFigure("fig3a", fig3a_fail), FakeFigure("fig7", fig7_fail)
        monkeypatch.setattr(fig3a, "main", a)
        monkeypatch.setattr(fig7, "main", b)
        return a, b

    return use


def files(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}


def test_rerun_after_an_interrupt_skips_the_figures_already_complete(tmp_path, two_figures, capsys):
    out = tmp_path / "report"
    first, second = two_figures(fig7_fail=KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt):
        reproduce.run_reproduce(str(out), quick=True, seed=0, progress=False)
    assert first.calls == 1 and second.calls == 1
    capsys.readouterr()
    first, second = two_figures()
    report = reproduce.run_reproduce(str(out), quick=True, seed=0, progress=False)
    err = capsys.readouterr().err
    assert first.calls == 0 and second.calls == 1       # fig3a was complete for these settings
    assert "fig3a_reversal_sweep: already complete for these settings" in err
    assert err.count("already complete") == 1
    assert report["ok"] and [s["script"] for s in report["scripts"]] == ["fig3a_reversal_sweep",
                                                                          "fig7_space_time"]
    assert (out / "fig3a.png").is_file() and (out / "fig7.png").is_file()
    # a third run with the same settings runs nothing, and says so once per figure
    first, second = two_figures()
    reproduce.run_reproduce(str(out), quick=True, seed=0, progress=False)
    assert first.calls == second.calls == 0 and capsys.readouterr().err.count("already complete") == 2
    assert [p.name for p in tmp_path.iterdir()] == ["report"]   # no staging directory left


def test_a_run_with_other_settings_never_mixes_the_report(tmp_path, two_figures):
    out = tmp_path / "report"
    two_figures()
    reproduce.run_reproduce(str(out), quick=True, seed=1, progress=False)
    (out / "my_notes.md").write_text("mine")
    finished = files(out)
    assert json.loads((out / "report.json").read_text())["seed"] == 1
    # seed 2, interrupted after its first figure: the seed-1 run stays, whole
    first, _ = two_figures(fig7_fail=KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt):
        reproduce.run_reproduce(str(out), quick=True, seed=2, progress=False)
    assert first.calls == 1 and files(out) == finished
    # seed 2 again, fig7 failing: a seed-2 report, and no seed-1 figure beside it
    first, second = two_figures(fig7_fail=RuntimeError)
    report = reproduce.run_reproduce(str(out), quick=True, seed=2, progress=False)
    assert first.calls == 0 and second.calls == 1 and not report["ok"]
    assert report["seed"] == 2 and "seed 2" in (out / "report.md").read_text()
    assert json.loads((out / "fig3a.json").read_text())["seed"] == 2
    assert not (out / "fig7.png").exists() and not (out / "fig7.json").exists()
    assert (out / "my_notes.md").read_text() == "mine"
    # seed 1 again: everything rerun for seed 1 (fig3a's seed-2 record does not match)
    first, second = two_figures()
    report = reproduce.run_reproduce(str(out), quick=True, seed=1, progress=False)
    assert first.calls == second.calls == 1 and report["ok"] and report["seed"] == 1
    assert {json.loads((out / n).read_text())["seed"] for n in ("fig3a.json", "fig7.json")} == {1}


def test_what_an_interrupted_or_failed_figure_wrote_never_reaches_the_report(tmp_path, two_figures):
    out = tmp_path / "report"
    two_figures(fig7_fail=KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt):
        reproduce.run_reproduce(str(out), quick=True, seed=0, progress=False)
    assert not out.exists()
    _, second = two_figures(fig7_fail=RuntimeError)     # resumed: fig3a reused, fig7 fails again
    report = reproduce.run_reproduce(str(out), quick=True, seed=0, progress=False)
    assert second.calls == 1 and [e["script"] for e in report["errors"]] == ["fig7_space_time"]
    assert sorted(files(out)) == sorted(["fig3a.png", "fig3a.json", "report.json", "report.md",
                                         reproduce.COMPLETED_JSON, MANIFEST_NAME])


def test_fingerprint_changes_with_the_model_defaults(monkeypatch):
    """A figure computed with other default parameters is never reused by a resumed reproduce."""
    import dataclasses

    from tunnel_marl import reproduce
    from tunnel_marl.experiments import fig6_excavation as fig6
    from tunnel_marl.model import params as params_module

    cfg = fig6.Config.quick()
    before = reproduce.fingerprint("fig6_excavation", cfg)
    assert reproduce.fingerprint("fig6_excavation", cfg) == before

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Faster(params_module.TunnelParams):
        speed_in: float = params_module.TunnelParams().speed_in + 0.01

    monkeypatch.setattr(params_module, "TunnelParams", Faster)
    assert reproduce.fingerprint("fig6_excavation", cfg) != before


@pytest.mark.parametrize("changed", ["misses.py", "findings.py", "common.py"])
def test_fingerprint_changes_with_the_code_of_the_scripts(monkeypatch, changed):
    """A figure measured by other code (a script's own, the findings' tests, the scripts' helpers)
    is never reused by a resumed reproduce: the fingerprint covers their sources."""
    from tunnel_marl import reproduce
    from tunnel_marl.experiments import misses

    cfg = misses.Config.quick()
    before = reproduce.fingerprint("misses", cfg)
    read = Path.read_bytes
    monkeypatch.setattr(Path, "read_bytes", lambda self: read(self) + (b"#" if self.name == changed else b""))
    assert reproduce.fingerprint("misses", cfg) != before
