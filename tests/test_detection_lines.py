"""Nonlinear-distortion detection at the design's unexcited (detection) lines."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from cubli_sysid.edge.control import lqr_edge
from cubli_sysid.edge.model import discretize
from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.frf.estimator import estimate_frf, frf_summary

SIGNALS = ("u", "theta_h", "omega_h", "omega_w")


@pytest.fixture(scope="module")
def design():
    """Random-odd design (fs 50 Hz, df 0.1 Hz): 17 excited lines; 8 odd and 25 even detection
    lines."""
    return design_multisine(fs=50, f_min=0.1, f_max=5, df=0.1, realizations=3, periods=4,
                            transient_periods=1, lines="random-odd", seed=1)


def closed_loop(design, cubic: float = 0.0, square: float = 0.0, seed: int = 0):
    """Plain sample-by-sample simulation of the delay-free linear discrete LQR loop.

    ``x[k+1] = A_d x[k] + B_d i[k]``, measured ``y = x + v``, command ``u = r - K y``,
    applied current ``i = u + square u^2 + cubic u^3 + w``. Returns the realizations
    (dicts of r, u and the three outputs), sample 0 = first transient sample.
    """
    P, Pt, R = design.periods, design.transient_periods, design.realizations
    dm = discretize(NOMINAL, design.fs, tau=0.0)
    K = np.asarray(lqr_edge(NOMINAL, design.fs).K)
    r = np.tile(design.r(), (1, Pt + P))
    L = r.shape[1]
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((L, R, 3)) * np.array([2e-5, 2e-4, 2e-2])
    w = 1e-3 * rng.standard_normal((L, R))
    x = np.zeros((R, 3))
    Y = np.empty((L, R, 3))
    U = np.empty((L, R))
    for t in range(L):
        y = x + v[t]
        u = r[:, t] - y @ K
        i_app = u + square * u**2 + cubic * u**3 + w[t]
        Y[t], U[t] = y, u
        x = x @ dm.A_d.T + i_app[:, None] * dm.B_d[None, :]
    return [{"r": r[i], "u": U[:, i], "theta_h": Y[:, i, 0], "omega_h": Y[:, i, 1],
             "omega_w": Y[:, i, 2]} for i in range(R)]


def test_design_has_odd_and_even_detection_lines(design):
    det = design.detection_lines
    assert np.all(design.lines % 2 == 1)
    assert (det % 2 == 1).sum() >= 6 and (det % 2 == 0).sum() >= 20
    assert not set(det.tolist()) & set(design.lines.tolist())


def test_power_and_noise_match_plain_loops():
    """Explicit DFT sums and loops over realizations, periods and bins."""
    d = design_multisine(fs=50, f_min=0.5, f_max=4, df=0.5, realizations=3, periods=3,
                         transient_periods=1, lines="random-odd", seed=3)
    N, P, Pt, R = d.samples_per_period, d.periods, d.transient_periods, d.realizations
    rng = np.random.default_rng(7)
    L = (Pt + P) * N
    rz = []
    for i in range(R):
        r = np.tile(d.r()[i], Pt + P)
        rz.append({"r": r, "u": r + 0.01 * rng.standard_normal(L),
                   "y": 0.3 * r + 0.2 * r**2 - 0.5 * r**3 + 0.002 * rng.standard_normal(L)})
    frf = estimate_frf(d, rz, outputs=("y",))
    det = frf.detection
    assert det is not None and det.signals == ("u", "y")
    assert np.array_equal(det.lines, d.detection_lines)
    for j, s in enumerate(("u", "y")):
        for m, k in enumerate(d.detection_lines.tolist()):
            pw = 0.0
            nv = 0.0
            for i in range(R):
                X = []
                for p in range(P):
                    acc = 0j
                    for t in range(N):
                        acc += rz[i][s][(Pt + p) * N + t] * cmath.exp(-2j * math.pi * k * t / N)
                    X.append(2 * acc / N)
                mean = sum(X) / P
                pw += abs(mean) ** 2 / R
                nv += sum(abs(x - mean) ** 2 for x in X) / (P - 1) / P / R
            assert det.power[j, m] == pytest.approx(pw, rel=1e-9)
            assert det.noise[j, m] == pytest.approx(nv, rel=1e-9)
    assert np.allclose(det.f, d.detection_lines * d.fs / N)
    # the square term shows at even lines, the cubic one at odd lines, in y only
    s = det.summary()
    assert s["y"]["even_db"] > 10 and s["y"]["odd_db"] > 10
    assert abs(s["u"]["even_db"]) < 4 and abs(s["u"]["odd_db"]) < 4


def test_no_detection_lines_no_detection(design):
    full = design_multisine(fs=50, f_min=0.5, f_max=4, df=0.5, realizations=2, periods=3,
                            transient_periods=1, seed=3)
    assert full.detection_lines.size == 0
    frf = estimate_frf(full, closed_loop(full))
    assert frf.detection is None
    assert "detection" not in frf_summary(frf)


def test_linear_loop_near_zero_db(design):
    frf = estimate_frf(design, closed_loop(design, seed=1))
    det = frf.detection
    r = det.ratio_db
    # over 20 seeds x 4 signals: all-line median within 1.85 dB, odd-line median (8 lines)
    # in [-3.2, 1.8] dB, even-line median (25 lines) within 1.9 dB
    for j, name in enumerate(SIGNALS):
        assert abs(np.median(r[j])) < 2.0, name
        v = det.summary()[name]
        assert abs(v["odd_db"]) < 4 and abs(v["even_db"]) < 2.5, (name, v)
    s = frf_summary(frf)["outputs"]
    assert set(s["theta_h"]) >= {"detection_odd_db", "detection_even_db"}


def test_cubic_raises_odd_lines_only(design):
    # over 20 seeds: odd-line medians >= 7.1 dB, even-line medians within 1.9 dB
    frf = estimate_frf(design, closed_loop(design, cubic=1.0, seed=1))
    s = frf.detection.summary()
    for name in SIGNALS:
        assert s[name]["odd_db"] > 6, (name, s[name])
        assert abs(s[name]["even_db"]) < 2, (name, s[name])


def test_square_raises_even_lines(design):
    frf = estimate_frf(design, closed_loop(design, square=0.5, seed=1))
    s = frf.detection.summary()
    for name in SIGNALS:
        assert s[name]["even_db"] > 6, (name, s[name])


def test_simulator_without_friction_near_zero_db(design):
    from cubli_sysid.edge.simulation import SimSettings, simulate_edge

    sim = simulate_edge(design, settings=SimSettings(coulomb=0.0), seed=2)
    det = estimate_frf(design, sim.experiment.realizations).detection
    for j, name in enumerate(SIGNALS):
        assert abs(np.median(det.ratio_db[j])) < 2, name


def test_frf_file_round_trip(design, tmp_path):
    from cubli_sysid.io.frf_file import read_frf, write_frf

    frf = estimate_frf(design, closed_loop(design, cubic=1.0, seed=2))
    p = write_frf(tmp_path / "frf.h5", frf, design=design)
    back = read_frf(p)
    a, b = frf.detection, back.detection
    assert b.signals == a.signals
    for name in ("lines", "f", "power", "noise"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    import h5py

    with h5py.File(p) as fh:
        assert fh["frf/detection/power"].shape == (4, design.detection_lines.size)
    # without detection lines, no group and None back
    from dataclasses import replace

    p2 = write_frf(tmp_path / "frf2.h5", replace(frf, detection=None))
    with h5py.File(p2) as fh:
        assert "detection" not in fh["frf"]
    assert read_frf(p2).detection is None


def test_report_has_detection_figure(design, tmp_path):
    from dataclasses import replace

    from cubli_sysid.report.build import build_report
    from cubli_sysid.report.render import render_html

    frf = estimate_frf(design, closed_loop(design, cubic=1.0, seed=3))
    content = build_report(frf, design=design)
    sec = content.section("detection")
    assert [p.kind for p in sec.plots] == ["detection"]
    tab = sec.tables[0]
    assert [row[0] for row in tab.rows] == list(SIGNALS)
    assert float(tab.rows[1][1]) > 6
    html = render_html(content, dpi=40)
    assert 'id="detection"' in html
    plain = build_report(replace(frf, detection=None), design=design)
    assert all(p.kind != "detection" for p in plain.plots)
    assert all(s.key != "detection" for s in plain.sections)


def test_estimate_cli_prints_detection(design, tmp_path, cli):
    from cubli_sysid.experiment import SIGNAL_UNITS, Experiment
    from cubli_sysid.io.frf_file import read_frf
    from cubli_sysid.io.hdf5 import write_experiment

    exp = Experiment(design=design, realizations=closed_loop(design, cubic=1.0, seed=4),
                     fs=design.fs, units=dict(SIGNAL_UNITS), metadata={})
    write_experiment(tmp_path / "exp.h5", exp)
    res = cli("estimate", str(tmp_path / "exp.h5"), "-o", str(tmp_path / "frf.h5"))
    assert res.code == 0, res.stderr
    assert "detection lines" in res.stdout
    assert read_frf(tmp_path / "frf.h5").detection is not None
