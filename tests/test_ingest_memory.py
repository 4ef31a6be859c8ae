"""Memory bounds of ingest that do not depend on the frame size: the frame reorder buffer and the row
groups are bounded in bytes as well as in frames, and raw ``sensor_msgs/msg/Image`` frames take the bulk
path (pixels referenced in the chunk buffer) with the same values as the per-message decoder."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).parent))
from test_ingest_fixtures import T0, camchain_doc, write_yaml  # noqa: E402

from vifuse_cli.io import ros2_msgs as R  # noqa: E402
from vifuse_cli.io.cdr import MessageDecoder, fast_image, fast_image_batch  # noqa: E402
from vifuse_cli.io.ingest import Accounting, FrameCollector, _FrameStream, ingest  # noqa: E402
from vifuse_cli.io.mcap_reader import McapFile  # noqa: E402


def test_reorder_buffer_and_row_groups_are_bounded_in_bytes(tmp_path, monkeypatch):
    """Two agents, 1000-byte frames, locally out of order: the frames waiting in the reorder buffers never
    exceed max_bytes together, every row group stays under group_bytes (+ one frame), and the output is
    sorted and complete, as with an unbounded buffer."""
    acct = Accounting()
    fc = FrameCollector(tmp_path, tmp_path / "scratch", acct, window=256, max_bytes=10_000, group_bytes=4_000)
    seen: list[int] = []
    add = _FrameStream.add

    def watched(self, row):
        add(self, row)
        seen.append(fc.buffered_bytes)

    monkeypatch.setattr(_FrameStream, "add", watched)
    t = T0 + np.arange(200, dtype=np.int64) * 1000
    arrival = t.reshape(-1, 2)[:, ::-1].ravel()  # every pair swapped
    for tt in arrival:
        for agent in ("a", "b"):
            data = int(tt).to_bytes(8, "little") * 125
            fc.add(agent, "cam0", int(tt), None, "mono8", 1000, 1, data, f"{agent}/cam0")
    assert fc.finish() == {"a": 200, "b": 200}
    assert max(seen) <= 10_000
    assert max(seen) >= 9_000  # the budget is used, not a frame count
    for agent in ("a", "b"):
        path = tmp_path / "frames.parquet" / f"agent={agent}" / "part-0.parquet"
        md = pq.ParquetFile(path).metadata
        assert max(md.row_group(g).num_rows for g in range(md.num_row_groups)) == 4
        st = acct.streams[f"{agent}/cam0"]
        assert st.rows == 200 and not st.left_out
    tbl = pd.read_parquet(tmp_path / "frames.parquet")
    for agent in ("a", "b"):
        got = tbl[tbl.agent == agent]
        assert got.t_ns.tolist() == t.tolist()
        assert [int.from_bytes(bytes(b)[:8], "little") for b in got.data] == t.tolist()


def test_deep_disorder_merge_keeps_byte_bounded_row_groups(tmp_path):
    """Disorder deeper than the buffer takes the external merge; its output row groups are sized by the
    bytes per frame too."""
    acct = Accounting()
    fc = FrameCollector(tmp_path, tmp_path / "scratch", acct, window=256, max_bytes=5_000, group_bytes=3_000)
    t = T0 + np.arange(60, dtype=np.int64) * 1000
    for tt in np.concatenate([t[30:], t[:30]]):  # the first half arrives last
        fc.add("a", "cam0", int(tt), None, "mono8", 1000, 1, int(tt).to_bytes(8, "little") * 125, "a/cam0")
    assert fc.finish() == {"a": 60}
    md = pq.ParquetFile(tmp_path / "frames.parquet" / "agent=a" / "part-0.parquet").metadata
    assert max(md.row_group(g).num_rows for g in range(md.num_row_groups)) <= 3
    got = pd.read_parquet(tmp_path / "frames.parquet")
    assert got.t_ns.tolist() == t.tolist()
    assert [int.from_bytes(bytes(b)[:8], "little") for b in got.data] == t.tolist()


def _raw_cases(rng: np.random.Generator) -> list[tuple[str, np.ndarray, int, int]]:
    """(encoding, pixels, row padding in bytes, is_bigendian)."""
    return [
        ("rgb8", rng.integers(0, 256, (6, 5, 3), dtype=np.uint8), 0, 0),
        ("bgr8", rng.integers(0, 256, (4, 7, 3), dtype=np.uint8), 3, 0),  # step > width * 3
        ("mono8", rng.integers(0, 256, (3, 9), dtype=np.uint8), 0, 0),
        ("bayer_rggb8", rng.integers(0, 256, (4, 4), dtype=np.uint8), 0, 0),
        ("mono16", rng.integers(0, 65536, (3, 4), dtype=np.uint16), 0, 1),  # big-endian 16-bit pixels
        ("MONO8", rng.integers(0, 256, (2, 3), dtype=np.uint8), 0, 0),  # upper-case encoding string
    ]


def _image_msg(t: int, enc: str, px: np.ndarray, pad: int, big: int, frame_id: str = "cam") -> dict:
    raw = px.astype(">u2").view(np.uint8) if px.dtype == np.uint16 and big else px.view(np.uint8)
    rows = raw.reshape(px.shape[0], -1)
    if pad:
        rows = np.concatenate([rows, np.full((rows.shape[0], pad), 0xAB, np.uint8)], axis=1)
    return {
        "header": R.header(t, frame_id),
        "height": px.shape[0],
        "width": px.shape[1],
        "encoding": enc,
        "is_bigendian": big,
        "step": rows.shape[1],
        "data": rows.tobytes(),
    }


def test_bulk_raw_image_spans_equal_the_per_message_decoders(tmp_path):
    rng = np.random.default_rng(5)
    path = tmp_path / "raw.mcap"
    with R.McapRecorder(path, chunk_size=1 << 16) as rec:
        for i in range(40):
            enc, px, pad, big = _raw_cases(rng)[i % 6]
            rec.write("/img", R.IMAGE, _image_msg(T0 + i, enc, px, pad, big, "f" * (i % 9 + 1)), T0 + i)
    n = 0
    for b in McapFile(path).iter_batches(["/img"]):
        sp = fast_image_batch(b.buffer, b.starts, b.ends)
        assert sp is not None
        slow = MessageDecoder(b.channel.schema_name, b.channel.schema_text, use_fast=False)
        for i, p in enumerate(b.payloads):
            ref = fast_image(p)
            assert ref == slow.frame(p)
            got = (int(sp.t_ns[i]), sp.encoding[i], int(sp.width[i]), int(sp.height[i]), int(sp.step[i]),
                   int(sp.is_bigendian[i]), bytes(memoryview(b.buffer)[sp.data_start[i] : sp.data_end[i]]))
            assert got == (ref.t_ns, ref.encoding, ref.width, ref.height, ref.step, ref.is_bigendian, ref.data)
            n += 1
        truncated = b.ends.copy()
        truncated[-1] -= 1  # a payload cut short: the bulk decoder declines, as the per-message one does
        assert fast_image_batch(b.buffer, b.starts, truncated) is None
        assert fast_image(bytes(memoryview(b.buffer)[b.starts[-1] : truncated[-1]])) is None
    assert n == 40


def test_raw_images_ingest_tightly_packed_little_endian(tmp_path):
    rng = np.random.default_rng(6)
    cases = _raw_cases(rng)
    with R.McapRecorder(tmp_path / "f.mcap", chunk_size=1 << 12) as rec:
        for i in range(20):
            rec.write("/imu", R.IMU, R.imu_message(T0 + i * 1000, [0, 0, 0], [0, 0, 9.81]), T0 + i * 1000)
        for i, (enc, px, pad, big) in enumerate(cases):
            rec.write("/cam/image_raw", R.IMAGE, _image_msg(T0 + i * 1000, enc, px, pad, big), T0 + i * 1000 + 5)
    write_yaml(tmp_path / "cam.yaml", camchain_doc())
    rig = write_yaml(tmp_path / "rig.yaml", {"vifuse_rig": 1, "agents": {"solo": {
        "source": "f.mcap", "imu": {"topic": "/imu"}, "camera": {"topic": "/cam/image_raw", "camchain": "cam.yaml"}}}})
    out = tmp_path / "out"
    ingest(rig, out)
    frames = pd.read_parquet(out / "frames.parquet").sort_values("t_ns")
    assert len(frames) == len(cases)
    for (_, row), (enc, px, _, _) in zip(frames.iterrows(), cases, strict=True):
        assert row.encoding == enc.lower()
        assert (row.width, row.height) == (px.shape[1], px.shape[0])
        expected = px.astype("<u2").tobytes() if px.dtype == np.uint16 else px.tobytes()
        assert bytes(row.data) == expected
    m = json.loads((out / "manifest.json").read_text())
    assert m["repaired"]["row_padding_removed"] == {"solo/cam0": 1}
    assert m["repaired"]["big_endian_pixels_swapped"] == {"solo/cam0": 1}
    assert m["streams"]["solo/cam0"]["received"] == len(cases)
