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
from tunnel_marl.model.spaces import OBS_DIM  # noqa: E402
from tunnel_marl.policies.catalog import SB3_EXAMPLE  # noqa: E402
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


def test_the_sb3_example_loads_without_unpickling_and_acts_as_the_trusted_load(monkeypatch) -> None:
    trusted = load_policy(SB3_EXAMPLE, trust=True)

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("unpickled an entry of the model file")

    with monkeypatch.context() as m:
        m.setattr(cloudpickle, "loads", refuse)
        m.setattr(pickle, "loads", refuse)
        safe = load_policy(SB3_EXAMPLE)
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
    _rewrite_data(SB3_EXAMPLE, evil, _plant(key, marker))
    try:
        policy = load_policy(evil)
    except ValueError as exc:
        assert "trust" in str(exc) and "\n" not in str(exc)
    else:
        np.testing.assert_array_equal(_probs(policy, OBS), _probs(load_policy(SB3_EXAMPLE), OBS))
    assert not marker.exists()
    with contextlib.suppress(ValueError):   # the planted object may break the load after its code ran
        load_policy(evil, trust=True)
    assert marker.exists()


def test_benchmark_refuses_a_pickled_payload_unless_trust_model(tmp_path: Path, capsys) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.zip"
    _rewrite_data(SB3_EXAMPLE, evil, _plant("an_extra_entry", marker))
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
        bad.write_bytes(SB3_EXAMPLE.read_bytes()[:5000])
    elif content == "data is not json":
        with zipfile.ZipFile(bad, "w") as zf:
            zf.writestr("data", b"\x80\x04garbage")
    elif content == "no weights":
        with zipfile.ZipFile(SB3_EXAMPLE) as zin, zipfile.ZipFile(bad, "w") as zout:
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
    _rewrite_data(SB3_EXAMPLE, bad, lambda d: d["policy_class"].update(
        {":serialized:": base64.b64encode(fake.getvalue()).decode()}))
    with pytest.raises(ValueError, match="builtins.*dict.*not the sb3_contrib"):
        load_policy(bad)


# ---------------------------------------------------------------------------
# tampered zips: every one is a one-line ValueError naming the file, or (for the entries that
# acting does not read) a model that acts exactly like the original
# ---------------------------------------------------------------------------
def _rewrite_entries(src: Path, dst: Path, change: Any) -> None:
    """Copy the zip ``src`` to ``dst`` with ``change(entries)`` applied to its {name: bytes}."""
    with zipfile.ZipFile(src) as zin:
        entries = {name: zin.read(name) for name in zin.namelist()}
    change(entries)
    with zipfile.ZipFile(dst, "w") as zout:
        for name, raw in entries.items():
            zout.writestr(name, raw)


def _torch_bytes(obj: Any) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _change_weights(change: Any, replace: bool = False):
    """A change of the zip's entries that applies ``change(state)`` to the state dict in policy.pth
    (``replace``: saves what ``change`` returns instead)."""
    def apply(entries: dict[str, bytes]) -> None:
        import torch

        state = torch.load(io.BytesIO(entries["policy.pth"]), weights_only=True)
        new = change(state)
        entries["policy.pth"] = _torch_bytes(new if replace else state)
    return apply


def _without(key: str):
    """A change of a dict (the ``data`` JSON) that removes ``key``."""
    def change(d: dict[str, Any]) -> None:
        del d[key]
    return change


def _first(state: dict[str, Any], suffix: str) -> str:
    return next(k for k in state if k.endswith(suffix))


def _set(key_suffix: str, value: Any):
    """A change of the state dict: its first tensor ending in ``key_suffix`` becomes ``value(old)``."""
    def change(state: dict[str, Any]) -> None:
        key = _first(state, key_suffix)
        state[key] = value(state[key])
    return change


def _poke(key_suffix: str, value: float):
    """A change of the state dict that sets one element of its first tensor ending in ``key_suffix``."""
    def change(state: dict[str, Any]) -> None:
        state[_first(state, key_suffix)].view(-1)[0] = value
    return change


WEIGHT_TAMPERING: dict[str, Any] = {
    "state is a list": _change_weights(lambda s: list(s.values()), replace=True),
    "state is None": _change_weights(lambda s: None, replace=True),
    "state is an int": _change_weights(lambda s: 3, replace=True),
    "state is empty": _change_weights(lambda s: {}, replace=True),
    "a tensor missing": _change_weights(lambda s: _without(_first(s, "0.weight"))(s)),
    "an extra tensor": _change_weights(lambda s: s.update(extra=s[_first(s, "bias")].clone())),
    "an integer key": _change_weights(lambda s: s.update({1: s[_first(s, "bias")].clone()})),
    "a wrong shape": _change_weights(_set("0.weight", lambda t: t[:-1].clone())),
    "a transposed shape": _change_weights(_set("0.weight", lambda t: t.T.contiguous())),
    "a 0-d tensor": _change_weights(_set("0.weight", lambda t: t.flatten()[0].clone())),
    "float64 weights": _change_weights(_set("0.weight", lambda t: t.double())),
    "float16 weights": _change_weights(_set("0.weight", lambda t: t.half())),
    "int64 weights": _change_weights(_set("0.weight", lambda t: t.long())),
    "bool weights": _change_weights(_set("0.weight", lambda t: t > 0)),
    "complex weights": _change_weights(_set("0.weight", lambda t: t.to(__import__("torch").complex64))),
    "a number for a tensor": _change_weights(_set("bias", lambda t: 1.5)),
    "a string for a tensor": _change_weights(_set("bias", lambda t: "weights")),
    "a NaN weight": _change_weights(_poke("0.weight", float("nan"))),
    "an inf bias": _change_weights(_poke("bias", float("inf"))),
    "a -inf weight": _change_weights(_poke("action_net.weight", float("-inf"))),
}
"""Tamperings of policy.pth that every load (safe or trusted) refuses."""


def _data(change: Any, replace: bool = False):
    """A change of the zip's entries that applies ``change(data)`` to its ``data`` JSON
    (``replace``: writes what ``change`` returns instead)."""
    def apply(entries: dict[str, bytes]) -> None:
        data = json.loads(entries["data"])
        new = change(data)
        entries["data"] = json.dumps(new if replace else data).encode()
    return apply


def _entry(name: str, raw: bytes | None):
    """A change of the zip's entries that replaces (None: removes) the entry ``name``."""
    def apply(entries: dict[str, bytes]) -> None:
        if raw is None:
            entries.pop(name)
        else:
            entries[name] = raw
    return apply


def _cut_entry(name: str, fraction: float):
    def apply(entries: dict[str, bytes]) -> None:
        entries[name] = entries[name][:int(len(entries[name]) * fraction)]
    return apply


def _net_arch(value: Any):
    return _data(lambda d: d["policy_kwargs"].update(net_arch=value))


ZIP_TAMPERING: dict[str, Any] = {
    **WEIGHT_TAMPERING,
    "no data entry": _entry("data", None),
    "no policy.pth": _entry("policy.pth", None),
    "empty policy.pth": _entry("policy.pth", b""),
    "garbage policy.pth": _entry("policy.pth", b"\x80\x04 not torch"),
    "policy.pth cut to 10 bytes": _cut_entry("policy.pth", 0.0002),
    "policy.pth cut in half": _cut_entry("policy.pth", 0.5),
    "policy.pth one byte short": lambda e: e.update({"policy.pth": e["policy.pth"][:-1]}),
    "empty data": _entry("data", b""),
    "data cut in half": _cut_entry("data", 0.5),
    "data not UTF-8": _entry("data", b"\xff\xfe{}"),
    "data is a list": _data(lambda d: [d], replace=True),
    "data is a string": _data(lambda d: "data", replace=True),
    "data is null": _data(lambda d: None, replace=True),
}
"""Tamperings that every load (safe or trusted) refuses."""

SAFE_REFUSES: dict[str, Any] = {
    "no policy_class": _data(_without("policy_class")),
    "policy_class a string": _data(lambda d: d.update(policy_class="MlpPolicy")),
    "policy_class null": _data(lambda d: d.update(policy_class=None)),
    "policy_class module a number": _data(lambda d: d["policy_class"].update(__module__=5)),
    "policy_class not base64": _data(lambda d: d["policy_class"].update({":serialized:": "!!"})),
    "policy_class pickle a number": _data(lambda d: d["policy_class"].update({":serialized:": 5})),
    "no clip_range": _data(_without("clip_range")),
    "no observation_space": _data(_without("observation_space")),
    "observation_space a string": _data(lambda d: d.update(observation_space="Box")),
    "observation shape 25": _data(lambda d: d["observation_space"].update(_shape=[25])),
    "observation shape a string": _data(lambda d: d["observation_space"].update(_shape="24")),
    "observation dtype float64": _data(lambda d: d["observation_space"].update(dtype="float64")),
    "no action_space": _data(_without("action_space")),
    "3 actions": _data(lambda d: d["action_space"].update(n="3")),
    "action_space a list": _data(lambda d: d.update(action_space=[2])),
    "no policy_kwargs": _data(_without("policy_kwargs")),
    "policy_kwargs a string": _data(lambda d: d.update(policy_kwargs="net_arch")),
    "policy_kwargs a list": _data(lambda d: d.update(policy_kwargs=[1])),
    "net_arch a string": _net_arch("64"),
    "net_arch a number": _net_arch(-1),
    "net_arch negative": _net_arch([-1]),
    "net_arch zero": _net_arch([0]),
    "net_arch another size": _net_arch([17]),
    "net_arch strings": _net_arch(["a"]),
    "net_arch floats": _net_arch([1.5]),
    "net_arch booleans": _net_arch([True]),
    "net_arch nested": _net_arch([[1]]),
    "net_arch pi negative": _net_arch({"pi": [-3], "vf": [3]}),
    "net_arch pi a string": _net_arch({"pi": "x"}),
    "features extractor a number": _data(lambda d: d["policy_kwargs"].update(features_extractor_class=5)),
    "activation another class": _data(lambda d: d["policy_kwargs"].update(
        activation_fn="<class 'builtins.print'>")),
}
"""Tamperings of the ``data`` JSON's readable copies: a safe load (which reads them) refuses them;
a trusted load reads the pickled originals instead (so it may load, and act like the original)."""

HARMLESS: dict[str, Any] = {
    "no system_info.txt": _entry("system_info.txt", None),
    "no _stable_baselines3_version": _entry("_stable_baselines3_version", None),
    "a bad _stable_baselines3_version": _entry("_stable_baselines3_version", b"\xff"),
    "no pytorch_variables.pth": _entry("pytorch_variables.pth", None),
    "garbage pytorch_variables.pth": _entry("pytorch_variables.pth", b"garbage"),
    "no policy.optimizer.pth": _entry("policy.optimizer.pth", None),
    "garbage policy.optimizer.pth": _entry("policy.optimizer.pth", b"garbage"),
    "an extra zip entry": _entry("extra", b"1"),
    "an extra data key": _data(lambda d: d.update(extra=1)),
    "no gamma": _data(_without("gamma")),
    "gamma a string": _data(lambda d: d.update(gamma="x")),
    "batch_size a list": _data(lambda d: d.update(batch_size=[1])),
    "n_envs 5": _data(lambda d: d.update(n_envs=5)),
    "no n_envs": _data(_without("n_envs")),
    "net_arch null": _net_arch(None),
    "no lr_schedule": _data(_without("lr_schedule")),
}
"""Tamperings of entries that acting does not read: refused, or a model that acts like the original."""


def _assert_refused(path: Path, trust: bool) -> None:
    with pytest.raises(ValueError) as err:
        load_policy(path, trust=trust)
    message = str(err.value)
    assert "\n" not in message and path.name in message, message


@pytest.mark.parametrize("trust", [False, True], ids=["safe", "trusted"])
def test_every_tampered_zip_is_refused_in_one_line_or_acts_as_the_original(tmp_path: Path,
                                                                           trust: bool) -> None:
    original = _probs(load_policy(SB3_EXAMPLE, trust=trust), OBS)
    raw = SB3_EXAMPLE.read_bytes()
    cuts = {f"file cut to {n} bytes": raw[:n]
            for n in (0, 1, 21, 100, len(raw) // 2, len(raw) - 22, len(raw) - 1)}
    for name, content in cuts.items():
        bad = tmp_path / f"{name}.zip"
        bad.write_bytes(content)
        _assert_refused(bad, trust)
    (tmp_path / "a directory.zip").mkdir()
    _assert_refused(tmp_path / "a directory.zip", trust)
    for name, change in {**ZIP_TAMPERING, **SAFE_REFUSES, **HARMLESS}.items():
        bad = tmp_path / f"{name}.zip"
        _rewrite_entries(SB3_EXAMPLE, bad, change)
        if name in ZIP_TAMPERING or (name in SAFE_REFUSES and not trust):
            _assert_refused(bad, trust)
            continue
        try:
            policy = load_policy(bad, trust=trust)
        except ValueError as exc:
            assert "\n" not in str(exc) and bad.name in str(exc), str(exc)
        else:
            np.testing.assert_array_equal(_probs(policy, OBS), original, err_msg=name)


@pytest.mark.parametrize("algo", ["PPO", "MaskablePPO", "RecurrentPPO"])
@pytest.mark.parametrize("trust", [False, True], ids=["safe", "trusted"])
def test_tampered_weights_are_refused_for_every_algorithm(saved_models, tmp_path: Path, algo: str,
                                                          trust: bool) -> None:
    for name, change in WEIGHT_TAMPERING.items():
        bad = tmp_path / f"{name}.zip"
        _rewrite_entries(saved_models[algo], bad, change)
        _assert_refused(bad, trust)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("trust", [False, True], ids=["safe", "trusted"])
def test_non_finite_weights_are_refused_naming_the_file_and_the_tensor(tmp_path: Path, value: float,
                                                                       trust: bool) -> None:
    bad = tmp_path / "nan.zip"
    _rewrite_entries(SB3_EXAMPLE, bad, _change_weights(_poke("action_net.weight", value)))
    with pytest.raises(ValueError, match=r"nan\.zip.*action_net\.weight.*(NaN|inf)") as err:
        load_policy(bad, trust=trust)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("trust", [[], ["--trust-model"]], ids=["safe", "trusted"])
def test_render_refuses_a_model_with_nan_weights_before_any_work(tmp_path: Path, capsys, trust) -> None:
    bad = tmp_path / "nan.zip"
    _rewrite_entries(SB3_EXAMPLE, bad, _change_weights(_poke("mlp_extractor.policy_net.0.weight",
                                                                float("nan"))))
    out = tmp_path / "robots.gif"
    code = cli.main(["render", "--model", str(bad), *trust, "--seconds", "60", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert "nan.zip" in err and "mlp_extractor.policy_net.0.weight" in err
    assert not out.exists()


@pytest.mark.parametrize("kwargs", [
    {"deterministic": "x"}, {"deterministic": 1}, {"deterministic": 0.0}, {"deterministic": []},
    {"trust": "yes"}, {"trust": 1}, {"trust": None},
])
def test_load_policy_checks_the_type_of_every_argument(kwargs: dict[str, Any]) -> None:
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=f"^{name} must be") as err:
        load_policy(SB3_EXAMPLE, **kwargs)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("path", [None, 3, 1.5, b"model.zip", ["model.zip"]])
def test_load_policy_checks_the_path_type(path: Any) -> None:
    with pytest.raises(ValueError, match="^path must be a str or os.PathLike"):
        load_policy(path)


def test_a_network_whose_outputs_overflow_cannot_act_and_says_so_in_one_line(tmp_path: Path) -> None:
    """Finite weights pass the load; outputs that overflow to inf stop ``act`` with one line."""
    huge = tmp_path / "huge.zip"
    _rewrite_entries(SB3_EXAMPLE, huge, _change_weights(_set("action_net.weight",
                                                                lambda t: t.sign() * 3e38)))
    policy = load_policy(huge)
    obs = np.broadcast_to(OBS[:3], (2, 3, OBS_DIM))
    with pytest.raises(ValueError, match="learned:huge cannot act") as err:
        policy.act(obs, np.ones((2, 3, 2), bool), policy.initial_state(2, 3))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("trust", [False, True], ids=["safe", "trusted"])
def test_a_shared_features_extractor_saved_once_loads(tmp_path: Path, trust: bool) -> None:
    """SB3 before 1.7 saved a shared features extractor once (no pi_/vf_features_extractor entries);
    SB3 loads such a file, and so does load_policy: the weights are all there."""
    old = tmp_path / "old_sb3.zip"
    _rewrite_entries(SB3_EXAMPLE, old, _change_weights(
        lambda s: {k: v for k, v in s.items() if not k.startswith(("pi_features", "vf_features"))},
        replace=True))
    with pytest.warns(UserWarning, match="SB3 < 1.7.0"):
        policy = load_policy(old, trust=trust)
    np.testing.assert_array_equal(_probs(policy, OBS), _probs(load_policy(SB3_EXAMPLE), OBS))
