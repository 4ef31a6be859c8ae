"""Is the ML answer the only one the data allow? A multi-start profile check of the cooperative ML estimate.

The covariance ``coop_ml.solve_ml`` reports is the inverse Gauss-Newton Hessian at its minimum: a local
statement. It is right when the cost is close to quadratic over the region it describes, and it says
nothing about other minima. Both fail on weakly excited windows whose relative rotation is not fixed by
synchronized antiparallel ray pairs (MOM 2019 Property 2), i.e. one camera or unsynchronized cameras:

- the heading of ``R_A`` about gravity is then seen only through the relative horizontal specific force
  (``R_A beta_2 - beta_1``) and through the lever arms of the observed tags; two tags symmetric about the body
  origin look the same after a half turn (the tag-to-ray assignment is resolved by the data), so with little
  horizontal acceleration of the observed drone a mirror solution fits as well;
- the scale and the velocity along the line of sight are seen only through the part of the relative
  acceleration that constant accelerometer biases cannot explain (Property 1 with bias unknowns); when ML
  estimates the biases and that part is small, the cost has a long flat valley along the line of sight.

The check (:func:`ambiguity_check`) re-minimizes the same negative log-likelihood from distinct starts that do
not depend on the ML answer's basin (the answer flipped by a half turn about gravity and about each body axis
of B2, the heading sweep of :func:`coop_ml.yaw_sweep_starts`, the other methods' closed forms) and compares
the minima it reaches with the reported one:

- the likelihood-ratio (profile) confidence region of the 9 state unknowns at level ``LEVEL`` is
  ``cost - cost_min <= chi2_9(LEVEL)`` (times the a posteriori variance factor when it exceeds 1,
  quasi-likelihood); the region the reported covariance describes at the same level is the Mahalanobis
  ellipsoid ``d^T Cov^-1 d <= chi2_9(LEVEL)``;
- a distinct minimum inside the first and outside the second contradicts the reported covariance: the window
  gets ``ambiguous: ...`` with both numbers (cost excess and Mahalanobis distance) and the state difference.

The cost here is an independent implementation of the ML model (:class:`RayModel`): per-tag rays with the
tag assignment resolved per image, lever arms and camera offsets exact, each camera at its own times, and,
when ML estimated them, each drone's constant accelerometer bias with the same zero-mean prior
(``b_i = sigma_b z_i``, cost ``+ |z|^2``) entering the preintegration as ``-G_i b_i``
(:func:`coop_ml.bias_integrals`). It does not model the IMU white noise and bias walks that ML adds as further
unknowns (coop_imu_modes): without them the cost is stiffer, so its minima are at least as well separated as
ML's and the check errs toward ``ok``. Unknowns ``(xi_A, eta_A, dphi, z_1, z_2)`` with ``R_A <- exp([dphi]x) R_A``
as in coop_ml; Levenberg-Marquardt with central-difference Jacobians evaluated in one batched pass.

Pure functions, no I/O. Called by ``coop.solve_coop_window`` after ``ml`` through its public result only.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from vifuse_cli.geometry import hat, so3_exp, so3_log
from vifuse_cli.solvers.coop_common import tangent_basis
from vifuse_cli.solvers.coop_ml import (
    ACCEL_BIAS_PRIOR_SIGMA,
    OUTLIER_CHI2,
    SIGMA_FLOOR,
    bias_integrals,
    start_unknowns,
    yaw_sweep_starts,
)
from vifuse_cli.solvers.problem import CameraObservations, CoopWindow, Preintegrated, Solution

Array = NDArray[np.float64]

#: confidence level of both regions compared (profile likelihood and reported covariance)
LEVEL = 0.99
STATE_DOF = 9  # (P, V, rotation): the bias unknowns are profiled out in both regions
CHI2_STATE = float(chi2.ppf(LEVEL, STATE_DOF))  # 21.67
#: two minima are the same when they are closer than this (squared Mahalanobis distance in the information of
#: the better one): the quadratic model holds within a few sigma, distinct basins are far apart
SAME_MINIMUM = 1.0
MAX_ITERATIONS = 60
START_SEPARATION = np.radians(5.0)  # starts closer than this in rotation to one tried already are skipped
# an accepted LM step lowering the cost by less than this fraction, or this much (in chi-square units: far below the
# limits compared, ~20), ends the iteration
RELATIVE_DECREASE = 1e-10
ABSOLUTE_DECREASE = 1e-4


# ----------------------------------------------------------------------------- the cost model
@dataclass(frozen=True)
class CameraRays:
    """One camera's rays grouped by image: ``m`` images, ``k`` ray slots (NaN-free, ``valid`` marks them).

    ``camera`` 1 (in B1, toward B2's tags) or 2 (in B2, toward B1's). Per image: ``times`` (m,), both drones'
    preintegrated rotation / double integral and bias integral ``G`` at that time, ``bearing`` (m, k, 3) and
    ``basis`` (m, k, 3, 2) in the observing body frame, ``sigma`` (m,). ``tags`` (t, 3) in the observed body,
    ``centre`` (3,) the observing camera's centre.
    """

    camera: int
    times: Array
    rot_1: Array
    rot_2: Array
    beta_1: Array
    beta_2: Array
    g_1: Array
    g_2: Array
    bearing: Array
    basis: Array
    valid: NDArray[np.bool_]
    sigma: Array
    tags: Array
    centre: Array
    permutations: NDArray[np.int64]  # (P, k): ray slot j sees tag permutations[p, j]


@dataclass(frozen=True)
class RayModel:
    """The bearing-angle negative log-likelihood of one window (see the module docstring)."""

    cameras: tuple[CameraRays, ...]
    bias_sigma: float | None  # None: biases not unknowns (taken as zero, like ML without bias unknowns)

    @property
    def n_params(self) -> int:
        return 9 if self.bias_sigma is None else 15

    @property
    def n_rays(self) -> int:
        return int(sum(int(c.valid.sum()) for c in self.cameras))


def _bias_grid(window: CoopWindow) -> tuple[Array, Array, Array]:
    """(grid times, G_1, G_2) of :func:`coop_ml.bias_integrals` on the window's bearing times, t_ref and 0 (the
    grid coop_ml's bias unknowns use)."""
    parts: list[Preintegrated] = [window.cam1.imu, window.reference]
    if window.cam2 is not None:
        parts.append(window.cam2.imu)
    times = np.concatenate([[0.0]] + [p.times for p in parts])
    rot_1 = np.concatenate([np.eye(3)[None]] + [p.rot_1 for p in parts])
    rot_2 = np.concatenate([np.eye(3)[None]] + [p.rot_2 for p in parts])  # type: ignore[list-item]
    grid, first = np.unique(times, return_index=True)
    _, g_1 = bias_integrals(grid, rot_1[first])
    _, g_2 = bias_integrals(grid, rot_2[first])
    return grid, g_1, g_2


def _camera_rays(obs: CameraObservations, camera: int, grid: Array, g_1: Array, g_2: Array) -> CameraRays | None:
    n = len(obs)
    if n == 0:
        return None
    imu = obs.imu
    assert imu.rot_2 is not None and imu.beta_2 is not None
    tags = np.asarray(obs.target_tags, float).reshape(-1, 3)
    sigma = np.broadcast_to(np.asarray(obs.sigma_rad, float), (n,)).copy()
    sigma = np.where(sigma > 0, sigma, SIGMA_FLOOR)
    per_tag = obs.tag_bearings is not None and len(tags) > 0 and obs.tag_bearings.shape[1] == len(tags)
    if per_tag:
        rays = np.asarray(obs.tag_bearings, float)
        valid = np.all(np.isfinite(rays), axis=2)
        per_tag = bool(valid.any())
    if per_tag:
        rays = np.where(valid[:, :, None], rays, np.array([0.0, 0.0, 1.0]))
    else:  # midpoint bearings toward the tags' mean offset (coop_ml does the same)
        tags = tags.mean(axis=0, keepdims=True) if len(tags) else np.zeros((1, 3))
        rays = np.asarray(obs.bearings, float)[:, None, :]
        valid = np.ones((n, 1), dtype=bool)
    rays = rays / np.linalg.norm(rays, axis=2, keepdims=True)
    k = rays.shape[1]
    index = np.clip(np.searchsorted(grid, imu.times - 1e-12), 0, len(grid) - 1)
    perms = np.array(list(itertools.permutations(range(len(tags)), k)) if len(tags) >= k else [range(k)],
                     dtype=np.int64)
    if len(perms) > 720:  # many tags: keep the identity (the assignment is then the given slot order)
        perms = perms[:1]
    return CameraRays(camera, np.asarray(imu.times, float), imu.rot_1, imu.rot_2, imu.beta_1, imu.beta_2,
                      g_1[index], g_2[index], rays, tangent_basis(rays), valid, sigma, tags,
                      np.asarray(obs.camera_centre, float), perms)


def ray_model(window: CoopWindow, bias_sigma: float | None = None) -> RayModel:
    """The cost model of ``window``; ``bias_sigma`` (m/s^2): the biases' prior sigma when they are unknowns."""
    grid, g_1, g_2 = _bias_grid(window)
    cams = [_camera_rays(window.cam1, 1, grid, g_1, g_2)]
    if window.cam2 is not None:
        cams.append(_camera_rays(window.cam2, 2, grid, g_1, g_2))
    return RayModel(tuple(c for c in cams if c is not None), bias_sigma)


def _unpack(model: RayModel, params: Array, rot0: Array) -> tuple[Array, Array, Array, Array, Array]:
    """(xi, eta, R, b_1, b_2) of a parameter vector (p,): R = exp([dphi]x) R0, b_i = sigma_b z_i."""
    xi, eta = params[0:3], params[3:6]
    rot = so3_exp(params[6:9]) @ rot0
    if model.bias_sigma is None:
        return xi, eta, rot, np.zeros(3), np.zeros(3)
    return xi, eta, rot, model.bias_sigma * params[9:12], model.bias_sigma * params[12:15]


@dataclass
class _Rays:
    """One camera's predicted rays against every tag at one parameter vector (intermediates for the Jacobian)."""

    r: Array  # (m, t, 3) predicted ray in the observing body frame (camera centre removed)
    lever: Array  # (m, t, 3) camera 1: R w (w = beta_2' + C_2 s); camera 2: q = beta_1' + C_1 s - xi - eta t


def _predict(cam: CameraRays, xi: Array, eta: Array, rot: Array, b_1: Array, b_2: Array) -> _Rays:
    beta_1 = cam.beta_1 - cam.g_1 @ b_1  # (m, 3) bias-corrected double integrals
    beta_2 = cam.beta_2 - cam.g_2 @ b_2
    rel = xi + cam.times[:, None] * eta  # xi_A + eta_A t in N1, (m, 3)
    if cam.camera == 1:
        w = beta_2[:, None, :] + np.einsum("mij,tj->mti", cam.rot_2, cam.tags)  # beta_2' + C_2 s
        target = w @ rot.T  # R w
        v = (rel - beta_1)[:, None, :] + target
        return _Rays(np.einsum("mji,mtj->mti", cam.rot_1, v) - cam.centre, target)  # C_1^T v - c_1
    q = (beta_1 - rel)[:, None, :] + np.einsum("mij,tj->mti", cam.rot_1, cam.tags)  # beta_1' + C_1 s - xi - eta t
    v = q @ rot - beta_2[:, None, :]  # R^T q - beta_2'
    return _Rays(np.einsum("mji,mtj->mti", cam.rot_2, v) - cam.centre, q)


def _angle_errors(cam: CameraRays, rays: _Rays) -> tuple[Array, Array, Array]:
    """(whitened errors (m, k, t, 2) of every ray slot against every tag, unit rays (m, t, 3), norms (m, t))."""
    norm = np.sqrt(np.einsum("mti,mti->mt", rays.r, rays.r))
    u = rays.r / norm[:, :, None]
    e = np.einsum("mkia,mti->mkta", cam.basis, u) / cam.sigma[:, None, None, None]
    return e, u, norm


def _best_permutations(cam: CameraRays, e: Array) -> Array:
    """Per image, the tag of every slot under the permutation with the least squared error; (m, k)."""
    e2 = np.where(cam.valid[:, :, None], np.einsum("mkta,mkta->mkt", e, e), 0.0)
    if len(cam.permutations) == 1:
        return np.broadcast_to(cam.permutations[0], cam.valid.shape)
    slots = np.arange(cam.permutations.shape[1])
    total = e2[:, slots[None, :], cam.permutations].sum(axis=2)  # (m, P)
    return cam.permutations[np.argmin(total, axis=1)]


def evaluate(model: RayModel, params: Array, rot0: Array, jacobian: bool = False,
             assignment: list[Array] | None = None) -> tuple[Array, Array | None, list[Array]]:
    """(whitened residuals (r,), their Jacobian over ``params`` (r, p) or None, the tag assignment used).

    Residuals: every valid ray's two angle components against its assigned tag, cameras in order, then the bias
    prior ``z`` (with bias unknowns). ``assignment`` (per camera, (m, k) tag per slot): resolved here, per image
    the permutation with the least squared error, when None. The Jacobian is analytic at ``dphi = 0`` (the
    chart is re-centred on every accepted point by :func:`minimize`); see ``_ray_jacobian``.
    """
    xi, eta, rot, b_1, b_2 = _unpack(model, params, rot0)
    res_parts, jac_parts, used = [], [], []
    for c, cam in enumerate(model.cameras):
        rays = _predict(cam, xi, eta, rot, b_1, b_2)
        e, u, norm = _angle_errors(cam, rays)
        tags = _best_permutations(cam, e) if assignment is None else assignment[c]
        used.append(tags)
        m_idx, k_idx = np.nonzero(cam.valid)
        t_idx = tags[m_idx, k_idx]
        res_parts.append(e[m_idx, k_idx, t_idx].ravel())
        if jacobian:
            jac_parts.append(_ray_jacobian(model, cam, rays, u, norm, rot, m_idx, k_idx, t_idx))
    if model.bias_sigma is not None:
        res_parts.append(params[9:15])
        if jacobian:
            prior = np.zeros((6, model.n_params))
            prior[:, 9:15] = np.eye(6)
            jac_parts.append(prior)
    res = np.concatenate(res_parts)
    return res, (np.concatenate(jac_parts) if jacobian else None), used


def _ray_jacobian(model: RayModel, cam: CameraRays, rays: _Rays, u: Array, norm: Array, rot: Array,
                  m_idx: Array, k_idx: Array, t_idx: Array) -> Array:
    """d(errors)/d(params) (2 n, p) of the assigned rays.

    ``e = E^T u / sigma`` with ``u = r / |r|``: ``de/dr = E^T (I - u u^T) / (|r| sigma)``; ``r = C_own^T v - c``.
    Camera 1, ``v = xi + eta t + R (beta_2 - G_2 b_2 + C_2 s) - beta_1 + G_1 b_1`` (N1): dv/dxi = I,
    dv/deta = t I, dv/dphi = -[R w]x, dv/dz_1 = sigma_b G_1, dv/dz_2 = -sigma_b R G_2. Camera 2,
    ``v = R^T q - beta_2 + G_2 b_2`` with ``q = beta_1 - G_1 b_1 + C_1 s - xi - eta t`` (N2): dv/dxi = -R^T,
    dv/deta = -t R^T, dv/dphi = R^T [q]x, dv/dz_1 = -sigma_b R^T G_1, dv/dz_2 = sigma_b G_2.
    """
    n = len(m_idx)
    uu = u[m_idx, t_idx]  # (n, 3)
    basis = cam.basis[m_idx, k_idx]  # (n, 3, 2)
    de_dr = (np.swapaxes(basis, 1, 2) - np.einsum("nia,ni,nj->naj", basis, uu, uu)) / (
        norm[m_idx, t_idx] * cam.sigma[m_idx])[:, None, None]  # (n, 2, 3)
    own = cam.rot_1[m_idx] if cam.camera == 1 else cam.rot_2[m_idx]
    de_dv = de_dr @ np.swapaxes(own, 1, 2)  # (n, 2, 3): r = C^T v
    times = cam.times[m_idx]
    lever = rays.lever[m_idx, t_idx]  # (n, 3)
    jac = np.zeros((n, 2, model.n_params))
    if cam.camera == 1:
        jac[:, :, 0:3] = de_dv
        jac[:, :, 3:6] = de_dv * times[:, None, None]
        jac[:, :, 6:9] = -de_dv @ hat(lever)
        if model.bias_sigma is not None:
            jac[:, :, 9:12] = model.bias_sigma * de_dv @ cam.g_1[m_idx]
            jac[:, :, 12:15] = -model.bias_sigma * de_dv @ (rot @ cam.g_2[m_idx])
    else:
        de_dq = de_dv @ rot.T  # v = R^T q: dv/dq = R^T
        jac[:, :, 0:3] = -de_dq
        jac[:, :, 3:6] = -de_dq * times[:, None, None]
        jac[:, :, 6:9] = de_dq @ hat(lever)
        if model.bias_sigma is not None:
            jac[:, :, 9:12] = -model.bias_sigma * de_dq @ cam.g_1[m_idx]
            jac[:, :, 12:15] = model.bias_sigma * de_dv @ cam.g_2[m_idx]
    return jac.reshape(2 * n, model.n_params)


def ray_errors(model: RayModel, params: Array, rot0: Array) -> list[Array]:
    """Per camera, the squared whitened angle error (m, k) of every ray slot against its assigned tag at ``params``
    (p,); 0 where a slot has no ray."""
    xi, eta, rot, b_1, b_2 = _unpack(model, params, rot0)
    out = []
    for cam in model.cameras:
        e, _, _ = _angle_errors(cam, _predict(cam, xi, eta, rot, b_1, b_2))
        tags = _best_permutations(cam, e)
        m_idx, k_idx = np.indices(tags.shape)
        e_sel = e[m_idx, k_idx, tags]
        out.append(np.where(cam.valid, np.einsum("mka,mka->mk", e_sel, e_sel), 0.0))
    return out


def without_outliers(model: RayModel, params: Array, rot0: Array, limit: float) -> tuple[RayModel, int]:
    """``model`` without the rays whose squared whitened error at ``params`` exceeds ``limit``; (model, removed)."""
    cams, removed = [], 0
    for cam, e2 in zip(model.cameras, ray_errors(model, params, rot0), strict=True):
        keep = cam.valid & (e2 <= limit)
        removed += int(cam.valid.sum() - keep.sum())
        cams.append(replace(cam, valid=keep))
    return RayModel(tuple(cams), model.bias_sigma), removed


def cost(model: RayModel, xi: Array, eta: Array, rot: Array, z: Array | None = None) -> float:
    """Sum of squared whitened residuals (+ the bias prior) at (xi_A, eta_A, R_A) and bias coordinates ``z`` (6,)."""
    params = np.zeros(model.n_params)
    params[0:3], params[3:6] = xi, eta
    if model.bias_sigma is not None and z is not None:
        params[9:15] = z
    r = evaluate(model, params, np.asarray(rot, float))[0]
    return float(r @ r)


@dataclass(frozen=True)
class Minimum:
    """A local minimum of :class:`RayModel`'s cost: window-start unknowns, bias coordinates, cost, information."""

    xi: Array
    eta: Array
    rot: Array
    z: Array  # (6,) bias coordinates b_i / sigma_b (zeros without bias unknowns)
    cost: float
    information: Array  # J^T J over (xi, eta, dphi) with the biases profiled out (9, 9)
    iterations: int
    start: str


def _profiled_information(jtj: Array) -> Array:
    """Information of (xi, eta, dphi) with any further unknowns (the biases) marginalized: the Schur complement."""
    if jtj.shape[0] == 9:
        return jtj
    a, b, c = jtj[:9, :9], jtj[:9, 9:], jtj[9:, 9:]
    return a - b @ np.linalg.solve(c, b.T)


def minimize(model: RayModel, xi: Array, eta: Array, rot: Array, z: Array | None = None, start: str = "",
             max_iterations: int = MAX_ITERATIONS) -> Minimum:
    """Levenberg-Marquardt on :class:`RayModel`'s cost from (xi_A, eta_A, R_A[, z]); the tag assignment is
    re-resolved at every accepted point."""
    rot0 = np.asarray(rot, float).copy()
    params = np.zeros(model.n_params)
    params[0:3], params[3:6] = xi, eta
    if model.bias_sigma is not None and z is not None:
        params[9:15] = z
    res, jac, _ = evaluate(model, params, rot0, jacobian=True)
    current = float(res @ res)
    damping = 1e-3
    iters = 0
    while iters < max_iterations:
        iters += 1
        assert jac is not None
        jtj, grad = jac.T @ jac, jac.T @ res
        scale = np.maximum(np.diag(jtj), 1e-12)
        try:
            step = -np.linalg.solve(jtj + damping * np.diag(scale), grad)
        except np.linalg.LinAlgError:
            damping *= 10.0
            continue
        trial = params + step
        r_t = evaluate(model, trial, rot0)[0]
        new = float(r_t @ r_t)
        if np.isfinite(new) and new <= current:
            decrease = current - new
            rot0 = so3_exp(trial[6:9]) @ rot0  # re-centre the rotation chart on the accepted point
            trial[6:9] = 0.0
            params, current = trial, new
            res, jac, _ = evaluate(model, params, rot0, jacobian=True)
            damping = max(damping / 3.0, 1e-9)
            if decrease <= max(RELATIVE_DECREASE * current, ABSOLUTE_DECREASE * min(1.0, current)):
                break
        else:
            damping *= 10.0
            if damping > 1e10:
                break
    assert jac is not None
    info = _profiled_information(jac.T @ jac)
    z_out = params[9:15].copy() if model.bias_sigma is not None else np.zeros(6)
    return Minimum(params[0:3].copy(), params[3:6].copy(), rot0, z_out, current, info, iters, start)


# ----------------------------------------------------------------------------- the check
@dataclass(frozen=True)
class AmbiguityReport:
    """What :func:`ambiguity_check` found. ``status`` is None when the reported answer stands."""

    status: str | None
    ml_cost: float  # this model's minimum in the reported answer's basin
    best_alternative_cost: float | None  # the lowest distinct minimum (None: no distinct one)
    cost_limit: float  # the profile region's cost excess limit (chi2_9(LEVEL) x the variance factor)
    mahalanobis: float | None  # of the alternative from the reported answer, in the reported covariance (sigma units)
    rotation_deg: float | None  # between the alternative and the reported answer
    velocity_mps: float | None
    position_m: float | None
    minima: int  # distinct minima found
    starts: int


def applies(window: CoopWindow) -> bool:
    """True when the relative rotation is not fixed by synchronized ray pairs (fewer than 2: one camera, or
    camera 2 unsynchronized), the case whose heading and scale rest on the IMUs and lever arms alone."""
    return len(window.sync_pairs) < 2


def _half_turn_starts(window: CoopWindow, rot: Array) -> dict[str, Array]:
    """R_A turned by pi about gravity (the mean specific force in N1) and about each body axis of B2."""
    imu = window.cam1.imu
    up = np.zeros(3)
    if len(imu.times) >= 2:
        basis = np.stack([0.5 * imu.times**2, imu.times**3], axis=1)
        up = np.linalg.lstsq(basis, imu.beta_1, rcond=None)[0][0]
    out = {}
    if np.linalg.norm(up) > 0:
        out["half turn about gravity"] = so3_exp(np.pi * up / np.linalg.norm(up)) @ rot
    for k, axis in enumerate("xyz"):
        out[f"half turn about B2 {axis}"] = rot @ so3_exp(np.pi * np.eye(3)[k])
    return out


def _state_difference(window: CoopWindow, model: RayModel, a: Minimum, sol: Solution) -> Array:
    """(P, V, dR) of minimum ``a`` at t_ref minus the reported solution's, dR = log(R_a R_sol^T) (in B1)."""
    ref = window.reference
    assert ref.rot_2 is not None and ref.vel_2 is not None and ref.beta_2 is not None
    t = float(ref.times[0])
    b_1 = b_2 = np.zeros(3)
    if model.bias_sigma is not None:
        b_1, b_2 = model.bias_sigma * a.z[:3], model.bias_sigma * a.z[3:]
    grid, g_1, g_2 = _bias_grid(window)
    k = int(np.clip(np.searchsorted(grid, t - 1e-12), 0, len(grid) - 1))
    h_1 = _h_at(grid, window, 1, k)
    h_2 = _h_at(grid, window, 2, k)
    beta_1, beta_2 = ref.beta_1[0] - g_1[k] @ b_1, ref.beta_2[0] - g_2[k] @ b_2
    vel_1, vel_2 = ref.vel_1[0] - h_1 @ b_1, ref.vel_2[0] - h_2 @ b_2
    c1, c2 = ref.rot_1[0], ref.rot_2[0]
    p = c1.T @ (a.xi + a.eta * t + a.rot @ beta_2 - beta_1)
    v = c1.T @ (a.eta + a.rot @ vel_2 - vel_1)
    r = c1.T @ a.rot @ c2
    assert sol.position is not None and sol.velocity is not None and sol.rotation is not None
    return np.concatenate([p - sol.position, v - sol.velocity, so3_log(r @ sol.rotation.T)])


def _h_at(grid: Array, window: CoopWindow, agent: int, k: int) -> Array:
    """H_agent = int C on the bias grid at grid index k (the velocity's bias integral)."""
    parts: list[Preintegrated] = [window.cam1.imu, window.reference]
    if window.cam2 is not None:
        parts.append(window.cam2.imu)
    times = np.concatenate([[0.0]] + [p.times for p in parts])
    rots = np.concatenate([np.eye(3)[None]] + [getattr(p, f"rot_{agent}") for p in parts])
    _, first = np.unique(times, return_index=True)
    big_h, _ = bias_integrals(grid, rots[first])
    return big_h[k]


def _same(a: Minimum, b: Minimum) -> bool:
    d = np.concatenate([a.xi - b.xi, a.eta - b.eta, so3_log(a.rot @ b.rot.T)])
    info = b.information if b.cost <= a.cost else a.information
    return float(d @ info @ d) < SAME_MINIMUM


def ambiguity_check(window: CoopWindow, sol: Solution, closed_forms: Mapping[str, Solution] | None = None,
                    bias_sigma: float | None = None) -> AmbiguityReport | None:
    """Multi-start profile check of the ML solution ``sol`` of ``window`` (see the module docstring).

    ``closed_forms``: other methods' solutions of the window (extra starts). ``bias_sigma``: the accelerometer
    biases' prior sigma when ML estimated them (``sol.extra["accel_bias_estimated"]``; default its prior).
    Returns None when there is nothing to check (``sol`` not ok, no covariance, rotation fixed by pairs).
    """
    if sol.status != "ok" or sol.covariance is None or not applies(window):
        return None
    if sol.position is None or sol.velocity is None or sol.rotation is None:
        return None
    if bias_sigma is None and sol.extra.get("accel_bias_estimated"):
        bias_sigma = ACCEL_BIAS_PRIOR_SIGMA
    model = ray_model(window, bias_sigma)
    unk = start_unknowns(window, sol)
    if unk is None:
        return None
    xi, eta, rot = unk
    z0 = None
    if bias_sigma is not None and "accel_bias_1" in sol.extra:
        z0 = np.concatenate([np.asarray(sol.extra["accel_bias_1"]), np.asarray(sol.extra["accel_bias_2"])]) / bias_sigma
    params = np.zeros(model.n_params)
    params[0:3], params[3:6] = xi, eta
    if z0 is not None:
        params[9:15] = z0
    # the reported answer's inliers (coop_ml's outlier rule at its noise scale)
    noise_scale = float(sol.extra.get("noise_scale", 1.0))
    noise_scale = noise_scale if np.isfinite(noise_scale) else 1.0
    model, removed = without_outliers(model, params, rot, OUTLIER_CHI2 * max(1.0, noise_scale**2))
    basin = minimize(model, xi, eta, rot, z0, start="reported")
    starts: dict[str, tuple[Array, Array, Array, Array | None]] = {}
    for name, r in _half_turn_starts(window, basin.rot).items():
        starts[name] = (basin.xi, basin.eta, r, None)
    for name, s in {**yaw_sweep_starts(window), **dict(closed_forms or {})}.items():
        u = start_unknowns(window, s)
        if u is not None and all(np.all(np.isfinite(x)) for x in u):
            starts[name] = (u[0], u[1], u[2], None)
    cov = np.asarray(sol.covariance, float)
    try:
        cov_inv = np.linalg.inv(cov)
    except np.linalg.LinAlgError:
        return None
    dof = max(2 * model.n_rays - STATE_DOF, 1)
    minima: list[Minimum] = [basin]
    tried: list[Array] = [basin.rot]
    flagged = None
    for name, (x0, e0, r0, zz) in starts.items():
        # starts whose rotation is within START_SEPARATION of one already tried lead to the same basins
        if any(np.linalg.norm(so3_log(r0 @ r.T)) < START_SEPARATION for r in tried):
            continue
        tried.append(r0)
        m = minimize(model, x0, e0, r0, zz, start=name)
        if not np.isfinite(m.cost) or any(_same(m, other) for other in minima):
            continue
        minima.append(m)
        best_cost = min(x.cost for x in minima)
        limit = CHI2_STATE * max(1.0, best_cost / dof)
        if m.cost - min(basin.cost, best_cost) <= limit:
            d = _state_difference(window, model, m, sol)
            d2 = float(d @ cov_inv @ d)
            if d2 > CHI2_STATE:  # the first such minimum decides (the others cannot undo it)
                flagged = (m, d, d2)
                break
    best_cost = min(x.cost for x in minima)
    limit = CHI2_STATE * max(1.0, best_cost / dof)
    alternatives = sorted(minima[1:], key=lambda m: m.cost)
    if flagged is None:
        alt = alternatives[0] if alternatives else None
        if alt is None:
            return AmbiguityReport(None, basin.cost, None, limit, None, None, None, None, len(minima), len(tried))
        d = _state_difference(window, model, alt, sol)
        return AmbiguityReport(None, basin.cost, alt.cost, limit, float(np.sqrt(max(d @ cov_inv @ d, 0.0))),
                               float(np.degrees(np.linalg.norm(d[6:9]))), float(np.linalg.norm(d[3:6])),
                               float(np.linalg.norm(d[0:3])), len(minima), len(tried))
    m, d, d2 = flagged
    excess = m.cost - basin.cost
    status = (f"ambiguous: another minimum (start {m.start}) fits within {excess:+.3g} of the cost "
              f"(limit {limit:.3g}, chi2_9 {LEVEL:g}) at {np.sqrt(d2):.3g} sigma of the reported covariance: "
              f"{np.degrees(np.linalg.norm(d[6:9])):.3g} deg, {np.linalg.norm(d[3:6]):.3g} m/s, "
              f"{np.linalg.norm(d[0:3]):.3g} m apart (rotation not fixed by synchronized pairs)")
    return AmbiguityReport(status, basin.cost, m.cost, limit, float(np.sqrt(d2)),
                           float(np.degrees(np.linalg.norm(d[6:9]))), float(np.linalg.norm(d[3:6])),
                           float(np.linalg.norm(d[0:3])), len(minima), len(tried))
