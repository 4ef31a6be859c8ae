"""Camera models: agreement with OpenCV, exact round trips, Jacobians, rays into B."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.geometry import so3_exp
from vifuse_cli.io.rig import CameraCalibration

RADTAN = CameraCalibration(
    (458.654, 457.296, 367.215, 248.375),
    "radtan",
    (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05),
    (752, 480),
)
RADTAN5 = CameraCalibration(
    (450.0, 452.0, 320.5, 239.5), "radtan", (-0.25, 0.08, 0.001, -0.0005, -0.01), (640, 480)
)
EQUI = CameraCalibration(
    (380.0, 381.0, 321.0, 241.0), "equidistant", (0.02, -0.01, 0.004, -0.001), (640, 480)
)
PLAIN = CameraCalibration((450.0, 450.0, 320.0, 240.0), "none", (), (640, 480))
ALL = {"radtan": RADTAN, "radtan5": RADTAN5, "equidistant": EQUI, "none": PLAIN}


def _image_points(cam: CameraModel, step: int = 8) -> np.ndarray:
    u, v = np.meshgrid(
        np.arange(0, cam.width, step, dtype=float), np.arange(0, cam.height, step, dtype=float)
    )
    uv = np.stack([u.ravel(), v.ravel()], axis=-1)
    w, h = cam.width - 1, cam.height - 1
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], float)
    return np.concatenate([uv, corners])


@pytest.mark.parametrize("name", list(ALL))
def test_round_trip_whole_image(name):
    cam = CameraModel.from_calibration(ALL[name])
    uv = _image_points(cam, 4)
    xn = cam.undistort(uv)
    back = cam.project_normalized(xn)
    assert np.max(np.abs(back - uv)) < 1e-6
    # and through 3D rays at several depths
    rays = cam.pixel_to_ray_c(uv)
    back3, in_front = cam.project(rays * 3.7)
    assert in_front.all()
    assert np.max(np.abs(back3 - uv)) < 1e-6


@pytest.mark.parametrize("name", ["radtan", "radtan5"])
def test_radtan_matches_opencv(name):
    cam = CameraModel.from_calibration(ALL[name])
    k, d = cam.opencv()
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-0.7, 0.7, 500), rng.uniform(-0.5, 0.5, 500), np.ones(500)])
    cv_uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, d)
    ours, _ = cam.project(pts)
    assert np.max(np.abs(cv_uv.reshape(-1, 2) - ours)) < 1e-9
    uv = _image_points(cam, 16)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    cv_xn = cv2.undistortPointsIter(uv.reshape(-1, 1, 2), k, d, None, None, crit).reshape(-1, 2)
    assert np.max(np.abs(cv_xn - cam.undistort(uv))) < 1e-8
    # OpenCV's default (5 iterations) is measurably worse at the corners of this lens
    cv_default = cv2.undistortPoints(uv.reshape(-1, 1, 2), k, d).reshape(-1, 2)
    assert np.max(np.abs(cam.project_normalized(cv_default) - uv)) > 0.05


def test_equidistant_matches_opencv_fisheye():
    cam = CameraModel.from_calibration(EQUI)
    k, d = cam.opencv()
    rng = np.random.default_rng(2)
    pts = np.column_stack(
        [rng.uniform(-1.2, 1.2, 500), rng.uniform(-1.0, 1.0, 500), rng.uniform(0.5, 3, 500)]
    )
    cv_uv, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, d)
    ours, _ = cam.project(pts)
    assert np.max(np.abs(cv_uv.reshape(-1, 2) - ours)) < 1e-8
    uv = _image_points(cam, 16)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    cv_xn = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), k, d, criteria=crit).reshape(-1, 2)
    assert np.max(np.abs(cv_xn - cam.undistort(uv))) < 1e-7


@pytest.mark.parametrize("name", list(ALL))
def test_pixel_jacobian_finite_differences(name):
    cam = CameraModel.from_calibration(ALL[name])
    xn = cam.undistort(_image_points(cam, 64))
    jac = cam.pixel_jacobian(xn)
    h = 1e-6
    for axis in range(2):
        dx = np.zeros(2)
        dx[axis] = h
        num = (cam.project_normalized(xn + dx) - cam.project_normalized(xn - dx)) / (2 * h)
        assert np.max(np.abs(num - jac[..., :, axis])) < 1e-4


def test_angular_sigma_matches_monte_carlo():
    cam = CameraModel.from_calibration(RADTAN)
    rng = np.random.default_rng(3)
    uv0 = np.array([[700.0, 450.0], [367.0, 248.0]])
    sigma_px = 0.5
    cov = np.broadcast_to(np.eye(2) * sigma_px**2, (2, 2, 2))
    predicted = cam.angular_sigma(uv0, cov)
    for i in range(2):
        noisy = uv0[i] + rng.normal(0, sigma_px, (20000, 2))
        rays = cam.pixel_to_ray_c(noisy)
        b0 = cam.pixel_to_ray_c(uv0[i])
        ang = np.arccos(np.clip(rays @ b0, -1, 1))
        measured = np.sqrt(np.mean(ang**2) / 2)  # per-axis rms
        assert abs(measured / predicted[i] - 1) < 0.03
    # at the principal point with no distortion effect, sigma = sigma_px / f
    assert abs(predicted[1] * RADTAN.intrinsics[0] / sigma_px - 1) < 0.01


def test_rays_rotate_into_body_frame():
    t_c_b = np.eye(4)
    t_c_b[:3, :3] = so3_exp(np.array([0.3, -0.2, 1.1]))
    t_c_b[:3, 3] = [0.05, 0.01, -0.02]
    calib = CameraCalibration(PLAIN.intrinsics, "none", (), (640, 480), T_cam_imu=t_c_b)
    cam = CameraModel.from_calibration(calib)
    p_b = np.array([[1.0, 2.0, 0.5], [-0.4, 0.3, 2.0]])
    p_c = p_b @ t_c_b[:3, :3].T + t_c_b[:3, 3]
    uv, ok = cam.project(p_c)
    assert ok.all()
    rays_b = cam.pixel_to_ray_b(uv)
    centre_b = calib.camera_centre_b
    expected = (p_b - centre_b) / np.linalg.norm(p_b - centre_b, axis=1, keepdims=True)
    assert np.max(np.abs(rays_b - expected)) < 1e-12
