"""Clock-offset estimation, static-segment detection and bias estimation on simulated flights."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.errors import UsageError
from vifuse_cli.geometry import matrix_to_quat, so3_exp
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.window.bias import accel_bias_along_gravity, choose_bias, detect_static_segment, parse_bias_option
from vifuse_cli.window.clock import estimate_clock_offset, mocap_rate_magnitude

GYRO_ND, ACCEL_ND = 1.7e-4, 2.0e-3


@pytest.mark.parametrize("scenario", ["figure8", "loops"])
@pytest.mark.parametrize("offset", [0.0373, -0.0129])
def test_clock_offset_within_1ms(scenario, offset):
    rng = np.random.default_rng([len(scenario), round(offset * 1e4) + 1000])  # deterministic per case
    flight = random_flight(rng, scenario=scenario, duration=30.0)
    agent = flight.names[0]
    rate = 200.0
    t_true = np.arange(0.5, 29.5, 1 / rate)
    st = flight.state(t_true)[agent]
    gyro = st.omega_b + rng.normal(0, GYRO_ND * np.sqrt(rate), st.omega_b.shape)  # EuRoC-like white noise
    imu_t_ns = np.round((t_true - offset) * 1e9).astype(np.int64)  # t_mocap = t_imu + offset
    tm = np.arange(0.0, 30.0, 0.01)
    rot = flight.state(tm)[agent].rotation @ so3_exp(rng.normal(0, 3e-4, (len(tm), 3)))  # mocap attitude noise
    est = estimate_clock_offset(imu_t_ns, gyro, np.round(tm * 1e9).astype(np.int64), matrix_to_quat(rot))
    assert abs(est.offset_s - offset) < 1e-3, (est.offset_s - offset)
    assert est.correlation > 0.95
    assert est.offset_ns == round(est.offset_s * 1e9)


def test_mocap_rate_magnitude_of_constant_rotation():
    w = np.array([0.3, -0.2, 0.5])
    t = np.arange(0, 2, 0.01)
    q = matrix_to_quat(so3_exp(np.outer(t, w)))
    t_mid, rate = mocap_rate_magnitude(np.round(t * 1e9).astype(np.int64), q)
    np.testing.assert_allclose(rate, np.linalg.norm(w), rtol=1e-9)
    assert len(t_mid) == len(t) - 2


def _imu(flight, agent, rate, rng, gyro_bias, accel_bias):
    t = np.arange(0.0, flight.duration, 1 / rate)
    st = flight.state(t)[agent]
    g = st.omega_b + gyro_bias + rng.normal(0, GYRO_ND * np.sqrt(rate), (len(t), 3))
    f = st.specific_force_b(flight.gravity) + accel_bias + rng.normal(0, ACCEL_ND * np.sqrt(rate), (len(t), 3))
    return np.round(t * 1e9).astype(np.int64), g, f, st


def test_static_segment_and_biases_from_it():
    rng = np.random.default_rng(12)
    flight = random_flight(rng, duration=10.0, t_static=2.0, t_takeoff=2.0)
    bg, ba = np.array([0.06, -0.08, 0.02]), np.array([0.05, -0.03, 0.07])
    t_ns, g, f, st = _imu(flight, flight.names[0], 200.0, rng, bg, ba)
    seg = detect_static_segment(t_ns, g, f, flight.gravity, GYRO_ND, ACCEL_ND)
    assert seg is not None
    assert seg.start_ns == 0 and 1.5 < seg.duration_s <= 2.0
    choice = choose_bias("static", "static", seg, flight.gravity)
    # standard error of a mean of ~380 samples: 2.4e-3 / sqrt(380) = 1.2e-4 rad/s
    np.testing.assert_allclose(choice.gyro_bias, bg, atol=6e-4)
    # along gravity: with the body level, the z component; horizontal parts are not separable from tilt
    up = st.rotation[0].T @ np.array([0, 0, 1.0])
    assert abs(np.dot(choice.accel_bias, up) - np.dot(ba, up)) < 5e-3
    assert choice.gyro_source == "static" and "static segment" in choice.gyro_reason


def test_no_static_segment_falls_back_to_zero_with_a_reason():
    rng = np.random.default_rng(13)
    flight = random_flight(rng, duration=6.0, t_static=0.0, t_takeoff=0.0)  # airborne from the first sample
    t_ns, g, f, _ = _imu(flight, flight.names[0], 200.0, rng, np.zeros(3), np.zeros(3))
    seg = detect_static_segment(t_ns, g, f, flight.gravity, GYRO_ND, ACCEL_ND)
    assert seg is None
    choice = choose_bias("static", "static", seg, flight.gravity)
    assert choice.gyro_bias == (0.0, 0.0, 0.0) and choice.gyro_source == "zero"
    assert "no static segment" in choice.gyro_reason


def test_bias_options():
    assert parse_bias_option("static", "--gyro-bias") == ("static", None)
    kind, vec = parse_bias_option(" 0.01, -0.02,0.03 ", "--gyro-bias")
    assert kind == "given" and np.allclose(vec, [0.01, -0.02, 0.03])
    for bad in ("1,2", "a,b,c", "nan,0,0", ""):
        with pytest.raises(UsageError, match="--gyro-bias"):
            parse_bias_option(bad, "--gyro-bias")
    c = choose_bias("0.1,0.2,0.3", "zero", None, 9.81)
    assert c.gyro_bias == (0.1, 0.2, 0.3) and c.gyro_source == "given" and c.accel_source == "zero"
    np.testing.assert_allclose(accel_bias_along_gravity([0, 0, 9.91], 9.81), [0, 0, 0.1], atol=1e-12)
