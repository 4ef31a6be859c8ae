"""Renderer: blob centroids vs truth projections, visibility flags, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.geometry import so3_exp
from vifuse_cli.io.rig import CameraCalibration
from vifuse_cli.simulate.render import RenderOptions, render_frame

RADTAN = CameraCalibration((450.0, 450.0, 320.0, 240.0), "radtan", (-0.28, 0.07, 0.0002, 0.00002), (640, 480))
EQUI = CameraCalibration(
    (300.0, 300.0, 320.0, 240.0), "equidistant", (0.02, -0.01, 0.004, -0.001), (640, 480)
)
CALIBS = {"radtan": RADTAN, "equidistant": EQUI}

# camera at the origin of W looking along +x of W (C: x right, y down, z forward)
R_W_C = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _pose(r: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def _landmarks_in_view(cam_calib: CameraCalibration, rng: np.random.Generator, n: int, diam_range):
    """Landmark centres in W spread over the image, at depths giving diameters in diam_range (px)."""
    fu = cam_calib.intrinsics[0]
    cam = CameraModel.from_calibration(cam_calib)
    uv = np.column_stack([rng.uniform(25, cam.width - 25, n), rng.uniform(25, cam.height - 25, n)])
    rays = cam.pixel_to_ray_c(uv)
    diam_px = rng.uniform(*diam_range, n)
    depth = fu * 0.04 / diam_px  # 4 cm tags
    p_c = rays / rays[:, 2:3] * depth[:, None]
    return p_c @ R_W_C.T, uv


def _centroids(img: np.ndarray, base: np.ndarray, truths, cam=None) -> np.ndarray:
    """Intensity centroid of each blob in the difference image (red channel change).

    With ``cam``, the centroid is taken in undistorted normalized coordinates (each pixel's exact
    undistorted position, weighted by its area there) and projected back to distorted pixels.
    """
    tag = np.array(RenderOptions().tag_color_bgr, float)
    delta = tag - base.astype(float)
    along = np.sum((img.astype(float) - base) * delta, axis=-1)
    diff = np.clip(along / np.maximum(np.sum(delta**2, -1), 1.0), 0.0, 1.0)  # tag coverage per pixel
    if cam is not None:
        xn = cam.undistort(cam.pixel_grid())
        area = 1.0 / np.abs(np.linalg.det(cam.pixel_jacobian(xn)))
    out = []
    for t in truths:
        r = int(np.ceil(t.diameter_px / 2 + 3))
        u0, v0 = int(round(t.u)), int(round(t.v))
        sl = (slice(v0 - r, v0 + r + 1), slice(u0 - r, u0 + r + 1))
        roi = diff[sl]
        if cam is None:
            vv, uu = np.mgrid[sl]
            w = roi.sum()
            out.append([(roi * uu).sum() / w, (roi * vv).sum() / w])
        else:
            w = roi * area[sl]
            cn = (w[..., None] * xn[sl]).sum(axis=(0, 1)) / w.sum()
            out.append(cam.project_normalized(cn))
    return np.array(out)


def _render_field(calib, background, seed, n_frames=3):
    """Frames of many separated landmark tags (4-30 px): (truths, pixel centroids, lens-aware centroids)."""
    cam = CameraModel.from_calibration(calib)
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n_frames):
        landmarks_w, _ = _landmarks_in_view(calib, rng, 60, (4.0, 30.0))
        opts = RenderOptions(background=background, noise_sigma=0.0, room_seed=3)
        t_w_c = _pose(R_W_C, [-0.5, 0.1, 1.4])
        lw = landmarks_w + t_w_c[:3, 3]
        img, truths = render_frame(calib, t_w_c, [], lw, 0.04, np.random.default_rng(0), opts)
        base, _ = render_frame(calib, t_w_c, [], None, 0.04, np.random.default_rng(0), opts)
        keep = []
        for i, t in enumerate(truths):
            sep = min(
                np.hypot(o.u - t.u, o.v - t.v) - (o.diameter_px + t.diameter_px) / 2
                for j, o in enumerate(truths)
                if j != i
            )
            if t.fully_visible and sep > 8:
                keep.append(t)
        rows.append((keep, _centroids(img, base, keep), _centroids(img, base, keep, cam)))
    truths = [t for r in rows for t in r[0]]
    return truths, np.concatenate([r[1] for r in rows]), np.concatenate([r[2] for r in rows])


@pytest.mark.parametrize("name", list(CALIBS))
@pytest.mark.parametrize("background", ["flat", "room"])
def test_blob_centroids_match_truth_projection(name, background):
    truths, pixel_c, lens_c = _render_field(CALIBS[name], background, 11)
    truth_uv = np.array([[t.u, t.v] for t in truths])
    diam = np.array([t.diameter_px for t in truths])
    assert len(truths) > 60
    # the rendering is exact: the blob's centroid taken where the disc is a circle (undistorted
    # coordinates) is its centre's projection, to 8-bit rounding
    lens_err = np.linalg.norm(lens_c - truth_uv, axis=1)
    assert np.max(lens_err) < 0.02, np.max(lens_err)
    # the plain pixel centroid carries the lens' curvature across the blob (a physical effect of
    # distortion, not of rendering; it grows with the blob's size squared). Measured maxima
    # (radtan k1 = -0.28 f = 450 / equidistant f = 300): 4-8 px 0.018 / 0.035 px, 8-12 px 0.04 / 0.09,
    # 12-16 px 0.09 / 0.14, 16-31 px 0.16 / 0.23. The detector takes its centroids in undistorted
    # coordinates for this reason.
    pix_err = np.linalg.norm(pixel_c - truth_uv, axis=1)
    assert np.max(pix_err[diam < 8]) < 0.05, np.max(pix_err[diam < 8])
    assert np.max(pix_err) > 5 * np.max(lens_err)  # the effect is real and the lens-aware centroid removes it


def test_apparent_diameter_matches_coverage_area():
    rng = np.random.default_rng(5)
    landmarks_w, _ = _landmarks_in_view(RADTAN, rng, 20, (6.0, 30.0))
    opts = RenderOptions(background="flat", noise_sigma=0.0)
    img, truths = render_frame(RADTAN, _pose(R_W_C, [0, 0, 0]), [], landmarks_w, 0.04, rng, opts)
    red = img[..., 2].astype(float)
    cover = (red - 128.0) / (215.0 - 128.0)
    for t in truths:
        r = int(np.ceil(t.diameter_px / 2 + 3))
        if (
            min(
                np.hypot(o.u - t.u, o.v - t.v) - (o.diameter_px + t.diameter_px) / 2
                for o in truths
                if o is not t
            )
            < 7
        ):
            continue
        u0, v0 = int(round(t.u)), int(round(t.v))
        area = cover[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1].sum()
        assert abs(2 * np.sqrt(area / np.pi) / t.diameter_px - 1) < 0.03


def test_visibility_flags():
    tags_b = np.array([[0.1, 0.0, 0.03], [-0.1, 0.0, 0.03]])
    t_w_c = _pose(R_W_C, [0, 0, 0])
    opts = RenderOptions(background="flat", noise_sigma=0.0)
    rng = np.random.default_rng(0)

    def drone(p, yaw=0.0):
        return {
            "name": "bravo",
            "T_W_B": _pose(so3_exp(np.array([0, 0, yaw])), p),
            "tags_b": tags_b,
            "tag_diameter": 0.04,
            "body_size": 0.12,
        }

    # in view, side-on: both visible
    _, tr = render_frame(RADTAN, t_w_c, [drone([2.0, 0, 0], yaw=np.pi / 2)], None, 0.04, rng, opts)
    assert [t.fully_visible for t in tr] == [True, True]
    # behind the camera
    _, tr = render_frame(RADTAN, t_w_c, [drone([-2.0, 0, 0])], None, 0.04, rng, opts)
    assert not any(t.in_front or t.fully_visible for t in tr)
    # out of the image to the side (in front, but outside the field of view)
    _, tr = render_frame(RADTAN, t_w_c, [drone([1.0, 3.0, 0])], None, 0.04, rng, opts)
    assert all(t.in_front and not t.in_image and not t.fully_visible for t in tr)
    # end-on, the near tag hides the far one: the far tag is occluded
    _, tr = render_frame(RADTAN, t_w_c, [drone([2.0, 0, -0.03])], None, 0.04, rng, opts)
    far = max(tr, key=lambda t: t.depth)
    near = min(tr, key=lambda t: t.depth)
    assert far.occluded and not far.fully_visible and near.fully_visible


def test_same_seed_same_pixels_and_noise_changes_them():
    tags_b = np.array([[0.1, 0.0, 0.03], [-0.1, 0.0, 0.03]])
    d = [
        {
            "T_W_B": _pose(so3_exp(np.array([0, 0, 1.0])), [2.0, 0.2, 0.1]),
            "tags_b": tags_b,
            "tag_diameter": 0.04,
        }
    ]
    opts = RenderOptions(distractors=5, distractors_in_view=2, noise_sigma=3.0, motion_blur=True)
    t_w_c = _pose(R_W_C, [-1, 0, 1.2])
    a, ta = render_frame(RADTAN, t_w_c, d, np.array([[2.5, 1.0, 1.0]]), 0.05, np.random.default_rng(4), opts)
    b, tb = render_frame(RADTAN, t_w_c, d, np.array([[2.5, 1.0, 1.0]]), 0.05, np.random.default_rng(4), opts)
    c, _ = render_frame(RADTAN, t_w_c, d, np.array([[2.5, 1.0, 1.0]]), 0.05, np.random.default_rng(5), opts)
    assert a.dtype == np.uint8 and a.shape == (480, 640, 3)
    assert np.array_equal(a, b) and ta == tb
    assert not np.array_equal(a, c)


def test_motion_blur_keeps_the_centroid():
    rng = np.random.default_rng(8)
    landmarks_w, _ = _landmarks_in_view(RADTAN, rng, 12, (8.0, 16.0))
    t_w_c = _pose(R_W_C, [0, 0, 0])
    sharp = RenderOptions(background="flat", noise_sigma=0.0)
    blur = RenderOptions(
        background="flat", noise_sigma=0.0, motion_blur=True, blur_length_px=7, blur_angle_deg=30.0
    )
    base, _ = render_frame(RADTAN, t_w_c, [], None, 0.04, rng, sharp)
    img, truths = render_frame(RADTAN, t_w_c, [], landmarks_w, 0.04, rng, blur)
    keep = [t for t in truths if t.fully_visible and 8 < t.u < 632 and 8 < t.v < 472]
    c = _centroids(img, base, keep)
    err = np.linalg.norm(c - np.array([[t.u, t.v] for t in keep]), axis=1)
    assert np.max(err) < 0.1
