"""The accelerometer-bias prior of ``bias`` and ``ml``: zero-mean on the residual bias the window stage left, the
turn-on sigma across gravity and, when the window stage measured the component along gravity on a static
segment, what that estimate leaves along it (single_closed_form.accel_bias_prior); ``vifuse solve`` hands the
static segment from the window manifest to the solvers (solvers/dataset.with_static_segment)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.solvers.dataset import static_segments, with_static_segment
from vifuse_cli.solvers.single_closed_form import (
    BIAS_PRIOR_SIGMA,
    accel_bias_prior,
    bias_prior_sqrt_information,
    cap_bias_prior,
)
from vifuse_cli.solvers.single_ml import cramer_rao_bound_imu, ml_method
from vifuse_cli.solvers.single_simulation import EUROC_NOISE, pipeline_room_trial, room_tags
from vifuse_cli.window.bias import accel_bias_along_gravity

G = 9.81


def test_sqrt_information_of_a_sigma_and_of_a_covariance():
    np.testing.assert_allclose(bias_prior_sqrt_information(0.3), np.eye(3) / 0.3)
    assert bias_prior_sqrt_information(None) is None and bias_prior_sqrt_information(0.0) is None
    a = np.random.default_rng(0).standard_normal((3, 3))
    cov = a @ a.T + 0.1 * np.eye(3)
    root = bias_prior_sqrt_information(cov)
    np.testing.assert_allclose(root.T @ root, np.linalg.inv(cov), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError):
        bias_prior_sqrt_information(-cov)
    capped = cap_bias_prior(cov, 0.1)
    assert np.linalg.eigvalsh(capped).max() == pytest.approx(0.01)
    assert cap_bias_prior(0.3, 0.1) == 0.1 and cap_bias_prior(None, 0.1) is None


def _static_diag(mean, duration=1.5, mid_ns=750_000_000, source="gyro=static;accel=static"):
    return {"bias_source_1": source, "accel_bias_1": list(accel_bias_along_gravity(mean, G)),
            "static_accel_mean_1": list(mean), "static_duration_s_1": duration, "static_mid_ns_1": mid_ns}


@pytest.fixture(scope="module")
def trial():
    rng = np.random.default_rng(5)
    flight = random_flight(rng, n_agents=1, duration=12.0, yaw_mode="fixed")
    tags = room_tags(rng, 6)
    return pipeline_room_trial(rng, flight, flight.names[0], tags, 6.0, 3.0), (flight, tags)


def test_prior_is_tight_along_the_static_gravity_direction(trial):
    tr, _ = trial
    w = tr.window
    mean = np.array([0.3, -0.2, 9.8])
    diag = _static_diag(mean)
    cov = accel_bias_prior(replace(w, diagnostics=diag))
    u = mean / np.linalg.norm(mean)
    dt = w.t_start_ns * 1e-9 - 0.75
    walk = EUROC_NOISE.accel_random_walk ** 2 * dt
    assert u @ cov @ u == pytest.approx(EUROC_NOISE.accel_noise_density ** 2 / 1.5 + walk, rel=1e-9)
    across = np.cross(u, [1.0, 0.0, 0.0])
    across /= np.linalg.norm(across)
    assert across @ cov @ across == pytest.approx(BIAS_PRIOR_SIGMA ** 2 + walk, rel=1e-9)
    # whatever does not say the along-gravity component was measured on that segment: the turn-on sigma
    assert accel_bias_prior(replace(w, diagnostics={})) == BIAS_PRIOR_SIGMA
    for source in ("gyro=static;accel=single", "gyro=static;accel=given", "gyro=zero;accel=zero"):
        assert accel_bias_prior(replace(w, diagnostics=_static_diag(mean, source=source))) == BIAS_PRIOR_SIGMA
    assert accel_bias_prior(replace(w, diagnostics={**diag, "static_duration_s_1": None})) == BIAS_PRIOR_SIGMA
    assert accel_bias_prior(w, None) is None


def test_ml_with_the_isotropic_covariance_equals_ml_with_the_sigma(trial):
    tr, _ = trial
    w = replace(tr.window, diagnostics={})
    a = ml_method(w, bias_prior_sigma=0.3)
    b = ml_method(w, bias_prior_sigma=0.09 * np.eye(3))
    np.testing.assert_allclose(b.velocity, a.velocity, atol=1e-9)
    np.testing.assert_allclose(b.accel_bias, a.accel_bias, atol=1e-9)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-6, atol=1e-14)


def test_static_estimate_along_gravity_is_used(trial):
    """The pipeline window carries the static segment: ml's prior along gravity is the static estimate's error
    (a few mm/s^2), ml's posterior sd along gravity is below the isotropic prior's (its residual bias within 3 of
    it of the truth), and the hybrid bound on gravity in B (roll, pitch) drops below the isotropic prior's."""
    tr, (flight, tags) = trial
    w = tr.window
    prior = accel_bias_prior(w)
    assert np.ndim(prior) == 2
    u = np.asarray(w.diagnostics["static_accel_mean_1"]) / np.linalg.norm(w.diagnostics["static_accel_mean_1"])
    sd_along = float(np.sqrt(u @ prior @ u))
    assert 1e-3 < sd_along < 0.02
    resid = tr.accel_bias - tr.accel_bias_subtracted
    sol = ml_method(w)
    iso_sol = ml_method(w, bias_prior_sigma=BIAS_PRIOR_SIGMA ** 2 * np.eye(3))  # a covariance is taken as given
    assert sol.status == "ok" and iso_sol.status == "ok", (sol.status, iso_sol.status)
    post = float(np.sqrt(u @ sol.covariance[6:9, 6:9] @ u))
    assert post <= sd_along and post < 0.8 * float(np.sqrt(u @ iso_sol.covariance[6:9, 6:9] @ u))
    assert abs((sol.accel_bias - resid) @ u) < 3 * post
    # the bound: tilt (chi block) tighter with the static estimate's information than without it
    st = flight.state(np.array([w.t_start_ns * 1e-9]))[flight.names[0]]
    r = st.rotation[0]
    tag_of = [int(x.split(":")[1]) for x in w.feature_ids]
    f, v, g = (tags[tag_of] - st.position[0]) @ r, r.T @ st.velocity[0], r.T @ np.array([0.0, 0.0, -flight.gravity])
    iso = cramer_rao_bound_imu(w, f, v, g, resid, 0.0, BIAS_PRIOR_SIGMA)
    aniso = cramer_rao_bound_imu(w, f, v, g, resid, 0.0, prior)
    assert np.trace(aniso[3:6, 3:6]) < 0.9 * np.trace(iso[3:6, 3:6])


def test_solve_stage_hands_the_static_segment_to_the_solvers(tmp_path, trial):
    tr, _ = trial
    mean = [0.02, -0.08, 9.76]
    seg = {"start_ns": 100, "end_ns": 1_260_000_100, "accel_mean": mean, "duration_s": 1.26}
    manifest = {"window": {"agents": {"alpha": {"bias": {"static_segment": seg}, "clock_offset": {"offset_ns": 7}},
                                      "bravo": {"bias": {"static_segment": None}}}}}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    segments = static_segments(tmp_path)
    assert set(segments) == {"alpha"}
    assert segments["alpha"]["static_mid_ns_1"] == 630_000_100 + 7
    w = replace(tr.window, agent="alpha", diagnostics=_static_diag(np.array(mean))
                | {"static_accel_mean_1": None, "static_duration_s_1": None, "static_mid_ns_1": None})
    got = with_static_segment(w, segments["alpha"])
    assert got.diagnostics["static_duration_s_1"] == 1.26 and np.ndim(accel_bias_prior(got)) == 2
    # a subtracted bias that is not this segment's along-gravity component (another run, --accel-bias single):
    # the window is left alone
    other = replace(w, diagnostics={**w.diagnostics, "accel_bias_1": [0.0, 0.0, -0.1]})
    assert with_static_segment(other, segments["alpha"]) is other
    assert static_segments(tmp_path / "missing") == {}
