"""Vectorised decoding of JSON messages that share one layout, with numpy alone.

The reference implementation of :mod:`cubli_sysid.io.mcap_json` (same interface, same
values), and the path for files with few JSON messages, where loading numba would cost
more than the compiled pass saves (see :data:`cubli_sysid.io.mcap_decode.JSON_COMPILED_MIN`).

A channel's messages from one writer differ only in their numbers: the first message is
the template, parsed by :func:`json.loads` with hooks that number its number tokens in text
order, and the other messages are checked, all at once with numpy, to be the template's
text with other numbers in their place: every literal stretch between numbers equal to the
template's, byte for byte, and every number a valid JSON number (a small automaton over
the number bytes). Such a message is valid JSON with the template's structure, so the
wanted field is the same number token in every message; it is converted from its text as
:func:`json.loads` would (integers through int64, then float; the rest by the correctly
rounded decimal conversion). Messages that do not follow the template are left to the
stock decoder (see :func:`decode_json`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cubli_sysid.io.channels import get_field
from cubli_sysid.io.mcap_cdr import Unsupported
from cubli_sysid.io.mcap_records import gather

#: Longest number token read [bytes] (longer ones: the stock decoder).
MAX_NUMBER = 40
#: Largest message handled as a template [bytes].
MAX_TEMPLATE = 1 << 16

_NUMCHARS = np.zeros(256, dtype=bool)
_NUMCHARS[list(b"0123456789+-.eE")] = True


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


def _template(text: bytes) -> tuple[list[bytes], Any]:
    """Literal stretches around the number tokens (outside strings) of the template, and
    its document with :class:`_Num` markers in place of the numbers."""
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
    return literals, doc


def _matches(buf: np.ndarray, start: np.ndarray, end: np.ndarray, literals: list[bytes]
             ) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """Which messages follow the template; the start and length of every number token;
    whether each token is an integer."""
    n = start.size
    ok = np.ones(n, dtype=bool)
    pos = start.copy()
    tokens, is_int = [], []
    width = np.arange(MAX_NUMBER)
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
        length = np.where(num.all(axis=1), MAX_NUMBER, np.argmin(num, axis=1))
        ok &= (length > 0) & (length < MAX_NUMBER)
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


def _literal_at(seg: np.ndarray, pos: np.ndarray, lit: bytes) -> np.ndarray:
    """Whether ``lit`` is at ``pos`` of ``seg`` (zero-padded past every ``pos``), compared
    in 8-byte words."""
    m = len(lit)
    words = np.frombuffer(lit + b"\0" * (-m % 8), "<u8")
    ok = np.ones(pos.size, dtype=bool)
    for i, w in enumerate(words.tolist()):
        v = gather(seg, pos + 8 * i, "<u8")
        rest = m - 8 * i
        if rest < 8:
            v = v & np.uint64((1 << (8 * rest)) - 1)
        ok &= v == np.uint64(w)
    return ok


def _columns(buf: np.ndarray, start: np.ndarray, end: np.ndarray, literals: list[bytes]
             ) -> tuple[np.ndarray, list[np.ndarray]] | None:
    """Which messages follow the template, and every number token's value per message
    (int64 if all are integers, else float64; 0 where a message does not follow): the
    literals compared in words, each token the run of number bytes after them, and all
    tokens of a column parsed by one :func:`json.loads` of them joined as an array (the
    stock parser itself: its grammar check and its values). None if a token is not a
    JSON number or out of range (then :func:`_matches` decides message by message)."""
    pad = max(len(x) for x in literals) + 16
    size = end - start
    lo, hi = int(start.min()), int(end.max())
    if hi - lo > 2 * int(size.sum()):  # other channels' messages between: gather these
        e = np.cumsum(size)
        s = e - size
        seg = np.zeros(int(e[-1]) + pad, np.uint8)
        seg[:e[-1]] = buf[np.repeat(start - s, size) + np.arange(int(e[-1]))]
    else:
        seg = np.zeros(hi - lo + pad, np.uint8)
        seg[:hi - lo] = buf[lo:hi]
        s, e = start - lo, end - lo
    stops = np.flatnonzero(~_NUMCHARS[seg])  # the padding ends every run
    ok = np.ones(start.size, dtype=bool)
    pos, cols = s.copy(), []
    tokens = []
    for j, lit in enumerate(literals):
        if lit:
            ok &= pos + len(lit) <= e
            pos = np.where(ok, pos, s)  # (off the rails: read anywhere inside)
            ok &= _literal_at(seg, pos, lit)
            pos = pos + len(lit)
        if j == len(literals) - 1:
            break
        length = np.minimum(stops[np.searchsorted(stops, pos)], e) - pos
        ok &= length > 0
        tokens.append((pos, np.maximum(length, 0)))
        pos = pos + np.maximum(length, 0)
    ok &= pos == e
    for p, length in tokens:
        p, length = p[ok], length[ok]
        step = length + 1
        first = np.cumsum(step) - step
        text = seg[np.repeat(p - first, step) + np.arange(int(step.sum()))]
        text[first + length] = 0x2C  # ","
        try:
            vals = json.loads(b"[" + text[:-1].tobytes() + b"]")
            arr = np.array(vals)
            if arr.dtype not in (np.int64, np.float64):  # ints past int64: float(int)
                arr = np.array(vals, dtype=np.float64)
        except (ValueError, OverflowError, RecursionError, TypeError):
            return None
        vals = arr
        if vals.dtype not in (np.int64, np.float64) or vals.size != p.size:
            return None
        col = np.zeros(ok.size, vals.dtype)
        col[ok] = vals
        cols.append(col)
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


def decode_json(buf: np.ndarray, start: np.ndarray, end: np.ndarray, log_time: np.ndarray,
                plans_for: Callable[[Any], Sequence[tuple]]
                ) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """``(t_ns, values)`` per plan for the messages that follow the first one's layout.

    ``plans_for(template document)`` gives the plans: ``(field path, stamp path or None for
    the log time)``. Returns the results and the mask of the messages they hold (the
    others are the stock decoder's). Raises Unsupported if the first message cannot serve
    as a template or a field is not a number in it.
    """
    if start.size == 0 or end[0] - start[0] > MAX_TEMPLATE:
        raise Unsupported("no template")
    try:
        literals, doc = _template(bytes(buf[start[0]:end[0]]))
    except (ValueError, RecursionError):
        raise Unsupported("template is not JSON") from None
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
