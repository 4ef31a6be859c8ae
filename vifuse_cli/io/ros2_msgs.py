"""ROS 2 message definitions (``ros2msg`` text, as rosbag2 stores them) for the types vifuse reads.

Writers of test fixtures and the simulator register these with ``mcap_ros2.writer.Writer``
(``register_msgdef(name, MSGDEFS[name])``) so that the files look like real ``ros2 bag record`` output.
:func:`stamp` and :func:`header` build the message dictionaries the writer encodes.
"""

from __future__ import annotations

from typing import Any

_SEP = "=" * 80

_DEPS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "geometry_msgs/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    "sensor_msgs/RegionOfInterest": "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\n"
    "bool do_rectify\n",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\n"
    "geometry_msgs/Transform transform\n",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
}

_TOP = {
    "sensor_msgs/msg/Imu": (
        "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n",
        ["std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Quaternion", "geometry_msgs/Vector3"],
    ),
    "geometry_msgs/msg/PoseStamped": (
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
        [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Pose",
            "geometry_msgs/Point",
            "geometry_msgs/Quaternion",
        ],
    ),
    "geometry_msgs/msg/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
        [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Transform",
            "geometry_msgs/Vector3",
            "geometry_msgs/Quaternion",
        ],
    ),
    "tf2_msgs/msg/TFMessage": (
        "geometry_msgs/TransformStamped[] transforms\n",
        [
            "geometry_msgs/TransformStamped",
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Transform",
            "geometry_msgs/Vector3",
            "geometry_msgs/Quaternion",
        ],
    ),
    "nav_msgs/msg/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist\n",
        [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/PoseWithCovariance",
            "geometry_msgs/Pose",
            "geometry_msgs/Point",
            "geometry_msgs/Quaternion",
            "geometry_msgs/TwistWithCovariance",
            "geometry_msgs/Twist",
            "geometry_msgs/Vector3",
        ],
    ),
    "geometry_msgs/msg/PoseWithCovarianceStamped": (
        "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose\n",
        [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/PoseWithCovariance",
            "geometry_msgs/Pose",
            "geometry_msgs/Point",
            "geometry_msgs/Quaternion",
        ],
    ),
    "sensor_msgs/msg/CompressedImage": (
        "std_msgs/Header header\nstring format\nuint8[] data\n",
        ["std_msgs/Header", "builtin_interfaces/Time"],
    ),
    "sensor_msgs/msg/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data\n",
        ["std_msgs/Header", "builtin_interfaces/Time"],
    ),
    "sensor_msgs/msg/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi\n",
        ["std_msgs/Header", "builtin_interfaces/Time", "sensor_msgs/RegionOfInterest"],
    ),
}


def _msgdef(name: str) -> str:
    text, deps = _TOP[name]
    parts = [text]
    for d in deps:
        parts.append(f"{_SEP}\nMSG: {d}\n{_DEPS[d]}")
    return "".join(parts)


MSGDEFS: dict[str, str] = {name: _msgdef(name) for name in _TOP}

IMU = "sensor_msgs/msg/Imu"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"


def stamp(t_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time`` for an integer nanosecond time (floor division, nanosec in [0, 1e9))."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header(t_ns: int, frame_id: str = "") -> dict[str, Any]:
    return {"stamp": stamp(t_ns), "frame_id": frame_id}


def imu_message(t_ns: int, gyro: Any, accel: Any, frame_id: str = "imu") -> dict[str, Any]:
    """A ``sensor_msgs/msg/Imu`` dictionary (orientation unknown: covariance[0] = -1, as REP 145 says)."""
    return {
        "header": header(t_ns, frame_id),
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        "orientation_covariance": [-1.0] + [0.0] * 8,
        "angular_velocity": {"x": float(gyro[0]), "y": float(gyro[1]), "z": float(gyro[2])},
        "angular_velocity_covariance": [0.0] * 9,
        "linear_acceleration": {"x": float(accel[0]), "y": float(accel[1]), "z": float(accel[2])},
        "linear_acceleration_covariance": [0.0] * 9,
    }


def pose_stamped_message(t_ns: int, position: Any, quat_xyzw: Any, frame_id: str = "world") -> dict[str, Any]:
    return {
        "header": header(t_ns, frame_id),
        "pose": {
            "position": {"x": float(position[0]), "y": float(position[1]), "z": float(position[2])},
            "orientation": {
                "x": float(quat_xyzw[0]),
                "y": float(quat_xyzw[1]),
                "z": float(quat_xyzw[2]),
                "w": float(quat_xyzw[3]),
            },
        },
    }


def transform_stamped_message(
    t_ns: int, translation: Any, quat_xyzw: Any, child_frame_id: str, frame_id: str = "world"
) -> dict[str, Any]:
    return {
        "header": header(t_ns, frame_id),
        "child_frame_id": child_frame_id,
        "transform": {
            "translation": {
                "x": float(translation[0]),
                "y": float(translation[1]),
                "z": float(translation[2]),
            },
            "rotation": {
                "x": float(quat_xyzw[0]),
                "y": float(quat_xyzw[1]),
                "z": float(quat_xyzw[2]),
                "w": float(quat_xyzw[3]),
            },
        },
    }


def tf_message(transforms: list[dict[str, Any]]) -> dict[str, Any]:
    """A ``tf2_msgs/msg/TFMessage`` from :func:`transform_stamped_message` dictionaries."""
    return {"transforms": list(transforms)}


def _pose(position: Any, quat_xyzw: Any) -> dict[str, Any]:
    return {
        "position": {"x": float(position[0]), "y": float(position[1]), "z": float(position[2])},
        "orientation": {
            "x": float(quat_xyzw[0]),
            "y": float(quat_xyzw[1]),
            "z": float(quat_xyzw[2]),
            "w": float(quat_xyzw[3]),
        },
    }


def _covariance(n: int = 36) -> list[float]:
    return [float(i % 7) * 1e-4 for i in range(n)]


def pose_with_covariance_stamped_message(
    t_ns: int, position: Any, quat_xyzw: Any, frame_id: str = "world"
) -> dict[str, Any]:
    return {"header": header(t_ns, frame_id), "pose": {"pose": _pose(position, quat_xyzw), "covariance": _covariance()}}


def odometry_message(
    t_ns: int, position: Any, quat_xyzw: Any, child_frame_id: str = "base_link", frame_id: str = "world",
    linear: Any = (0.0, 0.0, 0.0), angular: Any = (0.0, 0.0, 0.0),
) -> dict[str, Any]:
    def vec(v: Any) -> dict[str, float]:
        return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}

    return {
        "header": header(t_ns, frame_id),
        "child_frame_id": child_frame_id,
        "pose": {"pose": _pose(position, quat_xyzw), "covariance": _covariance()},
        "twist": {"twist": {"linear": vec(linear), "angular": vec(angular)}, "covariance": _covariance()},
    }


def compressed_image_message(
    t_ns: int, data: bytes, fmt: str = "jpeg", frame_id: str = "camera"
) -> dict[str, Any]:
    return {"header": header(t_ns, frame_id), "format": fmt, "data": bytes(data)}


def image_message(t_ns: int, pixels: Any, encoding: str, frame_id: str = "camera") -> dict[str, Any]:
    """A ``sensor_msgs/msg/Image`` from a (H, W) or (H, W, C) uint8 array."""
    import numpy as np

    arr = np.ascontiguousarray(pixels, dtype=np.uint8)
    h, w = arr.shape[:2]
    return {
        "header": header(t_ns, frame_id),
        "height": h,
        "width": w,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": int(arr.strides[0]),
        "data": arr.tobytes(),
    }


def camera_info_message(
    t_ns: int, width: int, height: int, K: Any, distortion_model: str, d: Any, frame_id: str = "camera"
) -> dict[str, Any]:
    import numpy as np

    k = np.asarray(K, dtype=float).reshape(3, 3)
    p = np.zeros((3, 4))
    p[:, :3] = k
    return {
        "header": header(t_ns, frame_id),
        "height": int(height),
        "width": int(width),
        "distortion_model": distortion_model,
        "d": [float(x) for x in d],
        "k": k.ravel().tolist(),
        "r": np.eye(3).ravel().tolist(),
        "p": p.ravel().tolist(),
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


class McapRecorder:
    """Write a ROS 2 MCAP the way ``ros2 bag record`` does (``ros2msg`` schemas, CDR, zstd chunks).

    >>> with McapRecorder(path) as rec:
    ...     rec.write("/alpha/imu/data", IMU, imu_message(t, gyro, accel), log_time_ns=t)
    """

    def __init__(self, path: Any, chunk_size: int = 1024 * 1024, compression: str = "zstd"):
        from mcap.writer import CompressionType
        from mcap_ros2.writer import Writer

        self._fh = open(path, "wb")  # noqa: SIM115 - closed in close()
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
            compression
        ]
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=comp)
        self._schemas: dict[str, Any] = {}

    def write(
        self,
        topic: str,
        msg_type: str,
        message: dict[str, Any],
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        schema = self._schemas.get(msg_type)
        if schema is None:
            schema = self._schemas[msg_type] = self._writer.register_msgdef(msg_type, MSGDEFS[msg_type])
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        self._writer.write_message(
            topic, schema, message, log_time=int(log_time_ns), publish_time=int(publish)
        )

    def close(self) -> None:
        self._writer.finish()
        self._fh.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
