"""Fast CDR decoders against mcap_ros2's generic decoder, and the streaming MCAP reader."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.io import ros2_msgs as R
from vifuse_cli.io.cdr import MessageDecoder
from vifuse_cli.io.mcap_reader import McapFile

T0 = 1_700_000_000_123_456_789


@pytest.fixture(scope="module")
def mixed_mcap(tmp_path_factory):
    """Every supported type, frame_id lengths 1..12 (all CDR alignments), extreme float values."""
    path = tmp_path_factory.mktemp("cdr") / "mixed.mcap"
    rng = np.random.default_rng(7)
    specials = [0.0, -0.0, 5e-324, 1.7976931348623157e308, -1e-300, np.pi]
    with R.McapRecorder(path, chunk_size=64 * 1024) as rec:
        for i in range(600):
            t = T0 + i * 2_500_000 - (i % 7) * 1_000_003  # not monotonic on purpose
            frame = "f" * (i % 12 + 1)
            g = rng.normal(size=3) * 10 ** rng.uniform(-6, 6, size=3)
            a = rng.normal(size=3)
            if i < len(specials):
                g[0] = specials[i]
            rec.write("/a/imu", R.IMU, R.imu_message(t, g, a, frame_id=frame), t + 17)
            if i % 5 == 0:
                q = rng.normal(size=4)
                q /= np.linalg.norm(q)
                p = rng.normal(size=3)
                rec.write("/a/pose", R.POSE_STAMPED, R.pose_stamped_message(t, p, q, frame), t)
                rec.write(
                    "/a/tf",
                    R.TRANSFORM_STAMPED,
                    R.transform_stamped_message(t, p, q, "body" * (i % 3 + 1), frame),
                    t,
                )
                rec.write(
                    "/a/jpg",
                    R.COMPRESSED_IMAGE,
                    R.compressed_image_message(t, rng.bytes(i % 13 + 1), "jpeg", frame),
                    t,
                )
                rec.write(
                    "/a/raw",
                    R.IMAGE,
                    R.image_message(t, rng.integers(0, 255, (3, i % 4 + 1)), "mono8", frame),
                    t,
                )
                rec.write(
                    "/a/info",
                    R.CAMERA_INFO,
                    R.camera_info_message(
                        t, 640, 480, np.diag([300.0, 301.0, 1.0]), "plumb_bob", rng.normal(size=i % 6), frame
                    ),
                    t,
                )
    return path


TOPICS = ["/a/imu", "/a/pose", "/a/tf", "/a/jpg", "/a/raw", "/a/info"]


def _bits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)


def test_fast_and_generic_decoders_agree_bit_for_bit(mixed_mcap):
    f = McapFile(mixed_mcap)
    seen = set()
    for batch in f.iter_batches(TOPICS):
        fast = MessageDecoder(batch.channel.schema_name, batch.channel.schema_text)
        slow = MessageDecoder(batch.channel.schema_name, batch.channel.schema_text, use_fast=False)
        seen.add(fast.type)
        if fast.type == R.IMU:
            a, b = fast.imu(batch.payloads), slow.imu(batch.payloads)
            assert np.array_equal(a.t_ns, b.t_ns)
            assert np.array_equal(_bits(a.gyro), _bits(b.gyro))
            assert np.array_equal(_bits(a.accel), _bits(b.accel))
            assert np.array_equal(a.unavailable, b.unavailable)
        elif fast.type in (R.POSE_STAMPED, R.TRANSFORM_STAMPED):
            a, b = fast.pose(batch.payloads), slow.pose(batch.payloads)
            assert np.array_equal(a.t_ns, b.t_ns)
            assert np.array_equal(_bits(a.position), _bits(b.position))
            assert np.array_equal(_bits(a.quat_xyzw), _bits(b.quat_xyzw))
            assert a.child_frame_id == b.child_frame_id
        elif fast.type == R.CAMERA_INFO:
            for p in batch.payloads:
                assert fast.camera_info(p) == slow.camera_info(p)
        else:
            for p in batch.payloads:
                assert fast.frame(p) == slow.frame(p)
        assert fast.fallbacks == 0, f"fast path declined {fast.type}"
        assert slow.fallbacks > 0
    assert seen == {R.IMU, R.POSE_STAMPED, R.TRANSFORM_STAMPED, R.COMPRESSED_IMAGE, R.IMAGE, R.CAMERA_INFO}


def test_fast_decoder_values_are_what_was_written(tmp_path):
    path = tmp_path / "one.mcap"
    g, a = [0.1, -0.2, 1e-17], [9.81, -0.0, 3.0]
    with R.McapRecorder(path) as rec:
        rec.write("/imu", R.IMU, R.imu_message(-1_500_000_001, g, a, "x"), 5)
    batch = next(McapFile(path).iter_batches(["/imu"]))
    cols = MessageDecoder(batch.channel.schema_name, batch.channel.schema_text).imu(batch.payloads)
    assert cols.t_ns.tolist() == [-1_500_000_001]
    assert batch.log_t_ns.tolist() == [5]
    assert np.array_equal(_bits(cols.gyro[0]), _bits(np.array(g)))
    assert np.array_equal(_bits(cols.accel[0]), _bits(np.array(a)))


def test_big_endian_payload_falls_back_to_generic_decoder(mixed_mcap):
    batch = next(b for b in McapFile(mixed_mcap).iter_batches(["/a/imu"]))
    bad = [b"\x00\x00" + p[2:] for p in batch.payloads[:3]]  # claim CDR_BE: the fast path must decline
    from vifuse_cli.io.cdr import fast_imu

    assert fast_imu(bad) is None
    assert fast_imu(batch.payloads[:3]) is not None


def test_reader_counts_match_the_summary(mixed_mcap):
    f = McapFile(mixed_mcap)
    n = sum(len(b.payloads) for b in f.iter_batches(TOPICS))
    assert f.report.summary_counts is not None
    assert n == sum(f.report.summary_counts.values()) == 600 + 5 * 120
    assert dict(f.report.delivered) == f.report.summary_counts
