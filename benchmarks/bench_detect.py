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
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from vifuse_cli.detect.camera import CameraModel  # noqa: E402
from vifuse_cli.detect.detector import FrameDetector  # noqa: E402
from vifuse_cli.detect.pairing import TargetGeometry  # noqa: E402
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


def speed_single_core(images: list[np.ndarray], repeats: int) -> dict:
    cv2.setNumThreads(1)
    cam = CameraModel.from_calibration(default_calibration())
    det = FrameDetector(cam, [TargetGeometry("bravo", TAGS_B, 0.04)])
    out = {}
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
    c0 = time.process_time()
    for img in images:
        b, g, r = cv2.split(img)
    out["cv2_split_fps_cpu"] = len(images) / (time.process_time() - c0)
    return out


def _decode_chunk(chunk: list[bytes]) -> int:
    cv2.setNumThreads(1)
    for data in chunk:
        cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return len(chunk)


def speed_end_to_end(n_frames: int, seed: int, workers: int) -> dict:
    from detect_fixtures import make_dataset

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
        # cv2.imdecode alone: one core, and the same pool shape
        c0 = time.perf_counter()
        for data in jpegs:
            cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        decode_1 = len(jpegs) / (time.perf_counter() - c0)
        chunks = [jpegs[i : i + 48] for i in range(0, len(jpegs), 48)]
        with ProcessPoolExecutor(workers) as pool:
            list(pool.map(_decode_chunk, chunks[:workers]))  # warm up
            c0 = time.perf_counter()
            list(pool.map(_decode_chunk, chunks))
            decode_pool = len(jpegs) / (time.perf_counter() - c0)
        c0 = time.perf_counter()
        detect_dataset(out, workers=workers)
        detect_pool = len(jpegs) / (time.perf_counter() - c0)
        c0 = time.perf_counter()
        detect_dataset(out, workers=1)
        detect_1 = len(jpegs) / (time.perf_counter() - c0)
    return {
        "frames": n_frames,
        "workers": workers,
        "imdecode_fps_1core": decode_1,
        "imdecode_fps_pool": decode_pool,
        "detect_fps_pool": detect_pool,
        "detect_fps_1core": detect_1,
        "ratio_detect_pool_vs_imdecode_pool": detect_pool / decode_pool,
        "ratio_detect_1core_vs_imdecode_1core": detect_1 / decode_1,
        "note": "detect includes reading the Parquet table, the pool start-up and writing bearings",
    }


def memory(n_small: int, n_large: int, seed: int) -> dict:
    """Peak RSS of a fresh process running detect_dataset (1 worker) on recordings of two lengths."""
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
    run = r"""
import resource, sys
sys.path.insert(0, {root!r})
from vifuse_cli.detect import detect_dataset
detect_dataset(sys.argv[1], workers=1, chunk_frames=48)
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


def write_results(results: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "detect.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = [
        "# Detector benchmark",
        "",
        f"Command: `{results['command']}`",
        "",
        f"Machine: {results['machine']}",
        "",
        "## Accuracy (JPEG 90, noise 2 DN, f = 450 px, 640x480)",
        "",
        "| lens / scene | frames | centroid median px | p95 px | both found | wrong pairs | "
        "bearing median deg | p90 deg | err / sigma |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for k, a in results["accuracy"].items():
        found = f"{a['both_found_rate']:.3f}" if a["both_found_rate"] is not None else "-"
        lines.append(
            f"| {k} | {a['frames']} | {a['centroid_median_px']:.3f} | {a['centroid_p95_px']:.3f} | "
            f"{found} ({a['both_visible_frames']}) | "
            f"{a['wrong_pairs']} ({100 * a['wrong_pair_rate']:.2f}%) | "
            f"{a['bearing_median_deg']:.4f} | {a['bearing_p90_deg']:.4f} | {a['sigma_ratio_median']:.2f} |"
        )
    s = results["speed_single_core"]
    lines += [
        "",
        "Issue targets: centroid median <= 0.1 px, p95 <= 0.3 px (tags >= 6 px); both found >= 99% "
        "(visible, >= 4 px; the distractor scenes include tags merged with red boxes); wrong pairs <= 0.1% "
        "with 3 distractors; bearing median <= 0.02 deg.",
        "",
        "## Speed, one core, decoded 640x480",
        "",
        "| mode | fps (CPU time) | fps (wall) | frames |",
        "|---|---|---|---|",
        "| tracking (track kept; includes its full-frame re-acquisitions) | "
        f"{s['tracking']['fps_cpu']:.0f} | "
        f"{s['tracking']['fps_wall']:.0f} | {s['tracking']['frames']} {s['tracking']['modes']} |",
        f"| tracking frames only | {s['tracking_frames_only']['fps_cpu']:.0f} | - | "
        f"{s['tracking_frames_only']['frames']} |",
        f"| full frame (tracker reset every frame) | {s['full']['fps_cpu']:.0f} | "
        f"{s['full']['fps_wall']:.0f} | "
        f"{s['full']['frames']} |",
        f"| (reference: cv2.split of the frame) | {s['cv2_split_fps_cpu']:.0f} | - | - |",
        "",
        "Issue targets: tracking >= 1000 fps, full frame >= 250 fps.",
        "",
    ]
    if "end_to_end" in results:
        e = results["end_to_end"]
        lines += [
            "## End to end from JPEG bytes",
            "",
            "| | fps |",
            "|---|---|",
            f"| cv2.imdecode alone, 1 core | {e['imdecode_fps_1core']:.0f} |",
            f"| cv2.imdecode alone, pool of {e['workers']} | {e['imdecode_fps_pool']:.0f} |",
            f"| detect_dataset, 1 worker | {e['detect_fps_1core']:.0f} |",
            f"| detect_dataset, pool of {e['workers']} | {e['detect_fps_pool']:.0f} |",
            f"| ratio pool / imdecode pool | {e['ratio_detect_pool_vs_imdecode_pool']:.2f} |",
            f"| ratio 1 core / imdecode 1 core | {e['ratio_detect_1core_vs_imdecode_1core']:.2f} |",
            "",
            f"{e['frames']} frames. {e['note']}. Issue target: >= 0.8x imdecode.",
            "",
        ]
    if "memory" in results:
        lines += [
            "## Memory (detect_dataset, 1 worker, fresh process): peak RSS",
            "",
            "| frames | peak RSS (kB) |",
            "|---|---|",
        ]
        lines += [f"| {n} | {m['peak_rss_kb']} |" for n, m in results["memory"].items()]
        lines.append("")
    (RESULTS / "detect.md").write_text("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=300, help="frames per accuracy sequence")
    ap.add_argument("--seeds", type=int, default=3, help="sequences per accuracy setting")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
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
    images, _ = _decoded_frames(20 if smoke else 120, args.seed + 50)
    results["speed_single_core"] = speed_single_core(images, 1 if smoke else 3)
    print(json.dumps(results["speed_single_core"]), flush=True)
    results["end_to_end"] = speed_end_to_end(24 if smoke else 400, args.seed + 60, args.workers)
    print(json.dumps(results["end_to_end"]), flush=True)
    if not smoke:
        results["memory"] = memory(100, 400, args.seed + 70)
        print(json.dumps(results["memory"]), flush=True)
    write_results(results)


if __name__ == "__main__":
    main()
