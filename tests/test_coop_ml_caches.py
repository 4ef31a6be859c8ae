"""coop ml's per-window shortcuts give the values of the computations they replace (bit for bit where they only
reuse arrays): the rotation log of _same_minimum, the rescaled rays' fused view, the bias columns' memo."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vifuse_cli.geometry import so3_exp, so3_log
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import exact_coop_window
from vifuse_cli.solvers import coop_ml
from vifuse_cli.solvers.coop_imu_modes import build_modes
from vifuse_cli.solvers.problem import ImuNoiseParams

TAGS = np.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])


@pytest.fixture(scope="module")
def window():
    flight = random_flight(np.random.default_rng(3), duration=14.0)
    noise = ImuNoiseParams(gyro_noise_density=1.7e-4, accel_noise_density=2e-3, gyro_random_walk=2e-5,
                           accel_random_walk=3e-3, rate_hz=200.0)
    return exact_coop_window(flight, "drone0", "drone1", 6.0, 3.0, sigma_rad=1.11e-3, rng=np.random.default_rng(4),
                             camera_centre_1=np.array([0.05, 0.0, 0.0]), camera_centre_2=np.array([0.05, 0.0, 0.0]),
                             tags_1=TAGS, tags_2=TAGS, noise=noise)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-3, 0.5, 2.0, 2.6, 2.7, 3.1, np.pi])
def test_log_vector_is_so3_log(angle):
    """Below 150 deg the atan2 formula, above it scipy's log (the axial vector loses the axis there): both within
    rounding of geometry.so3_log, in every direction."""
    rng = np.random.default_rng(int(angle * 1e3))
    for _ in range(50):
        axis = rng.normal(size=3)
        r = so3_exp(axis / np.linalg.norm(axis) * angle)
        np.testing.assert_allclose(coop_ml._log_vector(r), so3_log(r), rtol=0, atol=1e-14)


def test_rescaled_fused_view_equals_a_fresh_one(window):
    """The variance test's rays (sigmas times a factor) share the per-time groups and sensitivities of the view
    they come from; their residuals and Gauss-Newton blocks equal those of a view built from scratch."""
    obs = coop_ml._stack_window(window, True)
    modes = build_modes(window)
    xi, eta, rot = coop_ml.start_unknowns(window, coop_ml.separated_start(window))
    for o in obs:
        coop_ml._assign(o, xi, eta, rot)
    z = 0.3 * np.random.default_rng(0).normal(size=2 * modes.nz)
    coop_ml._joint_system(coop_ml._fused(obs), modes, xi, eta, rot, z, True)  # (fills the shared caches)
    scaled = coop_ml._rescaled_obs(obs, 1.7)
    shared = coop_ml._fused(scaled)
    assert shared.sens is coop_ml._fused(obs).sens
    fresh_obs = [dataclasses.replace(o, sigma=o.sigma * 1.7) for o in obs]
    res_a, sys_a = coop_ml._joint_system(shared, modes, xi, eta, rot, z, True)
    res_b, sys_b = coop_ml._joint_system(coop_ml._fused(fresh_obs), modes, xi, eta, rot, z, True)
    assert coop_ml._fused(fresh_obs) is not shared
    np.testing.assert_array_equal(res_a, res_b)
    for a, b in zip(sys_a, sys_b, strict=True):
        np.testing.assert_array_equal(a, b)


def test_bias_columns_memo_matches_a_fresh_computation(window):
    """with_biases remembers the bias columns of the last (window, biases): the bias-only and the full modes of
    one window get the columns a fresh call computes."""
    biases = coop_ml.BiasColumns(accel_sigma=0.3)
    full = coop_ml.with_biases(window, build_modes(window), biases)
    only = coop_ml.with_biases(window, None, biases)
    coop_ml._BIAS_COLUMNS_MEMO[0] = None
    fresh = coop_ml.with_biases(window, None, biases)
    for a, b in zip(only.beta + only.gamma + only.theta, fresh.beta + fresh.gamma + fresh.theta, strict=True):
        np.testing.assert_array_equal(a, b)
    nb = only.nz
    for agent in (0, 1):  # the bias columns are the last of each agent's block of the full modes
        np.testing.assert_array_equal(full.beta[agent][:, :, -nb:], fresh.beta[agent])
