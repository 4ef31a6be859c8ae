"""Single-agent solver speed (BENCHMARKS.md speed): per-window latency of each method at 5 features x 6, 18,
30, 36 images (30, 90, 150, 180 bearings), single window and batched (``solve_batch`` on ``--batch`` windows,
the time per window), next to the plain least-squares solve of the same projected system (``np.linalg.lstsq`` on
the stacked 3n x (3K + 6) matrix, no reweighting, no |chi| = g) measured in the same run. Target: closed-form
and constrained <= 200 us per window at 5 features x 30 images. Writes benchmarks/results/single_speed.{json,md}.

    python benchmarks/bench_single_speed.py [--repeats 300] [--batch 200]     (VIFUSE_BENCH_SMOKE=1: seconds)
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # small matrices: one BLAS thread
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vifuse_cli.simulate.trajectory import random_flight  # noqa: E402
from vifuse_cli.simulate.windows import exact_single_window  # noqa: E402
from vifuse_cli.solvers.single_agent import SINGLE_METHODS  # noqa: E402
from vifuse_cli.solvers.single_batch import solve_batch  # noqa: E402
from vifuse_cli.solvers.single_closed_form import build_system  # noqa: E402
from vifuse_cli.solvers.single_simulation import room_tags  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def plain_lstsq(window) -> np.ndarray:
    """Baseline: the same lambda-free system (eq. 22 projected), stacked and solved by lstsq."""
    mu = np.einsum("nij,nj->ni", window.imu.rot_1, window.bearings)
    t = window.imu.times
    n, k = len(t), len(window.feature_ids)
    proj = np.eye(3)[None] - mu[:, :, None] * mu[:, None, :]
    a = np.zeros((n, 3, 3 * k + 6))
    a[np.arange(n)[:, None], :, 3 * window.feature_index[:, None] + np.arange(3)] = proj.transpose(0, 2, 1)
    a[:, :, 3 * k: 3 * k + 3] = -t[:, None, None] * proj
    a[:, :, 3 * k + 3:] = -0.5 * (t * t)[:, None, None] * proj
    b = np.einsum("nij,nj->ni", proj, window.imu.beta_1 + window.imu.rot_1 @ window.camera_centre)
    return np.linalg.lstsq(a.reshape(3 * n, -1), b.ravel(), rcond=None)[0]


def timeit(fn, arg, repeats: int) -> dict:
    """Wall time per call (min, p10, median) and CPU time of this thread per call (mean; robust to the other jobs
    on a shared machine, which only delay the wall clock)."""
    fn(arg)
    ts = []
    c0 = time.thread_time()
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(arg)
        ts.append(time.perf_counter() - t0)
    cpu = (time.thread_time() - c0) / repeats * 1e6
    ts = np.array(ts) * 1e6
    return {"min_us": float(ts.min()), "median_us": float(np.median(ts)), "p10_us": float(np.percentile(ts, 10)),
            "cpu_us": float(cpu)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--batch", type=int, default=200)
    args = ap.parse_args()
    smoke = os.environ.get("VIFUSE_BENCH_SMOKE") == "1"
    repeats = 10 if smoke else args.repeats
    n_batch = 8 if smoke else args.batch
    load0 = os.getloadavg()[0]
    rng = np.random.default_rng(0)
    flight = random_flight(rng, n_agents=1, duration=12.0)
    tags = room_tags(rng, 5)
    rows = []
    for n_img in (6, 18, 30, 36):
        length = 3.0
        w = exact_single_window(flight, flight.names[0], tags, 5.0, length, rate=(n_img - 1) / length,
                                sigma_rad=1e-3, rng=rng)
        assert len(np.unique(w.imu.times)) == n_img
        base = timeit(plain_lstsq, w, repeats)
        row = {"images": n_img, "bearings": len(w.bearings), "plain_lstsq": base}
        row["build_system"] = timeit(lambda x: build_system(x, False), w, repeats)
        for name in ("closed-form", "constrained", "bias", "ml"):
            row[name] = timeit(SINGLE_METHODS[name], w, max(3, repeats // (20 if name == "ml" else 1)))
        batch = [exact_single_window(flight, flight.names[0], tags, 4.0 + 5.0 * i / max(n_batch, 1), length,
                                     rate=(n_img - 1) / length, sigma_rad=1e-3, rng=rng) for i in range(n_batch)]
        for name, constrain in (("batch closed-form", False), ("batch constrained", True)):
            t = timeit(lambda ws, c=constrain: solve_batch(ws, c), batch, max(2, repeats // 100))
            row[name] = {k: v / n_batch for k, v in t.items()}
        rows.append(row)
    load = (load0, os.getloadavg()[0])
    out = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
                      f"{load[0]:.1f} at the start and {load[1]:.1f} at the end (shared)", "numpy": np.__version__,
           "rows": rows, "smoke": smoke, "batch": n_batch}
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = "single_speed_smoke" if smoke else "single_speed"
    (RESULTS / f"{stem}.json").write_text(json.dumps(out, indent=1))
    lines = ["# single-agent solver speed", "", out["machine"] + f", numpy {np.__version__}; single window, one thread.",
             "CPU time per window (thread time, mean) and wall min / median in us; ratio = method CPU / plain lstsq CPU. "
             f"Batched: solve_batch on {n_batch} windows, per window.",
             "",
             "| images x features | bearings | plain lstsq | closed-form | ratio | constrained | ratio | bias | ml | "
             "batch closed-form | ratio | batch constrained | ratio |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f = lambda d: f"**{d['cpu_us']:.0f}** ({d['min_us']:.0f} / {d['median_us']:.0f})"
        ratio = lambda m, r=r: f"{r[m]['cpu_us'] / r['plain_lstsq']['cpu_us']:.1f}"
        lines.append(f"| {r['images']} x 5 | {r['bearings']} | {f(r['plain_lstsq'])} | {f(r['closed-form'])} | "
                     f"{ratio('closed-form')} | {f(r['constrained'])} | {ratio('constrained')} | {f(r['bias'])} | "
                     f"{f(r['ml'])} | {f(r['batch closed-form'])} | {ratio('batch closed-form')} | "
                     f"{f(r['batch constrained'])} | {ratio('batch constrained')} |")
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
