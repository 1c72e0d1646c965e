"""Weightings of the ML cost: noise, total and bootstrap variances."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.frf.data import FRFData
from cubli_sysid.frf.estimator import noise_dof
from cubli_sysid.models import PlantModel

#: Weightings accepted by :func:`fit_frf`.
WEIGHTS: tuple[str, ...] = ("auto", "total", "noise")


@dataclass(frozen=True)
class Weighting:
    """The weighting of the cost and the matching uncertainty corrections.

    Attributes
    ----------
    key : str
        ``"total"`` or ``"noise"``.
    description : str
        What weights the cost, in words (recorded in the fit JSON).
    dof : int
        Complex degrees of freedom of the weighting covariance.
    chol : ndarray, shape (F, ny, ny), complex
        Lower Cholesky factors ``L_k`` of the weighting covariances ``C_k = W_k^-1``.
    S_white : ndarray, shape (F, ny, ny), complex
        Plug-in covariance of the whitened residual ``L_k^-1 e_k``:
        ``L_k^-1 S_k L_k^-H`` with ``S_k`` the total covariance of ``G_hat``.
    line_var : ndarray, shape (F,)
        Variance of each line's contribution to the cost at the true parameters (used
        for the noise weighting; the total weighting takes it from the bootstrap).
    note : str
        Fallbacks or cautions.
    """

    key: str
    description: str
    dof: int
    chol: np.ndarray
    S_white: np.ndarray
    line_var: np.ndarray
    note: str = ""


def _select_outputs(frf: FRFData, outputs: Sequence[str] | None,
                    model: PlantModel) -> tuple[list[int], list[int], tuple[str, ...]]:
    """The fitted elements: their vec(G) rows in the FRF and in the model, and names.

    Every input of the FRF is fitted; ``outputs`` (default: every model output the FRF
    has) chooses the rows. Element ``(o, j)`` is at ``i_o + ny j`` in the FRF's vec(G) and
    at ``m_o + ny_model j`` in the model's.
    """
    if outputs is None:
        outputs = [o for o in frf.outputs if o in model.outputs]
        if not outputs:
            raise CubliError(
                f"the FRF has outputs {', '.join(frf.outputs)}; none is a model output "
                f"({', '.join(model.outputs)})"
            )
    outputs = list(outputs)
    if not outputs:
        raise CubliError("--outputs: no output given")
    for o in outputs:
        if o not in model.outputs:
            raise CubliError(f"--outputs: unknown output {o!r}; known: "
                             f"{', '.join(model.outputs)}")
        if o not in frf.outputs:
            raise CubliError(
                f"--outputs: {o!r} is not in the FRF; it has {', '.join(frf.outputs)}"
            )
    if len(set(outputs)) != len(outputs):
        raise CubliError("--outputs: output listed twice")
    if frf.nu != len(model.inputs):
        raise CubliError(f"the FRF has {frf.nu} input(s), the {model.name} model "
                         f"{len(model.inputs)}")
    cols = range(frf.nu) if frf.nu == 1 else [model.inputs.index(i) for i in frf.inputs]
    ny, nym = frf.ny, len(model.outputs)
    rows = [frf.outputs.index(o) + ny * j for j in range(frf.nu) for o in outputs]
    model_rows = [model.outputs.index(o) + nym * c for c in cols for o in outputs]
    labels = frf.vec_labels
    return rows, model_rows, tuple(labels[r] for r in rows)


def _f_variance(M: int) -> float:
    """Variance of ``|e|^2 / sigma_hat^2`` with ``e ~ CN(0, s^2)`` and ``sigma_hat^2`` a
    complex sample variance of ``M`` degrees of freedom: ``F(2, 2M)``."""
    d2 = 2.0 * M
    return d2**3 / ((d2 - 2.0) ** 2 * (d2 - 4.0))


def make_weighting(frf: FRFData, rows: Sequence[int], weight: str = "auto") -> Weighting:
    """Build the weighting of the cost for the vec(G) elements ``rows`` (module docstring).

    Raises
    ------
    CubliError
        Unknown weighting, too few realizations/periods for it, non-positive or
        non-finite variances.
    """
    if weight not in WEIGHTS:
        raise CubliError(f"--weight: unknown weighting {weight!r}; choose {', '.join(WEIGHTS)}")
    rows = list(rows)
    ny = len(rows)
    R, P = int(frf.realizations), int(frf.periods)
    M_t, M_n = R - 1, noise_dof(frf)
    note = ""
    key = weight
    if weight == "auto":
        key = "total" if ny == 1 else "noise"
        if key == "total" and M_t < 3:
            key = "noise"
            note = (
                f"total variances from R = {R} realizations have {M_t} degrees of freedom "
                "(need R >= 4); weighted with the noise variance instead"
            )
    S = frf.cov_total[:, rows][:, :, rows]
    S = 0.5 * (S + np.conj(np.swapaxes(S, 1, 2)))
    _check_variances(frf, rows)
    F = frf.f.size
    if key == "total":
        if M_t < 3:
            raise CubliError(
                f"--weight total: the total variances come from R = {R} realizations "
                f"({M_t} degrees of freedom); honest uncertainties need R >= 4. "
                "Use --weight noise"
            )
        sd = np.sqrt(frf.vec("var_total")[rows].T)  # (F, ny)
        chol = np.zeros((F, ny, ny), dtype=complex)
        chol[:, np.arange(ny), np.arange(ny)] = sd
        Sw = S / (sd[:, :, None] * sd[:, None, :])
        # per-line variance of sum_o |e_o|^2/var_o: F(2, 2M) terms with correlation |rho|^2
        rho2 = np.abs(Sw) ** 2
        rho2[:, np.arange(ny), np.arange(ny)] = 1.0
        line_var = _f_variance(M_t) * rho2.sum(axis=(1, 2))
        if ny == 1:
            desc = f"total variance (R - 1 = {M_t} degrees of freedom), as the paper"
        else:
            desc = (
                f"per-output total variances, diagonal (R - 1 = {M_t} degrees of freedom; "
                "the full total covariance is not usable as a weight)"
            )
        return Weighting(
            "total", desc, M_t, chol, Sw, line_var, note
        )
    # noise weighting
    if P < 2:
        raise CubliError(
            f"--weight noise: the FRF has P = {P} period(s) per realization, so no noise "
            "covariance; use --weight total"
        )
    # the noise covariance of a multi-input FRF is that of the equation errors of each
    # experiment (ny / nu outputs) carried through U^-1 (frf.mimo): its estimate needs
    # the degrees of freedom of an (ny / nu)-square covariance, not of the full one
    p_w = ny // max(1, int(frf.nu))
    if M_n < p_w + 2:
        raise CubliError(
            f"--weight noise: a {p_w} x {p_w} noise covariance from {M_n} degrees "
            f"of freedom is too poorly determined (need >= {p_w + 2}); fit fewer outputs"
        )
    C = frf.cov_noise[:, rows][:, :, rows]
    C = 0.5 * (C + np.conj(np.swapaxes(C, 1, 2)))
    d = np.sqrt(np.real(np.einsum("fii->fi", C)))  # (F, ny)
    Cn = C / (d[:, :, None] * d[:, None, :])  # correlation matrices
    bad = singular_noise_lines(frf, rows)
    if bad.size:
        k = bad[0]
        raise CubliError(
            f"--weight noise: the noise covariance of outputs "
            f"{', '.join(frf.vec_labels[r] for r in rows)} is singular at {frf.f[k]:g} Hz "
            f"(and {bad.size - 1} other line(s)); fit fewer outputs or use --weight total"
        )
    chol = np.linalg.cholesky(Cn) * d[:, :, None]
    Linv = np.linalg.inv(chol)
    Sw = Linv @ S @ np.conj(np.swapaxes(Linv, 1, 2))
    Sw = 0.5 * (Sw + np.conj(np.swapaxes(Sw, 1, 2)))
    line_var = _noise_line_var(Sw, ny, M_t)
    rec = frf.quality.get("transient_removal") if isinstance(frf.quality, dict) else None
    lpm = isinstance(rec, dict) and rec.get("method") == "lpm"
    src = "local polynomial:" if lpm else "R (P-1) ="
    desc = (
        f"full {ny} x {ny} noise covariance ({src} {M_n} degrees of freedom)"
        if ny > 1
        else f"noise variance ({src} {M_n} degrees of freedom)"
    )
    return Weighting("noise", desc, M_n, chol, Sw, line_var, note)


def singular_noise_lines(frf: FRFData, rows: Sequence[int]) -> np.ndarray:
    """Indices of the lines where the noise covariance of the vec(G) elements ``rows`` is
    singular (the criterion of the noise weighting: smallest eigenvalue of the correlation
    matrix below 1e-10 of the largest); empty without a noise covariance (P < 2)."""
    if int(frf.periods) < 2:
        return np.zeros(0, dtype=int)
    rows = list(rows)
    C = frf.cov_noise[:, rows][:, :, rows]
    C = 0.5 * (C + np.conj(np.swapaxes(C, 1, 2)))
    d = np.sqrt(np.real(np.einsum("fii->fi", C)))
    with np.errstate(divide="ignore", invalid="ignore"):
        ev = np.linalg.eigvalsh(C / (d[:, :, None] * d[:, None, :]))
    return np.flatnonzero(~(ev[:, 0] > 1e-10 * ev[:, -1]))


def _noise_line_var(Sw: np.ndarray, ny: int, M_t: int) -> np.ndarray:
    """Variance of each line's cost term under the noise weighting, from the whitened
    total covariances ``Sw`` (F, ny, ny) of ``M_t`` degrees of freedom."""
    # Var of e^H W e at the truth: tr((W Sigma)^2), estimated without bias from the
    # complex Wishart moments of S (M_t dof): E tr(X^2) = t2 + t1^2/M, E t1^2 = t1^2 + t2/M
    a = np.real(np.einsum("fij,fji->f", Sw, Sw))
    b = np.real(np.einsum("fii->f", Sw)) ** 2
    if M_t >= 2 and ny <= M_t:
        line_var = np.clip((a - b / M_t) / (1.0 - 1.0 / M_t**2), 0.0, None)
        line_var = line_var * (1.0 + 1.0 / M_t)  # plus the scatter of the plug-in E{V}
    elif M_t >= 1:
        # more elements than the total covariance has degrees of freedom (a MIMO FRF:
        # 24 elements, R - 1 = 3): its rank-M_t sample cannot give tr((W S)^2); take the
        # shape of the noise covariance (W^-1) and the level of the total one,
        # S = kappa W^-1 with kappa = tr(W S) / ny (E kappa^2 made unbiased), as the CRB
        kappa2 = (np.real(np.einsum("fii->f", Sw)) / ny) ** 2 / (1.0 + 1.0 / (ny * M_t))
        line_var = kappa2 * ny * (1.0 + 1.0 / M_t)
    else:
        line_var = a
    return line_var


def _check_variances(frf: FRFData, rows: Sequence[int]) -> None:
    """Refuse zero or non-finite total variances and non-finite FRF values."""
    labels = frf.vec_labels
    for name in ("var_total", "var_noise"):
        v = frf.vec(name)
        for r in rows:
            bad = np.flatnonzero(~(np.isfinite(v[r]) & (v[r] > 0)))
            if bad.size and name == "var_total":
                raise CubliError(
                    f"FRF {name} of {labels[r]} is zero or not finite at "
                    f"{frf.f[bad[0]]:g} Hz ({bad.size} line(s)): cannot weight the fit"
                )
    G = frf.vec("G")
    for r in rows:
        if not np.all(np.isfinite(G[r])):
            raise CubliError(f"FRF G of {labels[r]} has non-finite values")


def bootstrap_total_weighting(
    J: np.ndarray, S: np.ndarray, M: int, n_boot: int = 4000, seed: int = 0,
    plug_in: bool = True,
) -> tuple[np.ndarray, float, float]:
    """Covariance and cost statistics of a fit weighted by sample variances.

    The weights ``W_k = diag(S_hat_k)^-1`` and the FRF errors come from the same R
    realizations: ``e_k ~ CN(0, S_k)`` and ``S_hat_k = X^H X / M`` with ``M`` rows of
    ``X ~ CN(0, S_k)``, independent of ``e_k``. The estimate is a ratio of random sums
    over lines, for which first-order sample-ML factors (``M/(M-2)``) overstate the
    variance when a few lines dominate; this draws the linearised problem instead::

        delta = (sum Re J^H W J)^-1 sum Re J^H W e,    V = sum (e - J delta)^H W (e - J delta)

    with the plug-in ``M/(M-1) S_k`` as the truth: ``S_k`` is itself a sample covariance
    of ``M`` degrees of freedom, whose inverse overstates the information of line ``k``
    by ``E{sigma^2 / sigma_hat^2} = M/(M-1)`` on average; the factor makes the per-line
    information unbiased (``plug_in=False`` takes ``S`` as the exact truth). The cost is
    invariant to that factor.

    Parameters
    ----------
    J : ndarray, shape (F, ny, n), complex
        ``-dG/d eta`` of the fitted outputs.
    S : ndarray, shape (F, ny, ny), complex
        Covariance of ``G_hat`` at each line (``cov_total``).
    M : int
        Complex degrees of freedom of the sample variances (``R - 1``).
    n_boot : int
        Draws.
    seed : int
        Seed of the draws.
    plug_in : bool
        ``S`` is an estimate with ``M`` degrees of freedom (scale it by ``M/(M-1)``).

    Returns
    -------
    cov : ndarray (n, n)
        Covariance of the estimate.
    expected_cost, cost_std : float
        Mean and standard deviation of the cost at the optimum.
    """
    rng = np.random.default_rng(seed)
    F, ny, n = J.shape
    S = 0.5 * (S + np.conj(np.swapaxes(S, 1, 2)))
    if plug_in:
        S = S * (M / (M - 1.0))
    lam, vec = np.linalg.eigh(S)
    root = vec * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]  # S = root root^H
    chunk = max(1, min(n_boot, 2_000_000 // max(1, F * ny * (M + 1))))
    deltas, costs = [], []
    done = 0
    while done < n_boot:
        b = min(chunk, n_boot - done)
        Z = (rng.standard_normal((b, F, M + 1, ny))
             + 1j * rng.standard_normal((b, F, M + 1, ny))) / math.sqrt(2.0)
        X = np.einsum("fij,bfmj->bfmi", root, Z)  # rows ~ CN(0, S_k)
        e = X[:, :, 0, :]  # (b, F, ny)
        w = 1.0 / (np.sum(np.abs(X[:, :, 1:, :]) ** 2, axis=2) / M)  # (b, F, ny)
        A = np.real(np.einsum("foa,zfo,foc->zac", np.conj(J), w, J))
        g = np.real(np.einsum("foa,zfo,zfo->za", np.conj(J), w, e))
        d = np.linalg.solve(A, g[..., None])[..., 0]
        r = e - np.einsum("foa,za->zfo", J, d)
        costs.append(np.sum(w * np.abs(r) ** 2, axis=(1, 2)))
        deltas.append(d)
        done += b
    D = np.concatenate(deltas)
    V = np.concatenate(costs)
    return np.cov(D.T).reshape(n, n), float(V.mean()), float(V.std(ddof=1))
