"""Vectorised decoding of JSON messages that share one layout (a logger's messages).

A channel's messages from one writer differ only in their numbers: the first message is
the template, parsed by :func:`json.loads` with hooks that number its number tokens in text
order. One compiled pass (numba, :func:`_walk`) then checks every message against it:
each literal stretch between numbers equal to the template's byte for byte (compared in
8-byte words), and each number token -- the run of the bytes ``0-9 + - . e E`` after a
literal -- one JSON number (:func:`_number`, the grammar of RFC 8259). Such a message is
the template's text with other JSON numbers in their places: valid JSON with the
template's structure, so a wanted field is the same token in every message.

Values are :func:`json.loads`'s bit for bit. An integer token of up to 18 digits is read
exactly in the pass; ``float`` of it rounds as Python's ``float(int)`` (both are the
correctly rounded int64 to double conversion). The other tokens of the wanted fields
(decimal numbers, longer integers) are copied out in the pass, joined by commas and
converted by one ``orjson.loads`` per block: yyjson's correctly rounded conversion, so the
same doubles as the ``float(text)`` that :func:`json.loads` uses. Where orjson refuses one
(a number past the double range, which :func:`json.loads` gives as inf) that block's
tokens are converted by :func:`json.loads`. A message that does not follow the template
(another layout, an invalid number, a stamp part that is not an integer of up to 18 digits,
|sec| >= 9e9 or |nanosec| >= 1e17, a stamp in seconds past 9.2e9) is left to the stock
decoder (see :func:`decode_json`).

The compiled pass is cached on disk by numba; loading numba and it costs about 0.5 s of
CPU once per process (part of it scipy.linalg, which numba imports).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Sequence
from typing import Any

import numba
import numpy as np
import orjson

from cubli_sysid.io.mcap_cdr import Unsupported
from cubli_sysid.io.mcap_json_numpy import (  # the numba-free reference's pieces
    _NUMCHARS,
    _marker,
    _Num,
    _sec_nanosec,
    first_template,
)

#: Longest integer token read in the compiled pass [digits] (|value| < 1e18 < 2**63).
MAX_INT_DIGITS = 18


@numba.njit(cache=True, inline="always")
def _at(buf, q):  # noqa: ANN001, ANN202
    """``buf[q]`` for ``q >= 0`` (an unsigned index: no negative-index wrap-around code)."""
    return buf[np.uint64(q)]


@numba.njit(cache=True, inline="always")
def _load8(buf, q):  # noqa: ANN001, ANN202
    """The 8 bytes at ``buf[q]`` as a little-endian uint64 (compiled to one load)."""
    v = np.uint64(0)
    for r in range(8):
        v |= np.uint64(_at(buf, q + r)) << np.uint64(8 * r)
    return v


@numba.njit(cache=True, inline="always")
def _store8(out, q, v):  # noqa: ANN001, ANN202
    """Store the uint64 ``v`` little-endian at ``out[q:q + 8]`` (compiled to one store)."""
    for r in range(8):
        out[np.uint64(q + r)] = np.uint8((v >> np.uint64(8 * r)) & np.uint64(255))


@numba.njit(cache=True, inline="always")
def _digits(buf, q, e):  # noqa: ANN001, ANN202
    """The end of the run of digits at ``buf[q:e]``."""
    while q < e and 48 <= _at(buf, q) <= 57:
        q += 1
    return q


@numba.njit(cache=True, inline="always")
def _number(buf, p, e, numchar):  # noqa: ANN001, ANN202
    """The end of the JSON number token at ``buf[p:e]`` (-1 if the run of number bytes
    there is not one: ``-? (0 | [1-9][0-9]*) (. [0-9]+)? ([eE] [+-]? [0-9]+)?``, then a
    byte that is not a number byte), whether it is an integer, and the value of its digits
    before any ``.`` or exponent (exact for up to 18 digits)."""
    q = p + 1 if p < e and _at(buf, p) == 45 else p
    v = 0
    if q < e and _at(buf, q) == 48:
        q += 1
    elif q < e and 49 <= _at(buf, q) <= 57:
        while q < e and 48 <= _at(buf, q) <= 57:
            v = v * 10 + (_at(buf, q) - 48)
            q += 1
    else:
        return -1, False, v
    isint = True
    if q < e and _at(buf, q) == 46:
        d = _digits(buf, q + 1, e)
        if d == q + 1:
            return -1, False, v
        q, isint = d, False
    if q < e and (_at(buf, q) | 32) == 101:  # e or E
        q += 1
        if q < e and (_at(buf, q) == 43 or _at(buf, q) == 45):
            q += 1
        d = _digits(buf, q, e)
        if d == q:
            return -1, False, v
        q, isint = d, False
    if q < e and numchar[_at(buf, q)]:  # more number bytes: the run is not one number
        return -1, False, v
    return q, isint, v


@numba.njit(cache=True, nogil=True)
def _walk(buf, start, end, lit, slot, ival, fidx, fbuf):  # noqa: ANN001, ANN202
    """Check each message ``buf[start[i]:end[i]]`` against the template and read the
    tokens with ``slot[j] >= 0``: integers of up to MAX_INT_DIGITS digits into
    ``ival[slot[j], i]`` (``fidx`` stays -1), the others appended to ``fbuf`` (which starts
    with ``[``), each followed by a comma, their index in ``fidx[slot[j], i]`` (-1 again if
    the message does not follow). ``lit`` is
    :func:`_literals` of the template. Returns the mask of the messages that follow, the number of
    tokens appended and the bytes of ``fbuf`` used."""
    text, off, words, masks, woff, numchar = lit
    n, k, size = start.size, off.size - 2, buf.size
    ok = np.zeros(n, np.bool_)
    nf, nb = 0, 1
    for i in range(n):
        p, e, nf0, nb0, good = start[i], end[i], nf, nb, True
        for j in range(k + 1):
            m, w0, w1 = off[j + 1] - off[j], woff[j], woff[j + 1]
            if p + m > e:
                good = False
            elif p + 8 * (w1 - w0) <= size:  # literal compared in 8-byte words
                for w in range(w0, w1):
                    if (_load8(buf, p + 8 * (w - w0)) ^ words[w]) & masks[w]:
                        good = False
                        break
            else:
                for q in range(m):
                    if _at(buf, p + q) != _at(text, off[j] + q):
                        good = False
                        break
            p += m
            if not good or j == k:
                break
            q, isint, v = _number(buf, p, e, numchar)
            if q < 0:
                good = False
                break
            col, sign = slot[j], int(_at(buf, p) == 45)
            if col >= 0 and isint and q - p - sign <= MAX_INT_DIGITS:
                ival[col, i] = -v if sign else v
            elif col >= 0:
                if q + 8 <= size:  # copied in 8-byte words (fbuf has 8 bytes spare)
                    for r in range(0, q - p, 8):
                        _store8(fbuf, nb + r, _load8(buf, p + r))
                else:
                    for r in range(p, q):
                        fbuf[np.uint64(nb + r - p)] = _at(buf, r)
                fbuf[np.uint64(nb + q - p)] = 44
                fidx[col, i] = nf
                nf, nb = nf + 1, nb + q - p + 1
            p = q
        if good and p == e:
            ok[i] = True
        else:
            nf, nb = nf0, nb0
            fidx[:, i] = -1
    return ok, nf, nb


@functools.lru_cache(maxsize=64)
def _literals(literals: tuple[bytes, ...]) -> tuple[np.ndarray, ...]:
    """The template's literals for :func:`_walk`: their bytes and offsets, as 8-byte words
    (little-endian, zero-padded) with the mask of the bytes each holds and the word
    offsets, and the table of number bytes."""
    words, masks, woff = [], [], [0]
    for x in literals:
        for w in range(0, len(x), 8):
            part = x[w:w + 8]
            words.append(int.from_bytes(part, "little"))
            masks.append((1 << (8 * len(part))) - 1)
        woff.append(len(words))
    off = np.concatenate([[0], np.cumsum([len(x) for x in literals])]).astype(np.int64)
    return (np.frombuffer(b"".join(literals) + b"\0", np.uint8), off,
            np.array(words + [0], np.uint64), np.array(masks + [0], np.uint64),
            np.array(woff, np.int64), _NUMCHARS)


def _tokens(buf: np.ndarray, start: np.ndarray, end: np.ndarray, literals: list[bytes],
            wanted: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_walk` over the messages: the mask of those that follow the template, the
    integer value (int64) and index among the parsed tokens (-1: the integer) of each
    wanted token (rows) per message, and the parsed tokens' values."""
    n, m = start.size, len(wanted)
    slot = np.full(len(literals) - 1, -1, np.int64)
    slot[wanted] = np.arange(m)
    ival, fidx = np.zeros((m, n), np.int64), np.full((m, n), -1, np.int64)
    fbuf = np.empty(int((end - start).sum()) + n + 10, np.uint8)
    fbuf[0] = ord("[")
    ok, nf, nb = _walk(buf, start, end, _literals(tuple(literals)), slot, ival, fidx, fbuf)
    return ok, ival, fidx, _decimals(fbuf, nf, nb)


def _decimals(fbuf: np.ndarray, nf: int, nb: int) -> np.ndarray:
    """``float`` of the ``nf`` number tokens of ``fbuf`` (``[`` and comma-separated), bit
    for bit that of :func:`json.loads`'s values."""
    if nf == 0:
        return np.zeros(0)
    fbuf[nb - 1] = ord("]")
    text = fbuf[:nb].tobytes()
    try:
        vals = orjson.loads(text)
    except orjson.JSONDecodeError:  # e.g. 1E400, which orjson refuses and json gives as inf
        vals = json.loads(text)
    try:
        out = np.array(vals, dtype=np.float64)  # float(v): long integers correctly rounded
    except OverflowError:  # an integer past the double range: the stock decoder's error
        raise Unsupported("integer past the double range") from None
    if out.shape != (nf,):
        raise Unsupported("decimal tokens not read one for one")
    return out


def _column(c: int, ival: np.ndarray, fidx: np.ndarray, floats: np.ndarray) -> np.ndarray:
    """``float(value)`` of wanted token ``c`` as the stock path computes it."""
    v = ival[c].astype(np.float64)
    parsed = fidx[c] >= 0
    v[parsed] = floats[fidx[c][parsed]]
    return v


def _stamp_marks(doc: Any, spath: tuple | None) -> tuple:
    """The stamp of a plan in the template: ``()`` for the log time, ``(number,)`` for
    seconds, ``(sec, nanosec)`` for a stamp record."""
    if spath is None:
        return ()
    st = _marker(doc, spath, "stamp field", number=False)
    return (st,) if isinstance(st, _Num) else _sec_nanosec(st)


def _stamps(marks: tuple, log_time: np.ndarray, ok: np.ndarray, col: dict, ival: np.ndarray,
            fidx: np.ndarray, floats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer ns of a stamp, as :func:`cubli_sysid.io.channels.stamp_nanoseconds`, and
    the mask of the messages whose stamp is read here (the others: the stock decoder)."""
    if not marks:
        return log_time.astype(np.int64), ok
    if len(marks) == 1:
        with np.errstate(over="ignore", invalid="ignore"):  # past range: inf, not ok
            tv = _column(col[marks[0].index], ival, fidx, floats) * 1e9
        ok = ok & (np.abs(tv) < 9.2e18)
        return np.rint(np.where(ok, tv, 0.0)).astype(np.int64), ok
    sec, ns = (col[m.index] for m in marks)
    # integers in this message, small enough for sec * 10**9 + ns to be exact in int64
    ok = ok & (fidx[sec] < 0) & (fidx[ns] < 0) & (np.abs(ival[sec]) < 9 * 10**9) \
        & (np.abs(ival[ns]) < 10**17)
    return ival[sec] * 1_000_000_000 + ival[ns], ok


def decode_json(buf: np.ndarray, start: np.ndarray, end: np.ndarray, log_time: np.ndarray,
                plans_for: Callable[[Any], Sequence[tuple]]
                ) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """``(t_ns, values)`` per plan for the messages that follow the first one's layout.

    ``plans_for(template document)`` gives the plans: ``(field path, stamp path or None for
    the log time)``. Returns the results and the mask of the messages they hold (the
    others are the stock decoder's). Raises Unsupported if the first message cannot serve
    as a template, a field is not a number in it, or no message follows it.
    """
    literals, doc = first_template(buf, start, end)
    marks = [(_marker(doc, fpath, "field"), _stamp_marks(doc, spath))
             for fpath, spath in plans_for(doc)]
    wanted = sorted({m.index for f, st in marks for m in (f, *st)})
    col = {t: c for c, t in enumerate(wanted)}
    start, end = start.astype(np.int64, copy=False), end.astype(np.int64, copy=False)
    ok, ival, fidx, floats = _tokens(buf, start, end, literals, wanted)
    out = []
    for field, st in marks:
        t, ok = _stamps(st, log_time, ok, col, ival, fidx, floats)
        out.append((t, _column(col[field.index], ival, fidx, floats)))
    if not ok.any():
        raise Unsupported("no message follows the template")
    return out, ok
