"""What the MCAP readers share: the magic check, file lists, raw signals."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError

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
