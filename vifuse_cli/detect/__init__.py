"""Red-tag detection: camera models, segmentation, pairing, tracking, landmarks, bearings.

``vifuse detect OUT/`` (:func:`detect_dataset`) reads ``OUT/rig.yaml``, ``OUT/frames.parquet`` and
``OUT/camera_info.parquet`` and writes ``OUT/bearings.parquet`` (``schemas/bearings.schema.json``):
one row per frame and target drone, found or not, and one row per frame and live landmark track.

Pipeline per frame (modules):

- :mod:`.camera`: pinhole + radtan (Kalibr; = ROS plumb_bob) / equidistant (Kalibr; = OpenCV
  fisheye); exact Newton undistortion; rays in C and B; centroid covariance -> angular sigma.
- :mod:`.segment`: redness ``R - max(G, B)`` mask (BGR input; survives the hue wrap-around),
  coarse-to-fine connected components, colour floors, shape checks, lens-aware coverage centroid.
- :mod:`.pairing`: two blobs are one drone's tags only if consistent with its tag geometry.
- :mod:`.track`: prediction and search region per target (mode ``tracking``), full frame otherwise.
- :mod:`.landmarks`: unclaimed round blobs -> landmark tracks with stable ids (``landmark:<id>``),
  when the rig has ``landmarks`` (single-agent mode; the positions are truth, not input).
- :mod:`.bearings`: per-tag rays and the pair-midpoint ray in the observer's body frame; the
  bearing starts at the camera centre and points at the bisector of the two tags, which is neither
  the target's body origin nor, when the tags are at different ranges, their 3D midpoint.
- :mod:`.detector`: one frame's search, statuses and overlays; :mod:`.dataset`: streaming,
  process pool, table writing. :mod:`.synthetic`: rendered sequences with truth (tests, benchmarks).

The measurement time is ``t_ns = t_cam + timeshift_cam_imu`` (observer's IMU clock).
"""

from __future__ import annotations

from typing import Any

__all__ = ["detect_dataset"]


def __getattr__(name: str) -> Any:
    # lazy: a pool worker imports vifuse_cli.detect.worker without the dataset side (pandas, scipy)
    if name == "detect_dataset":
        from vifuse_cli.detect.dataset import detect_dataset

        return detect_dataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
