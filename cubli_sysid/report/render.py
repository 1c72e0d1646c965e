"""Rendering a report as self-contained HTML or PDF."""

from __future__ import annotations

import base64
import html
import io
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cubli_sysid import __version__
from cubli_sysid.errors import CubliError
from cubli_sysid.report.content import Plot, ReportContent, Section, Table

# --------------------------------------------------------------------------- rendering

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;
max-width:60rem;margin:1.5rem auto;padding:0 1rem;color:#1a1a1a;line-height:1.4}
h1{font-size:1.6rem}h2{font-size:1.25rem;border-bottom:1px solid #ccc;margin-top:2rem}
table{border-collapse:collapse;margin:0.8rem 0;font-size:0.88rem}
caption{text-align:left;font-weight:600;padding:0.2rem 0}
th,td{border:1px solid #ccc;padding:0.2rem 0.5rem;text-align:left;vertical-align:top}
th{background:#f2f2f2}td{font-variant-numeric:tabular-nums;word-break:break-word}
figure{margin:1rem 0}figure img{max-width:100%;height:auto}
figcaption{font-size:0.85rem;color:#444}
.warnings{background:#fff4e5;border:1px solid #f0b37e;padding:0.5rem 1rem}
nav ul{columns:2}
""".strip()


def _figure_png(plot: Plot, dpi: int = 100) -> bytes:
    from cubli_sysid.plots import PLOTTERS

    fig = PLOTTERS[plot.kind](**plot.data)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return buf.getvalue()


def _html_table(t: Table) -> str:
    e = html.escape
    head = "".join(f"<th>{e(h)}</th>" for h in t.header)
    body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in row) + "</tr>"
                   for row in t.rows)
    return (f'<table id="{e(t.key)}"><caption>{e(t.title)}</caption>'
            f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")


def render_html(content: ReportContent, dpi: int = 100) -> str:
    """The report as one self-contained HTML document (figures as base64 PNG).

    The page references nothing outside itself (no scripts, fonts, style sheets or
    images by URL), so it opens offline and can be mailed as one file.
    """
    e = html.escape
    parts = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{e(content.title)}</title>", f"<style>{_CSS}</style>", "</head>",
             "<body>", f"<h1>{e(content.title)}</h1>"]
    if content.warnings:
        parts.append('<div class="warnings"><strong>Warnings</strong><ul>'
                     + "".join(f"<li>{e(w)}</li>" for w in content.warnings) + "</ul></div>")
    parts.append("<nav><ul>" + "".join(f'<li><a href="#{e(s.key)}">{e(s.title)}</a></li>'
                                       for s in content.sections) + "</ul></nav>")
    for s in content.sections:
        parts.append(f'<section id="{e(s.key)}"><h2>{e(s.title)}</h2>')
        parts += [f"<p>{e(p)}</p>" for p in s.paragraphs]
        parts += [_html_table(t) for t in s.tables]
        for p in s.plots:
            b64 = base64.b64encode(_figure_png(p, dpi)).decode("ascii")
            parts.append(f'<figure id="{e(p.key)}"><img alt="{e(p.title)}" '
                         f'src="data:image/png;base64,{b64}">'
                         f"<figcaption>{e(p.caption)}</figcaption></figure>")
        parts.append("</section>")
    parts += [f"<footer><p>cubli-sysid {e(__version__)}</p></footer>", "</body>", "</html>"]
    return "\n".join(parts) + "\n"


# ---- PDF

_PAGE = (8.27, 11.69)  # A4 [in]


_MARGIN = 0.6  # [in]


_LEADING = 1.28  # line height / font size


@dataclass(frozen=True)
class _Line:
    text: str
    size: float
    mono: bool = False
    bold: bool = False
    gap: float = 0.0  # extra space before [in]


def _table_lines(t: Table, width_chars: int = 104, cell_limit: int = 64) -> list[_Line]:
    cells = [list(t.header)] + [list(r) for r in t.rows]
    cells = [[c if len(c) <= cell_limit else c[: cell_limit - 1] + "…" for c in row]
             for row in cells]
    ncol = max(len(r) for r in cells)
    widths = [max(len(r[j]) if j < len(r) else 0 for r in cells) for j in range(ncol)]
    total = sum(widths) + 2 * (ncol - 1)
    size = 7.5 if total <= width_chars else max(4.5, 7.5 * width_chars / total)
    out = [_Line(t.title, 9.5, bold=True, gap=0.12)]
    for k, row in enumerate(cells):
        txt = "  ".join(c.ljust(widths[j]) for j, c in enumerate(row)).rstrip()
        out.append(_Line(txt, size, mono=True, bold=(k == 0)))
    return out


def _section_lines(s: Section) -> list[_Line]:
    if not s.paragraphs and not s.tables:
        return []  # a plot-only section: the plot page carries its own title
    out = [_Line(s.title, 13, bold=True, gap=0.2)]
    for p in s.paragraphs:
        for i, w in enumerate(textwrap.wrap(p, 105)):
            out.append(_Line(w, 9, gap=0.08 if i == 0 else 0.0))
    for t in s.tables:
        out += _table_lines(t)
    return out


def pdf_layout(content: ReportContent) -> list[tuple[str, object]]:
    """Pages of the PDF: ``("text", [lines])`` or ``("plot", Plot)``, in order.

    Text of consecutive sections flows onto shared pages; each plot gets a page of its
    own, after the text of its section.
    """
    pages: list[tuple[str, object]] = []
    usable = _PAGE[1] - 2 * _MARGIN
    cur: list[_Line] = []
    used = 0.0

    def flush() -> None:
        nonlocal cur, used
        if cur:
            pages.append(("text", cur))
        cur, used = [], 0.0

    head: list[_Line] = [_Line(content.title, 16, bold=True)]
    if content.warnings:
        head.append(_Line("Warnings", 11, bold=True, gap=0.15))
        for w in content.warnings:
            head += [_Line(x, 9) for x in textwrap.wrap("- " + w, 105)]
    pending = head
    for s in content.sections:
        pending = pending + _section_lines(s)
        for ln in pending:
            h = ln.gap + ln.size * _LEADING / 72
            if used + h > usable and cur:
                flush()
            cur.append(ln)
            used += h
        pending = []
        if s.plots:
            flush()
            pages += [("plot", p) for p in s.plots]
    flush()
    return pages


def _text_page(lines: Sequence[_Line]):
    from matplotlib.figure import Figure

    fig = Figure(figsize=_PAGE)
    y = _PAGE[1] - _MARGIN
    for ln in lines:
        y -= ln.gap + ln.size * _LEADING / 72
        fig.text(_MARGIN / _PAGE[0], y / _PAGE[1], ln.text, fontsize=ln.size,
                 family="monospace" if ln.mono else "sans-serif",
                 weight="bold" if ln.bold else "normal", va="baseline")
    return fig


def render_pdf(content: ReportContent, path: str | Path) -> int:
    """Write the report as a PDF (matplotlib ``PdfPages``); returns the number of pages."""
    from matplotlib.backends.backend_pdf import PdfPages

    from cubli_sysid.plots import PLOTTERS

    layout = pdf_layout(content)
    meta = {"Title": content.title, "Creator": f"cubli-sysid {__version__}",
            "CreationDate": None, "ModDate": None}
    with PdfPages(path, metadata=meta) as pdf:
        for kind, item in layout:
            if kind == "text":
                fig = _text_page(item)
            else:
                fig = PLOTTERS[item.kind](**item.data)
                fig.set_size_inches(_PAGE)
                fig.text(0.5, 0.004, "\n".join(textwrap.wrap(item.caption, 120)),
                         ha="center", va="bottom", fontsize=7)
            pdf.savefig(fig)
    return len(layout)


def report_format(path: str | Path, fmt: str | None = None) -> str:
    """``"html"`` or ``"pdf"``, from ``fmt`` or the output's suffix."""
    suffix = Path(path).suffix.lower()
    if fmt is not None:
        f = fmt.lower()
        if f not in ("html", "pdf"):
            raise CubliError(f"--format: {fmt!r} is not one of html, pdf")
        named = {".html": "html", ".htm": "html", ".pdf": "pdf"}.get(suffix)
        if named is not None and named != f:
            raise CubliError(f"--format {f} contradicts the output's suffix: {path}")
        return f
    if suffix in (".html", ".htm"):
        return "html"
    if suffix == ".pdf":
        return "pdf"
    raise CubliError(f"output {path}: unknown report format {suffix or '(no suffix)'!r}; "
                     "use .html or .pdf")
