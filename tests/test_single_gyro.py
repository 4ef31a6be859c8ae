"""``ml`` with the gyro-bias option: a planted gyro bias is recovered on a noise-free window (first-order model,
Forster et al.: ``C_meas = Exp(H b_g) C``, ``vel_meas = vel - Jv b_g``, ``beta_meas = beta - Jb b_g``), and the
posterior standard deviation decides the ``gyro_bias_unobservable`` status."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vifuse_cli.geometry import so3_exp
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import exact_single_window, single_truth
from vifuse_cli.solvers.single_closed_form import rotation_integrals
from vifuse_cli.solvers.single_ml import gyro_bias_jacobians, ml_method
from vifuse_cli.solvers.single_simulation import room_tags, room_trial, with_exact_integrals


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(4)
    flight = random_flight(rng, n_agents=1, duration=12.0, yaw_mode="fixed")
    return flight, flight.names[0], room_tags(rng, 6)


def plant_gyro_bias(window, bias):
    """What a gyro with the constant bias ``bias`` gives under the first-order model the solver uses: solved as a
    fixed point because the Jacobians are computed from the measured values (as the solver computes them)."""
    imu, ref = window.imu, window.reference
    b = np.asarray(bias, float)
    h = imu.rot_int_1
    h_ref = ref.rot_int_1[0]
    rot_m, vel_m, beta_m = imu.rot_1, imu.vel_1, imu.beta_1
    rref_m, vref_m, bref_m = ref.rot_1, ref.vel_1, ref.beta_1
    for _ in range(60):
        _, jb = gyro_bias_jacobians(imu.times, rot_m, vel_m, h)  # the bearing times (make_problem)
        times = np.concatenate([imu.times, ref.times[:1]])
        rots = np.concatenate([rot_m, rref_m[:1]])
        hh, _ = rotation_integrals(times, rots)
        jv_all, jb_all = gyro_bias_jacobians(times, rots, np.concatenate([vel_m, vref_m[:1]]), hh)  # reference_state
        jv_b, _ = gyro_bias_jacobians(imu.times, rot_m, vel_m, h)
        new = (so3_exp(h @ b) @ imu.rot_1, imu.vel_1 - jv_b @ b, imu.beta_1 - jb @ b,
               (so3_exp(h_ref @ b) @ ref.rot_1[0])[None], ref.vel_1 - jv_all[-1] @ b, ref.beta_1 - jb_all[-1] @ b)
        change = max(np.abs(x - y).max() for x, y in zip(new, (rot_m, vel_m, beta_m, rref_m, vref_m, bref_m),
                                                         strict=True))
        rot_m, vel_m, beta_m, rref_m, vref_m, bref_m = new
        if change < 1e-15:
            break
    return replace(window, imu=replace(imu, rot_1=rot_m, vel_1=vel_m, beta_1=beta_m),
                   reference=replace(ref, rot_1=rref_m, vel_1=vref_m, beta_1=bref_m))


def test_planted_gyro_bias_is_recovered_noise_free(scene):
    flight, agent, tags = scene
    t0, length = 5.0, 3.0
    window = with_exact_integrals(exact_single_window(flight, agent, tags, t0, length, rate=30.0), flight, t0)
    planted = np.array([2e-3, -1.5e-3, 1e-3])  # rad/s: 0.1 to 0.3 deg over the window
    biased = plant_gyro_bias(window, planted)
    truth = single_truth(flight, agent, tags, t0 + length)
    plain = ml_method(biased)  # the gyro bias ignored: the state is off
    sol = ml_method(biased, estimate_gyro_bias=True, max_iterations=200)
    assert sol.status == "ok", sol.status
    np.testing.assert_allclose(sol.gyro_bias, planted, atol=1e-8)
    np.testing.assert_allclose(sol.velocity, truth[1], atol=1e-8)
    np.testing.assert_allclose(sol.gravity, truth[2], atol=1e-8)
    np.testing.assert_allclose(sol.features, truth[0], atol=1e-8)
    assert np.abs(plain.velocity - truth[1]).max() > 1e-4  # the planted bias matters


def test_gyro_bias_status_from_the_posterior(scene):
    """Noisy window: a prior far tighter than what the bearings resolve -> gyro_bias_unobservable with the numbers;
    a loose prior -> estimated, with its posterior sd below the prior."""
    flight, agent, tags = scene
    trial = room_trial(np.random.default_rng(8), flight, agent, tags, 5.0, 3.0)
    tight = ml_method(trial.window, estimate_gyro_bias=True, gyro_bias_prior_sigma=1e-6)
    assert tight.status.startswith("gyro_bias_unobservable: sd from the window alone >= "), tight.status
    assert tight.gyro_bias is None and tight.velocity is not None
    loose = ml_method(trial.window, estimate_gyro_bias=True, gyro_bias_prior_sigma=1e-2)
    assert loose.status == "ok" and loose.gyro_bias is not None
    assert "gyro bias sd from the window alone" in loose.extra["note"]
