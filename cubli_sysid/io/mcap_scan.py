"""Reading one MCAP file into blocks of message records, every chunk checked.

:func:`scan_file` walks the file's top-level records (:func:`walk_records`), checks the
data-section CRC before anything is decoded, and decompresses each chunk (whole, or in
bounded pieces if it is large) with its size and CRC checked. Small chunks are batched: their
decompressed bytes are joined and walked at once (records never cross a chunk, so the join
is a valid record sequence; every chunk start is checked to be a record start); the headers
of a run of chunk records are read at once (:func:`chunk_headers`), and small chunks of one
compression in a row are decompressed, their sizes and CRCs checked, a batch at a time in a
few C calls (:func:`decompress_batch`, :meth:`_Chunks.add_run`); a batch that fails any
check goes chunk by chunk, so the failing chunk is found and worded. A chunk that
fails any check never gives a value: the file is refused with the chunk's offset, size,
reason and topics, or, with ``salvage``, the chunk is dropped and reported. A file that
simply ends early (a recording cut off) gives what was read before the cut, with a warning.

Where the file has a summary whose CRC checks, chunks holding none of the wanted channels
(by the summary's chunk index) are not decompressed; the message counts read are then
compared with the summary's statistics, and the file is read again without skipping if they
differ.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import struct
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.io.mcap_common import MCAP_MAGIC
from cubli_sysid.io.mcap_records import (
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_SCHEMA,
    PIECE_BYTES,
    ChannelRecord,
    ChunkHeader,
    RecordError,
    SchemaRecord,
    check_plausible,
    chunk_headers,
    crc32,
    decompress_batch,
    decompress_whole,
    id_table,
    lz4_blocks,
    message_fields,
    parse_channel,
    parse_chunk,
    parse_message_index,
    parse_schema,
    record_limit,
    stream_chunk,
    too_many_records,
    walk_indexed,
    walk_records,
    zstd_context,
)
from cubli_sysid.io.mcap_summary import guided_top_walk, summary_index, summary_info

#: Decompressed bytes of small chunks joined into one block (decoded while in the CPU's
#: cache: 4 MiB blocks decode 1.3 to 1.5 x faster than 32 MiB ones).
BLOCK_BYTES = 4 << 20
#: Chunks of at least this many decompressed bytes are a block of their own.
ALONE_BYTES = 1 << 20
#: Average chunk size from which the records are found through the message indexes.
INDEXED_WALK_BYTES = 16 << 10
#: Top-level (unchunked) messages per block.
RUN_MESSAGES = 1 << 20


class HeaderCut(CubliError):
    """The file is empty or ends inside its magic or header record."""


@dataclass
class RefusedChunk:
    """A chunk that failed a check: where, how big (compressed), why, what it held."""

    offset: int
    size: int
    reason: str
    topics: tuple[str, ...] = ()
    messages: int | None = None

    def as_dict(self) -> dict:
        """JSON-friendly form."""
        return {"offset": self.offset, "bytes": self.size, "reason": self.reason,
                "topics": list(self.topics), "messages": self.messages}

    def describe(self) -> str:
        """One-line description."""
        what = ", ".join(self.topics) if self.topics else "topics unknown"
        lost = "" if self.messages is None else f", {self.messages} message(s)"
        return f"chunk at byte {self.offset} ({self.size} bytes; {what}{lost}): {self.reason}"


@dataclass
class FileReport:
    """What reading one MCAP file met.

    ``reader`` is ``"fast"`` (every wanted message decoded by the vectorised decoders),
    ``"stock"`` (by the stock per-message decoders) or ``"fast+stock"``. ``chunks_read``
    counts chunks decompressed and checked, ``chunks_skipped`` those the summary showed to
    hold no wanted channel, ``refused`` the chunks that failed a check.
    """

    file: str
    size: int
    reader: str = ""
    source: str = "scan"
    chunks: int = 0
    chunks_read: int = 0
    chunks_skipped: int = 0
    crc_checked: int = 0
    data_crc: str = "absent"
    refused: list[RefusedChunk] = field(default_factory=list)
    dropped_messages: int = 0
    messages: int = 0
    fast_messages: int = 0
    stock_messages: int = 0
    complete: bool = False
    stopped_at: int | None = None
    error: str = ""
    orphans: int = 0
    bad_times: int = 0
    missing: int = 0
    channels: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        """JSON-friendly form (the per-file facts of ``inspect --json``/``estimate --json``)."""
        return {"file": self.file, "bytes": self.size, "reader": self.reader or "none",
                "source": self.source, "chunks": self.chunks, "chunks_read": self.chunks_read,
                "chunks_skipped": self.chunks_skipped, "chunk_crcs_checked": self.crc_checked,
                "data_crc": self.data_crc,
                "chunks_refused": [c.as_dict() for c in self.refused],
                "messages": self.messages, "fast_messages": self.fast_messages,
                "stock_messages": self.stock_messages, "complete": self.complete,
                "stopped_at": self.stopped_at, "notes": list(self.notes)}

    def problems(self) -> str | None:
        """One-line warning text if anything was lost, else None."""
        parts = []
        if not self.complete:
            at = self.stopped_at if self.stopped_at is not None else self.size
            parts.append(
                f"truncated or corrupt at byte {at} of {self.size} "
                f"({100.0 * at / max(self.size, 1):.1f} % read; {self.error})")
        for c in self.refused:
            parts.append(f"{c.describe()}; dropped")
        if self.dropped_messages:
            parts.append(f"{self.dropped_messages} message(s) not covered by a CRC of their "
                         "own dropped")
        if self.orphans:
            parts.append(f"{self.orphans} message(s) on undefined channels skipped")
        if self.bad_times:
            parts.append(f"{self.bad_times} message(s) with an impossible log time skipped")
        if self.missing:
            parts.append(f"{self.missing} message(s) the summary's statistics list not found "
                         "(damaged records)")
        if not parts:
            return None
        return (f"{self.file}: MCAP {'; '.join(parts)}; salvaged {self.messages} message(s), "
                "the rest is lost")


@dataclass
class Block:
    """Message records of wanted channels inside one buffer (file order).

    ``buf`` is a uint8 array (decompressed chunks joined, or the mapped file); ``fields``
    holds per message ``channel``, ``log_time``, payload ``start`` and ``end`` (arrays).
    """

    buf: np.ndarray
    fields: dict
    schemas: dict[int, SchemaRecord]
    channels: dict[int, ChannelRecord]


class _Retry(Exception):
    """The summary's chunk index did not hold up: read again without skipping."""


# --------------------------------------------------------------------------- the file


@contextlib.contextmanager
def mapped(path: Path, compression: str = ""):  # noqa: ANN201 - context of uint8 array
    """The file's bytes as a read-only uint8 array (memory-mapped). ``compression="zstd"``
    (rosbag2 file-mode compression, ``.mcap.zstd``) decompresses it to a temporary file
    first."""
    with contextlib.ExitStack() as stack:
        try:
            fh = stack.enter_context(open(path, "rb"))
        except OSError as exc:
            raise CubliError(f"{path}: cannot open ({exc.strerror})") from None
        if compression == "zstd":
            fh = stack.enter_context(_zstd_file(path, fh))
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            yield np.empty(0, np.uint8)
            return
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            yield np.frombuffer(mm, dtype=np.uint8)
        finally:
            with contextlib.suppress(BufferError):
                mm.close()


@contextlib.contextmanager
def _zstd_file(path: Path, fh):  # noqa: ANN001, ANN202
    import zstandard

    what = f"{path}: a zstd-compressed rosbag2 file (file-mode compression)"
    with tempfile.TemporaryFile(prefix="cubli-") as tmp:
        dctx = zstandard.ZstdDecompressor()
        dobj, fed = dctx.decompressobj(), False
        try:
            while piece := fh.read(1 << 20):
                fed = True
                while piece:
                    tmp.write(dobj.decompress(piece))
                    piece = dobj.unused_data if dobj.eof else b""
                    if piece:  # a next frame
                        dobj = dctx.decompressobj()
        except zstandard.ZstdError as exc:
            raise CubliError(f"{what} that does not decompress ({exc})") from None
        if fed and not dobj.eof:
            raise CubliError(f"{what} whose zstd stream is cut: the file is incomplete")
        tmp.flush()
        yield tmp


def check_header(name: str, buf: np.ndarray) -> None:
    """Refuse a file without the magic bytes and a complete header record."""
    size = buf.size
    if size == 0:
        raise HeaderCut(f"{name}: empty file (not an MCAP file)")
    head = bytes(buf[:8])
    if head != MCAP_MAGIC:
        if size < 8 and MCAP_MAGIC.startswith(head):
            raise HeaderCut(f"{name}: cut inside its magic bytes ({size} bytes)")
        raise CubliError(f"{name}: not an MCAP file (no MCAP magic bytes)")
    if size < 17:
        raise HeaderCut(f"{name}: cut in its header ({size} bytes)")
    op, ln = struct.unpack_from("<BQ", memoryview(buf), 8)
    if op == OP_HEADER and ln > size - 17:
        raise HeaderCut(f"{name}: cut in its header record ({size} bytes)")


# --------------------------------------------------------------------------- scanning


def scan_file(name: str, buf: np.ndarray, want: Callable[[ChannelRecord], bool],
              salvage: bool, report: FileReport, consume: Callable[[Block], None],
              reset: Callable[[], None] | None = None) -> None:
    """Walk one mapped MCAP file, handing every block of wanted messages to ``consume``.

    ``want(channel)`` says whether a channel's messages are needed. Raises CubliError for
    damage that would cost wanted values (unless ``salvage``), and for a file that is not
    MCAP; ``report`` is filled in. ``reset`` (if given) is called before a second pass.
    """
    check_header(name, buf)
    info = summary_info(buf)
    index = summary_index(info, want) if reset is not None else None
    top = guided_top_walk(buf, info)
    if top is None:
        top = walk_records(buf, 8, buf.size, limit=1 << 62, stop_at_footer=True)
    try:
        seen = _scan(name, buf, top, want, salvage, report, consume, index,
                     info if salvage else None)
    except _Retry:
        reset()
        fresh = FileReport(report.file, report.size)
        report.__dict__.update(fresh.__dict__)
        report.notes.append("summary chunk index disagreed with the statistics: read whole")
        seen = _scan(name, buf, top, want, salvage, report, consume, None)
    _check_counts(name, info, want, seen, salvage, report)


def _check_counts(name: str, info: dict | None, want: Callable[[ChannelRecord], bool],
                  seen: dict[int, int], salvage: bool, report: FileReport) -> None:
    """Compare the wanted messages read with a CRC-checked summary's statistics: records
    lost to damage that no check saw (a chunk's opcode byte changed, so it reads as an
    unknown record; a record length that ends the walk early) must not pass silently.
    CubliError, or with ``salvage`` the loss counted in ``report.missing``."""
    if info is None or info["crc"] != "ok" or not info.get("counts"):
        return
    wanted = [cid for cid, ch in info["channels"].items() if want(ch)]
    short = {cid: info["counts"].get(cid, 0) - seen.get(cid, 0) for cid in wanted}
    lost = sum(n for n in short.values() if n > 0) - report.orphans - report.bad_times
    if lost <= 0 or report.refused or report.dropped_messages:
        return  # nothing missing, or the loss is reported already (salvage)
    if salvage:
        report.missing = lost
        return
    topics = sorted({info["channels"][c].topic for c, n in short.items() if n > 0})
    where = (f"; the record walk stops at byte {report.stopped_at} ({report.error})"
             if not report.complete else "")
    raise CubliError(
        f"{name}: the summary (CRC ok) lists {lost} more message(s) on {', '.join(topics)} "
        f"than the records hold: records were damaged{where}; nothing is read from a "
        "damaged file (--salvage reads what is left and reports the loss)")


class _State:
    """Schemas and channels met so far, and the wanted channel ids."""

    def __init__(self, want: Callable[[ChannelRecord], bool], report: FileReport) -> None:
        self.schemas: dict[int, SchemaRecord] = {}
        self.channels: dict[int, ChannelRecord] = {}
        self.wanted: set[int] = set()
        self.want, self.report = want, report
        self.seen: dict[int, int] = {}

    def record(self, mv: memoryview, op: int, pos: int, length: int) -> None:
        if op == OP_SCHEMA:
            sc = parse_schema(mv, pos, length)
            self.schemas[sc.id] = sc
        elif op == OP_CHANNEL:
            ch = parse_channel(mv, pos, length)
            self.channels[ch.id] = ch
            if self.want(ch):
                self.wanted.add(ch.id)
            else:
                self.wanted.discard(ch.id)
            self._note(ch)

    def _note(self, ch: ChannelRecord) -> None:
        sc = self.schemas.get(ch.schema_id)
        self.report.channels.setdefault(
            ch.topic, (sc.name if sc else "", ch.message_encoding, sc.encoding if sc else ""))

    def preset(self, schemas: dict, channels: dict) -> None:
        """Start from known schemas and channels (a summary's; their Channel records may
        sit in chunks that are skipped)."""
        self.schemas.update(schemas)
        for ch in channels.values():
            self.channels[ch.id] = ch
            if self.want(ch):
                self.wanted.add(ch.id)
            self._note(ch)

    def topics(self, ids: Iterator[int]) -> tuple[str, ...]:
        return tuple(sorted({self.channels[i].topic for i in ids if i in self.channels}))


def _scan(name: str, buf: np.ndarray, top, want, salvage: bool,  # noqa: ANN001
          report: FileReport, consume, index: dict | None,
          known: dict | None = None) -> dict[int, int]:
    """Walk the records (chunks batched); returns the wanted messages read per channel.
    ``known`` (salvage): the file's summary, whose channels are used if its CRC checks, so
    that messages after a dropped chunk holding the Channel records are still read."""
    mv = memoryview(buf)
    footer = top.op.size and top.op[-1] == OP_FOOTER
    report.complete = bool(footer)
    if not footer:
        report.stopped_at, report.error = top.stop, top.error or "no footer"
    st = _State(want, report)
    if index is not None:  # the summary's channels: which chunks may be skipped is known
        st.preset(index["schemas"], index["channels"])
    elif known is not None and known["crc"] == "ok" and known["channels"]:
        st.preset(known["schemas"], known["channels"])
    vouched_only = _check_data_crc(name, buf, top, salvage, report)
    chunks = _Chunks(name, mv, st, salvage, report, consume, top, index)
    for k, run_end in _events(top):
        if run_end < 0:  # chunk records among k .. -run_end - 1 (nothing else between)
            ks = k + np.flatnonzero(top.op[k:-run_end] == OP_CHUNK)
            chunks.add_run(ks, vouched_only)
            continue
        if run_end:  # top-level messages k .. run_end - 1
            chunks.flush()
            _top_messages(buf, top, k, run_end, st, report, consume, vouched_only)
            continue
        op, pos, ln = int(top.op[k]), int(top.pos[k]), int(top.length[k])
        if op == OP_CHUNK:
            chunks.add(k, pos, ln, vouched_only)
        elif op in (OP_SCHEMA, OP_CHANNEL):
            try:
                st.record(mv, op, pos, ln)
            except RecordError as exc:
                report.notes.append(f"record at byte {pos} unreadable ({exc})")
    chunks.flush()
    if index is not None and report.chunks_skipped:
        for cid in st.wanted:
            if index["counts"].get(cid, -1) != st.seen.get(cid, 0):
                raise _Retry
    return st.seen


def _events(top) -> list[tuple[int, int]]:  # noqa: ANN001 - a Walk
    """In file order: ``(k, 0)`` for every schema and channel record of the top walk,
    ``(k, end)`` for every run of top-level messages ``k .. end - 1``, ``(k, -end)`` for
    every run of chunk records ``k .. end - 1`` with no schema, channel or message record
    between them (the message index and other records need no visit)."""
    op = top.op
    recs = np.flatnonzero((op == OP_SCHEMA) | (op == OP_CHANNEL))
    msgs = np.flatnonzero(op == OP_MESSAGE)
    events = [(k, 0) for k in recs.tolist()]
    chunks = np.flatnonzero(op == OP_CHUNK)
    if chunks.size:
        other = np.cumsum((op == OP_SCHEMA) | (op == OP_CHANNEL) | (op == OP_MESSAGE))
        cut = np.flatnonzero(np.diff(other[chunks]) != 0)
        firsts = chunks[np.concatenate([[0], cut + 1])].tolist()
        lasts = (chunks[np.concatenate([cut, [chunks.size - 1]])] + 1).tolist()
        events += [(a, -b) for a, b in zip(firsts, lasts, strict=True)]
    if msgs.size:
        cut = np.flatnonzero(np.diff(msgs) != 1)
        firsts = msgs[np.concatenate([[0], cut + 1])].tolist()
        lasts = (msgs[np.concatenate([cut, [msgs.size - 1]])] + 1).tolist()
        events += list(zip(firsts, lasts, strict=True))
    return sorted(events)


def _check_data_crc(name: str, buf: np.ndarray, top, salvage: bool,  # noqa: ANN001
                    report: FileReport) -> bool:
    """Check the data-section CRC (before any value is read). Returns True if only chunks
    with a CRC of their own may be used (salvage after a mismatch)."""
    ends = np.flatnonzero(top.op == OP_DATA_END)
    if not ends.size:
        report.data_crc = "absent" if report.complete else "not reached"
        return False
    pos = int(top.pos[ends[0]])
    if int(top.length[ends[0]]) < 4:
        return False
    (crc,) = struct.unpack_from("<I", memoryview(buf), pos + 9)
    if crc == 0:
        report.data_crc = "absent"
        return False
    got = crc32(memoryview(buf)[:pos])
    if got == crc:
        report.data_crc = "ok"
        return False
    report.data_crc = "mismatch"
    if not salvage:
        raise CubliError(
            f"{name}: data-section CRC mismatch (stored {crc:#010x}, computed {got:#010x}): "
            "the file is damaged; --salvage keeps only the chunks whose own CRC checks")
    return True


def _top_messages(buf: np.ndarray, top, a: int, b: int, st: _State,  # noqa: ANN001
                  report: FileReport, consume, vouched_only: bool) -> None:
    """Top-level (unchunked) message records ``a..b`` of the top walk, in blocks."""
    if vouched_only:
        report.dropped_messages += b - a
        return
    for lo in range(a, b, RUN_MESSAGES):
        hi = min(b, lo + RUN_MESSAGES)
        _emit(buf, top.pos[lo:hi], top.length[lo:hi], st, report, consume)


def _emit(buf: np.ndarray, pos: np.ndarray, length: np.ndarray, st: _State,
          report: FileReport, consume) -> None:  # noqa: ANN001
    """Hand the wanted ones of message records ``pos`` to ``consume``."""
    f = message_fields(buf, pos, length)
    ok = f["valid"]
    known = id_table(st.channels)[f["channel"]]
    report.orphans += int(np.count_nonzero(ok & ~known))
    late = f["log_time"] >= np.uint64(1 << 63)
    report.bad_times += int(np.count_nonzero(ok & known & late))
    good = ok & known & ~late
    report.messages += int(np.count_nonzero(good))
    sel = good & id_table(st.wanted)[f["channel"]]
    if not np.any(sel):
        return
    fields = {k: v[sel] for k, v in f.items() if k != "valid"}
    counts = np.bincount(fields["channel"], minlength=1)
    for cid in np.flatnonzero(counts).tolist():
        st.seen[cid] = st.seen.get(cid, 0) + int(counts[cid])
    consume(Block(buf, fields, st.schemas, st.channels))


# --------------------------------------------------------------------------- chunks


@dataclass
class _Part:
    """Decompressed chunks joined (file order): their top-walk record numbers ``ks`` (-1:
    not from the top walk), ``sizes`` and record ``limits`` (arrays); ``head`` is the
    header of a single chunk if at hand (else parsed again if needed)."""

    data: bytes
    ks: np.ndarray
    sizes: np.ndarray
    limits: np.ndarray
    head: ChunkHeader | None = None


class _Chunks:
    """Chunks of one file: checked, decompressed, batched into blocks."""

    def __init__(self, name: str, mv: memoryview, st: _State, salvage: bool,
                 report: FileReport, consume, top, index: dict | None) -> None:  # noqa: ANN001
        self.name, self.mv, self.st, self.salvage = name, mv, st, salvage
        self.report, self.consume, self.top, self.index = report, consume, top, index
        self.pending: list[_Part] = []
        self.bytes = 0

    def add(self, k: int | None, pos: int, ln: int, vouched_only: bool) -> None:
        """The chunk record number ``k`` of the top walk."""
        self.report.chunks += 1
        try:
            head = parse_chunk(self.mv, pos, ln)
        except RecordError as exc:
            self.refuse(k, ChunkHeader(pos, 0, 0, "", pos, ln), str(exc))
            return
        if self.index is not None and pos in self.index["chunks"] \
                and not (self.index["chunks"][pos] & self.st.wanted) \
                and not self._may_define_channels(pos):
            self.report.chunks_skipped += 1
            return
        if vouched_only and head.crc == 0:
            self.refuse(k, head, "no CRC of its own, and the data-section CRC failed")
            return
        try:
            check_plausible(head)
            data = self._decompress(head)
        except RecordError as exc:
            self.refuse(k, head, str(exc))
            return
        self.report.chunks_read += 1
        self.report.crc_checked += head.crc != 0
        part = _Part(data, np.array([-1 if k is None else k]), np.array([len(data)]),
                     np.array([record_limit(head)]), head)
        if len(data) >= ALONE_BYTES:  # big enough on its own: no copy into a batch
            self.flush()
            self.pending.append(part)
            self.flush()
            return
        self._append(part)

    def _append(self, part: _Part) -> None:
        self.pending.append(part)
        self.bytes += len(part.data)
        if self.bytes >= BLOCK_BYTES:
            self.flush()

    def add_run(self, ks: np.ndarray, vouched_only: bool) -> None:
        """The chunk records ``ks`` of the top walk (in file order), their headers read at
        once (:func:`chunk_headers`). Regular small chunks of one compression in a row are
        decompressed and their sizes and CRCs checked a batch at a time, in a few C calls
        (:func:`decompress_batch`; a batch that fails goes chunk by chunk); every other
        chunk (irregular, large, without CRC after a data-section CRC failure, skippable by
        the summary, or failing a check) goes through :meth:`add`, which words any
        refusal."""
        pos, ln = self.top.pos[ks], self.top.length[ks]
        buf = np.frombuffer(self.mv, np.uint8)
        h = chunk_headers(buf, pos, ln)
        if self.index is not None:  # chunks the summary shows to hold no wanted channel
            skip = h["regular"] & self.index["map"].skippable(
                pos, id_table(self.st.wanted), id_table(self.st.channels))
            n = int(np.count_nonzero(skip))
            self.report.chunks += n
            self.report.chunks_skipped += n
            keep = np.flatnonzero(~skip)
            ks, pos, ln = ks[keep], pos[keep], ln[keep]
            h = {key: v[keep] for key, v in h.items()}
            if not ks.size:
                return
        fast = h["regular"] & (h["usize"] < ALONE_BYTES)
        if vouched_only:
            fast &= h["crc"] != 0
        h["k"], h["pos"], h["length"], h["fast"] = ks, pos, ln, fast
        lz4 = h["comp"] == 2
        h["batch_start"], h["batch_length"] = h["data_start"], h["data_length"]
        if np.any(lz4):  # lz4 frames of one block: the blocks are batched
            ok, bstart, blen = lz4_blocks(buf, h["data_start"], h["data_length"], h["usize"])
            lz4 &= ok
            h["batch_start"] = np.where(lz4, bstart, h["data_start"])
            h["batch_length"] = np.where(lz4, blen, h["data_length"])
        group = np.where(fast & (h["usize"] > 0) & ((h["comp"] != 2) | lz4), h["comp"], -1)
        cut = np.flatnonzero(np.diff(group) != 0) + 1
        for a, b in zip([0, *cut.tolist()], [*cut.tolist(), ks.size], strict=True):
            if group[a] < 0:
                self._one_by_one(h, a, b, vouched_only)
                continue
            blocks = np.cumsum(h["usize"][a:b]) // BLOCK_BYTES  # batches of BLOCK_BYTES
            sub = a + np.flatnonzero(np.diff(blocks) != 0) + 1
            for lo, hi in zip([a, *sub.tolist()], [*sub.tolist(), b], strict=True):
                self._batch(h, lo, hi, vouched_only)

    def _batch(self, h: dict, a: int, b: int, vouched_only: bool) -> None:
        """Chunks ``a .. b - 1`` of the run ``h`` (regular, small, one compression) in one
        batch (:func:`decompress_batch`), or one by one if the batch fails a check."""
        usize, crc = h["usize"][a:b], h["crc"][a:b]
        data = decompress_batch(self.mv, int(h["comp"][a]), h["batch_start"][a:b],
                                h["batch_length"][a:b], usize, crc)
        if data is None:
            self._one_by_one(h, a, b, vouched_only)
            return
        self.report.chunks += b - a
        self.report.chunks_read += b - a
        self.report.crc_checked += int(np.count_nonzero(crc))
        part = _Part(data, h["k"][a:b], usize, h["limit"][a:b])
        if len(data) < BLOCK_BYTES // 2:
            self._append(part)
            return
        self.flush()  # a block of its own (no copy into a larger one)
        self.pending.append(part)
        self.flush()

    def _one_by_one(self, h: dict, a: int, b: int, vouched_only: bool) -> None:
        """Chunks ``a .. b - 1`` of the run ``h``: each fast one decompressed and its size
        and CRC checked in a tight loop, every other one (or one failing) by :meth:`add`."""
        zstd, mv = zstd_context(), self.mv
        read = checked = 0
        cols = [h[key][a:b].tolist() for key in ("k", "fast", "pos", "length", "comp",
                                                   "data_start", "data_length", "usize",
                                                   "crc", "limit")]
        got: list[tuple[bytes, int, int, int]] = []  # (data, k, size, limit) not yet handed on
        try:
            for k, ok, p, n, comp, a0, m, us, crc, lim in zip(*cols, strict=True):
                data = None
                if ok:
                    try:
                        data = (zstd.decompress(mv[a0:a0 + m], max_output_size=max(us, 1))
                                if comp == 1 else bytes(mv[a0:a0 + m]) if comp == 0 else None)
                    except Exception:  # noqa: BLE001 - worded by add() below
                        data = None
                if data is None or len(data) != us or (crc and crc32(data) != crc):
                    self._append_parts(got)
                    self.add(k, p, n, vouched_only)  # the careful path (and its refusal)
                    continue
                read += 1
                checked += crc != 0
                got.append((data, k, us, lim))
                if len(got) >= 4096:
                    self._append_parts(got)
            self._append_parts(got)
        finally:  # (a flush may refuse a chunk of the batch and report it)
            self.report.chunks += read
            self.report.chunks_read += read
            self.report.crc_checked += checked

    def _append_parts(self, got: list) -> None:
        """Hand on the chunks ``got`` (data, k, size, limit) as one part; empties it."""
        if got:
            data, k, us, lim = zip(*got, strict=True)
            self._append(_Part(b"".join(data), np.array(k), np.array(us), np.array(lim)))
            got.clear()

    def _head(self, k: int) -> ChunkHeader:
        """The header of chunk record ``k`` of the top walk (parsed again)."""
        return parse_chunk(self.mv, int(self.top.pos[k]), int(self.top.length[k]))

    def _may_define_channels(self, pos: int) -> bool:
        # channels of the summary are all known up front only if every id is defined
        return bool(self.index["chunks"][pos] - set(self.st.channels))

    def _decompress(self, head: ChunkHeader) -> bytes:
        data = self.mv[head.data_start:head.data_start + head.data_length]
        if head.uncompressed_size <= PIECE_BYTES:
            out = decompress_whole(head, data)
            if head.crc != 0 and crc32(out) != head.crc:
                raise RecordError(f"CRC mismatch (stored {head.crc:#010x}, computed "
                                  f"{crc32(out):#010x})")
            return out
        return stream_chunk(head, data, self.st)

    def refuse(self, k: int | None, head: ChunkHeader, reason: str) -> None:
        """Record a failed chunk; raise unless salvaging or it held no wanted channel."""
        self.flush()  # the channels defined in the chunks before it, to name its topics
        ids, count = self._indexed(k)
        c = RefusedChunk(head.offset, head.data_length, reason, self.st.topics(iter(ids)),
                         count if ids else None)
        known = bool(ids) and all(i in self.st.channels for i in ids)
        harmless = known and not (ids & self.st.wanted)
        if not self.salvage and not harmless:
            raise CubliError(
                f"{self.name}: {c.describe()}; no value is taken from a damaged chunk "
                "(--salvage drops it and reads the rest)")
        self.report.refused.append(c)

    def _indexed(self, k: int | None) -> tuple[set[int], int]:
        """Channel ids and message count of the MessageIndex records after chunk ``k``."""
        ids: set[int] = set()
        count = 0
        if k is None:
            return ids, count
        pos = int(self.top.pos[k])
        if self.index is not None and pos in self.index["chunks"]:
            ids |= self.index["chunks"][pos]
        j = k + 1
        while j < self.top.op.size and self.top.op[j] == OP_MESSAGE_INDEX:
            with contextlib.suppress(RecordError):
                cid, n = parse_message_index(self.mv, int(self.top.pos[j]),
                                             int(self.top.length[j]))
                ids.add(cid)
                count += n
            j += 1
        return ids, count

    def _walk(self, ks: np.ndarray, buf: np.ndarray, starts: np.ndarray, limit: int):  # noqa: ANN202
        """The records of the joined chunks: guided by their message indexes where the
        chunks are large enough to gain from it (:func:`walk_indexed`), else walked."""
        if buf.size >= INDEXED_WALK_BYTES * ks.size:
            offs = self._index_offsets(ks, starts)
            if offs is not None:
                w = walk_indexed(buf, 0, buf.size, offs, limit)
                if w is not None:
                    return w
        return walk_records(buf, 0, buf.size, limit=limit)

    def _index_offsets(self, ks: np.ndarray, starts: np.ndarray) -> np.ndarray | None:
        """Record offsets (in the joined buffer) the chunks' MessageIndex records list."""
        parts = []
        top = self.top
        for k, base in zip(ks.tolist(), starts.tolist(), strict=True):
            if k < 0:
                return None
            j, found = k + 1, False
            while j < top.op.size and top.op[j] == OP_MESSAGE_INDEX:
                pos, ln = int(top.pos[j]), int(top.length[j])
                (nbytes,) = struct.unpack_from("<I", self.mv, pos + 11) if ln >= 6 else (1,)
                if nbytes % 16 == 0 and nbytes <= ln - 6:
                    pairs = np.frombuffer(self.mv, "<u8", nbytes // 8, pos + 15)
                    parts.append((pairs[1::2] & np.uint64((1 << 62) - 1)).astype(np.int64)
                                 + base)
                    found = True
                j += 1
            if not found:
                return None
        return np.concatenate(parts) if parts else None

    def flush(self) -> None:
        """Walk the pending chunks at once and hand their wanted messages on."""
        if not self.pending:
            return
        pending, self.pending, self.bytes = self.pending, [], 0
        joined = pending[0].data if len(pending) == 1 else b"".join(p.data for p in pending)
        buf = np.frombuffer(joined, dtype=np.uint8)
        ks = np.concatenate([p.ks for p in pending])
        sizes = np.concatenate([p.sizes for p in pending])
        limits = np.concatenate([p.limits for p in pending])
        starts = np.concatenate([[0], np.cumsum(sizes[:-1])]).astype(np.int64)
        if not sizes.any():  # chunks of no bytes (valid, nothing in them)
            return
        w = self._walk(ks, buf, starts, int(limits.sum()))
        per = np.bincount(np.searchsorted(starts, w.pos, side="right") - 1,
                          minlength=ks.size)
        full = starts[sizes > 0]  # an empty chunk starts where the next one does (or at the end)
        at = np.minimum(np.searchsorted(w.pos, full), max(w.pos.size - 1, 0))
        aligned = w.pos.size > 0 and bool(np.all(w.pos[at] == full))
        if w.error or not aligned or np.any(per > limits):
            if ks.size == 1:
                k = int(ks[0])
                head = pending[0].head or self._head(k)
                reason = (too_many_records(head, int(limits[0])) if per[0] > limits[0] else
                          f"its records do not fill it ({w.error or 'misaligned'})")
                self.report.chunks_read -= 1
                self.refuse(None if k < 0 else k, head, reason)
                return
            for p in pending:  # find the bad one(s)
                ends = np.cumsum(p.sizes).tolist()
                for j, (lo, hi) in enumerate(zip([0, *ends[:-1]], ends, strict=True)):
                    self.pending = [p if p.ks.size == 1 else _Part(
                        p.data[lo:hi], p.ks[j:j + 1], p.sizes[j:j + 1], p.limits[j:j + 1])]
                    self.flush()
            return
        mv = memoryview(buf)
        for j in np.flatnonzero((w.op == OP_SCHEMA) | (w.op == OP_CHANNEL)).tolist():
            try:
                self.st.record(mv, int(w.op[j]), int(w.pos[j]), int(w.length[j]))
            except RecordError as exc:
                self.report.notes.append(f"record in a chunk unreadable ({exc})")
        m = w.op == OP_MESSAGE
        _emit(buf, w.pos[m], w.length[m], self.st, self.report, self.consume)


def example_chunks(name: str, buf: np.ndarray, offsets: set[int], info: dict,
                   report: FileReport, consume: Callable[[Block], None]) -> None:
    """Decompress (checked) only the chunks at ``offsets`` and hand all their messages to
    ``consume``; ``info`` is the file's :func:`summary_info` (its channels are known)."""
    mv = memoryview(buf)
    st = _State(lambda ch: True, report)
    st.preset(info["schemas"], info["channels"])
    chunks = _Chunks(name, mv, st, True, report, consume, None, None)
    for off in sorted(offsets):
        if off + 9 > buf.size or buf[off] != OP_CHUNK:
            continue
        (ln,) = struct.unpack_from("<Q", mv, off + 1)
        if ln <= buf.size - off - 9:
            chunks.add(None, off, ln, False)
    chunks.flush()
