"""Interleaved A/B of the detector's tracking loop: two source trees, the same frames, alternating runs.

This VM's speed drifts by +-20 % from minute to minute (bench_detect's cv2.split reference row moves with it),
so a single run of one tree says little about a change; the ratio of runs taken in turn does.

    python benchmarks/ab_tracking.py --old /path/to/old/tree --new . --alternations 6

Each run is a fresh process with the tree first on ``sys.path``: bench_detect's tracking frames (seed 50,
120 frames, JPEG 90), one warm pass, then 3 x 120 frames timed with ``time.process_time``. Results go to
``benchmarks/results/ab_tracking.md`` / ``.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUN = r"""
import pickle, sys, time
tree, frames = sys.argv[1], sys.argv[2]
sys.path.insert(0, tree)
import cv2
cv2.setNumThreads(1)
from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.detect.detector import FrameDetector
from vifuse_cli.detect.pairing import TargetGeometry
from vifuse_cli.detect.segment import jpeg_chroma_step
from vifuse_cli.detect.synthetic import TAGS_B, default_calibration
images, jpegs = pickle.load(open(frames, "rb"))
det = FrameDetector(CameraModel.from_calibration(default_calibration()), [TargetGeometry("bravo", TAGS_B, 0.04)],
                    compression_step_dn=jpeg_chroma_step(jpegs[0]))
for k, img in enumerate(images):
    det.process(img, 1_000_000_000 + k * 33_333_333)
cpu, n = 0.0, 0
for _ in range(3):
    det.reset()
    for k, img in enumerate(images):
        c0 = time.process_time()
        det.process(img, 1_000_000_000 + k * 33_333_333)
        cpu += time.process_time() - c0
        n += 1
print(n / cpu)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, required=True, help="source tree of the reference (e.g. a git worktree)")
    ap.add_argument("--new", type=Path, default=HERE.parent, help="source tree under test (default: this one)")
    ap.add_argument("--alternations", type=int, default=6)
    args = ap.parse_args()
    sys.path.insert(0, str(HERE))
    import bench_detect  # the benchmark's own frames

    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    runs: dict[str, list[float]] = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as tmp:
        frames = Path(tmp) / "frames.pkl"
        images, jpegs = bench_detect._decoded_frames(120, 50)
        frames.write_bytes(pickle.dumps((images, jpegs)))
        for k in range(args.alternations):
            order = ("old", "new") if k % 2 == 0 else ("new", "old")  # neither side always runs first
            for side in order:
                tree = str((args.old if side == "old" else args.new).resolve())
                out = subprocess.run([sys.executable, "-c", RUN, tree, str(frames)], env=env, check=True,
                                     capture_output=True, text=True).stdout
                runs[side].append(float(out.strip().splitlines()[-1]))
    pair_ratios = [n / o for o, n in zip(runs["old"], runs["new"], strict=True)]
    result = {"old": str(args.old), "new": str(args.new), "runs_fps_cpu": runs,
              "median_fps_cpu": {s: statistics.median(v) for s, v in runs.items()},
              "median_pair_ratio": statistics.median(pair_ratios), "load1": os.getloadavg()[0]}
    out_dir = HERE / "results"
    (out_dir / "ab_tracking.json").write_text(json.dumps(result, indent=2) + "\n")
    med = result["median_fps_cpu"]
    (out_dir / "ab_tracking.md").write_text(
        "# Detector tracking loop, interleaved A/B\n\n"
        f"Command: `python benchmarks/ab_tracking.py --old {args.old} --new {args.new} "
        f"--alternations {args.alternations}`\n\n"
        "| tree | runs (fps, CPU) | median |\n|---|---|---|\n"
        + "".join(f"| {s} | {', '.join(f'{x:.0f}' for x in runs[s])} | {med[s]:.0f} |\n" for s in ("old", "new"))
        + f"\nMedian of the per-alternation ratios new / old: **{result['median_pair_ratio']:.2f}**. "
        f"Load (1 min) at the end: {result['load1']:.1f}.\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
