"""Red-tag segmentation: redness mask, connected components, shape checks, sub-pixel centroids.

Images are **BGR** (OpenCV's order). Redness is ``R - max(G, B)`` (saturating, 8-bit): it is high
only for hues near red on either side of the hue wrap-around (0/360 deg), so no two-band HSV
test is needed for the mask; each candidate component is then checked for its median hue
(within ``max_hue_deg`` of red, both sides of 0), saturation and brightness floors.

Centroids are lens-aware: each pixel of the blob is placed at its exact undistorted normalized
position (a per-camera lookup table) and weighted by ``redness - weight_floor`` times its area
there, so a disc's centroid is its centre's projection even where the lens curves across the blob
(the plain pixel centroid is off by up to ~0.2 px for 25 px tags at the corners of a strong lens).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vifuse_cli.detect.camera import CameraModel


@dataclass(frozen=True)
class SegmentParams:
    """Thresholds of the red-tag segmentation (8-bit scale).

    min_redness: mask threshold on ``R - max(G, B)``. min_value: brightness floor (max channel).
    min_saturation: ``(max - min) / max`` floor (median over the blob). max_hue_deg: median hue
    within this many degrees of red. weight_floor: redness subtracted for the centroid weights.
    min_area / max_diameter_px: component size limits. min_axis_ratio: second-moment minor/major
    axis ratio (a disc is 1). max_radius_sigma: the farthest pixel centre of a disc lies 2
    sigma (second-moment) from its centroid; allowance ``+ 1 px``. fill range: area / bbox area
    (a disc is pi/4). Shape is measured on the half-peak region (fill from 40 px of area,
    the radius check from 20 px). max_c4(_small): four-fold symmetry ``|C4|`` of the redness-weighted
    blob, for blobs >= 12 px (8-12 px); measured on JPEG 90 renders: discs 8-12 px p95 0.17, >= 12 px
    max 0.13; boxes 8 px >= 0.31, >= 10 px >= 0.42. Below 8 px boxes and discs look alike and only
    pairing and tracking tell them apart.
    """

    min_redness: int = 45
    min_value: int = 70
    min_saturation: float = 0.45
    max_hue_deg: float = 20.0
    weight_floor: float = 10.0
    min_area: int = 5
    max_diameter_px: float = 200.0
    min_axis_ratio: float = 0.7
    max_radius_sigma: float = 2.0
    fill_min: float = 0.55
    fill_max: float = 0.95
    max_c4_small: float = 0.3
    max_c4: float = 0.25


@dataclass
class Blob:
    """One red component that passed the colour and shape checks."""

    u: float  # lens-aware centroid, distorted pixels
    v: float
    xn: np.ndarray  # (2,) centroid in undistorted normalized coordinates
    diameter_px: float  # equivalent diameter from the weighted second moments (4 sigma for a disc)
    area: int  # mask pixels
    cov_px: np.ndarray  # (2, 2) centroid covariance (px^2)
    bbox: tuple[int, int, int, int]  # x, y, w, h in the full image


@dataclass
class Rejection:
    """A red component that failed a check (kept for the row status and overlays)."""

    u: float
    v: float
    reason: str  # colour | shape | size


class LensMap:
    """Per-camera lookup tables: undistorted normalized coordinates and pixel area of every pixel."""

    def __init__(self, cam: CameraModel):
        self.cam = cam
        xn = cam.undistort(cam.pixel_grid())
        self.xn = xn
        self.area = 1.0 / np.abs(np.linalg.det(cam.pixel_jacobian(xn)))


def redness(img_bgr: np.ndarray) -> np.ndarray:
    """``R - max(G, B)`` saturating at 0 (uint8)."""
    b, g, r = cv2.split(img_bgr)
    return cv2.subtract(r, cv2.max(g, b))


def find_blobs(
    img_bgr: np.ndarray,
    lens: LensMap,
    params: SegmentParams,
    roi: tuple[int, int, int, int] | None = None,
    noise_floor_px: float = 0.05,
) -> tuple[list[Blob], list[Rejection]]:
    """Red, round blobs in ``img_bgr`` (optionally only inside ``roi = (x0, y0, x1, y1)``).

    Returns the accepted blobs and the rejected red components with their reason.
    """
    h_img, w_img = img_bgr.shape[:2]
    if roi is None:
        x0, y0, x1, y1 = 0, 0, w_img, h_img
    else:
        x0, y0 = max(int(roi[0]), 0), max(int(roi[1]), 0)
        x1, y1 = min(int(roi[2]), w_img), min(int(roi[3]), h_img)
        if x1 - x0 < 3 or y1 - y0 < 3:
            return [], []
    sub = img_bgr[y0:y1, x0:x1]
    red = redness(sub)
    _, mask = cv2.threshold(red, params.min_redness - 1, 255, cv2.THRESH_BINARY)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return [], []
    areas = stats[1:, cv2.CC_STAT_AREA]
    candidates = np.nonzero(areas >= params.min_area)[0] + 1
    blobs: list[Blob] = []
    rejections: list[Rejection] = []
    for lab in candidates:
        bx, by, bw, bh, area = (int(s) for s in stats[lab])
        if max(bw, bh) > params.max_diameter_px * 1.2:
            rejections.append(Rejection(x0 + bx + bw / 2, y0 + by + bh / 2, "size"))
            continue
        result = _check_component(sub, red, labels, lab, (bx, by, bw, bh, area), params)
        if isinstance(result, str):
            rejections.append(Rejection(x0 + bx + bw / 2, y0 + by + bh / 2, result))
            continue
        blob = _centroid(sub, red, labels, lab, (bx, by, bw, bh), x0, y0, lens, params, noise_floor_px)
        if blob is None:
            rejections.append(Rejection(x0 + bx + bw / 2, y0 + by + bh / 2, "shape"))
            continue
        blob.area = area
        blobs.append(blob)
    return blobs, rejections


def _check_component(
    sub: np.ndarray,
    red: np.ndarray,
    labels: np.ndarray,
    lab: int,
    stat: tuple[int, int, int, int, int],
    params: SegmentParams,
) -> str | None:
    """Colour (mean hue, saturation, value of the component) and shape checks; None if tag-like."""
    bx, by, bw, bh, area = stat
    bx0, by0, bw0, bh0 = bx, by, bw, bh
    own = (labels[by : by + bh, bx : bx + bw] == lab).astype(np.uint8)
    b, g, r, _ = cv2.mean(sub[by : by + bh, bx : bx + bw], mask=own)
    mx, mn = max(r, g, b), min(r, g, b)
    if mx < params.min_value or (mx - mn) / max(mx, 1.0) < params.min_saturation or r < mx:
        return "colour"
    # hue of a red-dominant colour: 60 (G - B) / (R - min) deg, negative below 0 (wrap-around)
    if abs(60.0 * (g - b) / max(r - mn, 1.0)) > params.max_hue_deg:
        return "colour"
    # shape at half the peak redness: the anti-aliased / blurred edge makes the low-threshold mask of
    # a small disc square-ish, its half-maximum region follows the disc's outline
    red_roi = red[by : by + bh, bx : bx + bw]
    peak = float(np.percentile(red_roi[own > 0], 90)) if area >= 10 else float(red_roi.max())
    half = ((red_roi >= 0.5 * peak) & (own > 0)).astype(np.uint8)
    m = cv2.moments(half, binaryImage=True)
    area_full = area
    area = int(m["m00"])
    if area < 3:
        return "shape"
    _, _, bw, bh = cv2.boundingRect(half)
    own = half
    cxx, cyy, cxy = m["mu20"] / area + 1 / 12, m["mu02"] / area + 1 / 12, m["mu11"] / area
    tr, det = cxx + cyy, cxx * cyy - cxy * cxy
    disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
    l1, l2 = tr / 2 + disc, max(tr / 2 - disc, 1e-9)
    if math.sqrt(l2 / l1) < params.min_axis_ratio:
        return "shape"
    del area_full
    if area >= 40 and not (params.fill_min <= area / float(bw * bh) <= params.fill_max):
        return "shape"
    if area >= 20:
        ys, xs = np.nonzero(own)
        dx, dy = xs - m["m10"] / area, ys - m["m01"] / area
        maha2 = (cyy * dx * dx - 2 * cxy * dx * dy + cxx * dy * dy) / det
        if math.sqrt(float(maha2.max())) > params.max_radius_sigma + 1.0 / (l1 * l2) ** 0.25:
            return "shape"
    diameter = 2.0 * math.sqrt(area / math.pi)
    if diameter >= 8.0:
        # four-fold symmetry (boxes): |sum w z^4| / (sum w |z|^2)^2 with soft weights, z = x + iy
        w = np.clip(red_roi.astype(np.float32) / max(peak, 1.0), 0.0, 1.0)
        w[
            (w < 0.25)
            | (
                (labels[by0 : by0 + bh0, bx0 : bx0 + bw0] != lab)
                & (labels[by0 : by0 + bh0, bx0 : bx0 + bw0] != 0)
            )
        ] = 0
        ys, xs = np.nonzero(w)
        ww = w[ys, xs]
        wt = float(ww.sum())
        zx, zy = xs - float((ww * xs).sum()) / wt, ys - float((ww * ys).sum()) / wt
        r2 = zx * zx + zy * zy
        re4 = zx**4 - 6 * zx * zx * zy * zy + zy**4
        im4 = 4 * zx * zy * (zx * zx - zy * zy)
        c4 = math.hypot(float((ww * re4).sum()), float((ww * im4).sum())) * wt / float((ww * r2).sum()) ** 2
        if c4 > (params.max_c4_small if diameter < 12.0 else params.max_c4):
            return "shape"
    return None


_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
_KERNEL3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))


def _centroid(
    sub: np.ndarray,
    red: np.ndarray,
    labels: np.ndarray,
    lab: int,
    bbox: tuple[int, int, int, int],
    x0: int,
    y0: int,
    lens: LensMap,
    params: SegmentParams,
    noise_floor_px: float,
) -> Blob | None:
    """Coverage-weighted, lens-aware centroid of one component.

    Each pixel's weight is its estimated tag coverage ``c = <p - B, T - B> / |T - B|^2`` (two-colour
    model), with ``T`` the tag colour (mean of the component's interior) and ``B`` the local
    background: the mean colour of a ring 1-3 px outside the blob in the same direction (angular
    bins, so that a clutter edge passing behind the tag is followed). ``c`` is linear in the pixel
    values, so blur that is symmetric, such as JPEG's chroma subsampling, moves no mass and keeps the
    centroid; a thresholded redness weight does not (measured: twice the error on JPEG frames).
    The support is the component dilated by one pixel (the anti-aliased and blurred edge).
    """
    bx, by, bw, bh = bbox
    pad = 4
    ax0, ay0 = max(bx - pad, 0), max(by - pad, 0)
    ax1, ay1 = min(bx + bw + pad, red.shape[1]), min(by + bh + pad, red.shape[0])
    lab_roi = labels[ay0:ay1, ax0:ax1]
    own = (lab_roi == lab).astype(np.uint8)
    free = (lab_roi == 0) | (lab_roi == lab)  # not another component
    support = (cv2.dilate(own, _KERNEL3) > 0) & free
    ring = (cv2.dilate(support.astype(np.uint8), _KERNEL) > 0) & ~support & free
    ring_n = int(np.count_nonzero(ring))
    if ring_n < 4:
        return None
    pix = sub[ay0:ay1, ax0:ax1].astype(np.float32)
    hh, ww = own.shape
    # tag colour: mean of the interior (or of the reddest half of a small blob)
    interior = cv2.erode(own, _KERNEL3)
    if cv2.countNonZero(interior) < 3:
        r_roi = red[ay0:ay1, ax0:ax1]
        thr = float(np.median(r_roi[own > 0]))
        interior = ((own > 0) & (r_roi >= thr)).astype(np.uint8)
    tag = np.array(cv2.mean(pix, mask=interior)[:3], np.float32)
    # background per direction from the blob centre
    ys, xs = np.nonzero(ring)
    m = cv2.moments(own, binaryImage=True)
    cu, cv_ = m["m10"] / max(m["m00"], 1.0), m["m01"] / max(m["m00"], 1.0)
    n_bins = int(min(max(ring_n // 6, 1), 16))
    vv, uu = np.mgrid[0:hh, 0:ww].astype(np.float32)
    ang = np.arctan2(vv - cv_, uu - cu)
    bins = np.minimum(((ang + np.pi) * (n_bins / (2 * np.pi))).astype(np.int64), n_bins - 1)
    rb = bins[ys, xs]
    ring_pix = pix[ys, xs]
    counts = np.bincount(rb, minlength=n_bins).astype(np.float32)
    sums = np.stack([np.bincount(rb, weights=ring_pix[:, c], minlength=n_bins) for c in range(3)], axis=-1)
    mean_all = ring_pix.mean(axis=0)
    bin_colour = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], mean_all).astype(
        np.float32
    )
    back = bin_colour[bins]
    delta = tag - back
    norm2 = np.maximum(np.einsum("ijk,ijk->ij", delta, delta), 100.0)
    cover = np.einsum("ijk,ijk->ij", pix - back, delta) / norm2
    w = np.where(support, np.clip(cover, -0.3, 1.3), 0.0).astype(np.float64)
    gy0, gx0 = y0 + ay0, x0 + ax0  # full-image offsets
    xn = lens.xn[gy0 : gy0 + hh, gx0 : gx0 + ww]
    wa = w * lens.area[gy0 : gy0 + hh, gx0 : gx0 + ww]
    total = float(wa.sum())
    wsum = float(w.sum())
    if total <= 0 or wsum <= 0:
        return None
    cn = np.array([float((wa * xn[..., 0]).sum()), float((wa * xn[..., 1]).sum())]) / total
    uv = lens.cam.project_normalized(cn)
    # pixel-space moments (size and the centroid covariance)
    pu, pv = float((w * uu).sum()) / wsum, float((w * vv).sum()) / wsum
    du, dv = uu - pu, vv - pv
    wp = np.maximum(w, 0.0)
    wps = float(wp.sum())
    sxx, syy, sxy = (
        float((wp * du * du).sum()) / wps,
        float((wp * dv * dv).sum()) / wps,
        float((wp * du * dv).sum()) / wps,
    )
    diameter = 4.0 * math.sqrt(math.sqrt(max(sxx * syy - sxy * sxy, 1e-12)))
    # centroid covariance: d c / d w_i = (x_i - c) / W, weight noise from the pixel noise in the ring
    sigma_w = _ring_noise(pix, ring, delta, norm2)
    dus, dvs = du[support], dv[support]
    cov = (
        sigma_w**2
        * np.array(
            [
                [float((dus * dus).sum()), float((dus * dvs).sum())],
                [float((dus * dvs).sum()), float((dvs * dvs).sum())],
            ]
        )
        / wsum**2
    )
    cov += np.eye(2) * noise_floor_px**2
    return Blob(float(uv[0]), float(uv[1]), cn, diameter, 0, cov, (x0 + bx, y0 + by, bw, bh))


def _ring_noise(pix: np.ndarray, ring: np.ndarray, delta: np.ndarray, norm2: np.ndarray) -> float:
    """Noise of the coverage weights: spread of horizontal differences in the ring, along the
    tag-background colour axis (mean absolute deviation; floor 0.3 DN for 8-bit quantization)."""
    pair = ring[:, 1:] & ring[:, :-1]
    if np.count_nonzero(pair) < 6:
        dn = 2.0
    else:
        axis = delta / np.sqrt(norm2)[..., None]
        proj = np.einsum("ijk,ijk->ij", pix, axis)
        d = (proj[:, 1:] - proj[:, :-1])[pair]
        dn = 1.2533 * float(np.mean(np.abs(d - d.mean()))) / math.sqrt(2.0)
    dn = max(dn, 0.3)
    return dn / math.sqrt(float(np.median(norm2)))
