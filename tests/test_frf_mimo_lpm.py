"""The MIMO local polynomial method (cubli_sysid.frf.mimo.mimo_lpm): the FRF between the
lines, the single-input case against the edge LPM, the transport of the FRF against a
closed loop whose output noise is the FRF times the input noise, the corner log's
``--transient`` and the ``/design3d`` group of its FRF file."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal
from test_corner_estimate import run  # noqa: F401  (the module's corner run fixture)

from cubli_sysid.excitation.multisine import Design
from cubli_sysid.frf.estimator import frf_from_lpm
from cubli_sysid.frf.lpm import lpm_spectra
from cubli_sysid.frf.mimo import dft_matrix, frf_at_bins, mimo_lpm
from cubli_sysid.io.design3d import read_any_design
from cubli_sysid.io.frf_file import read_frf
from cubli_sysid.workflows.estimate import estimate_logs


def test_frf_between_the_lines_is_exact_for_an_integrator_a_constant_and_a_derivative():
    lines = np.array([1, 2, 4, 5, 7, 9])  # not evenly spaced
    rng = np.random.default_rng(1)
    a, b, c = (rng.standard_normal((2, 3)) + 1j * rng.standard_normal((2, 3)) for _ in "abc")

    def g(k: np.ndarray) -> np.ndarray:  # (F, 2, 3, B)
        return a[None, :, :, None] / k[:, None, None] + b[None, :, :, None] \
            + c[None, :, :, None] * k[:, None, None]

    k = lines[:, None] + np.array([-0.8, -0.4, 0.2, 0.6])[None, :]
    G = g(lines[:, None].astype(float))[..., 0]  # (F, 2, 3)
    np.testing.assert_allclose(frf_at_bins(G, lines, k), g(k), rtol=1e-12)
    # at the lines themselves it is G; with two lines a straight line through k G
    np.testing.assert_allclose(frf_at_bins(G, lines, lines[:, None] * 1.0)[..., 0], G,
                               rtol=1e-12)
    two = frf_at_bins(G[:2], lines[:2], np.array([[1.5], [1.5]]))[..., 0]
    np.testing.assert_allclose(two[0], (G[0] * 1 + G[1] * 2) / 2 / 1.5, rtol=1e-12)


def test_one_input_without_transport_is_the_edge_lpm():
    """nu = 1, no transport: the MIMO LPM is the edge's frf_from_lpm on the same records
    (alignment with the measured input in both)."""
    rng = np.random.default_rng(2)
    N, P, R = 64, 4, 3
    lines = np.arange(2, 12)
    b, a = signal.butter(2, 0.3)
    x = np.empty((R, 1, 3, P * N))
    for r in range(R):
        ph = rng.uniform(0, 2 * np.pi, lines.size)
        t = np.arange(P * N)
        u = sum(np.cos(2 * np.pi * k * t / N + p) for k, p in zip(lines, ph, strict=True))
        u = u + 0.01 * rng.standard_normal(u.size)
        y1 = signal.lfilter(b, a, u) + 0.01 * rng.standard_normal(u.size)
        y2 = np.cumsum(u) * 0.1 + 0.02 * rng.standard_normal(u.size)
        x[r, 0] = np.stack([u, y1, y2])
    sp, ref = [], []
    for r in range(R):
        s = lpm_spectra(x[r, 0], N, lines, P)
        ph = np.exp(-1j * np.angle(s.Z[0]))
        sp.append(type(s)(**{**s.__dict__, "Z": s.Z * ph, "T": s.T * ph}))
        ref.append(np.conj(ph)[None, None])  # unit reference: a phase-only alignment
    m = mimo_lpm(x, 10.0, N, lines, ("u",), ("y1", "y2"), reference=np.array(ref),
                 transport=False)
    design = Design(fs=10.0, samples_per_period=N, periods=P, transient_periods=0,
                    lines=lines, amplitudes=np.ones(lines.size), phases=np.zeros((R, lines.size)))
    e = frf_from_lpm(sp, design, ("y1", "y2"), input="u")
    for k in ("G", "var_noise", "var_total", "cov_noise", "cov_total", "spectra_cov_noise"):
        A, B = getattr(m, k), getattr(e, k)
        np.testing.assert_allclose(A, B, rtol=0, atol=1e-10 * np.abs(B).max(), err_msg=k)
    assert m.periods == P and m.quality["transient_removal"]["transport"] is False
    assert m.quality["transient_removal"]["noise_dof"] == R * (2 * max(P - 1, 3) - 3)


def _loop_records(rng: np.random.Generator, R: int, N: int, P: int, lines: np.ndarray,
                  sigma_u: float, sigma_v: float) -> tuple[np.ndarray, np.ndarray]:
    """Orthogonal 2-input experiments on y = G(z) u + v with G an integrator per input
    (y_i = sum_j g_ij u_j / (1 - z^-1)), inputs u = r + n_u where n_u is a large noise
    that the outputs answer through G (as the feedback of the sensor noise does); v white
    output noise. Returns x (R, E, 2 + 2, P N) and the true G at the lines (F, 2, 2)."""
    g = np.array([[1.0, 0.4], [-0.3, 0.8]]) * 0.05
    nu, L = 2, P * N
    W = dft_matrix(nu)
    x = np.empty((R, nu, 2 * nu, L))
    t = np.arange(L)
    for r in range(R):
        ph = rng.uniform(0, 2 * np.pi, (nu, lines.size))
        for e in range(nu):
            u = np.zeros((nu, L))
            for i in range(nu):
                ang = ph[i][:, None] + np.angle(W[i, e]) + 2 * np.pi * lines[:, None] * t / N
                u[i] = np.cos(ang).sum(axis=0) + sigma_u * rng.standard_normal(L)
            integ = np.cumsum(u, axis=1)  # 1 / (1 - z^-1)
            integ -= integ[:, :1]  # start at rest (a transient)
            y = g @ integ + sigma_v * rng.standard_normal((nu, L))
            x[r, e] = np.concatenate([u, y])
    zk = np.exp(2j * np.pi * lines / N)
    return x, g[None] / (1 - 1 / zk)[:, None, None]


def test_transport_makes_the_noise_covariance_match_the_scatter():
    """Where the outputs' noise is mostly G times the input noise and G changes quickly
    (an integrator at the low lines), the plain LPM overstates var_noise; with the FRF
    transported it matches the scatter of G over independent runs."""
    rng = np.random.default_rng(3)
    N, P, R, runs = 40, 4, 2, 60
    lines = np.arange(1, 8)
    G, vn = {True: [], False: []}, {True: [], False: []}
    for _ in range(runs):
        x, G0 = _loop_records(rng, R, N, P, lines, sigma_u=0.3, sigma_v=0.002)
        for tr in (True, False):
            f = mimo_lpm(x, 1.0, N, lines, ("u1", "u2"), ("y1", "y2"), transport=tr)
            G[tr].append(f.G)
            vn[tr].append(f.var_noise)
    ratio = {}
    for tr in (True, False):
        g = np.array(G[tr])
        scat = np.sum(np.abs(g - g.mean(axis=0)) ** 2, axis=0) / (runs - 1)
        ratio[tr] = scat / np.mean(vn[tr], axis=0)  # (2, 2, F)
    assert np.all(np.abs(ratio[True].mean(axis=-1) - 1) < 0.2), ratio[True].mean(axis=-1)
    assert np.all(ratio[False][:, :, 0] < 0.5), ratio[False][:, :, 0]  # plain: overstated


def test_corner_log_honours_transient_and_its_frf_file_carries_the_design(run, tmp_path):  # noqa: F811
    d, _res, paths, _tmp = run
    lpm = estimate_logs(paths["h5"], output=tmp_path / "frf.h5")
    skip = estimate_logs(paths["h5"], transient="skip")
    tr = lpm.quality["transient_removal"]
    assert tr["method"] == "lpm" and tr["removed"] and tr["transport"]
    dof = 2 * max(d.periods - 1, 3) - 3  # per experiment: 2 n - 3 bins, n >= 3
    assert tr["noise_dof"] == d.realizations * d.experiments * dof
    assert "transient_removal" not in skip.quality and "transient" in skip.quality
    assert not np.allclose(lpm.var_noise, skip.var_noise)
    back = read_frf(tmp_path / "frf.h5")
    assert back.quality["transient_removal"]["method"] == "lpm"
    np.testing.assert_array_equal(back.cov_noise, lpm.cov_noise)
    dsg = read_any_design(tmp_path / "frf.h5")  # the design it used, as /design3d
    assert dsg.inputs == 3 and np.array_equal(dsg.lines, d.lines)
    np.testing.assert_allclose(dsg.r(), d.r(), rtol=0, atol=1e-12)
    with pytest.raises(Exception, match="unknown method"):
        estimate_logs(paths["h5"], transient="bogus")
