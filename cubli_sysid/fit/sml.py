"""The sample maximum-likelihood (SML) cost: errors-in-variables weights at the model.

With the reference-aligned mean spectra ``Z_e = [U_R[:, e]; Y_R[:, e]]`` of each experiment
``e`` and their sample covariance ``C_e`` (``FRFData.spectra_cov_noise`` or
``spectra_cov_total``), the equation error of experiment ``e`` at line k is
``e_e = Y_R[:, e] - G(eta) U_R[:, e]``, with the covariance

    C_e(eta) = M C_e M^H,    M = [-G(eta), I]

(for one output ``sigma_Y^2 + |G|^2 sigma_U^2 - 2 Re(sigma_YU conj G)``). The SML cost of
Schoukens, Pintelon, Vandersteen and Guillaume (Automatica 33(6), 1997) is

    V(eta) = sum_k sum_e e_e^H C_e(eta)^-1 e_e.

Since ``G_hat U_R = Y_R``, ``vec(E) = (U_R^T kron I) vec(G_hat - G)``, so this is the
weighted FRF residual of :class:`cubli_sysid.fit.problem._Problem` with the weighting
covariance

    cov(eta) = A blockdiag_e(C_e(eta)) A^H,    A = U_R^-T kron I

of ``vec(G)``: the first-order covariance of ``G_hat`` (eq. 30) evaluated at the model
instead of at ``G_hat``. At every ``eta`` it is the covariance of the equation error
``e(eta)`` itself (input noise times ``G(eta)``), so the weights are not correlated with the
FRF errors the way weights evaluated at ``G_hat`` are, and the estimate has no bias of
order 1/SNR from its weighting. The noise covariance (``R (P-1)`` or the LPM's degrees of
freedom) weights with its full ny x ny matrix; the total covariance (``R - 1``) only with
its per-output diagonal, as for the paper's cost (:mod:`cubli_sysid.fit.weighting`).

To first order the weights at the estimate act as fixed weights, so the covariance, the
expected cost and its spread follow the formulas of the fixed weighting at ``eta_hat``
(:func:`sml_weighting_frf` builds that FRF); :func:`sml_cost_closed_form` gives them for
equal lines.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from cubli_sysid.edge.plant import EDGE_MODEL
from cubli_sysid.errors import CubliError
from cubli_sysid.fit.problem import _Problem
from cubli_sysid.frf.data import FRFData
from cubli_sysid.models import PlantModel

#: Costs accepted by :func:`cubli_sysid.fit.fit_frf`.
COSTS: tuple[str, ...] = ("auto", "sml", "paper")


def resolve_cost(frf: FRFData, cost: str) -> tuple[str, str]:
    """The cost used for ``cost`` (``"auto"``: SML where the FRF has the spectra
    covariances, else the paper's eq. 31) and a note on a fallback.

    Raises
    ------
    CubliError
        Unknown cost; ``"sml"`` without the spectra covariances.
    """
    if cost not in COSTS:
        raise CubliError(f"--cost: unknown cost {cost!r}; choose {', '.join(COSTS)}")
    have = frf.spectra_cov_noise is not None and frf.spectra_cov_total is not None
    if cost == "sml" and not have:
        raise CubliError("--cost sml: the FRF file has no covariances of the input and "
                         "output spectra (a version-1 file); estimate it again or use "
                         "--cost paper")
    if cost == "auto":
        if have:
            return "sml", ""
        return "paper", ("the FRF file has no spectra covariances (version 1): fitted with "
                         "the paper's cost (eq. 31) instead of the sample ML cost")
    return cost, ""


@dataclass(frozen=True)
class SpectraModel:
    """The spectra covariances of the fitted elements, for covariances at any model.

    Attributes
    ----------
    ny, nu : int
        Fitted outputs and inputs (the fitted elements are ``(o, j)`` at ``o + ny j``).
    C : dict of str -> ndarray, shape (F, nu, nu + ny, nu + ny)
        ``"noise"`` and ``"total"``: covariance of ``[U_R[:, e]; Y_R[fitted, e]]`` of
        each experiment ``e``.
    Uinv : ndarray, shape (F, nu, nu), complex
        ``U_R^-1`` at each line.
    """

    ny: int
    nu: int
    C: dict
    Uinv: np.ndarray

    @classmethod
    def from_frf(cls, frf: FRFData, rows: Sequence[int]) -> SpectraModel:
        """The spectra covariances of the vec(G) elements ``rows`` (every input)."""
        nu = frf.nu
        rows = list(rows)
        ny = len(rows) // nu
        outs = [rows[i] for i in range(ny)]  # output rows of input 0
        if rows != [o + frf.ny * j for j in range(nu) for o in outs]:
            raise CubliError("the sample ML cost fits every input of the chosen outputs")
        sel = list(range(nu)) + [nu + o for o in outs]
        C = {}
        for key, arr in (("noise", frf.spectra_cov_noise), ("total", frf.spectra_cov_total)):
            a = np.asarray(arr)[:, :, sel][:, :, :, sel]
            C[key] = 0.5 * (a + np.conj(np.swapaxes(a, -1, -2)))
        U = np.moveaxis(np.asarray(frf.U_R), -1, 0)  # (F, nu, nu): columns are experiments
        try:
            Uinv = np.linalg.inv(U)
        except np.linalg.LinAlgError:
            raise CubliError("the input spectra U_R are singular at a line") from None
        return cls(ny=ny, nu=nu, C=C, Uinv=Uinv)

    def _M(self, Gv: np.ndarray) -> np.ndarray:
        """``M = [-G, I]`` at each line, shape (F, ny, nu + ny), from vec rows (ny nu, F)."""
        F = Gv.shape[-1]
        G = np.moveaxis(Gv.reshape(self.nu, self.ny, F), -1, 0).swapaxes(1, 2)  # (F, ny, nu)
        eye = np.broadcast_to(np.eye(self.ny), (F, self.ny, self.ny))
        return np.concatenate([-G, eye], axis=2)

    def _to_g(self, Ce: np.ndarray) -> np.ndarray:
        """``A blockdiag_e(C_e) A^H`` from (..., F, nu, ny, ny) -> (..., F, ny nu, ny nu)."""
        out = np.einsum("fej,...feab,fek->...fjakb", self.Uinv, Ce, np.conj(self.Uinv))
        m = self.ny * self.nu
        return out.reshape(*out.shape[:-4], m, m)

    def cov(self, Gv: np.ndarray, key: str) -> np.ndarray:
        """Covariance of vec(G_hat) of the fitted elements at the model ``Gv`` (ny nu, F),
        from the ``key`` spectra covariance; shape (F, ny nu, ny nu)."""
        M = self._M(Gv)
        Ce = (M[:, None] @ self.C[key]) @ np.conj(np.swapaxes(M, -1, -2))[:, None]
        return self._to_g(Ce)

    def cov_derivative(self, Gv: np.ndarray, dGv: np.ndarray, key: str) -> np.ndarray:
        """Derivatives of :meth:`cov` along ``dGv`` (n, ny nu, F); shape (n, F, m, m)."""
        M = self._M(Gv)
        F = Gv.shape[-1]
        dG = np.moveaxis(dGv.reshape(-1, self.nu, self.ny, F), -1, 1).swapaxes(2, 3)
        dM = np.concatenate([-dG, np.zeros((dG.shape[0], F, self.ny, self.ny))], axis=3)
        MH = np.conj(np.swapaxes(M, -1, -2))[:, None]  # (F, 1, nz, ny)
        A = (dM[:, :, None] @ self.C[key][None]) @ MH[None]  # (n, F, E, ny, ny)
        return self._to_g(A + np.conj(np.swapaxes(A, -1, -2)))


def _phi(X: np.ndarray) -> np.ndarray:
    """Lower triangle with half the diagonal: ``dL = L phi(L^-1 dC L^-H)`` for C = L L^H."""
    out = np.tril(X)
    d = np.arange(X.shape[-1])
    out[..., d, d] *= 0.5
    return out


class SMLProblem(_Problem):
    """The SML cost as whitened residuals ``L(eta)^-1 (G_hat - G(eta))`` (module docstring).

    ``key`` chooses the spectra covariance (``"noise"``: full matrix, ``"total"``: its
    per-element diagonal). The optimiser gets the exact Jacobian, including the change of
    the weights with eta. After :meth:`fix_weights` the inherited
    :meth:`jac_physical` and :meth:`whiten` use the weights at that point (the
    uncertainty is that of fixed weights at the estimate, to first order).
    """

    def __init__(self, frf: FRFData, rows, model_rows, weighting, start, free,
                 model: PlantModel = EDGE_MODEL, key: str = "noise"):
        super().__init__(frf, rows, model_rows, weighting, start, free, model)
        self.spectra = SpectraModel.from_frf(frf, rows)
        self.key = key
        self.diagonal = key == "total"

    def covariance(self, Gv: np.ndarray) -> np.ndarray:
        """The weighting covariance at the model ``Gv`` (F, m, m)."""
        C = self.spectra.cov(Gv, self.key)
        if self.diagonal:
            C = np.einsum("fii->fi", C)[:, :, None] * np.eye(C.shape[-1])
        return C

    def covariance_derivative(self, Gv: np.ndarray, dGv: np.ndarray) -> np.ndarray:
        """Derivatives of :meth:`covariance` along ``dGv`` (n, m, F); shape (n, F, m, m)."""
        dC = self.spectra.cov_derivative(Gv, dGv, self.key)
        if self.diagonal:
            dC = np.einsum("nfii->nfi", dC)[..., None] * np.eye(dC.shape[-1])
        return dC

    def fix_weights(self, p) -> np.ndarray:
        """Freeze the weights at parameters ``p``; returns their covariance (F, m, m)."""
        C = self.covariance(self.model(p))
        self.Linv = np.linalg.inv(np.linalg.cholesky(C))
        return C

    def residual(self, x: np.ndarray) -> np.ndarray:
        self.n_eval += 1
        try:
            p = self.params(x)
            Gv = self.model(p)
            L = np.linalg.cholesky(self.covariance(Gv))
        except (CubliError, np.linalg.LinAlgError):
            return np.full(2 * self.G_hat.size, 1e6)
        r = np.linalg.solve(L, (self.G_hat - Gv).T[:, :, None])[:, :, 0].T
        return self.stack(r)

    def jac(self, x: np.ndarray) -> np.ndarray:
        p = self.params(x)
        dG = self.sensitivity(p, self.free)  # (n, m, F)
        Gv = self.model(p)
        C = self.covariance(Gv)
        dC = self.covariance_derivative(Gv, dG)
        Linv = np.linalg.inv(np.linalg.cholesky(C))  # (F, m, m)
        r = np.einsum("fij,jf->fi", Linv, self.G_hat - Gv)  # (F, m)
        X = Linv @ dC @ np.conj(np.swapaxes(Linv, -1, -2))  # L^-1 dC L^-H, (n, F, m, m)
        dr = -np.einsum("fij,njf->nfi", Linv, dG) - np.einsum("nfij,fj->nfi", _phi(X), r)
        J = self.stack(np.swapaxes(dr, 1, 2)).T  # (2 m F, n)
        return J * self.dparam_dx(p)[None, :]


def sml_weighting_frf(frf: FRFData, rows: Sequence[int], problem: SMLProblem,
                      p) -> FRFData:
    """``frf`` with the covariances of the fitted elements evaluated at the model ``p``
    (noise and total, from the spectra covariances): the weighting the SML cost has at
    ``p``, for :func:`cubli_sysid.fit.weighting.make_weighting` and the uncertainty and
    validation that follow it."""
    Gv = problem.model(p)
    rows = list(rows)
    out = {}
    for name, key in (("cov_noise", "noise"), ("cov_total", "total")):
        C = np.array(getattr(frf, name), dtype=complex, copy=True)
        C[np.ix_(range(C.shape[0]), rows, rows)] = problem.spectra.cov(Gv, key)
        out[name] = C
        var = np.real(np.einsum("fii->if", C))  # (ny nu, F) in vec order
        v = np.array(getattr(frf, "var_" + key), dtype=float, copy=True)
        vv = np.swapaxes(v, 0, 1).reshape(frf.ny * frf.nu, -1)  # vec order (a copy)
        vv[rows] = var[rows]
        out["var_" + key] = np.swapaxes(vv.reshape(frf.nu, frf.ny, -1), 0, 1)
    return replace(frf, **out)


def sml_cost_closed_form(n_lines: int, p: int, dof: int, n_params: int) -> dict:
    """Mean and variance of the SML cost for equal lines (the weighting covariance at
    each line a complex sample covariance of ``dof`` degrees of freedom, ``p`` x ``p``,
    independent of the errors; many lines).

    With ``A = C_hat^-1 Sigma`` and ``W = dof C_hat`` complex Wishart, the complex
    inverse-Wishart moments ``E W^-1 = I / (d - p)`` and
    ``E[(W^-1)_ij (W^-1)_kl] = ((d - p) d_ij d_kl + d_il d_jk) / ((d - p)((d - p)^2 - 1))``
    give, per line, ``E e^H A e = p d / (d - p)``; the fit removes on average
    ``tr(H^-1 Mid) = (n / 2) E[W Sigma W] / E[W] = (n/2) d^2 / ((d - p)^2 - 1)``::

        E V = F p d / (d - p) - (n / 2) d^2 / ((d - p)^2 - 1)
        Var V = F [d^2 p (p + 1) / ((d - p)(d - p - 1)) - p^2 d^2 / (d - p)^2]

    For ``p = 1`` these are ``F d/(d-1) - (n/2) d/(d-2)`` and ``F`` times the variance of
    an ``F(2, 2d)`` ratio. ``var_given_weights`` is the mean of ``Var(V | C_hat)``,
    ``F p d^3 / ((d - p)((d - p)^2 - 1))``, the spread about the plug-in expectation.

    Returns
    -------
    dict
        ``mean``, ``var``, ``var_given_weights`` (nan where the moments do not exist:
        ``dof <= p + 1``).
    """
    F, d, n = float(n_lines), float(dof), float(n_params)
    q = d - p
    if q <= 1:
        nan = float("nan")
        return {"mean": nan, "var": nan, "var_given_weights": nan}
    mean = F * p * d / q - 0.5 * n * d**2 / (q**2 - 1)
    var = F * (d**2 * p * (p + 1) / (q * (q - 1)) - p**2 * d**2 / q**2)
    return {"mean": float(mean), "var": float(var),
            "var_given_weights": float(F * p * d**3 / (q * (q**2 - 1)))}
