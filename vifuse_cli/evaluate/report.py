"""summary.json, report.md, the console table and TUM trajectory files from the per-window table."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd

from vifuse_cli.evaluate.evaluation import ERRORS, EVALUATED_STATUSES, status_code
from vifuse_cli.evaluate.metrics import summary_stats

SUMMARY_VERSION = 1
PRIMARY = {"coop": "scale_pct", "single": "speed_pct"}
LABELS = {
    "scale_pct": "scale %", "position_m": "position m", "position_pct": "position %", "speed_pct": "speed %",
    "velocity_mps": "velocity m/s", "rotation_deg": "rotation deg", "roll_deg": "roll deg",
    "pitch_deg": "pitch deg", "gravity_deg": "gravity deg", "distance_pct": "distance %",
}
# windows.parquet diagnostics shown first in the worst-window tables (Properties 1, 2 and 8 of the papers)
PREFERRED_WINDOW_DIAGNOSTICS = ("window_n_bearings_1", "window_n_bearings_2", "window_rel_accel_mean_lower",
                                "window_accel_1_mean", "window_bearing_spread_1_deg")
SOLVER_TITLES = {"coop": "Cooperative (B1 observes B2): relative P, V, R in B1",
                 "single": "Single agent: V, gravity, roll/pitch, feature distances in B"}


def _error_values(rows: pd.DataFrame, key: str) -> np.ndarray:
    """Values entering the statistics; distance % is taken per feature (every matched feature of every window)."""
    if key == "distance_pct":
        vals = [v for lst in rows["distance_pct_per_feature"] if lst is not None for v in lst]
        return np.asarray(vals, dtype=float)
    return rows[key].to_numpy(dtype=float)


def build_summary(table: pd.DataFrame, dataset: Path, truth: dict, notes: list[str],
                  files: dict[str, str]) -> dict:
    """summary.json: per solver and method the counts and {median, mean, rmse, p90, max} of each error."""
    solvers: dict[str, dict] = {}
    for solver in sorted(table["solver"].unique()):
        methods: dict[str, dict] = {}
        sub = table[table["solver"] == solver]
        for method in sorted(sub["method"].unique()):
            rows = sub[sub["method"] == method]
            codes = rows["status"].map(status_code)
            ok = rows[codes == "ok"]
            windows = int(len(rows))
            entry = {
                "windows": windows,
                "solved": int(rows["solved"].sum()),
                "no_truth": int((~rows["has_truth"]).sum()),
                "unsolved": int((codes == "unsolved").sum()),
                "evaluated": int(len(ok)),
                "success_rate": float(rows["solved"].sum() / windows) if windows else None,
                "errors": {k: summary_stats(_error_values(ok, k)) for k in ERRORS.get(solver, ())},
            }
            methods[method] = entry
        solvers[solver] = methods
    return {
        "vifuse_evaluation": SUMMARY_VERSION,
        "dataset": str(dataset),
        "truth": truth,
        "solvers": solvers,
        "notes": notes,
        "files": files,
    }


def _fmt(x: float | None, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    ax = abs(x)
    if ax >= 1000:
        return f"{x:.0f}"
    if ax >= 100:
        return f"{x:.1f}"
    if ax >= 1 or ax == 0:
        return f"{x:.{digits - 1}f}" if ax < 10 else f"{x:.{max(digits - 2, 0)}f}"
    return f"{x:.{digits}g}"


def console_table(summary: dict) -> str:
    """Plain-text table (medians, with p90 in the Markdown report) that reads at a glance."""
    lines: list[str] = []
    for solver, methods in summary["solvers"].items():
        keys = [k for k in ERRORS.get(solver, ()) if k != "velocity_mps"]
        head = ["method", "windows", "solved", "no truth"] + [f"{LABELS[k]} (med)" for k in keys]
        body = []
        for method, e in methods.items():
            body.append([method, str(e["windows"]), str(e["solved"]), str(e["no_truth"])]
                        + [_fmt(e["errors"][k]["median"]) for k in keys])
        widths = [max(len(h), *(len(r[j]) for r in body)) for j, h in enumerate(head)]
        lines.append(f"{solver}: {SOLVER_TITLES.get(solver, solver)}")
        for r in [head, *body]:
            cells = [c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(r, widths, strict=True))]
            lines.append("  " + "  ".join(cells))
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" if i == 0 else "---:" for i in range(len(head))) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def markdown_report(table: pd.DataFrame, summary: dict, t0_s: float, plots: list[str], plot_note: str | None,
                    n_worst: int = 5) -> str:
    """report.md: comparison table per solver (median / p90), worst windows with diagnostics, truth gaps."""
    md = [f"# vifuse evaluation: {summary['dataset']}", ""]
    truth = summary["truth"]
    md += ["Ground truth from motion capture (body poses T_W_B = T_W_M inv(T_B_M)):", ""]
    md += [f"- {k}: {v}" for k, v in truth.items() if not isinstance(v, dict)]
    md += [""]
    mocap = truth.get("mocap") or {}
    if mocap:
        md += ["Motion capture per agent (noise per sample and axis: position = RMS residual of the local fits, "
               "rotation = difference-based estimate; smoothed = the rotation fit's window and its predicted "
               "1-sigma, medians):", ""]
        md += _md_table(["agent", "samples", "outliers dropped", "rate Hz", "gaps > max", "longest gap ms",
                         "position noise mm", "rotation noise deg", "smoothing window ms", "smoothed rotation 1-sigma deg"],
                        [[a, str(q["samples"]), str(q.get("outliers_dropped", 0)), _fmt(q["rate_hz"]),
                          str(q["gaps_over_max"]), _fmt(q["longest_gap_ms"]),
                          _fmt(q["position_noise_mm"]), _fmt(q["rotation_noise_deg"]),
                          _fmt(q.get("rotation_window_ms_median")), _fmt(q.get("rotation_sigma_deg_median"))]
                         for a, q in mocap.items()])
        md += [""]
    unc = truth.get("uncertainty") or {}
    if unc.get("coop_position_mm_median") is not None:
        md += [f"Truth uncertainty (predicted 1-sigma per axis, median): relative position "
               f"{_fmt(unc['coop_position_mm_median'])} mm (|P| times the orientation error of B1), relative rotation "
               f"{_fmt(unc['coop_rotation_deg_median'])} deg. Smaller errors are not resolved by this mocap.", ""]
    for solver, methods in summary["solvers"].items():
        keys = list(ERRORS.get(solver, ()))
        md += [f"## {SOLVER_TITLES.get(solver, solver)}", "", "Median / 90th percentile over evaluated windows.", ""]
        head = ["method", "windows", "solved", "no truth", "evaluated"] + [LABELS[k] for k in keys]
        rows = []
        for method, e in methods.items():
            rows.append([f"`{method}`", str(e["windows"]), str(e["solved"]), str(e["no_truth"]), str(e["evaluated"])]
                        + [f"{_fmt(e['errors'][k]['median'])} / {_fmt(e['errors'][k]['p90'])}" for k in keys])
        md += _md_table(head, rows) + [""]
        statuses = []
        for method in methods:
            codes = Counter(table.loc[(table["solver"] == solver) & (table["method"] == method),
                                      "solution_status"].map(status_code))
            statuses.append(f"`{method}` " + ", ".join(f"{n} {c or 'missing'}" for c, n in sorted(codes.items())))
        md += ["Solver statuses: " + "; ".join(statuses) + f". Evaluated: {', '.join(EVALUATED_STATUSES)} "
               "(`model_error`: a closed form's residual explained by its own approximation).", ""]
        # worst windows by the primary error
        primary = PRIMARY.get(solver, keys[0] if keys else None)
        sub = table[(table["solver"] == solver) & (table["status"].map(status_code) == "ok")]
        if primary and len(sub):
            worst = sub.sort_values(primary, ascending=False).head(n_worst)
            diag = ["accel_mps2", "accel_rms_mps2", "residual_rms_rad", "condition_number"]
            window_cols = [c for c in table.columns if c.startswith("window_") and c not in ("window_id", "window_status")]
            preferred = [c for c in PREFERRED_WINDOW_DIAGNOSTICS if c in window_cols]
            diag += (preferred or window_cols)[:4]
            head = (["method", "window", "t_ref s", LABELS[primary]] + [LABELS[k] for k in keys if k != primary][:3]
                    + [c.removeprefix("window_") for c in diag])
            rows = []
            for _, r in worst.iterrows():
                rows.append([f"`{r['method']}`", str(r["window_id"]), f"{r['t_ref_ns'] * 1e-9 - t0_s:.2f}",
                             _fmt(r[primary])] + [_fmt(r[k]) for k in keys if k != primary][:3]
                            + [_fmt(r[c]) if c in r else "-" for c in diag])
            md += [f"### Worst {len(rows)} windows by {LABELS[primary]}", ""]
            md += ["accel = |relative inertial acceleration| at t_ref (coop) or |a| (single), from mocap; "
                   "rms over the window; residual = RMS bearing residual (rad).", ""]
            md += _md_table(head, rows) + [""]
    missing = table[~table["has_truth"]]
    if len(missing):
        md += ["## Windows without truth", ""]
        counts = Counter(_reason_kind(r) for r in missing["reason"])
        md += _md_table(["reason", "rows"], [[k, str(v)] for k, v in counts.most_common(10)]) + [""]
    unsolved = table[table["status"].map(status_code) == "unsolved"]
    if len(unsolved):
        md += ["## Unsolved windows (solver status)", ""]
        keys = list(zip(unsolved["method"], (status_code(r) or str(r) for r in unsolved["reason"]), strict=True))
        counts = Counter(keys)
        example = dict(zip(keys, unsolved["reason"], strict=True))
        md += _md_table(["method", "status", "rows", "example"],
                        [[f"`{m}`", f"`{s}`", str(v), str(example[(m, s)]).replace("|", "/")]
                         for (m, s), v in counts.most_common(10)]) + [""]
    if summary["notes"] or plot_note:
        md += ["## Notes", ""] + [f"- {n}" for n in summary["notes"]] + ([f"- {plot_note}"] if plot_note else []) + [""]
    if plots:
        md += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    md += ["## Files", ""] + [f"- `{k}`: {v}" for k, v in summary["files"].items()] + [""]
    return "\n".join(md)


def _reason_kind(reason: object) -> str:
    """Group reasons by their text without the numbers (e.g. every 'mocap gap of N ms' together)."""
    import re

    s = str(reason)
    return re.sub(r"(?<![A-Za-z_\d.])[-+]?\d+(\.\d+)?([eE][-+]?\d+)?", "N", s)


def write_tum(table: pd.DataFrame, folder: Path) -> list[str]:
    """TUM files (``timestamp tx ty tz qx qy qz qw``, seconds) of estimated and true relative poses of B2 in B1.

    One estimate file per coop method and ordered pair (its solved rows; a method without any is
    skipped: evo cannot read an empty file) and one truth file per pair (every row with truth), so
    ``evo_ape tum tum/truth_<pair>.tum tum/coop_<method>_<pair>.tum`` runs unchanged. Lines are
    ``t tx ty tz qx qy qz qw``: t = t_ref in seconds with all nine decimals of the int64 ns stamp,
    P in m, the unit quaternion of R = R_B1_B2 in TUM's (and our) order x y z w.
    """
    coop = table[table["solver"] == "coop"]
    written: list[str] = []
    if coop.empty:
        return written
    folder.mkdir(parents=True, exist_ok=True)
    for (obs, tgt), pair in coop.groupby(["observer", "target"], sort=True):
        tag = f"{obs}-{tgt}"
        truth = pair[pair["has_truth"]].drop_duplicates("t_ref_ns").sort_values("t_ref_ns")
        cols = ["true_px", "true_py", "true_pz", "true_qx", "true_qy", "true_qz", "true_qw"]
        name = f"truth_{tag}.tum"
        _write_tum_file(folder / name, truth["t_ref_ns"].to_numpy(), truth[cols].to_numpy(dtype=float))
        written.append(name)
        for method, rows in pair.groupby("method", sort=True):
            ok = rows[rows["solved"]].drop_duplicates("t_ref_ns").sort_values("t_ref_ns")
            if ok.empty:
                continue
            name = f"coop_{method}_{tag}.tum"
            _write_tum_file(folder / name, ok["t_ref_ns"].to_numpy(), ok[["est_px", "est_py", "est_pz", "est_qx",
                                                                            "est_qy", "est_qz", "est_qw"]].to_numpy(dtype=float))
            written.append(name)
    return written


def _write_tum_file(path: Path, t_ns: np.ndarray, pose: np.ndarray) -> None:
    lines = []
    for t, row in zip(t_ns, pose, strict=True):
        q = row[3:7] / np.linalg.norm(row[3:7])
        sec, ns = divmod(abs(int(t)), 1_000_000_000)
        lines.append(f"{'-' if int(t) < 0 else ''}{sec}.{ns:09d} "
                     + " ".join(f"{x:.9f}" for x in (*row[:3], *q)))
    path.write_text("\n".join(lines) + ("\n" if lines else ""), encoding="utf-8")
