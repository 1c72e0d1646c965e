"""The report of a corner fit: tensor table, principal axes, balance point, the Fig. 8 grid
with the fitted model, and the controller comparison."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cubli_sysid.corner import CornerDesign, CornerSettings, simulate_corner
from cubli_sysid.corner.fitparams import FIT_PARAM3D_INFO, FIT_PARAMETERS3D, value3d
from cubli_sysid.corner.inertia import equilibrium_from_c, principal_axes
from cubli_sysid.excitation.orthogonal import design_orthogonal
from cubli_sysid.io.corner_log import write_corner_hdf5
from cubli_sysid.io.params import load_nominal3d
from cubli_sysid.report.corner import build_corner_report, collect_corner_report, fit_covariance
from cubli_sysid.workflows.demo_corner import demo_truth3d
from cubli_sysid.workflows.estimate import estimate_logs


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A short corner experiment of the demo's true plant, its FRF, and a fit document
    holding the truth with made-up std and correlations (the report's input, not a fit)."""
    tmp = tmp_path_factory.mktemp("corner-report")
    nominal = load_nominal3d()
    truth = demo_truth3d(nominal)
    d = CornerDesign.of(design_orthogonal(3, fs=50.0, f_min=0.5, f_max=5.0, df=0.5,
                                          realizations=2, periods=2, transient_periods=1,
                                          rms=0.15, seed=2))
    res = simulate_corner(truth, d, CornerSettings(lead_in=1.0), seed=3,
                          controller_params=nominal, engine="numba")
    write_corner_hdf5(tmp / "c.h5", res)
    after = simulate_corner(truth, d, CornerSettings(lead_in=1.0), seed=3,
                            controller_params=truth, engine="numba")
    write_corner_hdf5(tmp / "after.h5", after)
    other = simulate_corner(nominal, d, CornerSettings(lead_in=1.0), seed=3, engine="numba")
    write_corner_hdf5(tmp / "other-plant.h5", other)
    frf = estimate_logs([tmp / "c.h5"], output=tmp / "frf3.h5",  # two grids, not three
                        outputs=("beta", "gamma", "omega_h1", "omega_h2", "omega_h3"))
    free = [n for n in FIT_PARAMETERS3D if not n.startswith("K_m")]
    std = np.array([abs(value3d(truth, n)) * 3e-3 for n in free])
    corr = np.eye(len(free))
    corr[0, 3] = corr[3, 0] = 0.5  # Theta_11 with Theta_12
    params = {n: {"value": value3d(truth, n), "std": float(std[free.index(n)])
                  if n in free else None, "unit": FIT_PARAM3D_INFO[n][0], "free": n in free,
                  "nominal": value3d(nominal, n)} for n in FIT_PARAMETERS3D}
    fit = {"schema": "cubli-sysid/fit", "schema_version": 1, "model_name": "corner",
           "parameters": params, "correlation": {"names": free, "matrix": corr.tolist()},
           "covariance": {"names": free, "matrix": (corr * np.outer(std, std)).tolist()},
           "cost": 100.0, "expected_cost": 98.0, "cost_std": 9.0, "verdict": "consistent",
           "outputs": list(frf.outputs), "lines": [int(k) for k in frf.lines],
           "converged": True, "weight": "element variances", "warnings": []}
    (tmp / "fit3.json").write_text(json.dumps(fit))
    return {"dir": tmp, "frf": frf, "fit": fit, "truth": truth, "free": free, "std": std}


def test_fit_covariance_takes_the_free_block_and_zero_for_fixed(files):
    fit = files["fit"]
    C = fit_covariance(fit, ["Theta_11", "Theta_12", "K_m_1"])
    s = files["std"]
    assert C[0, 0] == pytest.approx(s[0] ** 2) and C[0, 1] == pytest.approx(0.5 * s[0] * s[3])
    assert C[2, 2] == 0 and C[0, 2] == 0
    no_cov = {k: v for k, v in fit.items() if k != "covariance"}
    assert np.allclose(fit_covariance(no_cov, ["Theta_11", "Theta_12"]), C[:2, :2])


def test_corner_fit_report_tables_and_figures(files):
    frf, fit, truth = files["frf"], files["fit"], files["truth"]
    t = np.arange(200) / 50.0
    runs = {name: {"tilt_deg": np.full(200, v), "omega_w": np.full(200, 2 * v),
                   "metrics": {"tilt_rms_deg": v, "tilt_max_deg": v, "omega_w_rms": 2 * v,
                               "omega_h_rms": 0.01, "u_rms": 0.1}}
            for name, v in (("nominal LQR", 0.08), ("redesigned LQR", 0.06))}
    content = build_corner_report(frf, fit, truth=truth,
                                  comparison={"t": t, "runs": runs, "note": "a note"})
    keys = [s.key for s in content.sections]
    assert keys.index("frf") < keys.index("fit-grid") < keys.index("tensor") < \
        keys.index("controller")
    tables = {tb.key: tb for tb in content.tables}
    tensor = tables["tensor"]
    assert [r[0] for r in tensor.rows] == ["Theta_11", "Theta_22", "Theta_33", "Theta_12",
                                           "Theta_13", "Theta_23"]
    # the truth is the value here: z = 0; its shift from nominal in std of the estimate
    row = dict(zip(tensor.header, tensor.rows[3], strict=True))
    assert float(row["(value-truth)/std"]) == 0.0
    shift = (value3d(truth, "Theta_12") - fit["parameters"]["Theta_12"]["nominal"]) / \
        fit["parameters"]["Theta_12"]["std"]
    assert float(row["(truth-nominal)/std"]) == pytest.approx(shift, rel=5e-3)
    axes = tables["principal-axes"]
    pa = principal_axes([value3d(truth, n) for n in files["free"][:6]])
    for k in range(3):
        r = dict(zip(axes.header, axes.rows[k], strict=True))
        assert float(r["moment [kg m^2]"]) == pytest.approx(pa.moments[k], rel=1e-4)
        assert float(r["angle to true axis [deg]"]) == pytest.approx(0.0, abs=1e-6)
    bp = dict((r[0], r) for r in tables["balance-point"].rows)
    eq = np.degrees(equilibrium_from_c(truth.c))
    assert float(bp["balance point pitch beta0 [deg]"][1]) == pytest.approx(eq[0], abs=1e-3)
    assert float(bp["balance point roll gamma0 [deg]"][1]) == pytest.approx(eq[1], abs=1e-3)
    ctrl = content.section("controller")
    assert "tilt rms -25.0 %" in " ".join(ctrl.paragraphs)
    kinds = {p.kind for p in content.plots}
    assert {"frf_grid_model", "balance", "correlation", "frf_grid"} <= kinds
    from cubli_sysid.plots import PLOTTERS

    for p in content.plots:  # the new kinds draw (the whole page is rendered by the CLI test)
        if p.kind in ("frf_grid_model", "balance"):
            assert PLOTTERS[p.kind](**p.data).axes


def test_report_command_takes_a_corner_fit(files, cli):
    d = files["dir"]
    out = d / "r.html"
    r = cli("report", d / "frf3.h5", d / "fit3.json", "--experiment", d / "c.h5", "-o", out)
    assert r.code == 0, r.stderr
    text = out.read_text()
    assert "Inertia tensor about the pivot" in text and "true moment" in text
    assert "Principal moments" in text and "Fig. 8 grid with the fitted model" in text
    content = collect_corner_report(d / "frf3.h5", files["frf"], d / "fit3.json")
    assert "controller" not in [s.key for s in content.sections]


def test_report_compares_controllers_from_logs(files, cli):
    """`report --compare`: the runs of one plant under two controllers, measured from the
    plant's true balance point (the same numbers as the balancing metrics)."""
    from cubli_sysid.corner.balancing import balance_metrics
    from cubli_sysid.io.corner_log import read_corner_hdf5

    d = files["dir"]
    content = collect_corner_report(d / "frf3.h5", files["frf"], d / "fit3.json", d / "c.h5",
                                    compare=[d / "after.h5"])
    table = next(t for t in content.tables if t.key == "controller-rms")
    assert [r[0] for r in table.rows] == ["c.h5", "after.h5"]
    for row, name in zip(table.rows, ("c.h5", "after.h5"), strict=True):
        run = read_corner_hdf5(d / name)
        m = balance_metrics(files["truth"], run.truth, run.realizations, skip=100)
        assert float(row[1]) == pytest.approx(m.tilt_rms_deg, rel=1e-3)
        assert float(row[3]) == pytest.approx(m.omega_w_rms, rel=1e-3)
    assert float(table.rows[1][1]) < float(table.rows[0][1])  # the truth's LQR balances better
    assert "integrators" in " ".join(content.section("controller").paragraphs)
    r = cli("report", d / "frf3.h5", d / "fit3.json", "--compare", d / "after.h5", "-o",
            d / "x.html")
    assert r.code == 2 and "--compare needs --experiment" in r.stderr
    r = cli("report", d / "frf3.h5", d / "fit3.json", "--experiment", d / "c.h5", "--compare",
            d / "other-plant.h5", "-o", d / "x.html")
    assert r.code == 2 and "same plant" in r.stderr and not (d / "x.html").exists()


def test_design_controller_takes_a_corner_fit_json(files, cli):
    from cubli_sysid.corner.control import lqr_corner
    from cubli_sysid.io.controller import read_controller

    d = files["dir"]
    r = cli("design-controller", d / "fit3.json", "-o", d / "lqr.toml")
    assert r.code == 0, r.stderr
    cf = read_controller(d / "lqr.toml")
    ref = lqr_corner(files["truth"])  # the fit document holds the truth's values
    assert np.allclose(cf.lqr.K, ref.K, rtol=1e-7, atol=1e-7)
    assert np.allclose(cf.lqr.phi0, ref.phi0, atol=1e-12) and cf.source == "fit3.json"
    edge = dict(files["fit"], model_name="edge",
                parameters={"Theta": {"value": 5.4e-3, "std": 1e-5, "free": True}})
    (d / "edge-fit.json").write_text(json.dumps(edge))
    r = cli("design-controller", d / "edge-fit.json", "-o", d / "lqr2.toml")
    assert r.code == 2 and "corner fit" in r.stderr and not (d / "lqr2.toml").exists()
