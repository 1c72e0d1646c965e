"""Compiled closed loop of the corner simulator (numba): the ``engine="numba"`` path.

The same computation as :func:`cubli_sysid.corner.simulation._run_loop`, sample by sample
and in the same order: the fall check, the six accelerometers (eq. 31) and gyros with
their biases and the same noise arrays, the averaged gyros, the static tilt estimator
(eq. 36), the complementary filter, the corner LQR with its wheel-angle integrators, the
saturation and the RK4 sub-steps of :func:`cubli_sysid.corner.model.rk4_step_fast`
(the same expressions, the quaternion renormalised after the sample). The state and the
estimator live in scalars; one experiment is one call of the compiled loop.

It is not bit-identical to the numpy reference: numpy sums its small matrix products
(``@``, ``einsum``, ``np.linalg.norm``) through BLAS or its own kernels, the compiled loop
in a fixed order, so the two differ by rounding (about 1e-16 relative per sample). The
stable closed loop keeps the difference at that level; ``tests/test_corner_fastsim.py``
checks every logged signal and the truth to 1e-9.

numba is imported with this module; :mod:`cubli_sysid.corner.simulation` imports it only
when the compiled engine is asked for.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np

from cubli_sysid.edge.fastsim import default_threads
from cubli_sysid.errors import CubliError

__all__ = ["LoopConstants", "LoopInput", "LoopOutput", "map_threads", "run_loop", "run_loops"]


@dataclass(frozen=True, eq=False)
class LoopConstants:
    """What every experiment of a call shares: plant, sensors, estimator, controller.

    Attributes
    ----------
    plant : ndarray (30,)
        ``Theta`` (9, row-major), ``Theta_hat^-1`` (9), ``Theta_w``, ``K_m``, ``C_w``,
        ``c`` (3 each) [SI].
    g0, i_max : float
        Gravity [m/s^2] and current limit [A].
    positions : ndarray (n_imu, 3)
        IMU positions in {B} [m].
    rotations : ndarray (n_imu, 3, 3)
        ``B_Ai R`` of each IMU.
    x_hat0 : ndarray (n_imu,)
        First column of the estimator's ``X_hat``.
    up : ndarray (3,)
        Centre-of-mass direction (upright at rest).
    cos_fall : float
        Cosine of the fall angle.
    K : ndarray (3, 8), K_i : ndarray (3, 3)
        Controller gains (``K_i`` used only with ``integrator``).
    integrator : bool
    phi0 : ndarray (2,)
        Pitch and roll the controller regulates about [rad].
    T : float
        Sample time [s].
    substeps : int
        RK4 steps per sample.
    tau_c : float
        Complementary-filter time constant [s].
    """

    plant: np.ndarray
    g0: float
    i_max: float
    positions: np.ndarray
    rotations: np.ndarray
    x_hat0: np.ndarray
    up: np.ndarray
    cos_fall: float
    K: np.ndarray
    K_i: np.ndarray
    integrator: bool
    phi0: np.ndarray
    T: float
    substeps: int
    tau_c: float


@dataclass(frozen=True, eq=False)
class LoopInput:
    """One experiment: initial state, references and noise (shapes of ``_CornerNoise``).

    ``x0`` (10,), ``xi0`` (3,), ``r`` (n, 3) [A], ``acc``, ``gyro`` (n, n_imu, 3),
    ``ww``, ``u`` (n, 3), ``acc_bias``, ``gyro_bias`` (n_imu, 3).
    """

    x0: np.ndarray
    xi0: np.ndarray
    r: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray
    ww: np.ndarray
    u: np.ndarray
    acc_bias: np.ndarray
    gyro_bias: np.ndarray


@dataclass(frozen=True, eq=False)
class LoopOutput:
    """What the loop logged: ``u``, ``omega_h``, ``omega_w`` (n, 3), ``tilt`` (n, 2),
    ``true_x`` (n, 10), ``imu_acc``, ``imu_gyro`` (n, n_imu, 3) or None, the largest tilt
    [deg], the number of saturated samples, and the fall: ``fell_at`` the sample (-1:
    none) and ``fell_tilt`` its tilt [deg]. After a fall the arrays past it are unset."""

    u: np.ndarray
    omega_h: np.ndarray
    omega_w: np.ndarray
    tilt: np.ndarray
    true_x: np.ndarray
    imu_acc: np.ndarray | None
    imu_gyro: np.ndarray | None
    max_tilt: float
    n_sat: int
    fell_at: int
    fell_tilt: float


@numba.njit(cache=True)
def _rhs(pc, g0, x0, x1, x2, x3, w1, w2, w3, v1, v2, v3, u0, u1, u2):  # pragma: no cover
    """``model._rhs_scalar``, term for term (the same rounding)."""
    n = 1.0 / math.sqrt(x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3)
    a, b, c_, d = x0 * n, x1 * n, x2 * n, x3 * n
    s = -g0
    g1 = s * 2 * (b * d - a * c_)
    g2 = s * 2 * (c_ * d + a * b)
    g3 = s * (1 - 2 * (b * b + c_ * c_))
    L1 = pc[0] * w1 + pc[1] * w2 + pc[2] * w3 + pc[18] * v1
    L2 = pc[3] * w1 + pc[4] * w2 + pc[5] * w3 + pc[19] * v2
    L3 = pc[6] * w1 + pc[7] * w2 + pc[8] * w3 + pc[20] * v3
    m1 = pc[21] * u0 - pc[24] * v1
    m2 = pc[22] * u1 - pc[25] * v2
    m3 = pc[23] * u2 - pc[26] * v3
    c1, c2, c3 = pc[27], pc[28], pc[29]
    f1 = L2 * w3 - L3 * w2 + c2 * g3 - c3 * g2 - m1
    f2 = L3 * w1 - L1 * w3 + c3 * g1 - c1 * g3 - m2
    f3 = L1 * w2 - L2 * w1 + c1 * g2 - c2 * g1 - m3
    a1 = pc[9] * f1 + pc[10] * f2 + pc[11] * f3
    a2 = pc[12] * f1 + pc[13] * f2 + pc[14] * f3
    a3 = pc[15] * f1 + pc[16] * f2 + pc[17] * f3
    return (-0.5 * (x1 * w1 + x2 * w2 + x3 * w3),
            0.5 * (x0 * w1 + x2 * w3 - x3 * w2),
            0.5 * (x0 * w2 + x3 * w1 - x1 * w3),
            0.5 * (x0 * w3 + x1 * w2 - x2 * w1),
            a1, a2, a3,
            m1 / pc[18] - a1, m2 / pc[19] - a2, m3 / pc[20] - a3)


@numba.njit(cache=True)
def _rk4(pc, g0, x, u, dt, substeps):  # pragma: no cover - compiled
    """``model.rk4_step_fast`` in place on ``x`` (10,) under the held current ``u``."""
    h = dt / substeps
    hh = 0.5 * h
    h6 = h / 6
    y = np.empty(10)
    for _ in range(substeps):
        k1 = _rhs(pc, g0, x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8], x[9],
                  u[0], u[1], u[2])
        for i in range(10):
            y[i] = x[i] + hh * k1[i]
        k2 = _rhs(pc, g0, y[0], y[1], y[2], y[3], y[4], y[5], y[6], y[7], y[8], y[9],
                  u[0], u[1], u[2])
        for i in range(10):
            y[i] = x[i] + hh * k2[i]
        k3 = _rhs(pc, g0, y[0], y[1], y[2], y[3], y[4], y[5], y[6], y[7], y[8], y[9],
                  u[0], u[1], u[2])
        for i in range(10):
            y[i] = x[i] + h * k3[i]
        k4 = _rhs(pc, g0, y[0], y[1], y[2], y[3], y[4], y[5], y[6], y[7], y[8], y[9],
                  u[0], u[1], u[2])
        for i in range(10):
            x[i] = x[i] + h6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i])
    nq = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3])
    for i in range(4):
        x[i] = x[i] / nq


@numba.njit(cache=True)
def _sensors(pc, g0, P, Rot, x, u_app, acc_bias, gyro_bias, acc_noise, gyro_noise,
             acc, gyro):  # pragma: no cover - compiled
    """Accelerometer and gyro readings (n_imu, 3) of state ``x`` into ``acc``, ``gyro``
    (``simulate_accelerometers`` + bias + noise, ``simulate_gyros`` + bias + noise)."""
    qn = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3])
    w, qx, qy, qz = x[0] / qn, x[1] / qn, x[2] / qn, x[3] / qn
    gb0 = -g0 * (2 * (qx * qz - w * qy))
    gb1 = -g0 * (2 * (qy * qz + w * qx))
    gb2 = -g0 * (1 - 2 * (qx * qx + qy * qy))
    wh0, wh1, wh2 = x[4], x[5], x[6]
    # housing acceleration (model.accelerations)
    L0 = pc[0] * wh0 + pc[1] * wh1 + pc[2] * wh2 + pc[18] * x[7]
    L1 = pc[3] * wh0 + pc[4] * wh1 + pc[5] * wh2 + pc[19] * x[8]
    L2 = pc[6] * wh0 + pc[7] * wh1 + pc[8] * wh2 + pc[20] * x[9]
    m0 = pc[21] * u_app[0] - pc[24] * x[7]
    m1 = pc[22] * u_app[1] - pc[25] * x[8]
    m2 = pc[23] * u_app[2] - pc[26] * x[9]
    c0, c1, c2 = pc[27], pc[28], pc[29]
    f0 = (L1 * wh2 - L2 * wh1) + (c1 * gb2 - c2 * gb1) - m0
    f1 = (L2 * wh0 - L0 * wh2) + (c2 * gb0 - c0 * gb2) - m1
    f2 = (L0 * wh1 - L1 * wh0) + (c0 * gb1 - c1 * gb0) - m2
    d0 = pc[9] * f0 + pc[10] * f1 + pc[11] * f2
    d1 = pc[12] * f0 + pc[13] * f1 + pc[14] * f2
    d2 = pc[15] * f0 + pc[16] * f1 + pc[17] * f2
    # Rt = [d omega x] + [omega x]^2
    s00 = -(wh2 * wh2) - wh1 * wh1
    s11 = -(wh2 * wh2) - wh0 * wh0
    s22 = -(wh1 * wh1) - wh0 * wh0
    Rt = np.empty((3, 3))
    Rt[0, 0] = 0.0 + s00
    Rt[0, 1] = -d2 + wh1 * wh0
    Rt[0, 2] = d1 + wh2 * wh0
    Rt[1, 0] = d2 + wh0 * wh1
    Rt[1, 1] = 0.0 + s11
    Rt[1, 2] = -d0 + wh2 * wh1
    Rt[2, 0] = -d1 + wh0 * wh2
    Rt[2, 1] = d0 + wh1 * wh2
    Rt[2, 2] = 0.0 + s22
    for j in range(P.shape[0]):
        a0 = Rt[0, 0] * P[j, 0] + Rt[0, 1] * P[j, 1] + Rt[0, 2] * P[j, 2] - gb0
        a1 = Rt[1, 0] * P[j, 0] + Rt[1, 1] * P[j, 1] + Rt[1, 2] * P[j, 2] - gb1
        a2 = Rt[2, 0] * P[j, 0] + Rt[2, 1] * P[j, 1] + Rt[2, 2] * P[j, 2] - gb2
        for i in range(3):
            s = Rot[j, 0, i] * a0 + Rot[j, 1, i] * a1 + Rot[j, 2, i] * a2
            acc[j, i] = s + acc_bias[j, i] + acc_noise[j, i]
            s = Rot[j, 0, i] * wh0 + Rot[j, 1, i] * wh1 + Rot[j, 2, i] * wh2
            gyro[j, i] = s + gyro_bias[j, i] + gyro_noise[j, i]
    return gb0, gb1, gb2


@numba.njit(cache=True, inline="always")
def _rotate_gravity(g, w0, w1, w2, T):  # pragma: no cover - compiled
    """``tilt.rotate_gravity`` of ``g`` (3,) in place: ``exp(-[omega x] T) g``."""
    w0, w1, w2 = w0 * T, w1 * T, w2 * T
    th = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if th < 1e-12:
        k0 = k1 = k2 = 0.0
    else:
        k0, k1, k2 = w0 / th, w1 / th, w2 / th
    c, s = math.cos(th), math.sin(-th)
    x0 = k1 * g[2] - k2 * g[1]
    x1 = k2 * g[0] - k0 * g[2]
    x2 = k0 * g[1] - k1 * g[0]
    kg = k0 * g[0] + k1 * g[1] + k2 * g[2]
    g0 = g[0] * c + x0 * s + k0 * kg * (1 - c)
    g1 = g[1] * c + x1 * s + k1 * kg * (1 - c)
    g2 = g[2] * c + x2 * s + k2 * kg * (1 - c)
    g[0], g[1], g[2] = g0, g1, g2


@numba.njit(cache=True)
def _estimate(Rot, xh0, acc, gyro, g, w_prev, first, kappa, T, g0, est):  # pragma: no cover
    """Averaged gyros, static gravity estimate (eq. 36) and the complementary filter's
    update of ``g`` (3,) in place; ``est`` (5,) receives ``beta, gamma, omega_h``."""
    n_imu = Rot.shape[0]
    wm0 = wm1 = wm2 = 0.0
    ga0 = ga1 = ga2 = 0.0
    for j in range(n_imu):
        b0 = Rot[j, 0, 0] * gyro[j, 0] + Rot[j, 0, 1] * gyro[j, 1] + Rot[j, 0, 2] * gyro[j, 2]
        b1 = Rot[j, 1, 0] * gyro[j, 0] + Rot[j, 1, 1] * gyro[j, 1] + Rot[j, 1, 2] * gyro[j, 2]
        b2 = Rot[j, 2, 0] * gyro[j, 0] + Rot[j, 2, 1] * gyro[j, 1] + Rot[j, 2, 2] * gyro[j, 2]
        wm0, wm1, wm2 = wm0 + b0, wm1 + b1, wm2 + b2
        b0 = Rot[j, 0, 0] * acc[j, 0] + Rot[j, 0, 1] * acc[j, 1] + Rot[j, 0, 2] * acc[j, 2]
        b1 = Rot[j, 1, 0] * acc[j, 0] + Rot[j, 1, 1] * acc[j, 1] + Rot[j, 1, 2] * acc[j, 2]
        b2 = Rot[j, 2, 0] * acc[j, 0] + Rot[j, 2, 1] * acc[j, 1] + Rot[j, 2, 2] * acc[j, 2]
        ga0, ga1, ga2 = ga0 + b0 * xh0[j], ga1 + b1 * xh0[j], ga2 + b2 * xh0[j]
    wm0, wm1, wm2 = wm0 / n_imu, wm1 / n_imu, wm2 / n_imu
    if first:  # the first sample takes the accelerometers as they are
        g[0], g[1], g[2] = -ga0, -ga1, -ga2
    else:
        _rotate_gravity(g, 0.5 * (wm0 + w_prev[0]), 0.5 * (wm1 + w_prev[1]),
                        0.5 * (wm2 + w_prev[2]), T)
        g[0] = (1 - kappa) * g[0] + kappa * -ga0
        g[1] = (1 - kappa) * g[1] + kappa * -ga1
        g[2] = (1 - kappa) * g[2] + kappa * -ga2
    scale = g0 / math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
    g[0], g[1], g[2] = g[0] * scale, g[1] * scale, g[2] * scale
    w_prev[0], w_prev[1], w_prev[2] = wm0, wm1, wm2
    est[0] = math.atan2(g[0], math.hypot(g[1], g[2]))
    est[1] = math.atan2(-g[1], -g[2])
    est[2], est[3], est[4] = wm0, wm1, wm2


@numba.njit(cache=True)
def _control(K, K_i, integrator, phi0, est, x, n_ww, xi, r, i_max, xv, u):  # pragma: no cover
    """The LQR on the estimated deviation state ``xv`` (8,) (the integrators ``xi``
    before this sample's update), saturated into ``u`` (3,); whether a current was
    clipped."""
    xv[0] = (est[0] - phi0[0] + np.pi) % (2 * np.pi) - np.pi
    xv[1] = (est[1] - phi0[1] + np.pi) % (2 * np.pi) - np.pi
    xv[2], xv[3], xv[4] = est[2], est[3], est[4]
    for i in range(3):
        xv[5 + i] = x[7 + i] + n_ww[i]
    sat = False
    for i in range(3):
        s = 0.0
        for j in range(8):
            s += xv[j] * K[i, j]
        ui = -s
        if integrator:
            s = 0.0
            for j in range(3):
                s += xi[j] * K_i[i, j]
            ui = ui - s
        ui = ui + r[i]
        us = min(max(ui, -i_max), i_max)
        if us != ui:
            sat = True
        u[i] = us
    return sat


@numba.njit(cache=True, nogil=True)
def _loop(pc, g0, i_max, P, Rot, xh0, up, cos_fall, K, K_i, integrator, phi0, T, substeps,
          kappa, x, xi, r, n_acc, n_gyro, n_ww, n_u, acc_bias, gyro_bias, log_imu,
          out_u, out_wh, out_ww, out_tilt, out_x, out_acc, out_gyro, stats):  # pragma: no cover
    """The sampled loop of one experiment (see ``simulation._run_loop``).

    ``stats`` (4,) receives the largest tilt [deg], the saturated samples, the sample of
    a fall (-1: none) and its tilt [deg]; ``x`` and ``xi`` are advanced in place.
    """
    n_imu = P.shape[0]
    acc = np.empty((n_imu, 3))
    gyro = np.empty((n_imu, 3))
    g = np.empty(3)
    w_prev = np.zeros(3)
    est = np.empty(5)
    u_app = np.zeros(3)
    u = np.empty(3)
    xv = np.empty(8)
    max_tilt = 0.0
    n_sat = 0
    stats[2] = -1.0
    for k in range(r.shape[0]):
        # fall check on the true attitude (quat_to_rotation's third row)
        qn = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3])
        w, qx, qy, qz = x[0] / qn, x[1] / qn, x[2] / qn, x[3] / qn
        cos_tilt = (2 * (qx * qz - w * qy) * up[0] + 2 * (qy * qz + w * qx) * up[1]
                    + (1 - 2 * (qx * qx + qy * qy)) * up[2])
        tilt = math.degrees(math.acos(min(1.0, max(-1.0, cos_tilt))))
        max_tilt = max(max_tilt, tilt)
        if cos_tilt < cos_fall:
            stats[2] = k
            stats[3] = tilt
            break
        _sensors(pc, g0, P, Rot, x, u_app, acc_bias, gyro_bias, n_acc[k], n_gyro[k],
                 acc, gyro)
        _estimate(Rot, xh0, acc, gyro, g, w_prev, k == 0, kappa, T, g0, est)
        if _control(K, K_i, integrator, phi0, est, x, n_ww[k], xi, r[k], i_max, xv, u):
            n_sat += 1
        for i in range(3):
            xi[i] = xi[i] + T * xv[5 + i]
            out_u[k, i] = u[i]
            out_ww[k, i] = xv[5 + i]
            out_wh[k, i] = est[2 + i]
        out_tilt[k, 0], out_tilt[k, 1] = est[0], est[1]
        for i in range(10):
            out_x[k, i] = x[i]
        if log_imu:
            out_acc[k] = acc
            out_gyro[k] = gyro
        for i in range(3):
            u_app[i] = u[i] + n_u[k, i]
        _rk4(pc, g0, x, u_app, T, substeps)
    stats[0] = max_tilt
    stats[1] = n_sat


def _check_shapes(c: LoopConstants, job: LoopInput, n: int, n_imu: int) -> None:
    """CubliError naming the first array whose shape does not fit."""
    want = {"plant": (c.plant, (30,)), "positions": (c.positions, (n_imu, 3)),
            "rotations": (c.rotations, (n_imu, 3, 3)), "x_hat0": (c.x_hat0, (n_imu,)),
            "up": (c.up, (3,)), "K": (c.K, (3, 8)), "K_i": (c.K_i, (3, 3)),
            "phi0": (c.phi0, (2,)), "x0": (job.x0, (10,)), "xi0": (job.xi0, (3,)),
            "r": (job.r, (n, 3)), "acc": (job.acc, (n, n_imu, 3)),
            "gyro": (job.gyro, (n, n_imu, 3)), "ww": (job.ww, (n, 3)), "u": (job.u, (n, 3)),
            "acc_bias": (job.acc_bias, (n_imu, 3)), "gyro_bias": (job.gyro_bias, (n_imu, 3))}
    for name, (a, shape) in want.items():
        if np.shape(a) != shape:
            raise CubliError(f"corner loop: {name} must have shape {shape}, got {np.shape(a)}")
    if int(c.substeps) < 1:
        raise CubliError(f"corner loop: substeps must be >= 1, got {c.substeps}")


def run_loop(c: LoopConstants, job: LoopInput, log_imu: bool = False) -> LoopOutput:
    """Run the corner loop of one experiment (the compiled loop releases the GIL).

    The shapes are checked first (the compiled loop does not check its indices)."""
    n, n_imu = np.shape(job.r)[0], np.shape(c.positions)[0]
    _check_shapes(c, job, n, n_imu)
    out = [np.empty((n, 3)) for _ in range(3)]
    tilt, true_x = np.empty((n, 2)), np.empty((n, 10))
    m = n if log_imu else 0
    acc, gyro = np.empty((m, n_imu, 3)), np.empty((m, n_imu, 3))
    stats = np.zeros(4)

    def f(a, dtype=float):  # C-contiguous, writable float64: one compiled signature
        return np.require(a, dtype=dtype, requirements=["C", "W"])

    _loop(f(c.plant, dtype=float), float(c.g0), float(c.i_max), f(c.positions, dtype=float),
          f(c.rotations, dtype=float), f(c.x_hat0, dtype=float), f(c.up, dtype=float),
          float(c.cos_fall), f(c.K, dtype=float), f(c.K_i, dtype=float), bool(c.integrator),
          f(c.phi0, dtype=float), float(c.T), int(c.substeps), c.T / (c.tau_c + c.T),
          np.array(job.x0, dtype=float), np.array(job.xi0, dtype=float), f(job.r, dtype=float),
          f(job.acc, dtype=float), f(job.gyro, dtype=float), f(job.ww, dtype=float),
          f(job.u, dtype=float), f(job.acc_bias, dtype=float), f(job.gyro_bias, dtype=float),
          bool(log_imu), out[0], out[1], out[2], tilt, true_x, acc, gyro, stats)
    return LoopOutput(out[0], out[1], out[2], tilt, true_x, acc if log_imu else None,
                      gyro if log_imu else None, float(stats[0]), int(stats[1]),
                      int(stats[2]), float(stats[3]))


def run_loops(const: LoopConstants, jobs: Sequence[LoopInput], log_imu: bool = False,
              threads: int | None = None) -> list[LoopOutput]:
    """Run the corner loop of independent experiments, each its own compiled call.

    The compiled loop releases the GIL; with ``threads > 1`` the experiments are shared
    by that many Python threads (no OpenMP/TBB pool, safe to call from threads and to
    fork afterwards). An experiment's result does not depend on the others nor on
    ``threads``.

    Parameters
    ----------
    const : LoopConstants
    jobs : sequence of LoopInput
        One per experiment; their lengths may differ.
    log_imu : bool
        Keep the raw IMU readings.
    threads : int, optional
        Default :func:`~cubli_sysid.edge.fastsim.default_threads`, at most one per
        experiment.

    Returns
    -------
    list of LoopOutput
        In the order of ``jobs``.
    """
    return map_threads(lambda j: run_loop(const, j, log_imu), jobs, threads)


def map_threads(fn: Callable, items: Iterable, threads: int | None = None) -> list:
    """``[fn(item) for item in items]``, shared by ``threads`` Python threads (default
    :func:`~cubli_sysid.edge.fastsim.default_threads`, at most one per item); in order.
    The first exception of an item is raised."""
    items = list(items)
    threads = default_threads() if threads is None else int(threads)
    threads = max(1, min(threads, len(items)))
    if threads == 1:
        return [fn(item) for item in items]
    with ThreadPoolExecutor(max_workers=threads) as pool:
        return list(pool.map(fn, items))
