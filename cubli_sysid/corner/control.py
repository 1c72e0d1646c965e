"""Controllability (PBH) and the reduced corner LQR."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from cubli_sysid.corner.model import corner_equilibrium, linearize3d, vertical_in_body
from cubli_sysid.corner.params import CornerParams
from cubli_sysid.errors import CubliError


@dataclass(frozen=True, eq=False)
class Uncontrollable:
    """The uncontrollable direction of the yaw-free corner model (section VI, eq. 38).

    Attributes
    ----------
    right : ndarray (8,)
        ``(0, 0, B_I e3, 0, 0, 0)``: eigenvector of ``A_hat`` for eigenvalue 0 (eq. 38).
    left : ndarray (8,)
        Unit left null vector of ``[A_hat, B_hat]``, proportional to
        ``(0, 0, Theta b, Theta_w b)``, ``b = B_I e3``: the angular momentum about
        ``I e3``, which no wheel torque changes (PBH test at s = 0).
    """

    right: np.ndarray
    left: np.ndarray


def uncontrollable_direction(p: CornerParams, phi0: np.ndarray | None = None) -> Uncontrollable:
    """Predicted uncontrollable direction of the reduced model (see :class:`Uncontrollable`)."""
    phi0 = corner_equilibrium(p) if phi0 is None else np.asarray(phi0, dtype=float)
    b = vertical_in_body(phi0)
    right = np.concatenate([[0.0, 0.0], b, np.zeros(3)])
    left = np.concatenate([[0.0, 0.0], p.Theta @ b, p.Theta_w * b])
    return Uncontrollable(right / np.linalg.norm(right), left / np.linalg.norm(left))


def pbh_rank(A: np.ndarray, B: np.ndarray, s: complex, rtol: float = 1e-9) -> int:
    """Numerical rank of ``[s I - A, B]`` (Popov-Belevitch-Hautus test) at ``s``."""
    n = A.shape[0]
    M = np.concatenate([s * np.eye(n) - A, B.astype(complex)], 1)
    sv = np.linalg.svd(M, compute_uv=False)
    scale = max(1.0, np.abs(A).max(), np.abs(B).max())
    return int(np.sum(sv > rtol * scale))


def controllable_basis(p: CornerParams, phi0: np.ndarray | None = None) -> np.ndarray:
    """Orthogonal ``T = [V, n]`` (8 x 8), the canonical coordinate transformation.

    ``n`` is the unit left null vector of :func:`uncontrollable_direction`; ``V``
    (8 x 7) an orthonormal basis of its orthogonal complement, which is the controllable
    subspace (it is ``A_hat``-invariant because ``n' A_hat = 0``). In ``z = T' x`` the
    last coordinate ``z_u = n' x`` is constant (``d z_u = n' (A_hat x + B_hat u) = 0``) and
    ``z_c = V' x`` obeys ``d z_c = V' A_hat V z_c + V' A_hat n z_u + V' B_hat u``.
    """
    n = uncontrollable_direction(p, phi0).left
    # Householder reflection mapping e8 to n: its columns are orthonormal, last one is n
    e = np.zeros(8)
    e[-1] = 1.0
    v = e - n if np.linalg.norm(e - n) > 1e-12 else np.zeros(8)
    H = np.eye(8) if not v.any() else np.eye(8) - 2 * np.outer(v, v) / (v @ v)
    return H  # H e8 = n


def _zoh(A: np.ndarray, B: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * T)
    return E[:n, :n], E[:n, n:]


#: Bryson's-rule scales of the corner LQR: tilt [rad], housing rate [rad/s], wheel rate
#: [rad/s], wheel angle integral [rad] and current [A]. The tight wheel-rate and integral
#: scales make the slow wheel-speed modes fast enough (|z| = 0.965 nominal) that the loop
#: designed on the nominal model stays stable when the centre of mass is 10 deg off the
#: model's and every inertia is 10 % off (largest |z| 0.983 at 7 deg, 0.995 at 10 deg);
#: a loose wheel-rate scale (200 rad/s) loses stability at 2.75 deg.
LQR3D_SCALES = {"tilt": 0.02, "omega_h": 0.5, "omega_w": 5.0, "integral": 2.0, "u": 1.0}


@dataclass(frozen=True, eq=False)
class CornerLQR:
    """Discrete corner LQR: ``u_k = r_k - K x_k - K_i xi_k``.

    ``x = (beta - beta0, gamma - gamma0, omega_h, omega_w)`` (8,), the yaw-free state;
    ``xi_{k+1} = xi_k + T omega_w,k`` [rad] the integrator state (wheel angles) when
    ``integrator`` is True.

    Attributes
    ----------
    K : ndarray (3, 8)
        State gain (``K_c V'`` of the reduced design) [A/rad, A s/rad].
    K_i : ndarray (3, 3)
        Integrator gain [A/rad] (zeros without integrator).
    fs : float
        Controller rate [Hz].
    phi0 : ndarray (3,)
        Equilibrium the controller regulates to [rad].
    T_canon : ndarray (8, 8)
        The canonical transformation ``[V, n]`` of :func:`controllable_basis`.
    A_c, B_c : ndarray
        Reduced (controllable, augmented if integrator) discrete model used in the design.
    closed_loop_poles : ndarray
        Eigenvalues of the reduced closed loop (z-plane), all inside the unit circle.
    integrator : bool
    """

    K: np.ndarray
    K_i: np.ndarray
    fs: float
    phi0: np.ndarray
    T_canon: np.ndarray
    A_c: np.ndarray
    B_c: np.ndarray
    closed_loop_poles: np.ndarray
    integrator: bool

    def control(self, x: np.ndarray, xi: np.ndarray | None = None,
                r: np.ndarray | None = None) -> np.ndarray:
        """``u = r - K x - K_i xi`` [A] for deviation states x (..., 8)."""
        u = -np.asarray(x) @ self.K.T
        if self.integrator and xi is not None:
            u = u - np.asarray(xi) @ self.K_i.T
        if r is not None:
            u = u + r
        return u


def lqr_corner(
    p: CornerParams,
    fs: float = 50.0,
    Q: np.ndarray | None = None,
    R: np.ndarray | None = None,
    integrator: bool = True,
    Q_i: np.ndarray | None = None,
    setpoint: np.ndarray | None = None,
) -> CornerLQR:
    """Discrete LQR of the corner on the reduced (controllable) system, section VI.

    Steps: linearise at the corner equilibrium (21); drop yaw (``A(:, 1) = 0``); ZOH
    discretisation at ``fs``; move to the canonical coordinates of
    :func:`controllable_basis` and keep the 7 controllable ones; optionally append three
    integrators of the wheel rates (wheel angles ``xi``, which remove the steady wheel
    speed a constant attitude-measurement bias would otherwise cause, as the paper's
    integrator); solve the discrete Riccati equation.

    Parameters
    ----------
    p : CornerParams
        Model used for the design.
    fs : float
        Controller rate [Hz].
    Q : ndarray (8, 8), optional
        State weight in ``x`` coordinates; default Bryson's rule with
        :data:`LQR3D_SCALES`. The reduced weight is ``V' Q V``.
    R : ndarray (3, 3), optional
        Input weight; default ``I / u_scale^2``.
    integrator : bool
        Add the wheel-angle integrators.
    Q_i : ndarray (3, 3), optional
        Integrator weight; default ``I / integral_scale^2``.
    setpoint : (float, float), optional
        Pitch and roll ``(beta, gamma)`` [rad] of the balance point the controller
        regulates about; default the model's corner equilibrium. The gains are designed on
        the model's linearisation either way.
    """
    if not (math.isfinite(fs) and fs > 0):
        raise CubliError(f"controller rate fs must be > 0 Hz, got {fs}")
    s = LQR3D_SCALES
    if Q is None:
        Q = np.diag([1 / s["tilt"] ** 2] * 2 + [1 / s["omega_h"] ** 2] * 3
                    + [1 / s["omega_w"] ** 2] * 3)
    if R is None:
        R = np.eye(3) / s["u"] ** 2
    if Q_i is None:
        Q_i = np.eye(3) / s["integral"] ** 2
    lin = linearize3d(p)
    Ad, Bd = _zoh(lin.A_hat, lin.B_hat, 1.0 / fs)
    Tc = controllable_basis(p, lin.phi0)
    V = Tc[:, :7]
    A_c, B_c = V.T @ Ad @ V, V.T @ Bd
    Q_c = V.T @ Q @ V
    if integrator:
        S = np.zeros((3, 8))
        S[:, 5:8] = np.eye(3)
        A_c = np.block([[A_c, np.zeros((7, 3))], [S @ V / fs, np.eye(3)]])
        B_c = np.vstack([B_c, np.zeros((3, 3))])
        Q_c = scipy.linalg.block_diag(Q_c, Q_i)
    try:
        if not np.all(np.isfinite(A_c)):
            raise ValueError("discretised model not finite")
        P = scipy.linalg.solve_discrete_are(A_c, B_c, Q_c, R)
        Kc = np.linalg.solve(R + B_c.T @ P @ B_c, B_c.T @ P @ A_c)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise CubliError(f"corner LQR: no controller can be designed at fs = {fs:g} Hz "
                         f"({exc}); the unstable corner dynamics need a faster rate (the "
                         "Cubli runs at 50 Hz)") from None
    poles = np.linalg.eigvals(A_c - B_c @ Kc)
    K = Kc[:, :7] @ V.T
    K_i = Kc[:, 7:] if integrator else np.zeros((3, 3))
    if np.max(np.abs(poles)) >= 1.0:
        raise CubliError("corner LQR: closed loop is not stable (check parameters/weights)")
    phi0 = lin.phi0
    if setpoint is not None:
        sp = np.asarray(setpoint, dtype=float)
        if sp.shape != (2,) or not np.all(np.isfinite(sp)):
            raise CubliError(f"corner LQR: the setpoint is (beta, gamma) [rad], got {setpoint}")
        phi0 = np.array([phi0[0], sp[0], sp[1]])
    return CornerLQR(K, K_i, float(fs), phi0, Tc, A_c, B_c, poles, integrator)


def closed_loop_radius(plant: CornerParams, ctrl: CornerLQR) -> float:
    """Spectral radius of the sampled loop of ``ctrl`` on ``plant``, momentum mode excluded.

    The plant is linearised at its own corner equilibrium (eq. 21, yaw dropped) and
    discretised with a zero-order hold at the controller rate; the state is fed back
    exactly (``u = -K x - K_i xi``; the offset between the controller's setpoint and the
    plant's balance point only shifts the steady state). The plant's conserved angular
    momentum about the vertical gives one eigenvalue exactly 1 whatever the gain (its left
    null vector ``n`` of :func:`controllable_basis` stays a left eigenvector of the closed
    loop); the radius is that of the other modes, computed in the plant's canonical
    coordinates ``[V, n]`` where the closed loop is block triangular.

    Returns
    -------
    float
        Below 1 when the controller stabilises the plant.
    """
    lin = linearize3d(plant)
    Ad, Bd = _zoh(lin.A_hat, lin.B_hat, 1.0 / ctrl.fs)
    V = controllable_basis(plant, lin.phi0)[:, :7]
    A = Ad - Bd @ ctrl.K
    if ctrl.integrator:
        S = np.zeros((3, 8))
        S[:, 5:8] = np.eye(3) / ctrl.fs
        A = np.block([[A, -Bd @ ctrl.K_i], [S, np.eye(3)]])
        V = scipy.linalg.block_diag(V, np.eye(3))
    return float(np.max(np.abs(np.linalg.eigvals(V.T @ A @ V))))


def check_stabilises(plant: CornerParams, ctrl: CornerLQR) -> float:
    """:func:`closed_loop_radius`, or a one-line CubliError when it is not below 1."""
    rho = closed_loop_radius(plant, ctrl)
    if not rho < 1.0:
        raise CubliError(
            f"the corner LQR designed from the controller parameters does not stabilise this "
            f"plant (closed-loop spectral radius {rho:.4f} >= 1 without the conserved-momentum "
            "mode): the real Cubli would drift off or fall; reduce the plant/controller "
            "mismatch")
    return rho
