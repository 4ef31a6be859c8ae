"""A constant gyro-bias change applied to preintegrated quantities known only at a few times (pure numpy).

A solver that estimates a gyro bias from a window sees the preintegration at the bearing times only
(``C(t) = R_N_B(t)``, ``gamma(t) = int C f``, ``beta(t) = int gamma``, DESIGN.md), not the IMU samples. Its
first-order model (``C <- Exp(-H b) C`` with ``H = int C``, solvers.single_ml.gyro_bias_jacobians) errs by
``|H b|^2 / 2``: 4e-3 rad for 0.03 rad/s over 3 s, which gravity turns into decimetres. :func:`rebias_grid`
re-integrates the grid instead, so an estimator can relinearize its bias columns around the current estimate.

Model, per grid interval ``[t_k, t_k+1]`` (``h = t_k+1 - t_k``): the body rate is constant,
``w_k = phi_k / h`` with ``phi_k = Log(C_k^T C_k+1)``, and so is the body-frame specific force ``f_k``. Then the
increments in the body frame at ``t_k`` are

    dR_k = Exp(phi_k),   dv_k = C_k^T (gamma_k+1 - gamma_k) = h J(phi_k) f_k,
    dp_k = C_k^T (beta_k+1 - beta_k - h gamma_k) = h^2 K(phi_k) f_k   (to the interval's own model error),

with ``J(phi) = int_0^1 Exp(s phi) ds`` (the left Jacobian) and ``K(phi) = int_0^1 (1 - s) Exp(s phi) ds``.
A gyro whose bias is ``b`` lower (``w <- w - b``) gives ``phi'_k = phi_k - h b``, ``f_k = J(phi_k)^-1 dv_k / h``,

    dv'_k = J(phi'_k) J(phi_k)^-1 dv_k,   dp'_k = dp_k + h^2 (K(phi'_k) - K(phi_k)) f_k,

composed again from ``C(0) = I``, ``gamma(0) = beta(0) = 0``. The grid values themselves are kept (``b = 0`` is
the identity) and the operation is a group action: ``rebias(rebias(x, b1), b2) = rebias(x, b1 + b2)`` to
rounding, so a bias planted with ``-b`` is removed exactly by ``+b`` (tests/test_coop_gyro_bias.py). Against a
truly biased gyro its error is the constant-rate assumption's: the commutator of the bias with the rate change
within an interval, ``~ |b| |dw/dt| h^3 / 12`` per interval (measured in the tests: ~1e-6 rad over 3 s at 30 Hz
for 0.03 rad/s, ~1 rad/s rotation), far below the bearing noise.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.geometry import hat, quat_to_matrix
from vifuse_cli.imu.preintegration import quat_exp, quat_prefix_product

Array = NDArray[np.float64]


def _log_small(rot: Array) -> Array:
    """Rotation vectors (n, 3) of rotations (n, 3, 3) with angles below pi (grid increments), vectorized."""
    s = 0.5 * np.stack([rot[:, 2, 1] - rot[:, 1, 2], rot[:, 0, 2] - rot[:, 2, 0], rot[:, 1, 0] - rot[:, 0, 1]], axis=1)
    c = 0.5 * (np.trace(rot, axis1=1, axis2=2) - 1.0)
    sn = np.linalg.norm(s, axis=1)
    theta = np.arctan2(sn, c)
    small = sn < 1e-8
    factor = np.where(small, 1.0 + theta**2 / 6.0, theta / np.where(small, 1.0, sn))
    return s * factor[:, None]


def _series(phi: Array) -> tuple[Array, Array, Array, Array, Array]:
    """(theta^2, a_J, b_J, a_K, b_K) with ``J = I + a_J [phi]x + b_J [phi]x^2`` and ``K = I / 2 + a_K [phi]x +
    b_K [phi]x^2`` (series below 1e-2 rad, exact to rounding there)."""
    t2 = np.einsum("ni,ni->n", phi, phi)
    small = t2 < 1e-4
    th = np.sqrt(np.where(small, 1.0, t2))
    sin, cos = np.sin(th), np.cos(th)
    t2s = np.where(small, 1.0, t2)
    a_j = np.where(small, 0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0)), (1.0 - cos) / t2s)
    b_j = np.where(small, 1.0 / 6.0 - t2 / 120.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0)), (th - sin) / (t2s * th))
    a_k = b_j  # int_0^1 (1 - s) sin(s theta) ds / theta = (theta - sin theta) / theta^3
    b_k = np.where(small, 1.0 / 24.0 - t2 / 720.0 * (1.0 - t2 / 56.0 * (1.0 - t2 / 90.0)),
                   (0.5 - (1.0 - cos) / t2s) / t2s)
    return t2, a_j, b_j, a_k, b_k


def _left_jacobians(phi: Array) -> tuple[Array, Array]:
    """``J(phi)`` and ``K(phi)`` (n, 3, 3) of the module docstring."""
    _, a_j, b_j, a_k, b_k = _series(phi)
    k = hat(phi)
    k2 = k @ k
    eye = np.eye(3)[None]
    return (eye + a_j[:, None, None] * k + b_j[:, None, None] * k2,
            0.5 * eye + a_k[:, None, None] * k + b_k[:, None, None] * k2)


def rebias_grid(times: Array, rots: Array, vels: Array, betas: Array, bias: Array) -> tuple[Array, Array, Array]:
    """The preintegration ``(C, gamma, beta)`` on the grid ``times`` re-integrated for a gyro bias ``bias`` lower
    (the module docstring's model); ``times`` sorted and distinct with ``times[0] = 0`` (C = I, gamma = beta = 0
    there). Shapes: times (g,), rots (g, 3, 3), vels / betas (g, 3), bias (3,). Returns arrays of the same shapes."""
    t = np.asarray(times, float)
    b = np.asarray(bias, float)
    if len(t) < 2 or not np.any(b):
        return rots.copy(), vels.copy(), betas.copy()
    h = np.diff(t)
    c0 = rots[:-1]
    phi = _log_small(np.swapaxes(c0, 1, 2) @ rots[1:])
    dv = np.einsum("nji,nj->ni", c0, vels[1:] - vels[:-1])
    dp = np.einsum("nji,nj->ni", c0, betas[1:] - betas[:-1] - h[:, None] * vels[:-1])
    phi_n = phi - h[:, None] * b[None, :]
    j_old, k_old = _left_jacobians(phi)
    j_new, k_new = _left_jacobians(phi_n)
    force = np.linalg.solve(j_old, dv[:, :, None])[:, :, 0] / h[:, None]
    dv_n = h[:, None] * np.einsum("nij,nj->ni", j_new, force)
    dp_n = dp + (h * h)[:, None] * np.einsum("nij,nj->ni", k_new - k_old, force)
    quats = quat_prefix_product(np.concatenate([np.array([[0.0, 0.0, 0.0, 1.0]]), quat_exp(phi_n)]))
    c_new = quat_to_matrix(quats)
    steps_v = np.einsum("nij,nj->ni", c_new[:-1], dv_n)
    g_new = np.concatenate([np.zeros((1, 3)), np.cumsum(steps_v, axis=0)])
    steps_p = h[:, None] * g_new[:-1] + np.einsum("nij,nj->ni", c_new[:-1], dp_n)
    b_new = np.concatenate([np.zeros((1, 3)), np.cumsum(steps_p, axis=0)])
    return c_new, g_new, b_new
