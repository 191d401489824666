"""The README is a user's guide, and every generated results page is exactly what its data formats to.

Nothing in ``docs/report``, ``docs/benchmark`` or ``docs/speed`` is typed by hand: each page is
rendered from the JSON beside it by the function the measuring command uses, and the README
only links to those pages (no figure copied from them).
"""

from __future__ import annotations

import ast
import contextlib
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tunnel_marl import cli
from tunnel_marl._version import ENV_NAME, __version__, provenance
from tunnel_marl.evaluation.benchmark_report import markdown_report
from tunnel_marl.experiments import methods
from tunnel_marl.model.params import PARAM_NAMES
from tunnel_marl.model.spaces import OBS_DIM, OBS_FIELDS, observation_markdown
from tunnel_marl.perf import pages, throughput, training_throughput
from tunnel_marl.reproduce import render_markdown
from tunnel_marl.util.outputs import in_progress, replace_dir

WAIT_S = 600
"""s a subprocess of a test may take: about 10 s alone, generous for a busy 2-core machine."""

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
RESULT_PAGES = ("docs/report/report.md", "docs/benchmark/benchmark.md", "docs/methods/methods.md",
                "docs/speed/speed.md", "docs/speed/training/speed.md")


def _data(page: str) -> dict:
    name = {"report.md": "report.json", "benchmark.md": "benchmark.json", "speed.md": "speed.json",
            "methods.md": "methods.json"}
    path = ROOT / page
    return json.loads((path.parent / name[path.name]).read_text(encoding="utf-8"))


PAGE_RENDERERS: list[tuple[str, Any]] = [
    ("docs/report/report.md", render_markdown),
    ("docs/benchmark/benchmark.md", markdown_report),
    ("docs/methods/methods.md", methods.render),
    ("docs/speed/speed.md", lambda d: pages.speed_page(d, throughput.format_table(d["records"]))),
]
"""Each generated page with the function that renders it from its data."""


@pytest.mark.parametrize("page, render", [
    ("docs/report/report.md", render_markdown),
    ("docs/benchmark/benchmark.md", markdown_report),
    ("docs/methods/methods.md", methods.render),
    ("docs/speed/speed.md", lambda d: pages.speed_page(d, throughput.format_table(d["records"]))),
    ("docs/speed/training/speed.md",
     lambda d: pages.speed_page(d, training_throughput.format_table(d["records"]))),
])
def test_generated_page_equals_its_data(page, render):
    assert (ROOT / page).read_text(encoding="utf-8") == render(_data(page)), \
        f"{page} is not what its data formats to: rerun the command named on the page"


@pytest.mark.parametrize("page, render", PAGE_RENDERERS, ids=[p for p, _ in PAGE_RENDERERS])
def test_generated_page_prints_the_environment_version_of_its_data(page, render):
    """Every page renderer prints the line of the data's provenance, and no line for data without it
    (the pages generated before the environment had a version)."""
    line = f"environment {ENV_NAME}, tunnel-marl {__version__}"
    old = {k: v for k, v in _data(page).items() if k not in ("environment", "env_version")}
    assert line not in render(old)
    rendered = render({**old, **provenance()})
    assert f"\n{line}\n" in rendered and rendered.count(line) == 1


def test_readme_opens_with_the_two_commands():
    first = README.splitlines()[:6]
    assert first[0].startswith("# ") and first[2] == "```"
    assert first[3].startswith("make demo") and first[4].startswith("make test")


def test_readme_copies_no_result():
    """Results live in the generated pages; the README links to them and quotes none."""
    assert "±" not in README
    assert not re.search(r"\d\s*g/h", README)
    assert not re.search(r"robot-ticks/s", README)
    assert not re.search(r"\d[\d,.]*\s*(g|kg)\b(?! =)", README.replace("{mass:.0f} g", ""))
    for page in RESULT_PAGES:
        assert f"]({page})" in README, page


def test_readme_links_resolve():
    for target in re.findall(r"\]\(([^)#]+)\)", README):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target


def test_readme_gif_and_its_command():
    gif = ROOT / "docs" / "media" / "robots.gif"
    assert gif.is_file() and gif.stat().st_size < 2 * 1024 * 1024
    line = next(x for x in README.splitlines() if x.startswith("tunnel-marl render "))
    args = cli.build_parser().parse_args(shlex.split(line)[1:])
    assert args.func is cli.cmd_render and args.out == "docs/media/robots.gif"


def test_observation_tables_of_the_docs_are_the_observation_table():
    """The README's and docs/model.md's observation tables are what the one table renders to."""
    table = observation_markdown()
    for path in (ROOT / "README.md", ROOT / "docs" / "model.md"):
        assert table in path.read_text(), f"{path.name}: paste spaces.observation_markdown() in place"
    assert f"Box({OBS_DIM},)" in README


def test_readme_tables_name_the_model():
    params = README[README.index("| group | parameters |"):README.index("## Command line")]
    assert set(re.findall(r"`(\w+)`", params)) <= set(PARAM_NAMES)
    commands = README[README.index("## Command line"):README.index("## Running on a cluster")]
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    for name in sub.choices:
        assert f"`tunnel-marl {name}" in commands, name


def test_usage_page_keeps_the_reference_sections():
    usage = (ROOT / "docs" / "usage.md").read_text(encoding="utf-8")
    for heading in ("### Output directories", "### Bounds", "### Model files and trust",
                    "### `summary.json`"):
        assert heading in usage, heading


# ---------------------------------------------------------------------------
# every code line of the README works as written
# ---------------------------------------------------------------------------
FENCED = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)
README_PROSE = FENCED.sub("", README)
INLINE = [s for s in re.findall(r"`([^`\n]+)`", README_PROSE)]
EVAL_CAP = {"num_trials": 8, "duration": 1800.0}
"""The README's evaluations run at most 8 trials of at most 0.5 h here (its evaluation of a learned
policy, 200 trials of 3 h, alone takes about 10 s); everything else runs as written."""
PLACEHOLDERS = {"K": "2", "N": "2", "S": "0", "DIR": "out", "PATH": "model.zip", "ADDRESS": "auto"}
NAME_OF_FLAG = {"--policy": "adaptive", "--recipe": "maskable_ppo"}
"""Sample values for the placeholders of the README's command lines."""
THIRD_PARTY_NAMES = {"ParallelEnv": "pettingzoo", "VecEnv": "stable_baselines3.common.vec_env"}


def _python_spans() -> list[str]:
    """Inline spans that are Python code: expressions or statements with a call, except the space
    notation ``Discrete(2)`` / ``Box(24,)``."""
    out = []
    for span in INLINE:
        if re.match(r"^(Discrete|Box)\(", span):
            continue
        try:
            tree = ast.parse(span)
        except SyntaxError:
            continue
        if any(isinstance(n, ast.Call) for n in ast.walk(tree)):
            out.append(span)
    return out


def test_readme_python_runs_top_down_as_one_session(tmp_path):
    """Every ```python block and every inline Python span, in the README's order, in one fresh
    interpreter (as a reader pasting them in turn; a fresh one, so that nothing this test process
    has imported hides a missing import). ``runs/mppo/model.zip``, which the README trains with
    ``tunnel-marl train``, is the package's MaskablePPO example here, and ``runs/es/model.json``
    the shipped policy."""
    from tunnel_marl.policies.catalog import SB3_EXAMPLE, SHIPPED_POLICY

    snippets: list[tuple[str, str]] = []
    spans = _python_spans()
    assert spans, "the README has inline Python"
    pos = 0
    for m in FENCED.finditer(README):
        prose = README[pos:m.start()]
        snippets += [(f"inline `{s}`", s) for s in spans if f"`{s}`" in prose]
        if m.group(1) == "python":
            snippets.append((f"block at line {README[:m.start()].count(chr(10)) + 1}", m.group(2)))
        pos = m.end()
    snippets += [(f"inline `{s}`", s) for s in spans if f"`{s}`" in README[pos:]]
    assert sum(1 for name, _ in snippets if name.startswith("inline")) >= len(set(spans))
    (tmp_path / "runs" / "mppo").mkdir(parents=True)
    (tmp_path / "runs" / "mppo" / "model.zip").write_bytes(SB3_EXAMPLE.read_bytes())
    (tmp_path / "runs" / "es").mkdir(parents=True)
    (tmp_path / "runs" / "es" / "model.json").write_bytes(SHIPPED_POLICY.read_bytes())
    (tmp_path / "snippets.json").write_text(json.dumps(snippets))
    runner = (
        "import inspect, json, traceback\n"
        "import tunnel_marl.evaluation.evaluate as ev\n"
        "real, sig = ev.evaluate, inspect.signature(ev.evaluate)\n"
        "def capped(*a, **k):\n"
        "    b = sig.bind(*a, **k)\n"
        f"    b.arguments['num_trials'] = min(b.arguments['num_trials'], {EVAL_CAP['num_trials']})\n"
        f"    b.arguments['duration'] = min(b.arguments.get('duration') or 1e9,\n"
        f"                                  b.arguments['params'].trial_duration, {EVAL_CAP['duration']})\n"
        "    return real(*b.args, **b.kwargs)\n"
        "ev.evaluate = capped\n"
        "ns = {'__name__': '__main__'}\n"
        "for name, code in json.load(open('snippets.json')):\n"
        "    try:\n"
        "        exec(compile(code, name, 'exec'), ns)\n"
        "    except BaseException:\n"
        "        print(f'README {name} fails:', traceback.format_exc(limit=-2))\n"
        "        raise SystemExit(1)\n"
    )
    res = subprocess.run([sys.executable, "-c", runner], cwd=tmp_path, capture_output=True, text=True,
                         timeout=600)   # about 15 s; generous for a busy 2-core machine
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


def _expand(command: str) -> list[list[str]]:
    """The argument lists a documented command line stands for: each ``[...]`` part left out and put
    in, ``...`` dropped, placeholders replaced by sample values."""
    words = shlex.split(command.replace("[", " [ ").replace("]", " ] ").replace("...", ""))
    variants: list[list[str]] = [[]]
    i = 0
    while i < len(words):
        if words[i] == "[":
            j = words.index("]", i)
            variants = [v + extra for v in variants for extra in ([], words[i + 1:j])]
            i = j + 1
        else:
            variants = [v + [words[i]] for v in variants]
            i += 1
    out = []
    for v in variants:
        out.append([NAME_OF_FLAG.get(v[k - 1], w) if w == "NAME" else PLACEHOLDERS.get(w, w)
                    for k, w in enumerate(v)])
    return out


def _check_tunnel_marl(command: str) -> None:
    for argv in _expand(command):
        assert argv[0] == "tunnel-marl", command
        try:
            args = cli.build_parser().parse_args(argv[1:])
        except SystemExit as exc:
            raise AssertionError(f"README command {' '.join(argv)!r} does not parse") from exc
        assert args.command == argv[1], command


def _script_parsers() -> dict[str, Any]:
    """The command-line parser of each script the README names, as a function of its arguments."""

    from tunnel_marl.experiments import calibrate, common

    def calibrate_help(args: list[str]) -> Any:
        assert args and args[0] in calibrate.COMMANDS, args
        with pytest.raises(SystemExit) as done:
            calibrate.main([args[0], "--help"])
        assert done.value.code == 0

    return {
        "experiments/methods.py": lambda args: common.parse_config(methods.Config, methods.__doc__, args),
        "experiments/calibrate.py": calibrate_help,
    }


def _check_command(command: str, scripts: dict[str, Any]) -> None:
    """A shell command of the README: a ``tunnel-marl`` line parses, a script exists and parses its
    flags, a ``make`` target and a ``pip`` extra exist."""
    words = shlex.split(command)
    if words[0] == "tunnel-marl":
        _check_tunnel_marl(command)
    elif words[0] == "make":
        assert re.search(rf"^{re.escape(words[1])}:", (ROOT / "Makefile").read_text(), re.M), command
    elif words[0] == "pip":
        extras = re.findall(r"\[(\w+)\]", command)
        pyproject = (ROOT / "pyproject.toml").read_text()
        assert extras and all(re.search(rf"^{e} = \[", pyproject, re.M) for e in extras), command
    else:
        script, args = (words[1], words[2:]) if words[0] == "python" else (words[0], words[1:])
        matches = [k for k in scripts if k == script or k.endswith("/" + script)]
        assert len(matches) == 1 and (ROOT / matches[0]).is_file(), f"no script of ours: {command}"
        for argv in _expand(" ".join(args)):
            scripts[matches[0]](argv)


def _check_flag(span: str) -> None:
    """A flag (with its documented value) that some ``tunnel-marl`` command takes: parsed by a parser
    holding that command's action of the flag alone (so its nargs, type and choices apply)."""
    import argparse
    import io

    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    for argv in _expand(span):
        actions = [a for p in sub.choices.values() for a in p._actions if argv[0] in a.option_strings]
        assert actions, f"README flag {span!r} is no flag of tunnel-marl"
        taken = []
        for action in actions:
            alone = argparse.ArgumentParser(add_help=False, exit_on_error=False)
            alone._add_action(action)
            try:
                with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                    alone.parse_args(argv)
            except SystemExit as exc:   # --help prints and exits 0
                taken.append(exc.code == 0)
            except argparse.ArgumentError:
                taken.append(False)
            else:
                taken.append(True)
        assert any(taken), f"README flag {' '.join(argv)!r} does not parse"


def test_readme_shell_lines_and_flags_are_the_projects():
    """Every fenced shell line and every inline command or flag of the README is valid for the
    project's parsers (``tunnel-marl``, the scripts), its Makefile and its extras."""
    scripts = _script_parsers()
    commands = 0
    for m in FENCED.finditer(README):
        lang, body = m.group(1), m.group(2)
        assert lang in ("", "python", "bibtex"), f"README block of unknown language {lang!r}"
        if lang == "":
            for line in body.splitlines():
                line = line.split("#")[0].strip()
                if line:
                    _check_command(line, scripts)
                    commands += 1
    flags = 0
    for span in INLINE:
        if re.match(r"^(tunnel-marl|python|make|pip) |^\w+\.py \w+", span):
            _check_command(span, scripts)
            commands += 1
        elif span.startswith("--"):
            _check_flag(span)
            flags += 1
    assert commands >= 10 and flags >= 3


def test_readme_inline_names_and_values_are_the_projects():
    """Every other inline span names something that exists (a parameter, an observation field, an
    env option, a recipe, a command, an extra, a file the commands write) or is a value the env
    takes; a span of no kind fails, so that new README code gets checked too."""
    import importlib

    import gymnasium

    import tunnel_marl
    from tunnel_marl.envs.pettingzoo_env import ENV_OPTIONS
    from tunnel_marl.training.recipes import RECIPE_NAMES

    env = tunnel_marl.parallel_env()
    pyproject = (ROOT / "pyproject.toml").read_text()
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    names = {*PARAM_NAMES, *(f.name for f in OBS_FIELDS), *ENV_OPTIONS, *RECIPE_NAMES, *sub.choices,
             *tunnel_marl.__all__, *re.findall(r"^(\w+) = \[", pyproject, re.M)}
    python = set(_python_spans())
    unchecked = []
    for span in INLINE:
        if span in python or re.match(r"^(tunnel-marl|python|make|pip) |^\w+\.py \w+|^--", span):
            continue   # run or parsed by the tests above
        if span == "Discrete(2)":
            assert env.action_space("robot_0") == gymnasium.spaces.Discrete(2)
        elif re.fullmatch(r"Box\((\d+),\)", span):
            assert env.observation_space("robot_0")["observation"].shape == (int(span[4:-2]),)
        elif span == "robot_0 ... robot_{N-1}":
            assert tunnel_marl.parallel_env(n_robots=4).possible_agents == [f"robot_{i}" for i in range(4)]
        elif re.fullmatch(r"\w+=.+", span):   # an option of parallel_env, as written
            name, value = span.split("=", 1)
            tunnel_marl.parallel_env(**{name: ast.literal_eval(value)})
        elif re.fullmatch(r"\.?[\w.-]*\.(zip|json|md|csv|gif|png)|\.venv", span):
            assert span == ".venv" or re.search(re.escape(span), (ROOT / "tunnel_marl").joinpath(
                "cli.py").read_text() + (ROOT / "docs" / "usage.md").read_text()), span
        elif re.fullmatch(r"[A-Za-z_]\w*", span) and span not in ("None", "False", "True"):
            if span in THIRD_PARTY_NAMES:
                assert hasattr(importlib.import_module(THIRD_PARTY_NAMES[span]), span), span
            else:
                assert span in names, f"README names {span!r}, which is nothing of the project"
        else:
            try:
                value = ast.literal_eval(span)
            except (ValueError, SyntaxError):
                unchecked.append(span)
                continue
            if isinstance(value, str):   # a value of an env option
                accepted = []
                for option in ("reward", "render_mode"):
                    with contextlib.suppress(ValueError):
                        tunnel_marl.parallel_env(**{option: value})
                        accepted.append(option)
                assert accepted, f"README value {span} is no value of an env option"
    assert not unchecked, f"README spans of no known kind (teach this test to check them): {unchecked}"


def test_load_policy_is_reached_from_a_bare_import_without_torch():
    """``tunnel_marl.load_policy`` and ``tunnel_marl.policies.learned.load_policy`` work after a bare
    ``import tunnel_marl``; importing them needs no torch (an SB3 zip then says what to install)."""
    from tunnel_marl.policies.catalog import SB3_EXAMPLE, SHIPPED_POLICY

    code = (
        "import sys\n"
        "for m in ('torch', 'stable_baselines3', 'sb3_contrib'): sys.modules[m] = None\n"
        "import tunnel_marl\n"
        "from tunnel_marl.policies.learned import load_policy\n"
        "assert tunnel_marl.policies.learned.load_policy is load_policy\n"
        "try:\n"
        f"    tunnel_marl.load_policy({str(SB3_EXAMPLE)!r})\n"
        "except ValueError as e:\n"
        "    print('REFUSED', e)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=WAIT_S)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("REFUSED loading a learned policy with maskable_ppo needs torch"), res.stdout
    assert res.stdout.count("\n") == 1
    plain = code.replace(repr(str(SB3_EXAMPLE)), repr(str(SHIPPED_POLICY)))
    plain = plain.replace("print('REFUSED', e)", "raise")
    shipped = subprocess.run([sys.executable, "-c", plain], capture_output=True, text=True, timeout=WAIT_S)
    assert shipped.returncode == 0, shipped.stderr   # the shipped policy is a compiled network: no torch


# ---------------------------------------------------------------------------
# the project speaks of itself: no machine paths, no tracker numbers
# ---------------------------------------------------------------------------
ABSOLUTE_PATH = re.compile(r"""(?:^|[\s"'`(=])(/(?:home|root|tmp|work|Users|mnt|var|opt|usr|srv)/[\w.-]+)""")
"""An absolute path of a machine (a generated page or JSON names files relative to the repo)."""
TRACKER = re.compile(r"\b[Ii]ssues?[ -]?#?\d+|(?<![\w/&])#\d{2,}\b|\bbefore-issue")
"""A tracker number (the project says what changed, not which ticket asked)."""


def _text_files(*roots: str) -> list[Path]:
    out = []
    for root in roots:
        base = ROOT / root
        paths = [base] if base.is_file() else base.rglob("*")
        # a running command's staging directory or temporary file is work in progress, not a page
        # (a staging manifest names the target's absolute path, for a resume or a clean-up)
        out += [p for p in paths if p.is_file() and "__pycache__" not in p.parts
                and not any(in_progress(part) for part in p.parts)
                and p.suffix in (".md", ".json", ".csv", ".py", ".toml", ".txt")]
    return sorted(out)


def test_no_generated_page_or_json_names_a_path_of_the_machine_that_made_it():
    found = [f"{p.relative_to(ROOT)}: {m.group(1)}" for p in _text_files("docs")
             for m in ABSOLUTE_PATH.finditer(p.read_text(encoding="utf-8"))]
    assert not found, found[:10]
    assert ABSOLUTE_PATH.search('"out": "/work/main/docs/report"')   # the check can fail
    # it skips only a run's staging, named as runs name it
    assert in_progress(replace_dir(ROOT / "docs" / "methods", "methods").path.name)
    assert not any(in_progress(part) for part in Path("docs/methods/methods.json").parts)


def test_no_tracker_numbers_anywhere_in_the_tree():
    found = [f"{p.relative_to(ROOT)}:{i}" for p in _text_files("docs", "tunnel_marl", "experiments", "tests",
                                                                "baselines", "README.md", "pyproject.toml",
                                                                "Makefile")
             for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
             if TRACKER.search(line) and "TRACKER" not in line]
    assert not found, found[:20]
    # the check can fail: samples of a tracker number, put together here so that this file names none
    word, mark = "issue", "#"
    assert TRACKER.search(f"targets ({word} 0)") and TRACKER.search(f"see {mark}00")
    assert not any(TRACKER.search(p.as_posix()) for p in (ROOT / "docs").rglob("*"))


def _layout_map() -> dict[str, str]:
    """docs/usage.md's project layout: folder (``model/``, ``experiments/``, ...) -> its paragraph."""
    text = (ROOT / "docs" / "usage.md").read_text()
    block = text[text.index("## Project layout"):]
    block = block[block.index("```") + 3:]
    block = block[:block.index("```")]
    out: dict[str, str] = {}
    key = None
    for line in block.splitlines():
        m = re.match(r"^\s{0,2}([\w.]+/)\s", line)
        if m:
            key = m.group(1)
        if key is not None:
            out[key] = out.get(key, "") + " " + line
    return out


def test_the_layout_map_names_every_module():
    """Every module of the package (by folder) and every script of experiments/ is named in
    docs/usage.md's layout map, in its folder's paragraph."""
    layout = _layout_map()
    missing = []
    for folder in sorted(p for p in (ROOT / "tunnel_marl").iterdir() if p.is_dir() and p.name != "__pycache__"
                         and p.name != "data"):
        words = set(re.findall(r"\w+", layout.get(f"{folder.name}/", "")))
        missing += [f"{folder.name}/{m.stem}" for m in folder.glob("*.py")
                    if m.stem != "__init__" and m.stem not in words]
    words = set(re.findall(r"\w+", layout.get("experiments/", "")))
    missing += [f"experiments/{m.stem}" for m in (ROOT / "experiments").glob("*.py")
                if m.stem != "__init__" and m.stem not in words]
    top = " ".join(layout.values())
    missing += [m.name for m in (ROOT / "tunnel_marl").glob("*.py") if m.name not in top]
    assert not missing, f"docs/usage.md's project layout leaves out {missing}"
    assert set(layout) >= {"tunnel_marl/", "model/", "policies/", "experiments/", "docs/", "tests/"}
