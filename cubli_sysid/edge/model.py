"""The edge model: nonlinear dynamics, linearisation, sampled-data (ZOH) model and FRFs."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from cubli_sysid.edge.params import EdgeParams
from cubli_sysid.errors import CubliError

# --------------------------------------------------------------------------- dynamics


def rhs(x: np.ndarray, u: np.ndarray, params: EdgeParams, friction_eps: float = 1e-2) -> np.ndarray:
    """Nonlinear edge dynamics ``dx/dt = f(x, u)``, vectorised over many states.

    Parameters
    ----------
    x : ndarray, shape (..., 3)
        States ``(theta_h [rad], omega_h [rad/s], omega_w [rad/s])``.
    u : ndarray, shape (...)
        Motor current actually applied [A] (any delay is the caller's business).
    params : EdgeParams
    friction_eps : float
        Wheel speed [rad/s] over which the Coulomb friction ``C_c sign(omega_w)`` is
        smoothed as ``C_c tanh(omega_w / friction_eps)`` (keeps the ODE integrable).

    Returns
    -------
    ndarray, shape (..., 3)
        ``(d theta_h, d omega_h, d omega_w)`` [rad/s, rad/s^2, rad/s^2].
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    theta, omega_w = x[..., 0], x[..., 2]
    torque = params.K_m * u - params.C_w * omega_w
    if params.C_c:
        torque = torque - params.C_c * np.tanh(omega_w / friction_eps)
    domega_h = (params.mgl * np.sin(theta) - torque) / params.Theta_hat
    domega_w = torque / params.Theta_w - domega_h
    return np.stack([x[..., 1], domega_h, domega_w], axis=-1)


def _primitives(params: EdgeParams) -> dict[str, float]:
    return {
        "a": 1.0 / params.Theta_hat,  # 1/Theta_hat
        "w": 1.0 / params.Theta_w,  # 1/Theta_w
        "mgl": params.mgl,
        "K_m": params.K_m,
        "C_w": params.C_w,
    }


def _ab_from_primitives(a: float, w: float, mgl: float, K_m: float, C_w: float):
    A = np.array(
        [
            [0.0, 1.0, 0.0],
            [mgl * a, 0.0, C_w * a],
            [-mgl * a, 0.0, -C_w * (a + w)],
        ]
    )
    B = np.array([0.0, -K_m * a, K_m * (a + w)])
    return A, B


def linearize(params: EdgeParams) -> tuple[np.ndarray, np.ndarray]:
    """Linearisation at upright (paper eq. 23).

    Returns
    -------
    A : ndarray, shape (3, 3)
        ``[[0, 1, 0], [mgl/Th, 0, C_w/Th], [-mgl/Th, 0, -C_w (1/Th + 1/Theta_w)]]``.
    B : ndarray, shape (3,)
        ``[0, -K_m/Th, K_m (1/Th + 1/Theta_w)]``, ``Th = Theta_hat``.

    Notes
    -----
    Coulomb friction is not part of the linear model (it is a nonlinearity whose
    effect the FRF shows as stochastic distortion).
    """
    return _ab_from_primitives(**_primitives(params))


def _primitive_derivatives(params: EdgeParams, name: str) -> dict[str, float]:
    """d(primitive)/d(name) for the primitives of :func:`_primitives`."""
    a, w = 1.0 / params.Theta_hat, 1.0 / params.Theta_w
    d = {"a": 0.0, "w": 0.0, "mgl": 0.0, "K_m": 0.0, "C_w": 0.0}
    if name == "K_m":
        d["K_m"] = 1.0
    elif name == "C_w":
        d["C_w"] = 1.0
    elif name == "Theta":
        d["a"] = -(a**2)
    elif name == "Theta_w":
        d["a"] = a**2
        d["w"] = -(w**2)
    elif name == "l_h":
        d["mgl"] = params.g0 * params.m_h
    elif name == "l_w":
        d["mgl"] = params.g0 * params.m_w
    elif name == "m_h":
        d["mgl"] = params.g0 * params.l_h
    elif name == "m_w":
        d["mgl"] = params.g0 * params.l_w
    elif name == "g0":
        d["mgl"] = params.m_h * params.l_h + params.m_w * params.l_w
    else:
        raise CubliError(f"no sensitivity for parameter {name!r}")
    return d


def linearize_derivative(params: EdgeParams, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Analytic derivatives ``dA/d name``, ``dB/d name`` of :func:`linearize`."""
    p = _primitives(params)
    dp = _primitive_derivatives(params, name)
    a, w, mgl, K_m, C_w = p["a"], p["w"], p["mgl"], p["K_m"], p["C_w"]
    da, dw, dmgl, dK, dC = dp["a"], dp["w"], dp["mgl"], dp["K_m"], dp["C_w"]
    dA = np.array(
        [
            [0.0, 0.0, 0.0],
            [dmgl * a + mgl * da, 0.0, dC * a + C_w * da],
            [-(dmgl * a + mgl * da), 0.0, -(dC * (a + w) + C_w * (da + dw))],
        ]
    )
    dB = np.array([0.0, -(dK * a + K_m * da), dK * (a + w) + K_m * (da + dw)])
    return dA, dB


# --------------------------------------------------------------------------- discretisation


def _hold_blocks(A: np.ndarray, B: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """``(expm(A t), int_0^t expm(A s) ds B)`` via one block matrix exponential."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = B
    E = scipy.linalg.expm(M * t)
    return E[:n, :n], E[:n, n]


def _hold_blocks_derivative(
    A: np.ndarray, B: np.ndarray, dA: np.ndarray, dB: np.ndarray, t: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Blocks of :func:`_hold_blocks` and their derivatives (Frechet derivative of expm)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    dM = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, B
    dM[:n, :n], dM[:n, n] = dA, dB
    E, dE = scipy.linalg.expm_frechet(M * t, dM * t)
    return E[:n, :n], E[:n, n], dE[:n, :n], dE[:n, n]


@dataclass(frozen=True)
class DiscreteModel:
    """Exact zero-order-hold discretisation with an input delay.

    ``x[k+1] = A_d x[k] + B_0 u[k - d] + B_1 u[k - d - 1]``, where the delay is
    ``tau = d T + tau_f`` with ``0 <= tau_f < T``. Without delay ``B_0 = B_d`` and
    ``B_1 = 0``.

    Attributes
    ----------
    A_d : ndarray (3, 3)
    B_0, B_1 : ndarray (3,)
    d : int
        Whole samples of delay.
    T : float
        Sample time [s].
    """

    A_d: np.ndarray
    B_0: np.ndarray
    B_1: np.ndarray
    d: int
    T: float

    @property
    def B_d(self) -> np.ndarray:
        """Total input matrix ``B_0 + B_1`` (the ZOH ``B_d`` when there is no delay)."""
        return self.B_0 + self.B_1


def delay_augmented(dm: DiscreteModel) -> tuple[np.ndarray, np.ndarray]:
    """State-space form of a delayed :class:`DiscreteModel` without delayed inputs.

    The state is ``(x_k, u_{k-1}, ..., u_{k-d-1})`` (3 + d + 1 entries) and
    ``xi_{k+1} = Phi xi_k + Gamma u_k``; without delay the extra entry ``u_{k-1}``
    does not act on ``x``.

    Returns
    -------
    Phi : ndarray, shape (4 + d, 4 + d)
    Gamma : ndarray, shape (4 + d,)
    """
    n, d = dm.A_d.shape[0], dm.d
    m = n + d + 1
    Phi = np.zeros((m, m))
    Gam = np.zeros(m)
    Phi[:n, :n] = dm.A_d
    if d == 0:
        Gam[:n] = dm.B_0
    else:
        Phi[:n, n + d - 1] = dm.B_0
    Phi[:n, n + d] += dm.B_1
    Gam[n] = 1.0
    for i in range(1, d + 1):
        Phi[n + i, n + i - 1] = 1.0
    return Phi, Gam


def closed_loop_spectral_radius(params: EdgeParams, K: np.ndarray, fs: float) -> float:
    """Spectral radius of the linearised loop ``u_k = -K x_k`` on the plant ``params``.

    The plant's input delay ``params.tau`` is included (:func:`delay_augmented`), so a
    controller designed without it can be checked against a delayed plant. Below 1 the
    loop is stable.
    """
    Phi, Gam = delay_augmented(discretize(params, fs))
    Kx = np.zeros(Phi.shape[0])
    Kx[:3] = np.asarray(K, dtype=float)
    return float(np.max(np.abs(np.linalg.eigvals(Phi - np.outer(Gam, Kx)))))


def split_delay(tau: float, T: float) -> tuple[int, float]:
    """Split a delay ``tau`` [s] into whole samples ``d`` and a fraction ``0 <= tau_f < T``."""
    d = int(math.floor(tau / T + 1e-12))
    tau_f = tau - d * T
    if tau_f < 1e-12 * T:
        tau_f = 0.0
    return d, tau_f


def discretize(params: EdgeParams, fs: float, tau: float | None = None) -> DiscreteModel:
    """Exact ZOH discretisation of :func:`linearize` at sample rate ``fs`` [Hz].

    Parameters
    ----------
    params : EdgeParams
    fs : float
        Sample rate [Hz]; ``T = 1/fs``.
    tau : float, optional
        Input delay [s], any value >= 0 (fractional samples included); default
        ``params.tau``.
    """
    if fs <= 0:
        raise CubliError(f"sample rate must be > 0 Hz, got {fs}")
    T = 1.0 / fs
    tau = params.tau if tau is None else float(tau)
    if tau < 0:
        raise CubliError(f"delay must be >= 0 s, got {tau}")
    A, B = linearize(params)
    d, tau_f = split_delay(tau, T)
    if tau_f == 0.0:
        A_d, B_d = _hold_blocks(A, B, T)
        return DiscreteModel(A_d, B_d, np.zeros(3), d, T)
    A_d, _ = _hold_blocks(A, B, T)
    Phi_late, Gam_late = _hold_blocks(A, B, T - tau_f)
    _, Gam_early = _hold_blocks(A, B, tau_f)
    # Over [kT, kT + tau_f) the previous command acts, then the current one.
    return DiscreteModel(A_d, Gam_late, Phi_late @ Gam_early, d, T)


# --------------------------------------------------------------------------- FRFs


def _as_freqs(f: Sequence[float] | np.ndarray) -> np.ndarray:
    f = np.atleast_1d(np.asarray(f, dtype=float))
    if f.ndim != 1:
        raise CubliError("frequencies must be a 1-D array [Hz]")
    return f


def frf_continuous(params: EdgeParams, f: np.ndarray, tau: float | None = None) -> np.ndarray:
    """Continuous-time FRF ``G(j 2 pi f) = (sI - A)^-1 B e^{-s tau}`` (paper eq. 24, corrected).

    Parameters
    ----------
    params : EdgeParams
    f : array_like, shape (F,)
        Frequencies [Hz].
    tau : float, optional
        Input delay [s]; default ``params.tau``.

    Returns
    -------
    ndarray, shape (3, F), complex
        Rows ``theta_h/u`` [rad/A], ``omega_h/u`` [rad/s/A], ``omega_w/u`` [rad/s/A].
    """
    f = _as_freqs(f)
    tau = params.tau if tau is None else float(tau)
    A, B = linearize(params)
    s = 2j * np.pi * f
    M = s[:, None, None] * np.eye(3) - A
    G = np.linalg.solve(M, np.broadcast_to(B, (f.size, 3))[..., None])[..., 0]
    return (G * np.exp(-s * tau)[:, None]).T


def frf_sampled(
    params: EdgeParams, f: np.ndarray, fs: float, tau: float | None = None
) -> np.ndarray:
    """Sampled-data FRF ``(z I - A_d)^-1 B_d`` at ``z = exp(j 2 pi f / fs)``.

    This is what a periodic experiment measures when ``u`` is held over each sample
    (zero-order hold) and the outputs are sampled at the same instants. With an input
    delay ``tau = d T + tau_f`` it is ``(zI - A_d)^-1 (B_0 + B_1 z^-1) z^-d``.

    Parameters
    ----------
    params : EdgeParams
    f : array_like, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    tau : float, optional
        Input delay [s]; default ``params.tau``.

    Returns
    -------
    ndarray, shape (3, F), complex
        Same rows and units as :func:`frf_continuous`; numpy's FFT sign convention.
    """
    f = _as_freqs(f)
    dm = discretize(params, fs, tau)
    z = np.exp(2j * np.pi * f / fs)
    return _frf_from_discrete(dm, z)


def _frf_from_discrete(dm: DiscreteModel, z: np.ndarray) -> np.ndarray:
    M = z[:, None, None] * np.eye(3) - dm.A_d
    Bz = (dm.B_0[None, :] + dm.B_1[None, :] / z[:, None]) * (z ** (-dm.d))[:, None]
    return np.linalg.solve(M, Bz[..., None])[..., 0].T


def frf_sampled_sensitivity(
    params: EdgeParams,
    f: np.ndarray,
    fs: float,
    names: Sequence[str],
    tau: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sampled-data FRF and its analytic derivatives with respect to parameters.

    Parameters
    ----------
    params : EdgeParams
    f : array_like, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    names : sequence of str
        Parameter names (any of :data:`FIT_PARAMETERS` and ``m_h, m_w, l_w, g0``).
        ``"tau"`` is the input delay.
    tau : float, optional
        Input delay [s]; default ``params.tau``.

    Returns
    -------
    G : ndarray, shape (3, F), complex
    dG : ndarray, shape (len(names), 3, F), complex
        ``dG[i] = dG / d names[i]`` (per unit of that parameter).

    Notes
    -----
    The derivatives of ``A_d`` and the hold integrals come from the Frechet derivative
    of the matrix exponential of the augmented matrix ``[[A, B], [0, 0]]`` (exact, no
    finite differences). The delay derivative uses ``d Gamma(t)/dt = expm(A t) B``.
    """
    f = _as_freqs(f)
    if fs <= 0:
        raise CubliError(f"sample rate must be > 0 Hz, got {fs}")
    T = 1.0 / fs
    tau = params.tau if tau is None else float(tau)
    A, B = linearize(params)
    d, tau_f = split_delay(tau, T)
    z = np.exp(2j * np.pi * f / fs)
    dm = discretize(params, fs, tau)
    G = _frf_from_discrete(dm, z)
    M = z[:, None, None] * np.eye(3) - dm.A_d  # (F,3,3)
    Minv = np.linalg.inv(M)
    zd = z ** (-d)
    Bz = (dm.B_0[None, :] + dm.B_1[None, :] / z[:, None]) * zd[:, None]  # (F,3)
    X = np.einsum("fij,fj->fi", Minv, Bz)  # = G.T
    dG = np.zeros((len(names), 3, f.size), dtype=complex)
    for i, name in enumerate(names):
        if name == "tau":
            if tau_f == 0.0:
                # one-sided (right) derivative at whole samples: tau_f -> 0+
                Phi_late, _ = _hold_blocks(A, B, T)
                dB0 = -Phi_late @ B
                dB1 = dm.A_d @ B  # d/dtau_f of Phi(T - tau_f) Gamma(tau_f) at tau_f = 0
                dAd = np.zeros((3, 3))
            else:
                Phi_late, Gam_late = _hold_blocks(A, B, T - tau_f)
                _, Gam_early = _hold_blocks(A, B, tau_f)
                dB0 = -Phi_late @ B
                dB1 = -A @ Phi_late @ Gam_early + dm.A_d @ B
                dAd = np.zeros((3, 3))
        else:
            dA, dB = linearize_derivative(params, name)
            _, _, dAd, dGamT = _hold_blocks_derivative(A, B, dA, dB, T)
            if tau_f == 0.0:
                dB0, dB1 = dGamT, np.zeros(3)
            else:
                Pl, Gl, dPl, dGl = _hold_blocks_derivative(A, B, dA, dB, T - tau_f)
                _, Ge, _, dGe = _hold_blocks_derivative(A, B, dA, dB, tau_f)
                dB0 = dGl
                dB1 = dPl @ Ge + Pl @ dGe
        dBz = (dB0[None, :] + dB1[None, :] / z[:, None]) * zd[:, None]
        rhs_ = np.einsum("ij,fj->fi", dAd, X) + dBz
        dG[i] = np.einsum("fij,fj->fi", Minv, rhs_).T
    return G, dG
