"""Recordings as other rigs write them, read unchanged (each test names what vifuse did before):
separate accelerometer and gyroscope topics (Intel RealSense), duplicate mocap stamps with different
poses, a camchain whose camera of interest is not cam0, TUM-VI's mocap0/ ground truth."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import assert_user_error, run_cli  # noqa: E402
from test_ingest_fixtures import T0, camchain_doc, jpeg, make_asl_folder, write_yaml  # noqa: E402
from test_ingest_formats import write_rosbag2_mcap  # noqa: E402

from vifuse_cli.evaluate.truth import make_track  # noqa: E402
from vifuse_cli.io import ros2_msgs as R  # noqa: E402
from vifuse_cli.io.ingest import ingest  # noqa: E402
from vifuse_cli.io.rig import load_rig  # noqa: E402


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


# ------------------------------------------------------------------------------ split IMU topics (RealSense)


def _realsense_messages(n_gyro: int = 400, gyro_period: int = 2_500_000, accel_period: int = 15_873_016,
                        accel_offset: int = 1_234_567) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
    """A D435i-like pair: /camera/gyro/sample at 400 Hz (only angular_velocity filled) and /camera/accel/sample
    at 63 Hz (only linear_acceleration), on their own stamps; both signals are known functions of time."""
    t_g = T0 + np.arange(n_gyro, dtype=np.int64) * gyro_period
    t_a = T0 + accel_offset + np.arange(int((t_g[-1] - T0) / accel_period) + 2, dtype=np.int64) * accel_period - accel_period

    def omega(t: np.ndarray) -> np.ndarray:
        s = (t - T0) * 1e-9
        return np.column_stack([np.sin(3 * s), 0.5 * np.cos(2 * s), 0.1 * s])

    def accel(t: np.ndarray) -> np.ndarray:  # linear in time: linear interpolation is exact
        s = (t - T0) * 1e-9
        return np.column_stack([0.3 + 0.2 * s, -0.1 * s, 9.81 - 0.05 * s])

    msgs = []
    for t, w in zip(t_g, omega(t_g), strict=True):
        msgs.append(("/camera/gyro/sample", R.IMU, R.imu_message(int(t), w, [0.0, 0.0, 0.0]), int(t) + 300_000))
    for t, f in zip(t_a, accel(t_a), strict=True):
        msgs.append(("/camera/accel/sample", R.IMU, R.imu_message(int(t), [0.0, 0.0, 0.0], f), int(t) + 200_000))
    msgs.sort(key=lambda m: m[3])
    return msgs, t_g, np.column_stack([omega(t_g), accel(t_g)]), t_a


@pytest.mark.parametrize("chunked", [True, False])
def test_separate_accel_and_gyro_topics_are_merged_on_the_gyro_stamps(tmp_path, chunked):
    """Before: ``imu`` took one topic, so a RealSense recording gave either a gyro of zeros or an
    accelerometer of zeros (the other half of each message is empty). Now ``imu: {accel_topic, gyro_topic}``
    gives one row per gyro sample with the accelerometer linearly interpolated; gyro samples outside the
    accelerometer's span are left out and counted."""
    msgs, t_g, expected, t_a = _realsense_messages()
    write_rosbag2_mcap(tmp_path / "rs.mcap", msgs, chunked=chunked)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"d435i": {
        "source": "rs.mcap", "imu": {"accel_topic": "/camera/accel/sample", "gyro_topic": "/camera/gyro/sample"}}}})
    out = ingest(rig, tmp_path / "out")
    imu = pd.read_parquet(out / "imu.parquet")
    inside = (t_g >= t_a[0]) & (t_g <= t_a[-1])
    assert 0 < (~inside).sum() < 10  # the last gyro samples: after the last accelerometer sample
    assert imu.t_ns.tolist() == t_g[inside].tolist()
    np.testing.assert_allclose(imu[["gx", "gy", "gz"]].to_numpy(), expected[inside, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(imu[["ax", "ay", "az"]].to_numpy(), expected[inside, 3:], rtol=0, atol=1e-9)
    m = manifest(out)
    assert m["streams"]["d435i/gyro"]["received"] == m["streams"]["d435i/gyro"]["rows"] == len(t_g)
    assert m["streams"]["d435i/accel"]["rows"] == len(t_a)
    assert m["rows"]["imu"] == {"d435i": int(inside.sum())}
    norm = load_rig(out / "rig.yaml").agents["d435i"].imu
    assert (norm.accel_topic, norm.gyro_topic) == ("/camera/accel/sample", "/camera/gyro/sample")


def test_gyro_samples_beyond_the_accelerometer_are_left_out_and_counted(tmp_path):
    """The accelerometer starts late and stops early (and has a 0.2 s hole): the gyro samples it does not
    bracket are not extrapolated but counted (``outside_accel_span``, ``accel_gap``) and warned about."""
    msgs, t_g, expected, _ = _realsense_messages(n_gyro=800, accel_offset=100_000_000)

    def dropped(m: tuple) -> bool:
        stamp = m[2]["header"]["stamp"]["sec"] * 10**9 + m[2]["header"]["stamp"]["nanosec"]
        hole = T0 + 1_000_000_000 < stamp < T0 + 1_200_000_000
        return m[0] == "/camera/accel/sample" and (hole or stamp > t_g[-1] - 300_000_000)

    msgs = [m for m in msgs if not dropped(m)]
    write_rosbag2_mcap(tmp_path / "rs.mcap", msgs)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"d435i": {
        "source": "rs.mcap", "imu": {"accel_topic": "/camera/accel/sample", "gyro_topic": "/camera/gyro/sample"}}}})
    out = ingest(rig, tmp_path / "out")
    imu = pd.read_parquet(out / "imu.parquet")
    st = manifest(out)["streams"]["d435i/imu"]
    assert st["left_out"]["outside_accel_span"] > 100 and st["left_out"]["accel_gap"] > 50
    assert st["received"] == len(t_g) == st["rows"] + sum(st["left_out"].values())
    kept = np.isin(t_g, imu.t_ns.to_numpy())
    np.testing.assert_allclose(imu[["ax", "ay", "az"]].to_numpy(), expected[kept, 3:], atol=1e-9)
    assert any("have no accelerometer sample" in w for w in manifest(out)["warnings"])


@pytest.mark.parametrize("imu, fragments", [
    ({"accel_topic": "/camera/accel/sample"}, ("agents.d435i.imu.gyro_topic is missing",)),
    ({"accel_topic": "/a", "gyro_topic": "/g", "topic": "/imu"}, ("agents.d435i.imu", "not both")),
    ({"accel_topic": "/camera/accel/sample", "gyro_topic": "/camera/gyro"}, ("/camera/gyro ", "gyro_topic",
                                                                               "/camera/gyro/sample")),
])
def test_split_imu_rig_mistakes_are_one_line_exit_3(tmp_path, imu, fragments):
    msgs, _, _, _ = _realsense_messages(n_gyro=40)
    write_rosbag2_mcap(tmp_path / "rs.mcap", msgs)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"d435i": {"source": "rs.mcap", "imu": imu}}})
    assert_user_error(run_cli("ingest", rig, "--out", tmp_path / "out"), 3, *fragments)


# ------------------------------------------------------------------------------ duplicate mocap stamps


def _pose_csv(path: Path, rows: list[tuple[int, list[float], list[float]]]) -> None:
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"]
    lines += [f"{t},{p[0]},{p[1]},{p[2]},{q[3]},{q[0]},{q[1]},{q[2]}" for t, p, q in rows]
    path.write_text("\n".join(lines) + "\n")


def test_duplicate_mocap_stamps_with_different_poses_are_left_out_and_warned(tmp_path):
    """Before: of two poses at one stamp the first in the file was kept, silently (the count only in the
    manifest, no warning under 1 %). A resent identical pose is harmless, but different poses at one stamp
    cannot be told apart: now all of them are left out, counted as ``duplicate_timestamp_conflicting`` and
    warned about (the truth interpolates between the neighbours), identical repeats keep one."""
    make_asl_folder(tmp_path / "a", n_imu=400, n_cam=1, n_gt=3)
    rows = [(T0 + i * 10_000_000, [0.01 * i, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]) for i in range(200)]
    rows.insert(51, (rows[50][0], [0.99, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]))  # a glitch at a repeated stamp
    rows.insert(101, (rows[100][0], list(rows[100][1]), [0.0, 0.0, 0.0, -1.0]))  # the same pose, resent (q -> -q)
    _pose_csv(tmp_path / "poses.csv", rows)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"a": {
        "source": "a", "imu": {}, "mocap": {"file": "poses.csv"}}}})
    out = ingest(rig, tmp_path / "out")
    mocap = pd.read_parquet(out / "mocap.parquet")
    assert rows[50][0] not in mocap.t_ns.tolist() and rows[100][0] in mocap.t_ns.tolist()
    assert len(mocap) == 200 - 1
    m = manifest(out)
    assert m["left_out"]["duplicate_timestamp_conflicting"] == {"a/mocap": 2}
    assert m["left_out"]["duplicate_timestamp"] == {"a/mocap": 1}
    warning = next(w for w in m["warnings"] if "different poses" in w)
    assert "poses.csv" in warning and str(rows[50][0]) in warning and "490 mm" in warning


def test_truth_drops_conflicting_duplicates_too():
    """``make_track`` on a mocap table with a conflicting stamp (written by another tool than ingest): the
    first was kept; now neither, counted, and the repeat of one pose is kept once."""
    t = np.array([0, 10, 10, 20, 30, 30, 40]) * 1_000_000
    p = np.array([[0, 0, 0], [1, 0, 0], [9, 0, 0], [2, 0, 0], [3, 0, 0], [3, 0, 0], [4, 0, 0]], float) * 0.01
    q = np.tile([0.0, 0.0, 0.0, 1.0], (7, 1))
    track = make_track("a", t, p, q, np.eye(4))
    assert track.times.tolist() == pytest.approx([0.0, 0.02, 0.03, 0.04])
    assert track.conflicting_duplicates == 2


# ------------------------------------------------------------------------------ camchain camera other than cam0


def _stereo_camchain() -> dict:
    doc = camchain_doc(fu=300.0)
    left = doc["cam0"]
    t_c0_imu = np.eye(4)
    t_c0_imu[:3, 3] = [0.01, 0.0, 0.0]
    left["T_cam_imu"] = t_c0_imu.tolist()
    t_c1_c0 = np.eye(4)
    t_c1_c0[:3, 3] = [-0.05, 0.0, 0.0]
    right = {k: v for k, v in left.items() if k != "T_cam_imu"}
    right["intrinsics"] = [310.0, 311.0, 161.0, 121.0]
    right["T_cn_cnm1"] = t_c1_c0.tolist()
    return {"cam0": left, "cam1": right}


def test_camera_cam1_of_a_stereo_camchain(tmp_path):
    """``camera: {camchain, cam: cam1}``: before, only cam0 could be used (the right camera of a stereo pair
    could not). Its T_cam_imu is chained from cam0's through T_cn_cnm1 when Kalibr gave only that."""
    msgs = [("/imu", R.IMU, R.imu_message(T0 + i * 5_000_000, [0, 0, 0], [0, 0, 9.81]), T0 + i * 5_000_000)
            for i in range(40)]
    msgs += [("/right", R.COMPRESSED_IMAGE, R.compressed_image_message(T0 + i * 50_000_000, jpeg(i)),
              T0 + i * 50_000_000 + 1) for i in range(3)]
    msgs.sort(key=lambda m: m[3])
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs)
    write_yaml(tmp_path / "stereo.yaml", _stereo_camchain())
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": "/imu"}, "camera": {"topic": "/right", "camchain": "stereo.yaml",
                                                                  "cam": "cam1"}}}})
    out = ingest(rig, tmp_path / "out")
    ci = pd.read_parquet(out / "camera_info.parquet")
    assert ci.intrinsics[0].tolist() == [310.0, 311.0, 161.0, 121.0]
    np.testing.assert_allclose(np.asarray(ci.T_cam_imu[0]).reshape(4, 4)[:3, 3], [-0.04, 0.0, 0.0], atol=1e-12)
    assert manifest(out)["rows"]["frames"] == {"solo": 3}


def test_camera_not_in_the_camchain_names_the_cameras_present(tmp_path):
    write_yaml(tmp_path / "stereo.yaml", _stereo_camchain())
    msgs = [("/imu", R.IMU, R.imu_message(T0, [0, 0, 0], [0, 0, 9.81]), T0)]
    write_rosbag2_mcap(tmp_path / "f.mcap", msgs)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": "/imu"}, "camera": {"topic": "/cam", "camchain": "stereo.yaml",
                                                                  "cam": "cam2"}}}})
    assert_user_error(run_cli("ingest", rig, "--out", tmp_path / "out"), 3, "stereo.yaml", "key cam2 is missing",
                      "cam0, cam1", "camera.cam")


def test_asl_camera_cam1_folder(tmp_path):
    """An ASL folder with cam0/ and cam1/: ``camera.cam: cam1`` reads cam1/ and its sensor.yaml."""
    import shutil

    make_asl_folder(tmp_path / "a", n_imu=40, n_cam=4, n_gt=3)
    mav0 = tmp_path / "a" / "mav0"
    shutil.copytree(mav0 / "cam0", mav0 / "cam1")
    (mav0 / "cam1" / "sensor.yaml").write_text((mav0 / "cam1" / "sensor.yaml").read_text().replace(
        "458.654", "444.0"))
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"a": {
        "source": "a", "imu": {}, "camera": {"cam": "cam1"}}}})
    out = ingest(rig, tmp_path / "out")
    ci = pd.read_parquet(out / "camera_info.parquet")
    assert ci.source[0].endswith("cam1/sensor.yaml") and ci.intrinsics[0][0] == 444.0
    assert manifest(out)["rows"]["frames"] == {"a": 4}
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"a": {
        "source": "a", "imu": {}, "camera": {"cam": "cam3"}}}})
    assert_user_error(run_cli("ingest", rig, "--out", tmp_path / "out2"), 3, "no cam3/ folder", "cam0, cam1")


# ------------------------------------------------------------------------------ TUM-VI mocap0


def test_tum_vi_mocap0_is_read_as_mocap(tmp_path):
    """TUM-VI's mav0 has no state_groundtruth_estimate0/ or vicon0/ but mocap0/data.csv (the pose of the IMU,
    EuRoC's vicon columns): before, ``mocap: {}`` was an error ("has neither ...") and without it the agent
    had no truth. Now it is the agent's mocap with T_B_M = identity."""
    make_asl_folder(tmp_path / "a", n_imu=40, n_cam=1, n_gt=3)
    mav0 = tmp_path / "a" / "mav0"
    gt = mav0 / "state_groundtruth_estimate0"
    rows = [(T0 + i * 5_000_000, [0.1 * i, 0.2, 1.0], [0.0, 0.0, np.sin(0.01 * i), np.cos(0.01 * i)]) for i in range(30)]
    for f in gt.iterdir():
        f.unlink()
    gt.rmdir()
    (mav0 / "mocap0").mkdir()
    _pose_csv(mav0 / "mocap0" / "data.csv", rows)
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"a": {"source": "a", "imu": {}, "mocap": {}}}})
    out = ingest(rig, tmp_path / "out")
    mocap = pd.read_parquet(out / "mocap.parquet")
    assert mocap.t_ns.tolist() == [r[0] for r in rows]
    np.testing.assert_allclose(mocap[["px", "py", "pz", "qx", "qy", "qz", "qw"]].to_numpy(),
                               [r[1] + r[2] for r in rows], atol=1e-12)
    np.testing.assert_array_equal(load_rig(out / "rig.yaml").agents["a"].mocap.T_B_M, np.eye(4))
    (mav0 / "mocap0" / "data.csv").unlink()
    assert_user_error(run_cli("ingest", rig, "--out", tmp_path / "out2"), 3, "mocap0/data.csv", "vicon0/data.csv")
