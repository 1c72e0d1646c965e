"""The 3D Cubli on its corner: parameters, nonlinear dynamics, equilibria, linearisation, LQR.

Paper sections III-A, III-B and VI. All vectors are in the body frame {B} unless noted;
{B} has its origin at the pivot corner O and its axes along the three cube edges that
meet there; wheel ``i`` spins about ``B e_i``. Gravity is ``I g = (0, 0, -g0)`` in the
inertial frame {I}, whose origin is also O.

State of the nonlinear model (:func:`rhs3d`), shape (..., 10)::

    x = (q_w, q_x, q_y, q_z,  omega_h1..3,  omega_w1..3)

``q`` is the unit quaternion (scalar first) of ``I_B R`` (no gimbal lock inside the
model; it is renormalised wherever it is used), ``omega_h`` [rad/s] the housing angular
velocity in {B}, ``omega_w`` [rad/s] the wheel rates relative to the housing. Input
``u`` (..., 3) are the three motor currents [A]. Euler angles zyx
``phi = (alpha, beta, gamma)`` (paper eq. 1) are used for input/output and for the
linearisation.

Equations of motion (paper eq. 16, re-derived; ``Theta_w`` acts elementwise)::

    Theta_hat d omega_h = Theta omega_h x omega_h + M g + (Theta_w omega_w) x omega_h
                          - (K_m u - C_w omega_w)
    Theta_w d omega_w   = K_m u - C_w omega_w - Theta_w d omega_h

with ``M g = c x g``, ``c = m_h r_h + sum_i m_wi r_wi`` the first mass moment about O,
``g = I_B R^T I g`` (eq. 15), ``Theta`` the total inertia about O with the wheels locked
and ``Theta_hat = Theta - diag(Theta_w)``. Kinematics ``d R = R [omega_h x]`` (eq. 17 in
Euler angles).

Paper corrections: the matrix ``dg/dphi`` printed under eq. (20) omits the factor
``g0``; :func:`dgravity_dphi` includes it.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.linalg

from .errors import CubliError
from .models import EdgeParams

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


# --------------------------------------------------------------------------- parameters


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    a.setflags(write=False)
    return a


_SCHEMA = "cubli-sysid/corner-params"


def _vec(name: str, v, shape: tuple[int, ...], positive: bool = False,
         nonneg: bool = False) -> np.ndarray:
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise CubliError(f"parameter {name} must be numeric with shape {shape}") from None
    if a.shape != shape and a.ndim == 0 and len(shape) == 1:
        a = np.full(shape, float(a))
    if a.shape != shape:
        raise CubliError(f"parameter {name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CubliError(f"parameter {name} must be finite")
    if positive and np.any(a <= 0):
        raise CubliError(f"parameter {name} must be > 0, got {a.tolist()}")
    if nonneg and np.any(a < 0):
        raise CubliError(f"parameter {name} must be >= 0, got {a.tolist()}")
    a.setflags(write=False)
    return a


#: Units and meaning of the 3D parameters.
PARAM3D_INFO: dict[str, tuple[str, str]] = {
    "Theta_h": ("kg m^2", "housing inertia tensor about the housing centre of mass, in {B}"),
    "m_h": ("kg", "housing mass (frame, electronics, motor stators)"),
    "r_h": ("m", "pivot O to housing centre of mass, in {B}"),
    "m_w": ("kg", "mass of each wheel (with motor rotor)"),
    "r_w": ("m", "pivot O to wheel i centre of mass (row i), in {B}"),
    "Theta_w": ("kg m^2", "axial inertia of each wheel + rotor about B e_i"),
    "Theta_w_t": ("kg m^2", "transverse inertia of each wheel about its centre of mass"),
    "K_m": ("N m/A", "torque constant of each motor"),
    "C_w": ("N m s/rad", "viscous friction of each wheel bearing"),
    "g0": ("m/s^2", "gravitational acceleration"),
    "i_max": ("A", "motor current limit"),
}


@dataclass(frozen=True, eq=False)
class CornerParams:
    """Physical parameters of the 3D Cubli (SI units, vectors in {B}).

    Attributes
    ----------
    Theta_h : ndarray (3, 3)
        Housing inertia about the housing centre of mass [kg m^2] (symmetric positive
        definite; cross couplings allowed).
    m_h : float
        Housing mass [kg].
    r_h : ndarray (3,)
        Position of the housing centre of mass [m].
    m_w : ndarray (3,)
        Wheel masses [kg].
    r_w : ndarray (3, 3)
        Row i: position of wheel i's centre of mass [m].
    Theta_w : ndarray (3,)
        Axial inertia of wheel i about ``B e_i`` [kg m^2] (the diagonal ``Theta_w`` of eq. 16).
    Theta_w_t : ndarray (3,)
        Transverse inertia of wheel i about its centre of mass [kg m^2] (wheels are
        axisymmetric about ``B e_i``, as eq. 9 assumes).
    K_m : ndarray (3,)
        Motor torque constants [N m/A].
    C_w : ndarray (3,)
        Wheel viscous friction [N m s/rad].
    g0 : float
        Gravitational acceleration [m/s^2].
    i_max : float
        Current limit of every motor [A].
    """

    Theta_h: np.ndarray = field(default_factory=lambda: np.diag([3.6e-3] * 3))
    m_h: float = 0.76
    r_h: np.ndarray = field(default_factory=lambda: np.full(3, 0.075))
    m_w: np.ndarray = field(default_factory=lambda: np.full(3, 0.204))
    r_w: np.ndarray = field(default_factory=lambda: np.full((3, 3), 0.075) + 0.05 * np.eye(3))
    Theta_w: np.ndarray = field(default_factory=lambda: np.full(3, 0.57e-3))
    Theta_w_t: np.ndarray = field(default_factory=lambda: np.full(3, 0.30e-3))
    K_m: np.ndarray = field(default_factory=lambda: np.full(3, 25.1e-3))
    C_w: np.ndarray = field(default_factory=lambda: np.full(3, 0.05e-3))
    g0: float = 9.81
    i_max: float = 5.0

    def __post_init__(self) -> None:
        s = object.__setattr__
        Th = _vec("Theta_h", self.Theta_h, (3, 3))
        if not np.allclose(Th, Th.T, rtol=0, atol=1e-12 * max(1.0, np.abs(Th).max())):
            raise CubliError("parameter Theta_h must be symmetric")
        if np.linalg.eigvalsh(Th).min() <= 0:
            raise CubliError("parameter Theta_h must be positive definite")
        s(self, "Theta_h", Th)
        s(self, "r_h", _vec("r_h", self.r_h, (3,)))
        s(self, "r_w", _vec("r_w", self.r_w, (3, 3)))
        s(self, "m_w", _vec("m_w", self.m_w, (3,), positive=True))
        s(self, "Theta_w", _vec("Theta_w", self.Theta_w, (3,), positive=True))
        s(self, "Theta_w_t", _vec("Theta_w_t", self.Theta_w_t, (3,), positive=True))
        s(self, "K_m", _vec("K_m", self.K_m, (3,), positive=True))
        s(self, "C_w", _vec("C_w", self.C_w, (3,), nonneg=True))
        for name in ("m_h", "g0", "i_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise CubliError(f"parameter {name} must be a number, got {v!r}")
            if not (math.isfinite(float(v)) and float(v) > 0):
                raise CubliError(f"parameter {name} must be finite and > 0, got {v}")
            s(self, name, float(v))
        if np.linalg.eigvalsh(self.Theta_hat).min() <= 0:
            raise CubliError("Theta - diag(Theta_w) must be positive definite")
        if np.linalg.norm(self.c) == 0:
            raise CubliError("centre of mass at the pivot: r_h and r_w give c = 0")

    # derived quantities -------------------------------------------------------------
    @functools.cached_property
    def m_total(self) -> float:
        """Total mass [kg]."""
        return float(self.m_h + self.m_w.sum())

    @functools.cached_property
    def c(self) -> np.ndarray:
        """First mass moment about O, ``m_h r_h + sum m_wi r_wi`` [kg m]."""
        return _ro(self.m_h * self.r_h + self.m_w @ self.r_w)

    @functools.cached_property
    def M(self) -> np.ndarray:
        """``M = m_h [r_h x] + sum m_wi [r_wi x]`` of eq. (16) [kg m]; ``M g = c x g``."""
        return _ro(skew(self.c))

    @functools.cached_property
    def Theta_w_tensors(self) -> np.ndarray:
        """Wheel inertia tensors about their centres of mass, (3, 3, 3) [kg m^2]."""
        T = np.zeros((3, 3, 3))
        for i in range(3):
            T[i] = np.eye(3) * self.Theta_w_t[i]
            T[i, i, i] = self.Theta_w[i]
        return T

    @functools.cached_property
    def Theta(self) -> np.ndarray:
        """Total inertia about O, wheels locked (eq. 16): ``Theta_h - m_h r~_h^2 + ...``."""
        def steiner(m: float, r: np.ndarray) -> np.ndarray:
            return m * (r @ r * np.eye(3) - np.outer(r, r))

        T = self.Theta_h + steiner(self.m_h, self.r_h)
        Tw = self.Theta_w_tensors
        for i in range(3):
            T = T + Tw[i] + steiner(self.m_w[i], self.r_w[i])
        return _ro(T)

    @functools.cached_property
    def Theta_hat(self) -> np.ndarray:
        """``Theta - diag(Theta_w)`` [kg m^2]."""
        return _ro(self.Theta - np.diag(self.Theta_w))

    @functools.cached_property
    def Theta_hat_inv(self) -> np.ndarray:
        """``Theta_hat^-1`` [1/(kg m^2)]."""
        return _ro(np.linalg.inv(self.Theta_hat))

    def with_total_inertia(self, Theta: np.ndarray) -> CornerParams:
        """A copy whose total inertia about O (wheels locked) is ``Theta`` (3 x 3).

        ``Theta`` is what an identification estimates (the paper's eta). The housing
        inertia is back-computed from eq. (16)'s sum, ``Theta_h = Theta + m_h r~_h^2 -
        sum(Theta_wi - m_wi r~_wi^2)``, keeping masses, positions and wheel inertias.
        """
        T = _vec("Theta", Theta, (3, 3))
        return self.replace(Theta_h=np.asarray(T) - (self.Theta - self.Theta_h))

    def replace(self, **changes) -> CornerParams:
        """A validated copy with some fields changed."""
        unknown = set(changes) - set(PARAM3D_INFO)
        if unknown:
            raise CubliError(f"unknown 3D parameter(s) {', '.join(sorted(unknown))}")
        d = self.as_dict()
        d.update(changes)
        return CornerParams(**d)

    def as_dict(self) -> dict:
        """Fields as plain Python values (lists for arrays), JSON/TOML friendly."""
        out = {}
        for k in PARAM3D_INFO:
            v = getattr(self, k)
            out[k] = v.tolist() if isinstance(v, np.ndarray) else v
        return out


#: Nominal parameters (mostly estimates; see ``data/params/cubli-3d-nominal.toml``).
NOMINAL3D = CornerParams()


def params3d_from_mapping(doc: Mapping, origin: str = "parameters") -> CornerParams:
    """Validate a parsed 3D parameter document (``[parameters]`` table; see the TOML file).

    The table takes the fields of :class:`CornerParams`; instead of ``Theta_h`` it may give
    ``Theta``, the total inertia about O with the wheels locked (what identification yields).
    """
    allowed = {"schema", "description", "parameters", "sources", "imu"}
    unknown = set(doc) - allowed
    if unknown:
        raise CubliError(f"{origin}: unknown top-level key(s) {', '.join(sorted(unknown))}")
    if "schema" in doc and doc["schema"] != _SCHEMA:
        raise CubliError(f"{origin}: schema is {doc['schema']!r}, expected {_SCHEMA!r}")
    table = doc.get("parameters")
    if not isinstance(table, Mapping):
        raise CubliError(f"{origin}: missing [parameters] table")
    unknown = set(table) - set(PARAM3D_INFO) - {"Theta"}
    if unknown:
        raise CubliError(
            f"{origin}: unknown parameter(s) {', '.join(sorted(unknown))}; "
            f"known: {', '.join(PARAM3D_INFO)}, Theta"
        )
    fields = dict(table)
    total = fields.pop("Theta", None)
    if total is not None and "Theta_h" in fields:
        raise CubliError(f"{origin}: give either Theta (total about O) or Theta_h, not both")
    try:
        p = CornerParams(**fields)
        return p if total is None else p.with_total_inertia(total)
    except CubliError as exc:
        raise CubliError(f"{origin}: {exc}") from None


def read_params3d(path: str | Path) -> CornerParams:
    """Read a 3D parameter TOML file (missing entries take the defaults of CornerParams)."""
    from .io.files import load_toml

    p = Path(path)
    doc = load_toml(p, "parameter file")
    return params3d_from_mapping(doc, origin=str(p))


def nominal3d_path() -> Path:
    """Path of the shipped ``cubli-3d-nominal.toml``."""
    from .io.files import data_path

    return data_path("params", "cubli-3d-nominal.toml")


def load_nominal3d() -> CornerParams:
    """The nominal 3D parameters, read from the shipped file."""
    return read_params3d(nominal3d_path())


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
    Thi = np.linalg.inv(p.Theta_hat)
    Twi = np.diag(1.0 / p.Theta_w)
    MG = p.M @ dgravity_dphi(phi0, p.g0)
    C, K = np.diag(p.C_w), np.diag(p.K_m)
    A = np.zeros((9, 9))
    A[0:3, 3:6] = F
    A[3:6, 0:3] = Thi @ MG
    A[3:6, 6:9] = Thi @ C
    A[6:9, 0:3] = -Thi @ MG
    A[6:9, 6:9] = -(Thi + Twi) @ C
    B = np.zeros((9, 3))
    B[3:6] = -Thi @ K
    B[6:9] = (Thi + Twi) @ K
    return Linearization(A, B, phi0, F)


# --------------------------------------------------------------------------- section VI


def vertical_in_body(phi0: np.ndarray) -> np.ndarray:
    """``B_I e3 = R(phi0)^T e3``, the inertial vertical in body coordinates."""
    return euler_to_rotation(phi0)[2, :]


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
#: [rad/s], wheel angle integral [rad] and current [A].
LQR3D_SCALES = {"tilt": 0.02, "omega_h": 0.5, "omega_w": 200.0, "integral": 100.0, "u": 1.0}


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
    integrator: bool = False,
    Q_i: np.ndarray | None = None,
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
    P = scipy.linalg.solve_discrete_are(A_c, B_c, Q_c, R)
    Kc = np.linalg.solve(R + B_c.T @ P @ B_c, B_c.T @ P @ A_c)
    poles = np.linalg.eigvals(A_c - B_c @ Kc)
    K = Kc[:, :7] @ V.T
    K_i = Kc[:, 7:] if integrator else np.zeros((3, 3))
    if np.max(np.abs(poles)) >= 1.0:
        raise CubliError("corner LQR: closed loop is not stable (check parameters/weights)")
    return CornerLQR(K, K_i, float(fs), lin.phi0, Tc, A_c, B_c, poles, integrator)


def parameter_table3d(p: CornerParams):
    """Rows ``(name, value, unit, meaning)`` for printing."""
    for name, (unit, meaning) in PARAM3D_INFO.items():
        yield name, getattr(p, name), unit, meaning
