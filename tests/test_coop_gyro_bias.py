"""Cooperative ml with each drone's gyro bias as unknowns (robustness_findings F3: no static segment).

The planted biases go in through vifuse_cli.imu.gyro_bias.rebias_grid with the opposite sign (the gyro read
``w + b``: the window's preintegration re-integrated for a bias ``b`` higher), the model the solver relinearizes
with, which is a group action (removing ``b`` again is exact to rounding); how far that grid model is from a truly
biased gyro is measured separately against a 4 kHz integration of the flight's rates (imu.preintegration).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.test_coop_bias import _errors
from vifuse_cli.geometry import quat_to_matrix, so3_exp, so3_log
from vifuse_cli.imu.gyro_bias import rebias_grid
from vifuse_cli.imu.preintegration import integrate_flight
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window
from vifuse_cli.solvers.coop_imu_modes import _grid
from vifuse_cli.solvers.coop_ml import (
    GYRO_BIAS_PRIOR_SIGMA,
    GYRO_RESIDUAL_SIGMA,
    BiasColumns,
    bias_integrals,
    gyro_bias_sources_unknown,
    rebias_window,
    solve_ml,
    with_biases,
)
from vifuse_cli.solvers.problem import ImuNoiseParams
from vifuse_cli.solvers.single_ml import gyro_bias_jacobians

OBS, TGT = "drone0", "drone1"
LEVER = dict(camera_centre_1=[0.06, 0.01, 0.03], camera_centre_2=[0.05, -0.02, 0.02],
             tags_1=[[0.0, 0.1, 0.03], [0.0, -0.1, 0.03]], tags_2=[[0.1, 0.0, 0.02], [-0.1, 0.0, 0.02]])
SILENT = ImuNoiseParams(0.0, 0.0, 0.0, 0.0, 200.0)
EUROC = ImuNoiseParams(1.7e-4, 2e-5, 2.0e-3, 3.0e-3, 200.0)
# turn-on gyro biases of the robustness variant's size (simulate --imu-profile real: 0.015-0.03 rad/s per axis)
GYRO = np.array([[0.02, -0.025, 0.015], [-0.018, 0.03, 0.022]])


@pytest.fixture(scope="module")
def flight():
    return random_flight(np.random.default_rng(11))


def _biased_gyro_windows(flight, agent: str, t0: float, grid: np.ndarray, bias: np.ndarray):
    """(C, gamma, beta) on ``grid`` (s from t0) of an exact and of a biased gyro (rates + bias), both integrated
    from the flight's rates and specific force at 4 kHz (imu.preintegration, 4th-order Magnus)."""
    t = np.arange(0.0, 10.0, 1.0 / 4000.0)
    st = flight.state(t)[agent]
    force = st.specific_force_b(flight.gravity)
    t_ns = np.round(t * 1e9).astype(np.int64)
    grid_ns = np.round((t0 + grid) * 1e9).astype(np.int64)
    out = []
    for gyro in (st.omega_b, st.omega_b + bias):
        q, gamma, beta = integrate_flight(t_ns, gyro, force).window(round(t0 * 1e9), grid_ns)
        out.append((quat_to_matrix(q), gamma, beta))
    return out


def test_rebias_grid_identity_inverse_and_composition(flight):
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, noise=SILENT, **LEVER)
    times, rots, vels = _grid(w)
    betas = np.concatenate([np.zeros((1, 3)), w.cam1.imu.beta_1, w.reference.beta_1])
    betas = betas[np.unique(np.concatenate([[0.0], w.cam1.imu.times, w.reference.times]), return_index=True)[1]]
    base = (rots[0], vels[0], betas)
    b = GYRO[0]
    for x, y in zip(rebias_grid(times, *base, np.zeros(3)), base, strict=True):
        np.testing.assert_array_equal(x, y)
    there = rebias_grid(times, *base, b)
    back = rebias_grid(times, *there, -b)
    twice = rebias_grid(times, *rebias_grid(times, *base, 0.4 * b), 0.6 * b)
    for x, y in zip(back, base, strict=True):
        assert np.abs(x - y).max() < 1e-12 * max(1.0, np.abs(y).max())
    for x, z in zip(there, twice, strict=True):
        assert np.abs(x - z).max() < 1e-12 * max(1.0, np.abs(x).max())
    assert np.abs(there[2] - betas).max() > 0.1  # the bias matters: decimetres over 3 s


def test_rebias_grid_against_a_biased_gyro(flight):
    """The grid model at the 30 Hz bearing times against the preintegration of a truly biased gyro (4 kHz), and
    the first-order model (C <- Exp(-H b) C, gamma + Jv b, beta + Jb b) it replaces: measured rebias 4.6e-6 rad,
    6.4e-5 m/s, 8.1e-5 m; first order 2.7e-4 rad, 0.054 m/s, 0.040 m (b = 0.02-0.03 rad/s, 3 s)."""
    t0, grid = 5.0, np.arange(0.0, 3.0 + 1e-9, 1.0 / 30.0)
    b = np.array([0.02, -0.03, 0.015])
    (c_t, g_t, b_t), (c_m, g_m, b_m) = _biased_gyro_windows(flight, OBS, t0, grid, b)
    c_r, g_r, b_r = rebias_grid(grid, c_m, g_m, b_m, b)
    rot_err = float(np.abs(so3_log(np.swapaxes(c_r, 1, 2) @ c_t)).max())
    vel_err, beta_err = float(np.abs(g_r - g_t).max()), float(np.abs(b_r - b_t).max())
    h, _ = bias_integrals(grid, c_m)
    jv, jb = gyro_bias_jacobians(grid, c_m, g_m, h)
    first = (float(np.abs(so3_log(np.swapaxes(so3_exp(-(h @ b)) @ c_m, 1, 2) @ c_t)).max()),
             float(np.abs(g_m + jv @ b - g_t).max()), float(np.abs(b_m + jb @ b - b_t).max()))
    print("rebias", rot_err, vel_err, beta_err, "first order", first)
    assert rot_err < 2e-5 and vel_err < 3e-4 and beta_err < 3e-4
    assert vel_err < 0.01 * first[1] and beta_err < 0.01 * first[2]


def test_gyro_columns_are_the_derivative_of_the_grid_model(flight):
    """with_biases' gyro columns (first order, trapezoid) against central differences of rebias_window: the
    columns' theta / gamma / beta over one unit of z agree to the quadrature's ~1e-3 relative."""
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, noise=SILENT, **LEVER)
    sigma = (0.05, 0.04)
    modes = with_biases(w, None, BiasColumns(gyro_sigma=sigma))
    assert modes.nz == 3 and modes.n_gyro == 3 and modes.prior_mean is None
    eps = 1e-6
    for agent in (0, 1):
        for axis in range(3):
            d = np.zeros((2, 3))
            d[agent, axis] = eps * sigma[agent]
            plus, minus = rebias_window(w, -d), rebias_window(w, d)  # a bias +d lower / higher: z = -/+ eps
            tag = "12"[agent]
            rp, rm = getattr(plus.reference, "rot_" + tag)[0], getattr(minus.reference, "rot_" + tag)[0]
            theta = so3_log(rp @ rm.T) / (2 * eps)
            gamma = (getattr(plus.reference, "vel_" + tag)[0] - getattr(minus.reference, "vel_" + tag)[0]) / (2 * eps)
            beta = (getattr(plus.reference, "beta_" + tag)[0] - getattr(minus.reference, "beta_" + tag)[0]) / (2 * eps)
            # the column: corrections for z = +1 are those of a bias sigma higher, i.e. rebias by +sigma: minus
            th_c, ga_c, be_c = (x[agent][-1, :, axis] for x in (modes.theta, modes.gamma, modes.beta))
            for fd, col in ((theta, th_c), (gamma, ga_c), (beta, be_c)):
                np.testing.assert_allclose(-fd, col, rtol=2e-3, atol=1e-3 * np.abs(col).max())


@pytest.mark.parametrize("two", [True, False])
def test_planted_gyro_bias_recovered_exactly(flight, two):
    """Noise-free window, both drones' gyros biased by 0.015-0.03 rad/s: P, V, R and both biases to 1e-8 with
    the relinearized bias unknowns (a wide prior: the MAP is the exact answer to prior / information); without
    them the state is percent off; the first solve alone (first order) is not exact."""
    t0, length = 5.0, 3.0
    w = exact_coop_window(flight, OBS, TGT, t0, length, rate_2=30.0 if two else None, noise=SILENT, **LEVER)
    wb = rebias_window(w, -GYRO)
    truth = coop_truth(flight, OBS, TGT, t0 + length)
    sol = solve_ml(wb, gyro_bias=True, accel_bias=False, gyro_bias_prior_sigma=1e3)
    assert sol.status == "ok", sol.status
    assert max(_errors(sol, truth)) < 1e-8, _errors(sol, truth)
    np.testing.assert_allclose(sol.extra["gyro_bias_1"], GYRO[0], atol=1e-8)
    np.testing.assert_allclose(sol.extra["gyro_bias_2"], GYRO[1], atol=1e-8)
    np.testing.assert_allclose(sol.gyro_bias, truth[2] @ GYRO[1] - GYRO[0], atol=1e-8)
    assert 2 < sol.extra["gyro_relinearizations"] <= 6
    steps = sol.extra["gyro_bias_steps"]
    assert steps[0] > 0.01 and steps[1] > 1e-5  # the first-order step misses by ~3 % of the bias
    without = solve_ml(wb, gyro_bias=False, accel_bias=False)
    assert max(_errors(without, truth)) > 1e-3, _errors(without, truth)


def test_planted_gyro_and_accel_biases_recovered_exactly(flight):
    """Both biases of both drones (accelerometer biases of coop_bias's tests), two cameras: exact to 1e-8. The
    accelerometer bias is planted on the true rotations, then the gyro bias (a biased gyro integrates the biased
    specific force with its own rotations: removing the gyro bias restores the accelerometer-biased window)."""
    from test_coop_bias import BIAS_1, BIAS_2, plant_bias

    t0, length = 5.0, 3.0
    w = exact_coop_window(flight, OBS, TGT, t0, length, noise=SILENT, **LEVER)
    wb = rebias_window(plant_bias(w, (BIAS_1, BIAS_2)), -GYRO)
    truth = coop_truth(flight, OBS, TGT, t0 + length)
    sol = solve_ml(wb, gyro_bias=True, accel_bias=True, gyro_bias_prior_sigma=1e3, accel_bias_prior_sigma=1e3)
    assert sol.status == "ok", sol.status
    assert max(_errors(sol, truth)) < 1e-8, _errors(sol, truth)
    np.testing.assert_allclose(np.stack([sol.extra["gyro_bias_1"], sol.extra["gyro_bias_2"]]), GYRO, atol=1e-8)
    np.testing.assert_allclose(sol.extra["accel_bias_1"], BIAS_1, atol=1e-6)
    np.testing.assert_allclose(sol.extra["accel_bias_2"], BIAS_2, atol=1e-6)


@pytest.mark.parametrize("sources,expected", [
    ((None, None), (False, False)), (("gyro=static;accel=zero", "gyro=static;accel=zero"), (False, False)),
    (("gyro=zero;accel=zero", "gyro=static;accel=given"), (True, False)),
    (("gyro=mocap;accel=single", "gyro=zero;accel=single"), (False, True)),
    (("gyro=zero;accel=zero", "gyro=zero;accel=zero"), (True, True))])
def test_auto_follows_the_window_gyro_source(flight, sources, expected):
    """``gyro_bias="auto"`` (the default): the unknowns join when a drone's source is ``gyro=zero``, with the
    turn-on prior for that drone and the static-segment residual prior for the other."""
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, noise=SILENT, **LEVER)
    diag = {f"bias_source_{i}": s for i, s in zip("12", sources, strict=True) if s is not None}
    w = dataclasses.replace(w, diagnostics=diag)
    assert gyro_bias_sources_unknown(w) == expected
    planted = GYRO * np.array(expected, float)[:, None]  # the drone with a supplied bias has none left
    sol = solve_ml(rebias_window(w, -planted), accel_bias=False)
    assert sol.extra["gyro_bias_estimated"] is any(expected)
    assert (sol.gyro_bias is not None) is any(expected)
    if any(expected):
        sigmas = [GYRO_BIAS_PRIOR_SIGMA if e else GYRO_RESIDUAL_SIGMA for e in expected]
        assert sol.extra["gyro_relinearizations"] >= 2
        for i, s in zip((1, 2), sigmas, strict=True):  # an unknown drone's bias is found; the other one held near 0
            b = sol.extra[f"gyro_bias_{i}"]
            assert np.abs(b - planted[i - 1]).max() < (2e-3 if s == GYRO_BIAS_PRIOR_SIGMA else 1e-4), b


def test_noisy_window_bias_within_its_sd_and_variance_test_quiet(flight):
    """EuRoC-like IMU errors (coop_crb's error model, as bench_coop_bias), 1.1 mrad bearings, planted 0.015-0.03
    rad/s gyro biases: with the unknowns the variance-component test keeps the stated IMU noise (factors 1) and
    the biases are within 4 of their reported sd; without them the unmodelled bias is taken for IMU noise."""
    from vifuse_cli.solvers.coop_crb import apply_imu_errors, truth_imu_model

    rng = np.random.default_rng(5)
    t0, length = 5.0, 3.0
    w = exact_coop_window(flight, OBS, TGT, t0, length, sigma_rad=1.1e-3, rng=rng, noise=EUROC, **LEVER)
    models = tuple(truth_imu_model(flight, a, t0, length, EUROC, 300.0) for a in (OBS, TGT))
    w = apply_imu_errors(w, models, tuple(m.sample(rng) for m in models))
    wb = rebias_window(w, -GYRO)
    truth = coop_truth(flight, OBS, TGT, t0 + length)
    sol = solve_ml(wb, gyro_bias=True, accel_bias=False)
    assert sol.status == "ok", sol.status
    assert sol.extra["imu_noise_factors"] == (1.0, 1.0)
    for i in (1, 2):
        err = np.asarray(sol.extra[f"gyro_bias_{i}"]) - GYRO[i - 1]
        sd = np.asarray(sol.extra[f"gyro_bias_sd_{i}"])
        assert np.all(sd > 0) and np.all(sd < 0.01) and np.all(np.abs(err) < 4 * sd), (err, sd)
    cov = np.asarray(sol.covariance)
    e = np.concatenate([sol.position - truth[0], sol.velocity - truth[1], so3_log(truth[2] @ sol.rotation.T)])
    assert float(e @ np.linalg.solve(cov, e)) < 30.0  # chi2(9) 0.9995 quantile: 29.7
    without = solve_ml(wb, gyro_bias=False, accel_bias=False)
    assert without.status != "ok" or max(without.extra["imu_noise_factors"]) > 3.0, without.status
    print("with", _errors(sol, truth), "without", without.status, without.extra.get("imu_noise_factors"))


def test_solutions_row_carries_the_relative_gyro_bias(flight):
    """The solutions table's ``bg`` columns (schema slot "gyro bias when refined") hold coop ml's relative gyro bias
    ``R b_2 - b_1`` in B1 at t_ref, as ``ba`` holds the relative accelerometer bias; without the unknowns they are
    absent (null)."""
    from vifuse_cli.solvers.dataset import solution_row

    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, noise=SILENT, **LEVER)
    w = dataclasses.replace(rebias_window(w, -GYRO), diagnostics={"bias_source_1": "gyro=zero;accel=given",
                                                                  "bias_source_2": "gyro=zero;accel=given"})
    sol = solve_ml(w)
    row = solution_row(w, "coop", "ml", sol)
    np.testing.assert_allclose([row["bgx"], row["bgy"], row["bgz"]], sol.gyro_bias, rtol=0, atol=0)
    r = coop_truth(flight, OBS, TGT, 8.0)[2]
    np.testing.assert_allclose(sol.gyro_bias, r @ GYRO[1] - GYRO[0], atol=2e-3)  # default prior, 1 mrad weights
    plain = solution_row(w, "coop", "ml", solve_ml(w, gyro_bias=False))
    assert "bgx" not in plain
