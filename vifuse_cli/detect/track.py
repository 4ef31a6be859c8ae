"""Tracking a target's tag pair in the image: constant-velocity prediction and a search region.

The tracker keeps the last image positions of the two tags and their velocities (px/s). Each
frame it predicts where the tags are; the detector searches the region around the prediction first
(mode ``tracking``) and falls back to the full frame (mode ``full``).

Re-acquisition: a miss is *explained* when the region holds red components near the predicted
tags (the two tags merged into one blob when the drone is seen end-on, one tag hidden, a tag
rejected for its shape): the target is most likely still there. The detector then searches the
full frame only every ``reacquire_every``-th consecutive miss (a target that did leave is found at
most ``reacquire_every - 1`` frames late), and the track survives up to ``max_coast_explained``
explained misses; after ``max_coast`` misses with nothing red near the prediction it is dropped.
The region and the gate grow with the misses up to ``max_coast`` of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class PairTrack:
    """State of one target's track in one camera."""

    max_coast: int = 5
    max_coast_explained: int = 30
    reacquire_every: int = 4
    uv: np.ndarray | None = None  # (2, 2) last tag centroids (sorted by u)
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    diameter_px: float = 0.0
    t_ns: int | None = None
    misses: int = 0  # consecutive frames without the pair
    unexplained: int = 0  # of these, frames with nothing red near the prediction
    since_full: int = 0  # consecutive misses since the last full-frame search

    @property
    def active(self) -> bool:
        return self.uv is not None

    def full_search_due(self) -> bool:
        """After an explained miss in the region: whether this frame's full-frame search is due
        (every ``reacquire_every``-th consecutive miss)."""
        return self.since_full + 1 >= self.reacquire_every

    def predict(self, t_ns: int) -> np.ndarray | None:
        """Predicted (2, 2) tag positions at ``t_ns``, or None without an active track."""
        if not self.active or self.t_ns is None:
            return None
        dt = (t_ns - self.t_ns) * 1e-9
        return self.uv + self.velocity * dt

    def search_region(
        self, t_ns: int, width: int, height: int, pred: np.ndarray | None = None
    ) -> tuple[int, int, int, int] | None:
        """(x0, y0, x1, y1) around the prediction (``pred``: :meth:`predict` at ``t_ns`` if already
        known): the pair's extent plus a margin that grows with the tag size, the speed and the
        number of missed frames."""
        if pred is None:
            pred = self.predict(t_ns)
            if pred is None:
                return None
        dt = (t_ns - (self.t_ns or t_ns)) * 1e-9
        (vx0, vy0), (vx1, vy1) = self.velocity.tolist()
        speed = max(math.hypot(vx0, vy0), math.hypot(vx1, vy1)) * abs(dt)
        margin = 2.0 * self.diameter_px + 12.0 + 0.5 * speed + 10.0 * min(self.misses, self.max_coast)
        (u0, v0), (u1, v1) = pred.tolist()
        x0, y0 = max(math.floor(min(u0, u1) - margin), 0), max(math.floor(min(v0, v1) - margin), 0)
        x1 = min(math.ceil(max(u0, u1) + margin) + 1, width)
        y1 = min(math.ceil(max(v0, v1) + margin) + 1, height)
        if x1 - x0 < 4 or y1 - y0 < 4:
            return None
        return x0, y0, x1, y1

    def gate_px(self) -> float:
        return 1.5 * self.diameter_px + 8.0 + 8.0 * min(self.misses, self.max_coast)

    def match_cost(self, uv_pair: np.ndarray, t_ns: int, pred: np.ndarray | None = None) -> float:
        """Mean distance (px) of a candidate pair to the prediction (best of the two tag orders);
        ``pred``: :meth:`predict` at ``t_ns`` if already known."""
        if pred is None:
            pred = self.predict(t_ns)
            if pred is None:
                return 0.0
        (a0, b0), (a1, b1) = np.asarray(uv_pair, float).tolist()
        (p0, q0), (p1, q1) = pred.tolist()
        straight = 0.5 * (math.hypot(a0 - p0, b0 - q0) + math.hypot(a1 - p1, b1 - q1))
        crossed = 0.5 * (math.hypot(a1 - p0, b1 - q0) + math.hypot(a0 - p1, b0 - q1))
        return min(straight, crossed)

    def update(self, uv_pair: np.ndarray, diameter_px: float, t_ns: int) -> None:
        uv_pair = np.asarray(uv_pair, float)
        if self.uv is not None and self.t_ns is not None:
            dt = (t_ns - self.t_ns) * 1e-9
            prev = self.uv
            # keep tag identity: match to the previous order
            (a0, b0), (a1, b1) = uv_pair.tolist()
            (p0, q0), (p1, q1) = prev.tolist()
            if math.hypot(a1 - p0, b1 - q0) + math.hypot(a0 - p1, b0 - q1) < math.hypot(
                a0 - p0, b0 - q0
            ) + math.hypot(a1 - p1, b1 - q1):
                prev = prev[::-1]
            if dt > 0:
                vel = (uv_pair - prev) / dt
                self.velocity = 0.5 * self.velocity + 0.5 * vel if self.misses == 0 else vel
        else:
            self.velocity = np.zeros((2, 2))
        self.uv = uv_pair
        self.diameter_px = float(diameter_px)
        self.t_ns = int(t_ns)
        self.misses = self.unexplained = self.since_full = 0

    def miss(self, explained: bool = False, searched_full: bool = True) -> None:
        """A frame without the pair: ``explained`` when red components lay near the prediction,
        ``searched_full`` when the full frame was searched too."""
        self.misses += 1
        self.unexplained += 0 if explained else 1
        self.since_full = 0 if searched_full else self.since_full + 1
        if self.unexplained > self.max_coast or self.misses > self.max_coast_explained:
            self.uv = None
            self.velocity = np.zeros((2, 2))
            self.misses = self.unexplained = self.since_full = 0
