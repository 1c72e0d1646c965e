"""The corner controller file, `design-controller`, `simulate --controller`, the balancing
metrics and the principal axes of the inertia tensor with their uncertainty."""

from __future__ import annotations

import numpy as np
import pytest

from cubli_sysid.corner import CornerDesign, CornerSettings, simulate_corner
from cubli_sysid.corner.balancing import balance_metrics, tilt_from_balance_deg
from cubli_sysid.corner.control import closed_loop_radius, lqr_corner
from cubli_sysid.corner.fitparams import THETA_ENTRIES, value3d
from cubli_sysid.corner.inertia import (
    equilibrium_from_c,
    equilibrium_with_cov,
    principal_axes,
    theta_matrix,
)
from cubli_sysid.corner.model import corner_equilibrium
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.orthogonal import design_orthogonal
from cubli_sysid.io.controller import (
    ControllerFile,
    format_controller,
    lqr_from_scales,
    read_controller,
    write_controller,
)
from cubli_sysid.io.params import load_nominal3d, nominal3d_path
from cubli_sysid.models import get_model
from cubli_sysid.workflows.controller import design_controller
from cubli_sysid.workflows.demo_corner import demo_truth3d


@pytest.fixture(scope="module")
def nominal():
    return load_nominal3d()


@pytest.fixture(scope="module")
def truth(nominal):
    return demo_truth3d(nominal)


def _write_params(path, p):
    path.write_text(get_model("corner").format(p, "test plant"), encoding="utf-8")
    return path


def _short_design(seed=1):
    return CornerDesign.of(design_orthogonal(3, fs=50.0, f_min=0.5, f_max=5.0, df=0.5,
                                             realizations=2, periods=2, transient_periods=1,
                                             rms=0.15, seed=seed))


def test_demo_truth_is_off_nominal_with_cross_couplings_and_stabilised(nominal, truth):
    for n in ("Theta_12", "Theta_13", "Theta_23"):
        rel = abs(value3d(truth, n) / value3d(nominal, n) - 1)
        assert 0.02 < rel < 0.06
    cos = truth.c @ nominal.c / np.linalg.norm(truth.c) / np.linalg.norm(nominal.c)
    assert np.degrees(np.arccos(cos)) == pytest.approx(4.0, abs=1e-9)
    assert np.linalg.norm(truth.c) / np.linalg.norm(nominal.c) == pytest.approx(1.03)
    assert closed_loop_radius(truth, lqr_corner(nominal)) < 0.97


def test_controller_file_round_trip(nominal, truth, tmp_path):
    scales = {"tilt": 0.03, "omega_h": 0.4, "omega_w": 4.0, "integral": 1.5, "u": 0.8}
    lqr = lqr_from_scales(truth, 40.0, scales)
    cf = ControllerFile(lqr, truth, scales, "truth.toml", "ab" * 32, "a test")
    path = write_controller(tmp_path / "lqr.toml", cf)
    back = read_controller(path)
    assert np.array_equal(back.lqr.K, lqr.K) and np.array_equal(back.lqr.K_i, lqr.K_i)
    assert np.array_equal(back.lqr.phi0, lqr.phi0) and back.lqr.fs == 40.0
    assert back.lqr.integrator and back.scales == scales and back.gains_match_design
    assert np.allclose(np.sort_complex(back.lqr.closed_loop_poles),
                       np.sort_complex(lqr.closed_loop_poles), atol=1e-12)
    for name in ("Theta", "c", "Theta_w", "C_w", "K_m"):
        assert np.allclose(getattr(back.params, name), getattr(truth, name), rtol=1e-15,
                           atol=0)
    assert back.source == "truth.toml" and back.description == "a test"
    # the balance point of the design parameters, not the nominal one
    assert np.allclose(back.lqr.phi0, corner_equilibrium(truth))
    # hand-edited gains are used as written, and said to differ from the design
    k0 = float(lqr.K_i[0, 0])
    text = path.read_text().replace(f"K_i = [[{k0!r}", f"K_i = [[{1.1 * k0!r}")
    assert text != path.read_text()
    edited = tmp_path / "edited.toml"
    edited.write_text(text)
    e = read_controller(edited)
    assert not e.gains_match_design and e.lqr.K_i[0, 0] == pytest.approx(1.1 * lqr.K_i[0, 0])
    with pytest.raises(CubliError):
        write_controller(path, cf)  # exists, no force
    plain = lqr_from_scales(truth, 50.0, {}, integrator=False)
    p2 = write_controller(tmp_path / "plain.toml", ControllerFile(plain, truth, scales))
    b2 = read_controller(p2)
    assert not b2.lqr.integrator and np.array_equal(b2.lqr.K, plain.K)
    assert not b2.lqr.K_i.any() and not b2.gains_match_design  # other scales than written
    assert np.allclose(np.abs(b2.lqr.closed_loop_poles).max(),
                       np.abs(plain.closed_loop_poles).max(), rtol=1e-12)


def test_controller_file_refuses_bad_documents(nominal, tmp_path):
    lqr = lqr_from_scales(nominal, 50.0, {})
    text = format_controller(ControllerFile(lqr, nominal, {"tilt": 0.02, "omega_h": 0.5,
                                                           "omega_w": 5.0, "integral": 2.0,
                                                           "u": 1.0}))
    cases = {
        "schema": (text.replace("corner-controller", "corner-params"), "not a corner controller"),
        "version": (text.replace("schema_version = 1", "schema_version = 7"), "schema_version"),
        "shape": (text.replace("K_i = [[", "K_i = [[1.0, "), "K_i must be"),
        "unstable": (text.replace(f", {float(lqr.K[0, 1])!r}, ", f", {-float(lqr.K[0, 1])!r}, "),
                     "do not stabilise their own design model"),
        "scale": (text.replace("tilt = 0.02", "tilt = -0.02"), "LQR scale tilt"),
    }
    for key, (bad, msg) in cases.items():
        p = tmp_path / f"{key}.toml"
        p.write_text(bad)
        with pytest.raises(CubliError, match=msg):
            read_controller(p)


def test_design_controller_cli_and_its_errors(cli, tmp_path):
    out = tmp_path / "lqr.toml"
    r = cli("design-controller", nominal3d_path(), "-o", out, "--fs", "40", "--tilt", "0.03")
    assert r.code == 0, r.stderr
    assert "-35.264, 45.000" in r.stdout and out.is_file()
    cf = read_controller(out)
    assert cf.lqr.fs == 40.0 and cf.scales["tilt"] == 0.03 and cf.gains_match_design
    edge = nominal3d_path().with_name("cubli-edge-nominal.toml")
    for args, msg in (
        ((nominal3d_path(), "-o", out), "exists"),
        ((tmp_path / "none.toml", "-o", tmp_path / "a.toml"), "not found"),
        ((edge, "-o", tmp_path / "a.toml"), "edge parameter file"),
        ((out, "-o", tmp_path / "a.toml"), "controller file already"),
        ((nominal3d_path(), "-o", tmp_path / "a.txt"), "must end in .toml"),
        ((nominal3d_path(), "-o", tmp_path / "a.toml", "--omega-w", "0"), "omega_w"),
        ((nominal3d_path(), "-o", tmp_path / "a.toml", "--fs", "-1"), "fs"),
    ):
        r = cli("design-controller", *args)
        assert r.code == 2 and msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lqr.toml"]


def test_simulate_with_a_controller_file(cli, nominal, tmp_path):
    from cubli_sysid.workflows.simulate import run_corner_simulation

    lqr = tmp_path / "lqr.toml"
    design_controller(nominal3d_path(), lqr)
    st = CornerSettings(duration=0.6, initial_offset_deg=(1.0, 0.0))
    ra = run_corner_simulation(tmp_path / "a.h5", settings=st, seed=4, controller_path=lqr)
    rb = run_corner_simulation(tmp_path / "b.h5", settings=st, seed=4,
                               controller_params_path=lqr)  # told by its schema
    rc = run_corner_simulation(tmp_path / "c.h5", settings=st, seed=4)  # designed inside
    for name in ("u1", "u2", "u3", "beta", "omega_w3"):
        assert np.array_equal(ra.realizations[0][name], rb.realizations[0][name])
        assert np.allclose(ra.realizations[0][name], rc.realizations[0][name], rtol=0,
                           atol=1e-9)
    base = ("simulate", "--mode", "corner", "--duration", "0.2", "--seed", "4")
    r = cli(*base, "-o", tmp_path / "d.h5", "--controller", lqr)
    assert r.code == 0 and "wrote" in r.stdout, r.stderr
    r = cli(*base, "-o", tmp_path / "e.h5", "--controller", lqr, "--no-integrator")
    assert r.code == 2 and "do not apply with --controller" in r.stderr
    # a controller designed on a plant whose centre of mass is 20 deg off: refused, one line
    # (its housing centre of mass turned 40 deg)
    k = np.array([1.0, -1.0, 0.0]) / np.sqrt(2)
    th = np.radians(40.0)
    r0 = np.asarray(nominal.r_h)
    r_h = r0 * np.cos(th) + np.cross(k, r0) * np.sin(th) + k * (k @ r0) * (1 - np.cos(th))
    far = _write_params(tmp_path / "far.toml", nominal.replace(r_h=r_h))
    lqr_far = tmp_path / "lqr-far.toml"
    design_controller(far, lqr_far)
    r = cli(*base, "-o", tmp_path / "f.h5", "--controller", lqr_far)
    assert r.code == 2 and "does not stabilise" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    lqr40 = tmp_path / "lqr40.toml"
    design_controller(nominal3d_path(), lqr40, fs=40.0)
    r = cli(*base, "-o", tmp_path / "g.h5", "--controller", lqr40)
    assert r.code == 2 and "runs at 40 Hz" in r.stderr
    assert not (tmp_path / "e.h5").exists() and not (tmp_path / "f.h5").exists()


def test_tilt_is_measured_from_the_true_balance_point(truth):
    phi0 = corner_equilibrium(truth)
    assert tilt_from_balance_deg(truth, phi0[1], phi0[2]) == pytest.approx(0.0, abs=1e-6)
    d = np.radians(0.5)
    assert tilt_from_balance_deg(truth, phi0[1] + d, phi0[2]) == pytest.approx(0.5, rel=1e-3)


def test_the_controller_designed_on_the_truth_balances_better(nominal, truth):
    """Same excitation and noise on the off-nominal plant: the LQR of the true parameters
    gives a lower tilt rms (from the true balance point) and wheel-speed rms."""
    d = _short_design()
    st = CornerSettings(lead_in=1.0)
    runs = {}
    for key, p in (("nominal", nominal), ("truth", truth)):
        res = simulate_corner(truth, d, st, seed=3, controller_params=p, engine="numba")
        runs[key] = balance_metrics(truth, res.truth, res.realizations, skip=100)
    n, t = runs["nominal"], runs["truth"]
    assert t.tilt_rms_deg < 0.97 * n.tilt_rms_deg
    assert t.omega_w_rms < 0.97 * n.omega_w_rms
    # the integrators find the true balance point either way: no steady offset
    assert max(abs(v) for v in n.tilt_mean_deg + t.tilt_mean_deg) < 0.02
    # without them the nominal LQR holds the nominal balance point, 4 deg off, and falls
    with pytest.raises(CubliError, match="fell"):
        simulate_corner(truth, d, CornerSettings(lead_in=1.0, integrator=False), seed=3,
                        controller_params=nominal, engine="numba")


def _theta6(p):
    return np.array([value3d(p, n) for n in THETA_ENTRIES])


def test_principal_axes_std_against_monte_carlo(truth):
    t6 = _theta6(truth)
    rng = np.random.default_rng(0)
    A = rng.standard_normal((6, 6))
    cov = A @ A.T * (2e-5) ** 2 / 6
    pa = principal_axes(t6, cov)
    lam, V = np.linalg.eigh(theta_matrix(t6))
    assert np.allclose(pa.moments, lam) and np.allclose(np.abs(pa.axes), np.abs(V))
    X = rng.multivariate_normal(t6, cov, 6000)
    lams, axes = [], []
    for x in X:
        w, U = np.linalg.eigh(theta_matrix(x))
        lams.append(w)
        axes.append(U * np.sign(np.sum(U * pa.axes, axis=0)))
    lams, axes = np.array(lams), np.array(axes)
    assert np.allclose(lams.std(0) / pa.moments_std, 1.0, atol=0.05)
    assert np.allclose(axes.std(0) / pa.axes_std, 1.0, atol=0.06)
    ang = np.degrees(np.arccos(np.clip(np.abs(np.einsum("nik,ik->nk", axes, pa.axes)), 0, 1)))
    assert np.allclose(np.sqrt(np.mean(ang ** 2, 0)) / pa.axes_std_deg, 1.0, atol=0.06)
    assert np.all(pa.resolved())


def test_principal_axes_derivatives_against_finite_differences(truth):
    t6 = _theta6(truth)
    pa = principal_axes(t6, np.eye(6))  # unit covariance: cov = J J'
    h = 1e-9
    J = np.zeros((3, 6))
    for e in range(6):
        d = np.zeros(6)
        d[e] = h
        J[:, e] = (np.linalg.eigvalsh(theta_matrix(t6 + d))
                   - np.linalg.eigvalsh(theta_matrix(t6 - d))) / (2 * h)
    assert np.allclose(pa.moments_cov, J @ J.T, rtol=1e-5, atol=1e-12)


def test_degenerate_nominal_tensor_has_unresolved_axes(nominal):
    pa = principal_axes(_theta6(nominal), np.eye(6) * 1e-10)
    assert pa.resolved().tolist() == [True, False, False]
    assert np.allclose(np.abs(pa.axes[:, 0]), 1 / np.sqrt(3))  # the cube's diagonal


def test_equilibrium_std_against_monte_carlo(truth):
    rng = np.random.default_rng(1)
    cov = np.diag([1e-3, 2e-3, 1.5e-3]) ** 2
    eq, ecov = equilibrium_with_cov(truth.c, cov)
    assert np.allclose(eq, corner_equilibrium(truth)[1:], atol=1e-12)
    C = rng.multivariate_normal(truth.c, cov, 8000)
    E = np.array([equilibrium_from_c(c) for c in C])
    assert np.allclose(E.std(0) / np.sqrt(np.diag(ecov)), 1.0, atol=0.04)


def test_design_controller_reads_a_fitted_parameter_file(truth, tmp_path):
    p = _write_params(tmp_path / "fitted.toml", truth)
    cf = design_controller(p, tmp_path / "lqr.toml")
    ref = lqr_corner(truth)
    assert np.allclose(cf.lqr.K, ref.K, rtol=1e-9, atol=1e-9)
    assert np.allclose(cf.lqr.phi0, corner_equilibrium(truth))


def test_edited_balance_point_is_flagged_and_a_too_slow_rate_refused(nominal, truth,
                                                                     tmp_path):
    from cubli_sysid.io.controller import check_scales

    scales = check_scales({})  # the defaults
    lqr = lqr_from_scales(truth, 50.0, scales)
    path = write_controller(tmp_path / "lqr.toml",
                            ControllerFile(lqr, truth, scales, "truth.toml"))
    doc = path.read_text()
    p0 = float(lqr.phi0[1])
    assert f"{p0!r}" in doc
    edited = tmp_path / "edited.toml"
    edited.write_text(doc.replace(f"{p0!r}", f"{p0 + 0.1!r}", 1))
    e = read_controller(edited)
    assert e.lqr.phi0[1] == pytest.approx(p0 + 0.1) and not e.gains_match_design
    assert read_controller(path).gains_match_design
    for fs in (0.001, 0.05):  # the unstable corner cannot be held that slowly
        with pytest.raises(CubliError, match=f"no controller can be designed at fs = {fs:g}"):
            lqr_corner(nominal, fs)
