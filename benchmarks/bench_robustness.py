"""Robustness of the whole pipeline on data it was not tuned on: real-like IMUs, vibration, jitter,
other topic names and formats, degenerate flights, rendering variants.

For each variant: ``vifuse simulate`` a short flight with the variant's options, then
``vifuse run RIG --out OUT`` (the real pipeline: ingest, detect, window, solve, evaluate), and check

- no traceback and the exit code the README documents (0 here: every variant is valid data);
- degenerate windows carry a failing status with the reason (``no_excitation`` ...) and no solver
  returns a confident scale for them (a solution ``ok`` in a window whose flight segment is degenerate
  is counted as ``confident_degenerate``);
- accuracy against mocap from ``OUT/evaluation/summary.json``: coop ``ml`` median scale error and
  rotation error, single ``ml`` median speed error and distance error.

Writes benchmarks/results/robustness.{json,md}; ``VIFUSE_BENCH_SMOKE=1``: one variant (real IMU +
vibration), 4 s, no frames (bearings from the simulator), ~20 s of CPU, written to robustness_smoke.{json,md}.
``pytest -m benchmark benchmarks/bench_robustness.py`` asserts that no variant crashed (exit code 0, no
traceback); the accuracy and degenerate-window verdicts are in the tables.

    python benchmarks/bench_robustness.py [--jobs 2] [--only NAME,NAME] [--workdir DIR] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "benchmarks" / "results"
COMMAND = "python benchmarks/bench_robustness.py --jobs 2"

# common options of every full-mode variant: 6 s flights (degenerate ones 8 s), cameras at 20 Hz,
# four landmarks for the single-agent windows, 1.5 s on the ground
COMMON = ["--agents", "2", "--camera-rate", "20", "--landmarks", "4", "--static", "1.5"]
REAL = ["--imu-profile", "real"]
VIB = REAL + ["--vibration", "3"]


@dataclass
class Variant:
    name: str
    group: str
    args: list[str]
    what: str
    duration: float = 6.0
    degenerate_after_s: float | None = None  # windows starting after this (s from the flight start) are degenerate
    expect_no_coop: bool = False  # the drones cannot see each other: every coop window must fail
    degenerate_single_agents: list[str] = field(default_factory=list)  # their single windows are degenerate
    seed: int = 1
    run_args: list[str] = field(default_factory=list)
    window_config: dict = field(default_factory=dict)  # [window] keys of a pipeline.toml passed with --config


VARIANTS = [
    Variant("baseline", "reference", [], "default simulator (EuRoC-like noise, small biases)"),
    Variant("real-imu", "imu", REAL, "ADIS16448-like: turn-on biases 0.1-0.3 m/s^2, 0.01-0.03 rad/s"),
    Variant("real-vib-200", "imu", VIB, "real IMU + 3 m/s^2 propeller vibration, 200 Hz"),
    Variant("real-vib-100", "imu", VIB + ["--imu-rate", "100"], "same at 100 Hz (harmonics alias)"),
    Variant("real-vib-1000", "imu", VIB + ["--imu-rate", "1000"], "same at 1000 Hz"),
    Variant("vib-idle", "imu", VIB + ["--vibration-idle", "0.5"], "motors idling on the ground (static segment shakes)"),
    Variant("jitter-3ms", "imu", REAL + ["--imu-jitter", "0.003"], "IMU stamps +-3 ms jitter (out of order)"),
    Variant("no-static", "imu", REAL + ["--static", "0"], "real biases, no static segment before take-off"),
    Variant("no-static-mocap", "imu", REAL + ["--static", "0"], "no static segment, `--gyro-bias mocap` (pipeline.toml)",
            window_config={"gyro_bias": "mocap"}),
    Variant("clock-offsets", "imu", VIB + ["--clock-offsets", "0.0373,-0.0129"],
            "per-agent clocks (+37.3 / -12.9 ms) with real IMU + vibration"),
    Variant("mavros-topics", "rig", ["--topic-style", "mavros"], "other topic names (mavros / RealSense / VRPN)"),
    Variant("asl", "rig", ["--format", "asl"], "EuRoC/ASL folders (PNG frames)"),
    Variant("hover", "degenerate", ["--scenario", "hover"], "constant-velocity drift after take-off",
            duration=8.0, degenerate_after_s=3.6),
    Variant("hover-real", "degenerate", ["--scenario", "hover"] + VIB,
            "constant-velocity drift with a real IMU + vibration (biases look like acceleration)", duration=8.0,
            degenerate_after_s=3.6),
    Variant("line-real", "degenerate", ["--scenario", "line"] + VIB, "straight line, real IMU + vibration",
            duration=8.0, degenerate_after_s=3.6),
    Variant("spin", "degenerate", ["--scenario", "spin"], "pure rotation in place", duration=8.0,
            degenerate_after_s=3.6),
    Variant("parked", "degenerate", ["--parked", "1"], "bravo stays on the ground, alpha flies loops",
            degenerate_single_agents=["bravo"]),
    Variant("far", "degenerate", ["--separation", "40"], "drones 40 m apart: tags below a pixel",
            expect_no_coop=True),
    Variant("dark", "render", ["--brightness", "0.4"], "dark room (gain 0.4)"),
    Variant("bright", "render", ["--brightness", "1.8"], "over-exposed (gain 1.8, clipping)"),
    Variant("hue-orange", "render", ["--tag-hue", "20"], "tag hue +20 deg (orange)"),
    Variant("hue-magenta", "render", ["--tag-hue", "-25"], "tag hue -25 deg (magenta)"),
    Variant("specular", "render", ["--specular", "0.35", "--brightness", "1.3"], "saturated highlight on the tags"),
    Variant("blur", "render", ["--blur", "0.02"], "20 ms exposure motion blur"),
    Variant("noisy-jpeg30", "render", ["--image-noise", "8", "--jpeg-quality", "30"],
            "sensor noise 8 DN and JPEG quality 30"),
    Variant("fisheye", "render", ["--distortion", "equidistant", "--focal", "300"], "fisheye (equidistant, f = 300 px, 130 deg)"),
]

SMOKE_VARIANTS = [
    Variant("real-vib-200", "imu", VIB + ["--no-frames", "--bearings", "--landmarks", "4"],
            "real IMU + vibration, simulator bearings", duration=4.0),
]


def _python() -> str:
    return sys.executable


def _median(summary: dict, solver: str, method: str, metric: str) -> float | None:
    try:
        return summary["solvers"][solver][method]["errors"][metric]["median"]
    except (KeyError, TypeError):
        return None


def _read(out: Path, name: str, columns: list[str]):
    import pandas as pd

    path = out / f"{name}.parquet"
    if not path.exists():
        return None
    return pd.read_parquet(path, columns=columns)


def _run_variant(v: Variant, work: Path, smoke: bool) -> dict:
    """Simulate and run one variant; what happened goes to ``work/NAME/run.json`` (reused by ``--reuse``)."""
    sim, out = work / v.name / "sim", work / v.name / "out"
    shutil.rmtree(work / v.name, ignore_errors=True)
    (work / v.name).mkdir(parents=True)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    common = [] if smoke else COMMON
    sim_cmd = [_python(), "-m", "vifuse_cli", "simulate", "--out", str(sim), "--duration", str(v.duration),
               "--seed", str(v.seed), *common, *v.args]
    t0 = time.perf_counter()
    p = subprocess.run(sim_cmd, capture_output=True, text=True, env=env, cwd=REPO)
    info: dict = {"simulate_rc": p.returncode, "simulate_stderr_tail": p.stderr.strip()[-400:]}
    if p.returncode == 0:
        extra = list(v.run_args)
        if v.window_config:
            toml = work / v.name / "pipeline.toml"
            toml.write_text("[window]\n" + "".join(f'{k} = "{val}"\n' for k, val in v.window_config.items()),
                            encoding="utf-8")
            extra += ["--config", str(toml)]
        run_cmd = [_python(), "-m", "vifuse_cli", "run", str(sim / "rig.yaml"), "--out", str(out), *extra]
        p = subprocess.run(run_cmd, capture_output=True, text=True, env=env, cwd=REPO)
        (work / v.name / "run.stderr").write_text(p.stderr, encoding="utf-8")
        info.update(run_rc=p.returncode, traceback="Traceback" in p.stderr,
                    run_stderr_last=([ln for ln in p.stderr.strip().splitlines() if ln.strip()][-1:] or [""])[0][:300])
    info["wall_s"] = time.perf_counter() - t0
    (work / v.name / "run.json").write_text(json.dumps(info), encoding="utf-8")
    return info


def evaluate_variant(v: Variant, work: Path, smoke: bool, reuse: bool = False) -> dict:
    sim, out = work / v.name / "sim", work / v.name / "out"
    saved = work / v.name / "run.json"
    info = json.loads(saved.read_text()) if reuse and saved.exists() else _run_variant(v, work, smoke)
    res: dict = {"name": v.name, "group": v.group, "what": v.what, "simulate_args": v.args,
                 "duration_s": v.duration, **{k: info[k] for k in ("simulate_rc", "wall_s")}}
    if v.window_config:
        res["config_note"] = " + run `[window] " + ", ".join(f"{k} = {val}" for k, val in v.window_config.items()) + "`"
    if info["simulate_rc"] != 0:
        res.update(verdict="FAIL", problems=[f"simulate exited {info['simulate_rc']}: {info['simulate_stderr_tail']}"])
        return res
    res.update(run_rc=info["run_rc"], traceback=info["traceback"])
    problems: list[str] = []
    if info["run_rc"] != 0:
        problems.append(f"run exited {info['run_rc']}: {info['run_stderr_last']}")
    if res["traceback"]:
        problems.append("traceback on stderr")
    summary_path = out / "evaluation" / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    res.update(coop_ml_scale_pct=_median(summary, "coop", "ml", "scale_pct"),
               coop_ml_rotation_deg=_median(summary, "coop", "ml", "rotation_deg"),
               coop_ml_speed_pct=_median(summary, "coop", "ml", "speed_pct"),
               single_ml_speed_pct=_median(summary, "single", "ml", "speed_pct"),
               single_ml_distance_pct=_median(summary, "single", "ml", "distance_pct"),
               single_ml_roll_deg=_median(summary, "single", "ml", "roll_deg"))
    windows = _read(out, "windows", ["mode", "window_id", "status", "status_detail", "t_start_ns"])
    sols = _read(out, "solutions", ["solver", "method", "window_id", "observer", "status"])
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    agents = (manifest.get("window") or {}).get("agents") or {}
    res["bias_source"] = {a: f"gyro {d['bias']['gyro_source']}, accel {d['bias']['accel_source']}"
                          for a, d in agents.items()}
    coop_bias = _read(out, "windows", ["mode", "observer", "target", "bias_source_1", "bias_source_2"])
    if coop_bias is not None and (coop_bias["mode"] == "coop").any():
        row = coop_bias[coop_bias["mode"] == "coop"].iloc[0]
        res["bias_source_coop"] = {row["observer"]: row["bias_source_1"], row["target"]: row["bias_source_2"]}
    sim_doc = json.loads((sim / "simulation.json").read_text())
    truth_bias = {a["name"]: a["initial_gyro_bias"] for a in sim_doc["agents"]}
    res["gyro_bias_error"] = {}
    for a, d in agents.items():
        est = d["bias"]["gyro_bias"]
        res["gyro_bias_error"][a] = max(abs(e - t) for e, t in zip(est, truth_bias[a], strict=True))
    if windows is not None:
        res["window_status"] = {m: dict(Counter(windows[windows["mode"] == m]["status"])) for m in ("coop", "single")}
        res["window_reasons"] = sorted({f"{r.mode}/{r.status}: {r.status_detail}" for r in windows.itertuples()
                                        if r.status != "ok"})[:6]
        t_epoch = sim_doc["epoch_ns"]
        if v.degenerate_after_s is not None:
            degenerate = windows[(windows["t_start_ns"] - t_epoch) * 1e-9 >= v.degenerate_after_s]
            ok_deg = degenerate[degenerate["status"] == "ok"]
            res["degenerate_windows"] = len(degenerate)
            res["degenerate_windows_ok_status"] = len(ok_deg)
            if len(ok_deg):
                problems.append(f"{len(ok_deg)} of {len(degenerate)} degenerate windows have status ok")
            if sols is not None:
                ids = {(m, i) for m, i in zip(degenerate["mode"], degenerate["window_id"], strict=True)}
                mask = np.array([(s, i) in ids for s, i in zip(sols["solver"], sols["window_id"], strict=True)],
                                dtype=bool)
                confident = sols[mask & (sols["status"] == "ok").to_numpy()]
                res["confident_degenerate"] = int(len(confident))
                if len(confident):
                    problems.append(f"{len(confident)} solutions 'ok' in degenerate windows "
                                    f"({', '.join(sorted(set(confident['solver'] + '/' + confident['method'])))})")
        if v.degenerate_single_agents and sols is not None:
            single = windows[(windows["mode"] == "single")]
            # single windows of a parked drone: constant (zero) velocity, Property 8: no scale
            sw = sols[(sols["solver"] == "single") & sols["observer"].isin(v.degenerate_single_agents)]
            ok_sw = sw[sw["status"] == "ok"]
            res["parked_single_solutions_ok"] = int(len(ok_sw))
            res["parked_single_windows"] = int(len(single)) // 2
            if len(ok_sw):
                problems.append(f"{len(ok_sw)} single-agent solutions 'ok' for the parked drone "
                                f"({', '.join(sorted(set(ok_sw['method'])))})")
        if v.expect_no_coop:
            coop_ok = windows[(windows["mode"] == "coop") & (windows["status"] == "ok")]
            if len(coop_ok):
                problems.append(f"{len(coop_ok)} coop windows ok although the drones cannot see each other")
    res["problems"] = problems
    res["verdict"] = "FAIL" if problems else "pass"
    return res


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def markdown(results: list[dict], smoke: bool, load: str, command: str = COMMAND) -> str:
    lines = [
        "# Robustness: the whole pipeline on variants it was not tuned on",
        "",
        f"Command: `{command}`" + (" (smoke: `VIFUSE_BENCH_SMOKE=1`)" if smoke else ""),
        "",
        "Each variant: `vifuse simulate` (seed 1, 6 s flights, degenerate ones 8 s; the options below"
        + (f", plus `{' '.join(COMMON)}`" if not smoke else "") + "), then `vifuse run RIG --out OUT` with the defaults "
        "(3 s windows, 1 s stride). Errors are medians over the windows from `OUT/evaluation/summary.json` "
        "(coop `ml`: scale %, rotation deg; single `ml`: speed %, distance %). `gyro bias err` is the largest "
        "per-axis error of the gyro bias the window stage subtracted (rad/s, over both drones). "
        f"Load average when measured: {load}.",
        "",
        "| variant | options | rc | coop ml scale % | coop ml rot deg | coop ml speed % | single ml speed % "
        "| single ml dist % | gyro bias err | coop windows | single windows | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        ws = r.get("window_status", {})

        def counts(mode: str, ws: dict = ws) -> str:
            return ", ".join(f"{k} {v}" for k, v in sorted(ws.get(mode, {}).items())) or "-"

        gbe = max(r.get("gyro_bias_error", {}).values(), default=None)
        lines.append(
            f"| {r['name']} | `{' '.join(r['simulate_args']) or '(default)'}`{r.get('config_note', '')} "
            f"| {r.get('run_rc', r['simulate_rc'])} "
            f"| {_fmt(r.get('coop_ml_scale_pct'))} | {_fmt(r.get('coop_ml_rotation_deg'), 3)} "
            f"| {_fmt(r.get('coop_ml_speed_pct'))} | {_fmt(r.get('single_ml_speed_pct'))} "
            f"| {_fmt(r.get('single_ml_distance_pct'))} | {_fmt(gbe, 4)} "
            f"| {counts('coop')} | {counts('single')} | {r['verdict']} |")
    lines += ["", "## Problems and reasons per variant", ""]
    for r in results:
        lines.append(f"- **{r['name']}** ({r['what']}): " + ("; ".join(r["problems"]) if r["problems"] else "no problem")
                     + (f". Bias (single windows): {r['bias_source']}" if r.get("bias_source") else "")
                     + (f"; coop windows: {r['bias_source_coop']}" if r.get("bias_source_coop") else "")
                     + (f". Failing-window reasons: {' | '.join(r['window_reasons'])}" if r.get("window_reasons") else ""))
    return "\n".join(lines) + "\n"


@pytest.mark.benchmark
def test_bench_robustness(tmp_path):
    results = run_all(work=tmp_path)
    crashed = [r["name"] for r in results if r.get("run_rc", r["simulate_rc"]) != 0 or r.get("traceback")]
    assert not crashed, f"variants that crashed: {crashed}"


def run_all(work: Path, only: str | None = None, jobs: int = 1, reuse: bool = False) -> list[dict]:
    """Run (or re-analyse) the variants, write the results files, return the per-variant results."""
    smoke = os.environ.get("VIFUSE_BENCH_SMOKE") == "1"
    variants = SMOKE_VARIANTS if smoke else VARIANTS
    if only:
        names = set(only.split(","))
        unknown = names - {v.name for v in variants}
        if unknown:
            raise SystemExit(f"unknown variants: {', '.join(sorted(unknown))}")
        variants = [v for v in variants if v.name in names]
    from concurrent.futures import ThreadPoolExecutor

    def one(v: Variant) -> dict:
        r = evaluate_variant(v, work, smoke, reuse)
        print(f"{v.name}: {r['verdict']} {'; '.join(r.get('problems', []))}", file=sys.stderr, flush=True)
        return r

    with ThreadPoolExecutor(max(1, jobs)) as pool:  # each variant is two subprocesses
        results = list(pool.map(one, variants))
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    stem = "robustness_smoke" if smoke else "robustness"
    command = COMMAND
    if only:
        command += f" --only {only}"
        if not smoke:
            stem += "_partial"  # a subset never overwrites the full table
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{stem}.json").write_text(json.dumps({"command": command, "smoke": smoke, "load": load,
                                                       "variants": results}, indent=2) + "\n", encoding="utf-8")
    (RESULTS / f"{stem}.md").write_text(markdown(results, smoke, load, command), encoding="utf-8")
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="comma-separated variant names (default: all)")
    ap.add_argument("--workdir", type=Path, help="where the simulations and OUT folders go (default: a temp dir)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--jobs", type=int, default=1, help="variants run at the same time (default 1)")
    ap.add_argument("--reuse", action="store_true",
                    help="with --workdir: re-analyse variants already run there (their run.json) instead of rerunning")
    args = ap.parse_args(argv)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="vifuse-robust-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        results = run_all(work, args.only, args.jobs, args.reuse)
    finally:
        if not args.keep and args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0 if all(r["verdict"] == "pass" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
