"""Window stage on real-like IMU data: vibration on the ground, short static segments, steady turns."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.vibration import motor_envelope, propeller_vibration, real_turn_on_biases
from vifuse_cli.window.bias import choose_bias, detect_static_segment

GYRO_ND, ACCEL_ND = 1.7e-4, 2.0e-3
G = 9.81


def _imu(rate: float, seed: int, t_static: float = 2.0, vibration: float = 0.0, idle: float = 0.0,
         duration: float = 6.0, f0: float = 130.0):
    rng = np.random.default_rng(seed)
    flight = random_flight(rng, duration=duration, t_static=t_static)
    t = np.arange(0.0, duration, 1 / rate)
    st = flight.state(t)[flight.names[0]]
    bg, ba = real_turn_on_biases(rng)
    g = st.omega_b + bg + rng.normal(0, GYRO_ND * np.sqrt(rate), (len(t), 3))
    f = st.specific_force_b(G) + ba + rng.normal(0, ACCEL_ND * np.sqrt(rate), (len(t), 3))
    if vibration:
        thrust = np.linalg.norm(st.acceleration - [0, 0, -G], axis=1) / G
        env = motor_envelope(t, t_static, False, idle)
        acc_v, gyro_v, _ = propeller_vibration(t, thrust, env, vibration, rng, f0)
        g, f = g + gyro_v, f + acc_v
    return np.round(t * 1e9).astype(np.int64), g, f, bg


@pytest.mark.parametrize("rate", [100.0, 200.0, 400.0])
def test_static_segment_found_with_motors_idling(rate):
    # 3 m/s^2 vibration, half of it while idling on the ground: raw accel std ~1 m/s^2 (10x the old floor)
    t_ns, g, f, bg = _imu(rate, seed=int(rate), vibration=3.0, idle=0.5)
    seg = detect_static_segment(t_ns, g, f, G, GYRO_ND, ACCEL_ND)
    assert seg is not None, "a vibrating but still drone has a static segment"
    # (the filters are clipped at the recording start: the segment may begin a few tenths of a second in)
    assert seg.kind == "vibrating" and seg.start_ns <= 0.5e9 and 1.0 <= seg.duration_s and seg.end_ns <= 2.0e9
    choice = choose_bias("static", "static", seg, G)
    np.testing.assert_allclose(choice.gyro_bias, bg, atol=1e-3)  # vibration is zero-mean
    assert "vibrating" in choice.gyro_reason


def test_plain_static_segment_is_unchanged_by_the_vibration_test():
    t_ns, g, f, bg = _imu(200.0, seed=5)
    seg = detect_static_segment(t_ns, g, f, G, GYRO_ND, ACCEL_ND)
    assert seg is not None and seg.kind == "still" and seg.start_ns == 0 and seg.duration_s <= 2.0
    np.testing.assert_allclose(seg.gyro_mean, bg, atol=6e-4)


def test_flight_without_static_segment_keeps_no_segment_even_with_vibration():
    t_ns, g, f, _ = _imu(200.0, seed=7, t_static=0.0, vibration=3.0)
    assert detect_static_segment(t_ns, g, f, G, GYRO_ND, ACCEL_ND) is None


def test_short_static_segment_is_used_and_said():
    t_ns, g, f, bg = _imu(200.0, seed=9, t_static=0.55)
    seg = detect_static_segment(t_ns, g, f, G, GYRO_ND, ACCEL_ND)
    assert seg is not None and seg.kind == "short" and 0.3 <= seg.duration_s < 1.0
    choice = choose_bias("static", "static", seg, G)
    np.testing.assert_allclose(choice.gyro_bias, bg, atol=1.5e-3)
    assert "shorter than 1 s" in choice.gyro_reason


def test_steady_turn_is_not_a_static_segment():
    # a quadrotor in a steady coordinated turn: constant body rate, constant |f| close to g
    rate = 200.0
    rng = np.random.default_rng(3)
    n = int(4 * rate)
    t_ns = np.round(np.arange(n) / rate * 1e9).astype(np.int64)
    g = np.tile([0.0, 0.0, 0.6], (n, 1)) + rng.normal(0, GYRO_ND * np.sqrt(rate), (n, 3))
    f = np.tile([0.0, 0.0, np.hypot(G, 0.6 * 0.5)], (n, 1)) + rng.normal(0, ACCEL_ND * np.sqrt(rate), (n, 3))
    assert detect_static_segment(t_ns, g, f, G, GYRO_ND, ACCEL_ND) is None


def _turning_flight(rate: float, steady: tuple[float, float], yaw_rate: float, seed: int):
    """Gyro z varies fast except for a steady turn at ``yaw_rate`` during ``steady`` (s); f = g along z."""
    rng = np.random.default_rng(seed)
    n = int(6 * rate)
    t = np.arange(n) / rate
    wz = yaw_rate + 0.4 * np.sin(3.0 * t)
    inside = (t >= steady[0]) & (t <= steady[1])
    wz[inside] = yaw_rate
    g = np.stack([np.zeros(n), np.zeros(n), wz], axis=1) + rng.normal(0, GYRO_ND * np.sqrt(rate), (n, 3))
    f = np.tile([0.0, 0.0, G], (n, 1)) + rng.normal(0, ACCEL_ND * np.sqrt(rate), (n, 3))
    return np.round(t * 1e9).astype(np.int64), g, f


def test_pause_in_flight_is_not_taken_for_a_static_segment():
    # 1.6 s of steady 0.25 rad/s yaw mid-flight: to an IMU, a gyro z bias of 0.25 rad/s
    t_ns, g, f = _turning_flight(200.0, (2.0, 3.6), 0.25, seed=1)
    assert detect_static_segment(t_ns, g, f, G, GYRO_ND, ACCEL_ND) is None
    # a short steady stretch in flight (0.6 s at 0.05 rad/s) is not trusted either
    t_ns, g, f = _turning_flight(200.0, (2.0, 2.6), 0.05, seed=2)
    assert detect_static_segment(t_ns, g, f, G, GYRO_ND, ACCEL_ND) is None


def test_accel_bias_from_single_agent_windows():
    """--accel-bias single: a 0.2 m/s^2 horizontal bias the static segment cannot see is recovered from the
    agent's own landmark windows (noise-free IMU and bearings: within a few mm/s^2)."""
    from vifuse_cli.imu.preintegration import integrate_flight
    from vifuse_cli.window.assemble import AgentImu, BearingSeries, Thresholds, window_starts
    from vifuse_cli.window.bias import BiasChoice
    from vifuse_cli.window.build import _single_accel_bias

    rate, duration = 200.0, 8.0
    flight = random_flight(np.random.default_rng(21), duration=duration, t_static=1.0)
    name = flight.names[0]
    t = np.arange(0.0, duration, 1 / rate)
    t_ns = np.round(t * 1e9).astype(np.int64)
    st = flight.state(t)[name]
    true_ba = np.array([0.2, -0.15, 0.1])
    accel = st.specific_force_b(G) + true_ba
    start = BiasChoice((0.0, 0.0, 0.0), "zero", "test", (0.0, 0.0, 0.0), "zero", "test", None)
    agent = AgentImu(name, integrate_flight(t_ns, st.omega_b, accel, np.zeros(3), np.zeros(3), jacobians=True))
    cam = _landmark_bearings(flight, name, duration, 0.0)  # sigma 0: exact, no bias prior
    starts = window_starts(int(t_ns[0]), int(t_ns[-1]), int(3e9), int(1e9))
    choice = _single_accel_bias(name, agent, cam, starts, int(3e9), "end", G, Thresholds(), start)
    assert choice.accel_source == "single" and "median of" in choice.accel_reason
    np.testing.assert_allclose(choice.accel_bias, true_ba, atol=5e-3)
    # no landmark bearings: the static choice stays, and says why
    empty = _single_accel_bias(name, agent, BearingSeries.empty(), starts, int(3e9), "end", G, Thresholds(), start)
    assert empty.accel_source == "zero" and "--accel-bias single not possible" in empty.accel_reason


def _landmark_bearings(flight, name: str, duration: float, sigma_rad: float):
    """Exact bearings at 20 Hz from ``name`` to four static landmarks, as the window stage reads them."""
    from vifuse_cli.window.assemble import BearingSeries

    landmarks = np.array([[4.0, 1.0, 0.0], [-3.0, 3.5, 1.0], [1.0, -4.0, 2.0], [-4.0, -2.0, 0.5]])
    cam_t = np.arange(0.0, duration, 0.05)
    sc = flight.state(cam_t)[name]
    ts, bs, ids = [], [], []
    for k, lm in enumerate(landmarks):
        ray = np.einsum("nji,nj->ni", sc.rotation, lm - sc.position)
        ts.append(np.round(cam_t * 1e9).astype(np.int64))
        bs.append(ray / np.linalg.norm(ray, axis=1, keepdims=True))
        ids.append(np.full(len(cam_t), str(k)))
    order = np.argsort(np.concatenate(ts), kind="stable")
    return BearingSeries(np.concatenate(ts)[order], np.concatenate(bs)[order], np.full(len(order), sigma_rad),
                         None, np.concatenate(ids)[order])


def _agent_and_landmarks(scenario: str, seed: int, accel_error=(0.0, 0.0, 0.0), vibration: float = 0.0,
                         rate: float = 200.0, duration: float = 9.0):
    """An AgentImu (noise-free IMU plus ``accel_error`` and vibration) and exact landmark bearings."""
    from vifuse_cli.imu.preintegration import integrate_flight
    from vifuse_cli.window.assemble import AgentImu

    flight = random_flight(np.random.default_rng(seed), scenario=scenario, duration=duration, t_static=1.0)
    name = flight.names[0]
    t = np.arange(0.0, duration, 1 / rate)
    t_ns = np.round(t * 1e9).astype(np.int64)
    st = flight.state(t)[name]
    gyro, accel = st.omega_b.copy(), st.specific_force_b(G) + np.asarray(accel_error)
    if vibration:
        thrust = np.linalg.norm(st.acceleration - [0, 0, -G], axis=1) / G
        acc_v, gyro_v, _ = propeller_vibration(t, thrust, motor_envelope(t, 1.0, False), vibration,
                                               np.random.default_rng(seed), 145.0)
        gyro, accel = gyro + gyro_v, accel + acc_v
    agent = AgentImu(name, integrate_flight(t_ns, gyro, accel, np.zeros(3), np.zeros(3), jacobians=True))
    cam = _landmark_bearings(flight, name, duration, 1e-3)
    return agent, cam


def _late_single_status(agent, cam) -> list[str]:
    from vifuse_cli.window.assemble import iter_single_windows, window_starts

    starts = window_starts(int(4e9), int(9e9) - 1, int(3e9), int(1e9))  # after take-off (ends at 3 s)
    return [aw.window.status for aw in iter_single_windows(agent, cam, starts, int(3e9), "end", G)]


def test_vibration_is_not_excitation():
    # hovering drift at constant velocity with 3 m/s^2 propeller vibration: still degenerate
    agent, cam = _agent_and_landmarks("hover", seed=31, vibration=3.0)
    assert _late_single_status(agent, cam) == ["no_excitation"] * 2
    # coop: two such drones
    from vifuse_cli.window.assemble import BearingSeries, iter_coop_windows, window_starts

    other, _ = _agent_and_landmarks("hover", seed=32, vibration=3.0)
    n = 120
    view = BearingSeries(np.round(np.linspace(4.0, 8.9, n) * 1e9).astype(np.int64),
                         np.tile([1.0, 0.0, 0.0], (n, 1)) + np.linspace(0, 0.01, n)[:, None] * [0, 1, 0],
                         np.full(n, 1e-3))
    starts = window_starts(int(4e9), int(9e9) - 1, int(3e9), int(1e9))
    status = [aw.window.status for aw in iter_coop_windows(agent, other, view, view, starts, int(3e9), "end", G,
                                                           int(5e6))]
    assert status == ["no_excitation"] * 2


def test_excitation_a_constant_bias_explains_is_not_excitation():
    # spinning in place with a 0.2 m/s^2 horizontal accelerometer error nobody removed: it rotates with the
    # body, looks like 0.2 m/s^2 of acceleration, and the single-agent methods would take it for the bias
    agent, cam = _agent_and_landmarks("spin", seed=33, accel_error=(0.2, -0.1, 0.0))
    statuses = _late_single_status(agent, cam)
    assert statuses == ["no_excitation"] * 2
    # and a real flight keeps its windows
    agent, cam = _agent_and_landmarks("loops", seed=34, accel_error=(0.2, -0.1, 0.0))
    assert _late_single_status(agent, cam) == ["ok"] * 2


def test_accelerometer_in_g_is_a_dataset_error(tmp_path):
    import pyarrow as pa

    from vifuse_cli.errors import DatasetError
    from vifuse_cli.window.build import _imu_arrays

    n = 400
    t = np.arange(n, dtype=np.int64) * 5_000_000
    cols = {"agent": ["alpha"] * n, "t_ns": t, "gx": np.zeros(n), "gy": np.zeros(n), "gz": np.zeros(n),
            "ax": np.zeros(n), "ay": np.zeros(n), "az": np.ones(n)}
    with pytest.raises(DatasetError, match=r"alpha: median \|accelerometer\| is 1 m/s\^2.*in g instead of m/s\^2"):
        _imu_arrays(pa.table(cols), "alpha", tmp_path / "imu.parquet", G)
    cols["az"] = np.full(n, G)
    t_out, _, _ = _imu_arrays(pa.table(cols), "alpha", tmp_path / "imu.parquet", G)
    assert len(t_out) == n


def test_gyro_bias_from_mocap_without_static_segment():
    from vifuse_cli.simulate.sensors import mocap_offset, mocap_poses
    from vifuse_cli.window.bias import gyro_bias_from_mocap

    rng = np.random.default_rng(41)
    flight = random_flight(rng, duration=7.0, t_static=0.0)
    name = flight.names[0]
    t = np.arange(0.0, 7.0, 1 / 200.0)
    st = flight.state(t)[name]
    bg = np.array([0.021, -0.017, 0.028])
    gyro = st.omega_b + bg + rng.normal(0, GYRO_ND * np.sqrt(200.0), (len(t), 3))
    mt = np.arange(0.0, 7.0, 1 / 120.0)
    t_b_m = mocap_offset(rng)
    mocap = mocap_poses(flight.state(mt)[name], np.round(mt * 1e9).astype(np.int64), t_b_m, rng)
    bias, used, spread = gyro_bias_from_mocap(np.round(t * 1e9).astype(np.int64), gyro, mocap.t_ns,
                                              mocap.quaternion_xyzw, t_b_m[:3, :3])
    assert used >= 12 and np.all(spread < 0.01)
    np.testing.assert_allclose(bias, bg, atol=2e-3)  # 1e-3 rad mocap noise over 0.5 s intervals


def test_coop_excitation_constant_biases_explain_is_not_excitation():
    # two drones on straight lines at constant speed; 0.08 m/s^2 of uncorrected horizontal bias each
    # (what is left after a real IMU's bias estimate) must not pass for relative acceleration
    from vifuse_cli.window.assemble import BearingSeries, iter_coop_windows, window_starts

    a1, _ = _agent_and_landmarks("line", seed=51, accel_error=(0.08, 0.0, 0.0))
    a2, _ = _agent_and_landmarks("line", seed=52, accel_error=(0.0, -0.08, 0.0))
    n = 120
    view = BearingSeries(np.round(np.linspace(4.0, 8.9, n) * 1e9).astype(np.int64),
                         np.tile([1.0, 0.0, 0.0], (n, 1)) + np.linspace(0, 0.05, n)[:, None] * [0, 1, 0],
                         np.full(n, 1e-3))
    starts = window_starts(int(4e9), int(9e9) - 1, int(3e9), int(1e9))
    wins = list(iter_coop_windows(a1, a2, view, view, starts, int(3e9), "end", G, int(5e6)))
    assert [w.window.status for w in wins] == ["no_excitation"] * 2
    assert all("not explainable by constant accelerometer biases" in w.diagnostics["status_detail"] for w in wins)
