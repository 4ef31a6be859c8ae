# ruff: noqa: E402  (BLAS threads are pinned before numpy is imported)
"""coop-paper (BENCHMARKS.md): Martinelli, Oliva, Mourrain, RA-L 2019, section V-A, every method.

    /work/main/.venv/bin/python benchmarks/bench_coop_paper.py [--trials 300] [--seed 1]
    VIFUSE_BENCH_SMOKE=1 ... (seconds)

Simulation as written in the paper: dt = 2 ms; agent 1 at the origin, agent 2 at N(0, I) m; velocities
N(0, I) m/s; roll, pitch, yaw N(0, (50 deg)^2); every step an angular speed N(0, (1 deg/s)^2) per axis and
an inertial acceleration N(0, I) m/s^2 (piecewise constant); IMU noise per sample 0.03 m/s^2 and
0.1 deg/s; both cameras every 0.2 s, synchronized, bearing noise 1 deg (per tangent axis), no lever arms.
The preintegration integrates the noisy samples with the same piecewise-constant scheme as the truth, so
noise-free data are exact. Windows start at t = 0 and last 0.4 .. 4 s (prefixes of one 4 s run per trial);
the state is reported at the window start (the paper's unknowns xi_A, eta_A, R_A).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one BLAS thread: small matrices, shared machine

import argparse
import json
import time

import numpy as np
from bench_coop_common import SMOKE, errors, fmt, machine, summarize, write_results

from vifuse_cli.geometry import so3_exp
from vifuse_cli.simulate.windows import perturb_bearings
from vifuse_cli.solvers.coop import coop_methods, solve_coop_window
from vifuse_cli.solvers.coop_crb import ImuErrorModel, coop_crb
from vifuse_cli.solvers.problem import CameraObservations, CoopWindow, ImuNoiseParams, Preintegrated

DT = 0.002
G = 9.81
CAMERA_PERIOD = 0.2
PAPER = {  # section V-A text, analytic A vs closed form C at 4 s (relative errors, %)
    "analytic": {"orientation_pct": 0.047, "speed_pct": 0.67, "position_pct": 0.41, "runtime_ms": 1.1},
    "linear": {"orientation_pct": 0.42, "speed_pct": 0.83, "position_pct": 0.54, "runtime_ms": 0.46},
}


def _integrate(rot0: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """R_k = R_0 prod exp(omega_j dt); (n+1, 3, 3)."""
    inc = so3_exp(omega * DT)
    out = np.empty((len(omega) + 1, 3, 3))
    out[0] = rot0
    for k in range(len(omega)):
        out[k + 1] = out[k] @ inc[k]
    return out


def _preintegrate(rot: np.ndarray, force: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """C_k = R_0^T R_k, gamma, beta (piecewise-constant specific force in N)."""
    c = np.einsum("ji,njk->nik", rot[0], rot)
    a = np.einsum("nij,nj->ni", c[:-1], force)
    gamma = np.concatenate([np.zeros((1, 3)), np.cumsum(a * DT, axis=0)])
    beta = np.concatenate([np.zeros((1, 3)), np.cumsum(gamma[:-1] * DT + 0.5 * a * DT * DT, axis=0)])
    return c, gamma, beta


def simulate_trial(rng: np.random.Generator, duration: float, sigma_acc: float = 1.0, imu_scale: float = 1.0,
                   bearing_sigma: float = np.radians(1.0)) -> dict:
    steps = int(round(duration / DT))
    g_w = np.array([0.0, 0.0, -G])
    agents = []
    starts = [np.zeros(3), rng.normal(size=3)]
    for i in range(2):
        rot0 = so3_exp(np.zeros(3))
        rpy = rng.normal(size=3) * np.radians(50.0)
        rot0 = so3_exp([0, 0, rpy[2]]) @ so3_exp([0, rpy[1], 0]) @ so3_exp([rpy[0], 0, 0])
        omega = rng.normal(size=(steps, 3)) * np.radians(1.0)
        acc = rng.normal(size=(steps, 3)) * sigma_acc
        v0 = rng.normal(size=3)
        rot = _integrate(rot0, omega)
        vel = np.concatenate([v0[None], v0 + np.cumsum(acc * DT, axis=0)])
        pos = np.concatenate([starts[i][None], starts[i] + np.cumsum(vel[:-1] * DT + 0.5 * acc * DT * DT, axis=0)])
        force = np.einsum("nji,nj->ni", rot[:-1], acc - g_w)
        omega_m = omega + rng.normal(size=omega.shape) * np.radians(0.1) * imu_scale
        force_m = force + rng.normal(size=force.shape) * 0.03 * imu_scale
        rot_m = _integrate(rot0, omega_m)
        c, gamma, beta = _preintegrate(rot_m, force_m)
        c_true = np.einsum("ji,njk->nik", rot[0], rot)
        agents.append({"rot": rot, "pos": pos, "vel": vel, "c": c, "gamma": gamma, "beta": beta, "c_true": c_true,
                       "accel_n": np.einsum("nij,nj->ni", c_true[:-1], force)})
    cam_idx = np.arange(0, steps + 1, int(round(CAMERA_PERIOD / DT)))
    a1, a2 = agents
    rel = a2["pos"][cam_idx] - a1["pos"][cam_idx]
    b1 = np.einsum("nji,nj->ni", a1["rot"][cam_idx], rel)
    b2 = np.einsum("nji,nj->ni", a2["rot"][cam_idx], -rel)
    b1_true = b1 / np.linalg.norm(b1, axis=1, keepdims=True)
    b2_true = b2 / np.linalg.norm(b2, axis=1, keepdims=True)
    b1 = perturb_bearings(b1_true, bearing_sigma, rng)
    b2 = perturb_bearings(b2_true, bearing_sigma, rng)
    r1 = a1["rot"][0]
    truth = (r1.T @ (a2["pos"][0] - a1["pos"][0]), r1.T @ (a2["vel"][0] - a1["vel"][0]), r1.T @ a2["rot"][0])
    return {"agents": agents, "cam_idx": cam_idx, "b1": b1, "b2": b2, "truth": truth, "sigma": bearing_sigma,
            "b1_true": b1_true, "b2_true": b2_true, "imu_scale": imu_scale}


def trial_bound(trial: dict, length: float) -> np.ndarray:
    """CRB (coop_crb) of the state at the window start: 1 deg bearings + the per-sample IMU noise as
    densities (sigma * sqrt(dt)), propagated along the true trajectory on the 2 ms grid."""
    n = int(round(length / DT))
    noise = paper_noise(trial["imu_scale"])
    models = tuple(ImuErrorModel(np.arange(n + 1) * DT, a["c_true"][:n + 1],
                                 np.concatenate([a["accel_n"][:n], a["accel_n"][n - 1:n]]), noise)
                   for a in trial["agents"])
    w = window_from(trial, length, exact=True)
    xi, eta, rot = trial["truth"]
    return coop_crb(w, xi, eta, rot, models=models)


def window_from(trial: dict, length: float, exact: bool = False) -> CoopWindow:
    """The window [0, length] of a trial (``exact``: true preintegration and bearings, for the bound)."""
    n = int(round(length / CAMERA_PERIOD)) + 1
    idx = trial["cam_idx"][:n]
    a1, a2 = trial["agents"]

    def pre(ix):
        if exact:  # noise-free preintegration from the truth
            out = []
            for a in (a1, a2):
                c = a["c_true"]
                r0 = a["rot"][0]
                gamma = (a["vel"][ix] - a["vel"][0] - np.outer(ix * DT, [0, 0, -G])) @ r0
                beta = (a["pos"][ix] - a["pos"][0] - np.outer(ix * DT, a["vel"][0])
                        - 0.5 * np.outer((ix * DT) ** 2, [0, 0, -G])) @ r0
                out += [c[ix], gamma, beta]
            return Preintegrated(ix * DT, *out)
        return Preintegrated(ix * DT, a1["c"][ix], a1["gamma"][ix], a1["beta"][ix], a2["c"][ix], a2["gamma"][ix],
                             a2["beta"][ix])

    sig = np.full(n, trial["sigma"])
    b1, b2 = (trial["b1_true"], trial["b2_true"]) if exact else (trial["b1"], trial["b2"])
    cam1 = CameraObservations(pre(idx), b1[:n], sig)
    cam2 = CameraObservations(pre(idx), b2[:n], sig)
    pairs = np.stack([np.arange(n), np.arange(n)], axis=1)
    noise = paper_noise(trial["imu_scale"])
    return CoopWindow(0, "agent1", "agent2", 0, 0, G, cam1, cam2, pairs, pre(np.array([0])), noise, noise)


def paper_noise(imu_scale: float) -> ImuNoiseParams:
    """The per-sample IMU noise of the protocol as continuous densities (sigma * sqrt(dt)), no bias walk."""
    return ImuNoiseParams(gyro_noise_density=np.radians(0.1) * imu_scale * np.sqrt(DT), gyro_random_walk=0.0,
                          accel_noise_density=0.03 * imu_scale * np.sqrt(DT), accel_random_walk=0.0, rate_hz=1 / DT)


def markdown(res: dict) -> str:
    lines = ["# coop-paper benchmark (Martinelli, Oliva, Mourrain, RA-L 2019, section V-A)", "",
             f"Command: `{res['command']}`; {res['trials']} trials per length (the paper: 1000); seed {res['seed']}; "
             f"machine {res['machine']['processor']}, {res['machine']['cpus']} cores shared "
             f"(load {res['machine']['load_avg'][0]:.1f}); {res['date']}.", "",
             "Mean (median) relative errors in %, over successful windows; orientation % = 100 |q_hat - q| "
             "(quaternion, sign aligned: our reading of the paper's 'relative error on the orientation'), "
             "also in degrees. Success = status ok (degenerate / unobservable-scale windows are flagged, not scored).",
             ""]
    methods = list(res["lengths"][0]["methods"])
    for m in methods:
        lines += [f"## {m}", "", "| window s | success % | position % mean (med) | speed % mean (med) | "
                  "orientation % mean (med) | rotation deg med | scale % med |", "|---|---|---|---|---|---|---|"]
        for entry in res["lengths"]:
            s = entry["methods"][m]
            lines.append(f"| {entry['length']:g} | {s['success_pct']:.1f} | {fmt(s['position_pct'], 'mean')} "
                         f"({fmt(s['position_pct'])}) | {fmt(s['speed_pct'], 'mean')} ({fmt(s['speed_pct'])}) | "
                         f"{fmt(s['quaternion_pct'], 'mean')} ({fmt(s['quaternion_pct'])}) | {fmt(s['rotation_deg'])} | "
                         f"{fmt(s['scale_pct'])} |")
        lines.append("")
    lines += ["## Cramer-Rao bound (same trials)", "",
              "| window s | trials | median bound on position % | method: RMSE/CRB P, V, R |", "|---|---|---|---|"]
    for entry in res["lengths"]:
        if "crb_position_pct_median" not in entry:
            continue
        ratios = "; ".join(f"{m} {s['rmse_over_crb_P']:.2f}, {s['rmse_over_crb_V']:.2f}, {s['rmse_over_crb_R']:.2f}"
                           for m, s in entry["methods"].items() if "rmse_over_crb_P" in s)
        nb = next(iter(entry["methods"].values())).get("bound_trials", 0)
        lines.append(f"| {entry['length']:g} | {nb} | {entry['crb_position_pct_median']:.3g} | {ratios} |")
    lines.append("")
    last = res["lengths"][-1]
    lines += [f"## Next to the paper at {last['length']:g} s", "",
              "| method | position % (paper) | speed % (paper) | orientation % (paper) | runtime (paper, MATLAB) |",
              "|---|---|---|---|---|"]
    for m in methods:
        s = last["methods"][m]
        p = PAPER.get(m)
        paper = (lambda k, p=p: f" ({p[k]:g})") if p else (lambda k: "")
        lines.append(f"| {m} | {fmt(s['position_pct'], 'mean')}{paper('position_pct')} | {fmt(s['speed_pct'], 'mean')}"
                     f"{paper('speed_pct')} | {fmt(s['quaternion_pct'], 'mean')}{paper('orientation_pct')} | "
                     f"{s['median_runtime_us'] / 1e3:.2f} ms" + (f" ({p['runtime_ms']} ms)" if p else "") + " |")
    lines.append("")
    lines += ["## Notes", ""] + [f"- {n}" for n in NOTES + res.get("notes", [])] + [""]
    return "\n".join(lines)


NOTES = [
    "Far from the paper's figures, for every method, and the bound says why: with the protocol as written "
    "(a fresh N(0, 1 m/s^2) acceleration every 2 ms) the acceleration averages out within each 0.2 s camera "
    "period, the relative trajectory is almost a constant-velocity one, and the scale is barely observable "
    "(MOM 2019 Property 1) from 1 deg bearings: the Cramer-Rao bound on the position error (table above) is "
    "tens of percent, not the paper's 0.4%. The paper's simulation must differ from its text (e.g. a "
    "smoother or larger acceleration); we report the protocol as written.",
    "`ml` flags most windows `no relative acceleration` (scale signal-to-noise below 3, Property 1) instead of "
    "returning a confident scale; the others return a number whose error is of the order of the scale itself.",
    "Orientation error is reported both as 100 |q_hat - q| (our reading of the paper's relative orientation "
    "error) and in degrees.",
    "Runtimes are wall-clock medians on a machine shared by many sessions; see coop_speed.md.",
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--bound-trials", type=int, default=100, help="first N trials also get a Cramer-Rao bound")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite coop_paper.md from coop_paper.json")
    args = ap.parse_args()
    if args.markdown_only:
        from bench_coop_common import RESULTS

        res = json.loads((RESULTS / "coop_paper.json").read_text())
        write_results("coop_paper", res, markdown(res))
        return
    trials = 4 if SMOKE else args.trials
    lengths = (1.0, 4.0) if SMOKE else (0.4, 0.8, 1.2, 1.6, 2.0, 3.0, 4.0)
    methods = list(coop_methods())
    rng = np.random.default_rng(args.seed)
    errs = {(L, m): [] for L in lengths for m in methods}
    rts = {(L, m): [] for L in lengths for m in methods}
    bound_lengths = (4.0,) if SMOKE else (2.0, 4.0)
    n_bound = 2 if SMOKE else min(trials, args.bound_trials)
    bounds: dict[float, list] = {L: [] for L in bound_lengths}
    truths: list = []
    start = time.perf_counter()
    for k in range(trials):
        trial = simulate_trial(rng, max(lengths))
        truths.append(trial["truth"][0])
        if k < n_bound:
            for L in bound_lengths:
                bounds[L].append(trial_bound(trial, L))
        for L in lengths:
            sols = solve_coop_window(window_from(trial, L), methods)
            for m in methods:
                errs[(L, m)].append(errors(sols[m], trial["truth"]))
                rts[(L, m)].append(sols[m].extra.get("runtime_us", np.nan))
    res = {"benchmark": "coop-paper", "seed": args.seed, "trials": trials, "smoke": SMOKE, "machine": machine(),
           "date": time.strftime("%Y-%m-%d", time.gmtime()), "seconds": time.perf_counter() - start,
           "command": f"python benchmarks/bench_coop_paper.py --trials {args.trials} --seed {args.seed}",
           "paper": PAPER, "lengths": [], "notes": []}
    for L in lengths:
        entry = {"length": L, "methods": {}}
        for m in methods:
            if L in bounds:
                nb = len(bounds[L])
                entry["methods"][m] = summarize(errs[(L, m)][:nb], bounds[L])
                entry["methods"][m]["bound_trials"] = nb
                full = summarize(errs[(L, m)])
                entry["methods"][m].update({k: v for k, v in full.items() if not k.startswith(("rmse", "crb"))})
            else:
                entry["methods"][m] = summarize(errs[(L, m)])
            entry["methods"][m]["median_runtime_us"] = float(np.nanmedian(rts[(L, m)]))
        if L in bounds:
            rel = [np.sqrt(np.trace(b[:3, :3])) / np.linalg.norm(t) for b, t in zip(bounds[L], truths, strict=False)]
            entry["crb_position_pct_median"] = 100 * float(np.median(rel))
        res["lengths"].append(entry)
        print(f"{L:g} s: " + "; ".join(f"{m} pos {fmt(entry['methods'][m]['position_pct'], 'mean')}% "
                                       f"ok {entry['methods'][m]['success_pct']:.0f}%" for m in methods), flush=True)
    write_results("coop_paper", res, markdown(res))


if __name__ == "__main__":
    main()
