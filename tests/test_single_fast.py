"""The fast single-agent linear paths (normal equations from time moments: the Cholesky path of the single-window
methods and the lean core of the batched path, 3x3 feature blocks eliminated by cofactors) against the dense
formulation computed independently: the paper's appendix-C system with the depths lambda_j as unknowns, stacked
and solved by ``np.linalg.lstsq``, and against the QR/SVD reference path."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.single_fixtures import drop_bearings
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import exact_single_window, single_truth
from vifuse_cli.solvers.single_closed_form import (
    build_system,
    depth_weights,
    lean_layout_of_system,
    lean_linear,
    lean_solve,
    normal_equations,
    reduce_system,
    solve_constrained_fast,
    solve_gravity_constrained,
    solve_linear,
    solve_unconstrained_fast,
    state_at_reference,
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


# --------------------------------------------------------------------------- the lean core (batched solve path)


@pytest.fixture(scope="module")
def noisy_windows():
    """Noisy room windows of 3-7 features, some with dropped bearings, some with per-bearing sigmas."""
    rng = np.random.default_rng(41)
    out = []
    for i in range(6):
        flight = random_flight(rng, n_agents=1, duration=12.0)
        tags = room_tags(rng, int(rng.integers(3, 8)))
        w = room_trial(rng, flight, flight.names[0], tags, float(rng.uniform(4.0, 8.0)), 3.0, camera_rate=10.0,
                       sigma_bearing=np.radians(0.2), camera_centre=np.array([0.05, 0.01, -0.02])).window
        if i % 2:
            w = drop_bearings(w, rng, 0.3)
        if i % 3 == 2:
            w = replace(w, sigma_rad=w.sigma_rad * rng.uniform(0.5, 2.0, len(w.sigma_rad)))
        out.append(w)
    return out


def test_lean_pass_equals_dense_lambda_lstsq(noisy_windows):
    """One pass (reweight=0: weights 1 / sigma_j^2, per-bearing sigmas) of the lean closed form against the
    appendix-C system with the depths as unknowns, solved densely by lstsq (independent computation)."""
    for w in noisy_windows:
        sys = build_system(w)
        sol = lean_solve(lean_layout_of_system(sys, G), False, reweight=0)
        assert sol.ok[0]
        a, b = dense_lambda_system(sys, depth_weights(sys, None))
        x = np.linalg.lstsq(a, b, rcond=None)[0]
        k = len(sys.used_features)
        np.testing.assert_allclose(sol.y[0], x[3 * k: 3 * k + 6], rtol=0, atol=1e-9 * np.abs(x[3 * k: 3 * k + 6]).max())
        np.testing.assert_allclose(sol.features.ravel(), x[:3 * k], rtol=0, atol=1e-9 * np.abs(x[:3 * k]).max())


def test_lean_constrained_pass_equals_the_qr_path(noisy_windows):
    """One |chi| = g pass: the QR/SVD path's global minimizer (secular equation on the SVD of the reduced factor)
    and its Lagrange multiplier; |chi| = g exactly."""
    for w in noisy_windows:
        sys = build_system(w)
        sol = lean_solve(lean_layout_of_system(sys, G), True, reweight=0)
        assert sol.ok[0]
        ref = solve_gravity_constrained(reduce_system(sys, depth_weights(sys, None)), G)
        np.testing.assert_allclose(sol.y[0], ref.candidates[0].y, rtol=0, atol=1e-9 * np.abs(ref.candidates[0].y).max())
        np.testing.assert_allclose(sol.features, ref.candidates[0].features, rtol=0,
                                   atol=1e-9 * np.abs(ref.candidates[0].features).max())
        assert abs(np.linalg.norm(sol.y[0, 3:6]) - G) < 1e-12
        assert sol.lagrange[0] == pytest.approx(float(ref.note.split()[2]), rel=1e-3)  # the note rounds to 4 digits


@pytest.mark.parametrize("constrain", [False, True])
def test_lean_reweighted_method_equals_the_reference_path(noisy_windows, constrain):
    """The whole method (3 depth / Huber passes): estimate, bearing cost, positive depths, condition number and
    singular-value ratios as the QR/SVD path (``solve_linear(fast=False)``) computes them."""
    for w in noisy_windows:
        lean = lean_linear(build_system(w), G, constrain)
        ref = solve_linear(build_system(w), G, constrain, fast=False)
        assert lean is not None and len(ref.candidates) == 1
        a, r = lean.candidates[0], ref.candidates[0]
        np.testing.assert_allclose(a.y, r.y, rtol=0, atol=1e-9 * np.abs(r.y).max())
        np.testing.assert_allclose(a.features, r.features, rtol=0, atol=1e-9 * np.abs(r.features).max())
        assert abs(a.cost - r.cost) <= 1e-8 * r.cost
        assert a.positive_depth == r.positive_depth
        assert lean.condition_number == pytest.approx(ref.condition_number, rel=1e-6)
        np.testing.assert_allclose(lean.eigen_ratio, ref.eigen_ratio, rtol=1e-6)


@pytest.mark.parametrize("constrain", [False, True])
def test_lean_noise_free_exact(constrain):
    rng = np.random.default_rng(5)
    flight = random_flight(rng, n_agents=1, duration=12.0)
    tags = room_tags(rng, 5)
    agent = flight.names[0]
    w = exact_single_window(flight, agent, tags, 5.0, 3.0, rate=10.0, camera_centre=[0.06, -0.01, 0.03])
    w = drop_bearings(w, rng, 0.25)
    sys = build_system(w)
    lean = lean_linear(sys, G, constrain)
    assert lean is not None
    feats, vel, chi = state_at_reference(w, sys, lean.candidates[0].features, lean.candidates[0].y)[:3]
    truth = single_truth(flight, agent, tags, 8.0)
    assert max(np.abs(feats - truth[0]).max(), np.abs(vel - truth[1]).max(), np.abs(chi - truth[2]).max()) < 1e-8
    assert lean.candidates[0].cost < 1e-18


def test_lean_gate_refuses_a_feature_without_parallax(noisy_windows):
    """A feature whose rays are nearly parallel (1e-8 rad apart: located by build_system, but its 3x3 block is
    singular to ~1e-16) is refused by the gate: not ok (the caller takes the reference path), not a guess."""
    w = noisy_windows[0]
    rows = np.flatnonzero(w.feature_index == 0)
    bearings = w.bearings.copy()
    direction = w.imu.rot_1[rows[0]] @ bearings[rows[0]]
    wobble = 1e-8 * np.random.default_rng(0).normal(size=(len(rows), 3))
    bearings[rows] = np.einsum("nji,nj->ni", w.imu.rot_1[rows], direction + wobble)  # ~ the same ray in N
    sys = build_system(replace(w, bearings=bearings))
    assert 0 in sys.used_features
    for constrain in (False, True):
        assert not lean_solve(lean_layout_of_system(sys, G), constrain, reweight=0).ok[0]
