"""The numpy JSON decoder's template check (mcap_json_numpy): each message's number tokens
found and parsed as json.loads parses them, every message off the template (or with a
token the fast check does not read) left to the per-message reference or the stock
decoder (issue 14 item 5)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_mcap_json import _number_strings

from cubli_sysid.io import mcap_json_numpy as mjn


def _tokens(texts: list[bytes], gap: bytes = b"") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The texts joined (``gap`` after each) as a buffer, and their ranges."""
    size = np.array([len(t) + len(gap) for t in texts])
    start = np.cumsum(size) - size
    buf = np.frombuffer(b"".join(t + gap for t in texts), np.uint8)
    return buf, start, start + np.array([len(t) for t in texts])


def test_token_values_accept_exactly_jsons_numbers():
    """A run of number bytes is read iff json.loads reads it as one number, to the same
    value (an integer in int64 as int64 where the template's token is one, else
    float(value)),
    exhaustively up to 4 bytes and on longer random runs."""
    seen = 0
    for s in _number_strings("05+-.eE", 3000, 25):  # one nonzero digit for all
        buf = np.frombuffer(s.encode() + b"}", np.uint8)
        try:
            ref = json.loads(s)
        except ValueError:
            ref = None
        for is_int in (True, False) if ref is not None else (False,):
            got = mjn._token_values(buf, np.array([0]), np.array([len(s)]), is_int)
            if ref is None:
                assert got is None, s
                continue
            if is_int and isinstance(ref, int) and -(2**63) <= ref < 2**63:
                assert got.dtype == np.int64 and int(got[0]) == ref, s
            else:
                assert got.dtype == np.float64, s
                assert got.view(np.uint64)[0] == np.float64(float(ref)).view(np.uint64), s
        seen += ref is not None
    assert seen > 600


NUMS = ["0", "-0", "1700000000", "-12", "0.5", "1e5", "-2.5E-07", "5e-324", "1E400",
        "123456789012345678901234", "0." + "1" * 28, "-" + "9" * 50, "-" + "9" * 70]
LONG = "0." + "3" * 70  # past the wide window


def _texts(rng, n: int, long: bool) -> tuple[list[bytes], list[bool]]:
    """Messages of one template (a string with number bytes in it), some off it, and
    whether json.loads reads each as the template's layout."""
    texts, on = [], []
    for k in range(n):
        a, b = (NUMS[int(i)] for i in rng.integers(0, len(NUMS), 2))
        if long and k == n // 2:
            b = LONG
        t = f'{{"h":{{"sec":{1_700_000_000 + k},"e":"1e5"}},"v":[{a},{{"x":{b}}}]}}'
        t = {3: t.replace('"v"', '"w"'), 5: t[:-1], 7: t + " ", 9: t.replace("[", "[01,"),
             11: t + ',{"x":1}'}.get(k % 17, t) if k else t
        texts.append(t.encode())
        on.append(k % 17 not in (3, 5, 7, 9, 11) or k == 0)
    return texts, on


@pytest.mark.parametrize("gap", [b"", b"1e5", b'\x05{"y":7}'])
def test_columns_equal_json_loads_and_the_automaton(gap):
    """Messages of a template with numbers of every length (past the narrow window and
    the automaton's limit), others off it (a key changed, cut, extended, an invalid
    number, two texts), number bytes right after a message (the next one joined to it),
    the last one ending the buffer: the messages read are those json.loads reads with the
    template's layout, the values json.loads's; the per-message automaton (_matches)
    agrees on every message without a token past its limit."""
    texts, on = _texts(np.random.default_rng(41), 240, long=False)
    buf, start, end = _tokens(texts, gap)
    buf = buf[:int(end[-1])]
    literals, _doc = mjn._template(texts[0])
    ok, cols = mjn._columns(buf, start, end, literals)
    assert ok.tolist() == on
    assert cols[0].dtype == np.int64 and cols[2].dtype == np.float64  # template's x: int
    for k in np.flatnonzero(ok):
        doc = json.loads(texts[k])
        for c, v in zip(cols, [doc["h"]["sec"], doc["v"][0], doc["v"][1]["x"]], strict=True):
            if c.dtype == np.int64:
                assert c[k] == v, (k, v)
            else:
                assert c.view(np.uint64)[k] == np.float64(float(v)).view(np.uint64), (k, v)
    ref_ok, _tok, _is_int = mjn._matches(buf, start, end, literals)
    short = [len(max(t.split(b":"), key=len)) < mjn.MAX_NUMBER for t in texts]
    assert np.array_equal(ref_ok[short], ok[short])
    assert not ref_ok[~np.array(short)].any() and ok[~np.array(short) & np.array(on)].all()


def test_run_lengths_equal_a_byte_loop():
    """_run's token lengths (narrow window, wide window, search past it) against a loop
    over the bytes: runs of 0 to 300 number bytes, ended by another byte or by the message
    end (also right at a window's width), the next message's number bytes after it."""
    rng = np.random.default_rng(8)
    lens = [*range(0, 140), 200, 300, *([25, 26, 65, 66, 67] * 4)]
    texts, at_end = [], []
    for k, m in enumerate(lens):
        run = "".join(rng.choice(list("0123456789+-.eE"), m))
        texts.append(f'{{"v":{run}'.encode() + (b"" if k % 2 else b"}"))
        at_end.append(bool(k % 2))
    buf, start, end = _tokens(texts, b"12e5")
    buf = np.concatenate([buf, np.zeros(mjn.RUN_WIDTHS[1], np.uint8)])  # as _padded's
    pos = start + 5
    got = mjn._run(buf, pos, end, np.ones(pos.size, bool))
    want = []
    for p, e in zip(pos.tolist(), end.tolist(), strict=True):
        q = p
        while q < e and mjn._NUMCHARS[buf[q]]:
            q += 1
        want.append(q - p)
    assert got.tolist() == want == lens


def test_the_automaton_reads_tokens_up_to_its_limit():
    """_matches reads a number token of MAX_NUMBER bytes and leaves a longer one (and just
    its message) to the stock decoder."""
    n = mjn.MAX_NUMBER
    texts = [b'{"v":1}'] + [b'{"v":%s}' % (b"1" * m) for m in (n - 1, n, n + 1, 3)]
    buf, start, end = _tokens(texts)
    ok, tokens, is_int = mjn._matches(buf, start, end, mjn._template(texts[0])[0])
    assert ok.tolist() == [True, True, True, False, True] and is_int[0][ok].all()
    assert tokens[0][1][ok].tolist() == [1, n - 1, n, 3]


def _decode_checked(texts: list[bytes], buf: np.ndarray, start: np.ndarray, end: np.ndarray
                    ) -> np.ndarray:
    """decode_json of _texts's messages: the mask of those read, their values checked
    against json.loads."""
    plans = [(("v", 0), None), (("v", 1, "x"), ("h", "sec"))]
    ((_t, a), (t, x)), ok = mjn.decode_json(buf, start, end, np.zeros(start.size, np.uint64),
                                            lambda doc: plans)
    for k in np.flatnonzero(ok):
        doc = json.loads(texts[k])
        assert a.view(np.uint64)[k] == np.float64(float(doc["v"][0])).view(np.uint64)
        assert x.view(np.uint64)[k] == np.float64(float(doc["v"][1]["x"])).view(np.uint64)
        assert t[k] == doc["h"]["sec"] * 10**9
    return ok


def test_tokens_past_the_wide_window_are_read_by_the_walk():
    """Tokens longer than the wide window (71 and 72 bytes) in a block: read by _columns
    (no message left to the automaton or the stock decoder), json.loads's values."""
    texts, on = _texts(np.random.default_rng(43), 60, long=True)
    buf, start, end = _tokens(texts)
    literals, _doc = mjn._template(texts[0])
    assert mjn._columns(buf, start, end, literals)[0].tolist() == on
    assert _decode_checked(texts, buf, start, end).tolist() == on


def test_an_invalid_token_leaves_the_block_to_the_automaton():
    """A token that is not a JSON number in a block: the automaton decides message by
    message, leaving that message and those with a token past MAX_NUMBER to the stock
    decoder."""
    texts, on = _texts(np.random.default_rng(43), 60, long=True)
    assert on[21]
    texts[21] = texts[21].replace(b'"sec":', b'"sec":0')  # a leading zero
    on[21] = False
    buf, start, end = _tokens(texts)
    literals, _doc = mjn._template(texts[0])
    assert mjn._columns(buf, start, end, literals) is None
    ok = _decode_checked(texts, buf, start, end)
    long = [LONG.encode() in t or b"9" * 70 in t for t in texts]
    assert any(long) and any(b"9" * 50 in t for t in texts)
    assert ok.tolist() == [o and not g for o, g in zip(on, long, strict=True)]


def test_crafted_joined_texts_are_not_one_message():
    """Two JSON texts in one message, or one text split over two messages, keep the
    element count of a joined array but are not the template: left to the stock
    decoder."""
    texts = [b'{"a":1}', b'{"a":1},{"a":2}', b'{"a":[{"a":1}', b'{"a":2}]}', b'{"a":3}']
    buf, start, end = _tokens(texts)
    plans = [(("a",), None)]
    (got,), ok = mjn.decode_json(buf, start, end, np.arange(5, dtype=np.uint64),
                                 lambda doc: plans)
    assert ok.tolist() == [True, False, False, False, True]
    assert got[1][[0, 4]].tolist() == [1.0, 3.0]


def test_a_buffer_view_and_a_copy_read_alike():
    """A message range near the end of the buffer (read from a zero-padded copy) and one
    with room after it (read in place, also from a non-contiguous view) agree."""
    texts = [f'{{"x":{k * 0.1!r},"n":{k}}}'.encode() for k in range(50)]
    buf, start, end = _tokens(texts, b"#" * 200)
    literals, _ = mjn._template(texts[0])
    base = mjn._columns(buf, start, end, literals)
    tight = mjn._columns(buf[:int(end[-1])], start, end, literals)
    strided = np.repeat(buf, 2)[::2]
    view = mjn._columns(strided, start, end, literals)
    for ok, cols in (tight, view):
        assert ok.all() and np.array_equal(ok, base[0])
        for a, b in zip(cols, base[1], strict=True):
            assert a.dtype == b.dtype and np.array_equal(a.view(np.uint64), b.view(np.uint64))
    assert np.array_equal(base[1][0], [k * 0.1 for k in range(50)])
    assert base[1][1].dtype == np.int64 and base[1][1].tolist() == list(range(50))
