"""Batched single-agent linear solutions: many windows at once, no Python loop over windows or bearings.

The same estimator as :func:`vifuse_cli.solvers.single_agent.closed_form` / ``constrained`` (eqs. 22-24, the
depths eliminated by projection, two depth/Huber reweighting passes, ``|chi| = g`` by the secular equation;
see :mod:`vifuse_cli.solvers.single_closed_form`), computed by its lean core
(:func:`~vifuse_cli.solvers.single_closed_form.lean_solve`) on the concatenated bearings of all windows:

- the windows' bearings rotated into N and concatenated once, the single-window checks (observability,
  minimal cases, parallax) vectorized over the window segments;
- per pass the time moments of each feature (one batched product), the 3x3 feature blocks eliminated by their
  cofactor inverses, the 6x6 (V, chi) systems (or, with ``|chi| = g``, the 3x3 secular equations) of all
  windows at once; the reweighting (depths, bearing angles, per-window median depth floor, Huber) on the padded
  per-feature arrays.

Windows the lean path must not take (an observability status, a minimal case, a feature that cannot be
located, a nearly singular system, the hard case of the sphere problem, an implausible or degenerate result)
are solved by the single-window function, so every window gets exactly what :data:`SINGLE_METHODS` gives
(statuses included).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.solvers.problem import SingleWindow, Solution
from vifuse_cli.solvers.single_closed_form import lean_layout, lean_solve

Array = NDArray[np.float64]


@dataclass
class BatchResult:
    """Per window at t_ref (in B): ``velocity`` (B, 3), ``gravity`` (B, 3), ``features`` (list of (K_w, 3)),
    ``cost`` (sum of squared bearing angles, rad^2), ``status`` and whether the single-window path solved it;
    ``condition_number`` (column-scaled reduced system of the last pass, as the single-window methods report it),
    ``n_bearings``, the single-window path's own :class:`Solution` where it was taken (else None), and for the
    lean path the Lagrange multiplier of ``|chi| = g`` (NaN for the closed form) and the number of images."""

    velocity: Array
    gravity: Array
    features: list[Array]
    cost: Array
    status: list[str]
    single_path: NDArray[np.bool_]
    condition_number: Array | None = None
    n_bearings: NDArray[np.int64] | None = None
    single_solutions: list[Solution | None] | None = None
    lagrange: Array | None = None
    n_images: NDArray[np.int64] | None = None

    def solution(self, i: int) -> Solution:
        """Window ``i`` as a :class:`Solution` (roll, pitch, speed, distances in ``extra``): the single-window
        method's own result where it was taken, else the fast path's with the residual RMS and condition number
        the single-window method reports."""
        from vifuse_cli.solvers.single_agent import summarize

        if self.single_solutions is not None and self.single_solutions[i] is not None:
            return self.single_solutions[i]
        ok = np.all(np.isfinite(self.velocity[i]))
        sol = Solution(status=self.status[i], velocity=self.velocity[i] if ok else None,
                       gravity=self.gravity[i] if ok else None, features=self.features[i],
                       candidate_costs=[float(self.cost[i])] if ok else [])
        if ok and self.n_bearings is not None:
            sol.residual_rms_rad = float(np.sqrt(self.cost[i] / max(int(self.n_bearings[i]), 1)))
        if ok and self.condition_number is not None:
            sol.condition_number = float(self.condition_number[i])
        if ok:  # the single-window methods' extras (one candidate: no minimal case on this path)
            lagr = np.nan if self.lagrange is None else float(self.lagrange[i])
            sol.extra.update(note="" if np.isnan(lagr) else f"lagrange multiplier {lagr:.3e}",
                             n_features_used=len(self.features[i]), dropped_features=[],
                             gravity_norm=float(np.linalg.norm(self.gravity[i])))
            if self.n_images is not None:
                sol.extra["n_images"] = int(self.n_images[i])
        return summarize(sol) if ok else sol


def _segments_max(x: Array, starts: NDArray[np.int64]) -> Array:
    return np.maximum.reduceat(x, starts, axis=0)


class _Flat:
    """The concatenated bearings of windows (each window a contiguous segment, in window order)."""

    def __init__(self, windows: list[SingleWindow]):
        b = len(windows)
        self.n_w = np.array([len(w.imu.times) for w in windows], dtype=np.int64)
        self.k_w = np.array([len(w.feature_ids) for w in windows], dtype=np.int64)
        self.woff = np.zeros(b, dtype=np.int64)
        np.cumsum(self.n_w[:-1], out=self.woff[1:])
        self.win = np.repeat(np.arange(b), self.n_w)
        self.t = np.asarray(np.concatenate([w.imu.times for w in windows]), float)
        rot = np.asarray(np.concatenate([w.imu.rot_1 for w in windows]), float)
        bear = np.asarray(np.concatenate([w.bearings for w in windows]), float)
        self.sigma = np.asarray(np.concatenate([w.sigma_rad for w in windows]), float)
        self.vel = np.asarray(np.concatenate([w.imu.vel_1 for w in windows]), float)
        self.foff = np.zeros(b, dtype=np.int64)
        np.cumsum(self.k_w[:-1], out=self.foff[1:])
        self.gf = self.foff[self.win] + np.concatenate([w.feature_index for w in windows]).astype(np.int64)
        self.kg = int(self.k_w.sum())
        self.fwin = np.repeat(np.arange(b), self.k_w)
        centre = np.array([np.asarray(w.camera_centre, float) for w in windows])
        mu = np.einsum("nij,nj->ni", rot, bear)
        mu /= np.sqrt(np.einsum("ni,ni->n", mu, mu))[:, None]
        self.mu = mu
        self.known = np.asarray(np.concatenate([w.imu.beta_1 for w in windows]), float)
        if np.any(centre):
            self.known = self.known + np.einsum("nij,nj->ni", rot, centre[self.win])
        self.gravity = np.array([w.gravity for w in windows], float)
        self.accel_density = np.array([w.noise.accel_noise_density for w in windows], float)
        self.ref_t = np.array([float(w.reference.times[0]) for w in windows])
        self.ref_rot = np.array([w.reference.rot_1[0] for w in windows], float)
        self.ref_vel = np.array([w.reference.vel_1[0] for w in windows], float)
        self.ref_beta = np.array([w.reference.beta_1[0] for w in windows], float)
        self.windows = windows

    def checks(self) -> NDArray[np.bool_]:
        """Windows the lean path may take: the single-window checks (observability_status, minimal_case)
        vectorized over the window segments; the rest go to the single-window path."""
        b = len(self.n_w)
        t, win, gf, mu, woff = self.t, self.win, self.gf, self.mu, self.woff
        same = np.zeros(len(t), dtype=bool)
        same[1:] = win[1:] == win[:-1]
        step = np.zeros(len(t))
        step[1:] = t[1:] - t[:-1]
        sorted_ok = np.bincount(win, weights=same & (step < 0), minlength=b) == 0
        n_img = np.bincount(win, weights=~same | (step != 0), minlength=b)
        first = np.full(self.kg, -1, dtype=np.int64)
        first[gf[::-1]] = np.arange(len(gf))[::-1]
        c = mu[first[gf]]
        cross2 = ((mu[:, 1] * c[:, 2] - mu[:, 2] * c[:, 1]) ** 2 + (mu[:, 2] * c[:, 0] - mu[:, 0] * c[:, 2]) ** 2
                  + (mu[:, 0] * c[:, 1] - mu[:, 1] * c[:, 0]) ** 2)
        good_f = (np.bincount(gf, minlength=self.kg) >= 2) & (np.bincount(gf, weights=cross2 > 1e-18,
                                                                         minlength=self.kg) > 0)
        all_f = np.bincount(self.fwin, weights=~good_f, minlength=b) == 0
        max_cross2 = _segments_max(cross2, woff)
        # parallax: 3 x the median bearing sigma (of the sigmas > 0); a window with one sigma needs no median
        positive = self.sigma > 0
        s_pos = np.where(positive, self.sigma, np.inf)
        s_min = np.minimum.reduceat(s_pos, woff)
        s_max = _segments_max(np.where(positive, self.sigma, -np.inf), woff)
        limit = np.where(np.isfinite(s_min), 3.0 * s_min, 0.0)
        for i in np.flatnonzero(np.isfinite(s_min) & (s_max > s_min)):  # as single_agent._spread_limit
            sig = self.sigma[woff[i]:woff[i] + self.n_w[i]]
            limit[i] = 3.0 * float(np.median(sig[sig > 0]))
        parallax = ~(np.sqrt(np.maximum(max_cross2, 0.0)) < limit)
        k = self.k_w
        need = np.where(k == 1, 4, 3)
        enough = (n_img > need) & (2 * self.n_w >= 3 * k + 6) & (k >= 1)
        # excitation (property 8 / VII-B3): the N-frame specific-force integral is not q t
        tt = np.add.reduceat(t * t, woff)
        q = np.add.reduceat(t[:, None] * self.vel, woff, axis=0) / np.where(tt > 0, tt, 1.0)[:, None]
        res = self.vel - t[:, None] * q[win]
        rms = np.sqrt(np.add.reduceat(np.einsum("ni,ni->n", res, res), woff) / self.n_w)
        span = _segments_max(t, woff) - np.minimum.reduceat(t, woff)
        noise = 3.0 * self.accel_density * np.sqrt(np.maximum(span, 1e-12)) + 1e-9
        self.n_images = n_img.astype(np.int64)
        return sorted_ok & all_f & parallax & enough & (rms > noise) & (tt > 0)

    def layout(self, take: NDArray[np.bool_]):
        """The :class:`~vifuse_cli.solvers.single_closed_form.LeanLayout` of the windows ``take``."""
        if take.all():
            return lean_layout(self.mu, self.known, self.t, self.sigma, self.gf, self.k_w, self.gravity)
        keep = take[self.win]
        k_w = self.k_w[take]
        foff = np.zeros(len(k_w), dtype=np.int64)
        np.cumsum(k_w[:-1], out=foff[1:])
        # feature rows renumbered over the kept windows: row = foff'[window'] + feature slot
        new_index = np.cumsum(take) - 1
        row = foff[new_index[self.win[keep]]] + (self.gf[keep] - self.foff[self.win[keep]])
        return lean_layout(self.mu[keep], self.known[keep], self.t[keep], self.sigma[keep], row, k_w,
                           self.gravity[take])


def implausible_mask(velocity: Array, features: Array, fwin: NDArray[np.int64], n_windows: int) -> NDArray[np.bool_]:
    """Windows whose speed or a feature distance is beyond the plausible bounds or not finite (vectorized
    :func:`~vifuse_cli.solvers.single_agent.implausible_state_status`, which then words the status)."""
    from vifuse_cli.solvers.single_agent import MAX_PLAUSIBLE_FEATURE_DISTANCE, MAX_PLAUSIBLE_SPEED

    with np.errstate(over="ignore", invalid="ignore"):
        speed2 = np.einsum("bi,bi->b", velocity, velocity)
        dist2 = np.einsum("ki,ki->k", features, features)
    margin = 0.98  # conservative: the flagged windows are worded (and decided) by the single-window function
    bad_v = ~(speed2 <= (margin * MAX_PLAUSIBLE_SPEED) ** 2)
    bad_f = np.bincount(fwin, weights=~(dist2 <= (margin * MAX_PLAUSIBLE_FEATURE_DISTANCE) ** 2),
                        minlength=n_windows) > 0
    return bad_v | bad_f


def solve_batch(windows: list[SingleWindow], constrain_gravity: bool, reweight: int = 2) -> BatchResult:
    """``closed-form`` (``constrain_gravity=False``) or ``constrained`` on many windows (module docstring)."""
    from vifuse_cli.solvers.single_agent import MAX_CONDITION, closed_form, constrained, implausible_state_status

    b_all = len(windows)
    vel_out = np.full((b_all, 3), np.nan)
    grav_out = np.full((b_all, 3), np.nan)
    cost_out = np.full(b_all, np.nan)
    cond_out = np.full(b_all, np.nan)
    n_bear = np.array([len(w.imu.times) for w in windows], dtype=np.int64)
    sols: list[Solution | None] = [None] * b_all
    feats_out: list[Array] = [np.empty((0, 3))] * b_all  # every window's set below (lean or single path)
    lagr_out = np.full(b_all, np.nan)
    n_img_out = np.zeros(b_all, dtype=np.int64)
    status = ["ok"] * b_all
    single = np.ones(b_all, dtype=bool)
    lean_idx = np.flatnonzero((n_bear > 0) & np.array([len(w.feature_ids) > 0 for w in windows], dtype=bool))
    if len(lean_idx):
        sub = [windows[i] for i in lean_idx] if len(lean_idx) < b_all else windows
        flat = _Flat(sub)
        take = flat.checks()
        if take.any():
            res = lean_solve(flat.layout(take), constrain_gravity, reweight)
            idx = np.flatnonzero(take)
            f = _state_at_reference(flat, take, res.y, res.features)
            ok = res.ok & (res.condition_number <= MAX_CONDITION)  # degenerate: the single path words it
            bad = implausible_mask(f["velocity"], f["features"], res_fwin(flat, take), len(idx))
            good = np.flatnonzero(ok)
            gi = lean_idx[idx[good]]
            single[gi] = False
            vel_out[gi] = f["velocity"][good]
            grav_out[gi] = f["gravity"][good]
            cost_out[gi] = res.cost[good]
            cond_out[gi] = res.condition_number[good]
            lagr_out[gi] = res.lagrange[good]
            n_img_out[gi] = flat.n_images[take][good]
            k_sub = flat.k_w[take]
            foff = np.zeros(len(k_sub), dtype=np.int64)
            np.cumsum(k_sub[:-1], out=foff[1:])
            for j, i in zip(good, gi, strict=True):
                feats_out[i] = f["features"][foff[j]:foff[j] + k_sub[j]]
                if bad[j]:
                    status[i] = implausible_state_status(vel_out[i], feats_out[i]) or "ok"
    fn = constrained if constrain_gravity else closed_form
    for i in np.flatnonzero(single):
        sol = fn(windows[i], reweight=reweight)
        sols[i] = sol
        status[i] = sol.status
        if sol.velocity is not None:
            vel_out[i], grav_out[i] = sol.velocity, sol.gravity
            cost_out[i] = sol.candidate_costs[0]
            cond_out[i] = np.nan if sol.condition_number is None else sol.condition_number
        feats_out[i] = sol.features
    return BatchResult(vel_out, grav_out, feats_out, cost_out, status, single, cond_out, n_bear, sols, lagr_out,
                       n_img_out)


def res_fwin(flat: _Flat, take: NDArray[np.bool_]) -> NDArray[np.int64]:
    k_sub = flat.k_w[take]
    return np.repeat(np.arange(len(k_sub)), k_sub)


def _state_at_reference(flat: _Flat, take: NDArray[np.bool_], y: Array, feats: Array) -> dict:
    """The state at t_ref in B (V = C^T (V_A + chi t + vel), chi_B = C^T chi, F_B = (F - disp) C) of the windows
    ``take`` from the N-frame unknowns at tA (:func:`~vifuse_cli.solvers.single_closed_form.state_at_reference`)."""
    tr = flat.ref_t[take][:, None]
    c = flat.ref_rot[take]
    v_n = y[:, 0:3] + y[:, 3:6] * tr + flat.ref_vel[take]
    disp = y[:, 0:3] * tr + 0.5 * y[:, 3:6] * tr * tr + flat.ref_beta[take]
    fwin = res_fwin(flat, take)
    return {"velocity": np.matmul(v_n[:, None, :], c)[:, 0], "gravity": np.matmul(y[:, None, 3:6], c)[:, 0],
            "features": np.matmul((feats - disp[fwin])[:, None, :], c[fwin])[:, 0]}
