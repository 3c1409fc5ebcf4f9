"""Relative links in the pages of docs/ written for users resolve to files
that exist (anchors are not checked)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[2] / "docs"
PAGES = ["README.md", "tutorial.md", "howto-command.md", "howto-hardware.md",
         "howto-driver.md", "robot-file.md"]
LINK = re.compile(r"\]\((?P<target>[^)\s]+)\)")


@pytest.mark.parametrize("page", PAGES)
def test_relative_links_resolve(page: str) -> None:
    text = (DOCS / page).read_text()
    broken = []
    for m in LINK.finditer(text):
        target = m.group("target").split("#", 1)[0]
        if not target or "://" in target:
            continue
        if not (DOCS / target).exists():
            broken.append(target)
    assert not broken, f"{page} links to missing files: {broken}"
