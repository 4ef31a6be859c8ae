# ruff: noqa: E402  (BLAS threads are pinned before numpy is imported)
"""coop-bias: coop `ml` with and without each drone's accelerometer-bias unknowns (robustness_findings F1).

    /work/main/.venv/bin/python benchmarks/bench_coop_bias.py [--trials 60] [--seed 7]
    VIFUSE_BENCH_SMOKE=1 ... (seconds; writes coop_bias_smoke.*)

The coop-loops trial (bench_coop_loops.make_trial's geometry: random two-drone loops, 3 s windows, cameras
30 Hz both ways, 1.11 mrad bearing noise, lever arms, EuRoC-like IMU noise through coop_crb's error model),
with per-drone constant accelerometer biases unknown to the solver:

- ``known``: no unknown bias (the coop-loops default protocol; what the window stage's ``--accel-bias single``
  leaves),
- ``real``: ADIS16448-like turn-on biases (``--imu-profile real``): every axis |b| ~ U(0.1, 0.3) m/s^2 with
  a random sign, in the body frame,
- ``real-static``: the same with the body-z component removed (what ``--accel-bias static`` measures when the
  drone rests level: only the horizontal components remain unknown).

Both variants of `ml` solve the same windows (``solve_ml(window, accel_bias=False / True)``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time

import numpy as np
from bench_coop_common import SMOKE, errors, fmt, machine, summarize, write_results
from bench_coop_loops import CAMERA, EUROC, GRID_HZ, OBS, SIGMA, TAGS, TGT

from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window
from vifuse_cli.solvers.coop_crb import apply_imu_errors, truth_imu_model
from vifuse_cli.solvers.coop_ml import ACCEL_BIAS_PRIOR_SIGMA, solve_ml

VARIANTS = ("known", "real", "real-static")


def turn_on_bias(rng: np.random.Generator, variant: str) -> np.ndarray:
    if variant == "known":
        return np.zeros(3)
    b = rng.uniform(0.1, 0.3, size=3) * rng.choice([-1.0, 1.0], size=3)
    if variant == "real-static":
        b[2] = 0.0
    return b


def trial(rng: np.random.Generator, variant: str, length: float = 3.0):
    flight = random_flight(rng, duration=14.0, yaw_mode="face")
    t0 = float(rng.uniform(4.0, 14.0 - length - 0.2))
    window = exact_coop_window(flight, OBS, TGT, t0, length, sigma_rad=SIGMA, rng=rng, rate_1=30.0, rate_2=30.0,
                               camera_centre_1=CAMERA, camera_centre_2=CAMERA, tags_1=TAGS, tags_2=TAGS,
                               sync_tolerance=1e-6, noise=EUROC)
    models = (truth_imu_model(flight, OBS, t0, length, EUROC, GRID_HZ),
              truth_imu_model(flight, TGT, t0, length, EUROC, GRID_HZ))
    biases = (turn_on_bias(rng, variant), turn_on_bias(rng, variant))
    states = tuple(m.sample(rng, accel_bias=b) for m, b in zip(models, biases, strict=True))
    window = apply_imu_errors(window, models, states)
    truth = coop_truth(flight, OBS, TGT, t0 + length)
    return window, truth, truth[2] @ biases[1] - biases[0]  # relative turn-on bias R b_2 - b_1 in B1 at t_ref


def run(variant: str, n: int, rng: np.random.Generator) -> dict:
    errs: dict[str, list] = {"ml": [], "ml+bias": []}
    cpu: dict[str, list] = {"ml": [], "ml+bias": []}
    bias_err, bias_z = [], []  # relative-bias error (m/s^2, norm) and per-axis error / reported sigma
    start = time.perf_counter()
    for _ in range(n):
        window, truth, rel_bias = trial(rng, variant)
        for name, flag in (("ml", False), ("ml+bias", True)):
            c0 = time.process_time()
            sol = solve_ml(window, accel_bias=flag)
            cpu[name].append(time.process_time() - c0)
            errs[name].append(errors(sol, truth))
            cov = sol.extra.get("accel_bias_relative_cov")
            if flag and sol.status == "ok" and cov is not None:
                bias_err.append(float(np.linalg.norm(sol.accel_bias - rel_bias)))
                bias_z.extend(((sol.accel_bias - rel_bias) / np.sqrt(np.diag(cov))).tolist())
    out = {"variant": variant, "trials": n, "seconds": time.perf_counter() - start, "load_avg": os.getloadavg(),
           "methods": {}, "relative_bias": {
               "error_norm_median": float(np.median(bias_err)) if bias_err else None,
               "z_rms": float(np.sqrt(np.mean(np.square(bias_z)))) if bias_z else None,
               "z_abs_median": float(np.median(np.abs(bias_z))) if bias_z else None}}
    for name in errs:
        out["methods"][name] = summarize(errs[name])
        out["methods"][name]["median_cpu_ms"] = 1e3 * float(np.median(cpu[name]))
    print(f"{variant}: {n} trials; " + "; ".join(
        f"{m} scale {fmt(s['scale_pct'])}% speed {fmt(s['speed_pct'])}% rot {fmt(s['rotation_deg'])} deg "
        f"ok {s['success_pct']:.0f}%" for m, s in out["methods"].items()), flush=True)
    return out


def markdown(res: dict) -> str:
    lines = ["# coop-bias: ml with and without accelerometer-bias unknowns", "",
             f"Command: `{res['command']}`; seed {res['seed']}; {res['machine']['cpus']} cores shared; "
             f"{res['machine']['date_utc']} UTC.", "",
             f"Bias prior sigma {res['prior_sigma']} m/s^2 per axis. Errors over successful windows (status ok).", "",
             "| variant | method | success % | scale % med / p90 | speed % med / p90 | rotation deg med / p90 |"
             " median CPU ms | load |", "|---|---|---|---|---|---|---|---|"]
    for v in res["variants"]:
        for m, s in v["methods"].items():
            lines.append(f"| {v['variant']} ({v['trials']}) | {m} | {s['success_pct']:.1f} | "
                         f"{fmt(s['scale_pct'])} / {fmt(s['scale_pct'], 'p90')} | "
                         f"{fmt(s['speed_pct'])} / {fmt(s['speed_pct'], 'p90')} | "
                         f"{fmt(s['rotation_deg'])} / {fmt(s['rotation_deg'], 'p90')} | {s['median_cpu_ms']:.1f} | "
                         f"{v['load_avg'][0]:.1f} |")
    lines += ["", "Relative bias ``R b_2 - b_1`` (B1 at t_ref) estimated by ml+bias against the planted turn-on "
              "biases (the simulated bias random walk adds to them), per axis error / reported sigma:", "",
              "| variant | median error norm m/s^2 | z RMS | median abs z (0.674 if calibrated) |", "|---|---|---|---|"]
    for v in res["variants"]:
        rb = v["relative_bias"]
        if rb["z_rms"] is not None:
            lines.append(f"| {v['variant']} | {rb['error_norm_median']:.3g} | {rb['z_rms']:.3g} | "
                         f"{rb['z_abs_median']:.3g} |")
    lines += ["", "Variants: see the docstring of benchmarks/bench_coop_bias.py.", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=60)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    n = 2 if SMOKE else args.trials
    rng = np.random.default_rng(args.seed)
    res = {"benchmark": "coop-bias", "seed": args.seed, "smoke": SMOKE, "machine": machine(),
           "prior_sigma": ACCEL_BIAS_PRIOR_SIGMA,
           "command": ("VIFUSE_BENCH_SMOKE=1 " if SMOKE else "") + f"python benchmarks/bench_coop_bias.py "
                      f"--trials {args.trials} --seed {args.seed}"}
    res["variants"] = [run(v, n, rng) for v in VARIANTS]
    write_results("coop_bias", res, markdown(res))


if __name__ == "__main__":
    main()
