"""The package's layers: every import inside ``tunnel_marl/`` goes to the same layer or one below,
and no modules of the package import each other in a circle.

Read from the source (``ast``), so a lazy import inside a function counts as much as one at the
top of a module. The one exception to the layers is ``tunnel_marl.reproduce``, which runs the
figure scripts of ``experiments/`` (installed as ``tunnel_marl.experiments``) and imports them
inside a function. The circle check has no exception: it covers ``tunnel_marl/`` and
``experiments/``, inside a layer as across layers, lazy imports included (a circle closed only
by an import inside a function is one all the same: the two modules still need each other).
"""

from __future__ import annotations

import ast
import functools
from collections.abc import Collection, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "tunnel_marl"
EXPERIMENTS = ROOT / "experiments"
"""Installed as ``tunnel_marl.experiments`` (pyproject's package-dir)."""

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


@functools.cache
def module_names() -> frozenset[str]:
    """The names of every module of the package (:func:`package_modules`)."""
    return frozenset(name for name, _ in package_modules())


def imports_of(module: str, source: str, is_package: bool = False,
               known: Collection[str] | None = None) -> list[tuple[str, int, bool]]:
    """``(imported module, line, inside a function)`` for every import of ``source``; ``from P import
    N`` names the module ``P.N`` when that is one of ``known`` (default: :func:`module_names`)."""
    known = module_names() if known is None else known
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
                    name = sub if sub in known else target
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


def package_modules() -> list[tuple[str, Path]]:
    """Every module of the installed package: ``tunnel_marl/`` and ``experiments/`` (as
    ``tunnel_marl.experiments``)."""
    scripts = [("tunnel_marl.experiments" if p.stem == "__init__" else f"tunnel_marl.experiments.{p.stem}", p)
               for p in sorted(EXPERIMENTS.glob("*.py"))]
    return library_modules() + scripts


def import_cycles(sources: Mapping[str, tuple[str, bool]]) -> list[str]:
    """Every circle of imports among the modules of ``sources`` (``{module: (source, is_package)}``), each
    as one readable line naming every import of it (with its line, and whether it is inside a
    function); ``[]`` when there is none. An import of a module outside ``sources`` is no edge."""
    known = set(sources) | module_names()
    edges: dict[str, dict[str, tuple[int, bool]]] = {}
    for module, (source, is_package) in sources.items():
        out = edges.setdefault(module, {})
        for name, line, lazy in imports_of(module, source, is_package, known):
            if name in sources and name not in out:
                out[name] = (line, lazy)
    # strongly connected components (Tarjan), then one circle through each that has one
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    components: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            components.append(comp)

    for v in sorted(edges):
        if v not in index:
            visit(v)
    lines = []
    for comp in components:
        members = set(comp)
        start = min(comp)
        if len(comp) == 1 and start not in edges[start]:
            continue
        path, seen = [start], {start}   # walk inside the component back to its start
        while True:
            nxt = sorted(w for w in edges[path[-1]] if w in members)
            back = [w for w in nxt if w == start]
            if back or not (fresh := [w for w in nxt if w not in seen]):
                path.append(start)
                break
            path.append(fresh[0])
            seen.add(fresh[0])
        steps = []
        for a, b in zip(path, path[1:], strict=False):
            line, lazy = edges[a][b]
            steps.append(f"{a}:{line} imports {b}" + (" (inside a function)" if lazy else ""))
        lines.append("; ".join(steps))
    return lines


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


def test_no_import_cycle_inside_or_between_layers() -> None:
    sources = {name: (path.read_text(encoding="utf-8"), path.name == "__init__.py")
               for name, path in package_modules()}
    cycles = import_cycles(sources)
    assert not cycles, ("modules that import each other (an import inside a function counts too): "
                        + " | ".join(cycles))


def test_the_cycle_check_catches_a_crafted_cycle() -> None:
    a, b, c = "tunnel_marl.evaluation.a", "tunnel_marl.evaluation.b", "tunnel_marl.evaluation.c"
    lazy_back = {a: ("from .b import run\n", False), b: ("def run():\n    from .a import helper\n", False),
                 c: ("from . import a\n", False)}
    cycles = import_cycles(lazy_back)
    assert cycles == [f"{a}:1 imports {b}; {b}:2 imports {a} (inside a function)"]
    three = {a: ("from . import b\n", False), b: ("import tunnel_marl.evaluation.c\n", False),
             c: ("from tunnel_marl.evaluation.a import x\n", False)}
    assert import_cycles(three) == [f"{a}:1 imports {b}; {b}:1 imports {c}; {c}:1 imports {a}"]
    package = {"tunnel_marl.evaluation": ("from .a import f\n", True), a: ("from . import g\n", False)}
    assert len(import_cycles(package)) == 1   # a package and its module
    assert import_cycles({a: ("from .b import run\n", False), b: ("import numpy\n", False)}) == []
    assert import_cycles({a: ("from . import a\n", False)}) == [f"{a}:1 imports {a}"]


def test_every_subpackage_is_in_a_layer_and_installed() -> None:
    tomllib = pytest.importorskip("tomllib")
    packages = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    for init in PACKAGE.rglob("__init__.py"):
        name = ".".join(init.parent.relative_to(ROOT).parts)
        assert layer_of(name) is not None, name
        assert name in packages, f"{name} is missing from pyproject's packages"
