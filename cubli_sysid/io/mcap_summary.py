"""The summary section of an MCAP file, read vectorised: channels, statistics, chunk index.

:func:`summary_info` checks the summary's CRC and walks its records
(:func:`cubli_sysid.io.mcap_records.walk_records`); the chunk index records, one per chunk,
are read at once (:func:`_chunk_indexes`), so a file of many small chunks costs no Python
step per chunk here. :func:`guided_top_walk` walks the data section guided by the offsets
the summary lists; :func:`summary_index` says which chunks may be skipped.
"""

from __future__ import annotations

import struct
import zlib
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
    parse_channel,
    parse_schema,
    walk_indexed,
    walk_records,
)


def summary_info(buf: np.ndarray, chunks: bool = True) -> dict | None:
    """The summary section of a complete file: ``schemas``, ``channels`` (records),
    ``chunks`` (chunk offset -> {channel id: message index offset}), ``counts``
    (statistics: messages per channel), ``channel_count`` (statistics) and ``crc``
    (``"ok"`` or ``"absent"``); None if the file has no usable summary (no footer, no
    statistics or chunk index, a summary CRC that fails, or a malformed record in it)."""
    mv = memoryview(buf)
    fpos = buf.size - 8 - 29
    if fpos < 8 or buf[fpos] != OP_FOOTER or bytes(buf[-8:]) != MCAP_MAGIC:
        return None
    s_start, _so, crc = struct.unpack_from("<QQI", mv, fpos + 9)
    if s_start < 8 or s_start > fpos:
        return None
    if crc != 0 and zlib.crc32(mv[s_start:fpos + 9 + 16]) != crc:
        return None
    w = walk_records(buf, s_start, fpos, limit=1 << 40)
    if w.error or w.stop != fpos:
        return None
    out: dict = {"schemas": {}, "channels": {}, "chunks": {}, "counts": None,
                 "crc": "ok" if crc else "absent", "summary_start": int(s_start)}
    if chunks:
        got = _chunk_indexes(buf, w)
        if got is None:
            return None
        out["chunks"], out["listed_offsets"] = got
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


def _chunk_indexes(buf: np.ndarray, w) -> tuple[Mapping, np.ndarray] | None:  # noqa: ANN001
    """Chunk offset -> {channel id: message index offset} of every ChunkIndex record of
    the summary walk ``w`` (a Walk), read vectorised (None if one is malformed), and every
    chunk and message index offset listed (an array)."""
    sel = np.flatnonzero(w.op == OP_CHUNK_INDEX)
    if not sel.size:
        return {}, np.empty(0, np.int64)
    pos, ln = w.pos[sel], w.length[sel]
    if np.any(ln < 36):
        return None
    rows = byte_rows(buf, pos + 9 + 16, 20)  # chunk offset, length, index map length
    off = byte_column(rows, 0, "<u8").astype(np.int64)
    mlen = byte_column(rows, 16, "<u4").astype(np.int64)
    if np.any(mlen % 10) or np.any(36 + mlen > ln):
        return None
    cnt = mlen // 10
    first = np.repeat(np.cumsum(cnt) - cnt, cnt)
    at = np.repeat(pos + 9 + 36, cnt) + 10 * (np.arange(int(cnt.sum())) - first)
    entries = byte_rows(buf, at, 10)  # channel id, message index offset
    cids = byte_column(entries, 0, "<u2")
    mis = byte_column(entries, 2, "<u8")
    listed = np.empty(off.size + mis.size, np.int64)  # each chunk, then its indexes
    first_mi = np.arange(off.size) + np.cumsum(cnt) - cnt  # where each chunk's run starts
    is_chunk = np.zeros(listed.size, bool)
    is_chunk[first_mi] = True
    listed[is_chunk] = off
    listed[~is_chunk] = np.minimum(mis, np.uint64(1 << 62)).astype(np.int64)
    return ChunkMap(off, cnt, cids, mis), listed


class ChunkMap(Mapping):
    """Chunk offset -> {channel id: message index offset}, built on first use (a file of
    small chunks has hundreds of thousands; the read of all channels needs none of them).
    """

    def __init__(self, off: np.ndarray, cnt: np.ndarray, cids: np.ndarray,
                 mis: np.ndarray) -> None:
        self._parts = (off, cnt, cids, mis)
        self._dict: dict[int, dict[int, int]] | None = None

    def _d(self) -> dict[int, dict[int, int]]:
        if self._dict is None:
            off, cnt, cids, mis = self._parts
            cl, ml = cids.tolist(), mis.tolist()
            out: dict[int, dict[int, int]] = {}
            k = 0
            for o, c in zip(off.tolist(), cnt.tolist(), strict=True):
                out[o] = dict(zip(cl[k:k + c], ml[k:k + c], strict=True))
                k += c
            self._dict = out
        return self._dict

    def __bool__(self) -> bool:
        return self._parts[0].size > 0

    def skippable(self, offsets: np.ndarray, wanted: np.ndarray, known: np.ndarray
                  ) -> np.ndarray:
        """True for each chunk offset of ``offsets`` that the index lists with channels all
        ``known`` and none ``wanted`` (lookup tables over channel ids, as
        :func:`cubli_sysid.io.mcap_records.id_table` makes them); all False if the index
        lists a chunk twice."""
        off, cnt, cids, _mis = self._parts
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
    w = walk_indexed(buf, 8, info["summary_start"], info["listed_offsets"], 1 << 62)
    if w is None:
        return None
    fpos = buf.size - 8 - 29
    return Walk(np.append(w.pos, fpos), np.append(w.op, np.uint8(OP_FOOTER)),
                np.append(w.length, 20), fpos + 29, "")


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
