"""Detector test fixtures: a dataset folder (rig, Kalibr camchain, frames table) of rendered frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from vifuse_cli.detect.synthetic import TAGS_B, SequenceSpec, SyntheticFrame, default_calibration, generate
from vifuse_cli.io.rig import CameraCalibration
from vifuse_cli.io.store import write_table


def write_camchain(path: Path, calib: CameraCalibration) -> None:
    doc = {
        "cam0": {
            "camera_model": "pinhole",
            "intrinsics": list(calib.intrinsics),
            "distortion_model": calib.distortion_model,
            "distortion_coeffs": list(calib.distortion),
            "resolution": list(calib.resolution),
            "T_cam_imu": np.asarray(calib.T_cam_imu).tolist(),
            "timeshift_cam_imu": calib.timeshift_cam_imu,
        }
    }
    path.write_text(yaml.safe_dump(doc))


def make_dataset(
    out: Path,
    spec: SequenceSpec,
    calib: CameraCalibration | None = None,
    landmarks: list | None = None,
    bearings_csv: bool = False,
    encoding: str = "jpeg",
) -> tuple[Path, list[SyntheticFrame]]:
    """OUT/ with rig.yaml (alpha observes bravo), alpha-camchain.yaml and frames.parquet."""
    calib = calib or default_calibration()
    out.mkdir(parents=True, exist_ok=True)
    (out / "flight").mkdir(exist_ok=True)
    write_camchain(out / "alpha-camchain.yaml", calib)
    rig = {
        "vifuse_rig": 1,
        "agents": {
            "alpha": {
                "source": "flight",
                "imu": {"topic": "/alpha/imu"},
                "camera": {"topic": "/alpha/cam", "camchain": "alpha-camchain.yaml"},
                "tags": TAGS_B.tolist(),
                "tag_diameter": 0.04,
            },
            "bravo": {
                "source": "flight",
                "imu": {"topic": "/bravo/imu"},
                "camera": None,
                "tags": TAGS_B.tolist(),
                "tag_diameter": 0.04,
            },
        },
    }
    if landmarks is not None:
        rig["landmarks"] = [list(map(float, p)) for p in landmarks]
    if bearings_csv:
        (out / "ext.csv").write_text("t_ns,observer,target,bx,by,bz,sigma_rad\n")
        rig["bearings"] = "ext.csv"
    (out / "rig.yaml").write_text(yaml.safe_dump(rig, sort_keys=False))
    frames = list(generate(calib, spec))
    rows = []
    for fr in frames:
        if encoding == "jpeg":
            data = fr.jpeg
        elif encoding == "rgb8":
            data = np.ascontiguousarray(fr.image[..., ::-1]).tobytes()
        else:
            data = fr.image.tobytes()
        rows.append(
            {
                "agent": "alpha",
                "camera": "cam0",
                "t_ns": fr.t_ns,
                "log_t_ns": fr.t_ns,
                "encoding": encoding,
                "width": 640,
                "height": 480,
                "data": data,
            }
        )
    write_table(pd.DataFrame(rows), out, "frames", row_group_rows=32)
    return out, frames
