"""Ground truth from mocap: body poses, interpolation, smoothing differentiator, gaps."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.evaluate.synthetic import synthetic_mocap
from vifuse_cli.evaluate.truth import (
    TruthConfig,
    body_poses,
    coop_truth,
    local_polynomial,
    make_track,
    single_truth,
    slerp,
    symmetric_window,
    truth_at,
)
from vifuse_cli.geometry import (
    invert_transform,
    matrix_to_quat,
    roll_pitch_from_gravity,
    rotation_error_deg,
    so3_exp,
    transform,
)
from vifuse_cli.simulate.trajectory import random_flight

T_B_M = transform(so3_exp([0.3, -0.5, 0.9]), [0.06, -0.04, 0.09])


def _tracks(mocap, t_b_m=T_B_M):
    out = {}
    for agent, rows in mocap.groupby("agent"):
        out[agent] = make_track(agent, rows["t_ns"], rows[["px", "py", "pz"]], rows[["qx", "qy", "qz", "qw"]], t_b_m)
    return out


def _exact(flight, t):
    st = flight.state(t)
    a, b = (st[n] for n in flight.names[:2])
    p = np.einsum("nji,nj->ni", a.rotation, b.position - a.position)
    v = np.einsum("nji,nj->ni", a.rotation, b.velocity - a.velocity)
    r = np.swapaxes(a.rotation, 1, 2) @ b.rotation
    return st, p, v, r


@pytest.fixture(scope="module")
def flight():
    return random_flight(np.random.default_rng(7), duration=10.0)


def test_body_poses_match_homogeneous_composition():
    rng = np.random.default_rng(1)
    r_w_m = so3_exp(rng.normal(size=(5, 3)))
    p_w_m = rng.normal(size=(5, 3))
    p, r = body_poses(p_w_m, matrix_to_quat(r_w_m), T_B_M)
    expected = transform(r_w_m, p_w_m) @ invert_transform(T_B_M)  # T_W_B = T_W_M inv(T_B_M)
    assert np.allclose(r, expected[:, :3, :3], atol=1e-12)
    assert np.allclose(p, expected[:, :3, 3], atol=1e-12)


def test_slerp_endpoints_and_midpoint():
    r0 = so3_exp([0.1, 0.2, 0.3])
    r1 = r0 @ so3_exp([0.0, 0.0, 1.0])
    out = slerp(np.stack([r0, r0, r0]), np.stack([r1, r1, r1]), np.array([0.0, 0.5, 1.0]))
    assert np.allclose(out[0], r0, atol=1e-12)
    assert np.allclose(out[1], r0 @ so3_exp([0.0, 0.0, 0.5]), atol=1e-12)
    assert np.allclose(out[2], r1, atol=1e-12)


def test_local_polynomial_is_exact_on_quadratics():
    t = np.sort(np.random.default_rng(2).uniform(0, 1, 200))
    y = np.stack([3 + 2 * t - 5 * t**2, -1 + 0.5 * t + t**2], axis=1)
    c, n = local_polynomial(t, y, 0.4, 0.05, 2)
    assert n >= 4
    assert np.allclose(c[0], [3 + 0.8 - 0.8, -1 + 0.2 + 0.16], atol=1e-10)
    assert np.allclose(c[1] / 0.05, [2 - 10 * 0.4, 0.5 + 0.8], atol=1e-9)
    assert np.allclose(2 * c[2] / 0.05**2, [-10, 2], atol=1e-7)
    assert local_polynomial(t[:3], y[:3], 0.0, 0.05, 2)[0] is None
    c4, _ = local_polynomial(t, y, 0.4, 0.05, 4)  # higher degree: still exact on a quadratic
    assert np.allclose(c4[0], c[0], atol=1e-10) and np.allclose(c4[1], c[1], atol=1e-9)


@pytest.mark.parametrize("rotation", ["slerp", "smoothed", "adaptive"])
def test_noise_free_truth_matches_simulator(flight, rotation):
    mocap = synthetic_mocap(flight, T_B_M, rate_hz=120.0)
    tracks = _tracks(mocap)
    tq = np.random.default_rng(3).uniform(4.0, 9.5, 150)
    # "smoothed": a fixed window short enough not to reach across the end of the take-off (C3 only)
    cfg = (TruthConfig(rotation=rotation, rotation_half_width=0.3, rotation_degree=4) if rotation == "smoothed"
           else TruthConfig(rotation=rotation))
    a, b = (truth_at(tracks[n], tq, cfg) for n in flight.names)
    assert a.valid.all() and b.valid.all()
    p, v, r, acc = coop_truth(a, b)
    st, p_x, v_x, r_x = _exact(flight, tq)
    # interpolation/smoothing bias alone, far below the noisy-case bounds
    assert np.linalg.norm(p - p_x, axis=1).max() < 2e-4
    assert np.linalg.norm(v - v_x, axis=1).max() < 3e-3
    assert rotation_error_deg(r, r_x).max() < 0.005
    a_x = np.einsum("nji,nj->ni", st[flight.names[0]].rotation,
                    st[flight.names[1]].acceleration - st[flight.names[0]].acceleration)
    assert np.linalg.norm(acc - a_x, axis=1).max() < 0.05


def test_noisy_mocap_truth_within_1mm_005deg_1cms(flight):
    """Issue 8: 120 Hz mocap with sub-mm noise and a non-identity T_B_M gives the exact truth within
    1 mm, 0.05 deg and 1 cm/s (max over 200 reference times)."""
    rng = np.random.default_rng(11)
    mocap = synthetic_mocap(flight, T_B_M, rate_hz=120.0, sigma_position=1e-4,
                            sigma_rotation_rad=np.radians(0.005), rng=rng)
    tracks = _tracks(mocap)
    tq = rng.uniform(4.0, 9.5, 200)
    a, b = (truth_at(tracks[n], tq) for n in flight.names)
    p, v, r, _ = coop_truth(a, b)
    _, p_x, v_x, r_x = _exact(flight, tq)
    assert np.linalg.norm(p - p_x, axis=1).max() < 1e-3
    assert np.linalg.norm(v - v_x, axis=1).max() < 1e-2
    assert rotation_error_deg(r, r_x).max() < 0.05
    # the same noise through raw finite differences would miss the velocity bound by far
    tr = tracks[flight.names[0]]
    fd = np.diff(tr.position, axis=0) / np.diff(tr.times)[:, None]
    mid = 0.5 * (tr.times[1:] + tr.times[:-1])
    sel = (mid > 4) & (mid < 9.5)
    fd_err = np.linalg.norm(fd[sel] - flight.state(mid[sel])[flight.names[0]].velocity, axis=1)
    assert fd_err.max() > 2e-2


def _default_noise_truth(flight, config=TruthConfig(), seed=5):
    from vifuse_cli.simulate.sensors import MOCAP_POSITION_SIGMA, MOCAP_ROTATION_SIGMA

    rng = np.random.default_rng(seed)
    mocap = synthetic_mocap(flight, T_B_M, rate_hz=120.0, sigma_position=MOCAP_POSITION_SIGMA,
                            sigma_rotation_rad=MOCAP_ROTATION_SIGMA, rng=rng)
    tracks = _tracks(mocap)
    tq = rng.uniform(4.0, 9.5, 200)
    a, b = (truth_at(tracks[n], tq, config) for n in flight.names)
    p, v, r, _ = coop_truth(a, b)
    st, p_x, v_x, r_x = _exact(flight, tq)
    errors = (np.linalg.norm(p - p_x, axis=1), np.linalg.norm(v - v_x, axis=1), rotation_error_deg(r, r_x))
    return errors, a, st[flight.names[0]], p_x


def test_default_mocap_noise_truth(flight):
    """Issue 8 at the simulator's default mocap noise (120 Hz, 0.3 mm and 1e-3 rad per axis per sample;
    vifuse_cli/simulate/sensors.py), |P| = 3-6 m, 200 reference times.

    Met: V within 1 cm/s everywhere, P within 1 mm and R within 0.05 deg in the median (R also at p90).
    Not met, and not reachable: P within 1 mm everywhere. The error of P is |P| times the orientation
    error of R_W_B1, whose floor is the averaging limit sigma ||w|| of the fit window (checked below: the
    errors are that noise, not a bias); see the truth module docstring for the numbers."""
    (p_err, v_err, r_err), b1, b1_exact, p_x = _default_noise_truth(flight)
    assert v_err.max() < 1e-2
    assert np.median(p_err) < 1e-3
    assert np.median(r_err) < 0.05 and np.percentile(r_err, 90) < 0.05
    assert p_err.max() < 4e-3 and r_err.max() < 0.08
    # at the averaging limit: the orientation error of B1 is the predicted sigma ||w|| per axis (RMS ratio ~ 1)
    e1 = np.radians(rotation_error_deg(b1.rotation, b1_exact.rotation))
    z = e1 / (np.sqrt(3) * b1.rotation_sigma)
    assert 0.8 < np.sqrt(np.mean(z * z)) < 1.25
    # and the P error is |P| times it (perpendicular part), plus sub-mm position noise
    arc = p_err / np.linalg.norm(p_x, axis=1)
    assert np.sqrt(np.mean(arc * arc)) < 1.3 * np.sqrt(np.mean((np.sqrt(2) * b1.rotation_sigma) ** 2)) + 1e-4
    # the smoothing is what makes this possible: plain SLERP of the noisy samples is 3-4x worse, the old
    # fixed +-300 ms degree-4 fit is 20-40 % worse
    (p_slerp, _, r_slerp), *_ = _default_noise_truth(flight, TruthConfig(rotation="slerp"))
    assert np.median(p_slerp) > 3 * np.median(p_err) and np.median(r_slerp) > 3 * np.median(r_err)
    fixed = TruthConfig(rotation="smoothed", rotation_half_width=0.3, rotation_degree=4)
    (p_fixed, _, r_fixed), *_ = _default_noise_truth(flight, fixed)
    assert np.median(p_fixed) > 1.15 * np.median(p_err) and np.median(r_fixed) > 1.15 * np.median(r_err)


def _spin(t):
    """A fast rotation: 10 rad/s about z, a 0.3 rad wobble at 2 Hz about x, a 0.2 rad nod at 0.7 Hz about y."""
    t = np.asarray(t, dtype=float)
    return (so3_exp(np.outer(10.0 * t, [0.0, 0.0, 1.0])) @ so3_exp(np.outer(0.3 * np.sin(4 * np.pi * t), [1.0, 0, 0]))
            @ so3_exp(np.outer(0.2 * np.cos(1.4 * np.pi * t), [0, 1.0, 0])))


def test_fast_rotation_is_not_biased():
    """Noise-free 120 Hz mocap of a 10 rad/s spin with a 2 Hz wobble: the adaptive smoother returns the
    exact rotation between the samples within 1e-4 deg (it picks short windows: nothing to average), where
    SLERP alone is off by 0.02 deg and a fixed +-300 ms fit by 0.2 deg. With the default noise the window
    stays short (the chart limit of 2 rad and the ICI rule) and the error is the predicted noise, not a bias."""
    from vifuse_cli.evaluate.truth import BodyTrack, rotation_noise

    t = np.arange(0.0, 6.0, 1 / 120)
    rot = _spin(t)
    rng = np.random.default_rng(0)
    tq = rng.uniform(1.0, 5.0, 300)
    exact = _spin(tq)
    clean = BodyTrack("spin", t, np.zeros((t.size, 3)), rot, rotation_noise(t, rot))
    assert clean.rotation_noise < 1e-6
    out = truth_at(clean, tq)
    assert rotation_error_deg(out.rotation, exact).max() < 1e-4
    assert rotation_error_deg(truth_at(clean, tq, TruthConfig(rotation="slerp")).rotation, exact).max() > 1e-2
    fixed = TruthConfig(rotation="smoothed", rotation_half_width=0.3, rotation_degree=4)
    assert rotation_error_deg(truth_at(clean, tq, fixed).rotation, exact).max() > 0.1
    noisy_rot = rot @ so3_exp(rng.normal(size=(t.size, 3)) * 1e-3)
    noisy = BodyTrack("spin", t, np.zeros((t.size, 3)), noisy_rot, rotation_noise(t, noisy_rot))
    assert noisy.rotation_noise == pytest.approx(1e-3, rel=0.1)
    out = truth_at(noisy, tq)
    z = np.radians(rotation_error_deg(out.rotation, exact)) / (np.sqrt(3) * out.rotation_sigma)
    assert np.sqrt(np.mean(z * z)) < 1.3
    assert np.all(out.rotation_window < 0.21)  # 2 rad of chart at ~10 rad/s


def test_rotation_noise_estimator():
    """Difference-based sigma: recovers white orientation noise on a moving track, ignores the motion."""
    from vifuse_cli.evaluate.truth import rotation_noise

    t = np.arange(0.0, 20.0, 1 / 120)
    rot = _spin(t * 0.2)
    rng = np.random.default_rng(3)
    for sigma in (3e-4, 2e-3):
        noisy = rot @ so3_exp(rng.normal(size=(t.size, 3)) * sigma)
        assert rotation_noise(t, noisy) == pytest.approx(sigma, rel=0.05)
    assert rotation_noise(t, rot) < 1e-7
    assert rotation_noise(t[:5], rot[:5]) == 0.0


def test_position_noise_estimator(flight):
    from vifuse_cli.evaluate.truth import position_noise

    # a MAD of overlapping 6th differences: about 4 % relative std with 1200 samples
    t = np.arange(0.0, 10.0, 1 / 120)
    p = flight.state(t)[flight.names[0]].position
    rng = np.random.default_rng(9)
    assert position_noise(t, p + rng.normal(size=p.shape) * 3e-4) == pytest.approx(3e-4, rel=0.12)
    assert position_noise(t, p) < 1e-8
    holes = np.ones(t.size, dtype=bool)
    holes[100:130] = False  # a gap: differences across it are not used
    assert position_noise(t[holes], p[holes] + rng.normal(size=p[holes].shape) * 1e-4) == pytest.approx(1e-4, rel=0.12)


def test_single_agent_truth(flight):
    mocap = synthetic_mocap(flight, T_B_M, rate_hz=200.0)
    tracks = _tracks(mocap)
    name = flight.names[0]
    tq = np.array([5.0, 6.25, 8.1])
    landmarks = np.array([[2.0, 1.0, 0.0], [-1.0, 3.0, 2.5]])
    tr = single_truth(truth_at(tracks[name], tq), 9.81, landmarks)
    st = flight.state(tq)[name]
    rt = np.swapaxes(st.rotation, 1, 2)
    assert np.allclose(tr.velocity, np.einsum("nij,nj->ni", rt, st.velocity), atol=3e-3)
    chi = np.einsum("nij,j->ni", rt, [0, 0, -9.81])
    assert np.allclose(tr.gravity, chi, atol=1e-3)
    roll, pitch = roll_pitch_from_gravity(chi)
    assert np.allclose(tr.roll, roll, atol=1e-4) and np.allclose(tr.pitch, pitch, atol=1e-4)
    feats = np.einsum("nij,nkj->nki", rt, landmarks[None] - st.position[:, None])
    assert np.allclose(tr.features, feats, atol=2e-4)


def test_gaps_range_and_missing_samples_give_reasons_not_values(flight):
    mocap = synthetic_mocap(flight, T_B_M, rate_hz=100.0, t_start=2.0, t_end=9.0)
    name = flight.names[0]
    rows = mocap[mocap["agent"] == name]
    t_s = rows["t_ns"].to_numpy() * 1e-9
    keep = ~((t_s > 5.0) & (t_s < 5.2))  # 200 ms occlusion
    rows = rows[keep].copy()
    rows.loc[rows.index[10], ["qx", "qy", "qz", "qw"]] = np.nan  # a dropped (NaN) sample is ignored
    tr = make_track(name, rows["t_ns"], rows[["px", "py", "pz"]], rows[["qx", "qy", "qz", "qw"]], T_B_M)
    assert len(tr) == keep.sum() - 1
    out = truth_at(tr, np.array([1.0, 5.1, 6.0, 9.5]))
    assert out.valid.tolist() == [False, False, True, False]
    assert "outside the mocap time range" in out.reasons[0]
    assert "mocap gap of 200 ms" in out.reasons[1] and name in out.reasons[1]
    assert np.isnan(out.position[1]).all() and np.isnan(out.rotation[1]).all() and np.isnan(out.velocity[1]).all()
    assert np.isfinite(out.position[2]).all()
    empty = make_track("ghost", [], np.zeros((0, 3)), np.zeros((0, 4)), np.eye(4))
    assert "no mocap samples for agent ghost" in truth_at(empty, np.array([3.0])).reasons[0]
    sparse = make_track("sparse", [0, 40_000_000, 80_000_000], np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (3, 1)),
                        np.eye(4))
    reason = truth_at(sparse, np.array([0.05])).reasons[0]
    assert "only 2 mocap samples" in reason


def test_fit_window_shrinks_symmetrically_at_the_end_of_the_data(flight):
    """t_ref 20 ms before the last mocap sample: the fit uses +-20 ms, not a one-sided 200 ms window; with
    noise its velocity (5 samples, predicted 1-sigma ~1.1 cm/s per axis at 0.1 mm) is not truth but a
    reason, while noise-free mocap keeps it (exact to the fit's bias)."""
    rng = np.random.default_rng(8)
    mocap = synthetic_mocap(flight, T_B_M, rate_hz=120.0, sigma_position=1e-4, rng=rng, t_end=8.0)
    tracks = _tracks(mocap)
    tr = tracks[flight.names[0]]
    tq = tr.times[-1] - np.array([0.02, 0.1, 0.5])
    out = truth_at(tr, tq)
    st = flight.state(tq)[flight.names[0]]
    v_err = np.linalg.norm(out.velocity - st.velocity, axis=1)
    assert out.valid.tolist() == [False, True, True] and v_err[1:].max() < 0.01
    assert "end of data near t_ref" in out.reasons[0] and "holds only 5 samples (-13 to +20 ms)" in out.reasons[0]
    assert "velocity truth 1-sigma 1.1 cm/s (max 0.5)" in out.reasons[0]
    clean = _tracks(synthetic_mocap(flight, T_B_M, rate_hz=120.0, t_end=8.0))[flight.names[0]]
    exact = truth_at(clean, tq)
    assert exact.valid.all()
    assert np.linalg.norm(exact.velocity - st.velocity, axis=1).max() < 0.01
    lo, hi = symmetric_window(tr.times, float(tq[0]), 0.2)
    assert tr.times[hi - 1] == tr.times[-1] and tr.times[lo] >= tq[0] - 0.02 - 1e-9
    assert tr.times[lo - 1] < tq[0] - 0.02


def test_mocap_quality_recovers_the_noise(flight):
    from vifuse_cli.evaluate.truth import mocap_quality

    mocap = synthetic_mocap(flight, T_B_M, rate_hz=120.0, sigma_position=3e-4, sigma_rotation_rad=1e-3,
                            rng=np.random.default_rng(4), t_start=3.0)
    tracks = _tracks(mocap)
    q = mocap_quality(tracks[flight.names[0]])
    assert q["rate_hz"] == pytest.approx(120.0, rel=1e-3) and q["gaps_over_max"] == 0
    assert q["position_noise_mm"] == pytest.approx(0.3, rel=0.1)
    assert q["rotation_noise_deg"] == pytest.approx(np.degrees(1e-3), rel=0.1)
    assert q["rotation_window_ms_median"] == pytest.approx(1500.0)  # smooth loops: the widest window


def test_adaptive_window_stays_short_at_a_manoeuvre():
    """A turn that starts abruptly (yaw rate 0 -> 1 rad/s at t = 3 s, a kink no polynomial follows):
    next to it the ICI rule keeps the window short and the error at the noise level, far from it the
    window is (mostly) the widest; a fixed +-0.75 s window is biased there."""
    from vifuse_cli.evaluate.truth import BodyTrack, rotation_noise

    def yaw(t):
        return so3_exp(np.outer(np.maximum(np.asarray(t) - 3.0, 0.0), [0.0, 0.0, 1.0]))

    t = np.arange(0.0, 8.0, 1 / 120)
    rng = np.random.default_rng(4)
    noisy = yaw(t) @ so3_exp(rng.normal(size=(t.size, 3)) * 1e-3)
    track = BodyTrack("turn", t, np.zeros((t.size, 3)), noisy, rotation_noise(t, noisy))
    near = 3.0 + rng.uniform(-0.05, 0.05, 40)
    far = rng.uniform(5.0, 7.0, 40)
    out_near, out_far = truth_at(track, near), truth_at(track, far)
    assert np.median(out_near.rotation_window) < 0.3
    # far from it the widest window, but for a few early stops (noise outliers: the source of the tails)
    assert np.mean(np.isclose(out_far.rotation_window, 0.75)) > 0.8
    err_near = rotation_error_deg(out_near.rotation, yaw(near))
    # next to the kink the ICI rule lets some bias through (it accepts up to its interval width): the
    # error is ~2x the noise prediction (median 0.06 deg here), still below plain SLERP's noise (0.08 deg)
    # and far below a fixed window's bias (+-0.3 s: 0.4 deg, +-0.75 s: 1.2 deg)
    z = np.radians(err_near) / (np.sqrt(3) * out_near.rotation_sigma)
    assert np.sqrt(np.mean(z * z)) < 3.0
    slerp_near = rotation_error_deg(truth_at(track, near, TruthConfig(rotation="slerp")).rotation, yaw(near))
    assert np.median(err_near) < np.median(slerp_near)
    for half_width, degree in ((0.3, 4), (0.75, 6)):
        fixed = truth_at(track, near, TruthConfig(rotation="smoothed", rotation_half_width=half_width,
                                                  rotation_degree=degree))
        assert np.median(rotation_error_deg(fixed.rotation, yaw(near))) > 5 * np.median(err_near)


# --- gyro-aided rotation ---------------------------------------------------------------------------------------


def _with_gyro(tracks, flight, rng, rate_hz=200.0, noise=True):
    """Attach the simulator's IMU gyro (EuRoC-like noise, drawn turn-on bias; vifuse_cli/simulate/imu_model.py)."""
    import dataclasses

    from vifuse_cli.io.rig import ImuNoise
    from vifuse_cli.simulate.imu_model import simulate_imu

    t = np.arange(0.0, flight.duration, 1.0 / rate_hz)
    states = flight.state(t)
    out = {}
    for name, track in tracks.items():
        gyro = simulate_imu(states[name], flight.gravity, ImuNoise() if noise else None, rng).gyro
        out[name] = dataclasses.replace(track, gyro_times=t, gyro_rates=gyro)
    return out


def test_integrate_gyro_follows_the_attitude(flight):
    """Noise-free 200 Hz gyro over 10 s of loops (up to 2 rad/s): R_G(t) = R(t0)^T R(t) within 0.005 deg,
    at the samples and between them."""
    from vifuse_cli.evaluate.truth import gyro_orientation_at, integrate_gyro

    t = np.arange(0.0, 10.0, 1 / 200)
    st = flight.state(t)[flight.names[0]]
    r_g = integrate_gyro(t, st.omega_b)
    r0t = np.swapaxes(st.rotation[:1], 1, 2)
    assert rotation_error_deg(r_g, r0t @ st.rotation).max() < 0.005
    tq = np.random.default_rng(1).uniform(0.1, 9.9, 100)
    exact = r0t @ flight.state(tq)[flight.names[0]].rotation
    assert rotation_error_deg(gyro_orientation_at(t, st.omega_b, r_g, tq), exact).max() < 0.005


@pytest.mark.parametrize("ratio", [4e-8, 4e-5])
def test_smoothing_spline_ml_recovers_the_smoothing(ratio):
    """A white-acceleration process in white noise (sigma 0.5): maximum likelihood finds the process /
    measurement noise ratio within a factor e and the noise variance within 5 %."""
    import math

    from vifuse_cli.evaluate.truth import smoothing_spline_ml

    rng = np.random.default_rng(0)
    n, sigma = 4000, 0.5
    chol = np.linalg.cholesky(ratio * sigma**2 * np.array([[1 / 3, 1 / 2], [1 / 2, 1.0]]))
    x = np.zeros((n, 2))
    for k in range(1, n):
        x[k] = [x[k - 1, 0] + x[k - 1, 1], x[k - 1, 1]] + chol @ rng.normal(size=2)
    y = x[:, :1] + rng.normal(size=(n, 1)) * sigma
    starts = np.zeros(n, dtype=bool)
    starts[0] = True
    lam, states, scale, _ = smoothing_spline_ml(np.arange(n, dtype=float), y, starts)
    assert abs(math.log(lam) - math.log(ratio)) < 1.0
    assert scale == pytest.approx(sigma**2, rel=0.05)
    assert np.sqrt(np.mean((states[:, 0, 0] - x[:, 0]) ** 2)) < 0.5 * sigma  # it smooths


def _criterion_errors(flight, gyro, seed=0):
    """Issue 8 setting: 120 Hz mocap at the simulator's default noise, the simulator's 200 Hz gyro, the
    test's T_B_M; 200 reference times in 4-9.5 s. Errors of P (m), R (deg), V (m/s), B1's truth and state."""
    from vifuse_cli.simulate.sensors import MOCAP_POSITION_SIGMA, MOCAP_ROTATION_SIGMA

    rng = np.random.default_rng(seed)
    mocap = synthetic_mocap(flight, T_B_M, rate_hz=120.0, sigma_position=MOCAP_POSITION_SIGMA,
                            sigma_rotation_rad=MOCAP_ROTATION_SIGMA, rng=rng)
    tracks = _with_gyro(_tracks(mocap), flight, rng)
    tq = rng.uniform(4.0, 9.5, 200)
    a, b = (truth_at(tracks[n], tq, TruthConfig(gyro_aided=gyro)) for n in flight.names)
    p, v, r, _ = coop_truth(a, b)
    st, p_x, v_x, r_x = _exact(flight, tq)
    errors = (np.linalg.norm(p - p_x, axis=1), rotation_error_deg(r, r_x), np.linalg.norm(v - v_x, axis=1))
    return errors, a, st[flight.names[0]]


@pytest.mark.parametrize("gyro", [True, pytest.param(False, marks=pytest.mark.xfail(
    strict=True, reason="mocap-only rotation: R max 0.071 deg here (the attitude's spectrum reaches 2-3 Hz, so "
                        "no smoother of the mocap alone averages below ~0.16 sigma per axis)"))])
def test_issue8_rotation_and_velocity_criteria_at_default_noise(flight, gyro):
    """Issue 8 at the simulator's default mocap noise (0.3 mm, 1 mrad per axis, 120 Hz) and gyro (EuRoC-like):
    R within 0.05 deg and V within 1 cm/s at every one of 200 reference times, |P| = 3-6 m; P within 1 mm
    in the median (its maximum: see the xfail test below). The gyro-aided orientation of B1 is at its
    predicted mocap-noise 1-sigma (RMS ratio ~ 1: the errors are noise, not a bias)."""
    (p_err, r_err, v_err), b1, b1_exact = _criterion_errors(flight, gyro)
    assert r_err.max() < 0.05
    assert v_err.max() < 1e-2
    assert np.median(p_err) < 1e-3
    e1 = np.radians(rotation_error_deg(b1.rotation, b1_exact.rotation))
    z = e1 / (np.sqrt(3) * b1.rotation_sigma)
    assert 0.7 < np.sqrt(np.mean(z * z)) < 1.5  # 1.25 here (gyro-aided), 1.05 (mocap-only); 0.9-1.25 over seeds


@pytest.mark.xfail(strict=True, reason="not reached: P max 1.7 mm at |P| = 3-6 m (gyro-aided; mocap-only 4.1 mm). "
                                       "The P error is |P| times B1's orientation error, whose floor with this "
                                       "gyro (angle random walk 1.7e-4 rad/sqrt(s)) and mocap is ~9e-5 rad per "
                                       "axis: a 1 mm maximum needs |P| < ~3 m")
def test_issue8_position_criterion_at_default_noise(flight):
    (p_err, _, _), _, _ = _criterion_errors(flight, gyro=True)
    assert p_err.max() < 1e-3


def test_gyro_aided_with_bias_gaps_and_partial_gyro(flight):
    """A 0.03 rad/s gyro bias (the real-IMU profile's largest) is absorbed by the mocap anchor; a 200 ms
    mocap occlusion still gives no_truth; queries outside the gyro's span fall back to the mocap-only
    smoother (finite values, the adaptive window)."""
    import dataclasses

    rng = np.random.default_rng(3)
    mocap = synthetic_mocap(flight, T_B_M, rate_hz=120.0, sigma_position=3e-4, sigma_rotation_rad=1e-3, rng=rng)
    t_s = mocap["t_ns"].to_numpy() * 1e-9
    mocap = mocap[~((t_s > 6.0) & (t_s < 6.2))]
    tracks = _with_gyro(_tracks(mocap), flight, rng, noise=False)
    name = flight.names[0]
    tr = tracks[name]
    biased = dataclasses.replace(tr, gyro_rates=tr.gyro_rates + np.array([0.03, -0.03, 0.03]))
    keep = biased.gyro_times < 8.0
    partial = dataclasses.replace(biased, gyro_times=biased.gyro_times[keep], gyro_rates=biased.gyro_rates[keep])
    tq = np.array([4.5, 5.5, 6.1, 7.0, 8.5, 9.0])
    out = truth_at(partial, tq, TruthConfig(gyro_aided=True))
    exact = flight.state(tq)[name].rotation
    assert out.valid.tolist() == [True, True, False, True, True, True]
    assert "mocap gap of" in out.reasons[2]
    err = rotation_error_deg(out.rotation[out.valid], exact[out.valid])
    assert err.max() < 0.05
    # gyro-aided where the gyro covers t_ref: a long effective window; mocap-only after 8 s: the ICI window
    assert np.all(out.rotation_window[[0, 1, 3]] > 0.75) and np.all(out.rotation_window[[4, 5]] <= 0.75)


def test_attach_gyro_puts_the_imu_on_the_mocap_clock(tmp_path, flight):
    """evaluate's stage reads OUT/imu.parquet and shifts each agent's gyro by the window stage's clock
    offset (manifest.json); an agent without IMU rows keeps the mocap-only rotation."""
    import json

    import pandas as pd

    from vifuse_cli.evaluate.stage import attach_gyro
    from vifuse_cli.io.store import write_table

    a, b = flight.names
    t_ns = np.arange(0, 2_000_000_000, 5_000_000, dtype=np.int64)
    rates = np.random.default_rng(0).normal(size=(t_ns.size, 3))
    write_table(pd.DataFrame({"agent": a, "t_ns": t_ns, "gx": rates[:, 0], "gy": rates[:, 1], "gz": rates[:, 2],
                              "ax": 0.0, "ay": 0.0, "az": 9.81, "log_t_ns": t_ns}), tmp_path, "imu")
    (tmp_path / "manifest.json").write_text(json.dumps(
        {"window": {"agents": {a: {"clock_offset": {"offset_s": 0.012, "offset_ns": 12_000_000}}}}}))
    tracks = _tracks(synthetic_mocap(flight, T_B_M, rate_hz=120.0, t_end=3.0))
    info = attach_gyro(tracks, tmp_path)
    assert np.allclose(tracks[a].gyro_times, (t_ns + 12_000_000) * 1e-9) and np.allclose(tracks[a].gyro_rates, rates)
    assert tracks[b].gyro_times is None and "mocap-only" in info[b] and "0.0120 s" in info[a]
    assert "mocap-only" in next(iter(attach_gyro(tracks, tmp_path / "missing").values()))
