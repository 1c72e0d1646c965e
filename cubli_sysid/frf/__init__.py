"""Nonparametric FRFs with their noise and total (co)variances (paper eqs. 26-30)."""

from cubli_sysid.frf.data import OUTPUTS_DEFAULT, DetectionData, FRFData
from cubli_sysid.frf.estimator import (
    detection_from_spectra,
    estimate_frf,
    frf_from_spectra,
    frf_summary,
    period_spectra,
    realization_spectra,
)

__all__ = [
    "OUTPUTS_DEFAULT",
    "DetectionData",
    "FRFData",
    "detection_from_spectra",
    "period_spectra",
    "realization_spectra",
    "frf_from_spectra",
    "estimate_frf",
    "frf_summary",
]
