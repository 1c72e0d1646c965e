"""Signals from blocks of checked MCAP message records.

Each block's messages of a wanted topic are decoded per channel: ROS 2 CDR channels by the
vectorised decoder (:mod:`cubli_sysid.io.mcap_cdr`) when it can vouch for them, everything
else (JSON, fields the vectorised decoder does not handle) by the stock decoders message by
message, with the same values; the report counts which decoder read how many messages.
Messages of rosbag2's message-mode compression are decompressed first.

A signal stamped ``header.stamp`` (the default) on a message type without any ``header``
is placed by its log time instead, and this is recorded (:attr:`BlockDecoder.auto_log_time`).
"""

from __future__ import annotations

import contextlib
import io
import json
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.io.channels import (
    HEADER_STAMP,
    LOG_TIME,
    Channel,
    get_field,
    stamp_nanoseconds,
)
from cubli_sysid.io.mcap_cdr import (
    Unsupported,
    decode_cdr,
    has_field,
    schema_defs,
    zero_size_array,
)
from cubli_sysid.io.mcap_scan import Block, FileReport, id_table

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"

#: Message layouts (templates) tried per channel and block by the vectorised JSON decoder.
JSON_TEMPLATES = 8
#: JSON messages in a file from which the compiled decoder (:mod:`cubli_sysid.io.mcap_json`,
#: numba) is used; below, the numpy one (:mod:`cubli_sysid.io.mcap_json_numpy`), because
#: loading numba costs about 0.5 s of CPU once per process and the compiled pass saves
#: about 0.37 us per message (0.30 against 0.66 us; measured on the benchmark's JSON log,
#: the same values): the crossover is near 1.4 million messages.
JSON_COMPILED_MIN = 1_400_000


class NotFast(Exception):
    """Some messages would need the stock decoder (``mode="fast"`` only)."""


class _JsonDecoderFactory:
    """mcap decoder factory for ``json`` message encoding."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable | None:
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


class _Schema:
    """A schema record as the stock decoder factories expect it."""

    def __init__(self, rec: Any) -> None:
        self.id, self.name, self.encoding, self.data = rec.id, rec.name, rec.encoding, rec.data


class StockDecoders:
    """Message decoders of one file (ROS 2 CDR and JSON), errors as CubliError."""

    def __init__(self, fname: str) -> None:
        self.fname = fname
        self._factories: list | None = None
        self.cache: dict[int, Callable] = {}

    @property
    def factories(self) -> list:
        """The decoder factories, made (and mcap_ros2's decoder imported) on first use:
        a file the vectorised decoders read whole never needs them."""
        if self._factories is None:
            from mcap_ros2.decoder import DecoderFactory

            self._factories = [DecoderFactory(), _JsonDecoderFactory()]
        return self._factories

    def decoder(self, schema: Any, channel: Any) -> Callable:
        """The decoding function of a channel (CubliError if there is none)."""
        dec = self.cache.get(channel.id)
        if dec is not None:
            return dec
        sname = schema.name if schema is not None else "(no schema)"
        if schema is not None and schema.encoding == "ros2msg":
            bad = zero_size_array(schema.name, schema.data.decode("utf-8", "replace"))
            if bad is not None:
                raise CubliError(f"{self.fname}: topic {channel.topic}: schema {sname!r} has "
                                 f"an array of elements without bytes ({bad}): refused")
        for fac in self.factories:
            try:
                # the ROS 2 schema parser prints its complaints on stderr: keep them for
                # the one-line error instead
                with contextlib.redirect_stderr(io.StringIO()):
                    dec = fac.decoder_for(channel.message_encoding,
                                          _Schema(schema) if schema is not None else None)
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
        return dec

    def decode(self, schema: Any, channel: Any, data: bytes, log_time: int) -> Any:
        """One message decoded (CubliError naming topic and log time if it does not)."""
        dec = self.decoder(schema, channel)
        try:
            return dec(data)
        except Exception as exc:  # noqa: BLE001 - undecodable bytes of an untrusted file
            sname = schema.name if schema is not None else "(no schema)"
            raise CubliError(
                f"{self.fname}: topic {channel.topic}: a message (log time "
                f"{log_time} ns) does not decode as {sname} "
                f"({type(exc).__name__}); wrong message type or corrupt file?") from None


def decompress_payloads(fname: str, topic: str, buf: np.ndarray, start: np.ndarray,
                        end: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rosbag2 message-mode compression: every payload a zstd frame. Returns the
    decompressed payloads joined, and their ranges."""
    import zstandard

    dctx = zstandard.ZstdDecompressor()
    mv = memoryview(buf)
    outs = []
    for s, e in zip(start.tolist(), end.tolist(), strict=True):
        try:
            outs.append(dctx.decompress(mv[s:e]))
        except zstandard.ZstdError as exc:
            raise CubliError(
                f"{fname}: topic {topic}: a message does not decompress as zstd, though the "
                f"bag's metadata.yaml says compression_mode: message ({exc})") from None
    sizes = np.array([len(o) for o in outs], dtype=np.int64)
    new_end = np.cumsum(sizes)
    return np.frombuffer(b"".join(outs), np.uint8), new_end - sizes, new_end


class BlockDecoder:
    """Accumulates the signals of one file, block by block (the ``consume`` of
    :func:`cubli_sysid.io.mcap_scan.scan_file`).

    Parameters
    ----------
    fname : str
    by_topic : dict of topic to list of Channel
    mode : ``"auto"`` (vectorised where possible), ``"fast"`` (raise NotFast otherwise)
        or ``"stock"``.
    message_compression : str
        ``"zstd"`` for rosbag2 message-mode compression, else ``""``.
    report : FileReport
    """

    def __init__(self, fname: str, by_topic: dict[str, list[Channel]], mode: str,
                 message_compression: str, report: FileReport) -> None:
        self.fname, self.by_topic, self.mode = fname, by_topic, mode
        self.compression, self.report = message_compression, report
        self.stock = StockDecoders(fname)
        self.defs: dict[int, Any] = {}
        #: message layouts learnt per schema (:func:`cubli_sysid.io.mcap_cdr.decode_cdr`)
        self.layouts: dict[tuple, dict] = {}
        #: CDR read plans per (schema id, schema name, topic) (:meth:`_cdr_plans`)
        self.plans: dict[tuple, list] = {}
        self.auto_log_time: dict[str, bool] = {}
        #: JSON messages the file is expected to hold (summary statistics, else a bound
        #: from its size); chooses the JSON decoder (:data:`JSON_COMPILED_MIN`)
        self.json_expected = 0
        self.reset()

    def reset(self) -> None:
        """Forget what was read (the file is read again)."""
        self.acc: dict[str, tuple[list, list]] = {
            c.signal: ([], []) for cs in self.by_topic.values() for c in cs}
        self.report.fast_messages = self.report.stock_messages = 0

    def __call__(self, block: Block) -> None:
        chan = block.fields["channel"]
        present = np.flatnonzero(np.bincount(chan)).tolist()  # the block's channel ids
        for topic, chans in self.by_topic.items():
            cids = [cid for cid in present
                    if getattr(block.channels.get(cid), "topic", None) == topic]
            if not cids:
                continue
            # (one channel, the usual case: one comparison, no lookup table)
            sel = np.flatnonzero(chan == cids[0] if len(cids) == 1 else id_table(cids)[chan])
            sub_ch = chan[sel] if len(cids) > 1 else None
            if len(cids) == 1:  # one channel: its (new) arrays as they are, no copy
                full = self._decode(block, cids[0], sel, chans)
            else:
                full = [(np.empty(sel.size, np.int64), np.empty(sel.size, np.float64))
                        for _ in chans]
            for cid in cids if len(cids) > 1 else ():
                local = np.flatnonzero(sub_ch == cid)
                res = self._decode(block, cid, sel[local], chans)
                for (ft, fv), (t, v) in zip(full, res, strict=True):
                    ft[local], fv[local] = t, v
            for c, (t, v) in zip(chans, full, strict=True):
                self.acc[c.signal][0].append(t)
                self.acc[c.signal][1].append(v)

    def _decode(self, block: Block, cid: int, idx: np.ndarray, chans: Sequence[Channel]
                ) -> list[tuple[np.ndarray, np.ndarray]]:
        ch = block.channels[cid]
        sc = block.schemas.get(ch.schema_id)
        f = block.fields
        buf, start, end, lt = block.buf, f["start"][idx], f["end"][idx], f["log_time"][idx]
        if self.compression == "zstd":
            buf, start, end = decompress_payloads(self.fname, ch.topic, buf, start, end)
        if self.mode != "stock" and ch.message_encoding == "cdr" and sc is not None \
                and sc.encoding == "ros2msg":
            try:
                defs = self._defs(sc)
                plans = self._cdr_plans(sc, defs, ch.topic, chans)
                res = decode_cdr(buf, start, end, lt, defs, sc.name, plans,
                                 self.layouts.setdefault((sc.id, sc.name, sc.data), {}))
                self.report.fast_messages += idx.size
                return res
            except Unsupported:
                pass
        if self.mode != "stock" and ch.message_encoding == "json":
            got = self._json(buf, start, end, lt, sc, ch, chans)
            if got is not None:
                return got
        if self.mode == "fast":
            raise NotFast
        self.report.stock_messages += idx.size
        return self._stock(buf, start, end, lt, sc, ch, chans)

    def _json(self, buf: np.ndarray, start: np.ndarray, end: np.ndarray, lt: np.ndarray,
              sc: Any, ch: Any, chans: Sequence[Channel]) -> list[tuple] | None:
        """JSON messages following the first one's layout, vectorised; the others by the
        stock decoder (None: none could be)."""
        if self.json_expected >= JSON_COMPILED_MIN:
            from cubli_sysid.io.mcap_json import decode_json
        else:
            from cubli_sysid.io.mcap_json_numpy import decode_json

        def plans_for(doc: Any) -> list[tuple]:
            return [(c.path, self._stamp_path(c, _has_header(doc))) for c in chans]

        n = start.size
        res = [(np.empty(n, np.int64), np.empty(n, np.float64)) for _ in chans]
        rest = np.arange(n)
        for _ in range(JSON_TEMPLATES):  # a few layouts (the first of the rest each time)
            whole = rest.size == n
            try:
                got, ok = decode_json(buf, *((start, end, lt) if whole else
                                             (start[rest], end[rest], lt[rest])), plans_for)
            except Unsupported:
                break
            if whole and ok.all():  # the usual case: one layout for all
                self.report.fast_messages += n
                return got
            for (t, v), (t2, v2) in zip(res, got, strict=True):
                t[rest[ok]], v[rest[ok]] = t2[ok], v2[ok]
            self.report.fast_messages += int(ok.sum())
            rest = rest[~ok]
            if not rest.size:
                return res
        if rest.size == n:
            return None
        if self.mode == "fast":
            raise NotFast
        self.report.stock_messages += rest.size
        other = self._stock(buf, start[rest], end[rest], lt[rest], sc, ch, chans)
        for (t, v), (t2, v2) in zip(res, other, strict=True):
            t[rest], v[rest] = t2, v2
        return res

    def _defs(self, sc: Any) -> dict:
        got = self.defs.get(sc.id)
        if got is None:
            try:
                got = schema_defs(sc.name, sc.data.decode("utf-8", "replace"))
            except Unsupported as exc:
                got = exc
            self.defs[sc.id] = got
        if isinstance(got, Exception):
            raise Unsupported(str(got))
        return got

    def _cdr_plans(self, sc: Any, defs: dict, topic: str, chans: Sequence[Channel]) -> list:
        """``(field path, stamp path)`` of the signals of ``topic`` for CDR schema ``sc``,
        parsed once per schema and topic (the same for every block)."""
        key = (sc.id, sc.name, topic)
        got = self.plans.get(key)
        if got is None:
            header = has_field(defs, sc.name, "header")
            got = self.plans[key] = [(c.path, self._stamp_path(c, header)) for c in chans]
        return got

    def _stamp_path(self, c: Channel, has_header: bool) -> tuple | None:
        """The stamp path of a signal, or None for the log time (also when the default
        ``header.stamp`` names a header the message type does not have)."""
        if c.stamp == LOG_TIME:
            return None
        if c.stamp == HEADER_STAMP and not has_header:
            self.auto_log_time[c.signal] = True
            return None
        return c.stamp_path

    def _stock(self, buf: np.ndarray, start: np.ndarray, end: np.ndarray, lt: np.ndarray,
               sc: Any, ch: Any, chans: Sequence[Channel]) -> list[tuple]:
        """The stock decoders, message by message."""
        n = start.size
        out = [(np.empty(n, np.int64), np.empty(n, np.float64)) for _ in chans]
        mv = memoryview(buf)
        spaths: list = []
        for i in range(n):  # no list of every offset first: an error stops at once
            dec = self.stock.decode(sc, ch, bytes(mv[int(start[i]):int(end[i])]), int(lt[i]))
            if not spaths:
                spaths = [self._stamp_path(c, _has_header(dec)) for c in chans]
            for k, c in enumerate(chans):
                where = (f"{self.fname}: topic {ch.topic}: field {c.field!r} "
                         f"(signal {c.signal})")
                try:
                    v = get_field(dec, c.path)
                except KeyError as exc:
                    raise CubliError(
                        f"{where} not found in {sc.name if sc else 'the message'}: no "
                        f"{exc.args[0]!r}; fields are "
                        f"{', '.join(p for p, _ in field_paths(dec)[:20])}") from None
                if isinstance(v, bool) or not isinstance(v, (int, float, np.number)):
                    raise CubliError(f"{where} is {type(v).__name__}, not a number")
                out[k][1][i] = float(v)
                out[k][0][i] = int(lt[i]) if spaths[k] is None else \
                    self._stamp(dec, spaths[k], ch, c)
        return out

    def _stamp(self, dec: Any, spath: tuple, ch: Any, c: Channel) -> int:
        try:
            st = get_field(dec, spath)
        except KeyError:
            raise CubliError(
                f"{self.fname}: topic {ch.topic}: no stamp field {c.stamp!r} (signal "
                f"{c.signal}); for a topic without header set stamp = "
                f"\"{LOG_TIME}\" in its [signals.{c.signal}] table") from None
        try:
            t_ns = stamp_nanoseconds(st)
            if not -(1 << 63) <= t_ns < 1 << 63:
                raise OverflowError
            return t_ns
        except (CubliError, TypeError, ValueError, OverflowError):
            raise CubliError(
                f"{self.fname}: topic {ch.topic}: stamp field {c.stamp!r} (signal "
                f"{c.signal}) is not a time stamp: {str(st)[:60]}") from None


def _has_header(dec: Any) -> bool:
    if isinstance(dec, dict):
        return "header" in dec
    return hasattr(dec, "header")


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
