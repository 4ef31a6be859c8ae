"""Scaling: `vifuse detect` and `vifuse solve` with 1 and 2 workers (issue 9).

Run: ``python benchmarks/bench_scaling.py [--duration 20]`` or ``pytest -m benchmark benchmarks/bench_scaling.py``
(``VIFUSE_BENCH_SMOKE=1``: a 4 s flight). Writes ``benchmarks/results/scaling[_smoke].{json,md}``.

A two-drone MCAP with frames (640x480 JPEG, 30 Hz) is simulated and ingested once (not timed); windows
are built once. Then, each in its own subprocess and alternating the worker counts (1, 2, 1, 2 ... so that
a change of machine load hits both alike), ``vifuse detect --workers W`` and
``vifuse solve --method all --workers W``; per run: wall time, CPU time of the process tree and the
1-minute load average. Speed-up = median wall(1) / median wall(2). On a machine whose load exceeds its
core count the wall-time speed-up is bounded by the CPU share other jobs leave us, so the CPU-time ratio
(pool overhead: CPU(2) / CPU(1), ideally 1) is recorded next to it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_end_to_end import RESULTS, _env, timed  # noqa: E402

SMOKE = os.environ.get("VIFUSE_BENCH_SMOKE") == "1"


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "vifuse_cli", *args]


def run_benchmark(duration: float, repeats: int, seed: int = 0) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="vifuse-scaling-") as tmp:
        rec, out = Path(tmp) / "rec", Path(tmp) / "out"
        for cmd in (_cli("simulate", "--out", str(rec), "--duration", str(duration), "--seed", str(seed)),
                    _cli("ingest", str(rec / "rig.yaml"), "--out", str(out))):
            p = subprocess.run(cmd, capture_output=True, text=True, env=_env())
            if p.returncode != 0:
                raise RuntimeError(p.stderr)
        runs: dict[str, dict[int, list[dict[str, Any]]]] = {"detect": {1: [], 2: []}, "solve": {1: [], 2: []}}
        for _ in range(repeats):
            for w in (1, 2):
                runs["detect"][w].append(timed(_cli("detect", str(out), "--workers", str(w))))
        p = subprocess.run(_cli("window", str(out), "--length", "3", "--stride", "0.5"), capture_output=True,
                           text=True, env=_env())
        if p.returncode != 0:
            raise RuntimeError(p.stderr)
        for _ in range(repeats):
            for w in (1, 2):
                runs["solve"][w].append(timed(_cli("solve", str(out), "--method", "all", "--workers", str(w))))
    res: dict[str, Any] = {"duration_s": duration, "repeats": repeats, "cores": os.cpu_count(), "stages": {}}
    for stage, by_w in runs.items():
        med = {w: {"wall_s": statistics.median(r["wall_s"] for r in rs),
                   "cpu_s": statistics.median(r["cpu_s"] for r in rs),
                   "load1": [round(r["load1_before"], 1) for r in rs]} for w, rs in by_w.items()}
        res["stages"][stage] = {
            "workers": {str(w): m for w, m in med.items()},
            "speedup_wall": med[1]["wall_s"] / med[2]["wall_s"],
            "cpu_ratio_2_over_1": med[2]["cpu_s"] / med[1]["cpu_s"],
            "runs": {str(w): [{k: v for k, v in r.items() if k not in ("stderr_tail", "stdout")} for r in rs]
                     for w, rs in by_w.items()},
        }
    return res


def write_results(res: dict[str, Any], smoke: bool) -> Path:
    RESULTS.mkdir(exist_ok=True)
    stem = "scaling_smoke" if smoke else "scaling"
    (RESULTS / f"{stem}.json").write_text(json.dumps(res, indent=2) + "\n")
    lines = [f"# Scaling, 1 vs 2 workers ({res['duration_s']:g} s two-drone flight with frames, "
             f"median of {res['repeats']}, {res['cores']} cores)", "",
             "| stage | workers | wall s | CPU s | load avg (1 min) per run |", "|---|---|---|---|---|"]
    for stage, d in res["stages"].items():
        for w, m in d["workers"].items():
            lines.append(f"| {stage} | {w} | {m['wall_s']:.1f} | {m['cpu_s']:.1f} | {m['load1']} |")
    lines.append("")
    for stage, d in res["stages"].items():
        lines.append(f"- {stage}: wall speed-up {d['speedup_wall']:.2f}x; CPU(2)/CPU(1) "
                     f"{d['cpu_ratio_2_over_1']:.2f} (pool overhead)")
    lines.append("- With a load average above the core count the wall speed-up is bounded by the CPU share "
                 "left by other jobs; read it together with the load column.")
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")
    return RESULTS / f"{stem}.md"


@pytest.mark.benchmark
def test_scaling_benchmark():
    res = run_benchmark(4.0 if SMOKE else 20.0, repeats=1 if SMOKE else 3)
    assert write_results(res, SMOKE).exists()
    assert all(d["speedup_wall"] > 0 for d in res["stages"].values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=4.0 if SMOKE else 20.0)
    ap.add_argument("--repeats", type=int, default=1 if SMOKE else 3)
    args = ap.parse_args()
    res = run_benchmark(args.duration, args.repeats)
    print(write_results(res, SMOKE or args.duration < 20).read_text())


if __name__ == "__main__":
    main()
