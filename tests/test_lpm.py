"""Transient removal by the robust local polynomial method (frf.lpm, estimate_frf).

Checked against a loop-by-loop least-squares implementation, against closed forms (the
exact spectrum of a periodic signal, the noise-only statistics of the residuals) and
against simulation (a closed loop started at rest, with no transient period).
"""

from __future__ import annotations

import numpy as np
import pytest

from cubli_sysid import edge
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.frf.estimator import estimate_frf, noise_dof
from cubli_sysid.frf.lpm import lpm_neighbours, lpm_spectra, transient_summary

FS = 50.0


def _plain_lpm(x, N, lines, P, degree, n):
    """One line at a time: nearest 2n non-harmonic bins (n each side), np.linalg.lstsq."""
    L = P * N
    X = np.fft.rfft(x[:, :L], axis=-1) * 2 / L
    Z, T, C = [], [], []
    for k in lines:
        c = k * P
        left = [b for b in range(c - 1, 0, -1) if b % P][:n]
        right = [b for b in range(c + 1, L // 2) if b % P][:n]
        nb = np.array(sorted(left + right))
        r = (nb - c) / n
        K = np.stack([r**s for s in range(degree + 1)], axis=1)
        theta, *_ = np.linalg.lstsq(K, X[:, nb].T, rcond=None)  # (d+1, nz)
        E = X[:, nb].T - K @ theta
        q0 = np.linalg.inv(K.T @ K)[0, 0]
        T.append(theta[0])
        Z.append(X[:, c] - theta[0])
        C.append(E.T @ np.conj(E) / (len(nb) - degree - 1) * (1 + q0))
    return np.array(Z).T, np.array(T).T, np.array(C)


def test_matches_plain_least_squares_per_line():
    rng = np.random.default_rng(0)
    N, P, lines = 64, 5, np.array([2, 3, 7, 11, 20])
    x = rng.standard_normal((3, N * P + 7))
    res = lpm_spectra(x, N, lines, P, degree=2, half_width=4)
    Z, T, C = _plain_lpm(x, N, lines, P, 2, 4)
    np.testing.assert_allclose(res.Z, Z, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(res.T, T, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(res.C, C, rtol=1e-10, atol=1e-16)
    assert res.dof == 2 * 4 - 3


def test_neighbours_near_dc_and_nyquist_take_the_other_side():
    idx, off = lpm_neighbours(np.array([1, 2, 31]), 4, 64 * 4 // 2 + 1, 5)
    assert idx.shape == (3, 10)
    assert np.all(idx % 4 != 0) and np.all(idx >= 1) and np.all(idx <= 127)
    assert list(off[0]) == [-3, -2, -1, 1, 2, 3, 5, 6, 7, 9]  # only 3 bins below bin 4
    assert list(off[2][-3:]) == [1, 2, 3]  # bins 125..127 above bin 124, then below
    with pytest.raises(CubliError, match="non-harmonic bins"):
        lpm_neighbours(np.array([1]), 2, 6, 5)


def test_removes_a_transient_and_leaves_the_periodic_spectrum():
    """A periodic signal plus a decaying, oscillating transient: the corrected spectrum is
    the periodic part's (its exact DFT), while the plain period mean is off by the
    transient."""
    N, P = 100, 6
    t = np.arange(N * P)
    lines = np.array([1, 2, 3, 5, 8])
    amp = np.array([1.0, 0.5, 0.8, 0.3, 0.6])
    ph = np.array([0.3, 1.0, -2.0, 0.5, 2.5])
    per = sum(a * np.cos(2 * np.pi * k * t / N + p) for k, a, p in zip(lines, amp, ph,
                                                                         strict=True))
    trans = 0.4 * np.exp(-t / 60.0) * np.cos(2 * np.pi * t / 300.0)
    res = lpm_spectra((per + trans)[None], N, lines, P)
    exact = amp * np.exp(1j * ph)
    err_lpm = np.abs(res.Z[0] - exact)
    err_mean = np.abs(np.fft.rfft(per + trans)[lines * P] * 2 / (N * P) - exact)
    assert np.all(err_mean > 2e-3)
    # the transient resonates near the lowest line (bin 2 of the record): a quadratic over
    # +-5 bins follows it only roughly there; further up it is removed to 1 % or better
    assert err_lpm[0] < 0.3 * err_mean[0], (err_lpm, err_mean)
    assert np.all(err_lpm[1:] < 0.01 * err_mean[1:]), (err_lpm, err_mean)


def test_noise_covariance_unbiased_with_its_degrees_of_freedom():
    """White noise only: over 2000 independent records (the signal axis), the mean of
    C_ii equals the scatter of the corrected spectrum, and C_ii scatters like a complex
    sample variance of dof degrees of freedom (var/mean^2 = 1/dof)."""
    rng = np.random.default_rng(1)
    N, P, lines = 40, 5, np.array([1, 2, 5, 9])
    runs = [lpm_spectra(rng.standard_normal((1, N * P)), N, lines, P) for _ in range(2000)]
    c = np.array([r.C[:, 0, 0].real for r in runs])  # (2000, F)
    Z = np.array([r.Z[0] for r in runs])
    emp = np.var(Z, axis=0)
    np.testing.assert_allclose(c.mean(0) / emp, 1.0, atol=0.08)
    rel_var = c.var(0) / c.mean(0) ** 2
    np.testing.assert_allclose(rel_var * runs[0].dof, 1.0, atol=0.15)
    # the transient term's noise variance is q0 times the bin variance
    T = np.array([r.T[0] for r in runs])
    Tv = np.array([r.T_var[0] for r in runs])
    np.testing.assert_allclose(np.var(T, axis=0) / Tv.mean(0), 1.0, atol=0.1)


def test_transient_check_no_false_alarm_on_noise_and_flags_a_transient():
    rng = np.random.default_rng(2)
    N, P, lines = 50, 7, np.arange(1, 20)
    t = np.arange(N * P)
    quiet, loud = [], []
    for _ in range(4):
        x = rng.standard_normal((2, N * P))
        quiet.append(lpm_spectra(x, N, lines, P))
        y = x + np.array([[0.0], [3.0]]) * np.exp(-t / 40.0)
        loud.append(lpm_spectra(y, N, lines, P))
    a = transient_summary(quiet, ("a", "b"), "lpm", P, 0)
    b = transient_summary(loud, ("a", "b"), "lpm", P, 0)
    assert not a["signals"]["a"]["significant"] and not a["signals"]["b"]["significant"]
    assert not b["signals"]["a"]["significant"] and b["signals"]["b"]["significant"]
    assert b["noise_dof"] == 4 * quiet[0].dof and b["removed"]


def _design(R=3, P=4, Pt=0, N=100, seed=1):
    lines = np.arange(1, 21)
    rng = np.random.default_rng(seed)
    return Design(fs=FS, samples_per_period=N, periods=P, transient_periods=Pt, lines=lines,
                  amplitudes=np.full(lines.size, 0.1),
                  phases=rng.uniform(0, 2 * np.pi, (R, lines.size)), seed=seed)


def _closed_loop(design, seed=0, noise=0.0):
    """Plain ZOH loop started at rest: x+ = A x + B (u + w), u = r - K x."""
    rng = np.random.default_rng(seed)
    dm = edge.discretize(edge.NOMINAL, FS, 0.0)
    K = edge.lqr_edge(edge.NOMINAL, FS).K
    out = []
    for i in range(design.realizations):
        r = design.r_full(i)
        x = np.zeros(3)
        Y, U = np.zeros((r.size, 3)), np.zeros(r.size)
        for k in range(r.size):
            Y[k] = x + noise * np.array([1e-3, 1e-2, 0.1]) * rng.standard_normal(3)
            U[k] = r[k] - Y[k] @ K
            x = dm.A_d @ x + dm.B_d * (U[k] + noise * 0.05 * rng.standard_normal())
        out.append({"r": r, "u": U, "theta_h": Y[:, 0], "omega_h": Y[:, 1],
                    "omega_w": Y[:, 2]})
    return out


def test_closed_loop_started_at_rest_without_transient_periods():
    """No transient period: the period means hold the start-up transient; the LPM's G is
    the sampled-data model to within 0.2 % where the plain estimate is off by more."""
    d = _design(Pt=0)
    reals = _closed_loop(d)
    G0 = edge.frf_sampled(edge.NOMINAL, d.lines * FS / d.samples_per_period, FS)
    lpm = estimate_frf(d, reals)
    skip = estimate_frf(d, reals, transient="skip")
    e_lpm = np.abs(lpm.G[:, 0] / G0 - 1)
    e_skip = np.abs(skip.G[:, 0] / G0 - 1)
    assert np.max(e_lpm) < 2e-3, np.max(e_lpm)
    assert np.max(e_skip) > 5 * np.max(e_lpm)
    rec = lpm.quality["transient_removal"]
    assert rec["method"] == "lpm" and rec["removed"] and rec["periods"] == 4
    assert all(v["significant"] for v in rec["signals"].values())
    chk = skip.quality["transient_removal"]
    assert chk["method"] == "skip" and not chk["removed"]
    assert any("residual transient" in w for w in skip.quality["warnings"])
    assert lpm.periods == 4 and noise_dof(lpm) == 3 * rec["dof"]
    assert noise_dof(skip) == 3 * 3


def test_transient_periods_are_used_and_the_check_is_quiet_after_them():
    d = _design(Pt=2, P=3)
    reals = _closed_loop(d, seed=3, noise=1.0)
    lpm = estimate_frf(d, reals)
    skip = estimate_frf(d, reals, transient="skip")
    assert lpm.periods == 5 and skip.periods == 3
    assert lpm.quality["transient_removal"]["signals"]["omega_w"]["significant"]
    assert not any(v["significant"]
                   for v in skip.quality["transient_removal"]["signals"].values())
    assert not any("residual transient" in w for w in skip.quality.get("warnings", []))


def test_refusals():
    d = _design(P=1, Pt=0)
    with pytest.raises(CubliError, match="at least 2 periods"):
        estimate_frf(d, _closed_loop(d))
    with pytest.raises(CubliError, match="--transient: unknown"):
        estimate_frf(_design(), _closed_loop(_design()), transient="window")
