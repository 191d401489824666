"""The package works when installed from a wheel, away from the source checkout: ``tunnel-marl
train`` finds every recipe in the package, RLlib's included, and ``reproduce`` its figure scripts
(``experiments/``, installed as ``tunnel_marl.experiments``)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory holding only the package installed from a wheel built from a copy of the sources."""
    pytest.importorskip("setuptools")
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in ("tunnel_marl", "experiments"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
                    "-w", str(tmp / "dist"), str(src)], check=True, capture_output=True, timeout=300)
    (wheel,) = (tmp / "dist").glob("tunnel_marl-*.whl")
    site = tmp / "site"
    with zipfile.ZipFile(wheel) as zf:   # a pure-Python wheel installs by unpacking it
        zf.extractall(site)
    return site


def run_outside(site: Path, code: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``code`` in a fresh interpreter started in ``cwd``, with ``site`` first on sys.path and the
    checkout nowhere on it (not even the working directory; the editable install's finder comes
    after the path entries)."""
    prelude = (f"import sys; sys.path[:] = [{str(site)!r}] + [p for p in sys.path if p not in ('', '.')]; "
               f"assert not any(p in ('', '.', {str(ROOT)!r}) for p in sys.path), sys.path; "
               "import tunnel_marl; "
               f"assert tunnel_marl.__file__.startswith({str(site)!r}), tunnel_marl.__file__\n")
    return subprocess.run([sys.executable, "-c", prelude + code], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_wheel_holds_the_layers_the_data_and_the_scripts(site: Path) -> None:
    pkg = site / "tunnel_marl"
    for sub in ("util", "model", "envs", "policies", "evaluation", "training", "perf", "experiments"):
        assert (pkg / sub / "__init__.py").is_file(), sub
    assert (pkg / "training" / "recipes.py").is_file() and (pkg / "data" / "shipped_policy.json").is_file() \
        and (pkg / "data" / "maskable_ppo.zip").is_file()
    for name in ("rllib_ppo.py", "rllib_config.py", "journal.py"):
        assert (pkg / "training" / name).is_file(), name
    assert not (site / "baselines").exists()


def test_train_resolves_its_recipe_from_the_installed_package(site: Path, tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    code = (
        "from tunnel_marl import cli\n"
        "from tunnel_marl.training import recipes\n"
        "assert recipes.__file__.startswith(sys.path[0])\n"
        "recipes.train = lambda cfg, algo: (print('TRAIN', algo, type(cfg).__name__, cfg.timesteps)\n"
        "                                   or 'm.zip')\n"
        "try:\n"
        "    cli.main(['train', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "assert cli.main(['train', '--recipe', 'recurrent_ppo', '--timesteps', '64', '--quick',\n"
        "                 '--no-progress', '--out', 'run']) == 0\n"
        "import types\n"
        "stub = types.ModuleType('tunnel_marl.training.rllib_ppo')   # the trainer, without Ray starting\n"
        "stub.train = lambda cfg: print('RLLIB', type(cfg).__name__, cfg.iterations, cfg.address) or 'ckpt'\n"
        "sys.modules[stub.__name__] = stub\n"
        "sys.exit(cli.main(['train', '--recipe', 'rllib_ppo', '--iterations', '3', '--address', 'auto',\n"
        "                   '--quick', '--out', 'rllib_run']))\n"
    )
    res = run_outside(site, code, tmp_path)
    assert res.returncode == 0, res.stderr
    assert "maskable_ppo, ppo, recurrent_ppo, rllib_ppo" in res.stdout       # the --help text
    assert "settings of the rllib_ppo recipe" in res.stdout and "--num-env-runners" in res.stdout
    assert "TRAIN recurrent_ppo RecurrentPPOConfig 64" in res.stdout and "wrote m.zip" in res.stdout
    assert "RLLIB RLlibConfig 3 auto" in res.stdout and "wrote ckpt" in res.stdout


def test_reproduce_finds_its_scripts_in_the_installed_package(site: Path, tmp_path: Path) -> None:
    code = ("import importlib\n"
            "from tunnel_marl.reproduce import SCRIPTS\n"
            "for s in SCRIPTS:\n"
            "    m = importlib.import_module(f'tunnel_marl.experiments.{s.module}')\n"
            "    assert m.__file__.startswith(sys.path[0]), m.__file__\n"
            "print('OK', len(SCRIPTS))\n")
    res = run_outside(site, code, tmp_path)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("OK ")
