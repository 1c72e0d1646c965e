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
