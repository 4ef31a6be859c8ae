"""The simulator's truth: dynamically consistent, and the exact solver inputs agree with it."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.geometry import rotation_error_deg, so3_exp
from vifuse_cli.simulate.trajectory import SCENARIOS, random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window, exact_single_window, single_truth
from vifuse_cli.solvers.problem import coop_state_at_reference, relative_xi, single_state_at_reference


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_attitude_produces_the_acceleration_and_rates_match(scenario):
    flight = random_flight(np.random.default_rng(3), scenario=scenario, duration=8.0)
    dt = 0.002
    t = np.arange(0.0, 8.0, dt)
    for st in flight.state(t).values():
        # quadrotor: specific force is along the body z axis only
        f = st.specific_force_b(flight.gravity)
        np.testing.assert_allclose(f[:, :2], 0.0, atol=1e-9)
        assert np.all(f[:, 2] > 0)
        # body rates integrate (midpoint, exact exponential) to the attitude
        r = st.rotation[0].copy()
        for i in range(len(t) - 1):
            r = r @ so3_exp(0.5 * (st.omega_b[i] + st.omega_b[i + 1]) * dt)
        assert rotation_error_deg(r, st.rotation[-1]) < 0.01
        # velocity and acceleration are the derivatives of position (central differences)
        v_fd = (st.position[2:] - st.position[:-2]) / (2 * dt)
        np.testing.assert_allclose(v_fd, st.velocity[1:-1], atol=1e-4)
        # static before take-off
        still = t < 1.4
        np.testing.assert_allclose(st.velocity[still], 0.0, atol=1e-12)
        np.testing.assert_allclose(st.omega_b[still], 0.0, atol=1e-9)


def test_exact_coop_window_is_consistent_with_truth():
    flight = random_flight(np.random.default_rng(5))
    a, b = flight.names
    tags = np.array([[0.1, 0, 0.03], [-0.1, 0, 0.03]])
    w = exact_coop_window(flight, a, b, 4.0, 3.0, camera_centre_1=[0.05, 0, 0], tags_2=tags)
    p0, v0, r0 = coop_truth(flight, a, b, 4.0)
    # xi at each camera-1 time, ray to each tag, parallel to the true per-tag bearing
    xi = relative_xi(w.cam1.imu, p0, v0, r0)
    for k in range(2):
        ray = xi + np.einsum("nij,j->ni", r0 @ w.cam1.imu.rot_2, tags[k]) - w.cam1.imu.rot_1 @ [0.05, 0, 0]
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        seen = np.einsum("nij,nj->ni", w.cam1.imu.rot_1, w.cam1.tag_bearings[:, k])
        np.testing.assert_allclose(ray, seen, atol=1e-9)
    p, v, r = coop_state_at_reference(w.reference, p0, v0, r0)
    pt, vt, rt = coop_truth(flight, a, b, 7.0)
    np.testing.assert_allclose(p, pt, atol=1e-9)
    np.testing.assert_allclose(v, vt, atol=1e-9)
    assert rotation_error_deg(r, rt) < 1e-7
    assert len(w.sync_pairs) == len(w.cam1) == len(w.cam2)


def test_exact_single_window_is_consistent_with_truth():
    flight = random_flight(np.random.default_rng(6))
    lm = np.array([[2.0, 0.5, 0.0], [-1.5, 2.0, 0.0], [0.0, -3.0, 1.0]])
    agent = flight.names[0]
    w = exact_single_window(flight, agent, lm, 4.0, 2.0, rate=10.0)
    f0, v0, g0 = single_truth(flight, agent, lm, 4.0)
    f, v, g = single_state_at_reference(w.reference, f0, v0, g0)
    ft, vt, gt = single_truth(flight, agent, lm, 6.0)
    np.testing.assert_allclose(f, ft, atol=1e-9)
    np.testing.assert_allclose(v, vt, atol=1e-9)
    np.testing.assert_allclose(g, gt, atol=1e-9)
    # lambda C b = F - V t - chi t^2/2 - beta
    t = w.imu.times
    rhs = f0[w.feature_index] - np.outer(t, v0) - 0.5 * np.outer(t * t, g0) - w.imu.beta_1
    lhs = np.einsum("nij,nj->ni", w.imu.rot_1, w.bearings)
    rhs /= np.linalg.norm(rhs, axis=1, keepdims=True)
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)
