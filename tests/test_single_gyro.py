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


def test_preintegration_error_covariance_against_monte_carlo():
    """The Gauss-Markov propagation of the preintegration errors against the actual preintegrator fed noisy samples
    (white gyro and accelerometer noise, both random walks, a constant gyro-bias error): empirical covariance of
    (phi, dvel, dbeta) at two times, within the Monte Carlo error."""
    from vifuse_cli.geometry import so3_log
    from vifuse_cli.solvers.problem import ImuNoiseParams
    from vifuse_cli.solvers.single_ml import preintegration_error_covariance
    from vifuse_cli.solvers.single_simulation import preintegrate_samples

    rate, n = 200.0, 101
    dt = 1.0 / rate
    noise = ImuNoiseParams(1e-2, 2e-3, 5e-2, 5e-2, rate)  # large, so the errors dominate the round-off
    bg_var = (3e-3) ** 2
    omega = np.tile([0.3, -0.5, 0.8], (n, 1))
    force = np.tile([0.5, 0.2, 9.81], (n, 1))
    truth = preintegrate_samples(dt, omega, force, midpoint=False)
    probe = [50, 100]
    rng = np.random.default_rng(0)
    runs = 600
    errs = np.empty((runs, 9 * len(probe)))
    for r in range(runs):
        wg = np.cumsum(rng.normal(0, noise.gyro_random_walk * np.sqrt(dt), (n, 3)), axis=0)
        wa = np.cumsum(rng.normal(0, noise.accel_random_walk * np.sqrt(dt), (n, 3)), axis=0)
        white_g = rng.normal(0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
        gyro = omega + rng.normal(0, np.sqrt(bg_var), 3) + wg - wg[0] + white_g
        acc = force + wa - wa[0] + rng.normal(0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
        meas = preintegrate_samples(dt, gyro, acc, midpoint=False)
        for i, k in enumerate(probe):
            phi = so3_log(meas.rot[k] @ truth.rot[k].T)
            errs[r, 9 * i:9 * i + 9] = np.concatenate([phi, meas.vel[k] - truth.vel[k], meas.beta[k] - truth.beta[k]])
    emp = np.cov(errs.T)
    a_n = np.einsum("nij,nj->ni", truth.rot, force)
    # on the grid of every sample time (C and a at each grid time; the chain holds the previous one over an interval)
    grid = truth.times[1:]
    cov = preintegration_error_covariance(grid, truth.rot[1:], a_n[1:], noise, bg_var)
    pick = np.concatenate([9 * (k - 1) + np.arange(9) for k in probe])
    model = cov[np.ix_(pick, pick)]
    sd = np.sqrt(np.diag(model))
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), sd, rtol=0.12)
    corr_model = model / np.outer(sd, sd)
    corr_emp = emp / np.outer(sd, sd)
    assert np.abs(corr_model - corr_emp).max() < 0.15  # ~3.5 / sqrt(runs)


def test_imu_bound_reduces_to_the_bearing_only_bound_and_grows_with_imu_noise(scene):
    from vifuse_cli.solvers.problem import ImuNoiseParams
    from vifuse_cli.solvers.single_ml import cramer_rao_bound, cramer_rao_bound_imu

    flight, agent, tags = scene
    t0 = 5.0
    trial = room_trial(np.random.default_rng(9), flight, agent, tags, t0, 2.0, imu_noise=False)
    w = trial.window
    st = flight.state(np.array([round(w.t_start_ns * 1e-9, 9)]))[agent]
    r = st.rotation[0]
    truth = ((tags - st.position[0]) @ r, r.T @ st.velocity[0], r.T @ np.array([0.0, 0.0, -flight.gravity]))
    quiet = replace(w, noise=ImuNoiseParams(0.0, 0.0, 0.0, 0.0, 200.0))
    ref = cramer_rao_bound(quiet, *truth, accel_bias=True, bias_prior_sigma=0.1)
    hyb = cramer_rao_bound_imu(quiet, *truth, None, 0.0, 0.1)
    np.testing.assert_allclose(hyb, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())
    noisy = cramer_rao_bound_imu(w, *truth, None, (1e-4) ** 2, 0.1)
    assert np.all(np.diag(noisy) >= np.diag(ref) * (1 - 1e-9)) and np.trace(noisy[:3, :3]) > 1.2 * np.trace(ref[:3, :3])
