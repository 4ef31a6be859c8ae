"""The fast paths of ingest against their reference implementations: bulk CompressedImage decoding and
image checks, the CRC-32 accelerator, the sha256 computed inside the scan, the parallel CSV parser and
the zero-copy frame column."""

from __future__ import annotations

import hashlib
import struct
import zlib

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest

from tests.test_ingest_fixtures import jpeg, png
from vifuse_cli.errors import RecordingError
from vifuse_cli.io import mcap_reader
from vifuse_cli.io import ros2_msgs as R
from vifuse_cli.io.asl import IMU_COLUMNS, IMU_HEADER, _parallel_csv, read_imu_csv
from vifuse_cli.io.cdr import fast_compressed_image, fast_compressed_image_batch
from vifuse_cli.io.images import JpegSizeCache, check_compressed, check_compressed_batch, jpeg_size
from vifuse_cli.io.ingest import binary_column
from vifuse_cli.io.mcap_reader import McapFile

T0 = 1_700_000_000_123_456_789


def _cdr(message: dict) -> bytes:
    """CDR bytes of a CompressedImage as the recorder writes them."""
    from mcap_ros2._dynamic import serialize_dynamic

    enc = serialize_dynamic(R.COMPRESSED_IMAGE, R.MSGDEFS[R.COMPRESSED_IMAGE])[R.COMPRESSED_IMAGE]
    return bytes(enc(message))


def _one(buf: bytes, start: int, end: int):
    return fast_compressed_image_batch(buf, np.array([start]), np.array([end]))


def test_bulk_compressed_image_spans_equal_the_per_message_decoder():
    rng = np.random.default_rng(3)
    payloads = [
        _cdr(R.compressed_image_message(T0 + 7 * i - 3 * (i % 5), rng.bytes(i % 9), "jpeg" * (i % 3 + 1), "c" * (i % 12 + 1)))
        for i in range(40)
    ]
    negative = _cdr(R.compressed_image_message(-1_500_000_001, b"xy", "png", "cam"))
    payloads.append(negative)
    gaps = [rng.bytes(int(k)) for k in rng.integers(0, 9, len(payloads))]
    buf, starts, ends = b"", [], []
    for p, g in zip(payloads, gaps, strict=True):
        buf += g
        starts.append(len(buf))
        buf += p
        ends.append(len(buf))
    spans = fast_compressed_image_batch(buf, np.array(starts), np.array(ends))
    assert spans is not None
    for i, p in enumerate(payloads):
        ref = fast_compressed_image(p)
        assert spans.t_ns[i] == ref.t_ns
        assert buf[spans.data_start[i] : spans.data_end[i]] == ref.data
    assert spans.t_ns[-1] == -1_500_000_001


def test_bulk_decoder_declines_exactly_where_the_per_message_decoder_does():
    """Every truncation and length-field corruption of a payload, inside a larger buffer (bytes after
    the payload must not be read as part of it)."""
    rng = np.random.default_rng(5)
    base = _cdr(R.compressed_image_message(T0, b"\xff\xd8\xffDATA\xff\xd9", "jpeg", "camera"))
    tail = rng.bytes(64)
    cases = [base[:k] for k in range(len(base) + 1)]
    for off in (0, 1, 12, 13, 16, 24, 28, 32, 36):  # encapsulation, frame_id / format / data lengths
        for v in (0, 1, 3, 255, 0xFFFFFFFF):
            b = bytearray(base)
            if off + 4 <= len(b):
                b[off : off + 4] = struct.pack("<I", v)
            cases.append(bytes(b))
    for case in cases:
        ref = fast_compressed_image(case)
        got = _one(case + tail, 0, len(case))
        assert (got is None) == (ref is None), (len(case), case[:40])
        if ref is not None:
            assert got.t_ns[0] == ref.t_ns
            assert (case + tail)[got.data_start[0] : got.data_end[0]] == ref.data
    # one bad payload makes the whole batch decline (the caller then decodes message by message)
    two = base + base[:20]
    assert fast_compressed_image_batch(two, np.array([0, len(base)]), np.array([len(base), len(two)])) is None


def _image_cases() -> list[bytes]:
    j, p = jpeg(3), png(4)
    big = __import__("cv2").imencode(".jpg", np.zeros((120, 200, 3), np.uint8))[1].tobytes()
    no_sof = j[:2] + b"\xff\xda" + j[4:]
    return [
        j,
        big,
        j,  # cache hit after a different size
        j + b"\x00\x00\x00",  # trailing padding: the reference path
        j[:-2],  # truncated: no end-of-image marker
        no_sof,
        p,
        p[:20],  # PNG too short for IHDR
        p[:12] + b"IHDX" + p[16:],
        b"",
        b"\xff",
        b"\xff\xd8\xff\xd9",  # magic and EOI but no header
        b"GIF89a" + bytes(40),
        np.random.default_rng(1).bytes(500),
    ]


def test_bulk_image_checks_equal_check_compressed():
    cases = _image_cases()
    buf, starts, ends = b"", [], []
    for c in cases:
        buf += b"\xff\xd8"  # junk between images that looks like a JPEG start
        starts.append(len(buf))
        buf += c
        ends.append(len(buf))
    valid, enc, w, h = check_compressed_batch(buf, np.array(starts), np.array(ends), JpegSizeCache())
    for i, c in enumerate(cases):
        ref = check_compressed("jpeg", c)
        if isinstance(ref, str):
            assert not valid[i], (i, ref)
        else:
            assert valid[i], i
            assert (enc[i], int(w[i]), int(h[i])) == ref
    assert valid.sum() == 5


def test_jpeg_size_cache_equals_a_fresh_scan():
    import cv2

    cache = JpegSizeCache()
    rng = np.random.default_rng(2)
    for i in range(30):
        shape = [(48, 64), (48, 65), (240, 320)][i % 3]
        q = [90, 90, 50][i % 3] if i % 2 else 90
        img = rng.integers(0, 255, (*shape, 3), dtype=np.uint8)
        data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])[1].tobytes()
        assert cache(memoryview(data)) == jpeg_size(data) == (shape[1], shape[0])


def test_crc32_accelerator_equals_zlib():
    rng = np.random.default_rng(4)
    for n in (0, 1, 7, 63, 64, 65, 1000, 1 << 20, (1 << 20) + 13):
        data = rng.bytes(n)
        assert mcap_reader.crc32(data) == zlib.crc32(data)
    assert mcap_reader._libdeflate_crc32() is None or mcap_reader._libdeflate_crc32()(b"abc") == zlib.crc32(b"abc")
    data = bytearray(rng.bytes(5000))  # buffers (the reused chunk buffers), not only bytes
    for view in (data, memoryview(data)[3:4000], memoryview(data)[:0], memoryview(bytes(data))[1:]):
        assert mcap_reader.crc32(view) == zlib.crc32(view)


@pytest.fixture
def two_topic_mcap(tmp_path):
    path = tmp_path / "f.mcap"
    rng = np.random.default_rng(0)
    with R.McapRecorder(path, chunk_size=4096) as rec:
        for i in range(300):
            t = T0 + i * 5_000_000
            rec.write("/imu", R.IMU, R.imu_message(t, rng.normal(size=3), rng.normal(size=3)), t)
            if i % 10 == 0:
                rec.write("/cam", R.COMPRESSED_IMAGE, R.compressed_image_message(t, jpeg(i)), t)
    return path


@pytest.mark.parametrize("topics", [["/imu", "/cam"], ["/cam"], []])
def test_scan_hash_is_the_sha256_of_the_file(two_topic_mcap, topics):
    h = hashlib.sha256()
    f = McapFile(two_topic_mcap)
    n = sum(len(b) for b in f.iter_batches(topics, hasher=h))
    assert n == sum(f.report.summary_counts[t] for t in topics)
    assert f.hash_ok and f.hashed_bytes == two_topic_mcap.stat().st_size
    assert h.hexdigest() == hashlib.sha256(two_topic_mcap.read_bytes()).hexdigest()


def test_scan_hash_of_truncated_and_corrupt_files(two_topic_mcap, tmp_path):
    data = two_topic_mcap.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2 + 5])
    h = hashlib.sha256()
    f = McapFile(cut)
    list(f.iter_batches(["/imu"], hasher=h))
    assert f.report.truncated_at is not None
    assert f.hash_ok and h.hexdigest() == hashlib.sha256(cut.read_bytes()).hexdigest()

    offsets = McapFile(two_topic_mcap)._chunk_offsets
    bad = bytearray(data)
    for k in range(80, 120):
        bad[offsets[3] + k] ^= 0x5A
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(bad))
    h = hashlib.sha256()
    f = McapFile(corrupt, on_corrupt="skip")
    list(f.iter_batches(["/imu", "/cam"], hasher=h))
    assert [c.offset for c in f.report.corrupt_chunks] == [offsets[3]]
    assert f.hash_ok and h.hexdigest() == hashlib.sha256(bytes(bad)).hexdigest()
    with pytest.raises(RecordingError, match=f"corrupt chunk at byte offset {offsets[3]}"):
        list(McapFile(corrupt).iter_batches(["/imu"], hasher=hashlib.sha256()))


def _imu_csv(path, n: int, newline: str = "\n", trailing: bool = True, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n, dtype=np.int64) * 5_000_003
    v = rng.normal(size=(n, 6)) * 10.0 ** rng.integers(-12, 12, size=(n, 6))
    lines = [IMU_HEADER] + [f"{t[i]}," + ",".join(repr(float(x)) for x in v[i]) for i in range(n)]
    path.write_bytes((newline.join(lines) + (newline if trailing else "")).encode())
    return t, v


@pytest.mark.parametrize("newline,trailing,block", [("\n", True, 97), ("\r\n", False, 64), ("\n", False, 1 << 20)])
def test_parallel_csv_equals_one_pass_bit_for_bit(tmp_path, newline, trailing, block):
    path = tmp_path / "data.csv"
    t, v = _imu_csv(path, 1000, newline, trailing)
    types = {IMU_COLUMNS[0]: pa.int64(), **{c: pa.float64() for c in IMU_COLUMNS[1:]}}
    parts = list(_parallel_csv(path, IMU_COLUMNS, types, lambda tb: tb, block_bytes=block))
    got = pa.concat_tables(parts)
    ref = pacsv.read_csv(
        path,
        read_options=pacsv.ReadOptions(skip_rows=1, column_names=IMU_COLUMNS),
        convert_options=pacsv.ConvertOptions(column_types=types),
    )
    assert got.equals(ref)
    assert got.column("timestamp").to_numpy().tolist() == t.tolist()
    vals = np.column_stack([got.column(c).to_numpy() for c in IMU_COLUMNS[1:]])
    assert np.array_equal(vals.view(np.uint64), v.view(np.uint64))
    if block < 200:
        assert len(parts) > 100  # really cut into many blocks (a line is longer than 64 bytes: regrown)


def test_read_imu_csv_is_exact_and_names_a_bad_line(tmp_path):
    path = tmp_path / "data.csv"
    t, v = _imu_csv(path, 5000)
    blocks = list(read_imu_csv(path))
    assert np.concatenate([b.t_ns for b in blocks]).tolist() == t.tolist()
    g = np.concatenate([b.gyro for b in blocks])
    a = np.concatenate([b.accel for b in blocks])
    assert np.array_equal(np.hstack([g, a]).view(np.uint64), v.view(np.uint64))
    lines = path.read_text().splitlines()
    lines[3001] = lines[3001].replace(",", ",x1.5", 1)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=r"line 3002: column w_RS_S_x: 'x1.5.*' is not a number"):
        list(read_imu_csv(path))


def test_kept_chunk_buffers_are_never_reused_and_released_ones_are(two_topic_mcap):
    """Payloads kept from early batches (as the frame reorder buffer keeps image bytes) still hold
    their bytes after the rest of the file has been decompressed into the reused chunk buffers."""
    f = McapFile(two_topic_mcap)
    kept, copies, seen = [], [], 0
    for b in f.iter_batches(["/imu", "/cam"]):
        seen += 1
        if seen % 3 == 0:
            kept.append(b.payloads)
            copies.append([bytes(p) for p in b.payloads])
    assert len(f.report.corrupt_chunks) == 0 and seen > 30
    assert [[bytes(p) for p in ps] for ps in kept] == copies
    # the pool grew to about the number of chunks still referenced, not to the number of chunks
    assert len(f._buffers._bufs) <= len(kept) + 3


def test_binary_column_zero_copy_runs_and_joined_fallback_give_the_same_values():
    seg = np.frombuffer(b"aaaBBBBccDDDDDe", np.uint8)
    other = b"0123456789"
    runs = [(seg, 0, 3), (seg, 3, 4), (seg, 7, 2), (seg, 9, 5), (seg, 14, 1)]  # one buffer, adjacent
    col = binary_column(runs)
    assert col.num_chunks == 1
    assert col.to_pylist() == [b"aaa", b"BBBB", b"cc", b"DDDDD", b"e"]
    scattered = [(other, 5, 2), (seg, 3, 4), (other, 0, 1), (b"zz", 0, 2), (seg, 0, 0)]
    assert binary_column(scattered).to_pylist() == [b"56", b"BBBB", b"0", b"zz", b""]
    mixed = binary_column(runs[:2] + scattered + runs[2:])
    assert mixed.to_pylist() == [b"aaa", b"BBBB", b"56", b"BBBB", b"0", b"zz", b"", b"cc", b"DDDDD", b"e"]
    big = bytearray(b"x" * 100)  # the values are views of the buffers, not copies
    assert binary_column([(big, 10, 5), (big, 50, 3)]).chunk(0).buffers()[2].address == pa.py_buffer(big).address
    small = binary_column(runs[:2] + scattered + runs[2:], pa.binary())
    assert small.type == pa.binary()
    assert small.to_pylist() == mixed.to_pylist()
    # 32-bit offsets are built directly (a cast from large_binary would copy every image)
    assert binary_column([(big, 10, 5), (big, 50, 3)], pa.binary()).chunk(0).buffers()[2].address == (
        pa.py_buffer(big).address
    )


def test_hash_thread_with_small_windows_and_lead_and_deferred_wait(two_topic_mcap, monkeypatch):
    """The hash worker maps the file window by window, held back to LEAD bytes ahead of the scan:
    with windows and lead much smaller than the file the digest is still the file's sha256, also
    when the caller waits for it only after the iteration."""
    monkeypatch.setattr(mcap_reader._FileHasher, "WINDOW", mmap_granularity())
    monkeypatch.setattr(mcap_reader._FileHasher, "LEAD", 2 * mmap_granularity())
    size = two_topic_mcap.stat().st_size
    assert size > 10 * mmap_granularity()  # many windows, the last one partial
    h = hashlib.sha256()
    f = McapFile(two_topic_mcap)
    n = sum(len(b) for b in f.iter_batches(["/imu", "/cam"], hasher=h, wait_for_hash=False))
    assert n == sum(f.report.summary_counts.values())
    assert f.wait_for_hash() and f.hash_ok and f.hashed_bytes == size
    assert h.hexdigest() == hashlib.sha256(two_topic_mcap.read_bytes()).hexdigest()


def mmap_granularity() -> int:
    import mmap

    return mmap.ALLOCATIONGRANULARITY


def test_hash_thread_reports_a_file_shorter_than_expected_and_can_be_cancelled(two_topic_mcap, monkeypatch):
    size = two_topic_mcap.stat().st_size
    short = mcap_reader._FileHasher(two_topic_mcap, size + 1, hashlib.sha256())  # the file "shrank"
    assert short.finish() is False and short.hashed < size + 1
    whole = mcap_reader._FileHasher(two_topic_mcap, size, hashlib.sha256())
    assert whole.finish() is True and whole.hashed == size
    monkeypatch.setattr(mcap_reader._FileHasher, "LEAD", 0)
    held = mcap_reader._FileHasher(two_topic_mcap, size, hashlib.sha256())  # waits for a scan that never comes
    held._thread.join(0.2)
    assert held._thread.is_alive() and held.hashed == 0
    held.cancel()
    assert not held._thread.is_alive() and held.hashed == 0


def test_imu_merged_over_chunks_gives_the_tables_of_per_chunk_decoding(tmp_path, monkeypatch):
    """IMU batches of many chunks are decoded in one call (ingest.IMU_MERGE messages): the tables and
    the counts are those of decoding chunk by chunk (out-of-order stamps, a duplicate, a NaN and samples
    without accelerometer values spread over the chunks)."""
    import json

    import yaml

    from vifuse_cli.io import ingest as ingest_mod

    rng = np.random.default_rng(9)
    n = 600
    t = T0 + rng.permutation(n).astype(np.int64) * 5_000_000
    t[100] = t[40]  # a duplicate stamp, later in the file
    path = tmp_path / "f.mcap"
    with R.McapRecorder(path, chunk_size=4096) as rec:  # a dozen IMU messages per chunk
        for i in range(n):
            g, a = rng.normal(size=3), rng.normal(size=3)
            if i == 250:
                g[1] = np.nan
            msg = R.imu_message(int(t[i]), g, a)
            if i % 97 == 5:
                msg["linear_acceleration_covariance"] = [-1.0] + [0.0] * 8
            rec.write("/imu", R.IMU, msg, T0 + i)
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump({"vifuse_rig": 1, "agents": {"a": {"source": "f.mcap", "imu": {"topic": "/imu"}}}}))
    outs = {}
    for merge in (1, 64, 4096):
        monkeypatch.setattr(ingest_mod, "IMU_MERGE", merge)
        outs[merge] = ingest_mod.ingest(rig, tmp_path / f"out{merge}")
    ref = outs[1]
    parts = sorted(p.relative_to(ref) for p in (ref / "imu.parquet").rglob("*.parquet"))
    assert parts
    manifests = {k: json.loads((o / "manifest.json").read_text()) for k, o in outs.items()}
    assert manifests[1]["left_out"] == {
        "duplicate_timestamp": {"a/imu": 1}, "nan_or_inf": {"a/imu": 1}, "imu_field_unavailable": {"a/imu": 7}
    }
    for merge, out in outs.items():
        for rel in parts:
            assert (out / rel).read_bytes() == (ref / rel).read_bytes(), (merge, rel)
        for key in ("left_out", "repaired", "streams", "rows", "inputs"):
            assert manifests[merge][key] == manifests[1][key], (merge, key)
