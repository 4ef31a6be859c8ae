"""The fast single-agent linear path (normal equations from time moments, Cholesky, secular equation on the
3x3 Schur complement) against the dense formulation computed independently: the paper's appendix-C system
with the depths lambda_j as unknowns, stacked and solved by ``np.linalg.lstsq``."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.solvers.single_closed_form import (
    build_system,
    depth_weights,
    normal_equations,
    reduce_system,
    solve_constrained_fast,
    solve_gravity_constrained,
    solve_linear,
    solve_unconstrained_fast,
)
from vifuse_cli.solvers.single_simulation import room_tags, room_trial, with_exact_integrals

G = 9.81
PRIOR = 0.1


@pytest.fixture(scope="module")
def noisy():
    rng = np.random.default_rng(21)
    flight = random_flight(rng, n_agents=1, duration=12.0)
    tags = room_tags(rng, 5)
    trial = room_trial(np.random.default_rng(3), flight, flight.names[0], tags, 5.0, 3.0, camera_rate=10.0,
                       sigma_bearing=np.radians(0.3), camera_centre=np.array([0.05, 0.01, -0.02]))
    return with_exact_integrals(trial.window, flight, round(trial.window.t_start_ns * 1e-9, 6))


def dense_lambda_system(sys, weights, prior_sigma=None):
    """Appendix C as written: unknowns [F_1..F_K, V, chi, (b_a), lambda_1..lambda_n], one 3-vector equation
    ``F_k + D_j y - lambda_j mu_j = r_j`` per bearing, each weighted by sqrt(w_j); a Python loop over bearings."""
    n, k, m = len(sys.mu), len(sys.used_features), sys.m
    a = np.zeros((3 * n, 3 * k + m + n))
    b = np.zeros(3 * n)
    for j in range(n):
        sw = np.sqrt(weights[j])
        rows = slice(3 * j, 3 * j + 3)
        f = sys.feature_slot[j]
        a[rows, 3 * f: 3 * f + 3] = sw * np.eye(3)
        a[rows, 3 * k: 3 * k + m] = sw * sys.design[j]
        a[rows, 3 * k + m + j] = -sw * sys.mu[j]
        b[rows] = sw * sys.known[j]
    if prior_sigma:
        pr = np.zeros((3, a.shape[1]))
        pr[:, 3 * k + 6: 3 * k + 9] = np.eye(3) / prior_sigma
        a, b = np.vstack([a, pr]), np.concatenate([b, np.zeros(3)])
    return a, b


def _weights(sys, seed):
    return depth_weights(sys, None) * np.random.default_rng(seed).uniform(0.2, 3.0, len(sys.mu))


@pytest.mark.parametrize("with_bias", [False, True])
def test_unconstrained_fast_equals_dense_lambda_lstsq(noisy, with_bias):
    sys = build_system(noisy, with_bias)
    weights = _weights(sys, 1)
    prior = PRIOR if with_bias else None
    a, b = dense_lambda_system(sys, weights, prior)
    x = np.linalg.lstsq(a, b, rcond=None)[0]
    k, m = len(sys.used_features), sys.m
    res = solve_unconstrained_fast(sys, weights, prior)
    assert res is not None
    cand = res.candidates[0]
    np.testing.assert_allclose(cand.y, x[3 * k: 3 * k + m], rtol=0, atol=1e-10 * np.abs(x[3 * k: 3 * k + m]).max())
    np.testing.assert_allclose(cand.features.ravel(), x[:3 * k], rtol=0, atol=1e-10 * np.abs(x[:3 * k]).max())
    # the moments give the dense normal matrix (lambda eliminated) exactly
    an, bn, c0 = normal_equations(sys, weights, prior)
    q, _ = np.linalg.qr(a[:, 3 * k + m:])  # the lambda columns (and the prior rows have none)
    a_p = a[:, :3 * k + m] - q @ (q.T @ a[:, :3 * k + m])
    b_p = b - q @ (q.T @ b)
    np.testing.assert_allclose(an, a_p.T @ a_p, rtol=0, atol=1e-9 * np.abs(an).max())
    np.testing.assert_allclose(bn, a_p.T @ b_p, rtol=0, atol=1e-9 * np.abs(bn).max())
    assert abs(c0 - b_p @ b_p) <= 1e-9 * abs(c0)


@pytest.mark.parametrize("with_bias", [False, True])
def test_constrained_fast_is_the_dense_kkt_point_and_global(noisy, with_bias):
    """|chi| = g: the fast solution satisfies the KKT conditions of the dense lambda system (gradient zero in
    every unknown except chi, parallel to chi there) with the multiplier below the smallest eigenvalue of the
    dense Schur complement on chi (the global-minimum condition), and equals the QR/SVD path."""
    sys = build_system(noisy, with_bias)
    weights = _weights(sys, 2)
    prior = PRIOR if with_bias else None
    res = solve_constrained_fast(sys, weights, G, prior)
    assert res is not None and len(res.candidates) == 1
    cand = res.candidates[0]
    k = len(sys.used_features)
    chi = cand.y[3:6]
    assert abs(np.linalg.norm(chi) - G) < 1e-12
    a, b = dense_lambda_system(sys, weights, prior)
    others = np.r_[np.arange(3 * k + 3), np.arange(3 * k + 6, a.shape[1])]
    chi_cols = np.arange(3 * k + 3, 3 * k + 6)
    # the other unknowns (incl. every lambda) by dense least squares at this chi
    x_o = np.linalg.lstsq(a[:, others], b - a[:, chi_cols] @ chi, rcond=None)[0]
    np.testing.assert_allclose(x_o[3 * k: 3 * k + 3], cand.y[0:3], rtol=0, atol=1e-10 * np.abs(cand.y).max())
    np.testing.assert_allclose(x_o[:3 * k], cand.features.ravel(), rtol=0, atol=1e-10 * np.abs(x_o[:3 * k]).max())
    if with_bias:
        np.testing.assert_allclose(x_o[3 * k + 3: 3 * k + 6], cand.y[6:9], rtol=0, atol=1e-10)
    x = np.empty(a.shape[1])
    x[others], x[chi_cols] = x_o, chi
    grad = a.T @ (a @ x - b)
    lam = (grad[chi_cols] @ chi) / G**2  # grad = lambda chi on the chi block (gradient of the half cost)
    scale = np.abs(a.T @ b).max()
    np.testing.assert_allclose(grad[others], 0.0, atol=1e-9 * scale)
    np.testing.assert_allclose(grad[chi_cols], lam * chi, atol=1e-9 * scale)
    q, _ = np.linalg.qr(a[:, others])
    a_c = a[:, chi_cols] - q @ (q.T @ a[:, chi_cols])
    # KKT with M = A_c^T A_c (others eliminated): (M - lam I) chi = m; the global minimizer has lam <= eig_min(M)
    eig = np.linalg.eigvalsh(a_c.T @ a_c)
    assert lam <= eig[0] + 1e-9 * eig[-1]
    ref = solve_gravity_constrained(reduce_system(sys, weights, prior), G).candidates[0]
    np.testing.assert_allclose(cand.y, ref.y, rtol=0, atol=1e-9 * np.abs(ref.y).max())


@pytest.mark.parametrize("with_bias,constrain", [(False, False), (False, True), (True, True), (True, False)])
def test_fast_and_reference_paths_give_the_same_estimator(noisy, with_bias, constrain):
    """The whole reweighted method (3 passes, Huber) through the fast path and through the QR/SVD path."""
    sys_fast = build_system(noisy, with_bias)
    sys_ref = build_system(noisy, with_bias)
    fast = solve_linear(sys_fast, G, constrain, bias_prior_sigma=PRIOR, fast=True).candidates[0]
    ref = solve_linear(sys_ref, G, constrain, bias_prior_sigma=PRIOR, fast=False).candidates[0]
    np.testing.assert_allclose(fast.y, ref.y, rtol=0, atol=1e-9 * np.abs(ref.y).max())
    np.testing.assert_allclose(fast.features, ref.features, rtol=0, atol=1e-9 * np.abs(ref.features).max())
    assert abs(fast.cost - ref.cost) <= 1e-8 * ref.cost
