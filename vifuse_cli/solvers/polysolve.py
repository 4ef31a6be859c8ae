"""Three quadratic equations in three unknowns, by the Macaulay-matrix eigenvalue method (no I/O).

The method is the truncated-normal-form eigenvalue method of Telen, Mourrain and Van Barel
("Solving polynomial systems via truncated normal forms", SIAM J. Matrix Anal. Appl. 2018),
specialised to three dense quadrics, whose Bezout number is 8:

1. **Projective chart.** Each quadric ``f_i(x)`` is written as a symmetric 4x4 form
   ``f_i = X^T Q_i X`` with ``X = (1, x)``. A fixed random orthogonal ``T`` (``X = T Y``) moves the
   plane at infinity to a generic position, so all 8 projective solutions are affine in the new
   chart ``Y = (1, y)``; solutions at infinity of the original system (possible when fewer than 8
   are finite) come back with ``X_0 ~ 0`` and are flagged, not mistaken for finite roots.
2. **Macaulay matrix of degree 4** (30 x 35): rows ``m * g_i`` for the 10 monomials ``m`` of degree
   <= 2 and the three transformed quadrics ``g_i``; columns the 35 monomials of degree <= 4. Its
   rank is 27 (the three Koszul syzygies ``g_i g_j - g_j g_i`` live in degree 4) and its null space
   ``N`` (35 x 8) is spanned by the evaluations of the monomials at the 8 roots:
   ``N = V K`` with ``V[m, k] = m(y_k)`` and ``K`` invertible. Degree 3 is not enough: the basis
   must live in degree <= 3 and its shifts by a variable in degree <= 4. For batches ``N`` is computed in two
   small steps (``_macaulay_null_space``): its degree <= 3 rows are the null space of the degree-3
   Macaulay matrix (12 x 20, rank 12: orthonormal, by QR), its degree-4 rows follow from a 15 x 15
   solve with the degree-4 block of the rows of degree-2 multipliers (invertible when no root is at
   infinity: the generic chart); the 35 x 27 QR of the kept rows is the fallback.
3. **Basis choice.** QR with column pivoting on the rows of ``N`` of the 20 monomials of degree
   <= 3 picks 8 monomials ``B`` whose block ``N_B`` is well conditioned.
4. **Multiplication matrix.** For a random linear form ``h = c . y``:
   ``M_h = N_B^{-1} N_{hB} = K^{-1} diag(h(y_k)) K``; its eigenvectors ``w_k`` give
   ``N w_k = V[:, k]``, the monomials evaluated at root ``k``, from which ``y_k`` is read
   (least squares over the basis rows ``y_j b`` against ``b``).
5. **Newton polish** (complex, in the generic chart where every root is finite), then back to the
   original chart ``x = X[1:] / X[0]``; real roots are those whose imaginary part vanishes to a
   tolerance, near-real ones are reported separately (near-double real roots split into a complex
   pair of tiny imaginary part by rounding).

Everything is vectorized over a batch of systems: ``solve_quadratic_systems`` takes ``(B, 3, 10)``.

Coefficient layout (dense, degree <= 2, this order)::

    MONOMIALS_DEG2 = [1, x, y, z, x^2, x y, x z, y^2, y z, z^2]
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack

_dgeqrf, _dormqr, _dgeqp3, _dgesv, _dgeev = lapack.dgeqrf, lapack.dormqr, lapack.dgeqp3, lapack.dgesv, lapack.dgeev

Array = NDArray[np.float64]

#: Names of the 10 coefficients of one quadric, in the order expected by every function here.
MONOMIALS_DEG2: tuple[str, ...] = ("1", "x", "y", "z", "x^2", "xy", "xz", "y^2", "yz", "z^2")

BEZOUT_NUMBER = 8


def _graded_exponents(max_degree: int) -> list[tuple[int, int, int]]:
    """Exponents of all monomials in 3 variables of degree <= max_degree, graded, then lex (x > y > z)."""
    out: list[tuple[int, int, int]] = []
    for degree in range(max_degree + 1):
        block = [e for e in itertools.product(range(degree + 1), repeat=3) if sum(e) == degree]
        block.sort(reverse=True)
        out.extend(block)
    return out


_EXP4 = _graded_exponents(4)  # 35 monomials; the first 20 have degree <= 3, the first 10 degree <= 2
_EXP2 = _EXP4[:10]
_INDEX4 = {e: i for i, e in enumerate(_EXP4)}
assert [_EXP2[i] for i in range(10)] == [
    (0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (2, 0, 0), (1, 1, 0), (1, 0, 1), (0, 2, 0), (0, 1, 1),
    (0, 0, 2)]

# Macaulay matrix scatter pattern: row (i, a) = monomial a (deg <= 2) times equation i; column of term k.
_MAC_ROW, _MAC_COL, _MAC_EQ, _MAC_TERM = [], [], [], []
for _i in range(3):
    for _a, _ea in enumerate(_EXP2):
        for _k, _ek in enumerate(_EXP2):
            _MAC_ROW.append(10 * _i + _a)
            _MAC_COL.append(_INDEX4[tuple(p + q for p, q in zip(_ea, _ek, strict=True))])
            _MAC_EQ.append(_i)
            _MAC_TERM.append(_k)
_MAC_ROW_A, _MAC_COL_A = np.array(_MAC_ROW), np.array(_MAC_COL)
_MAC_EQ_A, _MAC_TERM_A = np.array(_MAC_EQ), np.array(_MAC_TERM)

# _SHIFT[j, m]: index (among the 35) of y_j * m for the 20 monomials m of degree <= 3.
_SHIFT = np.array([[_INDEX4[tuple(p + (1 if v == j else 0) for v, p in enumerate(e))] for e in _EXP4[:20]]
                   for j in range(3)])

# Quadric coefficients <-> symmetric 4x4 forms over X = (1, x, y, z).
_SYM_I = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 3])
_SYM_J = np.array([0, 1, 2, 3, 1, 2, 3, 2, 3, 3])


def coefficients_to_forms(coefficients: ArrayLike) -> Array:
    """Dense quadric coefficients (..., 10) -> symmetric forms Q (..., 4, 4) with ``f = X^T Q X``."""
    c = np.asarray(coefficients)
    q = np.zeros(c.shape[:-1] + (4, 4), dtype=c.dtype)
    half = np.where(_SYM_I == _SYM_J, 1.0, 0.5)
    q[..., _SYM_I, _SYM_J] = c * half
    q[..., _SYM_J, _SYM_I] = c * half
    return q


def forms_to_coefficients(forms: ArrayLike) -> Array:
    """Inverse of :func:`coefficients_to_forms`."""
    q = np.asarray(forms)
    factor = np.where(_SYM_I == _SYM_J, 1.0, 2.0)
    return q[..., _SYM_I, _SYM_J] * factor


def evaluate_quadrics(coefficients: ArrayLike, points: ArrayLike) -> NDArray:
    """Values of quadrics (..., E, 10) at points (..., K, 3) -> (..., K, E); complex points allowed."""
    c = np.asarray(coefficients)
    p = np.asarray(points)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    one = np.ones_like(x)
    mono = np.stack([one, x, y, z, x * x, x * y, x * z, y * y, y * z, z * z], axis=-1)  # (..., K, 10)
    return np.einsum("...kt,...et->...ke", mono, c)


def quadric_jacobian(coefficients: ArrayLike, points: ArrayLike) -> NDArray:
    """Jacobians (..., K, E, 3) of quadrics (..., E, 10) at points (..., K, 3)."""
    c = np.asarray(coefficients)
    p = np.asarray(points)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    one, zero = np.ones_like(x), np.zeros_like(x)
    # d(mono)/dx_j, each (..., K, 10)
    dx = np.stack([zero, one, zero, zero, 2 * x, y, z, zero, zero, zero], axis=-1)
    dy = np.stack([zero, zero, one, zero, zero, x, zero, 2 * y, z, zero], axis=-1)
    dz = np.stack([zero, zero, zero, one, zero, zero, x, zero, y, 2 * z], axis=-1)
    dmono = np.stack([dx, dy, dz], axis=-1)  # (..., K, 10, 3)
    return np.einsum("...ktj,...et->...kej", dmono, c)


def _default_chart() -> Array:
    """A fixed, seeded random orthogonal 4x4 (reproducible results)."""
    rng = np.random.default_rng(20190417)
    q, r = np.linalg.qr(rng.standard_normal((4, 4)))
    return q * np.sign(np.diag(r))


_DEFAULT_CHART = _default_chart()
_FORM_INDEX = np.zeros((4, 4), dtype=np.int64)
_FORM_INDEX[_SYM_I, _SYM_J] = np.arange(10)
_FORM_INDEX[_SYM_J, _SYM_I] = np.arange(10)
_FORM_SCALE = np.where(np.eye(4, dtype=bool), 1.0, 0.5)


def _chart_map(chart: Array) -> Array:
    """(10, 10) matrix taking quadric coefficients in x to those in y, for ``(1, x) ~ chart @ (1, y)``."""
    forms = chart.T @ coefficients_to_forms(np.eye(10)) @ chart
    return forms_to_coefficients(forms)


_DEFAULT_CHART_MAP = _chart_map(_DEFAULT_CHART)
_DEFAULT_FORM = np.array([0.5257311121, -0.3090169944, 0.7919186]) + 0.1  # generic linear form h = c.y


# Rows dropped before the QR null space: one per Koszul syzygy g_i g_j = g_j g_i (z^2 g_1, z^2 g_2,
# yz g_2); the 3x3 matrix of their coefficients in the three syzygies is generically invertible, so the
# remaining 27 rows are generically independent and span the same row space as all 30.
_DROPPED_ROWS = (10 + 9, 20 + 9, 20 + 8)
_KEPT_ROWS = np.array([r for r in range(30) if r not in _DROPPED_ROWS])


_NULL_SEED = np.zeros((35, 8))
_NULL_SEED[27:] = np.eye(8)

# The degree-4 null space from the degree-3 one. Rows with multipliers of degree <= 1 (12 of them) involve only the
# 20 monomials of degree <= 3: they are the degree-3 Macaulay matrix M3 (12 x 20, no syzygy in degree 3, rank 12),
# whose null space N3 (20 x 8) is the degree <= 3 part of N (both are spanned by the root evaluations). The degree-4
# part X4 (15 x 8) then follows from the 15 kept rows with degree-2 multipliers, whose degree-4 block (15 x 15:
# those multipliers times the quadrics' quadratic parts) is invertible when no solution is at infinity, which the
# generic chart ensures: M4[:, 4] X4 = -M4[:, <=3] N3. A 20 x 12 QR and a 15 x 15 solve instead of a 35 x 27 QR.
_ROWS_DEG3 = np.array([10 * i + a for i in range(3) for a in range(4)])
_ROWS_DEG4 = np.array([10 * i + a for i in range(3) for a in range(4, 10) if 10 * i + a not in _DROPPED_ROWS])
#: degree-4 entries of the null basis (whose degree <= 3 part is orthonormal) beyond this: roots far out in the
#: generic chart, where the 15 x 15 block is ill-conditioned; those systems take the 35 x 27 QR instead
_SPLIT_NULL_MAX = 1e3


def _macaulay_null_space(mac: Array) -> tuple[Array, Array]:
    """A null space basis (B, 35, 8) of Macaulay matrices (B, 30, 35) and a rank-gap measure (B,).

    Batches (the comment above): the degree <= 3 rows of the basis are the orthonormal null space of the degree-3
    Macaulay matrix (the last 8 columns of the complete Q of its transpose), the degree-4 rows a 15 x 15 solve; the
    basis is the same subspace as :func:`_macaulay_null_space_qr`'s, in another basis (nothing downstream depends on
    the basis: the multiplication matrix and the roots are invariant). Where it does not annihilate all 30 rows or
    its degree-4 rows are large (:data:`_SPLIT_NULL_MAX`), :func:`_macaulay_null_space_qr` is used. ``gap`` is
    ``||M N|| / (||M|| ||N||)`` (about 1e-16 for a zero-dimensional system), or that function's. One system
    (B = 1) takes :func:`_macaulay_null_space_qr` directly.
    """
    nb = mac.shape[0]
    if nb == 1:  # one system: the fewer numpy calls of the QR path (the flops saved here are worth less than a call)
        return _macaulay_null_space_qr(mac)
    m3 = mac[:, _ROWS_DEG3, :20]  # (B, 12, 20)
    m4 = mac[:, _ROWS_DEG4]  # (B, 15, 35)
    null = np.empty((nb, 35, 8))
    null[:, :20] = np.linalg.qr(m3.swapaxes(1, 2), mode="complete")[0][:, :, 12:]
    try:
        null[:, 20:] = np.linalg.solve(m4[:, :, 20:], -(m4[:, :, :20] @ null[:, :20]))
    except np.linalg.LinAlgError:  # an exactly singular block somewhere: the QR path for every system
        return _macaulay_null_space_qr(mac)
    product = mac @ null
    scale = np.sqrt(_sum_squares(mac.reshape(nb, -1)) * _sum_squares(null.reshape(nb, -1)) / 8.0)
    gap = np.sqrt(_sum_squares(product.reshape(nb, -1))) / np.maximum(scale, 1e-300)
    redo = ~((gap < 1e-10) & (np.abs(null[:, 20:]).reshape(nb, -1).max(axis=1) <= _SPLIT_NULL_MAX))
    if _any(redo):
        null[redo], gap[redo] = _macaulay_null_space_qr(mac[redo])
    return null, gap


def _macaulay_null_space_qr(mac: Array) -> tuple[Array, Array]:
    """Orthonormal null space (B, 35, 8) of Macaulay matrices (B, 30, 35) and a rank-gap measure (B,).

    Householder QR of the 27 kept rows (transposed, LAPACK ``dgeqrf``) and its reflectors
    applied to the last 8 unit vectors (``dormqr``): the last 8 columns of the complete Q, orthogonal to
    those rows, without forming the other 27 (the same basis as a complete QR). Where that basis does not
    annihilate all 30 rows (the kept rows were dependent) the SVD of the full matrix is used instead.
    ``gap`` is ``sigma_28 / sigma_27`` on the SVD path and ``||M N|| / ||M||`` on the QR path (both about
    1e-16 for a zero-dimensional system).
    """
    nb = mac.shape[0]
    kept = mac[:, _KEPT_ROWS]  # (B, 27, 35), C order: kept[b].T is the Fortran-ordered (35, 27) LAPACK wants
    null = np.empty((nb, 35, 8))
    for b in range(nb):
        factor, tau, _, _ = _dgeqrf(kept[b].T, overwrite_a=True)
        null[b] = _dormqr("L", "N", factor, tau, _NULL_SEED, 280)[0]
    product = mac @ null
    scale = np.sqrt(_sum_squares(mac.reshape(nb, -1)))
    gap = np.sqrt(_sum_squares(product.reshape(nb, -1))) / np.maximum(scale, 1e-300)
    redo = ~(gap < 1e-10)
    if _any(redo):
        _, sing, vh = np.linalg.svd(mac[redo], full_matrices=True)
        null[redo] = vh[:, 27:, :].swapaxes(-1, -2)
        gap[redo] = sing[:, 27] / np.maximum(sing[:, 26], 1e-300)
    return null, gap


def _pivoted_columns(matrix: Array) -> tuple[NDArray[np.int64], Array]:
    """Column pivots of QR with column pivoting of each (8 x 20) matrix in a batch (B, 8, 20).

    Returns the 8 chosen column indices per matrix, in pivot order, and the pivot norms |r_kk|.
    Small batches use LAPACK (scipy) per matrix; large ones a vectorized modified Gram-Schmidt.
    """
    batch, rank = matrix.shape[0], matrix.shape[1]
    if batch <= 16:  # LAPACK dgeqp3 (what scipy.linalg.qr(pivoting=True) calls), 1-based pivots
        chosen = np.empty((batch, rank), dtype=np.int64)
        pivots = np.empty((batch, rank))
        for b in range(batch):
            factor, piv, _, _, _ = _dgeqp3(matrix[b])
            chosen[b] = piv[:rank] - 1
            pivots[b] = np.abs(factor.diagonal()[:rank])
        return chosen, pivots
    work = matrix.copy()
    chosen = np.empty((batch, rank), dtype=np.int64)
    pivots = np.empty((batch, rank))
    rows = np.arange(batch)
    norms = np.einsum("bij,bij->bj", work, work)
    for k in range(rank):
        if k:
            norms[rows[:, None], chosen[:, :k]] = -1.0
        pivot = np.argmax(norms, axis=1)
        chosen[:, k] = pivot
        column = work[rows, :, pivot]  # (B, 8)
        length = np.linalg.norm(column, axis=1)
        pivots[:, k] = length
        column = column / (length[:, None] + 1e-300)
        proj = np.einsum("bi,bij->bj", column, work)
        work -= column[:, :, None] * proj[:, None, :]
        norms = norms - proj**2
    return chosen, pivots


def _solve3(a: NDArray, b: NDArray) -> tuple[NDArray, NDArray]:
    """Batched 3x3 solve by cofactors (no exception on singular): returns (solution, |det|/scale^3)."""
    c00 = a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1]
    c01 = a[..., 1, 2] * a[..., 2, 0] - a[..., 1, 0] * a[..., 2, 2]
    c02 = a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]
    c10 = a[..., 0, 2] * a[..., 2, 1] - a[..., 0, 1] * a[..., 2, 2]
    c11 = a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0]
    c12 = a[..., 0, 1] * a[..., 2, 0] - a[..., 0, 0] * a[..., 2, 1]
    c20 = a[..., 0, 1] * a[..., 1, 2] - a[..., 0, 2] * a[..., 1, 1]
    c21 = a[..., 0, 2] * a[..., 1, 0] - a[..., 0, 0] * a[..., 1, 2]
    c22 = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    det = a[..., 0, 0] * c00 + a[..., 0, 1] * c01 + a[..., 0, 2] * c02
    scale = np.max(np.abs(a), axis=(-1, -2)) + 1e-300
    ok = np.abs(det) > 1e-14 * scale**3
    safe = np.where(ok, det, 1.0)
    adj = np.stack([np.stack([c00, c10, c20], -1), np.stack([c01, c11, c21], -1),
                    np.stack([c02, c12, c22], -1)], -2)
    x = np.einsum("...ij,...j->...i", adj, b) / safe[..., None]
    return np.where(ok[..., None], x, 0.0), np.abs(det) / scale**3


_NEXT, _NEXT2 = np.array([1, 2, 0]), np.array([2, 0, 1])


def _solve3_cofactor(a: NDArray, b: NDArray) -> NDArray:
    """``a^{-1} b`` for stacked 3 x 3 systems (..., 3, 3), (..., 3) (real or complex) by the cofactors: the rows of the
    cofactor matrix are the cross products of the other two rows, ``a^{-1} b = cof^T b / det``. Non-finite where
    ``det = 0`` (no exception, no guard: the caller zeroes those steps)."""
    rows1, rows2 = a[..., _NEXT, :], a[..., _NEXT2, :]
    cof = rows1[..., _NEXT] * rows2[..., _NEXT2] - rows1[..., _NEXT2] * rows2[..., _NEXT]  # (..., 3, 3)
    det = _add(a[..., 0, :] * cof[..., 0, :], -1)
    return _add(cof * b[..., :, None], -2) / det[..., None]


@dataclass
class QuadraticRoots:
    """All 8 (projective) solutions of a batch of three-quadric systems.

    Attributes
    ----------
    roots : (B, 8, 3) complex
        Solutions in the original coordinates; NaN for solutions at infinity.
    is_real : (B, 8) bool
        Finite, ``max |Im x| <= real_tol (1 + |x|)`` (the imaginary part is then dropped),
        ``residual <= residual_tol`` and the last Newton correction below ``real_tol`` (relative):
        Newton converges only linearly to a multiple root, so those land in ``is_near_real``.
    is_near_real : (B, 8) bool
        Finite, not real, but ``max |Im x| <= near_real_tol (1 + |x|)``: a near-double real root.
    residual : (B, 8) float
        ``max_i |f_i(x)| / (||c_i|| (1 + |x|^2))`` after polishing (NaN at infinity).
    at_infinity : (B, 8) bool
        ``|X_0| <= infinity_tol ||X||`` in homogeneous coordinates.
    null_space_gap : (B,) float
        How well the 8-dimensional null space is separated (about 1e-16 for a zero-dimensional
        system; near 1 when it is not, e.g. dependent equations); see ``_macaulay_null_space``.
    basis_condition : (B,) float
        Condition number of the chosen basis block ``N_B`` (large: the eigenvectors are unreliable).
    """

    roots: NDArray[np.complex128]
    is_real: NDArray[np.bool_]
    is_near_real: NDArray[np.bool_]
    residual: Array
    at_infinity: NDArray[np.bool_]
    null_space_gap: Array
    basis_condition: Array

    def real(self, index: int, include_near_real: bool = False) -> Array:
        """Real roots (k, 3) of system ``index`` (optionally with the real parts of near-real ones)."""
        mask = self.is_real[index] | (self.is_near_real[index] if include_near_real else False)
        return np.real(self.roots[index][mask])


def solve_quadratic_systems(coefficients: ArrayLike, *, real_tol: float = 1e-8,
                            near_real_tol: float = 1e-4, residual_tol: float = 1e-10,
                            infinity_tol: float = 1e-7, newton_steps: int = 3,
                            chart: ArrayLike | None = None) -> QuadraticRoots:
    """Solve a batch of systems of three quadrics in (x, y, z).

    Parameters
    ----------
    coefficients : (B, 3, 10) or (3, 10) array
        Coefficients in the order :data:`MONOMIALS_DEG2` (each equation may have any scale).
    real_tol, near_real_tol : float
        Relative imaginary-part tolerances for "real" and "near real" (after polishing).
    residual_tol : float
        A real root must also have ``residual <= residual_tol`` (a near-real one
        ``<= sqrt(residual_tol)``): eigenvectors of a multiple root (e.g. at infinity) are smeared and
        their polished points are not roots.
    infinity_tol : float
        Solutions with ``|X_0| <= infinity_tol ||X||`` are at infinity (``|x| >~ 1 / infinity_tol``).
    newton_steps : int
        Complex Newton iterations per root (in the generic chart).
    chart : (4, 4) orthogonal array, optional
        Projective change of coordinates ``X = T Y``; a fixed random one by default.

    Returns
    -------
    QuadraticRoots
        Batch of results (B = 1 when a single (3, 10) system is given).
    """
    c = np.asarray(coefficients, dtype=float)
    if c.ndim == 2:
        c = c[None]
    if c.shape[-2:] != (3, 10):
        raise ValueError(f"coefficients must have shape (B, 3, 10), got {c.shape}")
    batch = c.shape[0]
    c = c / (np.sqrt(_sum_squares(c))[..., None] + 1e-300)
    t = _DEFAULT_CHART if chart is None else np.asarray(chart, dtype=float)

    # 1. chart change: g_i(Y) = Y^T (T^T Q_i T) Y, coefficients in y with Y = (1, y) (a linear map)
    g = c @ (_DEFAULT_CHART_MAP if chart is None else _chart_map(t))
    g /= np.sqrt(_sum_squares(g))[..., None] + 1e-300
    forms_g = g[..., _FORM_INDEX] * _FORM_SCALE  # (B, 3, 4, 4), symmetric

    # 2. Macaulay matrix of degree 4 and its null space
    mac = np.zeros((batch, 30, 35))
    mac[:, _MAC_ROW_A, _MAC_COL_A] = g[:, _MAC_EQ_A, _MAC_TERM_A]
    null, gap = _macaulay_null_space(mac)

    # 3. basis among the 20 monomials of degree <= 3: QR with column pivoting on N3^T (8 x 20)
    rows = np.arange(batch)[:, None]
    chosen, pivots = _pivoted_columns(null[:, :20, :].swapaxes(-1, -2))
    n_basis = null[rows, chosen]  # (B, 8, 8)
    n_shift = null[rows[None], _SHIFT[:, chosen]]  # (3, B, 8, 8): rows y_j * b of the basis monomials b
    n_h = (_DEFAULT_FORM @ n_shift.reshape(3, -1)).reshape(batch, 8, 8)  # rows h * b, h = c . y
    # |r_11| / |r_88| of the pivoted QR: a cheap estimate of the condition of N_B
    basis_cond = pivots[:, 0] / np.maximum(pivots[:, -1], 1e-300)
    good = np.isfinite(basis_cond) & (basis_cond < 1e12)
    all_good = bool(_all(good))
    n_basis_safe = n_basis if all_good else np.where(good[:, None, None], n_basis, np.eye(8))

    # 4. multiplication matrix and its eigenvectors
    eigvec = _eigenvectors(_solve_square(n_basis_safe, n_h))  # (B, 8, 8), columns; real when all roots are
    v_basis = n_basis @ eigvec  # monomials of the basis at each root, (B, 8, 8)
    if np.iscomplexobj(v_basis):
        denom = _add(v_basis.real * v_basis.real + v_basis.imag * v_basis.imag, 1)
        y = np.einsum("jbmk,bmk->bkj", n_shift @ eigvec, v_basis.conj())
    else:
        denom = _add(v_basis * v_basis, 1)
        y = np.einsum("jbmk,bmk->bkj", n_shift @ eigvec, v_basis)
    y /= np.maximum(denom, 1e-300)[..., None]  # (B, 8, 3)

    # 5. Newton polish in the generic chart
    big_y = np.empty(y.shape[:-1] + (4,), dtype=y.dtype)  # (B, 8, 4)
    big_y[..., 0] = 1.0
    big_y[..., 1:] = y
    step = np.zeros(y.shape)
    # [b, i, 4 e + j] = Q_e[i, j]: Y_k^T Q_e for all roots k and equations e by one product
    forms_row = forms_g.swapaxes(1, 2).reshape(batch, 4, 12).astype(y.dtype)
    for _ in range(newton_steps):
        qy = (big_y @ forms_row).reshape(batch, 8, 3, 4)  # (B, 8, 3, 4): Y_k^T Q_e (= (Q_e Y_k)^T, Q_e symmetric)
        f = qy @ big_y[..., None]  # (B, 8, 3, 1): Y_k^T Q_e Y_k; the Jacobian in y is 2 (Q_e Y_k)[1:]
        if batch > 1:  # 8 B systems of 3 x 3: cofactors in a dozen whole-array operations (no per-system LAPACK call)
            with np.errstate(divide="ignore", invalid="ignore"):  # (an exactly singular Jacobian: non-finite, zeroed)
                step = 0.5 * _solve3_cofactor(qy[..., 1:], f[..., 0])
        else:
            try:
                step = 0.5 * np.linalg.solve(qy[..., 1:], f)[..., 0]  # (solve(2 J, f): scaling by 2 is exact)
            except np.linalg.LinAlgError:  # an exactly singular Jacobian somewhere: slow, safe path
                step, _ = _solve3(2.0 * qy[..., 1:], f[..., 0])
        if not _all(np.isfinite(step)):
            step = np.where(np.isfinite(step), step, 0.0)
        big_y[..., 1:] -= step
    y = big_y[..., 1:]
    norm2_big = _abs_norm2(big_y)  # |Y|^2 = 1 + |y|^2 = |X|^2 (T orthogonal)
    # size of the last correction: tiny for a simple root (quadratic convergence), not for a multiple one
    last_step = np.sqrt(_abs_norm2(step)) / (1.0 + np.sqrt(np.maximum(norm2_big - 1.0, 0.0)))

    big_x = big_y @ t.T
    x0 = big_x[..., 0]
    at_inf = (x0.real * x0.real + x0.imag * x0.imag if np.iscomplexobj(x0) else x0 * x0) <= infinity_tol**2 * norm2_big
    x = big_x[..., 1:] / np.where(at_inf, 1.0, big_x[..., 0])[..., None]
    if _any(at_inf):
        x[at_inf] = np.nan
    if not all_good:
        x[~good] = np.nan
        at_inf[~good] = True

    finite = ~at_inf & np.isfinite(np.add.reduce(x, -1))
    all_finite = bool(_all(finite))
    if np.iscomplexobj(x):
        xr, xi = x.real, x.imag
        norm2_real = _sum_squares(xr)
        size = 1.0 + np.sqrt(norm2_real)
        imag = np.abs(xi).max(axis=-1)
        small_imag = finite & (imag <= real_tol * size)
        x = np.where(small_imag[..., None], xr + 0j, x)
        x_safe = x if all_finite else np.where(finite[..., None], x, 0.0)
        x2 = _abs_norm2(x_safe)
    else:  # every root real (all eigenvalues of the multiplication matrix real): the same, in real arithmetic
        x_safe = x if all_finite else np.where(finite[..., None], x, 0.0)
        x2 = _sum_squares(x_safe)
        size = 1.0 + np.sqrt(x2)
        imag = np.zeros(finite.shape)
        small_imag = finite
        x = x + 0j
    resid = np.abs(_quadric_values(c, x_safe)).max(axis=-1) / (1.0 + x2)
    if not all_finite:
        resid = np.where(finite, resid, np.nan)
    is_real = small_imag & (resid <= residual_tol) & (last_step <= real_tol)
    near = finite & ~is_real & (imag <= near_real_tol * size) & (resid <= np.sqrt(residual_tol))
    return QuadraticRoots(x, is_real, near, resid, at_inf, gap, basis_cond)


def _abs_norm2(v: NDArray) -> Array:
    """Squared Euclidean norm along the last axis of a real or complex array."""
    if np.iscomplexobj(v):
        return _add(v.real * v.real + v.imag * v.imag, -1)
    return _add(v * v, -1)


_add = np.add.reduce


def _all(mask: NDArray) -> bool:
    """``mask.all()`` by the ufunc reduction directly (fewer Python-level calls)."""
    return bool(np.logical_and.reduce(mask, axis=None))


def _any(mask: NDArray) -> bool:
    """``mask.any()`` by the ufunc reduction directly."""
    return bool(np.logical_or.reduce(mask, axis=None))


def _sum_squares(v: Array) -> Array:
    """Sum of squares along the last axis of a real array (ufunc calls only: einsum's wrapper costs more here)."""
    return _add(v * v, -1)


#: position of the monomial X_i X_j (X = (1, x, y, z)) of each of the 10 coefficients in the flattened X X^T
_PRODUCT_INDEX = 4 * _SYM_I + _SYM_J


def _quadric_values(c: Array, x: NDArray) -> NDArray:
    """Values (B, K, 3) of quadrics c (B, 3, 10) at points x (B, K, 3) (real or complex)."""
    big = np.empty(x.shape[:-1] + (4,), dtype=x.dtype)
    big[..., 0] = 1.0
    big[..., 1:] = x
    mono = (big[..., :, None] * big[..., None, :]).reshape(x.shape[:-1] + (16,))[..., _PRODUCT_INDEX]
    return mono @ c.swapaxes(-1, -2)


def _solve_square(a: Array, b: Array) -> Array:
    """``solve(a, b)`` for (B, n, n) systems; one system by LAPACK ``dgesv`` directly (numpy's wrapper costs more
    than the 8 x 8 solve)."""
    if a.shape[0] == 1:
        _, _, x, info = _dgesv(a[0], b[0])
        if info > 0:
            raise np.linalg.LinAlgError("Singular matrix")
        return x[None]
    return np.linalg.solve(a, b)


def _eigenvectors(a: Array) -> NDArray:
    """Right eigenvectors (columns) of (B, n, n) real matrices, as ``numpy.linalg.eig`` returns them (real when every
    eigenvalue of the batch is real, else complex); one matrix by LAPACK ``dgeev`` directly."""
    if a.shape[0] != 1:
        return np.linalg.eig(a)[1]
    wr, wi, _, vr, info = _dgeev(a[0], compute_vl=0, compute_vr=1)
    if info > 0:
        raise np.linalg.LinAlgError("Eigenvalues did not converge")
    if not _any(wi != 0):
        return vr[None]
    out = vr.astype(complex)
    first = np.flatnonzero(wi > 0)  # a complex pair (j, j + 1): vr[:, j] +- i vr[:, j + 1]
    re, im = vr[:, first], vr[:, first + 1]
    out[:, first] = re + 1j * im
    out[:, first + 1] = re - 1j * im
    return out[None]


def polish_real_roots(coefficients: ArrayLike, points: ArrayLike, steps: int = 3) -> Array:
    """Real Newton iterations on roots (B, K, 3) of quadric systems (B, 3, 10) (square systems)."""
    c = np.asarray(coefficients, dtype=float)
    x = np.array(points, dtype=float)
    for _ in range(steps):
        f = evaluate_quadrics(c, x)
        jac = quadric_jacobian(c, x)
        step, _ = _solve3(jac, f)
        x = x - np.where(np.isfinite(step), step, 0.0)
    return x


def real_roots(coefficients: ArrayLike, *, include_near_real: bool = False, **kwargs) -> Array:
    """Real solutions (k, 3) of one system of three quadrics (3, 10); see :func:`solve_quadratic_systems`."""
    return solve_quadratic_systems(coefficients, **kwargs).real(0, include_near_real=include_near_real)
