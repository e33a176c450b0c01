"""The project stands alone: its design and data contract are in docs/, and what the code and the
docs point at exists.

- No file of the project cites documentation outside the repository: the design notes and the style
  guide the project started from (`DESIGN.md`, `STYLE.md`) or any path under `../shared/`. One such
  path is allowed: `../shared/data/real`, where the tests find real third-party data
  (docs/data_contract.md §5; the tests skip without it). The paper is cited by its title and its
  section, equation and table numbers (docs/design.md), never by a path, which would dangle in any
  other checkout. Reports under docs/results/ are records of past runs and are left as written.
- Every relative link in README.md and docs/*.md points at a file or folder that exists.
- Every citation `docs/<file>.md §N` names a file that exists and a section it has.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve().relative_to(ROOT)
RESULTS = Path("docs/results")
OUTSIDE_DOCS = re.compile(r"\b(?:DESIGN|STYLE)\.md\b|\.\./shared/[^\s`'\")\]>,;]*")
ALLOWED_OUTSIDE = ("../shared/data/real",)
CITATION = re.compile(r"\bdocs/([\w/.-]+?\.md)(?: §(\d+(?:\.\d+)*))?")
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
CODE = re.compile(r"```.*?```|`[^`\n]*`", re.DOTALL)


def _project_files() -> list[Path]:
    """The files git tracks or would add (not ignored), relative to the root, that exist."""
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: which files belong to the project is unknown")
    listing = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout
    return [Path(name) for name in listing.split("\0") if name and (ROOT / name).is_file()]


def _text(path: Path) -> str | None:
    """The file's text, or None for binary files."""
    data = (ROOT / path).read_bytes()
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _cited_sources() -> list[tuple[Path, int, str]]:
    """(file, line number, line) of every text line of the project outside docs/results/ and this file."""
    lines = []
    for path in _project_files():
        if path == THIS or path.is_relative_to(RESULTS):
            continue
        text = _text(path)
        if text is not None:
            lines += [(path, number, line) for number, line in enumerate(text.splitlines(), 1)]
    return lines


def test_nothing_cites_documentation_outside_the_repository():
    found = [
        f"{path}:{number}: {match.group()}"
        for path, number, line in _cited_sources()
        for match in OUTSIDE_DOCS.finditer(line)
        if not match.group().startswith(ALLOWED_OUTSIDE)
    ]
    where = "docs/design.md, docs/data_contract.md or docs/conventions.md"
    assert not found, f"cite {where} instead:\n" + "\n".join(found)


def test_citations_of_docs_name_existing_files_and_sections():
    citations = [(path, number, match) for path, number, line in _cited_sources() for match in CITATION.finditer(line)]
    assert len(citations) > 20  # the code cites docs/ throughout: none found means the pattern broke
    broken = []
    for path, number, match in citations:
        doc, section = ROOT / "docs" / match.group(1), match.group(2)
        if not doc.is_file():
            broken.append(f"{path}:{number}: {match.group()} (no such file)")
        elif section and not re.search(rf"^#{{2,6}} {re.escape(section)}[.\s]", doc.read_text(), re.MULTILINE):
            broken.append(f"{path}:{number}: {match.group()} (no section {section} in {doc.name})")
    assert not broken, "\n".join(broken)


@pytest.mark.parametrize(
    "page", ["README.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md"))]
)
def test_relative_links_point_at_existing_files(page):
    text = CODE.sub("", (ROOT / page).read_text())  # links inside code are examples, not links
    targets = [m.group(1) for m in LINK.finditer(text)]
    relative = [t for t in targets if not re.match(r"[a-zA-Z][\w+.-]*:|#", t)]
    missing = [t for t in relative if not ((ROOT / page).parent / t.split("#")[0]).exists()]
    assert not missing, f"{page} links to missing files: {missing}"
