"""The nominal edge LQR, its loop margins and the closed-loop FRF."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from cubli_sysid.edge.model import _frf_from_discrete, delay_augmented, discretize, frf_sampled
from cubli_sysid.edge.params import EdgeParams

# --------------------------------------------------------------------------- control


@dataclass(frozen=True)
class LQRDesign:
    """A discrete LQR for the edge: ``u_k = r_k - K x_k``.

    Attributes
    ----------
    K : ndarray, shape (3,)
        Feedback gain [A/rad, A s/rad, A s/rad].
    Q : ndarray (3, 3)
    R : float
    fs : float
        Controller rate [Hz].
    closed_loop_poles : ndarray
        Eigenvalues of ``A_d - B_d K`` (z-plane).
    gain_margin : tuple of float
        Lower and upper factors on the loop gain at the plant input that keep the
        closed loop stable (the controller tolerates any gain factor in between).
    phase_margin_deg : float
        Phase margin of the loop broken at the plant input [deg].
    """

    K: np.ndarray
    Q: np.ndarray
    R: float
    fs: float
    closed_loop_poles: np.ndarray
    gain_margin: tuple[float, float]
    phase_margin_deg: float


#: Bryson's-rule scales of the nominal LQR: the largest acceptable tilt [rad], housing
#: rate [rad/s] and wheel rate [rad/s], and current [A].
LQR_SCALES = {"theta_h": 0.02, "omega_h": 0.5, "omega_w": 20.0, "u": 1.0}


def lqr_edge(
    params: EdgeParams,
    fs: float = 50.0,
    Q: np.ndarray | None = None,
    R: float | None = None,
) -> LQRDesign:
    """Nominal discrete LQR of the edge (``scipy.linalg.solve_discrete_are``).

    Default weights follow Bryson's rule with :data:`LQR_SCALES`:
    ``Q = diag(1/0.02^2, 1/0.5^2, 1/20^2)`` (tilt 0.02 rad, housing rate 0.5 rad/s,
    wheel rate 20 rad/s, which brings the wheel-speed mode to about 1.3 s) and
    ``R = 1/1^2`` (current 1 A). The design uses the delay-free ZOH model at ``fs``.

    Returns
    -------
    LQRDesign
        Gain ``K`` (``u = r - K x``), closed-loop poles and stability margins.
    """
    if Q is None:
        Q = np.diag(
            [
                1 / LQR_SCALES["theta_h"] ** 2,
                1 / LQR_SCALES["omega_h"] ** 2,
                1 / LQR_SCALES["omega_w"] ** 2,
            ]
        )
    if R is None:
        R = 1 / LQR_SCALES["u"] ** 2
    dm = discretize(params, fs, tau=0.0)
    Ad, Bd = dm.A_d, dm.B_d[:, None]
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, np.array([[R]]))
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)[0]
    poles = np.linalg.eigvals(Ad - Bd @ K[None, :])
    gm, pm = loop_margins(params, K, fs)
    return LQRDesign(K, np.asarray(Q), float(R), float(fs), poles, gm, pm)


def loop_margins(
    params: EdgeParams, K: np.ndarray, fs: float, n_freq: int = 20000
) -> tuple[tuple[float, float], float]:
    """Gain and phase margins of the loop ``L(z) = K G(z)`` broken at the plant input.

    ``G(z) = (zI - A_d)^-1 (B_0 + B_1 z^-1) z^-d`` includes the input delay
    ``params.tau`` (``(zI - A_d)^-1 B_d`` without delay).

    Returns
    -------
    gain_margin : (float, float)
        Smallest and largest factor ``k`` for which the loop ``u_k = -k K x_k`` stays
        stable (bisection on the spectral radius of the delay-augmented closed loop,
        see :func:`delay_augmented`).
    phase_margin_deg : float
        Smallest distance [deg] of ``arg L`` from -180 deg where ``|L| = 1``
        (``inf`` if ``|L|`` never crosses 1).
    """
    dm = discretize(params, fs, tau=params.tau)
    Phi, Gam = delay_augmented(dm)
    K = np.asarray(K, dtype=float)
    K_aug = np.concatenate([K, np.zeros(Phi.shape[0] - K.size)])

    def stable(k: float) -> bool:
        return bool(np.max(np.abs(np.linalg.eigvals(Phi - k * np.outer(Gam, K_aug)))) < 1.0)

    def edge(lo: float, hi: float) -> float:  # lo stable, hi unstable
        for _ in range(60):
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if stable(mid) else (lo, mid)
        return lo

    if not stable(1.0):
        return (float("nan"), float("nan")), float("nan")
    upper = edge(1.0, 1e6) if not stable(1e6) else float("inf")
    lower = edge(1.0, 1e-6) if not stable(1e-6) else 0.0
    f = np.linspace(1e-4, fs / 2, n_freq)
    L = K @ _frf_from_discrete(dm, np.exp(2j * np.pi * f / fs))
    mag = np.abs(L)
    cross = np.flatnonzero(np.diff(np.sign(mag - 1.0)) != 0)
    if cross.size == 0:
        return (lower, upper), float("inf")
    ph = np.degrees(np.angle(-L[cross]))  # distance from -180 deg
    return (lower, upper), float(np.min(np.abs(ph)))


def closed_loop_frf(
    params: EdgeParams, K: np.ndarray, f: np.ndarray, fs: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sampled-data closed-loop responses from the reference ``r`` to ``u`` and ``y``.

    With ``u = r - K y`` and ``y = G u``: ``U/R = 1 / (1 + K G)``, ``Y/R = G U/R``.

    Returns
    -------
    U_over_R : ndarray (F,), complex
    Y_over_R : ndarray (3, F), complex
    """
    G = frf_sampled(params, f, fs)
    S = 1.0 / (1.0 + np.asarray(K) @ G)
    return S, G * S
