"""The fast closed form C (lambda eliminated, 15 x 15 normal equations) is the paper's dense Sigma_Lin least
squares; its outlier pass; the batched version."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window
from vifuse_cli.solvers.coop_common import camera_rows
from vifuse_cli.solvers.coop_linear import (
    X_TO_THETA,
    _sync_rows,
    closed_form_c,
    closed_form_c_core,
    dense_sigma_lin,
    normal_equations,
    solve_linear,
    solve_linear_batch,
    solve_linear_dense,
    solve_linear_general,
)

OBS, TGT = "drone0", "drone1"
LEVER1 = dict(camera_centre_1=[0.06, 0.01, 0.03], tags_2=[[0.1, 0.0, 0.02], [-0.1, 0.0, 0.02]])


@pytest.fixture(scope="module")
def flight():
    return random_flight(np.random.default_rng(11))


def _c_inputs(w):
    """The camera rows and synchronized pairs both closed-form-C implementations take."""
    rows1, _ = camera_rows(w)
    nu, mu = _sync_rows(w, rows1.direction)
    return rows1.direction, rows1.times, rows1.offset_rot, rows1.offset_fixed, nu, mu


def _fast(w):
    return closed_form_c(*_c_inputs(w))


@pytest.mark.parametrize("sigma", [0.0, 1e-3, 2e-2])
@pytest.mark.parametrize("two", [True, False])
@pytest.mark.parametrize("lever", [False, True])
def test_same_estimate_as_dense_sigma_lin(flight, sigma, two, lever):
    """Noisy or not, one or two cameras, lever arms or not: the same least-squares estimate as
    numpy.linalg.lstsq of the dense (3n + 3m) x (15 + n) Sigma_Lin (lambda kept), before and after the
    SO(3) projection and the (xi, eta) re-solve."""
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, rate_2=30.0 if two else None, sigma_rad=sigma,
                          rng=np.random.default_rng(4), **(LEVER1 if lever else {}))
    xi, eta, rot, raw, cond = _fast(w)
    xi_d, eta_d, rot_d, raw_d = solve_linear_dense(w)
    scale = max(np.abs(xi_d).max(), 1.0)
    assert np.abs(raw - raw_d).max() < 1e-10
    assert np.abs(rot - rot_d).max() < 1e-10
    assert np.abs(xi - xi_d).max() < 1e-10 * scale and np.abs(eta - eta_d).max() < 1e-10 * scale
    assert np.isfinite(cond) and cond > 1


def _core(w):
    return closed_form_c_core(*_c_inputs(w))


@pytest.mark.parametrize("sigma", [0.0, 1e-3, 2e-2])
@pytest.mark.parametrize("two", [True, False])
@pytest.mark.parametrize("lever", [False, True])
def test_core_same_estimate_as_dense_sigma_lin(flight, sigma, two, lever):
    """The lean core (one Gram matrix, one Cholesky factor) is numpy.linalg.lstsq of the dense Sigma_Lin
    too, and agrees with closed_form_c to rounding, condition number included."""
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, rate_2=30.0 if two else None, sigma_rad=sigma,
                          rng=np.random.default_rng(4), **(LEVER1 if lever else {}))
    xi, eta, rot, raw, cond = _core(w)
    xi_d, eta_d, rot_d, raw_d = solve_linear_dense(w)
    scale = max(np.abs(xi_d).max(), 1.0)
    assert np.abs(raw - raw_d).max() < 1e-10
    assert np.abs(rot - rot_d).max() < 1e-10
    assert np.abs(xi - xi_d).max() < 1e-10 * scale and np.abs(eta - eta_d).max() < 1e-10 * scale
    assert cond == pytest.approx(_fast(w)[4], rel=1e-6)


def test_core_matches_closed_form_c_on_random_windows(flight):
    """40 random windows (lengths, rates, noise, lever arms, one or two cameras): the core's estimate is
    closed_form_c's to rounding; noise-free ones are exact to 1e-8 (both when the normal equations are
    used and when an ill-conditioned one-camera window goes to the QR path)."""
    rng = np.random.default_rng(21)
    for k in range(40):
        sigma = [0.0, 1e-4, 1e-3, 1e-2][k % 4]
        start, length = float(rng.uniform(2.0, 6.0)), float(rng.uniform(0.7, 3.0))
        lever, one_camera = k % 3 == 0, k % 5 == 0
        w = exact_coop_window(flight, OBS, TGT, start, length, rate_1=float(rng.choice([10.0, 30.0])),
                              rate_2=None if one_camera else 30.0, sigma_rad=sigma, rng=rng,
                              **(LEVER1 if lever else {}))
        core, ref = _core(w), _fast(w)
        scale = max(np.abs(ref[0]).max(), 1.0)
        np.testing.assert_allclose(core[2], ref[2], atol=1e-10)
        np.testing.assert_allclose(core[3], ref[3], atol=1e-10)
        np.testing.assert_allclose(core[0], ref[0], atol=1e-10 * scale)
        np.testing.assert_allclose(core[1], ref[1], atol=1e-10 * scale)
        assert core[4] == pytest.approx(ref[4], rel=1e-6)
        if sigma == 0.0 and (one_camera or not lever):  # eq. 9 is exact without lever arms
            sol = solve_linear(w)
            p, v, r = coop_truth(flight, OBS, TGT, start + length)
            assert sol.status == "ok", sol.status
            assert np.linalg.norm(sol.position - p) < 1e-8 * np.linalg.norm(p)
            assert np.abs(sol.rotation - r).max() < 1e-8


def _same_solution(a, b):
    assert a.status == b.status
    assert set(a.extra) == set(b.extra)
    for field in ("position", "velocity", "rotation"):
        x, y = getattr(a, field), getattr(b, field)
        assert (x is None) == (y is None), field
        if x is not None:
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9)
    assert a.condition_number == pytest.approx(b.condition_number, rel=1e-6)
    assert a.residual_rms_rad == pytest.approx(b.residual_rms_rad, rel=1e-6, abs=1e-11)
    assert a.candidate_costs == pytest.approx(b.candidate_costs, rel=1e-6, abs=1e-11)
    assert a.extra["scale_snr"] == pytest.approx(b.extra["scale_snr"], rel=1e-6)
    assert a.extra["r_orthonormality"] == pytest.approx(b.extra["r_orthonormality"], rel=1e-6, abs=1e-11)
    assert a.extra["outliers"] == b.extra["outliers"]


def test_lean_call_is_the_general_call(flight):
    """solve_linear's lean path (core + one diagnostics pass) returns the Solution of the general path
    (closed_form_c, trim_outliers, coop_common.finish): statuses ok, no_relative_acceleration (constant
    relative velocity: a short window), model_error, inconsistent (outliers), with and without trimming."""
    rng = np.random.default_rng(8)
    seen = set()
    lever = dict(camera_centre_1=[0.06, 0.01, 0.03], camera_centre_2=[0.05, -0.02, 0.02],
                 tags_1=[[0.0, 0.1, 0.03], [0.0, -0.1, 0.03]], tags_2=[[0.1, 0.0, 0.02], [-0.1, 0.0, 0.02]])
    for k in range(24):
        w = exact_coop_window(flight, OBS, TGT, 3.0 + 0.2 * k, [3.0, 0.3, 2.0][k % 3],
                              rate_2=None if k % 4 == 2 else 30.0, sigma_rad=[1e-3, 1e-5, 0.0][k % 3], rng=rng,
                              **(lever if k % 2 else {}))
        if k % 6 == 5:
            w = _corrupt(w, rng, 0.03)
        for reject in (True, False):
            a, b = solve_linear(w, reject_outliers=reject), solve_linear_general(w, reject_outliers=reject)
            _same_solution(a, b)
            seen.add(a.status.split(":")[0])
    from tests.test_coop_solvers import _constant_velocity_window

    for w in (_constant_velocity_window(np.array([0.3, -0.2, 0.1])), _constant_velocity_window(np.zeros(3))):
        a, b = solve_linear(w), solve_linear_general(w)
        _same_solution(a, b)
        seen.add(a.status.split(":")[0])
    assert {"ok", "no_relative_acceleration", "model_error", "inconsistent"} <= seen, seen


def test_normal_matrix_is_dense_sigma_lin_with_lambda_eliminated(flight):
    """N is the Schur complement of the lambda block of A^T A (independently assembled), after centring."""
    w = exact_coop_window(flight, OBS, TGT, 5.0, 2.0, sigma_rad=1e-3, rng=np.random.default_rng(1))
    a, b = dense_sigma_lin(w)
    n = len(w.cam1)
    ata, atb = a.T @ a, a.T @ b
    k = slice(0, 15)
    lam = slice(15, 15 + n)
    schur = ata[k, k] - ata[k, lam] @ np.linalg.solve(ata[lam, lam], ata[lam, k])
    rhs = atb[k] - ata[k, lam] @ np.linalg.solve(ata[lam, lam], atb[lam])
    rows1, _ = camera_rows(w)
    nu, mu = _sync_rows(w, rows1.direction)
    normal, rhs_c, tbar, ubar = normal_equations(rows1.direction, rows1.times, rows1.offset_rot,
                                                 rows1.offset_fixed, nu, mu)
    # centred unknowns: x_c = T theta with xi' = xi + eta tbar + R ubar; the dense system is in -theta rows
    t_map = np.eye(15)
    for i in range(3):
        t_map[i, 3 + i] = tbar
        t_map[i, 6 + 3 * i:9 + 3 * i] = ubar
    t_x = t_map[np.argsort(X_TO_THETA)]  # rows in x order (theta = x[X_TO_THETA])
    # N_theta = T^T N_x T (x = T theta), and the dense cost is the same quadratic
    n_theta = t_x.T @ normal @ t_x
    rhs_theta = t_x.T @ rhs_c
    np.testing.assert_allclose(n_theta, schur, rtol=1e-9, atol=1e-9 * np.abs(schur).max())
    np.testing.assert_allclose(rhs_theta, rhs, rtol=1e-9, atol=1e-9 * np.abs(rhs).max())


def test_noise_free_one_camera_is_exact(flight):
    """One camera: Sigma_Lin is ill-conditioned (about 1e6): the QR path keeps 1e-8 exactness."""
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, rate_2=None)
    sol = solve_linear(w)
    p, v, r = coop_truth(flight, OBS, TGT, 8.0)
    assert sol.status == "ok"
    assert np.linalg.norm(sol.position - p) / np.linalg.norm(p) < 1e-8
    assert np.abs(sol.rotation - r).max() < 1e-8


def _corrupt(w, rng, fraction):
    cams = {}
    for key in ("cam1", "cam2"):
        cam = getattr(w, key)
        rows = rng.choice(len(cam), int(round(fraction * len(cam))), replace=False)
        b = cam.bearings.copy()
        d = rng.normal(size=(len(rows), 3))
        b[rows] = d / np.linalg.norm(d, axis=1, keepdims=True)
        cams[key] = dataclasses.replace(cam, bearings=b, tag_bearings=None)
    return dataclasses.replace(w, **cams)


def test_outlier_pass_removes_wrong_bearings(flight):
    """2% wrong bearings (random directions) in each camera: the paper's C alone is metres off and
    inconsistent; the rejection passes restore it. (At 5% and more the unweighted C is too far off for
    its own residuals to tell the outliers: ml handles those, tests/test_coop_robust.py.)"""
    rng = np.random.default_rng(5)
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, sigma_rad=1e-3, rng=rng)
    clean = solve_linear(w)
    assert clean.extra["outliers"] == 0  # nothing rejected on a clean window
    bad = _corrupt(w, rng, 0.02)
    plain = solve_linear(bad, reject_outliers=False)
    robust = solve_linear(bad)
    assert plain.status.startswith("inconsistent: "), plain.status
    assert robust.status == "ok" and robust.extra["outliers"] >= 2 * int(round(0.02 * len(w.cam1)))
    p, _, r = coop_truth(flight, OBS, TGT, 8.0)
    err_plain = np.linalg.norm(plain.position - p)
    err_robust = np.linalg.norm(robust.position - p)
    assert err_robust < 0.2 * err_plain


def test_batch_matches_single_with_diagnostics(flight):
    windows = [exact_coop_window(flight, OBS, TGT, 4.0 + 0.3 * k, 2.0, sigma_rad=1e-3, rng=np.random.default_rng(k))
               for k in range(4)]
    rows = [camera_rows(w) for w in windows]
    i, j = windows[0].sync_pairs.T
    args = (np.stack([r[0].direction for r in rows]), np.stack([r[0].times for r in rows]),
            np.stack([r[0].offset_rot for r in rows]), np.stack([r[0].offset_fixed for r in rows]),
            np.stack([r[1].direction[j] for r in rows]), np.stack([r[0].direction[i] for r in rows]))
    xi, eta, rot, diag = solve_linear_batch(*args, diagnostics=True)
    for k, w in enumerate(windows):
        sol = solve_linear(w, reject_outliers=False)
        xi_d, eta_d, rot_d, _ = solve_linear_dense(w)
        np.testing.assert_allclose(rot[k], rot_d, atol=1e-10)
        np.testing.assert_allclose(xi[k], xi_d, atol=1e-9)
        np.testing.assert_allclose(eta[k], eta_d, atol=1e-9)
        cam1 = np.sqrt(np.mean(np.square(_camera1_angles(w, xi[k], eta[k], rot[k]))))
        assert diag["residual_rms_rad"][k] == pytest.approx(cam1, rel=1e-9)
        assert diag["condition_number"][k] == pytest.approx(sol.condition_number, rel=5.0)  # 2-norm vs 1-norm


def _camera1_angles(w, xi, eta, rot):
    rows1, _ = camera_rows(w)
    ray = xi + np.outer(rows1.times, eta) + rows1.offset_rot @ rot.T - rows1.offset_fixed
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    return np.arccos(np.clip(np.einsum("ni,ni->n", ray, rows1.direction), -1, 1))


def test_lever_arm_bias_is_reported_as_model_error(flight):
    """Two cameras with lever arms and tiny noise: eq. 9's antiparallel-pair assumption biases C by about
    lever / distance, far above the noise; the status says it is that approximation, not outliers."""
    lever = dict(camera_centre_1=[0.06, 0.01, 0.03], camera_centre_2=[0.05, -0.02, 0.02],
                 tags_1=[[0.0, 0.1, 0.03], [0.0, -0.1, 0.03]], tags_2=[[0.1, 0.0, 0.02], [-0.1, 0.0, 0.02]])
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, sigma_rad=1e-5, rng=np.random.default_rng(2), **lever)
    sol = solve_linear(w)
    assert sol.status.startswith("model_error: ") and "eq. 9 takes pair rays as antiparallel" in sol.status, sol.status
    far = _corrupt(w, np.random.default_rng(3), 0.3)  # 30% random rays: not explained by the lever arms
    assert solve_linear(far).status.startswith("inconsistent: "), solve_linear(far).status


def test_imu_error_allowance_matches_monte_carlo(flight):
    """imu_error_rad's accelerometer white-noise term is the variance of doubly integrated white noise:
    checked against simulated random walks (density sigma, 200 Hz, 1000 paths)."""
    from vifuse_cli.solvers.coop_common import imu_error_rad
    from vifuse_cli.solvers.problem import ImuNoiseParams

    density, rate = 2e-3, 200.0
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, rate_2=None)
    only_accel = ImuNoiseParams(gyro_noise_density=0.0, gyro_random_walk=0.0, accel_noise_density=density,
                                accel_random_walk=0.0, rate_hz=rate)
    silent = ImuNoiseParams(0.0, 0.0, 0.0, 0.0, rate)
    w = dataclasses.replace(w, noise_1=only_accel, noise_2=silent)
    rng = np.random.default_rng(0)
    dt = 1.0 / rate
    steps = int(round(w.cam1.times.max() / dt)) + 1
    accel = rng.normal(size=(1000, steps)) * density / np.sqrt(dt)  # white noise with that density
    pos = np.cumsum(np.cumsum(accel, axis=1) * dt, axis=1) * dt
    idx = np.minimum(np.round(w.cam1.times / dt).astype(int), steps - 1)
    mc = float(np.sqrt(np.mean(pos[:, idx] ** 2)))  # RMS over paths and bearing times (one axis)
    assert imu_error_rad(w, 1.0) == pytest.approx(mc, rel=0.1)


def test_one_pass_lean_path_is_the_general_path_on_random_windows(flight):
    """The one-pass lean path of solve_linear (coop_linear._lean_solution: feature-major arrays, two Gram
    matrices, one product for every ray) against the general path (closed_form_c, trim_outliers,
    coop_common.finish: independent code, the previous implementation of the call) on 80 random windows:
    lengths, rates, camera-2 delays (unsynchronized, so fewer or no eq.-9 pairs), noise, lever arms on either
    camera, one or two cameras. Same status and extra keys; estimate, residual RMS, condition number and scale
    signals to 1e-9 relative (noise-free residuals, ~1e-13 rad, to 1e-13 absolute)."""
    from vifuse_cli.solvers.coop_linear import _lean_solution

    rng = np.random.default_rng(77)
    levers = [{}, LEVER1, dict(camera_centre_1=[0.05, 0.0, 0.0], camera_centre_2=[0.05, 0.0, 0.0],
                               tags_1=[[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]], tags_2=[[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]]),
              dict(camera_centre_2=[0.02, -0.03, 0.01], tags_1=[[0.05, 0.1, 0.02], [0.05, -0.1, 0.02]])]
    lean = 0
    for k in range(80):
        rate_1 = float(rng.choice([10.0, 30.0, 60.0]))
        rate_2 = [None, rate_1, 30.0, 10.0][k % 4]
        w = exact_coop_window(flight, OBS, TGT, float(rng.uniform(2.0, 6.0)), float(rng.uniform(0.8, 3.0)),
                              rate_1=rate_1, rate_2=rate_2, delay_2=[0.0, 0.0, 0.013][k % 3] if rate_2 else 0.0,
                              sigma_rad=[0.0, 1e-4, 1.11e-3, 5e-3][k % 4 if k % 8 < 4 else (k + 1) % 4], rng=rng,
                              **levers[k % 4])
        a = _lean_solution(w, 0.0)
        if a is None:  # ill-conditioned (one camera) or not consistent with the noise: the general path
            continue
        lean += 1
        b = solve_linear_general(w)
        assert a.status == b.status, (k, a.status, b.status)
        assert set(a.extra) == set(b.extra), k
        scale = max(np.linalg.norm(b.extra["xi_a"]), 1.0)
        for x, y in ((a.position, b.position), (a.velocity, b.velocity), (a.extra["xi_a"], b.extra["xi_a"]),
                     (a.extra["eta_a"], b.extra["eta_a"])):
            assert (x is None) == (y is None), k
            if x is not None:
                np.testing.assert_allclose(x, y, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(a.rotation, b.rotation, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.extra["rot_a"], b.extra["rot_a"], rtol=0, atol=1e-9)
        assert a.residual_rms_rad == pytest.approx(b.residual_rms_rad, rel=1e-9, abs=1e-13), k
        assert a.condition_number == pytest.approx(b.condition_number, rel=1e-9), k
        for key in ("scale_snr", "scale_signal_rad", "imu_motion_snr"):
            if key in b.extra:
                assert a.extra[key] == pytest.approx(b.extra[key], rel=1e-9), (k, key)
        assert a.extra["r_orthonormality"] == pytest.approx(b.extra["r_orthonormality"], rel=1e-6, abs=1e-12), k
        assert a.extra["lever_arms"] == b.extra["lever_arms"] and a.extra["outliers"] == 0
    assert lean >= 25, lean  # 31 of the 80 (the rest: one camera, ill-conditioned; eq. 9 with lever arms, model_error)


def test_rotation_projection_of_rank_two_matrices_is_a_rotation():
    """Near rank 2 (one camera, weak excitation) det(raw R) is rounding noise: the projection's sign must come from
    the SVD factors (a wrong one returned a reflection that ml then refined into an `ok` answer)."""
    from vifuse_cli.solvers.coop_common import project_rotation

    rng = np.random.default_rng(5)
    for k in range(300):
        u, _, vt = np.linalg.svd(rng.normal(size=(3, 3)))
        raw = u @ np.diag([rng.uniform(1, 3), rng.uniform(0.1, 1), 10.0 ** -rng.uniform(14, 18) * (k % 3 - 1)]) @ vt
        rot = project_rotation(raw)
        uu, _, vv = np.linalg.svd(raw)
        expected = uu @ np.diag([1.0, 1.0, np.sign(np.linalg.det(uu) * np.linalg.det(vv))]) @ vv
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(rot, expected, atol=1e-9)
