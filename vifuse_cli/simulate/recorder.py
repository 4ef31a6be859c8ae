"""Recorders: what a lab's logging computer writes, as a ROS 2 MCAP or EuRoC/ASL folders.

Both take the same calls (``imu``, ``image``, ``camera_info``, ``pose``) with two times each:
``stamp_ns`` (``header.stamp``, the measurement time on the sensor's clock) and ``log_ns`` (when
the recorder received the message, on its own clock). Messages must be given in ``log_ns`` order.

* :class:`McapRecorder`: one ROS 2 MCAP, zstd-compressed chunks of 1 MiB, CRCs on, topics
  ``/<agent>/imu/data`` (sensor_msgs/msg/Imu), ``/<agent>/camera/image_raw/compressed``
  (sensor_msgs/msg/CompressedImage, JPEG), ``/<agent>/camera/camera_info``
  (sensor_msgs/msg/CameraInfo) and ``/mocap/<agent>/pose`` (geometry_msgs/msg/PoseStamped,
  pose of the rigid body M in W).
* :class:`AslRecorder`: one EuRoC ``mav0`` folder per agent (``imu0/``, ``cam0/`` with PNG frames
  named by their stamp, ``vicon0/`` = mocap of M with ``sensor.yaml`` T_BS = T_B_M, each with
  ``data.csv`` and ``sensor.yaml``), with the exact header lines EuRoC uses. No
  ``state_groundtruth_estimate0``: the exact truth is in ``truth.parquet``, and a perfect
  "mocap" next to the noisy one would be ambiguous.

Nothing depends on the wall clock; the bytes are a function of the calls.
"""

from __future__ import annotations

from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.writer import CompressionType

from vifuse_cli.io import ros2_msgs as msgs
from vifuse_cli.io.rig import CameraCalibration, ImuNoise

CHUNK_SIZE = 1024 * 1024
JPEG_FORMAT = "bgr8; jpeg compressed bgr8"


# Topic names per style: ``vifuse`` (the default, above) or ``mavros`` (a PX4 / RealSense / VRPN lab:
# ``/<agent>/mavros/imu/data_raw``, ``/<agent>/camera/color/image_raw/compressed``,
# ``/<agent>/camera/color/camera_info``, ``/vrpn_client_node/<agent>/pose``).
_TOPICS = {
    "vifuse": ("/{a}/imu/data", "/{a}/camera/image_raw/compressed", "/{a}/camera/camera_info", "/mocap/{a}/pose"),
    "mavros": ("/{a}/mavros/imu/data_raw", "/{a}/camera/color/image_raw/compressed", "/{a}/camera/color/camera_info",
               "/vrpn_client_node/{a}/pose"),
}


def imu_topic(agent: str, style: str = "vifuse") -> str:
    return _TOPICS[style][0].format(a=agent)


def image_topic(agent: str, style: str = "vifuse") -> str:
    return _TOPICS[style][1].format(a=agent)


def camera_info_topic(agent: str, style: str = "vifuse") -> str:
    return _TOPICS[style][2].format(a=agent)


def mocap_topic(agent: str, style: str = "vifuse") -> str:
    return _TOPICS[style][3].format(a=agent)


def camera_info_fields(calib: CameraCalibration) -> dict[str, Any]:
    """CameraInfo body for a Kalibr calibration (radtan -> plumb_bob with k3 = 0)."""
    fu, fv, pu, pv = calib.intrinsics
    if calib.distortion_model == "radtan":
        model, d = "plumb_bob", list(calib.distortion) + [0.0] * (5 - len(calib.distortion))
    elif calib.distortion_model == "equidistant":
        model, d = "equidistant", list(calib.distortion)
    else:
        model, d = "plumb_bob", [0.0] * 5
    return {
        "height": int(calib.resolution[1]), "width": int(calib.resolution[0]),
        "distortion_model": model, "d": [float(x) for x in d],
        "k": [fu, 0.0, pu, 0.0, fv, pv, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [fu, 0.0, pu, 0.0, 0.0, fv, pv, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0, "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


class McapRecorder:
    """Write one ROS 2 MCAP (see module docstring)."""

    def __init__(self, stream: IO[bytes], noise: dict[str, ImuNoise], topic_style: str = "vifuse"):
        from mcap_ros2.writer import Writer

        self.style = topic_style
        self._writer = Writer(stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD,
                              enable_crcs=True)
        recorded = (msgs.IMU, msgs.COMPRESSED_IMAGE, msgs.CAMERA_INFO, msgs.POSE_STAMPED)
        self._schemas = {name: self._writer.register_msgdef(name, msgs.MSGDEFS[name]) for name in recorded}
        self._imu_cov: dict[str, tuple[list[float], list[float]]] = {}
        for agent, n in noise.items():
            g = (n.gyroscope_noise_density ** 2) * n.update_rate
            a = (n.accelerometer_noise_density ** 2) * n.update_rate
            self._imu_cov[agent] = ([g, 0, 0, 0, g, 0, 0, 0, g], [a, 0, 0, 0, a, 0, 0, 0, a])
        self._seq: dict[str, int] = {}

    def _write(self, topic: str, schema: str, message: dict[str, Any], log_ns: int) -> None:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._writer.write_message(topic, self._schemas[schema], message, log_time=int(log_ns),
                                   publish_time=int(log_ns), sequence=seq)

    def imu(self, agent: str, stamp_ns: int, log_ns: int, gyro: np.ndarray, accel: np.ndarray) -> None:
        cov_g, cov_a = self._imu_cov.get(agent, ([0.0] * 9, [0.0] * 9))
        message = {
            "header": {"stamp": msgs.stamp(stamp_ns), "frame_id": f"{agent}/imu"},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "orientation_covariance": [-1.0] + [0.0] * 8,  # REP 145: no orientation estimate
            "angular_velocity": {"x": float(gyro[0]), "y": float(gyro[1]), "z": float(gyro[2])},
            "angular_velocity_covariance": cov_g,
            "linear_acceleration": {"x": float(accel[0]), "y": float(accel[1]), "z": float(accel[2])},
            "linear_acceleration_covariance": cov_a,
        }
        self._write(imu_topic(agent, self.style), msgs.IMU, message, log_ns)

    def image(self, agent: str, stamp_ns: int, log_ns: int, jpeg: bytes) -> None:
        message = {"header": {"stamp": msgs.stamp(stamp_ns), "frame_id": f"{agent}/camera"},
                   "format": JPEG_FORMAT, "data": jpeg}
        self._write(image_topic(agent, self.style), msgs.COMPRESSED_IMAGE, message, log_ns)

    def camera_info(self, agent: str, stamp_ns: int, log_ns: int, calib: CameraCalibration) -> None:
        message = {"header": {"stamp": msgs.stamp(stamp_ns), "frame_id": f"{agent}/camera"},
                   **camera_info_fields(calib)}
        self._write(camera_info_topic(agent, self.style), msgs.CAMERA_INFO, message, log_ns)

    def pose(self, agent: str, stamp_ns: int, log_ns: int, position: np.ndarray,
             quaternion_xyzw: np.ndarray) -> None:
        x, y, z, w = (float(c) for c in quaternion_xyzw)
        message = {
            "header": {"stamp": msgs.stamp(stamp_ns), "frame_id": "world"},
            "pose": {"position": {"x": float(position[0]), "y": float(position[1]), "z": float(position[2])},
                     "orientation": {"x": x, "y": y, "z": z, "w": w}},
        }
        self._write(mocap_topic(agent, self.style), msgs.POSE_STAMPED, message, log_ns)

    def close(self) -> None:
        self._writer.finish()


# EuRoC header lines, exactly as the dataset writes them
EUROC_IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
EUROC_CAM_HEADER = "#timestamp [ns],filename"
EUROC_VICON_HEADER = ("#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], "
                      "q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []")

def _row(t_ns: int, values: Any) -> str:
    return str(int(t_ns)) + "," + ",".join(repr(float(v)) for v in values) + "\n"


class AslRecorder:
    """EuRoC/ASL folders ``<root>/<agent>/mav0/`` (see module docstring)."""

    def __init__(self, root: Path, agents: list[str]):
        self.root = root
        self._files: dict[tuple[str, str], IO[str]] = {}
        for agent in agents:
            mav = self.mav0(agent)
            for sensor, header in (("imu0", EUROC_IMU_HEADER), ("cam0", EUROC_CAM_HEADER),
                                   ("vicon0", EUROC_VICON_HEADER)):
                (mav / sensor).mkdir(parents=True, exist_ok=True)
                fh = (mav / sensor / "data.csv").open("w", encoding="ascii", newline="\n")
                fh.write(header + "\n")
                self._files[(agent, sensor)] = fh
            (mav / "cam0" / "data").mkdir(exist_ok=True)

    def mav0(self, agent: str) -> Path:
        return self.root / agent / "mav0"

    def imu(self, agent: str, stamp_ns: int, log_ns: int, gyro: np.ndarray, accel: np.ndarray) -> None:
        self._files[(agent, "imu0")].write(_row(stamp_ns, [*gyro, *accel]))

    def image(self, agent: str, stamp_ns: int, log_ns: int, png: bytes) -> None:
        name = f"{int(stamp_ns)}.png"
        (self.mav0(agent) / "cam0" / "data" / name).write_bytes(png)
        self._files[(agent, "cam0")].write(f"{int(stamp_ns)},{name}\n")

    def camera_info(self, agent: str, stamp_ns: int, log_ns: int, calib: CameraCalibration) -> None:
        """The calibration goes to ``cam0/sensor.yaml`` once (written by the caller)."""

    def pose(self, agent: str, stamp_ns: int, log_ns: int, position: np.ndarray,
             quaternion_xyzw: np.ndarray) -> None:
        x, y, z, w = quaternion_xyzw
        self._files[(agent, "vicon0")].write(_row(stamp_ns, [*position, w, x, y, z]))

    def close(self) -> None:
        for fh in self._files.values():
            fh.close()
        self._files = {}
