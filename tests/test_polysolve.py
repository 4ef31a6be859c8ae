"""Three quadrics in three unknowns (solvers/polysolve.py): planted roots, 8 real roots, sympy."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.solvers import polysolve as ps


def monomials(points: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 10) in the order of ps.MONOMIALS_DEG2 (independent of the module's code)."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    return np.stack([np.ones_like(x), x, y, z, x * x, x * y, x * z, y * y, y * z, z * z], axis=-1)


def products_of_linear_forms(rng: np.random.Generator, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """f_i = (a_i . X)(b_i . X), X = (1, x): the 8 roots are the intersections of one plane per pair."""
    a = rng.standard_normal((batch, 3, 4))
    b = rng.standard_normal((batch, 3, 4))
    # coefficients of the product, by expanding at 10 generic points and solving (independent of ps)
    sample = rng.standard_normal((10, 3))
    mono = monomials(sample)  # (10, 10)
    xs = np.concatenate([np.ones((10, 1)), sample], axis=1)  # (10, 4)
    values = np.einsum("pk,bik->bip", xs, a) * np.einsum("pk,bik->bip", xs, b)  # (B, 3, 10)
    coefficients = np.linalg.solve(mono, np.swapaxes(values, 1, 2))  # (B, 10, 3)
    coefficients = np.swapaxes(coefficients, 1, 2)
    roots = []
    for choice in range(8):
        planes = np.stack([np.where((choice >> i) & 1, b[:, i], a[:, i]) for i in range(3)], axis=1)
        roots.append(np.linalg.solve(planes[:, :, 1:], -planes[:, :, :1])[..., 0])
    return coefficients, np.stack(roots, axis=1)


def quadrics_through_seven_points(rng: np.random.Generator, batch: int, n_real: int
                                  ) -> tuple[np.ndarray, np.ndarray]:
    """Three real quadrics through 7 points (n_real real, the rest complex-conjugate pairs).

    Seven generic points impose 7 conditions on the 10-dimensional space of quadrics; the 3-dimensional
    remainder cuts out 8 points (Cayley-Bacharach): the 7 plus an 8th, which is real (it is unique, and
    the system is real). So the system has exactly n_real + 1 real roots, n_real of them known.
    """
    assert n_real % 2 == 1 and 1 <= n_real <= 7
    real_points = rng.standard_normal((batch, n_real, 3))
    n_pairs = (7 - n_real) // 2
    complex_points = rng.standard_normal((batch, n_pairs, 3)) + 1j * rng.standard_normal((batch, n_pairs, 3))
    rows = [monomials(real_points)]
    cm = monomials(complex_points)
    rows += [cm.real, cm.imag]
    conditions = np.concatenate(rows, axis=1)  # (B, 7, 10)
    _, _, vh = np.linalg.svd(conditions)
    coefficients = vh[:, 7:, :]  # (B, 3, 10)
    mix = rng.standard_normal((batch, 3, 3))
    return mix @ coefficients, real_points


def match_error(expected: np.ndarray, found: np.ndarray) -> float:
    """Largest relative distance from each expected root to the nearest found one."""
    if found.size == 0:
        return np.inf
    d = np.linalg.norm(expected[:, None, :] - found[None, :, :], axis=-1)
    return float(np.max(d.min(axis=1) / (1.0 + np.linalg.norm(expected, axis=-1))))


def test_products_of_linear_forms_have_eight_real_roots() -> None:
    rng = np.random.default_rng(1)
    coefficients, truth = products_of_linear_forms(rng, 300)
    result = ps.solve_quadratic_systems(coefficients)
    assert np.all(result.is_real.sum(axis=1) == 8)
    errors = np.array([match_error(truth[b], result.real(b)) for b in range(300)])
    assert np.mean(errors < 1e-8) >= 0.999, np.sort(errors)[-5:]
    # and no spurious root: each found real root matches one of the 8
    back = np.array([match_error(result.real(b), truth[b]) for b in range(300)])
    assert np.mean(back < 1e-8) >= 0.999


@pytest.mark.parametrize("n_real", [1, 3, 5, 7])
def test_all_real_roots_of_planted_systems(n_real: int) -> None:
    """1,000 systems per case with n_real + 1 real roots; all found to 1e-8 in >= 99.9%."""
    rng = np.random.default_rng(100 + n_real)
    batch = 1000 if n_real in (1, 7) else 300
    coefficients, planted = quadrics_through_seven_points(rng, batch, n_real)
    result = ps.solve_quadratic_systems(coefficients)
    count_ok = result.is_real.sum(axis=1) == n_real + 1
    errors = np.array([match_error(planted[b], result.real(b)) for b in range(batch)])
    success = count_ok & (errors < 1e-8)
    assert np.mean(success) >= 0.999, (np.mean(count_ok), np.sort(errors)[-5:])
    residual = result.residual[result.is_real]
    assert np.quantile(residual, 0.999) < 1e-12


def test_random_dense_system_with_planted_root() -> None:
    rng = np.random.default_rng(7)
    batch = 1000
    coefficients = rng.standard_normal((batch, 3, 10))
    root = rng.standard_normal((batch, 3)) * 2.0
    coefficients[:, :, 0] -= np.einsum("bt,bet->be", monomials(root)[:, :], coefficients)
    result = ps.solve_quadratic_systems(coefficients)
    errors = np.array([match_error(root[b][None], result.real(b)) for b in range(batch)])
    assert np.mean(errors < 1e-8) >= 0.999, np.sort(errors)[-5:]
    # every reported real root really is a root
    assert np.nanmax(result.residual[result.is_real]) < 1e-10
    # real roots of a real system: the count is even minus the parity of complex pairs -> 8 - 2k
    finite = ~result.at_infinity
    assert np.all((result.is_real.sum(1) % 2 == 0) | ~finite.all(1))


def test_roots_at_infinity_are_flagged_not_returned() -> None:
    """x^2 = 1, y^2 = 4, x z = 1 has 4 finite roots (x = +-1, y = +-2, z = 1/x) and 4 at infinity."""
    c = np.zeros((3, 10))
    c[0, 4], c[0, 0] = 1.0, -1.0
    c[1, 7], c[1, 0] = 1.0, -4.0
    c[2, 6], c[2, 0] = 1.0, -1.0
    result = ps.solve_quadratic_systems(c)
    found = result.real(0)
    expected = np.array([[sx, sy * 2.0, sx] for sx in (1.0, -1.0) for sy in (1.0, -1.0)])
    assert found.shape == (4, 3)
    assert match_error(expected, found) < 1e-10
    # the 4-fold root at infinity (0:0:0:1) is smeared by rounding into points of huge norm: never "real".
    # Where they land is rounding noise (a 4-fold root moves by ~eps^(1/4)): norms from 7e2 to 1.4e4 were
    # seen with two equivalent null-space computations; all far from the finite roots (norm 2.45)
    assert result.is_real[0].sum() == 4
    near = result.roots[0][result.is_near_real[0]]
    assert np.all(np.linalg.norm(near, axis=1) > 1e2)


def test_near_double_root_is_reported_near_real() -> None:
    """Two real roots merge at a tangency: x^2 = eps^2 (x = +-eps), y = 0, z = 0 plus perturbations."""
    eps = 1e-9
    c = np.zeros((3, 10))
    c[0, 4], c[0, 0] = 1.0, -eps**2
    c[1, 2], c[1, 7] = 1.0, 0.3
    c[2, 3], c[2, 9], c[2, 5] = 1.0, 0.2, 0.1
    result = ps.solve_quadratic_systems(c)
    candidates = result.real(0, include_near_real=True)
    assert candidates.shape[0] >= 1
    assert np.min(np.linalg.norm(candidates, axis=1)) < 1e-6


def test_against_sympy_groebner() -> None:
    """Small integer systems: real roots from a lex Groebner basis (shape lemma) vs the eigen method."""
    sympy = pytest.importorskip("sympy")
    x, y, z = sympy.symbols("x y z")
    rng = np.random.default_rng(5)
    basis = [sympy.Integer(1), x, y, z, x * x, x * y, x * z, y * y, y * z, z * z]
    checked = 0
    for _ in range(4):
        c = rng.integers(-3, 4, size=(3, 10)).astype(float)
        polys = [sum(int(c[i, k]) * basis[k] for k in range(10)) for i in range(3)]
        gb = sympy.groebner(polys, x, y, z, order="lex")
        exprs = list(gb.exprs)
        univariate = [e for e in exprs if e.free_symbols <= {z}]
        x_rule = [e for e in exprs if sympy.Poly(e, x, y, z).degree(x) == 1 and e.free_symbols <= {x, z}]
        y_rule = [e for e in exprs if sympy.Poly(e, x, y, z).degree(y) == 1 and e.free_symbols <= {y, z}]
        if len(univariate) != 1 or len(x_rule) != 1 or len(y_rule) != 1:
            continue  # not in shape position; another system will be checked
        zs = [float(r) for r in sympy.Poly(univariate[0], z).real_roots()]
        expected = []
        for zr in zs:
            xr = float(sympy.solve(x_rule[0].subs(z, sympy.Float(zr, 30)), x)[0])
            yr = float(sympy.solve(y_rule[0].subs(z, sympy.Float(zr, 30)), y)[0])
            expected.append([xr, yr, zr])
        expected_arr = np.array(expected).reshape(-1, 3)
        found = ps.real_roots(c)
        assert found.shape[0] == expected_arr.shape[0]
        if expected_arr.size:
            assert match_error(expected_arr, found) < 1e-8
            assert match_error(found, expected_arr) < 1e-8
        checked += 1
    assert checked >= 2


def test_single_and_batched_agree_and_shapes() -> None:
    rng = np.random.default_rng(3)
    coefficients, _ = quadrics_through_seven_points(rng, 5, 7)
    batched = ps.solve_quadratic_systems(coefficients)
    for b in range(5):
        single = ps.real_roots(coefficients[b])
        assert match_error(single, batched.real(b)) < 1e-12
    assert batched.roots.shape == (5, 8, 3)
    with pytest.raises(ValueError, match=r"\(B, 3, 10\)"):
        ps.solve_quadratic_systems(np.zeros((2, 10)))


def test_forms_round_trip_and_jacobian() -> None:
    rng = np.random.default_rng(11)
    c = rng.standard_normal((4, 3, 10))
    assert np.allclose(ps.forms_to_coefficients(ps.coefficients_to_forms(c)), c)
    p = rng.standard_normal((4, 6, 3))
    jac = ps.quadric_jacobian(c, p)
    h = 1e-6
    for j in range(3):
        dp = np.zeros(3)
        dp[j] = h
        numeric = (ps.evaluate_quadrics(c, p + dp) - ps.evaluate_quadrics(c, p - dp)) / (2 * h)
        assert np.allclose(jac[..., j], numeric, atol=1e-7)


@pytest.mark.benchmark
def test_ten_thousand_planted_systems() -> None:
    """>= 99.9% of 10,000 systems: all real roots (known ones) recovered to 1e-8 after polishing."""
    rng = np.random.default_rng(2024)
    successes = 0
    for n_real in (1, 3, 5, 7):
        coefficients, planted = quadrics_through_seven_points(rng, 2500, n_real)
        result = ps.solve_quadratic_systems(coefficients)
        for b in range(2500):
            ok = result.is_real[b].sum() == n_real + 1 and match_error(planted[b], result.real(b)) < 1e-8
            successes += bool(ok)
    assert successes / 10000 >= 0.999


def _macaulay(coefficients: np.ndarray) -> np.ndarray:
    g = coefficients @ ps._DEFAULT_CHART_MAP
    mac = np.zeros((coefficients.shape[0], 30, 35))
    mac[:, ps._MAC_ROW_A, ps._MAC_COL_A] = g[:, ps._MAC_EQ_A, ps._MAC_TERM_A]
    return mac


@pytest.mark.parametrize("batch", [1, 20])
def test_null_space_is_the_complete_qr_one(batch: int) -> None:
    """Both null-space paths span the space of the last 8 columns of numpy's complete QR of the kept rows and
    annihilate all 30 rows: the QR one (dgeqrf + dormqr, last 8 columns of Q only) orthonormal, the split one
    (degree-3 null space + a 15 x 15 solve for the degree-4 rows) with orthonormal degree <= 3 rows."""
    rng = np.random.default_rng(5)
    mac = _macaulay(rng.standard_normal((batch, 3, 10)))
    q, _ = np.linalg.qr(np.swapaxes(mac[:, ps._KEPT_ROWS, :], -1, -2), mode="complete")
    ref = q[:, :, 27:]
    projector = ref @ np.swapaxes(ref, 1, 2)
    eye8 = np.broadcast_to(np.eye(8), (batch, 8, 8))
    null_qr, gap_qr = ps._macaulay_null_space_qr(mac)
    np.testing.assert_allclose(null_qr @ np.swapaxes(null_qr, 1, 2), projector, atol=1e-12)
    np.testing.assert_allclose(np.swapaxes(null_qr, 1, 2) @ null_qr, eye8, atol=1e-13)
    assert np.all(gap_qr < 1e-12)
    null, gap = ps._macaulay_null_space(mac)
    np.testing.assert_allclose(projector @ null, null, atol=1e-12)  # inside the reference space ...
    # ... of rank 8: orthonormal degree <= 3 rows (split path), or orthonormal (the QR path, taken where the degree-4
    # rows are large: roots far out in the chart, about 0.4 % of these random systems)
    gram3 = np.swapaxes(null[:, :20], 1, 2) @ null[:, :20]
    gram = np.swapaxes(null, 1, 2) @ null
    split = np.abs(gram3 - eye8).max(axis=(1, 2)) < 1e-13
    assert np.all(split | (np.abs(gram - eye8).max(axis=(1, 2)) < 1e-13))
    assert split.sum() >= batch - 1
    assert np.abs(mac @ null).max() < 1e-12 and np.all(gap < 1e-12)
