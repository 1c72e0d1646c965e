"""A writer of JSON-encoded MCAP files (message encoding ``json``, schema ``jsonschema``).

This is the layout Foxglove tools write and read. Use it to convert logs of any origin
into something ``cubli-sysid estimate`` reads with a channel map, e.g.::

    with JsonMcapWriter("run1.mcap") as w:
        w.add_topic("/imu", "Imu", {"type": "object"})
        w.write("/imu", {"header": {"stamp": {"sec": 1, "nanosec": 0}},
                         "angular_velocity": {"x": 0.1}}, log_time_ns=1_000_000_000)
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from cubli_sysid.errors import CubliError
from cubli_sysid.io.files import atomic_output


def _plain(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def schema_for(example: Any) -> dict:
    """A JSON schema describing the structure of an example message."""
    if isinstance(example, Mapping):
        return {"type": "object",
                "properties": {str(k): schema_for(v) for k, v in example.items()}}
    if isinstance(example, (list, tuple, np.ndarray)):
        items = schema_for(example[0]) if len(example) else {}
        return {"type": "array", "items": items}
    if isinstance(example, str):
        return {"type": "string"}
    if isinstance(example, (bool, np.bool_)):
        return {"type": "boolean"}
    if isinstance(example, (int, np.integer)):
        return {"type": "integer"}
    return {"type": "number"}


class JsonMcapWriter:
    """Write JSON messages to an MCAP file, atomically (temp file renamed on close).

    Parameters
    ----------
    path : path-like
        Output file.
    force : bool
        Replace an existing file.
    compression : str
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    """

    def __init__(self, path: str | Path, force: bool = False, compression: str = "zstd"):
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise CubliError(f"compression {compression!r}: use zstd, lz4 or none")
        self._ctx = atomic_output(path, force=force)
        self._tmp = self._ctx.__enter__()
        self._fh = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._fh, compression=comp)
        self._w.start(profile="", library="cubli-sysid json_mcap")
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._closed = False

    def add_topic(self, topic: str, schema_name: str, schema: Mapping | None = None) -> int:
        """Register a topic with a JSON schema (default: permissive object schema)."""
        if topic in self._channels:
            raise CubliError(f"topic {topic!r} registered twice")
        sid = self._w.register_schema(
            name=schema_name, encoding=SchemaEncoding.JSONSchema,
            data=json.dumps(dict(schema or {"type": "object"})).encode())
        cid = self._w.register_channel(topic=topic, message_encoding=MessageEncoding.JSON,
                                       schema_id=sid)
        self._channels[topic] = cid
        self._seq[topic] = 0
        return cid

    def write(self, topic: str, message: Mapping, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Write one message (a JSON-serialisable mapping) at ``log_time_ns`` [ns]."""
        cid = self._channels.get(topic)
        if cid is None:
            raise CubliError(f"topic {topic!r} was not registered (add_topic first)")
        data = json.dumps(message, default=_plain, separators=(",", ":")).encode()
        self._w.add_message(channel_id=cid, log_time=int(log_time_ns),
                            publish_time=int(publish_time_ns if publish_time_ns is not None
                                             else log_time_ns),
                            data=data, sequence=self._seq[topic])
        self._seq[topic] += 1

    def close(self, ok: bool = True) -> None:
        """Finish the file; ``ok=False`` discards it."""
        if self._closed:
            return
        self._closed = True
        try:
            if ok:
                self._w.finish()
        finally:
            self._fh.close()
            if ok:
                self._ctx.__exit__(None, None, None)
            else:
                err = CubliError("JSON MCAP writing aborted")
                try:
                    self._ctx.__exit__(CubliError, err, None)
                except CubliError:
                    pass

    def __enter__(self) -> JsonMcapWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:  # noqa: ANN001
        self.close(ok=exc_type is None)


def write_signals_json_mcap(
    path: str | Path,
    stamps_ns: np.ndarray,
    signals: Mapping[str, np.ndarray],
    layout: Mapping[str, tuple[str, str]],
    force: bool = False,
    log_delay_ns: np.ndarray | int = 0,
    header: Sequence[str] | None = None,
) -> Path:
    """Write sampled signals as JSON messages, one message per topic and sample.

    Parameters
    ----------
    path : path-like
    stamps_ns : ndarray of int, shape (L,)
        Sample instants [ns].
    signals : mapping str -> ndarray (L,)
    layout : mapping signal -> (topic, field path)
        Field paths are dotted with ``[i]`` indices, e.g. ``("/wheel", "velocity[0]")``;
        signals sharing a topic go into the same message.
    log_delay_ns : int or ndarray (L,)
        Receive delay added to the stamp to form the log time [ns].
    header : sequence of str, optional
        Topics that get ``header.stamp = {sec, nanosec}`` (default: all).
    """
    from cubli_sysid.io.channels import parse_field_path

    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    delay = np.broadcast_to(np.asarray(log_delay_ns, dtype=np.int64), stamps_ns.shape)
    topics: dict[str, list[tuple[str, tuple]]] = {}
    for sig, (topic, fld) in layout.items():
        topics.setdefault(topic, []).append((sig, parse_field_path(fld)))
    with_header = set(topics) if header is None else set(header)

    def build(k: int, topic: str) -> dict:
        msg: dict = {}
        if topic in with_header:
            s = int(stamps_ns[k])
            msg["header"] = {"stamp": {"sec": s // 1_000_000_000,
                                       "nanosec": s % 1_000_000_000}, "frame_id": ""}
        for sig, p in topics[topic]:
            _put(msg, p, float(signals[sig][k]))
        return msg

    with JsonMcapWriter(path, force=force) as w:
        for topic in topics:
            w.add_topic(topic, f"cubli_sysid/{topic.strip('/').replace('/', '_')}",
                        schema_for(build(0, topic)))
        for k in range(stamps_ns.size):
            for topic in topics:
                w.write(topic, build(k, topic), int(stamps_ns[k] + delay[k]))
    return Path(path)


def _put(msg: dict, path: tuple, value: float) -> None:
    cur: Any = msg
    for i, key in enumerate(path):
        last = i == len(path) - 1
        nxt = path[i + 1] if not last else None
        if isinstance(key, int):
            while len(cur) <= key:
                cur.append(None)
            if last:
                cur[key] = value
            else:
                if cur[key] is None:
                    cur[key] = [] if isinstance(nxt, int) else {}
                cur = cur[key]
        else:
            if last:
                cur[key] = value
            else:
                if key not in cur:
                    cur[key] = [] if isinstance(nxt, int) else {}
                cur = cur[key]
