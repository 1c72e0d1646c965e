"""JSON MCAP channels decoded vectorised give json.loads's values bit for bit; messages off
the first message's layout go to the stock decoder (issue 14 item 5)."""

from __future__ import annotations

import json

import numpy as np
import orjson
import pytest
from mcap.writer import Writer

from cubli_sysid.errors import CubliError
from cubli_sysid.io.channels import channel_map_from_mapping
from cubli_sysid.io.mcap_cdr import Unsupported
from cubli_sysid.io.mcap_signals import read_mcap_signals

MAP = channel_map_from_mapping({
    "time": {"stamp": "header.stamp"},
    "signals": {
        "a": {"topic": "/j", "field": "v.x"},
        "b": {"topic": "/j", "field": "arr[1]", "stamp": "log_time"},
        "c": {"topic": "/j", "field": "n", "stamp": "t"},
        "d": {"topic": "/j", "field": "arr[0]", "scale": 3.0},
    },
})


def number_text(rng) -> str:
    k = int(rng.integers(0, 9))
    x = rng.normal() * 10.0 ** int(rng.integers(-30, 30))
    return ["0", "-0", "0.0", "-0.0", repr(x), f"{x:.17e}", f"{x:.3E}", str(int(x) if
            abs(x) < 1e18 else 7), "12345678901234567890", "1e-400"][k]


def write_json(path, docs, texts=None):
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=4096)
        w.start()
        sid = w.register_schema("J", "jsonschema", b"{}")
        cid = w.register_channel("/j", "json", sid)
        for k, d in enumerate(docs):
            data = texts[k] if texts is not None else json.dumps(d).encode()
            w.add_message(cid, log_time=1000 + k, data=data, publish_time=1000 + k)
        w.finish()
    return path


@pytest.fixture(params=["compiled", "numpy"])
def json_decoder(request, monkeypatch):
    """Run a file-level test through the compiled and through the numpy JSON decoder (the
    file's message count chooses between them: JSON_COMPILED_MIN)."""
    from cubli_sysid.io import mcap_decode

    monkeypatch.setattr(mcap_decode, "JSON_COMPILED_MIN",
                        0 if request.param == "compiled" else 1 << 62)
    return request.param


def _refuse(*args, **kwargs):
    raise AssertionError("the other JSON decoder was used")


def test_message_count_chooses_the_decoder(tmp_path, monkeypatch):
    """Few JSON messages: the numpy decoder (no numba to load); many: the compiled one.
    The count is the summary's statistics; a file without a summary is bounded by size."""
    from cubli_sysid.io import mcap_decode, mcap_json, mcap_json_numpy

    docs = [{"v": {"x": 0.5 * k}, "arr": [1, 2], "n": k, "t": 0.1} for k in range(300)]
    p = write_json(tmp_path / "j.mcap", docs)
    cm = channel_map_from_mapping({"time": {"stamp": "log_time"},
                                   "signals": {"c": {"topic": "/j", "field": "v.x"}}})
    monkeypatch.setattr(mcap_decode, "JSON_COMPILED_MIN", 301)
    monkeypatch.setattr(mcap_json, "decode_json", _refuse)
    got = read_mcap_signals([p], cm)
    assert got.reports[0].reader == "fast"
    assert np.array_equal(got.signals["c"].values, 0.5 * np.arange(300))
    monkeypatch.undo()
    monkeypatch.setattr(mcap_decode, "JSON_COMPILED_MIN", 300)
    monkeypatch.setattr(mcap_json_numpy, "decode_json", _refuse)
    assert np.array_equal(read_mcap_signals([p], cm).signals["c"].values,
                          0.5 * np.arange(300))


def test_vectorised_json_equals_json_loads(tmp_path, json_decoder):
    rng = np.random.default_rng(3)
    texts, docs = [], []
    for k in range(400):
        nums = [number_text(rng) for _ in range(4)]
        sec, ns = 1_700_000_000 + k, int(rng.integers(0, 10**9))
        t = (f'{{"header":{{"stamp":{{"sec":{sec},"nanosec":{ns}}},"frame_id":"f\\"1"}},'
             f'"v":{{"x":{nums[0]},"y":2}},"arr":[{nums[1]},{nums[2]}],"n":{nums[3]},'
             f'"t":{k * 0.001 + 1e-7 * rng.random()!r},"s":"\\u00e9{k % 3}"}}')
        if k % 10 == 5:  # 40 layouts of their own: past the templates, the stock decoder
            t = t.replace(',"y":2', "," + " " * k + '"y": 2')
        texts.append(t.encode())
        docs.append(json.loads(t))
    p = write_json(tmp_path / "j.mcap", docs, texts)
    got = read_mcap_signals([p], MAP)
    stock = read_mcap_signals([p], MAP, mode="stock")
    for s in MAP.signals:
        a, b = got.signals[s], stock.signals[s]
        assert np.array_equal(a.values.view(np.uint64), b.values.view(np.uint64)), s
        assert np.array_equal(a.t_ns, b.t_ns), s
    r = got.reports[0]
    assert r.fast_messages >= 360 and r.stock_messages > 20 and r.reader == "fast+stock"
    assert r.fast_messages + r.stock_messages == 400
    ref = np.array([float(d["v"]["x"]) for d in docs])
    assert np.array_equal(got.signals["a"].values.view(np.uint64), ref.view(np.uint64))


def test_json_errors_are_the_stock_decoders(tmp_path, json_decoder):
    docs = [{"v": {"x": 1.5}, "arr": [1, 2], "n": 3, "t": 0.1} for _ in range(20)]
    texts = [json.dumps(d).encode() for d in docs]
    texts[7] = texts[7].replace(b'"n": 3', b'"n": "3"')  # not a number
    p = write_json(tmp_path / "j.mcap", docs, texts)
    cm = channel_map_from_mapping({"time": {"stamp": "log_time"},
                                   "signals": {"c": {"topic": "/j", "field": "n"}}})
    with pytest.raises(CubliError, match="is str, not a number"):
        read_mcap_signals([p], cm)
    texts[7] = b'{"v": {"x": 1.5}, "arr": [1, 2], "n": 01, "t": 0.1}'  # invalid JSON
    p = write_json(tmp_path / "k.mcap", docs, texts)
    with pytest.raises(CubliError, match="does not decode"):
        read_mcap_signals([p], cm)


def _loads_reference(texts, field):
    """float(field) and the header stamp of each text, by json.loads (the stock decoder)."""
    docs = [json.loads(t) for t in texts]
    v = np.array([float(d["v"]["x"]) for d in docs])
    t = np.array([d["header"]["stamp"]["sec"] * 10**9 + d["header"]["stamp"]["nanosec"]
                  for d in docs], np.int64)
    return t, v


@pytest.mark.parametrize("bad", [None, b"01", b"1.", b"-", b"1e", b"1.5e+", b"--1", b"+1",
                                 b"1.5.2", b"true", b"1e400"])
@pytest.mark.parametrize("module", ["mcap_json", "mcap_json_numpy"])
def test_decode_json_equals_per_message_loads(bad, module):
    """The compiled walk against per-message json.loads, other channels' messages
    interleaved: the edge values (1E400, whose conversion orjson refuses and json gives as
    inf; -1e-400; 24-digit integers; -0; 5e-324) bit for bit; an invalid token (or one
    that is not a number) leaves just its message to the stock decoder. Both decoders."""
    import importlib

    mcap_json = importlib.import_module(f"cubli_sysid.io.{module}")

    rng = np.random.default_rng(11)
    texts = []
    for k in range(300):
        x = number_text(rng) if k % 7 else ["1E400", "-1e-400", "123456789012345678901234",
                                            "-0", "5e-324"][k % 5]
        texts.append((f'{{"header":{{"stamp":{{"sec":{1_700_000_000 + k},"nanosec":'
                      f'{int(rng.integers(0, 10**9))}}},"frame_id":"e1"}},"v":{{"x":{x},'
                      f'"y":{k}}}}}').encode())
    if bad is not None:
        texts[123] = texts[123].replace(b'"y":123', b'"y":' + bad)
    other = b'{"q":[1,2,3],"e":"1e5"}'  # another channel's message after each
    joined = b"".join(t + other for t in texts)
    size = np.array([len(t) + len(other) for t in texts])
    start = np.cumsum(size) - size
    end = start + np.array([len(t) for t in texts])
    buf = np.frombuffer(joined, np.uint8)
    lt = np.arange(300, dtype=np.uint64)
    plans = [(("v", "x"), ("header", "stamp")), (("v", "x"), None), (("v", "y"), None)]
    ((t, v), (t2, _v2), (_t3, y)), ok = mcap_json.decode_json(buf, start, end, lt,
                                                              lambda doc: plans)
    valid = bad in (None, b"1e400")  # 1e400 is valid JSON (json.loads: inf)
    assert np.flatnonzero(~ok).tolist() == ([] if valid else [123])
    keep = np.flatnonzero(ok)
    good = [texts[i] for i in keep]
    rt, rv = _loads_reference(good, "v.x")
    assert np.array_equal(v[keep].view(np.uint64), rv.view(np.uint64))
    assert np.array_equal(t[keep], rt) and np.array_equal(t2[keep], lt[keep].astype(np.int64))
    ry = np.array([float(json.loads(x)["v"]["y"]) for x in good])
    assert np.array_equal(y[keep].view(np.uint64), ry.view(np.uint64))
    assert np.isinf(v[7 * 5]) and np.isinf(y[123]) == (bad == b"1e400")


def _number_strings(alphabet: str = "0123456789+-.eE", count: int = 20000, longest: int = 12):
    """Every string of up to 4 bytes of ``alphabet`` (number bytes), and ``count`` longer
    random ones of up to ``longest - 1`` number bytes."""
    import itertools

    yield from ("".join(c) for n in range(1, 5) for c in itertools.product(alphabet, repeat=n))
    rng = np.random.default_rng(5)
    picks = np.array(list("0123456789" * 3 + "+-.eE"))
    for _ in range(count):
        yield "".join(rng.choice(picks, int(rng.integers(5, longest))))


def test_number_grammar_is_jsons():
    """The walk's number check accepts exactly the runs of number bytes that json.loads
    reads as one number, integer or not as json.loads says (exhaustive up to 4 bytes)."""
    from cubli_sysid.io import mcap_json

    seen = 0
    for s in _number_strings():
        b = np.frombuffer(s.encode() + b",", np.uint8)
        end, isint, digits = mcap_json._number(b, 0, len(s), mcap_json._NUMCHARS)
        try:
            ref = json.loads(s)
        except ValueError:
            ref = None
        if ref is None:
            assert end == -1, s
        else:
            seen += 1
            assert end == len(s) and isint == isinstance(ref, int), s
            assert not isint or digits == abs(ref), s
    assert seen > 2000


def _hard_decimals(rng, n):
    """Decimal texts that are hard to round: exact midpoints between neighbouring doubles
    (round half to even), a digit above and below them, 17 to 25 significant digits,
    subnormals, the ends of the double range, past them."""
    from decimal import Decimal, getcontext

    getcontext().prec = 800
    out = []
    bits = rng.integers(0, 2**63 - 1, n, dtype=np.int64)
    for x in bits.view(np.float64):
        if not np.isfinite(x):
            continue
        x = float(x)
        mid = (Decimal(x) + Decimal(float(np.nextafter(x, np.inf)))) / 2
        m = format(mid, "e")
        out += [m, m[:m.index("e")] + "1" + m[m.index("e"):],
                m[:m.index("e") - 1] + m[m.index("e"):], repr(x), f"{x:.25e}", f"{-x:.17E}"]
    out += ["5e-324", "2.4703282292062327e-324", "2.4703282292062328e-324", "1e-400",
            "-1e-400", "1.7976931348623157e308", "1.7976931348623158e308",
            "1.7976931348623159e308", "1E400", "-0.0", "0.0", "123456789012345678901234",
            "-123456789012345678901234", "18446744073709551616", "9223372036854775808",
            "1" + "0" * 400 + ".5", "0." + "0" * 340 + "1"]
    return [t for t in out if len(t) < 900]


def test_decimal_conversion_is_float_of_the_text():
    """The parsed tokens (one orjson.loads per block, json.loads where orjson refuses) give
    float(json.loads(text)) bit for bit on texts hard to round."""
    from cubli_sysid.io import mcap_json

    texts = _hard_decimals(np.random.default_rng(17), 3000)
    body = ",".join(texts).encode() + b","
    fbuf = np.frombuffer(b"[" + body, np.uint8).copy()
    got = mcap_json._decimals(fbuf, len(texts), fbuf.size)
    ref = np.array([float(json.loads(t)) for t in texts])
    assert np.array_equal(got.view(np.uint64), ref.view(np.uint64))
    finite = [t for t in texts if np.isfinite(float(json.loads(t)))]
    fbuf = np.frombuffer(b"[" + ",".join(finite).encode() + b",", np.uint8).copy()
    got = mcap_json._decimals(fbuf, len(finite), fbuf.size)  # orjson for all of them
    ref = np.array([float(json.loads(t)) for t in finite])
    assert np.array_equal(got.view(np.uint64), ref.view(np.uint64))
    own = np.array(orjson.loads(fbuf.tobytes()), dtype=np.float64)  # no json.loads behind
    assert np.array_equal(own.view(np.uint64), ref.view(np.uint64))
    fbuf = np.frombuffer(b"[1.5," + b"1" * 400 + b",", np.uint8).copy()
    with pytest.raises(Unsupported, match="integer past the double range"):
        mcap_json._decimals(fbuf, 2, fbuf.size)  # float(int) raises: the stock decoder's


@pytest.mark.slow
def test_decimal_conversion_many_hard_values():
    from cubli_sysid.io import mcap_json

    texts = _hard_decimals(np.random.default_rng(23), 200_000)
    finite = [t for t in texts if np.isfinite(float(json.loads(t)))]
    fbuf = np.frombuffer(b"[" + ",".join(finite).encode() + b",", np.uint8).copy()
    mcap_json._decimals(fbuf, len(finite), fbuf.size)
    got = np.array(orjson.loads(fbuf.tobytes()), dtype=np.float64)
    ref = np.array([float(t) for t in finite])
    assert np.array_equal(got.view(np.uint64), ref.view(np.uint64))


def test_random_messages_as_the_writer_emits_them(tmp_path, json_decoder):
    """Random doubles (every bit pattern, through repr), integers of every length and
    nested objects and arrays, written by the project's JSON writer: the vectorised read
    equals per-message json.loads bit for bit, all read by the vectorised decoder."""
    from cubli_sysid.io.json_mcap import JsonMcapWriter

    rng = np.random.default_rng(29)
    bits = rng.integers(0, 2**63 - 1, 600, dtype=np.int64).view(np.float64)
    bits = np.where(np.isfinite(bits), bits, 1.5) * rng.choice([-1.0, 1.0], 600)
    ints = [int(rng.integers(-10**k, 10**k)) for k in rng.integers(1, 19, 600)]
    ints[::40] = [10**23 + 7, -(2**64) - 1, 2**63, 0, -(10**18) + 1] * 3
    docs = []
    for k in range(600):
        docs.append({"header": {"stamp": {"sec": int(rng.integers(0, 2**31)),
                                          "nanosec": int(rng.integers(0, 10**9))},
                                "frame_id": "base_\u00e9\"x\""},
                     "a": {"b": [float(bits[k]), {"c": ints[k]}], "d": float(k) * 0.1},
                     "flags": [True, None, "1e5"], "e": float(rng.normal())})
    p = tmp_path / "w.mcap"
    with JsonMcapWriter(p) as w:
        w.add_topic("/w", "W")
        for k, d in enumerate(docs):
            w.write("/w", d, log_time_ns=10 + k)
    cm = channel_map_from_mapping({"time": {"stamp": "header.stamp"}, "signals": {
        "x": {"topic": "/w", "field": "a.b[0]"}, "i": {"topic": "/w", "field": "a.b[1].c"},
        "d": {"topic": "/w", "field": "a.d", "stamp": "log_time"},
        "e": {"topic": "/w", "field": "e"}}})
    got = read_mcap_signals([p], cm)
    stock = read_mcap_signals([p], cm, mode="stock")  # json.loads message by message
    assert got.reports[0].reader == "fast" and stock.reports[0].reader == "stock"
    stamps = {"x": 0, "i": 0, "e": 0, "d": 1}
    t_ref = [np.array([d["header"]["stamp"]["sec"] * 10**9 + d["header"]["stamp"]["nanosec"]
                       for d in docs]), np.arange(600) + 10]
    for s, f in {"x": lambda d: d["a"]["b"][0], "i": lambda d: d["a"]["b"][1]["c"],
                 "d": lambda d: d["a"]["d"], "e": lambda d: d["e"]}.items():
        a, b = got.signals[s], stock.signals[s]
        assert np.array_equal(a.values.view(np.uint64), b.values.view(np.uint64)), s
        assert np.array_equal(a.t_ns, b.t_ns), s
        ref = np.array([float(f(d)) for d in docs])  # the same pairs as json.loads's
        pairs = sorted(zip(t_ref[stamps[s]].tolist(), ref.view(np.uint64).tolist(), strict=True))
        got_pairs = zip(a.t_ns.tolist(), a.values.view(np.uint64).tolist(), strict=True)
        assert sorted(got_pairs) == pairs, s


def test_stamps_the_walk_cannot_vouch_for_go_to_the_stock_decoder():
    """A stamp part that is not an integer, one so large that sec * 10**9 + nanosec could
    leave int64, a stamp in seconds past int64 nanoseconds: those messages only are left
    to the stock decoder; the others' stamps are stamp_nanoseconds's."""
    from cubli_sysid.io import mcap_json
    from cubli_sysid.io.channels import stamp_nanoseconds

    secs = [str(1_700_000_000 + k) for k in range(8)]
    secs[3], secs[5] = "1.5", "10000000000"
    ts = [repr(0.25 * k) for k in range(8)]
    ts[6] = "1e10"
    texts = [f'{{"header":{{"stamp":{{"sec":{s},"nanosec":{17 * k}}}}},"t":{t},"v":{k}}}'
             .encode() for k, (s, t) in enumerate(zip(secs, ts, strict=True))]
    size = np.array([len(t) for t in texts])
    buf = np.frombuffer(b"".join(texts), np.uint8)
    start = np.cumsum(size) - size
    plans = [(("v",), ("header", "stamp")), (("v",), ("t",))]
    ((t1, _v1), (t2, _v2)), ok = mcap_json.decode_json(
        buf, start, start + size, np.zeros(8, np.uint64), lambda doc: plans)
    assert np.flatnonzero(~ok).tolist() == [3, 5, 6]
    for k in np.flatnonzero(ok):
        doc = json.loads(texts[k])
        assert t1[k] == stamp_nanoseconds(doc["header"]["stamp"])
        assert t2[k] == stamp_nanoseconds(doc["t"])


def _read_one(path, field: str, stamp: str = "log_time"):
    cm = channel_map_from_mapping({"time": {"stamp": "log_time"}, "signals": {
        "v": {"topic": "/j", "field": field, "stamp": stamp}}})
    got = read_mcap_signals([path], cm)
    return got.signals["v"], got.reports[0]


def test_utf16_and_utf32_messages_are_the_stock_decoders(tmp_path, json_decoder):
    """json.loads reads bytes in UTF-16 and UTF-32 too (detected from the zero bytes or a
    byte order mark), which the byte-wise template scan cannot: such messages go to the
    stock decoder (an escaped quote before a number in a string does not shift the
    tokens; a truncated UTF-16 message is the stock decoder's error). A UTF-8 byte order
    mark on some messages (each layout its own template): json.loads's values."""
    text = '{"k":"\\"5","v":7}'
    for enc in ("utf-16-le", "utf-16-be", "utf-16", "utf-32-le", "utf-32-be", "utf-32"):
        texts = [text.replace("7", str(k)).encode(enc) for k in range(6)]
        sig, rep = _read_one(write_json(tmp_path / f"{enc}.mcap", texts, texts), "v")
        assert sig.values.tolist() == list(range(6)), enc
        assert rep.fast_messages == 0, enc
    bad = ['{"v":5}'.encode("utf-16-le"), '{"v":'.encode("utf-16-le") + b"56\x00}\x00"]
    with pytest.raises(ValueError):
        json.loads(bad[1])
    with pytest.raises(CubliError, match="does not decode"):
        _read_one(write_json(tmp_path / "odd.mcap", bad, bad), "v")
    bom = b"\xef\xbb\xbf"
    texts = [(bom if k % 3 != 1 else b"") + b'{"v":%d}' % k for k in range(30)]
    for first in (texts, texts[1:]):  # the template with and without the mark
        sig, rep = _read_one(write_json(tmp_path / "bom.mcap", first, first), "v")
        assert sig.values.tolist() == [json.loads(t)["v"] for t in first]
        assert rep.fast_messages + rep.stock_messages == len(first)


def test_long_number_tokens_stay_on_the_fast_path(tmp_path, json_decoder):
    """Number tokens of every length up to 300 bytes (integers, fractions, exponents), in
    an object and as a bare message (the token ending the message and the chunk): all
    read by the vectorised decoder, json.loads's values bit for bit."""
    rng = np.random.default_rng(5)

    def token(n: int, kind: int) -> str:
        digits = "".join(str(d) for d in rng.integers(0, 10, n))
        return [f"{1 + n % 9}{digits}"[:n], f"-0.{digits}"[:max(n, 4)],
                f"{digits[:max(n - 5, 1)]}e-1{n % 10}".lstrip("0") or "7"][kind]

    toks = [token(n, k) for n in [*range(1, 301), 65, 66, 67, 25, 26] * 2 for k in range(3)]
    toks = ["7" if not t or t.startswith("e") else t for t in toks]
    for form, field in (('{"w":1,"v":%s}', "v"), ("%s", "")):
        texts = [(form % t).encode() for t in toks]
        sig, rep = _read_one(write_json(tmp_path / "long.mcap", texts, texts), field)
        want = np.array([float(json.loads(t)) for t in toks])
        assert np.array_equal(sig.values.view(np.uint64), want.view(np.uint64)), form
        assert rep.stock_messages == 0 and rep.fast_messages == len(texts), form


def test_a_stamp_past_int64_is_refused_without_a_warning(tmp_path, json_decoder):
    """A stamp in seconds whose nanoseconds overflow a double: the stock decoder's one-line
    error, with no RuntimeWarning from the vectorised decoder before it."""
    import warnings

    texts = [b'{"v":1,"t":1e300}', b'{"v":2,"t":1e300}']
    p = write_json(tmp_path / "t.mcap", texts, texts)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(CubliError, match="not a time stamp"):
            _read_one(p, "v", stamp="t")
