"""The rank-one input-referred distortion weighting (``fit --distortion rank1``).

Checked against loops over the lines (the weighting covariance, the distortion variance
and its smoothing), central differences (the Jacobian, the cost's gradient at the
estimate), simulation (the closed form of the cost's mean and spread for equal lines, the
recovered distortion variance and the plug-in expected cost on synthetic spectra with a
known input-referred disturbance) and the command line (refused combinations).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.special

from cubli_sysid import edge
from cubli_sysid.errors import CubliError
from cubli_sysid.fit.distortion import (
    DistortionVariance,
    RankOneSMLProblem,
    distortion_for_fit,
    distortion_variance,
    rank_one_cost_closed_form,
    resolve_distortion,
)
from cubli_sysid.fit.estimator import fit_frf
from cubli_sysid.fit.sml import SpectraModel, sml_cost_closed_form
from cubli_sysid.fit.weighting import make_weighting
from cubli_sysid.frf.estimator import frf_from_spectra
from cubli_sysid.io.fit_json import read_fit_json
from cubli_sysid.io.frf_file import write_frf

TRUE = edge.NOMINAL.replace(C_w=0.07e-3, Theta=5.8e-3, Theta_w=0.52e-3, l_h=0.08)
FREE = ("C_w", "Theta", "Theta_w", "l_h")
FS = 50.0
LINES = np.arange(1, 51)
F_HZ = LINES * FS / 500


def s_true(f: np.ndarray) -> np.ndarray:
    """The synthetic input-referred distortion variance (relative to |U_R|^2 = 1)."""
    return 4e-3 * (f / 0.1) ** -0.7


def synthetic(seed: int, R: int = 4, P: int = 8, rel: float = 0.02, u_noise: float = 0.03,
              dist: bool = True, T=0.0):
    """Period spectra of the exact model with input and output noise (independent over
    periods) and an input-referred disturbance ``d`` of variance :func:`s_true`, constant
    over the periods of a realization and new in each (the equation error gains ``G d``);
    the input responds to it with the closed-loop ``T`` (``U = 1 + nu + T d``)."""
    rng = np.random.default_rng(seed)
    G = edge.frf_sampled(TRUE, F_HZ, FS)  # (3, F)
    F = F_HZ.size

    def cn(*shape):
        return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2)

    d = np.sqrt(s_true(F_HZ)) * cn(R, 1, F) if dist else np.zeros((R, 1, F))
    nu = u_noise * cn(R, P, F)
    U = 1.0 + nu + np.asarray(T) * d
    Y = G[None, None] * (U + d)[:, :, None] + rel * np.abs(G)[None, None] * cn(R, P, 3, F)
    Z = np.concatenate([U[:, :, None], Y], axis=2)
    return frf_from_spectra(Z, FS, 500, LINES, edge.OUTPUTS)


@pytest.fixture(scope="module")
def frf():
    return synthetic(1)


P0 = TRUE.replace(C_w=0.08e-3, l_h=0.082)  # a preliminary estimate off the truth


def _dist(s, T):
    G0 = edge.frf_sampled(P0, F_HZ, FS)
    z = np.zeros(50)
    return DistortionVariance(s=np.asarray(s, float), T=np.asarray(T, complex), G0=G0,
                              t_raw=z, noise_along_g=z + 1, dof_total=3, dof_noise=28)


def _problem(frf, dist):
    w = make_weighting(frf, [0, 1, 2], "noise")
    return RankOneSMLProblem(frf, [0, 1, 2], [0, 1, 2], w, TRUE, FREE, dist)


T_TEST = -1.5 + 0.3j + (0.8 + 0.5j) * F_HZ / 5  # a smooth closed-loop response


def test_weighting_covariance_matches_a_loop_over_lines(frf):
    """C_k = M (C_Z + s_k z z^H) M^H / |U_R|^2 per line, z = [T_k; G_0 (1 + T_k)] (the
    distortion's spectra direction), and its derivative."""
    s = s_true(frf.f)
    prob = _problem(frf, _dist(s, T_TEST))
    Gv = prob.model(TRUE)
    G0 = edge.frf_sampled(P0, frf.f, FS)
    got = prob.covariance(Gv)
    for k in range(frf.f.size):
        g = Gv[:, k]
        M = np.hstack([-g[:, None], np.eye(3)])
        z = np.concatenate([[T_TEST[k]], G0[:, k] * (1 + T_TEST[k])])
        Cz = frf.spectra_cov_noise[k, 0] + s[k] * abs(frf.U_R[0, 0, k]) ** 2 * np.outer(
            z, z.conj())
        want = M @ Cz @ M.conj().T / abs(frf.U_R[0, 0, k]) ** 2
        np.testing.assert_allclose(got[k], want, rtol=1e-10, atol=0)
    rng = np.random.default_rng(2)
    dG = rng.standard_normal((2, 3, frf.f.size)) + 1j * rng.standard_normal((2, 3, frf.f.size))
    h = 1e-7 * np.max(np.abs(Gv))
    for i in range(2):
        num = (prob.covariance(Gv + h * dG[i]) - prob.covariance(Gv - h * dG[i])) / (2 * h)
        np.testing.assert_allclose(prob.covariance_derivative(Gv, dG)[i], num, rtol=1e-6,
                                   atol=1e-8 * np.max(np.abs(num)))


def test_distortion_variance_matches_a_loop_over_lines(frf):
    """Per line: the noise-GLS direction w, t = w^H C_t w, the noise part (d/(d-p+1))^2/a;
    the cubic least-squares fit of log t (log-bias of R - 1 = 3 dof removed, the
    exponential's bias at the leverage) and of T (weighted) by hand."""
    sm = SpectraModel.from_frf(frf, [0, 1, 2])
    Gv = _problem(frf, _dist(np.zeros(50), np.zeros(50))).model(TRUE)
    Cn, Ct = sm.cov(Gv, "noise"), sm.cov(Gv, "total")
    d = 4 * 7
    dv = distortion_for_fit(frf, [0, 1, 2], _problem(frf, _dist(np.zeros(50), np.zeros(50))),
                            TRUE)
    assert dv.dof_noise == d and dv.dof_total == 3
    t, noise, cross, var_u = (np.zeros(50) for _ in range(4))
    cross = cross + 0j
    for k in range(50):
        g = Gv[:, k]
        a = np.real(g.conj() @ np.linalg.inv(Cn[k]) @ g)
        w = np.linalg.inv(Cn[k]) @ g / a
        t[k] = np.real(w.conj() @ Ct[k] @ w)
        noise[k] = (d / (d - 2)) ** 2 / a
        q = w.conj() @ np.hstack([-g[:, None], np.eye(3)])  # Z -> w^H e
        u2 = abs(frf.U_R[0, 0, k]) ** 2
        D = frf.spectra_cov_total[k, 0] - frf.spectra_cov_noise[k, 0]
        cross[k] = D[0] @ q.conj() / u2
        var_u[k] = frf.spectra_cov_total[k, 0][0, 0].real / u2
    np.testing.assert_allclose(dv.t_raw, t, rtol=1e-10)
    np.testing.assert_allclose(dv.noise_along_g, noise, rtol=1e-10)
    x = np.log(frf.f)
    V = np.vander(x, 4)
    bias = scipy.special.digamma(3) - np.log(3)  # -0.176
    c = np.linalg.lstsq(V, np.log(t) - bias, rcond=None)[0]
    lev = np.einsum("ki,ij,kj->k", V, np.linalg.inv(V.T @ V), V)
    t_s = np.exp(V @ c - 0.5 * lev * scipy.special.polygamma(1, 3))
    s = np.clip(t_s - noise, 0, None)
    np.testing.assert_allclose(dv.s, s, rtol=1e-8)
    # the precision of T from smoothed quantities: var U smoothed as t
    cu = np.linalg.lstsq(V, np.log(var_u) - bias, rcond=None)[0]
    var_u_s = np.exp(V @ cu - 0.5 * lev * scipy.special.polygamma(1, 3))
    wt = s**2 / (var_u_s * t_s)
    cT = np.linalg.lstsq(V * np.sqrt(wt)[:, None], cross / s * np.sqrt(wt), rcond=None)[0]
    np.testing.assert_allclose(dv.T, V @ cT, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(dv.G0, Gv, rtol=1e-12)


def test_distortion_variance_recovers_the_simulated_disturbance():
    """40 synthetic experiments with a known input-referred disturbance: the mean of the
    smoothed s_k within 3 standard errors (plus 2 %) of the truth (the variance of the
    disturbance's mean over R = 4 realizations) at every line, within 3 % on average;
    without the disturbance s_k stays near 0."""
    s_hat, s0, T_hat = [], [], []
    for seed in range(40):
        for dist, out in ((True, s_hat), (False, s0)):
            f = synthetic(100 + seed, dist=dist)
            Gv = edge.frf_sampled(TRUE, f.f, FS)
            dv = distortion_variance(f.spectra_cov_noise[:, 0], f.spectra_cov_total[:, 0],
                                     f.U_R[0, 0], Gv, f.f, 3, 28)
            out.append(dv.s)
            if dist:
                T_hat.append(dv.T)
    r = np.array(s_hat) / (s_true(F_HZ) / 4)
    se = r.std(axis=0, ddof=1) / np.sqrt(r.shape[0])
    assert np.all(np.abs(r.mean(0) - 1) < 3 * se + 0.02), (r.mean(0), se)
    assert abs(np.mean(r) - 1) < 0.03, np.mean(r)
    assert np.median(np.mean(s0, axis=0) / (s_true(F_HZ) / 4)) < 0.05
    # the synthetic input does not respond to the disturbance: T = 0
    assert np.max(np.abs(np.mean(T_hat, axis=0))) < 0.05


def test_distortion_variance_recovers_a_known_loop_response():
    """60 synthetic experiments whose input responds to the disturbance with a known smooth
    T_k != 0 (U = 1 + nu + T d): the mean smoothed T_k within 4 standard errors (plus 0.03)
    of the truth at every line and its magnitude within 5 % on average (weighting the
    smoothing by each line's own 3-dof input variance shrinks it by about 30 %)."""
    T_hat = []
    for seed in range(60):
        f = synthetic(500 + seed, T=T_TEST)
        Gv = edge.frf_sampled(TRUE, f.f, FS)
        T_hat.append(distortion_variance(f.spectra_cov_noise[:, 0], f.spectra_cov_total[:, 0],
                                         f.U_R[0, 0], Gv, f.f, 3, 28).T)
    T_hat = np.array(T_hat)
    err = np.abs(T_hat.mean(0) - T_TEST)
    se = np.sqrt(T_hat.real.var(0, ddof=1) + T_hat.imag.var(0, ddof=1)) / np.sqrt(60)
    assert np.all(err < 4 * se + 0.03), (err, se)
    ratio = np.abs(T_hat.mean(0)) / np.abs(T_TEST)
    assert abs(np.mean(ratio) - 1) < 0.05, ratio


def test_jacobian_and_cost_gradient_match_finite_differences(frf):
    prob = _problem(frf, _dist(s_true(frf.f), T_TEST))
    x0 = prob.x_of(prob.start) + np.array([0.1, -0.05, 0.05, 0.02])
    J = prob.jac(x0)
    h = 1e-6
    Jn = np.stack([(prob.residual(x0 + h * e) - prob.residual(x0 - h * e)) / (2 * h)
                   for e in np.eye(4)], axis=1)
    assert np.max(np.abs(J - Jn)) < 1e-5 * np.max(np.abs(J))
    # the fit's estimate is a stationary point of its own cost (s_k as the fit holds it)
    res = fit_frf(frf, distortion="rank1", n_starts=1)
    d0 = res.distortion
    sml = fit_frf(frf, n_starts=1)  # the preliminary estimate where s and T were taken
    dist = DistortionVariance(
        s=np.array(d0["s"]), T=np.array(d0["T_re"]) + 1j * np.array(d0["T_im"]),
        G0=sml.G_model, t_raw=np.zeros(50), noise_along_g=np.ones(50), dof_total=3,
        dof_noise=28)
    p = _problem(frf, dist)

    def V(x):
        return float(np.sum(p.residual(x) ** 2))

    x = p.x_of(res.params)
    assert V(x) == pytest.approx(res.cost, rel=1e-9)
    grad = [(V(x + h * e) - V(x - h * e)) / (2 * h) for e in np.eye(4)]
    curv = [(V(x + h * e) - 2 * V(x) + V(x - h * e)) / h**2 for e in np.eye(4)]
    assert np.all(np.abs(grad) < 1e-4 * np.abs(curv) + 1e-6), (grad, curv)


@pytest.mark.parametrize("rho", [0.0, 0.8, 8.0])
def test_closed_form_for_equal_lines_against_simulation(rho):
    """W = (N_hat + s g g^H)^-1, d N_hat ~ CW(d, I), e ~ CN(0, I + rho e1 e1^H) independent
    of W, the linearised weighted least-squares fit of n parameters: 1600 simulated costs
    against rank_one_cost_closed_form (mean of both parts, variance, mean of Var(V | W));
    rho = 0 is the plain SML closed form."""
    rng = np.random.default_rng(11)
    F, p, d, n, draws, chunk = 60, 3, 12, 3, 1600, 200
    J = rng.standard_normal((F, p, n)) + 1j * rng.standard_normal((F, p, n))
    Sigma_root = np.diag([np.sqrt(1 + rho), 1.0, 1.0])
    tot, red, given = [], [], []
    for _ in range(draws // chunk):
        X = rng.standard_normal((chunk, F, d, p)) + 1j * rng.standard_normal((chunk, F, d, p))
        N = np.einsum("bfki,bfkj->bfij", np.conj(X), X) / (2 * d)
        N[:, :, 0, 0] += rho
        W = np.linalg.inv(N)
        e = (rng.standard_normal((chunk, F, p)) + 1j * rng.standard_normal((chunk, F, p))) \
            / np.sqrt(2) @ Sigma_root
        H = np.real(np.einsum("fia,bfij,fjc->bac", np.conj(J), W, J))
        g = np.real(np.einsum("fia,bfij,bfj->ba", np.conj(J), W, e))
        tot.append(np.real(np.einsum("bfi,bfij,bfj->b", np.conj(e), W, e)))
        red.append(np.einsum("ba,ba->b", g, np.linalg.solve(H, g[..., None])[..., 0]))
        WS = W @ (Sigma_root @ Sigma_root)
        given.append(np.sum(np.real(np.einsum("bfij,bfji->bf", WS, WS)), axis=1))
    tot, red = np.concatenate(tot), np.concatenate(red)
    V = tot - red
    cf = rank_one_cost_closed_form(J, p, d, rho)

    def se(x):
        return x.std() / np.sqrt(x.size)

    assert tot.mean() == pytest.approx(cf["mean"] + cf["reduction"], abs=4 * se(tot))
    assert red.mean() == pytest.approx(cf["reduction"], abs=4 * se(red) + 0.05)
    assert V.mean() == pytest.approx(cf["mean"], abs=4 * se(V))
    assert V.var() == pytest.approx(cf["var"], rel=0.12)
    assert np.mean(np.concatenate(given)) == pytest.approx(cf["var_given_weights"], rel=0.03)
    if rho == 0:
        plain = sml_cost_closed_form(F, p, d, n)
        assert cf["mean"] == pytest.approx(plain["mean"], rel=1e-12)
        assert cf["var"] == pytest.approx(plain["var"], rel=1e-12)
        assert cf["var_given_weights"] == pytest.approx(plain["var_given_weights"], rel=1e-12)


def test_fit_on_synthetic_spectra_cost_matches_its_expectation():
    """30 synthetic experiments with the input-referred disturbance: the mean rank-one
    cost within 4 standard errors of the mean plug-in expectation and of the spread the
    fit reports; the estimates within 0.5 std of the truth."""
    runs = [fit_frf(synthetic(300 + s), distortion="rank1", n_starts=1,
                    uncertainty="lines") for s in range(30)]
    V = np.array([r.cost for r in runs])
    EV = np.array([r.expected_cost for r in runs])
    assert V.mean() == pytest.approx(EV.mean(), abs=4 * V.std() / np.sqrt(V.size))
    assert V.std() == pytest.approx(np.mean([r.cost_std for r in runs]), rel=0.35)
    assert all("rank-one" in r.weighting.description for r in runs)
    for name in FREE:
        est = np.array([getattr(r.params, name) for r in runs])
        assert abs(est.mean() - getattr(TRUE, name)) < 0.5 * est.std(ddof=1), name


def test_refused_combinations(frf):
    assert resolve_distortion("none", frf, "paper", "total") == "none"
    assert resolve_distortion("rank1", frf, "sml", "noise") == "rank1"
    with pytest.raises(CubliError, match="--distortion: unknown"):
        resolve_distortion("auto", frf, "sml", "noise")
    for args, match in ((("paper", "noise"), "--cost sml"), (("sml", "total"), "--weight noise")):
        with pytest.raises(CubliError, match=match):
            resolve_distortion("rank1", frf, *args)
    with pytest.raises(CubliError, match="--distortion: unknown"):
        resolve_distortion("rank2", frf, "sml", "noise")
    few = synthetic(6, R=3)
    with pytest.raises(CubliError, match="R >= 4"):
        resolve_distortion("rank1", few, "sml", "noise")


def test_cli_distortion_option(cli, frf, tmp_path):
    path = tmp_path / "frf.h5"
    write_frf(path, frf)
    r = cli("fit", path, "-o", tmp_path / "r1.json", "--starts", "1", "--distortion", "rank1")
    assert r.code == 0, r.stderr
    assert "rank-one input-referred distortion" in r.stdout
    doc = read_fit_json(tmp_path / "r1.json")
    assert doc["distortion"]["model"] == "rank1" and len(doc["distortion"]["s"]) == 50
    assert doc["settings"]["distortion"] == "rank1"
    # the weighting as coded, and both stages: the plain SML fit's starts and the refit
    assert "s_k v v^H, v = G_0 + (G_0 - G) T_k" in doc["weight"], doc["weight"]
    assert [s["stage"] for s in doc["starts"]] == ["sample ML"] * 2 + ["rank-one refit"]
    assert doc["message"].startswith("rank-one refit from the sample ML optimum: converged")
    assert "sample ML fit: best of 2 start(s), 2 converged" in doc["message"], doc["message"]
    for extra, match in (
            (["--distortion", "rank1", "--cost", "paper"], "--distortion rank1: it weights"),
            (["--distortion", "rank1", "--outputs", "omega_h"], "--weight noise"),
            (["--distortion", "rank1", "--weight", "total"], "--weight noise"),
            (["--distortion", "square"], "--distortion: unknown model")):
        r = cli("fit", path, "-o", tmp_path / "bad.json", "--starts", "1", *extra)
        assert r.code == 2, (extra, r.stdout, r.stderr)
        assert match in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not (tmp_path / "bad.json").exists()
