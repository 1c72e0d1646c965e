"""`cubli-sysid design --optimize` (issue 20): optimal line powers, predicted covariance."""

from __future__ import annotations

import math

import h5py
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from cubli_sysid.edge import NOMINAL
from cubli_sysid.edge.plant import EDGE_MODEL
from cubli_sysid.edge.simulation import SimSettings, simulate_edge_batch
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.fit.design_optimal import (
    criterion_weights,
    design_information,
    input_sensitivity,
    noise_from_frf,
    noise_from_settings,
    optimal_design,
    optimize_power,
)
from cubli_sysid.fit.estimator import fit_frf
from cubli_sysid.frf.estimator import estimate_frf
from cubli_sysid.io.hdf5 import read_design

FREE = EDGE_MODEL.default_free
LINEAR = SimSettings(coulomb=0.0)  # no friction nonlinearity: the first-order theory holds


def _settings_noise(f, fs=50.0, settings=LINEAR):
    s = settings
    return noise_from_settings(NOMINAL, f, fs, s.input_noise,
                               (s.tilt_noise, s.gyro_noise, s.wheel_noise), EDGE_MODEL.outputs)


@pytest.fixture(scope="module")
def pilot():
    """A flat default experiment on the linear plant: design, FRF, fit."""
    d = design_multisine(seed=1)
    sim = simulate_edge_batch([d], [11], NOMINAL, settings=LINEAR)[0]
    frf = estimate_frf(d, sim.experiment.realizations)
    return d, frf, fit_frf(frf)


# --------------------------------------------------------------------------- closed forms


@pytest.mark.parametrize("W", [None, np.eye(1)])
def test_one_parameter_puts_all_free_power_at_the_best_line(W):
    m = np.array([0.5, 3.0, 1.0, 2.9, 0.1])[:, None, None]
    floor = 0.01
    res = optimize_power(m, 1.0, W, floor=floor)
    assert res.converged
    expected = np.full(5, floor)
    expected[1] = 1.0 - 4 * floor
    np.testing.assert_allclose(res.power, expected, rtol=1e-4, atol=1e-5)


def test_two_line_d_optimum_by_hand():
    # det((a p1 + c p2)(b p1 + d p2)) with p1 + p2 = T: p1 = -T((a-c)d + (b-d)c)/(2(a-c)(b-d))
    a, b, c, d, T = 3.0, 1.0, 1.0, 2.0, 2.0
    M = np.array([np.diag([a, b]), np.diag([c, d])])
    res = optimize_power(M, T)
    p1 = -T * ((a - c) * d + (b - d) * c) / (2 * (a - c) * (b - d))
    assert p1 == pytest.approx(1.5)
    np.testing.assert_allclose(res.power, [p1, T - p1], rtol=1e-5)
    # rank-one lines: det = p1 p2 (a1 x a2)^2, so equal powers whatever the directions
    v1, v2 = np.array([1.0, 0.2]), np.array([0.3, -2.0])
    res = optimize_power(np.array([np.outer(v1, v1), np.outer(v2, v2)]), T)
    np.testing.assert_allclose(res.power, [1.0, 1.0], rtol=1e-5)


def test_two_line_a_optimum_against_scalar_minimisation():
    M = np.array([[[3.0, 0.5], [0.5, 1.0]], [[1.0, -0.2], [-0.2, 2.0]]])
    T = 1.0
    W = np.diag([1.0, 4.0])

    def crit(p1):
        return np.trace(W @ np.linalg.inv(p1 * M[0] + (T - p1) * M[1]))

    ref = minimize_scalar(crit, bounds=(0, T), method="bounded", options={"xatol": 1e-12}).x
    res = optimize_power(M, T, W)
    assert res.power[0] == pytest.approx(ref, abs=1e-5)
    assert res.value == pytest.approx(crit(ref), rel=1e-9)


def test_d_optimum_meets_the_equivalence_theorem_on_the_edge():
    d = design_multisine()
    info = design_information(EDGE_MODEL, NOMINAL, FREE, d.f, d.fs, _settings_noise(d.f),
                              d.realizations, d.periods, d.samples_per_period)
    T = float(np.sum(d.amplitudes**2) / 2)
    res = optimize_power(info.M, T, tol=1e-9)
    C = np.linalg.inv(np.einsum("f,fab->ab", res.power, info.M))
    g = T * np.einsum("ab,fba->f", C, info.M)  # T tr(C M_k) <= n, = n where p_k > 0
    assert g.max() == pytest.approx(len(FREE), rel=2e-3)
    assert np.all(g[res.power > 1e-3 * T] > len(FREE) * (1 - 2e-3))
    flat = np.full(d.lines.size, T / d.lines.size)
    assert res.value < -np.linalg.slogdet(np.einsum("f,fab->ab", flat, info.M))[1]


def test_criterion_errors():
    with pytest.raises(Exception, match="not a free parameter"):
        criterion_weights(FREE, "targets", ["K_m"])
    with pytest.raises(Exception, match="criterion"):
        criterion_weights(FREE, "E")
    with pytest.raises(Exception, match="singular"):  # one line cannot give 2 parameters
        optimize_power(np.array([np.diag([1.0, 0.0])]), 1.0)


# --------------------------------------------------------------------------- the closed loop


def test_current_and_noise_level_against_a_simulation(pilot):
    d, frf, _ = pilot
    # the current's line amplitude is S A: the input sensitivity of the nominal loop
    S = input_sensitivity(NOMINAL, d.f, d.fs)
    quiet = simulate_edge_batch([d], [11], NOMINAL, settings=LINEAR.without_noise())[0]
    U = estimate_frf(d, quiet.experiment.realizations).U_R[0, 0]
    np.testing.assert_allclose(U, S * d.amplitudes, rtol=2e-3)
    # the noise level of the estimated FRF against the closed form of the white noises
    # (the local polynomial method costs a little efficiency: about 15 % in variance)
    lev_frf = np.real(np.einsum("fii->fi", noise_from_frf(frf).level))
    lev_set = np.real(np.einsum("fii->fi", _settings_noise(d.f).level))
    ratio = np.median(lev_frf / lev_set, axis=0)
    assert np.all((ratio > 0.95) & (ratio < 1.35)), ratio


def test_predicted_std_matches_the_fit(pilot):
    d, frf, fit = pilot
    info = design_information(EDGE_MODEL, fit.params, fit.free, d.f, d.fs, noise_from_frf(frf),
                              d.realizations, d.periods, d.samples_per_period)
    pred = info.std(0.5 * d.amplitudes**2)
    got = np.array([fit.std[n] for n in fit.free])
    np.testing.assert_allclose(got / pred, 1.0, atol=0.2)
    # and the fit's own Cramer-Rao bound
    np.testing.assert_allclose(np.sqrt(np.diag(fit.crb)) / pred, 1.0, atol=0.2)


# --------------------------------------------------------------------------- the design


def test_optimal_design_lowers_the_targets_at_equal_rms():
    o = optimal_design(EDGE_MODEL, NOMINAL, FREE, None, "targets", ("C_w", "l_h"))
    rms = math.sqrt(np.sum(o.design.amplitudes**2) / 2)
    assert rms == pytest.approx(0.15, rel=1e-12)
    assert np.sqrt(np.mean(o.flat.r() ** 2)) == pytest.approx(rms, rel=1e-12)
    ratio = o.std / o.std_flat
    assert ratio[FREE.index("C_w")] < 0.5
    rel2 = lambda std: sum((std[FREE.index(n)] / getattr(NOMINAL, n)) ** 2  # noqa: E731
                           for n in ("C_w", "l_h"))
    assert o.value == pytest.approx(rel2(o.std), rel=1e-9) and o.value < 0.5 * o.value_flat
    assert o.value_flat == pytest.approx(rel2(o.std_flat), rel=1e-9)
    p = 0.5 * o.design.amplitudes**2
    assert p.min() >= 0.01 * rms**2 / p.size * (1 - 1e-9)  # the floor
    assert o.design.extra["amplitude_source"] == "optimized"
    # deterministic: the same call gives the same design, bit for bit
    o2 = optimal_design(EDGE_MODEL, NOMINAL, FREE, None, "targets", ("C_w", "l_h"))
    assert o2.design.amplitudes.tobytes() == o.design.amplitudes.tobytes()
    assert o2.design.phases.tobytes() == o.design.phases.tobytes()


def test_peak_limit_scales_the_optimized_design_down():
    o = optimal_design(EDGE_MODEL, NOMINAL, FREE, None, "D", phases="minimized",
                       max_current=0.24, realizations=2, periods=2)
    peaks = np.max(np.abs(o.design.r()), axis=-1)
    assert peaks.max() <= 0.24
    assert o.rms_scale < 1.0
    rms = math.sqrt(np.sum(o.design.amplitudes**2) / 2)
    assert rms == pytest.approx(0.15 * o.rms_scale, rel=1e-9)
    assert np.sqrt(np.mean(o.flat.r() ** 2)) == pytest.approx(rms, rel=1e-9)


# --------------------------------------------------------------------------- the command


def test_cli_optimize_writes_and_records(cli, tmp_path, pilot):
    from cubli_sysid.io.fit_json import write_fit_json
    from cubli_sysid.io.frf_file import write_frf

    _, frf, fit = pilot
    write_frf(tmp_path / "frf.h5", frf)
    write_fit_json(tmp_path / "fit.json", fit)
    out = tmp_path / "opt.h5"
    r = cli("design", "--optimize", "-o", out, "--target", "Theta_w,l_h", "--prior",
            tmp_path / "fit.json", "--noise-frf", tmp_path / "frf.h5", "--export", "c",
            "--realizations", "2", "--periods", "2")
    assert r.code == 0, r.stderr
    for text in ("predicted std", "flat", "optimized", "Theta_w *", "fit.json", "frf.h5"):
        assert text in r.stdout, text
    assert (tmp_path / "opt.h").is_file()
    d = read_design(out)
    assert d.extra["optimized_criterion"] == "targets"
    assert d.extra["optimized_prior"] == "fit.json"
    assert d.extra["optimized_noise_frf"] == "frf.h5"
    with h5py.File(out) as fh:
        std = fh["design"].attrs["predicted_std"]
        flat = fh["design"].attrs["predicted_std_flat"]
    i = list(fit.free).index("l_h")
    assert std[i] < flat[i]


@pytest.mark.parametrize("args, message", [
    (("--target", "Theta_w"), "--target only applies with --optimize"),
    (("--optimize", "--target", "Foo"), "'Foo' is not a free parameter"),
    (("--optimize", "--criterion", "A", "--target", "l_h"), "not both"),
    (("--optimize", "--criterion", "Q"), "--criterion must be D or A"),
    (("--optimize", "--inputs", "3"), "--inputs 3 needs --noise-frf"),
    (("--optimize", "--inputs", "2"), "got --inputs 2"),
    (("--optimize", "--prior", "missing.toml"), "not found"),
    (("--optimize", "--free", "C_w,Bogus"), "unknown parameter 'Bogus'"),
    (("--optimize", "--free", "K_m,C_w,Theta,Theta_w,l_h"), "not identifiable"),
])
def test_cli_errors_are_one_line(cli, tmp_path, args, message):
    r = cli("design", "-o", tmp_path / "x.h5", *args)
    assert r.code == 2
    assert message in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.h5").exists()


def test_cli_optimize_is_deterministic_and_refuses_extrapolated_noise(cli, tmp_path, pilot):
    from cubli_sysid.io.frf_file import write_frf

    write_frf(tmp_path / "frf.h5", pilot[1])
    args = ("design", "--optimize", "--criterion", "A", "--realizations", "2", "--periods",
            "2", "--seed", "5")
    for name in ("a.h5", "b.h5"):
        assert cli(*args, "-o", tmp_path / name).code == 0
    a, b = read_design(tmp_path / "a.h5"), read_design(tmp_path / "b.h5")
    assert a.amplitudes.tobytes() == b.amplitudes.tobytes()
    assert a.phases.tobytes() == b.phases.tobytes()
    r = cli(*args, "-o", tmp_path / "c.h5", "--noise-frf", tmp_path / "frf.h5", "--f-max", "8")
    assert r.code == 2 and "no extrapolation" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "c.h5").exists()


def test_predicted_std_of_a_design_and_the_delay():
    from cubli_sysid.fit.design_optimal import predicted_std

    o = optimal_design(EDGE_MODEL, NOMINAL, FREE, None, "D")
    std = predicted_std(EDGE_MODEL, NOMINAL, FREE, o.flat)
    np.testing.assert_allclose([std[n] for n in FREE], o.std_flat, rtol=1e-12)
    # the delay has a linear coordinate (one sample is its unit): plannable with tau = 0
    std = predicted_std(EDGE_MODEL, NOMINAL, (*FREE, "tau"), o.flat)
    assert 0 < std["tau"] < 1e-3
    with pytest.raises(Exception, match="prior value of C_w is 0"):
        predicted_std(EDGE_MODEL, NOMINAL.replace(C_w=0.0), FREE, o.flat)


@pytest.mark.slow
def test_monte_carlo_confirms_the_predicted_std_ratio(pilot):
    """100 experiments of each design on the friction-free plant (common random numbers):
    the empirical std ratio optimized / flat of the target within 15 % of the prediction
    (benchmarks/mc_design_optimize.py runs the full study)."""
    _, frf, fit = pilot
    o = optimal_design(EDGE_MODEL, fit.params, fit.free, noise_from_frf(frf), "targets",
                       ("C_w",))
    seeds = [30_000 + i for i in range(100)]

    def study(amplitudes):
        designs = [design_multisine(seed=s + 1, amplitude_spectrum=(o.design.f, amplitudes))
                   for s in seeds]
        sims = simulate_edge_batch(designs, seeds, NOMINAL, settings=LINEAR)
        est = [fit_frf(estimate_frf(d, s.experiment.realizations), n_starts=1).params.C_w
               for d, s in zip(designs, sims, strict=True)]
        return np.std(est, ddof=1)

    j = o.info.names.index("C_w")
    predicted = o.std[j] / o.std_flat[j]
    empirical = study(o.design.amplitudes) / study(o.flat.amplitudes)
    assert predicted < 0.5
    assert empirical / predicted == pytest.approx(1.0, abs=0.15)
