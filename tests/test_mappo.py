"""The single-file MAPPO-style trainer (tunnel_marl/training/mappo.py): semi-MDP advantages along a
robot's chain of decisions, its export acting as the trained actor, and a run's files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from tunnel_marl.model.spaces import OBS_DIM  # noqa: E402
from tunnel_marl.policies import load_mlp  # noqa: E402
from tunnel_marl.training import mappo  # noqa: E402


def test_chain_advantages_discount_per_second_and_stop_at_the_trial_end() -> None:
    # one robot: decisions 0 -> 1 -> 2 (2 ends the trial); 3 is open at the batch end (bootstrapped)
    reward = np.array([1.0, 0.0, 2.0, 0.5])
    dt = np.array([10.0, 100.0, 5.0, 20.0])
    value = np.array([0.5, 0.4, 0.3, 0.2])
    next_value = np.array([0.4, 0.3, 9.9, 0.7])   # 9.9: ignored, the trial ended
    terminal = np.array([0.0, 0.0, 1.0, 0.0])
    nxt = np.array([1, 2, -1, -1])
    g, lam = 0.99, 0.9
    adv = mappo.chain_advantages(reward, dt, value, next_value, terminal, nxt, g, lam)
    d2 = 2.0 - 0.3
    d1 = 0.0 + g**100 * 0.3 - 0.4
    d0 = 1.0 + g**10 * 0.4 - 0.5
    d3 = 0.5 + g**20 * 0.7 - 0.2
    a1 = d1 + g**100 * lam * d2
    np.testing.assert_allclose(adv, [d0 + g**10 * lam * a1, a1, d2, d3])


def test_inputs_are_what_the_exported_policy_reads() -> None:
    cfg = mappo.MAPPOConfig.quick(hidden=5)
    actor = mappo._mlp(torch, OBS_DIM + mappo.INDEX_WIDTH, cfg.hidden, 2)
    policy = mappo.export(actor, cfg, {})
    rng = np.random.default_rng(1)
    obs = rng.uniform(0, 3, (4, 3, OBS_DIM)).astype(np.float32)
    x = mappo.inputs(obs.reshape(12, OBS_DIM), np.arange(12), 3, True)
    with torch.no_grad():
        logits = actor(torch.as_tensor(x)).double().numpy()
    np.testing.assert_allclose(policy.yield_logits(obs).reshape(-1), logits[:, 1] - logits[:, 0], atol=1e-5)
    assert policy.name == "mappo-index" and policy.use_index and policy.sample


def test_a_quick_run_writes_a_compiled_policy_and_its_curve(tmp_path, capsys) -> None:
    path = mappo.train(mappo.MAPPOConfig.quick(out=str(tmp_path / "r")))
    policy = load_mlp(path)
    assert policy.sizes[0] == OBS_DIM + mappo.INDEX_WIDTH
    rows = (tmp_path / "r" / "curve.csv").read_text().splitlines()
    assert rows[0].split(",") == list(mappo.CURVE_COLUMNS) and len(rows) == 3
    assert int(rows[-1].split(",")[1]) > 0   # decisions were trained on
    info = json.loads((tmp_path / "r" / "config.json").read_text())
    assert info["recipe"] == "mappo" and info["config"]["robot_index"] is True
    before = (tmp_path / "r" / "model.json").read_bytes()
    mappo.train(mappo.MAPPOConfig.quick(out=str(tmp_path / "r")))
    assert "already complete" in capsys.readouterr().out
    assert (tmp_path / "r" / "model.json").read_bytes() == before
    free = load_mlp(mappo.train(mappo.MAPPOConfig.quick(out=str(tmp_path / "f"), robot_index=False)))
    assert free.name == "mappo-idfree" and free.sizes[0] == OBS_DIM


@pytest.mark.parametrize("change,message", [(dict(gamma=1.5), "gamma"), (dict(updates=0), "updates"),
                                            (dict(num_envs=10**6), "num_envs")])
def test_bad_settings_are_one_line_errors(tmp_path, change, message) -> None:
    with pytest.raises(ValueError, match=message):
        mappo.train(mappo.MAPPOConfig.quick(out=str(tmp_path / "x"), **change))
    assert not (tmp_path / "x").exists()


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path, capsys) -> None:
    """Stopped after 2 of 4 updates (its state written at update 2), then resumed: the same model, the
    same curve as one run of 4 updates; every robot count's tunnels are trained."""
    settings = dict(updates=4, checkpoint_every=2, robot_counts=(2, 5), steps=24)
    whole = mappo.train(mappo.MAPPOConfig.quick(out=str(tmp_path / "whole"), **settings))
    part = tmp_path / "part"
    mappo.train(mappo.MAPPOConfig.quick(out=str(part), **{**settings, "updates": 2}))
    (part / "model.json").unlink()    # as if killed after the checkpoint of update 2
    resumed = mappo.train(mappo.MAPPOConfig.quick(out=str(part), **settings))
    assert "resuming from mappo_state.npz at update 2" in capsys.readouterr().out
    assert Path(resumed).read_bytes() == Path(whole).read_bytes()
    cols = [r.split(",") for r in (part / "curve.csv").read_text().splitlines()[1:]]
    ref = [r.split(",") for r in (tmp_path / "whole" / "curve.csv").read_text().splitlines()[1:]]
    assert [(c[0], c[1], c[2], c[4]) for c in cols] == [(c[0], c[1], c[2], c[4]) for c in ref]
    info = json.loads((part / "config.json").read_text())
    assert info["groups"] == [[3, 2], [2, 1], [5, 1]]


def test_a_resume_refuses_a_changed_state_and_other_settings(tmp_path) -> None:
    run = tmp_path / "r"
    mappo.train(mappo.MAPPOConfig.quick(out=str(run), updates=2, checkpoint_every=1))
    (run / "model.json").unlink()
    with pytest.raises(ValueError, match="hidden"):
        mappo.train(mappo.MAPPOConfig.quick(out=str(run), updates=3, hidden=6))
    state = run / mappo.STATE_NAME
    data = bytearray(state.read_bytes())
    data[len(data) // 2] ^= 1
    state.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="mappo_state.npz does not match the sha256"):
        mappo.train(mappo.MAPPOConfig.quick(out=str(run), updates=3))
    with pytest.raises(ValueError, match="cannot be resumed"):    # trusted, still read as data only
        mappo.train(mappo.MAPPOConfig.quick(out=str(run), updates=3, trust_model=True))
