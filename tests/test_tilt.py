"""Independent checks of the accelerometer tilt estimator (paper section V)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from cubli_sysid import corner as m3
from cubli_sysid.corner import tilt
from cubli_sysid.errors import CubliError
from cubli_sysid.io.params import load_nominal_layout, read_imu_layout

G0 = 9.81
G_I = np.array([0.0, 0.0, -G0])


def random_layout(seed: int) -> tilt.ImuLayout:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, 0.15, size=(6, 3))
    rots = m3.euler_to_rotation(rng.uniform(-3, 3, size=(6, 3)))
    return tilt.ImuLayout(pos, rots)


def trajectory(t: float) -> np.ndarray:
    """An arbitrary smooth attitude I_B R(t) (tumbling, accelerating)."""
    a = np.array([0.7 * t + 0.4 * t**2, -0.3 + 1.1 * np.sin(2.3 * t), 0.5 * np.cos(1.7 * t) + t])
    return scipy.linalg.expm(m3.skew([0.2, -0.1, 0.3])) @ m3.euler_to_rotation(a)


def accelerometers_by_finite_differences(t: float, layout: tilt.ImuLayout) -> np.ndarray:
    """Specific force in each sensor frame from the inertial positions R(t) p_i, 5-point stencil."""
    h = 1e-3
    P = layout.positions.T  # (3, n)
    pos = [trajectory(t + k * h) @ P for k in (-2, -1, 0, 1, 2)]
    acc_i = (-pos[0] + 16 * pos[1] - 30 * pos[2] + 16 * pos[3] - pos[4]) / (12 * h**2)
    R = trajectory(t)
    f_b = R.T @ (acc_i - G_I[:, None])  # (3, n) in {B}
    return np.einsum("nji,jn->ni", layout.rotations, f_b)


@pytest.mark.parametrize("seed", [None, 3])
def test_exact_gravity_for_a_tumbling_accelerating_body(seed):
    layout = tilt.ImuLayout() if seed is None else random_layout(seed)
    est = tilt.TiltEstimator.from_layout(layout)
    for t in np.linspace(0.0, 2.0, 7):
        acc = accelerometers_by_finite_differences(t, layout)
        g_true = trajectory(t).T @ G_I
        # finite differences of positions ~0.1 m at h = 1e-3: error ~1e-8 m/s^2
        np.testing.assert_allclose(est.gravity(acc), g_true, atol=1e-6)
    # and with the closed-form sensor model (eq. 31), to round-off, vectorised
    rng = np.random.default_rng(1)
    R = m3.euler_to_rotation(rng.uniform(-3, 3, (50, 3)))
    w, dw = rng.normal(size=(50, 3)) * 8, rng.normal(size=(50, 3)) * 100
    acc = tilt.simulate_accelerometers(R, w, dw, layout, G0)
    np.testing.assert_allclose(est.gravity(acc), -G0 * R[:, 2, :], atol=1e-11)
    np.testing.assert_allclose(est.angular_terms(acc), m3.skew(dw) + m3.skew(w) @ m3.skew(w),
                               atol=1e-9)
    np.testing.assert_allclose(est.average_gyros(tilt.simulate_gyros(w, layout)), w, atol=1e-13)


def test_estimate_is_the_least_squares_solution():
    layout = random_layout(4)
    est = tilt.TiltEstimator.from_layout(layout)
    rng = np.random.default_rng(2)
    acc = rng.normal(size=(6, 3))
    M = est.to_body(acc).T  # (3, 6)
    Pm = np.vstack([np.ones(6), layout.positions.T])
    Q, *_ = np.linalg.lstsq(Pm.T, M.T, rcond=None)  # min ||Q P - M||
    np.testing.assert_allclose(est.estimate_q(acc), Q.T, atol=1e-12)


def test_noise_gain_closed_form_and_monte_carlo():
    """Face-centre IMUs of a cube of side a with the pivot at a corner:
    [(P P')^-1]_00 = 1/6 + |c|^2 / (2 h^2) = 1/6 + 3/2 = 5/3 (h = a/2, c = h (1, 1, 1))."""
    est = tilt.TiltEstimator.from_layout(tilt.ImuLayout())
    assert est.noise_gain**2 == pytest.approx(5 / 3, rel=1e-12)
    nom = tilt.TiltEstimator.from_layout(load_nominal_layout())
    assert nom.noise_gain**2 == pytest.approx(5 / 3, rel=1e-12)
    # Monte Carlo of eq. (35) with i.i.d. noise sigma on every accelerometer axis
    rng = np.random.default_rng(7)
    sigma, n = 0.05, 40000
    R = m3.euler_to_rotation([0.3, -0.6, 0.8])
    clean = tilt.simulate_accelerometers(R, np.array([0.5, -1, 2.0]), np.array([3.0, 1, -2]),
                                         est.layout, G0)
    noisy = clean + sigma * rng.standard_normal((n, 6, 3))
    err = est.gravity(noisy) - (-G0 * R[2, :])
    cov = err.T @ err / n
    # relative standard error of a variance from n samples: sqrt(2 / n) = 0.7 %
    np.testing.assert_allclose(np.diag(cov), sigma**2 * 5 / 3, rtol=0.03)
    assert np.abs(cov - np.diag(np.diag(cov))).max() < 0.03 * sigma**2 * 5 / 3


def test_rotate_gravity_is_the_exponential():
    rng = np.random.default_rng(3)
    g = rng.normal(size=(5, 3))
    w = rng.normal(size=(5, 3)) * 4
    T = 0.02
    ref = np.array([scipy.linalg.expm(-m3.skew(w[k]) * T) @ g[k] for k in range(5)])
    np.testing.assert_allclose(tilt.rotate_gravity(g, w, T), ref, atol=1e-13)
    np.testing.assert_allclose(tilt.rotate_gravity(g, np.zeros(3), T), g, atol=0)


def test_complementary_filter_exact_tracking_noise_reduction_and_bias():
    T, tau = 0.02, 0.5
    # 1) noise-free inputs while turning at constant rate: the filter is exact
    w = np.array([0.4, -1.2, 0.9])
    g0 = -G0 * m3.euler_to_rotation([0.0, -0.6, 0.7])[2, :]
    n = 200
    g_true = np.array([scipy.linalg.expm(-m3.skew(w) * T * k) @ g0 for k in range(n)])
    out = tilt.filter_sequence(g_true, np.tile(w, (n, 1)), T, tau, G0)
    np.testing.assert_allclose(out, g_true, atol=1e-10)
    # 2) at rest with white accelerometer noise: tilt variance reduced by kappa / (2 - kappa)
    rng = np.random.default_rng(4)
    n, runs = 400, 300  # 300 independent filters side by side
    s = 0.02
    g_meas = np.array([0.0, 0.0, -G0]) + s * rng.standard_normal((n, runs, 3))
    out = tilt.filter_sequence(g_meas, np.zeros((n, runs, 3)), T, tau, G0)
    kappa = T / (tau + T)
    raw = tilt.tilt_from_gravity(g_meas)[..., 0]
    # steady state, samples 60 apart (correlation time 1/kappa = 26 samples): ~1500 nearly
    # independent values, relative standard error of the variance ~4 %
    filt = tilt.tilt_from_gravity(out[100::60])[..., 0]
    assert np.var(filt) / np.var(raw) == pytest.approx(kappa / (2 - kappa), rel=0.12)
    # 3) constant gyro bias b: steady tilt error tau_c * b
    b = 0.01
    out = tilt.filter_sequence(np.tile([0.0, 0.0, -G0], (1000, 1)),
                               np.tile([b, 0.0, 0.0], (1000, 1)), T, tau, G0)
    err = np.arctan2(out[-1, 1], -out[-1, 2])
    assert abs(err) == pytest.approx(tau * b, rel=0.01)


def test_layout_validation_and_file(tmp_path):
    with pytest.raises(CubliError, match="coplanar"):
        tilt.ImuLayout(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 0, 0],
                                 [0, 2, 0]], dtype=float), np.tile(np.eye(3), (6, 1, 1)))
    with pytest.raises(CubliError, match="rotation"):
        tilt.ImuLayout(tilt.ImuLayout().positions, np.tile(2 * np.eye(3), (6, 1, 1)))
    lay = load_nominal_layout()
    np.testing.assert_allclose(lay.positions, tilt.ImuLayout().positions)
    np.testing.assert_allclose(lay.rotations, tilt.ImuLayout().rotations, atol=1e-15)
    f = tmp_path / "p.toml"
    f.write_text("[imu]\npositions = [[0, 0, 0]]\n")
    with pytest.raises(CubliError, match="imu"):
        read_imu_layout(f)
