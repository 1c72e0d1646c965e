"""The Cramer-Rao bound of an experiment: the smallest covariance its FRF allows.

For FRF errors ``G_hat - G(eta)`` that are circular complex Gaussian with covariance
``Sigma_k`` at line k, independent over the lines, the Fisher information of the real
parameters is ``I = 2 sum_k Re J_k^H Sigma_k^-1 J_k`` with ``J_k = dG/d eta`` of the fitted
elements, and no unbiased estimator has a covariance below ``I^-1``. With the true
``Sigma_k`` (a Monte Carlo's scatter of ``G_hat``) this is the physical limit of the
experiment (:func:`crb_from_covariance`). A single experiment has only estimates of
``Sigma_k``: the total covariance (noise and stochastic nonlinear distortions) from
``R - 1`` degrees of freedom, singular as a matrix for ``R - 1 < ny``, and the noise
covariance from many more. :func:`crb_from_frf` takes the shape of ``Sigma_k`` from the
noise covariance and its level from the total one, ``Sigma_k = kappa_k N_k`` with
``kappa_k = tr(N_k^-1 S_k) / p`` (for one element: ``Sigma_k = S_k``), and scales the
information of each line by ``(p M - 1) / (p M)``, which makes it unbiased when ``S_k`` is a
sample covariance of ``M`` degrees of freedom (``E 1/kappa_hat = p M / ((p M - 1) kappa)``).
"""

from __future__ import annotations

import numpy as np


def crb_from_covariance(J: np.ndarray, Sigma: np.ndarray,
                        info_scale: np.ndarray | float = 1.0) -> np.ndarray:
    """Cramer-Rao bound ``(2 sum_k s_k Re J_k^H Sigma_k^-1 J_k)^-1``.

    Parameters
    ----------
    J : ndarray, shape (F, m, n), complex
        Derivatives of the m fitted FRF elements with respect to the n parameters.
    Sigma : ndarray, shape (F, m, m), complex
        Covariance of the FRF errors at each line.
    info_scale : float or ndarray, shape (F,)
        Factor ``s_k`` on the information of each line.

    Returns
    -------
    ndarray, shape (n, n)
        ``nan`` where the information is singular.
    """
    info = information_from_covariance(J, Sigma, info_scale)
    try:
        return np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return np.full(info.shape, np.nan)


def information_from_covariance(J: np.ndarray, Sigma: np.ndarray,
                                info_scale: np.ndarray | float = 1.0) -> np.ndarray:
    """The Fisher information ``2 sum_k s_k Re J_k^H Sigma_k^-1 J_k`` whose inverse is
    :func:`crb_from_covariance` (same arguments), shape (n, n)."""
    W = np.linalg.inv(0.5 * (Sigma + np.conj(np.swapaxes(Sigma, 1, 2))))
    s = np.broadcast_to(np.asarray(info_scale, dtype=float), (J.shape[0],))
    return 2.0 * np.real(np.einsum("f,fia,fij,fjb->ab", s, np.conj(J), W, J))


def crb_from_frf(J: np.ndarray, S: np.ndarray, N: np.ndarray, dof_total: int) -> np.ndarray:
    """The Cramer-Rao bound from an experiment's own covariance estimates (module
    docstring).

    Parameters
    ----------
    J : ndarray, shape (F, m, n), complex
        ``dG/d eta`` of the fitted elements at the estimate.
    S, N : ndarray, shape (F, m, m), complex
        Total and noise covariance of the FRF of the fitted elements.
    dof_total : int
        Degrees of freedom ``M`` of the total covariance (``R - 1``).

    Returns
    -------
    ndarray, shape (n, n)
    """
    Sigma, scale = _frf_covariance(S, N, J.shape[1], dof_total)
    return crb_from_covariance(J, Sigma, scale)


def information_from_frf(J: np.ndarray, S: np.ndarray, N: np.ndarray,
                         dof_total: int) -> np.ndarray:
    """The Fisher information whose inverse is :func:`crb_from_frf` (same arguments),
    ``2 sum_k s Re J_k^H Sigma_k^-1 J_k`` with ``Sigma_k = kappa_k N_k``; for adding the
    information of independent experiments (a joint fit), where one experiment alone may
    not determine every parameter (a singular information).

    Returns
    -------
    ndarray, shape (n, n)
    """
    Sigma, scale = _frf_covariance(S, N, J.shape[1], dof_total)
    return information_from_covariance(J, Sigma, scale)


def _frf_covariance(S: np.ndarray, N: np.ndarray, m: int,
                    dof_total: int) -> tuple[np.ndarray, float]:
    """``Sigma_k = kappa_k N_k`` (the noise covariance's shape at the total covariance's
    level, ``kappa_k = tr(N_k^-1 S_k) / m``) and the information scale ``(pm - 1) / pm``."""
    N = 0.5 * (N + np.conj(np.swapaxes(N, 1, 2)))
    kappa = np.real(np.einsum("fii->f", np.linalg.solve(N, S))) / m
    pm = float(m * dof_total)
    return kappa[:, None, None] * N, ((pm - 1.0) / pm if pm > 1 else 1.0)


def scaled_covariance(variances_from: np.ndarray, correlations_from: np.ndarray) -> np.ndarray:
    """The covariance with the variances of ``variances_from`` and the correlations of
    ``correlations_from`` (both (n, n)); a correlation that is not finite counts as 0.

    The realization-level uncertainty: the variances from the scatter of the R
    realizations (they hold the nonlinear distortions), the correlations from the lines,
    since an R - 1 dof sample covariance of n > R - 1 parameters is singular and would
    claim some combinations known exactly.
    """
    d = np.sqrt(np.clip(np.diag(variances_from), 0.0, None))
    dl = np.sqrt(np.clip(np.diag(correlations_from), 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = correlations_from / np.outer(dl, dl)
    return np.outer(d, d) * np.where(np.isfinite(corr), corr, 0.0)


def ill_posed_information(info: np.ndarray, rtol: float = 1e-10) -> bool:
    """Whether an information matrix is singular to working precision.

    Parameters
    ----------
    info : ndarray (n, n)
        Symmetric Fisher information, any parameter units.
    rtol : float
        Smallest eigenvalue of the unit-diagonal scaling allowed, relative to the largest.

    Returns
    -------
    bool
        True if a diagonal entry is not positive or the scaled smallest eigenvalue is below
        ``rtol`` times the largest (the sign of a determinant is rounding there).
    """
    d = np.sqrt(np.clip(np.diag(info), 0.0, None))
    if not np.all(d > 0):
        return True
    ev = np.linalg.eigvalsh(info / np.outer(d, d))
    return not ev[0] > rtol * ev[-1]
