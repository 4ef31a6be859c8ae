"""The paper's closed-form solution C (Martinelli, Oliva, Mourrain, RA-L 2019): the linear system
Sigma_Lin by least squares, R_A projected onto SO(3), then xi_A, eta_A re-solved.

Sigma_Lin stacks, in the unknowns ``(xi_A, eta_A, vec R_A, lambda_1..n)`` (15 + n):

- eq. 7, one per camera-1 bearing:  ``lambda_j mu_j - xi_A - eta_A t_j - R_A u_j = -v_j``
- eq. 9, one per synchronized pair: ``R_A nu_j = -mu_j``

(``u_j``, ``v_j``: see coop_common; with zero lever arms ``u_j = beta_2(t_j)``, ``v_j = beta_1(t_j)``).
:func:`dense_sigma_lin` / :func:`solve_linear_dense` build and solve that (3n + 3m) x (15 + n) matrix
exactly as the paper writes it (the faithful reference, ``numpy.linalg.lstsq``). :func:`solve_linear`
computes the *same* least-squares estimate (tests/test_coop_linear.py checks it to 1e-10) without it:

1. **lambda eliminated analytically.** For unit ``mu_j`` the optimal ``lambda_j`` is ``mu_j^T a_j``
   (``a_j = xi_A + eta_A t_j + R_A u_j - v_j``), which leaves ``|P_j a_j|^2`` with ``P_j = I - mu_j mu_j^T``
   (the projection onto the plane orthogonal to the bearing: two equations, no lambda).
2. **15 x 15 normal equations by sums.** Write the unknowns as the 3 x 5 matrix ``X = [xi_A, eta_A, R_A]``
   and ``phi_j = (1, t_j, u_j)``: ``a_j = X phi_j - v_j``. With ``x = vec(X)`` (row-major) the normal
   matrix is ``sum_j P_j (x) phi_j phi_j^T = I3 (x) G - W^T W`` with ``G = sum phi phi^T`` (5 x 5) and
   ``W_j = vec(mu_j phi_j^T)`` (a row of 15); the right-hand side is ``vec(sum_j (P_j v_j) phi_j^T)``.
   Eq. 9 adds ``psi_j = (0, 0, nu_j)`` with ``P = I``: ``G += psi psi^T``, rhs ``-= mu psi^T``.
   Times and ``u_j`` are centred first (``xi' = xi_A + eta_A tbar + R_A ubar``: an exact change of
   variables) and the matrix is Jacobi-equilibrated, so the normal equations lose little accuracy.
3. R_A projected onto SO(3) (SVD), then ``(xi', eta_A)`` re-solved with R_A fixed from the 6 x 6
   sub-block of the same normal matrix (eq. 7 rows only, unweighted, as in the paper).

Speed: :func:`solve_linear` takes a one-pass path (:func:`_lean_solution`, about 80 numpy / LAPACK calls,
no Python loop over bearings or cameras) straight from the window's arrays: camera 1's and camera 2's features,
the eq.-9 pairs and the reference time laid out feature-major in one array, the normal matrix of step 2 from two
small Gram matrices, one equilibrated Cholesky factor (whose leading 6 x 6 block also solves step 3), a 3 x 3 SVD,
then one product giving every predicted ray of both cameras, xi_A and the state at t_ref, from which the residual
angles, the scale signal and the statuses follow. Windows that need trimming, a ``model_error`` /
``inconsistent`` status or the QR path go to :func:`solve_linear_general` (:func:`closed_form_c`,
:func:`trim_outliers`, coop_common.finish); tests/test_coop_linear.py checks that both give the same
:class:`Solution`. :func:`closed_form_c_core` (the same estimate from CameraRows, the fewest numpy calls) serves the
trimming passes.

Diagnostics come from the same small matrices: ``condition_number`` = ``sqrt(1 / rcond)`` of the
Cholesky factor of the equilibrated, centred 15 x 15 normal matrix (LAPACK ``dpocon``, a 1-norm
estimate: the condition number of the equilibrated Sigma_Lin with lambda eliminated, within a
factor ~4 of the 2-norm one); residual RMS (bearing angles, both cameras) and the Property 1 scale
signal-to-noise are computed by :func:`coop_common.finish`.

The rows are *unweighted* as in the paper, which is what makes this estimate collapse toward zero
scale under noise (DESIGN.md pitfalls): it is the faithful baseline, not the recommended method.

Robustness (sample data: wrong tag pairings): with ``reject_outliers`` (the default of the ``linear``
method), and only when C's residual RMS is beyond ``MAX_RESIDUAL_SCALE`` x the noise (the window
would be ``inconsistent``), up to ``OUTLIER_PASSES`` trimming passes follow: bearings of either camera
whose angular residual exceeds ``OUTLIER_K`` robust noise scales (median absolute residual / 0.6745,
never below the stated sigma) are dropped and C is solved again on the rest (:func:`trim_outliers`).
On windows consistent with the noise nothing changes (the benchmarks' ``linear`` is the paper's C);
the count is in ``extra['outliers']``. It copes with a few percent of gross outliers: beyond that the
unweighted C is too far off for its own residuals to tell them (ml is the robust method).

Exactness: noise-free windows are solved exactly when the model holds: lever arms on camera 1 are
linear and modelled; eq. 9 assumes the two rays of a synchronized pair are antiparallel, which is
exact only with zero lever arms / camera offsets, so with lever arms this method is exact only for
one camera (or when synchronized pairs are dropped).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
from scipy.linalg import lapack

from vifuse_cli.solvers.coop_common import (
    MAX_RESIDUAL_SCALE,
    SCALE_SNR_MIN,
    Array,
    CameraRows,
    _sigma_vector,
    camera_rows,
    cholesky_solve,
    consistency_status,
    count_status,
    det3,
    finish,
    has_lever_arms,
    imu_motion_status,
    imu_variance_coefficients,
    median,
    project_rotation,
    projected_normal,
    residual_terms,
    solve_translation,
    tangent_basis,
)
from vifuse_cli.solvers.problem import CoopWindow, Solution

try:  # einsum without its Python wrapper (numpy >= 2; the same function np.einsum calls)
    from numpy._core.multiarray import c_einsum as _c_einsum
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core.multiarray import c_einsum as _c_einsum

BATCH_CHUNK = 1024  # windows per numpy pass in solve_linear_batch
COND_MAX = 1e7  # equilibrated Sigma_Lin; beyond this the scale direction is numerically null (Property 1)
MIN_CAMERA1_BEARINGS = 8  # 2 independent equations per projected eq. 7 row: 2n >= 15
OUTLIER_K = 5.0  # robust noise scales beyond which a bearing is rejected
OUTLIER_PASSES = 4  # rejection passes at most (each re-solves C on the kept bearings)
MAD_TO_SIGMA = 0.6745  # median |N(0,1)|
# the normal equations lose about eps / rcond: below this reciprocal condition (errors > ~1e-10) the same
# least squares is solved by QR of the explicit projected rows instead (typical of one-camera windows)
QR_BELOW_RCOND = 1e-6

# x = vec(X) (row-major, X = [xi, eta, R] 3x5) -> theta = (xi, eta, vec R): the usual unknown order
X_TO_THETA = np.array([0, 5, 10, 1, 6, 11, 2, 3, 4, 7, 8, 9, 12, 13, 14])
_Y = np.array([0, 1, 5, 6, 10, 11])  # (xi, eta) entries of x, order (xi_0, eta_0, xi_1, eta_1, ...)
_R = np.array([2, 3, 4, 7, 8, 9, 12, 13, 14])  # vec R entries of x (row-major R)


def centred_features(times: Array, u: Array) -> tuple[Array, Array, Array]:
    """``phi_j = (1, t_j - tbar, u_j - ubar)`` (..., n, 5), tbar (...), ubar (..., 3)."""
    tbar = times.mean(axis=-1)
    ubar = u.mean(axis=-2)
    phi = np.empty(u.shape[:-1] + (5,))
    phi[..., 0] = 1.0
    phi[..., 1] = times - tbar[..., None]
    phi[..., 2:] = u - ubar[..., None, :]
    return phi, tbar, ubar


def projected_rows(mu: Array, phi: Array, v: Array, nu_sync: Array | None, mu_sync: Array | None) -> tuple[Array, Array]:
    """The projected rows themselves (one window): ``E_j^T (X phi_j - v_j)`` (2 per bearing, ``E_j`` an
    orthonormal basis of the plane normal to ``mu_j``) and eq. 9's 3 rows per pair, over ``vec(X)``."""
    basis_t = np.swapaxes(tangent_basis(mu), -1, -2)  # (n, 2, 3)
    n = mu.shape[0]
    a = (basis_t[:, :, :, None] * phi[:, None, None, :]).reshape(2 * n, 15)
    b = np.einsum("nia,na->ni", basis_t, v).reshape(2 * n)
    if nu_sync is not None and mu_sync is not None and len(nu_sync):
        m = len(nu_sync)
        rows = np.zeros((m, 3, 3, 5))
        for i in range(3):
            rows[:, i, i, 2:] = nu_sync
        a = np.concatenate([a, rows.reshape(3 * m, 15)])
        b = np.concatenate([b, -mu_sync.reshape(3 * m)])
    return a, b


def _qr_lstsq(a: Array, b: Array) -> Array:
    """Column-equilibrated least squares (LAPACK dgelsd, SVD based: minimum norm when rank deficient)."""
    scale = np.sqrt(np.einsum("ij,ij->j", a, a))
    scale = np.where(scale > 0, scale, 1.0)
    return np.linalg.lstsq(a / scale, b, rcond=None)[0] / scale


def normal_equations(mu: Array, times: Array, u: Array, v: Array, nu_sync: Array | None = None,
                     mu_sync: Array | None = None, weights: Array | None = None,
                     sync_weights: Array | None = None, features: bool = False) -> tuple:
    """Normal equations of Sigma_Lin with lambda eliminated, in the centred unknowns (module docstring).

    ``mu`` (..., n, 3) unit camera-1 directions in N1, ``times`` (..., n), ``u``/``v`` (..., n, 3);
    ``nu_sync``/``mu_sync`` (..., m, 3) the synchronized pairs (eq. 9); optional row ``weights`` (..., n)
    and ``sync_weights`` (..., m) (cost ``sum w^2 |...|^2``; None = 1, the paper's C). Returns
    ``(N, rhs, tbar, ubar)``: N (..., 15, 15) and rhs (..., 15) over ``vec([xi', eta, R])`` row-major,
    ``xi' = xi + eta tbar + R ubar``; with ``features`` also phi (:func:`centred_features`).
    """
    phi, tbar, ubar = centred_features(times, u)
    lead = mu.shape[:-2]
    normal, rhs = projected_normal(mu, phi, v, weights)
    if nu_sync is not None and mu_sync is not None and nu_sync.shape[-2] > 0:
        if sync_weights is not None:
            nu_sync = nu_sync * sync_weights[..., None]
            mu_sync = mu_sync * sync_weights[..., None]
        nu_t = np.swapaxes(nu_sync, -1, -2)
        gram = nu_t @ nu_sync
        blocks = normal.reshape(lead + (3, 5, 3, 5))
        for a in range(3):
            blocks[..., a, 2:, a, 2:] += gram
        rhs = rhs.reshape(lead + (3, 5))
        rhs[..., :, 2:] -= np.swapaxes(mu_sync, -1, -2) @ nu_sync
        rhs = rhs.reshape(lead + (15,))
    if features:
        return normal, rhs, tbar, ubar, phi
    return normal, rhs, tbar, ubar


def _uncentre(x: Array, tbar: float, ubar: Array, rot: Array) -> tuple[Array, Array]:
    """(xi_A, eta_A) from x (row-major [xi', eta, ...]) with ``xi = xi' - eta tbar - R ubar``."""
    eta = x[1::5].copy() if x.shape[0] == 15 else x[1::2].copy()
    xi_c = x[0::5] if x.shape[0] == 15 else x[0::2]
    return xi_c - eta * tbar - rot @ ubar, eta


def _sync_rows(window: CoopWindow, mu: Array) -> tuple[Array | None, Array | None]:
    _, rows2 = camera_rows(window)
    if rows2 is None or len(window.sync_pairs) == 0:
        return None, None
    pairs = window.sync_pairs
    return rows2.direction[pairs[:, 1]], mu[pairs[:, 0]]


def closed_form_c(mu: Array, times: Array, u: Array, v: Array, nu_sync: Array | None,
                  mu_sync: Array | None) -> tuple[Array, Array, Array, Array, float]:
    """One window's closed form C: (xi_A, eta_A, R_A projected, raw R_A, condition number).

    Rank-deficient Sigma_Lin (Property 1): the minimum-norm least squares, condition number inf.
    """
    normal, rhs, tbar, ubar, phi = normal_equations(mu, times, u, v, nu_sync, mu_sync, features=True)
    try:
        x, rcond = cholesky_solve(normal, rhs)
    except np.linalg.LinAlgError:  # rank deficient (Property 1): the minimum-norm least squares
        x, rcond = np.zeros(15), 0.0
    rows = None
    if rcond < QR_BELOW_RCOND:  # normal equations would lose ~1/rcond * eps: QR of the projected rows
        rows = projected_rows(mu, phi, v, nu_sync, mu_sync)
        x = _qr_lstsq(*rows)
    raw = x[_R].reshape(3, 3)
    rot = project_rotation(raw)
    # (xi', eta) with R fixed: the 6 x 6 sub-block (eq. 9 does not involve them: camera 1 only)
    rhs6 = rhs[_Y] - normal[np.ix_(_Y, _R)] @ rot.ravel()
    try:
        y, rcond6 = cholesky_solve(normal[np.ix_(_Y, _Y)], rhs6)
    except np.linalg.LinAlgError:
        y, rcond6 = np.zeros(6), 0.0
    if rcond6 < QR_BELOW_RCOND:
        a, b = rows if rows is not None else projected_rows(mu, phi, v, None, None)
        n2 = 2 * len(mu)
        y = _qr_lstsq(a[:n2, _Y], b[:n2] - a[:n2, _R] @ rot.ravel())
    xi, eta = _uncentre(y, float(tbar), ubar, rot)
    cond = float(np.sqrt(1.0 / rcond)) if rcond > 0 else float("inf")
    return xi, eta, rot, raw, cond


# ---- lean core (one window, arrays in / arrays out, the fewest numpy calls) -------------------------------
# Unknowns ``Y = [xi', eta, R, -I3]`` (3 x 8) and features ``f_j = (1, t_j - tbar, u_j - ubar, v_j)``: the
# projected eq.-7 residual of bearing j is ``P_j Y f_j`` and eq. 9's is ``Y psi_j`` with
# ``psi_j = (0, 0, nu_j, -mu_j)``. Over ``vec(Y)`` (row-major, index 8 a + k) the Gram matrix of all of them is
# ``I3 (x) F^T F - W^T W`` (``F`` the features and psi stacked, ``W_j = vec(mu_j f_j^T)``, camera-1 rows
# only): one 24 x 24 matrix whose rows / columns of (xi', eta, R) are the 15 x 15 normal matrix and whose
# columns of the -1 entries of -I3 (k = 5, 6, 7 of rows a = 0, 1, 2), summed, are the right-hand side.
# _SEL picks both at once, in the order (xi'_0..2, eta_0..2, R row-major) then the three -I3 columns.
_SEL_ROWS = np.array([0, 8, 16, 1, 9, 17, 2, 3, 4, 10, 11, 12, 18, 19, 20])
_SEL = _SEL_ROWS[:, None] * 24 + np.concatenate([_SEL_ROWS, [5, 14, 23]])[None, :]  # flat indices (15, 18)
_EYE3_KRON = np.eye(3)[:, None, :, None]
#: the 6 x 6 (xi', eta) block is re-checked by its own dpocon only when the full system's reciprocal condition
#: is below this (a principal sub-block is never worse conditioned than the whole in the 2-norm; the margin
#: covers the 1-norm estimates of both)
_SUBBLOCK_RCOND_CHECK = 1e-3
_dpotrf, _dpotrs, _dpocon, _dgesdd, _dposv = lapack.dpotrf, lapack.dpotrs, lapack.dpocon, lapack.dgesdd, lapack.dposv


def closed_form_c_core(mu: Array, times: Array, u: Array, v: Array, nu_sync: Array | None = None,
                       mu_sync: Array | None = None) -> tuple[Array, Array, Array, Array, float]:
    """The closed form C of one window with the fewest numpy calls: the estimate of :func:`closed_form_c`.

    Same arguments and returns ``(xi_A, eta_A, R_A projected, raw R_A, condition number)``; the same
    least squares, centring, Jacobi equilibration and ``dpocon`` condition estimate, assembled as one
    Gram matrix (see the comment above) and solved by one Cholesky factorization, whose leading 6 x 6
    block also solves the (xi', eta) re-solve with R_A fixed. No Python loop over bearings; about 35
    numpy / LAPACK calls in all. Windows whose normal equations are ill-conditioned (``QR_BELOW_RCOND``)
    or not positive definite go to :func:`closed_form_c` (QR of the explicit rows).
    """
    n = mu.shape[0]
    m = 0 if nu_sync is None else nu_sync.shape[0]
    f = np.empty((n + m, 8))
    f[:n, 0] = 1.0
    f[:n, 1] = times
    f[:n, 2:5] = u
    means = (f[:n, 0] / n) @ f[:n, 1:5]  # (tbar, ubar)
    f[:n, 1:5] -= means
    f[:n, 5:] = v
    if m:
        f[n:, :2] = 0.0
        f[n:, 2:5] = nu_sync
        np.negative(mu_sync, out=f[n:, 5:])
    w_rows = (mu[:, :, None] * f[:n, None, :]).reshape(n, 24)
    gram = (_EYE3_KRON * (f.T @ f)[None, :, None, :]).reshape(24, 24) - w_rows.T @ w_rows
    sel = gram.take(_SEL)
    normal = sel[:, :15]
    rhs = np.add.reduce(sel[:, 15:], 1)
    d = normal.diagonal() ** -0.5
    scaled = normal * (d[:, None] * d)
    factor, info = _dpotrf(scaled)
    if info != 0:
        return closed_form_c(mu, times, u, v, nu_sync, mu_sync)
    rcond = _dpocon(factor, np.abs(scaled).sum(0).max())[0]
    if rcond < QR_BELOW_RCOND:
        return closed_form_c(mu, times, u, v, nu_sync, mu_sync)
    x = _dpotrs(factor, rhs * d)[0] * d
    raw = x[6:].reshape(3, 3)
    left, _, right, info = _dgesdd(raw)
    if info != 0:
        return closed_form_c(mu, times, u, v, nu_sync, mu_sync)
    if det3(left) * det3(right) < 0:  # not det(raw): its sign is rounding noise near rank 2
        left[:, 2] = -left[:, 2]
    rot = left @ right
    factor6 = factor[:6, :6]
    if rcond < _SUBBLOCK_RCOND_CHECK and _dpocon(factor6, np.abs(scaled[:6, :6]).sum(0).max())[0] < QR_BELOW_RCOND:
        return closed_form_c(mu, times, u, v, nu_sync, mu_sync)
    d6 = d[:6]
    y = _dpotrs(factor6, (rhs[:6] - normal[:6, 6:] @ rot.reshape(9)) * d6)[0] * d6
    eta = y[3:]
    xi = y[:3] - eta * means[0] - rot @ means[1:]
    return xi, eta, rot, raw, float(rcond ** -0.5)


# ---- one-pass lean path of solve_linear (the fewest numpy calls, from the window's own arrays) ------------
# The lean call keeps everything per bearing in two feature-major arrays (one column per "point"):
# ``X`` (11 rows): 0:3 v (the vector the ray subtracts), 3:6 u (the vector R_A multiplies), 6 t, 7 one, 8:11 the
# measured direction (mu for camera 1; -R_A nu for camera 2 once R_A is known). Columns: 0 (vel_1, vel_2, 1, 0)
# at t_ref, 1:4 (0, columns of C_2(t_ref), 0, 0), 4 (beta_1, beta_2, t_ref, 1) at t_ref, 5 (0, 0, 0, 1), then
# camera 2's m bearings (z, w, t, 1), camera 1's n bearings (v, u, t, 1) and the p synchronized pairs
# (mu_i, -nu_j, 0, 0) (eq. 9). Columns 4 .. camera 1 are centred (u - ubar, t - tbar: an exact change of
# variables). ``W`` (16 x n, camera 1): ``mu_a (u_b, t, 1)`` for a = 0..2, then ``s = mu . v``.
# Then, with ``Y = [-I3, R_A, eta_A, xi'] (3 x 8)``:
# * two Gram matrices (X's camera-1 and pair columns, 8 x 8; W's, 16 x 16) hold the 15 x 15 normal matrix
#   ``I3 (x) G - W^T W`` and its right-hand side (module docstring); _IDX_X / _IDX_W / _MASK_X pick them;
# * ``Y @ X[:8]`` (one product) is every predicted ray of both cameras, xi_A, xi and V at t_ref and
#   R_A C_2(t_ref): residual angles, RMS, the scale signal and the state at t_ref follow by whole-array
#   operations, without a pass per camera.
def _x_row(k: str | tuple) -> int:
    return 7 if k == "one" else 6 if k == "t" else 3 + k[1]


def _w_row(a: int, k: str | tuple) -> int:
    return 5 * a + (4 if k == "one" else 3 if k == "t" else k[1])


_Q = [(a, "one") for a in range(3)] + [(a, "t") for a in range(3)] + [(a, ("u", b)) for a in range(3) for b in range(3)]
_IDX_X = np.zeros((15, 16), dtype=np.intp)  # flat indices into the 8 x 8 Gram of X: G[phi_k, phi_k'], G[v_a, phi_k]
_IDX_W = np.zeros((15, 16), dtype=np.intp)  # flat indices into the 16 x 16 Gram of W: (W^T W)[q, q'], (W^T s)[q]
_MASK_X = np.zeros((15, 16))  # delta_aa' (the I3 (x) G structure), 1 for the right-hand side
for _q, (_a, _k) in enumerate(_Q):
    for _q2, (_a2, _k2) in enumerate(_Q):
        _IDX_X[_q, _q2] = 8 * _x_row(_k) + _x_row(_k2)
        _IDX_W[_q, _q2] = 16 * _w_row(_a, _k) + _w_row(_a2, _k2)
        _MASK_X[_q, _q2] = float(_a == _a2)
    _IDX_X[_q, 15] = 8 * _a + _x_row(_k)
    _IDX_W[_q, 15] = 16 * _w_row(_a, _k) + 15
    _MASK_X[_q, 15] = 1.0
_NEG_EYE3 = -np.eye(3)
_ZEROS_3X3, _ZEROS_3X1 = np.zeros((3, 3)), np.zeros((3, 1))
_REF_T_ONE = np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0, 1.0]])  # rows t, one of columns 0:6
_INV_N: dict[int, Array] = {}  # read-only vectors 1/n (n,), by n: the camera-1 means as one product


def _mean_vector(n: int) -> Array:
    vec = _INV_N.get(n)
    if vec is None:
        if len(_INV_N) > 64:
            _INV_N.clear()
        vec = _INV_N[n] = np.full(n, 1.0 / n)
        vec.flags.writeable = False
    return vec


def _mean_tag_list(obs) -> list[float]:
    """:func:`coop_common._mean_tag` as a list (the same sums, in Python: a handful of tags)."""
    rows = np.asarray(obs.target_tags, dtype=float).reshape(-1, 3).tolist()
    k = len(rows)
    if not k:
        return [0.0, 0.0, 0.0]
    return [sum(r[0] for r in rows) / k, sum(r[1] for r in rows) / k, sum(r[2] for r in rows) / k]


def _median_1d(values: Array) -> float:
    """coop_common.median of a fresh 1-d array (sorted in place: no copy, no wrapper)."""
    values.sort()
    k = values.shape[0]
    return float(0.5 * (values[(k - 1) // 2] + values[k // 2])) if k else float("nan")


def _lean_solution(window: CoopWindow, start: float) -> Solution | None:
    """:func:`solve_linear`'s Solution by one pass over ``X`` and ``W`` (see the comment above), or None when
    the window needs the general path (normal equations ill-conditioned or not positive definite, residual
    not finite or beyond ``MAX_RESIDUAL_SCALE`` x the noise: trimming, model_error / inconsistent)."""
    cam1, cam2 = window.cam1, window.cam2
    imu1 = cam1.imu
    t1 = imu1.times
    n = t1.shape[0]
    m = 0 if cam2 is None else cam2.bearings.shape[0]
    pairs = window.sync_pairs
    p = pairs.shape[0] if m else 0
    c1 = np.asarray(cam1.camera_centre, dtype=float)
    c1l = c1.tolist()
    m2l = _mean_tag_list(cam1)
    lever = any(c1l) or any(m2l)
    if cam2 is not None:
        c2 = np.asarray(cam2.camera_centre, dtype=float)
        c2l = c2.tolist()
        m1l = _mean_tag_list(cam2)
        lever = lever or any(c2l) or any(m1l)
    c_2 = 6  # camera 2's first column
    c_1 = c_2 + m  # camera 1
    c_p = c_1 + n  # pairs
    ref = window.reference
    x = np.empty((11, c_p + p))
    x[0:3, 0:6] = np.concatenate((ref.vel_1.T, _ZEROS_3X3, ref.beta_1.T, _ZEROS_3X1), axis=1)
    x[3:6, 0:6] = np.concatenate((ref.vel_2.T, ref.rot_2[0], ref.beta_2.T, _ZEROS_3X1), axis=1)
    x[6:8, 0:6] = _REF_T_ONE
    x[6, 4] = ref.times[0]
    x[7, c_2:c_p] = 1.0
    x[6, c_1:c_p] = t1
    lever_v = lever_u = None  # camera 1's R_1 c_1 and R_2 m_2 (3, n), when not zero
    if any(c1l):
        lever_v = imu1.rot_1.reshape(-1, 3).dot(c1).reshape(n, 3).T
        np.add(imu1.beta_1.T, lever_v, out=x[0:3, c_1:c_p])
    else:
        x[0:3, c_1:c_p] = imu1.beta_1.T
    if any(m2l):
        lever_u = imu1.rot_2.reshape(-1, 3).dot(np.array(m2l)).reshape(n, 3).T
        np.add(imu1.beta_2.T, lever_u, out=x[3:6, c_1:c_p])
    else:
        x[3:6, c_1:c_p] = imu1.beta_2.T
    mu = x[8:11, c_1:c_p]
    _c_einsum("nij,nj->in", imu1.rot_1, cam1.bearings, out=mu)
    if m:
        imu2 = cam2.imu
        x[6, c_2:c_1] = imu2.times
        if any(m1l):
            np.add(imu2.beta_1.T, imu2.rot_1.reshape(-1, 3).dot(np.array(m1l)).reshape(m, 3).T, out=x[0:3, c_2:c_1])
        else:
            x[0:3, c_2:c_1] = imu2.beta_1.T
        if any(c2l):
            np.add(imu2.beta_2.T, imu2.rot_2.reshape(-1, 3).dot(c2).reshape(m, 3).T, out=x[3:6, c_2:c_1])
        else:
            x[3:6, c_2:c_1] = imu2.beta_2.T
        nu_neg = _c_einsum("nij,nj->in", imu2.rot_2, np.negative(cam2.bearings))
        if p:
            x[0:3, c_p:] = mu.take(pairs[:, 0], axis=1)
            x[3:6, c_p:] = nu_neg.take(pairs[:, 1], axis=1)
            x[6:8, c_p:] = 0.0
    means = x[3:7, c_1:c_p].dot(_mean_vector(n))  # (ubar, tbar)
    x[3:7, 4:c_p] -= means[:, None]
    w = np.empty((16, n))
    np.multiply(mu[:, None, :], x[None, 3:8, c_1:c_p], out=w[:15].reshape(3, 5, n))
    _c_einsum("in,in->n", mu, x[0:3, c_1:c_p], out=w[15])
    xg = x[0:8, c_1:]
    gram_x = xg @ xg.T
    block = gram_x.take(_IDX_X)
    block *= _MASK_X
    block -= w.dot(w.T).take(_IDX_W)
    normal = block[:, :15]
    rhs = block[:, 15]
    diagonal = normal.diagonal()
    if not diagonal.min() > 0.0:  # an unknown no row constrains (one camera: camera 2's columns): general path
        return None
    d = diagonal ** -0.5
    scaled = normal * (d[:, None] * d)
    factor, sol, info = _dposv(scaled, rhs * d)  # (upper factor, solution of the equilibrated system)
    if info != 0:
        return None
    rcond = _dpocon(factor, max(np.add.reduce(np.abs(scaled), 0).tolist()))[0]
    if not rcond >= QR_BELOW_RCOND:
        return None
    sol *= d
    raw = sol[6:].reshape(3, 3)
    left, sv, right, info = _dgesdd(raw)
    if info != 0:
        return None
    s0, s1, s2 = sv.tolist()
    if det3(left) * det3(right) < 0:  # not det(raw): its sign is rounding noise near rank 2
        left[:, 2] = -left[:, 2]
        s2 += 1.0
    else:
        s2 -= 1.0
    rot = left.dot(right)
    factor6 = factor[:6, :6]
    if (rcond < _SUBBLOCK_RCOND_CHECK
            and _dpocon(factor6, max(np.add.reduce(np.abs(scaled[:6, :6]), 0).tolist()))[0] < QR_BELOW_RCOND):
        return None
    d6 = d[:6]
    y = _dpotrs(factor6, (rhs[:6] - normal[:6, 6:].dot(rot.reshape(9))) * d6)[0] * d6
    rays = np.concatenate((_NEG_EYE3, rot, y.reshape(2, 3)[::-1].T), axis=1).dot(x[0:8, :c_p])
    if m:  # camera 2's measured direction in N1: -R_A nu, next to camera 1's mu
        np.matmul(rot, nu_neg, out=x[8:11, c_2:c_1])
    r = rays[:, c_2:]
    dist = np.sqrt(_c_einsum("in,in->n", r, r))
    chord = r / dist
    chord -= x[8:11, c_2:c_p]
    half = _c_einsum("in,in->n", chord, chord)
    half *= 0.25
    np.sqrt(half, out=half)
    np.arcsin(half, out=half)
    count = n + m
    res = 2.0 * math.sqrt(float(half.dot(half)) / count)
    if not math.isfinite(res):  # non-finite estimate, or a chord beyond 2 by rounding: the general path
        return None
    sig1 = _sigma_vector(cam1)
    sigma_med = _median_1d(np.concatenate((sig1, _sigma_vector(cam2))) if m else sig1.copy())
    if not (sigma_med <= 0 or res / (math.sqrt(2.0) * sigma_med) <= MAX_RESIDUAL_SCALE):
        return None
    mean_dist = float(dist[m:].dot(_mean_vector(n)))
    nonaffine_m = None
    if mean_dist < 1e-6:  # collapsed to zero scale: no signal (coop_common.scale_signal)
        snr = signal = 0.0
    else:
        # R_A beta_2 - beta_1 at the camera-1 times up to an affine function of t: the camera-1 rays without
        # their lever-arm terms (R_A R_2 m_2 - R_1 c_1); its residual from the affine fit in (t - tbar, 1)
        disp = r[:, m:]
        if lever_v is not None:
            disp = disp + lever_v
        if lever_u is not None:
            disp = disp - rot.dot(lever_u)
        basis = x[6:8, c_1:c_p]
        coef = disp.dot(basis.T)
        coef /= gram_x.diagonal()[6:8]  # (sum (t - tbar)^2 > 0: rcond passed, n): pair columns have t = 1 = 0
        disp = disp - coef.dot(basis)
        disp = disp.reshape(-1)
        nonaffine_m = math.sqrt(float(disp.dot(disp)) / n) if n >= 3 else 0.0
        signal = nonaffine_m / max(mean_dist, 1e-12)
        snr = signal / (max(_median_1d(sig1.copy()), 1e-12) / math.sqrt(count))
    cond = float(rcond ** -0.5)
    info = {"lever_arms": bool(lever), "outliers": 0,
            "r_orthonormality": math.sqrt((s0 - 1.0) ** 2 + (s1 - 1.0) ** 2 + s2 * s2),
            "solve_us": 0.0, "method": "linear", "xi_a": rays[:, 5].copy(), "eta_a": y[3:], "rot_a": rot,
            "scale_snr": snr, "scale_signal_rad": signal}
    if not cond < COND_MAX:
        status = f"no_relative_acceleration: Sigma_Lin condition number {cond:.2g} (Property 1)"
    elif snr < SCALE_SNR_MIN:
        status = f"no_relative_acceleration: scale SNR {snr:.2g} (Property 1)"
    else:  # coop_common.imu_motion_snr with imu_error_rad(window, 1) in closed form
        a3, a5, a7 = imu_variance_coefficients(window)
        t2 = t1 * t1
        poly = t2 * a7
        poly += a5
        poly *= t2
        poly += a3
        t2 *= t1
        noise_m = math.sqrt(float(poly.dot(t2)) / n)  # t^3 (a3 + t^2 (a5 + a7 t^2)), as imu_error_rad
        if not noise_m > 0:
            info["imu_motion_snr"], imu_signal = float("inf"), float("nan")
        else:
            info["imu_motion_snr"], imu_signal = nonaffine_m / noise_m, nonaffine_m
        status = imu_motion_status(info["imu_motion_snr"], imu_signal)
    state = ref.rot_1[0].T.dot(rays[:, 0:5])  # (V, R_A C_2(t_ref), xi) at t_ref, in B1
    info["solve_us"] = (time.perf_counter() - start) * 1e6
    if status is not None:  # the scale is not trustworthy; R still is
        return Solution(status=status, rotation=state[:, 1:4], candidate_costs=[res], residual_rms_rad=res,
                        condition_number=cond, extra=info)
    return Solution(status="ok", position=state[:, 4], velocity=state[:, 0], rotation=state[:, 1:4],
                    candidate_costs=[res], residual_rms_rad=res, condition_number=cond, extra=info)


def _linear_count_status(window: CoopWindow) -> str | None:
    """``too_few_bearings: ...`` when the window has too few bearings for Sigma_Lin: the shared count, and
    camera 1 alone must carry ``MIN_CAMERA1_BEARINGS`` unless three synchronized pairs fix R."""
    status = count_status(window)
    if status is None and len(window.cam1) < MIN_CAMERA1_BEARINGS and len(window.sync_pairs) < 3:
        status = f"too_few_bearings: {len(window.cam1)} camera-1 bearings (need {MIN_CAMERA1_BEARINGS})"
    return status

def solve_linear(window: CoopWindow, reject_outliers: bool = True) -> Solution:
    """The paper's closed form C: Sigma_Lin (eqs. 7 and 9) by unweighted least squares.

    Steps: solve the 15 + n unknowns (lambda eliminated exactly), project R_A onto SO(3) (SVD),
    re-solve (xi_A, eta_A, lambda) with R_A fixed by the same unweighted least squares, report the
    state at t_ref; with ``reject_outliers`` one rejection pass (module docstring). ``condition_number``
    is that of the column-equilibrated Sigma_Lin; ``extra`` holds ``r_orthonormality`` (Frobenius
    distance of the raw R_A from SO(3)), ``lever_arms`` and ``outliers`` (bearings rejected).

    Windows whose residual is consistent with the noise (no trimming, status decided by the condition
    number and the scale signal) take the one-pass path :func:`_lean_solution`; the others (trimming,
    ``model_error`` / ``inconsistent``, ill-conditioned, non-finite) the general one,
    :func:`solve_linear_general`. Both give the same :class:`Solution`.
    """
    start = time.perf_counter()
    status = _linear_count_status(window)
    if status is not None:
        return Solution(status=status, extra={"method": "linear"})
    sol = _lean_solution(window, start)
    if sol is not None:
        return sol
    return solve_linear_general(window, reject_outliers, start)


def _diagnostics(window: CoopWindow, rows1: CameraRows, rows2: CameraRows | None, xi: Array, eta: Array,
                 rot: Array) -> tuple[float, float, float, float, float | None] | None:
    """(residual RMS, mean camera-1 distance, scale SNR, scale signal, non-affine RMS of ``R_A beta_2 - beta_1`` in m
    or None when not computed) of a window in one vectorized pass, or None when the estimate is not finite or its
    residual RMS is beyond ``MAX_RESIDUAL_SCALE`` x the noise.

    The same quantities as coop_common.residual_terms, scale_signal and consistency_status (which
    :func:`solve_linear_general` uses): both cameras' rays at once (camera 2's measured direction
    ``-R_A nu_j`` compared with the unsigned ray), the chordal angle, the affine fit of
    ``R_A beta_2 - beta_1`` in closed form.
    """
    rot_t = rot.T
    n1 = len(rows1)
    if rows2 is None:
        times, o_rot, o_fix, meas = rows1.times, rows1.offset_rot, rows1.offset_fixed, rows1.direction
        sigma = rows1.sigma
    else:
        times = np.concatenate((rows1.times, rows2.times))
        o_rot = np.concatenate((rows1.offset_rot, rows2.offset_rot))
        o_fix = np.concatenate((rows1.offset_fixed, rows2.offset_fixed))
        meas = np.concatenate((rows1.direction, rows2.direction @ -rot_t))
        sigma = np.concatenate((rows1.sigma, rows2.sigma))
    ray = o_rot @ rot_t
    ray += xi
    ray += times[:, None] * eta
    ray -= o_fix
    dist = np.sqrt(np.add.reduce(ray * ray, 1))
    diff = ray / dist[:, None] - meas
    angles = 2.0 * np.arcsin(np.minimum(0.5 * np.sqrt(np.add.reduce(diff * diff, 1)), 1.0))
    res = float(np.sqrt(np.add.reduce(angles * angles) / angles.shape[0]))
    if not math.isfinite(res):  # a non-finite entry of xi, eta or R reaches every ray
        return None
    sigma_med = median(sigma)
    if not (sigma_med <= 0 or res / (np.sqrt(2.0) * sigma_med) <= MAX_RESIDUAL_SCALE):
        return None  # not consistent with the noise: trimming / model_error / inconsistent
    mean_dist = float(np.add.reduce(dist[:n1]) / n1)
    if mean_dist < 1e-6:  # collapsed to zero scale: no signal (coop_common.scale_signal)
        return res, mean_dist, 0.0, 0.0, None
    imu = window.cam1.imu
    disp = imu.beta_2 @ rot_t - imu.beta_1
    t1 = rows1.times
    tc = t1 - np.add.reduce(t1) / n1
    dc = disp - np.add.reduce(disp, 0) / n1
    slope = (tc @ dc) / max(float(tc @ tc), 1e-300)
    dc -= tc[:, None] * slope
    nonaffine_m = math.sqrt(float(np.add.reduce((dc * dc).reshape(-1))) / n1) if n1 >= 3 else 0.0
    signal = nonaffine_m / max(mean_dist, 1e-12)
    noise = max(median(rows1.sigma), 1e-12) / math.sqrt(max(angles.shape[0], 1))
    return res, mean_dist, signal / noise, signal, nonaffine_m


def solve_linear_general(window: CoopWindow, reject_outliers: bool = True, start: float | None = None,
                         state: tuple | None = None) -> Solution:
    """:func:`solve_linear` by the general path: :func:`closed_form_c`, :func:`trim_outliers`,
    coop_common.finish (every status). ``state`` = C's result when the caller has it already."""
    start = time.perf_counter() if start is None else start
    status = _linear_count_status(window)
    if status is not None:
        return Solution(status=status, extra={"method": "linear"})
    rows1, _ = camera_rows(window)
    if state is None:
        nu_s, mu_s = _sync_rows(window, rows1.direction)
        state = closed_form_c(rows1.direction, rows1.times, rows1.offset_rot, rows1.offset_fixed, nu_s, mu_s)
    xi, eta, rot_a, raw_r, cond = state
    extra = {"lever_arms": has_lever_arms(window), "outliers": 0}
    terms = None
    if reject_outliers:
        def resolve(sub: CoopWindow):
            if len(sub.cam1) < MIN_CAMERA1_BEARINGS:
                return None
            rows1s, _ = camera_rows(sub)
            nu_ss, mu_ss = _sync_rows(sub, rows1s.direction)
            return closed_form_c_core(rows1s.direction, rows1s.times, rows1s.offset_rot, rows1s.offset_fixed,
                                      nu_ss, mu_ss)

        window, state, extra["outliers"], terms = trim_outliers(window, (xi, eta, rot_a, raw_r, cond), resolve)
        xi, eta, rot_a, raw_r, cond = state
    extra["r_orthonormality"] = float(np.linalg.norm(raw_r - rot_a))
    status = None
    if not cond < COND_MAX:
        status = f"no_relative_acceleration: Sigma_Lin condition number {cond:.2g} (Property 1)"
    extra["solve_us"] = (time.perf_counter() - start) * 1e6
    return finish(window, xi, eta, rot_a, "linear", condition_number=cond, status=status, extra=extra, terms=terms)


def trim_outliers(window: CoopWindow, state: tuple, resolve, passes: int = OUTLIER_PASSES):
    """Iterative trimming: reject bearings beyond :func:`inlier_mask`, re-solve, repeat until the set is stable.

    ``state`` starts with (xi_A, eta_A, R_A); ``resolve(sub_window)`` returns a new state (or None to stop).
    Only windows whose residual RMS is beyond coop_common.MAX_RESIDUAL_SCALE x the noise are trimmed (on
    the others the method's own estimate is kept, e.g. the paper's C exactly). Every pass classifies
    *all* bearings of the original window (a rejected one may come back). Returns
    (window actually solved, state, number rejected, residual_terms of the final state on that window or None).
    """
    full, keep, terms = window, None, None
    for it in range(passes):
        terms = residual_terms(full, *state[:3])  # every bearing, rejected ones included
        if it == 0 and consistency_status(full, float(np.sqrt(np.mean(terms[0] ** 2)))) is None:
            return full, state, 0, terms  # consistent with the noise: the method's own estimate, untouched
        new_keep = inlier_mask(terms[0], full)
        if new_keep is None and keep is None:
            return full, state, 0, terms
        if new_keep is None:
            new_keep = np.ones(terms[0].shape, dtype=bool)
        if keep is not None and np.array_equal(new_keep, keep):
            break
        sub = drop_bearings(full, new_keep)
        new_state = resolve(sub)
        if new_state is None:
            break
        keep, state, window = new_keep, new_state, sub
    if keep is None:
        return full, state, 0, terms
    return window, state, int(np.sum(~keep)), None


def inlier_mask(angles: Array, window: CoopWindow, k: float = OUTLIER_K) -> Array | None:
    """Bearings (cameras 1 then 2) whose angular residual is within ``k`` robust noise scales; None if all are.

    Robust scale: the median absolute angle / 0.6745, floored at the median stated sigma (so noise-free or
    clean windows reject nothing). A 2-dof angle has median |r| ~ 1.18 sigma: the scale is conservative.
    """
    if angles.size == 0:
        return None
    sig = [np.asarray(c.sigma_rad, float).reshape(-1) for c in (window.cam1, window.cam2) if c is not None and len(c)]
    sigma = median(np.concatenate(sig)) if sig else 0.0
    scale = max(median(angles) / MAD_TO_SIGMA, sigma)
    keep = angles <= k * scale
    if scale <= 0 or keep.all():
        return None
    return keep


def drop_bearings(window: CoopWindow, keep: Array) -> CoopWindow:
    """The window without the rejected bearings (``keep`` over camera 1 then camera 2); pairs re-indexed."""
    n1 = len(window.cam1)
    k1, k2 = keep[:n1], keep[n1:]

    def cut(cam, mask):
        imu = cam.imu
        fields = {f: getattr(imu, f)[mask] for f in ("times", "rot_1", "vel_1", "beta_1", "rot_2", "vel_2", "beta_2")
                  if getattr(imu, f) is not None}
        sig = np.broadcast_to(np.asarray(cam.sigma_rad, float), (len(cam),))[mask]
        tb = None if cam.tag_bearings is None else cam.tag_bearings[mask]
        return replace(cam, imu=replace(imu, **fields), bearings=cam.bearings[mask], sigma_rad=sig, tag_bearings=tb)

    cam1 = cut(window.cam1, k1)
    cam2 = window.cam2
    pairs = window.sync_pairs
    if cam2 is not None and len(cam2):
        cam2 = cut(cam2, k2)
        new1 = np.cumsum(k1) - 1
        new2 = np.cumsum(k2) - 1
        ok = k1[pairs[:, 0]] & k2[pairs[:, 1]] if len(pairs) else np.zeros(0, bool)
        pairs = np.stack([new1[pairs[ok, 0]], new2[pairs[ok, 1]]], axis=1).astype(np.int64).reshape(-1, 2)
    return replace(window, cam1=cam1, cam2=cam2, sync_pairs=pairs)


def dense_sigma_lin(window: CoopWindow) -> tuple[Array, Array]:
    """Sigma_Lin as the paper writes it (lambda kept): (3n + 3m) x (15 + n) matrix and right-hand side.

    Unknowns ``(xi_A, eta_A, vec R_A (row-major), lambda_1..n)``; eq. 7 rows then eq. 9 rows.
    """
    rows1, rows2 = camera_rows(window)
    n = len(rows1)
    a = np.zeros((3 * n, 15 + n))
    eye = np.eye(3)
    for j in range(n):
        a[3 * j:3 * j + 3, 0:3] = -eye
        a[3 * j:3 * j + 3, 3:6] = -rows1.times[j] * eye
        a[3 * j:3 * j + 3, 6:15] = -np.kron(eye, rows1.offset_rot[j])
        a[3 * j:3 * j + 3, 15 + j] = rows1.direction[j]
    b = -rows1.offset_fixed.ravel()
    if rows2 is not None and len(window.sync_pairs):
        i, k = window.sync_pairs.T
        extra = np.zeros((3 * len(i), 15 + n))
        for r, kk in enumerate(k):
            extra[3 * r:3 * r + 3, 6:15] = np.kron(eye, rows2.direction[kk])
        a = np.vstack([a, extra])
        b = np.concatenate([b, -rows1.direction[i].ravel()])
    return a, b


def solve_linear_dense(window: CoopWindow) -> tuple[Array, Array, Array, Array]:
    """Reference C with the dense Sigma_Lin: ``lstsq`` over (xi, eta, vec R, lambda), R projected onto SO(3),
    then ``lstsq`` of the eq.-7 rows over (xi, eta, lambda) with R fixed. Returns (xi_A, eta_A, R_A, raw R_A).

    Slow (the matrix has n + 15 columns); the independent computation :func:`solve_linear` is tested against.
    """
    a, b = dense_sigma_lin(window)
    theta = np.linalg.lstsq(a, b, rcond=None)[0]
    raw = theta[6:15].reshape(3, 3)
    u, _, vt = np.linalg.svd(raw)
    rot = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    n = len(window.cam1)
    a7, b7 = a[:3 * n], b[:3 * n]
    cols = np.r_[0:6, 15:15 + n]
    rest = np.linalg.lstsq(a7[:, cols], b7 - a7[:, 6:15] @ rot.ravel(), rcond=None)[0]
    return rest[0:3], rest[3:6], rot, raw


def solve_linear_weighted(window: CoopWindow, passes: int = 3) -> Solution:
    """Sigma_Lin re-weighted into bearing angles (not the paper's C; an initializer for ``ml``).

    Same normal equations as :func:`solve_linear`, but each projected eq.-7 row is divided by
    ``sigma_j lambda_j`` (``lambda_j`` from the previous pass, first pass unweighted) and each eq.-9 row by
    its pair's sigma, which removes the pull toward zero scale (DESIGN.md pitfalls). R_A projected onto
    SO(3), then (xi_A, eta_A) re-solved with angular weights from both cameras.
    """
    status = _linear_count_status(window)
    if status is not None:
        return Solution(status=status, extra={"method": "linear-weighted"})
    rows1, rows2 = camera_rows(window)
    nu_s, mu_s = _sync_rows(window, rows1.direction)
    sigma1 = np.where(rows1.sigma > 0, rows1.sigma, 1.0)
    ws = None
    if nu_s is not None and rows2 is not None:
        i, j = window.sync_pairs[:, 0], window.sync_pairs[:, 1]
        s2 = np.sqrt(rows1.sigma[i] ** 2 + rows2.sigma[j] ** 2)
        ws = 1.0 / np.where(s2 > 0, s2, 1.0)
    weights = 1.0 / sigma1
    x = np.zeros(15)
    cond = float("inf")
    tbar, ubar = 0.0, np.zeros(3)
    for it in range(passes):
        if it > 0:
            xi, eta = _uncentre(x, tbar, ubar, x[_R].reshape(3, 3))
            ray = xi + np.outer(rows1.times, eta) + rows1.offset_rot @ x[_R].reshape(3, 3).T - rows1.offset_fixed
            lam = np.abs(np.einsum("ni,ni->n", rows1.direction, ray))
            lam = np.maximum(lam, 1e-3 * max(float(np.median(lam)), 1e-9))
            weights = 1.0 / (sigma1 * lam)
        normal, rhs, tbar_a, ubar = normal_equations(rows1.direction, rows1.times, rows1.offset_rot,
                                                     rows1.offset_fixed, nu_s, mu_s, weights, ws)
        tbar = float(tbar_a)
        x, rcond = cholesky_solve(normal, rhs)
        cond = float(np.sqrt(1.0 / rcond)) if rcond > 0 else float("inf")
    rot_a = project_rotation(x[_R].reshape(3, 3))
    xi, eta, _ = solve_translation(window, rot_a, reweight=2, angular=True)
    return finish(window, xi, eta, rot_a, "linear-weighted", condition_number=cond)


def solve_linear_batch(mu: Array, times: Array, u: Array, v: Array, nu_sync: Array | None = None,
                       mu_sync: Array | None = None, diagnostics: bool = False):
    """Closed form C for a batch of windows with equal bearing counts, all in one numpy pass.

    Arguments stacked over windows: ``mu`` (W, n, 3), ``times`` (W, n), ``u``/``v`` (W, n, 3),
    ``nu_sync``/``mu_sync`` (W, m, 3). Returns ``(xi_A, eta_A, R_A)`` (W,3), (W,3), (W,3,3) at tA,
    with R_A projected onto SO(3) and (xi_A, eta_A) re-solved with R_A fixed (unweighted) — the same
    estimate as :func:`solve_linear` without outlier rejection. With ``diagnostics`` a fourth value, a dict
    of (W,) arrays: ``condition_number`` (2-norm, equilibrated centred normal matrix, square-rooted),
    ``residual_rms_rad`` (camera-1 bearing angles) and ``scale_snr`` (Property 1, camera-1 count).
    """
    if mu.ndim == 3 and mu.shape[0] > BATCH_CHUNK:  # chunks keep the stacked systems in cache
        parts = [solve_linear_batch(mu[k:k + BATCH_CHUNK], times[k:k + BATCH_CHUNK], u[k:k + BATCH_CHUNK],
                                    v[k:k + BATCH_CHUNK], None if nu_sync is None else nu_sync[k:k + BATCH_CHUNK],
                                    None if mu_sync is None else mu_sync[k:k + BATCH_CHUNK], diagnostics)
                 for k in range(0, mu.shape[0], BATCH_CHUNK)]
        out = [np.concatenate([p[i] for p in parts]) for i in range(3)]
        if diagnostics:
            out.append({key: np.concatenate([p[3][key] for p in parts]) for key in parts[0][3]})
        return tuple(out)
    normal, rhs, tbar, ubar = normal_equations(mu, times, u, v, nu_sync, mu_sync)
    d = 1.0 / np.sqrt(np.diagonal(normal, axis1=-2, axis2=-1))
    scaled = normal * d[..., :, None] * d[..., None, :]
    x = np.linalg.solve(scaled, (rhs * d)[..., None])[..., 0] * d
    raw = x[..., _R].reshape(x.shape[:-1] + (3, 3))
    rot = project_rotation(raw)
    rhs6 = rhs[..., _Y] - (normal[..., _Y[:, None], _R[None, :]] @ rot.reshape(rot.shape[:-2] + (9, 1)))[..., 0]
    n6 = normal[..., _Y[:, None], _Y[None, :]]
    d6 = 1.0 / np.sqrt(np.diagonal(n6, axis1=-2, axis2=-1))
    y = np.linalg.solve(n6 * d6[..., :, None] * d6[..., None, :], (rhs6 * d6)[..., None])[..., 0] * d6
    eta = y[..., 1::2]
    xi = y[..., 0::2] - eta * tbar[..., None] - (rot @ ubar[..., None])[..., 0]
    if not diagnostics:
        return xi, eta, rot
    ev = np.linalg.eigvalsh(scaled)
    cond = np.sqrt(ev[..., -1] / np.maximum(ev[..., 0], 1e-300 * ev[..., -1] + 1e-300))
    ray = xi[..., None, :] + times[..., None] * eta[..., None, :] + u @ np.swapaxes(rot, -1, -2) - v
    rr = np.einsum("...i,...i->...", ray, ray)
    rm = np.einsum("...i,...i->...", ray, mu)
    ang = np.arctan2(np.sqrt(np.maximum(rr - rm * rm, 0.0)), rm)
    rms = np.sqrt(np.mean(ang * ang, axis=-1))
    from vifuse_cli.solvers.coop_common import nonaffine_rms_batch

    return xi, eta, rot, {"condition_number": cond, "residual_rms_rad": rms,
                          "nonaffine_rms_m": nonaffine_rms_batch(times, u @ np.swapaxes(rot, -1, -2) - v),
                          "mean_distance_m": np.mean(np.sqrt(rr), axis=-1)}


__all__ = ["closed_form_c", "closed_form_c_core", "dense_sigma_lin", "normal_equations", "solve_linear",
           "solve_linear_batch", "solve_linear_dense", "solve_linear_general", "solve_linear_weighted",
           "tangent_basis"]
