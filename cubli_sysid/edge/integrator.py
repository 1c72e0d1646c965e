"""The edge plant's fixed-step integrator: classical RK4 on many states at once.

Used by the simulator's closed loop (:mod:`cubli_sysid.edge.simulation`; its compiled twin
in :mod:`cubli_sysid.edge.fastsim` takes the plant's stacked matrix from here) and by
open-loop integration under a held current.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cubli_sysid.edge.model import linearize, split_delay
from cubli_sysid.edge.params import EdgeParams

#: Default speed over which the Coulomb friction is smoothed, ``C_c tanh(omega_w / eps)``
#: [rad/s].
DEFAULT_FRICTION_EPS = 0.5


@dataclass(frozen=True)
class _Plant:
    """The edge dynamics written as ``A x + B i + c1 (sin th - th) + c2 tanh(w / eps)``.

    This is :func:`cubli_sysid.models.rhs` split into its linearisation at upright and
    the two scalar nonlinearities (the tests check the two agree to rounding).
    """

    A: np.ndarray
    B: np.ndarray
    c1: np.ndarray
    c2: np.ndarray
    inv_eps: float

    @classmethod
    def from_params(cls, params: EdgeParams, friction_eps: float) -> _Plant:
        A, B = linearize(params)
        a, w = 1.0 / params.Theta_hat, 1.0 / params.Theta_w
        c1 = params.mgl * np.array([0.0, a, -a])
        c2 = params.C_c * np.array([0.0, a, -(a + w)])
        return cls(A, B, c1, c2, 1.0 / friction_eps)

    @property
    def friction(self) -> bool:
        """True when the Coulomb friction is non-zero."""
        return bool(self.c2[1] != 0.0)

    def f(self, X: np.ndarray, current: np.ndarray) -> np.ndarray:
        """``dx/dt`` for states ``X`` of shape (3, n) and applied currents (n,)."""
        X = np.asarray(X, dtype=float)
        th = X[0]
        F = self.A @ X + self.B[:, None] * current
        F += self.c1[:, None] * (np.sin(th) - th)
        F += self.c2[:, None] * np.tanh(X[2] * self.inv_eps)
        return F

    def stiffness(self) -> float:
        """Largest |eigenvalue| [1/s] of the linear part and of the friction slope."""
        lam = float(np.max(np.abs(np.linalg.eigvals(self.A))))
        return max(lam, abs(self.c2[2]) * self.inv_eps)


class _RK4:
    """Classical RK4 for ``n`` edge states at once, on preallocated buffers.

    The state lives in rows 0-2 of a (5, n) buffer whose rows 3 and 4 hold
    ``sin(theta_h)`` and ``tanh(omega_w / eps)``, so that one product with
    ``[A - c1 e_0^T | c1 | c2]`` gives the derivative (the linear ``theta_h`` term of
    ``A`` is replaced by the exact ``sin``).
    """

    def __init__(self, plant: _Plant, n: int) -> None:
        self.M = self.stacked_matrix(plant)
        self.B = plant.B[:, None].copy()
        self.inv_eps = plant.inv_eps
        self.friction = plant.friction
        self.Z = np.zeros((5, n))       # current state (rows 0-2)
        self.S = np.zeros((5, n))       # stage state
        self.X = self.Z[:3]
        self.K = np.empty((4, 3, n))    # the four stage derivatives
        self.K_flat = self.K.reshape(4, 3 * n)
        self._coef: dict[float, np.ndarray] = {}

    @staticmethod
    def stacked_matrix(plant: _Plant) -> np.ndarray:
        """``[A - c1 e_0^T | c1 | c2]`` (3, 5): the derivative is this times ``Z``."""
        A0 = plant.A.copy()
        A0[:, 0] -= plant.c1
        return np.hstack([A0, plant.c1[:, None], plant.c2[:, None]])

    def _f(self, Z: np.ndarray, out: np.ndarray, Bi: np.ndarray) -> None:
        np.sin(Z[0], out=Z[3])
        if self.friction:
            t = Z[4]
            np.multiply(Z[2], self.inv_eps, out=t)
            np.tanh(t, out=t)
        np.matmul(self.M, Z, out=out)
        out += Bi

    def step(self, Bi: np.ndarray, h: float) -> None:
        """Advance the state in place by ``h`` [s] under the input term ``Bi = B i``."""
        Z, S, X, K = self.Z, self.S, self.X, self.K
        SX = S[:3]
        coef = self._coef.get(h)
        if coef is None:
            coef = self._coef[h] = np.array([h / 6.0, h / 3.0, h / 3.0, h / 6.0])
        self._f(Z, K[0], Bi)
        np.multiply(K[0], 0.5 * h, out=SX)
        SX += X
        self._f(S, K[1], Bi)
        np.multiply(K[1], 0.5 * h, out=SX)
        SX += X
        self._f(S, K[2], Bi)
        np.multiply(K[2], h, out=SX)
        SX += X
        self._f(S, K[3], Bi)
        X += (coef @ self.K_flat).reshape(X.shape)


def _rk4_substeps(plant: _Plant, T: float, tau_f: float, minimum: int) -> list[tuple[float, int]]:
    """Sub-step schedule of one sample: ``(h, 0)`` steps use the previous input."""
    # RK4 is stable for h |lambda| < 2.78 on the real axis; keep h |lambda| <= 0.5.
    m = max(minimum, int(math.ceil(T * plant.stiffness() / 0.5)))
    if tau_f == 0.0:
        return [(T / m, 1)] * m
    m1 = max(1, int(math.ceil(m * tau_f / T)))
    m2 = max(1, int(math.ceil(m * (T - tau_f) / T)))
    return [(tau_f / m1, 0)] * m1 + [((T - tau_f) / m2, 1)] * m2


def integrate_piecewise_constant(
    params: EdgeParams,
    x0: np.ndarray,
    current: np.ndarray,
    fs: float,
    tau: float = 0.0,
    friction_eps: float = DEFAULT_FRICTION_EPS,
    substeps: int = 2,
) -> np.ndarray:
    """Integrate the nonlinear edge dynamics under a held (zero-order-hold) current.

    The same integrator as :func:`simulate_edge`, open loop: ``current[k]`` is the
    applied current over ``[k T + tau, (k+1) T + tau)`` (zero before ``tau``).

    Parameters
    ----------
    params : EdgeParams
        Plant (its ``C_c`` is used; its ``tau`` is not, see ``tau``).
    x0 : ndarray, shape (3,) or (3, n)
        Initial state(s) ``(theta_h [rad], omega_h [rad/s], omega_w [rad/s])``.
    current : ndarray, shape (K,) or (K, n)
        Held current of each sample [A].
    fs : float
        Sample rate [Hz].
    tau : float
        Input delay [s].
    friction_eps : float
        Coulomb friction smoothing speed [rad/s].
    substeps : int
        Minimum Runge-Kutta sub-steps per sample.

    Returns
    -------
    ndarray, shape (K + 1, 3) or (K + 1, 3, n)
        The state at ``t = 0, T, ..., K T``.
    """
    x0 = np.asarray(x0, dtype=float)
    cur = np.asarray(current, dtype=float)
    single = x0.ndim == 1
    X = x0[:, None] if single else x0.copy()
    cur = cur[:, None] if cur.ndim == 1 else cur
    T = 1.0 / fs
    d, tau_f = split_delay(tau, T)
    plant = _Plant.from_params(params, friction_eps)
    sched = _rk4_substeps(plant, T, tau_f, substeps)
    n = cur.shape[0]
    app = np.zeros((n + d + 1, X.shape[1]))
    app[d + 1:] = cur
    out = np.empty((n + 1,) + X.shape)
    out[0] = X
    rk = _RK4(plant, X.shape[1])
    rk.X[...] = X
    for k in range(n):
        Bi = (rk.B * app[k], rk.B * app[k + 1])
        for h, which in sched:
            rk.step(Bi[which], h)
        out[k + 1] = rk.X
    return out[:, :, 0] if single else out

