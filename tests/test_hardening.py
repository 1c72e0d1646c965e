"""Hardening (issue 8): every bad input a user can give, through the command line (each
call under an address-space limit and a timeout; issue 15's cases are in
``test_hardening_limits.py`` and ``test_hardening_fuzz.py``).

Each case checks the contract: exit code 2, exactly one line on stderr naming the
file/signal/topic/field and what is wrong, no traceback, nothing written (no output, no
temporary ``.part`` file left) and every input byte-for-byte unchanged. Recoverable problems
succeed with a warning on stderr that is also recorded in the output's metadata.

The bad files are built from valid ones: a small design (fs = 50 Hz, N = 100, 10 lines,
R = 2, 1 transient + P = 4 periods), one simulated experiment of it, written as experiment
HDF5, ROS 2 MCAP (the simulator's writer) and JSON MCAP (our writer, with stamps we choose).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import run_cli
from hostile import limits_in_process
from test_fuzz_mcap import record_spans

from cubli_sysid.edge.simulation import simulate_edge
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.io.frf_file import read_frf
from cubli_sysid.io.hdf5 import write_design, write_experiment
from cubli_sysid.io.json_mcap import write_signals_json_mcap
from cubli_sysid.io.mcap_ros2 import write_ros2_mcap

T_NS = 20_000_000  # 50 Hz
LAYOUT = {  # the simulator's ROS 2 layout (= data/channel-maps/simulator.toml)
    "r": ("/cubli/excitation", "effort[0]"),
    "u": ("/cubli/wheel", "effort[0]"),
    "omega_w": ("/cubli/wheel", "velocity[0]"),
    "omega_h": ("/cubli/imu", "angular_velocity.x"),
    "theta_h": ("/cubli/tilt", "vector.x"),
}
SIGNALS = ("r", "u", "theta_h", "omega_h", "omega_w")
T0_NS = 1_700_000_000 * 10**9


# --------------------------------------------------------------------------- helpers


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot(d: Path) -> dict[str, str]:
    """Name -> hash of every file under ``d`` (hidden temporaries included)."""
    return {str(p.relative_to(d)): sha(p) for p in sorted(d.rglob("*")) if p.is_file()}


@contextlib.contextmanager
def untouched(d: Path):
    """Assert that the block neither changes nor adds nor removes any file under ``d``."""
    before = snapshot(d)
    yield
    after = snapshot(d)
    assert after == before, {"added": sorted(set(after) - set(before)),
                             "changed": sorted(k for k in before if after.get(k) != before[k])}


def refused(res, *words: str) -> str:
    """The CLI result is a clean user error mentioning every word; returns the line."""
    assert res.code == 2, (res.code, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    line = lines[0]
    assert line.startswith("cubli-sysid: error: "), line
    for w in words:
        assert w in line, (w, line)
    return line


def warnings_of(res) -> list[str]:
    return [ln[len("warning: "):] for ln in res.stderr.splitlines() if ln.startswith("warning: ")]


def series(exp, realizations=None, cut=None):
    """Realizations of an experiment concatenated into one continuous record."""
    idx = range(len(exp.realizations)) if realizations is None else realizations
    parts = {s: [] for s in SIGNALS}
    for i in idx:
        n = len(exp.realizations[i]["r"]) if cut is None or cut.get(i) is None else cut[i]
        for s in SIGNALS:
            parts[s].append(np.asarray(exp.realizations[i][s][:n], dtype=float))
    return {s: np.concatenate(v) for s, v in parts.items()}


def json_log(path: Path, sig: dict, stamps: np.ndarray | None = None) -> Path:
    """JSON MCAP of the simulator layout with header stamps ``stamps`` [ns]."""
    n = len(sig["r"])
    if stamps is None:
        stamps = T0_NS + np.arange(n, dtype=np.int64) * T_NS
    return write_signals_json_mcap(path, np.asarray(stamps, np.int64), sig, LAYOUT)


def rewrite_mcap(src: Path, dst: Path, chunked: bool = True, chunk_size: int = 1 << 20,
                 summary: bool = True, schema_of: dict | None = None) -> Path:
    """Copy an MCAP file's messages into a new layout (chunking, summary/index on or off);
    ``schema_of`` = {topic: schema name} re-labels a topic's schema (wrong message type)."""
    from mcap.reader import make_reader
    from mcap.writer import IndexType, Writer

    with open(src, "rb") as fi, open(dst, "wb") as fo:
        r = make_reader(fi)
        summ = r.get_summary()
        w = Writer(fo, chunk_size=chunk_size, use_chunking=chunked,
                   index_types=IndexType.ALL if summary else IndexType.NONE,
                   repeat_channels=summary, repeat_schemas=summary, use_statistics=summary,
                   use_summary_offsets=summary)
        w.start(profile="ros2", library="test")
        by_name = {sc.name: sc for sc in summ.schemas.values()}
        sid = {sc.id: w.register_schema(sc.name, sc.encoding, sc.data)
               for sc in summ.schemas.values()}
        cid = {}
        for ch in summ.channels.values():
            s_id = ch.schema_id
            if schema_of and ch.topic in schema_of:
                s_id = by_name[schema_of[ch.topic]].id
            cid[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid[s_id],
                                            dict(ch.metadata))
        for _sc, ch, m in r.iter_messages(log_time_order=False):
            w.add_message(cid[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    return dst


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """Valid files: design, experiment HDF5, ROS 2 MCAP, JSON MCAP, FRF; and the objects."""
    d = tmp_path_factory.mktemp("hardening")
    design = design_multisine(fs=50, f_min=0.5, f_max=5, df=0.5, realizations=2, periods=4,
                              seed=1)
    write_design(d / "design.h5", design)
    other = design_multisine(fs=50, f_min=0.5, f_max=5, df=0.5, realizations=2, periods=4,
                             seed=2)
    write_design(d / "other-design.h5", other)
    res = simulate_edge(design, seed=3)
    write_experiment(d / "exp.h5", res.experiment)
    write_ros2_mcap(d / "log.mcap", res)
    json_log(d / "log.json.mcap", series(res.experiment))
    from cubli_sysid.workflows.estimate import estimate_logs

    estimate_logs([d / "exp.h5"], output=d / "frf.h5")
    return {"dir": d, "design": design, "sim": res, "exp": res.experiment}


@pytest.fixture
def cli():
    """The in-process command-line runner, each call under the hostile-case limits: an
    address-space limit 2 GiB above the test process's size and a timeout
    (:func:`hostile.limits_in_process`), so a bomb or a hang fails the test."""
    def limited(*args):
        with limits_in_process():
            return run_cli(*args)
    return limited


@pytest.fixture
def work(base, tmp_path):
    """A private copy of the valid files (so each test can check nothing changed)."""
    for name in ("design.h5", "other-design.h5", "exp.h5", "log.mcap", "log.json.mcap",
                 "frf.h5"):
        shutil.copy(base["dir"] / name, tmp_path / name)
    return tmp_path


def estimate(cli, work, *logs, extra=()):
    return cli("estimate", *[work / x for x in logs], "--design", work / "design.h5",
               "-o", work / "out.h5", *extra)


# --------------------------------------------------------------------------- files


def test_missing_file(cli, work):
    with untouched(work):
        refused(estimate(cli, work, "nothere.mcap"), "nothere.mcap", "not found")
        refused(cli("inspect", work / "nothere.mcap"), "nothere.mcap", "not found")
        refused(cli("fit", work / "nothere.h5", "-o", work / "fit.json"), "nothere.h5")
        refused(cli("simulate", work / "nothere.h5", "-o", work / "s.h5"), "nothere.h5")
        refused(cli("report", work / "nothere.h5", "-o", work / "r.html"), "nothere.h5")


def test_debug_shows_the_traceback(cli, work):
    res = cli("--debug", "estimate", work / "nothere.mcap", "--design", work / "design.h5",
              "-o", work / "out.h5")
    assert res.code == 2 and "Traceback" in res.stderr and "nothere.mcap" in res.stderr


def test_random_bytes(cli, work):
    (work / "noise.mcap").write_bytes(np.random.default_rng(0).bytes(4096))
    with untouched(work):
        refused(estimate(cli, work, "noise.mcap"), "noise.mcap", "neither MCAP nor HDF5")
        refused(cli("inspect", work / "noise.mcap"), "noise.mcap", "neither MCAP nor HDF5")
        refused(cli("fit", work / "noise.mcap", "-o", work / "fit.json"), "noise.mcap")
        refused(cli("report", work / "noise.mcap", "-o", work / "r.html"), "noise.mcap")
    # MCAP magic followed by garbage
    (work / "magic.mcap").write_bytes(b"\x89MCAP0\r\n" + np.random.default_rng(1).bytes(4096))
    with untouched(work):
        refused(estimate(cli, work, "magic.mcap"), "magic.mcap", "not a readable MCAP")
        refused(cli("inspect", work / "magic.mcap"), "magic.mcap", "not a readable MCAP")


def test_empty_file(cli, work):
    (work / "empty.mcap").write_bytes(b"")
    (work / "empty.h5").write_bytes(b"")
    with untouched(work):
        refused(estimate(cli, work, "empty.mcap"), "empty.mcap", "empty")
        refused(cli("inspect", work / "empty.mcap"), "empty.mcap")
        refused(cli("fit", work / "empty.h5", "-o", work / "fit.json"), "empty.h5", "empty")
        refused(cli("estimate", work / "exp.h5", "--design", work / "empty.h5",
                    "-o", work / "out.h5"), "empty.h5", "empty")


def test_truncated_mcap_refused_when_nothing_is_readable(cli, work):
    """The simulator's log is one zstd chunk: cut, nothing of it can be salvaged."""
    b = (work / "log.mcap").read_bytes()
    (work / "cut.mcap").write_bytes(b[: len(b) // 2])
    with untouched(work):
        refused(estimate(cli, work, "cut.mcap"), "cut.mcap", "not a readable MCAP",
                "no message could be read")
        refused(cli("inspect", work / "cut.mcap"), "cut.mcap", "not a readable MCAP")


def test_truncated_mcap_salvaged_with_a_warning(cli, work):
    """A log of many chunks, cut: what was read is used, the warning says how much."""
    rewrite_mcap(work / "log.mcap", work / "chunks.mcap", chunk_size=8192)
    b = (work / "chunks.mcap").read_bytes()
    cut = int(len(b) * 0.97)
    (work / "cut.mcap").write_bytes(b[:cut])
    with untouched(work):
        info = cli("inspect", work / "cut.mcap")
    assert info.code == 0, info.stderr
    w = warnings_of(info)
    assert len(w) == 1 and "cut.mcap" in w[0] and "truncated" in w[0], info.stderr
    assert f"of {cut}" in w[0] and "% read" in w[0] and "salvaged" in w[0]
    res = estimate(cli, work, "cut.mcap")
    assert res.code == 0, res.stderr
    w = [x for x in warnings_of(res) if "truncated" in x]
    assert len(w) == 1 and "cut.mcap" in w[0]
    q = read_frf(work / "out.h5").quality
    assert w[0] in q["warnings"]  # the warning is in the output's metadata
    # cut in the middle: the second realization is lost -> refused, saying so
    (work / "half.mcap").write_bytes(b[: len(b) // 2])
    with untouched(work):
        line = refused(estimate(cli, work, "half.mcap", extra=("--force",)), "realization 1")
    assert "too few periods" in line or "does not match" in line


def test_mcap_without_summary_or_index(cli, work, base):
    """No summary, no index, no chunks: read by scanning; same FRF as the original."""
    rewrite_mcap(work / "log.mcap", work / "plain.mcap", chunked=False, summary=False)
    from mcap.reader import make_reader

    with open(work / "plain.mcap", "rb") as fh:
        summ = make_reader(fh).get_summary()
    assert summ is None or not summ.chunk_indexes
    res = cli("estimate", work / "plain.mcap", "--design", work / "design.h5",
              "-o", work / "plain.h5")
    assert res.code == 0, res.stderr
    res = cli("estimate", work / "log.mcap", "--design", work / "design.h5",
              "-o", work / "orig.h5")
    assert res.code == 0, res.stderr
    a, b = read_frf(work / "plain.h5"), read_frf(work / "orig.h5")
    np.testing.assert_array_equal(a.G, b.G)
    np.testing.assert_array_equal(a.var_noise, b.var_noise)
    info = cli("inspect", work / "plain.mcap", "--json")
    assert info.code == 0 and not warnings_of(info)
    counts = {t["topic"]: t["count"] for t in json.loads(info.stdout)["topics"]}
    n = sum(len(x) for x in base["sim"].blocks[0].values()) // 5 * len(base["sim"].blocks)
    assert counts["/cubli/imu"] == n
    # unchunked and cut in the middle of a message record: salvaged message by message,
    # the half message is not decoded
    b = (work / "plain.mcap").read_bytes()
    msgs = [s for s in record_spans(b) if b[s[0]] == 0x05]
    a, e = msgs[-3]
    (work / "plaincut.mcap").write_bytes(b[: (a + e) // 2])
    res = cli("estimate", work / "plaincut.mcap", "--design", work / "design.h5",
              "-o", work / "plaincut.h5")
    assert res.code == 0, res.stderr
    assert any("plaincut.mcap" in w and "salvaged" in w for w in warnings_of(res))


# --------------------------------------------------------------------------- channels


def channel_map(work: Path, **over) -> Path:
    text = '[time]\nstamp = "header.stamp"\n'
    for s, (topic, fld) in LAYOUT.items():
        topic, fld = over.get(s, (topic, fld))
        text += f'[signals.{s}]\ntopic = "{topic}"\nfield = "{fld}"\n'
    p = work / "map.toml"
    p.write_text(text)
    return p


def test_topic_missing(cli, work):
    cm = channel_map(work, omega_h=("/imu", "angular_velocity.x"))
    with untouched(work):
        refused(estimate(cli, work, "log.mcap", extra=("--channels", cm)),
                "topic /imu", "signal omega_h", "none of the logs")


def test_field_path_wrong(cli, work):
    cm = channel_map(work, omega_h=("/cubli/imu", "angular_velocity.q"))
    with untouched(work):
        refused(estimate(cli, work, "log.mcap", extra=("--channels", cm)),
                "log.mcap", "topic /cubli/imu", "'angular_velocity.q'", "signal omega_h",
                "not found")
    cm = channel_map(work, u=("/cubli/wheel", "effort[3]"))
    with untouched(work):
        refused(estimate(cli, work, "log.mcap", extra=("--channels", cm)),
                "topic /cubli/wheel", "'effort[3]'", "signal u")
    cm = channel_map(work, u=("/cubli/wheel", "name[0]"))  # a string, not a number
    with untouched(work):
        refused(estimate(cli, work, "log.mcap", extra=("--channels", cm)),
                "topic /cubli/wheel", "'name[0]'", "not a number")


def test_wrong_message_type(cli, work):
    # the channel map expects a Vector3Stamped on a topic that carries an Imu
    cm = channel_map(work, theta_h=("/cubli/imu", "vector.x"))
    with untouched(work):
        refused(estimate(cli, work, "log.mcap", extra=("--channels", cm)),
                "topic /cubli/imu", "sensor_msgs/msg/Imu", "'vector.x'", "signal theta_h")
    # the file labels /cubli/tilt as Imu while its bytes are a Vector3Stamped
    rewrite_mcap(work / "log.mcap", work / "mislabelled.mcap",
                 schema_of={"/cubli/tilt": "sensor_msgs/msg/Imu"})
    with untouched(work):
        refused(estimate(cli, work, "mislabelled.mcap"), "mislabelled.mcap",
                "topic /cubli/tilt", "does not decode as sensor_msgs/msg/Imu")


# --------------------------------------------------------------------------- samples


def test_nan_or_inf_samples(cli, work, base):
    sig = series(base["exp"])
    sig["omega_h"][123] = np.nan
    json_log(work / "nan.mcap", sig)
    sig = series(base["exp"])
    sig["u"][77] = np.inf
    json_log(work / "inf.mcap", sig)
    with h5py.File(work / "exp.h5", "r") as fh:
        x = fh["realizations/1/theta_h"][()]
    shutil.copy(work / "exp.h5", work / "exp-nan.h5")
    with h5py.File(work / "exp-nan.h5", "r+") as fh:
        x[10] = np.nan
        fh["realizations/1/theta_h"][...] = x
    with untouched(work):
        refused(estimate(cli, work, "nan.mcap"), "signal omega_h", "/cubli/imu", "NaN/inf")
        refused(estimate(cli, work, "inf.mcap"), "signal u", "/cubli/wheel", "NaN/inf")
        refused(cli("estimate", work / "exp-nan.h5", "-o", work / "out.h5"),
                "exp-nan.h5", "/realizations/1/theta_h", "non-finite")


def test_non_monotonic_and_duplicated_timestamps(cli, work, base):
    sig = series(base["exp"])
    n = len(sig["r"])
    t = T0_NS + np.arange(n, dtype=np.int64) * T_NS
    # messages out of order (sample 300 logged before sample 299): harmless, same FRF
    o = np.arange(n)
    o[[299, 300]] = o[[300, 299]]
    json_log(work / "swapped.mcap", {s: v[o] for s, v in sig.items()}, t[o])
    # an exact duplicate message: harmless
    k = 400
    json_log(work / "dup.mcap", {s: np.insert(v, k, v[k]) for s, v in sig.items()},
             np.insert(t, k, t[k]))
    res = cli("estimate", work / "log.json.mcap", "--design", work / "design.h5",
              "-o", work / "ref.h5")
    assert res.code == 0, res.stderr
    ref = read_frf(work / "ref.h5").G
    for name in ("swapped.mcap", "dup.mcap"):
        res = cli("estimate", work / name, "--design", work / "design.h5",
                  "-o", work / f"{name}.h5")
        assert res.code == 0, res.stderr
        np.testing.assert_array_equal(read_frf(work / f"{name}.h5").G, ref)
    # the clock jumps back by 10 samples: 10 stamps carry two different samples
    tb = t.copy()
    tb[600:] -= 10 * T_NS
    json_log(work / "jump.mcap", sig, tb)
    # a duplicated stamp with a different value
    json_log(work / "conflict.mcap", {s: np.insert(v, k, v[k] + 0.1) for s, v in sig.items()},
             np.insert(t, k, t[k]))
    with untouched(work):
        refused(estimate(cli, work, "jump.mcap"), "jump.mcap", "signal ",
                "10 conflicting duplicate", "--max-dropped")
        refused(estimate(cli, work, "conflict.mcap"), "conflict.mcap",
                "1 conflicting duplicate", "--max-dropped")


def test_dropped_samples_beyond_tolerance(cli, work, base):
    sig = series(base["exp"])
    n = len(sig["r"])
    t = T0_NS + np.arange(n, dtype=np.int64) * T_NS
    keep = np.ones(n, bool)
    keep[[250, 251, 700]] = False
    json_log(work / "drops.mcap", {s: v[keep] for s, v in sig.items()}, t[keep])
    with untouched(work):
        refused(estimate(cli, work, "drops.mcap"), "drops.mcap", "signal r",
                "3 dropped", "tolerance is 0", "--max-dropped")
        refused(estimate(cli, work, "drops.mcap", extra=("--max-dropped", "2")),
                "3 dropped", "tolerance is 2")
    res = estimate(cli, work, "drops.mcap", extra=("--max-dropped", "3"))
    assert res.code == 0, res.stderr
    w = [x for x in warnings_of(res) if "dropped" in x]
    assert w and all("interpolated" in x for x in w)
    q = read_frf(work / "out.h5").quality
    assert q["dropped"]["omega_h"]["count"] == 3
    assert set(w) <= set(q["warnings"])


def test_sample_rate_unlike_the_design(cli, work, base):
    sig = series(base["exp"])
    n = len(sig["r"])
    for fs in (40.0, 100.0):
        t = T0_NS + np.round(np.arange(n) * 1e9 / fs).astype(np.int64)
        json_log(work / f"rate{fs:g}.mcap", sig, t)
        with untouched(work):
            refused(estimate(cli, work, f"rate{fs:g}.mcap"), f"rate{fs:g}.mcap", "signal ",
                    f"({fs:.4g} Hz)", "design's fs is 50 Hz")


def test_fewer_periods_than_designed(cli, work, base):
    N = base["design"].samples_per_period
    json_log(work / "short.mcap", series(base["exp"], cut={0: 4 * N, 1: 4 * N}))
    with untouched(work):
        refused(estimate(cli, work, "short.mcap"), "signal r", "design realization 0",
                "400 of its 500 samples", "too few periods")


def test_a_realization_shorter_than_designed(cli, work, base):
    N = base["design"].samples_per_period
    json_log(work / "cut1.mcap", series(base["exp"], cut={1: int(3.5 * N)}))
    with untouched(work):
        refused(estimate(cli, work, "cut1.mcap"), "signal r", "design realization 1",
                "cut1.mcap", "350 of its 500", "too few periods")
    # the same with an experiment file whose second realization is short
    with h5py.File(work / "exp.h5", "r") as src, h5py.File(work / "exp-short.h5", "w") as dst:
        for k, v in src.attrs.items():
            dst.attrs[k] = v
        src.copy("design", dst)
        for i in ("0", "1"):
            g = dst.create_group(f"realizations/{i}")
            for s in SIGNALS:
                x = src[f"realizations/{i}/{s}"][()]
                g.create_dataset(s, data=x if i == "0" else x[: 3 * N])
    with untouched(work):
        refused(cli("estimate", work / "exp-short.h5", "-o", work / "out.h5"),
                "design realization 1", "exp-short.h5", "too few periods")


def test_reference_not_matching_the_design(cli, work):
    with untouched(work):
        refused(cli("estimate", work / "log.mcap", "--design", work / "other-design.h5",
                    "-o", work / "out.h5"),
                "signal r", "does not match design realization 0", "wrong design file")
        refused(cli("estimate", work / "exp.h5", "--design", work / "other-design.h5",
                    "-o", work / "out.h5"), "exp.h5", "differs from the design given")


def test_a_line_with_no_excitation(cli, work, base):
    # a design file with a line of zero amplitude
    shutil.copy(work / "design.h5", work / "zero-line.h5")
    with h5py.File(work / "zero-line.h5", "r+") as fh:
        a = fh["design/amplitudes"][()]
        a[3] = 0.0
        fh["design/amplitudes"][...] = a
        del fh["design/r"]
    # a log whose input carries no excitation at all (the current command stuck at 0)
    sig = series(base["exp"])
    sig["u"][:] = 0.0
    json_log(work / "dead-u.mcap", sig)
    with untouched(work):
        refused(cli("simulate", work / "zero-line.h5", "-o", work / "sim.h5"),
                "zero-line.h5", "/design", "amplitudes")
        refused(cli("estimate", work / "log.mcap", "--design", work / "zero-line.h5",
                    "-o", work / "out.h5"), "zero-line.h5", "amplitudes")
        refused(estimate(cli, work, "dead-u.mcap"), "input 'u'", "no power at an excited line")


# --------------------------------------------------------------------------- HDF5 content


def test_hdf5_dataset_of_wrong_shape_or_dtype(cli, work):
    shutil.copy(work / "exp.h5", work / "exp-2d.h5")
    with h5py.File(work / "exp-2d.h5", "r+") as fh:
        x = fh["realizations/0/u"][()]
        del fh["realizations/0/u"]
        fh["realizations/0/u"] = np.stack([x, x])
    shutil.copy(work / "exp.h5", work / "exp-str.h5")
    with h5py.File(work / "exp-str.h5", "r+") as fh:
        n = fh["realizations/0/omega_w"].shape[0]
        del fh["realizations/0/omega_w"]
        fh["realizations/0/omega_w"] = np.array([b"x"] * n)
    shutil.copy(work / "frf.h5", work / "frf-shape.h5")
    with h5py.File(work / "frf-shape.h5", "r+") as fh:
        G = fh["frf/G"][()]
        del fh["frf/G"]
        fh["frf/G"] = G[:, :-1]
    shutil.copy(work / "design.h5", work / "design-dtype.h5")
    with h5py.File(work / "design-dtype.h5", "r+") as fh:
        del fh["design/lines"]
        fh["design/lines"] = np.linspace(1, 10, 10)  # float bins
    with untouched(work):
        refused(cli("estimate", work / "exp-2d.h5", "-o", work / "out.h5"),
                "exp-2d.h5:/realizations/0/u", "expected 1-D")
        refused(cli("estimate", work / "exp-str.h5", "-o", work / "out.h5"),
                "exp-str.h5:/realizations/0/omega_w", "dtype")
        refused(cli("fit", work / "frf-shape.h5", "-o", work / "fit.json"),
                "frf-shape.h5:/frf/G", "expected shape")
        refused(cli("report", work / "frf-shape.h5", "-o", work / "r.html"),
                "frf-shape.h5:/frf/G", "expected shape")
        refused(cli("simulate", work / "design-dtype.h5", "-o", work / "sim.h5"),
                "design-dtype.h5:/design/lines", "dtype")


def test_foreign_hdf5_refuses_links_through_the_channel_map(cli, work, base):
    sig = series(base["exp"])
    with h5py.File(work / "elsewhere.h5", "w") as fh:
        fh["u"] = sig["u"]
    with h5py.File(work / "foreign.h5", "w") as fh:
        for s in SIGNALS:
            if s != "u":
                fh[f"log/{s}"] = sig[s]
        fh["log/u"] = h5py.ExternalLink("elsewhere.h5", "/u")
        fh["alias"] = h5py.SoftLink("/log")
    text = "".join(f'[signals.{s}]\ntopic = "/log/{s}"\n' for s in SIGNALS)
    (work / "foreign.toml").write_text(text)
    (work / "alias.toml").write_text(text.replace('"/log/r"', '"/alias/r"'))
    with untouched(work):
        refused(estimate(cli, work, "foreign.h5", extra=("--channels", work / "foreign.toml")),
                "foreign.h5", "/log/u", "links are not accepted")
        refused(estimate(cli, work, "foreign.h5", extra=("--channels", work / "alias.toml")),
                "foreign.h5", "/alias", "signal r")


def test_hdf5_dataset_too_large_to_read(cli, work):
    """A compressed dataset of 2**27 + 1 fill values is a few kB on disk: refused by size."""
    with h5py.File(work / "huge.h5", "w") as fh:
        for s in SIGNALS:
            fh.create_dataset(f"log/{s}", shape=(2**27 + 1,), dtype="f8", chunks=(2**20,),
                              compression="gzip", fillvalue=0.0)
    assert (work / "huge.h5").stat().st_size < 1e6
    text = "".join(f'[signals.{s}]\ntopic = "/log/{s}"\n' for s in SIGNALS)
    (work / "huge.toml").write_text(text)
    with untouched(work):
        refused(estimate(cli, work, "huge.h5", extra=("--channels", work / "huge.toml")),
                "huge.h5:/log/r", "134217729 elements", "more than this tool reads")


def test_fit_on_an_frf_with_nan(cli, work):
    for name in ("G", "var_noise"):
        shutil.copy(work / "frf.h5", work / f"frf-{name}.h5")
        with h5py.File(work / f"frf-{name}.h5", "r+") as fh:
            x = fh[f"frf/{name}"][()]
            x[1, 0, 4] = np.nan
            fh[f"frf/{name}"][...] = x
    with untouched(work):
        refused(cli("fit", work / "frf-G.h5", "-o", work / "fit.json"),
                "frf-G.h5:/frf/G", "non-finite", "line 4")
        refused(cli("fit", work / "frf-var_noise.h5", "-o", work / "fit.json"),
                "frf-var_noise.h5:/frf/var_noise", "non-finite")
        refused(cli("report", work / "frf-G.h5", "-o", work / "r.html"),
                "frf-G.h5:/frf/G", "non-finite")


def test_unknown_parameter_in_fix_or_free(cli, work):
    with untouched(work):
        refused(cli("fit", work / "frf.h5", "-o", work / "fit.json", "--free", "C_w,K_x"),
                "--free", "K_x")
        refused(cli("fit", work / "frf.h5", "-o", work / "fit.json", "--fix", "Zeta=1"),
                "--fix", "Zeta")
        refused(cli("fit", work / "frf.h5", "-o", work / "fit.json", "--fix", "K_m=abc"),
                "--fix", "K_m", "not a number")


# --------------------------------------------------------------------------- outputs


def test_output_exists(cli, work):
    (work / "out.h5").write_bytes(b"precious")
    (work / "fit.json").write_bytes(b"precious")
    (work / "r.html").write_bytes(b"precious")
    with untouched(work):
        refused(estimate(cli, work, "log.mcap"), "output exists", "out.h5", "--force")
        refused(cli("simulate", work / "design.h5", "-o", work / "out.h5"),
                "output exists", "--force")
        refused(cli("design", "-o", work / "out.h5"), "output exists", "--force")
        refused(cli("fit", work / "frf.h5", "-o", work / "fit.json"), "output exists")
        refused(cli("report", work / "frf.h5", "-o", work / "r.html"), "output exists")
        # an input is never an output, even with --force
        refused(cli("estimate", work / "exp.h5", "-o", work / "exp.h5", "--force"),
                "also an input")
    res = estimate(cli, work, "log.mcap", extra=("--force",))
    assert res.code == 0 and read_frf(work / "out.h5").G.shape[0] == 3


def test_output_directory_not_writable(cli, work, monkeypatch):
    with untouched(work):
        refused(estimate(cli, work, "log.mcap", extra=("-o", work / "no" / "dir.h5")),
                "output directory does not exist", "no")
        refused(cli("fit", work / "frf.h5", "-o", work / "design.h5" / "fit.json"),
                "design.h5", "not a directory")
    # tests run as root, for whom os.access always says yes: make creating a file fail
    import tempfile

    def deny(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", deny)
    with untouched(work):
        refused(estimate(cli, work, "log.mcap"), "output directory is not writable",
                "Permission denied")
        refused(cli("design", "-o", work / "d.h5"), "not writable")


def test_interrupted_commands_leave_no_partial_file(cli, work, monkeypatch):
    import cubli_sysid.io.frf_file as frf_file
    import cubli_sysid.io.hdf5 as hdf5

    real = hdf5.write_design_group

    def interrupted(*a, **k):
        real(*a, **k)  # part of the file is written, then Ctrl-C
        raise KeyboardInterrupt

    monkeypatch.setattr(frf_file, "write_design_group", interrupted)  # estimate's FRF file
    monkeypatch.setattr(hdf5, "write_design_group", interrupted)  # simulate's experiment
    with untouched(work):
        res = estimate(cli, work, "log.mcap")
        assert res.code == 130 and "interrupted" in res.stderr and "Traceback" not in res.stderr
        res = cli("simulate", work / "design.h5", "-o", work / "sim.h5")
        assert res.code == 130
    monkeypatch.undo()
    import mcap_ros2.writer

    def broken_finish(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(mcap_ros2.writer.Writer, "finish", broken_finish)
    with untouched(work):
        res = cli("simulate", work / "design.h5", "-o", work / "sim.mcap")
        assert res.code == 130, res.stderr
    monkeypatch.undo()
    # an error midway (not a KeyboardInterrupt) cleans up too

    def failing(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_text", failing)
    with untouched(work):
        refused(cli("fit", work / "frf.h5", "-o", work / "fit.json", "--starts", "1"),
                "cannot write output", "fit.json", "No space left on device")


# --------------------------------------------------------------------------- warnings


def test_fit_warnings_are_in_its_json(cli, work):
    res = cli("fit", work / "frf.h5", "-o", work / "fit.json", "--outputs", "theta_h",
              "--starts", "1")
    assert res.code == 0, res.stderr
    w = warnings_of(res)
    assert w
    doc = json.loads((work / "fit.json").read_text())
    recorded = list(doc.get("warnings", [])) + [doc.get("weight_note") or ""]
    for text in w:
        assert any(text in r for r in recorded), (text, recorded)


def test_design_warning_is_in_the_design_file(cli, work):
    res = cli("design", "-o", work / "sch.h5", "--phases", "schroeder", "--realizations", "2",
              "--periods", "2")
    assert res.code == 0, res.stderr
    w = warnings_of(res)
    assert len(w) == 1 and "schroeder" in w[0]
    with h5py.File(work / "sch.h5", "r") as fh:
        assert json.loads(fh["design"].attrs["warnings"]) == w


def test_bad_signal_arguments(cli, work):
    with untouched(work):
        refused(cli("estimate", work / "exp.h5", "-o", work / "out.h5", "--input", "theta_h"),
                "--input 'theta_h'", "--outputs")
        refused(cli("estimate", work / "exp.h5", "-o", work / "out.h5", "--outputs", "u"),
                "--input 'u'")
        refused(cli("estimate", work / "exp.h5", "-o", work / "out.h5", "--outputs", "foo"),
                "exp.h5", "foo")


def test_interrupted_report_leaves_no_partial_file(cli, work, monkeypatch):
    import cubli_sysid.workflows.report as report

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "collect_report", lambda *a, **k: None)  # skip the plots
    monkeypatch.setattr(report, "render_html", interrupted)
    with untouched(work):
        res = cli("report", work / "frf.h5", "-o", work / "r.html")
    assert res.code == 130 and "interrupted" in res.stderr
