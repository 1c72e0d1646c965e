"""Reading MCAP logs: ROS 2 (CDR + ros2msg schemas) and JSON (jsonschema, as Foxglove writes).

A log is an ``.mcap`` file or a rosbag2 directory (``metadata.yaml`` next to ``.mcap``
files). :func:`read_signals` pulls the signals of a channel map out of one or more logs
with their time stamps; :func:`inspect_mcap` lists what a log holds so a channel map can be
written for it.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CubliError
from .channels import (
    LOG_TIME,
    ChannelMap,
    format_field_path,
    get_field,
    stamp_nanoseconds,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"


def is_mcap(path: str | Path) -> bool:
    """True for a rosbag2 directory or a file starting with the MCAP magic bytes."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file() or any(p.glob("*.mcap"))
    try:
        with open(p, "rb") as fh:
            return fh.read(8) == MCAP_MAGIC
    except OSError:
        return False


def mcap_files(path: str | Path) -> list[Path]:
    """The ``.mcap`` files of a log path (a file, or a rosbag2 directory)."""
    p = Path(path)
    if not p.exists():
        raise CubliError(f"log not found: {p}")
    if p.is_dir():
        files = sorted(p.glob("*.mcap"))
        if not files:
            raise CubliError(f"{p}: directory holds no .mcap files (is it a rosbag2 bag?)")
        return files
    return [p]


class _JsonDecoderFactory:
    """mcap decoder factory for ``json`` message encoding."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable | None:
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


def _decoder_factories() -> list:
    from mcap_ros2.decoder import DecoderFactory

    return [DecoderFactory(), _JsonDecoderFactory()]


def _reader(fh):  # noqa: ANN001, ANN202
    from mcap.reader import make_reader

    return make_reader(fh, decoder_factories=_decoder_factories())


def _open(p: Path):  # noqa: ANN202
    try:
        return open(p, "rb")  # noqa: SIM115
    except OSError as exc:
        raise CubliError(f"{p}: cannot open ({exc.strerror})") from None


def _summary_topics(p: Path) -> dict[str, tuple[str, str, str]]:
    """topic -> (schema name, message encoding, schema encoding), from the summary or a scan."""
    from mcap.exceptions import McapError

    with _open(p) as fh:
        try:
            r = _reader(fh)
            summ = r.get_summary()
            if summ is not None and summ.channels:
                out = {}
                for ch in summ.channels.values():
                    sc = summ.schemas.get(ch.schema_id)
                    out[ch.topic] = (sc.name if sc else "", ch.message_encoding,
                                     sc.encoding if sc else "")
                return out
            out = {}
            for sc, ch, _m in r.iter_messages():
                out.setdefault(ch.topic, (sc.name if sc else "", ch.message_encoding,
                                          sc.encoding if sc else ""))
            return out
        except (McapError, ValueError, OSError, EOFError) as exc:
            raise CubliError(f"{p}: not a readable MCAP file ({exc})") from None


@dataclass
class RawSignal:
    """Samples of one signal as logged.

    Attributes
    ----------
    signal : str
    topic, field : str
    t_ns : ndarray of int64
        Time of each sample [ns]: its stamp, or its log (receive) time when ``headerless``.
    values : ndarray of float
        Logged values times the channel's scale (SI).
    headerless : bool
        True if the times are receive times (``log_time``), not sample instants.
    file_index : ndarray of int, optional
        For each sample, its file in ``files``.
    files : tuple of str
        Names of the files the samples came from.
    """

    signal: str
    topic: str
    field: str
    t_ns: np.ndarray
    values: np.ndarray
    headerless: bool
    file_index: np.ndarray | None = None
    files: tuple[str, ...] = ()


def read_signals(paths: Sequence[str | Path], chmap: ChannelMap) -> dict[str, RawSignal]:
    """Extract every signal of ``chmap`` from MCAP logs (several files are concatenated).

    Raises
    ------
    CubliError
        A topic missing from every file, a field path that does not exist in the message,
        a non-numeric field, or an undecodable message; the message names topic and field.
    """
    from mcap.exceptions import McapError

    files = [f for p in paths for f in mcap_files(p)]
    by_topic: dict[str, list] = {}
    for ch in chmap.signals.values():
        by_topic.setdefault(ch.topic, []).append(ch)
    acc: dict[str, tuple[list[int], list[float]]] = {s: ([], []) for s in chmap.signals}
    counts: dict[str, list[int]] = {s: [] for s in chmap.signals}
    found: set[str] = set()
    all_topics: dict[str, tuple[str, str, str]] = {}
    present_in = {f: _summary_topics(f) for f in files}
    for present in present_in.values():
        all_topics.update(present)
        found.update(t for t in by_topic if t in present)
    missing = [t for t in by_topic if t not in found]
    if missing:
        sig = by_topic[missing[0]][0].signal
        raise CubliError(
            f"topic {missing[0]} (signal {sig}) is in none of the logs; topics are "
            f"{', '.join(sorted(all_topics)) or 'none'}")
    for f in files:
        for s in acc:
            counts[s].append(len(acc[s][1]))
        wanted = [t for t in by_topic if t in present_in[f]]
        if not wanted:
            continue
        plans = {t: [(c, c.path, c.stamp_path) for c in by_topic[t]] for t in wanted}
        with _open(f) as fh:
            try:
                r = _reader(fh)
                for _sc, chan, msg, dec in r.iter_decoded_messages(topics=wanted,
                                                                   log_time_order=False):
                    for c, path, spath in plans[chan.topic]:
                        ts, vs = acc[c.signal]
                        try:
                            v = get_field(dec, path)
                        except KeyError as exc:
                            raise CubliError(
                                f"{f.name}: topic {chan.topic}: field {c.field!r} (signal "
                                f"{c.signal}) not found: no {exc.args[0]!r}; fields are "
                                f"{', '.join(p for p, _ in field_paths(dec)[:20])}") from None
                        if isinstance(v, bool) or not isinstance(v, (int, float, np.number)):
                            raise CubliError(
                                f"{f.name}: topic {chan.topic}: field {c.field!r} (signal "
                                f"{c.signal}) is {type(v).__name__}, not a number")
                        vs.append(float(v))
                        if spath is None:
                            ts.append(int(msg.log_time))
                        else:
                            try:
                                st = get_field(dec, spath)
                            except KeyError:
                                raise CubliError(
                                    f"{f.name}: topic {chan.topic}: no stamp field "
                                    f"{c.stamp!r} (signal {c.signal}); for a topic without "
                                    f"header set stamp = \"{LOG_TIME}\" in its "
                                    f"[signals.{c.signal}] table") from None
                            ts.append(stamp_nanoseconds(st))
            except (McapError, EOFError, ValueError) as exc:
                raise CubliError(f"{f.name}: cannot decode MCAP messages ({exc})") from None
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

    Arrays list their first ``max_items`` elements as ``name[i]`` and note their length.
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
                out.append((f"{p}[{max_items}..{len(v) - 1}]", f"{len(v)} elements"))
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
    from mcap.exceptions import McapError

    files = mcap_files(path)
    times: dict[str, list[np.ndarray]] = {}
    meta: dict[str, tuple[str, str]] = {}
    example: dict[str, Any] = {}
    for f in files:
        with _open(f) as fh:
            try:
                r = _reader(fh)
                t_acc: dict[str, list[int]] = {}
                for sc, ch, msg in r.iter_messages():
                    t_acc.setdefault(ch.topic, []).append(msg.log_time)
                    meta.setdefault(ch.topic, (sc.name if sc else "(no schema)",
                                               ch.message_encoding))
                for t, v in t_acc.items():
                    times.setdefault(t, []).append(np.asarray(v, dtype=np.int64))
                need = [t for t in t_acc if t not in example]
                if need:
                    fh.seek(0)
                    r = _reader(fh)
                    for _sc, ch, _msg, dec in r.iter_decoded_messages(topics=need):
                        if ch.topic not in example:
                            example[ch.topic] = dec
                            if len(example) == len(times):
                                break
            except (McapError, EOFError, ValueError, OSError) as exc:
                raise CubliError(f"{f}: not a readable MCAP file ({exc})") from None
    out = []
    for topic in sorted(times):
        tn = np.sort(np.concatenate(times[topic]))
        n = tn.size
        span = (tn[-1] - tn[0]) * 1e-9
        rate = float((n - 1) / span) if n > 1 and span > 0 else float("nan")
        t = tn * 1e-9
        fields = tuple(field_paths(example[topic])) if topic in example else ()
        out.append(TopicInfo(topic, meta[topic][0], meta[topic][1], int(n), float(t[0]),
                             float(t[-1]), rate, fields))
    return out


__all__ = ["RawSignal", "TopicInfo", "field_paths", "format_field_path", "inspect_mcap",
           "is_mcap", "mcap_files", "read_signals"]
