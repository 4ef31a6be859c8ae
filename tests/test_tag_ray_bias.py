"""A drone's two detected tag centroids are not pulled toward each other (robustness F14).

The simulator draws each drone as a dark body with a thin dark arm toward each red tag, ending just
short of it: in the image a gap of room 1-2 px wide separates the tag's inner edge from the arm or
body, which lie in the ring (1-3 px outside the blob) where the detector takes the background.
Against that dark ring colour the room-coloured gap pixels read as part tag, and each centroid moved
toward the other tag (``vifuse simulate`` frames: +0.10-0.14 px median, the rays' separation
0.44-0.66 mrad short, ranges 1 % long).

Here: a drone with the simulator's tags and body (``simulate.sensors``), seen from 2-10 deg above
and near broadside as two drones facing each other at about the same height, at three ranges (tag
pairs ~26, 33 and 45 px apart), rendered in the room with 2 DN noise and JPEG 90 as the simulator
records. The signed error of each tag's centroid along the direction to the other tag (px, + toward
it) must have a median within 3 standard errors of zero, the standard error taken from the
detector's own centroid sigma along that direction (calibrated: tests/test_detect_sigma.py),
``1.2533 sigma / sqrt(n)`` for the median of n errors. Before the fix the medians were +0.082,
+0.054, +0.053 px against bounds 0.055, 0.043, 0.029.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.detect.segment import LensMap, SegmentParams, find_blobs, jpeg_chroma_step
from vifuse_cli.detect.synthetic import default_calibration
from vifuse_cli.geometry import so3_exp
from vifuse_cli.simulate.render import RenderOptions, render_frame
from vifuse_cli.simulate.sensors import BODY_SIZE, TAG_DIAMETER, TAGS_B

# camera looking along +x of W (C: x right, y down, z forward), 1.2 m up
R_W_C = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
CAMERA_W = np.array([-2.5, 0.0, 1.2])
FRAMES = 120


def _pose(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def _along_axis_errors(range_m: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per tag: signed centroid error along the direction to the other tag (px, + toward it), the
    detector's centroid sigma along that direction (px), and the true pair separation (px)."""
    calib = default_calibration()
    cam = CameraModel.from_calibration(calib)
    lens = LensMap(cam)
    t_w_c = _pose(R_W_C, CAMERA_W)
    rng = np.random.default_rng(seed)
    along, sigma, sep = [], [], []
    for k in range(FRAMES):
        # seen from 2-10 deg above (two drones flying at about the same height), anywhere across
        # the image; the tag axis (B y) within 9 deg of broadside, either way round (beyond, the
        # body's corner covers the far tag)
        xn = np.array([rng.uniform(-0.45, 0.45), np.tan(np.radians(rng.uniform(2.0, 10.0)))])
        p_w = R_W_C @ (np.array([xn[0], xn[1], 1.0]) * range_m) + CAMERA_W
        yaw = rng.uniform(-0.15, 0.15) + np.pi * rng.integers(0, 2)
        r_w_b = so3_exp(np.array([0.0, 0.0, yaw])) @ so3_exp(np.array([*rng.normal(0.0, 0.05, 2), 0.0]))
        drone = {"name": "bravo", "T_W_B": _pose(r_w_b, p_w), "tags_b": TAGS_B,
                 "tag_diameter": TAG_DIAMETER, "body_size": BODY_SIZE}
        options = RenderOptions(background="room", room_seed=k % 4, noise_sigma=2.0)
        img, truths = render_frame(calib, t_w_c, [drone], None, 0.0, rng, options)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if not all(t.fully_visible for t in truths):
            continue
        blobs, _ = find_blobs(img, lens, SegmentParams(), compression_step_dn=jpeg_chroma_step(buf.tobytes()))
        if not blobs:
            continue
        buv = np.array([[b.u, b.v] for b in blobs])
        txn = np.array([np.asarray(t.position_c[:2]) / t.position_c[2] for t in truths])
        for i, t in enumerate(truths):
            j = int(np.argmin(np.hypot(buv[:, 0] - t.u, buv[:, 1] - t.v)))
            if np.hypot(buv[j, 0] - t.u, buv[j, 1] - t.v) > max(2.0, t.diameter_px / 2):
                continue
            axis_n = txn[1 - i] - txn[i]
            axis_px = cam.pixel_jacobian(txn[i][None])[0] @ axis_n
            axis_px /= np.linalg.norm(axis_px)
            err_px = cam.pixel_jacobian(txn[i][None])[0] @ (blobs[j].xn - txn[i])
            along.append(float(err_px @ axis_px))
            sigma.append(float(np.sqrt(axis_px @ blobs[j].cov_px @ axis_px)))
            sep.append(float(np.hypot(*(np.array([truths[1].u, truths[1].v]) - [truths[0].u, truths[0].v]))))
    return np.array(along), np.array(sigma), np.array(sep)


@pytest.mark.parametrize(("range_m", "seed"), [(3.5, 1), (2.75, 2), (2.0, 3)])
def test_tag_centroids_are_not_pulled_toward_the_other_tag(range_m, seed):
    along, sigma, sep = _along_axis_errors(range_m, seed)
    n = len(along)
    assert n >= 40, n  # enough tags clear of the body for the bound below to mean something
    bound = 3.0 * 1.2533 * float(np.sqrt(np.mean(sigma**2))) / np.sqrt(n)
    median = float(np.median(along))
    assert abs(median) <= bound, (range_m, float(np.median(sep)), n, median, bound)
