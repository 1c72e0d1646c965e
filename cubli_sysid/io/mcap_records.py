"""MCAP framing: records walked lazily and vectorised, chunks decompressed in bounded pieces.

Nothing here builds a Python object per record. :func:`walk_records` returns the start,
opcode and length of every record of a byte range as numpy arrays: it steps through a few
records in Python, and as soon as the last record sizes repeat with some period (a log of
topics written in turn), it checks many periods ahead at once (opcode and length of every
guessed record) and accepts the longest verified stretch. Every accepted record was read
at its true position, so the result is exact whatever the data.

Chunks are decompressed whole up to :data:`PIECE_BYTES`, larger ones in pieces of that
size (:func:`chunk_pieces`, :func:`stream_chunk`), so a chunk of any size costs bounded
memory; the CRC of the decompressed bytes is computed on the way. Many small chunks are
decompressed and checked at once (:func:`decompress_batch`). Fields of many records are
read by one gather of byte rows (:func:`byte_rows`, :func:`gather`).
"""

from __future__ import annotations

import contextlib
import struct
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from cubli_sysid.io.mcap_common import unique_sorted

try:  # zlib-ng's CRC-32: the same function as zlib's, 3 x faster on chunks of 300 bytes
    from zlib_ng.zlib_ng import crc32
except ImportError:  # pragma: no cover - zlib's
    from zlib import crc32

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_DATA_END = 7, 8, 0x0B, 0x0F

#: Decompressed bytes handled at once; larger chunks are decompressed in pieces this big.
PIECE_BYTES = 64 << 20
#: Records one chunk may hold.
MAX_CHUNK_RECORDS = 1 << 25
#: Records a compressed chunk may hold per byte of its compressed data (beyond a first
#: 4096): logged messages differ at least in their times and sequence numbers, which costs
#: a compressor several bytes a record; a zip bomb of identical tiny records packs
#: hundreds of records into a byte and is refused after reading a few, not all of them.
MAX_RECORDS_PER_BYTE = 16


def record_limit(head: ChunkHeader) -> int:
    """Most records the chunk ``head`` may hold (:data:`MAX_RECORDS_PER_BYTE`)."""
    if head.compression == "":
        return MAX_CHUNK_RECORDS
    return min(MAX_CHUNK_RECORDS, 4096 + MAX_RECORDS_PER_BYTE * head.data_length)
#: Largest compression ratio believed: zstd cannot exceed about 32 768 (a 128 KiB block
#: as a 4-byte RLE block), lz4 about 255; a larger claim is a corrupt size field.
MAX_CHUNK_RATIO = 1 << 16

_BQ = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")


class RecordError(Exception):
    """Malformed bytes inside a record (the caller words the CubliError)."""


@dataclass(frozen=True)
class Walk:
    """Records of a byte range: ``pos``, ``op``, ``length`` (arrays), where the walk
    stopped and why (``error`` is empty if it reached the end exactly)."""

    pos: np.ndarray
    op: np.ndarray
    length: np.ndarray
    stop: int
    error: str


# --------------------------------------------------------------------------- gathers


def gather(buf: np.ndarray, at: np.ndarray, dtype: str) -> np.ndarray:
    """Values of ``dtype`` (at most 8 bytes, either byte order) at byte offsets ``at`` of
    ``buf`` (uint8 array), unaligned; ``at + itemsize <= buf.size`` is the caller's.

    One gather of a view of ``buf`` with an element at every byte (stride 1, unaligned;
    of a contiguous copy of a non-contiguous ``buf``).
    """
    dt = np.dtype(dtype)
    at = np.asarray(at, dtype=np.int64)
    if dt.itemsize == 1:
        return buf[at].view(dt)
    if not at.size:
        return np.empty(0, dt)
    return _unaligned(buf, dt)[at]


def _unaligned(buf: np.ndarray, dt: np.dtype) -> np.ndarray:
    """A read view of ``buf`` (uint8 array; a copy if not contiguous) whose item ``i`` is
    the ``dt`` at byte ``i`` (a stride of one byte; ``buf.size - itemsize + 1`` items)."""
    buf = np.ascontiguousarray(buf)
    return np.ndarray((buf.size - dt.itemsize + 1,), dt, buffer=buf, strides=(1,))


def byte_rows(buf: np.ndarray, at: np.ndarray, width: int) -> np.ndarray:
    """The ``width`` bytes of ``buf`` (uint8 array) from each offset ``at`` (``at >= 0``)
    as the rows of a new uint8 array (one gather); bytes past the end of ``buf`` are 0."""
    at = np.asarray(at, np.int64)
    last = buf.size - width
    if last < 0:
        rows = np.zeros((at.size, width), np.uint8)
    else:  # (a gather of width-byte items: faster than of sliding-window rows)
        rows = _unaligned(buf, np.dtype(f"V{width}"))[np.minimum(at, last)]
        rows = rows.view(np.uint8).reshape(at.size, width)
    for i in np.flatnonzero(at > last).tolist():
        a = int(at[i])
        rows[i] = 0
        rows[i, :max(buf.size - a, 0)] = buf[a:]
    return rows


def byte_column(rows: np.ndarray, at: int, dtype: str) -> np.ndarray:
    """The value of ``dtype`` at byte ``at`` of each row of ``rows`` (:func:`byte_rows`), a
    new array."""
    size = np.dtype(dtype).itemsize
    n, width = rows.shape
    if n and rows.flags.c_contiguous:  # one strided copy
        return np.ndarray((n,), dtype, buffer=rows, offset=at, strides=(width,)).copy()
    return np.ascontiguousarray(rows[:, at:at + size]).view(dtype).reshape(-1)


# --------------------------------------------------------------------------- walking


def _python_steps(mv: memoryview, pos: int, end: int, steps: int, out_pos: list,
                  out_key: list) -> tuple[int, str]:
    """Up to ``steps`` records by struct reads; appends each start to ``out_pos`` and its
    (opcode, length) to ``out_key``."""
    unpack = _BQ.unpack_from
    for _ in range(steps):
        if pos >= end:
            return pos, ""
        if pos + 9 > end:
            return pos, f"record header cut at byte {pos}"
        key = unpack(mv, pos)
        if key[1] > end - pos - 9:
            return pos, f"record of {key[1]} bytes at byte {pos} runs past the end"
        out_pos.append(pos)
        out_key.append(key)
        pos += 9 + key[1]
    return pos, ""


def _period(recent: list) -> int:
    """Smallest q <= 10 with the last 3 q (opcode, length) pairs three repeats of q, else
    0 (two repeats happen by chance too often to be worth a guess)."""
    n = len(recent)
    for q in range(1, min(10, n // 3) + 1):
        last = recent[n - q:]
        if recent[n - 2 * q:n - q] == last and recent[n - 3 * q:n - 2 * q] == last:
            return q
    return 0


def _speculate(buf: np.ndarray, pos: int, end: int, cycle: list, cycles: int,
               ) -> tuple[np.ndarray, int]:
    """Record starts verified at ``pos + m S + rel_j`` for the repeating ``cycle`` of
    (opcode, length) pairs."""
    ops = np.array([c[0] for c in cycle], dtype=np.uint8)
    lens = np.array([c[1] for c in cycle], dtype=np.uint64)
    size = 9 + lens.astype(np.int64)
    stride = int(size.sum())
    m = min(cycles, (end - pos) // stride)
    if m < 1:
        return np.empty(0, np.int64), 0
    rel = np.concatenate([[0], np.cumsum(size)[:-1]])
    cand = (pos + stride * np.arange(m, dtype=np.int64)[:, None] + rel[None, :]).reshape(-1)
    ok = (buf[cand] == np.tile(ops, m)) & (gather(buf, cand + 1, "<u8") == np.tile(lens, m))
    bad = np.flatnonzero(~ok)
    k = int(bad[0]) if bad.size else cand.size
    return cand[:k], k


def walk_records(buf: np.ndarray, start: int, end: int, limit: int = MAX_CHUNK_RECORDS,
                 stop_at_footer: bool = False) -> Walk:
    """Every record from ``start`` to ``end`` of ``buf`` (uint8 array), vectorised where
    the record sizes repeat.

    The walk stops at the first record that does not fit (``error`` says where), after
    ``limit`` records (``error`` says so), or after a footer if ``stop_at_footer``.
    """
    mv = memoryview(buf)
    pieces: list[np.ndarray] = []
    lpieces: list[np.ndarray] = []
    recent: list = []
    pos, count, error, cycles = start, 0, "", 8
    while pos < end and count <= limit:
        spos: list = []
        skey: list = []
        pos, error = _python_steps(mv, pos, end, 16, spos, skey)
        if spos:
            pieces.append(np.array(spos, dtype=np.int64))
            lpieces.append(np.array([k[1] for k in skey], dtype=np.int64))
            count += len(spos)
            recent = (recent + skey)[-32:]
            if stop_at_footer and any(k[0] == OP_FOOTER for k in skey):
                break
        if error or pos >= end:
            break
        q = _period(recent)
        if not q:
            cycles = 8
            continue
        cycle = recent[-q:]
        got, k = _speculate(buf, pos, end, cycle, cycles)
        if k:
            pieces.append(got)
            lpieces.append(np.tile(np.array([c[1] for c in cycle], np.int64),
                                   k // q + 1)[:k])
            count += k
            pos = int(got[-1]) + 9 + int(cycle[(k - 1) % q][1])
            recent = (recent + [cycle[i % q] for i in range(max(0, k - 32), k)])[-32:]
            cycles = min(cycles * 4, 1 << 16)
        else:
            cycles = 8
    p = np.concatenate(pieces) if pieces else np.empty(0, np.int64)
    ln = np.concatenate(lpieces) if lpieces else np.empty(0, np.int64)
    if count > limit:
        p, ln = p[:limit + 1], ln[:limit + 1]
        error = f"more than {limit} records"
    op = buf[p] if p.size else np.empty(0, np.uint8)
    if stop_at_footer:
        f = np.flatnonzero(op == OP_FOOTER)
        if f.size:
            k = int(f[0]) + 1
            p, op, ln = p[:k], op[:k], ln[:k]
            pos, error = int(p[-1] + 9 + ln[-1]), ""
    return Walk(p, op, ln, pos, error)


def walk_indexed(buf: np.ndarray, start: int, end: int, offsets: np.ndarray, limit: int,
                 then: Walk | None = None) -> Walk | None:
    """The walk of :func:`walk_records`, guided by record offsets a message index lists.

    Every listed record is checked (it fits, no two overlap), and every stretch between
    them (schema and channel records, messages the index missed) is walked record by
    record and must end exactly at the next listed record: the result is then exactly the
    file's record sequence, whatever the index says. None if the index does not hold up
    (too many gaps, an offset out of range or misaligned): walk without it. The records
    of ``then`` (a walk after ``end``) are appended.
    """
    offs = np.asarray(offsets, np.int64)
    if offs.size > 1 and not np.all(offs[1:] > offs[:-1]):  # (file order needs no sort)
        offs = unique_sorted(offs)
    if not offs.size or offs.size > limit or offs[0] < start or offs[-1] > end - 9:
        return None
    rows = byte_rows(buf, offs, 9)  # opcode and length of each listed record
    op, ln = byte_column(rows, 0, "u1"), byte_column(rows, 1, "<u8")
    room = end - 9 - offs  # (>= 0: the offsets are sorted, the last at most end - 9)
    if np.any(ln > room.view(np.uint64)):
        return None
    ln = ln.view("<i8")  # (all below end: no copy needed)
    ends = ln + offs
    ends += 9
    if np.any(ends[:-1] > offs[1:]):
        return None
    inner = np.flatnonzero(offs[1:] > ends[:-1]) + 1  # a stretch before listed record i
    if inner.size + 2 > 64 + offs.size // 100:
        return None
    gaps = [(int(ends[i - 1]), int(offs[i]), i) for i in inner.tolist()]
    if offs[0] > start:
        gaps.insert(0, (start, int(offs[0]), 0))
    if end > ends[-1]:
        gaps.append((int(ends[-1]), end, offs.size))
    parts, last = [], 0
    for a, b, i in gaps:  # in file order: listed records, then the stretch before record i
        w = walk_records(buf, a, b, limit)
        if w.error or w.stop != b:
            return None
        parts += [(offs[last:i], op[last:i], ln[last:i]), (w.pos, w.op, w.length)]
        last = i
    parts += [(offs[last:], op[last:], ln[last:])]
    if then is not None:
        parts += [(then.pos, then.op, then.length)]
    if len(parts) == 1:
        return Walk(offs, op, ln, end, "")
    if sum(p[0].size for p in parts) > limit:
        return None
    return Walk(*(np.concatenate([p[k] for p in parts]) for k in range(3)),
                end if then is None else then.stop, "")


# --------------------------------------------------------------------------- records


def read_string(mv: memoryview, at: int, end: int) -> tuple[str, int]:
    """A uint32-prefixed UTF-8 string at ``at``; returns it and the offset after it."""
    if at + 4 > end:
        raise RecordError("string length cut")
    (n,) = struct.unpack_from("<I", mv, at)
    if n > end - at - 4:
        raise RecordError("string runs past its record")
    return bytes(mv[at + 4:at + 4 + n]).decode("utf-8", "replace"), at + 4 + n


@dataclass(frozen=True)
class SchemaRecord:
    """A Schema record (0x03)."""

    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelRecord:
    """A Channel record (0x04)."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str


def parse_schema(mv: memoryview, pos: int, length: int) -> SchemaRecord:
    """The Schema record at ``pos`` (RecordError if malformed)."""
    end = pos + 9 + length
    if length < 2:
        raise RecordError("schema record too short")
    (sid,) = struct.unpack_from("<H", mv, pos + 9)
    name, at = read_string(mv, pos + 11, end)
    enc, at = read_string(mv, at, end)
    if at + 4 > end:
        raise RecordError("schema data length cut")
    (n,) = struct.unpack_from("<I", mv, at)
    if n > end - at - 4:
        raise RecordError("schema data runs past its record")
    return SchemaRecord(sid, name, enc, bytes(mv[at + 4:at + 4 + n]))


def parse_channel(mv: memoryview, pos: int, length: int) -> ChannelRecord:
    """The Channel record at ``pos`` (RecordError if malformed)."""
    end = pos + 9 + length
    if length < 4:
        raise RecordError("channel record too short")
    cid, sid = struct.unpack_from("<HH", mv, pos + 9)
    topic, at = read_string(mv, pos + 13, end)
    enc, _ = read_string(mv, at, end)
    return ChannelRecord(cid, sid, topic, enc)


def parse_message_index(mv: memoryview, pos: int, length: int) -> tuple[int, int]:
    """``(channel id, message count)`` of a MessageIndex record."""
    if length < 6:
        raise RecordError("message index too short")
    cid, nbytes = struct.unpack_from("<HI", mv, pos + 9)
    return cid, nbytes // 16


@dataclass(frozen=True)
class ChunkHeader:
    """The fixed fields of a Chunk record and where its compressed bytes are."""

    offset: int
    uncompressed_size: int
    crc: int
    compression: str
    data_start: int
    data_length: int


def parse_chunk(mv: memoryview, pos: int, length: int) -> ChunkHeader:
    """The header of the Chunk record at ``pos`` (RecordError if inconsistent)."""
    end = pos + 9 + length
    if length < 32 + 8:
        raise RecordError("chunk record too short")
    _st, _en, usize, crc, clen = _CHUNK_HEAD.unpack_from(mv, pos + 9)
    at = pos + 9 + 32  # after the compression name's length
    if clen > end - at - 8:
        raise RecordError("chunk compression name runs past the record")
    comp = bytes(mv[at:at + clen]).decode("utf-8", "replace")
    at += clen
    (dlen,) = struct.unpack_from("<Q", mv, at)
    at += 8
    if dlen > end - at:
        raise RecordError(f"chunk data of {dlen} bytes runs past its record")
    return ChunkHeader(pos, usize, crc, comp, at, dlen)


#: Compression names of :func:`chunk_headers` by code (its ``comp`` array).
CHUNK_COMPRESSIONS = ("", "zstd", "lz4")


def chunk_headers(buf: np.ndarray, pos: np.ndarray, length: np.ndarray) -> dict:
    """The fixed fields of many Chunk records at once (what :func:`parse_chunk` reads, as
    arrays): ``usize``, ``crc``, ``comp`` (index into :data:`CHUNK_COMPRESSIONS`),
    ``data_start``, ``data_length``, ``limit`` (:func:`record_limit`) and ``regular``:
    True where the record is consistent, its compression one of
    :data:`CHUNK_COMPRESSIONS` and its sizes plausible (:func:`check_plausible`). The
    others are for :func:`parse_chunk` to word."""
    pos = np.asarray(pos, np.int64)
    length = np.asarray(length, np.int64)
    end = pos + 9 + length
    ok = length >= 40
    p = np.where(ok, pos, 0)
    rows = byte_rows(buf, p, 53)  # fixed fields, a name of up to 4 bytes, data length
    usize = byte_column(rows, 25, "<u8")
    crc = byte_column(rows, 33, "<u4")
    clen = byte_column(rows, 37, "<u4").astype(np.int64)
    ok &= clen <= 4
    clen = np.where(ok, clen, 0)
    at = p + 9 + 32
    ok &= clen <= end - at - 8
    # the name's bytes, little-endian
    name = byte_column(rows, 41, "<u4").astype(np.int64) & ((1 << (8 * clen)) - 1)
    # name lengths met (all alike in a run of one compression: a pass per length saved)
    lens = [int(clen[0])] if clen.size and np.all(clen == clen[0]) else range(5)
    comp = np.full(pos.size, -1, np.int64)
    for code, cname in enumerate(CHUNK_COMPRESSIONS):
        if len(cname) in lens:
            key = int.from_bytes(cname.encode(), "little")
            comp[(clen == len(cname)) & (name == key)] = code
    ok &= comp >= 0
    dat = at + clen
    dlen = np.zeros(pos.size, np.uint64)
    for c in lens:  # the data length after a name of c bytes
        sel = clen == c if len(lens) > 1 else None
        if sel is None or sel.all():
            dlen = byte_column(rows, 41 + c, "<u8")
        elif sel.any():
            dlen[sel] = byte_column(rows[sel], 41 + c, "<u8")
    ok &= dlen <= np.maximum(end - dat - 8, 0).astype(np.uint64)
    dlen = np.where(ok, dlen, 0).astype(np.int64)
    usize = np.where(ok, usize, 0)
    ok &= (comp != 0) | (usize == dlen.astype(np.uint64))
    ok &= usize <= (MAX_CHUNK_RATIO * dlen + 65536).astype(np.uint64)
    limit = np.where(comp == 0, MAX_CHUNK_RECORDS,  # record_limit of each
                     np.minimum(MAX_CHUNK_RECORDS, 4096 + MAX_RECORDS_PER_BYTE * dlen))
    return {"usize": usize.astype(np.int64), "crc": crc.astype(np.int64), "comp": comp,
            "data_start": dat + 8, "data_length": dlen, "limit": limit, "regular": ok}


# --------------------------------------------------------------------------- decompression


def check_plausible(head: ChunkHeader) -> None:
    """Refuse compression names we cannot read and sizes no compressor produces."""
    if head.compression not in ("", "zstd", "lz4"):
        raise RecordError(f"unsupported chunk compression {head.compression!r}")
    if head.compression == "" and head.uncompressed_size != head.data_length:
        raise RecordError(f"uncompressed chunk of {head.data_length} bytes says "
                          f"{head.uncompressed_size}")
    if head.uncompressed_size > MAX_CHUNK_RATIO * head.data_length + 65536:
        raise RecordError(f"claims {head.uncompressed_size} bytes from {head.data_length} "
                          f"compressed (ratio above {MAX_CHUNK_RATIO}: no compressor does "
                          "that)")


def chunk_pieces(head: ChunkHeader, data: memoryview, piece: int = 0) -> Iterator[bytes]:
    """The decompressed bytes of a chunk in pieces of at most ``piece`` bytes (default
    :data:`PIECE_BYTES`); raises RecordError if they are more or fewer than the header
    says (the CRC is the caller's)."""
    piece = piece or PIECE_BYTES
    size = head.uncompressed_size
    got = 0
    try:
        for out in _raw_pieces(head.compression, data, size, piece):
            got += len(out)
            if got > size:
                raise RecordError(f"decompresses to more than the {size} bytes it claims")
            yield out
    except RecordError:
        raise
    except Exception as exc:  # noqa: BLE001 - any decoder failure on untrusted bytes
        raise RecordError(f"does not decompress ({head.compression}: "
                          f"{type(exc).__name__}: {str(exc)[:80]})") from None
    if got != size:
        raise RecordError(f"decompresses to {got} bytes, its header says {size}")


def decompress_whole(head: ChunkHeader, data: memoryview) -> bytes:
    """The decompressed bytes of a chunk of at most :data:`PIECE_BYTES` (one call, a
    reused decompression context); RecordError if they are not the size it claims."""
    size = head.uncompressed_size
    try:
        if head.compression == "zstd":
            out = _zstd().decompress(data, max_output_size=max(size, 1))
        elif head.compression == "":
            out = bytes(data)
        else:
            out = b"".join(_raw_pieces(head.compression, data, size, max(size, 1)))
    except Exception as exc:  # noqa: BLE001 - any decoder failure on untrusted bytes
        raise RecordError(f"does not decompress ({head.compression}: "
                          f"{type(exc).__name__}: {str(exc)[:80]})") from None
    if len(out) != size:
        raise RecordError(f"decompresses to {len(out)} bytes, its header says {size}")
    return out


_XXH = (2654435761, 2246822519, 3266489917, 668265263, 374761393)  # xxh32's primes


def _xxh32_10(rows: np.ndarray, at: int) -> np.ndarray:
    """xxh32 (seed 0) of the 10 bytes from byte ``at`` of each row of ``rows`` (uint8
    rows, :func:`byte_rows`), as uint32 (whose arithmetic wraps as xxh32's does)."""
    p1, p2, p3, p4, p5 = (np.uint32(x) for x in _XXH)

    def rotl(h: np.ndarray, r: int) -> np.ndarray:
        return (h << np.uint32(r)) | (h >> np.uint32(32 - r))

    h = np.uint32((_XXH[4] + 10) & 0xFFFFFFFF)
    for k in (at, at + 4):
        h = rotl(h + byte_column(rows, k, "<u4") * p3, 17) * p4
    for k in (at + 8, at + 9):
        h = rotl(h + byte_column(rows, k, "u1").astype(np.uint32) * p5, 11) * p1
    for shift, prime in ((15, p2), (13, p3)):
        h = (h ^ (h >> np.uint32(shift))) * prime
    return h ^ (h >> np.uint32(16))


def lz4_blocks(buf: np.ndarray, start: np.ndarray, length: np.ndarray,
               usize: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the chunk data at ``start`` (``length`` bytes) is an LZ4 frame of one
    compressed block holding ``usize`` bytes, as the frame decoder would accept it: version
    1, content size stated and equal to ``usize`` (at most the block maximum), no
    dictionary, block or content checksum, header checksum right, the end mark ending the
    data. Returns that mask and each block's start and length (for
    ``lz4.block.decompress``; the others are the frame decoder's to word)."""
    rows = byte_rows(buf, start, 19)  # magic, FLG, BD, content size, HC, block size
    flg, bd = rows[:, 4], rows[:, 5]
    blen = byte_column(rows, 15, "<u4").astype(np.int64)
    most = np.int64(1) << (2 * ((bd.astype(np.int64) >> 4) & 7) + 8)  # block maximum
    ok = (byte_column(rows, 0, "<u4") == 0x184D2204) & ((flg == 0x68) | (flg == 0x48))
    ok &= ((bd & 0x8F) == 0) & (bd >= 0x40)
    ok &= (byte_column(rows, 6, "<u8") == usize.astype(np.uint64)) & (usize <= most)
    ok &= ((_xxh32_10(rows, 4) >> np.uint32(8)) & np.uint32(0xFF)) == rows[:, 14]
    ok &= (blen > 0) & (blen <= most) & (length == 15 + 4 + blen + 4)
    end = np.where(ok, start + 19 + blen, 0)
    ok &= gather(buf, np.minimum(end, buf.size - 4), "<u4") == 0
    return ok, start + 19, blen


def decompress_batch(src: memoryview, comp: int, start: np.ndarray, length: np.ndarray,
                     usize: np.ndarray, crc: np.ndarray) -> bytes | None:
    """The decompressed bytes of many small chunks of ``src``, joined in order, or None if
    any does not decompress to exactly its ``usize`` or fails its CRC (``crc`` 0: none):
    the caller then goes chunk by chunk, to find and word the failing one.

    ``comp`` (a code of :data:`CHUNK_COMPRESSIONS`) is shared by all chunks; their data
    are ``start``, ``length`` (arrays of offsets into ``src``; for lz4 those of the frames'
    single blocks, :func:`lz4_blocks`). zstd frames are decompressed in one call
    (``multi_decompress_to_buffer``, each to exactly its size), lz4 blocks by
    ``lz4.block.decompress`` mapped over them, and :func:`crc32` is mapped over the
    results: no Python step per chunk.
    """
    import zstandard

    n = len(start)
    seg = np.stack([start, length], axis=1).astype("<u8")
    try:
        pieces = zstandard.BufferWithSegments(src, seg.tobytes())
        if comp == 1:
            out = list(_zstd().multi_decompress_to_buffer(
                pieces, decompressed_sizes=usize.astype("<u8").tobytes()))
        elif comp == 2:
            out = _lz4_blocks_joined(src, seg, usize)
        else:
            out = list(pieces)
    except Exception:  # noqa: BLE001 - any decoder failure on untrusted bytes
        return None
    if comp == 0 and not np.array_equal(length, usize):
        return None
    if comp == 2:
        out, got = out
    else:
        got = np.fromiter(map(crc32, out), np.int64, n)
    if np.any((crc != 0) & (got != crc)):
        return None
    joined = b"".join(out)
    # zstd checks each size itself; lz4.block.decompress gives at most usize bytes (a longer
    # block raises; a shorter one is returned short), so all are exactly their size if
    # their total is
    return joined if comp != 2 or len(joined) == int(usize.sum()) else None


#: lz4 blocks decompressed at a time by :func:`decompress_batch` (their bytes objects are
#: joined and freed before the next ones are made, so their memory is reused, not mapped
#: anew for every batch: page faults cost as much as the decompression).
LZ4_PIECES = 1024


def _lz4_blocks_joined(src: memoryview, seg: np.ndarray, usize: np.ndarray
                       ) -> tuple[list[bytes], np.ndarray]:
    """The lz4 blocks of ``src`` at the (start, length) rows of ``seg`` decompressed, each
    to at most its ``usize``, joined :data:`LZ4_PIECES` at a time, and the CRC of each."""
    import lz4.block
    import zstandard

    sizes, parts, crcs = usize.tolist(), [], []
    for a in range(0, len(sizes), LZ4_PIECES):
        pieces = zstandard.BufferWithSegments(src, seg[a:a + LZ4_PIECES].tobytes())
        out = list(map(lz4.block.decompress, pieces, sizes[a:a + LZ4_PIECES]))
        crcs.append(np.fromiter(map(crc32, out), np.int64, len(out)))
        parts.append(b"".join(out))
    return parts, np.concatenate(crcs) if crcs else np.empty(0, np.int64)


_ZSTD: list = []


def _zstd():  # noqa: ANN202 - a zstandard.ZstdDecompressor
    """One decompression context for all chunks (creating one costs tens of microseconds,
    as much as decompressing a small chunk)."""
    if not _ZSTD:
        import zstandard

        _ZSTD.append(zstandard.ZstdDecompressor())
    return _ZSTD[0]


#: The shared zstd decompression context (see :func:`_zstd`).
zstd_context = _zstd


def _raw_pieces(comp: str, data: memoryview, size: int, piece: int) -> Iterator[bytes]:
    if comp == "":
        for a in range(0, len(data), piece):
            yield bytes(data[a:a + piece])
        return
    if comp == "zstd":
        if size <= piece:
            yield _zstd().decompress(data, max_output_size=max(size, 1))
            return
        with _zstd().stream_reader(data, read_across_frames=True) as rd:
            while True:
                out = rd.read(piece)
                if not out:
                    return
                yield out
    import lz4.frame

    dec = lz4.frame.LZ4FrameDecompressor()
    out = dec.decompress(bytes(data), max_length=piece)
    while True:
        if out:
            yield out
        if dec.eof or (dec.needs_input and not out):
            return
        out = dec.decompress(b"", max_length=piece)


def id_table(ids) -> np.ndarray:  # noqa: ANN001 - any iterable of channel ids
    """Boolean lookup table over all uint16 channel ids: True for ``ids``."""
    t = np.zeros(1 << 16, dtype=bool)
    t[np.fromiter(ids, np.int64)] = True
    return t


def stream_chunk(head: ChunkHeader, data: memoryview, st) -> bytes:  # noqa: ANN001
    """A large chunk decompressed piece by piece; only its schema, channel and wanted (or
    not yet defined) message records are kept. Returns them joined (a valid record
    sequence); the CRC covers every decompressed byte. ``st`` holds the schemas and
    channels met (``channels``, ``wanted`` ids, ``record(mv, op, pos, length)``)."""
    crc, carry, skip, nrec = 0, b"", 0, 0
    limit = record_limit(head)
    kept: list[bytes] = []
    for piece in chunk_pieces(head, data):
        crc = crc32(piece, crc)
        if skip:
            drop = min(skip, len(piece))
            piece, skip = piece[drop:], skip - drop
        if not piece:
            continue
        joined = carry + piece if carry else piece
        arr = np.frombuffer(joined, dtype=np.uint8)
        w = walk_records(arr, 0, arr.size, limit=limit - nrec)
        nrec += w.pos.size
        if nrec > limit:
            raise RecordError(too_many_records(head, limit))
        kept.append(_kept_records(arr, w, st))
        carry, skip = _carry(joined, w.stop, st)
    if carry or skip:
        raise RecordError("its records do not fill it (the last one is cut)")
    if head.crc != 0 and crc != head.crc:
        raise RecordError(f"CRC mismatch (stored {head.crc:#010x}, computed {crc:#010x})")
    return b"".join(kept)


def _kept_records(arr: np.ndarray, w, st) -> bytes:  # noqa: ANN001
    """Schema and channel records (parsed on the way) and the messages not known to be
    unwanted, as one byte string."""
    mv = memoryview(arr)
    for j in np.flatnonzero((w.op == OP_SCHEMA) | (w.op == OP_CHANNEL)).tolist():
        with contextlib.suppress(RecordError):
            st.record(mv, int(w.op[j]), int(w.pos[j]), int(w.length[j]))
    msg = (w.op == OP_MESSAGE) & (w.length >= 2)
    cid = np.where(msg, gather(arr, np.where(msg, w.pos + 9, 0), "<u2"), 0)
    unwanted = msg & id_table(st.channels)[cid] & ~id_table(st.wanted)[cid]
    keep = np.flatnonzero(((w.op == OP_SCHEMA) | (w.op == OP_CHANNEL)
                           | (w.op == OP_MESSAGE)) & ~unwanted)
    if not keep.size:
        return b""
    cut = np.flatnonzero(np.diff(keep) != 1)  # runs of consecutive kept records
    first = np.concatenate([keep[:1], keep[cut + 1]])
    last = np.concatenate([keep[cut], keep[-1:]])
    ends = w.pos[last] + 9 + w.length[last]
    return b"".join(mv[a:b] for a, b in zip(w.pos[first].tolist(), ends.tolist(),
                                            strict=True))


def too_many_records(head: ChunkHeader, limit: int) -> str:
    """Why a chunk with more than ``limit`` records is refused."""
    if limit < MAX_CHUNK_RECORDS:
        return (f"more than {limit} records from {head.data_length} compressed bytes (over "
                f"{MAX_RECORDS_PER_BYTE} a byte: a zip bomb, not a log)")
    return f"more than {limit} records"


def _carry(joined: bytes, stop: int, st) -> tuple[bytes, int]:  # noqa: ANN001
    """What to keep of a record cut by the piece end: its bytes (wanted or unknown), or
    the count of bytes still to skip (an unwanted message)."""
    rest = len(joined) - stop
    if rest >= 11:
        op, ln = struct.unpack_from("<BQ", joined, stop)
        (cid,) = struct.unpack_from("<H", joined, stop + 9)
        if op == OP_MESSAGE and cid in st.channels and cid not in st.wanted:
            return b"", 9 + ln - rest
    return joined[stop:], 0


def message_fields(buf: np.ndarray, pos: np.ndarray, length: np.ndarray) -> dict:
    """Channel id, log time and payload range of message records (arrays); records shorter
    than a message header get ``valid`` False."""
    valid = length >= 22
    p = np.where(valid, pos, 0)
    return {"channel": gather(buf, p + 9, "<u2"), "log_time": gather(buf, p + 15, "<u8"),
            "start": p + 31, "end": pos + 9 + length, "valid": valid}
