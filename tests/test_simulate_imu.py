"""The IMU model: noise-free samples integrate back to the truth; noise has the Kalibr statistics."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.geometry import rotation_error_deg, so3_exp
from vifuse_cli.io.rig import ImuNoise
from vifuse_cli.simulate.imu_model import simulate_imu
from vifuse_cli.simulate.trajectory import SCENARIOS, random_flight


def _integrate(t, gyro, accel, r0, p0, v0, gravity):
    """Strapdown integration written independently of the simulator: rotation by the exact
    exponential of the body-rate increment over each step (second-order Magnus); the world acceleration ``R f + g`` at both
    ends of the step, integrated as a linear function of time (trapezoid for velocity, its
    exact double integral for position)."""
    g_w = np.array([0.0, 0.0, -gravity])
    r, p, v = r0.copy(), p0.copy(), v0.copy()
    for k in range(len(t) - 1):
        dt = t[k + 1] - t[k]
        # Magnus series to second order for a linearly varying rate: (w0 + w1) dt / 2 + dt^2 / 12 w0 x w1
        increment = 0.5 * (gyro[k] + gyro[k + 1]) * dt + np.cross(gyro[k], gyro[k + 1]) * dt * dt / 12.0
        r_next = r @ so3_exp(increment)
        a_start, a_end = r @ accel[k] + g_w, r_next @ accel[k + 1] + g_w
        p = p + v * dt + (a_start / 3.0 + a_end / 6.0) * dt * dt
        v = v + 0.5 * (a_start + a_end) * dt
        r = r_next
    return r, p, v


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_noise_free_imu_integrates_to_truth_over_3s(scenario):
    flight = random_flight(np.random.default_rng(11), scenario=scenario, duration=8.0)
    rate = 200.0
    t = 3.0 + np.arange(0, int(3.0 * rate) + 1) / rate  # 3 s in flight (after take-off starts)
    for st in flight.state(t).values():
        imu = simulate_imu(st, flight.gravity, ImuNoise(), np.random.default_rng(0), noise_free=True)
        np.testing.assert_array_equal(imu.gyro_bias, 0.0)
        r, p, _ = _integrate(t, imu.gyro, imu.accel, st.rotation[0], st.position[0], st.velocity[0],
                             flight.gravity)
        assert np.linalg.norm((p - st.position[0]) - (st.position[-1] - st.position[0])) < 1e-3
        assert rotation_error_deg(r, st.rotation[-1]) < 0.01
        # the test can fail: an uncompensated 0.05 m/s^2 accelerometer error breaks the 1 mm bound
        _, p_bad, _ = _integrate(t, imu.gyro, imu.accel + 0.05, st.rotation[0], st.position[0],
                                 st.velocity[0], flight.gravity)
        assert np.linalg.norm(p_bad - st.position[-1]) > 1e-2


def test_given_biases_are_added_exactly():
    flight = random_flight(np.random.default_rng(2), duration=4.0)
    t = np.arange(0, 800) / 200.0
    st = flight.state(t)[flight.names[0]]
    bg, ba = np.array([0.01, -0.02, 0.003]), np.array([0.1, 0.0, -0.2])
    imu = simulate_imu(st, flight.gravity, None, None, bg, ba)
    np.testing.assert_allclose(imu.gyro - st.omega_b, np.broadcast_to(bg, (800, 3)), atol=1e-15)
    np.testing.assert_allclose(imu.accel - st.specific_force_b(flight.gravity),
                               np.broadcast_to(ba, (800, 3)), atol=1e-14)


def test_noise_statistics_match_the_kalibr_model():
    flight = random_flight(np.random.default_rng(4), scenario="hover", duration=60.0)
    rate = 400.0
    t = np.arange(0, int(50 * rate)) / rate
    st = flight.state(t)[flight.names[0]]
    noise = ImuNoise(gyroscope_noise_density=1e-3, gyroscope_random_walk=1e-4,
                     accelerometer_noise_density=2e-2, accelerometer_random_walk=3e-3, update_rate=rate)
    imu = simulate_imu(st, flight.gravity, noise, np.random.default_rng(7))
    white_g = imu.gyro - st.omega_b - imu.gyro_bias
    white_a = imu.accel - st.specific_force_b(flight.gravity) - imu.accel_bias
    np.testing.assert_allclose(white_g.std(axis=0), 1e-3 * np.sqrt(rate), rtol=0.03)
    np.testing.assert_allclose(white_a.std(axis=0), 2e-2 * np.sqrt(rate), rtol=0.03)
    steps_g = np.diff(imu.gyro_bias, axis=0)
    steps_a = np.diff(imu.accel_bias, axis=0)
    np.testing.assert_allclose(steps_g.std(axis=0), 1e-4 / np.sqrt(rate), rtol=0.03)
    np.testing.assert_allclose(steps_a.std(axis=0), 3e-3 / np.sqrt(rate), rtol=0.03)


def test_initial_biases_drawn_with_benchmark_std_and_seed_is_deterministic():
    flight = random_flight(np.random.default_rng(1), duration=2.0)
    t = np.arange(0, 50) / 200.0
    st = flight.state(t)[flight.names[0]]
    draws_g, draws_a = [], []
    for seed in range(400):
        imu = simulate_imu(st, flight.gravity, ImuNoise(), np.random.default_rng(seed))
        draws_g.append(imu.gyro_bias[0])
        draws_a.append(imu.accel_bias[0])
    assert 0.0045 < np.std(draws_g) < 0.0055
    assert 0.045 < np.std(draws_a) < 0.055
    a = simulate_imu(st, flight.gravity, ImuNoise(), np.random.default_rng(99))
    b = simulate_imu(st, flight.gravity, ImuNoise(), np.random.default_rng(99))
    np.testing.assert_array_equal(a.gyro, b.gyro)
    np.testing.assert_array_equal(a.accel, b.accel)


def test_remaining_integration_error_is_the_integrators_second_order_error():
    """Doubling the rate quarters the error: the IMU model itself adds none."""
    flight = random_flight(np.random.default_rng(11), scenario="figure8", duration=8.0)
    errors = []
    for rate in (200.0, 400.0):
        t = 3.0 + np.arange(0, int(3.0 * rate) + 1) / rate
        st = flight.state(t)[flight.names[0]]
        imu = simulate_imu(st, flight.gravity, None, noise_free=True)
        _, p, _ = _integrate(t, imu.gyro, imu.accel, st.rotation[0], st.position[0], st.velocity[0],
                             flight.gravity)
        errors.append(np.linalg.norm(p - st.position[-1]))
    assert 3.0 < errors[0] / errors[1] < 5.0
