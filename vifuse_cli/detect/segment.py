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

    - min_redness: mask threshold on ``R - max(G, B)``; min_value: brightness floor (max channel);
      min_saturation: ``(max - min) / max`` floor; max_hue_deg: hue within this many degrees of red
      (both sides of 0). Colour is the mean colour of the blob's half-peak core.
    - weight_floor: unused by the coverage centroid (kept for callers that threshold redness).
    - min_area / max_diameter_px: component size limits.
    - min_axis_ratio: minor/major axis ratio of the redness-weighted second moments (a disc is 1;
      0.2 lower for blobs under 6 px, linear up to 8 px, where JPEG's chroma blocks stretch blobs).
    - max_radius_sigma: the farthest pixel of a disc's half-peak region lies 2 sigma (second moment)
      from its centre; allowance ``+ 1 px``. fill_min/fill_max: half-peak area / its bounding box
      (a disc is pi/4), from 40 px of area; the radius check from 20 px.
    - max_c4 / max_c4_small: four-fold symmetry ``|C4|`` of the redness-weighted blob, for blobs of
      12 px and more (8-12 px). Measured on JPEG 90 renders: discs 8-12 px p95 0.17, >= 12 px max 0.13;
      boxes of 8 px >= 0.31, >= 10 px >= 0.42. Below 8 px boxes and discs look alike and only pairing
      and tracking tell them apart.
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


COARSE = 8  # full-frame search: cells of COARSE x COARSE pixels locate the red regions first


def find_blobs(
    img_bgr: np.ndarray,
    lens: LensMap,
    params: SegmentParams,
    roi: tuple[int, int, int, int] | None = None,
    noise_floor_px: float = 0.05,
) -> tuple[list[Blob], list[Rejection]]:
    """Red, round blobs in ``img_bgr`` (optionally only inside ``roi = (x0, y0, x1, y1)``).

    Large regions are searched coarse to fine: the red mask is reduced to cells of 8 x 8 pixels,
    connected groups of red cells give small regions, and the connected components are labelled at
    full resolution only there (a component lies inside its cells' bounding box).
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
    blobs: list[Blob] = []
    rejections: list[Rejection] = []
    h, w = mask.shape
    if h * w <= 160 * 160:
        _search_region(sub, red, mask, (0, 0, w, h), x0, y0, lens, params, noise_floor_px, blobs, rejections)
        return blobs, rejections
    cw, ch = -(-w // COARSE), -(-h // COARSE)
    coarse = cv2.resize(mask, (cw, ch), interpolation=cv2.INTER_AREA)
    n, _, stats, _ = cv2.connectedComponentsWithStats((coarse > 0).astype(np.uint8), connectivity=8)
    for cx, cy, cbw, cbh, _ in stats[1:].tolist():
        inner = (cx * COARSE, cy * COARSE, min((cx + cbw) * COARSE, w), min((cy + cbh) * COARSE, h))
        _search_region(sub, red, mask, inner, x0, y0, lens, params, noise_floor_px, blobs, rejections)
    return blobs, rejections


PAD = 6


def _search_region(sub, red, mask, inner, x0, y0, lens, params, noise_floor_px, blobs, rejections) -> None:
    """Label the components of ``mask`` inside ``inner`` (x0, y0, x1, y1 of ``sub``) and check them."""
    h, w = mask.shape
    ix0, iy0, ix1, iy1 = inner
    rx0, ry0, rx1, ry1 = max(ix0 - PAD, 0), max(iy0 - PAD, 0), min(ix1 + PAD, w), min(iy1 + PAD, h)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask[ry0:ry1, rx0:rx1], connectivity=8)
    if n <= 1:
        return
    rsub, rred = sub[ry0:ry1, rx0:rx1], red[ry0:ry1, rx0:rx1]
    ox, oy = x0 + rx0, y0 + ry0
    for lab, (bx, by, bw, bh, area) in enumerate(stats.tolist()):
        if lab == 0 or area < params.min_area:
            continue
        # only components that belong to this region (the padding holds neighbours' pieces)
        if bx + rx0 < ix0 or by + ry0 < iy0 or bx + bw + rx0 > ix1 or by + bh + ry0 > iy1:
            continue
        if max(bw, bh) > params.max_diameter_px * 1.2:
            rejections.append(Rejection(ox + bx + bw / 2, oy + by + bh / 2, "size"))
            continue
        result = _check_component(rsub, rred, labels, lab, (bx, by, bw, bh, area), params)
        if isinstance(result, str):
            rejections.append(Rejection(ox + bx + bw / 2, oy + by + bh / 2, result))
            continue
        blob = _centroid(rsub, rred, labels, lab, (bx, by, bw, bh), ox, oy, lens, params, noise_floor_px)
        if blob is None:
            rejections.append(Rejection(ox + bx + bw / 2, oy + by + bh / 2, "shape"))
            continue
        blob.area = area
        blobs.append(blob)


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
    own = (labels[by : by + bh, bx : bx + bw] == lab).astype(np.uint8)
    # Shape. Elongation and four-fold symmetry from soft weights (redness / peak), which JPEG's
    # chroma blocks and the anti-aliased edge disturb least; fill and extent on the half-peak region
    # (the low-threshold mask of a small blurred disc is square-ish, its half-maximum region follows
    # the disc's outline).
    red_roi = red[by : by + bh, bx : bx + bw]
    if area >= 10:
        vals = red_roi[own > 0]
        k = int(0.9 * (len(vals) - 1))
        peak = float(np.partition(vals, k)[k])
    else:
        peak = float(red_roi.max())
    # colour of the blob's core (the half-peak region): the edge pixels of a small blob are mostly
    # background and would dilute the mean colour
    core = ((red_roi >= 0.5 * peak) & (own > 0)).astype(np.uint8)
    b, g, r, _ = cv2.mean(sub[by : by + bh, bx : bx + bw], mask=core if core.any() else own)
    mx, mn = max(r, g, b), min(r, g, b)
    if mx < params.min_value or (mx - mn) / max(mx, 1.0) < params.min_saturation or r < mx:
        return "colour"
    # hue of a red-dominant colour: 60 (G - B) / (R - min) deg, negative below 0 (wrap-around)
    if abs(60.0 * (g - b) / max(r - mn, 1.0)) > params.max_hue_deg:
        return "colour"
    lab_roi = labels[by : by + bh, bx : bx + bw]
    w = np.clip(red_roi.astype(np.float32) / max(peak, 1.0), 0.0, 1.0)
    w[(w < 0.25) | ((lab_roi != lab) & (lab_roi != 0))] = 0
    ys, xs = np.nonzero(w)
    ww = w[ys, xs]
    wt = float(ww.sum())
    if wt <= 0:
        return "shape"
    zx, zy = xs - float((ww * xs).sum()) / wt, ys - float((ww * ys).sum()) / wt
    sxx = float((ww * zx * zx).sum()) / wt + 1 / 12
    syy = float((ww * zy * zy).sum()) / wt + 1 / 12
    sxy = float((ww * zx * zy).sum()) / wt
    tr, det = sxx + syy, sxx * syy - sxy * sxy
    disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
    l1, l2 = tr / 2 + disc, max(tr / 2 - disc, 1e-9)
    # JPEG's 2x2 chroma blocks stretch blobs of a few pixels: relax the ratio below 8 px
    size = 4.0 * (l1 * l2) ** 0.25
    min_ratio = params.min_axis_ratio - 0.2 * min(max((8.0 - size) / 2.0, 0.0), 1.0)
    if math.sqrt(l2 / l1) < min_ratio:
        return "shape"
    half = core
    m = cv2.moments(half, binaryImage=True)
    area_h = int(m["m00"])
    if area_h < 3:
        return "shape"
    _, _, hw, hh = cv2.boundingRect(half)
    if area_h >= 40 and not (params.fill_min <= area_h / float(hw * hh) <= params.fill_max):
        return "shape"
    if area_h >= 20:
        cxx, cyy, cxy = m["mu20"] / area_h + 1 / 12, m["mu02"] / area_h + 1 / 12, m["mu11"] / area_h
        hdet = cxx * cyy - cxy * cxy
        hy, hx = np.nonzero(half)
        dx, dy = hx - m["m10"] / area_h, hy - m["m01"] / area_h
        maha2 = (cyy * dx * dx - 2 * cxy * dx * dy + cxx * dy * dy) / hdet
        if math.sqrt(float(maha2.max())) > params.max_radius_sigma + 1.0 / hdet**0.25:
            return "shape"
    diameter = 2.0 * math.sqrt(area_h / math.pi)
    if diameter >= 8.0:
        # four-fold symmetry (boxes): |sum w z^4| / (sum w |z|^2)^2, z = x + iy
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
    Computed on the flat lists of support and ring pixels.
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
    ry, rx = np.nonzero(ring)
    if len(ry) < 4:
        return None
    sy, sx = np.nonzero(support)
    pix_roi = sub[ay0:ay1, ax0:ax1]
    # tag colour: mean of the interior (or of the reddest half of a small blob)
    interior = cv2.erode(own, _KERNEL3)
    if cv2.countNonZero(interior) < 3:
        r_roi = red[ay0:ay1, ax0:ax1]
        vals = r_roi[own > 0]
        thr = np.partition(vals, len(vals) // 2)[len(vals) // 2]
        interior = ((own > 0) & (r_roi >= thr)).astype(np.uint8)
    tag = np.array(cv2.mean(pix_roi, mask=interior)[:3])
    m = cv2.moments(own, binaryImage=True)
    cu, cv_ = m["m10"] / max(m["m00"], 1.0), m["m01"] / max(m["m00"], 1.0)
    # background per direction from the blob centre
    ring_pix = pix_roi[ry, rx].astype(np.float64)
    n_bins = int(min(max(len(ry) // 6, 1), 16))
    scale = n_bins / (2 * np.pi)
    rb = np.minimum(((np.arctan2(ry - cv_, rx - cu) + np.pi) * scale).astype(np.intp), n_bins - 1)
    counts = np.bincount(rb, minlength=n_bins)
    sums = np.empty((n_bins, 3))
    for c in range(3):
        sums[:, c] = np.bincount(rb, weights=ring_pix[:, c], minlength=n_bins)
    mean_all = ring_pix.mean(axis=0)
    bin_colour = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], mean_all)
    sb = np.minimum(((np.arctan2(sy - cv_, sx - cu) + np.pi) * scale).astype(np.intp), n_bins - 1)
    back = bin_colour[sb]
    pix = pix_roi[sy, sx].astype(np.float64)
    delta = tag - back
    norm2 = np.maximum((delta * delta).sum(axis=1), 100.0)
    w = np.clip(((pix - back) * delta).sum(axis=1) / norm2, -0.3, 1.3)
    gy, gx = sy + (y0 + ay0), sx + (x0 + ax0)  # full-image pixel indices
    xn = lens.xn[gy, gx]
    wa = w * lens.area[gy, gx]
    total = float(wa.sum())
    wsum = float(w.sum())
    if total <= 0 or wsum <= 0:
        return None
    cn = (wa @ xn) / total
    uv = lens.cam.project_normalized(cn)
    # pixel-space moments (size and the centroid covariance)
    pu, pv = float(w @ gx) / wsum, float(w @ gy) / wsum
    du, dv = gx - pu, gy - pv
    wp = np.maximum(w, 0.0)
    wps = float(wp.sum())
    sxx, syy, sxy = float(wp @ (du * du)) / wps, float(wp @ (dv * dv)) / wps, float(wp @ (du * dv)) / wps
    diameter = 4.0 * math.sqrt(math.sqrt(max(sxx * syy - sxy * sxy, 1e-12)))
    # centroid covariance: d c / d w_i = (x_i - c) / W; weight noise from the ring's spread about
    # its per-direction background, along the tag-background colour axis
    axis = (tag - mean_all) / max(float(np.linalg.norm(tag - mean_all)), 10.0)
    resid = (ring_pix - bin_colour[rb]) @ axis
    sigma_dn = max(1.2533 * float(np.mean(np.abs(resid))), 0.3)
    sigma_w = sigma_dn / math.sqrt(float(np.median(norm2)))
    cov = (
        sigma_w**2 * np.array([[float(du @ du), float(du @ dv)], [float(du @ dv), float(dv @ dv)]]) / wsum**2
    )
    cov += np.eye(2) * noise_floor_px**2
    return Blob(float(uv[0]), float(uv[1]), cn, diameter, 0, cov, (x0 + bx, y0 + by, bw, bh))
