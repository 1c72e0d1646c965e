"""Nonparametric FRFs with their noise and total (co)variances (paper eqs. 26-30)."""

from cubli_sysid.frf.data import OUTPUTS_DEFAULT, DetectionData, FRFData
from cubli_sysid.frf.estimator import (
    TRANSIENT,
    detection_from_spectra,
    estimate_frf,
    frf_from_lpm,
    frf_from_means,
    frf_from_spectra,
    frf_summary,
    lpm_realization_spectra,
    noise_dof,
    period_spectra,
    realization_spectra,
)
from cubli_sysid.frf.lpm import LPMSpectra, lpm_spectra, transient_summary
from cubli_sysid.frf.mimo import mimo_frf_from_lpm, mimo_frf_from_spectra, mimo_lpm, mimo_summary

__all__ = [
    "OUTPUTS_DEFAULT",
    "DetectionData",
    "FRFData",
    "detection_from_spectra",
    "period_spectra",
    "realization_spectra",
    "frf_from_spectra",
    "frf_from_means",
    "estimate_frf",
    "frf_summary",
    "TRANSIENT",
    "LPMSpectra",
    "lpm_spectra",
    "lpm_realization_spectra",
    "frf_from_lpm",
    "transient_summary",
    "noise_dof",
    "mimo_frf_from_spectra",
    "mimo_summary",
    "mimo_frf_from_lpm",
    "mimo_lpm",
]
