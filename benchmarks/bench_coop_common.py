"""Shared pieces of the cooperative benchmarks: error metrics (BENCHMARKS.md definitions), stats, output."""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from vifuse_cli.geometry import matrix_to_quat, rotation_error_deg, so3_log  # noqa: E402
from vifuse_cli.io.store import write_json_atomic, write_text_atomic  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
SMOKE = os.environ.get("VIFUSE_BENCH_SMOKE", "") not in ("", "0")


def errors(sol, truth) -> dict | None:
    """BENCHMARKS.md errors of one solution against (P, V, R); None when not a success."""
    if sol.status != "ok" or sol.position is None or sol.rotation is None or sol.velocity is None:
        return None
    if not (np.all(np.isfinite(sol.position)) and np.all(np.isfinite(sol.velocity))):
        return None
    p, v, r = truth
    q_hat, q = matrix_to_quat(sol.rotation), matrix_to_quat(r)
    q_err = min(np.linalg.norm(q_hat - q), np.linalg.norm(q_hat + q))
    return {
        "scale_pct": 100 * abs(np.linalg.norm(sol.position) - np.linalg.norm(p)) / np.linalg.norm(p),
        "position_m": float(np.linalg.norm(sol.position - p)),
        "position_pct": 100 * float(np.linalg.norm(sol.position - p) / np.linalg.norm(p)),
        "speed_pct": 100 * float(np.linalg.norm(sol.velocity - v) / np.linalg.norm(v)),
        "rotation_deg": float(rotation_error_deg(sol.rotation, r)),
        "quaternion_pct": 100 * float(q_err),
        "err_vec": np.concatenate([sol.position - p, sol.velocity - v, so3_log(sol.rotation @ r.T)]).tolist(),
    }


METRICS = ("scale_pct", "position_pct", "position_m", "speed_pct", "rotation_deg", "quaternion_pct")


def summarize(errs: list[dict | None], crbs: list[np.ndarray] | None = None) -> dict:
    """median / mean / p90 of every metric over successes, success rate, RMSE vs CRB when given."""
    ok = [e for e in errs if e is not None]
    out: dict = {"trials": len(errs), "success_pct": 100.0 * len(ok) / max(len(errs), 1)}
    for m in METRICS:
        vals = np.array([e[m] for e in ok])
        out[m] = ({"median": float(np.median(vals)), "mean": float(np.mean(vals)), "p90": float(np.percentile(vals, 90))}
                  if len(vals) else None)
    if crbs is not None and ok:
        vecs = np.array([e["err_vec"] if e is not None else [np.nan] * 9 for e in errs])
        good = np.all(np.isfinite(vecs), axis=1)
        crb = np.array(crbs)[good]
        vecs = vecs[good]
        for name, sl in (("P", slice(0, 3)), ("V", slice(3, 6)), ("R", slice(6, 9))):
            rmse = float(np.sqrt(np.mean(np.sum(vecs[:, sl] ** 2, axis=1))))
            bound = float(np.sqrt(np.mean(np.trace(crb[:, sl, sl], axis1=1, axis2=2))))
            out[f"rmse_{name}"] = rmse
            out[f"crb_{name}"] = bound
            out[f"rmse_over_crb_{name}"] = rmse / bound
    return out


def machine() -> dict:
    return {"python": sys.version.split()[0], "numpy": np.__version__, "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "load_avg": os.getloadavg(), "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}


def write_results(name: str, payload: dict, markdown: str) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    suffix = "_smoke" if SMOKE else ""
    write_json_atomic(RESULTS / f"{name}{suffix}.json", payload)
    write_text_atomic(RESULTS / f"{name}{suffix}.md", markdown)
    print(f"wrote {RESULTS / (name + suffix)}.json/.md")


def fmt(stat: dict | None, key: str = "median", digits: int = 3) -> str:
    if stat is None:
        return "-"
    return f"{stat[key]:.{digits}g}"
