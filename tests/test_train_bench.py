"""``tunnel-marl bench --training``: a smoke run of the training benchmark (no speed assertions)."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout

import numpy as np
import pytest

from tunnel_marl import cli, parallel_env
from tunnel_marl.perf.training_throughput import (
    SETUPS,
    ObservationOnly,
    check_targets,
    format_table,
    ratio_bound,
)

WAIT_S = 600
"""s a subprocess of a test may take: about 10 s alone, generous for a busy 2-core machine."""


@pytest.fixture(scope="module")
def quick_records():
    """The records printed by ``bench --training --quick --json`` (one run for the module)."""
    for name in ("torch", "stable_baselines3", "sb3_contrib", "supersuit"):
        pytest.importorskip(name)
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = cli.main(["bench", "--training", "--quick", "--json"])
    assert code == 0, err.getvalue()
    return json.loads(out.getvalue())


def test_quick_run_has_every_setup(quick_records):
    assert [r["setup"] for r in quick_records] == list(SETUPS)
    for r in quick_records:
        assert r["slots"] == r["num_envs"] * r["n_robots"]
        assert r["timesteps"] >= r["requested_timesteps"]
        assert r["timesteps"] % (r["hyperparameters"]["n_steps"] * r["slots"]) == 0   # whole rollouts
        assert math.isfinite(r["steps_per_s"]) and r["steps_per_s"] > 0
        assert 0 < r["env_share"] < 1
        assert 0 < r["env_s"] < r["seconds"]
        assert r["torch_threads"] >= 1
        assert r["ratio"] > 0
        assert len(r["rounds"]) >= 1
    native = next(r for r in quick_records if r["setup"] == "native")
    assert native["ratio"] == pytest.approx(1.0)
    assert {r["algo"] for r in quick_records} == {"PPO", "MaskablePPO"}


def test_table_lists_setups_and_ratio(quick_records):
    text = format_table(quick_records)
    for setup in SETUPS:
        assert setup in text
    assert "env share %" in text and "torch threads" in text
    assert "native VecEnv / PettingZoo + SuperSuit" in text
    targets = {t["name"]: t for t in check_targets(quick_records)}
    native = next(r for r in quick_records if r["setup"] == "native")
    ss = next(r for r in quick_records if r["setup"] == "supersuit")
    assert targets["env_share"]["value"] == pytest.approx(native["env_share"])
    ratio = native["steps_per_s"] / ss["steps_per_s"]
    assert targets["native_over_supersuit"]["value"] == pytest.approx(ratio)
    assert all(t["what"] in text for t in targets.values())


def test_ratio_bound_is_the_supersuit_time_outside_the_env():
    # a run that spends 30% of its time in the env can be sped up at most 1 / 0.7 times
    assert ratio_bound({"env_share": 0.3}) == pytest.approx(1 / 0.7)
    assert ratio_bound({"env_share": 1.0}) == float("inf")


@pytest.mark.parametrize("argv, flag", [
    (["bench", "--timesteps", "100"], "--timesteps"),
    (["bench", "--num-envs", "2"], "--num-envs"),
    (["bench", "--training", "--seconds", "1"], "--seconds"),
    (["bench", "--training", "--timesteps", "0"], "--timesteps"),
    (["bench", "--training", "--num-envs", "0"], "--num-envs"),
])
def test_bad_flags_are_usage_errors(argv, flag, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "error" in err and flag in err


def test_ray_with_training_is_refused_in_one_line_before_any_work(monkeypatch, capsys):
    from tunnel_marl.perf import ray_scaling, training_throughput

    def no_work(*args, **kwargs):
        raise AssertionError("a benchmark ran")

    monkeypatch.setattr(training_throughput, "run_train_bench", no_work)
    monkeypatch.setattr(ray_scaling, "run_ray_bench", no_work)
    for ray in (["--ray"], ["--ray", "127.0.0.1:1"]):
        assert cli.main(["bench", "--training", "--quick", *ray]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1
        assert err.startswith("tunnel-marl: error: --ray does not apply with --training")


def test_too_many_tunnels_for_the_memory_are_refused_before_any_model_is_built(monkeypatch, capsys):
    from tunnel_marl.model import limits
    from tunnel_marl.perf import training_throughput

    def no_env(*args, **kwargs):
        raise AssertionError("an env was built")

    monkeypatch.setattr(limits, "available_memory", lambda: 16 * 10**9)
    monkeypatch.setattr(training_throughput, "make_setup_env", no_env)
    assert cli.main(["bench", "--training", "--quick", "--num-envs", "1000000"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("tunnel-marl: error: --num-envs 1000000 ")
    assert "GB of memory, more than the 8 GB allowed (0.5 of the 16 GB available)" in err
    with pytest.raises(ValueError, match=r"^num_envs 1000000 .* more than the 8 GB allowed"):
        training_throughput.run_train_bench(quick=True, num_envs=10**6)
    # the estimate counts every setup's rollout buffer and env, all kept until the end of the run
    one = training_throughput.train_bench_bytes(1000, 3, ("native",))
    assert one < training_throughput.train_bench_bytes(1000, 3) < 4 * training_throughput.train_bench_bytes(
        1000, 3, ("supersuit",))
    assert training_throughput.train_bench_bytes(2000, 3) == pytest.approx(
        2 * training_throughput.train_bench_bytes(1000, 3))


def test_observation_only_wrapper_marks_truncation():
    env = ObservationOnly(parallel_env(trial_duration=120.0))
    agent = env.possible_agents[0]
    assert env.observation_space(agent).shape == (24,)
    obs, _ = env.reset(seed=0)
    assert all(isinstance(o, np.ndarray) and o.shape == (24,) for o in obs.values())
    infos, steps = {}, 0
    while env.agents:
        obs, _, _, truncs, infos = env.step({a: 0 for a in env.agents})
        steps += 1
        assert all(env.observation_space(a).contains(o) for a, o in obs.items())
        assert all(info.get("TimeLimit.truncated", False) == truncs[a] for a, info in infos.items())
    assert steps >= 1 and all(info["TimeLimit.truncated"] for info in infos.values())


def test_import_needs_no_training_packages():
    code = ("import sys, tunnel_marl, tunnel_marl.perf.training_throughput; "
            "names = ('torch', 'stable_baselines3', 'sb3_contrib', 'supersuit'); "
            "bad = [m for m in names if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=WAIT_S)
    assert done.returncode == 0, done.stdout + done.stderr
