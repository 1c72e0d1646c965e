"""MCAP reading through the stock decoders, with record-by-record salvage."""

from __future__ import annotations

import contextlib
import io
import json
import os
import struct
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from dataclasses import field as _field
from pathlib import Path
from typing import Any

import numpy as np

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.io.channels import (
    LOG_TIME,
    ChannelMap,
    get_field,
    stamp_nanoseconds,
)
from cubli_sysid.io.mcap_common import MCAP_MAGIC, RawSignal, mcap_files


class _JsonDecoderFactory:
    """mcap decoder factory for ``json`` message encoding."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable | None:
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


def _decoder_factories() -> list:
    from mcap_ros2.decoder import DecoderFactory

    return [DecoderFactory(), _JsonDecoderFactory()]


def _open(p: Path):  # noqa: ANN202
    try:
        return open(p, "rb")  # noqa: SIM115
    except OSError as exc:
        raise CubliError(f"{p}: cannot open ({exc.strerror})") from None


# --------------------------------------------------------------------------- robust scan

#: Largest decompressed chunk accepted [bytes]: a corrupt size field must not make the
#: reader allocate absurd memory.
MAX_CHUNK_BYTES = 1 << 30


#: Largest compression ratio believed for one chunk (zstd of constant data reaches ~1000).
MAX_CHUNK_RATIO = 20_000


@dataclass
class ScanReport:
    """What a scan of one MCAP file met (filled in while :func:`scan_messages` runs).

    Attributes
    ----------
    file : str
        File name.
    size : int
        File size [bytes].
    messages : int
        Message records read (all topics).
    complete : bool
        The footer was reached: nothing was lost.
    stopped_at : int or None
        Byte offset where reading stopped early (truncated or corrupt file).
    error : str
        What stopped it.
    bad_chunks, bad_chunk_bytes : int
        Chunks skipped because they did not decompress or parse, and their size.
    orphans : int
        Messages on a channel id never defined (skipped).
    bad_times : int
        Messages whose log time does not fit int64 nanoseconds (skipped).
    channels : dict
        topic -> (schema name, message encoding, schema encoding).
    """

    file: str
    size: int
    messages: int = 0
    complete: bool = False
    stopped_at: int | None = None
    error: str = ""
    bad_chunks: int = 0
    bad_chunk_bytes: int = 0
    orphans: int = 0
    bad_times: int = 0
    channels: dict = _field(default_factory=dict)

    def problems(self) -> str | None:
        """One-line warning text if anything was lost, else None."""
        parts = []
        if not self.complete:
            at = self.stopped_at if self.stopped_at is not None else self.size
            parts.append(
                f"truncated or corrupt at byte {at} of {self.size} "
                f"({100.0 * at / max(self.size, 1):.1f} % read; {self.error})")
        if self.bad_chunks:
            parts.append(f"{self.bad_chunks} corrupt chunk(s) ({self.bad_chunk_bytes} bytes) "
                         "skipped")
        if self.orphans:
            parts.append(f"{self.orphans} message(s) on undefined channels skipped")
        if self.bad_times:
            parts.append(f"{self.bad_times} message(s) with an impossible log time skipped")
        if not parts:
            return None
        return (f"{self.file}: MCAP {'; '.join(parts)}; salvaged {self.messages} message(s), "
                "the rest is lost")


def _decompress(chunk: Any) -> bytes:
    """Chunk payload, refusing implausible sizes before allocating anything."""
    limit = int(chunk.uncompressed_size)
    data = chunk.data
    if chunk.compression == "":
        return data
    if limit > MAX_CHUNK_BYTES or limit > MAX_CHUNK_RATIO * len(data) + 65536:
        raise ValueError(f"implausible uncompressed chunk size {limit}")
    if chunk.compression == "zstd":
        import zstandard

        fcs = zstandard.frame_content_size(data)
        if fcs > limit:
            raise ValueError(f"zstd frame of {fcs} bytes in a chunk of {limit}")
        out = zstandard.ZstdDecompressor().decompress(data, max_output_size=max(limit, 1))
    elif chunk.compression == "lz4":
        import lz4.frame

        out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=max(limit, 1))
    else:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if len(out) != limit:
        raise ValueError(f"chunk decompressed to {len(out)} bytes, header says {limit}")
    return out


def _records(stream: Any, skip_magic: bool, limit: int):  # noqa: ANN202
    from mcap.stream_reader import StreamReader

    return StreamReader(stream, skip_magic=skip_magic, emit_chunks=True,
                        record_size_limit=max(limit, 1)).records


def _chunk_records(chunk: Any) -> list:
    """Records inside a chunk (raises on a corrupt chunk)."""
    from mcap.exceptions import EndOfFile

    data = _decompress(chunk)
    out = []
    it = _records(io.BytesIO(data), True, len(data))
    while True:
        try:
            out.append(next(it))
        except (StopIteration, EndOfFile):
            return out


def scan_messages(path: Path, report: ScanReport, topics: Sequence[str] | None = None):
    """Yield ``(schema, channel, message)`` of every readable message of one MCAP file.

    Reads record by record without the summary or index (so files without them, and
    truncated ones, are read); a corrupt chunk is skipped, a corrupt or missing tail ends
    the scan. ``report`` says what was lost. Only messages on ``topics`` (if given) are
    yielded. Raises CubliError only if the file does not start like an MCAP file.
    """
    from mcap.records import Channel, Chunk, Footer, Message, Schema

    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    want = None if topics is None else set(topics)
    with _open(path) as fh:
        if fh.read(8) != MCAP_MAGIC:
            raise CubliError(f"{path}: not an MCAP file (no MCAP magic bytes)")
        it = _records(fh, True, report.size)
        while True:
            pos = fh.tell()
            head = os.pread(fh.fileno(), 9, pos)
            if len(head) == 9:
                (length,) = struct.unpack_from("<Q", head, 1)
                if length > report.size - pos - 9:  # cut off: do not decode half a record
                    report.stopped_at = pos
                    report.error = (f"record of {length} bytes runs past the end of the file")
                    return
            try:
                rec = next(it)
            except StopIteration:
                report.complete = True
                return
            except Exception as exc:  # noqa: BLE001 - any parse failure of untrusted bytes
                report.stopped_at = pos
                report.error = (f"{type(exc).__name__}: {exc}" if str(exc)
                                else type(exc).__name__)[:200]
                return
            if isinstance(rec, Footer):
                report.complete = True
                return
            if isinstance(rec, Chunk):
                try:
                    inner = _chunk_records(rec)
                except Exception:  # noqa: BLE001 - a corrupt chunk is skipped and counted
                    report.bad_chunks += 1
                    report.bad_chunk_bytes += len(rec.data)
                    continue
            else:
                inner = [rec]
            for r in inner:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                    sc = schemas.get(r.schema_id)
                    report.channels.setdefault(
                        r.topic, (sc.name if sc else "", r.message_encoding,
                                  sc.encoding if sc else ""))
                elif isinstance(r, Message):
                    ch = channels.get(r.channel_id)
                    if ch is None:
                        report.orphans += 1
                        continue
                    if r.log_time >= 1 << 63:  # not a time: a corrupt record
                        report.bad_times += 1
                        continue
                    report.messages += 1
                    if want is None or ch.topic in want:
                        yield schemas.get(ch.schema_id), ch, r


class _Decoders:
    """Message decoders of one file (ROS 2 CDR and JSON), errors as CubliError."""

    def __init__(self, fname: str) -> None:
        self.fname = fname
        self.factories = _decoder_factories()
        self.cache: dict[int, Callable] = {}

    def decode(self, schema: Any, channel: Any, message: Any) -> Any:
        dec = self.cache.get(channel.id)
        sname = schema.name if schema is not None else "(no schema)"
        if dec is None:
            for fac in self.factories:
                try:
                    # the ROS 2 schema parser prints its complaints on stderr: keep them
                    # for the one-line error instead
                    with contextlib.redirect_stderr(io.StringIO()):
                        dec = fac.decoder_for(channel.message_encoding, schema)
                except Exception as exc:  # noqa: BLE001 - a broken schema in the file
                    raise CubliError(
                        f"{self.fname}: topic {channel.topic}: schema {sname!r} cannot be "
                        f"parsed ({type(exc).__name__}: {exc})") from None
                if dec is not None:
                    break
            if dec is None:
                senc = schema.encoding if schema is not None else "none"
                raise CubliError(
                    f"{self.fname}: topic {channel.topic}: no decoder for message encoding "
                    f"{channel.message_encoding!r} with schema encoding {senc!r} "
                    "(supported: cdr/ros2msg and json)")
            self.cache[channel.id] = dec
        try:
            return dec(message.data)
        except Exception as exc:  # noqa: BLE001 - undecodable bytes of an untrusted file
            raise CubliError(
                f"{self.fname}: topic {channel.topic}: a message (log time "
                f"{message.log_time} ns) does not decode as {sname} "
                f"({type(exc).__name__}); wrong message type or corrupt file?") from None


def _warn_scan(report: ScanReport) -> None:
    text = report.problems()
    if text is not None:
        warnings.warn(text, CubliWarning, stacklevel=3)


def _refuse_unreadable(path: Path, report: ScanReport) -> None:
    if report.messages == 0 and not report.complete:
        raise CubliError(f"{path}: not a readable MCAP file (no message could be read; "
                         f"{report.error or 'corrupt'} at byte {report.stopped_at})")


def _scan_report(path: Path) -> ScanReport:
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise CubliError(f"{path}: cannot open ({exc.strerror})") from None
    return ScanReport(path.name, size)


def summary_topics(files: Sequence[Path]) -> set[str] | None:
    """Topics of every channel of ``files`` from their summary sections, without reading a
    message; ``None`` if any file lacks a complete summary (no footer or summary, no
    statistics, or fewer channel records than the statistics count), so a damaged file is
    still read record by record."""
    from mcap.reader import make_reader

    topics: set[str] = set()
    for f in files:
        try:
            with open(f, "rb") as fh:
                summ = make_reader(fh).get_summary()
        except Exception:  # noqa: BLE001 - untrusted bytes: the scan decides
            return None
        if summ is None or summ.statistics is None or not summ.channels \
                or len(summ.channels) != summ.statistics.channel_count:
            return None
        topics.update(ch.topic for ch in summ.channels.values())
    return topics


def _refuse_missing_topics(by_topic: dict[str, list], topics: set[str]) -> None:
    missing = [t for t in by_topic if t not in topics]
    if missing:
        sig = by_topic[missing[0]][0].signal
        raise CubliError(
            f"topic {missing[0]} (signal {sig}) is in none of the logs; topics are "
            f"{', '.join(sorted(topics)) or 'none'}")


def read_signals(paths: Sequence[str | Path], chmap: ChannelMap) -> dict[str, RawSignal]:
    """Extract every signal of ``chmap`` from MCAP logs (several files are concatenated).

    Raises
    ------
    CubliError
        A topic missing from every file, a field path that does not exist in the message,
        a non-numeric field, or an undecodable message; the message names topic and field.
    """
    from cubli_sysid.io.mcap_fast import (
        read_signals_fast,  # vectorised ROS 2 path; None = not vouched for
    )

    files = [f for p in paths for f in mcap_files(p)]
    by_topic: dict[str, list] = {}
    for ch in chmap.signals.values():
        by_topic.setdefault(ch.topic, []).append(ch)
    listed = summary_topics(files)
    if listed is not None:  # refuse a missing topic before decoding anything
        _refuse_missing_topics(by_topic, listed)
    fast = read_signals_fast(paths, chmap)
    if fast is not None:
        return fast
    acc: dict[str, tuple[list[int], list[float]]] = {s: ([], []) for s in chmap.signals}
    counts: dict[str, list[int]] = {s: [] for s in chmap.signals}
    all_topics: dict[str, tuple[str, str, str]] = {}
    for f in files:
        for s in acc:
            counts[s].append(len(acc[s][1]))
        plans = {t: [(c, c.path, c.stamp_path) for c in cs] for t, cs in by_topic.items()}
        report = _scan_report(f)
        decoders = _Decoders(f.name)
        for sc, chan, msg in scan_messages(f, report, topics=list(by_topic)):
            dec = decoders.decode(sc, chan, msg)
            for c, path, spath in plans[chan.topic]:
                ts, vs = acc[c.signal]
                where = f"{f.name}: topic {chan.topic}: field {c.field!r} (signal {c.signal})"
                try:
                    v = get_field(dec, path)
                except KeyError as exc:
                    raise CubliError(
                        f"{where} not found in {sc.name if sc else 'the message'}: no "
                        f"{exc.args[0]!r}; fields are "
                        f"{', '.join(p for p, _ in field_paths(dec)[:20])}") from None
                if isinstance(v, bool) or not isinstance(v, (int, float, np.number)):
                    raise CubliError(f"{where} is {type(v).__name__}, not a number")
                vs.append(float(v))
                if spath is None:
                    ts.append(int(msg.log_time))
                    continue
                try:
                    st = get_field(dec, spath)
                except KeyError:
                    raise CubliError(
                        f"{f.name}: topic {chan.topic}: no stamp field {c.stamp!r} (signal "
                        f"{c.signal}); for a topic without header set stamp = "
                        f"\"{LOG_TIME}\" in its [signals.{c.signal}] table") from None
                try:
                    t_ns = stamp_nanoseconds(st)
                    if not -(1 << 63) <= t_ns < 1 << 63:
                        raise OverflowError
                    ts.append(t_ns)
                except (CubliError, TypeError, ValueError, OverflowError):
                    raise CubliError(
                        f"{f.name}: topic {chan.topic}: stamp field {c.stamp!r} (signal "
                        f"{c.signal}) is not a time stamp: {str(st)[:60]}") from None
        _refuse_unreadable(f, report)
        _warn_scan(report)
        all_topics.update(report.channels)
    _refuse_missing_topics(by_topic, set(all_topics))
    out = {}
    names = tuple(f.name for f in files)
    for s, (ts, vs) in acc.items():
        c = chmap.signals[s]
        bounds = np.array(counts[s][1:] + [len(vs)])
        fidx = np.searchsorted(bounds, np.arange(len(vs)), side="right")
        out[s] = RawSignal(s, c.topic, c.field, np.asarray(ts, dtype=np.int64),
                           np.asarray(vs, dtype=float) * c.scale, c.stamp == LOG_TIME,
                           fidx, names)
    return out


def field_paths(msg: Any, prefix: str = "", max_items: int = 3) -> list[tuple[str, str]]:
    """Field paths of a decoded message with the type of each leaf.

    Arrays list their first ``max_items`` elements as ``name[i]``; the rest are one entry
    ``name[max_items..n-1]`` saying how many more there are, of how many in all.
    """
    out: list[tuple[str, str]] = []

    def join(p: str, k: str) -> str:
        return f"{p}.{k}" if p else k

    def walk(v: Any, p: str) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                walk(x, join(p, str(k)))
        elif isinstance(v, (list, tuple)) or (isinstance(v, np.ndarray) and v.ndim == 1):
            if len(v) == 0:
                out.append((f"{p}[]", "empty array"))
            for i, x in enumerate(v[:max_items]):
                walk(x, f"{p}[{i}]")
            if len(v) > max_items:
                rest = len(v) - max_items
                out.append((f"{p}[{max_items}..{len(v) - 1}]",
                            f"{rest} more element{'s' if rest > 1 else ''} "
                            f"(of {len(v)}: [0..{len(v) - 1}])"))
        elif isinstance(v, (bytes, bytearray)):
            out.append((p, f"bytes[{len(v)}]"))
        elif hasattr(v, "__slots__") and not isinstance(v, (int, float, str)):
            for k in v.__slots__:
                walk(getattr(v, k, None), join(p, k))
        elif isinstance(v, bool):
            out.append((p, "bool"))
        elif isinstance(v, (int, np.integer)):
            out.append((p, "int"))
        elif isinstance(v, (float, np.floating)):
            out.append((p, "float"))
        elif isinstance(v, str):
            out.append((p, "string"))
        else:
            out.append((p, type(v).__name__))

    walk(msg, prefix)
    return out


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


def inspect_mcap(path: str | Path) -> list[TopicInfo]:
    """Topics, message types, counts, rates, time span and field paths of an MCAP log."""
    files = mcap_files(path)
    times: dict[str, list[np.ndarray]] = {}
    meta: dict[str, tuple[str, str]] = {}
    example: dict[str, Any] = {}
    for f in files:
        report = _scan_report(f)
        decoders = _Decoders(f.name)
        t_acc: dict[str, list[int]] = {}
        for sc, ch, msg in scan_messages(f, report):
            t_acc.setdefault(ch.topic, []).append(msg.log_time)
            meta.setdefault(ch.topic, (sc.name if sc else "(no schema)", ch.message_encoding))
            if ch.topic not in example:
                try:
                    example[ch.topic] = decoders.decode(sc, ch, msg)
                except CubliError as exc:
                    warnings.warn(str(exc), CubliWarning, stacklevel=2)
                    example[ch.topic] = None
        _refuse_unreadable(f, report)
        _warn_scan(report)
        for t, v in t_acc.items():
            times.setdefault(t, []).append(np.asarray(v, dtype=np.int64))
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
