"""The ambiguity check of coop ml (solvers/coop_ambiguity.py) on one-camera windows whose gyro biases ml estimated
(no static segment: the window stage's gyro source is ``zero``). The check builds its model on the window
re-integrated at ml's gyro biases; on the gyro-biased window itself its model is wrong by the bias, and its basin
search moves away from ml's answer by thousands in chi-square (false ``ambiguous`` verdicts).

Gyro biases are planted as in tests/test_coop_gyro_bias.py: the window re-integrated for a bias ``b`` higher
(coop_ml.rebias_window with ``-b``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vifuse_cli.geometry import rotation_error_deg
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window
from vifuse_cli.solvers import coop_ambiguity as ca
from vifuse_cli.solvers.coop import solve_coop_window
from vifuse_cli.solvers.coop_ml import rebias_window

OBS, TGT = "drone0", "drone1"
TAGS = np.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])  # the coop-loops rig (tests/test_coop_ambiguity.py)
CAMERA = np.array([0.05, 0.0, 0.0])
SIGMA = 1e-3
# turn-on gyro biases of simulate --imu-profile real's size (0.015-0.03 rad/s per axis)
GYRO = np.array([[0.02, -0.025, 0.015], [-0.018, 0.03, 0.022]])
NO_STATIC = {"bias_source_1": "gyro=zero;accel=given", "bias_source_2": "gyro=zero;accel=given"}


@pytest.fixture(scope="module")
def loops():
    return random_flight(np.random.default_rng(11))


def _biased_one_camera(flight, t0: float, rng: np.random.Generator | None):
    w = exact_coop_window(flight, OBS, TGT, t0, 3.0, rate_2=None, sigma_rad=SIGMA, rng=rng,
                          camera_centre_1=CAMERA, tags_1=TAGS, tags_2=TAGS)
    return dataclasses.replace(rebias_window(w, -GYRO), diagnostics=NO_STATIC)


def test_noise_free_gyro_biased_window_exact_and_ok(loops):
    """Noise-free bearings, both gyros biased: the check's cost model on the window re-integrated at the true gyro
    biases is exact at the truth (rebias_grid is a group action), and far off on the biased window itself. ml with
    a wide gyro prior (its MAP is then the truth) ends within 1e-6 of it (it stops relinearizing once its step is
    below a fraction of the bias sd: 2e-4 rad/s here), and at ml's gyro biases the check's model costs ~0 in ml's
    basin: verdict ``ok``."""
    w = _biased_one_camera(loops, 5.0, None)
    xi, eta, rot = coop_truth(loops, OBS, TGT, 5.0)
    assert ca.cost(ca.ray_model(rebias_window(w, GYRO)), xi, eta, rot) < 1e-16
    assert ca.cost(ca.ray_model(w), xi, eta, rot) > 1000.0 * ca.CHI2_STATE
    sol = solve_coop_window(w, ["ml"], ml_options={"gyro_bias_prior_sigma": 1e3})["ml"]
    assert sol.status == "ok", sol.status
    np.testing.assert_allclose(ca.gyro_bias_state(sol), GYRO, atol=1e-6)
    p, v, r = coop_truth(loops, OBS, TGT, 8.0)
    assert np.linalg.norm(sol.position - p) / np.linalg.norm(p) < 1e-6
    assert np.linalg.norm(sol.velocity - v) / np.linalg.norm(v) < 1e-6
    assert np.radians(rotation_error_deg(sol.rotation, r)) < 1e-6
    rep = sol.extra["ambiguity"]
    assert rep["status"] is None and rep["ml_cost"] < 1e-6, rep
    # the model of the old check (the biased window's preintegration, no gyro correction) at ml's answer
    xi, eta, rot = (np.asarray(sol.extra[k]) for k in ("xi_a", "eta_a", "rot_a"))
    assert ca.cost(ca.ray_model(w), xi, eta, rot) > 1000.0 * ca.CHI2_STATE


def test_gyro_bias_state_only_when_estimated(loops):
    """No gyro unknowns in ml (the window stage supplied the biases): the check's window is the window itself."""
    w = exact_coop_window(loops, OBS, TGT, 5.0, 3.0, rate_2=None, sigma_rad=SIGMA, rng=None,
                          camera_centre_1=CAMERA, tags_1=TAGS, tags_2=TAGS)
    sol = solve_coop_window(w, ["ml"])["ml"]
    assert not sol.extra.get("gyro_bias_estimated")
    assert ca.gyro_bias_state(sol) is None


def _bench_gyro_trial(index: int, accel_bias: bool):
    """Window ``index`` (0-based) of the coop-loops one-camera protocol (bench_coop_ambiguity.py's second / third
    variant, seed 1) with both gyros biased by 0.015-0.03 rad/s per axis of random signs, drawn after each window
    from the same generator, and the window stage's gyro source ``zero``: (window, truth at t_ref)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    from bench_coop_loops import make_trial

    rng = np.random.default_rng(1)
    for _ in range(index + 1):
        window, truth, _ = make_trial(rng, length=3.0, two_cameras=False, accel_bias_std=0.05 if accel_bias else 0.0)
        gyro = rng.uniform(0.015, 0.03, size=(2, 3)) * rng.choice([-1.0, 1.0], size=(2, 3))
    return dataclasses.replace(rebias_window(window, -gyro), diagnostics=NO_STATIC), truth


# (window index, accel-bias unknowns): windows the old check called ``ambiguous`` with ml within 5 deg of the truth
FALSE_ALARMS = [(11, False), (4, True)]


@pytest.mark.parametrize(("index", "accel_bias"), FALSE_ALARMS)
def test_gyro_biased_window_with_a_good_answer_stays_ok(index, accel_bias):
    """coop-loops, one camera, no static segment (ml estimates both gyro biases): ml's answer is within a few
    degrees of the truth, the check's model fits it at the noise level (variance factor about 1) and the window stays
    ``ok``. Judged on the gyro-biased window itself (the old check: ml's answer with its gyro biases ignored) the
    check finds another minimum that fits within or better than the limit far outside ml's covariance (without bias
    unknowns a distinct minimum a few degrees away; with them ml's own basin, thousands below ml's answer) and
    calls the window ``ambiguous``."""
    window, truth = _bench_gyro_trial(index, accel_bias)
    options = {"accel_bias": True} if accel_bias else None
    methods = ["linear", "analytic", "ml"]
    plain = solve_coop_window(window, methods, ml_options=options, check_ambiguity=False)["ml"]
    assert plain.status == "ok", plain.status
    assert plain.extra["gyro_bias_estimated"]
    assert rotation_error_deg(plain.rotation, truth[2]) < 5.0
    dof = 2 * ca.ray_model(window).n_rays - ca.STATE_DOF
    checked = solve_coop_window(window, methods, ml_options=options)["ml"]
    assert checked.status == "ok", checked.status
    rep = checked.extra["ambiguity"]
    assert rep["status"] is None
    assert rep["ml_cost"] / dof < 1.5, rep["ml_cost"] / dof
    if rep["best_alternative_cost"] is not None:
        assert rep["best_alternative_cost"] - rep["ml_cost"] > rep["cost_limit"]
    old = ca.ambiguity_check(window, dataclasses.replace(plain, extra={**plain.extra, "gyro_bias_estimated": False}))
    assert old is not None
    assert old.status is not None and old.status.startswith("ambiguous"), old.status
    assert old.ml_cost / dof > 3.0, old.ml_cost / dof
    if accel_bias:
        assert old.alternative_start == "reported" and old.lower
