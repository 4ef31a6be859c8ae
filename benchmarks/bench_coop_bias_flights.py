"""Coop ml with and without accelerometer-bias unknowns on whole simulated flights (the window stage's biases).

    python benchmarks/bench_coop_bias_flights.py [--variants baseline,blur,...] [--workdir DIR] [--reuse]

For each robustness variant (benchmarks/bench_robustness.py: `vifuse simulate` + `vifuse run`), every coop
window the window stage marked ``ok`` is solved by ``coop_ml.solve_ml`` twice: ``accel_bias=False`` (each
drone's bias taken as what the window stage subtracted: on these flights ``accel=single``, the median of
the drone's own single-agent estimates) and ``accel_bias=True`` (residual biases estimated with the 0.3
m/s^2 prior). Errors against the evaluation's mocap truth (OUT/evaluation/windows.parquet): scale %,
velocity error % of |V|, rotation deg; medians per variant and over all windows. Results:
benchmarks/results/coop_bias_flights.md / .json (smoke: *_smoke, two variants).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_robustness as robust  # noqa: E402
import pytest  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_VARIANTS = "baseline,real-imu,real-vib-200,clock-offsets,dark,hue-orange,specular,blur"
SMOKE_VARIANTS = "baseline"
COMMAND = "python benchmarks/bench_coop_bias_flights.py"


def window_errors(out: Path) -> list[dict]:
    """Per ok coop window and bias mode: scale %, velocity error %, rotation deg against the mocap truth."""
    import pandas as pd

    from vifuse_cli.geometry import quat_to_matrix
    from vifuse_cli.solvers.coop_ml import solve_ml
    from vifuse_cli.window import read_windows

    truth = pd.read_parquet(out / "evaluation" / "windows.parquet")
    truth = truth[truth["solver"] == "coop"]
    rows = []
    for w in read_windows(out, "coop"):
        t = truth[(truth["window_id"] == w.window_id) & (truth["observer"] == w.observer)]
        if w.status != "ok" or t.empty:
            continue
        t = t.iloc[0]
        p_true = np.array([t.true_px, t.true_py, t.true_pz])
        v_true = np.array([t.true_vx, t.true_vy, t.true_vz])
        r_true = quat_to_matrix(np.array([t.true_qx, t.true_qy, t.true_qz, t.true_qw]))
        for estimate_bias in (False, True):
            sol = solve_ml(w, accel_bias=estimate_bias)
            if sol.position is None or sol.velocity is None or sol.rotation is None:
                continue
            cos = np.clip((np.trace(r_true.T @ sol.rotation) - 1.0) / 2.0, -1.0, 1.0)
            rows.append({
                "window_id": int(w.window_id), "observer": w.observer, "bias_unknowns": estimate_bias,
                "status": sol.status.split(":")[0],
                "bias_source": f"{w.diagnostics.get('bias_source_1')} / {w.diagnostics.get('bias_source_2')}",
                "scale_pct": float(100 * abs(np.linalg.norm(sol.position) / np.linalg.norm(p_true) - 1.0)),
                "velocity_pct": float(100 * np.linalg.norm(sol.velocity - v_true) / max(np.linalg.norm(v_true), 1e-9)),
                "rotation_deg": float(np.degrees(np.arccos(cos))),
            })
    return rows


def run(variants: str, work: Path, reuse: bool) -> dict:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    names = variants.split(",")
    by_name = {v.name: v for v in robust.VARIANTS}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise SystemExit(f"unknown variants: {', '.join(unknown)}")
    out: dict = {"command": COMMAND, "variants": {}}
    for name in names:
        robust.evaluate_variant(by_name[name], work, smoke=False, reuse=reuse)
        out["variants"][name] = window_errors(work / name / "out")
    out["load"] = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return out


def _medians(rows: list[dict], estimate_bias: bool) -> tuple[int, float, float, float]:
    sel = [r for r in rows if r["bias_unknowns"] is estimate_bias]
    if not sel:
        return 0, float("nan"), float("nan"), float("nan")
    return (len(sel), *(float(np.median([r[k] for r in sel])) for k in ("scale_pct", "velocity_pct", "rotation_deg")))


def markdown(res: dict) -> str:
    lines = ["# Coop ml: accelerometer-bias unknowns on whole flights", "", f"Command: `{res['command']}`", "",
             __doc__.split("\n\n")[1].replace("\n", " "), "", f"Load average at the end: {res['load']}.", "",
             "| variant | windows | bias sources (drone 1 / 2) | off: scale % | off: velocity % | off: rot deg "
             "| on: scale % | on: velocity % | on: rot deg |", "|---|---|---|---|---|---|---|---|---|"]
    everything: list[dict] = []
    for name, rows in res["variants"].items():
        everything += rows
        n, s0, v0, r0 = _medians(rows, False)
        _, s1, v1, r1 = _medians(rows, True)
        sources = ", ".join(sorted({r["bias_source"] for r in rows}))
        lines.append(f"| {name} | {n} | {sources} | {s0:.2f} | {v0:.2f} | {r0:.3f} | {s1:.2f} | {v1:.2f} | {r1:.3f} |")
    n, s0, v0, r0 = _medians(everything, False)
    _, s1, v1, r1 = _medians(everything, True)
    lines.append(f"| **all** | {n} | | {s0:.2f} | {v0:.2f} | {r0:.3f} | {s1:.2f} | {v1:.2f} | {r1:.3f} |")
    return "\n".join(lines) + "\n"


def write(res: dict, smoke: bool) -> None:
    stem = "coop_bias_flights_smoke" if smoke else "coop_bias_flights"
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{stem}.json").write_text(json.dumps(res, indent=1) + "\n", encoding="utf-8")
    (RESULTS / f"{stem}.md").write_text(markdown(res), encoding="utf-8")


@pytest.mark.benchmark
def test_bench_coop_bias_flights(tmp_path):
    if os.environ.get("VIFUSE_BENCH_SMOKE") != "1":
        pytest.skip("full run: python benchmarks/bench_coop_bias_flights.py")
    res = run(SMOKE_VARIANTS, tmp_path, reuse=False)
    write(res, smoke=True)
    assert all(res["variants"][v] for v in res["variants"]), "no coop window solved"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default=DEFAULT_VARIANTS)
    ap.add_argument("--workdir", type=Path, help="simulations and OUT folders (default: a temp dir)")
    ap.add_argument("--reuse", action="store_true", help="with --workdir: reuse variants already run there")
    args = ap.parse_args(argv)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="vifuse-coopbias-"))
    res = run(args.variants, work, args.reuse)
    write(res, smoke=False)
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
