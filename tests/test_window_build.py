"""`vifuse window` end to end on simulated datasets: tables in, windows.parquet out, read back exactly."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from tests.conftest import assert_user_error, run_cli
from tests.kalibr_fixtures import kalibr_camchain_yaml, kalibr_imu_yaml
from vifuse_cli.errors import DatasetError, UsageError
from vifuse_cli.geometry import matrix_to_quat, rotation_error_deg
from vifuse_cli.io import store
from vifuse_cli.simulate.trajectory import Flight, random_flight
from vifuse_cli.simulate.windows import coop_truth, preintegrated_truth
from vifuse_cli.solvers.problem import CoopWindow, SingleWindow, relative_xi
from vifuse_cli.window import build_windows, read_window_summary, read_windows

CAMERA_CENTRE = np.array([0.05, 0.0, 0.0])
TAGS = np.array([[0.1, 0.0, 0.03], [-0.1, 0.0, 0.03]])
LANDMARKS = np.array([[3.0, 1.0, 0.0], [-2.0, 3.0, 0.5], [0.5, -3.5, 1.0], [4.0, -2.0, 2.0]])


def _rays(flight: Flight, observer: str, points_w_fn, t: np.ndarray) -> np.ndarray:
    st = flight.state(t)[observer]
    cam_w = st.position + st.rotation @ CAMERA_CENTRE
    pts = points_w_fn(t)  # (n, k, 3)
    rays = np.einsum("nji,nkj->nki", st.rotation, pts - cam_w[:, None, :])
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def make_dataset(folder: Path, flight: Flight, imu_rate: float = 200.0, cam_rate: float = 30.0,
                 gyro_bias: dict | None = None, accel_bias: dict | None = None, clock_offset: dict | None = None,
                 clock: str = "common", mocap_rate: float = 100.0, cameras: tuple[str, ...] | None = None,
                 landmarks: bool = False, gyro_noise: float = 0.0, rng: np.random.Generator | None = None) -> Path:
    """A dataset folder as ingest + detect leave it: rig.yaml (+ Kalibr files), imu, bearings, mocap.

    ``clock_offset[a]`` = t_mocap - t_imu of agent a: its IMU and bearing stamps are true time minus it.
    """
    folder.mkdir(parents=True, exist_ok=True)
    names = flight.names
    gyro_bias, accel_bias, clock_offset = gyro_bias or {}, accel_bias or {}, clock_offset or {}
    cameras = tuple(names) if cameras is None else cameras
    (folder / "flight.mcap").write_bytes(b"")
    agents = {}
    for a in names:
        (folder / f"{a}-imu.yaml").write_text(kalibr_imu_yaml(imu_rate))
        (folder / f"{a}-camchain.yaml").write_text(kalibr_camchain_yaml())
        agents[a] = {"source": "flight.mcap", "imu": {"topic": f"/{a}/imu", "kalibr": f"{a}-imu.yaml"},
                     "camera": {"topic": f"/{a}/cam", "camchain": f"{a}-camchain.yaml"} if a in cameras else None,
                     "tags": TAGS.tolist(), "tag_diameter": 0.04,
                     "mocap": {"topic": f"/mocap/{a}", "T_B_M": np.eye(4).tolist()}}
    rig = {"vifuse_rig": 1, "gravity": flight.gravity, "clock": clock, "agents": agents}
    if landmarks:
        rig["landmarks"] = LANDMARKS.tolist()
    (folder / "rig.yaml").write_text(yaml.safe_dump(rig, sort_keys=False))
    # IMU
    t_true = np.arange(0.0, flight.duration, 1.0 / imu_rate)
    states = flight.state(t_true)
    frames = []
    for a in names:
        off = clock_offset.get(a, 0.0)
        st = states[a]
        g = st.omega_b + np.asarray(gyro_bias.get(a, np.zeros(3)))
        if gyro_noise and rng is not None:
            g = g + rng.normal(0, gyro_noise, g.shape)
        f = st.specific_force_b(flight.gravity) + np.asarray(accel_bias.get(a, np.zeros(3)))
        frames.append(pd.DataFrame({"agent": a, "t_ns": np.round((t_true - off) * 1e9).astype(np.int64),
                                    "gx": g[:, 0], "gy": g[:, 1], "gz": g[:, 2],
                                    "ax": f[:, 0], "ay": f[:, 1], "az": f[:, 2]}))
    store.write_table(pd.concat(frames, ignore_index=True), folder, "imu")
    # mocap (the reference clock)
    tm = np.arange(0.0, flight.duration, 1.0 / mocap_rate)
    sm = flight.state(tm)
    mframes = []
    for a in names:
        q = matrix_to_quat(sm[a].rotation)
        p = sm[a].position
        mframes.append(pd.DataFrame({"agent": a, "t_ns": np.round(tm * 1e9).astype(np.int64), "px": p[:, 0],
                                     "py": p[:, 1], "pz": p[:, 2], "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2],
                                     "qw": q[:, 3]}))
    store.write_table(pd.concat(mframes, ignore_index=True), folder, "mocap")
    # bearings (detect's output: t_ns in the observer's IMU clock)
    t_cam = np.arange(0.013, flight.duration - 0.01, 1.0 / cam_rate)
    rows = []
    for o in cameras:
        off = clock_offset.get(o, 0.0)
        t_obs = np.round((t_cam - off) * 1e9).astype(np.int64)
        t_true_obs = t_obs * 1e-9 + off
        if landmarks:
            rays = _rays(flight, o, lambda t: np.broadcast_to(LANDMARKS, (len(t),) + LANDMARKS.shape), t_true_obs)
            for k in range(len(LANDMARKS)):
                rows.append(pd.DataFrame({
                    "observer": o, "camera": "cam0", "t_ns": t_obs, "target": f"landmark:{k}", "status": "ok",
                    "mode": "full", "n_tags": 1, "tag_u": [[]] * len(t_obs), "tag_v": [[]] * len(t_obs),
                    "tag_bx": [[]] * len(t_obs), "tag_by": [[]] * len(t_obs), "tag_bz": [[]] * len(t_obs),
                    "bx": rays[:, k, 0], "by": rays[:, k, 1], "bz": rays[:, k, 2], "sigma_rad": 1e-3}))
            continue
        for tgt in names:
            if tgt == o:
                continue

            def tags_w(t, tgt=tgt):
                s = flight.state(t)[tgt]
                return s.position[:, None, :] + np.einsum("nij,kj->nki", s.rotation, TAGS)

            tag_rays = _rays(flight, o, tags_w, t_true_obs)
            mid = _rays(flight, o, lambda t, f=tags_w: f(t).mean(axis=1, keepdims=True), t_true_obs)[:, 0]
            rows.append(pd.DataFrame({
                "observer": o, "camera": "cam0", "t_ns": t_obs, "target": tgt, "status": "ok", "mode": "full",
                "n_tags": 2, "tag_u": [[1.0, 2.0]] * len(t_obs), "tag_v": [[1.0, 2.0]] * len(t_obs),
                "tag_bx": list(tag_rays[:, :, 0]), "tag_by": list(tag_rays[:, :, 1]), "tag_bz": list(tag_rays[:, :, 2]),
                "bx": mid[:, 0], "by": mid[:, 1], "bz": mid[:, 2], "sigma_rad": 1e-3}))
        # a lost frame: kept in the table, ignored by window
        rows.append(pd.DataFrame({"observer": [o], "camera": ["cam0"], "t_ns": [t_obs[5] + 1], "target": ["x"],
                                  "status": ["lost"], "mode": ["tracking"], "n_tags": [0], "tag_u": [[]],
                                  "tag_v": [[]], "tag_bx": [[]], "tag_by": [[]], "tag_bz": [[]], "bx": [None],
                                  "by": [None], "bz": [None], "sigma_rad": [None]}))
    store.write_table(pd.concat(rows, ignore_index=True), folder, "bearings")
    return folder


@pytest.fixture(scope="module")
def coop_dataset(tmp_path_factory):
    rng = np.random.default_rng(21)
    flight = random_flight(rng, scenario="figure8", duration=12.0, t_static=1.5, t_takeoff=2.0)
    folder = tmp_path_factory.mktemp("coop")
    make_dataset(folder, flight, gyro_bias={flight.names[0]: [0.03, -0.02, 0.01], flight.names[1]: [-0.01, 0.04, 0.0]},
                 accel_bias={flight.names[0]: [0.0, 0.0, 0.08]})
    build_windows(folder, length=3.0, stride=1.0)
    return folder, flight


def test_coop_windows_match_truth_and_bearings(coop_dataset):
    folder, flight = coop_dataset
    a, b = flight.names
    summary = read_window_summary(folder).to_pandas()
    assert list(summary["window_id"]) == list(range(len(summary))) and len(summary) == 9
    assert (summary["observer"] == a).all() and (summary["target"] == b).all()
    windows = list(read_windows(folder, "coop"))
    assert len(windows) >= 5
    for w in windows:
        assert isinstance(w, CoopWindow) and w.status == "ok"
        t0 = w.t_start_ns * 1e-9
        for cam in (w.cam1, w.cam2):
            truth = preintegrated_truth(flight, [a, b], t0, t0 + cam.imu.times)
            assert np.abs(cam.imu.beta_1 - truth.beta_1).max() < 2e-3  # static bias estimate, 200 Hz
            assert np.abs(cam.imu.beta_2 - truth.beta_2).max() < 2e-3
            assert rotation_error_deg(cam.imu.rot_1, truth.rot_1).max() < 0.02
        # the bearings agree with the preintegrated kinematics: C_1 b || xi + R_A C_2 s_mid - C_1 c_1
        p_a, v_a, r_a = coop_truth(flight, a, b, t0)
        xi = relative_xi(w.cam1.imu, p_a, v_a, r_a)
        ray = xi + np.einsum("ij,njk,k->ni", r_a, w.cam1.imu.rot_2, TAGS.mean(axis=0)) \
            - np.einsum("nij,j->ni", w.cam1.imu.rot_1, w.cam1.camera_centre)
        mu = np.einsum("nij,nj->ni", w.cam1.imu.rot_1, w.cam1.bearings)
        cosang = np.sum(mu * ray, axis=1) / np.linalg.norm(ray, axis=1)
        assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() < 0.05
        assert len(w.sync_pairs) == len(w.cam1) == len(w.cam2)  # same frame clock: all synchronized
        assert w.cam1.tag_bearings.shape == (len(w.cam1), 2, 3)
        np.testing.assert_allclose(w.cam1.target_tags, TAGS)
        np.testing.assert_allclose(w.cam1.camera_centre, CAMERA_CENTRE, atol=1e-12)
        assert w.noise_1.gyro_noise_density == 1.7e-4 and w.noise_1.rate_hz == 200.0
        # reference state at the window end
        pr, vr, rr = coop_truth(flight, a, b, w.t_ref_ns * 1e-9)
        truth_ref = preintegrated_truth(flight, [a, b], t0, np.array([w.t_ref_ns * 1e-9]))
        assert np.abs(w.reference.beta_1 - truth_ref.beta_1).max() < 2e-3
        assert w.t_ref_ns == w.t_start_ns + 3_000_000_000


def test_static_windows_fail_with_a_reason_and_manifest_records_biases(coop_dataset):
    folder, flight = coop_dataset
    summary = read_window_summary(folder).to_pandas()
    first = summary.iloc[0]  # 0-3 s: on the ground for 1.5 s (zero acceleration), then the take-off
    assert first["accel_1_min"] < 0.15 and first["accel_1_mean"] > 0.5
    ok = summary[summary["status"] == "ok"]
    assert len(ok) == len(summary) and (ok["status_detail"] == "").all()
    assert (ok["rel_accel_mean_upper"] >= ok["rel_accel_mean_lower"]).all()
    assert (ok["bearing_spread_1_deg"] > 1.0).all()
    manifest = json.loads((folder / "manifest.json").read_text())
    w = manifest["window"]
    a, b = flight.names
    assert w["agents"][a]["bias"]["gyro_source"] == "static"
    np.testing.assert_allclose(w["agents"][a]["bias"]["gyro_bias"], [0.03, -0.02, 0.01], atol=2e-4)
    np.testing.assert_allclose(w["agents"][b]["bias"]["gyro_bias"], [-0.01, 0.04, 0.0], atol=2e-4)
    np.testing.assert_allclose(w["agents"][a]["bias"]["accel_bias"], [0.0, 0.0, 0.08], atol=2e-3)
    assert sum(w["status_counts"].values()) == w["windows"] == len(summary)
    assert set(summary["bias_source_1"]) == {"gyro=static;accel=static"}


def test_reader_reconstructs_exactly_what_was_built(tmp_path):
    """The pure assembly (arrays in) and the Parquet round trip give identical floats."""
    from vifuse_cli.imu.preintegration import integrate_flight
    from vifuse_cli.window import window_row
    from vifuse_cli.window.assemble import AgentImu, BearingSeries, coop_window
    from vifuse_cli.window.table import row_to_window, rows_to_table

    rng = np.random.default_rng(3)
    flight = random_flight(rng, duration=8.0)
    t = np.arange(0, 8.0, 1 / 400)
    st = flight.state(t)
    t_ns = np.round(t * 1e9).astype(np.int64)
    agents = [AgentImu(n, integrate_flight(t_ns, st[n].omega_b, st[n].specific_force_b(9.81)), tags_b=TAGS)
              for n in flight.names]
    tb = np.sort(rng.integers(3_000_000_000, 6_000_000_000, 40))
    cam = BearingSeries(tb, rng.normal(size=(40, 3)), np.full(40, 1e-3), rng.normal(size=(40, 2, 3)))
    cam2 = BearingSeries(tb[::2] + 1000, rng.normal(size=(20, 3)), np.full(20, 2e-3))
    aw = coop_window(7, 3_000_000_000, 6_000_000_000, 6_000_000_000, agents[0], agents[1], cam, cam2, 9.81, 5_000_000)
    row = window_row(aw, 6_000_000_000, {"gyro_bias": [0, 0, 0], "accel_bias": [0, 0, 0], "bias_source": "x",
                                         "clock_offset_ns": 0})
    store.write_table(rows_to_table([row]), tmp_path, "windows")
    back = list(read_windows(tmp_path, "coop", only_ok=False))
    assert len(back) == 1
    for w2 in (back[0], row_to_window(row)):
        w1 = aw.window
        for c1, c2 in ((w1.cam1, w2.cam1), (w1.cam2, w2.cam2)):
            for f in ("times", "rot_1", "vel_1", "beta_1", "rot_2", "vel_2", "beta_2"):
                assert np.array_equal(getattr(c1.imu, f), getattr(c2.imu, f)), f
            assert np.array_equal(c1.bearings, c2.bearings) and np.array_equal(c1.sigma_rad, c2.sigma_rad)
        assert np.array_equal(w1.cam1.tag_bearings, w2.cam1.tag_bearings)
        assert np.array_equal(w1.sync_pairs, w2.sync_pairs) and len(w1.sync_pairs) == 20
        for f in ("times", "rot_1", "vel_1", "beta_1", "rot_2", "vel_2", "beta_2"):
            assert np.array_equal(getattr(w1.reference, f), getattr(w2.reference, f)), f
        assert (w2.window_id, w2.observer, w2.target, w2.t_start_ns, w2.t_ref_ns) == (7, *flight.names, 3_000_000_000,
                                                                                     6_000_000_000)


def test_single_agent_windows(tmp_path):
    rng = np.random.default_rng(4)
    flight = random_flight(rng, scenario="loops", duration=9.0, t_static=1.0, t_takeoff=2.0)
    make_dataset(tmp_path, flight, landmarks=True)
    build_windows(tmp_path, length=2.0, stride=1.0, mode="single", gyro_bias="zero", accel_bias="zero")
    wins = list(read_windows(tmp_path, "single"))
    assert wins and all(isinstance(w, SingleWindow) for w in wins)
    a = flight.names[0]
    for w in [w for w in wins if w.agent == a]:
        assert w.feature_ids == ("0", "1", "2", "3")
        t0 = w.t_start_ns * 1e-9
        truth = preintegrated_truth(flight, [a], t0, t0 + w.imu.times)
        assert np.abs(w.imu.beta_1 - truth.beta_1).max() < 1e-3
        # accelerometer-bias Jacobians H = integral of C, G = integral of H, against the truth on a fine grid
        grid = np.linspace(0.0, w.imu.times[-1], 3001)
        c_true = preintegrated_truth(flight, [a], t0, t0 + grid).rot_1
        d = np.diff(grid)[:, None, None]
        h_true = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(0.5 * d * (c_true[1:] + c_true[:-1]), axis=0)])
        g_true = np.sum(0.5 * d * (h_true[1:] + h_true[:-1]), axis=0)
        assert np.abs(w.imu.rot_int_1[-1] - h_true[-1]).max() < 5e-5  # 200 Hz: C linear between samples
        assert np.abs(w.imu.rot_dint_1[-1] - g_true).max() < 5e-5
        assert w.reference.rot_int_1.shape == (1, 3, 3)
        # bearing model: lambda C b = F - V t - chi t^2/2 - beta - C c  (single_state_at_reference inputs)
        st = flight.state(np.array([t0]))[a]
        r0 = st.rotation[0]
        feats = (LANDMARKS - st.position[0]) @ r0
        v_a = r0.T @ st.velocity[0]
        chi = r0.T @ np.array([0, 0, -flight.gravity])
        tt = w.imu.times[:, None]
        rhs = feats[w.feature_index] - v_a * tt - 0.5 * chi * tt**2 - w.imu.beta_1 \
            - np.einsum("nij,j->ni", w.imu.rot_1, w.camera_centre)
        mu = np.einsum("nij,nj->ni", w.imu.rot_1, w.bearings)
        cosang = np.sum(mu * rhs, axis=1) / np.linalg.norm(rhs, axis=1)
        assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() < 0.05
    summary = read_window_summary(tmp_path).to_pandas()
    assert set(summary["mode"]) == {"single"} and set(summary["observer"]) == set(flight.names)
    assert set(summary["bias_source_1"]) == {"gyro=zero;accel=zero"}
    # a coop run afterwards keeps the single rows and both summaries
    build_windows(tmp_path, length=2.0, stride=1.0, mode="coop")
    both = read_window_summary(tmp_path).to_pandas()
    assert set(both["mode"]) == {"single", "coop"}
    assert (both["mode"] == "single").sum() == len(summary)
    by_mode = json.loads((tmp_path / "manifest.json").read_text())["window"]["by_mode"]
    assert set(by_mode) == {"single", "coop"} and by_mode["single"]["windows"] == len(summary)


def test_one_camera_pair_swaps_observer_and_hover_has_no_excitation(tmp_path):
    rng = np.random.default_rng(6)
    flight = random_flight(rng, scenario="hover", duration=9.0, t_static=0.5, t_takeoff=2.0)
    a, b = flight.names
    make_dataset(tmp_path, flight, cameras=(b,))
    build_windows(tmp_path, length=3.0, stride=2.0)
    summary = read_window_summary(tmp_path).to_pandas()
    assert (summary["observer"] == b).all() and summary["n_bearings_2"].fillna(0).eq(0).all()
    late = summary[summary["t_start_ns"] >= 3_000_000_000]
    assert (late["status"] == "no_excitation").all(), late[["status", "status_detail"]]
    assert (late["rel_accel_mean_upper"] < 0.05).all()


def test_per_agent_clock_offsets_are_estimated_and_applied(tmp_path):
    rng = np.random.default_rng(8)
    flight = random_flight(rng, scenario="figure8", duration=14.0, t_static=1.5, t_takeoff=1.5)
    a, b = flight.names
    offsets = {a: 0.0373, b: -0.0129}
    make_dataset(tmp_path, flight, clock="per-agent", clock_offset=offsets, gyro_noise=2.4e-3, rng=rng,
                 gyro_bias={a: [0.004, -0.003, 0.005]})
    build_windows(tmp_path, length=3.0, stride=2.0)
    manifest = json.loads((tmp_path / "manifest.json").read_text())["window"]
    for agent, off in offsets.items():
        est = manifest["agents"][agent]["clock_offset"]
        assert abs(est["offset_s"] - off) < 1e-3, (agent, est)
        assert est["correlation"] > 0.9
    windows = list(read_windows(tmp_path, "coop"))
    assert windows
    for w in windows:  # after alignment the bearings of both cameras are on one clock again
        t0 = w.t_start_ns * 1e-9
        truth = preintegrated_truth(flight, [a, b], t0, t0 + w.cam1.imu.times)
        assert rotation_error_deg(w.cam1.imu.rot_2, truth.rot_2).max() < 0.1
        assert len(w.sync_pairs) > 0.9 * len(w.cam1)


def test_cli_window_and_user_errors(tmp_path):
    rng = np.random.default_rng(9)
    flight = random_flight(rng, duration=6.0)
    make_dataset(tmp_path / "ds", flight)
    (tmp_path / "ds" / "manifest.json").write_text(json.dumps({"ingest": {"agents": 2}}))
    ok = run_cli("window", tmp_path / "ds", "--length", "2", "--stride", "1")
    assert ok.returncode == 0, ok.stderr
    assert "window: 4 coop rows" in ok.stderr
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert manifest["ingest"] == {"agents": 2} and manifest["window"]["parameters"]["length_s"] == 2.0
    assert store.read_table(tmp_path / "ds", "windows").num_rows == 4  # starts 0..3 s: the IMU ends at 5.995 s
    assert_user_error(run_cli("window", tmp_path / "ds", "--gyro-bias", "1,2"), 2, "--gyro-bias")
    # the same errors in-process (a subprocess per case is slow on a shared machine)
    for kwargs, fragment in (({"mode": "duo"}, "--mode"), ({"length": -1.0}, "--length"), ({"stride": 0.0}, "--stride"),
                             ({"at": "middle"}, "--at"), ({"accel_bias": "a,b,c"}, "--accel-bias")):
        with pytest.raises(UsageError, match=fragment):
            build_windows(tmp_path / "ds", **kwargs)
    with pytest.raises(DatasetError, match="nothing"):
        build_windows(tmp_path / "nothing")
    (tmp_path / "ds" / "bearings.parquet").unlink()
    with pytest.raises(DatasetError, match="bearings"):
        build_windows(tmp_path / "ds")
    assert store.read_table(tmp_path / "ds", "windows").num_rows == 4  # the previous table is untouched


def test_single_reader_round_trip_is_exact(tmp_path):
    from vifuse_cli.imu.preintegration import integrate_flight
    from vifuse_cli.window.assemble import AgentImu, BearingSeries, single_window
    from vifuse_cli.window.table import rows_to_table, window_row

    rng = np.random.default_rng(13)
    flight = random_flight(rng, duration=8.0)
    t = np.arange(0, 8.0, 1 / 200)
    st = flight.state(t)[flight.names[0]]
    agent = AgentImu(flight.names[0], integrate_flight(np.round(t * 1e9).astype(np.int64), st.omega_b,
                                                       st.specific_force_b(9.81), jacobians=True),
                     camera_centre=CAMERA_CENTRE)
    tb = np.sort(rng.integers(3_000_000_000, 6_000_000_000, 30))
    b = rng.normal(size=(30, 3))
    cam = BearingSeries(tb, b / np.linalg.norm(b, axis=1, keepdims=True), np.full(30, 1e-3), None,
                        np.array(["7", "9", "11"] * 10))
    aw = single_window(3, 3_000_000_000, 6_000_000_000, 6_000_000_000, agent, cam, 9.81)
    row = window_row(aw, 6_000_000_000, {"gyro_bias": [0, 0, 0], "accel_bias": [0, 0, 0], "bias_source": "x",
                                         "clock_offset_ns": 5})
    store.write_table(rows_to_table([row]), tmp_path, "windows")
    (back,) = list(read_windows(tmp_path, "single", only_ok=False))
    w1 = aw.window
    for f in ("times", "rot_1", "vel_1", "beta_1", "rot_int_1", "rot_dint_1"):
        assert np.array_equal(getattr(w1.imu, f), getattr(back.imu, f)), f
        assert np.array_equal(getattr(w1.reference, f), getattr(back.reference, f)), f
    assert back.feature_ids == ("11", "7", "9") and np.array_equal(back.feature_index, w1.feature_index)
    assert np.array_equal(back.bearings, w1.bearings) and np.array_equal(back.camera_centre, CAMERA_CENTRE)
    assert back.diagnostics["clock_offset_1_ns"] == 5 and back.status == aw.diagnostics["status"]


def test_per_agent_clock_without_mocap_is_a_dataset_error(tmp_path):
    flight = random_flight(np.random.default_rng(10), duration=5.0)
    make_dataset(tmp_path, flight, clock="per-agent")
    shutil.rmtree(tmp_path / "mocap.parquet")
    with pytest.raises(DatasetError, match="per-agent needs the mocap table"):
        build_windows(tmp_path, length=2.0)


def test_accel_bias_single_without_landmarks_writes_the_static_windows(coop_dataset, tmp_path):
    """``--accel-bias single`` on a flight without landmark bearings falls back to the static estimate and
    skips the single-agent pass (no Jacobian integration, no solver): its windows are the ``static`` ones,
    value for value, and the manifest says why."""
    folder, _flight = coop_dataset
    single, static = tmp_path / "single", tmp_path / "static"
    for target in (single, static):
        shutil.copytree(folder, target)
    build_windows(single, length=3.0, stride=1.0, accel_bias="single")
    build_windows(static, length=3.0, stride=1.0, accel_bias="static")
    a = pd.read_parquet(single / "windows.parquet")
    b = pd.read_parquet(static / "windows.parquet")
    assert len(a) == 9
    pd.testing.assert_frame_equal(a, b)
    for agent in json.loads((single / "manifest.json").read_text())["window"]["agents"].values():
        assert agent["bias"]["accel_source"] == "static"
        assert "--accel-bias single not possible" in agent["bias"]["accel_reason"]
