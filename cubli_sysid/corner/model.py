"""The corner model: 3D dynamics (paper eq. 21), equilibria, linearisation."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cubli_sysid.corner.params import CornerParams
from cubli_sysid.corner.rotations import (
    dgravity_dphi,
    euler_from_gravity,
    euler_to_quat,
    euler_to_rotation,
    kinematics_inverse,
    quat_to_rotation,
)
from cubli_sysid.edge.params import EdgeParams
from cubli_sysid.errors import CubliError

# --------------------------------------------------------------------------- dynamics


_I1 = [1, 2, 0]


_I2 = [2, 0, 1]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` for (..., 3) arrays, several times faster on small inputs."""
    return a[..., _I1] * b[..., _I2] - a[..., _I2] * b[..., _I1]


def vertical_from_quat(q: np.ndarray) -> np.ndarray:
    """``B_I e3 = R(q)' e3`` (..., 3), the third row of the rotation matrix of q (..., 4)."""
    q = np.asarray(q, dtype=float)
    q = q / np.sqrt(np.sum(q * q, -1, keepdims=True))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)


def housing_torque(g_b: np.ndarray, omega_h: np.ndarray, omega_w: np.ndarray,
                   u: np.ndarray, p: CornerParams) -> np.ndarray:
    """Right-hand side of the housing equation (16), ``Theta_hat d omega_h = f``.

    ``f = Theta omega_h x omega_h + c x g + (Theta_w omega_w) x omega_h - (K_m u - C_w omega_w)``
    [N m]; all arguments (..., 3) in {B}.
    """
    g_b = np.asarray(g_b, dtype=float)
    omega_h = np.asarray(omega_h, dtype=float)
    L = omega_h @ p.Theta.T + p.Theta_w * omega_w  # Theta omega_h + Theta_w omega_w
    motor = p.K_m * u - p.C_w * omega_w
    return _cross(L, omega_h) + _cross(np.broadcast_to(p.c, g_b.shape), g_b) - motor


def accelerations(g_b: np.ndarray, omega_h: np.ndarray, omega_w: np.ndarray,
                  u: np.ndarray, p: CornerParams) -> tuple[np.ndarray, np.ndarray]:
    """``(d omega_h, d omega_w)`` [rad/s^2] from eq. (16); arguments (..., 3)."""
    f = housing_torque(g_b, omega_h, omega_w, u, p)
    dwh = f @ p.Theta_hat_inv.T
    dww = (p.K_m * u - p.C_w * omega_w) / p.Theta_w - dwh
    return dwh, dww


def rhs3d(x: np.ndarray, u: np.ndarray, p: CornerParams) -> np.ndarray:
    """Nonlinear corner dynamics ``dx/dt`` (eqs. 16, 17), vectorised over leading axes.

    Parameters
    ----------
    x : ndarray, shape (..., 10)
        ``(q (4), omega_h (3) [rad/s], omega_w (3) [rad/s])``, see the module docstring.
    u : ndarray, shape (..., 3)
        Motor currents actually applied [A].
    p : CornerParams

    Returns
    -------
    ndarray, shape (..., 10)
        ``(dq, d omega_h [rad/s^2], d omega_w [rad/s^2])``; ``dq = q (x) (0, omega_h) / 2``.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    q = x[..., 0:4]
    wh, ww = x[..., 4:7], x[..., 7:10]
    g_b = -p.g0 * vertical_from_quat(q)  # R^T (0, 0, -g0)
    dwh, dww = accelerations(g_b, wh, ww, u, p)
    qw, qv = q[..., :1], q[..., 1:]
    dq_w = -0.5 * np.sum(qv * wh, -1, keepdims=True)
    dq_v = 0.5 * (qw * wh + _cross(qv, wh))
    return np.concatenate([dq_w, dq_v, dwh, dww], -1)


def rk4_step(x: np.ndarray, u: np.ndarray, p: CornerParams, dt: float,
             substeps: int = 1) -> np.ndarray:
    """Advance :func:`rhs3d` by ``dt`` [s] with ``u`` held, classic Runge-Kutta 4.

    The quaternion is renormalised after the step.
    """
    h = dt / substeps
    for _ in range(substeps):
        k1 = rhs3d(x, u, p)
        k2 = rhs3d(x + 0.5 * h * k1, u, p)
        k3 = rhs3d(x + 0.5 * h * k2, u, p)
        k4 = rhs3d(x + h * k3, u, p)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    q = x[..., :4] / np.linalg.norm(x[..., :4], axis=-1, keepdims=True)
    return np.concatenate([q, x[..., 4:]], -1)


class _Scalar:
    """Plain-float constants of :func:`rhs3d` for the single-trajectory fast path."""

    def __init__(self, p: CornerParams) -> None:
        self.Th = [float(v) for v in p.Theta.ravel()]
        self.Ti = [float(v) for v in p.Theta_hat_inv.ravel()]
        self.Tw = [float(v) for v in p.Theta_w]
        self.K = [float(v) for v in p.K_m]
        self.C = [float(v) for v in p.C_w]
        self.c = [float(v) for v in p.c]
        self.g0 = float(p.g0)


def _rhs_scalar(x: list[float], u: list[float], k: _Scalar) -> list[float]:
    """:func:`rhs3d` for one state as Python floats (same equations, ~20x faster)."""
    qw, qx, qy, qz, w1, w2, w3, v1, v2, v3 = x
    n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    a, b, c_, d = qw * n, qx * n, qy * n, qz * n
    s = -k.g0
    g1, g2, g3 = s * 2 * (b * d - a * c_), s * 2 * (c_ * d + a * b), s * (1 - 2 * (b * b + c_ * c_))
    T, Tw = k.Th, k.Tw
    L1 = T[0] * w1 + T[1] * w2 + T[2] * w3 + Tw[0] * v1
    L2 = T[3] * w1 + T[4] * w2 + T[5] * w3 + Tw[1] * v2
    L3 = T[6] * w1 + T[7] * w2 + T[8] * w3 + Tw[2] * v3
    m1 = k.K[0] * u[0] - k.C[0] * v1
    m2 = k.K[1] * u[1] - k.C[1] * v2
    m3 = k.K[2] * u[2] - k.C[2] * v3
    c1, c2, c3 = k.c
    f1 = L2 * w3 - L3 * w2 + c2 * g3 - c3 * g2 - m1
    f2 = L3 * w1 - L1 * w3 + c3 * g1 - c1 * g3 - m2
    f3 = L1 * w2 - L2 * w1 + c1 * g2 - c2 * g1 - m3
    Ti = k.Ti
    a1 = Ti[0] * f1 + Ti[1] * f2 + Ti[2] * f3
    a2 = Ti[3] * f1 + Ti[4] * f2 + Ti[5] * f3
    a3 = Ti[6] * f1 + Ti[7] * f2 + Ti[8] * f3
    return [
        -0.5 * (qx * w1 + qy * w2 + qz * w3),
        0.5 * (qw * w1 + qy * w3 - qz * w2),
        0.5 * (qw * w2 + qz * w1 - qx * w3),
        0.5 * (qw * w3 + qx * w2 - qy * w1),
        a1, a2, a3,
        m1 / Tw[0] - a1, m2 / Tw[1] - a2, m3 / Tw[2] - a3,
    ]


def rk4_step_fast(x: np.ndarray, u: np.ndarray, p: CornerParams, dt: float,
                  substeps: int = 1, _const: _Scalar | None = None) -> np.ndarray:
    """:func:`rk4_step` for a single state (10,), with the plain-float right-hand side."""
    k = _Scalar(p) if _const is None else _const
    xs = [float(v) for v in x]
    us = [float(v) for v in u]
    h = dt / substeps
    for _ in range(substeps):
        k1 = _rhs_scalar(xs, us, k)
        k2 = _rhs_scalar([a + 0.5 * h * b for a, b in zip(xs, k1, strict=True)], us, k)
        k3 = _rhs_scalar([a + 0.5 * h * b for a, b in zip(xs, k2, strict=True)], us, k)
        k4 = _rhs_scalar([a + h * b for a, b in zip(xs, k3, strict=True)], us, k)
        xs = [a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
              for a, b1, b2, b3, b4 in zip(xs, k1, k2, k3, k4, strict=True)]
    out = np.array(xs)
    out[:4] /= np.linalg.norm(out[:4])
    return out


def state_from_euler(phi: np.ndarray, omega_h=(0.0, 0.0, 0.0),
                     omega_w=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Model state (..., 10) from Euler angles (..., 3) [rad] and rates [rad/s]."""
    q = euler_to_quat(phi)
    wh = np.broadcast_to(np.asarray(omega_h, dtype=float), q.shape[:-1] + (3,))
    ww = np.broadcast_to(np.asarray(omega_w, dtype=float), q.shape[:-1] + (3,))
    return np.concatenate([q, wh, ww], -1)


def energy(x: np.ndarray, p: CornerParams) -> np.ndarray:
    """Total mechanical energy [J] of states (..., 10): kinetic plus gravity (zero at O).

    ``T = omega_h' Theta omega_h / 2 + omega_h' Theta_w omega_w + omega_w' Theta_w omega_w / 2``,
    ``V = g0 c . (R' e3)``.
    """
    x = np.asarray(x, dtype=float)
    wh, ww = x[..., 4:7], x[..., 7:10]
    R = quat_to_rotation(x[..., :4])
    T = 0.5 * np.einsum("...i,ij,...j->...", wh, p.Theta, wh)
    T = T + np.sum(wh * p.Theta_w * ww, -1) + 0.5 * np.sum(p.Theta_w * ww**2, -1)
    V = p.g0 * (R[..., 2, :] @ p.c)
    return T + V


def angular_momentum(x: np.ndarray, p: CornerParams) -> np.ndarray:
    """Total angular momentum about O in {I}, (..., 3) [N m s].

    ``L = R (Theta omega_h + Theta_w omega_w)``.
    """
    x = np.asarray(x, dtype=float)
    wh, ww = x[..., 4:7], x[..., 7:10]
    R = quat_to_rotation(x[..., :4])
    L_b = wh @ p.Theta.T + p.Theta_w * ww
    return np.einsum("...ij,...j->...i", R, L_b)


# --------------------------------------------------------------------------- equilibria


def corner_equilibrium(p: CornerParams, alpha: float = 0.0) -> np.ndarray:
    """Upright corner equilibrium ``phi_0`` of eq. (18), ``M g(phi_0) = c x g = 0``.

    Of the two solutions (``g`` parallel or antiparallel to ``c``) the upright one,
    ``g = -g0 c / |c|`` (centre of mass above O), is returned; yaw is free (``alpha``).
    """
    return euler_from_gravity(-p.c / np.linalg.norm(p.c), alpha)


def edge_equilibrium(p: CornerParams, edge: int, alpha: float = 0.0) -> np.ndarray:
    """Upright equilibrium on the cube edge through O along ``B e_edge`` (0, 1 or 2).

    On an edge the body can only turn about that edge, so eq. (18) reduces to its
    component along the edge, ``e_k . (c x g) = 0``, with the edge horizontal
    (``e_k . g = 0``); the upright solution has ``g`` opposite to the part of ``c``
    perpendicular to the edge. The other components of ``c x g`` are taken by the
    ground's reaction torque.
    """
    k = _check_edge(edge)
    e = np.eye(3)[k]
    c_perp = p.c - (p.c @ e) * e
    if np.linalg.norm(c_perp) < 1e-12:
        raise CubliError(f"edge {edge}: centre of mass lies on the edge, no upright equilibrium")
    return euler_from_gravity(-c_perp / np.linalg.norm(c_perp), alpha)


def _check_edge(edge: int) -> int:
    if isinstance(edge, bool) or int(edge) != edge or not 0 <= int(edge) <= 2:
        raise CubliError(f"edge must be 0, 1 or 2 (the cube edge along B e1, e2, e3), got {edge}")
    return int(edge)


def edge_params(p: CornerParams, edge: int = 0) -> EdgeParams:
    """The edge model (:class:`cubli_sysid.models.EdgeParams`) of the 3D Cubli on one edge.

    Restricting eq. (16) to ``omega_h = theta_h' e_k``, ``omega_w = omega_wk e_k`` and
    projecting on ``e_k`` gives ``(Theta_kk - Theta_wk) theta_h'' = g0 |c_perp| sin(theta_h)
    + C_wk omega_wk - K_mk u_k``: so ``Theta = Theta[k, k]``, ``Theta_w = Theta_w[k]`` and
    ``mgl = g0 |c_perp|`` with ``c_perp`` the part of ``c`` perpendicular to the edge.

    The edge model lumps everything except wheel k into its "housing": ``m_w``, ``l_w``
    are wheel k's mass and distance from the edge, ``m_h`` the rest of the mass and
    ``l_h`` the effective lever that makes ``mgl`` exact.
    """
    k = _check_edge(edge)
    e = np.eye(3)[k]
    c_perp = p.c - (p.c @ e) * e
    rw = p.r_w[k] - (p.r_w[k] @ e) * e
    l_w = float(np.linalg.norm(rw))
    m_rest = p.m_total - float(p.m_w[k])
    l_h = (float(np.linalg.norm(c_perp)) - float(p.m_w[k]) * l_w) / m_rest
    if l_h <= 0:
        raise CubliError(f"edge {edge}: the rest of the body's lever is not positive ({l_h})")
    return EdgeParams(
        K_m=float(p.K_m[k]), C_w=float(p.C_w[k]), Theta=float(p.Theta[k, k]),
        Theta_w=float(p.Theta_w[k]), m_h=m_rest, m_w=float(p.m_w[k]), l_h=l_h, l_w=l_w,
        g0=p.g0, i_max=p.i_max,
    )


# --------------------------------------------------------------------------- linearisation


@dataclass(frozen=True, eq=False)
class Linearization:
    """Linearised corner dynamics (paper eq. 21) in ``x = (phi, omega_h, omega_w)``.

    Attributes
    ----------
    A : ndarray (9, 9)
    B : ndarray (9, 3)
    phi0 : ndarray (3,)
        Equilibrium Euler angles [rad].
    F : ndarray (3, 3)
        Eq. (19) at ``phi0``.
    """

    A: np.ndarray
    B: np.ndarray
    phi0: np.ndarray
    F: np.ndarray

    @property
    def A_hat(self) -> np.ndarray:
        """The 8 x 8 block without yaw (section VI), state ``(beta, gamma, omega_h, omega_w)``."""
        return self.A[1:, 1:]

    @property
    def B_hat(self) -> np.ndarray:
        """The 8 x 3 input matrix without the yaw row."""
        return self.B[1:]

    @property
    def A_alpha(self) -> np.ndarray:
        """First row without its first entry: ``d alpha = A_alpha x_hat`` (eq. 37)."""
        return self.A[0, 1:]


def linearize3d(p: CornerParams, phi0: np.ndarray | None = None) -> Linearization:
    """Closed-form linearisation (19)-(21) at an equilibrium (default: the corner one).

    ``A = [[0, F, 0], [Th^-1 M G, 0, Th^-1 C_w], [-Th^-1 M G, 0, -(Th^-1 + Tw^-1) C_w]]``,
    ``B = [0; -Th^-1 K_m; (Th^-1 + Tw^-1) K_m]`` with ``Th = Theta_hat``,
    ``Tw = diag(Theta_w)``, ``G = dg/dphi`` at ``phi0``, ``C_w, K_m`` diagonal.
    """
    phi0 = corner_equilibrium(p) if phi0 is None else np.asarray(phi0, dtype=float)
    F = kinematics_inverse(phi0)
    A, B = linear_system(F, p.Theta_hat, p.Theta_w, p.M @ dgravity_dphi(phi0, p.g0),
                         p.C_w, p.K_m)
    return Linearization(A, B, phi0, F)


def linear_system(F: np.ndarray, Theta_hat: np.ndarray, Theta_w: np.ndarray, MG: np.ndarray,
                  C_w: np.ndarray, K_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``A`` (9, 9) and ``B`` (9, 3) of eq. (21) from its blocks (see :func:`linearize3d`).

    Parameters
    ----------
    F : ndarray (3, 3)
        Eq. (19) at the equilibrium.
    Theta_hat : ndarray (3, 3)
        ``Theta - diag(Theta_w)`` [kg m^2].
    Theta_w, C_w, K_m : ndarray (3,)
        Wheel inertias [kg m^2], frictions [N m s/rad], torque constants [N m/A].
    MG : ndarray (3, 3)
        ``M dg/dphi`` at the equilibrium [N m/rad].
    """
    Thi = np.linalg.inv(Theta_hat)
    Twi = np.diag(1.0 / np.asarray(Theta_w))
    C, K = np.diag(C_w), np.diag(K_m)
    A = np.zeros((9, 9))
    A[0:3, 3:6] = F
    A[3:6, 0:3] = Thi @ MG
    A[3:6, 6:9] = Thi @ C
    A[6:9, 0:3] = -Thi @ MG
    A[6:9, 6:9] = -(Thi + Twi) @ C
    B = np.zeros((9, 3))
    B[3:6] = -Thi @ K
    B[6:9] = (Thi + Twi) @ K
    return A, B


# --------------------------------------------------------------------------- section VI


def vertical_in_body(phi0: np.ndarray) -> np.ndarray:
    """``B_I e3 = R(phi0)^T e3``, the inertial vertical in body coordinates."""
    return euler_to_rotation(phi0)[2, :]
