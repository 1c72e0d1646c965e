"""Writer of simulated edge experiments as ROS 2 MCAP logs (what ``ros2 bag record`` gives).

Messages are CDR-encoded with the standard ROS 2 message types, their definitions
embedded as ``ros2msg`` schemas the way rosbag2 stores them (the type's ``.msg`` text,
then one ``MSG: pkg/Type`` block per dependency, separated by lines of ``=``):

=====================  ================================  =================================
topic                  type                              content
=====================  ================================  =================================
``/cubli/imu``         ``sensor_msgs/msg/Imu``           ``angular_velocity.x`` = omega_h
``/cubli/wheel``       ``sensor_msgs/msg/JointState``    ``name = ["wheel"]``,
                                                         ``velocity[0]`` = omega_w,
                                                         ``effort[0]`` = u (current command)
``/cubli/tilt``        ``geometry_msgs/msg/Vector3Stamped``  ``vector.x`` = theta_h
``/cubli/excitation``  ``sensor_msgs/msg/JointState``    ``name = ["excitation"]``,
                                                         ``effort[0]`` = r
=====================  ================================  =================================

All values are SI (rad, rad/s, A). Header stamps are the sample instants; log (and
publish) times add the simulated receive delay. Realizations are back to back with the
idle balancing before and after each one. The channel map for this layout ships as
``data/channel-maps/simulator.toml``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cubli_sysid.io.files import atomic_output

if TYPE_CHECKING:
    from cubli_sysid.edge.simulation import SimResult

# ROS 2 message definitions (field lists of the ROS 2 interfaces packages; without the
# comments of the originals).
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_IMU = (
    "std_msgs/Header header\n"
    "geometry_msgs/Quaternion orientation\n"
    "float64[9] orientation_covariance\n"
    "geometry_msgs/Vector3 angular_velocity\n"
    "float64[9] angular_velocity_covariance\n"
    "geometry_msgs/Vector3 linear_acceleration\n"
    "float64[9] linear_acceleration_covariance\n"
)
_JOINT_STATE = (
    "std_msgs/Header header\n"
    "string[] name\n"
    "float64[] position\n"
    "float64[] velocity\n"
    "float64[] effort\n"
)
_VECTOR3_STAMPED = "std_msgs/Header header\nVector3 vector\n"

_SEPARATOR = "=" * 80


def _concatenate(main: str, deps: list[tuple[str, str]]) -> str:
    parts = [main]
    for name, text in deps:
        parts.append(f"{_SEPARATOR}\nMSG: {name}\n{text}")
    return "\n".join(parts)


#: Embedded ``ros2msg`` schema text of each message type (with its dependencies).
MSGDEFS: dict[str, str] = {
    "sensor_msgs/msg/Imu": _concatenate(_IMU, [
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Quaternion", _QUATERNION),
        ("geometry_msgs/Vector3", _VECTOR3),
    ]),
    "sensor_msgs/msg/JointState": _concatenate(_JOINT_STATE, [
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
    ]),
    "geometry_msgs/msg/Vector3Stamped": _concatenate(_VECTOR3_STAMPED, [
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Vector3", _VECTOR3),
    ]),
}

#: Topic, message type and frame of each logged stream (order of ``SimResult.TOPICS``).
TOPIC_TYPES: dict[str, tuple[str, str]] = {
    "/cubli/imu": ("sensor_msgs/msg/Imu", "cubli_housing"),
    "/cubli/wheel": ("sensor_msgs/msg/JointState", "cubli_housing"),
    "/cubli/tilt": ("geometry_msgs/msg/Vector3Stamped", "cubli_housing"),
    "/cubli/excitation": ("sensor_msgs/msg/JointState", "cubli_housing"),
}

_NO_ESTIMATE = [-1.0] + [0.0] * 8  # ROS convention: covariance[0] = -1 means "not provided"


def _diag(var: float) -> list[float]:
    return [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var]


def write_ros2_mcap(path: str | Path, sim_result, force: bool = False,
                    inputs: tuple = ()) -> Path:
    """Write a simulation as a ROS 2 MCAP log (see the module docstring for the layout).

    Parameters
    ----------
    path : path-like
        Output ``.mcap`` file; written atomically, refused if it exists unless ``force``.
    sim_result : SimResult
        From :func:`cubli_sysid.simulation.simulate_edge`.
    force : bool
        Replace an existing output.
    inputs : sequence of path-like
        Input files of the command (the output may be none of them).

    Returns
    -------
    pathlib.Path
    """
    from mcap_ros2.writer import Writer

    from cubli_sysid.edge.simulation import TOPICS

    res = sim_result
    settings = res.settings
    gyro_cov = _diag(settings.gyro_noise ** 2)
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        with open(tmp, "wb") as fh:
            writer = Writer(fh)
            schemas = {name: writer.register_msgdef(name, text) for name, text in MSGDEFS.items()}
            seq = dict.fromkeys(TOPICS, 0)
            for i, block in enumerate(res.blocks):
                stamps = res.stamps_ns(i).tolist()
                log_times = (res.stamps_ns(i)[:, None] + res.receive_delay_ns[i]).tolist()
                order = np.argsort(res.receive_delay_ns[i], axis=1, kind="stable").tolist()
                cols = {s: np.asarray(block[s], dtype=np.float64).tolist() for s in block}
                r, u = cols["r"], cols["u"]
                th, wh, ww = cols["theta_h"], cols["omega_h"], cols["omega_w"]
                for k, stamp in enumerate(stamps):
                    header = {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9},
                              "frame_id": "cubli_housing"}
                    msgs = (
                        {"header": header, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0,
                                                           "w": 1.0},
                         "orientation_covariance": _NO_ESTIMATE,
                         "angular_velocity": {"x": wh[k], "y": 0.0, "z": 0.0},
                         "angular_velocity_covariance": gyro_cov,
                         "linear_acceleration": {"x": 0.0, "y": 0.0, "z": 0.0},
                         "linear_acceleration_covariance": _NO_ESTIMATE},
                        {"header": header, "name": ["wheel"], "position": [],
                         "velocity": [ww[k]], "effort": [u[k]]},
                        {"header": header, "vector": {"x": th[k], "y": 0.0, "z": 0.0}},
                        {"header": header, "name": ["excitation"], "position": [],
                         "velocity": [], "effort": [r[k]]},
                    )
                    lt = log_times[k]
                    for j in order[k]:
                        topic = TOPICS[j]
                        writer.write_message(topic, schemas[TOPIC_TYPES[topic][0]], msgs[j],
                                             log_time=lt[j], publish_time=lt[j],
                                             sequence=seq[topic])
                        seq[topic] += 1
            writer.add_metadata("cubli-sysid", _log_metadata(res))
            writer.finish()
    return Path(path)


def _log_metadata(res: SimResult) -> dict[str, str]:
    """The ``cubli-sysid`` MCAP metadata record of a simulated log (strings, JSON inside)."""
    from cubli_sysid import __version__

    meta = res.experiment.metadata
    return {
        "schema": "cubli-sysid/simulated-log",
        "tool_version": __version__,
        "fs": repr(float(res.fs)),
        "seed": str(res.seed),
        "realizations": str(len(res.blocks)),
        "samples_per_realization": str(res.experiment.design.samples_per_realization),
        "idle_before_samples": str(res.lead),
        "idle_after_samples": str(res.tail),
        "realization_start_ns": json.dumps(res.realization_start_ns.tolist()),
        "settings": json.dumps(meta.get("settings", {}), sort_keys=True),
        "true_params": json.dumps(meta.get("true_params", {}), sort_keys=True),
        "controller_params": json.dumps(meta.get("controller_params", {}), sort_keys=True),
        "units": json.dumps({"r": "A", "u": "A", "theta_h": "rad",
                             "omega_h": "rad/s", "omega_w": "rad/s"}),
    }
