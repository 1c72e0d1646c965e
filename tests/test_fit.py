"""The maximum-likelihood fit: recovery of known parameters, uncertainty, validation.

Experiments are simulated here with a deliberately plain linear closed loop (exact ZOH
model, LQR from the nominal parameters, white input and output noise, a multisine), so
that the fit is checked against data it was not derived from; the FRF comes from the
project's estimator.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cubli_sysid import edge as models
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.fit.estimator import DEFAULT_FREE, _Problem, fit_frf, params_from_fit
from cubli_sysid.fit.weighting import bootstrap_total_weighting, make_weighting
from cubli_sysid.frf.data import FRFData
from cubli_sysid.frf.estimator import estimate_frf
from cubli_sysid.io.fit_json import read_fit_json, write_fit_json

#: Off-nominal "true" plant (the controller is designed for the nominal one).
TRUE = models.NOMINAL.replace(C_w=0.07e-3, Theta=5.8e-3, Theta_w=0.52e-3, l_h=0.08)
FS = 50.0


def make_design(R: int = 4, P: int = 7, N: int = 500, amp: float = 0.1, seed: int = 1):
    lines = np.arange(1, 51)
    rng = np.random.default_rng(seed)
    return Design(fs=FS, samples_per_period=N, periods=P, transient_periods=1, lines=lines,
                  amplitudes=np.full(lines.size, amp),
                  phases=rng.uniform(0, 2 * np.pi, (R, lines.size)), seed=seed)


def simulate_linear(design, true, K, seed, sig_in=0.05, sig_out=(1e-3, 1e-2, 0.5)):
    """Plain loop: x+ = A_d x + B_d (u + w), y = x + v, u = r - K y (all realizations)."""
    rng = np.random.default_rng(seed)
    dm = models.discretize(true, design.fs, 0.0)
    A, B = dm.A_d, dm.B_d
    R, n = design.realizations, design.samples_per_realization
    r = np.stack([design.r_full(i) for i in range(R)])
    w = sig_in * rng.standard_normal((R, n))
    v = np.asarray(sig_out) * rng.standard_normal((R, n, 3))
    x = np.zeros((R, 3))
    Y = np.zeros((R, n, 3))
    U = np.zeros((R, n))
    for k in range(n):
        y = x + v[:, k]
        u = r[:, k] - y @ K
        Y[:, k], U[:, k] = y, u
        x = x @ A.T + (u + w[:, k])[:, None] * B
    return [{"r": r[i], "u": U[i], "theta_h": Y[i, :, 0], "omega_h": Y[i, :, 1],
             "omega_w": Y[i, :, 2]} for i in range(R)]


def simulated_frf(seed: int = 3, true=TRUE, **design_kw) -> FRFData:
    design = make_design(**design_kw)
    K = models.lqr_edge(models.NOMINAL, FS).K
    return estimate_frf(design, simulate_linear(design, true, K, seed))


def exact_frf(true=TRUE, rel_sd: float = 0.01, R: int = 4, P: int = 7, corr: bool = True):
    """An FRF equal to the model, with a prescribed (co)variance of ~1 % of |G|."""
    f = np.arange(1, 51) * 0.1
    G = models.frf_sampled(true, f, FS)
    sd = rel_sd * np.abs(G)
    C = np.einsum("if,jf->fij", sd, sd).astype(complex)
    if corr:
        C = C * (0.3 + 0.7 * np.eye(3))[None]
    else:
        C = C * np.eye(3)[None]
    var = np.real(np.einsum("fii->if", C))
    return FRFData(fs=FS, samples_per_period=500, realizations=R, periods=P,
                   outputs=models.OUTPUTS, lines=np.arange(1, 51), f=f, G=G[:, None],
                   var_total=var[:, None], var_noise=var[:, None], cov_total=C, cov_noise=C,
                   U_R=np.ones((1, 1, 50), complex), Y_R=G[:, None])


@pytest.fixture(scope="module")
def frf():
    # one fixed experiment (seed 1); the calibration over many seeds is the slow Monte
    # Carlo test and benchmarks/mc_fit.py
    return simulated_frf(seed=1)


def _z(res, true=TRUE):
    return {n: (getattr(res.params, n) - getattr(true, n)) / res.std[n] for n in res.free}


# --------------------------------------------------------------------------- recovery


def test_exact_frf_recovers_truth_from_50_percent_off():
    frf = exact_frf()
    start = TRUE.replace(C_w=TRUE.C_w * 1.5, Theta=TRUE.Theta * 0.5 + 0.3e-3,
                         Theta_w=TRUE.Theta_w * 1.5, l_h=TRUE.l_h * 0.5)
    res = fit_frf(frf, start=start, n_starts=1)
    assert res.converged
    for n in DEFAULT_FREE:
        assert getattr(res.params, n) == pytest.approx(getattr(TRUE, n), rel=1e-7), n
    assert res.cost < 1e-10


def test_exact_frf_with_delay():
    true = TRUE.replace(tau=0.007)
    res = fit_frf(exact_frf(true), start=models.NOMINAL, delay=True, n_starts=1)
    assert res.converged and "tau" in res.free
    assert res.params.tau == pytest.approx(0.007, abs=1e-9)
    assert res.params.Theta == pytest.approx(true.Theta, rel=1e-7)


def test_default_fit_within_3_std(frf):
    res = fit_frf(frf)
    assert res.converged and res.free == DEFAULT_FREE
    assert res.weighting.key == "noise"
    z = _z(res)
    assert all(abs(v) < 3 for v in z.values()), z
    assert res.verdict == "consistent"
    # relative std small enough that "within 3 std" is a real test
    assert all(res.std[n] / getattr(TRUE, n) < 0.1 for n in res.free)


def test_g2_only_fit_uses_total_variance(frf):
    """The paper's fit of G2 alone. omega_h/u separates C_w and Theta_w only through
    C_w/Theta_w, a pole below the band, so Theta_w is held (datasheet/CAD value)."""
    res = fit_frf(frf, outputs=["omega_h"], fixed={"Theta_w": TRUE.Theta_w})
    assert res.converged and res.weighting.key == "total"
    assert res.free == ("C_w", "Theta", "l_h") and not res.warnings
    assert "total variance" in res.weighting.description
    z = _z(res)
    assert all(abs(v) < 3 for v in z.values()), z
    assert res.verdict == "consistent"
    assert res.G_model.shape == (1, frf.f.size)


@pytest.mark.parametrize("factor", [0.5, 1.5])
def test_starts_50_percent_off_converge(frf, factor):
    ref = fit_frf(frf, start=TRUE, n_starts=1)
    signs = [1, -1, 1, -1]
    start = TRUE.replace(**{n: getattr(TRUE, n) * (factor if s > 0 else 2 - factor)
                            for n, s in zip(DEFAULT_FREE, signs, strict=True)})
    res = fit_frf(frf, start=start, n_starts=1)
    assert res.converged
    for n in DEFAULT_FREE:
        assert abs(getattr(res.params, n) - getattr(ref.params, n)) < 1e-4 * ref.std[n], n


def test_non_convergence_is_reported(frf):
    start = TRUE.replace(Theta=TRUE.Theta * 1.5, l_h=TRUE.l_h * 0.5)
    res = fit_frf(frf, start=start, n_starts=2, max_nfev=2)
    assert not res.converged
    assert "did not converge" in res.message
    assert any("did not converge" in w for w in res.warnings)
    assert res.to_json_dict()["converged"] is False


def test_full_eta_refused(frf):
    with pytest.raises(CubliError, match="common factor") as ei:
        fit_frf(frf, free=["K_m", "C_w", "Theta", "Theta_w", "l_h"])
    assert "fix" in str(ei.value) and "K_m" in str(ei.value)


def test_km_free_with_theta_fixed(frf):
    res = fit_frf(frf, free=["K_m", "C_w", "Theta", "Theta_w", "l_h"],
                  fixed={"Theta": TRUE.Theta}, n_starts=1)
    assert res.converged and "Theta" not in res.free and res.params.Theta == TRUE.Theta
    z = _z(res)
    assert all(abs(v) < 3 for v in z.values()), z


def test_unknown_names_list_known(frf):
    with pytest.raises(CubliError, match="fittable: K_m, C_w"):
        fit_frf(frf, free=["C_w", "inertia"])
    with pytest.raises(CubliError, match="known: K_m"):
        fit_frf(frf, fixed={"mass": 1.0})
    with pytest.raises(CubliError, match="unknown output"):
        fit_frf(frf, outputs=["theta"])


# --------------------------------------------------------------------------- maths


def test_jacobian_matches_finite_differences(frf):
    w = make_weighting(frf, [0, 1, 2], "noise")
    free = ("C_w", "Theta", "Theta_w", "l_h", "tau")
    prob = _Problem(frf, [0, 1, 2], [0, 1, 2], w, TRUE.replace(tau=0.005), free)
    x0 = prob.x_of(prob.start) + np.array([0.1, -0.05, 0.05, 0.02, 0.0])
    J = prob.jac(x0)
    h = 1e-6
    Jn = np.stack([(prob.residual(x0 + h * e) - prob.residual(x0 - h * e)) / (2 * h)
                   for e in np.eye(len(free))], axis=1)
    assert np.max(np.abs(J - Jn)) < 1e-5 * np.max(np.abs(J))


def test_known_covariance_gives_gauss_newton_and_closed_form_cost():
    """S = W^-1: the sandwich is (J'WJ)^-1 / 2 and E V = ny F - n/2 (plain loops)."""
    frf = exact_frf(P=7)
    res = fit_frf(frf, weight="noise")
    f, n = frf.f, len(res.free)
    _, dG = models.frf_sampled_sensitivity(res.params, f, FS, res.free)
    H = np.zeros((n, n))
    for k in range(f.size):
        Winv = np.linalg.inv(frf.cov_noise[k])
        for a in range(n):
            for b in range(n):
                H[a, b] += np.real(np.conj(dG[a, :, k]) @ Winv @ dG[b, :, k])
    np.testing.assert_allclose(res.covariance, np.linalg.inv(H) / 2, rtol=1e-6)
    assert res.expected_cost == pytest.approx(3 * f.size - n / 2, rel=1e-9)


def test_bootstrap_matches_sample_ml_closed_form():
    """Many equal lines, one output, one parameter: Var = (M-1)/(M-2) / I and
    E V = F M/(M-1) - reduction, the sample-ML results (ratio of sums -> ratio of means)."""
    F, M = 300, 6  # M > 4: D = sigma^2/sigma_hat^2 has a finite 4th moment
    J = np.full((F, 1, 1), 1.0 + 0.5j)
    S = np.full((F, 1, 1), 0.04 + 0j)
    cov, ev, _ = bootstrap_total_weighting(J, S, M, n_boot=3000, seed=1, plug_in=False)
    info = 2 * F * abs(J[0, 0, 0]) ** 2 / S[0, 0, 0].real  # known-noise information
    assert cov[0, 0] * info == pytest.approx((M - 1) / (M - 2), rel=0.06)
    assert ev == pytest.approx(F * M / (M - 1) - 0.5 * M / (M - 2), rel=0.01)
    # a plug-in S is scaled by M/(M-1) (unbiased per-line information); cost unchanged
    cov2, ev2, _ = bootstrap_total_weighting(J, S, M, n_boot=3000, seed=1)
    assert cov2[0, 0] == pytest.approx(cov[0, 0] * M / (M - 1), rel=1e-9)
    assert ev2 == pytest.approx(ev, rel=1e-9)


def test_g2_default_free_set_warns_poorly_determined(frf):
    res = fit_frf(frf, outputs=["omega_h"], n_starts=1)
    assert res.warnings and "poorly determined" in res.warnings[0]
    assert "Theta_w" in res.warnings[0]


def test_weighting_refusals():
    with pytest.raises(CubliError, match="R >= 4"):
        make_weighting(exact_frf(R=3), [1], "total")
    w = make_weighting(exact_frf(R=3), [1], "auto")  # falls back, says so
    assert w.key == "noise" and "instead" in w.note
    with pytest.raises(CubliError, match="no noise covariance"):
        make_weighting(exact_frf(P=1), [0, 1, 2], "noise")
    with pytest.raises(CubliError, match="unknown weighting"):
        make_weighting(exact_frf(), [0], "ml")
    bad = exact_frf()
    C = bad.cov_noise.copy()
    C[10] = np.ones((3, 3))  # singular at one line
    bad = FRFData(**{**bad.__dict__, "cov_noise": C})
    with pytest.raises(CubliError, match="singular at 1.1 Hz"):
        make_weighting(bad, [0, 1, 2], "noise")


def test_json_contract_round_trip(frf, tmp_path):
    res = fit_frf(frf, frf_file="frf.h5", frf_sha256="0" * 64, cost="paper")
    p = write_fit_json(tmp_path / "fit.json", res)
    doc = read_fit_json(p)
    assert doc["schema"] == "cubli-sysid/fit" and doc["schema_version"] == 1
    assert set(doc["parameters"]) == set(models.NOMINAL.as_dict())
    for name, e in doc["parameters"].items():
        assert set(e) >= {"value", "std", "unit", "free", "nominal"}
        assert e["free"] == (name in res.free)
        assert (e["std"] is None) == (name not in res.free)
    assert doc["correlation"]["names"] == list(res.free)
    C = np.array(doc["correlation"]["matrix"])
    np.testing.assert_allclose(np.diag(C), 1.0)
    for key in ("cost", "expected_cost", "cost_std", "verdict", "outputs", "lines", "f",
                "converged", "message", "weight", "settings", "frf_file", "frf_sha256",
                "tool_version", "model", "validation"):
        assert key in doc, key
    assert doc["validation"]["verdict"] == doc["verdict"]
    assert doc["validation"]["z"] == pytest.approx(doc["cost_z"])
    nr = np.array(doc["residuals"]["normalized_re"]) + 1j * np.array(
        doc["residuals"]["normalized_im"])
    assert nr.shape == (3, frf.f.size)
    e = (frf.G[:, 0] - res.G_model) / np.sqrt(frf.var_noise[:, 0])
    np.testing.assert_allclose(nr, e, rtol=1e-12)
    assert params_from_fit(doc) == res.params
    with pytest.raises(CubliError, match="exists"):
        write_fit_json(p, res)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"schema": "other"}))
    with pytest.raises(CubliError, match="not a fit file"):
        read_fit_json(bad)


def test_model_error_detected():
    """A continuous-time-like plant (FRF from frf_continuous) is a model error for the
    sampled-data fit at 1 % noise: the verdict must say so."""
    frf = exact_frf(rel_sd=0.003)
    Gc = models.frf_continuous(TRUE, frf.f)
    bad = FRFData(**{**frf.__dict__, "G": Gc[:, None]})
    res = fit_frf(bad)
    assert res.verdict == "model error" and res.cost_z > 3


def _frf_distorted(tau: float, scales) -> FRFData:
    """Exact-model FRF of a plant with input delay ``tau`` (not fitted: a model error),
    noise covariance of ~1 % and a total covariance of ``D C_n D``, ``D = diag(sqrt
    (scales))``: scales well above 1 are what stochastic nonlinear distortions do."""
    base = exact_frf()
    d = np.sqrt(np.asarray(scales, dtype=float))
    Ct = base.cov_noise * np.outer(d, d)[None]
    G = models.frf_sampled(TRUE.replace(tau=tau), base.f, FS)
    return FRFData(**{**base.__dict__, "G": G[:, None], "cov_total": Ct,
                      "var_total": np.real(np.einsum("fii->if", Ct))[:, None]})


def test_small_model_error_tolerated_only_below_nonlinear_level():
    """An unfitted 1 ms delay: with distortions (total = 1.5..4.5 x noise) its excess cost
    is significant (z > 3) but below the distortions' share of E V: a "model error"
    flagged as within the nonlinear level, with a warning; without distortions (total ~
    noise) the same error is a plain "model error"; a 2 ms delay is beyond the
    nonlinear level."""
    frf = _frf_distorted(1e-3, [1.5, 3.0, 4.5])
    nl = fit_frf(frf, n_starts=1)
    # the allowance is E V (1 - T_noise / T_total), traces of W_k C_k in plain loops
    t_noise = t_total = 0.0
    for k in range(frf.f.size):
        W = np.linalg.inv(frf.cov_noise[k])
        t_noise += np.real(np.trace(W @ frf.cov_noise[k]))
        t_total += np.real(np.trace(W @ frf.cov_total[k]))
    v = nl.validation
    assert v["nonlinear"] and t_noise == pytest.approx(3 * frf.f.size)
    # the inverse of an M-dof sample covariance inflates tr(W S) by M / (M - ny) on
    # average: the noise trace is scaled alike, so that the share is ~0 without distortion
    M = frf.realizations * (frf.periods - 1)
    t_noise *= M / (M - 3)
    assert v["nonlinear_share"] == pytest.approx(1 - t_noise / t_total, rel=1e-9)
    assert v["allowance"] == pytest.approx(nl.expected_cost * (1 - t_noise / t_total),
                                           rel=1e-9)
    z_nl = (nl.cost - nl.expected_cost - v["allowance"]) / (
        nl.cost_std * (1 + v["nonlinear_share"]))
    assert v["z_nonlinear"] == pytest.approx(z_nl, rel=1e-9)
    assert v["z"] == pytest.approx(nl.cost_z, rel=1e-12)
    assert nl.cost_z > 3 and v["z_nonlinear"] < 3
    assert nl.verdict == "model error" and nl.validation["within_nonlinear"]
    assert any("below the nonlinear-distortion level" in w for w in nl.warnings)
    doc = nl.to_json_dict()
    assert doc["validation"]["within_nonlinear"] is True
    assert doc["validation"]["verdict"] == doc["verdict"] == "model error"
    lin = fit_frf(_frf_distorted(1e-3, [0.8, 1.0, 1.2]), n_starts=1)
    assert not lin.validation["nonlinear"] and lin.validation["allowance"] == 0.0
    assert lin.verdict == "model error" and not lin.validation["within_nonlinear"]
    big = fit_frf(_frf_distorted(2e-3, [1.5, 3.0, 4.5]), n_starts=1)
    assert big.verdict == "model error" and big.validation["z_nonlinear"] > 3
    assert not big.validation["within_nonlinear"]


def test_realization_level_covariance_is_parameter_scatter():
    """Per-realization FRFs that are exact models of slightly different parameters (a
    parameter-like error, fully correlated over the lines): the realization-level
    variances are those of the sample covariance of those parameters over R, and auto
    picks them once the total variance clearly exceeds the noise variance. That R - 1 = 3
    dof sample covariance of 4 parameters is singular, so the correlations come from the
    lines (the published covariance stays positive definite)."""
    rng = np.random.default_rng(7)
    base = exact_frf(rel_sd=0.001)
    R, free = 4, DEFAULT_FREE
    thetas = np.array([[getattr(TRUE, n) for n in free]]) * (
        1 + 1e-3 * rng.standard_normal((R, len(free))))
    Gr = np.stack([models.frf_sampled(TRUE.replace(**dict(zip(free, th, strict=True))),
                                      base.f, FS) for th in thetas])
    frf = FRFData(**{**base.__dict__, "G": Gr.mean(0)[:, None], "G_realizations": Gr[:, :, None],
                     "cov_total": 10 * base.cov_total, "var_total": 10 * base.var_total})
    res = fit_frf(frf, n_starts=1)
    assert res.uncertainty["method"] == "realizations"
    expected = np.cov(thetas.T) / R
    np.testing.assert_allclose(np.diag(res.covariance), np.diag(expected), rtol=0.02)
    assert np.linalg.matrix_rank(expected) == R - 1  # the raw scatter: singular
    assert np.min(np.linalg.eigvalsh(res.covariance)) > 0
    lines = fit_frf(frf, n_starts=1, uncertainty="lines")
    assert lines.uncertainty["method"] == "lines"
    d_r, d_l = np.sqrt(np.diag(res.covariance)), np.sqrt(np.diag(lines.covariance))
    np.testing.assert_allclose(res.covariance / np.outer(d_r, d_r),
                               lines.covariance / np.outer(d_l, d_l), atol=1e-12)
    assert res.uncertainty["dof"] == R - 1
    assert res.uncertainty["t95"] == pytest.approx(3.182446305284263)  # t(0.975, 3)
    assert lines.std != res.std


def test_nonlinear_ratio_detects_distortions(frf):
    from cubli_sysid.fit.validation import nonlinear_ratio

    ratio, limit = nonlinear_ratio(frf, [0, 1, 2])  # linear plant: no distortions
    assert 0.7 < ratio < limit < 1.6
    assert fit_frf(frf, n_starts=1).uncertainty["method"] == "lines"
    louder = FRFData(**{**frf.__dict__, "var_total": 2 * frf.var_noise})
    assert nonlinear_ratio(louder, [0, 1, 2])[0] > limit


# --------------------------------------------------------------------------- Monte Carlo


def _load_benchmark():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "mc_fit.py"
    spec = importlib.util.spec_from_file_location("mc_fit", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
@pytest.mark.parametrize("coulomb", [0.0, 6e-4])
def test_monte_carlo_std_and_cost(coulomb):
    """Real nonlinear simulator and estimator, 100 experiments: reported std within 25 %
    of the scatter, mean cost within 10 % of the expected cost (benchmarks/mc_fit.py).

    The 25 % band is about 2.5 sampling standard deviations of the ratio at 100 runs; with
    friction the C_w ratio has come out at 1.03 to 1.28 in independent batches (see
    docs/validation.md), so this check is tight, not generous."""
    out = _load_benchmark().run_case(100, coulomb, seed0=30_000)
    for cfg, r in out.items():
        for name, p in r["parameters"].items():
            assert abs(p["std_ratio"] - 1) < 0.25, (cfg, name, p)
        assert abs(r["cost_ratio"] - 1) < 0.10, (cfg, r["cost_ratio"])
        assert r["converged_fraction"] == 1.0
        assert math.isfinite(r["cost_std_empirical"])


@pytest.mark.slow
def test_monte_carlo_verdict_false_alarms_and_power():
    """Verdict rates with the real simulator (benchmarks/mc_fit.py --validation): false
    alarms with and without Coulomb friction, and the power against an unfitted input
    delay of one sample. Measured (docs/validation.md): without friction 1/200 "model error";
    with friction 6 % "model error", none of them beyond the nonlinear-distortion level;
    every 1-sample delay is flagged beyond it. The bounds allow a true rate of about
    0.5 % (P(more than 3 of 100) is then 0.2 %)."""
    mc = _load_benchmark()
    clean = mc.run_validation(100, 0.0, seed0=40_000)
    assert clean["model_error_count"] <= 3, clean  # a correct model: false alarms only
    fric = mc.run_validation(100, 6e-4, seed0=40_000)
    # friction: the linear model's small real error is flagged in a few per cent of the
    # runs, always as within the nonlinear-distortion level, never beyond it
    beyond = fric["model_error_count"] - round(fric["tolerated_fraction"] * fric["runs"])
    assert beyond <= 3, fric
    delayed = mc.run_validation(20, 6e-4, delay=0.02, seed0=40_000)
    assert delayed["model_error_fraction"] == 1.0 and delayed["tolerated_fraction"] == 0.0
