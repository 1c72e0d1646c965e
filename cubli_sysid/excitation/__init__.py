"""Random-phase multisine excitation (paper eq. 25): line sets, phases, the design."""

from cubli_sysid.excitation.design import (
    DEFAULT_GROUP_SIZE,
    DEFAULT_MAX_CURRENT,
    AmplitudeSpectrum,
    DesignSummary,
    design_multisine,
    interpolate_amplitudes,
    summarize_design,
)
from cubli_sysid.excitation.lines import (
    LINE_TYPES,
    MAX_REALIZATIONS,
    MAX_SAMPLES_PER_PERIOD,
    MAX_TOTAL_SAMPLES,
    band_bins,
    select_lines,
)
from cubli_sysid.excitation.multisine import Design, crest_factor, multisine
from cubli_sysid.excitation.orthogonal import (
    OrthogonalDesign,
    OrthogonalSummary,
    design_orthogonal,
    minimize_crest_factor_shifted,
    summarize_orthogonal,
)
from cubli_sysid.excitation.phases import (
    MINIMIZED_CREST,
    PHASE_TYPES,
    minimize_crest_factor,
    schroeder_phases,
)

__all__ = [
    "Design",
    "multisine",
    "crest_factor",
    "MAX_SAMPLES_PER_PERIOD",
    "MAX_REALIZATIONS",
    "MAX_TOTAL_SAMPLES",
    "LINE_TYPES",
    "band_bins",
    "select_lines",
    "PHASE_TYPES",
    "schroeder_phases",
    "minimize_crest_factor",
    "MINIMIZED_CREST",
    "DEFAULT_MAX_CURRENT",
    "AmplitudeSpectrum",
    "DEFAULT_GROUP_SIZE",
    "interpolate_amplitudes",
    "design_multisine",
    "DesignSummary",
    "summarize_design",
    "OrthogonalDesign",
    "OrthogonalSummary",
    "design_orthogonal",
    "minimize_crest_factor_shifted",
    "summarize_orthogonal",
]
