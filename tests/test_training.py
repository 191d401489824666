"""Training recipes (tunnel_marl.training.recipes) on tunnel_marl.training.driver, resume, the
training curve, SB3Policy / load_policy (deterministic, stochastic, recurrent), ``tunnel-marl train``
(every recipe and every field of its config)."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("sb3_contrib")

from tunnel_marl import cli  # noqa: E402
from tunnel_marl._version import provenance  # noqa: E402
from tunnel_marl.evaluation.evaluate import evaluate  # noqa: E402
from tunnel_marl.model import core  # noqa: E402
from tunnel_marl.model.params import TunnelParams  # noqa: E402
from tunnel_marl.model.spaces import OBS, OBS_DIM, Action  # noqa: E402
from tunnel_marl.policies.learned import SB3Policy, SB3PolicyState, load_policy, saved_algorithm  # noqa: E402
from tunnel_marl.training import driver as training  # noqa: E402
from tunnel_marl.training import recipes  # noqa: E402

WAIT_S = 600
"""s a subprocess of a test may take: about 10 s alone, generous for a busy 2-core machine."""

RECIPES = ("maskable_ppo", "ppo", "recurrent_ppo")
CLASSES = {"maskable_ppo": "MaskablePPO", "ppo": "PPO", "recurrent_ppo": "RecurrentPPO"}
FIRST, SECOND = 200, 500
EVAL_PARAMS = TunnelParams(trial_duration=600)


def _recorder() -> Any:
    """An SB3 callback keeping, per rollout, the VecMonitor episode returns of the slots that finished."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Recorder(BaseCallback):
        def _on_training_start(self) -> None:
            self.rollouts: list[dict[str, Any]] = []
            self.pending: list[list[float]] = []   # per finished tunnel: its slots' returns

        def _on_step(self) -> bool:
            dones, infos = self.locals["dones"], self.locals["infos"]
            n = self.training_env.unwrapped.n_robots
            by_tunnel: dict[int, list[float]] = {}
            for slot in np.flatnonzero(dones):
                by_tunnel.setdefault(int(slot) // n, []).append(float(infos[slot]["episode"]["r"]))
            self.pending.extend(by_tunnel.values())
            return True

        def _on_rollout_end(self) -> None:
            self.rollouts.append({"timesteps": int(self.num_timesteps), "tunnels": self.pending})
            self.pending = []

    return Recorder()


def _quick_run(name: str, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A quick run of one recipe through its ``main`` (FIRST timesteps), then resumed to SECOND."""
    recipe = recipes.get_recipe(name)
    out = tmp_path_factory.mktemp(name)
    cfg = recipe.config.quick(timesteps=FIRST, out=str(out), seed=3)
    rec = _recorder()
    with pytest.MonkeyPatch.context() as mp:   # main() -> train(cfg, ALGO) with the recorder added
        mp.setattr(recipes, "train", lambda c, algo: training.train(c, algo, callbacks=[rec]))
        path = recipe.main(cfg)
    first = json.loads((out / "config.json").read_text())
    first_curve = training.read_curve(out / "curve.csv")
    ckpt = training.latest_checkpoint(out / "checkpoints")
    resumed_path = recipe.main(recipe.config.quick(timesteps=SECOND, out=str(out), seed=3))
    second = json.loads((out / "config.json").read_text())
    return {"name": name, "recipe": recipe, "out": out, "cfg": cfg, "path": path, "first": first,
            "first_curve": first_curve, "ckpt": ckpt, "recorded": rec.rollouts, "resumed_path": resumed_path,
            "second": second, "curve": training.read_curve(out / "curve.csv")}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """``runs(name)``: the quick run of recipe ``name``, made once per module."""
    cache: dict[str, dict] = {}

    def get(name: str) -> dict:
        if name not in cache:
            cache[name] = _quick_run(name, tmp_path_factory)
        return cache[name]

    return get


@pytest.fixture(params=RECIPES)
def run(request: pytest.FixtureRequest, runs: Any) -> dict:
    return runs(request.param)


# ---------------------------------------------------------------------------
# the recipes end to end
# ---------------------------------------------------------------------------
def test_recipe_writes_model_config_curve_and_checkpoint(run: dict) -> None:
    out, first, cfg = run["out"], run["first"], run["cfg"]
    assert Path(run["path"]) == out / "model.zip"
    assert first["recipe"] == run["name"] and first["algorithm"] == CLASSES[run["name"]]
    assert first["config"]["timesteps"] == FIRST and first["seed"] == 3
    assert first["params"]["n_robots"] == 3 and first["params"]["trial_duration"] == 600.0
    assert first["resumed_from"] is None and first["start_timesteps"] == 0
    assert FIRST <= first["num_timesteps"] < FIRST + cfg.rollout_size
    assert math.isfinite(first["wall_time_s"]) and first["wall_time_s"] > 0
    assert run["ckpt"] is not None and run["ckpt"].name.endswith("_steps.zip")
    assert not list(out.glob(".*tmp-*")), "temporary file left behind"
    with (out / "curve.csv").open() as fh:
        assert next(csv.reader(fh)) == list(training.CURVE_COLUMNS)
    assert (out / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_curve_rows_are_the_monitored_episode_returns(run: dict) -> None:
    rows, recorded = run["first_curve"], run["recorded"]
    expected = [r for r in recorded if r["tunnels"]]
    assert rows and len(rows) == len(expected), "one row per rollout in which a trial finished"
    for row, rec in zip(rows, expected, strict=True):
        tunnels = rec["tunnels"]
        # team reward: every slot of a finished tunnel has the same return, its excavated mass
        assert all(len(t) == 3 and max(t) == min(t) for t in tunnels)
        masses = np.array([t[0] for t in tunnels])
        assert row["timesteps"] == rec["timesteps"] and row["episodes"] == len(tunnels)
        assert row["mass_g_mean"] == pytest.approx(masses.mean(), rel=1e-9)
        assert row["mass_g_std"] == pytest.approx(masses.std(), rel=1e-9, abs=1e-9)
        assert math.isfinite(row["mass_g_mean"]) and row["mass_g_mean"] > 0
    assert all(b["wall_s"] >= a["wall_s"] for a, b in zip(rows, rows[1:], strict=False))


def test_resume_continues_timesteps_and_keeps_curve_rows(run: dict) -> None:
    first, second, cfg = run["first"], run["second"], run["cfg"]
    before = second["start_timesteps"]
    assert second["resumed_from"] == str(run["ckpt"])
    assert before == first["num_timesteps"]
    after = second["num_timesteps"]
    assert SECOND <= after < SECOND + cfg.rollout_size
    assert load_policy(run["resumed_path"]).model.num_timesteps == after
    kept = [r for r in run["first_curve"] if r["timesteps"] <= before]
    curve = run["curve"]
    assert kept and curve[:len(kept)] == kept
    new = curve[len(kept):]
    assert new and all(r["timesteps"] > before for r in new)
    assert [r["timesteps"] for r in curve] == sorted({r["timesteps"] for r in curve})
    assert all(r["mass_g_mean"] > 0 and math.isfinite(r["mass_g_std"]) for r in curve)
    assert second["curve_rows"] == len(curve)


def test_saved_model_loads_as_its_own_class_and_evaluates(run: dict) -> None:
    assert saved_algorithm(run["path"]) == run["name"]
    policy = load_policy(run["path"])
    assert type(policy.model).__name__ == CLASSES[run["name"]] and policy.algo == run["name"]
    assert policy.maskable == (run["name"] == "maskable_ppo")
    assert policy.recurrent == (run["name"] == "recurrent_ppo")
    assert policy.name == "learned:model"
    result = evaluate(policy, EVAL_PARAMS, num_trials=2, seed=1)
    assert result.mass_g.shape == (2,)
    assert np.all(np.isfinite(result.mass_g)) and np.all(result.mass_g >= 0)
    again = evaluate(load_policy(run["path"]), EVAL_PARAMS, num_trials=2, seed=1)
    np.testing.assert_array_equal(result.mass_g, again.mass_g)


def test_deterministic_actions_match_sb3_predict(run: dict) -> None:
    policy = load_policy(run["path"])
    model = policy.model
    venv = training.make_env(run["cfg"])
    venv.seed(0)
    obs = venv.reset()
    mask = venv.env_method("action_masks")
    mask = np.stack(mask)
    B, N = run["cfg"].num_envs, run["cfg"].n_robots
    ours, _ = policy.act(obs.reshape(B, N, OBS_DIM), mask.reshape(B, N, 2), policy.initial_state(B, N, 0))
    if policy.maskable:
        theirs, _ = model.predict(obs, deterministic=True, action_masks=mask)
    elif policy.recurrent:
        theirs, _ = model.predict(obs, state=None, episode_start=np.ones(B * N, bool), deterministic=True)
    else:
        theirs, _ = model.predict(obs, deterministic=True)
    expected = np.where(mask[:, 1], theirs, int(Action.GO)).reshape(B, N)
    np.testing.assert_array_equal(ours, expected)


@pytest.mark.parametrize("name", RECIPES)
def test_cli_train_quick(name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    code = cli.main(["train", "--recipe", name, "--timesteps", "100", "--out", str(out),
                     "--seed", "1", "--robots", "2", "--quick", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["recipe"] == name and cfg["params"]["n_robots"] == 2 and cfg["seed"] == 1
    assert {k: cfg[k] for k in provenance()} == provenance()
    assert math.isfinite(cfg["wall_time_s"]) and (out / "model.zip").is_file()
    assert str(out / "model.zip") in capsys.readouterr().out
    policy = load_policy(out / "model.zip")
    assert type(policy.model).__name__ == CLASSES[name]
    result = evaluate(policy, TunnelParams(trial_duration=600, n_robots=2), num_trials=2, seed=1)
    assert np.all(np.isfinite(result.mass_g))


def test_resume_with_another_algorithm_raises(run: dict, tmp_path: Path) -> None:
    other = "ppo" if run["name"] != "ppo" else "maskable_ppo"
    recipe = recipes.get_recipe(other)
    with pytest.raises(ValueError, match=f"trained with {run['name']}"):
        recipe.main(recipe.config.quick(timesteps=SECOND + 500, out=str(run["out"])))


# ---------------------------------------------------------------------------
# the driver's pieces
# ---------------------------------------------------------------------------
def test_env_scales_rewards_and_passes_masks_to_maskable_ppo() -> None:
    from sb3_contrib.common.maskable.utils import get_action_masks, is_masking_supported

    import tunnel_marl

    cfg = training.RecipeConfig.quick()
    venv = training.make_env(cfg)
    base = tunnel_marl.vec_env(num_envs=cfg.num_envs, trial_duration=600.0)
    assert isinstance(venv, training.ScaleReward)
    assert is_masking_supported(venv)
    venv.seed(5)
    base.seed(5)
    np.testing.assert_array_equal(venv.reset(), base.reset())
    rng = np.random.default_rng(0)
    total = 0.0
    for _ in range(40):
        masks = get_action_masks(venv)
        np.testing.assert_array_equal(masks, base.action_masks())
        actions = (rng.random(venv.num_envs) < 0.3) & masks[:, 1]
        _, r_scaled, _, _ = venv.step(actions.astype(int))
        _, r_grams, _, _ = base.step(actions.astype(int))
        np.testing.assert_allclose(r_scaled, r_grams * training.REWARD_SCALE, rtol=1e-6)
        total += float(r_grams.sum())
    assert total > 0


@pytest.mark.parametrize("change, match", [
    ({"timesteps": 0}, "timesteps"),
    ({"batch_size": 50}, "batch_size=50 must divide"),
    ({"batch_size": 1}, "batch_size"),
    ({"batch_size": 1000}, "must divide"),
    ({"gamma": 1.5}, "gamma"),
    ({"learning_rate": 0.0}, "learning_rate"),
    ({"net_arch": (16, 0)}, "net_arch"),
    ({"reward": "solo"}, "reward"),
    ({"seed": -1}, "seed"),
    ({"num_envs": 0}, "num_envs"),
    ({"param_overrides": {"no_such_param": 1}}, "no_such_param"),
])
def test_bad_config_raises_before_writing(change: dict, match: str, tmp_path: Path) -> None:
    out = tmp_path / "o"
    cfg = training.RecipeConfig.quick(out=str(out), **change)
    with pytest.raises(ValueError, match=match):
        training.train(cfg, "ppo")
    assert not out.exists()


def test_unknown_algorithm_and_recurrent_settings_raise(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown algorithm 'a2c'"):
        training.train(training.RecipeConfig.quick(out=str(tmp_path / "a")), "a2c")
    rppo = recipes.get_recipe("recurrent_ppo")
    for bad, match in (({"shared_lstm": True}, "exclude each other"),
                       ({"lstm_hidden_size": 0}, "lstm_hidden")):
        with pytest.raises(ValueError, match=match):
            rppo.main(rppo.config.quick(out=str(tmp_path / "r"), **bad))
    assert not (tmp_path / "r").exists()


def _train_args(*argv: str) -> Any:
    return cli.build_parser().parse_args(["train", *argv])


@pytest.mark.parametrize("name", recipes.RECIPE_NAMES)
def test_train_takes_every_field_of_every_recipe(name: str, tmp_path: Path) -> None:
    """Every recipe, RLlib's included, runs through ``tunnel-marl train --recipe NAME``, and every field
    of its config but ``out`` and ``progress`` (``--out``, ``--no-progress``) is a flag there."""
    recipe = recipes.get_recipe(name)
    out = str(tmp_path / "o")
    got, cfg = cli.train_config(_train_args("--recipe", name, "--quick", "--seed", "2", "--out", out))
    assert got is recipe and isinstance(cfg, recipe.config) and cfg == recipe.config.quick(seed=2, out=out)
    flags = {a.dest for a in cli.build_parser()._subparsers._group_actions[0].choices["train"]._actions}
    fields = {f.name for f in dataclasses.fields(recipe.config)}
    assert fields - {"out", "progress"} <= flags
    assert recipe.budget in fields
    budget = cli.train_flag(recipe.budget)
    with pytest.raises(ValueError, match=rf"^{budget} N \(the total budget\) is required"):
        cli.train_config(_train_args("--recipe", name, "--out", out))


def test_train_refuses_a_flag_of_another_recipe(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "o")
    for argv, message in (
            (["--recipe", "rllib_ppo", "--quick", "--timesteps", "9"],
             "--timesteps is a flag of the maskable_ppo, ppo and recurrent_ppo recipes, not of rllib_ppo"),
            (["--recipe", "ppo", "--quick", "--iterations", "9"],
             "--iterations is a flag of the rllib_ppo recipe"),
            (["--recipe", "ppo", "--quick", "--lstm-hidden-size", "9"],
             "--lstm-hidden-size is a flag of the recurrent_ppo recipe, not of ppo")):
        assert cli.main(["train", *argv, "--out", out]) == 2
        assert message in _one_error_line(capsys)
    assert not (tmp_path / "o").exists()


def test_recipe_defaults_and_quick() -> None:
    mppo, ppo, rppo = (recipes.get_recipe(n) for n in RECIPES)
    d = mppo.config()
    assert (d.num_envs, d.n_steps, d.batch_size, d.n_epochs, d.ent_coef) == (16, 64, 512, 10, 0.01)
    assert ppo.config().n_steps == d.n_steps and ppo.config().out == "runs/ppo"
    r = rppo.config()
    assert (r.n_steps, r.batch_size, r.lstm_hidden_size, r.net_arch) == (128, 1024, 64, (64,))
    assert r.policy_kwargs()["lstm_hidden_size"] == 64
    for n_robots in (1, 2, 3, 5, 7):   # the default batch sizes divide the rollout for any team size
        for cls in (mppo.config, ppo.config, rppo.config):
            cls(n_robots=n_robots).validate()
            cls.quick(n_robots=n_robots).validate()
    q = rppo.config.quick()
    assert q.timesteps == 300 and q.lstm_hidden_size == 8 and q.param_overrides == {"trial_duration": 600.0}
    assert rppo.config.quick().param_overrides is not q.param_overrides


def test_train_builds_the_config_from_its_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "x")
    recipe, cfg = cli.train_config(_train_args(
        "--recipe", "recurrent_ppo", "--timesteps", "5", "--net-arch", "8,8", "--no-tensorboard",
        "--robots", "2", "--param", "trial_duration=900", "--lstm-hidden-size", "4",
        "--learning-rate", "1e-3", "--out", out))
    assert isinstance(cfg, recipe.config) and recipe.name == "recurrent_ppo"
    assert (cfg.timesteps, cfg.net_arch, cfg.tensorboard, cfg.n_robots) == (5, (8, 8), False, 2)
    assert cfg.param_overrides == {"trial_duration": 900.0} and cfg.lstm_hidden_size == 4
    assert cfg.learning_rate == 1e-3 and cfg.out == out and cfg.n_steps == 128 and cfg.progress
    _, quick = cli.train_config(_train_args("--recipe", "recurrent_ppo", "--quick", "--seed", "4",
                                            "--out", out, "--no-progress"))
    assert quick.timesteps == 300 and quick.seed == 4 and not quick.progress
    _, rllib = cli.train_config(_train_args("--recipe", "rllib_ppo", "--iterations", "3", "--hidden", "8,4",
                                            "--lambda", "0.9", "--address", "auto", "--out", out))
    assert (rllib.iterations, rllib.hidden, rllib.lambda_, rllib.address) == (3, (8, 4), 0.9, "auto")
    assert cli.main(["train", "--help"]) == 0
    helptext = capsys.readouterr().out
    assert "BPTT window" in helptext and "--no-shared-lstm" in helptext and "--param NAME=VALUE" in helptext
    assert "rllib_ppo" in helptext and "--num-env-runners" in helptext
    with pytest.raises(SystemExit):
        _train_args("--recipe", "ppo", "--net-arch", "a,b", "--out", out)


QUICK_PPO = ["train", "--recipe", "ppo", "--quick", "--no-progress"]


def test_training_seeds_fit_numpys_legacy_generator(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """SB3 seeds numpy's legacy generator (32 bits) with the seed, and a resume with the seed plus the
    timesteps done: the largest seed trains and resumes; one more is refused before any work, as is a
    selection seed the evaluation would refuse after training."""
    out = tmp_path / "run"
    top = str(2**32 - 1)
    for budget in ("200", "500"):
        assert cli.main([*QUICK_PPO, "--seed", top, "--timesteps", budget, "--select-trials", "0",
                         "--out", str(out)]) == 0, capsys.readouterr().err
    assert json.loads((out / "config.json").read_text())["start_timesteps"] > 0   # it resumed
    for flags, word in ((["--seed", str(2**32)], "--seed"), (["--select-seed", str(2**64)], "select_seed")):
        assert cli.main([*QUICK_PPO, *flags, "--out", str(tmp_path / "o")]) == 2
        assert word in _one_error_line(capsys)
    assert not (tmp_path / "o").exists()
    with pytest.raises(ValueError, match=r"^select_seed must be a non-negative integer <= 2\*\*64 - 1"):
        recipes.PPOConfig.quick(select_seed=2**64).validate()   # refused before training, not after
    recipes.RLlibConfig(seed=2**32 - 2, num_env_runners=1).validate()
    with pytest.raises(ValueError, match=r"n_robots and --param n_robots=5 disagree"):   # one value, not two
        recipes.RLlibConfig(n_robots=3, param_overrides={"n_robots": 5}).validate()
    with pytest.raises(ValueError, match=r"seed \+ num_env_runners must be <= 2\*\*32 - 1"):
        recipes.RLlibConfig(seed=2**32 - 1, num_env_runners=1).validate()
    with pytest.raises(ValueError, match=r"^seed must be a non-negative integer <= 2\*\*32 - 1"):
        recipes.RLlibConfig(seed=2**32, num_env_runners=0).validate()


def test_plot_curve_without_rows_and_bad_curve(tmp_path: Path) -> None:
    (tmp_path / "curve.csv").write_text(",".join(training.CURVE_COLUMNS) + "\n")
    png = training.plot_curve(tmp_path)
    assert png == tmp_path / "curve.png" and png.read_bytes()[:4] == b"\x89PNG"
    (tmp_path / "curve.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not a training curve"):
        training.read_curve(tmp_path / "curve.csv")


def test_training_module_imports_without_the_train_extra(tmp_path: Path) -> None:
    code = (
        "import sys\n"
        "for m in ('torch', 'stable_baselines3', 'sb3_contrib'): sys.modules[m] = None\n"
        "import tunnel_marl.training.driver as t, tunnel_marl.policies.learned as l\n"
        "t.RecipeConfig.quick().validate()\n"
        "try:\n"
        f"    t.train(t.RecipeConfig.quick(out={str(tmp_path / 'o')!r}), 'ppo')\n"
        "except ValueError as e:\n"
        "    print('MISSING', e)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=WAIT_S)
    assert res.returncode == 0, res.stderr
    assert "MISSING training with ppo needs torch" in res.stdout and "pip install" in res.stdout


def test_plain_ppo_needs_no_sb3_contrib() -> None:
    code = (
        "import sys\n"
        "sys.modules['sb3_contrib'] = None\n"
        "from tunnel_marl.policies.learned import algorithm_class\n"
        "print(algorithm_class('ppo').__name__)\n"
        "try:\n"
        "    algorithm_class('maskable_ppo', purpose='training')\n"
        "except ValueError as e:\n"
        "    print('MISSING', e)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=WAIT_S)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("PPO\n")
    assert "MISSING training with maskable_ppo needs torch and sb3-contrib" in res.stdout


# ---------------------------------------------------------------------------
# SB3Policy: masks, stochastic sampling, recurrent state
# ---------------------------------------------------------------------------
class _FixedProbs(SB3Policy):
    """An SB3Policy whose model always gives the probabilities ``p`` (no SB3 model behind it)."""

    def __init__(self, p: list[float], deterministic: bool = True) -> None:
        super().__init__(None, name="fixed", deterministic=deterministic)
        self.p = np.asarray(p, float)

    def action_probs(self, obs, action_mask, lstm=None, episode_start=None):
        assert obs.ndim == 2 and obs.shape[1] == OBS_DIM
        return np.tile(self.p, (obs.shape[0], 1)), None


def test_go_where_no_decision_pending() -> None:
    B, N = 2, 3
    obs = np.zeros((B, N, OBS_DIM), np.float32)
    mask = np.ones((B, N, 2), np.int8)
    mask[0, 1, 1] = 0
    mask[1, 0, 1] = 0
    mask[1, 2, 1] = 0
    for policy in (_FixedProbs([0.1, 0.9]), _FixedProbs([0.0, 1.0], deterministic=False)):
        actions, state = policy.act(obs, mask, policy.initial_state(B, N, 0))
        assert actions.dtype == np.int64 and actions.shape == (B, N)
        expected = np.where(mask[..., 1] == 1, int(Action.YIELD), int(Action.GO))
        np.testing.assert_array_equal(actions, expected)
        assert isinstance(state, SB3PolicyState)


def test_stochastic_sampling_respects_the_mask_and_the_probabilities() -> None:
    B, N = 400, 3
    obs = np.zeros((B, N, OBS_DIM), np.float32)
    mask = np.ones((B, N, 2), np.int8)
    mask[:, 0, 1] = 0          # robot 0: no decision -> GO
    mask[:, 1, 0] = 0          # robot 1: only YIELD allowed -> YIELD
    policy = _FixedProbs([0.7, 0.3], deterministic=False)
    actions, _ = policy.act(obs, mask, policy.initial_state(B, N, seed=11))
    assert np.all(actions[:, 0] == int(Action.GO)) and np.all(actions[:, 1] == int(Action.YIELD))
    frac = (actions[:, 2] == int(Action.YIELD)).mean()
    assert abs(frac - 0.3) < 4 * math.sqrt(0.3 * 0.7 / B)
    det, _ = _FixedProbs([0.7, 0.3]).act(obs, mask, None)
    assert np.all(det[:, 2] == int(Action.GO)) and np.all(det[:, 1] == int(Action.YIELD))


def test_stochastic_policy_is_reproducible_and_differs_from_deterministic(runs: Any) -> None:
    import torch

    run = runs("maskable_ppo")
    stoch = load_policy(run["path"], deterministic=False)
    det = load_policy(run["path"])
    assert not stoch.deterministic and det.deterministic
    B, N = 64, 3
    rng = np.random.default_rng(0)
    obs = rng.uniform(0, 1, (B, N, OBS_DIM)).astype(np.float32)
    mask = np.ones((B, N, 2), np.int8)
    torch.manual_seed(0)
    a1, _ = stoch.act(obs, mask, stoch.initial_state(B, N, seed=7))
    after = torch.rand(1)
    torch.manual_seed(0)
    assert torch.rand(1) == after, "sampling must not use torch's global RNG"
    a2, _ = stoch.act(obs, mask, stoch.initial_state(B, N, seed=7))
    a3, _ = stoch.act(obs, mask, stoch.initial_state(B, N, seed=8))
    d, _ = det.act(obs, mask, det.initial_state(B, N, seed=7))
    np.testing.assert_array_equal(a1, a2)
    assert (a1 != a3).any() and (a1 != d).any()
    probs, _ = det.action_probs(obs.reshape(B * N, OBS_DIM), mask.reshape(B * N, 2))
    np.testing.assert_array_equal(d.ravel(), probs.argmax(axis=1))

    r1 = evaluate(stoch, EVAL_PARAMS, num_trials=2, seed=1)
    r2 = evaluate(load_policy(run["path"], deterministic=False), EVAL_PARAMS, num_trials=2, seed=1)
    np.testing.assert_array_equal(r1.mass_g, r2.mass_g)
    np.testing.assert_array_equal(r1.trips, r2.trips)
    r3 = evaluate(stoch, EVAL_PARAMS, num_trials=2, seed=2)
    rd = evaluate(det, EVAL_PARAMS, num_trials=2, seed=1)
    assert not np.array_equal(r1.trips, r3.trips) or not np.array_equal(r1.mass_g, r3.mass_g)
    assert not np.array_equal(r1.trips, rd.trips) or not np.array_equal(r1.mass_g, rd.mass_g)


def test_recurrent_state_advances_only_for_tunnels_with_a_decision(runs: Any) -> None:
    run = runs("recurrent_ppo")
    policy = load_policy(run["path"])
    B, N = 3, 3
    rng = np.random.default_rng(1)
    obs1 = rng.uniform(0, 1, (B, N, OBS_DIM)).astype(np.float32)
    obs2 = rng.uniform(0, 1, (B, N, OBS_DIM)).astype(np.float32)
    s0 = policy.initial_state(B, N, seed=0)
    assert s0.episode_start.all() and not s0.lstm[0].any()

    m1 = np.ones((B, N, 2), np.int8)
    m1[2, :, 1] = 0                                # tunnel 2: nobody decides
    _, s1 = policy.act(obs1, m1, s0)
    h1 = s1.lstm[0].reshape(-1, B, N, s1.lstm[0].shape[-1])
    assert np.abs(h1[:, :2]).min() > 0 and not h1[:, 2].any()
    np.testing.assert_array_equal(s1.episode_start.reshape(B, N), [[False] * 3, [False] * 3, [True] * 3])
    assert not s0.lstm[0].any(), "act must not change the state it was given"

    m2 = np.zeros((B, N, 2), np.int8)
    m2[..., 0] = 1
    m2[0, 1, 1] = 1                                # tunnel 0: robot 1 decides
    m2[2, 0, 1] = 1                                # tunnel 2: robot 0 decides
    a2, s2 = policy.act(obs2, m2, s1)
    for k in (0, 1):                               # hidden and cell state
        before = s1.lstm[k].reshape(-1, B, N, s1.lstm[k].shape[-1])
        now = s2.lstm[k].reshape(-1, B, N, s2.lstm[k].shape[-1])
        np.testing.assert_array_equal(now[:, 1], before[:, 1])   # tunnel 1 kept exactly
        assert (now[:, 0] != before[:, 0]).all(axis=-1).all()     # all slots of tunnel 0 advanced,
        assert (now[:, 2] != before[:, 2]).all(axis=-1).all()     # including robots without a decision
    assert not s2.episode_start.any()
    assert a2[1].tolist() == [0, 0, 0] and a2[0, 0] == a2[0, 2] == int(Action.GO)

    # each tunnel's LSTM saw exactly its own observation sequence: compare with one tunnel alone
    for b, seq in ((0, [obs1[0], obs2[0]]), (1, [obs1[1]]), (2, [obs2[2]])):
        alone = policy.initial_state(1, N, seed=0)
        full = np.ones((1, N, 2), np.int8)
        for o in seq:
            _, alone = policy.act(o[None], full, alone)
        np.testing.assert_allclose(s2.lstm[0][:, b * N:(b + 1) * N], alone.lstm[0], atol=1e-6)
        np.testing.assert_allclose(s2.lstm[1][:, b * N:(b + 1) * N], alone.lstm[1], atol=1e-6)


def test_recurrent_act_matches_sb3_predict_over_a_sequence(runs: Any) -> None:
    run = runs("recurrent_ppo")
    policy = load_policy(run["path"])
    model = policy.model
    B, N = 4, 3
    rng = np.random.default_rng(2)
    state, sb3_state = policy.initial_state(B, N), None
    start = np.ones(B * N, bool)
    for _ in range(5):
        obs = rng.uniform(0, 1, (B, N, OBS_DIM)).astype(np.float32)
        mask = np.ones((B, N, 2), np.int8)
        actions, state = policy.act(obs, mask, state)
        expected, sb3_state = model.predict(obs.reshape(B * N, OBS_DIM), state=sb3_state, episode_start=start,
                                            deterministic=True)
        start = np.zeros(B * N, bool)
        np.testing.assert_array_equal(actions.ravel(), expected)
        np.testing.assert_allclose(state.lstm[0], sb3_state[0], atol=1e-6)


def test_act_checks_shapes_and_state(runs: Any) -> None:
    run = runs("ppo")
    policy = load_policy(run["path"])
    obs = np.zeros((2, 3, OBS_DIM), np.float32)
    with pytest.raises(ValueError, match="action_mask"):
        policy.act(obs, np.ones((2, 3, 3)), None)
    with pytest.raises(ValueError, match="obs must have shape"):
        policy.act(obs[..., :5], np.ones((2, 3, 2)), None)
    with pytest.raises(ValueError, match="initial_state"):
        policy.act(obs, np.ones((2, 3, 2)), policy.initial_state(3, 3))
    obs[..., OBS["decision"]] = 0.0
    mask = np.zeros((2, 3, 2), np.int8)
    mask[..., 0] = 1
    actions, _ = policy.act(obs, mask, None)
    assert np.all(actions == int(Action.GO))


# ---------------------------------------------------------------------------
# load_policy errors
# ---------------------------------------------------------------------------
def _rewrite_zip(src: Path, dst: Path, replace: dict[str, bytes | None]) -> None:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.namelist():
            data = replace.get(item, zin.read(item))
            if data is not None:
                zout.writestr(item, data)


def test_corrupt_or_missing_model_raises(runs: Any, tmp_path: Path) -> None:
    run = runs("maskable_ppo")
    bad = tmp_path / "broken.zip"
    bad.write_bytes(b"this is not a zip file")
    with pytest.raises(ValueError, match="broken.zip"):
        load_policy(bad)
    with pytest.raises(ValueError, match="no model file"):
        load_policy(tmp_path / "absent.zip")
    src = Path(run["path"])
    _rewrite_zip(src, tmp_path / "nodata.zip", {"data": None})
    with pytest.raises(ValueError, match="nodata.zip is not a Stable-Baselines3"):
        load_policy(tmp_path / "nodata.zip")
    _rewrite_zip(src, tmp_path / "badweights.zip", {"policy.pth": b"garbage"})
    with pytest.raises(ValueError, match="cannot load a MaskablePPO model from .*badweights.zip"):
        load_policy(tmp_path / "badweights.zip")
    data = json.loads(zipfile.ZipFile(src).read("data"))
    data["policy_class"]["__module__"] = "somewhere.else"
    _rewrite_zip(src, tmp_path / "other.zip", {"data": json.dumps(data).encode()})
    with pytest.raises(ValueError, match="somewhere.else"):
        load_policy(tmp_path / "other.zip")
    data = json.loads(zipfile.ZipFile(src).read("data"))
    del data["clip_range"]                            # e.g. an A2C zip: same policy module, no clip_range
    _rewrite_zip(src, tmp_path / "a2c.zip", {"data": json.dumps(data).encode()})
    with pytest.raises(ValueError, match="holds no"):
        load_policy(tmp_path / "a2c.zip")


# ---------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------
def test_cli_unknown_recipe_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli.main(["train", "--recipe", "nosuch", "--timesteps", "10", "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err
    assert "nosuch" in err and all(name in err for name in RECIPES)
    assert not (tmp_path / "o").exists()


def test_recipe_tensorboard_and_progress(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    recipe = recipes.get_recipe("ppo")
    out = tmp_path / "tb_run"
    recipe.main(recipe.config.quick(timesteps=50, out=str(out), tensorboard=True, progress=True))
    captured = capsys.readouterr()
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        assert "tensorboard is not installed" in captured.out
        assert not (out / "tb").exists()
    else:
        assert any((out / "tb").rglob("events.out.tfevents.*"))
    assert "ppo" in captured.err   # the tqdm bar's description
    assert (out / "model.zip").is_file()


def test_cli_train_missing_dependencies(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "sb3_contrib", None)   # makes `import sb3_contrib` fail
    code = cli.main(["train", "--recipe", "maskable_ppo", "--timesteps", "10", "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert "train" in err and "pip install" in err and err.count("\n") == 1



def test_core_observe_feeds_act(runs: Any) -> None:
    """The evaluation loop's own observations (core.observe of fresh tunnels) go through act."""
    run = runs("recurrent_ppo")
    policy = load_policy(run["path"], deterministic=False)
    state = core.init_state(EVAL_PARAMS, 2)
    obs, mask = core.observe(EVAL_PARAMS, state)
    actions, pstate = policy.act(obs, mask, policy.initial_state(2, 3, seed=0))
    assert actions.shape == (2, 3) and set(actions.ravel().tolist()) <= {0, 1}
    assert not pstate.episode_start[np.repeat(mask[..., 1].any(axis=1), 3)].any()


def test_scaled_observation_brings_counters_and_lengths_to_order_one() -> None:
    pytest.importorskip("stable_baselines3")
    import gymnasium
    import torch

    from tunnel_marl.envs.sb3_features import ScaledObservation, observation_scale
    from tunnel_marl.envs.shared import observation_bounds
    from tunnel_marl.model.spaces import OBS, OBS_DIM

    low, high = observation_bounds()
    extractor = ScaledObservation(gymnasium.spaces.Box(low, high, (OBS_DIM,), np.float32))
    obs = np.zeros((2, OBS_DIM), np.float32)
    obs[:, OBS["trips"]] = 120.0
    obs[:, OBS["odometry"]] = 8.0
    obs[:, OBS["robot_contact"]] = 1.0
    out = extractor(torch.as_tensor(obs)).numpy()
    assert out[0, OBS["trips"]] == pytest.approx([1.2])
    assert out[0, OBS["odometry"]] == pytest.approx([0.8])
    assert out[0, OBS["robot_contact"]] == pytest.approx([1.0])
    np.testing.assert_allclose(out, obs * observation_scale())
    with pytest.raises(ValueError, match="observation space"):
        ScaledObservation(gymnasium.spaces.Box(0.0, 1.0, (3,), np.float32))


def test_learning_rate_schedule_decays_linearly_over_the_budget() -> None:
    from tunnel_marl.training.driver import RecipeConfig, learning_rate_schedule

    lin = learning_rate_schedule(RecipeConfig(learning_rate=1e-3))
    assert lin(1.0) == pytest.approx(1e-3) and lin(0.25) == pytest.approx(2.5e-4) and lin(0.0) == 0.0
    assert learning_rate_schedule(RecipeConfig(learning_rate=1e-3, lr_schedule="constant")) == 1e-3
    with pytest.raises(ValueError, match="lr_schedule"):
        RecipeConfig(lr_schedule="cosine").validate()


def test_checkpoint_selection_copies_the_best_evaluated_checkpoint(runs: Any) -> None:
    run = runs("maskable_ppo")
    out = run["out"]
    sel = json.loads((out / training.SELECTION_NAME).read_text())
    ckpts = sorted(p.name for p in (out / "checkpoints").glob("*.zip"))
    assert sorted(Path(c["checkpoint"]).name for c in sel["candidates"]) == ckpts
    assert sel["trials"] == run["cfg"].select_trials and sel["seed"] == run["cfg"].select_seed
    best = max(sel["candidates"], key=lambda c: c["mass_g_mean"])
    assert sel["best"] == best
    assert (out / training.BEST_NAME).read_bytes() == (out / best["checkpoint"]).read_bytes()
    # the recorded mean is the evaluation's
    from tunnel_marl import TunnelParams
    from tunnel_marl.evaluation.evaluate import evaluate
    from tunnel_marl.policies.learned import load_policy

    again = evaluate(load_policy(out / best["checkpoint"]), TunnelParams(trial_duration=600.0),
                     num_trials=sel["trials"], seed=sel["seed"])
    assert again.mass_g.mean() == pytest.approx(best["mass_g_mean"])
    with pytest.raises(ValueError, match="no checkpoints"):
        training.select_checkpoint(out / "nowhere", TunnelParams(), 1, 0)


# ---------------------------------------------------------------------------
# resuming: only what the run recorded, through the safe load, with the run's settings
# ---------------------------------------------------------------------------
class _CreatesFile:
    """Unpickling this creates the file ``path`` (stands for any code a pickle may run)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self) -> tuple[Any, ...]:
        return (open, (self.path, "w"))


def _plant_payload(src: Path, dst: Path, marker: Path, entry: str = "lr_schedule") -> None:
    """Copy the model zip ``src`` to ``dst`` with a pickle that creates ``marker`` when unpickled:
    as the entry ``entry`` of the ``data`` JSON, or as the weights file when ``entry="policy.pth"``."""
    import base64
    import pickle

    payload = pickle.dumps(_CreatesFile(marker))
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.namelist():
            raw = zin.read(item)
            if item == "data" and entry != "policy.pth":
                data = json.loads(raw)
                data[entry] = {":type:": "<class 'function'>",
                               ":serialized:": base64.b64encode(payload).decode()}
                raw = json.dumps(data).encode()
            elif item == "policy.pth" and entry == "policy.pth":
                raw = payload
            zout.writestr(item, raw)


QUICK_TRAIN = ["train", "--recipe", "maskable_ppo", "--quick", "--no-progress"]


@pytest.fixture(scope="module")
def quick_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished ``train --quick --timesteps 300`` run (copy it before changing it)."""
    out = tmp_path_factory.mktemp("quick") / "run"
    assert cli.main([*QUICK_TRAIN, "--timesteps", "300", "--out", str(out)]) == 0
    return out


def _copy_run(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tunnel-marl: error: "), err
    return lines[0]


def test_resume_refuses_a_checkpoint_the_run_did_not_record(quick_dir: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    marker = tmp_path / "ran"
    out = _copy_run(quick_dir, tmp_path / "run")
    latest = training.latest_checkpoint(out / "checkpoints")
    planted = out / "checkpoints" / "model_99999_steps.zip"       # a file the run never wrote
    _plant_payload(latest, planted, marker)
    assert cli.main([*QUICK_TRAIN, "--timesteps", "600", "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert "model_99999_steps.zip" in line and "--trust-model" in line
    assert not marker.exists()
    planted.unlink()
    _plant_payload(latest, latest.with_suffix(".evil"), marker)   # a recorded file, tampered with
    latest.with_suffix(".evil").replace(latest)
    assert cli.main([*QUICK_TRAIN, "--timesteps", "600", "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert latest.name in line and "sha256" in line
    assert not marker.exists()
    bare = _copy_run(quick_dir, tmp_path / "bare")                # a run without its journal
    (bare / training.JOURNAL_NAME).unlink()
    assert cli.main([*QUICK_TRAIN, "--timesteps", "600", "--out", str(bare)]) == 2
    assert "not recorded" in _one_error_line(capsys)
    assert json.loads((bare / "config.json").read_text())["timesteps"] == 300   # nothing was touched


def test_a_forged_journal_still_unpickles_nothing(quick_dir: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Whoever crafts a run directory can also write its journal: the resume's safe load is the guard."""
    from tunnel_marl.training.journal import RunJournal, digest

    marker = tmp_path / "ran"
    for entry, word in (("an_extra_entry", "trust"), ("policy.pth", "more than tensors")):
        out = _copy_run(quick_dir, tmp_path / entry)
        latest = training.latest_checkpoint(out / "checkpoints")
        _plant_payload(latest, latest.with_suffix(".evil"), marker, entry)
        latest.with_suffix(".evil").replace(latest)
        journal = RunJournal.read(out)
        journal.saved[f"checkpoints/{latest.name}"] = [digest(latest)]
        journal.write()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert cli.main([*QUICK_TRAIN, "--timesteps", "600", "--out", str(out)]) == 2
        line = _one_error_line(capsys)   # no torch warning before it
        assert latest.name in line and word in line and "weights_only" not in line, line
        assert not [w for w in caught if "torch" in w.filename], [str(w.message) for w in caught]
        assert not marker.exists()


def test_resume_unpickles_nothing(quick_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pickle

    import cloudpickle

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("unpickled an entry of a checkpoint")

    out = _copy_run(quick_dir, tmp_path / "run")
    monkeypatch.setattr(cloudpickle, "loads", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    recipe = recipes.get_recipe("maskable_ppo")
    recipe.main(recipe.config.quick(timesteps=600, out=str(out), select_trials=0))
    monkeypatch.undo()
    config = json.loads((out / "config.json").read_text())
    assert config["start_timesteps"] == 384 and config["num_timesteps"] >= 600
    policy = load_policy(out / "model.zip")
    assert policy.model.num_timesteps == config["num_timesteps"]


def test_trust_model_resumes_an_unrecorded_run_and_records_it(quick_dir: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = _copy_run(quick_dir, tmp_path / "run")
    (out / training.JOURNAL_NAME).unlink()
    assert cli.main([*QUICK_TRAIN, "--timesteps", "600", "--out", str(out), "--trust-model"]) == 0, \
        capsys.readouterr().err
    assert "resuming from" in capsys.readouterr().out
    assert cli.main([*QUICK_TRAIN, "--timesteps", "700", "--out", str(out)]) == 0, capsys.readouterr().err
    assert json.loads((out / "config.json").read_text())["num_timesteps"] >= 700


def test_resume_with_other_settings_is_refused_naming_them(quick_dir: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = _copy_run(quick_dir, tmp_path / "run")
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert cli.main([*QUICK_TRAIN, "--timesteps", "900", "--robots", "5", "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert "n_robots" in line and "5" in line and "3" in line
    for flags, name in ((["--latent-dim", "2"], "latent_dim"), (["--central-critic"], "central_critic"),
                        (["--seed", "4"], "seed")):
        assert cli.main([*QUICK_TRAIN, "--timesteps", "900", *flags, "--out", str(out)]) == 2
        assert name in _one_error_line(capsys)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    # the budget and the progress bar may differ
    assert cli.main(["train", "--recipe", "maskable_ppo", "--quick", "--timesteps", "500",
                     "--out", str(out)]) == 0, capsys.readouterr().err


def test_resume_of_a_run_of_another_environment_version_is_refused(
        quick_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tunnel_marl._version import ENV_VERSION
    from tunnel_marl.training.journal import JOURNAL_NAME

    out = _copy_run(quick_dir, tmp_path / "run")
    journal = json.loads((out / JOURNAL_NAME).read_text())
    assert journal["env_version"] == ENV_VERSION
    (out / JOURNAL_NAME).write_text(json.dumps({**journal, "env_version": ENV_VERSION - 1}))
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    for trust in ([], ["--trust-model"]):   # trust vouches for the files, not for the model they trained on
        assert cli.main([*QUICK_TRAIN, "--timesteps", "900", *trust, "--out", str(out)]) == 2
        assert f"trained on tunnel_marl_v{ENV_VERSION - 1}, not on the installed" in _one_error_line(capsys)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    legacy = {k: v for k, v in journal.items() if k != "env_version"}   # a journal from before: resumes
    (out / JOURNAL_NAME).write_text(json.dumps(legacy))
    assert cli.main([*QUICK_TRAIN, "--timesteps", "500", "--out", str(out)]) == 0, capsys.readouterr().err
    assert json.loads((out / JOURNAL_NAME).read_text())["env_version"] == ENV_VERSION


def test_a_run_interrupted_before_its_config_finishes_on_rerun(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"

    def interrupted(*args: Any, **kwargs: Any) -> None:
        raise KeyboardInterrupt   # Ctrl-C after model.zip is saved, before curve.png and config.json

    monkeypatch.setattr(training, "plot_curve", interrupted)
    assert cli.main([*QUICK_TRAIN, "--timesteps", "300", "--out", str(out)]) == 130
    monkeypatch.undo()
    assert (out / "model.zip").is_file() and not (out / "config.json").exists()
    capsys.readouterr()
    assert cli.main([*QUICK_TRAIN, "--timesteps", "300", "--out", str(out)]) == 0
    assert "already complete" not in capsys.readouterr().out
    assert (out / "curve.png").is_file() and json.loads((out / "config.json").read_text())["timesteps"] == 300
    assert cli.main([*QUICK_TRAIN, "--timesteps", "300", "--out", str(out)]) == 0
    assert "already complete" in capsys.readouterr().out


def test_quick_train_has_its_own_budget(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert cli.main([*QUICK_TRAIN, "--out", str(out)]) == 0, capsys.readouterr().err
    budget = recipes.MaskablePPOConfig.quick().timesteps
    assert json.loads((out / "config.json").read_text())["timesteps"] == budget
    assert cli.main(["train", "--recipe", "ppo", "--out", str(tmp_path / "o")]) == 2
    assert "--timesteps" in _one_error_line(capsys)
    assert not (tmp_path / "o").exists()


def test_train_refuses_the_current_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    assert cli.main([*QUICK_TRAIN, "--timesteps", "300", "--out", "."]) == 2
    assert "current directory" in _one_error_line(capsys)
    assert list(tmp_path.iterdir()) == []


def test_network_size_is_bounded_before_it_is_built(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from tunnel_marl.model import limits

    assert cli.main([*QUICK_TRAIN, "--timesteps", "300", "--latent-dim", "100000000",
                     "--out", str(tmp_path / "o")]) == 2
    assert "--latent-dim" in _one_error_line(capsys)
    monkeypatch.setattr(limits, "available_memory", lambda: 100_000_000)   # 100 MB: allows 50 MB
    cfg = recipes.MaskablePPOConfig.quick(net_arch=(4000, 4000), out=str(tmp_path / "o"))
    with pytest.raises(ValueError, match="memory"):
        recipes.get_recipe("maskable_ppo").main(cfg)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args, word", [(["--out", "FILE"], "not a directory"),
                                        (["--net-arch", "0"], "net_arch")])
def test_train_bad_input_is_one_line(tmp_path: Path, args: list[str], word: str) -> None:
    """As a user runs it (the installed ``tunnel-marl``): one line on stderr, exit status 2."""
    (tmp_path / "FILE").write_text("not a run\n")
    exe = Path(sys.executable).with_name("tunnel-marl")
    args = [str(tmp_path / a) if a == "FILE" else a for a in args]
    res = subprocess.run([str(exe), *QUICK_TRAIN, *(["--out", str(tmp_path / "o")]
                          if "--out" not in args else []), *args],
                         capture_output=True, text=True, timeout=300)   # generous: a cold import of torch
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith("tunnel-marl: error: ") and word in lines[0]


def test_a_fresh_run_never_writes_into_another_recipes_run(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """An RLlib run has no checkpoints/ to resume, yet its directory is not free for an SB3 run."""
    from tunnel_marl.training.journal import RunJournal

    out = tmp_path / "rllib_run"
    out.mkdir()
    RunJournal.start(out, "rllib_ppo", {"n_robots": 3})
    (out / "config.json").write_text("{}\n")
    assert cli.main([*QUICK_TRAIN, "--out", str(out)]) == 2
    assert "trained with rllib_ppo" in _one_error_line(capsys)
    assert sorted(p.name for p in out.iterdir()) == ["config.json", training.JOURNAL_NAME]


def test_a_safe_resume_trains_as_the_trusted_one(quick_dir: Path, tmp_path: Path) -> None:
    """The safe load rebuilds what training needs (schedules, buffers) from the config: the resumed
    run's weights are those of a resume through SB3's own unpickling load, bit for bit."""
    import torch

    recipe = recipes.get_recipe("maskable_ppo")
    weights = []
    for trust in (False, True):
        out = _copy_run(quick_dir, tmp_path / f"trust_{trust}")
        recipe.main(recipe.config.quick(timesteps=600, out=str(out), select_trials=0, trust_model=trust))
        weights.append(load_policy(out / "model.zip").model.policy.state_dict())
    assert weights[0].keys() == weights[1].keys()
    for key in weights[0]:
        assert torch.equal(weights[0][key], weights[1][key]), key



def test_a_model_file_names_no_path_of_the_machine_that_trained_it(tmp_path: Path) -> None:
    """With TensorBoard logging on, model.zip and every checkpoint leave out the run's absolute
    ``tensorboard_log``; a resume logs to the run's own directory again."""
    pytest.importorskip("tensorboard")
    from tunnel_marl.training.recipes import MaskablePPOConfig, get_recipe

    out = tmp_path / "r"
    get_recipe("maskable_ppo").main(MaskablePPOConfig.quick(out=str(out), tensorboard=True))
    files = [out / "model.zip", *sorted((out / "checkpoints").glob("*.zip"))]
    assert len(files) >= 2
    for f in files:
        with zipfile.ZipFile(f) as z:
            data = z.read("data").decode()
        assert "tensorboard_log" not in json.loads(data) and str(tmp_path) not in data, f.name
    assert (out / "tb").is_dir()
