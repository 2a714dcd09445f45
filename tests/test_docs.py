"""The Markdown docs link only to files that exist in the checkout (CI runs on a clean clone)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [
    ROOT / "README.md",
    ROOT / "c2f_jax" / "pretrained" / "small" / "TRAINING.md",
    ROOT / "docs" / "results" / "HISTORY.md",
    ROOT / "docs" / "DESIGN.md",
]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def local_links(text: str) -> list[str]:
    """Relative link targets of Markdown ``[text](target)`` / ``![alt](target)``."""
    return [t for t in LINK.findall(text) if "://" not in t and not t.startswith("mailto:")]


def test_local_links_finds_images_and_files_not_urls():
    text = "![a](docs/x.png) [b](c2f_jax/y.md#part) [c](https://example.org/z.png) [d](#anchor)"
    assert local_links(text) == ["docs/x.png", "c2f_jax/y.md"]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_linked_files_exist(doc):
    missing = [t for t in local_links(doc.read_text()) if not (doc.parent / t).exists()]
    assert not missing, f"{doc.relative_to(ROOT)} links to missing files: {missing}"
