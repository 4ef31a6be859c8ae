"""The cooperative analytic solution (method A of Martinelli, Oliva, Mourrain, RA-L 2019), vectorized.

Notation and equations are those of :mod:`vifuse_cli.solvers.problem` (DESIGN.md, "The cooperative
equations"); unknowns are the window-start state ``xi_A, eta_A`` (in N1) and ``R_A = R_B1_B2(tA)``.
The paper's own text was not available here: the reduction below follows the issue's description of
A (QR elimination, quaternion with scalar part 1, three quadrics, all real roots, least residual,
refinement); where a choice had to be made it is stated, with the reason.

Derivation (paper's equation numbers in brackets)
--------------------------------------------------
1. **Linear equations** [the system Sigma_Lin, eqs. (7) and (9)]. A camera-1 bearing ``b_j`` at
   ``t_j`` gives ``mu_j = C_1(t_j) b_j`` and ``lambda_j mu_j = xi_A + eta_A t_j + R_A w2_j - w1_j`` with
   ``w2_j = beta_2(t_j) + C_2(t_j) s_2`` and ``w1_j = beta_1(t_j) + C_1(t_j) c_1`` (``s_2`` the mean of
   camera 1's target tags in B2, ``c_1`` camera 1's centre in B1: the lever arms enter linearly, and
   vanish when both are zero). ``lambda_j`` is eliminated by the two rows ``T_j^T`` of an orthonormal
   basis of the plane orthogonal to ``mu_j`` (rank-exact version of ``[mu_j]x``). A synchronized pair
   (camera-2 bearing ``b'_j``, ``nu_j = C_2(t_j) b'_j``) gives ``R_A nu_j = -mu_i`` [eq. (9)], three
   rows in the 9 entries ``r = vec(R_A)`` (exact only without lever arms; the refinement uses the exact
   model). Rows are whitened by ``1 / sigma`` (pairs: ``1 / sqrt(sigma_i^2 + sigma_j^2)``); camera-1
   rows are in metres, so stage 2 below also divides them by ``lambda_j`` (angles, not metres: the
   metric system is pulled toward a small scale, DESIGN.md pitfalls).
2. **Elimination by QR.** With the unknowns ordered ``(xi_A, eta_A, r, 1)``, the QR factorization of
   the weighted matrix ``[A_x, A_r, -b]`` leaves in rows 6..15 of its triangular factor the cost over
   ``r`` with ``xi_A, eta_A`` minimized out: ``J(r) = |R_22 [r; 1]|^2``; ``xi_A, eta_A`` follow by back
   substitution. The unconstrained minimizer (the closed form C) projected onto SO(3) is ``R_0``.
3. **Quaternion chart** [Section IV]. ``R_A = R_c R(q)`` with the quaternion ``(1, q)`` (scalar part
   fixed to one, the Cayley/Gibbs chart): ``(1 + |q|^2) R(q) = (1 - |q|^2) I + 2 q q^T + 2 [q]x``.
   The chart is centred at a current estimate ``R_c`` (first ``R_0``), which keeps the solution far
   from the chart's singular set (rotations by 180 deg relative to ``R_c``): this is the chart change
   near 180 deg, made always. Multiplying by ``s = 1 + |q|^2``, ``s [vec R(q); 1] = L v(q)`` with
   ``v(q)`` the 10 monomials of degree <= 2 (``L`` a fixed invertible 10 x 10), so every residual
   becomes a quadratic ``E v(q)``, ``E = R_22 blockdiag(kron(R_c, I), 1) L``, and the cost is
   ``J = v^T H v / s^2`` with ``H = E^T E`` (a 10 x 10 matrix: all the window's data).
4. **Three quadratics in three unknowns.** The exact stationarity of ``J`` is of degree 3. We take the
   first-order optimality of the cost with the Jacobian of ``v`` frozen at the chart centre,
   ``Dv(0)^T H v(q) = 0``, i.e. rows ``q_1, q_2, q_3`` of ``H v(q) = 0``: three quadrics. Noise-free
   every residual vanishes at the truth (``E v(q*) = 0``), so ``q*`` is an exact root in any chart;
   with noise the root near the minimizer is displaced by the linearization error times the residual
   (second order when the centre is close). Solved by :mod:`polysolve` (degree-4 Macaulay matrix,
   8 solutions); all real and near-real roots are candidates, the one of least residual over *all*
   equations, ``J(q) = |E v(q)|^2 / s^2`` (the centre itself included, so the cost never increases),
   is kept and the chart re-centred on it while it moves by more than ``RECENTRE_TOLERANCE``.
   Where the first root lands more than ``MULTI_START_ANGLE_DEG`` from ``R_0`` (a poor closed form,
   typical with one camera) or none is real, the charts at ``R_0`` turned by 180 deg about each axis
   are solved too (their union covers SO(3)).
5. **Two weightings.** Stage 1 uses unit depths; stage 2 re-weights the camera-1 rows by
   ``1 / lambda_j`` from stage 1 (new QR) and solves the three quadrics again. ``xi_A, eta_A`` for the
   chosen ``R_A`` come from ``DEPTH_REWEIGHTINGS`` re-weighted solves (angle-like, no scale pull).
6. **Refinement.** Levenberg-Marquardt on all bearings of both cameras at their own times, with the
   lever arms, over ``(xi_A, eta_A, R_A)`` (``R_A <- R_A exp([delta]x)``); residual ``(u - b) / sigma``
   per bearing (chordal: the angle for small errors, and no spurious minimum with a ray behind the
   camera). When the final angular RMS exceeds ``RETRY_RMS_SIGMA`` sigmas, it restarts from every
   other real root, the half-turn charts of ``R_0`` and the half turns of the result, keeping the least
   cost. The state is reported at ``t_ref`` (:func:`problem.coop_state_at_reference`) with the
   Gauss-Newton covariance; :func:`_scale_signals` adds the Property 1 check of :func:`coop_common.finish` (vectorized).

Statuses other than ``ok`` are ``code: detail`` with the number behind them: ``too_few_bearings``,
``no_relative_acceleration`` (Property 1), ``collinear_bearings`` (camera-1 rays along one line),
``degenerate: condition number`` (refinement Jacobian, columns normalized), ``degenerate: ... behind
the camera`` and ``inconsistent: angular residual RMS`` (above ``INCONSISTENT_RMS_SIGMA`` sigmas).
``collinear_bearings`` is checked before Property 1: it depends on the data only, while with collinear
rays ``R_A`` about their line (and so the Property 1 signals, gravity cancelling only with the right
``R_A``) is arbitrary.

Implementation (speed): everything is vectorized over windows, and one window (``solve_analytic``)
takes LAPACK directly (``dgeqrf``, ``dgesv``, ``dgesvd``, ``dsyevd``, through scipy) with the
Levenberg-Marquardt control flow in Python scalars; the refinement forms the Gauss-Newton terms of
both cameras from one camera-first feature array; the polynomial roots get ``NEWTON_STEPS`` Newton
steps. The refined solution is the previous implementation's to the refinement's stopping tolerance
(tests/test_coop_analytic.py::test_same_solution_as_the_previous_implementation).

Covariance order: ``(P, V, phi)`` at ``t_ref`` with ``R_true = exp([phi]x) R_hat`` (phi in B1 at t_ref, a
perturbation on the left), the same convention as ``ml`` and schemas/solutions.schema.json.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

from vifuse_cli.solvers import polysolve
from vifuse_cli.solvers.coop_common import (
    COLLINEAR_SNR_MIN,
    SCALE_SNR_MIN,
    count_status,
    imu_motion_snr_batch,
    imu_motion_status,
    model_error_rad,
    tangent_basis,
)
from vifuse_cli.solvers.problem import CoopWindow, Solution

Array = NDArray[np.float64]

METHOD = "analytic"
#: bearing sigmas are floored here (noise-free simulations may give 0)
MIN_SIGMA_RAD = 1e-12
#: besides coop_common.MIN_BEARINGS (both cameras): xi_A, eta_A need camera-1 bearings
MIN_CAMERA1_BEARINGS = 3
#: Jacobian condition number (columns normalized) above which the window is called degenerate
MAX_CONDITION = 1e8
#: Newton steps polishing the three-quadric roots (polysolve's default is 3): the eigenvector roots are accurate to
#: ~1e-10 and Newton converges quadratically, so two reach rounding level; only the refinement's start depends on them
NEWTON_STEPS = 2
#: windows per vectorized pass in solve_analytic_batch (larger batches are split: the stacked (B, n, ...)
#: arrays of a pass then stay in cache; the per-pass Python overhead is spread over this many windows)
BATCH_CHUNK = 128


def _cayley_lift() -> Array:
    """``L`` (10 x 10): ``(1 + |q|^2) [vec R(q) (row-major); 1] = L v(q)``, v in polysolve order."""
    # v = [1, q1, q2, q3, q1^2, q1q2, q1q3, q2^2, q2q3, q3^2]
    lift = np.zeros((10, 10))
    lift[0, [0, 4, 7, 9]] = [1, 1, -1, -1]      # R00 = 1 + q1^2 - q2^2 - q3^2
    lift[1, [5, 3]] = [2, -2]                   # R01 = 2 q1 q2 - 2 q3
    lift[2, [6, 2]] = [2, 2]                    # R02 = 2 q1 q3 + 2 q2
    lift[3, [5, 3]] = [2, 2]                    # R10 = 2 q1 q2 + 2 q3
    lift[4, [0, 4, 7, 9]] = [1, -1, 1, -1]      # R11
    lift[5, [8, 1]] = [2, -2]                   # R12 = 2 q2 q3 - 2 q1
    lift[6, [6, 2]] = [2, -2]                   # R20 = 2 q1 q3 - 2 q2
    lift[7, [8, 1]] = [2, 2]                    # R21 = 2 q2 q3 + 2 q1
    lift[8, [0, 4, 7, 9]] = [1, -1, -1, 1]      # R22
    lift[9, [0, 4, 7, 9]] = [1, 1, 1, 1]        # s = 1 + |q|^2
    return lift


CAYLEY_LIFT = _cayley_lift()

_dgesv, _dgeqrf, _dgesvd, _dsyevd = lapack.dgesv, lapack.dgeqrf, lapack.dgesvd, lapack.dsyevd

#: ``vec([m]x)`` (row-major) ``= m @ _HAT_MAP`` for stacked vectors m (..., 3): one matmul instead of six writes
_HAT_MAP = np.zeros((3, 9))
_HAT_MAP[2, 1], _HAT_MAP[1, 2], _HAT_MAP[2, 3] = -1.0, 1.0, 1.0
_HAT_MAP[0, 5], _HAT_MAP[1, 6], _HAT_MAP[0, 7] = -1.0, -1.0, 1.0


_sum = np.add.reduce


def _all(mask: NDArray) -> bool:
    """``mask.all()`` by the ufunc reduction directly (fewer Python-level calls on small arrays)."""
    return bool(np.logical_and.reduce(mask, axis=None))


def _any(mask: NDArray) -> bool:
    """``mask.any()`` by the ufunc reduction directly."""
    return bool(np.logical_or.reduce(mask, axis=None))


def cayley_rotation(q: Array) -> Array:
    """``R(q)`` of the quaternion ``(1, q)``, (..., 3) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    s = 1.0 + np.add.reduce(q * q, -1)
    num = q[..., :, None] * q[..., None, :]
    num += (q @ _HAT_MAP).reshape(q.shape + (3,))
    num *= 2.0
    num += np.eye(3) * (2.0 - s)[..., None, None]
    return num / s[..., None, None]


@dataclass
class _Batch:
    """Stacked, padded arrays of B windows (invalid entries have zero weight)."""

    n_windows: int
    # camera 1: (B, n1, ...)
    t1: Array
    c1_1: Array
    c2_1: Array
    w1_1: Array   # beta_1 + C_1 c_1
    w2_1: Array   # beta_2 + C_2 s_2
    b1: Array
    sig1: Array
    ok1: NDArray[np.bool_]
    # camera 2 (n2 may be 0)
    t2: Array
    c1_2: Array
    c2_2: Array
    w1_2: Array   # beta_1 + C_1 s_1
    w2_2: Array   # beta_2 + C_2 c_2
    b2: Array
    sig2: Array
    ok2: NDArray[np.bool_]
    # synchronized pairs (B, ns): camera-1 index, camera-2 index
    pair1: NDArray[np.int64]
    pair2: NDArray[np.int64]
    okp: NDArray[np.bool_]
    lever_arms: NDArray[np.bool_]
    lever_c1: Array   # (B, 3) camera-1 centre in B1
    lever_s2: Array   # (B, 3) mean target tag of camera 1, in B2
    beta2_1: Array    # (B, n1, 3) beta_2 at the camera-1 times
    beta1_1: Array    # (B, n1, 3) beta_1 at the camera-1 times
    valid_1: NDArray[np.bool_] | None  # (B, n1) camera-1 entries that are bearings (not padding); None: all


def _mean_tags(cam) -> Array:
    tags = np.asarray(cam.target_tags, dtype=float).reshape(-1, 3)
    return np.add.reduce(tags, 0) / len(tags) if len(tags) else np.zeros(3)  # (np.mean's arithmetic)


def _mean_tags_stacked(cams: list) -> Array:
    """:func:`_mean_tags` of every camera (B, 3), in one pass when they all have the same number of tags."""
    tags = [c.target_tags for c in cams]
    count = len(tags[0])
    if count and all(len(t) == count for t in tags):
        stacked = np.asarray(tags, dtype=float).reshape(len(tags), count, 3)
        return np.add.reduce(stacked, 1) / count
    return np.array([_mean_tags(c) for c in cams]).reshape(len(cams), 3)


def _stack_uniform(windows: Sequence[CoopWindow]) -> _Batch | None:
    """:func:`_stack` without padding, one numpy call per field, when every window has the same camera-1,
    camera-2 and pair counts (windows of one flight at one rate); None otherwise."""
    first = windows[0]
    n2 = len(first.cam2) if first.cam2 is not None else 0
    ns = len(first.sync_pairs) if n2 else 0
    n1 = len(first.cam1)
    for w in windows:
        m2 = len(w.cam2) if w.cam2 is not None else 0
        if len(w.cam1) != n1 or m2 != n2 or (m2 and len(w.sync_pairs) != ns):
            return None
    nb = len(windows)

    def stack(values: list) -> Array:  # (one window: a view with a leading axis, no copy)
        # (np.array copies a list of equal-shape arrays in C: about 3x faster than np.stack's per-array Python loop)
        return np.asarray(values[0], dtype=float)[None] if nb == 1 else np.array(values, dtype=float)

    def cam_arrays(cams, centre_is_camera: bool):
        imus = [c.imu for c in cams]
        if any(i.rot_2 is None or i.beta_2 is None for i in imus):
            raise ValueError("cooperative windows need both agents' preintegration")
        times = stack([i.times for i in imus])
        rot1, rot2 = stack([i.rot_1 for i in imus]), stack([i.rot_2 for i in imus])
        beta1, beta2 = stack([i.beta_1 for i in imus]), stack([i.beta_2 for i in imus])
        centre = stack([c.camera_centre for c in cams])
        tags = _mean_tags_stacked(cams)
        # camera 1: centre on B1, tags on B2; camera 2: centre on B2, tags on B1
        off1, off2 = (centre, tags) if centre_is_camera else (tags, centre)
        # (no offset, the common case without lever arms: beta itself, the same values as beta + C 0)
        # C offset at every bearing: one (3 n x 3) x (3,) product per window (a stacked 3 x 3 matmul per bearing, as
        # rot @ off[:, None, :, None], takes numpy's slow small-matrix loop)
        w1 = beta1 + (rot1.reshape(nb, -1, 3) @ off1[:, :, None]).reshape(beta1.shape) if _any(off1) else beta1
        w2 = beta2 + (rot2.reshape(nb, -1, 3) @ off2[:, :, None]).reshape(beta2.shape) if _any(off2) else beta2
        bearings = stack([c.bearings for c in cams])
        n = bearings.shape[1]
        sigmas = [c.sigma_rad for c in cams]
        if all(isinstance(x, np.ndarray) and x.shape == (n,) for x in sigmas):
            sigma = stack(sigmas)
        else:
            sigma = stack([np.broadcast_to(np.asarray(x, dtype=float), (n,)) for x in sigmas])
        ok = np.isfinite(np.add.reduce(bearings, 2))
        if not _all(ok):
            bearings = np.where(ok[..., None], bearings, [0.0, 0.0, 1.0])
        bearings = bearings / np.sqrt(np.add.reduce(bearings * bearings, 2))[..., None]
        lever = np.add.reduce(np.abs(centre) + np.abs(tags), 1) != 0
        return (times, rot1, rot2, w1, w2, bearings, np.maximum(sigma, MIN_SIGMA_RAD), ok, lever, centre, tags,
                beta1, beta2)

    (t1, c11, c21, w11, w21, b1, sig1, ok1, lever, lever_c1, lever_s2,
     beta1_1, beta2_1) = cam_arrays([w.cam1 for w in windows], True)
    if n2:
        t2, c12, c22, w12, w22, b2, sig2, ok2, lever2, _, _, _, _ = cam_arrays([w.cam2 for w in windows], False)
        lever = lever | lever2
        pairs = (np.asarray(first.sync_pairs, dtype=np.int64).reshape(1, -1, 2) if nb == 1 else
                 np.array([np.asarray(w.sync_pairs, dtype=np.int64).reshape(-1, 2) for w in windows]))
        pair1, pair2 = pairs[..., 0], pairs[..., 1]
        rows = np.arange(nb)[:, None]
        okp = ok1[rows, pair1] & ok2[rows, pair2]
    else:
        t2, sig2, ok2 = np.zeros((nb, 0)), np.ones((nb, 0)), np.zeros((nb, 0), dtype=bool)
        c12 = c22 = np.zeros((nb, 0, 3, 3))
        w12 = w22 = b2 = np.zeros((nb, 0, 3))
        pair1 = pair2 = np.zeros((nb, 0), dtype=np.int64)
        okp = np.zeros((nb, 0), dtype=bool)
    return _Batch(nb, t1, c11, c21, w11, w21, b1, sig1, ok1, t2, c12, c22, w12, w22, b2, sig2, ok2,
                  pair1, pair2, okp, lever, lever_c1, lever_s2, beta2_1, beta1_1, None)


def _stack(windows: Sequence[CoopWindow]) -> _Batch:
    """Stacked, padded arrays of the windows (:func:`_stack_uniform` when they have equal sizes)."""
    uniform = _stack_uniform(windows)
    return uniform if uniform is not None else _stack_padded(windows)


def _stack_padded(windows: Sequence[CoopWindow]) -> _Batch:
    """:func:`_stack` window by window, padding every window to the largest counts (zero weights)."""
    nb = len(windows)
    n1 = max(len(w.cam1) for w in windows)
    n2 = max((len(w.cam2) if w.cam2 is not None else 0) for w in windows)
    ns = max((len(w.sync_pairs) if w.cam2 is not None else 0) for w in windows)
    eye = np.eye(3)

    def alloc(n: int, *shape: int, fill: float = 0.0) -> Array:
        return np.full((nb, n, *shape), fill)

    t1, c11, c21 = alloc(n1), np.tile(eye, (nb, n1, 1, 1)), np.tile(eye, (nb, n1, 1, 1))
    w11, w21, b1 = alloc(n1, 3), alloc(n1, 3), np.tile([0.0, 0.0, 1.0], (nb, n1, 1))
    sig1, ok1 = np.ones((nb, n1)), np.zeros((nb, n1), dtype=bool)
    t2, c12, c22 = alloc(n2), np.tile(eye, (nb, n2, 1, 1)), np.tile(eye, (nb, n2, 1, 1))
    w12, w22, b2 = alloc(n2, 3), alloc(n2, 3), np.tile([0.0, 0.0, 1.0], (nb, n2, 1))
    sig2, ok2 = np.ones((nb, n2)), np.zeros((nb, n2), dtype=bool)
    pair1, pair2 = np.zeros((nb, ns), dtype=np.int64), np.zeros((nb, ns), dtype=np.int64)
    okp = np.zeros((nb, ns), dtype=bool)
    lever = np.zeros(nb, dtype=bool)
    lever_c1, lever_s2 = np.zeros((nb, 3)), np.zeros((nb, 3))
    beta1_1, beta2_1 = alloc(n1, 3), alloc(n1, 3)
    valid_1 = np.zeros((nb, n1), dtype=bool)
    for k, w in enumerate(windows):
        cam = w.cam1
        imu = cam.imu
        assert imu.rot_2 is not None and imu.beta_2 is not None
        m = len(cam)
        s2 = np.mean(cam.target_tags, axis=0) if len(cam.target_tags) else np.zeros(3)
        c1 = np.asarray(cam.camera_centre, dtype=float)
        lever_c1[k], lever_s2[k] = c1, s2
        t1[k, :m], c11[k, :m], c21[k, :m] = imu.times, imu.rot_1, imu.rot_2
        beta1_1[k, :m], beta2_1[k, :m], valid_1[k, :m] = imu.beta_1, imu.beta_2, True
        w11[k, :m] = imu.beta_1 + imu.rot_1 @ c1
        w21[k, :m] = imu.beta_2 + imu.rot_2 @ s2
        b1[k, :m], sig1[k, :m] = cam.bearings, np.maximum(cam.sigma_rad, MIN_SIGMA_RAD)
        ok1[k, :m] = np.all(np.isfinite(cam.bearings), axis=1)
        lev = bool(np.any(c1 != 0) or np.any(s2 != 0))
        if w.cam2 is not None and len(w.cam2):
            cam = w.cam2
            imu = cam.imu
            assert imu.rot_2 is not None and imu.beta_2 is not None
            m = len(cam)
            s1 = np.mean(cam.target_tags, axis=0) if len(cam.target_tags) else np.zeros(3)
            c2 = np.asarray(cam.camera_centre, dtype=float)
            t2[k, :m], c12[k, :m], c22[k, :m] = imu.times, imu.rot_1, imu.rot_2
            w12[k, :m] = imu.beta_1 + imu.rot_1 @ s1
            w22[k, :m] = imu.beta_2 + imu.rot_2 @ c2
            b2[k, :m], sig2[k, :m] = cam.bearings, np.maximum(cam.sigma_rad, MIN_SIGMA_RAD)
            ok2[k, :m] = np.all(np.isfinite(cam.bearings), axis=1)
            lev = lev or bool(np.any(c2 != 0) or np.any(s1 != 0))
            pairs = np.asarray(w.sync_pairs, dtype=np.int64).reshape(-1, 2)
            p = len(pairs)
            pair1[k, :p], pair2[k, :p] = pairs[:, 0], pairs[:, 1]
            okp[k, :p] = ok1[k, pairs[:, 0]] & ok2[k, pairs[:, 1]]
        lever[k] = lev
    b1 = np.where(ok1[..., None], b1, [0.0, 0.0, 1.0])
    b2 = np.where(ok2[..., None], b2, [0.0, 0.0, 1.0])
    b1 = b1 / np.linalg.norm(b1, axis=-1, keepdims=True)
    b2 = b2 / np.linalg.norm(b2, axis=-1, keepdims=True)
    return _Batch(nb, t1, c11, c21, w11, w21, b1, sig1, ok1, t2, c12, c22, w12, w22, b2, sig2, ok2,
                  pair1, pair2, okp, lever, lever_c1, lever_s2, beta2_1, beta1_1,
                  None if valid_1.all() else valid_1)


def _take_batch(bt: _Batch, idx: NDArray[np.int64]) -> _Batch:
    """The windows ``idx`` (repetitions allowed) of a stacked batch."""
    values = {f: (getattr(bt, f)[idx] if isinstance(getattr(bt, f), np.ndarray) else getattr(bt, f))
              for f in bt.__dataclass_fields__}
    values["n_windows"] = len(idx)
    return _Batch(**values)


def _directions(bt: _Batch) -> tuple[Array, Array]:
    """(``mu_j = C_1 b_j`` (B, n1, 3) in N1, ``nu_j = C_2 b'_j`` (B, n2, 3) in N2) of every bearing, computed once per
    batch (the linear rows, the pair rows and the refinement all use them)."""
    cached = bt.__dict__.get("_directions")
    if cached is None:
        # (einsum: a stacked matmul of one 3 x 3 per bearing takes numpy's slow small-matrix loop)
        cached = (np.einsum("bnij,bnj->bni", bt.c1_1, bt.b1), np.einsum("bnij,bnj->bni", bt.c2_2, bt.b2))
        bt.__dict__["_directions"] = cached
    return cached


def _camera1_rows(bt: _Batch) -> tuple[Array, Array, Array]:
    """Camera-1 rows (B, n1, 2, 16) of ``[A_x, A_r, -b]``, mu (B, n1, 3) and the tangent bases (B, n1, 3, 2)."""
    nb = bt.n_windows
    mu = _directions(bt)[0]
    tb = tangent_basis(mu)  # (B, n1, 3, 2)
    tbt = tb.swapaxes(-1, -2)  # (B, n1, 2, 3)
    n1 = mu.shape[1]
    rows1 = np.empty((nb, n1, 2, 16))
    rows1[..., 0:3] = tbt
    np.multiply(tbt, bt.t1[:, :, None, None], out=rows1[..., 3:6])
    np.multiply(tbt[..., :, None], bt.w2_1[:, :, None, None, :], out=rows1[..., 6:15].reshape(nb, n1, 2, 3, 3))
    rows1[..., 15] = -np.einsum("bnki,bni->bnk", tbt, bt.w1_1)
    return rows1, mu, tb


def _pair_vectors(bt: _Batch, mu: Array) -> tuple[Array, Array]:
    """``nu_j`` (camera 2, in N2) and ``mu_i`` of the synchronized pairs, (B, ns, 3) each."""
    rows_idx = np.arange(bt.n_windows)[:, None]
    return _directions(bt)[1][rows_idx, bt.pair2], mu[rows_idx, bt.pair1]


def _linear_rows(bt: _Batch) -> tuple[Array, Array, Array, Array]:
    """Camera-1 rows (B, n1, 2, 16) and pair rows (B, ns, 3, 16) of ``[A_x, A_r, -b]``, plus mu and the bases.

    The explicit pair rows (eq. 9, ``R nu + mu = 0``: three rows per pair); the solver uses their
    compressed equivalent, :func:`_compressed_pair_rows`."""
    rows1, mu, tb = _camera1_rows(bt)
    nb, ns = bt.n_windows, bt.pair1.shape[1]
    rows_p = np.zeros((nb, ns, 3, 16))
    if ns:
        nu, mu_p = _pair_vectors(bt, mu)
        for a in range(3):
            rows_p[:, :, a, 6 + 3 * a:9 + 3 * a] = nu
        rows_p[..., 15] = mu_p  # R nu + mu = 0
    return rows1, rows_p, mu, tb


def _compressed_pair_rows(nu: Array, mu_p: Array, wp: Array) -> Array:
    """10 rows (B, 10, 16) with the same Gram matrix as the weighted explicit pair rows (3 ns of them).

    Row a of pair j is ``w_j [0_6, nu_j^T in the columns of R's row a, 0, mu_ja]``. With the triangular factor
    ``[[R11, R12], [0, R22]]`` of the (ns x 6) matrix ``w [nu, mu]``, the rows ``[R11 | R12[:, a]]`` (placed in R's row
    a and column 15) give the same sums ``w^2 nu nu^T`` and ``w^2 nu mu_a``; the rest of column 15's sum, ``|R22|_F^2``,
    is one more row. The same least squares, so the same triangular factor of the whole stack (up to rounding and row
    signs, which nothing downstream depends on), from a QR of about a third of the rows.
    """
    nb, ns = wp.shape
    m = np.zeros((nb, max(ns, 6), 6))
    m[:, :ns, 0:3] = nu * wp[..., None]
    m[:, :ns, 3:6] = mu_p * wp[..., None]
    r = _triangular_factor(m)  # (B, 6, 6)
    rows = np.zeros((nb, 10, 16))
    for a in range(3):
        rows[:, 3 * a:3 * a + 3, 6 + 3 * a:9 + 3 * a] = r[:, 0:3, 0:3]
        rows[:, 3 * a:3 * a + 3, 15] = r[:, 0:3, 3 + a]
    rows[:, 9, 15] = np.sqrt(np.add.reduce(r[:, 3:6, 3:6].reshape(nb, 9) ** 2, 1))
    return rows


def _qr_factor(rows1: Array, w1: Array, pair_rows: Array) -> Array:
    """Upper-triangular factor (B, 16, 16) of the weighted camera-1 rows stacked on the (weighted) pair rows."""
    nb, n1 = rows1.shape[:2]
    npair = pair_rows.shape[1]
    stacked = np.zeros((nb, max(2 * n1 + npair, 16), 16))
    np.multiply(rows1, w1[:, :, None, None], out=stacked[:, :2 * n1].reshape(nb, n1, 2, 16))
    stacked[:, 2 * n1:2 * n1 + npair] = pair_rows
    return _triangular_factor(stacked)


def _triangular_factor(matrix: Array) -> Array:
    """``numpy.linalg.qr(matrix, mode="r")`` of (B, m, n) matrices, m >= n; one matrix by LAPACK ``dgeqrf`` directly
    (the same Householder factorization, without numpy's wrapper)."""
    if matrix.shape[0] != 1:
        return np.linalg.qr(matrix, mode="r")
    factor, _, _, info = _dgeqrf(matrix[0].T.copy().T, overwrite_a=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"QR factorization failed (dgeqrf info {info})")
    return np.triu(factor[:matrix.shape[2]])[None]


def _solve(matrix: Array, rhs: Array) -> Array:
    """``numpy.linalg.solve(matrix, rhs[..., None])[..., 0]`` for (B, n, n), (B, n); one window (B = 1) by LAPACK
    ``dgesv`` directly (the same LU with partial pivoting, without numpy's batched-call overhead). Raises
    LinAlgError on an exactly singular matrix, as numpy does."""
    if matrix.shape[0] != 1:
        return np.linalg.solve(matrix, rhs[..., None])[..., 0]
    _, _, x, info = _dgesv(matrix[0], rhs[0])
    if info > 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return x[None]


def _solve_or_lstsq(matrix: Array, rhs: Array) -> Array:
    """Batched ``matrix^{-1} rhs`` (B, n, n), (B, n); min-norm least squares where singular/ill-posed."""
    if matrix.shape[0] == 1:  # one system: the same tests on Python scalars
        m = matrix[0]
        _, _, x, info = _dgesv(m, rhs[0])
        diag = np.abs(m.diagonal())
        small = float(diag.min()) <= 1e-13 * max(float(diag.max()), 1e-300)
        if info == 0 and not small and math.isfinite(float(np.add.reduce(x))):
            return x[None]
        return (np.linalg.pinv(m, rcond=1e-12) @ rhs[0])[None]
    try:  # (numpy.linalg silences its own floating-point warnings)
        out = _solve(matrix, rhs)
        bad = ~np.isfinite(np.add.reduce(out, 1))
    except np.linalg.LinAlgError:
        out = np.zeros(rhs.shape)
        bad = np.ones(rhs.shape[0], dtype=bool)
    diag = np.abs(np.diagonal(matrix, axis1=1, axis2=2))
    bad |= np.minimum.reduce(diag, 1) <= 1e-13 * np.maximum(np.maximum.reduce(diag, 1), 1e-300)
    if bad.any():
        out[bad] = np.einsum("bij,bj->bi", np.linalg.pinv(matrix[bad], rcond=1e-12), rhs[bad])
    return out


def _eigenvalues_symmetric(matrix: Array) -> Array:
    """``numpy.linalg.eigvalsh`` of (B, n, n) symmetric matrices (lower triangle); one by LAPACK ``dsyevd``."""
    if matrix.shape[0] != 1:
        return np.linalg.eigvalsh(matrix)
    values, _, info = _dsyevd(matrix[0], compute_v=0, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"Eigenvalues did not converge (dsyevd info {info})")
    return values[None]


def _det3(m: Array) -> Array:
    """Determinants (...,) of 3 x 3 matrices (...,  3, 3) by cofactors."""
    return (m[..., 0, 0] * (m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1])
            - m[..., 0, 1] * (m[..., 1, 0] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 0])
            + m[..., 0, 2] * (m[..., 1, 0] * m[..., 2, 1] - m[..., 1, 1] * m[..., 2, 0]))


def _project_so3(matrix: Array) -> Array:
    """geometry.project_to_so3 of (B, 3, 3) matrices (SVD, ``U[:, 2]`` times ``sign det(U V^T)``); one matrix by LAPACK
    ``dgesvd`` directly."""
    if matrix.shape[0] != 1:
        u, _, vt = np.linalg.svd(matrix)
        u[..., :, 2] *= np.sign(_det3(u @ vt))[..., None]
        return u @ vt
    u, _, vt, info = _dgesvd(matrix[0])
    if info != 0:
        raise np.linalg.LinAlgError(f"SVD did not converge (dgesvd info {info})")
    rot = u @ vt
    det = float(_det3(rot))
    if det > 0:
        return rot[None]
    u[:, 2] *= np.sign(det)
    return (u @ vt)[None]


def _unconstrained(r_factor: Array) -> Array:
    """Minimizer (B, 15) of |R [z; 1]| (the closed form, R unconstrained), min-norm if rank deficient."""
    return -_solve_or_lstsq(r_factor[:, :15, :15], r_factor[:, :15, 15])


def _linear_unknowns(r_factor: Array, rot: Array) -> Array:
    """(xi_A, eta_A) (B, 6) minimizing the cost for given R_A (B, 3, 3)."""
    rhs = (r_factor[:, :6, 6:15] @ rot.reshape(-1, 9, 1))[..., 0] + r_factor[:, :6, 15]
    return -_solve_or_lstsq(r_factor[:, :6, :6], rhs)


def _mv(m: Array, v: Array) -> Array:
    """``M v`` for component-first arrays: M (3, 3, ...), v (3, ...)."""
    return m[:, 0] * v[0] + m[:, 1] * v[1] + m[:, 2] * v[2]


def _mtv(m: Array, v: Array) -> Array:
    """``M^T v`` for component-first arrays."""
    return m[0] * v[0] + m[1] * v[1] + m[2] * v[2]


def _cross(a: Array, b: Array) -> Array:
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _dot(a: Array, b: Array) -> Array:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@dataclass
class _Observations:
    """Both cameras' data for the refinement, each in its agent's window-start frame (N1 for camera 1, N2 for
    camera 2: there the residual and its Jacobian need no per-bearing rotation), stacked camera-first and
    component-major, (C, B, 3, N) with C the number of cameras and N the larger bearing count (padding has weight 0,
    and then every Gauss-Newton feature of it is 0): each camera's block is contiguous.

    Camera 1's ray is ``e + (xi + eta t) - fixed`` with ``e = R moving`` (``moving = w2``, ``fixed = w1``); camera 2's
    is ``e - fixed`` with ``e = R^T (moving - xi - eta t)`` (``moving = w1``, ``fixed = w2``). ``direction`` is the
    measured bearing in that frame (``C_1 b`` or ``C_2 b``); ``weight`` 1 / sigma, 0 for padding; ``sigma`` the
    bearing sigmas (1 for padding).
    """

    times: Array      # (C, B, 1, N)
    moving: Array     # (C, B, 3, N)
    fixed: Array      # (C, B, 3, N)
    direction: Array  # (C, B, 3, N)
    weight: Array     # (C, B, 1, N)
    sigma: Array      # (C, B, N)

    def take(self, idx: NDArray[np.int64]) -> _Observations:
        """The windows ``idx`` (repetitions allowed)."""
        return _Observations(self.times[:, idx], self.moving[:, idx], self.fixed[:, idx], self.direction[:, idx],
                             self.weight[:, idx], self.sigma[:, idx])

    def rays(self, xi: Array, eta: Array, rot: Array) -> tuple[Array, Array]:
        """(predicted unnormalized bearings in each camera's frame, ``e``), both (C, B, 3, N)."""
        e = np.empty(self.moving.shape)
        ray = np.empty(self.moving.shape)
        xi_c, eta_c = xi[:, :, None], eta[:, :, None]
        np.matmul(rot, self.moving[0], out=e[0])
        np.add(e[0], xi_c, out=ray[0])
        ray[0] += eta_c * self.times[0]
        ray[0] -= self.fixed[0]
        if len(e) == 2:
            inner = self.moving[1] - xi_c
            inner -= eta_c * self.times[1]
            np.matmul(rot.swapaxes(1, 2), inner, out=e[1])
            np.subtract(e[1], self.fixed[1], out=ray[1])
        return ray, e


def _observations(bt: _Batch) -> _Observations:
    """The refinement's :class:`_Observations` of a stacked batch."""
    nb, n1 = bt.t1.shape
    n2 = bt.t2.shape[1]
    nc = 2 if n2 else 1
    n = max(n1, n2)
    times = np.zeros((nc, nb, 1, n))
    moving, fixed, direction = np.zeros((nc, nb, 3, n)), np.zeros((nc, nb, 3, n)), np.zeros((nc, nb, 3, n))
    weight, sigma = np.zeros((nc, nb, 1, n)), np.ones((nc, nb, n))
    mu, nu = _directions(bt)
    cams = [(bt.t1, bt.w2_1, bt.w1_1, mu, bt.sig1, bt.ok1)]
    if nc == 2:
        cams.append((bt.t2, bt.w1_2, bt.w2_2, nu, bt.sig2, bt.ok2))
    for k, (t, mov, fix, direction_k, sig, ok) in enumerate(cams):
        m = t.shape[1]
        times[k, :, 0, :m] = t
        moving[k, :, :, :m] = mov.swapaxes(1, 2)
        fixed[k, :, :, :m] = fix.swapaxes(1, 2)
        direction[k, :, :, :m] = direction_k.swapaxes(1, 2)
        weight[k, :, 0, :m] = np.where(ok, 1.0 / sig, 0.0)
        sigma[k, :, :m] = sig
    return _Observations(times, moving, fixed, direction, weight, sigma)


#: iteratively reweighted (1 / lambda_j) solves of (xi_A, eta_A) with R_A fixed, before the refinement
DEPTH_REWEIGHTINGS = 3


def _masked_median(values: Array, mask: NDArray[np.bool_]) -> Array:
    """Per-row median of ``values[b][mask[b]]`` (B, N) -> (B,) as np.median; NaN for an empty row."""
    n = values.shape[1]
    if n and np.logical_and.reduce(mask, None):  # nothing masked (the usual case): the same two order statistics
        ordered = values.copy()
        ordered.sort(axis=1)
        return 0.5 * (ordered[:, (n - 1) // 2] + ordered[:, n // 2])
    ordered = np.sort(np.where(mask, values, np.inf), axis=1)
    count = mask.sum(axis=1)
    rows = np.arange(len(values))
    low = ordered[rows, np.maximum(count - 1, 0) // 2]
    high = ordered[rows, np.maximum(count, 1) // 2 - (count == 0)]
    with np.errstate(invalid="ignore"):
        middle = np.where(count % 2 == 1, low, 0.5 * (low + high))
    return np.where(count > 0, middle, np.nan)


def _collinearity(mu: Array, ok: NDArray[np.bool_], sigma: Array,
                  sigma_median: Array | None = None) -> tuple[Array, Array]:
    """Vectorized :func:`coop_common.collinearity_signal` of the camera-1 rays mu (B, N, 3) (``sigma_median``: the
    masked median of ``sigma`` when the caller has it)."""
    n = np.add.reduce(ok, 1)
    m = mu if _all(ok) else np.where(ok[..., None], mu, 0.0)
    second = m.swapaxes(1, 2) @ m / np.maximum(n, 1)[:, None, None]
    spread = np.sqrt(np.maximum(np.linalg.eigvalsh(second)[:, 1], 0.0))
    spread = np.where(n >= 2, spread, 0.0)
    median = _masked_median(sigma, ok) if sigma_median is None else sigma_median
    return spread * np.sqrt(n) / np.maximum(median, 1e-12), spread


def _scale_signals(bt: _Batch, xi: Array, eta: Array, rot: Array,
                   sigma_median: Array | None = None) -> tuple[Array, Array, Array, Array]:
    """Vectorized :func:`coop_common.scale_signal` (Property 1): (signal-to-noise, signal in rad), (B,),
    ``d(t)`` (B, n1, 3) (for :func:`coop_common.imu_motion_snr_batch`) and its non-affine RMS in metres (B,).

    ``d(t) = R_A beta_2 - beta_1`` at the camera-1 times minus its least-squares affine fit in t; its
    RMS over the mean camera-1 ray length, divided by ``median(sigma_1) / sqrt(n_1 + n_2)``
    (``sigma_median``: that median when the caller has it).
    """
    rot_t = rot.swapaxes(1, 2)
    disp = bt.beta2_1 @ rot_t
    disp -= bt.beta1_1
    ok = bt.ok1
    m = ok.astype(float)
    t = bt.t1
    # affine fit per window (normal equations of [1, t], masked)
    mt = m * t
    s0, s1, s2 = np.add.reduce(m, 1), np.add.reduce(mt, 1), np.add.reduce(mt * t, 1)
    det = s0 * s2 - s1 * s1
    safe = np.where(np.abs(det) > 1e-300, det, 1.0)
    y01 = np.stack([m, mt], axis=1) @ disp  # (B, 2, 3): sum m d, sum m t d
    y0, y1 = y01[:, 0], y01[:, 1]
    a0 = (s2[:, None] * y0 - s1[:, None] * y1) / safe[:, None]
    a1 = (s0[:, None] * y1 - s1[:, None] * y0) / safe[:, None]
    resid = disp - a0[:, None]
    resid -= a1[:, None] * t[..., None]
    rms = np.sqrt(_sum(m * _sum(resid * resid, 2), 1) / np.maximum(s0, 1))
    rms = np.where(s0 >= 3, rms, 0.0)
    ray = bt.w2_1 @ rot_t
    ray += xi[:, None]
    ray += eta[:, None] * t[..., None]
    ray -= bt.w1_1
    mean_dist = np.add.reduce(m * np.sqrt(np.add.reduce(ray * ray, 2)), 1) / np.maximum(s0, 1)
    signal = rms / np.maximum(mean_dist, 1e-12)
    n = s0 + (np.add.reduce(bt.ok2, 1) if bt.ok2.shape[1] else 0)
    sigma = _masked_median(bt.sig1, ok) if sigma_median is None else sigma_median
    noise = np.maximum(sigma, 1e-12) / np.sqrt(np.maximum(n, 1))
    return signal / noise, signal, disp, rms


def _depths(bt: _Batch, mu: Array, lin: Array, rot: Array) -> Array:
    """lambda_j = mu_j . (xi_A + eta_A t_j + R_A w2_j - w1_j), clipped to >= 0.1 x their median."""
    fixed = bt.w2_1 @ rot.swapaxes(1, 2)
    fixed -= bt.w1_1
    return _clipped_depths(np.add.reduce(fixed * mu, -1), mu, bt.t1, bt.ok1, lin)


def _clipped_depths(mu_fixed: Array, mu: Array, times: Array, ok: NDArray[np.bool_], lin: Array) -> Array:
    """:func:`_depths` from ``mu_j . (R_A w2_j - w1_j)`` (B, n): ``|that + mu_j . xi_A + t_j mu_j . eta_A|``, clipped."""
    nb = mu.shape[0]
    along = mu @ (lin.reshape(nb, 2, 3)).swapaxes(1, 2)  # (B, n, 2): mu . xi_A, mu . eta_A
    depth = np.abs(mu_fixed + along[..., 0] + times * along[..., 1])
    finite = np.isfinite(depth)
    typical = _masked_median(depth, ok & finite)
    if not (_all(np.isfinite(typical)) and _all(typical > 0)):
        typical = np.where(np.isfinite(typical) & (typical > 0), typical, 1.0)
    if not _all(finite):
        depth = np.where(finite, depth, typical[:, None])
    return np.maximum(depth, 0.1 * typical[:, None])


def _reweighted_linear_unknowns(bt: _Batch, rows1: Array, mu: Array, w1: Array, rot: Array, lin: Array,
                                iterations: int) -> Array:
    """(xi_A, eta_A) (B, 6) for fixed R_A from the camera-1 rows weighted by 1 / (sigma_j lambda_j).

    The algebraic residual is in metres; with the weights from the current depths it approximates the
    angular one, which removes the pull toward a small scale before the refinement. The right-hand side is
    ``-sum_j q_j [P_j f_j; t_j P_j f_j]`` with ``f_j = R_A w2_j - w1_j``, ``P_j = I - mu_j mu_j^T`` and
    ``q_j = (w_j / lambda_j)^2`` (one product per pass; ``P_j = T_j T_j^T`` for the rows' tangent bases).
    """
    nb = rows1.shape[0]
    a = rows1[..., :6].reshape(nb, -1, 6)
    fixed = bt.w2_1 @ rot.swapaxes(1, 2)
    fixed -= bt.w1_1
    mu_fixed = np.add.reduce(fixed * mu, -1)  # (B, n)
    proj_fixed = fixed - mu * mu_fixed[..., None]  # P_j f_j
    rhs_terms = np.concatenate([proj_fixed, proj_fixed * bt.t1[..., None]], axis=-1)  # (B, n, 6)
    for _ in range(iterations):
        weight = w1 / _clipped_depths(mu_fixed, mu, bt.t1, bt.ok1, lin)
        aw = a * np.repeat(weight, 2, axis=1)[..., None]
        normal = aw.swapaxes(1, 2) @ aw
        new = _solve_or_lstsq(normal, -((weight * weight)[:, None, :] @ rhs_terms)[:, 0])
        finite = np.isfinite(np.add.reduce(new, 1))
        lin = new if _all(finite) else np.where(finite[:, None], new, lin)
    return lin


def _gauss_newton_map() -> Array:
    """(324, 91): the Gram matrix (18 x 18, flattened) of the per-bearing features of :func:`_normal_equations`
    -> (``J~^T J~`` (81, row-major), ``J~^T r`` (9), cost). Features: 0 ``s``, 1 ``s t``, 2-4 ``s u``, 5-7 ``s t u``,
    8-10 ``s w``, 11-13 ``s e``, 14-16 ``r``, 17 ``u . r``."""
    out = np.zeros((18, 18, 91))

    def h(i: int, j: int, a: int, b: int, c: float) -> None:  # H~[i, j] (and its mirror) += c G[a, b]
        out[a, b, 9 * i + j] += c
        if i != j:
            out[a, b, 9 * j + i] += c

    for i in range(3):
        for j in range(3):
            d = 1.0 if i == j else 0.0
            if j >= i:
                h(i, j, 0, 0, d)  # sum s^2 P
                h(i, j, 2 + i, 2 + j, -1.0)
                h(3 + i, 3 + j, 1, 1, d)  # sum s^2 t^2 P
                h(3 + i, 3 + j, 5 + i, 5 + j, -1.0)
                h(6 + i, 6 + j, 11, 11, d)  # sum s^2 (|e|^2 I - e e^T - w w^T)
                h(6 + i, 6 + j, 12, 12, d)
                h(6 + i, 6 + j, 13, 13, d)
                h(6 + i, 6 + j, 11 + i, 11 + j, -1.0)
                h(6 + i, 6 + j, 8 + i, 8 + j, -1.0)
            h(i, 3 + j, 0, 1, d)  # sum s^2 t P
            h(i, 3 + j, 2 + i, 5 + j, -1.0)
            h(i, 6 + j, 2 + i, 8 + j, 1.0)  # -sum s^2 P [e]x = sum s^2 u w^T - [sum s^2 e]x
            h(3 + i, 6 + j, 5 + i, 8 + j, 1.0)
            for k in range(3):
                if _HAT_MAP[k, 3 * i + j]:
                    h(i, 6 + j, 0, 11 + k, -_HAT_MAP[k, 3 * i + j])
                    h(3 + i, 6 + j, 1, 11 + k, -_HAT_MAP[k, 3 * i + j])
    for i in range(3):
        out[0, 14 + i, 81 + i] += 1.0  # sum s P r = sum s r - sum s u (u . r)
        out[2 + i, 17, 81 + i] -= 1.0
        out[1, 14 + i, 84 + i] += 1.0
        out[5 + i, 17, 84 + i] -= 1.0
        out[8 + i, 17, 87 + i] += 1.0  # sum s (e x r + w (u . r))
        out[14 + i, 14 + i, 90] += 1.0  # cost
    for k, (a, b) in enumerate(((1, 2), (2, 0), (0, 1))):  # (sum (s e) x r)_k from sum (s e) r^T
        out[11 + a, 14 + b, 87 + k] += 1.0
        out[11 + b, 14 + a, 87 + k] -= 1.0
    return out.reshape(324, 91)


_GN_MAP = _gauss_newton_map()
_GN_USED = np.flatnonzero(np.any(_GN_MAP != 0, axis=1))  # the Gram entries the map reads
_GN_MAP_USED = np.ascontiguousarray(_GN_MAP[_GN_USED])


def _normal_equations(obs: _Observations, xi: Array, eta: Array, rot: Array) -> tuple[Array, Array, Array]:
    """Gauss-Newton terms of the whitened chordal residuals ``(u - b) / sigma`` of all bearings:
    (cost (B,), Hessian ``J^T J`` (B, 9, 9), gradient ``J^T r`` (B, 9)) over (xi, eta, delta), ``R <- R exp([delta]x)``.

    Each residual is taken in its camera's window-start frame (a rotation of the body-frame one: the
    same cost, ``J^T J`` and ``J^T r``). With ``u = a / |a|`` (``a`` the ray, :meth:`_Observations.rays`),
    ``du = P da / |a|``, ``P = I - u u^T``, and ``da = A T dp`` with ``A = (I, t I, -[e]x)`` and
    ``T = blockdiag(I, I, R)``, ``e = R w2`` for camera 1; ``da = -A T dp`` with ``T = blockdiag(R^T, R^T, I)``,
    ``e = -R^T (xi + eta t - w1)`` for camera 2. So ``J = +-s P A T`` (``s = 1 / (sigma |a|)``).

    The per-bearing Jacobian is never formed: with ``w = u x e``, ``P [e]x = [e]x - u w^T`` and
    ``[e]x^T P [e]x = |e|^2 I - e e^T - w w^T``, every block of ``J~^T J~ = sum s^2 (P, t P, -P [e]x)^T (...)``
    and of ``J~^T r`` is a sum of products of the per-bearing features ``(s, s t, s u, s t u, s w, s e, r, u.r)``:
    one Gram matrix (B, C, 18, 18) of those per camera (one batched matrix product for both cameras), then
    ``T^T (.) T`` on 9 x 9 blocks. The cost is the trace of its residual block.
    """
    cost, hess, grad, _ = _gauss_newton_terms(obs, xi, eta, rot)
    return cost, hess, grad


def _gauss_newton_terms(obs: _Observations, xi: Array, eta: Array, rot: Array
                        ) -> tuple[Array, Array, Array, Array]:
    """:func:`_normal_equations` and the chord ``|u - b|`` of every bearing (C, B, N) (for :func:`_angles`)."""
    nc, nb, _, n = obs.moving.shape
    ray, e = obs.rays(xi, eta, rot)
    norm = np.sqrt(np.add.reduce(ray * ray, 2, keepdims=True))  # (C, B, 1, N)
    np.maximum(norm, 1e-300, out=norm)
    scale = obs.weight / norm
    u = np.divide(ray, norm, out=ray)
    feat = np.empty((nc, nb, 18, n))
    feat[:, :, 0:1] = scale
    np.multiply(scale, obs.times, out=feat[:, :, 1:2])
    su = feat[:, :, 2:5]
    np.multiply(u, scale, out=su)
    np.multiply(su, obs.times, out=feat[:, :, 5:8])
    for k, (a, b) in enumerate(((1, 2), (2, 0), (0, 1))):  # s w = (s u) x e
        np.multiply(su[:, :, a], e[:, :, b], out=feat[:, :, 8 + k])
        feat[:, :, 8 + k] -= su[:, :, b] * e[:, :, a]
    np.multiply(e, scale, out=feat[:, :, 11:14])
    diff = u - obs.direction
    chord = np.sqrt(np.add.reduce(diff * diff, 2))  # (C, B, N)
    res = feat[:, :, 14:17]
    np.multiply(diff, obs.weight, out=res)
    np.add.reduce(u * res, 2, out=feat[:, :, 17])  # u . r
    gram = feat @ feat.swapaxes(2, 3)  # (C, B, 18, 18)
    # every entry of (H~, g~, cost) is a fixed linear combination of the Gram entries (_GN_MAP); then H = T^T H~ T,
    # g = +-T^T g~ with T = blockdiag(I, I, R) (camera 1) or blockdiag(R^T, R^T, I) (camera 2, sign -)
    terms = gram.reshape(nc, nb, 324)[..., _GN_USED] @ _GN_MAP_USED  # (C, B, 91)
    transform = np.zeros((nc, nb, 9, 9))
    transform[0, :, 0:6, 0:6] = _EYE6
    transform[0, :, 6:9, 6:9] = rot
    if nc == 2:
        rot_t = rot.swapaxes(1, 2)
        transform[1, :, 0:3, 0:3] = transform[1, :, 3:6, 3:6] = rot_t
        transform[1, :, 6:9, 6:9] = _EYE3
        terms[1, :, 81:90] *= -1.0  # J = -J~ T: g = -T^T g~
    hess = np.add.reduce(transform.swapaxes(2, 3) @ terms[..., :81].reshape(nc, nb, 9, 9) @ transform, 0)
    grad = np.add.reduce((terms[..., None, 81:90] @ transform)[..., 0, :], 0)
    cost = np.add.reduce(terms[..., 90], 0)
    return cost, hess, grad, chord


_EYE3, _EYE6, _EYE9 = np.eye(3), np.eye(6), np.eye(9)


def _angles_from_chords(obs: _Observations, chord: Array) -> tuple[Array, Array, Array]:
    """(angles (B, C N) between predicted and measured bearings, ``2 atan2(|u - b|, |u + b|)`` with
    ``|u + b|^2 = 4 - |u - b|^2`` for unit vectors; validity mask; behind-the-camera mask (angle above 90 deg)),
    cameras 1 then 2 (padded to the larger count, padding invalid). ``chord`` (C, B, N)."""
    nb = chord.shape[1]
    chord = chord.swapaxes(0, 1).reshape(nb, -1)
    plus = np.sqrt(np.maximum(4.0 - chord * chord, 0.0))
    valid = obs.weight.swapaxes(0, 1).reshape(nb, -1) > 0
    return 2.0 * np.arctan2(chord, plus), valid, (chord > plus) & valid


def _angles(obs: _Observations, xi: Array, eta: Array, rot: Array) -> tuple[Array, Array, Array]:
    """Angles (B, C N) between predicted and measured bearings (``2 atan2(|u - b|, |u + b|)``), cameras 1
    then 2 (camera-major, padded to the larger count: padding is invalid); the validity mask; the
    behind-the-camera mask (angle above 90 deg)."""
    ray, _ = obs.rays(xi, eta, rot)
    u = ray / np.maximum(np.sqrt(np.add.reduce(ray * ray, 2, keepdims=True)), 1e-300)
    diff = u - obs.direction
    return _angles_from_chords(obs, np.sqrt(np.add.reduce(diff * diff, 2)))


def _so3_exp(rotation_vector: Array) -> Array:
    """geometry.so3_exp (Rodrigues, Taylor series below 1e-4 rad) for (B, 3), with fewer numpy calls."""
    theta2 = np.add.reduce(rotation_vector * rotation_vector, 1)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, (1.0 - np.cos(safe)) / (safe * safe))
    k = (rotation_vector @ _HAT_MAP).reshape(-1, 3, 3)
    return np.eye(3) + a[:, None, None] * k + b[:, None, None] * (k @ k)


def _refine(obs: _Observations, xi: Array, eta: Array, rot: Array, iterations: int = 10):
    """Levenberg-Marquardt on the whitened angular residuals.

    Returns the refined ``xi, eta, R``, the Gauss-Newton Hessian ``J^T J`` (B, 9, 9) at the result,
    the final cost (sum of squared whitened residuals) and the chords ``|u - b|`` there (C, B, N).
    """
    nb = xi.shape[0]
    if nb == 1:
        return _refine_one(obs, xi, eta, rot, iterations)
    cost, hess, grad, chord = _gauss_newton_terms(obs, xi, eta, rot)
    damping = np.full(nb, 1e-6)
    active = np.ones(nb, dtype=bool)
    eye = np.eye(9)
    for iteration in range(iterations):
        if nb > 8 and 0 < active.sum() <= nb // 2:
            # most windows converged: continue on the others only (padding-free subset, fresh damping)
            idx = np.flatnonzero(active)
            sub = obs.take(idx)
            xs, es, rs, hs, cs, chs = _refine(sub, xi[idx], eta[idx], rot[idx], iterations - iteration)
            xi, eta, rot, hess, cost, chord = xi.copy(), eta.copy(), rot.copy(), hess.copy(), cost.copy(), chord.copy()
            xi[idx], eta[idx], rot[idx], hess[idx], cost[idx], chord[:, idx] = xs, es, rs, hs, cs, chs
            break
        diag = np.diagonal(hess, axis1=1, axis2=2)
        lhs = hess + damping[:, None, None] * (eye * (diag[:, None, :] + 1e-12))
        try:
            step = -_solve(lhs, grad)
        except np.linalg.LinAlgError:
            step = -np.einsum("bij,bj->bi", np.linalg.pinv(lhs), grad)
        step = np.where((active & np.isfinite(np.add.reduce(step, 1)))[:, None], step, 0.0)
        xi_n, eta_n = xi + step[:, 0:3], eta + step[:, 3:6]
        rot_n = rot @ _so3_exp(step[:, 6:9])
        cost_n, hess_n, grad_n, chord_n = _gauss_newton_terms(obs, xi_n, eta_n, rot_n)
        accept = active & (cost_n <= cost)
        xi = np.where(accept[:, None], xi_n, xi)
        eta = np.where(accept[:, None], eta_n, eta)
        rot = np.where(accept[:, None, None], rot_n, rot)
        if _any(accept):
            hess = np.where(accept[:, None, None], hess_n, hess)
            grad = np.where(accept[:, None], grad_n, grad)
            chord = np.where(accept[None, :, None], chord_n, chord)
        small = np.sqrt(np.add.reduce(step * step, 1)) < 1e-10 * (1.0 + np.sqrt(np.add.reduce(xi * xi, 1)))
        converged = (accept & ((cost - cost_n) <= 1e-9 * cost + 1e-30)) | small
        cost = np.where(accept, cost_n, cost)
        damping = np.where(accept, damping * 0.1, damping * 10.0)
        active = active & ~converged & (damping < 1e8)
        if not _any(active):
            break
    return xi, eta, rot, hess, cost, chord


def _so3_exp_one(rotation_vector: Array) -> Array:
    """:func:`_so3_exp` of one rotation vector (3,) -> (3, 3), the scalars in Python floats."""
    x, y, z = rotation_vector.tolist()
    theta2 = x * x + y * y + z * z
    if theta2 < 1e-8:  # theta < 1e-4
        a, b = 1.0 - theta2 / 6.0 + theta2**2 / 120.0, 0.5 - theta2 / 24.0 + theta2**2 / 720.0
    else:
        theta = math.sqrt(theta2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return _EYE3 + a * k + b * (k @ k)


def _refine_one(obs: _Observations, xi: Array, eta: Array, rot: Array, iterations: int = 10):
    """:func:`_refine` of one window (B = 1), the same Levenberg-Marquardt steps with the control flow in Python
    scalars (the batched masks cost more than the 9 x 9 solves here)."""
    cost, hess, grad, chord = _gauss_newton_terms(obs, xi, eta, rot)
    cost_now = float(cost[0])
    xi_now, eta_now, rot_now = xi[0], eta[0], rot[0]
    damping = 1e-6
    for _ in range(iterations):
        h = hess[0]
        lhs = h.copy()
        lhs.flat[::10] += damping * (h.diagonal() + 1e-12)
        _, _, solution, info = _dgesv(lhs, grad[0])
        step = -(np.linalg.pinv(lhs) @ grad[0]) if info > 0 else -solution
        if not math.isfinite(float(np.add.reduce(step))):
            break  # (the batched form takes a zero step there: the same point, converged)
        xi_n, eta_n = xi_now + step[0:3], eta_now + step[3:6]
        rot_n = rot_now @ _so3_exp_one(step[6:9])
        cost_n, hess_n, grad_n, chord_n = _gauss_newton_terms(obs, xi_n[None], eta_n[None], rot_n[None])
        new = float(cost_n[0])
        converged = False
        if new <= cost_now:
            xi_now, eta_now, rot_now, hess, grad, chord = xi_n, eta_n, rot_n, hess_n, grad_n, chord_n
            converged = (cost_now - new) <= 1e-9 * cost_now + 1e-30
            cost_now = new
            damping *= 0.1
        else:
            damping *= 10.0
        step_norm = math.sqrt(float(step @ step))
        if converged or step_norm < 1e-10 * (1.0 + math.sqrt(float(xi_now @ xi_now))) or damping >= 1e8:
            break
    return xi_now[None], eta_now[None], rot_now[None], hess, np.array([cost_now]), chord


#: chart re-centrings in stage 1 (unit depths) and stage 2 (1/lambda weights), at most
CHART_ITERATIONS = (1, 2)
#: re-centre a window's chart again only if its best candidate moved it by more than this (|q| ~ angle/2)
RECENTRE_TOLERANCE = 3e-3
#: multi-chart start when the first chart's best root is farther than this from R_0 (or none is real)
MULTI_START_ANGLE_DEG = 30.0
#: restart the refinement from other candidates when its angular RMS exceeds this many sigmas
#: (at the optimum it is about sqrt(2) sigma)
RETRY_RMS_SIGMA = 3.0
#: ... and call the window inconsistent when it still exceeds this many sigmas after the restarts
INCONSISTENT_RMS_SIGMA = 10.0
#: stage-2 passes (depths -> weights -> QR -> three quadrics)
STAGE2_REWEIGHTINGS = 1
_HALF_TURNS = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                        np.diag([-1.0, -1.0, 1.0])])


def _cost_at(r_factor: Array, rot: Array) -> Array:
    """Cost ``J(R) = |R_22 [vec R; 1]|^2`` (B,) of the eliminated system at rotations (B, 3, 3)."""
    aug = np.concatenate([rot.reshape(-1, 9), np.ones((rot.shape[0], 1))], axis=1)
    return np.sum(np.einsum("bij,bj->bi", r_factor[:, 6:16, 6:16], aug) ** 2, axis=1)


@dataclass
class _Candidates:
    """The last chart's candidate roots of :func:`_analytic_stage`: ``q`` (B, 8, 3) in the chart centred at
    ``centre`` (B, 3, 3); their rotations are ``centre R(q)`` (:meth:`rotations`, formed only when asked for)."""

    q: Array
    centre: Array

    def rotations(self, k: int, which: NDArray[np.bool_]) -> Array:
        """Rotations (m, 3, 3) of window ``k``'s candidates ``which`` (8,)."""
        return self.centre[k] @ cayley_rotation(self.q[k][which])


def _chart_quadrics(r_block: Array, centre: Array) -> Array:
    """``E = R_22 blockdiag(kron(R_c, I), 1) L`` (B, 10, 10) for the eliminated rows ``R_22`` (B, 10, 10) and chart
    centres ``R_c`` (B, 3, 3): ``E v(q) = s [vec(R_c R(q)); 1]`` residuals (module docstring, step 3)."""
    nb = r_block.shape[0]
    # (X kron(R, I))[i, 3 c + e] = sum_a X[i, 3 a + e] R[a, c]: R^T times each row of X seen as a 3 x 3 matrix
    rotated = (centre.swapaxes(1, 2)[:, None] @ r_block[:, :, :9].reshape(nb, 10, 3, 3)).reshape(nb, 10, 9)
    return np.concatenate([rotated, r_block[:, :, 9:]], axis=2) @ CAYLEY_LIFT


def _analytic_stage(r_factor: Array, centre: Array,
                    iterations: int) -> tuple[Array, Array, NDArray, _Candidates]:
    """Steps 3-5 of the module docstring, with the chart re-centred on the best candidate.

    Each iteration builds the three quadrics in the chart centred at ``centre``, solves them with
    :mod:`polysolve`, evaluates the full cost ``J(q)`` of every real / near-real root and of the
    centre itself (so the cost never increases), and moves the centre to the best. Noise-free the
    truth is a root in any chart; with noise the re-centring removes the linearization error of the
    first chart (a far-off closed-form ``R_0``, typical with one camera). Returns the rotation
    (B, 3, 3), the candidate costs of the last iteration (B, 8; inf for non-real roots), whether
    any real root was found there, and the candidates (:class:`_Candidates`).
    """
    nb = r_factor.shape[0]
    if iterations < 1 or not nb:
        return (centre.copy(), np.full((nb, 8), np.inf), np.zeros(nb, dtype=bool),
                _Candidates(np.zeros((nb, 8, 3)), np.broadcast_to(_EYE3, (nb, 3, 3)).copy()))
    todo = np.arange(nb)
    r_block = r_factor[:, 6:16, 6:16]
    for _ in range(iterations):  # (the first pass takes every window and sets costs, candidates, has_root)
        if not todo.size:
            break
        m = todo.size
        every = m == nb
        here = centre if every else centre[todo]
        e_mat = _chart_quadrics(r_block if every else r_block[todo], here)  # (m, 10, 10)
        h_rows = e_mat.swapaxes(1, 2) @ e_mat[:, :, 1:4]  # (m, 10, 3): columns 1-3 of H = E^T E
        coefficients = h_rows.swapaxes(1, 2)  # rows q_1..q_3 of H v(q) = 0 (H symmetric)
        coefficients = coefficients / np.maximum(np.sqrt(_sum((coefficients * coefficients).reshape(m, 30), 1)),
                                                 1e-300)[:, None, None]
        roots = polysolve.solve_quadratic_systems(coefficients, newton_steps=NEWTON_STEPS)
        usable = roots.is_real | roots.is_near_real
        cand = np.where(usable[..., None], roots.roots.real, 0.0)  # (m, 8, 3) (NaN of the unusable ones dropped)
        big = np.empty((m, 8, 4))
        big[..., 0] = 1.0
        big[..., 1:] = cand
        mono = (big[..., :, None] * big[..., None, :]).reshape(m, 8, 16)[..., polysolve._PRODUCT_INDEX]
        resid = mono @ e_mat.swapaxes(1, 2)  # (m, 8, 10): E v(q) of every candidate
        norm2 = _sum(cand * cand, 2)
        cost = np.where(usable, _sum(resid * resid, 2) / (1.0 + norm2) ** 2, np.inf)
        best = np.argmin(cost, axis=1)
        rows = np.arange(m)
        centre_cost = _sum(e_mat[:, :, 0] * e_mat[:, :, 0], 1)  # q = 0
        improve = cost[rows, best] < centre_cost
        q_best = np.where(improve[:, None], cand[rows, best], 0.0)
        if every:
            costs, cand_q, cand_centre, has_root = cost, cand, here, usable.any(axis=1)
            centre = centre @ cayley_rotation(q_best)
        else:
            costs[todo], cand_q[todo], cand_centre[todo] = cost, cand, here
            has_root[todo] = usable.any(axis=1)
            centre[todo] = here @ cayley_rotation(q_best)
        # a move of |q| ~ angle / 2 leaves a linearization error of order |q|^2: below the tolerance
        # the refinement takes over; only the windows that moved more are solved again
        todo = todo[_sum(q_best * q_best, 1) >= RECENTRE_TOLERANCE ** 2]
    return centre, costs, has_root, _Candidates(cand_q, cand_centre)


def _solve_guarded(windows: list[CoopWindow]) -> list[Solution]:
    """_solve_batch, and when a degenerate window makes a batched factorization singular, each window
    alone; a window that is singular by itself gets a ``degenerate: ...`` status (never an exception)."""
    try:
        with np.errstate(divide="ignore", invalid="ignore"):
            return _solve_batch(windows)
    except np.linalg.LinAlgError as exc:
        if len(windows) == 1:
            n2 = len(windows[0].cam2) if windows[0].cam2 is not None else 0
            return [Solution(status=f"degenerate: singular system ({exc}) with {len(windows[0].cam1)} camera-1 "
                                    f"and {n2} camera-2 bearings, {len(windows[0].sync_pairs)} synchronized pairs",
                             extra={"method": METHOD})]
        return [sol for w in windows for sol in _solve_guarded([w])]


def solve_analytic_batch(windows: Sequence[CoopWindow]) -> list[Solution]:
    """Method A for many windows at once (numpy-vectorized over windows); see the module docstring.

    Windows of different sizes are padded (padding has zero weight). Returns one :class:`Solution`
    per window, in order, as :func:`coop_common.finish` builds them (shared statuses: "too_few_bearings",
    "no_relative_acceleration ... (Property 1)"; plus "degenerate: condition number ..." when the
    Jacobian of the refinement is rank deficient). ``extra`` holds ``xi_a, eta_a, rot_a`` (the
    window-start state, for ``ml``), ``candidate_count``, ``unrefined`` (P, V, R before the
    refinement), ``linear_rotation_a`` (R_0), ``behind_camera`` and ``runtime_us`` (the batch time
    divided by the number of windows).
    """
    start = time.perf_counter()
    windows = list(windows)
    out: list[Solution | None] = [None] * len(windows)
    todo = []
    for k, w in enumerate(windows):
        status = count_status(w)
        if status is None and len(w.cam1) < MIN_CAMERA1_BEARINGS:
            status = f"too_few_bearings: {len(w.cam1)} from camera 1 (need {MIN_CAMERA1_BEARINGS})"
        if status is not None:
            out[k] = Solution(status=status, extra={"method": METHOD})
        else:
            todo.append(k)
    for at in range(0, len(todo), BATCH_CHUNK):  # chunks keep the stacked arrays in cache
        chunk = todo[at:at + BATCH_CHUNK]
        for k, sol in zip(chunk, _solve_guarded([windows[k] for k in chunk]), strict=True):
            out[k] = sol
    elapsed_us = (time.perf_counter() - start) * 1e6 / max(len(windows), 1)
    for sol in out:
        assert sol is not None
        sol.extra["runtime_us"] = elapsed_us
    return [sol for sol in out if sol is not None]


def _solve_batch(windows: list[CoopWindow]) -> list[Solution]:
    """The vectorized method A on windows that passed the bearing count."""
    nb = len(windows)
    bt = _stack(windows)
    rows1, mu, _ = _camera1_rows(bt)
    np_valid = bt.okp.sum(axis=1) if bt.okp.shape[1] else np.zeros(nb, dtype=np.int64)

    # stage 1: camera-1 rows at a common depth of 1 m (angles times metres)
    w1 = np.where(bt.ok1, 1.0 / bt.sig1, 0.0)
    if bt.pair1.shape[1]:
        rows_idx = np.arange(nb)[:, None]
        sig_p = np.hypot(bt.sig1[rows_idx, bt.pair1], bt.sig2[rows_idx, bt.pair2])
        wp = np.where(bt.okp, 1.0 / sig_p, 0.0)
        pair_rows = _compressed_pair_rows(*_pair_vectors(bt, mu), wp)
    else:
        pair_rows = np.zeros((nb, 0, 16))
    r_factor = _qr_factor(rows1, w1, pair_rows)
    z = _unconstrained(r_factor)
    rot0 = _project_so3(z[:, 6:15].reshape(nb, 3, 3))
    finite0 = np.isfinite(np.add.reduce(rot0.reshape(nb, 9), 1))
    if not _all(finite0):
        rot0 = np.where(finite0[:, None, None], rot0, _EYE3)
    # first chart: centred at the closed form R_0. Where the best root lies far from R_0 (R_0 was poor,
    # typical with one camera) or there is no real root, also try the charts centred at R_0 turned by
    # 180 deg about each axis (their union covers SO(3) well) and keep the least cost.
    rot_a, _, found, _ = _analytic_stage(r_factor, rot0, 1)
    cos_moved = (_sum((rot0 * rot_a).reshape(nb, 9), 1) - 1.0) / 2.0  # trace(R_0^T R_A) = 1 + 2 cos(angle)
    retry = np.flatnonzero(~found | (cos_moved < np.cos(np.radians(MULTI_START_ANGLE_DEG))))
    if retry.size:
        centres = (rot0[retry, None] @ _HALF_TURNS[None, 1:]).reshape(-1, 3, 3)  # (3 R, 3, 3)
        rf = np.repeat(r_factor[retry], 3, axis=0)
        rot_multi, _, _, _ = _analytic_stage(rf, centres, 1)
        options = np.concatenate([rot_a[retry, None], rot_multi.reshape(-1, 3, 3, 3)], axis=1)  # (R, 4, ...)
        option_cost = _cost_at(np.repeat(r_factor[retry], 4, axis=0),
                               options.reshape(-1, 3, 3)).reshape(-1, 4)
        rot_a[retry] = options[np.arange(retry.size), np.argmin(option_cost, axis=1)]
    rot_a, _, _, _ = _analytic_stage(r_factor, rot_a, CHART_ITERATIONS[0] - 1)

    # stage 2: whitened angles, rows reweighted by 1 / lambda_j from the previous solution (repeated)
    lin = _linear_unknowns(r_factor, rot_a)
    for _ in range(STAGE2_REWEIGHTINGS):
        lin = _reweighted_linear_unknowns(bt, rows1, mu, w1, rot_a, lin, 1)
        r_factor = _qr_factor(rows1, w1 / _depths(bt, mu, lin, rot_a), pair_rows)
        rot_a, costs, has_root, candidates = _analytic_stage(r_factor, rot_a, CHART_ITERATIONS[1])
        lin = _linear_unknowns(r_factor, rot_a)  # (the start of the next pass, and of the final reweighting)
    usable_count = np.isfinite(costs).sum(axis=1)
    lin = _reweighted_linear_unknowns(bt, rows1, mu, w1, rot_a, lin, DEPTH_REWEIGHTINGS)
    xi_a, eta_a = lin[:, 0:3], lin[:, 3:6]
    unrefined = (xi_a.copy(), eta_a.copy(), rot_a.copy())

    obs = _observations(bt)
    xi_a, eta_a, rot_a, hess_all, cost, chord = _refine(obs, xi_a, eta_a, rot_a)
    angle, valid, behind = _angles_from_chords(obs, chord)

    # a refinement that ends far above the noise level started in the wrong basin: restart it from
    # every other real root, the four half-turn charts of R_0 and the half turns of the result
    sig_all = obs.sigma.swapaxes(0, 1).reshape(nb, -1)  # (aligned with the angles: cameras 1 then 2, padded)
    sig_med = _masked_median(sig_all, valid)
    rms = np.sqrt(np.sum(np.where(valid, angle, 0.0) ** 2, axis=1) / np.maximum(valid.sum(axis=1), 1))
    retry = np.flatnonzero(rms > RETRY_RMS_SIGMA * sig_med)
    n_restarts = np.zeros(nb, dtype=np.int64)
    if retry.size:
        starts, owner = [], []
        for k in retry:
            ok = np.isfinite(costs[k])
            options = [candidates.rotations(k, ok), rot0[k] @ _HALF_TURNS, rot_a[k] @ _HALF_TURNS[1:]]
            options = np.concatenate(options, axis=0)
            starts.append(options)
            owner += [k] * len(options)
        owner_a = np.array(owner)
        start_rot = np.concatenate(starts, axis=0)
        sub = _take_batch(bt, owner_a)
        lin0 = _linear_unknowns(r_factor[owner_a], start_rot)
        lin0 = _reweighted_linear_unknowns(sub, rows1[owner_a], mu[owner_a], w1[owner_a], start_rot, lin0,
                                           DEPTH_REWEIGHTINGS)
        sub_obs = obs.take(owner_a)
        xs, es, rs, hs, cs, _ = _refine(sub_obs, lin0[:, :3], lin0[:, 3:6], start_rot)
        for k in retry:
            mine = np.flatnonzero(owner_a == k)
            best = mine[np.argmin(np.where(np.isfinite(cs[mine]), cs[mine], np.inf))]
            n_restarts[k] = mine.size
            if cs[best] < cost[k]:
                xi_a[k], eta_a[k], rot_a[k], hess_all[k], cost[k] = xs[best], es[best], rs[best], hs[best], cs[best]
        angle, valid, behind = _angles(obs, xi_a, eta_a, rot_a)
    col = np.sqrt(np.maximum(np.diagonal(hess_all, axis1=1, axis2=2), 1e-300))
    normalized = hess_all / (col[:, :, None] * col[:, None, :])
    eig = _eigenvalues_symmetric(normalized)
    # eigenvalues of the normalized Hessian are squared singular values; floor at 1e-32 (cond <= 1e16)
    cond_all = np.sqrt(np.abs(eig[:, -1]) / np.maximum(eig[:, 0], 1e-32 * np.abs(eig[:, -1]) + 1e-300))

    sig1_median = _masked_median(bt.sig1, bt.ok1)
    snr_all, signal_all, disp_all, _ = _scale_signals(bt, xi_a, eta_a, rot_a, sig1_median)
    imu_snr_all, imu_signal_all = imu_motion_snr_batch(windows, bt.t1, disp_all, bt.valid_1)
    col_snr, col_spread = _collinearity(mu, bt.ok1, bt.sig1, sig1_median)
    rms_final = np.sqrt(np.sum(np.where(valid, angle, 0.0) ** 2, axis=1) / np.maximum(valid.sum(axis=1), 1))
    refs = _reference_arrays(windows)
    covariances = _state_covariances(refs, hess_all, rot_a)
    p0_all, v0_all, r0_all = _states_at_reference(refs, *unrefined)
    p_all, v_all, r_all = _states_at_reference(refs, xi_a, eta_a, rot_a)
    finite_all = np.isfinite(np.add.reduce(xi_a + eta_a, 1) + np.add.reduce(rot_a.reshape(nb, 9), 1))
    n_behind_all, n_valid_all = behind.sum(axis=1), valid.sum(axis=1)
    cov_ok = ~np.isnan(np.add.reduce(covariances.reshape(nb, -1), 1))
    # per-window values as Python scalars in one conversion each (the loop below only assembles the Solutions)
    finite_costs = np.isfinite(costs)
    cost_rows = np.sort(np.where(finite_costs, costs, np.inf), axis=1).tolist()
    n_costs = np.add.reduce(finite_costs, 1).tolist()
    cond_l, n_behind_l, n_valid_l = cond_all.tolist(), n_behind_all.tolist(), n_valid_all.tolist()
    snr_l, signal_l, usable_l = snr_all.tolist(), signal_all.tolist(), usable_count.tolist()
    has_root_l, lever_l, pairs_l = has_root.tolist(), bt.lever_arms.tolist(), np.asarray(np_valid).tolist()
    restarts_l, finite_l, cov_ok_l = n_restarts.tolist(), finite_all.tolist(), cov_ok.tolist()
    imu_snr_l, imu_signal_l = imu_snr_all.tolist(), imu_signal_all.tolist()
    col_snr_l, col_spread_l = col_snr.tolist(), col_spread.tolist()
    rms_l, sig_med_l = rms_final.tolist(), sig_med.tolist()
    xi_c, eta_c, rot_c = xi_a.copy(), eta_a.copy(), rot_a.copy()  # (one copy each: the rows are the windows' own)
    out: list[Solution] = []
    for k, w in enumerate(windows):
        cond = cond_l[k]
        n_behind = n_behind_l[k]
        n_valid = n_valid_l[k]
        info = {
            "method": METHOD, "xi_a": xi_c[k], "eta_a": eta_c[k], "rot_a": rot_c[k],
            "scale_snr": snr_l[k], "scale_signal_rad": signal_l[k],
            "candidate_count": usable_l[k],
            "real_root_found": has_root_l[k],
            "unrefined": {"position": p0_all[k], "velocity": v0_all[k], "rotation": r0_all[k]},
            "linear_rotation_a": rot0[k],
            "chart_iterations": CHART_ITERATIONS,
            "behind_camera": n_behind,
            "lever_arms": lever_l[k],
            "sync_pairs_used": pairs_l[k],
            "restarts": restarts_l[k],
        }
        if not finite_l[k]:
            out.append(Solution(status="solver_failed: non-finite solution", extra=info))
            continue
        sol = Solution(status="ok", position=p_all[k], velocity=v_all[k], rotation=r_all[k],
                       candidate_costs=cost_rows[k][:n_costs[k]],
                       residual_rms_rad=rms_l[k], condition_number=cond,
                       covariance=covariances[k] if cov_ok_l[k] else None, extra=info)
        imu_snr, imu_signal = imu_snr_l[k], imu_signal_l[k]
        info["imu_motion_snr"] = imu_snr
        snr, spread = col_snr_l[k], col_spread_l[k]
        info["collinear_spread_rad"], info["collinear_snr"] = spread, snr
        if snr < COLLINEAR_SNR_MIN:
            # every camera-1 ray (in N1) along one line: the range along it (and, for the bearings, R_A about it) is
            # not observable. Checked first: it depends on the data only, where Property 1 below depends on R_A
            # (gravity cancels only with the right one), which is then arbitrary
            sol.status = (f"collinear_bearings: angular spread {spread:.2g} rad, signal-to-noise {snr:.2g} "
                          "of the camera-1 rays")
            out.append(sol)
            continue
        imu_status = imu_motion_status(imu_snr, imu_signal)
        if snr_l[k] < SCALE_SNR_MIN or imu_status:  # as coop_common.finish: the scale is not trustworthy, R is
            sol.status = (f"no_relative_acceleration: scale SNR {snr_l[k]:.2g} (Property 1)"
                          if snr_l[k] < SCALE_SNR_MIN else imu_status)
            sol.position = sol.velocity = sol.covariance = None
            out.append(sol)
            continue
        if sol.status == "ok" and (cond > MAX_CONDITION or not math.isfinite(cond)):
            sol.status = (f"degenerate: condition number {cond:.3g} of the (xi, eta, R) Jacobian "
                          f"> {MAX_CONDITION:.0e} (collinear bearings or too little motion)")
        elif sol.status == "ok" and n_behind > 0.5 * n_valid:
            sol.status = f"degenerate: {n_behind} of {n_valid} bearings behind the camera"
        elif sol.status == "ok" and rms_l[k] > INCONSISTENT_RMS_SIGMA * sig_med_l[k]:
            detail = (f"angular residual RMS {rms_l[k]:.3g} rad = {rms_l[k] / sig_med_l[k]:.3g} sigma "
                      f"after {restarts_l[k]} restarts")
            model, why = model_error_rad(w, float(np.linalg.norm(p_all[k])), uses_pairs=False)
            if model > 0 and rms_l[k] <= INCONSISTENT_RMS_SIGMA * sig_med_l[k] + model:
                sol.status = (f"model_error: {detail}, within this method's approximation (~{model:.2g} rad: "
                              f"{why}); ml models the tags and IMU errors")
            else:
                sol.status = f"inconsistent: {detail} (wrong basin or outliers)"
        out.append(sol)
    return out


def _reference_arrays(windows: Sequence[CoopWindow]) -> dict[str, Array]:
    """The windows' reference preintegration (at t_ref) stacked: C1, C2 (B, 3, 3), t (B,), beta, velocity (B, 3)."""
    refs = [w.reference for w in windows]
    if any(r.rot_2 is None or r.vel_2 is None or r.beta_2 is None for r in refs):
        raise ValueError("cooperative windows need both agents' reference preintegration")
    if len(refs) == 1:  # (one window: views, no stacking)
        r = refs[0]
        return {"c1": r.rot_1[:1], "c2": r.rot_2[:1], "t": np.asarray(r.times[:1], dtype=float),  # type: ignore[index]
                "beta1": r.beta_1[:1], "beta2": r.beta_2[:1], "vel1": r.vel_1[:1], "vel2": r.vel_2[:1]}  # type: ignore[index]
    return {"c1": np.array([r.rot_1[0] for r in refs]), "c2": np.array([r.rot_2[0] for r in refs]),  # type: ignore[index]
            "t": np.array([float(r.times[0]) for r in refs]),
            "beta1": np.array([r.beta_1[0] for r in refs]), "beta2": np.array([r.beta_2[0] for r in refs]),  # type: ignore[index]
            "vel1": np.array([r.vel_1[0] for r in refs]), "vel2": np.array([r.vel_2[0] for r in refs])}  # type: ignore[index]


def _states_at_reference(refs: dict[str, Array], xi: Array, eta: Array, rot: Array) -> tuple[Array, Array, Array]:
    """problem.coop_state_at_reference for stacked windows: (P, V, R_B1_B2) at t_ref, (B, 3), (B, 3), (B, 3, 3)."""
    c1t = refs["c1"].swapaxes(1, 2)
    xi_ref = xi + eta * refs["t"][:, None] + (rot @ refs["beta2"][..., None])[..., 0] - refs["beta1"]
    eta_ref = eta + (rot @ refs["vel2"][..., None])[..., 0] - refs["vel1"]
    return (c1t @ xi_ref[..., None])[..., 0], (c1t @ eta_ref[..., None])[..., 0], c1t @ rot @ refs["c2"]


def _state_covariances(refs: dict[str, Array], hess: Array, rot: Array) -> Array:
    """Covariances (B, 9, 9) of (P, V, phi) at t_ref from the Gauss-Newton Hessians over (xi, eta, delta).

    ``P = C1^T (xi + eta t + R beta2 - beta1)``, ``V = C1^T (eta + R gamma2 - gamma1)``,
    ``R_ref = C1^T R C2``; with ``R <- R exp([delta]x)``: ``dP/ddelta = -C1^T R [beta2]x``,
    ``dV/ddelta = -C1^T R [gamma2]x``, and ``C1^T R exp([delta]x) C2 = exp([C1^T R delta]x) R_ref``, so the
    rotation error on the left, in B1 at t_ref, is ``phi = C1^T R delta``. NaN where the Hessian is singular
    (2-norm condition number, the ratio of its extreme eigenvalues, above 1e15). ``refs``: :func:`_reference_arrays`.
    """
    nb = hess.shape[0]
    c1t = refs["c1"].swapaxes(1, 2)
    c1t_rot = c1t @ rot
    jac = np.zeros((nb, 9, 9))
    jac[:, 0:3, 0:3] = jac[:, 3:6, 3:6] = c1t
    jac[:, 0:3, 3:6] = refs["t"][:, None, None] * c1t
    hats = (np.stack([refs["beta2"], refs["vel2"]], axis=1) @ _HAT_MAP).reshape(nb, 2, 3, 3)
    jac[:, 0:6, 6:9] = (-c1t_rot[:, None] @ hats).reshape(nb, 6, 3)
    jac[:, 6:9, 6:9] = c1t_rot
    finite = np.isfinite(np.add.reduce(hess.reshape(nb, 81), 1))
    if not _all(finite):
        hess = np.where(finite[:, None, None], hess, 0.0)
    eig = _eigenvalues_symmetric(hess)  # ascending; a Gauss-Newton Hessian is symmetric positive semi-definite
    with np.errstate(divide="ignore", invalid="ignore"):
        det_ok = finite & (np.abs(eig[:, -1]) < 1e15 * np.abs(eig[:, 0]))
    if nb == 1 and det_ok[0]:
        _, _, inverse, info = _dgesv(hess[0], _EYE9)
        if info > 0:
            raise np.linalg.LinAlgError("Singular matrix")
        cov_z = inverse[None]
    else:
        cov_z = np.linalg.inv(hess if _all(det_ok) else np.where(det_ok[:, None, None], hess, np.eye(9)))
    cov = jac @ cov_z @ jac.swapaxes(1, 2)
    cov = 0.5 * (cov + cov.swapaxes(1, 2))
    return cov if _all(det_ok) else np.where(det_ok[:, None, None], cov, np.nan)


def solve_analytic(window: CoopWindow) -> Solution:
    """Method A for one window (B1 observes B2, camera 2 optional); see the module docstring."""
    return solve_analytic_batch([window])[0]
