"""The RLlib recipe (``tunnel-marl train --recipe rllib_ppo``, tunnel_marl.training.rllib_ppo) and its
checkpoint as a batched policy (tunnel_marl.policies.rllib_policy), on the test session's local Ray
(xdist group "ray")."""

from __future__ import annotations

import csv
import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tunnel_marl import cli
from tunnel_marl._version import provenance
from tunnel_marl.cli import main as cli_main
from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.model.params import make_params
from tunnel_marl.model.spaces import OBS_DIM
from tunnel_marl.policies.learned import load_policy
from tunnel_marl.policies.rllib_policy import MaskedPolicyNet, RLlibPolicy
from tunnel_marl.training.recipes import get_recipe

SHORT = make_params(trial_duration=600.0)
TRAIN = ["train", "--recipe", "rllib_ppo"]


class recipe:  # noqa: N801 - used like the module it stands for
    """The recipe as ``tunnel-marl train --recipe rllib_ppo`` builds and runs it."""

    @staticmethod
    def parse_args(argv):
        return cli.train_config(cli.build_parser().parse_args([*TRAIN, *argv]))[1]

    @staticmethod
    def main(cfg):
        return get_recipe("rllib_ppo").main(cfg)


@pytest.fixture(scope="module")
def trained(local_ray, tmp_path_factory):
    """The recipe's --quick run (2 iterations), once for the module."""
    out = tmp_path_factory.mktemp("rllib") / "run"
    r = recipe()
    cfg = r.parse_args(["--quick", "--out", str(out), "--seed", "3"])
    assert cfg.iterations == 2 and cfg.out == str(out)
    path = Path(r.main(cfg))
    return out, path


@pytest.mark.xdist_group("ray")
def test_recipe_trains_2_iterations_and_writes_its_run(trained):
    out, path = trained
    assert path == out / "checkpoint" and (path / "rllib_checkpoint.json").is_file()
    config = json.loads((out / "config.json").read_text())
    assert config["recipe"] == "rllib_ppo" and {k: config[k] for k in provenance()} == provenance()
    assert config["config"]["iterations"] == 2 and config["config"]["seed"] == 3
    with (out / "curve.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    assert int(rows[1]["env_steps"]) >= 2 * 64
    assert np.isfinite(float(rows[1]["episode_return_mean_kg"]))


@pytest.mark.xdist_group("ray")
def test_checkpoint_evaluates_as_a_batched_policy(trained):
    out, path = trained
    policy = load_policy(path)
    assert isinstance(policy, RLlibPolicy) and policy.name == "rllib:run" and policy.net.hidden == (16,)
    a = evaluate(policy, SHORT, num_trials=3, seed=1)
    b = evaluate(load_policy(path), SHORT, num_trials=3, seed=1, batch_size=1)   # trial k: the same run
    trusted = evaluate(load_policy(path, trust=True), SHORT, num_trials=3, seed=1)  # RLlib's own loading
    np.testing.assert_array_equal(a.mass, b.mass)
    np.testing.assert_array_equal(a.trips, trusted.trips)
    np.testing.assert_array_equal(a.mass, trusted.mass)
    assert a.mass_g.shape == (3,) and np.all(a.trips + a.rests > 0)   # every robot decided
    sampled = evaluate(load_policy(path, deterministic=False), SHORT, num_trials=3, seed=1)
    again = evaluate(load_policy(path, deterministic=False), SHORT, num_trials=3, seed=1)
    np.testing.assert_array_equal(sampled.mass, again.mass)


@pytest.mark.xdist_group("ray")
def test_benchmark_takes_the_checkpoint_like_a_zip(trained, tmp_path):
    from tunnel_marl.policies.catalog import resolve_policies

    out, path = trained
    policies = resolve_policies([path], shipped=False, note=lambda m: None)
    assert [p.label for p in policies if p.kind == "learned"] == ["learned:run"]
    assert isinstance(policies[-1].policy, RLlibPolicy)


@pytest.mark.xdist_group("ray")
def test_tampered_checkpoint_is_refused_and_its_code_never_runs(trained, tmp_path):
    import shutil

    out, path = trained
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    state = bad / "learner_group" / "learner" / "rl_module" / "shared" / "module_state.pkl"
    state.write_bytes(pickle.dumps({"net.scale": Payload()}))
    with pytest.raises(ValueError, match=r"holds more than weights .*refused global .*trust=True"):
        load_policy(bad)
    assert not marker.exists()


def test_missing_or_foreign_checkpoints_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="no model file"):
        load_policy(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="not an RLlib checkpoint of one shared policy"):
        load_policy(tmp_path / "empty")
    code = cli_main(["benchmark", "--quick", "--out", str(tmp_path / "o"), "--model", str(tmp_path / "gone")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0] == (f"tunnel-marl: error: --model {tmp_path / 'gone'}: "
                      "no such file or RLlib checkpoint directory")


def test_recipe_bad_input_and_unreachable_address_are_one_line_errors(tmp_path, free_port):
    address = f"127.0.0.1:{free_port}"
    for args, word in ((["--minibatch-size", "100"], "minibatch_size=100 must be <= train_batch_size=64"),
                       (["--address", address], f"cannot reach a Ray cluster at {address}")):
        code, lines = _run_recipe(tmp_path / "o", *args)
        assert code == 2 and len(lines) == 1, lines
        assert lines[0].startswith("tunnel-marl: error: ") and word in lines[0]


def test_robots_without_a_decision_give_no_policy_gradient():
    torch.manual_seed(0)
    net = MaskedPolicyNet((8,))
    obs = torch.randn(6, OBS_DIM)
    mask = torch.tensor([[1.0, 0.0]] * 3 + [[1.0, 1.0]] * 3)
    logp = torch.log_softmax(net.logits(obs, mask), dim=-1)
    assert torch.all(logp[:3, 0] == 0)                                 # GO is certain without a decision
    idle = -(logp[:3, 0].sum() + (logp[:3].exp() * logp[:3]).nan_to_num().sum())
    idle.backward()
    assert all(p.grad is None or torch.all(p.grad == 0) for p in net.pi.parameters())
    net.zero_grad()
    logp = torch.log_softmax(net.logits(obs, mask), dim=-1)
    (-logp[3:, 1].sum()).backward()                                    # real decisions do carry gradient
    assert any(torch.any(p.grad != 0) for p in net.pi.parameters())


# ---------------------------------------------------------------------------
# resuming: only what the run recorded, read without unpickling code, with the run's settings
# ---------------------------------------------------------------------------
class _CreatesFile:
    """Unpickling this creates the file ``path`` (stands for any code a pickle may run)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _run_recipe(out, *args, cwd=None):
    """The recipe as a user runs it (the installed ``tunnel-marl``); (exit code, stderr lines)."""
    # the timeout is generous: a cold import of ray and torch on a busy machine
    exe = Path(sys.executable).with_name("tunnel-marl")
    res = subprocess.run([str(exe), *TRAIN, "--quick", "--out", str(out), *args],
                         capture_output=True, text=True, timeout=300, cwd=cwd)
    return res.returncode, res.stderr.strip().splitlines()


def _plant(ckpt, marker):
    """Pickles that create ``marker`` where RLlib's own loading unpickles: the class file and the state."""
    ckpt.mkdir(parents=True, exist_ok=True)
    for name in ("class_and_ctor_args.pkl", "algorithm_state.pkl"):
        (ckpt / name).write_bytes(pickle.dumps(_CreatesFile(marker)))
    meta = {"class_and_ctor_args_file": "class_and_ctor_args.pkl", "state_file": "algorithm_state"}
    (ckpt / "rllib_checkpoint.json").write_text(json.dumps(meta))


def test_resume_refuses_a_checkpoint_the_run_did_not_record(tmp_path):
    marker = tmp_path / "ran"
    _plant(tmp_path / "run" / "checkpoint", marker)
    code, err = _run_recipe(tmp_path / "run")
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("tunnel-marl: error: ") and "not recorded" in err[0]
    assert "--trust-model" in err[0]
    assert not marker.exists()


def _copy_of(trained, tmp_path):
    """A copy of the trained run (to change) and the recipe's flags that resume it to 3 iterations."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained[0], run)
    return run, ["--quick", "--out", str(run), "--seed", "3", "--iterations", "3"]


@pytest.mark.xdist_group("ray")
def test_resume_reads_the_checkpoint_without_unpickling_code(trained, tmp_path):
    """A forged journal (whoever crafts a run can write one) does not make the resume run code."""
    from tunnel_marl.training.journal import RunJournal, digest

    run, argv = _copy_of(trained, tmp_path)
    marker = tmp_path / "ran"
    (run / "checkpoint" / "algorithm_state.pkl").write_bytes(pickle.dumps(_CreatesFile(marker)))
    journal = RunJournal.read(run)
    journal.saved["checkpoint"] = [digest(run / "checkpoint")]
    journal.write()
    r = recipe()
    with pytest.raises(ValueError, match=r"algorithm_state.pkl holds more than .*trust"):
        r.main(r.parse_args(argv))
    assert not marker.exists()


@pytest.mark.xdist_group("ray")
def test_resume_restores_the_checkpoint_and_continues(trained, tmp_path):
    from tunnel_marl.policies.rllib_policy import find_module_dir, read_weights
    from tunnel_marl.training import rllib_ppo

    run, argv = _copy_of(trained, tmp_path)
    r = recipe()
    cfg = r.parse_args(argv)
    algo = rllib_ppo.build_config(cfg).build_algo()
    try:
        rllib_ppo.restore(algo, rllib_ppo.read_checkpoint(run / "checkpoint"))
        assert algo.iteration == 2
        saved = read_weights(find_module_dir(run / "checkpoint") / "module_state.pkl")
        now = algo.get_module(rllib_ppo.POLICY_ID).state_dict()
        assert saved.keys() == now.keys()
        for k in saved:
            np.testing.assert_array_equal(np.asarray(now[k]), saved[k])
    finally:
        algo.stop()
    assert Path(r.main(cfg)) == run / "checkpoint"
    with (run / "curve.csv").open() as f:
        assert [int(row["iteration"]) for row in csv.DictReader(f)] == [1, 2, 3]
    assert load_policy(run / "checkpoint").net.hidden == (16,)


def test_resume_with_other_settings_is_refused_naming_them(tmp_path):
    """Checked before Ray starts: the journal of the run names the settings it was trained with."""
    from tunnel_marl.training.journal import RunJournal
    from tunnel_marl.training.rllib_ppo import RLlibConfig, run_settings

    run = tmp_path / "run"
    (run / "checkpoint").mkdir(parents=True)
    RunJournal.start(run, "rllib_ppo", run_settings(RLlibConfig.quick(out=str(run))))
    code, err = _run_recipe(run, "--robots", "5")
    assert code == 2 and len(err) == 1 and "n_robots" in err[0] and "5" in err[0], err


def test_recipe_checks_its_output_directory_and_settings(tmp_path):
    (tmp_path / "FILE").write_text("not a run\n")
    sim = tmp_path / "sim"
    assert cli_main(["simulate", "--trials", "1", "--hours", "0.05", "--out", str(sim)]) == 0
    for out, args, word, cwd in ((tmp_path / "FILE", [], "not a directory", None),
                                 (".", [], "current directory", tmp_path),
                                 (sim, [], "tunnel-marl simulate", None),
                                 (tmp_path / "o", ["--gamma", "2"], "gamma", None)):
        code, err = _run_recipe(out, *args, cwd=cwd)
        assert code == 2 and len(err) == 1, err
        assert err[0].startswith("tunnel-marl: error: ") and word in err[0], err
    assert not (sim / "config.json").exists() and not (tmp_path / "o").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE", "sim"]


@pytest.mark.xdist_group("ray")
def test_trust_model_resumes_a_run_without_its_journal(trained, tmp_path):
    from tunnel_marl.training.journal import JOURNAL_NAME, RunJournal

    run, argv = _copy_of(trained, tmp_path)
    (run / JOURNAL_NAME).unlink()   # e.g. a run of an older version
    r = recipe()
    with pytest.raises(ValueError, match="not recorded by this run"):
        r.main(r.parse_args(argv))
    r.main(r.parse_args([*argv, "--trust-model"]))
    with (run / "curve.csv").open() as f:
        assert [int(row["iteration"]) for row in csv.DictReader(f)] == [1, 2, 3]
    journal = RunJournal.read(run)
    assert journal.finished == 3 and list(journal.saved) == ["checkpoint"]


def test_a_fresh_run_never_writes_into_another_recipes_run(tmp_path):
    from tunnel_marl.training.journal import RunJournal

    run = tmp_path / "sb3_run"
    run.mkdir()
    RunJournal.start(run, "maskable_ppo", {"n_robots": 3})
    (run / "config.json").write_text("{}\n")
    code, err = _run_recipe(run)
    assert code == 2 and len(err) == 1 and "trained with maskable_ppo" in err[0], err
    assert (run / "config.json").read_text() == "{}\n"


# ---------------------------------------------------------------------------
# tampered checkpoints: every one is a one-line ValueError naming the checkpoint, or (for the files
# a load does not read) a policy that acts exactly like the original
# ---------------------------------------------------------------------------
MODULE = Path("learner_group", "learner", "rl_module", "shared")


class _Reduce:
    """Pickles as ``func(*args)``: what a tampered pickle can make of the globals the weights'
    unpickler allows."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _state(change):
    """A tampering of module_state.pkl: the pickle of ``change(weights)`` (a dict of arrays)."""
    def write(path: Path, original: dict) -> None:
        path.write_bytes(pickle.dumps(change(dict(original))))
    return write


def _with(**items):
    return _state(lambda s: {**s, **{k.replace("__", "."): v for k, v in items.items()}})


def _without(key):
    return _state(lambda s: {k: v for k, v in s.items() if k != key})


def _poked(key, value):
    def change(s):
        a = s[key].copy()
        a.flat[0] = value
        return {**s, key: a}
    return _state(change)


def _bytes(name, cut=None, raw=None):
    """A tampering of the module's file ``name``: cut to ``cut`` bytes, or replaced by ``raw``."""
    def write(path: Path, original: dict) -> None:
        target = path.parent / name
        target.write_bytes(target.read_bytes()[:cut] if raw is None else raw)
    return write


def _replace_by_directory(name):
    def write(path: Path, original: dict) -> None:
        (path.parent / name).unlink()
        (path.parent / name).mkdir()
    return write


def _remove(name):
    def write(path: Path, original: dict) -> None:
        (path.parent / name).unlink()
    return write


W = "net.pi.0.weight"
F32 = np.dtype("float32")
RLLIB_TAMPERING = {
    **{f"state cut to {n} bytes": _bytes("module_state.pkl", cut=n) for n in (0, 1, 10, 100, 2000, -1)},
    **{f"class file cut to {n} bytes": _bytes("class_and_ctor_args.pkl", cut=n) for n in (0, 1, 50, -1)},
    "state garbage": _bytes("module_state.pkl", raw=b"\x80\x05 not a pickle"),
    "state a directory": _replace_by_directory("module_state.pkl"),
    "class file a directory": _replace_by_directory("class_and_ctor_args.pkl"),
    "no class file": _remove("class_and_ctor_args.pkl"),
    "state a list": _state(lambda s: list(s.items())),
    "state None": _state(lambda s: None),
    "state an int": _state(lambda s: 3),
    "state a string": _state(lambda s: "weights"),
    "state empty": _state(lambda s: {}),
    "an integer key": _state(lambda s: {**s, 1: s[W]}),
    "a tuple key": _state(lambda s: {**s, ("net",): s[W]}),
    "a nested dict": _with(net__pi__0__weight={"a": np.zeros(2, np.float32)}),
    "a number for an array": _with(net__pi__0__bias=1.5),
    "a numpy scalar for an array": _with(net__pi__0__weight=np.float32(1.0)),
    "a 0-d array": _with(net__pi__0__weight=np.array(1.0, np.float32)),
    "a 1-d weight": _with(net__pi__0__weight=np.zeros(OBS_DIM, np.float32)),
    "a 3-d weight": _with(net__pi__0__weight=np.zeros((16, OBS_DIM, 1), np.float32)),
    "a layer index not a number": _with(net__pi__x__weight=np.zeros((16, OBS_DIM), np.float32)),
    "a layer without an index": _with(net__pi__weight=np.zeros((16, OBS_DIM), np.float32)),
    "pi weight missing": _without(W),
    "vf weight missing": _without("net.vf.0.weight"),
    "scale missing": _without("net.scale"),
    "an extra network tensor": _with(net__extra=np.zeros(3, np.float32)),
    "an extra tensor outside the network": _with(other=np.zeros(3, np.float32)),
    "pi weight of another width": _with(net__pi__0__weight=np.zeros((17, OBS_DIM), np.float32)),
    "vf weight of another shape": _with(net__vf__0__weight=np.zeros((16, OBS_DIM + 1), np.float32)),
    "scale of another shape": _with(net__scale=np.zeros(OBS_DIM - 1, np.float32)),
    "no hidden layer": _with(net__pi__0__weight=np.zeros((0, OBS_DIM), np.float32),
                             net__pi__2__weight=np.zeros((2, 0), np.float32)),
    **{f"{dtype} weights": _with(net__pi__0__weight=np.zeros((16, OBS_DIM), dtype))
       for dtype in ("float64", "float16", "int64", "uint64", "bool", "complex64", "datetime64[s]", "U3")},
    "object weights": _with(net__pi__0__weight=np.ones((16, OBS_DIM), object)),
    "structured weights": _with(net__pi__0__weight=np.zeros((16, OBS_DIM), [("a", "f4")])),
    "a NaN weight": _poked(W, np.nan),
    "an inf bias": _poked("net.vf.2.bias", np.inf),
    "a -inf scale": _poked("net.scale", -np.inf),
    "an array without data": _with(net__pi__0__weight=_Reduce(np.ndarray, (2**22, OBS_DIM), F32)),
    "an array too large for memory": _with(net__pi__0__weight=_Reduce(np.ndarray, (2**50,), F32)),
    "a bad dtype name": _with(x=_Reduce(np.dtype, "nonsense")),
    "a dtype of a number": _with(x=_Reduce(np.dtype, 5)),
}
"""Tamperings of the files a load reads, which every load (safe or trusted) refuses."""

RLLIB_HARMLESS = {
    "no metadata.json": _remove("metadata.json"),
    "metadata.json not JSON": _bytes("metadata.json", raw=b"{not json"),
    "metadata.json empty": _bytes("metadata.json", raw=b""),
    "metadata.json a list": _bytes("metadata.json", raw=b"[1]"),
}
"""Tamperings of files a load need not read: refused, or a policy that acts like the original."""


def _rllib_probs(policy) -> np.ndarray:
    obs = np.random.default_rng(0).random((40, OBS_DIM)).astype(np.float32) * 3
    return policy.action_probs(obs, np.ones((40, 2), bool))[0]


@pytest.mark.xdist_group("ray")
@pytest.mark.parametrize("trust", [False, True], ids=["safe", "trusted"])
def test_every_tampered_checkpoint_is_refused_in_one_line_or_acts_as_the_original(trained, tmp_path, trust):
    import shutil

    out, path = trained
    original_state = pickle.loads((path / MODULE / "module_state.pkl").read_bytes())
    original = _rllib_probs(load_policy(path, trust=trust))
    for name, tamper in {**RLLIB_TAMPERING, **RLLIB_HARMLESS}.items():
        bad = tmp_path / name
        shutil.copytree(path, bad)
        tamper(bad / MODULE / "module_state.pkl", original_state)
        try:
            policy = load_policy(bad, trust=trust)
        except ValueError as exc:
            assert "\n" not in str(exc) and str(bad) in str(exc), (name, str(exc))
        else:
            assert name in RLLIB_HARMLESS, f"{name}: loaded"
            np.testing.assert_array_equal(_rllib_probs(policy), original, err_msg=name)


@pytest.mark.xdist_group("ray")
@pytest.mark.parametrize("trust", [False, True], ids=["safe", "trusted"])
def test_non_finite_checkpoint_weights_are_refused_naming_the_file_and_the_tensor(trained, tmp_path, trust):
    import shutil

    out, path = trained
    bad = tmp_path / "nan"
    shutil.copytree(path, bad)
    state = bad / MODULE / "module_state.pkl"
    _poked("net.pi.2.weight", np.nan)(state, pickle.loads(state.read_bytes()))
    with pytest.raises(ValueError, match=r"module_state\.pkl.*net\.pi\.2\.weight holds NaN") as err:
        load_policy(bad, trust=trust)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("kwargs", [{"deterministic": "x"}, {"deterministic": 1}, {"trust": "no"}])
def test_load_rllib_policy_checks_the_type_of_every_argument(tmp_path, kwargs):
    from tunnel_marl.policies.rllib_policy import load_rllib_policy

    with pytest.raises(ValueError, match=f"^{next(iter(kwargs))} must be True"):
        load_rllib_policy(tmp_path, **kwargs)
