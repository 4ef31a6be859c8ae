"""`vifuse ingest` on EuRoC/ASL folders, CSV logs, image folders, Motive exports and external bearings."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import assert_user_error, run_cli  # noqa: E402
from test_ingest_fixtures import (  # noqa: E402
    IMU_YAML,
    T0,
    assert_intact,
    camchain_doc,
    fmt,
    make_asl_folder,
    png,
    previous_dataset,
    random_quats,
    write_motive_csv,
    write_yaml,
)

from vifuse_cli.io.asl import IMU_HEADER, quat_multiply, read_imu_csv, timestamp_from_name, y_up_to_z_up  # noqa: E402
from vifuse_cli.io.ingest import ingest  # noqa: E402
from vifuse_cli.io.rig import load_rig  # noqa: E402
from vifuse_cli.io.store import read_table  # noqa: E402


def bits(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def _rig(folder: Path, agents: dict, **extra) -> Path:
    return write_yaml(folder / "rig.yaml", {"vifuse_rig": 1, "agents": agents, **extra})


@pytest.fixture(scope="module")
def asl(tmp_path_factory):
    root = tmp_path_factory.mktemp("asl")
    truth = {
        "alpha": make_asl_folder(root / "alpha", seed=1),
        "bravo": make_asl_folder(root / "bravo", seed=2, mocap="vicon"),
    }
    rig = _rig(root, {a: {"source": a, "imu": {}, "camera": {}, "mocap": {}} for a in truth})
    out = root / "out"
    ingest(rig, out)
    return root, truth, out


def test_asl_round_trip_is_exact(asl):
    _, truth, out = asl
    imu = pd.read_parquet(out / "imu.parquet")
    mocap = pd.read_parquet(out / "mocap.parquet")
    frames = pd.read_parquet(out / "frames.parquet")
    for a, tr in truth.items():
        t, g, acc = tr["imu"]
        got = imu[imu.agent == a]
        assert got.t_ns.tolist() == t.tolist()
        assert np.array_equal(bits(got[["gx", "gy", "gz"]].to_numpy()), bits(g))
        assert np.array_equal(bits(got[["ax", "ay", "az"]].to_numpy()), bits(acc))
        assert got.log_t_ns.isna().all()
        tg, p, q = tr["mocap"]
        gm = mocap[mocap.agent == a]
        assert gm.t_ns.tolist() == tg.tolist()
        assert np.array_equal(bits(gm[["px", "py", "pz"]].to_numpy()), bits(p))
        assert np.array_equal(bits(gm[["qx", "qy", "qz", "qw"]].to_numpy()), bits(q))  # w-first -> xyzw
        gf = frames[frames.agent == a]
        assert gf.t_ns.tolist() == [t for t, _ in tr["frames"]]
        assert [bytes(b) for b in gf.data] == [d for _, d in tr["frames"]]
        assert set(gf.encoding) == {"png"} and set(gf.width) == {64} and set(gf.height) == {48}
    m = manifest(out)
    assert m["left_out"] == {} and m["rows"]["imu"] == {"alpha": 400, "bravo": 400}


def test_asl_calibration_from_sensor_yaml(asl):
    root, truth, out = asl
    rig = load_rig(out / "rig.yaml")
    cal = rig.agents["alpha"].camera.calibration
    assert cal.intrinsics == (458.654, 457.296, 367.215, 248.375)
    assert cal.distortion_model == "radtan"
    np.testing.assert_allclose(
        cal.T_cam_imu @ truth["alpha"]["T_B_C"], np.eye(4), atol=1e-12
    )  # T_C_B = T_B_C^-1
    assert rig.agents["alpha"].imu.noise.gyroscope_noise_density == 1.6968e-04
    np.testing.assert_array_equal(rig.agents["alpha"].mocap.T_B_M, np.eye(4))  # ground truth: pose of B
    t_b_m = rig.agents["bravo"].mocap.T_B_M  # vicon0: vicon body in B from vicon0/sensor.yaml
    np.testing.assert_array_equal(t_b_m[:3, 3], [0.07, 0.0, -0.02])
    ci = read_table(out, "camera_info").to_pandas()
    assert ci.source[0].endswith("cam0/sensor.yaml")


def test_euroc_header_must_match(tmp_path):
    make_asl_folder(tmp_path / "a", n_imu=5, n_cam=1, n_gt=3)
    csv = tmp_path / "a" / "mav0" / "imu0" / "data.csv"
    csv.write_text(csv.read_text().replace("w_RS_S_x", "gyro_x"))
    rig = _rig(tmp_path, {"a": {"source": "a", "imu": {}}})
    before = previous_dataset(tmp_path / "out")
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, str(csv), "line 1", "expected the EuRoC header")
    assert_intact(tmp_path / "out", before)


def test_bad_csv_cell_names_file(tmp_path):
    make_asl_folder(tmp_path / "a", n_imu=5, n_cam=1, n_gt=3)
    csv = tmp_path / "a" / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines[3] = lines[3].replace(",", ",abc", 1)
    csv.write_text("\n".join(lines) + "\n")
    rig = _rig(tmp_path, {"a": {"source": "a", "imu": {}}})
    before = previous_dataset(tmp_path / "out")
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, str(csv), "line 4", "column w_RS_S_x", "is not a number")
    assert_intact(tmp_path / "out", before)


def test_csv_imu_is_fast_path_exact_for_awkward_floats(tmp_path):
    rng = np.random.default_rng(5)
    n = 2000
    vals = rng.normal(size=(n, 6)) * 10.0 ** rng.integers(-300, 300, size=(n, 6))
    vals[0] = [0.0, -0.0, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, 0.1]
    t = T0 + np.arange(n, dtype=np.int64)
    path = tmp_path / "imu.csv"
    with path.open("w") as fh:
        fh.write(IMU_HEADER + "\n")
        for i in range(n):
            fh.write(",".join([str(t[i]), *map(fmt, vals[i])]) + "\n")
    blocks = list(read_imu_csv(path))
    got_t = np.concatenate([b.t_ns for b in blocks])
    got = np.concatenate([np.hstack([b.gyro, b.accel]) for b in blocks])
    assert got_t.tolist() == t.tolist()
    assert np.array_equal(bits(got), bits(vals))


def test_csv_sources_motive_and_image_folder(tmp_path):
    rng = np.random.default_rng(9)
    (tmp_path / "logs" / "images").mkdir(parents=True)
    t = T0 + np.arange(100, dtype=np.int64) * 5_000_000
    g, a = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    with (tmp_path / "logs" / "imu.csv").open("w") as fh:
        fh.write(IMU_HEADER + "\n")
        for i in range(100):
            fh.write(",".join([str(t[i]), *map(fmt, g[i]), *map(fmt, a[i])]) + "\n")
    stamps = [T0 + 7, T0 + 100_000_000]
    (tmp_path / "logs" / "images" / f"{stamps[0]}.png").write_bytes(png(1))
    (tmp_path / "logs" / "images" / "1700000000.100000000.png").write_bytes(png(2))  # seconds.fraction
    (tmp_path / "logs" / "images" / "notes.png").write_bytes(png(3))
    (tmp_path / "logs" / "images" / f"{T0 + 5}.jpg").write_bytes(b"garbage")
    n = 30
    sec = np.round(np.arange(n) / 120.0, 6)  # Motive writes 6 decimals
    q = random_quats(rng, n)
    p = rng.normal(size=(n, 3)) * 1000
    q[4] = np.nan  # not tracked in frame 4
    write_motive_csv(
        tmp_path / "logs" / "take.csv", {"drone1": (q, p), "other": (q, p)}, sec, units="Millimeters"
    )
    write_yaml(tmp_path / "cam.yaml", camchain_doc())
    write_yaml(tmp_path / "imu.yaml", IMU_YAML)
    rig = _rig(
        tmp_path,
        {
            "solo": {
                "source": "logs",
                "imu": {"file": "logs/imu.csv", "kalibr": "imu.yaml"},
                "camera": {"folder": "logs/images", "camchain": "cam.yaml"},
                "mocap": {"file": "logs/take.csv", "rigid_body": "drone1"},
            }
        },
    )
    out = tmp_path / "out"
    ingest(rig, out)
    imu = pd.read_parquet(out / "imu.parquet")
    assert np.array_equal(bits(imu[["gx", "gy", "gz"]].to_numpy()), bits(g))
    frames = pd.read_parquet(out / "frames.parquet")
    assert frames.t_ns.tolist() == stamps
    mocap = pd.read_parquet(out / "mocap.parquet")
    keep = np.arange(n) != 4
    assert mocap.t_ns.tolist() == np.round(sec[keep] * 1e9).astype(np.int64).tolist()
    p_z, q_z = y_up_to_z_up(p[keep] * 1e-3, q[keep])
    np.testing.assert_array_equal(mocap[["px", "py", "pz"]].to_numpy(), p_z)
    np.testing.assert_array_equal(mocap[["qx", "qy", "qz", "qw"]].to_numpy(), q_z)
    m = manifest(out)
    assert m["left_out"]["tracking_lost"] == {"solo/mocap": 1}
    assert m["left_out"]["not_timestamp_named"] == {"solo/cam0": 1}
    assert m["left_out"]["undecodable_image"] == {"solo/cam0": 1}
    assert load_rig(out / "rig.yaml").agents["solo"].mocap.format == "motive"


def test_motive_y_up_conversion_is_a_proper_rotation():
    # a point 1 m up in Motive (Y up) is 1 m up in W (z up); Motive +Z (toward the viewer) is W -y
    p, q = y_up_to_z_up(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), np.array([[0, 0, 0, 1.0]] * 2))
    np.testing.assert_allclose(p, [[0, 0, 1], [0, -1, 0]])
    from vifuse_cli.geometry import quat_to_matrix

    r = quat_to_matrix(q[0])
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    # rotation composition agrees with rotating the position
    qb = random_quats(np.random.default_rng(0), 5)
    _, qz = y_up_to_z_up(np.zeros((5, 3)), qb)
    for a, b in zip(qb, qz, strict=True):
        np.testing.assert_allclose(quat_to_matrix(b), quat_to_matrix(q[0]) @ quat_to_matrix(a), atol=1e-12)
    np.testing.assert_allclose(quat_multiply(q[0], [0, 0, 0, 1.0]), q[0])


def test_motive_missing_body_lists_bodies(tmp_path):
    q = random_quats(np.random.default_rng(1), 3)
    write_motive_csv(tmp_path / "take.csv", {"b1": (q, q[:, :3]), "b2": (q, q[:, :3])}, np.arange(3) / 100)
    make_asl_folder(tmp_path / "a", n_imu=5, n_cam=1, n_gt=3)
    rig = _rig(
        tmp_path, {"a": {"source": "a", "imu": {}, "mocap": {"file": "take.csv", "rigid_body": "drone"}}}
    )
    before = previous_dataset(tmp_path / "out")
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, "take.csv", "rigid body 'drone'", "b1, b2")
    assert_intact(tmp_path / "out", before)


def test_timestamp_names():
    assert timestamp_from_name("1403636579763555584") == 1403636579763555584
    assert timestamp_from_name("1403636579.76") == 1403636579760000000
    assert timestamp_from_name("frame_001") is None


def test_external_bearings(tmp_path):
    make_asl_folder(tmp_path / "a", n_imu=5, n_cam=1, n_gt=3)
    make_asl_folder(tmp_path / "b", n_imu=5, n_cam=1, n_gt=3)
    rows = [
        "t_ns,observer,target,bx,by,bz,sigma_rad",
        f"{T0 + 20},a,b,0.6,0.0,0.8,0.001",
        f"{T0 + 10},a,b,0.0,0.0,2.0,0.002",  # not unit: renormalized
        f"{T0 + 10},a,b,1.0,0.0,0.0,0.002",  # duplicate key: left out
        f"{T0 + 10},b,landmark:3,0.0,1.0,0.0,0.003",
        f"{T0 + 30},b,a,nan,0.0,1.0,0.003",
        f"{T0 + 40},b,a,0.0,0.0,0.0,0.003",
    ]
    (tmp_path / "bear.csv").write_text("\n".join(rows) + "\n")
    rig = _rig(
        tmp_path, {"a": {"source": "a", "imu": {}}, "b": {"source": "b", "imu": {}}}, bearings="bear.csv"
    )
    out = tmp_path / "out"
    ingest(rig, out)
    b = read_table(out, "bearings").to_pandas()
    assert b.observer.tolist() == ["a", "a", "b"]
    assert b.t_ns.tolist() == [T0 + 10, T0 + 20, T0 + 10]
    assert b.target.tolist() == ["b", "b", "landmark:3"]
    np.testing.assert_array_equal(b[["bx", "by", "bz"]].to_numpy(), [[0, 0, 1], [0.6, 0, 0.8], [0, 1, 0]])
    assert set(b["mode"]) == {"external"} and set(b.camera) == {"external"} and set(b.status) == {"ok"}
    m = manifest(out)
    assert m["left_out"]["duplicate_timestamp"] == {"bearings": 1}
    assert m["left_out"]["nan_or_inf"] == {"bearings": 1}
    assert m["left_out"]["zero_vector"] == {"bearings": 1}
    assert m["repaired"]["renormalized"] == {"bearings": 1}
    assert m["rows"]["bearings"] == {"a": 2, "b": 1}


def test_bearings_unknown_observer_names_line(tmp_path):
    make_asl_folder(tmp_path / "a", n_imu=5, n_cam=1, n_gt=3)
    (tmp_path / "bear.csv").write_text(f"t_ns,observer,target,bx,by,bz,sigma_rad\n{T0},a,zed,0,0,1,0.01\n")
    out = tmp_path / "out"
    before = previous_dataset(out)
    rig = _rig(tmp_path, {"a": {"source": "a", "imu": {}}}, bearings="bear.csv")
    r = run_cli("ingest", rig, "--out", out)
    assert_user_error(r, 3, "bear.csv", "line 2", "'zed'")
    assert_intact(out, before)


def test_missing_image_file_counted(tmp_path):
    make_asl_folder(tmp_path / "a", n_imu=5, n_cam=3, n_gt=3)
    img = sorted((tmp_path / "a" / "mav0" / "cam0" / "data").iterdir())[1]
    img.unlink()
    rig = _rig(tmp_path, {"a": {"source": "a", "imu": {}, "camera": {}}})
    ingest(rig, tmp_path / "out")
    m = manifest(tmp_path / "out")
    assert m["left_out"]["missing_image_file"] == {"a/cam0": 1}
    assert m["rows"]["frames"] == {"a": 2}
