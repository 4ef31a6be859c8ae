"""IMU noise as a few unknowns with a prior: the preintegration errors modelled in the ML estimate.

The bearing-only ML (coop_ml) takes the preintegrated quantities as exact. Their errors (gyro and
accelerometer white noise, bias random walks; coop_crb's first-order model) are smooth over a window,
so they are well described by a few modes: every noise channel (4 per agent: gyro / accel white, gyro /
accel bias walk; 3 axes) is projected on the first K cosine modes of the window,
``n_c(t) ~= sigma_c sum_m z_cm phi_m(t)`` with ``phi_0 = 1/sqrt(T)``, ``phi_m = sqrt(2/T) cos(m pi t / T)``
(orthonormal on [0, T]) and ``z ~ N(0, I)``: exactly the prior of the white noise's projection. The
error state ``(dtheta, dgamma, dbeta)`` at any time is then linear in z, ``e(t) = L(t) z``, obtained by
integrating the error dynamics of coop_crb along the window's own preintegrated rotation ``C(t)`` and
specific force ``a(t) = d gamma / dt`` (finite differences between the bearing times).

The joint MAP over (xi_A, eta_A, dphi, z) with the prior ``|z|^2`` and the whitened bearing residuals,
evaluated with the preintegration corrected by ``e(z)``, is the estimator the hybrid Cramer-Rao bound
of coop_crb describes (up to the mode truncation); its state at t_ref uses the corrected reference
preintegration, and its covariance is the joint Gauss-Newton inverse propagated to (P, V, dR).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vifuse_cli.geometry import hat
from vifuse_cli.solvers.problem import CoopWindow, ImuNoiseParams, Preintegrated

Array = np.ndarray
DEFAULT_MODES = 4


@dataclass(frozen=True)
class ImuModes:
    """``theta[a](t)``, ``gamma[a](t)``, ``beta[a](t)`` sensitivities (g, 3, nz) of agent a on grid ``times``;
    z is stacked agent 1 then agent 2 (``nz`` each)."""

    times: Array
    theta: tuple[Array, Array]
    gamma: tuple[Array, Array]
    beta: tuple[Array, Array]
    nz: int

    def index(self, times: Array) -> Array:
        return np.clip(np.searchsorted(self.times, np.asarray(times) - 1e-12), 0, len(self.times) - 1)

    def at(self, agent: int, times: Array) -> tuple[Array, Array, Array]:
        k = self.index(times)
        return self.theta[agent][k], self.gamma[agent][k], self.beta[agent][k]


def _grid(window: CoopWindow) -> tuple[Array, list[Array], list[Array]]:
    """Sorted unique times with both agents' C and gamma there (from every Preintegrated of the window)."""
    parts: list[Preintegrated] = [window.cam1.imu, window.reference]
    if window.cam2 is not None:
        parts.append(window.cam2.imu)
    times = np.concatenate([[0.0]] + [p.times for p in parts])
    rots = [np.concatenate([np.eye(3)[None]] + [getattr(p, f"rot_{a}") for p in parts]) for a in (1, 2)]
    vels = [np.concatenate([np.zeros((1, 3))] + [getattr(p, f"vel_{a}") for p in parts]) for a in (1, 2)]
    t_unique, first = np.unique(times, return_index=True)
    return t_unique, [r[first] for r in rots], [v[first] for v in vels]


def _mode_basis(window: CoopWindow, n_modes: int):
    """What both mode builders start from: the agents' noise parameters, the common time grid with each agent's
    rotations and velocities on it, the grid steps ``h`` and the cosine modes ``phi`` at the interval midpoints
    (orthonormal over the window); None when the IMU noise is zero or the grid has fewer than 3 points."""
    noises = (window.noise_1, window.noise_2)
    if all(_silent(n) for n in noises):
        return None
    times, rots, vels = _grid(window)
    if len(times) < 3:
        return None
    span = float(times[-1] - times[0])
    h = np.diff(times)
    mid = times[:-1] + 0.5 * h
    m = np.arange(n_modes)
    phi = np.where(m == 0, np.sqrt(1.0 / span), np.sqrt(2.0 / span)) * np.cos(np.outer(mid - times[0], m) * np.pi / span)
    return noises, times, rots, vels, h, phi


def build_modes(window: CoopWindow, n_modes: int = DEFAULT_MODES) -> ImuModes | None:
    """The linear map z -> preintegration errors for ``window`` (None when its IMU noise is zero).

    Both agents and all four channels at once (leading axis: agent): per interval the driving input of mode column
    ``ch 3 K + i K + m`` is ``C e_i sigma_ch phi_m`` (white) or ``C e_i sigma_ch int phi_m`` (walk); the gyro
    columns integrate to dtheta, whose ``-[a]x dtheta`` drives dgamma with the accelerometer columns, and dbeta is
    the integral of dgamma (the same sums as :func:`build_modes_reference`, one pass).
    """
    basis = _mode_basis(window, n_modes)
    if basis is None:
        return None
    noises, times, rots, vels, h, phi = basis
    nz = 12 * n_modes
    g = len(times)
    # integral of each mode from the window start at the grid points (the bias walks' inputs)
    phi_int = np.concatenate([np.zeros((1, n_modes)), np.cumsum(phi * h[:, None], axis=0)])
    # channels in z order: gyro white, accel white, gyro walk, accel walk; sigma (agent, channel)
    sig = np.array([[n.gyro_noise_density, n.accel_noise_density, n.gyro_random_walk, n.accel_random_walk]
                    for n in noises])
    inputs = sig[:, :, None, None] * np.stack([phi, phi, phi_int[:-1], phi_int[:-1]])[None]  # (2, 4, g-1, K)
    c = np.stack(rots)[:, :-1]  # (2, g-1, 3, 3), piecewise constant on each interval
    # (2, g-1, row, channel, axis i, mode) -> (2, g-1, 3, nz): C e_i times the channel's input
    driven = (c[:, :, :, None, :, None] * np.moveaxis(inputs, 1, 2)[:, :, None, :, None, :]).reshape(2, g - 1, 3, nz)
    gyro = np.zeros(nz, dtype=bool)
    gyro[0:3 * n_modes] = gyro[6 * n_modes:9 * n_modes] = True
    hh = h[None, :, None, None]
    d_theta = np.zeros((2, g, 3, nz))
    np.cumsum(driven * gyro * hh, axis=1, out=d_theta[:, 1:])
    accel = np.diff(np.stack(vels), axis=1) / h[None, :, None]  # a = C f on each interval
    rate = driven * ~gyro - hat(accel) @ d_theta[:, :-1]
    d_gamma = np.zeros((2, g, 3, nz))
    np.cumsum(rate * hh, axis=1, out=d_gamma[:, 1:])
    d_beta = np.zeros((2, g, 3, nz))
    np.cumsum(d_gamma[:, :-1] * hh, axis=1, out=d_beta[:, 1:])
    return ImuModes(times, (d_theta[0], d_theta[1]), (d_gamma[0], d_gamma[1]), (d_beta[0], d_beta[1]), nz)


def build_modes_reference(window: CoopWindow, n_modes: int = DEFAULT_MODES) -> ImuModes | None:
    """:func:`build_modes` agent by agent, channel by channel (the direct formulas; kept for the tests)."""
    basis = _mode_basis(window, n_modes)
    if basis is None:
        return None
    noises, times, rots, vels, h, phi = basis
    nz = 12 * n_modes
    # integral of each mode from the window start at the grid points (the bias walks' inputs)
    phi_int = np.concatenate([np.zeros((1, n_modes)), np.cumsum(phi * h[:, None], axis=0)])
    thetas, gammas, betas = [], [], []
    for agent in (0, 1):
        nzp: ImuNoiseParams = noises[agent]
        c = rots[agent][:-1]  # (g-1,3,3), piecewise constant on each interval
        accel = np.diff(vels[agent], axis=0) / h[:, None]  # a = C f on each interval
        k3 = 3 * n_modes
        gyro_white, gyro_walk = _driven(c, nzp.gyro_noise_density * phi, nzp.gyro_random_walk * phi_int[:-1])
        accel_white, accel_walk = _driven(c, nzp.accel_noise_density * phi, nzp.accel_random_walk * phi_int[:-1])
        d_theta = np.zeros((len(times), 3, nz))
        d_theta[1:, :, 0:k3] = np.cumsum(gyro_white * h[:, None, None], axis=0)
        d_theta[1:, :, 2 * k3:3 * k3] = np.cumsum(gyro_walk * h[:, None, None], axis=0)
        rate = np.zeros((len(h), 3, nz))
        gyro_cols = np.r_[0:k3, 2 * k3:3 * k3]
        rate[:, :, gyro_cols] = -hat(accel) @ d_theta[:-1][:, :, gyro_cols]
        rate[:, :, k3:2 * k3] += accel_white
        rate[:, :, 3 * k3:] += accel_walk
        d_gamma = np.zeros((len(times), 3, nz))
        d_gamma[1:] = np.cumsum(rate * h[:, None, None], axis=0)
        d_beta = np.zeros((len(times), 3, nz))
        d_beta[1:] = np.cumsum(d_gamma[:-1] * h[:, None, None], axis=0)
        thetas.append(d_theta)
        gammas.append(d_gamma)
        betas.append(d_beta)
    return ImuModes(times, (thetas[0], thetas[1]), (gammas[0], gammas[1]), (betas[0], betas[1]), nz)


def _driven(c: Array, white: Array, walk: Array) -> tuple[Array, Array]:
    """C times the channel inputs, white noise and bias walk, per interval: (g-1, 3, 3 K) each.

    Channel axis i, mode m drives column i K + m (within the channel's block) with ``white[:, m]``
    (sigma phi_m) or ``walk[:, m]`` (sigma times the integral of phi_m) along body axis i, so C times it is
    column i of C scaled: an outer product (no sparse (g, 3, nz) inputs, no batched matmul).
    """
    g, k = white.shape
    return ((c[:, :, :, None] * white[:, None, None, :]).reshape(g, 3, 3 * k),
            (c[:, :, :, None] * walk[:, None, None, :]).reshape(g, 3, 3 * k))


def _silent(n: ImuNoiseParams) -> bool:
    return max(n.gyro_noise_density, n.accel_noise_density, n.gyro_random_walk, n.accel_random_walk) <= 0
