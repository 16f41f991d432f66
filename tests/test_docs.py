"""The README stays a newcomer's page, and every document it points to exists."""

from __future__ import annotations

import re
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
README = REPO_ROOT / "README.md"
DOCS = sorted((REPO_ROOT / "docs").glob("*.md"))
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def test_readme_is_short() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines; move detail to docs/"


def test_every_relative_link_resolves() -> None:
    for page in [README, *DOCS]:
        for target in LINK.findall(page.read_text(encoding="utf-8")):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.name} links to missing {target}"


def test_readme_lists_every_document() -> None:
    text = README.read_text(encoding="utf-8")
    missing = [doc.name for doc in DOCS if f"docs/{doc.name}" not in text]
    assert not missing, f"README.md does not point to {missing}"


def test_docs_stand_alone() -> None:
    for page in [README, *DOCS]:
        text = page.read_text(encoding="utf-8")
        assert "../shared" not in text, f"{page.name} sends readers outside the repo"
