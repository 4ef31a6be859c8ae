"""Camera models: pinhole with radtan (Kalibr; = ROS plumb_bob = OpenCV's 5-coefficient model) or
equidistant (Kalibr; = OpenCV fisheye) distortion.

Pure functions on arrays. Conventions: camera optical frame C (x right, y down, z forward);
normalized undistorted coordinates ``xn = (X/Z, Y/Z)``; distorted pixels ``(u, v)`` with the
pixel centre of the top-left pixel at (0, 0) (OpenCV and Kalibr convention).

radtan (Kalibr ``distortion_coeffs: [k1, k2, p1, p2]`` optionally ``k3``), with ``r^2 = x^2 + y^2``::

    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y

equidistant (Kalibr ``[k1, k2, k3, k4]``), ``theta = atan2(r, z)``::

    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
    (x_d, y_d) = theta_d / r (x, y)

then ``u = fu x_d + pu``, ``v = fv y_d + pv``. :func:`undistort` inverts the distortion with
Newton's method to machine precision (OpenCV's default ``cv2.undistortPoints`` stops after 5
fixed-point iterations and leaves ~0.3 px at the corners of a real lens).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vifuse_cli.io.rig import CameraCalibration


@dataclass(frozen=True)
class CameraModel:
    """Vectorized lens model built from a :class:`CameraCalibration`."""

    fu: float
    fv: float
    pu: float
    pv: float
    model: str  # 'radtan' | 'equidistant' | 'none'
    coeffs: tuple[float, ...]
    width: int
    height: int
    T_C_B: np.ndarray

    @classmethod
    def from_calibration(cls, calib: CameraCalibration) -> CameraModel:
        fu, fv, pu, pv = calib.intrinsics
        coeffs = tuple(float(c) for c in calib.distortion)
        model = calib.distortion_model
        if model == "radtan":
            coeffs = (coeffs + (0.0,) * 5)[:5]
        elif model == "equidistant":
            coeffs = (coeffs + (0.0,) * 4)[:4]
        elif model == "none":
            coeffs = ()
        else:
            raise ValueError(f"unsupported distortion model {model!r}")
        return cls(
            float(fu),
            float(fv),
            float(pu),
            float(pv),
            model,
            coeffs,
            int(calib.resolution[0]),
            int(calib.resolution[1]),
            np.asarray(calib.T_cam_imu, float),
        )

    # ------------------------------------------------------------------ distortion in normalized coords
    def distort(self, xn: np.ndarray) -> np.ndarray:
        """Normalized undistorted ``(..., 2)`` -> normalized distorted ``(..., 2)`` (pinhole side z > 0)."""
        xd, _ = self._distort_jac(np.asarray(xn, float), jacobian=False)
        return xd

    def _distort_jac(self, xn: np.ndarray, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        x, y = xn[..., 0], xn[..., 1]
        if self.model == "none":
            jac = np.broadcast_to(np.eye(2), xn.shape + (2,)).copy() if jacobian else None
            return xn.copy(), jac
        if self.model == "radtan":
            k1, k2, p1, p2, k3 = self.coeffs
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            out = np.stack([xd, yd], axis=-1)
            if not jacobian:
                return out, None
            dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
            jac = np.empty(xn.shape + (2,))
            jac[..., 0, 0] = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
            jac[..., 0, 1] = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
            jac[..., 1, 0] = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
            jac[..., 1, 1] = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
            return out, jac
        # equidistant on normalized coords (z = 1): theta = atan(r)
        r = np.hypot(x, y)
        theta = np.arctan(r)
        theta_d, dtd_dth = self._theta_d(theta)
        small = r < 1e-12
        safe_r = np.where(small, 1.0, r)
        scale = np.where(small, 1.0, theta_d / safe_r)
        out = np.stack([x * scale, y * scale], axis=-1)
        if not jacobian:
            return out, None
        # d scale / d r = (dtd/dtheta * dtheta/dr * r - theta_d) / r^2, dtheta/dr = 1/(1+r^2)
        dscale_dr = np.where(small, 0.0, (dtd_dth / (1.0 + r * r) * r - theta_d) / (safe_r * safe_r))
        ux, uy = np.where(small, 0.0, x / safe_r), np.where(small, 0.0, y / safe_r)
        jac = np.empty(xn.shape + (2,))
        jac[..., 0, 0] = scale + x * dscale_dr * ux
        jac[..., 0, 1] = x * dscale_dr * uy
        jac[..., 1, 0] = y * dscale_dr * ux
        jac[..., 1, 1] = scale + y * dscale_dr * uy
        return out, jac

    def _theta_d(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, k3, k4 = self.coeffs
        t2 = theta * theta
        poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
        dpoly = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
        return theta * poly, dpoly

    # ------------------------------------------------------------------ pixels
    def to_pixels(self, xd: np.ndarray) -> np.ndarray:
        xd = np.asarray(xd, float)
        return np.stack([self.fu * xd[..., 0] + self.pu, self.fv * xd[..., 1] + self.pv], axis=-1)

    def from_pixels(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, float)
        return np.stack([(uv[..., 0] - self.pu) / self.fu, (uv[..., 1] - self.pv) / self.fv], axis=-1)

    def project_normalized(self, xn: np.ndarray) -> np.ndarray:
        """Normalized undistorted ``(..., 2)`` -> distorted pixels ``(..., 2)``."""
        return self.to_pixels(self.distort(xn))

    def project_normalized_point(self, x: float, y: float) -> tuple[float, float]:
        """:meth:`project_normalized` of one point, in Python floats (no array overhead)."""
        if self.model == "radtan":
            k1, k2, p1, p2, k3 = self.coeffs
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        elif self.model == "equidistant":
            r = math.hypot(x, y)
            if r < 1e-12:
                xd, yd = x, y
            else:
                k1, k2, k3, k4 = self.coeffs
                theta = math.atan(r)
                t2 = theta * theta
                scale = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) / r
                xd, yd = x * scale, y * scale
        else:
            xd, yd = x, y
        return self.fu * xd + self.pu, self.fv * yd + self.pv

    def project(self, points_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """3D points in C ``(..., 3)`` -> (distorted pixels ``(..., 2)``, in_front mask).

        For the equidistant model, points with z <= 0 but within the lens' field of view still
        project (theta = atan2(r, z)); for pinhole models they are marked not in front.
        """
        p = np.asarray(points_c, float)
        z = p[..., 2]
        if self.model == "equidistant":
            r = np.hypot(p[..., 0], p[..., 1])
            theta = np.arctan2(r, z)
            theta_d, _ = self._theta_d(theta)
            small = r < 1e-15
            scale = np.where(small, 1.0 / np.where(z > 0, z, 1.0), theta_d / np.where(small, 1.0, r))
            xd = np.stack([p[..., 0] * scale, p[..., 1] * scale], axis=-1)
            return self.to_pixels(xd), (theta < np.pi / 2) & (np.abs(theta_d) < 10.0)
        in_front = z > 1e-9
        zs = np.where(in_front, z, 1.0)
        xn = np.stack([p[..., 0] / zs, p[..., 1] / zs], axis=-1)
        return self.project_normalized(xn), in_front

    def undistort(self, uv: np.ndarray, iterations: int = 30, tol: float = 1e-14) -> np.ndarray:
        """Distorted pixels ``(..., 2)`` -> normalized undistorted coordinates ``(..., 2)``.

        Newton's method on ``distort(xn) = xd`` (radtan) or on ``theta_d(theta)`` (equidistant),
        started at ``xn = xd``; converges to ~1e-15 in a handful of iterations over the image.
        """
        xd = self.from_pixels(uv)
        if self.model == "none":
            return xd
        if self.model == "equidistant":
            rd = np.hypot(xd[..., 0], xd[..., 1])
            theta = rd.copy()
            for _ in range(iterations):
                f, df = self._theta_d(theta)
                step = (f - rd) / df
                theta = theta - step
                if np.all(np.abs(step) < tol):
                    break
            small = rd < 1e-15
            scale = np.where(small, 1.0, np.tan(theta) / np.where(small, 1.0, rd))
            return xd * scale[..., None]
        xn = xd.copy()
        for _ in range(iterations):
            f, jac = self._distort_jac(xn)
            res = f - xd
            # solve the 2x2 systems jac @ step = res explicitly
            a, b, c, d = jac[..., 0, 0], jac[..., 0, 1], jac[..., 1, 0], jac[..., 1, 1]
            det = a * d - b * c
            sx = (d * res[..., 0] - b * res[..., 1]) / det
            sy = (-c * res[..., 0] + a * res[..., 1]) / det
            xn[..., 0] -= sx
            xn[..., 1] -= sy
            if np.all(np.abs(sx) + np.abs(sy) < tol):
                break
        return xn

    # ------------------------------------------------------------------ rays
    def pixel_to_ray_c(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels ``(..., 2)`` -> unit rays in C ``(..., 3)``."""
        return normalized_to_ray(self.undistort(uv))

    def ray_c_to_b(self, rays_c: np.ndarray) -> np.ndarray:
        """Rotate rays from C into B: ``b_B = R_B_C b_C`` with ``R_B_C = R_C_B^T`` (T_cam_imu = T_C_B)."""
        return np.asarray(rays_c, float) @ self.T_C_B[:3, :3]

    def pixel_to_ray_b(self, uv: np.ndarray) -> np.ndarray:
        return self.ray_c_to_b(self.pixel_to_ray_c(uv))

    def pixel_jacobian(self, xn: np.ndarray) -> np.ndarray:
        """``d(u, v) / d(xn)`` at normalized undistorted points ``(..., 2)`` -> ``(..., 2, 2)``."""
        _, jac = self._distort_jac(np.asarray(xn, float))
        assert jac is not None
        jac[..., 0, :] *= self.fu
        jac[..., 1, :] *= self.fv
        return jac

    def pixel_jacobian_point(self, x: float, y: float) -> tuple[float, float, float, float]:
        """:meth:`pixel_jacobian` at one point in Python floats: ``(du/dx, du/dy, dv/dx, dv/dy)``."""
        if self.model == "radtan":
            k1, k2, p1, p2, k3 = self.coeffs
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
            cross = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
            a = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
            d = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
            return self.fu * a, self.fu * cross, self.fv * cross, self.fv * d
        if self.model == "equidistant":
            r = math.hypot(x, y)
            if r < 1e-12:
                return self.fu, 0.0, 0.0, self.fv
            k1, k2, k3, k4 = self.coeffs
            theta = math.atan(r)
            t2 = theta * theta
            theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
            dtd = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
            scale = theta_d / r
            dscale_dr = (dtd / (1.0 + r * r) * r - theta_d) / (r * r)
            ux, uy = x / r, y / r
            return (
                self.fu * (scale + x * dscale_dr * ux),
                self.fu * x * dscale_dr * uy,
                self.fv * y * dscale_dr * ux,
                self.fv * (scale + y * dscale_dr * uy),
            )
        return self.fu, 0.0, 0.0, self.fv

    def ray_covariance(self, uv: np.ndarray, cov_px: np.ndarray, xn: np.ndarray | None = None) -> np.ndarray:
        """Propagate pixel covariances ``(..., 2, 2)`` at ``uv`` to unit-ray covariances in C ``(..., 3, 3)``.

        ``Sigma_b = J_b J_n Sigma_px J_n^T J_b^T`` with ``J_n = (d uv / d xn)^-1`` (the lens model)
        and ``J_b = (I - b b^T) / |(x, y, 1)| [e1 e2]`` (normalization onto the unit sphere).
        ``xn``: the undistorted points if already known (skips the undistortion).
        """
        xn = self.undistort(uv) if xn is None else np.asarray(xn, float)
        jn = np.linalg.inv(self.pixel_jacobian(xn))
        ray_h = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1)
        norm = np.linalg.norm(ray_h, axis=-1)
        b = ray_h / norm[..., None]
        proj = (np.eye(3) - b[..., :, None] * b[..., None, :]) / norm[..., None, None]
        jb = proj[..., :, :2] @ jn
        return jb @ np.asarray(cov_px, float) @ np.swapaxes(jb, -1, -2)

    def angular_sigma(self, uv: np.ndarray, cov_px: np.ndarray) -> np.ndarray:
        """1-sigma angular uncertainty (rad) per axis, ``sqrt(trace(Sigma_b) / 2)``."""
        cov_b = self.ray_covariance(uv, cov_px)
        return np.sqrt(np.trace(cov_b, axis1=-2, axis2=-1) / 2.0)

    def pixel_grid(self) -> np.ndarray:
        """All pixel centres ``(H, W, 2)`` as (u, v)."""
        u, v = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
        return np.stack([u, v], axis=-1)

    def opencv(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, D) for OpenCV: ``cv2.undistortPointsIter`` (radtan) or ``cv2.fisheye`` (equidistant)."""
        k = np.array([[self.fu, 0, self.pu], [0, self.fv, self.pv], [0, 0, 1.0]])
        if self.model == "radtan":
            return k, np.array(self.coeffs, float)
        if self.model == "equidistant":
            return k, np.array(self.coeffs, float)
        return k, np.zeros(0)


def normalized_to_ray(xn: np.ndarray) -> np.ndarray:
    """Normalized coordinates ``(..., 2)`` -> unit rays ``(..., 3)`` (z > 0)."""
    xn = np.asarray(xn, float)
    ray = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1)
    return ray / np.linalg.norm(ray, axis=-1, keepdims=True)
