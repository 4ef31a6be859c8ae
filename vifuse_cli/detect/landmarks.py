"""Static landmark tags: associate the round red blobs no drone claimed into tracks with stable ids.

Single-agent mode observes static red tags (the rig's ``landmarks``; their positions there are
truth for evaluation and are *not* used here). Each frame's unclaimed blobs are matched to the
existing tracks by their predicted image position (constant velocity in the image), one-to-one
(Hungarian assignment on distance) inside a gate; unmatched blobs start new tracks with the next
id; a track not seen for ``max_missed`` frames ends (its id is never reused). Bearings rows get
``target = 'landmark:<id>'``; a live track that is missed in a frame gets a ``lost`` row.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass
class _Track:
    track_id: int
    uv: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    diameter_px: float = 0.0
    t_ns: int = 0
    missed: int = 0
    hits: int = 1


@dataclass
class LandmarkTracker:
    """Sequential association of landmark candidates (one tracker per observer camera)."""

    max_missed: int = 10
    gate_min_px: float = 10.0
    tracks: list[_Track] = field(default_factory=list)
    next_id: int = 0

    def _predict(self, tr: _Track, t_ns: int) -> np.ndarray:
        return tr.uv + tr.velocity * (t_ns - tr.t_ns) * 1e-9

    def step(self, t_ns: int, candidates: list[dict[str, Any]]) -> list[tuple[int, dict[str, Any] | None]]:
        """Associate one frame's candidates (dicts with ``u``, ``v``, ``diameter_px``).

        Returns ``(track_id, candidate)`` for every matched or new track and ``(track_id, None)``
        for live tracks missed in this frame, sorted by id.
        """
        out: list[tuple[int, dict[str, Any] | None]] = []
        uv = np.array([[c["u"], c["v"]] for c in candidates], float).reshape(-1, 2)
        assigned_c: set[int] = set()
        assigned_t: set[int] = set()
        if self.tracks and len(candidates):
            pred = np.array([self._predict(t, t_ns) for t in self.tracks])
            dist = np.linalg.norm(pred[:, None, :] - uv[None, :, :], axis=-1)
            gate = np.array(
                [
                    max(self.gate_min_px, 2.0 * t.diameter_px)
                    + 10.0 * t.missed
                    + 0.3 * np.linalg.norm(t.velocity) * abs(t_ns - t.t_ns) * 1e-9
                    for t in self.tracks
                ]
            )
            cost = np.where(dist <= gate[:, None], dist, 1e6)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] >= 1e6:
                    continue
                tr = self.tracks[r]
                dt = (t_ns - tr.t_ns) * 1e-9
                if dt > 0:
                    vel = (uv[c] - tr.uv) / dt
                    tr.velocity = vel if tr.hits == 1 else 0.5 * tr.velocity + 0.5 * vel
                tr.uv, tr.t_ns, tr.missed = uv[c], t_ns, 0
                tr.diameter_px = float(candidates[c]["diameter_px"])
                tr.hits += 1
                assigned_c.add(int(c))
                assigned_t.add(int(r))
                out.append((tr.track_id, candidates[c]))
        keep = []
        for k, tr in enumerate(self.tracks):
            if k not in assigned_t:
                tr.missed += 1
                if tr.missed > self.max_missed:
                    continue
                out.append((tr.track_id, None))
            keep.append(tr)
        self.tracks = keep
        for c, cand in enumerate(candidates):
            if c in assigned_c:
                continue
            tr = _Track(self.next_id, uv[c], diameter_px=float(cand["diameter_px"]), t_ns=t_ns)
            self.next_id += 1
            self.tracks.append(tr)
            out.append((tr.track_id, cand))
        out.sort(key=lambda x: x[0])
        return out
