"""MCAP test files written by the official writers, and values read by the official decoder.

``write_variant`` writes a small ROS 2 log with ``mcap.writer.Writer`` and any of its options
(chunked or not, zstd/lz4/none, chunk size, indexes, statistics, summary offsets, chunk and
data CRCs): a JointState topic, an Imu topic, a topic with two channels, a topic in
big-endian CDR. ``official`` reads values with ``mcap.reader`` + ``mcap_ros2.decoder`` in
file order, independently of the project's readers.
"""

from __future__ import annotations

import numpy as np
from mcap.writer import CompressionType, IndexType, Writer

from cubli_sysid.io.channels import channel_map_from_mapping
from cubli_sysid.io.mcap_ros2 import MSGDEFS

T0 = 1_700_000_000 * 10**9
JS = "sensor_msgs/msg/JointState"
IMU = "sensor_msgs/msg/Imu"
V3S = "geometry_msgs/msg/Vector3Stamped"

MAP = channel_map_from_mapping({
    "time": {"stamp": "header.stamp"},
    "signals": {
        "u": {"topic": "/wheel", "field": "effort[0]"},
        "w": {"topic": "/wheel", "field": "velocity[1]", "scale": 2.0},
        "g": {"topic": "/imu", "field": "angular_velocity.x", "stamp": "log_time"},
        "two": {"topic": "/two", "field": "vector.x"},
        "be": {"topic": "/be", "field": "vector.y"},
    },
})

COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
               "none": CompressionType.NONE}


def encoder(name: str):
    from mcap_ros2._dynamic import serialize_dynamic

    return serialize_dynamic(name, MSGDEFS[name])[name]


def big_endian_v3s(sec: int, nsec: int, x: float, y: float, z: float, frame: str = "e") -> bytes:
    """A Vector3Stamped in big-endian CDR (encapsulation 00 00)."""
    fb = frame.encode() + b"\x00"
    body = sec.to_bytes(4, "big", signed=True) + nsec.to_bytes(4, "big") \
        + len(fb).to_bytes(4, "big") + fb
    body += b"\x00" * (-len(body) % 8)  # float64 alignment (offsets after the header)
    return b"\x00\x00\x00\x00" + body + np.array([x, y, z], ">f8").tobytes()


def messages(n: int, seed: int = 0) -> list[tuple[str, int, int, bytes]]:
    """(topic, channel slot, log time, data) in write order."""
    rng = np.random.default_rng(seed)
    js, imu, v3 = encoder(JS), encoder(IMU), encoder(V3S)
    out = []
    for k in range(n):
        t = T0 + k * 10_000_000 + int(rng.integers(0, 1000))
        hdr = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9},
               "frame_id": "f" * int(rng.integers(0, 5))}
        nv = int(rng.integers(2, 4))
        out.append(("/wheel", 0, t + 11, js({
            "header": hdr, "name": ["a"] * int(rng.integers(0, 3)),
            "position": rng.normal(size=int(rng.integers(0, 3))).tolist(),
            "velocity": rng.normal(size=nv).tolist(), "effort": [float(rng.normal())]})))
        if k % 2 == 0:
            out.append(("/imu", 1, t + 13, imu({
                "header": hdr, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                "orientation_covariance": [0.0] * 9,
                "angular_velocity": {"x": float(rng.normal()), "y": 0.0, "z": 0.0},
                "angular_velocity_covariance": [0.0] * 9,
                "linear_acceleration": {"x": 0.0, "y": 0.0, "z": 9.81},
                "linear_acceleration_covariance": [0.0] * 9})))
        out.append(("/two", 2 + k % 2, t + 17, v3({
            "header": hdr, "vector": {"x": float(rng.normal()), "y": 0.0, "z": 0.0}})))
        out.append(("/be", 4, t + 19, big_endian_v3s(t // 10**9, t % 10**9, 0.5,
                                                      float(rng.normal()), 1.5)))
    return out


def write_variant(path, n: int = 120, seed: int = 0, **opts) -> object:
    """The test log with ``Writer(**opts)`` (options as the writer names them)."""
    with open(path, "wb") as fh:
        w = Writer(fh, **opts)
        w.start(profile="ros2", library="cubli-sysid tests")
        sid = {name: w.register_schema(name, "ros2msg", MSGDEFS[name].encode())
               for name in (JS, IMU, V3S)}
        cids = [w.register_channel("/wheel", "cdr", sid[JS]),
                w.register_channel("/imu", "cdr", sid[IMU]),
                w.register_channel("/two", "cdr", sid[V3S]),
                w.register_channel("/two", "cdr", sid[V3S]),
                w.register_channel("/be", "cdr", sid[V3S])]
        for seq, (_topic, slot, t, data) in enumerate(messages(n, seed)):
            w.add_message(cids[slot], log_time=t, data=data, publish_time=t, sequence=seq)
        w.finish()
    return path


def official(path, chmap=MAP) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(t_ns, values) per signal by mcap's reader and mcap_ros2's decoder, file order."""
    from mcap.reader import NonSeekingReader
    from mcap_ros2.decoder import DecoderFactory

    from cubli_sysid.io.channels import LOG_TIME, get_field

    acc = {s: ([], []) for s in chmap.signals}
    with open(path, "rb") as fh:  # record by record, in file order, CRCs validated
        rd = NonSeekingReader(fh, decoder_factories=[DecoderFactory()], validate_crcs=True)
        for _sc, ch, msg, dec in rd.iter_decoded_messages(log_time_order=False):
            for c in chmap.signals.values():
                if c.topic != ch.topic:
                    continue
                acc[c.signal][1].append(float(get_field(dec, c.path)) * c.scale)
                if c.stamp == LOG_TIME:
                    acc[c.signal][0].append(msg.log_time)
                else:
                    st = get_field(dec, c.stamp_path)
                    acc[c.signal][0].append(st.sec * 10**9 + st.nanosec)
    return {s: (np.array(t, np.int64), np.array(v, float)) for s, (t, v) in acc.items()}


def same_as_official(got: dict, ref: dict) -> None:
    assert set(got) == set(ref)
    for s, (t, v) in ref.items():
        assert got[s].values.size == v.size, s
        assert np.array_equal(got[s].values.view(np.uint64), v.view(np.uint64)), s
        assert np.array_equal(got[s].t_ns, t), s


__all__ = ["COMPRESSION", "IndexType", "MAP", "official", "same_as_official",
           "write_variant"]
