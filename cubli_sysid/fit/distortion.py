"""Rank-one input-referred distortion weighting of the sample ML cost (``--distortion rank1``).

Wheel Coulomb friction acts where the motor torque does: its stochastic distortion is an
input-referred disturbance ``d_k`` (relative to ``U_R``). In the closed loop the input
spectrum gains ``T_k d_k`` and the outputs ``G_0 (1 + T_k) d_k``: in the space of the mean
spectra ``Z = [U_R; Y_R]`` the distortion's covariance is rank one, ``s_k z_k z_k^H`` with
``z_k = [T_k; G_0 (1 + T_k)]`` and ``s_k = var(d_k)`` (dimensionless). The equation error
``e(eta) = Y_R - G(eta) U_R`` then has, at every ``eta``, the covariance

    C_k(eta) = C_n,k(eta) + s_k v_k(eta) v_k(eta)^H,   v(eta) = M(eta) z = G_0 + (G_0 - G(eta)) T

(in G units, ``M = [-G, I]``), the sample ML cost's errors-in-variables form
(:mod:`cubli_sysid.fit.sml`) with the spectra covariance ``C_Z,n + s z z^H``. At the truth
``v = G_0``: the rank-one term along G that a Monte Carlo's total minus noise covariance
shows (to 1e-3, ``docs/validation.md``). ``T = -1`` would make it ``s G(eta) G(eta)^H``
(pure input noise); ``T = 0`` a fixed term (output noise).

**s_k and T_k from the FRF file.** At a preliminary estimate ``eta_0`` (the plain SML fit,
``G_0 = G(eta_0)``) the spectra are projected on the equation error along G with the
noise-GLS direction ``w_k = C_n^-1 g / a_k``, ``a_k = g^H C_n^-1 g``: ``t_k = w^H C_t w``
(``R - 1`` complex degrees of freedom) has the mean ``w^H N w + s_k``, and the noise part
``w^H N w`` is estimated without bias by ``(d / (d - p + 1))^2 / a_k`` (``C_n`` of ``d``
degrees of freedom, ``p`` outputs; complex Wishart: ``E 1/a_hat = (d - p + 1) / (d a)``,
``E w^H N w = d / ((d - p + 1) a)``). The 3-dof ``t_k`` are smoothed by a cubic in
``log f`` fitted to ``log t_k`` by least squares (their log-bias ``psi(R - 1) - log(R - 1)``
removed, and the exponential's bias ``exp(h_k psi'(R - 1) / 2)`` at the leverage ``h_k``):
4 coefficients from ``F (R - 1)`` complex degrees of freedom (150 for 50 lines at R = 4).
``s_k`` is the smoothed ``t_k`` less the noise part, clipped at 0. ``T_k`` is the
distortion part of the cross-covariance of ``U_R`` with ``w^H e`` over ``s_k``, smoothed by a
complex cubic in ``log f`` weighted by its precision ``s_k^2 / (var U t_k)``, built from
smoothed quantities only (``var U`` smoothed as ``t_k``): a line's own sample ``var U`` is
correlated with its cross term, and weighting by it would shrink ``T`` toward 0 (by about
30 % at R = 4).

**Scheme.** ``s``, ``T`` and ``G_0`` are held at ``eta_0`` (properties of the data: the
distortion's level and the loop's response to it); ``G(eta)`` moves in both terms, with
the exact derivative in the Jacobian (:class:`RankOneSMLProblem`), so the expected noise
and distortion cost ``tr(C_k(eta)^-1 cov e_k(eta))`` does not depend on ``eta``, as for the
plain SML cost. The estimates come from the realization scatter, which for Gaussian
spectra is independent of the realization means, and are pooled over the lines, so the
weights stay independent of the FRF errors to first order.

**Expected cost.** The weights at the estimate act as fixed weights (to first order): the
noise-weighting formulas of the fit hold (sandwich or realization-level covariance,
``E V = sum_k tr(W_k S_k) - tr(H^-1 Mid)``). :func:`rank_one_cost_closed_form` gives the
mean and spread for equal lines, with the noise covariance a complex sample covariance of
``d`` degrees of freedom and ``s_k`` known.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.special

from cubli_sysid.edge.plant import EDGE_MODEL
from cubli_sysid.errors import CubliError
from cubli_sysid.fit.sml import SMLProblem
from cubli_sysid.fit.weighting import Weighting, _noise_line_var
from cubli_sysid.frf.data import FRFData
from cubli_sysid.frf.estimator import noise_dof
from cubli_sysid.models import PlantModel

#: Distortion models accepted by :func:`cubli_sysid.fit.fit_frf`. There is no automatic
#: choice: where the detector fires (wheel friction) ``rank1`` understates the ``C_w``
#: std (docs/validation.md), so it is the user's explicit trade-off.
DISTORTIONS: tuple[str, ...] = ("none", "rank1")

#: Degree of the polynomial in log f that smooths the distortion variance.
SMOOTH_DEGREE = 3


def resolve_distortion(distortion: str, frf: FRFData, cost_key: str, weight_key: str) -> str:
    """The distortion model used for ``distortion``, given the resolved cost and
    weighting.

    Raises
    ------
    CubliError
        Unknown name; ``rank1`` with the paper's cost, the total weighting, several
        inputs, or fewer than 4 realizations.
    """
    if distortion not in DISTORTIONS:
        raise CubliError(f"--distortion: unknown model {distortion!r}; choose "
                         f"{', '.join(DISTORTIONS)}")
    if distortion == "none":
        return "none"
    problem = ""
    if cost_key != "sml":
        problem = ("it weights the sample ML cost: use --cost sml (or auto) on an FRF file "
                   "with spectra covariances")
    elif weight_key != "noise":
        problem = ("it adds to the noise covariance: use --weight noise (auto chooses the "
                   "total variance for one output)")
    elif frf.nu != 1:
        problem = (f"an input-referred distortion of {frf.nu} inputs is not rank one: "
                   "one-input (edge) FRFs only")
    elif int(frf.realizations) < 4:
        problem = (f"its variance needs R >= 4 realizations (the FRF has "
                   f"{int(frf.realizations)})")
    if problem:
        raise CubliError(f"--distortion rank1: {problem}")
    return "rank1"


@dataclass(frozen=True)
class DistortionVariance:
    """The input-referred distortion per line and how it was estimated.

    Attributes
    ----------
    s : ndarray, shape (F,)
        Smoothed relative variance ``s_k`` of the input-referred distortion (dimensionless).
    T : ndarray, shape (F,), complex
        Smoothed closed-loop response ``T_k`` of the input to the distortion (the input
        spectrum gains ``T_k d_k``, the outputs ``G_0 (1 + T_k) d_k``; dimensionless).
    G0 : ndarray, shape (p, F), complex
        The model's FRF at the preliminary estimate, where ``s`` and ``T`` were estimated.
    t_raw : ndarray, shape (F,)
        Total covariance's variance along G per line (``R - 1`` dof), relative
        (dimensionless: the variance of ``w^H e / U_R`` for ``e = G d``).
    noise_along_g : ndarray, shape (F,)
        Unbiased noise variance along G per line, in the same units.
    dof_total, dof_noise : int
        Complex degrees of freedom of ``t_raw`` and of the noise covariance.
    """

    s: np.ndarray
    T: np.ndarray
    G0: np.ndarray
    t_raw: np.ndarray
    noise_along_g: np.ndarray
    dof_total: int
    dof_noise: int

    @property
    def ratio_along_g(self) -> np.ndarray:
        """Distortion over noise variance along G per line (F,)."""
        return self.s / self.noise_along_g

    def direction(self, Gv: np.ndarray) -> np.ndarray:
        """The distortion's equation-error direction at the model ``Gv`` (p, F):
        ``M(eta) z = G_0 + (G_0 - G(eta)) T`` for ``z = [T; G_0 (1 + T)]``."""
        return self.G0 + (self.G0 - Gv) * self.T[None, :]

    def record(self, f: np.ndarray) -> dict:
        """The ``distortion`` entry of the fit JSON."""
        r = self.ratio_along_g
        return {"model": "rank1", "s": [float(x) for x in self.s],
                "T_re": [float(x) for x in self.T.real],
                "T_im": [float(x) for x in self.T.imag],
                "ratio_along_g": [float(x) for x in r],
                "ratio_along_g_median": float(np.median(r)),
                "dof_total": self.dof_total, "dof_noise": self.dof_noise,
                "smoothing": (f"polynomials of degree {SMOOTH_DEGREE} in log f: of log t_k, "
                              "and of T_k weighted by its precision"),
                "f_min": float(f[0]), "f_max": float(f[-1])}


def _smooth_log(x: np.ndarray, t: np.ndarray, M: float) -> np.ndarray:
    """``E t_k`` from 3-dof (``M``) sample variances ``t_k``: a least-squares polynomial in
    ``x`` fitted to ``log t_k - (psi(M) - log M)``, exponentiated with its bias at the
    leverage ``h_k`` removed, ``exp(-h_k psi'(M) / 2)``."""
    log_bias = float(scipy.special.digamma(M) - np.log(M))
    Q, _ = np.linalg.qr(np.vander(x - x.mean(), SMOOTH_DEGREE + 1))
    fit = Q @ (Q.T @ (np.log(t) - log_bias))
    lev = np.sum(Q**2, axis=1)
    return np.exp(fit - 0.5 * lev * float(scipy.special.polygamma(1, M)))


def _smooth_weighted(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted least-squares polynomial in ``x`` through complex ``y`` (0 without weight)."""
    if not np.sum(w > 0) > SMOOTH_DEGREE:
        return np.zeros_like(y)
    V = np.vander(x - x.mean(), SMOOTH_DEGREE + 1)
    r = np.sqrt(w)
    c = np.linalg.lstsq(V * r[:, None], y * r, rcond=None)[0]
    return V @ c


def distortion_variance(Z_n: np.ndarray, Z_t: np.ndarray, U: np.ndarray, Gv: np.ndarray,
                        f: np.ndarray, dof_total: int, dof_noise: int) -> DistortionVariance:
    """Estimate ``s_k`` and ``T_k`` at the model ``Gv`` (module docstring).

    Parameters
    ----------
    Z_n, Z_t : ndarray, shape (F, 1 + p, 1 + p), complex
        Noise and total covariance of the mean spectra ``[U_R; Y_R]`` of the fitted
        outputs (one input).
    U : ndarray, shape (F,), complex
        ``U_R``.
    Gv : ndarray, shape (p, F), complex
        The model's FRF of the fitted outputs.
    f : ndarray, shape (F,)
        Frequencies [Hz] (positive).
    dof_total, dof_noise : int
        Complex degrees of freedom of ``Z_t`` (``R - 1``) and ``Z_n``.

    Returns
    -------
    DistortionVariance
    """
    F, p = Gv.shape[1], Gv.shape[0]
    if F <= SMOOTH_DEGREE + 1:
        raise CubliError(f"--distortion rank1: {F} lines are too few to smooth the "
                         f"distortion variance (need > {SMOOTH_DEGREE + 1})")
    d, M = float(dof_noise), float(dof_total)
    if d <= p:
        raise CubliError(f"--distortion rank1: a {p} x {p} noise covariance of {dof_noise} "
                         "degrees of freedom is too poorly determined")
    g = Gv.T  # (F, p)
    Mx = np.concatenate([-g[:, :, None], np.broadcast_to(np.eye(p), (F, p, p))], axis=2)
    u2 = np.abs(U) ** 2
    C_n = Mx @ Z_n @ np.conj(np.swapaxes(Mx, 1, 2)) / u2[:, None, None]
    ni_g = np.linalg.solve(C_n, g[:, :, None])[:, :, 0]  # C_n^-1 g
    a = np.real(np.einsum("fi,fi->f", np.conj(g), ni_g))
    q = np.einsum("fi,fij->fj", np.conj(ni_g / a[:, None]), Mx)  # Z -> w^H e
    t = np.real(np.einsum("fi,fij,fj->f", q, Z_t, np.conj(q))) / u2
    if not np.all(np.isfinite(t) & (t > 0)):
        raise CubliError("--distortion rank1: the total covariance along G is zero or not "
                         "finite at a line")
    noise = (d / (d - p + 1)) ** 2 / a
    x = np.log(f)
    t_s = _smooth_log(x, t, M)
    s = np.clip(t_s - noise, 0.0, None)
    # T_k: cross-covariance of the input with w^H e (distortion part) over s_k; its
    # variance about (var U) t_k / (M s_k^2), with var U smoothed like t_k: the line's own
    # 3-dof var U is correlated with |cross|, and weighting by it shrinks T toward 0
    cross = np.einsum("fj,fj->f", (Z_t - Z_n)[:, 0, :], np.conj(q)) / u2
    var_u = np.real(Z_t[:, 0, 0]) / u2
    # a noise-free input (var U = 0 at a line) cannot show a response to the distortion
    var_u = _smooth_log(x, var_u, M) if np.all(var_u > 0) else np.full(F, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        T_raw = np.where(s > 0, cross / s, 0.0)
        w = np.where(s > 0, s**2 / (var_u * t_s), 0.0)
    T = _smooth_weighted(x, T_raw, np.nan_to_num(w))
    return DistortionVariance(s=s, T=T, G0=np.array(Gv), t_raw=t, noise_along_g=noise,
                              dof_total=int(dof_total), dof_noise=int(dof_noise))


class RankOneSMLProblem(SMLProblem):
    """The SML cost weighted by ``C_n(eta) + s_k v_k(eta) v_k(eta)^H`` with the distortion's
    equation-error direction ``v(eta) = G_0 + (G_0 - G(eta)) T`` (module docstring); the
    derivative of both terms through ``G(eta)`` in the Jacobian; ``dist`` held."""

    def __init__(self, frf: FRFData, rows, model_rows, weighting, start, free,
                 dist: DistortionVariance, model: PlantModel = EDGE_MODEL):
        super().__init__(frf, rows, model_rows, weighting, start, free, model, key="noise")
        if frf.nu != 1:
            raise CubliError("--distortion rank1: only one-input (edge) FRFs")
        self.distortion = dist

    def covariance(self, Gv: np.ndarray) -> np.ndarray:
        v = self.distortion.direction(Gv)
        return self.spectra.cov(Gv, "noise") + self.distortion.s[:, None, None] * np.einsum(
            "if,jf->fij", v, np.conj(v))

    def covariance_derivative(self, Gv: np.ndarray, dGv: np.ndarray) -> np.ndarray:
        v = self.distortion.direction(Gv)
        dv = -dGv * self.distortion.T[None, None, :]
        A = np.einsum("nif,jf->nfij", dv, np.conj(v))
        return self.spectra.cov_derivative(Gv, dGv, "noise") + \
            self.distortion.s[None, :, None, None] * (A + np.conj(np.swapaxes(A, -1, -2)))


def distortion_for_fit(frf: FRFData, rows: Sequence[int], prob: SMLProblem,
                       p0) -> DistortionVariance:
    """``s_k`` and ``T_k`` of the fitted elements ``rows`` at the preliminary estimate
    ``p0`` of the SML problem ``prob`` (the FRF's spectra covariances)."""
    Gv = prob.model(p0)
    return distortion_variance(prob.spectra.C["noise"][:, 0], prob.spectra.C["total"][:, 0],
                               np.asarray(frf.U_R)[0, 0], Gv, np.asarray(frf.f, dtype=float),
                               int(frf.realizations) - 1, noise_dof(frf))


def rank_one_weighting(noise: Weighting, C: np.ndarray, S: np.ndarray, R: int) -> Weighting:
    """The weighting of the rank-one cost at the estimate, as fixed weights: Cholesky
    factors of its covariance ``C`` (F, m, m), the whitened total covariance ``S`` (F, m, m)
    and the per-line variance of the cost (as for the noise weighting, ``R - 1`` dof),
    with the degrees of freedom of the ``noise`` weighting it extends."""
    chol = np.linalg.cholesky(0.5 * (C + np.conj(np.swapaxes(C, 1, 2))))
    Linv = np.linalg.inv(chol)
    Sw = Linv @ S @ np.conj(np.swapaxes(Linv, 1, 2))
    Sw = 0.5 * (Sw + np.conj(np.swapaxes(Sw, 1, 2)))
    desc = (f"{noise.description} plus a rank-one input-referred distortion s_k v v^H, "
            "v = G_0 + (G_0 - G) T_k (G_0 the plain SML fit; s_k from the total covariance "
            f"along G, R - 1 = {R - 1} degrees of freedom per line, and the loop response "
            f"T_k, each smoothed by a degree-{SMOOTH_DEGREE} polynomial in log f)")
    return Weighting("noise", desc, noise.dof, chol, Sw,
                     _noise_line_var(Sw, C.shape[-1], R - 1), noise.note)


def _gamma_inverse_moments(m: int, b: float) -> tuple[float, float]:
    """``E 1/(w + b)`` and ``E 1/(w + b)^2`` for ``w ~ Gamma(m, 1)``, ``b >= 0``, through
    Tricomi's function: ``b^(m-1) U(m, m, b)`` and ``b^(m-2) U(m, m - 1, b)``."""
    if b <= 0:
        return 1.0 / (m - 1), 1.0 / ((m - 1) * (m - 2))
    e1 = b ** (m - 1) * scipy.special.hyperu(m, m, b)
    e2 = b ** (m - 2) * scipy.special.hyperu(m, m - 1, b)
    return float(e1), float(e2)


def rank_one_weight_moments(p: int, d: int, rho: float) -> dict:
    """Moments of the weight ``W = (N_hat + s g g^H)^-1`` for one line.

    In the coordinates where the true noise covariance is ``I`` and ``g`` is along the
    first axis, ``rho = s g^H N^-1 g`` (distortion over noise along G), ``N_hat`` a complex
    sample covariance of ``d`` degrees of freedom (``d N_hat ~ CW(d, I)``, ``p`` x ``p``)
    and the true error covariance ``Sigma = diag(1 + rho, 1, ..., 1)``. By the Schur
    complement of ``N_hat`` on the first axis, ``W_11 = 1/(c + rho)`` with ``d c ~
    Gamma(m)``, ``m = d - p + 1``, independent of the remaining block (an inverse complex
    Wishart of ``p - 1``) and of ``v = N_22^-1 n_21`` (``v | N_22 ~ CN(0, W_22^-1)``).
    ``E W`` and ``E W Sigma W`` are diagonal in these coordinates.

    Returns
    -------
    dict
        ``EW`` and ``EWSW`` (``(first, rest)`` diagonal entries), ``mean`` ``E tr(W Sigma)``,
        ``var`` ``Var(e^H W e)`` with ``e ~ CN(0, Sigma)`` independent of W, and
        ``var_given_weights`` ``E tr((W Sigma)^2)``.
    """
    pr, m = p - 1, d - p + 1
    if m <= 2:
        raise ValueError("need d - p + 1 > 2 for the second moments")
    D = m * (m * m - 1.0)
    E1, E2 = _gamma_inverse_moments(m, d * rho)
    Ea, Ea2 = d * E1, d * d * E2  # E W_11, E W_11^2
    ew = (Ea, d / m + Ea / m)
    # E (W Sigma W): first axis a^2 (1 + rho + |v|^2); rest a^2 (1 + rho) v v^H + (K + a v v^H)^2
    ewsw_1 = Ea2 * (1 + rho + pr / m)
    ewsw_r = Ea2 * ((1 + rho) / m + (d + m * pr + 1) / D) + d**3 / D + 2 * Ea * d * d / D
    mean = (1 + rho) * ew[0] + pr * ew[1]
    given = (1 + rho) * ewsw_1 + pr * ewsw_r
    # E tr(W Sigma)^2 with tr(W Sigma) = T2 + (1 + rho + q) a, T2 = tr K, q = |W_22^-1/2 z|^2
    et2_2 = d * d * (m * pr * pr + pr) / D
    et2q = d * (m * pr * pr + pr) / D
    eq, eq2 = pr / m, (m * pr * pr + pr + pr * d) / D
    e_tr2 = (et2_2 + 2 * ((1 + rho) * d * pr / m + et2q) * Ea
             + ((1 + rho) ** 2 + 2 * (1 + rho) * eq + eq2) * Ea2)
    return {"EW": ew, "EWSW": (ewsw_1, ewsw_r), "mean": float(mean),
            "var": float(given + e_tr2 - mean**2), "var_given_weights": float(given)}


def rank_one_cost_closed_form(J: np.ndarray, p: int, d: int, rho: float) -> dict:
    """Mean and variance of the rank-one weighted SML cost for equal lines.

    Every line has the same noise covariance (``I`` in its coordinates), the same ``g``
    direction (the first axis) and distortion ratio ``rho`` (:func:`rank_one_weight_moments`);
    the weights are independent of the errors. To leading order in the number of lines the
    fit removes ``tr(H^-1 Mid)`` with ``H = sum_k Re J_k^H E(W) J_k`` and
    ``Mid = (1/2) sum_k Re J_k^H E(W Sigma W) J_k``::

        E V = F E tr(W Sigma) - tr(H^-1 Mid),    Var V = F Var(e^H W e)

    (for ``rho = 0`` this is :func:`cubli_sysid.fit.sml.sml_cost_closed_form`).

    Parameters
    ----------
    J : ndarray, shape (F, p, n), complex
        ``dG/d eta`` at each line, in the same coordinates.
    p, d : int
        Outputs and complex degrees of freedom of the noise covariance.
    rho : float
        Distortion over noise variance along G.

    Returns
    -------
    dict
        ``mean``, ``var``, ``var_given_weights``, ``reduction``.
    """
    mom = rank_one_weight_moments(p, d, rho)
    F = J.shape[0]
    ew = np.array([mom["EW"][0]] + [mom["EW"][1]] * (p - 1))
    ewsw = np.array([mom["EWSW"][0]] + [mom["EWSW"][1]] * (p - 1))
    H = np.real(np.einsum("fia,i,fib->ab", np.conj(J), ew, J))
    Mid = 0.5 * np.real(np.einsum("fia,i,fib->ab", np.conj(J), ewsw, J))
    red = float(np.trace(np.linalg.solve(H, Mid)))
    return {"mean": F * mom["mean"] - red, "var": F * mom["var"],
            "var_given_weights": F * mom["var_given_weights"], "reduction": red}
