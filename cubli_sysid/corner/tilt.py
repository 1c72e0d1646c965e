"""IMU layout and the accelerometer tilt estimator of the corner Cubli."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from cubli_sysid.corner.rotations import euler_to_rotation, skew
from cubli_sysid.errors import CubliError


def _default_positions() -> np.ndarray:
    c = np.full(3, 0.075)
    return np.array([c + s * 0.075 * np.eye(3)[k] for k in range(3) for s in (-1, 1)])


def _default_rotations() -> np.ndarray:
    h = math.pi / 2
    eul = np.array([[0, -h, 0], [0, h, 0], [0, 0, h], [0, 0, -h], [0, 0, math.pi], [0, 0, 0]])
    return euler_to_rotation(eul)


@dataclass(frozen=True, eq=False)
class ImuLayout:
    """Positions and mounting of the IMUs on the body.

    Attributes
    ----------
    positions : ndarray (n, 3)
        Sensor positions ``p_i`` in {B} relative to the pivot O [m].
    rotations : ndarray (n, 3, 3)
        ``B_Ai R``: columns are the sensor axes expressed in {B}. A vector measured in
        sensor frame i is ``rotations[i] @ v_sensor`` in {B}.
    """

    positions: np.ndarray = field(default_factory=_default_positions)
    rotations: np.ndarray = field(default_factory=_default_rotations)

    def __post_init__(self) -> None:
        P = np.array(self.positions, dtype=float)
        R = np.array(self.rotations, dtype=float)
        if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 4:
            raise CubliError(f"IMU positions must have shape (n >= 4, 3), got {P.shape}")
        if R.shape != (P.shape[0], 3, 3):
            raise CubliError(f"IMU rotations must have shape ({P.shape[0]}, 3, 3), got {R.shape}")
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(R))):
            raise CubliError("IMU positions and rotations must be finite")
        err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max()
        if err > 1e-6 or np.any(np.linalg.det(R) < 0):
            raise CubliError("IMU rotations must be proper rotation matrices")
        Pa = np.vstack([np.ones(P.shape[0]), P.T])
        if np.linalg.matrix_rank(Pa) < 4:
            raise CubliError(
                "IMU positions are coplanar: P = [1; p_i] has rank < 4, gravity and "
                "angular acceleration cannot be separated"
            )
        P.setflags(write=False)
        R.setflags(write=False)
        object.__setattr__(self, "positions", P)
        object.__setattr__(self, "rotations", R)

    @property
    def n(self) -> int:
        """Number of IMUs."""
        return int(self.positions.shape[0])


def imu_layout_from_mapping(table: Mapping, origin: str = "imu") -> ImuLayout:
    """Layout from an ``[imu]`` table with ``positions`` (n x 3) and ``euler_zyx`` (n x 3)."""
    unknown = set(table) - {"positions", "euler_zyx"}
    if unknown:
        raise CubliError(f"{origin}: unknown key(s) {', '.join(sorted(unknown))}")
    try:
        P = np.array(table["positions"], dtype=float)
        E = np.array(table.get("euler_zyx", np.zeros_like(P)), dtype=float)
    except KeyError:
        raise CubliError(f"{origin}: missing 'positions'") from None
    except (TypeError, ValueError):
        raise CubliError(f"{origin}: positions and euler_zyx must be n x 3 numbers") from None
    if E.shape != P.shape or P.ndim != 2 or P.shape[1] != 3:
        raise CubliError(f"{origin}: positions {P.shape} and euler_zyx {E.shape} must be n x 3")
    try:
        return ImuLayout(P, euler_to_rotation(E))
    except CubliError as exc:
        raise CubliError(f"{origin}: {exc}") from None


# --------------------------------------------------------------------------- estimator


@dataclass(frozen=True, eq=False)
class TiltEstimator:
    """The static part of the estimator, eqs. (34)-(36), with ``X_hat`` computed once.

    Attributes
    ----------
    layout : ImuLayout
    P : ndarray (4, n)
        ``[1 ... 1; p_1 ... p_n]``.
    X_hat : ndarray (n, 4)
        ``P' (P P')^-1``.
    """

    layout: ImuLayout
    P: np.ndarray
    X_hat: np.ndarray

    @classmethod
    def from_layout(cls, layout: ImuLayout | None = None) -> TiltEstimator:
        """Precompute ``X_hat`` for a sensor layout (default: face centres of a 15 cm cube)."""
        layout = ImuLayout() if layout is None else layout
        P = np.vstack([np.ones(layout.n), layout.positions.T])
        X = P.T @ np.linalg.inv(P @ P.T)
        P.setflags(write=False)
        X.setflags(write=False)
        return cls(layout, P, X)

    @property
    def noise_gain(self) -> float:
        """Standard deviation of each ``g_hat`` component per unit accelerometer noise.

        ``|X_hat[:, 0]| = sqrt([(P P')^-1]_00)`` (eq. 35 with i.i.d. noise).
        """
        return float(np.linalg.norm(self.X_hat[:, 0]))

    def to_body(self, v_sensor: np.ndarray) -> np.ndarray:
        """Sensor-frame vectors (..., n, 3) expressed in {B}."""
        return np.einsum("nij,...nj->...ni", self.layout.rotations, v_sensor)

    def estimate_q(self, acc_sensor: np.ndarray) -> np.ndarray:
        """``Q_hat = M X_hat`` (..., 3, 4) from accelerometer readings (..., n, 3).

        The readings are in the sensor frames; they are rotated into {B} first.
        """
        M = self.to_body(acc_sensor)  # (..., n, 3): column i of M is M[..., i, :]
        return np.einsum("...ni,nk->...ik", M, self.X_hat)

    def gravity(self, acc_sensor: np.ndarray) -> np.ndarray:
        """Gravity vector in {B}, (..., 3) [m/s^2]: ``-M X_hat[:, 0]`` (eq. 36, sign note above)."""
        return -self.estimate_q(acc_sensor)[..., :, 0]

    def angular_terms(self, acc_sensor: np.ndarray) -> np.ndarray:
        """``Rtilde_hat = Q_hat[:, 1:4]`` (..., 3, 3), estimate of ``[d omega x] + [omega x]^2``."""
        return self.estimate_q(acc_sensor)[..., :, 1:]

    def average_gyros(self, gyro_sensor: np.ndarray) -> np.ndarray:
        """Mean of the gyro readings (..., n, 3) after rotation into {B}, (..., 3) [rad/s]."""
        return self.to_body(gyro_sensor).mean(-2)


def tilt_from_gravity(g_b: np.ndarray) -> np.ndarray:
    """Pitch and roll ``(beta, gamma)`` (..., 2) [rad] with ``g`` along ``g_b`` (eq. 15)."""
    g_b = np.asarray(g_b, dtype=float)
    beta = np.arctan2(g_b[..., 0], np.hypot(g_b[..., 1], g_b[..., 2]))
    gamma = np.arctan2(-g_b[..., 1], -g_b[..., 2])
    return np.stack([beta, gamma], -1)


def rotate_gravity(g_b: np.ndarray, omega: np.ndarray, T: float) -> np.ndarray:
    """Propagate the body-frame gravity over ``T`` [s] at constant rate ``omega`` [rad/s].

    ``g(t + T) = exp(-[omega x] T) g(t)`` (Rodrigues' formula), vectorised over (..., 3).
    """
    g_b = np.asarray(g_b, dtype=float)
    w = np.asarray(omega, dtype=float) * T
    th = np.linalg.norm(w, axis=-1, keepdims=True)
    small = th < 1e-12
    k = np.where(small, 0.0, w / np.where(small, 1.0, th))
    # rotation by -th about k
    c, s = np.cos(th), np.sin(-th)
    kxg = np.cross(k, g_b)
    return g_b * c + kxg * s + k * np.sum(k * g_b, -1, keepdims=True) * (1 - c)


@dataclass
class ComplementaryFilter:
    """Gravity-direction complementary filter (see the module docstring).

    Parameters
    ----------
    T : float
        Sample time [s].
    tau_c : float
        Crossover time constant [s] (``kappa = T / (tau_c + T)``).
    g0 : float
        Gravity magnitude the estimate is normalised to [m/s^2].

    Attributes
    ----------
    g : ndarray (3,) or None
        Current estimate (None before the first update, which takes the accelerometer
        estimate as is).
    """

    T: float
    tau_c: float = 0.5
    g0: float = 9.81
    g: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.T) and self.T > 0):
            raise CubliError(f"filter sample time T must be > 0 s, got {self.T}")
        if not (math.isfinite(self.tau_c) and self.tau_c >= 0):
            raise CubliError(f"filter time constant tau_c must be >= 0 s, got {self.tau_c}")

    @property
    def kappa(self) -> float:
        """Accelerometer weight per sample, ``T / (tau_c + T)``."""
        return self.T / (self.tau_c + self.T)

    def update(self, g_acc: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """One sample: propagate with the gyro rate of the last interval, correct, normalise.

        Parameters
        ----------
        g_acc : ndarray (..., 3)
            Accelerometer gravity estimate (:meth:`TiltEstimator.gravity`) [m/s^2];
            leading axes run independent filters side by side.
        omega : ndarray (..., 3)
            Averaged gyro rate over the last sample interval, in {B} [rad/s].

        Returns
        -------
        ndarray (..., 3)
            The fused gravity estimate in {B} [m/s^2].
        """
        g_acc = np.asarray(g_acc, dtype=float)
        if self.g is None:
            g = g_acc
        else:
            g = (1 - self.kappa) * rotate_gravity(self.g, omega, self.T) + self.kappa * g_acc
        self.g = g * (self.g0 / np.sqrt(np.sum(g * g, -1, keepdims=True)))
        return self.g


def filter_sequence(g_acc: np.ndarray, omega: np.ndarray, T: float, tau_c: float = 0.5,
                    g0: float = 9.81) -> np.ndarray:
    """Run :class:`ComplementaryFilter` over recorded sequences (n, ..., 3) -> (n, ..., 3).

    ``omega[k]`` is the rate used to propagate from sample ``k-1`` to ``k``; axes after
    the first are independent sequences filtered side by side.
    """
    f = ComplementaryFilter(T, tau_c, g0)
    g_acc = np.asarray(g_acc, dtype=float)
    omega = np.asarray(omega, dtype=float)
    out = np.empty_like(g_acc)
    for k in range(g_acc.shape[0]):  # a recursive filter: inherently sequential
        out[k] = f.update(g_acc[k], omega[k])
    return out


def simulate_accelerometers(R: np.ndarray, omega: np.ndarray, domega: np.ndarray,
                            layout: ImuLayout, g0: float = 9.81) -> np.ndarray:
    """Noise-free accelerometer readings (..., n, 3) in the sensor frames (eq. 31).

    Parameters
    ----------
    R : ndarray (..., 3, 3)
        ``I_B R`` attitude.
    omega, domega : ndarray (..., 3)
        Angular velocity [rad/s] and acceleration [rad/s^2] in {B}.
    layout : ImuLayout
    g0 : float

    Notes
    -----
    Specific force ``B_I R (I p'' - I g)`` with ``B p'' = domega x p + omega x (omega x p)``
    for a body turning about the fixed pivot O.
    """
    R = np.asarray(R, dtype=float)
    omega = np.asarray(omega, dtype=float)
    domega = np.asarray(domega, dtype=float)
    g_b = -g0 * R[..., 2, :]
    Rt = skew(domega) + skew(omega) @ skew(omega)  # (..., 3, 3)
    acc_b = np.einsum("...ij,nj->...ni", Rt, layout.positions) - g_b[..., None, :]
    return np.einsum("nji,...nj->...ni", layout.rotations, acc_b)


def simulate_gyros(omega: np.ndarray, layout: ImuLayout) -> np.ndarray:
    """Noise-free gyro readings (..., n, 3) in the sensor frames for body rates (..., 3)."""
    omega = np.asarray(omega, dtype=float)
    return np.einsum("nji,...j->...ni", layout.rotations, omega)
