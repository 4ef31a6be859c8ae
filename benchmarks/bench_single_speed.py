"""Single-agent solver speed (BENCHMARKS.md speed): per-window CPU time of each method at 5 features x 6, 18, 30,
36 images (30, 90, 150, 180 bearings), single window and batched (``solve_batch`` on ``--batch`` windows: the lean
core, the time per window), next to the plain least-squares solve of the same projected system
(``np.linalg.lstsq`` on the stacked 3n x (3K + 6) matrix, no reweighting, no |chi| = g: the floor) measured in the
same run. Also the linear solve alone on a built system (``solve_linear``: the Cholesky path the single-window
methods use, and ``lean_linear``: the lean core on one window). CPU time of this thread, the median over blocks of
repeats (robust to the other jobs on a shared machine); wall times for reference. Target: closed-form and
constrained <= 200 us per window at 5 features x 30 images. Writes benchmarks/results/single_speed.{json,md}.

    python benchmarks/bench_single_speed.py [--repeats 300] [--batch 200]     (VIFUSE_BENCH_SMOKE=1: seconds)
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # small matrices: one BLAS thread
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vifuse_cli.simulate.trajectory import random_flight  # noqa: E402
from vifuse_cli.simulate.windows import exact_single_window  # noqa: E402
from vifuse_cli.solvers.single_agent import SINGLE_METHODS  # noqa: E402
from vifuse_cli.solvers.single_batch import solve_batch  # noqa: E402
from vifuse_cli.solvers.single_closed_form import build_system, lean_linear, solve_linear  # noqa: E402
from vifuse_cli.solvers.single_simulation import room_tags  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def plain_lstsq(window) -> np.ndarray:
    """Baseline: the same lambda-free system (eq. 22 projected), stacked and solved by lstsq."""
    mu = np.einsum("nij,nj->ni", window.imu.rot_1, window.bearings)
    t = window.imu.times
    n, k = len(t), len(window.feature_ids)
    proj = np.eye(3)[None] - mu[:, :, None] * mu[:, None, :]
    a = np.zeros((n, 3, 3 * k + 6))
    a[np.arange(n)[:, None], :, 3 * window.feature_index[:, None] + np.arange(3)] = proj.transpose(0, 2, 1)
    a[:, :, 3 * k: 3 * k + 3] = -t[:, None, None] * proj
    a[:, :, 3 * k + 3:] = -0.5 * (t * t)[:, None, None] * proj
    b = np.einsum("nij,nj->ni", proj, window.imu.beta_1 + window.imu.rot_1 @ window.camera_centre)
    return np.linalg.lstsq(a.reshape(3 * n, -1), b.ravel(), rcond=None)[0]


BLOCKS = 7  # CPU time: the median over this many blocks of repeats


def timeit(fn, arg, repeats: int) -> dict:
    """CPU time of this thread per call (median over ``BLOCKS`` blocks of ``repeats / BLOCKS`` calls; robust to the
    other jobs on a shared machine, which mostly delay the wall clock), and wall time per call (min, median)."""
    fn(arg)
    per_block = max(1, repeats // BLOCKS)
    cpu, wall = [], []
    for _ in range(BLOCKS):
        c0 = time.thread_time()
        for _ in range(per_block):
            t0 = time.perf_counter()
            fn(arg)
            wall.append(time.perf_counter() - t0)
        cpu.append((time.thread_time() - c0) / per_block)
    wall_us = np.array(wall) * 1e6
    return {"cpu_us": float(np.median(cpu) * 1e6), "cpu_blocks_us": [c * 1e6 for c in cpu],
            "min_us": float(wall_us.min()), "median_us": float(np.median(wall_us))}


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return "load average {:.2f}, {:.2f}, {:.2f}".format(*os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--batch", type=int, default=200)
    args = ap.parse_args()
    smoke = os.environ.get("VIFUSE_BENCH_SMOKE") == "1"
    repeats = 10 if smoke else args.repeats
    n_batch = 8 if smoke else args.batch
    up0 = uptime()
    load0 = os.getloadavg()[0]
    rng = np.random.default_rng(0)
    flight = random_flight(rng, n_agents=1, duration=12.0)
    tags = room_tags(rng, 5)
    rows = []
    for n_img in (6, 18, 30, 36):
        length = 3.0
        w = exact_single_window(flight, flight.names[0], tags, 5.0, length, rate=(n_img - 1) / length,
                                sigma_rad=1e-3, rng=rng)
        assert len(np.unique(w.imu.times)) == n_img
        row = {"images": n_img, "bearings": len(w.bearings), "plain_lstsq": timeit(plain_lstsq, w, repeats)}
        row["build_system"] = timeit(lambda x: build_system(x, False), w, repeats)
        system, g = build_system(w, False), w.gravity
        for name, constrain in (("closed-form", False), ("constrained", True)):
            assert lean_linear(system, g, constrain) is not None  # the lean core takes this window
            row[f"solve_linear {name}"] = timeit(lambda s, c=constrain, g=g: solve_linear(s, g, c), system, repeats)
            row[f"lean_linear {name}"] = timeit(lambda s, c=constrain, g=g: lean_linear(s, g, c), system, repeats)
        for name in ("closed-form", "constrained", "bias", "ml"):
            row[name] = timeit(SINGLE_METHODS[name], w, max(BLOCKS, repeats // (20 if name == "ml" else 1)))
        batch = [exact_single_window(flight, flight.names[0], tags, 4.0 + 5.0 * i / max(n_batch, 1), length,
                                     rate=(n_img - 1) / length, sigma_rad=1e-3, rng=rng) for i in range(n_batch)]
        for name, constrain in (("batch closed-form", False), ("batch constrained", True)):
            res = solve_batch(batch, constrain)
            assert not res.single_path.any()  # every window through the lean core
            t = timeit(lambda ws, c=constrain: solve_batch(ws, c), batch, max(BLOCKS, 3 * BLOCKS * repeats // 300))
            row[name] = {k: (v / n_batch if k != "cpu_blocks_us" else [x / n_batch for x in v]) for k, v in t.items()}
        rows.append(row)
        print(n_img, {k: round(v["cpu_us"]) for k, v in row.items() if isinstance(v, dict)}, flush=True)
    up1 = uptime()
    load = (load0, os.getloadavg()[0])
    out = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
                      f"{load[0]:.1f} at the start and {load[1]:.1f} at the end (shared)", "numpy": np.__version__,
           "uptime_start": up0, "uptime_end": up1, "command": "python benchmarks/bench_single_speed.py"
           + ("" if (args.repeats, args.batch) == (300, 200) else f" --repeats {args.repeats} --batch {args.batch}"),
           "rows": rows, "smoke": smoke, "batch": n_batch, "blocks": BLOCKS}
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = "single_speed_smoke" if smoke else "single_speed"
    (RESULTS / f"{stem}.json").write_text(json.dumps(out, indent=1))
    r30 = next(r for r in rows if r["images"] == 30)
    worst = max(r30["batch closed-form"]["cpu_us"], r30["batch constrained"]["cpu_us"])
    lines = ["# single-agent solver speed", "",
             f"Command: `{out['command']}`" + (" (smoke mode)" if smoke else "") + f"; {out['machine']}, numpy "
             f"{np.__version__}, one thread.", f"`uptime` at the start: `{up0}`; at the end: `{up1}`.", "",
             "CPU time per window in us (thread time, the median over "
             f"{BLOCKS} blocks of repeats; wall min / median per call in parentheses); ratio = CPU / the plain lstsq "
             f"floor of the same window in the same run. Batched: `solve_batch` on {n_batch} windows (the lean core: "
             "every window taken), per window. `solve_linear` / `lean_linear`: the linear solve alone (3 weighted "
             "passes) on a built system, by the Cholesky path of the single-window methods / by the lean core on "
             "one window.", "",
             f"Target (issue 7): closed-form and constrained <= 200 us per window at 5 features x 30 images. "
             f"Batched, this run: {r30['batch closed-form']['cpu_us']:.0f} / {r30['batch constrained']['cpu_us']:.0f} "
             f"us ({'met' if worst <= 200 else 'not met'} at this load), the plain lstsq floor "
             f"{r30['plain_lstsq']['cpu_us']:.0f} us; single window {r30['closed-form']['cpu_us']:.0f} / "
             f"{r30['constrained']['cpu_us']:.0f} us.", "",
             "| images x features | bearings | plain lstsq (floor) | batch closed-form | ratio | batch constrained | ratio "
             "| closed-form | ratio | constrained | ratio | bias | ml |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda d: f"**{d['cpu_us']:.0f}** ({d['min_us']:.0f} / {d['median_us']:.0f})"
    for r in rows:
        ratio = lambda m, r=r: f"{r[m]['cpu_us'] / r['plain_lstsq']['cpu_us']:.2f}"
        lines.append(f"| {r['images']} x 5 | {r['bearings']} | {f(r['plain_lstsq'])} | {f(r['batch closed-form'])} | "
                     f"{ratio('batch closed-form')} | {f(r['batch constrained'])} | {ratio('batch constrained')} | "
                     f"{f(r['closed-form'])} | {ratio('closed-form')} | {f(r['constrained'])} | "
                     f"{ratio('constrained')} | {f(r['bias'])} | {f(r['ml'])} |")
    lines += ["", "The linear solve alone on a built system (`build_system` not included), CPU us:", "",
              "| images x features | build_system | solve_linear closed-form | lean_linear closed-form | "
              "solve_linear constrained | lean_linear constrained |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['images']} x 5 | {r['build_system']['cpu_us']:.0f} | "
                     f"{r['solve_linear closed-form']['cpu_us']:.0f} | {r['lean_linear closed-form']['cpu_us']:.0f} | "
                     f"{r['solve_linear constrained']['cpu_us']:.0f} | {r['lean_linear constrained']['cpu_us']:.0f} |")
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
