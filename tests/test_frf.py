"""The FRF estimator, paper eqs. (26)-(30) with the brief's normalisations.

Checked against: a deliberately plain loop-by-loop implementation written here; the exact
sampled-data FRF of the linear model on noise-free steady-state closed-loop data; and, on
closed-loop data with input noise, the bias of H1 = S_yu / S_uu that this estimator avoids.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest
import scipy.signal

from cubli_sysid.edge.control import lqr_edge
from cubli_sysid.edge.model import discretize, frf_sampled
from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.frf.estimator import estimate_frf, frf_from_spectra, frf_summary, period_spectra

OUTS = ("theta_h", "omega_h", "omega_w")


# --------------------------------------------------------------------------- helpers


def make_design(R=4, P=7, Pt=1, N=500, fs=50.0, lines=None, amp=0.2, seed=1) -> Design:
    """A flat random-phase multisine (brief section 1) built here, independent of `design`."""
    rng = np.random.default_rng(seed)
    lines = np.arange(1, 51) if lines is None else np.asarray(lines)
    return Design(fs=fs, samples_per_period=N, periods=P, transient_periods=Pt, lines=lines,
                  amplitudes=np.full(lines.size, amp),
                  phases=rng.uniform(0, 2 * np.pi, (R, lines.size)), seed=seed)


def simulate_closed_loop(design: Design, params=NOMINAL, sigma_in=0.0, sigma_out=(0, 0, 0),
                         seed=0, steady=True, tau=0.0):
    """Plain linear discrete closed loop (brief Fig. 7 / paper Fig. 7).

    ``u_k = r_k - K y_k`` with ``y_k = x_k + n_o,k`` (measured outputs), plant input
    ``u_k + n_i,k`` (input noise), ``x_{k+1} = A_d x_k + B_0 (u+n_i)_{k-d} + B_1 (...)``.
    The logged signals are r, u (the command) and y. ``steady`` starts each realization
    at the periodic steady state of its reference (no transient at all).
    """
    rng = np.random.default_rng(seed)
    dm = discretize(params, design.fs, tau)
    assert dm.d == 0 and not np.any(dm.B_1)  # the delay-free loop is enough here
    K = lqr_edge(params, design.fs).K
    A, B = dm.A_d, dm.B_d
    Acl = A - np.outer(B, K)
    N = design.samples_per_period
    out = []
    for i in range(design.realizations):
        r = design.r_full(i)
        L = r.size
        ni = sigma_in * rng.standard_normal(L)
        no = rng.standard_normal((L, 3)) * np.asarray(sigma_out, dtype=float)
        x = np.zeros(3)
        if steady:
            xN = np.zeros(3)
            for t in range(N):
                xN = Acl @ xN + B * r[t]
            x = np.linalg.solve(np.eye(3) - np.linalg.matrix_power(Acl, N), xN)
        X = np.empty((L, 3))
        U = np.empty(L)
        for t in range(L):
            X[t] = x
            y = x + no[t]
            U[t] = r[t] - K @ y
            x = A @ x + B * (U[t] + ni[t])
        Y = X + no
        out.append({"r": r, "u": U, "theta_h": Y[:, 0], "omega_h": Y[:, 1],
                    "omega_w": Y[:, 2]})
    return out


def plain_estimator(design: Design, reals, outputs=OUTS, input="u", reference="r"):
    """Eqs. (26)-(30) written out loop by loop, scalar by scalar (deliberately naive)."""
    N, P, Pt = design.samples_per_period, design.periods, design.transient_periods
    R, F = len(reals), design.lines.size
    names = [input, *outputs]
    nz = len(names)

    def dft(x, k):
        s = 0j
        for t in range(N):
            s += x[t] * cmath.exp(-2j * math.pi * k * t / N)
        return s

    # X[r][p][a][f], aligned by the phase of the period-mean reference line
    X = [[[[0j] * F for _ in range(nz)] for _ in range(P)] for _ in range(R)]
    for r in range(R):
        for f, k in enumerate(design.lines):
            ref = 0j
            for p in range(P):
                seg = reals[r][reference][(Pt + p) * N:(Pt + p + 1) * N]
                ref += dft(seg, k) / P
            rot = cmath.exp(-1j * cmath.phase(ref))
            for p in range(P):
                for a, name in enumerate(names):
                    seg = reals[r][name][(Pt + p) * N:(Pt + p + 1) * N]
                    X[r][p][a][f] = dft(seg, k) * rot
    def s_noise(f, Xr, a, b):
        tot = 0j
        for r in range(R):
            acc = 0j
            for p in range(P):
                acc += (X[r][p][a][f] - Xr[r][a]) * (X[r][p][b][f] - Xr[r][b]).conjugate()
            tot += acc / (P * (P - 1))  # eq. (27)
        return tot / R**2  # eq. (28)

    def s_total(f, Xr, XR, a, b):
        acc = 0j
        for r in range(R):
            acc += (Xr[r][a] - XR[a]) * (Xr[r][b] - XR[b]).conjugate()
        return acc / (R * (R - 1))  # eq. (29)

    G = np.zeros((len(outputs), F), complex)
    cov_n = np.zeros((F, len(outputs), len(outputs)), complex)
    cov_t = np.zeros_like(cov_n)
    for f in range(F):
        Xr = [[sum(X[r][p][a][f] for p in range(P)) / P for a in range(nz)] for r in range(R)]
        XR = [sum(Xr[r][a] for r in range(R)) / R for a in range(nz)]
        U = XR[0]
        for i in range(len(outputs)):
            G[i, f] = XR[1 + i] / U  # eq. (26)
        sn = [[s_noise(f, Xr, a, b) for b in range(nz)] for a in range(nz)]
        st = [[s_total(f, Xr, XR, a, b) for b in range(nz)] for a in range(nz)]
        for s, cov in ((sn, cov_n), (st, cov_t)):
            for i in range(len(outputs)):
                for j in range(len(outputs)):
                    Gi, Gj = G[i, f], G[j, f]
                    # eq. (30) and its off-diagonal generalisation
                    cov[f, i, j] = (s[1 + i][1 + j] + Gi * s[0][0] * Gj.conjugate()
                                    - s[1 + i][0] * Gj.conjugate()
                                    - Gi * s[0][1 + j]) / abs(U) ** 2
    return G, cov_n, cov_t


def rel(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


# --------------------------------------------------------------------------- tests


def test_period_spectra_amplitude_and_phase():
    N = 64
    t = np.arange(3 * N)
    x = 0.7 * np.sin(2 * np.pi * 5 * t / N + 0.3) + 0.2 * np.cos(2 * np.pi * 9 * t / N)
    X = period_spectra(x, N, np.array([5, 9, 10]), skip=1)
    assert X.shape == (2, 3)
    # sin(w t + phi) = Re(exp(j(w t + phi - pi/2))) -> (2/N) rfft gives A exp(j(phi - pi/2))
    np.testing.assert_allclose(X[:, 0], 0.7 * np.exp(1j * (0.3 - np.pi / 2)), atol=1e-12)
    np.testing.assert_allclose(X[:, 1], 0.2, atol=1e-12)
    np.testing.assert_allclose(X[:, 2], 0, atol=1e-12)


def test_matches_plain_loop_implementation():
    d = make_design(R=3, P=4, Pt=1, N=40, lines=[1, 2, 3, 5, 8, 13], seed=7)
    rng = np.random.default_rng(3)
    reals = simulate_closed_loop(d, sigma_in=0.05, sigma_out=(1e-3, 5e-3, 0.5), seed=4,
                                 steady=False)
    for rz in reals:  # a nonlinearity makes the total variance differ from the noise one
        rz["omega_w"] = rz["omega_w"] + 0.3 * rz["u"] ** 2 + 0.01 * rng.standard_normal(
            rz["u"].size)
    frf = estimate_frf(d, reals, transient="skip")  # eqs. (26)-(30) as written
    G, cn, ct = plain_estimator(d, reals)
    assert rel(frf.G[:, 0], G) < 1e-6
    assert rel(frf.cov_noise, cn) < 1e-6
    assert rel(frf.cov_total, ct) < 1e-6
    np.testing.assert_allclose(frf.var_noise[:, 0], np.real(np.diagonal(cn, axis1=1, axis2=2)).T,
                               rtol=1e-6)
    np.testing.assert_allclose(frf.var_total[:, 0], np.real(np.diagonal(ct, axis1=1, axis2=2)).T,
                               rtol=1e-6)
    # covariance matrices are Hermitian and positive semi-definite
    for C in (frf.cov_noise, frf.cov_total):
        np.testing.assert_allclose(C, np.conj(np.swapaxes(C, 1, 2)), atol=1e-15)
        assert np.all(np.linalg.eigvalsh(C) > -1e-12 * np.abs(C).max())
    # per-realization FRFs average (in Y and U) to the total; their own ratio checked plainly
    for r in range(d.realizations):
        Gr, _, _ = plain_estimator(d.__class__(
            fs=d.fs, samples_per_period=d.samples_per_period, periods=d.periods,
            transient_periods=d.transient_periods, lines=d.lines, amplitudes=d.amplitudes,
            phases=d.phases[[r, r]]), [reals[r], reals[r]])
        assert rel(frf.G_realizations[r, :, 0], Gr) < 1e-9
    assert np.all(np.isfinite(frf.snr_db[:, 0]))


def test_noise_free_steady_state_equals_sampled_model():
    d = make_design(R=2, P=2, Pt=0, N=500, seed=2)
    reals = simulate_closed_loop(d, steady=True)
    frf = estimate_frf(d, reals)
    G0 = frf_sampled(NOMINAL, d.f, d.fs, tau=0.0)
    assert rel(frf.G[:, 0], G0) < 1e-9
    assert np.max(frf.var_noise[:, 0] / np.abs(G0) ** 2) < 1e-18
    np.testing.assert_allclose(frf.f, d.f)


def test_scaling_of_signals():
    """G scales with output/input scale, variances with its square; alignment is a rotation."""
    d = make_design(R=3, P=3, Pt=0, N=100, lines=[1, 3, 4, 7], seed=5)
    reals = simulate_closed_loop(d, sigma_in=0.05, sigma_out=(1e-3, 1e-3, 1.0), seed=1)
    a = estimate_frf(d, reals)
    scaled = [{**rz, "omega_w": 3 * rz["omega_w"], "u": 2 * rz["u"]} for rz in reals]
    b = estimate_frf(d, scaled)
    np.testing.assert_allclose(b.G[2, 0], 1.5 * a.G[2, 0], rtol=1e-12)
    np.testing.assert_allclose(b.var_total[2, 0], 2.25 * a.var_total[2, 0], rtol=1e-10)
    np.testing.assert_allclose(b.var_noise[:2, 0], 0.25 * a.var_noise[:2, 0], rtol=1e-10)
    # a reference of another amplitude changes nothing (only its phase is used)
    c = estimate_frf(d, [{**rz, "r": 5 * rz["r"]} for rz in reals])
    np.testing.assert_allclose(c.G[:, 0], a.G[:, 0], rtol=1e-12)
    np.testing.assert_allclose(c.U_R[0, 0], a.U_R[0, 0], rtol=1e-12)


def test_generic_names_and_errors():
    d = make_design(R=2, P=3, Pt=1, N=50, lines=[1, 2, 4], seed=3)
    reals = simulate_closed_loop(d, sigma_in=0.01, seed=2)
    gen = [{"ref": rz["r"], "cmd": rz["u"], "a": rz["theta_h"], "b": rz["omega_h"]}
           for rz in reals]
    g = estimate_frf(d, gen, outputs=("a", "b"), input="cmd", reference="ref")
    e = estimate_frf(d, reals, outputs=("theta_h", "omega_h"))
    np.testing.assert_allclose(g.G[:, 0], e.G[:, 0])
    assert g.outputs == ("a", "b") and g.input == "cmd"
    with pytest.raises(CubliError, match="signal 'x' missing"):
        estimate_frf(d, reals, outputs=("x",))
    short = [{k: v[: 3 * 50] for k, v in rz.items()} for rz in reals]
    with pytest.raises(CubliError, match="too few periods"):
        estimate_frf(d, short)
    nan = [dict(rz) for rz in reals]
    nan[1]["omega_h"] = nan[1]["omega_h"].copy()
    nan[1]["omega_h"][77] = np.nan
    with pytest.raises(CubliError, match="'omega_h' has a non-finite value at sample 77"):
        estimate_frf(d, nan)
    with pytest.raises(CubliError, match="at least 2 periods"):
        frf_from_spectra(np.ones((2, 1, 2, 3)), 50.0, 50, [1, 2, 4], ("a",))
    with pytest.raises(CubliError, match="also listed as an output"):
        estimate_frf(d, reals, outputs=("u",))


def test_summary():
    d = make_design(R=4, P=4, Pt=0, N=100, lines=np.arange(1, 11), seed=5)
    reals = simulate_closed_loop(d, sigma_in=0.02, sigma_out=(1e-4, 1e-3, 0.1), seed=5)
    frf = estimate_frf(d, reals)
    s = frf_summary(frf)
    assert s["lines"] == 10 and set(s["outputs"]) == set(OUTS)
    for i, name in enumerate(OUTS):
        np.testing.assert_allclose(s["outputs"][name]["snr_db"],
                                   np.median(10 * np.log10(np.abs(frf.G[i, 0]) ** 2
                                                           / frf.var_total[i, 0])))
        np.testing.assert_allclose(s["outputs"][name]["total_over_noise_db"],
                                   np.median(10 * np.log10(frf.var_total[i, 0]
                                                           / frf.var_noise[i, 0])))


def _h1(design: Design, reals, name):
    """H1 = S_yu / S_uu with scipy.signal.csd over the steady-state periods (boxcar, N)."""
    N, Pt = design.samples_per_period, design.transient_periods
    u = np.concatenate([rz["u"][Pt * N:] for rz in reals])
    y = np.concatenate([rz[name][Pt * N:] for rz in reals])
    kw = dict(fs=design.fs, window="boxcar", nperseg=N, noverlap=0, detrend=False)
    f, Suy = scipy.signal.csd(u, y, **kw)
    _, Suu = scipy.signal.csd(u, u, **kw)
    return (Suy / Suu)[design.lines]


def test_closed_loop_consistency_vs_h1():
    """Input noise 0.1 A in closed loop: H1 is biased, eq. (26) is not (brief section 3).

    Measured here: H1 is off by about -10 % - 5.6j % on average over the lines (7 standard
    errors), with a median relative error of 11 %; eq. (26) is within its own noise.
    """
    d = make_design(R=4, P=7, Pt=1, N=500, seed=11, amp=0.03)
    reals = simulate_closed_loop(d, sigma_in=0.1, sigma_out=(1e-4, 1e-3, 0.05), seed=12)
    frf = estimate_frf(d, reals)
    G0 = frf_sampled(NOMINAL, d.f, d.fs, tau=0.0)
    H1 = np.stack([_h1(d, reals, n) for n in OUTS])
    # the estimate's error is its own noise: |e|^2 / var averages ~1 (chi^2, 2 dof per line)
    z2 = np.abs(frf.G[:, 0] - G0) ** 2 / frf.var_noise[:, 0]
    assert 0.5 < z2.mean() < 1.6, z2.mean()
    for X, biased in ((frf.G[:, 0], False), (H1, True)):
        e = (X - G0) / G0
        mean = e.mean(axis=1)
        se = e.std(axis=1) / np.sqrt(e.shape[1])
        t = np.abs(mean) / se  # systematic error in standard errors
        if biased:
            assert np.all(t > 5) and np.all(np.real(mean) < -0.05), (mean, t)
            assert np.all(np.median(np.abs(e), axis=1) > 0.08)
        else:
            assert np.all(t < 3) and np.all(np.abs(mean) < 0.03), (mean, t)


@pytest.mark.slow
def test_variances_match_monte_carlo_scatter():
    """var_noise (and var_total for a linear system) predict the scatter of G over runs."""
    d = make_design(R=4, P=7, Pt=0, N=100, lines=np.arange(1, 21), seed=3)
    Gs, vn, vt = [], [], []
    for s in range(200):
        reals = simulate_closed_loop(d, sigma_in=0.05, sigma_out=(1e-4, 1e-3, 0.05),
                                     seed=100 + s)
        f = estimate_frf(d, reals)
        Gs.append(f.G[:, 0])
        vn.append(f.var_noise[:, 0])
        vt.append(f.var_total[:, 0])
    Gs = np.array(Gs)
    emp = np.var(Gs, axis=0)
    ratio_n = np.mean(vn, axis=0) / emp
    ratio_t = np.mean(vt, axis=0) / emp
    assert 0.85 < np.median(ratio_n) < 1.15, np.median(ratio_n)
    assert 0.85 < np.median(ratio_t) < 1.15, np.median(ratio_t)


@pytest.mark.slow
def test_h1_bias_monte_carlo():
    """Over 30 runs: eq. (26) has no bias at any line, H1 = S_yu/S_uu is biased everywhere.

    Measured: H1's mean relative error (bias) has a median of 10.4 % over the lines and
    outputs (worst 50 %, 13 standard errors in the median); that of eq. (26) is 1.1 %
    median, within 2.5 standard errors of zero everywhere (its own noise).
    """
    d = make_design(R=4, P=7, Pt=1, N=500, seed=11, amp=0.03)
    G0 = frf_sampled(NOMINAL, d.f, d.fs, tau=0.0)
    e_est, e_h1 = [], []
    for s in range(30):
        reals = simulate_closed_loop(d, sigma_in=0.1, sigma_out=(1e-4, 1e-3, 0.05),
                                     seed=500 + s)
        e_est.append(estimate_frf(d, reals).G[:, 0] / G0 - 1)
        e_h1.append(np.stack([_h1(d, reals, n) for n in OUTS]) / G0 - 1)
    for e, biased in ((np.array(e_est), False), (np.array(e_h1), True)):
        mean = e.mean(axis=0)
        se = e.std(axis=0) / np.sqrt(e.shape[0])
        t = np.abs(mean) / np.maximum(se, 1e-300)
        if biased:
            assert np.median(np.abs(mean)) > 0.08 and np.all(t > 4) and np.median(t) > 10
        else:
            # |mean|/se over 150 (line, output) pairs: ~Rayleigh; 5 is a 4e-6 tail per pair
            assert np.all(t < 5) and np.median(t) < 2 and np.median(np.abs(mean)) < 0.03
