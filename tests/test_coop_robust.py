"""Robust cooperative ML: gross outliers (wrong blob pairings, a static tag taken for the other drone),
optimistic sigmas, and windows that must not be reported ``ok``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vifuse_cli.geometry import rotation_error_deg
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window
from vifuse_cli.solvers.coop import coop_methods
from vifuse_cli.solvers.coop_ml import solve_ml

OBS, TGT = "drone0", "drone1"
SIGMA = 1.2e-4


@pytest.fixture(scope="module")
def flight():
    return random_flight(np.random.default_rng(11))


def _random_directions(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _corrupt(cam, rows, new_bearings):
    """Replace the midpoint bearings (and every per-tag ray) of images ``rows`` by ``new_bearings``."""
    b = cam.bearings.copy()
    b[rows] = new_bearings
    tb = None
    if cam.tag_bearings is not None:
        tb = cam.tag_bearings.copy()
        tb[rows] = new_bearings[:, None, :]
    return dataclasses.replace(cam, bearings=b, tag_bearings=tb)


def _errors(sol, truth):
    p, v, r = truth
    return (np.linalg.norm(sol.position - p) / np.linalg.norm(p), np.linalg.norm(sol.velocity - v) / np.linalg.norm(v),
            float(rotation_error_deg(sol.rotation, r)))


def _window(flight, sigma=0.0, seed=0, **kw):
    rng = np.random.default_rng(seed)
    return exact_coop_window(flight, OBS, TGT, 5.0, 3.0, sigma_rad=sigma, rng=rng, **kw)


@pytest.mark.parametrize("fraction", [0.1, 0.2, 0.3])
def test_random_wrong_bearings_are_rejected(flight, fraction):
    """10-30% of both cameras' bearings replaced by random directions: P, V, R as on the clean window."""
    rng = np.random.default_rng(int(fraction * 100))
    w = _window(flight)
    cams = {}
    for key in ("cam1", "cam2"):
        cam = getattr(w, key)
        rows = rng.choice(len(cam), int(round(fraction * len(cam))), replace=False)
        cams[key] = _corrupt(cam, rows, _random_directions(rng, len(rows)))
    bad = dataclasses.replace(w, **cams)
    sol = solve_ml(bad)
    assert sol.status == "ok", sol.status
    truth = coop_truth(flight, OBS, TGT, 8.0)
    assert max(_errors(sol, truth)[:2]) < 1e-6 and _errors(sol, truth)[2] < 1e-5, _errors(sol, truth)
    n_bad = sum(int(round(fraction * len(getattr(w, k)))) for k in ("cam1", "cam2"))
    assert sol.extra["outliers"] == n_bad  # every wrong ray, and only those (they are far off)


def test_static_point_for_one_second(flight):
    """Camera 1 locks onto a static far tag for 1 s (a consistent wrong track, fixed direction in N1)."""
    w = _window(flight, sigma=SIGMA, seed=3)
    clean = solve_ml(w)
    cam = w.cam1
    rows = np.nonzero((cam.times > 1.0) & (cam.times <= 2.0))[0]
    direction = np.array([0.6, -0.3, 0.74])
    direction /= np.linalg.norm(direction)
    new = np.einsum("nji,j->ni", cam.imu.rot_1[rows], direction)  # C_1^T d: fixed in N1
    bad = dataclasses.replace(w, cam1=_corrupt(cam, rows, new))
    sol = solve_ml(bad)
    assert sol.status == "ok", sol.status
    assert sol.extra["outliers"] >= len(rows)
    truth = coop_truth(flight, OBS, TGT, 8.0)
    e_clean, e_bad = _errors(clean, truth), _errors(sol, truth)
    # as good as the clean answer, up to the information lost with those rays
    assert e_bad[0] < 3 * e_clean[0] + 1e-4 and e_bad[2] < 3 * e_clean[2] + 1e-3, (e_clean, e_bad)


def test_optimistic_sigmas_inflate_the_covariance(flight):
    """Noise 5x the stated sigma: the variance factor is about 25 and the covariance is scaled by it."""
    w = _window(flight, sigma=5 * SIGMA, seed=5)
    stated = dataclasses.replace(w, cam1=dataclasses.replace(w.cam1, sigma_rad=np.full(len(w.cam1), SIGMA)),
                                 cam2=dataclasses.replace(w.cam2, sigma_rad=np.full(len(w.cam2), SIGMA)))
    honest = solve_ml(w)
    sol = solve_ml(stated)
    assert sol.status == "ok", sol.status
    assert 3.5 < sol.extra["noise_scale"] < 6.5
    assert honest.extra["noise_scale"] < 1.5
    ratio = np.diag(sol.covariance) / np.diag(honest.covariance)
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio
    assert sol.extra["outliers"] <= 0.01 * sol.extra["n_rays"] + 1


def test_hopeless_window_is_not_ok(flight):
    """Most bearings wrong (70%): no method reports ok with residuals of tens of degrees."""
    rng = np.random.default_rng(9)
    w = _window(flight, sigma=SIGMA, seed=9)
    cams = {}
    for key in ("cam1", "cam2"):
        cam = getattr(w, key)
        rows = rng.choice(len(cam), int(0.7 * len(cam)), replace=False)
        cams[key] = _corrupt(cam, rows, _random_directions(rng, len(rows)))
    bad = dataclasses.replace(w, **cams)
    for name, fn in coop_methods().items():
        sol = fn(bad)
        assert sol.status != "ok" or sol.residual_rms_rad < 50 * SIGMA, (name, sol.status, sol.residual_rms_rad)
    assert solve_ml(bad).status.startswith("inconsistent: ")


def test_analytic_and_ml_covariances_agree(flight):
    """One rotation convention (left, in B1): analytic's and ml's (bearings only) covariances match."""
    from vifuse_cli.solvers.coop_analytic import solve_analytic

    w = _window(flight, sigma=1e-3, seed=1)
    a = solve_analytic(w)
    m = solve_ml(w, imu_noise=False)
    assert a.status == "ok" and m.status == "ok"
    sd_a, sd_m = np.sqrt(np.diag(a.covariance)), np.sqrt(np.diag(m.covariance))
    assert np.allclose(sd_a, sd_m, rtol=0.1), (sd_a, sd_m)
    corr = lambda c: c / np.sqrt(np.outer(np.diag(c), np.diag(c)))  # noqa: E731
    assert np.max(np.abs(corr(a.covariance) - corr(m.covariance))) < 0.1


def test_analytic_three_bearing_window_has_a_status(flight):
    """3 camera-1 + 2 unsynchronized camera-2 bearings: a status, no LinAlgError (alone or in a batch)."""
    from vifuse_cli.solvers.coop_analytic import solve_analytic, solve_analytic_batch

    tiny = exact_coop_window(flight, OBS, TGT, 5.0, 2.0, rate_1=1.0, rate_2=1.0, delay_2=0.3)
    good = _window(flight)
    assert (len(tiny.cam1), len(tiny.cam2), len(tiny.sync_pairs)) == (3, 2, 0)
    assert solve_analytic(tiny).status.startswith("degenerate: singular system")
    batch = solve_analytic_batch([good, tiny, good])
    assert [s.status for s in batch][::2] == ["ok", "ok"] and batch[1].status.startswith("degenerate")


def test_zero_noise_raises_no_warning(flight):
    import warnings

    w = _window(flight)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for fn in coop_methods().values():
            assert fn(w).status == "ok"


def _large_imu_error_window(flight):
    """IMU errors larger than the stated bearing noise: every bearing-only minimum is inconsistent (as on detected
    data); the window states that IMU noise, so the joint stage models it."""
    from vifuse_cli.solvers.coop_crb import apply_imu_errors, truth_imu_model
    from vifuse_cli.solvers.problem import ImuNoiseParams

    noise = ImuNoiseParams(gyro_noise_density=1e-3, accel_noise_density=2e-2, gyro_random_walk=1e-4,
                           accel_random_walk=2e-2)
    rng = np.random.default_rng(4)
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, rate_1=20.0, rate_2=20.0, noise=noise, sigma_rad=SIGMA, rng=rng,
                          tags_1=[[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]], tags_2=[[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])
    models = tuple(truth_imu_model(flight, a, 5.0, 3.0, noise, rate=200.0) for a in (OBS, TGT))
    return apply_imu_errors(w, models, tuple(m.sample(rng) for m in models))


def test_starts_in_an_explored_basin_skip_the_robust_refinement(flight, monkeypatch):
    """Without the joint check every closed-form start is tried when every bearing-only minimum is inconsistent;
    those reaching an explored basin skip the robust stage, and the answer is the one of refining them all
    (within the convergence tolerance)."""
    from vifuse_cli.solvers import coop_ml

    monkeypatch.setattr(coop_ml, "JOINT_CONSISTENCY_CHECK", False)
    w = _large_imu_error_window(flight)
    initial = {name: fn(w) for name, fn in coop_ml.default_initializers().items()}
    calls = []
    real = coop_ml.robust_refine
    monkeypatch.setattr(coop_ml, "robust_refine", lambda *a: calls.append(1) or real(*a))
    sol = coop_ml.solve_ml(w, initial=dict(initial))
    assert sol.status == "ok", sol.status
    assert len(calls) == 1 < len(initial)  # one basin, one robust refinement
    calls.clear()
    monkeypatch.setattr(coop_ml, "_same_minimum", lambda *a: False)  # every start refined to the end
    every = coop_ml.solve_ml(w, initial=dict(initial))
    assert len(calls) == len(initial)
    d = np.concatenate([sol.position - every.position, sol.velocity - every.velocity])
    sd = np.sqrt(np.diag(every.covariance))[:6]
    assert np.max(np.abs(d) / sd) < 1e-3, np.max(np.abs(d) / sd)  # the convergence tolerance
    np.testing.assert_allclose(np.sqrt(np.diag(sol.covariance)), np.sqrt(np.diag(every.covariance)), rtol=1e-3)


def test_joint_check_accepts_the_first_basin(flight, monkeypatch):
    """With the IMU errors modelled, the first start's basin is accepted by the joint stage (its median residual
    within the noise): no robust stage, no other closed form computed, and the answer (estimate, covariance,
    rays kept) is the one of the full multi-start search without the check."""
    from vifuse_cli.solvers import coop_ml

    w = _large_imu_error_window(flight)
    robust, computed = [], []
    real = coop_ml.robust_refine
    monkeypatch.setattr(coop_ml, "robust_refine", lambda *a: robust.append(1) or real(*a))
    inits = {name: (lambda win, fn=fn, name=name: computed.append(name) or fn(win))
             for name, fn in coop_ml.default_initializers().items()}
    sol = coop_ml.solve_ml(w, initializers=inits)
    assert sol.status == "ok", sol.status
    assert robust == [] and computed == ["separated"] and len(sol.candidate_costs) == 1
    robust.clear()
    computed.clear()
    monkeypatch.setattr(coop_ml, "JOINT_CONSISTENCY_CHECK", False)
    full = coop_ml.solve_ml(w, initializers=inits)
    assert robust and len(computed) > 1  # the search the check saves
    assert full.status == "ok" and full.extra["outliers"] == sol.extra["outliers"]
    assert abs(sol.extra["noise_scale"] - full.extra["noise_scale"]) < 1e-6 * full.extra["noise_scale"]
    d = np.concatenate([sol.position - full.position, sol.velocity - full.velocity])
    sd = np.sqrt(np.diag(full.covariance))[:6]
    print("check vs full search, max |difference| / sd:", np.max(np.abs(d) / sd))
    assert np.max(np.abs(d) / sd) < 1e-2, np.max(np.abs(d) / sd)
    sd_rot_deg = np.degrees(np.linalg.norm(np.sqrt(np.diag(full.covariance))[6:]))
    assert rotation_error_deg(sol.rotation, full.rotation) < 1e-2 * sd_rot_deg
    np.testing.assert_allclose(np.sqrt(np.diag(sol.covariance)), np.sqrt(np.diag(full.covariance)), rtol=1e-3)


def test_joint_check_falls_back_with_gross_outliers(flight, monkeypatch):
    """IMU errors beyond the bearing noise and 10% of the bearings replaced by random directions: the outliers pull
    the plain least squares, the joint check accepts no basin and the robust stage runs as without the check;
    every wrong ray (and only those) is rejected, and the answer is the full search's."""
    from vifuse_cli.solvers import coop_ml

    rng = np.random.default_rng(21)
    w = _large_imu_error_window(flight)
    cams = {}
    for key in ("cam1", "cam2"):
        cam = getattr(w, key)
        rows = rng.choice(len(cam), int(round(0.1 * len(cam))), replace=False)
        cams[key] = _corrupt(cam, rows, _random_directions(rng, len(rows)))
    bad = dataclasses.replace(w, **cams)
    n_bad = sum(int(round(0.1 * len(getattr(w, k)))) for k in ("cam1", "cam2"))
    calls = []
    real = coop_ml.robust_refine
    monkeypatch.setattr(coop_ml, "robust_refine", lambda *a: calls.append(1) or real(*a))
    sol = coop_ml.solve_ml(bad)
    assert calls  # no basin accepted by the joint check
    monkeypatch.setattr(coop_ml, "JOINT_CONSISTENCY_CHECK", False)
    full = coop_ml.solve_ml(bad)
    assert sol.status == full.status == "ok", (sol.status, full.status)
    assert sol.extra["outliers"] == full.extra["outliers"] == 2 * n_bad  # both tag rays of every wrong image
    d = np.concatenate([sol.position - full.position, sol.velocity - full.velocity])
    sd = np.sqrt(np.diag(full.covariance))[:6]
    assert np.max(np.abs(d) / sd) < 1e-2, np.max(np.abs(d) / sd)
