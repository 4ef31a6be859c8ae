"""Speed (and a side accuracy check) of the analytic solution A and of the three-quadric solver.

Run: ``python -m pytest -m benchmark benchmarks/bench_analytic.py`` (``VIFUSE_BENCH_SMOKE=1`` for a
seconds-long version) or ``python benchmarks/bench_analytic.py``. Writes
``benchmarks/results/analytic_speed.{json,md}``.

Windows: coop-loops flights of the shared simulator (``simulate.trajectory.random_flight``, exact
preintegration from ``simulate.windows.exact_coop_window``), 3 s at 30 Hz = 91 bearings per camera,
both cameras synchronized, lever arms (camera centres, two tags 0.1 m either side), bearing noise
0.5 px at f = 450 px (0.064 deg). One process, one thread. Reported: median single-window latency
and batched windows/s, in wall-clock and in CPU time of this process (the machine is shared: CPU time
is the fairer figure), with the baseline of BENCHMARKS.md measured in the same run (the plain
least-squares solve of the same window's stacked linear system, numpy lstsq), plus the three-quadric
solver alone.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core (effective only if numpy is not loaded yet)
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vifuse_cli.geometry import rotation_error_deg  # noqa: E402
from vifuse_cli.simulate.trajectory import random_flight  # noqa: E402
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window  # noqa: E402
from vifuse_cli.solvers import coop_analytic, polysolve  # noqa: E402

LEVER = dict(camera_centre_1=[0.06, 0.01, 0.03], camera_centre_2=[0.05, -0.02, 0.02],
             tags_1=[[0.0, 0.1, 0.03], [0.0, -0.1, 0.03]], tags_2=[[0.1, 0.0, 0.02], [-0.1, 0.0, 0.02]])
SIGMA_RAD = 0.5 / 450.0

RESULTS = ROOT / "benchmarks" / "results"


def _baseline_lstsq(window) -> np.ndarray:
    """The plain least-squares solve of the same window's linear system (15 unknowns)."""
    bt = coop_analytic._stack([window])
    rows1, rows_p, _, _ = coop_analytic._linear_rows(bt)
    a = np.concatenate([rows1.reshape(-1, 16), rows_p.reshape(-1, 16)])
    return np.linalg.lstsq(a[:, :15], -a[:, 15], rcond=None)[0]


def _time_each(fn, items) -> tuple[np.ndarray, np.ndarray]:
    wall, cpu = [], []
    for item in items:
        w0, c0 = time.perf_counter(), time.process_time()
        fn(item)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return np.array(wall), np.array(cpu)


#: the stages of solve_analytic whose share of a single call the profile reports (cumulative time)
PROFILE_STAGES = {
    "polysolve.solve_quadratic_systems": ("polysolve.py", "solve_quadratic_systems"),
    "three-quadric stages (chart, quadrics, roots, costs; polysolve included)": ("coop_analytic.py", "_analytic_stage"),
    "refinement (Levenberg-Marquardt)": ("coop_analytic.py", "_refine"),
    "reweighted (xi, eta) solves": ("coop_analytic.py", "_reweighted_linear_unknowns"),
    "stacking the window's arrays": ("coop_analytic.py", "_stack"),
    "camera-1 rows": ("coop_analytic.py", "_camera1_rows"),
    "eq.-9 pair rows, compressed": ("coop_analytic.py", "_compressed_pair_rows"),
    "QR of the linear rows": ("coop_analytic.py", "_qr_factor"),
    "Property 1 scale signal": ("coop_analytic.py", "_scale_signals"),
    "covariances": ("coop_analytic.py", "_state_covariances"),
}


def profile_shares(windows) -> dict[str, float]:
    """Share (%) of solve_analytic's single-window time spent in each of PROFILE_STAGES (cProfile, cumulative;
    the profiler's own per-call overhead is included, which inflates stages made of many small calls)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    for w in windows:
        coop_analytic.solve_analytic(w)
    prof.disable()
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    total = max(v[3] for (f, _, name), v in stats.items() if name == "solve_analytic")
    out = {"function calls per window (cProfile, Python and C)": sum(v[1] for v in stats.values()) / len(windows)}
    for label, (file, func) in PROFILE_STAGES.items():
        out[label] = 100.0 * sum(v[3] for (f, _, name), v in stats.items() if f.endswith(file) and name == func) / total
    return out


#: the implementation before the last speed work (branch anafast: main at efd6227), timed alongside
BASELINE_REV = "efd6227"


def load_baseline(rev: str = BASELINE_REV):
    """(coop_analytic, polysolve) modules as they were at git revision ``rev`` (None when git or the revision
    is not available): the previous implementation, to time in the same run as the current one."""
    import importlib.util
    import subprocess
    import tempfile

    folder = Path(tempfile.mkdtemp(prefix="vifuse_baseline_"))
    modules = []
    for name in ("polysolve", "coop_analytic"):
        shown = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:vifuse_cli/solvers/{name}.py"],
                               capture_output=True, text=True, check=False)
        if shown.returncode != 0:
            return None
        source = shown.stdout.replace("from vifuse_cli.solvers import polysolve",
                                      "import vifuse_baseline_polysolve as polysolve")
        path = folder / f"vifuse_baseline_{name}.py"
        path.write_text(source)
        spec = importlib.util.spec_from_file_location(f"vifuse_baseline_{name}", path)
        module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
        sys.modules[f"vifuse_baseline_{name}"] = module
        spec.loader.exec_module(module)  # type: ignore[union-attr]
        modules.append(module)
    return modules[1], modules[0]


def _solution_differences(new: list, old: list) -> dict:
    """Largest relative differences of P, V (over their norms) and R between two lists of solutions of the same
    windows (those ok in both), and how many statuses differ."""
    both = [(a, b) for a, b in zip(new, old, strict=True) if a.status == "ok" and b.status == "ok"]
    dp = [float(np.linalg.norm(a.position - b.position) / np.linalg.norm(b.position)) for a, b in both]
    dv = [float(np.linalg.norm(a.velocity - b.velocity) / np.linalg.norm(b.velocity)) for a, b in both]
    dr = [float(np.linalg.norm(a.rotation - b.rotation)) for a, b in both]
    return {"windows_ok_in_both": len(both), "status_differs": sum(a.status != b.status for a, b in zip(new, old, strict=True)),
            "max_position_rel": max(dp, default=float("nan")), "max_velocity_rel": max(dv, default=float("nan")),
            "max_rotation": max(dr, default=float("nan")), "median_position_rel": float(np.median(dp)) if dp else float("nan")}


def _interleaved_cpu(fns: list, items) -> list[np.ndarray]:
    """CPU seconds of each ``fn(item)``, the functions alternated per item (same load for all)."""
    out: list[list[float]] = [[] for _ in fns]
    for item in items:
        for k, fn in enumerate(fns):
            c0 = time.process_time()
            fn(item)
            out[k].append(time.process_time() - c0)
    return [np.array(x) for x in out]


def _uptime() -> str:
    import subprocess

    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def make_windows(n: int, rng: np.random.Generator, two_cameras: bool = True):
    windows, truths = [], []
    per_flight = 10
    while len(windows) < n:
        flight = random_flight(rng)
        for t0 in np.linspace(3.6, 8.8, per_flight):
            w = exact_coop_window(flight, "drone0", "drone1", float(t0), 3.0, rate_2=30.0 if two_cameras else None,
                                  sigma_rad=SIGMA_RAD, rng=rng, window_id=len(windows), **LEVER)
            windows.append(w)
            truths.append(coop_truth(flight, "drone0", "drone1", float(t0) + 3.0))
    return windows[:n], truths[:n]


def _accuracy(solutions, truths, windows) -> dict:
    ok = [s.status == "ok" for s in solutions]
    good = [(s, t, w) for s, t, w in zip(solutions, truths, windows, strict=True) if s.status == "ok"]
    rot = [float(rotation_error_deg(s.rotation, t[2])) for s, t, _ in good]
    rot_unrefined = [float(rotation_error_deg(s.extra["unrefined"]["rotation"], t[2])) for s, t, _ in good]
    rot_linear = []
    for s, t, w in good:
        ref = w.reference
        r_lin = ref.rot_1[0].T @ s.extra["linear_rotation_a"] @ ref.rot_2[0]
        rot_linear.append(float(rotation_error_deg(r_lin, t[2])))
    scale = [abs(np.linalg.norm(s.position) / np.linalg.norm(t[0]) - 1) * 100 for s, t, _ in good]
    return {
        "windows": len(solutions), "success_rate": float(np.mean(ok)),
        "median_rotation_error_deg_refined": float(np.median(rot)),
        "median_rotation_error_deg_analytic_unrefined": float(np.median(rot_unrefined)),
        "median_rotation_error_deg_closed_form_projected": float(np.median(rot_linear)),
        "median_scale_error_pct": float(np.median(scale)),
        "p90_rotation_error_deg_refined": float(np.quantile(rot, 0.9)),
    }


def run(smoke: bool = False, seed: int = 7) -> dict:
    rng = np.random.default_rng(seed)
    n_single = 10 if smoke else 200
    n_batch = 40 if smoke else 1000
    windows, truths = make_windows(max(n_single, n_batch), rng)
    n_bearings = len(windows[0].cam1)

    uptime_start = _uptime()
    coop_analytic.solve_analytic(windows[0])  # warm-up
    single, single_cpu = _time_each(coop_analytic.solve_analytic, windows[:n_single])
    base_single, base_cpu = _time_each(_baseline_lstsq, windows[:n_single])

    w0, c0 = time.perf_counter(), time.process_time()
    solutions = coop_analytic.solve_analytic_batch(windows[:n_batch])
    batch_wall, batch_cpu = time.perf_counter() - w0, time.process_time() - c0

    coefficients = rng.standard_normal((n_batch, 3, 10))
    poly_single, poly_single_cpu = _time_each(polysolve.solve_quadratic_systems, coefficients[:n_single])
    w0, c0 = time.perf_counter(), time.process_time()
    polysolve.solve_quadratic_systems(coefficients)
    poly_wall, poly_cpu = time.perf_counter() - w0, time.process_time() - c0

    shares = profile_shares(windows[:5 if smoke else 40])
    comparison = None
    baseline = load_baseline()
    if baseline is not None:
        old, old_poly = baseline
        old.solve_analytic(windows[0])
        new_cpu, old_cpu = _interleaved_cpu([coop_analytic.solve_analytic, old.solve_analytic], windows[:n_single])
        same = _solution_differences([coop_analytic.solve_analytic(w) for w in windows[:n_single]],
                                     [old.solve_analytic(w) for w in windows[:n_single]])
        floor_add = float(np.median(_interleaved_cpu([lambda w: w.cam1.bearings + w.cam1.bearings],
                                                     windows[:n_single] * 5)[0]) * 1e6)
        n_cmp = 40 if smoke else 400
        new_b, old_b = _interleaved_cpu([coop_analytic.solve_analytic_batch, old.solve_analytic_batch],
                                        [windows[:n_cmp]] * 3)
        pn, po = _interleaved_cpu([polysolve.solve_quadratic_systems, old_poly.solve_quadratic_systems],
                                  [coefficients[:n_cmp]] * 3)
        comparison = {"revision": BASELINE_REV, "single_median_cpu_us": float(np.median(new_cpu) * 1e6),
                      "single_median_cpu_us_baseline": float(np.median(old_cpu) * 1e6),
                      "single_speedup_median": float(np.median(old_cpu / new_cpu)),
                      "floor_numpy_add_us": floor_add, "same_solution": same,
                      "batch_windows": n_cmp, "batched_windows_per_cpu_s": n_cmp / float(np.median(new_b)),
                      "batched_windows_per_cpu_s_baseline": n_cmp / float(np.median(old_b)),
                      "polysolve_batched_systems_per_cpu_s": n_cmp / float(np.median(pn)),
                      "polysolve_batched_systems_per_cpu_s_baseline": n_cmp / float(np.median(po))}
    one_cam, one_truth = make_windows(10 if smoke else 200, rng, two_cameras=False)
    one_solutions = coop_analytic.solve_analytic_batch(one_cam)

    accuracy = _accuracy(solutions, truths, windows)
    n_bearings = len(windows[0].cam1)

    result = {
        "benchmark": "analytic-speed",
        "smoke": smoke,
        "seed": seed,
        "machine": {"platform": platform.platform(), "processor": platform.processor() or "unknown",
                    "python": platform.python_version(), "numpy": np.__version__,
                    "load_average": list(os.getloadavg()), "cpu_count": os.cpu_count()},
        "bearings_per_camera": n_bearings,
        "analytic_single_median_us": float(np.median(single) * 1e6),
        "analytic_single_median_cpu_us": float(np.median(single_cpu) * 1e6),
        "analytic_batched_windows_per_s": n_batch / batch_wall,
        "analytic_batched_windows_per_cpu_s": n_batch / batch_cpu,
        "baseline_lstsq_single_median_us": float(np.median(base_single) * 1e6),
        "baseline_lstsq_single_median_cpu_us": float(np.median(base_cpu) * 1e6),
        "ratio_single_analytic_over_lstsq": float(np.median(single) / np.median(base_single)),
        "ratio_single_cpu": float(np.median(single_cpu) / np.median(base_cpu)),
        "ratio_batched_cpu": float(batch_cpu / n_batch / np.median(base_cpu)),
        "polysolve_single_median_us": float(np.median(poly_single) * 1e6),
        "polysolve_single_median_cpu_us": float(np.median(poly_single_cpu) * 1e6),
        "polysolve_batched_systems_per_s": n_batch / poly_wall,
        "polysolve_batched_systems_per_cpu_s": n_batch / poly_cpu,
        "one_camera_accuracy": _accuracy(one_solutions, one_truth, one_cam),
        "accuracy": accuracy,
        "targets": {"analytic_single_median_us": 500, "analytic_batched_windows_per_s": 2000},
        "single_profile_shares_pct": shares,
        "same_run_vs_previous_implementation": comparison,
        "uptime_start": uptime_start,
        "uptime_end": _uptime(),
    }
    return result


def write(result: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    name = "analytic_speed_smoke" if result["smoke"] else "analytic_speed"
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=2))
    r = result
    lines = [
        "# Analytic solution A: speed (one process, one thread)",
        "",
        f"coop-loops flights, {r['bearings_per_camera']} bearings per camera, two synchronized cameras, "
        "lever arms, 0.5 px noise (0.064 deg).",
        f"Machine: {r['machine']['platform']}, {r['machine']['cpu_count']} cores shared with other jobs, "
        f"load average {', '.join(f'{x:.1f}' for x in r['machine']['load_average'])}: wall-clock figures "
        "are inflated by waiting for a core; CPU time of this process is the fairer figure.",
        "",
        "| quantity | wall clock | CPU time | target |",
        "|---|---|---|---|",
        f"| analytic, single window, median | {r['analytic_single_median_us']:.0f} us | "
        f"{r['analytic_single_median_cpu_us']:.0f} us | <= 500 us |",
        f"| analytic, batched | {r['analytic_batched_windows_per_s']:.0f} windows/s | "
        f"{r['analytic_batched_windows_per_cpu_s']:.0f} windows/s | >= 2000 windows/s |",
        f"| baseline: plain lstsq of the same linear system, single | {r['baseline_lstsq_single_median_us']:.0f} us"
        f" | {r['baseline_lstsq_single_median_cpu_us']:.0f} us | |",
        f"| ratio analytic / lstsq (single, wall) | {r['ratio_single_analytic_over_lstsq']:.1f} | | |",
        f"| three-quadric solver, one system | {r['polysolve_single_median_us']:.0f} us | "
        f"{r['polysolve_single_median_cpu_us']:.0f} us | |",
        f"| three-quadric solver, batched | {r['polysolve_batched_systems_per_s']:.0f} systems/s | "
        f"{r['polysolve_batched_systems_per_cpu_s']:.0f} systems/s | |",
        "",
        "Side accuracy check on the same windows (not a protocol of BENCHMARKS.md; medians):",
        "",
        "| | two cameras | one camera |",
        "|---|---|---|",
    ]
    two, one = r["accuracy"], r["one_camera_accuracy"]
    for key, label, fmt in [
        ("median_rotation_error_deg_refined", "rotation error, A refined (deg)", ".4f"),
        ("p90_rotation_error_deg_refined", "rotation error, A refined, 90th percentile (deg)", ".4f"),
        ("median_rotation_error_deg_analytic_unrefined", "rotation error, A before refinement (deg)", ".4f"),
        ("median_rotation_error_deg_closed_form_projected", "rotation error, closed form C projected (deg)",
         ".4f"),
        ("median_scale_error_pct", "scale error, A refined (%)", ".3f"),
        ("success_rate", "success rate", ".3f"),
    ]:
        lines.append(f"| {label} | {two[key]:{fmt}} | {one[key]:{fmt}} |")
    lines += [
        "",
        "Success = status ok; the error rows are over those windows. With one camera on these loops the",
        "problem is weakly conditioned: an ad-hoc check (60 windows, seed 3) found about a third of them",
        "ending in a different local minimum than a refinement started at the truth (median 2.0 deg vs",
        "0.97 deg from the truth); the 90th percentile above shows them. Windows whose residual stays far",
        "above the noise are reported `inconsistent`, not ok.",
        "",
        f"CPU-time ratios to the baseline measured in the same run: single {r['ratio_single_cpu']:.1f}x, "
        f"batched {r['ratio_batched_cpu']:.2f}x per window.",
        "",
        *_comparison_lines(r["same_run_vs_previous_implementation"]),
        "Where a single call's time goes (cProfile, cumulative share of `solve_analytic`, 40 windows; nested: "
        "the three-quadric stages include polysolve):",
        "",
        "| stage | share of the call |",
        "|---|---|",
        *[f"| {k} | {v:.0f}% |" for k, v in r["single_profile_shares_pct"].items() if not k.startswith("function")],
        "",
        f"A single call makes {r['single_profile_shares_pct']['function calls per window (cProfile, Python and C)']:.0f} "
        "function calls (cProfile count: numpy's Python wrappers and the C functions they call; array operators are "
        "not counted). Its work: two three-quadric solves (stage 1 at the closed form's chart, stage 2 after the "
        "1/lambda reweighting; a third re-centred one on about a quarter of the two-camera windows, three more charts "
        "where the first root is far from the closed form), each a Macaulay null space, a pivoted QR, an 8 x 8 "
        "eigenproblem and complex Newton polish of 8 roots; two QR eliminations; the depth-reweighted (xi, eta) "
        "solves; about 4 Gauss-Newton evaluations of the refinement; the diagnostics. Each numpy call costs one to "
        "several times the numpy-add floor of the same run, so 500 us is a budget of roughly 100-300 calls: the "
        "three-quadric solves alone take more (about 70 calls each). What is left is call overhead spread over "
        "every stage; the batched path amortizes it over windows, where the arithmetic (QR of the 2n x 16 rows, the "
        "batched null spaces and eigenproblems, the refinement's feature Gram matrices) is what remains.",
        "",
        f"`uptime` at the start: {r['uptime_start']}; at the end: {r['uptime_end']}.",
        "",
        "Paper (MATLAB, i7 3.1 GHz, 4 s windows): A 1.1 ms, C 0.46 ms per window.",
    ]
    (RESULTS / f"{name}.md").write_text("\n".join(lines) + "\n")


def _comparison_lines(c: dict | None) -> list[str]:
    if c is None:
        return ["(The previous implementation could not be loaded from git: no same-run comparison.)", ""]
    return [
        f"Same run, the calls alternated with the previous implementation (git {c['revision']}, loaded from git "
        "by this script), CPU time:",
        "",
        "| quantity | now | previous | ratio |",
        "|---|---|---|---|",
        f"| analytic, single window, median | {c['single_median_cpu_us']:.0f} us | "
        f"{c['single_median_cpu_us_baseline']:.0f} us | {c['single_speedup_median']:.2f}x faster (median of "
        "per-window ratios) |",
        f"| analytic, batched ({c['batch_windows']} windows, median of 3) | {c['batched_windows_per_cpu_s']:.0f} "
        f"windows/s | {c['batched_windows_per_cpu_s_baseline']:.0f} windows/s | "
        f"{c['batched_windows_per_cpu_s'] / c['batched_windows_per_cpu_s_baseline']:.2f}x |",
        f"| floor: one numpy add of (n, 3) arrays, same run | {c['floor_numpy_add_us']:.1f} us | | |",
        f"| three-quadric solver, batched | {c['polysolve_batched_systems_per_cpu_s']:.0f} systems/s | "
        f"{c['polysolve_batched_systems_per_cpu_s_baseline']:.0f} systems/s | "
        f"{c['polysolve_batched_systems_per_cpu_s'] / c['polysolve_batched_systems_per_cpu_s_baseline']:.2f}x |",
        "",
        f"Same solutions: on the {c['same_solution']['windows_ok_in_both']} single windows ok in both, the refined P, V, R "
        f"of this code and of {c['revision']} differ by at most {c['same_solution']['max_position_rel']:.1e} (position, "
        f"relative), {c['same_solution']['max_velocity_rel']:.1e} (velocity, relative), "
        f"{c['same_solution']['max_rotation']:.1e} (rotation matrix, Frobenius); "
        f"{c['same_solution']['status_differs']} statuses differ. (The refinement stops at a relative cost decrease of "
        "1e-9, so two implementations that round differently stop at points of the same minimum that far apart.)",
        "",
    ]


@pytest.mark.benchmark
def test_bench_analytic() -> None:
    result = run(smoke=os.environ.get("VIFUSE_BENCH_SMOKE") == "1")
    write(result)
    assert result["accuracy"]["success_rate"] > 0.9


if __name__ == "__main__":
    res = run(smoke=os.environ.get("VIFUSE_BENCH_SMOKE") == "1")
    write(res)
    print(json.dumps(res, indent=2))
