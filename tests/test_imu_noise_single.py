"""The window stage's in-flight IMU noise measurement (window/imu_noise.py) in single-agent windows, and single
``ml`` using it (one measurement: the in-solver one of ``beta_1`` only when the window carries none).
robustness_findings F13."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from tests.test_window_build import make_dataset
from tests.test_window_noise import STATED, _vibration
from vifuse_cli.io import store
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.solvers.single_ml import measured_imu_noise, ml_method, with_measured_imu_noise
from vifuse_cli.solvers.single_simulation import EUROC_NOISE, room_tags, room_trial
from vifuse_cli.window import build_windows, read_windows


@pytest.fixture(scope="module")
def single_windows(tmp_path_factory):
    """Single-agent windows of a 100 Hz flight where one drone shakes (aliased propeller vibration) and the
    other does not; both see the rig's landmarks."""
    flight = random_flight(np.random.default_rng(21), scenario="figure8", duration=10.0, t_static=1.5, t_takeoff=2.0)
    folder = make_dataset(tmp_path_factory.mktemp("single") / "d", flight, imu_rate=100.0, cam_rate=20.0,
                          landmarks=True)
    imu = store.read_table(folder, "imu").to_pandas()
    shaking, quiet = flight.names
    rows = imu["agent"] == shaking
    va, vg = _vibration(imu.loc[rows, "t_ns"].to_numpy() * 1e-9)
    imu.loc[rows, ["ax", "ay", "az"]] += va
    imu.loc[rows, ["gx", "gy", "gz"]] += vg
    store.write_table(pd.DataFrame(imu), folder, "imu")
    build_windows(folder, length=3.0, stride=1.0, mode="single")
    windows = list(read_windows(folder, "single", only_ok=False))
    return shaking, quiet, windows


def test_single_windows_carry_the_measured_noise(single_windows):
    """The shaking drone's single windows use the measured densities (> 10 x the rig's accelerometer density) and
    say what was measured; the quiet drone's keep the rig's model exactly, with its (small) measurement recorded."""
    shaking, quiet, windows = single_windows
    by_agent = {a: [w for w in windows if w.agent == a] for a in (shaking, quiet)}
    assert by_agent[shaking] and by_agent[quiet]
    for w in by_agent[shaking]:
        d = w.diagnostics
        assert w.noise.accel_noise_density == d["measured_accel_noise_density_1"] > 10 * STATED.accel_noise_density
        assert w.noise.gyro_noise_density == d["measured_gyro_noise_density_1"] > 2 * STATED.gyro_noise_density
        assert w.noise.accel_random_walk == STATED.accel_random_walk
    for w in by_agent[quiet]:
        d = w.diagnostics
        assert w.noise == replace(STATED, rate_hz=w.noise.rate_hz)
        assert 0 < d["measured_accel_noise_density_1"] < 2 * STATED.accel_noise_density


def test_ml_takes_the_window_measurement_and_skips_its_own(single_windows):
    """With the window stage's measurement present ml uses ``window.noise`` as it is (no second measurement of
    its own, whatever ``beta_1`` would read) and says so; without it (a window built elsewhere) it falls back to
    its own estimate from ``beta_1``."""
    shaking, _, windows = single_windows
    w = next(w for w in windows if w.agent == shaking and w.status == "ok")
    same, info = with_measured_imu_noise(w)
    assert same is w and info["source"] == "window" and info["used"] and info["used_accel"]
    assert info["accel_density"] == w.noise.accel_noise_density
    # the window's measurement wins even where the in-solver one would read more
    louder = replace(w, diagnostics={**w.diagnostics, "measured_accel_noise_density_1": 0.5 * w.noise.accel_noise_density})
    kept, info = with_measured_imu_noise(louder)
    assert kept.noise == w.noise and info["source"] == "window" and not info["used_accel"]
    # no measurement in the window: the in-solver fallback, on the rig's density
    bare = replace(w, noise=replace(w.noise, accel_noise_density=STATED.accel_noise_density),
                   diagnostics={**w.diagnostics, "measured_accel_noise_density_1": None})
    fallback, info = with_measured_imu_noise(bare)
    assert info["source"] == "solver"
    assert info["accel_density"] == pytest.approx(measured_imu_noise(bare)[0])
    if info["used"]:
        assert fallback.noise.accel_noise_density == info["accel_density"]
    sol = ml_method(w)
    assert sol.extra["imu_noise_measured"]["source"] == "window"
    if sol.velocity is not None and sol.status == "ok":
        assert "measured in the flight by the window stage" in sol.extra["note"]


def test_windows_without_a_measurement_keep_the_in_solver_fallback():
    """Windows built outside the window stage (simulation, library use) carry no measurement: ml measures the
    accelerometer density from ``beta_1`` as before and uses it when the stated one is 15 x too small."""
    rng = np.random.default_rng(7)
    flight = random_flight(rng, n_agents=1, duration=10.0, yaw_mode="fixed")
    noise = replace(EUROC_NOISE, accel_noise_density=0.03, rate_hz=100.0)
    trial = room_trial(rng, flight, flight.names[0], room_tags(rng, 5), 5.0, 3.0, noise=noise, camera_rate=20.0)
    w = replace(trial.window, noise=replace(noise, accel_noise_density=0.002))
    assert (w.diagnostics or {}).get("measured_accel_noise_density_1") is None
    used, info = with_measured_imu_noise(w)
    assert info["source"] == "solver" and info["used"]
    assert used.noise.accel_noise_density == pytest.approx(0.03, rel=0.4)
