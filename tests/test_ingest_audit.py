"""Break-it audit of the input side: recordings as other rigs and drivers write them, each case one that
vifuse got wrong or answered unclearly before (see the test docstrings)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import assert_user_error, run_cli  # noqa: E402
from test_ingest_fixtures import T0, camchain_doc, jpeg, write_yaml  # noqa: E402
from test_ingest_formats import MSG_FILES, write_rosbag2_mcap  # noqa: E402

from vifuse_cli.io import ros2_msgs as R  # noqa: E402
from vifuse_cli.io.ingest import ingest  # noqa: E402

ZERO_STAMP = "zero_header_stamp_log_time_used"


MSG_FILES.setdefault(  # sensor_msgs/msg/Image.msg as ROS 2 Humble installs it (comments shortened)
    "sensor_msgs/msg/Image",
    "# This message contains an uncompressed image\n# (0, 0) is at top-left corner of image\n\n"
    "std_msgs/Header header # Header timestamp should be acquisition time of image\n\n"
    "uint32 height                # image height, that is, number of rows\n"
    "uint32 width                 # image width, that is, number of columns\n\n"
    "string encoding       # Encoding of pixels -- channel meaning, ordering, size\n"
    "                      # taken from the list of strings in include/sensor_msgs/image_encodings.hpp\n\n"
    "uint8 is_bigendian    # is this data bigendian?\nuint32 step           # Full row length in bytes\n"
    "uint8[] data          # actual matrix data, size is (step * rows)\n",
)


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


# ------------------------------------------------------------------------------ header.stamp = 0


@pytest.mark.parametrize("chunked", [True, False])  # bulk (chunk) decoders and the per-message path
@pytest.mark.parametrize("image", ["compressed", "raw"])
def test_zero_header_stamps_take_the_log_time(tmp_path, chunked, image):
    """Some drivers never set ``header.stamp`` (0 s, 0 ns). Before, every message of such a stream had
    one time: all but one IMU sample was left out as a duplicate and the run ended in the window stage
    ("only 1 IMU samples"). Now the recorder's log time stands in, counted and warned about."""
    log_imu = T0 + np.arange(40, dtype=np.int64) * 5_000_000 + 17
    log_mocap = T0 + np.arange(10, dtype=np.int64) * 20_000_000 + 3
    log_cam = T0 + np.arange(5, dtype=np.int64) * 40_000_000 + 9
    msgs = []
    for i, lt in enumerate(log_imu):
        stamp = 0 if i % 4 else int(lt) - 1000  # three of four unstamped, the rest stamped
        msgs.append(("/imu", R.IMU, R.imu_message(stamp, [i, 0, 0], [0, 0, 9.81]), int(lt)))
    for i, lt in enumerate(log_mocap):
        msgs.append(("/pose", R.POSE_STAMPED, R.pose_stamped_message(0, [i, 0, 0], [0, 0, 0, 1]), int(lt)))
        tf = R.tf_message([R.transform_stamped_message(0, [i, 1, 0], [0, 0, 0, 1], "bravo")])
        msgs.append(("/tf", R.TF_MESSAGE, tf, int(lt)))
    for i, lt in enumerate(log_cam):
        if image == "compressed":
            msgs.append(("/cam", R.COMPRESSED_IMAGE, R.compressed_image_message(0, jpeg(i)), int(lt)))
        else:
            px = np.full((48, 64, 3), i, np.uint8)
            msgs.append(("/cam", R.IMAGE, R.image_message(0, px, "bgr8"), int(lt)))
    msgs += [("/imu2", R.IMU, R.imu_message(int(lt), [0, 0, 0], [0, 0, 9.81]), int(lt)) for lt in log_imu]
    msgs.sort(key=lambda m: m[3])
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs, chunked=chunked)
    write_yaml(tmp_path / "cam.yaml", camchain_doc())
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {
        "alpha": {"source": "f.mcap", "imu": {"topic": "/imu"}, "camera": {"topic": "/cam", "camchain": "cam.yaml"},
                  "mocap": {"topic": "/pose"}},
        "bravo": {"source": "f.mcap", "imu": {"topic": "/imu2"}, "mocap": {"topic": "/tf"}},
    }})
    out = tmp_path / "out"
    ingest(rig, out)
    imu = pd.read_parquet(out / "imu.parquet")
    a = imu[imu.agent == "alpha"]
    expected = [int(lt) - 1000 if i % 4 == 0 else int(lt) for i, lt in enumerate(log_imu)]
    assert a.t_ns.tolist() == expected
    assert a.gx.tolist() == [float(i) for i in range(40)]
    mocap = pd.read_parquet(out / "mocap.parquet")
    assert mocap[mocap.agent == "alpha"].t_ns.tolist() == log_mocap.tolist()
    assert mocap[mocap.agent == "bravo"].t_ns.tolist() == log_mocap.tolist()
    assert mocap[mocap.agent == "bravo"].py.tolist() == [1.0] * 10
    frames = pd.read_parquet(out / "frames.parquet")
    assert frames.t_ns.tolist() == log_cam.tolist()
    m = manifest(out)
    assert m["repaired"][ZERO_STAMP] == {"alpha/imu": 30, "alpha/mocap": 10, "bravo/mocap": 10, "alpha/cam0": 5}
    assert "duplicate_timestamp" not in m["left_out"]
    assert any("header.stamp = 0" in w and "/imu" in w for w in m["warnings"])


# ------------------------------------------------------------------------------ recordings vifuse cannot read


@pytest.mark.parametrize(
    "name, head, fragments",
    [
        ("flight.bag", b"#ROSBAG V2.0\n", ("a ROS 1 bag", "rosbags-convert")),
        ("flight.db3", b"SQLite format 3\x00" + b"\x00" * 84, ("rosbag2 sqlite3", "mcap convert")),
        ("flight_0.mcap.zstd", b"\x28\xb5\x2f\xfd" + b"\x00" * 12, ("compressed file", "zstd -d")),
    ],
    ids=["ros1_bag", "db3", "zstd"],
)
def test_unreadable_recording_files_are_named(tmp_path, name, head, fragments):
    """A ROS 1 bag, a rosbag2 .db3 file or a file-compressed split given as ``source``: before, each was
    read as an EuRoC IMU CSV and the error quoted the EuRoC header against the file's first bytes."""
    (tmp_path / name).write_bytes(head)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": name, "imu": {"topic": "/imu"}}}})
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, name, *fragments)
    assert "EuRoC" not in r.stderr


def test_mcap_without_the_mcap_suffix_is_read_as_mcap(tmp_path):
    """An MCAP file is told by its magic bytes, whatever its name (before: read as an IMU CSV)."""
    msgs = [("/imu", R.IMU, R.imu_message(T0 + i * 1000, [i, 0, 0], [0, 0, 9.81]), T0 + i * 1000) for i in range(10)]
    write_rosbag2_mcap(tmp_path / "flight_recording", msgs)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "flight_recording", "imu": {"topic": "/imu"}}}})
    ingest(rig, tmp_path / "out")
    assert pd.read_parquet(tmp_path / "out" / "imu.parquet").gx.tolist() == [float(i) for i in range(10)]


def test_ros1_messages_in_an_mcap_say_how_to_convert(tmp_path):
    from mcap.writer import Writer

    with (tmp_path / "f.mcap").open("wb") as fh:
        w = Writer(fh)
        w.start(profile="ros1", library="mcap convert")
        sid = w.register_schema("sensor_msgs/Imu", "ros1msg", b"Header header\n")
        cid = w.register_channel("/imu", "ros1", sid)
        w.add_message(cid, log_time=T0, publish_time=T0, data=b"\x00" * 64)
        w.finish()
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": "/imu"}}}})
    assert_user_error(run_cli("ingest", rig, "--out", tmp_path / "out"), 3, "ros1msg", "ROS 1 messages",
                      "rosbags-convert")


# ------------------------------------------------------------------------------ units and clocks


def _spinning_recording(folder: Path, gyro_scale: float, rate: float = 0.5, mocap: bool = True,
                        imu_offset_ns: int = 0) -> Path:
    """2 s of an IMU turning at ``rate`` rad/s about z (its gyro multiplied by ``gyro_scale``), with
    motion capture of the same turn; the IMU stamps shifted by ``imu_offset_ns``."""
    from scipy.spatial.transform import Rotation

    msgs = []
    for i in range(400):
        t = T0 + i * 5_000_000
        msgs.append(("/imu", R.IMU, R.imu_message(t + imu_offset_ns, [0, 0, rate * gyro_scale], [0, 0, 9.81]), t))
    if mocap:
        for i in range(200):
            t = T0 + i * 10_000_000
            q = Rotation.from_rotvec([0, 0, rate * i * 0.01]).as_quat()
            msgs.append(("/pose", R.POSE_STAMPED, R.pose_stamped_message(t, [0, 0, 1], q), t))
    msgs.sort(key=lambda m: m[3])
    write_rosbag2_mcap(folder / "f.mcap", msgs)
    agent = {"source": "f.mcap", "imu": {"topic": "/imu"}}
    if mocap:
        agent["mocap"] = {"topic": "/pose"}
    return write_yaml(folder / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": agent}})


@pytest.mark.parametrize(
    "gyro_scale, rate, mocap, warned",
    [
        (1.0, 0.5, True, None),  # rad/s: no warning
        (np.rad2deg(1.0), 0.5, True, "57 times the rotation rate of the motion capture"),
        (np.rad2deg(1.0), 3.0, False, "beyond the +-34.9 rad/s"),
        (1.0, 3.0, False, None),
    ],
    ids=["rad_s", "deg_s_vs_mocap", "deg_s_beyond_full_scale", "rad_s_no_mocap"],
)
def test_gyro_in_deg_per_s_is_warned_about(tmp_path, gyro_scale, rate, mocap, warned):
    """A gyro logged in deg/s (a user error sensor_msgs/Imu forbids, common in CSV exports): before, the
    run went through and every window was ``inconsistent`` with nothing saying why."""
    rig = _spinning_recording(tmp_path, gyro_scale, rate, mocap)
    ingest(rig, tmp_path / "out")
    deg = [w for w in manifest(tmp_path / "out")["warnings"] if "deg/s" in w]
    if warned is None:
        assert deg == []
    else:
        assert len(deg) == 1 and "agents.solo.imu: the gyro looks like deg/s" in deg[0] and warned in deg[0], deg


def test_streams_on_different_clocks_are_warned_about(tmp_path):
    """IMU stamped with time since boot, mocap with wall time, ``clock: common``: before, ingest said
    nothing and the run ended in evaluate with "no solution has motion-capture truth"."""
    rig = _spinning_recording(tmp_path, 1.0, imu_offset_ns=-T0 + 12_000_000_000)
    ingest(rig, tmp_path / "out")
    w = [x for x in manifest(tmp_path / "out")["warnings"] if "do not overlap" in x]
    assert len(w) == 1 and "agents.solo: the mocap stream" in w[0] and "clock: per-agent" in w[0], w
    assert "[12.000, 13.995] s" in w[0]
    rig = _spinning_recording(tmp_path, 1.0, imu_offset_ns=3_000_000)  # overlapping: nothing said
    ingest(rig, tmp_path / "out")
    assert not [x for x in manifest(tmp_path / "out")["warnings"] if "do not overlap" in x]


# ------------------------------------------------------------------------------ OpenCV-written YAML


def _opencv_matrix(m: np.ndarray) -> str:
    return ("!!opencv-matrix\n  rows: 4\n  cols: 4\n  dt: d\n  data: [" + ", ".join(repr(float(x)) for x in m.ravel())
            + "]\n")


def test_opencv_yaml_calibration_files_are_read(tmp_path):
    """``%YAML:1.0`` first lines and ``!!opencv-matrix`` values, as cv::FileStorage writes calibration
    files (VINS/ORB-SLAM tools, camera drivers): before, "invalid YAML (while scanning a directive ...)"
    for a sensor.yaml or camchain written that way."""
    from test_ingest_fixtures import make_asl_folder

    from vifuse_cli.io.rig import load_rig

    truth = make_asl_folder(tmp_path / "a", n_imu=20, n_cam=2, n_gt=10)
    mav0 = tmp_path / "a" / "mav0"
    for sensor in ("cam0", "imu0"):
        p = mav0 / sensor / "sensor.yaml"
        p.write_text("%YAML:1.0\n---\n" + p.read_text())
    t_c_b = np.linalg.inv(truth["T_B_C"])
    cam = camchain_doc()["cam0"]
    lines = ["%YAML:1.0", "cam0:"]
    for k in ("camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution"):
        lines.append(f"  {k}: {json.dumps(cam[k])}")
    lines.append("  T_cam_imu: " + _opencv_matrix(t_c_b).replace("\n  ", "\n    ").rstrip())
    (tmp_path / "camchain.yaml").write_text("\n".join(lines) + "\n")
    agents = {"alpha": {"source": "a", "imu": {}, "camera": {"camchain": "camchain.yaml"}},
              "bravo": {"source": "a", "imu": {}, "camera": {}}}
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": agents})
    out = tmp_path / "out"
    ingest(rig, out)
    ds = load_rig(out / "rig.yaml")
    for name in ("alpha", "bravo"):  # from the camchain / from cam0/sensor.yaml: the same T_C_B
        np.testing.assert_allclose(ds.agents[name].camera.calibration.T_cam_imu, t_c_b, atol=1e-12)
    assert ds.agents["alpha"].camera.calibration.intrinsics == tuple(cam["intrinsics"])
    assert ds.agents["bravo"].imu.noise.gyroscope_noise_density == 1.6968e-04  # imu0/sensor.yaml


# ------------------------------------------------------------------------------ distortion model names


@pytest.mark.parametrize(
    "name, expected",
    [("radial-tangential", "radtan"), ("equidist", "equidistant"), ("Equidistant", "equidistant"),
     ("kannala_brandt", "equidistant"), ("plumb_bob", "radtan")],
)
def test_camchain_distortion_model_spellings(tmp_path, name, expected):
    """Other tools' names for Kalibr's two models (EuRoC sensor.yaml's radial-tangential, Kalibr's
    pinhole-equi as equidist, OpenCV's Kannala-Brandt): before, "'equidist' is not supported"."""
    from vifuse_cli.io.rig import load_kalibr_camchain

    doc = camchain_doc()
    doc["cam0"]["distortion_model"] = name
    cal = load_kalibr_camchain(write_yaml(tmp_path / "camchain.yaml", doc))
    assert cal.distortion_model == expected
    assert cal.distortion == tuple(doc["cam0"]["distortion_coeffs"])


def _camera_info(model: str, d: list[float]):
    from vifuse_cli.io.cdr import CameraInfoRecord

    k = (300.0, 0.0, 32.0, 0.0, 301.0, 24.0, 0.0, 0.0, 1.0)
    return CameraInfoRecord(t_ns=T0, width=64, height=48, distortion_model=model, d=list(d), k=list(k))


@pytest.mark.parametrize(
    "model, d, expected_model, expected_d",
    [
        ("plumb_bob", [], "none", []),  # drivers of rectified cameras publish no coefficients
        ("", [], "none", []),
        ("rational_polynomial", [0.1, -0.01, 0.001, 0.002, 0.003, 0.0, 0.0, 0.0], "radtan",
         [0.1, -0.01, 0.001, 0.002, 0.003]),
        ("plumb_bob", [0.1, -0.01, 0.001, 0.002, 0.0], "radtan", [0.1, -0.01, 0.001, 0.002]),
    ],
)
def test_camera_info_without_coefficients_or_rational_polynomial(model, d, expected_model, expected_d):
    """CameraInfo as real drivers publish it: an empty ``d`` (before: "plumb_bob needs 4 or 5
    coefficients, got 0") and rational_polynomial whose k4-k6 are 0 (before: not supported)."""
    from vifuse_cli.io.ingest import camchain_from_camera_info

    cam = camchain_from_camera_info(_camera_info(model, d), "agents.a.camera")["cam0"]
    assert cam["distortion_model"] == expected_model and cam["distortion_coeffs"] == expected_d
    assert cam["intrinsics"] == [300.0, 301.0, 32.0, 24.0]


def test_camera_info_rational_polynomial_with_k4_to_k6_is_named():
    from vifuse_cli.errors import RecordingError
    from vifuse_cli.io.ingest import camchain_from_camera_info

    with pytest.raises(RecordingError, match="rational_polynomial with k4, k5, k6"):
        camchain_from_camera_info(_camera_info("rational_polynomial", [0.1, 0, 0, 0, 0, 0.5, 0, 0]), "agents.a.camera")


# ------------------------------------------------------------------------------ CSV logs


def test_csv_time_stamps_in_seconds_are_named_as_such(tmp_path):
    """An IMU CSV whose first column is seconds (``1403636579.758555``): before, the error said the
    time stamp "is not a number", which it is."""
    from test_ingest_fixtures import make_asl_folder

    make_asl_folder(tmp_path / "a", n_imu=5, n_cam=1, n_gt=3)
    csv = tmp_path / "a" / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    t = int(lines[1].split(",")[0])
    lines[1] = f"{t // 10**9}.{t % 10**9:09d}," + lines[1].split(",", 1)[1]
    csv.write_text("\n".join(lines) + "\n")
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"a": {"source": "a", "imu": {}}}})
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, str(csv), "line 2", "column timestamp", "is not an integer", "nanoseconds")


def test_many_repeated_imu_stamps_are_warned_about(tmp_path):
    """A driver that stamps IMU samples in bursts (several samples, one stamp) loses most of them to
    ``duplicate_timestamp``: before, counted in the manifest only; now also a warning. A stray
    duplicate (a resent message) is still only counted."""
    def record(period: int) -> dict:
        msgs = [("/imu", R.IMU, R.imu_message(T0 + (i // period) * 5_000_000, [i, 0, 0], [0, 0, 9.81]), T0 + i)
                for i in range(200)]
        if period == 1:
            msgs.append(("/imu", R.IMU, R.imu_message(T0, [0, 0, 0], [0, 0, 9.81]), T0 + 500))
        write_rosbag2_mcap(tmp_path / "f.mcap", msgs)
        rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
            "source": "f.mcap", "imu": {"topic": "/imu"}}}})
        ingest(rig, tmp_path / "out")
        return manifest(tmp_path / "out")

    m = record(4)
    assert m["left_out"]["duplicate_timestamp"] == {"solo/imu": 150}
    w = [x for x in m["warnings"] if "repeat an earlier time stamp" in x]
    assert len(w) == 1 and w[0].startswith("solo/imu: 150 of 200 imu samples"), w
    m = record(1)
    assert m["left_out"]["duplicate_timestamp"] == {"solo/imu": 1}
    assert not [x for x in m["warnings"] if "repeat an earlier time stamp" in x]


# ------------------------------------------------------------------------------ raw image encodings


def bt601_yuv422(rgb: np.ndarray, order: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W * 2) uint8 YUV 4:2:2 by the BT.601 video-range formulas (U, V of
    the left pixel of each pair), packed ``YUYV`` or ``UYVY``."""
    x = rgb.astype(float) / 255.0
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    y = 16 + 65.481 * r + 128.553 * g + 24.966 * b
    u = 128 - 37.797 * r - 74.203 * g + 112.0 * b
    v = 128 + 112.0 * r - 93.786 * g - 18.214 * b
    h, w = y.shape
    out = np.empty((h, w // 2, 4))
    y0, y1, u0, v0 = y[:, 0::2], y[:, 1::2], u[:, 0::2], v[:, 0::2]
    planes = (y0, u0, y1, v0) if order == "yuyv" else (u0, y0, v0, y1)
    for k, plane in enumerate(planes):
        out[..., k] = plane
    return np.round(out).astype(np.uint8).reshape(h, w * 2)


@pytest.mark.parametrize("chunked", [True, False])
@pytest.mark.parametrize("encoding, order", [("yuv422_yuy2", "yuyv"), ("yuv422", "uyvy"), ("yuyv", "yuyv")])
def test_yuv422_frames_are_stored_as_bgr8(tmp_path, chunked, encoding, order):
    """USB (UVC) cameras send YUV 4:2:2 (``yuv422_yuy2``; ``yuv422`` is UYVY): before, every frame was
    left out ("unsupported raw encoding") and the ingest failed. Now each is converted to bgr8 (the
    detector's input), with row padding removed first."""
    rgb = np.zeros((6, 8, 3), np.uint8)
    rgb[:, :4] = (255, 0, 0)  # red left half, green right half
    rgb[:, 4:] = (0, 255, 0)
    packed = bt601_yuv422(rgb, order)
    step = packed.shape[1] + 4
    padded = np.zeros((6, step), np.uint8)
    padded[:, : packed.shape[1]] = packed
    msgs = []
    for i in range(3):
        t = T0 + i * 1000
        data = packed if i else padded
        msg = {"header": R.header(t), "height": 6, "width": 8, "encoding": encoding, "is_bigendian": 0,
               "step": int(data.shape[1]), "data": data.tobytes()}
        msgs.append(("/cam", R.IMAGE, msg, t))
        msgs.append(("/imu", R.IMU, R.imu_message(t, [0, 0, 0], [0, 0, 9.81]), t))
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs, chunked=chunked)
    write_yaml(tmp_path / "cam.yaml", camchain_doc())
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": "/imu"}, "camera": {"topic": "/cam", "camchain": "cam.yaml"}}}})
    ingest(rig, tmp_path / "out")
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    assert frames.encoding.tolist() == ["bgr8"] * 3
    for data in frames.data:
        bgr = np.frombuffer(data, np.uint8).reshape(6, 8, 3)
        assert np.abs(bgr[..., ::-1].astype(int) - rgb).max() <= 3
    m = manifest(tmp_path / "out")
    assert m["repaired"]["yuv422_converted_to_bgr8"] == {"solo/cam0": 3}
    assert m["repaired"]["row_padding_removed"] == {"solo/cam0": 1}


@pytest.mark.parametrize(
    "header, order",
    [
        # rostopic echo -p / ROS 2 bag-to-CSV exports: %time (receive) and field.header.stamp (used)
        ("%time,field.header.seq,field.header.stamp,field.header.frame_id,field.orientation.x,field.orientation.y,"
         "field.orientation.z,field.orientation.w,field.angular_velocity.x,field.angular_velocity.y,"
         "field.angular_velocity.z,field.linear_acceleration.x,field.linear_acceleration.y,"
         "field.linear_acceleration.z", "rostopic"),
        ("t,ax,ay,az,gx,gy,gz", "accel_first"),
        ("Timestamp (ns), Gyro X (rad/s), Gyro Y (rad/s), Gyro Z (rad/s), Acc X (m/s^2), Acc Y (m/s^2), "
         "Acc Z (m/s^2)", "euroc_order"),
    ],
    ids=["rostopic", "t_ax_gx", "spelled_out"],
)
def test_imu_csv_with_other_column_names(tmp_path, header, order):
    """IMU CSVs that name the EuRoC columns another common way: before, "expected the EuRoC header"."""
    rng = np.random.default_rng(4)
    n = 25
    t = T0 + np.arange(n, dtype=np.int64) * 5_000_000
    g, a = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) + [0, 0, 9.81]
    rows = []
    for i in range(n):
        gs, as_ = [repr(float(x)) for x in g[i]], [repr(float(x)) for x in a[i]]
        if order == "rostopic":
            cells = [str(t[i] + 123_456), str(i), str(t[i]), "imu", "0", "0", "0", "1", *gs, *as_]
        elif order == "accel_first":
            cells = [str(t[i]), *as_, *gs]
        else:
            cells = [str(t[i]), *gs, *as_]
        rows.append(",".join(cells))
    (tmp_path / "imu.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "imu.csv", "imu": {}}}})
    ingest(rig, tmp_path / "out")
    imu = pd.read_parquet(tmp_path / "out" / "imu.parquet")
    assert imu.t_ns.tolist() == t.tolist()
    np.testing.assert_array_equal(imu[["gx", "gy", "gz"]].to_numpy(), g)
    np.testing.assert_array_equal(imu[["ax", "ay", "az"]].to_numpy(), a)


def test_imu_csv_header_mixing_names_is_still_an_error(tmp_path):
    (tmp_path / "imu.csv").write_text("t,gx,gyro_y,gz,ax,ay,az\n1,0,0,0,0,0,9.8\n")
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {"source": "imu.csv", "imu": {}}}})
    assert_user_error(run_cli("ingest", rig, "--out", tmp_path / "out"), 3, "line 1", "expected the EuRoC header")


# ------------------------------------------------------------------------------ rig


def test_rotations_typed_with_few_decimals_are_made_orthonormal(tmp_path, caplog):
    """A T_B_M or T_cam_imu copied with 4 decimals (from a CAD tool or a printout): before, "not a rigid
    transform" (orthonormal to 1e-5 only). Now the nearest rotation is used, with a warning; a matrix
    that is no rotation at all is still refused."""
    from scipy.spatial.transform import Rotation

    from vifuse_cli.errors import RigError
    from vifuse_cli.io.rig import load_rig

    exact = np.eye(4)
    exact[:3, :3] = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    exact[:3, 3] = [0.05, -0.01, 0.02]
    rounded = np.round(exact, 4)
    assert np.abs(rounded[:3, :3] @ rounded[:3, :3].T - np.eye(3)).max() > 1e-5
    msgs = [("/imu", R.IMU, R.imu_message(T0 + i * 1000, [0, 0, 0], [0, 0, 9.81]), T0 + i * 1000) for i in range(5)]
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs)
    write_yaml(tmp_path / "cam.yaml", camchain_doc(T_cam_imu=rounded))
    agent = {"source": "f.mcap", "imu": {"topic": "/imu"}, "camera": {"topic": "/cam", "camchain": "cam.yaml"},
             "mocap": {"topic": "/pose", "T_B_M": rounded.tolist()}}
    rig_path = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": agent}})
    from vifuse_cli.io import rig as rig_module

    rig_module._WARNED.clear()
    with caplog.at_level("WARNING", logger="vifuse"):
        rig = load_rig(rig_path)
        load_rig(rig_path)  # warned once per process
    a = rig.agents["solo"]
    for m in (a.mocap.T_B_M, a.camera.calibration.T_cam_imu):
        np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(m[:3, :3]) > 0
        np.testing.assert_allclose(m, exact, atol=2e-4)  # the nearest rotation: within the rounding
        np.testing.assert_array_equal(m[:3, 3], rounded[:3, 3])
    assert sum("nearest rotation is used" in r.getMessage() for r in caplog.records) == 2
    agent["mocap"]["T_B_M"] = (np.diag([1.0, 1.0, 1.1, 1.0])).tolist()  # a scale, not a rounding
    write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": agent}})
    with pytest.raises(RigError, match="agents.solo.mocap.T_B_M: not a rigid transform"):
        load_rig(rig_path)


def test_camchain_without_t_cam_imu_is_warned_about(tmp_path, caplog):
    """``kalibr_calibrate_cameras`` writes a camchain without T_cam_imu (only the camera-IMU calibration
    adds it): before, identity was assumed silently, a camera frame rotated 90 deg from a real body frame."""
    from vifuse_cli.io import rig as rig_module
    from vifuse_cli.io.rig import load_kalibr_camchain

    doc = camchain_doc()
    rig_module._WARNED.clear()
    with caplog.at_level("WARNING", logger="vifuse"):
        load_kalibr_camchain(write_yaml(tmp_path / "with.yaml", doc))
        assert not caplog.records
        del doc["cam0"]["T_cam_imu"]
        cal = load_kalibr_camchain(write_yaml(tmp_path / "camchain.yaml", doc))
    np.testing.assert_array_equal(cal.T_cam_imu, np.eye(4))
    notes = [r.getMessage() for r in caplog.records]
    assert len(notes) == 1 and "cam0.T_cam_imu is missing" in notes[0] and "camchain-imucam" in notes[0], notes


def test_asl_camera_without_data_csv_reads_time_stamp_named_images(tmp_path):
    """An ASL folder whose cam0/ has only data/<t_ns>.png (exporters that skip data.csv): before,
    "camera CSV not found"."""
    from test_ingest_fixtures import make_asl_folder

    truth = make_asl_folder(tmp_path / "a", n_imu=20, n_cam=4, n_gt=10)
    (tmp_path / "a" / "mav0" / "cam0" / "data.csv").unlink()
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"a": {
        "source": "a", "imu": {}, "camera": {}}}})
    ingest(rig, tmp_path / "out")
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    assert [(int(t), bytes(d)) for t, d in zip(frames.t_ns, frames.data, strict=True)] == truth["frames"]


@pytest.mark.parametrize("rig_topic, hint", [("imu", "did you mean /imu?"), ("/IMU", "did you mean /imu?"),
                                              ("/imu_raw", None)])
def test_missing_topic_names_the_close_one(tmp_path, rig_topic, hint):
    """A rig topic written without the leading slash (ROS 2 names are absolute in a bag) or in another
    case: the error names the file's topic it most likely means."""
    msgs = [("/imu", R.IMU, R.imu_message(T0 + i * 1000, [i, 0, 0], [0, 0, 9.81]), T0 + i * 1000) for i in range(10)]
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": rig_topic}}}})
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, "f.mcap", rig_topic, "/imu")
    assert (hint in r.stderr) if hint else ("did you mean" not in r.stderr)
