"""Checks of the corner simulator: balancing, logging consistency, design, HDF5 files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import scipy.linalg

from cubli_sysid import corner as m3
from cubli_sysid import corner as s3
from cubli_sysid.corner import tilt
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.io.corner_log import (
    CORNER_SCHEMA,
    RECEIVE_DELAY_NS,
    read_corner_hdf5,
    write_corner_hdf5,
    write_corner_mcap,
)
from cubli_sysid.workflows.simulate import run_corner_simulation, summary


def small_design(R: int = 1, seed: int = 0, N: int = 100, P: int = 2, Pt: int = 1) -> Design:
    lines = np.arange(1, N // 4)
    rng = np.random.default_rng(seed)
    return Design(50.0, N, P, Pt, lines, np.full(lines.size, 0.08),
                  rng.uniform(0, 2 * np.pi, (R, lines.size)), seed=seed)


def tilt_deg(res: s3.CornerResult, j: int = 0) -> np.ndarray:
    """True tilt from upright [deg]: angle between the vertical and the centre-of-mass line."""
    p = m3.CornerParams(**res.metadata["params"])
    tr = res.truth[j]
    phi = np.stack([tr["alpha"], tr["beta"], tr["gamma"]], -1)
    b = m3.euler_to_rotation(phi)[:, 2, :]
    c = p.c / np.linalg.norm(p.c)
    return np.degrees(np.arccos(np.clip(b @ c, -1, 1)))


@pytest.mark.parametrize("offset", [(2.0, 0.0), (-1.3, 2.0)])
def test_lqr_balances_the_nonlinear_plant_from_two_degrees_with_noise(offset):
    # controller designed on the nominal model, plant 10 % off in masses and inertias
    plant = m3.NOMINAL3D.replace(m_h=0.84, Theta_h=np.diag([3.3e-3, 3.9e-3, 3.6e-3]),
                                 K_m=[0.0240, 0.0255, 0.0262])
    st = s3.CornerSettings(duration=8.0, initial_offset_deg=offset)
    res = s3.simulate_corner(plant, settings=st, seed=3, controller_params=m3.NOMINAL3D)
    tl = tilt_deg(res)
    assert 1.99 < tl[0] < 2.5  # pitch/roll offsets of 2 deg or more from upright
    assert tl[-100:].max() < 0.3  # settled near upright in the last 2 s
    # the estimator is good: measured pitch/roll vs truth
    sig, tr = res.realizations[0], res.truth[0]
    err = np.degrees(np.concatenate([sig["beta"] - tr["beta"], sig["gamma"] - tr["gamma"]]))
    assert np.sqrt(np.mean(err[50:] ** 2)) < 0.1
    u = np.stack([sig[f"u{i}"] for i in (1, 2, 3)])
    assert np.abs(u).max() <= m3.NOMINAL3D.i_max
    assert np.all(np.isfinite(u))


def test_integrator_removes_the_wheel_drift_of_a_tilt_bias():
    """A common accelerometer bias of 0.1 m/s^2 (0.6 deg of tilt) makes the plain LQR hold
    the wheels at a high constant speed; the wheel-angle integrators bring them back."""
    speeds = {}
    for integ in (False, True):
        st = s3.CornerSettings(duration=30.0, acc_bias=(0.1, 0.0, 0.0), integrator=integ)
        res = s3.simulate_corner(settings=st, seed=2)
        tr = res.truth[0]
        speeds[integ] = np.linalg.norm([np.mean(tr[f"omega_w{i}"][-250:]) for i in (1, 2, 3)])
        assert tilt_deg(res)[-250:].max() < 0.3
    assert speeds[False] > 10.0
    assert speeds[True] < 0.02 * speeds[False]


def test_log_is_consistent_with_the_plant_and_the_estimator():
    """Truth k+1 = RK4(truth k, logged u_k); offline estimator on the raw IMU log = logged tilt."""
    st = s3.CornerSettings(duration=2.0, initial_offset_deg=(1.0, -1.0), log_imu=True)
    res = s3.simulate_corner(settings=st, seed=5)
    p = m3.NOMINAL3D
    sig, tr = res.realizations[0], res.truth[0]
    phi = np.stack([tr["alpha"], tr["beta"], tr["gamma"]], -1)
    wh = np.stack([tr[f"omega_h{i}"] for i in (1, 2, 3)], -1)
    ww = np.stack([tr[f"omega_w{i}"] for i in (1, 2, 3)], -1)
    u = np.stack([sig[f"u{i}"] for i in (1, 2, 3)], -1)
    for k in (0, 17, 60, 98):
        x = m3.state_from_euler(phi[k], wh[k], ww[k])
        x1 = m3.rk4_step(x, u[k], p, 1 / res.fs, st.substeps)
        np.testing.assert_allclose(m3.quat_to_euler(x1[:4]), phi[k + 1], atol=1e-10)
        np.testing.assert_allclose(x1[4:7], wh[k + 1], atol=1e-9)
        np.testing.assert_allclose(x1[7:], ww[k + 1], atol=1e-7)
    est = tilt.TiltEstimator.from_layout(res.layout)
    g_acc = est.gravity(res.imu[0]["acc"])
    w = est.average_gyros(res.imu[0]["gyro"])
    w_prop = np.vstack([w[:1], 0.5 * (w[1:] + w[:-1])])
    g = tilt.filter_sequence(g_acc, w_prop, 1 / res.fs, st.tau_c, p.g0)
    bg = tilt.tilt_from_gravity(g)
    np.testing.assert_allclose(bg[:, 0], sig["beta"], atol=1e-12)
    np.testing.assert_allclose(bg[:, 1], sig["gamma"], atol=1e-12)
    np.testing.assert_allclose(w[:, 0], sig["omega_h1"], atol=1e-15)
    # the accelerometer noise really is there, with the configured level
    clean = tilt.simulate_accelerometers(m3.euler_to_rotation(phi), wh, np.zeros_like(wh),
                                         res.layout, p.g0)
    assert 0.5 * st.acc_noise < np.std(res.imu[0]["acc"] - clean) < 3 * st.acc_noise


def test_same_seed_same_bytes_different_seed_different(tmp_path):
    st = s3.CornerSettings(duration=1.0, initial_offset_deg=(1.0, 0.0))
    a = s3.simulate_corner(settings=st, seed=11)
    b = s3.simulate_corner(settings=st, seed=11)
    c = s3.simulate_corner(settings=st, seed=12)
    for name in a.realizations[0]:
        np.testing.assert_array_equal(a.realizations[0][name], b.realizations[0][name])
    assert not np.array_equal(a.realizations[0]["u1"], c.realizations[0]["u1"])
    write_corner_hdf5(tmp_path / "a.h5", a)
    write_corner_hdf5(tmp_path / "b.h5", b)
    write_corner_mcap(tmp_path / "a.mcap", a)
    write_corner_mcap(tmp_path / "b.mcap", b)
    assert (tmp_path / "a.h5").read_bytes() == (tmp_path / "b.h5").read_bytes()
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_corner_design_is_orthogonal_across_wheels():
    d = s3.CornerDesign.from_design(small_design(R=2), seed=4)
    N = d.samples_per_period
    r = d.r()  # (R, exp, wheel, N)
    assert r.shape == (2, 3, 3, N)
    U = np.fft.rfft(r, axis=-1)[..., d.lines]  # (R, exp, wheel, F)
    for ri in range(2):
        for k in range(d.lines.size):
            Uk = U[ri, :, :, k].T  # wheels x experiments
            np.testing.assert_allclose(Uk @ Uk.conj().T, 3 * (N * d.amplitudes[0, k] / 2) ** 2
                                       * np.eye(3), atol=1e-9)
    np.testing.assert_allclose(d.phases[:, 0, :], small_design(R=2).phases)
    np.testing.assert_allclose(d.r_full(1, 2), np.tile(r[1, 2], (1, 3)))


def test_simulate_with_design_and_hdf5_round_trip(tmp_path):
    d = small_design(R=1)
    res = s3.simulate_corner(design=d, settings=s3.CornerSettings(lead_in=0.5), seed=1)
    cd = res.design
    assert len(res.realizations) == 3
    for j, sig in enumerate(res.realizations):
        assert res.info[j]["experiment"] == j and res.info[j]["realization"] == 0
        assert sig["u1"].size == cd.samples_per_experiment
        np.testing.assert_allclose(np.stack([sig[f"r{i}"] for i in (1, 2, 3)]),
                                   cd.r_full(0, j), atol=1e-15)
    assert res.info[0]["start_sample"] == 25
    assert res.realizations[1]["t"][0] == pytest.approx(0.5 + 3 * 100 / 50)
    path = tmp_path / "corner.h5"
    write_corner_hdf5(path, res)
    with pytest.raises(CubliError, match="exists"):
        write_corner_hdf5(path, res)
    write_corner_hdf5(path, res, force=True)
    back = read_corner_hdf5(path)
    assert back.fs == res.fs and len(back.realizations) == 3
    for j in range(3):
        for name, v in res.realizations[j].items():
            np.testing.assert_array_equal(back.realizations[j][name], v)
        for name, v in res.truth[j].items():
            np.testing.assert_array_equal(back.truth[j][name], v)
    np.testing.assert_array_equal(back.design.r(), cd.r())
    assert back.metadata["seed"] == 1
    with h5py.File(path, "r") as fh:
        assert fh.attrs["schema"] == CORNER_SCHEMA
        assert fh["realizations/0/u1"].attrs["unit"] == "A"
        assert fh["design3d/r"].shape == (1, 3, 3, 100)
    with pytest.raises(CubliError, match="not a corner"):
        other = tmp_path / "other.h5"
        with h5py.File(other, "w") as fh:
            fh.attrs["schema"] = "something"
        read_corner_hdf5(other)


def test_fall_and_bad_settings_are_clear_errors():
    with pytest.raises(CubliError, match="fell"):
        s3.simulate_corner(settings=s3.CornerSettings(duration=3.0, initial_offset_deg=(6, 0),
                                                      fall_angle_deg=5.0))
    with pytest.raises(CubliError, match="substeps"):
        s3.CornerSettings(substeps=0)
    with pytest.raises(CubliError, match="acc_noise"):
        s3.CornerSettings(acc_noise=-1.0)
    with pytest.raises(CubliError, match="initial_offset_deg"):
        s3.CornerSettings(initial_offset_deg=(1.0, 2.0, 3.0))


def test_ros2_mcap_log_round_trip(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    d = small_design(R=1, N=40, P=1, Pt=0)
    res = s3.simulate_corner(design=d, settings=s3.CornerSettings(log_imu=True), seed=2)
    path = tmp_path / "corner.mcap"
    write_corner_mcap(path, res)
    with pytest.raises(CubliError, match="exists"):
        write_corner_mcap(path, res)
    by_topic: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append((message, msg))
    n = sum(sig["t"].size for sig in res.realizations)
    assert {len(v) for v in by_topic.values()} == {n}
    assert len(by_topic) == 4 + res.layout.n
    cat = {k: np.concatenate([sig[k] for sig in res.realizations]) for k in res.realizations[0]}
    wheels = [m for _, m in by_topic["/cubli/wheels"]]
    np.testing.assert_array_equal([m.effort[1] for m in wheels], cat["u2"])
    np.testing.assert_array_equal([m.velocity[2] for m in wheels], cat["omega_w3"])
    np.testing.assert_array_equal([m.effort[0] for _, m in by_topic["/cubli/excitation"]],
                                  cat["r1"])
    np.testing.assert_array_equal([m.vector.y for _, m in by_topic["/cubli/tilt"]],
                                  cat["gamma"])
    imu = by_topic["/cubli/imu"]
    np.testing.assert_array_equal([m.angular_velocity.z for _, m in imu], cat["omega_h3"])
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in imu])
    np.testing.assert_array_equal(stamps, np.round(cat["t"] * 1e9).astype(np.int64))
    assert all(rec.log_time - s == RECEIVE_DELAY_NS
               for (rec, _), s in zip(imu, stamps, strict=True))
    raw = [m for _, m in by_topic["/cubli/imu_raw/4"]]
    np.testing.assert_array_equal([m.linear_acceleration.x for m in raw],
                                  np.concatenate([im["acc"][:, 4, 0] for im in res.imu]))


def test_mimo_frf_of_the_simulated_loop_matches_the_sampled_linear_model():
    """Orthogonal multisine in closed loop: G = Y U^-1 (u -> omega_h, 3 x 3, per line) from
    the nonlinear simulation equals C (zI - A_d)^-1 B_d of the ZOH linearisation (21)."""
    d = small_design(R=1, N=100, P=3, Pt=1)
    st = s3.CornerSettings(lead_in=2.0, acc_noise=0.0, gyro_noise=0.0, wheel_noise=0.0)
    res = s3.simulate_corner(design=d, settings=st, seed=0)
    cd = res.design
    N = cd.samples_per_period

    def spectra(sig, names):
        x = np.stack([sig[n] for n in names])[:, cd.transient_periods * N:]
        return np.fft.fft(x.reshape(len(names), cd.periods, N), axis=-1)[..., cd.lines].mean(1)

    U = np.stack([spectra(res.realizations[e], ["u1", "u2", "u3"]) for e in range(3)], -1)
    Y = np.stack([spectra(res.realizations[e], ["omega_h1", "omega_h2", "omega_h3"])
                  for e in range(3)], -1)
    G_hat = np.array([Y[:, f] @ np.linalg.inv(U[:, f]) for f in range(cd.lines.size)])
    lin = m3.linearize3d(m3.NOMINAL3D)
    M = np.zeros((11, 11))
    M[:8, :8], M[:8, 8:] = lin.A_hat, lin.B_hat
    E = scipy.linalg.expm(M / cd.fs)
    Ad, Bd = E[:8, :8], E[:8, 8:]
    z = np.exp(2j * np.pi * cd.f / cd.fs)
    G = np.array([np.linalg.solve(zk * np.eye(8) - Ad, Bd)[2:5] for zk in z])
    rel = np.abs(G_hat - G).max(axis=(1, 2)) / np.abs(G).max(axis=(1, 2))
    assert rel.max() < 0.01


@pytest.mark.slow
def test_balancing_monte_carlo_over_directions_seeds_and_plant_errors():
    """20 runs: 2 deg offsets in random directions, random +-10 % plant errors, noise."""
    rng = np.random.default_rng(20)
    nom = m3.NOMINAL3D
    for run in range(20):
        ang = rng.uniform(0, 2 * np.pi)
        f = 1 + rng.uniform(-0.1, 0.1, size=4)
        plant = nom.replace(m_h=nom.m_h * f[0], Theta_h=nom.Theta_h * f[1],
                            K_m=nom.K_m * f[2], Theta_w=nom.Theta_w * f[3])
        st = s3.CornerSettings(duration=6.0,
                               initial_offset_deg=(2 * np.cos(ang), 2 * np.sin(ang)))
        res = s3.simulate_corner(plant, settings=st, seed=run, controller_params=nom)
        assert tilt_deg(res)[-50:].max() < 0.3, run


def test_run_corner_simulation_checks_outputs_first_and_writes(tmp_path):
    from cubli_sysid.io.hdf5 import write_design

    dpath = tmp_path / "design.h5"
    write_design(dpath, small_design(R=1, N=40, P=1, Pt=0))
    out = tmp_path / "c.h5"
    out.write_bytes(b"keep")
    with pytest.raises(CubliError, match="exists"):
        run_corner_simulation(out, design_path=dpath)
    assert out.read_bytes() == b"keep"
    with pytest.raises(CubliError, match="input"):
        run_corner_simulation(dpath, design_path=dpath, force=True)
    res = run_corner_simulation(out, design_path=dpath, force=True,
                                   mcap_output=tmp_path / "c.mcap", seed=4)
    back = read_corner_hdf5(out)
    assert len(back.realizations) == 3 and (tmp_path / "c.mcap").stat().st_size > 0
    summ = summary(res)
    assert summ["samples"] == 120 and summ["segments"] == 3
    with pytest.raises(CubliError, match="not found"):
        run_corner_simulation(tmp_path / "x.h5", params_path=tmp_path / "none.toml")
