"""Single-agent statuses (``code: detail`` with the number): the special configurations of section VII-B3
give a status, not a guess."""

from __future__ import annotations

import re

import numpy as np
import pytest

from vifuse_cli.geometry import so3_exp
from vifuse_cli.simulate.windows import perturb_bearings
from vifuse_cli.solvers.problem import Preintegrated, SingleWindow
from vifuse_cli.solvers.single_agent import SINGLE_METHODS

G = 9.81
CODE = re.compile(r"^[a-z][a-z0-9_]*: .+")


def straight_line_window(accel_n, rate_deg=0.0, sigma=0.0, seed=0, n_features=3, length=3.0):
    """Exact window of a body with constant acceleration ``accel_n`` (in N, the body frame at tA) and a constant
    rate about a fixed axis (``rate_deg`` deg/s; 0: no rotation). Preintegration is analytic for rate 0."""
    rng = np.random.default_rng(seed)
    chi = so3_exp(np.array([0.2, -0.1, 0.0])) @ np.array([0.0, 0.0, -G])  # gravity in N
    v0 = np.array([0.4, -0.2, 0.1])
    feats = rng.uniform(-3, 3, (n_features, 3)) + np.array([4.0, 0.0, 0.0])
    t = np.arange(0.0, length + 1e-9, 1.0 / 30.0)
    axis = np.array([0.0, 0.3, 1.0]) / np.linalg.norm([0.0, 0.3, 1.0])
    rot = so3_exp(np.radians(rate_deg) * t[:, None] * axis)  # C(t) = R_N_B(t)
    pos = np.outer(t, v0) + 0.5 * np.outer(t * t, accel_n)
    f_n = np.asarray(accel_n) - chi  # specific force in N (the preintegrated values are in N: vel = f_n t)
    vel = np.outer(t, f_n)
    beta = 0.5 * np.outer(t * t, f_n)
    rays_n = feats[None] - pos[:, None, :]
    rays_b = np.einsum("nji,nkj->nki", rot, rays_n)
    rays_b /= np.linalg.norm(rays_b, axis=-1, keepdims=True)
    if sigma:
        rays_b = perturb_bearings(rays_b, sigma, rng)
    k = n_features
    idx = np.repeat(np.arange(len(t)), k)
    pre = Preintegrated(t[idx], rot[idx], vel[idx], beta[idx])
    ref = Preintegrated(t[-1:], rot[-1:], vel[-1:], beta[-1:])
    return SingleWindow(0, "a", 0, int(length * 1e9), G, tuple(map(str, range(k))),
                        np.tile(np.arange(k), len(t)).astype(np.int64), rays_b.reshape(-1, 3),
                        np.full(len(idx), sigma), pre, ref)


@pytest.mark.parametrize("sigma", [0.0, 1e-3])
@pytest.mark.parametrize("method", ["closed-form", "constrained", "bias", "ml"])
def test_constant_acceleration_without_rotation_is_a_status(method, sigma):
    """Section VII-B3: with a constant specific force in N (constant acceleration, no rotation) the camera sees the
    trajectory up to scale and the IMU a constant, so the scale is not observable: a status with the number."""
    sol = SINGLE_METHODS[method](straight_line_window([0.8, 0.3, -0.2], sigma=sigma))
    assert CODE.match(sol.status), sol.status
    assert sol.status.startswith("constant_acceleration: constant specific force in N ("), sol.status
    assert "VII-B3" in sol.status and sol.velocity is None


@pytest.mark.parametrize("method", ["closed-form", "constrained", "ml"])
def test_constant_velocity_is_a_status(method):
    sol = SINGLE_METHODS[method](straight_line_window([0.0, 0.0, 0.0], sigma=1e-3))
    assert sol.status.startswith("constant_velocity: the specific force varies by "), sol.status
    assert "property 8" in sol.status and sol.velocity is None


def test_accelerating_window_is_solved_exactly():
    """Control: the same construction with a varying specific force (rotation about a fixed axis and a constant
    N-frame force is still constant in N, so vary the acceleration instead) is not flagged."""
    w = straight_line_window([0.8, 0.3, -0.2])
    # replace the constant acceleration by a sinusoidal one: exact preintegration by quadrature of a(t)
    t = w.imu.times
    amp = np.array([0.6, -0.4, 0.3])
    chi = so3_exp(np.array([0.2, -0.1, 0.0])) @ np.array([0.0, 0.0, -G])
    v0 = np.array([0.4, -0.2, 0.1])
    om = 2.0
    pos = np.outer(t, v0) + np.outer(t / om - np.sin(om * t) / om**2, amp)  # a(t) = amp sin(om t)
    vel = np.outer((1 - np.cos(om * t)) / om, amp) - np.outer(t, chi)
    beta = np.outer(t / om - np.sin(om * t) / om**2, amp) - 0.5 * np.outer(t * t, chi)
    rng = np.random.default_rng(0)
    feats = rng.uniform(-3, 3, (3, 3)) + np.array([4.0, 0.0, 0.0])
    rays = feats[w.feature_index] - pos
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    i_end = len(t) - 1
    from dataclasses import replace

    w2 = replace(w, bearings=rays, imu=replace(w.imu, vel_1=vel, beta_1=beta),
                 reference=replace(w.reference, vel_1=vel[i_end:], beta_1=beta[i_end:]))
    for method in ("closed-form", "constrained"):
        sol = SINGLE_METHODS[method](w2)
        assert sol.status == "ok", sol.status
        t_end = t[-1]
        v_end = v0 + amp * (1 - np.cos(om * t_end)) / om
        np.testing.assert_allclose(sol.velocity, v_end, atol=1e-8)
        np.testing.assert_allclose(sol.gravity, chi, atol=1e-8)


def test_degenerate_configuration_status_from_the_condition_number():
    from vifuse_cli.solvers.single_agent import MAX_CONDITION, degenerate_status
    from vifuse_cli.solvers.single_closed_form import LinearCandidate, LinearResult

    cand = LinearCandidate(np.zeros(6), np.zeros((1, 3)))
    assert degenerate_status(LinearResult([cand], condition_number=MAX_CONDITION / 10)) is None
    status = degenerate_status(LinearResult([cand], condition_number=MAX_CONDITION * 30))
    assert status.startswith("degenerate_configuration: condition number 3.00e+08 > 1e+07") and "VII-B3" in status
    # the minimal cases' structural null direction is not a degenerate configuration
    assert degenerate_status(LinearResult([cand, cand], null_dim=1, condition_number=1e30)) is None
