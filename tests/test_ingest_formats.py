"""Recordings written the way other tools write them, not the way our simulator does: rosbag2's MCAP
conventions (``.msg`` texts with comments and package-relative type names, ``MSG: pkg/msg/Name``
dependency headers, QoS channel metadata, lz4 / zstd / uncompressed chunks, no summary, split files),
motion capture on ``/tf`` and as Odometry / PoseWithCovarianceStamped, image_transport's CompressedImage
``format`` strings, Imu without orientation, big-endian CDR, and EuRoC CSVs with CRLF line ends."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).parent))
from conftest import assert_user_error, run_cli  # noqa: E402
from test_ingest_fixtures import (  # noqa: E402
    T0,
    assert_intact,
    camchain_doc,
    jpeg,
    png,
    previous_dataset,
    random_quats,
    write_yaml,
)

from vifuse_cli.io import ros2_msgs as R  # noqa: E402
from vifuse_cli.io.cdr import MessageDecoder  # noqa: E402
from vifuse_cli.io.ingest import ingest  # noqa: E402
from vifuse_cli.io.mcap_reader import McapFile  # noqa: E402


def bits(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


# ------------------------------------------------------------------------------ rosbag2-style schemas

# .msg files as ROS 2 (Humble) installs them: comments, blank lines, default values, and types of the
# same package without their package name
MSG_FILES = {
    "builtin_interfaces/msg/Time": "# This message communicates ROS Time defined here:\n"
    "# https://design.ros2.org/articles/clock_and_time.html\n\n"
    "# The seconds component, valid over all int32 values.\nint32 sec\n\n"
    "# The nanoseconds component, valid in the range [0, 10e9).\nuint32 nanosec\n",
    "std_msgs/msg/Header": "# Standard metadata for higher-level stamped data types.\n\n"
    "# Two-integer timestamp that is expressed as seconds and nanoseconds.\nbuiltin_interfaces/Time stamp\n\n"
    "# Transform frame with which this data is associated.\nstring frame_id\n",
    "geometry_msgs/msg/Quaternion": "# This represents an orientation in free space in quaternion form.\n\n"
    "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/msg/Vector3": "# This represents a vector in free space.\n\nfloat64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Point": "# This contains the position of a point in free space\nfloat64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Pose": "# A representation of pose in free space, composed of position and orientation.\n\n"
    "Point position\nQuaternion orientation\n",
    "geometry_msgs/msg/PoseStamped": "# A Pose with reference coordinate frame and timestamp\n\n"
    "std_msgs/Header header\nPose pose\n",
    "geometry_msgs/msg/Transform": "# This represents the transform between two coordinate frames in free space.\n\n"
    "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/msg/TransformStamped": "# This expresses a transform from coordinate frame header.frame_id\n"
    "# to the coordinate frame child_frame_id at the time of header.stamp\n\n"
    "std_msgs/Header header\n\n# The frame id of the child frame to which this transform points.\n"
    "string child_frame_id\n\n# Translation and rotation in 3-dimensions of child_frame_id from header.frame_id.\n"
    "Transform transform\n",
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "geometry_msgs/msg/PoseWithCovariance": "# This represents a pose in free space with uncertainty.\n\nPose pose\n\n"
    "# Row-major representation of the 6x6 covariance matrix\nfloat64[36] covariance\n",
    "geometry_msgs/msg/PoseWithCovarianceStamped": "# This expresses an estimated pose with a reference "
    "coordinate frame and timestamp\n\nstd_msgs/Header header\nPoseWithCovariance pose\n",
    "geometry_msgs/msg/Twist": "# This expresses velocity in free space broken into its linear and angular parts.\n\n"
    "Vector3  linear\nVector3  angular\n",
    "geometry_msgs/msg/TwistWithCovariance": "# This expresses velocity in free space with uncertainty.\n\n"
    "Twist twist\n\n# Row-major representation of the 6x6 covariance matrix\nfloat64[36] covariance\n",
    "nav_msgs/msg/Odometry": "# This represents an estimate of a position and velocity in free space.\n\n"
    "# Includes the frame id of the pose parent.\nstd_msgs/Header header\n\n"
    "# Frame id the pose points to. The twist is in this coordinate frame.\nstring child_frame_id\n\n"
    "# Estimated pose that is typically relative to a fixed world frame.\ngeometry_msgs/PoseWithCovariance pose\n\n"
    "# Estimated linear and angular velocity relative to child_frame_id.\ngeometry_msgs/TwistWithCovariance twist\n",
    "sensor_msgs/msg/Imu": "# This is a message to hold data from an IMU (Inertial Measurement Unit)\n#\n"
    "# If you have no estimate for one of the data elements (e.g. your IMU doesn't produce an\n"
    "# orientation estimate), please set element 0 of the associated covariance matrix to -1\n\n"
    "std_msgs/Header header\n\ngeometry_msgs/Quaternion orientation\n"
    "float64[9] orientation_covariance # Row major about x, y, z axes\n\n"
    "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance # Row major about x, y, z axes\n\n"
    "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance # Row major x, y z\n",
    "sensor_msgs/msg/CompressedImage": "# This message contains a compressed image.\n\n"
    "std_msgs/Header header # Header timestamp should be acquisition time of image\n"
    "                             # Header frame_id should be optical frame of camera\n\n"
    "string format                # Specifies the format of the data\n"
    "                             #   - compressed_image_transport:\n"
    "                             #       ORIG_PIXFMT; CODEC compressed [COMPRESSED_PIXFMT]\n\n"
    "uint8[] data                 # Compressed image buffer\n",
}
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
               "uint32", "int64", "uint64", "string", "wstring"}


def rosbag2_definition(name: str) -> str:
    """The complete ``ros2msg`` definition rosbag2 stores: the type's .msg text, then every dependency
    (depth first, once) after 80 '=' and ``MSG: pkg/msg/Name``."""
    out, done = [MSG_FILES[name]], {name}

    def deps(full: str) -> list[str]:
        pkg = full.split("/")[0]
        found = []
        for line in MSG_FILES[full].splitlines():
            line = line.split("#")[0].strip()
            if not line:
                continue
            ty = re.sub(r"\[.*\]$", "", line.split()[0])
            if ty in _PRIMITIVES:
                continue
            p, n = ty.split("/") if "/" in ty else (pkg, ty)
            found.append(f"{p}/msg/{n}")
        return found

    stack = list(reversed(deps(name)))
    while stack:
        d = stack.pop()
        if d in done:
            continue
        done.add(d)
        out.append("=" * 80 + f"\nMSG: {d}\n" + MSG_FILES[d])
        stack.extend(reversed(deps(d)))
    return "\n".join(out)


QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 2147483647\n"
    "    nsec: 4294967295\n  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n  liveliness: 1\n"
    "  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n  avoid_ros_namespace_conventions: false\n"
)


def cdr(msg_type: str, message: dict[str, Any], big_endian: bool = False) -> bytes:
    """CDR bytes of a message (mcap_ros2's encoder), in either byte order."""
    from mcap_ros2 import _dynamic
    from mcap_ros2._cdr import CdrWriter, EncapsulationKind

    enc = _dynamic.serialize_dynamic(msg_type, R.MSGDEFS[msg_type])[msg_type]
    if not big_endian:
        return bytes(enc(message))
    orig = _dynamic.CdrWriter
    _dynamic.CdrWriter = lambda out: CdrWriter(out, kind=EncapsulationKind.CDR_BE)  # type: ignore[assignment]
    try:
        return bytes(enc(message))
    finally:
        _dynamic.CdrWriter = orig


def write_rosbag2_mcap(
    path: Path,
    messages: list[tuple[str, str, dict[str, Any], int]],
    compression: str = "zstd",
    summary: bool = True,
    chunked: bool = True,
    big_endian: bool = False,
    chunk_size: int = 16 * 1024,
) -> None:
    """(topic, type, message dict, log time) in log-time order, as ``ros2 bag record -s mcap`` writes them."""
    from mcap.writer import CompressionType, IndexType, Writer

    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    opts: dict[str, Any] = {"chunk_size": chunk_size, "compression": comp, "use_chunking": chunked}
    if not summary:
        opts.update(index_types=IndexType.NONE, repeat_channels=False, repeat_schemas=False,
                    use_statistics=False, use_summary_offsets=False)
    with path.open("wb") as fh:
        w = Writer(fh, **opts)
        w.start(profile="ros2", library="libmcap rosbag2 humble")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for topic, ty, _, _ in messages:
            if ty not in schemas:
                schemas[ty] = w.register_schema(ty, "ros2msg", rosbag2_definition(ty).encode())
            if topic not in channels:
                channels[topic] = w.register_channel(topic, "cdr", schemas[ty], {"offered_qos_profiles": QOS})
        w.add_metadata("rosbag2", {"serialized_metadata": "rosbag2_bagfile_information: {version: 8}"})
        for seq, (topic, ty, msg, log_t) in enumerate(messages):
            w.add_message(channels[topic], log_time=log_t, data=cdr(ty, msg, big_endian), publish_time=log_t,
                          sequence=seq)
        w.finish()


def test_rosbag2_definitions_decode_like_ours():
    """The generic decoder reads rosbag2's definition texts (comments, defaults, relative names, MSG:
    pkg/msg/Name) to the same values as the fast decoders."""
    rng = np.random.default_rng(0)
    q = random_quats(rng, 1)[0]
    cases = {
        R.IMU: R.imu_message(T0, [0.1, 0.2, 0.3], [0, 0, 9.8], "imu"),
        R.POSE_STAMPED: R.pose_stamped_message(T0, [1, 2, 3], q),
        R.TF_MESSAGE: R.tf_message([R.transform_stamped_message(T0, [1, 2, 3], q, "cf1"),
                                    R.transform_stamped_message(T0 + 1, [4, 5, 6], q, "base_link", "odom")]),
        R.ODOMETRY: R.odometry_message(T0, [1, 2, 3], q, "cf1", linear=[7, 8, 9]),
        R.POSE_WITH_COVARIANCE_STAMPED: R.pose_with_covariance_stamped_message(T0, [1, 2, 3], q),
    }
    for ty, msg in cases.items():
        text = rosbag2_definition(ty)
        assert "MSG: std_msgs/msg/Header" in text
        payload = cdr(ty, msg)
        fast, slow = MessageDecoder(ty, text), MessageDecoder(ty, text, use_fast=False)
        if ty == R.IMU:
            a, b = fast.imu([payload]), slow.imu([payload])
            assert np.array_equal(bits(a.gyro), bits(b.gyro)) and a.t_ns.tolist() == b.t_ns.tolist()
        else:
            a, b = fast.pose([payload]), slow.pose([payload])
            assert np.array_equal(bits(a.position), bits(b.position))
            assert np.array_equal(bits(a.quat_xyzw), bits(b.quat_xyzw))
            assert a.t_ns.tolist() == b.t_ns.tolist()
            assert a.child_frame_id == b.child_frame_id and a.frame_id == b.frame_id
        assert fast.fallbacks == 0 and slow.fallbacks == 1


# ------------------------------------------------------------------------------ a two-drone rosbag2 file


def rosbag2_recording(seed: int = 0, n_imu: int = 120) -> tuple[list, dict]:
    """Two drones: IMU (orientation unknown), CompressedImage with image_transport format strings, and
    motion capture as TFMessage on /tf shared with other frames of the TF tree."""
    rng = np.random.default_rng(seed)
    msgs: list[tuple[str, str, dict[str, Any], int]] = []
    truth: dict[str, Any] = {}
    formats = ["bgr8; jpeg compressed bgr8", "rgb8; jpeg compressed bgr8", "JPEG", "jpeg", ""]
    for k, a in enumerate(("cf1", "cf2")):
        t = T0 + np.arange(n_imu, dtype=np.int64) * 5_000_000 + k * 333
        g, acc = rng.normal(size=(n_imu, 3)), rng.normal(size=(n_imu, 3)) + [0, 0, 9.81]
        for i in range(n_imu):
            m = R.imu_message(int(t[i]), g[i], acc[i], f"{a}/imu")
            m["orientation"] = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0}  # REP 145: no orientation, cov[0] = -1
            msgs.append((f"/{a}/imu", R.IMU, m, int(t[i]) + 100_000))
        tf_t = T0 + np.arange(n_imu // 2, dtype=np.int64) * 10_000_000 + 7
        p, q = rng.normal(size=(len(tf_t), 3)), random_quats(rng, len(tf_t))
        truth[a] = {"imu": (t, g, acc), "mocap": (tf_t, p, q), "frames": []}
        for i in range(len(tf_t)):
            mine = R.transform_stamped_message(int(tf_t[i]), p[i], q[i], a, "world")
            other = R.transform_stamped_message(int(tf_t[i]), [0, 0, 0], [0, 0, 0, 1], f"{a}/base_link", "odom")
            msgs.append(("/tf", R.TF_MESSAGE, R.tf_message([other, mine]), int(tf_t[i]) + 200_000))
        for i in range(6):
            ti = int(T0 + i * 33_000_000 + k)
            data = jpeg(i + 10 * k)
            truth[a]["frames"].append((ti, data))
            msg = R.compressed_image_message(ti, data, formats[(i + k) % len(formats)])
            msgs.append((f"/{a}/camera/image_raw/compressed", R.COMPRESSED_IMAGE, msg, ti + 3_000_000))
    msgs.sort(key=lambda m: m[3])
    return msgs, truth


def rosbag2_rig(folder: Path, source: str, **mocap: Any) -> Path:
    write_yaml(folder / "cam.yaml", camchain_doc())
    agents = {}
    for a in ("cf1", "cf2"):
        agents[a] = {
            "source": source,
            "imu": {"topic": f"/{a}/imu"},
            "camera": {"topic": f"/{a}/camera/image_raw/compressed", "camchain": "cam.yaml"},
            "mocap": {"topic": "/tf", **mocap.get(a, {})},
        }
    return write_yaml(folder / "rig.yaml", {"vifuse_rig": 1, "agents": agents})


def assert_matches_truth(out: Path, truth: dict) -> None:
    imu = pd.read_parquet(out / "imu.parquet")
    mocap = pd.read_parquet(out / "mocap.parquet")
    frames = pd.read_parquet(out / "frames.parquet")
    for a, tr in truth.items():
        t, g, acc = tr["imu"]
        gi = imu[imu.agent == a]
        assert gi.t_ns.tolist() == t.tolist()
        assert np.array_equal(bits(gi[["gx", "gy", "gz"]].to_numpy()), bits(g))
        assert np.array_equal(bits(gi[["ax", "ay", "az"]].to_numpy()), bits(acc))
        tm, p, q = tr["mocap"]
        gm = mocap[mocap.agent == a]
        assert gm.t_ns.tolist() == tm.tolist()
        assert gm.log_t_ns.tolist() == (tm + 200_000).tolist()
        assert np.array_equal(bits(gm[["px", "py", "pz"]].to_numpy()), bits(p))
        assert np.array_equal(bits(gm[["qx", "qy", "qz", "qw"]].to_numpy()), bits(q))
        gf = frames[frames.agent == a]
        assert gf.t_ns.tolist() == [x for x, _ in tr["frames"]]
        assert [bytes(b) for b in gf.data] == [d for _, d in tr["frames"]]
        assert set(gf.encoding) == {"jpeg"}


@pytest.mark.parametrize(
    "compression, summary, chunked",
    [("zstd", True, True), ("lz4", True, True), ("none", True, True), ("zstd", False, True), ("lz4", False, True),
     ("none", True, False), ("none", False, False)],
)
def test_rosbag2_mcap_round_trip(tmp_path, compression, summary, chunked):
    msgs, truth = rosbag2_recording()
    write_rosbag2_mcap(tmp_path / "bag_0.mcap", msgs, compression, summary, chunked)
    assert McapFile(tmp_path / "bag_0.mcap").report.has_summary == summary
    rig = rosbag2_rig(tmp_path, "bag_0.mcap")
    out = tmp_path / "out"
    ingest(rig, out)
    assert_matches_truth(out, truth)
    m = manifest(out)
    assert m["warnings"] == []  # a file without summary is complete (it has a footer): not "truncated"
    # the other frames of the TF tree are counted, not dropped silently
    assert m["unknown_topics"]["/tf child_frame_id=cf1/base_link"]["count"] == 60
    assert m["streams"]["cf1/mocap"]["rows"] == 60
    assert m["inputs"][0]["topics"]["/tf"]["messages"] == 120


def test_tf_child_frame_is_rigid_body_and_a_missing_one_lists_the_frames(tmp_path):
    msgs, truth = rosbag2_recording(n_imu=20)
    write_rosbag2_mcap(tmp_path / "bag.mcap", msgs)
    # rigid_body names the child frame: cf2's poses read as agent cf1's
    rig = rosbag2_rig(tmp_path, "bag.mcap", cf1={"rigid_body": "cf2"}, cf2={"rigid_body": "/cf1"})
    ingest(rig, tmp_path / "out")
    mocap = pd.read_parquet(tmp_path / "out" / "mocap.parquet")
    assert mocap[mocap.agent == "cf1"].t_ns.tolist() == truth["cf2"]["mocap"][0].tolist()
    rig = rosbag2_rig(tmp_path, "bag.mcap", cf2={"rigid_body": "drone2"})
    before = previous_dataset(tmp_path / "out")
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, "/tf", "agents.cf2.mocap.topic", "'drone2'", "cf1 (parent world)",
                      "cf2/base_link (parent odom)")
    assert_intact(tmp_path / "out", before)


def test_rosbag2_split_folder(tmp_path):
    """A folder as `ros2 bag record` leaves it: metadata.yaml + split files, read in split order."""
    msgs, truth = rosbag2_recording()
    bag = tmp_path / "flight"
    bag.mkdir()
    thirds = [msgs[: len(msgs) // 3], msgs[len(msgs) // 3 : 2 * len(msgs) // 3], msgs[2 * len(msgs) // 3 :]]
    names = ["flight_0.mcap", "flight_1.mcap", "flight_2.mcap"]
    for name, part in zip(names, thirds, strict=True):
        write_rosbag2_mcap(bag / name, part)
    meta = {"rosbag2_bagfile_information": {"version": 8, "storage_identifier": "mcap",
                                            "relative_file_paths": names, "compression_mode": ""}}
    write_yaml(bag / "metadata.yaml", meta)
    rig = rosbag2_rig(tmp_path, "flight")
    out = tmp_path / "out"
    ingest(rig, out)
    assert_matches_truth(out, truth)
    m = manifest(out)
    assert [Path(i["path"]).name for i in m["inputs"] if i["kind"] == "mcap"] == names
    # without metadata.yaml the split index orders the files (flight_10 after flight_9)
    (bag / "metadata.yaml").unlink()
    (bag / "flight_2.mcap").rename(bag / "flight_10.mcap")
    ingest(rig, tmp_path / "out2")
    assert_matches_truth(tmp_path / "out2", truth)
    # other storages are named
    write_yaml(bag / "metadata.yaml", {"rosbag2_bagfile_information": {"storage_identifier": "sqlite3"}})
    r = run_cli("ingest", rig, "--out", tmp_path / "out3")
    assert_user_error(r, 3, "metadata.yaml", "rosbag2 storage 'sqlite3' is not supported")
    write_yaml(bag / "metadata.yaml", {"rosbag2_bagfile_information": {
        "storage_identifier": "mcap", "compression_format": "zstd", "compression_mode": "FILE",
        "relative_file_paths": ["flight_0.mcap.zstd"]}})
    r = run_cli("ingest", rig, "--out", tmp_path / "out3")
    assert_user_error(r, 3, "file-compressed rosbag2 (zstd, compression_mode FILE) is not supported")


# ------------------------------------------------------------------------------ other mocap types


@pytest.mark.parametrize("msg_type", [R.ODOMETRY, R.POSE_WITH_COVARIANCE_STAMPED])
def test_odometry_and_pose_with_covariance_as_mocap(tmp_path, msg_type):
    rng = np.random.default_rng(4)
    n = 40
    t = T0 + np.arange(n, dtype=np.int64) * 10_000_000
    p, q = rng.normal(size=(n, 3)), random_quats(rng, n)
    msgs = [("/imu", R.IMU, R.imu_message(int(tt), [0, 0, 0], [0, 0, 9.81]), int(tt)) for tt in t]
    for i in range(n):
        frame = "w" * (i % 5 + 1)  # every alignment of the variable-length strings
        m = (R.odometry_message(int(t[i]), p[i], q[i], "base" * (i % 3 + 1), frame, linear=[1, 2, 3])
             if msg_type == R.ODOMETRY else R.pose_with_covariance_stamped_message(int(t[i]), p[i], q[i], frame))
        msgs.append(("/mocap/odom", msg_type, m, int(t[i]) + 1))
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": "/imu"}, "mocap": {"topic": "/mocap/odom"}}}})
    ingest(rig, tmp_path / "out")
    mocap = pd.read_parquet(tmp_path / "out" / "mocap.parquet")
    assert mocap.t_ns.tolist() == t.tolist()
    assert np.array_equal(bits(mocap[["px", "py", "pz"]].to_numpy()), bits(p))
    assert np.array_equal(bits(mocap[["qx", "qy", "qz", "qw"]].to_numpy()), bits(q))
    assert manifest(tmp_path / "out")["inputs"][0]["fallback_decoded"] == 0  # the fast decoder read them all


def test_imu_without_orientation_is_read_and_without_gyro_is_left_out(tmp_path):
    """REP 145: orientation_covariance[0] = -1 (no orientation: most IMUs) is read as usual; a sample whose
    angular_velocity or linear_acceleration covariance[0] is -1 has no such values and is counted."""
    msgs = []
    for i in range(30):
        m = R.imu_message(T0 + i * 1000, [i, 0, 0], [0, 0, 9.81])
        m["orientation"] = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0}
        if i % 10 == 3:
            m["angular_velocity_covariance"] = [-1.0] + [0.0] * 8
        if i % 10 == 7:
            m["linear_acceleration_covariance"] = [-1.0] + [0.0] * 8
        msgs.append(("/imu", R.IMU, m, T0 + i * 1000))
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": "/imu"}}}})
    ingest(rig, tmp_path / "out")
    imu = pd.read_parquet(tmp_path / "out" / "imu.parquet")
    assert imu.gx.tolist() == [float(i) for i in range(30) if i % 10 not in (3, 7)]
    m = manifest(tmp_path / "out")
    assert m["left_out"]["imu_field_unavailable"] == {"solo/imu": 6}
    assert m["streams"]["solo/imu"]["received"] == 30
    # the same through the generic decoder (big endian): same rows, same count
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs, big_endian=True)
    ingest(rig, tmp_path / "out")
    assert pd.read_parquet(tmp_path / "out" / "imu.parquet").gx.tolist() == imu.gx.tolist()
    assert manifest(tmp_path / "out")["left_out"]["imu_field_unavailable"] == {"solo/imu": 6}
    # an IMU with no gyro at all: an error saying so
    for _, _, msg, _ in msgs:
        msg["angular_velocity_covariance"] = [-1.0] + [0.0] * 8
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs)
    r = run_cli("ingest", rig, "--out", tmp_path / "out2")
    assert_user_error(r, 3, "agents.solo.imu: no IMU samples", "angular_velocity_covariance[0]")


# ------------------------------------------------------------------------------ CompressedImage formats


@pytest.mark.parametrize("chunked", [True, False])  # bulk (chunk) path and per-message path
def test_compressed_image_format_strings_and_magic_bytes(tmp_path, chunked):
    cases = [  # (format field as image_transport and others write it, data)
        ("bgr8; jpeg compressed bgr8", jpeg(1)), ("rgb8; jpeg compressed bgr8", jpeg(2)),
        ("mono8; jpeg compressed ", jpeg(3)), ("rgb8; png compressed", png(4)), ("bgr8; png compressed bgr8", png(5)),
        ("jpeg", jpeg(6)), ("png", png(7)), ("JPEG", jpeg(8)), ("PNG", png(9)), ("", jpeg(10)),
        ("jpeg", png(11)),  # an unhelpful label: the magic bytes decide
        ("unknown", png(12)), ("bgr8", jpeg(13)),
    ]
    msgs = [("/imu", R.IMU, R.imu_message(T0 + i, [0, 0, 0], [0, 0, 9.81]), T0 + i) for i in range(20)]
    for i, (fmt, data) in enumerate(cases):
        msgs.append(("/cam/compressed", R.COMPRESSED_IMAGE, R.compressed_image_message(T0 + i, data, fmt), T0 + i))
    msgs.sort(key=lambda m: m[3])
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs, chunked=chunked)
    write_yaml(tmp_path / "cam.yaml", camchain_doc())
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": "/imu"}, "camera": {"topic": "/cam/compressed", "camchain": "cam.yaml"}}}})
    ingest(rig, tmp_path / "out")
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    assert frames.encoding.tolist() == ["png" if d[:4] == b"\x89PNG" else "jpeg" for _, d in cases]
    assert [bytes(b) for b in frames.data] == [d for _, d in cases]
    assert set(frames.width) == {64} and set(frames.height) == {48}
    assert not manifest(tmp_path / "out")["left_out"]


@pytest.mark.parametrize(
    "fmt, data, expected",
    [
        ("16UC1; compressedDepth png", b"\x00" * 12 + png(1), "compressedDepth"),
        ("h264", b"\x00\x00\x00\x01\x67" + b"\x11" * 40, "format field 'h264'"),
    ],
)
def test_unsupported_compressed_formats_are_named(tmp_path, fmt, data, expected):
    msgs = [("/imu", R.IMU, R.imu_message(T0 + i, [0, 0, 0], [0, 0, 9.81]), T0 + i) for i in range(5)]
    msgs += [("/cam/x", R.COMPRESSED_IMAGE, R.compressed_image_message(T0 + i, data, fmt), T0 + i) for i in range(3)]
    msgs.sort(key=lambda m: m[3])
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs)
    write_yaml(tmp_path / "cam.yaml", camchain_doc())
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": "/imu"}, "camera": {"topic": "/cam/x", "camchain": "cam.yaml"}}}})
    before = previous_dataset(tmp_path / "out")
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, "/cam/x", "none of its 3 frames is usable", expected)
    assert_intact(tmp_path / "out", before)


# ------------------------------------------------------------------------------ CDR byte order


def test_big_endian_cdr_reads_the_same_values(tmp_path):
    msgs, truth = rosbag2_recording(n_imu=40)
    write_rosbag2_mcap(tmp_path / "bag.mcap", msgs, big_endian=True)
    rig = rosbag2_rig(tmp_path, "bag.mcap")
    ingest(rig, tmp_path / "out")
    assert_matches_truth(tmp_path / "out", truth)
    assert manifest(tmp_path / "out")["inputs"][0]["fallback_decoded"] == len(msgs)  # the generic decoder


def test_xcdr2_encapsulation_is_named(tmp_path):
    msgs = [("/imu", R.IMU, R.imu_message(T0 + i, [0, 0, 0], [0, 0, 9.81]), T0 + i) for i in range(5)]
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs, compression="none", chunked=False)  # no CRC over the data
    raw = (tmp_path / "f.mcap").read_bytes()
    payload = cdr(R.IMU, msgs[0][2])
    assert raw.count(payload) == 1
    (tmp_path / "f.mcap").write_bytes(raw.replace(payload, b"\x00\x07" + payload[2:]))  # labelled CDR2_LE
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": "/imu"}}}})
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, "topic /imu", "encapsulation 0x0007 (CDR2_LE (XCDR2)) is not supported")


# ------------------------------------------------------------------------------ EuRoC CSV variants


def test_euroc_csv_crlf_trailing_blank_line_and_header_variants(tmp_path):
    rng = np.random.default_rng(9)
    root = tmp_path / "MH_01" / "mav0"
    n = 300
    t = T0 + np.arange(n, dtype=np.int64) * 5_000_000
    v = rng.normal(size=(n, 6))
    (root / "imu0").mkdir(parents=True)
    header = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
    lines = [header] + [f"{t[i]}," + ",".join(repr(float(x)) for x in v[i]) for i in range(n)]
    (root / "imu0" / "data.csv").write_bytes(("\r\n".join(lines) + "\r\n\r\n").encode())
    m = 50
    tm = T0 + np.arange(m, dtype=np.int64) * 20_000_000
    p, q = rng.normal(size=(m, 3)), random_quats(rng, m)
    (root / "state_groundtruth_estimate0").mkdir()
    gt = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []"]
    gt += [f"{tm[i]}," + ",".join(repr(float(x)) for x in [*p[i], q[i, 3], *q[i, :3]]) for i in range(m)]
    (root / "state_groundtruth_estimate0" / "data.csv").write_bytes(("\r\n".join(gt) + "\r\n\r\n").encode())
    (root / "cam0" / "data").mkdir(parents=True)
    cam = ["# timestamp [ns], filename"]
    for i in range(4):
        (root / "cam0" / "data" / f"{t[i * 10]}.png").write_bytes(png(i))
        cam.append(f"{t[i * 10]},{t[i * 10]}.png")
    (root / "cam0" / "data.csv").write_bytes(("\r\n".join(cam) + "\r\n\r\n").encode())
    write_yaml(tmp_path / "cam.yaml", camchain_doc())
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"mav": {
        "source": "MH_01", "imu": {}, "camera": {"camchain": "cam.yaml"}, "mocap": {}}}})
    ingest(rig, tmp_path / "out")
    imu = pd.read_parquet(tmp_path / "out" / "imu.parquet")
    assert imu.t_ns.tolist() == t.tolist()
    assert np.array_equal(bits(imu[["gx", "gy", "gz", "ax", "ay", "az"]].to_numpy()), bits(v))
    mocap = pd.read_parquet(tmp_path / "out" / "mocap.parquet")
    assert mocap.t_ns.tolist() == tm.tolist()
    assert np.array_equal(bits(mocap[["qx", "qy", "qz", "qw"]].to_numpy()), bits(q))
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    assert frames.t_ns.tolist() == [int(t[i * 10]) for i in range(4)]
    assert [bytes(b) for b in frames.data] == [png(i) for i in range(4)]
    assert not manifest(tmp_path / "out")["left_out"]
    # a header that is not EuRoC's nor one consistent other naming (test_ingest_audit) is refused, naming the line
    (root / "imu0" / "data.csv").write_bytes(b"time,gyro_x,gy,gz,ax,ay,az\r\n1,0,0,0,0,0,9.8\r\n")
    r = run_cli("ingest", rig, "--out", tmp_path / "out2")
    assert_user_error(r, 3, "imu0/data.csv: line 1: expected the EuRoC header")


def test_metadata_yaml_topics_are_not_needed(tmp_path):
    """The rig names topics; metadata.yaml's own topic list (and its absence) changes nothing."""
    msgs, _ = rosbag2_recording(n_imu=10)
    bag = tmp_path / "b"
    bag.mkdir()
    write_rosbag2_mcap(bag / "b_0.mcap", msgs)
    (bag / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": {
        "storage_identifier": "mcap", "relative_file_paths": ["b_0.mcap"],
        "topics_with_message_count": [{"topic_metadata": {"name": "/other"}, "message_count": 3}]}}))
    rig = rosbag2_rig(tmp_path, "b")
    ingest(rig, tmp_path / "out")
    assert manifest(tmp_path / "out")["rows"]["imu"] == {"cf1": 10, "cf2": 10}
