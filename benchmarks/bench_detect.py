"""Detector benchmark: accuracy on rendered frames with exact truth, and speed.

Run:  python benchmarks/bench_detect.py [--seed 0] [--frames 300]
      VIFUSE_BENCH_SMOKE=1 python benchmarks/bench_detect.py      (seconds-long smoke version)

Writes benchmarks/results/detect.json and detect.md.

Accuracy (issue 4): 640x480, f = 450 px, radtan and equidistant lenses, room background with clutter,
sensor noise 2 DN, no blur, JPEG quality 90; per sequence the target drone flies 1-4 m in front of
the observer while turning. Metrics: centroid error (tags >= 6 px), both-tags-found rate (frames where
both are fully visible and >= 4 px), wrong pairs with three red distractors in view, midpoint
bearing error vs the true midpoint ray, and the calibration of sigma_rad.

Speed: one core (cv2.setNumThreads(1)) on decoded frames, tracking mode (the track kept) and
full-frame mode (the tracker reset before every frame), CPU time per frame (the machine is shared;
wall-clock figures are given too); end to end from JPEG bytes with the process pool
(`detect_dataset`, workers = cores) against cv2.imdecode alone over the same frames with the same
pool; peak memory of `detect_dataset` for two recording lengths.
"""

from __future__ import annotations

import argparse
import copy
import json
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

# "one core": BLAS pinned like the pool's workers (before numpy loads it); OpenCV below
for _key in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_key, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from vifuse_cli.detect.camera import CameraModel  # noqa: E402
from vifuse_cli.detect.detector import FrameDetector  # noqa: E402
from vifuse_cli.detect.pairing import TargetGeometry  # noqa: E402
from vifuse_cli.detect.segment import jpeg_chroma_step  # noqa: E402
from vifuse_cli.detect.synthetic import (  # noqa: E402
    TAGS_B,
    SequenceSpec,
    default_calibration,
    generate,
    score_sequence,
)
from vifuse_cli.simulate.render import RenderOptions  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def accuracy(n_frames: int, seeds: list[int]) -> dict:
    out = {}
    for model in ("radtan", "equidistant"):
        for label, opts in (("clean", {}), ("distractors", {"distractors_in_view": 3, "distractors": 6})):
            scores = []
            for seed in seeds:
                spec = SequenceSpec(
                    n_frames=n_frames,
                    seed=seed,
                    jpeg_quality=90,
                    options=RenderOptions(noise_sigma=2.0, room_seed=seed + 100, **opts),
                )
                scores.append(score_sequence(default_calibration(model), spec))
            err = np.concatenate([s.centroid_err_px[s.centroid_diameter_px >= 6] for s in scores])
            b_err = np.concatenate([s.bearing_err_deg for s in scores])
            b_sig = np.concatenate([s.bearing_sigma_deg for s in scores])
            vis = sum(s.both_visible for s in scores)
            frames = sum(s.frames for s in scores)
            out[f"{model}/{label}"] = {
                "frames": frames,
                "centroid_tags_ge_6px": int(err.size),
                "centroid_median_px": float(np.median(err)),
                "centroid_mean_px": float(np.mean(err)),
                "centroid_p90_px": float(np.percentile(err, 90)),
                "centroid_p95_px": float(np.percentile(err, 95)),
                "both_visible_frames": vis,
                "both_found_rate": sum(s.both_found for s in scores) / vis if vis else None,
                "both_isolated_frames": sum(s.both_isolated for s in scores),
                "both_found_rate_isolated": sum(s.both_isolated_found for s in scores)
                / max(sum(s.both_isolated for s in scores), 1),
                "ok_frames": sum(s.ok_frames for s in scores),
                "wrong_pairs": sum(s.wrong_pairs for s in scores),
                "wrong_pair_rate": sum(s.wrong_pairs for s in scores) / frames,
                "bearing_median_deg": float(np.median(b_err)),
                "bearing_mean_deg": float(np.mean(b_err)),
                "bearing_p90_deg": float(np.percentile(b_err, 90)),
                "sigma_ratio_median": float(np.median(b_err) / (1.18 * np.median(b_sig))),
            }
            print(model, label, json.dumps(out[f"{model}/{label}"]), flush=True)
    return out


def _decoded_frames(n: int, seed: int) -> tuple[list[np.ndarray], list[bytes]]:
    spec = SequenceSpec(n_frames=n, seed=seed, jpeg_quality=90, options=RenderOptions(noise_sigma=2.0))
    frames = list(generate(default_calibration(), spec))
    return [f.image for f in frames], [f.jpeg for f in frames]


LANDMARKS_W = np.array([[1.2, -0.6, 0.5], [1.5, 0.8, 1.8], [2.0, 0.2, 0.3], [2.5, -0.9, 1.4]])


def _landmark_frames(n: int, seed: int) -> list[np.ndarray]:
    spec = SequenceSpec(
        n_frames=n, seed=seed, jpeg_quality=90, options=RenderOptions(noise_sigma=2.0), landmarks_w=LANDMARKS_W
    )
    return [f.image for f in generate(default_calibration(), spec)]


def speed_landmarks(images: list[np.ndarray], repeats: int) -> dict:
    """Landmarks on (single-agent recordings): CPU frames/s of the detector with the full frame searched
    every frame (``landmark_full_every=1``, what it did before) and every 5th frame (the default:
    the regions around the predicted blobs between), and how many landmark candidates each reported."""
    cv2.setNumThreads(1)
    cam = CameraModel.from_calibration(default_calibration())
    out = {"load1_before": os.getloadavg()[0]}
    for every in (1, 5):
        det = FrameDetector(cam, [TargetGeometry("bravo", TAGS_B, 0.04)], landmarks=True, landmark_full_every=every)
        cpu, n, cands = 0.0, 0, 0
        for _ in range(repeats):
            det.reset()
            for k, img in enumerate(images):
                c0 = time.process_time()
                res = det.process(img, 1_000_000_000 + k * 33_333_333)
                cpu += time.process_time() - c0
                n += 1
                cands += len(res.landmarks)
        out[f"full_every_{every}"] = {"fps_cpu": n / cpu, "frames": n, "candidates_per_frame": cands / n}
    out["load1_after"] = os.getloadavg()[0]
    return out


def speed_single_core(
    images: list[np.ndarray], repeats: int, best_of: int = 5, compression_step_dn: float | None = None
) -> dict:
    cv2.setNumThreads(1)
    load_before = os.getloadavg()[0]
    cam = CameraModel.from_calibration(default_calibration())
    det = FrameDetector(cam, [TargetGeometry("bravo", TAGS_B, 0.04)], compression_step_dn=compression_step_dn)
    out = {}
    # first pass of a fresh detector, timed apart: the lens table fills by tiles where the tags go
    # (a one-off per worker process), numpy / OpenCV warm up; the passes below run warm
    cpu = 0.0
    for k, img in enumerate(images):
        c0 = time.process_time()
        det.process(img, 1_000_000_000 + k * 33_333_333)
        cpu += time.process_time() - c0
    out["tracking_first_pass"] = {"fps_cpu": len(images) / cpu, "frames": len(images)}
    for mode in ("tracking", "full"):
        cpu, wall, n, modes = 0.0, 0.0, 0, {}
        for _ in range(repeats):
            det.reset()
            for k, img in enumerate(images):
                if mode == "full":
                    det.reset()
                c0, w0 = time.process_time(), time.perf_counter()
                res = det.process(img, 1_000_000_000 + k * 33_333_333)
                cpu += time.process_time() - c0
                wall += time.perf_counter() - w0
                n += 1
                m = res.targets[0].mode
                modes[m] = modes.get(m, 0) + 1
        out[mode] = {"fps_cpu": n / cpu, "fps_wall": n / wall, "frames": n, "modes": modes}
    # tracking-only frames: time the frames that were detected in tracking mode
    det.reset()
    cpu_t, n_t = 0.0, 0
    for _ in range(repeats):
        det.reset()
        for k, img in enumerate(images):
            c0 = time.process_time()
            res = det.process(img, 1_000_000_000 + k * 33_333_333)
            dt = time.process_time() - c0
            if res.targets[0].mode == "tracking":
                cpu_t += dt
                n_t += 1
    out["tracking_frames_only"] = {"fps_cpu": n_t / cpu_t if cpu_t else None, "frames": n_t}
    # best of N per frame (the tracker state restored before each repeat): robust to the other
    # sessions on a shared machine, which only ever add time
    for mode in ("tracking", "full"):
        det.reset()
        total, n, total_t, n_t = 0.0, 0, 0.0, 0
        for k, img in enumerate(images):
            if mode == "full":
                det.reset()
            snap = copy.deepcopy((det.tracks, det.others))
            best = float("inf")
            for _ in range(best_of):
                det.tracks, det.others = copy.deepcopy(snap)
                w0 = time.perf_counter()
                res = det.process(img, 1_000_000_000 + k * 33_333_333)
                best = min(best, time.perf_counter() - w0)
            total += best
            n += 1
            if res.targets[0].mode == "tracking":
                total_t += best
                n_t += 1
        out[f"{mode}_best_of_{best_of}"] = {
            "fps": n / total,
            "fps_tracking_frames": n_t / total_t if n_t else None,
            "frames": n,
        }
    c0 = time.process_time()
    for img in images:
        b, g, r = cv2.split(img)
    out["cv2_split_fps_cpu"] = len(images) / (time.process_time() - c0)
    out["load1"] = [load_before, os.getloadavg()[0]]
    return out


def _decode_chunk(chunk: list[bytes]) -> int:
    cv2.setNumThreads(1)
    for data in chunk:
        cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return len(chunk)


def _decode_task(task) -> tuple[int, float]:
    """The imdecode floor as a task of the same shape as detect's: read the row range, decode.
    Returns (frames, CPU seconds of this task in its process)."""
    from vifuse_cli.detect.worker import _parquet_file

    c0 = time.process_time()
    cv2.setNumThreads(1)
    frames = _parquet_file(task.path).read_row_group(task.row_group, columns=["data"])
    data = frames.column("data").combine_chunks()
    for k in range(task.row_start, task.row_stop):
        cv2.imdecode(np.frombuffer(data[k].as_buffer(), np.uint8), cv2.IMREAD_COLOR)
    return task.row_stop - task.row_start, time.process_time() - c0


def _detect_task_cpu(task) -> tuple[int, float]:
    """``detect_task`` (read, decode, detect, build the rows) and its CPU seconds."""
    from vifuse_cli.detect.worker import detect_task

    c0 = time.process_time()
    detect_task(task)
    return task.row_stop - task.row_start, time.process_time() - c0


def _warm(_: int) -> int:
    import vifuse_cli.detect.worker  # noqa: F401

    cv2.setNumThreads(1)
    return 0


def speed_end_to_end(n_frames: int, seed: int, workers: int) -> dict:
    """detect_dataset from JPEG bytes against cv2.imdecode alone on the same frames, same run.

    - cold: ``detect_dataset(workers=N)`` as a user runs it (pool start-up, task planning, reading
      the Parquet row groups, detection, writing bearings);
    - warm: the same detect tasks mapped over an already started pool of N, against the imdecode
      floor mapped over the same pool as tasks of the same shape (read row range, decode).
    Wall clock, best of 2 runs each.
    """
    from detect_fixtures import make_dataset

    from vifuse_cli.detect import dataset as dmod
    from vifuse_cli.detect import detect_dataset

    with tempfile.TemporaryDirectory() as tmp:
        spec = SequenceSpec(
            n_frames=n_frames,
            seed=seed,
            jpeg_quality=90,
            options=RenderOptions(noise_sigma=2.0),
            keep_image=False,
        )
        out, frames = make_dataset(Path(tmp) / "OUT", spec)
        jpegs = [f.jpeg for f in frames]
        tasks: list = []
        real = dmod.map_tasks

        def spy(fn, ts, config):
            tasks.extend(ts)
            return real(fn, ts, config)

        dmod.map_tasks = spy
        try:
            detect_dataset(out, workers=1)
        finally:
            dmod.map_tasks = real

        def best(fn, repeats: int = 2) -> float:
            return min(_timed(fn) for _ in range(repeats))

        def cpu_of(results: list[tuple[int, float]]) -> float:
            return sum(c for _, c in results)

        load = [os.getloadavg()[0]]
        decode_1 = len(jpegs) / best(lambda: [_decode_task(t) for t in tasks])
        detect_1 = len(jpegs) / best(lambda: detect_dataset(out, workers=1))
        # CPU time of the same work in this process (wall is contaminated on a shared machine)
        decode_1_cpu = len(jpegs) / min(cpu_of([_decode_task(t) for t in tasks]) for _ in range(2))
        c_detect = []
        for _ in range(2):
            c0 = time.process_time()
            detect_dataset(out, workers=1)
            c_detect.append(time.process_time() - c0)
        detect_1_cpu = len(jpegs) / min(c_detect)
        detect_cold = len(jpegs) / best(lambda: detect_dataset(out, workers=workers))
        load.append(os.getloadavg()[0])
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            list(pool.map(_warm, range(workers)))
            decode_runs: list = []
            decode_pool = len(jpegs) / best(lambda: decode_runs.append(list(pool.map(_decode_task, tasks))))
            list(pool.map(_detect_task_cpu, tasks[:workers]))  # detectors built in each worker
            detect_runs: list = []
            detect_warm = len(jpegs) / best(lambda: detect_runs.append(list(pool.map(_detect_task_cpu, tasks))))
        load.append(os.getloadavg()[0])
        # CPU seconds per frame in the pool's workers (best run), the same frames and tasks
        decode_pool_cpu = len(jpegs) / min(cpu_of(r) for r in decode_runs)
        detect_pool_cpu = len(jpegs) / min(cpu_of(r) for r in detect_runs)
    return {
        "frames": n_frames,
        "workers": workers,
        "tasks": len(tasks),
        "imdecode_fps_1core": decode_1,
        "imdecode_fps_pool": decode_pool,
        "detect_fps_1core": detect_1,
        "detect_fps_pool_cold": detect_cold,
        "detect_tasks_fps_pool_warm": detect_warm,
        "ratio_1core": detect_1 / decode_1,
        "ratio_pool_cold": detect_cold / decode_pool,
        "ratio_pool_warm": detect_warm / decode_pool,
        "cpu_fps": {
            "imdecode_1core": decode_1_cpu,
            "detect_dataset_1core": detect_1_cpu,
            "imdecode_pool_per_worker": decode_pool_cpu,
            "detect_tasks_pool_per_worker": detect_pool_cpu,
        },
        "ratio_1core_cpu": detect_1_cpu / decode_1_cpu,
        "ratio_pool_cpu": detect_pool_cpu / decode_pool_cpu,
        "load1": load,
        "note": "wall clock, best of 2; cold = detect_dataset as run by a user (pool start-up, "
        "planning, Parquet reads, writing bearings); warm = the same tasks on a started pool; CPU: "
        "process CPU time of the same work (1 core: this process; pool: sum over the tasks in the "
        "workers, best of the runs)",
    }


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def memory(n_small: int, n_large: int, seed: int) -> dict:
    """Peak RSS (VmHWM) of a fresh process running detect_dataset (1 worker) on recordings of two
    lengths."""
    make = r"""
import sys
from pathlib import Path
sys.path.insert(0, {root!r}); sys.path.insert(0, {tests!r})
from detect_fixtures import make_dataset
from vifuse_cli.detect.synthetic import SequenceSpec
from vifuse_cli.simulate.render import RenderOptions
spec = SequenceSpec(n_frames=int(sys.argv[2]), seed={seed}, keep_image=False,
                    options=RenderOptions(noise_sigma=2.0))
make_dataset(Path(sys.argv[1]), spec)
"""
    # VmHWM: this process's own peak. ru_maxrss is not: Linux carries the hiwater mark of the mm
    # replaced at exec into it, so a child spawned by this (large) benchmark process reports at
    # least the parent's resident size (measured: ~500 MB either way, whatever the child did).
    run = r"""
import resource, sys
sys.path.insert(0, {root!r})
from vifuse_cli.detect import detect_dataset
detect_dataset(sys.argv[1], workers=1)
try:
    with open("/proc/self/status") as fh:
        print(next(int(line.split()[1]) for line in fh if line.startswith("VmHWM:")))
except (OSError, StopIteration):
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""
    res = {}
    fmt = {"root": str(ROOT), "tests": str(ROOT / "tests"), "seed": seed}
    for n in (n_small, n_large):
        with tempfile.TemporaryDirectory() as tmp:
            out = str(Path(tmp) / "OUT")
            subprocess.run([sys.executable, "-c", make.format(**fmt), out, str(n)], check=True)
            p = subprocess.run(
                [sys.executable, "-c", run.format(**fmt), out], capture_output=True, text=True, check=True
            )
            res[str(n)] = {"peak_rss_kb": int(p.stdout.split()[-1])}
    return res


def sample_pairs(run_dir: Path) -> dict:
    """Wrong pairs on sample_data: every ``ok`` target row of ``vifuse run sample_data/rig.yaml --out
    RUN_DIR`` against the truth (truth.parquet poses, the rig's tags and landmark positions, used here
    for scoring only). A row is right when each detected tag ray is within 0.5 deg of a different
    true tag ray of the target; otherwise the nearest true object (tag or landmark) is recorded.
    Also the coop ml solver's rejected rays per window (solutions.n_outliers)."""
    import pandas as pd
    import yaml
    from scipy.spatial.transform import Rotation

    sample = ROOT / "sample_data"
    rig = yaml.safe_load((sample / "rig.yaml").read_text())
    truth = pd.read_parquet(sample / "truth.parquet")
    bearings = pd.read_parquet(run_dir / "bearings.parquet")
    landmarks = np.array(rig["landmarks"], float)
    t_cam = {
        a: np.array(yaml.safe_load((sample / f"{a}-camchain.yaml").read_text())["cam0"]["T_cam_imu"])
        for a in rig["agents"]
    }

    def pose(agent: str, t_ns: int):
        d = truth[truth.agent == agent]
        i = min(int(np.searchsorted(d.t_ns.to_numpy(), t_ns)), len(d) - 1)
        r = d.iloc[i]
        return np.array([r.px, r.py, r.pz]), Rotation.from_quat([r.qx, r.qy, r.qz, r.qw]).as_matrix()

    ok = bearings[(bearings.status == "ok") & ~bearings.target.str.startswith("landmark:")]
    wrong, with_landmark = 0, 0
    for _, row in ok.iterrows():
        t = t_cam[row.observer]
        p_o, r_o = pose(row.observer, row.t_ns)
        p_t, r_t = pose(row.target, row.t_ns)
        origin = p_o + r_o @ (-t[:3, :3].T @ t[:3, 3])
        objects = np.vstack([p_t + np.array(rig["agents"][row.target]["tags"]) @ r_t.T, landmarks])
        rays = (objects - origin) @ r_o
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        det = np.column_stack([row.tag_bx, row.tag_by, row.tag_bz])
        ang = np.degrees(np.arccos(np.clip(det @ rays.T, -1.0, 1.0)))
        nearest = ang.argmin(axis=1)
        if not (set(nearest.tolist()) == {0, 1} and ang.min(axis=1).max() < 0.5):
            wrong += 1
            with_landmark += bool(np.any(nearest >= 2))
    sol = pd.read_parquet(run_dir / "solutions.parquet")
    ml = sol[(sol.solver == "coop") & (sol.method == "ml")]
    return {
        "run_dir": str(run_dir),
        "ok_target_rows": int(len(ok)),
        "wrong_pairs": wrong,
        "wrong_pairs_with_a_landmark": with_landmark,
        "coop_ml_windows": int(len(ml)),
        "coop_ml_rejected_rays_mean": float(ml.n_outliers.mean()) if len(ml) else None,
        "coop_ml_rejected_rays_max": float(ml.n_outliers.max()) if len(ml) else None,
    }


def write_results(results: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = "detect_smoke" if results.get("smoke") else "detect"  # smoke never overwrites the full results
    (RESULTS / f"{stem}.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = [
        "# Detector benchmark",
        "",
        f"Command: `{results['command']}`",
        "",
        f"Machine: {results['machine']}",
        "",
        "## Accuracy (JPEG 90, noise 2 DN, f = 450 px, 640x480)",
        "",
        "| lens / scene | frames | centroid median px | p95 px | both found (visible) | "
        "both found (visible, not touching a distractor) | wrong pairs | "
        "bearing median deg | p90 deg | err / sigma |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k, a in results["accuracy"].items():
        found = f"{a['both_found_rate']:.3f}" if a["both_found_rate"] is not None else "-"
        iso = a.get("both_found_rate_isolated")
        lines.append(
            f"| {k} | {a['frames']} | {a['centroid_median_px']:.3f} | {a['centroid_p95_px']:.3f} | "
            f"{found} ({a['both_visible_frames']}) | "
            f"{iso:.3f} ({a['both_isolated_frames']}) | "
            f"{a['wrong_pairs']} ({100 * a['wrong_pair_rate']:.2f}%) | "
            f"{a['bearing_median_deg']:.4f} | {a['bearing_p90_deg']:.4f} | {a['sigma_ratio_median']:.2f} |"
        )
    s = results["speed_single_core"]
    bt = next(v for k, v in s.items() if k.startswith("tracking_best_of"))
    bf = next(v for k, v in s.items() if k.startswith("full_best_of"))
    n_best = next(k for k in s if k.startswith("tracking_best_of")).rsplit("_", 1)[-1]
    lines += [
        "",
        "Issue targets: centroid median <= 0.1 px, p95 <= 0.3 px (tags >= 6 px); both found >= 99% "
        "of the frames where both tags are fully visible and >= 4 px across; wrong pairs <= 0.1% "
        "with 3 distractors; bearing median <= 0.02 deg.",
        "",
        "\"Fully visible\" (the renderer's truth: in front, inside the image, not occluded) counts a tag "
        "lying on or against a red box as visible, though its red region merges with the box's and no "
        "colour detector can delimit it. The second column also requires that neither tag comes within "
        "2 px of a distractor's red pixels in the image (`touches_distractor`, from the same frame "
        "rendered with green tags); the first keeps the issue's literal definition. Clean scenes have "
        "no distractors: both columns are the same frames.",
        "",
        "## Speed, one core, decoded 640x480",
        "",
        "| mode | fps (CPU time, mean) | fps (wall, mean) | "
        f"fps (wall, best of {n_best} per frame) | frames |",
        "|---|---|---|---|---|",
        "| tracking (track kept; includes its full-frame re-acquisitions) | "
        f"{s['tracking']['fps_cpu']:.0f} | {s['tracking']['fps_wall']:.0f} | {bt['fps']:.0f} | "
        f"{s['tracking']['frames']} {s['tracking']['modes']} |",
        f"| tracking frames only | {s['tracking_frames_only']['fps_cpu']:.0f} | - | "
        f"{bt['fps_tracking_frames']:.0f} | {s['tracking_frames_only']['frames']} |",
        f"| full frame (tracker reset every frame) | {s['full']['fps_cpu']:.0f} | "
        f"{s['full']['fps_wall']:.0f} | {bf['fps']:.0f} | {s['full']['frames']} |",
        f"| (reference: cv2.split of the frame) | {s['cv2_split_fps_cpu']:.0f} | - | - | - |",
        "",
        "The rows above run warm: one pass of the same frames first, timed apart. "
        + (f"That first pass of a fresh detector (the lens table filling by 32x32 tiles where the tags go, "
           f"once per worker process): {s['tracking_first_pass']['fps_cpu']:.0f} fps (CPU). "
           if "tracking_first_pass" in s else "")
        + "Results before 2026-12-20 03:30 timed the first pass inside the tracking row.",
        "",
        "Issue targets: tracking >= 1000 fps, full frame >= 250 fps. Best of N: each frame is "
        "processed N times from the same tracker state and the fastest run counts (other sessions "
        "on the shared machine only ever add time)."
        + (f" Load (1 min) before / after: {[round(x, 1) for x in s['load1']]}." if "load1" in s else ""),
        "",
    ]
    if "speed_landmarks" in results:
        lm = results["speed_landmarks"]
        lines += [
            "### Landmarks on (4 static tags in the room; CPU time, one core)",
            "",
            "| full-frame search | fps (CPU) | landmark candidates per frame | frames |",
            "|---|---|---|---|",
        ]
        for every in (1, 5):
            r = lm[f"full_every_{every}"]
            label = "every frame (before)" if every == 1 else f"every {every}th frame, predicted regions between"
            lines.append(f"| {label} | {r['fps_cpu']:.0f} | {r['candidates_per_frame']:.2f} | {r['frames']} |")
        lines += [
            "",
            f"Load (1 min) before / after: {lm['load1_before']:.1f} / {lm['load1_after']:.1f}.",
            "",
        ]
    if "end_to_end" in results:
        e = results["end_to_end"]
        lines += [
            "## End to end from JPEG bytes (same frames, same run)",
            "",
            "| | fps | ratio to imdecode |",
            "|---|---|---|",
            f"| cv2.imdecode alone, 1 core (read row ranges + decode) | {e['imdecode_fps_1core']:.0f} | - |",
            f"| detect_dataset, 1 worker | {e['detect_fps_1core']:.0f} | {e['ratio_1core']:.2f} |",
            f"| cv2.imdecode alone, pool of {e['workers']} (started) | {e['imdecode_fps_pool']:.0f} | - |",
            f"| detect_dataset, pool of {e['workers']} (cold: incl. pool start-up) | "
            f"{e['detect_fps_pool_cold']:.0f} | {e['ratio_pool_cold']:.2f} |",
            f"| detect tasks, pool of {e['workers']} (started) | {e['detect_tasks_fps_pool_warm']:.0f} | "
            f"{e['ratio_pool_warm']:.2f} |",
            "",
            f"{e['frames']} frames in {e['tasks']} tasks. {e['note']}. Issue target: >= 0.8x imdecode.",
            "",
        ]
        if "cpu_fps" in e:
            c = e["cpu_fps"]
            lines += [
                "CPU time (frames per CPU second; the machine is shared, so wall clock is contaminated): "
                f"1 core imdecode {c['imdecode_1core']:.0f}, detect_dataset {c['detect_dataset_1core']:.0f} "
                f"(ratio {e['ratio_1core_cpu']:.2f}); pool of {e['workers']}, per worker: imdecode tasks "
                f"{c['imdecode_pool_per_worker']:.0f}, detect tasks {c['detect_tasks_pool_per_worker']:.0f} "
                f"(ratio {e['ratio_pool_cpu']:.2f}). Load (1 min) before / after the 1-core and cold runs / "
                f"after the pool: {[round(x, 1) for x in e['load1']]}.",
                "",
            ]
    if "memory" in results:
        lines += [
            "## Memory (detect_dataset, 1 worker, fresh process): peak RSS (VmHWM of that process)",
            "",
            "| frames | peak RSS (kB) |",
            "|---|---|",
        ]
        lines += [f"| {n} | {m['peak_rss_kb']} |" for n, m in results["memory"].items()]
        ks = list(results["memory"])
        if len(ks) == 2:
            a, b = results["memory"][ks[0]]["peak_rss_kb"], results["memory"][ks[1]]["peak_rss_kb"]
            lines.append("")
            lines.append(
                f"Growth: {(b - a) / (int(ks[1]) - int(ks[0])):.1f} kB/frame between {ks[0]} and {ks[1]} "
                "frames (the lens tables fill by 32x32 tiles as the target moves: at most 7.4 MB)."
            )
        lines.append(
            "Frames and bearings stream through one row group at a time, so the peak should not grow "
            "with the recording's length. (Results before 2026-12-19 20:10 read ru_maxrss, which for "
            "a child of this benchmark reports the benchmark process's own size: ~450-500 MB at any "
            "length.)"
        )
        lines.append("")
    if results.get("sample_pairs"):
        lines += ["## sample_data: wrong pairs (`vifuse run sample_data/rig.yaml`, scored against truth)", "",
                  "| run | ok target rows | wrong pairs | of which with a landmark | coop ml rejected rays "
                  "per window (mean / max, windows) |", "|---|---|---|---|---|"]
        for label, sp in results["sample_pairs"].items():
            lines.append(
                f"| {label} | {sp['ok_target_rows']} | {sp['wrong_pairs']} | {sp['wrong_pairs_with_a_landmark']} | "
                f"{sp['coop_ml_rejected_rays_mean']:.1f} / {sp['coop_ml_rejected_rays_max']:.0f} "
                f"({sp['coop_ml_windows']}) |"
            )
        lines.append("")
    if results.get("before"):
        before = "\n".join(("##" + ln if ln.startswith("#") else ln) for ln in results["before"].splitlines())
        lines += [f"## Before this change ({results.get('before_label') or 'previous results'})", "", before, ""]
    (RESULTS / f"{stem}.md").write_text("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=300, help="frames per accuracy sequence")
    ap.add_argument("--seeds", type=int, default=3, help="sequences per accuracy setting")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument(
        "--sample-run",
        action="append",
        default=[],
        metavar="LABEL=DIR",
        help="score the bearings of a `vifuse run sample_data/rig.yaml --out DIR` (repeatable)",
    )
    ap.add_argument("--before", help="a Markdown file with the previous results, appended for reference")
    ap.add_argument("--before-label", default="", help="what --before is (e.g. the commit it was measured at)")
    args = ap.parse_args()
    smoke = os.environ.get("VIFUSE_BENCH_SMOKE") == "1"
    n_frames, n_seeds = (20, 1) if smoke else (args.frames, args.seeds)
    results = {
        "command": "python benchmarks/bench_detect.py "
        + " ".join(sys.argv[1:])
        + (" (smoke)" if smoke else ""),
        "machine": f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
        f"python {platform.python_version()}, opencv {cv2.__version__}, load {os.getloadavg()}",
        "smoke": smoke,
    }
    results["accuracy"] = accuracy(n_frames, [args.seed + k for k in range(n_seeds)])
    images, jpegs = _decoded_frames(20 if smoke else 120, args.seed + 50)
    results["speed_single_core"] = speed_single_core(
        images, 1 if smoke else 3, compression_step_dn=jpeg_chroma_step(jpegs[0])
    )
    print(json.dumps(results["speed_single_core"]), flush=True)
    results["speed_landmarks"] = speed_landmarks(_landmark_frames(20 if smoke else 120, args.seed + 55), 1 if smoke else 2)
    print(json.dumps(results["speed_landmarks"]), flush=True)
    results["end_to_end"] = speed_end_to_end(24 if smoke else 400, args.seed + 60, args.workers)
    print(json.dumps(results["end_to_end"]), flush=True)
    if not smoke:
        results["memory"] = memory(300, 1200, args.seed + 70)
        print(json.dumps(results["memory"]), flush=True)
    if args.sample_run:
        results["sample_pairs"] = {}
        for item in args.sample_run:
            label, _, folder = item.partition("=")
            results["sample_pairs"][label] = sample_pairs(Path(folder))
            print(label, json.dumps(results["sample_pairs"][label]), flush=True)
    if args.before:
        results["before"] = Path(args.before).read_text()
        results["before_label"] = args.before_label
    write_results(results)


if __name__ == "__main__":
    main()
