"""Damaged MCAP logs: never a wrong value (issue 14 items 1, 3, 4; issue 15 items 1, 2).

A CRC-protected chunk or data section that fails its CRC gives no value: the file is refused
with the chunk's offset and topics, or with ``salvage`` the chunk is dropped and reported.
Random single-byte flips anywhere in a CRC-protected file either leave the values exactly
as they were (bytes no value depends on) or are refused. Large chunks are decompressed in
pieces; a zip bomb and a hostile sequence length cost bounded memory and time (run under
the limits of ``tests/hostile.py``).
"""

from __future__ import annotations

import struct
import warnings

import numpy as np
import pytest
from hostile import run_batch
from mcap_make import MAP, official, same_as_official, write_variant

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.io import mcap_records, mcap_scan
from cubli_sysid.io.mcap_signals import read_mcap_signals


def chunk_offsets(data: bytes) -> list[int]:
    from test_fuzz_mcap import record_spans

    return [s for s, _e in record_spans(data) if data[s] == 0x06]


def chunk_data_range(data: bytes, off: int) -> tuple[int, int]:
    """Byte range of a chunk record's (compressed) records."""
    clen = struct.unpack_from("<I", data, off + 9 + 28)[0]
    at = off + 9 + 32 + clen
    (dlen,) = struct.unpack_from("<Q", data, at)
    return at + 8, at + 8 + dlen


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_flipped_bytes_never_give_wrong_values(tmp_path, compression):
    from mcap_make import COMPRESSION

    p = write_variant(tmp_path / "v.mcap", n=80, chunk_size=2048,
                      compression=COMPRESSION[compression])
    data = p.read_bytes()
    ref = official(p)
    rng = np.random.default_rng(1 if compression == "none" else 2)
    bad = tmp_path / "bad.mcap"
    outcome = {"same": 0, "refused": 0}
    spans = [chunk_data_range(data, o) for o in chunk_offsets(data)]
    for k in range(60):
        a, b = spans[k % len(spans)]
        at = int(rng.integers(a, b))  # inside the CRC-protected bytes of a chunk
        d = bytearray(data)
        d[at] ^= int(rng.integers(1, 256))
        bad.write_bytes(bytes(d))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", CubliWarning)
                got = read_mcap_signals([bad], MAP)
        except CubliError as exc:
            assert "chunk at byte" in str(exc) and "--salvage" in str(exc), str(exc)
            outcome["refused"] += 1
            continue
        same_as_official(got.signals, ref)  # a flip no value depends on
        outcome["same"] += 1
    assert outcome["refused"] >= 55, outcome


def _flip_in_chunk(p, k: int):
    """A copy of the log ``p`` (next to it, ``bad.mcap``) with one bit flipped in the
    middle of chunk ``k``'s data; returns its path and the chunk's offset."""
    data = bytearray(p.read_bytes())
    off = chunk_offsets(bytes(data))[k]
    a, b = chunk_data_range(bytes(data), off)
    data[(a + b) // 2] ^= 0x10
    bad = p.parent / "bad.mcap"
    bad.write_bytes(bytes(data))
    return bad, off


def test_crc_mismatch_refused_with_offset_and_topic_or_salvaged(tmp_path):
    p = write_variant(tmp_path / "v.mcap", n=80, chunk_size=2048)
    bad, off = _flip_in_chunk(p, 1)
    with pytest.raises(CubliError) as info:
        read_mcap_signals([bad], MAP)
    msg = str(info.value)
    assert f"chunk at byte {off}" in msg and "/wheel" in msg and "CRC" in msg, msg
    with pytest.warns(CubliWarning, match=f"chunk at byte {off}.*dropped"):
        got = read_mcap_signals([bad], MAP, salvage=True)
    rep = got.reports[0].as_dict()
    assert [c["offset"] for c in rep["chunks_refused"]] == [off]
    assert rep["chunks_refused"][0]["messages"] > 0 and "CRC" in rep["chunks_refused"][0][
        "reason"]
    ref = official(p)
    for s, (t, v) in ref.items():  # what is left is a subset of the true values
        keep = np.isin(t, got.signals[s].t_ns)
        assert 0 < got.signals[s].values.size < v.size or s == "be"
        assert np.array_equal(got.signals[s].values, v[keep]), s


def test_salvage_keeps_the_summary_channels_when_their_chunk_is_dropped(tmp_path):
    """The first chunk holds the Channel records; dropped with ``salvage``, the messages
    of the later chunks are still read on the CRC-checked summary's channels (not skipped
    as messages on undefined channels), and the loss is the dropped chunk's."""
    p = write_variant(tmp_path / "v.mcap", n=40, chunk_size=256)
    bad, off = _flip_in_chunk(p, 0)
    with pytest.warns(CubliWarning, match=f"chunk at byte {off}.*dropped"):
        got = read_mcap_signals([bad], MAP, salvage=True)
    rep = got.reports[0]
    assert rep.orphans == 0
    assert [c["offset"] for c in rep.as_dict()["chunks_refused"]] == [off]
    ref = official(p)
    kept = 0
    for s, (t, v) in ref.items():
        keep = np.isin(t, got.signals[s].t_ns)
        assert np.array_equal(got.signals[s].values, v[keep]), s
        kept += int(keep.sum())
    total = sum(v.size for _t, v in ref.values())
    assert 0 < total - kept <= rep.as_dict()["chunks_refused"][0]["messages"] * 2


def test_data_section_crc_is_checked(tmp_path):
    p = write_variant(tmp_path / "v.mcap", n=40, use_chunking=False, enable_data_crcs=True)
    data = bytearray(p.read_bytes())
    data[len(data) // 3] ^= 0x01
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(CubliError, match="data-section CRC mismatch"):
        read_mcap_signals([bad], MAP)
    # salvage keeps only what a CRC of its own vouches for: nothing in an unchunked file
    with pytest.raises(CubliError), warnings.catch_warnings():
        warnings.simplefilter("ignore", CubliWarning)
        read_mcap_signals([bad], MAP, salvage=True)


def test_large_chunk_read_in_pieces(tmp_path, monkeypatch):
    """A chunk bigger than the piece size is decompressed piece by piece, records cut at
    piece ends carried over, unwanted big messages skipped: the same values."""
    from mcap.writer import Writer

    from cubli_sysid.io.channels import channel_map_from_mapping

    p = tmp_path / "one.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh, chunk_size=1 << 30)  # one chunk, as the Foxglove SDK's chunk_size=None
        w.start()
        sid = w.register_schema("X", "jsonschema", b"{}")
        big = w.register_channel("/image", "json", sid)
        val = w.register_channel("/value", "json", sid)
        for k in range(300):
            w.add_message(big, log_time=k, data=b'{"p":"' + b"z" * 5000 + b'"}',
                          publish_time=k)
            w.add_message(val, log_time=k, data=b'{"v":%d.5}' % k, publish_time=k)
        w.finish()
    cm = channel_map_from_mapping({"time": {"stamp": "log_time"},
                                   "signals": {"v": {"topic": "/value", "field": "v"}}})
    monkeypatch.setattr(mcap_records, "PIECE_BYTES", 4096)
    monkeypatch.setattr(mcap_scan, "PIECE_BYTES", 4096)
    got = read_mcap_signals([p], cm)
    assert got.signals["v"].values.tolist() == [k + 0.5 for k in range(300)]
    assert got.reports[0].chunks_read == 1
    # the CRC covers every piece: one flipped byte deep inside is still caught
    d = bytearray(p.read_bytes())
    a, b = chunk_data_range(bytes(d), chunk_offsets(bytes(d))[0])
    d[a + (b - a) * 3 // 4] ^= 0x04
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(d))
    with pytest.raises(CubliError, match="chunk at byte"):
        read_mcap_signals([bad], cm)


@pytest.mark.slow
def test_chunk_over_one_gib(tmp_path):
    """A valid chunk of more than 1 GiB uncompressed (one message of 1.1 GiB of zeros on
    another topic, 6000 samples of the signal): all 6000 samples."""
    import zlib

    import zstandard

    from cubli_sysid.io.channels import channel_map_from_mapping

    def rec(op: int, body: bytes) -> bytes:
        return struct.pack("<BQ", op, len(body)) + body

    def string(s: bytes) -> bytes:
        return struct.pack("<I", len(s)) + s

    schema = rec(3, struct.pack("<H", 1) + string(b"X") + string(b"jsonschema") + string(b"{}"))
    chans = [rec(4, struct.pack("<HH", c, 1) + string(t) + string(b"json") + struct.pack(
        "<I", 0)) for c, t in ((1, b"/image"), (2, b"/value"))]
    head = schema + b"".join(chans)
    recs = [rec(5, struct.pack("<HIQQ", 2, k, k, k) + b'{"v":%d}' % k) for k in range(6000)]
    first, second = b"".join(recs[:3000]), b"".join(recs[3000:])
    msgs = first + second
    big_len = (1 << 30) + (96 << 20)  # a whole number of 16 MiB pieces
    big_head = struct.pack("<BQ", 5, 22 + big_len) + struct.pack("<HIQQ", 1, 0, 0, 0)
    cobj = zstandard.ZstdCompressor(level=1).compressobj()
    crc, parts, zeros = 0, [], bytes(16 << 20)
    for piece in (head, first, big_head):
        crc = zlib.crc32(piece, crc)
        parts.append(cobj.compress(piece))
    for _ in range(big_len // len(zeros)):
        crc = zlib.crc32(zeros, crc)
        parts.append(cobj.compress(zeros))
    tail = second
    crc = zlib.crc32(tail, crc)
    parts += [cobj.compress(tail), cobj.flush()]
    comp = b"".join(parts)
    usize = len(head) + len(msgs) + len(big_head) + big_len
    chunk = rec(6, struct.pack("<QQQI", 0, 5999, usize, crc) + string(b"zstd")
                + struct.pack("<Q", len(comp)) + comp)
    p = tmp_path / "big.mcap"
    p.write_bytes(b"\x89MCAP0\r\n" + rec(1, string(b"") + string(b"t")) + chunk
                  + rec(15, struct.pack("<I", 0)) + rec(2, bytes(20)) + b"\x89MCAP0\r\n")
    cm = channel_map_from_mapping({"time": {"stamp": "log_time"},
                                   "signals": {"v": {"topic": "/value", "field": "v"}}})
    got = read_mcap_signals([p], cm)
    assert got.signals["v"].values.size == 6000
    assert got.signals["v"].values.tolist() == list(range(6000))


# --------------------------------------------------------------------------- hostile


def _bomb(path: str) -> None:
    """6 KB: 64 MiB of 31-byte message records (a defined, wanted channel, empty data) in
    one zstd chunk with a correct CRC."""
    import zlib

    import zstandard

    def rec(op: int, body: bytes) -> bytes:
        return struct.pack("<BQ", op, len(body)) + body

    def string(s: bytes) -> bytes:
        return struct.pack("<I", len(s)) + s

    from cubli_sysid.io.mcap_ros2 import MSGDEFS

    name = b"geometry_msgs/msg/Vector3Stamped"
    head = rec(3, struct.pack("<H", 1) + string(name) + string(b"ros2msg")
               + string(MSGDEFS[name.decode()].encode()))
    head += rec(4, struct.pack("<HH", 1, 1) + string(b"/cubli/tilt") + string(b"cdr")
                + struct.pack("<I", 0))
    one = rec(5, struct.pack("<HIQQ", 1, 0, 7, 7))
    body = head + one * ((64 << 20) // len(one))
    comp = zstandard.ZstdCompressor(level=3).compress(body)
    chunk = rec(6, struct.pack("<QQQI", 7, 7, len(body), zlib.crc32(body)) + string(b"zstd")
                + struct.pack("<Q", len(comp)) + comp)
    with open(path, "wb") as fh:
        fh.write(b"\x89MCAP0\r\n" + rec(1, string(b"") + string(b"t")) + chunk
                 + rec(15, struct.pack("<I", 0)) + rec(2, bytes(20)) + b"\x89MCAP0\r\n")


def _empty_array_hang(path: str, zero_size: bool) -> None:
    """A JointState whose schema adds ``std_msgs/Empty[] pad`` (or a sequence of elements
    of no bytes at all) and one message claiming 2^32 - 1 elements."""
    from mcap.writer import Writer

    from cubli_sysid.io.mcap_ros2 import MSGDEFS

    text = MSGDEFS["sensor_msgs/msg/JointState"]
    elem = ("MSG: std_msgs/Empty\nint32[0] nothing\n" if zero_size else "MSG: std_msgs/Empty\n")
    text = text.replace("float64[] effort\n", "float64[] effort\nstd_msgs/Empty[] pad\n", 1)
    text += "=" * 80 + "\n" + elem
    good = (b"\x00\x01\x00\x00" + struct.pack("<iI", 1, 0) + struct.pack("<I", 1) + b"\x00"
            + b"\x00" * 3 + struct.pack("<IIII", 0, 0, 0, 1) + struct.pack("<d", 0.5))
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("sensor_msgs/msg/JointState", "ros2msg", text.encode())
        cid = w.register_channel("/cubli/wheel", "cdr", sid)
        for k in range(5):
            n = 0xFFFFFFFF if k == 3 else 0
            w.add_message(cid, log_time=k, data=good + struct.pack("<I", n), publish_time=k)
        w.finish()


def read_case(path: str, topic: str, field: str, salvage: bool = False) -> None:
    """A hostile-case job: read one signal (raises CubliError or returns)."""
    from cubli_sysid.io.channels import channel_map_from_mapping
    from cubli_sysid.io.mcap_read import read_signals

    cm = channel_map_from_mapping({"time": {"stamp": "log_time"},
                                   "signals": {"x": {"topic": topic, "field": field}}})
    read_signals([path], cm, salvage=salvage)


def test_hostile_bomb_and_hangs_under_limits(tmp_path):
    """Under 1.5 GiB of address space and 30 s per case: the zip bomb and the hostile
    sequence lengths end in a clean refusal (CubliError), never a hang or a crash."""
    bomb, hang, zero = tmp_path / "bomb.mcap", tmp_path / "hang.mcap", tmp_path / "zero.mcap"
    _bomb(str(bomb))
    _empty_array_hang(str(hang), zero_size=False)
    _empty_array_hang(str(zero), zero_size=True)
    assert bomb.stat().st_size < 20_000
    jobs = [{"call": "test_ingest_damage:read_case", "args": a} for a in (
        [str(bomb), "/cubli/tilt", "vector.x"],
        [str(hang), "/cubli/wheel", "effort[0]"],
        [str(zero), "/cubli/wheel", "effort[0]"],
        [str(hang), "/cubli/wheel", "pad[0]"],
    )]
    res = run_batch(jobs, cwd=str(tmp_path.parent), job_timeout=30)
    for job, r in zip(jobs, res, strict=True):
        assert r["status"] == "refused", (job, r)
        assert r["seconds"] < 20, (job, r)
    assert "zip bomb" in res[0]["message"], res[0]
    assert "does not decode" in res[1]["message"], res[1]
    # elements of no bytes at all cannot be declared (the ROS 2 parser refuses int32[0])
    assert "cannot be parsed" in res[2]["message"], res[2]


def test_hostile_bomb_cli(tmp_path):
    from hostile import assert_refused, run_cli

    bomb = tmp_path / "bomb.mcap"
    _bomb(str(bomb))
    o = run_cli("inspect", bomb, cwd=tmp_path)
    assert not o.timed_out and o.code in (0, 2) and "Traceback" not in o.stderr, str(o)
    o = run_cli("estimate", bomb, "--design", "nothing.h5", "-o", tmp_path / "f.h5",
                cwd=tmp_path)
    assert_refused(o)
    assert not (tmp_path / "f.h5").exists()


def test_split_bag_with_a_bad_last_file(tmp_path):
    """A recorder killed while opening its next file: the good files are read, the empty
    or header-cut last one is skipped with a warning."""
    bag = tmp_path / "bag"
    bag.mkdir()
    a = write_variant(bag / "bag_0.mcap", n=40, seed=1)
    b = write_variant(bag / "bag_1.mcap", n=40, seed=2)
    ref = {s: np.concatenate([official(a)[s][1], official(b)[s][1]]) for s in MAP.signals}
    for tail in (b"", b"\x89MCAP0\r\n\x01\x30\x00\x00"):
        (bag / "bag_2.mcap").write_bytes(tail)
        with pytest.warns(CubliWarning, match="bag_2.mcap.*skipped"):
            got = read_mcap_signals([bag], MAP)
        for s, v in ref.items():
            assert np.array_equal(got.signals[s].values, v), s
        assert got.reports[-1].reader == "skipped"
    # a bad file that is not the last one is refused
    (bag / "bag_2.mcap").write_bytes(a.read_bytes())
    (bag / "bag_1.mcap").write_bytes(b"")
    with pytest.raises(CubliError, match="bag_1.mcap"):
        read_mcap_signals([bag], MAP)


def test_records_per_chunk_bounded(tmp_path, monkeypatch):
    from mcap_make import COMPRESSION

    monkeypatch.setattr(mcap_records, "MAX_CHUNK_RECORDS", 50)
    p = write_variant(tmp_path / "v.mcap", n=60, chunk_size=1 << 20,
                      compression=COMPRESSION["none"])
    with pytest.raises(CubliError, match="more than 50 records"):
        read_mcap_signals([p], MAP)


def test_zip_bomb_refused_early(tmp_path):
    """64 MiB of identical records in a 6 KB file: refused after about 10^5 records, in
    well under a second and without holding the chunk's records."""
    import time

    bomb = tmp_path / "bomb.mcap"
    _bomb(str(bomb))
    t = time.perf_counter()
    with pytest.raises(CubliError, match="zip bomb"):
        read_case(str(bomb), "/cubli/tilt", "vector.x")
    assert time.perf_counter() - t < 3.0
