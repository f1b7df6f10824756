"""The README's and docs/' links between pages land: each linked page exists, each #anchor is one of its headings."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)#\s]*\.md)?(?:#([^)\s]+))?\)")


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped (hyphens and underscores kept), spaces
    to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_github_slug_matches_a_hand_made_anchor():
    assert github_slug(" The presets (2026-12-21, AVX-512 + BF16, 2 cores)") == \
        "the-presets-2026-12-21-avx-512--bf16-2-cores"


def test_every_link_between_pages_lands():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    broken = []
    for page in pages:
        for match in LINK.finditer(page.read_text(encoding="utf-8")):
            name, anchor = match.groups()
            if name is None and anchor is None:
                continue
            target = (page.parent / name).resolve() if name else page
            if not target.is_file():
                broken.append(f"{page.name}: {match.group(0)} (no such page)")
                continue
            if anchor is None:
                continue
            headings = {github_slug(line.lstrip("#")) for line in target.read_text(encoding="utf-8").splitlines()
                        if line.startswith("#")}
            if anchor not in headings:
                broken.append(f"{page.name}: {match.group(0)} (no such heading in {target.name})")
    assert broken == []
