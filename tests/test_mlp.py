"""The compiled network policies (tunnel_marl/policies/mlp.py): both forms give the same actions,
the SB3 export acts as the torch network, and a policy file is read as data only."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.model.params import make_params
from tunnel_marl.model.spaces import OBS_DIM
from tunnel_marl.policies import MLPPolicy, load_mlp
from tunnel_marl.policies.mlp import INDEX_WIDTH, n_params, observation_columns

PARAMS = make_params(trial_duration=900.0)


def _policy(senses, hidden=(6,), sample=True, activation="tanh", seed=0):
    cols = observation_columns(senses).size + (INDEX_WIDTH if "robot_index" in senses else 0)
    sizes = (cols, *hidden, 2)
    w = np.random.default_rng(seed).normal(0.0, 0.8, n_params(sizes))
    return MLPPolicy(sizes, w, senses, activation, sample=sample)


CASES = [   # (the seeds: networks that take both actions on these trials)
    (("observation", "robot_index"), (6,), True, "tanh", 0),
    (("observation",), (5, 4), False, "relu", 6),
    (("decision", "length_measurement", "robot_index"), (), True, "tanh", 0),   # a logistic policy
    (("decision", "length_measurement", "carrying"), (3,), True, "relu", 0),
]


@pytest.mark.parametrize("senses,hidden,sample,activation,seed", CASES)
def test_compiled_form_equals_the_python_form(senses, hidden, sample, activation, seed) -> None:
    policy = _policy(senses, hidden, sample, activation, seed)
    fast = evaluate(policy, PARAMS, 4, 7, log_decisions=True)
    slow = evaluate(policy, PARAMS, 4, 7, log_decisions=True, compiled=False)
    np.testing.assert_array_equal(fast.mass, slow.mass)
    for key in fast.decisions:
        np.testing.assert_array_equal(fast.decisions[key], slow.decisions[key])
    acts = fast.decisions["action"]
    assert 0 < acts.sum() < acts.size, "the random network should take both actions"


def test_a_policy_without_the_index_is_the_same_for_every_robot() -> None:
    policy = _policy(("observation",), (4,))
    obs = np.zeros((1, 3, OBS_DIM), np.float32)
    obs[..., 9] = 1.0   # entry decision pending, same senses
    z = policy.yield_logits(obs)
    assert z[0, 0] == z[0, 1] == z[0, 2]
    indexed = _policy(("observation", "robot_index"), (4,))
    z = indexed.yield_logits(obs)
    assert len(set(z[0].tolist())) == 3


def test_candidates_run_side_by_side_as_alone() -> None:
    a, b = _policy(("observation",), (4,), seed=1), _policy(("observation",), (4,), seed=2)
    both = MLPPolicy(a.sizes, np.vstack([a.weights, b.weights]), a.senses)
    from tunnel_marl.training.es import _Candidates, final_mass

    trials = np.arange(3)
    together = final_mass(_Candidates(both, 3), PARAMS, 5, np.tile(trials, 2))
    np.testing.assert_array_equal(together[:3], final_mass(a, PARAMS, 5, trials))
    np.testing.assert_array_equal(together[3:], final_mass(b, PARAMS, 5, trials))


def test_save_and_load_round_trip(tmp_path) -> None:
    policy = _policy(("decision", "length_measurement", "robot_index"), (3,))
    policy.save(tmp_path / "p.json")
    back = load_mlp(tmp_path / "p.json")
    assert back.senses == policy.senses and back.sizes == policy.sizes and back.sample == policy.sample
    np.testing.assert_array_equal(back.weights, policy.weights)
    data = json.loads((tmp_path / "p.json").read_text())
    assert data["senses"] == ["decision", "length_measurement", "robot_index"]


@pytest.mark.parametrize("change,message", [
    (lambda d: d.update(format="pickle"), "not a tunnel-marl-mlp file"),
    (lambda d: d.update(weights=d["weights"][:-1]), "weights must have"),
    (lambda d: d["weights"].__setitem__(0, "nan"), "finite numbers"),
    (lambda d: d.update(senses=["observation", "telepathy"]), "senses must be"),
    (lambda d: d.update(sizes=[3, 2]), "sizes must be"),
    (lambda d: d.update(activation="gelu"), "activation must be"),
    (lambda d: d.pop("sample"), "'sample' must be a bool"),
])
def test_a_bad_policy_file_is_one_line_naming_the_problem(tmp_path, change, message) -> None:
    path = tmp_path / "p.json"
    _policy(("observation",), (3,)).save(path)
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message) as err:
        load_mlp(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_a_file_that_is_not_json_is_refused(tmp_path) -> None:
    path = tmp_path / "p.json"
    path.write_bytes(b"\x80\x04\x95 not json")
    with pytest.raises(ValueError, match="not a readable network policy file"):
        load_mlp(path)


def test_sb3_export_acts_as_the_torch_network() -> None:
    """from_sb3: logits within 1e-5 of torch's (float32 there, float64 here), the same actions on the
    same observations, and the same trials when run (compiled) as through torch (Python loop)."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("sb3_contrib")
    from tunnel_marl.policies.catalog import SB3_EXAMPLE, compiled_form
    from tunnel_marl.policies.load import load_policy

    torch_policy = load_policy(SB3_EXAMPLE)
    compiled = compiled_form(torch_policy)
    assert isinstance(compiled, MLPPolicy) and not compiled.sample
    rng = np.random.default_rng(0)
    obs = rng.uniform(0, 1, (256, 1, OBS_DIM)).astype(np.float32)
    obs[:, 0, 14:16] = rng.uniform(0, 20, (256, 2))   # odometry and L' in BL
    obs[:, 0, 20:23] = rng.integers(0, 80, (256, 3))   # counters
    entry = rng.random(256) < 0.5
    obs[:, 0, 9], obs[:, 0, 10] = entry, ~entry   # an entry or a contact decision pending
    mask = np.ones((256, 1, 2), np.int8)
    net = torch_policy.model.policy
    with torch.no_grad():
        features = net.extract_features(torch.as_tensor(obs[:, 0]), net.pi_features_extractor)
        logits = net.action_net(net.mlp_extractor.forward_actor(features)).double().numpy()
    z_torch = logits[:, 1] - logits[:, 0]
    np.testing.assert_allclose(compiled.yield_logits(obs)[:, 0], z_torch, atol=1e-5, rtol=1e-5)
    a_torch, _ = torch_policy.act(obs, mask, torch_policy.initial_state(256, 1))
    a, _ = compiled.act(obs, mask, compiled.initial_state(256, 1))
    np.testing.assert_array_equal(a, a_torch)
    params = make_params(trial_duration=1200.0)
    fast = evaluate(compiled, params, 2, 3)
    slow = evaluate(torch_policy, params, 2, 3)
    np.testing.assert_array_equal(fast.mass, slow.mass)
