"""Training recipe (baselines/maskable_ppo.py), resume, SB3Policy / load_policy and ``tunnel-marl train``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sb3_contrib")

from tunnel_marl import cli  # noqa: E402
from tunnel_marl.evaluate import evaluate  # noqa: E402
from tunnel_marl.learned import SB3Policy, load_policy  # noqa: E402
from tunnel_marl.params import TunnelParams  # noqa: E402
from tunnel_marl.spaces import OBS, OBS_DIM, Action  # noqa: E402

recipe = cli.load_recipe("maskable_ppo")
FIRST, SECOND = 200, 500


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("mppo")
    cfg = recipe.Config.quick(timesteps=FIRST, out=str(out), seed=3)
    path = recipe.main(cfg)
    first = json.loads((out / "config.json").read_text())
    ckpt = recipe.latest_checkpoint(out / "checkpoints")
    resumed_path = recipe.main(recipe.Config.quick(timesteps=SECOND, out=str(out), seed=3))
    second = json.loads((out / "config.json").read_text())
    return {"out": out, "cfg": cfg, "path": path, "first": first, "ckpt": ckpt,
            "resumed_path": resumed_path, "second": second}


def test_recipe_writes_model_config_and_checkpoint(trained: dict) -> None:
    out, first = trained["out"], trained["first"]
    assert Path(trained["path"]) == out / "model.zip"
    assert (out / "model.zip").stat().st_size > 0
    assert first["config"]["timesteps"] == FIRST and first["seed"] == 3
    assert first["params"]["n_robots"] == 3 and first["params"]["trial_duration"] == 600.0
    assert first["resumed_from"] is None and first["start_timesteps"] == 0
    assert FIRST <= first["num_timesteps"] < FIRST + trained["cfg"].n_steps * 2 * 3
    assert trained["ckpt"] is not None and trained["ckpt"].name.endswith("_steps.zip")
    assert not list(out.glob(".model.tmp-*")), "temporary model file left behind"


def test_resume_continues_timestep_count(trained: dict) -> None:
    first, second, cfg = trained["first"], trained["second"], trained["cfg"]
    rollout = cfg.n_steps * cfg.num_envs * cfg.n_robots
    before = second["start_timesteps"]
    assert second["resumed_from"] == str(trained["ckpt"])
    assert before == first["num_timesteps"]
    after = second["num_timesteps"]
    assert after > before
    new_steps = SECOND - before
    assert before + new_steps <= after < before + new_steps + rollout
    model = load_policy(trained["resumed_path"]).model
    assert model.num_timesteps == after


def test_load_policy_evaluates(trained: dict) -> None:
    policy = load_policy(trained["path"])
    assert isinstance(policy, SB3Policy) and policy.maskable
    assert policy.name == "learned:model"
    result = evaluate(policy, TunnelParams(trial_duration=1800), num_trials=2, seed=0)
    assert result.mass_g.shape == (2,)
    assert np.all(np.isfinite(result.mass_g)) and np.all(result.mass_g >= 0)


class _AlwaysYield:
    """Stands in for an SB3 model: predicts YIELD for every slot."""

    def predict(self, obs: np.ndarray, deterministic: bool = True, action_masks=None):
        assert obs.ndim == 2 and obs.shape[1] == OBS_DIM
        return np.full(obs.shape[0], int(Action.YIELD)), None


def test_sb3policy_go_where_no_decision_pending(trained: dict) -> None:
    B, N = 2, 3
    obs = np.zeros((B, N, OBS_DIM), np.float32)
    mask = np.ones((B, N, 2), np.int8)
    mask[0, 1, 1] = 0
    mask[1, 0, 1] = 0
    mask[1, 2, 1] = 0
    fake = SB3Policy(_AlwaysYield())
    actions, state = fake.act(obs, mask, fake.initial_state(B, N, 0))
    assert actions.dtype == np.int64 and actions.shape == (B, N)
    expected = np.where(mask[..., 1] == 1, int(Action.YIELD), int(Action.GO))
    np.testing.assert_array_equal(actions, expected)

    real = load_policy(trained["path"])
    obs = np.random.default_rng(0).uniform(0, 1, (B, N, OBS_DIM)).astype(np.float32)
    obs[..., OBS["decision"]] = 0.0
    mask = np.zeros((B, N, 2), np.int8)
    mask[..., 0] = 1
    actions, _ = real.act(obs, mask, None)
    assert np.all(actions == int(Action.GO))


def test_corrupt_or_missing_model_raises(tmp_path: Path) -> None:
    bad = tmp_path / "broken.zip"
    bad.write_bytes(b"this is not a zip file")
    with pytest.raises(ValueError, match="broken.zip"):
        load_policy(bad)
    with pytest.raises(ValueError, match="no model file"):
        load_policy(tmp_path / "absent.zip")


def test_cli_unknown_recipe_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli.main(["train", "--recipe", "nosuch", "--timesteps", "10", "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err
    assert "nosuch" in err and "maskable_ppo" in err
    assert not (tmp_path / "o").exists()


def test_cli_train_quick(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    code = cli.main(["train", "--recipe", "maskable_ppo", "--timesteps", "100", "--out", str(out),
                     "--seed", "1", "--robots", "2", "--quick", "--no-progress"])
    assert code == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["params"]["n_robots"] == 2 and cfg["seed"] == 1
    assert math.isfinite(cfg["wall_time_s"]) and (out / "model.zip").is_file()
    assert str(out / "model.zip") in capsys.readouterr().out


def test_load_policy_falls_back_to_plain_ppo(tmp_path: Path) -> None:
    from stable_baselines3 import PPO

    import tunnel_marl

    model = PPO("MlpPolicy", tunnel_marl.vec_env(num_envs=1), n_steps=8, batch_size=24,
                policy_kwargs={"net_arch": [8]}, seed=0)
    model.save(str(tmp_path / "plain.zip"))
    policy = load_policy(tmp_path / "plain.zip")
    assert type(policy.model).__name__ == "PPO" and not policy.maskable
    assert policy.name == "learned:plain"
    obs = np.zeros((1, 3, OBS_DIM), np.float32)
    mask = np.array([[[1, 1], [1, 0], [1, 1]]], np.int8)
    actions, _ = policy.act(obs, mask, None)
    assert actions.shape == (1, 3) and actions[0, 1] == int(Action.GO)
    assert set(actions.ravel().tolist()) <= {int(Action.GO), int(Action.YIELD)}


def test_recipe_tensorboard_and_progress(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "tb_run"
    recipe.main(recipe.Config.quick(timesteps=50, out=str(out), tensorboard=True, progress=True))
    captured = capsys.readouterr()
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        assert "tensorboard is not installed" in captured.out
        assert not (out / "tb").exists()
    else:
        assert any((out / "tb").rglob("events.out.tfevents.*"))
    assert "maskable_ppo" in captured.err   # the tqdm bar's description
    assert (out / "model.zip").is_file()


def test_cli_train_missing_dependencies(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "sb3_contrib", None)   # makes `import sb3_contrib` fail
    code = cli.main(["train", "--recipe", "maskable_ppo", "--timesteps", "10", "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert "train" in err and "pip install" in err and err.count("\n") == 1


def test_cli_train_without_baselines_dir(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(cli, "baselines_dir", lambda: tmp_path / "nowhere")
    code = cli.main(["train", "--recipe", "maskable_ppo", "--timesteps", "10", "--out", str(tmp_path / "o")])
    assert code == 2
    assert "not found" in capsys.readouterr().err
