"""The detector's speed paths against direct computations: the cropped labelling, the half-peak
moments from feature rows, the lens table windows, and the coverage centroid against the plain
per-pixel implementation it replaced (einsum, bincount, flat image indices)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from vifuse_cli.detect import segment
from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.detect.segment import BACKGROUND_SPREAD_DN, MIN_AXIS_KEPT, LensMap, SegmentParams, find_blobs
from vifuse_cli.detect.synthetic import SequenceSpec, default_calibration, generate
from vifuse_cli.simulate.render import RenderOptions


def _random_masks(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        h, w = rng.integers(6, 90, 2)
        yield rng.random((h, w)) > rng.uniform(0.5, 0.97)


def test_labelling_a_crop_at_even_offsets_numbers_and_centres_the_components_as_the_whole_region():
    compared = 0
    for mask in _random_masks(300, 1):
        mask_u8 = mask.view(np.uint8) * 255
        n, labels, stats, cents = segment._label(mask_u8)
        x, y, w, h = cv2.boundingRect(mask_u8)
        if w == 0:
            continue
        dx, dy = max(x - 4, 0) & ~1, max(y - 4, 0) & ~1
        nc, lc, sc, cc = segment._label(mask_u8[dy : y + h + 4, dx : x + w + 4])
        assert nc == n
        np.testing.assert_array_equal(lc, labels[dy : y + h + 4, dx : x + w + 4])
        np.testing.assert_array_equal(sc[1:, :2] + (dx, dy), stats[1:, :2])
        np.testing.assert_array_equal(sc[1:, 2:], stats[1:, 2:])
        rebuilt = segment._uncropped_centroids(cc, sc, dx, dy)
        assert [c for c in rebuilt[1:]] == [tuple(c) for c in cents[1:].tolist()]  # bit for bit
        compared += n - 1
    assert compared > 1000


def test_half_peak_moments_and_radius_match_cv2_moments_and_the_per_pixel_distance():
    for mask in _random_masks(300, 2):
        if mask.sum() < 3:
            continue
        m = cv2.moments(mask.view(np.uint8), binaryImage=True)
        a = m["m00"]
        cxx, cyy, cxy = m["mu20"] / a + 1 / 12, m["mu02"] / a + 1 / 12, m["mu11"] / a
        det = cxx * cyy - cxy * cxy
        hy, hx = np.nonzero(mask)
        du, dv = hx - m["m10"] / a, hy - m["m01"] / a
        direct = float(((cyy * du * du - 2 * cxy * du * dv + cxx * dv * dv) / det).max())
        max_maha2, hdet = segment._max_mahalanobis2(mask)
        assert hdet == det  # the moments are cv2's, bit for bit
        assert max_maha2 == pytest.approx(direct, rel=1e-12, abs=1e-12)


def test_lens_window_rows_are_the_table_rows_of_the_window():
    lens = LensMap(CameraModel.from_calibration(default_calibration("equidistant")))
    rng = np.random.default_rng(3)
    for _ in range(20):
        w, h = rng.integers(1, 70, 2)
        x0, y0 = rng.integers(0, 640 - w), rng.integers(0, 480 - h)
        rows = lens.window(int(x0), int(y0), int(w), int(h))
        vv, uu = np.divmod(np.arange(h * w), w)
        flat = (vv + y0) * 640 + uu + x0
        np.testing.assert_array_equal(rows, lens.table((x0, y0, x0 + w, y0 + h))[flat])
    full = LensMap(lens.cam)
    np.testing.assert_array_equal(full.xn.reshape(-1, 2)[flat], rows[:, :2] / rows[:, 2:])


_K3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
_K5 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))


def _plain_coverage_centroid(img, gx0, gy0, red_win, own, free, cu, cv_, lens, noise_floor_px):
    """The coverage centroid as first written: flat image indices, einsum dot products, per-channel
    bin sums by bincount (with the ring's colour spread projected out, as since F14).
    Returns (u, v, xn, diameter, cov, contrast) or None."""
    h_win, w_win = own.shape
    support = cv2.dilate(own.view(np.uint8), _K3).view(bool) & free
    ring = (cv2.dilate(support.view(np.uint8), _K5).view(bool) & free) ^ support
    sup_idx, ring_idx = np.flatnonzero(support), np.flatnonzero(ring)
    n_sup, n_ring = len(sup_idx), len(ring_idx)
    if n_ring < 4:
        return None
    pix_win = img[gy0 : gy0 + h_win, gx0 : gx0 + w_win]
    interior = cv2.erode(own.view(np.uint8), _K3)
    if cv2.countNonZero(interior) < 3:
        vals = red_win[own]
        thr = np.partition(vals, len(vals) // 2)[len(vals) // 2]
        interior = (own & (red_win >= thr)).view(np.uint8)
    tag = np.array(cv2.mean(pix_win, mask=interior)[:3])
    idx = np.concatenate((sup_idx, ring_idx))
    ys, xs = np.divmod(idx, w_win)
    flat = (ys + gy0) * img.shape[1] + xs + gx0
    n_bins = min(max(n_ring // 6, 1), 16)
    bins = np.minimum(((np.arctan2(ys - cv_, xs - cu) + np.pi) * (n_bins / (2 * np.pi))).astype(np.intp), n_bins - 1)
    pix_all = img.reshape(-1, 3)[flat].astype(np.float64)
    pix, ring_pix = pix_all[:n_sup], pix_all[n_sup:]
    sb, rb = bins[:n_sup], bins[n_sup:]
    counts = np.bincount(rb, minlength=n_bins)
    sums = np.stack([np.bincount(rb, weights=ring_pix[:, c], minlength=n_bins) for c in range(3)], axis=1)
    mean_all = sums.sum(axis=0) / n_ring
    bin_colour = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], mean_all)
    # the ring's main colour variation, projected out of every direction's colour axis (F14)
    spread = None
    dev = ring_pix - mean_all
    lam, vec = np.linalg.eigh(dev.T @ dev / n_ring)
    axis0 = tag - mean_all
    if lam[2] > BACKGROUND_SPREAD_DN**2:
        n = vec[:, 2]
        if axis0 @ axis0 - (axis0 @ n) ** 2 >= MIN_AXIS_KEPT * (axis0 @ axis0):
            spread = n

    def free_of_spread(d):
        return d if spread is None else d - np.outer(d @ spread, spread)

    back = bin_colour[sb]
    delta = free_of_spread(tag - back)
    norm2 = np.maximum(np.einsum("ij,ij->i", delta, delta), 100.0)
    w = np.clip(np.einsum("ij,ij->i", pix - back, delta) / norm2, -0.3, 1.3)
    lens_rows = lens.table((gx0, gy0, gx0 + w_win, gy0 + h_win))[flat[:n_sup]]
    wax, way, total = w @ lens_rows
    if total <= 0 or w.sum() <= 0:
        return None
    u, v = lens.cam.project_normalized_point(wax / total, way / total)
    x, y = xs[:n_sup].astype(float), ys[:n_sup].astype(float)
    pu, pv = (w @ x) / w.sum(), (w @ y) / w.sum()
    wp = np.maximum(w, 0.0)
    sxx = wp @ (x - pu) ** 2 / wp.sum()
    syy = wp @ (y - pv) ** 2 / wp.sum()
    sxy = wp @ ((x - pu) * (y - pv)) / wp.sum()
    diameter = 4.0 * math.sqrt(math.sqrt(max(sxx * syy - sxy * sxy, 1e-12)))
    axis = tag - mean_all
    contrast = math.sqrt(float(axis @ axis))
    axis = free_of_spread(axis[None])[0]
    axis = axis / max(math.sqrt(float(axis @ axis)), 10.0)
    sigma_dn = max(1.2533 * float(np.abs(ring_pix @ axis - (bin_colour @ axis)[rb]).sum()) / n_ring, 0.3)
    k = (sigma_dn / math.sqrt(float(np.median(norm2)))) ** 2 / w.sum() ** 2
    duu, dvv, duv = ((x - pu) ** 2).sum(), ((y - pv) ** 2).sum(), ((x - pu) * (y - pv)).sum()
    nf = noise_floor_px**2
    cov = np.array([[k * duu + nf, k * duv], [k * duv, k * dvv + nf]])
    return u, v, np.array([wax / total, way / total]), diameter, cov, contrast


@pytest.mark.parametrize("model", ["radtan", "equidistant"])
def test_coverage_centroid_equals_the_plain_per_pixel_implementation(model, monkeypatch):
    calib = default_calibration(model)
    lens = LensMap(CameraModel.from_calibration(calib))
    spec = SequenceSpec(
        n_frames=24, seed=5, jpeg_quality=90,
        options=RenderOptions(noise_sigma=2.0, distractors_in_view=3, distractors=6, room_seed=105),
    )
    compared = []
    real = segment._coverage_centroid

    def both(*args):
        blob = real(*args)
        plain = _plain_coverage_centroid(*args)
        assert (blob is None) == (plain is None)
        if blob is not None:  # copied now: find_blobs adds the compression floor to cov_px later
            compared.append(((blob.u, blob.v, blob.xn.copy(), blob.diameter_px, blob.cov_px.copy(), blob.contrast_dn), plain))
        return blob

    monkeypatch.setattr(segment, "_coverage_centroid", both)
    for frame in generate(calib, spec):
        find_blobs(frame.image, lens, SegmentParams())
    assert len(compared) >= 30
    for (bu, bv, bxn, bdiam, bcov, bcontrast), (u, v, xn, diameter, cov, contrast) in compared:
        assert abs(bu - u) < 1e-9 and abs(bv - v) < 1e-9
        np.testing.assert_allclose(bxn, xn, rtol=0, atol=1e-12)
        assert bdiam == pytest.approx(diameter, rel=1e-9)
        np.testing.assert_allclose(bcov, cov, rtol=1e-9, atol=1e-15)
        assert bcontrast == pytest.approx(contrast, rel=1e-12)


def test_closed_form_largest_eigenpair_matches_lapack_and_declines_repeated_eigenvalues():
    rng = np.random.default_rng(7)
    for _ in range(2000):
        x = rng.normal(size=(int(rng.integers(5, 80)), 3)) @ rng.normal(size=(3, 3)) * rng.uniform(0.1, 50)
        cov = x.T @ x / len(x)
        lam, vec = np.linalg.eigh(cov)
        top = segment._largest_eigenpair_3x3(cov)
        assert top is not None
        assert abs(top[0] - lam[2]) <= 1e-12 * lam[2]
        assert abs(abs(float(top[1] @ vec[:, 2])) - 1.0) <= 1e-12
    assert segment._largest_eigenpair_3x3(np.eye(3) * 25.0) is None  # isotropic
    assert segment._largest_eigenpair_3x3(np.diag([4.0, 9.0, 9.0])) is None  # the largest one repeated
    top = segment._largest_eigenpair_3x3(np.diag([9.0, 4.0, 4.0]))  # the smaller one repeated: still defined
    assert top is not None and abs(top[0] - 9.0) < 1e-12 and abs(abs(top[1][0]) - 1.0) < 1e-12
