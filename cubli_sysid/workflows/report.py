"""``cubli-sysid report``: files to an HTML or PDF report."""

from __future__ import annotations

import warnings
from pathlib import Path

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.report.build import collect_report
from cubli_sysid.report.content import ReportSummary
from cubli_sysid.report.render import render_html, render_pdf, report_format


def write_report(
    output: str | Path,
    frf_path: str | Path,
    fit_path: str | Path | None = None,
    experiment_path: str | Path | None = None,
    force: bool = False,
    fmt: str | None = None,
    title: str | None = None,
    realization: int = 0,
    compare: tuple = (),
) -> ReportSummary:
    """Build the report of ``frf_path`` (and ``fit_path``) and write it atomically.

    Parameters
    ----------
    output : path-like
        ``.html`` or ``.pdf`` (or give ``fmt``). An existing file needs ``force``; an input
        is never overwritten.
    frf_path, fit_path, experiment_path : path-like
        See :func:`collect_report`.
    compare : tuple of path-like
        Corner logs compared with ``experiment_path`` (a corner fit's report; see
        :func:`collect_report`).

    Returns
    -------
    ReportSummary
        Warnings are also issued as :class:`~cubli_sysid.CubliWarning`.
    """
    from cubli_sysid.io.files import atomic_output, check_output_path

    inputs = [p for p in (frf_path, fit_path, experiment_path, *compare) if p is not None]
    check_output_path(output, force=force, inputs=inputs)
    kind = report_format(output, fmt)
    from cubli_sysid.io.study import is_study_file

    if is_study_file(frf_path):  # a Monte Carlo study: its own report (report/study.py)
        from cubli_sysid.report.study import collect_study_report

        if fit_path is not None or experiment_path is not None:
            raise CubliError("a study file's report takes no fit or --experiment")
        content = collect_study_report(frf_path, title)
    else:
        content = collect_report(frf_path, fit_path, experiment_path, title, realization,
                                 compare=tuple(compare))
    pages = None
    with atomic_output(output, force=force, inputs=inputs) as tmp:
        if kind == "html":
            Path(tmp).write_text(render_html(content), encoding="utf-8")
        else:
            pages = render_pdf(content, tmp)
    for w in content.warnings:
        warnings.warn(w, CubliWarning, stacklevel=2)
    return ReportSummary(Path(output), kind, len(content.plots), len(content.tables), pages,
                         content.warnings)
