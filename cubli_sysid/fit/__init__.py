"""Maximum-likelihood fit of physical parameters to an FRF (sample ML, or paper eq. 31)."""

from cubli_sysid.fit.crb import crb_from_covariance, crb_from_frf
from cubli_sysid.fit.distortion import DISTORTIONS, rank_one_cost_closed_form
from cubli_sysid.fit.estimator import (
    DEFAULT_FREE,
    LOG_RANGE,
    TAU_MAX,
    UNCERTAINTY,
    fit_frf,
    params_from_fit,
    resolve_free,
)
from cubli_sysid.fit.result import SCHEMA, SCHEMA_VERSION, FitResult
from cubli_sysid.fit.sml import COSTS, sml_cost_closed_form
from cubli_sysid.fit.validation import VERDICT_Z, cost_validation, nonlinear_ratio
from cubli_sysid.fit.weighting import WEIGHTS, Weighting, bootstrap_total_weighting, make_weighting

__all__ = [
    "SCHEMA",
    "SCHEMA_VERSION",
    "FitResult",
    "WEIGHTS",
    "Weighting",
    "make_weighting",
    "bootstrap_total_weighting",
    "VERDICT_Z",
    "nonlinear_ratio",
    "cost_validation",
    "DEFAULT_FREE",
    "UNCERTAINTY",
    "TAU_MAX",
    "LOG_RANGE",
    "resolve_free",
    "fit_frf",
    "params_from_fit",
    "COSTS",
    "sml_cost_closed_form",
    "DISTORTIONS",
    "rank_one_cost_closed_form",
    "crb_from_covariance",
    "crb_from_frf",
]
