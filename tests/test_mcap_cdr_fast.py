"""The fast paths of the MCAP reader and the time grid give exactly the reference values:
layouts read as byte rows or field by field against the field-by-field walk, unaligned
gathers against ``struct``, repeated stamps summed once against summing them again."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from cubli_sysid.errors import CubliError
from cubli_sysid.io import mcap_cdr
from cubli_sysid.io.mcap_cdr import Unsupported, decode_cdr, schema_defs
from cubli_sysid.io.mcap_records import gather
from cubli_sysid.io.mcap_ros2 import MSGDEFS


def _block(msgs: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """buf, starts, ends, log times of messages ``(topic, slot, log time, data)``."""
    sizes = np.array([len(m[3]) for m in msgs])
    ends = np.cumsum(sizes)
    buf = np.frombuffer(b"".join(m[3] for m in msgs), np.uint8)
    return buf, ends - sizes, ends, np.array([m[2] for m in msgs], np.uint64)


@pytest.mark.parametrize("row_bytes", [mcap_cdr.ROW_BYTES, 0])
def test_layout_reads_equal_the_walk(monkeypatch, row_bytes):
    """Little- and big-endian messages of one schema in one call (``/two`` and ``/be``),
    blocks with the layouts kept, read by rows (``ROW_BYTES``) or by gathers (0): the
    values and stamps of the field-by-field walk, for header stamps, the log time and a
    float field taken as a stamp in seconds."""
    from mcap_make import JS, V3S, messages

    monkeypatch.setattr(mcap_cdr, "ROW_BYTES", row_bytes)
    msgs = messages(240, seed=5)
    cases = [
        (V3S, [m for m in msgs if m[0] in ("/two", "/be")],
         [(("vector", "y"), ("header", "stamp")), (("vector", "x"), None),
          (("vector", "z"), ("vector", "z"))]),
        (JS, [m for m in msgs if m[0] == "/wheel"],
         [(("effort", 0), ("header", "stamp")), (("velocity", 1), ("header", "stamp")),
          (("velocity", 0), None)]),
    ]
    for name, data, plan in cases:
        buf, starts, ends, lt = _block(data)
        defs = schema_defs(name, MSGDEFS[name])
        ref = decode_cdr(buf, starts, ends, lt, defs, name, plan)  # the walk
        assert len({int(buf[s + 1]) for s in starts}) == (2 if name == V3S else 1)
        layouts: dict = {}
        for a, b in ((0, 50), (50, 51), (51, len(data))):
            got = decode_cdr(buf, starts[a:b], ends[a:b], lt[a:b], defs, name, plan, layouts)
            for (t, v), (t0, v0) in zip(got, ref, strict=True):
                assert t.dtype == np.int64 and v.dtype == np.float64
                assert np.array_equal(t, t0[a:b]) and np.array_equal(v, v0[a:b])
        assert sum(len(v) for v in layouts.values()) >= 2  # layouts were learnt and used
        for t, _v in got:  # no array shared between two plans
            assert t.base is None or all(t.base is not t2.base for t2, _ in got if t2 is not t)


def test_layout_refuses_what_the_walk_refuses():
    """A plan the walk cannot vouch for (a string as the value, a stamp record without
    sec/nanosec) is Unsupported with learnt layouts too, in every block."""
    from mcap_make import V3S, messages

    data = [m for m in messages(40, seed=2) if m[0] == "/two"]
    buf, starts, ends, lt = _block(data)
    defs = schema_defs(V3S, MSGDEFS[V3S])
    for plan in ([(("header", "frame_id"), None)], [(("vector", "x"), ("vector",))]):
        with pytest.raises(Unsupported):
            decode_cdr(buf, starts, ends, lt, defs, V3S, plan)
        layouts: dict = {}
        for _ in range(2):
            with pytest.raises(Unsupported):
                decode_cdr(buf, starts, ends, lt, defs, V3S, plan, layouts)


def test_unaligned_gather_is_struct():
    """gather at any byte offsets (mixed or all of one byte phase), either byte order,
    contiguous or not: ``struct``'s value."""
    rng = np.random.default_rng(11)
    raw = rng.integers(0, 256, 4001, dtype=np.uint8)
    for buf in (raw, raw[1:], raw[::2]):
        data = buf.tobytes()
        for dt, fmt in (("<u2", "<H"), (">i4", ">i"), ("<f8", "<d"), (">u8", ">Q"),
                        ("<i8", "<q")):
            size = struct.calcsize(fmt)
            mixed = rng.integers(0, buf.size - size + 1, 300)
            for at in (mixed, mixed - mixed % size, mixed - mixed % size + 1):
                at = at[at <= buf.size - size]
                got = gather(buf, at, dt)
                want = np.array([struct.unpack_from(fmt, data, int(a))[0] for a in at],
                                dtype=np.dtype(dt).newbyteorder("="))
                assert got.dtype == np.dtype(dt)
                assert np.array_equal(got.view(f"u{size}"), want.astype(dt).view(f"u{size}"))
        assert gather(buf, np.empty(0, np.int64), "<f8").size == 0


def test_repeated_stamps_are_summed_once_to_the_same_phase():
    """_circ_phase with a later signal given as the number of an earlier one with the same
    times is the sum over every signal's own array, bit for bit."""
    from cubli_sysid.io.grid import PIECE, _circ_phase

    rng = np.random.default_rng(3)
    T = 1e-3
    a = np.sort(rng.uniform(0, 300.0, 2 * PIECE + 123))
    b = np.sort(rng.uniform(0, 300.0, 5000))
    assert _circ_phase([a, b, 0, 1, 0], T) == _circ_phase([a, b, a.copy(), b.copy(), a], T)


def test_shared_stamps_keep_the_rate_check_and_the_grid():
    """Signals sharing their stamps: the grid is that of every signal stamped alone, and a
    signal at another rate among them is still refused."""
    from cubli_sysid.io.grid import place_on_grid
    from cubli_sysid.io.mcap_common import RawSignal

    rng = np.random.default_rng(4)
    n = 3000
    t = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 1_000_000 \
        + rng.integers(-20_000, 20_000, n)

    def sig(tt, name):  # noqa: ANN001, ANN202
        return RawSignal(signal=name, topic=f"/{name}", field="x", t_ns=tt,
                         values=rng.standard_normal(tt.size), headerless=False)

    raw = {"a": sig(t, "a"), "b": sig(t.copy(), "b"), "c": sig(t + 0, "c")}
    segs, facts = place_on_grid(raw, 1000.0)
    for s in raw:  # each alone: the same phase, start and samples
        alone, f1 = place_on_grid({s: raw[s]}, 1000.0)
        assert f1["segments"] == facts["segments"]
        assert np.array_equal(alone[0].signals[s], segs[0].signals[s])
    slow = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 2_000_000
    with pytest.raises(CubliError, match="signal d .* sampled every 2.000 ms"):
        place_on_grid({**raw, "d": sig(slow, "d"), "e": sig(slow.copy(), "e")}, 1000.0)


def test_corner_sniffing_does_not_scan_a_non_hdf5_log(tmp_path, monkeypatch):
    """Whether an MCAP log is a corner experiment file is answered from its signature: its
    bytes are not scanned for HDF5 heaps."""
    from mcap_make import write_variant

    from cubli_sysid.io import corner_ingest, h5safe

    log = tmp_path / "log.mcap"
    write_variant(log, n=20)
    seen = []
    monkeypatch.setattr(h5safe, "heaps_ok", lambda p: seen.append(p) or True)
    assert not corner_ingest.is_corner_file(log)
    assert seen == []


def test_header_rows_of_a_known_layout_equal_the_walk(monkeypatch):
    """Little-endian messages of several layouts (frame ids of other lengths, one ending
    the buffer shorter than the first layout): once a layout is known, the representation
    identifiers and the first layout's fields come from one gather of rows from the CDR
    header on; the values and stamps of the field-by-field walk, and a message that is not
    plain CDR still refused."""
    from mcap_make import V3S, encoder

    enc = encoder(V3S)
    frames = ["a_much_longer_frame_id", "e", "frame_b", "e", "", "e", "e", "e"]
    data = [enc({"header": {"stamp": {"sec": 3, "nanosec": 17 * k}, "frame_id": frames[k % 8]},
                 "vector": {"x": 0.5 * k, "y": -1.0 * k, "z": 2.0 ** -k}}) for k in range(41)]
    short = enc({"header": {"stamp": {"sec": 4, "nanosec": 5}, "frame_id": ""},
                 "vector": {"x": 7.0, "y": 8.0, "z": 9.0}})
    buf, starts, ends, lt = _block([(None, 0, 10 * k, d) for k, d in enumerate(data + [short])])
    assert ends[-1] == buf.size and len(short) < len(data[0])
    defs = schema_defs(V3S, MSGDEFS[V3S])
    plan = [(("vector", "x"), ("header", "stamp")), (("vector", "z"), None)]
    ref = decode_cdr(buf, starts, ends, lt, defs, V3S, plan)  # the walk
    widths: list = []
    rows = mcap_cdr.byte_rows
    monkeypatch.setattr(mcap_cdr, "byte_rows", lambda b_, at, w: widths.append(
        (int(at[0]) in starts, w)) or rows(b_, at, w))
    layouts: dict = {}
    for a, b in ((0, 1), (1, 20), (20, len(starts))):
        got = decode_cdr(buf, starts[a:b], ends[a:b], lt[a:b], defs, V3S, plan, layouts)
        for (t, v), (t0, v0) in zip(got, ref, strict=True):
            assert np.array_equal(t, t0[a:b]) and np.array_equal(v.view(np.uint64),
                                                                  v0[a:b].view(np.uint64))
    (first,) = [lay for v in layouts.values() for lay in v[:1]]
    assert (True, 4 + first.width) in widths  # rows from the CDR header on were read
    assert ref[0][1].tolist() == [0.5 * k for k in range(41)] + [7.0]
    assert ref[0][0][-1] == 4 * 10**9 + 5
    bad = buf.copy()
    bad[starts[30]] = 2  # representation identifier 02 01: not plain CDR
    with pytest.raises(Unsupported, match="not plain CDR"):
        decode_cdr(bad, starts[20:], ends[20:], lt[20:], defs, V3S, plan, layouts)
