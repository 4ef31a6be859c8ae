# ruff: noqa: E402  (BLAS threads are pinned before numpy is imported)
"""coop-loops (BENCHMARKS.md): two quadrotors flying loops, every cooperative method, vs a Cramer-Rao bound.

    /work/main/.venv/bin/python benchmarks/bench_coop_loops.py [--trials 300] [--seed 1]
    VIFUSE_BENCH_SMOKE=1 ... (seconds)

Per trial: a random two-drone flight (vifuse_cli.simulate.trajectory.random_flight, yaw facing the other
drone), a window starting at a random time after take-off, cameras 30 Hz both ways (bearing noise
0.5 px / 450 px = 1.11 mrad on each tag ray and on the midpoint bearing), two tags 0.1 m either side of
each body origin (y axis), cameras 5 cm ahead of the IMU, EuRoC-like IMU noise. The preintegrated
quantities are the exact ones plus an IMU error realization drawn from the first-order error model of
vifuse_cli.solvers.coop_crb.ImuErrorModel (white gyro / accel noise and bias random walks integrated
along the true trajectory at 300 Hz; constant biases known, i.e. removed, except in the bias variant).
The bound for the same trials uses the same model (coop_crb.coop_crb). Variants: window length 1-4 s,
one camera, unknown accelerometer bias, camera 2 delayed 0-30 ms (pairs within the delay treated as
synchronized by the methods that need pairs; ml uses each camera's own times).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one BLAS thread: small matrices, shared machine

import argparse
import json
import time

import numpy as np
from bench_coop_common import RESULTS, SMOKE, errors, fmt, machine, summarize, write_results

from vifuse_cli.io.store import write_json_atomic
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window
from vifuse_cli.solvers.coop import coop_methods, solve_coop_window
from vifuse_cli.solvers.coop_crb import apply_imu_errors, coop_crb, truth_imu_model
from vifuse_cli.solvers.problem import ImuNoiseParams

SIGMA = 0.5 / 450.0
TAGS = np.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])
CAMERA = np.array([0.05, 0.0, 0.0])
EUROC = ImuNoiseParams(gyro_noise_density=1.7e-4, gyro_random_walk=2e-5, accel_noise_density=2.0e-3,
                       accel_random_walk=3.0e-3, rate_hz=200.0)
SILENT = ImuNoiseParams(0.0, 0.0, 0.0, 0.0, 200.0)
GRID_HZ = 150.0  # error-model grid; camera times (30 Hz) fall on it
OBS, TGT = "drone0", "drone1"


def make_trial(rng: np.random.Generator, length: float, two_cameras: bool = True, delay: float = 0.0,
               accel_bias_std: float = 0.0, imu_noise: bool = True, flight=None, t0: float | None = None,
               want_bound: bool = False):
    flight = flight or random_flight(rng, duration=14.0, yaw_mode="face")
    t0 = float(rng.uniform(4.0, 14.0 - length - 0.2)) if t0 is None else t0
    kw = dict(rate_1=30.0, rate_2=30.0 if two_cameras else None, delay_2=delay, camera_centre_1=CAMERA,
              camera_centre_2=CAMERA, tags_1=TAGS, tags_2=TAGS, sync_tolerance=delay + 1e-6,
              noise=EUROC if imu_noise else SILENT)  # the window states the IMU noise it carries
    window = exact_coop_window(flight, OBS, TGT, t0, length, sigma_rad=SIGMA, rng=rng, **kw)
    models = (truth_imu_model(flight, OBS, t0, length, EUROC, GRID_HZ),
              truth_imu_model(flight, TGT, t0, length, EUROC, GRID_HZ))
    if imu_noise:
        states = tuple(m.sample(rng, accel_bias=rng.normal(size=3) * accel_bias_std) for m in models)
        window = apply_imu_errors(window, models, states)
    truth = coop_truth(flight, OBS, TGT, t0 + length)
    bound = None
    if want_bound:
        clean = exact_coop_window(flight, OBS, TGT, t0, length, sigma_rad=SIGMA, rng=None, **kw)
        xi, eta, rot = coop_truth(flight, OBS, TGT, t0)
        bound = coop_crb(clean, xi, eta, rot, models=models if imu_noise else None)
    return window, truth, bound


def run_variant(label: str, n: int, rng: np.random.Generator, methods: list[str], bound: bool = False,
                bound_trials: int = 0, **kw) -> dict:
    errs: dict[str, list] = {m: [] for m in methods}
    runtimes: dict[str, list] = {m: [] for m in methods}
    crbs = []
    start = time.perf_counter()
    for k in range(n):
        window, truth, crb = make_trial(rng, want_bound=bound and k < bound_trials, **kw)
        sols = solve_coop_window(window, methods)
        for m in methods:
            errs[m].append(errors(sols[m], truth))
            runtimes[m].append(sols[m].extra.get("runtime_us", np.nan))
        if crb is not None:
            crbs.append(crb)
    out = {"label": label, "settings": {k: v for k, v in kw.items()}, "trials": n,
           "seconds": time.perf_counter() - start, "methods": {}}
    for m in methods:
        out["methods"][m] = summarize(errs[m])
        if crbs:  # RMSE vs bound over the trials that have one
            with_bound = summarize(errs[m][:len(crbs)], crbs)
            out["methods"][m].update({k: v for k, v in with_bound.items() if k.startswith(("rmse", "crb"))})
            out["methods"][m]["bound_trials"] = len(crbs)
        out["methods"][m]["median_runtime_us"] = float(np.nanmedian(runtimes[m]))
    print(f"{label}: {n} trials in {out['seconds']:.0f} s; "
          + "; ".join(f"{m} scale {fmt(out['methods'][m]['scale_pct'])}% rot {fmt(out['methods'][m]['rotation_deg'])} deg"
                      for m in methods), flush=True)
    return out


def efficiency_check(rng: np.random.Generator, n: int) -> dict:
    """Monte Carlo of ml on ONE fixed geometry vs its bound: bearing noise only (ML is efficient: the
    model is exact and the noise small) and with IMU noise (ml ignores it; the bound counts it)."""
    flight = random_flight(np.random.default_rng(12345), duration=14.0)
    out = {}
    for imu in (False, True):
        errs, crb = [], None
        for k in range(n):
            window, truth, b = make_trial(rng, 3.0, imu_noise=imu, flight=flight, t0=6.0, want_bound=(k == 0))
            crb = b if k == 0 else crb
            errs.append(errors(solve_coop_window(window, ["ml"])["ml"], truth))
        out["bearing+imu" if imu else "bearing only"] = summarize(errs, [crb] * n)
    return out


def markdown(res: dict) -> str:
    lines = ["# coop-loops benchmark", "",
             f"Command: `{res['command']}`; seed {res['seed']}; machine: {res['machine']['processor']}, "
             f"{res['machine']['cpus']} cores shared (load {res['machine']['load_avg'][0]:.1f}); {res['date']}.", "",
             "IMU noise: exact preintegration + a realization of the first-order IMU error model "
             "(coop_crb.ImuErrorModel, EuRoC-like densities and bias random walks, constant biases known) "
             "because the simulated IMU + preintegration path was not on main yet; the bound uses the same model.",
             "Errors over successful windows (status ok); the bound is the hybrid CRB of coop_crb "
             "(bearing noise + IMU noise propagated into the preintegrated quantities), RMSE over the same trials.", ""]
    for v in res["variants"]:
        nb = max((s.get("bound_trials", 0) for s in v["methods"].values()), default=0)
        lines += [f"## {v['label']} ({v['trials']} trials" + (f", bound on the first {nb}" if nb else "") + ")", "",
                  "| method | success % | scale % med / p90 | position % med | speed % med / p90 | rotation deg med / p90 |"
                  " RMSE/CRB P, V, R | runtime us (med) |",
                  "|---|---|---|---|---|---|---|---|"]
        for m, s in v["methods"].items():
            ratio = (f"{s['rmse_over_crb_P']:.2f}, {s['rmse_over_crb_V']:.2f}, {s['rmse_over_crb_R']:.2f}"
                     if "rmse_over_crb_P" in s else "-")
            lines.append(f"| {m} | {s['success_pct']:.1f} | {fmt(s['scale_pct'])} / {fmt(s['scale_pct'], 'p90')} | "
                         f"{fmt(s['position_pct'])} | {fmt(s['speed_pct'])} / {fmt(s['speed_pct'], 'p90')} | "
                         f"{fmt(s['rotation_deg'])} / {fmt(s['rotation_deg'], 'p90')} | {ratio} | "
                         f"{s['median_runtime_us']:.0f} |")
        lines.append("")
    eff = res.get("efficiency_check")
    if eff:
        lines += ["## Bound check: ml Monte Carlo on one fixed geometry (3 s window)", "",
                  "| noise | trials | RMSE/CRB P | V | R |", "|---|---|---|---|---|"]
        for k, s in eff.items():
            lines.append(f"| {k} | {s['trials']} | {s['rmse_over_crb_P']:.3f} | {s['rmse_over_crb_V']:.3f} | "
                         f"{s['rmse_over_crb_R']:.3f} |")
        lines.append("")
    lines += ["## Notes", ""] + [f"- {n}" for n in NOTES + res.get("notes", [])] + [""]
    return "\n".join(lines)


NOTES = [
    "Default method: `ml` (maximum likelihood on the bearing angles with the preintegration errors as "
    "prior-weighted unknowns, coop_imu_modes), the most accurate method in every variant above.",
    "Lever arms: tags 0.1 m either side of each body origin and cameras 5 cm ahead of the IMU. `ml` models "
    "them exactly (per-tag rays, assignment resolved); `linear`, `analytic` and `separated` use the midpoint "
    "bearings: the camera-1 equations model the offsets exactly, the synchronized-pair equation "
    "R nu = -mu (eq. 9 / Property 2) assumes antiparallel rays and is biased by about lever / distance.",
    "Bound: coop_crb.coop_crb, the hybrid Cramer-Rao bound of the linearized model y = J_x x + J_e e + n "
    "(bearing noise n, preintegration errors e with the covariance of the IMU error model propagated along "
    "the true trajectory); RMSE/CRB compares sqrt(mean |error|^2) with sqrt(mean trace CRB) over the same "
    "trials, per block (P in m, V in m/s, rotation vector in rad). The bound is checked against Monte Carlo "
    "on one fixed geometry (table above): bearing noise only (ml is efficient there) and with IMU noise.",
    "Unknown accelerometer bias: ml models the bias random walk, not an unknown constant bias; the curve shows "
    "what an uncalibrated bias costs (the window stage removes the static part of the bias before solving).",
    "Camera 2 delayed: ml uses each camera's own time stamps; the pair-based parts of linear / analytic / "
    "separated treat frames within the delay as synchronized (the paper's Fig. 4 setting).",
    "Runtimes are wall-clock medians on a machine shared by many sessions (load average 15-20 on 2 cores); "
    "see coop_speed.md for latency measured separately.",
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--variant-trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--bound-trials", type=int, default=200, help="main variant: first N trials get a bound")
    ap.add_argument("--only", default="", help="comma list: main,lengths,onecam,bias,delay,efficiency")
    ap.add_argument("--efficiency-trials", type=int, default=200)
    ap.add_argument("--part", default="", help="write results/coop_loops_part_<PART>.json (merge with --merge)")
    ap.add_argument("--merge", default="", help="comma list of parts to merge into coop_loops.json/.md")
    args = ap.parse_args()
    if args.merge:
        merge_parts(args.merge.split(","))
        return
    n_main, n_var, n_eff = (3, 2, 3) if SMOKE else (args.trials, args.variant_trials, args.efficiency_trials)
    only = set(args.only.split(",")) if args.only else {"main", "lengths", "onecam", "bias", "delay", "efficiency"}
    rng = np.random.default_rng(args.seed)
    methods = list(coop_methods())
    res = {"benchmark": "coop-loops", "seed": args.seed, "smoke": SMOKE, "machine": machine(),
           "date": time.strftime("%Y-%m-%d", time.gmtime()),
           "command": "python benchmarks/bench_coop_loops.py " + " ".join(
               f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v != ""),
           "variants": [], "notes": []}
    if "main" in only:
        res["variants"].append(run_variant("3 s, two cameras (main)", n_main, rng, methods, bound=True,
                                           bound_trials=n_main if SMOKE else args.bound_trials, length=3.0))
    if "lengths" in only:
        for length in (1.0, 2.0, 4.0):
            res["variants"].append(run_variant(f"{length:g} s, two cameras", n_var, rng, methods, length=length))
    if "onecam" in only:
        res["variants"].append(run_variant("3 s, one camera (only B1 sees B2)", n_var, rng,
                                           [m for m in methods if m != "separated"], length=3.0, two_cameras=False))
    if "bias" in only:
        for b in (0.01, 0.02, 0.05, 0.1):
            res["variants"].append(run_variant(f"3 s, unknown accel bias {b:g} m/s^2 per axis", n_var, rng, methods,
                                               length=3.0, accel_bias_std=b))
    if "delay" in only:
        for d in (0.005, 0.01, 0.02, 0.03):
            res["variants"].append(run_variant(f"3 s, camera 2 delayed {1e3 * d:g} ms", n_var, rng, methods,
                                               length=3.0, delay=d))
    if "efficiency" in only:
        res["efficiency_check"] = efficiency_check(rng, n_eff)
    if args.part:
        write_json_atomic(RESULTS / f"coop_loops_part_{args.part}.json", res)
        return
    write_results("coop_loops", res, markdown(res))


def merge_parts(parts: list[str]) -> None:
    """Combine the parts (run as separate processes) into one result, variants in protocol order."""
    loaded = [json.loads((RESULTS / f"coop_loops_part_{p}.json").read_text()) for p in parts]
    res = dict(loaded[0])
    res["variants"] = [v for part in loaded for v in part["variants"]]
    res["command"] = "; ".join(part["command"] for part in loaded)
    for part in loaded:
        if part.get("efficiency_check"):
            res["efficiency_check"] = part["efficiency_check"]
    res["notes"] = [n for part in loaded for n in part.get("notes", [])]
    write_results("coop_loops", res, markdown(res))


if __name__ == "__main__":
    main()
