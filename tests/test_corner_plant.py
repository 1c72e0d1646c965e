"""The corner model behind the model interface: FRF against the nonlinear corner simulator
(noise free, small amplitude, the real tilt estimator and filter), sensitivities against
numerical derivatives, identifiability (the common scale with K_m free), the parameter
file, the registry."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from cubli_sysid.corner.design import CornerDesign
from cubli_sysid.corner.fitparams import FIT_PARAMETERS3D, as_dict3d, with_values3d
from cubli_sysid.corner.model import linearize3d
from cubli_sysid.corner.params import NOMINAL3D, params3d_from_mapping
from cubli_sysid.corner.plant import (
    CORNER_INPUTS,
    CORNER_MODEL,
    CORNER_OUTPUTS,
    CornerModel,
    _physics,
    linear_blocks,
)
from cubli_sysid.corner.simulation import CornerSettings, simulate_corner
from cubli_sysid.errors import CubliError
from cubli_sysid.models import get_model, model_for

FS = 50.0


def off_nominal():
    """A plant with cross couplings: every inertia entry and c a few per cent off."""
    d = as_dict3d(NOMINAL3D)
    ch = {"Theta_11": 1.03, "Theta_22": 0.98, "Theta_12": 1.06, "Theta_13": 0.95,
          "Theta_23": 1.04, "c_1": 1.04, "c_2": 0.97, "Theta_w_2": 1.03, "C_w_1": 1.2}
    return with_values3d(NOMINAL3D, {k: d[k] * v for k, v in ch.items()})


#: Excited DFT bins of a one-second period at FS (1 to 20 Hz).
BINS = np.array([1, 2, 3, 5, 8, 13, 20])

#: Amplitude of every line on every wheel [A]: small enough that the simulator's
#: nonlinearity stays below 5e-7 of the response, large enough for rounding (1e-7 A: 1e-5).
SMALL_AMPLITUDE = 1e-5

#: Largest error of a row of the simulated FRF relative to the row's largest |G|; a 10 %
#: error of tau_c moves the tilt rows by 5e-5, a filter propagated with the rate of one
#: sample instead of the two-sample (trapezoid) average by 6e-2.
FRF_TOL = 3e-6


def simulated_frf(p, tau_c, bins=BINS, N=50, transient_periods=10):
    """G (8, 3, F) from the nonlinear corner simulator, noise free at small amplitude.

    :func:`simulate_corner` runs the quaternion plant (RK4 under the held current) in the
    loop of the corner LQR with integrators, six accelerometers and gyros, the static
    tilt estimator and the complementary filter on them. Three orthogonal experiments
    (one period of ``N`` samples after ``transient_periods``), G = Y U^-1 from the DFT of
    the logged currents and outputs of the last period at ``bins``.
    """
    phases = np.random.default_rng(4).uniform(0, 2 * np.pi, (1, 3, bins.size))
    d = CornerDesign(FS, N, 1, transient_periods, bins,
                     np.full((3, bins.size), SMALL_AMPLITUDE), phases)
    st = CornerSettings(acc_noise=0.0, gyro_noise=0.0, wheel_noise=0.0, tau_c=tau_c)
    res = simulate_corner(p, d, st, seed=0)
    last = slice(transient_periods * N, (transient_periods + 1) * N)

    def spectra(names):  # (F, signals, experiments)
        x = np.array([[seg[n][last] for seg in res.realizations] for n in names])
        return np.moveaxis(np.fft.fft(x, axis=-1)[..., bins], -1, 0)

    G = spectra(CORNER_OUTPUTS) @ np.linalg.inv(spectra(CORNER_INPUTS))
    return np.moveaxis(G, 0, -1)


def row_error(G, G_ref):
    """Per output row: the largest |G - G_ref| over inputs and lines over max |G_ref|."""
    return np.abs(G - G_ref).max(axis=(1, 2)) / np.abs(G_ref).max(axis=(1, 2))


@pytest.mark.parametrize("tau_c", [0.5, 0.0])
def test_frf_is_the_nonlinear_simulator_at_small_amplitude(tau_c):
    p = off_nominal()
    G_sim = simulated_frf(p, tau_c)
    G = CornerModel(tau_c=tau_c).frf(p, BINS * FS / 50, FS)
    assert G.shape == (8, 3, BINS.size)
    assert row_error(G, G_sim).max() < FRF_TOL, row_error(G, G_sim)
    # the test resolves the filter: a 10 % wrong time constant (a filter where none is) fails
    wrong = 0.2 if tau_c == 0 else 1.1 * tau_c
    G_wrong = CornerModel(tau_c=wrong).frf(p, BINS * FS / 50, FS)
    assert row_error(G_wrong, G_sim)[:2].min() > 5 * FRF_TOL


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
