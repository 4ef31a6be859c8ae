# ruff: noqa: E402  (BLAS threads are pinned before numpy is imported)
"""Why ``analytic`` is not 5x better than ``linear`` in rotation on coop-paper: the rotation error of each
method and of each half of the paper's closed form C, next to the Cramer-Rao bound of the same trials.

    /work/main/.venv/bin/python benchmarks/bench_coop_paper_rotation.py [--trials 60] [--seed 7]
    VIFUSE_BENCH_SMOKE=1 ... (seconds)

Trials: bench_coop_paper.simulate_trial (section V-A as written), windows of 2 and 4 s. Rows:

- ``C`` — solve_linear without outlier rejection: the paper's C (eqs. 7 + 9, unweighted, R projected).
- ``C, eq. 7 only`` — the same least squares without the synchronized-pair rows (IMU + camera 1).
- ``C, eq. 9 only`` — the 9 entries of R from the pairs alone (``R nu_j = -mu_j``), projected onto SO(3).
- ``separated`` (Procrustes on the pairs), ``analytic`` (A), ``ml``.
- CRB — sqrt(trace) of the rotation block of coop_crb (bearing + IMU noise), i.e. the RMS total
  rotation error an efficient estimator would reach (its median is about 0.9x that).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time

import numpy as np
from bench_coop_common import SMOKE, machine, write_results
from bench_coop_paper import simulate_trial, trial_bound, window_from

from vifuse_cli.geometry import project_to_so3, rotation_error_deg
from vifuse_cli.solvers.coop_analytic import solve_analytic
from vifuse_cli.solvers.coop_common import camera_rows
from vifuse_cli.solvers.coop_linear import closed_form_c, solve_linear
from vifuse_cli.solvers.coop_ml import solve_ml
from vifuse_cli.solvers.coop_separated import solve_separated
from vifuse_cli.solvers.problem import coop_state_at_reference

ROWS = ("C", "C, eq. 7 only", "C, eq. 9 only", "separated", "analytic", "ml", "CRB (RMS)")


def _rotation_errors(trial: dict, length: float) -> dict[str, float]:
    w = window_from(trial, length)
    r_true = trial["truth"][2]
    out = {}

    def err(rot):
        return float(rotation_error_deg(rot, r_true)) if rot is not None else float("nan")

    out["C"] = err(solve_linear(w, reject_outliers=False).rotation)
    rows1, rows2 = camera_rows(w)
    xi, eta, rot, _, _ = closed_form_c(rows1.direction, rows1.times, rows1.offset_rot, rows1.offset_fixed, None, None)
    out["C, eq. 7 only"] = err(coop_state_at_reference(w.reference, xi, eta, rot)[2])
    i, j = w.sync_pairs.T
    m = np.linalg.lstsq(rows2.direction[j], -rows1.direction[i], rcond=None)[0].T  # R nu = -mu, 9 free entries
    out["C, eq. 9 only"] = err(coop_state_at_reference(w.reference, xi, eta, project_to_so3(m))[2])
    out["separated"] = err(solve_separated(w).rotation)
    out["analytic"] = err(solve_analytic(w).rotation)
    out["ml"] = err(solve_ml(w).rotation)
    cov = trial_bound(trial, length)
    out["CRB (RMS)"] = float(np.degrees(np.sqrt(np.trace(cov[6:9, 6:9]))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=60)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    trials = 3 if SMOKE else args.trials
    lengths = (4.0,) if SMOKE else (2.0, 4.0)
    rng = np.random.default_rng(args.seed)
    mach = machine()
    start = time.process_time()
    per_length = {length: {k: [] for k in ROWS} for length in lengths}
    for _ in range(trials):
        trial = simulate_trial(rng, 4.0)
        for length in lengths:
            for k, v in _rotation_errors(trial, length).items():
                per_length[length][k].append(v)
    res = {"benchmark": "coop-paper-rotation", "seed": args.seed, "trials": trials, "smoke": SMOKE, "machine": mach,
           "command": f"python benchmarks/bench_coop_paper_rotation.py --trials {args.trials} --seed {args.seed}",
           "cpu_s": time.process_time() - start,
           "median_deg": {str(L): {k: float(np.nanmedian(v)) for k, v in d.items()} for L, d in per_length.items()},
           "mean_deg": {str(L): {k: float(np.nanmean(v)) for k, v in d.items()} for L, d in per_length.items()}}
    lines = ["# coop-paper: rotation error of each method next to the Cramer-Rao bound", "",
             f"Command: `{res['command']}`; {trials} trials (section V-A as written: 1 deg bearings, white "
             f"acceleration); load average {mach['load_avg'][0]:.1f}.", "",
             "Median (mean) rotation error in degrees over the same trials:", "",
             "| row | " + " | ".join(f"{L:g} s" for L in lengths) + " |", "|---|" + "---|" * len(lengths)]
    for k in ROWS:
        lines.append(f"| {k} | " + " | ".join(f"{res['median_deg'][str(L)][k]:.3g} ({res['mean_deg'][str(L)][k]:.3g})"
                                             for L in lengths) + " |")
    last = str(lengths[-1])
    med = res["median_deg"][last]
    lines += ["", f"Ratio linear / analytic (median, {lengths[-1]:g} s): {med['C'] / med['analytic']:.2f}; "
              f"linear / CRB: {med['C'] / med['CRB (RMS)']:.2f}; analytic / CRB: {med['analytic'] / med['CRB (RMS)']:.2f}.",
              "",
              "Reading: C is the paper's closed form as the issue specifies it (no weighting, no per-camera "
              "normalisation, lambda eliminated exactly: the same estimate as the dense Sigma_Lin least squares, "
              "tests/test_coop_linear.py). Its rotation comes from combining both halves: eq. 7 alone (IMU + "
              "camera 1) does not determine R at this noise level, eq. 9 alone with 9 free entries is poorly "
              "conditioned (the pair directions span little), together they land within about 2x of the "
              "Cramer-Rao bound. With C already that close to the bound, no estimator can be 5x better than C "
              "in rotation on this protocol; A reaches the bound. The paper's 10x (A 0.047 %, C 0.42 % "
              "quaternion error, i.e. about 0.054 and 0.48 deg) puts A about 10x *below* the bound computed here "
              "for the protocol as written, so the paper's simulation must differ from ours in a way the text "
              "does not say (more bearings, less noise, or stronger excitation); on coop-loops (3 s) the "
              "ratio is 17x (coop_loops.md)."]
    write_results("coop_paper_rotation", res, "\n".join(lines))


if __name__ == "__main__":
    main()
