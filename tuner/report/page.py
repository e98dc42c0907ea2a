"""The page model: blocks rendered as Markdown (``tables.md``) and HTML (``index.html``).

The HTML page has inline CSS and references the PNG files beside it by
relative path, so the folder can be copied as is. :class:`Report` records what
a report wrote.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from objectives.evaluate import Evaluation
from objectives.linear_analysis import Margins
from tuner.errors import InputError

__all__ = ["INDEX", "TABLES", "Block", "Code", "FigureRef", "Heading", "Paragraph", "Report",
           "Table", "markdown", "prepare_out_dir", "render_html", "write_pages"]


@dataclass(frozen=True)
class Heading:
    text: str
    level: int = 2


@dataclass(frozen=True)
class Paragraph:
    text: str
    html_only: bool = False


@dataclass(frozen=True)
class Table:
    header: Sequence[str]
    rows: Sequence[Sequence[str]]
    caption: str = ""
    #: Per column: "l" or "r" (default: first column left, the others right).
    align: str = ""

    def alignment(self) -> str:
        return self.align or "l" + "r" * (len(self.header) - 1)


@dataclass(frozen=True)
class Code:
    text: str


@dataclass(frozen=True)
class FigureRef:
    file: str
    caption: str
    #: Shown only in HTML (Markdown keeps the tables and notes).
    html_only: bool = field(default=True)


Block = Heading | Paragraph | Table | Code | FigureRef


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown(title: str, blocks: Sequence[Block]) -> str:
    """Headings, notes, tables and code as GitHub Markdown (HTML-only blocks, such as the
    figures, left out)."""
    lines = [f"# {title}", ""]
    shown = [b for b in blocks if not getattr(b, "html_only", False)]
    for i, block in enumerate(shown):
        if isinstance(block, Heading):
            following = next((b for b in shown[i + 1:] if isinstance(b, Heading)
                              and b.level <= block.level), None)
            end = shown.index(following) if following is not None else len(shown)
            if end > i + 1:  # a heading over figures only is left out
                lines += ["#" * block.level + " " + block.text, ""]
        elif isinstance(block, Paragraph):
            lines += [block.text, ""]
        elif isinstance(block, Table):
            if block.caption:
                lines += [f"**{block.caption}**", ""]
            lines.append("| " + " | ".join(_md_cell(h) for h in block.header) + " |")
            lines.append("|" + "|".join(":---" if a == "l" else "---:"
                                        for a in block.alignment()) + "|")
            lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block.rows]
            lines.append("")
        elif isinstance(block, Code):
            lines += ["```", block.text.rstrip("\n"), "```", ""]
        elif isinstance(block, FigureRef):
            lines += [f"![{block.caption}]({block.file})", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 0 auto;
       max-width: 1200px; padding: 1em 2em 3em; color: #1c1c1c; line-height: 1.45; }
h1 { font-size: 1.6em; border-bottom: 2px solid #345; padding-bottom: .2em; }
h2 { font-size: 1.3em; margin-top: 1.8em; border-bottom: 1px solid #bbb; }
h3 { font-size: 1.1em; margin-top: 1.4em; }
table { border-collapse: collapse; margin: .6em 0 1.2em; font-size: .92em; }
caption { text-align: left; font-weight: bold; padding-bottom: .3em; }
th, td { border: 1px solid #c8ccd2; padding: .25em .6em; }
th { background: #eef2f7; }
td.r { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1.2em 0 2em; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: .92em; color: #333; margin-top: .3em; }
pre { background: #f5f6f8; padding: .7em; overflow-x: auto; font-size: .85em; }
nav a { margin-right: 1em; }
.note { color: #444; }
"""


def _html_text(text: str) -> str:
    """Escape, then keep `code` spans readable."""
    escaped = html.escape(text)
    parts = escaped.split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


def render_html(title: str, blocks: Sequence[Block]) -> str:
    """One self-contained page: inline CSS, figures by relative path, a table of contents."""
    body, toc = [], []
    headings = 0
    for block in blocks:
        if isinstance(block, Heading):
            headings += 1
            anchor = f"s{headings}"
            if block.level == 2:
                toc.append(f'<a href="#{anchor}">{html.escape(block.text)}</a>')
            body.append(f'<h{block.level} id="{anchor}">{html.escape(block.text)}</h{block.level}>')
        elif isinstance(block, Paragraph):
            body.append(f'<p class="note">{_html_text(block.text)}</p>')
        elif isinstance(block, Table):
            cells = ["<table>"]
            if block.caption:
                cells.append(f"<caption>{html.escape(block.caption)}</caption>")
            cells.append("<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in block.header)
                         + "</tr>")
            align = block.alignment()
            for row in block.rows:
                cells.append("<tr>" + "".join(
                    f'<td class="{align[i] if i < len(align) else "r"}">{html.escape(str(c))}</td>'
                    for i, c in enumerate(row)) + "</tr>")
            cells.append("</table>")
            body.append("\n".join(cells))
        elif isinstance(block, Code):
            body.append(f"<pre>{html.escape(block.text)}</pre>")
        elif isinstance(block, FigureRef):
            body.append(f'<figure><a href="{html.escape(block.file)}"><img src="{html.escape(block.file)}" '
                        f'alt="{html.escape(block.caption)}"></a>'
                        f"<figcaption>{_html_text(block.caption)}</figcaption></figure>")
    nav = f"<nav>{' '.join(toc)}</nav>" if toc else ""
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
            f"<h1>{html.escape(title)}</h1>\n{nav}\n" + "\n".join(body) + "\n</body>\n</html>\n")


#: The HTML page and the Markdown tables a report writes in its folder.
INDEX = "index.html"
TABLES = "tables.md"


@dataclass
class Report:
    """What a report wrote, and the numbers it shows."""

    out_dir: Path
    files: list[Path] = field(default_factory=list)        # figures, then tables.md, index.html
    evaluation: Evaluation | None = None
    margins: dict[tuple[str, str], Margins] = field(default_factory=dict)  # (role, slope)
    notes: list[str] = field(default_factory=list)
    #: One line per design for the terminal (``compare``: its V's and feasibility).
    summary: list[str] = field(default_factory=list)

    @property
    def figures(self) -> list[Path]:
        return [p for p in self.files if p.suffix == ".png"]

    @property
    def index(self) -> Path:
        return self.out_dir / INDEX


def prepare_out_dir(out_dir: Path) -> Path:
    """Create ``out_dir`` and check that it can be written: an :class:`InputError`
    before any work, not a traceback after it."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".report-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot write the report there "
                         f"({exc.strerror or exc})") from None
    return out_dir


def write_pages(report: Report, title: str, blocks: list[Block]) -> None:
    """Write ``tables.md`` and ``index.html`` of ``blocks``; add them to ``report.files``."""
    tables = report.out_dir / TABLES
    tables.write_text(markdown(title, blocks))
    index = report.out_dir / INDEX
    index.write_text(render_html(title, blocks))
    report.files += [tables, index]
