"""Transient and leakage removal: the robust local polynomial method for periodic signals.

A realization of a periodic excitation is analysed as one record of ``P_tot`` periods (its
transient periods included). In the DFT of that record (``L = P_tot N`` samples, scaled by
``2 / L`` so that at a harmonic bin it equals the period-mean spectrum of
:func:`cubli_sysid.frf.estimator.period_spectra`), the periodic response lives only at the
harmonic bins ``k P_tot``. Every other bin holds noise and the leakage of whatever is not
periodic: the start-up transient of the loop and the slow non-periodic wander of a lightly
damped mode. That leakage is a smooth function of frequency. Around each excited bin the
method fits, for every signal at once, a polynomial of degree ``degree`` in the bin offset
to the ``2 n`` nearest non-harmonic bins (``n`` on each side where the band allows):

    X(k P_tot + r) = sum_s t_s r^s + V(k P_tot + r),    r = +-1, +-2, ... (not multiples of P_tot)

``t_0`` is the transient term at the excited bin, subtracted from it; the residuals give the
noise covariance of one bin, ``C_V = E E^H / (2 n - degree - 1)``, and the corrected
spectrum ``X(k P_tot) - t_0`` has the noise covariance ``C_V (1 + q_0)`` with
``q_0 = [(K^T K)^-1]_00`` the variance factor of the interpolated ``t_0`` (``K`` the
regression matrix of the powers of ``r``). The residuals are uncorrelated with the centre
bin and with ``t_0`` (``t_0`` lies in the span of ``K``), so for Gaussian noise the noise
covariance is independent of the corrected spectrum, as the period scatter of eq. (27) is.

Unlike the period scatter, the noise covariance then counts only the noise that is near
the excited frequency: a slow non-periodic component (a drift, the loop's slowest mode
driven by noise) adds to the period-to-period differences, but in the record's DFT it is
the smooth leakage the polynomial removes. This is the "robust" LPM of Pintelon,
Vandersteen, Schoukens and Rolain (MSSP 25(7), 2011) for one realization; the realizations
are then combined as in eqs. (28)-(29) (:func:`cubli_sysid.frf.estimator.frf_from_means`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cubli_sysid.errors import CubliError

#: Degree of the local polynomial of the transient term (Pintelon et al. use 2).
LPM_DEGREE = 2


@dataclass(frozen=True)
class LPMSpectra:
    """Transient-corrected mean spectra of one realization (:func:`lpm_spectra`).

    Attributes
    ----------
    Z : ndarray, shape (nz, F), complex
        Period-mean spectra at the excited lines with the transient term removed (scaling of
        :func:`cubli_sysid.frf.estimator.period_spectra`) [signal unit].
    C : ndarray, shape (F, nz, nz), complex
        Noise covariance of ``Z`` (over the signals), ``C_V (1 + q_0)`` [signal unit^2].
    T : ndarray, shape (nz, F), complex
        The transient term removed at each excited line [signal unit].
    T_var : ndarray, shape (nz, F)
        Noise variance of ``T`` alone, ``q_0 diag(C_V)``: ``|T|^2 / T_var`` is about 1 (an
        ``F(2, 2 dof)`` ratio) where there is no transient [signal unit^2].
    fit_power : ndarray, shape (nz, F)
        ``sum_b |(K theta)_b|^2``, the power of the fitted polynomial over the neighbour
        bins; where the record holds nothing but white noise it is ``diag(C_V) (degree + 1)
        F(2 (degree + 1), 2 dof)`` distributed [signal unit^2].
    bin_var : ndarray, shape (nz, F)
        ``diag(C_V)``, the noise variance of one bin [signal unit^2].
    dof : int
        Complex degrees of freedom of ``C`` (``2 n - degree - 1``).
    q0 : ndarray, shape (F,)
        Variance factor of the interpolated transient term at each line.
    degree : int
        Degree of the local polynomial.
    """

    Z: np.ndarray
    C: np.ndarray
    T: np.ndarray
    T_var: np.ndarray
    dof: int
    q0: np.ndarray
    fit_power: np.ndarray
    bin_var: np.ndarray
    degree: int = LPM_DEGREE


def default_half_width(total_periods: int, degree: int = LPM_DEGREE) -> int:
    """Non-harmonic bins taken on each side of an excited bin: the whole gaps to the
    neighbouring harmonics (``P_tot - 1``), at least ``degree + 1`` (so that the noise
    covariance has ``2 n - degree - 1 >= degree + 1`` degrees of freedom)."""
    return max(int(total_periods) - 1, int(degree) + 1)


def lpm_neighbours(lines: np.ndarray, total_periods: int, n_bins: int,
                   half_width: int) -> tuple[np.ndarray, np.ndarray]:
    """The non-harmonic DFT bins used around each excited line.

    Parameters
    ----------
    lines : ndarray of int, shape (F,)
        Excited bins of one period (the record's bins are ``lines * total_periods``).
    total_periods : int
        Periods in the record, ``P_tot``.
    n_bins : int
        Bins of the record's one-sided DFT (``L // 2 + 1``); DC and the last bin (Nyquist
        for an even ``L``) are never used.
    half_width : int
        ``n``: the ``2 n`` nearest non-harmonic bins are used, ``n`` each side where the
        band allows, else more on the other side.

    Returns
    -------
    idx, offset : ndarray of int, shape (F, 2 n)
        The bins and their offsets ``r`` from the excited bin, increasing.
    """
    Pt, n = int(total_periods), int(half_width)
    centre = np.asarray(lines, dtype=np.int64) * Pt
    top = int(n_bins) - 2  # last usable bin
    # the offsets of an excited bin far from both ends (the pattern is the same for all)
    right = np.arange(1, n + n // max(Pt - 1, 1) + 2)
    right = right[right % Pt != 0][:n]
    off = np.concatenate([-right[::-1], right])
    idx = centre[:, None] + off[None, :]
    edge = np.flatnonzero((idx[:, 0] < 1) | (idx[:, -1] > top))
    if (top - top // Pt) < 2 * n:
        raise CubliError(f"the local polynomial method needs {2 * n} non-harmonic bins, "
                         f"the record has {top - top // Pt}")
    for i in edge:  # near DC or Nyquist: more bins on the other side
        c = int(centre[i])
        cand = np.arange(max(1, c - 4 * (n + Pt)), min(top, c + 4 * (n + Pt)) + 1)
        cand = cand[(cand % Pt != 0)]
        lo, hi = cand[cand < c][::-1], cand[cand > c]
        nl = min(lo.size, max(n, 2 * n - hi.size))
        nh = 2 * n - nl
        if nh > hi.size:
            raise CubliError(f"the local polynomial method needs {2 * n} non-harmonic "
                             f"bins around bin {c}; the record has {lo.size + hi.size}")
        idx[i] = np.sort(np.concatenate([lo[:nl], hi[:nh]]))
    return idx, idx - centre[:, None]


@dataclass(frozen=True)
class LPMSetup:
    """Bins and regression of the LPM (:func:`lpm_setup`), shared by all signals.

    Attributes
    ----------
    N, total_periods, degree, half_width, dof : int
        Samples per period, periods of the record, polynomial degree, bins per side
        ``n`` and noise degrees of freedom ``2 n - degree - 1``.
    centre : ndarray of int, shape (F,)
        The excited bins of the record.
    idx : ndarray of int, shape (F, 2 n)
        The non-harmonic bins around each.
    K, hat : ndarray, shape (F, 2 n, degree + 1) and (F, degree + 1, 2 n)
        Regression matrix of the powers of ``r / n`` and its least-squares solver.
    q0 : ndarray, shape (F,)
        Variance factor of the interpolated transient term.
    """

    N: int
    total_periods: int
    degree: int
    half_width: int
    dof: int
    centre: np.ndarray
    idx: np.ndarray
    K: np.ndarray
    hat: np.ndarray
    q0: np.ndarray

    @property
    def length(self) -> int:
        """Samples of the record, ``P_tot N``."""
        return self.N * self.total_periods

    @property
    def record_bins(self) -> np.ndarray:
        """The record's DFT bins the method uses, shape (F, 1 + 2 n): each excited bin,
        then its neighbours (the order :meth:`split` expects)."""
        return np.concatenate([self.centre[:, None], self.idx], axis=1)

    def split(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The record's DFT at :attr:`record_bins` (``numpy.fft.rfft`` scaling, shape
        (..., F, 1 + 2 n)) as the excited bins (..., F) and neighbours (..., F, 2 n),
        scaled by ``2 / L``."""
        X = X * (2.0 / self.length)
        return X[..., 0], X[..., 1:]

    def bins(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The record's spectrum of one signal at the excited bins (F,) and at their
        neighbours (F, 2 n), scaled by ``2 / L``; ``x`` holds at least ``L`` samples."""
        x = np.asarray(x, dtype=float)
        L = self.length
        if x.shape[-1] < L:
            raise CubliError(f"signal of {x.shape[-1]} samples is shorter than "
                             f"{self.total_periods} periods of {self.N} samples")
        from cubli_sysid.frf.banddft import dft_bins

        # the band's bins only (the record's whole FFT costs 2-3 x more)
        return self.split(dft_bins(x[..., :L], self.record_bins))

    def solve(self, Xc: np.ndarray, Xn: np.ndarray) -> LPMSpectra:
        """The LPM from the excited bins ``Xc`` (nz, F) and neighbours ``Xn`` (nz, F, 2 n)
        of every signal (module docstring)."""
        theta = np.einsum("fsb,zfb->zfs", self.hat, Xn)  # (nz, F, d+1)
        fitted = np.einsum("fbs,zfs->zfb", self.K, theta)
        E = Xn - fitted
        C_V = np.einsum("afb,cfb->fac", E, np.conj(E)) / self.dof  # (F, nz, nz)
        T = theta[:, :, 0]
        C = C_V * (1.0 + self.q0)[:, None, None]
        V = np.real(np.einsum("fzz->zf", C_V))
        return LPMSpectra(Z=Xc - T, C=C, T=T, T_var=V * self.q0[None, :], dof=self.dof,
                          q0=self.q0, fit_power=np.sum(np.abs(fitted) ** 2, axis=-1),
                          bin_var=V, degree=self.degree)


def lpm_setup(lines: np.ndarray, samples_per_period: int, total_periods: int,
              degree: int = LPM_DEGREE, half_width: int | None = None) -> LPMSetup:
    """The bins and regression of the LPM for a record of ``total_periods`` periods.

    Raises
    ------
    CubliError
        Fewer than 2 periods, a negative degree, no degrees of freedom left for the noise,
        too few non-harmonic bins.
    """
    N, Pt = int(samples_per_period), int(total_periods)
    if Pt < 2:
        raise CubliError(f"the local polynomial method needs at least 2 periods per "
                         f"realization (transient periods included), got {Pt}")
    if degree < 0:
        raise CubliError(f"local polynomial degree must be >= 0, got {degree}")
    n = default_half_width(Pt, degree) if half_width is None else int(half_width)
    dof = 2 * n - degree - 1
    if dof < 1:
        raise CubliError(f"local polynomial of degree {degree} on 2 x {n} bins leaves no "
                         "degrees of freedom for the noise")
    lines = np.asarray(lines, dtype=np.int64).reshape(-1)
    return _setup(lines.tobytes(), N, Pt, int(degree), n)


@functools.lru_cache(maxsize=32)
def _setup(lines_bytes: bytes, N: int, Pt: int, degree: int, n: int) -> LPMSetup:
    """:func:`lpm_setup` of validated arguments, made once per design (every realization
    of a log shares it; its arrays are read-only)."""
    lines = np.frombuffer(lines_bytes, dtype=np.int64)
    L = Pt * N
    dof = 2 * n - degree - 1
    idx, off = lpm_neighbours(lines, Pt, L // 2 + 1, n)
    # regression on the scaled offsets r / n (conditioning); column s is (r/n)^s
    Kr = (off / float(n))[:, :, None] ** np.arange(degree + 1)  # (F, 2n, d+1)
    KtK_inv = np.linalg.inv(np.einsum("fbs,fbt->fst", Kr, Kr))  # (F, d+1, d+1)
    hat = np.einsum("fst,fbt->fsb", KtK_inv, Kr)  # (F, d+1, 2n): theta = hat @ X_nb
    setup = LPMSetup(N=N, total_periods=Pt, degree=degree, half_width=n, dof=int(dof),
                     centre=lines * Pt, idx=idx, K=Kr, hat=hat,
                     q0=np.real(KtK_inv[:, 0, 0]).copy())
    for a in (setup.centre, setup.idx, setup.K, setup.hat, setup.q0):
        a.setflags(write=False)
    return setup


def lpm_spectra(x: np.ndarray, samples_per_period: int, lines: np.ndarray,
                total_periods: int, degree: int = LPM_DEGREE,
                half_width: int | None = None) -> LPMSpectra:
    """Transient-corrected mean spectra of one realization (module docstring).

    Parameters
    ----------
    x : ndarray, shape (nz, L)
        The signals of one realization, at least ``total_periods N`` samples from the first
        sample of the first period used (the rest is ignored).
    samples_per_period : int
        N.
    lines : ndarray of int, shape (F,)
        Excited bins of one period.
    total_periods : int
        Periods used, ``P_tot >= 2``.
    degree : int
        Degree of the local polynomial.
    half_width : int, optional
        Non-harmonic bins each side (default :func:`default_half_width`).

    Returns
    -------
    LPMSpectra

    Raises
    ------
    CubliError
        See :func:`lpm_setup`; a signal shorter than the record.
    """
    setup = lpm_setup(lines, samples_per_period, total_periods, degree, half_width)
    Xc, Xn = setup.bins(np.atleast_2d(x))
    return setup.solve(Xc, Xn)


#: Standardised excess of the smooth (non-periodic) power above which the LPM reports a
#: significant transient (:func:`transient_summary`).
TRANSIENT_Z = 4.0


def _smooth_statistic(fp: np.ndarray, bv: np.ndarray, R: int, n_poly: int,
                      dof: int) -> np.ndarray:
    """Largest standardised excess of the smooth power over the lowest ``m`` lines,
    ``m = 1, 2, 4, ..., F``, per signal (see :func:`transient_summary`); shape (nz,)."""
    F = fp.shape[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = fp / (n_poly * bv)  # (nz, F): F(2 R n_poly, 2 R dof) without a transient
    d1, d2 = 2.0 * R * n_poly, 2.0 * R * dof
    mu = d2 / (d2 - 2.0) if d2 > 2 else np.nan
    var = (2 * d2**2 * (d1 + d2 - 2) / (d1 * (d2 - 2) ** 2 * (d2 - 4))) if d2 > 4 else np.nan
    ms = sorted({min(F, 2**j) for j in range(int(np.ceil(np.log2(max(F, 1)))) + 1)})
    z = np.full(fp.shape[0], -np.inf)
    for m in ms:
        # adjacent lines share half their bins: var of a mean of m about var (2 - 1/m) / m
        zm = (np.mean(s[:, :m], axis=-1) - mu) / np.sqrt(var * (2.0 - 1.0 / m) / m)
        z = np.fmax(z, zm)
    return z


def transient_summary(spectra: Sequence[LPMSpectra], signals: Sequence[str], method: str,
                      periods: int, transient_periods: int) -> dict:
    """The transient level per signal, from the LPM of every realization.

    The level is ``10 log10(sum |T|^2 / sum |Z|^2)`` over the lines and realizations: the
    power of the transient term at the excited lines relative to the periodic response.
    Whether the record holds a significant non-periodic component (a transient, or the
    leakage of a slow wander) is tested on the power of the fitted polynomials over the
    neighbour bins: per line ``s_k = sum_r fit_power / ((degree + 1) sum_r bin_var)`` is
    ``F(2 R (degree + 1), 2 R dof)`` distributed for white noise. A transient is largest at
    the lowest lines, so the statistic is the largest standardised mean of ``s_k`` over
    the lowest ``m = 1, 2, 4, ..., F`` lines; it is significant above :data:`TRANSIENT_Z`.

    Parameters
    ----------
    spectra : sequence of LPMSpectra
        One per realization (signals in the order of ``signals``).
    signals : sequence of str
        Signal names (input first).
    method : {"lpm", "skip"}
        ``"lpm"``: the transient was removed; ``"skip"``: the transient periods were
        dropped and the LPM only checked the kept periods.
    periods, transient_periods : int
        Periods the LPM analysed, and the design's transient periods.

    Returns
    -------
    dict
        ``method``, ``removed`` (bool), ``periods``, ``transient_periods``, ``degree``,
        ``dof`` (per realization), ``noise_dof`` (complex degrees of freedom of the noise
        covariance of the realization mean: ``R dof`` for ``"lpm"``, else None), ``limit``
        and per signal ``{level_db, statistic, significant}``.
    """
    out: dict = {"method": method, "removed": method == "lpm", "periods": int(periods),
                 "transient_periods": int(transient_periods), "limit": TRANSIENT_Z}
    if not spectra:
        out.update(degree=None, dof=None, noise_dof=None, signals={})
        return out
    T = np.stack([s.T for s in spectra])  # (R, nz, F)
    Z = np.stack([s.Z for s in spectra])
    R, dof, deg = T.shape[0], int(spectra[0].dof), int(spectra[0].degree)
    out.update(degree=deg, dof=dof, noise_dof=R * dof if method == "lpm" else None)
    fp = np.sum(np.stack([s.fit_power for s in spectra]), axis=0)
    bv = np.sum(np.stack([s.bin_var for s in spectra]), axis=0)
    z = _smooth_statistic(fp, bv, R, deg + 1, dof)
    with np.errstate(divide="ignore", invalid="ignore"):
        level = 10 * np.log10(np.sum(np.abs(T) ** 2, axis=(0, -1))
                              / np.sum(np.abs(Z) ** 2, axis=(0, -1)))
    out["signals"] = {
        name: {"level_db": float(level[i]) if np.isfinite(level[i]) else None,
               "statistic": float(z[i]) if np.isfinite(z[i]) else None,
               "significant": bool(np.isfinite(z[i]) and z[i] > TRANSIENT_Z)}
        for i, name in enumerate(signals)}
    return out
