"""The documentation holds together: every relative Markdown link of README.md,
CONTRIBUTING.md and docs/**/*.md names an existing file or folder (and, with an
anchor into a Markdown file, one of its headings), and the
README stays a newcomer's page (at most 300 lines, the study-file format within
its first 100)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCED = re.compile(r"^[ \t]*(```|~~~).*?^[ \t]*\1[^\n]*$", re.M | re.S)
CODE_SPAN = re.compile(r"`[^`\n]*`")


def documents() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "CONTRIBUTING.md"]
    return files + sorted((ROOT / "docs").rglob("*.md"))


def links(path: Path) -> list[tuple[int, str]]:
    """(line number, target) of every Markdown link outside code (fenced blocks,
    code spans); a link's text may run over lines."""
    text = path.read_text(encoding="utf-8")
    # Blank code out with spaces of the same length, so offsets keep their lines.
    for pattern in (FENCED, CODE_SPAN):
        text = pattern.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), text)
    return [(text.count("\n", 0, m.start()) + 1, m.group(1)) for m in LINK.finditer(text)]


def anchors(path: Path) -> set[str]:
    """The anchors of a Markdown file's headings, as GitHub makes them."""
    text = FENCED.sub("", path.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    for heading in re.findall(r"^#{1,6}[ \t]+(.+?)[ \t#]*$", text, re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        seen[slug] = seen.get(slug, -1) + 1
        if seen[slug]:
            seen[f"{slug}-{seen[slug]}"] = 0
    return set(seen)


def is_relative(target: str) -> bool:
    return not re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) and not target.startswith("#")


@pytest.mark.parametrize("path", documents(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(path: Path) -> None:
    assert path.exists(), f"{path.relative_to(ROOT)} is missing"
    broken = []
    for number, target in links(path):
        if not is_relative(target):
            continue
        resolved = (path.parent / target.split("#", 1)[0]).resolve()
        if not resolved.exists():
            broken.append(f"{path.relative_to(ROOT)}:{number}: {target}")
        elif "#" in target and resolved.suffix == ".md" \
                and target.split("#", 1)[1] not in anchors(resolved):
            broken.append(f"{path.relative_to(ROOT)}:{number}: {target} (no such heading)")
    assert not broken, "links to missing files or headings:\n" + "\n".join(broken)


def test_documents_have_links() -> None:
    """The parser finds the README's links (a parser that finds none checks nothing)."""
    assert len(links(ROOT / "README.md")) >= 10


def test_readme_is_short_and_shows_the_study_format_early() -> None:
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines (at most 300)"
    headings = [i for i, line in enumerate(lines[:100], 1)
                if re.match(r"^#{1,4}\s+study[- ]files?\b", line, re.I)]
    assert headings, "README.md has no 'Study files' heading in its first 100 lines"


def test_study_file_keys_documented() -> None:
    """docs/study-files.md's table of keys names exactly the keys of the study-file
    model (tuner.study.Study)."""
    from tuner.study import Study

    text = (ROOT / "docs" / "study-files.md").read_text(encoding="utf-8")
    table = text.split("## Every key", 1)[1].split("\n## ", 1)[0]
    documented = set(re.findall(r"^\| `([a-z_0-9]+)` \|", table, re.M))
    assert documented == set(Study.model_fields), (
        f"undocumented: {sorted(set(Study.model_fields) - documented)}; "
        f"not keys: {sorted(documented - set(Study.model_fields))}")
