"""The corner model behind the model interface: FRF against a time-domain simulation of the
linearised continuous plant, sensitivities against numerical derivatives, identifiability
(the common scale with K_m free), the parameter file, the registry."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from cubli_sysid.corner.control import lqr_corner
from cubli_sysid.corner.fitparams import FIT_PARAMETERS3D, as_dict3d, with_values3d
from cubli_sysid.corner.model import linearize3d
from cubli_sysid.corner.params import NOMINAL3D, params3d_from_mapping
from cubli_sysid.corner.plant import (
    CORNER_MODEL,
    CornerModel,
    _physics,
    linear_blocks,
)
from cubli_sysid.corner.rotations import kinematics_inverse
from cubli_sysid.errors import CubliError
from cubli_sysid.models import get_model, model_for

FS = 50.0


def off_nominal():
    """A plant with cross couplings: every inertia entry and c a few per cent off."""
    d = as_dict3d(NOMINAL3D)
    ch = {"Theta_11": 1.03, "Theta_22": 0.98, "Theta_12": 1.06, "Theta_13": 0.95,
          "Theta_23": 1.04, "c_1": 1.04, "c_2": 0.97, "Theta_w_2": 1.03, "C_w_1": 1.2}
    return with_values3d(NOMINAL3D, {k: d[k] * v for k, v in ch.items()})


def _rhs(A, B, x, u):
    return x @ A.T + u @ B.T


def steady_state_frf(p, bins, N, tau_c, substeps=16, periods=14):
    """G (8, 3, F) from a time-domain simulation: the linearised continuous plant (A_hat,
    B_hat of ``linearize3d``) integrated by RK4 with the current held over each sample,
    stabilised by the corner LQR (no integrator), excited by three orthogonal
    multisine experiments; beta and gamma as the complementary filter estimates them
    (its linearised error recursion on the exact integral of omega_h over each sample).
    G = Y U^-1 from the last period of each experiment."""
    lin = linearize3d(p)
    A, B = lin.A_hat, lin.B_hat
    Aa = np.zeros((11, 11))  # state plus the integral of omega_h
    Aa[:8, :8], Aa[8:, 2:5] = A, np.eye(3)
    Ba = np.vstack([B, np.zeros((3, 3))])
    K = lqr_corner(p, fs=FS, integrator=False).K
    Fk = kinematics_inverse(lin.phi0)[1:3]
    T, h = 1.0 / FS, 1.0 / FS / substeps
    kap = T / (tau_c + T) if tau_c > 0 else 1.0
    rng = np.random.default_rng(4)
    phase = rng.uniform(0, 2 * np.pi, (3, bins.size))
    n = np.arange(N)
    W = np.exp(2j * np.pi * np.outer(np.arange(3), np.arange(3)) / 3)
    # r[e, i, n]: wheel i in experiment e gets phases phi_i + 2 pi i e / 3
    r = np.zeros((3, 3, N))
    for e in range(3):
        for i in range(3):
            ph = phase[i][:, None] + np.angle(W[i, e])
            r[e, i] = 0.05 * np.cos(2 * np.pi * bins[:, None] * n / N + ph).sum(0)
    x = np.zeros((3, 11))
    err = np.zeros((3, 2))
    w_prev = np.zeros((3, 3))
    total = periods * N
    U, Y = np.zeros((3, 3, N)), np.zeros((3, 8, N))
    for k in range(total):
        xs = x[:, :8]
        u = r[:, :, k % N] - xs @ K.T
        if k >= total - N:
            Y[:, :, k % N] = xs
            Y[:, :2, k % N] += err
            U[:, :, k % N] = u
        x0 = x.copy()
        x[:, 8:] = 0.0
        for _ in range(substeps):
            k1 = _rhs(Aa, Ba, x, u)
            k2 = _rhs(Aa, Ba, x + 0.5 * h * k1, u)
            k3 = _rhs(Aa, Ba, x + 0.5 * h * k2, u)
            k4 = _rhs(Aa, Ba, x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        integral = x[:, 8:]
        w_now = x[:, 2:5]
        err = (1 - kap) * (err - (integral - T * (w_now + x0[:, 2:5]) / 2) @ Fk.T)
        w_prev = w_now
    del w_prev
    Uf = np.fft.fft(U, axis=-1)[:, :, bins]  # (E, nu, F)
    Yf = np.fft.fft(Y, axis=-1)[:, :, bins]  # (E, ny, F)
    Um = np.transpose(Uf, (2, 1, 0))  # (F, nu, E)
    Ym = np.transpose(Yf, (2, 1, 0))
    G = Ym @ np.linalg.inv(Um)
    return np.transpose(G, (1, 2, 0))


@pytest.mark.parametrize("tau_c", [0.5, 0.0])
def test_frf_is_the_sampled_linearised_plant_in_the_time_domain(tau_c):
    p = off_nominal()
    N = 50
    bins = np.array([1, 2, 3, 5, 8, 13, 20])
    G_sim = steady_state_frf(p, bins, N, tau_c)
    G = CornerModel(tau_c=tau_c).frf(p, bins * FS / N, FS)
    assert G.shape == (8, 3, bins.size)
    rel = np.abs(G - G_sim).max(axis=(1, 2)) / np.abs(G).max(axis=(1, 2))
    assert rel.max() < 1e-6, rel
    # the filter matters at this level: the exact-tilt model is visibly off
    if tau_c > 0:
        G0 = CornerModel(tau_c=0.0).frf(p, bins * FS / N, FS)
        assert np.abs(G0[:2] - G_sim[:2]).max() / np.abs(G_sim[:2]).max() > 1e-4


def test_linear_blocks_equal_linearize3d_off_nominal():
    p = off_nominal()
    lin = linearize3d(p)
    A, B, F = linear_blocks(_physics(p))
    np.testing.assert_allclose(A, lin.A_hat, rtol=0, atol=1e-12 * np.abs(lin.A_hat).max())
    np.testing.assert_allclose(B, lin.B_hat, rtol=0, atol=1e-12 * np.abs(lin.B_hat).max())
    np.testing.assert_allclose(F, lin.F, atol=1e-14)


def test_sensitivities_match_central_differences():
    p = off_nominal()
    f = np.linspace(0.1, 5.0, 12)
    names = ("Theta_12", "Theta_33", "c_2", "Theta_w_1", "C_w_3", "K_m_2")
    G, dG = CORNER_MODEL.frf_sensitivity(p, f, FS, names)
    np.testing.assert_allclose(G, CORNER_MODEL.frf(p, f, FS), rtol=0, atol=1e-15)
    for i, n in enumerate(names):
        v = CORNER_MODEL.value(p, n)
        h = 1e-5 * abs(v)
        num = (CORNER_MODEL.frf(with_values3d(p, {n: v + h}), f, FS)
               - CORNER_MODEL.frf(with_values3d(p, {n: v - h}), f, FS)) / (2 * h)
        rel = np.abs(num - dG[i]).max() / np.abs(dG[i]).max()
        assert rel < 1e-6, (n, rel)


def test_k_m_free_loses_exactly_the_common_scale():
    f = np.arange(1, 51) * 0.1
    rows = list(range(24))
    ok = CORNER_MODEL.identifiability(NOMINAL3D, CORNER_MODEL.default_free, f, FS, rows)
    assert ok.identifiable and len(ok.names) == 15
    bad = CORNER_MODEL.identifiability(NOMINAL3D, FIT_PARAMETERS3D, f, FS, rows)
    assert bad.rank == len(FIT_PARAMETERS3D) - 1
    v = bad.null_directions[0]
    np.testing.assert_allclose(np.abs(v), 1 / np.sqrt(v.size), atol=1e-6)
    assert bad.singular_values[-2] > 1e3 * bad.singular_values[-1]  # no other near-null
    assert "common factor" in bad.message and "K_m" in bad.message
    # one K_m free with the others fixed is identifiable (inputs 2 and 3 fix the scale)
    one = CORNER_MODEL.identifiability(NOMINAL3D, (*CORNER_MODEL.default_free, "K_m_1"),
                                       f, FS, rows)
    assert one.identifiable


def test_parameter_file_round_trip():
    p = off_nominal()
    text = CORNER_MODEL.format(p, "a fit", {"Theta_12": "fit, std 1e-5 kg m^2"})
    q = params3d_from_mapping(tomllib.loads(text))
    for n in FIT_PARAMETERS3D:
        assert CORNER_MODEL.value(q, n) == pytest.approx(CORNER_MODEL.value(p, n), rel=1e-12,
                                                         abs=1e-15)
    np.testing.assert_allclose(q.Theta_h, p.Theta_h, atol=1e-15)
    np.testing.assert_allclose(q.r_h, p.r_h, atol=1e-15)


def test_registered_and_chosen_from_the_frf_signals():
    assert get_model("corner") is CORNER_MODEL
    m = model_for(("u1", "u2", "u3"), CORNER_MODEL.outputs)
    assert m.name == "corner"
    assert model_for(("u",), ("theta_h", "omega_h")).name == "edge"
    assert CORNER_MODEL.default_free == tuple(n for n in FIT_PARAMETERS3D
                                              if not n.startswith("K_m"))


def test_parameters_outside_the_physical_domain_are_refused():
    with pytest.raises(CubliError, match="no physical body"):
        CORNER_MODEL.from_vector(NOMINAL3D, ("Theta_12",), np.array([-0.05]))
