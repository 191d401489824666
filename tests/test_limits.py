"""Bounds on sizes and parameters (tunnel_marl.model.limits): refused up front, one line, naming the flag."""

from __future__ import annotations

import re
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import tunnel_marl
from tunnel_marl import cli
from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.model import limits, stream
from tunnel_marl.model.limits import MAX_ROBOTS, MAX_TICKS, MAX_TRIALS, PARAM_BOUNDS, SIZE_LIMITS
from tunnel_marl.model.params import INT_FIELDS, PARAM_NAMES, TunnelParams, make_params

ROOT = Path(__file__).resolve().parents[1]


def test_every_numeric_parameter_has_a_finite_bound() -> None:
    numeric = [n for n in PARAM_NAMES if n != "one_decision_per_contact"]
    assert sorted(PARAM_BOUNDS) == sorted(numeric)
    for name, bound in PARAM_BOUNDS.items():
        assert np.isfinite([bound.low, bound.high]).all() and bound.low < bound.high, name
        default = getattr(TunnelParams(), name)
        assert default is None or bound.contains(default), name


@pytest.mark.parametrize("name", sorted(PARAM_BOUNDS))
def test_a_value_beyond_each_bound_is_refused_naming_the_field(name: str) -> None:
    bound = PARAM_BOUNDS[name]
    too_big = int(bound.high) + 1 if name in INT_FIELDS else bound.high * 10 + 1
    with pytest.raises(ValueError, match=rf"^{name} must be in {re.escape(str(bound))}, got") as err:
        make_params(**{name: too_big})
    assert "\n" not in str(err.value)


def test_robot_bound_is_checked_before_anything_of_size_n_is_built() -> None:
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"n_robots must be in \[1, 1000\], got 1000000000"):
        make_params(n_robots=10**9, speed_spread=0.3)
    assert time.perf_counter() - start < 0.5


@pytest.mark.parametrize("changes", [{"load_mean": 1e308}, {"grams_per_bl": 1e-300},
                                     {"jam_exponent": 1000.0}, {"trial_duration": 1e300},
                                     {"dt": 1e-9}])
def test_overflowing_values_are_refused(changes: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(changes)) if "dt" not in changes else "ticks per trial"):
        make_params(**changes)


def test_extreme_values_within_the_bounds_keep_every_number_finite() -> None:
    """The corners of the bounds that grow masses, lengths and maneuver times the most."""
    p = make_params(n_robots=8, load_mean=PARAM_BOUNDS["load_mean"].high, load_spread=1.0,
                    grams_per_bl=PARAM_BOUNDS["grams_per_bl"].low,
                    jam_exponent=PARAM_BOUNDS["jam_exponent"].high,
                    slip_noise=PARAM_BOUNDS["slip_noise"].high,
                    odometry_noise=PARAM_BOUNDS["odometry_noise"].high, wall_rate_move=1000.0,
                    wall_rate_maneuver=1000.0, trial_duration=1800.0, speed_spread=0.9, speed_in=0.25,
                    speed_out=0.25)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(over="raise", invalid="raise"):
            r = evaluate("active", p, num_trials=2, seed=0)
    for name in ("mass_g", "tunnel_length_bl", "time_outside", "time_in_tunnel", "deposited"):
        assert np.isfinite(getattr(r, name)).all(), name
    assert r.mass_g.max() > 0


def test_numpy_scalars_and_zero_d_arrays_become_python_numbers() -> None:
    env = tunnel_marl.parallel_env(dt=np.array(1.0), n_robots=np.int64(4), trial_duration=np.float32(600))
    assert type(env.params.dt) is float and type(env.params.n_robots) is int
    assert type(env.params.trial_duration) is float and env.params.n_robots == 4
    for bad in (np.array([1.0]), np.array(1.5), "1", True):
        with pytest.raises(ValueError, match="n_robots must be an integer"):
            make_params(n_robots=bad)
    with pytest.raises(ValueError, match="dt must be a number"):
        make_params(dt=np.array("1"))


def test_seed_validator() -> None:
    assert limits.check_seed(np.int64(3)) == 3 and limits.check_seed(None, allow_none=True) is None
    assert limits.check_seed(2**64 - 1) == limits.MAX_SEED == 2**64 - 1 == stream.MASK64
    assert limits.check_seed(np.uint64(2**64 - 1)) == 2**64 - 1
    for bad in (-1, 1.5, "abc", True, None, 2**64):
        with pytest.raises(ValueError, match="seed must be"):
            limits.check_seed(bad)
    assert limits.check_seed(2**32 - 1, high=limits.MAX_TRAINING_SEED) == 2**32 - 1
    with pytest.raises(ValueError, match=r"^seed must be a non-negative integer <= 2\*\*32 - 1, got \d+$"):
        limits.check_seed(2**32, high=limits.MAX_TRAINING_SEED)


def test_one_bound_of_each_kind() -> None:
    """The seed and robot bounds and their checks are defined in limits alone (every other module imports
    them); the stream's layout holds them."""
    import ast

    names = {"MAX_SEED", "MAX_ROBOTS", "MAX_TRAINING_SEED", "check_seed", "check_real"}
    for path in sorted((ROOT / "tunnel_marl").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            defined = ({t.id for t in node.targets if isinstance(t, ast.Name)} if isinstance(node, ast.Assign)
                       else {node.name} if isinstance(node, ast.FunctionDef) else set())
            assert not defined & names or path.name == "limits.py", (path, defined & names)
    assert limits.MAX_ROBOTS <= stream.ROBOT_CAPACITY and limits.MAX_SEED <= stream.MASK64
    with pytest.raises(ValueError, match=r"seed must be a non-negative integer <= 2\*\*64 - 1"):
        stream.keys_for(2**64, [0])


@pytest.mark.parametrize("value, kw, message", [
    ("x", {}, "x must be a finite number, got 'x'"),
    (True, {}, "x must be a finite number, got True"),
    (float("nan"), {"unit": "s"}, "x must be a finite number of s, got nan"),
    (2.0, {"low": 0.0, "high": 1.0}, r"x must be in \[0, 1\], got 2.0"),
    (0.0, {"low": 0.0, "low_open": True}, r"x must be in \(0, inf\), got 0.0"),
    (1.0, {"low": 0.0, "high": 1.0, "high_open": True}, r"x must be in \[0, 1\), got 1.0"),
    (0, {"high": 0.0, "high_open": True, "unit": "BL"}, r"x must be in \(-inf, 0\) BL, got 0"),
])
def test_real_checker_names_the_range(value, kw, message) -> None:
    with pytest.raises(ValueError, match=f"^{message}$"):
        limits.check_real("x", value, **kw)


def test_one_checker_and_one_builder_serve_every_caller() -> None:
    """The recipes' configs check their reals with limits.check_real, and the command line and the env
    adapters build parameters with model.overrides.params_from_overrides (no copies of either)."""
    from tunnel_marl.envs import shared
    from tunnel_marl.model import overrides
    from tunnel_marl.training import driver, rllib_config

    assert driver.check_real is limits.check_real and rllib_config.check_real is limits.check_real
    assert not hasattr(cli, "build_params")
    with pytest.raises(ValueError, match=r"^unknown argument\(s\) bogus; allowed: env options x and model "):
        shared.build_params(None, {"bogus": 1}, "env options x")
    with pytest.raises(ValueError, match="params must be a TunnelParams, got dict"):
        overrides.params_from_overrides({}, base={"n_robots": 3})
    with pytest.raises(ValueError, match=r"^--robots must be in \[1, 1000\], got 0$"):
        overrides.params_from_overrides({}, set_by=overrides.flag_options(robots=0))


def test_real_checker_returns_floats() -> None:
    assert limits.check_real("x", np.int64(3)) == 3.0 and type(limits.check_real("x", 3)) is float
    assert limits.check_real("x", 0.5, 0.0, 1.0, low_open=True, high_open=True) == 0.5
    assert limits.check_real("x", 1.0, 0.0, 1.0) == 1.0 and limits.check_real("x", 0.0, 0.0, None) == 0.0


def test_memory_estimate_refuses_what_the_machine_lacks(monkeypatch) -> None:
    monkeypatch.setattr(limits, "available_memory", lambda: 10**9)
    p = make_params(trial_duration=3600.0)
    with pytest.raises(ValueError, match=r"num_trials 100000 .* needs about .* GB of memory, more than the "
                                         r"0.5 GB allowed \(0.5 of the 1 GB available\)"):
        evaluate("active", p, num_trials=100_000, seed=0, record_every=1.0)
    with pytest.raises(ValueError, match=r"vec_env\(num_envs=900000\) .* more than the 0.5 GB allowed"):
        tunnel_marl.vec_env(900_000)
    monkeypatch.setattr(limits, "available_memory", lambda: None)   # unknown: no check
    assert limits.check_memory(1e30, "x") is None


def test_vec_env_num_envs_bound() -> None:
    pytest.importorskip("stable_baselines3")
    with pytest.raises(ValueError, match=r"num_envs must be in \[1, 1000000\], got 1000000000"):
        tunnel_marl.vec_env(num_envs=10**9)


CLI_BAD = [
    (["simulate", "--robots", "1000000000"], "--robots must be in [1, 1000], got 1000000000"),
    (["info", "--robots", "1000000000"], "--robots must be in [1, 1000], got 1000000000"),
    (["benchmark", "--robots", "1000000000"], "--robots must be in [1, 1000], got 1000000000"),
    (["train", "--recipe", "ppo", "--timesteps", "10", "--robots", "5000"], "--robots must be in [1, 1000]"),
    (["simulate", "--trials", "1000000000"], "--trials must be in [1, 1000000], got 1000000000"),
    (["benchmark", "--trials", "1000000000"], "--trials must be in [1, 1000000], got 1000000000"),
    (["simulate", "--hours", "1e9"], "--hours must be in (0, 2777.78] h, got 1e+09"),
    (["simulate", "--record-every", "1e-6"], "--record-every 1e-06 s gives 1.08e+10 record times"),
    (["simulate", "--param", "dt=1e-9"], "ticks per trial, more than the limit of 10000000"),
    (["simulate", "--hours", "1000", "--param", "dt=0.1"],
     "--hours 1000: trial_duration 3.6e+06 s at dt 0.1 s"),
    (["simulate", "--param", "trial_duration=1e300"], "trial_duration must be in (0, 1e+07] s, got 1e+300"),
    (["simulate", "--param", "load_mean=1e308"], "load_mean must be in (0, 1e+06] g, got 1e+308"),
    (["simulate", "--param", "grams_per_bl=1e-300"], "grams_per_bl must be in [0.01, 1e+06] g/BL"),
    (["simulate", "--trials", "100000", "--hours", "2000", "--record-every", "10"],
     "--trials 100000 with 3 robots and 720001 record times (--record-every 10 s) needs about"),
    (["bench", "--training", "--num-envs", "100000000"], "--num-envs must be in [1, 1000000]"),
]


@pytest.mark.parametrize("argv,needle", CLI_BAD, ids=[" ".join(a) for a, _ in CLI_BAD])
def test_cli_refuses_sizes_up_front_naming_the_flag(tmp_path: Path, capsys, argv, needle) -> None:
    out = tmp_path / "out"
    if argv[0] in ("simulate", "benchmark", "train"):
        argv = [*argv, "--out", str(out)]
    start = time.perf_counter()
    assert cli.main([*argv, *(["--no-progress"] if argv[0] != "info" and argv[0] != "bench" else [])]) == 2
    assert time.perf_counter() - start < 20
    err = capsys.readouterr().err
    assert err.startswith("tunnel-marl: error: ") and err.count("\n") == 1, err
    assert needle in err
    assert not out.exists()


def test_usage_page_states_the_bounds() -> None:
    readme = (ROOT / "docs" / "usage.md").read_text()
    section = readme[readme.index("### Bounds"):]
    section = section[:section.index("\n#", 1)]
    for name, (limit, _) in SIZE_LIMITS.items():
        assert f"{limit:,}" in section or str(limit) in section, name
    assert f"{MAX_ROBOTS}" in section and f"{MAX_TRIALS:,}" in section and f"{MAX_TICKS:,}" in section
    assert "tunnel-marl info" in section and f"{limits.MEMORY_FRACTION:g}" in section
