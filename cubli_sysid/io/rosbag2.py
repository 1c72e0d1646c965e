"""rosbag2 bags: which files a log path stands for, and how they are compressed.

A bag is a directory with a ``metadata.yaml`` (written by ``ros2 bag record``) and its
storage files. The metadata gives the files in recording order (``relative_file_paths``),
the storage (only ``mcap`` is read; ``sqlite3`` bags are refused with what to do) and the
compression: ``compression_format: zstd`` with ``compression_mode: file`` (each file is a
zstd stream, ``bag_0.mcap.zstd``) or ``message`` (every message payload is a zstd frame). A
directory without metadata is read as its ``.mcap`` (and ``.mcap.zstd``) files in natural
order (``bag_2`` before ``bag_10``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from cubli_sysid.errors import CubliError
from cubli_sysid.io.files import refuse_special_file

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
_STORAGE_SUFFIX = {"sqlite3": ".db3"}


@dataclass(frozen=True)
class LogFile:
    """One MCAP file to read.

    Attributes
    ----------
    path : Path
    file_compression : str
        ``"zstd"`` if the whole file is a zstd stream (rosbag2 file mode), else ``""``.
    message_compression : str
        ``"zstd"`` if every message payload is a zstd frame (rosbag2 message mode).
    bag : Path or None
        The bag directory it belongs to.
    last : bool
        Last file of a bag of several files (a recorder killed at the wrong moment may
        leave it empty or cut in its header: then it is skipped with a warning).
    """

    path: Path
    file_compression: str = ""
    message_compression: str = ""
    bag: Path | None = None
    last: bool = False

    @property
    def name(self) -> str:
        """File name for messages."""
        return self.path.name


def _natural(p: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def _starts_zstd(p: Path) -> bool:
    try:
        with open(p, "rb") as fh:
            return fh.read(4) == ZSTD_MAGIC
    except OSError:
        return False


def log_files(path: str | Path) -> list[LogFile]:
    """The MCAP files a log path stands for (a file, or a rosbag2 directory)."""
    p = Path(path)
    if not p.exists():
        raise CubliError(f"log not found: {p}")
    if not p.is_dir():
        return [LogFile(p, "zstd" if _starts_zstd(p) else "")]
    meta = p / "metadata.yaml"
    if meta.is_file():
        return _from_metadata(p, read_metadata(meta))
    files = _bag_files(p)
    return [LogFile(f, "zstd" if _starts_zstd(f) else "", "", p, i == len(files) - 1
                    and len(files) > 1) for i, f in enumerate(files)]


def _bag_files(p: Path) -> list[Path]:
    files = sorted([*p.glob("*.mcap"), *p.glob("*.mcap.zstd")], key=_natural)
    if not files:
        raise CubliError(f"{p}: directory holds no .mcap files (is it a rosbag2 bag?)")
    for f in files:  # a FIFO or device in the bag would block or never end
        refuse_special_file(f, "log file")
    return files


def read_metadata(meta: Path) -> dict:
    """The ``rosbag2_bagfile_information`` of a ``metadata.yaml`` (CubliError if it is not
    one)."""
    import yaml

    try:
        doc = yaml.safe_load(meta.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise CubliError(f"{meta}: not a readable rosbag2 metadata.yaml "
                         f"({type(exc).__name__})") from None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise CubliError(f"{meta}: no rosbag2_bagfile_information (not a rosbag2 "
                         "metadata.yaml)")
    return info


def _from_metadata(bag: Path, info: dict) -> list[LogFile]:
    storage = str(info.get("storage_identifier", "mcap") or "mcap")
    if storage != "mcap":
        suf = _STORAGE_SUFFIX.get(storage, "")
        raise CubliError(
            f"{bag}: a rosbag2 bag in {storage} storage{f' ({suf} files)' if suf else ''}; "
            "only MCAP storage is read: convert it with `ros2 bag convert` (output "
            "storage_id: mcap)")
    fmt = str(info.get("compression_format", "") or "").lower()
    mode = str(info.get("compression_mode", "") or "").lower()
    if fmt not in ("", "zstd"):
        raise CubliError(f"{bag}: rosbag2 compression_format {fmt!r} is not supported "
                         "(zstd is)")
    if fmt and mode not in ("file", "message"):
        raise CubliError(f"{bag}: rosbag2 compression_mode {mode!r} with format {fmt} "
                         "(expected file or message)")
    rel = info.get("relative_file_paths")
    if rel is None:  # an older or hand-written metadata.yaml: the bag's files
        rel = [f.name for f in _bag_files(bag)]
    if not isinstance(rel, list) or not rel or not all(isinstance(x, str) for x in rel):
        raise CubliError(f"{bag}: metadata.yaml lists no relative_file_paths")
    out = []
    for i, name in enumerate(rel):
        f = bag / name
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise CubliError(f"{bag}: metadata.yaml names a file outside the bag: {name}")
        last = i == len(rel) - 1 and len(rel) > 1
        refuse_special_file(f, "log file")  # a FIFO or device would block or never end
        if not f.is_file():
            if last:
                out.append(LogFile(f, "", "", bag, True))
                continue
            raise CubliError(f"{bag}: {name} (listed in metadata.yaml) is missing")
        fc = "zstd" if (fmt == "zstd" and mode == "file") or _starts_zstd(f) else ""
        mc = "zstd" if fmt == "zstd" and mode == "message" else ""
        out.append(LogFile(f, fc, mc, bag, last))
    return out
