"""coop ml when the IMU is noisier than the window states (aliased propeller vibration, robustness.md
real-vib-100): the variance-component test of the IMU modes, the rescaled noise, and the bias plausibility."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vifuse_cli.geometry import so3_log
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window
from vifuse_cli.solvers.coop_crb import apply_imu_errors, truth_imu_model
from vifuse_cli.solvers.coop_ml import solve_ml
from vifuse_cli.solvers.problem import ImuNoiseParams

OBS, TGT = "drone0", "drone1"
LEVER = dict(camera_centre_1=[0.06, 0.01, 0.03], camera_centre_2=[0.05, -0.02, 0.02],
             tags_1=[[0.0, 0.1, 0.03], [0.0, -0.1, 0.03]], tags_2=[[0.1, 0.0, 0.02], [-0.1, 0.0, 0.02]])
STATED = ImuNoiseParams(gyro_noise_density=1e-3, accel_noise_density=1e-2, gyro_random_walk=1e-4,
                        accel_random_walk=1e-2)
T0, LENGTH = 5.0, 3.0


def scaled_noise(noise: ImuNoiseParams, factor: float) -> ImuNoiseParams:
    return dataclasses.replace(noise, **{k: getattr(noise, k) * factor for k in (
        "gyro_noise_density", "gyro_random_walk", "accel_noise_density", "accel_random_walk")})


@pytest.fixture(scope="module")
def flight():
    return random_flight(np.random.default_rng(11))


def _window(flight, seed: int, true_factor: float):
    """Bearings (1 mrad) and IMU errors drawn at ``true_factor`` x STATED; the window states STATED."""
    rng = np.random.default_rng(seed)
    w = exact_coop_window(flight, OBS, TGT, T0, LENGTH, rate_1=20.0, rate_2=20.0, noise=STATED, sigma_rad=1e-3,
                          rng=rng, **LEVER)
    true_noise = scaled_noise(STATED, true_factor)
    models = tuple(truth_imu_model(flight, a, T0, LENGTH, true_noise, rate=200.0) for a in (OBS, TGT))
    return apply_imu_errors(w, models, tuple(m.sample(rng) for m in models))


def _nees(sol, flight) -> float:
    p, v, r = coop_truth(flight, OBS, TGT, T0 + LENGTH)
    err = np.concatenate([sol.position - p, sol.velocity - v, so3_log(r @ sol.rotation.T)])
    return float(err @ np.linalg.solve(sol.covariance, err))


def test_stated_imu_noise_is_kept_when_the_data_agree(flight):
    """IMU errors at the stated level: the test does not fire (its level is 1e-3 per agent and window)."""
    for seed in range(4):
        sol = solve_ml(_window(flight, seed, 1.0))
        assert sol.status == "ok", sol.status
        assert sol.extra["imu_noise_factors"] == (1.0, 1.0), sol.extra["imu_variance_tests"]


def test_imu_noise_far_above_the_stated_one_is_found_and_counted(flight):
    """IMU errors 30 x the stated noise: the modes' variance components reject the stated noise and scale it up;
    no window is then ``ok`` with a covariance the error falls outside of (normalized error squared of the 9 state
    components above chi2_9(0.999) = 27.9; with the stated noise kept: ok answers at 100-700). With the true noise
    stated every one of these windows is no_relative_acceleration (Property 1): the IMU does not fix the scale."""
    sols = [solve_ml(_window(flight, seed, 30.0)) for seed in range(4)]
    confident = [(s.status, _nees(s, flight)) for s in sols if s.status == "ok"]
    assert all(nees < 27.9 for _, nees in confident), confident
    for sol in sols:
        assert min(sol.extra["imu_noise_factors"]) > 3.0, sol.extra["imu_variance_tests"]


def test_implausible_residual_accel_bias_is_not_ok(flight):
    """A drone's accelerometer reads 2 m/s^2 off (far beyond any MEMS turn-on bias, and the prior's 0.3): the
    bias unknowns take it up, and the answer is ``implausible_bias`` with the number, not ``ok``."""
    w = exact_coop_window(flight, OBS, TGT, T0, LENGTH, rate_1=20.0, rate_2=20.0, noise=STATED, sigma_rad=1e-3,
                          rng=np.random.default_rng(4), **LEVER)
    bias = np.array([1.2, -1.0, 1.2])  # m/s^2 in B2: beta_2 gains -G b, vel_2 -H b (coop_ml.with_accel_bias)
    from vifuse_cli.solvers.coop_ml import bias_integrals

    def biased(pre):
        times = np.concatenate([[0.0], pre.times])
        rots = np.concatenate([np.eye(3)[None], pre.rot_2])
        order = np.argsort(times, kind="stable")
        big_h, big_g = bias_integrals(times[order], rots[order])
        inv = np.empty_like(order)
        inv[order] = np.arange(len(order))
        h, g = big_h[inv][1:], big_g[inv][1:]
        return dataclasses.replace(pre, vel_2=pre.vel_2 + h @ bias, beta_2=pre.beta_2 + g @ bias)

    w = dataclasses.replace(w, cam1=dataclasses.replace(w.cam1, imu=biased(w.cam1.imu)),
                            cam2=dataclasses.replace(w.cam2, imu=biased(w.cam2.imu)), reference=biased(w.reference))
    sol = solve_ml(w, accel_bias=True)
    assert sol.status.startswith("implausible_bias: |b_a| of drone1"), (sol.status, sol.extra.get("accel_bias_2"))
