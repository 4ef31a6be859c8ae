"""Single-agent solver (A. Martinelli, IEEE T-RO 2012): speed, roll, pitch, distances to static
features and accelerometer bias from one drone's IMU and camera over one window.

``SINGLE_METHODS`` maps a method name to a pure function ``SingleWindow -> Solution``:

- ``closed-form``: the paper's linear system (eqs. 22-23, appendix C), lambda eliminated by projection,
  depth-reweighted pseudo-inverse; the minimal cases (Theorem 1) return both roots of eq. 24.
- ``constrained``: the same system with ``|chi| = g`` enforced exactly (global minimizer, secular
  equation; see :mod:`vifuse_cli.solvers.single_closed_form`).
- ``bias``: the accelerometer bias as three more linear unknowns (property 13, eqs. 27-28), ``|chi| = g``
  enforced (``bias_method(window, constrain_gravity=False)`` for the plain linear version).
- ``ml``: maximum likelihood on bearing angles, gravity on the sphere, accelerometer bias (optionally the
  gyro bias), covariance from the Gauss-Newton Hessian (:mod:`vifuse_cli.solvers.single_ml`).

Every ``Solution`` is at ``t_ref``: ``velocity`` = V in B, ``gravity`` = chi in B, ``features`` (K, 3) in B
(NaN rows for features that could not be located), ``accel_bias`` when estimated. ``extra`` holds roll,
pitch (eq. 25 / appendix D, from chi), speed |V|, distances |F_k|, every candidate, and the notes.
Statuses are ``ok`` or ``code: detail`` with the number behind it (the code is what to group by):

- observability (section VI), checked first: ``no_parallax``, ``too_few_images`` (theorem 1, or property 13
  with the bias), ``too_few_equations``, ``constant_velocity`` (property 8: no scale), ``constant_acceleration``
  (a constant specific force in N without rotation, section VII-B3: no scale), ``bias_without_rotation``
  (property 13);
- from the linear system: ``null_space``, ``no_scale``, ``degenerate_configuration`` (column-scaled condition
  number beyond ``MAX_CONDITION``: a special configuration the checks did not name), ``ambiguous`` (two
  candidates the bearings do not separate; the estimate is the better one);
- plausibility (every method): ``diverged`` (speed or a feature distance beyond ``MAX_PLAUSIBLE_SPEED`` /
  ``MAX_PLAUSIBLE_FEATURE_DISTANCE`` or not finite);
- plausibility (``bias`` and ``ml``): ``implausible_bias`` (``|b_a|`` beyond ``MAX_PLAUSIBLE_ACCEL_BIAS``; the
  estimate is kept in the row for diagnosis);
- ``ml``: ``not_converged``, ``inconsistent`` (residuals beyond the stated bearing sigmas and smoother than the
  bearing noise measured from successive differences along the tracks, or heavy tails: a model error, not noise;
  white residuals beyond the stated sigmas rescale the sigmas instead, ``bearing_sigma_scale``; or a landmark
  track no static point explains that cannot be removed: ``inconsistent: track ...``), ``weak_scale`` (the
  covariance gives the speed or the mean feature distance a relative sd beyond 1 / coop_common.SCALE_SNR_MIN),
  ``gyro_bias_unobservable`` (with the gyro-bias option). ``ml`` splits or drops inconsistent landmark tracks
  (another drone's tag, an identity switch) and leaves out tracks of fewer than three images before it answers:
  ``extra["rejected_tracks"]``, the bearings removed in ``extra["outliers"]`` (the ``n_outliers`` column), a
  rejected or unlocated feature is a NaN row (:func:`vifuse_cli.solvers.single_ml.ml_method`).

The accelerometer-bias prior of ``bias`` and ``ml`` is zero-mean on the residual bias the window stage left:
the turn-on sigma ``BIAS_PRIOR_SIGMA`` across gravity and, when the window stage measured the component along
gravity on a static segment, that estimate's error along it (:func:`single_closed_form.accel_bias_prior`).

Batched: :func:`vifuse_cli.solvers.single_batch.solve_batch` (closed-form and constrained on many windows).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from vifuse_cli.geometry import roll_pitch_from_gravity, so3_log
from vifuse_cli.solvers.problem import SingleWindow, Solution
from vifuse_cli.solvers.single_closed_form import (
    BIAS_PRIOR_SIGMA,
    MAX_PLAUSIBLE_ACCEL_BIAS,
    BiasPrior,
    LinearResult,
    SingleSystem,
    accel_bias_prior,
    build_system,
    solve_linear,
    state_at_reference,
)

Array = np.ndarray

MIN_BIAS_ROTATION_DEG = 0.5  # the bias is not separable from gravity without rotation (property 13)


def _excitation(window: SingleWindow) -> tuple[float, float, float]:
    """(RMS of the non-constant part of the N-frame specific force integral (m/s), noise level (m/s), |q| (m/s^2)).

    A constant specific force in N (``C f = q``) gives ``vel_1(t) = q t`` exactly: constant velocity when
    ``|q| = g`` (``q = -chi_A``, property 8) or, without rotation, constant acceleration ``a = q + chi``.
    """
    t = np.asarray(window.imu.times, float)
    vel = np.asarray(window.imu.vel_1, float)
    denom = float(t @ t)
    if denom <= 0:
        return 0.0, 0.0, 0.0
    q = (t @ vel) / denom
    res = vel - np.outer(t, q)
    rms = float(np.sqrt(np.mean(np.sum(res * res, axis=1))))
    span = float(t.max() - t.min()) if len(t) else 0.0
    noise = 3.0 * window.noise.accel_noise_density * np.sqrt(max(span, 1e-12)) + 1e-9
    return rms, float(noise), float(np.linalg.norm(q))


def _spread_limit(sys: SingleSystem) -> float:
    """Parallax (rad) below which no feature can be located: 3 bearing sigmas (median), 0 for exact bearings."""
    sig = sys.sigma[sys.sigma > 0]
    return 3.0 * float(np.median(sig)) if len(sig) else 0.0


def observability_status(window: SingleWindow, sys: SingleSystem) -> str | None:
    """``code: detail`` (with the number) why the window cannot be solved, or None (section VI, VII-B3).

    Codes: ``no_parallax``, ``too_few_images`` (theorem 1 / property 13), ``too_few_equations``,
    ``constant_velocity`` (property 8), ``constant_acceleration`` (a constant specific force in N: without
    rotation the scale is not observable, section VII-B3), ``bias_without_rotation`` (property 13).
    """
    k = len(sys.used_features)
    n_img = sys.n_images
    if k == 0:
        return (f"no_parallax: no feature seen in two images with parallax ({len(window.feature_ids)} features, "
                f"{len(np.unique(window.imu.times))} images)")
    limit = _spread_limit(sys)
    if limit > 0:
        spread = float(np.sqrt(max(sys.max_spread2, 0.0)))
        if spread < limit:
            return (f"no_parallax: largest bearing spread {np.degrees(spread):.3f} deg < 3 sigma = "
                    f"{np.degrees(limit):.3f} deg: no feature can be located (no absolute scale)")
    if sys.with_bias:  # rank of eqs. 27-28 (measured): 1 feature 6 images, 2+ features 4 (two solutions)
        need, rule = (6 if k == 1 else 4), "property 13 with the accelerometer bias needs"
    else:
        need, rule = (4 if k == 1 else 3), "theorem 1 needs"
    if n_img < need:
        return f"too_few_images: {n_img} ({rule} {need} with {k} feature{'s' if k > 1 else ''})"
    n_eq, n_unknown = 2 * len(sys.mu), 3 * k + sys.m
    if n_eq < n_unknown - 1:  # one missing equation is the minimal case, |chi| = g closes it
        return f"too_few_equations: {n_eq} for {n_unknown} unknowns ({k} features, {n_img} images)"
    rms, noise, q_norm = _excitation(window)
    if rms <= noise:
        accel = abs(q_norm - window.gravity)
        if accel <= 3.0 * noise / max(float(np.max(window.imu.times)), 1e-9):
            return (f"constant_velocity: the specific force varies by {rms:.2e} m/s over the window, noise level "
                    f"{noise:.2e} m/s (property 8: no absolute scale)")
        return (f"constant_acceleration: constant specific force in N ({q_norm:.3f} m/s^2, |g| = {window.gravity}), "
                f"varying by {rms:.2e} m/s <= noise {noise:.2e} m/s (section VII-B3: no absolute scale)")
    if sys.with_bias:
        rot = window.imu.rot_1
        angle = float(np.degrees(np.max(np.linalg.norm(so3_log(rot), axis=-1))))
        if angle < MIN_BIAS_ROTATION_DEG:
            return (f"bias_without_rotation: the body turned {angle:.2f} deg < {MIN_BIAS_ROTATION_DEG} deg "
                    "(property 13: the accelerometer bias is not separable from gravity)")
    return None


MAX_CONDITION = 1e7  # column-scaled condition number of the reduced linear system beyond which it is a guess


def degenerate_status(result: LinearResult) -> str | None:
    """``degenerate_configuration: ...`` when the (non-minimal) linear system is numerically rank deficient: a
    special configuration of section VII-B3 the checks above did not name; the estimate would be noise."""
    cond = result.condition_number
    if result.null_dim == 0 and len(result.candidates) == 1 and cond is not None and cond > MAX_CONDITION:
        return (f"degenerate_configuration: condition number {cond:.2e} > {MAX_CONDITION:.0e} of the column-scaled "
                "linear system (section VII-B3 special configuration: the unknowns are not separable)")
    return None


def implausible_bias_status(accel_bias: Array | None, bound: float = MAX_PLAUSIBLE_ACCEL_BIAS) -> str | None:
    """``implausible_bias: |b_a| 3.6 m/s^2 > 1.0 ...`` when the estimated accelerometer bias is beyond ``bound``
    (m/s^2, ``MAX_PLAUSIBLE_ACCEL_BIAS``: ~3x the largest MEMS turn-on bias), else None."""
    if accel_bias is None:
        return None
    norm = float(np.linalg.norm(accel_bias))
    if not np.isfinite(norm) or norm > bound:
        return (f"implausible_bias: |b_a| {norm:.2g} m/s^2 > {bound} (beyond any MEMS turn-on bias: the window "
                "does not separate the bias from gravity and scale)")
    return None


#: A static tag farther than this (m) is below a pixel for any camera the detector can use (a 5 cm tag at
#: 1 km is 0.02 px at f = 450 px), and a drone faster than MAX_PLAUSIBLE_SPEED (m/s) is not one we track:
#: an estimate beyond either is a diverged solve, whatever its residual says.
MAX_PLAUSIBLE_FEATURE_DISTANCE = 1000.0
MAX_PLAUSIBLE_SPEED = 100.0


def implausible_state_status(velocity: Array | None, features: Array | None) -> str | None:
    """``diverged: ...`` when the speed or a feature distance is non-finite or beyond the plausible bounds
    (``MAX_PLAUSIBLE_SPEED``, ``MAX_PLAUSIBLE_FEATURE_DISTANCE``), else None. Features that were not used
    (NaN rows) are ignored."""
    if velocity is not None:
        speed = float(np.linalg.norm(velocity))
        if not np.isfinite(speed) or speed > MAX_PLAUSIBLE_SPEED:
            return f"diverged: speed {speed:.3g} m/s > {MAX_PLAUSIBLE_SPEED:g}"
    if features is not None:
        feats = np.asarray(features, float).reshape(-1, 3)
        used = ~np.all(np.isnan(feats), axis=1)
        if used.any():
            scale = np.max(np.abs(feats[used]), axis=1, keepdims=True)  # norms of 1e300 would overflow
            with np.errstate(invalid="ignore", divide="ignore"):
                dist = scale[:, 0] * np.linalg.norm(feats[used] / np.where(scale > 0, scale, 1.0), axis=1)
            worst = float(np.max(np.where(np.isfinite(dist), dist, np.inf)))
            if worst > MAX_PLAUSIBLE_FEATURE_DISTANCE:
                return (f"diverged: feature distance {worst:.3g} m > {MAX_PLAUSIBLE_FEATURE_DISTANCE:g} "
                        "(a tag that far is below a pixel)")
    return None


def _candidate_dict(window: SingleWindow, sys: SingleSystem, cand) -> dict:
    feats, vel, chi, bias = state_at_reference(window, sys, cand.features, cand.y)
    return {"velocity": vel, "gravity": chi, "features": feats, "accel_bias": bias, "cost": cand.cost,
            "positive_depth": cand.positive_depth}


def summarize(sol: Solution) -> Solution:
    """Fill roll, pitch, speed and distances in ``extra`` from the state (eq. 25 / appendix D)."""
    if sol.gravity is not None and np.all(np.isfinite(sol.gravity)):
        roll, pitch = roll_pitch_from_gravity(sol.gravity)
        sol.extra["roll"], sol.extra["pitch"] = float(roll), float(pitch)
    if sol.velocity is not None:
        sol.extra["speed"] = float(np.linalg.norm(sol.velocity))
    if sol.features is not None:
        sol.extra["distances"] = np.linalg.norm(sol.features, axis=1)
    return sol


def failed(window: SingleWindow, status: str, start: float, **extra) -> Solution:
    sol = Solution(status=status, features=np.full((len(window.feature_ids), 3), np.nan))
    sol.extra.update(extra)
    sol.extra["runtime_us"] = (time.perf_counter() - start) * 1e6
    return sol


def _ambiguity(result: LinearResult) -> str | None:
    cands = result.candidates
    if len(cands) < 2:
        return None
    a, b = cands[0], cands[1]
    if a.positive_depth > b.positive_depth + 1e-9:
        return None
    if b.cost > 10.0 * max(a.cost, 1e-20) and b.cost > 1e-18:
        return None
    return (f"ambiguous: {len(cands)} solutions, bearing costs {a.cost:.2e}, {b.cost:.2e} rad^2, "
            f"positive depths {a.positive_depth:.2f}, {b.positive_depth:.2f} ({result.note})")


def linear_solution(window: SingleWindow, with_bias: bool, constrain_gravity: bool, reweight: int = 2,
                    bias_prior_sigma: BiasPrior = BIAS_PRIOR_SIGMA) -> Solution:
    """Run one linear method on a window and package the :class:`Solution` (all candidates in extra)."""
    start = time.perf_counter()
    sys = build_system(window, with_bias)
    reason = observability_status(window, sys)
    if reason:
        return failed(window, reason, start)
    result = solve_linear(sys, window.gravity, constrain_gravity, reweight, bias_prior_sigma)
    if not result.candidates:
        return failed(window, result.status, start, condition_number=result.condition_number)
    degenerate = degenerate_status(result)
    if degenerate:
        return failed(window, degenerate, start, condition_number=result.condition_number)
    cands = [_candidate_dict(window, sys, c) for c in result.candidates]
    best = cands[0]
    status = (implausible_state_status(best["velocity"], best["features"])
              or implausible_bias_status(best["accel_bias"]) or _ambiguity(result) or "ok")
    n = len(sys.mu)
    sol = Solution(
        status=status, velocity=best["velocity"], gravity=best["gravity"], features=best["features"],
        accel_bias=best["accel_bias"], candidate_costs=[c["cost"] for c in cands],
        residual_rms_rad=float(np.sqrt(best["cost"] / max(n, 1))), condition_number=result.condition_number,
    )
    sol.extra.update(candidates=cands, note=result.note, n_images=sys.n_images,
                     n_features_used=len(sys.used_features), dropped_features=list(sys.dropped),
                     exact_bias_jacobians=sys.exact_bias_jacobians, gravity_norm=float(np.linalg.norm(best["gravity"])))
    summarize(sol)
    sol.extra["runtime_us"] = (time.perf_counter() - start) * 1e6
    return sol


def closed_form(window: SingleWindow, reweight: int = 2) -> Solution:
    """The paper's closed form (eqs. 22-24): ``reweight=0`` is the plain (unweighted) pseudo-inverse."""
    return linear_solution(window, with_bias=False, constrain_gravity=False, reweight=reweight)


def constrained(window: SingleWindow, reweight: int = 2) -> Solution:
    """Closed form with ``|chi| = g`` enforced exactly (secular equation, global minimizer)."""
    return linear_solution(window, with_bias=False, constrain_gravity=True, reweight=reweight)


def bias_method(window: SingleWindow, constrain_gravity: bool = True, reweight: int = 2,
                bias_prior_sigma: BiasPrior = BIAS_PRIOR_SIGMA) -> Solution:
    """Accelerometer bias as three more linear unknowns (property 13, eqs. 27-28), with a zero-mean prior on
    the residual bias: ``bias_prior_sigma`` m/s^2 (the turn-on bias; None for the plain least squares), tight
    along gravity when the window stage measured that component (:func:`accel_bias_prior`), or a 3x3
    covariance as given."""
    prior = accel_bias_prior(window, bias_prior_sigma) if np.ndim(bias_prior_sigma) == 0 else bias_prior_sigma
    return linear_solution(window, True, constrain_gravity, reweight, prior)


def ml(window: SingleWindow, **kwargs) -> Solution:
    """Maximum likelihood refinement (see :func:`vifuse_cli.solvers.single_ml.refine`)."""
    from vifuse_cli.solvers.single_ml import ml_method

    return ml_method(window, **kwargs)


SINGLE_METHODS: dict[str, Callable[[SingleWindow], Solution]] = {
    "closed-form": closed_form,
    "constrained": constrained,
    "bias": bias_method,
    "ml": ml,
}
DEFAULT_SINGLE_METHOD = "ml"  # most accurate, measured: benchmarks/results/single_room.md
