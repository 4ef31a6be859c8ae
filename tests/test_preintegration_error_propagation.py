"""The closed-form preintegration error chain (imu/preintegration.error_propagation) that single ``ml``'s IMU
covariance uses: the same numbers as stepping the Euler substeps one by one (the construction it replaced), its
recursion for ``W Sigma W^T`` equal to the dense product, and the model against a Monte Carlo of the actual
preintegrator fed noisy samples."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.geometry import hat, quat_to_matrix, so3_exp, so3_log
from vifuse_cli.imu.preintegration import error_propagation, integrate_flight
from vifuse_cli.solvers.problem import ImuNoiseParams
from vifuse_cli.solvers.single_ml import preintegration_error_covariance


def _stepped_covariance(times, rot, accel_n, noise, gyro_bias_var, substeps_per_s=200.0):
    """The construction single_ml used before (session 7): every Euler substep of the 15-state chain stepped in a
    Python loop, then every cross-covariance block by repeated products. Kept here as the reference."""
    t = np.asarray(times, float)
    n = len(t)
    qg, qa = noise.gyro_noise_density ** 2, noise.accel_noise_density ** 2
    qbg, qba = noise.gyro_random_walk ** 2, noise.accel_random_walk ** 2
    p = np.zeros((15, 15))
    p[9:12, 9:12] = gyro_bias_var * np.eye(3)
    trans, marg = [], []
    prev_t, eye = 0.0, np.eye(15)
    for j in range(n):
        span = t[j] - prev_t
        phi_total = eye.copy()
        if span > 0:
            steps = max(1, int(np.ceil(span * substeps_per_s)))
            h = span / steps
            c = rot[j - 1] if j > 0 else np.eye(3)
            a = accel_n[j - 1] if j > 0 else accel_n[0]
            f = eye.copy()
            f[0:3, 9:12] = c * h
            f[3:6, 0:3] = -hat(a) * h
            f[3:6, 12:15] = c * h
            f[6:9, 3:6] = np.eye(3) * h
            qd = np.diag(np.concatenate([np.full(3, qg * h), np.full(3, qa * h), np.zeros(3), np.full(3, qbg * h),
                                         np.full(3, qba * h)]))
            for _ in range(steps):
                p = f @ p @ f.T + qd
                phi_total = f @ phi_total
        trans.append(phi_total)
        marg.append(p.copy())
        prev_t = t[j]
    cov = np.zeros((9 * n, 9 * n))
    for i in range(n):
        cross = marg[i]
        cov[9 * i:9 * i + 9, 9 * i:9 * i + 9] = cross[:9, :9]
        for j in range(i + 1, n):
            cross = trans[j] @ cross
            cov[9 * j:9 * j + 9, 9 * i:9 * i + 9] = cross[:9, :9]
            cov[9 * i:9 * i + 9, 9 * j:9 * j + 9] = cross[:9, :9].T
    return cov


def _grid(rng, n, first_zero):
    t = np.sort(rng.uniform(0.0, 3.0, n))
    if first_zero:
        t[0] = 0.0
    t[n // 2] = t[n // 2 - 1]  # a repeated time (t_ref on an image time): an empty interval
    return t, so3_exp(rng.normal(0, 1.0, (n, 3))), rng.normal(0, 3.0, (n, 3)) + [0.0, 0.0, 9.81]


@pytest.mark.parametrize("first_zero", [False, True])
def test_closed_form_equals_the_stepped_chain(first_zero):
    """Random non-uniform grids over 3 s (intervals of 0-0.3 s: 1-60 substeps), a repeated time, vibration-sized
    noise and a residual gyro bias: every entry within 1e-11 of the stepped construction, relative to
    sqrt(Sigma_ii Sigma_jj); the marginal variances to 1e-11 relative."""
    rng = np.random.default_rng(3 + first_zero)
    noise = ImuNoiseParams(3e-3, 2e-5, 0.2, 3e-3, 100.0)
    for n in (1, 2, 9, 61):
        t, rot, acc = _grid(rng, n, first_zero) if n > 2 else (np.sort(rng.uniform(0, 1, n)), so3_exp(
            rng.normal(0, 1, (n, 3))), rng.normal(0, 3, (n, 3)))
        old = _stepped_covariance(t, rot, acc, noise, 1e-8)
        new = preintegration_error_covariance(t, rot, acc, noise, 1e-8)
        d = np.sqrt(np.diag(old))
        d = np.where(d > 0, d, 1.0)
        assert np.abs((new - old) / np.outer(d, d)).max() < 1e-11, n
        nz = np.diag(old) > 0
        np.testing.assert_allclose(np.diag(new)[nz], np.diag(old)[nz], rtol=1e-11)
        assert np.array_equal(new, new.T)


def test_weighted_recursion_equals_the_dense_product():
    """``ErrorPropagation.weighted(W)`` (backward recursion, Sigma never formed) = ``W Sigma W^T``."""
    rng = np.random.default_rng(11)
    t, rot, acc = _grid(rng, 40, False)
    prop = error_propagation(t, rot, acc, 1e-3, 0.05, 1e-4, 1e-2, 4e-8)
    w = rng.normal(size=(17, 9 * len(t)))
    dense = w @ prop.covariance() @ w.T
    np.testing.assert_allclose(prop.weighted(w), dense, rtol=1e-10, atol=1e-12 * np.abs(dense).max())


def test_euler_chain_converges_to_the_exact_continuous_one():
    """``substeps_per_s = inf`` is the continuous chain in closed form (``exp(F span)``, the noise integral): the
    Euler chain approaches it at first order (sd error x 1/10 per x 10 substeps, 2e-3 at 20000 / s) on a uniform
    20 Hz image grid, and the exact transition is the matrix exponential of the interval's F."""
    from scipy.linalg import expm

    rng = np.random.default_rng(5)
    n = 61
    t = np.linspace(0.0, 3.0, n)
    rot = so3_exp(np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0))
    acc = rng.normal(0, 1.0, (n, 3)) + [0.0, 0.0, 9.81]
    args = (t, rot, acc, 1e-3, 0.05, 1e-4, 1e-2, 4e-8)
    sd = {s: np.sqrt(np.diag(error_propagation(*args, substeps_per_s=s).covariance()))
          for s in (200.0, 2000.0, 20000.0, np.inf)}
    nz = sd[np.inf] > 0
    err = {s: np.abs(sd[s][nz] / sd[np.inf][nz] - 1).max() for s in (200.0, 2000.0, 20000.0)}
    assert err[20000.0] < 2e-3, err
    assert 8.0 < err[200.0] / err[2000.0] < 12.0 and 8.0 < err[2000.0] / err[20000.0] < 12.0, err
    exact = error_propagation(*args, substeps_per_s=np.inf)
    f = np.zeros((15, 15))
    f[0:3, 9:12] = rot[4]
    f[3:6, 0:3] = -hat(acc[4])
    f[3:6, 12:15] = rot[4]
    f[6:9, 3:6] = np.eye(3)
    np.testing.assert_allclose(exact.transition[5], expm(f * (t[5] - t[4])), rtol=1e-12, atol=1e-14)


def test_model_against_a_monte_carlo_of_the_preintegrator():
    """Tiny case: 0.6 s at 200 Hz, a rotating and accelerating body, the model on a 0.05 s grid (the image times)
    with C and a at the grid times, against the flight preintegrator (``integrate_flight``) fed samples with white
    gyro and accelerometer noise, both random walks and a constant gyro-bias error (large, so the noise dominates
    the model's piecewise-constant C and a): standard deviations of (phi, dvel, dbeta) at three grid times within
    12 % (seed 0: 0.94-1.05), the correlations within 0.15 (600 runs: ~4 sigma)."""
    rate, duration = 200.0, 0.6
    dt = 1.0 / rate
    t_s = np.arange(0.0, duration + 1e-9, dt)
    n = len(t_s)
    t_ns = np.round(t_s * 1e9).astype(np.int64)
    omega = np.stack([0.3 * np.ones(n), -0.4 * np.cos(2 * t_s), 0.6 * np.sin(t_s)], axis=1)
    force = np.stack([0.8 * np.sin(3 * t_s), 0.5 * np.ones(n), 9.81 + 0.3 * np.cos(2 * t_s)], axis=1)
    noise = ImuNoiseParams(1e-2, 5e-3, 5e-2, 1e-1, rate)
    bg_var = (4e-3) ** 2
    grid = np.arange(0.05, duration - 1e-9, 0.05)
    grid_ns = np.round(grid * 1e9).astype(np.int64)
    exact = integrate_flight(t_ns, omega, force)
    q, vel, beta = exact.window(0, grid_ns)
    rot = quat_to_matrix(q)
    acc = exact.specific_force_window(0, grid_ns)  # a = C f at the grid times
    model = error_propagation(grid, rot, acc, noise.gyro_noise_density, noise.accel_noise_density,
                              noise.gyro_random_walk, noise.accel_random_walk, bg_var).covariance()
    probe = [3, 7, len(grid) - 1]
    pick = np.concatenate([9 * k + np.arange(9) for k in probe])
    model = model[np.ix_(pick, pick)]
    rng = np.random.default_rng(0)
    runs = 600
    errs = np.empty((runs, len(pick)))
    for r in range(runs):
        wg = np.cumsum(rng.normal(0, noise.gyro_random_walk * np.sqrt(dt), (n, 3)), axis=0)
        wa = np.cumsum(rng.normal(0, noise.accel_random_walk * np.sqrt(dt), (n, 3)), axis=0)
        gyro = omega + rng.normal(0, np.sqrt(bg_var), 3) + wg - wg[0] + rng.normal(
            0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
        accel = force + wa - wa[0] + rng.normal(0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
        q_m, v_m, b_m = integrate_flight(t_ns, gyro, accel).window(0, grid_ns[probe])
        r_m = quat_to_matrix(q_m)
        phi = np.array([so3_log(r_m[i] @ rot[k].T) for i, k in enumerate(probe)])
        errs[r] = np.concatenate([np.concatenate([phi[i], v_m[i] - vel[k], b_m[i] - beta[k]])
                                  for i, k in enumerate(probe)])
    emp = np.cov(errs.T)
    sd = np.sqrt(np.diag(model))
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), sd, rtol=0.12)
    assert np.abs(emp / np.outer(sd, sd) - model / np.outer(sd, sd)).max() < 0.15
