"""The robust MIMO FRF estimator (cubli_sysid.frf.mimo) against a loop-by-loop
implementation, the single-input estimator and closed-loop Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from cubli_sysid.errors import CubliError
from cubli_sysid.frf.estimator import frf_from_spectra
from cubli_sysid.frf.mimo import dft_matrix, mimo_frf_from_spectra, mimo_summary


def loop_by_loop(Z: np.ndarray, Rk: np.ndarray) -> dict:
    """The estimator written out line by line, realization by realization, element by
    element, from the formulas of the module docstring. Z (R, E, P, nz, F), Rk (R, E, nu, F)."""
    R, E, P, nz, F = Z.shape
    nu = E
    ny = nz - nu
    n = ny * nu
    W = np.array([[np.exp(2j * np.pi * i * e / E) for e in range(E)] for i in range(nu)])
    out = {k: [] for k in ("G", "cov_n", "cov_t", "U_R", "Y_R", "G_r")}
    for k in range(F):
        a = np.array([np.sqrt(np.mean([abs(Rk[r, e, i, k]) ** 2 for r in range(R)
                                       for e in range(E)])) for i in range(nu)])
        Rbar = np.diag(a) @ W
        Zm, Q, C = [], [], []
        for r in range(R):
            zm = np.zeros((nz, E), complex)
            for e in range(E):
                zm[:, e] = sum(Z[r, e, p, :, k] for p in range(P)) / P
            Zm.append(zm)
            Rr = np.array([[Rk[r, e, i, k] for e in range(E)] for i in range(nu)])
            Q.append(np.linalg.inv(Rr) @ Rbar)
            Ce = []
            for e in range(E):
                c = np.zeros((nz, nz), complex)
                for p in range(P):
                    d = Z[r, e, p, :, k] - zm[:, e]
                    c += np.outer(d, d.conj())
                Ce.append(c / (P * (P - 1)))
            C.append(Ce)
        Zal = [Zm[r] @ Q[r] for r in range(R)]
        ZR = sum(Zal) / R
        U_R, Y_R = ZR[:nu], ZR[nu:]
        Ui = np.linalg.inv(U_R)
        G = Y_R @ Ui
        M = np.hstack([-G, np.eye(ny)])
        cov_t = np.zeros((n, n), complex)
        for r in range(R):
            dG = M @ (Zal[r] - ZR) @ Ui
            v = np.array([dG[i, j] for j in range(nu) for i in range(ny)])
            cov_t += np.outer(v, v.conj()) / (R * (R - 1))
        cov_n = np.zeros((n, n), complex)
        for r in range(R):
            H = Q[r] @ Ui
            for e in range(E):
                B = np.zeros((n, nz), complex)
                for j in range(nu):
                    for i in range(ny):
                        B[i + ny * j] = H[e, j] * M[i]
                cov_n += B @ C[r][e] @ B.conj().T / R**2
        out["G"].append(G)
        out["cov_t"].append(cov_t)
        out["cov_n"].append(cov_n)
        out["U_R"].append(U_R)
        out["Y_R"].append(Y_R)
        out["G_r"].append([Zm[r][nu:] @ np.linalg.inv(Zm[r][:nu]) for r in range(R)])
    return {k: np.array(v) for k, v in out.items()}


def closed_loop_spectra(rng: np.random.Generator, R: int = 4, P: int = 5, F: int = 6,
                        nu: int = 3, ny: int = 2, noise: float = 0.05,
                        G0: np.ndarray | None = None, K: np.ndarray | None = None,
                        phases: np.ndarray | None = None):
    """Spectra of an orthogonal experiment on ``y = G0 u + n`` under ``u = r - K y``.

    Returns Z (R, E, P, nu + ny, F), the reference spectra (R, E, nu, F), G0 (F, ny, nu).
    """
    if G0 is None:
        G0 = rng.standard_normal((F, ny, nu)) + 1j * rng.standard_normal((F, ny, nu))
    if K is None:
        K = 0.5 * (rng.standard_normal((F, nu, ny)) + 1j * rng.standard_normal((F, nu, ny)))
    S = np.linalg.inv(np.eye(nu) + K @ G0)
    if phases is None:
        phases = rng.uniform(0, 2 * np.pi, (R, F, nu))
    Rk = np.exp(1j * phases)[..., None] * dft_matrix(nu)[None, None]  # (R, F, nu, E)
    Z = np.zeros((R, nu, P, nu + ny, F), complex)
    for r in range(R):
        for e in range(nu):
            n = noise * (rng.standard_normal((P, F, ny)) + 1j * rng.standard_normal((P, F, ny)))
            U = (S[None] @ (Rk[r, :, :, e][None, :, :, None] - K[None] @ n[..., None]))[..., 0]
            Y = (G0[None] @ U[..., None])[..., 0] + n
            Z[r, e, :, :nu] = np.swapaxes(U, 1, 2)
            Z[r, e, :, nu:] = np.swapaxes(Y, 1, 2)
    return Z, np.transpose(Rk, (0, 3, 2, 1)), G0


IN3, OUT2 = ("u1", "u2", "u3"), ("y1", "y2")


def test_vectorised_estimator_equals_loop_by_loop():
    rng = np.random.default_rng(3)
    Z, Rk, _ = closed_loop_spectra(rng, R=3, P=4, F=5)
    Rk = Rk * (1 + 0.2 * rng.standard_normal(Rk.shape))  # a reference that is not ideal
    frf = mimo_frf_from_spectra(Z, 50.0, 100, np.arange(2, 7), IN3, OUT2, reference=Rk)
    ref = loop_by_loop(Z, Rk)
    scale = np.abs(ref["G"]).max()
    np.testing.assert_allclose(np.transpose(frf.G, (2, 0, 1)), ref["G"], atol=1e-12 * scale)
    for got, want in ((frf.cov_noise, ref["cov_n"]), (frf.cov_total, ref["cov_t"])):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    np.testing.assert_allclose(np.transpose(frf.U_R, (2, 0, 1)), ref["U_R"], atol=1e-13)
    np.testing.assert_allclose(np.transpose(frf.Y_R, (2, 0, 1)), ref["Y_R"], atol=1e-12)
    np.testing.assert_allclose(np.transpose(frf.G_realizations, (3, 0, 1, 2)), ref["G_r"],
                               atol=1e-12 * scale)
    # variances are the diagonals, in the column-major vec order of FRFData.vec
    np.testing.assert_allclose(frf.vec("var_noise").T,
                               np.real(np.diagonal(ref["cov_n"], axis1=1, axis2=2)), rtol=1e-12)
    assert frf.vec_labels[1] == "y2/u1" and frf.vec_index(1, 2) == 5


def test_one_input_is_the_single_input_estimator():
    """nu = 1: the estimator is eqs. (26)-(30) of the edge (frf_from_spectra) exactly."""
    rng = np.random.default_rng(4)
    Z, Rk, _ = closed_loop_spectra(rng, R=4, P=3, F=7, nu=1, ny=3)
    frf = mimo_frf_from_spectra(Z, 50.0, 500, np.arange(1, 8), ("u",), ("a", "b", "c"),
                                reference=Rk)
    Zal = Z[:, 0] * np.exp(-1j * np.angle(Rk[:, 0, 0]))[:, None, None, :]
    siso = frf_from_spectra(Zal, 50.0, 500, np.arange(1, 8), ("a", "b", "c"), input="u")
    for k in ("G", "var_noise", "var_total", "cov_noise", "cov_total", "U_R", "Y_R",
              "G_realizations", "spectra_cov_noise", "spectra_cov_total"):
        a, b = getattr(frf, k), getattr(siso, k)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max(), err_msg=k)


def test_noise_free_gives_the_system_and_is_alignment_invariant():
    rng = np.random.default_rng(5)
    Z, Rk, G0 = closed_loop_spectra(rng, noise=0.0)
    Z[:, :, 1] += 0  # keep P copies identical: no noise at all
    with np.errstate(invalid="ignore", divide="ignore"):
        a = mimo_frf_from_spectra(Z, 50.0, 100, np.arange(1, 7), IN3, OUT2, reference=Rk)
        b = mimo_frf_from_spectra(Z, 50.0, 100, np.arange(1, 7), IN3, OUT2)  # measured inputs
    np.testing.assert_allclose(np.transpose(a.G, (2, 0, 1)), G0, atol=1e-12)
    np.testing.assert_allclose(b.G, a.G, atol=1e-12)
    assert np.max(a.quality["cond_U"]) < 1e3


def test_singular_and_ill_conditioned_inputs():
    rng = np.random.default_rng(6)
    Z, Rk, _ = closed_loop_spectra(rng)
    bad = Z.copy()
    bad[:, 2, :, :3, 4] = bad[:, 1, :, :3, 4]  # experiments 1 and 2 equal at line 4
    with pytest.raises(CubliError, match=r"singular at 0\.5 Hz"):
        mimo_frf_from_spectra(bad, 10.0, 100, np.arange(1, 7), IN3, OUT2)
    weak = Z.copy()
    weak[:, :, :, 2, 3] *= 1e-3  # input 3 barely moves at line 3
    frf = mimo_frf_from_spectra(weak, 10.0, 100, np.arange(1, 7), IN3, OUT2)
    assert any("ill conditioned at 1 line(s)" in w and "0.4 Hz" in w
               for w in frf.quality["warnings"])
    assert frf.quality["cond_U"][3] > 100 > max(frf.quality["cond_U"][:3])
    with pytest.raises(CubliError, match="nu experiments"):
        mimo_frf_from_spectra(Z[:, :2], 10.0, 100, np.arange(1, 7), IN3, OUT2)
    with pytest.raises(CubliError, match="2 periods"):
        mimo_frf_from_spectra(Z[:, :, :1], 10.0, 100, np.arange(1, 7), IN3, OUT2)
    s = mimo_summary(frf)
    assert set(s["inputs"]) == set(IN3) and "y1/u3" in s["outputs"]


def test_closed_loop_monte_carlo_of_the_covariances():
    """400 closed-loop experiments (R = 4): |G - G0|^2 / var_total follows F(2, 6), the
    noise covariance matches the scatter of G, off-diagonal terms (correlations) included."""
    rng = np.random.default_rng(7)
    F, ny, nu = 4, 2, 3
    G0 = rng.standard_normal((F, ny, nu)) + 1j * rng.standard_normal((F, ny, nu))
    K = 2 * (rng.standard_normal((F, nu, ny)) + 1j * rng.standard_normal((F, nu, ny)))
    runs = 400
    G, vt, cn = [], [], []
    for _ in range(runs):
        Z, Rk, _ = closed_loop_spectra(rng, F=F, G0=G0, K=K)
        f = mimo_frf_from_spectra(Z, 50.0, 100, np.arange(1, F + 1), IN3, OUT2, reference=Rk)
        G.append(f.vec("G"))
        vt.append(f.vec("var_total"))
        cn.append(f.cov_noise)
    G, vt, cn = np.array(G), np.array(vt), np.array(cn)  # (runs, n, F), ..., (runs, F, n, n)
    g0 = np.swapaxes(G0, 1, 2).reshape(F, -1).T  # (n, F) column-major vec
    z = (np.abs(G - g0) ** 2 / vt).ravel()
    law = stats.f(2, 6)
    assert np.median(z) == pytest.approx(law.median(), rel=0.08)  # 0.78
    assert np.mean(z) == pytest.approx(law.mean(), rel=0.12)  # 1.5
    assert stats.kstest(z[::7], law.cdf).pvalue > 1e-3
    dG = G - g0
    emp = np.einsum("mif,mjf->fij", dG, np.conj(dG)) / runs  # (F, n, n)
    pred = cn.mean(axis=0)
    ratio = np.real(np.diagonal(emp, axis1=1, axis2=2)) / np.real(
        np.diagonal(pred, axis1=1, axis2=2))
    assert np.all(np.abs(ratio - 1) < 0.25)  # each element and line: 400 runs
    assert abs(np.mean(ratio) - 1) < 0.05
    d_e = np.sqrt(np.real(np.diagonal(emp, axis1=1, axis2=2)))
    d_p = np.sqrt(np.real(np.diagonal(pred, axis1=1, axis2=2)))
    corr_e = emp / (d_e[:, :, None] * d_e[:, None, :])
    corr_p = pred / (d_p[:, :, None] * d_p[:, None, :])
    big = np.abs(corr_p) > 0.3
    assert big.sum() > 3 * F  # there are strong cross correlations to check
    np.testing.assert_allclose(corr_e[big], corr_p[big], atol=0.1)
