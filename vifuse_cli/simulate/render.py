"""Camera frame renderer for the simulator: a room, the other drones, their red tags, landmarks.

API (stable; the simulator calls it once per frame)::

    image_bgr, truths = render_frame(calibration, T_W_C, drones, landmarks_w, landmark_diameter,
                                     rng, options)

- ``calibration``: :class:`vifuse_cli.io.rig.CameraCalibration` of the observing camera
  (pinhole + radtan / equidistant / none; resolution gives the image size).
- ``T_W_C``: (4, 4) pose of the camera optical frame C in the world W (``T_W_B @ inv(T_cam_imu)``).
- ``drones``: list of dicts, one per *other* drone in the scene:
  ``{"name": str (optional, default "drone<i>"), "T_W_B": (4, 4), "tags_b": (K, 3) tag centres in B (m),
  "tag_diameter": float (m), "body_size": float (m, side of the square central body, drawn dark;
  default 0.10)}``.
- ``landmarks_w``: (L, 3) static red tags in W, or None; ``landmark_diameter`` (m).
- ``rng``: numpy Generator for the per-frame randomness (sensor noise, blur direction, in-view
  distractors). The room (walls, clutter, static distractors) depends only on ``options.room_seed``.
- ``options``: :class:`RenderOptions`.

Returns the raw ``(H, W, 3)`` uint8 **BGR** image (JPEG encoding is the caller's:
``cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, q])``) and one :class:`TagTruth` per tag
(every drone tag and every landmark, visible or not).

Geometry of a tag. Tags are red balls of diameter D. Each is drawn as a disc of diameter D in the
plane through its centre parallel to the image plane: under a pinhole camera its image is an exact
circle of radius ``D/2 / Z`` (normalized units) centred exactly on the projection of the ball's centre.
A true sphere's silhouette is an ellipse whose centre lies off the projected centre by about
``f tan(theta) (D/2 / d)^2`` (0.13 px for a 4 cm ball at 1 m and 30 deg off-axis, f = 450), which a
centroid-based detector would inherit; the fronto-parallel disc keeps the truth well defined. The
lens distortion is then applied exactly per pixel (each pixel is undistorted through the camera
model). The blob's centroid taken in undistorted coordinates (each pixel at its undistorted position,
weighted by its area there) equals the truth projection to < 0.02 px (8-bit rounding; see
``tests/test_render.py``). The plain *pixel* centroid differs from it by the lens' curvature across
the blob, a real optical effect that grows with the blob size squared: measured maxima < 0.02 px
for tags under 8 px and ~0.16 px for 25 px tags in the corners of a k1 = -0.28 radtan lens at
f = 450 (0.23 px with an f = 300 equidistant lens); the detector's centroids are lens-aware.

Anti-aliasing: 4x4 supersampling of each pixel with the local (linearized) lens mapping.
Occlusion: painter's algorithm by depth (objects: drone bodies, arms, tags, landmarks, distractors);
a tag is ``fully_visible`` only if it is in front of the camera, entirely inside the image and no
nearer object covers any of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.io.rig import CameraCalibration

SUPERSAMPLE = 4
MIN_DEPTH = 0.05  # m: objects nearer than this to the camera plane are not drawn


@dataclass(frozen=True)
class RenderOptions:
    """What the scene looks like besides the tags.

    Attributes
    ----------
    room_seed : int
        Seed of the room's appearance (wall colours, clutter, static distractors).
    room_min, room_max : tuple
        Room box corners in W (m); the camera should be inside.
    background : str
        ``"room"`` (textured walls, floor, ceiling and clutter) or ``"flat"`` (uniform grey).
    distractors : int
        Number of static red boxes placed in the room (on the walls, like a red box on a shelf).
    distractors_in_view : int
        Number of red boxes placed in front of the camera in every frame (random from ``rng``),
        at 1.5-4 m, to test rejection; they are not static in W.
    noise_sigma : float
        Gaussian sensor noise (DN, per channel, 8-bit scale).
    motion_blur : bool
        Convolve the frame with a centred linear kernel (centre of mass preserved).
    blur_length_px : float
        Blur kernel length (px).
    blur_angle_deg : float or None
        Blur direction; None draws it from ``rng``.
    tag_color_bgr, body_color_bgr, distractor_color_bgr : tuple
        Colours (B, G, R).
    brightness : float
        Gain on the whole frame before the sensor noise (0.4: dark room, 1.8: over-exposed with
        clipped channels); 1 leaves the frame unchanged.
    tag_hue_shift_deg : float
        Added to the tags' hue (HSV, degrees): + toward orange, - toward magenta (other tag paints or
        white balance); 0 leaves the colour unchanged.
    specular : float
        Radius, as a fraction of the tag's radius, of a saturated white highlight drawn on each tag
        (centre 0.35 radius up-left of the tag centre, a glossy ball under a ceiling light); 0 = none.
    """

    room_seed: int = 0
    room_min: tuple[float, float, float] = (-3.0, -3.0, 0.0)
    room_max: tuple[float, float, float] = (3.0, 3.0, 3.0)
    background: str = "room"
    distractors: int = 0
    distractors_in_view: int = 0
    noise_sigma: float = 2.0
    motion_blur: bool = False
    blur_length_px: float = 5.0
    blur_angle_deg: float | None = None
    tag_color_bgr: tuple[int, int, int] = (40, 35, 215)
    body_color_bgr: tuple[int, int, int] = (48, 46, 44)
    distractor_color_bgr: tuple[int, int, int] = (30, 30, 200)
    brightness: float = 1.0
    tag_hue_shift_deg: float = 0.0
    specular: float = 0.0


def hue_shifted_bgr(color_bgr: tuple[int, int, int], shift_deg: float) -> tuple[int, int, int]:
    """``color_bgr`` with its HSV hue turned by ``shift_deg`` (saturation and value kept)."""
    hsv = cv2.cvtColor(np.uint8([[color_bgr]]), cv2.COLOR_BGR2HSV).astype(float)[0, 0]
    hsv[0] = (hsv[0] + shift_deg / 2.0) % 180.0  # OpenCV hue is degrees / 2
    pix = cv2.cvtColor(np.uint8([[np.round(hsv)]]), cv2.COLOR_HSV2BGR)[0, 0]
    return int(pix[0]), int(pix[1]), int(pix[2])


@dataclass(frozen=True)
class TagTruth:
    """Exact image truth of one tag.

    ``owner`` is the drone name or ``"landmark"``; ``index`` the tag index in ``tags_b`` (or the
    landmark row). ``u, v``: projection of the tag centre in distorted pixels (NaN if behind).
    ``diameter_px``: apparent diameter (local lens scale at the centre). ``in_front``: centre at
    depth > MIN_DEPTH. ``in_image``: the whole disc inside the image. ``occluded``: some of it is
    covered by a nearer object. ``fully_visible = in_front and in_image and not occluded``.
    """

    owner: str
    index: int
    u: float
    v: float
    diameter_px: float
    depth: float
    in_front: bool
    in_image: bool
    occluded: bool
    fully_visible: bool
    position_c: tuple[float, float, float] = field(default=(np.nan, np.nan, np.nan))


# --------------------------------------------------------------------------------------------- caches
def _calib_key(c: CameraCalibration) -> tuple:
    return (tuple(c.intrinsics), c.distortion_model, tuple(c.distortion), tuple(c.resolution))


@lru_cache(maxsize=8)
def _camera_cache(key: tuple) -> tuple[CameraModel, np.ndarray, np.ndarray]:
    intr, model, dist, res = key
    cam = CameraModel.from_calibration(CameraCalibration(intr, model, dist, res))
    xn = cam.undistort(cam.pixel_grid())  # (H, W, 2) undistorted normalized coords of pixel centres
    # half-resolution rays for the background
    h2, w2 = (res[1] + 1) // 2, (res[0] + 1) // 2
    u, v = np.meshgrid(np.arange(w2) * 2.0 + 0.5, np.arange(h2) * 2.0 + 0.5)
    rays = cam.pixel_to_ray_c(np.stack([u, v], axis=-1)).astype(np.float32)
    return cam, xn, rays


def _muted_color(rng: np.random.Generator) -> tuple[int, int, int]:
    """A clutter colour that is not tag red: low saturation, or a hue away from red."""
    if rng.random() < 0.5:
        hsv = (rng.uniform(0, 180), rng.uniform(0, 70), rng.uniform(60, 230))
    else:  # coloured, hue 30..320 deg (OpenCV 15..160), includes orange/brown wood and yellows
        hsv = (rng.uniform(15, 160), rng.uniform(70, 220), rng.uniform(60, 230))
    pix = cv2.cvtColor(np.uint8([[hsv]]), cv2.COLOR_HSV2BGR)[0, 0]
    return int(pix[0]), int(pix[1]), int(pix[2])


TEXELS_PER_M = 80


@lru_cache(maxsize=4)
def _room_textures(seed: int, room_min: tuple, room_max: tuple) -> tuple[np.ndarray, list[tuple]]:
    """Six face textures stacked in one atlas; returns (atlas (F, Hmax, Wmax, 3), face specs)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(room_min, float), np.array(room_max, float)
    ext = hi - lo
    faces = []  # (axis, side, u_axis, v_axis)
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for side in (0, 1):
            faces.append((axis, side, others[0], others[1]))
    sizes = [(int(np.ceil(ext[f[3]] * TEXELS_PER_M)), int(np.ceil(ext[f[2]] * TEXELS_PER_M))) for f in faces]
    hmax, wmax = max(s[0] for s in sizes), max(s[1] for s in sizes)
    atlas = np.zeros((6, hmax, wmax, 3), np.uint8)
    for i, (axis, _side, _ua, _va) in enumerate(faces):
        h, w = sizes[i]
        tex = np.empty((h, w, 3), np.uint8)
        tex[:] = _muted_color(rng)
        if axis == 2:  # floor / ceiling: tiles
            tile = int(0.5 * TEXELS_PER_M)
            c2 = np.array(_muted_color(rng), np.uint8)
            yy, xx = np.mgrid[0:h, 0:w]
            tex[((yy // tile + xx // tile) % 2) == 1] = c2
        for _ in range(int(rng.integers(12, 30))):  # clutter: posters, shelves, boxes, cables
            cw, ch = rng.uniform(0.05, 1.2, 2) * TEXELS_PER_M
            x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
            cv2.rectangle(tex, (int(x0), int(y0)), (int(x0 + cw), int(y0 + ch)), _muted_color(rng), -1)
        for _ in range(int(rng.integers(3, 8))):
            p0 = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
            p1 = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
            cv2.line(tex, p0, p1, _muted_color(rng), int(rng.integers(1, 4)))
        tex = cv2.GaussianBlur(tex, (3, 3), 0.8)
        atlas[i, :h, :w] = tex
    return atlas, faces


def _render_room(
    cam: CameraModel, rays_c: np.ndarray, T_W_C: np.ndarray, options: RenderOptions
) -> np.ndarray:
    atlas, faces = _room_textures(options.room_seed, tuple(options.room_min), tuple(options.room_max))
    lo, hi = np.array(options.room_min, np.float32), np.array(options.room_max, np.float32)
    centre = T_W_C[:3, 3].astype(np.float32)
    d = rays_c @ T_W_C[:3, :3].T.astype(np.float32)  # (h, w, 3) in W
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t_far = np.maximum((lo - centre) * inv, (hi - centre) * inv)  # exit distance per axis
    t_far = np.where(np.isfinite(t_far), t_far, np.inf)
    axis = np.argmin(t_far, axis=-1)
    t = np.take_along_axis(t_far, axis[..., None], -1)[..., 0]
    hit = centre + d * t[..., None]
    side = (d[np.arange(d.shape[0])[:, None], np.arange(d.shape[1])[None, :], axis] > 0).astype(np.int64)
    face = axis * 2 + side
    ua = np.array([f[2] for f in faces])[face]
    va = np.array([f[3] for f in faces])[face]
    hu = np.take_along_axis(hit, ua[..., None], -1)[..., 0] - lo[ua]
    hv = np.take_along_axis(hit, va[..., None], -1)[..., 0] - lo[va]
    ti = np.clip((hv * TEXELS_PER_M).astype(np.int64), 0, atlas.shape[1] - 1)
    tj = np.clip((hu * TEXELS_PER_M).astype(np.int64), 0, atlas.shape[2] - 1)
    small = atlas[face, ti, tj]
    return cv2.resize(small, (cam.width, cam.height), interpolation=cv2.INTER_LINEAR)


# --------------------------------------------------------------------------------------------- drawing
def _blend(img: np.ndarray, x0: int, y0: int, cover: np.ndarray, color: np.ndarray) -> None:
    h, w = cover.shape
    roi = img[y0 : y0 + h, x0 : x0 + w]
    roi += cover[..., None] * (color - roi)


def _disc_cover(
    cam: CameraModel, xn_grid: np.ndarray, centre_n: np.ndarray, radius_n: float, uv: np.ndarray
) -> tuple[int, int, np.ndarray, float]:
    """Coverage of a disc (normalized centre, radius) in a pixel ROI: (x0, y0, cover, diameter_px)."""
    jac = cam.pixel_jacobian(centre_n[None])[0]  # d uv / d xn
    scale = float(np.sqrt(abs(np.linalg.det(jac))))
    r_px = radius_n * float(np.linalg.norm(jac, 2))
    half = int(np.ceil(r_px + 2))
    x0, y0 = int(np.floor(uv[0])) - half, int(np.floor(uv[1])) - half
    x1, y1 = int(np.floor(uv[0])) + half + 2, int(np.floor(uv[1])) + half + 2
    x0c, y0c = max(x0, 0), max(y0, 0)
    x1c, y1c = min(x1, cam.width), min(y1, cam.height)
    if x1c <= x0c or y1c <= y0c:
        return 0, 0, np.zeros((0, 0), np.float32), 2 * radius_n * scale
    xn = xn_grid[y0c:y1c, x0c:x1c]  # exact undistorted pixel centres
    jinv = np.linalg.inv(jac)
    offs = (np.arange(SUPERSAMPLE) + 0.5) / SUPERSAMPLE - 0.5
    du, dv = np.meshgrid(offs, offs)
    sub = np.stack([du.ravel(), dv.ravel()], axis=-1) @ jinv.T  # (S*S, 2) normalized offsets
    pts = xn[:, :, None, :] + sub[None, None]
    dist = np.linalg.norm(pts - centre_n, axis=-1) - radius_n
    # linear ramp across one sub-sample for smooth coverage
    ramp = np.clip(0.5 - dist * scale * SUPERSAMPLE, 0.0, 1.0)
    return x0c, y0c, ramp.mean(axis=-1).astype(np.float32), 2 * radius_n * scale


def _polygon_cover(
    cam: CameraModel, corners_c: np.ndarray, samples: int = 6
) -> tuple[int, int, np.ndarray] | None:
    """Anti-aliased coverage of a convex 3D polygon (corners in C, in order) drawn through the lens."""
    if np.any(corners_c[:, 2] < MIN_DEPTH):
        return None
    n = len(corners_c)
    edge_pts = []
    for i in range(n):
        a, b = corners_c[i], corners_c[(i + 1) % n]
        s = np.linspace(0, 1, samples, endpoint=False)[:, None]
        edge_pts.append(a + s * (b - a))
    uv, _ = cam.project(np.concatenate(edge_pts))
    return _fill_uv(cam, uv)


def _fill_uv(cam: CameraModel, uv: np.ndarray, convex: bool = False) -> tuple[int, int, np.ndarray] | None:
    if convex:
        uv = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(float)
    x0, y0 = int(np.floor(uv[:, 0].min())) - 2, int(np.floor(uv[:, 1].min())) - 2
    x1, y1 = int(np.ceil(uv[:, 0].max())) + 3, int(np.ceil(uv[:, 1].max())) + 3
    x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, cam.width), min(y1, cam.height)
    if x1c <= x0c or y1c <= y0c:
        return None
    mask = np.zeros((y1c - y0c, x1c - x0c), np.uint8)
    shift = 4
    pts = np.round((uv - [x0c, y0c]) * (1 << shift)).astype(np.int32)
    cv2.fillPoly(mask, [pts], 255, lineType=cv2.LINE_AA, shift=shift)
    return x0c, y0c, mask.astype(np.float32) / 255.0


def _box_corners(centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return centre + signs * half


@dataclass
class _Obj:
    depth: float
    kind: str  # 'tag' | 'solid' | 'highlight' (on a tag: does not occlude it)
    color: np.ndarray
    cover: tuple[int, int, np.ndarray] | None
    truth_index: int = -1


def _drone_objects(
    cam: CameraModel,
    T_C_W: np.ndarray,
    drone: dict,
    name: str,
    xn_grid: np.ndarray,
    color_tag: np.ndarray,
    color_body: np.ndarray,
    truths: list,
    objs: list,
    specular: float = 0.0,
) -> None:
    t_w_b = np.asarray(drone["T_W_B"], float)
    t_c_b = T_C_W @ t_w_b
    r, t = t_c_b[:3, :3], t_c_b[:3, 3]
    tags_b = np.asarray(drone.get("tags_b", np.zeros((0, 3))), float).reshape(-1, 3)
    body = float(drone.get("body_size", 0.10))
    # central body box and one thin arm per tag (drawn as the convex hull of their projected corners)
    # parts: (corners in B, depth key: None = own mean depth, k = just behind tag k)
    parts: list[tuple[np.ndarray, int | None]] = [
        (_box_corners(np.zeros(3), np.array([body / 2, body / 2, min(body * 0.08, 0.008)])), None)
    ]
    for k, s in enumerate(tags_b):
        length = np.linalg.norm(s[:2])
        if length < 1e-6:
            continue
        direction = np.array([s[0], s[1], 0.0]) / length
        perp = np.array([-direction[1], direction[0], 0.0])
        # a thin arm from the body to below the ball; it is drawn just behind its own ball
        a = np.zeros(3)
        b = np.array([s[0], s[1], 0.0]) * max(1.0 - 0.75 * float(drone["tag_diameter"]) / length, 0.0)
        w = 0.006
        corners = np.array([a + perp * w, b + perp * w, b - perp * w, a - perp * w])
        parts.append((np.concatenate([corners + [0, 0, w], corners - [0, 0, w]]), k))
    tag_depth = (tags_b @ r.T + t)[:, 2] if len(tags_b) else np.zeros(0)
    for corners_b, behind in parts:
        pc = corners_b @ r.T + t
        if np.any(pc[:, 2] < MIN_DEPTH):
            continue
        uv, _ = cam.project(pc)
        depth = float(pc[:, 2].mean()) if behind is None else float(tag_depth[behind]) + 1e-6
        objs.append(_Obj(depth, "solid", color_body, _fill_uv(cam, uv, convex=True)))
    for k, s in enumerate(tags_b):
        _tag_object(cam, s @ r.T + t, float(drone["tag_diameter"]), name, k, xn_grid, color_tag, truths, objs,
                    specular)


def _tag_object(
    cam: CameraModel,
    p_c: np.ndarray,
    diameter: float,
    owner: str,
    index: int,
    xn_grid: np.ndarray,
    color: np.ndarray,
    truths: list,
    objs: list,
    specular: float = 0.0,
) -> None:
    depth = float(p_c[2])
    if depth < MIN_DEPTH:
        truths.append(
            TagTruth(owner, index, np.nan, np.nan, 0.0, depth, False, False, False, False, tuple(p_c))
        )
        return
    uv, _ = cam.project(p_c)
    centre_n = p_c[:2] / depth
    radius_n = diameter / 2 / depth
    x0, y0, cover, diam_px = _disc_cover(cam, xn_grid, centre_n, radius_n, uv)
    r_px = diam_px / 2
    in_image = bool(
        uv[0] - r_px >= 0
        and uv[1] - r_px >= 0
        and uv[0] + r_px <= cam.width - 1
        and uv[1] + r_px <= cam.height - 1
    )
    truths.append(
        TagTruth(
            owner,
            index,
            float(uv[0]),
            float(uv[1]),
            diam_px,
            depth,
            True,
            in_image,
            False,
            in_image,
            tuple(p_c),
        )
    )
    objs.append(_Obj(depth, "tag", color, (x0, y0, cover) if cover.size else None, len(truths) - 1))
    if specular > 0 and cover.size:
        spot_n = centre_n + np.array([-0.35, -0.35]) / np.sqrt(2.0) * radius_n
        spot_uv, _ = cam.project(np.array([spot_n[0] * depth, spot_n[1] * depth, depth]))
        hx, hy, hcover, _ = _disc_cover(cam, xn_grid, spot_n, specular * radius_n, spot_uv)
        if hcover.size:
            objs.append(_Obj(depth - 1e-6, "highlight", np.array([255.0, 255.0, 255.0], np.float32),
                             (hx, hy, hcover)))


def _distractor_boxes(options: RenderOptions) -> list[tuple[np.ndarray, np.ndarray]]:
    """Static red boxes on the walls: (centre_w, 4 corners of the visible face in W)."""
    rng = np.random.default_rng(options.room_seed + 7919)
    lo, hi = np.array(options.room_min), np.array(options.room_max)
    out = []
    for _ in range(options.distractors):
        axis = int(rng.integers(0, 2))
        side = int(rng.integers(0, 2))
        w, h = rng.uniform(0.08, 0.4), rng.uniform(0.08, 0.4)
        c = rng.uniform(lo + 0.5, hi - 0.5)
        c[2] = rng.uniform(0.3, min(2.2, hi[2] - 0.3))
        c[axis] = (hi if side else lo)[axis] + (-0.01 if side else 0.01)
        other = 1 - axis
        e1 = np.zeros(3)
        e1[other] = w / 2
        e2 = np.array([0, 0, h / 2])
        out.append((c, np.array([c - e1 - e2, c + e1 - e2, c + e1 + e2, c - e1 + e2])))
    return out


def _in_view_distractors(cam: CameraModel, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Red rectangles in C placed in view: corners (4, 3)."""
    out = []
    for _ in range(n):
        depth = rng.uniform(1.5, 4.0)
        u, v = rng.uniform(0.1, 0.9) * cam.width, rng.uniform(0.1, 0.9) * cam.height
        xn = cam.undistort(np.array([u, v]))
        c = np.array([xn[0] * depth, xn[1] * depth, depth])
        w = rng.uniform(0.06, 0.35)
        h = w * rng.uniform(1.0, 3.0) if rng.random() < 0.7 else w
        if rng.random() < 0.5:
            w, h = h, w
        ang = rng.uniform(0, np.pi)
        e1 = np.array([np.cos(ang), np.sin(ang), 0.0]) * w / 2
        e2 = np.array([-np.sin(ang), np.cos(ang), 0.0]) * h / 2
        tilt = rng.uniform(-0.6, 0.6)  # rotate the board about its e1 axis
        e2 = e2 * np.cos(tilt) + np.array([0, 0, np.linalg.norm(e2)]) * np.sin(tilt)
        out.append(np.array([c - e1 - e2, c + e1 - e2, c + e1 + e2, c - e1 + e2]))
    return out


# --------------------------------------------------------------------------------------------- main
def render_frame(
    calibration: CameraCalibration,
    T_W_C: np.ndarray,
    drones: list[dict],
    landmarks_w: np.ndarray | None,
    landmark_diameter: float,
    rng: np.random.Generator,
    options: RenderOptions | None = None,
) -> tuple[np.ndarray, list[TagTruth]]:
    """Render one frame; see the module docstring for the contract."""
    options = options or RenderOptions()
    cam, xn_grid, rays_c = _camera_cache(_calib_key(calibration))
    T_W_C = np.asarray(T_W_C, float)
    T_C_W = np.linalg.inv(T_W_C)
    if options.background == "room":
        base = _render_room(cam, rays_c, T_W_C, options)
    elif options.background == "flat":
        base = np.full((cam.height, cam.width, 3), 128, np.uint8)
    else:
        raise ValueError(f"unknown background {options.background!r} (expected room or flat)")
    img = base.astype(np.float32)

    truths: list[TagTruth] = []
    objs: list[_Obj] = []
    tag_bgr = options.tag_color_bgr
    if options.tag_hue_shift_deg != 0:
        tag_bgr = hue_shifted_bgr(tag_bgr, options.tag_hue_shift_deg)
    tag_color = np.array(tag_bgr, np.float32)
    body_color = np.array(options.body_color_bgr, np.float32)
    red = np.array(options.distractor_color_bgr, np.float32)
    for i, drone in enumerate(drones):
        _drone_objects(
            cam,
            T_C_W,
            drone,
            str(drone.get("name", f"drone{i}")),
            xn_grid,
            tag_color,
            body_color,
            truths,
            objs,
            options.specular,
        )
    if landmarks_w is not None:
        lw = np.asarray(landmarks_w, float).reshape(-1, 3)
        for k, p in enumerate(lw):
            _tag_object(
                cam,
                T_C_W[:3, :3] @ p + T_C_W[:3, 3],
                landmark_diameter,
                "landmark",
                k,
                xn_grid,
                tag_color,
                truths,
                objs,
                options.specular,
            )
    for _c, corners_w in _distractor_boxes(options):
        pc = corners_w @ T_C_W[:3, :3].T + T_C_W[:3, 3]
        cov = _polygon_cover(cam, pc)
        if cov is not None:
            objs.append(_Obj(float(pc[:, 2].mean()), "solid", red, cov))
    for pc in _in_view_distractors(cam, rng, options.distractors_in_view):
        cov = _polygon_cover(cam, pc)
        if cov is not None:
            objs.append(_Obj(float(pc[:, 2].mean()), "solid", red, cov))

    # painter's algorithm, far to near; a nearer object overlapping a tag occludes it
    objs.sort(key=lambda o: -o.depth)
    drawn_tags: list[_Obj] = []
    for obj in objs:
        if obj.cover is None:
            continue
        x0, y0, cover = obj.cover
        for tag in (drawn_tags if obj.kind != "highlight" else ()):
            tx0, ty0, tcov = tag.cover  # type: ignore[misc]
            ix0, iy0 = max(x0, tx0), max(y0, ty0)
            ix1 = min(x0 + cover.shape[1], tx0 + tcov.shape[1])
            iy1 = min(y0 + cover.shape[0], ty0 + tcov.shape[0])
            if ix1 > ix0 and iy1 > iy0:
                a = cover[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0]
                b = tcov[iy0 - ty0 : iy1 - ty0, ix0 - tx0 : ix1 - tx0]
                if float(np.sum(a * b)) > 1e-3:
                    t = truths[tag.truth_index]
                    truths[tag.truth_index] = TagTruth(
                        t.owner,
                        t.index,
                        t.u,
                        t.v,
                        t.diameter_px,
                        t.depth,
                        t.in_front,
                        t.in_image,
                        True,
                        False,
                        t.position_c,
                    )
        _blend(img, x0, y0, cover, obj.color)
        if obj.kind == "tag":
            drawn_tags.append(obj)

    if options.motion_blur and options.blur_length_px > 1:
        img = cv2.filter2D(
            img,
            -1,
            _blur_kernel(options.blur_length_px, options.blur_angle_deg, rng),
            borderType=cv2.BORDER_REFLECT,
        )
    if options.brightness != 1.0:
        img *= np.float32(options.brightness)
    if options.noise_sigma > 0:
        img += rng.normal(0.0, options.noise_sigma, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), truths


def _blur_kernel(length: float, angle_deg: float | None, rng: np.random.Generator) -> np.ndarray:
    """Normalized line kernel of ``length`` px, centred (odd size), anti-aliased."""
    angle = np.deg2rad(rng.uniform(0, 180) if angle_deg is None else angle_deg)
    size = int(np.ceil(length)) | 1
    size += 2
    k = np.zeros((size, size), np.float32)
    c = size // 2
    n = 8 * size
    s = np.linspace(-length / 2, length / 2, n)
    xs, ys = c + s * np.cos(angle), c + s * np.sin(angle)
    for x, y in zip(xs, ys, strict=True):  # bilinear splat keeps the centre of mass at (c, c)
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        k[y0, x0] += (1 - fx) * (1 - fy)
        k[y0, x0 + 1] += fx * (1 - fy)
        k[y0 + 1, x0] += (1 - fx) * fy
        k[y0 + 1, x0 + 1] += fx * fy
    return k / k.sum()
