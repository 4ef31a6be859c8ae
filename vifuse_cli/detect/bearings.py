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
    in Python floats (a few tags per frame: array set-up would dominate).
    ``uv`` is not needed (``xn`` is its undistortion) and kept for the call signature.
    """
    xn_list = np.asarray(xn, float).reshape(-1, 2).tolist()
    cov_list = np.asarray(cov_px, float).reshape(-1, 4).tolist()
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = _rotation_b_c(cam)
    rays, sigmas, covs = [], [], []
    for (x, y), (s00, s01, s10, s11) in zip(xn_list, cov_list, strict=True):
        a, b, c, d = cam.pixel_jacobian_point(x, y)
        det = a * d - b * c
        n00, n01, n10, n11 = d / det, -b / det, -c / det, a / det  # J_n = (d uv / d xn)^-1
        norm = math.sqrt(x * x + y * y + 1.0)
        cx, cy, cz = x / norm, y / norm, 1.0 / norm
        # J_b J_n in C: (I - c c^T) / norm, first two columns, times J_n  (3 x 2)
        p00, p01 = (1.0 - cx * cx) / norm, -cx * cy / norm
        p10, p11 = -cy * cx / norm, (1.0 - cy * cy) / norm
        p20, p21 = -cz * cx / norm, -cz * cy / norm
        m00, m01 = p00 * n00 + p01 * n10, p00 * n01 + p01 * n11
        m10, m11 = p10 * n00 + p11 * n10, p10 * n01 + p11 * n11
        m20, m21 = p20 * n00 + p21 * n10, p20 * n01 + p21 * n11
        # rotate into B: J = R_B_C M  (3 x 2)
        j00, j01 = r00 * m00 + r01 * m10 + r02 * m20, r00 * m01 + r01 * m11 + r02 * m21
        j10, j11 = r10 * m00 + r11 * m10 + r12 * m20, r10 * m01 + r11 * m11 + r12 * m21
        j20, j21 = r20 * m00 + r21 * m10 + r22 * m20, r20 * m01 + r21 * m11 + r22 * m21
        # J S (3 x 2), then (J S) J^T (3 x 3, symmetric)
        q00, q01 = j00 * s00 + j01 * s10, j00 * s01 + j01 * s11
        q10, q11 = j10 * s00 + j11 * s10, j10 * s01 + j11 * s11
        q20, q21 = j20 * s00 + j21 * s10, j20 * s01 + j21 * s11
        c00 = q00 * j00 + q01 * j01
        c01 = q00 * j10 + q01 * j11
        c02 = q00 * j20 + q01 * j21
        c11 = q10 * j10 + q11 * j11
        c12 = q10 * j20 + q11 * j21
        c22 = q20 * j20 + q21 * j21
        covs.append(((c00, c01, c02), (c01, c11, c12), (c02, c12, c22)))
        sigmas.append(math.sqrt((c00 + c11 + c22) / 2.0))
        rays.append((r00 * cx + r01 * cy + r02 * cz, r10 * cx + r11 * cy + r12 * cz, r20 * cx + r21 * cy + r22 * cz))
    k = len(rays)
    return np.array(rays).reshape(k, 3), np.array(sigmas), np.array(covs).reshape(k, 3, 3)


def _rotation_b_c(cam: CameraModel) -> tuple[tuple[float, float, float], ...]:
    """``R_B_C = R_C_B^T`` as nested Python floats."""
    r = cam.T_C_B[:3, :3].T.tolist()
    return tuple(tuple(row) for row in r)


def midpoint_ray(rays_b: np.ndarray, cov_b: np.ndarray) -> tuple[np.ndarray, float]:
    """Bisector of the tag rays and its angular sigma.

    ``m = sum_k b_k``, ``b = m / |m|``; ``Sigma_b = P (sum_k Sigma_k) P^T / |m|^2`` with
    ``P = I - b b^T``; only its trace is needed: ``tr(P S P) = tr(S) - b^T S b`` (``P`` is a
    projector).
    """
    mx = my = mz = 0.0
    for x, y, z in np.asarray(rays_b, float).reshape(-1, 3).tolist():
        mx, my, mz = mx + x, my + y, mz + z
    norm = math.sqrt(mx * mx + my * my + mz * mz)
    bx, by, bz = mx / norm, my / norm, mz / norm
    (s00, s01, s02), (s10, s11, s12), (s20, s21, s22) = np.asarray(cov_b, float).reshape(-1, 3, 3).sum(axis=0).tolist()
    bsb = (
        bx * (s00 * bx + s01 * by + s02 * bz)
        + by * (s10 * bx + s11 * by + s12 * bz)
        + bz * (s20 * bx + s21 * by + s22 * bz)
    )
    trace = s00 + s11 + s22 - bsb
    return np.array([bx, by, bz]), math.sqrt(max(trace, 0.0) / 2.0) / norm
