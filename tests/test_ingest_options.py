"""What users hit first (issue 14 items 8-14): headerless topics, no logged reference,
ambiguous segmentation, already-segmented arrays, other inputs excited, P = 2, units."""

from __future__ import annotations

import json
import warnings

import h5py
import numpy as np
import pytest
from test_frf import make_design, simulate_closed_loop
from test_ingest import LAYOUT, T_NS, _same, build_log, write_ros2

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.frf.estimator import estimate_frf
from cubli_sysid.io.hdf5 import write_design
from cubli_sysid.workflows.estimate import estimate_logs

SIGNALS = ("r", "u", "theta_h", "omega_h", "omega_w")


@pytest.fixture(scope="module")
def case():
    d = make_design(R=3, P=3, Pt=1, N=50, lines=np.arange(1, 13), amp=0.05, seed=21)
    reals = simulate_closed_loop(d, sigma_in=0.05, sigma_out=(1e-4, 1e-3, 0.05), seed=22)
    return d, reals, estimate_frf(d, reals)


def map_file(tmp_path, extra: str = "", **over) -> str:
    text = '[time]\nstamp = "header.stamp"\n'
    for s, (topic, fld) in LAYOUT.items():
        topic, fld = over.get(s, (topic, fld))
        text += f'[signals.{s}]\ntopic = "{topic}"\nfield = "{fld}"\n'
    p = tmp_path / "map.toml"
    p.write_text(text + extra)
    return str(p)


def float64_log(path, t_ns, r, delay_ns=2_000_000):
    """``std_msgs/Float64`` (no header) on /ref, published ``delay_ns`` after each sample."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        sc = w.register_msgdef("std_msgs/msg/Float64", "float64 data\n")
        for k in range(t_ns.size):
            lt = int(t_ns[k]) + delay_ns
            w.write_message("/ref", sc, {"data": float(r[k])}, log_time=lt, publish_time=lt)
        w.finish()
    return path


def test_headerless_topic_placed_by_log_time(case, tmp_path):
    d, reals, ref = case
    t, sig, _ = build_log(d, reals, seed=3)
    main = write_ros2(tmp_path / "main.mcap", t, sig)
    refp = float64_log(tmp_path / "ref.mcap", t, sig["r"])
    cm = map_file(tmp_path, r=("/ref", "data"))
    frf = estimate_logs([main, refp], design=d, channels=cm)
    _same(frf, ref)
    assert "no header" in frf.quality["stamps"]["r"]
    assert frf.quality["jitter"]["r"]["max"] == pytest.approx(2e-3, abs=1e-6)
    # a type that has a header but not the named field keeps its error
    cm2 = map_file(tmp_path, r=("/cubli/excitation", "effort[0]"))
    text = open(cm2).read().replace('[signals.r]\n', '[signals.r]\nstamp = "header.stmp"\n')
    open(cm2, "w").write(text)
    with pytest.raises(CubliError, match="no stamp field 'header.stmp'"):
        estimate_logs([main], design=d, channels=cm2)


def test_no_reference_logged(case, tmp_path):
    d, reals, ref = case
    t, sig, _ = build_log(d, reals, seed=4)
    p = write_ros2(tmp_path / "log.mcap", t, sig)
    with pytest.warns(CubliWarning, match="no reference logged.*closed loop"):
        frf = estimate_logs([p], design=d, reference=None)
    assert frf.quality["reference"] is None
    # aligned on the input instead of the reference: the same FRF within its uncertainty
    z = np.abs(frf.G - ref.G) / np.sqrt(ref.var_total)
    assert np.median(z) < 1.0 and np.all(z < 5), np.round(z, 2)
    # in closed loop the input's best match may sit a sample off the reference's
    starts = [m["start_sample"] for m in frf.quality["realizations"]]
    want = [m["start_sample"] for m in estimate_logs([p], design=d).quality["realizations"]]
    assert np.all(np.abs(np.subtract(starts, want)) <= 1), (starts, want)
    assert min(m["match"] for m in frf.quality["realizations"]) > 0.5


def test_ambiguous_realizations_resolved_by_order_or_starts(tmp_path, cli):
    base = make_design(R=2, P=3, Pt=1, N=50, lines=np.arange(1, 13), amp=0.05, seed=5)
    d = Design(fs=base.fs, samples_per_period=50, periods=3, transient_periods=1,
               lines=base.lines, amplitudes=base.amplitudes,
               phases=np.vstack([base.phases[0], base.phases[0]]), seed=5)
    reals = simulate_closed_loop(d, sigma_in=0.05, sigma_out=(1e-4, 1e-3, 0.05), seed=6)
    t, sig, starts = build_log(d, reals, seed=7)
    p = write_ros2(tmp_path / "log.mcap", t, sig)
    with pytest.raises(CubliError) as info:
        estimate_logs([p], design=d)
    msg = str(info.value)
    assert "overlapping" in msg and "--realization-order" in msg and "--starts" in msg
    t0 = [round(t[k] * 1e-9, 3) for k in starts]
    for s in map(str, t0):
        assert s in msg
    a = estimate_logs([p], design=d, order="file")
    assert [m["start_sample"] for m in a.quality["realizations"]] == starts
    b = estimate_logs([p], design=d, starts=[t[k] * 1e-9 for k in starts])
    np.testing.assert_array_equal(a.G, b.G)
    c = estimate_logs([p], design=d, order=[1, 0])
    assert [m["realization"] for m in c.quality["realizations"]] == [0, 1]
    assert c.quality["realizations"][0]["start_sample"] == starts[1]
    with pytest.raises(CubliError, match="--starts: 3 value"):
        estimate_logs([p], design=d, starts=[1.0, 2.0, 3.0])
    design = write_design(tmp_path / "design.h5", d)
    r = cli("estimate", p, "--design", design, "-o", tmp_path / "a.h5")
    assert r.code == 2 and "--realization-order" in r.stderr
    for opt in (("--realization-order", "file"), ("--realization-order", "1,0"),
                ("--starts", ",".join(f"{t[k] * 1e-9:.6f}" for k in starts))):
        r = cli("estimate", p, "--design", design, "-o", tmp_path / "a.h5", "--force", *opt)
        assert r.code == 0, (opt, r.stderr)
    r = cli("estimate", p, "--design", design, "-o", tmp_path / "a.h5", "--force",
            "--starts", "x,y")
    assert r.code == 2 and "comma-separated numbers" in r.stderr


def segmented_array(reals, axes):
    """(N, channel, record, period) for the signals in SIGNALS, then transposed to
    ``axes``."""
    N = 50
    a = np.stack([np.stack([rz[s].reshape(-1, N).T for s in SIGNALS], axis=1)
                  for rz in reals], axis=2)  # (N, channel, record, period)
    order = [("sample", "channel", "realization", "period").index(x) for x in axes]
    return np.transpose(a, order)


def segmented_map(tmp_path, topic: str, axes) -> str:
    text = f"[layout]\naxes = {json.dumps(list(axes))}\n"
    for i, s in enumerate(SIGNALS):
        text += f'[signals.{s}]\ntopic = "{topic}"\nfield = "[{i}]"\n'
    p = tmp_path / "seg.toml"
    p.write_text(text)
    return str(p)


def test_already_segmented_npy_and_hdf5(case, tmp_path):
    d, reals, ref = case
    axes = ("sample", "channel", "realization", "period")
    np.save(tmp_path / "x.npy", segmented_array(reals, axes))
    frf = estimate_logs([tmp_path / "x.npy"], design=d,
                        channels=segmented_map(tmp_path, "x.npy", axes))
    _same(frf, ref)
    assert frf.quality["layout"] == list(axes)
    from cubli_sysid.io.inspect import format_inspection, inspect_log

    info = inspect_log(tmp_path / "x.npy")
    assert info["shape"] == [50, 5, 3, 4] and "[layout]" in format_inspection(info)
    # an N-D HDF5 dataset in another axis order
    axes2 = ("realization", "period", "channel", "sample")
    with h5py.File(tmp_path / "x.h5", "w") as fh:
        fh.create_dataset("/data/x", data=segmented_array(reals, axes2))
    frf = estimate_logs([tmp_path / "x.h5"], design=d,
                        channels=segmented_map(tmp_path, "/data/x", axes2))
    _same(frf, ref)
    # records already in steady state (no transient period stored): estimated as the
    # kept periods of a design without transient periods
    from dataclasses import replace

    np.save(tmp_path / "s.npy", segmented_array(reals, axes)[..., 1:])
    with pytest.warns(CubliWarning, match="steady state"):
        frf = estimate_logs([tmp_path / "s.npy"], design=d,
                            channels=segmented_map(tmp_path, "s.npy", axes))
    d0 = replace(d, transient_periods=0)
    _same(frf, estimate_frf(d0, [{s: rz[s][50:] for s in rz} for rz in reals]))
    with pytest.raises(CubliError, match="with a channel map with \\[layout\\]|\\[layout\\]"):
        estimate_logs([tmp_path / "s.npy"], design=d)
    bad = segmented_map(tmp_path, "x.npy", axes[:3])
    with pytest.raises(CubliError, match="has 4 axes"):
        estimate_logs([tmp_path / "x.npy"], design=d, channels=bad)


def test_other_input_excited_is_warned(case, tmp_path):
    d, reals, ref = case
    t, sig, _ = build_log(d, reals, seed=8)
    rng = np.random.default_rng(0)
    p = write_ros2(tmp_path / "log.mcap", t, {**sig, "omega_h": sig["omega_h"]})
    # a second input logged in /cubli/imu's angular_velocity.y: excited or only noise
    for name, u2 in (("excited", 0.5 * np.roll(sig["r"], 7)),
                     ("quiet", 1e-4 * rng.standard_normal(t.size))):
        from mcap_ros2.writer import Writer
        from test_ingest import MSGDEFS

        q = tmp_path / f"{name}.mcap"
        with open(q, "wb") as fh:
            w = Writer(fh)
            sc = w.register_msgdef("geometry_msgs/msg/Vector3Stamped",
                                   MSGDEFS["geometry_msgs/msg/Vector3Stamped"])
            for k in range(t.size):
                s = int(t[k])
                w.write_message("/u2", sc, {"header": {"stamp": {"sec": s // 10**9,
                                                                 "nanosec": s % 10**9},
                                                       "frame_id": ""},
                                            "vector": {"x": float(u2[k]), "y": 0.0,
                                                       "z": 0.0}}, log_time=s,
                                publish_time=s)
            w.finish()
        cm = map_file(tmp_path, extra='[signals.u2]\ntopic = "/u2"\nfield = "vector.x"\n'
                      'role = "input"\n')
        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("always")
            estimate_logs([p, q], design=d, channels=cm)
        hit = [str(w.message) for w in got if "another input was excited" in str(w.message)]
        assert bool(hit) == (name == "excited"), hit


def test_p2_transient_check_says_why(tmp_path):
    d = make_design(R=2, P=2, Pt=1, N=50, lines=np.arange(1, 13), amp=0.05, seed=9)
    reals = simulate_closed_loop(d, sigma_in=0.05, sigma_out=(1e-4, 1e-3, 0.05), seed=10)
    t, sig, _ = build_log(d, reals, seed=11)
    p = write_ros2(tmp_path / "log.mcap", t, sig)
    with pytest.warns(CubliWarning, match="residual transient not checked.*P = 2"):
        frf = estimate_logs([p], design=d)
    assert any("not checked" in w for w in frf.quality["warnings"])


def test_units_from_the_channel_map_and_start_time(case, tmp_path):
    from cubli_sysid.report.sections import g_unit_of

    d, reals, ref = case
    sig = {s: np.concatenate([rz[s] for rz in reals]) for s in SIGNALS}
    with h5py.File(tmp_path / "f.h5", "w") as fh:
        for s, x in sig.items():
            fh.create_dataset(f"log/{s}", data=x)
        fh.create_dataset("log/t", data=np.arange(sig["r"].size) / d.fs)
    text = '[time]\ndataset = "/log/t"\n' + "".join(
        f'[signals.{s}]\ntopic = "/log/{s}"\n' + ('unit = "V"\n' if s in "ru" else "")
        for s in SIGNALS)
    (tmp_path / "m.toml").write_text(text)
    frf = estimate_logs([tmp_path / "f.h5"], design=d, channels=tmp_path / "m.toml")
    assert frf.quality["units"]["u"] == "V" and frf.quality["units"]["theta_h"] == "rad"
    assert "V" in g_unit_of("theta_h", "u", frf.quality["units"])
    assert "A" not in g_unit_of("theta_h", "u", frf.quality["units"])
    assert frf.quality["realizations"][0]["t_start"] == 0.0
    assert T_NS  # the shared time step of the ROS 2 helper


def test_cli_json_reports_readers_and_salvage(case, cli, tmp_path):
    """``estimate --json`` and ``inspect --json`` say per file which reader read it, how
    many chunks were read and which were refused and why; ``--salvage`` drops a damaged
    chunk instead of refusing the file."""
    import struct

    from test_ingest_damage import chunk_data_range, chunk_offsets

    d, reals, _ref = case
    t, sig, _ = build_log(d, reals, seed=12)
    p = write_ros2(tmp_path / "log.mcap", t, sig)
    design = write_design(tmp_path / "design.h5", d)
    r = cli("estimate", p, "--design", design, "-o", tmp_path / "a.h5", "--json")
    assert r.code == 0, r.stderr
    rd = json.loads(r.stdout)["readers"]
    assert [x["reader"] for x in rd] == ["fast"] and rd[0]["chunks_read"] >= 1
    assert rd[0]["chunks_refused"] == []
    info = json.loads(cli("inspect", p, "--json").stdout)
    assert info["files"][0]["source"] == "summary"
    # one idle-time chunk damaged: refused by default, dropped with --salvage
    from test_hardening import rewrite_mcap

    rewrite_mcap(p, tmp_path / "chunks.mcap", chunk_size=2048)
    data = bytearray((tmp_path / "chunks.mcap").read_bytes())
    off = chunk_offsets(bytes(data))[-1]
    a, b = chunk_data_range(bytes(data), off)
    data[(a + b) // 2] ^= 0x01
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    r = cli("estimate", tmp_path / "bad.mcap", "--design", design, "-o", tmp_path / "b.h5")
    assert r.code == 2 and f"chunk at byte {off}" in r.stderr and "--salvage" in r.stderr
    assert not (tmp_path / "b.h5").exists()
    r = cli("estimate", tmp_path / "bad.mcap", "--design", design, "-o", tmp_path / "b.h5",
            "--salvage", "--json")
    assert r.code == 0, r.stderr
    refused = json.loads(r.stdout)["readers"][0]["chunks_refused"]
    assert [c["offset"] for c in refused] == [off] and "CRC" in refused[0]["reason"]
    assert struct  # the chunk layout helpers come from test_ingest_damage
