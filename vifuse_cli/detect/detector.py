"""Per-frame detection for one observer camera: search, pair, track, and build the rows.

:class:`FrameDetector` is stateful (one per observer camera and stream of consecutive frames):
for each target drone it searches the region around the tracker's prediction first (mode
``tracking``), then the full frame (mode ``full``). Every frame yields one result per target
drone, found or not, with a status:

- ``ok``: a pair of tags consistent with the target's geometry;
- ``out_of_view``: not found, and the track's prediction is outside the image;
- ``rejected:single_tag``: one round red blob where the target was predicted (the other tag hidden);
- ``rejected:no_pair``: round red blobs, but no two consistent with the target's tag geometry (or a
  single one, with no track to say it is the target: the tags seen end-on merge into one blob);
- ``rejected:shape`` / ``rejected:colour`` / ``rejected:size``: red components, none tag-like;
- ``rejected:ambiguous``: several untracked targets and several pairs (identity unknown), or several
  pairs none of which is near the track's prediction (a single far pair is taken as a jump);
- ``lost``: nothing red and tag-like at all.

When landmarks are enabled, the round blobs no target claimed are returned as landmark candidates
(associated into tracks by :mod:`.landmarks`). The full frame is searched every
``landmark_full_every``-th frame (and whenever a target is not found in its region, or nothing
is known yet); in the frames between, only the regions around the predictions of the previous
frame's blobs (:class:`OtherBlobs`) and of the tracked targets are searched, merged where they
overlap. A landmark that comes into view is then picked up at the next full search, at most
``landmark_full_every - 1`` frames late.

Track continuity: the blobs of the previous frame that no target claimed (landmarks, distractors)
are remembered with a constant-velocity prediction (:class:`OtherBlobs`); while a target is tracked,
a candidate pair is refused when one of its blobs lies nearer such a blob's prediction than the
prediction of the tag it would stand for. Without it, a pair whose second tag is hidden slides
onto a static landmark of the right size and distance (measured on sample_data: 21 of 467 found
pairs, all with a landmark; 1 with it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from vifuse_cli.detect.bearings import midpoint_ray, tag_rays
from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.detect.pairing import PairParams, TargetGeometry, pair_candidates
from vifuse_cli.detect.segment import Blob, LensMap, Rejection, SegmentParams, find_blobs
from vifuse_cli.detect.track import PairTrack


@dataclass
class TargetResult:
    """One target in one frame (the future bearings row, plus what the overlay shows)."""

    target: str
    status: str
    mode: str
    blobs: list[Blob] = field(default_factory=list)
    rays_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    bearing_b: np.ndarray | None = None
    sigma_rad: float | None = None
    search_region: tuple[int, int, int, int] | None = None
    prediction: np.ndarray | None = None


@dataclass
class FrameResult:
    t_cam_ns: int
    targets: list[TargetResult]
    landmarks: list[dict[str, Any]]
    rejections: list[Rejection]


class FrameDetector:
    """Detect the target drones' tag pairs (and landmark candidates) in consecutive frames."""

    def __init__(
        self,
        cam: CameraModel,
        targets: list[TargetGeometry],
        landmarks: bool = False,
        segment: SegmentParams | None = None,
        pairing: PairParams | None = None,
        lens: LensMap | None = None,
        landmark_full_every: int = 5,
        compression_step_dn: float | None = None,
    ):
        """``compression_step_dn``: the frames' JPEG chroma quantization step
        (:func:`~vifuse_cli.detect.segment.jpeg_chroma_step` of one frame's bytes; 0 for
        uncompressed frames; None: unknown), for the centroid covariance. It may also be set later
        (attribute of the same name), e.g. from the first frame's bytes."""
        self.cam = cam
        self.lens = lens or LensMap(cam)
        self.targets = targets
        self.landmarks = landmarks
        self.segment = segment or SegmentParams()
        self.pairing = pairing or PairParams()
        self.tracks = {t.name: self._new_track() for t in targets}
        self.f_px = float(np.sqrt(cam.fu * cam.fv))
        self.others = OtherBlobs()
        self.landmark_full_every = max(int(landmark_full_every), 1)
        self.compression_step_dn = compression_step_dn
        self._since_full = 0  # frames since the last full-frame search (landmarks on)

    def _find(
        self, img_bgr: np.ndarray, roi: tuple[int, int, int, int] | None = None
    ) -> tuple[list[Blob], list[Rejection]]:
        return find_blobs(img_bgr, self.lens, self.segment, roi=roi, compression_step_dn=self.compression_step_dn)

    def _new_track(self) -> PairTrack:
        """A target track. With landmarks on, a target coasting on explained misses claims the blobs
        near its prediction (they are not reported as landmarks: one may be its tag), so its track
        ends after ``max_coast`` misses like an unexplained one (a longer coast measured landmark
        coverage 0.63 instead of 0.77 on tests/test_detect_landmarks.py's fisheye)."""
        track = PairTrack()
        if self.landmarks:
            track.max_coast_explained = track.max_coast
        return track

    def reset(self) -> None:
        self.tracks = {t.name: self._new_track() for t in self.targets}
        self.others = OtherBlobs()
        self._since_full = 0

    def _landmark_search(
        self, img_bgr: np.ndarray, t_cam_ns: int
    ) -> tuple[tuple[list[Blob], list[Rejection]], bool]:
        """The blobs of a landmark frame and whether they come from the full frame: the regions
        around the predicted other blobs and tracked targets (merged where they overlap), or the
        full frame every ``landmark_full_every``-th frame, after a reset, or when nothing is predicted."""
        h, w = img_bgr.shape[:2]
        regions: list[list[int]] = []
        if 0 < self._since_full < self.landmark_full_every:
            for u, v, du, dv, d in self.others.predicted(t_cam_ns):
                if not (-d <= u < w + d and -d <= v < h + d):
                    continue
                m = 1.5 * d + 12.0 + 0.5 * math.hypot(du, dv)
                regions.append([math.floor(u - m), math.floor(v - m), math.ceil(u + m) + 1, math.ceil(v + m) + 1])
            for geom in self.targets:
                track = self.tracks[geom.name]
                pred = track.predict(t_cam_ns)
                region = None if pred is None else track.search_region(t_cam_ns, w, h, pred)
                if region is None:
                    regions = []  # a target to look for everywhere
                    break
                regions.append(list(region))
        if not regions:
            self._since_full = 1
            return self._find(img_bgr), True
        self._since_full += 1
        blobs: list[Blob] = []
        rejections: list[Rejection] = []
        for x0, y0, x1, y1 in _merge_boxes(regions, w, h):
            b, r = self._find(img_bgr, roi=(x0, y0, x1, y1))
            blobs.extend(b)
            rejections.extend(r)
        return (blobs, rejections), False

    # ------------------------------------------------------------------ one frame
    def process(self, img_bgr: np.ndarray, t_cam_ns: int) -> FrameResult:
        h, w = img_bgr.shape[:2]
        results: dict[str, TargetResult] = {}
        seen: list[Blob] = []  # every blob found this frame (for the other-blob memory)
        full: tuple[list[Blob], list[Rejection]] | None = None
        whole = False  # ``full`` searched the whole frame
        if self.landmarks:
            full, whole = self._landmark_search(img_bgr, t_cam_ns)
        # 1) tracking: search around each prediction
        explained: dict[str, tuple[list[Blob], list[Rejection], np.ndarray]] = {}  # local evidence of a miss
        for geom in self.targets:
            track = self.tracks[geom.name]
            pred = track.predict(t_cam_ns)
            if pred is None:
                continue
            region = track.search_region(t_cam_ns, w, h, pred)
            if region is None:
                continue
            x0, y0, x1, y1 = region
            if full is not None:
                blobs = [b for b in full[0] if x0 <= b.u < x1 and y0 <= b.v < y1]
                local_rej = [r for r in full[1] if x0 <= r.u < x1 and y0 <= r.v < y1]
            else:
                blobs, local_rej = self._find(img_bgr, roi=region)
                seen.extend(blobs)
            pair, n_pairs = self._best_tracked_pair(blobs, geom, track, t_cam_ns, pred)
            if pair is not None:
                results[geom.name] = self._found(
                    geom, [blobs[pair[0]], blobs[pair[1]]], "tracking", region, pred, t_cam_ns
                )
            elif n_pairs == 0 and self._miss_explained(blobs, local_rej, pred, 2.0 * track.gate_px(), t_cam_ns):
                # red near the prediction and no pair of the target's geometry anywhere in the
                # region (a pair there, off the gate, may be the target moved fast: full search)
                explained[geom.name] = (blobs, local_rej, pred)
        # 2) full frame for the rest; a target whose miss the region explains waits for its
        # re-acquisition period (PairTrack.full_search_due) unless the full frame is searched anyway
        missing = [g for g in self.targets if g.name not in results]
        need_full = [
            g for g in missing if g.name not in explained or self.tracks[g.name].full_search_due()
        ]
        searched_full = whole or bool(need_full)
        if searched_full:
            deferred = []
        else:
            deferred = missing
            missing = []
        used: set[tuple[float, float]] = {(b.u, b.v) for r in results.values() for b in r.blobs}
        if missing or self.landmarks:
            if full is None or (missing and not whole):
                full = self._find(img_bgr)
                if self.landmarks:
                    self._since_full = 1
            blobs, rejections = full
            seen = list(full[0])
        else:
            blobs, rejections = [], []
        for geom in deferred:
            track = self.tracks[geom.name]
            local_blobs, local_rej, pred = explained[geom.name]
            results[geom.name] = self._not_found(
                geom, track, pred, local_blobs, [], local_rej, w, h, t_cam_ns, "tracking", True, False
            )
        free = [k for k, b in enumerate(blobs) if (b.u, b.v) not in used]
        untracked = [g for g in missing if self.tracks[g.name].predict(t_cam_ns) is None]
        for geom in missing:
            track = self.tracks[geom.name]
            pred = track.predict(t_cam_ns)
            cand_blobs = [blobs[k] for k in free]
            pairs = pair_candidates(cand_blobs, geom, self.f_px, self.pairing)
            if pred is not None:
                pairs = [p for p in pairs if self._continues_track(cand_blobs[p.i], cand_blobs[p.j], track, t_cam_ns)]
            chosen = None
            if pred is not None:
                gate = track.gate_px() * 2.0
                scored = [
                    (
                        track.match_cost(
                            np.array(
                                [
                                    [cand_blobs[p.i].u, cand_blobs[p.i].v],
                                    [cand_blobs[p.j].u, cand_blobs[p.j].v],
                                ]
                            ),
                            t_cam_ns,
                        ),
                        p,
                    )
                    for p in pairs
                ]
                near = [s for s in scored if s[0] <= gate]
                if near:
                    chosen = min(near, key=lambda s: s[0])[1]
                elif len(pairs) == 1:  # far from the prediction but the only candidate: a jump
                    chosen = pairs[0]
                    track.uv = None
                elif pairs:
                    track.miss(geom.name in explained)
                    results[geom.name] = TargetResult(
                        geom.name,
                        "rejected:ambiguous",
                        "full",
                        search_region=track.search_region(t_cam_ns, w, h),
                        prediction=pred,
                    )
                    continue
            elif pairs:
                if len(untracked) > 1 and len(pairs) > 1:
                    results[geom.name] = TargetResult(geom.name, "rejected:ambiguous", "full")
                    continue
                chosen = pairs[0]
            if chosen is not None:
                pb = [cand_blobs[chosen.i], cand_blobs[chosen.j]]
                results[geom.name] = self._found(geom, pb, "full", None, pred, t_cam_ns)
                free = [k for k in free if (blobs[k].u, blobs[k].v) not in {(b.u, b.v) for b in pb}]
                continue
            results[geom.name] = self._not_found(
                geom, track, pred, cand_blobs, pairs, rejections, w, h, t_cam_ns, explained=geom.name in explained
            )
        landmark_candidates: list[dict[str, Any]] = []
        if self.landmarks:
            claims = self._claims(blobs, results)
            lm = blobs
            if lm:
                rays, sig, _ = tag_rays(
                    self.cam,
                    np.array([b.xn for b in lm]),
                    np.array([[b.u, b.v] for b in lm]),
                    np.array([b.cov_px for b in lm]),
                )
                for b, r, s, claim in zip(lm, rays, sig, claims, strict=True):
                    landmark_candidates.append(
                        {"u": b.u, "v": b.v, "diameter_px": b.diameter_px, "ray_b": r, "sigma_rad": float(s),
                         "claim": claim}
                    )
        claimed_uv = {(b.u, b.v) for r in results.values() if r.status == "ok" for b in r.blobs}
        # where a tracked target was missed, a blob near its prediction may be one of its tags: it
        # is only kept as a separate object if it already was one in the previous frame
        missed = [(r.prediction, self.tracks[r.target].gate_px()) for r in results.values()
                  if r.status != "ok" and r.prediction is not None]
        self.others.update([b for b in seen if (b.u, b.v) not in claimed_uv], t_cam_ns, missed)
        return FrameResult(
            int(t_cam_ns), [results[g.name] for g in self.targets], landmark_candidates, rejections
        )

    # ------------------------------------------------------------------ helpers
    def _claims(self, blobs: list[Blob], results: dict[str, TargetResult]) -> list[str | None]:
        """Per blob: ``"tag"`` when a target's result holds it (a found pair, or the single tag near
        a tracked target); ``"pair"`` when it forms a pair consistent with a target's tag geometry
        with another blob of the frame (a drone whose pair was not taken: ambiguous, or untracked);
        ``"near"`` when it lies within the gate of a tracked target's predicted tags (a landmark there
        cannot be told from the target's tag); else None."""
        held = {(b.u, b.v) for r in results.values() if r.status in ("ok", "rejected:single_tag")
                for b in r.blobs}
        near = [(r.prediction, self.tracks[r.target].gate_px()) for r in results.values()
                if r.status != "ok" and r.prediction is not None]
        in_pair: set[int] = set()
        for geom in self.targets:
            for p in pair_candidates(blobs, geom, self.f_px, self.pairing):
                in_pair.update((p.i, p.j))
        out: list[str | None] = []
        for k, b in enumerate(blobs):
            if (b.u, b.v) in held:
                out.append("tag")
            elif k in in_pair:
                out.append("pair")
            elif any(float(np.min(np.hypot(p[:, 0] - b.u, p[:, 1] - b.v))) <= g for p, g in near):
                out.append("near")
            else:
                out.append(None)
        return out

    def _best_tracked_pair(
        self, blobs: list[Blob], geom: TargetGeometry, track: PairTrack, t_ns: int, pred: np.ndarray
    ) -> tuple[tuple[int, int] | None, int]:
        """The pair of ``blobs`` that continues the track within its gate (or None), and how many
        pairs of the target's geometry there were."""
        pairs = pair_candidates(blobs, geom, self.f_px, self.pairing)
        best, best_cost = None, track.gate_px()
        for p in pairs:
            if not self._continues_track(blobs[p.i], blobs[p.j], track, t_ns, pred):
                continue
            uv = np.array([[blobs[p.i].u, blobs[p.i].v], [blobs[p.j].u, blobs[p.j].v]])
            c = track.match_cost(uv, t_ns, pred)
            if c <= best_cost:
                best, best_cost = (p.i, p.j), c
        return best, len(pairs)

    def _miss_explained(
        self, blobs: list[Blob], rejections: list[Rejection], pred: np.ndarray, radius: float, t_ns: int
    ) -> bool:
        """Whether the region's red components explain a miss: a rejected red component, or a blob
        that does not continue a separate object of the previous frame (:class:`OtherBlobs`: a
        landmark or distractor there is no evidence of the target), within ``radius`` px of a
        predicted tag."""
        (p0, q0), (p1, q1) = pred.tolist()
        near = [c for c in (*blobs, *rejections)
                if math.hypot(c.u - p0, c.v - q0) <= radius or math.hypot(c.u - p1, c.v - q1) <= radius]
        if not near or not self.others.blobs:
            return bool(near)
        d_other, gate = self.others.nearest(np.array([[c.u, c.v] for c in near]), t_ns)
        return any(
            isinstance(c, Rejection) or d > g for c, d, g in zip(near, d_other.tolist(), gate.tolist(), strict=True)
        )

    def _continues_track(
        self, a: Blob, b: Blob, track: PairTrack, t_ns: int, pred: np.ndarray | None = None
    ) -> bool:
        """Track continuity: neither blob of a candidate pair may be the continuation of a blob that
        was a separate object (not the target's tags) in the previous frame, i.e. lie nearer that
        blob's prediction (within its gate) than the prediction of the tag it would replace. Stops
        the pair from sliding onto a static landmark or a distractor when one tag is hidden.
        ``pred``: the track's prediction at ``t_ns`` if already known."""
        if not self.others.blobs:
            return True
        if pred is None:
            pred = track.predict(t_ns)
            if pred is None:
                return True
        (p0, q0), (p1, q1) = pred.tolist()
        s0, s1 = math.hypot(a.u - p0, a.v - q0), math.hypot(b.u - p1, b.v - q1)
        c0, c1 = math.hypot(a.u - p1, a.v - q1), math.hypot(b.u - p0, b.v - q0)
        d_own = (s0, s1) if s0 + s1 <= c0 + c1 else (c0, c1)
        d_other, gate = self.others.nearest(np.array([[a.u, a.v], [b.u, b.v]]), t_ns)
        return not any(do < dn and do <= g for do, dn, g in zip(d_other.tolist(), d_own, gate.tolist(), strict=True))

    def _found(
        self, geom: TargetGeometry, pair: list[Blob], mode: str, region, pred, t_ns: int
    ) -> TargetResult:
        pair = sorted(pair, key=lambda b: b.u)
        uv = np.array([[b.u, b.v] for b in pair])
        rays, _sig, cov_b = tag_rays(self.cam, np.array([b.xn for b in pair]), uv, [b.cov_px for b in pair])
        bearing, sigma = midpoint_ray(rays, cov_b)
        self.tracks[geom.name].update(uv, sum(b.diameter_px for b in pair) / len(pair), t_ns)
        return TargetResult(geom.name, "ok", mode, pair, rays, bearing, sigma, region, pred)

    def _not_found(
        self,
        geom: TargetGeometry,
        track: PairTrack,
        pred,
        blobs: list[Blob],
        pairs,
        rejections,
        w: int,
        h: int,
        t_ns: int,
        mode: str = "full",
        explained: bool = False,
        searched_full: bool = True,
    ) -> TargetResult:
        """The row of a target not found: ``blobs``/``rejections`` are what the search (``mode``: the
        full frame, or only the tracking region) found; ``explained``/``searched_full`` go to
        :meth:`PairTrack.miss`."""
        region = track.search_region(t_ns, w, h)
        track.miss(explained, searched_full)
        if pred is not None and np.all(
            (pred[:, 0] < 0) | (pred[:, 0] >= w) | (pred[:, 1] < 0) | (pred[:, 1] >= h)
        ):
            return TargetResult(geom.name, "out_of_view", mode, search_region=region, prediction=pred)
        if pred is not None:
            near = [
                b for b in blobs if np.min(np.linalg.norm(pred - [b.u, b.v], axis=1)) <= 2 * track.gate_px()
            ]
            if len(near) == 1:
                b = near[0]
                rays, sig, _ = tag_rays(self.cam, b.xn[None], np.array([[b.u, b.v]]), b.cov_px[None])
                return TargetResult(
                    geom.name, "rejected:single_tag", mode, [b], rays, None, None, region, pred
                )
        if blobs:
            return TargetResult(geom.name, "rejected:no_pair", mode, search_region=region, prediction=pred)
        if rejections:
            reasons = sorted({r.reason for r in rejections})
            return TargetResult(
                geom.name, f"rejected:{reasons[0]}", mode, search_region=region, prediction=pred
            )
        return TargetResult(geom.name, "lost", mode, search_region=region, prediction=pred)


class OtherBlobs:
    """The blobs of the previous frame that no target claimed (landmarks, distractors, single tags),
    with a constant-velocity prediction from their nearest predecessor."""

    def __init__(self) -> None:
        self.blobs: list[tuple[float, float, float, float, float]] = []  # u, v, du/dt, dv/dt, diameter
        self.t_ns: int | None = None

    def predicted(self, t_ns: int) -> list[tuple[float, float, float, float, float]]:
        """``(u, v, du, dv, diameter)`` per blob: its predicted position at ``t_ns`` and its motion
        (px) since the previous frame's time."""
        dt = 0.0 if self.t_ns is None else (t_ns - self.t_ns) * 1e-9
        return [(u + vu * dt, v + vv * dt, vu * dt, vv * dt, d) for u, v, vu, vv, d in self.blobs]

    def predict(self, t_ns: int) -> np.ndarray:
        arr = np.array(self.blobs, float).reshape(-1, 5)
        dt = 0.0 if self.t_ns is None else (t_ns - self.t_ns) * 1e-9
        return arr[:, :2] + arr[:, 2:4] * dt

    def nearest(self, uv: np.ndarray, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Distance of each point to the nearest predicted other blob, and that blob's gate
        (its diameter + 4 px)."""
        pred = self.predict(t_ns)
        d = np.linalg.norm(uv[:, None, :] - pred[None], axis=-1)
        k = d.argmin(axis=1)
        gate = np.array(self.blobs, float)[k, 4] + 4.0
        return d[np.arange(len(uv)), k], gate

    def update(self, blobs: list[Blob], t_ns: int, missed: list[tuple[np.ndarray, float]]) -> None:
        """The unclaimed ``blobs`` of this frame become the others. A blob within the gate of a
        missed target's predicted tags (``missed``: (prediction (2, 2), gate px)) is kept only if it
        continues an other of the previous frame (else it may be that target's tag)."""
        new = []
        known = bool(self.blobs) and self.t_ns is not None and t_ns > self.t_ns
        if known:
            prev = self.predict(t_ns)
            old = np.array(self.blobs, float)
            dt = (t_ns - self.t_ns) * 1e-9  # type: ignore[operator]
        for b in blobs:
            vel = None
            if known:
                d = np.linalg.norm(prev - [b.u, b.v], axis=1)
                k = int(d.argmin())
                if d[k] <= old[k, 4] + 4.0:
                    vel = ((b.u - old[k, 0]) / dt, (b.v - old[k, 1]) / dt)
            if vel is None:
                if any(np.min(np.linalg.norm(pred - [b.u, b.v], axis=1)) <= gate for pred, gate in missed):
                    continue
                vel = (0.0, 0.0)
            new.append((b.u, b.v, vel[0], vel[1], b.diameter_px))
        self.blobs = new
        self.t_ns = int(t_ns)


def _merge_boxes(boxes: list[list[int]], width: int, height: int) -> list[tuple[int, int, int, int]]:
    """Boxes ``[x0, y0, x1, y1]`` clipped to the image, overlapping ones (or within 8 px) merged into
    their union until none overlap (a blob is searched once, and whole)."""
    out = [[max(b[0], 0), max(b[1], 0), min(b[2], width), min(b[3], height)] for b in boxes]
    out = [b for b in out if b[2] - b[0] >= 4 and b[3] - b[1] >= 4]
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                if a[0] < b[2] + 8 and b[0] < a[2] + 8 and a[1] < b[3] + 8 and b[1] < a[3] + 8:
                    out[i] = [min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])]
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return [tuple(b) for b in out]  # type: ignore[misc]


def draw_overlay(img_bgr: np.ndarray, result: FrameResult, label: str = "") -> np.ndarray:
    """A copy of the frame with detections (green), landmark candidates (yellow), rejected red
    components (red x), search regions (blue) and predictions (magenta +), and a status line."""
    out = img_bgr.copy()
    for r in result.rejections:
        c = (int(round(r.u)), int(round(r.v)))
        cv2.drawMarker(out, c, (0, 0, 255), cv2.MARKER_TILTED_CROSS, 8, 1)
    for lm in result.landmarks:
        cv2.circle(
            out, (int(round(lm["u"])), int(round(lm["v"]))), int(lm["diameter_px"] / 2 + 3), (0, 255, 255), 1
        )
    lines = [label] if label else []
    for tr in result.targets:
        if tr.search_region is not None:
            x0, y0, x1, y1 = tr.search_region
            cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), (255, 128, 0), 1)
        if tr.prediction is not None:
            for p in tr.prediction:
                if np.all(np.isfinite(p)):
                    cv2.drawMarker(
                        out, (int(round(p[0])), int(round(p[1]))), (255, 0, 255), cv2.MARKER_CROSS, 10, 1
                    )
        colour = (0, 255, 0) if tr.status == "ok" else (0, 165, 255)
        for b in tr.blobs:
            cv2.circle(out, (int(round(b.u)), int(round(b.v))), int(b.diameter_px / 2 + 4), colour, 1)
        if tr.status == "ok" and len(tr.blobs) == 2:
            p0 = (int(round(tr.blobs[0].u)), int(round(tr.blobs[0].v)))
            p1 = (int(round(tr.blobs[1].u)), int(round(tr.blobs[1].v)))
            cv2.line(out, p0, p1, colour, 1)
        lines.append(f"{tr.target}: {tr.status} ({tr.mode})")
    for k, text in enumerate(lines):
        cv2.putText(out, text, (6, 16 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(
            out, text, (6, 16 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA
        )
    return out
