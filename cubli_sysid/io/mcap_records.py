"""MCAP framing: records walked lazily and vectorised, chunks decompressed in bounded pieces.

Nothing here builds a Python object per record. :func:`walk_records` returns the start,
opcode and length of every record of a byte range as numpy arrays: it steps through a few
records in Python, and as soon as the last record sizes repeat with some period (a log of
topics written in turn), it checks many periods ahead at once (opcode and length of every
guessed record) and accepts the longest verified stretch. Every accepted record was read
at its true position, so the result is exact whatever the data.

Chunks are decompressed whole up to :data:`PIECE_BYTES`, larger ones in pieces of that
size (:func:`chunk_pieces`), so a chunk of any size costs bounded memory; the CRC of the
decompressed bytes is computed on the way.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from cubli_sysid.io.mcap_common import unique_sorted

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

    Two aligned 64-bit words around each offset are read and shifted together (no
    per-byte gather); the few offsets in the last word of ``buf`` are read byte by byte.
    """
    dt = np.dtype(dtype)
    size = dt.itemsize
    at = np.asarray(at, dtype=np.int64)
    if size == 1:
        return buf[at].view(dt)
    phase = at & (size - 1)
    if at.size and not np.any(phase - phase[0]):  # one byte phase: one gather
        p = int(phase[0])
        view = buf[p:p + (buf.size - p) // size * size].view(dt)
        return view[(at - p) >> (size.bit_length() - 1)]
    n8 = buf.size >> 3
    words = buf[:n8 << 3].view("<u8")
    q = at >> 3
    sh = ((at & 7) << 3).astype(np.uint64)
    tail = q + 1 >= n8
    if np.any(tail):
        v = np.empty(at.size, np.uint64)
        body = ~tail
        v[body] = _combine(words, q[body], sh[body])
        idx = at[tail][:, None] + np.arange(size)
        raw = np.zeros((idx.shape[0], 8), np.uint8)
        raw[:, :size] = buf[idx]
        v[tail] = raw.view("<u8").reshape(-1)
    else:
        v = _combine(words, q, sh)
    if size < 8:
        v = (v & np.uint64((1 << (8 * size)) - 1)).astype(f"<u{size}")
    return v.view(dt)


def _combine(words: np.ndarray, q: np.ndarray, sh: np.ndarray) -> np.ndarray:
    lo = words[q]
    hi = words[q + 1]
    with np.errstate(over="ignore"):
        mixed = (lo >> sh) | (hi << (np.uint64(64) - sh))
    return np.where(sh == 0, lo, mixed)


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


def walk_indexed(buf: np.ndarray, start: int, end: int, offsets: np.ndarray, limit: int
                 ) -> Walk | None:
    """The walk of :func:`walk_records`, guided by record offsets a message index lists.

    Every listed record is checked (it fits, no two overlap), and every stretch between
    them (schema and channel records, messages the index missed) is walked record by
    record and must end exactly at the next listed record: the result is then exactly the
    file's record sequence, whatever the index says. None if the index does not hold up
    (too many gaps, an offset out of range or misaligned): walk without it.
    """
    offs = unique_sorted(offsets)
    if not offs.size or offs.size > limit or offs[0] < start or offs[-1] > end - 9:
        return None
    ln = gather(buf, offs + 1, "<u8")
    if np.any(ln > (end - offs - 9).astype(np.uint64)):
        return None
    ln = ln.astype(np.int64)
    ends = offs + 9 + ln
    if np.any(ends[:-1] > offs[1:]):
        return None
    gap_a = np.concatenate([[start], ends])
    gap_b = np.concatenate([offs, [end]])
    gaps = np.flatnonzero(gap_b > gap_a)
    if gaps.size > 64 + offs.size // 100:
        return None
    pos, lens = [offs], [ln]
    for i in gaps.tolist():
        w = walk_records(buf, int(gap_a[i]), int(gap_b[i]), limit)
        if w.error or w.stop != gap_b[i]:
            return None
        pos.append(w.pos)
        lens.append(w.length)
    p, length = np.concatenate(pos), np.concatenate(lens)
    if p.size > limit:
        return None
    order = np.argsort(p, kind="stable")
    p, length = p[order], length[order]
    return Walk(p, buf[p], length, end, "")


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
    usize = gather(buf, p + 9 + 16, "<u8")
    crc = gather(buf, p + 9 + 24, "<u4")
    clen = gather(buf, p + 9 + 28, "<u4").astype(np.int64)
    ok &= clen <= 4
    clen = np.where(ok, clen, 0)
    at = p + 9 + 32
    ok &= clen <= end - at - 8
    name = np.zeros(pos.size, np.int64)  # the name's bytes, little-endian
    for i in range(4):
        b = buf[np.where(ok & (clen > i), at + i, 0)].astype(np.int64)
        name |= np.where(clen > i, b << (8 * i), 0)
    comp = np.full(pos.size, -1, np.int64)
    for code, cname in enumerate(CHUNK_COMPRESSIONS):
        key = int.from_bytes(cname.encode(), "little")
        comp[(clen == len(cname)) & (name == key)] = code
    ok &= comp >= 0
    dat = at + clen
    dlen = gather(buf, np.where(ok, dat, 0), "<u8")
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


def message_fields(buf: np.ndarray, pos: np.ndarray, length: np.ndarray) -> dict:
    """Channel id, log time and payload range of message records (arrays); records shorter
    than a message header get ``valid`` False."""
    valid = length >= 22
    p = np.where(valid, pos, 0)
    return {"channel": gather(buf, p + 9, "<u2"), "log_time": gather(buf, p + 15, "<u8"),
            "start": p + 31, "end": pos + 9 + length, "valid": valid}
