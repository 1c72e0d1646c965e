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
included), indexes out of range, any read past the end of a message, or a string that
is not UTF-8 (every string is checked, as the stock decoder decodes it: its length - 1
bytes, strict; one vectorised test finds the non-ASCII ones, only those are decoded).
Every sequence length is bounded by the bytes left in its message before anything is
walked, so a hostile length costs nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cubli_sysid.io.mcap_records import byte_rows, gather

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
        #: per string read: CDR offset of its first byte, length prefix (0 for a
        #: masked-off message); the stock decoder decodes length - 1 bytes
        self.strings: list[tuple[np.ndarray, np.ndarray]] = []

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
        pos = pos + 4
        self.strings.append((pos, n))
        return pos + n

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


#: The high bit of each byte of an 8-byte word: its bytes are ASCII when none is set;
#: ``_LAST_HIGH[r]`` those of its last ``r`` bytes (read little-endian).
_HIGH = 0x8080808080808080
_LAST_HIGH = np.array([_HIGH & ~((1 << 8 * (8 - r)) - 1) for r in range(9)], np.uint64)


def check_utf8(buf: np.ndarray, first: np.ndarray, size: np.ndarray) -> None:
    """Raise Unsupported unless every ``buf[first[i]:first[i] + size[i]]`` decodes as
    UTF-8 (``bytes.decode("utf-8")``, strict, as the stock decoder decodes a string).

    The strings that are not ASCII (always UTF-8) are found by a test of the high bits of
    8-byte words, vectorised over the strings, from each string's end back (one step per
    8 bytes of the longest; ``first >= 8`` as a CDR string follows its message's 4-byte
    header and its own 4-byte length); only those are decoded, each distinct one once.
    """
    keep = size > 0  # (mcap_ros2 decodes no byte of a string of length 0 or 1)
    if not keep.all():
        first, size = first[keep], size[keep]
    odd = np.zeros(first.size, bool)
    at, left, idx = first + size - 8, size, None  # the word ending each string
    while at.size:
        hit = (gather(buf, at, "<u8") & _LAST_HIGH[np.minimum(left, 8)]) != 0
        if hit.any():
            odd[hit if idx is None else idx[hit]] = True
        more = left > 8  # the strings with bytes before that word: the word before
        if not more.any():
            break
        idx = np.flatnonzero(more) if idx is None else idx[more]
        at, left = at[more] - 8, left[more] - 8
    odd = np.flatnonzero(odd)
    for text in {buf[a:a + k].tobytes() for a, k in zip(first[odd].tolist(),
                                                         size[odd].tolist(), strict=True)}:
        try:
            text.decode("utf-8")
        except UnicodeDecodeError:
            raise Unsupported("a string that is not UTF-8") from None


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
    ``reads``: per plan, where its value and its stamp are (:func:`_plan_reads`);
    ``width``: bytes from a message's CDR origin to the end of the last prefix, field or
    string read. ``strings``: (offset, bytes) of each string the stock decoder decodes
    (:func:`check_utf8`); ``words``: unsigned reads (offset, type, mask) whose masked bits
    are the high bits of exactly their bytes (:func:`_words`), for the one test of them.
    """

    length: int
    checks: tuple[tuple[int, str, int], ...]
    reads: tuple[tuple[Any, Any], ...]
    width: int
    strings: tuple[tuple[int, int], ...] = ()
    words: tuple[tuple[int, str, int], ...] = ()


#: Layouts learnt per channel (distinct string lengths, sequence sizes); messages of no
#: learnt layout are walked field by field.
MAX_LAYOUTS = 8


def _learn(buf: np.ndarray, origin: int, end: int, defs: dict, schema_name: str,
           plans: Sequence[tuple], order: str) -> _Layout:
    """The layout of the message at ``origin`` (Unsupported as the walk raises it)."""
    rec = _Recorder(buf, np.array([origin]), np.array([end]), order)
    w = _Walker(defs, rec, _targets(plans))
    last = w.walk(defs[schema_name], np.zeros(1, dtype=np.int64), None, ())
    if origin + int(last[0]) > end:
        raise Unsupported("message shorter than its schema")
    for _t, _p, mask in [*w.found.values(), *w.complex_found.values()]:
        if mask is not None and not bool(mask[0]):
            raise Unsupported("field not present in every message")
    reads = _plan_reads(rec, w, defs, plans)  # (a stamp record's prefixes join the checks)
    ends = [off + PRIMITIVE_SIZES[typ] for off, typ, _v in rec.log]
    for val, stamp in reads:
        for spec in (val, *((stamp[1:3], stamp[3:]) if isinstance(stamp, tuple) else ())):
            if isinstance(spec, tuple) and len(spec) == 2:
                ends.append(spec[1] + PRIMITIVE_SIZES[spec[0]])
    strings = tuple((int(p[0]), int(n[0]) - 1) for p, n in w.strings if n[0] > 1)
    ends += [off + k for off, k in strings]
    width = max(ends, default=1)
    return _Layout(end - origin, tuple(rec.log), reads, width, strings,
                   _words(strings, width, order))


def _words(strings: Sequence[tuple[int, int]], width: int, order: str
           ) -> tuple[tuple[int, str, int], ...]:
    """Reads (offset, type, mask) of 8 bytes (4 if ``width < 8``) inside the first
    ``width`` bytes, whose ``mask`` (for byte order ``order``) keeps the high bit of each
    byte of the ``strings`` ((offset, bytes), inside ``width``) they hold: each read from
    the first string byte not held yet (or ending at ``width``), so that short strings
    close together share one."""
    todo = sorted({b for off, k in strings for b in range(off, off + k)})
    size, typ = (8, "uint64") if width >= 8 else (4, "uint32")
    out, i = [], 0
    while i < len(todo):
        at = min(todo[i], width - size)
        mask = 0
        while i < len(todo) and todo[i] < at + size:
            j = todo[i] - at
            mask |= 0x80 << 8 * (j if order == "<" else size - 1 - j)
            i += 1
        out.append((at, typ, mask))
    return tuple(out)


def _strings_utf8(cols: _Columns, lay: _Layout) -> None:
    """Raise Unsupported unless every string of the layout ``lay`` decodes as UTF-8 in
    every message of ``cols``: an OR of each word holding their bytes over the messages (a
    view of it in the rows), masked; :func:`check_utf8` of the messages where one of those
    bytes is not ASCII."""
    for off, typ, mask in lay.words:
        if int(np.bitwise_or.reduce(cols(off, typ))) & mask:
            break
    else:
        return
    odd = np.zeros(cols.origin.size, bool)
    for off, typ, mask in lay.words:
        odd |= (cols(off, typ) & np.uint64(mask)) != 0
    origin = cols.origin[odd]
    check_utf8(cols.buf, np.concatenate([origin + off for off, _k in lay.strings]),
               np.repeat(np.array([k for _off, k in lay.strings], np.int64), origin.size))


def _plan_reads(rec: _Recorder, w: _Walker, defs: dict, plans: Sequence[tuple]
                ) -> tuple[tuple[Any, Any], ...]:
    """Per plan ``(value, stamp)`` of a one-message walk, as :func:`_evaluate` reads them:
    the value ``(type, offset)``; the stamp None (log time), ``("s", type, offset)`` (a
    number of seconds) or ``("ns", sec type, offset, ns type, offset)`` (a time record).
    Where :func:`_evaluate` would raise, the reason (a str) instead: raised when a message
    of the layout is read."""
    size = int(rec.end[0] - rec.origin[0])

    def at(found: tuple) -> tuple[str, int] | str:
        typ, pos, _mask = found
        off = int(pos[0])
        return (typ, off) if off + PRIMITIVE_SIZES[typ] <= size else \
            "read past the end of a message"

    out = []
    for k, (_fpath, spath) in enumerate(plans):
        val = at(w.found[2 * k]) if 2 * k in w.found else "field is not a primitive number"
        if isinstance(val, tuple) and val[0] == "bool":
            val = "bool field"
        if spath is None:
            stamp: Any = None
        elif 2 * k + 1 in w.found:
            stamp = at(w.found[2 * k + 1])
            stamp = stamp if isinstance(stamp, str) or stamp[0] != "bool" else "bool field"
            stamp = stamp if isinstance(stamp, str) else ("s", *stamp)
        elif 2 * k + 1 in w.complex_found:
            try:
                stamp = _record_reads(rec, defs, *w.complex_found[2 * k + 1][:2], at)
            except Unsupported as exc:
                stamp = str(exc)
        else:
            stamp = "stamp field not found"
        out.append((val, stamp))
    return tuple(out)


def _record_reads(rec: _Recorder, defs: dict, md: Any, pos: np.ndarray, at: Any) -> Any:
    """``("ns", sec type, offset, ns type, offset)`` of a time record at ``pos`` of a
    one-message walk (:func:`_stamp_ns`'s sub-walk), or the reason it would refuse."""
    names = [f.name for f in md.fields]
    ns_key = "nanosec" if "nanosec" in names else ("nsec" if "nsec" in names else None)
    if "sec" not in names or ns_key is None:
        return "stamp record without sec/nanosec"
    sub = _Walker(defs, rec, [("sec",), (ns_key,)])
    sub.walk(md, pos, None, ())
    got = []
    for k in (0, 1):
        if k not in sub.found or sub.found[k][0] not in _INTEGER:
            return "non-integer stamp fields"
        got.append(at(sub.found[k]))
    bad = [g for g in got if isinstance(g, str)]
    return bad[0] if bad else ("ns", *got[0], *got[1])


#: A layout whose prefixes and fields all lie in a message's first this many bytes has
#: those bytes of each message copied out at once (:class:`_Columns`).
ROW_BYTES = 256


class _Columns:
    """The values at fixed CDR offsets of messages ``origin`` (a layout's): from their first
    ``width`` bytes copied out as rows in one gather (``width <= ROW_BYTES``), or gathered
    from ``buf`` field by field. Given ``rows`` (C-contiguous) hold a message's CDR offset
    0 at their byte ``base`` (:func:`decode_cdr` passes rows from the CDR header on)."""

    def __init__(self, buf: np.ndarray, origin: np.ndarray, width: int, order: str,
                 rows: np.ndarray | None = None, base: int = 0) -> None:
        self.buf, self.origin, self.width, self.order = buf, origin, width, order
        if rows is None and width <= ROW_BYTES:
            rows, base = byte_rows(buf, origin, width), 0
        self.rows, self.base = rows, base

    def __call__(self, off: int, typ: str) -> np.ndarray:
        """The ``typ`` at CDR offset ``off`` of every message (a view: copy to keep)."""
        dt = self.order + _DTYPES[typ]
        if self.rows is None:
            return gather(self.buf, self.origin + off, dt)
        return np.ndarray((self.rows.shape[0],), dt, self.rows, self.base + off,
                          (self.rows.shape[1],))

    def subset(self, ok: np.ndarray) -> _Columns:
        """The columns of the messages ``ok`` (a boolean mask)."""
        return _Columns(self.buf, self.origin[ok], self.width, self.order,
                        None if self.rows is None else self.rows[ok], self.base)


def _matching(buf: np.ndarray, origin: np.ndarray, end: np.ndarray, lay: _Layout,
              order: str, head_rows: np.ndarray | None = None
              ) -> tuple[np.ndarray, _Columns | None]:
    """Which messages share the layout ``lay`` (same length, same prefixes), and their
    columns (None if none does). ``head_rows``: every message's bytes from its CDR header
    on (4 + ``lay.width`` of them, :func:`byte_rows`), read already."""
    ok = end - origin == lay.length
    if not ok.any():
        return ok, None
    if head_rows is not None:  # (the others' rows hold other bytes: masked by ok below)
        cols = _Columns(buf, origin, lay.width, order, head_rows, 4)
    else:  # the others read where the first of the layout is (whole in the buffer)
        cols = _Columns(buf, origin if ok.all() else
                        np.where(ok, origin, origin[ok.argmax()]), lay.width, order)
    for off, typ, value in lay.checks:
        ok &= cols(off, typ) == value
    return ok, cols


def _read_fixed(cols: _Columns, lt: np.ndarray, lay: _Layout) -> list[tuple]:
    """``(t_ns, values)`` per plan of the messages of ``cols`` (of the layout ``lay``): the
    values of :func:`_evaluate` over the walk, read at the layout's offsets (Unsupported,
    as the walk, if a string does not decode as UTF-8)."""
    _strings_utf8(cols, lay)
    res = []
    times: dict = {}  # (plans of one stamp read it once)
    for val, stamp in lay.reads:
        for why in (val, stamp):
            if isinstance(why, str):
                raise Unsupported(why)
        v = cols(val[1], val[0]).astype(np.float64)
        if stamp in times:
            t = times[stamp].copy()  # (no array shared between two signals)
        elif stamp is None:
            t = lt.astype(np.int64)
        elif stamp[0] == "s":  # a number [s]: int(round(float(v) * 1e9))
            x = cols(stamp[2], stamp[1]).astype(np.float64) * 1e9
            if not np.all(np.abs(x) < _INT64_LIMIT):  # NaN, inf or beyond int64 ns
                raise Unsupported("stamp out of range")
            t = np.rint(x).astype(np.int64)
        else:
            sec, ns = cols(stamp[2], stamp[1]), cols(stamp[4], stamp[3])
            if max(PRIMITIVE_SIZES[stamp[1]], PRIMITIVE_SIZES[stamp[3]]) > 4:
                total = sec.astype(np.float64) * 1e9 + ns.astype(np.float64)
                if not np.all(np.abs(total) < _INT64_LIMIT):
                    raise Unsupported("stamp out of range")
            # (32-bit sec and ns: |sec| 1e9 + ns < 2.2e18, always within int64)
            t = sec.astype(np.int64) * 1_000_000_000 + ns.astype(np.int64)
        times[stamp] = t
        res.append((t, v))
    return res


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


def _targets(plans: Sequence[tuple]) -> list[tuple]:
    """The walker's targets of ``plans``: field ``2 k`` and stamp ``2 k + 1`` of plan k."""
    targets: list[tuple] = []
    for fpath, spath in plans:
        targets.append(tuple(fpath))
        targets.append(tuple(spath) if spath is not None else ("\0log_time",))
    return targets


def _decode_order(buf: np.ndarray, origin: np.ndarray, end: np.ndarray, lt: np.ndarray,
                  defs: dict, schema_name: str, plans: Sequence[tuple], order: str,
                  layouts: list | None, head_rows: np.ndarray | None = None) -> list[tuple]:
    """The messages of one byte order: those of a known (or newly learnt) layout read at
    its offsets, the rest walked field by field. ``head_rows``: the messages' rows for
    the first layout (:func:`_matching`)."""
    n = origin.size
    out = None
    rest = np.arange(n)
    if layouts is not None:
        k = 0
        while rest.size and k < MAX_LAYOUTS:
            if k == len(layouts):  # learn the layout of the first message left
                layouts.append(_learn(buf, int(origin[rest[0]]), int(end[rest[0]]), defs,
                                      schema_name, plans, order))
            whole = rest.size == n
            ok, cols = _matching(buf, origin if whole else origin[rest],
                                 end if whole else end[rest], layouts[k], order,
                                 head_rows if k == 0 else None)
            k += 1
            if cols is None or not ok.any():
                continue
            if whole and ok.all():  # the usual case: every message of one layout
                return _read_fixed(cols, lt, layouts[k - 1])
            idx = rest[ok]
            got = _read_fixed(cols.subset(ok), lt[idx], layouts[k - 1])
            out = out or [(np.empty(n, np.int64), np.empty(n, np.float64)) for _ in plans]
            for (t, v), (t2, v2) in zip(out, got, strict=True):
                t[idx], v[idx] = t2, v2
            rest = rest[~ok]
    if rest.size:
        batch = _Batch(buf, origin[rest], end[rest], order)
        w = _Walker(defs, batch, _targets(plans))
        last = w.walk(defs[schema_name], np.zeros(rest.size, dtype=np.int64), None, ())
        if np.any(batch.origin + last > batch.end):
            raise Unsupported("message shorter than its schema")
        if w.strings:  # (inside their messages: checked after the end)
            at, prefix = (np.concatenate(x) for x in zip(*w.strings, strict=True))
            check_utf8(buf, np.tile(batch.origin, len(w.strings)) + at, prefix - 1)
        got = _evaluate(batch, w, lt[rest], defs, plans)
        if rest.size == n:
            return got
        out = out or [(np.empty(n, np.int64), np.empty(n, np.float64)) for _ in plans]
        for (t, v), (t2, v2) in zip(out, got, strict=True):
            t[rest], v[rest] = t2, v2
    return out if out is not None else [(np.empty(0, np.int64), np.empty(0, np.float64))
                                        for _ in plans]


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
    plan_key = tuple((tuple(f), None if s is None else tuple(s)) for f, s in plans)
    first = None if layouts is None else layouts.get(("<", plan_key))
    rows = None
    if n and first and first[0].width <= ROW_BYTES:  # a little-endian layout known
        # the header and the first layout's bytes of every message in one gather
        rows = byte_rows(buf, start, 4 + first[0].width)
    # representation identifier: 00 01 little-endian CDR, 00 00 big-endian
    rep = (gather(buf, start, "<u2") if rows is None else
           np.ndarray((n,), "<u2", rows, 0, (rows.shape[1],))) if n else np.empty(0, np.uint16)
    if np.any(rep & 0xFEFF):
        raise Unsupported("not plain CDR")
    little = rep.astype(bool)
    out = None
    for order, sel in (("<", little), (">", ~little)):
        whole = bool(sel.all())
        if not whole and not sel.any():
            continue
        idx = None if whole else np.flatnonzero(sel)
        known = None if layouts is None else layouts.setdefault((order, plan_key), [])
        if whole:  # one byte order (the usual case)
            return _decode_order(buf, start + 4, end, log_time, defs, schema_name, plans,
                                 order, known, rows if order == "<" else None)
        got = _decode_order(buf, start[idx] + 4, end[idx], log_time[idx], defs, schema_name,
                            plans, order, known)
        out = out or [(np.empty(n, np.int64), np.empty(n, np.float64)) for _ in plans]
        for (t, v), (t2, v2) in zip(out, got, strict=True):
            t[idx], v[idx] = t2, v2
    return out if out is not None else [(np.empty(0, np.int64), np.empty(0, np.float64))
                                        for _ in plans]
