"""Nonparametric FRF with noise and total (co)variances (paper eqs. 26-30)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.frf.data import OUTPUTS_DEFAULT, DetectionData, FRFData
from cubli_sysid.frf.lpm import LPM_DEGREE, LPMSetup, LPMSpectra, lpm_setup, transient_summary

#: Transient handling of :func:`estimate_frf`: ``"lpm"`` (robust local polynomial method
#: on the whole record, transient periods included; :mod:`cubli_sysid.frf.lpm`) or
#: ``"skip"`` (drop the transient periods, eqs. 26-30 on the rest).
TRANSIENT: tuple[str, ...] = ("lpm", "skip")


def detection_from_spectra(X: np.ndarray, fs: float, N: int, lines: np.ndarray,
                           signals: Sequence[str]) -> DetectionData:
    """Power and noise variance of the period mean at detection lines.

    Parameters
    ----------
    X : ndarray, shape (R, P, nz, D), complex
        Period spectra at the detection lines (as from :func:`period_spectra`; no phase
        alignment is needed, both statistics are phase invariant per realization).
    fs : float
        Sample rate [Hz].
    N : int
        Samples per period.
    lines : ndarray of int, shape (D,)
        Detection bins.
    signals : sequence of str
        Names of the nz rows (input first, then outputs).

    Returns
    -------
    DetectionData
    """
    X = np.asarray(X, dtype=complex)
    R, P, nz, D = X.shape
    if P < 2:
        raise CubliError(f"{P} period per realization: the detection-line noise variance "
                         "needs at least 2 periods (too few periods)")
    Xr = X.mean(axis=1)  # (R, nz, D)
    power = np.mean(np.abs(Xr) ** 2, axis=0)
    noise = np.mean(np.sum(np.abs(X - Xr[:, None]) ** 2, axis=1), axis=0) / (P * (P - 1))
    lines = np.asarray(lines, dtype=np.int64)
    return DetectionData(lines=lines, f=lines * (fs / N), signals=tuple(signals),
                         power=power, noise=noise)


# --------------------------------------------------------------------------- estimator


def period_spectra(x: np.ndarray, N: int, lines: np.ndarray, skip: int = 0,
                   periods: int | None = None) -> np.ndarray:
    """DFT of each period at the excited lines.

    Parameters
    ----------
    x : ndarray, shape (..., L)
        Signal(s) of one realization, sample 0 at the start of a period.
    N : int
        Samples per period.
    lines : ndarray of int, shape (F,)
        DFT bins.
    skip : int
        Leading periods to drop (transient periods).
    periods : int, optional
        Periods to use after ``skip`` (default: all complete ones).

    Returns
    -------
    ndarray, shape (..., P, F), complex
        ``X^[p](k) = (2/N) sum_t x[pN + t] exp(-j 2 pi k t / N)``: a sine of amplitude A
        on bin k has ``|X| = A`` (units of the signal).
    """
    x = np.asarray(x, dtype=float)
    avail = x.shape[-1] // N - skip
    P = avail if periods is None else int(periods)
    if P < 1 or P > avail:
        raise CubliError(f"signal of {x.shape[-1]} samples has {max(avail, 0)} periods after "
                         f"{skip} transient period(s); {P} needed")
    seg = x[..., skip * N:(skip + P) * N].reshape(x.shape[:-1] + (P, N))
    return np.fft.rfft(seg, axis=-1)[..., np.asarray(lines, dtype=np.int64)] * (2.0 / N)


def realization_spectra(
    design: Design,
    realization: Mapping[str, np.ndarray],
    signals: Sequence[str],
    reference: str | None = "r",
    index: int = 0,
    reference_spectrum: np.ndarray | None = None,
    detection_out: list | None = None,
    transient_out: list | None = None,
) -> np.ndarray:
    """Reference-aligned period spectra of one realization.

    Parameters
    ----------
    design : Design
    realization : mapping of str to 1-D array
        Signals of one realization, sample 0 = first sample of the first transient period.
    signals : sequence of str
        Signals to transform (input first, then outputs, by convention).
    reference : str or None
        Name of the logged reference. Its period-mean spectrum ``R^[r](k)`` gives the
        alignment phase ``exp(-j angle R^[r](k))``. ``None`` (or a reference that was not
        logged) uses the design's own spectrum of realization ``index``.
    index : int
        Realization number in the design (used without a logged reference).
    reference_spectrum : ndarray, shape (F,), complex, optional
        ``R^[r](k)`` already computed by the caller (the period mean of
        :func:`period_spectra` of the logged reference); spares reading it again.
    detection_out : list, optional
        If given and the design has detection lines, the (unaligned) period spectra at
        ``design.detection_lines``, shape (P, nz, D), are appended to it; they come from
        the same FFT as the excited lines.
    transient_out : list, optional
        If given and P >= 2, the local polynomial method of the kept periods
        (:class:`cubli_sysid.frf.lpm.LPMSpectra`, aligned) is appended to it: a check for
        a residual transient (:func:`with_transient_check`).

    Returns
    -------
    ndarray, shape (P, nz, F), complex
        ``X^[r,p](k) exp(-j angle R^[r](k))`` for each signal.
    """
    N, P, Pt = design.samples_per_period, design.periods, design.transient_periods
    missing = [s for s in signals if s not in realization]
    if missing:
        raise CubliError(f"realization {index}: signal {missing[0]!r} missing "
                         f"(have {', '.join(realization)})")
    need = (Pt + P) * N
    lines = np.asarray(design.lines, dtype=np.int64)
    F = lines.size
    det = np.asarray(design.detection_lines, dtype=np.int64)
    want_det = detection_out is not None and det.size > 0
    all_lines = np.concatenate([lines, det]) if want_det else lines
    use_ref = reference is not None and reference in realization
    Rk = None if reference_spectrum is None else np.asarray(reference_spectrum, dtype=complex)
    # one signal at a time (peak memory: one signal and its spectrum, not the realization)
    X = np.empty((len(signals), P, F), dtype=complex)
    Xd = np.empty((P, len(signals), det.size), dtype=complex) if want_det else None
    check = None
    if transient_out is not None and P >= 2:
        try:
            check = lpm_setup(lines, N, P)
        except CubliError:  # too few non-harmonic bins: no check
            check = None
    if check is not None:
        Xc = np.empty((len(signals), F), dtype=complex)
        Xn = np.empty((len(signals), F, check.idx.shape[1]), dtype=complex)
    for j, s in enumerate(signals):
        # the kept periods' spectra and, from the same pass, their record's LPM bins
        Xj, cj, nj = _signal_spectra(design, realization, s, index, all_lines, check,
                                     record_from=Pt)
        if check is not None:
            Xc[j], Xn[j] = cj, nj
        X[j] = Xj[:, :F]
        if want_det:
            Xd[:, j] = Xj[:, F:]
        if use_ref and s == reference and reference_spectrum is None:
            Rk = X[j].mean(axis=0)
    if use_ref and Rk is None:
        Rk = period_spectra(np.asarray(realization[reference], dtype=float)[:need], N,
                            lines, skip=Pt, periods=P).mean(axis=0)
    elif not use_ref and reference_spectrum is None:
        Rk = np.fft.rfft(design.r()[index])[design.lines]
    if np.any(np.abs(Rk) == 0):
        raise CubliError(f"realization {index}: reference {reference!r} has no power at an "
                         "excited line; cannot align phases")
    if want_det:
        detection_out.append(Xd)
    phase = np.exp(-1j * np.angle(Rk))
    if check is not None:
        res = check.solve(Xc, Xn)
        transient_out.append(replace(res, Z=res.Z * phase, T=res.T * phase))
    return np.swapaxes(X, 0, 1) * phase


def _signal_spectra(design: Design, realization: Mapping[str, np.ndarray], s: str,
                    index: int, bins: np.ndarray, setup: LPMSetup | None,
                    record_from: int) -> tuple[np.ndarray, np.ndarray | None,
                                               np.ndarray | None]:
    """Signal ``s`` of a realization, refused unless 1-D, long enough for the design's
    transient and steady-state periods and finite over them, transformed in one pass.

    Returns the spectra of the steady-state periods at ``bins`` (P, K) (the scaling of
    :func:`period_spectra`) and, with ``setup``, the LPM's excited and neighbour bins of
    the record of periods ``record_from, ...`` (:meth:`LPMSetup.split`), else None.

    The samples are proved finite by the spectra of every period (a non-finite sample
    makes its period's spectrum non-finite at every bin), not by a pass of their own. A
    mapping with an ``unchecked(name)`` method (:class:`cubli_sysid.io.hdf5.LazyRealization`)
    is read through it, so that its reader does not check them once more; a non-finite
    value is then reported by the mapping's own (checked) read, naming the file.
    """
    N, P, Pt = design.samples_per_period, design.periods, design.transient_periods
    need = (Pt + P) * N
    read = getattr(realization, "unchecked", None)
    x = np.asarray(read(s) if callable(read) else realization[s], dtype=float)
    if x.ndim != 1:
        raise CubliError(f"realization {index}: signal {s!r} is not 1-D")
    if x.size < need:
        raise CubliError(
            f"realization {index}: signal {s!r} has {x.size} samples = "
            f"{x.size / N:.2f} periods; the design needs {Pt} transient + {P} periods "
            f"= {need} samples (too few periods)")
    if callable(read) and x.size > need and not np.isfinite(x[need:].sum()):
        realization[s]  # the checked read refuses what the spectra do not cover
    from cubli_sysid.frf.banddft import period_record_bins

    with np.errstate(invalid="ignore", over="ignore"):  # a non-finite sample: refused below
        # the kept periods' spectra only (the transient periods' are not used)
        if setup is not None:
            Xp, Xr = period_record_bins(x[:need], N, bins, setup.record_bins, record_from,
                                        period_from=Pt)
            Xc, Xn = setup.split(Xr)
        else:
            Xp = np.fft.rfft(x[:need].reshape(Pt + P, N), axis=-1)[Pt:, bins]
            Xc = Xn = None
        # the transient periods' samples, proved finite by one sum (the spectra skip them)
        finite = np.all(np.isfinite(Xp)) and (Pt == 0 or np.isfinite(x[:Pt * N].sum()))
    if not finite:
        _refuse_nonfinite(realization, s, index, need)
    return Xp * (2.0 / N), Xc, Xn


def _refuse_nonfinite(realization: Mapping[str, np.ndarray], s: str, index: int,
                      need: int) -> None:
    """Raise for the first non-finite sample of signal ``s`` among the first ``need``
    (the reader's own error if its read checks); return if there is none (values that
    overflow in the spectra: refused later, by the caller's checks)."""
    x = realization[s]  # a reader's checked read raises here, naming the file
    bad = np.flatnonzero(~np.isfinite(np.asarray(x, dtype=float)[:need]))
    if bad.size:
        raise CubliError(f"realization {index}: signal {s!r} has a non-finite value at "
                         f"sample {int(bad[0])}")


def lpm_realization_spectra(
    design: Design,
    realization: Mapping[str, np.ndarray],
    signals: Sequence[str],
    reference: str | None = "r",
    index: int = 0,
    reference_spectrum: np.ndarray | None = None,
    detection_out: list | None = None,
    degree: int = LPM_DEGREE,
    half_width: int | None = None,
    period_out: list | None = None,
) -> LPMSpectra:
    """Reference-aligned, transient-corrected mean spectra of one realization (LPM).

    The whole record of ``transient_periods + periods`` periods is analysed by the local
    polynomial method (:mod:`cubli_sysid.frf.lpm`): the transient term is estimated from
    the non-harmonic bins around each excited line and removed, and the noise covariance
    of the corrected spectrum comes from the residuals of that fit.

    Parameters
    ----------
    design, realization, signals, reference, index, reference_spectrum, detection_out
        As :func:`realization_spectra` (the reference spectrum and the detection-line
        spectra are those of the steady-state periods, transient periods dropped).
    degree : int
        Degree of the local polynomial.
    half_width : int, optional
        Non-harmonic bins each side of an excited line
        (:func:`cubli_sysid.frf.lpm.default_half_width`).
    period_out : list, optional
        If given, the aligned period spectra of the steady-state periods (P, nz, F), as
        :func:`realization_spectra` returns them, are appended to it (for the ingest's
        checks; computed from the same samples).

    Returns
    -------
    LPMSpectra
        ``Z`` (nz, F) and ``T`` (nz, F) multiplied by ``exp(-j angle R^[r](k))``; ``C``
        (F, nz, nz) is unchanged by that common phase.
    """
    N, P, Pt = design.samples_per_period, design.periods, design.transient_periods
    missing = [s for s in signals if s not in realization]
    if missing:
        raise CubliError(f"realization {index}: signal {missing[0]!r} missing "
                         f"(have {', '.join(realization)})")
    setup = lpm_setup(design.lines, N, Pt + P, degree, half_width)
    need = (Pt + P) * N
    det = np.asarray(design.detection_lines, dtype=np.int64)
    want_det = detection_out is not None and det.size > 0
    use_ref = reference is not None and reference in realization
    Rk = None if reference_spectrum is None else np.asarray(reference_spectrum, dtype=complex)
    F, nz = design.lines.size, len(signals)
    Xc = np.empty((nz, F), dtype=complex)
    Xn = np.empty((nz, F, setup.idx.shape[1]), dtype=complex)
    Xd = np.empty((P, nz, det.size), dtype=complex) if want_det else None
    Xp = np.empty((nz, P, F), dtype=complex) if period_out is not None else None
    both = np.concatenate([design.lines, det]) if want_det else design.lines
    for j, s in enumerate(signals):  # one signal at a time (peak memory)
        # the record's LPM bins and the periods' spectra from one pass over the samples
        Xj, Xc[j], Xn[j] = _signal_spectra(design, realization, s, index, both, setup,
                                           record_from=0)
        if want_det:
            Xd[:, j] = Xj[:, F:]
        if Xp is not None:
            Xp[j] = Xj[:, :F]
        if use_ref and s == reference and Rk is None:
            Rk = Xj[:, :F].mean(axis=0)
    if use_ref and Rk is None:
        Rk = period_spectra(np.asarray(realization[reference], dtype=float)[:need], N,
                            design.lines, skip=Pt, periods=P).mean(axis=0)
    elif not use_ref and Rk is None:
        Rk = np.fft.rfft(design.r()[index])[design.lines]
    if np.any(np.abs(Rk) == 0):
        raise CubliError(f"realization {index}: reference {reference!r} has no power at an "
                         "excited line; cannot align phases")
    if want_det:
        detection_out.append(Xd)
    res = setup.solve(Xc, Xn)
    phase = np.exp(-1j * np.angle(Rk))
    if Xp is not None:
        period_out.append(np.swapaxes(Xp, 0, 1) * phase)
    return replace(res, Z=res.Z * phase, T=res.T * phase)


def _outer(a: np.ndarray) -> np.ndarray:
    """``a a^H`` over the signal axis: (..., nz, F) -> (..., F, nz, nz)."""
    a = np.moveaxis(a, -1, -2)  # (..., F, nz)
    return a[..., :, None] * np.conj(a[..., None, :])


def frf_from_spectra(
    Z: np.ndarray,
    fs: float,
    N: int,
    lines: np.ndarray,
    outputs: Sequence[str],
    input: str = "u",
    quality: dict | None = None,
) -> FRFData:
    """Eqs. (26)-(30) from aligned spectra ``Z`` of shape (R, P, 1 + ny, F) (an array, or a
    sequence of R arrays (P, 1 + ny, F)).

    Row 0 of the signal axis is the input U, rows 1.. are the outputs Y. The result is the
    single-input case (``nu = 1``) of :class:`FRFData`; ``C_n`` and ``C_t`` below are kept
    as its ``spectra_cov_noise`` and ``spectra_cov_total``.

    Notes
    -----
    With ``X^[r] = mean_p X^[r,p]`` and ``X_R = mean_r X^[r]``:

    * (27) ``C^[r] = sum_p (Z^[r,p] - Z^[r]) (Z^[r,p] - Z^[r])^H / (P (P-1))``
    * (28) ``C_n = sum_r C^[r] / R^2``
    * (29) ``C_t = sum_r (Z^[r] - Z_R) (Z^[r] - Z_R)^H / (R (R-1))``
    * (26) ``G = Y_R / U_R``
    * (30) ``cov G = M C M^H / |U_R|^2`` with ``M = [-G, I]``: first-order propagation
      through ``G = Y/U`` including the cross terms; its diagonal is eq. (30).
    """
    # an array, or a sequence of the realizations' (P, 1 + ny, F) spectra (not stacked)
    Z = [np.asarray(z, dtype=complex) for z in Z]
    if not Z or any(z.ndim != 3 or z.shape != Z[0].shape for z in Z):
        raise CubliError("the realizations' spectra must all have the shape "
                         "(periods, 1 + outputs, lines)")
    stats = [period_scatter(z) for z in Z]  # realization by realization
    return frf_from_period_stats(stats, Z[0].shape[0], fs, N, lines, outputs, input=input,
                                 quality=quality)


def period_scatter(Z: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The period mean ``Z^[r]`` (1 + ny, F) of one realization's aligned spectra ``Z``
    (P, 1 + ny, F) and its noise covariance ``C^[r]`` (F, 1 + ny, 1 + ny) of eq. (27)
    (None for a single period): what :func:`frf_from_period_stats` needs of it."""
    Z = np.asarray(Z, dtype=complex)
    P = Z.shape[0]
    m = Z.mean(axis=0)
    if P < 2:
        return m, None
    dp = Z - m
    return m, np.einsum("paf,pbf->fab", dp, np.conj(dp)) / (P * (P - 1))


def frf_from_period_stats(
    stats: Sequence[tuple[np.ndarray, np.ndarray | None]],
    periods: int,
    fs: float,
    N: int,
    lines: np.ndarray,
    outputs: Sequence[str],
    input: str = "u",
    quality: dict | None = None,
) -> FRFData:
    """:func:`frf_from_spectra` from each realization's :func:`period_scatter` (so that
    a stream keeps two small arrays of a realization, not its periods' spectra)."""
    P = int(periods)
    if P < 2:
        raise CubliError(f"{P} period per realization: the noise variance (27) needs at "
                         "least 2 periods (too few periods)")
    if not stats:
        raise CubliError("no realizations to estimate from")
    R = len(stats)
    Zr = np.stack([m for m, _c in stats])  # (R, nz, F)
    nz, F = Zr.shape[1:]
    C_n = np.zeros((F, nz, nz), dtype=complex)
    for _m, c in stats:
        C_n += c  # C^[r]
    C_n /= R**2
    return frf_from_means(Zr, C_n, fs, N, lines, outputs, periods=P, input=input,
                          quality=quality)


def frf_from_means(
    Zr: np.ndarray,
    C_n: np.ndarray,
    fs: float,
    N: int,
    lines: np.ndarray,
    outputs: Sequence[str],
    periods: int,
    input: str = "u",
    quality: dict | None = None,
) -> FRFData:
    """Eqs. (26), (28)-(30) from the realizations' mean spectra and their noise covariance.

    Parameters
    ----------
    Zr : ndarray, shape (R, 1 + ny, F), complex
        Aligned mean spectrum of each realization (row 0 the input, rows 1.. the outputs):
        the period means of :func:`frf_from_spectra`, or the transient-corrected spectra of
        the local polynomial method (:func:`lpm_realization_spectra`).
    C_n : ndarray, shape (F, 1 + ny, 1 + ny), complex
        Noise covariance of the realization mean ``Z_R`` (eq. 28: ``sum_r C^[r] / R^2``).
    fs, N, lines, outputs, input, quality
        As :func:`frf_from_spectra`.
    periods : int
        Periods used per realization (recorded as ``FRFData.periods``).

    Returns
    -------
    FRFData
        ``spectra_cov_noise`` is ``C_n``, ``spectra_cov_total`` the realization scatter (29).
    """
    Zr = np.asarray(Zr, dtype=complex)
    R, nz, F = Zr.shape
    ny = nz - 1
    P = int(periods)
    ZR = Zr.mean(axis=0)  # (nz, F)
    if R >= 2:
        dr = Zr - ZR
        C_t = np.einsum("raf,rbf->fab", dr, np.conj(dr)) / (R * (R - 1))
    else:
        C_t = np.full((F, nz, nz), np.nan + 0j)
    U_R, Y_R = ZR[0], ZR[1:]
    if np.any(U_R == 0):
        raise CubliError(f"input {input!r} has no power at an excited line")
    G = Y_R / U_R
    M = np.concatenate([-G.T[:, :, None], np.broadcast_to(np.eye(ny), (F, ny, ny))], axis=2)
    scale = 1.0 / np.abs(U_R) ** 2

    def prop(C: np.ndarray) -> np.ndarray:
        return np.einsum("fia,fab,fjb->fij", M, C, np.conj(M)) * scale[:, None, None]

    cov_n, cov_t = prop(C_n), prop(C_t)
    var_n = np.real(np.diagonal(cov_n, axis1=1, axis2=2)).T.copy()
    var_t = np.real(np.diagonal(cov_t, axis1=1, axis2=2)).T.copy()
    lines = np.asarray(lines, dtype=np.int64)
    return FRFData(
        fs=float(fs), samples_per_period=int(N), realizations=int(R), periods=int(P),
        outputs=tuple(outputs), lines=lines, f=lines * (fs / N), G=G[:, None],
        var_total=var_t[:, None], var_noise=var_n[:, None], cov_total=cov_t, cov_noise=cov_n,
        U_R=U_R[None, None], Y_R=Y_R[:, None],
        G_realizations=(Zr[:, 1:] / Zr[:, :1])[:, :, None], inputs=(input,),
        quality=dict(quality or {}), spectra_cov_noise=C_n[:, None],
        spectra_cov_total=C_t[:, None],
    )


def estimate_frf(
    design: Design,
    realizations: Sequence[Mapping[str, np.ndarray]],
    outputs: Sequence[str] = OUTPUTS_DEFAULT,
    input: str = "u",
    reference: str | None = "r",
    quality: dict | None = None,
    indices: Sequence[int] | None = None,
    transient: str = "lpm",
    lpm_degree: int = LPM_DEGREE,
    lpm_half_width: int | None = None,
) -> FRFData:
    """Nonparametric FRF ``input -> outputs`` with noise and total (co)variances.

    Parameters
    ----------
    design : Design
        The multisine design (N, P, transient periods, lines).
    realizations : iterable of mapping str -> 1-D array
        One mapping per realization, sample 0 = first sample of its first transient
        period (exactly :attr:`cubli_sysid.io.hdf5.Experiment.realizations`). Arrays may
        be longer than the design's ``(transient + P) N`` samples; the rest is ignored.
        A generator of lazily read mappings is consumed one realization at a time, each
        signal being accessed once (streaming; see docs/performance.md).
    outputs : sequence of str
        Output signal names (rows of G).
    input : str
        Input signal name (the denominator, ``u`` [A]).
    reference : str or None
        Logged reference used for phase alignment (see :func:`realization_spectra`).
    quality : dict, optional
        Data-quality facts copied into the result.
    indices : sequence of int, optional
        Design realization of each entry (for alignment without a logged reference);
        default ``0, 1, ...``.
    transient : {"lpm", "skip"}
        ``"lpm"`` (default): each realization's whole record, transient periods included,
        through the robust local polynomial method (:func:`lpm_realization_spectra`): the
        transient and the leakage of slow non-periodic components are estimated and
        removed, and the noise covariance comes from the non-harmonic bins around each
        line (``R (2 n - degree - 1)`` degrees of freedom). ``"skip"``: the transient
        periods are dropped and eqs. (26)-(30) use the period scatter (``R (P - 1)``);
        the LPM then only checks the kept periods for a residual transient.
    lpm_degree, lpm_half_width : int
        Degree of the local polynomial and non-harmonic bins each side
        (:mod:`cubli_sysid.frf.lpm`).

    Returns
    -------
    FRFData
        G, var_total, var_noise, cov_total, cov_noise, U_R, Y_R and per-realization FRFs.
        ``quality["transient_removal"]`` holds the method and the transient level per
        signal (:func:`cubli_sysid.frf.lpm.transient_summary`), with a warning in
        ``quality["warnings"]`` for a significant residual transient under ``"skip"``.

    Notes
    -----
    Realizations are transformed one at a time (a log can be streamed realization by
    realization); everything else is vectorised over periods, signals and lines.
    """
    outputs = tuple(outputs)
    if not outputs:
        raise CubliError("no outputs given")
    if input in outputs:
        raise CubliError(f"input {input!r} is also listed as an output")
    if transient not in TRANSIENT:
        raise CubliError(f"--transient: unknown method {transient!r}; choose "
                         f"{', '.join(TRANSIENT)}")
    signals = (input, *outputs)
    Z: list = []
    Xd: list = []
    check: list = []
    it = iter(indices) if indices is not None else None
    for k, rz in enumerate(realizations):  # one at a time: a sequence or a (lazy) iterable
        i = k if it is None else next(it, None)
        if i is None:
            raise CubliError(f"{k + 1} realizations but only {k} indices")
        if transient == "lpm":
            Z.append(lpm_realization_spectra(design, rz, signals, reference, i,
                                             detection_out=Xd, degree=lpm_degree,
                                             half_width=lpm_half_width))
        else:
            Z.append(realization_spectra(design, rz, signals, reference, i, detection_out=Xd,
                                         transient_out=check))
    if not Z:
        raise CubliError("no realizations to estimate from")
    if it is not None and next(it, None) is not None:
        raise CubliError(f"{len(Z)} realizations but more indices")
    if transient == "lpm":
        frf = frf_from_lpm(Z, design, outputs, input=input, quality=quality)
    else:
        frf = frf_from_spectra(Z, design.fs, design.samples_per_period,
                               design.lines, outputs, input=input, quality=quality)
        frf = with_transient_check(frf, design, check, signals)
    return _with_detection(frf, design, Xd, signals)


def frf_from_lpm(spectra: Sequence[LPMSpectra], design: Design, outputs: Sequence[str],
                 input: str = "u", quality: dict | None = None) -> FRFData:
    """The FRF from the LPM spectra of every realization (:func:`lpm_realization_spectra`,
    signals ``(input, *outputs)``): eqs. (26), (28)-(30) on the corrected spectra, with
    the noise covariance ``C_n = sum_r C^[r] / R^2`` of the LPM. ``quality`` gains
    ``transient_removal`` (:func:`cubli_sysid.frf.lpm.transient_summary`)."""
    if not spectra:
        raise CubliError("no realizations to estimate from")
    R = len(spectra)
    Zr = np.stack([s.Z for s in spectra])
    C_n = sum(s.C for s in spectra) / R**2
    q = dict(quality or {})
    Ptot = design.transient_periods + design.periods
    q["transient_removal"] = transient_summary(
        spectra, (input, *outputs), method="lpm", periods=Ptot,
        transient_periods=design.transient_periods)
    return frf_from_means(Zr, C_n, design.fs, design.samples_per_period, design.lines,
                          outputs, periods=Ptot, input=input, quality=q)


def with_transient_check(frf: FRFData, design: Design, check: Sequence[LPMSpectra],
                         signals: Sequence[str]) -> FRFData:
    """A period-scatter FRF (``transient="skip"``) with the LPM's check of the kept periods
    for a residual transient in ``quality["transient_removal"]``, and a warning in
    ``quality["warnings"]`` per signal where it is significant."""
    q = frf.quality
    summary = transient_summary(check, signals, method="skip", periods=design.periods,
                                transient_periods=design.transient_periods)
    q["transient_removal"] = summary
    for name, v in summary["signals"].items():
        if v.get("significant"):
            q["warnings"] = list(q.get("warnings", []))  # not the caller's list
            q["warnings"].append(
                f"residual transient in {name}: the kept periods hold a significant "
                f"non-periodic component (local polynomial statistic {v['statistic']:.1f} "
                f"> {summary['limit']:g}); use --transient lpm or more transient periods")
    return frf


def _with_detection(frf: FRFData, design: Design, Xd: list,
                    signals: Sequence[str]) -> FRFData:
    """``frf`` with :class:`DetectionData` from collected detection spectra (if any)."""
    if not Xd:
        return frf
    det = detection_from_spectra(np.stack(Xd), design.fs, design.samples_per_period,
                                 design.detection_lines, signals)
    return replace(frf, detection=det)


def noise_dof(frf: FRFData) -> int:
    """Complex degrees of freedom of the FRF's noise covariance: those the local
    polynomial method recorded (``quality["transient_removal"]["noise_dof"]``), else the
    period scatter's ``R (P - 1)`` (eqs. 27-28)."""
    rec = frf.quality.get("transient_removal") if isinstance(frf.quality, dict) else None
    if isinstance(rec, dict) and rec.get("noise_dof"):
        return int(rec["noise_dof"])
    return int(frf.realizations) * (int(frf.periods) - 1)


def frf_summary(frf: FRFData) -> dict:
    """Medians over the lines, per output: SNR ``|G|^2/var_total`` and total over noise [dB].

    Returns
    -------
    dict
        ``{"lines": F, "f_min": ..., "f_max": ..., "outputs": {name: {"snr_db": ...,
        "total_over_noise_db": ...}}}``. With detection data, each output also has
        ``detection_odd_db`` / ``detection_even_db`` (median power/noise ratio at odd /
        even detection lines, None if there is none) and ``"detection"`` holds
        :meth:`DetectionData.summary` (input included).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ton = 10 * np.log10(frf.var_total / frf.var_noise)
        snr_n = 10 * np.log10(np.abs(frf.G) ** 2 / frf.var_noise)
    snr = frf.snr_db
    outs = {}
    for i, name in enumerate(frf.outputs):
        outs[name] = {
            "snr_db": float(np.nanmedian(snr[i])),
            "snr_noise_db": float(np.nanmedian(snr_n[i])),
            "total_over_noise_db": float(np.nanmedian(ton[i])),
        }
    res = {"lines": int(frf.lines.size), "f_min": float(frf.f.min()),
           "f_max": float(frf.f.max()), "realizations": frf.realizations,
           "periods": frf.periods, "outputs": outs}
    if frf.detection is not None:
        ds = frf.detection.summary()
        for name in outs:
            if name in ds:
                outs[name]["detection_odd_db"] = ds[name]["odd_db"]
                outs[name]["detection_even_db"] = ds[name]["even_db"]
        res["detection"] = ds
    return res
