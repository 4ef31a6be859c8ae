"""IMU measurement model: truth kinematics -> gyro and accelerometer samples (Kalibr noise model).

For sample ``k`` at ``t_k`` (rate ``r = 1 / dt``) the model is the discrete form of Kalibr's
continuous-time model (https://github.com/ethz-asl/kalibr/wiki/IMU-Noise-Model)::

    gyro_k  = omega_B(t_k) + b_g,k + n_g,k        n_g,k ~ N(0, (sigma_g * sqrt(r))^2)
    accel_k = f_B(t_k)     + b_a,k + n_a,k        n_a,k ~ N(0, (sigma_a * sqrt(r))^2)
    b_g,k+1 = b_g,k + w_g,k                       w_g,k ~ N(0, (sigma_bg / sqrt(r))^2)
    b_a,k+1 = b_a,k + w_a,k                       w_a,k ~ N(0, (sigma_ba / sqrt(r))^2)

with ``f_B = R_B_W (a_W - g_W)`` the specific force (DESIGN.md), ``sigma_g`` / ``sigma_a`` the
noise densities and ``sigma_bg`` / ``sigma_ba`` the bias random walks of :class:`ImuNoise`.
Initial biases are drawn per axis from ``N(0, 0.005^2)`` rad/s and ``N(0, 0.05^2)`` m/s^2
(BENCHMARKS.md coop-loops) unless given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vifuse_cli.io.rig import ImuNoise
from vifuse_cli.simulate.trajectory import KinematicState

Array = NDArray[np.float64]

INITIAL_GYRO_BIAS_STD = 0.005  # rad/s per axis (BENCHMARKS.md coop-loops)
INITIAL_ACCEL_BIAS_STD = 0.05  # m/s^2 per axis


@dataclass
class ImuSamples:
    """IMU samples at the truth times ``t`` (s): readings and the biases they contain."""

    t: Array  # (N,) s, true time of each sample
    gyro: Array  # (N, 3) rad/s
    accel: Array  # (N, 3) m/s^2
    gyro_bias: Array  # (N, 3) rad/s, b_g,k included in gyro[k]
    accel_bias: Array  # (N, 3) m/s^2, b_a,k included in accel[k]


def _rate_of(times: Array) -> float:
    if times.shape[0] < 2:
        raise ValueError("simulate_imu needs at least two sample times to know the rate")
    dt = float(np.median(np.diff(times)))
    if dt <= 0:
        raise ValueError("simulate_imu: sample times must increase")
    return 1.0 / dt


def _random_walk(start: Array, step_sigma: float, n: int, rng: np.random.Generator) -> Array:
    """``b_0 = start``, ``b_k+1 = b_k + N(0, step_sigma^2)`` per axis; shape (n, 3)."""
    steps = rng.standard_normal((n, 3)) * step_sigma
    steps[0] = 0.0
    return start[None, :] + np.cumsum(steps, axis=0)


def simulate_imu(state: KinematicState, gravity: float, noise: ImuNoise | None,
                 rng: np.random.Generator | None = None,
                 initial_gyro_bias: ArrayLike | None = None,
                 initial_accel_bias: ArrayLike | None = None,
                 rate: float | None = None, noise_free: bool = False) -> ImuSamples:
    """Gyro and accelerometer readings of one drone sampled at ``state.times``.

    Parameters
    ----------
    state
        Exact kinematics at the sample times (uniformly spaced).
    gravity
        |g| in m/s^2; ``g_W = [0, 0, -gravity]``.
    noise
        Kalibr noise densities and random walks; ``None`` means noise free.
    rng
        Random generator (required unless noise free with given biases). Draw order is fixed:
        initial gyro bias, initial accel bias, gyro white noise, accel white noise, gyro bias
        walk, accel bias walk, so a seed gives the same samples.
    initial_gyro_bias, initial_accel_bias
        Bias at the first sample (3,). ``None`` draws them (zero when ``noise_free``).
    rate
        Sample rate in Hz for the discrete noise; default ``1 / median(diff(times))``.
    noise_free
        No white noise, no random walk, and zero biases unless they are given.

    Returns
    -------
    ImuSamples
    """
    t = np.asarray(state.times, dtype=float)
    n = t.shape[0]
    r = float(rate) if rate is not None else _rate_of(t)
    noise_free = noise_free or noise is None

    def initial(value: ArrayLike | None, std: float) -> Array:
        if value is not None:
            b = np.asarray(value, dtype=float).reshape(3)
            return b.copy()
        if noise_free:
            return np.zeros(3)
        if rng is None:
            raise ValueError("simulate_imu: an rng is needed to draw the initial biases")
        return rng.standard_normal(3) * std

    bg0 = initial(initial_gyro_bias, INITIAL_GYRO_BIAS_STD)
    ba0 = initial(initial_accel_bias, INITIAL_ACCEL_BIAS_STD)
    omega = np.asarray(state.omega_b, dtype=float)
    force = state.specific_force_b(gravity)
    if noise_free:
        gyro_bias = np.broadcast_to(bg0, (n, 3)).copy()
        accel_bias = np.broadcast_to(ba0, (n, 3)).copy()
        return ImuSamples(t, omega + gyro_bias, force + accel_bias, gyro_bias, accel_bias)
    if rng is None:
        raise ValueError("simulate_imu: an rng is needed for a noisy IMU")
    assert noise is not None
    sqrt_rate = np.sqrt(r)
    white_gyro = rng.standard_normal((n, 3)) * (noise.gyroscope_noise_density * sqrt_rate)
    white_accel = rng.standard_normal((n, 3)) * (noise.accelerometer_noise_density * sqrt_rate)
    gyro_bias = _random_walk(bg0, noise.gyroscope_random_walk / sqrt_rate, n, rng)
    accel_bias = _random_walk(ba0, noise.accelerometer_random_walk / sqrt_rate, n, rng)
    return ImuSamples(t, omega + gyro_bias + white_gyro, force + accel_bias + white_accel,
                      gyro_bias, accel_bias)
