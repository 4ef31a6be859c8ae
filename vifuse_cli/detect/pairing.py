"""Pairing: which two round red blobs are one drone's tags.

Geometry (rig): the target's tags are balls of diameter ``D`` whose centres are ``s`` apart
(the largest spacing among its tags). Seen from range ``r``, each tag subtends about ``D / r`` and
the pair at most ``s / r``, so the angular separation of the two blobs relative to their angular
size cannot exceed ``s / D`` (plus measurement slack), and the two sizes differ at most by the
depth ratio ``(r + s/2) / (r - s/2)``. Angles are measured between the undistorted rays, so the
test holds across the whole lens.

The size test is on the *difference* of the measured diameters: the detector's diameter carries an
additive bias shared by neighbouring blobs (blur, JPEG: measured on ``vifuse simulate`` frames,
+0.7 to +1.0 px in focus, blurred and fisheye, -0.5 px in a dark room) and a per-blob spread of
0.2-0.4 px (sd). So ``d_big - d_small <= (depth_ratio - 1)(1 + size_slack) d_small + size_noise_px``
with ``size_noise_px = 1.5`` (about 3 sd of the difference of two diameters). A ratio test with a
slack of ``1.5 px / d`` on each size, as before, let a 3.6 px tag pair with a 5.8 px landmark or
distractor beside it (the wrong pairs of benchmarks/bench_detect.py and of the fisheye landmarks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from vifuse_cli.detect.segment import Blob


@dataclass(frozen=True)
class TargetGeometry:
    """A target drone's tag geometry from the rig."""

    name: str
    tags_b: np.ndarray  # (K, 3)
    tag_diameter: float

    @cached_property
    def spacing(self) -> float:
        t = np.asarray(self.tags_b, float)
        if len(t) < 2:
            return 0.0
        d = np.linalg.norm(t[:, None] - t[None], axis=-1)
        return float(d.max())


@dataclass(frozen=True)
class PairParams:
    """Tolerances of the pair test. ``range_min``/``range_max`` bound plausible target ranges (m)."""

    spacing_slack: float = 0.25  # relative slack on s / D
    size_slack: float = 0.25  # relative slack on the depth ratio's excess over 1
    size_noise_px: float = 1.5  # allowance on the difference of the two measured diameters (px)
    range_min: float = 0.15
    range_max: float = 30.0


@dataclass
class Pair:
    i: int
    j: int
    score: float  # lower is better


def blob_angle_diameter(blob: Blob, f_px: float) -> float:
    """Angular diameter (rad) of a blob: pixel diameter over the local focal length."""
    return blob.diameter_px / f_px


def _ray(blob: Blob) -> tuple[float, float, float]:
    x, y = blob.xn.tolist()
    n = math.sqrt(x * x + y * y + 1.0)
    return x / n, y / n, 1.0 / n


def pair_candidates(
    blobs: list[Blob], geom: TargetGeometry, f_px: float, params: PairParams, exclude: set[int] | None = None
) -> list[Pair]:
    """All blob pairs consistent with the target's geometry, best first (Python floats: a handful of
    blobs per search)."""
    exclude = exclude or set()
    s, d3 = geom.spacing, geom.tag_diameter
    if s <= 0 or len(blobs) < 2:
        return []
    rays = [_ray(b) for b in blobs]
    diam = [b.diameter_px for b in blobs]
    ang_d = [d / f_px for d in diam]
    max_ratio = s / d3
    out: list[Pair] = []
    for i in range(len(blobs)):
        if i in exclude:
            continue
        xi, yi, zi = rays[i]
        for j in range(i + 1, len(blobs)):
            if j in exclude:
                continue
            dm = 0.5 * (ang_d[i] + ang_d[j])
            rng = d3 / max(dm, 1e-9)
            if not (params.range_min <= rng <= params.range_max):
                continue
            xj, yj, zj = rays[j]
            sep = math.acos(min(max(xi * xj + yi * yj + zi * zj, -1.0), 1.0))
            # measurement slack: ~1 px on each size
            slack_px = 1.5 / max(min(diam[i], diam[j]), 1.0)
            ratio = sep / dm
            if ratio > max_ratio * (1 + params.spacing_slack) + slack_px * max_ratio or ratio < 0.8:
                continue
            big, small = max(diam[i], diam[j]), min(diam[i], diam[j])
            depth_ratio = (rng + s / 2) / (rng - s / 2) if rng > s / 2 else math.inf
            if big - small > (depth_ratio - 1) * (1 + params.size_slack) * small + params.size_noise_px:
                continue
            out.append(Pair(i, j, abs(math.log(big / small))))
    out.sort(key=lambda p: p.score)
    return out
