"""Detector accuracy on rendered frames with exact truth (issue 4's acceptance numbers).

Frames: 640x480, f = 450 px, radtan lens, room background with clutter, sensor noise 2 DN,
no motion blur, JPEG quality 90. Larger runs (more seeds, both lens models, distractors):
benchmarks/bench_detect.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.detect.synthetic import SequenceSpec, default_calibration, score_sequence
from vifuse_cli.simulate.render import RenderOptions


@pytest.fixture(scope="module")
def clean():
    spec = SequenceSpec(
        n_frames=180, seed=5, options=RenderOptions(noise_sigma=2.0, room_seed=1), jpeg_quality=90
    )
    return score_sequence(default_calibration("radtan"), spec)


@pytest.fixture(scope="module")
def distracted():
    spec = SequenceSpec(
        n_frames=90,
        seed=9,
        jpeg_quality=90,
        options=RenderOptions(noise_sigma=2.0, room_seed=2, distractors=6, distractors_in_view=3),
    )
    return score_sequence(default_calibration("radtan"), spec)


def test_centroid_error_for_tags_of_6_px_and_more(clean):
    s = clean.summary(min_diameter_px=6.0)
    assert s["centroid_tags"] >= 120
    assert s["centroid_median_px"] <= 0.1, s
    assert s["centroid_p95_px"] <= 0.3, s


def test_both_tags_found_when_visible(clean):
    s = clean.summary()
    assert s["both_visible_frames"] >= 50
    assert s["both_found_rate"] >= 0.99, (s, clean.modes)
    assert clean.wrong_pairs == 0


def test_tracking_is_the_usual_mode(clean):
    tracking = clean.modes.get("ok/tracking", 0)
    assert tracking >= 0.8 * clean.ok_frames


def test_no_wrong_pairs_with_three_red_distractors_in_view(distracted):
    # issue: <= 0.1 % of frames; on 90 frames that is none
    assert distracted.wrong_pairs == 0, distracted.modes
    assert distracted.ok_frames >= 45


def test_midpoint_bearing_error_and_its_sigma(clean):
    s = clean.summary()
    assert s["bearing_median_deg"] <= 0.02, s
    # sigma_rad is calibrated: for 2D Gaussian errors the median angle is 1.18 sigma per axis
    ratio = np.median(clean.bearing_err_deg) / (1.18 * np.median(clean.bearing_sigma_deg))
    assert 0.5 < ratio < 2.0, ratio


def test_equidistant_lens():
    spec = SequenceSpec(
        n_frames=60, seed=3, options=RenderOptions(noise_sigma=2.0, room_seed=4), jpeg_quality=90
    )
    score = score_sequence(default_calibration("equidistant"), spec)
    s = score.summary()
    assert s["centroid_median_px"] <= 0.1, s
    assert score.wrong_pairs == 0
    assert s["both_found_rate"] >= 0.95, s
