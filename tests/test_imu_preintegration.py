"""Whole-flight preintegration: truth reproduction, cumulative vs direct, scan and interval model."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.geometry import quat_to_matrix, rotation_error_deg, so3_exp
from vifuse_cli.imu.preintegration import (
    integrate_flight,
    integrate_window_direct,
    quat_exp,
    quat_multiply,
    quat_prefix_product,
)
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import preintegrated_truth


def _ideal_imu(flight, agent, rate, duration, jitter=0.0, rng=None):
    t = np.arange(0.0, duration, 1.0 / rate)
    if jitter:
        t = t + rng.uniform(-jitter, jitter, t.shape) / rate
        t[0] = 0.0
    t_ns = np.round(t * 1e9).astype(np.int64)
    st = flight.state(t_ns * 1e-9)[agent]
    return t_ns, st.omega_b, st.specific_force_b(flight.gravity)


@pytest.mark.parametrize("rate", [200.0, 400.0])
def test_noise_free_imu_reproduces_truth_over_3s(rate):
    rng = np.random.default_rng(11)
    flight = random_flight(rng, scenario="loops", duration=16.0, yaw_mode="face")
    agent = flight.names[1]
    t_ns, gyro, accel = _ideal_imu(flight, agent, rate, 16.0)
    pre = integrate_flight(t_ns, gyro, accel)
    worst_pos, worst_vel, worst_rot = 0.0, 0.0, 0.0
    for t_start in (4.0123, 8.5, 12.777):
        times = t_start + np.sort(rng.uniform(0.0, 3.0, 60))  # bearing times between IMU samples
        times[-1] = t_start + 3.0
        q, gamma, beta = pre.window(round(t_start * 1e9), np.round(times * 1e9).astype(np.int64))
        truth = preintegrated_truth(flight, [agent], round(t_start * 1e9) * 1e-9, np.round(times * 1e9) * 1e-9)
        worst_pos = max(worst_pos, np.abs(beta - truth.beta_1).max())
        worst_vel = max(worst_vel, np.abs(gamma - truth.vel_1).max())
        worst_rot = max(worst_rot, rotation_error_deg(quat_to_matrix(q), truth.rot_1).max())
        assert np.abs(beta).max() > 10.0  # gravity makes beta tens of metres: the test is not vacuous
    assert worst_pos < 1e-3, worst_pos
    assert worst_rot < 0.01, worst_rot
    assert worst_vel < 1e-3, worst_vel


def test_cumulative_matches_direct_window_integration():
    rng = np.random.default_rng(5)
    flight = random_flight(rng, scenario="figure8", duration=60.0)
    agent = flight.names[0]
    t_ns, gyro, accel = _ideal_imu(flight, agent, 200.0, 60.0, jitter=0.3, rng=rng)  # irregular sampling
    gyro = gyro + rng.normal(0, 0.01, gyro.shape) + [0.02, -0.01, 0.03]
    accel = accel + rng.normal(0, 0.05, accel.shape)
    bias_g, bias_a = np.array([0.02, -0.01, 0.03]), np.array([0.1, 0.0, -0.05])
    pre = integrate_flight(t_ns, gyro, accel, gyro_bias=bias_g, accel_bias=bias_a)
    assert len(pre) > 4096  # the blocked scan path is exercised
    for t_start in (0.0004, 21.3, 55.05):
        ts = round(t_start * 1e9)
        te = np.sort(rng.integers(ts, ts + 3_000_000_000, 40))
        q, gamma, beta = pre.window(ts, te)
        rot_d, vel_d, beta_d = integrate_window_direct(t_ns, gyro, accel, ts, te, bias_g, bias_a)
        assert np.abs(quat_to_matrix(q) - rot_d).max() < 1e-9
        assert np.abs(gamma - vel_d).max() <= 1e-9 * np.abs(vel_d).max()
        assert np.abs(beta - beta_d).max() <= 1e-9 * np.abs(beta_d).max()


def test_prefix_product_matches_sequential_both_paths():
    rng = np.random.default_rng(2)
    for n in (1, 2, 37, 4096, 4097, 20_001):
        inc = quat_exp(rng.normal(size=(n, 3)) * 0.3)
        seq = np.empty_like(inc)
        seq[0] = inc[0]
        for i in range(1, n):
            seq[i] = quat_multiply(seq[i - 1], inc[i])
        np.testing.assert_allclose(quat_prefix_product(inc), seq, atol=1e-13)


def test_quat_exp_matches_rodrigues_at_all_angles():
    rng = np.random.default_rng(4)
    for scale in (1e-9, 1e-3, 0.099, 0.101, 1.0, 3.0):
        v = rng.normal(size=(200, 3)) * scale
        np.testing.assert_allclose(quat_to_matrix(quat_exp(v)), so3_exp(v), atol=1e-14)


def test_linear_rate_about_fixed_axis_is_exact_between_samples():
    """A rate growing linearly about a fixed axis is inside the interval model: exact rotation."""
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    alpha = 0.7  # rad/s^2
    t_ns = np.arange(0, 2_000_000_001, 5_000_000, dtype=np.int64)
    t = t_ns * 1e-9
    gyro = np.outer(alpha * t, axis)
    accel = np.tile([0.0, 0.0, 9.81], (len(t), 1))
    pre = integrate_flight(t_ns, gyro, accel)
    te = np.array([1_234_567_891, 1_999_999_999, 777], dtype=np.int64)
    q, _, _, _ = pre.evaluate(te)
    np.testing.assert_allclose(quat_to_matrix(q), so3_exp(np.outer(alpha * (te * 1e-9) ** 2 / 2, axis)), atol=1e-12)


def test_evaluation_is_continuous_and_equals_samples_at_sample_times():
    rng = np.random.default_rng(8)
    n = 500
    t_ns = np.cumsum(rng.integers(2_000_000, 3_000_000, n)).astype(np.int64)
    pre = integrate_flight(t_ns, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) + [0, 0, 9.8])
    q, s1, s2, _ = pre.evaluate(t_ns[1:-1])
    np.testing.assert_allclose(q, pre.quat.T[1:-1], atol=1e-14)
    np.testing.assert_allclose(s1, pre.s1.T[1:-1], atol=1e-12)
    np.testing.assert_allclose(s2, pre.s2.T[1:-1], atol=1e-12)
    # just before a sample, the partial-interval integral approaches the sample value
    q2, s1b, s2b, _ = pre.evaluate(t_ns[1:-1] - 1)
    assert np.abs(s2b - pre.s2.T[1:-1]).max() < 1e-7


def test_gyro_and_accel_bias_are_subtracted_before_the_pass():
    rng = np.random.default_rng(9)
    n = 3000
    t_ns = np.arange(n, dtype=np.int64) * 2_500_000
    w, f = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    bg, ba = np.array([0.05, -0.02, 0.01]), np.array([0.2, 0.1, -0.3])
    ref = integrate_flight(t_ns, w, f)
    biased = integrate_flight(t_ns, w + bg, f + ba, gyro_bias=bg, accel_bias=ba)
    te = np.array([1_000_000_000, 5_001_234_567], dtype=np.int64)
    for x, y in zip(ref.window(200_000_000, te), biased.window(200_000_000, te), strict=True):
        np.testing.assert_allclose(x, y, atol=1e-11)


def test_rejects_non_increasing_times():
    with pytest.raises(ValueError, match="strictly increase"):
        integrate_flight(np.array([0, 5, 5, 9]), np.zeros((4, 3)), np.zeros((4, 3)))


def test_bias_jacobians_predict_the_effect_of_an_accel_bias():
    """H and G are exact derivatives of gamma and beta w.r.t. a constant accelerometer bias (linear)."""
    rng = np.random.default_rng(10)
    n = 6000
    t_ns = np.cumsum(rng.integers(2_400_000, 2_600_000, n)).astype(np.int64)
    w, f = rng.normal(size=(n, 3)) * 0.5, rng.normal(size=(n, 3)) + [0, 0, 9.8]
    b_a = np.array([0.3, -0.2, 0.5])
    plain = integrate_flight(t_ns, w, f, jacobians=True)
    shifted = integrate_flight(t_ns, w, f + b_a)
    ts = int(t_ns[1000] + 1_234_567)
    te = np.sort(rng.integers(ts, ts + 3_000_000_000, 25))
    h, g = plain.bias_jacobians(ts, te)
    _, gamma0, beta0 = plain.window(ts, te)
    _, gamma1, beta1 = shifted.window(ts, te)
    np.testing.assert_allclose(gamma1 - gamma0, h @ b_a, atol=1e-9)
    np.testing.assert_allclose(beta1 - beta0, g @ b_a, atol=1e-9)
    # H = integral of C: against the trapezoid of the window rotations at the samples (sample-aligned window)
    k0 = 1000
    te2 = t_ns[k0:k0 + 400]
    h2, _ = plain.bias_jacobians(int(t_ns[k0]), te2)
    q2, _, _ = plain.window(int(t_ns[k0]), te2)
    c2 = quat_to_matrix(q2)
    dt = np.diff(te2) * 1e-9
    trap = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(0.5 * dt[:, None, None] * (c2[1:] + c2[:-1]), axis=0)])
    np.testing.assert_allclose(h2, trap, atol=1e-12)
    with pytest.raises(ValueError, match="jacobians"):
        shifted.bias_jacobians(ts, te)
