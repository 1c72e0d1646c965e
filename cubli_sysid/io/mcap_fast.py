"""Fast, vectorised extraction of signals from ROS 2 (CDR) MCAP logs (docs/performance.md).

The stock path (:mod:`mcap_ros2`) builds a Python object for every message: about 50 000
messages/s. :func:`read_signals_fast` instead decompresses each chunk once, finds the
message records of the wanted channels from the chunks' message indexes, and walks the
CDR layout of every message of a channel *at once* with numpy: one position array, one
step per field of the ``ros2msg`` schema (alignment, string and sequence lengths computed
per message), so that variable-length strings and sequences (``JointState``) cost no
Python loop over messages. Values are gathered straight from the decompressed bytes.

It gives the values of the stock decoder bit for bit (the same schema parser, the same
alignment rules: primitives aligned to their size relative to the byte after the 4-byte
encapsulation header; a sequence's elements aligned only when it is not empty). It
returns ``None`` -- and the caller falls back to the stock path, which then gives its own
result or error -- for anything outside what it verifies: no chunk index or statistics,
message counts that disagree with the statistics, unknown compression, a chunk CRC
mismatch, non-ROS 2 channels, big-endian or parameter-list CDR, ``wstring`` fields,
field paths that do not lead to a number (bool and strings included), indexes out of
range, or any read past the end of a message.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cubli_sysid.io.channels import LOG_TIME, ChannelMap

#: Byte size (and CDR alignment) of the ROS 2 primitive types.
PRIMITIVE_SIZES = {
    "bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2,
    "int32": 4, "uint32": 4, "float32": 4, "int64": 8, "uint64": 8, "float64": 8,
}
_DTYPES = {
    "byte": "<u1", "char": "<i1", "int8": "<i1", "uint8": "<u1", "int16": "<i2",
    "uint16": "<u2", "int32": "<i4", "uint32": "<u4", "float32": "<f4", "int64": "<i8",
    "uint64": "<u8", "float64": "<f8", "bool": "<u1",
}
_INTEGER = {"byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
            "uint64"}

#: Stamps [ns] at or beyond this magnitude (float64 check, with margin) are left to the
#: stock path, which refuses stamps outside int64.
_INT64_LIMIT = 9.2e18
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07


class _Unsupported(Exception):
    """Raised inside this module when the fast path must give up (caller returns None)."""


# --------------------------------------------------------------------------- CDR walker


class _Batch:
    """Messages of one channel inside one decompressed chunk.

    ``origin[i]`` is the index in ``buf`` of message i's first byte after the 4-byte CDR
    header; ``end[i]`` one past its last byte.
    """

    __slots__ = ("buf", "origin", "end")

    def __init__(self, buf: np.ndarray, origin: np.ndarray, end: np.ndarray) -> None:
        self.buf, self.origin, self.end = buf, origin, end

    def read(self, pos: np.ndarray, typ: str, mask: np.ndarray | None) -> np.ndarray:
        """Values of primitive ``typ`` at CDR offsets ``pos`` (already aligned)."""
        size = PRIMITIVE_SIZES[typ]
        at = self.origin + pos
        if mask is None:
            if np.any(at + size > self.end):
                raise _Unsupported("read past the end of a message")
        else:
            if np.any((at + size > self.end) & mask):
                raise _Unsupported("read past the end of a message")
            at = np.where(mask, at, self.origin)
            at = np.minimum(at, self.buf.size - size)
        dt = np.dtype(_DTYPES[typ])
        if size == 1:
            return self.buf[at].view(dt)
        # gather from a view of the bytes as ``dt`` starting at each byte phase (unaligned
        # views are fine in numpy): one 1-D gather instead of a (n, size) byte gather
        phase = at & (size - 1)
        q = at >> _SHIFT[size]
        p0 = int(phase[0])
        if np.all(phase == p0):
            return self._view(dt, size, p0)[q]
        out = np.empty(at.size, dt)
        for p in np.unique(phase).tolist():
            m = phase == p
            out[m] = self._view(dt, size, p)[q[m]]
        return out

    def _view(self, dt: np.dtype, size: int, phase: int) -> np.ndarray:
        """The chunk bytes from ``phase`` on, seen as ``dt``: element q is at byte
        ``phase + q size``."""
        cnt = (self.buf.size - phase) // size
        return self.buf[phase:phase + cnt * size].view(dt)


_SHIFT = {2: 1, 4: 2, 8: 3}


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
        if ftype.is_fixed_size_array() and ftype.array_size is not None:
            return np.full(pos.shape, int(ftype.array_size), dtype=np.int64), pos
        pos = _align(pos, 4)
        n = self.b.read(pos, "uint32", mask).astype(np.int64)
        if mask is not None:
            n = np.where(mask, n, 0)
        return n, pos + 4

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
                raise _Unsupported(f"no definition for {ftype.pkg_name}/{t}")
            if not ftype.is_array:
                return self.walk(sub, pos, mask, path)
            n, pos = self._count(ftype, pos, mask)
            for j in range(int(n.max(initial=0))):
                active = n > j if mask is None else (n > j) & mask
                new = self.walk(sub, pos, active, path + (j,))
                pos = np.where(active, new, pos)
            return pos
        if t in ("wstring",):
            raise _Unsupported("wstring")
        if t == "string":
            if ftype.is_array:
                n, pos = self._count(ftype, pos, mask)
                for j in range(int(n.max(initial=0))):
                    active = n > j if mask is None else (n > j) & mask
                    pos = np.where(active, self._string(pos, active), pos)
                return pos
            return self._string(pos, mask)
        size = PRIMITIVE_SIZES.get(t)
        if size is None:
            raise _Unsupported(f"type {t}")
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
                    raise _Unsupported("negative index")
                ok = n > j if mask is None else (n > j) | ~mask
                if not np.all(ok):
                    raise _Unsupported("index out of range")
                for i in slots:
                    self.found[i] = (t, start + j * size,
                                     None if mask is None else mask.copy())
        end = start + n * size
        over = self.b.origin + end > self.b.end
        if np.any(over if mask is None else over & mask):  # a garbage count stops here
            raise _Unsupported("array past the end of a message")
        return end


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
        raise _Unsupported("schema parse")
    return defs


def _values(batch: _Batch, found: tuple[str, np.ndarray, np.ndarray | None]) -> np.ndarray:
    typ, pos, mask = found
    if typ == "bool":
        raise _Unsupported("bool field")
    if mask is not None and not np.all(mask):
        raise _Unsupported("field not present in every message")
    return batch.read(pos, typ, None).astype(np.float64)


def _stamp_ns(batch: _Batch, w: _Walker, slot: int, msgdefs: dict) -> np.ndarray:
    """Integer ns of a stamp target, as channels.stamp_nanoseconds computes it."""
    if slot in w.found:  # a number [s]: int(round(float(v) * 1e9))
        v = _values(batch, w.found[slot]) * 1e9
        if not np.all(np.abs(v) < _INT64_LIMIT):  # NaN, inf or beyond int64 ns
            raise _Unsupported("stamp out of range")
        return np.rint(v).astype(np.int64)
    if slot not in w.complex_found:
        raise _Unsupported("stamp field not found")
    md, pos, mask = w.complex_found[slot]
    if mask is not None and not np.all(mask):
        raise _Unsupported("stamp not present in every message")
    names = [f.name for f in md.fields]
    ns_key = "nanosec" if "nanosec" in names else ("nsec" if "nsec" in names else None)
    if "sec" not in names or ns_key is None:
        raise _Unsupported("stamp record without sec/nanosec")
    sub = _Walker(msgdefs, batch, [("sec",), (ns_key,)])
    sub.walk(md, pos, None, ())
    out = []
    for k in (0, 1):
        if k not in sub.found or sub.found[k][0] not in _INTEGER:
            raise _Unsupported("non-integer stamp fields")
        typ, p, _ = sub.found[k]
        out.append(batch.read(p, typ, None))
    total = out[0].astype(np.float64) * 1e9 + out[1].astype(np.float64)
    if not np.all(np.abs(total) < _INT64_LIMIT):  # the stock path refuses these stamps
        raise _Unsupported("stamp out of range")
    return out[0].astype(np.int64) * 1_000_000_000 + out[1].astype(np.int64)


# --------------------------------------------------------------------------- MCAP layer


#: Largest decompressed chunk believed [bytes], and largest compression ratio: a corrupt
#: size field must not make the fast path allocate absurd memory (it gives up instead).
MAX_CHUNK_BYTES = 1 << 30
MAX_CHUNK_RATIO = 20_000


def _decompress(compression: str, data: bytes, size: int, crc: int) -> bytes:
    if compression and (size > MAX_CHUNK_BYTES or size > MAX_CHUNK_RATIO * len(data) + 65536):
        raise _Unsupported("implausible uncompressed chunk size")
    if compression == "zstd":
        import zstandard

        out = zstandard.decompress(data, size)
    elif compression == "lz4":
        import lz4.frame

        out = lz4.frame.decompress(data)
    elif compression == "":
        out = bytes(data)
    else:
        raise _Unsupported(f"compression {compression!r}")
    if len(out) != size or (crc != 0 and zlib.crc32(out) != crc):
        raise _Unsupported("chunk size or CRC mismatch")
    return out


def _message_offsets(mm: memoryview, index_offset: int, channel_id: int) -> np.ndarray:
    """Record offsets (in the uncompressed chunk) listed by one MessageIndex record."""
    if mm[index_offset] != _OP_MESSAGE_INDEX:
        raise _Unsupported("message index offset does not point to a message index")
    (ch,) = struct.unpack_from("<H", mm, index_offset + 9)
    (nbytes,) = struct.unpack_from("<I", mm, index_offset + 11)
    if ch != channel_id or nbytes % 16:
        raise _Unsupported("bad message index")
    pairs = np.frombuffer(mm, dtype="<u8", count=nbytes // 8,
                          offset=index_offset + 15).reshape(-1, 2)
    return np.sort(pairs[:, 1].astype(np.int64), kind="stable")


def _read_file(path: Path, plans: dict[str, list], out: dict[str, list]) -> None:
    """Append (t_ns, values) arrays per signal from one file, in file order."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summ = make_reader(fh).get_summary()
        if summ is None or not summ.chunk_indexes or summ.statistics is None:
            raise _Unsupported("no summary, chunk index or statistics")
        size = fh.seek(0, 2)
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mmo:
            mm = memoryview(mmo)
            try:
                _read_mapped(path, summ, mm, size, plans, out)
            finally:
                mm.release()


def _wanted_channels(summ: Any, plans: dict) -> dict[int, tuple[dict, str, list]]:
    """Channels of the wanted topics: their message definitions, schema name and plan."""
    chans: dict[int, tuple[dict, str, list]] = {}
    for cid, ch in summ.channels.items():
        if ch.topic not in plans:
            continue
        sc = summ.schemas.get(ch.schema_id)
        if ch.message_encoding != "cdr" or sc is None or sc.encoding != "ros2msg":
            raise _Unsupported("not a ROS 2 CDR channel")
        try:
            defs = _msgdefs(sc.name, sc.data.decode())
        except Exception as exc:  # noqa: BLE001 - any schema trouble: stock path decides
            raise _Unsupported(f"schema: {exc}") from None
        chans[cid] = (defs, sc.name, plans[ch.topic])
    topics = [summ.channels[cid].topic for cid in chans]
    if len(set(topics)) != len(topics):
        raise _Unsupported("several channels on one topic")  # stock interleaves them
    return chans


def _chunk_bytes(mm: memoryview, o: int, size: int) -> bytes:
    """The decompressed records of the chunk at file offset ``o`` (CRC checked)."""
    if o + 9 > size or mm[o] != _OP_CHUNK:
        raise _Unsupported("chunk offset")
    (_st, _en, usize, crc, clen) = struct.unpack_from("<QQQII", mm, o + 9)
    p = o + 9 + 32
    comp = bytes(mm[p:p + clen]).decode("utf-8", "replace")
    p += clen
    (dlen,) = struct.unpack_from("<Q", mm, p)
    p += 8
    if p + dlen > size:
        raise _Unsupported("truncated chunk")
    return _decompress(comp, mm[p:p + dlen], usize, crc)


def _read_mapped(path: Path, summ: Any, mm: memoryview, size: int, plans: dict,
                 out: dict) -> None:
    """Append the (times, values) of every planned signal of one mapped file to ``out``."""
    chans = _wanted_channels(summ, plans)
    counts = summ.statistics.channel_message_counts
    seen = dict.fromkeys(chans, 0)
    for ci in sorted(summ.chunk_indexes, key=lambda c: c.chunk_start_offset):
        want = [cid for cid in chans if cid in ci.message_index_offsets]
        if not want:
            continue
        buf = np.frombuffer(_chunk_bytes(mm, ci.chunk_start_offset, size), dtype=np.uint8)
        for cid in want:
            defs, sname, sigs = chans[cid]
            offs = _message_offsets(mm, ci.message_index_offsets[cid], cid)
            if offs.size == 0:
                continue
            seen[cid] += offs.size
            if np.any(offs + 31 > buf.size) or np.any(buf[offs] != _OP_MESSAGE):
                raise _Unsupported("message index points outside messages")
            whole = _Batch(buf, np.zeros(1, np.int64), np.full(1, buf.size, np.int64))
            rec_len = whole.read(offs + 1, "uint64", None)
            if np.any(rec_len > buf.size):
                raise _Unsupported("bad message record")
            rec_len = rec_len.astype(np.int64)
            ch_id = whole.read(offs + 9, "uint16", None)
            if np.any(ch_id != cid) or np.any(rec_len < 22) \
                    or np.any(offs + 9 + rec_len > buf.size):
                raise _Unsupported("bad message record")
            payload = offs + 31
            end = offs + 9 + rec_len
            if np.any(end - payload < 4):
                raise _Unsupported("message shorter than a CDR header")
            if np.any(buf[payload] != 0) or np.any(buf[payload + 1] != 1):
                raise _Unsupported("not little-endian plain CDR")
            log_time = whole.read(offs + 15, "uint64", None)
            batch = _Batch(buf, payload + 4, end)
            targets: list[tuple] = []
            for _s, fpath, spath in sigs:
                targets.append(tuple(fpath))
                targets.append(tuple(spath) if spath is not None else ("\0log_time",))
            w = _Walker(defs, batch, targets)
            last = w.walk(defs[sname], np.zeros(offs.size, dtype=np.int64), None, ())
            if np.any(batch.origin + last > batch.end):
                raise _Unsupported("message shorter than its schema")
            for k, (s, _fpath, spath) in enumerate(sigs):
                if 2 * k not in w.found:
                    raise _Unsupported("field is not a primitive number")
                v = _values(batch, w.found[2 * k])
                if spath is None:
                    if np.any(log_time >= np.uint64(1 << 63)):
                        raise _Unsupported("log time beyond int64")
                    t = log_time.astype(np.int64)
                else:
                    t = _stamp_ns(batch, w, 2 * k + 1, defs)
                out[s][0].append(t)
                out[s][1].append(v)
    for cid in chans:
        if counts.get(cid, -1) != seen[cid]:
            raise _Unsupported("message counts differ from the statistics")


def read_signals_fast(paths: Sequence[str | Path], chmap: ChannelMap) -> dict | None:
    """Signals of ``chmap`` from ROS 2 MCAP logs, or ``None`` if the fast path cannot
    vouch for the result (the caller then uses the stock decoder).

    Parameters
    ----------
    paths : sequence of path-like
        MCAP files or rosbag2 directories (concatenated in order).
    chmap : ChannelMap

    Returns
    -------
    dict of str to RawSignal, or None
        Exactly what :func:`cubli_sysid.io.mcap_read.read_signals` returns.
    """
    from cubli_sysid.io.mcap_common import RawSignal, mcap_files

    try:
        files = [f for p in paths for f in mcap_files(p)]
    except Exception:  # noqa: BLE001
        return None
    plans: dict[str, list] = {}
    for c in chmap.signals.values():
        spath = None if c.stamp == LOG_TIME else c.stamp_path
        plans.setdefault(c.topic, []).append((c.signal, c.path, spath))
    acc: dict[str, tuple[list, list]] = {s: ([], []) for s in chmap.signals}
    counts: dict[str, list[int]] = {s: [] for s in chmap.signals}
    found_topics: set[str] = set()
    try:
        for f in files:
            for s in acc:
                counts[s].append(sum(a.size for a in acc[s][1]))
            before = {s: len(acc[s][1]) for s in acc}
            _read_file(f, plans, acc)
            for t, sigs in plans.items():
                if any(len(acc[s][1]) > before[s] for s, _, _ in sigs):
                    found_topics.add(t)
    except _Unsupported:
        return None
    except Exception:  # noqa: BLE001 - any surprise: let the stock path speak
        return None
    if set(plans) - found_topics:
        return None  # a topic with no messages: the stock path words the error
    names = tuple(f.name for f in files)
    out = {}
    for s, (ts, vs) in acc.items():
        c = chmap.signals[s]
        t = np.concatenate(ts).astype(np.int64)
        v = np.concatenate(vs)
        bounds = np.array(counts[s][1:] + [v.size])
        fidx = np.searchsorted(bounds, np.arange(v.size), side="right")
        out[s] = RawSignal(s, c.topic, c.field, t, v * c.scale, c.stamp == LOG_TIME, fidx,
                           names)
    return out


__all__ = ["read_signals_fast"]
