"""The batched single-agent path against the single-window methods (the same estimator, statuses included)."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import exact_single_window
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
