"""Single-agent closed-form solutions (A. Martinelli, "Vision and IMU Data Fusion: Closed-Form
Solutions for Attitude, Speed, Absolute Scale and Bias Determination", IEEE T-RO 28(1), 2012).

Pure functions, no I/O. Conventions (DESIGN.md, solvers/problem.py): ``N`` is the body frame at the
window start ``tA``; for a bearing ``b_j`` (unit, in B) to feature ``k`` at time ``t_j`` (relative to tA)
with ``mu_j = C(t_j) b_j`` (the paper's ``M^T`` times the bearing, eq. 22)::

    lambda_j mu_j = F_k - V_A t_j - chi_A t_j^2 / 2 - beta(t_j) - C(t_j) c  (+ G(t_j) b_a)      (eq. 22/27)

Unknowns: feature positions ``F_k`` in N, velocity ``V_A``, gravity ``chi_A`` (``|chi_A| = g``) and,
optionally, the accelerometer bias ``b_a`` (property 13, eqs. 27-28: a constant bias adds
``-integral integral C b_a`` to the measured double integral, so ``beta_true = beta_meas - G b_a`` with
``G(t) = integral_0^t integral_0^s C(r) dr ds``).

The depths ``lambda_j`` are eliminated by projecting each equation on the plane orthogonal to
``mu_j`` (``P_j = I - mu_j mu_j^T``, rank 2: two equations per bearing, equivalent to the paper's
appendix-C system with the lambdas as unknowns). With ``y = [V_A, chi_A (, b_a)]`` and the known term
``r_j = beta_j + C_j c`` the system is ``P_j (F_k + D_j y) = P_j r_j`` with
``D_j = [-t_j I, -t_j^2/2 I (, G_j)]``. The features are eliminated by their 3x3 normal blocks (a
Schur complement), leaving an m x m system in ``y`` (m = 6 or 9): ``N y = n`` with cost
``y^T N y - 2 n^T y + c0``.

- closed form: ``y = N^+ n`` (the paper's pseudo-inverse, eq. 23) when the rank is full. Minimal
  cases (Theorem 1): one feature seen in 4 images (8 equations, 9 unknowns) and two or more features
  in 3 images (rank 11 of 12) leave a one-dimensional null space ``y = y_p + gamma n_0``; ``|chi| = g``
  is then a quadratic in ``gamma`` (eq. 24) with two solutions, both reported.
- constrained: ``|chi| = g`` enforced exactly. Eliminating V (and b_a) leaves
  ``min chi^T M chi - 2 m^T chi  s.t. |chi| = g``; with ``M = U diag(sigma) U^T``, ``e = U^T m`` the
  global minimizer is ``chi = U e / (sigma - lambda*)`` with ``lambda*`` the unique root below
  ``sigma_min`` of the secular equation ``sum e_i^2 / (sigma_i - lambda)^2 = g^2`` (Gander, Golub,
  von Matt 1989; equivalently the smallest real eigenvalue of
  ``[[0, I], [-(D^2 - d d^T / g^2), 2 D]]``, :func:`sphere_lagrange_eigen`). The "hard case"
  (``e_min = 0``, which is what the minimal cases give) has two global minimizers, both reported.
- depth weighting: the projected residual is in metres and grows with lambda, so the unweighted
  solution shrinks the scale (DESIGN.md, "Pitfalls"); ``reweight`` passes re-solve with weights
  ``1 / (sigma_j lambda_j)^2`` from the previous depths, making each residual an angle, times a Huber
  (3 sigma) IRLS weight on the previous bearing angles. ``reweight=0`` is the paper's plain system.

Two computations of the same estimator: the fast path (:func:`normal_equations`: every block of the normal
equations is a time moment ``sum_j w_j t_j^p (term)_j`` of per-bearing terms, one Cholesky factorization of the
equilibrated (3K + m) matrix per pass, ``|chi| = g`` from the trailing 3x3 block of that factor and a few
Newton steps on its eigen-decomposition) and the QR/SVD path (:func:`reduce_system`), used for the minimal
cases and whenever the normal equations are too ill-conditioned (``FAST_RCOND``). The batched solve path uses a
third computation of the closed form and ``|chi| = g`` (no bias), the lean core (:func:`lean_solve`): many windows'
bearings in one padded per-feature layout, the 3x3 feature blocks eliminated by their cofactor inverses, the
6x6 (V, chi) systems / 3x3 secular equations of all windows at once (``LEAN_RCOND`` gates it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

from vifuse_cli.solvers.problem import Preintegrated, SingleWindow

Array = NDArray[np.float64]
# the accelerometer-bias prior: a standard deviation (m/s^2, every axis) or a 3x3 covariance in B; None: none
BiasPrior = float | Array | None


def bias_prior_sqrt_information(prior: BiasPrior) -> Array | None:
    """``L`` (3, 3) with ``L^T L`` the prior's information (``I / sigma^2`` or the covariance's inverse), so the
    prior's residual rows are ``L b_a``; None for no prior (None, or a sigma <= 0)."""
    if prior is None:
        return None
    p = np.asarray(prior, dtype=float)
    if p.ndim == 0:
        return np.eye(3) / float(p) if float(p) > 0 else None
    if p.shape != (3, 3):
        raise ValueError(f"accelerometer-bias prior: a sigma or a 3x3 covariance, got shape {p.shape}")
    values, vectors = np.linalg.eigh(0.5 * (p + p.T))
    if values.min() <= 0:
        raise ValueError(f"accelerometer-bias prior covariance not positive definite (eigenvalues {values})")
    return vectors.T / np.sqrt(values)[:, None]


def cap_bias_prior(prior: BiasPrior, sigma_max: float | None) -> BiasPrior:
    """The prior with no standard deviation above ``sigma_max`` (a sigma: the smaller; a covariance: its
    eigenvalues clipped at ``sigma_max^2``); ``prior`` itself when either is None."""
    if prior is None or sigma_max is None:
        return prior
    p = np.asarray(prior, dtype=float)
    if p.ndim == 0:
        return min(float(p), float(sigma_max))
    values, vectors = np.linalg.eigh(0.5 * (p + p.T))
    return (vectors * np.minimum(values, float(sigma_max) ** 2)) @ vectors.T

HUBER_K = 3.0  # robust (Huber) threshold in sigmas for the reweighted passes
SV_NULL_TOL = 1e-9  # singular-value ratio (column-scaled factor) treated as a structural null direction
NULL_TOL = 1e-12  # relative eigenvalue gap treated as a repeated smallest eigenvalue (sphere problem)


# --------------------------------------------------------------------------- bias Jacobians


def rotation_integrals(times: Array, rotations: Array) -> tuple[Array, Array]:
    """``H(t) = integral_0^t C`` and ``G(t) = integral_0^t H`` at ``times`` from C at those times only.

    Approximate (the exact terms need the IMU samples: ``Preintegrated.rot_int_1/rot_dint_1``):
    ``C(0) = I`` is prepended when the first time is after 0, H by the trapezoid rule, G by the
    trapezoid rule with its end correction ``dt^2 (C_i - C_{i+1}) / 12`` (H' = C is known).
    """
    t = np.asarray(times, float)
    order = np.argsort(t, kind="stable")
    ts, cs = t[order], np.asarray(rotations, float)[order]
    uniq, first, inverse = np.unique(ts, return_index=True, return_inverse=True)
    cu = cs[first]
    if uniq[0] > 0:
        uniq = np.concatenate([[0.0], uniq])
        cu = np.concatenate([np.eye(3)[None], cu])
        inverse = inverse + 1
    dt = np.diff(uniq)[:, None, None]
    h = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(0.5 * dt * (cu[1:] + cu[:-1]), axis=0)])
    g_steps = 0.5 * dt * (h[1:] + h[:-1]) + dt * dt / 12.0 * (cu[:-1] - cu[1:])
    g = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(g_steps, axis=0)])
    out_h, out_g = np.empty((len(t), 3, 3)), np.empty((len(t), 3, 3))
    out_h[order], out_g[order] = h[inverse], g[inverse]
    return out_h, out_g


def bias_jacobians(window: SingleWindow) -> tuple[Array, Array, Array, Array, bool]:
    """(H, G) at the bearing times and at ``t_ref``, and whether they are exact (from the preintegrator)."""
    imu, ref = window.imu, window.reference
    if imu.rot_int_1 is not None and imu.rot_dint_1 is not None and ref.rot_int_1 is not None \
            and ref.rot_dint_1 is not None:
        return imu.rot_int_1, imu.rot_dint_1, ref.rot_int_1[0], ref.rot_dint_1[0], True
    times = np.concatenate([imu.times, ref.times[:1]])
    rots = np.concatenate([imu.rot_1, ref.rot_1[:1]])
    h, g = rotation_integrals(times, rots)
    return h[:-1], g[:-1], h[-1], g[-1], False


# --------------------------------------------------------------------------- the linear system


@dataclass
class SingleSystem:
    """The lambda-free linear system of one window (see the module docstring)."""

    times: Array  # (n,)
    mu: Array  # (n, 3) bearings rotated into N
    known: Array  # (n, 3) r_j = beta_j + C_j c
    design: Array  # (n, 3, m) D_j
    feature_slot: NDArray[np.int64]  # (n,) 0..K'-1 into used_features
    used_features: NDArray[np.int64]  # (K',) indices into window.feature_ids
    n_features: int
    sigma: Array  # (n,)
    with_bias: bool
    exact_bias_jacobians: bool = True
    g_ref: Array | None = None  # (3, 3) G at t_ref
    h_ref: Array | None = None  # (3, 3) H at t_ref
    n_images: int = 0
    dropped: list[int] = field(default_factory=list)  # features without two distinct bearings
    max_spread2: float = 0.0  # largest squared sine of the angle between a bearing and its feature's first one
    _blocks: object = field(default=None, repr=False)  # cached per-window terms of the fast path

    def __post_init__(self) -> None:
        self.sigma_safe = np.where(self.sigma > 0, self.sigma, 1.0)  # 1 for exact bearings (unweighted)
        self.any_noise = bool(np.any(self.sigma > 0))
        self.time_design = np.column_stack([self.times, 0.5 * self.times * self.times])  # [t, t^2/2] (n, 2)

    @property
    def m(self) -> int:
        return self.design.shape[2]


def build_system(window: SingleWindow, with_bias: bool = False) -> SingleSystem:
    """Rotate the bearings into N and form ``D_j`` and ``r_j`` (eq. 22, or eq. 27 with the bias)."""
    imu = window.imu
    t = np.asarray(imu.times, float)
    rot = np.asarray(imu.rot_1, float)
    n = len(t)
    b = np.asarray(window.bearings, float)
    mu = (rot * b[:, None, :]).sum(axis=2)
    mu /= np.sqrt((mu * mu).sum(axis=1))[:, None]
    known = np.asarray(imu.beta_1, float) + (rot.reshape(3 * n, 3) @ np.asarray(window.camera_centre, float)
                                             ).reshape(n, 3)
    m = 9 if with_bias else 6
    design = np.zeros((n, 3, m))
    diag = np.arange(3)
    design[:, diag, diag] = -t[:, None]
    design[:, diag, diag + 3] = -0.5 * (t * t)[:, None]
    exact, g_ref, h_ref = True, None, None
    if with_bias:
        _, g, h_ref, g_ref, exact = bias_jacobians(window)
        design[:, :, 6:9] = g
    index = np.asarray(window.feature_index, dtype=np.int64)
    k_all = len(window.feature_ids)
    # a feature needs two non-parallel rays to be located at all (vectorized: cross with its first ray)
    first = np.full(k_all, -1, dtype=np.int64)
    first[index[::-1]] = np.arange(n)[::-1]
    a, c = mu, mu[first[index]]
    cross2 = ((a[:, 1] * c[:, 2] - a[:, 2] * c[:, 1]) ** 2 + (a[:, 2] * c[:, 0] - a[:, 0] * c[:, 2]) ** 2
              + (a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]) ** 2)
    counts = np.bincount(index, minlength=k_all)
    spread = np.bincount(index, weights=(cross2 > 1e-18).astype(float), minlength=k_all)
    good = (counts >= 2) & (spread > 0)
    if good.all():
        sigma = np.asarray(window.sigma_rad, float)
        return SingleSystem(t, mu, known, design, index, np.arange(k_all, dtype=np.int64), k_all, sigma, with_bias,
                            exact, g_ref, h_ref, _count_distinct(t), [], float(cross2.max()))
    used = np.flatnonzero(good)
    dropped = [int(k) for k in np.flatnonzero(~good)]
    slot_of = np.full(k_all, -1, dtype=np.int64)
    slot_of[used] = np.arange(len(used))
    keep = slot_of[index] >= 0
    sigma = np.asarray(window.sigma_rad, float)
    return SingleSystem(
        t[keep], mu[keep], known[keep], design[keep], slot_of[index][keep], np.asarray(used, dtype=np.int64),
        k_all, sigma[keep], with_bias, exact, g_ref, h_ref, _count_distinct(t[keep]), dropped,
        float(cross2[keep].max()) if keep.any() else 0.0,
    )


def _count_distinct(t: Array) -> int:
    """Number of distinct times (images); O(n) when sorted, as windows are."""
    if len(t) == 0:
        return 0
    d = np.diff(t)
    if np.all(d >= 0):
        return int(np.count_nonzero(d)) + 1
    return int(len(np.unique(t)))


@dataclass
class ReducedSystem:
    """The least squares in ``y`` after the features are eliminated, as a triangular factor:
    ``cost(y) = |R y - q|^2 + c0`` (R upper triangular m x m, from a QR of the stacked reduced rows).

    Each feature's minimizer for given y is ``F_k = feature_rhs[k] - feature_gain[k] @ y`` (its 3x3
    normal block only); substituting it leaves the rows ``sqrt(w_j) P_j (D_j - gain_k) y = sqrt(w_j)
    P_j (r_j - feature_rhs_k)``, factored by QR so the conditioning of the big system is not squared.
    """

    r_factor: Array  # (m, m)
    qtb: Array  # (m,)
    c0: float
    feature_rhs: Array  # (K', 3)
    feature_gain: Array  # (K', 3, m)

    @property
    def normal(self) -> Array:
        return self.r_factor.T @ self.r_factor

    @property
    def rhs(self) -> Array:
        return self.r_factor.T @ self.qtb

    def features(self, y: Array) -> Array:
        return self.feature_rhs - self.feature_gain @ y


def reduce_system(sys: SingleSystem, weights: Array, bias_prior_sigma: BiasPrior = None) -> ReducedSystem:
    """Eliminate the features (3x3 blocks), stack the reduced rows, QR-factor them (vectorized).

    ``bias_prior_sigma`` (m/s^2, or a 3x3 covariance: :func:`bias_prior_sqrt_information`) adds the rows
    ``L b_a = 0`` (a zero-mean Gaussian prior on the accelerometer bias, as in MAP initializers); it is skipped
    when the bearings are exact (sigma = 0).
    """
    mu, d, r = sys.mu, sys.design, sys.known
    n, m = len(mu), sys.m
    proj = np.eye(3)[None] - mu[:, :, None] * mu[:, None, :]
    w = weights[:, None, None] * proj  # (n,3,3)
    k = len(sys.used_features)
    onehot = np.zeros((k, n))
    onehot[sys.feature_slot, np.arange(n)] = 1.0
    ff = (onehot @ w.reshape(n, 9)).reshape(k, 3, 3)
    fd = (onehot @ (w @ d).reshape(n, 3 * m)).reshape(k, 3, m)
    fr = onehot @ np.einsum("nij,nj->ni", w, r)
    ffinv = np.linalg.inv(ff)
    gain = ffinv @ fd
    frhs = np.einsum("kij,kj->ki", ffinv, fr)
    sw = np.sqrt(weights)[:, None, None]
    rows = np.empty((n, 3, m + 1))
    rows[:, :, :m] = d - gain[sys.feature_slot]
    rows[:, :, m] = r - frhs[sys.feature_slot]
    rows -= mu[:, :, None] * np.einsum("ni,nim->nm", mu, rows)[:, None, :]  # P_j
    rows *= sw
    stacked = rows.reshape(3 * n, m + 1)
    root = bias_prior_sqrt_information(bias_prior_sigma)
    if sys.with_bias and root is not None and np.any(sys.sigma > 0):
        prior = np.zeros((3, m + 1))
        prior[:, 6:9] = root
        stacked = np.vstack([stacked, prior])
    tri = np.linalg.qr(stacked, mode="r")
    if tri.shape[0] < m + 1:  # fewer rows than columns
        tri = np.vstack([tri, np.zeros((m + 1 - tri.shape[0], m + 1))])
    return ReducedSystem(tri[:m, :m], tri[:m, m], float(tri[m, m] ** 2), frhs, gain)


# --------------------------------------------------------------------------- normal equations (fast path)


def bearing_terms(sys: SingleSystem) -> Array:
    """Per-bearing terms of the normal equations, (n, c): ``P_j`` (9), ``P_j r_j`` (3), ``r_j^T P_j r_j`` (1) and,
    with the bias, ``P_j G_j`` (9), ``G_j^T P_j G_j`` (9), ``r_j^T P_j G_j`` (3); ``P_j = I - mu_j mu_j^T``.

    With ``D_j = [-t_j I, -t_j^2/2 I (, G_j)]`` every block of ``sum_j w_j [I D_j]^T P_j [I D_j]`` is a time
    moment ``sum_j w_j t_j^p (term)_j`` (p = 0..4) of these: one (5K x n) @ (n x c) product per weighting.
    """
    mu, r = sys.mu, sys.known
    n = len(mu)
    proj = -(mu[:, :, None] * mu[:, None, :])
    diag = np.arange(3)
    proj[:, diag, diag] += 1.0
    pr = r - mu * (mu * r).sum(axis=1)[:, None]
    cols = [proj.reshape(n, 9), pr, (pr * pr).sum(axis=1)[:, None]]
    if sys.with_bias:
        g = sys.design[:, :, 6:9]
        pg = g - mu[:, :, None] * (mu[:, :, None] * g).sum(axis=1)[:, None, :]
        cols += [pg.reshape(n, 9), np.matmul(pg.transpose(0, 2, 1), pg).reshape(n, 9), (pr[:, :, None] * pg).sum(axis=1)]
    return np.concatenate(cols, axis=1)


@dataclass
class _FastCache:
    terms: Array  # (n, c) bearing_terms
    powers: Array  # (5, 1, n) t^p
    onehot: Array  # (K, n)
    ff_index: tuple[Array, Array]  # positions of the 3x3 feature blocks in the full matrix
    any_noise: bool  # some bearing has sigma > 0 (the bias prior applies)


def _fast_cache(sys: SingleSystem) -> _FastCache:
    if sys._blocks is None:
        n, k = len(sys.mu), len(sys.used_features)
        onehot = np.zeros((k, n))
        onehot[sys.feature_slot, np.arange(n)] = 1.0
        powers = sys.times[None, :] ** np.arange(5)[:, None]
        base = 3 * np.arange(k)[:, None, None]
        rows = (base + np.arange(3)[None, :, None] + 0 * np.arange(3)[None, None, :]).ravel()
        cols = (base + 0 * np.arange(3)[None, :, None] + np.arange(3)[None, None, :]).ravel()
        sys._blocks = _FastCache(bearing_terms(sys), powers[:, None, :], onehot, (rows, cols),
                                 bool(np.any(sys.sigma > 0)))
    return sys._blocks


def normal_equations(sys: SingleSystem, weights: Array, bias_prior_sigma: BiasPrior = None,
                     chi_last: bool = False) -> tuple[Array, Array, float]:
    """The full weighted normal equations ``A x = b`` of eq. 22 projected, x = [F_1..F_K', V, chi (, b_a)] (or
    [F, V, (b_a), chi] with ``chi_last``), and ``c0 = sum w r^T P r`` (cost = x^T A x - 2 b^T x + c0). Built from
    time moments of :func:`bearing_terms`, no loop over bearings."""
    fc = _fast_cache(sys)
    k = len(sys.used_features)
    n = fc.terms.shape[0]
    mom = ((fc.powers * (fc.onehot * weights)[None]).reshape(5 * k, n) @ fc.terms).reshape(5, k, -1)  # (p, K, c)
    tot = mom.sum(axis=1)  # (p, c)
    m = sys.m
    nf = 3 * k
    size = nf + m
    iv = slice(0, 3)
    ic, ib = (slice(m - 3, m), slice(3, 6)) if chi_last else (slice(3, 6), slice(6, 9))
    a = np.zeros((size, size))
    rhs = np.empty(size)
    a[fc.ff_index] = mom[0, :, 0:9].ravel()
    fy = np.empty((k, 3, m))
    fy[:, :, iv] = -mom[1, :, 0:9].reshape(k, 3, 3)
    fy[:, :, ic] = -0.5 * mom[2, :, 0:9].reshape(k, 3, 3)
    p3 = 0.5 * tot[3, 0:9].reshape(3, 3)
    yy = np.empty((m, m))
    yy[iv, iv] = tot[2, 0:9].reshape(3, 3)
    yy[iv, ic] = p3
    yy[ic, iv] = p3
    yy[ic, ic] = 0.25 * tot[4, 0:9].reshape(3, 3)
    rhs[:nf] = mom[0, :, 9:12].ravel()
    ry = rhs[nf:]
    ry[iv] = -tot[1, 9:12]
    ry[ic] = -0.5 * tot[2, 9:12]
    if sys.with_bias:
        fy[:, :, ib] = mom[0, :, 13:22].reshape(k, 3, 3)
        vb = -tot[1, 13:22].reshape(3, 3)
        cb = -0.5 * tot[2, 13:22].reshape(3, 3)
        yy[iv, ib], yy[ib, iv] = vb, vb.T
        yy[ic, ib], yy[ib, ic] = cb, cb.T
        yy[ib, ib] = tot[0, 22:31].reshape(3, 3)
        root = bias_prior_sqrt_information(bias_prior_sigma)
        if root is not None and fc.any_noise:
            yy[ib, ib] += root.T @ root
        ry[ib] = tot[0, 31:34]
    fy2 = fy.reshape(nf, m)
    a[:nf, nf:] = fy2
    a[nf:, :nf] = fy2.T
    a[nf:, nf:] = yy
    return a, rhs, float(tot[0, 12])


FAST_RCOND = 1e-8  # reciprocal condition (1-norm estimate) of the scaled normal matrix below which the QR path is used


def _cholesky_scaled(a: Array, lead: int | None = None) -> tuple[Array, Array, float] | None:
    """(lower Cholesky factor of ``S A S``, ``S = diag(1/sqrt(diag A))``, reciprocal condition of its leading
    ``lead`` block (all by default; 1-norm estimate)), None if not positive definite."""
    d = a.diagonal()
    if not d.min() > 0:
        return None
    s = 1.0 / np.sqrt(d)
    scaled = a * np.outer(s, s)
    chol, info = lapack.dpotrf(scaled, lower=1, clean=1)
    if info != 0:
        return None
    if lead is None:
        rcond = lapack.dpocon(chol, float(np.abs(scaled).sum(axis=0).max()), uplo="L")[0]
    else:
        rcond = lapack.dpocon(chol[:lead, :lead], float(np.abs(scaled[:lead, :lead]).sum(axis=0).max()), uplo="L")[0]
    return chol, s, float(rcond)


def _reduced_diagnostics(chol: Array, s: Array, nf: int) -> tuple[float, Array]:
    """Condition number and ascending singular-value ratios of the column-scaled reduced factor (the features
    eliminated; what :func:`solve_unconstrained` reports from its SVD): the trailing block of the Cholesky factor
    is the factor of the Schur complement."""
    tail = chol[nf:, nf:]
    red = (tail @ tail.T) / s[nf:, None] / s[None, nf:]
    dd = 1.0 / np.sqrt(np.diag(red))
    ev = lapack.dsyev(red * dd[:, None] * dd[None, :], compute_v=0)[0]
    sv = np.sqrt(np.maximum(ev, 0.0))
    return float(sv[-1] / max(sv[0], 1e-300)), sv / sv[-1]


def solve_unconstrained_fast(sys: SingleSystem, weights: Array, bias_prior_sigma: BiasPrior,
                             diagnostics: bool = True) -> LinearResult | None:
    """Eq. 23 by Cholesky of the scaled full normal equations (one LAPACK factorization of a (3K + m) matrix);
    None when it is too close to singular for the normal equations (the caller then uses the QR path)."""
    a, rhs, _ = normal_equations(sys, weights, bias_prior_sigma)
    fact = _cholesky_scaled(a)
    if fact is None or fact[2] < FAST_RCOND:
        return None
    chol, s, _ = fact
    x = lapack.dpotrs(chol, s * rhs, lower=1)[0] * s
    nf = 3 * len(sys.used_features)
    cond, ratio = _reduced_diagnostics(chol, s, nf) if diagnostics else (None, None)
    return LinearResult([LinearCandidate(x[nf:], x[:nf].reshape(-1, 3))], "ok", 0, cond, ratio)


def solve_constrained_fast(sys: SingleSystem, weights: Array, gravity: float, bias_prior_sigma: BiasPrior,
                           diagnostics: bool = True) -> LinearResult | None:
    """``|chi| = g`` by Cholesky of the normal equations ordered [F, V, (b_a), chi]: the trailing 3x3 block of the
    factor is the Schur complement ``M`` (everything else eliminated) and the forward solve gives ``m``; then the
    secular equation on the eigen-decomposition of ``M`` (a few Newton steps) and one back substitution.
    None when the matrix is too close to singular (the caller then uses the QR path)."""
    a, rhs, _ = normal_equations(sys, weights, bias_prior_sigma, chi_last=True)
    nf = 3 * len(sys.used_features)
    m = sys.m
    size = nf + m
    fact = _cholesky_scaled(a, size - 3)
    if fact is None or fact[2] < FAST_RCOND:
        return None
    chol, s, _ = fact
    no = size - 3
    w = lapack.dtrtrs(chol, s * rhs, lower=1)[0]
    l_cc = chol[no:, no:]
    sc = s[no:]
    quad = (l_cc @ l_cc.T) / sc[:, None] / sc[None, :]  # M in chi's own units
    lin = (l_cc @ w[no:]) / sc
    sig, u, _ = lapack.dsyev(0.5 * (quad + quad.T))
    e = u.T @ lin
    singular = sig <= NULL_TOL * max(abs(sig[-1]), 1e-300)
    z, lam, hard = _sphere_diagonal(sig, e, gravity, singular)
    l_co = chol[no:, :no]
    cands = []
    for zi in z:
        chi = u @ zi
        x_o = lapack.dtrtrs(chol[:no, :no], w[:no] - l_co.T @ (chi / sc), lower=1, trans=1)[0] * s[:no]
        y = np.concatenate([x_o[nf:nf + 3], chi, x_o[nf + 3:]])  # [V, chi (, b_a)]
        cands.append(LinearCandidate(y, x_o[:nf].reshape(-1, 3)))
    note = f"lagrange multiplier {lam:.3e}" + ("; hard case: two global minimizers" if hard else "")
    cond, ratio = _reduced_diagnostics(chol, s, nf) if diagnostics else (None, None)
    return LinearResult(cands, "ok", int(hard), cond, ratio, note)


def ray_geometry(sys: SingleSystem, features: Array, y: Array) -> tuple[Array, Array]:
    """(depths ``lambda_j``, bearing angles) of the predicted rays ``F_k + D_j y - r_j`` against ``mu_j``."""
    p = features[sys.feature_slot] - sys.known - sys.time_design @ y[0:6].reshape(2, 3)
    if sys.with_bias:
        p += sys.design[:, :, 6:9] @ y[6:9]
    lam = np.einsum("ni,ni->n", p, sys.mu)
    perp = p - lam[:, None] * sys.mu
    return lam, np.arctan2(np.sqrt(np.einsum("ni,ni->n", perp, perp)), lam)


def depths(sys: SingleSystem, features: Array, y: Array) -> Array:
    """``lambda_j = mu_j . (F_k + D_j y - r_j)`` (the along-ray component; eq. 22)."""
    p = features[sys.feature_slot] + np.einsum("nim,m->ni", sys.design, y) - sys.known
    return np.einsum("ni,ni->n", p, sys.mu)


def angular_residuals(sys: SingleSystem, features: Array, y: Array) -> Array:
    """Angle (rad) between each measured ray ``mu_j`` and the predicted ``F_k + D_j y - r_j``."""
    p = features[sys.feature_slot] + np.einsum("nim,m->ni", sys.design, y) - sys.known
    cross = np.linalg.norm(np.cross(p, sys.mu), axis=1)
    return np.arctan2(cross, np.einsum("ni,ni->n", p, sys.mu))


def depth_weights(sys: SingleSystem, lam: Array | None, angles: Array | None = None,
                  huber_k: float = HUBER_K) -> Array:
    """``1 / (sigma_j lambda_j)^2``; lambda clipped below at 5% of the median depth (and 1 cm).

    With the previous solution's bearing ``angles`` (rad), bearings beyond ``huber_k`` sigmas also get the Huber
    IRLS weight ``huber_k sigma / |angle|``: a mis-associated short track otherwise pulls its feature close,
    which raises its depth weight (a feedback the unweighted system does not have). Skipped for exact bearings.
    """
    sig = sys.sigma_safe
    if lam is None:
        return 1.0 / (sig * sig)
    abs_lam = np.abs(lam)
    n = len(abs_lam)
    part = np.partition(abs_lam, [(n - 1) // 2, n // 2])  # the median, as np.median
    floor = max(0.025 * float(part[(n - 1) // 2] + part[n // 2]), 1e-2)
    lam_c = np.maximum(abs_lam, floor)
    w = 1.0 / (sig * lam_c) ** 2
    if angles is not None and huber_k and sys.any_noise:
        z = np.abs(angles) / sig
        w = w * np.where(z > huber_k, huber_k / np.maximum(z, 1e-300), 1.0)
    return w


# --------------------------------------------------------------------------- closed form


@dataclass
class LinearCandidate:
    y: Array  # [V_A, chi_A (, b_a)] in N
    features: Array  # (K', 3) in N
    cost: float = 0.0  # sum of squared bearing angles (rad^2)
    positive_depth: float = 1.0  # fraction of lambda_j > 0


@dataclass
class LinearResult:
    candidates: list[LinearCandidate]
    status: str = "ok"
    null_dim: int = 0
    condition_number: float | None = None
    eigen_ratio: Array | None = None
    note: str = ""


def _column_scale(r_factor: Array) -> Array:
    norms = np.linalg.norm(r_factor, axis=0)
    return 1.0 / np.where(norms > 0, norms, 1.0)


def solve_unconstrained(red: ReducedSystem, gravity: float, chi_slice: slice = slice(3, 6)) -> LinearResult:
    """Pseudo-inverse solution (eq. 23); with a 1-D null space the two roots of ``|chi| = g`` (eq. 24)."""
    scale = _column_scale(red.r_factor)
    u, sv, vt = np.linalg.svd(red.r_factor * scale[None, :])
    ratio = sv[::-1] / sv[0]  # ascending singular-value ratios
    null = sv / sv[0] < SV_NULL_TOL
    null_dim = int(null.sum())
    cond = float(sv[0] / max(sv[-1], 1e-300))
    good = ~null
    y_p = scale * (vt[good].T @ ((u[:, good].T @ red.qtb) / sv[good]))
    if null_dim == 0:
        return LinearResult([LinearCandidate(y_p, red.features(y_p))], "ok", 0, cond, ratio)
    if null_dim > 1:
        return LinearResult([], f"null_space: {null_dim} dimensions in the linear system (singular-value ratios "
                                f"<= {ratio[:null_dim].max():.1e}): too few images or features, or a special "
                                "configuration (section VII-B3)",
                            null_dim, cond, ratio)
    n0 = scale * vt[-1]
    n0 /= np.linalg.norm(n0)
    nc, cp = n0[chi_slice], y_p[chi_slice]
    if np.linalg.norm(nc) < 1e-6:
        return LinearResult([], f"no_scale: the null direction leaves gravity unchanged (|n_chi| = "
                                f"{np.linalg.norm(nc):.1e}): no absolute scale (constant velocity, property 8)",
                            1, cond, ratio)
    a, b, c = nc @ nc, 2.0 * cp @ nc, cp @ cp - gravity * gravity
    disc = b * b - 4 * a * c
    if disc < 0:  # noise: the line misses the sphere; closest point, one candidate
        gammas = [-b / (2 * a)]
        note = f"|chi| = g has no real root (discriminant {disc:.2e}); closest point"
    else:
        root = np.sqrt(disc)
        gammas = [(-b - root) / (2 * a), (-b + root) / (2 * a)]
        note = "minimal case: two solutions of |chi| = g (eq. 24)"
    cands = []
    for gam in gammas:
        y = y_p + gam * n0
        cands.append(LinearCandidate(y, red.features(y)))
    return LinearResult(cands, "ok", 1, cond, ratio, note)


# --------------------------------------------------------------------------- |chi| = g exactly


def sphere_lagrange_eigen(sigma: Array, e: Array, radius: float) -> float:
    """Smallest real eigenvalue of ``[[0, I], [-(D^2 - d d^T / r^2), 2 D]]`` (D = diag sigma, d = e):
    the Lagrange multiplier of ``min x^T M x - 2 m^T x, |x| = r`` (Gander, Golub, von Matt 1989)."""
    p = len(sigma)
    big = np.zeros((2 * p, 2 * p))
    big[:p, p:] = np.eye(p)
    big[p:, :p] = -(np.diag(sigma**2) - np.outer(e, e) / radius**2)
    big[p:, p:] = 2 * np.diag(sigma)
    ev = np.linalg.eigvals(big)
    real = ev[np.abs(ev.imag) <= 1e-9 * max(1.0, np.abs(ev).max())].real
    return float(real.min())


def sphere_constrained_minimum(quad: Array, lin: Array, radius: float) -> tuple[list[Array], float, bool]:
    """Global minimizers of ``x^T Q x - 2 l^T x`` on ``|x| = radius`` (Q symmetric PSD).

    Returns (minimizers, lagrange multiplier lambda*, hard_case). ``lambda*`` is the unique root below
    ``sigma_min(Q)`` of ``sum e_i^2 / (sigma_i - lambda)^2 = radius^2`` (``Q = U diag(sigma) U^T``,
    ``e = U^T l``). In the hard case (``e`` has no component on the lowest eigenspace) ``lambda* = sigma_min``
    and the two minimizers differ by the sign of that component.
    """
    sig, u = np.linalg.eigh(quad)
    e = u.T @ lin
    singular = sig <= NULL_TOL * max(abs(sig[-1]), 1e-300)
    z, lam, hard = _sphere_diagonal(sig, e, radius, singular)
    return [u @ zi for zi in z], lam, hard


def sphere_constrained_minimum_factor(r_cc: Array, q_c: Array, radius: float) -> tuple[list[Array], float, bool]:
    """As :func:`sphere_constrained_minimum` for ``|R x - q|^2`` (``Q = R^T R``, ``l = R^T q``), via the SVD of R
    (no squaring). A structurally singular R (minimal cases) has ``e = 0`` on its null space exactly: ``l`` is
    in the range of ``Q``."""
    uu, sv, vt = np.linalg.svd(r_cc)
    e = sv * (uu.T @ q_c)
    order = np.argsort(sv * sv)
    sig, e, vt = (sv * sv)[order], e[order], vt[order]
    singular = sv[order] <= SV_NULL_TOL * max(sv.max(), 1e-300)
    z, lam, hard = _sphere_diagonal(sig, e, radius, singular)
    return [vt.T @ zi for zi in z], lam, hard


def _sphere_diagonal(sig: Array, e: Array, radius: float, singular: Array) -> tuple[list[Array], float, bool]:
    """``min sum sig_i z_i^2 - 2 e_i z_i  s.t. |z| = radius``, sig ascending (the secular equation)."""
    e = np.where(singular, 0.0, e)
    scale = max(abs(sig[-1]), 1e-300)
    lowest = (sig - sig[0]) <= NULL_TOL * scale
    if np.all(np.abs(e[lowest]) <= 1e-13 * max(np.linalg.norm(e), 1e-300)):
        rest = ~lowest
        z_rest = e[rest] / (sig[rest] - sig[0])
        norm_rest = float(np.linalg.norm(z_rest))
        if norm_rest <= radius:  # hard case: lambda* = sigma_min, two minimizers
            tau = np.sqrt(max(radius * radius - norm_rest * norm_rest, 0.0))
            base = np.zeros_like(e)
            base[rest] = z_rest
            direction = np.zeros_like(e)
            direction[np.flatnonzero(lowest)[0]] = 1.0
            return [base + tau * direction, base - tau * direction], float(sig[0]), True
        e = np.where(lowest, 0.0, e)

    sl, el = [float(x) for x in sig], [float(x) for x in e]
    en = float(np.sqrt(sum(x * x for x in el)))
    hi = sl[0] - abs(el[0]) / radius if el[0] != 0 else sl[0]
    lo = sl[0] - en / radius
    lam = _secular_newton(sl, el, radius, lo, hi)
    return [e / (sig - lam)], float(lam), False


def solve_gravity_constrained(red: ReducedSystem, gravity: float, chi_slice: slice = slice(3, 6)) -> LinearResult:
    """``min |R y - q|^2 s.t. |chi| = g``: eliminate the other unknowns, then :func:`sphere_constrained_minimum`.

    Columns are ordered (others, chi) and re-triangularized: ``[[R_oo, R_oc], [0, R_cc]]``; then
    ``y_o = R_oo^-1 (q_o - R_oc chi)`` and the sphere problem is ``|R_cc chi - q_c|^2`` (M = R_cc^T R_cc).
    """
    m = red.r_factor.shape[0]
    idx_c = np.arange(m)[chi_slice]
    mask = np.ones(m, dtype=bool)
    mask[idx_c] = False
    idx_o = np.flatnonzero(mask)
    scale = _column_scale(red.r_factor)
    sv_all = np.linalg.svd(red.r_factor * scale[None, :], compute_uv=False)
    cond = float(sv_all[0] / max(sv_all[-1], 1e-300))
    ratio = sv_all[::-1] / sv_all[0]
    perm = np.concatenate([idx_o, idx_c])
    aug = np.linalg.qr(np.column_stack([red.r_factor[:, perm], red.qtb]), mode="r")
    tri, qv = aug[:m, :m], aug[:m, m]
    p = len(idx_o)
    r_oo, r_oc, r_cc = tri[:p, :p], tri[:p, p:], tri[p:, p:]
    so = _column_scale(r_oo)
    sv_o = np.linalg.svd(r_oo * so[None, :], compute_uv=False)
    if sv_o[-1] / sv_o[0] < SV_NULL_TOL:
        return LinearResult([], f"no_scale: velocity/bias block singular with gravity fixed (singular-value ratio "
                                f"{sv_o[-1] / sv_o[0]:.1e}): constant velocity (property 8) or too few images",
                            1, cond, ratio)
    sols, lam, hard = sphere_constrained_minimum_factor(r_cc, qv[p:], gravity)
    cands = []
    for chi in sols:
        y = np.empty(m)
        y[idx_c] = chi
        y[idx_o] = np.linalg.solve(r_oo, qv[:p] - r_oc @ chi)
        cands.append(LinearCandidate(y, red.features(y)))
    note = f"lagrange multiplier {lam:.3e}" + ("; hard case: two global minimizers" if hard else "")
    return LinearResult(cands, "ok", int(hard), cond, ratio, note)


# --------------------------------------------------------------------------- lean core (closed form, |chi| = g)

# Below this, a window's lean normal equations are not trusted (the caller takes the Cholesky / QR path): the
# determinant of a feature's unit-diagonal 3x3 block, and the smallest eigenvalue of the reduced (V, chi) system
# (the V block with |chi| = g) in the scaling that gives the full normal matrix a unit diagonal (a lower bound:
# the own-diagonal eigenvalue times the smallest S_ii / A_ii). As FAST_RCOND: the normal equations then lose at
# most ~8 of 16 digits, and what the gate leaves out is solved by the reference computation.
LEAN_RCOND = 1e-8
_SYM = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])  # the 3x3 entries among the 6 unique ones of mu mu^T
N_MOMENT_COLUMNS = 10  # per bearing: [1, mu mu^T (6 unique), P r]
_UPPER = np.array([[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]])  # (row, column) of the 6 unique entries
# cofactors of a symmetric 3x3 from its unique entries (a00 a01 a02 a11 a12 a22): c = a[i] a[j] - a[k] a[l]
_COF = np.array([[3, 2, 1, 0, 1, 0], [5, 4, 4, 5, 2, 3], [4, 1, 2, 2, 0, 1], [4, 5, 3, 2, 4, 1]])


def _moment_maps() -> tuple[Array, Array]:
    """Constant maps from the moments ``mom[p, c] = sum_j w_j t_j^p col_c(j)`` (p = 0..4, the 10 columns of
    :data:`N_MOMENT_COLUMNS`; flattened p-major) to the normal-equation blocks, using
    ``sum w t^p P_ab = mom[p, 0] delta_ab - mom[p, 1 + SYM_ab]`` and ``sum w t^p P r = mom[p, 7:10]``.

    Per feature (30): ``A_ff`` (3x3) then the 3x7 ``[A_fV, A_fchi, b_f]``, ``A_fV = -sum w t P``,
    ``A_fchi = -sum w t^2 P / 2``, ``b_f = sum w P r``. Per window (42, 6x7): ``[A_yy | b_y]`` with
    ``A_VV = sum w t^2 P``, ``A_Vchi = sum w t^3 P / 2``, ``A_chichi = sum w t^4 P / 4``, ``b_V = -sum w t P r``,
    ``b_chi = -sum w t^2 P r / 2`` (the window's sums over all its features)."""
    c = N_MOMENT_COLUMNS
    per_feature = np.zeros((5 * c, 30))  # the first 9 columns: A_ff's 6 unique entries (a00 a01 a02 a11 a12 a22)
    per_window = np.zeros((5 * c, 42))

    def put_p(out: Array, col: int, p: int, a: int, b: int, coef: float) -> None:
        out[p * c + 0, col] += coef * (a == b)
        out[p * c + 1 + _SYM[a, b], col] -= coef

    for a in range(3):
        for b in range(3):
            if a <= b:
                put_p(per_feature, _SYM[a, b], 0, a, b, 1.0)
            put_p(per_feature, 9 + 7 * a + b, 1, a, b, -1.0)
            put_p(per_feature, 9 + 7 * a + 3 + b, 2, a, b, -0.5)
            put_p(per_window, 7 * a + b, 2, a, b, 1.0)
            put_p(per_window, 7 * a + 3 + b, 3, a, b, 0.5)
            put_p(per_window, 7 * (3 + a) + b, 3, a, b, 0.5)
            put_p(per_window, 7 * (3 + a) + 3 + b, 4, a, b, 0.25)
        per_feature[0 * c + 7 + a, 9 + 7 * a + 6] = 1.0
        per_window[1 * c + 7 + a, 7 * a + 6] = -1.0
        per_window[2 * c + 7 + a, 7 * (3 + a) + 6] = -0.5
    return per_feature, per_window


_FEATURE_MAP, _WINDOW_MAP = _moment_maps()


@dataclass
class LeanLayout:
    """The bearings of B windows grouped by feature into a zero-padded (Kg, L) layout (Kg features in all, L the
    most bearings of one feature; the features of a window are consecutive rows, in window order). Vectors are
    stored component-major, (3, Kg, L): the per-bearing dot products are then sums of contiguous arrays."""

    foff: NDArray[np.int64]  # (B,) first row of each window
    k_w: NDArray[np.int64]  # (B,) features per window
    fwin: NDArray[np.int64]  # (Kg,) window of each row
    valid: NDArray[np.bool_]  # (Kg, L) a bearing (False: padding)
    n_w: NDArray[np.int64]  # (B,) bearings per window
    mu: Array  # (3, Kg, L) bearings in N
    known: Array  # (3, Kg, L) r_j
    t: Array  # (Kg, L) bearing times
    t_half2: Array  # (Kg, L) t^2 / 2
    sigma: Array  # (Kg, L) bearing sigma (1 for exact bearings and padding)
    huber_tan: Array  # (Kg, L) |perp| / lambda below this is an angle below HUBER_K sigma (no Huber weight)
    noisy_rows: NDArray[np.bool_]  # (Kg, 1) the row's window has a bearing with sigma > 0 (Huber weights)
    powers: Array  # (5, Kg, L) t^p, zero at padding
    columns: Array  # (10, Kg, L) [1, mu mu^T (6), P r], zero at padding
    gravity: Array  # (B,)
    dense: bool  # every row full and every window the same size: per-window medians by a reshape

    @property
    def n_windows(self) -> int:
        return len(self.k_w)


def lean_layout(mu: Array, known: Array, times: Array, sigma: Array, row: NDArray[np.int64],
                k_w: NDArray[np.int64], gravity: Array) -> LeanLayout:
    """:class:`LeanLayout` from flat per-bearing arrays: ``row`` (n,) is each bearing's feature row
    (``foff[window] + slot``, every row with at least one bearing)."""
    k_w = np.asarray(k_w, dtype=np.int64)
    b, kg, n = len(k_w), int(k_w.sum()), len(times)
    foff = np.zeros(b, dtype=np.int64)
    np.cumsum(k_w[:-1], out=foff[1:])
    fwin = np.repeat(np.arange(b), k_w)
    counts = np.bincount(row, minlength=kg)
    width = int(counts.max())
    dense = bool(np.all(counts == width)) and bool(np.all(k_w == k_w[0]))
    order = np.argsort(row, kind="stable")
    if dense:
        gather = order.reshape(kg, width)
        valid = np.ones((kg, width), dtype=bool)
    else:
        start = np.zeros(kg, dtype=np.int64)
        np.cumsum(counts[:-1], out=start[1:])
        slot = np.arange(width)
        valid = slot[None, :] < counts[:, None]
        gather = np.where(valid, order[np.minimum(start[:, None] + slot[None, :], n - 1)], n)  # n: a zero row
    # per bearing, component-major with a zero column n for padding: [1, mu mu^T (6), P r] (the moment columns),
    # mu, r, t; gathered into (17, Kg, L) by one take
    mu_t, known_t = mu.T, known.T
    rows = np.empty((17, n + 1))
    rows[:, n] = 0.0
    rows[0, :n] = 1.0
    rows[10:13, :n] = mu_t
    rows[13:16, :n] = known_t
    rows[16, :n] = times
    mu_c = rows[10:13, :n]
    for c, (i, j) in enumerate(_UPPER.T):
        np.multiply(mu_c[i], mu_c[j], out=rows[1 + c, :n])
    np.subtract(rows[13:16, :n], mu_c * np.einsum("in,in->n", mu_c, rows[13:16, :n]), out=rows[7:10, :n])
    g = np.take(rows, gather, axis=1)  # (17, Kg, L)
    t_g = g[16]
    sig = np.ones(n + 1)
    sig[:n] = np.where(sigma > 0, sigma, 1.0)
    sig_g = sig[gather]
    n_w = np.bincount(fwin, weights=counts, minlength=b).astype(np.int64)
    noisy = np.bincount(fwin, weights=np.bincount(row, weights=sigma > 0, minlength=kg), minlength=b) > 0
    powers = np.empty((5, kg, width))  # t^p, component-major (zero at padding)
    powers[0] = g[0]
    powers[1] = t_g
    for p in range(2, 5):
        np.multiply(powers[p - 1], t_g, out=powers[p])
    # tan(x) >= x: |perp| / lambda below K sigma (1 - 1e-9) is an angle below K sigma, no arctan needed there
    huber_tan = np.where(sig_g < 1.0 / HUBER_K, HUBER_K * (1.0 - 1e-9) * sig_g, 0.0)
    return LeanLayout(foff, k_w, fwin, valid, n_w, g[10:13], g[13:16], t_g, 0.5 * t_g * t_g, sig_g, huber_tan,
                      noisy[fwin][:, None], powers, g[0:10], np.broadcast_to(np.asarray(gravity, float),
                                                                              (b,)).copy(), dense)


def lean_layout_of_system(sys: SingleSystem, gravity: float) -> LeanLayout:
    """The one-window :class:`LeanLayout` of a :class:`SingleSystem` (closed form / |chi| = g, no bias)."""
    return lean_layout(sys.mu, sys.known, sys.times, sys.sigma, sys.feature_slot,
                       np.array([len(sys.used_features)]), np.array([gravity]))


def secular_roots(sig: Array, e: Array, radius: Array) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Vectorized :func:`_sphere_diagonal` without its hard case: per row (sig ascending) the root
    ``lambda* < sig_0`` of ``sum e_i^2 / (sig_i - lambda)^2 = r^2`` by safeguarded Newton on ``1/|z| - 1/r``;
    returns (z = e / (sig - lambda*), lambda*, hard-case mask: ``e_0 = 0``, not solved here)."""
    en = np.sqrt((e * e).sum(axis=1))
    hard = np.abs(e[:, 0]) <= 1e-13 * np.maximum(en, 1e-300)
    r = radius
    hi = sig[:, 0] - np.abs(e[:, 0]) / r
    lo = sig[:, 0] - en / r
    lam = lo.copy()
    active = ~hard
    for _ in range(100):
        q = e / (sig - lam[:, None])
        nz2 = (q * q).sum(axis=1)
        nz = np.sqrt(nz2)
        dn = (q * q / (sig - lam[:, None])).sum(axis=1) / nz
        phi = 1.0 / nz - 1.0 / r
        active &= ~(np.abs(phi) * r < 1e-15)
        if not active.any():
            break
        lo = np.where(active & (phi > 0), lam, lo)
        hi = np.where(active & (phi <= 0), lam, hi)
        new = lam + phi * nz2 / dn
        bad = ~((lo <= new) & (new < hi)) | ~np.isfinite(new)
        new = np.where(bad, 0.5 * (lo + hi), new)
        small = np.abs(new - lam) <= 1e-15 * np.maximum(1.0, np.abs(lam))
        lam = np.where(active, new, lam)
        active &= ~small
        if not active.any():
            break
    return e / (sig - lam[:, None]), lam, hard


def _secular_newton(sig: list[float], e: list[float], radius: float, lo: float, hi: float) -> float:
    """The root in ``[lo, hi)`` of ``phi(lambda) = 1/|z(lambda)| - 1/radius``, ``z_i = e_i / (sig_i - lambda)``.

    Newton on phi (nearly linear: More and Sorensen 1983), safeguarded by bisection on ``[lo, hi]``; plain
    floats: p is 3 (or 6), and a numpy call per operation would dominate.
    """
    lam = lo
    for _ in range(100):
        d = [si - lam for si in sig]
        q = [ei / di for ei, di in zip(e, d, strict=True)]
        nz2 = sum(x * x for x in q)
        nz = nz2 ** 0.5
        phi = 1.0 / nz - 1.0 / radius  # decreasing in lambda
        if abs(phi) * radius < 1e-15:
            break
        if phi > 0:
            lo = lam
        else:
            hi = lam
        dn = sum(x * x / di for x, di in zip(q, d, strict=True)) / nz  # d|z|/dlambda
        new = lam + phi * nz2 / dn
        if not lo <= new < hi:  # also NaN and inf
            new = 0.5 * (lo + hi)
        if abs(new - lam) <= 1e-15 * max(1.0, abs(lam)):
            return new
        lam = new
    return lam


def _secular_root_one(sig: Array, e: Array, radius: Array) -> tuple[Array, Array, NDArray[np.bool_]]:
    """:func:`secular_roots` of one row in plain floats (a numpy call per operation would dominate)."""
    s0, s1, s2 = (float(x) for x in sig[0])
    e0, e1, e2 = (float(x) for x in e[0])
    r = float(radius[0])
    en = (e0 * e0 + e1 * e1 + e2 * e2) ** 0.5
    if abs(e0) <= 1e-13 * max(en, 1e-300):
        return np.zeros_like(e), np.zeros(1), np.ones(1, dtype=bool)
    lam = _secular_newton([s0, s1, s2], [e0, e1, e2], r, s0 - en / r, s0 - abs(e0) / r)
    return e / (sig - lam), np.array([lam]), np.zeros(1, dtype=bool)


def segment_median(values: Array, seg: NDArray[np.int64], n_seg: int) -> Array:
    """Median of ``values`` (>= 0) within each segment id (as np.median: the mean of the two middle values)."""
    span = float(np.nanmax(np.abs(values))) if len(values) else 1.0
    key = seg + 0.5 * np.nan_to_num(values, nan=0.0) / (span * (1.0 + 1e-9) if span > 0 else 1.0)
    order = np.argsort(key, kind="stable")
    v = values[order]
    counts = np.bincount(seg, minlength=n_seg)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return 0.5 * (v[start + (counts - 1) // 2] + v[start + counts // 2])


@dataclass
class LeanSolution:
    """Per window of a :class:`LeanLayout`: ``y = [V_A, chi_A]`` (B, 6) and the features (Kg, 3), in N; the
    bearing-angle cost (rad^2), the fraction of positive depths, the column-scaled condition number and
    ascending singular-value ratios of the reduced system of the last pass (what :func:`solve_unconstrained`
    reports), the Lagrange multiplier of ``|chi| = g`` (NaN without), and ``ok``: False where a gate failed
    (:data:`LEAN_RCOND`, the hard case of the sphere problem, a non-finite result): the caller solves those
    windows by the reference computation."""

    y: Array
    features: Array
    cost: Array
    positive_depth: Array
    condition_number: Array
    eigen_ratio: Array
    lagrange: Array
    ok: NDArray[np.bool_]


def _per_window(lay: LeanLayout, x: Array) -> Array:
    """Sums over each window's feature rows of ``x`` (Kg, ...)."""
    if lay.n_windows == 1:
        return x.sum(axis=0, keepdims=True)
    if lay.dense:
        return x.reshape((lay.n_windows, int(lay.k_w[0])) + x.shape[1:]).sum(axis=1)
    return np.add.reduceat(x, lay.foff, axis=0)


def _reduced_constrained(scaled: Array, d: Array, shrink: Array, gravity: Array
                         ) -> tuple[Array, NDArray[np.bool_], Array]:
    """``min y^T S y - 2 s^T y  s.t. |chi| = g`` per window from ``[D S D | D s]`` (B, 6, 7), ``D = diag(d)``:
    V eliminated (its 3x3 block, gated by :data:`LEAN_RCOND` with ``shrink = S_ii / A_ii``), then the secular
    equation on the eigen-decomposition of the 3x3 ``M`` (:func:`secular_roots`). Returns (y, ok, lambda*)."""
    b = len(d)
    # V eliminated by the cofactor inverse of its unit-diagonal 3x3 block; its determinant bounds the smallest
    # eigenvalue from below: det = l1 l2 l3 <= l_min ((3 - l_min) / 2)^2 <= 9/4 l_min
    v6 = scaled[:, _UPPER[0], _UPPER[1]]
    cof = v6[:, _COF[0]] * v6[:, _COF[1]] - v6[:, _COF[2]] * v6[:, _COF[3]]
    det = (v6[:, :3] * cof[:, :3]).sum(axis=1)
    ok = 4.0 / 9.0 * det * shrink[:, :3].min(axis=1) > LEAN_RCOND
    elim = np.matmul(cof[:, _SYM], scaled[:, :3, 3:]) / np.where(ok, det, 1.0)[:, None, None]  # S_vv^-1 [S_vc | s_v]
    red = scaled[:, 3:, 3:] - np.matmul(scaled[:, 3:, :3], elim)  # [M | m] of chi / d_c
    dc = d[:, 3:]
    quad = red[:, :, :3] / (dc[:, :, None] * dc[:, None, :])
    quad = 0.5 * (quad + quad.transpose(0, 2, 1))
    lin = red[:, :, 3] / dc
    sig, u = np.linalg.eigh(quad)
    e = np.matmul(lin[:, None, :], u)[:, 0]
    z, lagrange, hard = secular_roots(sig, e, gravity) if b > 1 else _secular_root_one(sig, e, gravity)
    ok &= ~hard & (sig[:, 0] > NULL_TOL * np.abs(sig[:, 2]))
    chi = np.matmul(u, z[:, :, None])[:, :, 0]
    v = (elim[:, :, 3] - np.matmul(elim[:, :, :3], (chi / dc)[:, :, None])[:, :, 0]) * d[:, :3]
    return np.concatenate([v, chi], axis=1), ok, lagrange


def _lean_pass(lay: LeanLayout, weights: Array, constrain: bool, last: bool
               ) -> tuple[Array, Array, NDArray[np.bool_], Array | None, Array | None, Array]:
    """One weighted solve of every window: (y (B, 6), features (Kg, 3), ok, condition number and singular-value
    ratios (the last pass only, else None), Lagrange multiplier)."""
    kg, b = len(lay.fwin), lay.n_windows
    weighted = lay.powers * weights  # (5, Kg, L)
    mom = np.matmul(weighted.transpose(1, 0, 2), lay.columns.transpose(1, 2, 0)).reshape(kg, 5 * N_MOMENT_COLUMNS)
    blocks = mom @ _FEATURE_MAP  # (Kg, 30)
    reduced = (_per_window(lay, mom) @ _WINDOW_MAP).reshape(b, 6, 7)  # [A_yy | b_y]
    coupling = blocks[:, 9:].reshape(kg, 3, 7)  # [A_fy | b_f]
    # each feature eliminated by its 3x3 block A_ff: the inverse from its cofactors (symmetric), its determinant
    a6 = blocks[:, :6]  # a00 a01 a02 a11 a12 a22
    cof = a6[:, _COF[0]] * a6[:, _COF[1]] - a6[:, _COF[2]] * a6[:, _COF[3]]
    det = (a6[:, :3] * cof[:, :3]).sum(axis=1)
    ok_f = det > LEAN_RCOND * (a6[:, 0] * a6[:, 3] * a6[:, 5])
    gain = np.matmul(cof[:, _SYM], coupling) / np.where(ok_f, det, 1.0)[:, None, None]  # A_ff^-1 [A_fy | b_f]
    a_yy_diag = reduced[:, np.arange(6), np.arange(6)]
    reduced -= _per_window(lay, np.matmul(coupling[:, :, :6].transpose(0, 2, 1), gain))  # Schur complement
    s_diag = reduced[:, np.arange(6), np.arange(6)]
    ok = (_per_window(lay, ~ok_f) == 0) & np.all(s_diag > 0, axis=1)
    d = 1.0 / np.sqrt(np.where(s_diag > 0, s_diag, 1.0))
    scaled = reduced * d[:, :, None]
    scaled[:, :, :6] *= d[:, None, :]  # [D S D | D s]
    shrink = s_diag / np.where(a_yy_diag > 0, a_yy_diag, 1.0)  # S_ii / A_ii (<= 1)
    cond = ratio = None
    if last or not constrain:
        ev = np.linalg.eigvalsh(scaled[:, :, :6])
        sv = np.sqrt(np.maximum(ev, 0.0))
        cond = sv[:, -1] / np.maximum(sv[:, 0], 1e-300)
        ratio = sv / np.maximum(sv[:, -1:], 1e-300)
    if not constrain:
        ok &= ev[:, 0] * shrink.min(axis=1) > LEAN_RCOND
        scaled[~ok, :, :6] = np.eye(6)
        y = np.linalg.solve(scaled[:, :, :6], scaled[:, :, 6:])[:, :, 0] * d
        lagrange = np.full(b, np.nan)
    else:
        y, ok_c, lagrange = _reduced_constrained(scaled, d, shrink, lay.gravity)
        ok &= ok_c
    ok &= np.all(np.isfinite(y), axis=1)
    y = np.where(ok[:, None], y, 0.0)
    feats = gain[:, :, 6] - np.einsum("kij,kj->ki", gain[:, :, :6], y[lay.fwin])
    return y, feats, ok, cond, ratio, lagrange


def lean_solve(lay: LeanLayout, constrain_gravity: bool, reweight: int = 2) -> LeanSolution:
    """``closed-form`` (eq. 23) or ``|chi| = g`` on every window of ``lay`` with ``reweight`` depth / Huber passes:
    the estimator of :func:`solve_linear` (same weights, :func:`depth_weights`), computed from the structure.

    Per pass: the time moments of the per-bearing columns per feature (one batched product), the 3x3 feature
    blocks eliminated by their cofactor inverses (Schur complement, summed per window), the 6x6 (V, chi) system
    solved (closed form) or V eliminated and the 3x3 secular equation solved (``|chi| = g``), the features back-
    substituted, then depths and bearing angles for the next weights. No loop over bearings or windows."""
    valid = lay.valid
    b = lay.n_windows
    weights = valid / (lay.sigma * lay.sigma)
    ok = np.ones(b, dtype=bool)
    for p in range(reweight + 1):
        last = p == reweight
        y, feats, ok_p, cond, ratio, lagrange = _lean_pass(lay, weights, constrain_gravity, last)
        ok &= ok_p
        lam, perp = _rays(lay, y, feats)
        if last:
            break
        weights = _next_weights(lay, lam, perp)
    ang = np.where(valid, np.arctan2(perp, lam), 0.0)
    cost = _per_window(lay, np.einsum("kl,kl->k", ang, ang))
    positive = _per_window(lay, np.count_nonzero((lam > 0) & valid, axis=1)) / np.maximum(lay.n_w, 1)
    return LeanSolution(y, feats, cost, positive, cond, ratio, lagrange, ok)


def _rays(lay: LeanLayout, y: Array, feats: Array) -> tuple[Array, Array]:
    """(depths ``lambda_j``, ``|perp_j|``) of the predicted rays ``F_k + D_j y - r_j`` against ``mu_j``, (Kg, L);
    the bearing angle is ``arctan2(|perp|, lambda)`` (:func:`ray_geometry`)."""
    y_f = np.ascontiguousarray(y[lay.fwin].T)  # (6, Kg)
    pos = np.ascontiguousarray(feats.T)[:, :, None] - lay.known
    pos -= y_f[0:3, :, None] * lay.t
    pos -= y_f[3:6, :, None] * lay.t_half2
    lam = np.einsum("ikl,ikl->kl", pos, lay.mu)
    pos -= lam * lay.mu
    return lam, np.sqrt(np.einsum("ikl,ikl->kl", pos, pos))


def _next_weights(lay: LeanLayout, lam: Array, perp: Array) -> Array:
    """:func:`depth_weights` on the layout: ``1 / (sigma lambda_c)^2`` with lambda clipped at 5 % of the window's
    median depth (and 1 cm), times the Huber weight ``K sigma / angle`` beyond K sigmas (noisy windows). The
    arctan is taken only where the Huber weight can differ from 1 (``|perp| / lambda`` beyond ``tan(K sigma)``)."""
    b = lay.n_windows
    abs_lam = np.abs(lam)
    if lay.dense:
        flat = abs_lam.reshape(b, -1)
        m = flat.shape[1]
        part = np.partition(flat, [(m - 1) // 2, m // 2], axis=1)
        med = 0.5 * (part[:, (m - 1) // 2] + part[:, m // 2])
    else:
        valid = lay.valid
        med = segment_median(abs_lam[valid], np.broadcast_to(lay.fwin[:, None], valid.shape)[valid], b)
    floor = np.maximum(0.05 * med, 1e-2)[lay.fwin][:, None]
    np.maximum(abs_lam, floor, out=abs_lam)
    abs_lam *= lay.sigma
    weights = 1.0 / (abs_lam * abs_lam)
    if not lay.dense:
        weights *= lay.valid
    beyond = ~(perp < lay.huber_tan * lam) & lay.noisy_rows & lay.valid
    if beyond.any():
        z = np.arctan2(perp[beyond], lam[beyond]) / lay.sigma[beyond]
        weights[beyond] *= np.where(z > HUBER_K, HUBER_K / np.maximum(z, 1e-300), 1.0)
    return weights


def lean_linear(sys: SingleSystem, gravity: float, constrain_gravity: bool, reweight: int = 2
                ) -> LinearResult | None:
    """:func:`solve_linear` of one window (no bias, not a minimal case) by :func:`lean_solve`; None when a gate
    failed. The same numbers as the single-window Cholesky path, but not faster on one window: with B = 1 the
    lean core's numpy calls (dozens per pass, each on a few numbers) cost more than the Cholesky path's LAPACK
    calls (benchmarks/results/single_speed.md), so the single-window methods keep that path; the lean core pays
    batched (:func:`vifuse_cli.solvers.single_batch.solve_batch`)."""
    sol = lean_solve(lean_layout_of_system(sys, gravity), constrain_gravity, reweight)
    if not sol.ok[0]:
        return None
    cand = LinearCandidate(sol.y[0], sol.features, float(sol.cost[0]), float(sol.positive_depth[0]))
    note = f"lagrange multiplier {sol.lagrange[0]:.3e}" if constrain_gravity else ""
    return LinearResult([cand], "ok", 0, float(sol.condition_number[0]), sol.eigen_ratio[0], note)


# --------------------------------------------------------------------------- drivers


def score_candidates(sys: SingleSystem, result: LinearResult) -> LinearResult:
    """Bearing-angle cost and positive-depth fraction of each candidate; best first."""
    for cand in result.candidates:
        lam, ang = ray_geometry(sys, cand.features, cand.y)
        cand.cost = float(ang @ ang)
        cand.positive_depth = float(np.count_nonzero(lam > 0)) / max(len(lam), 1)
    if len(result.candidates) > 1:
        result.candidates.sort(key=lambda c: (-round(c.positive_depth, 6), c.cost))
    return result


# m/s^2: zero-mean prior on the accelerometer bias. Wide enough that the data decide for real MEMS turn-on biases
# (EuRoC ADIS16448: 0.1-0.3 m/s^2 per axis; the window stage removes only the along-gravity part): at 0.1 the prior
# shrank a 0.2 m/s^2 bias by 10-20 % on exact-IMU windows (ROBUST_FINDINGS F2), at 0.3 by ~1-4 % (1e-3..5e-4 rad
# bearings). Not wider: tilt and horizontal bias trade on short windows of near-constant attitude, and the linear
# ``bias`` method at 0.5 put 22 % speed / 26 deg pitch errors into single-room windows (0.3: flagged as
# ``implausible_bias`` instead). The Kalibr noise model the window carries has densities and random walks only
# (no turn-on bias), so this is a documented default, not derived from the rig.
BIAS_PRIOR_SIGMA = 0.3
# window diagnostics (per agent, suffix ``_1``) that describe the window stage's static accelerometer estimate:
# the segment's mean specific force in B (its direction u: the bias along u was measured), its length and middle
STATIC_DIAGNOSTICS = ("static_accel_mean", "static_duration_s", "static_mid_ns")


def accel_bias_prior(window: SingleWindow, turn_on_sigma: float | None = BIAS_PRIOR_SIGMA) -> BiasPrior:
    """The accelerometer-bias prior of a window: zero-mean on the residual bias (what the window stage left), with
    ``turn_on_sigma`` (m/s^2) on every axis, except along gravity when the window stage measured that component.

    With ``accel=static`` (``bias_source_1``) and the static segment in the diagnostics (``STATIC_DIAGNOSTICS``:
    mean specific force ``m`` in B, duration ``T``, middle ``t_s``), the component along ``u = m / |m|`` was
    subtracted, ``(|m| - g) u``; what is left of it is the white noise of the segment's mean and the bias walk
    since, ``sigma_u^2 = sigma_a^2 / T + q_a |t_A - t_s|`` (Kalibr density and random walk of the window's noise
    model), and across ``u`` the turn-on bias plus the same walk. The covariance ``sigma_x^2 (I - u u^T) +
    sigma_u^2 u u^T`` (in B, the bias is body-fixed). Otherwise (no static estimate, ``given``, ``single``, or a
    windows table without the static segment) ``turn_on_sigma`` on every axis: the component along gravity is
    then not known better than the rest. None when ``turn_on_sigma`` is None (no prior)."""
    if turn_on_sigma is None:
        return None
    diag = window.diagnostics or {}
    if "accel=static" not in str(diag.get("bias_source_1") or ""):
        return turn_on_sigma
    mean, duration, mid_ns = (diag.get(f"{k}_1") for k in STATIC_DIAGNOSTICS)
    if mean is None or duration is None or mid_ns is None or not float(duration) > 0:
        return turn_on_sigma
    m = np.asarray(mean, dtype=float).reshape(3)
    if not np.all(np.isfinite(m)) or np.linalg.norm(m) == 0:
        return turn_on_sigma
    u = m / np.linalg.norm(m)
    noise = window.noise
    walk_var = noise.accel_random_walk ** 2 * abs(int(window.t_start_ns) - int(mid_ns)) * 1e-9
    along_var = noise.accel_noise_density ** 2 / float(duration) + walk_var
    across_var = float(turn_on_sigma) ** 2 + walk_var
    uu = np.outer(u, u)
    return across_var * (np.eye(3) - uu) + along_var * uu
# m/s^2: |b_a| beyond which an estimate is reported as ``implausible_bias`` (not ok): ~3x the largest MEMS turn-on
# bias above, ~3 prior sigmas; an estimate this large is the linear system trading gravity / scale for bias.
MAX_PLAUSIBLE_ACCEL_BIAS = 1.0


def minimal_case(sys: SingleSystem) -> bool:
    """Theorem 1's minimal cases (one structural null direction, two solutions): the QR/SVD path."""
    k = len(sys.used_features)
    need = (6 if k == 1 else 4) if sys.with_bias else (4 if k == 1 else 3)  # property 13 (measured) / theorem 1
    return sys.n_images <= need or 2 * len(sys.mu) < 3 * k + sys.m


def _solve_pass(sys: SingleSystem, weights: Array, gravity: float, constrain_gravity: bool,
                bias_prior_sigma: BiasPrior, fast: bool, diagnostics: bool = True) -> LinearResult:
    """One weighted solve: normal equations when well conditioned, else the QR/SVD path."""
    if fast:
        res = (solve_constrained_fast(sys, weights, gravity, bias_prior_sigma, diagnostics) if constrain_gravity
               else solve_unconstrained_fast(sys, weights, bias_prior_sigma, diagnostics))
        if res is not None:
            return res
    solver = solve_gravity_constrained if constrain_gravity else solve_unconstrained
    return solver(reduce_system(sys, weights, bias_prior_sigma), gravity)


def solve_linear(sys: SingleSystem, gravity: float, constrain_gravity: bool, reweight: int = 2,
                 bias_prior_sigma: BiasPrior = BIAS_PRIOR_SIGMA, fast: bool = True) -> LinearResult:
    """Closed form (``constrain_gravity=False``) or |chi| = g exactly, with ``reweight`` depth passes.

    ``fast``: the normal equations (:func:`normal_equations`, one Cholesky factorization per pass), with the
    QR/SVD path (:func:`reduce_system`) for the minimal cases and near-singular systems; ``fast=False``: always
    the QR/SVD path (same estimator, the reference).

    With the bias, a quadrotor's nearly constant attitude makes ``chi`` and ``b_a`` nearly collinear
    (``G ~ t^2/2 I``): without a prior the minimizer can flip gravity and put ``2 g`` into the bias.
    """
    fast = fast and not minimal_case(sys)
    result = _solve_pass(sys, depth_weights(sys, None), gravity, constrain_gravity, bias_prior_sigma, fast,
                         reweight == 0)
    for i in range(reweight):
        if not result.candidates or len(result.candidates) > 1:
            break  # minimal cases are exact solutions of the equations: weights do not change them
        best = result.candidates[0]
        lam, ang = ray_geometry(sys, best.features, best.y)
        again = _solve_pass(sys, depth_weights(sys, lam, ang), gravity, constrain_gravity, bias_prior_sigma, fast,
                            i == reweight - 1)
        if not again.candidates:
            break
        result = again
    return score_candidates(sys, result)


def state_at_reference(window: SingleWindow, sys: SingleSystem, features_n: Array, y: Array
                       ) -> tuple[Array, Array, Array, Array | None]:
    """(features (K,3) in B at t_ref with NaN rows for dropped features, V, chi, b_a) from the N unknowns.

    With the bias the reference preintegration is corrected too: ``vel_ref - H_ref b_a``,
    ``beta_ref - G_ref b_a`` (the measured integrals contain the bias).
    """
    ref: Preintegrated = window.reference
    c = ref.rot_1[0]
    t = float(ref.times[0])
    v_a, chi_a = y[0:3], y[3:6]
    beta, vel = ref.beta_1[0].copy(), ref.vel_1[0].copy()
    bias = None
    if sys.with_bias:
        bias = y[6:9]
        beta = beta - sys.g_ref @ bias
        vel = vel - sys.h_ref @ bias
    displacement = v_a * t + 0.5 * chi_a * t * t + beta
    feats = np.full((sys.n_features, 3), np.nan)
    feats[sys.used_features] = (features_n - displacement) @ c
    return feats, c.T @ (v_a + chi_a * t + vel), c.T @ chi_a, bias
