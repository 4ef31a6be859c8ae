"""Kalibr calibration files for test rigs (imu.yaml and camchain.yaml, as Kalibr writes them)."""

from __future__ import annotations


def kalibr_imu_yaml(rate_hz: float = 200.0) -> str:
    """A Kalibr imu.yaml (EuRoC-like ADIS noise figures) at ``rate_hz``."""
    return f"""imu0:
  accelerometer_noise_density: 2.0e-3
  accelerometer_random_walk: 3.0e-3
  gyroscope_noise_density: 1.7e-4
  gyroscope_random_walk: 2.0e-5
  rostopic: /imu
  update_rate: {rate_hz}
"""


def kalibr_camchain_yaml(distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
                         timeshift_s: float = 0.0) -> str:
    """A one-camera Kalibr camchain: 640x480 pinhole-radtan, f = 450 px, camera looking along the body x
    axis 5 cm ahead of the IMU."""
    return f"""cam0:
  camera_model: pinhole
  intrinsics: [450.0, 450.0, 320.0, 240.0]
  distortion_model: radtan
  distortion_coeffs: [{', '.join(repr(float(c)) for c in distortion)}]
  resolution: [640, 480]
  T_cam_imu:
  - [0.0, -1.0, 0.0, 0.0]
  - [0.0, 0.0, -1.0, 0.0]
  - [1.0, 0.0, 0.0, -0.05]
  - [0.0, 0.0, 0.0, 1.0]
  timeshift_cam_imu: {timeshift_s!r}
"""
