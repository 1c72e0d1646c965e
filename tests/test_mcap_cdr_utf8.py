"""Strings the vectorised CDR decoder skips are UTF-8 exactly as the stock decoder decides:
every case decoded by :func:`decode_cdr` (walked, through learnt layouts read as rows or
gathered, either byte order) and by mcap_ros2's own generated decoder, message by message;
the same values, or both refuse (Unsupported here, UnicodeDecodeError there)."""

from __future__ import annotations

import numpy as np
import pytest

from cubli_sysid.io import mcap_cdr
from cubli_sysid.io.mcap_cdr import Unsupported, check_utf8, decode_cdr, schema_defs
from cubli_sysid.io.mcap_ros2 import MSGDEFS

#: Byte strings Python's strict UTF-8 decoder refuses (a lone high byte, a truncated,
#: overlong or surrogate sequence, one past U+10FFFF, a stray continuation byte).
INVALID = [b"\xff", b"a\xffb", b"abcd\x80", b"\xe6\x97\xa5\xe6\x9c", b"abcdefg\xc0\xaf",
           b"\xed\xa0\x80abcdefgh", b"abcdefghijklmnop\xf4\x90\x80\x80", b"cubli_housin\xe9"]
#: Non-ASCII strings that are UTF-8 (and a NUL inside a string, which decodes too).
VALID = ["\u00e9", "\u65e5\u672c", "\U0001f600", "abcdefg\u00e9", "a\x00b", "cubli_h\u00f6using"]


def _encode(name: str, msg: dict) -> bytearray:
    from mcap_ros2._dynamic import serialize_dynamic

    return bytearray(serialize_dynamic(name, MSGDEFS[name])[name](msg))


def _patch(data: bytearray, placeholder: str, raw: bytes) -> bytes:
    """``data`` with the one occurrence of ``placeholder`` replaced by ``raw`` (same size)."""
    ph = placeholder.encode()
    if not ph:
        return bytes(data)
    assert len(ph) == len(raw) and data.count(ph) == 1
    i = data.index(ph)
    data[i:i + len(ph)] = raw
    return bytes(data)


def _v3s(k: int, frame: bytes) -> bytes:
    ph = "Q" * len(frame)
    return _patch(_encode("geometry_msgs/msg/Vector3Stamped", {
        "header": {"stamp": {"sec": 7, "nanosec": 100 + k}, "frame_id": ph},
        "vector": {"x": 0.25 * k, "y": -1.0, "z": 3.0}}), ph, frame)


def _joint_state(k: int, names: list[bytes]) -> bytes:
    phs = [chr(ord("K") + i) * len(n) for i, n in enumerate(names)]
    data = _encode("sensor_msgs/msg/JointState", {
        "header": {"stamp": {"sec": 9, "nanosec": k}, "frame_id": "base"},
        "name": phs, "position": [], "velocity": [1.5 * k, 2.0], "effort": [-0.5 * k]})
    for ph, n in zip(phs, names, strict=True):
        data = bytearray(_patch(data, ph, n))
    return bytes(data)


def _big_endian(k: int, frame: bytes) -> bytes:
    body = (7).to_bytes(4, "big") + (100 + k).to_bytes(4, "big") \
        + (len(frame) + 1).to_bytes(4, "big") + frame + b"\x00"
    body += b"\x00" * (-len(body) % 8)
    return b"\x00\x00\x00\x00" + body + np.array([0.25 * k, -1.0, 3.0], ">f8").tobytes()


PLANS = {"geometry_msgs/msg/Vector3Stamped": [(("vector", "x"), ("header", "stamp"))],
         "sensor_msgs/msg/JointState": [(("velocity", 0), ("header", "stamp")),
                                        (("effort", 0), None)]}


def _stock(name: str, datas: list[bytes]) -> list | str:
    """mcap_ros2's values of the plan (stamps in ns), or "refused"."""
    from mcap_ros2._dynamic import generate_dynamic

    dec = generate_dynamic(name, MSGDEFS[name])[name]
    try:
        msgs = [dec(d) for d in datas]
    except UnicodeDecodeError:
        return "refused"
    if name.endswith("Vector3Stamped"):
        return [([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs],
                 [m.vector.x for m in msgs])]
    return [([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs],
             [m.velocity[0] for m in msgs]),
            (list(range(1000, 1000 + len(msgs))), [m.effort[0] for m in msgs])]


def _fast(name: str, datas: list[bytes], blocks: list[int] | None) -> list | str:
    """decode_cdr's values over ``datas`` (walked if ``blocks`` is None, else in blocks
    split at those indexes with the layouts kept), or "refused"."""
    sizes = np.array([len(d) for d in datas])
    ends = np.cumsum(sizes)
    buf, starts = np.frombuffer(b"".join(datas), np.uint8), ends - sizes
    lt = np.arange(1000, 1000 + len(datas), dtype=np.uint64)
    defs = schema_defs(name, MSGDEFS[name])
    cuts = [0, *(blocks or []), len(datas)]
    layouts: dict | None = None if blocks is None else {}
    out: list | None = None
    try:
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            got = decode_cdr(buf, starts[a:b], ends[a:b], lt[a:b], defs, name, PLANS[name],
                             layouts)
            part = [(t.tolist(), v.tolist()) for t, v in got]
            out = part if out is None else \
                [(t0 + t, v0 + v) for (t0, v0), (t, v) in zip(out, part, strict=True)]
    except Unsupported:
        return "refused"
    return out


@pytest.fixture(params=["walk", "rows", "gathers"])
def way(request, monkeypatch):
    """Blocks (None: walked), with the layouts read as rows or gathered field by field."""
    if request.param == "gathers":
        monkeypatch.setattr(mcap_cdr, "ROW_BYTES", 0)
    return None if request.param == "walk" else [3, 4]


def _same(name: str, datas: list[bytes], blocks: list[int] | None) -> list | str:
    ref = _stock(name, datas)
    assert _fast(name, datas, blocks) == ref
    return ref


@pytest.mark.parametrize("bad", INVALID)
@pytest.mark.parametrize("at", [0, 3, 6])
def test_invalid_frame_id_refused_like_the_stock_decoder(way, bad, at):
    """A frame_id that is not UTF-8 (lengths 1 to 20 bytes, the first message of a block,
    its second, a later one) among messages of the same length: refused, in either byte
    order."""
    good = b"q" * len(bad)
    datas = [_v3s(k, bad if k == at else good) for k in range(8)]
    assert _same("geometry_msgs/msg/Vector3Stamped", datas, way) == "refused"
    be = [_big_endian(k, bad if k == at else good) for k in range(8)]
    assert _fast("geometry_msgs/msg/Vector3Stamped", be, way) == "refused"
    assert _same("geometry_msgs/msg/Vector3Stamped", [_v3s(k, good) for k in range(8)],
                 way) != "refused"


@pytest.mark.parametrize("text", VALID)
def test_non_ascii_utf8_read_fast(way, text):
    """Non-ASCII UTF-8 strings (and a NUL inside one) decode fast, with the stock values,
    among ASCII strings of the same byte length and in every message; big-endian too."""
    raw = text.encode()
    for frames in ([raw if k % 3 == 1 else b"z" * len(raw) for k in range(8)], [raw] * 8):
        ref = _same("geometry_msgs/msg/Vector3Stamped", [_v3s(k, f) for k, f in
                                                         enumerate(frames)], way)
        assert ref != "refused" and ref[0][1] == [0.25 * k for k in range(8)]
        be = [_big_endian(k, f) for k, f in enumerate(frames)]
        assert _fast("geometry_msgs/msg/Vector3Stamped", be, way) == ref


def test_string_array_elements(way):
    """JointState names: an invalid element (first, middle, last; among names of other
    lengths) refuses, valid non-ASCII names decode with the stock values."""
    js = "sensor_msgs/msg/JointState"
    for pos in range(3):
        names = [b"wheel", b"\xce\xb1x", b"a_longer_name"]
        bad = list(names)
        bad[pos] = bad[pos][:-1] + b"\xfe"
        datas = [_joint_state(k, bad if k == 5 else names) for k in range(8)]
        assert _same(js, datas, way) == "refused"
    ok = _same(js, [_joint_state(k, [b"\xce\xb1", "\u65e5".encode(), b""]) for k in range(8)],
               way)
    assert ok != "refused" and ok[1][1] == [-0.5 * k for k in range(8)]


def test_terminator_and_empty_strings_as_the_stock_decoder(way):
    """mcap_ros2 decodes a string's length - 1 bytes and never looks at the last one: a
    non-NUL (even non-UTF-8) terminator, and a length-1 string of a 0xFF byte, decode
    (values); a length-0 string too."""
    v3s = "geometry_msgs/msg/Vector3Stamped"
    datas = [bytearray(_v3s(k, b"abc")) for k in range(8)]
    for d in datas[2:5]:
        d[d.index(b"abc\x00") + 3] = 0xFF  # terminator
    ref = _same(v3s, [bytes(d) for d in datas], way)
    assert ref != "refused"
    one = [bytearray(_v3s(k, b"")) for k in range(8)]
    for d in one:
        assert d[12:17] == b"\x01\x00\x00\x00\x00"  # length 1: the terminator only
    one[6][16] = 0xFF
    assert _same(v3s, [bytes(d) for d in one], way) != "refused"
    zero = bytearray(_v3s(0, b""))
    zero[12:17] = b"\x00\x00\x00\x00\xff"  # length 0, then padding up to the float64s
    assert _stock(v3s, [bytes(zero)]) != "refused"
    assert _fast(v3s, [bytes(zero)], way and []) == _stock(v3s, [bytes(zero)])


def test_check_utf8_is_bytes_decode():
    """check_utf8 over random strings (ASCII, valid multi-byte, random high bytes) at
    random places of a buffer (from byte 8 on, as CDR strings, up to its end): refuses
    exactly when one of them fails bytes.decode."""
    rng = np.random.default_rng(8)
    buf = rng.integers(0, 256, 3000, dtype=np.uint8)
    pieces = ["é", "日本", "😀", "a", "\x7f"]
    for _ in range(300):
        m = int(rng.integers(1, 5))
        size = rng.integers(0, 40, m)
        first = np.minimum(rng.integers(8, 3000, m), 3000 - size)
        for a, k in zip(first, size, strict=True):
            if rng.random() < 0.7:  # valid text, perhaps cut short (then perhaps invalid)
                text = "".join(rng.choice(pieces, 40)).encode()[:k]
                buf[a:a + k] = np.frombuffer(text.ljust(k, b"x"), np.uint8)
        ok = True
        for a, k in zip(first, size, strict=True):
            try:
                buf[a:a + k].tobytes().decode("utf-8")
            except UnicodeDecodeError:
                ok = False
        if ok:
            check_utf8(buf, first, size)
        else:
            with pytest.raises(Unsupported, match="not UTF-8"):
                check_utf8(buf, first, size)


def test_words_mask_exactly_the_string_bytes():
    """The masked reads testing a layout's strings (random strings, short ones close
    together, messages under 8 bytes, either byte order): inside the message's first
    ``width`` bytes, and the bytes whose high bit the masks keep are the strings' bytes,
    as read from a buffer."""
    from cubli_sysid.io.mcap_cdr import PRIMITIVE_SIZES, _words

    rng = np.random.default_rng(2)
    for _ in range(400):
        at, strings = 4, []
        for _s in range(int(rng.integers(1, 5))):
            k = int(rng.integers(1, 20))
            strings.append((at, k))
            at += k + int(rng.integers(1, 9))
        width = max(o + k for o, k in strings) + int(rng.integers(0, 3))
        for order in "<>":
            held = set()
            for off, typ, mask in _words(strings, width, order):
                size = PRIMITIVE_SIZES[typ]
                assert 0 <= off and off + size <= width
                for j in range(size):  # the high bit of byte j of the read, alone
                    raw = np.zeros(size, np.uint8)
                    raw[j] = 0x80
                    if int(raw.view(order + {4: "u4", 8: "u8"}[size])[0]) & mask:
                        held.add(off + j)
            assert held == {b for o, k in strings for b in range(o, o + k)}
    assert len(_words([(4, 3), (10, 1), (24, 2)], 40, "<")) == 2  # short ones share


def _log(path, frames: list[bytes]):
    """An MCAP log (official writer, small zstd chunks) of Vector3Stamped on /t."""
    from mcap.writer import Writer

    name = "geometry_msgs/msg/Vector3Stamped"
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=2048)
        w.start(profile="ros2", library="cubli-sysid tests")
        cid = w.register_channel("/t", "cdr", w.register_schema(name, "ros2msg",
                                                                MSGDEFS[name].encode()))
        for k, f in enumerate(frames):
            w.add_message(cid, log_time=1000 + k, data=_v3s(k, f), publish_time=1000 + k,
                          sequence=k)
        w.finish()
    return path


def test_read_signals_as_the_stock_mode(tmp_path):
    """The whole reader: valid non-ASCII frame ids read fast with the stock mode's values;
    one invalid frame id anywhere gives the stock mode's one-line error."""
    from cubli_sysid.errors import CubliError
    from cubli_sysid.io.channels import channel_map_from_mapping
    from cubli_sysid.io.mcap_signals import read_mcap_signals

    cm = channel_map_from_mapping({"time": {"stamp": "header.stamp"},
                                   "signals": {"x": {"topic": "/t", "field": "vector.x"}}})
    frames = [("\u65e5\u672c" if k % 7 else "cubli_h").encode() for k in range(300)]
    ok = _log(tmp_path / "ok.mcap", frames)
    got, stock = read_mcap_signals([ok], cm), read_mcap_signals([ok], cm, mode="stock")
    assert got.reports[0].fast_messages == 300 and got.reports[0].stock_messages == 0
    assert np.array_equal(got.signals["x"].values, stock.signals["x"].values)
    assert np.array_equal(got.signals["x"].t_ns, stock.signals["x"].t_ns)
    assert got.signals["x"].values.tolist() == [0.25 * k for k in range(300)]
    frames[211] = b"\xe6\x97\xa5\xe6\x9c\xac"[:5] + b"!"
    bad = _log(tmp_path / "bad.mcap", frames)
    with pytest.raises(CubliError) as stock_err:
        read_mcap_signals([bad], cm, mode="stock")
    assert "(log time 1211 ns)" in str(stock_err.value)
    assert "UnicodeDecodeError" in str(stock_err.value)
    with pytest.raises(CubliError) as err:
        read_mcap_signals([bad], cm)
    assert str(err.value) == str(stock_err.value)
