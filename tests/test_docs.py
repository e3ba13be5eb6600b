"""The README stays the short entry point: at most 8 KB, and every relative link in it reaches a file."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
README_LIMIT_BYTES = 8 * 1024
# [text](target) and ![alt](target); the target ends at whitespace or the closing parenthesis.
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)[^)]*\)")


def relative_targets(markdown: str) -> list[str]:
    """Link targets that point into the repository (no scheme, no pure anchor), without their #fragment."""
    targets = []
    for target in LINK.findall(markdown):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue
        targets.append(target.split("#", 1)[0])
    return targets


def test_readme_is_at_most_8_kb() -> None:
    size = len(README.read_bytes())
    assert size <= README_LIMIT_BYTES, f"README.md is {size} bytes; move detail into docs/ (limit {README_LIMIT_BYTES})"


def test_readme_relative_links_resolve() -> None:
    targets = relative_targets(README.read_text(encoding="utf-8"))
    assert targets, "the README links into docs/"
    missing = [t for t in targets if not (README.parent / t).is_file()]
    assert not missing, f"README.md links to files that do not exist: {missing}"


def test_link_parser_skips_urls_and_anchors() -> None:
    text = "[a](docs/x.md#part) ![b](docs/images/y.png) [c](https://example.org/z.md) [d](#local) [e](mailto:a@b)"
    assert relative_targets(text) == ["docs/x.md", "docs/images/y.png"]
