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
* Noise covariance from the covariances ``C_e^[r]`` of each experiment's mean spectra
  (experiments are independent) through the same inverse: ``B_re = kron(H^[r][e, :]^T,
  M)`` with ``H^[r] = Q^[r] U_R^-1`` (about ``(U^[r])^-1``), ``cov_noise = sum_r sum_e
  B_re C_e^[r] B_re^H / R^2``.

Two estimates of the mean spectra and their ``C_e^[r]``:

* the local polynomial method of each experiment's whole record (:func:`mimo_lpm`, the
  default ``transient="lpm"``): the MIMO robust LPM (Pintelon, Vandersteen, Schoukens,
  Rolain, MSSP 25(8), 2011, as Pintelon & Schoukens ch. 7): the transient and the leakage
  of non-periodic components are removed at each line and ``C_e^[r]`` comes from the
  residuals at the neighbour bins, with the FRF transported to the line
  (:func:`frf_at_bins`);
* the period means and eq. (27)'s period scatter, ``C_e^[r] = sum_p (Z_e^[r,p] -
  Z_e^[r]) (...)^H / (P (P - 1))`` (:func:`mimo_frf_from_spectra`, ``transient="skip"``),
  which assumes independent periods: in closed loop the non-periodic wander of a slow
  mode (the wheels) correlates them, and it overstates the noise there.

vec is column-major: element (i, j) of G at ``i + ny j``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.frf.data import FRFData
from cubli_sysid.frf.lpm import LPM_DEGREE, LPMSpectra, lpm_setup, transient_summary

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
) -> FRFData:
    """The robust MIMO FRF (module docstring) from period spectra, with the noise
    covariance of eq. (27) (independent periods: ``transient="skip"``).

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
        number of ``U^[r]`` over realizations), ``cond_U_R`` (of ``U_R``) and warnings.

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
    R, E, P, nz, F = Z.shape
    _check_shapes(nz, E, inputs, outputs)
    if P < 2:
        raise CubliError(f"{P} period per experiment: the noise covariance needs at least 2 "
                         "periods (too few periods)")
    Zm = Z.mean(axis=2)  # (R, E, nz, F)
    dp = Z - Zm[:, :, None]
    C = np.einsum("repaf,repbf->refab", dp, np.conj(dp)) / (P * (P - 1))  # eq. (27)
    return _mimo_frf(Zm, C, fs, N, lines, inputs, outputs, reference, dict(quality or {}),
                     periods=P)


def lpm_experiments(x: np.ndarray, N: int, lines: np.ndarray, total_periods: int,
                    degree: int = LPM_DEGREE, half_width: int | None = None,
                    G: np.ndarray | None = None) -> list[list[LPMSpectra]]:
    """The local polynomial method of every experiment's whole record
    (:mod:`cubli_sysid.frf.lpm`), optionally with the FRF transported to each excited line.

    Parameters
    ----------
    x : ndarray (R, E, nz, L)
        The signals of every experiment (the nu inputs first), at least
        ``total_periods N`` samples from the first sample of its first (transient) period.
    N : int
        Samples per period.
    lines : ndarray of int (F,)
        Excited bins of one period.
    total_periods : int
        Periods of each record used, transient periods included.
    degree, half_width : int
        Of the local polynomial (:func:`cubli_sysid.frf.lpm.lpm_setup`).
    G : ndarray (F, ny, nu), complex, optional
        An estimate of the FRF at the excited lines. Given, the outputs at the neighbour
        bins of line k are first moved to line k's FRF, ``Y(b) - (G(b) - G(k)) U(b)``
        with ``G(b)`` interpolated between the lines (:func:`frf_at_bins`), before the
        polynomial fit (see :func:`mimo_lpm`).

    Returns
    -------
    list of list of LPMSpectra
        ``[r][e]``: transient-corrected period-mean spectra (nz, F) and their noise
        covariance (F, nz, nz), not aligned.
    """
    setup = lpm_setup(lines, N, total_periods, degree, half_width)
    Xc, Xn = setup.bins(np.asarray(x, dtype=float))  # (R, E, nz, F), (R, E, nz, F, 2n)
    if G is not None:
        nu = G.shape[2]
        dG = frf_at_bins(G, lines, setup.idx / float(total_periods)) - G[:, :, :, None]
        Xn = Xn.copy()
        Xn[:, :, nu:] -= np.einsum("fijb,rejfb->reifb", dG, Xn[:, :, :nu])
    return [[setup.solve(Xc[r, e], Xn[r, e]) for e in range(Xc.shape[1])]
            for r in range(Xc.shape[0])]


def frf_at_bins(G: np.ndarray, lines: np.ndarray, k: np.ndarray) -> np.ndarray:
    """The FRF between the excited lines: ``k G(k)`` interpolated by the parabola through
    the three nearest lines (exact for ``a/k + b + c k``: an integrator, a constant and a
    differentiator; the neighbour bins of a line lie within one line of it).

    Parameters
    ----------
    G : ndarray (F, ny, nu), complex
        At the excited bins ``lines``.
    lines : ndarray of int (F,)
        Excited bins of one period.
    k : ndarray (F, B)
        Where (in bins of one period, fractional) to evaluate, row i near line i.

    Returns
    -------
    ndarray (F, ny, nu, B), complex
        With fewer than 3 lines the parabola drops to a line (2) or a constant (1).
    """
    lines = np.asarray(lines, dtype=float)
    F = lines.size
    m = min(F, 3)
    start = np.clip(np.arange(F) - m // 2, 0, F - m)  # nodes start .. start + m - 1
    nodes = start[:, None] + np.arange(m)[None, :]  # (F, m)
    xn = lines[nodes]  # (F, m)
    w = np.ones(k.shape + (m,))  # Lagrange weights (F, B, m)
    for j in range(m):
        for i in range(m):
            if i != j:
                w[..., j] *= (k - xn[:, None, i]) / (xn[:, None, j] - xn[:, None, i])
    kG = (lines[:, None, None] * G)[nodes]  # (F, m, ny, nu)
    return np.einsum("fbm,fmij->fijb", w, kG) / k[:, None, None, :]


def mimo_frf_from_lpm(
    spectra: Sequence[Sequence[LPMSpectra]],
    fs: float,
    N: int,
    lines: np.ndarray,
    inputs: Sequence[str],
    outputs: Sequence[str],
    reference: np.ndarray | None = None,
    quality: dict | None = None,
    periods: int = 2,
    transient_periods: int = 0,
) -> FRFData:
    """The robust MIMO FRF (module docstring) from the local polynomial method of every
    experiment (:func:`lpm_experiments`), the MIMO robust LPM of Pintelon, Vandersteen,
    Schoukens and Rolain (MSSP 25(8), 2011).

    The transient-corrected spectra take the place of the period means, and their LPM
    noise covariance ``C_V (1 + q_0)`` the place of eq. (27)'s period scatter; everything
    else (alignment, ``G``, the total covariance from the realization scatter, the
    propagation through ``H^[r]``) is as :func:`mimo_frf_from_spectra`.

    Parameters
    ----------
    spectra : sequence (R) of sequence (E) of LPMSpectra
        Signals inputs first, then outputs.
    fs, N, lines, inputs, outputs, reference, quality
        As :func:`mimo_frf_from_spectra`.
    periods : int
        Periods of each record the LPM analysed, transient periods included
        (``FRFData.periods``).
    transient_periods : int
        Of the design (recorded in ``quality["transient_removal"]``).

    Returns
    -------
    FRFData
        As :func:`mimo_frf_from_spectra`; ``periods`` is the periods each record used
        (transient included), ``quality["transient_removal"]`` the method, the transient
        level per signal and the noise degrees of freedom ``R E dof``
        (:func:`cubli_sysid.frf.lpm.transient_summary` over all experiments).
    """
    if not spectra or not spectra[0]:
        raise CubliError("no experiments to estimate from")
    Zm = np.array([[s.Z for s in row] for row in spectra])  # (R, E, nz, F)
    C = np.array([[s.C for s in row] for row in spectra])  # (R, E, F, nz, nz)
    R, E, nz, F = Zm.shape
    _check_shapes(nz, E, inputs, outputs)
    q = dict(quality or {})
    q["transient_removal"] = transient_summary(
        [s for row in spectra for s in row], (*inputs, *outputs), method="lpm",
        periods=int(periods), transient_periods=int(transient_periods))
    return _mimo_frf(Zm, C, fs, N, lines, inputs, outputs, reference, q,
                     periods=int(periods))


def mimo_lpm(
    x: np.ndarray,
    fs: float,
    N: int,
    lines: np.ndarray,
    inputs: Sequence[str],
    outputs: Sequence[str],
    reference: np.ndarray | None = None,
    quality: dict | None = None,
    dropped_periods: int = 0,
    degree: int = LPM_DEGREE,
    half_width: int | None = None,
    transport: bool = True,
) -> FRFData:
    """The MIMO FRF by the local polynomial method from the experiments' time records.

    The LPM estimates the noise covariance of the spectra at line k from the neighbour
    bins, assuming it is the same there. In closed loop it is not where the FRF changes
    quickly: the currents carry the feedback of the sensor noise, so the outputs' noise
    holds ``G(b) N_U(b)``, and with ``M = [-G(k), I]`` the neighbours leave
    ``(G(b) - G(k)) N_U(b)``, which can exceed the output noise itself (the wheel rates,
    nearly integrators, at the low lines: var_noise 2 to 7 times the scatter of G).
    With ``transport`` (default) a first LPM gives G; the outputs at the neighbour bins are
    then moved to line k's FRF, ``Y(b) - (G(b) - G(k)) U(b)`` (:func:`frf_at_bins`), and
    the LPM is repeated: its residuals are then those of the equation error at line k.

    Parameters
    ----------
    x : ndarray (R, E, nz, L)
        See :func:`lpm_experiments`; the whole record is analysed, ``L // N`` periods.
    fs, N, lines, inputs, outputs, reference, quality
        As :func:`mimo_frf_from_spectra`.
    dropped_periods : int
        Transient periods of the design dropped before ``x`` (recorded as
        ``quality["transient_removal"]["dropped_transient_periods"]``; its
        ``transient_periods``, those in the analysed record, is 0).
    degree, half_width : int
        Of the local polynomial.
    transport : bool
        Move the neighbour bins to each line's FRF (above).

    Returns
    -------
    FRFData
        As :func:`mimo_frf_from_lpm`; ``quality["transient_removal"]["transport"]`` says
        whether the FRF was transported.
    """
    x = np.asarray(x, dtype=float)
    Ptot = x.shape[-1] // int(N)
    x = x[..., :Ptot * int(N)]

    def run(G: np.ndarray | None, q: dict | None) -> FRFData:
        sp = lpm_experiments(x, N, lines, Ptot, degree, half_width, G=G)
        return mimo_frf_from_lpm(sp, fs, N, lines, inputs, outputs, reference=reference,
                                 quality=q, periods=Ptot, transient_periods=0)

    frf = run(None, None if transport else quality)
    if transport:
        frf = run(np.transpose(frf.G, (2, 0, 1)), quality)
    frf.quality["transient_removal"]["transport"] = bool(transport)
    frf.quality["transient_removal"]["dropped_transient_periods"] = int(dropped_periods)
    return frf


def _check_shapes(nz: int, E: int, inputs: Sequence[str], outputs: Sequence[str]) -> None:
    nu, ny = len(tuple(inputs)), len(tuple(outputs))
    if nu + ny != nz or E != nu:
        raise CubliError(f"spectra of {nz} signals in {E} experiments for {nu} inputs and "
                         f"{ny} outputs (need nu + ny signals and nu experiments)")


def _mimo_frf(Zm: np.ndarray, C: np.ndarray, fs: float, N: int, lines: np.ndarray,
              inputs: Sequence[str], outputs: Sequence[str], reference: np.ndarray | None,
              q: dict, periods: int) -> FRFData:
    """The estimator of the module docstring from the mean spectra of every experiment
    ``Zm`` (R, E, nz, F) and their noise covariances ``C`` (R, E, F, nz, nz)."""
    inputs, outputs = tuple(inputs), tuple(outputs)
    R, E, nz, F = Zm.shape
    nu, ny = len(inputs), len(outputs)
    lines = np.asarray(lines, dtype=np.int64)
    f = lines * (fs / N)
    warn_list = list(q.get("warnings", []))
    Zr = np.transpose(Zm, (0, 3, 2, 1))  # (R, F, nz, E)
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
    cov_n, C_n = _noise(C, Q, M, Uinv)
    var_n = np.real(np.diagonal(cov_n, axis1=1, axis2=2)).reshape(F, nu, ny)
    var_t = np.real(np.diagonal(cov_t, axis1=1, axis2=2)).reshape(F, nu, ny)
    q["cond_U"] = np.max(cond_r, axis=0).tolist()
    q["cond_U_R"] = cond_R.tolist()
    q["warnings"] = warn_list
    return FRFData(
        fs=float(fs), samples_per_period=int(N), realizations=int(R), periods=int(periods),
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


def _propagate(C: np.ndarray, H: np.ndarray, M: np.ndarray, R: int) -> np.ndarray:
    """``sum_r sum_e B_re C_e^[r] B_re^H / R^2`` (F, n, n) for C (R, E, F, nz, nz)."""
    E, F = C.shape[1], C.shape[2]
    n = M.shape[1] * H.shape[-1]
    cov = np.zeros((F, n, n), dtype=complex)
    for e in range(E):  # experiments are independent: sum their contributions
        B = _kron_rows(H[:, :, e, :], M[None])  # (R, F, n, nz)
        cov += np.einsum("rfia,rfab,rfjb->fij", B, C[:, e], np.conj(B))
    return cov / R**2


def _noise(C: np.ndarray, Q: np.ndarray, M: np.ndarray,
           Uinv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise covariances from the covariances ``C`` (R, E, F, nz, nz) of every
    experiment's mean spectra: of vec G (F, n, n) through ``H^[r] = Q^[r] U_R^-1`` and of
    the aligned columns of Z_R (F, E, nz, nz)."""
    R = C.shape[0]
    cov = _propagate(C, Q @ Uinv, M, R)
    Cz = np.einsum("refx,refab->fxab", np.abs(np.swapaxes(Q, 1, 2)) ** 2, C) / R**2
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
