"""The ``tunnel-marl`` command line: simulate outputs, info, bench, errors, help, entry point."""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numba
import numpy as np
import pytest

import tunnel_marl
from tunnel_marl import cli
from tunnel_marl._version import ENV_NAME, ENV_VERSION
from tunnel_marl.model.params import PARAM_NAMES, make_params
from tunnel_marl.model.spaces import OBS, OBS_FIELDS, Action, Decision, Mode
from tunnel_marl.perf import pages
from tunnel_marl.policies import POLICY_NAMES, make_policy

WAIT_S = 600
"""s a subprocess of a test may take: about 10 s alone, generous for a busy 2-core machine."""

ROOT = Path(__file__).resolve().parents[1]
HOURS = 0.25
DURATION = HOURS * 3600.0
RECORD_EVERY = 60.0
TRIALS = 2
SMALL = ["--trials", str(TRIALS), "--hours", str(HOURS), "--param", "dt=1",
         "--record-every", str(RECORD_EVERY), "--no-progress"]
TRACE_NAMES = ("length_estimate", "p_reverse", "p_enter")


def simulate(out: Path, *extra: str) -> tuple[int, dict]:
    argv = ["simulate", *SMALL, "--out", str(out), *extra]
    code = cli.main(argv)
    summary = json.loads((out / "summary.json").read_text()) if code == 0 else {}
    return code, summary


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=np.float64)


def expected_record_times(duration: float, every: float) -> np.ndarray:
    times = list(np.arange(0.0, duration, every))
    return np.array(times + [duration])


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, tuple[Path, dict, list[str]]]:
    """One small simulate run per policy: (out dir, summary, argv)."""
    out = {}
    for name in POLICY_NAMES:
        d = tmp_path_factory.mktemp(name)
        extra = ["--policy", name, "--seed", "7"]
        code, summary = simulate(d, *extra)
        assert code == 0, name
        out[name] = (d, summary, ["simulate", *SMALL, "--out", str(d), *extra])
    return out


# ---------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", POLICY_NAMES)
def test_summary_schema(runs, name):
    _, s, argv = runs[name]
    N = 3
    assert s["tunnel_marl_version"] == tunnel_marl.__version__
    assert s["environment"] == ENV_NAME == f"tunnel_marl_v{ENV_VERSION}" and s["env_version"] == ENV_VERSION
    assert s["command"] == ["tunnel-marl", *argv]
    assert s["policy"]["name"] == name and s["seed"] == 7 and s["trials"] == TRIALS
    assert math.isclose(s["hours"], HOURS)
    assert s["params"] == make_params(n_robots=N, dt=1.0, trial_duration=DURATION).to_dict()
    assert set(s["params"]) == set(PARAM_NAMES)
    assert isinstance(s["policy"]["repr"], str) and s["policy"]["repr"] == repr(make_policy(name))
    assert s["policy"]["kwargs"] == {}
    agg = s["aggregate"]
    assert agg["num_trials"] == TRIALS and agg["n_robots"] == N and agg["policy"] == name
    assert isinstance(s["per_trial"], list) and len(s["per_trial"]) == TRIALS
    for rec in s["per_trial"]:
        assert isinstance(rec["mass_g"], float) and rec["mass_g"] >= 0
        assert isinstance(rec["tunnel_length_bl"], float) and rec["tunnel_length_bl"] >= 1.0
        assert len(rec["trips"]) == N and all(isinstance(v, int) for v in rec["trips"])
        assert isinstance(rec["gini_trips"], float) and 0.0 <= rec["gini_trips"] <= 1.0
        for key in ("fraction_outside", "fraction_contact"):
            assert len(rec[key]) == N and all(isinstance(v, float) and 0 <= v <= 1 for v in rec[key])
        assert isinstance(rec["give_ups"], int) and rec["give_ups"] >= 0
    masses = [rec["mass_g"] for rec in s["per_trial"]]
    assert math.isclose(agg["mass_g"]["mean"], float(np.mean(masses)), rel_tol=1e-12)
    assert sum(sum(rec["trips"]) for rec in s["per_trial"]) > 0   # the robots did work


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_trial_csvs_match_summary(runs, name):
    d, s, _ = runs[name]
    N = 3
    has_traces = callable(getattr(make_policy(name), "traces", None))
    expected_cols = ["time_s", "mass_g", "tunnel_length_bl"]
    if has_traces:
        expected_cols += [f"{t}_{i}" for t in TRACE_NAMES for i in range(N)]
    times = expected_record_times(DURATION, RECORD_EVERY)
    assert s["files"] == [f"trial_{k:03d}.csv" for k in range(TRIALS)]
    assert sorted(p.name for p in d.glob("trial_*.csv")) == s["files"]
    for k, rec in enumerate(s["per_trial"]):
        cols, data = read_csv(d / f"trial_{k:03d}.csv")
        assert cols == expected_cols
        assert data.shape == (times.size, len(expected_cols))
        np.testing.assert_allclose(data[:, 0], times)
        assert data[-1, 1] == rec["mass_g"]
        assert data[-1, 2] == rec["tunnel_length_bl"]
        assert np.all(np.diff(data[:, 1]) >= 0)        # the scale only gains
        np.testing.assert_allclose(data[:, 1], rec["mass_series_g"])
        if has_traces:
            probs = data[:, [cols.index(f"p_{w}_{i}") for w in ("reverse", "enter") for i in range(N)]]
            assert np.all((probs >= 0) & (probs <= 1))


def test_prints_aggregate_table(tmp_path, capsys):
    assert cli.main(["simulate", *SMALL, "--policy", "active", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    s = json.loads((tmp_path / "summary.json").read_text())
    assert "mass excavated" in out and "Gini of trips" in out
    assert f"{s['aggregate']['mass_g']['mean']:.1f}" in out


def test_same_seed_same_results_other_seed_differs(tmp_path):
    _, a = simulate(tmp_path / "a", "--seed", "3")
    _, b = simulate(tmp_path / "b", "--seed", "3")
    _, c = simulate(tmp_path / "c", "--seed", "4")
    assert a["per_trial"] == b["per_trial"]
    assert (tmp_path / "a" / "trial_001.csv").read_text() == (tmp_path / "b" / "trial_001.csv").read_text()
    assert a["per_trial"] != c["per_trial"]


def test_fixed_length(tmp_path):
    code, s = simulate(tmp_path, "--fixed-length", "4", "--policy", "reversal")
    assert code == 0 and s["params"]["fixed_length"] == 4.0
    assert [rec["tunnel_length_bl"] for rec in s["per_trial"]] == [4.0] * TRIALS
    _, data = read_csv(tmp_path / "trial_000.csv")
    assert np.all(data[:, 2] == 4.0)


def test_robots_and_policy_args(tmp_path):
    code, s = simulate(tmp_path / "a", "--robots", "5", "--policy-arg", "eta=0.3", "--policy-arg", "xi=0.1")
    assert code == 0
    assert s["params"]["n_robots"] == 5 and s["policy"]["kwargs"] == {"eta": 0.3, "xi": 0.1}
    assert "eta=0.3" in s["policy"]["repr"] and "xi=0.1" in s["policy"]["repr"]
    assert all(len(rec["trips"]) == 5 for rec in s["per_trial"])
    cols, _ = read_csv(tmp_path / "a" / "trial_000.csv")
    assert "p_enter_4" in cols and "p_enter_5" not in cols

    code, s = simulate(tmp_path / "b", "--policy", "reversal", "--policy-arg", "p_reverse=0.3")
    assert code == 0 and s["policy"]["repr"] == "Reversal(p_reverse=0.3)"
    code, s = simulate(tmp_path / "c", "--policy", "lorenz", "--policy-arg", "probs=[1, 0.5, 0.25]")
    assert code == 0 and s["policy"]["kwargs"] == {"probs": [1, 0.5, 0.25]}


def test_param_flag_agreeing_with_dedicated_flag_is_accepted(tmp_path):
    code, s = simulate(tmp_path, "--robots", "4", "--param", "n_robots=4")
    assert code == 0 and s["params"]["n_robots"] == 4


def test_rerun_with_fewer_trials_removes_stale_csvs(tmp_path):
    assert cli.main(["simulate", *SMALL, "--trials", "3", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "trial_002.csv").exists()
    code, s = simulate(tmp_path)
    assert code == 0
    assert sorted(p.name for p in tmp_path.glob("trial_*.csv")) == s["files"] == ["trial_000.csv",
                                                                                  "trial_001.csv"]


def test_interrupted_summary_write_keeps_the_previous_run(tmp_path, monkeypatch, capsys):
    real_replace = os.replace

    def replace(src, dst):
        if Path(dst).name == "summary.json":
            raise KeyboardInterrupt
        return real_replace(src, dst)

    out = tmp_path / "run"
    code, _ = simulate(out)   # a complete earlier run
    assert code == 0 and (out / "summary.json").exists()
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(os, "replace", replace)
    assert cli.main(["simulate", *SMALL, "--seed", "4", "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "Traceback" not in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before   # the old run, whole
    assert [p.name for p in tmp_path.iterdir()] == ["run"]             # no staging directory left


def test_interrupt_during_simulation_keeps_previous_outputs(tmp_path, monkeypatch, capsys):
    code, _ = simulate(tmp_path)
    before = (tmp_path / "summary.json").read_text()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "evaluate", interrupted)
    assert cli.main(["simulate", *SMALL, "--seed", "9", "--out", str(tmp_path)]) == 130
    assert "Traceback" not in capsys.readouterr().err
    assert (tmp_path / "summary.json").read_text() == before


# ---------------------------------------------------------------------------
# info and bench
# ---------------------------------------------------------------------------
def source_docstrings() -> dict[str, str]:
    """Field docstrings of TunnelParams read line by line (independently of the CLI's ast parse)."""
    lines = (ROOT / "tunnel_marl" / "model" / "params.py").read_text().splitlines()
    docs = {}
    for line, nxt in zip(lines, lines[1:], strict=False):
        m = re.match(r"^    (\w+): [^=]+=", line)
        if m and nxt.strip().startswith('"""') and nxt.strip().endswith('"""'):
            docs[m.group(1)] = nxt.strip().strip('"')
    return docs


def test_info_lists_params_observation_actions_modes(capsys):
    assert cli.main(["info", "--robots", "5", "--param", "dig_time=12.5"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    docs = source_docstrings()
    assert set(docs) == set(PARAM_NAMES)
    for name in PARAM_NAMES:
        line = next(x for x in lines if x.split()[:1] == [name])
        assert docs[name] in line, name
    assert next(x for x in lines if x.split()[:1] == ["n_robots"]).split()[1] == "5"
    assert next(x for x in lines if x.split()[:1] == ["dig_time"]).split()[1] == "12.5"
    for f in OBS_FIELDS:
        s = OBS[f.name]
        index = str(s.start) if f.width == 1 else f"{s.start}-{s.stop - 1}"
        assert any(x.split()[:2] == [index, f.name] and f.meaning in x for x in lines), f.name
    for member in (*Mode, *Action, *Decision):
        assert member.name in out
    assert "give up" in out and "rest" in out


def test_info_bad_param(capsys):
    assert cli.main(["info", "--param", "nosuch=1"]) == 2
    assert "nosuch" in capsys.readouterr().err


def test_bench_quick_json(capsys):
    assert cli.main(["bench", "--quick", "--json", "--threads", "1"]) == 0
    records = json.loads(capsys.readouterr().out)
    assert {r["impl"] for r in records} == {"core", "reference", "events", "evaluate", "pettingzoo", "mpe2"}
    assert sorted(r["num_envs"] for r in records if r["impl"] == "core") == [1, 64, 1024]
    assert sorted(r["mode"] for r in records if r["impl"] == "pettingzoo") == ["event_driven", "per_tick"]
    for r in records:
        if r["impl"] == "mpe2":
            assert r.get("missing") or r["env_steps_per_s"] > 0
            continue
        assert r["n_robots"] == 3
        if r["impl"] == "events":   # a count, not a speed
            assert 0 <= r["event_fraction"] <= 1 and r["ticks"] >= 1
            continue
        assert isinstance(r["robot_ticks_per_s"], float) and r["robot_ticks_per_s"] > 0
        assert r["ticks"] >= 1
        if r["impl"] == "pettingzoo":
            assert r["env_steps_per_s"] > 0
            assert r["robot_ticks_per_s"] >= r["env_steps_per_s"] * r["n_robots"] * (1 - 1e-9)
    per_tick = next(r for r in records if r.get("mode") == "per_tick")
    assert per_tick["ticks"] == per_tick["env_steps"]   # one step is one tick
    pair = {r["policy"]: r for r in records if r.get("pair")}
    assert set(pair) == {"adaptive", "shipped"}
    assert pair["shipped"]["num_envs"] == pair["adaptive"]["num_envs"]


def test_bench_learned_target_is_the_wall_time_ratio_of_the_pair():
    from tunnel_marl.perf import throughput as bench

    def rec(policy, wall, pair=True, n=bench.LEARNED_TRIALS, hours=bench.LEARNED_HOURS):
        return {"impl": "evaluate", "policy": policy, "pair": pair, "num_envs": n, "hours": hours,
                "wall_s": wall}

    rows = {t["name"]: t for t in bench.check_targets([rec("adaptive", 9.0, pair=False, n=bench.EVAL_TRIALS,
                                                            hours=bench.EVAL_HOURS),
                                                        rec("adaptive", 0.2), rec("shipped", 1.2)])}
    assert rows["learned_over_adaptive"]["value"] == pytest.approx(6.0)
    assert rows["learned_over_adaptive"]["met"] is False
    assert rows["evaluate_s"]["value"] == 9.0   # the 200 x 3 h record, not the pair
    assert rows["cold_s"]["value"] is None and rows["cold_s"]["met"] is None   # no start-up record
    cold = {t["name"]: t for t in bench.check_targets([{"impl": "startup", "cold_s": 61.0, "warm_s": 1.0,
                                                        "import_s": 0.1}])}["cold_s"]
    assert cold["value"] == 61.0 and cold["met"] is False


def test_bench_out_writes_a_page_generated_from_its_data(tmp_path, capsys):
    from tunnel_marl.perf import throughput as bench

    out = tmp_path / "speed"
    assert cli.main(["bench", "--quick", "--threads", "1", "--out", str(out)]) == 0
    data = json.loads((out / pages.SPEED_JSON).read_text())
    assert data["command"] == ["tunnel-marl", "bench", "--quick", "--threads", "1", "--out", str(out)]
    page = (out / pages.SPEED_MD).read_text()
    # the page is exactly what its data formats to: nothing in it is copied by hand
    assert page == pages.speed_page(data, bench.format_table(data["records"]))
    assert "core (B=1024) / reference" in page


def test_bench_out_is_checked_before_measuring(tmp_path, capsys, monkeypatch):
    from tunnel_marl.perf import throughput as bench

    monkeypatch.setattr(bench, "run_bench", lambda **kw: pytest.fail("measured before checking --out"))
    afile = tmp_path / "file"
    afile.write_text("x")
    assert cli.main(["bench", "--quick", "--out", str(afile / "speed")]) == 2
    assert "--out" in capsys.readouterr().err


def test_bench_table_has_ratio_and_targets():
    from tunnel_marl.perf import throughput as bench

    records = bench.run_bench(quick=True, sizes=(1, 1024))
    text = bench.format_table(records)
    assert "core (B=1024) / reference" in text
    assert text.count("\n") >= len(records) + 1
    ratio = bench.core_reference_ratio(records)
    core_1024 = next(r for r in records if r["impl"] == "core" and r["num_envs"] == 1024)
    assert "mode" not in core_1024   # the targets read the run on every thread
    ref = next(r for r in records if r["impl"] == "reference")
    assert ratio == pytest.approx(core_1024["robot_ticks_per_s"] / ref["robot_ticks_per_s"])
    one = [r for r in records if r.get("mode") == "1 thread"]
    assert len(one) == (1 if numba.get_num_threads() > 1 else 0)
    assert all(r["impl"] == "core" and r["num_envs"] == 1024 and "1 thread" in text for r in one)
    targets = {t["name"]: t for t in bench.check_targets(records)}
    assert set(targets) == set(bench.TARGETS)
    assert targets["core_over_reference"]["value"] == pytest.approx(ratio)
    assert targets["evaluate_s"]["value"] is None   # the quick run is not the 200 x 3 h figure
    assert targets["learned_over_adaptive"]["value"] is None   # nor the 64 x 1 h pair
    assert all(t["what"] in text for t in targets.values())
    assert ("met" in text) or ("MISSED" in text)
    assert "ticks holding an event" in text and "ns per tunnel-tick" in text


def test_bench_events_counts_the_ticks_that_hold_an_event():
    from tunnel_marl.model import core
    from tunnel_marl.model.params import make_params
    from tunnel_marl.model.spaces import Decision, Mode
    from tunnel_marl.perf import throughput as bench

    params = make_params(n_robots=3)
    busy = bench.bench_events(params, bench.start_state(params, 4, 600.0), tunnels=4, window=100)
    assert busy["ticks"] == 400 and 0 < busy["event_ticks"] < busy["ticks"]
    assert set(busy["kinds"]) == set(bench.EVENT_KINDS)
    # every event tick holds one kind or more, and no kind is in more ticks than there are event ticks
    assert max(busy["kinds"].values()) <= busy["event_fraction"] <= sum(busy["kinds"].values())
    # robots resting for 50 s more: 40 ticks without an event, and the tick their rest ends has one
    rest = core.init_state(params, 1, 0)
    rest.mode[:] = int(Mode.RESTING)
    rest.decision[:] = int(Decision.NONE)
    rest.timer[:] = 50.0
    quiet = bench.bench_events(params, rest, tunnels=1, window=40)
    assert quiet["event_ticks"] == 0
    ends = bench.bench_events(params, rest, tunnels=1, window=50)
    assert ends["event_ticks"] == 1 and ends["kinds"]["mode changes"] == pytest.approx(1 / 50)


def test_bench_reports_a_missing_mpe2(monkeypatch):
    from tunnel_marl.perf import throughput as bench

    monkeypatch.setattr(bench, "_mpe_module", lambda: None)
    record = bench.bench_mpe(0.01, 0.0)
    assert record["missing"] and "mpe2" in record["note"]
    text = bench.format_table([record])
    assert "not measured" in text and "mpe2" in text


@pytest.mark.slow   # compiles every kernel in a fresh process (about a minute)
def test_bench_startup_times_fresh_processes():
    from tunnel_marl.perf import throughput as bench

    record = bench.bench_startup()
    assert record["cold_s"] > record["warm_s"] > 0 and record["import_s"] > 0


def test_import_compiles_nothing():
    code = ("import sys, tunnel_marl; import tunnel_marl.model.params; "
            "print(any(m.startswith('numba') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ---------------------------------------------------------------------------
# errors and help
# ---------------------------------------------------------------------------
BAD = [
    (["simulate", "--robots", "0"], "--robots must be in [1, 1000], got 0"),
    (["simulate", "--param", "grab_success=1.5"], "grab_success"),
    (["simulate", "--param", "nosuch=1"], "nosuch"),
    (["simulate", "--hours", "-1"], "--hours"),
    (["simulate", "--hours", "nan"], "--hours"),
    (["simulate", "--policy", "nosuchpolicy"], "unknown policy 'nosuchpolicy'"),
    (["simulate", "--protocol", "nosuchprotocol"], "unknown policy 'nosuchprotocol'"),   # the old name
    (["simulate", "--param", "dt"], "name=value"),
    (["simulate", "--param", "dt=fast"], "dt"),
    (["simulate", "--policy-arg", "bogus=1"], "bogus"),
    (["simulate", "--policy-arg", "eta"], "name=value"),
    (["simulate", "--policy", "reversal", "--policy-arg", "p_reverse=2"], "p_reverse"),
    (["simulate", "--robots", "4", "--param", "n_robots=3"], "n_robots"),
    (["simulate", "--trials", "0"], "--trials"),
    (["simulate", "--robots", "x"], "--robots"),
    (["simulate", "--fixed-length", "0.5"], "--fixed-length must be in [1, 10000] BL"),
    (["info", "--param", "speed_in=-1"], "speed_in"),
    (["bench", "--seconds", "0"], "--seconds"),
    (["simulate", "--param", "n_robots=1e9"], "parameter n_robots needs an integer, got '1e9'"),
    (["simulate", "--param", "n_robots=2.0"], "parameter n_robots needs an integer, got '2.0'"),
    (["simulate", "--policy", "lorenz", "--policy-arg", "L0=Infinity"],
     "policy argument L0 must be a finite number, got Infinity"),
    (["simulate", "--policy-arg", "eta=NaN"], "policy argument eta must be a finite number, got NaN"),
    (["simulate", "--param", "dt=1", "--param", "dt=0.5"], "parameter dt is given twice"),
    (["simulate", "--seed", "-1"], "--seed must be a non-negative integer"),
    (["simulate", "--seed", str(2**64)],
     "--seed must be a non-negative integer <= 2**64 - 1, got 18446744073709551616"),
    (["train", "--recipe", "ppo", "--quick", "--seed", str(2**32), "--out", "o"],
     "--seed must be a non-negative integer <= 2**32 - 1, got 4294967296"),
    (["train", "--recipe", "ppo", "--timesteps", "10", "--out", __file__], "exists and is not a directory"),
    (["nosuchcommand"], "nosuchcommand"),
]


@pytest.mark.parametrize("argv,needle", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_exits_2_with_message(tmp_path, capsys, argv, needle):
    out = tmp_path / "out"
    if argv[0] == "simulate":
        argv = [*argv, "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert "error" in err and "Traceback" not in err
    assert not (out / "summary.json").exists()


HELP = [["--help"], ["simulate", "--help"], ["info", "--help"], ["bench", "--help"]]


@pytest.mark.parametrize("argv", HELP)
def test_help_exits_0(capsys, argv):
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: tunnel-marl")
    if argv[0] == "simulate":
        for flag in ("--policy", "--robots", "--hours", "--trials", "--seed", "--out", "--param",
                     "--fixed-length", "--record-every", "--policy-arg", "--no-progress"):
            assert flag in out
        assert "--protocol" not in out   # the old name still works, unlisted


def _listed_flags() -> dict[str, dict[str, str]]:
    """Option string -> {subcommand: help} of every listed (not suppressed) flag of every subcommand."""
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    seen: dict[str, dict[str, str]] = {}
    for name, parser in sub.choices.items():
        for action in parser._actions:
            if action.help == argparse.SUPPRESS or isinstance(action, argparse._HelpAction):
                continue
            for option in action.option_strings:
                seen.setdefault(option, {})[name] = action.help
    return seen


def test_a_flag_of_several_subcommands_has_one_help_text():
    """A flag that several subcommands take is defined once (cli.SHARED_FLAGS), so its help cannot
    drift between them (each subcommand's default is printed after it, not written into it)."""
    shared = {option: helps for option, helps in _listed_flags().items() if len(helps) > 1}
    assert {"--out", "--seed", "--param", "--robots", "--hours", "--trials", "--quick", "--no-progress",
            "--trust-model", "--ray", "--model", "--policy"} <= set(shared)
    for option, helps in shared.items():
        assert len(set(helps.values())) == 1, f"{option} reads differently in {sorted(helps)}: {helps}"
    table = {flag.names[0]: flag.help for flag in cli.SHARED_FLAGS.values()}
    for option, helps in shared.items():
        assert set(helps.values()) == {table.get(option)}, f"{option} of {sorted(helps)} is not a SHARED_FLAG"
    assert "SB3's or RLlib's" in table["--trust-model"]


def test_each_subcommand_shows_its_own_default_of_a_shared_flag(capsys):
    for argv, shown in ((["simulate", "--help"], "(default 0)"), (["benchmark", "--help"], "(default 1000")):
        assert cli.main(argv) == 0
        text = " ".join(capsys.readouterr().out.split())
        seed = text[text.index("--seed S seed"):]
        assert seed.startswith(f"--seed S {cli.SHARED_FLAGS['seed'].help} {shown}"), seed[:300]


def test_render_takes_the_old_flag_name_too():
    parser = cli.build_parser()
    new = parser.parse_args(["render", "--policy", "active", "--policy", "adaptive", "--out", "x.gif"])
    old = parser.parse_args(["render", "--protocol", "active", "--protocol", "adaptive", "--out", "x.gif"])
    assert new.policy == old.policy == ["active", "adaptive"]
    assert parser.parse_args(["render", "--out", "x.gif"]).policy == []
    assert parser.parse_args(["simulate", "--protocol", "lorenz", "--out", "o"]).policy == "lorenz"
    assert parser.parse_args(["simulate", "--out", "o"]).policy == "adaptive"


def test_seeds_take_every_key_of_the_stream(tmp_path):
    """A seed is any unsigned 64-bit integer (the stream's key): the largest runs, one more is refused."""
    code, s = simulate(tmp_path / "top", "--seed", str(2**64 - 1), "--trials", "1")
    assert code == 0 and s["seed"] == 2**64 - 1 and s["aggregate"]["seed"] == 2**64 - 1
    code, again = simulate(tmp_path / "again", "--seed", str(2**64 - 1), "--trials", "1")
    assert again["per_trial"] == s["per_trial"]


# ---------------------------------------------------------------------------
# the installed entry point
# ---------------------------------------------------------------------------
def test_installed_executable(tmp_path):
    exe = Path(sys.executable).with_name("tunnel-marl")
    assert exe.exists(), f"entry point not installed next to {sys.executable}"
    ok = subprocess.run([str(exe), "simulate", "--protocol", "reversal", "--trials", "1", "--hours", "0.1",
                         "--param", "dt=1", "--out", str(tmp_path), "--no-progress"],
                        capture_output=True, text=True, timeout=WAIT_S)
    assert ok.returncode == 0, ok.stderr
    assert json.loads((tmp_path / "summary.json").read_text())["policy"]["name"] == "reversal"   # old flag
    bad = subprocess.run([str(exe), "simulate", "--param", "grab_success=1.5", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, timeout=WAIT_S)
    assert bad.returncode == 2
    assert bad.stderr.startswith("tunnel-marl: error:") and "grab_success" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_compile_names_what_it_compiled(capsys) -> None:
    """`tunnel-marl compile` (warm here: the install ran it) names every part it compiled or loaded."""
    from tunnel_marl.policies.registry import POLICY_NAMES

    assert cli.main(["compile"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("compiled for this machine and cached: ")
    assert all(name in out for name in POLICY_NAMES) and "the shipped network policy" in out
