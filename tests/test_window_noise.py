"""The IMU's white-noise level measured in flight (window/imu_noise.py) and used by the windows when it is far
above the rig's (aliased propeller vibration, robustness.md real-vib-100)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from tests.test_window_build import make_dataset
from vifuse_cli.io import store
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.vibration import motor_envelope, propeller_vibration
from vifuse_cli.solvers.problem import ImuNoiseParams
from vifuse_cli.window import build_windows, read_windows
from vifuse_cli.window.imu_noise import INFLATE_RATIO, effective_noise, measure_noise

STATED = ImuNoiseParams()  # EuRoC-like: gyro 1.7e-4, accel 2e-3 (kalibr_fixtures.kalibr_imu_yaml)


def _flight_imu(rate: float, duration: float = 12.0, seed: int = 3):
    """A loop flight's ideal IMU samples at ``rate`` (take-off at 1.5 s included)."""
    flight = random_flight(np.random.default_rng(seed), duration=duration, t_static=1.5, t_takeoff=2.0)
    t = np.arange(0.0, duration, 1.0 / rate)
    st = flight.state(t)[flight.names[0]]
    return flight, t, st.omega_b, st.specific_force_b(flight.gravity)


def _vibration(t: np.ndarray, seed: int = 5, base_hz: float = 143.0):
    rng = np.random.default_rng(seed)
    return propeller_vibration(t, np.ones_like(t), motor_envelope(t, 1.5, False), 3.0, rng, base_hz=base_hz)[:2]


def test_white_noise_at_the_stated_density_is_measured_and_kept():
    """EuRoC-like white noise on a loop flight (take-off included): measured within 15 % of the stated densities
    (the Kalibr convention, one-sided PSD 2 q^2), and the stated model is kept."""
    _, t, gyro, accel = _flight_imu(200.0)
    rng = np.random.default_rng(1)
    gyro = gyro + rng.normal(0, STATED.gyro_noise_density * np.sqrt(200.0), gyro.shape)
    accel = accel + rng.normal(0, STATED.accel_noise_density * np.sqrt(200.0), accel.shape)
    m = measure_noise(np.round(t * 1e9).astype(np.int64), gyro, accel)
    g, a = m.level()
    assert abs(g / STATED.gyro_noise_density - 1) < 0.15 and abs(a / STATED.accel_noise_density - 1) < 0.15, (g, a)
    assert effective_noise(STATED, m) is STATED


def test_aliased_vibration_inflates_the_noise_well_sampled_vibration_does_not():
    """3 m/s^2 propeller vibration (143 Hz rotors, harmonics at 286 Hz): sampled at 100 Hz it folds to 43 / 14 Hz,
    in the measured band, and the windows' densities become the measured ones (> 10 x); at 1000 Hz it is above the
    band and the stated model stays."""
    for rate, aliased in ((100.0, True), (1000.0, False)):
        _, t, gyro, accel = _flight_imu(rate)
        va, vg = _vibration(t)
        m = measure_noise(np.round(t * 1e9).astype(np.int64), gyro + vg, accel + va)
        used = effective_noise(STATED, m)
        if aliased:
            assert used.accel_noise_density > 10 * STATED.accel_noise_density, m.level()
            assert used.gyro_noise_density > INFLATE_RATIO * STATED.gyro_noise_density, m.level()
            assert (used.accel_random_walk, used.gyro_random_walk) == (STATED.accel_random_walk,
                                                                       STATED.gyro_random_walk)
        else:
            assert used is STATED, m.level()


def test_windows_carry_the_measured_noise(tmp_path):
    """build_windows: the vibrating drone's windows (and the manifest) carry its measured densities; the other
    drone's keep the rig's."""
    flight = random_flight(np.random.default_rng(21), scenario="figure8", duration=12.0, t_static=1.5, t_takeoff=2.0)
    folder = make_dataset(tmp_path / "d", flight, imu_rate=100.0, cam_rate=20.0)
    imu = store.read_table(folder, "imu").to_pandas()
    shaking = flight.names[0]
    rows = imu["agent"] == shaking
    t = imu.loc[rows, "t_ns"].to_numpy() * 1e-9
    va, vg = _vibration(t)
    imu.loc[rows, ["ax", "ay", "az"]] += va
    imu.loc[rows, ["gx", "gy", "gz"]] += vg
    store.write_table(pd.DataFrame(imu), folder, "imu")
    build_windows(folder, length=3.0, stride=1.0)
    windows = list(read_windows(folder, "coop", only_ok=False))
    assert windows
    for w in windows:
        by_agent = {w.observer: w.noise_1, w.target: w.noise_2}
        assert by_agent[shaking].accel_noise_density > 10 * STATED.accel_noise_density
        other = by_agent[flight.names[1]]
        assert other.accel_noise_density == STATED.accel_noise_density
        assert other.gyro_noise_density == STATED.gyro_noise_density
    note = json.loads((folder / "manifest.json").read_text())["window"]["agents"][shaking]["imu_noise"]
    assert note["accel_noise_density_used"] > 10 * STATED.accel_noise_density
    assert note["measured"]["accel_blocks_inflated"] >= 4
