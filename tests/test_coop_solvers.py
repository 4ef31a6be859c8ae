"""Cooperative solvers: noise-free exactness against the kinematic truth, degeneracy statuses,
tag assignment, unsynchronized cameras, covariance and the Cramer-Rao machinery."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vifuse_cli.geometry import rotation_error_deg, so3_exp, so3_log
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window
from vifuse_cli.solvers.coop import coop_methods, solve_coop_window
from vifuse_cli.solvers.coop_common import camera_rows, procrustes_rotation
from vifuse_cli.solvers.coop_crb import ImuErrorModel, coop_crb, truth_imu_model
from vifuse_cli.solvers.coop_linear import solve_linear, solve_linear_batch
from vifuse_cli.solvers.coop_ml import _residuals, _stack_window, solve_ml
from vifuse_cli.solvers.coop_separated import solve_separated
from vifuse_cli.solvers.problem import CameraObservations, CoopWindow, ImuNoiseParams, Preintegrated

OBS, TGT = "drone0", "drone1"
LEVER = dict(camera_centre_1=[0.06, 0.01, 0.03], camera_centre_2=[0.05, -0.02, 0.02],
             tags_1=[[0.0, 0.1, 0.03], [0.0, -0.1, 0.03]], tags_2=[[0.1, 0.0, 0.02], [-0.1, 0.0, 0.02]])


@pytest.fixture(scope="module")
def flight():
    return random_flight(np.random.default_rng(11))


def _errors(sol, truth):
    p, v, r = truth
    return (np.linalg.norm(sol.position - p) / np.linalg.norm(p), np.linalg.norm(sol.velocity - v) / np.linalg.norm(v),
            float(np.radians(rotation_error_deg(sol.rotation, r))))


# (method, lever arms, two cameras) -> exact?   What each method claims (module docstrings).
CLAIMS = [
    ("linear", False, True, True), ("linear", False, False, True), ("linear", True, False, True),
    ("linear", True, True, False),  # eq. 9 assumes antiparallel pair rays
    ("separated", False, True, True),
    ("separated", True, True, False),  # Procrustes assumes antiparallel pair rays
    ("ml", False, True, True), ("ml", False, False, True), ("ml", True, True, True), ("ml", True, False, True),
]


@pytest.mark.parametrize("method,lever,two,exact", CLAIMS)
@pytest.mark.parametrize("at", ["end", "start"])
def test_noise_free_exactness(flight, method, lever, two, exact, at):
    t0, length = 5.0, 3.0
    w = exact_coop_window(flight, OBS, TGT, t0, length, rate_2=30.0 if two else None, at=at, **(LEVER if lever else {}))
    truth = coop_truth(flight, OBS, TGT, t0 + (length if at == "end" else 0.0))
    sol = coop_methods()[method](w)
    assert sol.status == "ok", sol.status
    errs = _errors(sol, truth)
    if exact:
        assert max(errs) < 1e-8, errs
        assert sol.residual_rms_rad < 1e-8
    else:  # biased by about lever / distance, but close
        assert 1e-6 < max(errs) < 0.1, errs


def test_ml_unsynchronized_and_shuffled_tags(flight):
    """Camera 2 delayed 13 ms (no synchronized pair) and tag rays in random slot order: ml still exact."""
    rng = np.random.default_rng(2)
    w = exact_coop_window(flight, OBS, TGT, 6.0, 2.5, delay_2=0.013, **LEVER)
    assert len(w.sync_pairs) == 0
    tb = w.cam1.tag_bearings.copy()
    swap = rng.random(len(tb)) < 0.5
    tb[swap] = tb[swap][:, ::-1]
    tb[3, 0] = np.nan  # a missed tag
    w = dataclasses.replace(w, cam1=dataclasses.replace(w.cam1, tag_bearings=tb))
    sol = solve_ml(w)
    assert sol.status == "ok"
    assert sol.extra["per_tag"] and sol.extra["n_rays"] == 2 * (len(w.cam1) + len(w.cam2)) - 1
    assert max(_errors(sol, coop_truth(flight, OBS, TGT, 8.5))) < 1e-8
    assert solve_separated(w).status.startswith("no_synchronized_pairs: 0")


def test_batch_linear_matches_single(flight):
    windows = [exact_coop_window(flight, OBS, TGT, 4.0 + 0.3 * k, 2.0, sigma_rad=1e-3, rng=np.random.default_rng(k))
               for k in range(4)]
    rows = [camera_rows(w) for w in windows]
    mu = np.stack([r[0].direction for r in rows])
    t = np.stack([r[0].times for r in rows])
    u = np.stack([r[0].offset_rot for r in rows])
    v = np.stack([r[0].offset_fixed for r in rows])
    i, j = windows[0].sync_pairs.T
    nu_s = np.stack([r[1].direction[j] for r in rows])
    mu_s = np.stack([r[0].direction[i] for r in rows])
    xi, eta, rot = solve_linear_batch(mu, t, u, v, nu_s, mu_s)
    for k, w in enumerate(windows):
        sol = solve_linear(w)
        np.testing.assert_allclose(rot[k], sol.extra["rot_a"], atol=1e-10)
        np.testing.assert_allclose(xi[k], sol.extra["xi_a"], atol=1e-9)
        np.testing.assert_allclose(eta[k], sol.extra["eta_a"], atol=1e-9)


def test_procrustes_recovers_planted_rotation():
    rng = np.random.default_rng(0)
    rot = so3_exp(rng.normal(size=3))
    mu = rng.normal(size=(20, 3))
    mu /= np.linalg.norm(mu, axis=1, keepdims=True)
    nu = -mu @ rot  # R nu = -mu
    est, ratio = procrustes_rotation(nu, mu, np.ones(20))
    np.testing.assert_allclose(est, rot, atol=1e-12)
    assert ratio > 0.1


def _constant_velocity_window(rel_velocity: np.ndarray, n: int = 40) -> CoopWindow:
    """Both drones unaccelerated (hovering attitude, specific force = +g up): MOM 2019 Property 1."""
    g = 9.81
    r1, r2 = so3_exp([0.1, -0.2, 0.3]), so3_exp([-0.2, 0.1, 1.0])
    dp = np.array([2.0, 0.5, 0.3])
    times = np.linspace(0.0, 3.0, n)
    up = np.array([0.0, 0.0, g])

    def pre(ts):
        f1, f2 = r1.T @ up, r2.T @ up
        eye = np.broadcast_to(np.eye(3), (len(ts), 3, 3)).copy()
        return Preintegrated(ts, eye, np.outer(ts, f1), 0.5 * np.outer(ts**2, f1), eye.copy(), np.outer(ts, f2),
                             0.5 * np.outer(ts**2, f2))

    rel_w = dp + np.outer(times, rel_velocity)
    b1 = rel_w @ r1
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = -rel_w @ r2
    b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
    sig = np.full(n, 1e-3)
    cam1 = CameraObservations(pre(times), b1, sig)
    cam2 = CameraObservations(pre(times), b2, sig)
    pairs = np.stack([np.arange(n), np.arange(n)], axis=1)
    return CoopWindow(0, "a", "b", 0, 3_000_000_000, g, cam1, cam2, pairs, pre(np.array([3.0])))


def test_no_relative_acceleration_is_flagged():
    w = _constant_velocity_window(np.array([0.3, -0.2, 0.1]))
    for name in ("linear", "ml"):
        sol = coop_methods()[name](w)
        assert sol.status.startswith("no_relative_acceleration: ") and "(Property 1)" in sol.status, (name, sol.status)
        assert sol.position is None and sol.rotation is not None
    sol = solve_separated(w)  # the rotation itself is fine (Property 2), the scale is not
    assert sol.status.startswith("no_relative_acceleration")
    truth_r = so3_exp([0.1, -0.2, 0.3]).T @ so3_exp([-0.2, 0.1, 1.0])
    assert rotation_error_deg(sol.rotation, truth_r) < 1e-6


def test_collapsed_scale_is_not_ok_without_relative_acceleration():
    """Constant relative velocity with realistic noise (bearings 1e-4 rad, ~0.1 mm of IMU position error,
    EuRoC-like noise stated): the closed forms' least squares collapses toward zero scale (|P| ~0.1 m of
    2.1 m), and their bearing-based scale SNR, divided by those small distances, looks large. The
    IMU-only Property 1 check (coop_common.imu_motion_snr) does not depend on the estimated scale."""
    rng = np.random.default_rng(2)
    w = _constant_velocity_window(np.array([0.3, -0.2, 0.1]))

    def noisy(cam: CameraObservations) -> CameraObservations:
        b = cam.bearings + rng.normal(0, 1e-4, cam.bearings.shape)
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        walks = []
        for _ in range(2):  # a smooth random walk of 0.1 mm amplitude on each agent's preintegrated position
            walk = np.cumsum(np.cumsum(rng.normal(0, 1, (len(cam.imu.times), 3)), 0), 0)
            walks.append(walk * 1e-4 / np.abs(walk).max())
        imu = dataclasses.replace(cam.imu, beta_1=cam.imu.beta_1 + walks[0], beta_2=cam.imu.beta_2 + walks[1])
        return dataclasses.replace(cam, bearings=b, imu=imu)

    w = dataclasses.replace(w, cam1=noisy(w.cam1), cam2=noisy(w.cam2))  # default (EuRoC-like) IMU noise
    for name, method in coop_methods().items():
        sol = method(w)
        assert sol.status.startswith("no_relative_acceleration: "), (name, sol.status)
        assert sol.position is None, name
    silent = ImuNoiseParams(0.0, 0.0, 0.0, 0.0, 200.0)  # no IMU noise stated: only the bearing-based check
    collapsed = solve_linear(dataclasses.replace(w, noise_1=silent, noise_2=silent))
    # what the IMU check catches: an 'ok' at a fraction of the true 2.1 m
    assert collapsed.status == "ok" and np.linalg.norm(collapsed.position) < 0.5


def test_collinear_pairs_are_flagged():
    w = _constant_velocity_window(np.zeros(3))  # fixed relative position: every pair along one axis
    sol = solve_separated(w)
    assert sol.status.startswith("collinear_bearings: angular spread"), sol.status
    assert sol.extra["collinear_spread_rad"] < 1e-6 and "(Property 2)" in sol.status


def test_too_few_bearings(flight):
    w = exact_coop_window(flight, OBS, TGT, 5.0, 0.07, rate_2=None)
    assert len(w.cam1) == 3
    for name in ("linear", "separated", "ml"):
        assert coop_methods()[name](w).status.startswith("too_few_bearings: 3"), name
    for name, sol in solve_coop_window(w, list(coop_methods())).items():
        assert sol.status == "too_few_bearings: 3 (need 5)", name


def test_ml_jacobian_matches_finite_differences(flight):
    w = exact_coop_window(flight, OBS, TGT, 5.0, 1.0, delay_2=0.01, **LEVER)
    rng = np.random.default_rng(4)
    xi, eta, rot = rng.normal(size=3) + [2, 0, 0], rng.normal(size=3), so3_exp(rng.normal(size=3) * 0.3)
    for o in _stack_window(w, True):
        _, jac = _residuals(o, xi, eta, rot, True)
        h = 1e-6
        num = []
        for e in np.eye(9):
            args_p = (xi + h * e[:3], eta + h * e[3:6], so3_exp(h * e[6:]) @ rot)
            args_m = (xi - h * e[:3], eta - h * e[3:6], so3_exp(-h * e[6:]) @ rot)
            num.append((_residuals(o, *args_p, False)[0] - _residuals(o, *args_m, False)[0]) / (2 * h))
        np.testing.assert_allclose(jac, np.stack(num, axis=1), rtol=1e-5, atol=1e-3)


def test_ml_covariance_equals_bearing_only_bound(flight):
    """The Gauss-Newton covariance (analytic Jacobians) equals the finite-difference Cramer-Rao bound."""
    w = exact_coop_window(flight, OBS, TGT, 5.0, 2.0, **LEVER)
    sig = 1e-3
    w = dataclasses.replace(w, cam1=dataclasses.replace(w.cam1, sigma_rad=np.full(len(w.cam1), sig)),
                            cam2=dataclasses.replace(w.cam2, sigma_rad=np.full(len(w.cam2), sig)))
    sol = solve_ml(w, imu_noise=False)
    crb = coop_crb(w, sol.extra["xi_a"], sol.extra["eta_a"], sol.extra["rot_a"])
    np.testing.assert_allclose(sol.covariance, crb, rtol=1e-4, atol=1e-12 * np.max(np.abs(crb)))


def test_ml_with_imu_modes_matches_the_full_bound(flight):
    """With the IMU errors as unknowns (coop_imu_modes) the ML covariance is close to the hybrid bound that
    counts bearing and IMU noise (equal up to the mode truncation), and well above the bearing-only one."""
    noise = ImuNoiseParams(gyro_noise_density=1e-3, accel_noise_density=1e-2, gyro_random_walk=1e-4,
                           accel_random_walk=1e-2)
    w = exact_coop_window(flight, OBS, TGT, 5.0, 1.5, rate_1=15.0, rate_2=15.0, noise=noise, **LEVER)
    sig = 1e-3
    w = dataclasses.replace(w, cam1=dataclasses.replace(w.cam1, sigma_rad=np.full(len(w.cam1), sig)),
                            cam2=dataclasses.replace(w.cam2, sigma_rad=np.full(len(w.cam2), sig)))
    sol = solve_ml(w)
    assert sol.extra["imu_modes"]
    xi, eta, rot = coop_truth(flight, OBS, TGT, 5.0)
    assert max(_errors(sol, coop_truth(flight, OBS, TGT, 6.5))) < 1e-8  # noise-free: modes stay at zero
    models = tuple(truth_imu_model(flight, a, 5.0, 1.5, noise, rate=300.0) for a in (OBS, TGT))
    full = np.sqrt(np.diag(coop_crb(w, xi, eta, rot, models=models)))
    bearing_only = np.sqrt(np.diag(coop_crb(w, xi, eta, rot)))
    ml = np.sqrt(np.diag(sol.covariance))
    assert np.all(full > 1.2 * bearing_only)
    np.testing.assert_allclose(ml, full, rtol=0.2)


def test_imu_modes_reproduce_the_error_covariance(flight):
    """The modes' prior-implied covariance of the preintegration errors matches coop_crb's error model."""
    from vifuse_cli.solvers.coop_imu_modes import build_modes

    noise = ImuNoiseParams()
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, noise=noise)
    modes = build_modes(w)
    model = truth_imu_model(flight, OBS, 5.0, 3.0, noise, rate=300.0)
    cov = model.covariance(np.array([len(model.times) - 1]))  # (dtheta, dgamma, dbeta) at the end
    th, ga, be = (x[-1] for x in modes.at(0, np.array([3.0])))
    for block, sens in ((slice(0, 3), th), (slice(3, 6), ga), (slice(6, 9), be)):
        np.testing.assert_allclose(np.trace(sens @ sens.T), np.trace(cov[block, block]), rtol=0.2)


def test_imu_error_covariance_matches_samples(flight):
    model = truth_imu_model(flight, OBS, 5.0, 1.0, ImuNoiseParams(accel_random_walk=0.05), rate=200.0)
    idx = np.array([50, 120, 200])
    cov = model.covariance(idx)
    rng = np.random.default_rng(5)
    samples = np.stack([model.sample(rng)[idx, :9].ravel() for _ in range(1500)])
    emp = np.cov(samples.T)
    d = np.sqrt(np.diag(cov))
    assert np.all(d > 0)
    np.testing.assert_allclose(np.diag(emp), np.diag(cov), rtol=0.15)
    corr_emp = emp / np.outer(d, d)
    corr = cov / np.outer(d, d)
    assert np.max(np.abs(corr_emp - corr)) < 0.12


def test_imu_error_model_shapes():
    times = np.linspace(0, 1, 11)
    m = ImuErrorModel(times, np.broadcast_to(np.eye(3), (11, 3, 3)), np.tile([0, 0, 9.81], (11, 1)), ImuNoiseParams())
    assert m.covariance(np.array([0, 10])).shape == (18, 18)
    assert np.allclose(m.covariance(np.array([0]))[:9, :9], 0.0)


def test_solve_coop_window_shares_starts(flight):
    w = exact_coop_window(flight, OBS, TGT, 5.0, 2.0, sigma_rad=1e-3, rng=np.random.default_rng(3))
    sols = solve_coop_window(w, ["ml", "linear"])
    assert list(sols) == ["ml", "linear"]
    assert sols["ml"].extra["runtime_us"] >= sols["linear"].extra["runtime_us"]
    assert sols["ml"].residual_rms_rad < 3e-3


def _noisy_imu_window(flight, seed: int = 2, length: float = 2.0):
    """Bearing noise plus an IMU error realization of the first-order model (as in bench_coop_loops)."""
    from vifuse_cli.solvers.coop_crb import apply_imu_errors

    noise = ImuNoiseParams(gyro_noise_density=1e-3, accel_noise_density=1e-2, gyro_random_walk=1e-4,
                           accel_random_walk=1e-2)
    rng = np.random.default_rng(seed)
    w = exact_coop_window(flight, OBS, TGT, 5.0, length, rate_1=20.0, rate_2=20.0, delay_2=0.01, noise=noise,
                          sigma_rad=1e-3, rng=rng, **LEVER)
    models = tuple(truth_imu_model(flight, a, 5.0, length, noise, rate=200.0) for a in (OBS, TGT))
    return apply_imu_errors(w, models, tuple(m.sample(rng) for m in models)), noise


def _random_state_with_modes(flight, seed: int):
    """A noisy-IMU window, its IMU modes and a random state (xi, eta, R) and mode vector z to evaluate at."""
    from vifuse_cli.solvers.coop_imu_modes import build_modes

    w, _ = _noisy_imu_window(flight)
    modes = build_modes(w)
    rng = np.random.default_rng(seed)
    xi, eta = rng.normal(size=3) + [2, 0, 0], rng.normal(size=3)
    rot = so3_exp(rng.normal(size=3) * 0.3)
    return w, modes, xi, eta, rot, rng.normal(size=2 * modes.nz)


def test_fast_residuals_match_the_reference(flight):
    """The ray-frame residual path (_evaluate) equals the direct formulas (_residuals / _imu_terms): residuals,
    state Jacobian and IMU-mode Jacobian, with lever arms, unsynchronized cameras, per-tag and midpoint rays."""
    from vifuse_cli.solvers.coop_ml import _assign, _corrections, _evaluate, _imu_terms, _mode_sensitivities

    w, modes, xi, eta, rot, z = _random_state_with_modes(flight, seed=8)
    for use_tags in (True, False):
        for o in _stack_window(w, use_tags):
            _assign(o, xi, eta, rot)
            res_ref, jac_ref = _residuals(o, xi, eta, rot, True)
            res, jac, _ = _evaluate(o, xi, eta, rot, True)
            np.testing.assert_allclose(res, res_ref, rtol=0, atol=1e-9 * np.max(np.abs(res_ref)))
            np.testing.assert_allclose(jac, jac_ref, rtol=0, atol=1e-12 * np.max(np.abs(jac_ref)))
            res_ref, jx_ref, jz_ref = _imu_terms(o, modes, xi, eta, rot, z, True)
            sens = _mode_sensitivities(modes, o)
            res, jx, jz = _evaluate(o, xi, eta, rot, True, _corrections(sens, z), sens)
            np.testing.assert_allclose(res, res_ref, rtol=0, atol=1e-9 * np.max(np.abs(res_ref)))
            np.testing.assert_allclose(jx, jx_ref, rtol=0, atol=1e-12 * np.max(np.abs(jx_ref)))
            np.testing.assert_allclose(jz, jz_ref, rtol=0, atol=1e-12 * np.max(np.abs(jz_ref)))


def test_imu_mode_jacobian_matches_finite_differences(flight):
    """d residual / dz of the fast path at z = 0 against central differences of the exact corrected model."""
    from vifuse_cli.solvers.coop_imu_modes import build_modes
    from vifuse_cli.solvers.coop_ml import _assign, _corrections, _evaluate, _mode_sensitivities

    w, _ = _noisy_imu_window(flight)
    modes = build_modes(w)
    xi, eta, rot = coop_truth(flight, OBS, TGT, 5.0)
    h = 1e-3  # z is in prior units: 1e-3 of the noise's standard deviation
    for o in _stack_window(w, True):
        _assign(o, xi, eta, rot)
        sens = _mode_sensitivities(modes, o)
        _, _, jz = _evaluate(o, xi, eta, rot, True, None, sens)
        cols = []
        for e in np.eye(2 * modes.nz):
            plus = _evaluate(o, xi, eta, rot, False, _corrections(sens, h * e))[0]
            minus = _evaluate(o, xi, eta, rot, False, _corrections(sens, -h * e))[0]
            cols.append((plus - minus) / (2 * h))
        np.testing.assert_allclose(jz, np.stack(cols, axis=1), rtol=0, atol=1e-6 * np.max(np.abs(jz)))


def test_schur_joint_refinement_equals_the_dense_system(flight):
    """refine_with_imu (Schur complement over the IMU modes) reaches the optimum of the dense (9 + 2 nz)
    Gauss-Newton reference, and its block information / covariance equal the dense inverse's."""
    from vifuse_cli.solvers.coop_imu_modes import build_modes
    from vifuse_cli.solvers.coop_ml import _assign, refine, refine_with_imu, refine_with_imu_dense

    w, _ = _noisy_imu_window(flight, seed=5)
    modes = build_modes(w)
    obs = _stack_window(w, True)
    xi, eta, rot = coop_truth(flight, OBS, TGT, 5.0)
    for o in obs:
        _assign(o, xi, eta, rot)
    xi, eta, rot, *_ = refine(obs, xi, eta, rot)  # the bearing-only optimum: where solve_ml starts the joint stage
    fast = refine_with_imu(obs, modes, xi, eta, rot, iterations=20)
    dense = refine_with_imu_dense(obs, modes, xi, eta, rot, iterations=20)
    info = dense[5]
    d = np.concatenate([fast[0] - dense[0], fast[1] - dense[1], so3_log(fast[2] @ dense[2].T), fast[3] - dense[3]])
    assert float(d @ info @ d) < 1e-6  # Mahalanobis distance below 1e-3 sigma (the convergence tolerance)
    assert abs(fast[4] - dense[4]) < 1e-9 * dense[4]
    joint = fast[5]
    np.testing.assert_allclose(joint.dense(), info, rtol=0, atol=1e-6 * np.max(np.abs(info)))
    inv = np.linalg.inv(info)
    np.testing.assert_allclose(np.linalg.inv(joint.state_information()), inv[:9, :9], rtol=1e-5)
    rng = np.random.default_rng(1)
    g_x, g_z = rng.normal(size=(9, 9)), rng.normal(size=(9, 2 * modes.nz)) * 1e-3
    for scale in (1.0, 4.0):  # an algebraic identity: the blocks against the dense inverse of the same matrix
        h_s = joint.dense()
        h_s[:, :] -= np.diag(np.r_[np.zeros(9), np.ones(2 * modes.nz)])
        h_s = h_s / scale + np.diag(np.r_[np.zeros(9), np.ones(2 * modes.nz)])
        g = np.concatenate([g_x, g_z], axis=1)
        np.testing.assert_allclose(joint.covariance(g_x, g_z, scale), g @ np.linalg.inv(h_s) @ g.T, rtol=1e-7)


def test_fused_cameras_evaluation_equals_per_camera(flight):
    """Both cameras in one evaluation (_evaluate_fused) give the per-camera rows stacked: residuals, state and
    IMU-mode Jacobians, with and without the mode corrections, per-tag and midpoint rays."""
    from vifuse_cli.solvers.coop_ml import (
        _assign,
        _corrections,
        _evaluate,
        _evaluate_fused,
        _fused,
        _fused_sensitivities,
        _mode_sensitivities,
    )

    w, modes, xi, eta, rot, z = _random_state_with_modes(flight, seed=9)
    for use_tags in (True, False):
        obs = _stack_window(w, use_tags)
        for o in obs:
            _assign(o, xi, eta, rot)
        f = _fused(obs)
        sens = _fused_sensitivities(f, modes)
        for zz in (None, z):
            parts = [_evaluate(o, xi, eta, rot, True, None if zz is None else _corrections(_mode_sensitivities(modes, o), zz),
                               _mode_sensitivities(modes, o)) for o in obs]
            fused = _evaluate_fused(f, xi, eta, rot, True, zz, sens)
            for got, want in zip(fused, [np.concatenate([p[k] for p in parts]) for k in range(3)], strict=True):
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-13 * np.max(np.abs(want)))


def test_joint_system_equals_the_mode_jacobian_products(flight):
    """The joint Gauss-Newton blocks formed per time stamp (_joint_system, no J_z) equal the products of the per-ray
    J_z of _evaluate_fused: per-tag and midpoint rays, unsynchronized cameras, at z = 0 and a random z."""
    from vifuse_cli.solvers.coop_ml import (
        _assign,
        _evaluate_fused,
        _fused,
        _fused_sensitivities,
        _joint_system,
        with_accel_bias,
    )

    w, modes, xi, eta, rot, z = _random_state_with_modes(flight, seed=10)
    for mm in (modes, with_accel_bias(w, modes)):
        zz_all = np.concatenate([z[:modes.nz], [0.3, -0.2, 0.1], z[modes.nz:], [0.1, 0.2, -0.4]]) if mm is not modes else z
        for use_tags in (True, False):
            obs = _stack_window(w, use_tags)
            for o in obs:
                _assign(o, xi, eta, rot)
            f = _fused(obs)
            for zz in (np.zeros(2 * mm.nz), zz_all):
                res, jx, jz = _evaluate_fused(f, xi, eta, rot, True, zz if zz.any() else None, _fused_sensitivities(f, mm))
                res_g, (hxx, hxz, dzz, gx, gz) = _joint_system(f, mm, xi, eta, rot, zz, True)
                np.testing.assert_allclose(res_g, res, rtol=0, atol=1e-12 * np.max(np.abs(res)))
                for got, want in ((hxx, jx.T @ jx), (hxz, jx.T @ jz), (dzz, jz.T @ jz), (gx, jx.T @ res),
                                  (gz, jz.T @ res)):
                    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.max(np.abs(want)))


def test_exp_matrices_match_so3_exp():
    from vifuse_cli.solvers.coop_ml import _exp_matrices

    rng = np.random.default_rng(3)
    for scale in (1e-9, 1e-5, 1e-3, 5e-3, 0.5, 3.0):
        w = rng.normal(size=(20, 3)) * scale
        w[0] = 0.0
        np.testing.assert_allclose(_exp_matrices(w), np.stack([so3_exp(x) for x in w]), rtol=0, atol=4e-15)


def test_separated_start_is_the_separated_estimate(flight):
    """ml's lean separated start (no Solution, no trimming) is solve_separated's estimate on untrimmed windows,
    and None where solve_separated gives none (one camera)."""
    from vifuse_cli.solvers.coop_ml import separated_start, start_unknowns

    w = exact_coop_window(flight, OBS, TGT, 5.0, 2.0, sigma_rad=1e-3, rng=np.random.default_rng(3), **LEVER)
    full = solve_separated(w)
    assert full.status == "ok" and full.extra["outliers"] == 0
    lean = separated_start(w)
    for got, want in zip(start_unknowns(w, lean), start_unknowns(w, full), strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, float(np.max(np.abs(want)))))
    assert separated_start(exact_coop_window(flight, OBS, TGT, 5.0, 2.0)) is not None
    assert separated_start(exact_coop_window(flight, OBS, TGT, 5.0, 2.0, rate_2=None)) is None


def test_build_modes_equals_the_reference(flight):
    """The batched IMU-mode sensitivities (both agents, every channel at once) equal the agent-by-agent formulas."""
    from vifuse_cli.solvers.coop_imu_modes import build_modes, build_modes_reference

    w, _ = _noisy_imu_window(flight)
    w = dataclasses.replace(w, noise_2=ImuNoiseParams(gyro_noise_density=3e-4, accel_noise_density=4e-3,
                                                      gyro_random_walk=2e-5, accel_random_walk=1e-3))
    fast, ref = build_modes(w), build_modes_reference(w)
    assert fast.nz == ref.nz and np.array_equal(fast.times, ref.times)
    for name in ("theta", "gamma", "beta"):
        for a in (0, 1):
            want = getattr(ref, name)[a]
            np.testing.assert_allclose(getattr(fast, name)[a], want, rtol=0, atol=1e-13 * np.max(np.abs(want)))


@pytest.mark.parametrize("two", [True, False])
def test_batched_translations_match_solve_translation(flight, two):
    """The yaw sweep's batched translation solves and residual RMS equal coop_common's per-rotation ones."""
    from vifuse_cli.solvers.coop_common import residual_rms, solve_translation
    from vifuse_cli.solvers.coop_ml import residual_rms_for_rotations, translations_for_rotations

    w = exact_coop_window(flight, OBS, TGT, 5.0, 2.0, rate_2=30.0 if two else None, delay_2=0.01, sigma_rad=1e-3,
                          rng=np.random.default_rng(6), **LEVER)
    rng = np.random.default_rng(7)
    rots = np.stack([so3_exp(rng.normal(size=3)) for _ in range(12)])
    xi, eta = translations_for_rotations(w, rots, reweight=1)
    rms = residual_rms_for_rotations(w, xi, eta, rots)
    for k, rot in enumerate(rots):
        xi_r, eta_r, _ = solve_translation(w, rot, reweight=1, angular=True)
        scale = max(1.0, float(np.max(np.abs(xi_r))), float(np.max(np.abs(eta_r))))
        np.testing.assert_allclose(xi[k], xi_r, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(eta[k], eta_r, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(rms[k], residual_rms(w, xi_r, eta_r, rot), rtol=1e-9)
