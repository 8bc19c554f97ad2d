"""The repository explains itself: no file points to a design document outside it, and the
documents' relative links (and their #sections) lead somewhere that exists."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINKED_DOCS = ("README.md", "CONTRIBUTING.md", "docs/architecture.md", "BENCHMARKS.md")
OUTSIDE_DESIGN = "DESIGN" + ".md"  # spelt in two parts, so this file does not mention it
_FENCE = re.compile(r"^```.*?^```", re.S | re.M)
_CODE = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_REFERENCE = re.compile(r"^\s*\[[^\]]+\]:\s*(\S+)", re.M)
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def tracked_files() -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: no tracked files to read")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60).stdout
    return [ROOT / name for name in out.decode().split("\0") if name]


def test_no_tracked_file_cites_a_design_document_outside_the_repository():
    needle = OUTSIDE_DESIGN.encode()
    citing = [str(p.relative_to(ROOT)) for p in tracked_files() if p.is_file() and needle in p.read_bytes()]
    assert not citing, (f"{', '.join(citing)} cite {OUTSIDE_DESIGN}, which is not in the repository: cite "
                        f"docs/architecture.md (its section) or say the fact itself")


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces as hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(markdown: Path) -> set[str]:
    text = _FENCE.sub("", markdown.read_text(encoding="utf-8"))
    return {slug(m.group(1)) for m in re.finditer(r"^#{1,6}\s+(.+?)\s*#*\s*$", text, re.M)}


def relative_links(doc: Path) -> list[str]:
    """The relative link targets of a Markdown file (inline and reference links, images too),
    outside code blocks and code spans."""
    text = _CODE.sub("", _FENCE.sub("", doc.read_text(encoding="utf-8")))
    targets = [m.group(1) for m in _LINK.finditer(text)] + [m.group(1) for m in _REFERENCE.finditer(text)]
    return [t for t in targets if not _SCHEME.match(t) and not t.startswith("//")]


def broken_links(doc: Path) -> list[str]:
    broken = []
    for target in relative_links(doc):
        path, _, section = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        if not dest.exists():
            broken.append(f"{target} (no such file)")
        elif section and dest.suffix == ".md" and section not in anchors(dest):
            broken.append(f"{target} (no section #{section} in {os.path.relpath(dest, ROOT)})")
    return broken


@pytest.mark.parametrize("name", LINKED_DOCS)
def test_relative_links_lead_to_files_that_exist(name):
    doc = ROOT / name
    assert doc.is_file(), f"{name} is missing"
    assert not broken_links(doc), f"{name}: {broken_links(doc)}"


def test_the_link_check_sees_a_broken_link(tmp_path):
    doc = tmp_path / "doc.md"
    (tmp_path / "there.md").write_text("# A section (`x.py`)\n", encoding="utf-8")
    doc.write_text("[ok](there.md#a-section-xpy) [gone](missing.png) ![img](there.md#nowhere)\n"
                   "[web](https://example.org/x) `[code](nope.md)`\n\n```\n[fenced](nope.md)\n```\n",
                   encoding="utf-8")
    assert [b.split(" ")[0] for b in broken_links(doc)] == ["missing.png", "there.md#nowhere"]


def test_architecture_is_linked_from_readme_and_contributing():
    for name, link in (("README.md", "docs/architecture.md"), ("CONTRIBUTING.md", "docs/architecture.md")):
        assert link in relative_links(ROOT / name), f"{name} does not link {link}"
