"""The centroid covariance is calibrated: normalized errors (true - measured) / sigma have unit RMS.

Rendered frames with exact truth (JPEG 80, noise 2 DN, radtan, f = 450 px), seeds other than those
``segment.CENTROID_FLOOR_PX2`` was measured on. Tags within 2 px of another tag (their red merges:
a bias, not noise) are left out. Before the floor, the RMS was 2.3-3.7 for tags under 10 px.
"""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.detect.segment import LensMap, SegmentParams, find_blobs
from vifuse_cli.detect.synthetic import SequenceSpec, default_calibration, generate
from vifuse_cli.simulate.render import RenderOptions


def _normalized_errors(range_m: tuple[float, float], seed: int, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    calib = default_calibration("radtan")
    lens = LensMap(CameraModel.from_calibration(calib))
    spec = SequenceSpec(n_frames=n_frames, seed=seed, jpeg_quality=80, range_m=range_m,
                        options=RenderOptions(noise_sigma=2.0, room_seed=seed))
    z, diam = [], []
    for fr in generate(calib, spec):
        blobs, _ = find_blobs(fr.image, lens, SegmentParams())
        for b in blobs:
            for t in fr.truths:
                if not t.fully_visible or np.hypot(b.u - t.u, b.v - t.v) > max(2.0, t.diameter_px / 2):
                    continue
                gap = min((np.hypot(t.u - o.u, t.v - o.v) - (t.diameter_px + o.diameter_px) / 2
                           for o in fr.truths if o is not t and o.in_front), default=np.inf)
                if gap < 2.0:
                    continue
                chol = np.linalg.cholesky(b.cov_px)
                z.append(np.linalg.solve(chol, [t.u - b.u, t.v - b.v]))
                diam.append(t.diameter_px)
    return np.array(z), np.array(diam)


@pytest.fixture(scope="module")
def errors() -> tuple[np.ndarray, np.ndarray]:
    runs = [_normalized_errors(rng, seed, 100) for rng, seed in
            (((1.0, 3.5), 21), ((3.0, 8.0), 22), ((3.0, 8.0), 23), ((1.0, 3.5), 24))]
    return np.concatenate([z for z, _ in runs]), np.concatenate([d for _, d in runs])


@pytest.mark.parametrize(("lo", "hi"), [(2.5, 6.0), (8.0, 40.0)])
def test_normalized_centroid_errors_have_unit_rms(errors, lo, hi):
    z, d = errors
    sel = (d >= lo) & (d < hi)
    assert sel.sum() >= 60, sel.sum()
    rms = float(np.sqrt(np.mean(z[sel] ** 2)))
    assert 0.7 <= rms <= 1.4, (lo, hi, rms, int(sel.sum()))
