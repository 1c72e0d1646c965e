"""The robust MIMO FRF of orthogonal multisine experiments, with its covariances.

Pintelon & Schoukens, *System Identification: A Frequency Domain Approach* (2nd ed.),
ch. 2 and 4 (MIMO, nonlinear distortions). Realization ``r`` of a design for ``nu``
inputs is played in ``E = nu`` experiments; at each excited line, with ``X^[r,e,p]`` the
DFT of period ``p`` (amplitude scaling of :func:`~cubli_sysid.frf.estimator.period_spectra`):

* ``Z^[r]`` (nz x E, ``nz = nu + ny``, inputs first): the period means, column ``e`` being
  experiment ``e``; ``U^[r]``, ``Y^[r]`` its input and output rows.
* Reference alignment: ``Q^[r] = (R^[r])^-1 Rbar``, with ``R^[r]`` (nu x E) the period-mean
  spectra of the logged references (else of the measured inputs) and
  ``Rbar = diag(a) W`` (``a_i`` the rms over realizations and experiments of reference
  ``i``, ``W`` the E-point DFT matrix). The aligned ``Z_al^[r] = Z^[r] Q^[r]`` estimate
  the same closed-loop responses to the fixed ``Rbar`` in every realization (for one
  input, ``Q = exp(-j angle R)``, the alignment of eq. 26).
* ``Z_R = mean_r Z_al^[r]`` and ``G = Y_R U_R^-1``: the ratio of the aligned means over
  realizations, consistent in closed loop as the realizations grow (eq. 26 for nu inputs).
* ``G^[r] = Y^[r] (U^[r])^-1`` of each realization (alignment does not change it).
* Total covariance from the realization scatter: ``dG^[r] = M (Z_al^[r] - Z_R) U_R^-1``
  with ``M = [-G, I]`` (first order), ``cov_total = sum_r vec dG^[r] vec dG^[r]^H /
  (R (R - 1))``.
* Noise covariance from the period scatter through the same inverse: ``C_e^[r] = sum_p
  (Z_e^[r,p] - Z_e^[r]) (...)^H / (P (P - 1))`` of each experiment (experiments are
  independent), ``B_re = kron(H^[r][e, :]^T, M)`` with ``H^[r] = Q^[r] U_R^-1`` (about
  ``(U^[r])^-1``), ``cov_noise = sum_r sum_e B_re C_e^[r] B_re^H / R^2``; by default
  rescaled for the plant's transient, which correlates neighbouring periods in closed
  loop (:func:`period_mean_weights`, :func:`_noise`).

vec is column-major: element (i, j) of G at ``i + ny j``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.frf.data import FRFData

#: Condition number of U above which :func:`mimo_frf_from_spectra` refuses a line.
COND_REFUSE = 1e6


#: Condition number of U above which a warning names the lines.
COND_WARN = 100.0


def dft_matrix(n: int) -> np.ndarray:
    """``W[i, e] = exp(2 pi j i e / n)`` (n x n), ``W W^H = n I``."""
    k = np.arange(n)
    return np.exp(2j * np.pi * np.outer(k, k) / n)


def alignment(Rk: np.ndarray) -> np.ndarray:
    """``Q^[r] = (R^[r])^-1 Rbar`` for reference spectra ``Rk`` (R, F, nu, E).

    ``Rbar = diag(a) W`` with ``a_i`` the rms of row ``i`` of ``Rk`` over realizations and
    experiments at each line, ``W`` the DFT matrix. Returns (R, F, E, E).
    """
    R, F, nu, E = Rk.shape
    if nu != E:
        raise CubliError(f"{nu} references but {E} experiments per realization: an "
                         "orthogonal multi-input experiment has one experiment per input")
    a = np.sqrt(np.mean(np.abs(Rk) ** 2, axis=(0, 3)))  # (F, nu)
    Rbar = a[:, :, None] * dft_matrix(E)[None]  # (F, nu, E)
    return np.linalg.solve(Rk, np.broadcast_to(Rbar, Rk.shape))


def condition_numbers(U: np.ndarray) -> np.ndarray:
    """2-norm condition numbers of the input matrices U (..., nu, E)."""
    return np.linalg.cond(U)


def _check_condition(cond: np.ndarray, f: np.ndarray, warnings_out: list[str]) -> None:
    """Refuse lines where U is (numerically) singular, warn where it is ill conditioned."""
    worst = np.max(cond, axis=0) if cond.ndim > 1 else cond  # (F,)
    bad = np.flatnonzero(~(worst < COND_REFUSE))
    if bad.size:
        k = int(bad[0])
        raise CubliError(
            f"the input spectra matrix U is singular at {f[k]:g} Hz (condition number "
            f"{worst[k]:.3g}, and {bad.size - 1} more line(s)): the experiments do not "
            "excite every input independently there (is it an orthogonal multi-input "
            "design, are all references and inputs logged?)")
    warn = np.flatnonzero(worst > COND_WARN)
    if warn.size:
        k = int(warn[np.argmax(worst[warn])])
        warnings_out.append(
            f"the input spectra matrix U is ill conditioned at {warn.size} line(s), worst "
            f"{worst[k]:.3g} at {f[k]:g} Hz (first at {f[warn[0]]:g} Hz): the FRF is "
            "uncertain there")


def _kron_rows(h: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``kron(h[:, None], M)`` over leading axes: h (..., nu), M (..., ny, nz) ->
    (..., nu ny, nz) (row ``i + ny j`` is ``h_j M_i``, the column-major vec)."""
    out = h[..., :, None, None] * M[..., None, :, :]
    return out.reshape(*out.shape[:-3], out.shape[-3] * out.shape[-2], out.shape[-1])


def mimo_frf_from_spectra(
    Z: np.ndarray,
    fs: float,
    N: int,
    lines: np.ndarray,
    inputs: Sequence[str],
    outputs: Sequence[str],
    reference: np.ndarray | None = None,
    quality: dict | None = None,
    noise_lag: int = 1,
) -> FRFData:
    """The robust MIMO FRF (module docstring) from period spectra.

    Parameters
    ----------
    Z : ndarray (R, E, P, nu + ny, F), complex
        Period spectra of realization r, experiment e, period p; the nu inputs first, then
        the ny outputs. ``E = nu``.
    fs : float
        Sample rate [Hz].
    N : int
        Samples per period.
    lines : ndarray of int (F,)
        DFT bins.
    inputs, outputs : sequence of str
        Names (nu and ny).
    reference : ndarray (R, E, nu, F), complex, optional
        Period-mean spectra of the logged references; default the measured inputs'
        period means (alignment with the inputs themselves).
    quality : dict, optional
        Copied into the result; it gains ``cond_U`` (per line, the largest condition
        number of ``U^[r]`` over realizations), ``cond_U_R`` (of ``U_R``), ``noise_lag``
        and warnings.
    noise_lag : {1, 0}
        1 (default, with at least 3 periods): the covariance of each period mean allows
        errors correlated between neighbouring periods (:func:`period_mean_weights`),
        which a closed loop around a plant with slow modes (the wheels) produces; 0, or
        fewer than 3 periods: independent periods, eq. (27).

    Returns
    -------
    FRFData
        ``G`` (ny, nu, F), variances and vec covariances, ``U_R`` (nu, nu, F) and ``Y_R``
        (ny, nu, F) (column e: aligned experiment e), ``G_realizations``,
        ``spectra_cov_noise`` / ``spectra_cov_total`` (F, E, nz, nz) of the columns of
        ``Z_R``.

    Raises
    ------
    CubliError
        Fewer than 2 periods, inputs that do not match the spectra, or a line where U is
        singular (condition number above :data:`COND_REFUSE`).
    """
    Z = np.asarray(Z, dtype=complex)
    inputs, outputs = tuple(inputs), tuple(outputs)
    R, E, P, nz, F = Z.shape
    nu, ny = len(inputs), len(outputs)
    if nu + ny != nz or E != nu:
        raise CubliError(f"spectra of {nz} signals in {E} experiments for {nu} inputs and "
                         f"{ny} outputs (need nu + ny signals and nu experiments)")
    if P < 2:
        raise CubliError(f"{P} period per experiment: the noise covariance needs at least 2 "
                         "periods (too few periods)")
    lines = np.asarray(lines, dtype=np.int64)
    f = lines * (fs / N)
    q = dict(quality or {})
    warn_list = list(q.get("warnings", []))
    Zr = np.moveaxis(Z.mean(axis=2), -1, 1)  # (R, F, E, nz)
    Zr = np.swapaxes(Zr, -1, -2)  # (R, F, nz, E)
    Rk = Zr[:, :, :nu] if reference is None else np.transpose(
        np.asarray(reference, dtype=complex), (0, 3, 2, 1))  # (R, F, nu, E)
    cond_r = condition_numbers(Zr[:, :, :nu])  # (R, F)
    _check_condition(cond_r, f, warn_list)
    _check_condition(condition_numbers(Rk), f, [])
    Q = alignment(Rk)  # (R, F, E, E)
    Zal = Zr @ Q  # (R, F, nz, E)
    ZR = Zal.mean(axis=0)  # (F, nz, E)
    U_R, Y_R = ZR[:, :nu], ZR[:, nu:]
    cond_R = condition_numbers(U_R)
    _check_condition(cond_R, f, warn_list)
    Uinv = np.linalg.inv(U_R)  # (F, E, nu)
    G = Y_R @ Uinv  # (F, ny, nu)
    M = np.concatenate([-G, np.broadcast_to(np.eye(ny), (F, ny, ny))], axis=2)  # (F, ny, nz)
    G_r = Zr[:, :, nu:] @ np.linalg.inv(Zr[:, :, :nu])  # (R, F, ny, nu)

    def vec(A: np.ndarray) -> np.ndarray:  # (..., ny, nu) -> (..., ny nu), column-major
        return np.swapaxes(A, -1, -2).reshape(*A.shape[:-2], -1)

    cov_t, C_t = _total(Zal, ZR, M, Uinv, vec)
    lag = int(noise_lag) if P >= 3 else 0
    cov_n, C_n = _noise(Z, Q, M, Uinv, lag)
    var_n = np.real(np.diagonal(cov_n, axis1=1, axis2=2)).reshape(F, nu, ny)
    var_t = np.real(np.diagonal(cov_t, axis1=1, axis2=2)).reshape(F, nu, ny)
    q["noise_lag"] = lag
    q["cond_U"] = np.max(cond_r, axis=0).tolist()
    q["cond_U_R"] = cond_R.tolist()
    q["warnings"] = warn_list
    return FRFData(
        fs=float(fs), samples_per_period=int(N), realizations=int(R), periods=int(P),
        outputs=outputs, lines=lines, f=f, G=np.transpose(G, (1, 2, 0)),
        var_total=np.transpose(var_t, (2, 1, 0)), var_noise=np.transpose(var_n, (2, 1, 0)),
        cov_total=cov_t, cov_noise=cov_n, U_R=np.transpose(U_R, (1, 2, 0)),
        Y_R=np.transpose(Y_R, (1, 2, 0)), G_realizations=np.transpose(G_r, (0, 2, 3, 1)),
        inputs=inputs, quality=q, spectra_cov_noise=C_n, spectra_cov_total=C_t,
    )


def _total(Zal: np.ndarray, ZR: np.ndarray, M: np.ndarray, Uinv: np.ndarray,
           vec) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """Total covariances from the realization scatter: of vec G (F, n, n) and of the
    columns of Z_R (F, E, nz, nz); NaN with a single realization."""
    R, F, nz, E = Zal.shape
    ny = M.shape[1]
    nu = Uinv.shape[2]
    if R < 2:
        return (np.full((F, ny * nu, ny * nu), np.nan + 0j),
                np.full((F, E, nz, nz), np.nan + 0j))
    dZ = Zal - ZR  # (R, F, nz, E)
    dv = vec(M @ dZ @ Uinv)  # (R, F, n)
    cov = np.einsum("rfa,rfb->fab", dv, np.conj(dv)) / (R * (R - 1))
    C = np.einsum("rfae,rfbe->feab", dZ, np.conj(dZ)) / (R * (R - 1))
    return cov, C


def period_mean_weights(P: int, lag: int = 1) -> tuple[float, float]:
    """Weights ``(alpha, beta)`` of ``C = alpha S0 + beta (S1 + S1^H)``, an unbiased
    estimate of the covariance of the mean of P periods.

    ``S0 = sum_p d_p d_p^H`` and ``S1 = sum_{p<P} d_p d_{p+1}^H`` with ``d_p`` the
    deviation of period p from the mean. ``lag = 0`` assumes independent periods and
    gives ``(1 / (P (P - 1)), 0)``, eq. (27). ``lag = 1`` allows period errors correlated
    with the next period's (any ``Gamma_0 = cov(d_p)``, ``Gamma_1 = cov(d_p, d_p+1)``,
    nothing beyond): the closed-loop noise makes the open-loop plant's state at each period
    boundary random, and its transient ``T_p = H (x_p - x_p+1)`` is such an error. It
    telescopes in the mean (variance ``~ 1/P^2``), while eq. (27) counts it as independent
    (``~ (P + 1)/P^2``). Needs ``P >= 3``.
    """
    if lag == 0 or P < 3:
        if lag and P < 3:
            raise CubliError(f"the lag-1 noise covariance needs at least 3 periods, got {P}")
        return 1.0 / (P * (P - 1)), 0.0
    Cm = np.eye(P) - 1.0 / P
    L = np.eye(P, k=1)

    def moments(S: np.ndarray) -> tuple[float, float, float]:
        M = Cm @ S @ Cm
        return float(np.trace(M)), float(2 * np.sum(np.diag(M, k=1))), float(np.sum(S)) / P**2

    g0, g1 = moments(np.eye(P)), moments(L + L.T)  # the Gamma_0 and Gamma_1 + Gamma_1^H parts
    A = np.array([[g0[0], g0[1]], [g1[0], g1[1]]])
    alpha, beta = np.linalg.solve(A, [g0[2], g1[2]])
    return float(alpha), float(beta)


#: Lines on each side of a line over which the lag-1 correction of the noise covariance is
#: averaged (:func:`_noise`).
NOISE_SMOOTHING = 3


def _window_sum(v: np.ndarray, w: int) -> np.ndarray:
    """Sums of ``v`` (F, ...) over the lines ``k - w .. k + w`` (cut at the ends)."""
    c = np.concatenate([np.zeros((1,) + v.shape[1:]), np.cumsum(v, axis=0)])
    k = np.arange(v.shape[0])
    return c[np.minimum(k + w + 1, v.shape[0])] - c[np.maximum(k - w, 0)]


def _propagate(C: np.ndarray, H: np.ndarray, M: np.ndarray, R: int) -> np.ndarray:
    """``sum_r sum_e B_re C_e^[r] B_re^H / R^2`` (F, n, n) for C (R, E, F, nz, nz)."""
    E, F = C.shape[1], C.shape[2]
    n = M.shape[1] * H.shape[-1]
    cov = np.zeros((F, n, n), dtype=complex)
    for e in range(E):  # experiments are independent: sum their contributions
        B = _kron_rows(H[:, :, e, :], M[None])  # (R, F, n, nz)
        cov += np.einsum("rfia,rfab,rfjb->fij", B, C[:, e], np.conj(B))
    return cov / R**2


def _noise(Z: np.ndarray, Q: np.ndarray, M: np.ndarray, Uinv: np.ndarray,
           lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Noise covariances from the period scatter: of vec G (F, n, n) through
    ``H^[r] = Q^[r] U_R^-1`` and of the aligned columns of Z_R (F, E, nz, nz).

    ``lag = 1``: the covariance of vec G of eq. (27)'s independent periods is rescaled,
    element by element, by ``c = sum_W v_1 / sum_W v_0``: the ratio of the lag-1 estimate
    (:func:`period_mean_weights`) to eq. (27)'s, both of the element's variance, summed
    over the ``2 NOISE_SMOOTHING + 1`` lines around each line (the lag-1 estimate alone
    is unbiased but noisy, and can be negative) and clipped to the range an MA(1) error
    allows, ``[1/(P+1), (2P-1)/(P-1)]``. The Z columns' covariance stays eq. (27)'s.
    """
    R, E, P, nz, F = Z.shape
    dp = Z - Z.mean(axis=2, keepdims=True)
    S0 = np.einsum("repaf,repbf->refab", dp, np.conj(dp))  # (R, E, F, nz, nz)
    C0 = S0 / (P * (P - 1))  # eq. (27): covariance of each period mean
    H = Q @ Uinv  # (R, F, E, nu)
    cov = _propagate(C0, H, M, R)
    Cz = np.einsum("refx,refab->fxab", np.abs(np.swapaxes(Q, 1, 2)) ** 2, C0) / R**2
    if lag:
        alpha, beta = period_mean_weights(P, 1)
        S1 = np.einsum("repaf,repbf->refab", dp[:, :, :-1], np.conj(dp[:, :, 1:]))
        C1 = alpha * S0 + beta * (S1 + np.conj(np.swapaxes(S1, -1, -2)))
        v1 = np.real(np.diagonal(_propagate(C1, H, M, R), axis1=1, axis2=2))  # (F, n)
        v0 = np.real(np.diagonal(cov, axis1=1, axis2=2))
        smooth = [_window_sum(v, NOISE_SMOOTHING) for v in (v1, v0)]
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.clip(smooth[0] / smooth[1], 1.0 / (P + 1), (2 * P - 1) / (P - 1))
        c = np.sqrt(np.where(np.isfinite(c), c, 1.0))
        cov = cov * c[:, :, None] * c[:, None, :]
    return cov, Cz


def mimo_summary(frf: FRFData) -> dict:
    """Medians over the lines, per input and output: SNR and total over noise [dB].

    Returns
    -------
    dict
        ``{"lines", "f_min", "f_max", "realizations", "periods", "inputs": {input:
        {"total_over_noise_db": median over outputs and lines, "outputs": {output:
        {"snr_db", "snr_noise_db", "total_over_noise_db"}}}}, "outputs": {"output/input":
        the same}, "cond_U_max"}``; with detection data also ``"detection"``
        (:meth:`DetectionData.summary`).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ton = 10 * np.log10(frf.var_total / frf.var_noise)
        snr_n = 10 * np.log10(np.abs(frf.G) ** 2 / frf.var_noise)
    snr = frf.snr_db
    ins = {}
    for j, name in enumerate(frf.inputs):
        outs = {o: {"snr_db": float(np.nanmedian(snr[i, j])),
                    "snr_noise_db": float(np.nanmedian(snr_n[i, j])),
                    "total_over_noise_db": float(np.nanmedian(ton[i, j]))}
                for i, o in enumerate(frf.outputs)}
        ins[name] = {"total_over_noise_db": float(np.nanmedian(ton[:, j])), "outputs": outs}
    res = {"lines": int(frf.lines.size), "f_min": float(frf.f.min()),
           "f_max": float(frf.f.max()), "realizations": frf.realizations,
           "periods": frf.periods, "inputs": ins,
           "outputs": {f"{o}/{name}": v for name, d in ins.items()
                       for o, v in d["outputs"].items()}}
    cond = frf.quality.get("cond_U")
    if cond is not None:
        res["cond_U_max"] = float(np.max(cond))
    if frf.detection is not None:
        res["detection"] = frf.detection.summary()
    return res
