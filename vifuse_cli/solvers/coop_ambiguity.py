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

The check (:func:`ambiguity_check`) re-minimizes the same negative log-likelihood from starts that do not depend
on the ML answer's basin (the answer turned about gravity in 45 degree steps and by a half turn about each body
axis of B2, the heading sweep of :func:`coop_ml.yaw_sweep_starts`, the other methods' closed forms) and compares
the points it reaches with the reported answer:

- the likelihood-ratio (profile) confidence region of the 9 state unknowns at level ``LEVEL`` (99 %) is
  ``cost - cost_reported <= chi2_9(LEVEL)`` (times the a posteriori variance factor when it exceeds 1,
  quasi-likelihood);
- the reported covariance rejects a point at level ``COVARIANCE_LEVEL`` (1 - 1e-4) when its squared Mahalanobis
  distance exceeds ``chi2_9(COVARIANCE_LEVEL)`` (5.8 sigma);
- a point inside the first region that the covariance rejects contradicts the covariance by two orders of
  magnitude in probability: the window gets ``ambiguous: ...`` with both numbers (cost excess or deficit, and
  Mahalanobis distance) and the state difference. A point that fits *better* by more than the limit means ml
  stopped in a local minimum; the status says so.

The cost is an independent implementation of the ML model (:class:`RayModel`): per-tag rays with the tag
assignment resolved per image, lever arms and camera offsets exact, each camera at its own times, and, when ML
estimated them, each drone's constant accelerometer bias with the same zero-mean prior (``b_i = sigma_b z_i``,
cost ``+ |z|^2``) entering the preintegration as ``-G_i b_i`` (:func:`coop_ml.bias_integrals`). Outliers: every
start is descended first by least squares on the reported answer's inliers (coop_ml's rule: squared whitened
error above ``OUTLIER_CHI2`` x noise scale^2 at the reported answer), then, when the answer rejected rays, with
every ray's squared error capped there (a truncated quadratic), so points with different outliers compare on the
same data. It does not model the IMU white noise and bias walks ML adds as further unknowns (coop_imu_modes):
without them the cost is stiffer, its alternatives fit no better than under ML's model, and the check errs toward
``ok``. When ML estimated the gyro biases (no static segment), the model is built on the window re-integrated at
ML's estimates (:func:`gyro_bias_state`, coop_ml.rebias_window): known there, not unknowns; on the biased window
itself the model is wrong by the bias (the basin minimum moves thousands in chi-square away from ML's answer).
Unknowns ``(xi_A, eta_A, dphi, z_1, z_2)`` with ``R_A <- exp([dphi]x) R_A`` as in coop_ml;
Levenberg-Marquardt with analytic Jacobians (:func:`evaluate`).

Cost. Every start's linear unknowns (translation and biases: they enter the rays linearly) are first solved at its
rotation, all starts at once (:func:`profile_rotations`, reweighted least squares); the LM re-solves them at every
trial rotation (variable projection, :func:`_project_linear`), so it follows the curved tilt-bias valley instead of
crawling along it. Runs from other starts are capped at ``START_ITERATIONS`` and given up after
``GIVE_UP_ITERATIONS`` when still far above the best minimum (``GIVE_UP_LIMITS`` limits): the verdict needs a
point, not a converged minimum, so a cap can only miss an alternative; benchmarks/results/coop_ambiguity.md has
what it catches and costs.

With bias unknowns the minimum in the reported answer's own basin is compared with the reported answer too: ml's
joint stage runs a fixed number of iterations and can stop partway along the flat tilt-bias-heading valley (tens of
degrees), where its covariance (the local curvature) is not an honest account of what the data allow.

Only windows whose rotation is not fixed by synchronized pairs are checked (:func:`applies`): with two
synchronized cameras Property 2 gives R_A by Procrustes and the remaining unknowns enter linearly.

Pure functions, no I/O. Called by ``coop.solve_coop_window`` after ``ml`` through its public result only.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from scipy.special import chdtri  # not scipy.stats: its import is ~0.5 s in every pool worker

from vifuse_cli.geometry import hat, so3_exp, so3_log
from vifuse_cli.solvers.coop_common import tangent_basis
from vifuse_cli.solvers.coop_ml import (
    ACCEL_BIAS_PRIOR_SIGMA,
    OUTLIER_CHI2,
    SIGMA_FLOOR,
    _exp_vector,
    bias_integrals,
    rebias_window,
    start_unknowns,
    yaw_sweep_starts,
)
from vifuse_cli.solvers.problem import CameraObservations, CoopWindow, Preintegrated, Solution

Array = NDArray[np.float64]

STATE_DOF = 9  # (P, V, rotation): the bias unknowns are profiled out in both regions compared
#: the profile-likelihood region: minima the data do not reject at 1 - LEVEL (cost excess <= chi2_9(LEVEL) = 21.7)
LEVEL = 0.99
CHI2_STATE = float(chdtri(STATE_DOF, 1.0 - LEVEL))
#: the reported covariance's region a flagged minimum lies outside: the covariance rejects it at 1 - COVARIANCE_LEVEL
#: (squared Mahalanobis distance > chi2_9(COVARIANCE_LEVEL) = 33.7, 5.8 sigma): a minimum the data accept at 1 %
#: that the covariance puts at odds below 1e-4 makes the covariance misleading by two orders of magnitude
COVARIANCE_LEVEL = 0.9999
CHI2_COVARIANCE = float(chdtri(STATE_DOF, 1.0 - COVARIANCE_LEVEL))
#: two minima are the same when they are closer than this (squared Mahalanobis distance in the information of
#: the better one): the quadratic model holds within a few sigma, distinct basins are far apart
SAME_MINIMUM = 1.0
MAX_ITERATIONS = 200  # from the reported answer (converged by ml already: a few)
# from the other starts. A run that has not converged by then ends where it is: the verdict needs a point that fits
# within the limit and lies far outside the reported covariance, not a minimum, so an unconverged run can only
# miss an alternative
START_ITERATIONS = 30
#: a run from another start whose cost after GIVE_UP_ITERATIONS iterations still exceeds the best minimum's by more
#: than GIVE_UP_LIMITS limits ends there (with None: no alternative). Measured with profiled starts and variable
#: projection on the benchmark windows (benchmarks/bench_coop_ambiguity.py, seed 1, 118 checked one-camera windows,
#: 1689 runs capped at 100 iterations): the runs reaching a minimum below the reported one by more than the limit took 4-15
#: iterations; the only runs the two cuts stop that would have ended within the limit ended in the reported
#: answer's own basin (no alternative); the cuts remove 68 % (no bias unknowns) and 74 % (bias) of the iterations
GIVE_UP_ITERATIONS = 15
GIVE_UP_LIMITS = 11.0
HEADING_STEPS = 8  # heading starts: the reported R_A turned about gravity in steps of 45 deg
START_SEPARATION = np.radians(5.0)  # starts closer than this in rotation to one tried already are skipped
#: the parameters entering the rays linearly (xi, eta, z): all but the rotation increment 6:9
LINEAR = np.r_[0:6, 9:15]
# an accepted LM step lowering the cost by less than this fraction, or this much (in chi-square units: far below the
# limits compared, ~20), ends the iteration
RELATIVE_DECREASE = 1e-10
ABSOLUTE_DECREASE = 1e-3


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
    rot = _exp_vector(params[6:9]) @ rot0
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


def _linear_rays(model: RayModel, cam: CameraRays, rots: Array) -> tuple[Array, Array]:
    """Every ray of ``cam`` as an affine function of the linear unknowns x = (xi, eta[, z_1, z_2]) for each of
    B rotations: r = A x + r0 (observing body frame, camera centre removed); A (B, m, 3, p - 3), r0 (B, m, t, 3).
    (:func:`_predict` with the rotation fixed: camera 1 ``v = xi + eta t + R (beta_2 - sigma_b G_2 z_2 + C_2 s)
    - beta_1 + sigma_b G_1 z_1``, camera 2 ``v = R^T (beta_1 - sigma_b G_1 z_1 + C_1 s - xi - eta t) - beta_2
    + sigma_b G_2 z_2``, r = C_own^T v - c.)"""
    nb, m = len(rots), len(cam.times)
    n_lin = model.n_params - 3
    own = cam.rot_1 if cam.camera == 1 else cam.rot_2
    own_t = np.swapaxes(own, 1, 2)  # (m, 3, 3)
    a = np.zeros((nb, m, 3, n_lin))
    if cam.camera == 1:
        a[:, :, :, 0:3] = own_t
        a[:, :, :, 3:6] = own_t * cam.times[:, None, None]
        if model.bias_sigma is not None:
            a[:, :, :, 6:9] = model.bias_sigma * own_t @ cam.g_1
            a[:, :, :, 9:12] = -model.bias_sigma * np.einsum("mij,bjk,mkl->bmil", own_t, rots, cam.g_2)
        w = cam.beta_2[:, None, :] + np.einsum("mij,tj->mti", cam.rot_2, cam.tags)  # (m, t, 3)
        v0 = np.einsum("bij,mtj->bmti", rots, w) - cam.beta_1[None, :, None, :]
    else:
        rt_own = np.einsum("mji,bkj->bmik", own, rots)  # C_2^T R^T (B, m, 3, 3)
        a[:, :, :, 0:3] = -rt_own
        a[:, :, :, 3:6] = -rt_own * cam.times[None, :, None, None]
        if model.bias_sigma is not None:
            a[:, :, :, 6:9] = -model.bias_sigma * rt_own @ cam.g_1
            a[:, :, :, 9:12] = model.bias_sigma * own_t @ cam.g_2
        q = cam.beta_1[:, None, :] + np.einsum("mij,tj->mti", cam.rot_1, cam.tags)
        v0 = np.einsum("bji,mtj->bmti", rots, q) - cam.beta_2[None, :, None, :]
    r0 = np.einsum("mji,bmtj->bmti", own, v0) - cam.centre
    return a, r0


#: passes of :func:`profile_rotations` (the tag assignment and the ranges re-resolved between them)
PROFILE_PASSES = 3


def profile_rotations(model: RayModel, rots: Array, ranges: list[Array] | None = None,
                      passes: int = PROFILE_PASSES, x0: Array | None = None) -> tuple[Array, Array]:
    """The linear unknowns (xi, eta[, z]) minimizing the cost at each of B fixed rotations ``rots`` (B, 3, 3), all at
    once: (parameter vectors (B, p) with dphi = 0, their costs (B,)).

    Gauss-Newton on the linear unknowns with the ray lengths frozen per pass (``e = E^T (A x + r0) / (|r| sigma)``
    is linear in x then: iteratively reweighted least squares, the angular weights of coop_common's translation
    solve); per pass the tag assignment (per image, the permutation with the least error) and the lengths are
    re-resolved at the previous pass's x. ``ranges`` (per camera (m,)): the lengths of the first pass (default:
    1 m for every ray, the first pass then assigns tags at x = 0). The costs are the plain sums of squares of
    :func:`evaluate` (no cap)."""
    nb = len(rots)
    n_lin = model.n_params - 3
    x = np.zeros((nb, n_lin)) if x0 is None else np.array(np.broadcast_to(x0, (nb, n_lin)), float)
    parts = [(cam, *_linear_rays(model, cam, rots)) for cam in model.cameras]
    costs = np.zeros(nb)
    for it in range(passes + 1):
        normal = np.zeros((nb, n_lin, n_lin))
        rhs = np.zeros((nb, n_lin))
        costs = np.zeros(nb)
        for c, (cam, a, r0) in enumerate(parts):
            r = np.einsum("bmil,bl->bmi", a, x)[:, :, None, :] + r0  # (B, m, t, 3)
            norm = np.sqrt(np.einsum("bmti,bmti->bmt", r, r))
            e = np.einsum("mkia,bmti->bmkta", cam.basis, r) / (norm * cam.sigma[None, :, None])[:, :, None, :, None]
            e2 = np.where(cam.valid[None, :, :, None], np.einsum("bmkta,bmkta->bmkt", e, e), 0.0)
            slots = np.arange(cam.permutations.shape[1])
            total = e2[:, :, slots[None, :], cam.permutations].sum(axis=3)  # (B, m, P)
            best = np.argmin(total, axis=2)
            costs += np.take_along_axis(total, best[:, :, None], axis=2)[:, :, 0].sum(axis=1)
            if it == passes:
                continue
            tags = cam.permutations[best]  # (B, m, k)
            lengths = np.take_along_axis(norm, tags, axis=2)  # (B, m, k): each slot's assigned tag's length
            if it == 0:
                lengths = np.ones_like(lengths) if ranges is None else np.broadcast_to(ranges[c][None, :, None],
                                                                                     lengths.shape)
            r0_k = np.take_along_axis(r0, tags[..., None], axis=2)  # (B, m, k, 3)
            weight = np.where(cam.valid[None], 1.0 / (np.maximum(lengths, 1e-6) * cam.sigma[None, :, None]), 0.0)
            rows = np.einsum("mkia,bmil->bmkal", cam.basis, a) * weight[..., None, None]  # (B, m, k, 2, p)
            b = np.einsum("mkia,bmki->bmka", cam.basis, r0_k) * weight[..., None]
            rows = rows.reshape(nb, -1, n_lin)
            b = b.reshape(nb, -1)
            normal += np.einsum("bnl,bnj->blj", rows, rows)
            rhs -= np.einsum("bnl,bn->bl", rows, b)
        if model.bias_sigma is not None:
            costs += np.einsum("bi,bi->b", x[:, 6:], x[:, 6:])
        if it == passes:
            break
        if model.bias_sigma is not None:  # the prior |z|^2
            normal[:, 6:, 6:] += np.eye(n_lin - 6)
        diag = np.einsum("bii->bi", normal)
        scale = 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0))
        with np.errstate(all="ignore"):
            try:
                y = np.linalg.solve(normal * scale[:, :, None] * scale[:, None, :], (rhs * scale)[:, :, None])
                x = y[:, :, 0] * scale
            except np.linalg.LinAlgError:
                x = np.stack([np.linalg.lstsq(nm, rh, rcond=None)[0] for nm, rh in zip(normal, rhs, strict=True)])
    params = np.zeros((nb, model.n_params))
    params[:, 0:6] = x[:, 0:6]
    params[:, 9:] = x[:, 6:]
    return params, costs


def ray_errors(model: RayModel, params: Array, rot0: Array) -> list[Array]:
    """Per camera, the squared whitened angle error (m, k) of every ray slot against its assigned tag at ``params``
    (p,); 0 where a slot has no ray."""
    res, _, used = evaluate(model, params, rot0)
    e2 = np.einsum("ni,ni->n", res[:2 * model.n_rays].reshape(-1, 2), res[:2 * model.n_rays].reshape(-1, 2))
    out, first = [], 0
    for cam in model.cameras:
        grid = np.zeros(cam.valid.shape)
        count = int(cam.valid.sum())
        grid[cam.valid] = e2[first:first + count]  # (np.nonzero order = row-major, as evaluate stacks them)
        first += count
        out.append(grid)
    return out


def without_outliers(model: RayModel, params: Array, rot0: Array, limit: float) -> RayModel:
    """``model`` without the rays whose squared whitened error at ``params`` exceeds ``limit``."""
    cams = [replace(cam, valid=cam.valid & (e2 <= limit))
            for cam, e2 in zip(model.cameras, ray_errors(model, params, rot0), strict=True)]
    return RayModel(tuple(cams), model.bias_sigma)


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
    """A local minimum of :class:`RayModel`'s cost: window-start unknowns, bias coordinates, cost, information.

    ``cost`` is the truncated quadratic: every ray's squared whitened error capped at the outlier limit, plus the
    bias prior; ``inlier_cost`` / ``inliers`` the part (and count) of the rays below the cap.
    """

    xi: Array
    eta: Array
    rot: Array
    z: Array  # (6,) bias coordinates b_i / sigma_b (zeros without bias unknowns)
    cost: float
    inlier_cost: float
    inliers: int
    information: Array  # J^T J over (xi, eta, dphi) of the inliers with the biases profiled out (9, 9)
    iterations: int
    start: str


def _profiled_information(jtj: Array) -> Array:
    """Information of (xi, eta, dphi) with any further unknowns (the biases) marginalized: the Schur complement."""
    if jtj.shape[0] == 9:
        return jtj
    a, b, c = jtj[:9, :9], jtj[:9, 9:], jtj[9:, 9:]
    return a - b @ np.linalg.solve(c, b.T)


def _truncated(model: RayModel, res: Array, limit: float) -> tuple[float, float, Array]:
    """(truncated cost, inlier cost, inlier mask over the rays) of a residual vector of :func:`evaluate`."""
    n_prior = 0 if model.bias_sigma is None else 6
    rays = res[:len(res) - n_prior].reshape(-1, 2)
    e2 = np.einsum("ni,ni->n", rays, rays)
    inlier = e2 <= limit
    prior = float(res[len(res) - n_prior:] @ res[len(res) - n_prior:]) if n_prior else 0.0
    inlier_cost = float(np.sum(e2[inlier]))
    n_out = int(np.sum(~inlier))
    return inlier_cost + (limit * n_out if n_out else 0.0) + prior, inlier_cost, inlier


def _masked(model: RayModel, res: Array, jac: Array, inlier: Array) -> tuple[Array, Array]:
    """Residuals and Jacobian with the rays beyond the cap zeroed (their cost is the constant cap)."""
    keep = np.ones(len(res), dtype=bool)
    keep[:2 * len(inlier)] = np.repeat(inlier, 2)
    return np.where(keep, res, 0.0), jac * keep[:, None]


def _project_linear(model: RayModel, params: Array, rot0: Array, outlier_limit: float) -> tuple[Array, float]:
    """(trial params, truncated cost) at ``params`` and after one Gauss-Newton step there on the linear unknowns
    (xi, eta[, z]) at its rotation, whichever costs less."""
    res, jac, _ = evaluate(model, params, rot0, jacobian=True)
    assert jac is not None
    new, _, inlier = _truncated(model, res, outlier_limit)
    if not np.isfinite(new):
        return params, new
    res_m, jac_m = _masked(model, res, jac, inlier)
    lin = LINEAR[:model.n_params - 3]
    j_lin = jac_m[:, lin]
    try:
        step = -scipy.linalg.cho_solve(scipy.linalg.cho_factor(j_lin.T @ j_lin + 1e-12 * np.eye(len(lin))),
                                       j_lin.T @ res_m)
    except np.linalg.LinAlgError:
        return params, new
    trial = params.copy()
    trial[lin] += step
    projected = _truncated(model, evaluate(model, trial, rot0)[0], outlier_limit)[0]
    return (trial, projected) if np.isfinite(projected) and projected < new else (params, new)


def minimize(model: RayModel, xi: Array, eta: Array, rot: Array, z: Array | None = None, start: str = "",
             outlier_limit: float = np.inf, max_iterations: int = MAX_ITERATIONS,
             known: list[Minimum] | None = None, project: bool = True,
             give_up_above: float = np.inf) -> Minimum | None:
    """Levenberg-Marquardt on :class:`RayModel`'s cost from (xi_A, eta_A, R_A[, z]), every ray's squared whitened
    error capped at ``outlier_limit`` (a truncated quadratic: rays beyond it are outliers of that point, with
    no pull; inf = plain least squares); the tag assignment and the outliers are re-resolved at every accepted
    point. ``known``: minima found already; an iterate in one's basin (:func:`_same`) ends the run with None
    (it would only find that minimum again). ``give_up_above``: a run whose cost is still above this after
    GIVE_UP_ITERATIONS iterations ends with None too (it is descending into a basin far above what is compared).
    ``project``: variable projection of the linear unknowns at every trial point (:func:`_project_linear`)."""
    rot0 = np.asarray(rot, float).copy()
    params = np.zeros(model.n_params)
    params[0:3], params[3:6] = xi, eta
    if model.bias_sigma is not None and z is not None:
        params[9:15] = z
    res, jac, _ = evaluate(model, params, rot0, jacobian=True)
    assert jac is not None
    current, inlier_cost, inlier = _truncated(model, res, outlier_limit)
    res_m, jac_m = _masked(model, res, jac, inlier)
    damping = 1e-3
    iters = 0
    while iters < max_iterations:
        iters += 1
        jtj, grad = jac_m.T @ jac_m, jac_m.T @ res_m
        scale = np.maximum(np.diag(jtj), 1e-12)
        try:
            step = -np.linalg.solve(jtj + damping * np.diag(scale), grad)
        except np.linalg.LinAlgError:
            damping *= 10.0
            continue
        trial = params + step
        if project:
            # variable projection: the unknowns entering the rays linearly (all but the rotation) re-solved at
            # the trial rotation by one Gauss-Newton step, so the iterate follows the curved floor of the valley
            trial, new = _project_linear(model, trial, rot0, outlier_limit)
        else:
            new = _truncated(model, evaluate(model, trial, rot0)[0], outlier_limit)[0]
        if np.isfinite(new) and new <= current:
            decrease = current - new
            rot0 = _exp_vector(trial[6:9]) @ rot0  # re-centre the rotation chart on the accepted point
            trial[6:9] = 0.0
            params = trial
            res, jac, _ = evaluate(model, params, rot0, jacobian=True)
            assert jac is not None
            current, inlier_cost, inlier = _truncated(model, res, outlier_limit)
            res_m, jac_m = _masked(model, res, jac, inlier)
            damping = max(damping / 10.0, 1e-9)
            if known:
                info = _profiled_information(jac_m.T @ jac_m)
                if any(_in_basin(params[0:3], params[3:6], rot0, info, other) for other in known):
                    return None
            if iters >= GIVE_UP_ITERATIONS and current > give_up_above:
                return None
            if decrease <= max(RELATIVE_DECREASE * current, ABSOLUTE_DECREASE * min(1.0, current)):
                break
        else:
            damping *= 10.0
            if damping > 1e10:
                break
    try:
        info = _profiled_information(jac_m.T @ jac_m)
    except np.linalg.LinAlgError:
        info = np.full((9, 9), np.nan)
    z_out = params[9:15].copy() if model.bias_sigma is not None else np.zeros(6)
    return Minimum(params[0:3].copy(), params[3:6].copy(), rot0, z_out, current, inlier_cost, int(inlier.sum()),
                   info, iters, start)


# ----------------------------------------------------------------------------- the check
@dataclass(frozen=True)
class AmbiguityReport:
    """What :func:`ambiguity_check` found. ``status`` is None when the reported answer stands.

    Costs are :class:`Minimum` costs (truncated quadratic over every ray, bias prior included). The alternative
    is the distinct minimum that decided the verdict (flagged) or else the lowest distinct one (None: none).
    """

    status: str | None
    ml_cost: float  # this model's minimum in the reported answer's basin
    best_alternative_cost: float | None
    cost_limit: float  # the profile region's cost excess limit (chi2_9(LEVEL) x the variance factor)
    mahalanobis: float | None  # of the alternative from the reported answer, in the reported covariance (sigma units)
    rotation_deg: float | None  # between the alternative and the reported answer
    velocity_mps: float | None
    position_m: float | None
    alternative_start: str | None
    minima: int  # distinct minima found
    starts: int  # starts minimized (the reported answer's included)
    alternative: tuple[Array, Array, Array] | None = None  # its window-start unknowns (xi_A, eta_A, R_A)

    @property
    def lower(self) -> bool:
        """The alternative fits better than the reported answer by more than the limit (ml stopped in a local
        minimum the data reject)."""
        return self.best_alternative_cost is not None and self.best_alternative_cost < self.ml_cost - self.cost_limit

    def summary(self) -> dict:
        """The numbers as plain floats / strings (the unknowns left out)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "alternative"}


def applies(window: CoopWindow) -> bool:
    """True when the relative rotation is not fixed by synchronized ray pairs (fewer than 2: one camera, or
    camera 2 unsynchronized), the case whose heading and scale rest on the IMUs and lever arms alone."""
    return len(window.sync_pairs) < 2


def _gravity_direction(window: CoopWindow) -> Array:
    """Unit mean specific force of B1 over the window in N1 (up, when the drone is not accelerating hard)."""
    imu = window.cam1.imu
    if len(imu.times) < 2:
        return np.zeros(3)
    basis = np.stack([0.5 * imu.times**2, imu.times**3], axis=1)
    up = np.linalg.lstsq(basis, imu.beta_1, rcond=None)[0][0]
    norm = float(np.linalg.norm(up))
    return up / norm if norm > 0 else np.zeros(3)


def heading_starts(window: CoopWindow, rot: Array, steps: int = HEADING_STEPS) -> dict[str, Array]:
    """``rot`` (R_A) turned about gravity by every multiple of 2 pi / ``steps`` (the heading is what one camera sees
    least), and by a half turn about each body axis of B2 (the tag pattern's mirror symmetries)."""
    out = {}
    up = _gravity_direction(window)
    if np.linalg.norm(up) > 0:
        for k in range(1, steps):
            out[f"heading {360 * k // steps} deg"] = so3_exp(2 * np.pi * k / steps * up) @ rot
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



def _ray_lengths(model: RayModel, params: Array, rot: Array) -> list[Array]:
    """Per camera, the mean length of the predicted rays (m,) at ``params`` (the first ranges of
    :func:`profile_rotations`)."""
    xi, eta, r, b_1, b_2 = _unpack(model, params, rot)
    return [np.linalg.norm(_predict(cam, xi, eta, r, b_1, b_2).r, axis=2).mean(axis=1) for cam in model.cameras]


def _log(rot: Array) -> Array:
    """``geometry.so3_log`` of one rotation matrix, without scipy's per-call cost away from a half turn (the
    iterations' basin tests); near pi (where the skew part loses the axis) geometry.so3_log itself."""
    c = 0.5 * (rot[0, 0] + rot[1, 1] + rot[2, 2] - 1.0)
    w = 0.5 * np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if c < -0.9:
        return so3_log(rot)
    s = float(np.sqrt(w @ w))
    theta = float(np.arctan2(s, min(max(c, -1.0), 1.0)))
    return w * (theta / s if s > 1e-12 else 1.0 + s * s / 6.0)


def _in_basin(xi: Array, eta: Array, rot: Array, information: Array, m: Minimum) -> bool:
    """True when (xi_A, eta_A, R_A), with its own ``information``, is within SAME_MINIMUM of minimum ``m`` in both
    informations (squared Mahalanobis distances): a minimum with few inliers has little information, and its
    metric alone would take far points for its own."""
    if not (np.all(np.isfinite(m.information)) and np.all(np.isfinite(information))):
        return False
    d = np.concatenate([xi - m.xi, eta - m.eta, _log(rot @ m.rot.T)])
    return float(d @ m.information @ d) < SAME_MINIMUM and float(d @ information @ d) < SAME_MINIMUM


def _same(a: Minimum, b: Minimum) -> bool:
    """Two minima of one basin."""
    return _in_basin(a.xi, a.eta, a.rot, a.information, b)


def gyro_bias_state(sol: Solution) -> Array | None:
    """Each drone's gyro bias (2, 3) ml converged to when it estimated them (``extra["gyro_bias_estimated"]``,
    ``gyro_bias_1`` / ``gyro_bias_2``: total biases in each body frame), else None."""
    if not sol.extra.get("gyro_bias_estimated") or "gyro_bias_1" not in sol.extra:
        return None
    gyro = np.stack([np.asarray(sol.extra["gyro_bias_1"], float), np.asarray(sol.extra["gyro_bias_2"], float)])
    return gyro if np.all(np.isfinite(gyro)) and np.any(gyro) else None


def ambiguity_check(window: CoopWindow, sol: Solution, closed_forms: Mapping[str, Solution] | None = None,
                    bias_sigma: float | None = None) -> AmbiguityReport | None:
    """Multi-start profile check of the ML solution ``sol`` of ``window`` (see the module docstring).

    Every minimum is found with the same truncated quadratic over all rays (cap: coop_ml's outlier limit
    ``OUTLIER_CHI2`` x the reported noise scale^2), so minima with different outliers compare on the same data.
    Starts: the reported answer (its basin), :func:`heading_starts`, :func:`coop_ml.yaw_sweep_starts` and
    ``closed_forms`` (other methods' solutions of the window), each once (starts within START_SEPARATION in
    rotation of one tried are skipped). ``bias_sigma``: the accelerometer biases' prior sigma when ML estimated
    them (``sol.extra["accel_bias_estimated"]``; default coop_ml's prior). When ml estimated the gyro biases
    (:func:`gyro_bias_state`) the model is built on ``window`` re-integrated at ml's estimates
    (:func:`coop_ml.rebias_window`): the gyro biases are then known, not unknowns, of the model (right to first order
    about ml's answer; an alternative minimum that needs other gyro biases fits no better than it would with them
    free, so the check errs toward ``ok`` there, as with the IMU noise modes). Returns None when there is nothing to
    check (``sol`` not ok, no covariance, or the rotation fixed by synchronized pairs: :func:`applies`); raises
    ValueError when the window cannot be re-integrated (times before its start).
    """
    if sol.status != "ok" or sol.covariance is None or not applies(window):
        return None
    if sol.position is None or sol.velocity is None or sol.rotation is None:
        return None
    if bias_sigma is None and sol.extra.get("accel_bias_estimated"):
        bias_sigma = ACCEL_BIAS_PRIOR_SIGMA
    gyro = gyro_bias_state(sol)
    if gyro is not None:  # the model at ml's gyro biases (the window ml's answer was made with, to first order)
        window = rebias_window(window, gyro)
    unk = start_unknowns(window, sol)
    try:
        cov_inv = np.linalg.inv(np.asarray(sol.covariance, float))
    except np.linalg.LinAlgError:
        return None
    if unk is None or not np.all(np.isfinite(cov_inv)):
        return None
    model = ray_model(window, bias_sigma)
    xi, eta, rot = unk
    z0 = None
    if bias_sigma is not None and "accel_bias_1" in sol.extra:
        z0 = np.concatenate([np.asarray(sol.extra["accel_bias_1"]), np.asarray(sol.extra["accel_bias_2"])]) / bias_sigma
    noise_scale = float(sol.extra.get("noise_scale", 1.0))
    cap = OUTLIER_CHI2 * max(1.0, noise_scale**2 if np.isfinite(noise_scale) else 1.0)
    params = np.zeros(model.n_params)
    params[0:3], params[3:6] = xi, eta
    if z0 is not None:
        params[9:15] = z0
    # every start: least squares on the reported answer's inliers (a pull from every ray, no outlier's), then the
    # truncated quadratic over all rays from there (rays the reported answer rejected count where they fit)
    reported_inliers = without_outliers(model, params, rot, cap)

    rejected = reported_inliers.n_rays < model.n_rays

    def limit_of(minima: list[Minimum]) -> float:
        best = min(minima, key=lambda m: m.cost)
        return CHI2_STATE * max(1.0, best.inlier_cost / max(2 * best.inliers - STATE_DOF, 1))

    def descend(x0: Array, e0: Array, r0: Array, z: Array | None, name: str, known: list[Minimum] | None,
                iterations: int) -> Minimum | None:
        give_up = np.inf if not known else min(m.cost for m in known) + GIVE_UP_LIMITS * limit_of(known)
        first = minimize(reported_inliers, x0, e0, r0, z, start=name, known=known, max_iterations=iterations,
                         give_up_above=give_up)
        if first is None or not rejected:
            return first
        return minimize(model, first.xi, first.eta, first.rot, first.z, start=name, outlier_limit=cap, known=known,
                        max_iterations=iterations, give_up_above=give_up)

    basin = descend(xi, eta, rot, z0, "reported", None, MAX_ITERATIONS)
    assert basin is not None

    minima: list[Minimum] = [basin]
    flagged = None
    basin_flag = None  # (basin, state difference, its squared Mahalanobis distance) when the basin decides
    reported_cost = basin.cost  # the cost the alternatives are compared with (the reported answer's, see below)
    # with bias unknowns, this model's minimum in the reported answer's basin is itself an alternative when the
    # reported covariance rejects it and the reported answer fits worse by more than the limit: ml stopped short in
    # the flat tilt-bias-heading valley (its joint stage runs a fixed number of iterations). The reported answer
    # then costs its profile at its own rotation (the linear unknowns re-solved: what the two models' different IMU
    # error terms change least). Without bias unknowns this model lacks the freedom ml's IMU error terms give (the
    # biases absorb most of it over a window), its optimum in a basin differs from ml's by several of ml's sigmas
    # on correct answers (benchmarks/results/coop_ambiguity.md), and only distinct minima are compared
    if model.bias_sigma is not None:
        d = _state_difference(window, model, basin, sol)
        d2 = float(d @ cov_inv @ d)
        if d2 > CHI2_COVARIANCE:
            x_rep = np.concatenate([params[0:6], params[9:]])
            rep_params, rep_cost = profile_rotations(reported_inliers, rot[None],
                                                     _ray_lengths(reported_inliers, params, rot), x0=x_rep)
            if rejected:  # the truncated cost over every ray, as the basin's
                rep_cost = np.array([_truncated(model, evaluate(model, rep_params[0], rot)[0], cap)[0]])
            if float(rep_cost[0]) - basin.cost > limit_of(minima):
                reported_cost = float(rep_cost[0])
                basin_flag = (basin, d, d2)
    # the other starts (also when the basin decided already: a distinct minimum below it by more than the limit
    # is the better one to restart ml from)
    starts = heading_starts(window, basin.rot)
    for name, s in {**yaw_sweep_starts(window), **dict(closed_forms or {})}.items():
        u = start_unknowns(window, s)
        if u is not None and all(np.all(np.isfinite(x)) for x in u):
            starts[name] = u[2]
    tried: list[Array] = [basin.rot]
    names = []
    for name, r0 in starts.items():
        if any(np.linalg.norm(_log(r0 @ r.T)) < START_SEPARATION for r in tried):
            continue
        tried.append(r0)
        names.append(name)
    if names:
        # every start's linear unknowns (translation, biases) profiled at its rotation from the basin's, all at once;
        # the starts descended in the order of their profile costs (a start in a better basin decides early)
        rots = np.stack([starts[name] for name in names])
        x_basin = np.concatenate([basin.xi, basin.eta, basin.z if model.bias_sigma is not None else []])
        basin_params = np.concatenate([basin.xi, basin.eta, np.zeros(3), basin.z if model.bias_sigma is not None
                                       else []])
        start_params, start_costs = profile_rotations(reported_inliers, rots,
                                                      _ray_lengths(reported_inliers, basin_params, basin.rot),
                                                      x0=x_basin)
        order = np.argsort(np.where(np.isfinite(start_costs), start_costs, np.inf), kind="stable")
    else:
        order = np.zeros(0, dtype=int)
    for i in order:
        p0 = start_params[i]
        zz = p0[9:15] if model.bias_sigma is not None else None
        m = descend(p0[0:3], p0[3:6], rots[i], zz, names[i], minima, START_ITERATIONS)
        if m is None or not np.isfinite(m.cost) or any(_same(m, other) for other in minima):
            continue
        minima.append(m)
        if m.cost - basin.cost <= limit_of(minima):
            d = _state_difference(window, model, m, sol)
            d2 = float(d @ cov_inv @ d)
            # inside the profile region, far outside the reported one: decided (when the basin decided already,
            # only a minimum below it by more than the limit replaces it)
            if d2 > CHI2_COVARIANCE and (basin_flag is None or m.cost < basin.cost - limit_of(minima)):
                flagged = (m, d, d2)
                break
    if flagged is None:
        flagged = basin_flag
    limit = limit_of(minima)
    if flagged is None:
        alternatives = sorted(minima[1:], key=lambda m: m.cost)
        if not alternatives:
            return AmbiguityReport(None, basin.cost, None, limit, None, None, None, None, None, len(minima),
                                   len(tried))
        m = alternatives[0]
        d = _state_difference(window, model, m, sol)
        d2 = float(d @ cov_inv @ d)
    else:
        m, d, d2 = flagged
    numbers = (float(np.sqrt(max(d2, 0.0))), float(np.degrees(np.linalg.norm(d[6:9]))), float(np.linalg.norm(d[3:6])),
               float(np.linalg.norm(d[0:3])))
    status = None
    if flagged is not None:
        excess = m.cost - reported_cost
        fit = (f"fits {-excess:.3g} better than the reported one (ml stopped in a local minimum)" if excess < 0 else
               f"fits within {excess:.3g} of its cost")
        status = (f"ambiguous: another minimum (start {m.start}) {fit}, limit {limit:.3g} (chi2_9 {LEVEL:g}), at "
                  f"{numbers[0]:.3g} sigma of the reported covariance (limit {np.sqrt(CHI2_COVARIANCE):.2g}): "
                  f"{numbers[1]:.3g} deg, {numbers[2]:.3g} m/s, "
                  f"{numbers[3]:.3g} m apart (rotation not fixed by synchronized pairs)")
    return AmbiguityReport(status, reported_cost, m.cost, limit, *numbers, m.start, len(minima), len(tried),
                           (m.xi, m.eta, m.rot))
