"""single-paper benchmark (BENCHMARKS.md): Martinelli, T-RO 2012, section VIII-A, the paper's Fig. 8.

Errors vs n_obs for N_f = 1, 2, mu_a = 0, 0.3 and four IMU noise settings, 100 trials per point, for the
paper's closed form (unweighted pseudo-inverse), our depth-weighted closed form and the |chi| = g constrained
solution; plus the accelerometer-bias variant. Writes benchmarks/results/single_paper.{json,md,png}.

    python benchmarks/bench_single_paper.py [--seed 0] [--trials 100]     (VIFUSE_BENCH_SMOKE=1: seconds)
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
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vifuse_cli.geometry import roll_pitch_from_gravity  # noqa: E402
from vifuse_cli.solvers.single_agent import bias_method, closed_form, constrained  # noqa: E402
from vifuse_cli.solvers.single_simulation import paper_trial  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
NOISE = [(0.3, 0.01), (1.0, 0.03), (3.0, 0.1), (10.0, 0.3)]  # (sigma_gyro deg/s, sigma_acc m/s^2) per sample
METHODS = {
    "closed-form (paper, unweighted)": lambda w: closed_form(w, reweight=0),
    "closed-form": closed_form,
    "constrained": constrained,
}
METRICS = ("distance_pct", "speed_pct", "roll_deg", "pitch_deg")


def errors(sol, trial) -> dict[str, float] | None:
    if sol.velocity is None:  # a status without an estimate (observability, degenerate configuration)
        return None
    d_true = np.linalg.norm(trial.features_b, axis=1)
    d_hat = np.linalg.norm(sol.features, axis=1)
    r, p = roll_pitch_from_gravity(sol.gravity)
    r0, p0 = roll_pitch_from_gravity(trial.gravity_b)
    wrap = lambda a: abs((a + np.pi) % (2 * np.pi) - np.pi)
    out = {
        "distance_pct": float(np.nanmedian(100 * np.abs(d_hat - d_true) / d_true)),
        "speed_pct": float(100 * np.linalg.norm(sol.velocity - trial.velocity_b) / np.linalg.norm(trial.velocity_b)),
        "roll_deg": float(np.degrees(wrap(r - r0))),
        "pitch_deg": float(np.degrees(wrap(p - p0))),
    }
    if sol.accel_bias is not None:
        out["bias_err"] = float(np.linalg.norm(sol.accel_bias - trial.accel_bias))
    return out


def summarize(values: list[dict | None], keys) -> dict:
    ok = [v for v in values if v is not None]
    out = {"success_rate": len(ok) / max(len(values), 1), "n": len(values)}
    for k in keys:
        arr = np.array([v[k] for v in ok if k in v and np.isfinite(v[k])])
        out[k] = ({"median": float(np.median(arr)), "mean": float(np.mean(arr)), "p90": float(np.percentile(arr, 90))}
                  if len(arr) else None)
    return out


def run(seed: int, trials: int, smoke: bool) -> dict:
    rng = np.random.default_rng(seed)
    n_obs_max = 6 if smoke else 10
    noise = NOISE[:2] if smoke else NOISE
    points = []
    t0 = time.perf_counter()
    for nf in (1, 2):
        for mu_a in (0.0, 0.3):
            for sg, sa in noise:
                for n_obs in range(4 if nf == 1 else 3, n_obs_max + 1):
                    per = {m: [] for m in METHODS}
                    ambiguous = {m: 0 for m in METHODS}
                    for _ in range(trials):
                        trial = paper_trial(rng, nf, n_obs, mu_a, sg, sa)
                        for name, fn in METHODS.items():
                            sol = fn(trial.window)
                            ambiguous[name] += sol.status.startswith("ambiguous")
                            per[name].append(errors(sol, trial))
                    for name in METHODS:
                        s = summarize(per[name], METRICS)
                        s["ambiguous_rate"] = ambiguous[name] / trials
                        points.append({"n_features": nf, "mu_a": mu_a, "sigma_gyro_deg": sg, "sigma_acc": sa,
                                       "n_obs": n_obs, "method": name, **s})
    # bias variant: 2 features, mu_a = 0.3, noise (1 deg/s, 0.03), bias 0.1 m/s^2 per axis, rotation as a walk
    bias_points = []
    for n_obs in range(4, n_obs_max + 1):
        for prior in (0.1, None):
            vals = []
            for _ in range(trials):
                trial = paper_trial(rng, 2, n_obs, 0.3, 1.0, 0.03, accel_bias=rng.normal(0, 0.1, 3), rate_walk=True)
                vals.append(errors(bias_method(trial.window, bias_prior_sigma=prior), trial))
            bias_points.append({"n_obs": n_obs, "bias_prior_sigma": prior,
                                **summarize(vals, METRICS + ("bias_err",))})
    return {"points": points, "bias_points": bias_points, "seconds": time.perf_counter() - t0}


def trends(points: list[dict]) -> list[str]:
    """The paper's claims checked point by point on the medians of the constrained and closed-form solutions."""
    lines = []
    key = lambda p: (p["n_features"], p["mu_a"], p["sigma_gyro_deg"], p["method"])
    groups: dict = {}
    for p in points:
        groups.setdefault(key(p), []).append(p)
    for method in METHODS:
        falls, total = 0, 0
        for (_nf, _mu, _sg, m), ps in groups.items():
            if m != method:
                continue
            ps = sorted(ps, key=lambda p: p["n_obs"])
            for metric in METRICS:
                first, last = ps[0][metric], ps[-1][metric]
                if first and last:
                    total += 1
                    falls += last["median"] < first["median"]
        lines.append(f"- errors fall with n_obs ({method}): {falls}/{total} (setting, metric) series end lower than "
                     f"they start -> {'holds' if falls >= 0.8 * total else 'does not hold everywhere'}")
    for method in METHODS:
        better_scale = worse_rp = better_speed = total = 0
        for p in points:
            if p["method"] != method or p["mu_a"] != 0.3:
                continue
            q = next((x for x in points if x["method"] == method and x["mu_a"] == 0.0 and x["n_obs"] == p["n_obs"]
                      and x["n_features"] == p["n_features"] and x["sigma_gyro_deg"] == p["sigma_gyro_deg"]), None)
            if q is None or not all(p[k] and q[k] for k in METRICS):
                continue
            total += 1
            better_scale += p["distance_pct"]["median"] < q["distance_pct"]["median"]
            better_speed += p["speed_pct"]["median"] < q["speed_pct"]["median"]
            worse_rp += (p["roll_deg"]["median"] + p["pitch_deg"]["median"]) > (q["roll_deg"]["median"]
                                                                                 + q["pitch_deg"]["median"])
        lines.append(f"- mu_a = 0.3 vs 0 ({method}), over {total} points: better scale {better_scale}, better speed "
                     f"{better_speed}, worse roll+pitch {worse_rp}")
    return lines


def fmt(x, k="median"):
    return "-" if not x else f"{x[k]:.2f}"


def markdown(res: dict, args) -> str:
    out = ["# single-paper (Martinelli T-RO 2012, section VIII-A, Fig. 8)", "",
           f"seed {args.seed}, {args.trials} trials per point, smoke={args.smoke}, {res['seconds']:.0f} s on "
           f"{platform.processor() or platform.machine()} ({os.cpu_count()} cores, shared).",
           "Protocol: 100 Hz IMU, world acceleration N(mu_a, 1) per axis per step, body rate N(0, 1 deg/s) per axis "
           "per step (white, as written), v0 = [0.3, 0.3, 0.3] m/s, camera every 0.3 s, 1 deg bearing noise, features "
           "uniform in a 5 m box, state at the window start. IMU noise per sample added to the samples, preintegrated "
           "exactly (ZOH). Medians (mean in the JSON); distance = per-feature |F| error, median over features.", "",
           "## Trends (the paper: errors fall with n_obs; higher mu_a gives better scale and speed, worse roll/pitch)",
           ""]
    out += trends(res["points"])
    for nf in (1, 2):
        for mu in (0.0, 0.3):
            out += ["", f"## N_f = {nf}, mu_a = {mu}", "",
                    "| noise (gyro deg/s, acc m/s^2) | method | n_obs | distance % | speed % | roll deg | pitch deg "
                    "| ok | ambiguous |",
                    "|---|---|---|---|---|---|---|---|---|"]
            for p in res["points"]:
                if p["n_features"] != nf or p["mu_a"] != mu:
                    continue
                out.append(f"| ({p['sigma_gyro_deg']}, {p['sigma_acc']}) | {p['method']} | {p['n_obs']} | "
                           f"{fmt(p['distance_pct'])} | {fmt(p['speed_pct'])} | {fmt(p['roll_deg'])} | "
                           f"{fmt(p['pitch_deg'])} | {p['success_rate']:.2f} | {p['ambiguous_rate']:.2f} |")
    out += ["", "## Accelerometer-bias variant (N_f = 2, mu_a = 0.3, noise (1, 0.03), bias N(0, 0.1^2) per axis, "
            "body rate as a random walk of N(0, 1 deg/s) steps so the body turns; method `bias`, |chi| = g)", "",
            "| n_obs | bias prior sigma | distance % | speed % | roll deg | pitch deg | |b_a error| m/s^2 | ok |",
            "|---|---|---|---|---|---|---|---|"]
    for p in res["bias_points"]:
        out.append(f"| {p['n_obs']} | {p['bias_prior_sigma']} | {fmt(p['distance_pct'])} | {fmt(p['speed_pct'])} | "
                   f"{fmt(p['roll_deg'])} | {fmt(p['pitch_deg'])} | {fmt(p['bias_err'])} | {p['success_rate']:.2f} |")
    return "\n".join(out) + "\n"


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 4, figsize=(16, 13), sharex=True)
    colors = plt.cm.viridis(np.linspace(0, 0.9, len(NOISE)))
    for col, (nf, mu) in enumerate([(1, 0.0), (1, 0.3), (2, 0.0), (2, 0.3)]):
        for row, metric in enumerate(METRICS):
            ax = axes[row, col]
            for ci, (sg, sa) in enumerate(NOISE):
                for method, style in (("closed-form (paper, unweighted)", "--"), ("constrained", "-")):
                    ps = sorted([p for p in res["points"] if p["n_features"] == nf and p["mu_a"] == mu
                                 and p["sigma_gyro_deg"] == sg and p["method"] == method and p[metric]],
                                key=lambda p: p["n_obs"])
                    if ps:
                        ax.plot([p["n_obs"] for p in ps], [p[metric]["median"] for p in ps], style, color=colors[ci],
                                label=f"({sg}, {sa}) {'paper CF' if style == '--' else 'constrained'}")
            ax.set_yscale("log")
            if row == 0:
                ax.set_title(f"N_f = {nf}, mu_a = {mu}")
            if col == 0:
                ax.set_ylabel(metric)
            if row == 3:
                ax.set_xlabel("n_obs")
    axes[0, 0].legend(fontsize=6)
    fig.suptitle("single-paper: median errors vs n_obs (Martinelli 2012 Fig. 8 protocol)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=100)
    args = ap.parse_args()
    args.smoke = os.environ.get("VIFUSE_BENCH_SMOKE") == "1"
    if args.smoke:
        args.trials = min(args.trials, 4)
    res = run(args.seed, args.trials, args.smoke)
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = "single_paper_smoke" if args.smoke else "single_paper"
    (RESULTS / f"{stem}.json").write_text(json.dumps({"seed": args.seed, "trials": args.trials, **res}, indent=1))
    (RESULTS / f"{stem}.md").write_text(markdown(res, args))
    plot(res, RESULTS / f"{stem}.png")
    print((RESULTS / f"{stem}.md").read_text()[:3000])


if __name__ == "__main__":
    main()
