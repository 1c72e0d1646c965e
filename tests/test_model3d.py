"""Independent checks of the 3D corner model (paper sections III-A, III-B, VI)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from cubli_sysid import corner as m3
from cubli_sysid import edge as models
from cubli_sysid.errors import CubliError
from cubli_sysid.io.files import data_path
from cubli_sysid.io.params import load_nominal3d, nominal3d_path, read_params3d


def generic_params(seed: int = 0, damping: bool = True) -> m3.CornerParams:
    """A deliberately asymmetric Cubli: cross-coupled housing inertia, off-centre masses."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3)) * 0.6e-3
    Th = np.diag([3.2e-3, 3.7e-3, 4.1e-3]) + 0.5 * (A + A.T) * 0.5
    return m3.CornerParams(
        Theta_h=Th,
        m_h=0.7 + 0.1 * rng.random(),
        r_h=np.array([0.07, 0.08, 0.074]) + rng.normal(size=3) * 0.003,
        m_w=np.array([0.19, 0.21, 0.2]),
        r_w=np.full((3, 3), 0.075) + 0.05 * np.eye(3) + rng.normal(size=(3, 3)) * 0.003,
        Theta_w=np.array([0.55e-3, 0.6e-3, 0.58e-3]),
        Theta_w_t=np.array([0.3e-3, 0.28e-3, 0.31e-3]),
        K_m=np.array([25.1e-3, 24.0e-3, 26.0e-3]),
        C_w=np.array([0.05e-3, 0.07e-3, 0.04e-3]) if damping else np.zeros(3),
    )


def rot(axis: int, angle: float) -> np.ndarray:
    """expm of the skew matrix of angle * e_axis (paper eq. 1 notation), via scipy."""
    return scipy.linalg.expm(m3.skew(np.eye(3)[axis] * angle))


# --------------------------------------------------------------------------- rotations


def test_euler_rotation_is_paper_eq1_and_round_trips():
    rng = np.random.default_rng(1)
    phi = rng.uniform([-3, -1.5, -3], [3, 1.5, 3], size=(20, 3))
    R = m3.euler_to_rotation(phi)
    for k in range(20):
        ref = rot(2, phi[k, 0]) @ rot(1, phi[k, 1]) @ rot(0, phi[k, 2])
        np.testing.assert_allclose(R[k], ref, atol=1e-13)
    np.testing.assert_allclose(m3.rotation_to_euler(R), phi, atol=1e-12)
    q = m3.euler_to_quat(phi)
    np.testing.assert_allclose(m3.quat_to_rotation(q), R, atol=1e-13)
    q2 = m3.rotation_to_quat(R)
    np.testing.assert_allclose(np.abs(np.sum(q * q2, -1)), 1.0, atol=1e-12)
    # half-turns exercise every branch of the matrix-to-quaternion conversion
    Rh = np.array([rot(a, np.pi - 0.01) for a in range(3)] + [rot(1, 0.2) @ rot(0, 3.1)])
    np.testing.assert_allclose(m3.quat_to_rotation(m3.rotation_to_quat(Rh)), Rh, atol=1e-13)
    # gravity in the body frame (eq. 15) is R' (0, 0, -g0)
    np.testing.assert_allclose(m3.gravity_body(phi, 9.81), -9.81 * R[:, 2, :], atol=1e-13)


def test_kinematics_eq17_and_its_inverse_eq19():
    """E(phi) dphi/dt = omega_h with dphi/dt from R(t) = R0 expm([omega x] t) numerically."""
    rng = np.random.default_rng(2)
    for _ in range(5):
        phi = rng.uniform([-2, -1.0, -2], [2, 1.0, 2])
        w = rng.normal(size=3)
        R0 = m3.euler_to_rotation(phi)
        h = 1e-6
        dphi = (m3.rotation_to_euler(R0 @ scipy.linalg.expm(m3.skew(w) * h))
                - m3.rotation_to_euler(R0 @ scipy.linalg.expm(-m3.skew(w) * h))) / (2 * h)
        np.testing.assert_allclose(m3.kinematics_matrix(phi) @ dphi, w, atol=1e-8)
        np.testing.assert_allclose(m3.kinematics_inverse(phi) @ w, dphi, atol=1e-8)


# --------------------------------------------------------------------------- parameters


def test_total_inertia_by_plain_parallel_axis_sum():
    p = generic_params(3)
    T = np.array(p.Theta_h, dtype=float)
    T += p.m_h * (np.dot(p.r_h, p.r_h) * np.eye(3) - np.outer(p.r_h, p.r_h))
    for i in range(3):
        Tw = np.diag([p.Theta_w_t[i]] * 3)
        Tw[i, i] = p.Theta_w[i]
        r = p.r_w[i]
        T += Tw + p.m_w[i] * (np.dot(r, r) * np.eye(3) - np.outer(r, r))
    np.testing.assert_allclose(p.Theta, T, rtol=1e-14)
    # eq. (16): Theta = Theta_h - m_h r~^2 + sum(Theta_wi - m_w r~_wi^2)
    S = m3.skew(p.r_h)
    np.testing.assert_allclose(
        p.Theta_h - p.m_h * S @ S + sum(
            p.Theta_w_tensors[i] - p.m_w[i] * m3.skew(p.r_w[i]) @ m3.skew(p.r_w[i])
            for i in range(3)),
        p.Theta, rtol=1e-13)


def test_nominal_file_matches_defaults_and_bad_values_are_refused(tmp_path):
    p = load_nominal3d()
    assert nominal3d_path() == data_path("params", "cubli-3d-nominal.toml")
    np.testing.assert_allclose(p.Theta, m3.NOMINAL3D.Theta)
    np.testing.assert_allclose(p.c, m3.NOMINAL3D.c)
    bad = tmp_path / "bad.toml"
    bad.write_text('[parameters]\nTheta_h = [[1e-3, 1e-4, 0], [0, 1e-3, 0], [0, 0, 1e-3]]\n')
    with pytest.raises(CubliError, match="symmetric"):
        read_params3d(bad)
    bad.write_text("[parameters]\nm_w = [0.2, -0.1, 0.2]\n")
    with pytest.raises(CubliError, match="m_w"):
        read_params3d(bad)
    bad.write_text("[parameters]\nr_h = [0.1, 0.1]\n")
    with pytest.raises(CubliError, match="shape"):
        read_params3d(bad)
    bad.write_text("[parameters]\nfoo = 1\n")
    with pytest.raises(CubliError, match="unknown"):
        read_params3d(bad)
    with pytest.raises(CubliError, match="not found"):
        read_params3d(tmp_path / "missing.toml")
    # the total inertia about O may be given instead of the housing's own
    q = generic_params(2)
    good = tmp_path / "total.toml"
    good.write_text("[parameters]\nTheta = " + str(q.Theta.tolist()) + "\nm_h = " + repr(q.m_h)
                    + "\nr_h = " + str(q.r_h.tolist()) + "\nr_w = " + str(q.r_w.tolist())
                    + "\nm_w = " + str(q.m_w.tolist()) + "\nTheta_w = " + str(q.Theta_w.tolist())
                    + "\nTheta_w_t = " + str(q.Theta_w_t.tolist()) + "\n")
    back = read_params3d(good)
    np.testing.assert_allclose(back.Theta, q.Theta, rtol=1e-13)
    np.testing.assert_allclose(back.Theta_h, q.Theta_h, rtol=1e-10, atol=1e-16)


# --------------------------------------------------------------------------- dynamics


def test_newton_euler_balance_of_the_rhs():
    """Angular momentum, power and wheel-axis balances hold for the rhs at random states.

    d/dt L_I = (R c) x I g, dE/dt = sum (K u - C omega_w) omega_w, and
    Theta_w (d omega_w + d omega_h)_i = K u_i - C omega_wi: six equations that fix the
    six accelerations, evaluated with derivatives along the flow (not with the model's
    elimination of the wheel equations).
    """
    p = generic_params(4)
    rng = np.random.default_rng(5)
    x = np.concatenate([m3.euler_to_quat(rng.uniform(-1, 1, (8, 3))),
                        rng.normal(size=(8, 3)) * 2, rng.normal(size=(8, 3)) * 50], -1)
    u = rng.normal(size=(8, 3))
    f = m3.rhs3d(x, u, p)
    h = 1e-6
    dL = (m3.angular_momentum(x + h * f, p) - m3.angular_momentum(x - h * f, p)) / (2 * h)
    R = m3.quat_to_rotation(x[:, :4])
    torque = np.cross(np.einsum("nij,j->ni", R, p.c), [0.0, 0.0, -p.g0])
    np.testing.assert_allclose(dL, torque, rtol=1e-6, atol=1e-8)
    dE = (m3.energy(x + h * f, p) - m3.energy(x - h * f, p)) / (2 * h)
    ww = x[:, 7:]
    power = np.sum((p.K_m * u - p.C_w * ww) * ww, -1)
    np.testing.assert_allclose(dE, power, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(p.Theta_w * (f[:, 7:] + f[:, 4:7]), p.K_m * u - p.C_w * ww,
                               rtol=1e-12, atol=1e-15)
    # the plain-float fast path integrates exactly the same equations
    for k in range(3):
        np.testing.assert_allclose(m3.rk4_step_fast(x[k], u[k], p, 0.02, 3),
                                   m3.rk4_step(x[k], u[k], p, 0.02, 3), atol=1e-13)


def test_conservation_without_damping_or_input():
    """Zero damping, zero input: L about I e3 and the energy are constants of the motion."""
    p = generic_params(6, damping=False)
    x0 = m3.state_from_euler([0.3, -0.5, 0.9], omega_h=[1.5, -2.0, 0.7],
                             omega_w=[80.0, -40.0, 25.0])
    sol = scipy.integrate.solve_ivp(lambda t, x: m3.rhs3d(x, np.zeros(3), p), (0, 1.0), x0,
                                    method="DOP853", rtol=1e-12, atol=1e-12,
                                    t_eval=np.linspace(0, 1, 11))
    X = sol.y.T
    Lz = m3.angular_momentum(X, p)[:, 2]
    E = m3.energy(X, p)
    scaleE = 0.5 * x0[4:7] @ p.Theta @ x0[4:7] + 0.5 * np.sum(p.Theta_w * x0[7:] ** 2)
    Lnorm = np.linalg.norm(m3.angular_momentum(x0, p))
    assert np.abs(Lz - Lz[0]).max() < 1e-9 * Lnorm
    assert np.abs(E - E[0]).max() < 1e-9 * scaleE
    # the motion is not trivial: gravity does work, L_x, L_y change
    L = m3.angular_momentum(X, p)
    assert np.ptp(L[:, 0]) > 1e-2 * Lnorm and np.ptp(X[:, 4]) > 0.1
    # fixed-step RK4 (the simulator's integrator): errors shrink as h^4
    errs = []
    for n in (200, 400):
        x, e_max, l_max = x0.copy(), 0.0, 0.0
        for _ in range(n):
            x = m3.rk4_step(x, np.zeros(3), p, 1.0 / n)
            e_max = max(e_max, abs(m3.energy(x, p) - E[0]) / scaleE)
            l_max = max(l_max, abs(m3.angular_momentum(x, p)[2] - Lz[0]) / Lnorm)
        errs.append((e_max, l_max))
    errs = np.array(errs)
    assert np.all(errs[0] < 1e-6)
    ratio = errs[0] / errs[1]
    assert np.all((10 < ratio) & (ratio < 25)), ratio  # fourth order: 2^4 = 16


# --------------------------------------------------------------------------- equilibria


def test_equilibria_eq18():
    p = generic_params(7)
    phi0 = m3.corner_equilibrium(p)
    g = m3.gravity_body(phi0, p.g0)
    np.testing.assert_allclose(p.M @ g, 0.0, atol=1e-14)
    assert g @ p.c < 0  # centre of mass above the pivot (upright)
    for k in range(3):
        phik = m3.edge_equilibrium(p, k)
        gk = m3.gravity_body(phik, p.g0)
        assert abs(gk[k]) < 1e-12  # edge horizontal
        assert abs((p.M @ gk)[k]) < 1e-14  # no gravity torque about the edge
        assert gk @ p.c < 0
    with pytest.raises(CubliError, match="edge"):
        m3.edge_equilibrium(p, 3)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_edge_model_recovered_from_3d_model(k):
    """Motion about edge k only, wheel k only: the 3D model is the edge model of models.py."""
    p = generic_params(8)
    e = np.eye(3)[k]
    phik = m3.edge_equilibrium(p, k)
    R0 = m3.euler_to_rotation(phik)
    # plain recomputation of the edge constants from masses and positions
    c = p.m_h * p.r_h + sum(p.m_w[i] * p.r_w[i] for i in range(3))
    mgl = p.g0 * np.linalg.norm(c - (c @ e) * e)
    Th_kk = p.Theta_h[k, k] + p.m_h * (p.r_h @ p.r_h - p.r_h[k] ** 2)
    for i in range(3):
        Th_kk += (p.Theta_w[i] if i == k else p.Theta_w_t[i])
        Th_kk += p.m_w[i] * (p.r_w[i] @ p.r_w[i] - p.r_w[i, k] ** 2)
    ep = m3.edge_params(p, k)
    assert ep.mgl == pytest.approx(mgl, rel=1e-12)
    assert ep.Theta == pytest.approx(Th_kk, rel=1e-12)
    assert ep.Theta_w == p.Theta_w[k] and ep.K_m == p.K_m[k] and ep.C_w == p.C_w[k]

    def restricted(xe, uk):
        """Eq. (16) with omega_h = theta' e_k, omega_w = omega_wk e_k, projected on e_k."""
        th, dth, wk = xe
        R = R0 @ rot(k, th)
        g_b = R.T @ np.array([0.0, 0.0, -p.g0])
        f = m3.housing_torque(g_b, dth * e, wk * e, uk * e, p)
        ddth = f[k] / p.Theta_hat[k, k]
        dwk = (p.K_m[k] * uk - p.C_w[k] * wk) / p.Theta_w[k] - ddth
        return np.array([dth, ddth, dwk])

    rng = np.random.default_rng(k)
    for _ in range(5):
        xe = rng.normal(size=3) * [0.3, 1.0, 50.0]
        uk = rng.normal()
        np.testing.assert_allclose(restricted(xe, uk), models.rhs(xe, uk, ep), rtol=1e-10,
                                   atol=1e-10)
    A, B = models.linearize(ep)
    h = 1e-6
    J = np.column_stack([(restricted(h * d, 0.0) - restricted(-h * d, 0.0)) / (2 * h)
                         for d in np.eye(3)])
    Jb = (restricted(np.zeros(3), h) - restricted(np.zeros(3), -h)) / (2 * h)
    np.testing.assert_allclose(J, A, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(Jb, B, rtol=1e-7)


# --------------------------------------------------------------------------- linearisation


def _accel(z: np.ndarray, u: np.ndarray, p: m3.CornerParams) -> np.ndarray:
    """(d omega_h, d omega_w) of the nonlinear quaternion model at Euler-state z (9,)."""
    f = m3.rhs3d(m3.state_from_euler(z[:3], z[3:6], z[6:9]), u, p)
    return f[4:]


def test_closed_form_linearisation_matches_numerical_jacobian():
    p = generic_params(9)
    lin = m3.linearize3d(p)
    z0 = np.concatenate([lin.phi0, np.zeros(6)])
    np.testing.assert_allclose(_accel(z0, np.zeros(3), p), 0.0, atol=1e-12)
    h = 1e-6
    J = np.column_stack([(_accel(z0 + h * d, np.zeros(3), p)
                          - _accel(z0 - h * d, np.zeros(3), p)) / (2 * h) for d in np.eye(9)])
    Jb = np.column_stack([(_accel(z0, h * d, p) - _accel(z0, -h * d, p)) / (2 * h)
                          for d in np.eye(3)])
    np.testing.assert_allclose(J, lin.A[3:], rtol=1e-6, atol=1e-7 * np.abs(lin.A).max())
    np.testing.assert_allclose(Jb, lin.B[3:], rtol=1e-6, atol=1e-7 * np.abs(lin.B).max())
    # kinematic rows: at omega_h = 0, dphi/dt = 0 for every phi, and d(dphi/dt)/d omega_h
    # follows from the rotation flow R(t) = R0 expm([omega_h x] t)
    R0 = m3.euler_to_rotation(lin.phi0)
    Jk = np.column_stack([
        (m3.rotation_to_euler(R0 @ rot(j, h)) - m3.rotation_to_euler(R0 @ rot(j, -h))) / (2 * h)
        for j in range(3)])
    np.testing.assert_allclose(lin.A[:3, 3:6], Jk, atol=1e-8)
    assert np.all(lin.A[:3, :3] == 0) and np.all(lin.A[:3, 6:] == 0) and np.all(lin.B[:3] == 0)
    # yaw decoupling (section VI): A(:, 1) = 0
    assert np.all(lin.A[:, 0] == 0)


def test_pbh_rank_drops_only_at_zero_in_the_momentum_direction():
    p = generic_params(10)
    lin = m3.linearize3d(p)
    Ah, Bh = lin.A_hat, lin.B_hat
    assert m3.pbh_rank(Ah, Bh, 0.0) == 7
    eig = np.linalg.eigvals(Ah)
    rng = np.random.default_rng(0)
    for s in list(eig[np.abs(eig) > 1e-6]) + list(rng.normal(size=4) + 1j * rng.normal(size=4)):
        assert m3.pbh_rank(Ah, Bh, s) == 8
    # left null vector of [A_hat, B_hat]: the gradient of L_z (angular momentum about I e3),
    # computed here numerically from the nonlinear model's angular momentum
    z0 = np.concatenate([lin.phi0, np.zeros(6)])

    def Lz(zhat):
        z = z0 + np.concatenate([[0.0], zhat])
        return m3.angular_momentum(m3.state_from_euler(z[:3], z[3:6], z[6:9]), p)[2]

    h = 1e-6
    grad = np.array([(Lz(h * d) - Lz(-h * d)) / (2 * h) for d in np.eye(8)])
    _, _, Vh = np.linalg.svd(np.concatenate([Ah, Bh], 1).T)
    null = Vh[-1]
    assert abs(null @ grad) / np.linalg.norm(grad) > 1 - 1e-9
    unc = m3.uncontrollable_direction(p)
    assert abs(unc.left @ grad) / np.linalg.norm(grad) > 1 - 1e-9
    # eq. (38): F B_I e3 = e1, and (0, B_I e3, 0) is an eigenvector of A_hat for 0
    b = m3.euler_to_rotation(lin.phi0).T @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(lin.F @ b, [1.0, 0.0, 0.0], atol=1e-14)
    np.testing.assert_allclose(Ah @ unc.right, 0.0, atol=1e-12)
    np.testing.assert_allclose(unc.right[2:5], b, atol=1e-14)


def test_canonical_transformation_separates_the_uncontrollable_mode():
    p = generic_params(11)
    lin = m3.linearize3d(p)
    T = m3.controllable_basis(p)
    np.testing.assert_allclose(T.T @ T, np.eye(8), atol=1e-13)
    At, Bt = T.T @ lin.A_hat @ T, T.T @ lin.B_hat
    scale = np.abs(lin.A_hat).max()
    np.testing.assert_allclose(At[7], 0.0, atol=1e-12 * scale)  # d z_u = 0
    np.testing.assert_allclose(Bt[7], 0.0, atol=1e-12 * np.abs(Bt).max())
    Ac, Bc = At[:7, :7], Bt[:7]
    ctrb = np.concatenate([np.linalg.matrix_power(Ac, i) @ Bc for i in range(7)], 1)
    sv = np.linalg.svd(ctrb / np.abs(ctrb).max(axis=0), compute_uv=False)
    assert sv[-1] > 1e-10 * sv[0]  # the reduced pair is controllable


@pytest.mark.parametrize("integrator", [False, True])
def test_corner_lqr_closed_loop(integrator):
    p = generic_params(12)
    fs = 50.0
    ctrl = m3.lqr_corner(p, fs, integrator=integrator)
    assert np.abs(ctrl.closed_loop_poles).max() < 1.0
    lin = m3.linearize3d(p)
    Ad = scipy.linalg.expm(lin.A_hat / fs)
    M = np.zeros((11, 11))
    M[:8, :8], M[:8, 8:] = lin.A_hat, lin.B_hat
    Bd = scipy.linalg.expm(M / fs)[:8, 8:]
    if not integrator:
        ev = np.linalg.eigvals(Ad - Bd @ ctrl.K)
        # one eigenvalue stays at 1 (conserved momentum), the rest are the design's poles
        assert np.sum(np.abs(ev - 1.0) < 1e-9) == 1
        rest = np.sort_complex(ev[np.abs(ev - 1.0) >= 1e-9])
        np.testing.assert_allclose(rest, np.sort_complex(ctrl.closed_loop_poles), atol=1e-8)
    else:
        S = np.zeros((3, 8))
        S[:, 5:] = np.eye(3)
        Aa = np.block([[Ad - Bd @ ctrl.K, -Bd @ ctrl.K_i], [S / fs, np.eye(3)]])
        ev = np.linalg.eigvals(Aa)
        assert np.sum(np.abs(ev) >= 1.0 - 1e-12) == 1  # only the momentum mode
        assert np.abs(ev).max() < 1.0 + 1e-9
