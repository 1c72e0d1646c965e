"""Result summaries for the terminal and notebooks: :class:`ResultSummary`.

A summary is a title, a block of facts and a table, printed as fixed-width text (as
statsmodels' ``summary()``) or shown as HTML in Jupyter. :func:`frf_summary_table` builds
the summary of an :class:`~cubli_sysid.frf.data.FRFData`.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ResultSummary:
    """A printable, notebook-friendly summary.

    Attributes
    ----------
    title : str
    facts : tuple of (str, str)
        Key-value lines above the table.
    header : tuple of str
        Column names of the table.
    rows : tuple of tuple of str
    notes : tuple of str
        Lines below the table.
    """

    title: str
    facts: tuple[tuple[str, str], ...]
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    notes: tuple[str, ...] = ()

    def as_text(self) -> str:
        """Fixed-width text: title, facts in two columns, the table, the notes."""
        cells = [self.header, *self.rows]
        widths = [max(len(r[j]) for r in cells) for j in range(len(self.header))]
        table = ["  ".join(c.rjust(w) if j else c.ljust(w) for j, (c, w) in
                           enumerate(zip(row, widths, strict=True))).rstrip() for row in cells]
        kw = max((len(k) for k, _ in self.facts), default=0)
        facts = [f"{k + ':':<{kw + 1}} {v}" for k, v in self.facts]
        width = max(len(x) for x in [self.title, *table, *facts])
        rule, thin = "=" * width, "-" * width
        parts = [self.title.center(width).rstrip(), rule, *facts, thin, table[0], thin,
                 *table[1:], rule, *self.notes]
        return "\n".join(parts)

    def __str__(self) -> str:
        return self.as_text()

    def __repr__(self) -> str:
        return self.as_text()

    def _repr_html_(self) -> str:
        e = html.escape
        facts = "".join(f"<tr><th style='text-align:left'>{e(k)}</th><td>{e(v)}</td></tr>"
                        for k, v in self.facts)
        head = "".join(f"<th>{e(h)}</th>" for h in self.header)
        body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>"
                       for r in self.rows)
        notes = "".join(f"<p style='margin:0.2em 0'>{e(n)}</p>" for n in self.notes)
        return (f"<div><strong>{e(self.title)}</strong><table>{facts}</table>"
                f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
                f"{notes}</div>")


def fmt(x: float | None, spec: str = ".4g") -> str:
    """A number for a summary (``-`` for None or NaN)."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(float(x), spec)


def _median(a: np.ndarray) -> float:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else float("nan")


def frf_summary_table(frf) -> ResultSummary:
    """The summary of an FRF: its experiment and, per element, the median SNR, the median
    total-over-noise variance ratio and the lines with a negative nonlinear variance.

    Parameters
    ----------
    frf : FRFData
    """
    facts = (("lines", f"{frf.f.size}, {fmt(frf.f[0])} to {fmt(frf.f[-1])} Hz"),
             ("sample rate fs", f"{fmt(frf.fs)} Hz, N = {frf.samples_per_period}"),
             ("realizations R, periods P", f"{frf.realizations}, {frf.periods}"),
             ("inputs -> outputs", f"{', '.join(frf.inputs)} -> {', '.join(frf.outputs)}"))
    snr = frf.snr_db
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = 10 * np.log10(frf.var_total / frf.var_noise)
    rows = []
    for j, inp in enumerate(frf.inputs):
        for i, out in enumerate(frf.outputs):
            G = frf.G[i, j]
            neg = int(np.sum(frf.var_total[i, j] < frf.var_noise[i, j]))
            rows.append((f"{out}/{inp}", fmt(_median(20 * np.log10(np.abs(G))), ".1f"),
                         fmt(_median(snr[i, j]), ".1f"), fmt(float(np.min(snr[i, j])), ".1f"),
                         fmt(_median(ratio[i, j]), ".1f"), f"{neg} of {G.size}"))
    notes = ("SNR = 10 log10(|G|^2 / var_total); total/noise = 10 log10(var_total / "
             "var_noise), about 0 dB without nonlinear distortion.",)
    return ResultSummary("FRF estimate (paper eqs. 26-30)", facts,
                         ("element", "median |G| dB", "median SNR dB", "min SNR dB",
                          "median total/noise dB", "total < noise"), tuple(rows), notes)


def names_line(names: Sequence[str]) -> str:
    """Comma-separated names, or ``-`` for none."""
    return ", ".join(names) if names else "-"
