"""The documentation: the site builds with ``mkdocs build --strict`` (a broken link, anchor, image or included
file fails it), README.md's links point at what exists, the figures in docs/ are those their commands write,
and the cell YAML the pages show is valid configuration."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.conftest import ROOT

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")  # [text](target) and ![alt](target)
HEADING = re.compile(r"^#{1,6} +(.+?) *$", re.MULTILINE)
FENCE = re.compile(r"^```.*?^```", re.MULTILINE | re.DOTALL)
YAML_BLOCK = re.compile(r"^```yaml\n(.*?)^```", re.MULTILINE | re.DOTALL)
CELL_YAML_PAGES = ("docs/connecting-mocap.md", "docs/ros2.md")  # pages whose yaml blocks are cell YAML


@pytest.mark.e2e
def test_the_site_builds_strict_with_its_included_files(tmp_path):
    site = tmp_path / "site"
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)], cwd=ROOT,
                          capture_output=True, text=True, env=dict(os.environ, NO_MKDOCS_2_WARNING="1"), timeout=120,
                          check=False)
    assert done.returncode == 0, done.stderr[-4000:] + done.stdout[-2000:]
    # the snippets are the repository's files, included when the site is built
    mocap = (site / "connecting-mocap" / "index.html").read_text()
    assert "synthetic_motion" in mocap and "capture time (the mocap system" in mocap
    assert "on_prediction" in (site / "subscribing" / "index.html").read_text()
    assert "centre_share" in (site / "reference" / "messages" / "index.html").read_text()


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation but '-' and '_' dropped, spaces as '-'."""
    text = re.sub(r"[`*]", "", heading).strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    return {github_anchor(h) for h in HEADING.findall(FENCE.sub("", path.read_text()))}


def test_github_anchor_is_githubs():
    assert github_anchor("Subscribing to predictions (Python, ROS 2)") == "subscribing-to-predictions-python-ros-2"
    assert github_anchor("The `test` extra: mkdocs") == "the-test-extra-mkdocs"


def test_readme_links_point_at_files_and_headings_that_exist():
    readme = ROOT / "README.md"
    targets = LINK.findall(FENCE.sub("", readme.read_text()))
    assert len(targets) >= 10  # the README links its pages
    broken = []
    for target in targets:
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        file = (ROOT / path).resolve() if path else readme
        if not file.exists():
            broken.append(f"{target}: no {path}")
        elif anchor and (file.suffix != ".md" or anchor not in anchors(file)):
            broken.append(f"{target}: no heading #{anchor} in {path or 'README.md'}")
    assert not broken, broken


def test_the_figures_in_docs_are_those_their_commands_write():
    figures = ROOT / "bench" / "figures"
    copies = [p for p in (ROOT / "docs").rglob("*.png") if (figures / p.name).exists()]
    assert copies, "docs/ has none of bench/figures"
    stale = [p.relative_to(ROOT).as_posix() for p in copies if p.read_bytes() != (figures / p.name).read_bytes()]
    assert not stale, f"{stale}: copy them again from bench/figures/"


@pytest.mark.parametrize("page", CELL_YAML_PAGES)
def test_the_cell_yaml_a_page_shows_is_valid(page):
    from edge.config import CellConfig
    from edge.typedconfig import from_dict

    blocks = YAML_BLOCK.findall((ROOT / page).read_text())
    assert blocks, page
    for block in blocks:
        from_dict(CellConfig, yaml.safe_load(block), page)  # raises ConfigError naming the key
