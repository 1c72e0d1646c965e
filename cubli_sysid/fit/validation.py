"""Validation of a fit: its cost against the expected value, the verdict."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from cubli_sysid.fit.weighting import Weighting
from cubli_sysid.frf.data import FRFData
from cubli_sysid.frf.estimator import noise_dof

#: Standardised cost excess ``(V - E{V}) / std`` above which the verdict is "model error"
#: (with nonlinear distortions also the excess over their allowance: :func:`cost_validation`).
VERDICT_Z = 3.0


def nonlinear_ratio(frf: FRFData, rows: Sequence[int]) -> tuple[float, float]:
    """Mean of ``var_total / var_noise`` over the lines and vec(G) elements ``rows``, and the
    level above which it shows nonlinear distortions.

    Without distortions each ratio is ``F(2(R-1), 2 M_n)`` distributed, ``M_n`` the noise
    degrees of freedom (:func:`cubli_sysid.frf.estimator.noise_dof`; mean
    ``d2/(d2-2)``); the limit is that mean plus 4 standard deviations of a mean over
    the lines (outputs at one line counted as one, being correlated).

    Returns
    -------
    ratio, limit : float
        ``inf`` limit when there is no noise variance (P < 2).
    """
    R = int(frf.realizations)
    d1, d2 = 2.0 * (R - 1), 2.0 * noise_dof(frf)
    vn = frf.vec("var_noise")[list(rows)]
    if d2 <= 4 or not np.all(vn > 0):
        return float("nan"), float("inf")
    ratio = float(np.mean(frf.vec("var_total")[list(rows)] / vn))
    mean = d2 / (d2 - 2)
    var = 2 * d2**2 * (d1 + d2 - 2) / (d1 * (d2 - 2) ** 2 * (d2 - 4))
    return ratio, float(mean + 4 * math.sqrt(var / frf.f.size))


def cost_validation(
    frf: FRFData, rows: Sequence[int], weighting: Weighting, Linv: np.ndarray, cost: float,
    expected: float, cost_std: float, nl_ratio: float, nl_limit: float,
) -> dict[str, Any]:
    """The model-validation verdict from the cost, and where a model error sits relative
    to the nonlinear distortions.

    ``z = (V - E{V}) / std`` tests the hypothesis that the model *is* the best linear
    approximation (BLA) of the plant; the verdict is "model error" when ``z`` exceeds
    :data:`VERDICT_Z`. With nonlinear distortions a linear model of the physical form
    generally cannot represent the BLA exactly (wheel Coulomb friction in the closed
    loop: the excess cost grows in proportion to R, see ``docs/fit.md``): such a model
    error is real and biases the parameters by up to about their std, so it is reported,
    never hidden. To tell it from a gross error, the excess is compared with the share of
    the expected cost due to the stochastic nonlinear distortions (significant when
    ``nl_ratio > nl_limit``, :func:`nonlinear_ratio`),
    ``A = E{V} (1 - T_noise / T_total)`` with ``T_x = sum_k tr(W_k X_k)`` over the noise
    and the total covariance (``T_noise`` is scaled to the mean of ``T_total`` without
    distortions: by ``(M-1)/M`` for sample-variance weights, by ``M/(M-ny)`` for the
    inverse of an M-dof noise covariance). ``A`` is estimated from the same ``R - 1`` dof total
    covariances as ``E{V}`` and scales with it, so the spread at that boundary is taken
    as ``std (1 + A / E{V})``::

        z_nl = (V - E{V} - A) / (std (1 + A / E{V}))

    Without significant distortions ``A = 0`` and ``z_nl = z``. A "model error" with
    ``z_nl <= VERDICT_Z`` is flagged ``within_nonlinear``: an error no larger than the
    FRF's own nonlinear-distortion level (the detail says so).

    Parameters
    ----------
    frf : FRFData
    rows : sequence of int
        Fitted elements of vec(G) (:meth:`FRFData.vec_index`).
    weighting : Weighting
    Linv : ndarray, shape (F, ny, ny), complex
        Inverse Cholesky factors of the weighting covariances.
    cost, expected, cost_std : float
        ``V`` at the optimum, its exact-model expectation and standard deviation.
    nl_ratio, nl_limit : float
        From :func:`nonlinear_ratio`.

    Returns
    -------
    dict
        ``z``, ``z_nonlinear``, ``nonlinear``, ``nonlinear_share``, ``allowance``,
        ``within_nonlinear`` (significant ``z`` tolerated), ``verdict``, ``detail``.
    """
    rows = list(rows)

    def _ratio(a: float, b: float) -> float:  # a zero spread: +-inf (or nan for 0/0)
        with np.errstate(divide="ignore", invalid="ignore"):
            return float(np.float64(a) / np.float64(b))

    z = _ratio(cost - expected, cost_std)
    nonlinear = bool(nl_ratio > nl_limit)
    share = 0.0
    if nonlinear:
        if weighting.key == "noise":
            N = frf.cov_noise[:, rows][:, :, rows]
            t_noise = float(np.sum(np.real(np.einsum(
                "fij,fjk,fik->f", Linv, N, np.conj(Linv)))))
            # tr(C_n^-1 S) with the inverse of an M-dof sample covariance has the mean
            # M / (M - ny) tr(C^-1 S): scale the noise trace alike, so that the share is
            # about 0 without distortions
            M, ny_w = weighting.dof, len(rows) // max(1, int(frf.nu))  # per experiment
            if M > ny_w:
                t_noise *= M / (M - ny_w)
        else:
            M = weighting.dof
            vn, vt = frf.vec("var_noise")[rows], frf.vec("var_total")[rows]
            t_noise = float(np.sum(vn / vt)) * (M - 1) / M
        t_total = float(np.sum(np.real(np.einsum("fii->f", weighting.S_white))))
        share = min(1.0, max(0.0, 1.0 - t_noise / t_total)) if t_total > 0 else 0.0
    allowance = share * max(expected, 0.0)
    z_nl = _ratio(cost - expected - allowance, cost_std * (1.0 + share))
    error = bool(z > VERDICT_Z)
    within = bool(error and nonlinear and not z_nl > VERDICT_Z)
    if within:
        detail = (f"model error below the nonlinear-distortion level: the cost exceeds its "
                  f"exact-model expectation by {z:.1f} std, but by less than the share "
                  f"{allowance:.4g} of the expected cost due to nonlinear distortions "
                  f"(z_nl = {z_nl:.1f}); the linear model does not represent the best "
                  "linear approximation of this nonlinear plant exactly, so the parameters "
                  "can be biased by about their std")
    elif error:
        detail = (f"model error: the cost exceeds its expectation by {z:.1f} std"
                  + (f" and the nonlinear-distortion allowance {allowance:.4g} by "
                     f"{z_nl:.1f} std" if nonlinear else ""))
    else:
        detail = f"consistent: the cost is within {VERDICT_Z:g} std of its expectation"
    return {
        "z": float(z),
        "z_nonlinear": float(z_nl),
        "threshold": VERDICT_Z,
        "nonlinear": nonlinear,
        "nonlinear_share": float(share),
        "allowance": float(allowance),
        "within_nonlinear": within,
        "verdict": "model error" if error else "consistent",
        "detail": detail,
    }
