"""Model files are data: load_policy and ``benchmark --model`` unpickle nothing unless trusted."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("sb3_contrib")

import cloudpickle  # noqa: E402

import tunnel_marl  # noqa: E402
from tunnel_marl import cli  # noqa: E402
from tunnel_marl.evaluation.benchmark import SHIPPED_POLICY  # noqa: E402
from tunnel_marl.model.spaces import OBS_DIM  # noqa: E402
from tunnel_marl.policies.learned import load_policy  # noqa: E402


class _CreatesFile:
    """Unpickling this creates the file ``path`` (stands for any code a pickle may run)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self) -> tuple[Any, ...]:
        return (open, (self.path, "w"))


def _payload(marker: Path) -> str:
    return base64.b64encode(pickle.dumps(_CreatesFile(marker))).decode()


def _rewrite_data(src: Path, dst: Path, change: Any) -> None:
    """Copy the zip ``src`` to ``dst`` with ``change(data)`` applied to its ``data`` JSON."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.namelist():
            raw = zin.read(item)
            if item == "data":
                data = json.loads(raw)
                change(data)
                raw = json.dumps(data).encode()
            zout.writestr(item, raw)


def _probs(policy: Any, obs: np.ndarray) -> np.ndarray:
    mask = np.ones((obs.shape[0], 2), bool)
    if policy.recurrent:
        state = policy.initial_state(1, obs.shape[0])
        return policy.action_probs(obs, mask, state.lstm, state.episode_start)[0]
    return policy.action_probs(obs, mask)[0]


OBS = np.random.default_rng(0).random((40, OBS_DIM)).astype(np.float32) * 3


def test_shipped_policy_loads_without_unpickling_and_acts_as_the_trusted_load(monkeypatch) -> None:
    trusted = load_policy(SHIPPED_POLICY, trust=True)

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("unpickled an entry of the model file")

    with monkeypatch.context() as m:
        m.setattr(cloudpickle, "loads", refuse)
        m.setattr(pickle, "loads", refuse)
        safe = load_policy(SHIPPED_POLICY)
    assert safe.maskable and type(safe.model).__name__ == "MaskablePPO"
    np.testing.assert_array_equal(_probs(safe, OBS), _probs(trusted, OBS))


@pytest.fixture(scope="module")
def saved_models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An untrained PPO, MaskablePPO and RecurrentPPO with the recipes' policy kwargs, saved."""
    from sb3_contrib import MaskablePPO, RecurrentPPO
    from stable_baselines3 import PPO

    from tunnel_marl.envs.sb3_features import ScaledObservation

    venv = tunnel_marl.vec_env(2, trial_duration=600.0)
    out = tmp_path_factory.mktemp("models")
    paths = {}
    for cls, policy, extra in ((PPO, "MlpPolicy", {}), (MaskablePPO, "MlpPolicy", {}),
                               (RecurrentPPO, "MlpLstmPolicy", {"lstm_hidden_size": 8})):
        model = cls(policy, venv, n_steps=8, batch_size=16, seed=3, learning_rate=lambda f: 3e-4 * f,
                    policy_kwargs={"net_arch": [16], "features_extractor_class": ScaledObservation, **extra})
        paths[cls.__name__] = out / f"{cls.__name__}.zip"
        model.save(paths[cls.__name__])
    return paths


@pytest.mark.parametrize("algo", ["PPO", "MaskablePPO", "RecurrentPPO"])
def test_every_algorithm_loads_safely_and_acts_as_the_trusted_load(saved_models, algo: str) -> None:
    safe = load_policy(saved_models[algo])
    trusted = load_policy(saved_models[algo], trust=True)
    assert type(safe.model) is type(trusted.model)
    assert safe.model.policy_kwargs == trusted.model.policy_kwargs
    np.testing.assert_array_equal(_probs(safe, OBS), _probs(trusted, OBS))


def _plant(key: str, marker: Path):
    """A change of the ``data`` JSON that puts the file-creating pickle under ``key``."""
    def change(data: dict[str, Any]) -> None:
        entry = data.get(key) if isinstance(data.get(key), dict) else {":type:": "<class 'object'>"}
        entry[":serialized:"] = _payload(marker)
        data[key] = entry
    return change


@pytest.mark.parametrize("key", ["policy_kwargs", "lr_schedule", "observation_space", "policy_class",
                                 "an_extra_entry"])
def test_pickled_code_in_a_model_zip_does_not_run_unless_trusted(tmp_path: Path, key: str) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.zip"
    _rewrite_data(SHIPPED_POLICY, evil, _plant(key, marker))
    try:
        policy = load_policy(evil)
    except ValueError as exc:
        assert "trust" in str(exc) and "\n" not in str(exc)
    else:
        np.testing.assert_array_equal(_probs(policy, OBS), _probs(load_policy(SHIPPED_POLICY), OBS))
    assert not marker.exists()
    with contextlib.suppress(ValueError):   # the planted object may break the load after its code ran
        load_policy(evil, trust=True)
    assert marker.exists()


def test_benchmark_refuses_a_pickled_payload_unless_trust_model(tmp_path: Path, capsys) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.zip"
    _rewrite_data(SHIPPED_POLICY, evil, _plant("an_extra_entry", marker))
    code = cli.main(["benchmark", "--quick", "--no-shipped", "--no-progress", "--model", str(evil),
                     "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and "trust" in err
    assert err.count("\n") == 1 and "evil.zip" in err
    assert not marker.exists() and not (tmp_path / "out").exists()
    assert cli.main(["benchmark", "--help"]) == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert "--trust-model" in help_text and "RUNS CODE" in help_text
    assert "MaskablePPO, RecurrentPPO or PPO" in help_text


@pytest.mark.parametrize("content", [
    b"not a zip at all",
    "truncated",
    "data is not json",
    "no weights",
])
def test_corrupt_or_foreign_zip_is_a_one_line_error(tmp_path: Path, content: Any) -> None:
    bad = tmp_path / "bad.zip"
    if content == "truncated":
        bad.write_bytes(SHIPPED_POLICY.read_bytes()[:5000])
    elif content == "data is not json":
        with zipfile.ZipFile(bad, "w") as zf:
            zf.writestr("data", b"\x80\x04garbage")
    elif content == "no weights":
        with zipfile.ZipFile(SHIPPED_POLICY) as zin, zipfile.ZipFile(bad, "w") as zout:
            zout.writestr("data", zin.read("data"))
    else:
        bad.write_bytes(content)
    with pytest.raises(ValueError, match="bad.zip") as err:
        load_policy(bad)
    assert "\n" not in str(err.value)


def test_policy_class_must_be_the_algorithms_mlp_policy(tmp_path: Path) -> None:
    """A pickled reference to another class is refused (read without unpickling it)."""
    bad = tmp_path / "other_class.zip"
    fake = io.BytesIO()
    pickle.dump(dict, fake)   # a pickled reference to builtins.dict
    _rewrite_data(SHIPPED_POLICY, bad, lambda d: d["policy_class"].update(
        {":serialized:": base64.b64encode(fake.getvalue()).decode()}))
    with pytest.raises(ValueError, match="builtins.*dict.*not the sb3_contrib"):
        load_policy(bad)
