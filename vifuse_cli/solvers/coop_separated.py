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
    camera_rows,
    collinearity_signal,
    count_status,
    finish,
    has_lever_arms,
    procrustes_rotation,
    solve_translation,
)
from vifuse_cli.solvers.problem import CoopWindow, Solution

MIN_PAIRS = 2


def solve_separated(window: CoopWindow) -> Solution:
    """Property 2: R_A by Procrustes over synchronized pairs, then (xi_A, eta_A) by angular-weighted LS.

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
    i, j = pairs[:, 0], pairs[:, 1]
    mu, nu = rows1.direction[i], rows2.direction[j]
    sigma2 = rows1.sigma[i] ** 2 + rows2.sigma[j] ** 2
    weights = 1.0 / np.where(sigma2 > 0, sigma2, 1.0)
    sigma_pair = float(np.sqrt(np.median(sigma2)))
    snr, spread = collinearity_signal(mu, sigma_pair)
    rot_a, ratio = procrustes_rotation(nu, mu, weights)
    extra = {"procrustes_ratio": ratio, "collinear_spread_rad": spread, "collinear_snr": snr,
             "lever_arms": has_lever_arms(window), "sync_pairs": len(pairs)}
    if snr < COLLINEAR_SNR_MIN:
        return Solution(status=f"collinear_bearings: angular spread {spread:.2g} rad, signal-to-noise {snr:.2g} "
                               "(Property 2)", extra={"method": "separated", **extra})
    xi, eta, cond = solve_translation(window, rot_a, reweight=2, angular=True)
    return finish(window, xi, eta, rot_a, "separated", condition_number=cond, extra=extra)
