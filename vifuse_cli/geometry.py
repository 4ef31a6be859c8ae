"""Rotation and frame helpers shared by every stage (vectorized, pure numpy).

Conventions (DESIGN.md): ``R_A_B`` maps coordinates in B to coordinates in A. Quaternions are
Hamilton, stored scalar-last ``(qx, qy, qz, qw)`` as in ROS and scipy. All functions accept
stacked inputs with leading batch dimensions.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def hat(vector: ArrayLike) -> Array:
    """Skew-symmetric matrix ``[v]x`` with ``hat(a) @ b == cross(a, b)``; shape (..., 3, 3)."""
    v = np.asarray(vector, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def vee(matrix: ArrayLike) -> Array:
    """Inverse of :func:`hat` (uses the antisymmetric part)."""
    m = np.asarray(matrix, dtype=float)
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], axis=-1
    )


def so3_exp(rotation_vector: ArrayLike) -> Array:
    """Exact exponential map (Rodrigues) of rotation vectors, shape (..., 3) -> (..., 3, 3).

    Uses Taylor series below 1e-4 rad so the result stays orthonormal to machine precision.
    """
    w = np.asarray(rotation_vector, dtype=float)
    theta2 = np.sum(w * w, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, (1.0 - np.cos(safe)) / (safe * safe))
    k = hat(w)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(rotation: ArrayLike) -> Array:
    """Logarithm map: rotation matrices (..., 3, 3) -> rotation vectors (..., 3), angle in [0, pi]."""
    from scipy.spatial.transform import Rotation

    r = np.asarray(rotation, dtype=float)
    flat = r.reshape(-1, 3, 3)
    out = Rotation.from_matrix(flat).as_rotvec()
    return out.reshape(r.shape[:-2] + (3,))


def quat_to_matrix(quaternion_xyzw: ArrayLike) -> Array:
    """Hamilton quaternion(s) ``(qx, qy, qz, qw)`` -> rotation matrix(es); normalizes first."""
    q = np.asarray(quaternion_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_quat(rotation: ArrayLike) -> Array:
    """Rotation matrix(es) -> Hamilton quaternion(s) ``(qx, qy, qz, qw)`` with ``qw >= 0``."""
    from scipy.spatial.transform import Rotation

    r = np.asarray(rotation, dtype=float)
    q = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)
    return q.reshape(r.shape[:-2] + (4,))


def project_to_so3(matrix: ArrayLike) -> Array:
    """Closest rotation in the Frobenius norm (SVD with the determinant fixed to +1)."""
    m = np.asarray(matrix, dtype=float)
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def rotation_angle(rotation: ArrayLike) -> Array:
    """Angle (rad) of rotation matrix(es), robust near 0 and pi."""
    r = np.asarray(rotation, dtype=float)
    return np.linalg.norm(so3_log(r), axis=-1)


def rotation_error_deg(estimate: ArrayLike, truth: ArrayLike) -> Array:
    """Angle in degrees of ``estimate^T truth`` (BENCHMARKS.md rotation error)."""
    e = np.asarray(estimate, dtype=float)
    t = np.asarray(truth, dtype=float)
    return np.degrees(rotation_angle(np.swapaxes(e, -1, -2) @ t))


def transform(rotation: ArrayLike, translation: ArrayLike) -> Array:
    """Homogeneous 4x4 transform(s) from R (..., 3, 3) and t (..., 3)."""
    r = np.asarray(rotation, dtype=float)
    t = np.asarray(translation, dtype=float)
    out = np.zeros(r.shape[:-2] + (4, 4))
    out[..., :3, :3] = r
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def invert_transform(t_a_b: ArrayLike) -> Array:
    """``T_B_A`` from ``T_A_B`` (rigid, no general inverse)."""
    t = np.asarray(t_a_b, dtype=float)
    r = np.swapaxes(t[..., :3, :3], -1, -2)
    return transform(r, -(r @ t[..., :3, 3:4])[..., 0])


def roll_pitch_from_gravity(gravity_b: ArrayLike) -> tuple[Array, Array]:
    """Roll and pitch (rad, ZYX Euler) of a body whose gravity vector in B is ``chi = R_B_W g_W``.

    With ``g_W = [0, 0, -g]``: ``chi = -g * R_W_B^T e_z``; for ZYX angles (yaw psi, pitch theta,
    roll phi) ``R_W_B^T e_z = [-sin theta, sin phi cos theta, cos phi cos theta]``.
    """
    chi = np.asarray(gravity_b, dtype=float)
    up = -chi / np.linalg.norm(chi, axis=-1, keepdims=True)
    roll = np.arctan2(up[..., 1], up[..., 2])
    pitch = np.arcsin(np.clip(-up[..., 0], -1.0, 1.0))
    return roll, pitch
