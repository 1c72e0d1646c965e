"""The summary section of an MCAP file, read vectorised: channels, statistics, chunk index.

:func:`summary_info` checks the summary's CRC and walks its records
(:func:`cubli_sysid.io.mcap_records.walk_records`; without the chunk index, its group is
skipped by the summary offsets); the chunk index records, one per chunk, are read at once
(:func:`_chunk_indexes`; their channel maps when first needed), so a file of many small
chunks costs no Python step per chunk here. :func:`guided_top_walk` walks the data section
guided by the chunk and message index offsets the summary lists; :func:`summary_index`
says which chunks may be skipped.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator, Mapping

import numpy as np

from cubli_sysid.io.mcap_common import MCAP_MAGIC
from cubli_sysid.io.mcap_records import (
    OP_CHANNEL,
    OP_CHUNK_INDEX,
    OP_FOOTER,
    OP_SCHEMA,
    OP_STATISTICS,
    ChannelRecord,
    RecordError,
    Walk,
    byte_column,
    byte_rows,
    crc32,
    parse_channel,
    parse_schema,
    walk_indexed,
    walk_records,
)

OP_SUMMARY_OFFSET = 0x0E


def summary_info(buf: np.ndarray, chunks: bool = True) -> dict | None:
    """The summary section of a complete file: ``schemas``, ``channels`` (records),
    ``chunks`` (chunk offset -> {channel id: message index offset}), ``counts``
    (statistics: messages per channel), ``channel_count`` (statistics) and ``crc``
    (``"ok"`` or ``"absent"``); None if the file has no usable summary (no footer, no
    statistics or chunk index, a summary CRC that fails, or a malformed record in it;
    with ``chunks=False`` the chunk index group is skipped by the summary offsets where
    they fit, and its records are not checked)."""
    mv = memoryview(buf)
    fpos = buf.size - 8 - 29
    if fpos < 8 or buf[fpos] != OP_FOOTER or bytes(buf[-8:]) != MCAP_MAGIC:
        return None
    s_start, so_start, crc = struct.unpack_from("<QQI", mv, fpos + 9)
    if s_start < 8 or s_start > fpos:
        return None
    if crc != 0 and crc32(mv[s_start:fpos + 9 + 16]) != crc:
        return None
    w = _summary_walk(buf, s_start, so_start, fpos, chunks)
    if w is None:
        return None
    out: dict = {"schemas": {}, "channels": {}, "chunks": {}, "counts": None,
                 "crc": "ok" if crc else "absent", "summary_start": int(s_start)}
    if chunks:
        out["chunks"] = _chunk_indexes(buf, w)
        if out["chunks"] is None:
            return None
    try:
        for j in np.flatnonzero(w.op != OP_CHUNK_INDEX).tolist():
            op, pos, ln = int(w.op[j]), int(w.pos[j]), int(w.length[j])
            if op == OP_STATISTICS and ln >= 46:
                out["counts"] = dict(_u16_map(mv, pos + 9 + 42, pos + 9 + ln))
                (out["channel_count"],) = struct.unpack_from("<I", mv, pos + 9 + 10)
            elif op == OP_SCHEMA:
                sc = parse_schema(mv, pos, ln)
                out["schemas"][sc.id] = sc
            elif op == OP_CHANNEL:
                ch = parse_channel(mv, pos, ln)
                out["channels"][ch.id] = ch
    except RecordError:
        return None
    if out["counts"] is None or (chunks and not out["chunks"]
                                 and sum(out["counts"].values())):
        return None
    return out


def _summary_walk(buf: np.ndarray, s_start: int, so_start: int, fpos: int, chunks: bool
                  ) -> Walk | None:
    """The records of the summary section (``s_start`` to the footer at ``fpos``); without
    ``chunks``, those of the chunk index group that the summary offsets list are skipped
    (a file of small chunks has one there per chunk). None if the records do not fit."""
    ranges = None if chunks else _around_chunk_indexes(buf, s_start, so_start, fpos)
    for todo in ([ranges] if ranges else []) + [[(s_start, fpos)]]:
        walks = [walk_records(buf, a, b, limit=1 << 40) for a, b in todo]
        if all(not w.error and w.stop == b for w, (_a, b) in zip(walks, todo, strict=True)):
            return Walk(*(np.concatenate([getattr(w, k) for w in walks])
                          for k in ("pos", "op", "length")), fpos, "")
    return None


def _around_chunk_indexes(buf: np.ndarray, s_start: int, so_start: int, fpos: int
                          ) -> list[tuple[int, int]] | None:
    """The byte ranges of the summary section around its chunk index group(s), by its
    summary offset records; None without them, or if they do not fit the section."""
    if not s_start < so_start < fpos:
        return None
    w = walk_records(buf, so_start, fpos, limit=1 << 12)
    if w.error or w.stop != fpos or np.any(w.op != OP_SUMMARY_OFFSET) or np.any(w.length < 17):
        return None
    mv = memoryview(buf)
    groups = [struct.unpack_from("<BQQ", mv, p + 9) for p in w.pos.tolist()]
    ranges, at = [], s_start
    for a, n in sorted((a, n) for op, a, n in groups if op == OP_CHUNK_INDEX and n):
        if a < at or a + n > so_start or buf[a] != OP_CHUNK_INDEX:
            return None
        ranges.append((at, a))
        at = a + n
    return ranges + [(at, fpos)]


def _chunk_indexes(buf: np.ndarray, w) -> Mapping | None:  # noqa: ANN001 - a Walk
    """Chunk offset -> {channel id: message index offset} of every ChunkIndex record of
    the summary walk ``w`` (a :class:`ChunkMap`, whose maps are read when first needed);
    None if a record is malformed."""
    sel = np.flatnonzero(w.op == OP_CHUNK_INDEX)
    if not sel.size:
        return {}
    pos, ln = w.pos[sel], w.length[sel]
    if np.any(ln < 36):
        return None
    rows = byte_rows(buf, pos + 9 + 16, 20)  # chunk offset, length, index map length
    off = byte_column(rows, 0, "<u8").view("<i8")  # (one past 2**63: out of range)
    mlen = byte_column(rows, 16, "<u4").astype(np.int64)
    if np.any(mlen % 10) or np.any(36 + mlen > ln):
        return None
    return ChunkMap(buf, off, pos, mlen // 10)


class ChunkMap(Mapping):
    """Chunk offset -> {channel id: message index offset}, built on first use (a file of
    small chunks has hundreds of thousands; the read of all channels needs none of them),
    from the ChunkIndex records at ``pos`` of ``buf`` (``cnt`` map entries each).
    """

    def __init__(self, buf: np.ndarray, off: np.ndarray, pos: np.ndarray,
                 cnt: np.ndarray) -> None:
        self._where = (buf, pos)
        self._off, self._cnt = off, cnt
        self._entries: tuple[np.ndarray, np.ndarray] | None = None
        self._dict: dict[int, dict[int, int]] | None = None

    def _maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Channel ids and message index offsets of all map entries (one gather)."""
        if self._entries is None:
            (buf, pos), cnt = self._where, self._cnt
            before = np.cumsum(cnt) - cnt  # entries of the records before each
            at = np.repeat(pos + 9 + 36 - 10 * before, cnt) + 10 * np.arange(before[-1]
                                                                            + cnt[-1])
            entries = byte_rows(buf, at, 10)  # channel id, message index offset
            self._entries = byte_column(entries, 0, "<u2"), byte_column(entries, 2, "<u8")
        return self._entries

    def listed(self) -> np.ndarray:
        """Every chunk offset and message index offset listed, in index order (each chunk,
        then its message indexes)."""
        mis, n = self._maps()[1], self._off.size
        out = np.empty(n + mis.size, np.int64)
        at = np.repeat(np.arange(1, n + 1), self._cnt)  # index j of chunk i's: i + 1 + j
        at += np.arange(mis.size)
        out[at] = np.minimum(mis, np.uint64(1 << 62)).astype(np.int64)
        out[np.arange(n) + np.cumsum(self._cnt) - self._cnt] = self._off
        return out

    def _d(self) -> dict[int, dict[int, int]]:
        if self._dict is None:
            off, cnt, (cids, mis) = self._off, self._cnt, self._maps()
            cl, ml = cids.tolist(), mis.tolist()
            out: dict[int, dict[int, int]] = {}
            k = 0
            for o, c in zip(off.tolist(), cnt.tolist(), strict=True):
                out[o] = dict(zip(cl[k:k + c], ml[k:k + c], strict=True))
                k += c
            self._dict = out
        return self._dict

    def __bool__(self) -> bool:
        return self._off.size > 0

    def skippable(self, offsets: np.ndarray, wanted: np.ndarray, known: np.ndarray
                  ) -> np.ndarray:
        """True for each chunk offset of ``offsets`` that the index lists with channels all
        ``known`` and none ``wanted`` (lookup tables over channel ids, as
        :func:`cubli_sysid.io.mcap_records.id_table` makes them); all False if the index
        lists a chunk twice."""
        off, cnt, (cids, _mis) = self._off, self._cnt, self._maps()
        offsets = np.asarray(offsets, np.int64)
        order = np.argsort(off, kind="stable")
        so = off[order]
        if not so.size or np.any(so[1:] == so[:-1]):
            return np.zeros(offsets.size, bool)
        hit = np.bincount(np.repeat(np.arange(off.size), cnt)[wanted[cids] | ~known[cids]],
                          minlength=off.size) > 0  # a wanted or not yet defined channel
        j = np.minimum(np.searchsorted(so, offsets), so.size - 1)
        return (so[j] == offsets) & ~hit[order[j]]

    def __getitem__(self, key: int) -> dict[int, int]:
        return self._d()[key]

    def __iter__(self) -> Iterator[int]:
        return iter(self._d())

    def __len__(self) -> int:
        return len(self._d())


def guided_top_walk(buf: np.ndarray, info: dict | None):  # noqa: ANN202 - Walk or None
    """The records of the data section (header to the summary), guided by the offsets of
    the chunks and message indexes the summary lists (:func:`walk_indexed`); None
    without a usable summary. The footer is appended (the summary was checked)."""
    if info is None or not info["chunks"]:
        return None
    fpos = buf.size - 8 - 29
    footer = Walk(np.array([fpos]), np.array([OP_FOOTER], np.uint8), np.array([20]),
                  fpos + 29, "")
    return walk_indexed(buf, 8, info["summary_start"], info["chunks"].listed(), 1 << 62,
                        then=footer)


def summary_index(info: dict | None, want: Callable[[ChannelRecord], bool]) -> dict | None:
    """Chunk offset -> channel ids, with the statistics' counts, from a summary whose CRC
    checks, if some of its channels are not wanted (None otherwise: then no chunk is
    skipped)."""
    if info is None or info["crc"] != "ok" or not info["channels"] or not info["chunks"] \
            or all(want(ch) for ch in info["channels"].values()):
        return None
    return {"chunks": _ChunkSets(info["chunks"]), "map": info["chunks"],
            "counts": info["counts"], "schemas": info["schemas"],
            "channels": info["channels"]}


class _ChunkSets(Mapping):
    """Chunk offset -> set of channel ids, from a :class:`ChunkMap` (built on first use)."""

    def __init__(self, chunks: Mapping) -> None:
        self._chunks = chunks

    def __getitem__(self, key: int) -> set[int]:
        return set(self._chunks[key])

    def __contains__(self, key: object) -> bool:
        return key in self._chunks

    def __iter__(self) -> Iterator[int]:
        return iter(self._chunks)

    def __len__(self) -> int:
        return len(self._chunks)


def _u16_map(mv: memoryview, at: int, end: int) -> list[tuple[int, int]]:
    """A map<uint16, uint64> (uint32 byte length, then 10-byte entries)."""
    if at + 4 > end:
        raise RecordError("map length cut")
    (n,) = struct.unpack_from("<I", mv, at)
    if n % 10 or n > end - at - 4:
        raise RecordError("bad map")
    return [struct.unpack_from("<HQ", mv, at + 4 + 10 * i) for i in range(n // 10)]


__all__ = ["guided_top_walk", "summary_index", "summary_info"]
