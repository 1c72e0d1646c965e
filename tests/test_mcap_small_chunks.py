"""Small MCAP chunks read in batches (issue 14 items 5, 6): same values, every CRC enforced.

Runs of small chunks of one compression are decompressed and CRC-checked a batch at a
time (``mcap_records.decompress_batch``); these tests check that the batch path is the one
taken, that it gives the official decoder's values for zstd, lz4 and uncompressed chunks,
that a damaged small chunk of each compression is refused by its offset (or dropped and
reported with ``salvage``), and the batch and row-gather helpers against plain
per-item references.
"""

from __future__ import annotations

import zlib

import lz4.block
import lz4.frame
import numpy as np
import pytest
import zstandard
from mcap_make import COMPRESSION, MAP, official, same_as_official, write_variant
from test_ingest_damage import chunk_data_range, chunk_offsets

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.io import mcap_records, mcap_scan
from cubli_sysid.io.mcap_signals import read_mcap_signals


@pytest.fixture
def batches(monkeypatch):
    """Counts of the batches ``decompress_batch`` accepted and refused."""
    seen = {"ok": 0, "failed": 0}
    real = mcap_scan.decompress_batch

    def spy(*args):
        out = real(*args)
        seen["ok" if out is not None else "failed"] += 1
        return out

    monkeypatch.setattr(mcap_scan, "decompress_batch", spy)
    return seen


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_small_chunks_read_in_batches_equal_official(tmp_path, compression, batches):
    p = write_variant(tmp_path / "v.mcap", n=60, chunk_size=256,
                      compression=COMPRESSION[compression])
    nchunks = len(chunk_offsets(p.read_bytes()))
    assert nchunks > 50
    got = read_mcap_signals([p], MAP)
    same_as_official(got.signals, official(p))
    rep = got.reports[0]
    assert rep.reader == "fast" and rep.chunks_read == nchunks == rep.crc_checked
    assert batches["ok"] >= 1 and batches["failed"] == 0


def _flip_in_chunk(path, k: int, out):  # noqa: ANN001, ANN202
    """A copy of ``path`` with a bit flipped mid-way in the data of its chunk ``k``; returns
    the copy and the chunk's offset."""
    data = bytearray(path.read_bytes())
    off = chunk_offsets(bytes(data))[k]
    a, b = chunk_data_range(bytes(data), off)
    data[(a + b) // 2] ^= 0x10
    out.write_bytes(bytes(data))
    return out, off


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_damaged_small_chunk_refused_by_offset_or_dropped(tmp_path, compression, batches):
    p = write_variant(tmp_path / "v.mcap", n=60, chunk_size=256,
                      compression=COMPRESSION[compression])
    bad, off = _flip_in_chunk(p, 20, tmp_path / "bad.mcap")
    with pytest.raises(CubliError) as info:
        read_mcap_signals([bad], MAP)
    msg = str(info.value)
    assert f"chunk at byte {off} " in msg and "--salvage" in msg, msg
    assert batches["failed"] >= 1  # the batch holding it failed and went chunk by chunk
    with pytest.warns(CubliWarning, match=f"chunk at byte {off} .*dropped"):
        got = read_mcap_signals([bad], MAP, salvage=True)
    rep = got.reports[0].as_dict()
    assert [c["offset"] for c in rep["chunks_refused"]] == [off]
    refused = rep["chunks_refused"][0]
    assert refused["topics"] and all(t in msg for t in refused["topics"]), (refused, msg)
    if compression == "none":
        assert "CRC mismatch" in refused["reason"]
    ref = official(p)
    lost = 0
    for s, (t, v) in ref.items():  # every other chunk's values are all there, unchanged
        keep = np.isin(t, got.signals[s].t_ns)
        assert np.array_equal(got.signals[s].values, v[keep]), s
        lost += int(np.count_nonzero(~keep)) if s != "w" else 0  # (w: u's messages)
    assert 0 < lost <= refused["messages"]


def _chunks(rng, n: int) -> list[bytes]:
    """Chunk contents of 40 to 700 bytes that lz4 compresses (repeats of a short piece)."""
    out = []
    for _ in range(n):
        piece = rng.integers(0, 256, int(rng.integers(4, 12)), dtype=np.uint8).tobytes()
        out.append((piece * 100)[:int(rng.integers(40, 700))])
    return out


@pytest.mark.parametrize("comp", [0, 1, 2])
def test_decompress_batch_checks_every_size_and_crc(comp):
    rng = np.random.default_rng(comp)
    raw = _chunks(rng, 300)
    pack = {0: bytes, 1: zstandard.ZstdCompressor().compress, 2: lz4.frame.compress}[comp]
    frames = [pack(c) for c in raw]
    src = b"\x99" * 5 + b"".join(frames) + b"\x77" * 3
    length = np.array([len(f) for f in frames])
    start = 5 + np.concatenate([[0], np.cumsum(length)[:-1]])
    usize = np.array([len(c) for c in raw])
    crc = np.array([zlib.crc32(c) for c in raw])
    crc[::7] = 0  # chunks without a CRC of their own
    mv = memoryview(src)
    if comp == 2:  # the frames' single blocks
        ok, start, length = mcap_records.lz4_blocks(np.frombuffer(src, np.uint8), start,
                                                    length, usize)
        assert ok.all()
    assert mcap_records.decompress_batch(mv, comp, start, length, usize, crc) == b"".join(raw)
    bad_crc = crc.copy()
    bad_crc[100] = zlib.crc32(raw[100]) ^ 1
    assert mcap_records.decompress_batch(mv, comp, start, length, usize, bad_crc) is None
    for k in (0, 150, 299):  # a size one byte off either way
        for d in (-1, 1):
            us = usize.copy()
            us[k] += d
            assert mcap_records.decompress_batch(mv, comp, start, length, us, crc) is None
    if comp:
        broken = bytearray(src)
        broken[int(start[50]) + 1] ^= 0xFF  # early in the frame (zstd) or block (lz4)
        assert mcap_records.decompress_batch(memoryview(bytes(broken)), comp, start, length,
                                             usize, crc) is None


def test_lz4_frames_batched_only_as_the_frame_decoder_reads_them():
    rng = np.random.default_rng(3)
    raw = rng.integers(0, 4, 900, dtype=np.uint8).tobytes()

    def blocks(frame: bytes, size: int = len(raw)) -> bool:
        ok, a, n = mcap_records.lz4_blocks(np.frombuffer(frame, np.uint8), np.array([0]),
                                           np.array([len(frame)]), np.array([size]))
        if ok[0]:  # the block alone decompresses to the frame's content
            assert lz4.block.decompress(frame[a[0]:a[0] + n[0]], size) == raw
        return bool(ok[0])

    assert blocks(lz4.frame.compress(raw))
    assert blocks(lz4.frame.compress(raw, block_linked=False))
    assert not blocks(lz4.frame.compress(raw), len(raw) + 1)  # another size stated
    for opts in ({"store_size": False}, {"content_checksum": True}, {"block_checksum": True}):
        assert not blocks(lz4.frame.compress(raw, **opts)), opts  # the frame decoder's
    f = bytearray(lz4.frame.compress(raw))
    for at in (4, 5, 14, len(f) - 1):  # FLG, BD, header checksum, end mark
        g = bytearray(f)
        g[at] ^= 0x01
        assert not blocks(bytes(g)), at
    assert not blocks(bytes(f) + b"\0")  # data after the frame
    big = rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes()
    assert not mcap_records.lz4_blocks(np.frombuffer(lz4.frame.compress(big), np.uint8),
                                       np.array([0]), np.array([10**6]), np.array([200_000]))[
        0][0]  # several blocks


def test_byte_rows_and_gather_equal_per_item_reads():
    rng = np.random.default_rng(5)
    for _ in range(100):
        n = int(rng.integers(1, 200))
        buf = rng.integers(0, 256, n, dtype=np.uint8)
        width = int(rng.integers(1, 60))
        at = rng.integers(0, n + 5, int(rng.integers(0, 30)))
        rows = mcap_records.byte_rows(buf, at, width)
        for r, a in zip(rows, at.tolist(), strict=True):
            want = np.zeros(width, np.uint8)
            piece = buf[a:a + width]
            want[:piece.size] = piece
            assert np.array_equal(r, want)
        for dt in ("<u2", ">u4", "<u8", ">f8", "<i4"):
            size = np.dtype(dt).itemsize
            if n < size:
                continue
            at2 = rng.integers(0, n - size + 1, int(rng.integers(0, 30)))
            got = mcap_records.gather(buf, at2, dt)
            want = np.array([np.frombuffer(buf[a:a + size].tobytes(), dt)[0]
                             for a in at2.tolist()], dt)
            assert got.tobytes() == want.tobytes()


@pytest.mark.parametrize("compression", ["lz4", "zstd"])
def test_flips_in_small_chunks_never_give_wrong_values(tmp_path, compression):
    """Random byte flips anywhere in the data of small chunks (frame headers, block sizes,
    end marks included): the values stay exactly the official ones, or the file is
    refused by the chunk's offset."""
    import warnings

    p = write_variant(tmp_path / "v.mcap", n=40, chunk_size=256,
                      compression=COMPRESSION[compression])
    data = p.read_bytes()
    ref = official(p)
    spans = [chunk_data_range(data, o) for o in chunk_offsets(data)]
    rng = np.random.default_rng(11)
    bad = tmp_path / "bad.mcap"
    refused = 0
    for k in range(40):
        a, b = spans[int(rng.integers(0, len(spans)))]
        at = a + k % 6 if k % 2 else int(rng.integers(a, b))  # frame headers, or anywhere
        d = bytearray(data)
        d[at] ^= int(rng.integers(1, 256))
        bad.write_bytes(bytes(d))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CubliWarning)
            got = _read_or_refusal(bad)
        if isinstance(got, str):
            assert "chunk at byte" in got and "--salvage" in got, got
            refused += 1
        else:
            same_as_official(got, ref)
    assert refused >= 30


def _read_or_refusal(path):  # noqa: ANN001, ANN202
    """The signals read from ``path``, or the text of the CubliError refusing it."""
    try:
        return read_mcap_signals([path], MAP).signals
    except CubliError as exc:
        return str(exc)


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_small_chunks_of_unwanted_channels_skipped_by_the_summary(tmp_path, compression):
    """A map wanting some topics: the chunks the summary shows to hold none of them are not
    decompressed (found at once), the channels defined in them are still known, and the
    values are the official decoder's."""
    from cubli_sysid.io.channels import channel_map_from_mapping

    sub = channel_map_from_mapping({"time": {"stamp": "header.stamp"}, "signals": {
        "two": {"topic": "/two", "field": "vector.x"},
        "be": {"topic": "/be", "field": "vector.y"}}})
    p = write_variant(tmp_path / "v.mcap", n=60, chunk_size=256,
                      compression=COMPRESSION[compression])
    got = read_mcap_signals([p], sub)
    same_as_official(got.signals, official(p, sub))
    rep = got.reports[0]
    assert rep.chunks_skipped > 20 and rep.chunks_read + rep.chunks_skipped == len(
        chunk_offsets(p.read_bytes()))
    assert {"/wheel", "/imu", "/two", "/be"} <= set(rep.channels)


def test_walk_guided_by_any_subset_of_offsets_equals_the_walk(tmp_path):
    """``walk_indexed`` given some of the record offsets (the rest found in the stretches
    between them) returns exactly ``walk_records``'s walk, or None."""
    p = write_variant(tmp_path / "v.mcap", n=40, use_chunking=False)
    buf = np.frombuffer(p.read_bytes(), np.uint8)
    ref = mcap_records.walk_records(buf, 8, buf.size - 8)
    assert not ref.error
    rng = np.random.default_rng(4)
    for keep in (1.0, 0.999, 0.99, 0.9, 0.5):
        for _ in range(5):
            offs = ref.pos[rng.random(ref.pos.size) < keep]
            w = mcap_records.walk_indexed(buf, 8, buf.size - 8, rng.permutation(offs),
                                          1 << 30)
            if w is None:
                assert keep < 0.99  # only when too many stretches are missing
                continue
            assert np.array_equal(w.pos, ref.pos) and np.array_equal(w.op, ref.op)
            assert np.array_equal(w.length, ref.length)


@pytest.mark.parametrize("comp", ["zstd", "lz4", "none"])
def test_empty_last_chunk_is_valid(tmp_path, comp):
    """A chunk of no bytes (a writer that closes an empty chunk) holds nothing: the file
    reads as the official decoder reads it, also when that chunk is the last one."""
    from mcap.writer import CompressionType, Writer
    from mcap_make import IMU, JS, V3S, messages

    from cubli_sysid.io.mcap_ros2 import MSGDEFS

    path = tmp_path / "e.mcap"
    kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE}[comp]
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=256, compression=kind)
        w.start(profile="ros2", library="test")
        sid = {n: w.register_schema(n, "ros2msg", MSGDEFS[n].encode()) for n in (JS, IMU, V3S)}
        cids = [w.register_channel(t, "cdr", sid[s]) for t, s in
                [("/wheel", JS), ("/imu", IMU), ("/two", V3S), ("/two", V3S), ("/be", V3S)]]
        for seq, (_t, slot, t, data) in enumerate(messages(30)):
            w.add_message(cids[slot], log_time=t, data=data, publish_time=t, sequence=seq)
        w._Writer__finalize_chunk()
        w._Writer__chunk_builder.num_messages = 1  # the writer skips empty chunks: force one
        w._Writer__finalize_chunk()
        w.finish()
    got = read_mcap_signals([path], MAP)
    same_as_official(got.signals, official(path))
    assert not got.reports[0].refused


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, offset, length) of the top-level records, up to the data end."""
    import struct

    out, at = [], 8
    while at + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, at)
        out.append((op, at, ln))
        at += 9 + ln
        if op == 0x0F:  # data end
            break
    return out


@pytest.mark.parametrize("what", ["chunk opcode", "message index length"])
def test_records_lost_without_a_crc_failing_are_caught_by_the_statistics(tmp_path, what):
    """A changed chunk opcode (the chunk reads as an unknown record) or a message index
    length that ends the record walk early loses messages no CRC sees: the CRC-checked
    summary's statistics count them, so the file is refused, and --salvage reads the rest
    with the loss in the warning."""
    p = write_variant(tmp_path / "s.mcap", n=60, chunk_size=256,
                      compression=COMPRESSION["zstd"])
    data = bytearray(p.read_bytes())
    recs = _records(bytes(data))
    chunk = [r for r in recs if r[0] == 0x06][30]
    midx = [r for r in recs if r[0] == 0x07 and r[1] > chunk[1]][0]
    if what == "chunk opcode":
        data[chunk[1]] ^= 0xD9
    else:
        data[midx[1] + 1] ^= 0x54
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(CubliError, match="summary .CRC ok. lists [0-9]+ more message"):
        read_mcap_signals([bad], MAP)
    expect = "statistics list not found" if what == "chunk opcode" else "truncated or corrupt"
    with pytest.warns(CubliWarning, match=expect):
        got = read_mcap_signals([bad], MAP, salvage=True)
    truth = official(p)
    assert sum(v.values.size for v in got.signals.values()) < sum(
        t.size for t, _v in truth.values())


def _chunk_record(name: bytes, data: bytes, usize: int, crc: int = 7) -> bytes:
    """A Chunk record (times 0) with compression ``name`` and compressed bytes ``data``."""
    import struct

    body = struct.pack("<QQQII", 0, 0, usize, crc, len(name)) + name \
        + struct.pack("<Q", len(data)) + data
    return struct.pack("<BQ", 0x06, len(body)) + body


@pytest.mark.parametrize("mixed", [False, True])
def test_chunk_headers_equal_per_record_parse(mixed):
    """``chunk_headers`` (all records at once) reads what ``parse_chunk`` and
    ``check_plausible`` read record by record, and marks irregular exactly those they
    refuse: names of every length (one name throughout, or mixed), cut records, sizes no
    compressor gives, an uncompressed chunk whose sizes differ."""
    rng = np.random.default_rng(8)
    names = [b"zstd", b"lz4", b"", b"gzip", b"zst", b"x"] if mixed else [b"lz4"]
    recs = []
    for k in range(400):
        name = names[k % len(names)]
        data = rng.integers(0, 256, int(rng.integers(0, 40)), dtype=np.uint8).tobytes()
        usize = [len(data), len(data) + 5, 10**12, 3 * len(data)][int(rng.integers(0, 4))]
        rec = _chunk_record(name, data, usize)
        if k % 37 == 5:  # a record too short for its data length
            rec = rec[:1] + (len(rec) - 9 - 3).to_bytes(8, "little") + rec[9:-3]
        recs.append(rec)
    src = b"\x00" * 3 + b"".join(recs)
    buf = np.frombuffer(src, np.uint8)
    pos = 3 + np.concatenate([[0], np.cumsum([len(r) for r in recs])[:-1]])
    length = np.array([int.from_bytes(r[1:9], "little") for r in recs])
    h = mcap_records.chunk_headers(buf, pos, length)
    mv = memoryview(src)
    for i, (p, n) in enumerate(zip(pos.tolist(), length.tolist(), strict=True)):
        try:
            head = mcap_records.parse_chunk(mv, p, n)
            mcap_records.check_plausible(head)
        except mcap_records.RecordError:
            assert not h["regular"][i], i
            continue
        assert h["regular"][i], i
        assert mcap_records.CHUNK_COMPRESSIONS[h["comp"][i]] == head.compression
        assert (h["usize"][i], h["crc"][i], h["data_start"][i], h["data_length"][i],
                h["limit"][i]) == (head.uncompressed_size, head.crc, head.data_start,
                                   head.data_length, mcap_records.record_limit(head))
    assert h["regular"].sum() > 60


def test_lz4_batch_in_pieces_checks_every_size_and_crc(monkeypatch):
    """lz4 blocks decompressed a few at a time (``LZ4_PIECES``): joined in order, and a
    size one byte short or a CRC off in any piece (first, last, across a boundary) fails the
    batch."""
    monkeypatch.setattr(mcap_records, "LZ4_PIECES", 7)
    rng = np.random.default_rng(9)
    raw = _chunks(rng, 50)
    frames = [lz4.frame.compress(c) for c in raw]
    src = b"".join(frames)
    length = np.array([len(f) for f in frames])
    start = np.concatenate([[0], np.cumsum(length)[:-1]])
    usize = np.array([len(c) for c in raw])
    crc = np.array([zlib.crc32(c) for c in raw])
    ok, start, length = mcap_records.lz4_blocks(np.frombuffer(src, np.uint8), start, length,
                                                usize)
    assert ok.all()
    mv = memoryview(src)
    assert mcap_records.decompress_batch(mv, 2, start, length, usize, crc) == b"".join(raw)
    for k in (0, 6, 7, 49):
        us, bad = usize.copy(), crc.copy()
        us[k] += 1
        bad[k] ^= 1 << 31
        assert mcap_records.decompress_batch(mv, 2, start, length, us, crc) is None
        assert mcap_records.decompress_batch(mv, 2, start, length, usize, bad) is None


def test_crc32_is_zlibs():
    rng = np.random.default_rng(10)
    for n in (0, 1, 15, 63, 64, 65, 300, 5000, 70000):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        for seed in (0, 1, 0xFFFFFFFF):
            assert mcap_records.crc32(data, seed) == zlib.crc32(data, seed)


@pytest.mark.parametrize("offsets", ["kept", "damaged", "none"])
def test_summary_without_chunk_index_equals_the_full_summary(tmp_path, offsets):
    """``summary_info(chunks=False)`` skips the chunk index group by the summary offsets:
    its schemas, channels and statistics equal the full read's and the official reader's,
    also when the summary offsets are absent or point to the wrong place (then the whole
    summary is walked); the full read's chunk map and listed offsets are the official
    reader's chunk index."""
    import struct

    from mcap.reader import make_reader

    from cubli_sysid.io.mcap_summary import summary_info

    p = write_variant(tmp_path / "v.mcap", n=60, chunk_size=256,
                      compression=COMPRESSION["zstd"],
                      use_summary_offsets=offsets != "none")
    data = bytearray(p.read_bytes())
    with open(p, "rb") as fh:
        ref = make_reader(fh).get_summary()
    fpos = len(data) - 8 - 29
    so_start = struct.unpack_from("<Q", data, fpos + 9 + 8)[0]
    if offsets == "damaged":  # every group start moved by one byte, summary CRC redone
        for at in range(so_start, fpos, 9 + 17):
            struct.pack_into("<Q", data, at + 10, struct.unpack_from("<Q", data, at + 10)[0]
                             + 1)
        s_start = struct.unpack_from("<Q", data, fpos + 9)[0]
        struct.pack_into("<I", data, fpos + 9 + 16, zlib.crc32(data[s_start:fpos + 9 + 16]))
    buf = np.frombuffer(bytes(data), np.uint8)
    full, part = summary_info(buf), summary_info(buf, chunks=False)
    assert full is not None and part is not None and not part["chunks"]
    for key in ("schemas", "channels", "counts", "channel_count", "crc", "summary_start"):
        assert part[key] == full[key], key
    assert set(full["channels"]) == set(ref.channels)
    assert full["counts"] == dict(ref.statistics.channel_message_counts)
    cis = ref.chunk_indexes
    assert len(cis) > 50 and list(full["chunks"]) == [c.chunk_start_offset for c in cis]
    assert all(full["chunks"][c.chunk_start_offset] == c.message_index_offsets for c in cis)
    want = [o for c in cis for o in [c.chunk_start_offset, *c.message_index_offsets.values()]]
    assert full["chunks"].listed().tolist() == want


def test_walk_indexed_appends_then(tmp_path):
    p = write_variant(tmp_path / "v.mcap", n=20, use_chunking=False)
    buf = np.frombuffer(p.read_bytes(), np.uint8)
    ref = mcap_records.walk_records(buf, 8, buf.size - 8)
    half = ref.pos.size // 2
    mid = int(ref.pos[half])
    then = mcap_records.walk_records(buf, mid, buf.size - 8)
    for offs in (ref.pos[:half], ref.pos[:half:3]):  # no stretch, or some, to walk
        w = mcap_records.walk_indexed(buf, 8, mid, offs, 1 << 30, then=then)
        assert np.array_equal(w.pos, ref.pos) and np.array_equal(w.op, ref.op)
        assert np.array_equal(w.length, ref.length) and w.stop == then.stop
