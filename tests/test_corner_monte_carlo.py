"""Monte Carlo of the corner MIMO FRF's covariances on the nonlinear closed-loop simulator
(slow: 50 experiments, each with its own random phases and noise)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from test_corner_estimate import NAMES, sampled_model

from cubli_sysid import corner as m3
from cubli_sysid.corner import CornerDesign, CornerSettings, simulate_corner
from cubli_sysid.excitation.orthogonal import design_orthogonal
from cubli_sysid.io.corner_ingest import CornerExperiments, estimate_corner_frf

RUNS = 50


@pytest.mark.slow
def test_covariances_against_the_scatter_of_50_experiments():
    """R = 4 realizations of P = 4 periods, 25 lines 0.2-5 Hz, 0.15 A rms per wheel,
    accelerometer noise 0.01 m/s^2 (so the currents' closed-loop noise stays below the
    excitation at the lowest lines: the first-order covariances need a clean input).

    Measured (50 runs): |G - G_true|^2 / var_total has median 0.785 and mean 1.47 (F(2, 6):
    0.78, 1.5); the mean square error over var_total is 0.95-1.05 per pair. With the
    default local polynomial method (benchmarks/mc_mimo_frf.py, 120 runs) the scatter over
    var_noise is 0.97-1.03 for the tilt and housing rates and 0.87-0.92 for the wheel rates
    (see docs/corner.md; tests/test_frf_mimo_mc.py checks every pair within 15 %)."""
    G, vt, vn, cn = [], [], [], []
    for s in range(RUNS):
        d = CornerDesign.of(design_orthogonal(3, fs=50.0, f_min=0.2, f_max=5.0, df=0.2,
                                              realizations=4, periods=4, transient_periods=1,
                                              rms=0.15, seed=1000 + s))
        st = CornerSettings(lead_in=3.0, acc_noise=0.01)
        res = simulate_corner(design=d, settings=st, seed=2000 + s)
        exps = [[{n: res.realizations[3 * r + e][n] for n in NAMES} for e in range(3)]
                for r in range(4)]
        f = estimate_corner_frf(CornerExperiments(d, exps, {}))
        G.append(f.G)
        vt.append(f.var_total)
        vn.append(f.var_noise)
        cn.append(f.cov_noise)
    G0 = sampled_model(m3.NOMINAL3D, d.f, d.fs, st.tau_c)  # the linearised truth
    err = np.array(G) - G0  # (runs, ny, nu, F)
    vt, vn, cn = np.array(vt), np.array(vn), np.array(cn)
    z = np.abs(err) ** 2 / vt
    law = stats.f(2, 6)
    assert np.median(z) == pytest.approx(law.median(), rel=0.1)
    assert np.mean(z) == pytest.approx(law.mean(), rel=0.1)
    mse = np.mean(np.abs(err) ** 2, axis=0)
    r_t = np.mean(mse / vt.mean(axis=0), axis=-1)  # per pair, line by line normalised
    r_n = np.mean(mse / vn.mean(axis=0), axis=-1)
    assert np.all(np.abs(r_t - 1) < 0.15), r_t
    assert np.all(np.abs(r_n[:5] - 1) < 0.15), r_n  # beta, gamma, omega_h1..3
    assert np.all(r_n[5:] < 1.15), r_n  # wheel rates: never optimistic
    # the noise covariance's correlations against the errors' (averaged over the lines)
    ev = np.swapaxes(err, 1, 2).reshape(RUNS, -1, err.shape[-1])  # column-major vec
    emp = np.einsum("mif,mjf->fij", ev, np.conj(ev)) / RUNS
    pred = cn.mean(axis=0)

    def corr(c: np.ndarray) -> np.ndarray:
        sd = np.sqrt(np.real(np.diagonal(c, axis1=1, axis2=2)))
        return np.real(c / (sd[:, :, None] * sd[:, None, :])).mean(axis=0)

    ce, cp = corr(emp), corr(pred)
    off = ~np.eye(ce.shape[0], dtype=bool)  # the LPM's correlations are all weak (< 0.3)
    assert np.abs(ce - cp)[off].max() < 0.15
    assert np.abs(ce - cp)[off].mean() < 0.05
