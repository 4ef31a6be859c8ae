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

import numpy as np

from vifuse_cli.detect.camera import CameraModel, normalized_to_ray


def tag_rays(
    cam: CameraModel, xn: np.ndarray, uv: np.ndarray, cov_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-tag unit rays in B ``(K, 3)``, angular sigmas ``(K,)`` and ray covariances in B ``(K, 3, 3)``."""
    xn = np.asarray(xn, float).reshape(-1, 2)
    rays_c = normalized_to_ray(xn)
    cov_c = cam.ray_covariance(
        np.asarray(uv, float).reshape(-1, 2), np.asarray(cov_px, float).reshape(-1, 2, 2), xn=xn
    )
    r_b_c = cam.T_C_B[:3, :3].T
    cov_b = r_b_c @ cov_c @ r_b_c.T
    sigma = np.sqrt(np.trace(cov_b, axis1=-2, axis2=-1) / 2.0)
    return cam.ray_c_to_b(rays_c), sigma, cov_b


def midpoint_ray(rays_b: np.ndarray, cov_b: np.ndarray) -> tuple[np.ndarray, float]:
    """Bisector of the tag rays and its angular sigma.

    ``m = sum_k b_k``, ``b = m / |m|``; ``Sigma_b = P (sum_k Sigma_k) P^T / |m|^2`` with
    ``P = I - b b^T``.
    """
    rays_b = np.asarray(rays_b, float).reshape(-1, 3)
    m = rays_b.sum(axis=0)
    norm = float(np.linalg.norm(m))
    b = m / norm
    p = np.eye(3) - np.outer(b, b)
    cov = p @ np.asarray(cov_b, float).reshape(-1, 3, 3).sum(axis=0) @ p.T / norm**2
    return b, float(np.sqrt(np.trace(cov) / 2.0))
