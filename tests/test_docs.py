"""The docs point at what exists: module paths import, file links resolve, and facts are stated
where they are used rather than cited from a specification outside the repository."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
DOTTED = re.compile(r"`(rinions(?:\.[A-Za-z_][A-Za-z0-9_]*)+)")
LINK = re.compile(r"\]\(([^)#:]+)(?:#[^)]*)?\)")


def resolves(dotted: str) -> bool:
    """A module, or an attribute of one (``rinions.shm.SegmentSet.publish``), at its path in
    today's layout (not an old path kept as an alias)."""
    from rinions import _moved

    parts = dotted.split(".")
    if parts[1] in _moved.MOVED:
        return False
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for name in parts[cut:]:
            if not hasattr(obj, name):
                return False
            obj = getattr(obj, name)
        return True
    return False


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_module_path_in_the_docs_imports(doc: Path) -> None:
    missing = sorted({d for d in DOTTED.findall(doc.read_text()) if not resolves(d)})
    assert not missing, f"{doc.name} names {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_relative_link_resolves(doc: Path) -> None:
    missing = [link for link in LINK.findall(doc.read_text()) if not (doc.parent / link).exists()]
    assert not missing, f"{doc.name} links to {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_no_citations_of_the_outside_specification(doc: Path) -> None:
    text = doc.read_text()
    assert "RINIONS_SPEC.md" not in text
    assert not re.search(r"\bspec(?:ification)? (?:section )?\d", text), doc.name
