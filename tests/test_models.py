"""Independent checks of the edge model (:mod:`cubli_sysid.models`).

Every test compares the library against something it was not derived from: numerical
Jacobians, transfer functions derived by hand, a fine-step ODE simulation, quadrature of
the matrix exponential, :func:`scipy.signal.cont2discrete`, finite differences, a plain
scalar re-implementation, a conservation law, and a Nyquist-style margin computation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.optimize
import scipy.signal

from cubli_sysid import edge as models
from cubli_sysid.edge.params import NOMINAL, EdgeParams
from cubli_sysid.errors import CubliError

FS = 50.0
T = 1.0 / FS


# --------------------------------------------------------------------------- helpers


def _random_params(seed: int) -> EdgeParams:
    """A physically plausible parameter set far from nominal (every field changed)."""
    rng = np.random.default_rng(seed)
    scale = lambda: float(rng.uniform(0.5, 2.0))  # noqa: E731
    Theta_w = NOMINAL.Theta_w * scale()
    return NOMINAL.replace(
        K_m=NOMINAL.K_m * scale(),
        C_w=NOMINAL.C_w * scale(),
        Theta_w=Theta_w,
        Theta=Theta_w * float(rng.uniform(3.0, 20.0)),
        m_h=NOMINAL.m_h * scale(),
        m_w=NOMINAL.m_w * scale(),
        l_h=NOMINAL.l_h * scale(),
        l_w=NOMINAL.l_w * scale(),
        g0=float(rng.uniform(9.7, 9.9)),
    )


PARAM_SETS = [NOMINAL, _random_params(1), _random_params(2)]


def _mgl(p: EdgeParams) -> float:
    return p.g0 * (p.m_h * p.l_h + p.m_w * p.l_w)


def _linear_ode(p: EdgeParams):
    """dx/dt of the linearised edge written from the physics (not from ``linearize``).

    Housing: (Theta - Theta_w) d omega_h = mgl theta - T_w; wheel (absolute rate
    omega_h + omega_w): Theta_w d(omega_h + omega_w) = T_w; T_w = K_m u - C_w omega_w.
    """
    Th = p.Theta - p.Theta_w
    mgl = _mgl(p)

    def f(t, x, u):
        theta, omega_h, omega_w = x
        torque = p.K_m * u - p.C_w * omega_w
        domega_h = (mgl * theta - torque) / Th
        return [omega_h, domega_h, torque / p.Theta_w - domega_h]

    return f


def _zoh_cont2discrete(p: EdgeParams, t: float) -> tuple[np.ndarray, np.ndarray]:
    A, B = models.linearize(p)
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B[:, None], np.eye(3), np.zeros((3, 1))), t)
    return Ad, Bd[:, 0]


def _gamma_quad(A: np.ndarray, B: np.ndarray, t: float) -> np.ndarray:
    """int_0^t expm(A s) B ds by 24-point Gauss-Legendre quadrature (the integrand is entire
    and varies slowly over one sample, so this is exact to rounding)."""
    nodes, weights = np.polynomial.legendre.leggauss(24)
    s = 0.5 * t * (nodes + 1.0)
    return 0.5 * t * sum(w * (scipy.linalg.expm(A * si) @ B) for si, w in zip(s, weights,
                                                                            strict=True))


def _delay_split(tau: float) -> tuple[int, float]:
    d = int(math.floor(tau / T + 1e-9))
    return d, max(tau - d * T, 0.0)


def _delayed_blocks_quad(p: EdgeParams, tau: float):
    """(A_d, B_0, B_1, d) of x[k+1] = A_d x[k] + B_0 u[k-d] + B_1 u[k-d-1], by quadrature.

    Over one sample the command u[k-d-1] acts during the first tau_f seconds, then
    u[k-d]: B_1 = expm(A (T - tau_f)) Gamma(tau_f), B_0 = Gamma(T - tau_f).
    """
    A, B = models.linearize(p)
    d, tf = _delay_split(tau)
    A_d = scipy.linalg.expm(A * T)
    B_0 = _gamma_quad(A, B, T - tf)
    B_1 = scipy.linalg.expm(A * (T - tf)) @ _gamma_quad(A, B, tf)
    return A_d, B_0, B_1, d


# --------------------------------------------------------------------------- parameters


def test_params_validation_and_derived_values():
    p = NOMINAL
    assert p.Theta_hat == pytest.approx(5.38e-3 - 0.57e-3, rel=1e-15)
    assert p.mgl == pytest.approx(9.81 * (0.419 * 0.075 + 0.204 * 0.085), rel=1e-15)
    with pytest.raises(CubliError, match="K_m"):
        p.replace(K_m=0.0)
    with pytest.raises(CubliError, match="tau"):
        p.replace(tau=-1e-3)
    with pytest.raises(CubliError, match="Theta"):
        p.replace(Theta=0.5e-3)
    with pytest.raises(CubliError, match="nonsense"):
        p.replace(nonsense=1.0)
    with pytest.raises(CubliError, match="finite"):
        p.replace(l_h=float("inf"))
    assert p.replace(C_w=0.0, C_c=0.0, tau=0.0).C_w == 0.0


# --------------------------------------------------------------------------- nonlinear rhs


@pytest.mark.parametrize("p", PARAM_SETS)
def test_numerical_jacobian_at_upright_equals_linearize(p):
    x0, u0 = np.zeros(3), 0.0
    J = np.zeros((3, 3))
    Jb = np.zeros(3)
    steps = np.array([1e-6, 1e-5, 1e-3])  # per state, to its natural scale
    for j in range(3):
        e = np.zeros(3)
        e[j] = steps[j]
        J[:, j] = (models.rhs(x0 + e, u0, p) - models.rhs(x0 - e, u0, p)) / (2 * steps[j])
    h = 1e-5
    Jb[:] = (models.rhs(x0, u0 + h, p) - models.rhs(x0, u0 - h, p)) / (2 * h)
    A, B = models.linearize(p)
    np.testing.assert_allclose(J, A, rtol=1e-7, atol=1e-9 * np.abs(A).max())
    np.testing.assert_allclose(Jb, B, rtol=1e-9, atol=0)
    # and the brief's closed form, entry by entry
    Th, mgl = p.Theta - p.Theta_w, _mgl(p)
    assert A[1, 0] == pytest.approx(mgl / Th, rel=1e-13)
    assert A[2, 2] == pytest.approx(-p.C_w * (1 / Th + 1 / p.Theta_w), rel=1e-13)
    assert B[2] == pytest.approx(p.K_m * (1 / Th + 1 / p.Theta_w), rel=1e-13)


def test_rhs_equals_plain_scalar_implementation_with_coulomb_friction():
    p = NOMINAL.replace(C_c=2e-3, C_w=0.08e-3)
    eps = 0.05
    rng = np.random.default_rng(7)
    x = rng.normal(size=(200, 3)) * [0.5, 3.0, 50.0]
    x[:20, 2] = rng.normal(size=20) * 0.01  # inside the friction smoothing band
    u = rng.normal(size=200) * 2.0
    got = models.rhs(x, u, p, friction_eps=eps)
    Th = p.Theta - p.Theta_w
    mgl = p.g0 * (p.m_h * p.l_h + p.m_w * p.l_w)
    for i in range(x.shape[0]):
        theta, omega_h, omega_w = (float(v) for v in x[i])
        torque = p.K_m * u[i] - p.C_w * omega_w - p.C_c * math.tanh(omega_w / eps)
        # housing: Th * dwh = mgl sin(theta) - torque; wheel absolute: Tw*(dww+dwh) = torque
        dwh = (mgl * math.sin(theta) - torque) / Th
        dww = torque / p.Theta_w - dwh
        np.testing.assert_allclose(got[i], [omega_h, dwh, dww], rtol=1e-13, atol=1e-12)


def test_rhs_power_balance_and_energy_conservation():
    """dE/dt = T_w omega_w (motor power on the relative rotation) for random states.

    E = 1/2 (Theta - Theta_w) omega_h^2 + 1/2 Theta_w (omega_h + omega_w)^2 + mgl cos(theta).
    """
    p = NOMINAL.replace(C_c=1e-3)
    eps = 1e-2
    rng = np.random.default_rng(3)
    x = rng.normal(size=(500, 3)) * [1.0, 2.0, 100.0]
    u = rng.normal(size=500)
    dx = models.rhs(x, u, p, friction_eps=eps)
    th, wh, ww = x.T
    dth, dwh, dww = dx.T
    Th = p.Theta - p.Theta_w
    dE = Th * wh * dwh + p.Theta_w * (wh + ww) * (dwh + dww) - p.mgl * np.sin(th) * dth
    torque = p.K_m * u - p.C_w * ww - p.C_c * np.tanh(ww / eps)
    scale = np.abs(Th * wh * dwh) + np.abs(p.Theta_w * (wh + ww) * (dwh + dww)) + 1e-12
    np.testing.assert_allclose((dE - torque * ww) / scale, 0.0, atol=1e-12)

    # frictionless, unforced: a trajectory through large angles keeps E to integration accuracy
    q = NOMINAL.replace(C_w=0.0, C_c=0.0)

    def energy(s):
        return (0.5 * (q.Theta - q.Theta_w) * s[1] ** 2 + 0.5 * q.Theta_w * (s[1] + s[2]) ** 2
                + q.mgl * np.cos(s[0]))

    sol = scipy.integrate.solve_ivp(lambda t, s: models.rhs(s, 0.0, q), (0.0, 3.0),
                                    [0.3, -1.0, 40.0], rtol=1e-11, atol=1e-12, method="DOP853",
                                    dense_output=True)
    E = energy(sol.sol(np.linspace(0.0, 3.0, 50)))
    assert np.ptp(E) < 1e-9 * abs(E[0])
    assert np.ptp(sol.y[0]) > 1.0  # it did swing (the check is not vacuous)


def test_rhs_vectorised_over_leading_axes():
    rng = np.random.default_rng(11)
    p = NOMINAL.replace(C_c=1e-3)
    x = rng.normal(size=(4, 5, 3))
    u = rng.normal(size=(4, 5))
    got = models.rhs(x, u, p)
    assert got.shape == (4, 5, 3)
    for i in range(4):
        for j in range(5):
            np.testing.assert_allclose(got[i, j], models.rhs(x[i, j], u[i, j], p), rtol=1e-15)


# --------------------------------------------------------------------------- continuous FRFs


@pytest.mark.parametrize("p", PARAM_SETS)
@pytest.mark.parametrize("tau", [0.0, 0.013])
def test_continuous_frf_equals_closed_form(p, tau):
    """G1, G2 = s G1, G3 derived by hand from the physical equations.

    Eliminating the wheel torque from Th s^2 theta = mgl theta - T_w,
    Tw (s omega_w + s^2 theta) = T_w, T_w = K_m u - C_w omega_w gives

        D(s)  = Th Tw s^3 + C_w Theta s^2 - mgl Tw s - mgl C_w
        G1(s) = -K_m Tw s / D(s)
        G2(s) = s G1(s)
        G3(s) = K_m (Theta s^2 - mgl) / D(s)

    (using Th + Tw = Theta and D + Tw^2 s^3 = (Tw s + C_w)(Theta s^2 - mgl)).
    """
    Th, Tw, Th_tot, mgl = p.Theta - p.Theta_w, p.Theta_w, p.Theta, _mgl(p)
    den = np.array([Th * Tw, p.C_w * Th_tot, -mgl * Tw, -mgl * p.C_w])
    num1 = np.array([-p.K_m * Tw, 0.0])
    num2 = np.array([-p.K_m * Tw, 0.0, 0.0])
    num3 = np.array([p.K_m * Th_tot, 0.0, -p.K_m * mgl])
    f = np.geomspace(1e-3, 25.0, 300)
    s = 2j * np.pi * f
    delay = np.exp(-s * tau)
    expected = np.array([np.polyval(n, s) / np.polyval(den, s) for n in (num1, num2, num3)])
    expected = expected * delay
    got = models.frf_continuous(p.replace(tau=tau), f)
    assert got.shape == (3, f.size)
    np.testing.assert_allclose(got, expected, rtol=1e-10)
    # G2 = s G1 exactly in the library too
    np.testing.assert_allclose(got[1], s * got[0], rtol=1e-12)
    # the unstable pole of D is near sqrt(mgl / Theta_hat)
    poles = np.roots(den)
    assert np.max(poles.real) == pytest.approx(math.sqrt(mgl / Th), rel=0.05)


# --------------------------------------------------------------------------- discretisation


@pytest.mark.parametrize("p", PARAM_SETS)
def test_zoh_matches_cont2discrete(p):
    dm = models.discretize(p, FS, tau=0.0)
    Ad, Bd = _zoh_cont2discrete(p, T)
    np.testing.assert_allclose(dm.A_d, Ad, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(dm.B_0, Bd, rtol=1e-12, atol=1e-16)
    assert dm.d == 0 and np.all(dm.B_1 == 0.0) and dm.T == T


@pytest.mark.parametrize("tau_over_T", [0.3, 1.0, 1.7, 3.25])
def test_delayed_discretisation_matches_quadrature(tau_over_T):
    p = _random_params(5)
    tau = tau_over_T * T
    dm = models.discretize(p, FS, tau=tau)
    A_d, B_0, B_1, d = _delayed_blocks_quad(p, tau)
    assert dm.d == d
    np.testing.assert_allclose(dm.A_d, A_d, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(dm.B_0, B_0, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(dm.B_1, B_1, rtol=1e-10, atol=1e-14)
    # the total input over one sample is the delay-free ZOH B_d
    np.testing.assert_allclose(dm.B_d, _zoh_cont2discrete(p, T)[1], rtol=1e-11)
    with pytest.raises(CubliError, match="delay"):
        models.discretize(p, FS, tau=-1e-3)
    with pytest.raises(CubliError, match="sample rate"):
        models.discretize(p, 0.0)


# --------------------------------------------------------------------------- sampled FRF


def _stabilising_gain(p: EdgeParams, tau: float) -> np.ndarray:
    """A discrete LQR on the delay-augmented state (x_k, u_{k-1}, ..., u_{k-d-1}).

    Any stabilising gain will do: the FRF is recovered as X/U, independent of it. It is
    built from quadrature blocks so that the loop is stable for the true delayed plant.
    """
    A_d, B_0, B_1, d = _delayed_blocks_quad(p, tau)
    n = 3 + d + 1
    Phi, Gam = np.zeros((n, n)), np.zeros(n)
    Phi[:3, :3] = A_d
    if d == 0:
        Gam[:3] = B_0
    else:
        Phi[:3, 3 + d - 1] = B_0
    Phi[:3, 3 + d] += B_1
    Gam[3] = 1.0
    for i in range(1, d + 1):
        Phi[3 + i, 3 + i - 1] = 1.0
    Q = np.diag([1 / 0.02**2, 1 / 0.5**2, 1 / 2.0**2] + [1e-6] * (d + 1))
    P = scipy.linalg.solve_discrete_are(Phi, Gam[:, None], Q, np.eye(1))
    K = (Gam @ P @ Phi) / (1.0 + Gam @ P @ Gam)
    assert np.max(np.abs(np.linalg.eigvals(Phi - np.outer(Gam, K)))) < 0.96
    return K


def _simulate_loop(p: EdgeParams, tau: float, N: int, lines: np.ndarray, periods_out: int = 2,
                   transient: int = 600):
    """Fine-step ODE simulation of the continuous linear edge under a discrete controller.

    u_k = r_k - K (x_k, u_{k-1}, ..., u_{k-d-1}); the command is held (ZOH) and reaches
    the plant tau seconds late, so within sample k the plant sees u_{k-d-1} during the
    first tau_f seconds, then u_{k-d}. Each constant-input piece is integrated by
    ``solve_ivp`` (DOP853, rtol 1e-12). Returns sampled x (n, 3), u (n,), r (n,).
    """
    d, tf = _delay_split(tau)
    K = _stabilising_gain(p, tau)
    ode = _linear_ode(p)
    rng = np.random.default_rng(0)
    phases = rng.uniform(0, 2 * np.pi, lines.size)
    n_total = transient + periods_out * N
    k = np.arange(n_total)
    r = 0.1 * np.cos(2 * np.pi * np.outer(k, lines) / N + phases).sum(axis=1)
    xs = np.zeros((n_total, 3))
    us = np.zeros(n_total)
    hist = np.zeros(d + 1)  # u_{k-1}, ..., u_{k-d-1}
    x = np.zeros(3)
    opts = dict(method="DOP853", rtol=1e-12, atol=1e-15)
    for i in range(n_total):
        xs[i] = x
        u = r[i] - K @ np.concatenate([x, hist])
        us[i] = u
        u_now = u if d == 0 else hist[d - 1]  # u_{k-d}
        u_old = hist[d]  # u_{k-d-1}
        t0 = 0.0
        if tf > 0.0:
            x = scipy.integrate.solve_ivp(ode, (0.0, tf), x, args=(u_old,), **opts).y[:, -1]
            t0 = tf
        x = scipy.integrate.solve_ivp(ode, (t0, T), x, args=(u_now,), **opts).y[:, -1]
        hist = np.concatenate([[u], hist[:-1]])
    return xs, us, r


@pytest.mark.parametrize("tau_over_T", [0.0, 0.3, 1.7])
def test_sampled_frf_equals_simulated_steady_state(tau_over_T):
    p = NOMINAL
    tau = tau_over_T * T
    N = 100  # 0.5 Hz line spacing at 50 Hz
    lines = np.array([1, 2, 3, 6, 10, 17, 31, 49])
    xs, us, r = _simulate_loop(p, tau, N, lines)

    def line_ratio(seg):
        X = np.fft.fft(xs[seg], axis=0)[lines].T
        U = np.fft.fft(us[seg])[lines]
        R = np.fft.fft(r[seg])[lines]
        return X / U, U / R, X / R

    last = slice(xs.shape[0] - N, xs.shape[0])
    prev = slice(xs.shape[0] - 2 * N, xs.shape[0] - N)
    G_sim, UR, XR = line_ratio(last)
    # the transient has died out: the last two periods give the same ratio
    np.testing.assert_allclose(line_ratio(prev)[0], G_sim, rtol=1e-9)
    f = lines * FS / N
    G = models.frf_sampled(p, f, FS, tau=tau)
    np.testing.assert_allclose(G_sim, G, rtol=1e-6)
    # same via params.tau
    np.testing.assert_allclose(models.frf_sampled(p.replace(tau=tau), f, FS), G, rtol=1e-14)
    # and the check has teeth: the continuous FRF is far off at the upper lines
    Gc = models.frf_continuous(p, f, tau=tau)
    assert np.max(np.abs(Gc[:, -3:] - G_sim[:, -3:]) / np.abs(G_sim[:, -3:])) > 0.05
    if tau == 0.0:
        # closed-loop responses of the library for the (delay-free) simulated gain
        # (the u_{k-1} state does not act on the plant without delay: its gain is 0)
        K = _stabilising_gain(p, 0.0)
        assert abs(K[3]) < 1e-10 * np.abs(K).max()
        S, YS = models.closed_loop_frf(p, K[:3], f, FS)
        np.testing.assert_allclose(S, UR, rtol=1e-6)
        np.testing.assert_allclose(YS, XR, rtol=1e-6)


def test_sampled_frf_tends_to_continuous_at_high_rate():
    f = np.array([0.1, 1.0, 5.0])
    fs = 2e5
    Gs = models.frf_sampled(NOMINAL, f, fs)
    # ZOH + sampling act like a half-sample delay at low f T
    Gc = models.frf_continuous(NOMINAL, f, tau=0.5 / fs)
    np.testing.assert_allclose(Gs, Gc, rtol=1e-6)


# --------------------------------------------------------------------------- sensitivities

ALL_SENS = tuple(models.FIT_PARAMETERS) + ("m_h", "m_w", "l_w", "g0")


@pytest.mark.parametrize("tau_over_T", [0.0, 0.3, 1.7])
@pytest.mark.parametrize("p", [NOMINAL, _random_params(4)], ids=["nominal", "random"])
def test_sensitivities_equal_central_differences(p, tau_over_T):
    tau = tau_over_T * T
    p = p.replace(tau=tau)
    f = np.linspace(0.1, 24.9, 60)
    G, dG = models.frf_sampled_sensitivity(p, f, FS, ALL_SENS)
    np.testing.assert_allclose(G, models.frf_sampled(p, f, FS), rtol=1e-14)
    assert dG.shape == (len(ALL_SENS), 3, f.size)
    for i, name in enumerate(ALL_SENS):
        v = getattr(p, name)
        if name == "tau":
            h = 1e-4 * T
            if tau == 0.0:  # one-sided: second-order forward difference (tau >= 0)
                g0, g1, g2 = (models.frf_sampled(p, f, FS, tau=t) for t in (0.0, h, 2 * h))
                fd = (-3 * g0 + 4 * g1 - g2) / (2 * h)
            else:
                fd = (models.frf_sampled(p, f, FS, tau=tau + h)
                      - models.frf_sampled(p, f, FS, tau=tau - h)) / (2 * h)
        else:
            h = 1e-5 * v
            fd = (models.frf_sampled(p.replace(**{name: v + h}), f, FS)
                  - models.frf_sampled(p.replace(**{name: v - h}), f, FS)) / (2 * h)
        for o in range(3):
            err = np.max(np.abs(dG[i, o] - fd[o]))
            assert err <= 1e-6 * np.max(np.abs(fd[o])), (name, o, err)
        assert np.max(np.abs(fd)) > 0  # each parameter does move the FRF


def test_tau_derivative_is_one_sided_at_whole_samples():
    """At tau = T the FRF has a kink; the library gives the right derivative."""
    f = np.linspace(0.5, 20.0, 20)
    p = NOMINAL.replace(tau=T)
    _, dG = models.frf_sampled_sensitivity(p, f, FS, ["tau"])
    h = 1e-5 * T
    right = (models.frf_sampled(p, f, FS, tau=T + h) - models.frf_sampled(p, f, FS, tau=T)) / h
    left = (models.frf_sampled(p, f, FS, tau=T) - models.frf_sampled(p, f, FS, tau=T - h)) / h
    np.testing.assert_allclose(dG[0], right, rtol=1e-4, atol=1e-4 * np.abs(right).max())
    assert np.max(np.abs(left - right)) > 1e-2 * np.abs(right).max()


def test_sensitivity_rejects_unknown_parameter():
    with pytest.raises(CubliError, match="i_max"):
        models.frf_sampled_sensitivity(NOMINAL, [1.0], FS, ["i_max"])


# --------------------------------------------------------------------------- identifiability

ETA = ("K_m", "C_w", "Theta", "Theta_w", "l_h")


def _scaled(p: EdgeParams, c: float) -> EdgeParams:
    """K_m, C_w, Theta, Theta_w and mgl multiplied by c (mgl through l_h)."""
    mgl = p.g0 * (p.m_h * p.l_h + p.m_w * p.l_w)
    l_h = (c * mgl / p.g0 - p.m_w * p.l_w) / p.m_h
    return p.replace(K_m=c * p.K_m, C_w=c * p.C_w, Theta=c * p.Theta, Theta_w=c * p.Theta_w,
                     l_h=l_h)


@pytest.mark.parametrize("c", [0.7, 1.37, 2.5])
@pytest.mark.parametrize("tau_over_T", [0.0, 0.6])
def test_common_scaling_leaves_sampled_frf_unchanged(c, tau_over_T):
    p = NOMINAL.replace(tau=tau_over_T * T)
    f = np.linspace(0.05, 25.0, 200)
    q = _scaled(p, c)
    assert q.mgl == pytest.approx(c * p.mgl, rel=1e-14)
    np.testing.assert_allclose(models.frf_sampled(q, f, FS), models.frf_sampled(p, f, FS),
                               rtol=1e-12)
    # but scaling only some of them does change it (the check can fail)
    r = p.replace(K_m=c * p.K_m, Theta=c * p.Theta, Theta_w=c * p.Theta_w)
    assert np.max(np.abs(models.frf_sampled(r, f, FS) / models.frf_sampled(p, f, FS) - 1)) > 1e-3


def test_full_eta_not_identifiable_and_message_names_scaling():
    res = models.identifiability(NOMINAL, ETA)
    assert not res.identifiable
    assert res.rank == len(ETA) - 1
    for word in ("K_m", "C_w", "Theta", "Theta_w", "mgl", "common factor", "fix"):
        assert word in res.message
    # the invariant direction is the common scaling: d ln eta_i = 1, d ln l_h = mgl/(g0 m_h l_h)
    p = NOMINAL
    v = np.array([1.0, 1.0, 1.0, 1.0, p.mgl / (p.g0 * p.m_h * p.l_h)])
    v /= np.linalg.norm(v)
    assert res.null_directions.shape == (1, 5)
    assert abs(res.null_directions[0] @ v) == pytest.approx(1.0, abs=1e-8)
    # with the delay free as well, still singular and still explained
    res_tau = models.identifiability(NOMINAL, ETA + ("tau",))
    assert not res_tau.identifiable and "common factor" in res_tau.message


@pytest.mark.parametrize("fixed", ETA)
def test_eta_without_one_scale_parameter_identifiable(fixed):
    names = tuple(n for n in ETA if n != fixed)
    res = models.identifiability(NOMINAL, names)
    assert res.identifiable, res.message
    assert res.message.startswith("identifiable")
    assert res.singular_values[-1] > 1e-4 * res.singular_values[0]


def test_eta_without_km_plus_delay_identifiable():
    res = models.identifiability(NOMINAL, ("C_w", "Theta", "Theta_w", "l_h", "tau"))
    assert res.identifiable, res.message


def test_identifiability_rejects_bad_names():
    with pytest.raises(CubliError, match="unknown"):
        models.identifiability(NOMINAL, ("K_m", "bogus"))
    with pytest.raises(CubliError, match="no free"):
        models.identifiability(NOMINAL, ())


# --------------------------------------------------------------------------- LQR


def _loop_gain(K, A_d, B_0, B_1, d, theta):
    """L(e^{j theta}) = K (zI - A_d)^-1 (B_0 + B_1/z) z^-d, by a linear solve per frequency."""
    z = np.exp(1j * np.asarray(theta, dtype=float))
    M = z[:, None, None] * np.eye(3) - A_d
    rhs = (B_0[None, :] + B_1[None, :] / z[:, None]) * (z ** (-d))[:, None]
    return np.linalg.solve(M, rhs[..., None])[..., 0] @ K


def _nyquist_gain_margins(K, blocks):
    """Gain factors k at which 1 + k L(z) has a root on the unit circle (Im L = 0, Re L < 0)."""
    theta = np.linspace(0.0, np.pi, 4001)
    L = _loop_gain(K, *blocks, theta)
    cand = [th for th, l in ((0.0, L[0]), (np.pi, L[-1])) if l.real < 0]
    for j in np.flatnonzero(np.sign(L.imag[:-1]) * np.sign(L.imag[1:]) < 0):
        root = scipy.optimize.brentq(
            lambda t: _loop_gain(K, *blocks, np.array([t]))[0].imag, theta[j], theta[j + 1],
            xtol=1e-14)
        cand.append(root)
    ks = []
    for th in cand:
        l = _loop_gain(K, *blocks, np.array([th]))[0]
        if l.real < 0:
            ks.append(-1.0 / l.real)
    ks = np.array(ks)
    return float(ks[ks < 1].max(initial=0.0)), float(ks[ks > 1].min(initial=np.inf))


def _phase_margin(K, blocks):
    theta = np.linspace(1e-6, np.pi, 4001)
    mag = np.abs(_loop_gain(K, *blocks, theta)) - 1.0
    pms = []
    for j in np.flatnonzero(np.sign(mag[:-1]) * np.sign(mag[1:]) < 0):
        root = scipy.optimize.brentq(
            lambda t: abs(_loop_gain(K, *blocks, np.array([t]))[0]) - 1.0, theta[j],
            theta[j + 1], xtol=1e-14)
        l = _loop_gain(K, *blocks, np.array([root]))[0]
        pms.append(180.0 - abs(math.degrees(np.angle(l))))
    return min(pms)


def _simulate_decay(Phi, Gam, K, k, steps=4000):
    """Growth factor per step of the loop x+ = (Phi - k Gam K) x, from a plain simulation."""
    x = np.ones(Phi.shape[0])
    norms = []
    for _ in range(steps):
        x = Phi @ x - k * Gam * (K @ x)
        n = np.linalg.norm(x)
        norms.append(n)
        x = x / n
    return float(np.exp(np.mean(np.log(norms[steps // 2:]))))


def test_nominal_lqr_stable_with_margins():
    design = models.lqr_edge(NOMINAL, FS)
    K = design.K
    assert K.shape == (3,)
    Ad, Bd = _zoh_cont2discrete(NOMINAL, T)
    rho = np.max(np.abs(np.linalg.eigvals(Ad - np.outer(Bd, K))))
    # found: 0.99831 (the slow wheel-speed mode, about 12 s; tilt poles at 0.768)
    assert rho < 0.999
    np.testing.assert_allclose(np.sort(np.abs(design.closed_loop_poles)),
                               np.sort(np.abs(np.linalg.eigvals(Ad - np.outer(Bd, K)))),
                               rtol=1e-10)
    # the LQR optimality condition K = (R + B'PB)^-1 B'PA with the Riccati solution
    P = scipy.linalg.solve_discrete_are(Ad, Bd[:, None], design.Q, np.array([[design.R]]))
    np.testing.assert_allclose(K, (Bd @ P @ Ad) / (design.R + Bd @ P @ Bd), rtol=1e-9)

    blocks = (Ad, Bd, np.zeros(3), 0)
    lo, hi = _nyquist_gain_margins(K, blocks)
    # found: lower 0.3253, upper 4.358; phase margin 50.8 deg
    assert design.gain_margin[0] == pytest.approx(lo, rel=1e-6)
    assert design.gain_margin[1] == pytest.approx(hi, rel=1e-6)
    assert lo < 0.5 and hi > 2.0  # at least 6 dB both ways
    pm = _phase_margin(K, blocks)
    assert design.phase_margin_deg == pytest.approx(pm, abs=0.05)
    assert 35.0 < pm < 90.0
    # plain simulation of the loop with gain factors just inside / outside the margins
    for k, stable in ((lo * 1.03, True), (lo * 0.97, False), (hi * 0.97, True),
                      (hi * 1.03, False), (1.0, True)):
        g = _simulate_decay(Ad, Bd, K, k)
        assert (g < 1.0) == stable, (k, g)


@pytest.mark.parametrize("tau_over_T", [0.5, 1.0, 1.7])
def test_loop_margins_account_for_input_delay(tau_over_T):
    tau = tau_over_T * T
    K = models.lqr_edge(NOMINAL, FS).K
    p = NOMINAL.replace(tau=tau)
    (lo_lib, hi_lib), pm_lib = models.loop_margins(p, K, FS)
    blocks = _delayed_blocks_quad(NOMINAL, tau)
    lo, hi = _nyquist_gain_margins(K, blocks)
    assert lo_lib == pytest.approx(lo, rel=1e-6)
    assert hi_lib == pytest.approx(hi, rel=1e-6)
    assert pm_lib == pytest.approx(_phase_margin(K, blocks), abs=0.1)
    # delay eats margin: the upper gain margin shrinks
    assert hi < models.lqr_edge(NOMINAL, FS).gain_margin[1]
