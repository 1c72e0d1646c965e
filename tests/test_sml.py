"""The sample maximum-likelihood cost (fit.sml) and the Cramer-Rao bound (fit.crb).

Checked against hand-written forms (the one-output errors-in-variables cost, the Kronecker
form of the covariance of vec(G), loops over lines), numerical derivatives, and
simulation (the closed forms of the cost's mean and spread for equal lines, the fit on
synthetic spectra with known covariances).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg

from cubli_sysid import edge
from cubli_sysid.errors import CubliError
from cubli_sysid.fit.crb import crb_from_covariance, crb_from_frf
from cubli_sysid.fit.estimator import fit_frf
from cubli_sysid.fit.sml import SMLProblem, SpectraModel, resolve_cost, sml_cost_closed_form
from cubli_sysid.fit.weighting import make_weighting
from cubli_sysid.frf.data import FRFData
from cubli_sysid.frf.estimator import frf_from_spectra
from cubli_sysid.io.fit_json import read_fit_json, write_fit_json

TRUE = edge.NOMINAL.replace(C_w=0.07e-3, Theta=5.8e-3, Theta_w=0.52e-3, l_h=0.08)
FS = 50.0
F_LINES = np.arange(1, 51)


def synthetic_frf(seed: int, R: int = 4, P: int = 3, rel: float = 0.03, u_noise: float = 0.05,
                  true=TRUE) -> FRFData:
    """Period spectra Z = [U; Y] of the exact model with errors-in-variables noise: U has
    noise of ``u_noise`` (relative), Y the propagated input noise (correlated with U's, as
    in a closed loop) plus independent output noise of ``rel`` of |G|."""
    rng = np.random.default_rng(seed)
    f = F_LINES * FS / 500
    G = edge.frf_sampled(true, f, FS)  # (3, F)
    F = f.size

    def cn(*shape):
        return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2)

    nu_ = u_noise * cn(R, P, F)  # input noise (U0 = 1)
    ny_ = rel * np.abs(G)[None, None] * cn(R, P, 3, F)
    U = 1.0 + nu_
    Y = G[None, None] * (1.0 + 0.5 * nu_[:, :, None]) + ny_
    Z = np.concatenate([U[:, :, None], Y], axis=2)
    return frf_from_spectra(Z, FS, 500, F_LINES, edge.OUTPUTS)


@pytest.fixture(scope="module")
def frf():
    return synthetic_frf(1)


def test_spectra_model_covariance_is_eq30_at_g_hat(frf):
    sm = SpectraModel.from_frf(frf, [0, 1, 2])
    Gv = frf.vec("G")
    np.testing.assert_allclose(sm.cov(Gv, "noise"), frf.cov_noise, rtol=1e-10, atol=0)
    np.testing.assert_allclose(sm.cov(Gv, "total"), frf.cov_total, rtol=1e-10, atol=0)
    sub = SpectraModel.from_frf(frf, [2])
    np.testing.assert_allclose(sub.cov(Gv[[2]], "noise"), frf.cov_noise[:, [2]][:, :, [2]],
                               rtol=1e-10)


def test_spectra_model_two_inputs_matches_kronecker_form():
    """nu = 2: cov vec(G) = A blockdiag_e(M C_e M^H) A^H with A = U^-T kron I, per line."""
    rng = np.random.default_rng(5)
    F, nu, ny = 4, 2, 2
    U = rng.standard_normal((nu, nu, F)) + 1j * rng.standard_normal((nu, nu, F))
    X = rng.standard_normal((F, nu, 6, nu + ny)) + 1j * rng.standard_normal((F, nu, 6, nu + ny))
    C = np.einsum("feki,fekj->feij", np.conj(X), X) / 6
    frf = FRFData(fs=FS, samples_per_period=10, realizations=4, periods=2,
                  outputs=("a", "b"), inputs=("u1", "u2"), lines=np.arange(1, F + 1),
                  f=np.arange(1, F + 1) * 5.0, G=np.zeros((ny, nu, F), complex),
                  var_total=np.ones((ny, nu, F)), var_noise=np.ones((ny, nu, F)),
                  cov_total=np.tile(np.eye(4), (F, 1, 1)) + 0j,
                  cov_noise=np.tile(np.eye(4), (F, 1, 1)) + 0j, U_R=U,
                  Y_R=np.zeros((ny, nu, F), complex), spectra_cov_noise=C,
                  spectra_cov_total=C)
    sm = SpectraModel.from_frf(frf, [0, 1, 2, 3])
    Gv = rng.standard_normal((4, F)) + 1j * rng.standard_normal((4, F))
    got = sm.cov(Gv, "noise")
    for k in range(F):
        G = Gv[:, k].reshape(nu, ny).T  # vec order: (o, j) at o + ny j
        M = np.hstack([-G, np.eye(ny)])
        blocks = [M @ C[k, e] @ M.conj().T for e in range(nu)]
        A = np.kron(np.linalg.inv(U[:, :, k]).T, np.eye(ny))
        want = A @ scipy.linalg.block_diag(*blocks) @ A.conj().T
        np.testing.assert_allclose(got[k], want, rtol=1e-10, atol=1e-12)
    # its derivative along a direction, against central differences
    dG = rng.standard_normal((1, 4, F)) + 1j * rng.standard_normal((1, 4, F))
    h = 1e-6
    num = (sm.cov(Gv + h * dG[0], "noise") - sm.cov(Gv - h * dG[0], "noise")) / (2 * h)
    np.testing.assert_allclose(sm.cov_derivative(Gv, dG, "noise")[0], num, rtol=1e-6,
                               atol=1e-9)


def test_one_output_cost_is_the_errors_in_variables_formula(frf):
    """V = sum |Y - G U|^2 / (s_YY + |G|^2 s_UU - 2 Re(s_YU conj G)), by hand."""
    for weight, C in (("noise", frf.spectra_cov_noise), ("total", frf.spectra_cov_total)):
        res = fit_frf(frf, outputs=["omega_h"], fixed={"Theta_w": TRUE.Theta_w},
                      weight=weight, cost="sml", n_starts=1)
        G = res.G_model[0]
        U, Y = frf.U_R[0, 0], frf.Y_R[1, 0]
        c = C[:, 0]
        var = (c[:, 2, 2].real + np.abs(G) ** 2 * c[:, 0, 0].real
               - 2 * np.real(c[:, 2, 0] * np.conj(G)))
        V = np.sum(np.abs(Y - G * U) ** 2 / var)
        assert res.cost == pytest.approx(V, rel=1e-9)
        assert res.cost_key == "sml"


def _problem(frf, rows, key, free=("C_w", "Theta", "Theta_w", "l_h")):
    w = make_weighting(frf, rows, key)
    return SMLProblem(frf, rows, rows, w, TRUE, free, key=key)


@pytest.mark.parametrize("rows,key", [([0, 1, 2], "noise"), ([1], "total"),
                                      ([0, 2], "total")])
def test_sml_jacobian_matches_finite_differences(frf, rows, key):
    prob = _problem(frf, rows, key)
    x0 = prob.x_of(prob.start) + np.array([0.1, -0.05, 0.05, 0.02])
    J = prob.jac(x0)
    h = 1e-6
    Jn = np.stack([(prob.residual(x0 + h * e) - prob.residual(x0 - h * e)) / (2 * h)
                   for e in np.eye(4)], axis=1)
    assert np.max(np.abs(J - Jn)) < 1e-5 * np.max(np.abs(J))


def test_sml_estimate_is_a_minimum_of_its_cost(frf):
    """Zero gradient of V_sml at the SML estimate; the paper's estimate costs more."""
    sml = fit_frf(frf, cost="sml", n_starts=1)
    paper = fit_frf(frf, cost="paper", n_starts=1)
    prob = _problem(frf, [0, 1, 2], "noise")

    def V(x):
        return float(np.sum(prob.residual(x) ** 2))

    x = prob.x_of(sml.params)
    h = 1e-5
    grad = [(V(x + h * e) - V(x - h * e)) / (2 * h) for e in np.eye(4)]
    curv = [(V(x + h * e) - 2 * V(x) + V(x - h * e)) / h**2 for e in np.eye(4)]
    assert np.all(np.abs(grad) < 1e-4 * np.abs(curv) + 1e-6), (grad, curv)
    assert V(x) == pytest.approx(sml.cost, rel=1e-9)
    assert V(prob.x_of(paper.params)) > V(x)


def test_closed_form_mean_and_spread_for_equal_lines_against_simulation():
    """The linearised SML at the estimate: weights W = C_hat^-1 with C_hat a complex
    sample covariance of d dof, errors e ~ CN(0, I) independent of it; V = sum e^H W e
    minus the weighted least-squares reduction over n parameters. 2000 simulated costs
    against sml_cost_closed_form: the mean of each part, the variance, and the mean of
    Var(V | C_hat)."""
    rng = np.random.default_rng(7)
    F, p, d, n, draws, chunk = 100, 3, 9, 3, 2000, 250
    J = rng.standard_normal((F, p, n)) + 1j * rng.standard_normal((F, p, n))
    tot, red, given = [], [], []
    for _ in range(draws // chunk):
        X = rng.standard_normal((chunk, F, d, p)) + 1j * rng.standard_normal((chunk, F, d, p))
        W = np.linalg.inv(np.einsum("bfki,bfkj->bfij", np.conj(X), X) / (2 * d))
        e = (rng.standard_normal((chunk, F, p)) + 1j * rng.standard_normal((chunk, F, p))) \
            / np.sqrt(2)
        H = np.real(np.einsum("fia,bfij,fjc->bac", np.conj(J), W, J))
        g = np.real(np.einsum("fia,bfij,bfj->ba", np.conj(J), W, e))
        tot.append(np.real(np.einsum("bfi,bfij,bfj->b", np.conj(e), W, e)))
        red.append(np.einsum("ba,ba->b", g, np.linalg.solve(H, g[..., None])[..., 0]))
        given.append(np.sum(np.real(np.einsum("bfij,bfji->bf", W, W)), axis=1))
    tot, red = np.concatenate(tot), np.concatenate(red)
    V = tot - red
    cf = sml_cost_closed_form(F, p, d, n)
    q = d - p

    def se(x):
        return x.std() / np.sqrt(x.size)

    assert tot.mean() == pytest.approx(F * p * d / q, abs=4 * se(tot))
    # the reduction (n/2) d^2 / (q^2 - 1) = 3.47 (known weights would give n/2 = 1.5)
    assert red.mean() == pytest.approx(0.5 * n * d**2 / (q**2 - 1), abs=4 * se(red) + 0.05)
    assert V.mean() == pytest.approx(cf["mean"], abs=4 * se(V))
    assert V.var() == pytest.approx(cf["var"], rel=0.1)
    assert np.mean(np.concatenate(given)) == pytest.approx(cf["var_given_weights"], rel=0.03)
    assert sml_cost_closed_form(50, 1, 3, 3)["mean"] == pytest.approx(75 - 4.5)


def test_crb_matches_loops_and_known_covariance():
    rng = np.random.default_rng(3)
    F, m, n = 6, 3, 2
    J = rng.standard_normal((F, m, n)) + 1j * rng.standard_normal((F, m, n))
    X = rng.standard_normal((F, 5, m)) + 1j * rng.standard_normal((F, 5, m))
    S = np.einsum("fki,fkj->fij", np.conj(X), X)
    info = np.zeros((n, n))
    for k in range(F):
        info += 2 * np.real(J[k].conj().T @ np.linalg.inv(S[k]) @ J[k])
    np.testing.assert_allclose(crb_from_covariance(J, S), np.linalg.inv(info), rtol=1e-10)
    # total = 2 x noise at every line: kappa = 2, information scaled by (p M - 1)/(p M)
    got = crb_from_frf(J, 2 * S, S, dof_total=3)
    np.testing.assert_allclose(got, 2 * np.linalg.inv(info) * 9 / 8, rtol=1e-10)


def test_fit_reports_crb_next_to_std_and_the_cost_in_json(frf, tmp_path):
    res = fit_frf(frf, frf_file="frf.h5", frf_sha256="0" * 64, n_starts=1)
    assert res.cost_key == "sml" and res.weighting.key == "noise"
    doc = read_fit_json(write_fit_json(tmp_path / "fit.json", res))
    assert doc["cost_function"]["key"] == "sml"
    for name in res.free:
        e = doc["parameters"][name]
        assert e["crb"] == pytest.approx(res.crb_std[name])
        # no nonlinear distortion: the std is close to (and not much below) the bound
        assert 0.9 < e["std"] / e["crb"] < 1.3, (name, e)
    assert doc["parameters"]["K_m"]["crb"] is None
    assert np.array(doc["crb"]["matrix"]).shape == (4, 4)
    # residuals normalised by the weighting's variance at the model
    sm = SpectraModel.from_frf(frf, [0, 1, 2])
    var = np.real(np.einsum("fii->if", sm.cov(res.G_model, "noise")))
    np.testing.assert_allclose(res.residual_var, var, rtol=1e-10)
    json.dumps(doc)


def test_cost_choice_and_refusals(frf):
    assert resolve_cost(frf, "auto") == ("sml", "")
    old = FRFData(**{**frf.__dict__, "spectra_cov_noise": None, "spectra_cov_total": None})
    key, note = resolve_cost(old, "auto")
    assert key == "paper" and "version 1" in note
    with pytest.raises(CubliError, match="--cost sml"):
        resolve_cost(old, "sml")
    with pytest.raises(CubliError, match="--cost: unknown"):
        fit_frf(frf, cost="ls")
    res = fit_frf(old, n_starts=1)
    assert res.cost_key == "paper" and "version 1" in res.cost_note


@pytest.mark.slow
def test_sml_fit_cost_and_scatter_on_synthetic_spectra():
    """200 synthetic experiments with errors-in-variables noise (R = 4, P = 3: noise
    covariances of 8 dof): the mean SML cost and its plug-in expectation against the
    closed form for equal lines, the reported std against the scatter, no bias."""
    runs = [fit_frf(synthetic_frf(100 + s), n_starts=1) for s in range(200)]
    V = np.array([r.cost for r in runs])
    EV = np.array([r.expected_cost for r in runs])
    cf = sml_cost_closed_form(50, 3, 8, 4)
    se = V.std() / np.sqrt(V.size)
    assert V.mean() == pytest.approx(cf["mean"], abs=3.5 * se)
    assert EV.mean() == pytest.approx(cf["mean"], rel=0.02)
    assert V.std() == pytest.approx(np.sqrt(cf["var"]), rel=0.15)
    for name in runs[0].free:
        est = np.array([getattr(r.params, name) for r in runs])
        std = np.array([r.std[name] for r in runs])
        emp = est.std(ddof=1)
        assert abs(est.mean() - getattr(TRUE, name)) < 0.25 * emp, name
        assert emp / np.sqrt(np.mean(std**2)) == pytest.approx(1.0, abs=0.15), name


def test_sml_starts_from_the_paper_optimum():
    """A friction experiment where the SML cost from the nominal start runs into a local
    minimum with C_w at its bound (cost 1848 against 72): the fit starts the SML from the
    paper cost's optimum too and keeps the lower minimum."""
    from cubli_sysid.edge.simulation import SimSettings, simulate_edge
    from cubli_sysid.excitation.design import design_multisine
    from cubli_sysid.frf.estimator import estimate_frf

    d = design_multisine(seed=30036)
    sim = simulate_edge(d, TRUE, settings=SimSettings(coulomb=6e-4), seed=30035)
    frf = estimate_frf(d, sim.experiment.realizations)
    res = fit_frf(frf, outputs=["omega_h"], weight="total", fixed={"Theta_w": TRUE.Theta_w},
                  n_starts=1)
    assert not res.at_bound and res.converged
    assert [r["from"] for r in res.starts] == ["paper optimum", "start"]
    assert res.cost < 2 * res.expected_cost < res.starts[1]["cost"]
    assert res.cost == pytest.approx(res.starts[0]["cost"])
