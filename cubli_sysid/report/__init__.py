"""HTML and PDF reports: content model, sections, build, render."""

from cubli_sysid.report.build import build_report, collect_report
from cubli_sysid.report.content import (
    Plot,
    ReportContent,
    ReportSummary,
    Section,
    SourceFile,
    Table,
)
from cubli_sysid.report.fitdata import (
    FIT_SCHEMA,
    fitted_params,
    model_frf,
    read_fit,
    validate_fit,
    variance_ratio_band,
)
from cubli_sysid.report.render import pdf_layout, render_html, render_pdf, report_format
from cubli_sysid.report.sections import RATIO_BAND_COVERAGE, TRUTH_KEYS, g_unit_of

__all__ = [
    "Table",
    "Plot",
    "Section",
    "SourceFile",
    "ReportContent",
    "ReportSummary",
    "FIT_SCHEMA",
    "variance_ratio_band",
    "fitted_params",
    "model_frf",
    "validate_fit",
    "read_fit",
    "g_unit_of",
    "RATIO_BAND_COVERAGE",
    "TRUTH_KEYS",
    "build_report",
    "collect_report",
    "render_html",
    "pdf_layout",
    "render_pdf",
    "report_format",
]
