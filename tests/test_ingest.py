"""Ingest: logs of every kind -> time base -> realizations -> the same FRF.

The ROS 2 MCAP files are written here with ``mcap_ros2.writer.Writer`` following the
simulator's layout contract (docs/channel-map.md); JSON MCAP with our writer; HDF5 with
h5py (an experiment file, and a MATLAB v7.3-like file with a user block).
"""

from __future__ import annotations

import warnings

import h5py
import numpy as np
import pytest
from test_frf import make_design, simulate_closed_loop

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.experiment import Experiment
from cubli_sysid.frf.estimator import estimate_frf
from cubli_sysid.io.channels import (
    channel_map_from_mapping,
    default_channel_map,
    get_field,
    parse_field_path,
    read_channel_map,
)
from cubli_sysid.io.frf_file import read_frf
from cubli_sysid.io.grid import place_on_grid
from cubli_sysid.io.hdf5 import write_design, write_experiment
from cubli_sysid.io.ingest import load_experiment
from cubli_sysid.io.inspect import inspect_log
from cubli_sysid.io.json_mcap import write_signals_json_mcap
from cubli_sysid.io.mcap_common import RawSignal
from cubli_sysid.workflows.estimate import estimate_logs

T_NS = 20_000_000  # 50 Hz
LAYOUT = {  # the simulator's ROS 2 layout, as (topic, field)
    "r": ("/cubli/excitation", "effort[0]"),
    "u": ("/cubli/wheel", "effort[0]"),
    "omega_w": ("/cubli/wheel", "velocity[0]"),
    "omega_h": ("/cubli/imu", "angular_velocity.x"),
    "theta_h": ("/cubli/tilt", "vector.x"),
}

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_VEC = "float64 x\nfloat64 y\nfloat64 z\n"
_QUAT = "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
_SEP = "=" * 80 + "\n"


def _msgdef(body: str, deps: dict[str, str]) -> str:
    return body + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps.items())


MSGDEFS = {
    "sensor_msgs/msg/Imu": _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\n"
        "float64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\n"
        "float64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\n"
        "float64[9] linear_acceleration_covariance\n",
        {"std_msgs/Header": _HEADER, "builtin_interfaces/Time": _TIME,
         "geometry_msgs/Quaternion": _QUAT, "geometry_msgs/Vector3": _VEC}),
    "sensor_msgs/msg/JointState": _msgdef(
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort\n",
        {"std_msgs/Header": _HEADER, "builtin_interfaces/Time": _TIME}),
    "geometry_msgs/msg/Vector3Stamped": _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Vector3 vector\n",
        {"std_msgs/Header": _HEADER, "builtin_interfaces/Time": _TIME,
         "geometry_msgs/Vector3": _VEC}),
}


def write_ros2(path, t_ns, sig, delay_ns=None, skip=None):
    """ROS 2 MCAP of the simulator layout; ``skip`` = {topic: [sample indices to omit]}."""
    from mcap_ros2.writer import Writer

    delay_ns = np.zeros(t_ns.size, np.int64) if delay_ns is None else delay_ns
    skip = skip or {}
    with open(path, "wb") as fh:
        w = Writer(fh)
        sc = {k: w.register_msgdef(k, v) for k, v in MSGDEFS.items()}
        for k in range(t_ns.size):
            s = int(t_ns[k])
            hdr = {"stamp": {"sec": s // 10**9, "nanosec": s % 10**9}, "frame_id": "edge"}
            lt = s + int(delay_ns[k])
            msgs = {
                "/cubli/imu": ("sensor_msgs/msg/Imu", {
                    "header": hdr, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    "orientation_covariance": [0.0] * 9,
                    "angular_velocity": {"x": float(sig["omega_h"][k]), "y": 0.0, "z": 0.0},
                    "angular_velocity_covariance": [0.0] * 9,
                    "linear_acceleration": {"x": 0.0, "y": 0.0, "z": 9.81},
                    "linear_acceleration_covariance": [0.0] * 9}),
                "/cubli/wheel": ("sensor_msgs/msg/JointState", {
                    "header": hdr, "name": ["wheel"], "position": [0.0],
                    "velocity": [float(sig["omega_w"][k])], "effort": [float(sig["u"][k])]}),
                "/cubli/tilt": ("geometry_msgs/msg/Vector3Stamped", {
                    "header": hdr, "vector": {"x": float(sig["theta_h"][k]), "y": 0.0,
                                              "z": 0.0}}),
                "/cubli/excitation": ("sensor_msgs/msg/JointState", {
                    "header": hdr, "name": ["excitation"], "position": [], "velocity": [],
                    "effort": [float(sig["r"][k])]}),
            }
            for topic, (typ, msg) in msgs.items():
                if k in skip.get(topic, ()):
                    continue
                w.write_message(topic, sc[typ], msg, log_time=lt, publish_time=lt)
        w.finish()
    return path


def build_log(design, reals, seed=0, idle=(30, 90), t0_s=None):
    """Realizations back to back with random idle gaps (r = 0, outputs noisy) around them.

    Returns sample instants [ns], the signals, and each realization's start (sample index).
    """
    rng = np.random.default_rng(seed)
    parts = {k: [] for k in reals[0]}
    starts, pos = [], 0
    for i in range(len(reals) + 1):
        n = int(rng.integers(*idle))
        for k in parts:
            parts[k].append(np.zeros(n) if k == "r" else 1e-3 * rng.standard_normal(n))
        pos += n
        if i < len(reals):
            starts.append(pos)
            for k in parts:
                parts[k].append(reals[i][k])
            pos += reals[i][k].size
    sig = {k: np.concatenate(v) for k, v in parts.items()}
    t0 = int((1.7e9 + rng.uniform(0, 1e6)) * 1e9) if t0_s is None else int(t0_s * 1e9)
    t0 -= t0 % 1000  # microsecond stamps, not on a round second
    return t0 + np.arange(sig["r"].size, dtype=np.int64) * T_NS, sig, starts


@pytest.fixture(scope="module")
def case():
    d = make_design(R=3, P=3, Pt=1, N=50, lines=np.arange(1, 13), amp=0.05, seed=21)
    reals = simulate_closed_loop(d, sigma_in=0.05, sigma_out=(1e-4, 1e-3, 0.05), seed=22)
    ref = estimate_frf(d, reals)
    return d, reals, ref


def _same(frf, ref):
    np.testing.assert_allclose(frf.G, ref.G, rtol=1e-12, atol=0)
    np.testing.assert_allclose(frf.var_total, ref.var_total, rtol=1e-10)
    np.testing.assert_allclose(frf.var_noise, ref.var_noise, rtol=1e-10)
    np.testing.assert_allclose(frf.cov_noise, ref.cov_noise, rtol=1e-10, atol=1e-30)


# --------------------------------------------------------------------------- channel maps


def test_field_paths_and_maps(tmp_path):
    assert parse_field_path("a.b[2].c") == ("a", "b", 2, "c")
    assert get_field({"a": {"b": [0, 1, {"c": 5}]}}, ("a", "b", 2, "c")) == 5
    with pytest.raises(KeyError):
        get_field({"a": 1}, ("b",))
    m = default_channel_map()
    assert {s: (c.topic, c.field) for s, c in m.signals.items()} == LAYOUT
    p = tmp_path / "m.toml"
    p.write_text('[time]\nstamp = "log_time"\n[signals.u]\ntopic = "/x"\nfield = "a..b"\n')
    with pytest.raises(CubliError, match=r"\[signals.u\].*empty name"):
        read_channel_map(p)
    p.write_text('[signals.u]\ntopic = "/x"\nscale = 0\n')
    with pytest.raises(CubliError, match="scale"):
        read_channel_map(p)
    p.write_text('[signals.u]\nfield = "x"\n')
    with pytest.raises(CubliError, match="'topic'"):
        read_channel_map(p)
    p.write_text("[signals.u\n")
    with pytest.raises(CubliError, match="not a valid TOML file"):
        read_channel_map(p)
    with pytest.raises(CubliError, match=r"no \[signals.theta_h\] table"):
        channel_map_from_mapping({"signals": {"u": {"topic": "/x"}}}).subset(("u", "theta_h"))


# --------------------------------------------------------------------------- same FRF


def test_hdf5_ros2_json_identical(case, tmp_path):
    """One file per realization, random offsets and idle gaps, three formats: same FRF."""
    d, reals, ref = case
    design_file = write_design(tmp_path / "design.h5", d)
    exp_file = write_experiment(tmp_path / "exp.h5", Experiment(d, reals, d.fs))
    ros, js = [], []
    true_starts = []
    for i in (2, 0, 1):  # file order does not matter
        t, sig, starts = build_log(d, [reals[i]], seed=40 + i)
        true_starts.append((i, t[starts[0]] * 1e-9))
        ros.append(write_ros2(tmp_path / f"ros_{i}.mcap", t, sig, delay_ns=np.full(t.size, 3e5)))
        js.append(write_signals_json_mcap(tmp_path / f"json_{i}.mcap", t, sig, LAYOUT,
                                          log_delay_ns=700_000))
    f_h5 = estimate_logs([exp_file])
    f_ros = estimate_logs(ros, design=design_file)
    f_js = estimate_logs(js, design=design_file, output=tmp_path / "frf.h5")
    for f in (f_h5, f_ros, f_js):
        _same(f, ref)
    back = read_frf(tmp_path / "frf.h5")
    _same(back, ref)
    np.testing.assert_allclose(back.G_realizations, ref.G_realizations, rtol=1e-12)
    q = back.quality
    for i, t_start in true_starts:
        m = q["realizations"][i]
        assert m["realization"] == i
        assert abs(m["t_start"] - t_start) < 1e-6
        assert m["match"] > 0.999999 and abs(m["gain"] - 1) < 1e-9
        assert m["source"] == f"json_{i}.mcap"
    assert q["dropped"] == {} and q["summary"]["lines"] == 12
    assert len(q["segments"]) == 3


def test_one_log_split_anywhere(case, tmp_path):
    """All realizations in one recording, cut into files mid-realization: same FRF."""
    d, reals, ref = case
    t, sig, starts = build_log(d, reals, seed=5)
    cuts = [0, starts[0] + 75, starts[2] - 7, t.size]  # cuts inside realizations 0 and 1
    files = []
    for j in range(3):
        sl = slice(cuts[j], cuts[j + 1])
        files.append(write_ros2(tmp_path / f"part{j}.mcap", t[sl], {k: v[sl] for k, v in
                                                                   sig.items()}))
    exp = load_experiment(files, design=d)
    for i in range(d.realizations):
        for k in reals[i]:
            np.testing.assert_array_equal(exp.realizations[i][k], reals[i][k])
    q = exp.metadata["quality"]
    assert [m["start_sample"] for m in q["realizations"]] == starts
    assert len(q["segments"]) == 1
    # a rosbag2 directory holding the same files
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: 5\n")
    for f in files:
        (bag / f.name).write_bytes(f.read_bytes())
    _same(estimate_logs([bag], design=d), ref)


def test_headerless_jittered_log_times(case, tmp_path):
    """Topics without header, placed on the grid by receive time (delay in [0, T))."""
    d, reals, ref = case
    t, sig, _ = build_log(d, reals, seed=9)
    rng = np.random.default_rng(3)
    delay = rng.uniform(0, 0.999 * T_NS, t.size).astype(np.int64)
    p = write_signals_json_mcap(tmp_path / "hl.mcap", t, sig, LAYOUT, log_delay_ns=delay,
                                header=["/cubli/imu"])  # wheel, tilt, excitation headerless
    cm = tmp_path / "map.toml"
    text = '[time]\nstamp = "log_time"\n'
    for s, (topic, fld) in LAYOUT.items():
        text += f'[signals.{s}]\ntopic = "{topic}"\nfield = "{fld}"\n'
    cm.write_text(text)
    # all topics by log time (the stamped one too): grid phase from the receive times alone
    exp = load_experiment([p], design=d, channels=cm)
    for i in range(d.realizations):
        for k in reals[i]:
            np.testing.assert_array_equal(exp.realizations[i][k], reals[i][k])
    jit = exp.metadata["quality"]["jitter"]
    assert set(jit) == set(LAYOUT)
    spread = (delay.max() - delay.min()) * 1e-9
    for j in jit.values():
        assert 0 <= j["min"] and j["max"] < 0.02
        assert abs((j["max"] - j["min"]) - spread) < 1e-6
    # mixed: the IMU by its header stamps, the rest by receive time (true delays reported)
    cm.write_text(text.replace('stamp = "log_time"', 'stamp = "header.stamp"', 1)
                  .replace('field = "angular_velocity.x"',
                           'field = "angular_velocity.x"\nstamp = "header.stamp"')
                  .replace('[time]\nstamp = "header.stamp"', '[time]\nstamp = "log_time"'))
    f = estimate_logs([p], design=d, channels=cm)
    _same(f, ref)
    j = f.quality["jitter"]["u"]
    assert "omega_h" not in f.quality["jitter"]
    assert abs(j["max"] - delay.max() * 1e-9) < 1e-6 and abs(j["min"] - delay.min() * 1e-9) < 1e-6
    assert abs(j["mean"] - delay.mean() * 1e-9) < 1e-6


def test_dropped_and_duplicated_samples(case, tmp_path):
    d, reals, ref = case
    t, sig, starts = build_log(d, reals, seed=11)
    k_drop = starts[1] + 125
    p = write_ros2(tmp_path / "drop.mcap", t, sig, skip={"/cubli/tilt": [k_drop]})
    with pytest.raises(CubliError) as ei:
        load_experiment([p], design=d)
    msg = str(ei.value)
    assert "signal theta_h (topic /cubli/tilt): 1 dropped" in msg
    t_rel = (t[k_drop] - t[0]) * 1e-9
    assert f"{t_rel:.3f}" in msg and "--max-dropped" in msg
    with pytest.warns(CubliWarning, match="1 dropped sample.* interpolated"):
        exp = load_experiment([p], design=d, max_dropped=1)
    q = exp.metadata["quality"]
    assert q["dropped"]["theta_h"]["count"] == 1
    assert abs(q["dropped"]["theta_h"]["times"][0] - t_rel) < 1e-6
    x = exp.realizations[1]["theta_h"]
    j = k_drop - starts[1]
    assert x[j] == pytest.approx(0.5 * (reals[1]["theta_h"][j - 1] + reals[1]["theta_h"][j + 1]))
    # a duplicate (same sample logged twice) is counted and harmless
    t2 = np.insert(t, k_drop, t[k_drop])
    sig2 = {k: np.insert(v, k_drop, v[k_drop]) for k, v in sig.items()}
    f = estimate_logs([write_ros2(tmp_path / "dup.mcap", t2, sig2)], design=d)
    _same(f, ref)
    assert all(v["count"] == 1 and v["conflicting"] == 0 for v in f.quality["duplicates"].values())


def test_matlab_v73_through_channel_map(case, tmp_path):
    d, reals, ref = case
    t, sig, starts = build_log(d, reals, seed=13)
    p = tmp_path / "log.mat"
    with h5py.File(p, "w", userblock_size=512) as fh:
        g = fh.create_group("log")
        g.attrs["MATLAB_class"] = np.bytes_("struct")
        for k in ("r", "u"):
            ds = g.create_dataset(k, data=sig[k][None, :])  # MATLAB row vector: 1 x L
            ds.attrs["MATLAB_class"] = np.bytes_("double")
        y = np.stack([sig["theta_h"], sig["omega_h"], 1000 * sig["omega_w"]])  # 3 x L
        g.create_dataset("y", data=y).attrs["MATLAB_class"] = np.bytes_("double")
        g.create_dataset("t", data=(t - t[0])[:, None] * 1e-9)
    with open(p, "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: test HDF5 schema 1.00 .")
    cm = tmp_path / "mat.toml"
    cm.write_text('[time]\ndataset = "/log/t"\n'
                  '[signals.r]\ntopic = "/log/r"\n[signals.u]\ntopic = "log/u"\n'
                  '[signals.theta_h]\ntopic = "/log/y"\nfield = "[0]"\n'
                  '[signals.omega_h]\ntopic = "/log/y"\nfield = "[1]"\n'
                  '[signals.omega_w]\ntopic = "/log/y"\nfield = "[2]"\nscale = 0.001\n')
    f = estimate_logs([p], design=d, channels=cm)
    np.testing.assert_allclose(f.G, ref.G, rtol=1e-12)
    np.testing.assert_allclose(f.var_noise, ref.var_noise, rtol=1e-9)
    info = inspect_log(p)
    assert {"/log/r", "/log/y", "/log/t"} <= {x["path"] for x in info["datasets"]}
    cm.write_text(cm.read_text().replace('topic = "/log/y"\nfield = "[2]"', 'topic = "/log/z"'))
    with pytest.raises(CubliError, match="signal omega_w: no dataset /log/z"):
        estimate_logs([p], design=d, channels=cm)


def test_bad_input(case, tmp_path):
    d, reals, ref = case
    t, sig, starts = build_log(d, reals, seed=17)
    good = write_ros2(tmp_path / "g.mcap", t, sig)
    cm = tmp_path / "m.toml"
    base = default_channel_map()

    def write_map(**over):
        text = "[time]\nstamp = \"header.stamp\"\n"
        for s, c in base.signals.items():
            topic, fld = over.get(s, (c.topic, c.field))
            text += f'[signals.{s}]\ntopic = "{topic}"\nfield = "{fld}"\n'
        cm.write_text(text)
        return cm

    with pytest.raises(CubliError, match="topic /imu .signal omega_h. is in none of the logs"):
        load_experiment([good], design=d, channels=write_map(omega_h=("/imu", "x")))
    with pytest.raises(CubliError, match=r"topic /cubli/imu: field 'angular_velocity\.q'"):
        load_experiment([good], design=d,
                        channels=write_map(omega_h=("/cubli/imu", "angular_velocity.q")))
    with pytest.raises(CubliError, match=r"field 'header\.frame_id' .signal omega_h. is str"):
        load_experiment([good], design=d,
                        channels=write_map(omega_h=("/cubli/imu", "header.frame_id")))
    bad = dict(sig)
    bad["omega_w"] = sig["omega_w"].copy()
    bad["omega_w"][starts[0] + 5] = np.nan
    with pytest.raises(CubliError, match="signal omega_w .topic /cubli/wheel.*NaN"):
        load_experiment([write_ros2(tmp_path / "nan.mcap", t, bad)], design=d)
    other = make_design(R=3, P=3, Pt=1, N=50, lines=np.arange(1, 13), amp=0.05, seed=99)
    with pytest.raises(CubliError, match="signal r: the logged reference does not match "
                                         "design realization 0"):
        load_experiment([good], design=other)
    cut = starts[2] + 150
    short = write_ros2(tmp_path / "short.mcap", t[:cut], {k: v[:cut] for k, v in sig.items()})
    with pytest.raises(CubliError, match=r"design realization 2 starts at t = .* but only "
                                         r"150 of its 200 samples .*too few periods"):
        load_experiment([short], design=d)
    with pytest.raises(CubliError, match="--design is required"):
        load_experiment([good])
    with pytest.raises(CubliError, match="neither MCAP nor HDF5"):
        (tmp_path / "x.txt").write_text("hello")
        load_experiment([tmp_path / "x.txt"], design=d)
    with pytest.raises(CubliError, match="needs a channel map"):
        with h5py.File(tmp_path / "f.h5", "w") as fh:
            fh["u"] = np.zeros(3)
        load_experiment([tmp_path / "f.h5"], design=d)


def test_realization_found_twice_is_warned(case, tmp_path):
    d, reals, ref = case
    t, sig, _ = build_log(d, reals, seed=3)
    a = write_ros2(tmp_path / "a.mcap", t, sig)
    t2, sig2, _ = build_log(d, reals[:1], seed=4)
    b = write_ros2(tmp_path / "b.mcap", t2 + 10**12, sig2)  # realization 0 again, later
    # both play realization 0 equally well (correlation 1 to rounding): either is used,
    # the warning names the other
    with pytest.warns(CubliWarning, match=r"design realization 0 also matches in [ab]\.mcap"):
        f = estimate_logs([a, b], design=d)
    assert f.quality["realizations"][0]["source"] in ("a.mcap", "b.mcap")


def test_residual_transient_warned(tmp_path):
    d = make_design(R=2, P=4, Pt=0, N=100, lines=np.arange(1, 21), amp=0.05, seed=21)
    reals = simulate_closed_loop(d, sigma_in=0.01, sigma_out=(1e-5, 1e-4, 0.01), seed=1,
                                 steady=False)  # the slow wheel mode has not settled
    p = write_experiment(tmp_path / "e.h5", Experiment(d, reals, d.fs))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        exp = load_experiment([p])
    assert any(issubclass(x.category, CubliWarning) and "residual transient" in str(x.message)
               for x in w)
    assert any("residual transient" in s for s in exp.metadata["quality"]["warnings"])
    steady = simulate_closed_loop(d, sigma_in=0.01, sigma_out=(1e-5, 1e-4, 0.01), seed=1)
    p2 = write_experiment(tmp_path / "s.h5", Experiment(d, steady, d.fs))
    exp2 = load_experiment([p2])
    assert exp2.metadata["quality"]["warnings"] == []
    vals = [v for tc in exp2.metadata["quality"]["transient"] for v in tc.values() if v]
    assert max(vals) < 3.0


def test_place_on_grid_segments():
    """A pause longer than the gap starts a new segment, each with its own grid phase."""
    fs = 50.0
    n1, n2 = np.arange(100), np.arange(80)
    t = np.concatenate([n1 * T_NS, 10**10 + 7_000_000 + n2 * T_NS])
    v = np.arange(t.size, dtype=float)
    raw = {"a": RawSignal("a", "/a", "", t, v, False),
           "b": RawSignal("b", "/b", "", t + 1000, 2 * v, False)}
    segs, facts = place_on_grid(raw, fs)
    assert [s.length for s in segs] == [100, 80]
    np.testing.assert_array_equal(segs[1].signals["b"], 2 * v[100:])
    assert abs(segs[1].t0 - (10 + 0.007)) < 1e-5


def test_inspect_mcap(case, tmp_path):
    d, reals, _ = case
    t, sig, _ = build_log(d, reals[:1], seed=1, idle=(5, 6))
    p = write_ros2(tmp_path / "i.mcap", t, sig)
    info = inspect_log(p)
    topics = {x["topic"]: x for x in info["topics"]}
    assert set(topics) == {"/cubli/imu", "/cubli/wheel", "/cubli/tilt", "/cubli/excitation"}
    imu = topics["/cubli/imu"]
    assert imu["type"] == "sensor_msgs/msg/Imu" and imu["count"] == t.size
    assert imu["rate_hz"] == pytest.approx(50.0, rel=1e-6)
    fields = dict(imu["fields"])
    assert fields["angular_velocity.x"] == "float" and fields["header.stamp.sec"] == "int"
    assert dict(topics["/cubli/wheel"]["fields"])["effort[0]"] == "float"
    assert info["duration_s"] == pytest.approx((t[-1] - t[0]) * 1e-9)
