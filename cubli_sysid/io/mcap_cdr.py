"""Vectorised decoding of ROS 2 CDR messages (docs/performance.md).

The stock decoder (:mod:`mcap_ros2`) builds a Python object for every message: about 50 000
messages/s. Here the CDR layout of every message of a channel in a block is walked *at once*
with numpy: one position array, one step per field of the ``ros2msg`` schema (alignment,
string and sequence lengths computed per message), so that variable-length strings and
sequences (``JointState``) cost no Python loop over messages. Values are gathered straight
from the (checked) decompressed bytes, in either byte order.

It gives the values of the stock decoder bit for bit (the same schema parser, the same
alignment rules: primitives aligned to their size relative to the byte after the 4-byte
encapsulation header; a sequence's elements aligned only when it is not empty). It raises
:class:`Unsupported` -- and the caller decodes those messages with the stock decoder, which
then gives its own values or error -- for anything outside what it verifies: parameter-list
CDR, ``wstring`` fields, field paths that do not lead to a number (bool and strings
included), indexes out of range, or any read past the end of a message. Every sequence
length is bounded by the bytes left in its message before anything is walked, so a hostile
length costs nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cubli_sysid.io.mcap_records import gather

PRIMITIVE_SIZES = {
    "bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2,
    "int32": 4, "uint32": 4, "float32": 4, "int64": 8, "uint64": 8, "float64": 8,
}
_DTYPES = {
    "byte": "u1", "char": "i1", "int8": "i1", "uint8": "u1", "int16": "i2",
    "uint16": "u2", "int32": "i4", "uint32": "u4", "float32": "f4", "int64": "i8",
    "uint64": "u8", "float64": "f8", "bool": "u1",
}
_INTEGER = {"byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
            "uint64"}

#: Stamps [ns] at or beyond this magnitude (float64 check, with margin) are left to the
#: stock path, which refuses stamps outside int64.
_INT64_LIMIT = 9.2e18


class Unsupported(Exception):
    """The vectorised decoder cannot vouch for these messages (use the stock decoder)."""


# --------------------------------------------------------------------------- CDR walker


# --------------------------------------------------------------------------- CDR walker


class _Batch:
    """Messages of one channel and byte order inside one buffer.

    ``origin[i]`` is the index in ``buf`` of message i's first byte after the 4-byte CDR
    header; ``end[i]`` one past its last byte; ``order`` is ``"<"`` or ``">"``.
    """

    __slots__ = ("buf", "origin", "end", "order")

    def __init__(self, buf: np.ndarray, origin: np.ndarray, end: np.ndarray,
                 order: str = "<") -> None:
        self.buf, self.origin, self.end, self.order = buf, origin, end, order

    def read(self, pos: np.ndarray, typ: str, mask: np.ndarray | None) -> np.ndarray:
        """Values of primitive ``typ`` at CDR offsets ``pos`` (already aligned)."""
        size = PRIMITIVE_SIZES[typ]
        at = self.origin + pos
        if mask is None:
            if np.any(at + size > self.end):
                raise Unsupported("read past the end of a message")
        else:
            if np.any((at + size > self.end) & mask):
                raise Unsupported("read past the end of a message")
            at = np.where(mask, at, self.origin)
            at = np.minimum(at, self.buf.size - size)
        return gather(self.buf, at, self.order + _DTYPES[typ])

    def left(self, pos: np.ndarray) -> np.ndarray:
        """Bytes left in each message after CDR offset ``pos``."""
        return self.end - self.origin - pos


def _align(pos: np.ndarray, size: int) -> np.ndarray:
    """Round CDR offsets up to a multiple of ``size`` (1, 2, 4 or 8)."""
    if size <= 1:
        return pos
    return (pos + (size - 1)) & -size


class _Walker:
    """Walk a ROS 2 message definition over a batch, recording wanted field positions.

    ``targets`` maps a field path (tuple of names and ints) to a slot; when the walk
    reaches that primitive, its (type, positions) is stored in ``found``.
    """

    def __init__(self, msgdefs: dict, batch: _Batch, targets: Sequence[tuple]) -> None:
        self.msgdefs = msgdefs
        self.b = batch
        self.targets: dict[tuple, list[int]] = {}
        for i, t in enumerate(targets):
            self.targets.setdefault(tuple(t), []).append(i)
        self.found: dict[int, tuple[str, np.ndarray, np.ndarray | None]] = {}
        self.complex_found: dict[int, tuple] = {}

    def _hit(self, path: tuple, typ: str, pos: np.ndarray, mask: np.ndarray | None) -> None:
        for i in self.targets.get(path, ()):
            self.found[i] = (typ, pos.copy(), None if mask is None else mask.copy())

    def walk(self, msgdef: Any, pos: np.ndarray, mask: np.ndarray | None,
             path: tuple) -> np.ndarray:
        """CDR offsets after the message ``msgdef`` starting at ``pos``."""
        for i in self.targets.get(path, ()):
            # a complex value as target (e.g. a Time stamp): remember where it starts
            self.complex_found[i] = (msgdef, pos.copy(), None if mask is None else mask.copy())
        if len(msgdef.fields) == 0:
            return pos + 1  # uint8 structure_needs_at_least_one_member
        for fld in msgdef.fields:
            pos = self._field(fld, pos, mask, path + (fld.name,))
        return pos

    def _count(self, ftype: Any, pos: np.ndarray, mask: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Element counts of an array field, each bounded by the bytes left in its message
        (an element takes at least :func:`min_size` bytes), so that no hostile count is
        ever looped over."""
        if ftype.is_fixed_size_array() and ftype.array_size is not None:
            n = np.full(pos.shape, int(ftype.array_size), dtype=np.int64)
            if mask is not None:
                n = np.where(mask, n, 0)
        else:
            pos = _align(pos, 4)
            n = self.b.read(pos, "uint32", mask).astype(np.int64)
            if mask is not None:
                n = np.where(mask, n, 0)
            pos = pos + 4
        elem = min_size(self.msgdefs, ftype, ())
        if elem == 0:
            if np.any(n > 0):
                raise Unsupported("array of zero-size elements")
        elif np.any(n > self.b.left(pos) // elem):
            raise Unsupported("array longer than the bytes left in its message")
        return n, pos

    def _string(self, pos: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
        pos = _align(pos, 4)
        n = self.b.read(pos, "uint32", mask).astype(np.int64)
        if mask is not None:
            n = np.where(mask, n, 0)
        return pos + 4 + n

    def _field(self, fld: Any, pos: np.ndarray, mask: np.ndarray | None,
               path: tuple) -> np.ndarray:
        ftype = fld.type
        t = ftype.type
        if not ftype.is_primitive_type():
            sub = self.msgdefs.get(f"{ftype.pkg_name}/{t}")
            if sub is None:
                raise Unsupported(f"no definition for {ftype.pkg_name}/{t}")
            if not ftype.is_array:
                return self.walk(sub, pos, mask, path)
            n, pos = self._count(ftype, pos, mask)
            for j in range(_loop_count(n)):
                active = n > j if mask is None else (n > j) & mask
                new = self.walk(sub, pos, active, path + (j,))
                pos = np.where(active, new, pos)
            return pos
        if t in ("wstring",):
            raise Unsupported("wstring")
        if t == "string":
            if ftype.is_array:
                n, pos = self._count(ftype, pos, mask)
                for j in range(_loop_count(n)):
                    active = n > j if mask is None else (n > j) & mask
                    pos = np.where(active, self._string(pos, active), pos)
                return pos
            return self._string(pos, mask)
        size = PRIMITIVE_SIZES.get(t)
        if size is None:
            raise Unsupported(f"type {t}")
        if not ftype.is_array:
            pos = _align(pos, size)
            self._hit(path, t, pos, mask)
            # no read here: positions only grow, so the end-of-message check after the
            # walk bounds every field (targets are read, with their own check, later)
            return pos + size
        n, pos = self._count(ftype, pos, mask)
        nonempty = n > 0
        start = np.where(nonempty, _align(pos, size), pos)
        for key, slots in self.targets.items():
            if len(key) == len(path) + 1 and key[:-1] == path and isinstance(key[-1], int):
                j = key[-1]
                if j < 0:
                    raise Unsupported("negative index")
                ok = n > j if mask is None else (n > j) | ~mask
                if not np.all(ok):
                    raise Unsupported("index out of range")
                for i in slots:
                    self.found[i] = (t, start + j * size,
                                     None if mask is None else mask.copy())
        end = start + n * size
        over = self.b.origin + end > self.b.end
        if np.any(over if mask is None else over & mask):  # a garbage count stops here
            raise Unsupported("array past the end of a message")
        return end


#: Elements of an array of strings or structures walked one by one (over all messages at
#: once); a longer array is left to the stock decoder.
MAX_LOOPED_ELEMENTS = 4096


def _loop_count(n: np.ndarray) -> int:
    m = int(n.max(initial=0))
    if m > MAX_LOOPED_ELEMENTS:
        raise Unsupported("a long array of strings or structures")
    return m


def min_size(msgdefs: dict, ftype: Any, seen: tuple) -> int:
    """Fewest bytes one element of ``ftype`` (an array field's type) takes in CDR."""
    t = ftype.type
    if ftype.is_primitive_type():
        return 4 if t in ("string", "wstring") else PRIMITIVE_SIZES.get(t, 1)
    name = f"{ftype.pkg_name}/{t}"
    sub = msgdefs.get(name)
    if sub is None or name in seen:
        raise Unsupported(f"no usable definition for {name}")
    if len(sub.fields) == 0:
        return 1  # uint8 structure_needs_at_least_one_member
    total = 0
    for fld in sub.fields:
        ft = fld.type
        if ft.is_array and not (ft.is_fixed_size_array() and ft.array_size is not None):
            total += 4
        else:
            k = int(ft.array_size) if ft.is_array else 1
            total += k * min_size(msgdefs, ft, seen + (name,)) if k else 0
    return total


def zero_size_array(schema_name: str, text: str) -> str | None:
    """The first array field whose elements may take no byte (a hostile or broken schema
    on which any per-element decoder could loop without end), else None."""
    try:
        defs = _msgdefs(schema_name, text)
    except Exception:  # noqa: BLE001 - the stock decoder words schema errors
        return None
    for name, md in defs.items():
        for fld in getattr(md, "fields", ()):
            if fld.type.is_array:
                try:
                    if min_size(defs, fld.type, ()) == 0:
                        return f"{name}.{fld.name}"
                except Unsupported:
                    continue
    return None


def _msgdefs(schema_name: str, text: str) -> dict:
    """Message definitions exactly as the stock decoder builds them."""
    from mcap_ros2._dynamic import TimeDefinition, _for_each_msgdef

    defs: dict = {"builtin_interfaces/Time": TimeDefinition,
                  "builtin_interfaces/Duration": TimeDefinition}

    def handle(cur: str, short: str, md: Any) -> None:
        defs[cur] = md
        defs[short] = md

    _for_each_msgdef(schema_name, text, handle)
    if schema_name not in defs:
        raise Unsupported("schema parse")
    return defs


def _values(batch: _Batch, found: tuple[str, np.ndarray, np.ndarray | None]) -> np.ndarray:
    typ, pos, mask = found
    if typ == "bool":
        raise Unsupported("bool field")
    if mask is not None and not np.all(mask):
        raise Unsupported("field not present in every message")
    return batch.read(pos, typ, None).astype(np.float64)


def _stamp_ns(batch: _Batch, w: _Walker, slot: int, msgdefs: dict) -> np.ndarray:
    """Integer ns of a stamp target, as channels.stamp_nanoseconds computes it."""
    if slot in w.found:  # a number [s]: int(round(float(v) * 1e9))
        v = _values(batch, w.found[slot]) * 1e9
        if not np.all(np.abs(v) < _INT64_LIMIT):  # NaN, inf or beyond int64 ns
            raise Unsupported("stamp out of range")
        return np.rint(v).astype(np.int64)
    if slot not in w.complex_found:
        raise Unsupported("stamp field not found")
    md, pos, mask = w.complex_found[slot]
    if mask is not None and not np.all(mask):
        raise Unsupported("stamp not present in every message")
    names = [f.name for f in md.fields]
    ns_key = "nanosec" if "nanosec" in names else ("nsec" if "nsec" in names else None)
    if "sec" not in names or ns_key is None:
        raise Unsupported("stamp record without sec/nanosec")
    sub = _Walker(msgdefs, batch, [("sec",), (ns_key,)])
    sub.walk(md, pos, None, ())
    out = []
    for k in (0, 1):
        if k not in sub.found or sub.found[k][0] not in _INTEGER:
            raise Unsupported("non-integer stamp fields")
        typ, p, _ = sub.found[k]
        out.append(batch.read(p, typ, None))
    total = out[0].astype(np.float64) * 1e9 + out[1].astype(np.float64)
    if not np.all(np.abs(total) < _INT64_LIMIT):  # the stock path refuses these stamps
        raise Unsupported("stamp out of range")
    return out[0].astype(np.int64) * 1_000_000_000 + out[1].astype(np.int64)



# --------------------------------------------------------------------------- batches


def schema_defs(schema_name: str, text: str) -> dict:
    """Message definitions of a ``ros2msg`` schema (Unsupported if it does not parse)."""
    try:
        return _msgdefs(schema_name, text)
    except Unsupported:
        raise
    except Exception as exc:  # noqa: BLE001 - any schema trouble: the stock path words it
        raise Unsupported(f"schema: {exc}") from None


def has_field(defs: dict, schema_name: str, name: str) -> bool:
    """Whether the top-level message of the schema has a field ``name``."""
    md = defs.get(schema_name)
    return md is not None and any(f.name == name for f in md.fields)


class _Recorder(_Batch):
    """A batch of one message that records every length prefix the walk reads."""

    __slots__ = ("log",)

    def __init__(self, buf: np.ndarray, origin: np.ndarray, end: np.ndarray,
                 order: str) -> None:
        super().__init__(buf, origin, end, order)
        self.log: list[tuple[int, str, int]] = []

    def read(self, pos: np.ndarray, typ: str, mask: np.ndarray | None) -> np.ndarray:
        v = super().read(pos, typ, mask)
        if mask is None or bool(mask[0]):  # (a masked-off read steers nothing)
            self.log.append((int(pos[0]), typ, int(v[0])))
        return v


@dataclass(frozen=True)
class _Layout:
    """Where one message's wanted fields are, and what makes another message share it.

    The walk of a schema over a message depends only on the message's length and on the
    length prefixes (strings, sequences) it reads: a message of the same length with the
    same values at the same prefix offsets is walked exactly alike, so its fields are at
    the same offsets. ``checks``: (offset, type, value) of each prefix the walk read.
    """

    length: int
    checks: tuple[tuple[int, str, int], ...]
    found: dict
    complex_found: dict


class _Fixed:
    """A walker's results (``found``, ``complex_found``) at a layout's offsets, for ``m``
    messages of that layout."""

    def __init__(self, layout: _Layout, m: int) -> None:
        self.found = {k: (t, np.full(m, p, np.int64), None)
                      for k, (t, p) in layout.found.items()}
        self.complex_found = {k: (md, np.full(m, p, np.int64), None)
                              for k, (md, p) in layout.complex_found.items()}


#: Layouts learnt per channel (distinct string lengths, sequence sizes); messages of no
#: learnt layout are walked field by field.
MAX_LAYOUTS = 8


def _learn(buf: np.ndarray, origin: int, end: int, defs: dict, schema_name: str,
           targets: list[tuple], order: str) -> _Layout:
    """The layout of the message at ``origin`` (Unsupported as the walk raises it)."""
    rec = _Recorder(buf, np.array([origin]), np.array([end]), order)
    w = _Walker(defs, rec, targets)
    last = w.walk(defs[schema_name], np.zeros(1, dtype=np.int64), None, ())
    if origin + int(last[0]) > end:
        raise Unsupported("message shorter than its schema")
    for _t, _p, mask in [*w.found.values(), *w.complex_found.values()]:
        if mask is not None and not bool(mask[0]):
            raise Unsupported("field not present in every message")
    return _Layout(end - origin, tuple(rec.log),
                   {k: (t, int(p[0])) for k, (t, p, _m) in w.found.items()},
                   {k: (md, int(p[0])) for k, (md, p, _m) in w.complex_found.items()})


def _matching(buf: np.ndarray, origin: np.ndarray, end: np.ndarray, lay: _Layout,
              order: str) -> np.ndarray:
    """Which messages share the layout ``lay`` (same length, same prefixes)."""
    ok = end - origin == lay.length
    for off, typ, value in lay.checks:
        if not ok.any():
            break
        at = np.where(ok, origin + off, origin)
        ok &= gather(buf, np.minimum(at, buf.size - PRIMITIVE_SIZES[typ]),
                     order + _DTYPES[typ]) == value
    return ok


def _evaluate(batch: _Batch, w: Any, lt: np.ndarray, defs: dict,
              plans: Sequence[tuple]) -> list[tuple]:
    """``(t_ns, values)`` per plan from a walk's results over ``batch``."""
    res = []
    for k, (_fpath, spath) in enumerate(plans):
        if 2 * k not in w.found:
            raise Unsupported("field is not a primitive number")
        v = _values(batch, w.found[2 * k])
        t = lt.astype(np.int64) if spath is None else _stamp_ns(batch, w, 2 * k + 1, defs)
        res.append((t, v))
    return res


def _decode_order(buf: np.ndarray, origin: np.ndarray, end: np.ndarray, lt: np.ndarray,
                  defs: dict, schema_name: str, plans: Sequence[tuple], order: str,
                  layouts: list | None) -> list[tuple]:
    """The messages of one byte order: those of a known (or newly learnt) layout read at
    its offsets, the rest walked field by field."""
    targets: list[tuple] = []
    for fpath, spath in plans:
        targets.append(tuple(fpath))
        targets.append(tuple(spath) if spath is not None else ("\0log_time",))
    n = origin.size
    out = [(np.empty(n, np.int64), np.empty(n, np.float64)) for _ in plans]
    rest = np.arange(n)
    if layouts is not None:
        k = 0
        while rest.size and k < MAX_LAYOUTS:
            if k == len(layouts):  # learn the layout of the first message left
                layouts.append(_learn(buf, int(origin[rest[0]]), int(end[rest[0]]), defs,
                                      schema_name, targets, order))
            ok = _matching(buf, origin[rest], end[rest], layouts[k], order)
            k += 1
            if not ok.any():
                continue
            idx = rest[ok]
            batch = _Batch(buf, origin[idx], end[idx], order)
            got = _evaluate(batch, _Fixed(layouts[k - 1], idx.size), lt[idx], defs, plans)
            for (t, v), (t2, v2) in zip(out, got, strict=True):
                t[idx], v[idx] = t2, v2
            rest = rest[~ok]
    if rest.size:
        batch = _Batch(buf, origin[rest], end[rest], order)
        w = _Walker(defs, batch, targets)
        last = w.walk(defs[schema_name], np.zeros(rest.size, dtype=np.int64), None, ())
        if np.any(batch.origin + last > batch.end):
            raise Unsupported("message shorter than its schema")
        got = _evaluate(batch, w, lt[rest], defs, plans)
        for (t, v), (t2, v2) in zip(out, got, strict=True):
            t[rest], v[rest] = t2, v2
    return out


def decode_cdr(buf: np.ndarray, start: np.ndarray, end: np.ndarray, log_time: np.ndarray,
               defs: dict, schema_name: str, plans: Sequence[tuple],
               layouts: dict | None = None) -> list[tuple]:
    """``(t_ns, values)`` of every plan for CDR messages ``buf[start[i]:end[i]]``.

    ``plans`` are ``(field path, stamp path or None for the log time)``; values are float64
    (unscaled), times int64 ns, in message order. Raises Unsupported (nothing returned) if
    any message is outside what this decoder verifies. ``layouts`` (a dict kept by the
    caller per schema, across blocks) holds the message layouts learnt so far
    (:class:`_Layout`): messages of a known layout are read at its offsets, with exactly
    the values of the field-by-field walk.
    """
    n = start.size
    if np.any(end - start < 4):
        raise Unsupported("message shorter than a CDR header")
    kind = buf[start + 1]
    if np.any(buf[start] != 0) or np.any(kind > 1):
        raise Unsupported("not plain CDR")
    out = [(np.empty(n, np.int64), np.empty(n, np.float64)) for _ in plans]
    for order, code in (("<", 1), (">", 0)):
        sel = kind == code
        if not np.any(sel):
            continue
        idx = np.flatnonzero(sel)
        known = None if layouts is None else layouts.setdefault(
            (order, tuple((tuple(f), None if s is None else tuple(s)) for f, s in plans)), [])
        got = _decode_order(buf, start[idx] + 4, end[idx], log_time[idx], defs, schema_name,
                            plans, order, known)
        for (t, v), (t2, v2) in zip(out, got, strict=True):
            t[idx], v[idx] = t2, v2
    return out
