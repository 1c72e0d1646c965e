"""The vectorised ROS 2 MCAP decoder gives the stock decoder's values bit for bit, or None."""

from __future__ import annotations

import numpy as np
import pytest

from cubli_sysid.errors import CubliError
from cubli_sysid.io import mcap_fast, mcap_read
from cubli_sysid.io.channels import channel_map_from_mapping, default_channel_map


def stock(paths, chmap, monkeypatch=None):
    """The stock (mcap_ros2) decoders alone."""
    from cubli_sysid.io.mcap_signals import read_mcap_signals

    return read_mcap_signals(paths, chmap, mode="stock").signals


def assert_same(a, b):
    assert set(a) == set(b)
    for s in b:
        x, y = a[s], b[s]
        assert x.values.dtype == y.values.dtype == np.float64
        assert np.array_equal(x.values.view(np.uint64), y.values.view(np.uint64)), s
        assert x.t_ns.dtype == y.t_ns.dtype and np.array_equal(x.t_ns, y.t_ns), s
        assert np.array_equal(x.file_index, y.file_index), s
        assert (x.files, x.headerless, x.topic, x.field) == (y.files, y.headerless, y.topic,
                                                            y.field)


@pytest.fixture(scope="module")
def sim_mcap(tmp_path_factory):
    from cubli_sysid.edge.simulation import simulate_edge
    from cubli_sysid.excitation.multisine import Design
    from cubli_sysid.workflows.simulate import write_sim_result

    lines = np.arange(1, 11)
    rng = np.random.default_rng(3)
    d = Design(fs=50.0, samples_per_period=100, periods=3, transient_periods=1, lines=lines,
               amplitudes=np.full(10, 0.1), phases=rng.uniform(0, 2 * np.pi, (2, 10)))
    p = tmp_path_factory.mktemp("fast") / "sim.mcap"
    write_sim_result(p, simulate_edge(d, seed=1), force=True)
    return p


def test_simulator_log_bit_identical(sim_mcap, monkeypatch):
    cm = default_channel_map()
    fast = mcap_fast.read_signals_fast([sim_mcap], cm)
    assert fast is not None
    assert fast["r"].values.size > 800
    assert_same(fast, stock([sim_mcap], cm, monkeypatch))
    # the hook: read_signals itself returns the fast result
    assert_same(mcap_read.read_signals([sim_mcap], cm), fast)


_ODD = (
    "std_msgs/Header header\n"
    "string[] labels\n"
    "uint8 flag\n"
    "float32 gain\n"
    "int16 small\n"
    "float64[] data\n"
    "pkg/Item[] items\n"
    "int32[3] fixed\n"
    "float64 t\n"
    "uint64 count\n"
    "string note\n"
    "float64 tail\n"
    "================================================================================\n"
    "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    "================================================================================\n"
    "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    "================================================================================\n"
    "MSG: pkg/Item\nstring key\nfloat32 v\nfloat64 w\n"
)


def write_odd(path, n, seed, compression=None, chunk_size=None):
    """Messages with varying strings/sequences/nested arrays, through mcap_ros2's Writer."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    rng = np.random.default_rng(seed)
    kw = {}
    if compression is not None:
        kw["compression"] = {"lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
            compression]
    if chunk_size is not None:
        kw["chunk_size"] = chunk_size
    with open(path, "wb") as fh:
        w = Writer(fh, **kw)
        sc = w.register_msgdef("pkg/Odd", _ODD)
        for k in range(n):
            t = 1_700_000_000 * 10**9 + k * 1_000_000 + int(rng.integers(0, 999))
            nl, nd, ni = (int(x) for x in rng.integers(0, 4, 3))
            msg = {
                "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9},
                           "frame_id": "f" * int(rng.integers(0, 9))},
                "labels": ["x" * int(rng.integers(0, 6)) for _ in range(nl)],
                "flag": int(rng.integers(0, 256)),
                "gain": float(np.float32(rng.normal())),
                "small": int(rng.integers(-30000, 30000)),
                "data": rng.normal(size=nd + 1).tolist(),
                "items": [{"key": "k" * int(rng.integers(0, 5)),
                           "v": float(np.float32(rng.normal())), "w": float(rng.normal())}
                          for _ in range(ni + 1)],
                "fixed": rng.integers(-1000, 1000, 3).tolist(),
                "t": k * 0.001 + 1e-7 * float(rng.random()),
                "count": int(rng.integers(0, 2**40)),
                "note": "n" * int(rng.integers(0, 7)),
                "tail": float(rng.normal()),
            }
            w.write_message("/odd", sc, msg, log_time=t + 17, publish_time=t + 17)
        w.finish()
    return path


ODD_MAP = {
    "time": {"stamp": "header.stamp"},
    "signals": {
        "a": {"topic": "/odd", "field": "tail"},
        "b": {"topic": "/odd", "field": "data[0]", "scale": 2.5},
        "c": {"topic": "/odd", "field": "items[0].w", "stamp": "log_time"},
        "d": {"topic": "/odd", "field": "gain", "stamp": "t"},
        "e": {"topic": "/odd", "field": "fixed[2]"},
        "f": {"topic": "/odd", "field": "small"},
        "g": {"topic": "/odd", "field": "count"},
        "h": {"topic": "/odd", "field": "items[0].v"},
        "i": {"topic": "/odd", "field": "flag"},
    },
}


@pytest.mark.parametrize("compression,chunk", [(None, None), ("lz4", 4096), ("none", 2048)])
def test_other_layouts_bit_identical(tmp_path, monkeypatch, compression, chunk):
    p1 = write_odd(tmp_path / "a.mcap", 300, 1, compression, chunk)
    p2 = write_odd(tmp_path / "b.mcap", 200, 2, compression, chunk)
    cm = channel_map_from_mapping(ODD_MAP)
    fast = mcap_fast.read_signals_fast([p1, p2], cm)
    assert fast is not None
    assert fast["a"].values.size == 500
    assert_same(fast, stock([p1, p2], cm, monkeypatch))


@pytest.mark.parametrize("field", ["data[1]", "items[1].w", "labels[0]", "note", "nope",
                                   "fixed[3]", "header.frame_id"])
def test_unhandled_fields_fall_back(tmp_path, field):
    """A field not present in every message, or not a number: None, and the stock path
    raises its one-line CubliError."""
    p = write_odd(tmp_path / "a.mcap", 50, 4)
    cm = channel_map_from_mapping({"signals": {"a": {"topic": "/odd", "field": field}}})
    assert mcap_fast.read_signals_fast([p], cm) is None
    with pytest.raises(CubliError):
        mcap_read.read_signals([p], cm)


def test_big_endian_read_fast_and_corrupt_chunk_refused(tmp_path, sim_mcap):
    from mcap.writer import Writer

    from cubli_sysid.io.mcap_ros2 import MSGDEFS

    # big-endian CDR (valid for the stock decoder): read by the vectorised decoder too
    p = tmp_path / "be.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("geometry_msgs/msg/Vector3Stamped", "ros2msg",
                                MSGDEFS["geometry_msgs/msg/Vector3Stamped"].encode())
        cid = w.register_channel("/cubli/tilt", "cdr", sid)
        for k in range(10):
            body = (b"\x00\x00\x00\x00" + (k).to_bytes(4, "big") + (0).to_bytes(4, "big")
                    + (1).to_bytes(4, "big") + b"\x00" + b"\x00" * 3
                    + np.array([0.5 * k, 0.0, 0.0], ">f8").tobytes())
            w.add_message(cid, log_time=k, data=body, publish_time=k)
        w.finish()
    cm = channel_map_from_mapping({"signals": {"theta_h": {"topic": "/cubli/tilt",
                                                           "field": "vector.x"}}})
    fast = mcap_fast.read_signals_fast([p], cm)
    assert fast is not None
    assert np.array_equal(fast["theta_h"].values, 0.5 * np.arange(10))
    assert fast["theta_h"].t_ns.tolist() == [k * 10**9 for k in range(10)]
    assert_same(fast, stock([p], cm))
    # a corrupt byte inside a compressed chunk: no value from it, the file is refused
    data = bytearray(sim_mcap.read_bytes())
    from mcap.reader import make_reader

    with open(sim_mcap, "rb") as fh:
        ci = make_reader(fh).get_summary().chunk_indexes[0]
    data[ci.chunk_start_offset + 200] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    assert mcap_fast.read_signals_fast([bad], default_channel_map()) is None
    with pytest.raises(CubliError, match=f"chunk at byte {ci.chunk_start_offset}"):
        mcap_read.read_signals([bad], default_channel_map())


def test_json_mcap_read_fast(tmp_path):
    import json

    from mcap.writer import Writer

    p = tmp_path / "j.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("X", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        for k in range(5):
            w.add_message(cid, log_time=k, data=json.dumps({"v": k}).encode(), publish_time=k)
        w.finish()
    cm = channel_map_from_mapping({"time": {"stamp": "log_time"},
                                   "signals": {"a": {"topic": "/x", "field": "v"}}})
    assert mcap_fast.read_signals_fast([p], cm)["a"].values.tolist() == [0, 1, 2, 3, 4]
    assert mcap_read.read_signals([p], cm)["a"].values.tolist() == [0, 1, 2, 3, 4]


def test_short_messages_fall_back_and_shared_topics_read_fast(tmp_path, monkeypatch):
    from mcap.writer import Writer
    from mcap_ros2._dynamic import serialize_dynamic

    from cubli_sysid.io.mcap_ros2 import MSGDEFS

    name = "geometry_msgs/msg/Vector3Stamped"
    enc = serialize_dynamic(name, MSGDEFS[name])[name]

    def body(k):
        return enc({"header": {"stamp": {"sec": 1, "nanosec": k}, "frame_id": "e"},
                    "vector": {"x": 0.25 * k, "y": 0.0, "z": 0.0}})

    cm = channel_map_from_mapping({"signals": {"theta_h": {"topic": "/cubli/tilt",
                                                           "field": "vector.x"}}})
    for case in ("short", "shared"):
        p = tmp_path / f"{case}.mcap"
        with open(p, "wb") as fh:
            w = Writer(fh)
            w.start()
            sid = w.register_schema(name, "ros2msg", MSGDEFS[name].encode())
            cids = [w.register_channel("/cubli/tilt", "cdr", sid)]
            if case == "shared":
                cids.append(w.register_channel("/cubli/tilt", "cdr", sid))
            for k in range(12):
                data = body(k)
                if case == "short" and k == 7:
                    data = data[:-8]  # vector.z missing
                w.add_message(cids[k % len(cids)], log_time=k, data=data, publish_time=k)
            w.finish()
        if case == "short":
            assert mcap_fast.read_signals_fast([p], cm) is None
            with pytest.raises(CubliError, match="does not decode"):
                mcap_read.read_signals([p], cm)
        else:  # two channels on one topic: read fast, in file order
            fast = mcap_fast.read_signals_fast([p], cm)
            assert fast is not None
            assert fast["theta_h"].values.tolist() == [0.25 * k for k in range(12)]
            assert_same(fast, stock([p], cm))


@pytest.mark.parametrize("compression", ["zstd", "none", "lz4"])
def test_small_chunks_batched_equal_official_and_damaged_one_refused(tmp_path, compression):
    """Many tiny chunks (their headers read at once, decompressed and CRC-checked one by
    one, walked as one block): the official decoder's values; one damaged chunk among
    them is refused by its offset, or dropped alone with --salvage."""
    from mcap.reader import make_reader
    from mcap_make import COMPRESSION, MAP, official, same_as_official, write_variant

    p = write_variant(tmp_path / "small.mcap", n=150, chunk_size=256,
                      compression=COMPRESSION[compression])
    reports = []
    got = mcap_read.read_signals([p], MAP, reports=reports)
    same_as_official(got, official(p))
    with open(p, "rb") as fh:
        cis = make_reader(fh).get_summary().chunk_indexes
    assert len(cis) > 100 and reports[0].chunks_read == len(cis)
    assert reports[0].crc_checked == len(cis) and reports[0].reader == "fast"
    ci = cis[len(cis) // 2]
    data = bytearray(p.read_bytes())
    data[ci.chunk_start_offset + ci.chunk_length * 2 // 3] ^= 0x55  # in its compressed data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(CubliError, match=f"chunk at byte {ci.chunk_start_offset} "):
        mcap_read.read_signals([bad], MAP)
    reports = []
    with pytest.warns(Warning, match="dropped"):
        kept = mcap_read.read_signals([bad], MAP, salvage=True, reports=reports)
    assert [c.offset for c in reports[0].refused] == [ci.chunk_start_offset]
    ref = official(p)
    n_lost = sum(ref[s][1].size - kept[s].values.size for s in ref)
    assert 0 < n_lost <= 8  # a 256-byte chunk holds a few messages


def test_one_topic_two_schemas_interleaved_read_fast_as_stock(tmp_path):
    """Two channels of one topic with different schemas (one with a header, one without:
    its stamps are the log times) interleaved in one chunk: each message read with its own
    schema's plan (kept per schema, not per topic), the stock decoders' values."""
    from mcap.writer import Writer
    from mcap_ros2._dynamic import serialize_dynamic

    from cubli_sysid.io.mcap_ros2 import MSGDEFS

    v3s = "geometry_msgs/msg/Vector3Stamped"
    bare, bare_def = "test_msgs/msg/BareVector", (
        "geometry_msgs/Vector3 vector\n" + "=" * 80 + "\nMSG: geometry_msgs/Vector3\n"
        "float64 x\nfloat64 y\nfloat64 z\n")
    enc = {v3s: serialize_dynamic(v3s, MSGDEFS[v3s])[v3s],
           bare: serialize_dynamic(bare, bare_def)[bare]}
    cm = channel_map_from_mapping({"signals": {"theta_h": {"topic": "/cubli/tilt",
                                                           "field": "vector.x"}}})
    p = tmp_path / "two_schemas.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start()
        cids = [w.register_channel("/cubli/tilt", "cdr",
                                   w.register_schema(n, "ros2msg", d.encode()))
                for n, d in ((v3s, MSGDEFS[v3s]), (bare, bare_def))]
        for k in range(40):  # the order of the channels changes along the file
            stamped = (k // 3 + k) % 2 == 0
            msg = {"vector": {"x": 0.5 * k + 0.125, "y": 0.0, "z": 0.0}}
            if stamped:
                msg["header"] = {"stamp": {"sec": 2, "nanosec": 1000 * k}, "frame_id": "e"}
            w.add_message(cids[0 if stamped else 1], log_time=10**9 + 7 * k,
                          data=enc[v3s if stamped else bare](msg), publish_time=k)
        w.finish()
    fast = mcap_fast.read_signals_fast([p], cm)
    assert fast is not None
    ref = stock([p], cm)
    assert_same(fast, ref)
    assert fast["theta_h"].values.tolist() == [0.5 * k + 0.125 for k in range(40)]
    # header stamps where there is a header, log times elsewhere (independent of both)
    want = [2 * 10**9 + 1000 * k if (k // 3 + k) % 2 == 0 else 10**9 + 7 * k
            for k in range(40)]
    assert sorted(fast["theta_h"].t_ns.tolist()) == sorted(want)
