"""`cubli-sysid design --optimize --inputs 3` (issue 20): per-wheel, per-line line powers of
the corner experiment, its input sensitivity, noise level and predicted covariance."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cubli_sysid.corner.design import CornerDesign
from cubli_sysid.corner.loop import input_sensitivity3d, nominal_controller
from cubli_sysid.corner.params import NOMINAL3D
from cubli_sysid.corner.plant import CORNER_MODEL
from cubli_sysid.corner.simulation import CornerSettings, simulate_corner
from cubli_sysid.excitation.orthogonal import design_orthogonal
from cubli_sysid.fit.design_optimal import (
    criterion_value,
    optimize_power,
    optimize_power_blocks,
    study_prediction,
)
from cubli_sysid.fit.design_optimal3d import (
    design_information3d,
    noise_from_frf3d,
    noise_from_settings3d,
    optimal_design3d,
)
from cubli_sysid.fit.estimator import fit_frf
from cubli_sysid.io.corner_ingest import CornerExperiments, estimate_corner_frf

QUIET = CornerSettings(acc_noise=0.0, gyro_noise=0.0, wheel_noise=0.0, input_noise=0.0)
FREE = CORNER_MODEL.default_free


def _experiments(design, sim):
    exps = [[{} for _ in range(design.experiments)] for _ in range(design.realizations)]
    for info, sig in zip(sim.info, sim.realizations, strict=True):
        exps[info["realization"]][info["experiment"]] = sig
    return CornerExperiments(design, exps, {})


def _frf(design, settings=CornerSettings(), seed=11, transient="lpm"):
    sim = simulate_corner(NOMINAL3D, design, settings, seed=seed, engine="numba")
    return estimate_corner_frf(_experiments(design, sim), outputs=CORNER_MODEL.outputs,
                               transient=transient)


@pytest.fixture(scope="module")
def pilot():
    """A flat default corner experiment (the simulator's default noise): design, FRF, fit."""
    d = CornerDesign.of(design_orthogonal(3, seed=1))
    frf = _frf(d)
    return d, frf, fit_frf(frf, model=CORNER_MODEL)


# --------------------------------------------------------------------------- the loop


def test_input_sensitivity_matches_a_noise_free_simulation():
    """The currents of a small, noise-free corner run at the lines are S R (per line,
    relative Frobenius error), and the test would catch a missing tilt filter or
    integrator."""
    d = CornerDesign.of(design_orthogonal(3, df=0.2, f_min=0.2, realizations=2, periods=2,
                                          rms=0.002, seed=3))
    sim = simulate_corner(NOMINAL3D, d, QUIET, seed=0, engine="numba")
    N = d.samples_per_period
    U, R = np.zeros((2, d.f.size, 3, 3), complex), d.reference_spectra()
    for info, sig in zip(sim.info, sim.realizations, strict=True):
        u = np.stack([sig[f"u{i}"][N:2 * N] for i in (1, 2, 3)])  # first steady period
        U[info["realization"], :, :, info["experiment"]] = (
            np.fft.rfft(u, axis=-1)[:, d.lines] * 2 / N).T
    S_sim = U @ np.linalg.inv(R)  # (R, F, 3, 3)

    def err(S):
        return float(np.max(np.linalg.norm(S_sim - S, axis=(2, 3))
                            / np.linalg.norm(S, axis=(1, 2))))

    S = input_sensitivity3d(NOMINAL3D, d.f, d.fs)
    assert err(S) < 1e-3
    no_filter = dataclasses.replace(CORNER_MODEL, tau_c=0.0)
    assert err(input_sensitivity3d(NOMINAL3D, d.f, d.fs, model=no_filter)) > 2e-3
    no_int = dataclasses.replace(nominal_controller(d.fs), integrator=False)
    assert err(input_sensitivity3d(NOMINAL3D, d.f, d.fs, ctrl=no_int)) > 2e-2


def test_noise_closed_form_matches_the_estimated_equation_error(pilot):
    """Above 1 Hz the closed form of the simulator's noise (with the LPM's 1 + q0) is the
    equation-error covariance the estimator measures: diagonal and full matrix."""
    d, frf, _ = pilot
    est = noise_from_frf3d(frf)
    cf = noise_from_settings3d(NOMINAL3D, d.f, d.fs, CORNER_MODEL.outputs, CORNER_MODEL,
                               lpm_periods=d.periods, samples_per_period=d.samples_per_period)
    band = d.f >= 1.0
    A, B = cf.level[band], est.level[band]
    ratio = np.real(np.einsum("fii->fi", B)) / np.real(np.einsum("fii->fi", A))
    np.testing.assert_allclose(np.mean(ratio, axis=0), 1.0, atol=0.12)
    # the whole matrix (its small tilt / omega_h correlations included): tr(A^-1 B) / 8
    t = np.real(np.einsum("fii->f", np.linalg.solve(A, B))) / 8
    assert abs(float(np.mean(t)) - 1.0) < 0.08
    # a noise source left out (the accelerometers: the tilt) would show
    no_acc = noise_from_settings3d(NOMINAL3D, d.f, d.fs, CORNER_MODEL.outputs, CORNER_MODEL,
                                   CornerSettings(acc_noise=0.0), lpm_periods=d.periods,
                                   samples_per_period=d.samples_per_period)
    tilt = np.real(B[:, 0, 0]) / np.real(no_acc.level[band][:, 0, 0])
    assert float(np.mean(tilt)) > 1.5


def test_information_against_a_loop_by_loop_kronecker_form(pilot):
    """``M_ik`` against ``2 Re J^H [(U U^H)^T kron C_e^-1] J`` built element by element
    (vec column-major, element (i, j) at i + 8 j), with ``U = S diag(A) W`` and
    ``C_e = level / (R P N)``; and the information is linear in the powers."""
    d, frf, _ = pilot
    noise = noise_from_frf3d(frf)
    names = ("Theta_12", "c_1", "C_w_2")
    info = design_information3d(CORNER_MODEL, NOMINAL3D, names, d.f, d.fs, noise,
                                d.realizations, d.periods, d.samples_per_period)
    rng = np.random.default_rng(0)
    A = rng.uniform(0.01, 0.05, size=(3, d.f.size))
    _, dG = CORNER_MODEL.frf_sensitivity(NOMINAL3D, d.f, d.fs, names)
    W3 = np.exp(2j * np.pi * np.outer(np.arange(3), np.arange(3)) / 3)
    k = 17
    U = info.S[k] @ np.diag(A[:, k]) @ W3
    Ce = noise.level[k] / (d.realizations * d.periods * d.samples_per_period)
    J = np.zeros((24, 3), complex)
    for a in range(3):
        for j in range(3):
            for i in range(8):
                J[i + 8 * j, a] = dG[a, i, j, k] * abs(info.values[a])
    direct = 2 * np.real(J.conj().T @ np.kron((U @ U.conj().T).T, np.linalg.inv(Ce)) @ J)
    np.testing.assert_allclose(np.einsum("i,iab->ab", 0.5 * A[:, k] ** 2, info.M[:, k]),
                               direct, rtol=1e-9)
    p1, p2 = 0.5 * A**2, rng.uniform(0, 1e-3, size=A.shape)
    np.testing.assert_allclose(info.information(p1 + p2),
                               info.information(p1) + info.information(p2), rtol=1e-12)


def test_input_spectra_factor_against_the_estimators_U_R():
    """The estimator's aligned input spectra of a noise-free run: ``U_R U_R^H = 2 nu S
    diag(p) S^H`` (the factor of the information)."""
    d = CornerDesign.of(design_orthogonal(3, df=0.2, f_min=0.2, realizations=2, periods=2,
                                          rms=0.01, seed=4))
    frf = _frf(d, QUIET, transient="skip")
    U = np.moveaxis(frf.U_R, -1, 0)
    S = input_sensitivity3d(NOMINAL3D, d.f, d.fs)
    p = 0.5 * d.amplitudes**2
    expect = 6 * np.einsum("fij,jf,fkj->fik", S, p, np.conj(S))
    np.testing.assert_allclose(U @ np.conj(np.swapaxes(U, 1, 2)), expect,
                               rtol=0, atol=2e-3 * np.abs(expect).max())


def test_predicted_std_matches_the_corner_fit(pilot):
    """The flat design's predicted std from its own FRF's noise equals the std and the
    Cramer-Rao bound the corner fit reports within 20 %."""
    d, frf, fit = pilot
    info = design_information3d(CORNER_MODEL, fit.params, fit.free, d.f, d.fs,
                                noise_from_frf3d(frf), d.realizations, d.periods,
                                d.samples_per_period)
    pred = info.std(0.5 * d.amplitudes**2)
    std = np.array([fit.std[n] for n in fit.free])
    crb = np.array([fit.crb_std[n] for n in fit.free])
    np.testing.assert_allclose(pred / std, 1.0, atol=0.2)
    np.testing.assert_allclose(pred / crb, 1.0, atol=0.2)


# --------------------------------------------------------------------------- the optimizer


def test_one_block_equals_the_edge_optimizer_and_blocks_keep_their_budgets():
    rng = np.random.default_rng(2)
    X = rng.standard_normal((3, 12, 4, 4))
    M = np.einsum("bfij,bfkj->bfik", X, X)  # positive semidefinite, rank 4
    one = optimize_power_blocks(M[:1], np.array([2.0]), None, 0.01)
    ref = optimize_power(M[0], 2.0, None, 0.01)
    assert one.converged and ref.converged
    assert abs(one.value - ref.value) < 1e-7
    W = np.diag([1.0, 0.0, 1.0, 0.0])
    totals = np.array([1.0, 2.0, 0.5])
    floor = 0.01 * totals[:, None] / 12 * np.ones((3, 12))
    res = optimize_power_blocks(M, totals, W, floor)
    assert res.converged
    np.testing.assert_allclose(res.power.sum(1), totals, rtol=1e-12)
    assert np.all(res.power >= floor * (1 - 1e-12))
    # optimality on each block: no line's gain beats the block's mean gain of the
    # lines above the floor (a product of simplices: one multiplier per block)
    C = np.linalg.inv(np.einsum("bf,bfij->ij", res.power, M))
    g = np.einsum("ij,bfjk,kl,li->bf", C, M, C, W)
    for b in range(3):
        up = res.power[b] > floor[b] * 1.001
        lam = np.sum(g[b, up] * (res.power[b, up] - floor[b, up])) / np.sum(
            res.power[b, up] - floor[b, up])
        assert g[b].max() <= lam * (1 + 1e-4)
    # a single block's optimum is no worse than spreading its budget differently
    p_alt = res.power.copy()
    p_alt[1] = floor[1] + (totals[1] - floor[1].sum()) / 12
    assert res.value <= criterion_value(M.reshape(36, 4, 4), p_alt.reshape(-1), W)


def test_optimal_design_lowers_the_targets_at_equal_rms_per_wheel():
    opts = dict(df=0.25, f_min=0.25, realizations=2, periods=3, seed=2)
    names = ("Theta_11", "Theta_12", "c_1", "c_2", "c_3", "Theta_w_1", "C_w_1")
    o = optimal_design3d(CORNER_MODEL, NOMINAL3D, names, None, "targets", ("c_1", "c_2"),
                         floor=0.01, rms=[0.15, 0.1, 0.12], **opts)
    assert o.optimum.converged
    np.testing.assert_allclose(np.sqrt(0.5 * np.sum(o.design.amplitudes**2, axis=1)),
                               [0.15, 0.1, 0.12], rtol=1e-9)
    np.testing.assert_allclose(np.sqrt(0.5 * np.sum(o.flat.amplitudes**2, axis=1)),
                               [0.15, 0.1, 0.12], rtol=1e-9)
    i = [names.index(n) for n in ("c_1", "c_2")]
    assert np.all(o.std[i] < 0.9 * o.std_flat[i])
    assert o.value < o.value_flat
    assert not np.allclose(o.design.amplitudes[0], o.design.amplitudes[1])
    np.testing.assert_array_equal(o.design.phases, o.flat.phases)  # the same phases
    for k in ("optimized_criterion", "optimized_free", "optimized_outputs", "predicted_std",
              "predicted_std_flat", "optimized_budget"):
        assert k in o.design.extra
    # the design file's record gives the corner study its prediction
    settings = {"model": "corner", "fitted": list(CORNER_MODEL.outputs)}
    pred = study_prediction(CornerDesign.of(o.design), settings, names[::-1])
    np.testing.assert_allclose(pred.std, o.std[::-1])
    np.testing.assert_allclose(pred.std_flat, o.std_flat[::-1])
    assert study_prediction(o.design, {**settings, "model": "edge"}, names) is None
    # a peak limit the flat design meets but wheel 2's optimized spectrum does not (peak
    # 0.26 A): that wheel alone is scaled down, its flat comparison with it
    low = optimal_design3d(CORNER_MODEL, NOMINAL3D, names, None, "D", max_current=0.25,
                           **{**opts, "phases": "minimized"})
    assert low.rms_scale[1] < 0.97 and low.rms_scale[0] == low.rms_scale[2] == 1.0
    assert np.all(np.abs(low.design.r()).max(axis=(0, 1, 3)) <= 0.25)
    np.testing.assert_allclose(np.sum(low.design.amplitudes**2, axis=1),
                               np.sum(low.flat.amplitudes**2, axis=1), rtol=1e-9)


# --------------------------------------------------------------------------- the command


def test_cli_optimize_inputs3_writes_records_and_prints(cli, tmp_path, pilot):
    from cubli_sysid.io.design3d import read_any_design
    from cubli_sysid.io.fit_json import write_fit_json
    from cubli_sysid.io.frf_file import write_frf

    _, frf, fit = pilot
    write_frf(tmp_path / "frf3.h5", frf)
    write_fit_json(tmp_path / "fit3.json", fit)
    out = tmp_path / "opt3.h5"
    args = ("design", "--optimize", "--inputs", "3", "--noise-frf", tmp_path / "frf3.h5",
            "--realizations", "2", "--periods", "2", "--free", "Theta_12,c_1,c_2,C_w_1")
    r = cli(*args, "-o", out, "--target", "c_1,c_2", "--prior", tmp_path / "fit3.json")
    assert r.code == 0, r.stderr
    for text in ("predicted std", "c_1 *", "largest lines u3", "fit3.json", "frf3.h5",
                 "per wheel"):
        assert text in r.stdout, text
    d = read_any_design(out)
    assert d.inputs == 3 and d.amplitudes.shape == (3, d.f.size)
    assert d.extra["amplitude_source"] == "optimized"
    assert d.extra["optimized_free"] == ["Theta_12", "c_1", "c_2", "C_w_1"]
    assert d.extra["optimized_prior"] == "fit3.json"
    assert len(d.extra["optimized_noise_frf_sha256"]) == 64
    std, flat = np.asarray(d.extra["predicted_std"]), np.asarray(d.extra["predicted_std_flat"])
    assert std[1] < flat[1] and std[2] < flat[2]
    bad = [(("--prior", tmp_path / "fit3.json", "--inputs", "1"), "fit of the corner model"),
           (("--target", "l_h"), "'l_h' is not a free parameter"),
           (("--free", "Theta_12,Bogus"), "unknown parameter 'Bogus'"),
           (("--free", "Theta_11,Theta_22,Theta_33,Theta_12,Theta_13,Theta_23,c_1,c_2,c_3,"
             "Theta_w_1,Theta_w_2,Theta_w_3,C_w_1,C_w_2,C_w_3,K_m_1,K_m_2,K_m_3"),
            "not identifiable")]
    for extra, message in bad:
        a = list(args)
        if "--inputs" in extra:  # an edge --optimize with the corner fit as its prior
            a = ["design", "--optimize", "--realizations", "2", "--periods", "2"]
        r = cli(*a, *extra, "-o", tmp_path / "x.h5")
        assert r.code == 2 and message in r.stderr, (extra, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.h5").exists()


def test_cli_inputs3_refuses_an_edge_noise_frf(cli, tmp_path):
    from cubli_sysid.edge import NOMINAL
    from cubli_sysid.edge.simulation import simulate_edge_batch
    from cubli_sysid.excitation.design import design_multisine
    from cubli_sysid.frf.estimator import estimate_frf
    from cubli_sysid.io.frf_file import write_frf

    d = design_multisine(realizations=2, periods=2, seed=1)
    sim = simulate_edge_batch([d], [1], NOMINAL)[0]
    write_frf(tmp_path / "edge.h5", estimate_frf(d, sim.experiment.realizations))
    r = cli("design", "--optimize", "--inputs", "3", "--noise-frf", tmp_path / "edge.h5",
            "-o", tmp_path / "x.h5")
    assert r.code == 2 and "needs a corner FRF" in r.stderr
    assert not (tmp_path / "x.h5").exists()


def test_corner_study_of_an_optimized_design_gets_its_prediction(tmp_path):
    """``montecarlo`` of a ``design --optimize --inputs 3`` file: the study finds the
    design's predicted std for its free parameters (and none for another free set)."""
    from cubli_sysid.io.design3d import write_design3d
    from cubli_sysid.workflows.montecarlo import run_study

    names = ("Theta_12", "c_1", "c_2", "C_w_1")
    o = optimal_design3d(CORNER_MODEL, NOMINAL3D, names, None, "targets", ("c_1",),
                         df=0.25, f_min=0.25, realizations=2, periods=7, seed=4)
    path = write_design3d(tmp_path / "opt3.h5", o.design)
    res = run_study(path, tmp_path / "study.h5", workers=0, runs=2, seed=1,
                    fit_options=["free=" + ",".join(names)])
    assert np.all(res.study.runs.status == 1)
    pred = study_prediction(res.study.design, res.study.settings, res.study.runs.free)
    assert pred is not None
    np.testing.assert_allclose(pred.std, o.std)
    assert study_prediction(res.study.design, res.study.settings, names[:3]) is None
