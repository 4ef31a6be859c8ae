"""Detector units: colour and shape checks, pairing, landmark tracks, bearings, tracking modes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vifuse_cli.detect.bearings import midpoint_ray, tag_rays
from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.detect.detector import FrameDetector
from vifuse_cli.detect.landmarks import LandmarkTracker
from vifuse_cli.detect.pairing import PairParams, TargetGeometry, pair_candidates
from vifuse_cli.detect.segment import LensMap, SegmentParams, find_blobs, redness
from vifuse_cli.detect.synthetic import TAGS_B, default_calibration
from vifuse_cli.geometry import so3_exp
from vifuse_cli.io.rig import CameraCalibration

CAM = CameraModel.from_calibration(default_calibration())


@pytest.fixture(scope="module")
def lens() -> LensMap:
    return LensMap(CAM)


def _disc_image(discs, background=(120, 130, 125), shape=(480, 640)):
    img = np.zeros(shape + (3,), np.uint8)
    img[:] = background
    for u, v, r, colour in discs:
        cv2.circle(img, (int(u * 16), int(v * 16)), int(r * 16), colour, -1, cv2.LINE_AA, shift=4)
    return img


def _hsv_bgr(h_deg: float, s: float, v: float) -> tuple[int, int, int]:
    pix = cv2.cvtColor(
        np.uint8([[[int(round((h_deg % 360) / 2)), int(s * 255), int(v * 255)]]]), cv2.COLOR_HSV2BGR
    )
    return tuple(int(x) for x in pix[0, 0])


def test_red_on_both_sides_of_the_hue_wrap_is_found_and_other_colours_are_not(lens):
    discs = [
        (100, 100, 8, _hsv_bgr(-8, 0.85, 0.85)),  # magenta side of red (B > G)
        (200, 100, 8, _hsv_bgr(8, 0.85, 0.85)),  # orange side of red (G > B)
        (300, 100, 8, (215, 35, 40)),  # "red" written in RGB order: blue in BGR
        (400, 100, 8, _hsv_bgr(35, 0.85, 0.9)),  # orange
        (500, 100, 8, _hsv_bgr(0, 0.85, 0.2)),  # dark red (below the brightness floor)
        (100, 300, 8, _hsv_bgr(0, 0.3, 0.9)),  # pale pink (below the saturation floor)
        (300, 300, 8, _hsv_bgr(0, 0.85, 0.85)),  # red
    ]
    blobs, _ = find_blobs(_disc_image(discs), lens, SegmentParams())
    found = sorted((round(b.u), round(b.v)) for b in blobs)
    assert found == [(100, 100), (200, 100), (300, 300)]


def test_shape_checks_reject_boxes_and_bars_but_keep_discs(lens):
    red = (35, 35, 215)
    img = _disc_image([(100, 100, 9, red), (400, 300, 3, red)])
    cv2.rectangle(img, (200, 90), (218, 108), red, -1)  # square box
    cv2.rectangle(img, (300, 95), (340, 105), red, -1)  # bar
    rot = cv2.boxPoints(((500, 100), (20, 20), 30)).astype(np.int32)  # tilted square
    cv2.fillPoly(img, [rot], red)
    blobs, rejected = find_blobs(img, lens, SegmentParams())
    assert sorted((round(b.u), round(b.v)) for b in blobs) == [(100, 100), (400, 300)]
    assert sorted(r.reason for r in rejected) == ["shape", "shape", "shape"]


def test_centroid_is_sub_pixel_and_lens_aware(lens):
    rng = np.random.default_rng(0)
    # discs drawn in undistorted coordinates would need the renderer; here: small discs where the lens
    # is locally flat, at random sub-pixel positions, anti-aliased by OpenCV (16x sub-pixel)
    errs = []
    for _ in range(20):
        u, v = rng.uniform(150, 490), rng.uniform(150, 330)
        img = _disc_image([(u, v, rng.uniform(3, 8), (35, 35, 215))])
        blobs, _ = find_blobs(img, lens, SegmentParams())
        assert len(blobs) == 1
        errs.append(np.hypot(blobs[0].u - u, blobs[0].v - v))
    # OpenCV's anti-aliasing is not exact coverage: ~0.05 px
    assert np.median(errs) < 0.08


def test_roi_search_only_sees_inside(lens):
    img = _disc_image([(100, 100, 6, (35, 35, 215)), (300, 200, 6, (35, 35, 215))])
    blobs, _ = find_blobs(img, lens, SegmentParams(), roi=(250, 150, 350, 250))
    assert [(round(b.u), round(b.v)) for b in blobs] == [(300, 200)]


def _blob_at(lens, u, v, d):
    img = _disc_image([(u, v, d / 2, (35, 35, 215))])
    blobs, _ = find_blobs(img, lens, SegmentParams())
    assert len(blobs) == 1
    return blobs[0]


def test_pairing_respects_the_tag_geometry(lens):
    geom = TargetGeometry("bravo", TAGS_B, 0.04)  # spacing 0.2 m, diameter 0.04 m: s / D = 5
    a = _blob_at(lens, 300, 240, 10)
    near = _blob_at(lens, 340, 240, 10)  # 4 diameters apart: possible
    far = _blob_at(lens, 380, 240, 10)  # 8 diameters apart: impossible
    small = _blob_at(lens, 330, 240, 4)  # 2.5x smaller at ~2 m range: impossible depth ratio
    f = CAM.fu
    assert len(pair_candidates([a, near], geom, f, PairParams())) == 1
    assert pair_candidates([a, far], geom, f, PairParams()) == []
    assert pair_candidates([a, small], geom, f, PairParams()) == []


def test_landmark_tracks_keep_ids_and_report_lost():
    tracker = LandmarkTracker(max_missed=2, min_hits=1)

    def cand(u, v):
        return {"u": u, "v": v, "diameter_px": 6.0}

    out0 = tracker.step(0, [cand(100, 100), cand(300, 200)])
    assert [i for i, _ in out0] == [0, 1]
    # the camera pans: both move 5 px per frame; a new landmark appears
    out1 = tracker.step(33_000_000, [cand(305, 200), cand(105, 100), cand(500, 50)])
    assert [(i, c["u"]) for i, c in out1] == [(0, 105), (1, 305), (2, 500)]
    out2 = tracker.step(66_000_000, [cand(110, 100)])  # 1 and 2 missed
    assert [(i, c is None) for i, c in out2] == [(0, False), (1, True), (2, True)]
    out3 = tracker.step(99_000_000, [cand(115, 100)])
    assert [(i, c is None) for i, c in out3] == [(0, False), (1, True), (2, True)]
    out4 = tracker.step(132_000_000, [cand(120, 100)])  # 1 and 2 end after their third miss
    assert [(i, c is None) for i, c in out4] == [(0, False)]
    out5 = tracker.step(165_000_000, [cand(125, 100), cand(330, 200)])  # ids are not reused
    assert [i for i, c in out5 if c is not None] == [0, 3]


def test_bearings_are_exact_rays_in_the_body_frame():
    t_c_b = np.eye(4)
    t_c_b[:3, :3] = so3_exp(np.array([0.2, -1.1, 0.4]))
    t_c_b[:3, 3] = [0.02, -0.03, 0.05]
    calib = CameraCalibration(
        (450.0, 452.0, 320.0, 240.0), "radtan", (-0.2, 0.05, 0.001, -0.0005), (640, 480), T_cam_imu=t_c_b
    )
    cam = CameraModel.from_calibration(calib)
    p_b = np.array([[2.0, 0.3, -0.2], [2.1, 0.1, -0.1]])
    r_c_b, t = t_c_b[:3, :3], t_c_b[:3, 3]
    p_c = p_b @ r_c_b.T + t
    uv, _ = cam.project(p_c)
    xn = cam.undistort(uv)
    rays, sigma, cov = tag_rays(cam, xn, uv, np.broadcast_to(np.eye(2) * 0.25, (2, 2, 2)))
    origin = calib.camera_centre_b
    expected = (p_b - origin) / np.linalg.norm(p_b - origin, axis=1, keepdims=True)
    assert np.max(np.abs(rays - expected)) < 1e-12
    b, s_mid = midpoint_ray(rays, cov)
    m = expected.sum(axis=0)
    assert np.max(np.abs(b - m / np.linalg.norm(m))) < 1e-12
    # 0.5 px per axis at f = 450 near the centre: ~1.1e-3 rad per tag, ~1/sqrt(2) of it for the midpoint
    assert 0.9e-3 < sigma.mean() < 1.3e-3
    assert abs(s_mid / (sigma.mean() / np.sqrt(2)) - 1) < 0.05


def test_tracking_then_full_frame_fallback_and_status_rows(lens):
    geom = TargetGeometry("bravo", TAGS_B, 0.04)
    det = FrameDetector(CAM, [geom], lens=lens)
    red = (35, 35, 215)
    t = 0
    modes = []
    for k in range(5):  # the pair drifts right
        img = _disc_image([(300 + 3 * k, 240, 5, red), (345 + 3 * k, 240, 5, red)])
        res = det.process(img, t)
        modes.append((res.targets[0].status, res.targets[0].mode))
        t += 33_333_333
    assert modes[0] == ("ok", "full") and all(m == ("ok", "tracking") for m in modes[1:])
    # jump across the image: the region misses, the full frame finds it
    res = det.process(_disc_image([(100, 100, 5, red), (145, 100, 5, red)]), t)
    assert (res.targets[0].status, res.targets[0].mode) == ("ok", "full")
    t += 33_333_333
    # one tag hidden: single_tag near the prediction
    res = det.process(_disc_image([(100, 100, 5, red)]), t)
    assert res.targets[0].status == "rejected:single_tag" and len(res.targets[0].blobs) == 1
    t += 33_333_333
    # only a red box: rejected by shape; nothing at all: lost
    img = _disc_image([])
    cv2.rectangle(img, (400, 300), (440, 330), red, -1)
    assert det.process(img, t).targets[0].status == "rejected:shape"
    for _ in range(8):
        t += 33_333_333
        assert det.process(_disc_image([]), t).targets[0].status == "lost"


def test_out_of_view_when_the_prediction_leaves_the_image(lens):
    geom = TargetGeometry("bravo", TAGS_B, 0.04)
    det = FrameDetector(CAM, [geom], lens=lens)
    red = (35, 35, 215)
    t = 0
    for k in range(4):  # moving left fast, 30 px per frame
        det.process(_disc_image([(110 - 30 * k, 240, 5, red), (155 - 30 * k, 240, 5, red)]), t)
        t += 33_333_333
    # predicted at u ~ -10 and 35 -> still partly inside; next frame both outside
    statuses = []
    for _ in range(3):
        statuses.append(det.process(_disc_image([]), t).targets[0].status)
        t += 33_333_333
    assert "out_of_view" in statuses


def test_touching_tags_are_split_and_measured_separately(lens):
    # a drone seen nearly end-on: two tags of 11 and 10 px with a 1 px gap of partly red pixels
    # between them form one red component
    red = (35, 35, 215)
    img = _disc_image([(300.3, 200.2, 5.5, red), (311.6, 203.1, 5.0, red)])
    assert cv2.connectedComponents((redness(img) >= SegmentParams().min_redness).astype(np.uint8))[0] == 2
    blobs, rejected = find_blobs(img, lens, SegmentParams())
    got = sorted((b.u, b.v) for b in blobs)
    assert len(got) == 2, rejected
    assert np.hypot(got[0][0] - 300.3, got[0][1] - 200.2) < 0.3
    assert np.hypot(got[1][0] - 311.6, got[1][1] - 203.1) < 0.3
    # a bar of uniform redness does not split into two "tags"
    bar = _disc_image([])
    cv2.rectangle(bar, (300, 195), (330, 204), red, -1)
    assert find_blobs(bar, lens, SegmentParams())[0] == []


def test_pair_does_not_slide_onto_a_static_blob_when_a_tag_is_hidden(lens):
    """Track continuity: a red blob that was a separate object in the previous frames (a static
    landmark) is not taken as the target's hidden tag, although the pair would pass the geometry."""
    red = (35, 35, 215)
    det = FrameDetector(CAM, [TargetGeometry("bravo", TAGS_B, 0.04)], lens=lens)
    landmark = (345.0, 262.0, 5.0, red)
    statuses = []
    for k in range(6):
        tags = [(300.0 + k, 240.0, 5.0, red), (340.0 + k, 240.0, 5.0, red)]
        if k == 5:
            tags = tags[:1]  # the right tag is hidden
        res = det.process(_disc_image(tags + [landmark]), 1_000_000_000 + k * 33_333_333)
        tr = res.targets[0]
        statuses.append(tr.status)
        if tr.status == "ok":
            assert sorted(round(b.u) for b in tr.blobs) == [300 + k, 340 + k]
    assert statuses[:5] == ["ok"] * 5
    assert statuses[5] in ("rejected:single_tag", "rejected:no_pair")
    # the same last frame seen fresh (no history) pairs the visible tag with the landmark:
    # the geometry alone allows it, only the track's continuity rules it out
    det.reset()
    fresh = det.process(_disc_image([(305.0, 240.0, 5.0, red), landmark]), 2_000_000_000)
    assert fresh.targets[0].status == "ok"


def test_landmark_frames_search_the_full_frame_only_every_nth_frame(lens, monkeypatch):
    """Landmarks on: between the full-frame searches (every ``landmark_full_every``-th frame) only the
    regions around the previous frame's blobs and the tracked target are searched; every landmark
    stays a candidate in every frame, and one that comes into view is picked up at the next full
    search."""
    import vifuse_cli.detect.detector as detector_module

    red = (35, 35, 215)
    searches: list[bool] = []  # per find_blobs call: the full frame?
    real = detector_module.find_blobs

    def spy(img, lens_map, params, roi=None, **kw):
        searches.append(roi is None)
        return real(img, lens_map, params, roi=roi, **kw)

    monkeypatch.setattr(detector_module, "find_blobs", spy)
    det = FrameDetector(CAM, [TargetGeometry("bravo", TAGS_B, 0.04)], landmarks=True, lens=lens, landmark_full_every=5)
    static = [(120.0, 100.0, 6.0, red), (520.0, 380.0, 7.0, red)]
    newcomer = (500.0, 90.0, 6.0, red)  # in view from frame 2 on
    full_frames, found_newcomer = [], []
    for k in range(11):
        tags = [(300.0 + 2 * k, 240.0, 5.0, red), (340.0 + 2 * k, 240.0, 5.0, red)]
        discs = tags + static + ([newcomer] if k >= 2 else [])
        searches.clear()
        res = det.process(_disc_image(discs), 1_000_000_000 + k * 33_333_333)
        assert res.targets[0].status == "ok"
        full_frames.append(any(searches))
        uv = [(round(c["u"]), round(c["v"])) for c in res.landmarks]
        assert (120, 100) in uv and (520, 380) in uv, (k, uv)
        found_newcomer.append((500, 90) in uv)
    assert [k for k, f in enumerate(full_frames) if f] == [0, 5, 10]
    assert found_newcomer == [False] * 5 + [True] * 6  # first full search after it came into view


def test_jpeg_chroma_step_is_the_mean_of_the_chroma_table():
    """Against the JPEG standard's chroma table (ITU T.81 Annex K) scaled as libjpeg does for a
    quality setting; bytes that are not a JPEG give None."""
    from vifuse_cli.detect.segment import jpeg_chroma_step

    annex_k_chroma = np.full((8, 8), 99.0)
    annex_k_chroma[:4, :4] = [[17, 18, 24, 47], [18, 21, 26, 66], [24, 26, 56, 99], [47, 66, 99, 99]]
    img = np.random.default_rng(0).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    for quality in (30, 50, 80, 90, 95):
        scale = 5000 // quality if quality < 50 else 200 - 2 * quality  # libjpeg: integer arithmetic
        expected = np.clip(np.floor((annex_k_chroma * scale + 50) / 100), 1, 255).mean()
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert jpeg_chroma_step(buf.tobytes()) == pytest.approx(expected, abs=1e-12), quality
    ok, png = cv2.imencode(".png", img)
    assert jpeg_chroma_step(png.tobytes()) is None


def test_a_miss_explained_by_red_at_the_prediction_searches_the_full_frame_every_4th_frame(lens, monkeypatch):
    """Re-acquisition: the two tags seen end-on merge into one blob at the prediction; the tracking
    region explains the miss, so the full frame is searched only every 4th consecutive miss, and
    the track survives until the tags separate again (found in the tracking region)."""
    import vifuse_cli.detect.detector as detector_module

    red = (35, 35, 215)
    searches: list[bool] = []
    real = detector_module.find_blobs

    def spy(img, lens_map, params, roi=None, **kw):
        searches.append(roi is None)
        return real(img, lens_map, params, roi=roi, **kw)

    monkeypatch.setattr(detector_module, "find_blobs", spy)
    det = FrameDetector(CAM, [TargetGeometry("bravo", TAGS_B, 0.04)], lens=lens)
    full, modes, statuses = [], [], []
    for k in range(12):
        if 3 <= k < 10:  # end-on: one round blob where the pair's midpoint is
            discs = [(320.0, 240.0, 6.0, red)]
        else:
            discs = [(300.0, 240.0, 5.0, red), (340.0, 240.0, 5.0, red)]
        searches.clear()
        tr = det.process(_disc_image(discs), 1_000_000_000 + k * 33_333_333).targets[0]
        full.append(any(searches))
        modes.append(tr.mode)
        statuses.append(tr.status)
    assert statuses[:3] == ["ok"] * 3 and statuses[10:] == ["ok"] * 2
    assert all(s.startswith("rejected:") for s in statuses[3:10]), statuses
    # frame 0: nothing tracked yet; misses 1-7 are frames 3-9: the 4th (frame 6) searches the full frame
    assert [k for k, f in enumerate(full) if f] == [0, 6], full
    assert modes[10:] == ["tracking"] * 2


def test_a_large_region_of_any_width_finds_its_blobs(lens):
    """Regions above 160 x 160 px are searched coarse to fine by cells of 8 x 8 px; a region whose
    size is not a multiple of 8 used to be resized by a fractional factor, its cells drifted off
    their pixels, and a blob 100 px into a 211 px wide region was lost."""
    img = _disc_image([(320.0, 240.0, 6.0, (35, 35, 215))])
    for roi in [(215, 155, 426, 326), (217, 150, 421, 331), (216, 152, 424, 328)]:
        blobs, _ = find_blobs(img, lens, SegmentParams(), roi=roi)
        assert len(blobs) == 1 and np.hypot(blobs[0].u - 320.0, blobs[0].v - 240.0) < 0.1, roi
