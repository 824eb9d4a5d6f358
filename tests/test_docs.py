"""The repository's markdown: every relative link resolves, nothing points outside the
repository, and the README stays a front page (no JAX; fast tier)."""

import pathlib
import re
import subprocess

import pytest

ROOT = pathlib.Path(__file__).parents[1]
# [text](target) and ![alt](target); the target ends at whitespace or ")"
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
EXTERNAL = ("http://", "https://", "mailto:")
README_LIMIT_BYTES = 8 * 1024


def tracked_markdown():
    """Every tracked .md file (git ls-files keeps ignored scratch folders out)."""
    out = subprocess.run(["git", "ls-files", "*.md"], cwd=ROOT, capture_output=True, text=True, check=True)
    return [ROOT / line for line in out.stdout.splitlines()]


def broken_links(path):
    """The relative links of one file whose target (without its #anchor) does not exist."""
    broken = []
    text = path.read_text()
    # links inside code spans and fences are examples, not links
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)
    for target in LINK.findall(text):
        if target.startswith(EXTERNAL) or target.startswith("#"):
            continue
        file_part = target.split("#", 1)[0]
        if not (path.parent / file_part).exists():
            broken.append(target)
    return broken


def test_the_repository_has_markdown_to_check():
    names = {p.relative_to(ROOT).as_posix() for p in tracked_markdown()}
    assert {"README.md", "docs/results.md", "experiments/README.md", "benchmarks/README.md"} <= names


@pytest.mark.parametrize("path", tracked_markdown(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(path):
    assert broken_links(path) == [], f"{path.relative_to(ROOT)} links to files that do not exist"


def test_the_link_check_finds_a_broken_link(tmp_path):
    page = tmp_path / "page.md"
    (tmp_path / "there.md").write_text("x")
    page.write_text("[ok](there.md#a) [gone](missing.md) `[code](not_a_link.md)` [web](https://x.org)")
    assert broken_links(page) == ["missing.md"]


@pytest.mark.parametrize("path", tracked_markdown(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_text_points_outside_the_repository(path):
    text = path.read_text()
    for outside in ("../shared", "](../../shared", "$OUT/"):
        assert outside not in text, f"{path.relative_to(ROOT)} mentions {outside!r}, which users do not have"


def test_the_readme_is_a_front_page():
    size = (ROOT / "README.md").stat().st_size
    assert size <= README_LIMIT_BYTES, f"README.md is {size} bytes; the front page keeps to {README_LIMIT_BYTES}"
