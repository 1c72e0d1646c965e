"""`estimate` of corner logs: experiment HDF5, ROS 2 MCAP (files, rosbag2), JSON MCAP with
dropped samples, foreign HDF5; finding the experiments on all references; the FRF file;
the noise-free FRF against the linearised sampled-data model."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest
import scipy.linalg

from cubli_sysid import corner as m3
from cubli_sysid.corner import CornerDesign, CornerSettings, simulate_corner
from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.excitation.orthogonal import design_orthogonal
from cubli_sysid.io.corner_ingest import (
    CORNER_INPUTS,
    CORNER_OUTPUTS,
    CORNER_REFERENCES,
    CornerExperiments,
    estimate_corner_frf,
    find_experiments,
    joint_ncc,
)
from cubli_sysid.io.corner_log import write_corner_hdf5, write_corner_mcap
from cubli_sysid.io.design3d import write_design3d
from cubli_sysid.io.frf_file import read_frf
from cubli_sysid.io.grid import Segment
from cubli_sysid.workflows.estimate import estimate_logs

NAMES = (*CORNER_REFERENCES, *CORNER_INPUTS, *CORNER_OUTPUTS)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A short corner experiment (R = 2, P = 3, 1 s periods) logged as HDF5 and MCAP."""
    tmp = tmp_path_factory.mktemp("corner")
    d = CornerDesign.of(design_orthogonal(3, fs=50.0, f_min=1.0, f_max=6.0, df=1.0,
                                          realizations=2, periods=3, transient_periods=1,
                                          rms=0.1, seed=5))
    res = simulate_corner(design=d, settings=CornerSettings(lead_in=2.0), seed=11)
    paths = {"design": tmp / "d3.h5", "h5": tmp / "c.h5", "mcap": tmp / "c.mcap"}
    write_design3d(paths["design"], d)
    write_corner_hdf5(paths["h5"], res)
    write_corner_mcap(paths["mcap"], res)
    return d, res, paths, tmp


def test_hdf5_and_mcap_give_the_same_frf(run, cli):
    d, res, paths, tmp = run
    f_h5 = estimate_logs(paths["h5"], output=tmp / "frf_h5.h5")
    f_mc = estimate_logs(paths["mcap"], design=paths["design"])
    assert f_h5.inputs == CORNER_INPUTS and f_h5.outputs == CORNER_OUTPUTS
    assert f_h5.G.shape == (8, 3, d.lines.size)
    for k in ("G", "var_total", "var_noise", "cov_total", "cov_noise", "U_R", "Y_R"):
        a, b = getattr(f_h5, k), getattr(f_mc, k)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12 * np.abs(a).max(), err_msg=k)
    back = read_frf(tmp / "frf_h5.h5")
    with h5py.File(tmp / "frf_h5.h5") as fh:
        assert fh.attrs["schema_version"] == 2
        assert [s.decode() if isinstance(s, bytes) else s for s in fh["frf"].attrs["inputs"]] \
            == list(CORNER_INPUTS)
        assert fh["frf/cov_total"].shape == (d.lines.size, 24, 24)
    np.testing.assert_array_equal(back.G, f_h5.G)
    ex = f_h5.quality["experiments"]
    assert [(m["realization"], m["experiment"]) for m in ex] == [(r, e) for r in range(2)
                                                                 for e in range(3)]
    assert all(m["match"] > 0.999 and abs(m["gain"] - 1) < 1e-9 for m in ex)
    assert len(f_h5.quality["cond_U"]) == d.lines.size and max(f_h5.quality["cond_U"]) < 10
    s = f_h5.quality["summary"]
    assert set(s["inputs"]) == set(CORNER_INPUTS) and "omega_w3/u2" in s["outputs"]
    r = cli("estimate", paths["h5"], "-o", tmp / "frf_cli.h5")
    assert r.code == 0, r.stderr
    assert "input(s) u1, u2, u3" in r.stdout and "omega_h2/u3" in r.stdout


def test_several_mcap_files_and_a_rosbag2_directory(run):
    d, res, paths, tmp = run
    ref = estimate_logs(paths["h5"])
    a = dataclasses.replace(res, realizations=res.realizations[:3], truth=res.truth[:3],
                            info=res.info[:3])
    b = dataclasses.replace(res, realizations=res.realizations[3:], truth=res.truth[3:],
                            info=res.info[3:])
    bag = tmp / "bag"
    bag.mkdir()
    write_corner_mcap(bag / "part_1.mcap", b)  # the order of the files does not matter
    write_corner_mcap(bag / "part_0.mcap", a)
    two = estimate_logs([bag / "part_1.mcap", bag / "part_0.mcap"], design=paths["design"])
    rosbag = estimate_logs(bag, design=paths["design"])
    for f in (two, rosbag):
        np.testing.assert_allclose(f.G, ref.G, rtol=0, atol=1e-12 * np.abs(ref.G).max())


def test_json_mcap_with_a_dropped_sample_and_a_foreign_hdf5(run, tmp_path):
    from cubli_sysid.io.json_mcap import write_signals_json_mcap

    d, res, paths, _ = run
    ref = estimate_logs(paths["h5"])
    cat = {n: np.concatenate([s[n] for s in res.realizations]) for n in (*NAMES, "t")}
    stamps = np.round(cat["t"] * 1e9).astype(np.int64)
    keep = np.ones(stamps.size, bool)
    keep[777] = False  # one sample lost on every topic
    layout = {**{f"r{i}": ("/cubli/excitation", f"effort[{i - 1}]") for i in (1, 2, 3)},
              **{f"u{i}": ("/cubli/wheels", f"effort[{i - 1}]") for i in (1, 2, 3)},
              **{f"omega_w{i}": ("/cubli/wheels", f"velocity[{i - 1}]") for i in (1, 2, 3)},
              **{f"omega_h{i}": ("/cubli/imu", f"angular_velocity.{'xyz'[i - 1]}")
                 for i in (1, 2, 3)},
              "beta": ("/cubli/tilt", "vector.x"), "gamma": ("/cubli/tilt", "vector.y")}
    js = tmp_path / "c.json.mcap"
    write_signals_json_mcap(js, stamps[keep], {n: cat[n][keep] for n in NAMES}, layout)
    with pytest.raises(CubliError, match="dropped"):
        estimate_logs(js, design=paths["design"])
    with pytest.warns(CubliWarning, match="1 dropped sample"):
        f = estimate_logs(js, design=paths["design"], max_dropped=1)
    assert f.quality["dropped"]
    rel = np.abs(f.G - ref.G).max() / np.abs(ref.G).max()
    assert 0 < rel < 0.05  # one interpolated sample of 1800
    # a foreign HDF5 file through a channel map (r1 and u1 mapped: a corner estimate)
    foreign = tmp_path / "log.h5"
    with h5py.File(foreign, "w") as fh:
        for n in NAMES:
            fh[f"log/{n}"] = cat[n]
    cm = tmp_path / "map.toml"
    cm.write_text("".join(f'[signals.{n}]\ntopic = "/log/{n}"\n' for n in NAMES))
    f2 = estimate_logs(foreign, design=paths["design"], channels=cm)
    np.testing.assert_allclose(f2.G, ref.G, rtol=0, atol=1e-12 * np.abs(ref.G).max())


def test_experiments_are_found_on_all_references_together(run):
    d, res, _, _ = run
    # experiments back to back in a shuffled order, with a pause of noise-free zeros
    order = [4, 0, 5, 2, 1, 3]
    L = d.samples_per_experiment
    sig = {n: np.concatenate([np.zeros(37)] + [res.realizations[j][n] for j in order])
           for n in NAMES}
    seg = Segment(sig, 0.0, "shuffled")
    found = find_experiments([seg], d, CORNER_REFERENCES)
    for r in range(2):
        for e in range(3):
            assert found[r][e].start == 37 + order.index(3 * r + e) * L
    # input 1 plays the same waveform in every experiment of a realization: r1 alone
    # matches realization 0, experiment 0 in three places
    starts = [37 + order.index(e) * L for e in range(3)]  # realization 0's experiments
    ncc, _ = joint_ncc(np.stack([sig["r1"]]), d.r_full(0, 0)[:1])
    assert np.all(ncc[starts] > 0.999)
    ncc3, _ = joint_ncc(np.stack([sig[n] for n in CORNER_REFERENCES]), d.r_full(0, 0))
    assert ncc3[starts[0]] > 0.999 and np.all(np.abs(ncc3[starts[1:]]) < 0.5)
    assert np.sum(ncc3 > 0.95) == 1
    with pytest.raises(CubliError, match="do not match design realization 1, experiment 0"):
        cut = {n: v[:37 + 5 * L] for n, v in sig.items()}  # the last one is missing
        find_experiments([Segment(cut, 0.0, "cut")], d, CORNER_REFERENCES)


def test_missing_design_and_wrong_logs_are_one_line_errors(run, cli, tmp_path):
    d, res, paths, _ = run
    r = cli("estimate", paths["mcap"], "--design", paths["design"].parent / "none.h5", "-o",
            tmp_path / "f.h5")
    assert r.code == 2 and "Traceback" not in r.stderr
    from cubli_sysid.io.corner_ingest import load_corner_experiments

    with pytest.raises(CubliError, match="--design is required"):
        load_corner_experiments(paths["mcap"])
    with pytest.raises(CubliError, match="a single-input design"):
        from cubli_sysid.excitation import design_multisine
        from cubli_sysid.io.hdf5 import write_design

        write_design(tmp_path / "edge.h5", design_multisine())
        load_corner_experiments(paths["mcap"], design=tmp_path / "edge.h5")


# --------------------------------------------------------------------------- the model


def sampled_model(p: m3.CornerParams, f: np.ndarray, fs: float, tau_c: float) -> np.ndarray:
    """The FRF (8, 3, F) from u to the logged outputs of the linearised sampled-data model:
    eq. (21) without yaw, ZOH at fs; beta and gamma as the complementary filter estimates
    them from exact accelerometers and gyros (its linearised error dynamics, see
    docs/corner.md)."""
    lin = m3.linearize3d(p)
    A, B = lin.A_hat, lin.B_hat
    n, T = 8, 1.0 / fs
    M = np.zeros((2 * n + 3, 2 * n + 3))
    M[:n, :n], M[:n, n:n + 3], M[n + 3:, :n] = A, B, np.eye(n)
    E = scipy.linalg.expm(M * T)  # also the integrals of the state over one sample
    Ad, Bd, Phi1, Gam1 = E[:n, :n], E[:n, n:n + 3], E[n + 3:, :n], E[n + 3:, n:n + 3]
    Cw = np.zeros((3, n))
    Cw[:, 2:5] = np.eye(3)
    kap = T / (tau_c + T)
    Fk = m3.kinematics_inverse(lin.phi0)[1:3]
    out = []
    for zk in np.exp(2j * np.pi * np.asarray(f) / fs):
        X = np.linalg.solve(zk * np.eye(n) - Ad, Bd)  # (8, 3)
        integral = (Cw @ Phi1 @ X + Cw @ Gam1) / zk  # of the rate over the last sample
        trapezoid = T * (1 + 1 / zk) / 2 * (Cw @ X)  # what the filter propagates with
        err = -(1 - kap) * Fk @ (integral - trapezoid) / (1 - (1 - kap) / zk)
        out.append(np.vstack([X[:2] + err, X[2:]]))
    return np.transpose(np.array(out), (1, 2, 0))


def test_noise_free_small_amplitude_frf_is_the_linearised_sampled_data_model():
    d = CornerDesign.of(design_orthogonal(3, fs=50.0, f_min=0.1, f_max=5.0, df=0.1,
                                          realizations=2, periods=2, transient_periods=1,
                                          rms=0.001, seed=3))
    st = CornerSettings(lead_in=2.0, acc_noise=0.0, gyro_noise=0.0, wheel_noise=0.0)
    res = simulate_corner(design=d, settings=st, seed=0)
    exps = [[{n: res.realizations[3 * r + e][n] for n in NAMES} for e in range(3)]
            for r in range(2)]
    with np.errstate(divide="ignore", invalid="ignore"):
        frf = estimate_corner_frf(CornerExperiments(d, exps, {}))
    G = sampled_model(m3.NOMINAL3D, d.f, d.fs, st.tau_c)
    # per output row: the largest error over the inputs relative to the row's largest |G|
    rel = np.abs(frf.G - G).max(axis=1) / np.abs(G).max(axis=1)
    assert rel.max() < 1e-3, rel.max(axis=1)
    # without the estimator's dynamics the logged tilt is visibly off the plant's
    plant_only = sampled_model(m3.NOMINAL3D, d.f, d.fs, 0.0)  # tau_c = 0: exact tilt
    assert (np.abs(frf.G[:2] - plant_only[:2]).max(axis=1)
            / np.abs(plant_only[:2]).max(axis=1)).max() > 1.5e-3


def test_dead_channel_of_a_corner_log_is_refused_by_name(run, tmp_path, cli):
    """A constant output (a dead sensor or a wrong channel) is refused, naming the signal,
    with one line and exit 2, and no FRF file is written."""
    _, res, paths, _ = run
    cat = {n: np.concatenate([s[n] for s in res.realizations]) for n in NAMES}
    cat["omega_h2"] = np.zeros_like(cat["omega_h2"])
    foreign = tmp_path / "dead.h5"
    with h5py.File(foreign, "w") as fh:
        for n in NAMES:
            fh[f"log/{n}"] = cat[n]
    cm = tmp_path / "map.toml"
    cm.write_text("".join(f'[signals.{n}]\ntopic = "/log/{n}"\n' for n in NAMES))
    with pytest.raises(CubliError, match="signal omega_h2: no response at any excited line"):
        estimate_logs(foreign, design=paths["design"], channels=cm)
    out = tmp_path / "frf.h5"
    r = cli("estimate", foreign, "--design", paths["design"], "--channels", cm, "-o", out)
    assert r.code == 2 and "omega_h2" in r.stderr and "Traceback" not in r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1 and "omega_h2" in errors[0] and not out.exists()
