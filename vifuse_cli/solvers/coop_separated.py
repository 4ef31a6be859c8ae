"""SO(3)-separated solution (Martinelli, Oliva, Mourrain, RA-L 2019, Property 2).

With synchronized cameras each pair of bearings gives ``R_A nu_j = -mu_j`` (``mu_j = C_1 b1_j`` in N1,
``nu_j = C_2 b2_j`` in N2): R_A alone, on SO(3), by weighted Procrustes (weights 1/(sigma_1^2 + sigma_2^2)).
With R_A fixed the rest is linear: every bearing of both cameras (synchronized or not) gives
``(I - d d^T)(xi_A + eta_A t + R_A o - f) = 0`` (lambda eliminated by projection), solved by least
squares with each row divided by ``sigma_j lambda_j`` (lambda from the previous pass), so the residual
is the bearing angle and the scale does not collapse (DESIGN.md pitfalls).

Exactness: exact on noise-free windows with zero lever arms and camera offsets. With lever arms the
two rays of a pair are not antiparallel (their angle is about lever / distance) and R_A is biased by
that much; the ``ml`` method models them exactly.
"""

from __future__ import annotations

import numpy as np

from vifuse_cli.solvers.coop_common import (
    COLLINEAR_SNR_MIN,
    Array,
    camera_rows,
    collinearity_signal,
    count_status,
    finish,
    has_lever_arms,
    median,
    procrustes_rotation,
    solve_translation,
)
from vifuse_cli.solvers.coop_linear import trim_outliers
from vifuse_cli.solvers.problem import CoopWindow, Solution

MIN_PAIRS = 2


def _pairs_rotation(window: CoopWindow) -> tuple[Array, float, float, float]:
    """(R_A by weighted Procrustes, singular value ratio, collinearity SNR, spread) from the pairs."""
    rows1, rows2 = camera_rows(window)
    pairs = window.sync_pairs
    i, j = pairs[:, 0], pairs[:, 1]
    mu, nu = rows1.direction[i], rows2.direction[j]
    sigma2 = rows1.sigma[i] ** 2 + rows2.sigma[j] ** 2
    weights = 1.0 / np.where(sigma2 > 0, sigma2, 1.0)
    snr, spread = collinearity_signal(mu, float(np.sqrt(median(sigma2))))
    rot_a, ratio = procrustes_rotation(nu, mu, weights)
    return rot_a, ratio, snr, spread


def solve_separated(window: CoopWindow, reject_outliers: bool = True) -> Solution:
    """Property 2: R_A by Procrustes over synchronized pairs, then (xi_A, eta_A) by angular-weighted LS.

    With ``reject_outliers``, on windows whose residual is beyond the noise, the bearings beyond 5 robust
    noise scales are dropped and both steps re-run (coop_linear.trim_outliers; ``extra['outliers']``).
    Status is not ``ok`` with fewer than 2 synchronized pairs or when the pairs' directions are
    collinear (Procrustes cannot fix the rotation about their common axis); the number is in the status.
    ``condition_number`` is that of the (equilibrated) translation system; ``extra['procrustes_ratio']``
    the second-to-first singular value ratio of the Procrustes cross-covariance.
    """
    status = count_status(window)
    if status is not None:
        return Solution(status=status, extra={"method": "separated"})
    rows1, rows2 = camera_rows(window)
    pairs = window.sync_pairs
    if rows2 is None or len(pairs) < MIN_PAIRS:
        return Solution(status=f"no_synchronized_pairs: {0 if rows2 is None else len(pairs)} (need {MIN_PAIRS})",
                        extra={"method": "separated"})
    rot_a, ratio, snr, spread = _pairs_rotation(window)
    extra = {"procrustes_ratio": ratio, "collinear_spread_rad": spread, "collinear_snr": snr,
             "lever_arms": has_lever_arms(window), "sync_pairs": len(pairs), "outliers": 0}
    if snr < COLLINEAR_SNR_MIN:
        return Solution(status=f"collinear_bearings: angular spread {spread:.2g} rad, signal-to-noise {snr:.2g} "
                               "(Property 2)", extra={"method": "separated", **extra})
    xi, eta, cond = solve_translation(window, rot_a, reweight=2, angular=True)
    terms = None
    if reject_outliers:
        def resolve(sub: CoopWindow):
            if len(sub.sync_pairs) < MIN_PAIRS or len(sub.cam1) < 3:
                return None
            rot_s = _pairs_rotation(sub)[0]
            xi_s, eta_s, cond_s = solve_translation(sub, rot_s, reweight=2, angular=True)
            return xi_s, eta_s, rot_s, cond_s

        window, state, extra["outliers"], terms = trim_outliers(window, (xi, eta, rot_a, cond), resolve)
        xi, eta, rot_a, cond = state
    return finish(window, xi, eta, rot_a, "separated", condition_number=cond, extra=extra, terms=terms)
