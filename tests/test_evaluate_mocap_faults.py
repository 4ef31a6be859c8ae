"""Evaluate on motion capture as real systems record it: outlier poses, flips, quaternion sign flips,
latency against the IMU, occlusion gaps, bad tables. The truth must stay right where it is determinable
(checked against the simulator's exact truth), and be a status where it is not."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from tests.conftest import assert_user_error, run_cli
from tests.test_evaluate_stage import T_B_M, make_dataset
from vifuse_cli.evaluate import evaluate_dataset
from vifuse_cli.evaluate.truth import TruthConfig, body_poses, pose_outliers
from vifuse_cli.geometry import matrix_to_quat, quat_to_matrix, so3_exp
from vifuse_cli.io.store import write_table

# the truth check of the clean fixture (0.1 mm / 0.005 deg mocap at 120 Hz): P max 0.17 mm, V max 0.11 cm/s
P_MAX_MM = 1.0
V_MAX_CMS = 1.0


def _mocap(folder) -> pd.DataFrame:
    m = pd.read_parquet(folder / "mocap.parquet")
    m["agent"] = m["agent"].astype(str)
    return m.sort_values(["agent", "t_ns"], kind="stable").reset_index(drop=True)


def _rewrite(folder, table: str, df: pd.DataFrame) -> None:
    path = folder / f"{table}.parquet"
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
    write_table(df, folder, table)


def _write_imu(folder, flight, rate_hz: float = 200.0) -> None:
    """The flight's gyro (noise-free, no bias) as the imu table, on the true clock."""
    t_ns = np.round(np.arange(0.0, flight.duration, 1.0 / rate_hz) * 1e9).astype(np.int64)
    frames = []
    for name, st in flight.state(t_ns * 1e-9).items():
        frames.append(pd.DataFrame({"agent": name, "t_ns": t_ns, "gx": st.omega_b[:, 0], "gy": st.omega_b[:, 1],
                                    "gz": st.omega_b[:, 2], "ax": 0.0, "ay": 0.0, "az": 9.81}))
    write_table(pd.concat(frames, ignore_index=True), folder, "imu")


def _check(summary: dict, min_rows: int = 20) -> dict:
    check = summary["truth_check"]
    assert check["rows"] >= min_rows
    return check


def test_outlier_poses_and_flips_are_dropped_not_averaged_in(tmp_path):
    """Marker swaps (30 cm jumps) and rigid-body flips (180 deg about z) on 1.4 % of the samples: the old
    least-squares fits averaged them in (P off by 21 mm, V by 34 cm/s); now they are dropped and counted."""
    make_dataset(tmp_path)
    m = _mocap(tmp_path)
    rng = np.random.default_rng(1)
    interior = np.concatenate([idx[10:-10] for idx in m.groupby("agent").indices.values()])
    picks = rng.choice(interior, 40, replace=False)  # the first and last samples of a track are not judged
    jumps, flips = picks[:20], picks[20:]
    m.loc[jumps, "px"] += 0.3
    q = m.loc[flips, ["qx", "qy", "qz", "qw"]].to_numpy()
    m.loc[flips, ["qx", "qy", "qz", "qw"]] = matrix_to_quat(quat_to_matrix(q) @ np.diag([-1.0, -1.0, 1.0]))
    _rewrite(tmp_path, "mocap", m)
    summary = evaluate_dataset(tmp_path, plots_enabled=False)
    check = _check(summary)
    assert check["position_mm_max"] < P_MAX_MM and check["velocity_cms_max"] < V_MAX_CMS
    assert check["rotation_deg_max"] < 0.05
    dropped = sum(q["outliers_dropped"] for q in summary["truth"]["mocap"].values())
    assert dropped == 40
    assert any("dropped as outliers" in n for n in summary["notes"])


def test_pose_outliers_leave_fast_clean_motion_alone():
    """No false outliers on a noise-free 8 rad/s spin with a 2 Hz wobble and 3 m/s^2, jittered stamps and
    single dropouts; exactly the injected ones when there are some."""
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 6.0, 1.0 / 120.0) + rng.uniform(-1e-3, 1e-3, 720)
    t = np.sort(t[rng.random(t.size) > 0.05])
    yaw = 8.0 * t
    wobble = 0.2 * np.sin(2 * np.pi * 2.0 * t)
    rot = so3_exp(np.stack([wobble, 0.5 * wobble, np.zeros_like(t)], axis=1)) @ so3_exp(
        np.stack([np.zeros_like(t), np.zeros_like(t), yaw], axis=1))
    pos = np.stack([np.cos(1.7 * t), np.sin(1.7 * t), 0.2 * np.sin(3.0 * t)], axis=1)
    pos_b, rot_b = body_poses(pos, matrix_to_quat(rot), T_B_M)
    assert not pose_outliers(t, pos_b, rot_b).any()
    bad = np.array([50, 51, 300, 500])
    pos_b[bad[:2]] += [0.0, 0.02, 0.0]
    rot_b[bad[2:]] = rot_b[bad[2:]] @ so3_exp([0.0, 0.0, np.pi])
    assert np.flatnonzero(pose_outliers(t, pos_b, rot_b)).tolist() == bad.tolist()


def test_quaternion_sign_flips_change_nothing(tmp_path):
    make_dataset(tmp_path)
    ref = evaluate_dataset(tmp_path, plots_enabled=False)["truth_check"]
    m = _mocap(tmp_path)
    flip = np.random.default_rng(3).random(len(m)) < 0.5
    m.loc[flip, ["qx", "qy", "qz", "qw"]] *= -1.0
    _rewrite(tmp_path, "mocap", m)
    check = evaluate_dataset(tmp_path, plots_enabled=False)["truth_check"]
    for key in ("position_mm_max", "velocity_cms_max", "rotation_deg_max"):
        assert check[key] == pytest.approx(ref[key], rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("latency_ms", [20.0, -8.0])
def test_mocap_latency_is_estimated_reported_and_removed(tmp_path, latency_ms):
    """Mocap stamped 20 ms late against the IMU (clock: common): the old evaluation compared the estimate
    with the pose 20 ms earlier (P off by ~2 cm at 1 m/s); now the offset is estimated from the gyro,
    reported per agent, and removed."""
    flight = make_dataset(tmp_path)
    _write_imu(tmp_path, flight)
    m = _mocap(tmp_path)
    _rewrite(tmp_path, "mocap", m.assign(t_ns=m["t_ns"] + int(latency_ms * 1e6)))
    summary = evaluate_dataset(tmp_path, plots_enabled=False)
    for agent in flight.names:
        offset = summary["truth"]["mocap"][agent]["clock_offset"]
        assert offset["usable"] and offset["applied_ms"] == pytest.approx(latency_ms, abs=0.5)
    check = _check(summary)
    assert check["position_mm_max"] < P_MAX_MM and check["velocity_cms_max"] < V_MAX_CMS
    assert any("ms late against the IMU" in n for n in summary["notes"])
    # given instead of estimated: the same; left in ('none'): the error it makes is visible
    given = evaluate_dataset(tmp_path, plots_enabled=False, config=TruthConfig(mocap_offset=latency_ms * 1e-3))
    assert _check(given)["position_mm_max"] < P_MAX_MM
    left = evaluate_dataset(tmp_path, plots_enabled=False, config=TruthConfig(mocap_offset="none"))
    assert _check(left)["position_mm_max"] > 5.0


@pytest.mark.parametrize("rate_hz", [120.0, 360.0])
def test_occlusion_gaps_give_statuses_or_right_values(tmp_path, rate_hz):
    """Gaps of 0.1-1 s just before, after and around reference times, at 120 and 360 Hz: every window has
    either truth within the accuracy bounds or a no_truth status naming the gap or the missing samples."""
    make_dataset(tmp_path)
    m = _mocap(tmp_path)
    if rate_hz != 120.0:  # resample: the dataset's mocap is 120 Hz; interpolation of 360 Hz from the truth
        from vifuse_cli.evaluate.synthetic import synthetic_mocap
        from vifuse_cli.simulate.trajectory import random_flight

        flight = random_flight(np.random.default_rng(5), duration=12.0)
        m = synthetic_mocap(flight, T_B_M, rate_hz=rate_hz, sigma_position=1e-4,
                            sigma_rotation_rad=np.radians(0.005), rng=np.random.default_rng(2))
    t = m["t_ns"].to_numpy() * 1e-9
    a = m["agent"].to_numpy()
    drop = np.zeros(len(m), dtype=bool)
    # (start, end) of drone0's occlusions; reference times are 5.0, 5.5, ... 10.5 s
    for lo, hi in ((4.7, 4.99), (6.515, 7.1), (6.9, 7.1), (7.0, 7.995), (9.45, 9.56)):
        drop |= (a == "drone0") & (t > lo) & (t < hi)
    _rewrite(tmp_path, "mocap", m[~drop])
    summary = evaluate_dataset(tmp_path, plots_enabled=False)
    check = _check(summary, min_rows=12)
    assert check["position_mm_max"] < P_MAX_MM and check["velocity_cms_max"] < V_MAX_CMS
    df = pd.read_parquet(tmp_path / "evaluation" / "windows.parquet")
    missing = df[~df["has_truth"]]
    assert len(missing) >= 4
    assert missing["status"].str.contains("mocap gap|mocap samples in a symmetric window").all()
    assert missing["position_m"].isna().all() and missing["speed_pct"].isna().all()


def test_mocap_without_a_valid_pose_is_a_one_line_error_exit_3(tmp_path):
    make_dataset(tmp_path)
    m = _mocap(tmp_path)
    _rewrite(tmp_path, "mocap", m.assign(qx=0.0, qy=0.0, qz=0.0, qw=0.0))
    res = run_cli("evaluate", tmp_path, "--no-plots")
    assert_user_error(res, 3, "no solution has motion-capture truth", "no valid mocap pose", "zero quaternion")


def test_t_b_m_convention_is_the_pose_of_m_in_b(tmp_path):
    """The rig's T_B_M is the pose of the mocap body M in B (T_W_B = T_W_M inv(T_B_M), DESIGN.md's T_A_B): the
    fixture's mocap is T_W_B T_B_M, so the rig's matrix gives the exact truth and its inverse (the other
    reading of the rig key) does not - the truth check can tell the two conventions apart."""
    import yaml

    make_dataset(tmp_path)
    right = _check(evaluate_dataset(tmp_path, plots_enabled=False))
    doc = yaml.safe_load((tmp_path / "rig.yaml").read_text())
    for agent in doc["agents"].values():
        agent["mocap"]["T_B_M"] = np.linalg.inv(np.asarray(T_B_M)).tolist()
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(doc))
    wrong = _check(evaluate_dataset(tmp_path, plots_enabled=False))
    assert right["rotation_deg_max"] < 0.05 and right["position_mm_max"] < P_MAX_MM
    assert wrong["rotation_deg_max"] > 1.0


def test_mocap_offset_option_of_the_cli_and_the_pipeline_config(tmp_path):
    """`vifuse evaluate --mocap-offset MS|none|estimate` and `[evaluate] mocap_offset` of pipeline.toml reach
    the truth; an unreadable value is a one-line usage error before anything runs."""
    import json

    from vifuse_cli.errors import UsageError
    from vifuse_cli.pipeline import load_config

    flight = make_dataset(tmp_path)
    _write_imu(tmp_path, flight)
    m = _mocap(tmp_path)
    _rewrite(tmp_path, "mocap", m.assign(t_ns=m["t_ns"] + 20_000_000))
    r = run_cli("evaluate", tmp_path, "--no-plots", "--mocap-offset", "20")
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "evaluation" / "summary.json").read_text())
    assert all(summary["truth"]["mocap"][a]["clock_offset"]["given"] for a in flight.names)
    assert summary["truth_check"]["position_mm_max"] < P_MAX_MM
    assert_user_error(run_cli("evaluate", tmp_path, "--mocap-offset", "late"), 2, "--mocap-offset", "'late'")
    cfg = tmp_path / "p.toml"
    cfg.write_text('[evaluate]\nmocap_offset = "12.5"\n')
    assert load_config(cfg)["evaluate"]["mocap_offset"] == "12.5"
    cfg.write_text('[evaluate]\nmocap_offset = "soon"\n')
    with pytest.raises(UsageError, match="evaluate.mocap_offset"):
        load_config(cfg)
