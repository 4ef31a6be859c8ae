"""Blob centroids -> unit bearings in the observer's body frame, with angular uncertainty.

A tag's bearing is the unit ray through its (lens-aware) centroid, from the camera's optical
centre, rotated into B with ``R_B_C = R_C_B^T`` (Kalibr ``T_cam_imu = T_C_B``). The target's
bearing is the **pair midpoint ray** ``normalize(b_1 + b_2)``: the bisector of the two tag rays.
It is the direction of the tags' 3D midpoint only when both tags are at the same range, and it
is *not* the direction of the target's body origin (the tags sit off the origin, e.g. 3 cm above
it) nor is its origin the observer's body origin (it starts at the camera centre,
``CameraCalibration.camera_centre_b``). The per-tag rays are kept for solvers that model the
lever arms exactly.

``sigma_rad`` is the 1-sigma angular uncertainty per axis, ``sqrt(trace(Sigma_b) / 2)``, of the
centroid covariance propagated through the lens model (:meth:`CameraModel.ray_covariance`); for
the midpoint ray the two tags' covariances are combined as independent.
"""

from __future__ import annotations

import math

import numpy as np

from vifuse_cli.detect.camera import CameraModel


def tag_rays(
    cam: CameraModel, xn: np.ndarray, uv: np.ndarray, cov_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-tag unit rays in B ``(K, 3)``, angular sigmas ``(K,)`` and ray covariances in B ``(K, 3, 3)``.

    ``Sigma_B = R_B_C J_b J_n Sigma_px J_n^T J_b^T R_B_C^T`` as in :meth:`CameraModel.ray_covariance`
    (``J_n`` the inverse lens Jacobian at ``xn``, ``J_b`` the normalization onto the unit sphere),
    with the 2x2 Jacobians in Python floats (a few tags per frame: array set-up would dominate).
    ``uv`` is not needed (``xn`` is its undistortion) and kept for the call signature.
    """
    xn = np.asarray(xn, float).reshape(-1, 2)
    k = len(xn)
    jn = np.empty((k, 2, 2))
    for i, (x, y) in enumerate(xn.tolist()):
        a, b, c, d = cam.pixel_jacobian_point(x, y)
        det = a * d - b * c
        jn[i] = ((d / det, -b / det), (-c / det, a / det))
    ray_h = np.ones((k, 3))
    ray_h[:, :2] = xn
    norm = np.sqrt(np.einsum("ij,ij->i", ray_h, ray_h))
    rays_c = ray_h / norm[:, None]
    proj = (_EYE3 - rays_c[:, :, None] * rays_c[:, None, :]) / norm[:, None, None]
    r_b_c = cam.T_C_B[:3, :3].T
    jb = r_b_c @ (proj[:, :, :2] @ jn)  # (K, 3, 2): pixel -> unit ray in B
    cov_b = jb @ np.asarray(cov_px, float).reshape(-1, 2, 2) @ jb.transpose(0, 2, 1)
    sigma = np.sqrt(np.einsum("kii->k", cov_b) / 2.0)
    return rays_c @ r_b_c.T, sigma, cov_b


_EYE3 = np.eye(3)


def midpoint_ray(rays_b: np.ndarray, cov_b: np.ndarray) -> tuple[np.ndarray, float]:
    """Bisector of the tag rays and its angular sigma.

    ``m = sum_k b_k``, ``b = m / |m|``; ``Sigma_b = P (sum_k Sigma_k) P^T / |m|^2`` with
    ``P = I - b b^T``.
    """
    rays_b = np.asarray(rays_b, float).reshape(-1, 3)
    m = rays_b.sum(axis=0)
    norm = math.sqrt(float(m @ m))
    b = m / norm
    p = _EYE3 - np.outer(b, b)
    cov = p @ np.asarray(cov_b, float).reshape(-1, 3, 3).sum(axis=0) @ p.T
    return b, math.sqrt(float(np.trace(cov)) / 2.0) / norm
