"""The repository explains itself: references point into docs/, and they resolve.

A clone has no sibling directories and no issue tracker, so code and documentation must not
send a reader to the outside reference the project was built from, to its numbered sections,
or to issue numbers. Every ``docs/<page>.md`` path that code or documentation names must exist,
and every relative Markdown link must lead to an existing file (and heading, when it names one).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXCLUDED_DIRS = {"node_modules", "__pycache__"}
EXCLUDED_PATHS = {Path("api/static")}

# Built from pieces so that this file does not match its own patterns.
FORBIDDEN = {
    "a path outside the repository": re.compile(re.escape("../" + "shared")),
    "a section of the outside spec": re.compile("SPEC" + r"\s+section", re.IGNORECASE),
    "an issue number": re.compile(r"\b" + "issue" + r"\s+#?\d+", re.IGNORECASE),
}
DOCS_PATH = re.compile(r"(?<![\w/.-])docs/[\w./-]*?\.md\b")
MD_LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _files(*suffixes: str) -> Iterator[Path]:
    """Repository files with these suffixes, outside hidden, vendored and built folders."""
    for path in sorted(ROOT.rglob("*")):
        rel = path.relative_to(ROOT)
        if path.suffix not in suffixes or not path.is_file():
            continue
        if any(part.startswith(".") or part in EXCLUDED_DIRS for part in rel.parts[:-1]):
            continue
        if any(rel.is_relative_to(excluded) for excluded in EXCLUDED_PATHS):
            continue
        yield path


def _slug(heading: str) -> str:
    """GitHub's anchor for a Markdown heading."""
    text = heading.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    anchors: set[str] = set()
    in_fence = False
    for line in md.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_fence = not in_fence
        elif not in_fence and (m := re.match(r"#{1,6}\s+(.*)", line)):
            anchors.add(_slug(m.group(1)))
    return anchors


def test_the_walk_finds_code_and_docs() -> None:
    names = {p.relative_to(ROOT).as_posix() for p in _files(".py", ".md")}
    assert {"README.md", "docs/science.md", "services/planning/anytime.py"} <= names
    assert not any(n.startswith(("api/static/", ".venv/")) for n in names)


def test_no_reference_leaves_the_repository() -> None:
    found = []
    for path in _files(".py", ".md"):
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for what, pattern in FORBIDDEN.items():
                if pattern.search(line):
                    found.append(f"{path.relative_to(ROOT)}:{lineno}: {what}: {line.strip()}")
    assert not found, "point these into docs/ instead:\n" + "\n".join(found)


def test_every_docs_path_named_exists() -> None:
    missing = []
    for path in _files(".py", ".md"):
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for ref in DOCS_PATH.findall(line):
                if not (ROOT / ref).is_file():
                    missing.append(f"{path.relative_to(ROOT)}:{lineno}: {ref}")
    assert not missing, "docs/ paths that do not exist:\n" + "\n".join(missing)


@pytest.mark.parametrize("md", list(_files(".md")), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_markdown_links_resolve(md: Path) -> None:
    broken = []
    for target in MD_LINK.findall(md.read_text(encoding="utf-8")):
        if re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith("/"):
            continue  # URLs and server routes
        file_part, _, anchor = target.partition("#")
        dest = (md.parent / file_part).resolve() if file_part else md
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target}: no heading #{anchor} in {dest.name}")
    assert not broken, f"{md.relative_to(ROOT)}:\n" + "\n".join(broken)
