"""Tracking a target's tag pair in the image: constant-velocity prediction and a search region.

The tracker keeps the last image positions of the two tags and their velocities (px/s). Each
frame it predicts where the tags are; the detector searches the region around the prediction first
(mode ``tracking``) and falls back to the full frame (mode ``full``). After ``max_coast`` frames
without a detection the prediction is dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PairTrack:
    """State of one target's track in one camera."""

    max_coast: int = 5
    uv: np.ndarray | None = None  # (2, 2) last tag centroids (sorted by u)
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    diameter_px: float = 0.0
    t_ns: int | None = None
    misses: int = 0

    @property
    def active(self) -> bool:
        return self.uv is not None and self.misses <= self.max_coast

    def predict(self, t_ns: int) -> np.ndarray | None:
        """Predicted (2, 2) tag positions at ``t_ns``, or None without an active track."""
        if not self.active or self.t_ns is None:
            return None
        dt = (t_ns - self.t_ns) * 1e-9
        return self.uv + self.velocity * dt

    def search_region(self, t_ns: int, width: int, height: int) -> tuple[int, int, int, int] | None:
        """(x0, y0, x1, y1) around the prediction: the pair's extent plus a margin that grows with the
        tag size, the speed and the number of missed frames."""
        pred = self.predict(t_ns)
        if pred is None:
            return None
        dt = (t_ns - (self.t_ns or t_ns)) * 1e-9
        speed = float(np.max(np.linalg.norm(self.velocity, axis=1))) * abs(dt)
        margin = 2.0 * self.diameter_px + 12.0 + 0.5 * speed + 10.0 * self.misses
        x0, y0 = pred.min(axis=0) - margin
        x1, y1 = pred.max(axis=0) + margin
        x0, y0 = max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0)
        x1, y1 = min(int(np.ceil(x1)) + 1, width), min(int(np.ceil(y1)) + 1, height)
        if x1 - x0 < 4 or y1 - y0 < 4:
            return None
        return x0, y0, x1, y1

    def gate_px(self) -> float:
        return 1.5 * self.diameter_px + 8.0 + 8.0 * self.misses

    def match_cost(self, uv_pair: np.ndarray, t_ns: int) -> float:
        """Mean distance (px) of a candidate pair to the prediction (best of the two tag orders)."""
        pred = self.predict(t_ns)
        if pred is None:
            return 0.0
        a = np.linalg.norm(uv_pair - pred, axis=1).mean()
        b = np.linalg.norm(uv_pair[::-1] - pred, axis=1).mean()
        return float(min(a, b))

    def update(self, uv_pair: np.ndarray, diameter_px: float, t_ns: int) -> None:
        uv_pair = np.asarray(uv_pair, float)
        if self.uv is not None and self.t_ns is not None and self.misses <= self.max_coast:
            dt = (t_ns - self.t_ns) * 1e-9
            prev = self.uv
            # keep tag identity: match to the previous order
            if (
                np.linalg.norm(uv_pair[::-1] - prev, axis=1).sum()
                < np.linalg.norm(uv_pair - prev, axis=1).sum()
            ):
                prev = prev[::-1]
            if dt > 0:
                vel = (uv_pair - prev) / dt
                self.velocity = 0.5 * self.velocity + 0.5 * vel if self.misses == 0 else vel
        else:
            self.velocity = np.zeros((2, 2))
        self.uv = uv_pair
        self.diameter_px = float(diameter_px)
        self.t_ns = int(t_ns)
        self.misses = 0

    def miss(self) -> None:
        self.misses += 1
        if self.misses > self.max_coast:
            self.uv = None
            self.velocity = np.zeros((2, 2))
