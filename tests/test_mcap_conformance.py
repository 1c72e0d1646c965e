"""Every layout the mcap writer can produce reads with the official decoder's values, through
the vectorised path (issue 14: conformance variants, unchunked and summary-less files, two
channels on one topic, big-endian CDR, small chunks)."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from mcap_make import COMPRESSION, MAP, IndexType, official, same_as_official, write_variant

from cubli_sysid.errors import CubliWarning
from cubli_sysid.io.mcap_signals import read_mcap_signals

CHUNKED = [dict(zip(("compression", "chunk_size", "index_types", "use_statistics",
                     "use_summary_offsets", "enable_crcs", "enable_data_crcs", "repeat"), v,
                    strict=True))
           for v in itertools.product(("zstd", "lz4", "none"), (256, 1 << 20),
                                      (IndexType.ALL, IndexType.NONE), (True, False),
                                      (True, False), (True, False), (True, False),
                                      (True, False))]
# a spread of the 384 combinations (each option value appears several times)
CASES = CHUNKED[::17] + [
    {"use_chunking": False}, {"use_chunking": False, "enable_data_crcs": True},
    {"use_chunking": False, "use_statistics": False, "index_types": IndexType.NONE,
     "use_summary_offsets": False, "repeat": False},
]


def _opts(case: dict) -> dict:
    o = dict(case)
    if "compression" in o:
        o["compression"] = COMPRESSION[o["compression"]]
    rep = o.pop("repeat", True)
    o["repeat_channels"] = o["repeat_schemas"] = rep
    return o


@pytest.mark.parametrize("case", CASES, ids=lambda c: ",".join(f"{k}={v}" for k, v in
                                                                  c.items()))
def test_writer_variants_equal_the_official_decoder(tmp_path, case):
    p = write_variant(tmp_path / "v.mcap", **_opts(case))
    got = read_mcap_signals([p], MAP)
    same_as_official(got.signals, official(p))
    r = got.reports[0]
    assert r.reader == "fast" and r.stock_messages == 0, r.as_dict()
    assert r.complete and not r.refused
    if case.get("use_chunking", True):
        assert r.chunks == r.chunks_read + r.chunks_skipped > 0
        assert r.crc_checked == (r.chunks_read if case["enable_crcs"] else 0)
    if case.get("enable_data_crcs"):
        assert r.data_crc == "ok"
    # the stock decoders give the same (a check of the check)
    same_as_official(read_mcap_signals([p], MAP, mode="stock").signals, official(p))


@pytest.mark.parametrize("chunked", [True, False])
def test_file_without_summary_crashed_recording(tmp_path, chunked):
    """A recording cut at a record boundary before the summary (a crashed recorder): read
    entirely, with a warning that it ends early."""
    p = write_variant(tmp_path / "v.mcap", use_chunking=chunked, chunk_size=2048)
    data = p.read_bytes()
    from test_fuzz_mcap import record_spans

    ends = [e for s, e in record_spans(data) if data[s] in (0x05, 0x06, 0x07)]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:ends[-1]])
    ref = official(p)
    with pytest.warns(CubliWarning, match="truncated"):
        got = read_mcap_signals([cut], MAP)
    same_as_official(got.signals, ref)
    assert got.reports[0].reader == "fast" and not got.reports[0].complete


def test_chunk_skipping_by_the_summary_index(tmp_path):
    """Chunks without a wanted channel are not decompressed (the summary's chunk index says
    so); the counts are checked against the statistics."""
    from mcap.writer import Writer

    from cubli_sysid.io.channels import channel_map_from_mapping

    p = tmp_path / "cam.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh, chunk_size=4096)
        w.start()
        sid = w.register_schema("X", "jsonschema", b"{}")
        cam = w.register_channel("/camera", "json", sid)
        val = w.register_channel("/value", "json", sid)
        for k in range(200):
            w.add_message(cam, log_time=k, data=b'{"img":"' + b"x" * 3000 + b'"}',
                          publish_time=k)
            if k % 50 == 0:
                w.add_message(val, log_time=k, data=b'{"v":%d}' % k, publish_time=k)
        w.finish()
    cm = channel_map_from_mapping({"time": {"stamp": "log_time"},
                                   "signals": {"v": {"topic": "/value", "field": "v"}}})
    got = read_mcap_signals([p], cm)
    assert got.signals["v"].values.tolist() == [0, 50, 100, 150]
    r = got.reports[0]
    assert r.chunks_skipped == 96 and r.chunks_read + r.chunks_skipped == r.chunks == 100


def test_small_chunks_are_batched(tmp_path):
    """256-byte chunks (one or two messages each): same values, read fast."""
    p = write_variant(tmp_path / "v.mcap", n=400, chunk_size=256)
    got = read_mcap_signals([p], MAP)
    same_as_official(got.signals, official(p))
    assert got.reports[0].chunks_read > 400 and got.reports[0].reader == "fast"


def test_inspect_uses_the_summary_and_scans_otherwise(tmp_path):
    from cubli_sysid.io.inspect import inspect_log

    p = write_variant(tmp_path / "v.mcap")
    q = write_variant(tmp_path / "q.mcap", use_chunking=False, use_statistics=False,
                      index_types=IndexType.NONE)
    a, b = inspect_log(p), inspect_log(q)
    assert a["files"][0]["source"] == "summary" and b["files"][0]["source"] == "scan"
    assert a["files"][0]["chunks_read"] <= 1
    strip = [{k: v for k, v in t.items()} for t in a["topics"]]
    assert strip == b["topics"]  # the same counts, times, rates and fields either way
    counts = {t["topic"]: t["count"] for t in a["topics"]}
    assert counts == {"/wheel": 120, "/imu": 60, "/two": 120, "/be": 120}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inspect_log(p)


def test_walker_matches_a_record_by_record_walk():
    """The vectorised record walk equals a plain struct walk on irregular record sizes,
    including a record cut at the end."""
    import struct

    from cubli_sysid.io.mcap_records import walk_records

    rng = np.random.default_rng(5)
    parts, sizes = [], []
    for k in range(3000):
        ln = int(rng.choice([22, 22, 22, 40, 40, 7, int(rng.integers(0, 100))]))
        if 1000 < k < 2000:
            ln = [22, 40, 31][k % 3]  # a periodic stretch
        parts.append(struct.pack("<BQ", 5, ln) + bytes(ln))
        sizes.append(9 + ln)
    data = b"".join(parts) + b"\x05\xff\x00"  # a cut record at the end
    buf = np.frombuffer(data, np.uint8)
    w = walk_records(buf, 0, buf.size)
    assert np.array_equal(w.pos, np.concatenate([[0], np.cumsum(sizes)[:-1]]))
    assert np.array_equal(w.length + 9, sizes)
    assert w.stop == sum(sizes) and "cut" in w.error
