"""The check that two versions of the model give the same distributions of results.

The slow tests compare this version's samples (seed 1001) with those stored in
``tests/data/distributions.json`` (seed 1000, written by ``python -m
tunnel_marl.evaluation.equivalence --out tests/data/distributions.json``), and show that a
perturbed model fails the same check.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tunnel_marl.evaluation import equivalence as eq
from tunnel_marl.model.params import make_params

STORED = Path(__file__).parent / "data" / "distributions.json"


def _normal(seed: int, n: int = 200, mean: float = 10.0, sd: float = 2.0) -> np.ndarray:
    return np.random.default_rng(seed).normal(mean, sd, n)


def test_same_distributions_hold_and_a_shift_or_a_spread_differs() -> None:
    ref = {f"q{k}": _normal(k) for k in range(20)}
    same = {f"q{k}": _normal(100 + k) for k in range(20)}
    assert all(r["holds"] for r in eq.compare(ref, same))
    shifted = dict(same, q3=_normal(7, mean=12.0))             # one standard deviation
    rows = {r["quantity"]: r for r in eq.compare(ref, shifted)}
    assert not rows["q3"]["holds"] and rows["q3"]["z"] > rows["q3"]["z_max"]
    assert sum(not r["holds"] for r in rows.values()) == 1
    wider = dict(same, q5=_normal(9, sd=4.0))                  # the same mean, twice the spread
    rows = {r["quantity"]: r for r in eq.compare(ref, wider)}
    assert not rows["q5"]["holds"] and rows["q5"]["ks_p"] < 0.01 / 20


def test_ks_statistic_matches_scipy() -> None:
    stats = pytest.importorskip("scipy.stats")
    a, b = _normal(1, 150), _normal(2, 230, mean=10.3)
    d, p = eq.ks_2samp(a, b)
    ref = stats.ks_2samp(a, b, method="asymp")
    assert d == pytest.approx(ref.statistic, abs=1e-12)
    assert abs(p - ref.pvalue) < 0.05
    assert eq.ks_2samp(a, a) == (0.0, 1.0)


def test_a_missing_quantity_is_named() -> None:
    with pytest.raises(KeyError, match="lack b"):
        eq.compare({"a": _normal(1), "b": _normal(2)}, {"a": _normal(3)})


@pytest.mark.parametrize("text, match", [
    ("not json", "not a samples file"),
    ('{"samples": 3}', "no 'samples' object"),
    ('{"samples": {"x/y": [1.0]}}', "at least 2 finite numbers"),
    ('{"samples": {"x/y": [1.0, NaN]}}', "at least 2 finite numbers"),
])
def test_a_bad_samples_file_gets_one_line(tmp_path, capsys, text, match) -> None:
    path = tmp_path / "s.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        eq.load(path)
    assert eq.main(["--against", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err


def test_the_stored_samples_cover_every_setting_and_metric() -> None:
    samples, header = eq.load(STORED)
    assert set(samples) == {f"{s}/{m}" for s in eq.SETTINGS for m in eq.METRICS}
    assert header["seed"] == eq.STORED_SEED and header["trials"] == eq.TRIALS
    assert {"environment", "env_version", "tunnel_marl_version", "command"} <= set(header)
    assert all(v.size == eq.TRIALS for v in samples.values())


def test_save_and_load_round_trip(tmp_path) -> None:
    s = {"a/b": _normal(1, 5)}
    eq.save(tmp_path / "s.json", s, seed=3)
    back, header = eq.load(tmp_path / "s.json")
    assert np.array_equal(back["a/b"], s["a/b"]) and header["seed"] == 3
    assert json.loads((tmp_path / "s.json").read_text())["command"].startswith("python -m ")


@pytest.mark.slow
def test_this_version_has_the_stored_distributions() -> None:
    """Findings' and benchmark's quantities of seed 1001 against the stored seed 1000."""
    reference, _ = eq.load(STORED)
    rows = eq.compare(reference, eq.collect(eq.STORED_SEED + 1))
    assert all(r["holds"] for r in rows), "\n" + eq.format_rows(rows)


@pytest.mark.slow
def test_a_perturbed_model_fails_the_check() -> None:
    """Robots 10% slower: the same check finds the difference."""
    reference, _ = eq.load(STORED)
    settings = ("reversal", "adaptive")
    ref = {k: v for k, v in reference.items() if k.split("/")[0] in settings}
    base = make_params()
    slow = eq.collect(eq.STORED_SEED + 1, overrides={"speed_in": base.speed_in * 0.9,
                                                     "speed_out": base.speed_out * 0.9}, settings=settings)
    rows = eq.compare(ref, slow)
    assert not all(r["holds"] for r in rows), "\n" + eq.format_rows(rows)
