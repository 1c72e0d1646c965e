"""Channel maps: where each signal lives in a log (docs/channel-map.md).

A channel map is a TOML file with one table per signal::

    [time]
    stamp = "header.stamp"          # or "log_time", or a field holding seconds

    [signals.omega_h]
    topic = "/imu"                  # MCAP topic, or HDF5 dataset path
    field = "angular_velocity.x"    # dotted path into the message, [i] for arrays
    scale = 1.0                     # optional factor to SI
    stamp = "log_time"              # optional per-signal override of [time] stamp

For foreign HDF5 files (MATLAB v7.3 ``.mat`` included) ``topic`` is a dataset path,
``field`` is empty or ``[i]`` (a column of a 2-D dataset) and ``[time] dataset`` may name a
dataset of sample times in seconds (without it, samples are consecutive at the design's fs).
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.io.files import data_path, load_toml

#: Time sources understood besides a field path.
HEADER_STAMP = "header.stamp"
LOG_TIME = "log_time"

_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]|(\.)")


def parse_field_path(path: str) -> tuple[str | int, ...]:
    """Split ``"a.b[2].c"`` into ``("a", "b", 2, "c")``; ``""`` is the message itself.

    Raises
    ------
    CubliError
        On a malformed path (the message names the path and the position).
    """
    path = path.strip()
    out: list[str | int] = []
    pos = 0
    expect_name = True
    while pos < len(path):
        m = _TOKEN.match(path, pos)
        if m is None:
            raise CubliError(f"field path {path!r}: unexpected {path[pos]!r} at position {pos}")
        name, idx, dot = m.groups()
        if name is not None:
            if not expect_name:
                raise CubliError(f"field path {path!r}: missing '.' before {name!r}")
            out.append(name)
            expect_name = False
        elif idx is not None:
            if not out and pos == 0:
                out.append(int(idx))
            else:
                if expect_name:
                    raise CubliError(f"field path {path!r}: '[' after '.' at position {pos}")
                out.append(int(idx))
            expect_name = False
        else:
            if expect_name:
                raise CubliError(f"field path {path!r}: empty name at position {pos}")
            expect_name = True
        pos = m.end()
    if expect_name and out:
        raise CubliError(f"field path {path!r}: ends with '.'")
    return tuple(out)


def get_field(msg: Any, path: tuple[str | int, ...]) -> Any:
    """Follow a parsed field path into a decoded message (object attributes or dicts).

    Raises
    ------
    KeyError
        With the failing path prefix as its argument.
    """
    cur = msg
    for i, key in enumerate(path):
        try:
            if isinstance(key, int):
                cur = cur[key]
            elif isinstance(cur, Mapping):
                cur = cur[key]
            else:
                cur = getattr(cur, key)
        except (KeyError, IndexError, AttributeError, TypeError):
            raise KeyError(format_field_path(path[: i + 1])) from None
    return cur


def format_field_path(path: tuple[str | int, ...]) -> str:
    """Inverse of :func:`parse_field_path`."""
    s = ""
    for k in path:
        s += f"[{k}]" if isinstance(k, int) else (f".{k}" if s else k)
    return s


def _sec_nanosec(value: Any) -> tuple[Any, Any] | None:
    """``(sec, nanosec)`` of a ``{sec, nanosec}`` / ``{sec, nsec}`` record, else None."""
    for ns_key in ("nanosec", "nsec"):
        try:
            return get_field(value, ("sec",)), get_field(value, (ns_key,))
        except KeyError:
            continue
    return None


def stamp_seconds(value: Any) -> float:
    """Seconds of a stamp value: a number, or a ``{sec, nanosec}`` / ``{sec, nsec}`` record."""
    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
        return float(value)
    parts = _sec_nanosec(value)
    if parts is None:
        raise CubliError(
            f"time stamp {value!r} is neither a number nor a {{sec, nanosec}} record")
    return float(parts[0]) + 1e-9 * float(parts[1])


def stamp_nanoseconds(value: Any) -> int:
    """Like :func:`stamp_seconds` but exact integer nanoseconds."""
    parts = _sec_nanosec(value)
    if parts is not None:
        return int(parts[0]) * 1_000_000_000 + int(parts[1])
    return int(round(stamp_seconds(value) * 1e9))


@dataclass(frozen=True)
class Channel:
    """Where one signal lives.

    Attributes
    ----------
    signal : str
        Signal name (``u``, ``theta_h``...).
    topic : str
        MCAP topic or HDF5 dataset path.
    field : str
        Field path inside the message (``""``: the message or dataset itself).
    scale : float
        Factor converting the logged value to SI.
    stamp : str
        Time source: ``"header.stamp"``, ``"log_time"`` or a field path holding seconds.
    role : str
        ``"input"``, ``"output"``, ``"reference"`` or ``""`` (not said). In single-input
        estimation, other signals with role ``"input"`` are checked for excitation.
    unit : str
        SI unit of the scaled signal (``""``: the default of a known signal name).
    """

    signal: str
    topic: str
    field: str = ""
    scale: float = 1.0
    stamp: str = HEADER_STAMP
    role: str = ""
    unit: str = ""

    @property
    def path(self) -> tuple[str | int, ...]:
        """The parsed field path."""
        return parse_field_path(self.field)

    @property
    def stamp_path(self) -> tuple[str | int, ...] | None:
        """Parsed stamp path, or None for ``log_time``."""
        return None if self.stamp == LOG_TIME else parse_field_path(self.stamp)


@dataclass(frozen=True)
class ChannelMap:
    """A parsed channel map.

    Attributes
    ----------
    signals : dict of str to Channel
    time_dataset : str or None
        For foreign HDF5: dataset of sample times [s].
    origin : str
        File the map came from (for messages).
    """

    signals: dict[str, Channel]
    time_dataset: str | None = None
    origin: str = "channel map"
    extra: dict = field(default_factory=dict)
    layout: tuple[str, ...] | None = None

    def subset(self, names: tuple[str, ...]) -> ChannelMap:
        """The channels of ``names`` (CubliError naming a missing one)."""
        missing = [n for n in names if n not in self.signals]
        if missing:
            raise CubliError(
                f"{self.origin}: no [signals.{missing[0]}] table (it maps "
                f"{', '.join(self.signals) or 'nothing'})")
        return ChannelMap({n: self.signals[n] for n in names}, self.time_dataset, self.origin,
                          layout=self.layout)

    def topics(self) -> list[str]:
        """Distinct topics, in signal order."""
        return list(dict.fromkeys(c.topic for c in self.signals.values()))


def channel_map_from_mapping(doc: Mapping, origin: str = "channel map") -> ChannelMap:
    """Validate a parsed TOML document and build a :class:`ChannelMap`."""
    unknown = set(doc) - {"time", "signals", "layout"}
    if unknown:
        raise CubliError(f"{origin}: unknown table(s) {', '.join(sorted(unknown))} "
                         "(expected [time], [layout] and [signals.NAME])")
    layout = _layout(doc.get("layout"), origin)
    time = doc.get("time", {})
    if not isinstance(time, Mapping):
        raise CubliError(f"{origin}: [time] must be a table")
    bad = set(time) - {"stamp", "dataset"}
    if bad:
        raise CubliError(f"{origin}: [time]: unknown key(s) {', '.join(sorted(bad))}")
    default_stamp = time.get("stamp", HEADER_STAMP)
    if not isinstance(default_stamp, str):
        raise CubliError(f"{origin}: [time] stamp must be a string")
    tds = time.get("dataset")
    if tds is not None and not isinstance(tds, str):
        raise CubliError(f"{origin}: [time] dataset must be a string")
    sigs = doc.get("signals")
    if not isinstance(sigs, Mapping) or not sigs:
        raise CubliError(f"{origin}: no [signals.NAME] tables")
    out: dict[str, Channel] = {}
    for name, t in sigs.items():
        where = f"{origin}: [signals.{name}]"
        if not isinstance(t, Mapping):
            raise CubliError(f"{where} must be a table")
        bad = set(t) - {"topic", "field", "scale", "stamp", "role", "unit"}
        if bad:
            raise CubliError(f"{where}: unknown key(s) {', '.join(sorted(bad))}")
        role, unit = t.get("role", ""), t.get("unit", "")
        if role not in ("", "input", "output", "reference"):
            raise CubliError(f"{where}: 'role' must be input, output or reference")
        if not isinstance(unit, str) or len(unit) > 32:
            raise CubliError(f"{where}: 'unit' must be a short string (e.g. \"V\")")
        topic = t.get("topic")
        if not isinstance(topic, str) or not topic:
            raise CubliError(f"{where}: 'topic' (a non-empty string) is required")
        fld = t.get("field", "")
        if not isinstance(fld, str):
            raise CubliError(f"{where}: 'field' must be a string")
        scale = t.get("scale", 1.0)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) \
                or not np.isfinite(scale) or scale == 0:
            raise CubliError(f"{where}: 'scale' must be a finite non-zero number")
        stamp = t.get("stamp", default_stamp)
        if not isinstance(stamp, str):
            raise CubliError(f"{where}: 'stamp' must be a string")
        try:
            parse_field_path(fld)
            if stamp != LOG_TIME:
                parse_field_path(stamp)
        except CubliError as exc:
            raise CubliError(f"{where}: {exc}") from None
        out[str(name)] = Channel(str(name), topic, fld, float(scale), stamp, role, unit)
    return ChannelMap(out, tds, origin, layout=layout)


#: Axis names of an already-segmented array (``[layout] axes``).
LAYOUT_AXES = ("sample", "channel", "realization", "period")


def _layout(table: Any, origin: str) -> tuple[str, ...] | None:
    """``[layout] axes = [...]``: the axes of already-segmented arrays, in their order."""
    if table is None:
        return None
    if not isinstance(table, Mapping) or set(table) - {"axes"}:
        raise CubliError(f"{origin}: [layout] takes one key, axes = [...] (names from "
                         f"{', '.join(LAYOUT_AXES)})")
    axes = table.get("axes")
    if not isinstance(axes, list) or not all(isinstance(a, str) for a in axes) \
            or len(set(axes)) != len(axes) or set(axes) - set(LAYOUT_AXES) \
            or "sample" not in axes:
        raise CubliError(f"{origin}: [layout] axes must list distinct names from "
                         f"{', '.join(LAYOUT_AXES)}, with \"sample\" (e.g. [\"sample\", "
                         "\"channel\", \"realization\", \"period\"])")
    return tuple(axes)


def read_channel_map(path: str | Path) -> ChannelMap:
    """Read and validate a channel-map TOML file."""
    return channel_map_from_mapping(load_toml(path, "channel map"), origin=str(path))


def default_channel_map() -> ChannelMap:
    """The map of the simulator's ROS 2 layout (``data/channel-maps/simulator.toml``)."""
    p = data_path("channel-maps", "simulator.toml")
    doc = tomllib.loads(p.read_text(encoding="utf-8"))
    return channel_map_from_mapping(doc, origin="default channel map (simulator.toml)")
