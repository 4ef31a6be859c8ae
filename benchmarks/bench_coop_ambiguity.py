# ruff: noqa: E402  (BLAS threads are pinned before numpy is imported)
"""False alarms and catches of the coop ml ambiguity check (solvers/coop_ambiguity.py) on the coop-loops protocol.

    /work/main/.venv/bin/python benchmarks/bench_coop_ambiguity.py [--trials 60] [--main-trials 40] [--seed 1]
    VIFUSE_BENCH_SMOKE=1 ... (2 trials per variant, results/coop_ambiguity_smoke.*)

Trials are bench_coop_loops.make_trial (random looping flights, 3 s windows, 1.11 mrad bearings on two symmetric
tags, EuRoC-like IMU noise). Per trial: ``solve_coop_window`` without the check, then the check on that ml answer
(``coop._check_ambiguity``), so both verdicts come from the same estimate. Variants: two synchronized cameras (the
issue's success target: the check does not apply there), one camera, one camera with unknown accelerometer biases
(0.05 m/s^2 per axis, ml's bias unknowns on). A "confident wrong" answer is an ``ok`` one with rotation error above
10 deg. CPU seconds of ml and of the check are per trial (process time), with the load average next to them, and
the check's CPU over ml's in the same trial (the load-independent number).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time

import numpy as np
from bench_coop_common import SMOKE, errors, machine, write_results
from bench_coop_loops import make_trial

from vifuse_cli.solvers.coop import _check_ambiguity, solve_coop_window

WRONG_DEG = 10.0
VARIANTS = {
    "3 s, two cameras (main)": (dict(length=3.0), None, ["linear", "analytic", "separated", "ml"]),
    "3 s, one camera": (dict(length=3.0, two_cameras=False), None, ["linear", "analytic", "ml"]),
    "3 s, one camera, unknown accel bias 0.05 m/s^2": (dict(length=3.0, two_cameras=False, accel_bias_std=0.05),
                                                      {"accel_bias": True}, ["linear", "analytic", "ml"]),
}


def run_variant(label: str, n: int, seed: int) -> dict:
    kw, ml_options, methods = VARIANTS[label]
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        window, truth, _ = make_trial(rng, **kw)
        start = time.process_time()
        sols = solve_coop_window(window, methods, ml_options=ml_options, check_ambiguity=False)
        ml_cpu = time.process_time() - start
        ml = sols["ml"]
        before = ml.status
        err = errors(ml, truth) or {}
        start = time.process_time()
        _check_ambiguity(window, ml, {m: s for m, s in sols.items() if m != "ml"}, ml_options)
        restarted = "restarted_from" in ml.extra
        err_after = (errors(ml, truth) or {}) if restarted else err
        rows.append({"before": before, "after": ml.status, "rotation_deg": err.get("rotation_deg"),
                     "rotation_deg_after": err_after.get("rotation_deg"), "restarted": restarted,
                     "ml_cpu_s": ml_cpu, "check_cpu_s": time.process_time() - start,
                     "applies": "ambiguity" in ml.extra})
    ok_before = [r for r in rows if r["before"] == "ok"]
    ok_after = [r for r in rows if r["after"] == "ok"]
    flagged = [r for r in rows if r["after"].startswith("ambiguous")]
    wrong = [r for r in ok_before if (r["rotation_deg"] or 0.0) > WRONG_DEG]
    checked = [r for r in ok_before if r["applies"]]
    out = {"label": label, "trials": n, "seed": seed,
           "ok_pct_without": 100.0 * len(ok_before) / n, "ok_pct_with": 100.0 * len(ok_after) / n,
           "flagged": len(flagged), "confident_wrong_without": len(wrong),
           "confident_wrong_flagged": sum(r["after"] != "ok" or float(r["rotation_deg_after"] or 0.0) <= WRONG_DEG
                                          for r in wrong),
           "flagged_rotation_deg": sorted(round(float(r["rotation_deg"]), 2) for r in flagged),
           "max_rotation_deg_left_ok": max((float(r["rotation_deg_after"]) for r in ok_after), default=None),
           "restarted_ok": sum(r["restarted"] for r in rows),
           "restarted_rotation_deg": sorted(round(float(r["rotation_deg_after"]), 2) for r in rows if r["restarted"]),
           "flagged_not_wrong": sum(float(r["rotation_deg"] or 0.0) <= WRONG_DEG for r in flagged),
           "median_ml_cpu_s": float(np.median([r["ml_cpu_s"] for r in rows])),
           "median_check_cpu_s": float(np.median([r["check_cpu_s"] for r in checked])) if checked else 0.0,
           "median_check_to_ml": (float(np.median([r["check_cpu_s"] / r["ml_cpu_s"] for r in checked]))
                                  if checked else 0.0),
           "load": ", ".join(f"{x:.1f}" for x in os.getloadavg())}
    print(f"{label}: ok {out['ok_pct_without']:.1f} % -> {out['ok_pct_with']:.1f} %, flagged {out['flagged']}, "
          f"confident wrong {out['confident_wrong_without']} (flagged {out['confident_wrong_flagged']})", flush=True)
    return out


def markdown(res: dict) -> str:
    lines = ["# coop ml ambiguity check: false alarms and catches (coop-loops protocol)", "",
             f"Command: `{res['command']}`; machine: {res['machine']['processor']}, {res['machine']['cpus']} cores "
             f"shared; {res['date']}. A confident wrong answer: ml `ok` with rotation error > {WRONG_DEG:g} deg.", "",
             "| variant | trials | ml ok % without / with check | flagged (of them within 10 deg) | "
             "restarted to ok (rotation deg after) | confident wrong (caught) | rotation deg of flagged | "
             "largest rotation error left ok (deg) | CPU s ml / check (median) | check / ml CPU (median) | load |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for v in res["variants"]:
        left = "-" if v["max_rotation_deg_left_ok"] is None else f"{v['max_rotation_deg_left_ok']:.3g}"
        lines.append(f"| {v['label']} | {v['trials']} | {v['ok_pct_without']:.1f} / {v['ok_pct_with']:.1f} | "
                     f"{v['flagged']} ({v['flagged_not_wrong']}) | {v['restarted_ok']} "
                     f"({', '.join(f'{x:.3g}' for x in v['restarted_rotation_deg']) or '-'}) | "
                     f"{v['confident_wrong_without']} ({v['confident_wrong_flagged']}) | "
                     f"{', '.join(f'{x:.3g}' for x in v['flagged_rotation_deg']) or '-'} | {left} | "
                     f"{v['median_ml_cpu_s']:.3g} / {v['median_check_cpu_s']:.3g} | {v['median_check_to_ml']:.3g} | "
                     f"{v['load']} |")
    lines += ["", "The check applies only to windows without two synchronized pairs (one camera, unsynchronized "
              "cameras); on the main variant it does not run. Restarted: the check found a minimum that fits better "
              "than ml's by more than its limit, ml was solved again from it and the new answer passed the check "
              "(it replaces the first); caught: a confident wrong answer that ended flagged or restarted to within "
              f"{WRONG_DEG:g} deg.", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=60, help="one-camera variants")
    ap.add_argument("--main-trials", type=int, default=40, help="two-camera variant")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    n_one, n_main = (2, 2) if SMOKE else (args.trials, args.main_trials)
    res = {"benchmark": "coop-ambiguity", "smoke": SMOKE, "machine": machine(),
           "date": time.strftime("%Y-%m-%d", time.gmtime()),
           "command": f"python benchmarks/bench_coop_ambiguity.py --trials {args.trials} "
                      f"--main-trials {args.main_trials} --seed {args.seed}", "variants": []}
    for label in VARIANTS:
        res["variants"].append(run_variant(label, n_main if "two cameras" in label else n_one,
                                           args.seed + (1 if "two cameras" in label else 0)))
    write_results("coop_ambiguity", res, markdown(res))


if __name__ == "__main__":
    main()
