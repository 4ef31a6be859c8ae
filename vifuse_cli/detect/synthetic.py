"""Synthetic observer-target sequences with exact truth, for the detector's tests and benchmarks.

An observer drone hovers with a slow yaw/pitch sway in the room; the target drone flies a smooth
path in front of it (range ``range_m``), turning about its vertical axis so that the tags'
foreshortening and depth ratio change. Frames come from :func:`vifuse_cli.simulate.render.render_frame`;
the truth per frame is the exact projection of every tag and the true per-tag and midpoint rays in
the observer's body frame.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from vifuse_cli.geometry import so3_exp
from vifuse_cli.io.rig import CameraCalibration
from vifuse_cli.simulate.render import RenderOptions, TagTruth, render_frame

TAGS_B = np.array([[0.10, 0.0, 0.03], [-0.10, 0.0, 0.03]])
# camera looking along the body x axis: C z = B x, C x = -B y, C y = -B z
R_B_C_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def default_calibration(model: str = "radtan", f: float = 450.0) -> CameraCalibration:
    """640x480, f = 450 px, a mild real-looking lens; camera 3 cm ahead of the IMU, looking forward."""
    t_c_b = np.eye(4)
    t_c_b[:3, :3] = R_B_C_FORWARD.T
    t_c_b[:3, 3] = -R_B_C_FORWARD.T @ np.array([0.03, 0.0, 0.01])
    if model == "radtan":
        dist: tuple[float, ...] = (-0.12, 0.03, 0.0004, -0.0003)
    elif model == "equidistant":
        dist = (0.01, -0.004, 0.001, -0.0002)
    else:
        dist = ()
    return CameraCalibration(
        (f, f * 1.002, 321.3, 239.1), model, dist, (640, 480), T_cam_imu=t_c_b, timeshift_cam_imu=0.004
    )


@dataclass
class SyntheticFrame:
    t_ns: int
    image: np.ndarray  # BGR, or None when jpeg only
    jpeg: bytes | None
    truths: list[TagTruth]
    T_W_B_observer: np.ndarray
    T_W_B_target: np.ndarray
    tag_rays_b: np.ndarray  # (K, 3) true rays from the camera centre to the tag centres, in B
    midpoint_ray_b: np.ndarray  # normalize(sum of the true tag rays)
    # per truth (same order as ``truths``): the tag's disc comes within TOUCH_PX of a red
    # distractor in the image (their red regions merge); all False without distractors
    touches_distractor: list[bool] = field(default_factory=list)


@dataclass
class SequenceSpec:
    n_frames: int = 100
    fps: float = 30.0
    range_m: tuple[float, float] = (1.0, 4.0)
    lateral_m: float = 1.2  # target sweeps +- this across the view at mid range
    options: RenderOptions = field(default_factory=lambda: RenderOptions(noise_sigma=2.0))
    jpeg_quality: int | None = 90
    landmarks_w: np.ndarray | None = None
    landmark_diameter: float = 0.06
    seed: int = 0
    keep_image: bool = True


def _pose(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def generate(calib: CameraCalibration, spec: SequenceSpec) -> Iterator[SyntheticFrame]:
    """Yield the frames of one sequence (deterministic from ``spec.seed``)."""
    rng = np.random.default_rng(spec.seed)
    phase = rng.uniform(0, 2 * np.pi, 6)
    t_c_b = np.asarray(calib.T_cam_imu, float)
    t_b_c = np.linalg.inv(t_c_b)
    obs_p = np.array([-2.2, rng.uniform(-0.5, 0.5), 1.2])
    r_min, r_max = spec.range_m
    for k in range(spec.n_frames):
        t = k / spec.fps
        yaw_o = 0.15 * np.sin(0.7 * t + phase[0])
        pitch_o = 0.05 * np.sin(1.1 * t + phase[1])
        r_w_bo = so3_exp(np.array([0.0, 0.0, yaw_o])) @ so3_exp(np.array([0.0, pitch_o, 0.0]))
        t_w_bo = _pose(r_w_bo, obs_p)
        rng_m = 0.5 * (r_min + r_max) + 0.5 * (r_max - r_min) * np.sin(1.1 * t + phase[2])
        lateral = spec.lateral_m * np.sin(0.5 * t + phase[3]) * rng_m / 2.5
        height = (-0.12 + 0.2 * np.sin(0.6 * t + phase[4])) * rng_m / 2.5  # mostly seen from above
        p_target = obs_p + r_w_bo @ np.array([rng_m, lateral, height])
        yaw_t = 0.9 * t + phase[5]
        roll_t = 0.1 * np.sin(1.3 * t)
        t_w_bt = _pose(so3_exp(np.array([0.0, 0.0, yaw_t])) @ so3_exp(np.array([roll_t, 0.0, 0.0])), p_target)
        t_w_c = t_w_bo @ t_b_c
        drones = [
            {"name": "bravo", "T_W_B": t_w_bt, "tags_b": TAGS_B, "tag_diameter": 0.04, "body_size": 0.10}
        ]
        with_distractors = spec.options.distractors > 0 or spec.options.distractors_in_view > 0
        if with_distractors:  # same draws as the frame itself
            rng_copy = np.random.default_rng()
            rng_copy.bit_generator.state = rng.bit_generator.state
        img, truths = render_frame(
            calib, t_w_c, drones, spec.landmarks_w, spec.landmark_diameter, rng, spec.options
        )
        touches = [False] * len(truths)
        if with_distractors:
            touches = _touching_distractors(calib, t_w_c, drones, spec, rng_copy, truths)
        jpeg = None
        if spec.jpeg_quality:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(spec.jpeg_quality)])
            assert ok
            jpeg = buf.tobytes()
            if spec.keep_image:
                img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        # true rays in the observer's B from the camera centre
        tags_w = TAGS_B @ t_w_bt[:3, :3].T + t_w_bt[:3, 3]
        cam_centre_w = t_w_c[:3, 3]
        rays_w = tags_w - cam_centre_w
        rays_w /= np.linalg.norm(rays_w, axis=1, keepdims=True)
        rays_b = rays_w @ r_w_bo  # R_B_W rays
        mid = rays_b.sum(axis=0)
        yield SyntheticFrame(
            int(round(t * 1e9)) + 1_000_000_000,
            img if spec.keep_image else None,
            jpeg,
            truths,
            t_w_bo,
            t_w_bt,
            rays_b,
            mid / np.linalg.norm(mid),
            touches,
        )


TOUCH_PX = 2.0


def _touching_distractors(calib, t_w_c, drones, spec: SequenceSpec, rng, truths) -> list[bool]:
    """Which tags touch red distractors in the image: the same frame rendered noise-free with green
    tags (landmarks too) holds only the distractors' red; a tag touches one if a red pixel (redness
    ``R - max(G, B) >= 45``) lies within ``diameter / 2 + TOUCH_PX`` of its centre."""
    import dataclasses

    opts = dataclasses.replace(spec.options, tag_color_bgr=(40, 200, 40), noise_sigma=0.0)
    img, _ = render_frame(calib, t_w_c, drones, spec.landmarks_w, spec.landmark_diameter, rng, opts)
    b, g, r = cv2.split(img)
    red = cv2.subtract(r, cv2.max(g, b)) >= 45
    h, w = red.shape
    out = []
    for t in truths:
        if not (t.in_front and np.isfinite(t.u) and np.isfinite(t.v)):
            out.append(False)
            continue
        rad = t.diameter_px / 2 + TOUCH_PX
        x0, x1 = max(int(t.u - rad), 0), min(int(t.u + rad) + 2, w)
        y0, y1 = max(int(t.v - rad), 0), min(int(t.v + rad) + 2, h)
        if x1 <= x0 or y1 <= y0:
            out.append(False)
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        near = (xx - t.u) ** 2 + (yy - t.v) ** 2 <= rad * rad
        out.append(bool(np.any(red[y0:y1, x0:x1] & near)))
    return out


@dataclass
class SequenceScore:
    """Detector accuracy on one synthetic sequence against exact truth."""

    frames: int
    centroid_err_px: np.ndarray  # per found, fully visible tag
    centroid_diameter_px: np.ndarray
    both_visible: int  # frames with both tags fully visible and >= min_found_px across
    both_found: int  # ... of which the pair was found correctly
    both_isolated: int  # frames of both_visible where neither tag touches a red distractor
    both_isolated_found: int  # ... of which the pair was found correctly
    ok_frames: int
    wrong_pairs: int  # ok frames whose tags are not the target's
    bearing_err_deg: np.ndarray  # midpoint ray vs the true midpoint ray (both tags fully visible)
    bearing_sigma_deg: np.ndarray
    modes: dict[str, int]
    detect_seconds: float

    def summary(self, min_diameter_px: float = 6.0) -> dict[str, float]:
        big = self.centroid_err_px[self.centroid_diameter_px >= min_diameter_px]
        return {
            "frames": self.frames,
            "centroid_median_px": float(np.median(big)) if big.size else float("nan"),
            "centroid_p95_px": float(np.percentile(big, 95)) if big.size else float("nan"),
            "centroid_tags": int(big.size),
            "both_found_rate": self.both_found / self.both_visible if self.both_visible else float("nan"),
            "both_visible_frames": self.both_visible,
            "both_found_rate_isolated": self.both_isolated_found / self.both_isolated
            if self.both_isolated
            else float("nan"),
            "both_isolated_frames": self.both_isolated,
            "wrong_pair_rate": self.wrong_pairs / self.frames,
            "wrong_pairs": self.wrong_pairs,
            "bearing_median_deg": float(np.median(self.bearing_err_deg))
            if self.bearing_err_deg.size
            else float("nan"),
            "bearing_p90_deg": float(np.percentile(self.bearing_err_deg, 90))
            if self.bearing_err_deg.size
            else float("nan"),
            "sigma_median_deg": float(np.median(self.bearing_sigma_deg))
            if self.bearing_sigma_deg.size
            else float("nan"),
            "detect_ms_per_frame": 1e3 * self.detect_seconds / max(self.frames, 1),
        }


def score_sequence(calib: CameraCalibration, spec: SequenceSpec, min_found_px: float = 4.0) -> SequenceScore:
    """Render ``spec``, run :class:`FrameDetector` on the (JPEG-decoded) frames and score it."""
    import time

    from vifuse_cli.detect.camera import CameraModel
    from vifuse_cli.detect.detector import FrameDetector
    from vifuse_cli.detect.pairing import TargetGeometry
    from vifuse_cli.detect.segment import jpeg_chroma_step

    det = FrameDetector(
        CameraModel.from_calibration(calib),
        [TargetGeometry("bravo", TAGS_B, 0.04)],
        landmarks=spec.landmarks_w is not None,
    )
    errs, diams, b_err, b_sig = [], [], [], []
    both_vis = both_found = both_iso = both_iso_found = ok = wrong = 0
    modes: dict[str, int] = {}
    seconds = 0.0
    n = 0
    for fr in generate(calib, spec):
        n += 1
        if n == 1:  # the frames' compression, as a user's pipeline reads it from the JPEG bytes
            det.compression_step_dn = jpeg_chroma_step(fr.jpeg) if fr.jpeg else 0.0
        t0 = time.perf_counter()
        res = det.process(fr.image, fr.t_ns)
        seconds += time.perf_counter() - t0
        tr = res.targets[0]
        key = f"{tr.status}/{tr.mode}"
        modes[key] = modes.get(key, 0) + 1
        truths = [t for t in fr.truths if t.owner == "bravo"]
        visible = all(t.fully_visible and t.diameter_px >= min_found_px for t in truths)
        touching = any(
            fr.touches_distractor[i] for i, t in enumerate(fr.truths) if t.owner == "bravo"
        ) if fr.touches_distractor else False
        isolated = visible and not touching
        both_vis += visible
        both_iso += isolated
        if tr.status != "ok":
            continue
        ok += 1
        tuv = np.array([[t.u, t.v] if t.in_front else [np.inf, np.inf] for t in truths])
        duv = np.array([[b.u, b.v] for b in tr.blobs])
        dist = np.linalg.norm(duv[:, None] - tuv[None], axis=-1)  # (detected, truth)
        tol = np.array([max(2.0, 0.5 * t.diameter_px) for t in truths])
        assign = [int(np.argmin(dist[i])) for i in range(len(duv))]
        correct = len(set(assign)) == len(truths) and all(
            dist[i, assign[i]] <= tol[assign[i]] for i in range(len(duv))
        )
        if not correct:
            wrong += 1
            continue
        both_found += visible
        both_iso_found += isolated
        for i, j in enumerate(assign):
            if truths[j].fully_visible:
                errs.append(dist[i, j])
                diams.append(truths[j].diameter_px)
        if all(t.fully_visible for t in truths):
            cosang = float(np.clip(tr.bearing_b @ fr.midpoint_ray_b, -1.0, 1.0))
            b_err.append(np.degrees(np.arccos(cosang)))
            b_sig.append(np.degrees(tr.sigma_rad))
    return SequenceScore(
        n,
        np.array(errs),
        np.array(diams),
        both_vis,
        both_found,
        both_iso,
        both_iso_found,
        ok,
        wrong,
        np.array(b_err),
        np.array(b_sig),
        modes,
        seconds,
    )


# ---------------------------------------------------------------------------------------------
# Landmark tracks on the simulator's own renderings (``vifuse simulate`` frames, with truth)


@dataclass
class SimulatorFrame:
    """One camera frame of a ``vifuse simulate`` flight, decoded as the pipeline sees it."""

    t_ns: int  # true capture time (simulator clock), ns
    image: np.ndarray  # BGR, after the recording's JPEG round trip
    truths: list[TagTruth]  # every tag's and landmark's exact image truth


def simulator_frames(
    options: Any, agent: int = 0, scenario: str = "loops", n_agents: int = 2, duration: float = 6.0,
    seed: int = 1,
) -> tuple[CameraCalibration, list[str], Iterator[SimulatorFrame]]:
    """The frames agent ``agent`` records in ``vifuse simulate`` with ``options``
    (:class:`~vifuse_cli.simulate.options.SimulationOptions`), rendered again with their truth.

    Same plan, rendering options, random streams and JPEG quality as the recorder (so the images are
    the recording's; ASL's PNG is not reproduced). Returns the agent's calibration, the other drones'
    names and the frame iterator. Uses the simulator's planning internals (``simulate.run``), which
    do not return the renderer's truth themselves.
    """
    from dataclasses import replace

    from vifuse_cli.simulate import run as sim

    plan = sim._plan(scenario, n_agents, duration, seed, options)
    frames = sim._Frames(plan, options, seed)
    me = plan.setups[agent]
    states = frames.states[agent]
    r_w_c, p_w_c = sim._camera_poses(states[me.name], me.calibration.T_cam_imu)
    others = [s.name for s in plan.setups if s.name != me.name]

    def gen() -> Iterator[SimulatorFrame]:
        for j, t_ns in enumerate(plan.cam_t[agent].tolist()):
            drones = []
            for name in others:
                so = states[name]
                drones.append({"name": name, "T_W_B": _pose(so.rotation[j], so.position[j]), "tags_b": sim.TAGS_B,
                               "tag_diameter": sim.TAG_DIAMETER, "body_size": sim.BODY_SIZE})
            opts = frames.base_options
            if frames.blur_px:
                opts = replace(opts, motion_blur=True, blur_length_px=float(frames.blur_px[agent][j]),
                               blur_angle_deg=float(frames.blur_deg[agent][j]))
            img, truths = render_frame(me.calibration, _pose(r_w_c[j], p_w_c[j]), drones, plan.landmarks_w,
                                       sim.LANDMARK_DIAMETER, frames.rngs[agent], opts)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(options.jpeg_quality)])
            assert ok
            yield SimulatorFrame(int(t_ns), cv2.imdecode(buf, cv2.IMREAD_COLOR), truths)

    return me.calibration, others, gen()


@dataclass
class LandmarkTrackScore:
    """Reported landmark tracks against the renderer's truth.

    ``labels[track_id]`` counts the true object of each reported detection (``landmark:<k>``,
    ``<drone>:<tag>``, or ``none``: no tag within ``max(2, d/2)`` px); ``visible`` is the number of
    fully visible landmark appearances at least 3 px across (frames x landmarks), ``covered`` how
    many of them a reported detection of that landmark matches.
    """

    frames: int
    labels: dict[int, dict[str, int]]
    visible: int
    covered: int

    @property
    def detections(self) -> int:
        return sum(sum(c.values()) for c in self.labels.values())

    def _majority(self, counts: dict[str, int]) -> tuple[str, int]:
        return max(counts.items(), key=lambda kv: kv[1])

    @property
    def purity(self) -> float:
        """Reported detections that belong to their track's landmark (the track's most frequent true
        object, counted only when it is a landmark), over all reported detections."""
        good = sum(n for lab, n in (self._majority(c) for c in self.labels.values()) if lab.startswith("landmark"))
        return good / self.detections if self.detections else float("nan")

    @property
    def track_purities(self) -> list[float]:
        return [self._majority(c)[1] / sum(c.values()) for c in self.labels.values()]

    @property
    def spurious_tracks(self) -> int:
        """Tracks whose most frequent true object is not a landmark (a drone's tag, nothing)."""
        return sum(not self._majority(c)[0].startswith("landmark") for c in self.labels.values())

    @property
    def coverage(self) -> float:
        """Visible landmark appearances that a reported detection matches."""
        return self.covered / self.visible if self.visible else float("nan")

    def summary(self) -> dict[str, float]:
        tp = self.track_purities
        return {"frames": self.frames, "tracks": len(self.labels), "detections": self.detections,
                "purity": self.purity, "min_track_purity": min(tp) if tp else float("nan"),
                "spurious_tracks": self.spurious_tracks, "coverage": self.coverage}


def score_landmark_tracks(
    options: Any, agent: int = 0, duration: float = 6.0, seed: int = 1, chunk_frames: int = 128,
    n_agents: int = 2,
) -> LandmarkTrackScore:
    """Run the detector (landmarks on; tracker restarted every ``chunk_frames`` frames as in a
    ``vifuse detect`` task) and the landmark tracker on :func:`simulator_frames` and score the
    reported tracks."""
    from collections import Counter

    from vifuse_cli.detect.camera import CameraModel
    from vifuse_cli.detect.detector import FrameDetector
    from vifuse_cli.detect.landmarks import LandmarkTracker
    from vifuse_cli.detect.pairing import TargetGeometry
    from vifuse_cli.simulate import run as sim

    calib, others, frames = simulator_frames(options, agent, n_agents=n_agents, duration=duration, seed=seed)
    det = FrameDetector(CameraModel.from_calibration(calib),
                        [TargetGeometry(n, sim.TAGS_B, sim.TAG_DIAMETER) for n in others], landmarks=True)
    tracker = LandmarkTracker()
    labels: dict[int, Counter] = {}
    visible = covered = n = 0
    for k, fr in enumerate(frames):
        n += 1
        if k % chunk_frames == 0:
            det.reset()
        res = det.process(fr.image, fr.t_ns)
        seen = [t for t in fr.truths if t.in_front and np.isfinite(t.u) and np.isfinite(t.v)]
        wanted = {f"landmark:{t.index}" for t in seen if t.owner == "landmark" and t.fully_visible
                  and t.diameter_px >= 3.0}
        visible += len(wanted)
        for track_id, cand in tracker.step(fr.t_ns, res.landmarks):
            if cand is None:
                continue
            label = "none"
            if seen:
                d = [math.hypot(cand["u"] - t.u, cand["v"] - t.v) for t in seen]
                i = int(np.argmin(d))
                if d[i] <= max(2.0, 0.5 * seen[i].diameter_px):
                    label = f"{seen[i].owner}:{seen[i].index}"
            labels.setdefault(track_id, Counter())[label] += 1
            if label in wanted:
                covered += 1
                wanted.discard(label)
    return LandmarkTrackScore(n, {k: dict(v) for k, v in labels.items()}, visible, covered)


def pair_axis_errors(
    options: Any, agent: int = 0, duration: float = 20.0, seed: int = 1, n_agents: int = 2, chunk_frames: int = 128,
) -> dict[str, np.ndarray]:
    """Per-tag centroid errors along the pair axis on :func:`simulator_frames` (robustness F14).

    Runs the detector as a ``vifuse detect`` task does (landmarks on, restarted every
    ``chunk_frames`` frames) and, for every frame where agent ``agent`` reports the first other
    drone's pair ``ok`` with both blobs on their true tags, gives per tag: ``along`` / ``perp`` the
    error of the centroid's undistorted position (px at the focal length) along the direction to
    the other tag (+ toward it) and across it, ``sigma`` the centroid's reported sigma (px, mean of
    the two axes), ``visible`` the renderer's ``fully_visible``; and per frame ``separation_error_mrad``,
    the angle between the two detected tag rays minus the true one (negative: pulled together).
    """
    from vifuse_cli.detect.camera import CameraModel
    from vifuse_cli.detect.detector import FrameDetector
    from vifuse_cli.detect.pairing import TargetGeometry
    from vifuse_cli.detect.segment import jpeg_chroma_step
    from vifuse_cli.simulate import run as sim

    calib, others, frames = simulator_frames(options, agent, n_agents=n_agents, duration=duration, seed=seed)
    cam = CameraModel.from_calibration(calib)
    det = FrameDetector(cam, [TargetGeometry(n, sim.TAGS_B, sim.TAG_DIAMETER) for n in others], landmarks=True)
    ok, buf = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8), [cv2.IMWRITE_JPEG_QUALITY, int(options.jpeg_quality)])
    det.compression_step_dn = jpeg_chroma_step(buf.tobytes()) if ok else None  # the recording's quality
    out: dict[str, list] = {"along": [], "perp": [], "sigma": [], "visible": [], "separation_error_mrad": []}

    def ray(xn: np.ndarray) -> np.ndarray:
        r = np.array([xn[0], xn[1], 1.0])
        return r / np.linalg.norm(r)

    for k, fr in enumerate(frames):
        if k % chunk_frames == 0:
            det.reset()
        tr = det.process(fr.image, fr.t_ns).targets[0]
        if tr.status != "ok" or len(tr.blobs) != 2:
            continue
        truths = [t for t in fr.truths if t.owner == others[0]]
        tuv = np.array([[t.u, t.v] for t in truths])
        dist = np.linalg.norm(np.array([[b.u, b.v] for b in tr.blobs])[:, None] - tuv[None], axis=-1)
        match = [int(np.argmin(dist[i])) for i in range(2)]
        if sorted(match) != [0, 1] or any(dist[i, match[i]] > max(2.0, truths[match[i]].diameter_px / 2) for i in range(2)):
            continue
        blobs = [tr.blobs[match.index(0)], tr.blobs[match.index(1)]]
        txn = np.array([np.asarray(t.position_c[:2]) / t.position_c[2] for t in truths])
        true_sep = math.acos(float(np.clip(ray(txn[0]) @ ray(txn[1]), -1.0, 1.0)))
        est_sep = math.acos(float(np.clip(ray(blobs[0].xn) @ ray(blobs[1].xn), -1.0, 1.0)))
        out["separation_error_mrad"].append(1e3 * (est_sep - true_sep))
        for i in range(2):
            axis = (txn[1 - i] - txn[i]) / np.linalg.norm(txn[1 - i] - txn[i])
            err = (blobs[i].xn - txn[i]) * cam.fu
            out["along"].append(float(err @ axis))
            out["perp"].append(float(err @ np.array([-axis[1], axis[0]])))
            out["sigma"].append(float(np.sqrt(np.trace(blobs[i].cov_px) / 2)))
            out["visible"].append(bool(truths[i].fully_visible))
    return {k: np.array(v) for k, v in out.items()}
