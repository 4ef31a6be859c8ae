"""Single-agent robustness (ROBUST_FINDINGS F2-F4): the accelerometer-bias prior does not shrink real turn-on
biases, an implausible bias is a status, a biased gyro gives either the right answer or ``inconsistent``, and the
solve stage's batched closed forms give the same rows as the window-by-window path."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import exact_single_window, single_truth
from vifuse_cli.solvers.dataset import parse_methods, solve_single_windows, solve_window
from vifuse_cli.solvers.single_agent import bias_method, implausible_bias_status, implausible_state_status
from vifuse_cli.solvers.single_closed_form import MAX_PLAUSIBLE_ACCEL_BIAS
from vifuse_cli.solvers.single_ml import (
    INCONSISTENT_OUTLIER_SHARE,
    INCONSISTENT_SCALE_RATIO,
    SIGMA_RESCALE_MIN,
    ml_method,
    residual_scales,
)
from vifuse_cli.solvers.single_simulation import (
    add_accel_bias,
    paper_trial,
    room_tags,
    room_trial,
    with_exact_integrals,
)

sys.path.insert(0, str(Path(__file__).parent))
from test_single_gyro import plant_gyro_bias  # noqa: E402

PLANTED_BIAS = np.array([0.2, -0.15, 0.1])  # m/s^2: EuRoC ADIS16448 turn-on range


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(11)
    flight = random_flight(rng, n_agents=1, duration=12.0)
    return flight, flight.names[0], room_tags(rng, 5)


def _biased_window(scene, sigma, seed, bias=PLANTED_BIAS):
    flight, agent, tags = scene
    w = exact_single_window(flight, agent, tags, 5.0, 3.0, rate=20.0, sigma_rad=sigma, rng=np.random.default_rng(seed))
    return add_accel_bias(with_exact_integrals(w, flight, 5.0), bias)


def test_planted_turn_on_bias_is_not_shrunk(scene):
    """Exact IMU, 5e-4 rad bearings: ml's bias with the default prior is within 2 % of |b| per axis of the
    prior-free estimate (what the data say) and within 3 posterior sd of the truth; the old 0.1 prior shrank
    the x component by > 5 % (the test can fail)."""
    w = _biased_window(scene, 5e-4, 0)
    free = ml_method(w, bias_prior_sigma=None)
    sol = ml_method(w)
    assert sol.status == "ok" and free.status == "ok", (sol.status, free.status)
    shrink = np.abs(sol.accel_bias - free.accel_bias) / np.abs(PLANTED_BIAS)
    assert shrink.max() <= 0.02, shrink
    sd = np.sqrt(np.diag(sol.covariance)[6:9])
    assert np.all(np.abs(sol.accel_bias - PLANTED_BIAS) <= 3 * sd), (sol.accel_bias, sd)
    old = ml_method(w, bias_prior_sigma=0.1)
    assert abs(old.accel_bias[0] - free.accel_bias[0]) / PLANTED_BIAS[0] > 0.05
    lin = bias_method(w)  # the linear bias method shares the prior
    assert lin.status == "ok" and np.abs(lin.accel_bias - free.accel_bias).max() <= 0.05 * 0.2


def test_implausible_bias_is_a_status(scene):
    assert implausible_bias_status(PLANTED_BIAS) is None
    msg = implausible_bias_status(np.array([3.59, 0.60, 0.73]))
    assert msg.startswith(f"implausible_bias: |b_a| 3.7 m/s^2 > {MAX_PLAUSIBLE_ACCEL_BIAS}"), msg
    assert implausible_bias_status(np.array([np.nan, 0, 0])).startswith("implausible_bias")
    # a 2 m/s^2 bias planted (well observed): both bias-estimating methods report it, neither says ok
    w = _biased_window(scene, 2e-4, 1, bias=np.array([1.6, -1.0, 0.6]))
    for sol in (bias_method(w), ml_method(w)):
        assert sol.status.startswith("implausible_bias: |b_a| 2 m/s^2 > 1.0"), sol.status
        assert sol.accel_bias is not None and np.linalg.norm(sol.accel_bias) > MAX_PLAUSIBLE_ACCEL_BIAS


@pytest.fixture(scope="module")
def gyro_scene():
    rng = np.random.default_rng(4)
    flight = random_flight(rng, n_agents=1, duration=12.0, yaw_mode="fixed")
    return flight, flight.names[0], room_tags(rng, 6)


@pytest.mark.parametrize("t0", [2.0, 8.0])
def test_unknown_gyro_bias_is_right_or_flagged(gyro_scene, t0):
    """Noise-free bearings (declared sigma 1e-3 rad), a planted gyro bias of 0.02 rad/s the window stage did not
    estimate: with the window's ``gyro=zero`` source ml estimates it (right to 1e-6); told not to, it says
    ``inconsistent``; never ok and wrong."""
    flight, agent, tags = gyro_scene
    w = with_exact_integrals(exact_single_window(flight, agent, tags, t0, 3.0, rate=20.0), flight, t0)
    planted = np.array([0.02, -0.012, 0.008])
    w = plant_gyro_bias(w, planted)
    w = replace(w, sigma_rad=np.full(len(w.sigma_rad), 1e-3), diagnostics={"bias_source_1": "gyro=zero;accel=static"})
    truth = single_truth(flight, agent, tags, t0 + 3.0)
    auto = ml_method(w, max_iterations=200)
    assert auto.status == "ok", auto.status
    np.testing.assert_allclose(auto.gyro_bias, planted, atol=1e-6)
    np.testing.assert_allclose(auto.velocity, truth[1], atol=1e-5)
    assert "gyro bias estimated (window stage: gyro=zero" in auto.extra["note"]
    plain = ml_method(w, estimate_gyro_bias=False)
    assert np.abs(plain.velocity - truth[1]).max() > 0.05  # a confident answer would be wrong
    assert plain.status.startswith("inconsistent: residual scale"), plain.status
    c = plain.extra["consistency"]  # flagged by the smoothness of the residuals, not only by their tails
    assert c["fit_scale"] > SIGMA_RESCALE_MIN and c["scale_ratio"] > INCONSISTENT_SCALE_RATIO, c


def test_residual_scales_tell_noise_from_a_smooth_model_error():
    """White residuals of scale 2.5: fit and noise scale both ~2.5 (ratio ~1); the same plus a smooth drift along
    each track (a model error) of the same size: the fit scale grows, the noise scale (successive differences)
    does not."""
    rng = np.random.default_rng(0)
    n_feat, n_img = 5, 60
    slot = np.repeat(np.arange(n_feat), n_img)
    times = np.tile(np.arange(n_img) / 20.0, n_feat)
    order = rng.permutation(len(slot))  # the scales do not depend on the bearings' order
    white = 2.5 * rng.standard_normal((len(slot), 2))
    fit, noise, n_diff = residual_scales(white[order], slot[order], times[order], 20)
    assert n_diff == n_feat * (n_img - 1)
    assert fit == pytest.approx(2.5, rel=0.15) and noise == pytest.approx(2.5, rel=0.15)
    drift = 8.0 * np.stack([np.sin(times + slot), np.cos(2 * times - slot)], axis=1)
    fit2, noise2, _ = residual_scales((white + drift)[order], slot[order], times[order], 20)
    assert fit2 > 2 * fit and noise2 == pytest.approx(noise, rel=0.15)


def test_understated_bearing_sigmas_are_noise_not_inconsistency(scene):
    """room_trial bearings (0.5 px noise) declared 2.5 x too precise (as the sample data's detected centroids
    are, 1.3-2.3 x): ml measures the scale, refits at it and says ok, with the covariance of the window whose
    sigmas are right (the old outlier-share check called these inconsistent)."""
    flight, agent, tags = scene
    trial = room_trial(np.random.default_rng(1), flight, agent, tags, 5.0, 3.0)
    right = ml_method(trial.window)
    under = ml_method(replace(trial.window, sigma_rad=np.asarray(trial.window.sigma_rad) / 2.5))
    assert right.status == "ok" and right.extra["bearing_sigma_scale"] == 1.0
    assert under.status == "ok", under.status
    assert under.extra["bearing_sigma_scale"] == pytest.approx(2.5, rel=0.15)
    assert "bearing sigmas x" in under.extra["note"]
    sd = np.sqrt(np.diag(under.covariance)[:3] / np.diag(right.covariance)[:3])
    assert np.all((sd > 0.85) & (sd < 1.15)), sd
    np.testing.assert_allclose(under.velocity, right.velocity, atol=3 * np.sqrt(np.diag(right.covariance)[:3]).max())


def test_consistent_noisy_windows_stay_ok(scene):
    """Bearing noise at the declared sigma plus the IMU noise of room_trial: the consistency check does not fire."""
    flight, agent, tags = scene
    for seed in (1, 2):
        trial = room_trial(np.random.default_rng(seed), flight, agent, tags, 5.0, 3.0)
        sol = ml_method(trial.window)
        assert sol.status == "ok", sol.status
        c = sol.extra["consistency"]
        assert c["fit_scale"] < SIGMA_RESCALE_MIN and c["scale_ratio"] < INCONSISTENT_SCALE_RATIO / 1.5, c
        assert c["outlier_share"] < INCONSISTENT_OUTLIER_SHARE / 5, c


def _row_windows():
    rng = np.random.default_rng(31)
    out = []
    for i in range(4):
        flight = random_flight(rng, n_agents=1, duration=12.0, yaw_mode="fixed")
        tags = room_tags(rng, int(rng.integers(3, 6)))
        out.append(replace(room_trial(rng, flight, flight.names[0], tags, float(rng.uniform(4.0, 8.0)), 2.5).window,
                           window_id=i))
    flight = random_flight(rng, n_agents=1, duration=12.0, yaw_mode="fixed")
    out.append(replace(exact_single_window(flight, flight.names[0], room_tags(rng, 4), 5.0, 2.0, rate=20.0),
                       window_id=4))
    # the batch hands these to the single-window functions: a minimal case, and a window-stage failure
    out.append(replace(paper_trial(np.random.default_rng(3), 2, 3, mu_a=0.3, sigma_gyro_deg=0.0, sigma_acc=0.0,
                                   sigma_bearing_deg=0.0).window, window_id=5))
    out.append(replace(out[0], window_id=6, status="too_few_bearings", diagnostics={"status_detail": "2 < 3"}))
    return out


def test_batched_rows_equal_the_per_window_rows():
    windows = _row_windows()
    methods = parse_methods("single", "closed-form,constrained")
    batched = solve_single_windows(windows, methods)
    single = [row for w in windows for row in solve_window(w, "single", methods)]
    assert len(batched) == len(single) == len(windows) * len(methods)
    for b, s in zip(batched, single, strict=True):
        assert b.keys() == s.keys()
        for key in b:
            if key == "runtime_us":
                continue
            x, y = b[key], s[key]
            if isinstance(y, float):
                assert x == pytest.approx(y, rel=1e-7, abs=1e-9), (key, b["window_id"], b["method"])
            elif isinstance(y, list) and y and isinstance(y[0], float):
                np.testing.assert_allclose(x, y, rtol=1e-7, atol=1e-9, err_msg=f"{key} {b['window_id']}")
            else:
                assert x == y, (key, b["window_id"], b["method"], x, y)
    assert {r["status"].split(":")[0] for r in single} >= {"ok", "too_few_bearings"}


def test_diverged_state_is_a_status():
    """Features at 8e294 m or a 1 km/s drone are a diverged solve, never ``ok``; unused (NaN) features are ignored."""
    feats = np.array([[3.0, 1.0, 0.5], [np.nan] * 3])
    assert implausible_state_status(np.array([1.0, 0.0, 0.0]), feats) is None
    far = np.array([[8.2e294, 1.0, 0.0], [2.0, 0.0, 0.0]])
    assert implausible_state_status(np.zeros(3), far).startswith("diverged: feature distance 8.2e+294 m")
    assert implausible_state_status(np.array([1e3, 0, 0]), feats).startswith("diverged: speed")
    assert implausible_state_status(np.array([np.inf, 0, 0]), feats).startswith("diverged: speed")
