"""The symmetry-breaking methods: input layouts, TunnelPolicy (local actors, central
critic, separate networks), the AugmentInputs wrapper, and their models loaded safely and evaluated."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sb3_contrib")

import torch  # noqa: E402

from tunnel_marl._version import provenance, provenance_line
from tunnel_marl.envs.sb3_inputs import InputLayout, augment_inputs_cls, latents, network_inputs  # noqa: E402
from tunnel_marl.envs.sb3_vec_env import make_vec_env  # noqa: E402
from tunnel_marl.evaluation.evaluate import evaluate  # noqa: E402
from tunnel_marl.model import core  # noqa: E402
from tunnel_marl.model.params import TunnelParams  # noqa: E402
from tunnel_marl.model.spaces import OBS_DIM  # noqa: E402
from tunnel_marl.policies.learned import load_policy  # noqa: E402
from tunnel_marl.training.recipes import MaskablePPOConfig, get_recipe  # noqa: E402

EVAL = TunnelParams(trial_duration=600.0)
METHODS = {
    "latent": dict(latent_dim=2),
    "separate_networks": dict(separate_networks=True),
    "central_critic": dict(central_critic=True),
    "sample_actions": dict(sample_actions=True, ent_coef=0.05),
    "combined": dict(latent_dim=1, separate_networks=True, central_critic=True),
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A quick MaskablePPO run of every method (a few hundred timesteps each)."""
    root = tmp_path_factory.mktemp("methods")
    return {name: Path(get_recipe("maskable_ppo").main(MaskablePPOConfig.quick(out=str(root / name), **kw)))
            for name, kw in METHODS.items()}


def test_layout_widths_and_bounds() -> None:
    layout = InputLayout(latent_dim=3, n_heads=3, central_critic=True, n_robots=3)
    assert layout.actor_dim == OBS_DIM + 3
    assert layout.width == OBS_DIM + 3 + 3 + core.global_state_dim(3)
    low, high = layout.bounds()
    assert low.shape == high.shape == layout.scale().shape == (layout.width,)
    assert not InputLayout().extended and InputLayout(sample_actions=True).width == OBS_DIM


@pytest.mark.parametrize("bad, match", [
    (dict(latent_dim=-1), "latent_dim"), (dict(n_heads=0), "n_heads"),
    (dict(n_heads=2, n_robots=3), "one per robot"), (dict(latent_dim=True), "latent_dim")])
def test_layout_refuses_bad_sizes(bad: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        InputLayout(**bad)


def test_latents_depend_on_seed_trial_and_robot_only() -> None:
    layout = InputLayout(latent_dim=2)
    both = latents(layout, 5, np.array([0, 1, 2, 3]), 3)
    assert np.array_equal(latents(layout, 5, np.array([2, 3]), 3), both[2:])
    assert not np.array_equal(latents(layout, 6, np.array([0]), 3), both[:1])
    assert both.min() >= 0.0 and both.max() < 1.0
    assert len({tuple(r) for r in both.reshape(-1, 2)}) == 12   # every robot of every trial its own


def test_network_inputs_layout() -> None:
    layout = InputLayout(latent_dim=1, n_heads=3, central_critic=True, n_robots=3)
    obs = np.random.default_rng(0).random((2, 3, OBS_DIM)).astype(np.float32)
    lat = np.arange(6, dtype=np.float32).reshape(2, 3, 1)
    rows = network_inputs(layout, obs, lat)
    assert rows.shape == (2, 3, layout.width)
    assert np.array_equal(rows[..., :OBS_DIM], obs) and np.array_equal(rows[..., OBS_DIM], lat[..., 0])
    assert np.array_equal(rows[1, :, OBS_DIM + 1:OBS_DIM + 4], np.eye(3))
    assert not rows[..., layout.actor_dim + layout.id_dim:].any()   # no state in evaluation
    with pytest.raises(ValueError, match="cannot act for 5 robots"):
        network_inputs(layout, np.zeros((1, 5, OBS_DIM), np.float32), np.zeros((1, 5, 1), np.float32))


def _policy(layout: InputLayout) -> object:
    import gymnasium

    from tunnel_marl.envs.sb3_policy import TunnelPolicy

    low, high = layout.bounds()
    torch.manual_seed(0)
    return TunnelPolicy(gymnasium.spaces.Box(low, high, (layout.width,), np.float32),
                        gymnasium.spaces.Discrete(2), lambda _: 1e-3, net_arch=[16, 16],
                        inputs=layout.to_dict())


def test_actor_never_reads_the_global_state_but_the_critic_does() -> None:
    layout = InputLayout(central_critic=True, latent_dim=1)
    policy = _policy(layout)
    x = torch.rand(8, layout.width)
    y = x.clone()
    y[:, layout.actor_dim:] = torch.rand(8, layout.width - layout.actor_dim) * 10
    with torch.no_grad():
        assert torch.equal(policy.get_distribution(x).distribution.probs,
                           policy.get_distribution(y).distribution.probs)
        assert not torch.allclose(policy.predict_values(x), policy.predict_values(y))


def test_separate_networks_share_no_actor_weights() -> None:
    layout = InputLayout(n_heads=3, n_robots=3)
    policy = _policy(layout)
    rows = torch.as_tensor(network_inputs(layout, np.random.default_rng(1).random((4, 3, OBS_DIM),
                                                                                  ).astype(np.float32)))
    rows = rows.reshape(12, layout.width)
    with torch.no_grad():
        before = policy.get_distribution(rows).distribution.probs.reshape(4, 3, 2)
        for p in policy.mlp_extractor.actors[0].parameters():
            p.add_(1.0)
        after = policy.get_distribution(rows).distribution.probs.reshape(4, 3, 2)
    assert not torch.allclose(before[:, 0], after[:, 0])
    assert torch.equal(before[:, 1:], after[:, 1:])


def test_augment_inputs_rows_and_terminal_rows() -> None:
    layout = InputLayout(latent_dim=2, central_critic=True, n_robots=2)
    venv = augment_inputs_cls()(make_vec_env(3, n_robots=2, trial_duration=120.0), layout)
    venv.seed(4)
    obs = venv.reset()
    assert obs.shape == (6, layout.width) and venv.observation_space.shape == (layout.width,)
    first = obs[:, OBS_DIM:layout.actor_dim].copy()
    assert np.array_equal(first.reshape(3, 2, 2), latents(layout, 4, np.arange(3), 2))
    for _ in range(2000):
        obs, _, dones, infos = venv.step(np.zeros(6, np.int64))
        if dones.any():
            break
    assert dones.any()
    slot = int(np.flatnonzero(dones)[0])
    term = infos[slot]["terminal_observation"]
    assert term.shape == (layout.width,)
    assert np.array_equal(term[OBS_DIM:layout.actor_dim], first[slot])           # the ended trial's latent
    assert term[layout.actor_dim] == pytest.approx(1.0)                           # state: time fraction 1
    assert not np.array_equal(obs[slot, OBS_DIM:layout.actor_dim], first[slot])   # next trial, new latent


@pytest.mark.parametrize("name", list(METHODS))
def test_method_models_load_safely_and_act_as_trusted(trained: dict[str, Path], name: str) -> None:
    safe, trusted = load_policy(trained[name]), load_policy(trained[name], trust=True)
    assert safe.layout == trusted.layout == MaskablePPOConfig.quick(**METHODS[name]).input_layout()
    assert safe.deterministic == (name != "sample_actions")
    a = evaluate(safe, EVAL, num_trials=3, seed=2)
    b = evaluate(trusted, EVAL, num_trials=3, seed=2)
    assert np.array_equal(a.mass_g, b.mass_g) and np.array_equal(a.trips, b.trips)


def test_latent_policy_evaluation_does_not_depend_on_batch_size(trained: dict[str, Path]) -> None:
    policy = load_policy(trained["latent"])
    whole = evaluate(policy, EVAL, num_trials=4, seed=3)
    split = evaluate(policy, EVAL, num_trials=4, seed=3, batch_size=1)
    assert np.array_equal(whole.mass_g, split.mass_g) and np.array_equal(whole.rests, split.rests)


def test_separate_networks_refuse_another_robot_count(trained: dict[str, Path]) -> None:
    with pytest.raises(ValueError, match="separate network for each of 3 robots"):
        evaluate(load_policy(trained["separate_networks"]), TunnelParams(n_robots=5, trial_duration=600.0),
                 num_trials=1, seed=0)


def test_central_critic_policy_generalizes_to_other_robot_counts(trained: dict[str, Path]) -> None:
    result = evaluate(load_policy(trained["central_critic"]), TunnelParams(n_robots=5, trial_duration=600.0),
                      num_trials=2, seed=0)
    assert result.n_robots == 5 and np.isfinite(result.mass_g).all()


def test_method_flags_are_validated() -> None:
    with pytest.raises(ValueError, match="latent_dim"):
        MaskablePPOConfig(latent_dim=-2).validate()
    with pytest.raises(ValueError, match="hidden layer"):
        MaskablePPOConfig(central_critic=True, net_arch=()).validate()


def test_benchmark_runs_separate_networks_only_with_their_robot_count(trained: dict[str, Path]) -> None:
    from tunnel_marl.evaluation import benchmark as bm
    from tunnel_marl.evaluation.benchmark_config import BenchmarkConfig
    from tunnel_marl.evaluation.benchmark_report import markdown_report
    from tunnel_marl.policies.catalog import resolve_policies

    cfg = BenchmarkConfig.quick_config(trials=2, generalization_trials=2, duration_s=300.0,
                                       generalization_robots=(2,), fixed_lengths=(5.0,), headroom=False)
    policies = resolve_policies([trained["separate_networks"]], shipped=False)
    payload = bm.run_benchmark(cfg, policies, progress=False)
    mine = {(r["setting"], r["robots"]) for r in payload["records"] if r["kind"] == "learned"}
    assert mine == {("growing", 3), ("fixed_5BL", 3)}
    assert "separate network for each of 3 robots" in markdown_report(payload)


def test_methods_script_measures_every_method_from_its_final_model(tmp_path: Path) -> None:
    from tunnel_marl.experiments import methods

    cfg = methods.Config.quick(out=str(tmp_path / "out"))
    cfg.methods = ("shared", "es_index")
    data = methods.main(cfg)
    names = [r["name"] for r in data["rows"]]
    assert names == ["adaptive", "best_unequal", "random_roles", "shared", "es_index"]
    bound = data["rows"][2]
    assert bound["mass_g"]["mean"] >= max(bound["mass_k_working_g"][-1], 0.0) - 1e-9   # a = 1 is on the grid
    base = data["rows"][0]["mass_g"]["mean"]
    for r in data["rows"][3:]:
        assert [s["seed"] for s in r["seeds"]] == list(cfg.seeds)
        for s in r["seeds"]:
            run = Path(cfg.runs) / f"{r['name']}-s{s['seed']}"
            assert not (run / "best.zip").exists()            # no checkpoint selection
            model = run / ("model.json" if r["recipe"] == "es" else "model.zip")
            again = evaluate(load_policy(model), methods.make_params(), cfg.trials, cfg.eval_seed,
                             duration=cfg.hours * 3600)
            assert s["mass_g"]["mean"] == pytest.approx(float(again.mass_g.mean()))
            assert s["ratio_to_adaptive"] == pytest.approx(s["mass_g"]["mean"] / base)
        ratios = [s["ratio_to_adaptive"] for s in r["seeds"]]
        assert r["ratio_to_adaptive"] == pytest.approx(np.mean(ratios))
        assert r["ratio"]["spread"] == pytest.approx(np.std(ratios, ddof=1))
    assert data["rows"][3]["seeds"][0]["training"]["timesteps"] >= cfg.timesteps
    assert data["rows"][4]["seeds"][0]["training"]["generations"] == cfg.generations
    assert (tmp_path / "out" / methods.TABLE).read_text() == methods.render(data)
    # the page's command makes this page: the methods it chose, not every method
    assert "Command: `python experiments/methods.py --methods shared es_index --runs " in data["table"]
    kept = {**data, "config": {**data["config"], "keep": ["docs/methods/methods.json"]}}
    assert "--methods shared es_index --keep docs/methods/methods.json --runs " in methods.render(kept)
    every = {**data, "config": {**data["config"], "methods": list(methods.METHODS)}}
    assert "--methods" not in methods.render(every)
    assert {k: data[k] for k in provenance()} == provenance() and provenance_line(data) in data["table"]
    copies = sorted(p.name for p in (tmp_path / "out" / methods.MODELS).iterdir())
    assert copies == ["es_index-s0.json", "es_index-s1.json", "shared-s0.zip", "shared-s1.zip"]
    again = methods.main(cfg)
    assert again["rows"][3]["seeds"] == data["rows"][3]["seeds"]   # finished runs are kept, not retrained

    # a run of one method keeps the other rows of an earlier page, with their model files
    keep = tmp_path / "kept.json"
    keep.write_text((tmp_path / "out" / methods.DATA).read_text())
    (tmp_path / "models").mkdir()
    for name in copies:
        (tmp_path / "models" / name).write_bytes((tmp_path / "out" / methods.MODELS / name).read_bytes())
    cfg2 = methods.Config.quick(out=str(tmp_path / "out2"))
    cfg2.runs, cfg2.methods, cfg2.keep = cfg.runs, ("es_index",), (str(keep),)
    merged = methods.main(cfg2)
    assert [r["name"] for r in merged["rows"]] == names
    assert merged["rows"][3] == json.loads(keep.read_text())["rows"][3]
    assert sorted(p.name for p in (tmp_path / "out2" / methods.MODELS).iterdir()) == copies

    # seeds measured in separate runs make one row: seed 1 now, seed 0 kept
    cfg3 = methods.Config.quick(out=str(tmp_path / "out3"))
    cfg3.runs, cfg3.methods, cfg3.seeds, cfg3.keep = cfg.runs, ("shared",), (1,), (str(keep),)
    joined = methods.main(cfg3)
    assert joined["rows"][3] == data["rows"][3] and joined["rows"][4] == data["rows"][4]
    assert "kept the other seeds from `" in joined["table"] and \
        "kept.json` (`--keep`; measured again)" in joined["table"]
    # a kept seed is measured again: numbers measured against another Adaptive rule never reach the page
    page = json.loads(keep.read_text())
    stale = json.loads(keep.read_text())
    for r in stale["rows"]:
        for s in r.get("seeds", []):
            s["mass_g"]["mean"] *= 0.5
            s["ratio_to_adaptive"] *= 0.5
    stale["rows"][0]["mass_g"]["mean"] *= 0.9
    keep.write_text(json.dumps(stale))
    runs = tmp_path / "no-training"
    cfg4 = methods.Config.quick(out=str(tmp_path / "out4"))
    cfg4.runs, cfg4.methods, cfg4.keep = str(runs), ("shared", "es_index"), (str(keep),)
    cfg4.measure_only = True
    remeasured = methods.main(cfg4)
    assert not runs.exists()   # --measure-only trains nothing
    assert remeasured["rows"][3:] == data["rows"][3:]
    assert "--measure-only --keep " in remeasured["table"] and "trained no method" in remeasured["table"]
    keep.write_text(json.dumps(page))
    cfg4.seeds = (0, 1, 2)
    with pytest.raises(ValueError, match="lack shared seed 2, es_index seed 2"):
        methods.main(cfg4)
    with pytest.raises(ValueError, match="give at least one --keep FILE"):
        methods.check(methods.Config(measure_only=True))
    (tmp_path / "models" / "shared-s0.zip").rename(tmp_path / "models" / "moved.zip")
    with pytest.raises(ValueError, match=r"the model file models/shared-s0.zip of shared seed 0 is missing"):
        methods.main(cfg3)
    (tmp_path / "models" / "moved.zip").rename(tmp_path / "models" / "shared-s0.zip")
    wrong = json.loads(keep.read_text())
    wrong["rows"][3]["flags"] = {"latent_dim": 4}
    keep.write_text(json.dumps(wrong))
    with pytest.raises(ValueError, match="shared was trained with flags"):
        methods.main(cfg3)
    # a page or a run of another environment version is refused, before any work
    page = json.loads((tmp_path / "out" / methods.DATA).read_text())
    keep.write_text(json.dumps({**page, "env_version": 1}))
    with pytest.raises(ValueError, match=r"kept.json: measured on tunnel_marl_v1, not on the installed"):
        methods.main(cfg3)
    info = Path(cfg.runs) / "shared-s1" / "config.json"
    info.write_text(json.dumps({**json.loads(info.read_text()), "env_version": 1}))
    cfg3.keep = ()
    with pytest.raises(ValueError, match=r"shared-s1 holds a run trained on tunnel_marl_v1, not on the"):
        methods.main(cfg3)
    with pytest.raises(ValueError, match="unknown method"):
        methods.check(methods.Config(methods=("nope",)))
    with pytest.raises(ValueError, match="seeds"):
        methods.check(methods.Config(seeds=(0, 0)))


def test_methods_script_refuses_a_run_of_another_method(tmp_path: Path) -> None:
    from tunnel_marl.experiments import methods

    cfg = methods.Config.quick(out=str(tmp_path / "out"))
    cfg.methods = ("latent",)
    run = Path(cfg.runs) / "latent-s0"
    get_recipe("maskable_ppo").main(MaskablePPOConfig.quick(out=str(run), timesteps=cfg.timesteps))
    with pytest.raises(ValueError, match="not the method latent"):
        methods.main(cfg)


def test_cli_train_takes_the_method_flags(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import json

    from tunnel_marl import cli

    out = tmp_path / "run"
    assert cli.main(["train", "--recipe", "maskable_ppo", "--quick", "--timesteps", "200", "--central-critic",
                     "--latent-dim", "2", "--out", str(out), "--no-progress"]) == 0
    assert json.loads((out / "config.json").read_text())["policy"] == "TunnelPolicy"
    assert load_policy(out / "model.zip").layout == InputLayout(latent_dim=2, central_critic=True, n_robots=3)
    assert cli.main(["train", "--recipe", "ppo", "--quick", "--timesteps", "200", "--separate-networks",
                     "--out", str(tmp_path / "ppo")]) == 2
    assert "--separate-networks is a flag of the maskable_ppo recipe" in capsys.readouterr().err
    assert not (tmp_path / "ppo").exists()
