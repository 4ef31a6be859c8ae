"""`vifuse ingest` on ROS 2 MCAP recordings: exact round trip, lossless accounting, faults."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).parent))
from conftest import assert_user_error, run_cli  # noqa: E402
from test_ingest_fixtures import (  # noqa: E402
    AGENTS,
    T0,
    assert_intact,
    jpeg,
    make_mcap_recording,
    previous_dataset,
    write_yaml,
)

from vifuse_cli.io import ros2_msgs as R  # noqa: E402
from vifuse_cli.io.ingest import ingest  # noqa: E402
from vifuse_cli.io.mcap_reader import McapFile  # noqa: E402
from vifuse_cli.io.rig import load_rig  # noqa: E402
from vifuse_cli.io.store import read_table  # noqa: E402
from vifuse_cli.schemas import load_json_schema  # noqa: E402


def bits(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mcap")
    rig, truth = make_mcap_recording(folder)
    out = folder / "out"
    ingest(rig, out)
    return folder, rig, truth, out


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def test_round_trip_is_exact(recording):
    _, _, truth, out = recording
    imu = pd.read_parquet(out / "imu.parquet")
    mocap = pd.read_parquet(out / "mocap.parquet")
    frames = pd.read_parquet(out / "frames.parquet")
    for a in AGENTS:
        got = imu[imu.agent == a].sort_values("t_ns")
        exp = truth.imu[a]
        assert got.t_ns.to_numpy().tolist() == exp["t_ns"].tolist()
        assert got.log_t_ns.to_numpy().tolist() == exp["log_t_ns"].tolist()
        assert np.array_equal(bits(got[["gx", "gy", "gz"]].to_numpy()), bits(exp["gyro"]))
        assert np.array_equal(bits(got[["ax", "ay", "az"]].to_numpy()), bits(exp["accel"]))
        gm = mocap[mocap.agent == a].sort_values("t_ns")
        em = truth.mocap[a]
        assert gm.t_ns.tolist() == em["t_ns"].tolist()
        assert np.array_equal(bits(gm[["px", "py", "pz"]].to_numpy()), bits(em["p"]))
        assert np.array_equal(bits(gm[["qx", "qy", "qz", "qw"]].to_numpy()), bits(em["q"]))
        gf = frames[frames.agent == a].sort_values("t_ns")
        assert gf.t_ns.tolist() == [t for t, _ in truth.frames[a]]
        assert [bytes(b) for b in gf.data] == [d for _, d in truth.frames[a]]
        assert set(gf.encoding) == {"jpeg"} and set(gf.width) == {64} and set(gf.height) == {48}
        assert set(gf.camera) == {"cam0"}


def test_row_counts_equal_summary_counts_and_manifest_is_valid(recording):
    folder, _, _, out = recording
    f = McapFile(folder / "flight.mcap")
    counts = f.report.summary_counts
    m = manifest(out)
    jsonschema.validate(m, load_json_schema("manifest"))
    for a in AGENTS:
        assert m["rows"]["imu"][a] == counts[f"/{a}/imu/data"]
        assert m["rows"]["mocap"][a] == counts[f"/mocap/{a}/pose"]
        assert m["rows"]["frames"][a] == counts[f"/{a}/camera/image_raw/compressed"]
        assert m["streams"][f"{a}/imu"]["t_min_ns"] == T0 + AGENTS.index(a) * 777
    assert m["left_out"] == {"unknown_topic": {"/tf_static_like": 7}}
    inp = m["inputs"][0]
    assert inp["kind"] == "mcap" and inp["size"] == (folder / "flight.mcap").stat().st_size
    import hashlib

    assert inp["sha256"] == hashlib.sha256((folder / "flight.mcap").read_bytes()).hexdigest()
    # lossless: every message of the file is in a table or counted
    total_rows = sum(sum(v.values()) for k, v in m["rows"].items() if k != "camera_info")
    assert total_rows + 7 == sum(counts.values())


def test_tables_are_partitioned_and_typed_and_rig_reloads(recording):
    folder, _, _, out = recording
    assert (out / "imu.parquet" / "agent=alpha").is_dir()
    assert (out / "frames.parquet" / "agent=bravo").is_dir()
    rig = load_rig(out / "rig.yaml")
    assert rig.agents["alpha"].source == folder / "flight.mcap"
    assert rig.agents["bravo"].camera.calibration.intrinsics[0] == 301.0
    assert rig.agents["alpha"].camera.camchain.parent == out / "calibration"
    ci = read_table(out, "camera_info").to_pandas()
    assert ci.agent.tolist() == ["alpha", "bravo"]
    assert ci.intrinsics[0].tolist() == [300.0, 301.0, 160.0, 120.0]
    assert ci.timeshift_cam_imu.tolist() == [0.0015, 0.0015]
    assert not (out / ".scratch").exists()


def test_same_inputs_give_identical_tables(recording, tmp_path):
    _, rig, _, out = recording
    out2 = tmp_path / "again"
    ingest(rig, out2)
    files = sorted(p.relative_to(out) for p in out.rglob("*.parquet") if p.is_file())
    assert files
    for rel in files:
        assert (out / rel).read_bytes() == (out2 / rel).read_bytes(), rel


def _write_messages(path: Path, msgs):
    with R.McapRecorder(path, chunk_size=4096) as rec:
        for topic, ty, msg, log_t in msgs:
            rec.write(topic, ty, msg, log_t)


def _rig(folder: Path, agents: dict) -> Path:
    return write_yaml(folder / "rig.yaml", {"vifuse_rig": 1, "agents": agents})


def test_out_of_order_sorted_duplicates_nan_and_bad_images_counted(tmp_path):
    rng = np.random.default_rng(3)
    t = T0 + np.arange(50, dtype=np.int64) * 5_000_000
    order = rng.permutation(50)
    msgs = []
    for k, i in enumerate(order):
        g = [np.nan, 0, 0] if i == 7 else [i, 0.5, -1]
        msgs.append(("/imu", R.IMU, R.imu_message(t[i], g, [0, 0, 9.81]), T0 + k))
    msgs.append(
        ("/imu", R.IMU, R.imu_message(t[3], [99, 99, 99], [0, 0, 9.81]), T0 + 100)
    )  # duplicate, later
    for i in range(6):
        data = jpeg(i) if i != 2 else b"not an image"
        msgs.append(("/cam", R.COMPRESSED_IMAGE, R.compressed_image_message(T0 + (5 - i) * 10, data), T0 + i))
    _write_messages(tmp_path / "f.mcap", msgs)
    write_yaml(tmp_path / "cam.yaml", {"cam0": {"intrinsics": [100, 100, 32, 24], "resolution": [64, 48]}})
    rig = _rig(
        tmp_path,
        {
            "solo": {
                "source": "f.mcap",
                "imu": {"topic": "/imu"},
                "camera": {"topic": "/cam", "camchain": "cam.yaml"},
            }
        },
    )
    out = tmp_path / "out"
    ingest(rig, out)
    imu = pd.read_parquet(out / "imu.parquet")
    assert imu.t_ns.is_monotonic_increasing
    assert len(imu) == 49  # 51 messages: one NaN and one duplicate left out
    assert imu[imu.t_ns == t[3]].gx.tolist() == [3.0]  # the first in file order is kept
    m = manifest(out)
    assert m["left_out"]["nan_or_inf"] == {"solo/imu": 1}
    assert m["left_out"]["duplicate_timestamp"] == {"solo/imu": 1}
    assert m["left_out"]["undecodable_image"] == {"solo/cam0": 1}
    assert m["repaired"]["out_of_order_sorted"]["solo/imu"] > 0
    frames = pd.read_parquet(out / "frames.parquet")
    assert frames.t_ns.tolist() == sorted(T0 + (5 - i) * 10 for i in range(6) if i != 2)
    st = m["streams"]["solo/imu"]
    assert st["received"] == 51 and st["rows"] == 49


def test_camera_info_fallback_and_shared_transform_topic(tmp_path):
    msgs = []
    for i in range(20):
        tt = T0 + i * 10_000_000
        msgs.append(("/a/imu", R.IMU, R.imu_message(tt, [0, 0, 0], [0, 0, 9.81]), tt))
        for name, x in (("a", 1.0), ("b", 2.0)):
            msgs.append(
                (
                    "/mocap/tf",
                    R.TRANSFORM_STAMPED,
                    R.transform_stamped_message(tt, [x, i, 0], [0, 0, 0, 1], name),
                    tt,
                )
            )
        msgs.append(("/b/imu", R.IMU, R.imu_message(tt, [0, 0, 0], [0, 0, 9.81]), tt))
    msgs.append(
        ("/mocap/tf", R.TRANSFORM_STAMPED, R.transform_stamped_message(T0, [0, 0, 0], [0, 0, 0, 1], "c"), T0)
    )
    for i in range(3):
        tt = T0 + i * 50_000_000
        msgs.append(
            ("/a/cam/image_raw", R.IMAGE, R.image_message(tt, np.full((48, 64, 3), i, np.uint8), "rgb8"), tt)
        )
        msgs.append(
            (
                "/a/cam/camera_info",
                R.CAMERA_INFO,
                R.camera_info_message(
                    tt,
                    64,
                    48,
                    [[200, 0, 31.5], [0, 201, 23.5], [0, 0, 1]],
                    "plumb_bob",
                    [0.1, -0.02, 0.001, 0.002, 0.0],
                ),
                tt,
            )
        )
    _write_messages(tmp_path / "f.mcap", msgs)
    rig = _rig(
        tmp_path,
        {
            "a": {
                "source": "f.mcap",
                "imu": {"topic": "/a/imu"},
                "camera": {"topic": "/a/cam/image_raw"},
                "mocap": {"topic": "/mocap/tf"},
            },
            "b": {"source": "f.mcap", "imu": {"topic": "/b/imu"}, "mocap": {"topic": "/mocap/tf"}},
        },
    )
    out = tmp_path / "out"
    ingest(rig, out)
    mocap = pd.read_parquet(out / "mocap.parquet")
    assert mocap[mocap.agent == "a"].px.unique().tolist() == [1.0]
    assert mocap[mocap.agent == "b"].px.unique().tolist() == [2.0]
    assert len(mocap) == 40
    ci = read_table(out, "camera_info").to_pylist()
    assert ci[0]["intrinsics"] == [200.0, 201.0, 31.5, 23.5]
    assert ci[0]["distortion"] == [0.1, -0.02, 0.001, 0.002]
    assert ci[0]["source"] == "sensor_msgs/msg/CameraInfo"
    m = manifest(out)
    assert m["left_out"]["unknown_topic"] == {"/mocap/tf child_frame_id=c": 1}
    assert m["repaired"]["repeated_camera_info_merged"] == {"a/camera_info": 2}
    assert any("T_cam_imu = identity" in w for w in m["warnings"])
    frames = pd.read_parquet(out / "frames.parquet")
    assert frames.encoding.tolist() == ["rgb8"] * 3 and frames.width.tolist() == [64] * 3
    assert bytes(frames.data[2]) == np.full((48, 64, 3), 2, np.uint8).tobytes()
    assert load_rig(out / "rig.yaml").agents["a"].camera.calibration.intrinsics[0] == 200.0


# ------------------------------------------------------------------------------------------- faults


@pytest.fixture
def small(tmp_path):
    """A small two-agent recording and a good previous dataset in OUT."""
    rig, truth = make_mcap_recording(tmp_path / "rec", seconds=0.5, chunk_size=8 * 1024)
    out = tmp_path / "out"
    ingest(rig, out)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    return tmp_path / "rec", rig, out, before


def test_missing_topic_lists_the_file_topics(small):
    rec, rig, out, before = small
    doc = yaml.safe_load(rig.read_text())
    doc["agents"]["bravo"]["imu"]["topic"] = "/bravo/imu"
    write_yaml(rig, doc)
    r = run_cli("ingest", rig, "--out", out)
    assert_user_error(
        r,
        3,
        "/bravo/imu",
        "agents.bravo.imu.topic",
        "/alpha/imu/data (sensor_msgs/msg/Imu)",
        "/mocap/bravo/pose (geometry_msgs/msg/PoseStamped)",
    )
    assert_intact(out, before)


def test_wrong_type_on_topic(small):
    rec, rig, out, before = small
    doc = yaml.safe_load(rig.read_text())
    doc["agents"]["alpha"]["imu"]["topic"] = "/tf_static_like"
    write_yaml(rig, doc)
    r = run_cli("ingest", rig, "--out", out)
    assert_user_error(
        r, 3, "/tf_static_like", "geometry_msgs/msg/TransformStamped", "expected sensor_msgs/msg/Imu"
    )
    assert_intact(out, before)


@pytest.mark.parametrize("encoding", ["ros2idl", "protobuf", "jsonschema"])
def test_unsupported_schema_encoding_named(tmp_path, encoding):
    from mcap.writer import Writer

    path = tmp_path / "f.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2")
        sid = w.register_schema("sensor_msgs/msg/Imu", encoding, b"module sensor_msgs {};")
        cid = w.register_channel(
            "/imu", "cdr" if encoding == "ros2idl" else encoding.replace("schema", ""), sid
        )
        w.add_message(cid, log_time=1, data=b"\x00\x01\x00\x00", publish_time=1)
        w.finish()
    rig = _rig(tmp_path, {"solo": {"source": "f.mcap", "imu": {"topic": "/imu"}}})
    out = tmp_path / "out"
    before = previous_dataset(out)
    r = run_cli("ingest", rig, "--out", out)
    assert_user_error(r, 3, "/imu", repr(encoding), "only ROS 2 'ros2msg' schemas")
    assert_intact(out, before)


def test_truncated_recording_is_read_to_its_last_complete_record(small, tmp_path):
    rec, rig, out, before = small
    data = (rec / "flight.mcap").read_bytes()
    (rec / "flight.mcap").write_bytes(data[: int(len(data) * 0.6)])
    r = run_cli("ingest", rig, "--out", out)
    assert r.returncode == 0, r.stderr
    assert "truncated recording" in r.stderr
    m = manifest(out)
    inp = m["inputs"][0]
    assert inp["truncated"]["at_offset"] < len(data) * 0.6
    assert inp["has_summary"] is False
    assert m["left_out"]["truncated"] == {str(rec / "flight.mcap"): 1}
    n = sum(m["rows"]["imu"].values())
    assert 0 < n < 200
    imu = pd.read_parquet(out / "imu.parquet")
    assert len(imu) == n  # every complete message was read; values still exact (checked via t_ns)
    for a in AGENTS:
        t = imu[imu.agent == a].t_ns.to_numpy()
        assert np.all(np.diff(t) > 0)
        assert m["streams"][f"{a}/imu"]["received"] == m["rows"]["imu"][a]


def test_corrupt_chunk_error_names_offset_and_skip_counts_the_loss(small):
    rec, rig, out, before = small
    f = McapFile(rec / "flight.mcap")
    offsets = f._chunk_offsets
    assert len(offsets) > 3
    data = bytearray((rec / "flight.mcap").read_bytes())
    bad = offsets[2]
    for k in range(60, 200):  # scramble compressed bytes inside the chunk
        data[bad + k] ^= 0x5A
    (rec / "flight.mcap").write_bytes(bytes(data))
    r = run_cli("ingest", rig, "--out", out)
    assert_user_error(
        r, 3, str(rec / "flight.mcap"), f"corrupt chunk at byte offset {bad}", "--on-corrupt skip"
    )
    assert_intact(out, before)
    r = run_cli("ingest", rig, "--out", out, "--on-corrupt", "skip")
    assert r.returncode == 0, r.stderr
    m = manifest(out)
    lost = m["left_out"]["corrupt_chunk"]
    total_lost = sum(lost.values())
    assert total_lost > 0
    counts = f.report.summary_counts
    rows = sum(sum(v.values()) for k, v in m["rows"].items() if k != "camera_info")
    unknown = m["left_out"]["unknown_topic"]["/tf_static_like"]
    assert unknown == 7  # unknown topics are counted from the summary, lost chunk or not
    assert rows + total_lost + unknown == sum(counts.values())  # nothing unaccounted
    assert m["inputs"][0]["corrupt_chunks"][0]["offset"] == bad


def test_out_that_is_not_a_dataset_is_never_replaced(small, tmp_path):
    rec, rig, _, _ = small
    other = tmp_path / "home"
    other.mkdir()
    (other / "thesis.tex").write_text("precious")
    r = run_cli("ingest", rig, "--out", other)
    assert_user_error(r, 2, "not a vifuse dataset")
    assert (other / "thesis.tex").read_text() == "precious"
    r = run_cli("ingest", rig, "--out", rec)
    assert_user_error(r, 2, str(rec))


def test_not_an_mcap_file(tmp_path):
    (tmp_path / "f.mcap").write_bytes(b"hello world, not mcap at all")
    rig = _rig(tmp_path, {"solo": {"source": "f.mcap", "imu": {"topic": "/imu"}}})
    before = previous_dataset(tmp_path / "out")
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, "f.mcap", "not an MCAP file")
    assert_intact(tmp_path / "out", before)


def test_rig_without_imu_topic_for_mcap(tmp_path):
    _write_messages(tmp_path / "f.mcap", [("/imu", R.IMU, R.imu_message(T0, [0, 0, 0], [0, 0, 9.8]), T0)])
    rig = _rig(tmp_path, {"solo": {"source": "f.mcap", "imu": {}}})
    before = previous_dataset(tmp_path / "out")
    r = run_cli("ingest", rig, "--out", tmp_path / "out")
    assert_user_error(r, 3, "agents.solo.imu.topic is required")
    assert_intact(tmp_path / "out", before)


def test_frames_deep_disorder_is_merged_sorted(tmp_path):
    """Frames out of order by more than the reorder window take the external-sort path: all kept, sorted."""
    from vifuse_cli.io.ingest import Accounting, FrameCollector

    rng = np.random.default_rng(11)
    t = T0 + np.arange(700, dtype=np.int64) * 1000
    arrival = np.concatenate(
        [rng.permutation(t[:350]), t[350:][::-1], t[[5, 600]]]
    )  # two duplicates at the end
    acct = Accounting()
    fc = FrameCollector(tmp_path, tmp_path / "scratch", acct, window=16)
    for tt in arrival:
        fc.add("a", "cam0", int(tt), int(tt) + 1, "jpeg", 1, 1, int(tt).to_bytes(8, "little"), "a/cam0")
    assert fc.finish() == {"a": 700}
    tbl = pd.read_parquet(tmp_path / "frames.parquet")
    assert tbl.t_ns.tolist() == t.tolist()
    assert [int.from_bytes(bytes(b), "little") for b in tbl.data] == t.tolist()
    assert tbl.log_t_ns.tolist() == (t + 1).tolist()
    st = acct.streams["a/cam0"]
    assert st.left_out["duplicate_timestamp"] == 2
    assert st.rows == 700 and st.t_min_ns == t[0] and st.t_max_ns == t[-1]
