"""single-room benchmark (BENCHMARKS.md): one quadrotor among 4-8 static tags in a 6 x 6 x 3 m room.

Windows of 3 s (and 2 s, for the literature comparison) after take-off, IMU at 200 Hz with EuRoC-like noise
and unknown biases handled as the window stage does (gyro bias = mean gyro over the static segment before
take-off; the accelerometer bias is left to the solver), 30 Hz camera, 0.5 px centroid noise at f = 450 px.
Methods: closed-form, constrained, bias, ml (+ ml with the gyro bias). The Cramer-Rao bound (bearing noise
only, biases unknown, with the same bias prior as ml) is computed at the truth of every trial; ml's
efficiency is the ratio of its RMS error to the bound's RMS, on trials with exact IMU (where the bound is the
bound) and with the full IMU noise (where it is not: the IMU noise is not in it).

    python benchmarks/bench_single_room.py [--seed 0] [--trials 100]     (VIFUSE_BENCH_SMOKE=1: seconds)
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
from functools import partial  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vifuse_cli.geometry import roll_pitch_from_gravity  # noqa: E402
from vifuse_cli.simulate.trajectory import random_flight  # noqa: E402
from vifuse_cli.solvers.single_agent import SINGLE_METHODS  # noqa: E402
from vifuse_cli.solvers.single_closed_form import BIAS_PRIOR_SIGMA  # noqa: E402
from vifuse_cli.solvers.single_ml import cramer_rao_bound, ml_method  # noqa: E402
from vifuse_cli.solvers.single_simulation import room_tags, room_trial  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
METHODS = dict(SINGLE_METHODS)
METHODS["ml+gyro-bias"] = partial(ml_method, estimate_gyro_bias=True)
METRICS = ("speed_pct", "roll_deg", "pitch_deg", "distance_pct")
LITERATURE = ("Campos et al., ICRA 2020 (inertial-only optimization for visual-inertial initialization), EuRoC, "
              "~2 s windows: mean scale error 27.85% for the Martinelli-Kaiser closed form, 11.69% for ORB-SLAM3's "
              "inertial-only MAP")


def errors(sol, trial) -> dict | None:
    if sol.velocity is None:  # a status without an estimate (observability, degenerate configuration)
        return None
    d_true = np.linalg.norm(trial.features_b, axis=1)
    d_hat = np.linalg.norm(sol.features, axis=1)
    r, p = roll_pitch_from_gravity(sol.gravity)
    r0, p0 = roll_pitch_from_gravity(trial.gravity_b)
    wrap = lambda a: abs((a + np.pi) % (2 * np.pi) - np.pi)
    return {
        "speed_pct": float(100 * np.linalg.norm(sol.velocity - trial.velocity_b) / np.linalg.norm(trial.velocity_b)),
        "roll_deg": float(np.degrees(wrap(r - r0))), "pitch_deg": float(np.degrees(wrap(p - p0))),
        "distance_pct": 100 * np.abs(d_hat - d_true) / d_true,  # per feature
        "v_err2": float(np.sum((sol.velocity - trial.velocity_b) ** 2)),
        "d_err2": float(np.nanmean((d_hat - d_true) ** 2)),
        "runtime_us": sol.extra.get("runtime_us", np.nan),
    }


def stats(values: list[dict | None]) -> dict:
    ok = [v for v in values if v is not None]
    out = {"success_rate": len(ok) / max(len(values), 1), "n": len(values)}
    for k in METRICS + ("runtime_us",):
        arr = np.concatenate([np.atleast_1d(v[k]) for v in ok]) if ok else np.array([])
        arr = arr[np.isfinite(arr)]
        out[k] = ({"median": float(np.median(arr)), "mean": float(np.mean(arr)),
                   "p90": float(np.percentile(arr, 90))} if len(arr) else None)
    out["rms_v"] = float(np.sqrt(np.mean([v["v_err2"] for v in ok]))) if ok else None
    out["rms_d"] = float(np.sqrt(np.mean([v["d_err2"] for v in ok]))) if ok else None
    return out


def crb_rms(trial, flight, agent, tags, t_start) -> tuple[float, float]:
    """sqrt(trace CRB_V) and sqrt(mean_k var |F_k|) at the truth (bias unknown, same prior as ml)."""
    st = flight.state(np.array([t_start]))[agent]
    r = st.rotation[0]
    w = trial.window
    crb = cramer_rao_bound(w, (tags - st.position[0]) @ r, r.T @ st.velocity[0], r.T @ [0, 0, -flight.gravity],
                           accel_bias=True, bias_prior_sigma=BIAS_PRIOR_SIGMA)
    f = trial.features_b
    u = f / np.linalg.norm(f, axis=1, keepdims=True)
    k = len(f)
    cov_f = crb[9:, 9:].reshape(k, 3, k, 3)
    var_d = [u[i] @ cov_f[i, :, i, :] @ u[i] for i in range(k)]
    return float(np.trace(crb[:3, :3])), float(np.mean(var_d))


def run(seed: int, trials: int, lengths, imu_noise: bool, with_crb: bool) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for length in lengths:
        per = {m: [] for m in METHODS}
        crb_v, crb_d = [], []
        t0 = time.perf_counter()
        for _ in range(trials):
            flight = random_flight(rng, n_agents=1, duration=12.0, yaw_mode="fixed")
            agent = flight.names[0]
            tags = room_tags(rng, int(rng.integers(4, 9)))
            t_start = float(rng.uniform(4.0, 11.5 - length))
            trial = room_trial(rng, flight, agent, tags, t_start, length, imu_noise=imu_noise)
            for name, fn in METHODS.items():
                per[name].append(errors(fn(trial.window), trial))
            if with_crb:
                v2, d2 = crb_rms(trial, flight, agent, tags, t_start)
                crb_v.append(v2)
                crb_d.append(d2)
        res = {m: stats(v) for m, v in per.items()}
        if with_crb:
            res["crb"] = {"rms_v": float(np.sqrt(np.mean(crb_v))), "rms_d": float(np.sqrt(np.mean(crb_d)))}
            for m in ("ml", "ml+gyro-bias"):
                if res[m]["rms_v"] is not None:
                    res[m]["efficiency_v"] = res[m]["rms_v"] / res["crb"]["rms_v"]
                    res[m]["efficiency_d"] = res[m]["rms_d"] / res["crb"]["rms_d"]
        res["seconds"] = time.perf_counter() - t0
        out[f"{length:g}s"] = res
    return out


def fmt(x, k="median", digits=2):
    return "-" if not x else f"{x[k]:.{digits}f}"


def table(res: dict) -> list[str]:
    lines = ["| method | speed % med / mean / p90 | roll deg med | pitch deg med | distance % med / mean | ok | "
             "runtime us med | RMS |V err| m/s | / CRB |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m in METHODS:
        s = res[m]
        eff = f"{s['efficiency_v']:.2f}" if "efficiency_v" in s else "-"
        lines.append(f"| {m} | {fmt(s['speed_pct'])} / {fmt(s['speed_pct'], 'mean')} / {fmt(s['speed_pct'], 'p90')} | "
                     f"{fmt(s['roll_deg'], digits=3)} | {fmt(s['pitch_deg'], digits=3)} | "
                     f"{fmt(s['distance_pct'])} / {fmt(s['distance_pct'], 'mean')} | {s['success_rate']:.2f} | "
                     f"{fmt(s['runtime_us'], digits=0)} | {s['rms_v']:.4f} | {eff} |")
    if "crb" in res:
        c = res["crb"]
        lines.append(f"| CRB (bearing noise, bias unknown) | | | | | | | {c['rms_v']:.4f} | 1.00 |")
        for m in ("ml", "ml+gyro-bias"):
            if "efficiency_d" in res[m]:
                lines.append(f"\n{m}: RMS distance error / CRB = {res[m]['efficiency_d']:.2f} "
                             f"({res[m]['rms_d']:.4f} m vs {c['rms_d']:.4f} m)")
    return lines


def markdown(full: dict, exact: dict, args) -> str:
    out = ["# single-room", "",
           f"seed {args.seed}, {args.trials} trials per window length, smoke={args.smoke}; "
           f"{platform.processor() or platform.machine()} ({os.cpu_count()} cores shared with other jobs: runtimes "
           "are inflated).", "",
           "Flights: random_flight loops (radius 0.8-1.5 m, centripetal 0.5-2 m/s^2, fixed yaw: with a turning yaw the "
           "drone also turns on the ground and the static gyro-bias estimate absorbs the yaw rate), window start "
           "uniform in [4, 11.5 - length] s (after take-off), 4-8 tags on the floor and walls, every tag seen in every "
           "image (no field-of-view model). IMU 200 Hz: gyro 1.7e-4 rad/s/sqrt(Hz), accel 2.0e-3 m/s^2/sqrt(Hz), "
           "random walks 2e-5 / 3e-3, constant biases N(0, 0.005 rad/s), N(0, 0.05 m/s^2) per axis; gyro bias = mean "
           "over the static segment (as the window stage does), accelerometer bias unknown. Preintegration of the "
           "samples here (midpoint; simulate/imu_model.py and imu/ landed on main during this "
           "work and are not used yet). Camera 30 Hz, 0.5 px / 450 px "
           "bearing noise. State at the window end. `bias` and `ml` use a zero-mean bias prior sigma "
           f"{BIAS_PRIOR_SIGMA} m/s^2.", "",
           "Targets (3 s): median speed error <= 2%, roll/pitch <= 0.3 deg, distance <= 2%; ml within 1.3x the CRB.",
           ""]
    for key, res in full.items():
        out += [f"## {key} windows, full IMU noise", ""] + table(res) + [""]
    for key, res in exact.items():
        out += [f"## {key} windows, exact IMU (bearing noise and unknown accelerometer bias only): the CRB applies",
                ""] + table(res) + [""]
    out += ["## Literature", "", LITERATURE + ".", "",
            "Ours, mean scale (distance) error at the same ~2 s length: " + ", ".join(
                f"{m} {fmt(full['2s'][m]['distance_pct'], 'mean')}%" for m in METHODS if "2s" in full) +
            " (simulated room, every tag visible, 4-8 tags: a much easier setting than EuRoC's tracked corners; "
            "the numbers are not directly comparable).", ""]
    return "\n".join(out) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=100)
    args = ap.parse_args()
    args.smoke = os.environ.get("VIFUSE_BENCH_SMOKE") == "1"
    if args.smoke:
        args.trials = min(args.trials, 2)
    full = run(args.seed, args.trials, (3.0, 2.0), imu_noise=True, with_crb=False)
    exact = run(args.seed + 1, args.trials, (3.0,), imu_noise=False, with_crb=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = "single_room_smoke" if args.smoke else "single_room"
    (RESULTS / f"{stem}.json").write_text(json.dumps({"seed": args.seed, "trials": args.trials, "full_imu_noise": full,
                                                      "exact_imu": exact}, indent=1))
    (RESULTS / f"{stem}.md").write_text(markdown(full, exact, args))
    print((RESULTS / f"{stem}.md").read_text())


if __name__ == "__main__":
    main()
