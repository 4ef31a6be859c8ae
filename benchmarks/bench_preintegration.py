"""Speed and accuracy of the whole-flight preintegration (BENCHMARKS.md, "speed: preintegration").

Run: ``python benchmarks/bench_preintegration.py [--seed 0]`` or ``pytest -m benchmark benchmarks/bench_preintegration.py``
(``VIFUSE_BENCH_SMOKE=1``: a 30 s flight, seconds long). Writes ``benchmarks/results/preintegration.{json,md}``.

Measured, on a simulated 10-minute 400 Hz flight with EuRoC-like noise and a gyro bias:

1. the cumulative pass (:func:`integrate_flight`): IMU samples per second of CPU time (per core) and of
   wall time, median of repeats; baseline in the same run: a sequential per-sample loop of the same
   model (quaternion product, trapezoid / second-order ``S2``) in Python, timed on a slice;
2. window evaluation cost vs IMU rate (100 .. 1600 Hz, same 90 bearing times): flat if the per-window
   cost is independent of the IMU rate; next to direct per-window integration, which is O(samples);
3. agreement of the cumulative scheme with direct per-window integration at the end of the flight
   (worst relative difference over windows), i.e. the rounding cost of integrating from the start.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from vifuse_cli.geometry import quat_to_matrix  # noqa: E402
from vifuse_cli.imu.preintegration import (  # noqa: E402
    integrate_flight,
    integrate_window_direct,
    magnus_vector,
    quat_exp,
    quat_multiply,
    quat_rotate,
)
from vifuse_cli.simulate.trajectory import random_flight  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "platform": platform.platform(), "load_average": os.getloadavg()}


def simulated_imu(seed: int, duration: float, rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    flight = random_flight(rng, scenario="figure8", duration=duration, yaw_mode="turn")
    t = np.arange(0.0, duration, 1.0 / rate)
    st = flight.state(t)[flight.names[0]]
    gyro = st.omega_b + rng.normal(0, 1.7e-4 * np.sqrt(rate), st.omega_b.shape) + [0.004, -0.003, 0.002]
    accel = st.specific_force_b(flight.gravity) + rng.normal(0, 2e-3 * np.sqrt(rate), st.omega_b.shape)
    return np.round(t * 1e9).astype(np.int64), gyro, accel


def sequential_baseline(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> float:
    """Seconds per sample of the same model integrated sample by sample in Python."""
    n = len(t_ns)
    q = np.array([0.0, 0.0, 0.0, 1.0])
    s1 = np.zeros(3)
    s2 = np.zeros(3)
    a_prev = accel[0].copy()
    start = time.perf_counter()
    for k in range(n - 1):
        h = (t_ns[k + 1] - t_ns[k]) * 1e-9
        q = quat_multiply(q, quat_exp(magnus_vector(gyro[k], gyro[k + 1], h, h)))
        a = quat_rotate(q, accel[k + 1])
        s2 = s2 + h * s1 + h * h * (2 * a_prev + a) / 6
        s1 = s1 + 0.5 * h * (a_prev + a)
        a_prev = a
    return (time.perf_counter() - start) / (n - 1)


def bench_pass(t_ns, gyro, accel, repeats: int) -> dict:
    integrate_flight(t_ns[:1000], gyro[:1000], accel[:1000])  # warm up
    cpu, wall = [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        integrate_flight(t_ns, gyro, accel, gyro_bias=[0.004, -0.003, 0.002])
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    n = len(t_ns)
    base_n = min(n, 20_000)
    base = sequential_baseline(t_ns[:base_n], gyro[:base_n], accel[:base_n])
    return {"samples": n, "repeats": repeats, "cpu_s_median": float(np.median(cpu)),
            "wall_s_median": float(np.median(wall)),
            "samples_per_s_cpu": n / float(np.median(cpu)), "samples_per_s_wall": n / float(np.median(wall)),
            "samples_per_s_cpu_best": n / float(np.min(cpu)),
            "baseline_python_loop_samples_per_s": 1.0 / base,
            "speedup_vs_loop": n / float(np.median(cpu)) * base}


def bench_rate_independence(seed: int, rates: list[float], duration: float, n_windows: int) -> list[dict]:
    out = []
    rng = np.random.default_rng(seed + 1)
    for rate in rates:
        t_ns, gyro, accel = simulated_imu(seed, duration, rate)
        flight = integrate_flight(t_ns, gyro, accel)
        starts = np.sort(rng.integers(t_ns[0], t_ns[-1] - 3_100_000_000, n_windows))
        bearing_times = [np.sort(rng.integers(s, s + 3_000_000_000, 90)) for s in starts]
        w0 = time.process_time()
        for s, tb in zip(starts, bearing_times, strict=True):
            q, gamma, beta = flight.window(int(s), tb)
            quat_to_matrix(q)
        per_window = (time.process_time() - w0) / n_windows
        d0 = time.process_time()
        k = min(n_windows, 5)
        for s, tb in zip(starts[:k], bearing_times[:k], strict=True):
            integrate_window_direct(t_ns, gyro, accel, int(s), tb)
        direct = (time.process_time() - d0) / k
        out.append({"imu_rate_hz": rate, "cumulative_us_per_window": per_window * 1e6,
                    "direct_us_per_window": direct * 1e6})
    return out


def bench_agreement(t_ns, gyro, accel, n_windows: int, seed: int) -> dict:
    rng = np.random.default_rng(seed + 2)
    flight = integrate_flight(t_ns, gyro, accel)
    worst_beta, worst_vel, worst_rot = 0.0, 0.0, 0.0
    span = t_ns[-1] - t_ns[0]
    starts = t_ns[0] + (span - 3_100_000_000) * (1.0 - rng.uniform(0, 0.1, n_windows))  # the last 10 %: worst case
    for s in starts.astype(np.int64):
        tb = np.sort(rng.integers(s, s + 3_000_000_000, 30))
        q, gamma, beta = flight.window(int(s), tb)
        rot_d, vel_d, beta_d = integrate_window_direct(t_ns, gyro, accel, int(s), tb)
        worst_beta = max(worst_beta, float(np.abs(beta - beta_d).max() / np.abs(beta_d).max()))
        worst_vel = max(worst_vel, float(np.abs(gamma - vel_d).max() / np.abs(vel_d).max()))
        worst_rot = max(worst_rot, float(np.abs(quat_to_matrix(q) - rot_d).max()))
    return {"windows": n_windows, "beta_rel_max": worst_beta, "gamma_rel_max": worst_vel,
            "rotation_abs_max": worst_rot, "flight_s": span * 1e-9}


def run(seed: int = 0, smoke: bool | None = None) -> dict:
    smoke = bool(os.environ.get("VIFUSE_BENCH_SMOKE")) if smoke is None else smoke
    duration = 30.0 if smoke else 600.0
    t_ns, gyro, accel = simulated_imu(seed, duration, 400.0)
    result = {
        "benchmark": "preintegration", "seed": seed, "smoke": smoke, "flight_s": duration, "imu_rate_hz": 400.0,
        "machine": machine(),
        "cumulative_pass": bench_pass(t_ns, gyro, accel, repeats=3 if smoke else 7),
        "rate_independence": bench_rate_independence(seed, [100.0, 400.0, 1600.0] if smoke else
                                                     [100.0, 200.0, 400.0, 800.0, 1600.0],
                                                     20.0 if smoke else 120.0, 50 if smoke else 200),
        "agreement_end_of_flight": bench_agreement(t_ns, gyro, accel, 3 if smoke else 10, seed),
    }
    write(result)
    return result


def write(result: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    name = "preintegration" + ("-smoke" if result["smoke"] else "")
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
    p = result["cumulative_pass"]
    a = result["agreement_end_of_flight"]
    lines = [
        f"# Preintegration benchmark ({result['flight_s']:.0f} s flight, 400 Hz, seed {result['seed']})", "",
        f"Machine: {result['machine']['cpu']}, {result['machine']['cores']} cores (shared), numpy "
        f"{result['machine']['numpy']}, load average {', '.join(f'{x:.2f}' for x in result['machine']['load_average'])}.",
        "", "## Cumulative pass (one agent)", "",
        "| samples | CPU s (median) | samples/s per core (CPU) | samples/s (wall) | best | Python loop samples/s | speedup |",
        "|---:|---:|---:|---:|---:|---:|---:|",
        f"| {p['samples']} | {p['cpu_s_median']:.3f} | {p['samples_per_s_cpu'] / 1e6:.2f} M | "
        f"{p['samples_per_s_wall'] / 1e6:.2f} M | {p['samples_per_s_cpu_best'] / 1e6:.2f} M | "
        f"{p['baseline_python_loop_samples_per_s'] / 1e3:.1f} k | {p['speedup_vs_loop']:.0f}x |",
        "", "Target: >= 2 M samples/s per core.", "",
        "## Window evaluation vs IMU rate (90 bearing times, 3 s windows)", "",
        "| IMU rate Hz | cumulative us/window (CPU) | direct integration us/window (CPU) |", "|---:|---:|---:|",
    ]
    for r in result["rate_independence"]:
        lines.append(f"| {r['imu_rate_hz']:.0f} | {r['cumulative_us_per_window']:.0f} | {r['direct_us_per_window']:.0f} |")
    lines += ["", "## Cumulative vs direct per-window integration, last 10 % of the flight", "",
              f"Worst over {a['windows']} windows: beta {a['beta_rel_max']:.1e} relative, gamma "
              f"{a['gamma_rel_max']:.1e} relative, rotation {a['rotation_abs_max']:.1e} (matrix entries).", ""]
    (RESULTS / f"{name}.md").write_text("\n".join(lines))


@pytest.mark.benchmark
def test_bench_preintegration():
    result = run()
    assert result["agreement_end_of_flight"]["beta_rel_max"] < 1e-6


if __name__ == "__main__":
    seed = int(sys.argv[sys.argv.index("--seed") + 1]) if "--seed" in sys.argv else 0
    res = run(seed)
    print(json.dumps({k: res[k] for k in ("cumulative_pass", "rate_independence", "agreement_end_of_flight")},
                     indent=2))
