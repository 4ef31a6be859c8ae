"""The batched single-agent path against the single-window methods (the same estimator, statuses included)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.single_fixtures import drop_bearings
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import exact_single_window, single_truth
from vifuse_cli.solvers.single_agent import closed_form, constrained
from vifuse_cli.solvers.single_batch import solve_batch
from vifuse_cli.solvers.single_simulation import paper_trial, room_tags, room_trial


@pytest.fixture(scope="module")
def windows():
    rng = np.random.default_rng(31)
    out = []
    for i in range(6):
        flight = random_flight(rng, n_agents=1, duration=12.0, yaw_mode="fixed")
        tags = room_tags(rng, int(rng.integers(3, 7)))
        out.append(room_trial(rng, flight, flight.names[0], tags, float(rng.uniform(4.0, 8.0)), 3.0 - 0.5 * (i % 2),
                              camera_centre=np.array([0.05, 0.0, 0.02])).window)
        if i < 2:  # noise-free windows too
            out.append(exact_single_window(flight, flight.names[0], tags, 5.0, 2.0, rate=20.0))
    # windows the fast path must hand to the single-window functions: minimal cases, too few images, hover
    for nf, no in ((1, 4), (2, 3), (1, 3)):
        out.append(paper_trial(np.random.default_rng(nf + no), nf, no, mu_a=0.3, sigma_gyro_deg=0.0, sigma_acc=0.0,
                               sigma_bearing_deg=0.0).window)
    hover = random_flight(np.random.default_rng(2), scenario="hover", n_agents=1, duration=10.0)
    out.append(exact_single_window(hover, hover.names[0], room_tags(np.random.default_rng(3), 4), 5.0, 2.0, rate=10.0))
    return out


@pytest.mark.parametrize("constrain", [False, True])
def test_batch_equals_single_window_methods(windows, constrain):
    fn = constrained if constrain else closed_form
    res = solve_batch(windows, constrain)
    assert res.single_path[-4:].all() and not res.single_path[:8].any()
    for i, w in enumerate(windows):
        ref = fn(w)
        assert res.status[i] == ref.status
        if ref.velocity is None:
            assert not np.isfinite(res.velocity[i]).any()
            continue
        scale = max(1.0, np.abs(ref.velocity).max())
        np.testing.assert_allclose(res.velocity[i], ref.velocity, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(res.gravity[i], ref.gravity, rtol=0, atol=1e-9 * 10)
        np.testing.assert_allclose(res.features[i], ref.features, rtol=0, atol=1e-9 * np.abs(ref.features).max())
        # noise-free windows: both costs are rounding noise, ~(1e-12 rad)^2 per bearing
        floor = 1e-24 * len(w.bearings)
        assert abs(res.cost[i] - ref.candidate_costs[0]) <= 1e-8 * max(ref.candidate_costs[0], 1e-30) + floor
        sol = res.solution(i)
        assert sol.extra["speed"] == pytest.approx(ref.extra["speed"], abs=1e-9)


@pytest.fixture(scope="module")
def ragged_windows():
    """Windows whose features have different numbers of bearings (the padded layout, per-window medians by a
    segmented sort), per-bearing sigmas, a feature with nearly parallel rays (the lean gate refuses it), and a
    window with a dropped feature (build_system drops it: the single path)."""
    rng = np.random.default_rng(77)
    out = []
    for i in range(5):
        flight = random_flight(rng, n_agents=1, duration=12.0)
        tags = room_tags(rng, int(rng.integers(3, 7)))
        w = room_trial(rng, flight, flight.names[0], tags, float(rng.uniform(4.0, 8.0)), 3.0,
                       camera_centre=np.array([0.05, 0.0, 0.02])).window
        w = drop_bearings(w, rng, 0.35)
        if i == 1:
            w = replace(w, sigma_rad=w.sigma_rad * rng.uniform(0.5, 2.0, len(w.sigma_rad)))
        out.append(w)
    w = out[0]
    rows = np.flatnonzero(w.feature_index == 1)
    bearings = w.bearings.copy()
    direction = w.imu.rot_1[rows[0]] @ bearings[rows[0]] + 1e-8 * rng.normal(size=(len(rows), 3))
    out.append(replace(w, bearings=_with_rows(bearings, rows, np.einsum("nji,nj->ni", w.imu.rot_1[rows], direction))))
    keep = w.feature_index != 2  # feature 2 never seen: dropped by build_system
    imu = w.imu
    out.append(replace(w, bearings=w.bearings[keep], sigma_rad=w.sigma_rad[keep], feature_index=w.feature_index[keep],
                       imu=replace(imu, times=imu.times[keep], rot_1=imu.rot_1[keep], vel_1=imu.vel_1[keep],
                                   beta_1=imu.beta_1[keep], rot_int_1=None, rot_dint_1=None)))
    return out


def _with_rows(array, rows, values):
    out = array.copy()
    out[rows] = values
    return out


@pytest.mark.parametrize("constrain", [False, True])
def test_ragged_batch_equals_single_window_methods(ragged_windows, constrain):
    fn = constrained if constrain else closed_form
    res = solve_batch(ragged_windows, constrain)
    assert not res.single_path[:5].any() and res.single_path[5:].all()
    for i, w in enumerate(ragged_windows):
        ref = fn(w)
        assert res.status[i] == ref.status
        if ref.velocity is None:
            continue
        np.testing.assert_allclose(res.velocity[i], ref.velocity, rtol=0, atol=1e-9 * max(1.0, np.abs(ref.velocity).max()))
        np.testing.assert_allclose(res.gravity[i], ref.gravity, rtol=0, atol=1e-8)
        np.testing.assert_allclose(res.features[i], ref.features, rtol=0, atol=1e-9 * np.nanmax(np.abs(ref.features)))
        assert abs(res.cost[i] - ref.candidate_costs[0]) <= 1e-8 * ref.candidate_costs[0]
        sol = res.solution(i)
        assert sol.condition_number == pytest.approx(ref.condition_number, rel=1e-6)
        if not res.single_path[i]:
            assert sol.extra["n_images"] == ref.extra["n_images"]
            assert sol.extra["gravity_norm"] == pytest.approx(ref.extra["gravity_norm"], rel=1e-12)
            if constrain:  # the same multiplier (the notes round it to 4 digits)
                assert sol.extra["note"] == ref.extra["note"]


def test_batch_noise_free_exact():
    rng = np.random.default_rng(8)
    flight = random_flight(rng, n_agents=1, duration=12.0)
    tags = room_tags(rng, 5)
    agent = flight.names[0]
    windows = [exact_single_window(flight, agent, tags, t0, 2.5, rate=12.0, camera_centre=[0.04, 0.0, -0.02])
               for t0 in (3.0, 5.0, 7.0)]
    windows[1] = drop_bearings(windows[1], rng, 0.3)
    for constrain in (False, True):
        res = solve_batch(windows, constrain)
        assert not res.single_path.any()
        for i, t0 in enumerate((3.0, 5.0, 7.0)):
            feats, vel, chi = single_truth(flight, agent, tags, t0 + 2.5)
            assert res.status[i] == "ok"
            assert max(np.abs(res.features[i] - feats).max(), np.abs(res.velocity[i] - vel).max(),
                       np.abs(res.gravity[i] - chi).max()) < 1e-8
