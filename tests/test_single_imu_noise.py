"""Single-agent ml: the covariance counts the IMU noise, and a density the rig understates is measured.

Monte Carlo over single-room windows (3 s, 100 Hz IMU, 20 Hz images, 0.5 px bearings) whose accelerometer noise
dominates the bearing noise: the normalized velocity error ``dv^T P^-1 dv`` of an honest covariance is chi2_3
(mean 3). Before, ``ml``'s covariance was the bearing-only inverse Gauss-Newton Hessian (IMU taken as exact):
mean 425 on these trials; with the IMU noise propagated but the rig's density 15x too small (aliased vibration
on a real drone), mean 95.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.solvers.single_ml import measured_imu_noise, ml_method
from vifuse_cli.solvers.single_simulation import EUROC_NOISE, room_tags, room_trial

N_TRIALS = 14


def _trials(true_density: float, stated_density: float, seed: int = 7) -> list:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(N_TRIALS):
        flight = random_flight(rng, n_agents=1, duration=10.0, yaw_mode="fixed")
        tags = room_tags(rng, 5)
        noise = replace(EUROC_NOISE, accel_noise_density=true_density, rate_hz=100.0)
        trial = room_trial(rng, flight, flight.names[0], tags, float(rng.uniform(4.0, 6.0)), 3.0, noise=noise,
                           camera_rate=20.0)
        out.append((replace(trial.window, noise=replace(noise, accel_noise_density=stated_density)), trial))
    return out


def _nees(pairs: list, **kwargs) -> tuple[np.ndarray, list]:
    values, sols = [], []
    for window, trial in pairs:
        sol = ml_method(window, **kwargs)
        sols.append(sol)
        if sol.status != "ok":
            continue
        dv = sol.velocity - trial.velocity_b
        values.append(float(dv @ np.linalg.solve(sol.covariance[:3, :3], dv)))
    return np.array(values), sols


@pytest.fixture(scope="module")
def stated_right():
    return _trials(0.03, 0.03)


@pytest.fixture(scope="module")
def stated_too_small():
    return _trials(0.03, 0.002)


def test_measured_density_matches_the_simulated_one(stated_right):
    measured = np.array([measured_imu_noise(w)[0] for w, _ in stated_right])
    assert np.median(measured) == pytest.approx(0.03, rel=0.15)
    quiet = _trials(0.002, 0.002, seed=8)[:4]
    assert np.median([measured_imu_noise(w)[0] for w, _ in quiet]) == pytest.approx(0.002, rel=0.25)


def test_covariance_counts_the_stated_imu_noise(stated_right):
    nees, sols = _nees(stated_right)
    assert len(nees) >= N_TRIALS - 3
    assert 1.5 <= nees.mean() <= 5.0  # chi2_3: mean 3, sd of the mean ~0.65
    assert not any(s.extra.get("imu_noise_measured", {}).get("used") for s in sols)  # measured ~ stated
    bearings_only, _ = _nees(stated_right, imu_noise=False, measure_imu_noise=False)
    assert bearings_only.mean() > 20.0  # the old covariance: the IMU taken as exact


def test_understated_imu_noise_is_measured_and_used(stated_too_small):
    nees, sols = _nees(stated_too_small)
    assert len(nees) >= N_TRIALS - 3
    assert 1.5 <= nees.mean() <= 5.0
    ok = [s for s in sols if s.status == "ok"]
    assert all(s.extra["imu_noise_measured"]["used"] for s in ok)
    assert all("accelerometer noise measured in the window" in s.extra["note"] for s in ok)
    stated_only, _ = _nees(stated_too_small, measure_imu_noise=False)
    assert stated_only.mean() > 20.0
