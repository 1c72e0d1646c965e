"""What the MCAP readers share: the magic check, file lists, raw signals."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

MCAP_MAGIC = b"\x89MCAP0\r\n"


def unique_sorted(a: np.ndarray) -> np.ndarray:
    """``numpy.unique(a)`` of a 1-D integer array (times, offsets), by a sort and a
    comparison of neighbours (numpy 2's hash-based ``unique`` takes ~0.4 s for 250 000
    int64 log times; this ~3 ms)."""
    s = np.sort(np.asarray(a).ravel())
    if s.size < 2:
        return s
    keep = np.empty(s.size, dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def is_mcap(path: str | Path) -> bool:
    """True for a rosbag2 directory or a file starting with the MCAP magic bytes."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file() or any(p.glob("*.mcap")) \
            or any(p.glob("*.mcap.zstd"))
    try:
        with open(p, "rb") as fh:
            head = fh.read(8)
    except OSError:
        return False
    # a whole file compressed with zstd (rosbag2 file mode) counts if it is named so
    return head == MCAP_MAGIC or (head[:4] == b"\x28\xb5\x2f\xfd"
                                  and p.name.endswith(".mcap.zstd"))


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
    auto_log_time : bool
        The map asked for ``header.stamp`` but the message type has no header: the samples
        are placed by their log time (``headerless`` is then True too).
    """

    signal: str
    topic: str
    field: str
    t_ns: np.ndarray
    values: np.ndarray
    headerless: bool
    file_index: np.ndarray | None = None
    files: tuple[str, ...] = ()
    auto_log_time: bool = False
