"""The report of a MIMO FRF: Fig. 8 for every pair as a grid, condition number, wheels."""

from __future__ import annotations

import warnings

import pytest

from cubli_sysid.corner import CornerDesign, CornerSettings, simulate_corner
from cubli_sysid.excitation.orthogonal import design_orthogonal
from cubli_sysid.io.corner_log import write_corner_hdf5
from cubli_sysid.plots import PLOTTERS
from cubli_sysid.report.build import collect_report
from cubli_sysid.workflows.estimate import estimate_logs


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mimo-report")
    d = CornerDesign.of(design_orthogonal(3, fs=50.0, f_min=1.0, f_max=5.0, df=1.0,
                                          realizations=2, periods=3, transient_periods=1,
                                          rms=0.1, seed=2, lines="odd"))
    res = simulate_corner(design=d, settings=CornerSettings(lead_in=2.0), seed=3)
    write_corner_hdf5(tmp / "c.h5", res)
    with warnings.catch_warnings():  # a short run: possibly ill-conditioned lines
        warnings.simplefilter("ignore")
        estimate_logs(tmp / "c.h5", output=tmp / "frf.h5")
    return tmp


def test_grid_condition_and_wheels(files):
    c = collect_report(files / "frf.h5", experiment_path=files / "c.h5", realization=4)
    keys = [s.key for s in c.sections]
    assert keys[:3] == ["experiment", "frf", "condition"] and "time" in keys
    grids = [p for p in c.plots if p.kind == "frf_grid"]
    assert [p.data["outputs"] for p in grids] == [
        ["beta", "gamma"], ["omega_h1", "omega_h2", "omega_h3"],
        ["omega_w1", "omega_w2", "omega_w3"]]
    assert all(p.data["inputs"] == ("u1", "u2", "u3") for p in grids)
    assert grids[2].data["units"][0] == "(rad/s)/A"
    fig = PLOTTERS["frf_grid"](**grids[1].data)
    assert len(fig.axes) == 9  # 3 outputs x 3 inputs
    assert [a.get_title() for a in fig.axes[:3]] == ["from u1", "from u2", "from u3"]
    cond = c.section("condition").plots[0]
    # 15 at 1 Hz with the default LPM (its spectra carry (1 + q0) times the noise)
    assert len(cond.data["cond"]) == 3 and max(cond.data["cond"]) < 20
    t = c.section("time").plots[0]
    assert list(t.data["signals"]) == ["r1", "r2", "r3", "u1", "u2", "u3", "omega_w1",
                                       "omega_w2", "omega_w3"]
    assert "realization 1, experiment 1" in t.title
    pairs = c.tables[0]
    assert pairs.header == ("output", "u1", "u2", "u3") and len(pairs.rows) == 8
    assert "detection" in keys  # odd lines: even detection lines


def test_cli_report_of_a_mimo_frf(files, cli):
    r = cli("report", files / "frf.h5", "--experiment", files / "c.h5", "-o",
            files / "r.html")
    assert r.code == 0, r.stderr
    html = (files / "r.html").read_text()
    assert "Condition number of the input spectra" in html and "<img" in html
    r = cli("report", files / "frf.h5", "--experiment", files / "frf.h5", "-o",
            files / "r2.html")
    assert r.code == 2 and "corner experiment file" in r.stderr
