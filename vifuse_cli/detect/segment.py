"""Red-tag segmentation: redness mask, connected components, shape checks, sub-pixel centroids.

Images are **BGR** (OpenCV's order). Redness is ``R - max(G, B)`` (saturating, 8-bit): it is high
only for hues near red on either side of the hue wrap-around (0/360 deg), so no two-band HSV
test is needed for the mask; each candidate component is then checked for its median hue
(``min_hue_deg`` .. ``max_hue_deg`` around red), saturation and brightness floors.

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
      min_saturation: ``(max - min) / max`` floor; the hue must lie in ``[min_hue_deg, max_hue_deg]``
      (negative: toward magenta). Colour is the mean colour of the blob's half-peak core. The magenta
      side is wider: JPEG and the background pull a small tag's core hue toward magenta (measured on
      ``vifuse simulate`` frames, 240 tags each: the default red tags (-1.7 deg) read median -9, min
      -20; tags turned to -25 deg read median -32, min -37; tags turned to +20 deg read max +20.3).
      The room's clutter colours stay at hue <= -40 deg (320 deg) or are desaturated. The saturation floor
      (0.45) is what rejects small tags with JPEG 30 and 8 DN noise (core saturation p5 0.33) and
      fisheye 3 px tags (p5 0.42); 0.3 would keep them, and the round red-ish clutter of the
      distractor scenes sits at 0.21-0.22, but the landmark tracker then takes the other drone's
      isolated 2-3 px tags for landmarks (tests/test_detect_landmarks.py fisheye: purity 0.96).
    - weight_floor: unused by the coverage centroid (kept for callers that threshold redness).
    - min_area / max_diameter_px: component size limits.
    - min_axis_ratio: minor/major axis ratio of the redness-weighted second moments (a disc is 1;
      0.2 lower for blobs under 6 px, linear up to 8 px, where JPEG's chroma blocks stretch blobs).
    - max_radius_sigma: the farthest pixel of a disc's half-peak region lies 2 sigma (second moment)
      from its centre; allowance ``+ 1 px``. fill_min/fill_max: half-peak area / its bounding box
      (a disc is pi/4), fill_min from 40 px of area, fill_max from 50 px (8 px across; below, the
      half-peak region of a JPEG-compressed disc is a nearly full block of pixels: measured 0.952
      for a 7 px tag, and boxes that small are told apart by pairing and tracking only); the radius
      check from 20 px.
    - max_c4 / max_c4_small: four-fold symmetry ``|C4|`` of the redness-weighted blob, for blobs of
      12 px and more (8-12 px). Measured on JPEG 90 renders: discs 8-12 px p95 0.17, >= 12 px max 0.13;
      boxes of 8 px >= 0.31, >= 10 px >= 0.42. Below 8 px boxes and discs look alike and only pairing
      and tracking tell them apart.
    """

    min_redness: int = 45
    min_value: int = 70
    min_saturation: float = 0.45
    max_hue_deg: float = 20.0
    min_hue_deg: float = -38.0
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
    contrast_dn: float = 0.0  # |tag colour - background colour| (8-bit DN)


@dataclass
class Rejection:
    """A red component that failed a check (kept for the row status and overlays)."""

    u: float
    v: float
    reason: str  # colour | shape | size


class LensMap:
    """Per-camera lookup table: undistorted normalized coordinates and pixel area of every pixel.

    One ``(H * W, 3)`` table ``(area * xn_x, area * xn_y, area)`` indexed by the flat pixel index
    ``v * W + u``: one ``take`` per blob gathers it, and one product with the pixel weights gives
    the three sums of the lens-aware centroid. Filled lazily by tiles of ``TILE x TILE`` pixels the
    first time a blob touches them (:meth:`table`): a tracking worker only ever needs the tiles
    where the tags were, and a new worker starts without undistorting all 300k pixels first.
    """

    TILE = 32

    def __init__(self, cam: CameraModel):
        self.cam = cam
        self._tab = np.empty((cam.height * cam.width, 3))
        t = self.TILE
        self._ready = np.zeros((-(-cam.height // t), -(-cam.width // t)), bool)
        self._ready_rows = self._ready.tolist()  # the same flags as Python lists (cheap per-blob checks)
        self._offsets: dict[int, np.ndarray] = {}  # per window width: window index -> table row offset

    def _fill(self, ty0: int, ty1: int, tx0: int, tx1: int) -> None:
        t = self.TILE
        grid = self._tab.reshape(self.cam.height, self.cam.width, 3)
        for ty in range(ty0, ty1):
            for tx in range(tx0, tx1):
                if self._ready[ty, tx]:
                    continue
                y0, x0 = ty * t, tx * t
                y1, x1 = min(y0 + t, self.cam.height), min(x0 + t, self.cam.width)
                u, v = np.meshgrid(np.arange(x0, x1, dtype=float), np.arange(y0, y1, dtype=float))
                xn = self.cam.undistort(np.stack([u, v], axis=-1))
                area = 1.0 / np.abs(np.linalg.det(self.cam.pixel_jacobian(xn)))
                grid[y0:y1, x0:x1, :2] = xn * area[..., None]
                grid[y0:y1, x0:x1, 2] = area
                self._ready[ty, tx] = True
                self._ready_rows[ty][tx] = True

    def table(self, box: tuple[int, int, int, int]) -> np.ndarray:
        """The flat ``(H * W, 3)`` table ``(area * xn_x, area * xn_y, area)``, filled at least over
        ``box = (x0, y0, x1, y1)``."""
        t = self.TILE
        ty0, ty1, tx0, tx1 = box[1] // t, (box[3] - 1) // t + 1, box[0] // t, (box[2] - 1) // t + 1
        if not self._ready[ty0:ty1, tx0:tx1].all():
            self._fill(ty0, ty1, tx0, tx1)
        return self._tab

    def window(self, x0: int, y0: int, w: int, h: int) -> np.ndarray:
        """The ``(h * w, 3)`` rows of the table over the window of ``w x h`` pixels whose top-left
        pixel is ``(x0, y0)``, in the window's raster order (a copy; filled as needed)."""
        t = self.TILE
        ty0, ty1, tx0, tx1 = y0 // t, (y0 + h - 1) // t + 1, x0 // t, (x0 + w - 1) // t + 1
        if not all(all(row[tx0:tx1]) for row in self._ready_rows[ty0:ty1]):
            self._fill(ty0, ty1, tx0, tx1)
        return self._tab.reshape(self.cam.height, self.cam.width, 3)[y0 : y0 + h, x0 : x0 + w].reshape(-1, 3)

    def rows(self, x0: int, y0: int, w: int, h: int, idx: np.ndarray) -> np.ndarray:
        """The table rows of the pixels ``idx`` (flat indices ``v * w + u`` of the ``w x h`` window whose
        top-left pixel is ``(x0, y0)``): :meth:`window` ``.take(idx)`` without copying the whole window
        first (one gather straight from the table by precomputed per-width offsets)."""
        t = self.TILE
        ty0, ty1, tx0, tx1 = y0 // t, (y0 + h - 1) // t + 1, x0 // t, (x0 + w - 1) // t + 1
        if not all(all(row[tx0:tx1]) for row in self._ready_rows[ty0:ty1]):
            self._fill(ty0, ty1, tx0, tx1)
        offsets = self._offsets.get(w)
        if offsets is None or len(offsets) < h * w:
            v, u = np.divmod(np.arange(max(h, _FEATURE_SIDE) * w), w)
            offsets = self._offsets[w] = v * self.cam.width + u
        flat = offsets.take(idx)
        flat += y0 * self.cam.width + x0
        return self._tab.take(flat, axis=0)

    def lookup(self, gy: np.ndarray, gx: np.ndarray, box: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
        """``(xn (N, 2), area (N,))`` at the pixels ``(gy, gx)``, all inside ``box = (x0, y0, x1, y1)``."""
        vals = self.table(box).take(np.asarray(gy) * self.cam.width + np.asarray(gx), axis=0)
        return vals[:, :2] / vals[:, 2:], vals[:, 2]

    @property
    def xn(self) -> np.ndarray:
        """The whole ``(H, W, 2)`` undistorted normalized coordinates (fills every tile)."""
        self._fill(0, self._ready.shape[0], 0, self._ready.shape[1])
        grid = self._tab.reshape(self.cam.height, self.cam.width, 3)
        return grid[..., :2] / grid[..., 2:]

    @property
    def area(self) -> np.ndarray:
        """The whole ``(H, W)`` pixel-area table (fills every tile)."""
        self._fill(0, self._ready.shape[0], 0, self._ready.shape[1])
        return self._tab.reshape(self.cam.height, self.cam.width, 3)[..., 2]


def redness(img_bgr: np.ndarray) -> np.ndarray:
    """``R - max(G, B)`` saturating at 0 (uint8), as ``R - min(R, max(G, B))`` on the channel views
    (numpy on the strided channels: measured 2-3x faster than cv2.split + cv2.max + cv2.subtract;
    R copied once, as it is read twice, and the result written in place: 20 % less again)."""
    r = img_bgr[..., 2].copy()
    out = np.maximum(img_bgr[..., 0], img_bgr[..., 1])
    np.minimum(out, r, out=out)
    return np.subtract(r, out, out=out)


def _label(mask: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """``cv2.connectedComponentsWithStats`` (8-connectivity) with 16-bit labels where they cannot
    overflow (an 8-connected image of h x w pixels has at most ceil(h/2) ceil(w/2) components; the
    32-bit label path of OpenCV 4.13 with statistics measured 2x slower):
    (count, labels, stats, pixel centroids)."""
    h, w = mask.shape
    ltype = cv2.CV_16U if ((h + 1) // 2) * ((w + 1) // 2) + 2 < 65535 else cv2.CV_32S
    return cv2.connectedComponentsWithStats(mask, None, None, None, 8, ltype)


COARSE = 8  # full-frame search: cells of COARSE x COARSE pixels locate the red regions first


def find_blobs(
    img_bgr: np.ndarray,
    lens: LensMap,
    params: SegmentParams,
    roi: tuple[int, int, int, int] | None = None,
    noise_floor_px: float = 0.05,
    compression_step_dn: float | None = None,
) -> tuple[list[Blob], list[Rejection]]:
    """Red, round blobs in ``img_bgr`` (optionally only inside ``roi = (x0, y0, x1, y1)``).

    ``compression_step_dn``: the JPEG chroma quantization step the frames were compressed with
    (:func:`jpeg_chroma_step`; 0 for uncompressed frames); it sets the compression term of the
    centroid covariance (:func:`centroid_floor_px`). None: unknown, taken as JPEG quality 80's.

    Large regions are searched coarse to fine: the red mask is reduced to cells of 8 x 8 pixels,
    connected groups of red cells give small regions, and the connected components are labelled at
    full resolution only there (a component lies inside its cells' bounding box).
    Returns the accepted blobs and the rejected red components with their reason.
    """
    img = img_bgr if img_bgr.flags.c_contiguous else np.ascontiguousarray(img_bgr)
    h_img, w_img = img.shape[:2]
    if roi is None:
        x0, y0, x1, y1 = 0, 0, w_img, h_img
    else:
        x0, y0 = max(int(roi[0]), 0), max(int(roi[1]), 0)
        x1, y1 = min(int(roi[2]), w_img), min(int(roi[3]), h_img)
        if x1 - x0 < 3 or y1 - y0 < 3:
            return [], []
    red = redness(img[y0:y1, x0:x1])
    _, mask = cv2.threshold(red, params.min_redness - 1, 255, cv2.THRESH_BINARY)
    blobs: list[Blob] = []
    rejections: list[Rejection] = []
    h, w = mask.shape
    ipp = cv2.ipp.useIPP()
    cv2.ipp.setUseIPP(False)  # the per-blob morphology works on small windows: see _KERNEL
    try:
        if h * w <= 160 * 160:
            _search_region(img, red, mask, (0, 0, w, h), x0, y0, lens, params, noise_floor_px, blobs, rejections)
        else:
            cw, ch = -(-w // COARSE), -(-h // COARSE)
            # cells of exactly COARSE x COARSE pixels: pad the mask to a multiple of COARSE (a
            # region of another width would be resized by a fractional factor, and its cells would
            # drift off their pixels: a blob 100 px into a 211 px wide region fell outside its cell)
            padded = mask if (cw * COARSE, ch * COARSE) == (w, h) else cv2.copyMakeBorder(
                mask, 0, ch * COARSE - h, 0, cw * COARSE - w, cv2.BORDER_CONSTANT, value=0
            )
            cv2.ipp.setUseIPP(ipp)
            coarse = cv2.resize(padded, (cw, ch), interpolation=cv2.INTER_AREA)
            cv2.ipp.setUseIPP(False)
            n, _, stats, _ = _label((coarse > 0).view(np.uint8))
            for cx, cy, cbw, cbh, _ in stats[1:].tolist():
                inner = (cx * COARSE, cy * COARSE, min((cx + cbw) * COARSE, w), min((cy + cbh) * COARSE, h))
                _search_region(img, red, mask, inner, x0, y0, lens, params, noise_floor_px, blobs, rejections)
    finally:
        cv2.ipp.setUseIPP(ipp)
    step = DEFAULT_COMPRESSION_STEP_DN if compression_step_dn is None else compression_step_dn
    for b in blobs:
        f2 = centroid_floor_px(b.diameter_px, b.contrast_dn, step) ** 2
        b.cov_px[0, 0] += f2
        b.cov_px[1, 1] += f2
    return blobs, rejections


PAD = 6


def _search_region(img, red, mask, inner, x0, y0, lens, params, noise_floor_px, blobs, rejections) -> None:
    """Label the components of ``mask`` inside ``inner`` (x0, y0, x1, y1 of ``mask``, whose top-left
    pixel is ``(x0, y0)`` in ``img``) and check them."""
    h, w = mask.shape
    ix0, iy0, ix1, iy1 = inner
    rx0, ry0, rx1, ry1 = max(ix0 - PAD, 0), max(iy0 - PAD, 0), min(ix1 + PAD, w), min(iy1 + PAD, h)
    # label only the red pixels' bounding box plus the centroid windows' padding (labelling with
    # statistics costs by the area: a tracking region is mostly background). The crop's corner
    # moves by even offsets, so that OpenCV's 2 x 2 block labelling numbers the components as on
    # the whole region; the measurement windows, clipped to the crop, are those clipped to the region.
    cx, cy, cw, ch = cv2.boundingRect(mask[ry0:ry1, rx0:rx1])
    if cw == 0:
        return
    rx1, ry1 = min(rx0 + cx + cw + _CENTROID_PAD, rx1), min(ry0 + cy + ch + _CENTROID_PAD, ry1)
    dx, dy = max(cx - _CENTROID_PAD, 0) & ~1, max(cy - _CENTROID_PAD, 0) & ~1
    rx0, ry0 = rx0 + dx, ry0 + dy
    n, labels, stats, centroids = _label(mask[ry0:ry1, rx0:rx1])
    if n <= 1:
        return
    rred = red[ry0:ry1, rx0:rx1]
    background = labels == 0
    ox, oy = x0 + rx0, y0 + ry0
    min_area = params.min_area
    max_size = params.max_diameter_px * 1.2
    cents = _uncropped_centroids(centroids, stats, dx, dy)
    for lab, (bx, by, bw, bh, area) in enumerate(stats.tolist()):
        if lab == 0 or area < min_area:
            continue
        # only components that belong to this region (the padding holds neighbours' pieces)
        if bx + rx0 < ix0 or by + ry0 < iy0 or bx + bw + rx0 > ix1 or by + bh + ry0 > iy1:
            continue
        if max(bw, bh) > max_size:
            rejections.append(Rejection(ox + bx + bw / 2, oy + by + bh / 2, "size"))
            continue
        stat = (bx, by, bw, bh, area)
        result = _measure_component(
            img, rred, labels, background, lab, stat, ox, oy, lens, params, noise_floor_px, cents[lab], (dx, dy)
        )
        if result == "shape" and area >= 2 * min_area:
            parts = _split_touching(
                img, rred, labels, background, n, lab, stat, ox, oy, lens, params, noise_floor_px
            )
            if parts:
                blobs.extend(parts)
                continue
        if isinstance(result, str):
            rejections.append(Rejection(ox + bx + bw / 2, oy + by + bh / 2, result))
            continue
        blobs.append(result)


def _uncropped_centroids(
    centroids: np.ndarray, stats: np.ndarray, dx: int, dy: int
) -> list[tuple[float, float]]:
    """The pixel centroids of ``cv2.connectedComponentsWithStats`` on a crop whose corner is
    ``(dx, dy)`` in the region, as the same call on the whole region gives them, bit for bit
    (OpenCV divides the exact coordinate sums by the area; the sums are recovered exactly): a pixel
    on an angular bin's edge of the coverage centroid stays in its bin."""
    areas = stats[:, cv2.CC_STAT_AREA].tolist()
    return [
        ((round(u * a) + a * dx) / a, (round(v * a) + a * dy) / a) if a else (u, v)
        for (u, v), a in zip(centroids.tolist(), areas, strict=True)
    ]


SPLIT_LEVELS = (0.5, 0.65, 0.8)


def _split_touching(
    img: np.ndarray,
    red: np.ndarray,
    labels: np.ndarray,
    background: np.ndarray,
    n_labels: int,
    lab: int,
    stat: tuple[int, int, int, int, int],
    x0: int,
    y0: int,
    lens: LensMap,
    params: SegmentParams,
    noise_floor_px: float,
) -> list[Blob]:
    """Two tags that touch in the image (a drone seen nearly end-on: the far tag just beside or
    behind the near one) form one peanut-shaped component, which fails the shape checks. Split it
    at the saddle: raise the redness threshold (``SPLIT_LEVELS`` x the peak) until the component
    falls into exactly two cores of similar size (area ratio <= 4); every pixel of the component
    goes to the nearer core, and each part is then checked and measured as a component of its own
    (the other part counting as another component, so neither's pixels enter the other's support
    or background ring). Returns the parts that pass (none if the component does not split)."""
    bx, by, bw, bh, area = stat
    own_b = labels[by : by + bh, bx : bx + bw] == lab
    red_b = red[by : by + bh, bx : bx + bw]
    vals = red_b[own_b]
    peak = float(np.partition(vals, int(0.9 * (len(vals) - 1)))[int(0.9 * (len(vals) - 1))])
    cores = None
    for level in SPLIT_LEVELS:
        core = ((red_b >= level * peak) & own_b).view(np.uint8)
        n, core_lab, st, _ = cv2.connectedComponentsWithStats(core, connectivity=4)
        big = [i for i in range(1, n) if st[i, cv2.CC_STAT_AREA] >= 3]
        if len(big) > 2:
            return []
        if len(big) == 2:
            a1, a2 = int(st[big[0], cv2.CC_STAT_AREA]), int(st[big[1], cv2.CC_STAT_AREA])
            if max(a1, a2) > 4 * min(a1, a2):
                return []
            cores = (core_lab == big[0], core_lab == big[1])
            break
    if cores is None:
        return []
    d1 = cv2.distanceTransform((~cores[0]).view(np.uint8), cv2.DIST_L2, 3)  # IPP off: see find_blobs
    d2 = cv2.distanceTransform((~cores[1]).view(np.uint8), cv2.DIST_L2, 3)
    split = labels.copy()
    win = split[by : by + bh, bx : bx + bw]
    first = own_b & (d1 <= d2)
    win[first] = n_labels
    win[own_b & ~first] = n_labels + 1
    out = []
    for part_lab, part in ((n_labels, first), (n_labels + 1, own_b & ~first)):
        part_u8 = part.view(np.uint8)
        part_area = int(np.count_nonzero(part))
        if part_area < params.min_area:
            continue
        px, py, pw, ph = cv2.boundingRect(part_u8)
        res = _measure_component(
            img, red, split, background, part_lab, (bx + px, by + py, pw, ph, part_area), x0, y0,
            lens, params, noise_floor_px,
        )
        if not isinstance(res, str):
            out.append(res)
    return out


#: OpenCV's IPP path of the morphology and distance transforms costs ~10 us a call of fixed overhead
#: on windows of a few hundred pixels (measured on the 2-core benchmark machine: three calls on a
#: 28 x 28 window 99 us with IPP, 9 us without; same output). The detector switches IPP off around
#: them (``cv2.ipp.setUseIPP`` is per thread in OpenCV 4) and restores the caller's setting.
_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
_KERNEL3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
_POW = np.arange(5.0)
_ARANGE = np.arange(4096.0)
_CENTROID_PAD = 4


def _measure_component(
    img: np.ndarray,
    red: np.ndarray,
    labels: np.ndarray,
    background: np.ndarray,
    lab: int,
    stat: tuple[int, int, int, int, int],
    x0: int,
    y0: int,
    lens: LensMap,
    params: SegmentParams,
    noise_floor_px: float,
    centroid: tuple[float, float] | list[float] | None = None,
    centroid_origin: tuple[int, int] = (0, 0),
) -> Blob | str:
    """Check one component (colour, shape) and measure it: the :class:`Blob`, or the rejection reason.

    ``red``/``labels``/``background`` (``labels == 0``) are the searched window (redness, component
    labels), whose top-left pixel is ``(x0, y0)`` in ``img`` (the whole frame, C-contiguous BGR);
    ``stat`` the component's bounding box and area in the window, ``centroid`` its pixel centroid
    there (``cv2.connectedComponentsWithStats`` gives it; computed when None), relative to the pixel
    ``centroid_origin`` of the window (a crop's offset in the labelled region). Everything is computed
    on the component's bounding box padded by 4 px (a few dozen numpy / OpenCV calls per component,
    whatever its size). The caller switches OpenCV's IPP off (see :data:`_KERNEL`).

    Colour: the mean colour of the blob's core (the half-peak region: the edge pixels of a small blob
    are mostly background and would dilute it) must pass the brightness, saturation and hue floors.

    Shape: elongation and four-fold symmetry from soft weights ``w = redness / peak`` (>= 0.25; the
    90th percentile of the blob's redness is the peak), which JPEG's chroma blocks and the
    anti-aliased edge disturb least; their second central moments from ``cv2.moments``, those of order
    4 (four-fold symmetry, blobs of 8 px and more) from two small matrix products
    ``dy^q . w . dx^p``. Fill and extent on the half-peak region (the low-threshold mask of a small
    blurred disc is square-ish, its half-maximum region follows the disc's outline).

    Centroid: see :func:`_coverage_centroid`.
    """
    bx, by, bw, bh, area = stat
    h_win, w_win = red.shape
    pad = _CENTROID_PAD
    ax0, ay0 = max(bx - pad, 0), max(by - pad, 0)
    ax1, ay1 = min(bx + bw + pad, w_win), min(by + bh + pad, h_win)
    own = labels[ay0:ay1, ax0:ax1] == lab
    free = own | background[ay0:ay1, ax0:ax1]  # not another component
    red_win = red[ay0:ay1, ax0:ax1]
    gx0, gy0 = x0 + ax0, y0 + ay0  # the padded window's top-left pixel in the image
    sy, sx = by - ay0, bx - ax0
    own_b, red_b = own[sy : sy + bh, sx : sx + bw], red_win[sy : sy + bh, sx : sx + bw]
    if area >= 10:
        vals = red_b[own_b]  # a copy: partitioned in place
        k = int(0.9 * (len(vals) - 1))
        vals.partition(k)
        peak = float(vals[k])
    else:
        peak = float(red_b.max())
    core = red_b >= 0.5 * peak
    core &= own_b
    core_u8 = core.view(np.uint8)
    area_h = cv2.countNonZero(core_u8)
    pix_b = img[gy0 + sy : gy0 + sy + bh, gx0 + sx : gx0 + sx + bw]
    b, g, r, _ = cv2.mean(pix_b, mask=core_u8 if area_h else own_b.view(np.uint8))
    mx, mn = max(r, g, b), min(r, g, b)
    if mx < params.min_value or (mx - mn) / max(mx, 1.0) < params.min_saturation or r < mx:
        return "colour"
    # hue of a red-dominant colour: 60 (G - B) / (R - min) deg, negative below 0 (wrap-around)
    hue = 60.0 * (g - b) / max(r - mn, 1.0)
    if hue > params.max_hue_deg or hue < params.min_hue_deg:
        return "colour"
    if area_h < 3:
        return "shape"
    # soft weights (>= 0.25, not on another component) and their central moments
    w = red_b * (1.0 / max(peak, 1.0))
    np.minimum(w, 1.0, out=w)
    keep = w >= 0.25
    keep &= free[sy : sy + bh, sx : sx + bw]
    w *= keep
    ms = cv2.moments(w)
    wt = ms["m00"]
    if wt <= 0:
        return "shape"
    sxx = ms["mu20"] / wt + 1 / 12
    syy = ms["mu02"] / wt + 1 / 12
    sxy = ms["mu11"] / wt
    tr, det = sxx + syy, sxx * syy - sxy * sxy
    disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
    l1, l2 = tr / 2 + disc, max(tr / 2 - disc, 1e-9)
    # JPEG's 2x2 chroma blocks stretch blobs of a few pixels: relax the ratio below 8 px
    size = 4.0 * (l1 * l2) ** 0.25
    min_ratio = params.min_axis_ratio - 0.2 * min(max((8.0 - size) / 2.0, 0.0), 1.0)
    if math.sqrt(l2 / l1) < min_ratio:
        return "shape"
    if area_h >= 20:
        if area_h >= 40:
            _, _, hw, hh = cv2.boundingRect(core_u8)
            fill = area_h / float(hw * hh)
            if fill < params.fill_min or (area_h >= 50 and fill > params.fill_max):
                return "shape"
        max_maha2, hdet = _max_mahalanobis2(core)
        if math.sqrt(max_maha2) > params.max_radius_sigma + 1.0 / hdet**0.25:
            return "shape"
    diameter = 2.0 * math.sqrt(area_h / math.pi)
    if diameter >= 8.0:
        # four-fold symmetry (boxes): |sum w z^4| / (sum w |z|^2)^2, z = x + iy
        dxp = (_ARANGE[:bw] - ms["m10"] / wt)[:, None] ** _POW  # (bw, 5)
        dyp = (_ARANGE[:bh] - ms["m01"] / wt)[:, None] ** _POW  # (bh, 5)
        mom = dyp.T.dot(w).dot(dxp)  # mom[q, p] = sum w dx^p dy^q
        re4 = mom[0, 4] - 6.0 * mom[2, 2] + mom[4, 0]
        im4 = 4.0 * (mom[1, 3] - mom[3, 1])
        c4 = math.hypot(re4, im4) * wt / (mom[0, 2] + mom[2, 0]) ** 2
        if c4 > (params.max_c4_small if diameter < 12.0 else params.max_c4):
            return "shape"
    # the component's pixel centroid in the window (exact: pixels on the angular bins' edges stay put)
    if centroid is None:
        mo = cv2.moments(own.view(np.uint8), binaryImage=True)
        cu, cv_ = mo["m10"] / max(mo["m00"], 1.0), mo["m01"] / max(mo["m00"], 1.0)
    else:
        cu, cv_ = centroid[0] - (ax0 + centroid_origin[0]), centroid[1] - (ay0 + centroid_origin[1])
    blob = _coverage_centroid(img, gx0, gy0, red_win, own, free, cu, cv_, lens, noise_floor_px)
    if blob is None:
        return "shape"
    blob.area = area
    blob.bbox = (x0 + bx, y0 + by, bw, bh)
    return blob


def _max_mahalanobis2(region: np.ndarray) -> tuple[float, float]:
    """Largest squared Mahalanobis distance of the pixels of ``region`` (a bool image) from their
    centre, under their second moments (+ 1/12 px^2 each), and the determinant of those.

    The moments are those of ``cv2.moments(region, binaryImage=True)`` bit for bit (exact coordinate
    sums, central moments with ``1 / m00``), from the pixels' rows ``(1, u, v, u^2, v^2, u v)``
    (:func:`_pixel_features`); the distance ``(cyy du^2 - 2 cxy du dv + cxx dv^2) / det`` is a
    quadratic form expanded onto the same rows (one product for all pixels)."""
    h, w = region.shape
    feats = _pixel_features(h, w).take(region.ravel().nonzero()[0], axis=0)
    m00, m10, m01, m20, m02, m11 = _ones(len(feats)).dot(feats).tolist()
    inv = 1.0 / m00
    mu20, mu02, mu11 = m20 - m10 * (m10 * inv), m02 - m01 * (m01 * inv), m11 - m10 * (m01 * inv)
    cxx, cyy, cxy = mu20 / m00 + 1 / 12, mu02 / m00 + 1 / 12, mu11 / m00
    hdet = cxx * cyy - cxy * cxy
    mu, mv = m10 / m00, m01 / m00
    qa, qb, qc = cyy / hdet, -2.0 * cxy / hdet, cxx / hdet
    quad = np.array(
        (qa * mu * mu + qb * mu * mv + qc * mv * mv, -2.0 * qa * mu - qb * mv, -2.0 * qc * mv - qb * mu, qa, qc, qb)
    )
    return max(float(feats.dot(quad).max()), 0.0), hdet


def _coverage_centroid(
    img: np.ndarray,
    gx0: int,
    gy0: int,
    red_win: np.ndarray,
    own: np.ndarray,
    free: np.ndarray,
    cu: float,
    cv_: float,
    lens: LensMap,
    noise_floor_px: float,
) -> Blob | None:
    """Coverage-weighted, lens-aware centroid of one component (``own``: its pixels in the window
    whose top-left pixel is ``(gx0, gy0)`` in ``img``; ``free``: the window's pixels not on another
    component; ``(cu, cv_)``: the component's pixel centroid in the window).

    Each pixel's weight is its estimated tag coverage ``c = <p - B, T - B> / |T - B|^2`` (two-colour
    model), with ``T`` the tag colour (mean of the component's interior) and ``B`` the local
    background: the mean colour of a ring 1-3 px outside the blob in the same direction (angular
    bins, so that a clutter edge passing behind the tag is followed). ``c`` is linear in the pixel
    values, so blur that is symmetric, such as JPEG's chroma subsampling, moves no mass and keeps the
    centroid; a thresholded redness weight does not (measured: twice the error on JPEG frames).
    The support is the component dilated by one pixel (the anti-aliased and blurred edge).
    Computed on the flat lists of support and ring pixels (raster order each), gathered from the
    window's pixels, lens table rows (:meth:`LensMap.window`) and pixel features
    (:func:`_pixel_features`) by window index. The caller switches OpenCV's IPP off.
    """
    h_win, w_win = own.shape
    own_u8 = own.view(np.uint8)
    support = cv2.dilate(own_u8, _KERNEL3).view(bool)
    support &= free
    ring = cv2.dilate(support.view(np.uint8), _KERNEL).view(bool)  # support + ring
    ring &= free
    ring ^= support
    sup_idx = support.ravel().nonzero()[0]
    ring_idx = ring.ravel().nonzero()[0]
    n_sup, n_ring = len(sup_idx), len(ring_idx)
    if n_ring < 4:
        return None
    pix_win = img[gy0 : gy0 + h_win, gx0 : gx0 + w_win]
    # tag colour: mean of the interior (or of the reddest half of a small blob)
    interior = cv2.erode(own_u8, _KERNEL3)
    if cv2.countNonZero(interior) < 3:
        vals = red_win[own]
        thr = np.partition(vals, len(vals) // 2)[len(vals) // 2]
        interior = (own & (red_win >= thr)).view(np.uint8)
    tag = np.array(cv2.mean(pix_win, mask=interior)[:3])
    # support then ring pixels: their window rows (1, u, v, u^2, v^2, u v) and colours
    idx = np.concatenate((sup_idx, ring_idx))
    feats = _pixel_features(h_win, w_win).take(idx, axis=0)
    pix_all = pix_win.reshape(-1, 3).take(idx, axis=0).astype(np.float64)
    # background per direction from the blob centre: angular bins of the ring
    n_bins = min(max(n_ring // 6, 1), 16)
    ang = np.arctan2(feats[:, 2] - cv_, feats[:, 1] - cu)
    ang += np.pi
    ang *= n_bins / (2 * np.pi)
    bins = ang.astype(np.intp)
    np.minimum(bins, n_bins - 1, out=bins)
    pix, ring_pix = pix_all[:n_sup], pix_all[n_sup:]
    rb = bins[n_sup:]
    counts = np.bincount(rb, minlength=n_bins)
    # per-bin colour sums, one bincount per channel (integer DN: exact sums; measured 2x faster than
    # a product with the bins' boolean indicator rows, which numpy does without BLAS)
    sums = np.empty((n_bins, 3))
    for c in range(3):
        sums[:, c] = np.bincount(rb, ring_pix[:, c], n_bins)
    mean_all = _ones(n_bins).dot(sums) / n_ring  # exact: integer-valued sums
    if counts.all():
        bin_colour = sums / counts[:, None]
    else:
        bin_colour = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], mean_all)
    # colour axis per direction; the ring's main colour variation projected out of it (see
    # _background_free_axes): w = <p - B, a> / <T - B, a> is then the coverage whichever mix of the
    # ring's colours lies under the pixel (the spread from the ring's colours, before they become residuals)
    spread = _background_spread_direction(ring_pix, mean_all, tag)
    bin_axis = _background_free_axes(tag - bin_colour, spread)
    # every pixel minus its direction's background (the ring's: its residual about it, for sigma)
    back = bin_colour.take(bins, axis=0)
    pix_all -= back
    delta = bin_axis.take(bins[:n_sup], axis=0)
    norm2 = (delta * delta).dot(_ONES3)
    np.maximum(norm2, 100.0, out=norm2)
    pix *= delta
    # the weights go straight into the first row of the moment weights (w, max(w, 0), 1) below
    weights = np.empty((3, n_sup))
    w = pix.dot(_ONES3, out=weights[0])
    w /= norm2
    np.maximum(w, -0.3, out=w)
    np.minimum(w, 1.3, out=w)
    # lens-aware centroid: sum w (area xn_x, area xn_y, area), one product with the lens table rows
    wax, way, total = w.dot(lens.rows(gx0, gy0, w_win, h_win, sup_idx)).tolist()
    # pixel moments: weights (w, max(w, 0), 1) x window-pixel features (1, u, v, u^2, v^2, u v)
    np.maximum(w, 0.0, out=weights[1])
    weights[2] = 1.0
    (
        (wsum, wu, wv, _, _, _),
        (wps, pu1, pv1, puu, pvv, puv),
        (n1, nu, nv, nuu, nvv, nuv),
    ) = weights.dot(feats[:n_sup]).tolist()
    if total <= 0 or wsum <= 0:
        return None
    cn = np.array([wax / total, way / total])
    uu, vv = lens.cam.project_normalized_point(wax / total, way / total)
    # pixel-space moments (size and the centroid covariance) about the weighted centre (pu, pv)
    pu, pv = wu / wsum, wv / wsum
    sxx = (puu - 2 * pu * pu1 + pu * pu * wps) / wps
    syy = (pvv - 2 * pv * pv1 + pv * pv * wps) / wps
    sxy = (puv - pu * pv1 - pv * pu1 + pu * pv * wps) / wps
    diameter = 4.0 * math.sqrt(math.sqrt(max(sxx * syy - sxy * sxy, 1e-12)))
    # centroid covariance: d c / d w_i = (x_i - c) / W; weight noise from the ring's spread about
    # its per-direction background, along the tag-background colour axis
    axis = tag - mean_all
    contrast = math.sqrt(float(axis.dot(axis)))
    if spread is not None:  # _background_free_axes of this one axis
        axis -= float(axis.dot(spread)) * spread
    axis /= max(math.sqrt(float(axis.dot(axis))), 10.0)
    resid = ring_pix.dot(axis)
    sigma_dn = max(1.2533 * float(np.add.reduce(np.abs(resid))) / n_ring, 0.3)
    half = n_sup // 2  # median of norm2 (not needed in pixel order any more: partitioned in place)
    if n_sup % 2:
        norm2.partition(half)
        med = float(norm2[half])
    else:
        norm2.partition((half - 1, half))
        med = 0.5 * (float(norm2[half - 1]) + float(norm2[half]))
    sigma_w = sigma_dn / math.sqrt(med)
    k = sigma_w**2 / wsum**2
    duu = nuu - 2 * pu * nu + pu * pu * n1
    dvv = nvv - 2 * pv * nv + pv * pv * n1
    duv = nuv - pu * nv - pv * nu + pu * pv * n1
    nf = noise_floor_px**2  # + the compression term: find_blobs
    cov = np.array([[k * duu + nf, k * duv], [k * duv, k * dvv + nf]])
    return Blob(uu, vv, cn, diameter, 0, cov, (0, 0, 0, 0), contrast)


#: Ring colour spread (DN, standard deviation along its principal colour direction) above which the
#: coverage weights ignore that direction (:func:`_background_spread_direction`).
BACKGROUND_SPREAD_DN = 6.0
#: The tag-background colour axis must keep at least this fraction of its squared length when the
#: spread direction is projected out of it (the noise of the weights grows as 1 / sqrt(fraction));
#: below, the ring varies along the tag's own colour and nothing is projected out.
MIN_AXIS_KEPT = 0.1


def _background_spread_direction(ring_pix: np.ndarray, mean_all: np.ndarray, tag: np.ndarray) -> np.ndarray | None:
    """Unit colour direction along which the ring's pixels vary most, or None when that spread is
    below :data:`BACKGROUND_SPREAD_DN` (a plain background: sensor and JPEG noise only) or lies so
    near the tag's colour axis ``tag - mean_all`` that less than :data:`MIN_AXIS_KEPT` of it
    would be left."""
    dev = ring_pix - mean_all
    cov = dev.T.dot(dev)
    cov /= len(ring_pix)
    if float(cov.trace()) <= BACKGROUND_SPREAD_DN**2:  # the largest eigenvalue is at most the trace
        return None
    top = _largest_eigenpair_3x3(cov)
    if top is None:  # repeated largest eigenvalue: no closed-form direction, LAPACK picks one
        lam, vec = np.linalg.eigh(cov)
        top = float(lam[2]), vec[:, 2]
    if top[0] <= BACKGROUND_SPREAD_DN**2:
        return None
    spread = top[1]
    axis = tag - mean_all
    along = float(axis.dot(spread))
    norm2 = float(axis.dot(axis))
    if norm2 - along * along < MIN_AXIS_KEPT * norm2:
        return None
    return spread


def _largest_eigenpair_3x3(cov: np.ndarray) -> tuple[float, np.ndarray] | None:
    """Largest eigenvalue and its unit eigenvector of a symmetric 3x3 matrix in closed form
    (trigonometric solution of the characteristic cubic, O. K. Smith 1961; the vector as the longest
    cross product of two rows of ``cov - lam I``), or None when that eigenvalue is (nearly) repeated.
    Plain floats: a fifth of ``np.linalg.eigh``'s call overhead, once per blob."""
    (a00, a01, a02), (_, a11, a12), (_, _, a22) = cov.tolist()
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = math.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0)
    if p <= 1e-12 * max(abs(q), 1.0):
        return None
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = min(max(det / (2.0 * p**3), -1.0), 1.0)
    phi = math.acos(r) / 3.0
    lam = q + 2.0 * p * math.cos(phi)
    r0 = (a00 - lam, a01, a02)
    r1 = (a01, a11 - lam, a12)
    r2 = (a02, a12, a22 - lam)
    best, best_n2 = None, 0.0
    for x, y in ((r0, r1), (r0, r2), (r1, r2)):
        c = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
        n2 = c[0] * c[0] + c[1] * c[1] + c[2] * c[2]
        if n2 > best_n2:
            best, best_n2 = c, n2
    # a (nearly) repeated largest eigenvalue makes every cross product small against p^2: direction ill-defined
    if best is None or best_n2 <= (1e-6 * p * p) ** 2:
        return None
    n = math.sqrt(best_n2)
    return lam, np.array((best[0] / n, best[1] / n, best[2] / n))


def _background_free_axes(axes: np.ndarray, spread: np.ndarray | None) -> np.ndarray:
    """Tag-background colour axes ``d = T - B`` (rows) with the ring's spread direction ``n``
    removed, ``a = d - (d . n) n`` (``d`` itself when ``spread`` is None).

    The ring (1-3 px outside the blob) can hold colours that are not the background right under
    the blob's edge pixels: a drone's dark arm or body just beyond a gap of room 1-2 px wide is in
    the ring of the tag's inner side but not under its edge. Against the dark ring colour the
    room-coloured gap pixels read as 0.3-0.4 tag (the axis is mostly the red channel), which pulled
    both tags of a drone toward each other by ~0.4 centroid sigma (robustness F14). With ``n``
    projected out, ``<p - B, a> = c <T - B, a>`` for ``p = c T + (1 - c) (B + s n)`` whatever ``s``:
    the coverage of a pixel over any mix of the ring's two main colours. The same ``n`` for every
    direction of the blob: then the directions' axes differ only by the ring colours' differences
    along ``n``, and colour that JPEG's chroma subsampling moves between directions keeps its
    weight (a different ``a`` per direction measured +0.07 px toward the arm on JPEG 90 frames)."""
    if spread is None:
        return axes
    return axes - axes.dot(spread)[:, None] * spread


#: Centroid error floor (px per axis) added in quadrature to the pixel-noise covariance:
#: ``(FLOOR_EDGE_PX + FLOOR_COMPRESSION * (step / contrast) ** FLOOR_EXPONENT) / d``
#: (:func:`centroid_floor_px`). The pixel-noise term alone (ring residual propagated through the
#: coverage weights) explains a quarter of the error or less at JPEG 90; the rest falls as ``1/d``
#: with the tag size (the needed floor x d is about flat from 2.5 to 18 px), and grows with the JPEG
#: chroma quantization step relative to the tag-background contrast, sub-linearly (a dark room at
#: the same quality needs more; JPEG 50 about twice JPEG 90). Fitted by maximum likelihood on
#: isolated tags of rendered frames (radtan f = 450 px, noise 2 DN; seeds 21-24 and 41-43, 0.7-8 m;
#: 1800 tags) at three qualities only: no JPEG, 90 and 50. Per-axis normalized-error RMS on the
#: renderings not fitted (same seeds): JPEG 95 1.08, 80 1.08, 70 1.10, 30 0.92, 30 with 8 DN noise
#: 0.95, 90 with 8 DN 0.83, dark room (brightness 0.4) at 90 0.85 and at 80 0.90, equidistant lens
#: at 90 1.04; fitted: no JPEG 0.87, 90 1.04, 50 1.02. Not modelled: motion blur (6 px: 1.32) and
#: over-exposure with clipped channels (brightness 1.8: 1.28), where sigma is too small. (The
#: previous floor, ``1.0 / d`` fitted at JPEG 80, gave 0.2 without JPEG, 0.7 at 90, 1.8 at 50.)
#: Checked on other seeds: tests/test_detect_sigma.py.
#: Refitted (same model, same maximum likelihood) after the coverage weights stopped reading a
#: drone's dark arm beyond a thin gap of room as tag (robustness F14): on the same kind of renderings
#: (seeds 21-24 at 1-3.5 / 3-8 m, 41 at 0.7-2.5, 42 at 2-5, 43 at 4-8 m; 60 frames each; no JPEG,
#: 90, 50; 1091 isolated tags) the per-axis centroid error without JPEG fell from 0.062 to 0.019 px
#: RMS, and the edge term went to 0: it had been that bias (0.16 / 2.1 / 0.7 left JPEG 95 at 0.66).
#: Per-axis normalized-error RMS with the refit, renderings not fitted (tests/test_detect_sigma.py's
#: seeds 51-53): JPEG 95 0.79, 70 1.01, 30 with 8 DN noise 0.97, dark room at 80 1.03, equidistant
#: at 90 0.84; step unknown on JPEG 80 (seeds 21-24) 1.09 for tags of 2.5-6 px, 0.97 for 8-40 px.
FLOOR_EDGE_PX = 0.0
FLOOR_COMPRESSION = 2.37
FLOOR_EXPONENT = 0.73
#: the JPEG chroma step taken when the frames' compression is unknown: libjpeg's quality 80 table
#: (mean of the 64 entries), a conservative guess for recorded camera streams
DEFAULT_COMPRESSION_STEP_DN = 34.7


def centroid_floor_px(diameter_px: float, contrast_dn: float, step_dn: float) -> float:
    """Centroid error (px per axis) not explained by the pixel noise: the rendered or optical edge
    (``FLOOR_EDGE_PX / d``) and the JPEG quantization of the tag's colour edge, a coverage error
    that grows with the quantization step relative to the tag-background contrast
    (``FLOOR_COMPRESSION * (step / contrast) ** FLOOR_EXPONENT / d``); ``d`` the measured
    diameter (px), ``contrast_dn`` and ``step_dn`` in 8-bit DN."""
    ratio = max(step_dn, 0.0) / max(contrast_dn, 10.0)
    return (FLOOR_EDGE_PX + FLOOR_COMPRESSION * ratio**FLOOR_EXPONENT) / max(diameter_px, 1.0)


def jpeg_chroma_step(data: bytes) -> float | None:
    """Mean of the chroma quantization table (the luma one for a grey image) of a JPEG file, in
    8-bit DN: the compression strength the centroid covariance needs (libjpeg's tables: 8.7 at
    quality 95, 17.3 at 90, 34.7 at 80, 86 at 50). None when ``data`` is not a JPEG or has no
    table before its first scan."""
    if len(data) < 4 or data[0] != 0xFF or data[1] != 0xD8:
        return None
    tables: dict[int, float] = {}
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker == 0xDA:  # start of scan: the tables come before it
            break
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker == 0xDB:
            j = i + 4
            while j < i + 2 + length:
                precision, table_id = data[j] >> 4, data[j] & 15
                n = 128 if precision else 64
                vals = np.frombuffer(data[j + 1 : j + 1 + n], ">u2" if precision else np.uint8)
                tables[table_id] = float(vals.mean())
                j += 1 + n
        i += 2 + length
    if not tables:
        return None
    return tables.get(1, tables.get(0))

#: Small products on the per-blob paths are written ``a.dot(b)``: the same BLAS call as ``@`` for these
#: 1-D / 2-D float arrays (bit for bit), without the matmul gufunc's dispatch (~1-2 us a call on
#: arrays of a few hundred elements) nor ``np.dot``'s array-function dispatcher (~0.5 us).
_ONES3 = np.ones(3)
_ONES = np.ones(1 << 16)


def _ones(n: int) -> np.ndarray:
    """``n`` ones (a view of a shared vector up to 65536): column sums as one product (of
    integer-valued features here: exact in any order)."""
    return _ONES[:n] if n <= len(_ONES) else np.ones(n)
_FEATURES: dict[int, np.ndarray] = {}


def _pixel_features(h: int, w: int) -> np.ndarray:
    """``(1, u, v, u^2, v^2, u v)`` of every pixel of an ``h x w`` window, rows by flat index
    ``v * w + u``. Cached for windows up to 64 x 64 pixels (tags and their bounding boxes: one
    table per width, 64 w rows; 6.4 MB if every width occurs); larger windows (red clutter in a
    full-frame search) get theirs computed."""
    tab = _FEATURES.get(w)
    if tab is not None and len(tab) >= h * w:
        return tab
    small = h <= _FEATURE_SIDE and w <= _FEATURE_SIDE
    v, u = np.divmod(np.arange((_FEATURE_SIDE if small else h) * w, dtype=np.float64), w)
    tab = np.column_stack([np.ones_like(u), u, v, u * u, v * v, u * v])
    if small:
        _FEATURES[w] = tab
    return tab


_FEATURE_SIDE = 64
