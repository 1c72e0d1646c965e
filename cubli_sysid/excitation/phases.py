"""Multisine phases: Schroeder and minimized crest factor."""

from __future__ import annotations

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import multisine

#: Phase choices of :func:`design_multisine` (``--phases``).
PHASE_TYPES = ("random", "schroeder", "minimized")


def schroeder_phases(amplitudes: np.ndarray) -> np.ndarray:
    """Schroeder's low-crest-factor phases for a given amplitude spectrum [rad].

    Schroeder (1970) gives, for a sum of cosines ``sum_k A_k cos(w_k t + phi_k)``,
    ``phi_k = -2 pi sum_{l<k} (k - l) p_l`` with ``p_l = A_l^2 / sum A^2`` the power
    fraction of line ``l`` (lines counted 1..F in increasing frequency); for a flat
    spectrum this is the closed form ``phi_k = -pi k (k - 1) / F``. The design uses
    sines (:func:`multisine`), so the returned phases are ``phi_k + pi / 2``, wrapped
    into ``[0, 2 pi)``: the same cosine signal (crest factor about 1.7 for 50 flat
    lines).

    Parameters
    ----------
    amplitudes : ndarray, shape (F,)

    Returns
    -------
    ndarray, shape (F,)
    """
    a = np.asarray(amplitudes, dtype=float).reshape(-1)
    p = a**2 / np.sum(a**2)
    # sum_{l<k} (k - l) p_l = sum_{m<k} C_m with C the cumulative power (C_m = sum_{l<=m} p_l)
    c = np.cumsum(p)
    s = np.concatenate(([0.0], np.cumsum(c[:-1])))
    return np.mod(-2.0 * np.pi * s + np.pi / 2, 2.0 * np.pi)


def _lp_objective(
    phi_flat: np.ndarray, lines: np.ndarray, amplitudes: np.ndarray, N: int, R: int, p: float
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Sum over realizations of ``log ||x_r||_p`` (mean-normalised) and its phase gradient."""
    phi = phi_flat.reshape(R, -1)
    x = multisine(lines, amplitudes, phi, N)
    m = np.max(np.abs(x), axis=-1, keepdims=True)
    a = np.abs(x) / m
    ap = a ** (p - 1.0)
    s = np.sum(ap * a, axis=-1, keepdims=True)
    value = np.sum(np.log(m[:, 0]) + np.log(s[:, 0] / N) / p)
    g = ap * np.sign(x) / (m * s)  # d value / d x_t
    G = np.fft.rfft(g, axis=-1)[:, lines]
    # d x_t / d phi_k = A_k cos(2 pi k t / N + phi_k)  ->  sum_t g_t (...) = A_k Re(e^{j phi} G*)
    grad = amplitudes * np.real(np.exp(1j * phi) * np.conj(G))
    return float(value), grad.reshape(-1), m[:, 0], x


def minimize_crest_factor(
    lines: np.ndarray,
    amplitudes: np.ndarray,
    phases: np.ndarray,
    N: int,
    clip_iterations: int = 30,
    clip_level: float = 0.9,
    p_schedule: tuple[float, ...] = (8.0, 32.0, 128.0),
    max_iterations: int = 60,
) -> np.ndarray:
    """Lower the crest factor of multisines by changing their phases only.

    The amplitude spectrum stays exactly as given (only phases are free). Two stages,
    each started from the best phases found so far:

    1. Clipping (time/frequency swapping): clip the signal at ``clip_level`` times its
       peak, take the phases of the clipped signal's DFT at the excited lines, rebuild
       the multisine with the original amplitudes; repeat.
    2. L-infinity by Lp continuation: minimise ``||x||_p`` over the phases by
       nonlinear conjugate gradients (analytic gradient by FFT) for increasing ``p``;
       ``||x||_p`` tends to the peak as ``p`` grows.

    The phases of the lowest peak met along the way are returned, so the result is
    never worse than the start. Deterministic: no random choices.

    Parameters
    ----------
    lines : ndarray of int, shape (F,)
    amplitudes : ndarray, shape (F,)
    phases : ndarray, shape (R, F) or (F,)
        Starting phases [rad] (e.g. random).
    N : int
        Samples per period.
    clip_iterations : int
        Iterations of stage 1 (0 skips it).
    clip_level : float
        Clipping level relative to the current peak, in (0, 1).
    p_schedule : tuple of float
        The exponents of stage 2 (empty skips it).
    max_iterations : int
        Conjugate-gradient iterations per exponent.

    Returns
    -------
    ndarray, same shape as ``phases``
        Phases in ``[0, 2 pi)`` [rad].
    """
    if not 0.0 < clip_level < 1.0:
        raise CubliError(f"clip_level must be between 0 and 1, got {clip_level}")
    lines = np.asarray(lines, dtype=np.int64)
    amplitudes = np.asarray(amplitudes, dtype=float)
    start = np.asarray(phases, dtype=float)
    best = _BestPhases(lines, amplitudes, np.atleast_2d(start).copy(), N)
    _clipping_stage(best, lines, amplitudes, N, int(clip_iterations), clip_level)
    _lp_stage(best, lines, amplitudes, N, p_schedule, int(max_iterations))
    out = np.mod(best.phases, 2.0 * np.pi)
    return out.reshape(start.shape)


class _BestPhases:
    """Per realization, the phases of the lowest peak met so far (updated in place)."""

    def __init__(self, lines: np.ndarray, amplitudes: np.ndarray, phi: np.ndarray,
                 N: int) -> None:
        self.phases = phi.copy()
        self.peaks = np.max(np.abs(multisine(lines, amplitudes, phi, N)), axis=-1)

    def keep(self, cand: np.ndarray, peak: np.ndarray) -> None:
        """Take the rows of ``cand`` whose ``peak`` is lower than the best so far."""
        better = peak < self.peaks
        self.phases[better] = cand[better]
        self.peaks[better] = peak[better]


def _clipping_stage(best: _BestPhases, lines: np.ndarray, amplitudes: np.ndarray, N: int,
                    iterations: int, clip_level: float) -> None:
    """Stage 1 of :func:`minimize_crest_factor`: clip, keep the DFT phases, rebuild."""
    x = multisine(lines, amplitudes, best.phases, N)
    for _ in range(iterations):
        peak = np.max(np.abs(x), axis=-1, keepdims=True)
        level = clip_level * peak
        X = np.fft.rfft(np.clip(x, -level, level), axis=-1)
        phi = np.angle(X[:, lines]) + np.pi / 2
        x = multisine(lines, amplitudes, phi, N)
        best.keep(phi, np.max(np.abs(x), axis=-1))


def _lp_stage(best: _BestPhases, lines: np.ndarray, amplitudes: np.ndarray, N: int,
              p_schedule: tuple[float, ...], max_iterations: int) -> None:
    """Stage 2 of :func:`minimize_crest_factor`: CG on ``||x||_p`` for increasing ``p``."""
    from scipy.optimize import minimize

    R = best.phases.shape[0]
    for p in p_schedule:

        def fun(v: np.ndarray, p: float = float(p)) -> tuple[float, np.ndarray]:
            value, grad, peak, _ = _lp_objective(v, lines, amplitudes, N, R, p)
            best.keep(v.reshape(R, -1), peak)
            return value, grad

        res = minimize(fun, best.phases.reshape(-1), jac=True, method="CG",
                       options={"maxiter": max_iterations})
        phi = res.x.reshape(R, -1)
        best.keep(phi, np.max(np.abs(multisine(lines, amplitudes, phi, N)), axis=-1))


# --------------------------------------------------------------------------- the design


#: Crest factor that ``--phases minimized`` reliably reaches on flat spectra (measured
#: 1.38-1.43 on the default design): the --max-current check suggests minimized phases
#: only when this crest would fit.
MINIMIZED_CREST = 1.45
