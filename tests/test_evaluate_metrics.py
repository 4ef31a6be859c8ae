"""BENCHMARKS.md error definitions: one hand-computed case per metric, NaN in -> NaN out."""

from __future__ import annotations

import math

import numpy as np

from vifuse_cli.evaluate import metrics
from vifuse_cli.geometry import so3_exp


def rz(deg: float) -> np.ndarray:
    return so3_exp([0.0, 0.0, math.radians(deg)])


def test_scale_error_pct():
    # |P^| = 5, |P| = 4 -> 100 * 1 / 4 = 25 %
    assert metrics.scale_error_pct([3.0, 4.0, 0.0], [0.0, 0.0, 4.0]) == 25.0
    # direction does not matter, only the length
    assert metrics.scale_error_pct([[0.0, 2.0, 0.0]], [[2.0, 0.0, 0.0]])[0] == 0.0


def test_position_error_m_and_pct():
    # P^ - P = (0, 2, 2): 2 sqrt(2) m; |P| = 1 -> 282.84 %
    assert math.isclose(metrics.position_error_m([1.0, 2.0, 2.0], [1.0, 0.0, 0.0]), 2 * math.sqrt(2))
    assert math.isclose(metrics.position_error_pct([1.0, 2.0, 2.0], [1.0, 0.0, 0.0]), 200 * math.sqrt(2))


def test_speed_error_pct():
    # |V^ - V| = |(0, 1, 0)| = 1, |V| = 2 -> 50 %
    assert metrics.speed_error_pct([2.0, 1.0, 0.0], [2.0, 0.0, 0.0]) == 50.0
    assert metrics.velocity_error_mps([2.0, 1.0, 0.0], [2.0, 0.0, 0.0]) == 1.0


def test_rotation_error_deg():
    # R^ = Rz(10), R = Rz(-20): R^^T R = Rz(-30) -> 30 deg
    err = metrics.rotation_error(np.stack([rz(10), rz(0)]), np.stack([rz(-20), rz(0)]))
    assert np.allclose(err, [30.0, 0.0], atol=1e-9)
    assert np.isnan(metrics.rotation_error(np.full((3, 3), np.nan), np.eye(3)))


def test_roll_pitch_error_wraps():
    # 179 deg vs -179 deg is 2 deg apart, not 358
    assert math.isclose(float(metrics.angle_difference_deg(math.radians(179), math.radians(-179))), 2.0)
    assert math.isclose(float(metrics.angle_difference_deg(math.radians(3), math.radians(-2))), 5.0)


def test_gravity_direction_error_deg():
    g = 9.81
    est = [0.0, 0.0, -g]
    truth = [0.0, g * math.sin(math.radians(30)), -g * math.cos(math.radians(30))]
    assert math.isclose(float(metrics.direction_error_deg(est, truth)), 30.0, abs_tol=1e-9)
    # a wrong magnitude alone is no direction error
    assert math.isclose(float(metrics.direction_error_deg([0, 0, -2 * g], est)), 0.0, abs_tol=1e-12)


def test_distance_error_pct_per_feature():
    est = np.array([[1.1, 0.0, 0.0], [0.0, 0.0, 1.8]])
    truth = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    assert np.allclose(metrics.scale_error_pct(est, truth), [10.0, 10.0])


def test_nan_is_never_zero():
    nan3 = [np.nan] * 3
    assert np.isnan(metrics.scale_error_pct(nan3, [1.0, 0, 0]))
    assert np.isnan(metrics.speed_error_pct([1.0, 0, 0], nan3))
    assert np.isnan(metrics.speed_error_pct([1.0, 0, 0], [0.0, 0, 0]))  # |V| = 0: undefined, not infinite
    assert np.isnan(metrics.direction_error_deg(nan3, [0, 0, -1.0]))


def test_summary_stats():
    s = metrics.summary_stats([1.0, 2.0, 3.0, 4.0, np.nan])
    assert s["n"] == 4
    assert s["median"] == 2.5 and s["mean"] == 2.5 and s["max"] == 4.0
    assert math.isclose(s["rmse"], math.sqrt(7.5))
    assert math.isclose(s["p90"], 3.7)  # linear interpolation between 3 and 4
    empty = metrics.summary_stats([np.nan])
    assert empty == {"n": 0, "median": None, "mean": None, "rmse": None, "p90": None, "max": None}


def test_feature_mapping_by_id_and_by_track_vote():
    from vifuse_cli.evaluate.evaluation import feature_mapping, nearest_landmarks

    truth = np.array([[1.0, 0, 0], [0, 5.0, 0], [0, 0, 9.0]])
    est = np.array([[0, 0, 8.5], [1.2, 0, 0]])
    assert nearest_landmarks(est, truth).tolist() == [2, 0]
    assert nearest_landmarks(np.array([[np.nan] * 3, [0, 4.0, 0]]), truth).tolist() == [-1, 1]
    # a diverged solve (found on a real-like rendering: features at 8e294 m) is unassigned, not a crash
    assert nearest_landmarks(np.array([[8e294, 1.0, 0.0], [0, 4.0, 0]]), truth).tolist() == [-1, 1]
    # ids that are rig indices (with or without the prefix): the identity, 'id'
    assert feature_mapping([(["landmark:2", "landmark:0"], est, truth)]) == ({"landmark:2": 2, "landmark:0": 0}, "id")
    assert feature_mapping([(["2", "0"], est, truth)]) == ({"2": 2, "0": 0}, "id")
    # detector track ids: majority over windows, so one bad window does not change the mapping
    bad = np.array([[1.1, 0, 0], [0, 0, 9.5]])  # this window's estimates swapped
    mapping, how = feature_mapping([(["landmark:0", "landmark:1"], est, truth)] * 2
                                   + [(["landmark:0", "landmark:1"], bad, truth)])
    assert how == "track-vote" and mapping == {"landmark:0": 2, "landmark:1": 0}


def test_features_map_to_the_landmark_they_point_at():
    """A landmark split into two tracks in one window keeps both (one-to-one pushed the second onto another
    landmark), and a feature three times too far keeps its landmark, not the nearer one it lands beside."""
    from vifuse_cli.evaluate.evaluation import feature_mapping, nearest_landmarks

    truth = np.array([[2.0, 0, 0], [0, 2.0, 0], [1.0, 6.0, 0.0]])
    split = np.array([[2.01, 0.01, 0], [1.99, -0.01, 0.0], [0, 2.02, 0]])
    assert nearest_landmarks(split, truth).tolist() == [0, 0, 1]
    far = np.array([[0, 6.0, 0]])  # points at landmark 1 (3x its distance) though nearer to landmark 2
    assert np.linalg.norm(far[0] - truth[2]) < np.linalg.norm(far[0] - truth[1])
    assert nearest_landmarks(far, truth).tolist() == [1]
    assert nearest_landmarks(np.zeros((1, 3)), truth).tolist() == [-1]
    mapping, _ = feature_mapping([(["landmark:5", "landmark:9", "landmark:7"], split, truth)])
    assert mapping == {"landmark:5": 0, "landmark:9": 0, "landmark:7": 1}


def test_planted_errors_through_the_evaluation():
    """Every metric end to end (solutions + noise-free mocap -> evaluate_windows), with planted errors
    whose values are known by hand: coop P 2 % long (scale 2 %, position 2 % = 0.02 |P| m), V 10 % long
    (speed 10 %), R off by 2 deg about z; single V 10 % short, gravity turned 3 deg about body x (roll 3 deg,
    pitch 0, gravity direction the angle of that turn seen from chi), first feature 5 % too far,
    second exact (distance % = [5, 0])."""
    import pandas as pd

    from vifuse_cli.evaluate.evaluation import EvaluationInputs, evaluate_windows
    from vifuse_cli.evaluate.synthetic import synthetic_mocap
    from vifuse_cli.evaluate.truth import make_track
    from vifuse_cli.geometry import matrix_to_quat
    from vifuse_cli.simulate.trajectory import random_flight

    flight = random_flight(np.random.default_rng(3), duration=10.0)
    a, b = flight.names
    mocap = synthetic_mocap(flight, np.eye(4), rate_hz=200.0)
    tracks = {n: make_track(n, r["t_ns"], r[["px", "py", "pz"]], r[["qx", "qy", "qz", "qw"]], np.eye(4))
              for n, r in mocap.groupby("agent")}
    t_ref = np.array([5.0, 6.5, 8.0])
    t_ns = np.round(t_ref * 1e9).astype(np.int64)
    st = flight.state(t_ns * 1e-9)
    s1, s2 = st[a], st[b]
    r1t = np.swapaxes(s1.rotation, 1, 2)
    p = np.einsum("nij,nj->ni", r1t, s2.position - s1.position)
    v = np.einsum("nij,nj->ni", r1t, s2.velocity - s1.velocity)
    r = r1t @ s2.rotation
    landmarks = np.array([[3.0, 1.0, 0.0], [-2.0, 2.0, 1.5]])
    rows = []
    for i in range(3):
        q = matrix_to_quat(r[i] @ rz(2.0))
        rows.append({"window_id": i, "solver": "coop", "method": "m", "observer": a, "target": b,
                     "t_ref_ns": t_ns[i], "status": "ok", "px": 1.02 * p[i, 0], "py": 1.02 * p[i, 1],
                     "pz": 1.02 * p[i, 2], "vx": 1.1 * v[i, 0], "vy": 1.1 * v[i, 1], "vz": 1.1 * v[i, 2],
                     "qx": q[0], "qy": q[1], "qz": q[2], "qw": q[3]})
        vel_b = r1t[i] @ s1.velocity[i]
        chi = so3_exp([math.radians(3.0), 0.0, 0.0]) @ (r1t[i] @ np.array([0.0, 0.0, -9.81]))
        feats = (landmarks - s1.position[i]) @ s1.rotation[i]
        rows.append({"window_id": i, "solver": "single", "method": "s", "observer": a, "target": None,
                     "t_ref_ns": t_ns[i], "status": "ok", "vx": 0.9 * vel_b[0], "vy": 0.9 * vel_b[1],
                     "vz": 0.9 * vel_b[2], "gx": chi[0], "gy": chi[1], "gz": chi[2],
                     "feature_ids": ["landmark:0", "landmark:1"],
                     "features_xyz": (feats * [[1.05], [1.0]]).ravel().tolist()})
    out = evaluate_windows(EvaluationInputs(solutions=pd.DataFrame(rows), tracks=tracks, agent_order=[a, b],
                                            gravity=9.81, landmarks_w=landmarks))
    assert (out["status"] == "ok").all()
    coop, single = out[out["solver"] == "coop"], out[out["solver"] == "single"]
    tol = 1e-3  # what the noise-free 200 Hz mocap truth leaves (interpolation/smoothing bias)
    assert np.allclose(coop["scale_pct"], 2.0, atol=tol)
    assert np.allclose(coop["position_pct"], 2.0, atol=tol)
    assert np.allclose(coop["position_m"], 0.02 * np.linalg.norm(p, axis=1), atol=1e-5)
    assert np.allclose(coop["speed_pct"], 10.0, atol=0.05)
    assert np.allclose(coop["rotation_deg"], 2.0, atol=tol)
    assert np.allclose(single["speed_pct"], 10.0, atol=0.05)
    assert np.allclose(single["roll_deg"], 3.0, atol=tol)
    assert np.allclose(single["pitch_deg"], 0.0, atol=tol)
    # turning chi about x by 3 deg moves its direction by the angle of the y-z part only:
    # cos(angle) = (chi_x^2 + (chi_y^2 + chi_z^2) cos 3 deg) / |chi|^2
    chi_true = np.einsum("nij,j->ni", r1t, [0.0, 0.0, -9.81])
    cos = (chi_true[:, 0] ** 2 + (chi_true[:, 1] ** 2 + chi_true[:, 2] ** 2) * math.cos(math.radians(3.0))) / 9.81**2
    assert np.allclose(single["gravity_deg"], np.degrees(np.arccos(cos)), atol=tol)
    assert np.allclose(single["distance_pct"], 2.5, atol=tol)
    assert all(np.allclose(d, [5.0, 0.0], atol=tol) for d in single["distance_pct_per_feature"])
