"""Full ROS 2 message definitions (``ros2msg`` schema encoding) of the messages the recorder writes.

Each text is the top-level definition followed by every nested type, separated the way
``ros2 bag record`` does (a line of 80 ``=`` and ``MSG: pkg/msg/Type``), so any ROS 2 MCAP
reader can decode the file without ROS installed. Comments are omitted; fields, types, order and
constants are those of ROS 2 Humble's ``sensor_msgs``, ``geometry_msgs`` and ``std_msgs``.
"""

from __future__ import annotations

_SEP = "=" * 80

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_POSE = "Point position\nQuaternion orientation\n"
_ROI = "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"


def _with_deps(main: str, deps: list[tuple[str, str]]) -> str:
    parts = [main]
    for name, text in deps:
        parts.append(f"{_SEP}\nMSG: {name}\n{text}")
    return "\n".join(parts)


_HEADER_DEPS = [("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME)]

IMU = "sensor_msgs/msg/Imu"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"

DEFINITIONS: dict[str, str] = {
    IMU: _with_deps(
        "std_msgs/Header header\n"
        "geometry_msgs/Quaternion orientation\n"
        "float64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\n"
        "float64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\n"
        "float64[9] linear_acceleration_covariance\n",
        _HEADER_DEPS + [("geometry_msgs/Quaternion", _QUATERNION), ("geometry_msgs/Vector3", _VECTOR3)],
    ),
    COMPRESSED_IMAGE: _with_deps(
        "std_msgs/Header header\nstring format\nuint8[] data\n", _HEADER_DEPS),
    CAMERA_INFO: _with_deps(
        "std_msgs/Header header\n"
        "uint32 height\nuint32 width\n"
        "string distortion_model\n"
        "float64[] d\n"
        "float64[9] k\n"
        "float64[9] r\n"
        "float64[12] p\n"
        "uint32 binning_x\nuint32 binning_y\n"
        "RegionOfInterest roi\n",
        _HEADER_DEPS + [("sensor_msgs/RegionOfInterest", _ROI)],
    ),
    POSE_STAMPED: _with_deps(
        "std_msgs/Header header\nPose pose\n",
        _HEADER_DEPS + [("geometry_msgs/Pose", _POSE), ("geometry_msgs/Point", _POINT),
                        ("geometry_msgs/Quaternion", _QUATERNION)],
    ),
}


def stamp(t_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time`` of a nanosecond time (floor division, nanosec in [0, 1e9))."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}
