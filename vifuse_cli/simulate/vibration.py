"""Real-like IMU effects the Kalibr model leaves out: turn-on biases, propeller vibration, stamp jitter.

All pure (arrays in, arrays out); the simulator adds them to the samples of :mod:`.imu_model` when
asked (``vifuse simulate --imu-profile real --vibration A --imu-jitter S``), never by default.

Turn-on biases (``--imu-profile real``, ADIS16448-like as in EuRoC)
    Per axis a magnitude uniform in ``[0.1, 0.3]`` m/s^2 (accelerometer) and ``[0.01, 0.03]`` rad/s
    (gyro) with a random sign, instead of the default N(0, 0.05^2) / N(0, 0.005^2). White noise and
    random walks stay the rig's Kalibr densities (EuRoC's ADIS16448 values are the defaults).

Propeller vibration (``--vibration A`` m/s^2)
    Four rotors spin at ``f_k = f0 (1 + d_k) sqrt(|thrust| / g)`` with ``f0`` uniform in 80-200 Hz per
    drone (or ``--vibration-hz``) and ``d_k`` uniform in +-3 %. Each rotor shakes the IMU mount along
    its own random direction (mostly vertical) at its fundamental and second harmonic (half the
    amplitude), with random phases: ``sum_k e_k (cos(phi_k) + 0.5 cos(2 phi_k + psi_k))``, the phase
    ``phi_k(t) = 2 pi int f_k dt``. The accelerometer sum is scaled so its RMS per axis (averaged over the
    axes, rotors taken as incoherent) is ``A / sqrt(2)``, that of a sinusoid of amplitude A, when the motors
    run at full envelope; the gyro
    sees the same signals with ``GYRO_PER_ACCEL`` rad/s per m/s^2 along independent directions. The
    signal is evaluated at the sample times with no anti-aliasing filter, so at 100-400 Hz rates
    the harmonics fold down into the band the estimator uses (as with an unfiltered MEMS IMU). The
    motors are off on the ground (envelope ``idle``, default 0) and spin up over ``SPIN_UP_S`` at
    take-off; a parked drone's motors stay at ``idle``.

Stamp jitter (``--imu-jitter S`` s)
    ``stamp_k = t_k + N(0, S^2)`` (the sample is taken at ``t_k`` but the driver stamps it late or
    early); stamps are rounded to ns and may come out of order when ``S`` approaches the period.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

REAL_ACCEL_BIAS_RANGE = (0.1, 0.3)  # m/s^2 per axis (magnitude)
REAL_GYRO_BIAS_RANGE = (0.01, 0.03)  # rad/s per axis (magnitude)
VIBRATION_HZ_RANGE = (80.0, 200.0)
ROTOR_SPREAD = 0.03  # +-3 % speed difference between rotors
GYRO_PER_ACCEL = 0.01  # rad/s of gyro vibration per m/s^2 of accelerometer vibration
SPIN_UP_S = 0.3  # s for the motors to spin up at take-off


def real_turn_on_biases(rng: np.random.Generator) -> tuple[Array, Array]:
    """(gyro bias (3,) rad/s, accel bias (3,) m/s^2): uniform magnitudes in the ranges above, random signs."""
    g = rng.uniform(*REAL_GYRO_BIAS_RANGE, 3) * rng.choice([-1.0, 1.0], 3)
    a = rng.uniform(*REAL_ACCEL_BIAS_RANGE, 3) * rng.choice([-1.0, 1.0], 3)
    return g, a


def motor_envelope(t: Array, t_static: float, parked: bool, idle: float = 0.0) -> Array:
    """Vibration amplitude factor: ``idle`` on the ground, a C1 ramp to 1 over ``SPIN_UP_S`` at take-off."""
    t = np.asarray(t, dtype=float)
    if parked:
        return np.full(t.shape, float(idle))
    x = np.clip((t - t_static) / SPIN_UP_S, 0.0, 1.0)
    s = x * x * (3.0 - 2.0 * x)
    return idle + (1.0 - idle) * s


def _unit_directions(rng: np.random.Generator, n: int, vertical_weight: float) -> Array:
    d = rng.standard_normal((n, 3)) * np.array([1.0, 1.0, vertical_weight])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def propeller_vibration(t: Array, thrust_ratio: Array, envelope: Array, accel_amplitude: float,
                        rng: np.random.Generator, base_hz: float | None = None,
                        rotors: int = 4) -> tuple[Array, Array, float]:
    """Accelerometer (N, 3) m/s^2 and gyro (N, 3) rad/s vibration at the sample times ``t`` (s).

    Parameters
    ----------
    t : (N,) true sample times, increasing.
    thrust_ratio : (N,) ``|a_W - g_W| / g`` (1 in hover): rotor speed goes with its square root.
    envelope : (N,) amplitude factor (:func:`motor_envelope`).
    accel_amplitude : A in m/s^2 (module docstring).
    base_hz : fundamental f0; None draws it from ``VIBRATION_HZ_RANGE``.

    Returns
    -------
    accel, gyro, f0
    """
    t = np.asarray(t, dtype=float)
    n = t.shape[0]
    f0 = float(rng.uniform(*VIBRATION_HZ_RANGE)) if base_hz is None else float(base_hz)
    spread = rng.uniform(-ROTOR_SPREAD, ROTOR_SPREAD, rotors)
    phase0 = rng.uniform(0, 2 * np.pi, (rotors, 2))
    harmonic_phase = rng.uniform(0, 2 * np.pi, (rotors, 2))
    dir_accel = _unit_directions(rng, rotors, 2.0)
    dir_gyro = _unit_directions(rng, rotors, 1.0)
    speed = np.sqrt(np.clip(np.asarray(thrust_ratio, dtype=float), 0.0, None))
    # phase = 2 pi int f dt (trapezoid on the sample grid: exact for constant rotor speed)
    dt = np.diff(t, prepend=t[0])
    cycles = np.cumsum(0.5 * (speed + np.concatenate([speed[:1], speed[:-1]])) * dt)
    accel = np.zeros((n, 3))
    gyro = np.zeros((n, 3))
    for k in range(rotors):
        phi = 2 * np.pi * f0 * (1.0 + spread[k]) * cycles
        wave_a = np.cos(phi + phase0[k, 0]) + 0.5 * np.cos(2 * phi + harmonic_phase[k, 0])
        wave_g = np.cos(phi + phase0[k, 1]) + 0.5 * np.cos(2 * phi + harmonic_phase[k, 1])
        accel += np.outer(wave_a, dir_accel[k])
        gyro += np.outer(wave_g, dir_gyro[k])
    # normalize: RMS per axis of a unit sinusoid is 1/sqrt(2); rotors are near-incoherent
    # (sum of 4 rotors x (1 + 0.25) power / 2 per rotor, spread over the axes by the directions)
    rms_a = np.sqrt(np.mean(np.sum(dir_accel**2 * 1.25 / 2, axis=0)))
    rms_g = np.sqrt(np.mean(np.sum(dir_gyro**2 * 1.25 / 2, axis=0)))
    env = np.asarray(envelope, dtype=float)[:, None]
    scale_a = accel_amplitude / np.sqrt(2) / rms_a
    scale_g = GYRO_PER_ACCEL * accel_amplitude / np.sqrt(2) / rms_g
    return accel * scale_a * env, gyro * scale_g * env, f0


def jittered_stamps_ns(t_ns: NDArray[np.int64], sigma_s: float, rng: np.random.Generator) -> NDArray[np.int64]:
    """``t_ns + round(N(0, sigma^2) s)`` (module docstring); ``sigma_s = 0`` returns ``t_ns`` unchanged."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if sigma_s <= 0:
        return t_ns.copy()
    return t_ns + np.round(rng.standard_normal(t_ns.shape[0]) * sigma_s * 1e9).astype(np.int64)


__all__ = ["jittered_stamps_ns", "motor_envelope", "propeller_vibration", "real_turn_on_biases"]
