"""The package's layers: every import inside ``tunnel_marl/`` goes to the same layer or one below.

Read from the source (``ast``), so a lazy import inside a function counts as much as one at the
top of a module. The one exception is ``tunnel_marl.reproduce``, which runs the figure scripts
of ``experiments/`` (installed as ``tunnel_marl.experiments``) and imports them inside a function.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "tunnel_marl"

LAYERS: tuple[tuple[str, ...], ...] = (
    ("tunnel_marl._version", "tunnel_marl.util"),     # version, output files, dataclass docstrings
    ("tunnel_marl.model",),                           # params, limits, spaces, streams, core, reference
    ("tunnel_marl.envs",),                            # PettingZoo and SB3 adapters, rendering
    ("tunnel_marl.policies",),                        # scripted and learned controllers
    ("tunnel_marl.evaluation",),                      # evaluation loop, metrics, findings, benchmark
    ("tunnel_marl.training",),                        # SB3 driver and recipes
    ("tunnel_marl.perf",),                            # simulation and training throughput
    ("tunnel_marl.cli", "tunnel_marl.reproduce"),     # the commands
    ("tunnel_marl",),                                 # the public facade (parallel_env, env, vec_env, ...)
    ("tunnel_marl.experiments",),                     # the figure scripts (experiments/), above the library
)
"""Lowest first; a module may import its own layer and the layers before it."""
LAZY_ALLOWED = {("tunnel_marl.reproduce", "tunnel_marl.experiments")}
"""(importer, imported layer prefix) pairs allowed inside a function only."""


def layer_of(module: str) -> int | None:
    """Index in :data:`LAYERS` of ``module`` (longest matching prefix), None outside the package."""
    best, best_len = None, -1
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best_len:
                best, best_len = i, len(p)
    return best


def _is_module(name: str) -> bool:
    rel = Path(*name.split(".")[1:]) if "." in name else Path()
    return (PACKAGE / rel).with_suffix(".py").is_file() or (PACKAGE / rel / "__init__.py").is_file()


def imports_of(module: str, source: str, is_package: bool = False) -> list[tuple[str, int, bool]]:
    """``(imported module, line, inside a function)`` for every import of ``source``."""
    package = module if is_package else module.rpartition(".")[0]
    out: list[tuple[str, int, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                out.extend((a.name, child.lineno, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    parts = package.split(".")
                    base = ".".join(parts[: len(parts) - child.level + 1])
                    target = f"{base}.{child.module}" if child.module else base
                else:
                    target = child.module or ""
                for a in child.names:
                    sub = f"{target}.{a.name}"
                    name = sub if sub.startswith("tunnel_marl.") and _is_module(sub) else target
                    out.append((name, child.lineno, in_function))
            visit(child, inner)

    visit(ast.parse(source), False)
    return out


def upward_imports(module: str, source: str, is_package: bool = False) -> list[str]:
    """The imports of ``module`` that go to a higher layer than its own (as readable lines)."""
    own = layer_of(module)
    assert own is not None, f"{module} is in no layer of LAYERS"
    bad = []
    for name, line, lazy in imports_of(module, source, is_package):
        target = layer_of(name)
        if target is None or target <= own:
            continue
        if lazy and any(module == m and name.startswith(p) for m, p in LAZY_ALLOWED):
            continue
        bad.append(f"{module}:{line} imports {name} ({LAYERS[target][0]} is above {LAYERS[own][0]})")
    return bad


def library_modules() -> list[tuple[str, Path]]:
    mods = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods.append((name, path))
    return mods


@pytest.mark.parametrize("module,path", library_modules(), ids=lambda v: v if isinstance(v, str) else "")
def test_no_upward_import(module: str, path: Path) -> None:
    assert upward_imports(module, path.read_text(encoding="utf-8"), path.name == "__init__.py") == []


def test_the_check_catches_an_upward_import() -> None:
    assert upward_imports("tunnel_marl.model.core", "from ..envs import render\n")
    lazy = "def f():\n    from tunnel_marl.training import driver\n"
    assert upward_imports("tunnel_marl.policies.learned", lazy)
    assert upward_imports("tunnel_marl.util.outputs", "from tunnel_marl import __version__\n")
    assert upward_imports("tunnel_marl.evaluation.benchmark", "from tunnel_marl.experiments import common\n")
    assert upward_imports("tunnel_marl.reproduce", "from tunnel_marl.experiments import misses\n")  # eager
    assert not upward_imports("tunnel_marl.reproduce", "def f():\n    import tunnel_marl.experiments.fig6\n")
    assert not upward_imports("tunnel_marl.envs.render", "from ..model.core import TunnelState\n")


def test_every_subpackage_is_in_a_layer_and_installed() -> None:
    tomllib = pytest.importorskip("tomllib")
    packages = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    for init in PACKAGE.rglob("__init__.py"):
        name = ".".join(init.parent.relative_to(ROOT).parts)
        assert layer_of(name) is not None, name
        assert name in packages, f"{name} is missing from pyproject's packages"
