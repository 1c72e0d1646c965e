"""The linear corner loop: input sensitivity and the noise the outputs carry.

The corner simulator (:mod:`cubli_sysid.corner.simulation`) runs, at every sample k,
``u_k = r_k - K y_k - K_i xi_k`` with ``xi_{k+1} = xi_k + T omega_w,k`` (the wheel-angle
integrators) on the measured outputs ``y = (beta, gamma, omega_h, omega_w)`` (tilt from
the complementary filter, averaged gyros, wheel encoders), no computational delay, the
current held over the sample (ZOH). With ``G(z)`` the sampled-data FRF of
:data:`cubli_sysid.corner.plant.CORNER_MODEL` from the currents to these measured
outputs (the filter included), the controller is ``C(z) = K + K_i T / (z - 1) P_w``
(``P_w`` picks the wheel rates) and, to first order,

    u = S r - S C v,    S = (I + C G)^-1,

with ``v`` the noise of the measured outputs. The equation error ``e = y - G u = v``
(input noise w adds ``G w``) does not depend on the loop nor on the excitation: it is what
the SML cost weights by (:mod:`cubli_sysid.fit.sml`).

**The noise of the outputs** (:func:`output_noise_level`), white per-sample sources:

* the mean of the n gyros rotated into {B}: ``n_g`` with ``gyro_noise^2 / n`` per axis;
* the accelerometer gravity estimate: ``n_a`` with ``(acc_noise |X_hat[:, 0]|)^2`` per
  axis (:attr:`cubli_sysid.corner.tilt.TiltEstimator.noise_gain`);
* the wheel rates: ``wheel_noise^2``; the applied current: ``input_noise^2``.

The filter propagates the tilt with the mean of the last two gyro readings and corrects
with weight ``kappa = T / (tau_c + T)``, so its tilt error obeys
``e_k = (1 - kappa) (e_k-1 + F T (n_g,k + n_g,k-1) / 2) + kappa J n_a,k`` with ``F`` the
Euler-rate rows of the kinematics (pitch, roll) and ``J`` the derivative of pitch and
roll with respect to the gravity vector at the equilibrium. With ``H(z)`` the transfer
from the sources to ``v`` and ``Sigma`` their covariance, the level of the 2/N-scaled DFT
of one N-sample period is ``4 H Sigma H^H / N``; :func:`output_noise_level` returns
``4 H Sigma H^H`` (per unit ``1 / N``).
"""

from __future__ import annotations

import numpy as np

from cubli_sysid.corner.control import CornerLQR, lqr_corner
from cubli_sysid.corner.model import linearize3d
from cubli_sysid.corner.params import NOMINAL3D, CornerParams
from cubli_sysid.corner.plant import CORNER_MODEL, CornerModel
from cubli_sysid.corner.rotations import dgravity_dphi
from cubli_sysid.corner.tilt import ImuLayout, TiltEstimator
from cubli_sysid.errors import CubliError

#: Noise sources of :func:`output_noise_level`, in this order (3 axes each).
NOISE_SOURCES: tuple[str, ...] = ("gyro", "acc", "wheel", "input")


def nominal_controller(fs: float, params: CornerParams = NOMINAL3D) -> CornerLQR:
    """The corner LQR the simulator uses by default (:func:`lqr_corner` of ``params``,
    wheel-angle integrators, the model's corner equilibrium)."""
    return lqr_corner(params, float(fs), integrator=True)


def _z(f: np.ndarray, fs: float) -> np.ndarray:
    f = np.atleast_1d(np.asarray(f, dtype=float))
    if f.ndim != 1 or not np.all(np.isfinite(f)):
        raise CubliError("frequencies must be a finite 1-D array")
    return np.exp(2j * np.pi * f / float(fs))


def controller_frf(ctrl: CornerLQR, f: np.ndarray, fs: float) -> np.ndarray:
    """``C(z) = K + K_i T / (z - 1) P_w`` at ``f`` [Hz], shape (F, 3, 8) [A per output
    unit]: the current the controller commands per unit of each measured output."""
    if abs(ctrl.fs - float(fs)) > 1e-9 * float(fs):
        raise CubliError(f"the controller runs at {ctrl.fs:g} Hz, the design at {fs:g} Hz")
    z = _z(f, fs)
    C = np.broadcast_to(ctrl.K.astype(complex), (z.size, 3, 8)).copy()
    if ctrl.integrator:
        C[:, :, 5:8] += (1.0 / fs) / (z - 1.0)[:, None, None] * ctrl.K_i[None]
    return C


def input_sensitivity3d(params: CornerParams, f: np.ndarray, fs: float,
                        ctrl: CornerLQR | None = None,
                        model: CornerModel = CORNER_MODEL) -> np.ndarray:
    """``S = (I + C G)^-1`` at ``f`` [Hz], shape (F, 3, 3), complex: the wheel currents
    per unit reference (column i: reference of wheel i) in closed loop.

    Parameters
    ----------
    params : CornerParams
        The plant (its sampled-data FRF, tilt filter included).
    f : ndarray, shape (F,)
        Frequencies [Hz] (not 0: the integrators).
    fs : float
        Sample rate [Hz].
    ctrl : CornerLQR, optional
        Default :func:`nominal_controller`.
    model : CornerModel
        Its ``tau_c`` is the filter's time constant.
    """
    ctrl = nominal_controller(fs) if ctrl is None else ctrl
    G = np.moveaxis(model.frf(params, f, fs), -1, 0)  # (F, 8, 3)
    CG = controller_frf(ctrl, f, fs) @ G
    return np.linalg.inv(np.eye(3)[None] + CG)


def tilt_gravity_jacobian(params: CornerParams) -> np.ndarray:
    """``d(beta, gamma) / d g_b`` at the corner equilibrium, shape (2, 3) [rad s^2/m]:
    the left inverse of ``d g_b / d(beta, gamma)`` orthogonal to ``g_b`` (the tilt does not
    depend on the length of the gravity estimate)."""
    lin = linearize3d(params)
    D = dgravity_dphi(lin.phi0, params.g0)[:, 1:3]  # (3, 2)
    return np.linalg.pinv(D)


def output_noise_level(params: CornerParams, f: np.ndarray, fs: float, *, acc_noise: float,
                       gyro_noise: float, wheel_noise: float, input_noise: float = 0.0,
                       tau_c: float | None = None, layout: ImuLayout | None = None,
                       model: CornerModel = CORNER_MODEL) -> np.ndarray:
    """``4 H Sigma H^H`` of the module docstring at ``f`` [Hz], shape (F, 8, 8), complex.

    The covariance of the equation error ``Y - G U`` of one period's DFT (scaled by 2/N)
    is this over N; the mean of P periods and R realizations divides it by P R.

    Parameters
    ----------
    params : CornerParams
        The plant (equilibrium, FRF for the input noise).
    f : ndarray, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    acc_noise, gyro_noise, wheel_noise, input_noise : float
        The simulator's white noises (:class:`cubli_sysid.corner.simulation.CornerSettings`)
        [m/s^2, rad/s, rad/s, A].
    tau_c : float, optional
        Filter time constant [s]; default ``model.tau_c``.
    layout : ImuLayout, optional
        IMU layout (default face centres).
    model : CornerModel
    """
    z = _z(f, fs)
    T = 1.0 / float(fs)
    tau = model.tau_c if tau_c is None else float(tau_c)
    kap = T / (tau + T)
    est = TiltEstimator.from_layout(layout)
    Fk = linearize3d(params).F[1:3]  # (2, 3)
    J = tilt_gravity_jacobian(params)
    den = (1.0 - (1.0 - kap) / z)[:, None, None]
    H = np.zeros((z.size, 8, 12), dtype=complex)
    H[:, :2, 0:3] = (1.0 - kap) * T * 0.5 * (1.0 + 1.0 / z)[:, None, None] * Fk / den
    H[:, :2, 3:6] = kap * J / den
    H[:, 2:5, 0:3] = np.eye(3)
    H[:, 5:8, 6:9] = np.eye(3)
    if input_noise > 0:
        H[:, :, 9:12] = np.moveaxis(model.frf(params, f, fs), -1, 0)
    sig2 = np.repeat([gyro_noise**2 / est.layout.n, (acc_noise * est.noise_gain) ** 2,
                      wheel_noise**2, input_noise**2], 3)
    return 4.0 * np.einsum("fia,a,fja->fij", H, sig2, np.conj(H))
