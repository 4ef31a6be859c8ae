"""Landmark tracks on the simulator's own renderings (``vifuse simulate`` frames, exact truth).

A reported track must follow one static landmark: its detections belong to that landmark
(purity), and a drone's tag -- the other drone flies through the view, and when the detector
cannot pair its tags one of them looks just like a landmark -- is never reported as one.
The variants are those of benchmarks/bench_robustness.py where the single-agent solver got
spurious or identity-switching tracks (before: purity 0.87 with motion blur, 0.93 with the fisheye).
"""

from __future__ import annotations

import pytest

from vifuse_cli.detect.synthetic import score_landmark_tracks
from vifuse_cli.simulate.options import SimulationOptions

COMMON = {"landmarks": 4, "camera_rate": 20.0, "t_static": 1.5}  # bench_robustness.py's COMMON


@pytest.mark.parametrize(
    ("variant", "agent", "options"),
    [
        ("blur", 0, {"blur": 0.02}),
        ("fisheye", 1, {"distortion": "equidistant", "focal": 300.0}),
    ],
)
def test_landmark_tracks_are_pure_and_not_drone_tags(variant, agent, options):
    score = score_landmark_tracks(SimulationOptions(**COMMON, **options), agent=agent, duration=6.0, seed=1)
    s = score.summary()
    assert s["purity"] >= 0.99, (variant, s, score.labels)
    assert s["spurious_tracks"] == 0, (variant, s, score.labels)
    # not pure by reporting nothing: most visible landmark appearances are reported
    assert s["coverage"] >= 0.7, (variant, s)
