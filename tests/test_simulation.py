"""Tests of the closed-loop edge simulator and its ROS 2 MCAP writer.

Everything is checked against something the simulator was not derived from: the plain
``models.rhs`` integrated by ``scipy.integrate.solve_ivp`` at tight tolerance, a
deliberately plain closed loop written here, the sampled-data FRF of the model module
(via spectra computed in this file), and the stock ``mcap`` reader with the ROS 2
decoder.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cubli_sysid.edge.control import lqr_edge
from cubli_sysid.edge.model import frf_sampled, rhs
from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.edge.simulation import (
    _RK4,
    DEFAULT_COULOMB,
    SimSettings,
    _Plant,
    integrate_piecewise_constant,
    simulate_edge,
)
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.workflows.simulate import write_sim_result

OUTS = ("theta_h", "omega_h", "omega_w")
FS = 50.0


def make_design(N=100, lines=None, amp=0.01, R=2, P=2, Pt=1, seed=3) -> Design:
    """A flat random-phase multisine built directly (independent of the design command)."""
    lines = np.arange(1, N // 2) if lines is None else np.asarray(lines)
    rng = np.random.default_rng(seed)
    amps = np.full(lines.size, float(amp))
    return Design(fs=FS, samples_per_period=N, periods=P, transient_periods=Pt, lines=lines,
                  amplitudes=amps, phases=rng.uniform(0, 2 * np.pi, (R, lines.size)))


def default_design(seed=1) -> Design:
    """The paper's design: 0.1..5 Hz by 0.1 Hz, R = 4, P = 7, 1 transient, 0.15 A rms."""
    F = 50
    return make_design(N=500, lines=np.arange(1, 51), amp=np.sqrt(2 * 0.15**2 / F), R=4, P=7,
                       Pt=1, seed=seed)


def settle_periods(N: int, time_constants: float) -> int:
    """Periods of N samples spanning some time constants of the slowest closed-loop mode."""
    poles = lqr_edge(NOMINAL, FS).closed_loop_poles
    t_slow = -1 / (FS * np.log(np.max(np.abs(poles))))
    return int(np.ceil(time_constants * t_slow * FS / N))


def aligned_spectra(design: Design, real: dict) -> tuple[np.ndarray, np.ndarray]:
    """Reference-aligned period spectra of u (P, F) and outputs (P, 3, F), plain numpy."""
    N, P, Pt, L = (design.samples_per_period, design.periods, design.transient_periods,
                   design.lines)

    def spec(x):
        x = np.asarray(x)[Pt * N:(Pt + P) * N].reshape(P, N)
        return np.fft.fft(x, axis=1)[:, L]

    rot = np.exp(-1j * np.angle(spec(real["r"])[0]))
    U = spec(real["u"]) * rot
    Y = np.stack([spec(real[o]) for o in OUTS], axis=1) * rot
    return U, Y


def simple_frf(design: Design, reals: list[dict]):
    """Ratio of averages and two simple variances of G, written loop by loop.

    ``var_real``: scatter of the R per-realization FRFs over R(R-1) (total variance);
    ``var_period``: scatter of the per-period FRFs of each realization over P(P-1),
    averaged over realizations and divided by R (noise variance).
    """
    Us, Ys = zip(*(aligned_spectra(design, r) for r in reals), strict=True)
    U = np.array(Us)  # (R, P, F)
    Y = np.array(Ys)  # (R, P, 3, F)
    R, P = U.shape[:2]
    G = Y.mean(axis=(0, 1)) / U.mean(axis=(0, 1))
    G_r = Y.mean(axis=1) / U.mean(axis=1)[:, None, :]  # (R, 3, F)
    var_real = np.sum(np.abs(G_r - G_r.mean(0)) ** 2, axis=0) / (R * (R - 1))
    var_period = np.zeros_like(var_real)
    for r in range(R):
        Gp = Y[r] / U[r][:, None, :]
        var_period += np.sum(np.abs(Gp - Gp.mean(0)) ** 2, axis=0) / (P * (P - 1))
    var_period /= R**2
    return G, var_real, var_period


# --------------------------------------------------------------------------- dynamics


def test_plant_split_equals_models_rhs():
    p = NOMINAL.replace(C_c=2e-3)
    rng = np.random.default_rng(0)
    X = rng.normal(scale=[0.3, 2.0, 30.0], size=(200, 3)).T
    cur = rng.normal(scale=2.0, size=200)
    plant = _Plant.from_params(p, 0.5)
    ref = rhs(X.T, cur, p, friction_eps=0.5).T
    assert np.allclose(plant.f(X, cur), ref, rtol=1e-12, atol=1e-12)
    # the buffer form used in the hot loop gives the same derivative
    rk = _RK4(plant, X.shape[1])
    Z = np.zeros((5, X.shape[1]))
    Z[:3] = X
    out = np.empty((3, X.shape[1]))
    rk._f(Z, out, rk.B * cur)
    assert np.allclose(out, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("tau", [0.0, 0.013, 0.031])
def test_rk4_step_matches_solve_ivp(tau):
    """One-sample steps from many states (friction on, wheel speed crossing zero)."""
    p = NOMINAL.replace(C_c=1e-3)
    eps = 0.5
    rng = np.random.default_rng(1)
    n = 12
    X0 = np.vstack([rng.normal(0, 0.02, n), rng.normal(0, 0.3, n), rng.normal(0, 0.5, n)])
    T = 1 / FS
    d = int(np.floor(tau / T + 1e-12))
    tau_f = tau - d * T
    # current sequence long enough for the delay; states advance over sample d+1
    cur = rng.normal(0, 0.5, (d + 2, n))
    out = integrate_piecewise_constant(p, X0, cur, FS, tau=tau, friction_eps=eps, substeps=2)
    out4 = integrate_piecewise_constant(p, X0, cur, FS, tau=tau, friction_eps=eps, substeps=4)
    ref = np.empty((d + 3, 3, n))
    ref[0] = X0
    for j in range(n):
        x = X0[:, j]
        for k in range(d + 2):
            # input over [kT, kT + tau_f): current[k-d-1]; then current[k-d]
            pieces = [(tau_f, k - d - 1), (T - tau_f, k - d)]
            for length, idx in pieces:
                if length <= 0:
                    continue
                i = cur[idx, j] if idx >= 0 else 0.0
                sol = solve_ivp(lambda t, y, i=i: rhs(y, i, p, friction_eps=eps), (0, length),
                                x, method="DOP853", rtol=1e-12, atol=1e-14)
                x = sol.y[:, -1]
            ref[k + 1, :, j] = x
    scale = np.abs(ref).max(axis=(0, 2))
    err2 = np.max(np.abs(out - ref), axis=(0, 2)) / scale
    err4 = np.max(np.abs(out4 - ref), axis=(0, 2)) / scale
    assert np.all(err2 < 5e-6), err2
    # fourth order: doubling the sub-steps divides the error by about 16 (less when the
    # delay splits the sample unevenly)
    assert np.all(err4 < err2 / (8 if tau == 0 else 4)), (err2, err4)


def plain_closed_loop(design, params, K, tau, n, eps=0.5):
    """Noise-free closed loop written sample by sample with solve_ivp (reference)."""
    T = 1 / design.fs
    d = int(np.floor(tau / T + 1e-12))
    tau_f = tau - d * T
    r = np.tile(design.r()[0], design.periods + design.transient_periods)
    x = np.zeros(3)
    u_hist, y_hist = [], []
    for k in range(n):
        y_hist.append(x.copy())
        v = r[k] - K @ x
        u = min(max(v, -params.i_max), params.i_max)
        u_hist.append(u)
        for length, idx in ((tau_f, k - d - 1), (T - tau_f, k - d)):
            if length <= 0:
                continue
            i = u_hist[idx] if idx >= 0 else 0.0
            sol = solve_ivp(lambda t, y, i=i: rhs(y, i, params, friction_eps=eps), (0, length),
                            x, method="DOP853", rtol=1e-11, atol=1e-13)
            x = sol.y[:, -1]
    return np.array(u_hist), np.array(y_hist)


def test_closed_loop_matches_plain_reference_with_saturation_delay_friction():
    # a low current limit makes the controller saturate on the excitation peaks
    true = NOMINAL.replace(i_max=0.15, C_c=1e-3, Theta=6.6e-3)
    design = make_design(N=100, amp=0.02, R=1, P=2, Pt=0)
    tau = 0.027
    s = SimSettings(coulomb=None, delay=tau, idle_before=0, idle_after=0).without_noise()
    res = simulate_edge(design, true, NOMINAL, s, seed=0)
    K = lqr_edge(NOMINAL, FS).K
    n = 200
    u_ref, y_ref = plain_closed_loop(design, res.plant, K, tau, n)
    real = res.experiment.realizations[0]
    assert np.sum(np.abs(u_ref) >= 0.15 - 1e-12) > 5  # the reference saturates too
    assert res.summary()["saturated_samples"] > 5
    assert np.max(np.abs(real["u"][:n] - u_ref)) < 1e-5 * np.max(np.abs(u_ref))
    for j, o in enumerate(OUTS):
        assert np.max(np.abs(real[o][:n] - y_ref[:, j])) < 1e-5 * np.max(np.abs(y_ref[:, j]))
    assert np.max(np.abs(real["u"])) <= 0.15


# --------------------------------------------------------------------------- FRF checks


@pytest.mark.parametrize("tau", [0.0, 0.027])
def test_noise_free_frf_equals_sampled_model(tau):
    """Noise and friction off, small excitation: Y/U = sampled-data model to 0.1 %."""
    design = make_design(N=100, amp=0.01, R=2, P=2, Pt=settle_periods(100, 12))
    s = SimSettings(coulomb=0.0, delay=tau, idle_before=0, idle_after=0).without_noise()
    res = simulate_edge(design, NOMINAL, None, s, seed=0)
    G_model = frf_sampled(NOMINAL, design.f, FS, tau=tau)
    for real in res.experiment.realizations:
        U, Y = aligned_spectra(design, real)
        G = Y.mean(0) / U.mean(0)
        rel = np.abs(G / G_model - 1)
        assert rel.max() < 1e-3, rel.max()
    # without the delay the model says something measurably different (so the test
    # would catch a missing or wrong delay)
    if tau:
        other = frf_sampled(NOMINAL, design.f, FS, tau=0.0)
        assert np.max(np.abs(G / other - 1)) > 0.05


def test_noisy_frf_agrees_with_model_within_its_variance():
    design = make_design(N=100, amp=0.02, R=4, P=6, Pt=settle_periods(100, 8), seed=5)
    s = SimSettings(coulomb=0.0, idle_before=0, idle_after=0)
    res = simulate_edge(design, NOMINAL, None, s, seed=11)
    G, var_real, var_period = simple_frf(design, res.experiment.realizations)
    G_model = frf_sampled(NOMINAL, design.f, FS)
    for j in range(3):
        e2 = np.abs(G[j] - G_model[j]) ** 2
        m_tot = np.median(e2 / var_real[j])
        m_noise = np.median(e2 / var_period[j])
        assert 0.5 < m_tot < 2.0, (OUTS[j], m_tot)
        assert 0.5 < m_noise < 2.0, (OUTS[j], m_noise)
    # without friction the two variances agree (no nonlinear distortion)
    ratio_db = 10 * np.log10(np.mean(var_real / var_period, axis=1))
    assert np.all(np.abs(ratio_db) < 2.0), ratio_db


def test_friction_makes_total_variance_exceed_noise_at_low_lines():
    """Default design and noise: friction adds nonlinear variance visible on G2."""
    design = default_design()
    low = slice(0, 10)  # 0.1 .. 1.0 Hz
    res = {}
    for name, c in (("friction", DEFAULT_COULOMB), ("none", 0.0)):
        sim = simulate_edge(design, settings=SimSettings(coulomb=c), seed=2)
        _, vt, vn = simple_frf(design, sim.experiment.realizations)
        res[name] = 10 * np.log10(np.mean(vt[:, low] / vn[:, low], axis=1))
    # omega_h (paper Fig. 8, G2) and theta_h
    assert res["friction"][1] > 3.5, res
    assert res["friction"][0] > 3.5, res
    assert res["none"][1] < 2.0, res
    assert res["friction"][1] > res["none"][1] + 3.0, res


# --------------------------------------------------------------------------- noise, seeds


def test_noise_levels_and_quantization():
    design = make_design(N=100, R=2, P=3, Pt=1)
    s = SimSettings(input_noise=0.01, gyro_noise=2e-3, tilt_noise=3e-4, wheel_noise=0.1,
                    quantization=0.0)
    res = simulate_edge(design, settings=s, seed=4)
    n_o = np.stack([np.stack([b[o] for o in OUTS], -1) for b in res.blocks]) - res.states
    assert np.allclose(n_o.reshape(-1, 3).std(0), [3e-4, 2e-3, 0.1], rtol=0.05)
    n_i = res.applied - np.stack([b["u"] for b in res.blocks])
    assert abs(n_i.std() / 0.01 - 1) < 0.05
    q = 0.153
    res_q = simulate_edge(design, settings=dataclasses.replace(s, quantization=q), seed=4)
    w = np.concatenate([b["omega_w"] for b in res_q.blocks])
    assert np.allclose(w / q, np.round(w / q), atol=1e-9)
    assert np.unique(np.round(w / q)).size > 3


def test_same_seed_same_data_and_seed_matters(tmp_path):
    design = make_design(N=100, R=2, P=2, Pt=1)
    s = SimSettings(idle_before=0.2, idle_after=0.2)
    a = simulate_edge(design, settings=s, seed=7)
    b = simulate_edge(design, settings=s, seed=7)
    c = simulate_edge(design, settings=s, seed=8)
    for ra, rb, rc in zip(a.blocks, b.blocks, c.blocks, strict=True):
        for s in ra:
            assert np.array_equal(ra[s], rb[s])
        assert not np.array_equal(ra["omega_h"], rc["omega_h"])
    assert np.array_equal(a.receive_delay_ns, b.receive_delay_ns)
    pa, pb = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_sim_result(pa, a)
    write_sim_result(pb, b)
    assert pa.read_bytes() == pb.read_bytes()


def test_default_settings_are_the_documented_ones():
    s = SimSettings()
    assert (s.coulomb, s.input_noise, s.gyro_noise, s.tilt_noise, s.wheel_noise) == (
        6e-4, 0.02, 1e-3, 2e-4, 0.05)
    assert s.without_noise().gyro_noise == 0 and s.without_noise().coulomb == s.coulomb


# --------------------------------------------------------------------------- failures


def test_fall_is_reported_with_realization_and_time():
    # released at 0.5 rad the motor (at most K_m i_max = 0.13 N m) cannot hold gravity
    # (mgl sin 0.5 = 0.23 N m): the linear loop is stable, the Cubli falls all the same
    design = make_design(N=100, R=2, P=2, Pt=1)
    with pytest.raises(CubliError, match=r"realization \d: the Cubli fell.* s (after|before)"):
        simulate_edge(design, NOMINAL, settings=SimSettings(initial_tilt=0.5), seed=0)
    # a motor five times weaker than the controller assumes: refused before simulating
    with pytest.raises(CubliError, match="does not stabilise"):
        simulate_edge(design, NOMINAL.replace(K_m=0.005), settings=SimSettings(), seed=0)


@pytest.mark.parametrize("kw", [{"gyro_noise": -1.0}, {"friction_eps": 0.0},
                                {"substeps": 0}, {"coulomb": float("nan")},
                                {"fall_limit": "big"}])
def test_bad_settings_are_refused(kw):
    with pytest.raises(CubliError, match=next(iter(kw))):
        SimSettings(**kw)


def test_bad_seed_and_receive_delay():
    design = make_design(N=100, R=2, P=2, Pt=0)
    with pytest.raises(CubliError, match="seed"):
        simulate_edge(design, seed=-1)
    with pytest.raises(CubliError, match="receive delay"):
        simulate_edge(design, settings=SimSettings(receive_delay=0.019, receive_jitter=0.002))


# --------------------------------------------------------------------------- files


def read_mcap(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    rows: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        meta = list(reader.iter_metadata())
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=False):
            assert schema.encoding == "ros2msg"
            assert channel.message_encoding == "cdr"
            stamp = decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec
            rows.setdefault(channel.topic, []).append(
                (stamp, message.log_time, schema.name, decoded))
    return rows, summary, meta


def test_mcap_decodes_to_the_same_values_as_the_hdf5(tmp_path):
    from cubli_sysid.io.hdf5 import read_experiment

    design = make_design(N=100, R=2, P=2, Pt=1)
    s = SimSettings(idle_before=0.5, idle_after=0.3)
    res = simulate_edge(design, settings=s, seed=3)
    h5, mc = tmp_path / "exp.h5", tmp_path / "exp.mcap"
    write_sim_result(h5, res)
    write_sim_result(mc, res)
    exp = read_experiment(h5)
    rows, summary, meta = read_mcap(mc)
    n_block = res.n_block
    R = design.realizations
    assert {ch.topic for ch in summary.channels.values()} == {
        "/cubli/imu", "/cubli/wheel", "/cubli/tilt", "/cubli/excitation"}
    types = {t: rows[t][0][2] for t in rows}
    assert types == {"/cubli/imu": "sensor_msgs/msg/Imu",
                     "/cubli/wheel": "sensor_msgs/msg/JointState",
                     "/cubli/tilt": "geometry_msgs/msg/Vector3Stamped",
                     "/cubli/excitation": "sensor_msgs/msg/JointState"}
    for t in rows:
        assert len(rows[t]) == R * n_block
    stamps = np.array([r[0] for r in rows["/cubli/imu"]])
    # sample instants on the 20 ms grid, back to back, from the configured start
    assert np.all(np.diff(stamps) == 20_000_000)
    assert stamps[0] == s.start_time_ns
    for t in rows:
        st = np.array([r[0] for r in rows[t]])
        lt = np.array([r[1] for r in rows[t]])
        assert np.array_equal(st, stamps)
        assert np.all(lt - st >= 1_000_000) and np.all(lt - st <= 2_000_000)
    values = {
        "omega_h": [r[3].angular_velocity.x for r in rows["/cubli/imu"]],
        "omega_w": [r[3].velocity[0] for r in rows["/cubli/wheel"]],
        "u": [r[3].effort[0] for r in rows["/cubli/wheel"]],
        "theta_h": [r[3].vector.x for r in rows["/cubli/tilt"]],
        "r": [r[3].effort[0] for r in rows["/cubli/excitation"]],
    }
    assert rows["/cubli/wheel"][0][3].name == ["wheel"]
    assert rows["/cubli/excitation"][0][3].name == ["excitation"]
    n_real = design.samples_per_realization
    for i in range(R):
        start = i * n_block + res.lead
        assert stamps[start] == res.realization_start_ns[i]
        for sig, vals in values.items():
            v = np.array(vals[start:start + n_real])
            assert np.array_equal(v, exp.realizations[i][sig]), sig  # bit for bit
            assert np.array_equal(np.array(vals[i * n_block:(i + 1) * n_block]),
                                  res.blocks[i][sig])
        # idle parts carry r = 0
        idle = np.array(values["r"][i * n_block:start])
        assert idle.size == res.lead and np.all(idle == 0)
    info = meta[0].metadata
    assert meta[0].name == "cubli-sysid"
    assert json.loads(info["realization_start_ns"]) == res.realization_start_ns.tolist()
    assert json.loads(info["true_params"])["C_c"] == DEFAULT_COULOMB


def test_hdf5_records_settings_and_true_parameters(tmp_path):
    from cubli_sysid.io.hdf5 import read_experiment

    design = make_design(N=100, R=2, P=2, Pt=1)
    true = NOMINAL.replace(Theta=6.5e-3)
    res = simulate_edge(design, true, settings=SimSettings(delay=0.01), seed=9)
    path = write_sim_result(tmp_path / "e.hdf5", res)
    exp = read_experiment(path)
    assert exp.metadata["seed"] == 9
    assert exp.metadata["true_params"]["Theta"] == 6.5e-3
    assert exp.metadata["true_params"]["tau"] == 0.01
    assert exp.metadata["settings"]["gyro_noise"] == SimSettings().gyro_noise
    assert np.allclose(exp.metadata["K"], lqr_edge(NOMINAL, FS).K)
    assert exp.units["omega_h"] == "rad/s"
    assert len(exp.realizations) == 2
    for a, b in zip(exp.realizations, res.experiment.realizations, strict=True):
        assert set(a) == {"r", "u", "theta_h", "omega_h", "omega_w"}
        for s in a:
            assert a[s].size == design.samples_per_realization
            assert np.array_equal(a[s], b[s])
    # the logged reference is the design's, sample 0 = first transient sample
    assert np.array_equal(exp.realizations[1]["r"], design.r_full(1))


def test_mcap_and_hdf5_give_the_same_frf(tmp_path):
    """Through the project's readers and estimator: the two logs are the same experiment."""
    from cubli_sysid.frf.estimator import estimate_frf
    from cubli_sysid.io.hdf5 import write_design
    from cubli_sysid.io.ingest import load_experiment

    design = make_design(N=100, R=3, P=2, Pt=1)
    res = simulate_edge(design, settings=SimSettings(idle_before=0.6, idle_after=0.4), seed=5)
    write_sim_result(tmp_path / "e.h5", res)
    write_sim_result(tmp_path / "e.mcap", res)
    write_design(tmp_path / "d.h5", design)
    from_mcap = load_experiment([tmp_path / "e.mcap"], design=tmp_path / "d.h5")
    from_h5 = load_experiment([tmp_path / "e.h5"])
    fa = estimate_frf(design, from_mcap.realizations)
    fb = estimate_frf(design, from_h5.realizations)
    assert np.max(np.abs(fa.G - fb.G)) <= 1e-12 * np.max(np.abs(fb.G))
    assert np.allclose(fa.var_total, fb.var_total, rtol=1e-12, atol=0)
    assert np.allclose(fa.var_noise, fb.var_noise, rtol=1e-12, atol=0)
    starts = [q["start_sample"] for q in from_mcap.metadata["quality"]["realizations"]]
    assert starts == [res.lead + i * res.n_block for i in range(3)]


@pytest.mark.slow
def test_monte_carlo_frf_error_follows_its_variance():
    """Over many seeds (friction off) |G - G_model|^2 / var follows F(2, dof).

    With Gaussian noise a complex error over its variance estimate with ``nu`` real degrees
    of freedom is F(2, nu) distributed: ``nu = 2 (R - 1)`` for the realization scatter and
    ``2 R (P - 1)`` for the period scatter.
    """
    from scipy.stats import f as f_dist

    R, P = 4, 6
    design = make_design(N=100, amp=0.02, R=R, P=P, Pt=settle_periods(100, 8), seed=5)
    s = SimSettings(coulomb=0.0, idle_before=0, idle_after=0)
    G_model = frf_sampled(NOMINAL, design.f, FS)
    q_real, q_period = [], []
    for seed in range(24):
        res = simulate_edge(design, NOMINAL, None, s, seed=100 + seed)
        G, var_real, var_period = simple_frf(design, res.experiment.realizations)
        e2 = np.abs(G - G_model) ** 2
        q_real.append(e2 / var_real)
        q_period.append(e2 / var_period)
    med_real = np.median(np.array(q_real))
    med_period = np.median(np.array(q_period))
    assert abs(med_real / f_dist.median(2, 2 * (R - 1)) - 1) < 0.1, med_real
    assert abs(med_period / f_dist.median(2, 2 * R * (P - 1)) - 1) < 0.1, med_period
