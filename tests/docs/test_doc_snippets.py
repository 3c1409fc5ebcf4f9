"""Code shown in docs/*.md is the code that runs: a fenced block right after
``<!-- from: PATH -->`` (PATH relative to docs/) must appear verbatim in that
file, so editing an example without its page (or the page alone) fails here."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[2] / "docs"
SNIPPET = re.compile(r"<!-- from: (?P<path>\S+) -->\n```[a-z]*\n(?P<code>.*?)\n```", re.S)


def snippets() -> list[tuple[str, str, str]]:
    out = []
    for page in sorted(DOCS.glob("*.md")):
        for m in SNIPPET.finditer(page.read_text()):
            out.append((page.name, m.group("path"), m.group("code")))
    return out


def test_the_pages_quote_their_examples() -> None:
    pages = {page for page, _, _ in snippets()}
    assert {"howto-command.md", "tutorial.md"} <= pages


@pytest.mark.parametrize(("page", "path", "code"), snippets(),
                         ids=[f"{p}:{f}:{i}" for i, (p, f, _) in enumerate(snippets())])
def test_snippet_is_verbatim_in_its_file(page: str, path: str, code: str) -> None:
    source = (DOCS / path).read_text()
    assert code in source, f"{page} quotes {path}, but the file no longer has:\n{code}"
