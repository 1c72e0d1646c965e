"""Signals of a channel map from MCAP logs: every file scanned, checked and decoded.

:func:`read_mcap_signals` is what ``estimate`` runs for MCAP logs and rosbag2 bags: per file
(:func:`cubli_sysid.io.rosbag2.log_files`) it scans the records
(:func:`cubli_sysid.io.mcap_scan.scan_file`: CRCs, sizes, framing), decodes the wanted
topics (:class:`cubli_sysid.io.mcap_decode.BlockDecoder`) and reports what it did
(:class:`cubli_sysid.io.mcap_scan.FileReport`: reader path, chunks read, refused and why).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.io.channels import LOG_TIME, Channel, ChannelMap
from cubli_sysid.io.mcap_common import RawSignal
from cubli_sysid.io.mcap_decode import BlockDecoder, NotFast
from cubli_sysid.io.mcap_scan import FileReport, HeaderCut, mapped, scan_file
from cubli_sysid.io.mcap_summary import summary_info
from cubli_sysid.io.rosbag2 import LogFile, log_files


@dataclass(frozen=True)
class McapSignals:
    """What :func:`read_mcap_signals` read: the signals and one report per file."""

    signals: dict[str, RawSignal]
    reports: tuple[FileReport, ...]


def _size(p: Path) -> int:
    try:
        return p.stat().st_size
    except OSError:
        return 0


def _json_expected(buf: np.ndarray, by_topic: dict[str, list[Channel]]) -> int:
    """JSON messages of the wanted topics: the summary's statistics, or for a file without
    them a bound from its size (a message record takes at least 32 bytes)."""
    info = summary_info(buf, chunks=False)
    if info is None or info.get("counts") is None:
        return int(buf.size) // 32
    return sum(int(n) for cid, n in info["counts"].items()
               if (ch := info["channels"].get(cid)) is not None and ch.topic in by_topic
               and ch.message_encoding == "json")


def read_file_signals(f: LogFile, by_topic: dict[str, list[Channel]], salvage: bool,
                      mode: str) -> tuple[FileReport, BlockDecoder | None]:
    """Scan and decode one file. Returns its report and decoder (None if the file was the
    empty or header-cut last file of a bag, skipped with a warning)."""
    report = FileReport(f.name, _size(f.path))
    dec = BlockDecoder(f.name, by_topic, mode, f.message_compression, report)
    try:
        if not f.path.is_file():
            raise HeaderCut(f"{f.name}: listed in the bag's metadata.yaml but missing")
        with mapped(f.path, f.file_compression) as buf:
            report.size = int(buf.size) if f.file_compression else report.size
            dec.json_expected = _json_expected(buf, by_topic)
            scan_file(f.name, buf, lambda ch: ch.topic in by_topic, salvage, report, dec,
                      dec.reset)
    except HeaderCut as exc:
        if not f.last:
            raise
        warnings.warn(f"{exc}; the last file of bag {f.bag.name if f.bag else ''} is "
                      "skipped (a recording stopped while it was opened), the rest is read",
                      CubliWarning, stacklevel=3)
        report.notes.append(f"skipped: {exc}")
        report.reader = "skipped"
        return report, None
    if report.messages == 0 and not report.complete:
        raise CubliError(f"{f.path}: not a readable MCAP file (no message could be read; "
                         f"{report.error or 'corrupt'} at byte {report.stopped_at})")
    if report.messages == 0 and (report.refused or report.dropped_messages):
        raise CubliError(f"{f.path}: nothing is left after dropping the damaged parts "
                         f"({report.problems()})")
    text = report.problems()
    if text is not None:
        warnings.warn(text, CubliWarning, stacklevel=3)
    report.reader = ("fast+stock" if report.fast_messages and report.stock_messages else
                     "stock" if report.stock_messages else
                     "fast" if report.fast_messages else "none")
    return report, dec


def read_mcap_signals(paths: Sequence[str | Path], chmap: ChannelMap, salvage: bool = False,
                      mode: str = "auto") -> McapSignals:
    """Extract every signal of ``chmap`` from MCAP logs (files and bags concatenated).

    Parameters
    ----------
    paths : sequence of path-like
        MCAP files (``.mcap``, ``.mcap.zstd``) or rosbag2 directories.
    chmap : ChannelMap
    salvage : bool
        Drop damaged chunks (reported) instead of refusing the file.
    mode : str
        ``"auto"``, ``"fast"`` (raise NotFast where the stock decoder would be needed) or
        ``"stock"`` (stock decoders only; for comparisons).

    Raises
    ------
    CubliError
        A topic missing from every file, a field path that does not exist, a non-numeric
        field, an undecodable message, or damage that would cost values (without
        ``salvage``); the message names file, topic, field or chunk.
    """
    files = [f for p in paths for f in log_files(p)]
    by_topic: dict[str, list[Channel]] = {}
    for c in chmap.signals.values():
        by_topic.setdefault(c.topic, []).append(c)
    acc: dict[str, list[tuple[np.ndarray, np.ndarray, int]]] = {s: [] for s in chmap.signals}
    reports, topics, auto = [], set(), {}
    for i, f in enumerate(files):
        report, dec = read_file_signals(f, by_topic, salvage, mode)
        reports.append(report)
        if dec is None:
            continue
        topics |= set(report.channels)
        auto.update(dec.auto_log_time)
        for s in list(dec.acc):  # signal by signal, each block's arrays freed once joined
            ts, vs = dec.acc.pop(s)
            if ts:
                acc[s].append((_joined(ts), _joined(vs), i))
            del ts, vs
    missing = [t for t in by_topic if t not in topics]
    if missing:
        sig = by_topic[missing[0]][0].signal
        raise CubliError(
            f"topic {missing[0]} (signal {sig}) is in none of the logs; topics are "
            f"{', '.join(sorted(topics)) or 'none'}")
    names = tuple(f.name for f in files)
    out = {}
    for s in list(acc):
        parts = acc.pop(s)
        c = chmap.signals[s]
        t = _joined([p[0] for p in parts]) if parts else np.empty(0, np.int64)
        v = _joined([p[1] for p in parts]) if parts else np.empty(0)
        fdt = np.int16 if len(files) < 2**15 else np.int32
        if len({p[2] for p in parts}) == 1:  # one file: a read-only view, no array
            fidx = np.broadcast_to(np.array(parts[0][2], fdt), t.shape)
        else:
            fidx = np.concatenate([np.full(p[0].size, p[2], dtype=fdt) for p in parts]) \
                if parts else np.empty(0, fdt)
        del parts
        if c.scale != 1.0:  # (x * 1.0 is x, bit for bit: no copy for the usual scale)
            v = v * c.scale
        out[s] = RawSignal(s, c.topic, c.field, t, v,
                           c.stamp == LOG_TIME or auto.get(s, False), fidx, names,
                           auto_log_time=auto.get(s, False))
    return McapSignals(out, tuple(reports))


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    """``numpy.concatenate(parts)``, without a copy of a single part."""
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


__all__ = ["McapSignals", "NotFast", "read_mcap_signals"]
