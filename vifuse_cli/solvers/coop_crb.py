"""IMU noise in the preintegrated quantities, and a Cramer-Rao bound for the cooperative state.

**Preintegration errors** (first order, per agent, in N = the body frame at tA). With the measured
gyro ``w + n_g + b_g`` and accelerometer ``f + n_a + b_a`` (white densities ``sigma_g``, ``sigma_a``,
biases random walks ``sigma_bg``, ``sigma_ba``), writing ``C_meas = exp([dtheta]x) C``,
``gamma_meas = gamma + dgamma``, ``beta_meas = beta + dbeta`` and ``a = C f``::

    dtheta' = C (n_g + b_g)         dgamma' = -[a]x dtheta + C (n_a + b_a)        dbeta' = dgamma
    b_g' = w_bg                     b_a' = w_ba

all zero at tA (biases known at tA, unless an unknown constant bias is injected). It is integrated
on a uniform grid (``step``) with the truth's ``C`` and ``a``: ``s_{k+1} = F_k s_k + G_k nu_k`` for
``s = (dtheta, dgamma, dbeta, b_g, b_a)``; covariances ``P_{k+1} = F P F^T + G Q G^T`` and
cross-covariances ``Cov(s_j, s_i) = Phi_j Phi_i^-1 P_i`` (``Phi`` the cumulative transition).

**Bound.** Linearize at the truth: whitened bearing residuals ``y = J_x x + J_e e + n`` (``n ~ N(0, I)``,
the bearing noise in units of sigma), with ``x`` the 9 window-start unknowns (xi_A, eta_A, dphi) and
``e ~ N(0, S_e)`` the preintegration errors of both agents at every observation time and at t_ref; the
reported state error is ``z = G_x x + G_e e`` (P, V, rotation vector at t_ref). For this linear
Gaussian model with a flat prior on x the best unbiased estimator is the generalized least squares /
best linear unbiased predictor, whose error covariance is the (hybrid) Cramer-Rao bound::

    S_y = I + J_e S_e J_e^T,   K = (J_x^T S_y^-1 J_x)^-1 J_x^T S_y^-1,
    A = G_x K + G_e S_e J_e^T S_y^-1 (I - J_x K),
    CRB(z) = (A J_e - G_e) S_e (A J_e - G_e)^T + A A^T

With ``S_e = 0`` this is ``G_x (J_x^T J_x)^-1 G_x^T``, the bearing-only bound the ML covariance reports.
The Jacobians are central finite differences of the ML residual model (coop_ml) and of
``coop_state_at_reference``: an independent check of the analytic Jacobians.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from vifuse_cli.geometry import hat, so3_exp, so3_log
from vifuse_cli.solvers import coop_ml
from vifuse_cli.solvers.problem import CoopWindow, ImuNoiseParams, Preintegrated, coop_state_at_reference

if TYPE_CHECKING:
    from vifuse_cli.simulate.trajectory import Flight

Array = np.ndarray


@dataclass(frozen=True)
class ImuErrorModel:
    """One agent's linear error dynamics on a uniform grid ``times`` (relative to tA)."""

    times: Array  # (m,)
    rot: Array  # (m,3,3) C(t_k)
    accel: Array  # (m,3) a_k = C f_k in N
    noise: ImuNoiseParams

    @property
    def step(self) -> float:
        return float(self.times[1] - self.times[0])

    def transitions(self) -> tuple[Array, Array]:
        """(F_k, G_k Q G_k^T) for every step k; shapes (m-1,15,15)."""
        h = self.step
        m = len(self.times) - 1
        f = np.broadcast_to(np.eye(15), (m, 15, 15)).copy()
        c = self.rot[:-1]
        f[:, 0:3, 9:12] = c * h
        f[:, 3:6, 0:3] = -hat(self.accel[:-1]) * h
        f[:, 3:6, 12:15] = c * h
        f[:, 6:9, 3:6] = np.eye(3) * h
        nz = self.noise
        q = np.zeros((m, 15, 15))
        q[:, 0:3, 0:3] = np.eye(3) * nz.gyro_noise_density**2 * h  # C C^T = I
        q[:, 3:6, 3:6] = np.eye(3) * nz.accel_noise_density**2 * h
        q[:, 9:12, 9:12] = np.eye(3) * nz.gyro_random_walk**2 * h
        q[:, 12:15, 12:15] = np.eye(3) * nz.accel_random_walk**2 * h
        return f, q

    def sample(self, rng: np.random.Generator, accel_bias: Array | None = None,
               gyro_bias: Array | None = None) -> Array:
        """One realization of the error state on the grid, (m, 15); optional unknown constant biases."""
        h = self.step
        m = len(self.times)
        nz = self.noise
        s = np.zeros((m, 15))
        s[0, 9:12] = 0.0 if gyro_bias is None else gyro_bias
        s[0, 12:15] = 0.0 if accel_bias is None else accel_bias
        ng = rng.normal(size=(m, 3)) * nz.gyro_noise_density / np.sqrt(h)
        na = rng.normal(size=(m, 3)) * nz.accel_noise_density / np.sqrt(h)
        wg = rng.normal(size=(m, 3)) * nz.gyro_random_walk * np.sqrt(h)
        wa = rng.normal(size=(m, 3)) * nz.accel_random_walk * np.sqrt(h)
        bg = s[0, 9:12] + np.concatenate([np.zeros((1, 3)), np.cumsum(wg[:-1], axis=0)])
        ba = s[0, 12:15] + np.concatenate([np.zeros((1, 3)), np.cumsum(wa[:-1], axis=0)])
        s[:, 9:12], s[:, 12:15] = bg, ba
        dtheta_rate = np.einsum("kij,kj->ki", self.rot, ng + bg)
        s[1:, 0:3] = np.cumsum(dtheta_rate[:-1], axis=0) * h
        dgamma_rate = -np.cross(self.accel, s[:, 0:3]) + np.einsum("kij,kj->ki", self.rot, na + ba)
        s[1:, 3:6] = np.cumsum(dgamma_rate[:-1], axis=0) * h
        s[1:, 6:9] = np.cumsum(s[:-1, 3:6], axis=0) * h
        return s

    def covariance(self, index: Array) -> Array:
        """Joint covariance of (dtheta, dgamma, dbeta) at grid indices ``index`` (sorted): (9q, 9q)."""
        f, q = self.transitions()
        m = len(self.times)
        phi = np.empty((m, 15, 15))
        p = np.empty((m, 15, 15))
        phi[0] = np.eye(15)
        p[0] = 0.0
        for k in range(m - 1):
            phi[k + 1] = f[k] @ phi[k]
            p[k + 1] = f[k] @ p[k] @ f[k].T + q[k]
        idx = np.asarray(index)
        ph = phi[idx]
        mi = np.linalg.solve(ph, p[idx])[:, :, :9]  # Phi_i^-1 P_i, columns of the 9 error states
        cov = np.einsum("bij,ajk->abik", ph[:, :9, :], mi)  # (q_b, q_a): Cov(s_b, s_a) for b >= a
        # cov[a, b] = Phi_b Phi_a^-1 P_a = Cov(s_b, s_a), valid for b >= a
        n = len(idx)
        upper = np.triu(np.ones((n, n), dtype=bool))
        full = np.where(upper[:, :, None, None], np.swapaxes(cov, 2, 3), np.swapaxes(cov, 0, 1))
        return full.transpose(0, 2, 1, 3).reshape(9 * n, 9 * n)


def grid_index(model: ImuErrorModel, times: Array) -> Array:
    """Nearest grid index of each time."""
    return np.clip(np.rint((np.asarray(times) - model.times[0]) / model.step).astype(int), 0, len(model.times) - 1)


def _perturb(pre: Preintegrated, e1: Array | None, e2: Array | None) -> Preintegrated:
    """Apply error states (n, 9) = (dtheta, dgamma, dbeta) of agents 1 / 2 to preintegrated quantities."""
    kw = {}
    for tag, e in (("1", e1), ("2", e2)):
        if e is None:
            continue
        rot, vel, beta = getattr(pre, "rot_" + tag), getattr(pre, "vel_" + tag), getattr(pre, "beta_" + tag)
        kw["rot_" + tag] = so3_exp(e[:, 0:3]) @ rot
        kw["vel_" + tag] = vel + e[:, 3:6]
        kw["beta_" + tag] = beta + e[:, 6:9]
    return replace(pre, **kw)


def apply_imu_errors(window: CoopWindow, models: tuple[ImuErrorModel, ImuErrorModel],
                     states: tuple[Array, Array]) -> CoopWindow:
    """The window as a real IMU would give it: errors (grid states from ImuErrorModel.sample) applied
    to every preintegrated quantity (cameras' times and t_ref, nearest grid point)."""
    def at(pre: Preintegrated) -> Preintegrated:
        e = [st[grid_index(md, pre.times), :9] for md, st in zip(models, states, strict=True)]
        return _perturb(pre, e[0], e[1])

    cam1 = replace(window.cam1, imu=at(window.cam1.imu))
    cam2 = None if window.cam2 is None else replace(window.cam2, imu=at(window.cam2.imu))
    return replace(window, cam1=cam1, cam2=cam2, reference=at(window.reference))


def _state_error(window: CoopWindow, ref: Preintegrated, x: Array, base: tuple[Array, Array, Array],
                 truth: tuple[Array, Array, Array]) -> Array:
    xi, eta, rot = base
    p, v, r = coop_state_at_reference(ref, xi + x[0:3], eta + x[3:6], so3_exp(x[6:9]) @ rot)
    return np.concatenate([p - truth[0], v - truth[1], so3_log(r @ truth[2].T)])


def coop_crb(window: CoopWindow, xi_a: Array, eta_a: Array, rot_a: Array,
             models: tuple[ImuErrorModel, ImuErrorModel] | None = None, use_tags: bool = True,
             step: float = 1e-6) -> Array:
    """Cramer-Rao bound (9x9) of (P, V, rotation vector) at t_ref for ``window`` (noise-free data at the
    true unknowns ``xi_a, eta_a, rot_a``), with bearing noise ``window.cam*.sigma_rad`` and, when
    ``models`` is given, the IMU noise of both agents propagated into the preintegrated quantities."""
    obs = coop_ml._stack_window(window, use_tags)
    for o in obs:
        coop_ml._assign(o, xi_a, eta_a, rot_a)

    def residual(x: Array) -> Array:
        xi, eta, rot = xi_a + x[0:3], eta_a + x[3:6], so3_exp(x[6:9]) @ rot_a
        return np.concatenate([coop_ml._residuals(o, xi, eta, rot, False)[0] for o in obs])

    jx = np.stack([(residual(step * e) - residual(-step * e)) / (2 * step) for e in np.eye(9)], axis=1)
    truth = coop_state_at_reference(window.reference, xi_a, eta_a, rot_a)
    base = (xi_a, eta_a, rot_a)
    gx = np.stack([(_state_error(window, window.reference, step * e, base, truth)
                    - _state_error(window, window.reference, -step * e, base, truth)) / (2 * step)
                   for e in np.eye(9)], axis=1)
    if models is None:
        info = jx.T @ jx
        return gx @ np.linalg.inv(info) @ gx.T
    # error vector e, per agent: (dtheta, dbeta) at every observation grid point, plus dgamma at t_ref
    ref_times = window.reference.times
    obs_times = np.concatenate([o.times for o in obs])
    jes, sigmas, ges = [], [], []
    for agent, md in enumerate(models):
        ref_idx = int(grid_index(md, ref_times)[0])
        idx = np.unique(np.concatenate([grid_index(md, obs_times), [ref_idx]]))
        comps = np.array([0, 1, 2, 6, 7, 8])
        sel = [9 * k + c for k, i in enumerate(idx) for c in (range(9) if i == ref_idx else comps)]
        lookup = -np.ones(9 * len(idx), dtype=np.int64)
        lookup[sel] = np.arange(len(sel))
        sigmas.append(md.covariance(idx)[np.ix_(sel, sel)])
        je = np.zeros((jx.shape[0], len(sel)))
        row0 = 0
        for o in obs:
            n_rows = 2 * len(o.times)
            pos = 9 * np.searchsorted(idx, grid_index(md, o.times))
            for comp in comps:
                d = np.zeros((len(o.times), 9))
                d[:, comp] = step
                diff = (coop_ml._residuals(_perturbed_obs(o, agent, d), xi_a, eta_a, rot_a, False)[0]
                        - coop_ml._residuals(_perturbed_obs(o, agent, -d), xi_a, eta_a, rot_a, False)[0]) / (2 * step)
                je[row0 + np.arange(n_rows), np.repeat(lookup[pos + comp], 2)] = diff
            row0 += n_rows
        ge = np.zeros((9, len(sel)))
        ref_pos = 9 * int(np.searchsorted(idx, ref_idx))
        for comp in range(9):
            d = np.zeros((1, 9))
            d[0, comp] = step
            pair_p = (d, None) if agent == 0 else (None, d)
            pair_m = (-d, None) if agent == 0 else (None, -d)
            ge[:, lookup[ref_pos + comp]] = (
                _state_error(window, _perturb(window.reference, *pair_p), np.zeros(9), base, truth)
                - _state_error(window, _perturb(window.reference, *pair_m), np.zeros(9), base, truth)) / (2 * step)
        jes.append(je)
        ges.append(ge)
    return hybrid_bound(jx, jes, sigmas, gx, ges)


def hybrid_bound(jx: Array, jes: list[Array], sigmas: list[Array], gx: Array, ges: list[Array]) -> Array:
    """Error covariance of the best linear unbiased predictor of ``z = G_x x + G_e e`` (module docstring),
    with ``e`` made of independent blocks (one per agent): ``J_e = [J_1 J_2]``, ``S_e = diag(S_1, S_2)``."""
    ny = jx.shape[0]
    s_y = np.eye(ny)
    for je, se in zip(jes, sigmas, strict=True):
        s_y += je @ se @ je.T
    chol = np.linalg.cholesky(s_y)
    s_y_inv = np.linalg.solve(chol.T, np.linalg.solve(chol, np.eye(ny)))
    sx = s_y_inv @ jx
    info = jx.T @ sx
    k = np.linalg.solve(info, sx.T)  # (9, ny) GLS gain
    resid_op = np.eye(ny) - jx @ k
    a = gx @ k
    for je, se, ge in zip(jes, sigmas, ges, strict=True):
        a = a + ((ge @ se) @ je.T) @ s_y_inv @ resid_op
    cov = a @ a.T
    for je, se, ge in zip(jes, sigmas, ges, strict=True):
        d = a @ je - ge
        cov += d @ se @ d.T
    return 0.5 * (cov + cov.T)


def _perturbed_obs(o: coop_ml._Obs, agent: int, d: Array) -> coop_ml._Obs:
    """Copy of stacked observations with agent ``agent``'s (dtheta, ., dbeta) perturbed by ``d`` (n, 9)."""
    if agent == 0:
        return replace(o, c1=so3_exp(d[:, 0:3]) @ o.c1, beta1=o.beta1 + d[:, 6:9])
    return replace(o, c2=so3_exp(d[:, 0:3]) @ o.c2, beta2=o.beta2 + d[:, 6:9])


def truth_imu_model(flight: Flight, agent: str, t_start: float, length: float, noise: ImuNoiseParams,
                    rate: float = 600.0) -> ImuErrorModel:
    """ImuErrorModel of ``agent`` over [t_start, t_start + length] from the kinematic truth (a Flight)."""
    times = np.arange(0.0, length + 0.5 / rate + 1e-9, 1.0 / rate)
    st = flight.state(t_start + times)[agent]
    r_a = st.rotation[0]
    g_w = np.array([0.0, 0.0, -flight.gravity])
    rot = np.einsum("ji,njk->nik", r_a, st.rotation)
    accel = (st.acceleration - g_w) @ r_a
    return ImuErrorModel(times, rot, accel, noise)


__all__ = ["ImuErrorModel", "apply_imu_errors", "coop_crb", "hybrid_bound", "truth_imu_model"]
