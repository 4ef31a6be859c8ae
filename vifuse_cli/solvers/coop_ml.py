"""Maximum likelihood on the bearing angles of both cameras (refinement of the closed forms).

Unknowns ``theta = (xi_A, eta_A, R_A)`` at the window start (chart: ``R_A <- exp([dphi]x) R_A``, a
rotation increment in N1). Every ray is modelled exactly, lever arms and camera offsets included, at
its own camera's time (the cameras need not be synchronized):

- camera 1 (in B1) to tag s of B2:  ``r = C_1^T (xi_A + eta_A t + R_A (beta_2 + C_2 s) - beta_1) - c_1``
- camera 2 (in B2) to tag s of B1:  ``r = C_2^T (R_A^T (beta_1 + C_1 s - xi_A - eta_A t) - beta_2) - c_2``

With per-tag rays (``CameraObservations.tag_bearings``) each ray is one observation; which tag it is
is resolved per image by the assignment (over permutations) closest to the current prediction.
Without them the midpoint bearing is used with ``s`` = the tags' mean offset. The residual of a
measured unit bearing ``b`` is ``E^T (r / |r|) / sigma`` with ``E`` an orthonormal basis of the plane
normal to ``b``: the bearing-angle error (two components) in units of sigma. Levenberg-Marquardt with
analytic Jacobians, vectorized over observations.

Evaluation (:func:`_evaluate`): every ray is computed in its own frame ``F = [E, b]``, with ``F^T C^T``,
``F^T c`` and the rotated tag offsets precomputed once per window, so a residual is one batched 3x3
product and its first two components over the norm; :func:`_residuals` / :func:`_imu_terms` are the
direct formulas, kept as the reference (tests, coop_crb).

Covariance: ``(J^T J)^-1`` of the whitened problem at the optimum (the Gauss-Newton / Fisher
information), propagated to the reported state by the linearization of ``coop_state_at_reference``.
Order ``(P, V, dR)`` with ``R_hat = exp([dR]x) R`` (rotation error vector in B1). Without IMU noise it
counts the bearing noise only (the preintegrated IMU quantities are taken as exact).

With IMU noise (coop_imu_modes) a second stage estimates the preintegration errors ``z`` (2 x 48 mode
coefficients with a unit prior) jointly with the state by Gauss-Newton on blocks (:func:`refine_with_imu`):
the z block ``J_z^T J_z + I`` is solved by one Cholesky (LAPACK posv) per iteration and the state step
comes from the 9x9 Schur complement; the covariance ``g H^-1 g^T`` is formed by the same blocks
(:class:`JointInformation`), never as a dense inverse. The blocks are summed per time stamp
(:func:`_joint_system`: the rays of one time share the mode sensitivities), so J_z itself is never formed.
The condition numbers reported are those of the state's information with z marginalized (that Schur
complement). :func:`refine_with_imu_dense` is the dense reference.

Constant biases join z as more columns with a unit prior (:func:`with_biases`, last in each agent's block):
the accelerometer bias ``b_a`` (``dgamma = -H b_a``, ``dbeta = -G b_a``) and, when the window stage supplied
none, the gyro bias ``b_g`` to first order around a linearization point ``b_lin`` (``dtheta = -H db``,
``dgamma = Jv db``, ``dbeta = Jb db``, ``db = b_g - b_lin``; prior mean ``-b_lin / sigma``). The first-order
model errs by ``|H b|^2``-terms (5 cm over 3 s at 0.03 rad/s), so :func:`solve_ml` solves again on the window
re-integrated at the estimate (:func:`rebias_window`, vifuse_cli.imu.gyro_bias) until the step is a small
fraction of its sd.

Multi-start (solve_ml): the closed forms are tried lazily; on detected data no bearing-only minimum is consistent
(the IMU errors and biases it ignores), so with two synchronized cameras the joint stage from a start's
bearing-only minimum decides whether its basin is the answer (:data:`JOINT_CONSISTENCY_CHECK`), before any
other closed form is computed or the robust stage runs.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import lapack

from vifuse_cli.geometry import hat, so3_exp
from vifuse_cli.solvers.coop_common import (
    Array,
    count_status,
    cross,
    finish,
    median,
    solve_translation,
    tangent_basis,
)
from vifuse_cli.solvers.coop_imu_modes import ImuModes, _grid, build_modes
from vifuse_cli.solvers.problem import CameraObservations, CoopWindow, ImuNoiseParams, Preintegrated, Solution
from vifuse_cli.solvers.single_closed_form import BIAS_PRIOR_SIGMA, MAX_PLAUSIBLE_ACCEL_BIAS
from vifuse_cli.solvers.single_ml import GYRO_BIAS_PRIOR_SIGMA as STATIC_GYRO_SIGMA
from vifuse_cli.solvers.single_ml import GYRO_TURN_ON_SIGMA, gyro_bias_jacobians

_dgesv = lapack.dgesv

MAX_ITERATIONS = 30
CONSISTENT_RMS = 3.0  # whitened residual RMS below which a start is accepted without trying others
GOOD_START_RMS = 10.0  # whitened RMS of a start close enough that the other closed forms are not run
STEP_TOLERANCE = 1e-10  # squared step size in whitened units (sigma^2)
# an accepted Gauss-Newton step this small (squared Mahalanobis size, i.e. 1e-3 sigma) ends the iteration:
# the next one would be far smaller still; the information matrix of the step's start point is returned
# (1e-3 sigma away: the covariance it gives differs by that much, relatively)
CONVERGED_STEP = 1e-6
# the joint refinement over (x, z) ends on an accepted step below 1e-2 sigma (squared Mahalanobis size 1e-4), and so
# does the bearing-only refinement that only provides its start: Gauss-Newton converges here with a small linear
# rate (the last steps shrink ~1000x per iteration on the coop-loops windows), so the error left after such a
# step is ~1e-5 sigma; the information returned is the step's start's (a relative change far below 1e-3)
POLISHED_STEP = 1e-4
# the bearing-only least squares that only starts the joint stage (IMU modes) ends on an accepted step below 0.1 sigma
# (squared Mahalanobis size 1e-2): its steps shrink ~10x (in sigma) per iteration (coop-loops and detected windows),
# so it is within ~1e-2 sigma of its optimum, far inside the basin the joint stage then polishes to POLISHED_STEP
START_STEP = 1e-2
SIGMA_FLOOR = 1e-3  # rad, used only to weight noise-free (sigma = 0) inputs
# Robustness (gross outliers: wrong blob pairings, a static tag taken for the other drone)
CAUCHY_SCALE = 3.0  # Cauchy loss scale, in units of the (estimated) noise scale
OUTLIER_CHI2 = 23.0  # chi2(2 dof) quantile 1 - 1e-5 (4.8 sigma): a ray beyond it (x noise scale^2) is an outlier
CHI2_2_MEDIAN = 2.0 * np.log(2.0)  # median of chi2(2 dof): robust noise scale from the median ray residual
MAX_NOISE_SCALE = 10.0  # a posteriori noise scale above which the window is inconsistent with its sigmas
MAX_OUTLIER_FRACTION = 0.5  # more outliers than this: no consensus, inconsistent
GRADUATED_ITERATIONS = 8  # LM iterations per intermediate Cauchy scale (at most)
ROUGH_DECREASE = 1e-3  # an intermediate Cauchy scale ends when an iteration lowers its cost by less than this fraction
MAX_CONDITION = 1e10  # condition number of the Jacobi-equilibrated information matrix
# Accelerometer bias (robustness_findings F1): per drone a constant residual bias b_i with the zero-mean prior
# N(0, ACCEL_BIAS_PRIOR_SIGMA^2 I) per axis. The window's Kalibr noise model has no turn-on bias, so the sigma is
# the single-agent solvers' documented default (single_closed_form.BIAS_PRIOR_SIGMA, 0.3 m/s^2).
ACCEL_BIAS_PRIOR_SIGMA = BIAS_PRIOR_SIGMA
# the default of solve_ml: "auto" estimates the biases unless the window stage subtracted a bias given on the
# command line (sources static: the along-gravity part only; zero; single: the median of the drone's own
# single-agent estimates: on 24 windows of 8 simulated flights (benchmarks/results/coop_bias_flights.md) coop ml
# median scale / velocity / rotation errors 2.54 % / 11.1 % / 0.22 deg with the bias unknowns off, 1.25 % / 2.07 % /
# 0.073 deg with them on), see accel_bias_unknown. On the coop-loops
# trials (benchmarks/results/coop_bias.md, 200 each) the bias unknowns cost accuracy when the biases are known
# (median scale 0.20 -> 0.30 %, speed 0.60 -> 1.03 %, rotation 0.026 -> 0.036 deg) and remove most of the error
# when they are not (ADIS-like turn-on biases: 3.6 -> 0.31 %, 12.8 -> 1.06 %, 0.64 -> 0.035 deg)
ESTIMATE_ACCEL_BIAS: bool | str = "auto"
UNSUPPLIED_ACCEL_SOURCES = ("static", "zero", "single")  # window/bias.py sources that leave (part of) the bias unknown
BIAS_ITERATIONS = 12  # joint iterations when the bias is estimated (its start ignores it: several steps)
# Gyro bias (robustness_findings F3: no static segment, the window stage subtracted none): per drone a constant
# residual gyro bias with the zero-mean prior N(0, sigma^2 I) per axis, sigma = single_ml.GYRO_TURN_ON_SIGMA
# (0.05 rad/s, the single-agent solver's documented turn-on sigma: the Kalibr model has no turn-on bias) for a
# drone whose bias the window stage did not supply (source ``gyro=zero``), GYRO_RESIDUAL_SIGMA for the other one.
# The columns are first-order (:func:`with_biases`) around a linearization point the solver moves to the estimate
# (the window re-integrated there, vifuse_cli.imu.gyro_bias): the first-order model alone errs by 5 cm / 4 cm/s
# for 0.03 rad/s over 3 s (tests/test_coop_gyro_bias.py)
GYRO_BIAS_PRIOR_SIGMA = GYRO_TURN_ON_SIGMA
GYRO_RESIDUAL_SIGMA = STATIC_GYRO_SIGMA  # rad/s: what a 1 s static segment leaves (single_ml.GYRO_BIAS_PRIOR_SIGMA)
ESTIMATE_GYRO_BIAS: bool | str = "auto"  # the default of solve_ml: "auto" = gyro_bias_unknown(window)
UNSUPPLIED_GYRO_SOURCES = ("zero",)  # window/bias.py gyro sources that leave the turn-on bias unknown
GYRO_RELINEARIZATIONS = 6  # solves at most (each relinearized at the previous one's gyro-bias estimate)
# the relinearization (with the stated IMU noise) ends on a gyro-bias step (a solve's estimate minus its
# linearization point) below GYRO_RELINEARIZED_SD of the estimate's sd on every axis; the steps shrink 15-30 x per
# solve (no-static windows: 0.025, 8e-4, 5e-5 rad/s at sd 1-6e-3), so the final solve (the variance-component test
# on) moves ~0.05 sd unless that test rescales the noise (then ~1 sd: first-order error ~ (sd span)^2 / 2 ~ 2e-4
# rad, below the bearing noise). Without an sd (exact bearings) on a step below GYRO_RELINEARIZED / span (rad), where
# the columns' error, ~ (step span)^2 plus the quadrature's 1e-4 relative, is far below the 1e-8 of exact data
GYRO_RELINEARIZED_SD = 1.0
GYRO_RELINEARIZED = 1e-7
# an estimated gyro bias beyond this (rad/s, 3 x the turn-on sigma; window/bias.py takes a segment with a larger
# gyro mean for motion, not for a bias) ends the relinearization and makes an ``ok`` answer ``implausible_bias``
MAX_PLAUSIBLE_GYRO_BIAS = 3.0 * GYRO_TURN_ON_SIGMA


@dataclass
class _Obs:
    """Stacked observations of one camera (n rays)."""

    camera: int
    times: Array
    c1: Array
    c2: Array
    beta1: Array
    beta2: Array
    bearing: Array  # (n,3) measured, in the observing body frame
    basis: Array  # (n,3,2)
    sigma: Array
    centre: Array  # (3,)
    tags: Array  # (K,3) in the observed body
    slots: int  # rays per image (K) when per-tag, else 1
    tag_index: Array  # (n,) assigned tag (per-tag mode), or -1 = midpoint
    # precomputed once per window (see _precompute): the fast residual path works in the ray frame
    # F = [E, b] of each measured bearing, so one (n, 3, 3) product per evaluation remains
    frame_t: Array | None = None  # (n,3,3) F^T C^T: N-frame vector -> ray-frame coordinates (C of the observer)
    centre_f: Array | None = None  # (n,3) F^T c, the camera centre in ray-frame coordinates
    tag_rot: Array | None = None  # (n,K,3) C_other s_k: every tag offset rotated into the observed agent's N frame
    image: Array | None = None  # (n,) image index of each ray (rays of one image share a time stamp)
    slot: Array | None = None  # (n,) position of the ray within its image
    assigned_at: bytes | None = None  # the unknowns (bytes) the tag assignment was last resolved at


def _exp_vector(w: Array) -> Array:
    """``geometry.so3_exp`` of one rotation vector (3,) (the same Rodrigues formula and series below 1e-4 rad) in
    Python floats and one array construction: the LM steps' increments, where numpy's per-call cost dominates."""
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    t2 = x * x + y * y + z * z
    theta = math.sqrt(t2)
    if theta < 1e-4:
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / t2
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    return np.array([[1.0 - b * (y * y + z * z), bxy - a * z, bxz + a * y],
                     [bxy + a * z, 1.0 - b * (x * x + z * z), byz - a * x],
                     [bxz - a * y, byz + a * x, 1.0 - b * (x * x + y * y)]])


def _exp_matrices(w: Array) -> Array:
    """``geometry.so3_exp`` of stacked rotation vectors (m, 3) -> (m, 3, 3): the Rodrigues formula
    ``I + a [w]x + b [w]x^2 = (1 - b |w|^2) I + a [w]x + b w w^T``, with its series below 1e-4 rad (as
    :func:`_exp_vector`; the IMU-mode corrections are ~1e-3 rad)."""
    t2 = np.einsum("ni,ni->n", w, w)
    if float(np.max(t2, initial=0.0)) < 1e-4:  # |w| < 0.01 rad: the series to t2^3, exact to rounding (as _rotate)
        a = 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0))
        b = 0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0))
    else:
        small = t2 < 1e-8
        theta = np.sqrt(np.where(small, 1.0, t2))
        a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(theta) / theta)
        b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(theta)) / np.where(small, 1.0, t2))
    out = (b[:, None, None] * w[:, :, None]) * w[:, None, :]
    diag = 1.0 - b * t2
    aw = a[:, None] * w
    out[:, 0, 0] += diag
    out[:, 1, 1] += diag
    out[:, 2, 2] += diag
    out[:, 0, 1] -= aw[:, 2]
    out[:, 1, 0] += aw[:, 2]
    out[:, 0, 2] += aw[:, 1]
    out[:, 2, 0] -= aw[:, 1]
    out[:, 1, 2] -= aw[:, 0]
    out[:, 2, 1] += aw[:, 0]
    return out


def _solve_small(a: Array, b: Array) -> Array:
    """``numpy.linalg.solve(a, b)`` for one small system by LAPACK ``dgesv`` directly (the same LU with partial
    pivoting, without numpy's wrapper); raises LinAlgError on an exactly singular matrix, as numpy does."""
    _, _, x, info = _dgesv(a, b)
    if info != 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return x


def _tangent_basis(b: Array) -> Array:
    return tangent_basis(b)


def _stack(obs: CameraObservations, camera: int, use_tags: bool) -> _Obs | None:
    imu = obs.imu
    assert imu.rot_2 is not None and imu.beta_2 is not None
    n = len(obs)
    if n == 0:
        return None
    sigma = np.broadcast_to(np.asarray(obs.sigma_rad, float), (n,))
    sigma = np.where(sigma > 0, sigma, SIGMA_FLOOR)
    tags = np.asarray(obs.target_tags, float).reshape(-1, 3)
    centre = np.asarray(obs.camera_centre, float)
    per_tag = use_tags and obs.tag_bearings is not None and len(tags) > 0 and obs.tag_bearings.shape[1] == len(tags)
    if per_tag:
        rays = np.asarray(obs.tag_bearings, float)
        k = rays.shape[1]
        valid = np.all(np.isfinite(rays), axis=2)
        img, slot = np.nonzero(valid)
        if len(img) == 0:
            per_tag = False
    if per_tag:
        b = rays[img, slot]
        b = b / np.linalg.norm(b, axis=1, keepdims=True)
        return _precompute(_Obs(camera, imu.times[img], imu.rot_1[img], imu.rot_2[img], imu.beta_1[img],
                                imu.beta_2[img], b, _tangent_basis(b), sigma[img], centre, tags, k,
                                np.zeros(len(img), dtype=np.int64)))
    mid = tags.mean(axis=0, keepdims=True) if len(tags) else np.zeros((1, 3))
    b = np.asarray(obs.bearings, float)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)  # unit by contract; the ray frame needs it exactly
    return _precompute(_Obs(camera, imu.times, imu.rot_1, imu.rot_2, imu.beta_1, imu.beta_2, b, _tangent_basis(b),
                            sigma, centre, mid, 1, np.zeros(n, dtype=np.int64)))


def _precompute(o: _Obs) -> _Obs:
    """Fill the per-window constants of the fast residual path (frame, rotated offsets, image groups)."""
    frame = np.concatenate([o.basis, o.bearing[:, :, None]], axis=2)  # (n,3,3) columns e1, e2, b
    own, other = (o.c1, o.c2) if o.camera == 1 else (o.c2, o.c1)
    o.frame_t = np.ascontiguousarray(np.swapaxes(own @ frame, 1, 2))  # (C F)^T = F^T C^T
    o.centre_f = np.einsum("nia,i->na", frame, o.centre)
    o.tag_rot = np.einsum("nij,kj->nki", other, o.tags)
    o.image, o.slot = _image_groups(o)
    return o


def _image_groups(o: _Obs) -> tuple[Array, Array]:
    """(image index per ray, slot index per ray) recovered from the stacked per-tag rays."""
    n = len(o.times)
    step = np.diff(o.times)
    if n and bool(np.all(step >= 0)):  # times in order (as stacked): the same groups without sorting
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.greater(step, 0, out=first[1:])
        img = np.cumsum(first) - 1
        starts = np.flatnonzero(first)
        return img, np.arange(n) - np.repeat(starts, np.diff(np.append(starts, n)))
    _, img = np.unique(o.times, return_inverse=True)
    slot = np.zeros(len(img), dtype=np.int64)
    order = np.argsort(img, kind="stable")
    counts = np.bincount(img)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot[order] = np.arange(len(img)) - np.repeat(starts, counts)
    return img, slot


def _rotate(theta: Array, v: Array) -> Array:
    """``exp([theta]x) v`` (Rodrigues on vectors, no matrices); ``theta`` broadcasts against ``v`` (..., 3)."""
    t2 = theta[..., 0:1] ** 2 + theta[..., 1:2] ** 2 + theta[..., 2:3] ** 2
    if float(np.max(t2, initial=0.0)) < 1e-4:  # |theta| < 0.01 rad (IMU-error corrections): series, exact to rounding
        a = 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0))
        b = 0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0))
    else:
        small = t2 < 1e-8
        ang = np.sqrt(np.where(small, 1.0, t2))
        a = np.where(small, 1.0 - t2 / 6.0, np.sin(ang) / ang)
        b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ang)) / (ang * ang))
    tv = cross(theta, v)
    return v + a * tv + b * cross(theta, tv)


def _assign(o: _Obs, xi: Array, eta: Array, rot: Array) -> None:
    """Resolve the tag of every ray: per image, the permutation with the least total angle."""
    k = o.slots
    if k == 1:
        o.tag_index[:] = 0
        return
    key = np.asarray(xi, float).tobytes() + np.asarray(eta, float).tobytes() + np.asarray(rot, float).tobytes()
    if o.assigned_at == key:  # resolved at these unknowns already (a deterministic function of them)
        return
    o.assigned_at = key
    # predicted rays to every tag in ray-frame coordinates: cos(angle to the measurement) = r_3 / |r|
    if o.camera == 1:
        m = (xi + o.times[:, None] * eta)[:, None, :] + (o.beta2[:, None, :] + o.tag_rot) @ rot.T - o.beta1[:, None, :]
        r = np.einsum("nij,nkj->nki", o.frame_t, m) - o.centre_f[:, None, :]
    else:
        q = o.beta1[:, None, :] + o.tag_rot - (xi + o.times[:, None] * eta)[:, None, :]
        r = np.einsum("nij,nkj->nki", o.frame_t, q @ rot - o.beta2[:, None, :]) - o.centre_f[:, None, :]
    cost = 1.0 - r[:, :, 2] / np.sqrt(np.einsum("nki,nki->nk", r, r))  # (n rays, K tags)
    n_img = int(o.image.max()) + 1
    grid = np.zeros((n_img, k, k))  # image, slot, tag (missing slots cost 0)
    grid[o.image, o.slot] = cost
    if k <= 4:
        perms = _PERMUTATIONS.get(k)
        if perms is None:
            perms = _PERMUTATIONS[k] = np.array(list(itertools.permutations(range(k))))  # (P, K)
        total = grid[:, np.arange(k)[None, :], perms].sum(axis=2)  # (n_img, P)
        best = perms[np.argmin(total, axis=1)]  # (n_img, K)
    else:  # greedy fallback for many tags
        best = np.argmin(grid, axis=2)
    o.tag_index[:] = best[o.image, o.slot]


_PERMUTATIONS: dict[int, Array] = {}
#: a least squares that ends less than this Mahalanobis distance (sigma) from where the tags were last assigned keeps
#: that assignment as resolved at its end: the predicted rays moved by ~ the bearing noise, far below the tags'
#: angular separation, so only a ray within that noise of a tie could change (and both tags fit it equally)
ASSIGNMENT_MOVE = 1.0


def _mark_assigned(obs: list[_Obs], xi: Array, eta: Array, rot: Array) -> None:
    """Record the current tag assignment of ``obs`` as resolved at these unknowns (see ASSIGNMENT_MOVE)."""
    key = np.asarray(xi, float).tobytes() + np.asarray(eta, float).tobytes() + np.asarray(rot, float).tobytes()
    for o in obs:
        if o.slots > 1:
            o.assigned_at = key


#: IMU-mode corrections of one camera's rays: (theta_1, dbeta_1, theta_2, dbeta_2), each (n, 3), agents 1 and 2
Corrections = tuple[Array, Array, Array, Array]


def _ray_residuals(frame_t: Array, centre_f: Array, sigma: Array, v: Array, th_own: Array | None,
                   jacobian: bool, rot_own: Array | None = None) -> tuple[Array, Array | None]:
    """Whitened residuals (2n,) of the predicted rays ``v`` (N frame) in each ray's frame, and with
    ``jacobian`` their derivative over v, rows ``(e_a - u_a u)^T A' / (|r| sigma)`` (n, 2, 3).

    ``th_own``: the observer's IMU-mode rotation correction. ``A' = F^T C'^T = A exp(-theta)``: its rows
    are exp(theta) (rows of A); for residuals alone exp(-theta) v is cheaper. ``rot_own``: exp(theta) as
    matrices (n, 3, 3) instead (th_own is ignored then).
    """
    frame = frame_t
    if rot_own is not None and jacobian:
        frame = frame_t @ np.swapaxes(rot_own, 1, 2)
        r = np.einsum("nij,nj->ni", frame, v) - centre_f
    elif rot_own is not None:
        r = np.einsum("nij,nj->ni", frame, np.einsum("nji,nj->ni", rot_own, v)) - centre_f
    elif th_own is not None and jacobian:
        frame = _rotate(th_own[:, None, :], frame)
        r = np.einsum("nij,nj->ni", frame, v) - centre_f
    elif th_own is not None:
        r = np.einsum("nij,nj->ni", frame, _rotate(-th_own, v)) - centre_f
    else:
        r = np.einsum("nij,nj->ni", frame, v) - centre_f
    norm = np.sqrt(np.einsum("ni,ni->n", r, r))
    u = r / norm[:, None]
    res = (u[:, :2] / sigma[:, None]).ravel()
    if not jacobian:
        return res, None
    ua = np.einsum("ni,nij->nj", u, frame)
    return res, (frame[:, :2, :] - u[:, :2, None] * ua[:, None, :]) / (norm * sigma)[:, None, None]


def _evaluate(o: _Obs, xi: Array, eta: Array, rot: Array, jacobian: bool = False,
              corrections: Corrections | None = None, sensitivities: tuple[Array, Array] | None = None
              ) -> tuple[Array, Array | None, Array | None]:
    """Whitened residuals (2n,), their Jacobian over (xi, eta, dphi) (2n, 9) and, with ``sensitivities``,
    over the IMU modes z (2n, 2 nz): the fast path of :func:`_residuals` / :func:`_imu_terms`.

    Works in each ray's frame ``F = [E, b]``: ``r' = F^T r``, residual ``r'_{1,2} / |r'| / sigma``.
    ``corrections`` applies the preintegration errors (C_i <- exp([theta_i]x) C_i, beta_i <- beta_i + dbeta_i)
    exactly; ``sensitivities`` = (S_1, S_2), (n, 6, nz) each: d(theta_i, beta_i)/dz_i at the rays' times.
    """
    t = o.times[:, None]
    cs = o.tag_rot[np.arange(len(o.times)), o.tag_index]  # C_other s of the assigned tag
    beta1, beta2 = o.beta1, o.beta2
    if corrections is not None:
        th1, db1, th2, db2 = corrections
        cs = _rotate(th2 if o.camera == 1 else th1, cs)
        beta1, beta2 = beta1 + db1, beta2 + db2
        th_own = th1 if o.camera == 1 else th2
    if o.camera == 1:
        rg = (beta2 + cs) @ rot.T
        v = xi + t * eta + rg - beta1  # m: tag relative to camera-1 IMU, in N1
    else:
        q = beta1 + cs - xi - t * eta
        v = q @ rot - beta2  # w = R^T q - beta_2, in N2
    res, ln = _ray_residuals(o.frame_t, o.centre_f, o.sigma, v, th_own if corrections is not None else None,
                             jacobian)
    if ln is None:
        return res, None, None
    n = len(o.times)
    tt = o.times[:, None, None]
    if o.camera == 1:
        jx = np.concatenate([ln, tt * ln, -cross(ln, rg[:, None, :])], axis=2)
    else:
        lrt = (ln.reshape(-1, 3) @ rot.T).reshape(n, 2, 3)  # L R^T
        jx = np.concatenate([-lrt, -tt * lrt, cross(lrt, q[:, None, :])], axis=2)
    jx = jx.reshape(-1, 9)
    if sensitivities is None:
        return res, jx, None
    # d r / d(theta_i, beta_i) of both agents (N-frame rows), then times the mode sensitivities
    if o.camera == 1:
        lr = (ln.reshape(-1, 3) @ rot).reshape(n, 2, 3)  # L R
        coef1 = np.concatenate([cross(ln, v[:, None, :]), -ln], axis=2)
        coef2 = np.concatenate([-cross(lr, cs[:, None, :]), lr], axis=2)
    else:
        coef2 = np.concatenate([cross(ln, v[:, None, :]), -ln], axis=2)
        coef1 = np.concatenate([-cross(lrt, cs[:, None, :]), lrt], axis=2)
    s1, s2 = sensitivities
    jz = np.concatenate([coef1 @ s1, coef2 @ s2], axis=2).reshape(2 * n, -1)
    return res, jx, jz


@dataclass
class _Fused:
    """The rays of every camera of a window in one set of arrays (camera-1 rays first), so one evaluation
    covers both cameras (:func:`_evaluate_fused`); the per-camera :class:`_Obs` keep the tag assignment."""

    parts: list[_Obs]
    times: Array
    sigma: Array
    frame_t: Array
    centre_f: Array
    beta1: Array
    beta2: Array
    cam2: Array  # (n,1) bool: ray of camera 2 (observer B2)
    cam2f: Array  # (n,1) float
    cam1f: Array  # (n,1) float
    sens: dict = field(default_factory=dict)  # id(modes) -> (modes, S_1, S_2) at every ray
    tag_offsets: tuple[bytes, Array] | None = None  # (tag assignment, C_other s of every ray's assigned tag)


def _fused(obs: list[_Obs]) -> _Fused:
    """The fused view of ``obs`` (cached for the list object: the last ``FUSED_MEMO_SIZE`` lists)."""
    for held, f in _FUSED_MEMO:
        if held is obs:
            return f
    cam2 = np.concatenate([np.full(len(o.times), o.camera == 2) for o in obs])[:, None]
    f = _Fused(obs, *(np.concatenate([getattr(o, k) for o in obs]) for k in
                      ("times", "sigma", "frame_t", "centre_f", "beta1", "beta2")),
               cam2, cam2.astype(float), 1.0 - cam2.astype(float))
    _set_fused(obs, f)
    return f


#: fused views kept (solve_ml alternates between all rays, the inliers and the variance test's rescaled rays: with
#: one slot each switch rebuilt the view and its per-time groups and mode sensitivities)
FUSED_MEMO_SIZE = 4
_FUSED_MEMO: list[tuple[list, _Fused]] = []


def _set_fused(obs: list[_Obs], f: _Fused) -> None:
    _FUSED_MEMO.insert(0, (obs, f))
    del _FUSED_MEMO[FUSED_MEMO_SIZE:]


def _rescaled_obs(obs: list[_Obs], factor: float) -> list[_Obs]:
    """``obs`` with every bearing sigma times ``factor``, and its fused view from the view of ``obs`` (the same
    arrays but sigma; the per-time groups and mode sensitivities, which depend on the times only, shared)."""
    scaled = [replace(o, sigma=o.sigma * factor) for o in obs]
    f = _fused(obs)
    _set_fused(scaled, replace(f, parts=scaled, sigma=np.concatenate([o.sigma for o in scaled]), sens=f.sens))
    return scaled


def _fused_sensitivities(f: _Fused, modes) -> tuple[Array, Array]:
    hit = f.sens.get(id(modes))
    if hit is not None and hit[0] is modes:
        return hit[1], hit[2]
    # (theta_a, beta_a) of every ray in one fancy index per agent: the same values as the per-camera
    # _mode_sensitivities, concatenated, with two copies of the (rays, 6, nz) arrays instead of six
    k = modes.index(f.times)
    s1, s2 = (np.concatenate([modes.theta[a], modes.beta[a]], axis=1)[k] for a in (0, 1))
    f.sens[id(modes)] = (modes, s1, s2)
    return s1, s2


def _evaluate_fused(f: _Fused, xi: Array, eta: Array, rot: Array, jacobian: bool = False, z: Array | None = None,
                    sensitivities: tuple[Array, Array] | None = None) -> tuple[Array, Array | None, Array | None]:
    """:func:`_evaluate` of every camera at once (the rows of each camera in turn): the same formulas with
    per-ray selections between the camera-1 form (observer B1) and the camera-2 form (observer B2).

    ``z`` applies the IMU-mode corrections (``sensitivities`` = fused (S_1, S_2) required then); with
    ``jacobian`` and ``sensitivities`` the z Jacobian is returned too."""
    n = len(f.times)
    e1 = e2 = None
    if z is not None:
        s1, s2 = sensitivities
        nz = s1.shape[2]
        e1 = (s1.reshape(-1, nz) @ z[:nz]).reshape(n, 6)
        e2 = (s2.reshape(-1, nz) @ z[nz:]).reshape(n, 6)
    res, jx, c1, c2 = _fused_core(f, xi, eta, rot, jacobian, e1, e2, sensitivities is not None)
    if jx is None or c1 is None:
        return res, jx, None
    s1, s2 = sensitivities
    nz = s1.shape[2]
    jz = np.empty((n, 2, 2 * nz))
    np.matmul(c1, s1, out=jz[:, :, :nz])
    np.matmul(c2, s2, out=jz[:, :, nz:])
    return res, jx, jz.reshape(2 * n, -1)


def _assigned_offsets(f: _Fused) -> Array:
    """``C_other s`` of every ray's assigned tag (n, 3), cached for the current assignment."""
    key = b"".join([o.tag_index.tobytes() for o in f.parts])
    if f.tag_offsets is not None and f.tag_offsets[0] == key:  # the same assignment as the last evaluation
        return f.tag_offsets[1]
    cs = np.concatenate([o.tag_rot[np.arange(len(o.times)), o.tag_index] for o in f.parts])
    f.tag_offsets = (key, cs)
    return cs


def _fused_core(f: _Fused, xi: Array, eta: Array, rot: Array, jacobian: bool, e1: Array | None, e2: Array | None,
                mode_jacobian: bool, rotations: tuple[Array, Array] | None = None
                ) -> tuple[Array, Array | None, Array | None, Array | None]:
    """Whitened residuals (2n,) of every ray with the preintegration errors ``e1``, ``e2`` ((n, 6) each: (theta_a,
    dbeta_a) of agent a at the rays' times; None = none) applied exactly; with ``jacobian`` the state Jacobian
    (2n, 9) and, with ``mode_jacobian``, the residuals' derivatives over each agent's (theta_a, beta_a) at the
    ray, (n, 2, 6) for agents 1 and 2 (times the mode sensitivities they give the z Jacobian). ``rotations``:
    ``exp([theta]x)`` of the observer's and of the observed agent's theta at every ray (n, 3, 3) when the caller
    formed them (then only the dbeta parts of e1, e2 are read)."""
    n = len(f.times)
    t = f.times[:, None]
    m2 = f.cam2
    cs = _assigned_offsets(f)
    beta1, beta2 = f.beta1, f.beta2
    th_own = rot_own = None
    if e1 is not None:
        if rotations is None:
            if e1[:, :3].any() or e2[:, :3].any():  # (the bias-only modes of refine_bias: no rotation, exp(0) = I)
                th_own = np.where(m2, e2[:, :3], e1[:, :3])
                cs = _rotate(np.where(m2, e1[:, :3], e2[:, :3]), cs)
        else:
            rot_own = rotations[0]
            cs = np.einsum("nij,nj->ni", rotations[1], cs)
        beta1, beta2 = beta1 + e1[:, 3:], beta2 + e2[:, 3:]
    p = xi + t * eta
    y = np.where(m2, beta1, beta2) + cs - f.cam2f * p  # camera 1: g = beta_2 + C_2 s; camera 2: q = h - p
    ry = np.where(m2, y @ rot, y @ rot.T)  # R g (camera 1), R^T q (camera 2)
    v = ry + f.cam1f * p - np.where(m2, beta2, beta1)
    res, ln = _ray_residuals(f.frame_t, f.centre_f, f.sigma, v, th_own, jacobian, rot_own)
    if ln is None:
        return res, None, None, None
    flat = ln.reshape(-1, 3)
    lrt = (flat @ rot.T).reshape(n, 2, 3)  # L R^T
    lr = (flat @ rot).reshape(n, 2, 3)  # L R
    m2r = m2[:, :, None]
    k_x = np.where(m2r, -lrt, ln)  # d r / d xi
    jx = np.concatenate([k_x, f.times[:, None, None] * k_x, cross(k_x, -np.where(m2, y, ry)[:, None, :])], axis=2)
    jx = jx.reshape(-1, 9)
    if not mode_jacobian:
        return res, jx, None, None
    lo = np.where(m2r, lrt, lr)
    own = np.concatenate([cross(ln, v[:, None, :]), -ln], axis=2)  # the observer's (theta, beta)
    other = np.concatenate([-cross(lo, cs[:, None, :]), lo], axis=2)  # the observed agent's
    return res, jx, np.where(m2r, other, own), np.where(m2r, own, other)


@dataclass
class _TimeGroups:
    """The rays of a fused window grouped by time stamp (rays of one time share the IMU-mode sensitivities)."""

    times: Array  # (K,) distinct ray times
    of_ray: Array  # (n,) group of every ray
    members: Array  # (K, m) rays of each group, padded with n (a row of zeros)
    own: Array  # (n,) index of the ray's observer's quantity in per-group arrays stacked agent 1, agent 2 (2K)
    other: Array  # (n,) likewise, the observed agent's


def _time_groups(f: _Fused) -> _TimeGroups:
    groups = f.sens.get("groups")
    if groups is None:
        times, of_ray = np.unique(f.times, return_inverse=True)
        n, k = len(f.times), len(times)
        order = np.argsort(of_ray, kind="stable")
        counts = np.bincount(of_ray, minlength=k)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        members = np.full((k, int(counts.max())), n)
        members[of_ray[order], np.arange(n) - first[of_ray[order]]] = order
        cam2 = f.cam2[:, 0].astype(np.int64)
        groups = f.sens["groups"] = _TimeGroups(times, of_ray, members, of_ray + k * cam2, of_ray + k * (1 - cam2))
    return groups


def _group_sensitivities(f: _Fused, modes: ImuModes) -> tuple[Array, Array]:
    """(S_1, S_2), each (K, 6, nz): d(theta_a, beta_a)/dz_a at the distinct ray times (cached per modes)."""
    key = ("groups", id(modes))
    hit = f.sens.get(key)
    if hit is not None and hit[0] is modes:
        return hit[1], hit[2]
    k = modes.index(_time_groups(f).times)
    s1, s2 = (np.concatenate([modes.theta[a], modes.beta[a]], axis=1)[k] for a in (0, 1))
    f.sens[key] = (modes, s1, s2)
    return s1, s2


#: the Gauss-Newton blocks of the joint problem at one point: (H_xx (9, 9), H_xz (9, 2 nz), D_zz = J_z^T J_z
#: (2 nz, 2 nz), g_x = J_x^T r (9,), J_z^T r (2 nz,)), bearing terms only (the prior |z|^2 adds I and z)
JointSystem = tuple[Array, Array, Array, Array, Array]


def _joint_system(f: _Fused, modes: ImuModes, xi: Array, eta: Array, rot: Array, z: Array, jacobian: bool
                  ) -> tuple[Array, JointSystem | None]:
    """Whitened residuals (2n,) with the preintegration corrected by the modes ``z`` and, with ``jacobian``, the
    Gauss-Newton blocks of :data:`JointSystem`: the products of :func:`_evaluate_fused`'s ``[J_x, J_z]`` formed
    without J_z. The rays of one time stamp share the sensitivities ``S_k = diag(S_1k, S_2k)`` (12 x 2 nz), so
    with ``C_r`` (2 x 12) the derivative of ray r over the agents' (theta, beta), ``J_z^T J_z = sum_k S_k^T M_k S_k``
    with ``M_k = sum_{r at k} C_r^T C_r`` (12 x 12), and likewise ``J_z^T J_x``, ``J_z^T r``: the sums per time are
    one batched product over the padded groups, the rest a few (6 K x nz) products per agent block."""
    groups = _time_groups(f)
    s1, s2 = _group_sensitivities(f, modes)
    nz = modes.nz
    e1 = e2 = rotations = None
    if z.any():  # (z = 0 at the start: nothing to correct)
        g1 = (s1.reshape(-1, nz) @ z[:nz]).reshape(-1, 6)
        g2 = (s2.reshape(-1, nz) @ z[nz:]).reshape(-1, 6)
        e1, e2 = g1[groups.of_ray], g2[groups.of_ray]
        # exp([theta_a]x) per time stamp (K of them), then the observer's and the observed agent's at every ray
        both = _exp_matrices(np.concatenate([g1[:, :3], g2[:, :3]]))  # (2K, 3, 3): agent 1's, then agent 2's
        rotations = (both[groups.own], both[groups.other])
    res, jx, c1, c2 = _fused_core(f, xi, eta, rot, jacobian, e1, e2, True, rotations)
    if jx is None:
        return res, None
    n = len(f.times)
    k, m = groups.members.shape
    rows = np.empty((n + 1, 2, 22))  # per ray: [C_1, C_2 | J_x | r], and a zero row for the padding
    rows[n] = 0.0
    rows[:n, :, 0:6] = c1
    rows[:n, :, 6:12] = c2
    rows[:n, :, 12:21] = jx.reshape(n, 2, 9)
    rows[:n, :, 21] = res.reshape(n, 2)
    grouped = rows[groups.members].reshape(k, 2 * m, 22)
    sums = np.swapaxes(grouped[:, :, :12], 1, 2) @ grouped  # (K, 12, 22): [M_k | N_k | q_k]
    f1, f2 = s1.reshape(-1, nz), s2.reshape(-1, nz)
    d11 = f1.T @ (sums[:, 0:6, 0:6] @ s1).reshape(-1, nz)
    d12 = f1.T @ (sums[:, 0:6, 6:12] @ s2).reshape(-1, nz)
    d22 = f2.T @ (sums[:, 6:12, 6:12] @ s2).reshape(-1, nz)
    dzz = np.empty((2 * nz, 2 * nz))
    dzz[:nz, :nz], dzz[:nz, nz:], dzz[nz:, :nz], dzz[nz:, nz:] = d11, d12, d12.T, d22
    hzx = np.concatenate([f1.T @ sums[:, 0:6, 12:21].reshape(-1, 9), f2.T @ sums[:, 6:12, 12:21].reshape(-1, 9)])
    gz = np.concatenate([f1.T @ sums[:, 0:6, 21].ravel(), f2.T @ sums[:, 6:12, 21].ravel()])
    return res, (jx.T @ jx, hzx.T, dzz, jx.T @ res, gz)


def _residuals(o: _Obs, xi: Array, eta: Array, rot: Array, jacobian: bool) -> tuple[Array, Array | None]:
    """Whitened residuals (2n,) and Jacobian (2n, 9) over (xi, eta, dphi)."""
    s = o.tags[o.tag_index]  # (n,3)
    t = o.times
    if o.camera == 1:
        g = o.beta2 + np.einsum("nij,nj->ni", o.c2, s)
        rg = g @ rot.T
        m = xi + np.outer(t, eta) + rg - o.beta1
        r = np.einsum("nji,nj->ni", o.c1, m) - o.centre
    else:
        q = o.beta1 + np.einsum("nij,nj->ni", o.c1, s) - xi - np.outer(t, eta)
        rq = q @ rot  # R^T q
        r = np.einsum("nji,nj->ni", o.c2, rq - o.beta2) - o.centre
    norm = np.sqrt(np.einsum("ni,ni->n", r, r))
    u = r / norm[:, None]
    res = np.einsum("nia,ni->na", o.basis, u) / o.sigma[:, None]
    if not jacobian:
        return res.ravel(), None
    # d u = (I - u u^T)/|r| d r ; whitened, projected: E^T (I - u u^T) = E^T - (E^T u) u^T
    etu = np.einsum("nia,ni->na", o.basis, u)
    left = (np.swapaxes(o.basis, 1, 2) - etu[:, :, None] * u[:, None, :]) / (norm * o.sigma)[:, None, None]  # (n,2,3)
    if o.camera == 1:
        a = np.swapaxes(o.c1, 1, 2)  # C1^T, dr/dxi
        d_phi = -a @ hat(rg)
    else:
        a = -np.einsum("nji,kj->nik", o.c2, rot)  # -C2^T R^T
        d_phi = -a @ hat(q)  # C2^T R^T [q]x
    jac = np.concatenate([left @ a, left @ (a * t[:, None, None]), left @ d_phi], axis=2)  # (n,2,9)
    return res.ravel(), jac.reshape(-1, 9)


def _stack_window(window: CoopWindow, use_tags: bool) -> list[_Obs]:
    out = [o for o in (_stack(window.cam1, 1, use_tags),
                       _stack(window.cam2, 2, use_tags) if window.cam2 is not None else None) if o is not None]
    return out


def _ray_sq(obs: list[_Obs], xi: Array, eta: Array, rot: Array) -> Array:
    """Squared whitened residual of every ray (n,): chi2 with 2 degrees of freedom under the noise model.

    The last result is remembered (solve_ml asks for the residuals of the same estimate several times:
    after the refinement that ended there, for the outlier split, after re-resolving the tags)."""
    key = _memo_key(obs, xi, eta, rot)
    memo = _RAY_SQ_MEMO  # one read of the global: a tuple replaced whole, so threads never see a mixture
    if memo is not None and memo[0] is obs and memo[1] == key:
        return memo[2]
    e2 = np.sum(_evaluate_fused(_fused(obs), xi, eta, rot)[0].reshape(-1, 2) ** 2, axis=1)
    _remember(obs, key, e2)
    return e2


_RAY_SQ_MEMO: tuple[list, bytes, Array] | None = None  # (obs list, key, e2) of the last evaluation


def _memo_key(obs: list[_Obs], xi: Array, eta: Array, rot: Array) -> bytes:
    return b"".join([np.asarray(xi, float).tobytes(), np.asarray(eta, float).tobytes(), np.asarray(rot, float).tobytes()]
                    + [o.tag_index.tobytes() for o in obs])


def _remember(obs: list[_Obs], key: bytes, e2: Array) -> None:
    global _RAY_SQ_MEMO
    _RAY_SQ_MEMO = (obs, key, e2)


def _rho(e2: Array, cauchy: float | None) -> Array:
    """Per-ray loss: e2 (least squares) or the Cauchy loss ``c^2 log(1 + e2 / c^2)``."""
    return e2 if cauchy is None else cauchy**2 * np.log1p(e2 / cauchy**2)


def _cost(obs: list[_Obs], xi: Array, eta: Array, rot: Array, assign: bool, cauchy: float | None = None) -> float:
    if assign:
        for o in obs:
            _assign(o, xi, eta, rot)
    return float(np.sum(_rho(_ray_sq(obs, xi, eta, rot), cauchy)))


def noise_scale_median(e2: Array) -> float:
    """Robust noise scale (1 = the sigmas are right) from the median squared ray residual (coop_common.median: the
    same value as numpy.median, without its overhead)."""
    if not len(e2) or np.isnan(e2).any():  # (numpy.median of an array with a NaN is NaN)
        return float("nan")
    return float(np.sqrt(median(e2) / CHI2_2_MEDIAN))


def _weighted_system(obs: list[_Obs], xi: Array, eta: Array, rot: Array, cauchy: float | None) -> tuple[Array, Array]:
    """Residuals and Jacobian, each ray scaled by sqrt of its IRLS weight ``1 / (1 + e2 / c^2)`` (Cauchy)."""
    return _system(obs, xi, eta, rot, cauchy)[1:]


def _system(obs: list[_Obs], xi: Array, eta: Array, rot: Array, cauchy: float | None) -> tuple[float, Array, Array]:
    """(cost as :func:`_cost` without re-assignment, weighted residuals, weighted Jacobian) in one pass."""
    res, jac, _ = _evaluate_fused(_fused(obs), xi, eta, rot, True)
    e2 = np.sum(res.reshape(-1, 2) ** 2, axis=1)
    _remember(obs, _memo_key(obs, xi, eta, rot), e2)
    cost = float(np.sum(_rho(e2, cauchy)))
    if cauchy is not None:
        w = np.repeat(1.0 / np.sqrt(1.0 + e2 / cauchy**2), 2)
        res, jac = res * w, jac * w[:, None]
    return cost, res, jac


#: a Gauss-Newton step whose predicted cost decrease is below this fraction of (1 + cost) is not tried:
#: the estimate has converged (its Mahalanobis size is ~1e-6 sigma) and the cost could not even resolve it
NEGLIGIBLE_DECREASE = 1e-12


def _negligible(step: Array, grad: Array, hess: Array, cost: float) -> bool:
    """True when the predicted decrease ``-g.s - s.H.s / 2`` of the step is below NEGLIGIBLE_DECREASE (1 + cost)."""
    predicted = -float(grad @ step) - 0.5 * float(step @ hess @ step)
    return predicted <= NEGLIGIBLE_DECREASE * (1.0 + cost)


def refine(obs: list[_Obs], xi: Array, eta: Array, rot: Array, max_iterations: int = MAX_ITERATIONS,
           cauchy: float | None = None, rough: float = 0.0, converged_step: float = CONVERGED_STEP,
           known_minima: list[tuple[Array, Array, Array, Array]] | None = None
           ) -> tuple[Array, Array, Array, float, Array, int]:
    """Levenberg-Marquardt on the whitened bearing residuals; returns (xi, eta, R, cost, J^T W J, iterations).

    With ``cauchy`` = c the loss of a ray with squared whitened residual e2 is ``c^2 log(1 + e2 / c^2)``
    (iteratively reweighted: weight ``1 / (1 + e2 / c^2)``), so gross outliers barely pull. ``rough`` > 0
    ends the iteration at the first accepted step that lowers the cost by less than that fraction (a rough
    optimum, for the intermediate scales of :func:`robust_refine`). An accepted step of squared Mahalanobis
    size below ``converged_step`` ends it (CONVERGED_STEP; POLISHED_STEP when the joint stage polishes the result).
    An iterate within SAME_MINIMUM of one of ``known_minima`` (least-squares minima with their information)
    ends it too: it is in that minimum's basin, where the iteration would end.
    """
    cost = _cost(obs, xi, eta, rot, assign=True, cauchy=cauchy)
    damping = 1e-4
    hess = np.eye(9)
    it = 0
    moved = 0.0  # Mahalanobis length (sigma) of the path since the tags were last assigned
    system = None  # (weighted residuals, Jacobian) at the current estimate when already evaluated
    for it in range(1, max_iterations + 1):
        res, jac = system if system is not None else _weighted_system(obs, xi, eta, rot, cauchy)
        system = None
        hess = jac.T @ jac
        grad = jac.T @ res
        diag = np.maximum(np.diag(hess), 1e-12)
        improved = False
        converged = False
        for attempt in range(8):
            try:
                step = -_solve_small(hess + damping * np.diag(diag), grad)
            except np.linalg.LinAlgError:
                damping *= 10
                continue
            if attempt == 0 and _negligible(step, grad, hess, cost):
                converged = True
                break
            xi_n, eta_n = xi + step[:3], eta + step[3:6]
            rot_n = _exp_vector(step[6:]) @ rot
            # a step that will not end the iteration: its Jacobian is evaluated with its cost (one pass)
            if float(step @ hess @ step) >= converged_step and it < max_iterations:
                cost_n, *sys_n = _system(obs, xi_n, eta_n, rot_n, cauchy)
            else:
                cost_n, sys_n = _cost(obs, xi_n, eta_n, rot_n, assign=False, cauchy=cauchy), None
            if cost_n <= cost:
                improved = True
                break
            damping *= 4
        if converged or not improved:
            return xi, eta, rot, cost, hess, it  # hess is J^T W J at the current estimate
        slow = cost - cost_n <= rough * cost
        xi, eta, rot, cost = xi_n, eta_n, rot_n, cost_n
        system = tuple(sys_n) if sys_n else None
        damping = max(damping / 3, 1e-9)
        if slow and rough > 0:
            return xi, eta, rot, cost, hess, it
        if known_minima and any(_same_minimum((xi, eta, rot), b) for b in known_minima):
            return xi, eta, rot, cost, hess, it
        # Mahalanobis size of the step (whitened units): below 1e-3 sigma the estimate has converged
        size = float(step @ hess @ step)
        moved += math.sqrt(max(size, 0.0))
        if size < converged_step and it % 3 != 0:
            if moved < ASSIGNMENT_MOVE:
                _mark_assigned(obs, xi, eta, rot)
            return xi, eta, rot, cost, hess, it
        if it % 3 == 0:  # re-resolve tag assignment as the estimate moves
            before = [o.tag_index.copy() for o in obs]
            cost = _cost(obs, xi, eta, rot, assign=True, cauchy=cauchy)
            moved = 0.0
            if not all(np.array_equal(b, o.tag_index) for b, o in zip(before, obs, strict=True)):
                system = None  # another assignment: the Jacobian is re-evaluated
            elif size < converged_step:  # converged, and the assignment stands there
                return xi, eta, rot, cost, hess, it
    _, jac = _weighted_system(obs, xi, eta, rot, cauchy)
    return xi, eta, rot, cost, jac.T @ jac, it


def robust_refine(obs: list[_Obs], xi: Array, eta: Array, rot: Array) -> tuple[Array, Array, Array, float, int]:
    """Cauchy-loss LM with a graduated scale: from the start's median residual down to CAUCHY_SCALE noise scales.

    Returns (xi, eta, R, robust noise scale at the optimum, total iterations).
    """
    _cost(obs, xi, eta, rot, assign=True)  # resolve the tag assignment at the start
    scale = noise_scale_median(_ray_sq(obs, xi, eta, rot))
    c = CAUCHY_SCALE * max(1.0, scale)
    total = 0
    for _ in range(8):  # the intermediate scales need only a rough optimum
        xi, eta, rot, _, _, iters = refine(obs, xi, eta, rot, max_iterations=GRADUATED_ITERATIONS, cauchy=c,
                                           rough=ROUGH_DECREASE)
        total += iters
        scale = noise_scale_median(_ray_sq(obs, xi, eta, rot))
        target = CAUCHY_SCALE * max(1.0, scale)
        if c <= 1.01 * target:
            break
        c = max(target, c / 4.0)
    # the robust optimum only classifies the rays (outliers far beyond OUTLIER_CHI2) and starts the plain
    # least squares on the inliers, which converges fully: 1e-2 sigma (POLISHED_STEP) is enough here
    xi, eta, rot, _, _, iters = refine(obs, xi, eta, rot, cauchy=c, converged_step=POLISHED_STEP)
    scale = noise_scale_median(_ray_sq(obs, xi, eta, rot))
    return xi, eta, rot, scale, total + iters


def _subset(o: _Obs, keep: Array) -> _Obs:
    return replace(o, times=o.times[keep], c1=o.c1[keep], c2=o.c2[keep], beta1=o.beta1[keep],
                   beta2=o.beta2[keep], bearing=o.bearing[keep], basis=o.basis[keep], sigma=o.sigma[keep],
                   tag_index=o.tag_index[keep].copy(), frame_t=o.frame_t[keep], centre_f=o.centre_f[keep],
                   tag_rot=o.tag_rot[keep], image=o.image[keep], slot=o.slot[keep], assigned_at=None)


def _split_inliers(obs: list[_Obs], xi: Array, eta: Array, rot: Array, e2: Array | None = None
                   ) -> tuple[list[_Obs], Array, float]:
    """Inlier rays (squared whitened residual below OUTLIER_CHI2 x the noise scale^2), the outlier mask
    over all rays, and the a posteriori variance factor of the inliers (sum e2 / (2 n_in - 9)).
    ``e2``: the squared whitened residuals of every ray (default: the bearing-only ones at the unknowns)."""
    if e2 is None:
        e2 = _ray_sq(obs, xi, eta, rot)
    s2 = max(1.0, noise_scale_median(e2) ** 2)
    outlier = e2 > OUTLIER_CHI2 * s2
    for _ in range(3):  # re-estimate the scale from the inliers, then re-classify
        n_in = int(np.sum(~outlier))
        s2_post = float(np.sum(e2[~outlier]) / max(2 * n_in - 9, 1))
        new = e2 > OUTLIER_CHI2 * max(1.0, s2_post)
        if np.array_equal(new, outlier):
            break
        outlier = new
    n_in = int(np.sum(~outlier))
    s2_post = float(np.sum(e2[~outlier]) / max(2 * n_in - 9, 1))
    out, at = [], 0
    for o in obs:
        n = len(o.times)
        keep = ~outlier[at:at + n]
        at += n
        if np.all(keep):
            out.append(o)  # nothing rejected: the same rays (and their cached mode sensitivities)
        elif np.any(keep):
            out.append(_subset(o, keep))
    return out, outlier, s2_post


#: squared Mahalanobis distance (whitened units, least-squares information) below which an estimate is in the
#: basin of a least-squares minimum already found (1 sigma: within it the quadratic model holds, the iteration
#: ends at that minimum; converged minima of one basin differ by ~1e-2 sigma, distinct basins by many sigma)
SAME_MINIMUM = 1.0


def _log_vector(r: Array) -> Array:
    """``geometry.so3_log`` of one rotation matrix (3,): ``theta / sin(theta)`` times the axial vector of the
    antisymmetric part, theta = atan2(|axial|, (tr R - 1) / 2), in Python floats (scipy's Rotation costs ~0.8 ms a
    call here, and refine asks for one per iterate and known minimum). Beyond 150 deg (where the axial vector
    loses the precision of the axis) scipy's."""
    m = r.tolist()
    x = 0.5 * (m[2][1] - m[1][2])
    y = 0.5 * (m[0][2] - m[2][0])
    z = 0.5 * (m[1][0] - m[0][1])
    c = 0.5 * (m[0][0] + m[1][1] + m[2][2] - 1.0)
    if c < -0.866:
        from vifuse_cli.geometry import so3_log

        return so3_log(r)
    s = math.sqrt(x * x + y * y + z * z)
    theta = math.atan2(s, c)
    k = 1.0 + theta * theta / 6.0 if s < 1e-8 else theta / s  # theta / sin(theta)
    return np.array([k * x, k * y, k * z])


def _same_minimum(a: tuple[Array, Array, Array], b: tuple[Array, Array, Array, Array]) -> bool:
    """True when the unknowns ``a`` are within SAME_MINIMUM (Mahalanobis, b's information) of the minimum ``b``."""
    d = np.concatenate([a[0] - b[0], a[1] - b[1], _log_vector(a[2] @ b[2].T)])
    return float(d @ b[3] @ d) < SAME_MINIMUM


def start_unknowns(window: CoopWindow, sol: Solution) -> tuple[Array, Array, Array] | None:
    """Window-start unknowns (xi_A, eta_A, R_A) from a solution's state at t_ref (inverse of coop_state_at_reference)."""
    if "xi_a" in sol.extra:
        return np.asarray(sol.extra["xi_a"]), np.asarray(sol.extra["eta_a"]), np.asarray(sol.extra["rot_a"])
    if sol.position is None or sol.velocity is None or sol.rotation is None:
        return None
    ref = window.reference
    assert ref.rot_2 is not None and ref.vel_2 is not None and ref.beta_2 is not None
    c1, c2, t = ref.rot_1[0], ref.rot_2[0], float(ref.times[0])
    rot_a = c1 @ sol.rotation @ c2.T
    eta = c1 @ sol.velocity - rot_a @ ref.vel_2[0] + ref.vel_1[0]
    xi = c1 @ sol.position - eta * t - rot_a @ ref.beta_2[0] + ref.beta_1[0]
    return xi, eta, rot_a


def reference_jacobian(window: CoopWindow, eta_a: Array, rot_a: Array, xi_a: Array) -> Array:
    """d(P, V, dR) / d(xi_A, eta_A, dphi) at t_ref (9x9), see the module docstring for the order."""
    ref = window.reference
    assert ref.rot_2 is not None and ref.vel_2 is not None and ref.beta_2 is not None
    c1t = ref.rot_1[0].T
    t = float(ref.times[0])
    g = np.zeros((9, 9))
    g[0:3, 0:3] = c1t
    g[0:3, 3:6] = t * c1t
    g[0:3, 6:9] = -c1t @ hat(rot_a @ ref.beta_2[0])
    g[3:6, 3:6] = c1t
    g[3:6, 6:9] = -c1t @ hat(rot_a @ ref.vel_2[0])
    g[6:9, 6:9] = c1t
    return g


def _mean_specific_force(times: Array, beta: Array) -> Array:
    """Least-squares ``c`` in ``beta(t) ~ c t^2 / 2 + d t^3``: the window's mean specific force (in N)."""
    basis = np.stack([0.5 * times**2, times**3], axis=1)
    coef, *_ = np.linalg.lstsq(basis, beta, rcond=None)
    return coef[0]


def _rotation_between(a: Array, b: Array) -> Array:
    """Smallest rotation taking unit direction ``a`` to ``b``."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        return np.eye(3) if c > 0 else so3_exp(np.pi * _any_normal(a))
    return so3_exp(axis / s * np.arctan2(s, c))


def _any_normal(a: Array) -> Array:
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    n = np.cross(a, helper)
    return n / np.linalg.norm(n)


def translations_for_rotations(window: CoopWindow, rots: Array, reweight: int = 1) -> tuple[Array, Array]:
    """``coop_common.solve_translation(window, R, reweight, angular=True)`` for many rotations ``rots`` (B, 3, 3)
    at once: (xi_A (B, 3), eta_A (B, 3)). The same passes (angular weights 1 / (sigma lambda), lambda from the
    previous pass) with the normal equations of every rotation formed and solved in one batch; a rotation whose
    Jacobi-equilibrated normal matrix is ill-conditioned (condition above 1e6, where solve_translation switches to
    the explicit rows) is solved by solve_translation itself."""
    from vifuse_cli.solvers.coop_common import camera_rows, projected_normal

    rows1, rows2 = camera_rows(window)
    nb = len(rots)
    rot_t = np.swapaxes(rots, 1, 2)
    if rows2 is None:
        d = np.broadcast_to(rows1.direction, (nb,) + rows1.direction.shape)
        t, sig = rows1.times, rows1.sigma
        f = rows1.offset_fixed - rows1.offset_rot @ rot_t
    else:
        d = np.concatenate([np.broadcast_to(rows1.direction, (nb,) + rows1.direction.shape), rows2.direction @ rot_t],
                           axis=1)
        t = np.concatenate([rows1.times, rows2.times])
        f = np.concatenate([rows1.offset_fixed, rows2.offset_fixed]) - \
            np.concatenate([rows1.offset_rot, rows2.offset_rot]) @ rot_t
        sig = np.concatenate([rows1.sigma, rows2.sigma])
    sigma = np.where(sig > 0, sig, 1.0)
    tbar = float(t.mean())
    phi = np.empty((len(t), 2))
    phi[:, 0] = 1.0
    phi[:, 1] = t - tbar
    phi = np.broadcast_to(phi, (nb,) + phi.shape)  # (projected_normal takes the batch shape from phi)
    weights = np.broadcast_to(1.0 / sigma, (nb, len(t)))
    xi = eta = np.zeros((nb, 3))
    ill = np.zeros(nb, dtype=bool)
    for it in range(reweight + 1):
        if it > 0:
            lam = np.abs(np.einsum("bni,bni->bn", d, xi[:, None, :] + t[:, None] * eta[:, None, :] - f))
            floor = 1e-3 * np.maximum(np.median(lam, axis=1), 1e-9)
            weights = 1.0 / (sigma * np.maximum(lam, floor[:, None]))
        normal, rhs = projected_normal(d, phi, f, weights)
        diag = np.einsum("bii->bi", normal)
        scale = 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0))
        scaled = normal * scale[:, :, None] * scale[:, None, :]
        with np.errstate(all="ignore"):
            ev = np.linalg.eigvalsh(scaled)
            ill = ill | ~(ev[:, 0] > 1e-6 * ev[:, -1]) | ~np.all(diag > 0, axis=1)
            ok = ~ill
            y = np.zeros((nb, 6))
            if ok.any():
                y[ok] = np.linalg.solve(scaled[ok], (rhs * scale)[ok][:, :, None])[:, :, 0] * scale[ok]
        eta = y[:, 1::2]
        xi = y[:, 0::2] - eta * tbar
    for k in np.flatnonzero(ill):  # (rare) the reference, with its explicit-rows fallback
        xi[k], eta[k], _ = solve_translation(window, rots[k], reweight=reweight, angular=True)
    return xi, eta


def residual_rms_for_rotations(window: CoopWindow, xi: Array, eta: Array, rots: Array) -> Array:
    """``coop_common.residual_rms`` (RMS midpoint bearing angle, both cameras) of B candidates at once: (B,)."""
    from vifuse_cli.solvers.coop_common import camera_rows

    rows1, rows2 = camera_rows(window)
    rot_t = np.swapaxes(rots, 1, 2)
    total, count = 0.0, 0
    for rows in (rows1, rows2):
        if rows is None:
            continue
        ray = rows.sign * (xi[:, None, :] + rows.times[:, None] * eta[:, None, :] + rows.offset_rot @ rot_t
                           - rows.offset_fixed)
        meas = rows.direction if rows.sign > 0 else rows.direction @ rot_t
        diff = ray / np.sqrt(np.einsum("bni,bni->bn", ray, ray))[:, :, None] - meas
        angle = 2.0 * np.arcsin(np.minimum(0.5 * np.sqrt(np.einsum("bni,bni->bn", diff, diff)), 1.0))
        total = total + np.einsum("bn,bn->b", angle, angle)
        count += angle.shape[1]
    return np.sqrt(total / count) if count else np.full(len(rots), np.nan)


def yaw_sweep_starts(window: CoopWindow, steps: int = 36, keep: int = 4) -> dict[str, Solution]:
    """Starts for windows without synchronized pairs (one camera, or delayed camera 2).

    Both bodies' mean specific force over the window points (nearly) up in N1 and N2 (the relative
    rotation must map one to the other: roll and pitch of R_A); the heading about that axis is swept
    in ``steps`` steps, (xi_A, eta_A) solved linearly for each (angular weights, both cameras), and the
    ``keep`` best local minima of the midpoint residual over the heading returned (as window-start unknowns in ``extra``).
    Every heading at once (:func:`translations_for_rotations`, :func:`residual_rms_for_rotations`).
    """
    imu = window.cam1.imu
    assert imu.beta_2 is not None
    up_1 = _mean_specific_force(imu.times, imu.beta_1)
    up_2 = _mean_specific_force(imu.times, imu.beta_2)
    if not (np.linalg.norm(up_1) > 0 and np.linalg.norm(up_2) > 0):
        return {}
    up_1, up_2 = up_1 / np.linalg.norm(up_1), up_2 / np.linalg.norm(up_2)
    base = _rotation_between(up_2, up_1)
    psis = np.arange(steps) * (2 * np.pi / steps)
    rots = so3_exp(up_1[None, :] * psis[:, None]) @ base
    xi, eta = translations_for_rotations(window, rots, reweight=1)
    costs = residual_rms_for_rotations(window, xi, eta, rots)
    # local minima of the cost around the circle (distinct basins), best first
    minima = [k for k in range(steps) if costs[k] <= costs[k - 1] and costs[k] <= costs[(k + 1) % steps]]
    minima.sort(key=lambda k: costs[k])
    return {f"yaw-sweep {np.degrees(psis[k]):.0f}": Solution(extra={"xi_a": xi[k], "eta_a": eta[k], "rot_a": rots[k]})
            for k in minima[:keep]}


def half_turn_starts(window: CoopWindow, name: str, rot: Array) -> list[tuple[str, tuple[Array, Array, Array]]]:
    """Starts for the mirror basins of one-camera windows: R_A turned by a half turn about the mean specific force
    (up) and about B2's x and y axes (the symmetric tag pattern), (xi_A, eta_A) solved linearly for each."""
    up = _mean_specific_force(window.cam1.imu.times, window.cam1.imu.beta_1)
    up = up / max(np.linalg.norm(up), 1e-12)
    out = []
    for axis_name, axis in (("up", up), ("x", rot @ np.array([1.0, 0, 0])), ("y", rot @ np.array([0, 1.0, 0]))):
        rot_f = so3_exp(np.pi * axis) @ rot
        xi_f, eta_f, _ = solve_translation(window, rot_f, reweight=1, angular=True)
        out.append((f"{name} flipped {axis_name}", (xi_f, eta_f, rot_f)))
    return out


def separated_start(window: CoopWindow) -> Solution | None:
    """The ``separated`` closed form's estimate (coop_separated: R_A by Procrustes over the synchronized pairs, then
    (xi_A, eta_A) by the angular-weighted translation solve, both as solve_separated computes them) as window-start
    unknowns in ``extra``, without its statuses, diagnostics and outlier trimming; None where solve_separated gives
    no estimate (fewer than 2 pairs, collinear pairs) or the solve fails."""
    from vifuse_cli.solvers.coop_common import COLLINEAR_SNR_MIN
    from vifuse_cli.solvers.coop_separated import MIN_PAIRS, _pairs_rotation

    if window.cam2 is None or len(window.cam2) == 0 or len(window.sync_pairs) < MIN_PAIRS:
        return None
    try:
        with np.errstate(all="ignore"):
            rot_a, _, snr, _ = _pairs_rotation(window)
            if not snr >= COLLINEAR_SNR_MIN:
                return None
            xi, eta, _ = solve_translation(window, rot_a, reweight=2, angular=True)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError):
        return None
    return Solution(extra={"method": "separated", "xi_a": xi, "eta_a": eta, "rot_a": rot_a})


def default_initializers() -> dict[str, Callable[[CoopWindow], Solution]]:
    """The closed forms ML may start from (analytic when its module is available)."""
    from vifuse_cli.solvers.coop_linear import solve_linear, solve_linear_weighted
    from vifuse_cli.solvers.coop_separated import solve_separated

    inits: dict[str, Callable[[CoopWindow], Solution]] = {"separated": solve_separated,
                                                          "linear-weighted": solve_linear_weighted,
                                                          "linear": solve_linear}
    try:
        from vifuse_cli.solvers.coop_analytic import solve_analytic
    except ImportError:
        pass
    else:
        inits = {"analytic": solve_analytic, **inits}
    return inits


def accel_bias_unknown(window: CoopWindow) -> bool:
    """True when the window's diagnostics say a drone's accelerometer bias was not supplied in full (window
    stage source ``accel=static``, ``accel=zero`` or ``accel=single`` in ``bias_source_1/2``: only ``given``
    counts as known); False without such diagnostics."""
    diag = window.diagnostics or {}
    for i in ("1", "2"):
        for part in str(diag.get(f"bias_source_{i}") or "").split(";"):
            key, _, value = part.strip().partition("=")
            if key == "accel" and value in UNSUPPLIED_ACCEL_SOURCES:
                return True
    return False


def solve_ml(window: CoopWindow, initial: dict[str, Solution] | None = None, use_tags: bool = True,
             imu_noise: bool = True, accel_bias: bool | str | None = None,
             accel_bias_prior_sigma: float = ACCEL_BIAS_PRIOR_SIGMA,
             initializers: dict[str, Callable[[CoopWindow], Solution]] | None = None,
             gyro_bias: bool | str | None = None, gyro_bias_prior_sigma: float = GYRO_BIAS_PRIOR_SIGMA) -> Solution:
    """Maximum likelihood (bearing angles, both cameras, lever arms exact) from the best closed form.

    ``initial`` maps method name -> an already computed Solution; when none of them is a close start, the
    missing closed forms are run lazily, cheapest first, until one start has a whitened residual RMS
    below 10 (``separated`` as :func:`separated_start` first). Every start is ranked by its least median of
    squares; the bearing-only least squares runs from the best, and from the next ones when that does not reach
    a median residual within 3 sigma without outliers (a start reaching a basin already explored is skipped).
    With IMU modes and two synchronized cameras a basin whose bearing-only minimum is not consistent is judged by
    the joint stage from it (:data:`JOINT_CONSISTENCY_CHECK`: the IMU errors and biases the bearing-only model
    ignores make every such minimum inconsistent on detected data): accepted when the joint residuals' median is
    within 3 sigma; only then are the lazy closed forms computed one at a time, and the robust stage
    (:func:`robust_refine`) runs only when no basin is accepted. ``candidate_costs``: robust noise scales
    (median-based, 1 = the stated sigmas) of the bearing-only residuals at each distinct minimum explored, the
    selected one first. ``initializers`` replaces closed forms of :func:`default_initializers` by name for that
    lazy run (the same estimator computed another way, e.g. the analytic starts of many windows batched by
    ``solvers.dataset``); the order and the choice are unchanged.

    With ``imu_noise`` (and nonzero ``window.noise_1/2``) a second stage estimates the preintegration
    errors jointly (coop_imu_modes): the state at t_ref then uses the corrected reference preintegration
    and the covariance counts the IMU noise too (columns (P, V, dR) as above).

    With ``accel_bias`` (True; ``"auto"``: :func:`accel_bias_unknown`; None: ESTIMATE_ACCEL_BIAS) each drone's
    constant residual accelerometer bias joins that stage (3 unknowns each, zero-mean prior of
    ``accel_bias_prior_sigma`` m/s^2 per axis, :func:`with_accel_bias`; first alone by :func:`refine_bias`; the
    stage runs then even without IMU noise). Only part of the two biases is observable (the rest is confounded
    with the tilt, and between the drones when they do not rotate): the prior keeps the problem well posed.
    ``accel_bias`` of the Solution is the relative bias ``R b_2 - b_1`` in B1 at t_ref; ``extra`` holds
    ``accel_bias_1`` / ``accel_bias_2`` (each drone's, in its body frame) and ``accel_bias_relative_cov`` (3x3,
    None without bearing sigmas). The rays are re-classified (outliers) with the bias
    estimated, since an unmodelled bias makes whole stretches of rays look like outliers.

    With ``gyro_bias`` (True; ``"auto"``: :func:`gyro_bias_sources_unknown`, per drone; None: ESTIMATE_GYRO_BIAS)
    each drone's constant gyro bias joins that stage too (3 unknowns each; zero-mean prior of
    ``gyro_bias_prior_sigma`` rad/s per axis for a drone whose bias the window stage did not supply, of
    GYRO_RESIDUAL_SIGMA for the other one). Its columns are first order around a linearization point, so the
    window is solved again re-integrated at each estimate (:func:`rebias_window`, the previous answer as the only
    start), with the stated IMU noise, until the step is below GYRO_RELINEARIZED_SD of its sd (GYRO_RELINEARIZED /
    span without bearing sigmas), and once more at the last estimate with the variance-component test; the answer is
    that last solve's (GYRO_RELINEARIZATIONS solves at most). A bias beyond MAX_PLAUSIBLE_GYRO_BIAS ends the
    relinearization and makes an ``ok`` answer ``implausible_bias``. ``gyro_bias`` of the Solution is the
    relative gyro bias ``R b_2 - b_1`` in B1 at t_ref; ``extra`` holds ``gyro_bias_1`` / ``gyro_bias_2`` (each
    drone's total bias, in its body frame), ``gyro_bias_sd_1`` / ``gyro_bias_sd_2`` (their marginal sd, None
    without bearing sigmas), ``gyro_bias_relative_cov`` and ``gyro_relinearizations`` (solves made, with the step
    sizes ``gyro_bias_steps``). The IMU variance test
    (:func:`imu_variance_refit`) leaves the bias columns out: it sees the noise the biases do not explain.
    """
    if accel_bias is None:
        accel_bias = ESTIMATE_ACCEL_BIAS
    if accel_bias == "auto":
        accel_bias = accel_bias_unknown(window)
    elif not isinstance(accel_bias, bool):
        raise ValueError(f"accel_bias must be True, False or 'auto', not {accel_bias!r}")
    if gyro_bias is None:
        gyro_bias = ESTIMATE_GYRO_BIAS
    if gyro_bias == "auto":
        unknown = gyro_bias_sources_unknown(window)
    elif isinstance(gyro_bias, bool):
        unknown = (gyro_bias, gyro_bias)
    else:
        raise ValueError(f"gyro_bias must be True, False or 'auto', not {gyro_bias!r}")
    accel_sigma = accel_bias_prior_sigma if accel_bias else None
    if not any(unknown):
        return _solve_ml_once(window, initial, use_tags, imu_noise, BiasColumns(accel_sigma), initializers, False)
    start = time.perf_counter()
    sigmas = (gyro_bias_prior_sigma if unknown[0] else GYRO_RESIDUAL_SIGMA,
              gyro_bias_prior_sigma if unknown[1] else GYRO_RESIDUAL_SIGMA)
    span = max(float(window.reference.times[0]), float(np.max(window.cam1.imu.times, initial=0.0)), 1e-9)
    lin = np.zeros((2, 3))
    current, starts, steps, solves = window, initial, [], 0

    def estimate(sol: Solution) -> Array | None:
        if "gyro_bias_1" not in sol.extra or "xi_a" not in sol.extra:
            return None
        return np.stack([sol.extra["gyro_bias_1"], sol.extra["gyro_bias_2"]])

    # relinearize with the stated IMU noise (the variance-component test is a yes / no decision that can flip
    # between nearby linearization points and keep the iteration from settling), then one solve with the test
    while solves < GYRO_RELINEARIZATIONS - 1:
        solves += 1
        sol = _solve_ml_once(current, starts, use_tags, imu_noise, BiasColumns(accel_sigma, sigmas, lin),
                             initializers, starts is not initial, variance_test=False)
        est = estimate(sol)
        if est is None:  # (no joint stage: a status from before it)
            sol.extra.update(gyro_relinearizations=solves, gyro_bias_steps=steps,
                             solve_us=(time.perf_counter() - start) * 1e6)
            return sol
        step = np.abs(est - lin)
        steps.append(float(np.max(step)))
        if not np.all(np.isfinite(est)) or float(np.max(np.abs(est))) > MAX_PLAUSIBLE_GYRO_BIAS:
            break  # no plausible bias to relinearize at: the last plausible point stays
        sd = sol.extra.get("gyro_bias_sd_1"), sol.extra.get("gyro_bias_sd_2")
        if sd[0] is not None and sd[1] is not None and np.all(np.stack(sd) > 0):
            converged = bool(np.all(step < GYRO_RELINEARIZED_SD * np.stack(sd)))
        else:
            converged = steps[-1] * span < GYRO_RELINEARIZED
        try:
            current = rebias_window(window, est)
        except ValueError:
            break
        lin = est
        starts = {"gyro-relinearized": Solution(extra={"xi_a": sol.extra["xi_a"], "eta_a": sol.extra["eta_a"],
                                                       "rot_a": sol.extra["rot_a"]})}
        if converged:
            break
    solves += 1
    sol = _solve_ml_once(current, starts, use_tags, imu_noise, BiasColumns(accel_sigma, sigmas, lin), initializers,
                         starts is not initial, variance_test=True)
    est = estimate(sol)
    if est is not None:
        steps.append(float(np.max(np.abs(est - lin))))
        norm = float(np.max(np.linalg.norm(est, axis=1)))
        if sol.status == "ok" and not norm <= MAX_PLAUSIBLE_GYRO_BIAS:
            sol.status = (f"implausible_bias: |b_g| {norm:.2g} rad/s > {MAX_PLAUSIBLE_GYRO_BIAS} (beyond any MEMS "
                          "turn-on gyro bias: the window does not separate the gyro biases from the motion)")
            sol.covariance = None
    sol.extra.update(gyro_relinearizations=solves, gyro_bias_steps=steps, solve_us=(time.perf_counter() - start) * 1e6)
    return sol


def _solve_ml_once(window: CoopWindow, initial: dict[str, Solution] | None, use_tags: bool, imu_noise: bool,
                   biases: BiasColumns, initializers: dict[str, Callable[[CoopWindow], Solution]] | None,
                   trusted_start: bool, variance_test: bool = True) -> Solution:
    """:func:`solve_ml` at one linearization point of the gyro-bias columns (``biases``); ``trusted_start``: the
    starts given are the previous linearization's answer, no closed form is run; ``variance_test``: the IMU
    variance components (:func:`imu_variance_refit`) are estimated (else the stated noise is kept)."""
    accel_bias = biases.accel_sigma is not None
    accel_bias_prior_sigma = biases.accel_sigma if accel_bias else ACCEL_BIAS_PRIOR_SIGMA
    gyro = biases.gyro_sigma is not None
    estimating = accel_bias or gyro
    start = time.perf_counter()
    status = count_status(window)
    if status is not None:
        return Solution(status=status, extra={"method": "ml"})
    obs = _stack_window(window, use_tags)
    n_res = 2 * sum(len(o.times) for o in obs)
    scores: dict[int, float] = {}  # least-median-of-squares score of each start evaluated so far (by id)

    def score(unk: tuple[Array, Array, Array]) -> Array:
        for o in obs:
            _assign(o, *unk)
        return _ray_sq(obs, *unk)

    def close_enough(sol: Solution) -> bool:
        unk = start_unknowns(window, sol)
        if unk is None or not all(np.all(np.isfinite(x)) for x in unk):
            return False
        e2 = score(unk)
        scores[id(sol)] = noise_scale_median(e2)
        return bool(np.sqrt(np.sum(e2) / max(n_res, 1)) < GOOD_START_RMS)

    modes = build_modes(window) if imu_noise else None
    noise_modes = modes is not None
    bias_modes = None
    if estimating:
        bias_modes = with_biases(window, None, biases)
        modes = bias_modes if modes is None else with_biases(window, modes, biases)
    # with the joint stage to polish it, the bearing-only least squares needs only POLISHED_STEP convergence
    ls_step = START_STEP if modes is not None else CONVERGED_STEP
    joint_iterations = BIAS_ITERATIONS if estimating else 6
    # with two synchronized cameras (no mirror basin, Property 2) the joint stage may accept a start's basin
    check_joint = JOINT_CONSISTENCY_CHECK and modes is not None and len(window.sync_pairs) >= 2
    joint_start = None  # (accepted result, the check's (xi, eta, R, z, joint information) on every ray)

    # the closed forms given (already computed for other methods) first; then the missing ones lazily,
    # cheapest first, until one start is close enough. With the joint check, the first missing one that gives a
    # start is refined before the next is computed (on detected data no start is close enough to the
    # bearing-only model, and the first basin is the answer): the rest only when its basin is not accepted
    initial = dict(initial or {})
    defaults = default_initializers()
    default_separated = defaults.get("separated")
    inits = {**defaults, **(initializers or {})}
    lazy = [] if trusted_start or any(close_enough(sol) for sol in initial.values()) else [
        n for n in ("separated", "analytic", "linear-weighted", "linear") if n in inits and n not in initial]

    def run_lazy() -> dict[str, Solution]:
        """The next lazily computed closed forms: until one is close enough (with the joint check: one start)."""
        new: dict[str, Solution] = {}
        while lazy:
            name = lazy.pop(0)
            if name == "separated" and inits[name] is default_separated:
                # its estimate without the Solution around it (statuses, diagnostics, outlier trimming: what a
                # start does not need); when it is not close enough, the method itself (its trimming may help)
                sol = separated_start(window)
                if sol is not None and close_enough(sol):
                    new[name] = sol
                    break
            try:
                with np.errstate(all="ignore"):
                    sol = inits[name](window)
            except (np.linalg.LinAlgError, ValueError, FloatingPointError):
                continue
            new[name] = sol
            if close_enough(sol) or (check_joint and start_unknowns(window, sol) is not None):
                break
        return new

    def ranked(sols: dict[str, Solution]) -> list[tuple[str, tuple[Array, Array, Array]]]:
        """The finite starts of ``sols``, least median of squares first."""
        out = []
        for name, sol in sols.items():
            unk = start_unknowns(window, sol)
            if unk is None or not all(np.all(np.isfinite(x)) for x in unk):
                continue
            lms = scores[id(sol)] if id(sol) in scores else noise_scale_median(score(unk))
            out.append((lms, name, unk))  # least median of squares
        out.sort(key=lambda r: r[0])
        return [(name, unk) for _, name, unk in out]

    initial.update(run_lazy())
    if len(window.sync_pairs) < 2:  # no Property-2 start: sweep the heading about gravity
        initial = {**initial, **yaw_sweep_starts(window)}
    queue = ranked(initial)
    while not queue and lazy:
        queue = ranked(run_lazy())
    if not queue:
        return Solution(status="solver_failed: no closed-form start", extra={"method": "ml"})
    results = []
    flipped = False
    basins: list[tuple[Array, Array, Array, Array]] = []  # least-squares minima reached so far (with J^T J)
    # (check mode) starts awaiting the robust stage: (name, start, iterations, robust scale of its least squares)
    deferred: list[tuple[str, tuple[Array, Array, Array], int, float]] = []
    done = False  # a start's basin accepted
    # one-camera windows (no Property-2 rotation): a consistent basin does not end the search, since its mirror
    # (a half turn about gravity) can be consistent too; that flip is refined by least squares as well and the
    # least-squares cost decides between the consistent minima (EXPLORE_ONE_CAMERA)
    explore = EXPLORE_ONE_CAMERA and len(window.sync_pairs) < 2
    explored: list[tuple[float, tuple]] = []  # (cost, results entry) of the consistent least-squares minima
    while queue:
        name, (xi, eta, rot) = queue.pop(0)
        if explored:  # exploring: least squares only, a basin reached already ends the start
            xi_l, eta_l, rot_l, _, hess_l, iters = refine(obs, xi.copy(), eta.copy(), rot.copy(),
                                                          converged_step=ls_step, known_minima=basins)
            if any(_same_minimum((xi_l, eta_l, rot_l), b) for b in basins):
                continue
            basins.append((xi_l, eta_l, rot_l, hess_l))
            e2 = _ray_sq(obs, xi_l, eta_l, rot_l)
            scale = noise_scale_median(e2)
            if scale < CONSISTENT_RMS and float(np.max(e2)) <= OUTLIER_CHI2 * max(1.0, scale**2):
                explored.append((float(np.sum(e2)), (scale, name, xi_l, eta_l, rot_l, iters, hess_l)))
            continue
        # plain least squares first: when no ray is beyond the outlier threshold it is the answer. A start whose
        # least squares reaches the basin of a minimum already explored (within SAME_MINIMUM of it: refine stops
        # there) would only find that minimum again, not consistent and with the same robust optimum (the costly
        # part on detected data): it is skipped
        xi_l, eta_l, rot_l, _, hess_l, iters = refine(obs, xi.copy(), eta.copy(), rot.copy(), converged_step=ls_step,
                                                      known_minima=basins)
        if not any(_same_minimum((xi_l, eta_l, rot_l), b) for b in basins):
            e2 = _ray_sq(obs, xi_l, eta_l, rot_l)
            scale = noise_scale_median(e2)
            if scale < CONSISTENT_RMS and float(np.max(e2)) <= OUTLIER_CHI2 * max(1.0, scale**2):
                if explore:
                    explored.append((float(np.sum(e2)), (scale, name, xi_l, eta_l, rot_l, iters, hess_l)))
                    basins.append((xi_l, eta_l, rot_l, hess_l))
                    # the half turn about gravity of this minimum only (the mirror basin of the symmetric tags):
                    # the other queued starts and the other flips found no further basin on the benchmark windows
                    queue = half_turn_starts(window, name, rot_l)[:1]
                    flipped = True
                    continue
                results.append((scale, name, xi_l, eta_l, rot_l, iters, hess_l))
                done = True
                break
            basins.append((xi_l, eta_l, rot_l, hess_l))
            if check_joint:
                # the bearing-only minimum is not consistent, but the IMU errors (and biases) it ignores may be why
                # (detected data: every bearing-only minimum is 3-13 x the noise): the joint stage from it decides.
                # When the joint residuals' median is within the noise the basin is the answer; the other starts
                # and the robust stage (which only serve to find a consistent basin) are not needed. Otherwise the
                # other starts are tried first, the robust stage only when none is accepted (below)
                joint_try = _joint_from(obs, modes, bias_modes, xi_l, eta_l, rot_l, joint_iterations)
                if joint_try[0] < CONSISTENT_RMS:
                    results.append((scale, name, xi_l, eta_l, rot_l, iters, hess_l))
                    joint_start = (results[-1], joint_try[1])
                    done = True
                    break
                deferred.append((name, (xi, eta, rot), iters, scale))
            else:
                xi, eta, rot, scale, more = robust_refine(obs, xi.copy(), eta.copy(), rot.copy())
                results.append((scale, name, xi, eta, rot, iters + more, None))
                if scale < CONSISTENT_RMS:  # median residual consistent with the noise
                    done = True
                    break
        while not queue and lazy:  # the start's basin was not accepted: the next closed forms
            queue = ranked(run_lazy())
        if not queue and not flipped and len(window.sync_pairs) < 2:
            # one-camera windows have a mirror basin near a half turn about gravity: try the flip
            flipped = True
            best = min(results, key=lambda r: r[0])
            queue += half_turn_starts(window, best[1], best[4])
    if explored:  # the consistent least-squares minimum of least cost
        explored.sort(key=lambda c: c[0])
        results = [explored[0][1]]
        done = True
    unrefined = [d[3] for d in deferred]  # basins explored by their least squares only (candidates' costs)
    for name, (xi, eta, rot), iters, _ in [] if done else deferred:  # no basin accepted: the robust stage, in turn
        unrefined.pop(0)
        xi, eta, rot, scale, more = robust_refine(obs, xi.copy(), eta.copy(), rot.copy())
        results.append((scale, name, xi, eta, rot, iters + more, None))
        if scale < CONSISTENT_RMS:
            break
    if not results:  # (every start in one basin whose robust stage ran: cannot happen; defensive)
        return Solution(status="solver_failed: no start converged", extra={"method": "ml"})
    results.sort(key=lambda r: r[0])
    _, name, xi, eta, rot, iters, hess = results[0]
    checked = joint_start is not None and joint_start[0] is results[0]
    all_obs = obs
    n_all = sum(len(o.times) for o in obs)
    if checked:  # the rays classified by the joint residuals at the check's estimate (all rays), as below with
        # the biases: the bearing-only residuals see the IMU errors as outliers
        xi, eta, rot, z, joint = joint_start[1]
        inliers, outlier, _ = _split_inliers(obs, xi, eta, rot, np.sum(joint.residuals.reshape(-1, 2) ** 2, axis=1))
    else:
        _cost(obs, xi, eta, rot, assign=True)
        inliers, outlier, _ = _split_inliers(obs, xi, eta, rot)
    n_out = int(np.sum(outlier))
    if n_out and inliers:  # plain maximum likelihood on the inliers (the Cauchy weights bias nothing then)
        obs = inliers
    if (n_out or hess is None) and not checked:  # (a least-squares result on all rays is converged already)
        xi, eta, rot, _, hess, more = refine(obs, xi, eta, rot, converged_step=ls_step)
        iters += more
        _cost(obs, xi, eta, rot, assign=True)
    reference = window.reference
    g_z = None
    joint = None
    imu_factors, imu_tests = (1.0, 1.0), []
    if modes is not None:  # second stage: the preintegration errors as unknowns with their prior
        iterations = joint_iterations
        classified = False  # the rays classified at the joint estimate already
        if checked:  # the joint stage ran from this basin's bearing-only minimum (the check): on the inliers
            xi, eta, rot, z, joint = joint_start[1]  # from its estimate (the same optimum, closer)
            classified = obs is all_obs
            if not classified:
                xi, eta, rot, z, _, joint = refine_with_imu(obs, modes, xi, eta, rot, iterations=iterations, z0=z)
        else:
            xi, eta, rot, z, joint = _joint_from(obs, modes, bias_modes, xi, eta, rot, iterations)[1]
        if (estimating or checked) and not classified:  # re-classify every ray with the bias (the checked path: the
            # IMU errors) estimated, at the estimate on the inliers; refine again when the inliers change
            e2 = np.sum(_joint_system(_fused(all_obs), modes, xi, eta, rot, z, False)[0].reshape(-1, 2) ** 2, axis=1)
            inliers_b, outlier_b, _ = _split_inliers(all_obs, xi, eta, rot, e2)
            if inliers_b and not np.array_equal(outlier_b, outlier):
                obs, outlier = inliers_b, outlier_b
                n_out = int(np.sum(outlier))
                xi, eta, rot, z, _, joint = refine_with_imu(obs, modes, xi, eta, rot, iterations=iterations, z0=z)
        if noise_modes and variance_test:  # the IMU noise the data show, when it is clearly more than the window states
            xi, eta, rot, z, joint, modes, imu_factors, imu_tests = imu_variance_refit(
                window, obs, modes, xi, eta, rot, z, joint, biases if estimating else None, iterations)
            window = replace(window, noise_1=scaled_noise(window.noise_1, imu_factors[0]),
                             noise_2=scaled_noise(window.noise_2, imu_factors[1]))
        reference, sens = corrected_reference(window, modes, z)
        g_z = reference_z_jacobian(reference, sens, xi, eta, rot)
        win_ref = replace(window, reference=reference)
        # residuals with the corrected preintegration the estimate was made with
        whitened = joint.residuals.reshape(-1, 2)
    else:
        win_ref = window
        whitened = np.concatenate([_evaluate(o, xi, eta, rot)[0] for o in obs]).reshape(-1, 2)
    sigmas = np.concatenate([o.sigma for o in obs])
    unweighted = whitened * sigmas[:, None]
    rms = float(np.sqrt(np.mean(np.sum(unweighted**2, axis=1))))
    whitened_sq = np.sum(whitened**2, axis=1)
    dof = max(2 * len(sigmas) - 9, 1)
    variance_factor = float(np.sum(whitened_sq) / dof)  # a posteriori variance factor of the inliers
    cov = None
    # condition numbers of the state's information (with IMU modes: z marginalized, the Schur complement)
    try:
        info_x = hess if joint is None else joint.state_information()
        ev = np.linalg.eigvalsh(info_x)
        cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
        d = 1.0 / np.sqrt(np.maximum(np.diag(info_x), 1e-300))
        ev_eq = np.linalg.eigvalsh(info_x * d[:, None] * d[None, :])
        cond_eq = float(ev_eq[-1] / ev_eq[0]) if ev_eq[0] > 0 else float("inf")
    except np.linalg.LinAlgError:  # non-finite information (degenerate window)
        cond = cond_eq = float("inf")
    sig_in = np.concatenate([np.broadcast_to(np.asarray(c.sigma_rad, float), (len(c),))
                             for c in (window.cam1, window.cam2) if c is not None])
    if np.all(sig_in > 0) and np.isfinite(cond) and cond < 1e15:
        # optimistic sigmas: the bearing information divided by the a posteriori variance factor (never
        # below the stated noise); the IMU modes' prior (unit information) is kept: when the data reject the
        # stated IMU noise, imu_variance_refit has scaled the modes already
        scale = max(1.0, variance_factor)
        g = reference_jacobian(win_ref, eta, rot, xi)
        if joint is None:
            cov = g @ np.linalg.solve(hess / scale, g.T)
        else:  # g H^-1 g^T by blocks (z marginalized through the Schur complement)
            cov = joint.covariance(g, g_z, scale)
        cov = 0.5 * (cov + cov.T)
    bias_extra = {}
    rel_bias = None
    if accel_bias and joint is not None:
        b1, b2, rel_bias, gb_x, gb_z = accel_bias_estimate(reference, modes, z, rot, accel_bias_prior_sigma)
        bias_extra = {"accel_bias_1": b1, "accel_bias_2": b2, "accel_bias_relative_cov": None}
        if cov is not None:
            bias_extra["accel_bias_relative_cov"] = joint.covariance(gb_x, gb_z, max(1.0, variance_factor))
    rel_gyro = None
    if gyro and joint is not None:
        g1, g2, rel_gyro, gg_x, gg_z = gyro_bias_estimate(reference, modes, z, rot)
        bias_extra.update(gyro_bias_1=g1, gyro_bias_2=g2, gyro_bias_sd_1=None, gyro_bias_sd_2=None,
                          gyro_bias_relative_cov=None)
        if cov is not None:
            scale_b = max(1.0, variance_factor)
            nz = modes.nz
            sel = np.zeros((6, 2 * nz))
            sel[0:3, nz - 3:nz] = biases.gyro_sigma[0] * np.eye(3)
            sel[3:6, 2 * nz - 3:] = biases.gyro_sigma[1] * np.eye(3)
            sd = np.sqrt(np.maximum(np.diag(joint.covariance(np.zeros((6, 9)), sel, scale_b)), 0.0))
            bias_extra.update(gyro_bias_sd_1=sd[:3], gyro_bias_sd_2=sd[3:],
                              gyro_bias_relative_cov=joint.covariance(gg_x, gg_z, scale_b))
    noise_scale = float(np.sqrt(variance_factor)) if np.all(sig_in > 0) else float("nan")
    status = None
    if n_out > MAX_OUTLIER_FRACTION * n_all:
        status = f"inconsistent: {n_out} of {n_all} rays rejected as outliers (no consensus)"
    elif np.isfinite(noise_scale) and noise_scale > MAX_NOISE_SCALE:
        status = (f"inconsistent: inlier residual {noise_scale:.3g} x sigma (RMS {rms:.3g} rad), "
                  f"{n_out} of {n_all} rays rejected as outliers")
    elif not cond_eq < MAX_CONDITION:
        status = f"inconsistent: ill-conditioned, condition number {cond_eq:.3g} ({n_out} of {n_all} rays rejected)"
    elif "accel_bias_1" in bias_extra:
        status = _implausible_bias_status(bias_extra["accel_bias_1"], bias_extra["accel_bias_2"], window)
    extra = {"start": name, "iterations": iters, "per_tag": any(o.slots > 1 for o in obs),
             "n_rays": int(n_all), "outliers": n_out, "outlier_fraction": n_out / max(n_all, 1),
             "noise_scale": noise_scale, "variance_factor": variance_factor, "condition_equilibrated": cond_eq,
             "xi_a": xi, "eta_a": eta, "rot_a": rot, "imu_modes": noise_modes, "accel_bias_estimated": bool(accel_bias),
             "gyro_bias_estimated": gyro,
             "imu_noise_factors": imu_factors, "imu_variance_tests": imu_tests,
             **bias_extra,
             "solve_us": (time.perf_counter() - start) * 1e6}
    costs = [r[0] for r in results] + sorted(unrefined)  # the selected minimum first
    sol = finish(win_ref, xi, eta, rot, "ml", candidate_costs=costs, condition_number=cond,
                 covariance=cov, extra=extra, residual=rms)
    if rel_bias is not None:
        sol.accel_bias = rel_bias
    if rel_gyro is not None:
        sol.gyro_bias = rel_gyro
    if status is not None and sol.status == "ok":  # a more specific verdict (Property 1) takes precedence
        sol.status = status
        sol.covariance = None
    return sol


#: solve_ml on windows without two synchronized pairs refines the half turn about gravity of its first consistent
#: least-squares minimum too and keeps the consistent minimum of least cost. coop-loops one camera (benchmark windows
#: of bench_coop_ambiguity.py, seed 1): 3 of 7 confident wrong answers found right by ml itself, ml CPU about 2x;
#: the other queued starts and the flips about B2's axes found no further one (tests switch it off)
EXPLORE_ONE_CAMERA = True

# IMU variance components (robustness.md real-vib-100: aliased propeller vibration, 40-250 x the stated density in
# band, unmodelled; the joint stage with the stated unit prior shrank the IMU errors and reported velocity
# covariances 20 x too small). The prior of agent i's noise modes is a pseudo-observation group: with the stated noise
# right, its estimated modes are distributed as the prior allows given the bearings (imu_mode_redundancy); far
# outside that, the stated noise is too small for these data and is scaled up (variance component estimation).
IMU_VARIANCE_QUANTILE = 0.999  # chi-square(r_i) quantile of |z_i|^2 above which agent i's stated IMU noise is rejected
IMU_VARIANCE_ITERATIONS = 4  # re-estimations of the factors (each: the joint stage again from the estimate)
IMU_VARIANCE_CONVERGED = 0.1  # relative change of a factor^2 below which the estimation ends
MIN_IMU_REDUNDANCY = 1.0  # fewer degrees of freedom than this: the bearings do not see agent i's IMU errors, no test
MODE_DETERMINED = 1e-3  # share of a mode combination the bearings must determine to enter the test
# the smallest T_i / d_i called a rejection: the modes are a truncation (4 cosines per channel), and bearings precise
# enough to resolve more than they carry push the remainder into z: with IMU errors drawn at the stated noise and
# 0.12 mrad bearings T/d is 4.2 and 4.7 (tests/test_coop_robust.py's large-IMU-error window); aliased vibration
# (robustness.md real-vib-100, tests/test_coop_imu_noise.py at 30 x): 18-135
MIN_IMU_VARIANCE_RATIO = 10.0


def scaled_noise(noise: ImuNoiseParams, factor: float) -> ImuNoiseParams:
    """``noise`` with every density and random walk times ``factor`` (the rate unchanged)."""
    if factor == 1.0:
        return noise
    return replace(noise, gyro_noise_density=noise.gyro_noise_density * factor,
                   gyro_random_walk=noise.gyro_random_walk * factor,
                   accel_noise_density=noise.accel_noise_density * factor,
                   accel_random_walk=noise.accel_random_walk * factor)


def imu_mode_redundancy(joint: JointInformation, z: Array, nz: int, n_bias: int,
                        scale: float = 1.0) -> list[tuple[float, float]]:
    """Per agent ``(T_i, d_i)``: the test statistic of its estimated noise modes against their prior and its degrees
    of freedom (the accelerometer bias, the last ``n_bias`` of the agent's ``nz`` columns, left out).

    With H the joint information (its bearing part divided by ``scale``; the prior's is the identity), the estimate
    ``z_hat`` of modes drawn from their prior has the covariance ``Q = I - (H^-1)_zz`` (the part of each mode the
    bearings determine; ``(H^-1)_zz = D^-1 + D^-1 H_zx S^-1 H_xz D^-1`` by blocks). ``T_i = z_hat^T Q^+ z_hat`` over
    the eigenvectors of agent i's block of Q with eigenvalue above ``MODE_DETERMINED`` is chi-square with
    ``d_i`` = their number of degrees of freedom when the stated noise is right."""
    nz2 = len(joint.dzz)
    d = np.eye(nz2) + joint.dzz / scale
    y = _spd_solve(d, np.concatenate([joint.hxz.T / scale, np.eye(nz2)], axis=1))
    dinv_hzx, dinv = y[:, :9], y[:, 9:]
    schur = joint.hxx / scale - joint.hxz @ dinv_hzx / scale
    cov_zz = dinv + dinv_hzx @ np.linalg.solve(schur, dinv_hzx.T)
    out = []
    for agent in (0, 1):
        cols = np.arange(agent * nz, (agent + 1) * nz - n_bias)
        q = np.eye(len(cols)) - cov_zz[np.ix_(cols, cols)]
        ev, vec = np.linalg.eigh(0.5 * (q + q.T))
        keep = ev > MODE_DETERMINED
        proj = vec[:, keep].T @ z[cols]
        out.append((float(np.sum(proj**2 / ev[keep])), float(np.sum(keep))))
    return out


def _rescaled_modes(window: CoopWindow, factors: tuple[float, float], biases: BiasColumns | None) -> ImuModes:
    w = replace(window, noise_1=scaled_noise(window.noise_1, factors[0]),
                noise_2=scaled_noise(window.noise_2, factors[1]))
    modes = build_modes(w)
    return with_biases(w, modes, biases) if biases is not None else modes


def imu_variance_refit(window: CoopWindow, obs: list[_Obs], modes: ImuModes, xi: Array, eta: Array, rot: Array,
                       z: Array, joint: JointInformation, biases: BiasColumns | None, iterations: int):
    """The joint estimate with each agent's IMU noise scaled to what the bearings show, when they reject it.

    The test is made on the joint problem with the bearing sigmas scaled by the bearings' own a posteriori noise
    scale (when above 1; one joint solve from the estimate), so that noisier bearings than stated are not taken
    for IMU errors (the two variance components of Foerstner's estimation). Agent i's stated noise is rejected
    when the statistic ``T_i`` of its noise modes (:func:`imu_mode_redundancy`) exceeds the ``IMU_VARIANCE_QUANTILE``
    chi-square quantile with its ``d_i`` degrees of freedom (``d_i >= MIN_IMU_REDUNDANCY``) and ``T_i / d_i`` exceeds
    ``MIN_IMU_VARIANCE_RATIO`` (the mode truncation's own share of T). Then its noise is scaled
    by ``sqrt(T_i / d_i)`` and the joint stage runs again on the stated bearings from the estimate, with z
    rescaled; the test and the scaling repeat (a factor is never below 1) until its square changes by less than
    ``IMU_VARIANCE_CONVERGED``, ``IMU_VARIANCE_ITERATIONS`` times at most (the first estimate is shrunk by the
    stated prior: 7-12 x for errors drawn at 30 x). Without a rejection the estimate is returned unchanged. Returns (xi, eta,
    R, z, joint information, modes, (factor_1, factor_2), tests: per test and agent ``(T_i, d_i)``)."""
    from scipy.special import chdtri  # not scipy.stats (its import is ~0.5 s per worker)

    n_bias = bias_count(modes)
    factors = [1.0, 1.0]
    tests: list[list[tuple[float, float]]] = []
    for _ in range(IMU_VARIANCE_ITERATIONS):
        res = joint.residuals
        vf = float(res @ res) / max(len(res) - 9, 1) if res is not None and len(res) else 1.0
        try:
            z_t, joint_t = z, joint
            if vf > 1.0:  # the bearings at their own noise level
                obs_t = _rescaled_obs(obs, math.sqrt(vf))
                *_, z_t, _, joint_t = refine_with_imu(obs_t, modes, xi, eta, rot, iterations=iterations, z0=z)
            parts = imu_mode_redundancy(joint_t, z_t, modes.nz, n_bias)
        except np.linalg.LinAlgError:
            break
        tests.append(parts)
        change = [1.0, 1.0]
        for i, (q, r) in enumerate(parts):
            if r >= MIN_IMU_REDUNDANCY and (factors[i] > 1.0 or (q > chdtri(r, 1.0 - IMU_VARIANCE_QUANTILE)
                                                                and q > MIN_IMU_VARIANCE_RATIO * r)):
                change[i] = max(q / r, 1.0 / factors[i] ** 2)  # (the stated noise is a floor)
        if all(abs(c - 1.0) < IMU_VARIANCE_CONVERGED for c in change):
            break
        new = [factors[i] * math.sqrt(change[i]) for i in (0, 1)]
        modes_n = _rescaled_modes(window, (new[0], new[1]), biases)
        z0 = z.copy()
        for i in (0, 1):  # the same IMU errors in the new units; the bias columns are unchanged
            cols = slice(i * modes.nz, (i + 1) * modes.nz - n_bias)
            z0[cols] *= factors[i] / new[i]
        xi, eta, rot, z, _, joint = refine_with_imu(obs, modes_n, xi, eta, rot, iterations=iterations, z0=z0)
        modes, factors = modes_n, new
    return xi, eta, rot, z, joint, modes, (factors[0], factors[1]), tests


def _implausible_bias_status(b1: Array, b2: Array, window: CoopWindow,
                             bound: float = MAX_PLAUSIBLE_ACCEL_BIAS) -> str | None:
    """``implausible_bias: ...`` when a drone's estimated residual accelerometer bias (on top of what the window
    stage subtracted) is beyond ``bound`` m/s^2 (single_closed_form.MAX_PLAUSIBLE_ACCEL_BIAS, ~3 x the largest MEMS
    turn-on bias, as the single-agent methods), else None: the bias unknowns absorbed what the IMU model could not
    (robustness.md fisheye, window 11: 2.5 and 4.5 m/s^2, speed 60 % off, with the IMU modes' steps damped)."""
    for name, b in ((window.observer, b1), (window.target, b2)):
        norm = float(np.linalg.norm(b))
        if not np.isfinite(norm) or norm > bound:
            return (f"implausible_bias: |b_a| of {name} {norm:.2g} m/s^2 > {bound} (beyond any MEMS turn-on bias: "
                    "the window does not separate the biases from the relative motion)")
    return None


#: solve_ml accepts a start's basin when the joint stage (IMU errors, biases) from its bearing-only minimum brings the
#: median residual within CONSISTENT_RMS noise scales, even though that minimum is not consistent (tests switch it off)
JOINT_CONSISTENCY_CHECK = True


def _joint_from(obs: list[_Obs], modes: ImuModes, bias_modes: ImuModes | None, xi: Array, eta: Array, rot: Array,
                iterations: int) -> tuple[float, tuple[Array, Array, Array, Array, JointInformation]]:
    """The joint stage of solve_ml from a bearing-only estimate: with ``bias_modes`` the biases first
    (:func:`refine_bias`: large steps from a start that ignores them), then every mode (:func:`refine_with_imu`).
    Returns (robust noise scale of the joint residuals, (xi, eta, R, z, joint information))."""
    z0 = None
    if bias_modes is not None:
        xi, eta, rot, z_b, _ = refine_bias(obs, bias_modes, xi, eta, rot, max_iterations=iterations,
                                           converged_step=START_STEP)
        z0 = np.zeros(2 * modes.nz)
        nb = bias_modes.nz  # the bias columns, last in each agent's block of the full modes
        z0[modes.nz - nb:modes.nz], z0[2 * modes.nz - nb:] = z_b[:nb], z_b[nb:]
    xi, eta, rot, z, _, joint = refine_with_imu(obs, modes, xi, eta, rot, iterations=iterations, z0=z0)
    e2 = np.sum(joint.residuals.reshape(-1, 2) ** 2, axis=1)
    return noise_scale_median(e2), (xi, eta, rot, z, joint)


_MODES_CACHE: dict[tuple, tuple] = {}


def _modes_at(modes, o: _Obs) -> tuple[Array, Array, Array, Array]:
    """(theta_1, beta_1, theta_2, beta_2) sensitivities at the rays' times, cached per (modes, obs) pair
    (the LM loop evaluates them many times for the same rays)."""
    key = (id(modes), id(o))
    hit = _MODES_CACHE.get(key)
    if hit is not None and hit[0] is modes and hit[1] is o:
        return hit[2]
    th1, _, b1 = modes.at(0, o.times)
    th2, _, b2 = modes.at(1, o.times)
    if len(_MODES_CACHE) > 16:
        _MODES_CACHE.clear()
    _MODES_CACHE[key] = (modes, o, (th1, b1, th2, b2))
    return th1, b1, th2, b2


def _modes_stack(modes, o: _Obs) -> Array:
    """(n, 12, 2 nz) = [[theta_1, 0], [beta_1, 0], [0, theta_2], [0, beta_2]] at the rays' times (cached)."""
    key = (id(modes), id(o), "stack")
    hit = _MODES_CACHE.get(key)
    if hit is not None and hit[0] is modes and hit[1] is o:
        return hit[2]
    th1, b1, th2, b2 = _modes_at(modes, o)
    nz = modes.nz
    stack = np.zeros((len(o.times), 12, 2 * nz))
    stack[:, 0:3, :nz], stack[:, 3:6, :nz], stack[:, 6:9, nz:], stack[:, 9:12, nz:] = th1, b1, th2, b2
    _MODES_CACHE[key] = (modes, o, stack)
    return stack


def _imu_terms(o: _Obs, modes, xi: Array, eta: Array, rot: Array, z: Array, jacobian: bool):
    """Residuals with the preintegration corrected by the IMU modes ``z``; Jacobians over x (9) and z."""
    nz = modes.nz
    th1, b1, th2, b2 = _modes_at(modes, o)
    z1, z2 = z[:nz], z[nz:]
    d_th1, d_b1, d_th2, d_b2 = th1 @ z1, b1 @ z1, th2 @ z2, b2 @ z2
    oc = replace(o, c1=so3_exp(d_th1) @ o.c1, beta1=o.beta1 + d_b1, c2=so3_exp(d_th2) @ o.c2, beta2=o.beta2 + d_b2)
    res, jx = _residuals(oc, xi, eta, rot, jacobian)
    if not jacobian:
        return res, None, None
    s = oc.tags[oc.tag_index]
    t = oc.times
    if o.camera == 1:
        cs = np.einsum("nij,nj->ni", oc.c2, s)
        m = xi + np.outer(t, eta) + (oc.beta2 + cs) @ rot.T - oc.beta1
        r = np.einsum("nji,nj->ni", oc.c1, m) - oc.centre
        c1t = np.swapaxes(oc.c1, 1, 2)
        d_theta1 = c1t @ hat(m)
        d_beta1 = -c1t
        d_beta2 = c1t @ rot
        d_theta2 = -d_beta2 @ hat(cs)
    else:
        cs = np.einsum("nij,nj->ni", oc.c1, s)
        q = oc.beta1 + cs - xi - np.outer(t, eta)
        w = q @ rot - oc.beta2
        r = np.einsum("nji,nj->ni", oc.c2, w) - oc.centre
        c2t = np.swapaxes(oc.c2, 1, 2)
        d_theta2 = c2t @ hat(w)
        d_beta2 = -c2t
        d_beta1 = c2t @ rot.T
        d_theta1 = -d_beta1 @ hat(cs)
    norm = np.sqrt(np.einsum("ni,ni->n", r, r))
    u = r / norm[:, None]
    etu = np.einsum("nia,ni->na", oc.basis, u)
    left = (np.swapaxes(oc.basis, 1, 2) - etu[:, :, None] * u[:, None, :]) / (norm * oc.sigma)[:, None, None]
    # d res / dz = left [d_theta1 th1 + d_beta1 b1 | d_theta2 th2 + d_beta2 b2]: the small (n, 2, 12) factor
    # times the cached block-diagonal stack of the sensitivities (n, 12, 2 nz), one batched product
    small = np.concatenate([left @ d_theta1, left @ d_beta1, left @ d_theta2, left @ d_beta2], axis=2)
    jz = (small @ _modes_stack(modes, o)).reshape(-1, 2 * nz)
    return res, jx, jz


@dataclass
class JointInformation:
    """Gauss-Newton information of the joint (x, z) problem in blocks (x = (xi_A, eta_A, dphi), z the modes):
    ``H = [[hxx, hxz], [hxz^T, dzz + I]]`` (the prior |z|^2 contributes the identity)."""

    hxx: Array  # (9, 9) J_x^T J_x
    hxz: Array  # (9, 2 nz) J_x^T J_z
    dzz: Array  # (2 nz, 2 nz) J_z^T J_z (bearing part)
    residuals: Array | None = None  # whitened bearing residuals at the returned estimate

    def state_information(self, scale: float = 1.0) -> Array:
        """Schur complement of the z block: the information of x with z marginalized, bearing part / scale."""
        y = _spd_solve(np.eye(len(self.dzz)) + self.dzz / scale, self.hxz.T / scale)
        return self.hxx / scale - self.hxz @ y / scale

    def covariance(self, g_x: Array, g_z: Array, scale: float = 1.0) -> Array:
        """``g H_s^-1 g^T`` for ``g = [g_x, g_z]`` and the information with its bearing part divided by
        ``scale`` (``H_s``), by blocks: ``g_z D^-1 g_z^T + M S^-1 M^T`` with ``M = g_x - g_z D^-1 H_zx``,
        S the Schur complement (no dense inverse)."""
        y = _spd_solve(np.eye(len(self.dzz)) + self.dzz / scale, np.concatenate([self.hxz.T / scale, g_z.T], axis=1))
        schur = self.hxx / scale - self.hxz @ y[:, :9] / scale
        m = g_x - g_z @ y[:, :9]
        cov = g_z @ y[:, 9:] + m @ np.linalg.solve(schur, m.T)
        return 0.5 * (cov + cov.T)

    def dense(self) -> Array:
        return np.block([[self.hxx, self.hxz], [self.hxz.T, self.dzz + np.eye(len(self.dzz))]])


def _spd_solve(a: Array, rhs: Array) -> Array:
    """``a^-1 rhs`` for symmetric positive definite ``a`` (one LAPACK posv call: Cholesky and both triangular
    solves); raises LinAlgError when ``a`` is not positive definite (or not finite)."""
    from scipy.linalg import lapack

    _, x, info = lapack.dposv(a, rhs, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"posv: info {info}")
    return x


def _mode_sensitivities(modes, o: _Obs) -> tuple[Array, Array]:
    """(S_1, S_2), each (n, 6, nz): d(theta_i, beta_i)/dz_i at the rays' times (cached per (modes, obs))."""
    key = (id(modes), id(o), "sens")
    hit = _MODES_CACHE.get(key)
    if hit is not None and hit[0] is modes and hit[1] is o:
        return hit[2]
    th1, b1, th2, b2 = _modes_at(modes, o)
    sens = (np.concatenate([th1, b1], axis=1), np.concatenate([th2, b2], axis=1))
    _MODES_CACHE[key] = (modes, o, sens)
    return sens


def _corrections(sens: tuple[Array, Array], z: Array) -> Corrections:
    """(theta_1, dbeta_1, theta_2, dbeta_2) at the rays' times for the mode coefficients z."""
    n, _, nz = sens[0].shape
    e1 = (sens[0].reshape(-1, nz) @ z[:nz]).reshape(n, 6)
    e2 = (sens[1].reshape(-1, nz) @ z[nz:]).reshape(n, 6)
    return e1[:, :3], e1[:, 3:], e2[:, :3], e2[:, 3:]


def _joint_terms(obs: list[_Obs], modes, xi: Array, eta: Array, rot: Array, z: Array, jacobian: bool):
    """Residuals of every camera with the preintegration corrected by z; with ``jacobian`` also J_x, J_z."""
    f = _fused(obs)
    sens = _fused_sensitivities(f, modes)
    # (z = 0 at the start: nothing to correct)
    return _evaluate_fused(f, xi, eta, rot, jacobian, z if z.any() else None, sens)


def refine_with_imu(obs: list[_Obs], modes, xi: Array, eta: Array, rot: Array, iterations: int = 6,
                    z0: Array | None = None) -> tuple[Array, Array, Array, Array, float, JointInformation]:
    """Joint Gauss-Newton over (xi_A, eta_A, dphi, z) with the prior |z|^2 (coop_imu_modes), by blocks.

    Every iteration forms the z block ``D = J_z^T J_z + I`` (2 nz = 96 unknowns with the default modes),
    factors it (Cholesky, the one O(nz^3) step) and solves the 9x9 Schur complement
    ``S = H_xx - H_xz D^-1 H_zx`` for dx, then back-substitutes dz = -D^-1 (g_z + H_zx dx): the same step as
    the dense (9 + 2 nz) system (:func:`refine_with_imu_dense`), without forming or inverting it. The z block
    must be current: on windows where the IMU errors absorb most of the information (detected data) S is a
    small difference of large terms, and a stale D makes it indefinite. The iteration ends on an accepted
    step below POLISHED_STEP (1e-2 sigma; such a step is evaluated for its residuals only, any other one with
    its Jacobians in the same pass). ``z0``: the start of z (zero by default). Returns (xi, eta, R, z, cost,
    information at the last point whose
    Jacobians were evaluated: the estimate, or the start of that last small step, with the residuals at the
    estimate).
    """
    nz2 = 2 * modes.nz
    z = np.zeros(nz2) if z0 is None else np.array(z0, float)
    mean = prior_mean(modes)
    f = _fused(obs)
    res, system = _joint_system(f, modes, xi, eta, rot, z, True)
    cost = float(res @ res + (z - mean) @ (z - mean))
    damping = 0.0
    for _ in range(iterations):
        hxx, hxz, dzz, gx, gz = system
        gz = gz + z - mean
        try:
            y = _spd_solve(np.eye(nz2) + dzz, np.concatenate([hxz.T, gz[:, None]], axis=1))  # D^-1 [H_zx, g_z]
        except np.linalg.LinAlgError:  # non-finite Jacobian (degenerate window): stay where we are
            return xi, eta, rot, z, cost, JointInformation(hxx, hxz, dzz, res)
        schur = hxx - hxz @ y[:, :9]
        rhs = gx - hxz @ y[:, 9]
        diag = np.maximum(np.diag(schur), 1e-12)
        accepted = False
        converged = False
        y_try, schur_try, rhs_try = y, schur, rhs
        for attempt in range(6):
            if attempt > 0 and damping > 0:  # after a rejection the z block is damped too (Marquardt, diag(D)):
                # with IMU noise far above the stated one (the variance components) the undamped z step overshoots
                # and every state-only damping of it is rejected
                d_diag = 1.0 + np.diag(dzz)
                try:
                    y_try = _spd_solve(np.eye(nz2) + dzz + damping * np.diag(d_diag),
                                       np.concatenate([hxz.T, gz[:, None]], axis=1))
                except np.linalg.LinAlgError:
                    damping = max(10 * damping, 1e-6)
                    continue
                schur_try = hxx - hxz @ y_try[:, :9]
                rhs_try = gx - hxz @ y_try[:, 9]
            try:
                dx = -_solve_small(schur_try + damping * np.diag(diag), rhs_try)
            except np.linalg.LinAlgError:
                damping = max(10 * damping, 1e-6)
                continue
            dz = -(y_try[:, 9] + y_try[:, :9] @ dx)
            # model decrease -g.s - s.H.s / 2 with D dz = -(g_z + H_zx dx):  s.H.s = dx.Hxx.dx + 2 dx.Hxz.dz + dz.D.dz
            quad = float(dx @ hxx @ dx + 2.0 * dx @ hxz @ dz + dz @ (np.eye(nz2) + dzz) @ dz)
            xi_n, eta_n, rot_n, z_n = xi + dx[:3], eta + dx[3:6], _exp_vector(dx[6:9]) @ rot, z + dz
            # a first try that will not end the iteration: its Jacobians are evaluated with its residuals (one
            # pass); after a rejection (the step may well fail again) the residuals alone
            res_n, system_n = _joint_system(f, modes, xi_n, eta_n, rot_n, z_n, quad >= POLISHED_STEP and attempt == 0)
            cost_n = float(res_n @ res_n + (z_n - mean) @ (z_n - mean))
            if cost_n <= cost:
                accepted = True
                if system_n is None and quad >= POLISHED_STEP:
                    res_n, system_n = _joint_system(f, modes, xi_n, eta_n, rot_n, z_n, True)
                break
            if attempt == 0 and quad < POLISHED_STEP:  # a step below 1e-2 sigma that does not lower the cost:
                converged = True  # the estimate is at the optimum to rounding
                break
            damping = max(10 * damping, 1e-6)
        if converged or not accepted:
            return xi, eta, rot, z, cost, JointInformation(hxx, hxz, dzz, res)
        xi, eta, rot, z, cost = xi_n, eta_n, rot_n, z_n, cost_n
        damping = damping / 10 if damping > 1e-9 else 0.0
        if quad < POLISHED_STEP:  # Mahalanobis size of the step: the information at its start is returned
            return xi, eta, rot, z, cost, JointInformation(hxx, hxz, dzz, res_n)
        res, system = res_n, system_n
    return xi, eta, rot, z, cost, JointInformation(system[0], system[1], system[2], res)


def refine_bias(obs: list[_Obs], modes: ImuModes, xi: Array, eta: Array, rot: Array,
                max_iterations: int = MAX_ITERATIONS, converged_step: float = CONVERGED_STEP
                ) -> tuple[Array, Array, Array, Array, float]:
    """Levenberg-Marquardt over (xi_A, eta_A, dphi, z) with the prior |z|^2 for a small z (the biases alone,
    :func:`with_accel_bias` without IMU modes: 15 unknowns), dense, Marquardt damping on every unknown.

    The start ignores the bias (the bearing-only optimum), which may be far from the answer: the joint stage
    (:func:`refine_with_imu`) damps only the state block and cannot take the large bias steps needed then; this
    stage provides its start. An accepted step of squared Mahalanobis size below ``converged_step`` ends it (solve_ml:
    START_STEP, the joint stage polishes). A step tried again after a rejection is evaluated for its residuals
    first, its Jacobians only once accepted. Returns (xi, eta, R, z, cost)."""
    z = np.zeros(2 * modes.nz)
    mean = prior_mean(modes)
    res, jx, jz = _joint_terms(obs, modes, xi, eta, rot, z, True)
    cost = float(res @ res + mean @ mean)
    damping = 1e-4
    prior = np.concatenate([np.zeros(9), np.ones(len(z))])
    for _ in range(max_iterations):
        jac = np.concatenate([jx, jz], axis=1)
        hess = jac.T @ jac + np.diag(prior)
        grad = jac.T @ res + prior * np.concatenate([np.zeros(9), z - mean])
        diag = np.maximum(np.diag(hess), 1e-12)
        accepted = False
        for attempt in range(10):
            try:
                step = -_solve_small(hess + damping * np.diag(diag), grad)
            except np.linalg.LinAlgError:
                damping *= 10
                continue
            if attempt == 0 and _negligible(step, grad, hess, cost):
                return xi, eta, rot, z, cost
            xi_n, eta_n, rot_n, z_n = xi + step[:3], eta + step[3:6], _exp_vector(step[6:9]) @ rot, z + step[9:]
            final = float(step @ hess @ step) < converged_step  # accepted, this step ends the iteration
            res_n, jx_n, jz_n = _joint_terms(obs, modes, xi_n, eta_n, rot_n, z_n, attempt == 0 and not final)
            cost_n = float(res_n @ res_n + (z_n - mean) @ (z_n - mean))
            if cost_n <= cost:
                accepted = True
                break
            damping *= 10
        if not accepted:
            break
        xi, eta, rot, z, cost = xi_n, eta_n, rot_n, z_n, cost_n
        if final:
            break
        if jx_n is None:  # accepted after a rejection: its Jacobians now
            res_n, jx_n, jz_n = _joint_terms(obs, modes, xi, eta, rot, z, True)
        res, jx, jz = res_n, jx_n, jz_n
        damping = max(damping / 10, 1e-9)
    return xi, eta, rot, z, cost


def refine_with_imu_dense(obs: list[_Obs], modes, xi: Array, eta: Array, rot: Array, iterations: int = 6):
    """Dense reference of :func:`refine_with_imu` (the whole (9 + 2 nz) system formed and solved every
    iteration; returns its information matrix). Kept for the tests: an independent computation."""
    nz2 = 2 * modes.nz
    z = np.zeros(nz2)
    mean = prior_mean(modes)

    def cost_of(xi_, eta_, rot_, z_):
        return float(sum(np.sum(_imu_terms(o, modes, xi_, eta_, rot_, z_, False)[0] ** 2) for o in obs)
                     + (z_ - mean) @ (z_ - mean))

    cost = cost_of(xi, eta, rot, z)
    damping = 1e-6
    prior = np.concatenate([np.zeros(9), np.ones(nz2)])
    hess = None
    for _ in range(iterations):
        parts = [_imu_terms(o, modes, xi, eta, rot, z, True) for o in obs]
        res = np.concatenate([p[0] for p in parts])
        jac = np.concatenate([np.concatenate([p[1], p[2]], axis=1) for p in parts])
        hess = jac.T @ jac + np.diag(prior)
        grad = jac.T @ res + np.concatenate([np.zeros(9), z - mean])
        diag = np.maximum(np.diag(hess), 1e-12)
        accepted = False
        converged = False
        for attempt in range(6):
            step = -np.linalg.solve(hess + damping * np.diag(diag), grad)
            if attempt == 0 and _negligible(step, grad, hess, cost):
                converged = True
                break
            xi_n, eta_n = xi + step[:3], eta + step[3:6]
            rot_n = so3_exp(step[6:9]) @ rot
            z_n = z + step[9:]
            cost_n = cost_of(xi_n, eta_n, rot_n, z_n)
            if cost_n <= cost:
                accepted = True
                break
            damping *= 10
        if converged or not accepted:
            return xi, eta, rot, z, cost, hess  # hess is at the current estimate
        xi, eta, rot, z, cost = xi_n, eta_n, rot_n, z_n, cost_n
        damping = max(damping / 10, 1e-9)
        if float(step @ hess @ step) < CONVERGED_STEP:
            return xi, eta, rot, z, cost, hess
    parts = [_imu_terms(o, modes, xi, eta, rot, z, True) for o in obs]
    jac = np.concatenate([np.concatenate([p[1], p[2]], axis=1) for p in parts])
    hess = jac.T @ jac + np.diag(prior)
    return xi, eta, rot, z, cost, hess


def corrected_reference(window: CoopWindow, modes, z: Array):
    """The reference preintegration corrected by the IMU modes, and d(P, V, dR)/dz (9, 2 nz) there."""
    ref = window.reference
    nz = modes.nz
    kw = {}
    sens = []
    for agent, tag in ((0, "1"), (1, "2")):
        th, ga, be = (x[0] for x in modes.at(agent, ref.times[:1]))
        zz = z[agent * nz:(agent + 1) * nz]
        kw["rot_" + tag] = _exp_vector(th @ zz)[None] @ getattr(ref, "rot_" + tag)
        kw["vel_" + tag] = getattr(ref, "vel_" + tag) + (ga @ zz)[None]
        kw["beta_" + tag] = getattr(ref, "beta_" + tag) + (be @ zz)[None]
        sens.append((th, ga, be))
    return replace(ref, **kw), sens


def reference_z_jacobian(ref, sens, xi: Array, eta: Array, rot: Array) -> Array:
    """d(P, V, dR) at t_ref / dz through the corrected reference preintegration (analytic)."""
    c1t = ref.rot_1[0].T
    t = float(ref.times[0])
    xi_ref = xi + eta * t + rot @ ref.beta_2[0] - ref.beta_1[0]
    eta_ref = eta + rot @ ref.vel_2[0] - ref.vel_1[0]
    (th1, ga1, be1), (th2, ga2, be2) = sens
    gp = np.concatenate([c1t @ hat(xi_ref) @ th1 - c1t @ be1, c1t @ rot @ be2], axis=1)
    gv = np.concatenate([c1t @ hat(eta_ref) @ th1 - c1t @ ga1, c1t @ rot @ ga2], axis=1)
    gr = np.concatenate([-c1t @ th1, c1t @ rot @ th2], axis=1)
    return np.concatenate([gp, gv, gr], axis=0)


def bias_integrals(times: Array, rots: Array) -> tuple[Array, Array]:
    """``H(t) = int_0^t C`` and ``G(t) = int_0^t H`` (each (g, 3, 3)) on the sorted grid ``times`` (t[0] = 0).

    ``C`` (the preintegrated rotation, (g, 3, 3)) is taken as linear between grid points: H by the trapezoid
    rule, G by the exact integral of that piecewise-quadratic H (``h H_k + h^2 (C_k / 3 + C_k+1 / 6)``). A
    constant accelerometer bias ``b`` adds ``H b`` to the preintegrated velocity and ``G b`` to beta. The
    error against the exact integrals is O(h^2 |dC/dt|^2): ~1e-4 relative at 30 Hz and 1 rad/s
    (tests/test_coop_bias.py measures it against a finely sampled integration).
    """
    h = np.diff(times)[:, None, None]
    c0, c1 = rots[:-1], rots[1:]
    steps_h = 0.5 * h * (c0 + c1)
    big_h = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(steps_h, axis=0)])
    steps_g = h * big_h[:-1] + h * h * (c0 / 3.0 + c1 / 6.0)
    big_g = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(steps_g, axis=0)])
    return big_h, big_g


@dataclass(frozen=True)
class BiasColumns:
    """Which constant biases join the joint stage (:func:`with_biases`).

    ``accel_sigma``: the accelerometer biases' prior sigma (m/s^2, both drones), None = not estimated.
    ``gyro_sigma``: each drone's gyro-bias prior sigma (rad/s), None = not estimated; ``gyro_lin`` (2, 3): the
    point the gyro columns are linearized at (the biases the window's preintegration was re-integrated for,
    :func:`rebias_window`), the prior's mean in the column units being ``-gyro_lin / sigma`` (the prior is on the
    total bias ``gyro_lin + sigma z``)."""

    accel_sigma: float | None = None
    gyro_sigma: tuple[float, float] | None = None
    gyro_lin: Array = field(default_factory=lambda: np.zeros((2, 3)))


@dataclass(frozen=True)
class BiasedModes(ImuModes):
    """:class:`ImuModes` with bias columns last in each agent's block of ``nz``: the accelerometer bias's
    (``n_accel`` = 3 or 0), then the gyro bias's (``n_gyro``); ``prior_mean`` (2 nz,): the mean of z's prior (zero
    but for the gyro columns; None = zero everywhere); ``biases`` the columns' description."""

    n_accel: int = 0
    n_gyro: int = 0
    prior_mean: Array | None = None
    biases: BiasColumns | None = None


def bias_count(modes: ImuModes | None) -> int:
    """Bias columns per agent (last in its block of ``nz``): 0 for plain :class:`ImuModes`."""
    return int(getattr(modes, "n_accel", 0)) + int(getattr(modes, "n_gyro", 0))


def prior_mean(modes: ImuModes) -> Array:
    """The mean of the modes' prior (2 nz,): zero but for linearized gyro-bias columns (:class:`BiasedModes`)."""
    mean = getattr(modes, "prior_mean", None)
    return np.zeros(2 * modes.nz) if mean is None else mean


#: (window, biases, (grid times, per agent the bias columns' blocks)) of the last with_biases call
_BIAS_COLUMNS_MEMO: list[tuple | None] = [None]


def with_biases(window: CoopWindow, modes: ImuModes | None, biases: BiasColumns) -> ImuModes:
    """``modes`` (or none) with each drone's constant biases appended as columns of unit prior (``biases``).

    Accelerometer (3 columns, ``z = b_a / sigma_a``): the bias enters the preintegration as ``-H_i b_i`` (velocity)
    and ``-G_i b_i`` (beta), no rotation, with H, G of :func:`bias_integrals` on the modes' grid (the window's
    bearing times, the reference time and 0). Gyro (3 columns, ``z = (b_g - b_lin) / sigma_g``): to first order
    ``dtheta = -H db`` (``C <- Exp(-H db) C``), ``dgamma = Jv db``, ``dbeta = Jb db`` with the trapezoid Jacobians
    of single_ml.gyro_bias_jacobians (``Jv = [gamma]x H - int [gamma]x C``, ``Jb = int Jv``) on the same grid, at the
    window as given (re-integrated at ``b_lin`` by the caller). Returns :class:`BiasedModes`.
    """
    accel = biases.accel_sigma is not None
    gyro = biases.gyro_sigma is not None
    memo = _BIAS_COLUMNS_MEMO[0]
    if memo is not None and memo[0] is window and memo[1] is biases:  # (solve_ml: the bias-only and the full modes)
        times, columns = memo[2]
    else:
        times, rots, vels = _grid(window)
        columns = []  # per agent: the bias columns' (theta, gamma, beta) blocks
        zero = np.zeros((len(times), 3, 3))
        for agent in (0, 1):
            th, ga, be = [], [], []
            big_h, big_g = bias_integrals(times, rots[agent])
            if accel:
                sa = float(biases.accel_sigma)
                th.append(zero)
                ga.append(-sa * big_h)
                be.append(-sa * big_g)
            if gyro:
                sg = float(biases.gyro_sigma[agent])
                jv, jb = gyro_bias_jacobians(times, rots[agent], vels[agent], big_h)
                th.append(-sg * big_h)
                ga.append(sg * jv)
                be.append(sg * jb)
            columns.append((th, ga, be))
        _BIAS_COLUMNS_MEMO[0] = (window, biases, (times, columns))
    if modes is not None and not np.array_equal(times, modes.times):  # (the same grid by construction)
        raise ValueError("IMU modes and bias integrals on different grids")
    thetas, gammas, betas = [], [], []
    for agent in (0, 1):
        th, ga, be = ([] if modes is None else [modes.theta[agent]], [] if modes is None else [modes.gamma[agent]],
                      [] if modes is None else [modes.beta[agent]])
        th, ga, be = th + columns[agent][0], ga + columns[agent][1], be + columns[agent][2]
        thetas.append(np.concatenate(th, axis=2))
        gammas.append(np.concatenate(ga, axis=2))
        betas.append(np.concatenate(be, axis=2))
    nz = thetas[0].shape[2]
    mean = None
    if gyro and np.any(biases.gyro_lin):
        mean = np.zeros(2 * nz)
        for agent in (0, 1):
            mean[agent * nz + nz - 3:(agent + 1) * nz] = -np.asarray(biases.gyro_lin[agent]) / biases.gyro_sigma[agent]
    return BiasedModes(times, (thetas[0], thetas[1]), (gammas[0], gammas[1]), (betas[0], betas[1]), nz,
                       3 * accel, 3 * gyro, mean, biases)


def with_accel_bias(window: CoopWindow, modes: ImuModes | None, sigma: float = ACCEL_BIAS_PRIOR_SIGMA) -> ImuModes:
    """``modes`` (or none) with each drone's constant accelerometer bias appended as 3 unknowns of unit prior
    (:func:`with_biases` with the accelerometer columns only): the last 3 of each agent's ``nz`` columns."""
    return with_biases(window, modes, BiasColumns(accel_sigma=sigma))


def _bias_pair(reference, modes: ImuModes, z: Array, rot_a: Array, start: int, sigmas: tuple[float, float],
               offsets: Array) -> tuple[Array, Array, Array, Array, Array]:
    """(b_1, b_2, relative bias, its Jacobian over (xi_A, eta_A, dphi) (3, 9), over z (3, 2 nz)) of the bias whose
    3 columns start at ``start`` in each agent's block: ``b_i = offsets_i + sigma_i z``; relative ``R b_2 - b_1``
    in B1 at t_ref (R = R_B1_B2 there, from the corrected reference rotations)."""
    nz = modes.nz
    b1 = offsets[0] + sigmas[0] * z[start:start + 3]
    b2 = offsets[1] + sigmas[1] * z[nz + start:nz + start + 3]
    c1t = reference.rot_1[0].T
    r2 = c1t @ rot_a @ reference.rot_2[0]  # R_B1_B2 at t_ref
    rel = r2 @ b2 - b1
    g_x = np.zeros((3, 9))
    g_x[:, 6:9] = -c1t @ hat(rot_a @ reference.rot_2[0] @ b2)
    g_z = np.zeros((3, 2 * nz))
    g_z[:, start:start + 3] = -sigmas[0] * np.eye(3)
    g_z[:, nz + start:nz + start + 3] = sigmas[1] * r2
    return b1, b2, rel, g_x, g_z


def accel_bias_estimate(reference, modes: ImuModes, z: Array, rot_a: Array, sigma: float) -> tuple[Array, Array, Array,
                                                                                                Array, Array]:
    """(b_1, b_2, relative bias, its Jacobian over (xi_A, eta_A, dphi) (3, 9), over z (3, 2 nz)).

    The relative bias ``R b_2 - b_1`` in B1 at t_ref (R = R_B1_B2 there, from the corrected reference rotations):
    the specific-force error of the relative acceleration, the part of the two biases the bearings see best.
    """
    start = modes.nz - bias_count(modes) if bias_count(modes) else modes.nz - 3
    return _bias_pair(reference, modes, z, rot_a, start, (sigma, sigma), np.zeros((2, 3)))


def gyro_bias_estimate(reference, modes: BiasedModes, z: Array, rot_a: Array) -> tuple[Array, Array, Array, Array,
                                                                                       Array]:
    """(b_1, b_2, relative gyro bias ``R b_2 - b_1`` in B1 at t_ref, its Jacobians over x (3, 9) and z (3, 2 nz)):
    each drone's total gyro bias, the linearization point plus the columns' step (:class:`BiasColumns`)."""
    assert modes.biases is not None and modes.biases.gyro_sigma is not None
    return _bias_pair(reference, modes, z, rot_a, modes.nz - 3, modes.biases.gyro_sigma,
                      np.asarray(modes.biases.gyro_lin, float))


def gyro_bias_sources_unknown(window: CoopWindow) -> tuple[bool, bool]:
    """Per drone: True when the window's diagnostics say the window stage supplied no gyro bias (source
    ``gyro=zero`` in ``bias_source_1/2``: no static segment, or ``--gyro-bias zero``); False without them."""
    diag = window.diagnostics or {}
    out = []
    for i in ("1", "2"):
        unknown = False
        for part in str(diag.get(f"bias_source_{i}") or "").split(";"):
            key, _, value = part.strip().partition("=")
            unknown = unknown or (key == "gyro" and value in UNSUPPLIED_GYRO_SOURCES)
        out.append(unknown)
    return out[0], out[1]


def gyro_bias_unknown(window: CoopWindow) -> bool:
    """True when a drone's gyro bias was not supplied by the window stage (:func:`gyro_bias_sources_unknown`)."""
    return any(gyro_bias_sources_unknown(window))


def _grid_with_beta(window: CoopWindow) -> tuple[Array, list[Array], list[Array], list[Array]]:
    """:func:`coop_imu_modes._grid` with each agent's beta on the grid too."""
    parts: list[Preintegrated] = [window.cam1.imu, window.reference]
    if window.cam2 is not None:
        parts.append(window.cam2.imu)
    times = np.concatenate([[0.0]] + [p.times for p in parts])
    t_unique, first = np.unique(times, return_index=True)
    out = []
    for name, start in (("rot", np.eye(3)[None]), ("vel", np.zeros((1, 3))), ("beta", np.zeros((1, 3)))):
        out.append([np.concatenate([start] + [getattr(p, f"{name}_{a}") for p in parts])[first] for a in (1, 2)])
    return t_unique, out[0], out[1], out[2]


def rebias_window(window: CoopWindow, biases: Array) -> CoopWindow:
    """``window`` with each drone's preintegration re-integrated for a gyro bias ``biases[i]`` lower (2, 3)
    (vifuse_cli.imu.gyro_bias.rebias_grid on the union of its times). Raises ValueError for a window with times
    before its start (the grid is integrated from C(0) = I)."""
    from vifuse_cli.imu.gyro_bias import rebias_grid

    times, rots, vels, betas = _grid_with_beta(window)
    if times[0] < 0.0:
        raise ValueError("window has preintegration times before its start")
    new = [rebias_grid(times, rots[a], vels[a], betas[a], np.asarray(biases[a], float)) for a in (0, 1)]

    def on(pre: Preintegrated) -> Preintegrated:
        k = np.searchsorted(times, pre.times)
        kw = {}
        for a, tag in ((0, "1"), (1, "2")):
            kw["rot_" + tag], kw["vel_" + tag], kw["beta_" + tag] = new[a][0][k], new[a][1][k], new[a][2][k]
        return replace(pre, **kw)

    cam2 = None if window.cam2 is None else replace(window.cam2, imu=on(window.cam2.imu))
    return replace(window, cam1=replace(window.cam1, imu=on(window.cam1.imu)), cam2=cam2,
                   reference=on(window.reference))
