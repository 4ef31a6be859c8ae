"""Round trip against ``vifuse simulate``: what the simulator wrote comes back exactly from ``ingest``.

The reference values are read back independently of our readers: the MCAP with mcap_ros2's generic
decoder (``iter_decoded_messages``), the ASL folder with Python's ``csv`` + ``float``, the frames as
the files' bytes; time stamps are also checked against the simulator's ``truth.parquet``.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vifuse_cli.io.ingest import ingest
from vifuse_cli.io.mcap_reader import McapFile

simulate = pytest.importorskip("vifuse_cli.simulate")


def bits(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)


def _simulate(out: Path, fmt: str) -> Path:
    opts = simulate.SimulationOptions(width=96, height=72, focal=70.0, camera_rate=10.0, t_static=0.3)
    simulate.run_simulation(out, "loops", 2, 1.0, 3, fmt, opts)
    return out


@pytest.fixture(scope="module")
def sim_mcap(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    sim = _simulate(root / "sim", "mcap")
    ingest(sim / "rig.yaml", root / "out")
    return sim, root / "out"


@pytest.fixture(scope="module")
def sim_asl(tmp_path_factory):
    root = tmp_path_factory.mktemp("simasl")
    sim = _simulate(root / "sim", "asl")
    ingest(sim / "rig.yaml", root / "out")
    return sim, root / "out"


def _stamp(h) -> int:
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


def test_simulated_mcap_round_trip(sim_mcap):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    sim, out = sim_mcap
    ref: dict[str, list] = {}
    with (sim / "flight.mcap").open("rb") as fh:
        for _, ch, msg, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            ref.setdefault(ch.topic, []).append((msg.log_time, m))
    imu = pd.read_parquet(out / "imu.parquet")
    mocap = pd.read_parquet(out / "mocap.parquet")
    frames = pd.read_parquet(out / "frames.parquet")
    truth = pd.read_parquet(sim / "truth.parquet")
    for a in ("alpha", "bravo"):
        exp = sorted(ref[f"/{a}/imu/data"], key=lambda x: _stamp(x[1].header))
        got = imu[imu.agent == a]
        assert got.t_ns.tolist() == [_stamp(m.header) for _, m in exp]
        assert got.log_t_ns.tolist() == [lt for lt, _ in exp]
        g = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for _, m in exp])
        f = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for _, m in exp])
        assert np.array_equal(bits(got[["gx", "gy", "gz"]].to_numpy()), bits(g))
        assert np.array_equal(bits(got[["ax", "ay", "az"]].to_numpy()), bits(f))
        assert got.t_ns.tolist() == truth[truth.agent == a].t_ns.tolist()  # common clock: IMU stamps = truth
        exp = sorted(ref[f"/mocap/{a}/pose"], key=lambda x: _stamp(x[1].header))
        gm = mocap[mocap.agent == a]
        assert gm.t_ns.tolist() == [_stamp(m.header) for _, m in exp]
        p = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in exp])
        q = np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w] for _, m in exp])
        assert np.array_equal(bits(gm[["px", "py", "pz"]].to_numpy()), bits(p))
        assert np.array_equal(bits(gm[["qx", "qy", "qz", "qw"]].to_numpy()), bits(q))
        exp = sorted(ref[f"/{a}/camera/image_raw/compressed"], key=lambda x: _stamp(x[1].header))
        gf = frames[frames.agent == a]
        assert gf.t_ns.tolist() == [_stamp(m.header) for _, m in exp]
        assert [bytes(d) for d in gf.data] == [bytes(m.data) for _, m in exp]
        assert set(gf.width) == {96} and set(gf.height) == {72}
    counts = McapFile(sim / "flight.mcap").report.summary_counts
    m = json.loads((out / "manifest.json").read_text())
    for a in ("alpha", "bravo"):
        assert m["rows"]["imu"][a] == counts[f"/{a}/imu/data"]
        assert m["rows"]["mocap"][a] == counts[f"/mocap/{a}/pose"]
        assert m["rows"]["frames"][a] == counts[f"/{a}/camera/image_raw/compressed"]
        assert m["repaired"]["repeated_camera_info_merged"][f"{a}/camera_info"] + 1 == counts[f"/{a}/camera/camera_info"]
    assert m["left_out"] == {}


def _csv_rows(path: Path) -> list[list[str]]:
    with path.open(newline="") as fh:
        return [r for r in csv.reader(fh)][1:]


def test_simulated_asl_round_trip(sim_asl):
    sim, out = sim_asl
    imu = pd.read_parquet(out / "imu.parquet")
    mocap = pd.read_parquet(out / "mocap.parquet")
    frames = pd.read_parquet(out / "frames.parquet")
    truth = pd.read_parquet(sim / "truth.parquet")
    for a in ("alpha", "bravo"):
        rows = _csv_rows(sim / a / "mav0" / "imu0" / "data.csv")
        got = imu[imu.agent == a]
        assert got.t_ns.tolist() == [int(r[0]) for r in rows]
        assert got.t_ns.tolist() == truth[truth.agent == a].t_ns.tolist()
        ref = np.array([[float(x) for x in r[1:7]] for r in rows])
        assert np.array_equal(bits(got[["gx", "gy", "gz", "ax", "ay", "az"]].to_numpy()), bits(ref))
        rows = _csv_rows(sim / a / "mav0" / "vicon0" / "data.csv")
        gm = mocap[mocap.agent == a]
        assert gm.t_ns.tolist() == [int(r[0]) for r in rows]
        ref = np.array([[float(x) for x in r[1:8]] for r in rows])  # p xyz, q w x y z
        assert np.array_equal(bits(gm[["px", "py", "pz"]].to_numpy()), bits(ref[:, :3]))
        assert np.array_equal(bits(gm[["qx", "qy", "qz", "qw"]].to_numpy()), bits(ref[:, [4, 5, 6, 3]]))
        rows = _csv_rows(sim / a / "mav0" / "cam0" / "data.csv")
        gf = frames[frames.agent == a]
        assert gf.t_ns.tolist() == [int(r[0]) for r in rows]
        assert [bytes(d) for d in gf.data] == [(sim / a / "mav0" / "cam0" / "data" / r[1]).read_bytes() for r in rows]
    m = json.loads((out / "manifest.json").read_text())
    assert m["left_out"] == {}
