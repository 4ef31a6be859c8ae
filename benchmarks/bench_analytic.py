"""Speed (and a side accuracy check) of the analytic solution A and of the three-quadric solver.

Run: ``python -m pytest -m benchmark benchmarks/bench_analytic.py`` (``VIFUSE_BENCH_SMOKE=1`` for a
seconds-long version) or ``python benchmarks/bench_analytic.py``. Writes
``benchmarks/results/analytic_speed.{json,md}``.

Windows: two drones on analytic sinusoidal trajectories (the generator of tests/test_coop_analytic.py),
3 s at 30 Hz = 91 bearings per camera, both cameras synchronized, bearing noise 0.064 deg (0.5 px at
f = 450 px), one core. Reported: median single-window latency, batched windows/s, and the same for the
baseline (the plain least-squares solve of the same window's stacked linear system, numpy lstsq), plus
the three-quadric solver alone.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from test_coop_analytic import make_window, pair  # noqa: E402

from vifuse_cli.geometry import rotation_error_deg  # noqa: E402
from vifuse_cli.solvers import coop_analytic, polysolve  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def _baseline_lstsq(window) -> np.ndarray:
    """The plain least-squares solve of the same window's linear system (15 unknowns)."""
    bt = coop_analytic._stack([window])
    rows1, rows_p, _, _ = coop_analytic._linear_rows(bt)
    a = np.concatenate([rows1.reshape(-1, 16), rows_p.reshape(-1, 16)])
    return np.linalg.lstsq(a[:, :15], -a[:, 15], rcond=None)[0]


def _time_each(fn, items) -> np.ndarray:
    out = []
    for item in items:
        start = time.perf_counter()
        fn(item)
        out.append(time.perf_counter() - start)
    return np.array(out)


def run(smoke: bool = False, seed: int = 7) -> dict:
    rng = np.random.default_rng(seed)
    n_single = 10 if smoke else 200
    n_batch = 40 if smoke else 1000
    sigma = np.radians(0.064)
    windows, truths = [], []
    for k in range(max(n_single, n_batch)):
        w, t = make_window(pair(rng), sigma=sigma, rng=rng, window_id=k)
        windows.append(w)
        truths.append(t)
    n_bearings = len(windows[0].cam1)

    coop_analytic.solve_analytic(windows[0])  # warm-up
    single = _time_each(coop_analytic.solve_analytic, windows[:n_single])
    base_single = _time_each(_baseline_lstsq, windows[:n_single])

    start = time.perf_counter()
    solutions = coop_analytic.solve_analytic_batch(windows[:n_batch])
    batch_seconds = time.perf_counter() - start

    coefficients = rng.standard_normal((n_batch, 3, 10))
    poly_single = _time_each(polysolve.solve_quadratic_systems, coefficients[:n_single])
    start = time.perf_counter()
    polysolve.solve_quadratic_systems(coefficients)
    poly_batch = time.perf_counter() - start

    ok = [s.status == "ok" for s in solutions]
    rot = [float(rotation_error_deg(s.rotation, t[2])) for s, t in zip(solutions, truths, strict=False)
           if s.status == "ok"]
    rot_unrefined = [float(rotation_error_deg(s.extra["unrefined"]["rotation"], t[2]))
                     for s, t in zip(solutions, truths, strict=False) if s.status == "ok"]
    rot_linear = []
    for s, w, t in zip(solutions, windows, truths, strict=False):
        ref = w.reference
        r_lin = ref.rot_1[0].T @ s.extra["linear_rotation_a"] @ ref.rot_2[0]
        rot_linear.append(float(rotation_error_deg(r_lin, t[2])))
    scale = [abs(np.linalg.norm(s.position) / np.linalg.norm(t[0]) - 1) * 100
             for s, t in zip(solutions, truths, strict=False) if s.status == "ok"]

    result = {
        "benchmark": "analytic-speed",
        "smoke": smoke,
        "seed": seed,
        "machine": {"platform": platform.platform(), "processor": platform.processor() or "unknown",
                    "python": platform.python_version(), "numpy": np.__version__,
                    "load_average": list(os.getloadavg()), "cpu_count": os.cpu_count()},
        "bearings_per_camera": n_bearings,
        "analytic_single_median_us": float(np.median(single) * 1e6),
        "analytic_batched_windows_per_s": n_batch / batch_seconds,
        "baseline_lstsq_single_median_us": float(np.median(base_single) * 1e6),
        "ratio_single_analytic_over_lstsq": float(np.median(single) / np.median(base_single)),
        "polysolve_single_median_us": float(np.median(poly_single) * 1e6),
        "polysolve_batched_systems_per_s": n_batch / poly_batch,
        "accuracy": {
            "windows": n_batch, "success_rate": float(np.mean(ok)),
            "median_rotation_error_deg_refined": float(np.median(rot)),
            "median_rotation_error_deg_analytic_unrefined": float(np.median(rot_unrefined)),
            "median_rotation_error_deg_closed_form_projected": float(np.median(rot_linear)),
            "median_scale_error_pct": float(np.median(scale)),
        },
        "targets": {"analytic_single_median_us": 500, "analytic_batched_windows_per_s": 2000},
    }
    return result


def write(result: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    name = "analytic_speed_smoke" if result["smoke"] else "analytic_speed"
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=2))
    acc = result["accuracy"]
    lines = [
        "# Analytic solution A: speed (one core)",
        "",
        f"{result['bearings_per_camera']} bearings per camera, two synchronized cameras, 0.064 deg noise; "
        f"machine: {result['machine']['platform']}, load average {result['machine']['load_average']}.",
        "",
        "| quantity | measured | target |",
        "|---|---|---|",
        f"| analytic, single window, median | {result['analytic_single_median_us']:.0f} us | <= 500 us |",
        f"| analytic, batched | {result['analytic_batched_windows_per_s']:.0f} windows/s | >= 2000 |",
        f"| baseline: plain lstsq of the same system, single | {result['baseline_lstsq_single_median_us']:.0f} us"
        " | |",
        f"| ratio analytic / lstsq (single) | {result['ratio_single_analytic_over_lstsq']:.1f} | |",
        f"| three-quadric solver, single system | {result['polysolve_single_median_us']:.0f} us | |",
        f"| three-quadric solver, batched | {result['polysolve_batched_systems_per_s']:.0f} systems/s | |",
        "",
        "Side accuracy check on the same windows (not a protocol of BENCHMARKS.md):",
        "",
        "| median | value |",
        "|---|---|",
        f"| rotation error, A refined | {acc['median_rotation_error_deg_refined']:.4f} deg |",
        f"| rotation error, A before refinement | {acc['median_rotation_error_deg_analytic_unrefined']:.4f} deg |",
        f"| rotation error, closed form projected to SO(3) | "
        f"{acc['median_rotation_error_deg_closed_form_projected']:.4f} deg |",
        f"| scale error, A refined | {acc['median_scale_error_pct']:.3f} % |",
        f"| success rate | {acc['success_rate']:.3f} |",
        "",
        "Paper (MATLAB, i7 3.1 GHz, 4 s windows): A 1.1 ms, C 0.46 ms.",
    ]
    (RESULTS / f"{name}.md").write_text("\n".join(lines) + "\n")


@pytest.mark.benchmark
def test_bench_analytic() -> None:
    result = run(smoke=os.environ.get("VIFUSE_BENCH_SMOKE") == "1")
    write(result)
    assert result["accuracy"]["success_rate"] > 0.9


if __name__ == "__main__":
    res = run(smoke=os.environ.get("VIFUSE_BENCH_SMOKE") == "1")
    write(res)
    print(json.dumps(res, indent=2))
