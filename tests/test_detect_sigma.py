"""The centroid covariance is calibrated: normalized errors (true - measured) / sigma have unit RMS.

Rendered frames with exact truth (radtan f = 450 px unless said), seeds other than those the floor
(``segment.centroid_floor_px``) was fitted on (41-43). Tags within 2 px of another tag (their red
merges: a bias, not noise) are left out.

- Compression unknown (``compression_step_dn=None``: JPEG 80's step assumed) on JPEG 80 frames.
- Compression known (the JPEG chroma step read from the frame's bytes, as a pipeline does) on
  renderings the floor was not fitted on: other qualities, heavy noise, a dark room, the fisheye.
  Before the compression term (one ``1.0 / d`` floor fitted at JPEG 80) the RMS was 0.2 without JPEG,
  0.7 at JPEG 90 and 1.8 at 50. Motion blur and over-exposure are not modelled (RMS ~1.6: sigma too
  small) and not tested here.
"""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.detect.segment import LensMap, SegmentParams, find_blobs, jpeg_chroma_step
from vifuse_cli.detect.synthetic import SequenceSpec, default_calibration, generate
from vifuse_cli.simulate.render import RenderOptions


def _normalized_errors(
    range_m: tuple[float, float],
    seed: int,
    n_frames: int,
    jpeg_quality: int | None = 80,
    step_known: bool = False,
    model: str = "radtan",
    **render: float,
) -> tuple[np.ndarray, np.ndarray]:
    calib = default_calibration(model)
    lens = LensMap(CameraModel.from_calibration(calib))
    spec = SequenceSpec(n_frames=n_frames, seed=seed, jpeg_quality=jpeg_quality, range_m=range_m,
                        options=RenderOptions(room_seed=seed, **({"noise_sigma": 2.0} | render)))
    z, diam = [], []
    for fr in generate(calib, spec):
        step = (jpeg_chroma_step(fr.jpeg) if fr.jpeg else 0.0) if step_known else None
        blobs, _ = find_blobs(fr.image, lens, SegmentParams(), compression_step_dn=step)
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


@pytest.mark.parametrize(
    ("label", "jpeg_quality", "model", "render"),
    [
        ("jpeg95", 95, "radtan", {}),
        ("jpeg70", 70, "radtan", {}),
        ("jpeg30-noise8", 30, "radtan", {"noise_sigma": 8.0}),
        ("dark-jpeg80", 80, "radtan", {"brightness": 0.4}),
        ("fisheye-jpeg90", 90, "equidistant", {}),
    ],
)
def test_normalized_errors_with_the_compression_known(label, jpeg_quality, model, render):
    runs = [_normalized_errors(rng, seed, 50, jpeg_quality, True, model, **render)
            for rng, seed in (((1.0, 3.5), 51), ((3.0, 8.0), 52), ((0.7, 2.5), 53))]
    z = np.concatenate([z for z, _ in runs])
    assert len(z) >= 100, len(z)
    rms = float(np.sqrt(np.mean(z**2)))
    assert 0.7 <= rms <= 1.4, (label, rms, len(z))
