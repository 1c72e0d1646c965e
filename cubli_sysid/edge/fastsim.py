"""Compiled closed loop of the edge simulator (numba): the ``engine="numba"`` path.

The same computation as :func:`cubli_sysid.edge.simulation._run_loop` -- the same RK4
sub-step schedule, the same held and delayed input, the same noise arrays, the same
measurement, quantisation, control law and saturation -- written per realization with the
state in scalars, one realization ("column") after the other. The columns are
independent, so a column's result does not depend on which other columns are simulated
with it, nor on the number of threads that share them.

It is not bit-identical to the numpy reference. The compiled loop evaluates ``sin`` and
``tanh`` with the Cephes library's polynomials (:func:`sin`, :func:`tanh`: within 1.5 ulp,
twice as fast as the C library, whose functions dominate the cost), numpy with its own
SIMD kernels; numpy's small matrix products go through BLAS, the compiled loop sums in a
fixed order. The two differ by rounding, about 1e-15 relative per step, and the stable
closed loop keeps the difference there (``tests/test_simulation_fast.py`` checks 1e-9).
One exception: with wheel speed quantisation the loop amplifies any rounding difference
by about e^(0.35 t) (the quantiser has zero slope, so a perturbation of the state loses
the wheel-speed feedback), so the two engines agree to 1e-9 over about the first 30 s and
in distribution only over a long experiment.

numba is imported with this module; :mod:`cubli_sysid.edge.simulation` imports it only
when the compiled engine is asked for, so commands that do not simulate never load it.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

__all__ = ["default_threads", "elementwise", "run_columns", "sin", "tanh"]


#: ``|x|`` up to which :func:`sin` uses its polynomial (pi/4), beyond it the C library's.
_SIN_POLY_LIMIT = 0.7853981633974483


@numba.njit(cache=True, inline="always")
def sin(x):  # pragma: no cover - compiled
    """``sin(x)``, within 1 ulp: for ``|x| <= pi/4`` (the balancing range) the odd
    polynomial of the Cephes library's ``sin.c`` (about twice as fast as the C library's
    ``sin``), else ``np.sin``."""
    if not abs(x) <= _SIN_POLY_LIMIT:
        return np.sin(x)
    z = x * x
    return x + x * z * (((((1.58962301576546568060e-10 * z - 2.50507477628578072866e-8) * z
                           + 2.75573136213857245213e-6) * z - 1.98412698295895385996e-4) * z
                         + 8.33333333332211858878e-3) * z - 1.66666666666666307295e-1)


@numba.njit(cache=True, inline="always")
def tanh(x):  # pragma: no cover - compiled
    """``tanh(x)``, within 1.5 ulp, as the Cephes library's ``tanh.c``: a rational function
    for ``|x| < 0.625``, ``1 - 2 / (exp(2|x|) + 1)`` above (about twice as fast as the C
    library's ``tanh``, the cost of the friction term)."""
    z = abs(x)
    if z > 44.0:  # tanh is 1 to double precision long before
        return 1.0 if x > 0.0 else -1.0
    if z >= 0.625:
        z = 1.0 - 2.0 / (np.exp(2.0 * z) + 1.0)
        return -z if x < 0.0 else z
    if x == 0.0:
        return x
    s = x * x
    return x + x * s * ((-9.64399179425052238628e-1 * s - 9.92877231001918586564e1) * s
                        - 1.61468768441708447952e3) / (
        ((s + 1.12811678491632931402e2) * s + 2.23548839060100448583e3) * s
        + 4.84406305325125486048e3)


@numba.njit(cache=True)
def _map(fn_id, x):  # pragma: no cover - compiled
    """``sin`` (0) or ``tanh`` (1) of every element (for the tests)."""
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = sin(x[i]) if fn_id == 0 else tanh(x[i])
    return out


def elementwise(name: str, x: np.ndarray) -> np.ndarray:
    """The compiled loop's ``"sin"`` or ``"tanh"`` applied to a 1-D float array."""
    return _map({"sin": 0, "tanh": 1}[name], np.ascontiguousarray(x, dtype=float))


@numba.njit(cache=True, inline="always")
def _f(M, b0, b1, b2, z0, z1, z2, inv_eps, friction):  # pragma: no cover - compiled
    """``dx/dt = M [z; sin z0; tanh(z2 / eps)] + B i`` (see ``integrator._RK4``)."""
    s = sin(z0)
    t = tanh(z2 * inv_eps) if friction else 0.0
    f0 = M[0, 0] * z0 + M[0, 1] * z1 + M[0, 2] * z2 + M[0, 3] * s + M[0, 4] * t + b0
    f1 = M[1, 0] * z0 + M[1, 1] * z1 + M[1, 2] * z2 + M[1, 3] * s + M[1, 4] * t + b1
    f2 = M[2, 0] * z0 + M[2, 1] * z1 + M[2, 2] * z2 + M[2, 3] * s + M[2, 4] * t + b2
    return f0, f1, f2


@numba.njit(cache=True, inline="always")
def _rk4(M, B, a, h, x0, x1, x2, inv_eps, friction):  # pragma: no cover - compiled
    """One classical RK4 step of length ``h`` [s] under the held current ``a`` [A]."""
    b0, b1, b2 = B[0] * a, B[1] * a, B[2] * a
    hh = 0.5 * h
    k00, k01, k02 = _f(M, b0, b1, b2, x0, x1, x2, inv_eps, friction)
    k10, k11, k12 = _f(M, b0, b1, b2, k00 * hh + x0, k01 * hh + x1, k02 * hh + x2,
                       inv_eps, friction)
    k20, k21, k22 = _f(M, b0, b1, b2, k10 * hh + x0, k11 * hh + x1, k12 * hh + x2,
                       inv_eps, friction)
    k30, k31, k32 = _f(M, b0, b1, b2, k20 * h + x0, k21 * h + x1, k22 * h + x2,
                       inv_eps, friction)
    c0, c1 = h / 6.0, h / 3.0
    x0 = x0 + (((c0 * k00 + c1 * k10) + c1 * k20) + c0 * k30)
    x1 = x1 + (((c0 * k01 + c1 * k11) + c1 * k21) + c0 * k31)
    x2 = x2 + (((c0 * k02 + c1 * k12) + c1 * k22) + c0 * k32)
    return x0, x1, x2


@numba.njit(cache=True)
def _column(c, M, B, K, ref, tilt0, w_proc, v_meas, i_max, q, limit, inv_eps, friction,
            hs, which, d, states, meas, ucmd, app, first_bad, bad_value):  # pragma: no cover
    """Run the loop of column ``c``; stop at its first sample beyond the fall limit."""
    n = ref.shape[1]
    x0, x1, x2 = tilt0[c], 0.0, 0.0
    for k in range(n):
        if not abs(x0) <= limit:  # NaN too
            first_bad[c] = k
            bad_value[c] = x0
            return
        states[c, k, 0], states[c, k, 1], states[c, k, 2] = x0, x1, x2
        y0 = x0 + v_meas[c, k, 0]
        y1 = x1 + v_meas[c, k, 1]
        y2 = x2 + v_meas[c, k, 2]
        if q > 0.0:
            y2 = np.rint(y2 / q) * q
        meas[c, k, 0], meas[c, k, 1], meas[c, k, 2] = y0, y1, y2
        u = ref[c, k] - ((K[0] * y0 + K[1] * y1) + K[2] * y2)
        if u < -i_max:
            u = -i_max
        if u > i_max:
            u = i_max
        ucmd[c, k] = u
        app[c, k + d + 1] = u + w_proc[c, k]
        a_prev, a_now = app[c, k], app[c, k + 1]
        for j in range(hs.size):
            a = a_now if which[j] else a_prev
            x0, x1, x2 = _rk4(M, B, a, hs[j], x0, x1, x2, inv_eps, friction)
    if not (abs(x0) <= limit and np.isfinite(x1) and np.isfinite(x2)):
        first_bad[c] = n
        bad_value[c] = x0


@numba.njit(cache=True, nogil=True)
def _columns(start, stop, M, B, K, ref, tilt0, w_proc, v_meas, i_max, q, limit, inv_eps,
             friction, hs, which, d, states, meas, ucmd, app, first_bad,
             bad_value):  # pragma: no cover - compiled
    for c in range(start, stop):
        _column(c, M, B, K, ref, tilt0, w_proc, v_meas, i_max, q, limit, inv_eps, friction,
                hs, which, d, states, meas, ucmd, app, first_bad, bad_value)


def default_threads() -> int:
    """Threads for :func:`run_columns`: the CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def run_columns(
    M: np.ndarray,
    B: np.ndarray,
    K: np.ndarray,
    ref: np.ndarray,
    tilt0: np.ndarray,
    w_proc: np.ndarray,
    v_meas: np.ndarray,
    i_max: float,
    quantization: float,
    fall_limit: float,
    inv_eps: float,
    friction: bool,
    schedule: list[tuple[float, int]],
    d: int,
    threads: int | None = None,
) -> tuple[np.ndarray, ...]:
    """Run the sampled LQR loop of ``C`` independent realizations (columns).

    The compiled loop releases the GIL; with ``threads > 1`` contiguous groups of columns
    run in that many Python threads (no OpenMP/TBB pool, so it is safe to call from
    threads and to fork afterwards). The result does not depend on ``threads``.

    Parameters
    ----------
    M : ndarray, shape (3, 5)
        ``[A - c1 e0' | c1 | c2]`` of the plant (``integrator._RK4.M``).
    B : ndarray, shape (3,)
        Input vector [per A].
    K : ndarray, shape (3,)
        Feedback gain (``u = r - K y``).
    ref : ndarray, shape (C, n)
        Reference of each column [A].
    tilt0 : ndarray, shape (C,)
        Initial tilt [rad] (rates start at zero).
    w_proc : ndarray, shape (C, n)
        Process noise on the applied current [A].
    v_meas : ndarray, shape (C, n, 3)
        Measurement noise of ``theta_h, omega_h, omega_w``.
    i_max, quantization, fall_limit, inv_eps : float
        Current limit [A], wheel speed resolution [rad/s] (0: none), fall limit [rad],
        ``1 / friction_eps`` [s/rad].
    friction : bool
        Whether the Coulomb term is evaluated.
    schedule : list of (h, which)
        RK4 sub-steps of a sample: length [s] and 0 for the previous sample's input.
    d : int
        Whole samples of input delay.
    threads : int, optional
        Threads to share the columns (default :func:`default_threads`; at most one per
        2 columns).

    Returns
    -------
    states, meas : ndarray, shape (C, n, 3)
        True and measured state at each sample instant.
    ucmd : ndarray, shape (C, n)
        Saturated command [A].
    app : ndarray, shape (C, n + d + 1)
        ``app[:, j + d + 1]`` is the current applied from sample ``j`` on [A].
    first_bad : ndarray of int, shape (C,)
        First sample whose tilt is beyond the fall limit (``n``: the state after the last
        sample), -1 where the column did not fall; a column stops there.
    bad_value : ndarray, shape (C,)
        The tilt at ``first_bad`` [rad].
    """
    C, n = ref.shape
    states = np.empty((C, n, 3))
    meas = np.empty((C, n, 3))
    ucmd = np.empty((C, n))
    app = np.zeros((C, n + d + 1))
    first_bad = np.full(C, -1, dtype=np.int64)
    bad_value = np.zeros(C)
    hs = np.array([h for h, _ in schedule], dtype=float)
    which = np.array([w for _, w in schedule], dtype=np.int64)
    args = (np.ascontiguousarray(M, dtype=float), np.ascontiguousarray(B, dtype=float),
            np.ascontiguousarray(K, dtype=float), np.ascontiguousarray(ref, dtype=float),
            np.ascontiguousarray(tilt0, dtype=float), np.ascontiguousarray(w_proc, dtype=float),
            np.ascontiguousarray(v_meas, dtype=float), float(i_max), float(quantization),
            float(fall_limit), float(inv_eps), bool(friction), hs, which, int(d), states, meas,
            ucmd, app, first_bad, bad_value)
    threads = default_threads() if threads is None else int(threads)
    threads = max(1, min(threads, C // 2))
    bounds = np.linspace(0, C, threads + 1).round().astype(int)
    if threads == 1:
        _columns(0, C, *args)
    else:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            jobs = [pool.submit(_columns, int(lo), int(hi), *args)
                    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
            for job in jobs:
                job.result()
    return states, meas, ucmd, app, first_bad, bad_value
