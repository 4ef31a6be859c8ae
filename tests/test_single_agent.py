"""Single-agent solver (Martinelli, T-RO 2012): exactness on noise-free windows, the minimal cases,
the |chi| = g global minimizer against brute force, bias Jacobians, observability statuses."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import minimize

from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import exact_single_window, single_truth
from vifuse_cli.solvers.single_agent import DEFAULT_SINGLE_METHOD, SINGLE_METHODS, bias_method, closed_form
from vifuse_cli.solvers.single_closed_form import (
    build_system,
    depth_weights,
    reduce_system,
    rotation_integrals,
    solve_gravity_constrained,
    sphere_constrained_minimum,
    sphere_lagrange_eigen,
)
from vifuse_cli.solvers.single_ml import cramer_rao_bound, ml_method
from vifuse_cli.solvers.single_simulation import (
    add_accel_bias,
    exact_rotation_integrals,
    paper_trial,
    preintegrate_samples,
    room_tags,
    room_trial,
    with_exact_integrals,
)

G = 9.81


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(11)
    flight = random_flight(rng, n_agents=1, duration=12.0)
    tags = room_tags(rng, 5)
    return flight, flight.names[0], tags


def _max_error(cand_or_sol, truth, bias=None):
    feats, vel, chi = truth
    get = (lambda k: cand_or_sol[k]) if isinstance(cand_or_sol, dict) else (lambda k: getattr(cand_or_sol, k))
    err = max(np.abs(get("velocity") - vel).max(), np.abs(get("gravity") - chi).max(),
              np.nanmax(np.abs(get("features") - feats)))
    if bias is not None:
        err = max(err, np.abs(get("accel_bias") - bias).max())
    return err


def test_registry():
    assert set(SINGLE_METHODS) == {"closed-form", "constrained", "bias", "ml"}
    assert DEFAULT_SINGLE_METHOD in SINGLE_METHODS


@pytest.mark.parametrize("at", ["end", "start"])
@pytest.mark.parametrize("method", ["closed-form", "constrained", "bias", "ml"])
def test_noise_free_exact_recovery(scene, method, at):
    flight, agent, tags = scene
    t0, length = 5.0, 3.0
    window = exact_single_window(flight, agent, tags, t0, length, rate=30.0, camera_centre=[0.06, -0.01, 0.03], at=at)
    bias = None
    if method in ("bias", "ml"):
        bias = np.array([0.04, -0.06, 0.03])
        window = add_accel_bias(with_exact_integrals(window, flight, t0), bias)
    truth = single_truth(flight, agent, tags, t0 + (length if at == "end" else 0.0))
    sol = SINGLE_METHODS[method](window)
    assert sol.status == "ok"
    assert _max_error(sol, truth, bias) < 1e-8
    assert abs(sol.extra["speed"] - np.linalg.norm(truth[1])) < 1e-8
    np.testing.assert_allclose(sol.extra["distances"], np.linalg.norm(truth[0], axis=1), atol=1e-8)
    assert sol.candidate_costs[0] < 1e-18


def _paper(seed, n_features, n_obs, bias=None):
    trial = paper_trial(np.random.default_rng(seed), n_features, n_obs, mu_a=0.3, sigma_gyro_deg=0.0, sigma_acc=0.0,
                        sigma_bearing_deg=0.0, accel_bias=bias, mean_rate_deg=0.0 if bias is None else 40.0)
    return trial, (trial.features_b, trial.velocity_b, trial.gravity_b)


@pytest.mark.parametrize("n_features,n_obs", [(1, 4), (2, 3), (3, 3)])
@pytest.mark.parametrize("method", ["closed-form", "constrained"])
def test_minimal_cases_two_solutions_truth_among_them(method, n_features, n_obs):
    for seed in range(3):
        trial, truth = _paper(seed, n_features, n_obs)
        sol = SINGLE_METHODS[method](trial.window)
        cands = sol.extra["candidates"]
        assert len(cands) == 2 and len(sol.candidate_costs) == 2
        assert min(_max_error(c, truth) for c in cands) < 1e-8
        assert all(abs(np.linalg.norm(c["gravity"]) - G) < 1e-8 for c in cands)
        # the selected candidate is first
        assert _max_error(cands[0], (sol.features, sol.velocity, sol.gravity)) == 0.0


def test_minimal_case_with_bias_two_solutions():
    bias = np.array([0.1, -0.05, 0.08])
    trial, truth = _paper(4, 2, 4, bias)
    sol = bias_method(trial.window)
    cands = sol.extra["candidates"]
    assert len(cands) == 2
    assert min(_max_error(c, truth, bias) for c in cands) < 1e-8


@pytest.mark.parametrize("n_features,n_obs", [(1, 5), (1, 7), (2, 4), (4, 6)])
def test_overdetermined_closed_form_unique_and_exact(n_features, n_obs):
    trial, truth = _paper(7, n_features, n_obs)
    for method in ("closed-form", "constrained"):
        sol = SINGLE_METHODS[method](trial.window)
        assert sol.status == "ok" and len(sol.candidate_costs) == 1
        assert _max_error(sol, truth) < 1e-8


def test_paper_closed_form_unweighted_is_exact_too():
    trial, truth = _paper(3, 2, 6)
    assert _max_error(closed_form(trial.window, reweight=0), truth) < 1e-8


def _random_sphere_problem(rng, singular=False):
    a = rng.normal(size=(5, 3))
    if singular:
        a[:, 2] = a[:, 0] + a[:, 1]
    q = a.T @ a
    lin = a.T @ rng.normal(size=5) * rng.uniform(0.1, 20)
    return q, lin


def _brute_force_sphere(q, lin, radius):
    best = None
    th, ph = np.meshgrid(np.linspace(0, np.pi, 91), np.linspace(-np.pi, np.pi, 181), indexing="ij")
    pts = radius * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    vals = np.einsum("ni,ij,nj->n", pts, q, pts) - 2 * pts @ lin
    f = lambda x: (lambda p: p @ q @ p - 2 * lin @ p)(radius * x / np.linalg.norm(x))
    for i in np.argsort(vals)[:5]:
        r = minimize(f, pts[i], method="BFGS", options={"gtol": 1e-12})
        x = radius * r.x / np.linalg.norm(r.x)
        if best is None or f(x) < f(best):
            best = x
    return best, f(best)


def test_sphere_minimum_is_global_against_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(30):
        q, lin = _random_sphere_problem(rng)
        sols, lam, hard = sphere_constrained_minimum(q, lin, G)
        x = sols[0]
        cost = x @ q @ x - 2 * lin @ x
        ref, ref_cost = _brute_force_sphere(q, lin, G)
        assert abs(np.linalg.norm(x) - G) < 1e-10
        assert cost <= ref_cost + 1e-9 * max(1.0, abs(ref_cost))
        np.testing.assert_allclose(x, ref, atol=1e-5)
        # lambda* below sigma_min, equal to the smallest real eigenvalue of the 6x6 linearization
        sig, u = np.linalg.eigh(q)
        assert lam <= sig[0] + 1e-12
        assert abs(lam - sphere_lagrange_eigen(sig, u.T @ lin, G)) < 1e-7 * max(1.0, abs(lam))


def test_sphere_hard_case_gives_two_global_minimizers():
    rng = np.random.default_rng(1)
    q, _ = _random_sphere_problem(rng, singular=True)
    sig, u = np.linalg.eigh(q)
    lin = q @ rng.normal(size=3) * 0.1  # in the range of q: no component on its null vector
    sols, lam, hard = sphere_constrained_minimum(q, lin, G)
    assert hard and len(sols) == 2
    ref, ref_cost = _brute_force_sphere(q, lin, G)
    for x in sols:
        assert abs(np.linalg.norm(x) - G) < 1e-10
        assert x @ q @ x - 2 * lin @ x <= ref_cost + 1e-8 * max(1.0, abs(ref_cost))


@pytest.mark.parametrize("with_bias", [False, True])
def test_constrained_window_against_brute_force_on_the_sphere(scene, with_bias):
    """Noisy window: the secular-equation solution vs direct minimization of the weighted cost over chi on
    the sphere, every other unknown (features, V, bias) eliminated by plain least squares."""
    flight, agent, tags = scene
    trial = room_trial(np.random.default_rng(5), flight, agent, tags, 5.0, 2.0, sigma_bearing=np.radians(1.0))
    sys = build_system(trial.window, with_bias)
    weights = depth_weights(sys, None)
    red = reduce_system(sys, weights)
    res = solve_gravity_constrained(red, G)
    chi = res.candidates[0].y[3:6]
    # independent cost: stack the full projected system (features, V, [bias] unknown) for a given chi
    mu, d, r = sys.mu, sys.design, sys.known
    n, k = len(mu), len(sys.used_features)
    proj = np.eye(3)[None] - np.einsum("ni,nj->nij", mu, mu)
    sw = np.sqrt(weights)[:, None, None]
    a_f = np.zeros((n, 3, 3 * k))
    for j in range(n):
        a_f[j, :, 3 * sys.feature_slot[j]: 3 * sys.feature_slot[j] + 3] = np.eye(3)
    others = [slice(0, 3)] + ([slice(6, 9)] if with_bias else [])
    a_o = np.concatenate([a_f] + [d[:, :, s] for s in others], axis=2)
    a_o = (sw * proj @ a_o).reshape(3 * n, -1)

    b0 = (sw * proj @ r[:, :, None])[:, :, 0].reshape(-1)
    b_chi = (sw * proj @ d[:, :, 3:6]).reshape(3 * n, 3)
    q_o, _ = np.linalg.qr(a_o)  # dense projector onto the complement of the other unknowns' columns
    res0, res_chi = b0 - q_o @ (q_o.T @ b0), b_chi - q_o @ (q_o.T @ b_chi)

    def cost(c):
        e = res0 - res_chi @ c
        return e @ e

    f = lambda s: cost(G * s / np.linalg.norm(s))
    best = None
    for start in [chi, -chi, *np.eye(3), *(-np.eye(3))]:
        out = minimize(f, start / G, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 4000})
        if best is None or out.fun < best.fun:
            best = out
    chi_ref = G * best.x / np.linalg.norm(best.x)
    assert cost(chi) <= best.fun * (1 + 1e-8) + 1e-14
    assert np.degrees(np.arccos(np.clip(chi @ chi_ref / G**2, -1, 1))) < 1e-3


def test_rotation_integrals_and_sample_preintegration(scene):
    flight, agent, _ = scene
    t0 = 5.0
    times = t0 + np.arange(0.0, 3.0 + 1e-9, 1 / 30)
    h, g = exact_rotation_integrals(flight, agent, t0, times)
    window = exact_single_window(flight, agent, np.zeros((1, 3)) + 3.0, t0, 3.0)
    h_a, g_a = rotation_integrals(window.imu.times, window.imu.rot_1)
    # from the 30 Hz rotations only: second order, small but not exact
    assert np.abs(h_a - h).max() < 1e-4 and np.abs(g_a - g).max() < 1e-4
    # constant rotation rate, ZOH preintegration of exact samples is exact: G = int int C for C = Exp(w t)
    w = np.array([0.3, -0.2, 0.5])
    dt = 0.01
    pre = preintegrate_samples(dt, np.tile(w, (301, 1)), np.tile([0.0, 0.0, 9.81], (301, 1)), midpoint=False)
    from vifuse_cli.geometry import so3_exp

    np.testing.assert_allclose(pre.rot[-1], so3_exp(w * 3.0), atol=1e-12)
    s = np.linspace(0, 3.0, 20001)
    cs = np.array([so3_exp(w * x) for x in s])
    from scipy.integrate import cumulative_simpson

    h_ref = cumulative_simpson(cs, x=s, axis=0, initial=0)
    g_ref = cumulative_simpson(h_ref, x=s, axis=0, initial=0)
    np.testing.assert_allclose(pre.rot_int[-1], h_ref[-1], atol=1e-9)
    np.testing.assert_allclose(pre.rot_dint[-1], g_ref[-1], atol=1e-9)
    np.testing.assert_allclose(pre.beta[-1], g_ref[-1] @ [0.0, 0.0, 9.81], atol=1e-8)


def test_ml_from_a_perturbed_start_converges_to_the_truth(scene):
    flight, agent, tags = scene
    window = exact_single_window(flight, agent, tags, 6.0, 2.0, rate=15.0)
    bias = np.array([-0.05, 0.02, 0.07])
    window = add_accel_bias(with_exact_integrals(window, flight, 6.0), bias)
    truth = single_truth(flight, agent, tags, 8.0)
    from vifuse_cli.solvers.single_ml import make_problem, reference_state, refine

    sys = build_system(window, True)
    prob = make_problem(window, sys.used_features, True, False)
    st = flight.state(np.array([6.0]))[agent]
    r = st.rotation[0]
    f_n = (tags - st.position[0]) @ r
    v_n = r.T @ st.velocity[0]
    chi_n = r.T @ np.array([0, 0, -G])
    rng = np.random.default_rng(0)
    res = refine(prob, f_n + rng.normal(0, 0.2, f_n.shape), v_n + 0.1, chi_n + rng.normal(0, 0.5, 3), bias * 0)
    state = reference_state(window, prob, res.features_n, res.velocity_n, res.gravity_n, res.accel_bias, res.gyro_bias)
    np.testing.assert_allclose(state[0:3], truth[1], atol=1e-8)
    np.testing.assert_allclose(state[3:6], truth[2], atol=1e-8)
    np.testing.assert_allclose(state[6:9], bias, atol=1e-8)
    np.testing.assert_allclose(state[9:].reshape(-1, 3), truth[0], atol=1e-8)


def test_gyro_bias_jacobians_against_finite_differences(scene):
    """First-order gyro-bias Jacobians (ml's optional gyro bias): H = d phi / d b_g and d beta / d b_g from the
    sample preintegrator, and the 30 Hz approximation ml uses, against re-preintegrating with a perturbed gyro."""
    from vifuse_cli.geometry import so3_log
    from vifuse_cli.solvers.single_ml import gyro_bias_jacobians

    flight, agent, _ = scene
    dt = 0.005
    t = np.arange(5.0, 7.0 + 1e-9, dt)
    st = flight.state(t)[agent]
    f = st.specific_force_b(flight.gravity)
    p0 = preintegrate_samples(dt, st.omega_b, f)
    idx = np.arange(0, len(t), int(round(1 / 30 / dt)))
    _, jb30 = gyro_bias_jacobians(p0.times[idx], p0.rot[idx], p0.vel[idx], p0.rot_int[idx])
    d = 1e-5
    for c in range(3):
        e = np.zeros(3)
        e[c] = d
        p1 = preintegrate_samples(dt, st.omega_b + e, f)
        # measured with a bias: beta_meas = beta_true - Jb b_g, C_meas = Exp(H b_g) C_true
        np.testing.assert_allclose(so3_log(p1.rot[-1] @ p0.rot[-1].T) / d, p0.rot_int[-1][:, c], atol=1e-5)
        fd_beta = (p1.beta[-1] - p0.beta[-1]) / d
        np.testing.assert_allclose(fd_beta, -p0.beta_gyro[-1][:, c], atol=0.01 * np.abs(fd_beta).max())
        np.testing.assert_allclose(fd_beta, -jb30[-1][:, c], atol=0.02 * np.abs(fd_beta).max())


def test_ml_covariance_is_the_crb_at_the_truth(scene):
    flight, agent, tags = scene
    t0 = 5.0
    window = exact_single_window(flight, agent, tags, t0, 2.0, rate=10.0, sigma_rad=np.radians(0.5),
                                 rng=np.random.default_rng(1))
    window = replace(window, sigma_rad=np.full(len(window.sigma_rad), np.radians(0.5)))
    st = flight.state(np.array([t0]))[agent]
    r = st.rotation[0]
    crb = cramer_rao_bound(window, (tags - st.position[0]) @ r, r.T @ st.velocity[0], r.T @ [0, 0, -G],
                           accel_bias=False)
    sol = ml_method(window, estimate_accel_bias=False)
    assert sol.covariance.shape == crb.shape == (6 + 3 * len(tags),) * 2
    # same information at a nearby point: within 20% on the speed block
    np.testing.assert_allclose(np.sqrt(np.diag(sol.covariance)[:3]), np.sqrt(np.diag(crb)[:3]), rtol=0.2)
    # the gravity block is rank 2 (on the sphere)
    assert np.linalg.matrix_rank(crb[3:6, 3:6], tol=1e-12 * np.abs(crb).max()) == 2


def test_status_constant_velocity_has_no_scale():
    flight = random_flight(np.random.default_rng(2), scenario="hover", n_agents=1, duration=10.0)
    tags = room_tags(np.random.default_rng(3), 4)
    window = exact_single_window(flight, flight.names[0], tags, 5.0, 2.0, rate=10.0)
    for method in ("closed-form", "constrained", "bias", "ml"):
        sol = SINGLE_METHODS[method](window)
        assert sol.status.startswith("constant_velocity: "), (method, sol.status)
        assert "property 8" in sol.status and sol.velocity is None


def test_status_too_few_images_and_no_parallax():
    trial, _ = _paper(0, 1, 3)
    sol = closed_form(trial.window)
    assert sol.status == "too_few_images: 3 (theorem 1 needs 4 with 1 feature)"
    trial, _ = _paper(0, 2, 2)
    assert closed_form(trial.window).status == "too_few_images: 2 (theorem 1 needs 3 with 2 features)"
    trial, _ = _paper(0, 1, 5)
    assert bias_method(trial.window).status == ("too_few_images: 5 (property 13 with the accelerometer bias needs 6 "
                                                "with 1 feature)")
    # the same bearing repeated: no parallax, the feature cannot be located
    w = trial.window
    still = replace(w, bearings=np.repeat(w.bearings[:1], len(w.bearings), axis=0),
                    imu=replace(w.imu, rot_1=np.repeat(np.eye(3)[None], len(w.bearings), axis=0)))
    assert closed_form(still).status.startswith("no_parallax: no feature seen in two images with parallax")


def test_status_bias_without_rotation():
    trial, _ = _paper(1, 3, 8)
    w = trial.window
    flat = replace(w, imu=replace(w.imu, rot_1=np.repeat(np.eye(3)[None], len(w.bearings), axis=0)))
    sol = bias_method(flat)
    assert sol.status.startswith("bias_without_rotation: the body turned 0.00 deg < 0.5 deg (property 13")


def test_ml_without_rotation_falls_back_to_no_bias_and_says_why():
    trial, truth = _paper(1, 3, 8)
    w = trial.window
    flat = replace(w, imu=replace(w.imu, rot_1=np.repeat(np.eye(3)[None], len(w.bearings), axis=0)))
    sol = ml_method(flat)
    assert sol.status == "ok" and sol.accel_bias is None
    assert "accelerometer bias not estimated (bias_without_rotation: the body turned" in sol.extra["note"]
