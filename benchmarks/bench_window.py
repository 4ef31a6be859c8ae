"""`vifuse window` on a 10-minute two-drone 400 Hz flight: time, and memory flat in the number of windows.

Run: ``python benchmarks/bench_window.py [--seed 0]`` or ``pytest -m benchmark benchmarks/bench_window.py``
(``VIFUSE_BENCH_SMOKE=1``: a 40 s flight). Writes ``benchmarks/results/window.{json,md}``.

A simulated dataset (imu 400 Hz, cameras 30 Hz both ways, mocap 100 Hz) is written as ingest + detect
would; then, each in a fresh subprocess so peak RSS is its own:

- ``build_windows`` at 3 s / 0.5 s stride (about 1200 windows) and at 3 s / 2 s stride (4x fewer):
  peak RSS of the two runs and the RSS sampled every 100 windows during the 0.5 s run (its slope per
  1000 windows is the memory growth with the number of windows);
- ``read_windows`` streaming the whole table back: peak RSS and windows/s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RESULTS = Path(__file__).resolve().parent / "results"

CHILD = r"""
import json, sys, time
from pathlib import Path
import vifuse_cli.window.build as build
from vifuse_cli.window import read_windows

def status_mb(key):
    # VmHWM (peak) is per address space, reset at exec; getrusage's ru_maxrss survives exec (parent's peak)
    for line in open('/proc/self/status'):
        if line.startswith(key + ':'):
            return int(line.split()[1]) / 1024

def rss_mb():
    return status_mb('VmRSS')

baseline = rss_mb()

task, dataset, stride = sys.argv[1], Path(sys.argv[2]), float(sys.argv[3])
samples = []
if task == 'build':
    orig = build.iter_coop_windows
    def wrapped(*a, **k):
        for i, w in enumerate(orig(*a, **k)):
            if i % 100 == 0:
                samples.append((i, rss_mb()))
            yield w
    build.iter_coop_windows = wrapped
    t0 = time.perf_counter(); c0 = time.process_time()
    build.build_windows(dataset, length=3.0, stride=stride, mode='coop')
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = json.loads((dataset / 'manifest.json').read_text())['window']['windows']
else:  # two passes: the first warms the allocators, the second shows whether memory keeps growing
    wall = cpu = 0.0
    count = 0
    for rep in range(2):
        t0 = time.perf_counter(); c0 = time.process_time()
        n = 0
        for i, w in enumerate(read_windows(dataset, 'coop', only_ok=False)):
            n += 1
            if i % 100 == 0:
                samples.append((count + i, rss_mb()))
        count += n
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0  # the second pass
print(json.dumps({'task': task, 'stride_s': stride, 'windows': n, 'wall_s': wall, 'cpu_s': cpu,
                  'peak_rss_mb': status_mb('VmHWM'), 'rss_after_imports_mb': baseline, 'rss_samples': samples}))
"""


def _child(task: str, dataset: Path, stride: float) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", CHILD, task, str(dataset), str(stride)], capture_output=True,
                         text=True, env=env, check=True, timeout=3600)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _slope_mb_per_1000(samples: list, skip: int = 100) -> float | None:
    pts = np.array(samples, dtype=float)
    pts = pts[pts[:, 0] >= skip]  # after the first batches are allocated
    if len(pts) < 3:
        return None
    return float(np.polyfit(pts[:, 0], pts[:, 1], 1)[0] * 1000)


def run(seed: int = 0, smoke: bool | None = None) -> dict:
    from benchmarks.bench_preintegration import machine
    from tests.test_window_build import make_dataset
    from vifuse_cli.simulate.trajectory import random_flight

    smoke = bool(os.environ.get("VIFUSE_BENCH_SMOKE")) if smoke is None else smoke
    duration = 40.0 if smoke else 600.0
    rng = np.random.default_rng(seed)
    flight = random_flight(rng, scenario="loops", duration=duration, yaw_mode="face")
    with tempfile.TemporaryDirectory(prefix="vifuse-bench-window-") as tmp:
        ds = Path(tmp) / "ds"
        t0 = time.perf_counter()
        make_dataset(ds, flight, imu_rate=400.0, cam_rate=30.0,
                     gyro_bias={flight.names[0]: [0.004, -0.003, 0.002]}, gyro_noise=1.7e-4 * 20, rng=rng)
        gen_s = time.perf_counter() - t0
        dense = _child("build", ds, 0.5)
        statuses = json.loads((ds / "manifest.json").read_text())["window"]["status_counts"]
        reader = _child("read", ds, 0.5)
        table_mb = (ds / "windows.parquet").stat().st_size / 2**20
        sparse = _child("build", ds, 2.0)
    result = {
        "benchmark": "window", "seed": seed, "smoke": smoke, "flight_s": duration, "imu_rate_hz": 400.0,
        "camera_rate_hz": 30.0, "agents": 2, "machine": machine(), "dataset_generation_s": gen_s,
        "build_stride_0.5": dense, "build_stride_2.0": sparse, "read_stride_0.5": reader,
        "status_counts_stride_0.5": statuses, "windows_parquet_mb": table_mb,
        "rss_growth_mb_per_1000_windows_build": _slope_mb_per_1000(dense["rss_samples"]),
        "rss_growth_mb_per_1000_windows_read": _slope_mb_per_1000(reader["rss_samples"]),
        "rss_growth_mb_per_1000_windows_read_second_pass": _slope_mb_per_1000(reader["rss_samples"],
                                                                              skip=reader["windows"]),
        "peak_rss_ratio_dense_vs_sparse": dense["peak_rss_mb"] / sparse["peak_rss_mb"],
        "read_rss_max_pass1_mb": max((mb for i, mb in reader["rss_samples"] if i < reader["windows"]), default=None),
        "read_rss_max_pass2_mb": max((mb for i, mb in reader["rss_samples"] if i >= reader["windows"]), default=None),
    }
    write(result)
    return result


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:+.2f} MB per 1000 windows"


def write(result: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    name = "window" + ("-smoke" if result["smoke"] else "")
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
    d, s, r = result["build_stride_0.5"], result["build_stride_2.0"], result["read_stride_0.5"]
    m = result["machine"]
    g_build = result["rss_growth_mb_per_1000_windows_build"]
    g_read = result["rss_growth_mb_per_1000_windows_read"]
    lines = [
        f"# Window benchmark ({result['flight_s']:.0f} s, two drones, IMU 400 Hz, cameras 30 Hz, seed {result['seed']})",
        "", f"Machine: {m['cpu']}, {m['cores']} cores shared with other sessions, load average "
        f"{', '.join(f'{x:.2f}' for x in m['load_average'])}.", "",
        "| run | windows | wall s | CPU s | ms CPU / window | peak RSS MB (VmHWM) |", "|---|---:|---:|---:|---:|---:|",
        f"| build, 3 s / 0.5 s stride | {d['windows']} | {d['wall_s']:.1f} | {d['cpu_s']:.1f} | "
        f"{1e3 * d['cpu_s'] / max(d['windows'], 1):.1f} | {d['peak_rss_mb']:.0f} |",
        f"| build, 3 s / 2 s stride | {s['windows']} | {s['wall_s']:.1f} | {s['cpu_s']:.1f} | "
        f"{1e3 * s['cpu_s'] / max(s['windows'], 1):.1f} | {s['peak_rss_mb']:.0f} |",
        f"| read_windows (stream all, 2nd pass) | {r['windows']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | "
        f"{1e3 * r['cpu_s'] / max(r['windows'], 1):.1f} | {r['peak_rss_mb']:.0f} |",
        "",
        f"Peak RSS, 0.5 s vs 2 s stride: ratio {result['peak_rss_ratio_dense_vs_sparse']:.3f} for "
        f"{d['windows'] / max(s['windows'], 1):.1f}x the windows. RSS growth during the loop: "
        f"{'n/a' if g_build is None else f'{g_build:+.2f}'} MB per 1000 windows (build), "
        f"{'n/a' if g_read is None else f'{g_read:+.2f}'} MB per 1000 windows (read, two passes over the table; "
        f"second pass alone {_fmt(result['rss_growth_mb_per_1000_windows_read_second_pass'])}). "
        f"RSS while reading (every 100 windows, both passes): {', '.join(f'{mb:.0f}' for _, mb in r['rss_samples'])} MB.",
        f"Largest RSS while reading: first pass {result['read_rss_max_pass1_mb']} MB, second pass "
        f"{result['read_rss_max_pass2_mb']} MB (same table again: growth would show here).",
        f"RSS after imports: {d['rss_after_imports_mb']:.0f} MB; during the 0.5 s build loop (every 100 windows): "
        f"{', '.join(f'{mb:.0f}' for _, mb in d['rss_samples'])} MB.",
        f"windows.parquet: {result['windows_parquet_mb']:.1f} MB. Status counts (0.5 s stride): "
        f"{result['status_counts_stride_0.5']}.", "",
    ]
    (RESULTS / f"{name}.md").write_text("\n".join(lines))


@pytest.mark.benchmark
def test_bench_window():
    result = run()
    assert result["peak_rss_ratio_dense_vs_sparse"] < 1.2


if __name__ == "__main__":
    seed = int(sys.argv[sys.argv.index("--seed") + 1]) if "--seed" in sys.argv else 0
    print(json.dumps(run(seed), indent=2, default=str)[:4000])
