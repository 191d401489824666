"""The README is a user's guide, and every generated results page is exactly what its data formats to.

Nothing in ``docs/report``, ``docs/benchmark`` or ``docs/speed`` is typed by hand: each page is
rendered from the JSON beside it by the function the measuring command uses, and the README
only links to those pages (no figure copied from them).
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from tunnel_marl import cli
from tunnel_marl.evaluation.benchmark import markdown_report
from tunnel_marl.experiments import methods
from tunnel_marl.model.params import PARAM_NAMES
from tunnel_marl.model.spaces import OBS_FIELDS
from tunnel_marl.perf import throughput, training_throughput
from tunnel_marl.reproduce import render_markdown

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
RESULT_PAGES = ("docs/report/report.md", "docs/benchmark/benchmark.md", "docs/methods/methods.md",
                "docs/speed/speed.md", "docs/speed/training/speed.md")


def _data(page: str) -> dict:
    name = {"report.md": "report.json", "benchmark.md": "benchmark.json", "speed.md": "speed.json",
            "methods.md": "methods.json"}
    path = ROOT / page
    return json.loads((path.parent / name[path.name]).read_text(encoding="utf-8"))


@pytest.mark.parametrize("page, render", [
    ("docs/report/report.md", render_markdown),
    ("docs/benchmark/benchmark.md", markdown_report),
    ("docs/methods/methods.md", methods.render),
    ("docs/speed/speed.md",
     lambda d: cli.speed_page(d["title"], d["command"], throughput.format_table(d["records"]))),
    ("docs/speed/training/speed.md",
     lambda d: cli.speed_page(d["title"], d["command"], training_throughput.format_table(d["records"]))),
])
def test_generated_page_equals_its_data(page, render):
    assert (ROOT / page).read_text(encoding="utf-8") == render(_data(page)), \
        f"{page} is not what its data formats to: rerun the command named on the page"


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


def test_readme_tables_name_the_model():
    section = README[README.index("### Observation"):README.index("### Rewards")]
    for name, _, _ in OBS_FIELDS:
        assert f"`{name}`" in section, name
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
