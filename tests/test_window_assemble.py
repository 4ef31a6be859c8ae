"""Pure window assembly (arrays in, windows out): statuses with their numbers, sync pairs, diagnostics."""

from __future__ import annotations

import numpy as np

from vifuse_cli.geometry import quat_to_matrix
from vifuse_cli.imu.preintegration import integrate_flight
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.window.assemble import (
    AgentImu,
    BearingSeries,
    bearing_spread_deg,
    coop_window,
    iter_coop_windows,
    relative_acceleration_bounds,
    single_window,
    sync_pairs,
    window_starts,
)

S = 1_000_000_000


def _agents(seed=1, duration=10.0, rate=200.0, drop=None, scenario="loops"):
    rng = np.random.default_rng(seed)
    flight = random_flight(rng, scenario=scenario, duration=duration, t_static=0.5, t_takeoff=2.0)
    t = np.arange(0.0, duration, 1 / rate)
    st = flight.state(t)
    t_ns = np.round(t * 1e9).astype(np.int64)
    out = []
    for n in flight.names:
        keep = np.ones(len(t), bool)
        if drop is not None and n == flight.names[1]:
            keep[(t > drop[0]) & (t < drop[1])] = False
        out.append(AgentImu(n, integrate_flight(t_ns[keep], st[n].omega_b[keep], st[n].specific_force_b(9.81)[keep])))
    return flight, out


def _series(t0, t1, n, rng, directions=None):
    t = np.sort(rng.integers(t0, t1, n))
    b = rng.normal(size=(n, 3)) if directions is None else directions
    return BearingSeries(t, b / np.linalg.norm(b, axis=1, keepdims=True), np.full(n, 1e-3))


def test_status_ok_too_few_and_reference_at_start():
    flight, (a1, a2) = _agents()
    rng = np.random.default_rng(0)
    cam = _series(4 * S, 7 * S, 60, rng)
    ok = coop_window(0, 4 * S, 7 * S, 4 * S, a1, a2, cam, None, 9.81, 5_000_000)
    assert ok.diagnostics["status"] == "ok" and ok.window.status == "ok" and ok.window.cam2 is None
    np.testing.assert_allclose(ok.window.reference.rot_1[0], np.eye(3), atol=1e-15)  # --at start: C(tA) = I
    np.testing.assert_allclose(ok.window.reference.beta_2[0], 0.0, atol=1e-15)
    few = coop_window(1, 4 * S, 7 * S, 7 * S, a1, a2, cam.between(4 * S, 4 * S + 200_000_000), None, 9.81, 5_000_000)
    assert few.diagnostics["status"] == "too_few_bearings"
    assert few.diagnostics["status_value"] == len(cam.between(4 * S, 4 * S + 200_000_000)) < 8
    assert "< 8" in few.diagnostics["status_detail"]


def test_collinear_bearings_in_the_window_frame():
    flight, (a1, a2) = _agents()
    rng = np.random.default_rng(1)
    t = np.sort(rng.integers(4 * S, 7 * S, 60))
    q, _, _ = a1.flight.window(4 * S, t)
    fixed = np.array([0.6, 0.0, 0.8])
    b = np.einsum("nji,j->ni", quat_to_matrix(q), fixed)  # C_1^T m: always the same direction in N1
    aw = coop_window(0, 4 * S, 7 * S, 7 * S, a1, a2, BearingSeries(t, b, np.full(60, 1e-3)), None, 9.81, 5_000_000)
    assert aw.diagnostics["status"] == "collinear"
    assert aw.diagnostics["bearing_spread_1_deg"] < 1e-5


def test_gap_and_no_imu():
    flight, (a1, a2) = _agents(drop=(5.0, 5.3))
    rng = np.random.default_rng(2)
    cam = _series(4 * S, 7 * S, 60, rng)
    gap = coop_window(0, 4 * S, 7 * S, 7 * S, a1, a2, cam, None, 9.81, 5_000_000)
    assert gap.diagnostics["status"] == "gap_in_imu" and abs(gap.diagnostics["status_value"] - 0.3) < 1e-9
    outside = coop_window(1, 8 * S, 11 * S, 11 * S, a1, a2, _series(8 * S, 11 * S, 60, rng), None, 9.81, 5_000_000)
    assert outside.diagnostics["status"] == "no_imu" and "covers" in outside.diagnostics["status_detail"]
    fine = coop_window(2, 1 * S, 4 * S, 4 * S, a1, a2, _series(S, 4 * S, 60, rng), None, 9.81, 5_000_000)
    assert fine.diagnostics["imu_max_gap_s"] == 0.005


def test_iterating_a_flight_gives_every_window_once():
    flight, (a1, a2) = _agents(duration=10.0)
    rng = np.random.default_rng(3)
    starts = window_starts(0, a1.flight.t_end_ns, 3 * S, S // 2)
    assert starts[-1] + 3 * S <= a1.flight.t_end_ns < starts[-1] + 3 * S + S // 2
    cam1, cam2 = _series(0, 10 * S, 300, rng), _series(0, 10 * S, 300, rng)
    wins = list(iter_coop_windows(a1, a2, cam1, cam2, starts, 3 * S, "end", 9.81, 2_000_000))
    assert [w.window.window_id for w in wins] == list(range(len(starts)))
    for w in wins:
        t = w.window.cam1.times
        assert t.min() >= 0 and t.max() <= 3.0
        assert len(w.window.cam1) == np.sum((cam1.t_ns >= w.window.t_start_ns) & (cam1.t_ns <= w.window.t_start_ns + 3 * S))


def test_epoch_time_stamps():
    """Real recordings are stamped in epoch nanoseconds (~1.7e18): no float64 round trip of absolute times."""
    flight, (a1, a2) = _agents(duration=8.0)
    epoch = 1_700_000_000_003_510_843
    shifted = [AgentImu(a.name, integrate_flight(a.flight.t_ns + epoch, a.flight.gyro.T, flight.state(
        a.flight.t_ns * 1e-9)[a.name].specific_force_b(9.81))) for a in (a1, a2)]
    rng = np.random.default_rng(7)
    t0, t1 = epoch + 4 * S, shifted[0].flight.t_end_ns
    cam = _series(t0, t1, 60, rng)
    aw = coop_window(0, t0, t1, t1, shifted[0], shifted[1], cam, None, 9.81, 5_000_000)
    ref = coop_window(0, 4 * S, t1 - epoch, t1 - epoch, a1, a2,
                      BearingSeries(cam.t_ns - epoch, cam.bearings, cam.sigma_rad), None, 9.81, 5_000_000)
    assert aw.diagnostics["status"] == "ok"
    np.testing.assert_allclose(aw.window.cam1.imu.beta_2, ref.window.cam1.imu.beta_2, atol=1e-9)
    np.testing.assert_array_equal(aw.window.cam1.imu.times, ref.window.cam1.imu.times)


def test_sync_pairs_mutual_nearest_within_tolerance():
    t1 = np.array([0, 100, 200, 300, 400], dtype=np.int64)
    t2 = np.array([3, 96, 150, 155, 420, 1000], dtype=np.int64)
    pairs = sync_pairs(t1, t2, 5)
    assert pairs.tolist() == [[0, 0], [1, 1]]
    assert sync_pairs(t1, np.zeros(0, np.int64), 5).shape == (0, 2)
    assert sync_pairs(t1, np.array([201], dtype=np.int64), 5).tolist() == [[2, 0]]


def test_relative_acceleration_bounds_contain_the_truth():
    rng = np.random.default_rng(4)
    up1, up2 = np.array([0, 0, 1.0]), np.array([0, 0, 1.0])
    acc1 = rng.normal(size=(30, 3))
    yaw = 0.7
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    acc2_world = rng.normal(size=(30, 3))
    acc2 = acc2_world @ rz  # agent 2's frame is yawed by 0.7 rad: a_2 in its frame = Rz^T a_W
    true_mean = np.linalg.norm(acc2_world - acc1, axis=1).mean()
    lower, upper, minimum = relative_acceleration_bounds(acc1, up1, acc2, up2, headings=720)
    assert lower <= true_mean + 1e-9 and true_mean <= upper + 1e-9
    assert minimum <= lower
    # identical motion: zero relative acceleration at the right heading
    lower0, _, _ = relative_acceleration_bounds(acc1, up1, acc1 @ rz, up2, headings=720)
    assert lower0 < 0.02


def test_bearing_spread():
    assert bearing_spread_deg(np.tile([0, 0, 1.0], (10, 1))) == 0.0
    d = np.array([[np.sin(0.1), 0, np.cos(0.1)], [-np.sin(0.1), 0, np.cos(0.1)]])
    assert abs(bearing_spread_deg(d) - np.degrees(0.1)) < 1e-9


def test_single_window_statuses():
    flight, (a1, _) = _agents()
    rng = np.random.default_rng(5)
    t = np.sort(rng.integers(4 * S, 7 * S, 40))
    ids = np.array(["a", "b"] * 20)
    b = rng.normal(size=(40, 3))
    cam = BearingSeries(t, b / np.linalg.norm(b, axis=1, keepdims=True), np.full(40, 1e-3), None, ids)
    aw = single_window(0, 4 * S, 7 * S, 7 * S, a1, cam, 9.81)
    assert aw.diagnostics["status"] == "ok" and aw.window.feature_ids == ("a", "b")
    assert (np.array(aw.window.feature_index) == np.tile([0, 1], 20)).all()
    few = single_window(1, 4 * S, 7 * S, 7 * S, a1, cam.between(4 * S, t[2]), 9.81)
    assert few.diagnostics["status"] == "too_few_bearings"
