"""`vifuse run` end to end vs cv2.imdecode alone on the same frames (issue 9, "Speed").

Run: ``python benchmarks/bench_end_to_end.py [--workers 2] [--duration 60]`` or
``pytest -m benchmark benchmarks/bench_end_to_end.py`` (``VIFUSE_BENCH_SMOKE=1``: a 4 s flight).
Writes ``benchmarks/results/end_to_end[_smoke].{json,md}``.

Protocol: ``vifuse simulate`` writes a two-drone MCAP (640x480 JPEG at 30 Hz, IMU 200 Hz; not timed);
then ``vifuse run RIG --out OUT --workers W`` in a subprocess (wall time, CPU time of the process tree from
``RUSAGE_CHILDREN``, peak RSS = the largest ``ru_maxrss`` of any reaped descendant); then the baseline:
every JPEG of ``OUT/frames.parquet`` decoded with ``cv2.imdecode`` in a pool of the same W worker processes
(one OpenCV thread each), same measurements. Target: run / imdecode <= 1.5.

The machine this ran on is shared by other jobs: the 1-minute load average is recorded next to every
number. When the load exceeds the core count, wall times measure the other jobs as much as ours; the
CPU-time ratio (our process tree's user+sys seconds) is the meaningful comparison then, and the report
says which ratio it uses.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RESULTS = Path(__file__).resolve().parent / "results"
SMOKE = os.environ.get("VIFUSE_BENCH_SMOKE") == "1"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


WRAPPER = (
    "import json, resource, subprocess, sys\n"
    "p = subprocess.run(sys.argv[2:])\n"
    "r = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
    "open(sys.argv[1], 'w').write(json.dumps({'rc': p.returncode, 'cpu_s': r.ru_utime + r.ru_stime,"
    " 'maxrss_mib': r.ru_maxrss / 1024}))\n")


def timed(cmd: list[str]) -> dict[str, Any]:
    """Run ``cmd`` under a fresh wrapper process, so its RUSAGE_CHILDREN is this command's tree only:
    wall, CPU (user+sys of every reaped descendant), the largest ru_maxrss of any descendant (MiB),
    and the 1-minute load average before and after."""
    load0 = os.getloadavg()[0]
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as fh:
        usage_path = fh.name
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", WRAPPER, usage_path, *cmd], capture_output=True, text=True,
                          env=_env())
    wall = time.perf_counter() - t0
    usage = json.loads(Path(usage_path).read_text())
    os.unlink(usage_path)
    if usage["rc"] != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({usage['rc']}):\n{proc.stderr[-3000:]}")
    return {"wall_s": wall, "cpu_s": usage["cpu_s"], "peak_rss_mib": usage["maxrss_mib"],
            "load1_before": load0, "load1_after": os.getloadavg()[0], "stderr_tail": proc.stderr[-800:],
            "stdout": proc.stdout[-200:]}


DECODE_SCRIPT = r"""
import sys, time, resource
import pyarrow.parquet as pq
from vifuse_cli.parallel import ExecutorConfig, map_tasks

def decode_row_group(task):
    import cv2, numpy as np
    path, rg = task
    cv2.setNumThreads(1)
    t = pq.ParquetFile(path).read_row_group(rg, columns=["data"])
    n = 0
    for b in t.column("data").to_pylist():
        img = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
        n += img is not None
    return n

if __name__ == "__main__":
    out, workers = sys.argv[1], int(sys.argv[2])
    from pathlib import Path
    tasks = [(str(p), rg) for p in sorted(Path(out, "frames.parquet").rglob("*.parquet"))
             for rg in range(pq.ParquetFile(p).num_row_groups)]
    n = sum(map_tasks(decode_row_group, tasks, ExecutorConfig("process" if workers > 1 else "serial", workers)))
    print(n)
"""


def simulate(rec: Path, duration: float, seed: int) -> float:
    """``vifuse simulate`` the benchmark's recording into ``rec``; returns its wall seconds."""
    t0 = time.perf_counter()
    sim = subprocess.run([sys.executable, "-m", "vifuse_cli", "simulate", "--out", str(rec), "--duration",
                          str(duration), "--seed", str(seed), "--camera-rate", "30", "--imu-rate", "200"],
                         capture_output=True, text=True, env=_env())
    if sim.returncode != 0:
        raise RuntimeError(sim.stderr)
    return time.perf_counter() - t0


def run_benchmark(duration: float, workers: int, seed: int = 0, recording: Path | None = None) -> dict[str, Any]:
    """``recording``: a folder ``vifuse simulate`` wrote with this duration and seed (reused, not timed);
    else one is simulated into a temporary folder."""
    with tempfile.TemporaryDirectory(prefix="vifuse-e2e-") as tmp:
        tmp_path = Path(tmp)
        rec, out = (recording or tmp_path / "rec"), tmp_path / "out"
        sim_s = None if recording is not None else simulate(rec, duration, seed)
        run = timed([sys.executable, "-m", "vifuse_cli", "run", str(rec / "rig.yaml"), "--out", str(out),
                     "--workers", str(workers)])
        script = tmp_path / "decode.py"
        script.write_text(DECODE_SCRIPT)
        decode = timed([sys.executable, str(script), str(out), str(workers)])
        import pyarrow.parquet as pq

        n_frames = sum(pq.ParquetFile(p).metadata.num_rows for p in (out / "frames.parquet").rglob("*.parquet"))
        n_decoded = int(decode["stdout"].strip() or 0)
        stages = json.loads((out / ".vifuse" / "stages.json").read_text())
    return {
        "duration_s": duration, "workers": workers, "seed": seed, "frames": n_frames, "decoded": n_decoded,
        "simulate_wall_s": sim_s, "run": run, "imdecode": decode,
        "peak_rss_mib": run["peak_rss_mib"],
        "ratio_wall": run["wall_s"] / decode["wall_s"], "ratio_cpu": run["cpu_s"] / decode["cpu_s"],
        "stage_order": [k for k in stages if not k.startswith("_")],
        "stages": {k: {"wall_s": v.get("wall_s"), "cpu_s": v.get("cpu_s")} for k, v in stages.items()
                   if not k.startswith("_")},
        "cores": os.cpu_count(),
    }


def write_results(res: dict[str, Any], smoke: bool) -> Path:
    RESULTS.mkdir(exist_ok=True)
    stem = "end_to_end_smoke" if smoke else ("end_to_end" if res["duration_s"] == 60 else
                                             f"end_to_end_{res['duration_s']:g}s")
    (RESULTS / f"{stem}.json").write_text(json.dumps(res, indent=2) + "\n")
    overloaded = max(res["run"]["load1_before"], res["imdecode"]["load1_before"]) > (res["cores"] or 1)
    used = "CPU" if overloaded else "wall"
    ratio = res["ratio_cpu"] if overloaded else res["ratio_wall"]
    lines = [
        f"# vifuse run end to end ({res['duration_s']:g} s two-drone flight, {res['frames']} JPEG frames "
        f"640x480, {res['workers']} workers)", "",
        "| what | wall s | CPU s | load avg (1 min) before / after |", "|---|---|---|---|",
        f"| `vifuse run` | {res['run']['wall_s']:.1f} | {res['run']['cpu_s']:.1f} | "
        f"{res['run']['load1_before']:.1f} / {res['run']['load1_after']:.1f} |",
        f"| cv2.imdecode of every frame, same workers | {res['imdecode']['wall_s']:.1f} | "
        f"{res['imdecode']['cpu_s']:.1f} | {res['imdecode']['load1_before']:.1f} / "
        f"{res['imdecode']['load1_after']:.1f} |", "",
        f"- ratio run / imdecode: wall {res['ratio_wall']:.2f}, CPU {res['ratio_cpu']:.2f} "
        f"(target <= 1.5; judged on the **{used}** ratio"
        + (": the load average exceeded the core count, so wall times mostly measure other jobs)" if overloaded
           else ")"),
        f"- **{'PASS' if ratio <= 1.5 else 'FAIL'}** ({ratio:.2f})",
        f"- peak RSS of a `vifuse run` process (ru_maxrss of reaped children): {res['peak_rss_mib']:.0f} MiB",
        f"- cores: {res['cores']}; simulate (not timed against the target) {res['simulate_wall_s']:.0f} s wall",
        "", "Per stage (from OUT/.vifuse/stages.json; CPU includes the stage's pool workers), in units of the "
        "imdecode floor:", "", "| stage | wall s | CPU s | CPU / imdecode CPU |", "|---|---|---|---|",
    ]
    for name, t in res.get("stages", {}).items():
        if t.get("wall_s") is None:
            continue
        lines.append(f"| {name} | {t['wall_s']:.1f} | {t['cpu_s']:.1f} | {t['cpu_s'] / res['imdecode']['cpu_s']:.2f} |")
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")
    return RESULTS / f"{stem}.md"


@pytest.mark.benchmark
def test_end_to_end_benchmark():
    res = run_benchmark(4.0 if SMOKE else 60.0, workers=2)
    md = write_results(res, SMOKE)
    assert res["frames"] > 0 and res["decoded"] == res["frames"] and md.exists()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=4.0 if SMOKE else 60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    res = run_benchmark(args.duration, args.workers, args.seed)
    print(write_results(res, SMOKE).read_text())


if __name__ == "__main__":
    main()
