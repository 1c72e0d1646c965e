"""JSON MCAP channels decoded vectorised give json.loads's values bit for bit; messages off
the first message's layout go to the stock decoder (issue 14 item 5)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.writer import Writer

from cubli_sysid.errors import CubliError
from cubli_sysid.io.channels import channel_map_from_mapping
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


def test_vectorised_json_equals_json_loads(tmp_path):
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


def test_json_errors_are_the_stock_decoders(tmp_path):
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


@pytest.mark.parametrize("bad", [None, b"01", b"1.", b"-", b"1e", b"1.5e+", b"--1", b"+1"])
def test_columns_by_one_json_loads_equal_per_message_loads(bad):
    """The column path (literals compared in words, tokens of a column parsed by one
    json.loads): json.loads's values bit for bit, other channels' messages interleaved;
    one invalid number token sends the block to the token automaton (:func:`_matches`),
    which leaves just that message to the stock decoder."""
    from cubli_sysid.io import mcap_json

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
    plans = [(("v", "x"), ("header", "stamp")), (("v", "x"), None)]
    (t, v), (t2, _v2) = mcap_json.decode_json(buf, start, end, lt, lambda doc: plans)[0]
    literals, _doc = mcap_json._template(texts[0])
    cols = mcap_json._columns(buf, start, end, literals)
    assert (cols is None) == (bad is not None)
    ok = mcap_json.decode_json(buf, start, end, lt, lambda doc: plans)[1]
    keep = np.flatnonzero(ok)
    assert keep.size == 300 - (bad is not None)
    good = [texts[i] for i in keep]
    rt, rv = _loads_reference(good, "v.x")
    assert np.array_equal(v[keep].view(np.uint64), rv.view(np.uint64))
    assert np.array_equal(t[keep], rt) and np.array_equal(t2[keep], lt[keep].astype(np.int64))
