"""Writers for the calibration and rig files a lab keeps next to a recording.

* Kalibr ``imu.yaml`` (``imu0:`` block: noise densities, random walks, update rate),
* Kalibr camchain (``cam0:`` block: pinhole intrinsics, distortion, ``T_cam_imu`` = T_C_B,
  ``timeshift_cam_imu``),
* the vifuse rig file (format of shared/examples/rig.example.yaml; loads with
  :func:`vifuse_cli.io.rig.load_rig`),
* EuRoC ``sensor.yaml`` files for the ASL folders.

All text is produced deterministically (fixed key order, ``repr`` floats): same inputs, same bytes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import yaml

from vifuse_cli.geometry import invert_transform
from vifuse_cli.io.rig import CameraCalibration, ImuNoise


def _num(x: float) -> float | int:
    v = float(x)
    return 0.0 if v == 0 else v  # no '-0.0'


def _mat(m: np.ndarray) -> list[list[float]]:
    return [[_num(x) for x in row] for row in np.asarray(m, dtype=float)]


def dump_yaml(doc: Any, header: str = "") -> str:
    """Block-style mappings with flow-style leaf lists (matrices one row a line)."""
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120, allow_unicode=False)
    return header + text


def kalibr_imu_yaml(noise: ImuNoise, topic: str | None = None) -> str:
    """Kalibr imu.yaml text for one IMU."""
    block: dict[str, Any] = {
        "T_i_b": _mat(np.eye(4)),
        "accelerometer_noise_density": _num(noise.accelerometer_noise_density),
        "accelerometer_random_walk": _num(noise.accelerometer_random_walk),
        "gyroscope_noise_density": _num(noise.gyroscope_noise_density),
        "gyroscope_random_walk": _num(noise.gyroscope_random_walk),
        "model": "calibrated",
        "rostopic": topic or "/imu0",
        "time_offset": 0.0,
        "update_rate": _num(noise.update_rate),
    }
    return dump_yaml({"imu0": block}, "# Kalibr IMU noise model (continuous-time densities); written by vifuse simulate\n")


def kalibr_camchain_yaml(calib: CameraCalibration, topic: str | None = None) -> str:
    """Kalibr camchain text with one camera (``cam0``)."""
    block: dict[str, Any] = {
        "T_cam_imu": _mat(calib.T_cam_imu),
        "cam_overlaps": [],
        "camera_model": calib.camera_model,
        "distortion_coeffs": [_num(c) for c in calib.distortion],
        "distortion_model": calib.distortion_model,
        "intrinsics": [_num(c) for c in calib.intrinsics],
        "resolution": [int(calib.resolution[0]), int(calib.resolution[1])],
        "rostopic": topic or "/cam0/image_raw",
        "timeshift_cam_imu": _num(calib.timeshift_cam_imu),
    }
    return dump_yaml({"cam0": block}, "# Kalibr camchain (T_cam_imu = T_C_B; t_imu = t_cam + timeshift_cam_imu); "
                                      "written by vifuse simulate\n")


_EUROC_DISTORTION = {"radtan": "radial-tangential", "equidistant": "equidistant", "none": "none"}


def _euroc_matrix(m: np.ndarray) -> dict[str, Any]:
    return {"cols": 4, "rows": 4, "data": [_num(x) for x in np.asarray(m, dtype=float).ravel()]}


def euroc_camera_sensor_yaml(calib: CameraCalibration, rate_hz: float) -> str:
    doc = {
        "sensor_type": "camera",
        "comment": "vifuse simulate cam0",
        "T_BS": _euroc_matrix(invert_transform(calib.T_cam_imu)),
        "rate_hz": _num(rate_hz),
        "resolution": [int(calib.resolution[0]), int(calib.resolution[1])],
        "camera_model": calib.camera_model,
        "intrinsics": [_num(c) for c in calib.intrinsics],
        "distortion_model": _EUROC_DISTORTION[calib.distortion_model],
        "distortion_coefficients": [_num(c) for c in calib.distortion],
    }
    return dump_yaml(doc, "# General sensor definitions.\n")


def euroc_imu_sensor_yaml(noise: ImuNoise) -> str:
    doc = {
        "sensor_type": "imu",
        "comment": "vifuse simulate imu0",
        "T_BS": _euroc_matrix(np.eye(4)),
        "rate_hz": _num(noise.update_rate),
        "gyroscope_noise_density": _num(noise.gyroscope_noise_density),
        "gyroscope_random_walk": _num(noise.gyroscope_random_walk),
        "accelerometer_noise_density": _num(noise.accelerometer_noise_density),
        "accelerometer_random_walk": _num(noise.accelerometer_random_walk),
    }
    return dump_yaml(doc, "# General sensor definitions.\n")


def euroc_pose_sensor_yaml(t_b_m: np.ndarray, kind: str) -> str:
    doc = {"sensor_type": kind, "comment": f"vifuse simulate {kind}", "T_BS": _euroc_matrix(t_b_m)}
    return dump_yaml(doc, "# General sensor definitions.\n")


def rig_yaml(agents: list[dict[str, Any]], gravity: float, clock: str,
             landmarks_w: np.ndarray | None, bearings: str | None = None) -> str:
    """The vifuse rig file. ``agents`` items: name, source, imu (dict), camera (dict or None),
    tags (K,3), tag_diameter, mocap (dict with T_B_M as an array)."""
    doc: dict[str, Any] = {"vifuse_rig": 1, "gravity": _num(gravity), "clock": clock, "agents": {}}
    for a in agents:
        entry: dict[str, Any] = {"source": a["source"], "imu": a["imu"]}
        if a.get("camera"):
            entry["camera"] = a["camera"]
        entry["tags"] = _mat(a["tags"]) if len(a["tags"]) else []
        entry["tag_diameter"] = _num(a["tag_diameter"])
        if a.get("mocap"):
            mocap = dict(a["mocap"])
            mocap["T_B_M"] = _mat(mocap["T_B_M"])
            entry["mocap"] = mocap
        doc["agents"][a["name"]] = entry
    doc["bearings"] = bearings
    if landmarks_w is not None and len(landmarks_w):
        doc["landmarks"] = _mat(landmarks_w)
    header = ("# vifuse rig written by `vifuse simulate` (paths relative to this file).\n"
              "# The first agent observes the second. Landmarks are the static red tags (truth).\n")
    return dump_yaml(doc, header)
