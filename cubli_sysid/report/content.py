"""The report's content model: tables, plots, sections."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# --------------------------------------------------------------------------- content model


@dataclass(frozen=True)
class Table:
    """A table of preformatted strings.

    Attributes
    ----------
    key : str
        Identifier (the HTML ``id``).
    title : str
    header : tuple of str
    rows : tuple of tuple of str
    """

    key: str
    title: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class Plot:
    """A figure to draw: ``plots.PLOTTERS[kind](**data)``.

    Attributes
    ----------
    key : str
        Identifier (the HTML ``id``).
    title : str
        Short title (the image's alt text).
    caption : str
    kind : str
        One of :data:`cubli_sysid.plots.PLOTTERS`.
    data : dict
        Keyword arguments of the plot function (arrays and strings).
    """

    key: str
    title: str
    caption: str
    kind: str
    data: dict


@dataclass(frozen=True)
class Section:
    """A report section: paragraphs, then tables, then plots."""

    key: str
    title: str
    paragraphs: tuple[str, ...] = ()
    tables: tuple[Table, ...] = ()
    plots: tuple[Plot, ...] = ()


@dataclass(frozen=True)
class SourceFile:
    """An input file of the report: its role, name (no directory), SHA-256 and writer."""

    role: str
    name: str
    sha256: str
    tool_version: str | None = None


@dataclass(frozen=True)
class ReportContent:
    """Everything a report shows, as data (see :func:`build_report`)."""

    title: str
    sections: tuple[Section, ...]
    warnings: tuple[str, ...] = ()

    @property
    def plots(self) -> tuple[Plot, ...]:
        """All plots, in order."""
        return tuple(p for s in self.sections for p in s.plots)

    @property
    def tables(self) -> tuple[Table, ...]:
        """All tables, in order."""
        return tuple(t for s in self.sections for t in s.tables)

    def section(self, key: str) -> Section:
        """The section with identifier ``key``."""
        for s in self.sections:
            if s.key == key:
                return s
        raise KeyError(key)


@dataclass(frozen=True)
class ReportSummary:
    """What :func:`write_report` wrote."""

    path: Path
    format: str
    figures: int
    tables: int
    pages: int | None
    warnings: tuple[str, ...] = field(default_factory=tuple)


# --------------------------------------------------------------------------- formatting


def _num(v, digits: int = 4) -> str:
    """Format a number with ``digits`` significant digits; None/NaN as an en dash."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not math.isfinite(x):
        return "–" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return f"{x:.{digits}g}"


def _pct(v) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{100 * v:+.2f} %"


def _value_text(v, limit: int | None = None) -> str:
    """Readable text of a JSON-like value (lists, dicts, numbers, strings)."""
    if isinstance(v, (Mapping, list, tuple, np.ndarray)) and len(v) == 0:
        s = "none"
    elif isinstance(v, Mapping):
        s = "; ".join(f"{k}={_value_text(x)}" for k, x in v.items())
    elif isinstance(v, (list, tuple, np.ndarray)):
        items = list(np.asarray(v, dtype=object).ravel()) if isinstance(v, np.ndarray) else v
        s = ", ".join(_value_text(x) for x in items)
        s = f"[{s}]"
    elif isinstance(v, (float, int, np.floating, np.integer, bool)) or v is None:
        s = _num(v)
    else:
        s = str(v)
    if limit is not None and len(s) > limit:
        s = s[: limit - 1] + "…"
    return s
