"""Recordings built at test time for the ingest tests: a two-drone ROS 2 MCAP, EuRoC/ASL folders,
CSV logs, a Motive export and external bearings, each with the exact values that were written."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from vifuse_cli.io import ros2_msgs as R
from vifuse_cli.io.asl import CAM_HEADER, GROUNDTRUTH_HEADER, IMU_HEADER, VICON_HEADER

T0 = 1_700_000_000_000_000_000
AGENTS = ("alpha", "bravo")


def camchain_doc(fu: float = 320.0, T_cam_imu: Any = None) -> dict[str, Any]:
    t = np.eye(4) if T_cam_imu is None else np.asarray(T_cam_imu)
    return {
        "cam0": {
            "camera_model": "pinhole",
            "intrinsics": [fu, fu + 1, 160.0, 120.0],
            "distortion_model": "radtan",
            "distortion_coeffs": [0.01, -0.002, 0.0001, 0.0002],
            "resolution": [64, 48],
            "T_cam_imu": t.tolist(),
            "timeshift_cam_imu": 0.0015,
            "rostopic": "/cam",
        }
    }


IMU_YAML = {
    "imu0": {
        "gyroscope_noise_density": 1.6e-4,
        "gyroscope_random_walk": 2e-5,
        "accelerometer_noise_density": 2e-3,
        "accelerometer_random_walk": 3e-3,
        "update_rate": 200.0,
    }
}


def write_yaml(path: Path, doc: Any) -> Path:
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def jpeg(i: int) -> bytes:
    img = np.full((48, 64, 3), i % 255, np.uint8)
    cv2.circle(img, (i % 64, 24), 5, (0, 0, 255), -1)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def png(i: int) -> bytes:
    img = np.full((48, 64), (3 * i) % 255, np.uint8)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


@dataclass
class Truth:
    imu: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # agent -> t_ns, gyro, accel, log_t
    mocap: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # agent -> t_ns, p, q, log_t
    frames: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)  # agent -> (t_ns, bytes)


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def make_mcap_recording(
    folder: Path,
    seconds: float = 1.0,
    imu_hz: int = 200,
    cam_hz: int = 10,
    mocap_hz: int = 50,
    seed: int = 0,
    extra_topic: bool = True,
    chunk_size: int = 64 * 1024,
    with_camchain: bool = True,
    camera_info: bool = False,
) -> tuple[Path, Truth]:
    """flight.mcap with both agents on one file (+ rig.yaml, Kalibr files). Returns (rig path, truth)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    truth = Truth()
    msgs: list[tuple[int, str, str, dict]] = []
    for k, a in enumerate(AGENTS):
        n = int(seconds * imu_hz)
        t = T0 + np.arange(n, dtype=np.int64) * (1_000_000_000 // imu_hz) + k * 777
        g = rng.normal(size=(n, 3)) * 0.5
        acc = rng.normal(size=(n, 3)) + [0, 0, 9.81]
        log_t = t + rng.integers(1_000, 2_000_000, size=n)
        truth.imu[a] = {"t_ns": t, "gyro": g, "accel": acc, "log_t_ns": log_t}
        for i in range(n):
            msgs.append(
                (int(log_t[i]), f"/{a}/imu/data", R.IMU, R.imu_message(t[i], g[i], acc[i], f"{a}/imu"))
            )
        m = int(seconds * mocap_hz)
        tm = T0 + np.arange(m, dtype=np.int64) * (1_000_000_000 // mocap_hz) + 13
        p = rng.normal(size=(m, 3))
        q = random_quats(rng, m)
        log_m = tm + 500_000
        truth.mocap[a] = {"t_ns": tm, "p": p, "q": q, "log_t_ns": log_m}
        for i in range(m):
            msgs.append(
                (
                    int(log_m[i]),
                    f"/mocap/{a}/pose",
                    R.POSE_STAMPED,
                    R.pose_stamped_message(tm[i], p[i], q[i], "world"),
                )
            )
        c = int(seconds * cam_hz)
        tc = T0 + np.arange(c, dtype=np.int64) * (1_000_000_000 // cam_hz) + 5
        truth.frames[a] = []
        for i in range(c):
            data = jpeg(i + 10 * k)
            truth.frames[a].append((int(tc[i]), data))
            msgs.append(
                (
                    int(tc[i]) + 3_000_000,
                    f"/{a}/camera/image_raw/compressed",
                    R.COMPRESSED_IMAGE,
                    R.compressed_image_message(tc[i], data, "jpeg", f"{a}/camera"),
                )
            )
            if camera_info:
                msgs.append(
                    (
                        int(tc[i]) + 3_000_000,
                        f"/{a}/camera/camera_info",
                        R.CAMERA_INFO,
                        R.camera_info_message(
                            tc[i],
                            64,
                            48,
                            [[300, 0, 32], [0, 301, 24], [0, 0, 1]],
                            "plumb_bob",
                            [0.1, -0.01, 0.001, 0.002, 0.0],
                        ),
                    )
                )
    if extra_topic:
        for i in range(7):
            msgs.append(
                (
                    T0 + i,
                    "/tf_static_like",
                    R.TRANSFORM_STAMPED,
                    R.transform_stamped_message(T0 + i, [0, 0, 0], [0, 0, 0, 1], "x"),
                )
            )
    msgs.sort(key=lambda m: m[0])
    with R.McapRecorder(folder / "flight.mcap", chunk_size=chunk_size) as rec:
        for log_t, topic, ty, msg in msgs:
            rec.write(topic, ty, msg, log_t)
    agents = {}
    for k, a in enumerate(AGENTS):
        write_yaml(folder / f"{a}-imu.yaml", IMU_YAML)
        cam: dict[str, Any] = {"topic": f"/{a}/camera/image_raw/compressed"}
        if with_camchain:
            write_yaml(folder / f"{a}-camchain.yaml", camchain_doc(300.0 + k))
            cam["camchain"] = f"{a}-camchain.yaml"
        agents[a] = {
            "source": "flight.mcap",
            "imu": {"topic": f"/{a}/imu/data", "kalibr": f"{a}-imu.yaml"},
            "camera": cam,
            "tags": [[0.1, 0.0, 0.03], [-0.1, 0.0, 0.03]],
            "tag_diameter": 0.04,
            "mocap": {"topic": f"/mocap/{a}/pose", "T_B_M": np.eye(4).tolist()},
        }
    rig = write_yaml(
        folder / "rig.yaml", {"vifuse_rig": 1, "gravity": 9.81, "clock": "common", "agents": agents}
    )
    return rig, truth


def fmt(x: float) -> str:
    return repr(float(x))


def make_asl_folder(
    root: Path, seed: int = 0, n_imu: int = 400, n_cam: int = 8, n_gt: int = 100, mocap: str = "groundtruth"
) -> dict[str, Any]:
    """A mav0 folder as EuRoC writes it (CRLF line ends like the dataset). Returns the values written."""
    rng = np.random.default_rng(seed)
    mav0 = root / "mav0"
    (mav0 / "imu0").mkdir(parents=True)
    (mav0 / "cam0" / "data").mkdir(parents=True)
    t = T0 + np.arange(n_imu, dtype=np.int64) * 5_000_000
    g = rng.normal(size=(n_imu, 3))
    a = rng.normal(size=(n_imu, 3)) * 3
    with (mav0 / "imu0" / "data.csv").open("w", newline="") as fh:
        fh.write(IMU_HEADER + "\r\n")
        for i in range(n_imu):
            fh.write(",".join([str(t[i]), *map(fmt, g[i]), *map(fmt, a[i])]) + "\r\n")
    t_b_imu = np.eye(4)
    (mav0 / "imu0" / "sensor.yaml").write_text(
        "sensor_type: imu\ncomment: VI-Sensor IMU (ADIS16448)\nT_BS:\n  cols: 4\n  rows: 4\n  data: "
        + str(t_b_imu.ravel().tolist())
        + "\nrate_hz: 200\ngyroscope_noise_density: 1.6968e-04\n"
        "gyroscope_random_walk: 1.9393e-05\naccelerometer_noise_density: 2.0000e-3\n"
        "accelerometer_random_walk: 3.0000e-3\n"
    )
    tc = T0 + np.arange(n_cam, dtype=np.int64) * 50_000_000
    images = []
    with (mav0 / "cam0" / "data.csv").open("w", newline="") as fh:
        fh.write(CAM_HEADER + "\r\n")
        for i in range(n_cam):
            data = png(i)
            (mav0 / "cam0" / "data" / f"{tc[i]}.png").write_bytes(data)
            fh.write(f"{tc[i]},{tc[i]}.png\r\n")
            images.append((int(tc[i]), data))
    # EuRoC cam0: T_BS of the camera in the body (IMU) frame
    t_b_c = np.array(
        [
            [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
            [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
            [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    (mav0 / "cam0" / "sensor.yaml").write_text(
        "sensor_type: camera\ncomment: VI-Sensor cam0 (MT9M034)\nT_BS:\n  cols: 4\n  rows: 4\n  data: "
        + str(t_b_c.ravel().tolist())
        + "\nrate_hz: 20\nresolution: [64, 48]\ncamera_model: pinhole\n"
        "intrinsics: [458.654, 457.296, 367.215, 248.375]\ndistortion_model: radial-tangential\n"
        "distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n"
    )
    tg = T0 + np.arange(n_gt, dtype=np.int64) * 20_000_000 + 1
    p = rng.normal(size=(n_gt, 3))
    q = random_quats(rng, n_gt)  # xyzw
    if mocap == "groundtruth":
        (mav0 / "state_groundtruth_estimate0").mkdir()
        with (mav0 / "state_groundtruth_estimate0" / "data.csv").open("w", newline="") as fh:
            fh.write(GROUNDTRUTH_HEADER + "\r\n")
            for i in range(n_gt):
                row = [str(tg[i]), *map(fmt, p[i]), fmt(q[i, 3]), *map(fmt, q[i, :3]), *["0.1"] * 9]
                fh.write(",".join(row) + "\r\n")
    else:
        (mav0 / "vicon0").mkdir()
        with (mav0 / "vicon0" / "data.csv").open("w", newline="") as fh:
            fh.write(VICON_HEADER + "\r\n")
            for i in range(n_gt):
                row = [str(tg[i]), *map(fmt, p[i]), fmt(q[i, 3]), *map(fmt, q[i, :3])]
                fh.write(",".join(row) + "\r\n")
        (mav0 / "vicon0" / "sensor.yaml").write_text(
            "sensor_type: visual-inertial\nT_BS:\n  cols: 4\n  rows: 4\n"
            "  data: [1.0, 0.0, 0.0, 0.07, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, -0.02, 0.0, 0.0, 0.0, 1.0]\n"
        )
    return {"imu": (t, g, a), "frames": images, "mocap": (tg, p, q), "T_B_C": t_b_c}


def write_motive_csv(
    path: Path, bodies: dict[str, tuple[np.ndarray, np.ndarray]], seconds: np.ndarray, units: str = "Meters"
) -> None:
    """A Motive 2.x CSV export: bodies name -> (quat xyzw (N,4), position (N,3)); NaN = not tracked."""
    names = list(bodies)
    head = (
        "Format Version,1.23,Take Name,Take 2024-01-01 10.00.00 AM,Capture Frame Rate,120.000000,"
        "Export Frame Rate,120.000000,Capture Start Time,2024-01-01 10.00.00.000 AM,Total Frames in Take,"
        f"{len(seconds)},Total Exported Frames,{len(seconds)},Rotation Type,Quaternion,Length Units,{units},"
        "Coordinate Space,Global"
    )
    types = ["", "Type"] + sum((["Rigid Body"] * 8 for _ in names), [])
    name_row = ["", "Name"] + sum(([n] * 8 for n in names), [])
    ids = ["", "ID"] + sum(([str(i + 1)] * 8 for i in range(len(names))), [])
    kind = ["", ""] + sum((["Rotation"] * 4 + ["Position"] * 3 + ["Mean Marker Error"] for _ in names), [])
    axes = ["Frame", "Time (Seconds)"] + sum((["X", "Y", "Z", "W", "X", "Y", "Z", ""] for _ in names), [])
    lines = [head, "", ",".join(types), ",".join(name_row), ",".join(ids), ",".join(kind), ",".join(axes)]
    for i, s in enumerate(seconds):
        row = [str(i), f"{s:.6f}"]
        for n in names:
            q, p = bodies[n]
            if not np.isfinite(q[i]).all():
                row += [""] * 8
            else:
                row += [fmt(v) for v in q[i]] + [fmt(v) for v in p[i]] + ["0.0001"]
        lines.append(",".join(row))
    path.write_text("\r\n".join(lines) + "\r\n")


def previous_dataset(out: Path) -> dict[Path, bytes]:
    """A stand-in for a good earlier dataset in OUT (manifest + a table file); returns its snapshot."""
    (out / "imu.parquet" / "agent=alpha").mkdir(parents=True)
    (out / "imu.parquet" / "agent=alpha" / "part-0.parquet").write_bytes(b"PAR1 previous PAR1")
    (out / "manifest.json").write_text('{"vifuse_manifest": 1, "previous": true}\n')
    return snapshot(out)


def snapshot(out: Path) -> dict[Path, bytes]:
    return {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}


def assert_intact(out: Path, before: dict[Path, bytes]) -> None:
    """OUT is byte-for-byte what it was, and no temporary sibling was left behind."""
    assert snapshot(out) == before
    assert not [p for p in out.parent.iterdir() if p.name.startswith((".tmp-", ".old-"))]
