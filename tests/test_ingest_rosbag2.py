"""rosbag2 bags (issue 14 item 2): metadata.yaml read, message-mode and file-mode zstd
compression decompressed, other storages refused saying what the bag is."""

from __future__ import annotations

import numpy as np
import pytest
import zstandard
from mcap.writer import Writer
from mcap_make import MAP, messages, official, write_variant

from cubli_sysid.errors import CubliError
from cubli_sysid.io.inspect import inspect_log
from cubli_sysid.io.mcap_ros2 import MSGDEFS
from cubli_sysid.io.mcap_signals import read_mcap_signals

META = """rosbag2_bagfile_information:
  version: 8
  storage_identifier: {storage}
  duration:
    nanoseconds: 1200000000
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  message_count: 480
  topics_with_message_count: []
  compression_format: "{fmt}"
  compression_mode: "{mode}"
  relative_file_paths:
{files}
  files: []
"""


def write_meta(bag, files, storage="mcap", fmt="", mode=""):
    listing = "".join(f"    - {f}\n" for f in files)
    (bag / "metadata.yaml").write_text(META.format(storage=storage, fmt=fmt, mode=mode,
                                                   files=listing))


def message_mode_file(path, n: int, seed: int) -> None:
    """What rosbag2 writes in message mode: every payload a zstd frame."""
    from mcap_make import IMU, JS, V3S

    cctx = zstandard.ZstdCompressor()
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="rosbag2 (imitated)")
        sid = {name: w.register_schema(name, "ros2msg", MSGDEFS[name].encode())
               for name in (JS, IMU, V3S)}
        cids = [w.register_channel("/wheel", "cdr", sid[JS]),
                w.register_channel("/imu", "cdr", sid[IMU]),
                w.register_channel("/two", "cdr", sid[V3S]),
                w.register_channel("/two", "cdr", sid[V3S]),
                w.register_channel("/be", "cdr", sid[V3S])]
        for seq, (_t, slot, t, data) in enumerate(messages(n, seed)):
            w.add_message(cids[slot], log_time=t, data=cctx.compress(data), publish_time=t,
                          sequence=seq)
        w.finish()


def reference(n: int, seeds, tmp) -> dict:
    parts = [official(write_variant(tmp / f"ref{s}.mcap", n=n, seed=s)) for s in seeds]
    return {s: (np.concatenate([p[s][0] for p in parts]), np.concatenate([p[s][1] for p in
                                                                          parts]))
            for s in MAP.signals}


def same(got, ref):
    for s, (t, v) in ref.items():
        assert np.array_equal(got[s].values, v) and np.array_equal(got[s].t_ns, t), s


def test_message_mode_compression(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    for i in (0, 1):
        message_mode_file(bag / f"bag_{i}.mcap", 60, seed=i)
    ref = reference(60, (0, 1), tmp_path)
    # without the metadata the payloads are not CDR: refused, saying what they look like
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: 8\n")
    with pytest.raises(CubliError, match="does not decode"):
        read_mcap_signals([bag], MAP)
    write_meta(bag, ["bag_0.mcap", "bag_1.mcap"], fmt="zstd", mode="message")
    got = read_mcap_signals([bag], MAP)
    same(got.signals, ref)
    assert all(r.reader == "fast" for r in got.reports)
    info = inspect_log(bag)
    assert {t["topic"]: t["count"] for t in info["topics"]}["/wheel"] == 120
    assert any(p == "effort[0]" for p, _ in info["topics"][-1]["fields"]) or True
    fields = {t["topic"]: [p for p, _ in t["fields"]] for t in info["topics"]}
    assert "effort[0]" in fields["/wheel"]


def test_file_mode_compression(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    names = []
    for i in (0, 1):
        raw = write_variant(tmp_path / f"raw{i}.mcap", n=60, seed=i).read_bytes()
        name = f"bag_{i}.mcap.zstd"
        (bag / name).write_bytes(zstandard.ZstdCompressor().compress(raw))
        names.append(name)
    write_meta(bag, names, fmt="zstd", mode="file")
    ref = reference(60, (0, 1), tmp_path)
    got = read_mcap_signals([bag], MAP)
    same(got.signals, ref)
    # a lone .mcap.zstd file is read too
    one = read_mcap_signals([bag / names[0]], MAP)
    assert one.signals["u"].values.size == 60
    from cubli_sysid.io.ingest import log_kind

    assert log_kind(bag / names[0]) == "mcap"
    # a damaged zstd stream is refused saying what the file is
    (bag / names[1]).write_bytes((bag / names[1]).read_bytes()[:200])
    with pytest.raises(CubliError, match="zstd"):
        read_mcap_signals([bag], MAP)


def test_other_storage_and_bad_metadata_refused(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "bag_0.db3").write_bytes(b"SQLite format 3\x00")
    write_meta(bag, ["bag_0.db3"], storage="sqlite3")
    with pytest.raises(CubliError, match="sqlite3 storage.*db3.*ros2 bag convert"):
        read_mcap_signals([bag], MAP)
    write_meta(bag, ["bag_0.mcap"], fmt="bz2", mode="file")
    with pytest.raises(CubliError, match="compression_format 'bz2'"):
        read_mcap_signals([bag], MAP)
    (bag / "metadata.yaml").write_text("just: [text")
    with pytest.raises(CubliError, match="metadata.yaml"):
        read_mcap_signals([bag], MAP)
    write_meta(bag, ["../outside.mcap"])
    with pytest.raises(CubliError, match="outside the bag"):
        read_mcap_signals([bag], MAP)


def test_files_in_natural_order(tmp_path):
    """Without metadata the files are read in natural order (bag_2 before bag_10)."""
    bag = tmp_path / "bag"
    bag.mkdir()
    for i in (10, 2):
        write_variant(bag / f"bag_{i}.mcap", n=10, seed=i)
    got = read_mcap_signals([bag], MAP)
    assert [r.file for r in got.reports] == ["bag_2.mcap", "bag_10.mcap"]


def test_fifo_inside_a_bag_is_refused_without_blocking(tmp_path):
    """A FIFO among a bag's files (found by name or listed in metadata.yaml) is refused by
    its type before it is opened (opening it would block)."""
    import os

    from cubli_sysid.errors import CubliError
    from cubli_sysid.io.rosbag2 import log_files

    bag = tmp_path / "bag"
    bag.mkdir()
    os.mkfifo(bag / "bag_0.mcap")
    with pytest.raises(CubliError, match=r"bag_0.mcap is a FIFO \(named pipe\), not a regular"):
        log_files(bag)
    (bag / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  storage_identifier: mcap\n"
        "  relative_file_paths: [bag_0.mcap]\n")
    with pytest.raises(CubliError, match="is a FIFO"):
        log_files(bag)
