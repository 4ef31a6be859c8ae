"""Cooperative analytic solution (solvers/coop_analytic.py): noise-free exactness and behaviour.

Windows are generated here from an analytic two-drone kinematic truth (sinusoids), with the
preintegrated quantities computed in closed form from positions, velocities and attitudes
(independent of any IMU integration):
``C_i = R_W_Bi(tA)^T R_W_Bi(t)``, ``gamma_i = R_W_Bi(tA)^T (v_i(t) - v_i(tA) - g_W t)``,
``beta_i = R_W_Bi(tA)^T (p_i(t) - p_i(tA) - v_i(tA) t - g_W t^2 / 2)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

from vifuse_cli.geometry import rotation_error_deg, so3_exp
from vifuse_cli.solvers.coop_analytic import cayley_rotation, solve_analytic, solve_analytic_batch
from vifuse_cli.solvers.problem import CameraObservations, CoopWindow, Preintegrated

G_W = np.array([0.0, 0.0, -9.81])


@dataclass
class Drone:
    """p(t) = centre + amp sin(freq t + phase) per axis; R_W_B(t) = exp(rv0 + rv_amp sin(rv_freq t)) R_fix."""

    centre: np.ndarray
    amp: np.ndarray
    freq: np.ndarray
    phase: np.ndarray
    rv0: np.ndarray
    rv_amp: np.ndarray
    rv_freq: np.ndarray
    r_fix: np.ndarray

    def position(self, t: np.ndarray) -> np.ndarray:
        return self.centre + self.amp * np.sin(np.outer(t, self.freq) + self.phase)

    def velocity(self, t: np.ndarray) -> np.ndarray:
        return self.amp * self.freq * np.cos(np.outer(t, self.freq) + self.phase)

    def rotation(self, t: np.ndarray) -> np.ndarray:
        return so3_exp(self.rv0 + self.rv_amp * np.sin(np.outer(t, self.rv_freq))) @ self.r_fix


def random_drone(rng: np.random.Generator, centre: np.ndarray, r_fix: np.ndarray | None = None,
                 rv0: np.ndarray | None = None) -> Drone:
    return Drone(
        centre=centre, amp=rng.uniform(0.5, 1.5, 3), freq=rng.uniform(0.8, 2.0, 3),
        phase=rng.uniform(0, 2 * np.pi, 3),
        rv0=rng.normal(0, 0.5, 3) if rv0 is None else rv0, rv_amp=rng.uniform(0.1, 0.4, 3),
        rv_freq=rng.uniform(0.5, 1.5, 3), r_fix=np.eye(3) if r_fix is None else r_fix)


def preintegrate(drones: tuple[Drone, Drone], t_a: float, t_rel: np.ndarray) -> Preintegrated:
    out = {}
    for i, d in enumerate(drones, start=1):
        ra = d.rotation(np.array([t_a]))[0]
        pa, va = d.position(np.array([t_a]))[0], d.velocity(np.array([t_a]))[0]
        t_abs = t_a + t_rel
        out[f"rot_{i}"] = ra.T @ d.rotation(t_abs)
        out[f"vel_{i}"] = (d.velocity(t_abs) - va - np.outer(t_rel, G_W)) @ ra
        out[f"beta_{i}"] = (d.position(t_abs) - pa - np.outer(t_rel, va) - 0.5 * np.outer(t_rel**2, G_W)) @ ra
    return Preintegrated(times=t_rel, **out)


def bearings(observer: Drone, target: Drone, t_abs: np.ndarray, centre: np.ndarray,
             tag_mean: np.ndarray) -> np.ndarray:
    ro, rt = observer.rotation(t_abs), target.rotation(t_abs)
    ray_w = (target.position(t_abs) + rt @ tag_mean - observer.position(t_abs) - ro @ centre)
    ray_b = np.einsum("nji,nj->ni", ro, ray_w)
    return ray_b / np.linalg.norm(ray_b, axis=1, keepdims=True)


def make_window(drones: tuple[Drone, Drone], *, t_a: float = 2.0, duration: float = 3.0, rate: float = 30.0,
                two_cameras: bool = True, cam2_offset: float = 0.0, lever_arms: bool = False,
                sigma: float = 0.0, rng: np.random.Generator | None = None, window_id: int = 0):
    """A CoopWindow (B1 observes B2) and the truth (P, V, R) at t_ref = window end."""
    d1, d2 = drones
    t1 = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    c1 = np.array([0.05, -0.02, 0.03]) if lever_arms else np.zeros(3)
    tags2 = np.array([[0.1, 0.0, 0.02], [-0.1, 0.0, 0.06]]) if lever_arms else np.zeros((0, 3))
    mean2 = tags2.mean(axis=0) if len(tags2) else np.zeros(3)
    b1 = bearings(d1, d2, t_a + t1, c1, mean2)
    if sigma and rng is not None:
        b1 = perturb(b1, sigma, rng)
    cam1 = CameraObservations(imu=preintegrate(drones, t_a, t1), bearings=b1,
                              sigma_rad=np.full(len(t1), max(sigma, 1e-3)),
                              camera_centre=c1, target_tags=tags2)
    cam2 = None
    pairs = np.zeros((0, 2), dtype=np.int64)
    if two_cameras:
        t2 = t1 + cam2_offset
        t2 = t2[t2 <= duration + 1e-9]
        c2 = np.array([-0.04, 0.03, 0.01]) if lever_arms else np.zeros(3)
        tags1 = np.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.04]]) if lever_arms else np.zeros((0, 3))
        mean1 = tags1.mean(axis=0) if len(tags1) else np.zeros(3)
        b2 = bearings(d2, d1, t_a + t2, c2, mean1)
        if sigma and rng is not None:
            b2 = perturb(b2, sigma, rng)
        cam2 = CameraObservations(imu=preintegrate(drones, t_a, t2), bearings=b2,
                                  sigma_rad=np.full(len(t2), max(sigma, 1e-3)),
                                  camera_centre=c2, target_tags=tags1)
        if cam2_offset == 0.0:
            pairs = np.stack([np.arange(len(t2)), np.arange(len(t2))], axis=1)
    t_ref = np.array([duration])
    window = CoopWindow(window_id=window_id, observer="a", target="b", t_start_ns=int(t_a * 1e9),
                        t_ref_ns=int((t_a + duration) * 1e9), gravity=9.81, cam1=cam1, cam2=cam2,
                        sync_pairs=pairs, reference=preintegrate(drones, t_a, t_ref))
    tr = np.array([t_a + duration])
    r1 = d1.rotation(tr)[0]
    truth = (r1.T @ (d2.position(tr)[0] - d1.position(tr)[0]),
             r1.T @ (d2.velocity(tr)[0] - d1.velocity(tr)[0]), r1.T @ d2.rotation(tr)[0])
    return window, truth


def perturb(b: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    out = b + rng.normal(0, sigma, b.shape)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def pair(rng: np.random.Generator, flip_deg: float | None = None) -> tuple[Drone, Drone]:
    d1 = random_drone(rng, np.zeros(3))
    if flip_deg is None:
        d2 = random_drone(rng, rng.uniform(2.0, 4.0, 3) * rng.choice([-1, 1], 3))
    else:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        r_fix = so3_exp(np.radians(flip_deg) * axis)
        # same attitude motion as drone 1, composed with a near-180-degree offset
        d2 = random_drone(rng, rng.uniform(2.0, 4.0, 3), r_fix=r_fix, rv0=d1.rv0)
        d2.rv_amp, d2.rv_freq = d1.rv_amp, d1.rv_freq
    return d1, d2


def relative_errors(solution, truth) -> tuple[float, float, float]:
    p, v, r = truth
    return (float(np.linalg.norm(solution.position - p) / np.linalg.norm(p)),
            float(np.linalg.norm(solution.velocity - v) / np.linalg.norm(v)),
            float(np.linalg.norm(solution.rotation - r)))


@pytest.mark.parametrize("two_cameras", [False, True])
@pytest.mark.parametrize("lever_arms", [False, True])
def test_noise_free_exact(two_cameras: bool, lever_arms: bool) -> None:
    rng = np.random.default_rng(10 + 2 * two_cameras + lever_arms)
    for trial in range(5):
        window, truth = make_window(pair(rng), two_cameras=two_cameras, lever_arms=lever_arms,
                                    window_id=trial)
        sol = solve_analytic(window)
        assert sol.status == "ok", sol.status
        errors = relative_errors(sol, truth)
        assert max(errors) < 1e-8, errors
        assert sol.residual_rms_rad < 1e-9
        assert sol.extra["candidate_count"] >= 1
        # the analytic stage itself (before refinement) is exact without lever arms
        if not lever_arms:
            un = sol.extra["unrefined"]
            assert np.linalg.norm(un["rotation"] - truth[2]) < 1e-7
            assert np.linalg.norm(un["position"] - truth[0]) < 1e-7 * np.linalg.norm(truth[0])


@pytest.mark.parametrize("two_cameras", [False, True])
def test_relative_rotation_near_180_degrees(two_cameras: bool) -> None:
    rng = np.random.default_rng(99)
    for flip in (179.0, 179.99, 180.0):
        drones = pair(rng, flip_deg=flip)
        window, truth = make_window(drones, two_cameras=two_cameras)
        angle = rotation_error_deg(np.eye(3), truth[2])
        sol = solve_analytic(window)
        assert sol.status == "ok", sol.status
        assert max(relative_errors(sol, truth)) < 1e-8
        assert angle > 170.0  # the test really is near 180 deg at t_ref


def test_unsynchronized_second_camera_used_in_refinement() -> None:
    """Camera 2 delayed 15 ms: no sync pairs, its bearings still enter the refinement at their times."""
    rng = np.random.default_rng(4)
    window, truth = make_window(pair(rng), cam2_offset=0.015)
    assert len(window.sync_pairs) == 0
    sol = solve_analytic(window)
    assert sol.status == "ok"
    assert max(relative_errors(sol, truth)) < 1e-8
    assert sol.extra["sync_pairs_used"] == 0


def test_noisy_windows_accurate_and_better_than_unrefined_linear() -> None:
    """0.2 deg bearing noise, 3 s, two cameras: small errors and a meaningful covariance."""
    rng = np.random.default_rng(21)
    rot_err, scale_err, z2 = [], [], []
    for trial in range(20):
        window, truth = make_window(pair(rng), sigma=np.radians(0.2), rng=rng, window_id=trial)
        sol = solve_analytic(window)
        assert sol.status == "ok"
        rot_err.append(float(rotation_error_deg(sol.rotation, truth[2])))
        scale_err.append(abs(np.linalg.norm(sol.position) / np.linalg.norm(truth[0]) - 1))
        assert sol.covariance is not None and np.all(np.linalg.eigvalsh(sol.covariance) > 0)
        d = sol.position - truth[0]
        z2.append(float(d @ np.linalg.solve(sol.covariance[:3, :3], d)))
        assert 0.5 * np.radians(0.2) < sol.residual_rms_rad < 2.0 * np.radians(0.2)
    assert np.median(rot_err) < 0.1
    assert np.median(scale_err) < 0.01
    # the position error is consistent with its covariance (chi-square, 3 dof: mean 3)
    assert 1.0 < np.mean(z2) < 9.0


def test_batch_matches_single_and_mixed_sizes() -> None:
    rng = np.random.default_rng(8)
    w1, t1 = make_window(pair(rng), two_cameras=True)
    w2, t2 = make_window(pair(rng), two_cameras=False, duration=2.0)
    w3, t3 = make_window(pair(rng), two_cameras=True, rate=20.0, lever_arms=True)
    batch = solve_analytic_batch([w1, w2, w3])
    for sol, truth, w in zip(batch, [t1, t2, t3], [w1, w2, w3], strict=True):
        assert sol.status == "ok"
        assert max(relative_errors(sol, truth)) < 1e-8
        single = solve_analytic(w)
        assert np.allclose(single.position, sol.position, rtol=1e-9, atol=1e-12)
    assert solve_analytic_batch([]) == []


def test_too_few_bearings_is_a_status_not_an_answer() -> None:
    rng = np.random.default_rng(2)
    window, _ = make_window(pair(rng), two_cameras=False, duration=0.1)  # 4 bearings
    sol = solve_analytic(window)
    assert sol.status == "too_few_bearings: 4 (need 5)"
    assert sol.position is None and sol.rotation is None
    window, _ = make_window(pair(rng), two_cameras=True, duration=1.0)
    imu = window.cam1.imu
    keep = slice(0, 2)
    short = Preintegrated(imu.times[keep], imu.rot_1[keep], imu.vel_1[keep], imu.beta_1[keep],
                          imu.rot_2[keep], imu.vel_2[keep], imu.beta_2[keep])
    cam1 = dataclasses.replace(window.cam1, imu=short, bearings=window.cam1.bearings[keep],
                               sigma_rad=window.cam1.sigma_rad[keep])
    window = dataclasses.replace(window, cam1=cam1, sync_pairs=window.sync_pairs[keep])  # 2 + 31 bearings
    sol = solve_analytic(window)
    assert sol.status.startswith("too_few_bearings: 2 from camera 1 (need 3)"), sol.status


def test_no_relative_acceleration_is_flagged() -> None:
    """Both drones in uniform straight motion: the scale is not observable (Property 1)."""
    rng = np.random.default_rng(3)
    d1 = random_drone(rng, np.zeros(3))
    d2 = random_drone(rng, np.array([3.0, 1.0, 0.5]))
    for d in (d1, d2):
        d.amp = d.amp * 1e-9  # positions nearly constant: no acceleration at all
        d.rv_amp = np.zeros(3)
    window, _ = make_window((d1, d2), two_cameras=True)
    sol = solve_analytic(window)
    # both drones still: the rays are collinear too, which is checked first (it depends on the data only; the
    # Property 1 signals depend on R_A about that line, which the bearings then leave arbitrary)
    assert sol.status.startswith(("no_relative_acceleration: ", "collinear_bearings: ")), sol.status
    assert sol.rotation is not None
    if sol.status.startswith("no_relative_acceleration"):
        assert sol.status.endswith("(Property 1)") and sol.position is None


def test_uniform_relative_motion_is_flagged() -> None:
    """Drone 2 drifts past drone 1 in (nearly) uniform straight motion, no attitude change: the bearings sweep
    about 20 deg (not collinear, R_A observable), but the relative acceleration is ~1e-7 m/s^2: Property 1."""
    rng = np.random.default_rng(31)
    d1 = random_drone(rng, np.zeros(3))
    d2 = random_drone(rng, np.array([3.0, 1.0, 0.5]))
    for d in (d1, d2):
        d.rv_amp = np.zeros(3)
        d.amp, d.freq, d.phase = np.zeros(3), np.ones(3), np.zeros(3)
    d2.amp, d2.freq = np.array([300.0, 200.0, 100.0]), np.full(3, 1e-3)  # p = centre + amp sin(f t): v ~ 0.3 m/s
    window, _ = make_window((d1, d2), two_cameras=True, sigma=1e-3, rng=rng)
    sol = solve_analytic(window)
    # (the bearing-based scale SNR or the IMU-only signal, whichever is below its limit)
    assert sol.status.startswith("no_relative_acceleration: ") and sol.status.endswith("(Property 1)"), sol.status
    assert sol.position is None and sol.rotation is not None
    assert sol.extra["collinear_snr"] > 100


def test_collinear_bearings_are_degenerate() -> None:
    """One camera, every bearing along one line through B1 and no attitude change: rank deficient."""
    rng = np.random.default_rng(6)
    d1 = random_drone(rng, np.zeros(3))
    d2 = random_drone(rng, np.array([3.0, 0.0, 0.0]))
    d1.rv_amp = d2.rv_amp = np.zeros(3)
    d1.amp = np.array([0.0, 0.0, 0.0])
    d2.amp = np.array([1.0, 0.0, 0.0])  # drone 2 moves along the line of sight only
    d2.freq = np.array([1.3, 1.0, 1.0])
    d2.phase = np.array([0.4, 0.0, 0.0])
    window, _ = make_window((d1, d2), two_cameras=False)
    sol = solve_analytic(window)
    assert sol.status != "ok", sol.status
    assert sol.status.startswith("collinear_bearings: angular spread"), sol.status


def test_cayley_rotation_is_a_rotation_matching_the_quaternion() -> None:
    from vifuse_cli.geometry import quat_to_matrix

    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 3)) * 2
    r = cayley_rotation(q)
    assert np.allclose(r @ np.swapaxes(r, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)
    quat = np.concatenate([q, np.ones((50, 1))], axis=1)  # xyzw, scalar part 1
    assert np.allclose(r, quat_to_matrix(quat), atol=1e-12)


@pytest.mark.parametrize("at", ["end", "start"])
@pytest.mark.parametrize("two_cameras", [False, True])
@pytest.mark.parametrize("lever_arms", [False, True])
def test_noise_free_exact_on_shared_simulator(at: str, two_cameras: bool, lever_arms: bool) -> None:
    """The lead's kinematic truth (simulate/trajectory.py + windows.py): exact to 1e-8 as well."""
    from vifuse_cli.simulate.trajectory import random_flight
    from vifuse_cli.simulate.windows import coop_truth, exact_coop_window

    flight = random_flight(np.random.default_rng(11))
    lever = dict(camera_centre_1=[0.06, 0.01, 0.03], camera_centre_2=[0.05, -0.02, 0.02],
                 tags_1=[[0.0, 0.1, 0.03], [0.0, -0.1, 0.03]], tags_2=[[0.1, 0.0, 0.02], [-0.1, 0.0, 0.02]])
    obs, tgt = "drone0", "drone1"
    for t0 in (5.0, 9.0):
        window = exact_coop_window(flight, obs, tgt, t0, 3.0, rate_2=30.0 if two_cameras else None, at=at,
                                   **(lever if lever_arms else {}))
        truth = coop_truth(flight, obs, tgt, t0 + (3.0 if at == "end" else 0.0))
        sol = solve_analytic(window)
        assert sol.status == "ok", sol.status
        assert max(relative_errors(sol, truth)) < 1e-8
        assert sol.residual_rms_rad < 1e-8
        assert np.allclose(sol.extra["rot_a"] @ sol.extra["rot_a"].T, np.eye(3), atol=1e-12)


def test_gross_outliers_give_an_inconsistent_status() -> None:
    """A third of the camera-1 bearings replaced by random directions: no confident answer."""
    rng = np.random.default_rng(12)
    window, _ = make_window(pair(rng), sigma=np.radians(0.1), rng=rng)
    bad = rng.random(len(window.cam1)) < 0.33
    b = window.cam1.bearings.copy()
    b[bad] = perturb(rng.normal(size=(int(bad.sum()), 3)), 0.0, rng)
    window = dataclasses.replace(window, cam1=dataclasses.replace(window.cam1, bearings=b))
    sol = solve_analytic(window)
    assert sol.status.startswith("inconsistent: angular residual RMS"), sol.status
    assert sol.extra["restarts"] > 0


def test_vectorized_scale_signal_matches_coop_common() -> None:
    """The batched Property 1 check is coop_common.scale_signal, window by window."""
    from vifuse_cli.solvers import coop_analytic as ca
    from vifuse_cli.solvers.coop_common import collinearity_signal, scale_signal

    rng = np.random.default_rng(30)
    windows = [make_window(pair(rng), two_cameras=bool(k % 2), lever_arms=bool(k % 3 == 0), sigma=1e-3,
                           rng=rng, duration=2.0 + 0.3 * k)[0] for k in range(5)]
    bt = ca._stack(windows)
    xi, eta = rng.normal(size=(5, 3)) * 2, rng.normal(size=(5, 3))
    rot = so3_exp(rng.normal(size=(5, 3)))
    snr, signal, _, _ = ca._scale_signals(bt, xi, eta, rot)
    for k, w in enumerate(windows):
        ref_snr, ref_signal = scale_signal(w, xi[k], eta[k], rot[k])
        assert np.isclose(snr[k], ref_snr, rtol=1e-10) and np.isclose(signal[k], ref_signal, rtol=1e-10)
    rows1, _, mu, _ = ca._linear_rows(bt)
    col_snr, col_spread = ca._collinearity(mu, bt.ok1, bt.sig1)
    for k, w in enumerate(windows):
        ref_snr, ref_spread = collinearity_signal(mu[k][bt.ok1[k]], float(np.median(w.cam1.sigma_rad)))
        assert np.isclose(col_snr[k], ref_snr, rtol=1e-8) and np.isclose(col_spread[k], ref_spread, rtol=1e-8)
    values = rng.normal(size=(4, 7))
    mask = rng.random((4, 7)) < 0.6
    mask[0] = False
    mask[1] = True
    median = ca._masked_median(values, mask)
    assert np.isnan(median[0])
    for k in range(1, 4):
        if mask[k].any():
            assert np.isclose(median[k], np.median(values[k][mask[k]]))


# ---- the fast internals against independent computations ------------------------------------------------


def _body_frame_residuals(window: CoopWindow, xi: np.ndarray, eta: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Whitened chordal residuals ``(d / |d| - b) / sigma`` of every bearing in its body frame, straight from
    the module docstring's model (camera 1: d = C1^T (xi + eta t + R w2 - w1), camera 2:
    d = -C2^T (R^T (xi + eta t - w1) + w2), lever arms in w1 / w2)."""
    out = []
    for k, cam in enumerate((window.cam1, window.cam2)):
        if cam is None:
            continue
        imu = cam.imu
        tags = np.mean(cam.target_tags, axis=0) if len(cam.target_tags) else np.zeros(3)
        centre = np.asarray(cam.camera_centre, float)
        if k == 0:
            w1 = imu.beta_1 + imu.rot_1 @ centre
            w2 = imu.beta_2 + imu.rot_2 @ tags
            d = np.einsum("nji,nj->ni", imu.rot_1, xi + np.outer(imu.times, eta) + w2 @ rot.T - w1)
        else:
            w1 = imu.beta_1 + imu.rot_1 @ tags
            w2 = imu.beta_2 + imu.rot_2 @ centre
            a = (xi + np.outer(imu.times, eta) - w1) @ rot + w2
            d = -np.einsum("nji,nj->ni", imu.rot_2, a)
        u = d / np.linalg.norm(d, axis=1, keepdims=True)
        out.append(((u - cam.bearings) / np.asarray(cam.sigma_rad)[:, None]).ravel())
    return np.concatenate(out)


@pytest.mark.parametrize("two", [True, False])
def test_gauss_newton_terms_match_finite_differences(two: bool) -> None:
    """_normal_equations (residuals in the window-start frames, J^T J as one Gram product) against the
    residuals in the body frames and their central-difference Jacobian over (xi, eta, delta),
    R <- R exp([delta]x): cost, J^T J and J^T r, with lever arms, away from the solution."""
    from vifuse_cli.solvers import coop_analytic as ca

    rng = np.random.default_rng(12)
    window, _ = make_window(pair(rng), two_cameras=two, lever_arms=True, sigma=1e-3, rng=rng)
    sol = solve_analytic(window)
    xi = sol.extra["xi_a"] + rng.normal(0, 0.05, 3)
    eta = sol.extra["eta_a"] + rng.normal(0, 0.05, 3)
    rot = sol.extra["rot_a"] @ so3_exp(rng.normal(0, 0.02, 3))
    res = _body_frame_residuals(window, xi, eta, rot)
    jac = np.empty((res.size, 9))
    h = 1e-6
    for i in range(9):
        step = np.zeros(9)
        step[i] = h
        plus = _body_frame_residuals(window, xi + step[:3], eta + step[3:6], rot @ so3_exp(step[6:]))
        minus = _body_frame_residuals(window, xi - step[:3], eta - step[3:6], rot @ so3_exp(-step[6:]))
        jac[:, i] = (plus - minus) / (2 * h)
    cost, hess, grad = ca._normal_equations(ca._observations(ca._stack([window])), xi[None], eta[None], rot[None])
    assert cost[0] == pytest.approx(float(res @ res), rel=1e-10)
    np.testing.assert_allclose(hess[0], jac.T @ jac, rtol=1e-6, atol=1e-6 * np.abs(jac.T @ jac).max())
    np.testing.assert_allclose(grad[0], jac.T @ res, rtol=1e-6, atol=1e-6 * np.abs(jac.T @ res).max())
    assert np.linalg.eigvalsh(hess[0]).min() >= -1e-12 * np.abs(hess[0]).max()


def test_uniform_stacking_equals_the_padded_loop() -> None:
    """Windows of equal sizes are stacked field by field; the result is the window-by-window padded one."""
    from vifuse_cli.solvers import coop_analytic as ca

    rng = np.random.default_rng(13)
    for two, lever in ((True, True), (False, True), (True, False)):
        windows = [make_window(pair(rng), two_cameras=two, lever_arms=lever, sigma=1e-3, rng=rng)[0] for _ in range(3)]
        fast, slow = ca._stack_uniform(windows), ca._stack_padded(windows)
        assert fast is not None
        for name in slow.__dataclass_fields__:
            a, b = getattr(fast, name), getattr(slow, name)
            if isinstance(b, np.ndarray):
                assert a.shape == b.shape and a.dtype == b.dtype, name
                np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-15, err_msg=name)
            else:
                assert a == b, name
    uneven = [make_window(pair(rng), duration=d)[0] for d in (2.0, 3.0)]
    assert ca._stack_uniform(uneven) is None


def test_states_at_reference_match_the_single_window_function() -> None:
    from vifuse_cli.solvers import coop_analytic as ca
    from vifuse_cli.solvers.problem import coop_state_at_reference

    rng = np.random.default_rng(14)
    windows = [make_window(pair(rng), lever_arms=True)[0] for _ in range(3)]
    xi, eta = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    rot = so3_exp(rng.normal(size=(3, 3)))
    p, v, r = ca._states_at_reference(ca._reference_arrays(windows), xi, eta, rot)
    for k, w in enumerate(windows):
        for got, want in zip((p[k], v[k], r[k]), coop_state_at_reference(w.reference, xi[k], eta[k], rot[k]),
                             strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)


# ---- the fast path against the previous implementation ---------------------------------------------------

#: P (3), V (3), R (9, row-major) at t_ref that solve_analytic returned before its speed work (git efd6227: one
#: numpy.linalg call per stage, no LAPACK shortcuts) on the windows of test_same_solution_as_the_previous_implementation
PREVIOUS_SOLUTIONS = np.array([
    [-1.7520165344297978, -2.774245440794181, -3.7891624562765602, -0.3440511599221763, -2.0046091891919176, -0.6363930360760852,
     0.8656772230259127, -0.2981067295816302, 0.40216330428358193, 0.30343857741941216, 0.9514263844951387,
     0.05208516698823158, -0.39815571736172056, 0.07694291822288755, 0.9140852323867399],
    [5.978167412437187, 0.9341868304763656, 2.57840971366335, -0.46039159488902165, 2.6069402389782255, 2.384931991676364,
     -0.009479941750110542, 0.996611681398579, -0.08170243083477599, -0.46489796240127057, -0.07673143440148968,
     -0.8820329764412635, -0.885313512412163, 0.029621672379978103, 0.46405014951603313],
    [0.9340564391006508, 4.754732206797117, -0.8275265844019506, 0.6688307869511994, -1.9595115909251064, -0.9008352475038217,
     0.5020058116533384, -0.6148732918450569, 0.6082113119976447, 0.5539809284491052, 0.7686476075152593,
     0.31982180409680566, -0.6641500553195346, 0.17638506296365153, 0.7264936431809769],
    [-0.6173928587290944, -1.143552055728442, 4.687365652124788, 1.228057758476692, 0.05799607119815442, 0.8474780902971404,
     0.9248347670189543, 0.18954271580008492, 0.3297790360227967, 0.34245185029994096, -0.037564359072734,
     -0.9387841334159853, -0.1655517560738745, 0.9811536463850007, -0.0996500790078633],
    [3.8938339013210106, 1.2112092298846115, 1.792973041138644, 0.6307298678536704, 0.34023869940233326, -0.6189472543378834,
     0.3795082588209596, 0.9235097232076338, -0.05570702493977748, -0.44159570180267727, 0.2337221979320557,
     0.8662373637422994, 0.8129985963309431, -0.30414425086587804, 0.4965174287264739],
    [2.6675006283446234, -7.970565130606409, -1.6974227599058311, 3.242463188151917, 2.1601278591331825, 2.201238766283187,
     0.18817990441050186, -0.9213351829648729, -0.34019083498404035, 0.9640042034361571, 0.10702406669812846,
     0.2433962713453408, -0.1878409415795034, -0.37374768197070973, 0.9083107677926355],
    [-2.506418057387381, -2.6468824492732383, -2.904793502615216, 1.8488661963446775, 0.07258248275204005, 1.198810408651228,
     0.18469752371010487, 0.32507908815201036, 0.9274752887175017, 0.13832451754372815, 0.9257189973012666,
     -0.352009468454801, -0.9730124113194292, 0.19330784899169046, 0.12601159842076337],
    [-2.332502477605858, 3.6295173350723795, -0.9334913229089734, 1.281181134382536, -0.8801201962079405, -0.7512007246111383,
     0.3069754277984978, -0.7303819454103854, 0.6101707142648445, 0.5108018311237507, 0.6673999773733944,
     0.5419029059920395, -0.8030240195962719, 0.1453254417524142, 0.5779558287022578],
])


def test_same_solution_as_the_previous_implementation() -> None:
    """Eight noisy two-camera windows (0.05-0.15 deg, half with lever arms): the refined P, V, R agree with the
    previous implementation's to 1e-8 relative (measured: 2.5e-9 at most over 60 windows, the Levenberg-Marquardt
    stopping tolerance; both stop at slightly different points of the same minimum), each window alone and batched."""
    rng = np.random.default_rng(2026)
    windows = []
    for k in range(8):
        window, _ = make_window(pair(rng), two_cameras=True, lever_arms=bool(k % 2),
                                sigma=np.radians(0.05 + 0.05 * (k % 3)), rng=rng, window_id=k)
        windows.append(window)
    for sols in ([solve_analytic(w) for w in windows], solve_analytic_batch(windows)):
        for sol, previous in zip(sols, PREVIOUS_SOLUTIONS, strict=True):
            assert sol.status == "ok", sol.status
            got = np.concatenate([sol.position, sol.velocity, sol.rotation.ravel()])
            scale = np.concatenate([np.full(3, np.linalg.norm(previous[:3])), np.full(3, np.linalg.norm(previous[3:6])),
                                    np.ones(9)])
            np.testing.assert_allclose(got, previous, rtol=0, atol=1e-8 * scale.max())
            assert np.max(np.abs(got - previous) / scale) < 1e-8
