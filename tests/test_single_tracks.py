"""Single ``ml`` on mis-associated landmark tracks (robustness runs: another drone's tags taken for static tags,
identity switches, spurious blobs): the inconsistent track is split or dropped and reported, the estimate is the
clean-data one; a window the data cannot support says so (``inconsistent`` / ``weak_scale``), never ``ok`` and
wrong. Every window-level test here fails on the code before per-track rejection (checked: ``not_converged`` at
80-99 % speed error for the switched and spurious tracks, ``ok`` at 74 % for the weak-scale window)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.single_fixtures import moving_point_tracks, select_bearings, switched_track, with_random_walk_track
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.solvers.single_ml import (
    MIN_TRACK_IMAGES,
    TRACK_SCALE_RATIO,
    WEAK_SCALE_RELATIVE_SD,
    ml_method,
    residual_jump,
    track_statistics,
)
from vifuse_cli.solvers.single_simulation import room_tags, room_trial


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(11)
    flight = random_flight(rng, n_agents=1, duration=12.0)
    agent = flight.names[0]
    tags = room_tags(rng, 5)
    trial = room_trial(np.random.default_rng(1), flight, agent, tags, 5.0, 3.0)
    return trial, ml_method(trial.window)


def _speed_error(sol, trial):
    return float(np.linalg.norm(sol.velocity - trial.velocity_b) / np.linalg.norm(trial.velocity_b))


def _within_clean_tolerance(sol, clean, trial, features):
    """The clean window's own accuracy: V within 3 of its posterior sd (per axis) of the truth and no worse than
    the clean error plus one sd; the named features' distances as well."""
    sd_v = np.sqrt(np.diag(clean.covariance)[:3])
    assert np.all(np.abs(sol.velocity - trial.velocity_b) <= 3 * sd_v), (sol.velocity - trial.velocity_b, sd_v)
    assert _speed_error(sol, trial) <= _speed_error(clean, trial) + np.linalg.norm(sd_v) / np.linalg.norm(
        trial.velocity_b)
    true_d = np.linalg.norm(trial.features_b, axis=1)
    for k in features:
        assert abs(np.linalg.norm(sol.features[k]) - true_d[k]) / true_d[k] < 0.02, k


def test_clean_window_rejects_nothing(scene):
    trial, clean = scene
    assert clean.status == "ok" and clean.extra["rejected_tracks"] == [] and clean.extra["outliers"] == 0
    _within_clean_tolerance(clean, clean, trial, range(5))


def test_identity_switch_is_split_and_reported(scene):
    """Feature 0's track continues on landmark 4 from 1.0 s of the 3 s window on: ml splits it at the residual jump,
    keeps the longer (later) segment -- landmark 4 -- and reports the split; the state is the clean one."""
    trial, clean = scene
    w = switched_track(trial.window, 0, 4, 1.0)
    sol = ml_method(w)
    assert sol.status == "ok", sol.status
    _within_clean_tolerance(sol, clean, trial, [1, 2, 3])
    (rec,) = sol.extra["rejected_tracks"]
    assert rec["feature"] == "0" and rec["action"].startswith("split at ") and "after" in rec["action"]
    assert abs(float(rec["action"].split()[2]) - 1.0) <= 1 / 30  # at the switch, to an image interval
    assert rec["chi2_per_dof"] > TRACK_SCALE_RATIO ** 2
    n_before = int(np.sum((w.feature_index == 0) & (w.imu.times < 1.0)))
    assert sol.extra["outliers"] == rec["removed"] == n_before
    true_d4 = np.linalg.norm(trial.features_b[4])
    assert abs(np.linalg.norm(sol.features[0]) - true_d4) / true_d4 < 0.02  # the segment kept is landmark 4
    assert np.all(np.isnan(sol.features[4]))  # its own id has no bearings left
    assert "rejected tracks: 0 (" in sol.extra["note"]


def test_spurious_track_is_dropped_and_the_estimate_is_the_clean_one(scene):
    """A random-walk track (2 mrad per image, ~2 sigma) added to the window: dropped, reported, and the estimate is
    the clean window's to the last digit (the same bearings are left). Seed 1: the first fit is pulled so far that
    a good track is the best first removal; it is re-admitted at the end."""
    trial, clean = scene
    for seed in (1,):
        w = with_random_walk_track(trial.window, np.random.default_rng(seed), 2e-3)
        sol = ml_method(w)
        assert sol.status == "ok", sol.status
        np.testing.assert_allclose(sol.velocity, clean.velocity, rtol=0, atol=1e-9)
        np.testing.assert_allclose(sol.features[:5], clean.features, rtol=0, atol=1e-9)
        assert np.all(np.isnan(sol.features[5]))
        (rec,) = sol.extra["rejected_tracks"]
        n_spurious = int(np.sum(w.feature_index == 5))
        assert rec["feature"] == "spurious" and rec["action"] == "dropped" and rec["removed"] == n_spurious
        assert sol.extra["outliers"] == n_spurious


def test_garbage_only_is_not_ok(scene):
    """Only spurious tracks (random walks): the state is not reported as ok (a regression guard: the code before
    per-track rejection said ``not_converged`` here too)."""
    trial, _ = scene
    w = trial.window
    for j in range(3):
        w = with_random_walk_track(w, np.random.default_rng(10 + j), 2e-3, f"s{j}")
    w = select_bearings(w, w.feature_index >= 5)
    sol = ml_method(w)
    assert sol.status != "ok" and sol.status.split(":")[0] in {"inconsistent", "not_converged"}, sol.status


@pytest.mark.xfail(strict=True, reason="not detectable from the bearings: another drone's tags move smoothly, and a "
                   "static scene seen from a wrong ego-motion explains them to ~1.4-2 x the bearing noise (residual "
                   "scale / successive-difference noise 1.3-1.8 < INCONSISTENT_SCALE_RATIO); the detector must not "
                   "take a drone's tags for landmarks")
def test_another_drones_tags_only_are_not_ok():
    """Bearings to another drone's three tags only, taken for static landmarks: the estimate is 45 % off in speed;
    the status should not be ok. Documents the limit (strict xfail: turn it into a plain test when it passes)."""
    rng = np.random.default_rng(0)
    flight = random_flight(rng, n_agents=2, duration=12.0)
    a, b = flight.names
    trial = room_trial(np.random.default_rng(1), flight, a, room_tags(rng, 4), 5.0, 3.0)
    w = moving_point_tracks(trial.window, flight, a, b, [[0, 0.1, 0], [0, -0.1, 0], [0.1, 0, 0.05]], 0.5 / 450,
                            np.random.default_rng(2))
    sol = ml_method(w)
    assert sol.velocity is not None and _speed_error(sol, trial) > 0.3  # the fixture is wrong garbage
    assert sol.status != "ok", sol.status


def test_short_tracks_are_left_out(scene):
    """Tracks of fewer than MIN_TRACK_IMAGES images cannot be checked: left out, reported, the rest unchanged."""
    trial, clean = scene
    w = trial.window
    keep = ~((w.feature_index == 2) & (w.imu.times > 0.05))  # feature 2 seen in the first two images only
    w = select_bearings(w, keep)
    assert np.sum(w.feature_index == 2) == 2 < MIN_TRACK_IMAGES
    sol = ml_method(w)
    assert sol.status == "ok" and np.all(np.isnan(sol.features[2]))
    (rec,) = sol.extra["rejected_tracks"]
    assert rec["feature"] == "2" and rec["removed"] == 2 and "not checkable" in rec["action"]
    _within_clean_tolerance(sol, clean, trial, [0, 1, 3, 4])


def test_weak_scale_is_a_status():
    """Two tags 20 m away, a 1 s window at 10 Hz: the scale is poorly determined (the old code said ok at 74 %
    speed error); the covariance says so, and the status carries the numbers."""
    rng = np.random.default_rng(11)
    flight = random_flight(rng, n_agents=1, duration=12.0)
    d = np.random.default_rng(0).normal(size=(2, 3))
    d[:, 2] = np.abs(d[:, 2]) * 0.2
    tags = 20.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    trial = room_trial(np.random.default_rng(0), flight, flight.names[0], tags, 5.0, 1.0, camera_rate=10.0)
    sol = ml_method(trial.window)
    assert sol.status.startswith("weak_scale: sigma(|V|)/|V| = "), sol.status
    assert max(sol.extra["relative_sd_speed"], sol.extra["relative_sd_distance"]) > WEAK_SCALE_RELATIVE_SD
    # a well-observed window of the same flight stays ok, its relative sds far below the bound
    near = room_trial(np.random.default_rng(0), flight, flight.names[0], room_tags(rng, 4), 5.0, 3.0)
    ok = ml_method(near.window)
    assert ok.status == "ok" and ok.extra["relative_sd_speed"] < WEAK_SCALE_RELATIVE_SD / 10


def test_track_statistics_against_a_direct_chi_square():
    rng = np.random.default_rng(0)
    slot = np.repeat([0, 1, 2], [40, 40, 5])
    res = rng.standard_normal((85, 2))
    res[slot == 1] *= 3.0  # a track at three times the noise
    stats = track_statistics(res * 2.0, slot, 3, 2.0, huber=None)
    from scipy.stats import chi2

    for j in range(3):
        r = res[slot == j]
        c = float((r * r).sum())
        dof = 2 * len(r) - 3
        assert stats["chi2"][j] == pytest.approx(c) and stats["dof"][j] == dof
        assert stats["log_p"][j] == pytest.approx(chi2.logsf(c, dof))
    assert list(stats["flagged"]) == [False, True, False]
    # with the fit's Huber loss one gross bearing (40 sigma) in a long clean track does not flag it; plain squares do
    one = res.copy()
    one[0] = [40.0, 0.0]
    assert track_statistics(one, slot, 3, 1.0, huber=None)["flagged"][0]
    robust = track_statistics(one, slot, 3, 1.0, huber=3.0)
    assert not robust["flagged"][0] and robust["flagged"][1]
    assert robust["chi2"][0] == pytest.approx(float((res[1:40] ** 2).sum()) + 2 * 3.0 * 40.0 - 9.0)


def test_residual_jump_finds_the_switch():
    rng = np.random.default_rng(1)
    res = 0.3 * rng.standard_normal((30, 2))
    res[18:] += [4.0, -2.0]
    assert residual_jump(res) == 18
    assert residual_jump(res[:7]) is None  # shorter than two segments
