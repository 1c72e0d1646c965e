"""Rotations and kinematics of the 3D Cubli (Euler angles, quaternions)."""

from __future__ import annotations

import math

import numpy as np

# --------------------------------------------------------------------------- rotations


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``[v x]`` with ``skew(a) @ b == cross(a, b)``; v (..., 3)."""
    v = np.asarray(v, dtype=float)
    z = np.zeros_like(v[..., 0])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def euler_to_rotation(phi: np.ndarray) -> np.ndarray:
    """``I_B R = exp(e3 alpha) exp(e2 beta) exp(e1 gamma)`` (paper eq. 1).

    Parameters
    ----------
    phi : ndarray, shape (..., 3)
        ``(alpha, beta, gamma)`` yaw, pitch, roll [rad].

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    phi = np.asarray(phi, dtype=float)
    ca, cb, cg = np.cos(phi[..., 0]), np.cos(phi[..., 1]), np.cos(phi[..., 2])
    sa, sb, sg = np.sin(phi[..., 0]), np.sin(phi[..., 1]), np.sin(phi[..., 2])
    return np.stack(
        [
            np.stack([ca * cb, ca * sb * sg - sa * cg, ca * sb * cg + sa * sg], -1),
            np.stack([sa * cb, sa * sb * sg + ca * cg, sa * sb * cg - ca * sg], -1),
            np.stack([-sb, cb * sg, cb * cg], -1),
        ],
        -2,
    )


def rotation_to_euler(R: np.ndarray) -> np.ndarray:
    """Euler zyx angles ``(alpha, beta, gamma)`` [rad] of rotation matrices (..., 3, 3).

    ``beta`` is in [-pi/2, pi/2]; at ``|beta| = pi/2`` (gimbal lock of the Euler
    representation only) ``alpha`` and ``gamma`` are not unique.
    """
    R = np.asarray(R, dtype=float)
    beta = np.arctan2(-R[..., 2, 0], np.hypot(R[..., 2, 1], R[..., 2, 2]))
    gamma = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    alpha = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([alpha, beta, gamma], -1)


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) (scalar first; normalised here)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), scalar first and ``q_w >= 0``, of rotation matrices."""
    R = np.asarray(R, dtype=float)
    # Shepperd's method, choosing the largest of four candidates for accuracy
    tr = np.trace(R, axis1=-2, axis2=-1)
    cand = np.stack([tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], -1)
    i = np.argmax(cand, axis=-1)
    r = R
    # case 0: trace largest
    s0 = np.sqrt(np.maximum(1 + tr, 1e-300)) * 2
    q0 = np.stack(
        [0.25 * s0, (r[..., 2, 1] - r[..., 1, 2]) / s0, (r[..., 0, 2] - r[..., 2, 0]) / s0,
         (r[..., 1, 0] - r[..., 0, 1]) / s0], -1)
    s1 = np.sqrt(np.maximum(1 + r[..., 0, 0] - r[..., 1, 1] - r[..., 2, 2], 1e-300)) * 2
    q1 = np.stack(
        [(r[..., 2, 1] - r[..., 1, 2]) / s1, 0.25 * s1, (r[..., 0, 1] + r[..., 1, 0]) / s1,
         (r[..., 0, 2] + r[..., 2, 0]) / s1], -1)
    s2 = np.sqrt(np.maximum(1 + r[..., 1, 1] - r[..., 0, 0] - r[..., 2, 2], 1e-300)) * 2
    q2 = np.stack(
        [(r[..., 0, 2] - r[..., 2, 0]) / s2, (r[..., 0, 1] + r[..., 1, 0]) / s2, 0.25 * s2,
         (r[..., 1, 2] + r[..., 2, 1]) / s2], -1)
    s3 = np.sqrt(np.maximum(1 + r[..., 2, 2] - r[..., 0, 0] - r[..., 1, 1], 1e-300)) * 2
    q3 = np.stack(
        [(r[..., 1, 0] - r[..., 0, 1]) / s3, (r[..., 0, 2] + r[..., 2, 0]) / s3,
         (r[..., 1, 2] + r[..., 2, 1]) / s3, 0.25 * s3], -1)
    out = np.choose(i[..., None], [q0, q1, q2, q3])
    out = out / np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(out[..., :1] < 0, -out, out)


def euler_to_quat(phi: np.ndarray) -> np.ndarray:
    """Quaternion (..., 4) of Euler zyx angles (..., 3) [rad]."""
    phi = np.asarray(phi, dtype=float)
    ha, hb, hg = phi[..., 0] / 2, phi[..., 1] / 2, phi[..., 2] / 2
    qa = np.stack([np.cos(ha), 0 * ha, 0 * ha, np.sin(ha)], -1)
    qb = np.stack([np.cos(hb), 0 * hb, np.sin(hb), 0 * hb], -1)
    qg = np.stack([np.cos(hg), np.sin(hg), 0 * hg, 0 * hg], -1)
    return quat_mul(quat_mul(qa, qb), qg)


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Euler zyx angles (..., 3) [rad] of quaternions (..., 4)."""
    return rotation_to_euler(quat_to_rotation(q))


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p (x) q`` of quaternions (..., 4), scalar first."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - np.sum(pv * qv, -1, keepdims=True)
    v = pw * qv + qw * pv + np.cross(pv, qv)
    return np.concatenate([w, v], -1)


def kinematics_matrix(phi: np.ndarray) -> np.ndarray:
    """``E(phi)`` of paper eq. (17): ``omega_h = E(phi) d phi / dt``; phi (..., 3)."""
    phi = np.asarray(phi, dtype=float)
    sb, cb = np.sin(phi[..., 1]), np.cos(phi[..., 1])
    sg, cg = np.sin(phi[..., 2]), np.cos(phi[..., 2])
    z, o = np.zeros_like(sb), np.ones_like(sb)
    return np.stack(
        [np.stack([-sb, z, o], -1), np.stack([sg * cb, cg, z], -1),
         np.stack([cg * cb, -sg, z], -1)], -2)


def kinematics_inverse(phi: np.ndarray) -> np.ndarray:
    """``F(phi) = E(phi)^-1`` of paper eq. (19): ``d phi / dt = F omega_h``; phi (..., 3)."""
    phi = np.asarray(phi, dtype=float)
    sb, cb = np.sin(phi[..., 1]), np.cos(phi[..., 1])
    sg, cg = np.sin(phi[..., 2]), np.cos(phi[..., 2])
    z, o = np.zeros_like(sb), np.ones_like(sb)
    return np.stack(
        [np.stack([z, sg / cb, cg / cb], -1), np.stack([z, cg, -sg], -1),
         np.stack([o, sg * sb / cb, cg * sb / cb], -1)], -2)


def gravity_body(phi: np.ndarray, g0: float = 9.81) -> np.ndarray:
    """Gravity in {B}, ``g(phi) = g0 (s(beta), -s(gamma) c(beta), -c(gamma) c(beta))`` (eq. 15)."""
    phi = np.asarray(phi, dtype=float)
    sb, cb = np.sin(phi[..., 1]), np.cos(phi[..., 1])
    sg, cg = np.sin(phi[..., 2]), np.cos(phi[..., 2])
    return g0 * np.stack([sb, -sg * cb, -cg * cb], -1)


def dgravity_dphi(phi: np.ndarray, g0: float = 9.81) -> np.ndarray:
    """Jacobian ``d g / d phi`` (3, 3) of eq. (15) (the paper's print omits the factor g0)."""
    _, b, c = np.asarray(phi, dtype=float)
    sb, cb, sg, cg = math.sin(b), math.cos(b), math.sin(c), math.cos(c)
    return g0 * np.array([[0.0, cb, 0.0], [0.0, sb * sg, -cb * cg], [0.0, sb * cg, cb * sg]])


def euler_from_gravity(g_b: np.ndarray, alpha: float | np.ndarray = 0.0) -> np.ndarray:
    """Euler angles whose gravity (eq. 15) points along ``g_b`` (..., 3), yaw ``alpha``.

    ``beta = atan2(g1, hypot(g2, g3))``, ``gamma = atan2(-g2, -g3)``; only the direction
    of ``g_b`` matters.
    """
    g_b = np.asarray(g_b, dtype=float)
    beta = np.arctan2(g_b[..., 0], np.hypot(g_b[..., 1], g_b[..., 2]))
    gamma = np.arctan2(-g_b[..., 1], -g_b[..., 2])
    return np.stack([np.broadcast_to(alpha, beta.shape).astype(float), beta, gamma], -1)
