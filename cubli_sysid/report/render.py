"""Rendering a report as self-contained HTML or PDF."""

from __future__ import annotations

import base64
import html
import io
import textwrap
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
    from cubli_sysid.io.versions import versions_line

    parts += [f"<footer><p>{e(versions_line())}</p></footer>", "</body>", "</html>"]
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


def _section_groups(s: Section) -> list[tuple[_Line, ...]]:
    """The lines of a section in groups a page break may not split: each paragraph whole;
    a table's title, header and first row together, then row by row; the section title
    with what follows it."""
    if not s.paragraphs and not s.tables:
        return []  # a plot-only section: the plot carries its own title
    groups: list[tuple[_Line, ...]] = []
    for p in s.paragraphs:
        groups.append(tuple(_Line(w, 9, gap=0.08 if i == 0 else 0.0)
                            for i, w in enumerate(textwrap.wrap(p, 105))))
    for t in s.tables:
        lines = _table_lines(t)
        groups.append(tuple(lines[:3]))
        groups += [(ln,) for ln in lines[3:]]
    title = (_Line(s.title, 13, bold=True, gap=0.2),)
    return [title + groups[0]] + groups[1:] if groups else [title]


def _section_lines(s: Section) -> list[_Line]:
    """Every line of a section, in order."""
    return [ln for g in _section_groups(s) for ln in g]


#: Smallest height a figure may be shrunk to, to share a page with text, as a fraction of
#: its natural height: a text page is followed by a figure page only when less than this
#: is left, so every page but the last is at least ``1 - _MIN_PLOT`` full.
_MIN_PLOT = 0.6


_CAPTION = 7.0  # caption font size [pt]


def _height(ln: _Line) -> float:
    """Height a line takes on the page [in]."""
    return ln.gap + ln.size * _LEADING / 72


def _caption_lines(plot: Plot) -> tuple[_Line, ...]:
    return tuple(_Line(x, _CAPTION) for x in textwrap.wrap(plot.caption, 130))


def _natural_size(plot: Plot) -> tuple[float, float]:
    """The figure size [in] the plot function draws by default (or its ``figsize``)."""
    import inspect

    from cubli_sysid.plots import PLOTTERS

    if "figsize" in plot.data:
        return tuple(float(x) for x in plot.data["figsize"])
    par = inspect.signature(PLOTTERS[plot.kind]).parameters.get("figsize")
    if par is None or par.default is inspect.Parameter.empty:
        return _PAGE[0], _PAGE[1] - 2 * _MARGIN
    return float(par.default[0]), float(par.default[1])


@dataclass(frozen=True)
class PlacedPlot:
    """A figure on a PDF page: its region's height [in] (caption included)."""

    plot: Plot
    height: float

    @property
    def key(self) -> str:
        """The plot's key."""
        return self.plot.key


@dataclass(frozen=True)
class PdfPage:
    """One PDF page: text lines and at most one figure, top to bottom.

    Attributes
    ----------
    blocks : tuple of _Line or PlacedPlot
        In page order.
    """

    blocks: tuple

    @property
    def plot(self) -> PlacedPlot | None:
        """The figure on the page, if any."""
        return next((b for b in self.blocks if isinstance(b, PlacedPlot)), None)

    @property
    def kind(self) -> str:
        """``"plot"`` (a page with a figure) or ``"text"``."""
        return "text" if self.plot is None else "plot"

    @property
    def lines(self) -> list[_Line]:
        """The text lines of the page."""
        return [b for b in self.blocks if isinstance(b, _Line)]

    @property
    def used(self) -> float:
        """Height of the content [in]."""
        return sum(b.height if isinstance(b, PlacedPlot) else _height(b) for b in self.blocks)

    @property
    def fill(self) -> float:
        """Share of the page's text area the content takes (0 .. 1)."""
        return self.used / (_PAGE[1] - 2 * _MARGIN)


def _head_groups(content: ReportContent) -> list[tuple[_Line, ...]]:
    """The title and the warnings (each warning a group), as :func:`_section_groups`."""
    groups: list[tuple[_Line, ...]] = [(_Line(content.title, 16, bold=True),)]
    for i, w in enumerate(content.warnings):
        head = (_Line("Warnings", 11, bold=True, gap=0.15),) if i == 0 else ()
        groups.append(head + tuple(_Line(x, 9) for x in textwrap.wrap("- " + w, 105)))
    return groups


def pdf_layout(content: ReportContent) -> list[PdfPage]:
    """The pages of the PDF, in order.

    Text flows from page to page; a page break falls between paragraphs and table rows,
    never inside a paragraph or after a heading (:func:`_section_groups`). A figure goes
    below the text before it when the space left holds it at :data:`_MIN_PLOT` of its
    natural height or more (it is shrunk to fit, at most to its natural size), otherwise
    it starts a new page; a page holds one figure, and text after a figure continues in
    the space below it. So no page but the last is less than ``1 - _MIN_PLOT`` full,
    whatever the length of the text.
    """
    usable = _PAGE[1] - 2 * _MARGIN
    pages: list[PdfPage] = []
    cur: list = []
    used = 0.0

    def flush() -> None:
        nonlocal cur, used
        if cur:
            pages.append(PdfPage(tuple(cur)))
        cur, used = [], 0.0

    items: list = list(_head_groups(content))
    for s in content.sections:
        items += _section_groups(s) + list(s.plots)
    for it in items:
        if isinstance(it, tuple):
            h = sum(_height(ln) for ln in it)
            if used + h > usable and cur and h <= usable:
                flush()
            for ln in it:
                if used + _height(ln) > usable and cur:  # a group longer than a page
                    flush()
                cur.append(ln)
                used += _height(ln)
            continue
        cap = sum(_height(x) for x in _caption_lines(it))
        natural = _natural_size(it)[1] + cap
        shrunk = _MIN_PLOT * min(natural, usable)
        if any(isinstance(b, PlacedPlot) for b in cur) or usable - used < shrunk:
            flush()
        h = min(natural, usable - used)
        cur.append(PlacedPlot(it, h))
        used += h
    flush()
    return pages


def _embed(fig, x0: float, y0: float, w: float, h: float) -> None:
    """Move a figure drawn at ``w`` x ``h`` inches into that box of an A4 page.

    The figure's layout is computed at its own size and frozen; then its axes, figure
    texts and figure legends are mapped into the box (origin ``x0, y0`` [in] from the
    page's lower left corner) and the figure is given the page's size.
    """
    from matplotlib.transforms import Bbox

    eng = fig.get_layout_engine()
    if eng is not None:
        eng.execute(fig)
    fig.set_layout_engine("none")
    fig.set_size_inches(w, h)
    W, H = _PAGE
    legends = [(leg, leg.get_bbox_to_anchor().transformed(fig.dpi_scale_trans.inverted()))
               for leg in fig.legends]

    def fx(x: float) -> float:
        return (x0 + x * w) / W

    def fy(y: float) -> float:
        return (y0 + y * h) / H

    for ax in fig.axes:
        b = ax.get_position()
        ax.set_position([fx(b.x0), fy(b.y0), b.width * w / W, b.height * h / H])
    for t in fig.texts:
        if t.get_transform() == fig.transFigure:
            x, y = t.get_position()
            t.set_position((fx(x), fy(y)))
    fig.set_size_inches(W, H)
    for leg, bb in legends:
        leg.set_bbox_to_anchor(Bbox.from_bounds(bb.x0 + x0, bb.y0 + y0, bb.width, bb.height),
                               transform=fig.dpi_scale_trans)


def _plot_figure(placed: PlacedPlot, top: float):
    """The page figure of a page holding ``placed``, whose region starts ``top`` [in] below
    the page's top edge; the caption is drawn below the figure."""
    import inspect

    from cubli_sysid.plots import PLOTTERS

    caption = _caption_lines(placed.plot)
    cap = sum(_height(x) for x in caption)
    nat_w, nat_h = _natural_size(placed.plot)
    h = max(placed.height - cap, 0.5)
    if nat_w >= _PAGE[0] - 1e-9:  # a page-wide figure: the full width, the height that fits
        w = _PAGE[0]
    else:
        scale = min(1.0, h / nat_h, (_PAGE[0] - 2 * _MARGIN) / nat_w)
        w, h = nat_w * scale, nat_h * scale
    fn = PLOTTERS[placed.plot.kind]
    data = dict(placed.plot.data)
    if "figsize" in inspect.signature(fn).parameters:
        data["figsize"] = (w, h)
    fig = fn(**data)
    bottom = _PAGE[1] - top - h
    _embed(fig, (_PAGE[0] - w) / 2, bottom, w, h)
    y = bottom
    for ln in caption:
        y -= _height(ln)
        fig.text(0.5, y / _PAGE[1], ln.text, fontsize=ln.size, ha="center", va="baseline")
    return fig, placed.height


def _page_figure(page: PdfPage, number: int, total: int, footer: str):
    """One page as a matplotlib figure: its lines, its figure and the footer."""
    from matplotlib.figure import Figure

    fig = None
    top = _MARGIN
    texts: list[tuple[float, _Line]] = []
    for b in page.blocks:
        if isinstance(b, PlacedPlot):
            fig, h = _plot_figure(b, top)
            top += h
        else:
            top += _height(b)
            texts.append((top, b))
    if fig is None:
        fig = Figure(figsize=_PAGE)
    for t, ln in texts:
        fig.text(_MARGIN / _PAGE[0], 1 - t / _PAGE[1], ln.text, fontsize=ln.size,
                 family="monospace" if ln.mono else "sans-serif",
                 weight="bold" if ln.bold else "normal", va="baseline")
    fig.text(_MARGIN / _PAGE[0], 0.4 * _MARGIN / _PAGE[1], footer, fontsize=6.5, color="0.35",
             va="baseline")
    fig.text(1 - _MARGIN / _PAGE[0], 0.4 * _MARGIN / _PAGE[1], f"page {number} of {total}",
             fontsize=6.5, color="0.35", va="baseline", ha="right")
    return fig


def render_pdf(content: ReportContent, path: str | Path) -> int:
    """Write the report as a PDF (matplotlib ``PdfPages``); returns the number of pages.

    Every page's footer states the versions of the tool and of numpy, scipy, h5py and
    mcap, and the page number.
    """
    from matplotlib.backends.backend_pdf import PdfPages

    from cubli_sysid.io.versions import versions_line

    layout = pdf_layout(content)
    footer = versions_line()
    meta = {"Title": content.title, "Creator": f"cubli-sysid {__version__}",
            "CreationDate": None, "ModDate": None}
    with PdfPages(path, metadata=meta) as pdf:
        for i, page in enumerate(layout):
            pdf.savefig(_page_figure(page, i + 1, len(layout), footer))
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
