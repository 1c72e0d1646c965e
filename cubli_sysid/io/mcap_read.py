"""Reading MCAP logs: the signals of a channel map, and what a log holds.

:func:`read_signals` refuses a channel map's missing topic from the files' summaries before
any message is decoded, then reads through :func:`cubli_sysid.io.mcap_signals.read_mcap_signals`
(every chunk checked; vectorised decoding where it vouches for the values, the stock
decoders elsewhere). :func:`inspect_mcap` takes counts and times from the summary
(statistics and message indexes) where the file has one, and scans the records where not.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field as _field
from pathlib import Path
from typing import Any

import numpy as np

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.io.channels import ChannelMap
from cubli_sysid.io.mcap_common import RawSignal
from cubli_sysid.io.mcap_decode import StockDecoders, decompress_payloads, field_paths
from cubli_sysid.io.mcap_records import OP_MESSAGE_INDEX, RecordError
from cubli_sysid.io.mcap_scan import (
    Block,
    FileReport,
    HeaderCut,
    check_header,
    example_chunks,
    mapped,
    scan_file,
)
from cubli_sysid.io.mcap_signals import read_mcap_signals
from cubli_sysid.io.mcap_summary import summary_info
from cubli_sysid.io.rosbag2 import LogFile, log_files

__all__ = ["TopicInfo", "field_paths", "inspect_mcap", "read_signals", "summary_topics"]


def summary_topics(files: Sequence[Path]) -> set[str] | None:
    """Topics of every channel of ``files`` from their summary sections, without reading a
    message; ``None`` if any file lacks a complete summary (no footer or summary, no
    statistics, or fewer channel records than the statistics count), so a damaged file is
    still read record by record. The summary is walked vectorised
    (:func:`cubli_sysid.io.mcap_summary.summary_info`, its chunk index not parsed): a file of
    many small chunks has a chunk index record per chunk."""
    topics: set[str] = set()
    for f in files:
        try:
            with mapped(f) as buf:
                info = summary_info(buf, chunks=False)
        except Exception:  # noqa: BLE001 - untrusted bytes: the scan decides
            return None
        if info is None or not info["channels"] \
                or len(info["channels"]) != info.get("channel_count"):
            return None
        topics.update(ch.topic for ch in info["channels"].values())
    return topics


def read_signals(paths: Sequence[str | Path], chmap: ChannelMap, salvage: bool = False,
                 reports: list | None = None) -> dict[str, RawSignal]:
    """Extract every signal of ``chmap`` from MCAP logs (several files are concatenated).

    ``salvage`` drops damaged chunks (reported) instead of refusing the file; ``reports``
    (a list) receives one :class:`cubli_sysid.io.mcap_scan.FileReport` per file.

    Raises
    ------
    CubliError
        A topic missing from every file, a field path that does not exist in the message,
        a non-numeric field, an undecodable message, or damage that would cost values; the
        message names file, topic, field or chunk.
    """
    files = [f for p in paths for f in log_files(p)]
    plain = [f.path for f in files if not f.file_compression and f.path.is_file()]
    listed = summary_topics(plain) if len(plain) == len(files) else None
    if listed is not None:  # refuse a missing topic before decoding anything
        missing = [c for c in chmap.signals.values() if c.topic not in listed]
        if missing:
            raise CubliError(
                f"topic {missing[0].topic} (signal {missing[0].signal}) is in none of the "
                f"logs; topics are {', '.join(sorted(listed)) or 'none'}")
    got = read_mcap_signals(paths, chmap, salvage=salvage)
    if reports is not None:
        reports.extend(got.reports)
    return got.signals


@dataclass(frozen=True)
class TopicInfo:
    """What :func:`inspect_mcap` reports for one topic."""

    topic: str
    message_type: str
    encoding: str
    count: int
    first_s: float
    last_s: float
    rate_hz: float
    fields: tuple[tuple[str, str], ...]

    def as_dict(self) -> dict:
        """JSON-friendly form."""
        return {"topic": self.topic, "type": self.message_type, "encoding": self.encoding,
                "count": self.count, "first_s": self.first_s, "last_s": self.last_s,
                "rate_hz": self.rate_hz, "fields": [list(f) for f in self.fields]}




@dataclass
class _TopicScan:
    """Per channel: log times, message count, and the first message (for field paths)."""

    times: list = _field(default_factory=list)
    count: int = 0
    example: Any = None


def scan_messages(f: LogFile, buf: np.ndarray, report: FileReport, salvage: bool
                  ) -> tuple[dict[int, _TopicScan], dict, dict]:
    """Every channel's log times and first message, by scanning the records."""
    out: dict[int, _TopicScan] = {}
    state: dict = {"schemas": {}, "channels": {}}

    def consume(block: Block) -> None:
        fl = block.fields
        state["schemas"], state["channels"] = block.schemas, block.channels
        for cid in np.flatnonzero(np.bincount(fl["channel"])).tolist():
            m = fl["channel"] == cid
            ts = out.setdefault(cid, _TopicScan())
            ts.times.append(fl["log_time"][m].astype(np.int64))
            ts.count += int(np.count_nonzero(m))
            if ts.example is None:
                k = int(np.flatnonzero(m)[0])
                ts.example = (bytes(block.buf[fl["start"][k]:fl["end"][k]]),
                              int(fl["log_time"][k]))

    scan_file(f.name, buf, lambda ch: True, salvage, report, consume)
    return out, state["schemas"], state["channels"]


def _from_summary(f: LogFile, buf: np.ndarray, report: FileReport
                  ) -> tuple[dict[int, _TopicScan], dict, dict] | None:
    """Counts and log times from the statistics and message indexes, the first message of
    each channel from its (checked) chunk; None if the summary cannot give them."""
    from cubli_sysid.io.mcap_records import gather

    info = summary_info(buf)
    if info is None or not info["channels"]:
        return None
    mv = memoryview(buf)
    out: dict[int, _TopicScan] = {cid: _TopicScan() for cid in info["channels"]}
    first: dict[int, tuple[int, int, int]] = {}
    for off, mis in sorted(info["chunks"].items()):
        for cid, mi in mis.items():
            if cid not in out or mi + 15 > buf.size or buf[mi] != OP_MESSAGE_INDEX:
                return None
            nbytes = int(gather(buf, np.array([mi + 11]), "<u4")[0])
            if nbytes % 16 or mi + 15 + nbytes > buf.size:
                return None
            pairs = np.frombuffer(mv, "<u8", nbytes // 8, mi + 15).reshape(-1, 2)
            out[cid].times.append(pairs[:, 0].astype(np.int64))
            out[cid].count += pairs.shape[0]
            if cid not in first and pairs.shape[0]:
                k = int(np.argmin(pairs[:, 0]))
                first[cid] = (off, int(pairs[k, 1]), int(pairs[k, 0]))
    if any(info["counts"].get(cid, 0) != ts.count for cid, ts in out.items()):
        return None
    _examples(f, buf, out, first, info, report)
    report.source = "summary"
    report.chunks = len(info["chunks"])
    report.messages = sum(ts.count for ts in out.values())
    report.complete = True
    return {c: t for c, t in out.items() if t.count}, info["schemas"], info["channels"]


def _examples(f: LogFile, buf: np.ndarray, out: dict, first: dict, info: dict,
              report: FileReport) -> None:
    """The first message of each channel, from its chunk (decompressed and checked)."""
    got: dict[int, Any] = {}

    def consume(block: Block) -> None:
        for k, cid in enumerate(block.fields["channel"].tolist()):
            if cid in first and cid not in got:
                fl = block.fields
                got[cid] = (bytes(block.buf[fl["start"][k]:fl["end"][k]]),
                            int(fl["log_time"][k]))

    example_chunks(f.name, buf, {o for o, _r, _t in first.values()}, info, report, consume)
    for cid, ts in out.items():
        ts.example = got.get(cid)


def inspect_mcap(path: str | Path, reports: list | None = None) -> list[TopicInfo]:
    """Topics, message types, counts, rates, time span and field paths of an MCAP log.

    Counts and times come from the summary where every file has one (``source`` of the
    file reports: ``"summary"``), else from a scan of the records (``"scan"``).
    """
    times: dict[str, list[np.ndarray]] = {}
    meta: dict[str, tuple[str, str]] = {}
    example: dict[str, Any] = {}
    for f in log_files(path):
        report = FileReport(f.name, 0)
        try:
            with mapped(f.path, f.file_compression) as buf:
                report.size = int(buf.size)
                _inspect_file(f, buf, report, times, meta, example)
        except HeaderCut as exc:
            if not f.last:
                raise
            warnings.warn(f"{exc}; skipped", CubliWarning, stacklevel=2)
            report.reader = "skipped"
        if reports is not None:
            reports.append(report)
    out = []
    for topic in sorted(times):
        tn = np.sort(np.concatenate(times[topic]))
        n = tn.size
        span = (tn[-1] - tn[0]) * 1e-9
        rate = float((n - 1) / span) if n > 1 and span > 0 else float("nan")
        t = tn * 1e-9
        fields = tuple(field_paths(example[topic])) if example.get(topic) is not None \
            else ()
        out.append(TopicInfo(topic, meta[topic][0], meta[topic][1], int(n), float(t[0]),
                             float(t[-1]), rate, fields))
    return out


def _inspect_file(f: LogFile, buf: np.ndarray, report: FileReport, times: dict, meta: dict,
                  example: dict) -> None:
    check_header(f.name, buf)
    got = None
    try:
        got = _from_summary(f, buf, report)
    except (RecordError, CubliError):
        got = None
    if got is None:
        report.__dict__.update(FileReport(f.name, report.size).__dict__)
        got = scan_messages(f, buf, report, salvage=True)
        if report.messages == 0 and not report.complete:
            raise CubliError(f"{f.path}: not a readable MCAP file (no message could be "
                             f"read; {report.error or 'corrupt'} at byte "
                             f"{report.stopped_at})")
    text = report.problems()
    if text is not None:
        warnings.warn(text, CubliWarning, stacklevel=3)
    per, schemas, channels = got
    decoders = StockDecoders(f.name)
    for cid, ts in per.items():
        ch = channels.get(cid)
        if ch is None or not ts.count:
            continue
        sc = schemas.get(ch.schema_id)
        times.setdefault(ch.topic, []).extend(ts.times)
        meta.setdefault(ch.topic, (sc.name if sc else "(no schema)", ch.message_encoding))
        if ch.topic not in example and ts.example is not None:
            example[ch.topic] = _decode_example(f, decoders, sc, ch, ts.example)


def _decode_example(f: LogFile, decoders: StockDecoders, sc: Any, ch: Any,
                    ex: tuple[bytes, int]) -> Any:
    data, log_time = ex
    try:
        if f.message_compression == "zstd":
            arr = np.frombuffer(data, np.uint8)
            buf, s, e = decompress_payloads(f.name, ch.topic, arr, np.array([0]),
                                            np.array([arr.size]))
            data = bytes(buf[s[0]:e[0]])
        return decoders.decode(sc, ch, data, log_time)
    except CubliError as exc:
        warnings.warn(str(exc), CubliWarning, stacklevel=4)
        return None
