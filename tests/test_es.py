"""The evolution-strategies recipe (tunnel_marl/training/es.py): a run writes its files, a resumed
run equals an uninterrupted one, and a resume takes only what the run recorded."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("cmaes")

from tunnel_marl.policies import load_mlp  # noqa: E402
from tunnel_marl.training.es import (  # noqa: E402
    FILES,
    TRAIN_SEED_BASE,
    ESConfig,
    fitness,
    generation_seed,
    train,
)


def _cfg(out, **kw) -> ESConfig:
    return ESConfig.quick(out=str(out), **kw)


def test_a_quick_run_writes_its_files_and_a_policy_that_names_its_senses(tmp_path) -> None:
    path = train(_cfg(tmp_path / "r"))
    for name in FILES:
        assert (tmp_path / "r" / name).is_file(), name
    policy = load_mlp(path)
    assert policy.name == "es-index" and "robot_index" in policy.senses and policy.sample
    curve = (tmp_path / "r" / "curve.csv").read_text().splitlines()
    assert len(curve) == 1 + 3
    free = train(_cfg(tmp_path / "f", senses=("decision", "length_measurement")))
    assert load_mlp(free).name == "es-idfree" and not load_mlp(free).use_index


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path) -> None:
    whole = load_mlp(train(_cfg(tmp_path / "a", generations=4, checkpoint_every=1)))
    train(_cfg(tmp_path / "b", generations=2, checkpoint_every=1))
    resumed = load_mlp(train(_cfg(tmp_path / "b", generations=4, checkpoint_every=1)))
    np.testing.assert_array_equal(whole.weights, resumed.weights)
    a = (tmp_path / "a" / "curve.csv").read_text().splitlines()
    b = (tmp_path / "b" / "curve.csv").read_text().splitlines()
    assert [r.split(",")[3:] for r in a] == [r.split(",")[3:] for r in b]
    other = load_mlp(train(_cfg(tmp_path / "c", generations=4, seed=1)))
    assert not np.array_equal(other.weights, whole.weights)


def test_a_rerun_of_a_finished_run_changes_nothing(tmp_path, capsys) -> None:
    train(_cfg(tmp_path / "a"))
    before = (tmp_path / "a" / "model.json").read_bytes()
    train(_cfg(tmp_path / "a"))
    assert "already complete" in capsys.readouterr().out
    assert (tmp_path / "a" / "model.json").read_bytes() == before


def test_a_resume_refuses_a_state_it_did_not_record_and_other_settings(tmp_path) -> None:
    train(_cfg(tmp_path / "a", generations=2))
    state = tmp_path / "a" / "es_state.json"
    data = json.loads(state.read_text())
    data["generation"] = 1
    state.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="es_state.json"):
        train(_cfg(tmp_path / "a", generations=3))
    train(_cfg(tmp_path / "b", generations=2))
    with pytest.raises(ValueError, match="sigma"):
        train(_cfg(tmp_path / "b", generations=3, sigma=0.3))
    # the rule the fitness compares with is a setting too: a changed default does not mix two rules
    with pytest.raises(ValueError, match="baseline_xi"):
        train(_cfg(tmp_path / "b", generations=3, baseline_xi=0.005))


def test_a_trusted_resume_still_reads_the_state_as_data(tmp_path) -> None:
    train(_cfg(tmp_path / "a", generations=2))
    state = tmp_path / "a" / "es_state.json"
    data = json.loads(state.read_text())
    data["optimizer"]["_mean"] = {"py/object": "os.system"}
    state.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="not a readable ES state"):
        train(_cfg(tmp_path / "a", generations=3, trust_model=True))


def test_training_trials_are_disjoint_from_the_benchmark_and_headroom_seeds() -> None:
    seeds = {generation_seed(s, g) for s in range(3) for g in range(500)}
    assert len(seeds) == 1500 and min(seeds) >= TRAIN_SEED_BASE
    assert 1000 not in seeds and 999 not in seeds


def test_the_floor_weight_charges_only_shortfalls_below_adaptive_outside_the_main_scenario() -> None:
    # the main scenario (3 robots), then 2 robots
    two = dict(scenario_trials=3, main_trials=3, robot_counts=(2, 3), scenario_lengths=())
    rng = np.random.default_rng(0)
    start = ESConfig.quick(**two).start_weights()
    weights = np.vstack([start, rng.normal(0.0, 2.0, (7, start.size))])
    plain, main = fitness(ESConfig.quick(**two), weights, seed=TRAIN_SEED_BASE)
    floored, main_floored = fitness(ESConfig.quick(**two, floor_weight=5.0), weights, seed=TRAIN_SEED_BASE)
    assert main_floored == main   # the same trials: only the weighing differs
    # the 2-robot scenario alone (the same trials as the main scenario of a 2-robot run): its log ratio
    alone = ESConfig.quick(**{**two, "robot_counts": (2,)}, n_robots=2, main_weight=1.0)
    log_two, _ = fitness(alone, weights, seed=TRAIN_SEED_BASE)
    weight_sum = ESConfig.quick().main_weight + 1.0
    assert floored == pytest.approx(plain - 5.0 * np.maximum(-log_two, 0.0) / weight_sum)
    assert np.any(log_two < 0) and np.any(floored < plain)   # the check can fail: some net digs less


def test_the_fitness_compares_with_the_adaptive_rule_of_the_runs_baseline_xi(monkeypatch) -> None:
    from tunnel_marl.policies.adaptive import DEFAULT_XI, Adaptive
    from tunnel_marl.training import es

    made: list[float] = []

    def recording(**kw):
        rule = Adaptive(**kw)
        made.append(rule.xi)
        return rule

    monkeypatch.setattr(es, "Adaptive", recording)
    cfg = ESConfig.quick(scenario_trials=2, main_trials=2, robot_counts=(3,), scenario_lengths=())
    weights = cfg.start_weights()[None]
    fitness(cfg, weights, seed=TRAIN_SEED_BASE)
    fitness(ESConfig.quick(**{**cfg.__dict__, "baseline_xi": 0.05}), weights, seed=TRAIN_SEED_BASE)
    assert made == [DEFAULT_XI, 0.05]


@pytest.mark.parametrize("change,message", [
    (dict(population=1), "population"),
    (dict(hidden=(0,)), "hidden"),
    (dict(senses=("telepathy",)), "senses"),
    (dict(robot_counts=()), "robot_counts"),
    (dict(scenario_lengths=(0.5,)), "scenario_lengths"),
    (dict(scenario_hours=-1.0), "scenario_hours"),
    (dict(sigma=0.0), "sigma"),
    (dict(baseline_xi=1.5), "baseline_xi"),
    (dict(population=100_000, main_trials=100_000), "memory"),
])
def test_bad_settings_are_one_line_errors_before_any_work(tmp_path, change, message) -> None:
    with pytest.raises(ValueError, match=message) as err:
        train(_cfg(tmp_path / "x", **change))
    assert "\n" not in str(err.value)
    assert not (tmp_path / "x").exists()
