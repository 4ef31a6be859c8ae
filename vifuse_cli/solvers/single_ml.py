"""Maximum-likelihood refinement of the single-agent state on bearing angles (pure, no I/O).

Model (problem.py conventions; t relative to tA, everything in N = body at tA)::

    C'_j   = Exp(-H_j b_g) C_j                                    (gyro bias, first order in b_g)
    p_j    = F_k - V_A t_j - chi_A t_j^2/2 - (beta_j + Jb_j b_g - G_j b_a) - C'_j c
    q_j    = C'_j^T p_j                                           (the ray from the camera, in B)
    r_j    = E_j q_j / |q_j| / sigma_j                            (E_j: 2x3 tangent basis at the measured b_j)

``H = int C``, ``G = int H`` (accelerometer-bias Jacobians, exact when the preintegrator provides
``rot_int_1`` / ``rot_dint_1``), ``Jb = int int [a]x H`` (first-order gyro-bias Jacobian of beta, computed
here from the preintegrated values at the bearing times: ``Jv(t) = [vel(t)]x H(t) - int [vel]x C``,
``Jb = int Jv``, trapezoid rule). Gravity lives on the sphere ``|chi| = g``: a 2-D tangent step and a
retraction. Levenberg-Marquardt with the analytic Jacobian (numerical for b_g) and a Huber loss (3 sigma) per bearing
(mis-associated landmark tracks); the accelerometer-bias prior is ``single_closed_form.accel_bias_prior`` (tight
along the static gravity direction when the window stage measured that component); the bearing sigmas are
rescaled to the measured residual scale when they are too small and the residuals are noise (:func:`consistency`);
the covariance is the
inverse Gauss-Newton Hessian ``(J^T J)^-1`` mapped to the state at ``t_ref`` (V, chi, [b_a], [b_g], F_k),
which is also the Cramer-Rao bound when evaluated at the truth (:func:`cramer_rao_bound`).

Landmark tracks are checked one by one (:func:`ml_method`, :func:`track_statistics`): a track whose chi-square at
the window's residual scale no static landmark explains is split at its residual jump (an identity switch) or
dropped, and the window solved again; tracks of fewer than ``MIN_TRACK_IMAGES`` images are left out; a scale the
covariance leaves uncertain to more than a third is ``weak_scale`` (the cooperative solvers' SCALE_SNR_MIN).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.geometry import hat, so3_exp
from vifuse_cli.imu.preintegration import ERROR_SUBSTEPS_PER_S, ErrorPropagation, error_propagation
from vifuse_cli.solvers.coop_common import SCALE_SNR_MIN
from vifuse_cli.solvers.problem import ImuNoiseParams, SingleWindow, Solution
from vifuse_cli.solvers.single_closed_form import (
    BIAS_PRIOR_SIGMA,
    BiasPrior,
    accel_bias_prior,
    bias_jacobians,
    bias_prior_sqrt_information,
    build_system,
    cap_bias_prior,
    rotation_integrals,
    solve_linear,
)

Array = NDArray[np.float64]

GYRO_BIAS_PRIOR_SIGMA = 2e-4  # rad/s: what a 1 s static segment leaves at the EuRoC density 1.7e-4 rad/s/sqrt(Hz)
# m/s^2: the accelerometer-bias prior of ml's linear start (the refinement has ``bias_prior_sigma``): the linear
# system with a wide prior trades tilt for horizontal bias on short windows of near-constant attitude (measured on
# single-room windows: 22 % speed error, 26 deg pitch at 0.5); started here, the refinement lets the data decide.
START_BIAS_PRIOR_SIGMA = 0.1
# Levenberg-Marquardt iterations of the gyro-bias stage at least: its start (the state without the gyro bias) is
# far off when the whole turn-on bias is unknown (measured: 0.02 rad/s, real-path 3 s windows, 50 -> not converged,
# 200 -> 0.2-1.7 % speed error)
GYRO_STAGE_MAX_ITERATIONS = 200
GYRO_TURN_ON_SIGMA = 0.05  # rad/s: prior on an unknown gyro bias (no static segment; EuRoC turn-on biases up to 0.08)
# consistency of the fit (``inconsistent`` status, :func:`consistency`). The bearing noise is measured from the
# bearings themselves: the successive differences of each feature's residuals (a model error -- an unmodelled gyro
# bias, a time offset, a wrong calibration -- is smooth along a track and cancels in them; white noise does not).
# The fit is inconsistent when its residual scale is beyond the stated sigmas (more than SIGMA_RESCALE_MIN times
# them: residuals within the stated noise fit, whatever their shape) and more than INCONSISTENT_SCALE_RATIO times
# that noise scale
# (white noise: 1; noise with lag-1 correlation rho: 1 / sqrt(1 - rho), 2 at rho = 0.75; a 0.02 rad/s gyro bias on
# noise-free bearings: 6-9), or when more than INCONSISTENT_OUTLIER_SHARE of the bearings are beyond HUBER_K
# sigmas at the measured scale (Gaussian: exp(-K^2/2) = 1.1 %: mis-associated tracks, not noise). The ratio needs
# MIN_NOISE_DIFFERENCES successive differences (else only the outlier share is checked).
INCONSISTENT_SCALE_RATIO = 2.0
INCONSISTENT_OUTLIER_SHARE = 0.25
MIN_NOISE_DIFFERENCES = 20
# the stated bearing sigmas (the detector's ``sigma_rad``) are multiplied by the measured residual scale when it
# exceeds this factor, and the fit repeated, so that the Huber threshold, the weight of the bias priors against the
# bearings and the covariance follow the real noise (sample data: detected centroids 1.3-2.6 x their stated sigma);
# never scaled down (a detector that overstates its noise gives a conservative covariance)
SIGMA_RESCALE_MIN = 1.2
HUBER_K = 3.0  # Huber threshold in sigmas: Gaussian inliers are untouched, mis-associated tracks are down-weighted
# Per-track consistency (:func:`track_statistics`; mis-associated landmark tracks: another drone's tag taken for a
# static one, an identity switch, a spurious blob). The Huber loss bounds what one such track does to the fit but
# leaves it in the estimate and the reported features; a track is rejected when its chi-square at the window's
# robust residual scale (max(1, fit scale): the stated sigmas, or the measured scale when it is larger) is beyond
# what the window's model error allows, TRACK_SCALE_RATIO (= INCONSISTENT_SCALE_RATIO: the same allowance for
# smooth model errors as the window test; clean tracks of the robustness runs and single-room windows: chi2/dof
# <= 2.5, i.e. a ratio <= 1.6), AND improbable for Gaussian noise: chi-square tail below TRACK_FALSE_ALARM / (number
# of tracks) (Bonferroni: one false alarm in 1000 windows; a two-image track with one redundant equation cannot
# reach it by a moderate misfit). The worst track is split at its residual jump (an identity switch: the longer
# segment kept when it then fits, MIN_SEGMENT_IMAGES at least) or dropped, the window solved again from the
# linear start, until no track is rejected (``extra["rejected_tracks"]``, the bearings removed in ``outliers``,
# the solutions table's ``n_outliers``). A track left inconsistent (the last feature) gives ``inconsistent: ...``.
TRACK_SCALE_RATIO = INCONSISTENT_SCALE_RATIO
TRACK_FALSE_ALARM = 1e-3
MIN_SEGMENT_IMAGES = 4
MAX_REMOVAL_CANDIDATES = 4  # tracks (least probable first) whose removal is tried per rejection step: one fit each
# Tracks of fewer images than this are not used with noisy bearings: a feature seen twice has one redundant
# equation (4 for 3 unknowns), so the static-landmark model cannot be checked on it, and a moving object tracked
# for two images fits a static point exactly (robustness runs: two-image tracks of the other drone's tags
# located 300-1500 % off with ok status). Three images give three redundant equations (the paper's minimal case
# with two features keeps its three images).
MIN_TRACK_IMAGES = 3
# Weak scale (Property 1 / 8 in the single-agent form): the state is reported but not ``ok`` when the covariance
# gives a relative standard deviation of the speed or of the mean feature distance beyond 1 / SCALE_SNR_MIN,
# the cooperative solvers' scale signal-to-noise bound (coop_common.SCALE_SNR_MIN = 3: a scale known to a third
# of itself). A feature whose own distance is that uncertain in an otherwise ``ok`` window is not reported
# (NaN row, ``extra["unlocated_features"]``).
WEAK_SCALE_RELATIVE_SD = 1.0 / SCALE_SNR_MIN


# In-flight IMU noise. An unfiltered MEMS IMU on a drone folds propeller vibration (80-200 Hz and harmonics) into the
# band the estimator uses: at 100 Hz the in-flight density was 0.1-0.43 m/s^2/sqrt(Hz) against the 0.002 the rig
# states (robustness real-vib-100, measured - true samples), normalized velocity errors of ml ~20-35 (chi2_3 median
# 2.37). The window stage measures it from the raw samples (window/imu_noise.py: gyro and accelerometer, 5-40 Hz,
# the flight median) and puts it in ``window.noise`` where it exceeds the rig's by 2 x, for single windows as for
# coop ones; the window says it measured through ``diagnostics["measured_*_noise_density_1"]``
# (:func:`window_noise_measurement`), and ml then takes ``window.noise`` as it is (observability and covariance).
# Only a window without that measurement (built outside the window stage, an IMU below 25 Hz, a flight shorter than
# a 2 s block) falls back to :func:`measured_imu_noise` (accelerometer only, from ``beta_1`` at the image times: it
# reads 0.03-0.19 where the error is 0.1-0.4 on real-vib-100, F13), used where it exceeds the stated density by
# this ratio (the window stage's INFLATE_RATIO).
IMU_NOISE_MEASURED_RATIO = 2.0
MIN_NOISE_INTERVALS = 10  # second differences needed to measure the density
_CHI2_1_MEDIAN = 0.454936  # median of chi2 with 1 degree of freedom


def measured_imu_noise(window: SingleWindow) -> tuple[float, int]:
    """(accelerometer density m/s^2/sqrt(Hz), fourth differences used) of the IMU noise in this window, from its
    preintegrated double integral ``beta_1`` at the image times (no raw samples needed).

    With images every ``h`` (uniform: spacing within 10 % of the median, else NaN), ``u_j = (beta_j+1 - beta_j) / h``
    is the mean velocity over an interval, and ``D_j = (u_j - 3 u_j+1 + 3 u_j+2 - u_j+3) / h`` the second difference
    of triangle-weighted mean accelerations (kernel nodes [0, 1, -2, 1, 0] / h over ``t_j .. t_j+4``): white noise of
    density ``q`` gives ``var D = q^2 8 / (3 h)`` per axis, a smooth flight's part is ``~a w^4 h^2`` (loops, < 1 Hz:
    well under a mm/s^2 at 20 Hz images), and a vibration line at ``f >> 1/h`` leaks only ``~1/(pi f h)^2``
    (the triangle's sinc^2) -- what the bearings see of it through ``beta``. ``q^2`` is the median of the squared
    normalized ``D`` (all axes) over the chi2_1 median (robust to a manoeuvre). NaN when the window has fewer than
    ``MIN_NOISE_INTERVALS`` of them. The gyro is not measured (only ``C`` at the image times: a single integral)."""
    t, first = np.unique(np.asarray(window.imu.times, float), return_index=True)
    if len(t) < MIN_NOISE_INTERVALS + 5:
        return float("nan"), 0
    h_all = np.diff(t)
    h = float(np.median(h_all))
    if h <= 0 or np.max(np.abs(h_all - h)) > 0.1 * h:
        return float("nan"), 0
    beta = np.asarray(window.imu.beta_1, float)[first]
    u = np.diff(beta, axis=0) / h
    d = (u[:-3] - 3.0 * u[1:-2] + 3.0 * u[2:-1] - u[3:]) / h
    z2 = (d * d) / (8.0 / (3.0 * h))
    return float(np.sqrt(np.median(z2) / _CHI2_1_MEDIAN)), len(d)


def window_noise_measurement(window: SingleWindow) -> tuple[float, float] | None:
    """(gyro, accel) white-noise densities the window stage measured in the agent's flight (``diagnostics``
    ``measured_gyro_noise_density_1`` / ``measured_accel_noise_density_1``, window/imu_noise.py), None when the
    window carries no finite accelerometer measurement."""
    diag = window.diagnostics or {}
    accel = diag.get("measured_accel_noise_density_1")
    if accel is None or not np.isfinite(float(accel)):
        return None
    gyro = diag.get("measured_gyro_noise_density_1")
    return (float(gyro) if gyro is not None else float("nan")), float(accel)


def with_measured_imu_noise(window: SingleWindow, ratio: float = IMU_NOISE_MEASURED_RATIO
                            ) -> tuple[SingleWindow, dict]:
    """The window with the IMU noise model ml uses, and what was measured (``extra["imu_noise_measured"]``).

    When the window stage measured the flight's noise (:func:`window_noise_measurement`) the window is returned as
    it is: its ``noise`` already holds the measured densities where they exceed the rig's by the window stage's
    ratio (``source`` "window", ``used`` when a density there is the measured one). Otherwise (fallback) the
    accelerometer density is measured here (:func:`measured_imu_noise`) and replaces the stated one when it exceeds
    it by ``ratio`` (``source`` "solver")."""
    stated: ImuNoiseParams = window.noise
    flight = window_noise_measurement(window)
    if flight is not None:
        gyro, accel = flight
        used_g = bool(np.isfinite(gyro) and stated.gyro_noise_density == gyro)
        used_a = bool(stated.accel_noise_density == accel)
        return window, {"source": "window", "accel_density": accel, "gyro_density": gyro,
                        "used": used_a or used_g, "used_accel": used_a, "used_gyro": used_g}
    accel, n = measured_imu_noise(window)
    info = {"source": "solver", "accel_density": accel, "differences": n,
            "accel_ratio": accel / stated.accel_noise_density, "used": False}
    if n == 0 or not info["accel_ratio"] > ratio:
        return window, info
    info["used"] = True
    return replace(window, noise=replace(stated, accel_noise_density=accel)), info


def _imu_noise_note(info: dict) -> str:
    """The note ml adds when a measured IMU density is in the noise model (:func:`with_measured_imu_noise`)."""
    if not info.get("used"):
        return ""
    if info.get("source") == "window":
        parts = ([f"accelerometer {info['accel_density']:.2e} m/s^2/sqrt(Hz)"] if info.get("used_accel") else []) \
            + ([f"gyro {info['gyro_density']:.2e} rad/s/sqrt(Hz)"] if info.get("used_gyro") else [])
        return (f"IMU noise measured in the flight by the window stage, {' and '.join(parts)} (> 2 x the rig's: "
                "used; aliased vibration?)")
    return (f"accelerometer noise measured in the window {info['accel_density']:.2e} m/s^2/sqrt(Hz), "
            f"{info['accel_ratio']:.1f} x the rig's (> {IMU_NOISE_MEASURED_RATIO:g} x: used; aliased vibration?)")


def _tangent_basis(v: Array) -> Array:
    """(n, 2, 3) orthonormal rows spanning the plane orthogonal to each unit vector of ``v`` (n, 3)."""
    helper = np.where(np.abs(v[:, :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    e1 = np.cross(v, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(v, e1)
    return np.stack([e1, e2], axis=1)


def gyro_bias_jacobians(times: Array, rot: Array, vel: Array, rot_int: Array) -> tuple[Array, Array]:
    """First-order ``d vel/d b_g = [vel]x H - int [vel]x C`` and ``d beta/d b_g = int d vel/d b_g`` at
    ``times`` from the values at those times only (trapezoid rule, ``C(0) = I``, ``vel(0) = 0``)."""
    t = np.asarray(times, float)
    order = np.argsort(t, kind="stable")
    uniq, first, inverse = np.unique(t[order], return_index=True, return_inverse=True)
    cu, vu = rot[order][first], vel[order][first]
    if uniq[0] > 0:
        uniq = np.concatenate([[0.0], uniq])
        cu = np.concatenate([np.eye(3)[None], cu])
        vu = np.concatenate([np.zeros((1, 3)), vu])
        inverse = inverse + 1
    hu, _ = rotation_integrals(uniq, cu)
    dt = np.diff(uniq)[:, None, None]
    vc = hat(vu) @ cu
    int_vc = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(0.5 * dt * (vc[1:] + vc[:-1]), axis=0)])
    jv = hat(vu) @ hu - int_vc
    jb = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(0.5 * dt * (jv[1:] + jv[:-1]), axis=0)])
    out_v, out_b = np.empty((len(t), 3, 3)), np.empty((len(t), 3, 3))
    out_v[order], out_b[order] = jv[inverse], jb[inverse]
    return out_v, out_b


@dataclass
class MlProblem:
    """Everything the residual needs, precomputed once per window."""

    times: Array
    rot: Array
    beta: Array
    bearings: Array
    basis: Array  # (n, 2, 3)
    inv_sigma: Array
    slot: NDArray[np.int64]
    n_feat: int
    centre: Array
    gravity: float
    h: Array
    g: Array
    jb: Array | None
    use_accel_bias: bool
    use_gyro_bias: bool
    bias_prior_root: Array | None = None  # zero-mean prior on b_a: residual rows L b_a (bias_prior_sqrt_information)
    whitened: bool = True  # residuals in sigmas (False: exact bearings, residuals in rad)
    huber: float | None = HUBER_K  # robust loss on each bearing's whitened 2-D residual (None: least squares)
    gyro_prior_sigma: float | None = None  # zero-mean prior on the residual gyro bias (residual b_g / sigma)

    @property
    def n_params(self) -> int:
        return 3 * self.n_feat + 5 + 3 * self.use_accel_bias + 3 * self.use_gyro_bias


def _unpack(prob: MlProblem, theta: Array, chi0: Array, basis: Array):
    k = prob.n_feat
    feats = theta[: 3 * k].reshape(k, 3)
    vel = theta[3 * k: 3 * k + 3]
    chi = chi0 + basis @ theta[3 * k + 3: 3 * k + 5]
    chi = prob.gravity * chi / np.linalg.norm(chi)
    i = 3 * k + 5
    ba = theta[i: i + 3] if prob.use_accel_bias else np.zeros(3)
    i += 3 * prob.use_accel_bias
    bg = theta[i: i + 3] if prob.use_gyro_bias else np.zeros(3)
    return feats, vel, chi, ba, bg


def _rays(prob: MlProblem, feats: Array, vel: Array, chi: Array, ba: Array, bg: Array) -> tuple[Array, Array]:
    """(q_j rays in B, C'_j)."""
    t = prob.times
    rot = prob.rot
    beta = prob.beta - prob.g @ ba
    if prob.use_gyro_bias:
        rot = so3_exp(-(prob.h @ bg)) @ rot
        beta = beta + prob.jb @ bg
    p = feats[prob.slot] - np.outer(t, vel) - 0.5 * np.outer(t * t, chi) - beta - rot @ prob.centre
    return np.einsum("nji,nj->ni", rot, p), rot


def _residual(prob: MlProblem, q: Array, ba: Array, bg: Array | None = None) -> Array:
    u = q / np.linalg.norm(q, axis=1, keepdims=True)
    res = (np.einsum("nij,nj->ni", prob.basis, u) * prob.inv_sigma[:, None]).ravel()
    if prob.use_accel_bias and prob.bias_prior_root is not None:
        res = np.concatenate([res, prob.bias_prior_root @ ba])
    if prob.use_gyro_bias and prob.gyro_prior_sigma and bg is not None:
        res = np.concatenate([res, bg / prob.gyro_prior_sigma])
    return res


def residual_and_jacobian(prob: MlProblem, theta: Array, chi0: Array, basis: Array) -> tuple[Array, Array]:
    """Whitened bearing residuals (2n,) and their Jacobian (2n, p) at ``theta`` (tangent chart at chi0)."""
    feats, vel, chi, ba, bg = _unpack(prob, theta, chi0, basis)
    q, rot = _rays(prob, feats, vel, chi, ba, bg)
    res = _residual(prob, q, ba, bg)
    nq = np.linalg.norm(q, axis=1)
    u = q / nq[:, None]
    proj = (np.eye(3)[None] - u[:, :, None] * u[:, None, :]) / nq[:, None, None]
    jq = np.einsum("nij,njk->nik", prob.basis, proj) * prob.inv_sigma[:, None, None]  # (n,2,3)
    jqr = np.einsum("nik,njk->nij", jq, rot)  # jq @ C'^T  (n,2,3)
    n, k = len(prob.times), prob.n_feat
    jac = np.zeros((n, 2, prob.n_params))
    cols = 3 * prob.slot[:, None] + np.arange(3)[None, :]
    rows = np.arange(n)[:, None]
    for c in range(3):
        jac[rows[:, 0], :, cols[:, c]] = jqr[:, :, c]
    t = prob.times
    jac[:, :, 3 * k: 3 * k + 3] = -t[:, None, None] * jqr
    # d chi / d delta at the current point (retraction): g (I - chi chi^T/g^2) B / |chi0 + B delta|
    raw = chi0 + basis @ theta[3 * k + 3: 3 * k + 5]
    nr = np.linalg.norm(raw)
    uc = raw / nr
    dchi = prob.gravity * (np.eye(3) - np.outer(uc, uc)) @ basis / nr
    jac[:, :, 3 * k + 3: 3 * k + 5] = -0.5 * (t * t)[:, None, None] * (jqr @ dchi)
    i = 3 * k + 5
    if prob.use_accel_bias:
        jac[:, :, i: i + 3] = jqr @ prob.g
        i += 3
    if prob.use_gyro_bias:
        eps = 1e-6
        for c in range(3):
            d = np.zeros_like(theta)
            d[i + c] = eps
            fp = _residual(prob, _rays(prob, *_unpack(prob, theta + d, chi0, basis))[0], ba)
            fm = _residual(prob, _rays(prob, *_unpack(prob, theta - d, chi0, basis))[0], ba)
            jac[:, :, i + c] = ((fp[:2 * n] - fm[:2 * n]) / (2 * eps)).reshape(n, 2)
    jac = jac.reshape(2 * n, -1)
    if prob.huber:  # rows scaled so |r_j|^2 = rho(|r_j|); the Jacobian by the same factor (IRLS, as Ceres does)
        norms = np.linalg.norm(res[:2 * n].reshape(n, 2), axis=1)
        k_h = prob.huber
        factor = np.where(norms <= k_h, 1.0, np.sqrt(np.maximum(2 * k_h * norms - k_h * k_h, 0.0)) / np.maximum(norms, 1e-300))
        f2 = np.repeat(factor, 2)
        res = res.copy()
        res[:2 * n] *= f2
        jac *= f2[:, None]
    if prob.use_accel_bias and prob.bias_prior_root is not None:
        prior = np.zeros((3, jac.shape[1]))
        prior[:, 3 * k + 5: 3 * k + 8] = prob.bias_prior_root
        jac = np.vstack([jac, prior])
    if prob.use_gyro_bias and prob.gyro_prior_sigma:
        prior = np.zeros((3, jac.shape[1]))
        j0 = 3 * k + 5 + 3 * prob.use_accel_bias
        prior[:, j0: j0 + 3] = np.eye(3) / prob.gyro_prior_sigma
        jac = np.vstack([jac, prior])
    return res, jac


def _sphere_basis(chi: Array) -> Array:
    return _tangent_basis((chi / np.linalg.norm(chi))[None])[0].T  # (3, 2)


@dataclass
class MlResult:
    features_n: Array
    velocity_n: Array
    gravity_n: Array
    accel_bias: Array
    gyro_bias: Array
    cost: float
    iterations: int
    hessian: Array
    converged: bool


def make_problem(window: SingleWindow, used: NDArray[np.int64], accel_bias: bool, gyro_bias: bool,
                 bias_prior_sigma: BiasPrior = None) -> MlProblem:
    imu = window.imu
    index = np.asarray(window.feature_index)
    slot_of = np.full(len(window.feature_ids), -1, dtype=np.int64)
    slot_of[used] = np.arange(len(used))
    keep = slot_of[index] >= 0
    h, g, _, _, _ = bias_jacobians(window)
    jb = None
    if gyro_bias:
        _, jb = gyro_bias_jacobians(imu.times, imu.rot_1, imu.vel_1, h)
        jb = jb[keep]
    b = np.asarray(window.bearings, float)[keep]
    sig = np.asarray(window.sigma_rad, float)[keep]
    prior = bias_prior_sqrt_information(bias_prior_sigma) if np.any(sig > 0) else None  # exact bearings: the data decide
    sig = np.where(sig > 0, sig, 1.0)
    return MlProblem(np.asarray(imu.times, float)[keep], imu.rot_1[keep], imu.beta_1[keep], b, _tangent_basis(b),
                     1.0 / sig, slot_of[index][keep], len(used), np.asarray(window.camera_centre, float),
                     window.gravity, h[keep], g[keep], jb, accel_bias, gyro_bias, prior, prior is not None or
                     bool(np.any(np.asarray(window.sigma_rad)[keep] > 0)))


def refine(prob: MlProblem, features_n: Array, velocity_n: Array, gravity_n: Array, accel_bias: Array | None = None,
           gyro_bias: Array | None = None, max_iterations: int = 50) -> MlResult:
    """Levenberg-Marquardt on the whitened bearing residuals from an initial state (in N)."""
    chi0 = prob.gravity * gravity_n / np.linalg.norm(gravity_n)
    basis = _sphere_basis(chi0)
    parts = [np.asarray(features_n, float).ravel(), np.asarray(velocity_n, float), np.zeros(2)]
    if prob.use_accel_bias:
        parts.append(np.zeros(3) if accel_bias is None else np.asarray(accel_bias, float))
    if prob.use_gyro_bias:
        parts.append(np.zeros(3) if gyro_bias is None else np.asarray(gyro_bias, float))
    theta = np.concatenate(parts)
    res, jac = residual_and_jacobian(prob, theta, chi0, basis)
    cost = float(res @ res)
    damping = 1e-4
    converged = False
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (reported)
        jtj = jac.T @ jac
        grad = jac.T @ res
        diag = np.diag(jtj).copy()
        diag[diag <= 0] = 1.0
        improved = False
        for _ in range(12):
            try:
                step = -np.linalg.solve(jtj + damping * np.diag(diag), grad)
            except np.linalg.LinAlgError:
                damping *= 10
                continue
            trial = theta + step
            # re-chart gravity at the new point
            _, _, chi_t, _, _ = _unpack(prob, trial, chi0, basis)
            trial_chart = trial.copy()
            k = prob.n_feat
            trial_chart[3 * k + 3: 3 * k + 5] = 0.0
            basis_t = _sphere_basis(chi_t)
            res_t, jac_t = residual_and_jacobian(prob, trial_chart, chi_t, basis_t)
            cost_t = float(res_t @ res_t)
            if cost_t <= cost:
                small = (np.linalg.norm(step) <= 1e-10 * (1.0 + np.linalg.norm(theta)) or cost - cost_t <= 1e-12 * cost
                         or (prob.whitened and cost - cost_t <= 1e-4))  # chi^2 change << 1: statistically converged
                theta, chi0, basis, res, jac, cost = trial_chart, chi_t, basis_t, res_t, jac_t, cost_t
                damping = max(damping / 10, 1e-12)
                improved = True
                if small:
                    converged = True
                break
            damping *= 10
        if not improved:
            converged = True  # no descent possible: at a minimum to machine precision
            break
        if converged:
            break
    feats, vel, chi, ba, bg = _unpack(prob, theta, chi0, basis)
    return MlResult(feats, vel, chi, ba, bg, cost, iterations, jac.T @ jac, converged)


def _rescaled(prob: MlProblem, sigma_scale: float) -> MlProblem:
    """The problem with every bearing sigma multiplied by ``sigma_scale`` (priors unchanged)."""

    return replace(prob, inv_sigma=prob.inv_sigma / sigma_scale)


def _theta_from(prob: MlProblem, feats: Array, vel: Array, ba: Array, bg: Array) -> Array:
    parts = [feats.ravel(), vel, np.zeros(2)]
    if prob.use_accel_bias:
        parts.append(ba)
    if prob.use_gyro_bias:
        parts.append(bg)
    return np.concatenate(parts)


def reference_terms(window: SingleWindow, prob: MlProblem) -> tuple[Array, Array, Array | None, Array | None]:
    """The parts of :func:`reference_state` that depend on the window only: ``H``, ``G`` at t_ref and (gyro bias
    estimated) the gyro-bias Jacobians of vel and beta at t_ref. Computed once for a finite-difference loop."""
    ref = window.reference
    _, _, h_ref, g_ref, _ = bias_jacobians(window)
    if not prob.use_gyro_bias:
        return h_ref, g_ref, None, None
    imu = window.imu
    times = np.concatenate([imu.times, ref.times[:1]])
    hh, _ = rotation_integrals(times, np.concatenate([imu.rot_1, ref.rot_1[:1]]))
    jv, jb = gyro_bias_jacobians(times, np.concatenate([imu.rot_1, ref.rot_1[:1]]),
                                 np.concatenate([imu.vel_1, ref.vel_1[:1]]), hh)
    return h_ref, g_ref, jv[-1], jb[-1]


def reference_state(window: SingleWindow, prob: MlProblem, feats: Array, vel: Array, chi: Array, ba: Array,
                    bg: Array, terms: tuple | None = None) -> Array:
    """State vector at t_ref [V (3), chi (3), (b_a), (b_g), F_k (3K')] in B from the N unknowns (``terms``:
    :func:`reference_terms` of this window, computed here when None)."""
    ref = window.reference
    h_ref, g_ref, jv_ref, jb_ref = terms if terms is not None else reference_terms(window, prob)
    c = ref.rot_1[0]
    t = float(ref.times[0])
    beta = ref.beta_1[0] - g_ref @ ba
    v = ref.vel_1[0] - h_ref @ ba
    if prob.use_gyro_bias:
        c = so3_exp(-(h_ref @ bg)) @ c
        beta = beta + jb_ref @ bg
        v = v + jv_ref @ bg
    disp = vel * t + 0.5 * chi * t * t + beta
    parts = [c.T @ (vel + chi * t + v), c.T @ chi]
    if prob.use_accel_bias:
        parts.append(ba)
    if prob.use_gyro_bias:
        parts.append(bg)
    parts.append(((feats - disp) @ c).ravel())
    return np.concatenate(parts)


def state_covariance(window: SingleWindow, prob: MlProblem, result: MlResult) -> Array:
    """Covariance of the state at t_ref from the inverse Gauss-Newton Hessian (in the sphere chart)."""
    chi0 = result.gravity_n
    basis = _sphere_basis(chi0)
    theta = _theta_from(prob, result.features_n, result.velocity_n, result.accel_bias, result.gyro_bias)
    _, jac = residual_and_jacobian(prob, theta, chi0, basis)
    return _map_covariance(window, prob, theta, chi0, basis, jac)


def state_jacobian(window: SingleWindow, prob: MlProblem, theta: Array, chi0: Array, basis: Array) -> Array:
    """d (state at t_ref, :func:`reference_state`) / d theta by central differences (step 1e-6)."""
    eps = 1e-6
    terms = reference_terms(window, prob)
    f0 = reference_state(window, prob, *_unpack(prob, theta, chi0, basis), terms)
    jm = np.empty((len(f0), len(theta)))
    for i in range(len(theta)):
        d = np.zeros_like(theta)
        d[i] = eps
        fp = reference_state(window, prob, *_unpack(prob, theta + d, chi0, basis), terms)
        fm = reference_state(window, prob, *_unpack(prob, theta - d, chi0, basis), terms)
        jm[:, i] = (fp - fm) / (2 * eps)
    return jm


def _map_covariance(window, prob, theta, chi0, basis, jac, jm: Array | None = None) -> Array:
    cov_theta = np.linalg.pinv(jac.T @ jac)
    if jm is None:
        jm = state_jacobian(window, prob, theta, chi0, basis)
    return jm @ cov_theta @ jm.T


def cramer_rao_bound(window: SingleWindow, features_n: Array, velocity_n: Array, gravity_n: Array,
                     accel_bias: bool = True, gyro_bias: bool = False, bias_prior_sigma: BiasPrior = None) -> Array:
    """Cramer-Rao bound (bearing noise only, IMU taken as exact, biases unknown) of the state at t_ref
    [V, chi, (b_a), (b_g), F_k] at the true window-start unknowns (N frame), all features used.
    ``bias_prior_sigma`` adds the prior's information ``I / sigma_b^2`` (the bound of the MAP estimate)."""
    used = np.arange(len(window.feature_ids))
    prob = make_problem(window, used, accel_bias, gyro_bias, bias_prior_sigma)
    prob.huber = None  # the bound of the Gaussian model: no robust down-weighting
    chi0 = window.gravity * gravity_n / np.linalg.norm(gravity_n)
    basis = _sphere_basis(chi0)
    theta = _theta_from(prob, np.asarray(features_n, float), np.asarray(velocity_n, float), np.zeros(3), np.zeros(3))
    _, jac = residual_and_jacobian(prob, theta, chi0, basis)
    return _map_covariance(window, prob, theta, chi0, basis, jac)


GYRO_SD_MAX_BEARINGS = 240  # bearings kept (whole images) for the gyro-bias observability bound in ml


def thin_window(window: SingleWindow, max_bearings: int) -> SingleWindow:
    """The window with every k-th image only (the first and last kept), at most about ``max_bearings`` bearings."""

    times = np.asarray(window.imu.times)
    step = int(np.ceil(len(times) / max(max_bearings, 1)))
    if step <= 1:
        return window
    uniq = np.unique(times)
    keep_t = np.union1d(uniq[::step], uniq[-1:])
    keep = np.isin(times, keep_t)
    imu = window.imu

    def sub(x):
        return None if x is None else np.asarray(x)[keep]

    pre = replace(imu, times=times[keep], rot_1=sub(imu.rot_1), vel_1=sub(imu.vel_1), beta_1=sub(imu.beta_1),
                  rot_int_1=sub(imu.rot_int_1), rot_dint_1=sub(imu.rot_dint_1))
    return replace(window, imu=pre, bearings=np.asarray(window.bearings)[keep], sigma_rad=np.asarray(window.sigma_rad)[keep],
                   feature_index=np.asarray(window.feature_index)[keep])


def _gyro_bias_window_sd(window: SingleWindow, prob: MlProblem, jac: Array, best: MlResult, accel_bias: bool,
                         bias_prior_sigma: BiasPrior, all_features: bool) -> tuple[Array, str]:
    """Per-axis sd of the gyro bias from the window alone: with the IMU noise counted (:func:`cramer_rao_bound_imu`
    at the estimate, on every k-th image so it stays cheap: fewer images give a larger sd) when every feature is
    used and the accelerometer bias is estimated, else from ml's information (IMU taken as exact: optimistic)."""
    if all_features and accel_bias:
        try:
            thin = thin_window(window, GYRO_SD_MAX_BEARINGS)
            crb = cramer_rao_bound_imu(thin, best.features_n, best.velocity_n, best.gravity_n, best.accel_bias, 0.0,
                                       bias_prior_sigma, gyro_bias=True)
            n_img = len(np.unique(thin.imu.times))
            return np.sqrt(np.maximum(np.diag(crb)[9:12], 0.0)), f"IMU noise counted, {n_img} images"
        except (np.linalg.LinAlgError, ValueError):
            pass
    j_data = jac[:-3]  # without the gyro prior's rows
    i_g = 3 * prob.n_feat + 5 + 3 * accel_bias
    sd = np.sqrt(np.maximum(np.diag(np.linalg.pinv(j_data.T @ j_data))[i_g:i_g + 3], 0.0))
    return sd, "IMU taken as exact: optimistic"


def gyro_bias_unknown(window: SingleWindow) -> bool:
    """True when the window stage did not estimate the gyro bias (``bias_source`` ``gyro=zero``: no static
    segment, or ``--gyro-bias zero``): the closed forms then see the full turn-on bias."""
    source = (window.diagnostics or {}).get("bias_source_1") or ""
    return "gyro=zero" in str(source)


def consistency(prob: MlProblem, result: MlResult) -> dict[str, float]:
    """Whitened residual statistics at the estimate (plain least squares, no Huber): the robust residual scale of
    the fit and the bearing noise scale from successive differences (:func:`residual_scales`, 1 for bearings at
    their sigmas), their ratio, the share of bearings beyond ``HUBER_K`` times the larger of 1 and the fit scale,
    and the inlier RMS ratio with its chi-square p-value (inliers: within ``HUBER_K`` sigmas as stated)."""
    from scipy.stats import chi2

    huber = prob.huber
    prob.huber = None
    q, _ = _rays(prob, result.features_n, result.velocity_n, result.gravity_n, result.accel_bias, result.gyro_bias)
    prob.huber = huber
    n = len(prob.times)
    r2 = _residual(prob, q, result.accel_bias)[:2 * n].reshape(n, 2)
    norms = np.linalg.norm(r2, axis=1)
    inlier = norms <= HUBER_K
    n_in = int(inlier.sum())
    chi_sq = float(norms[inlier] @ norms[inlier])
    dof = max(2 * n_in - prob.n_params, 1)
    fit_scale, noise_scale, n_diff = residual_scales(r2, prob.slot, prob.times, prob.n_params)
    scale = max(fit_scale, 1.0) if np.isfinite(fit_scale) else 1.0
    ratio = fit_scale / noise_scale if n_diff >= MIN_NOISE_DIFFERENCES and noise_scale > 0 else float("nan")
    return {"rms_ratio": float(np.sqrt(chi_sq / dof)), "p_value": float(chi2.sf(chi_sq, dof)), "dof": float(dof),
            "outlier_share": float(np.mean(norms > HUBER_K * scale)) if n else 0.0, "fit_scale": fit_scale,
            "noise_scale": noise_scale, "scale_ratio": ratio, "n_differences": float(n_diff)}


def whitened_residuals(prob: MlProblem, result: MlResult) -> Array:
    """(n, 2) whitened bearing residuals at ``result`` (plain least squares: no Huber weight)."""
    q, _ = _rays(prob, result.features_n, result.velocity_n, result.gravity_n, result.accel_bias, result.gyro_bias)
    n = len(prob.times)
    return _residual(replace(prob, huber=None), q, result.accel_bias)[:2 * n].reshape(n, 2)


def track_statistics(residuals: Array, slot: NDArray[np.int64], n_tracks: int, scale: float,
                     huber: float | None = HUBER_K) -> dict[str, Array]:
    """Per track (slot ``0 .. n_tracks-1``) chi-square of its whitened 2-D bearing residuals ``residuals`` (n, 2) at
    the residual scale ``scale``: ``n`` bearings, ``chi2`` = sum rho(|r / scale|) with the fit's Huber loss
    (``rho(x) = x^2`` up to ``huber`` sigmas, ``2 k x - k^2`` beyond; None: plain squares), so that one gross
    bearing (a tag entering the image) does not condemn a long track that the fit down-weights anyway, while a
    track that many bearings contradict (an identity switch, a moving tag) still fails; ``rho <= x^2`` keeps the
    chi-square tail conservative. ``dof`` = 2 n - 3 (its own position fitted; at least 1), ``ratio`` =
    sqrt(chi2 / dof), ``log_p`` = log of the chi-square tail, and ``flagged``: beyond ``TRACK_SCALE_RATIO`` and a
    tail below ``TRACK_FALSE_ALARM / n_tracks`` (module constants)."""
    from scipy.stats import chi2 as chi2_dist

    sq = np.einsum("ij,ij->i", residuals, residuals) / max(scale, 1e-300) ** 2
    if huber:
        norm = np.sqrt(sq)
        sq = np.where(norm <= huber, sq, 2 * huber * norm - huber * huber)
    n = np.bincount(slot, minlength=n_tracks).astype(float)
    chi2 = np.bincount(slot, weights=sq, minlength=n_tracks)
    dof = np.maximum(2 * n - 3, 1.0)
    ratio = np.sqrt(chi2 / dof)
    log_p = chi2_dist.logsf(chi2, dof)
    flagged = (n > 0) & (ratio > TRACK_SCALE_RATIO) & (log_p < np.log(TRACK_FALSE_ALARM / max(n_tracks, 1)))
    return {"n": n, "chi2": chi2, "dof": dof, "ratio": ratio, "log_p": log_p, "flagged": flagged}


def residual_jump(residuals: Array, min_segment: int = MIN_SEGMENT_IMAGES) -> int | None:
    """Index (into the time-ordered ``residuals`` (n, 2) of one track) where the second segment starts at the most
    likely change of the residuals' mean (least within-segment sum of squares; an identity switch moves the
    residuals by the angle between the two landmarks), both segments at least ``min_segment`` long; None if the
    track is too short."""
    n = len(residuals)
    if n < 2 * min_segment:
        return None
    csum = np.cumsum(residuals, axis=0)
    csq = np.cumsum(np.einsum("ij,ij->i", residuals, residuals))
    i = np.arange(min_segment, n - min_segment + 1)
    left = csq[i - 1] - np.einsum("ij,ij->i", csum[i - 1], csum[i - 1]) / i
    right_sum = csum[-1] - csum[i - 1]
    right = (csq[-1] - csq[i - 1]) - np.einsum("ij,ij->i", right_sum, right_sum) / (n - i)
    return int(i[np.argmin(left + right)])


def scale_spread(velocity: Array, features: Array, covariance: Array, order: list[str],
                 feature_ids: tuple[str, ...]) -> tuple[float, float, Array]:
    """(sd(|V|) / |V|, sd(mean distance) / mean distance, per-feature sd(|F_k|) / |F_k|) from the state covariance
    (first order; rows named by ``order``); NaN where undefined. Features are the located (finite) rows."""
    cov = np.asarray(covariance, float)
    speed = float(np.linalg.norm(velocity))
    rel_v = float(np.sqrt(max(velocity @ cov[:3, :3] @ velocity, 0.0)) / speed ** 2) if speed > 0 else float("nan")
    index = {name: i for i, name in enumerate(order)}
    grad = np.zeros(len(order))
    rel_f = np.full(len(feature_ids), np.nan)
    dists = []
    for k, fid in enumerate(feature_ids):
        f = features[k]
        i = index.get(f"{fid}.x")
        if i is None or not np.all(np.isfinite(f)):
            continue
        d = float(np.linalg.norm(f))
        if d <= 0:
            continue
        u = f / d
        rel_f[k] = float(np.sqrt(max(u @ cov[i:i + 3, i:i + 3] @ u, 0.0))) / d
        grad[i:i + 3] = u
        dists.append(d)
    if not dists:
        return rel_v, float("nan"), rel_f
    grad /= len(dists)
    mean_d = float(np.mean(dists))
    return rel_v, float(np.sqrt(max(grad @ cov @ grad, 0.0))) / mean_d, rel_f


def weak_scale_status(rel_speed: float, rel_distance: float, bound: float = WEAK_SCALE_RELATIVE_SD) -> str | None:
    """``weak_scale: sigma(|V|)/|V| = ...`` when the relative sd of the speed or of the mean feature distance is
    beyond ``bound`` (1 / coop_common.SCALE_SNR_MIN), else None."""
    if not (rel_speed > bound or rel_distance > bound):
        return None
    return (f"weak_scale: sigma(|V|)/|V| = {rel_speed:.2f}, sigma(mean distance)/mean distance = {rel_distance:.2f} "
            f"(bound {bound:.2f} = 1/SCALE_SNR_MIN): the window determines the scale too weakly (Property 1: too "
            "little acceleration for the distance to the features)")


def residual_scales(residuals: Array, slot: NDArray[np.int64], times: Array,
                    n_params: int) -> tuple[float, float, int]:
    """(fit scale, noise scale, number of differences) of whitened 2-D bearing residuals ``residuals`` (n, 2), robust (medians).

    Fit scale: ``sqrt(median |r_j|^2 / (2 ln 2))`` (``|r|^2 / s^2`` is chi-square(2) for isotropic Gaussian
    residuals of scale s, median ``2 ln 2``), times ``sqrt(2n / (2n - p))`` for the ``p`` fitted parameters.
    Noise scale: the same from the successive differences ``r_{j+1} - r_j`` of each feature's residuals in
    time order (variance ``2 s^2`` per axis for white noise): a model error is smooth along a track and
    cancels in the differences, so the noise scale measures the bearing noise alone. NaN when undefined."""
    n = len(residuals)
    sq = np.einsum("ij,ij->i", residuals, residuals)
    ln2 = np.log(2.0)
    fit = float(np.sqrt(np.median(sq) / (2 * ln2) * 2 * n / max(2 * n - n_params, 1))) if n else float("nan")
    order = np.lexsort((times, slot))
    same = slot[order][1:] == slot[order][:-1]
    d = (residuals[order][1:] - residuals[order][:-1])[same]
    noise = float(np.sqrt(np.median(np.einsum("ij,ij->i", d, d)) / (4 * ln2))) if len(d) else float("nan")
    return fit, noise, int(len(d))


def inconsistent_status(stats: dict[str, float]) -> str | None:
    """``inconsistent: ...`` when the residuals are not bearing noise (see the constants), with the numbers."""
    ratio, out = stats["scale_ratio"], stats["outlier_share"]
    beyond = stats["fit_scale"] > SIGMA_RESCALE_MIN  # residuals within the stated sigmas fit, whatever their shape
    if not ((beyond and ratio > INCONSISTENT_SCALE_RATIO) or out > INCONSISTENT_OUTLIER_SHARE):
        return None
    return (f"inconsistent: residual scale {stats['fit_scale']:.2f} x the bearing sigmas, "
            f"{ratio:.1f} x the bearing noise measured from successive differences along the tracks "
            f"({stats['noise_scale']:.2f} x; bound {INCONSISTENT_SCALE_RATIO:g} x), {100 * out:.0f} % of bearings "
            f"beyond {HUBER_K:g} sigma at that scale (bound {100 * INCONSISTENT_OUTLIER_SHARE:.0f} %): the model "
            "does not fit (unmodelled gyro bias, time offset, wrong calibration, mis-associated tracks?)")


def _ml_fit(window: SingleWindow, estimate_accel_bias: bool = True, estimate_gyro_bias: bool | None = None,
              max_iterations: int = 50, bias_prior_sigma: BiasPrior = BIAS_PRIOR_SIGMA,
              huber: float | None = HUBER_K, gyro_bias_prior_sigma: float | None = GYRO_BIAS_PRIOR_SIGMA,
              start_bias_prior_sigma: float | None = START_BIAS_PRIOR_SIGMA, imu_noise: bool = True,
            measure_imu_noise: bool = True) -> Solution:
    """The ``ml`` method: initialize from the |chi| = g closed form (with the bias when it is observable),
    refine by Levenberg-Marquardt, report the state at t_ref with its covariance.

    ``estimate_gyro_bias``: the residual gyro bias (what the window stage's static estimate left) as three more
    unknowns, first order (``C' = Exp(-H b_g) C``, Forster et al. 2017), with a zero-mean prior of
    ``gyro_bias_prior_sigma`` rad/s (None: none); started from the solution without it (the closed forms assume the
    gyro bias known, so their start is off by the bias). The posterior standard deviation says whether the window
    observes it: when the window alone gives a standard deviation at least the prior's on every axis (with the
    IMU noise counted: :func:`_gyro_bias_window_sd`), the status is ``gyro_bias_unobservable: ...`` with the
    numbers (the state is the MAP estimate, ``gyro_bias`` None).

    ``estimate_gyro_bias=None`` (default): on when the window stage did not estimate the gyro bias
    (:func:`gyro_bias_unknown`), then with the prior ``GYRO_TURN_ON_SIGMA`` (the full turn-on bias is unknown).
    ``bias_prior_sigma``: the accelerometer turn-on sigma (m/s^2), made tight along gravity when the window stage
    measured that component (:func:`accel_bias_prior`), or a 3x3 covariance taken as given, or None.
    With bearing sigmas the fit is checked (:func:`consistency`): residuals beyond ``SIGMA_RESCALE_MIN`` times the
    stated sigmas that are bearing noise (as large as the noise from successive differences, no heavy tail) rescale
    the sigmas and the fit is repeated (``extra["bearing_sigma_scale"]``); ``inconsistent: ...`` when they are not
    noise; ``weak_scale: ...`` when the covariance leaves the speed or the mean feature distance uncertain beyond
    ``WEAK_SCALE_RELATIVE_SD`` of itself (``extra["relative_sd_speed"]``, ``["relative_sd_distance"]``).
    The covariance counts the IMU noise ``window.noise`` states (:func:`imu_noise_covariance`; ``imu_noise=False``:
    bearings only, the IMU taken as exact); ``extra["velocity_sd_bearings"]`` / ``["velocity_sd_imu"]`` split
    the velocity standard deviations. ``window.noise`` holds the window stage's in-flight measurement where it
    exceeds the rig's (:func:`with_measured_imu_noise`); ``measure_imu_noise=False`` turns off only the fallback
    for windows without one (the in-solver estimate from ``beta_1``). The per-track statistics for :func:`ml_method`
    are in ``extra["_tracks"]`` (removed by it)."""
    from vifuse_cli.solvers.single_agent import (
        degenerate_status,
        failed,
        implausible_bias_status,
        implausible_state_status,
        observability_status,
        summarize,
    )

    start = time.perf_counter()
    imu_info: dict = {}
    imu_note = ""
    if measure_imu_noise:
        window, imu_info = with_measured_imu_noise(window)
        imu_note = _imu_noise_note(imu_info)
    auto_gyro = ""
    if estimate_gyro_bias is None:
        estimate_gyro_bias = gyro_bias_unknown(window)
        if estimate_gyro_bias:
            gyro_bias_prior_sigma = GYRO_TURN_ON_SIGMA
            auto_gyro = (f"gyro bias estimated (window stage: {window.diagnostics.get('bias_source_1')}), prior "
                         f"{GYRO_TURN_ON_SIGMA} rad/s")
    sys = build_system(window, with_bias=estimate_accel_bias)
    reason = observability_status(window, sys)
    bias_note = ""
    if reason and estimate_accel_bias:
        sys0 = build_system(window, with_bias=False)
        if observability_status(window, sys0) is None:  # solve without the bias, say why
            bias_note, reason, sys, estimate_accel_bias = f"accelerometer bias not estimated ({reason})", None, sys0, False
    if reason:
        if imu_info.get("used"):
            reason += f" ({imu_note})"
        return failed(window, reason, start, imu_noise_measured=imu_info)
    if np.ndim(bias_prior_sigma) == 0:  # a turn-on sigma: tight along gravity when the window stage measured it
        bias_prior_sigma = accel_bias_prior(window, bias_prior_sigma)
    start_prior = cap_bias_prior(bias_prior_sigma, start_bias_prior_sigma)
    lin = solve_linear(sys, window.gravity, constrain_gravity=True, bias_prior_sigma=start_prior)
    if not lin.candidates:
        return failed(window, lin.status, start)
    degenerate = degenerate_status(lin)
    if degenerate:
        return failed(window, degenerate, start)
    prob = make_problem(window, sys.used_features, estimate_accel_bias, False, bias_prior_sigma)
    prob.huber = huber
    results = []
    for cand in lin.candidates:
        ba0 = cand.y[6:9] if estimate_accel_bias else None
        results.append(refine(prob, cand.features, cand.y[0:3], cand.y[3:6], ba0, None, max_iterations))
    results.sort(key=lambda r: r.cost)
    best = results[0]
    iterations = best.iterations
    if estimate_gyro_bias:  # second stage from the converged state without it
        prob = make_problem(window, sys.used_features, estimate_accel_bias, True, bias_prior_sigma)
        prob.huber, prob.gyro_prior_sigma = huber, (gyro_bias_prior_sigma if prob.whitened else None)
        results = [refine(prob, best.features_n, best.velocity_n, best.gravity_n,
                          best.accel_bias if estimate_accel_bias else None, None,
                          max(max_iterations, GYRO_STAGE_MAX_ITERATIONS))] + results
        best = results[0]
        iterations += best.iterations
    stats = consistency(prob, best) if prob.whitened else None
    sigma_scale = 1.0
    if stats is not None and stats["fit_scale"] > SIGMA_RESCALE_MIN and inconsistent_status(stats) is None:
        # the bearings are noisier than their stated sigmas, but noise (white, unbiased): refit at the real scale
        sigma_scale = stats["fit_scale"]
        window = replace(window, sigma_rad=np.asarray(window.sigma_rad, float) * sigma_scale)
        prob = _rescaled(prob, sigma_scale)
        again = refine(prob, best.features_n, best.velocity_n, best.gravity_n,
                       best.accel_bias if estimate_accel_bias else None,
                       best.gyro_bias if estimate_gyro_bias else None, max_iterations)
        iterations += again.iterations
        results = [again] + results
        best = again
        stats = consistency(prob, best)
        stats["stated_sigma_scale"] = sigma_scale
    theta = _theta_from(prob, best.features_n, best.velocity_n, best.accel_bias, best.gyro_bias)
    state = reference_state(window, prob, best.features_n, best.velocity_n, best.gravity_n, best.accel_bias,
                            best.gyro_bias)
    basis = _sphere_basis(best.gravity_n)
    _, jac = residual_and_jacobian(prob, theta, best.gravity_n, basis)
    g_theta = state_jacobian(window, prob, theta, best.gravity_n, basis)
    cov_bearings = _map_covariance(window, prob, theta, best.gravity_n, basis, jac, g_theta)
    cov_imu = np.zeros_like(cov_bearings)
    if prob.whitened and imu_noise:  # the IMU noise of window.noise (rig or measured), propagated through the estimate
        residual_gyro_var = 0.0 if estimate_gyro_bias else GYRO_BIAS_PRIOR_SIGMA ** 2
        cov_imu = imu_noise_covariance(window, prob, theta, best.gravity_n, basis, residual_gyro_var, g_theta)
    cov = cov_bearings + cov_imu
    i = 6
    ba = state[i:i + 3] if estimate_accel_bias else None
    i += 3 * estimate_accel_bias
    bg = state[i:i + 3] if estimate_gyro_bias else None
    i += 3 * estimate_gyro_bias
    feats = np.full((len(window.feature_ids), 3), np.nan)
    feats[sys.used_features] = state[i:].reshape(-1, 3)
    n = len(prob.times)
    status = "ok" if best.converged else (f"not_converged: {best.iterations} iterations (Levenberg-Marquardt, "
                                          f"whitened cost {best.cost:.3e})")
    gyro_note = ""
    if estimate_gyro_bias and status == "ok" and prob.gyro_prior_sigma:
        sd, how = _gyro_bias_window_sd(window, prob, jac, best, estimate_accel_bias, bias_prior_sigma,
                                       len(sys.dropped) == 0)
        gyro_note = (f"gyro bias sd from the window alone {', '.join(f'{x:.1e}' for x in sd)} rad/s ({how}), "
                     f"prior {prob.gyro_prior_sigma:.1e}")
        if sd.min() >= prob.gyro_prior_sigma:
            span = float(np.ptp(window.imu.times)) if len(window.imu.times) else 0.0
            status = (f"gyro_bias_unobservable: sd from the window alone >= {sd.min():.1e} rad/s on every axis "
                      f"({how}), >= the prior {prob.gyro_prior_sigma:.1e} ({span:.1f} s window: the bearings do not "
                      "improve on the static estimate)")
            bg = None
    if stats is not None and status == "ok":
        status = inconsistent_status(stats) or status
    if status == "ok" and estimate_accel_bias:
        status = implausible_bias_status(ba) or status
    if status == "ok":
        status = implausible_state_status(state[0:3], feats) or status
    order = ["vx", "vy", "vz", "gx", "gy", "gz"] + (["bax", "bay", "baz"] if estimate_accel_bias else []) \
        + (["bgx", "bgy", "bgz"] if estimate_gyro_bias else []) \
        + [f"{window.feature_ids[k]}.{a}" for k in sys.used_features for a in "xyz"]
    rel_v, rel_d, rel_f = float("nan"), float("nan"), np.full(len(window.feature_ids), np.nan)
    if prob.whitened:  # a covariance in rad^2 units only with bearing sigmas (exact bearings: unit weights)
        rel_v, rel_d, rel_f = scale_spread(state[0:3], feats, cov, order, window.feature_ids)
        if status == "ok":
            status = weak_scale_status(rel_v, rel_d) or status
    scale_note = (f"bearing sigmas x {sigma_scale:.2f} (the residual scale; noise from successive differences "
                  f"{stats['noise_scale'] * sigma_scale:.2f} x the stated sigmas: white, so the stated sigmas are "
                  "too small, not the model wrong)") if sigma_scale != 1.0 and stats is not None else ""
    sol = Solution(status=status,
                   velocity=state[0:3], gravity=state[3:6], features=feats, accel_bias=ba, gyro_bias=bg,
                   candidate_costs=[r.cost for r in results],
                   residual_rms_rad=float(np.sqrt(best.cost / (2 * n)) * np.median(1.0 / prob.inv_sigma)),
                   covariance=cov, condition_number=float(np.linalg.cond(best.hessian)))
    tracks = None
    if stats is not None:  # per-track chi-square at the window's robust residual scale (ml_method rejects)
        scale = max(stats["fit_scale"], 1.0) if np.isfinite(stats["fit_scale"]) else 1.0
        r2 = whitened_residuals(prob, best)
        tracks = track_statistics(r2, prob.slot, prob.n_feat, scale, prob.huber)
        tracks.update(feature=np.asarray(sys.used_features), residuals=r2 / scale, slot=prob.slot, times=prob.times,
                      stated_factor=(scale * sigma_scale) ** 2)
    sol.extra.update(covariance_order=order, iterations=iterations, n_images=sys.n_images,
                     n_features_used=len(sys.used_features), dropped_features=list(sys.dropped),
                     exact_bias_jacobians=sys.exact_bias_jacobians, whitened_cost=best.cost, consistency=stats,
                     bearing_sigma_scale=sigma_scale, relative_sd_speed=rel_v, relative_sd_distance=rel_d,
                     velocity_sd_bearings=np.sqrt(np.diag(cov_bearings[:3, :3])).tolist(),
                     velocity_sd_imu=np.sqrt(np.clip(np.diag(cov_imu[:3, :3]), 0.0, None)).tolist(),
                     relative_sd_features=rel_f, _tracks=tracks,
                     imu_noise_measured=imu_info,
                     note="; ".join(x for x in (lin.note, bias_note, auto_gyro, gyro_note, scale_note, imu_note)
                                     if x))
    summarize(sol)
    sol.extra["runtime_us"] = (time.perf_counter() - start) * 1e6
    return sol


# --------------------------------------------------------------------------- bound with the IMU noise counted


def preintegration_error_covariance(times: Array, rot: Array, accel_n: Array, noise, gyro_bias_var: float,
                                    substeps_per_s: float = ERROR_SUBSTEPS_PER_S) -> Array:
    """Joint covariance of the preintegration errors ``[phi, dvel, dbeta]`` (9 each, first order) at ``times``
    (sorted, relative to tA, the first >= 0), from the IMU noise: white gyro and accelerometer noise (densities),
    both bias random walks, and a constant gyro-bias error of variance ``gyro_bias_var`` per axis (what the static
    estimate leaves). ``rot`` (n, 3, 3) = C and ``accel_n`` (n, 3) = C f at ``times`` (held over each interval).

    Linear Gauss-Markov chain on ``e = [phi, dvel, dbeta, db_g, db_a]`` with ``C_meas = Exp(phi) C``::

        phi' = C db_g + n_g,   dvel' = -[a]x phi + C db_a + n_a,   dbeta' = dvel,   db_g' = w_g,   db_a' = w_a

    discretized by Euler substeps at ``substeps_per_s`` and propagated interval by interval in closed form
    (:func:`vifuse_cli.imu.preintegration.error_propagation`). Returns (9n, 9n).
    """
    return _error_propagation(times, rot, accel_n, noise, gyro_bias_var, substeps_per_s).covariance()


def _error_propagation(times: Array, rot: Array, accel_n: Array, noise, gyro_bias_var: float,
                       substeps_per_s: float = ERROR_SUBSTEPS_PER_S) -> ErrorPropagation:
    return error_propagation(times, rot, accel_n, noise.gyro_noise_density, noise.accel_noise_density,
                             noise.gyro_random_walk, noise.accel_random_walk, gyro_bias_var, substeps_per_s)


def imu_error_model(window: SingleWindow, prob: MlProblem, theta: Array, chi0: Array, basis: Array,
                    gyro_bias_var: float, n_rows: int) -> tuple[Array, Array, Array, Array]:
    """Linear model of the preintegration errors at a state ``theta`` (N unknowns of ``prob``):
    ``(sigma_p, j_p, g_theta, g_p)`` with ``sigma_p`` the full covariance (:func:`imu_error_linearization`)."""
    prop, j_p, g_theta, g_p = imu_error_linearization(window, prob, theta, chi0, basis, gyro_bias_var, n_rows)
    return prop.covariance(), j_p, g_theta, g_p


def imu_error_linearization(window: SingleWindow, prob: MlProblem, theta: Array, chi0: Array, basis: Array,
                            gyro_bias_var: float, n_rows: int, g_theta: Array | None = None
                            ) -> tuple[ErrorPropagation, Array, Array, Array]:
    """Linear model of the preintegration errors at a state ``theta`` (N unknowns of ``prob``):
    ``(propagation, j_p, g_theta, g_p)``. ``p`` stacks ``[phi, dvel, dbeta]`` (9 each) at the image times and at
    t_ref (sorted, duplicates merged), Gaussian with the covariance of ``propagation`` (the chain of
    :func:`preintegration_error_covariance` from ``window.noise`` and ``gyro_bias_var``: ``propagation.covariance()``
    or ``.weighted(W)``); ``j_p`` (rows of ``residual_and_jacobian``, prior rows zero) and ``g_p`` are the
    derivatives of the whitened residuals and of the state at t_ref (:func:`reference_state`) with respect to ``p``,
    ``g_theta`` that of the state with respect to ``theta`` (:func:`state_jacobian`, or as given). ``n_rows``: the
    rows of ``residual_and_jacobian`` (bearings first, then the prior rows)."""
    n_b = len(prob.times)
    # the grid: the image times and t_ref, sorted, without duplicates (t_ref may be an image time)
    img_t, img_first, inverse = np.unique(prob.times, return_index=True, return_inverse=True)  # times may be unsorted
    t_ref = float(window.reference.times[0])
    grid = np.unique(np.concatenate([img_t, [t_ref]]))
    img_pos = np.searchsorted(grid, img_t)
    ref_pos = int(np.searchsorted(grid, t_ref))
    rot_grid = np.empty((len(grid), 3, 3))
    vel_grid = np.empty((len(grid), 3))
    rot_grid[ref_pos], vel_grid[ref_pos] = window.reference.rot_1[0], window.reference.vel_1[0]
    rot_grid[img_pos] = prob.rot[img_first]
    imu_t, imu_first = np.unique(np.asarray(window.imu.times, float), return_index=True)
    vel_grid[img_pos] = window.imu.vel_1[imu_first[np.searchsorted(imu_t, img_t)]]
    # specific force in N by differentiating the preintegrated velocity on the grid (smooth flight)
    acc = np.gradient(vel_grid, grid, axis=0, edge_order=1) if len(grid) > 1 else np.zeros((1, 3))
    prop = _error_propagation(grid, rot_grid, acc, window.noise, gyro_bias_var)
    # J_p: bearing residuals against phi (left rotation error) and dbeta at their image (central differences)
    eps = 1e-7
    n_p = 9 * len(grid)
    j_p = np.zeros((n_rows, n_p))
    feats, vel, chi, ba_, bg = _unpack(prob, theta, chi0, basis)
    for c in range(6):
        cols = 9 * img_pos[inverse] + (c if c < 3 else 3 + c)  # phi: 0..2, dbeta: 6..8
        outs = []
        for sgn in (1.0, -1.0):
            d = np.zeros(3)
            d[c % 3] = sgn * eps
            if c < 3:
                pr = replace(prob, rot=so3_exp(d) @ prob.rot)
            else:
                pr = replace(prob, beta=prob.beta + d)
            outs.append(_residual(pr, _rays(pr, feats, vel, chi, ba_, bg)[0], ba_)[:2 * n_b])
        deriv = ((outs[0] - outs[1]) / (2 * eps)).reshape(n_b, 2)
        j_p[2 * np.arange(n_b), cols] = deriv[:, 0]
        j_p[2 * np.arange(n_b) + 1, cols] = deriv[:, 1]
    # G_theta and G_p (reference block) by central differences of the state at t_ref
    if g_theta is None:
        g_theta = state_jacobian(window, prob, theta, chi0, basis)
    g_p = np.zeros((g_theta.shape[0], n_p))
    ref0 = window.reference
    for c in range(9):
        outs = []
        for sgn in (1.0, -1.0):
            d = np.zeros(3)
            d[c % 3] = sgn * eps
            if c < 3:
                ref = replace(ref0, rot_1=so3_exp(d)[None] @ ref0.rot_1)
            elif c < 6:
                ref = replace(ref0, vel_1=ref0.vel_1 + d)
            else:
                ref = replace(ref0, beta_1=ref0.beta_1 + d)
            outs.append(reference_state(replace(window, reference=ref), prob, feats, vel, chi, ba_, bg))
        g_p[:, 9 * ref_pos + c] = (outs[0] - outs[1]) / (2 * eps)
    return prop, j_p, g_theta, g_p


def imu_noise_covariance(window: SingleWindow, prob: MlProblem, theta: Array, chi0: Array, basis: Array,
                         gyro_bias_var: float, g_theta: Array | None = None) -> Array:
    """What the IMU noise adds to the covariance of ``ml``'s state at t_ref (same rows as :func:`_map_covariance`).

    ``ml`` weights the bearings only, so to first order its error is ``ds = G_theta dtheta + G_p p`` with
    ``dtheta = -A (J_p p + n)``, ``A = (J^T J)^-1 J^T`` (its Gauss-Newton step, prior rows included): the bearing
    part ``G_theta (J^T J)^-1 G_theta^T`` is :func:`_map_covariance`, the IMU part (returned) is
    ``M sigma_p M^T`` with ``M = G_p - G_theta A J_p`` (:func:`imu_error_model`: white noise and random walks
    from ``window.noise``, the residual gyro bias of variance ``gyro_bias_var``; ``g_theta``: :func:`state_jacobian`
    at ``theta`` when the caller has it). Unweighted by the Huber loss
    (inliers). Without it the covariance takes the IMU as exact: measured on real-IMU flights, normalized velocity
    errors of 3.4-7 (chi2_3 median 2.37) at the stated densities."""
    flat = replace(prob, huber=None)
    _, jac = residual_and_jacobian(flat, theta, chi0, basis)
    prop, j_p, g_theta, g_p = imu_error_linearization(window, flat, theta, chi0, basis, gyro_bias_var, jac.shape[0],
                                                      g_theta)
    a = np.linalg.pinv(jac.T @ jac) @ jac.T
    m = g_p - g_theta @ (a @ j_p)
    return prop.weighted(m)  # M Sigma_p M^T by the chain's recursion (Sigma_p never formed)


def cramer_rao_bound_imu(window: SingleWindow, features_n: Array, velocity_n: Array, gravity_n: Array,
                         accel_bias_n: Array | None = None, gyro_bias_var: float = 0.0,
                         bias_prior_sigma: BiasPrior = None, gyro_bias: bool = False) -> Array:
    """Hybrid Cramer-Rao bound of the state at t_ref [V, chi, b_a, F_k] counting the IMU noise.

    The bearings are ``r = J_theta theta + J_p p + n`` (whitened, linearized at the truth ``theta``: the window-start
    unknowns, accelerometer bias unknown) where ``p`` are the preintegration errors at the image times and at
    t_ref, Gaussian with the covariance of :func:`preintegration_error_covariance` (white noise, random walks,
    the residual gyro bias), and the state at t_ref is ``s = G_theta theta + G_p p`` (the reference
    preintegration is noisy too; signs as in the observation ``-r(theta_0)``). The bound is the covariance of
    the best linear unbiased estimator of ``s`` (unbiased for every theta; p random):
    ``L = G_p K + (G_theta - G_p K J_theta) A``, with
    ``A = (J^T S^-1 J)^-1 J^T S^-1``, ``S = J_p Sigma_p J_p^T + I``, ``K = Sigma_p J_p^T S^-1``; for this linear
    Gaussian model it is the hybrid CRB. ``bias_prior_sigma`` adds the prior's rows, as ``ml`` has them.
    ``gyro_bias``: the constant gyro bias is an unknown too (state [V, chi, b_a, b_g, F_k]); pass
    ``gyro_bias_var = 0`` then (its random part is the parameter).
    """

    used = np.arange(len(window.feature_ids))
    prob = make_problem(window, used, True, gyro_bias, bias_prior_sigma)
    prob.huber = None
    chi0 = window.gravity * gravity_n / np.linalg.norm(gravity_n)
    basis = _sphere_basis(chi0)
    ba = np.zeros(3) if accel_bias_n is None else np.asarray(accel_bias_n, float)
    theta = _theta_from(prob, np.asarray(features_n, float), np.asarray(velocity_n, float), ba, np.zeros(3))
    _, j_theta = residual_and_jacobian(prob, theta, chi0, basis)
    sigma_p, j_p, g_theta, g_p = imu_error_model(window, prob, theta, chi0, basis, gyro_bias_var,
                                                 j_theta.shape[0])
    s_e = j_p @ sigma_p @ j_p.T + np.eye(j_p.shape[0])
    from scipy.linalg import cho_factor, cho_solve

    fac = cho_factor(s_e)
    sinv_j = cho_solve(fac, j_theta)
    a = np.linalg.solve(j_theta.T @ sinv_j, sinv_j.T)
    sigma_pe = sigma_p @ j_p.T
    k_gain = cho_solve(fac, sigma_pe.T).T
    m = (g_theta - g_p @ k_gain @ j_theta) @ a + g_p @ k_gain
    cross = m @ sigma_pe.T @ g_p.T
    return m @ s_e @ m.T - cross - cross.T + g_p @ sigma_p @ g_p.T


def _select_bearings(window: SingleWindow, keep: NDArray[np.bool_]) -> SingleWindow:
    """The window with the bearings where ``keep`` only (feature ids unchanged: a feature without bearings is not
    located, a NaN row)."""
    imu = window.imu

    def sub(x):
        return None if x is None else np.asarray(x)[keep]

    pre = replace(imu, times=sub(imu.times), rot_1=sub(imu.rot_1), vel_1=sub(imu.vel_1), beta_1=sub(imu.beta_1),
                  rot_2=sub(imu.rot_2), vel_2=sub(imu.vel_2), beta_2=sub(imu.beta_2), rot_int_1=sub(imu.rot_int_1),
                  rot_dint_1=sub(imu.rot_dint_1))
    return replace(window, imu=pre, bearings=np.asarray(window.bearings)[keep],
                   sigma_rad=np.asarray(window.sigma_rad)[keep], feature_index=np.asarray(window.feature_index)[keep])


def _track_passes(sol: Solution, feature: int) -> bool:
    """True when ``sol`` is solved and the track of window feature ``feature`` is not flagged in it."""
    tracks = sol.extra.get("_tracks")
    if sol.velocity is None:
        return False
    if tracks is None:
        return True
    rows = np.flatnonzero(tracks["feature"] == feature)
    return len(rows) == 0 or not bool(tracks["flagged"][rows[0]])


def _misfit(sol: Solution) -> float:
    """Chi-square per degree of freedom of all tracks at the stated bearing sigmas (inf when unsolved): the
    criterion by which one track's removal is chosen over another's (the removal that explains most misfit)."""
    tracks = sol.extra.get("_tracks")
    if sol.velocity is None or tracks is None:
        return float("inf")
    return float(tracks["chi2"].sum() * tracks["stated_factor"] / max(tracks["dof"][tracks["n"] > 0].sum(), 1.0))


def _split_keep(window: SingleWindow, keep: NDArray[np.bool_], tracks: dict, j: int
                ) -> tuple[NDArray[np.bool_], str, int] | None:
    """(bearings kept, what was done, bearings removed) keeping the longer segment of track slot ``j`` at its
    residual jump (:func:`residual_jump`; ties: the later segment, nearer t_ref); ``keep``: the bearings of
    ``window`` in the fit that ``tracks`` describes. None when the track is too short to split."""
    k = int(tracks["feature"][j])
    in_slot = np.flatnonzero(tracks["slot"] == j)
    order = in_slot[np.argsort(tracks["times"][in_slot], kind="stable")]
    cut = residual_jump(tracks["residuals"][order])
    if cut is None:
        return None
    t_cut = 0.5 * (tracks["times"][order[cut - 1]] + tracks["times"][order[cut]])
    rows = np.flatnonzero(keep & (np.asarray(window.feature_index) == k))
    later = np.asarray(window.imu.times)[rows] > t_cut
    keep_later = later.sum() >= (~later).sum()
    out = keep.copy()
    out[rows[~later if keep_later else later]] = False
    n_kept = int(later.sum() if keep_later else (~later).sum())
    return (out, f"split at {t_cut:.2f} s (residual jump), kept the {n_kept} bearings "
                 f"{'after' if keep_later else 'before'}", len(rows) - n_kept)


def _consistent(sol: Solution) -> bool:
    tracks = sol.extra.get("_tracks")
    return sol.status == "ok" and tracks is not None and not tracks["flagged"].any()


def ml_method(window: SingleWindow, **kwargs) -> Solution:
    """The ``ml`` method (:func:`_ml_fit`: closed-form start, Levenberg-Marquardt, covariance, statuses) with
    per-track outlier rejection on noisy bearings (module constants ``TRACK_*``, ``MIN_TRACK_IMAGES``): tracks of
    fewer than ``MIN_TRACK_IMAGES`` images are left out; while a track fails the chi-square test of
    :func:`track_statistics` and more than one feature is left, the window is solved without each of the
    ``MAX_REMOVAL_CANDIDATES`` least probable tracks, the removal leaving the least misfit (:func:`_misfit`) is
    taken -- or, when that track splits at its residual jump into a longer segment that then fits, the split
    (an identity switch) -- and the window solved again; tracks dropped on the way are re-admitted one by one
    when the window still fits with them (a greedy removal can take a good track first). Cost: one fit per
    candidate and step; a clean window has one fit, as before. ``extra["rejected_tracks"]`` lists
    what was done (feature id, chi2/dof, bearings, action), ``extra["outliers"]`` counts the bearings removed
    (``n_outliers``); a rejected feature is a NaN row. A track still inconsistent at the end gives
    ``inconsistent: track ...``; so does a window whose consistent part cannot be solved on its own. In an ``ok``
    window a feature whose distance has a relative sd beyond ``WEAK_SCALE_RELATIVE_SD`` is not reported
    (``extra["unlocated_features"]``). Keywords as :func:`_ml_fit`."""
    start = time.perf_counter()
    sigma = np.asarray(window.sigma_rad, float)
    index = np.asarray(window.feature_index)
    rejected: list[dict] = []
    keep = np.ones(len(index), dtype=bool)
    if len(sigma) and np.any(sigma > 0):  # tracks whose static-landmark model cannot be checked
        counts = np.bincount(index, minlength=len(window.feature_ids))
        short = counts[index] < MIN_TRACK_IMAGES
        for k in np.flatnonzero((counts > 0) & (counts < MIN_TRACK_IMAGES)):
            rejected.append({"feature": window.feature_ids[k], "bearings": int(counts[k]),
                             "action": f"dropped (fewer than {MIN_TRACK_IMAGES} images: not checkable)",
                             "removed": int(counts[k])})
        keep = ~short
    sol = _ml_fit(_select_bearings(window, keep) if not keep.all() else window, **kwargs)
    stop = ""
    dropped: list[int] = []
    for _ in range(len(window.feature_ids)):
        tracks = sol.extra.get("_tracks")
        if tracks is None or not tracks["flagged"].any():
            break
        if int(np.count_nonzero(tracks["n"] > 0)) <= 1:
            stop = "the last feature"
            break
        # which track to remove: the one whose removal leaves the least misfit, tried for the MAX_REMOVAL_CANDIDATES
        # least probable tracks (a fit pulled by a bad track flags good ones, and need not flag the bad one first;
        # a good track removed on the way is re-admitted below)
        best: tuple[float, int, Solution, NDArray[np.bool_]] | None = None
        present = np.flatnonzero(tracks["n"] > 0)
        for j in present[np.argsort(tracks["log_p"][present], kind="stable")][:MAX_REMOVAL_CANDIDATES]:
            keep_j = keep & (index != int(tracks["feature"][j]))
            trial = _ml_fit(_select_bearings(window, keep_j), **kwargs)
            score = _misfit(trial)
            if np.isfinite(score) and (best is None or score < best[0]):
                best = (score, int(j), trial, keep_j)
        if best is None:
            stop = "no track can be removed (the rest cannot be solved alone)"
            break
        _, j, trial, keep_j = best
        k = int(tracks["feature"][j])
        record = {"feature": window.feature_ids[k], "bearings": int(tracks["n"][j]),
                  "chi2_per_dof": float(tracks["ratio"][j] ** 2), "dof": float(tracks["dof"][j])}
        action = "dropped"
        split = _split_keep(window, keep, tracks, j)
        if split is not None:  # an identity switch: the longer segment kept when the fit is then consistent
            trial_split = _ml_fit(_select_bearings(window, split[0]), **kwargs)
            if _consistent(trial_split):
                trial, keep_j, action = trial_split, split[0], split[1]
        if action == "dropped":
            dropped.append(k)
        rejected.append({**record, "action": action, "removed": int((keep & ~keep_j).sum())})
        sol, keep = trial, keep_j
    if dropped and _consistent(sol):  # greedy removals: a track dropped early is re-admitted when it now fits
        for k in dropped:
            keep_k = keep | (index == k)
            trial = _ml_fit(_select_bearings(window, keep_k), **kwargs)
            if _consistent(trial):
                sol, keep = trial, keep_k
                rejected = [r for r in rejected if r["feature"] != window.feature_ids[k]]
    removed = int((~keep).sum())
    tracks = sol.extra.pop("_tracks", None)
    if tracks is not None and tracks["flagged"].any() and (sol.status == "ok" or sol.status.startswith(
            "not_converged")):
        bad = np.flatnonzero(tracks["flagged"])
        detail = ", ".join(f"{window.feature_ids[int(tracks['feature'][j])]} chi2/dof {tracks['ratio'][j] ** 2:.3g} "
                           f"({int(tracks['n'][j])} bearings)" for j in bad)
        sol.status = (f"inconsistent: track {detail} beyond {TRACK_SCALE_RATIO:g}^2 x the residual scale and a "
                      f"chi-square tail < {TRACK_FALSE_ALARM:g}/{len(tracks['n'])} ({stop or 'not removable'}; "
                      f"{len(rejected)} track(s) rejected before): no static landmark explains it")
    if sol.status == "ok" and sol.features is not None:
        rel_f = np.asarray(sol.extra.get("relative_sd_features", []), float)
        weak = np.flatnonzero(rel_f > WEAK_SCALE_RELATIVE_SD)
        if len(weak):
            sol.features = sol.features.copy()
            sol.features[weak] = np.nan
            sol.extra["unlocated_features"] = [window.feature_ids[k] for k in weak]
            if "distances" in sol.extra:
                sol.extra["distances"] = np.linalg.norm(sol.features, axis=1)
    if rejected:
        note = "rejected tracks: " + "; ".join(
            f"{r['feature']} ({r['bearings']} bearings"
            + (f", chi2/dof {r['chi2_per_dof']:.3g}" if "chi2_per_dof" in r else "") + f"): {r['action']}"
            for r in rejected)
        sol.extra["note"] = "; ".join(x for x in (sol.extra.get("note", ""), note) if x)
    sol.extra["rejected_tracks"] = rejected
    sol.extra["outliers"] = removed if len(sigma) and np.any(sigma > 0) else None
    sol.extra["runtime_us"] = (time.perf_counter() - start) * 1e6
    return sol
