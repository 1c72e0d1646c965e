"""Vectorised decoding of JSON messages that share one layout, with numpy alone.

The decoder for files with fewer than :data:`cubli_sysid.io.mcap_decode.JSON_COMPILED_MIN` JSON
messages (below that, loading numba for :mod:`cubli_sysid.io.mcap_json` costs more than
its compiled pass saves), and the reference the compiled one is tested against (same
interface, same values).

A channel's messages from one writer differ only in their numbers: the first message is
the template, parsed by :func:`json.loads` with hooks that number its number tokens in text
order, and the other messages are checked, all at once with numpy, to be the template's
text with other numbers in their place (:func:`_walk`, a token at a time): every literal
stretch between numbers equal to the template's byte for byte (compared in 8-byte words),
each number token the run of the bytes ``0-9 + - . e E`` after a literal, found in a
window of bytes gathered per message. Each token column is then parsed by one
``orjson.loads`` of the tokens joined as a JSON array (:func:`json.loads` where orjson
refuses a number past the double range): a JSON parser's grammar check of every token
(none holds a separator, so each is one JSON value, and of these bytes only a number) and
json.loads's values (integers exact, the rest correctly rounded; ``float`` of them as the
stock path). Such a message is valid JSON with the template's structure, so a wanted field
is the same number token in every message. Where a token is not a JSON number or out of
range, the block is checked message by message instead
(:func:`_matches`, a small automaton over the number bytes). Messages that do not follow
the template are left to the stock decoder (see :func:`decode_json`).
"""

from __future__ import annotations

import codecs
import functools
import json
import re
from array import array
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import orjson

from cubli_sysid.io.channels import get_field
from cubli_sysid.io.mcap_cdr import Unsupported

#: Bytes looked at for the end of a number token [bytes]: first the narrow window (a token
#: of up to 25 bytes, which every double's shortest text is), for a longer token the wide
#: one (up to 65 bytes: the window holds the byte after the token); the end of a token
#: longer still is searched for up to the message end.
RUN_WIDTHS = (26, 66)
#: Longest number token read by the automaton of :func:`_matches` [bytes] (the wide
#: window's; longer ones: the stock decoder).
MAX_NUMBER = RUN_WIDTHS[1] - 1
#: Largest message handled as a template [bytes].
MAX_TEMPLATE = 1 << 16
#: Longest integer token read into int64 without a range check [bytes, sign included].
MAX_INT_DIGITS = 18

_NUMCHARS = np.zeros(256, dtype=bool)
_NUMCHARS[list(b"0123456789+-.eE")] = True
#: ``bytes.translate`` table: 1 for the bytes that end a number token, 0 for number bytes.
_STOPS = bytes((~_NUMCHARS).astype(np.uint8))
#: A byte that ends a number token.
_STOP_RE = re.compile(rb"[^0-9+\-.eE]")


class _Num:
    """A number token of the template: its index in text order and whether it is an int."""

    __slots__ = ("index", "is_int")

    def __init__(self, index: int, is_int: bool) -> None:
        self.index, self.is_int = index, is_int


def _dfa() -> np.ndarray:
    """Transitions of the JSON number grammar: states 0 start, 1 '-', 2 leading 0, 3 int
    digits, 4 '.', 5 fraction digits, 6 'e', 7 exponent sign, 8 exponent digits, 9 dead."""
    t = np.full((10, 256), 9, dtype=np.int8)
    digits, nz = list(b"0123456789"), list(b"123456789")
    t[0, ord("-")], t[0, ord("0")], t[0, nz] = 1, 2, 3
    t[1, ord("0")], t[1, nz] = 2, 3
    for s in (2, 3):
        t[s, ord(".")] = 4
        t[s, [ord("e"), ord("E")]] = 6
    t[3, digits] = 3
    t[4, digits] = 5
    t[5, digits] = 5
    t[5, [ord("e"), ord("E")]] = 6
    t[6, [ord("+"), ord("-")]] = 7
    t[6, digits] = t[7, digits] = 8
    t[8, digits] = 8
    return t


_DFA_FLAT = _dfa().astype(np.int16).reshape(-1)
#: 1 for the accepting states of an integer, 2 of a float, else 0.
_FINAL = np.array([0, 0, 1, 1, 0, 2, 0, 0, 2, 0], dtype=np.int8)


def _template(text: bytes) -> tuple[tuple[bytes, ...], Any]:
    """Literal stretches around the number tokens (outside strings) of the template, and
    its document with :class:`_Num` markers in place of the numbers.

    Raises Unsupported for a text with a zero byte or a UTF-16 byte order mark: one that
    :func:`json.loads` reads as UTF-16 or UTF-32 (every such JSON text has a zero byte, no
    UTF-8 one has), which this byte-wise scan cannot. A message that matches a template's
    literals has no zero byte either, so json.loads reads it as UTF-8 too."""
    if b"\0" in text or text.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        raise Unsupported("template not UTF-8 (a zero byte or a UTF-16 byte order mark)")
    literals, cur, i, n = [], bytearray(), 0, len(text)
    in_str = False
    while i < n:
        c = text[i]
        if in_str:
            cur.append(c)
            if c == 0x5C and i + 1 < n:  # backslash: the next byte is escaped
                cur.append(text[i + 1])
                i += 1
            elif c == 0x22:
                in_str = False
        elif c == 0x22:
            in_str = True
            cur.append(c)
        elif c == 0x2D or 0x30 <= c <= 0x39:
            literals.append(bytes(cur))
            cur = bytearray()
            while i < n and _NUMCHARS[text[i]]:
                i += 1
            continue
        else:
            cur.append(c)
        i += 1
    literals.append(bytes(cur))
    count = iter(range(len(literals)))
    doc = json.loads(text, parse_int=lambda s: _Num(next(count), True),
                     parse_float=lambda s: _Num(next(count), False))
    if next(count, None) != len(literals) - 1:
        raise Unsupported("number tokens of the template not all seen")
    return tuple(literals), doc


def _matches(buf: np.ndarray, start: np.ndarray, end: np.ndarray, literals: list[bytes]
             ) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """Which messages follow the template; the start and length of every number token;
    whether each token is an integer."""
    n = start.size
    ok = np.ones(n, dtype=bool)
    pos = start.copy()
    tokens, is_int = [], []
    width = np.arange(MAX_NUMBER + 1)  # a token and the byte after it
    for j, lit in enumerate(literals):
        if lit:
            m = len(lit)
            fits = pos + m <= end
            ok &= fits
            at = np.where(fits, pos, start)[:, None] + np.arange(m)
            at = np.minimum(at, buf.size - 1)
            ok &= np.all(buf[at] == np.frombuffer(lit, np.uint8), axis=1)
            pos = pos + m
        if j == len(literals) - 1:
            break
        at = np.minimum(pos[:, None] + width, buf.size - 1)
        b = buf[at]
        num = _NUMCHARS[b] & (at < end[:, None])
        length = np.where(num.all(axis=1), MAX_NUMBER + 1, np.argmin(num, axis=1))
        ok &= (length > 0) & (length <= MAX_NUMBER)
        state = np.zeros(n, dtype=np.int16)
        for k in range(int(length.max(initial=0))):  # the number automaton, column by column
            nxt = _DFA_FLAT[state * 256 + b[:, k]]
            state = np.where(k < length, nxt, state)
        final = _FINAL[state]
        ok &= final > 0
        tokens.append((pos.copy(), length))
        is_int.append(final == 1)
        pos = pos + length
    ok &= pos == end
    return ok, tokens, np.array(is_int)


def _windows(seg: np.ndarray, width: int) -> np.ndarray:
    """The ``width`` bytes from every offset of ``seg`` as one void item each (a view:
    a gather of them copies ``width`` bytes per offset)."""
    return np.ndarray((seg.size - width + 1,), f"V{width}", seg, 0, (1,))


def _padded(buf: np.ndarray, start: np.ndarray, end: np.ndarray, pad: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``buf`` and the message ranges, with at least ``pad`` readable bytes past every
    message end: ``buf`` itself, or a zero-padded copy of the messages' span."""
    s, e = start.astype(np.int64), end.astype(np.int64)
    hi = int(e.max())
    if hi + pad <= buf.size and buf.flags.c_contiguous:
        return buf, s, e
    lo = int(s.min())
    seg = np.empty(hi - lo + pad, np.uint8)
    seg[:hi - lo] = buf[lo:hi]
    seg[hi - lo:] = 0
    return seg, s - lo, e - lo


@functools.lru_cache(maxsize=64)
def _literal_words(literals: tuple[bytes, ...]) -> tuple[tuple[int, np.ndarray, np.ndarray],
                                                         ...]:
    """Each literal as little-endian 8-byte words (zero-padded) with the mask of the bytes
    each holds, and its padded length."""
    out = []
    for x in literals:
        m8 = -(-len(x) // 8) * 8
        out.append((m8, np.frombuffer(x.ljust(m8, b"\0"), "<u8"),
                    np.frombuffer((b"\xff" * len(x)).ljust(m8, b"\0"), "<u8")))
    return tuple(out)


def _run(seg: np.ndarray, pos: np.ndarray, e: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Length of the run of number bytes at each ``pos``, ended by the message end ``e``
    (0: no run): in the narrow window, where a run of a message still ``ok`` does not end
    there in the wide one (:data:`RUN_WIDTHS`), and past that by a search of the bytes up
    to ``e``, message by message (``seg`` contiguous)."""
    n, (w1, w2) = pos.size, RUN_WIDTHS
    stop = np.frombuffer(_windows(seg, w1)[pos].tobytes().translate(_STOPS), np.bool_)
    stop = stop.reshape(n, w1)
    length = np.minimum(stop.argmax(axis=1), e - pos)
    zero = length == 0  # no run, or no end in the window
    if not zero.any() or not np.any(zero & ok & ~stop[:, 0]):
        return length
    stop = np.frombuffer(_windows(seg, w2)[pos].tobytes().translate(_STOPS), np.bool_)
    stop = stop.reshape(n, w2)
    first = stop.argmax(axis=1)
    found = stop[np.arange(n), first]
    length = np.minimum(np.where(found, first, w2), e - pos)
    for i in np.flatnonzero(ok & ~found & (e - pos > w2)).tolist():  # past the wide window
        a, b = int(pos[i]), int(e[i])
        m = _STOP_RE.search(seg, a + w2, b)
        length[i] = (m.start() if m else b) - a
    return length


def _walk(seg: np.ndarray, s: np.ndarray, e: np.ndarray, literals: Sequence[bytes]
          ) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Which messages ``seg[s:e]`` are the template's literals with runs of number bytes
    between them, and the start and length of each run (the number tokens, :func:`_run`);
    all messages at once, a token at a time.

    ``seg`` must have the longest literal and the wide window readable past every message
    end: a position past ``e`` (a literal that overran the message) makes the next token's
    length negative, which puts the position back at ``e`` and marks the message off the
    template (the last literal: the position is not ``e``)."""
    n, k = s.size, len(literals) - 1
    ok = np.ones(n, dtype=bool)
    diff = np.zeros(n, np.uint64)  # the literals' differing bits, OR-ed
    tokens, pos = [], s
    for j, (lit, (m8, words, masks)) in enumerate(zip(literals, _literal_words(
            tuple(literals)), strict=True)):
        if lit:
            x = (_windows(seg, m8)[pos].view("<u8").reshape(n, m8 // 8) ^ words) & masks
            for c in range(m8 // 8):
                diff |= x[:, c]
            pos = pos + len(lit)
        if j == k:
            break
        length = _run(seg, pos, e, ok)
        ok &= length > 0
        tokens.append((pos, length))
        pos = pos + length
    return ok & (pos == e) & (diff == 0), tokens


def _array_text(seg: np.ndarray, p: np.ndarray, length: np.ndarray, w: int) -> bytes:
    """The tokens ``seg[p:p + length]`` (``seg`` readable ``w`` bytes from each ``p``;
    ``w`` = the longest token + 1) as the text of a JSON array: ``[``, each token and a
    comma (the last one a space), ``]``; up to the wide window's tokens as rows of ``w``
    bytes (one gather of ``w``-byte items, spaces after each token), longer ones end to
    end (one gather of their bytes)."""
    n = p.size
    if w <= RUN_WIDTHS[1]:
        text = np.empty(n * w + 2, np.uint8)  # "[" rows "]": each row a token, spaces, ","
        text[1:-1].view(f"V{w}")[...] = _windows(seg, w)[p]
        rows = text[1:-1].reshape(n, w)
        np.copyto(rows, 32, where=np.arange(w) >= length[:, None])
        rows[:, -1] = 44
    else:
        step = length + 1  # a token and its comma
        first = np.cumsum(step) - step + 1  # where each token starts in the text
        text = np.empty(int(step.sum()) + 2, np.uint8)
        text[1:-1] = seg[np.repeat(p - first, step) + np.arange(1, text.size - 1)]
        text[first + length] = 44
    text[0], text[-2], text[-1] = 91, 32, 93
    return text.tobytes()


def _token_values(seg: np.ndarray, p: np.ndarray, length: np.ndarray, is_int: bool
                  ) -> np.ndarray | None:
    """The number tokens ``seg[p:p + length]`` parsed as one JSON array by
    ``orjson.loads`` (:func:`json.loads` where orjson refuses one), so parsed by a JSON
    parser (its grammar check) to json.loads's values: int64 if ``is_int`` (the template's
    token is an integer) and every token an integer in int64, else float64 (``float`` of
    each). None if one is not a JSON number or past the double range."""
    n = p.size
    if not n:
        return np.zeros(0, np.int64 if is_int else np.float64)
    w = int(length.max()) + 1
    tb = _array_text(seg, p, length, w)
    try:
        vals = orjson.loads(tb)
    except orjson.JSONDecodeError:  # e.g. 1E400, which orjson refuses and json gives as inf
        try:
            vals = json.loads(tb)
        except (ValueError, RecursionError):
            return None
    if len(vals) != n:
        return None
    try:
        if is_int and w <= MAX_INT_DIGITS + 1 and not any(c in tb for c in (b".", b"e", b"E")):
            return np.fromiter(vals, np.int64, n)  # integers of up to 18 digits
        if is_int:
            return np.frombuffer(array("q", vals), np.int64)  # floats: TypeError
    except (TypeError, OverflowError):
        pass
    try:
        return np.fromiter(vals, np.float64, n)  # float(v): ints correctly rounded
    except (TypeError, OverflowError):
        return None


def _columns(buf: np.ndarray, start: np.ndarray, end: np.ndarray, literals: Sequence[bytes]
             ) -> tuple[np.ndarray, list[np.ndarray]] | None:
    """Which messages follow the template (the first message), and every number token's
    value per message (0 where a message does not follow): :func:`_walk`, then each
    token column parsed by :func:`_token_values` (a JSON parser's grammar check and
    json.loads's values). None if a token is not a JSON number or out of range (then
    :func:`_matches` decides message by message)."""
    pad = max(len(x) for x in literals) + RUN_WIDTHS[1] + 16
    seg, s, e = _padded(buf, start, end, pad)
    ok, tokens = _walk(seg, s, e, literals)
    n = ok.size
    sel = np.flatnonzero(ok)
    cols = []
    for p, length in tokens:
        first = seg[p[0]:p[0] + max(int(length[0]), 0)].tobytes()  # the template's token
        is_int = bool(ok[0]) and not any(c in first for c in (b".", b"e", b"E"))
        vals = _token_values(seg, p[sel], length[sel], is_int) if sel.size < n else \
            _token_values(seg, p, length, is_int)
        if vals is None:
            return None
        if sel.size < n:
            col = np.zeros(n, vals.dtype)
            col[sel] = vals
            vals = col
        cols.append(vals)
    return ok, cols


def _from_columns(doc: Any, plans: Sequence[tuple], log_time: np.ndarray, ok: np.ndarray,
                  cols: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The plans' ``(t_ns, values)`` from the token columns of :func:`_columns`, as
    :func:`decode_json` computes them from the token texts."""
    out = []
    for fpath, spath in plans:
        target = _marker(doc, fpath, "field")
        v = cols[target.index].astype(np.float64)  # float(value): ints exactly rounded
        if spath is None:
            out.append((log_time.astype(np.int64), v))
            continue
        st = _marker(doc, spath, "stamp field", number=False)
        if isinstance(st, _Num):
            with np.errstate(over="ignore", invalid="ignore"):  # past range: inf, refused
                tv = cols[st.index].astype(np.float64) * 1e9
            if not np.all(np.abs(tv[ok]) < 9.2e18):
                raise Unsupported("stamp out of range")
            out.append((np.rint(np.where(ok, tv, 0.0)).astype(np.int64), v))
            continue
        parts = _sec_nanosec(st)
        if not all(cols[p.index].dtype == np.int64 for p in parts):
            raise Unsupported("an integer field is not an integer in every message")
        sec, ns = (np.where(ok, cols[p.index], 0) for p in parts)
        if not np.all(np.abs(sec.astype(np.float64) * 1e9 + ns) < 9.2e18):
            raise Unsupported("stamp out of range")
        out.append((sec * 1_000_000_000 + ns, v))
    return out


def _marker(doc: Any, path: tuple, what: str, number: bool = True) -> Any:
    try:
        got = get_field(doc, path)
    except KeyError:
        raise Unsupported(f"{what} not in the template") from None
    if number and not isinstance(got, _Num):
        raise Unsupported(f"{what} is not a number")
    return got


def _sec_nanosec(st: Any) -> tuple:
    """The sec and nanosec (or nsec) markers of a stamp record of the template."""
    for key in ("nanosec", "nsec"):
        try:
            parts = (get_field(st, ("sec",)), get_field(st, (key,)))
        except KeyError:
            continue
        if all(isinstance(p, _Num) and p.is_int for p in parts):
            return parts
        break
    raise Unsupported("stamp record without integer sec/nanosec")


def _numbers(buf: np.ndarray, tok: tuple[np.ndarray, np.ndarray], as_int: bool
             ) -> np.ndarray:
    pos, length = tok
    w = int(length.max(initial=1))
    at = np.minimum(pos[:, None] + np.arange(w), buf.size - 1)
    raw = np.where(np.arange(w) < length[:, None], buf[at], 0).astype(np.uint8)
    text = np.ascontiguousarray(raw).view(f"S{w}").reshape(-1)
    try:
        if as_int:
            return text.astype(np.int64)
        return text.astype(np.float64)
    except (ValueError, OverflowError):
        raise Unsupported("number outside int64 or not convertible") from None


def _stamp(buf: np.ndarray, doc: Any, spath: tuple, tokens: list, is_int: np.ndarray,
           ok: np.ndarray) -> np.ndarray:
    """Integer ns of a stamp, as :func:`cubli_sysid.io.channels.stamp_nanoseconds`."""
    try:
        st = get_field(doc, spath)
    except KeyError:
        raise Unsupported("stamp field not in the template") from None
    if isinstance(st, _Num):
        with np.errstate(over="ignore", invalid="ignore"):  # past range: inf, refused
            v = _value(buf, st, tokens, is_int, ok) * 1e9
        if not np.all(np.abs(v[ok]) < 9.2e18):
            raise Unsupported("stamp out of range")
        return np.rint(np.where(ok, v, 0.0)).astype(np.int64)
    parts = None
    for key in ("nanosec", "nsec"):
        try:
            parts = (get_field(st, ("sec",)), get_field(st, (key,)))
            break
        except KeyError:
            continue
    if parts is None or not all(isinstance(p, _Num) and p.is_int for p in parts):
        raise Unsupported("stamp record without integer sec/nanosec")
    sec, ns = (_ints(buf, p, tokens, is_int, ok) for p in parts)
    if not np.all(np.abs(sec.astype(np.float64) * 1e9 + ns) < 9.2e18):
        raise Unsupported("stamp out of range")
    return sec * 1_000_000_000 + ns


def _ints(buf, marker: _Num, tokens, is_int, ok) -> np.ndarray:  # noqa: ANN001
    if not np.all(is_int[marker.index][ok]):
        raise Unsupported("an integer field is not an integer in every message")
    return np.where(ok, _numbers(buf, tokens[marker.index], True), 0)


def _value(buf, marker: _Num, tokens, is_int, ok) -> np.ndarray:  # noqa: ANN001
    """float(value) as the stock path computes it (ints through int64)."""
    j = marker.index
    # integers of up to 18 digits through int64 (json's int, then float: -0 is +0.0);
    # longer ones are correctly rounded from their text either way
    ints = is_int[j] & (tokens[j][1] <= 18)
    out = np.zeros(ok.size)
    if np.any(ints & ok):
        sel = ints & ok
        out[sel] = _numbers(buf, (tokens[j][0][sel], tokens[j][1][sel]), True).astype(float)
    if np.any(~ints & ok):
        sel = ~ints & ok
        out[sel] = _numbers(buf, (tokens[j][0][sel], tokens[j][1][sel]), False)
    return out


def first_template(buf: np.ndarray, start: np.ndarray, end: np.ndarray) -> tuple:
    """:func:`_template` of the first message (``buf[start[0]:end[0]]``): its literals
    and document. Raises Unsupported if there is no message, it is longer than
    :data:`MAX_TEMPLATE` or it cannot serve as a template."""
    if start.size == 0 or end[0] - start[0] > MAX_TEMPLATE:
        raise Unsupported("no template")
    try:
        return _template(bytes(buf[start[0]:end[0]]))
    except (ValueError, RecursionError):
        raise Unsupported("template is not JSON") from None


def decode_json(buf: np.ndarray, start: np.ndarray, end: np.ndarray, log_time: np.ndarray,
                plans_for: Callable[[Any], Sequence[tuple]]
                ) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """``(t_ns, values)`` per plan for the messages that follow the first one's layout.

    ``plans_for(template document)`` gives the plans: ``(field path, stamp path or None for
    the log time)``. Returns the results and the mask of the messages they hold (the
    others are the stock decoder's). Raises Unsupported if the first message cannot serve
    as a template or a field is not a number in it.
    """
    literals, doc = first_template(buf, start, end)
    got = _columns(buf, start, end, literals)
    if got is not None:
        return _from_columns(doc, plans_for(doc), log_time, *got), got[0]
    ok, tokens, is_int = _matches(buf, start, end, literals)
    out = []
    for fpath, spath in plans_for(doc):
        try:
            target = get_field(doc, fpath)
        except KeyError:
            raise Unsupported("field not in the template") from None
        if not isinstance(target, _Num):
            raise Unsupported("field is not a number")
        v = _value(buf, target, tokens, is_int, ok)
        t = log_time.astype(np.int64) if spath is None else _stamp(buf, doc, spath, tokens,
                                                                   is_int, ok)
        out.append((t, v))
    return out, ok
