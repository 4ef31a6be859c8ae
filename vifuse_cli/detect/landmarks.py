"""Static landmark tags: associate the round red blobs of every frame into tracks with stable ids.

Single-agent mode observes static red tags (the rig's ``landmarks``; their positions there are
truth for evaluation and are *not* used here). The detector hands over every round red blob of a
frame (:attr:`FrameResult.landmarks`), each marked with ``claim`` when it is, or may be, a target
drone's tag (see :mod:`.detector`). The tracker associates them all -- a drone's tag too, so that
its identity survives the frames where the detector lost the drone -- and reports only the tracks
that are landmarks.

Association per frame (gyro-free; every track is a constant-velocity Kalman filter in the image):

1. Predict every track (position and covariance, white-acceleration process noise ``accel_psd``).
2. Ego-motion correction: the camera's own unexpected motion (an angular acceleration) moves all
   landmarks alike. Confirmed tracks whose nearest candidate is unambiguous (mutual nearest, the
   second candidate at least ``ambiguity_ratio`` times farther, inside ``3 x`` the gate) give one
   innovation each; with two or more, their median shifts every prediction. New tracks (one
   detection, no velocity yet) start with the median velocity of the confirmed tracks.
3. Hungarian assignment on the pixel distance to the (corrected) prediction, inside each track's
   gate (``gate_sigma`` standard deviations of the innovation, at least ``gate_min_px``).
4. Ambiguity splits instead of guessing: an assignment is refused when another candidate lies in
   the track's gate, or another track's gate holds the candidate, at a distance below
   ``ambiguity_ratio x d + ambiguity_px``. The track ends there and the candidate starts a new
   track (a new id): a wrong continuation would merge two landmarks into one feature.
5. Unassigned candidates start tentative tracks. A track is *confirmed* after ``min_hits``
   detections (a tentative one ends at its first miss); a confirmed one ends after ``max_missed``
   missed frames. Ids (``landmark:<id>``) are given at confirmation, in order, and never reused.

Reported: confirmed tracks that are not a drone's tag -- whose detections were claimed as a target's
tag (``claim`` ``"tag"``: in a found pair, or the single tag near a tracked target; ``"pair"``: in a
geometry-consistent pair with another blob) in at most ``max_claimed_fraction`` of their detections
-- with their candidate, or ``None`` (a ``lost`` row) when missed or when this frame's detection
carries any claim (also ``"near"``: near a target's prediction, where a landmark and a drone's tag
cannot be told apart). Measured on ``vifuse simulate`` renderings (6 variants, both drones): the
tag-claimed fraction of drone-tag tracks was 0.57-1.0, of landmark tracks 0-0.09 (one landmark the
detector had paired with a drone's tag: 0.67 before the pairing size test).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

_BIG = 1e9
_TAG_CLAIMS = ("tag", "pair")  # claims that count as evidence of a drone's tag


@dataclass
class _Track:
    """One track's constant-velocity filter (both image axes share the covariance ``P``)."""

    uv: np.ndarray  # (2,) position, px
    velocity: np.ndarray  # (2,) px/s
    P: np.ndarray  # (2, 2) covariance of (position, velocity) per axis
    t_ns: int
    diameter_px: float
    track_id: int | None = None  # given at confirmation
    hits: int = 1
    missed: int = 0
    claimed: int = 0  # detections claimed as a target drone's tag

    def predict(self, t_ns: int, accel_psd: float) -> tuple[np.ndarray, np.ndarray]:
        dt = (t_ns - self.t_ns) * 1e-9
        f = np.array([[1.0, dt], [0.0, 1.0]])
        q = accel_psd * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        return self.uv + self.velocity * dt, f @ self.P @ f.T + q


@dataclass
class LandmarkTracker:
    """Sequential association of landmark candidates (one tracker per observer camera).

    Parameters
    ----------
    max_missed : frames a confirmed track may be missed before it ends.
    min_hits : detections that confirm a track (its id is given then; nothing is reported before).
    gate_min_px : smallest gate radius.
    gate_sigma : gate radius in standard deviations of the predicted innovation.
    accel_psd : white image-acceleration spectral density, px^2/s^3. 2e5 gives a one-frame
        prediction spread of 3 px at 20 Hz (dt^3/3 q): measured image accelerations of landmarks
        seen by the simulator's drones at take-off reach 3000 px/s^2 (8 px per frame^2 at 20 Hz).
    measurement_px : centroid noise of a candidate in the filter.
    new_velocity_px_s : velocity standard deviation of a new track without confirmed tracks to
        take the ego-motion from.
    ambiguity_ratio, ambiguity_px : an alternative within ``ratio x d + px`` makes an association
        ambiguous.
    max_claimed_fraction : a track with more of its detections claimed as a drone's tag is that
        drone's tag, not a landmark.
    """

    max_missed: int = 4
    min_hits: int = 3
    gate_min_px: float = 4.0
    gate_sigma: float = 4.0
    accel_psd: float = 2e5
    measurement_px: float = 0.5
    new_velocity_px_s: float = 200.0
    ambiguity_ratio: float = 2.0
    ambiguity_px: float = 2.0
    max_claimed_fraction: float = 0.25
    tracks: list[_Track] = field(default_factory=list)
    next_id: int = 0

    # ------------------------------------------------------------------ helpers
    def _gate(self, tr: _Track, p: np.ndarray) -> float:
        s = math.sqrt(p[0, 0] + self.measurement_px**2)
        return max(self.gate_min_px, 0.5 * tr.diameter_px, self.gate_sigma * s)

    def _is_landmark(self, tr: _Track) -> bool:
        return tr.hits >= self.min_hits and tr.claimed <= self.max_claimed_fraction * tr.hits

    def _new_track(self, cand: dict[str, Any], t_ns: int, ego_velocity: np.ndarray | None,
                   ego_spread: float) -> _Track:
        r2 = self.measurement_px**2
        if ego_velocity is None:
            vel, sv = np.zeros(2), self.new_velocity_px_s
        else:
            vel, sv = ego_velocity, max(ego_spread, 0.25 * float(np.linalg.norm(ego_velocity)), 30.0)
        tr = _Track(np.array([cand["u"], cand["v"]], float), vel.copy(), np.diag([r2, sv * sv]),
                    int(t_ns), float(cand["diameter_px"]))
        tr.claimed = int(cand.get("claim") in _TAG_CLAIMS)
        return tr

    def _update(self, tr: _Track, uv: np.ndarray, pred: np.ndarray, p: np.ndarray, t_ns: int,
                cand: dict[str, Any]) -> None:
        s = p[0, 0] + self.measurement_px**2
        k = p[:, 0] / s  # gain (position, velocity)
        innov = uv - pred
        tr.uv = pred + k[0] * innov
        tr.velocity = tr.velocity + k[1] * innov
        tr.P = p - np.outer(k, p[0])
        tr.t_ns, tr.missed = int(t_ns), 0
        tr.hits += 1
        tr.diameter_px = float(cand["diameter_px"])
        tr.claimed += int(cand.get("claim") in _TAG_CLAIMS)

    # ------------------------------------------------------------------ one frame
    def step(self, t_ns: int, candidates: list[dict[str, Any]]) -> list[tuple[int, dict[str, Any] | None]]:
        """Associate one frame's candidates (dicts with ``u``, ``v``, ``diameter_px`` and optionally
        ``claim``: ``"tag"`` / ``"near"`` / ``None``).

        Returns ``(track_id, candidate)`` for every reported landmark track detected in this frame
        and ``(track_id, None)`` for reported tracks missed in it (or whose detection is claimed by
        a target), sorted by id.
        """
        n_t, n_c = len(self.tracks), len(candidates)
        uv = np.array([[c["u"], c["v"]] for c in candidates], float).reshape(-1, 2)
        preds = [tr.predict(t_ns, self.accel_psd) for tr in self.tracks]
        pos = np.array([p for p, _ in preds]).reshape(-1, 2)
        gates = np.array([self._gate(tr, p) for tr, (_, p) in zip(self.tracks, preds, strict=True)])
        # the ego-motion comes from the landmark tracks (a drone's tag moves on its own)
        confirmed = np.array([self._is_landmark(tr) for tr in self.tracks], bool)
        ego_velocity, ego_spread = None, 0.0
        if confirmed.any():
            vels = np.array([tr.velocity for tr, c in zip(self.tracks, confirmed, strict=True) if c])
            ego_velocity = np.median(vels, axis=0)
            ego_spread = float(np.median(np.linalg.norm(vels - ego_velocity, axis=1))) * 1.4826
        assigned_t: dict[int, int] = {}
        refused: set[int] = set()
        if n_t and n_c:
            dist = np.linalg.norm(pos[:, None, :] - uv[None, :, :], axis=-1)
            # 2) ego-motion: unambiguous nearest candidates of confirmed tracks
            shift = self._ego_shift(dist, pos, uv, gates, confirmed)
            if shift is not None:
                pos = pos + shift
                dist = np.linalg.norm(pos[:, None, :] - uv[None, :, :], axis=-1)
            # 3) gated assignment
            inside = dist <= gates[:, None]
            cost = np.where(inside, dist, _BIG)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
                if not inside[r, c]:
                    continue
                # 4) ambiguity: another candidate for this track, or another track for this candidate
                limit = self.ambiguity_ratio * dist[r, c] + self.ambiguity_px
                others_c = inside[r] & (dist[r] < limit)
                others_t = inside[:, c] & (dist[:, c] < limit)
                if others_c.sum() > 1 or others_t.sum() > 1:
                    refused.add(r)
                    continue
                assigned_t[r] = c
        out: list[tuple[int, dict[str, Any] | None]] = []
        keep: list[_Track] = []
        used_c: set[int] = set()
        for r, tr in enumerate(self.tracks):
            pred, p = preds[r]  # the state update uses the filter's own prediction
            c = assigned_t.get(r)
            if c is None:
                if r in refused or tr.hits < self.min_hits:
                    continue  # split (its candidates start new tracks) / a tentative track ends
                tr.missed += 1
                if tr.missed > self.max_missed:
                    continue
                tr.uv, tr.P, tr.t_ns = pos[r], p, int(t_ns)  # coasting: with the ego-motion shift
                keep.append(tr)
                if tr.track_id is not None and self._is_landmark(tr):
                    out.append((tr.track_id, None))
                continue
            used_c.add(c)
            self._update(tr, uv[c], pred, p, t_ns, candidates[c])
            keep.append(tr)
            if self._is_landmark(tr):
                if tr.track_id is None:
                    tr.track_id = self.next_id
                    self.next_id += 1
                out.append((tr.track_id, candidates[c] if candidates[c].get("claim") is None else None))
            elif tr.track_id is not None:
                out.append((tr.track_id, None))  # became a drone's tag: reported as lost
        for c, cand in enumerate(candidates):
            if c not in used_c:
                tr = self._new_track(cand, t_ns, ego_velocity, ego_spread)
                keep.append(tr)
                if self._is_landmark(tr):  # min_hits <= 1
                    tr.track_id = self.next_id
                    self.next_id += 1
                    out.append((tr.track_id, cand if cand.get("claim") is None else None))
        self.tracks = keep
        out.sort(key=lambda x: x[0])
        return out

    def _ego_shift(self, dist: np.ndarray, pos: np.ndarray, uv: np.ndarray, gates: np.ndarray,
                   confirmed: np.ndarray) -> np.ndarray | None:
        """Median innovation of the confirmed tracks whose nearest candidate (inside 3 x the gate)
        is unambiguous both ways; None with fewer than two such tracks."""
        innov = []
        n_c = dist.shape[1]
        for r in np.flatnonzero(confirmed).tolist():
            order = np.argsort(dist[r])
            c = int(order[0])
            d1 = dist[r, c]
            if d1 > 3.0 * gates[r]:
                continue
            if n_c > 1 and dist[r, order[1]] < self.ambiguity_ratio * d1 + self.ambiguity_px:
                continue
            col = dist[:, c]
            if int(np.argmin(col)) != r:
                continue
            if np.sum(col < self.ambiguity_ratio * d1 + self.ambiguity_px) > 1:
                continue
            innov.append(uv[c] - pos[r])
        if len(innov) < 2:
            return None
        return np.median(np.array(innov), axis=0)
