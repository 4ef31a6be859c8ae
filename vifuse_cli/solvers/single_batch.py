"""Batched single-agent linear solutions: many windows at once, no Python loop over windows or bearings.

The same estimator as :func:`vifuse_cli.solvers.single_agent.closed_form` / ``constrained`` (eqs. 22-24, the
depths eliminated by projection, two depth/Huber reweighting passes, ``|chi| = g`` by the secular equation;
see :mod:`vifuse_cli.solvers.single_closed_form`), computed on the concatenated bearings of all windows:

- the per-bearing terms ``P_j``, ``P_j r_j``, ``r_j^T P_j r_j`` once; per pass their time moments per feature by
  one segmented sum (``np.add.reduceat``) and per window by a second one;
- the (3K + 6) normal matrices of all windows with the same number of features K stacked, equilibrated and
  solved by one batched LAPACK call; ``|chi| = g`` by the batched 3x3 Schur complement, batched eigen-
  decompositions and a vectorized safeguarded Newton iteration on the secular equation;
- the reweighting (depths, bearing angles, the per-window median depth floor, Huber) on the flat arrays.

Windows the fast path must not take (an observability status, a minimal case, a feature that cannot be
located, a nearly singular system, the hard case of the sphere problem) are solved by the single-window
function, so every window gets exactly what :data:`SINGLE_METHODS` gives (statuses included).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.solvers.problem import SingleWindow, Solution
from vifuse_cli.solvers.single_closed_form import HUBER_K, NULL_TOL

Array = NDArray[np.float64]

BATCH_EIG_TOL = 1e-10  # scaled normal-matrix eigenvalue ratio below which a window goes to the single path


@dataclass
class BatchResult:
    """Per window at t_ref (in B): ``velocity`` (B, 3), ``gravity`` (B, 3), ``features`` (list of (K_w, 3)),
    ``cost`` (sum of squared bearing angles, rad^2), ``status`` and whether the single-window path solved it;
    ``condition_number`` (column-scaled reduced system of the last pass, as the single-window methods report it),
    ``n_bearings``, and the single-window path's own :class:`Solution` where it was taken (else None)."""

    velocity: Array
    gravity: Array
    features: list[Array]
    cost: Array
    status: list[str]
    single_path: NDArray[np.bool_]
    condition_number: Array | None = None
    n_bearings: NDArray[np.int64] | None = None
    single_solutions: list[Solution | None] | None = None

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
        return summarize(sol) if ok else sol


def _segment_starts(sorted_keys: NDArray[np.int64], n_segments: int) -> NDArray[np.int64]:
    return np.searchsorted(sorted_keys, np.arange(n_segments))


def _segment_median(values: Array, seg: NDArray[np.int64], n_seg: int) -> Array:
    """Median of ``values`` within each segment id (as np.median: the mean of the two middle values)."""
    span = float(np.nanmax(np.abs(values))) if len(values) else 1.0
    key = seg + 0.5 * np.nan_to_num(values, nan=0.0) / (span * (1.0 + 1e-9) if span > 0 else 1.0)  # values >= 0
    order = np.argsort(key, kind="stable")
    v = values[order]
    counts = np.bincount(seg, minlength=n_seg)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    lo = start + (counts - 1) // 2
    hi = start + counts // 2
    return 0.5 * (v[lo] + v[hi])


def _secular(sig: Array, e: Array, radius: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Vectorized :func:`~vifuse_cli.solvers.single_closed_form._sphere_diagonal` (not the hard case): the root
    ``lambda* < sig_0`` of ``sum e_i^2 / (sig_i - lambda)^2 = r^2`` per row; returns (z, hard-case mask)."""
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
        done = np.abs(phi) * r < 1e-15
        active &= ~done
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
    return e / (sig - lam[:, None]), hard


class _Flat:
    """The concatenated bearings of the windows the fast path takes."""

    def __init__(self, windows: list[SingleWindow]):
        b = len(windows)
        self.n_w = np.array([len(w.imu.times) for w in windows], dtype=np.int64)
        self.k_w = np.array([len(w.feature_ids) for w in windows], dtype=np.int64)
        self.win = np.repeat(np.arange(b), self.n_w)
        self.t = np.concatenate([w.imu.times for w in windows]).astype(float)
        rot = np.concatenate([w.imu.rot_1 for w in windows]).astype(float)
        bear = np.concatenate([w.bearings for w in windows]).astype(float)
        self.sigma = np.concatenate([w.sigma_rad for w in windows]).astype(float)
        self.vel = np.concatenate([w.imu.vel_1 for w in windows]).astype(float)
        self.foff = np.concatenate([[0], np.cumsum(self.k_w)[:-1]])
        self.gf = self.foff[self.win] + np.concatenate([w.feature_index for w in windows]).astype(np.int64)
        self.kg = int(self.k_w.sum())
        self.fwin = np.repeat(np.arange(b), self.k_w)
        centre = np.stack([np.asarray(w.camera_centre, float) for w in windows])
        mu = np.einsum("nij,nj->ni", rot, bear)
        self.mu = mu / np.sqrt(np.einsum("ni,ni->n", mu, mu))[:, None]
        beta = np.concatenate([w.imu.beta_1 for w in windows]).astype(float)
        self.known = beta + np.einsum("nij,nj->ni", rot, centre[self.win])
        self.gravity = np.array([w.gravity for w in windows], float)
        self.accel_density = np.array([w.noise.accel_noise_density for w in windows], float)
        self.ref_t = np.array([float(w.reference.times[0]) for w in windows])
        self.ref_rot = np.stack([w.reference.rot_1[0] for w in windows]).astype(float)
        self.ref_vel = np.stack([w.reference.vel_1[0] for w in windows]).astype(float)
        self.ref_beta = np.stack([w.reference.beta_1[0] for w in windows]).astype(float)

    def checks(self) -> NDArray[np.bool_]:
        """Windows the fast path may take (the single-window checks, vectorized; the rest go to the single path)."""
        b = len(self.n_w)
        t, win, gf, mu = self.t, self.win, self.gf, self.mu
        new = np.ones(len(t), dtype=bool)
        new[1:] = (t[1:] != t[:-1]) | (win[1:] != win[:-1])
        sorted_ok = np.bincount(win[1:], weights=((t[1:] < t[:-1]) & (win[1:] == win[:-1])), minlength=b) == 0
        n_img = np.bincount(win, weights=new, minlength=b)
        first = np.full(self.kg, -1, dtype=np.int64)
        first[gf[::-1]] = np.arange(len(gf))[::-1]
        c = mu[first[gf]]
        cross2 = ((mu[:, 1] * c[:, 2] - mu[:, 2] * c[:, 1]) ** 2 + (mu[:, 2] * c[:, 0] - mu[:, 0] * c[:, 2]) ** 2
                  + (mu[:, 0] * c[:, 1] - mu[:, 1] * c[:, 0]) ** 2)
        good_f = (np.bincount(gf, minlength=self.kg) >= 2) & (np.bincount(gf, weights=cross2 > 1e-18,
                                                                         minlength=self.kg) > 0)
        all_f = np.bincount(self.fwin, weights=~good_f, minlength=b) == 0
        max_cross2 = np.full(b, -np.inf)
        np.maximum.at(max_cross2, win, cross2)
        limit = 3.0 * _segment_median(np.where(self.sigma > 0, self.sigma, np.nan), win, b)
        parallax = ~(np.sqrt(np.maximum(max_cross2, 0.0)) < np.nan_to_num(limit, nan=0.0))
        k = self.k_w
        need = np.where(k == 1, 4, 3)
        enough = (n_img > need) & (2 * self.n_w >= 3 * k + 6) & (k >= 1)
        # excitation (property 8 / VII-B3): the N-frame specific-force integral is not q t
        tt = np.bincount(win, weights=t * t, minlength=b)
        q = np.stack([np.bincount(win, weights=t * self.vel[:, i], minlength=b) for i in range(3)], axis=1)
        q /= np.where(tt > 0, tt, 1.0)[:, None]
        res = self.vel - t[:, None] * q[win]
        rms = np.sqrt(np.bincount(win, weights=np.einsum("ni,ni->n", res, res), minlength=b) / self.n_w)
        tmax = np.full(b, -np.inf)
        tmin = np.full(b, np.inf)
        np.maximum.at(tmax, win, t)
        np.minimum.at(tmin, win, t)
        noise = 3.0 * self.accel_density * np.sqrt(np.maximum(tmax - tmin, 1e-12)) + 1e-9
        return sorted_ok & all_f & parallax & enough & (rms > noise) & (tt > 0)


def _subset(windows: list[SingleWindow], keep: NDArray[np.bool_]) -> list[SingleWindow]:
    return [w for w, k in zip(windows, keep, strict=True) if k]


def solve_batch(windows: list[SingleWindow], constrain_gravity: bool, reweight: int = 2) -> BatchResult:
    """``closed-form`` (``constrain_gravity=False``) or ``constrained`` on many windows (module docstring)."""
    from vifuse_cli.solvers.single_agent import closed_form, constrained, implausible_state_status

    b_all = len(windows)
    vel_out = np.full((b_all, 3), np.nan)
    grav_out = np.full((b_all, 3), np.nan)
    cost_out = np.full(b_all, np.nan)
    cond_out = np.full(b_all, np.nan)
    n_bear = np.array([len(w.imu.times) for w in windows], dtype=np.int64)
    sols: list[Solution | None] = [None] * b_all
    feats_out: list[Array] = [np.full((len(w.feature_ids), 3), np.nan) for w in windows]
    status = ["ok"] * b_all
    single = np.zeros(b_all, dtype=bool)
    if b_all:
        flat = _Flat(windows)
        take = flat.checks()
        if not take.all():
            single |= ~take
        idx = np.flatnonzero(take)
        if len(idx):
            sub = flat if take.all() else _Flat(_subset(windows, take))
            res = _solve_flat(sub, constrain_gravity, reweight)
            ok = res["ok"]
            single[idx[~ok]] = True
            good = idx[ok]
            vel_out[good] = res["velocity"][ok]
            grav_out[good] = res["gravity"][ok]
            cost_out[good] = res["cost"][ok]
            cond_out[good] = res["condition_number"][ok]
            for j in np.flatnonzero(ok):
                lo = sub.foff[j]
                feats_out[idx[j]] = res["features"][lo:lo + sub.k_w[j]]
                status[idx[j]] = implausible_state_status(vel_out[idx[j]], feats_out[idx[j]]) or "ok"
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
    return BatchResult(vel_out, grav_out, feats_out, cost_out, status, single, cond_out, n_bear, sols)


def _solve_flat(f: _Flat, constrain: bool, reweight: int) -> dict:
    """The fast path on the flat arrays: three weighted passes, the final state at t_ref."""
    b = len(f.n_w)
    mu, r, t = f.mu, f.known, f.t
    n = len(t)
    proj = -(mu[:, :, None] * mu[:, None, :])
    d3 = np.arange(3)
    proj[:, d3, d3] += 1.0
    pr = r - mu * np.einsum("ni,ni->n", mu, r)[:, None]
    terms = np.concatenate([proj.reshape(n, 9), pr], axis=1)  # (n, 12)
    powers = t[:, None] ** np.arange(5)[None, :]  # (n, 5)
    # each feature's bearings gathered into a padded (Kg, L) block (pad -> a zero row): the per-feature time
    # moments are then one batched (5 x L) @ (L x 12) product per pass
    order = np.argsort(f.gf, kind="stable")
    counts = np.bincount(f.gf, minlength=f.kg)
    fstart = np.concatenate([[0], np.cumsum(counts)[:-1]])
    width = int(counts.max())
    slot = np.arange(width)[None, :]
    gather = np.where(slot < counts[:, None], order[np.minimum(fstart[:, None] + slot, n - 1)], n)  # (Kg, L)
    terms_g = np.concatenate([terms, np.zeros((1, 12))])[gather]  # (Kg, L, 12)
    powers_g = np.concatenate([powers, np.zeros((1, 5))])[gather].transpose(0, 2, 1).copy()  # (Kg, 5, L)
    # everything per bearing from here on in the same (Kg, L) layout: no per-pass gathers over all bearings
    valid = gather < n
    pad = np.concatenate
    r_g = pad([r, np.zeros((1, 3))])[gather]
    mu_g = pad([mu, np.zeros((1, 3))])[gather]
    t_g = pad([t, [0.0]])[gather]
    th_g = 0.5 * t_g * t_g
    sig_g = pad([np.where(f.sigma > 0, f.sigma, 1.0), [1.0]])[gather]
    noisy = np.bincount(f.win, weights=f.sigma > 0, minlength=b) > 0
    noisy_f = noisy[f.fwin][:, None]
    weights_g = valid / (sig_g * sig_g)
    uniform = bool(valid.all())
    ok = np.ones(b, dtype=bool)
    groups = [(k, np.flatnonzero(f.k_w == k)) for k in np.unique(f.k_w)]
    y = np.zeros((b, 6))
    cond = np.full(b, np.nan)
    feats = np.zeros((f.kg, 3))
    for p in range(reweight + 1):
        mom_f = np.matmul(powers_g * weights_g[:, None, :], terms_g)  # (Kg, 5, 12)
        tot = np.add.reduceat(mom_f.reshape(f.kg, 60), f.foff, axis=0).reshape(b, 5, 12).transpose(1, 0, 2)
        mom = mom_f.transpose(1, 0, 2)  # (5, Kg, 12)
        for k, wi in groups:
            yk, fk, okk, ck = _solve_group(mom, tot, f.foff[wi], k, wi, f.gravity[wi], constrain, check=(p == 0),
                                           diagnostics=(p == reweight))
            y[wi] = yk
            if ck is not None:
                cond[wi] = ck
            feats[f.foff[wi][:, None] + np.arange(k)[None, :]] = fk
            ok[wi] &= okk
        y_f = y[f.fwin]  # (Kg, 6)
        pos = (feats[:, None, :] - r_g - t_g[:, :, None] * y_f[:, None, 0:3] - th_g[:, :, None] * y_f[:, None, 3:6])
        lam = np.einsum("klj,klj->kl", pos, mu_g)
        perp = pos - lam[:, :, None] * mu_g
        ang = np.arctan2(np.sqrt(np.einsum("klj,klj->kl", perp, perp)), lam)
        if p == reweight:
            break
        abs_lam = np.abs(lam)
        if uniform:
            med = np.empty(b)
            for k, wi in groups:
                rows = f.foff[wi][:, None] + np.arange(k)[None, :]
                med[wi] = np.median(abs_lam[rows].reshape(len(wi), -1), axis=1)
        else:
            med = _segment_median(abs_lam[valid], np.broadcast_to(f.fwin[:, None], valid.shape)[valid], b)
        floor = np.maximum(0.05 * med, 1e-2)
        lam_c = np.maximum(abs_lam, floor[f.fwin][:, None])
        weights_g = valid / (sig_g * lam_c) ** 2
        z = np.abs(ang) / sig_g
        hub = np.where(z > HUBER_K, HUBER_K / np.maximum(z, 1e-300), 1.0)
        weights_g = np.where(noisy_f, weights_g * hub, weights_g)
    ang = np.where(valid, ang, 0.0)
    cost = np.add.reduceat(np.einsum("kl,kl->k", ang, ang), f.foff)
    # state at t_ref (B): V = C^T (V_A + chi t + vel), chi_B = C^T chi, F_B = (F - disp) C
    tr = f.ref_t[:, None]
    v_n = y[:, 0:3] + y[:, 3:6] * tr + f.ref_vel
    disp = y[:, 0:3] * tr + 0.5 * y[:, 3:6] * tr * tr + f.ref_beta
    c = f.ref_rot
    velocity = np.einsum("bji,bj->bi", c, v_n)
    gravity = np.einsum("bji,bj->bi", c, y[:, 3:6])
    feats_b = np.einsum("kj,kji->ki", feats - disp[f.fwin], c[f.fwin])
    from vifuse_cli.solvers.single_agent import MAX_CONDITION

    ok &= cond <= MAX_CONDITION  # degenerate_configuration: the single-window path gives the status
    return {"ok": ok, "velocity": velocity, "gravity": gravity, "features": feats_b, "cost": cost,
            "condition_number": cond}


def _reduced_condition(a_s: Array, nf: int) -> Array:
    """Condition number of the column-scaled reduced system (features eliminated): the square root of the
    eigenvalue ratio of the Schur complement of the feature block, unit diagonal (``_reduced_diagnostics``)."""
    red = a_s[:, nf:, nf:] - np.einsum("bfi,bfj->bij", a_s[:, :nf, nf:], np.linalg.solve(a_s[:, :nf, :nf],
                                                                                        a_s[:, :nf, nf:]))
    dd = 1.0 / np.sqrt(np.maximum(np.diagonal(red, axis1=1, axis2=2), 1e-300))
    ev = np.linalg.eigvalsh(red * dd[:, :, None] * dd[:, None, :])
    sv = np.sqrt(np.maximum(ev, 0.0))
    return sv[:, -1] / np.maximum(sv[:, 0], 1e-300)


def _solve_group(mom: Array, tot: Array, foff: NDArray[np.int64], k: int, wi: NDArray[np.int64], gravity: Array,
                 constrain: bool, check: bool, diagnostics: bool = False
                 ) -> tuple[Array, Array, NDArray[np.bool_], Array | None]:
    """The normal equations of the windows ``wi`` (all with K features): [F_1..F_K, V, chi] (chi last: the
    unconstrained order is the same), equilibrated, solved by one batched call; with ``diagnostics`` the
    condition number of the reduced system too (else None)."""
    bk = len(wi)
    nf = 3 * k
    size = nf + 6
    gfk = foff[:, None] + np.arange(k)[None, :]  # (bk, k)
    m0 = mom[0][gfk]  # (bk, k, 12)
    m1, m2 = mom[1][gfk], mom[2][gfk]
    tw = tot[:, wi]  # (5, bk, 12)
    a = np.zeros((bk, size, size))
    rhs = np.empty((bk, size))
    for i in range(k):
        a[:, 3 * i:3 * i + 3, 3 * i:3 * i + 3] = m0[:, i, 0:9].reshape(bk, 3, 3)
    fy = np.concatenate([-m1[:, :, 0:9].reshape(bk, k, 3, 3), -0.5 * m2[:, :, 0:9].reshape(bk, k, 3, 3)], axis=3)
    fy = fy.reshape(bk, nf, 6)
    a[:, :nf, nf:] = fy
    a[:, nf:, :nf] = fy.transpose(0, 2, 1)
    p3 = 0.5 * tw[3, :, 0:9].reshape(bk, 3, 3)
    a[:, nf:nf + 3, nf:nf + 3] = tw[2, :, 0:9].reshape(bk, 3, 3)
    a[:, nf:nf + 3, nf + 3:] = p3
    a[:, nf + 3:, nf:nf + 3] = p3
    a[:, nf + 3:, nf + 3:] = 0.25 * tw[4, :, 0:9].reshape(bk, 3, 3)
    rhs[:, :nf] = m0[:, :, 9:12].reshape(bk, nf)
    rhs[:, nf:nf + 3] = -tw[1, :, 9:12]
    rhs[:, nf + 3:] = -0.5 * tw[2, :, 9:12]
    dg = np.diagonal(a, axis1=1, axis2=2)
    ok = np.all(dg > 0, axis=1)
    s = 1.0 / np.sqrt(np.where(dg > 0, dg, 1.0))
    a_s = a * s[:, :, None] * s[:, None, :]
    if check:
        ev = np.linalg.eigvalsh(a_s if not constrain else a_s[:, :nf + 3, :nf + 3])
        ok &= ev[:, 0] > BATCH_EIG_TOL * ev[:, -1]
    a_s[~ok] = np.eye(size)  # placeholders, solved by the single path
    cond = _reduced_condition(a_s, nf) if diagnostics else None
    rhs_s = s * rhs
    if not constrain:
        x = np.linalg.solve(a_s, rhs_s[:, :, None])[:, :, 0] * s
        return x[:, nf:], x[:, :nf].reshape(bk, k, 3), ok, cond
    no = nf + 3
    a_oo = a_s[:, :no, :no]
    aug = np.concatenate([a_s[:, :no, no:], rhs_s[:, :no, None]], axis=2)  # (bk, no, 4)
    sol = np.linalg.solve(a_oo, aug)
    sc = s[:, no:]
    quad_s = a_s[:, no:, no:] - np.einsum("bia,bic->bac", a_s[:, :no, no:], sol[:, :, :3])
    lin_s = rhs_s[:, no:] - np.einsum("bia,bi->ba", a_s[:, :no, no:], sol[:, :, 3])
    quad = quad_s / sc[:, :, None] / sc[:, None, :]  # chi in its own units
    quad = 0.5 * (quad + quad.transpose(0, 2, 1))
    lin = lin_s / sc
    sig, u = np.linalg.eigh(quad)
    e = np.einsum("bji,bj->bi", u, lin)
    z, hard = _secular(sig, e, gravity)
    ok &= ~hard & np.all(np.isfinite(z), axis=1) & (sig[:, 0] > NULL_TOL * np.abs(sig[:, 2]))
    chi = np.einsum("bij,bj->bi", u, np.where(np.isfinite(z), z, 0.0))
    x_o = (sol[:, :, 3] - np.einsum("bia,ba->bi", sol[:, :, :3], chi / sc)) * s[:, :no]
    y = np.concatenate([x_o[:, nf:], chi], axis=1)
    return y, x_o[:, :nf].reshape(bk, k, 3), ok, cond
