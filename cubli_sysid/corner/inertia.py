"""Principal moments and axes of the fitted inertia tensor, and the balance point of ``c``,
with their uncertainty propagated from the fit covariance (first order).

For a symmetric ``Theta`` with eigenpairs ``(lambda_k, v_k)``, a perturbation ``dTheta``
moves (first-order perturbation theory, distinct eigenvalues)

    d lambda_k = v_k' dTheta v_k
    d v_k      = sum_{j != k} v_j (v_j' dTheta v_k) / (lambda_k - lambda_j)

so the std of a principal axis grows as the gap to the nearest other moment closes. When
two moments are not resolved (their difference within a few std) the two axes in their
plane are not determined by the data: :attr:`PrincipalAxes.resolved` says so, and the
first-order std no longer describes them. For the nominal cube two moments are equal (the
axes perpendicular to the diagonal), so a real Cubli's pair is resolved only by the part of
its cross couplings that breaks that symmetry.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cubli_sysid.corner.fitparams import THETA_ENTRIES
from cubli_sysid.corner.rotations import euler_from_gravity

#: Names of the six independent entries, in the order of the vectors below.
THETA_NAMES: tuple[str, ...] = tuple(THETA_ENTRIES)


def theta_matrix(theta6: Sequence[float]) -> np.ndarray:
    """The symmetric 3 x 3 tensor of ``(Theta_11, Theta_22, Theta_33, Theta_12, Theta_13,
    Theta_23)`` [kg m^2]."""
    t = np.asarray(theta6, dtype=float)
    T = np.zeros((3, 3))
    for v, (i, j) in zip(t, THETA_ENTRIES.values(), strict=True):
        T[i, j] = T[j, i] = v
    return T


def _entry_matrices() -> np.ndarray:
    """``dTheta / d theta_e`` for the six entries, (6, 3, 3)."""
    E = np.zeros((6, 3, 3))
    for e, (i, j) in enumerate(THETA_ENTRIES.values()):
        E[e, i, j] = E[e, j, i] = 1.0
    return E


@dataclass(frozen=True, eq=False)
class PrincipalAxes:
    """Principal moments and axes of an inertia tensor, with first-order uncertainty.

    Attributes
    ----------
    moments : ndarray (3,)
        Eigenvalues, ascending [kg m^2].
    axes : ndarray (3, 3)
        Column k is the unit axis of ``moments[k]`` in {B}, signed so that its largest
        component is positive.
    moments_cov : ndarray (3, 3)
        Covariance of the moments [kg^2 m^4].
    axes_cov : ndarray (3, 3, 3)
        ``axes_cov[k]``: covariance of the components of axis k.
    axes_std_deg : ndarray (3,)
        RMS angle by which axis k moves, ``sqrt(E |d v_k|^2)`` [deg] (small angles).
    gap_z : ndarray (3,)
        Distance of each moment to the nearest other one, in std of that difference.
    """

    moments: np.ndarray
    axes: np.ndarray
    moments_cov: np.ndarray
    axes_cov: np.ndarray
    axes_std_deg: np.ndarray
    gap_z: np.ndarray

    @property
    def moments_std(self) -> np.ndarray:
        """Std of the moments [kg m^2]."""
        return np.sqrt(np.diag(self.moments_cov))

    @property
    def axes_std(self) -> np.ndarray:
        """(3, 3): column k the std of the components of axis k."""
        return np.sqrt(np.stack([np.diag(c) for c in self.axes_cov], axis=1))

    def resolved(self, z: float = 3.0) -> np.ndarray:
        """(3,) bool: the axis is determined (its moment more than ``z`` std from the
        others); an unresolved axis's direction, and its std, mean nothing."""
        return self.gap_z > z


def principal_axes(theta6: Sequence[float], cov6: np.ndarray | None = None) -> PrincipalAxes:
    """Principal moments and axes of ``theta6`` with their covariance from ``cov6``.

    Parameters
    ----------
    theta6 : sequence of 6 floats
        ``Theta_11, Theta_22, Theta_33, Theta_12, Theta_13, Theta_23`` [kg m^2].
    cov6 : ndarray (6, 6), optional
        Their covariance (zeros for fixed entries); default zero.
    """
    T = theta_matrix(theta6)
    cov6 = np.zeros((6, 6)) if cov6 is None else np.asarray(cov6, dtype=float)
    lam, V = np.linalg.eigh(T)
    for k in range(3):  # a definite sign: largest component positive
        if V[np.argmax(np.abs(V[:, k])), k] < 0:
            V[:, k] = -V[:, k]
    E = _entry_matrices()
    # d lambda_k / d theta_e = v_k' E_e v_k ; the coupling v_j' E_e v_k
    P = np.einsum("aj,eab,bk->ejk", V, E, V)  # (6, 3, 3)
    J_lam = np.stack([P[:, k, k] for k in range(3)])  # (3, 6)
    mcov = J_lam @ cov6 @ J_lam.T
    acov, astd = np.zeros((3, 3, 3)), np.zeros(3)
    gap = np.full(3, np.inf)
    for k in range(3):
        D = np.zeros((3, 6))  # d v_k / d theta
        ang = 0.0
        for j in range(3):
            if j == k:
                continue
            dl = lam[k] - lam[j]
            a = P[:, j, k] / dl if dl != 0 else np.full(6, np.inf)
            D += np.outer(V[:, j], a)
            ang += float(a @ cov6 @ a) if np.all(np.isfinite(a)) else np.inf
            g = J_lam[k] - J_lam[j]
            sd = float(np.sqrt(max(g @ cov6 @ g, 0.0)))
            gap[k] = min(gap[k], abs(dl) / sd if sd > 0 else np.inf)
        acov[k] = D @ cov6 @ D.T if np.all(np.isfinite(D)) else np.full((3, 3), np.inf)
        astd[k] = np.degrees(np.sqrt(ang))
    return PrincipalAxes(lam, V, mcov, acov, astd, gap)


def equilibrium_from_c(c: Sequence[float]) -> np.ndarray:
    """Pitch and roll ``(beta0, gamma0)`` of the corner equilibrium of ``c`` [rad]
    (eq. 18: the centre of mass straight above the pivot)."""
    c = np.asarray(c, dtype=float)
    return np.asarray(euler_from_gravity(-c / np.linalg.norm(c), 0.0))[1:]


def equilibrium_with_cov(c: Sequence[float], cov_c: np.ndarray | None = None,
                         step: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """:func:`equilibrium_from_c` and its covariance (2 x 2) [rad^2] from that of ``c``
    (first order; central differences of relative step ``step`` times ``|c|``)."""
    c = np.asarray(c, dtype=float)
    cov_c = np.zeros((3, 3)) if cov_c is None else np.asarray(cov_c, dtype=float)
    h = step * float(np.linalg.norm(c))
    J = np.zeros((2, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        J[:, i] = (equilibrium_from_c(c + e) - equilibrium_from_c(c - e)) / (2 * h)
    return equilibrium_from_c(c), J @ cov_c @ J.T


def tilt_off_diagonal(c: Sequence[float], cov_c: np.ndarray | None = None,
                      step: float = 1e-7) -> tuple[float, float]:
    """Angle of ``c`` off the cube's diagonal ``(1, 1, 1)`` and its first-order std [deg]
    (central differences; the std means little when the angle is within it of 0)."""
    c = np.asarray(c, dtype=float)
    cov_c = np.zeros((3, 3)) if cov_c is None else np.asarray(cov_c, dtype=float)
    h = step * float(np.linalg.norm(c))
    J = np.array([(angle_deg(c + h * e, np.ones(3)) - angle_deg(c - h * e, np.ones(3)))
                  / (2 * h) for e in np.eye(3)])
    return angle_deg(c, np.ones(3)), float(np.sqrt(max(J @ cov_c @ J, 0.0)))


def angle_deg(a: Sequence[float], b: Sequence[float]) -> float:
    """Angle between two directions [deg] (sign of the axes ignored)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    cos = abs(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(min(1.0, cos))))
