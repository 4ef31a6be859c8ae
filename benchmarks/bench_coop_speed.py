# ruff: noqa: E402  (BLAS threads are pinned before numpy is imported)
"""Cooperative solver speed (BENCHMARKS.md speed): per-window latency at 30 / 90 / 180 bearings per camera,
batched closed form, next to a plain least-squares floor measured in the same run.

    /work/main/.venv/bin/python benchmarks/bench_coop_speed.py [--seed 1]
    /work/main/.venv/bin/python benchmarks/bench_coop_speed.py --methods ml [--name coop_speed_ml]
    VIFUSE_BENCH_SMOKE=1 ... (seconds)

``--methods`` measures only the named methods' latency (with the numpy floors and, for ml, where its time
goes) and writes results/<name>.md/.json (default coop_speed_<methods>), leaving coop_speed.md alone.

Windows: coop-loops geometry (3 s, two cameras at 10 / 30 / 60 Hz, 1.11 mrad bearing noise, tags and
camera offsets). Latency = median of repeated single-window calls of the full method (statuses,
residuals and diagnostics included), one process, warm. Floors, on the same data: ``numpy.linalg.lstsq``
of the paper's Sigma_Lin as a dense (3n + 3m) x (15 + n) matrix (what a plain least-squares
implementation costs) and a single 15 x 15 ``numpy.linalg.solve`` (the numpy call overhead floor).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one BLAS thread: small matrices, shared machine

import argparse
import time

import numpy as np
from bench_coop_common import SMOKE, machine, write_results
from scipy.linalg import lapack

from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import exact_coop_window
from vifuse_cli.solvers import coop_common
from vifuse_cli.solvers.coop import coop_methods
from vifuse_cli.solvers.coop_common import camera_rows
from vifuse_cli.solvers.coop_linear import dense_sigma_lin, solve_linear, solve_linear_batch

TAGS = np.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])
CAMERA = np.array([0.05, 0.0, 0.0])
PAPER_MS = {"linear": 0.46, "analytic": 1.1}
TARGET_US = {"linear": 50, "analytic": 500, "ml": 3000}  # issue #6, at 90 bearings per camera


def _uptime() -> str:
    """The ``uptime`` line (load averages), recorded next to the numbers."""
    import subprocess

    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def _median_us(fn, repeats: int) -> float:
    """Median CPU time (us) of ``fn()``: process CPU time, not wall time, because the machine is shared
    (wall time there mostly measures the other sessions). The rows cache is cleared before each call."""
    fn()
    times = []
    for _ in range(repeats):
        coop_common._ROWS_CACHE.clear()
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return 1e6 * float(np.median(times))


def _interleaved_times(fns: dict, repeats: int, caches: tuple = ()) -> dict[str, list[float]]:
    """CPU seconds of each call of ``fns`` (name -> callable), the calls interleaved (one of each per round),
    so that all of them see the same machine load; the rows cache (and ``caches``) cleared before each call."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            coop_common._ROWS_CACHE.clear()
            for cache in caches:
                cache.clear()
            t0 = time.process_time()
            fn()
            times[name].append(time.process_time() - t0)
    return times


def _interleaved_median_us(fns: dict, repeats: int) -> dict[str, float]:
    """Median CPU us of each of ``fns``, timed by :func:`_interleaved_times`."""
    return {k: 1e6 * float(np.median(v)) for k, v in _interleaved_times(fns, repeats).items()}


def load_baseline_package(rev: str):
    """The package ``vifuse_cli`` as it was at git revision ``rev``, importable as ``vifuse_baseline`` (None when git
    or the revision is not available): the previous implementation, timed in the same run (interleaved) as this one."""
    import importlib
    import io
    import subprocess
    import sys
    import tarfile
    import tempfile
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    shown = subprocess.run(["git", "-C", str(root), "archive", rev, "vifuse_cli"], capture_output=True, check=False)
    if shown.returncode != 0:
        return None
    folder = Path(tempfile.mkdtemp(prefix="vifuse_baseline_"))
    with tarfile.open(fileobj=io.BytesIO(shown.stdout)) as tar:
        tar.extractall(folder, filter="data")
    (folder / "vifuse_cli").rename(folder / "vifuse_baseline")
    for path in (folder / "vifuse_baseline").rglob("*.py"):
        path.write_text(path.read_text().replace("vifuse_cli", "vifuse_baseline"))
    sys.path.insert(0, str(folder))
    return importlib.import_module("vifuse_baseline.solvers.coop"), importlib.import_module(
        "vifuse_baseline.solvers.coop_analytic"), importlib.import_module("vifuse_baseline.solvers.coop_common")


def compare_with_baseline(base, windows: dict, batch: list, reps: dict) -> dict:
    """Median CPU us of every method, this code and the baseline's, the calls interleaved (same load for both),
    at each bearing count; and batched analytic windows/s of both (3 interleaved passes)."""
    coop_b, analytic_b, common_b = base
    new, old = coop_methods(), coop_b.coop_methods()
    out = {"single": {}, "batched_analytic": {}}
    for n, w in windows.items():
        row = {}
        for name in new:
            if name not in old:
                continue
            times = {"now": [], "baseline": []}
            new[name](w), old[name](w)
            for _ in range(reps.get(name, 20)):
                for label, fn in (("now", new[name]), ("baseline", old[name])):
                    coop_common._ROWS_CACHE.clear()
                    common_b._ROWS_CACHE.clear()
                    t0 = time.process_time()
                    fn(w)
                    times[label].append(time.process_time() - t0)
            now, was = np.array(times["now"]), np.array(times["baseline"])
            row[name] = {"now_us": 1e6 * float(np.median(now)), "baseline_us": 1e6 * float(np.median(was)),
                         "speedup_median_of_ratios": float(np.median(was / now))}
        out["single"][n] = row
    from vifuse_cli.solvers.coop_analytic import solve_analytic_batch

    passes = {"now": [], "baseline": []}
    for _ in range(3):
        for label, fn in (("now", solve_analytic_batch), ("baseline", analytic_b.solve_analytic_batch)):
            t0 = time.process_time()
            fn(batch)
            passes[label].append(time.process_time() - t0)
    out["batched_analytic"] = {"windows": len(batch), **{f"{k}_windows_per_s": len(batch) / float(np.median(v))
                                                          for k, v in passes.items()}}
    return out


def comparison_lines(c: dict, rev: str) -> list[str]:
    """Markdown lines for the same-run comparison with the baseline revision."""
    names = list(next(iter(c["single"].values())))
    lines = ["", f"Same run, the calls interleaved with the previous implementation (git {rev}, the package loaded from "
             "git by this script): median CPU us per call, this code / baseline (speed-up = median of the per-round "
             "ratios):", "", "| bearings / camera | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for n, row in c["single"].items():
        lines.append(f"| {n} | " + " | ".join(f"{row[m]['now_us']:.0f} / {row[m]['baseline_us']:.0f} "
                                             f"({row[m]['speedup_median_of_ratios']:.2f}x)" for m in names) + " |")
    b = c["batched_analytic"]
    lines += ["", f"Batched analytic (`solve_analytic_batch`, {b['windows']} windows, median of 3 interleaved passes): "
              f"{b['now_windows_per_s']:.0f} windows/s now, {b['baseline_windows_per_s']:.0f} windows/s baseline "
              f"({b['now_windows_per_s'] / b['baseline_windows_per_s']:.2f}x)."]
    return lines


def profiled_calls(fn, w, repeats: int = 5) -> float:
    """Function calls per call of ``fn(w)`` that cProfile counts (Python functions and the C functions they call,
    numpy's included; array operators such as ``a + b`` are not calls to it, so this is a lower bound on the numpy
    calls). Times the floor of one numpy call (``floor_numpy_add_us``) it bounds what numpy code can reach."""
    import cProfile
    import pstats

    fn(w)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(repeats):
        coop_common._ROWS_CACHE.clear()
        fn(w)
    prof.disable()
    return sum(v[1] for v in pstats.Stats(prof).stats.values()) / repeats  # type: ignore[attr-defined]


def linear_stages(w, repeats: int) -> dict[str, float]:
    """Median CPU us, one window, the calls interleaved: solve_linear's one-pass path (coop_linear._lean_solution)
    next to the pieces of the previous lean path (camera rows, closed_form_c_core, _diagnostics, state at t_ref),
    which the general path and the other methods still use."""
    from vifuse_cli.solvers.coop_common import _camera_rows
    from vifuse_cli.solvers.coop_linear import _diagnostics, _lean_solution, _sync_rows, closed_form_c_core
    from vifuse_cli.solvers.problem import coop_state_at_reference

    rows1, rows2 = camera_rows(w)
    nu, mu = _sync_rows(w, rows1.direction)
    args = (rows1.direction, rows1.times, rows1.offset_rot, rows1.offset_fixed, nu, mu)
    xi, eta, rot, _, _ = closed_form_c_core(*args)
    return _interleaved_median_us({
        "one-pass path (_lean_solution: rows, Gram matrices, C, diagnostics, state, Solution)":
            lambda: _lean_solution(w, 0.0),
        "previous path: camera rows (mu, u, v; coop_common, shared by all methods)": lambda: _camera_rows(w),
        "previous path: lean core C (closed_form_c_core)": lambda: closed_form_c_core(*args),
        "previous path: diagnostics pass (_diagnostics)": lambda: _diagnostics(w, rows1, rows2, xi, eta, rot),
        "previous path: state at t_ref": lambda: coop_state_at_reference(w.reference, xi, eta, rot)}, repeats)


def linear_latency(w, repeats: int) -> dict[str, float]:
    """Median CPU us, one window, the calls interleaved: the lean core alone (arrays in, estimate out),
    the full method call (statuses, diagnostics, Solution), the general path (closed_form_c, trim_outliers,
    coop_common.finish: the previous implementation of the call), the previous core (closed_form_c) and
    the floors (one LAPACK dposv 15 x 15, one numpy add of (n, 3) arrays)."""
    from vifuse_cli.solvers.coop_linear import _sync_rows, closed_form_c, closed_form_c_core, solve_linear_general

    rows1, _ = camera_rows(w)
    nu, mu = _sync_rows(w, rows1.direction)
    args = (rows1.direction, rows1.times, rows1.offset_rot, rows1.offset_fixed, nu, mu)
    m15 = np.eye(15) + 0.1
    ones = np.ones(15)
    return _interleaved_median_us({
        "core_us": lambda: closed_form_c_core(*args), "core_previous_us": lambda: closed_form_c(*args),
        "full_us": lambda: solve_linear(w), "general_path_us": lambda: solve_linear_general(w),
        "floor_dposv_us": lambda: lapack.dposv(m15, ones),
        "floor_add_us": lambda: w.cam1.bearings + w.cam1.bearings}, repeats)


def linear_lines(res: dict) -> list[str]:
    """Markdown lines for the linear core / full-call table."""
    lines = ["", "`linear` (the paper's C), lean core vs full call (median CPU us, the six calls interleaved so "
             "that they see the same load; the previous implementation's core and call measured alongside):", "",
             "| bearings / camera | lean core (`closed_form_c_core`) | previous core (`closed_form_c`) | full call "
             "(`solve_linear`) | general path (`solve_linear_general`) | floor: LAPACK dposv 15x15 | "
             "floor: one numpy add |", "|---|---|---|---|---|---|---|"]
    for e in res["latency"]:
        lin = e["linear_latency_us"]
        lines.append(f"| {e['bearings_per_camera']} | {lin['core_us']:.0f} | {lin['core_previous_us']:.0f} | "
                     f"{lin['full_us']:.0f} | {lin['general_path_us']:.0f} | {lin['floor_dposv_us']:.1f} | "
                     f"{lin['floor_add_us']:.1f} |")
    return lines


def linear_detail(w, repeats: int, baseline) -> dict:
    """``linear`` in the --methods run (median CPU us, the calls interleaved so that they see the same load): the full
    call, its one-pass path alone, the general path, the baseline revision's full call (when loaded) and the floors;
    with the baseline, the median of the per-round ratios baseline / now; cProfile call counts of both."""
    from vifuse_cli.solvers.coop_linear import _lean_solution, solve_linear_general

    m15 = np.eye(15) + 0.1
    ones = np.ones(15)
    fns = {"full_us": lambda: solve_linear(w), "one_pass_us": lambda: _lean_solution(w, 0.0),
           "general_path_us": lambda: solve_linear_general(w),
           "floor_dposv_us": lambda: lapack.dposv(m15, ones),
           "floor_add_us": lambda: w.cam1.bearings + w.cam1.bearings}
    if baseline is not None:
        coop_b, _, common_b = baseline
        fns["baseline_full_us"] = lambda: coop_b.coop_methods()["linear"](w)
    times = _interleaved_times(fns, repeats, () if baseline is None else (baseline[2]._ROWS_CACHE,))
    out: dict = {k: 1e6 * float(np.median(v)) for k, v in times.items()}
    out["profiled_calls"] = profiled_calls(solve_linear, w)
    if baseline is not None:
        out["speedup_median_of_ratios"] = float(np.median(np.array(times["baseline_full_us"]) /
                                                          np.array(times["full_us"])))
        out["baseline_profiled_calls"] = profiled_calls(baseline[0].coop_methods()["linear"], w)
    return out


def linear_only_lines(res: dict) -> list[str]:
    """Markdown lines for the linear detail of a --methods run."""
    rev = res.get("linear_baseline_rev") or ""
    has_base = "baseline_full_us" in res["latency"][0]["linear_detail"]
    lines = ["", "`linear` (the paper's C) in detail: median CPU us, the calls interleaved (one of each per round, so that "
             "they see the same load)" + (f", against the previous implementation (git {rev}, loaded from git by this "
                                         "script)" if has_base else "") + ":", "",
             "| bearings / camera | full call (`solve_linear`) | one-pass path alone (`_lean_solution`) | general path "
             "(`solve_linear_general`) |" + (f" previous full call (git {rev}) | speed-up (median of per-round ratios) |"
                                              if has_base else "") + " floor: LAPACK dposv 15x15 | floor: one numpy add |"
             + " calls counted by cProfile (now" + (" / previous" if has_base else "") + ") |",
             "|---|---|---|---|" + ("---|---|" if has_base else "") + "---|---|---|"]
    for e in res["latency"]:
        d = e["linear_detail"]
        row = f"| {e['bearings_per_camera']} | {d['full_us']:.0f} | {d['one_pass_us']:.0f} | {d['general_path_us']:.0f} |"
        if has_base:
            row += f" {d['baseline_full_us']:.0f} | {d['speedup_median_of_ratios']:.2f}x |"
        row += f" {d['floor_dposv_us']:.1f} | {d['floor_add_us']:.1f} | {d['profiled_calls']:.0f}"
        row += (f" / {d['baseline_profiled_calls']:.0f} |" if has_base else " |")
        lines.append(row)
    mid = res["latency"][1 if len(res["latency"]) > 1 else 0]
    d = mid["linear_detail"]
    lines += ["", f"Target (issue #6, {mid['bearings_per_camera']} bearings): linear <= {TARGET_US['linear']} us; measured "
              f"{d['full_us']:.0f} us = {d['full_us'] / d['floor_add_us']:.0f} x the floor of one numpy call measured in "
              f"the same rounds ({d['floor_add_us']:.1f} us, timer included)."]
    return lines


def ml_stages(w, repeats: int) -> dict[str, float]:
    """Median CPU us of the stages of solve_ml on one window (where the time goes)."""
    from vifuse_cli.solvers import coop_ml
    from vifuse_cli.solvers.coop_imu_modes import build_modes

    lean = getattr(coop_ml, "separated_start", None)
    if lean is None:  # (older coop_ml: the full closed form)
        from vifuse_cli.solvers.coop_separated import solve_separated as lean
    step = getattr(coop_ml, "START_STEP", coop_ml.POLISHED_STEP)
    start = coop_ml.start_unknowns(w, lean(w))
    obs = coop_ml._stack_window(w, True)
    for o in obs:
        coop_ml._assign(o, *start)
    xi, eta, rot, *_ = coop_ml.refine(obs, *(x.copy() for x in start), converged_step=step)
    modes = build_modes(w)
    stages = {"closed-form start (separated)": _median_us(lambda: lean(w), repeats),
              "rays stacked, per-window constants": _median_us(lambda: coop_ml._stack_window(w, True), repeats),
              "bearing-only least squares from the start":
                  _median_us(lambda: coop_ml.refine(obs, *(x.copy() for x in start), converged_step=step), repeats),
              "IMU-error modes (build_modes)": _median_us(lambda: build_modes(w), repeats)}
    if modes is not None:
        stages["joint refinement over the modes (Schur complement)"] = _median_us(
            lambda: coop_ml.refine_with_imu(obs, modes, xi, eta, rot), repeats)
    return stages


def dataset_windows(folder: str) -> list:
    """The coop windows of a dataset folder (its windows.parquet, as ``vifuse solve`` reads them)."""
    from vifuse_cli.window.table import read_windows_row_group, window_row_ranges

    windows = []
    for index, start, stop in window_row_ranges(folder, "coop", 1000):
        windows += read_windows_row_group(folder, index, "coop", only_ok=False, rows=(start, stop))
    return windows


def dataset_latency(folder: str, repeats: int) -> dict:
    """ml on the windows of a dataset (e.g. detected bearings): per window the median CPU us of ``repeats``
    calls; the median and the total over the windows, and how many took the joint-stage check."""
    from vifuse_cli.solvers.coop_ml import solve_ml

    per_window, starts = [], []
    for w in dataset_windows(folder):
        if len(w.cam1) == 0:
            continue
        per_window.append(_median_us(lambda w=w: solve_ml(w), repeats))
        starts.append(str(solve_ml(w).extra.get("start")))
    return {"folder": folder, "windows": len(per_window), "median_us": float(np.median(per_window)),
            "max_us": float(np.max(per_window)), "per_window_us": per_window, "starts": starts}


def ml_only_markdown(res: dict) -> str:
    names = res["methods_measured"]
    lines = [f"# Cooperative solver speed: {', '.join(names)}", "",
             f"Command: `{res['command']}`; machine {res['machine']['processor']}, {res['machine']['cpus']} cores "
             f"shared with other sessions (load average {res['machine']['load_avg'][0]:.1f} at start, "
             f"{res['load_avg_end'][0]:.1f} at the end); numpy {res['machine']['numpy']}, one process, one BLAS thread.", "",
             "Median per-window latency (us of process CPU time), full method call (statuses, residual RMS, "
             "covariance; ml includes its closed-form start), same windows as coop_speed.md (coop-loops geometry, "
             "3 s, two cameras, tags and camera offsets, EuRoC-like IMU noise: ml estimates the IMU-error modes):", "",
             "| bearings / camera | " + " | ".join(names) + " | floor: one 15x15 numpy.linalg.solve "
             "| floor: LAPACK dposv 15x15 | floor: one numpy add (n x 3) |",
             "|---|" + "---|" * (len(names) + 3)]
    for e in res["latency"]:
        lines.append(f"| {e['bearings_per_camera']} | " + " | ".join(f"{e['methods'][m]:.0f}" for m in names)
                     + f" | {e['floor_solve15_us']:.1f} | {e['floor_lapack_posv15_us']:.1f} | "
                     f"{e['floor_numpy_add_us']:.1f} |")
    mid = res["latency"][1 if len(res["latency"]) > 1 else 0]
    base = res.get("baseline")
    if base:
        lines += ["", f"Baseline `{base['file']}` (code {base['code'] or '?'}, command `{base['command']}`, "
                  f"{base['machine']['date_utc']} UTC, load {base['machine']['load_avg'][0]:.1f}):", "",
                  "| bearings / camera | " + " | ".join(f"{m} baseline | {m} now | speed-up" for m in names) + " |",
                  "|---|" + "---|" * (3 * len(names))]
        for e, b in zip(res["latency"], base["latency"], strict=False):
            lines.append(f"| {e['bearings_per_camera']} | " + " | ".join(
                f"{b['methods'][m]:.0f} | {e['methods'][m]:.0f} | {b['methods'][m] / e['methods'][m]:.1f}x"
                for m in names) + " |")
    if "ml_stages_us" in mid:
        lines += ["", f"Where `ml`'s time goes ({mid['bearings_per_camera']} bearings per camera, median CPU us of "
                  "each stage called alone): " + "; ".join(f"{k} {v:.0f}" for k, v in mid["ml_stages_us"].items())
                  + ". Each stage is a few hundred numpy calls on (n, 3) to (n, 2, 96) arrays (a call costs "
                  "2 to 15 us here, see the floors)."]
    if "ml" in names and len(res["latency"]) > 1:
        lines += ["", f"Target (issue #6, 91 bearings): ml <= {TARGET_US['ml']} us; measured "
                  f"{res['latency'][1]['methods']['ml']:.0f} us."]
    data = res.get("dataset")
    if data:
        starts = {k: data["starts"].count(k) for k in sorted(set(data["starts"]))}
        line = (f"ml on the {data['windows']} coop windows of `{data['folder']}` (windows.parquet of a `vifuse run`: "
                f"bearings from the detector): median {data['median_us']:.0f} us of CPU per window (median of "
                "repeated calls per window), slowest window " f"{data['max_us']:.0f} us; starts used: "
                + ", ".join(f"{k} {v}" for k, v in starts.items()) + ".")
        old = (base or {}).get("dataset")
        if old:
            line += (f" Baseline on the same windows: median {old['median_us']:.0f} us, slowest {old['max_us']:.0f} us "
                     f"({old['median_us'] / data['median_us']:.1f}x).")
        lines += ["", line]
    inter = res.get("ml_interleaved")
    if inter:
        lat, data = inter["latency"], inter["dataset"]
        lines += ["", f"Same run, calls interleaved with ml at `{inter['rev']}` (one call of each in turn, the order "
                  f"alternating, {inter['repeats']} rounds, median CPU us per window; the ratio is the one to read on "
                  "this shared machine: runs a minute apart differed by up to 1.5x here):", "",
                  "| window | ml baseline | ml now | speed-up |", "|---|---|---|---|"]
        for row in lat:
            lines.append(f"| {row['bearings_per_camera']} bearings / camera | {row['baseline_us']:.0f} | "
                         f"{row['now_us']:.0f} | {row['baseline_us'] / row['now_us']:.2f}x |")
        if data:
            b, n = np.array([r["baseline_us"] for r in data]), np.array([r["now_us"] for r in data])
            lines.append(f"| dataset windows ({len(data)}): median | {np.median(b):.0f} | {np.median(n):.0f} | "
                         f"{np.median(b) / np.median(n):.2f}x (median of per-window ratios "
                         f"{np.median(b / n):.2f}x, total {b.sum() / n.sum():.2f}x) |")
    if res.get("uptime_start"):
        lines += ["", f"`uptime` at the start: {res['uptime_start']}; at the end: {res.get('uptime_end', '?')}."]
    return "\n".join(lines) + "\n"


def ml_interleaved(base, windows: list, n_latency: int, rev: str, repeats: int) -> dict:
    """Median CPU us per window of ml (this code) and of ml at ``rev`` (``base`` from :func:`load_baseline_package`),
    the calls interleaved per window so that both see the same load; the first ``n_latency`` windows are the
    latency windows (their bearing counts are recorded), the rest the dataset's."""
    from vifuse_cli.solvers.coop_ml import solve_ml

    solve_old = base[0].coop_methods()["ml"]
    rows = []
    for k, w in enumerate(windows):
        fns = {"now": lambda w=w: solve_ml(w), "baseline": lambda w=w: solve_old(w)}
        times: dict[str, list[float]] = {"now": [], "baseline": []}
        for fn in fns.values():
            fn()
        for r in range(repeats):  # the order alternates: the second call of a round finds the window's data in cache
            for name in (("now", "baseline") if r % 2 == 0 else ("baseline", "now")):
                coop_common._ROWS_CACHE.clear()
                base[2]._ROWS_CACHE.clear()
                t0 = time.process_time()
                fns[name]()
                times[name].append(time.process_time() - t0)
        row = {k2: 1e6 * float(np.median(v)) for k2, v in (("now_us", times["now"]), ("baseline_us", times["baseline"]))}
        if k < n_latency:
            row["bearings_per_camera"] = len(w.cam1)
        rows.append(row)
    return {"rev": rev, "repeats": repeats, "latency": rows[:n_latency], "dataset": rows[n_latency:]}


def batch_inputs(windows):
    rows = [camera_rows(w) for w in windows]
    i, j = windows[0].sync_pairs.T
    return (np.stack([r[0].direction for r in rows]), np.stack([r[0].times for r in rows]),
            np.stack([r[0].offset_rot for r in rows]), np.stack([r[0].offset_fixed for r in rows]),
            np.stack([r[1].direction[j] for r in rows]), np.stack([r[0].direction[i] for r in rows]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--methods", default="", help="comma list: measure only these methods' latency")
    ap.add_argument("--name", default="", help="results name with --methods (default coop_speed_<methods>)")
    ap.add_argument("--code", default="", help="label of the code measured (e.g. a commit), kept in the results")
    ap.add_argument("--compare-rev", default="2639cdd", help="git revision of the previous implementation timed "
                    "alongside (interleaved) in the full run; empty to skip")
    ap.add_argument("--baseline", default="", help="with --methods: results JSON of another code version to "
                    "compare against (e.g. the same command run on the previous commit)")
    ap.add_argument("--ml-compare-rev", default="", help="with --methods ml: git revision of the previous ml timed "
                    "in the same run, its calls interleaved with this code's (the same load for both), on the latency "
                    "windows and the --dataset windows")
    ap.add_argument("--dataset", default="", help="with --methods ml: also time ml on the coop windows of this "
                    "dataset folder (windows.parquet, e.g. `vifuse run` on a `vifuse simulate` recording: detected "
                    "bearings)")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    flight = random_flight(rng, duration=14.0)
    methods = coop_methods()
    only = [m.strip() for m in args.methods.split(",") if m.strip()]
    if only:
        methods = {name: methods[name] for name in only}
    reps = {"linear": 200, "separated": 200, "analytic": 100, "ml": 40}
    if SMOKE:
        reps = {k: 3 for k in reps}
    command = f"python benchmarks/bench_coop_speed.py --seed {args.seed}" + (
        f" --methods {args.methods}" + (f" --name {args.name}" if args.name else "")
        + (f" --baseline {args.baseline}" if args.baseline else "")
        + (f" --dataset {args.dataset}" if args.dataset else "")
        + (f" --ml-compare-rev {args.ml_compare_rev}" if args.ml_compare_rev else "")
        + (f" --code {args.code}" if args.code else "")
        + (f" --compare-rev {args.compare_rev}" if "linear" in only and args.compare_rev != "2639cdd" else "")
        if only else "")
    res = {"benchmark": "coop-speed", "seed": args.seed, "smoke": SMOKE, "machine": machine(),
           "command": command, "latency": [], "batched": {}, "uptime_start": _uptime()}
    latency_windows = {}
    linear_baseline = None
    if only and "linear" in methods and args.compare_rev:
        linear_baseline = load_baseline_package(args.compare_rev)
        res["linear_baseline_rev"] = args.compare_rev if linear_baseline is not None else ""
    for rate in (10.0, 30.0, 60.0):
        w = exact_coop_window(flight, "drone0", "drone1", 6.0, 3.0, rate_1=rate, rate_2=rate, sigma_rad=1.11e-3,
                              rng=rng, camera_centre_1=CAMERA, camera_centre_2=CAMERA, tags_1=TAGS, tags_2=TAGS)
        entry = {"bearings_per_camera": len(w.cam1), "methods": {}}
        latency_windows[len(w.cam1)] = w
        for name, fn in methods.items():
            entry["methods"][name] = _median_us(lambda fn=fn, w=w: fn(w), reps.get(name, 20))
        m15 = np.eye(15) + 0.1
        if only:  # the requested methods and the numpy floors only
            from vifuse_cli.solvers import coop_ml

            if "ml" in methods and hasattr(coop_ml, "POLISHED_STEP"):  # (older coop_ml: no stage breakdown)
                entry["ml_stages_us"] = ml_stages(w, reps["ml"])
            entry["floor_solve15_us"] = _median_us(lambda m15=m15: np.linalg.solve(m15, np.ones(15)), reps["linear"])
            entry["floor_lapack_posv15_us"] = _median_us(lambda m15=m15: lapack.dposv(m15, np.ones(15)), reps["linear"])
            entry["floor_numpy_add_us"] = _median_us(lambda w=w: w.cam1.bearings + w.cam1.bearings, reps["linear"])
            if "linear" in methods:
                entry["linear_detail"] = linear_detail(w, 3 * reps["linear"], linear_baseline)
            res["latency"].append(entry)
            print(entry, flush=True)
            continue
        entry["profiled_calls"] = {name: profiled_calls(fn, w) for name, fn in methods.items()}
        entry["linear_no_rejection_us"] = _median_us(lambda w=w: solve_linear(w, reject_outliers=False), reps["linear"])
        entry["linear_stages_us"] = linear_stages(w, reps["linear"])
        entry["linear_latency_us"] = linear_latency(w, 3 * reps["linear"])
        a, b = dense_sigma_lin(w)
        entry["floor_dense_lstsq_us"] = _median_us(lambda a=a, b=b: np.linalg.lstsq(a, b, rcond=None), reps["linear"])
        entry["floor_solve15_us"] = _median_us(lambda m15=m15: np.linalg.solve(m15, np.ones(15)), reps["linear"])
        entry["floor_lapack_posv15_us"] = _median_us(lambda m15=m15: lapack.dposv(m15, np.ones(15)), reps["linear"])
        entry["floor_numpy_add_us"] = _median_us(lambda w=w: w.cam1.bearings + w.cam1.bearings, reps["linear"])
        res["latency"].append(entry)
        print(entry, flush=True)
    if only:
        res["methods_measured"] = list(methods)
        res["code"] = args.code
        if args.dataset and "ml" in methods:
            res["dataset"] = dataset_latency(args.dataset, 2 if SMOKE else 7)
            print(res["dataset"], flush=True)
        if args.ml_compare_rev and "ml" in methods:
            base_pkg = load_baseline_package(args.ml_compare_rev)
            if base_pkg is not None:
                windows = list(latency_windows.values())
                if args.dataset:
                    windows += [w for w in dataset_windows(args.dataset) if len(w.cam1)]
                res["ml_interleaved"] = ml_interleaved(base_pkg, windows, len(latency_windows), args.ml_compare_rev,
                                                       2 if SMOKE else 9)
        res["load_avg_end"] = os.getloadavg()
        if args.baseline:
            import json
            from pathlib import Path

            base = json.loads(Path(args.baseline).read_text())
            res["baseline"] = {"file": args.baseline, "command": base["command"], "machine": base["machine"],
                               "code": base.get("code", ""),
                               "load_avg_end": base.get("load_avg_end"), "latency": base["latency"],
                               "dataset": base.get("dataset")}
        res["uptime_end"] = _uptime()
        markdown = ml_only_markdown(res)
        if "linear" in methods:
            markdown += "\n".join(linear_only_lines(res)) + "\n"
        write_results(args.name or "coop_speed_" + "_".join(methods), res, markdown)
        return
    n_batch = 200 if SMOKE else 5000
    base = exact_coop_window(flight, "drone0", "drone1", 6.0, 3.0, camera_centre_1=CAMERA, camera_centre_2=CAMERA,
                             tags_1=TAGS, tags_2=TAGS)
    windows = [exact_coop_window(flight, "drone0", "drone1", 5.0 + 0.001 * k, 3.0, sigma_rad=1.11e-3, rng=rng)
               for k in range(min(n_batch, 50))]
    inputs = batch_inputs(windows)
    reps_b = int(np.ceil(n_batch / len(windows)))
    stacked = tuple(np.concatenate([x] * reps_b)[:n_batch] for x in inputs)
    solve_linear_batch(*(x[:10] for x in stacked))

    def median_cpu_s(fn, repeats: int = 3) -> float:  # median of 3 passes: the machine is shared
        times = []
        for _ in range(repeats):
            t0 = time.process_time()
            fn()
            times.append(time.process_time() - t0)
        return float(np.median(times))

    dt = median_cpu_s(lambda: solve_linear_batch(*stacked))
    dt_diag = median_cpu_s(lambda: solve_linear_batch(*stacked, diagnostics=True))
    from vifuse_cli.solvers.coop_analytic import solve_analytic_batch

    n_an = 20 if SMOKE else 400
    batch_an = [windows[k % len(windows)] for k in range(n_an)]
    solve_analytic_batch(batch_an[:4])
    dt_an = median_cpu_s(lambda: solve_analytic_batch(batch_an), 1 if SMOKE else 3)
    normals = np.broadcast_to(np.eye(15) + 0.1, (n_batch, 15, 15)).copy()
    dt_floor = median_cpu_s(lambda: np.linalg.solve(normals, np.ones((n_batch, 15, 1))))
    res["batched"] = {"windows": n_batch, "bearings_per_camera": int(stacked[0].shape[1]),
                      "linear_windows_per_s": n_batch / dt, "linear_with_diagnostics_windows_per_s": n_batch / dt_diag,
                      "analytic_windows": n_an, "analytic_windows_per_s": n_an / dt_an,
                      "floor_batched_solve15_windows_per_s": n_batch / dt_floor}
    base_pkg = load_baseline_package(args.compare_rev) if args.compare_rev else None
    if base_pkg is not None:
        res["comparison"] = {"revision": args.compare_rev,
                             **compare_with_baseline(base_pkg, latency_windows, batch_an, reps)}
    res["load_avg_end"] = os.getloadavg()
    res["uptime_end"] = _uptime()
    del base
    print(res["batched"], flush=True)
    lines = ["# Cooperative solver speed", "",
             f"Command: `{res['command']}`; machine {res['machine']['processor']}, {res['machine']['cpus']} cores "
             f"shared with other sessions (load average {res['machine']['load_avg'][0]:.1f} at start: timings are "
             f"inflated accordingly); numpy {res['machine']['numpy']}, one process.", "",
             "Median per-window latency (us of process CPU time, single thread; wall time on this shared "
             "machine is dominated by the other sessions), full method call (statuses, residual RMS, "
             "diagnostics; ml includes its closed-form starts):", "",
             "| bearings / camera | " + " | ".join(methods) + " | linear without outlier passes (the paper's C) "
             "| floor: dense lstsq of Sigma_Lin | floor: one 15x15 numpy.linalg.solve | floor: LAPACK dposv 15x15 "
             "| floor: one numpy add (n x 3) |",
             "|---|" + "---|" * (len(methods) + 5)]
    for e in res["latency"]:
        lines.append(f"| {e['bearings_per_camera']} | " + " | ".join(f"{e['methods'][m]:.0f}" for m in methods)
                     + f" | {e['linear_no_rejection_us']:.0f} | {e['floor_dense_lstsq_us']:.0f} | "
                     f"{e['floor_solve15_us']:.1f} | {e['floor_lapack_posv15_us']:.1f} | {e['floor_numpy_add_us']:.1f} |")
    lines += linear_lines(res)
    stages = res["latency"][1 if len(res["latency"]) > 1 else 0]["linear_stages_us"]
    lines += ["", f"Where `linear`'s time goes ({res['latency'][1 if len(res['latency']) > 1 else 0]['bearings_per_camera']} "
              "bearings per camera, median CPU us, interleaved): "
              + "; ".join(f"{k} {v:.0f}" for k, v in stages.items()) + ". The one-pass path is about 80 numpy / "
              "LAPACK calls from the window's own arrays (about 27 to lay out the features, 6 for the two Gram matrices "
              "and the 15 x 15 system, 20 for the equilibrated Cholesky factor, its condition estimate, the SO(3) "
              "projection and the 6 x 6 re-solve, 2 for every ray of both cameras and the state at t_ref, about 20 for "
              "the residual angles, the scale signal and the IMU noise); one such call costs 2 to 15 us of CPU here "
              "(see the floors), so 50 us is out of reach for numpy code: what is left is call overhead, not "
              "arithmetic. The batched form amortizes the call overhead over windows instead."]
    mid = res["latency"][1 if len(res["latency"]) > 1 else 0]
    lines += ["", f"Call counts ({mid['bearings_per_camera']} bearings per camera; cProfile, Python and C functions per "
              "method call; array operators are not counted, so a lower bound on the numpy calls) and what they "
              f"cost at the floor of one numpy call measured in this run ({mid['floor_numpy_add_us']:.1f} us): "
              + "; ".join(f"{k} {v:.0f} calls = {v * mid['floor_numpy_add_us']:.0f} us"
                          for k, v in mid["profiled_calls"].items()) + "."]
    lines += ["", "Targets (issue #6, 91 bearings): " + ", ".join(f"{k} <= {v} us" for k, v in TARGET_US.items())
              + "; measured: " + ", ".join(f"{k} {res['latency'][1]['methods'][k]:.0f} us" for k in TARGET_US
                                          if len(res["latency"]) > 1 and k in res["latency"][1]["methods"]) + ". "
              "The single-window targets are below what each method's call count costs at the floor of one numpy call "
              "(previous line): `analytic` is a fixed sequence (two QR eliminations, two or three three-quadric solves "
              "of about 50 numpy / LAPACK calls each, four reweighted 6 x 6 solves, three or four Levenberg-Marquardt "
              "steps, the diagnostics), independent of the bearing count; fewer calls would need fewer stages, which "
              "changes its answers. Batches share every call over the windows of a pass."]
    b = res["batched"]
    lines += ["", f"Batched closed form C (CPU time) (`solve_linear_batch`, {b['windows']} windows x {b['bearings_per_camera']} "
              f"bearings per camera, one numpy pass, median of 3 passes): "
              f"{b['linear_windows_per_s']:.0f} windows/s (target >= 20000), "
              f"{b['linear_with_diagnostics_windows_per_s']:.0f} windows/s with diagnostics (condition number, residual "
              f"RMS, scale signal); floor (batched 15x15 solves alone): "
              f"{b['floor_batched_solve15_windows_per_s']:.0f} windows/s.", "",
              f"Batched analytic A (`solve_analytic_batch`, {b['analytic_windows']} windows): "
              f"{b['analytic_windows_per_s']:.0f} windows/s (target >= 2000).", "",
              f"Load average at the end: {res['load_avg_end'][0]:.1f} (`uptime` at the start: {res['uptime_start']}; "
              f"at the end: {res['uptime_end']}).", "",
              "Paper (MATLAB, i7 3.1 GHz, 4 s windows, 21 bearings per camera): C 0.46 ms, A 1.1 ms.", ""]
    if "comparison" in res:
        lines += comparison_lines(res["comparison"], res["comparison"]["revision"]) + [""]
    write_results("coop_speed", res, "\n".join(lines))


if __name__ == "__main__":
    main()
