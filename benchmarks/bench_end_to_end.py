"""`vifuse run` end to end vs cv2.imdecode alone on the same frames (issue 9, "Speed").

Run: ``python benchmarks/bench_end_to_end.py [--workers 2] [--duration 60] [--repeats 3] [--recording DIR]``
or ``pytest -m benchmark benchmarks/bench_end_to_end.py`` (``VIFUSE_BENCH_SMOKE=1``: a 4 s flight, one repeat).
Writes ``benchmarks/results/end_to_end[_smoke].{json,md}`` (other durations: ``end_to_end_<d>s``).

Protocol: ``vifuse simulate`` writes a two-drone MCAP (640x480 JPEG at 30 Hz, IMU 200 Hz; not timed;
``--recording DIR`` reuses one it wrote before with the same duration and seed). Then, ``--repeats`` times and
interleaved (so that a change of the machine's load hits all alike), each in a subprocess on a fresh OUT:

- the floor: every JPEG of ``OUT/frames.parquet`` decoded with ``cv2.imdecode`` in a pool of the same W worker
  processes (:func:`vifuse_cli.parallel.map_tasks`, one OpenCV thread each);
- ``vifuse run RIG --out OUT --workers W`` with the **default** configuration (pipelines/pipeline.toml: each
  solver's default method, no plots);
- the same with **every method** of each solver (no plots);
- the same with **every method and the plots** (pipelines/compare_methods.toml: what ``vifuse run`` did before
  the default changed, and what ``make demo`` runs);
- two start-up probes (after the floor): a process importing what the decode script imports, and one importing the
  CLI and every module of the run's stages and pool tasks. Their difference is the run's start-up beyond the
  floor's; with the decode (1.00) and the default solver's CPU it gives the lower bound the results state.

Per command: wall time, CPU time of the process tree (``RUSAGE_CHILDREN`` of a wrapper process, i.e. every reaped
descendant: pool workers and the pool's fork server included), peak RSS (the largest ``ru_maxrss`` of any reaped
descendant) and the 1-minute load average before and after. Ratios use the medians over the repeats. Per stage:
``OUT/.vifuse/stages.json``, median over the repeats (the stage's own process, its reaped children and the CPU
its pool tasks measured in the workers; ``pool start-up`` is the fork server's one-time imports and forks;
``outside the stages`` the rest of the run's CPU: interpreter start, imports, hashing, records).
Target: run / imdecode <= 1.5.

Bytecode: before timing, the package's modules are compiled to ``__pycache__`` (``compileall``, as ``pip install``
does for an installed package; not timed). Without it, a checkout run under ``PYTHONDONTWRITEBYTECODE=1`` (this
benchmark's machine sets it) compiles every vifuse module it imports again in every run: measured 0.35 s of CPU
per ``vifuse run``, a cost of the environment, not of the pipeline. ``--no-compile`` skips the step (to measure
that case, also remove ``vifuse_cli/**/__pycache__``: bytecode already there is used).

The machine this ran on is shared by other jobs: the 1-minute load average is recorded next to every
number. When the load exceeds the core count, wall times measure the other jobs as much as ours; the
CPU-time ratio (our process tree's user+sys seconds) is the meaningful comparison then, and the report
says which ratio it uses.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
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
    " 'sys_s': r.ru_stime, 'minflt': r.ru_minflt, 'maxrss_mib': r.ru_maxrss / 1024}))\n")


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
    return {"wall_s": wall, "cpu_s": usage["cpu_s"], "sys_s": usage.get("sys_s"), "minor_faults": usage.get("minflt"),
            "peak_rss_mib": usage["maxrss_mib"],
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


# Start-up: a process that only starts the interpreter and imports what it needs. For the floor: what the decode
# script imports; for ``vifuse run``: the CLI and every module its stages and their pool tasks import (the run
# imports each once, in its main process; the workers are forked with them). Their difference is what the run's
# start-up costs beyond the floor's, whatever the stages do (the lower bound in the results).
FLOOR_IMPORTS = "import cv2, numpy, pyarrow.parquet, vifuse_cli.parallel"
RUN_IMPORTS = r"""
import importlib
from pathlib import Path
import vifuse_cli.cli
from vifuse_cli.pipeline import RunContext, build_stages, load_config
ctx = RunContext(Path("rig.yaml"), Path("out"), load_config(None), 2)
for stage in build_stages(ctx):
    for name in (*stage.modules, *stage.worker_modules):
        importlib.import_module(name)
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


ALL_METHODS_TOML = '[solve]\ncoop_methods = "all"\nsingle_methods = "all"\n'
CONFIGS: dict[str, Path | str | None] = {
    "default": None,  # pipelines/pipeline.toml's defaults: each solver's default method, no plots
    "all methods": ALL_METHODS_TOML,  # every method, no plots (written to a temporary pipeline.toml)
    "all methods + plots": ROOT / "pipelines" / "compare_methods.toml",
}


def _config_label(config: Path | str | None) -> str:
    if config is None:
        return "defaults (pipelines/pipeline.toml)"
    if isinstance(config, str):
        return "[solve] coop_methods = single_methods = \"all\""
    return str(config.relative_to(ROOT))


def _stage_table(out: Path, total_cpu_s: float) -> dict[str, Any]:
    """Per stage wall and CPU from stages.json, the pool's start-up, and the rest of the run's CPU (interpreter
    start, imports before the first stage, hashing inputs and outputs, stage records)."""
    stages = json.loads((out / ".vifuse" / "stages.json").read_text())
    table = {k: {"wall_s": v.get("wall_s"), "cpu_s": v.get("cpu_s")} for k, v in stages.items()
             if not k.startswith("_")}
    if "_pool" in stages:
        table["pool start-up"] = {"wall_s": None, "cpu_s": stages["_pool"]["cpu_s"]}
    counted = sum(t["cpu_s"] or 0.0 for t in table.values())
    table["outside the stages"] = {"wall_s": None, "cpu_s": total_cpu_s - counted}
    return table


def _method_costs(out: Path) -> dict[str, Any]:
    """Per solver and method: windows and the median / total ``runtime_us`` in solutions.parquet (wall clock in the
    worker; coop ``ml`` includes the closed forms it starts from, shared with those methods' rows)."""
    import pyarrow.parquet as pq

    t = pq.read_table(out / "solutions.parquet", columns=["solver", "method", "runtime_us"]).to_pylist()
    acc: dict[str, list[float]] = {}
    for r in t:
        acc.setdefault(f"{r['solver']}/{r['method']}", []).append(float(r["runtime_us"] or 0.0))
    return {k: {"windows": len(v), "median_ms": statistics.median(v) / 1e3, "total_s": sum(v) / 1e6}
            for k, v in acc.items()}


def compile_package() -> bool:
    """Write the bytecode of every vifuse module (what an installed package has; module docstring). True when
    every module compiled."""
    import compileall

    return bool(compileall.compile_dir(str(ROOT / "vifuse_cli"), quiet=1))


def run_benchmark(duration: float, workers: int, seed: int = 0, recording: Path | None = None,
                  repeats: int = 3, configs: list[str] | None = None, bytecode: bool = True) -> dict[str, Any]:
    """``recording``: a folder ``vifuse simulate`` wrote with this duration and seed (reused, not timed);
    else one is simulated into a temporary folder. ``configs``: a subset of :data:`CONFIGS` (names; the floor
    runs with ``default``, which is therefore always included), default all. ``bytecode``: compile the package
    first (:func:`compile_package`)."""
    import pyarrow.parquet as pq

    compiled = compile_package() if bytecode else False
    chosen = {name: CONFIGS[name] for name in CONFIGS if configs is None or name in configs or name == "default"}

    with tempfile.TemporaryDirectory(prefix="vifuse-e2e-") as tmp:
        tmp_path = Path(tmp)
        rec = recording or tmp_path / "rec"
        sim_s = None if recording is not None else simulate(rec, duration, seed)
        script = tmp_path / "decode.py"
        script.write_text(DECODE_SCRIPT)
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name in chosen}
        decodes: list[dict[str, Any]] = []
        startups: dict[str, list[dict[str, Any]]] = {"floor": [], "run": []}
        n_frames = n_decoded = 0
        for rep in range(repeats):
            for c_index, (name, config) in enumerate(chosen.items()):
                out = tmp_path / f"out-{rep}-{c_index}"
                if isinstance(config, str):
                    (tmp_path / f"config-{c_index}.toml").write_text(config)
                    config = tmp_path / f"config-{c_index}.toml"
                cmd = [sys.executable, "-m", "vifuse_cli", "run", str(rec / "rig.yaml"), "--out", str(out),
                       "--workers", str(workers)] + (["--config", str(config)] if config else [])
                r = timed(cmd)
                r["stages"] = _stage_table(out, r["cpu_s"])
                if name == "all methods":
                    r["methods"] = _method_costs(out)
                runs[name].append(r)
                if name == "default":
                    d = timed([sys.executable, str(script), str(out), str(workers)])
                    decodes.append(d)
                    startups["floor"].append(timed([sys.executable, "-c", FLOOR_IMPORTS]))
                    startups["run"].append(timed([sys.executable, "-c", RUN_IMPORTS]))
                    n_frames = sum(pq.ParquetFile(p).metadata.num_rows for p in (out / "frames.parquet").rglob("*.parquet"))
                    n_decoded = int(d["stdout"].strip() or 0)
                if rep < repeats - 1 or name != "default":
                    shutil.rmtree(out, ignore_errors=True)
    dec_cpu = statistics.median(d["cpu_s"] for d in decodes)
    dec_wall = statistics.median(d["wall_s"] for d in decodes)
    configs = {}
    for name, rs in runs.items():
        cpu = statistics.median(r["cpu_s"] for r in rs)
        wall = statistics.median(r["wall_s"] for r in rs)
        typical = sorted(rs, key=lambda r: r["cpu_s"])[len(rs) // 2]
        stage_names = list(dict.fromkeys(k for r in rs for k in r["stages"]))
        stages = {}
        for st in stage_names:  # per stage, the median over the repeats
            cpus = [r["stages"][st]["cpu_s"] for r in rs if st in r["stages"] and r["stages"][st]["cpu_s"] is not None]
            walls = [r["stages"][st]["wall_s"] for r in rs if st in r["stages"] and r["stages"][st]["wall_s"] is not None]
            stages[st] = {"cpu_s": statistics.median(cpus) if cpus else None,
                          "wall_s": statistics.median(walls) if walls else None, "cpu_s_runs": cpus}
        configs[name] = {
            "config": _config_label(CONFIGS[name]),
            "cpu_s": cpu, "wall_s": wall, "ratio_cpu": cpu / dec_cpu, "ratio_wall": wall / dec_wall,
            "peak_rss_mib": max(r["peak_rss_mib"] for r in rs), "stages": stages,
            "methods": typical.get("methods"),
            "runs": [{k: v for k, v in r.items() if k not in ("stderr_tail", "stdout", "stages", "methods")}
                     for r in rs],
        }
    return {
        "duration_s": duration, "workers": workers, "seed": seed, "repeats": repeats, "frames": n_frames,
        "decoded": n_decoded, "simulate_wall_s": sim_s, "reused_recording": recording is not None,
        "imdecode": {"cpu_s": dec_cpu, "wall_s": dec_wall,
                     "runs": [{k: v for k, v in d.items() if k not in ("stderr_tail", "stdout")} for d in decodes]},
        "startup": {name: {"cpu_s": statistics.median(r["cpu_s"] for r in rs),
                           "wall_s": statistics.median(r["wall_s"] for r in rs),
                           "imports": FLOOR_IMPORTS if name == "floor" else "the CLI, every stage's modules and "
                                                                              "their pool tasks' (RUN_IMPORTS)"}
                    for name, rs in startups.items() if rs},
        "configs": configs, "cores": os.cpu_count(), "subset": len(chosen) < len(CONFIGS), "code": _git_head(),
        "bytecode_precompiled": compiled,
        "pythondontwritebytecode": bool(os.environ.get("PYTHONDONTWRITEBYTECODE")),
    }


def _git_head() -> str | None:
    """The commit the benchmark ran (``+dirty`` with uncommitted changes), None outside a git checkout."""
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+dirty" if dirty else "")


def write_results(res: dict[str, Any], smoke: bool) -> Path:
    RESULTS.mkdir(exist_ok=True)
    stem = "end_to_end_smoke" if smoke else ("end_to_end" if res["duration_s"] == 60 else
                                             f"end_to_end_{res['duration_s']:g}s")
    if res.get("subset"):  # a subset of the configurations never replaces the results of all of them
        stem += "_subset"
    (RESULTS / f"{stem}.json").write_text(json.dumps(res, indent=2) + "\n")
    loads = [r["load1_before"] for c in res["configs"].values() for r in c["runs"]]
    loads += [r["load1_before"] for r in res["imdecode"]["runs"]]
    overloaded = max(loads) > (res["cores"] or 1)
    used = "CPU" if overloaded else "wall"
    dec = res["imdecode"]
    n = max(res["frames"], 1)
    fmt_loads = lambda rs: ", ".join(f"{r['load1_before']:.1f}/{r['load1_after']:.1f}" for r in rs)  # noqa: E731
    lines = [
        f"# vifuse run end to end ({res['duration_s']:g} s two-drone flight, {res['frames']} JPEG frames "
        f"640x480, {res['workers']} workers, median of {res['repeats']})", "",
        "Command: `python benchmarks/bench_end_to_end.py --duration "
        f"{res['duration_s']:g} --workers {res['workers']} --repeats {res['repeats']}`"
        + (" (with `--recording`: a simulation of the same duration and seed reused)" if res["reused_recording"] else "")
        + (f"; code at {res['code']}" if res.get("code") else ""),
        "",
        ("The package's bytecode was compiled before timing (as installed; the module docstring says why)."
         if res.get("bytecode_precompiled") else
         "No bytecode was compiled before timing (`--no-compile`)" + ("; PYTHONDONTWRITEBYTECODE was set, so every "
                                                                     "run compiled the vifuse modules it imports."
                                                                     if res.get("pythondontwritebytecode") else ".")),
        "",
        "| what | wall s | CPU s | CPU / imdecode CPU | peak RSS MiB | load avg (1 min) before/after, per repeat |",
        "|---|---|---|---|---|---|",
        f"| cv2.imdecode of every frame, same workers (the floor) | {dec['wall_s']:.1f} | {dec['cpu_s']:.1f} | 1.00 | "
        f"{max(r['peak_rss_mib'] for r in dec['runs']):.0f} | {fmt_loads(dec['runs'])} |",
    ]
    for name, c in res["configs"].items():
        lines.append(f"| `vifuse run`, {name} (`{c['config']}`) | {c['wall_s']:.1f} | {c['cpu_s']:.1f} | "
                     f"**{c['ratio_cpu']:.2f}** | {c['peak_rss_mib']:.0f} | {fmt_loads(c['runs'])} |")
    med = lambda rs, k: statistics.median(r[k] for r in rs) if all(r.get(k) is not None for r in rs) else None  # noqa: E731
    kernel = [(name, med(c["runs"], "sys_s"), med(c["runs"], "minor_faults")) for name, c in
              [("imdecode floor", dec), *res["configs"].items()]]
    if all(s_ is not None for _, s_, _f in kernel):
        lines += ["", "Of the CPU, in the kernel (median sys s / minor page faults of the process tree): "
                  + "; ".join(f"{name} {s_:.2f} s / {f_ / 1e3:.0f}k" for name, s_, f_ in kernel) + "."]
    lines += ["", f"Judged on the **{used}** ratio"
              + (" (the load average exceeded the core count, so wall times mostly measure other jobs)." if overloaded
                 else "."), "", "| configuration | ratio CPU | ratio wall | target <= 1.5 |", "|---|---|---|---|"]
    for name, c in res["configs"].items():
        ratio = c["ratio_cpu"] if overloaded else c["ratio_wall"]
        lines.append(f"| {name} | {c['ratio_cpu']:.2f} | {c['ratio_wall']:.2f} | "
                     f"**{'PASS' if ratio <= 1.5 else 'FAIL'}** ({ratio:.2f}) |")
    lines += ["", f"Floor per frame: {1e3 * dec['cpu_s'] / n:.2f} ms of CPU (imdecode, incl. reading the row groups and the "
              "pool). cores: " + f"{res['cores']}" + (f"; simulate (not timed) {res['simulate_wall_s']:.0f} s wall"
                                                     if res["simulate_wall_s"] else ""), "",
              "Per stage (median over the repeats; CPU includes the stage's pool tasks), in units of the imdecode "
              "floor:", ""]
    names = list(res["configs"])
    lines += ["| stage | " + " | ".join(f"{n_} CPU s | {n_} / floor" for n_ in names) + " |",
              "|---|" + "---|---|" * len(names)]
    stage_names = list(dict.fromkeys(k for c in res["configs"].values() for k in c["stages"]))
    for st in stage_names:
        cells = []
        for name in names:
            t = res["configs"][name]["stages"].get(st)
            cells += ["-", "-"] if not t or t.get("cpu_s") is None else [f"{t['cpu_s']:.1f}", f"{t['cpu_s'] / dec['cpu_s']:.2f}"]
        lines.append(f"| {st} | " + " | ".join(cells) + " |")
    det = res["configs"]["default"]["stages"].get("detect")
    if det and det.get("cpu_s"):
        lines += ["", f"Detect per frame: {1e3 * det['cpu_s'] / n:.2f} ms of CPU vs imdecode alone "
                  f"{1e3 * dec['cpu_s'] / n:.2f} ms ({det['cpu_s'] / dec['cpu_s']:.2f}x): the stage decodes every frame, "
                  "so it cannot cost less than the floor; the rest is the per-frame detector."]
    lines += _lower_bound_lines(res)
    methods = next((c["methods"] for c in res["configs"].values() if c.get("methods")), None)
    if methods:
        lines += ["", "Solve cost per method (the all-methods run with the median CPU; `runtime_us` of solutions.parquet, "
                  "wall clock in the "
                  "worker; coop `ml` includes the closed forms it starts from, which its rows share with theirs):", "",
                  "| solver/method | windows | median ms | total s |", "|---|---|---|---|"]
        lines += [f"| {k} | {v['windows']} | {v['median_ms']:.1f} | {v['total_s']:.2f} |" for k, v in methods.items()]
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")
    return RESULTS / f"{stem}.md"


def _lower_bound_lines(res: dict[str, Any]) -> list[str]:
    """What the default run cannot cost less than, in floor units (CPU), from this run's measurements: every frame
    decoded once (1.00), the start-up beyond the floor's (a process importing what the run imports, minus one
    importing what the floor imports) and the default solver's measured CPU; everything else taken as free."""
    dec = res["imdecode"]["cpu_s"]
    start = res.get("startup") or {}
    default = res["configs"].get("default")
    if not default or "run" not in start or "floor" not in start or not dec:
        return []
    stages = {k: (v.get("cpu_s") or 0.0) / dec for k, v in default["stages"].items()}
    startup = max(start["run"]["cpu_s"] - start["floor"]["cpu_s"], 0.0) / dec
    solve = stages.get("solve", 0.0)
    bound = 1.0 + startup + solve
    rest = (stages.get("pool start-up", 0.0) + stages.get("outside the stages", 0.0)) - startup
    return ["", "Lower bound of the default run (CPU, floor units; from the numbers above): every frame decoded once "
            f"(1.00) + the start-up beyond the floor's ({startup:.2f}: interpreter and imports of the CLI, every stage "
            f"and pool task, {start['run']['cpu_s']:.2f} s, minus the floor's {start['floor']['cpu_s']:.2f} s, each "
            f"measured alone) + the default solver ({solve:.2f}) = **{bound:.2f}**, with ingest, the detector's own "
            "work, window, evaluate, the hashes and the pool free (the wall ratio approaches it only if all of that "
            f"ran on every core all the time). Measured {default['ratio_cpu']:.2f}; the gap: detector beyond the "
            f"decode {stages.get('detect', 0.0) - 1.0:.2f}, "
            f"ingest {stages.get('ingest', 0.0):.2f}, window {stages.get('window', 0.0):.2f}, evaluate "
            f"{stages.get('evaluate', 0.0):.2f}, pool start-up and outside the stages beyond the imports {rest:.2f}."]


@pytest.mark.benchmark
def test_end_to_end_benchmark():
    res = run_benchmark(4.0 if SMOKE else 60.0, workers=2, repeats=1 if SMOKE else 3)
    md = write_results(res, SMOKE)
    assert res["frames"] > 0 and res["decoded"] == res["frames"] and md.exists()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=4.0 if SMOKE else 60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=1 if SMOKE else 3)
    ap.add_argument("--recording", type=Path, default=None,
                    help="reuse this `vifuse simulate` output (same --duration and --seed) instead of simulating")
    ap.add_argument("--configs", default="",
                    help="comma-separated subset of: " + ", ".join(CONFIGS) + " (default all; 'default' always runs: "
                         "the floor is measured with it); a subset writes end_to_end*_subset.{md,json}")
    ap.add_argument("--no-compile", action="store_true",
                    help="do not compile the package's bytecode before timing (module docstring)")
    args = ap.parse_args()
    subset = [c.strip() for c in args.configs.split(",") if c.strip()] or None
    unknown = sorted(set(subset or []) - set(CONFIGS))
    if unknown:
        ap.error(f"--configs: unknown {', '.join(unknown)}; expected {', '.join(CONFIGS)}")
    res = run_benchmark(args.duration, args.workers, args.seed, args.recording, args.repeats, subset,
                        bytecode=not args.no_compile)
    print(write_results(res, SMOKE).read_text())


if __name__ == "__main__":
    main()
