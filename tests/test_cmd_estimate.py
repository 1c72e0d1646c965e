"""`cubli-sysid estimate` and `cubli-sysid inspect` through the command line."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from test_frf import make_design, simulate_closed_loop
from test_ingest import LAYOUT, build_log, write_ros2

from cubli_sysid.experiment import Experiment
from cubli_sysid.frf.estimator import estimate_frf
from cubli_sysid.io.frf_file import read_frf
from cubli_sysid.io.hdf5 import write_design, write_experiment
from cubli_sysid.io.json_mcap import write_signals_json_mcap


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("est")
    d = make_design(R=2, P=3, Pt=1, N=50, lines=np.arange(1, 11), amp=0.05, seed=31)
    reals = simulate_closed_loop(d, sigma_in=0.05, sigma_out=(1e-4, 1e-3, 0.05), seed=32)
    ref = estimate_frf(d, reals)
    t, sig, _ = build_log(d, reals, seed=33)
    return {
        "design": write_design(tmp / "design.h5", d),
        "exp": write_experiment(tmp / "exp.h5", Experiment(d, reals, d.fs)),
        "ros": write_ros2(tmp / "log.mcap", t, sig),
        "json": write_signals_json_mcap(tmp / "log.json.mcap", t, sig, LAYOUT),
        "ref": ref, "design_obj": d, "reals": reals,
    }


def test_estimate_experiment_and_mcap(cli, files, tmp_path):
    out = tmp_path / "frf.h5"
    r = cli("estimate", files["exp"], "-o", out)
    assert r.code == 0, r.stderr
    assert "10 lines" in r.stdout and "median SNR" in r.stdout
    for name in ("theta_h", "omega_h", "omega_w"):
        assert name in r.stdout
    f = read_frf(out)
    np.testing.assert_allclose(f.G, files["ref"].G, rtol=1e-12)
    with h5py.File(out) as fh:  # the brief's layout, plus the design
        assert set(fh["frf"]) >= {"f", "lines", "G", "var_total", "var_noise", "cov_total",
                                  "cov_noise", "U_R", "Y_R", "G_realizations"}
        assert "design" in fh
    # refuse to overwrite without --force
    r = cli("estimate", files["exp"], "-o", out)
    assert r.code == 2 and "exists" in r.stderr and "--force" in r.stderr
    out2 = tmp_path / "frf2.h5"
    r = cli("estimate", files["ros"], "--design", files["design"], "-o", out2, "--json")
    assert r.code == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["summary"]["lines"] == 10 and len(s["realizations"]) == 2
    np.testing.assert_allclose(read_frf(out2).G, files["ref"].G, rtol=1e-12)
    snr = s["summary"]["outputs"]["omega_h"]["snr_db"]
    assert snr == pytest.approx(np.median(files["ref"].snr_db[1]))


def test_generic_mode(cli, files, tmp_path):
    cm = tmp_path / "g.toml"
    cm.write_text('[signals.exc]\ntopic = "/cubli/excitation"\nfield = "effort[0]"\n'
                  '[signals.cmd]\ntopic = "/cubli/wheel"\nfield = "effort[0]"\n'
                  '[signals.gyro]\ntopic = "/cubli/imu"\nfield = "angular_velocity.x"\n'
                  'scale = 2.0\n')
    out = tmp_path / "g.h5"
    r = cli("estimate", files["json"], "--design", files["design"], "--channels", cm,
            "--input", "cmd", "--outputs", "gyro", "--reference", "exc", "-o", out)
    assert r.code == 0, r.stderr
    f = read_frf(out)
    assert f.outputs == ("gyro",) and f.input == "cmd"
    np.testing.assert_allclose(f.G[0], 2 * files["ref"].G[1], rtol=1e-12)


def test_errors_are_one_line(cli, files, tmp_path):
    out = tmp_path / "x.h5"
    r = cli("estimate", files["ros"], "-o", out)
    assert r.code == 2 and "--design is required" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    r = cli("estimate", files["ros"], "--design", files["design"], "--outputs", "nope",
            "-o", out)
    assert r.code == 2 and "[signals.nope]" in r.stderr
    r = cli("estimate", files["exp"], "-o", files["exp"], "--force")
    assert r.code == 2 and "input" in r.stderr
    assert h5py.is_hdf5(files["exp"])  # the input is intact
    r = cli("estimate", files["ros"], "--design", files["design"], "-o", files["design"],
            "--force")
    assert r.code == 2 and "refusing to overwrite an input" in r.stderr
    r = cli("estimate", tmp_path / "missing.mcap", "-o", out)
    assert r.code == 2 and "not found" in r.stderr
    assert not out.exists()


def test_inspect(cli, files):
    r = cli("inspect", files["ros"])
    assert r.code == 0, r.stderr
    for s in ("/cubli/imu", "sensor_msgs/msg/Imu", "angular_velocity.x", "effort[0]",
              "50.000 Hz", "duration"):
        assert s in r.stdout
    r = cli("inspect", files["json"], "--json")
    info = json.loads(r.stdout)
    assert {t["topic"] for t in info["topics"]} == {"/cubli/imu", "/cubli/wheel",
                                                   "/cubli/tilt", "/cubli/excitation"}
    r = cli("inspect", files["exp"])
    assert r.code == 0 and "/realizations/0/u" in r.stdout


def test_simulator_mcap_default_map(cli, tmp_path):
    """The simulator's own ROS 2 writer, read with the shipped default channel map."""
    sim = pytest.importorskip("cubli_sysid.edge.simulation")
    mros = pytest.importorskip("cubli_sysid.io.mcap_ros2")
    d = make_design(R=2, P=3, Pt=1, N=50, lines=np.arange(1, 11), amp=0.1, seed=41)
    settings = sim.SimSettings(idle_before=0.3, idle_after=0.2)
    res = sim.simulate_edge(d, settings=settings, seed=3)
    log = mros.write_ros2_mcap(tmp_path / "sim.mcap", res)
    ref = estimate_frf(d, res.experiment.realizations)
    dfile = write_design(tmp_path / "d.h5", d)
    out = tmp_path / "f.h5"
    r = cli("estimate", log, "--design", dfile, "-o", out)
    assert r.code == 0, r.stderr
    f = read_frf(out)
    np.testing.assert_allclose(f.G, ref.G, rtol=1e-9)
    np.testing.assert_allclose(f.var_noise, ref.var_noise, rtol=1e-7)
    starts = getattr(res, "realization_start_ns", None)
    if starts is not None:  # segmentation found the simulator's own realization starts
        got = [m["t_start"] for m in f.quality["realizations"]]
        np.testing.assert_allclose(got, np.asarray(starts) * 1e-9, rtol=0, atol=1e-6)
