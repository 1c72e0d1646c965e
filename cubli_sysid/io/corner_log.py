"""Corner experiment logs: HDF5 and ROS 2 MCAP writers and the HDF5 reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cubli_sysid.corner.design import CornerDesign
from cubli_sysid.corner.simulation import CORNER_SIGNAL_UNITS, TRUTH_UNITS, CornerResult
from cubli_sysid.corner.tilt import (
    ImuLayout,
)
from cubli_sysid.errors import CubliError
from cubli_sysid.io.design3d import read_design3d_group, write_design3d_group

CORNER_SCHEMA = "cubli-sysid/corner-experiment"


SCHEMA_VERSION = 1


# --------------------------------------------------------------------------- HDF5


def write_corner_hdf5(path: str | Path, result: CornerResult, force: bool = False) -> Path:
    """Write a corner experiment in the layout of the module docstring (atomically).

    Raises
    ------
    CubliError
        If the output exists and ``force`` is False, or its directory is unusable.
    """
    from cubli_sysid import __version__
    from cubli_sysid.io.files import atomic_output
    from cubli_sysid.io.h5safe import memory_h5  # a full disk: an ordinary error

    with atomic_output(path, force=force) as tmp:
        with memory_h5(tmp) as fh:
            fh.attrs["schema"] = CORNER_SCHEMA
            fh.attrs["schema_version"] = SCHEMA_VERSION
            fh.attrs["fs"] = result.fs
            fh.attrs["tool_version"] = __version__
            fh.attrs["metadata"] = json.dumps(result.metadata, sort_keys=True)
            if result.design is not None:
                write_design3d_group(fh, result.design)
            gi = fh.create_group("imu")
            gi.create_dataset("positions", data=result.layout.positions).attrs["unit"] = "m"
            gi.create_dataset("rotations", data=result.layout.rotations)
            rg = fh.create_group("realizations", track_order=True)
            for j, sig in enumerate(result.realizations):
                g = rg.create_group(str(j), track_order=True)
                for k, v in result.info[j].items():
                    g.attrs[k] = v
                for name, data in sig.items():
                    g.create_dataset(name, data=np.asarray(data, dtype=np.float64)).attrs[
                        "unit"] = CORNER_SIGNAL_UNITS[name]
                gt = g.create_group("truth", track_order=True)
                for name, data in result.truth[j].items():
                    gt.create_dataset(name, data=np.asarray(data, dtype=np.float64)).attrs[
                        "unit"] = TRUTH_UNITS[name]
                if result.imu is not None:
                    gm = g.create_group("imu")
                    gm.create_dataset("acc", data=result.imu[j]["acc"]).attrs["unit"] = "m/s^2"
                    gm.create_dataset("gyro", data=result.imu[j]["gyro"]).attrs["unit"] = "rad/s"
    return Path(path)


def read_corner_hdf5(path: str | Path) -> CornerResult:
    """Read a file of :func:`write_corner_hdf5` (untrusted-file checks of :mod:`io.hdf5`)."""
    import h5py

    from cubli_sysid.io.h5safe import _attr, open_h5, read_array, safe_child

    with open_h5(path, "corner experiment") as fh:
        schema = _attr(fh, "schema", str, required=False, default="")
        if schema != CORNER_SCHEMA:
            raise CubliError(f"{path}: not a corner experiment file (schema {schema!r})")
        version = _attr(fh, "schema_version", int, required=False, default=1)
        if version > SCHEMA_VERSION:
            raise CubliError(f"{path}: schema_version {version} is newer than this tool reads")
        fs = _attr(fh, "fs", float)
        try:
            metadata = json.loads(_attr(fh, "metadata", str, required=False, default="{}"))
        except json.JSONDecodeError:
            metadata = {}
        design = None
        g = safe_child(fh, "design3d", h5py.Group, required=False)
        if g is not None:
            try:
                design = CornerDesign.of(read_design3d_group(g))
            except CubliError as exc:
                raise CubliError(f"{path}:/design3d: {exc}") from None
        gi = safe_child(fh, "imu", h5py.Group)
        pos = read_array(gi, "positions", ndim=2)
        rot = read_array(gi, "rotations", ndim=3)
        try:
            layout = ImuLayout(pos, rot)
        except CubliError as exc:
            raise CubliError(f"{path}:/imu: {exc}") from None
        rg = safe_child(fh, "realizations", h5py.Group)
        keys = sorted(rg.keys(), key=lambda k: int(k) if k.isdigit() else -1)
        if not keys or not all(k.isdigit() for k in keys):
            raise CubliError(f"{path}: /realizations must hold groups 0, 1, 2, ...")
        reals, truth, imu, info = [], [], [], []
        for k in keys:
            gk = safe_child(rg, k, h5py.Group)
            sig = {}
            for name in CORNER_SIGNAL_UNITS:
                if name in gk:
                    sig[name] = read_array(gk, name, ndim=1)
            lengths = {v.size for v in sig.values()}
            if len(lengths) != 1:
                raise CubliError(f"{path}: /realizations/{k}: signals of unequal length")
            gt = safe_child(gk, "truth", h5py.Group)
            truth.append({name: read_array(gt, name, ndim=1) for name in TRUTH_UNITS})
            gm = safe_child(gk, "imu", h5py.Group, required=False)
            if gm is not None:
                imu.append({"acc": read_array(gm, "acc", ndim=3),
                            "gyro": read_array(gm, "gyro", ndim=3)})
            info.append({a: (int(gk.attrs[a]) if a != "start_time" else float(gk.attrs[a]))
                         for a in ("realization", "experiment", "start_sample", "start_time")
                         if a in gk.attrs})
            reals.append(sig)
    return CornerResult(fs, design, reals, truth, imu if imu else None, info, layout, metadata)


# --------------------------------------------------------------------------- ROS 2 MCAP

#: Topics of :func:`write_corner_mcap`: (message type, content).
CORNER_TOPICS: dict[str, tuple[str, str]] = {
    "/cubli/imu": ("sensor_msgs/msg/Imu", "angular_velocity.x/y/z = omega_h1..3 (gyro mean)"),
    "/cubli/wheels": ("sensor_msgs/msg/JointState",
                      "name = [wheel1, wheel2, wheel3], velocity = omega_w1..3, effort = u1..3"),
    "/cubli/tilt": ("geometry_msgs/msg/Vector3Stamped", "vector.x = beta, vector.y = gamma"),
    "/cubli/excitation": ("sensor_msgs/msg/JointState",
                          "name = [excitation1..3], effort = r1..3 (with a design only)"),
    "/cubli/imu_raw/<i>": ("sensor_msgs/msg/Imu",
                           "raw IMU i in its own frame (with log_imu only)"),
}


#: Delay between a sample instant (header stamp) and its log time [ns].
RECEIVE_DELAY_NS = 1_000_000


def write_corner_mcap(path: str | Path, result: CornerResult, force: bool = False) -> Path:
    """Write a corner simulation as a ROS 2 MCAP log (topics of :data:`CORNER_TOPICS`).

    Messages are CDR with ``ros2msg`` schemas (the definitions of
    :mod:`cubli_sysid.io.mcap_ros2`). Header stamps are the sample instants (time 0 is
    the start of the simulation, lead-in included), log and publish times are the stamp
    plus :data:`RECEIVE_DELAY_NS`. SI units. MCAP metadata ``cubli-sysid`` holds the
    schema name, fs, the segment table and the simulation metadata as JSON.
    """
    from mcap_ros2.writer import Writer

    from cubli_sysid.io.files import atomic_output
    from cubli_sysid.io.mcap_ros2 import MSGDEFS

    res = result
    with atomic_output(path, force=force) as tmp:
        with open(tmp, "wb") as fh:
            writer = Writer(fh)
            sch = {name: writer.register_msgdef(name, text) for name, text in MSGDEFS.items()}
            seq: dict[str, int] = {}

            def put(topic: str, kind: str, msg: dict, t_ns: int) -> None:
                n = seq.get(topic, 0)
                lt = t_ns + RECEIVE_DELAY_NS
                writer.write_message(topic, sch[kind], msg, log_time=lt, publish_time=lt,
                                     sequence=n)
                seq[topic] = n + 1

            zero3 = {"x": 0.0, "y": 0.0, "z": 0.0}
            none9 = [-1.0] + [0.0] * 8
            for j, sig in enumerate(res.realizations):
                cols = {k: np.asarray(v, dtype=np.float64).tolist() for k, v in sig.items()}
                stamps = np.round(np.asarray(sig["t"]) * 1e9).astype(np.int64).tolist()
                raw = res.imu[j] if res.imu is not None else None
                for k, st in enumerate(stamps):
                    hdr = {"stamp": {"sec": st // 10**9, "nanosec": st % 10**9},
                           "frame_id": "cubli_body"}
                    put("/cubli/imu", "sensor_msgs/msg/Imu", {
                        "header": hdr, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                        "orientation_covariance": none9,
                        "angular_velocity": {"x": cols["omega_h1"][k], "y": cols["omega_h2"][k],
                                             "z": cols["omega_h3"][k]},
                        "angular_velocity_covariance": none9,
                        "linear_acceleration": zero3, "linear_acceleration_covariance": none9,
                    }, st)
                    put("/cubli/wheels", "sensor_msgs/msg/JointState", {
                        "header": hdr, "name": ["wheel1", "wheel2", "wheel3"], "position": [],
                        "velocity": [cols[f"omega_w{i}"][k] for i in (1, 2, 3)],
                        "effort": [cols[f"u{i}"][k] for i in (1, 2, 3)],
                    }, st)
                    put("/cubli/tilt", "geometry_msgs/msg/Vector3Stamped", {
                        "header": hdr,
                        "vector": {"x": cols["beta"][k], "y": cols["gamma"][k], "z": 0.0},
                    }, st)
                    if "r1" in cols:
                        put("/cubli/excitation", "sensor_msgs/msg/JointState", {
                            "header": hdr, "name": ["excitation1", "excitation2", "excitation3"],
                            "position": [], "velocity": [],
                            "effort": [cols[f"r{i}"][k] for i in (1, 2, 3)],
                        }, st)
                    if raw is not None:
                        for i in range(raw["acc"].shape[1]):
                            a, g = raw["acc"][k, i], raw["gyro"][k, i]
                            put(f"/cubli/imu_raw/{i}", "sensor_msgs/msg/Imu", {
                                "header": {**hdr, "frame_id": f"imu{i}"},
                                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                                "orientation_covariance": none9,
                                "angular_velocity": {"x": float(g[0]), "y": float(g[1]),
                                                     "z": float(g[2])},
                                "angular_velocity_covariance": none9,
                                "linear_acceleration": {"x": float(a[0]), "y": float(a[1]),
                                                        "z": float(a[2])},
                                "linear_acceleration_covariance": none9,
                            }, st)
            writer.add_metadata("cubli-sysid", _corner_mcap_metadata(res))
            writer.finish()
    return Path(path)


def _corner_mcap_metadata(res: CornerResult) -> dict[str, str]:
    """The ``cubli-sysid`` MCAP metadata record of a corner log (strings, JSON inside)."""
    from cubli_sysid import __version__

    return {
        "schema": "cubli-sysid/corner-log",
        "tool_version": __version__,
        "fs": repr(float(res.fs)),
        "segments": json.dumps(res.info),
        "metadata": json.dumps(res.metadata, sort_keys=True),
        "imu_positions": json.dumps(res.layout.positions.tolist()),
        "imu_rotations": json.dumps(res.layout.rotations.tolist()),
    }
