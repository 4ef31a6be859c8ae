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

Statuses (every cooperative method): ``ok`` or ``snake_case_code: detail`` with the number behind it;
the code is what a table groups by (``status.split(":")[0]``):

- ``too_few_bearings: 3 (need 5)`` (also ``... camera-1 bearings (need 8)`` for C)
- ``no_relative_acceleration: scale SNR 0.8 (Property 1)`` / ``...: Sigma_Lin condition number 3e+07 (Property 1)``
  / ``...: relative motion 0.002 m beyond constant velocity = 0.4 x the IMU noise (Property 1)`` (the IMUs
  alone: a closed form collapsed toward zero scale passes the bearing-based scale SNR by its small distances)
  (P and V withheld, R kept)
- ``collinear_bearings: angular spread ... rad, signal-to-noise ...`` (Property 2 / camera-1 rays)
- ``no_synchronized_pairs: 0 (need 2)`` (separated)
- ``model_error: residual RMS ... = ... x the bearing noise (limit 20), within this method's approximation
  (~... rad: midpoint of tags ..., eq. 9 takes pair rays as antiparallel ...)`` (closed forms with lever arms)
- ``inconsistent: ...`` (outliers or a wrong solution), ``degenerate: ...`` (analytic), ``solver_failed: ...``
- windows the window stage rejected: ``<its code>: <its detail> (window stage)`` (solvers/dataset.py)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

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
    k = tags.shape[0]
    return np.add.reduce(tags, 0) / k if k else np.zeros(3)  # (what ndarray.mean computes, without its overhead)


def _sigma_vector(obs: CameraObservations) -> Array:
    """The camera's bearing sigmas as an (n,) float array (a scalar or list broadcast)."""
    sig = obs.sigma_rad
    n = obs.bearings.shape[0]
    if isinstance(sig, np.ndarray) and sig.dtype == np.float64 and sig.shape == (n,):
        return sig
    return np.broadcast_to(np.asarray(sig, float), (n,))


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


def _rotate_offset(rot: Array, offset: Array) -> Array | None:
    """``rot @ offset`` for stacked rotations (n, 3, 3) and one vector (3,); None when the offset is zero."""
    if not offset.any():
        return None
    return (rot.reshape(-1, 3) @ offset).reshape(-1, 3)


def _plus(base: Array, add: Array | None) -> Array:
    return base if add is None else base + add


def _camera_rows(window: CoopWindow) -> tuple[CameraRows, CameraRows | None]:
    c1 = window.cam1
    imu = c1.imu
    assert imu.rot_2 is not None and imu.beta_2 is not None
    mu = np.einsum("nij,nj->ni", imu.rot_1, c1.bearings)
    u = _plus(imu.beta_2, _rotate_offset(imu.rot_2, _mean_tag(c1)))
    v = _plus(imu.beta_1, _rotate_offset(imu.rot_1, np.asarray(c1.camera_centre, float)))
    rows1 = CameraRows(imu.times, mu, u, v, _sigma_vector(c1), 1.0)
    if window.cam2 is None or len(window.cam2) == 0:
        return rows1, None
    c2 = window.cam2
    imu2 = c2.imu
    assert imu2.rot_2 is not None and imu2.beta_2 is not None
    nu = np.einsum("nij,nj->ni", imu2.rot_2, c2.bearings)
    w = _plus(imu2.beta_2, _rotate_offset(imu2.rot_2, np.asarray(c2.camera_centre, float)))
    z = _plus(imu2.beta_1, _rotate_offset(imu2.rot_1, _mean_tag(c2)))
    rows2 = CameraRows(imu2.times, nu, w, z, _sigma_vector(c2), -1.0)
    return rows1, rows2


def median(values: Array) -> float:
    """Median of a 1-d array (sort-based: np.median's overhead dominates on small inputs)."""
    s = np.sort(values, axis=None)
    n = s.shape[0]
    return float(0.5 * (s[(n - 1) // 2] + s[n // 2])) if n else float("nan")


def det3(m: Array) -> float:
    """Determinant of one 3 x 3 matrix by its cofactor expansion (Python floats: cheaper than a LAPACK call)."""
    (a, b, c), (d, e, f), (g, h, k) = m.tolist()
    return a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g)


def project_rotation(matrix: Array) -> Array:
    """Closest rotation(s) in the Frobenius norm (SVD, determinant +1); (..., 3, 3). LAPACK directly for one."""
    if matrix.ndim == 2:
        u, _, vt, info = lapack.dgesvd(matrix)
        if info != 0:
            raise np.linalg.LinAlgError(f"SVD did not converge (dgesvd info {info})")
        # the sign from the orthogonal factors (each det +-1), not from det(matrix): near rank 2 (one camera,
        # weak excitation) the latter is rounding noise and a wrong sign gives a reflection
        if det3(u) * det3(vt) < 0:
            u[:, 2] = -u[:, 2]
        return u @ vt
    u, _, vt = np.linalg.svd(matrix)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    return u @ vt


def tangent_basis(d: Array) -> Array:
    """Orthonormal bases (..., 3, 2) of the planes normal to unit vectors ``d`` (..., 3)."""
    helper = np.where(np.abs(d[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = unit(cross(d, np.broadcast_to(helper, d.shape)))
    e2 = cross(d, e1)
    return np.stack([e1, e2], axis=-1)


def has_lever_arms(window: CoopWindow) -> bool:
    """True when a camera centre or the tags' midpoint is off the body origin."""
    cams = [window.cam1] if window.cam2 is None else [window.cam1, window.cam2]
    return any(np.asarray(c.camera_centre).any() or _mean_tag(c).any() for c in cams)


def predicted_rays(rows: CameraRows, xi_a: Array, eta_a: Array, rot_a: Array) -> Array:
    """Rays in N1 that ``rows.sign * R_A^(cam2) direction`` should be parallel to; (n, 3)."""
    a = xi_a + np.outer(rows.times, eta_a) + rows.offset_rot @ rot_a.T - rows.offset_fixed
    return rows.sign * a


def residual_terms(window: CoopWindow, xi_a: Array, eta_a: Array, rot_a: Array) -> tuple[Array, float]:
    """(angle in rad between every measured midpoint bearing and the predicted one, cameras 1 then 2;
    mean predicted camera-1 distance in m) in one pass (the distance feeds :func:`scale_signal`)."""
    rows1, rows2 = camera_rows(window)
    out = []
    mean_dist = 0.0
    for rows, rot in ((rows1, np.eye(3)), (rows2, rot_a)):
        if rows is None:
            continue
        ray = predicted_rays(rows, xi_a, eta_a, rot_a)
        meas = rows.direction if rows.sign > 0 else rows.direction @ rot.T
        dist = np.sqrt(np.einsum("ni,ni->n", ray, ray))
        if rows.sign > 0 and len(dist):
            mean_dist = float(dist.mean())
        diff = ray / dist[:, None] - meas  # chord between unit vectors: accurate down to 1e-16 rad
        out.append(2.0 * np.arcsin(np.minimum(0.5 * np.sqrt(np.einsum("ni,ni->n", diff, diff)), 1.0)))
    return (out[0] if len(out) == 1 else np.concatenate(out)), mean_dist


def angular_residuals(window: CoopWindow, xi_a: Array, eta_a: Array, rot_a: Array) -> Array:
    """Angle (rad) between every measured midpoint bearing and the predicted one, cameras 1 then 2."""
    return residual_terms(window, xi_a, eta_a, rot_a)[0]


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


def cholesky_solve(normal: Array, rhs: Array, keep_factor: bool = False) -> tuple:
    """Jacobi-equilibrated Cholesky solve of one SPD system (LAPACK directly: small systems).

    Returns (x, reciprocal 1-norm condition estimate of the equilibrated matrix, ``dpocon``), with
    ``keep_factor`` also (upper Cholesky factor of the equilibrated matrix, equilibration d). Raises
    LinAlgError when the equilibrated matrix is not numerically positive definite.
    """
    diag = normal.diagonal()
    if not np.all(diag > 0):
        raise np.linalg.LinAlgError("zero column in the normal matrix")
    d = 1.0 / np.sqrt(diag)
    scaled = normal * d[:, None] * d[None, :]
    factor, info = lapack.dpotrf(scaled)
    if info != 0:
        raise np.linalg.LinAlgError(f"normal matrix not positive definite (dpotrf info {info})")
    x, _ = lapack.dpotrs(factor, rhs * d)
    rcond, _ = lapack.dpocon(factor, float(np.abs(scaled).sum(axis=0).max()))
    if keep_factor:
        return x * d, float(rcond), factor, d
    return x * d, float(rcond)


def projected_normal(d: Array, phi: Array, f: Array, weights: Array | None = None) -> tuple[Array, Array]:
    """Normal equations of ``sum_j w_j^2 |(I - d_j d_j^T)(X phi_j - f_j)|^2`` over ``x = vec(X)`` (X: 3 x p, row-major).

    ``d`` (..., n, 3) unit directions, ``phi`` (..., n, p), ``f`` (..., n, 3). The matrix is
    ``I3 (x) sum w^2 phi phi^T - W^T W`` with ``W_j = w_j vec(d_j phi_j^T)`` and the right-hand side
    ``vec(sum w_j^2 (P_j f_j) phi_j^T)`` (lambda eliminated by the projection; see coop_linear).
    Returns (N (..., 3p, 3p), rhs (..., 3p)).
    """
    n, p = phi.shape[-2], phi.shape[-1]
    lead = phi.shape[:-2]
    s = np.einsum("...i,...i->...", d, f)
    if weights is not None:
        phi = phi * weights[..., None]
        f = f * weights[..., None]
        s = s * weights
    w_rows = (d[..., :, None] * phi[..., None, :]).reshape(lead + (n, 3 * p))
    w_t = np.swapaxes(w_rows, -1, -2)
    gram = np.swapaxes(phi, -1, -2) @ phi
    normal = -(w_t @ w_rows)
    blocks = normal.reshape(lead + (3, p, 3, p))
    for a in range(3):
        blocks[..., a, :, a, :] += gram
    rhs = (np.swapaxes(f, -1, -2) @ phi).reshape(lead + (3 * p,)) - (w_t @ s[..., None])[..., 0]
    return normal, rhs


def projected_lstsq(d: Array, phi: Array, f: Array, weights: Array | None = None) -> Array:
    """The least squares of :func:`projected_normal` from its explicit rows ``w_j E_j^T (X phi_j - f_j)``
    (``E_j`` a basis of the plane normal to ``d_j``), column-equilibrated, minimum norm if rank deficient."""
    basis_t = np.swapaxes(tangent_basis(d), -1, -2)  # (n, 2, 3)
    n, p = phi.shape
    a = (basis_t[:, :, :, None] * phi[:, None, None, :]).reshape(2 * n, 3 * p)
    b = np.einsum("nia,na->ni", basis_t, f).reshape(2 * n)
    if weights is not None:
        a = a * np.repeat(weights, 2)[:, None]
        b = b * np.repeat(weights, 2)
    scale = np.sqrt(np.einsum("ij,ij->j", a, a))
    scale = np.where(scale > 0, scale, 1.0)
    return np.linalg.lstsq(a / scale, b, rcond=None)[0] / scale


def solve_translation(window: CoopWindow, rot_a: Array, reweight: int = 2,
                      angular: bool = True, both_cameras: bool = True) -> tuple[Array, Array, float]:
    """(xi_A, eta_A) with R_A fixed, lambda eliminated by projection.

    Every midpoint bearing d (mu_j, or R_A nu_j for camera 2) gives ``(I - d d^T)(xi_A + eta_A t + R_A o - f) = 0``
    (``o``/``f`` = offset_rot / offset_fixed). With ``angular`` the rows are divided by ``sigma_j lambda_j``
    (``lambda_j`` from the previous pass, ``reweight`` passes), which turns the algebraic residual in metres
    into the bearing angle; without it this is the paper's unweighted algebraic least squares.
    ``both_cameras=False`` uses camera 1's rows only (eq. 7 of Sigma_Lin). Solved by the 6 x 6 normal
    equations (:func:`projected_normal`, times centred). Returns (xi_A, eta_A, condition number of the
    column-equilibrated 2n x 6 system, ``sqrt(1 / rcond)`` of its normal matrix).
    """
    rows1, rows2 = camera_rows(window)
    if not both_cameras:
        rows2 = None
    if rows2 is None:
        d, t, sig = rows1.direction, rows1.times, rows1.sigma
        f = rows1.offset_fixed - rows1.offset_rot @ rot_a.T
    else:
        d = np.concatenate([rows1.direction, rows2.direction @ rot_a.T])
        t = np.concatenate([rows1.times, rows2.times])
        f = np.concatenate([rows1.offset_fixed, rows2.offset_fixed]) - \
            np.concatenate([rows1.offset_rot, rows2.offset_rot]) @ rot_a.T
        sig = np.concatenate([rows1.sigma, rows2.sigma])
    sigma = np.where(sig > 0, sig, 1.0)
    tbar = float(t.mean())
    phi = np.empty((len(t), 2))
    phi[:, 0] = 1.0
    phi[:, 1] = t - tbar
    weights = 1.0 / sigma if angular else None
    xi = eta = np.zeros(3)
    rcond = 0.0
    for it in range(reweight + 1 if angular else 1):
        if it > 0:
            lam = np.abs(np.einsum("ni,ni->n", d, xi + np.outer(t, eta) - f))
            lam = np.maximum(lam, 1e-3 * max(median(lam), 1e-9))
            weights = 1.0 / (sigma * lam)
        normal, rhs = projected_normal(d, phi, f, weights)
        try:
            y, rcond = cholesky_solve(normal, rhs)
        except np.linalg.LinAlgError:
            rcond = 0.0
        if rcond < 1e-6:  # ill-conditioned: QR / SVD of the explicit projected rows (same least squares)
            y = projected_lstsq(d, phi, f, weights)
        eta = y[1::2]
        xi = y[0::2] - eta * tbar
    return xi, eta, (float(np.sqrt(1.0 / rcond)) if rcond > 0 else float("inf"))


def nonaffine_rms(times: Array, disp: Array) -> float:
    """RMS (m) of ``disp`` (n,3) after removing its best affine fit in time (zero = no acceleration)."""
    if len(times) < 3:
        return 0.0
    return float(nonaffine_rms_batch(times, disp))


def nonaffine_rms_batch(times: Array, disp: Array) -> Array:
    """:func:`nonaffine_rms` over leading batch dimensions: times (..., n), disp (..., n, 3); closed form."""
    tc = times - times.mean(axis=-1, keepdims=True)
    dc = disp - disp.mean(axis=-2, keepdims=True)
    slope = np.einsum("...n,...ni->...i", tc, dc) / np.maximum(np.einsum("...n,...n->...", tc, tc), 1e-300)[..., None]
    resid = dc - tc[..., None] * slope[..., None, :]
    return np.sqrt(np.einsum("...ni,...ni->...", resid, resid) / times.shape[-1])


def count_status(window: CoopWindow, need: int = MIN_BEARINGS) -> str | None:
    """'too_few_bearings: n (need m)' or None."""
    n = len(window.cam1) + (len(window.cam2) if window.cam2 is not None else 0)
    if n < need:
        return f"too_few_bearings: {n} (need {need})"
    return None


def scale_signal(window: CoopWindow, xi_a: Array, eta_a: Array, rot_a: Array,
                 mean_distance: float | None = None) -> tuple[float, float]:
    """(scale signal-to-noise ratio, angular scale signal in rad) for MOM 2019 Property 1.

    The scale is observable only through the relative motion that is not constant-velocity:
    ``d(t) = R_A beta_2 - beta_1`` minus its affine fit. Its RMS divided by the mean distance is the
    bearing angle by which a wrong scale would show; times sqrt(n) / sigma it is a signal-to-noise ratio.
    ``mean_distance`` (the mean predicted camera-1 distance) when the caller has it (:func:`residual_terms`).
    """
    return _scale_terms(window, xi_a, eta_a, rot_a, mean_distance)[:2]


def _scale_terms(window: CoopWindow, xi_a: Array, eta_a: Array, rot_a: Array,
                 mean_distance: float | None = None) -> tuple[float, float, float | None]:
    """:func:`scale_signal` and the non-affine RMS of ``d(t)`` in m it is made of (None when not computed)."""
    rows1, _ = camera_rows(window)
    imu = window.cam1.imu
    assert imu.beta_2 is not None
    disp = imu.beta_2 @ rot_a.T - imu.beta_1
    if mean_distance is None:
        ray = predicted_rays(rows1, xi_a, eta_a, rot_a)
        mean_dist = float(np.sqrt(np.einsum("ni,ni->n", ray, ray)).mean()) if len(ray) else 0.0
    else:
        mean_dist = mean_distance
    if mean_dist < 1e-6:  # the solution collapsed to zero scale: nothing fixes it (no signal)
        return 0.0, 0.0, None
    nonaffine_m = nonaffine_rms(rows1.times, disp)
    signal = nonaffine_m / max(mean_dist, 1e-12)
    n = len(rows1) + (len(window.cam2) if window.cam2 is not None else 0)
    sigma = median(rows1.sigma) if len(rows1) else 0.0
    noise = max(sigma, 1e-12) / np.sqrt(max(n, 1))
    return signal / noise, signal, nonaffine_m


def imu_motion_snr(window: CoopWindow, rot_a: Array, signal_m: float | None = None) -> tuple[float, float]:
    """(signal-to-noise ratio, signal in m) of the relative acceleration as the IMUs alone see it (Property 1).

    The signal is the non-affine RMS of ``d(t) = R_A beta_2 - beta_1`` in metres (as :func:`scale_signal`,
    not divided by an estimated distance); the noise is the RMS position error the window's stated IMU
    noise puts into it (:func:`imu_error_rad` at unit distance). Independent of the estimated scale, so a
    closed form that collapsed toward zero scale (the pitfall of DESIGN.md: with no relative acceleration
    every scale fits the bearings, and the least squares prefers the smallest) cannot pass it by its own
    small distances. ``inf`` when the window states no IMU noise (noise-free inputs). ``signal_m``: that
    non-affine RMS when the caller computed it already (at the camera-1 times, for this ``rot_a``).
    """
    noise_m = imu_error_rad(window, 1.0)
    imu = window.cam1.imu
    if not noise_m > 0 or imu.beta_2 is None:
        return float("inf"), float("nan")
    if signal_m is None:
        signal_m = nonaffine_rms(np.asarray(window.cam1.times, float), imu.beta_2 @ np.asarray(rot_a).T - imu.beta_1)
    return signal_m / noise_m, signal_m


def imu_motion_snr_batch(windows: list[CoopWindow], times: Array, disp: Array, valid: Array | None = None
                         ) -> tuple[Array, Array]:
    """:func:`imu_motion_snr` of many windows at once: ``times`` (B, n) their camera-1 times, ``disp`` (B, n, 3)
    ``R_A beta_2 - beta_1`` there, ``valid`` (B, n) the entries that are bearings (not padding; None = all).
    Returns (signal-to-noise ratio, signal in m), each (B,)."""
    nb, n = times.shape
    coef = np.array([imu_variance_coefficients(w) for w in windows]).reshape(nb, 3)
    if valid is None:
        count = np.full(nb, n)
        signal = nonaffine_rms_batch(times, disp) if n >= 3 else np.zeros(nb)
        t2 = times * times
        var = t2 * times * (coef[:, 0:1] + t2 * (coef[:, 1:2] + t2 * coef[:, 2:3]))
        var_sum = np.add.reduce(var, 1)
    else:
        m = valid.astype(float)
        count = np.add.reduce(m, 1)
        c = np.maximum(count, 1.0)
        tc = times - (np.add.reduce(m * times, 1) / c)[:, None]
        dc = disp - (np.einsum("bn,bni->bi", m, disp) / c[:, None])[:, None, :]
        tcm = tc * m
        slope = np.einsum("bn,bni->bi", tcm, dc) / np.maximum(np.add.reduce(tcm * tc, 1), 1e-300)[:, None]
        resid = dc - tc[..., None] * slope[:, None, :]
        signal = np.where(count >= 3, np.sqrt(np.einsum("bn,bni,bni->b", m, resid, resid) / c), 0.0)
        t2 = times * times
        var = t2 * times * (coef[:, 0:1] + t2 * (coef[:, 1:2] + t2 * coef[:, 2:3]))
        var_sum = np.add.reduce(var * m, 1)
    noise = np.sqrt(var_sum / np.maximum(count, 1)) * (count > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = np.where(noise > 0, signal / np.where(noise > 0, noise, 1.0), np.inf)
    return snr, np.where(noise > 0, signal, np.nan)


def imu_motion_status(snr: float, signal_m: float) -> str | None:
    """``no_relative_acceleration: ...`` when :func:`imu_motion_snr` is below SCALE_SNR_MIN, else None."""
    if snr < SCALE_SNR_MIN:
        return (f"no_relative_acceleration: relative motion {signal_m:.2g} m beyond constant velocity = "
                f"{snr:.2g} x the IMU noise (Property 1)")
    return None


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
           residual: float | None = None, terms: tuple[Array, float] | None = None) -> Solution:
    """State at t_ref, residual RMS, Property 1 check; returns the :class:`Solution`.

    ``terms``: :func:`residual_terms` at this solution when the caller computed them already.
    """
    info = dict(extra or {})
    info["method"] = method
    info.setdefault("xi_a", np.asarray(xi_a, float))
    info.setdefault("eta_a", np.asarray(eta_a, float))
    info.setdefault("rot_a", np.asarray(rot_a, float))
    if not (np.all(np.isfinite(xi_a)) and np.all(np.isfinite(eta_a)) and np.all(np.isfinite(rot_a))):
        return Solution(status="solver_failed: non-finite solution", extra=info)
    angles, mean_dist = residual_terms(window, xi_a, eta_a, rot_a) if terms is None else terms
    res = float(np.sqrt(np.mean(angles * angles))) if residual is None and angles.size else residual
    snr, signal, nonaffine_m = _scale_terms(window, xi_a, eta_a, rot_a, mean_dist)
    info["scale_snr"] = snr
    info["scale_signal_rad"] = signal
    p, v, r = coop_state_at_reference(window.reference, xi_a, eta_a, rot_a)
    if status is None and snr < SCALE_SNR_MIN:
        status = f"no_relative_acceleration: scale SNR {snr:.2g} (Property 1)"
    if status is None:
        imu_snr, imu_signal = imu_motion_snr(window, rot_a, nonaffine_m)  # (the same d(t), computed once)
        info["imu_motion_snr"] = imu_snr
        status = imu_motion_status(imu_snr, imu_signal)
    if status is None:
        status = consistency_status(window, res, mean_dist, method)
    sol = Solution(status=status or "ok", position=p, velocity=v, rotation=r,
                   candidate_costs=list(candidate_costs if candidate_costs is not None else [res]),
                   residual_rms_rad=res, covariance=covariance, condition_number=condition_number, extra=info)
    if sol.status.startswith("no_relative_acceleration"):
        sol.position = sol.velocity = None  # the scale is not trustworthy; R still is
        sol.covariance = None
    return sol


PAIR_METHODS = ("linear", "separated", "linear-weighted")  # use eq. 9 / Property 2 (antiparallel pair rays)


def model_error_rad(window: CoopWindow, mean_distance: float, uses_pairs: bool) -> tuple[float, str]:
    """The angle (rad) by which a method's *model* (not the noise) may miss the midpoint bearings, and why.

    - midpoint bearings: the direction to the tags' midpoint is not the mean of the directions to the
      tags; the difference is of order ``(tag spread / distance)^2`` (second order in the lever), or
      ``tag spread / distance`` when some images saw one tag only (its ray stands in for the midpoint);
    - eq. 9 / Property 2 (``uses_pairs``): the two rays of a synchronized pair are antiparallel only without
      lever arms; they differ by ``(|m_1 - c_1| + |m_2 - c_2|) / distance`` (tag midpoint m, camera centre c);
    - the preintegration taken as exact: :func:`imu_error_rad` (the window's stated IMU noise).
    ``ml`` (per-tag rays, exact lever arms, IMU errors estimated) has none of them.
    """
    if not mean_distance > 0:
        return 0.0, ""
    imu = imu_error_rad(window, mean_distance)
    spread, partial = 0.0, 0
    for cam in (window.cam1, window.cam2):
        if cam is not None and len(np.asarray(cam.target_tags).reshape(-1, 3)) > 1:
            tags = np.asarray(cam.target_tags, float).reshape(-1, 3)
            spread = max(spread, float(np.max(np.linalg.norm(tags - tags.mean(axis=0), axis=1))))
            if cam.tag_bearings is not None:  # images where a tag was missed: the "midpoint" is one tag's ray
                partial += int(np.sum(np.any(~np.isfinite(cam.tag_bearings), axis=(1, 2))))
    # midpoint of the tags vs mean of their rays: second order; a single tag seen: first order
    err = spread / mean_distance if partial else (spread / mean_distance) ** 2
    why = []
    if spread > 0:
        why.append(f"midpoint of tags {spread:.2g} m from their centre" + (f", one tag only in {partial} images"
                                                                            if partial else ""))
    if uses_pairs and window.cam2 is not None and len(window.sync_pairs):
        lever = float(np.linalg.norm(_mean_tag(window.cam2) - np.asarray(window.cam1.camera_centre, float))
                      + np.linalg.norm(_mean_tag(window.cam1) - np.asarray(window.cam2.camera_centre, float)))
        err += lever / mean_distance
        if lever > 0:
            why.append(f"eq. 9 takes pair rays as antiparallel, lever arms {lever:.2g} m")
    if imu > 0:
        why.append(f"IMU noise over the window taken as exact ~{imu:.2g} rad")
    return err + imu, "; ".join(why) + f" at {mean_distance:.2g} m"


def imu_variance_coefficients(window: CoopWindow) -> tuple[float, float, float]:
    """``(a3, a5, a7)`` of the per-axis relative-position variance ``a3 t^3 + a5 t^5 + a7 t^7`` that the window's
    stated IMU noise puts into the preintegrated positions (both agents; see :func:`imu_error_rad`)."""
    g2 = float(window.gravity) ** 2
    a3 = a5 = a7 = 0.0
    for n in (window.noise_1, window.noise_2):
        a3 += n.accel_noise_density ** 2 / 3
        a5 += (n.accel_random_walk ** 2 + g2 * n.gyro_noise_density ** 2) / 20
        a7 += g2 * n.gyro_random_walk ** 2 / 252
    return a3, a5, a7


def imu_error_rad(window: CoopWindow, mean_distance: float) -> float:
    """RMS over the camera-1 bearing times of the relative-position error per axis (/ distance, rad) that the window's
    stated IMU noise (``noise_1``, ``noise_2``: white noise and bias random walks, from tA) puts into the
    preintegrated positions: per agent ``sa^2 t^3/3 + sba^2 t^5/20 + g^2 sg^2 t^5/20 + g^2 sbg^2 t^7/252``
    (accelerometer / gyro white noise and random walks; a gyro error tilts gravity). Constant biases are
    not in the noise model and come on top.
    """
    t = window.cam1.imu.times
    n = t.shape[0]
    if not n or not mean_distance > 0:
        return 0.0
    a3, a5, a7 = imu_variance_coefficients(window)
    t2 = t * t
    var = t2 * t * (a3 + t2 * (a5 + a7 * t2))
    return math.sqrt(float(np.add.reduce(var)) / n) / mean_distance


def consistency_status(window: CoopWindow, residual_rms_rad: float, mean_distance: float = 0.0,
                       method: str = "") -> str | None:
    """``inconsistent: ...`` when the residual RMS is far above what the bearings' sigmas predict, else None.

    A bearing angle error with standard deviation sigma per axis has RMS sqrt(2) sigma; a ratio above
    MAX_RESIDUAL_SCALE means gross outliers (wrong blob pairings), a wrong solution, or a model error of the
    method. When the residual stays within that noise allowance plus the method's own model error
    (:func:`model_error_rad`: midpoint bearings, eq. 9 with lever arms: a bias, added, not scaled) the
    status is ``model_error: ...`` instead, saying so: the residual is explained by that approximation.
    """
    sig = [np.broadcast_to(np.asarray(c.sigma_rad, float), (len(c),)) for c in (window.cam1, window.cam2)
           if c is not None and len(c)]
    if not sig or not np.isfinite(residual_rms_rad):
        return None
    sigma = median(sig[0] if len(sig) == 1 else np.concatenate(sig))
    if sigma <= 0:
        return None
    ratio = residual_rms_rad / (np.sqrt(2.0) * sigma)
    if ratio <= MAX_RESIDUAL_SCALE:
        return None
    detail = f"residual RMS {residual_rms_rad:.3g} rad = {ratio:.3g} x the bearing noise (limit {MAX_RESIDUAL_SCALE:g})"
    if method == "ml":  # per-tag rays, exact lever arms, IMU errors estimated: no approximation to allow for
        return f"inconsistent: {detail}; outliers or a wrong solution"
    model, why = model_error_rad(window, mean_distance, method in PAIR_METHODS)
    if model > 0 and residual_rms_rad <= MAX_RESIDUAL_SCALE * np.sqrt(2.0) * sigma + model:
        return (f"model_error: {detail}, within this method's approximation (~{model:.2g} rad: {why}); "
                "ml models the tags, lever arms and IMU errors")
    return f"inconsistent: {detail}; outliers or a wrong solution"


def skew(v: Array) -> Array:
    """Alias of geometry.hat for stacked vectors."""
    return hat(v)
