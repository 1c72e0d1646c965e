"""`cubli-sysid report`."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import out


def report(
    frf: Path = typer.Argument(..., help="FRF file written by 'estimate' (HDF5), or a "
                               "study file written by 'montecarlo'."),
    fit: Path | None = typer.Argument(
        None, help="Fit JSON written by 'fit' (optional; without it the FRF alone)."
    ),
    output: str = typer.Option(
        ..., "-o", "--output", metavar="PATH",
        help="Report file: .html (self-contained) or .pdf."
    ),
    experiment: Path | None = typer.Option(
        None, "--experiment", help="Experiment HDF5 file for the time-domain view."
    ),
    realization: int = typer.Option(
        0, "--realization", help="Realization shown in the time-domain view."
    ),
    title: str | None = typer.Option(None, "--title", help="Report title."),
    fmt: str | None = typer.Option(
        None, "--format", help="html or pdf (default: from the output's suffix)."
    ),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
    compare: list[Path] = typer.Option(
        [], "--compare",
        help="A corner fit's report: a corner log of the same simulated plant under another "
             "controller (e.g. redesigned on the fit), compared with --experiment: tilt from "
             "the true balance point and wheel speeds. Repeatable."),
) -> None:
    """Write an HTML or PDF report: the FRF figures of paper Fig 8, the fit, reproducibility."""
    from cubli_sysid.workflows.report import write_report

    res = write_report(output, frf, fit, experiment, force=force, fmt=fmt, title=title,
                       realization=realization, compare=tuple(compare))
    pages = f", {res.pages} pages" if res.pages is not None else ""
    out.print(f"wrote {res.path} ({res.format}, {res.figures} figures, {res.tables} tables"
              f"{pages})", markup=False)
