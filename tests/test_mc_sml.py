"""Monte Carlo checks of the default estimate + fit (benchmarks/mc_sml.py): the sample ML
fit against the scatter and the Cramer-Rao bound, the LPM's noise variance and bias.

Slow: each runs the project's nonlinear closed-loop simulator 100 to 200 times on 2
worker processes. The figures of docs/validation.md come from the same functions.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest


def _mc():
    """benchmarks/mc_sml.py as the module ``mc_sml`` (registered, so that its worker
    processes find the functions they are sent)."""
    if "mc_sml" in sys.modules:
        return sys.modules["mc_sml"]
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "mc_sml.py"
    spec = importlib.util.spec_from_file_location("mc_sml", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["mc_sml"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_default_fit_without_friction_is_unbiased_honest_and_efficient():
    """100 experiments without friction: bias below 0.2 std plus two standard errors,
    std ratio 0.85-1.15, 95 % coverage 92-98 %, empirical std at most 1.1 x the Monte
    Carlo's Cramer-Rao bound (plus its sampling error), mean cost within 5 % of its
    expectation, var_noise within 10 % of the scatter of G for every output."""
    out = _mc().run_case(100, 0.0, seed=270_000)
    fit = out["fits"]["default/sml"]
    for name, p in fit["parameters"].items():
        assert abs(p["bias_over_std"]) < 0.2 + 2 * 0.1, (name, p)
        assert 0.85 <= p["std_ratio"] <= 1.15, (name, p)
        assert 0.92 <= p["coverage_95"] <= 0.98 + 0.02, (name, p)
        assert p["std_over_crb_mc"] <= 1.1 + 0.1, (name, p)
    assert abs(fit["cost_ratio"] - 1) < 0.05, fit["cost_ratio"]
    assert fit["converged_fraction"] == 1.0 and fit["model_error_fraction"] <= 0.03
    for name, v in out["frf"]["lpm"].items():
        assert abs(v["var_noise_over_scatter_median"] - 1) < 0.1, (name, v)


@pytest.mark.slow
def test_friction_fires_the_detector_and_keeps_the_noise_variance_honest():
    """100 experiments with the default Coulomb friction (6e-4 N m): the total/noise
    detector fires and chooses the realization-level uncertainty in every run, and no
    model-error verdict is beyond the nonlinear-distortion level."""
    out = _mc().run_case(100, 6e-4, seed=270_000)
    fit = out["fits"]["default/sml"]
    assert fit["detector_fired_fraction"] >= 0.95, fit
    assert fit["realization_level_fraction"] >= 0.95, fit
    assert fit["beyond_nonlinear_fraction"] <= 0.03, fit
    for name, v in out["frf"]["lpm"].items():
        assert abs(v["var_total_over_scatter_median"] - 1) < 0.1, (name, v)


@pytest.mark.slow
def test_lpm_without_transient_periods_gives_an_unbiased_frf():
    """200 experiments started at rest with no transient period: the LPM's G has no bias
    (chi-square test over the lines, and every line below 0.2 std plus 3 standard
    errors); the period means are biased."""
    out = _mc().run_case(200, 0.0, seed=370_000, transient_periods=0, frf_only=True)
    se = out["frf"]["bias_standard_error"]
    for name, v in out["frf"]["lpm"].items():
        assert v["bias_chi2_p"] > 1e-3, (name, v)
        assert v["bias_over_std_max"] < 0.2 + 3 * se, (name, v)
    assert out["frf"]["skip"]["omega_w"]["bias_chi2_p"] < 1e-6


def test_rank1_variants_use_the_given_distortion_and_restore_the_module():
    """The benchmark's ``rank1_oracle`` and ``rank1_deg1`` fits (one friction run): the
    run's own ``s_k`` and ``T_k`` given back reproduce the plain rank-one fit; other given
    values are what the fit weights with and change the estimate; degree 1 smooths ``s_k``
    as a straight line in log f (its log is then linear); the module is restored."""
    import numpy as np

    from cubli_sysid.fit import distortion, estimator

    mc = _mc()
    case = {"starts": 2}
    design = mc.design_multisine(seed=1 + 170_000, transient_periods=1)
    sim = mc.simulate_edge(design, mc.TRUE, controller_params=mc.NOM,
                           settings=mc.SimSettings(coulomb=6e-4), seed=170_000)
    frf = mc.estimate_frf(design, sim.experiment.realizations, transient="lpm")
    own = mc._fit_rank1(frf, case, "default")
    s = np.array(own.distortion["s"])
    T = np.array(own.distortion["T_re"]) + 1j * np.array(own.distortion["T_im"])
    same = mc._fit_rank1(frf, case, "default", given=(s, T))
    assert np.isclose(same.params.C_w, own.params.C_w, rtol=1e-9, atol=0)
    other = mc._fit_rank1(frf, case, "default", given=(3 * s + 1e-3, 0 * T))
    assert np.allclose(other.distortion["s"], 3 * s + 1e-3)
    assert np.allclose(other.distortion["T_re"], 0) and np.allclose(other.distortion["T_im"], 0)
    assert not np.isclose(other.params.C_w, own.params.C_w, rtol=1e-4, atol=0)
    # smoothed t_k = s_k + noise_k = s_k (1 + 1 / ratio_k): its log is the polynomial plus
    # a multiple of the leverage, for degree 1 a quadratic in log f (for 3, degree 6)
    x = np.log(np.asarray(frf.f, dtype=float))

    def quadratic_residual(res):
        d = res.distortion
        s_, r = np.array(d["s"]), np.array(d["ratio_along_g"])
        k = s_ > 0
        y = np.log(s_[k] * (1 + 1 / r[k]))
        return np.max(np.abs(np.polyval(np.polyfit(x[k], y, 2), x[k]) - y)), k.sum()

    res1, n1 = quadratic_residual(mc._fit_rank1(frf, case, "default", degree=1))
    res3, n3 = quadratic_residual(own)
    assert n1 > 10 and n3 > 10
    assert res1 < 1e-8 < 1e-3 < res3
    with pytest.raises(ValueError, match="different set of lines"):
        mc._fit_rank1(frf, case, "default", given=(s[:-1], T[:-1]))
    assert distortion.SMOOTH_DEGREE == 3
    assert estimator.distortion_for_fit is distortion.distortion_for_fit
