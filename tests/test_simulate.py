"""`vifuse simulate`: the recording opens with standard readers, has the requested rates, agrees
with the truth, reproduces byte for byte, and bad arguments fail cleanly."""

from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from tests.conftest import assert_user_error, run_cli
from vifuse_cli.errors import UsageError
from vifuse_cli.geometry import quat_to_matrix, rotation_error_deg
from vifuse_cli.io.rig import load_kalibr_camchain, load_rig
from vifuse_cli.simulate import SimulationOptions, run_simulation
from vifuse_cli.simulate.recorder import EUROC_CAM_HEADER, EUROC_IMU_HEADER, EUROC_VICON_HEADER
from vifuse_cli.simulate.sensors import EPOCH_NS
from vifuse_cli.simulate.trajectory import DroneMotion, Flight

NS = 1_000_000_000


def _decode(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log_time, decoded message)] with the plain mcap reader + mcap_ros2 decoder."""
    out: dict[str, list[tuple[int, object]]] = defaultdict(list)
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == "ros2"
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            out[channel.topic].append((message.log_time, decoded))
    return out


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * NS + msg.header.stamp.nanosec


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "run"
    run_simulation(out, "loops", 2, 3.0, seed=5, options=SimulationOptions(
        frames=False, landmarks=4, clock_offsets=(0.0, 0.0173), timeshifts=(0.004, -0.002)))
    return out


def test_mcap_opens_decodes_and_has_the_requested_rates(noisy_run):
    topics = _decode(noisy_run / "flight.mcap")
    duration = 3.0
    for agent in ("alpha", "bravo"):
        for topic, rate in ((f"/{agent}/imu/data", 200.0), (f"/{agent}/camera/camera_info", 30.0),
                            (f"/mocap/{agent}/pose", 120.0)):
            msgs = topics[topic]
            stamps = np.array([_stamp_ns(m) for _, m in msgs])
            measured = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / NS)
            assert abs(measured - rate) / rate < 0.01, (topic, measured)
            assert abs(len(msgs) - rate * duration) <= 1, (topic, len(msgs))
            assert np.all(np.diff(stamps) > 0)
    assert set(topics) == {f"/{a}/{t}" for a in ("alpha", "bravo") for t in ("imu/data", "camera/camera_info")} | {
        "/mocap/alpha/pose", "/mocap/bravo/pose"}
    # messages are in log-time order, and log_time is after the measurement on the world clock
    with (noisy_run / "flight.mcap").open("rb") as fh:
        logs = [m.log_time for _, _, m in make_reader(fh).iter_messages(log_time_order=False)]
    assert logs == sorted(logs)
    mocap = topics["/mocap/alpha/pose"]
    assert all(0 < log - _stamp_ns(m) < 0.05 * NS for log, m in mocap)


def test_clock_offsets_and_timeshift_are_in_the_stamps(noisy_run):
    topics = _decode(noisy_run / "flight.mcap")
    truth = pd.read_parquet(noisy_run / "truth.parquet")
    for agent, offset, shift in (("alpha", 0.0, 0.004), ("bravo", 0.0173, -0.002)):
        imu_stamps = np.array([_stamp_ns(m) for _, m in topics[f"/{agent}/imu/data"]])
        true_t = truth[truth.agent == agent].t_ns.to_numpy()
        np.testing.assert_array_equal(imu_stamps - true_t, round(offset * NS))
        # the recorder receives each message a fixed latency after the true time
        logs = np.array([log for log, _ in topics[f"/{agent}/imu/data"]])
        assert np.all(logs - true_t == logs[0] - true_t[0])
        cam = [(log, m) for log, m in topics[f"/{agent}/camera/camera_info"]]
        cam_offset = np.array([_stamp_ns(m) - log for log, m in cam])
        latency = cam_offset.mean() - (offset - shift) * NS
        np.testing.assert_allclose(cam_offset - (offset - shift) * NS, latency, atol=1)
        assert -0.05 * NS < latency < 0
    # the cameras are triggered together: equal true capture times once offsets and shifts are undone
    capture = {agent: np.array([_stamp_ns(m) for _, m in topics[f"/{agent}/camera/camera_info"]])
               - round((offset - shift) * NS)
               for agent, offset, shift in (("alpha", 0.0, 0.004), ("bravo", 0.0173, -0.002))}
    np.testing.assert_array_equal(capture["alpha"], capture["bravo"])
    rig = load_rig(noisy_run / "rig.yaml")
    assert rig.clock == "per-agent"
    assert load_kalibr_camchain(noisy_run / "alpha-camchain.yaml").timeshift_cam_imu == 0.004
    assert load_kalibr_camchain(noisy_run / "bravo-camchain.yaml").timeshift_cam_imu == -0.002


def test_rig_and_kalibr_files_load_and_describe_the_simulation(noisy_run):
    rig = load_rig(noisy_run / "rig.yaml")
    assert rig.agent_names == ["alpha", "bravo"]
    assert rig.landmarks_w is not None and rig.landmarks_w.shape == (4, 3)
    for agent in rig.agents.values():
        assert agent.source_kind == "mcap"
        np.testing.assert_allclose(agent.tags_b, [[0, 0.1, 0], [0, -0.1, 0]])
        assert agent.tag_diameter == 0.04
        assert agent.camera is None  # no frames: the rig names no camera, the camchain is still written
        cal = load_kalibr_camchain(noisy_run / f"{agent.name}-camchain.yaml")
        assert cal.intrinsics[:2] == (450.0, 450.0) and cal.resolution == (640, 480)
        assert cal.distortion_model == "radtan" and len(cal.distortion) == 4
        np.testing.assert_allclose(cal.T_cam_imu[:3, :3], [[0, -1, 0], [0, 0, -1], [1, 0, 0]])
        np.testing.assert_allclose(cal.camera_centre_b, [0.05, 0.0, 0.01], atol=1e-12)
        assert agent.imu.noise.update_rate == 200.0
        assert agent.imu.noise.gyroscope_noise_density == pytest.approx(1.7e-4)
    # landmarks lie on the floor or a wall of the room
    lm = rig.landmarks_w
    on_floor = np.isclose(lm[:, 2], 0.0)
    room = json.loads((noisy_run / "simulation.json").read_text())["room"]
    on_wall = np.isclose(np.abs(lm[:, 0]), room["half_x"]) | np.isclose(np.abs(lm[:, 1]), room["half_y"])
    assert np.all(on_floor | on_wall) and on_floor.any() and on_wall.any()


def _flight_from_summary(folder: Path) -> Flight:
    """Rebuild the exact flight from simulation.json (every drawn parameter is recorded there)."""
    summary = json.loads((folder / "simulation.json").read_text())
    drones = [DroneMotion(**{k: tuple(v) if isinstance(v, list) else v for k, v in a["motion"].items()})
              for a in summary["agents"]]
    return Flight(tuple(drones), gravity=summary["gravity"], duration=summary["command"]["duration"])


def test_mocap_is_the_rigid_body_pose_with_submillimetre_noise(noisy_run):
    topics = _decode(noisy_run / "flight.mcap")
    rig = load_rig(noisy_run / "rig.yaml")
    flight = _flight_from_summary(noisy_run)
    for name in ("alpha", "bravo"):
        t_b_m = rig.agent(name).mocap.T_B_M
        assert np.linalg.norm(t_b_m[:3, 3]) > 0.02  # a real offset, so using it matters
        poses = [m.pose for _, m in topics[f"/mocap/{name}/pose"]]
        t_m = np.array([_stamp_ns(m) for _, m in topics[f"/mocap/{name}/pose"]])
        st = flight.state((t_m - EPOCH_NS) / NS)[name]
        p_w_m = st.position + st.rotation @ t_b_m[:3, 3]
        r_w_m = st.rotation @ t_b_m[:3, :3]
        meas_p = np.array([[p.position.x, p.position.y, p.position.z] for p in poses])
        meas_r = quat_to_matrix([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
                                 for p in poses])
        errs = np.linalg.norm(meas_p - p_w_m, axis=1)
        assert 1e-4 < np.median(errs) < 1e-3 and np.max(errs) < 2e-3  # sub-millimetre, not zero
        angles = rotation_error_deg(meas_r, r_w_m)
        assert 0.01 < np.median(angles) < 0.3
        # without T_B_M the poses would be centimetres off
        assert np.median(np.linalg.norm(meas_p - st.position, axis=1)) > 0.02


def test_noise_free_imu_in_the_mcap_is_exactly_the_truth(tmp_path):
    out = tmp_path / "clean"
    run_simulation(out, "figure8", 2, 2.0, seed=3, options=SimulationOptions(frames=False, noise_free=True))
    topics = _decode(out / "flight.mcap")
    truth = pd.read_parquet(out / "truth.parquet")
    for name in ("alpha", "bravo"):
        tr = truth[truth.agent == name].reset_index(drop=True)
        msgs = [m for _, m in topics[f"/{name}/imu/data"]]
        gyro = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in msgs])
        np.testing.assert_array_equal(gyro, tr[["wx", "wy", "wz"]].to_numpy())
        assert np.all(tr[["bgx", "bgy", "bgz", "bax", "bay", "baz"]].to_numpy() == 0)
        accel = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
                          for m in msgs])
        r_w_b = quat_to_matrix(tr[["qx", "qy", "qz", "qw"]].to_numpy())
        a_w = tr[["ax", "ay", "az"]].to_numpy() + [0, 0, 9.81]
        np.testing.assert_allclose(accel, np.einsum("nji,nj->ni", r_w_b, a_w), atol=1e-9)
        assert np.all(tr.t_ns.to_numpy() >= EPOCH_NS)


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("fmt", ["mcap", "asl"])
def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path, fmt):
    opts = SimulationOptions(frames=False, landmarks=3, clock_offsets=(0.0, 0.01))
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    run_simulation(a, "loops", 2, 2.0, seed=9, fmt=fmt, options=opts)
    run_simulation(b, "loops", 2, 2.0, seed=9, fmt=fmt, options=opts)
    run_simulation(c, "loops", 2, 2.0, seed=10, fmt=fmt, options=opts)
    da, db, dc = _digest(a), _digest(b), _digest(c)
    assert len(da) >= 8
    assert da == db
    assert da.keys() == dc.keys() and da != dc


def test_asl_folders_have_euroc_layout_and_load_with_the_rig(tmp_path):
    out = tmp_path / "asl"
    run_simulation(out, "hover", 3, 2.0, seed=2, fmt="asl", options=SimulationOptions(frames=False))
    rig = load_rig(out / "rig.yaml")
    assert rig.agent_names == ["alpha", "bravo", "charlie"]
    for name, agent in rig.agents.items():
        assert agent.source_kind == "asl"
        mav = out / name / "mav0"
        assert (mav / "imu0" / "data.csv").read_text().splitlines()[0] == EUROC_IMU_HEADER
        assert (mav / "cam0" / "data.csv").read_text().splitlines()[0] == EUROC_CAM_HEADER
        assert (mav / "vicon0" / "data.csv").read_text().splitlines()[0] == EUROC_VICON_HEADER
        imu = pd.read_csv(mav / "imu0" / "data.csv")
        assert len(imu) == 400 and imu.shape[1] == 7
        vicon = pd.read_csv(mav / "vicon0" / "data.csv")
        assert abs(len(vicon) - 240) <= 1 and vicon.shape[1] == 8
        assert not (mav / "state_groundtruth_estimate0").exists()
        assert agent.mocap.file == mav / "vicon0" / "data.csv" and agent.mocap.format == "euroc"
        assert (mav / "cam0" / "sensor.yaml").is_file()


def test_bad_arguments_exit_2_with_one_line_and_no_output(tmp_path):
    out = tmp_path / "out"
    cases = [
        (["--duration", "-1"], "--duration"),
        (["--duration", "0"], "--duration"),
        (["--scenario", "spiral"], "--scenario"),
        (["--agents", "1"], "--agents"),
    ]
    for args, fragment in cases:
        result = run_cli("simulate", "--out", out, "--no-frames", *args)
        assert_user_error(result, 2, fragment)
        assert len(result.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    result = run_cli("simulate", "--out", blocker / "out", "--no-frames", "--duration", "1")
    assert_user_error(result, 2, str(blocker))
    result = run_cli("simulate", "--out", blocker, "--no-frames", "--duration", "1")
    assert_user_error(result, 2, "--out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]
    assert blocker.read_text() == "not a folder"
    # a folder with other data is not overwritten
    other = tmp_path / "mine"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    assert_user_error(run_cli("simulate", "--out", other, "--no-frames", "--duration", "1"), 2, "not empty")
    assert [p.name for p in other.iterdir()] == ["keep.txt"]


def test_light_option_constants_match_the_simulator():
    from vifuse_cli.simulate import options, trajectory

    assert options.SCENARIOS == trajectory.SCENARIOS
    assert options.YAW_MODES == trajectory.YAW_MODES


def test_cli_writes_a_recording(tmp_path):
    out = tmp_path / "cli"
    result = run_cli("simulate", "--out", out, "--no-frames", "--duration", "1.5", "--seed", "4",
                     "--clock-offsets", "0,0.02", "--imu-rate", "400")
    assert result.returncode == 0, result.stderr
    assert load_rig(out / "rig.yaml").agent("alpha").imu.noise.update_rate == 400.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cli"]
    # a rerun replaces an earlier simulation in place
    run_simulation(out, duration=1.0, seed=4, options=SimulationOptions(frames=False))
    assert load_rig(out / "rig.yaml").clock == "common"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cli"]


@pytest.fixture(scope="module")
def framed_run(tmp_path_factory) -> Path:
    pytest.importorskip("vifuse_cli.simulate.render")
    out = tmp_path_factory.mktemp("simframes") / "run"
    run_simulation(out, "loops", 2, 3.0, seed=21, options=SimulationOptions(
        camera_rate=10.0, landmarks=4, noise_free=True, distortion="none", jpeg_quality=95,
        clock_offsets=(0.0, 0.011), timeshifts=(0.002,)))
    return out


def test_frames_are_jpeg_at_the_camera_rate_and_show_the_tags_where_they_project(framed_run):
    import cv2

    topics = _decode(framed_run / "flight.mcap")
    rig = load_rig(framed_run / "rig.yaml")
    flight = _flight_from_summary(framed_run)
    checked = 0
    for observer, target, offset, shift in (("alpha", "bravo", 0.0, 0.002), ("bravo", "alpha", 0.011, 0.002)):
        images = topics[f"/{observer}/camera/image_raw/compressed"]
        infos = topics[f"/{observer}/camera/camera_info"]
        assert len(images) == len(infos) == 30
        stamps = np.array([_stamp_ns(m) for _, m in images])
        np.testing.assert_array_equal(stamps, [_stamp_ns(m) for _, m in infos])
        rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / NS)
        assert abs(rate - 10.0) / 10.0 < 0.01
        cal = rig.agent(observer).camera.calibration
        fu, fv, pu, pv = cal.intrinsics
        tags_b = rig.agent(target).tags_b
        for _, msg in images:
            assert msg.format.endswith("jpeg compressed bgr8")
            image = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
            assert image.shape == (480, 640, 3)
            t_true = (_stamp_ns(msg) - EPOCH_NS) / NS - offset + shift  # the scene time of the frame
            states = flight.state(np.array([t_true]))
            obs, tgt = states[observer], states[target]
            r_w_c = obs.rotation[0] @ cal.R_B_C
            p_w_c = obs.position[0] + obs.rotation[0] @ cal.camera_centre_b
            for s in tags_b:
                pc = r_w_c.T @ (tgt.position[0] + tgt.rotation[0] @ s - p_w_c)
                if pc[2] < 0.5 or pc[2] > 6.0:
                    continue
                u, v = fu * pc[0] / pc[2] + pu, fv * pc[1] / pc[2] + pv
                if not (5 < u < 635 and 5 < v < 475):
                    continue
                b, g, r = image[int(v), int(u)].astype(int)  # pixel (row v, col u) holds (u, v) centre
                assert r > g + 50 and r > b + 50, (observer, t_true, u, v, (b, g, r))
                checked += 1
    assert checked > 20, checked


def test_frames_are_deterministic(tmp_path):
    pytest.importorskip("vifuse_cli.simulate.render")
    opts = SimulationOptions(camera_rate=5.0, landmarks=2, blur=0.01, t_static=0.2)
    a, b = tmp_path / "a", tmp_path / "b"
    run_simulation(a, "figure8", 2, 1.2, seed=8, options=opts)
    run_simulation(b, "figure8", 2, 1.2, seed=8, options=opts)
    assert _digest(a) == _digest(b)
    assert len(_decode(a / "flight.mcap")["/alpha/camera/image_raw/compressed"]) == 6


def test_landmarks_are_placed_where_every_camera_looks():
    from vifuse_cli.simulate.run import _camera_poses, _plan
    from vifuse_cli.simulate.sensors import visible_fraction

    plan = _plan("loops", 2, 8.0, 3, SimulationOptions(landmarks=4, frames=False))
    assert plan.landmarks_w.shape == (4, 3)
    t = np.arange(0.0, 8.0, 0.1)
    for s in plan.setups:
        r_w_c, p_w_c = _camera_poses(plan.flight.state(t)[s.name], s.calibration.T_cam_imu)
        in_view = np.array([visible_fraction(plan.landmarks_w, [(r_w_c[k:k + 1], p_w_c[k:k + 1])],
                                             s.calibration).sum() for k in range(len(t))])
        assert np.mean(in_view >= 1) > 0.9, s.name


def test_imu_noise_from_a_kalibr_file_and_equidistant_cameras(tmp_path):
    kalibr = tmp_path / "imu.yaml"
    kalibr.write_text("imu0:\n  gyroscope_noise_density: 0.001\n  gyroscope_random_walk: 0.0001\n"
                      "  accelerometer_noise_density: 0.01\n  accelerometer_random_walk: 0.002\n"
                      "  update_rate: 100.0\n")
    out = tmp_path / "run"
    run_simulation(out, "loops", 3, 1.0, seed=1, options=SimulationOptions(
        frames=False, imu_yaml=kalibr, imu_rate=250.0, distortion="equidistant"))
    rig = load_rig(out / "rig.yaml")
    for agent in rig.agents.values():
        noise = agent.imu.noise
        assert (noise.gyroscope_noise_density, noise.accelerometer_random_walk) == (0.001, 0.002)
        assert noise.update_rate == 250.0  # the simulated rate, written back into the Kalibr file
        cal = load_kalibr_camchain(out / f"{agent.name}-camchain.yaml")
        assert cal.distortion_model == "equidistant" and len(cal.distortion) == 4
    truth = pd.read_parquet(out / "truth.parquet")
    assert sorted(truth.agent.unique()) == ["alpha", "bravo", "charlie"]
    assert (truth.groupby("agent").size() == 250).all()
    assert_user_error(run_cli("simulate", "--out", tmp_path / "x", "--imu-yaml", tmp_path / "missing.yaml"),
                      2, "--imu-yaml")


@pytest.mark.parametrize("noise_free", [True, False])
def test_bearings_csv_are_the_true_directions_on_the_imu_clock(tmp_path, noise_free):
    out = tmp_path / "b"
    run_simulation(out, "loops", 2, 3.0, seed=12, options=SimulationOptions(
        frames=False, bearings=True, landmarks=4, noise_free=noise_free, clock_offsets=(0.0, 0.02),
        timeshifts=(0.003,)))
    rig = load_rig(out / "rig.yaml")
    assert rig.bearings == out / "bearings.csv"
    rows = pd.read_csv(rig.bearings)
    assert list(rows.columns) == ["t_ns", "observer", "target", "bx", "by", "bz", "sigma_rad"]
    flight = _flight_from_summary(out)
    offsets = {"alpha": 0.0, "bravo": 0.02}
    errors = []
    for (observer, target), group in rows.groupby(["observer", "target"]):
        t_true = (group.t_ns.to_numpy() - EPOCH_NS) / NS - offsets[observer]  # t_ns is on the IMU clock
        states = flight.state(t_true)
        obs = states[observer]
        if target.startswith("landmark:"):
            goal = np.broadcast_to(rig.landmarks_w[int(target.split(":")[1])], (len(group), 3))
        else:
            goal = states[target].position
        ray = np.einsum("nji,nj->ni", obs.rotation, goal - obs.position)  # from the body origin (no camera)
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        b = group[["bx", "by", "bz"]].to_numpy()
        errors.append(np.arccos(np.clip(np.sum(ray * b, axis=1), -1, 1)))
    errors = np.concatenate(errors)
    assert len(errors) > 200 and set(rows.observer) == {"alpha", "bravo"}
    assert {"alpha", "bravo"} <= set(rows.target) and rows.target.str.startswith("landmark:").any()
    sigma = 0.5 / 450.0
    np.testing.assert_allclose(rows.sigma_rad, sigma)
    if noise_free:
        assert errors.max() < 1e-7
    else:  # 2-D isotropic noise: the angle is Rayleigh, RMS sqrt(2) sigma
        assert 0.9 < np.sqrt(np.mean(errors**2)) / (np.sqrt(2) * sigma) < 1.1


def test_camera_delays_and_unsynced_cameras(tmp_path):
    def capture_times(options):
        out = tmp_path / f"run{len(list(tmp_path.iterdir()))}"
        run_simulation(out, "loops", 2, 1.0, seed=3, options=options)
        topics = _decode(out / "flight.mcap")
        return [np.array([_stamp_ns(m) for _, m in topics[f"/{a}/camera/camera_info"]]) for a in ("alpha", "bravo")]

    a, b = capture_times(SimulationOptions(frames=False, camera_delays=(0.0, 0.015)))
    n = min(len(a), len(b))
    np.testing.assert_array_equal((b[:n] - a[:n]) % round(NS / 30), 15_000_000)  # bravo 15 ms after a trigger
    a, b = capture_times(SimulationOptions(frames=False, synced_cameras=False))
    assert not np.array_equal(a[: min(len(a), len(b))], b[: min(len(a), len(b))])
    with pytest.raises(UsageError, match="--camera-delays"):
        run_simulation(tmp_path / "bad", options=SimulationOptions(camera_delays=(0.0, 0.05)))
