"""single-room benchmark (BENCHMARKS.md): one quadrotor among 4-8 static tags in a 6 x 6 x 3 m room.

Main result, through the REAL path (what a user gets): the flight's 200 Hz IMU samples from
``simulate/imu_model.simulate_imu`` (EuRoC-like Kalibr noise, unknown initial biases, random walks) ->
``window/bias`` (static segment, ``--gyro-bias static --accel-bias static``) -> ``imu/preintegration`` ->
``window/assemble.single_window`` (camera at 30 Hz on its own clock, 0.5 px / 450 px bearing noise) -> the
solver (:func:`vifuse_cli.solvers.single_simulation.pipeline_room_trial`). Windows of 3 s (targets) and 2 s
(the literature's length). Methods: closed-form, constrained, bias, ml, ml+gyro-bias. The bound at 3 s is the
hybrid Cramer-Rao bound counting the IMU noise (:func:`vifuse_cli.solvers.single_ml.cramer_rao_bound_imu`:
white noise, both random walks, the residual gyro bias of the static estimate; accelerometer bias unknown with
ml's prior) at the truth of every trial. A second table keeps exact IMU data (bearing noise and unknown
accelerometer bias only), where the bearing-only bound applies.

    python benchmarks/bench_single_room.py [--seed 0] [--trials 40]     (VIFUSE_BENCH_SMOKE=1: seconds)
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

from numpy.typing import NDArray  # noqa: E402

from vifuse_cli.geometry import roll_pitch_from_gravity  # noqa: E402
from vifuse_cli.simulate.imu_model import INITIAL_ACCEL_BIAS_STD  # noqa: E402
from vifuse_cli.simulate.trajectory import random_flight  # noqa: E402
from vifuse_cli.simulate.vibration import REAL_ACCEL_BIAS_RANGE  # noqa: E402
from vifuse_cli.solvers.single_agent import SINGLE_METHODS  # noqa: E402
from vifuse_cli.solvers.single_closed_form import BIAS_PRIOR_SIGMA, accel_bias_prior  # noqa: E402
from vifuse_cli.solvers.single_ml import (  # noqa: E402
    START_BIAS_PRIOR_SIGMA,
    cramer_rao_bound,
    cramer_rao_bound_imu,
    ml_method,
)
from vifuse_cli.solvers.single_simulation import (  # noqa: E402
    EUROC_NOISE,
    pipeline_room_trial,
    room_tags,
    room_trial,
)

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
        "status": sol.status.split(":")[0],
        "gyro_err": (None if sol.gyro_bias is None or not hasattr(trial, "gyro_bias_subtracted") else
                     float(np.linalg.norm(sol.gyro_bias - (trial.gyro_bias - trial.gyro_bias_subtracted)))),
        "gyro_resid": (float(np.linalg.norm(trial.gyro_bias - trial.gyro_bias_subtracted))
                       if hasattr(trial, "gyro_bias_subtracted") else None),
    }


def stats(values: list[dict | None]) -> dict:
    ok = [v for v in values if v is not None]
    out = {"success_rate": len(ok) / max(len(values), 1), "n": len(values)}
    for k in METRICS + ("runtime_us",):
        arr = np.concatenate([np.atleast_1d(v[k]) for v in ok]) if ok else np.array([])
        arr = arr[np.isfinite(arr)]
        out[k] = ({"median": float(np.median(arr)), "mean": float(np.mean(arr)),
                   "p90": float(np.percentile(arr, 90)), "rms": float(np.sqrt(np.mean(arr ** 2)))} if len(arr) else None)
    out["rms_v"] = float(np.sqrt(np.mean([v["v_err2"] for v in ok]))) if ok else None
    out["rms_d"] = float(np.sqrt(np.mean([v["d_err2"] for v in ok]))) if ok else None
    codes: dict[str, int] = {}
    for v in ok:
        codes[v["status"]] = codes.get(v["status"], 0) + 1
    out["status_counts"] = codes
    g = [(v["gyro_err"], v["gyro_resid"]) for v in ok if v.get("gyro_err") is not None]
    if g:
        out["gyro_rms_error"] = float(np.sqrt(np.mean([x[0] ** 2 for x in g])))
        out["gyro_rms_residual"] = float(np.sqrt(np.mean([x[1] ** 2 for x in g])))
    return out


def _truth_n(flight, agent, tags, t_start):
    st = flight.state(np.array([t_start]))[agent]
    r = st.rotation[0]
    return (tags - st.position[0]) @ r, r.T @ st.velocity[0], r.T @ np.array([0.0, 0.0, -flight.gravity])


def _rms_of_bound(crb, trial) -> tuple[float, float]:
    """(trace of the V block, mean variance of |F_k|) of a bound over [V, chi, b_a, F_k]."""
    f = trial.features_b
    u = f / np.linalg.norm(f, axis=1, keepdims=True)
    k = len(f)
    cov_f = crb[9:, 9:].reshape(k, 3, k, 3)
    var_d = [u[i] @ cov_f[i, :, i, :] @ u[i] for i in range(k)]
    return float(np.trace(crb[:3, :3])), float(np.mean(var_d))


def _roll_pitch_sd(crb, gravity_b) -> tuple[float, float]:
    """Roll and pitch standard deviations (rad) of a bound over [V, chi, ...] (chi linearized at the truth)."""
    jac = np.empty((2, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = 1e-6
        jac[:, i] = (np.array(roll_pitch_from_gravity(gravity_b + d)) - np.array(roll_pitch_from_gravity(gravity_b - d))) / 2e-6
    return tuple(np.sqrt(np.diag(jac @ crb[3:6, 3:6] @ jac.T)))


def crb_rms(trial, flight, agent, tags, t_start) -> dict:
    """Bearing-only bound (IMU exact), bias unknown with ml's prior."""
    f, v, g = _truth_n(flight, agent, tags, t_start)
    crb = cramer_rao_bound(trial.window, f, v, g, accel_bias=True, bias_prior_sigma=accel_bias_prior(trial.window))
    v2, d2 = _rms_of_bound(crb, trial)
    return {"v2": v2, "d2": d2, "rp_sd": _roll_pitch_sd(crb, trial.gravity_b)}


def true_bias_covariance(trial, t_start: float, turn_on_rms: float) -> NDArray[np.float64]:
    """Covariance of the residual accelerometer bias the simulator leaves after the window stage: along the static
    gravity direction the white noise of the segment's mean and the walk since, across it the turn-on bias
    (``turn_on_rms`` per axis) and the walk (the bound of an estimator told the simulator's bias distribution)."""
    u = trial.window.diagnostics["static_accel_mean_1"]
    u = np.asarray(u, float) / np.linalg.norm(u)
    walk = EUROC_NOISE.accel_random_walk ** 2 * max(t_start - trial.t_static_mid, 0.0)
    along = EUROC_NOISE.accel_noise_density ** 2 / trial.static_duration_s + walk
    return (turn_on_rms ** 2 + walk) * (np.eye(3) - np.outer(u, u)) + along * np.outer(u, u)


def crb_imu_rms(trial, flight, agent, tags, t_start, turn_on_rms: float) -> dict:
    """Hybrid bound with the IMU noise counted; the residual gyro bias variance is what the static mean leaves
    (white noise over the segment) plus the walk from the segment's middle to the window start. With ml's
    accelerometer-bias prior (``v2``, ``d2``, ``rp_sd``) and with the simulator's bias distribution (``rp_sd_true``,
    ``v2_true``)."""
    w = trial.window
    tag_of = [int(x.split(":")[1]) for x in w.feature_ids]
    f, v, g = _truth_n(flight, agent, tags[tag_of], t_start)
    noise = EUROC_NOISE
    if trial.static_duration_s > 0:
        var_bg = (noise.gyro_noise_density ** 2 / trial.static_duration_s
                  + noise.gyro_random_walk ** 2 * max(t_start - trial.t_static_mid, 0.0))
    else:
        var_bg = 0.005 ** 2
    ba_resid = trial.accel_bias - trial.accel_bias_subtracted  # in B at tA = N
    crb = cramer_rao_bound_imu(w, f, v, g, ba_resid, var_bg, accel_bias_prior(w))
    v2, d2 = _rms_of_bound(crb, trial)
    out = {"v2": v2, "d2": d2, "rp_sd": _roll_pitch_sd(crb, trial.gravity_b)}
    if trial.static_duration_s > 0:
        true = cramer_rao_bound_imu(w, f, v, g, ba_resid, var_bg, true_bias_covariance(trial, t_start, turn_on_rms))
        out["v2_true"], _ = _rms_of_bound(true, trial)
        out["rp_sd_true"] = _roll_pitch_sd(true, trial.gravity_b)
    return out


def median_abs_of_mixture(sds) -> float:
    """Median of |e| over trials with e_i ~ N(0, sd_i^2): what an estimator at the bound shows as its median error."""
    from scipy.optimize import brentq
    from scipy.special import erf

    sds = np.asarray(sds, float)
    return float(brentq(lambda m: np.mean(erf(m / (sds * np.sqrt(2.0)))) - 0.5, 1e-12, 20 * sds.max()))


GYRO_BOUND_TRIALS = 10  # trials per window length that also get the bound with the gyro bias unknown (slow)


def gyro_bias_bound_sd(trial, flight, agent, tags, t_start) -> NDArray[np.float64]:
    """Per-axis sd of the gyro bias from the window alone, IMU noise counted (constant b_g unknown, no prior)."""
    w = trial.window
    tag_of = [int(x.split(":")[1]) for x in w.feature_ids]
    f, v, g = _truth_n(flight, agent, tags[tag_of], t_start)
    crb = cramer_rao_bound_imu(w, f, v, g, trial.accel_bias - trial.accel_bias_subtracted, 0.0, accel_bias_prior(w),
                               gyro_bias=True)
    return np.sqrt(np.diag(crb[9:12, 9:12]))


def turn_on_rms(imu_profile: str) -> float:
    """RMS per axis of the simulator's initial accelerometer bias (m/s^2): N(0, 0.05^2) by default, a magnitude
    uniform in REAL_ACCEL_BIAS_RANGE with a random sign for the real profile."""
    if imu_profile == "real":
        lo, hi = REAL_ACCEL_BIAS_RANGE
        return float(np.sqrt((hi ** 3 - lo ** 3) / (3 * (hi - lo))))
    return INITIAL_ACCEL_BIAS_STD


def run(seed: int, trials: int, lengths, mode: str, with_crb, imu_profile: str = "default") -> dict:
    """``mode``: "pipeline" (the real path) or "exact" (exact IMU, the bearing-only bound applies)."""
    rng = np.random.default_rng(seed)
    out = {}
    for length in lengths:
        per = {m: [] for m in METHODS}
        bounds: list[dict] = []
        window_status: dict[str, int] = {}
        gyro_sd, static_sd = [], []
        t0 = time.perf_counter()
        for i_trial in range(trials):
            flight = random_flight(rng, n_agents=1, duration=12.0, yaw_mode="fixed")
            agent = flight.names[0]
            tags = room_tags(rng, int(rng.integers(4, 9)))
            t_start = float(rng.uniform(4.0, 11.5 - length))
            if mode == "pipeline":
                trial = pipeline_room_trial(rng, flight, agent, tags, t_start, length, imu_profile=imu_profile)
                window_status[trial.window_status] = window_status.get(trial.window_status, 0) + 1
            else:
                trial = room_trial(rng, flight, agent, tags, t_start, length, imu_noise=False)
            for name, fn in METHODS.items():
                per[name].append(errors(fn(trial.window), trial))
            if mode == "pipeline" and i_trial < GYRO_BOUND_TRIALS and trial.static_duration_s > 0:
                gyro_sd.append(gyro_bias_bound_sd(trial, flight, agent, tags, t_start))
                static_sd.append(EUROC_NOISE.gyro_noise_density / np.sqrt(trial.static_duration_s))
            if with_crb and (length in with_crb):
                bounds.append(crb_imu_rms(trial, flight, agent, tags, t_start, turn_on_rms(imu_profile))
                              if mode == "pipeline" else crb_rms(trial, flight, agent, tags, t_start))
        res = {m: stats(v) for m, v in per.items()}
        if bounds:
            rp = np.degrees(np.array([b["rp_sd"] for b in bounds]))
            res["crb"] = {"rms_v": float(np.sqrt(np.mean([b["v2"] for b in bounds]))),
                          "rms_d": float(np.sqrt(np.mean([b["d2"] for b in bounds]))),
                          "roll_deg": {"median": median_abs_of_mixture(rp[:, 0]), "rms": float(np.sqrt(np.mean(rp[:, 0] ** 2)))},
                          "pitch_deg": {"median": median_abs_of_mixture(rp[:, 1]),
                                        "rms": float(np.sqrt(np.mean(rp[:, 1] ** 2)))}}
            true = [b for b in bounds if "rp_sd_true" in b]
            if true:
                rpt = np.degrees(np.array([b["rp_sd_true"] for b in true]))
                res["crb_true_prior"] = {
                    "turn_on_rms": turn_on_rms(imu_profile), "n": len(true),
                    "rms_v": float(np.sqrt(np.mean([b["v2_true"] for b in true]))),
                    "roll_deg": {"median": median_abs_of_mixture(rpt[:, 0]), "rms": float(np.sqrt(np.mean(rpt[:, 0] ** 2)))},
                    "pitch_deg": {"median": median_abs_of_mixture(rpt[:, 1]),
                                  "rms": float(np.sqrt(np.mean(rpt[:, 1] ** 2)))}}
            for m in ("ml", "ml+gyro-bias"):
                if res[m]["rms_v"] is not None:
                    res[m]["efficiency_v"] = res[m]["rms_v"] / res["crb"]["rms_v"]
                    res[m]["efficiency_d"] = res[m]["rms_d"] / res["crb"]["rms_d"]
        res["window_status"] = window_status
        if gyro_sd:
            arr = np.array(gyro_sd)
            res["gyro_bound_sd"] = {"median": float(np.median(arr)), "min": float(arr.min()), "max": float(arr.max()),
                                    "static_sd_median": float(np.median(static_sd)), "n": len(gyro_sd)}
        res["seconds"] = time.perf_counter() - t0
        out[f"{length:g}s"] = res
    return out


def fmt(x, k="median", digits=2):
    return "-" if not x else f"{x[k]:.{digits}f}"


def table(res: dict, crb_label: str = "CRB") -> list[str]:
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
        lines.append(f"| {crb_label} | | {c['roll_deg']['median']:.3f} | {c['pitch_deg']['median']:.3f} | | | | "
                     f"{c['rms_v']:.4f} | 1.00 |")
        t = res.get("crb_true_prior")
        if t:
            lines.append(f"| bound, the simulator's bias distribution as the prior | | {t['roll_deg']['median']:.3f} | "
                         f"{t['pitch_deg']['median']:.3f} | | | | {t['rms_v']:.4f} | |")
        lines.append("\nroll / pitch of the bound rows: the median |error| of an estimator at the bound on these "
                     "trials (median of the mixture of the per-trial Gaussians); RMS bound roll "
                     f"{c['roll_deg']['rms']:.3f} deg, pitch {c['pitch_deg']['rms']:.3f} deg"
                     + (f" (simulator's distribution: {t['roll_deg']['rms']:.3f}, {t['pitch_deg']['rms']:.3f})" if t else "")
                     + "; ml RMS roll {:.3f} deg, pitch {:.3f} deg".format(res["ml"]["roll_deg"]["rms"],
                                                                          res["ml"]["pitch_deg"]["rms"]))
        for m in ("ml", "ml+gyro-bias"):
            if "efficiency_d" in res[m]:
                lines.append(f"\n{m}: RMS distance error / bound = {res[m]['efficiency_d']:.2f} "
                             f"({res[m]['rms_d']:.4f} m vs {c['rms_d']:.4f} m)")
    g = res.get("ml+gyro-bias", {})
    if "gyro_rms_error" in g:
        lines.append(f"\nml+gyro-bias: RMS |gyro bias estimate - true residual| {g['gyro_rms_error']:.2e} rad/s vs RMS "
                     f"|residual left by the static estimate| {g['gyro_rms_residual']:.2e} rad/s (windows with an "
                     "estimate)")
    if "gyro_bound_sd" in res:
        gb = res["gyro_bound_sd"]
        lines.append(f"\ngyro bias observability ({gb['n']} windows): sd from the window alone with the IMU noise counted "
                     f"(bound, b_g unknown) median {gb['median']:.2e} rad/s per axis (range {gb['min']:.2e} - "
                     f"{gb['max']:.2e}) vs {gb['static_sd_median']:.2e} rad/s from the static segment: "
                     + ("the window does not observe it better than the static estimate" if gb["median"] >=
                        gb["static_sd_median"] else "the window improves on the static estimate"))
    codes = {m: res[m]["status_counts"] for m in METHODS if res[m].get("status_counts")}
    lines.append("\nstatus codes of the solved windows: " + "; ".join(
        f"{m} " + ", ".join(f"{k} {v}" for k, v in c.items()) for m, c in codes.items()))
    if res.get("window_status"):
        lines.append("window stage status: " + ", ".join(f"{k} {v}" for k, v in res["window_status"].items()))
    return lines


def markdown(full: dict, real: dict, exact: dict, args, load0, load1) -> str:
    out = ["# single-room", "",
           f"seed {args.seed}, {args.trials} trials per window length, smoke={args.smoke}; "
           f"{platform.processor() or platform.machine()} ({os.cpu_count()} cores shared with other jobs); load average "
           f"{load0:.1f} at the start, {load1:.1f} at the end (runtimes are wall time, inflated by the load).", "",
           "Flights: random_flight loops (radius 0.8-1.5 m, centripetal 0.5-2 m/s^2, fixed yaw), window start uniform "
           "in [4, 11.5 - length] s (after take-off; 1.5 s on the ground first), 4-8 tags on the floor and walls, "
           "every tag seen in every image (no field-of-view model). The REAL path: simulate/imu_model.simulate_imu "
           "(200 Hz; gyro 1.7e-4 rad/s/sqrt(Hz), accel 2.0e-3 m/s^2/sqrt(Hz), random walks 2e-5 / 3e-3, initial "
           "biases N(0, 0.005 rad/s), N(0, 0.05 m/s^2) per axis) -> window/bias (static segment detected, "
           "gyro bias = its mean, accelerometer bias = its component along gravity) -> imu/preintegration "
           "integrate_flight -> window/assemble single_window (camera 30 Hz on its own clock, 0.5 px / 450 px "
           "bearing noise, t_ref = window end) -> the solver, the window carrying the bias source and the static "
           "segment as `vifuse solve` gives them. `bias` and `ml` use a zero-mean prior on the residual "
           "accelerometer bias (single_closed_form.accel_bias_prior): the turn-on sigma "
           f"{BIAS_PRIOR_SIGMA} m/s^2 (the documented default: the rig's Kalibr files have no turn-on bias) across "
           "the static gravity direction, and along it what the static estimate leaves (sqrt(sigma_a^2 / T_static "
           f"+ q_a dt), ~0.003-0.01 m/s^2); ml's linear start caps it at {START_BIAS_PRIOR_SIGMA}; ml+gyro-bias a "
           "zero-mean residual gyro-bias prior 2e-4 rad/s. ml measures the bearing noise from its residuals and "
           "refits at that scale when the stated sigmas are too small (single_ml.SIGMA_RESCALE_MIN).", "",
           "Bound (3 s): hybrid Cramer-Rao bound with the IMU noise counted (cramer_rao_bound_imu: the bearings "
           "linearized at the truth, the preintegration errors at every image time and at t_ref as Gaussian nuisance "
           "with the covariance propagated from the white noise, both random walks and the residual gyro bias of "
           "the static estimate (variance sigma_g^2 / T_static + walk to the window start); accelerometer bias "
           "unknown with ml's prior; the bound is the covariance of the best linear unbiased estimator of the state "
           "at t_ref, which includes the reference preintegration's error). Second bound row: the same with the "
           "simulator's own residual-bias distribution as the prior (across gravity its turn-on RMS per axis, "
           "0.05 m/s^2 by default, 0.208 for the real profile, plus the walk; along it the static estimate's "
           "error): the bound of an estimator told how the simulated IMU draws its biases.", "",
           "Targets (3 s): median speed error <= 2%, roll/pitch <= 0.3 deg, distance <= 2%; ml within 1.3x the bound.",
           ""]
    for key, res in full.items():
        label = "bound (IMU noise counted), ml's prior" if "crb" in res else "bound"
        out += [f"## {key} windows, real path (simulated IMU -> window stage -> solver)", ""] + table(res, label) + [""]
    for key, res in real.items():
        out += [f"## {key} windows, real path with ADIS16448-like turn-on biases (imu_profile real: 0.1-0.3 m/s^2, "
                "0.01-0.03 rad/s per axis)", ""] + table(res, "bound (IMU noise counted), ml's prior") + [""]
    for key, res in exact.items():
        out += [f"## {key} windows, exact IMU (bearing noise and unknown accelerometer bias only): the bearing-only "
                "bound applies", ""] + table(res, "CRB (bearing noise, bias unknown)") + [""]
    out += ["## Literature", "", LITERATURE + ".", "",
            "Ours, mean scale (distance) error at the same ~2 s length through the real path: " + ", ".join(
                f"{m} {fmt(full['2s'][m]['distance_pct'], 'mean')}%" for m in METHODS if "2s" in full) +
            " (simulated room, every tag visible, 4-8 tags: a much easier setting than EuRoC's tracked corners; "
            "the numbers are not directly comparable).", ""]
    return "\n".join(out) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=40)
    args = ap.parse_args()
    args.smoke = os.environ.get("VIFUSE_BENCH_SMOKE") == "1"
    if args.smoke:
        args.trials = min(args.trials, 2)
    load0 = os.getloadavg()[0]
    full = run(args.seed, args.trials, (3.0, 2.0), "pipeline", with_crb=(3.0,))
    real = run(args.seed + 2, args.trials, (3.0,), "pipeline", with_crb=(3.0,), imu_profile="real")
    exact = run(args.seed + 1, args.trials, (3.0,), "exact", with_crb=(3.0,))
    load1 = os.getloadavg()[0]
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = "single_room_smoke" if args.smoke else "single_room"
    record = {"seed": args.seed, "trials": args.trials, "real_path": full, "real_path_real_profile": real,
              "exact_imu": exact, "load_average": [load0, load1]}
    (RESULTS / f"{stem}.json").write_text(json.dumps(record, indent=1))
    (RESULTS / f"{stem}.md").write_text(markdown(full, real, exact, args, load0, load1))
    print((RESULTS / f"{stem}.md").read_text())


if __name__ == "__main__":
    main()
