"""Pieces every cooperative method shares (pure numpy, no I/O).

Notation as in ``problem.py`` / DESIGN.md: ``N_i`` is the frame of ``B_i`` at the window start tA,
``C_i(t) = R_Ni_Bi(t)``, ``beta_i`` the double integral of the specific force in ``N_i``, and the
window-start unknowns are ``xi_A``, ``eta_A`` (in N1) and ``R_A = R_B1_B2(tA)``::

    xi(t) = xi_A + eta_A t + R_A beta_2(t) - beta_1(t)                    (MOM 2019, eq. 7 with lambda)

Midpoint bearing models (lever arms included; they stay linear in the unknowns):

- camera 1 at t_j, ``mu_j = C_1 b1_j`` (in N1)::

      lambda_j mu_j = xi_A + eta_A t_j + R_A u_j - v_j,   u_j = beta_2 + C_2 m_2,  v_j = beta_1 + C_1 c_1

  with ``m_2`` the mean tag offset of B2 (in B2) and ``c_1`` camera 1's centre (in B1);
- camera 2 at t_j, ``nu_j = C_2 b2_j`` (in N2), rotated into N1 by ``R_A``::

      lambda'_j R_A nu_j = -(xi_A + eta_A t_j + R_A w_j - z_j),  w_j = beta_2 + C_2 c_2,  z_j = beta_1 + C_1 m_1

- synchronized pairs with zero lever arms: ``R_A nu_j = -mu_j`` (MOM 2019, eq. 9 / Property 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.geometry import hat
from vifuse_cli.solvers.problem import CameraObservations, CoopWindow, Solution, coop_state_at_reference

Array = NDArray[np.float64]

# Observability thresholds (dimensionless signal-to-noise ratios; see degeneracy_status).
SCALE_SNR_MIN = 3.0
COLLINEAR_SNR_MIN = 3.0
MIN_BEARINGS = 5  # 9 unknowns, 2 constraints per bearing
# Consistency: a residual RMS above this many times what the sigmas predict (sqrt(2) sigma for a 2-dof
# bearing angle) is not noise. Closed forms on clean noisy windows stay below about 5 (linear) and 1 (others).
MAX_RESIDUAL_SCALE = 20.0


@dataclass(frozen=True)
class CameraRows:
    """One camera's midpoint-bearing rows, expressed in N1 (see the module docstring).

    ``direction`` is mu_j (camera 1) or nu_j = C_2 b2_j (camera 2, still in N2); ``offset_rot`` is the
    vector R_A multiplies (u_j or w_j), ``offset_fixed`` the fixed one (v_j or z_j); ``sign`` +1 for
    camera 1, -1 for camera 2 (the ray points from B2 to B1).
    """

    times: Array
    direction: Array
    offset_rot: Array
    offset_fixed: Array
    sigma: Array
    sign: float

    def __len__(self) -> int:
        return int(self.times.shape[0])


def _mean_tag(obs: CameraObservations) -> Array:
    tags = np.asarray(obs.target_tags, dtype=float).reshape(-1, 3)
    return tags.mean(axis=0) if len(tags) else np.zeros(3)


_ROWS_CACHE: dict[int, tuple[CoopWindow, tuple]] = {}


def camera_rows(window: CoopWindow) -> tuple[CameraRows, CameraRows | None]:
    """Midpoint rows of camera 1 and (if any) camera 2, in the module docstring's notation.

    Cached for the last few windows (windows are immutable; several methods ask for the same rows).
    """
    hit = _ROWS_CACHE.get(id(window))
    if hit is not None and hit[0] is window:
        return hit[1]
    rows = _camera_rows(window)
    if len(_ROWS_CACHE) > 16:
        _ROWS_CACHE.clear()
    _ROWS_CACHE[id(window)] = (window, rows)
    return rows


def cross(a: Array, b: Array) -> Array:
    """Cross product along the last axis (explicit components: much faster than np.cross for small inputs)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def unit(v: Array) -> Array:
    """Normalize along the last axis."""
    return v / np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]


def _camera_rows(window: CoopWindow) -> tuple[CameraRows, CameraRows | None]:
    c1 = window.cam1
    imu = c1.imu
    assert imu.rot_2 is not None and imu.beta_2 is not None
    mu = np.einsum("nij,nj->ni", imu.rot_1, c1.bearings)
    u = imu.beta_2 + imu.rot_2 @ _mean_tag(c1)
    v = imu.beta_1 + imu.rot_1 @ np.asarray(c1.camera_centre, float)
    rows1 = CameraRows(imu.times, mu, u, v, np.broadcast_to(np.asarray(c1.sigma_rad, float), (len(c1),)), 1.0)
    if window.cam2 is None or len(window.cam2) == 0:
        return rows1, None
    c2 = window.cam2
    imu2 = c2.imu
    assert imu2.rot_2 is not None and imu2.beta_2 is not None
    nu = np.einsum("nij,nj->ni", imu2.rot_2, c2.bearings)
    w = imu2.beta_2 + imu2.rot_2 @ np.asarray(c2.camera_centre, float)
    z = imu2.beta_1 + imu2.rot_1 @ _mean_tag(c2)
    rows2 = CameraRows(imu2.times, nu, w, z, np.broadcast_to(np.asarray(c2.sigma_rad, float), (len(c2),)), -1.0)
    return rows1, rows2


def tangent_basis(d: Array) -> Array:
    """Orthonormal bases (..., 3, 2) of the planes normal to unit vectors ``d`` (..., 3)."""
    helper = np.where(np.abs(d[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = unit(cross(d, np.broadcast_to(helper, d.shape)))
    e2 = cross(d, e1)
    return np.stack([e1, e2], axis=-1)


def has_lever_arms(window: CoopWindow) -> bool:
    """True when a camera centre or the tags' midpoint is off the body origin."""
    parts = [window.cam1.camera_centre, _mean_tag(window.cam1)]
    if window.cam2 is not None:
        parts += [window.cam2.camera_centre, _mean_tag(window.cam2)]
    return bool(max(float(np.max(np.abs(np.asarray(p, float)))) for p in parts) > 0.0)


def predicted_rays(rows: CameraRows, xi_a: Array, eta_a: Array, rot_a: Array) -> Array:
    """Rays in N1 that ``rows.sign * R_A^(cam2) direction`` should be parallel to; (n, 3)."""
    a = xi_a + np.outer(rows.times, eta_a) + rows.offset_rot @ rot_a.T - rows.offset_fixed
    return rows.sign * a


def angular_residuals(window: CoopWindow, xi_a: Array, eta_a: Array, rot_a: Array) -> Array:
    """Angle (rad) between every measured midpoint bearing and the predicted one, cameras 1 then 2."""
    rows1, rows2 = camera_rows(window)
    out = []
    for rows, rot in ((rows1, np.eye(3)), (rows2, rot_a)):
        if rows is None:
            continue
        ray = predicted_rays(rows, xi_a, eta_a, rot_a)
        meas = rows.direction @ rot.T
        sin = np.sqrt(np.einsum("ni,ni->n", *(2 * (cross(ray, meas),))))
        out.append(np.arctan2(sin, np.einsum("ni,ni->n", ray, meas)))
    return np.concatenate(out)


def residual_rms(window: CoopWindow, xi_a: Array, eta_a: Array, rot_a: Array) -> float:
    """RMS midpoint bearing-angle residual (rad): the cost every candidate is ranked by."""
    r = angular_residuals(window, xi_a, eta_a, rot_a)
    return float(np.sqrt(np.mean(r * r))) if r.size else float("nan")


def procrustes_rotation(nu: Array, mu: Array, weights: Array) -> tuple[Array, float]:
    """``R = argmin sum w_j |R nu_j + mu_j|^2`` over SO(3) (weighted Kabsch); returns (R, s2/s1).

    The second value is the ratio of the second to the first singular value of the weighted
    cross-covariance: near 0 when all pairs are collinear (rotation about their axis unobservable).
    """
    m = (weights[:, None] * (-mu)).T @ nu
    u, s, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = u @ np.diag([1.0, 1.0, d]) @ vt
    return rot, float(s[1] / s[0]) if s[0] > 0 else 0.0


def solve_translation(window: CoopWindow, rot_a: Array, reweight: int = 2,
                      angular: bool = True, both_cameras: bool = True) -> tuple[Array, Array, float]:
    """(xi_A, eta_A) with R_A fixed, lambda eliminated by projection.

    Every midpoint bearing d (mu_j, or R_A nu_j for camera 2) gives ``(I - d d^T)(xi_A + eta_A t + R_A o - f) = 0``
    (``o``/``f`` = offset_rot / offset_fixed). With ``angular`` the rows are divided by ``sigma_j lambda_j``
    (``lambda_j`` from the previous pass, ``reweight`` passes), which turns the algebraic residual in metres
    into the bearing angle; without it this is the paper's unweighted algebraic least squares.
    ``both_cameras=False`` uses camera 1's rows only (eq. 7 of Sigma_Lin).
    Returns (xi_A, eta_A, condition number of the column-equilibrated 2n x 6 system).
    """
    rows1, rows2 = camera_rows(window)
    if not both_cameras:
        rows2 = None
    dirs, times, rhs_vec, sig = [], [], [], []
    for rows, rot in ((rows1, np.eye(3)), (rows2, rot_a)):
        if rows is None:
            continue
        dirs.append(rows.direction @ rot.T)
        times.append(rows.times)
        rhs_vec.append(rows.offset_fixed - rows.offset_rot @ rot_a.T)
        sig.append(rows.sigma)
    d = np.concatenate(dirs)
    t = np.concatenate(times)
    f = np.concatenate(rhs_vec)
    sigma = np.concatenate(sig)
    sigma = np.where(sigma > 0, sigma, 1.0)
    basis_t = np.swapaxes(tangent_basis(d), 1, 2)  # (n,2,3): E^T a is the projected residual
    design = np.concatenate([basis_t, basis_t * t[:, None, None]], axis=2)  # (n,2,6)
    target = np.einsum("nia,na->ni", basis_t, f)
    weights = np.ones(len(t))
    xi = eta = np.zeros(3)
    cond = float("inf")
    for it in range(reweight + 1 if angular else 1):
        if it > 0:
            lam = np.abs(np.einsum("ni,ni->n", d, xi + np.outer(t, eta) - f))
            lam = np.maximum(lam, 1e-3 * max(float(np.median(lam)), 1e-9))
            weights = 1.0 / (sigma * lam)
        elif angular:
            weights = 1.0 / sigma
        a = (design * weights[:, None, None]).reshape(-1, 6)
        b = (target * weights[:, None]).ravel()
        from vifuse_cli.solvers.coop_linear import scaled_lstsq

        x, c = scaled_lstsq(a, b, condition=(it == (reweight if angular else 0)))
        xi, eta = x[:3], x[3:]
        cond = float(c)
    return xi, eta, cond


def nonaffine_rms(times: Array, disp: Array) -> float:
    """RMS (m) of ``disp`` (n,3) after removing its best affine fit in time (zero = no acceleration)."""
    if len(times) < 3:
        return 0.0
    basis = np.stack([np.ones_like(times), times], axis=1)
    coef, *_ = np.linalg.lstsq(basis, disp, rcond=None)
    resid = disp - basis @ coef
    return float(np.sqrt(np.mean(np.sum(resid * resid, axis=1))))


def count_status(window: CoopWindow, need: int = MIN_BEARINGS) -> str | None:
    """'too few bearings: n (need m)' or None."""
    n = len(window.cam1) + (len(window.cam2) if window.cam2 is not None else 0)
    if n < need:
        return f"too few bearings: {n} (need {need})"
    return None


def scale_signal(window: CoopWindow, xi_a: Array, eta_a: Array, rot_a: Array) -> tuple[float, float]:
    """(scale signal-to-noise ratio, angular scale signal in rad) for MOM 2019 Property 1.

    The scale is observable only through the relative motion that is not constant-velocity:
    ``d(t) = R_A beta_2 - beta_1`` minus its affine fit. Its RMS divided by the mean distance is the
    bearing angle by which a wrong scale would show; times sqrt(n) / sigma it is a signal-to-noise ratio.
    """
    rows1, _ = camera_rows(window)
    imu = window.cam1.imu
    assert imu.beta_2 is not None
    disp = imu.beta_2 @ rot_a.T - imu.beta_1
    ray = predicted_rays(rows1, xi_a, eta_a, rot_a)
    dist = np.sqrt(np.einsum("ni,ni->n", ray, ray))
    mean_dist = float(np.mean(dist)) if len(dist) else 0.0
    if mean_dist < 1e-6:  # the solution collapsed to zero scale: nothing fixes it (no signal)
        return 0.0, 0.0
    signal = nonaffine_rms(rows1.times, disp) / max(mean_dist, 1e-12)
    n = len(rows1) + (len(window.cam2) if window.cam2 is not None else 0)
    sigma = float(np.median(rows1.sigma)) if len(rows1) else 0.0
    noise = max(sigma, 1e-12) / np.sqrt(max(n, 1))
    return signal / noise, signal


def collinearity_signal(directions: Array, sigma: float) -> tuple[float, float]:
    """(signal-to-noise ratio, angular spread in rad) of a set of unit directions (Property 2).

    The spread is the square root of the second eigenvalue of the directions' second-moment matrix;
    zero when they are all parallel.
    """
    n = len(directions)
    if n < 2:
        return 0.0, 0.0
    ev = np.linalg.eigvalsh(directions.T @ directions / n)
    spread = float(np.sqrt(max(ev[1], 0.0)))
    return spread * np.sqrt(n) / max(sigma, 1e-12), spread


def finish(window: CoopWindow, xi_a: Array, eta_a: Array, rot_a: Array, method: str,
           candidate_costs: list[float] | None = None, condition_number: float | None = None,
           covariance: Array | None = None, status: str | None = None, extra: dict | None = None,
           residual: float | None = None) -> Solution:
    """State at t_ref, residual RMS, Property 1 check; returns the :class:`Solution`."""
    info = dict(extra or {})
    info["method"] = method
    info.setdefault("xi_a", np.asarray(xi_a, float))
    info.setdefault("eta_a", np.asarray(eta_a, float))
    info.setdefault("rot_a", np.asarray(rot_a, float))
    if not (np.all(np.isfinite(xi_a)) and np.all(np.isfinite(eta_a)) and np.all(np.isfinite(rot_a))):
        return Solution(status="solver failed: non-finite solution", extra=info)
    res = residual_rms(window, xi_a, eta_a, rot_a) if residual is None else residual
    snr, signal = scale_signal(window, xi_a, eta_a, rot_a)
    info["scale_snr"] = snr
    info["scale_signal_rad"] = signal
    p, v, r = coop_state_at_reference(window.reference, xi_a, eta_a, rot_a)
    if status is None and snr < SCALE_SNR_MIN:
        status = f"no relative acceleration: scale signal-to-noise {snr:.2g} (Property 1)"
    if status is None:
        status = consistency_status(window, res)
    sol = Solution(status=status or "ok", position=p, velocity=v, rotation=r,
                   candidate_costs=list(candidate_costs if candidate_costs is not None else [res]),
                   residual_rms_rad=res, covariance=covariance, condition_number=condition_number, extra=info)
    if sol.status.startswith("no relative acceleration"):
        sol.position = sol.velocity = None  # the scale is not trustworthy; R still is
        sol.covariance = None
    return sol


def consistency_status(window: CoopWindow, residual_rms_rad: float) -> str | None:
    """``inconsistent: ...`` when the residual RMS is far above what the bearings' sigmas predict, else None.

    A bearing angle error with standard deviation sigma per axis has RMS sqrt(2) sigma; a ratio above
    MAX_RESIDUAL_SCALE means gross outliers (wrong blob pairings) or a wrong solution, not noise.
    """
    sig = [np.broadcast_to(np.asarray(c.sigma_rad, float), (len(c),)) for c in (window.cam1, window.cam2)
           if c is not None and len(c)]
    if not sig or not np.isfinite(residual_rms_rad):
        return None
    sigma = float(np.median(np.concatenate(sig)))
    if sigma <= 0:
        return None
    ratio = residual_rms_rad / (np.sqrt(2.0) * sigma)
    if ratio > MAX_RESIDUAL_SCALE:
        return (f"inconsistent: residual RMS {residual_rms_rad:.3g} rad is {ratio:.3g} x the bearing noise "
                f"(limit {MAX_RESIDUAL_SCALE:g})")
    return None


def skew(v: Array) -> Array:
    """Alias of geometry.hat for stacked vectors."""
    return hat(v)
