"""The paper's closed-form solution C (Martinelli, Oliva, Mourrain, RA-L 2019): the linear system
Sigma_Lin by least squares, R_A projected onto SO(3), then xi_A, eta_A re-solved.

Sigma_Lin stacks, in the unknowns ``(xi_A, eta_A, vec R_A, lambda_1..n)`` (15 + n):

- eq. 7, one per camera-1 bearing:  ``lambda_j mu_j - xi_A - eta_A t_j - R_A u_j = -v_j``
- eq. 9, one per synchronized pair: ``R_A nu_j = -mu_j``

(``u_j``, ``v_j``: see coop_common; with zero lever arms ``u_j = beta_2(t_j)``, ``v_j = beta_1(t_j)``).
The plain least-squares minimizer over all 15 + n unknowns is computed exactly, but without forming
the (3n + 3m) x (15 + n) matrix: for unit ``mu_j`` the optimal ``lambda_j`` is ``mu_j^T a_j``, which
leaves the projected rows ``(I - mu_j mu_j^T)(...)`` in the 15 unknowns (the same minimizer).
The rows are *unweighted* as in the paper, which is what makes this estimate collapse toward zero
scale under noise (DESIGN.md pitfalls): it is the faithful baseline, not the recommended method.

Exactness: noise-free windows are solved exactly when the model holds: lever arms on camera 1 are
linear and modelled; eq. 9 assumes the two rays of a synchronized pair are antiparallel, which is
exact only with zero lever arms / camera offsets, so with lever arms this method is exact only for
one camera (or when synchronized pairs are dropped).
"""

from __future__ import annotations

import time

import numpy as np

from vifuse_cli.geometry import project_to_so3
from vifuse_cli.solvers.coop_common import (
    Array,
    camera_rows,
    count_status,
    finish,
    has_lever_arms,
    solve_translation,
    tangent_basis,
)
from vifuse_cli.solvers.problem import CoopWindow, Solution

BATCH_CHUNK = 512  # windows per numpy pass in solve_linear_batch
COND_MAX = 1e7  # equilibrated Sigma_Lin; beyond this the scale direction is numerically null (Property 1)


def linear_system(mu: Array, times: Array, u: Array, v: Array, nu_sync: Array | None,
                  mu_sync: Array | None) -> tuple[Array, Array]:
    """Sigma_Lin with lambda eliminated: ``(A, b)`` with unknowns ``(xi, eta, vec R)`` (row-major R), 15 columns.

    Each eq. 7 becomes two rows ``E_j^T [I, t_j I, kron(I, u_j^T)] = E_j^T v_j`` (``E_j`` an orthonormal basis
    of the plane normal to ``mu_j``: same least-squares minimizer as keeping lambda_j), each eq. 9 three
    rows ``kron(I, nu_j^T) = -mu_j``. Leading batch dimensions are allowed on every argument.
    """
    basis_t = np.swapaxes(tangent_basis(mu), -1, -2)  # (..., n, 2, 3)
    n = mu.shape[-2]
    a_xi = basis_t
    a_eta = basis_t * times[..., None, None]
    a_r = np.einsum("...nia,...nk->...niak", basis_t, u).reshape(basis_t.shape[:-1] + (9,))
    a = np.concatenate([a_xi, a_eta, a_r], axis=-1).reshape(mu.shape[:-2] + (2 * n, 15))
    b = np.einsum("...nia,...na->...ni", basis_t, v).reshape(mu.shape[:-2] + (2 * n,))
    if nu_sync is not None and mu_sync is not None and nu_sync.shape[-2] > 0:
        m = nu_sync.shape[-2]
        rows = np.zeros(nu_sync.shape[:-2] + (m, 3, 15))
        for i in range(3):
            rows[..., i, 6 + 3 * i:9 + 3 * i] = nu_sync
        a = np.concatenate([a, rows.reshape(nu_sync.shape[:-2] + (3 * m, 15))], axis=-2)
        b = np.concatenate([b, -mu_sync.reshape(mu_sync.shape[:-2] + (3 * m,))], axis=-1)
    return a, b


def scaled_lstsq(a: Array, b: Array, condition: bool = True) -> tuple[Array, Array | float]:
    """Least squares by column-equilibrated normal equations plus two steps of iterative refinement (stacked).

    The refinement steps (residual in the original rows) makes the result as accurate as a QR solve for
    the condition numbers met here (scaled cond(A) up to ~1e6), at a fraction of the cost for small
    systems. Returns (x, condition number of the equilibrated A, from the normal matrix's eigenvalues;
    NaN when ``condition`` is False).
    """
    scale = np.sqrt(np.einsum("...ij,...ij->...j", a, a))
    scale = np.where(scale > 0, scale, 1.0)
    a_s = a / scale[..., None, :]
    at = np.swapaxes(a_s, -1, -2)
    normal = at @ a_s
    x = np.linalg.solve(normal, (at @ b[..., None]))
    for _ in range(2):
        resid = b[..., None] - a_s @ x
        x = x + np.linalg.solve(normal, at @ resid)
    cond: Array | float = float("nan")
    if condition:
        ev = np.linalg.eigvalsh(normal)
        cond = np.sqrt(ev[..., -1] / np.maximum(ev[..., 0], 1e-300))
    return x[..., 0] / scale, cond


def _sync_rows(window: CoopWindow, mu: Array) -> tuple[Array | None, Array | None]:
    rows1, rows2 = camera_rows(window)
    if rows2 is None or len(window.sync_pairs) == 0:
        return None, None
    i, j = window.sync_pairs[:, 0], window.sync_pairs[:, 1]
    return rows2.direction[j], mu[i]


def solve_linear(window: CoopWindow) -> Solution:
    """The paper's closed form C: Sigma_Lin (eqs. 7 and 9) by unweighted least squares.

    Steps: solve the 15 + n unknowns (lambda eliminated exactly), project R_A onto SO(3) (SVD),
    re-solve (xi_A, eta_A, lambda) with R_A fixed by the same unweighted least squares, report the
    state at t_ref. ``condition_number`` is that of the column-equilibrated Sigma_Lin (15 columns); ``extra`` holds
    ``r_orthonormality`` (Frobenius distance of the raw R_A from SO(3)) and ``lever_arms``.
    """
    start = time.perf_counter()
    status = count_status(window)
    need = 8  # 2 independent equations per projected eq. 7 row: 2n >= 15
    if status is None and len(window.cam1) < need and len(window.sync_pairs) < 3:
        status = f"too few bearings: {len(window.cam1)} camera-1 bearings (need {need})"
    if status is not None:
        return Solution(status=status, extra={"method": "linear"})
    rows1, _ = camera_rows(window)
    nu_s, mu_s = _sync_rows(window, rows1.direction)
    a, b = linear_system(rows1.direction, rows1.times, rows1.offset_rot, rows1.offset_fixed, nu_s, mu_s)
    try:
        theta, cond = scaled_lstsq(a, b)
        cond = float(cond)
    except np.linalg.LinAlgError:
        theta, cond = np.linalg.lstsq(a, b, rcond=None)[0], float("inf")
    raw_r = theta[6:].reshape(3, 3)
    rot_a = project_to_so3(raw_r)
    xi, eta, _ = solve_translation(window, rot_a, angular=False, both_cameras=False)
    status = None
    if not cond < COND_MAX:
        status = f"no relative acceleration: linear system rank-deficient, condition number {cond:.2g} (Property 1)"
    return finish(window, xi, eta, rot_a, "linear", condition_number=cond, status=status,
                  extra={"r_orthonormality": float(np.linalg.norm(raw_r - rot_a)),
                         "lever_arms": has_lever_arms(window),
                         "solve_us": (time.perf_counter() - start) * 1e6})


def solve_linear_weighted(window: CoopWindow, passes: int = 3) -> Solution:
    """Sigma_Lin re-weighted into bearing angles (not the paper's C; an initializer for ``ml``).

    Same system as :func:`solve_linear`, but each projected eq.-7 row is divided by ``sigma_j lambda_j``
    (``lambda_j`` from the previous pass, first pass unweighted) and each eq.-9 row by its pair's sigma,
    which removes the pull toward zero scale (DESIGN.md pitfalls). R_A projected onto SO(3), then
    (xi_A, eta_A) re-solved with angular weights from both cameras.
    """
    status = count_status(window)
    if status is None and len(window.cam1) < 8 and len(window.sync_pairs) < 3:
        status = f"too few bearings: {len(window.cam1)} camera-1 bearings (need 8)"
    if status is not None:
        return Solution(status=status, extra={"method": "linear-weighted"})
    rows1, rows2 = camera_rows(window)
    nu_s, mu_s = _sync_rows(window, rows1.direction)
    a, b = linear_system(rows1.direction, rows1.times, rows1.offset_rot, rows1.offset_fixed, nu_s, mu_s)
    n = len(rows1)
    sigma1 = np.where(rows1.sigma > 0, rows1.sigma, 1.0)
    row_w = np.ones(a.shape[0])
    if nu_s is not None and rows2 is not None:
        i, j = window.sync_pairs[:, 0], window.sync_pairs[:, 1]
        s2 = np.sqrt(rows1.sigma[i] ** 2 + rows2.sigma[j] ** 2)
        row_w[2 * n:] = np.repeat(1.0 / np.where(s2 > 0, s2, 1.0), 3)
    theta = np.zeros(15)
    cond = float("inf")
    for it in range(passes):
        w = row_w.copy()
        if it > 0:
            ray = theta[0:3] + np.outer(rows1.times, theta[3:6]) + rows1.offset_rot @ theta[6:].reshape(3, 3).T \
                - rows1.offset_fixed
            lam = np.abs(np.einsum("ni,ni->n", rows1.direction, ray))
            lam = np.maximum(lam, 1e-3 * max(float(np.median(lam)), 1e-9))
            w[:2 * n] = np.repeat(1.0 / (sigma1 * lam), 2)
        else:
            w[:2 * n] = np.repeat(1.0 / sigma1, 2)
        theta, cond = scaled_lstsq(a * w[:, None], b * w)
    rot_a = project_to_so3(theta[6:].reshape(3, 3))
    xi, eta, _ = solve_translation(window, rot_a, reweight=2, angular=True)
    return finish(window, xi, eta, rot_a, "linear-weighted", condition_number=float(cond))


def solve_linear_batch(mu: Array, times: Array, u: Array, v: Array, nu_sync: Array | None = None,
                       mu_sync: Array | None = None) -> tuple[Array, Array, Array]:
    """Closed form C for a batch of windows with equal bearing counts, all in one numpy pass.

    Arguments stacked over windows: ``mu`` (W, n, 3), ``times`` (W, n), ``u``/``v`` (W, n, 3),
    ``nu_sync``/``mu_sync`` (W, m, 3). Returns ``(xi_A, eta_A, R_A)`` (W,3), (W,3), (W,3,3) at tA,
    with R_A projected onto SO(3) and (xi_A, eta_A) re-solved with R_A fixed (unweighted).
    """
    if mu.ndim == 3 and mu.shape[0] > BATCH_CHUNK:  # chunks keep the stacked systems in cache
        parts = [solve_linear_batch(mu[k:k + BATCH_CHUNK], times[k:k + BATCH_CHUNK], u[k:k + BATCH_CHUNK],
                                    v[k:k + BATCH_CHUNK], None if nu_sync is None else nu_sync[k:k + BATCH_CHUNK],
                                    None if mu_sync is None else mu_sync[k:k + BATCH_CHUNK])
                 for k in range(0, mu.shape[0], BATCH_CHUNK)]
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))  # type: ignore[return-value]
    a, b = linear_system(mu, times, u, v, nu_sync, mu_sync)
    theta, _ = scaled_lstsq(a, b, condition=False)
    raw = theta[..., 6:].reshape(theta.shape[:-1] + (3, 3))
    uu, _, vt = np.linalg.svd(raw)
    d = np.sign(np.linalg.det(uu @ vt))
    uu[..., :, 2] *= d[..., None]
    rot = uu @ vt
    basis_t = np.swapaxes(tangent_basis(mu), -1, -2)  # (W, n, 2, 3)
    f = v - np.einsum("...ij,...nj->...ni", rot, u)
    n = mu.shape[-2]
    a6 = np.concatenate([basis_t, basis_t * times[..., None, None]], axis=-1).reshape(mu.shape[:-2] + (2 * n, 6))
    b6 = np.einsum("...nia,...na->...ni", basis_t, f).reshape(mu.shape[:-2] + (2 * n,))
    x, _ = scaled_lstsq(a6, b6, condition=False)
    return x[..., :3], x[..., 3:], rot
