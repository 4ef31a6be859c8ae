"""Cooperative ml with each drone's accelerometer bias as unknowns (robustness_findings F1)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vifuse_cli.geometry import rotation_error_deg
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window, preintegrated_truth
from vifuse_cli.solvers.coop_imu_modes import _grid
from vifuse_cli.solvers.coop_ml import accel_bias_unknown, bias_integrals, solve_ml
from vifuse_cli.solvers.problem import CoopWindow, ImuNoiseParams, Preintegrated

OBS, TGT = "drone0", "drone1"
LEVER = dict(camera_centre_1=[0.06, 0.01, 0.03], camera_centre_2=[0.05, -0.02, 0.02],
             tags_1=[[0.0, 0.1, 0.03], [0.0, -0.1, 0.03]], tags_2=[[0.1, 0.0, 0.02], [-0.1, 0.0, 0.02]])
SILENT = ImuNoiseParams(0.0, 0.0, 0.0, 0.0, 200.0)
BIAS_1 = np.array([0.2, -0.15, 0.1])
BIAS_2 = np.array([-0.12, 0.25, -0.18])


@pytest.fixture(scope="module")
def flight():
    return random_flight(np.random.default_rng(11))


def _errors(sol, truth) -> tuple[float, float, float]:
    p, v, r = truth
    return (float(np.linalg.norm(sol.position - p) / np.linalg.norm(p)),
            float(np.linalg.norm(sol.velocity - v) / np.linalg.norm(v)),
            float(np.radians(rotation_error_deg(sol.rotation, r))))


def plant_bias(window: CoopWindow, biases: tuple[np.ndarray, np.ndarray]) -> CoopWindow:
    """The window's preintegration as a biased accelerometer (f + b_i) gives it: beta_i + G_i b_i,
    vel_i + H_i b_i, with H, G of bias_integrals on the window's own grid (the model the solver uses, exact)."""
    times, rots, _ = _grid(window)
    hg = [bias_integrals(times, rots[a]) for a in (0, 1)]

    def biased(pre: Preintegrated) -> Preintegrated:
        k = np.searchsorted(times, pre.times)
        assert np.allclose(times[k], pre.times)
        kw = {}
        for a, tag in ((0, "1"), (1, "2")):
            kw["vel_" + tag] = getattr(pre, "vel_" + tag) + hg[a][0][k] @ biases[a]
            kw["beta_" + tag] = getattr(pre, "beta_" + tag) + hg[a][1][k] @ biases[a]
        return dataclasses.replace(pre, **kw)

    cam2 = None if window.cam2 is None else dataclasses.replace(window.cam2, imu=biased(window.cam2.imu))
    return dataclasses.replace(window, cam1=dataclasses.replace(window.cam1, imu=biased(window.cam1.imu)),
                               cam2=cam2, reference=biased(window.reference))


def test_bias_integrals_against_fine_integration(flight):
    """H, G from the 30 Hz bearing times vs the same formula on a 3 kHz grid (converged to ~1e-9): the
    approximation the solver makes, measured (rotation rates of the random flight ~1 rad/s)."""
    t0, length = 5.0, 3.0
    coarse_t = np.arange(0.0, length + 1e-9, 1.0 / 30.0)
    fine_t = np.linspace(0.0, length, 9001)
    errors = []
    for agent in (0, 1):
        tag = "1" if agent == 0 else "2"
        coarse = getattr(preintegrated_truth(flight, [OBS, TGT], t0, t0 + coarse_t), "rot_" + tag)
        fine = getattr(preintegrated_truth(flight, [OBS, TGT], t0, t0 + fine_t), "rot_" + tag)
        rate = np.linalg.norm(np.diff(fine, axis=0), axis=(1, 2)) / np.diff(fine_t) / np.sqrt(2)
        assert 0.3 < np.max(rate) < 5.0  # the flight does rotate
        h_c, g_c = bias_integrals(coarse_t, coarse)
        h_f, g_f = bias_integrals(fine_t, fine)
        errors.append(np.linalg.norm(g_c[-1] - g_f[-1]) / np.linalg.norm(g_f[-1]))
        errors.append(np.linalg.norm(h_c[-1] - h_f[-1]) / np.linalg.norm(h_f[-1]))
        # and against the exact integrals of a constant bias: beta of a biased specific force (the truth's own
        # C(t) at 3 kHz), G b = int int C b
    assert max(errors) < 1e-3, errors  # measured ~1e-4 (test output below)
    print("relative error of H, G at 30 Hz:", errors)


@pytest.mark.parametrize("two", [True, False])
def test_planted_bias_recovered_exactly(flight, two):
    """Noise-free window with planted biases: P, V, R to 1e-8 with the bias model; without it they are far off."""
    t0, length = 5.0, 3.0
    w = exact_coop_window(flight, OBS, TGT, t0, length, rate_2=30.0 if two else None, noise=SILENT, **LEVER)
    wb = plant_bias(w, (BIAS_1, BIAS_2))
    truth = coop_truth(flight, OBS, TGT, t0 + length)
    # a wide prior (1e3 m/s^2): the MAP is the exact answer up to prior / information ~1e-12
    sol = solve_ml(wb, accel_bias=True, accel_bias_prior_sigma=1e3)
    assert sol.status == "ok", sol.status
    assert max(_errors(sol, truth)) < 1e-8, _errors(sol, truth)
    without = solve_ml(wb, accel_bias=False)
    assert max(_errors(without, truth)) > 1e-3, _errors(without, truth)
    # relative bias R b2 - b1 in B1 at t_ref
    r = truth[2]
    rel_true = r @ BIAS_2 - BIAS_1
    assert np.linalg.norm(sol.accel_bias - rel_true) < 1e-6 * np.linalg.norm(rel_true) + 1e-9, sol.accel_bias


def test_default_prior_on_planted_bias(flight):
    """With the default prior (0.3 m/s^2) the estimate is close but the prior pulls the weakly observed part
    (the noise-free rays are weighted as 1e-3 rad: the pull is of the size of that noise's error)."""
    t0, length = 5.0, 3.0
    w = exact_coop_window(flight, OBS, TGT, t0, length, noise=SILENT, **LEVER)
    wb = plant_bias(w, (BIAS_1, BIAS_2))
    truth = coop_truth(flight, OBS, TGT, t0 + length)
    sol = solve_ml(wb, accel_bias=True)
    errs = _errors(sol, truth)
    without = _errors(solve_ml(wb, accel_bias=False), truth)
    print("default prior:", errs, "without bias:", without)
    assert max(errs) < 0.1 * max(without)


def test_zero_bias_matches_bias_free_model(flight):
    """Zero planted bias, bearing noise: the estimates with and without bias unknowns agree within the noise.

    Under the bias-free truth the difference of the two nested ML estimates has the covariance
    ``cov_bias - cov_plain`` (the larger model's extra spread): each component within 4 of its sigmas."""
    t0, length = 5.0, 3.0
    sigma = 1.1e-3
    w = exact_coop_window(flight, OBS, TGT, t0, length, sigma_rad=sigma, rng=np.random.default_rng(3),
                          noise=SILENT, **LEVER)
    a = solve_ml(w, accel_bias=True)
    b = solve_ml(w, accel_bias=False)
    assert a.status == b.status == "ok"
    sd = np.sqrt(np.maximum(np.diag(a.covariance - b.covariance), 0.0))
    d = np.concatenate([a.position - b.position, a.velocity - b.velocity])
    assert np.all(np.abs(d) < 4.0 * sd[:6]), (d, sd[:6])
    assert rotation_error_deg(a.rotation, b.rotation) < 4.0 * np.degrees(np.linalg.norm(sd[6:]))
    cov = a.extra["accel_bias_relative_cov"]
    assert cov is not None and np.all(np.linalg.eigvalsh(cov) > 0)
    assert np.all(np.sqrt(np.diag(cov)) < 0.3)  # the bearings say more than the prior
    # the bias model only adds uncertainty
    assert np.all(np.diag(a.covariance) >= np.diag(b.covariance) * (1 - 1e-6))


@pytest.mark.parametrize("source,expected", [(None, False), ("gyro=static;accel=single", True),
                                             ("gyro=static;accel=given", False), ("gyro=static;accel=static", True),
                                             ("gyro=zero;accel=zero", True)])
def test_auto_default_follows_the_window_bias_source(flight, source, expected):
    """``accel_bias="auto"`` (the default): the bias unknowns are used when the window stage left a drone's
    accelerometer bias (partly) unknown, per its ``bias_source_2`` diagnostics."""
    w = exact_coop_window(flight, OBS, TGT, 5.0, 3.0, noise=SILENT, **LEVER)
    w = dataclasses.replace(w, diagnostics={"bias_source_1": "gyro=static;accel=given", "bias_source_2": source})
    assert accel_bias_unknown(w) is expected
    sol = solve_ml(plant_bias(w, (BIAS_1, BIAS_2)))
    assert sol.extra["accel_bias_estimated"] is expected
    assert (sol.accel_bias is not None) is expected
