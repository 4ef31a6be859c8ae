"""Fast decoders for the fixed-layout ROS 2 messages vifuse reads, with the generic decoder as fallback.

ROS 2 serializes messages as CDR (XCDR1, little endian: encapsulation header ``00 01 00 00``).
Alignment is relative to the byte after the 4-byte encapsulation header. A ``std_msgs/Header`` is
``int32 sec, uint32 nanosec, string frame_id`` (uint32 length including the NUL, then the bytes).
For ``sensor_msgs/msg/Imu`` and ``geometry_msgs/msg/PoseStamped`` everything after the header is
float64s aligned to 8, so the payload length alone fixes every offset: a whole batch of same-length
messages is decoded with one ``numpy.frombuffer`` over a structured dtype. Other layouts are decoded
per message with :mod:`struct`. Anything the fast path does not recognise (big-endian or XCDR2
encapsulation, unexpected length) goes to ``mcap_ros2``'s generic decoder, which gives identical
values (tested).

Every decoder returns plain columns: ``t_ns`` is ``header.stamp`` as int64 nanoseconds.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vifuse_cli.io import ros2_msgs

_LE = b"\x00\x01"  # CDR_LE encapsulation id
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_F64x7 = struct.Struct("<7d")
_IMU_TAIL = 296  # quaternion + 9 cov + vector3 + 9 cov + vector3 + 9 cov, float64
_POSE_TAIL = 56  # 7 float64


class CdrDecodeError(ValueError):
    """A payload that is not a valid CDR message of the expected type."""


class UnsupportedEncapsulationError(ValueError):
    """A payload in a CDR representation vifuse does not read (XCDR2, parameter lists): a recording-level
    error, not one bad message."""


# the encapsulation identifier (first two bytes, big endian) of the representations DDS may use
_ENCAPSULATIONS = {
    0x0000: "CDR_BE",
    0x0001: "CDR_LE",
    0x0002: "PL_CDR_BE",
    0x0003: "PL_CDR_LE",
    0x0006: "CDR2_BE (XCDR2)",
    0x0007: "CDR2_LE (XCDR2)",
    0x0008: "PL_CDR2_BE (XCDR2)",
    0x0009: "PL_CDR2_LE (XCDR2)",
    0x000A: "D_CDR2_BE (XCDR2)",
    0x000B: "D_CDR2_LE (XCDR2)",
}


def check_encapsulation(payload: bytes | memoryview) -> None:
    """Accept classic CDR (XCDR1) in either byte order; name any other known representation.

    Unknown first bytes are left to the decoder (a corrupt message, counted as undecodable).
    """
    if len(payload) < 4:
        return
    kind = (payload[0] << 8) | payload[1]
    if kind in (0x0000, 0x0001) or kind not in _ENCAPSULATIONS:
        return
    raise UnsupportedEncapsulationError(
        f"CDR encapsulation 0x{kind:04x} ({_ENCAPSULATIONS[kind]}) is not supported; vifuse reads ROS 2 "
        "classic CDR (XCDR1), little endian (0x0001) or big endian (0x0000)"
    )


def _align(pos: int, n: int) -> int:
    """Align absolute buffer position ``pos`` to ``n`` relative to the CDR origin (offset 4)."""
    rel = pos - 4
    return 4 + ((rel + n - 1) // n) * n


def _header_end(buf: bytes | memoryview) -> int:
    """Offset just past ``header.frame_id``."""
    (flen,) = _U32.unpack_from(buf, 12)
    end = 16 + flen
    if flen == 0 or end > len(buf):
        raise CdrDecodeError("bad header.frame_id length")
    return end


def _string(buf: bytes | memoryview, pos: int) -> tuple[str, int]:
    pos = _align(pos, 4)
    (n,) = _U32.unpack_from(buf, pos)
    start = pos + 4
    end = start + n
    if n == 0 or end > len(buf):
        raise CdrDecodeError("bad string length")
    return bytes(buf[start : end - 1]).decode("utf-8", errors="replace"), end


def _stamp_ns(sec: int, nanosec: int) -> int:
    return sec * 1_000_000_000 + nanosec


# --------------------------------------------------------------------------------------------- columns


@dataclass
class ImuColumns:
    t_ns: np.ndarray
    gyro: np.ndarray  # (N, 3)
    accel: np.ndarray  # (N, 3)
    # REP 145: covariance[0] = -1 means "no estimate"; for the gyro or accelerometer the sample is unusable
    # (orientation_covariance[0] = -1, no orientation, is the usual case and is fine: vifuse ignores it)
    unavailable: np.ndarray | None = None  # (N,) bool: angular_velocity or linear_acceleration covariance[0] == -1


@dataclass
class PoseColumns:
    t_ns: np.ndarray
    position: np.ndarray  # (N, 3)
    quat_xyzw: np.ndarray  # (N, 4)
    child_frame_id: list[str] | None = None  # TransformStamped, TFMessage, Odometry
    frame_id: list[str] | None = None  # parent frame (header.frame_id): TFMessage only
    msg_index: np.ndarray | None = None  # TFMessage: the message (payload index) each row came from


@dataclass
class FrameRecord:
    t_ns: int
    encoding: str  # 'jpeg', 'png', ... for CompressedImage (format as given, lower case); Image.encoding
    width: int
    height: int
    data: bytes
    step: int = 0
    is_bigendian: int = 0


@dataclass
class CameraInfoRecord:
    t_ns: int
    width: int
    height: int
    distortion_model: str
    d: list[float]
    k: list[float]
    p: list[float] = field(default_factory=list)


# --------------------------------------------------------------------------------------------- fast


@functools.lru_cache(maxsize=64)
def _imu_dtype(length: int) -> np.dtype:
    p = length - _IMU_TAIL
    return np.dtype(
        {
            "names": ["enc", "sec", "nanosec", "flen", "gyro", "gcov0", "accel", "acov0"],
            "formats": ["<u2", "<i4", "<u4", "<u4", ("<f8", 3), ("<f8", 1), ("<f8", 3), ("<f8", 1)],
            "offsets": [0, 4, 8, 12, p + 104, p + 128, p + 200, p + 224],
            "itemsize": length,
        }
    )


@functools.lru_cache(maxsize=64)
def _pose_dtype(length: int, after_pose: int = 0) -> np.dtype:
    """Header, then (at ``length - after_pose - 56``) position and orientation float64s."""
    p = length - _POSE_TAIL - after_pose
    return np.dtype(
        {
            "names": ["enc", "sec", "nanosec", "flen", "position", "quat"],
            "formats": ["<u2", "<i4", "<u4", "<u4", ("<f8", 3), ("<f8", 4)],
            "offsets": [0, 4, 8, 12, p, p + 24],
            "itemsize": length,
        }
    )


def _batch_fixed(
    payloads: Sequence[bytes], dtype_for: Callable[[int], np.dtype], tail: int
) -> tuple[list[np.ndarray], list[np.ndarray | None]] | None:
    """Decode same-layout messages in one go; None if any payload is not plain CDR_LE of that layout.

    Returns (structured rows per payload length, input positions of those rows or None for "all, in order").
    """
    lengths = [len(b) for b in payloads]
    first = lengths[0]
    if lengths.count(first) == len(lengths):  # the usual case: one frame_id, one length
        groups: list[tuple[int, np.ndarray | None]] = [(first, None)]
    else:
        arr = np.asarray(lengths)
        groups = [(int(n), np.flatnonzero(arr == n)) for n in np.unique(arr)]
    rows_parts, order_parts = [], []
    for length, idx in groups:
        if length < 16 + tail:
            return None
        blob = b"".join(payloads) if idx is None else b"".join([payloads[i] for i in idx])
        rows = np.frombuffer(blob, dtype=dtype_for(length))
        # encapsulation CDR_LE, and the frame_id length must put the float64 block exactly at length - tail
        flen = rows["flen"]
        if (
            not np.all(rows["enc"] == 0x0100)
            or np.any(flen == 0)
            or np.any(4 + ((12 + flen.astype(np.int64) + 7) // 8) * 8 != length - tail)
        ):
            return None
        order_parts.append(idx)
        rows_parts.append(rows)
    return rows_parts, order_parts


def _stamps(rows: np.ndarray) -> np.ndarray:
    return rows["sec"].astype(np.int64) * 1_000_000_000 + rows["nanosec"].astype(np.int64)


def _gather(got: tuple[list[np.ndarray], list[np.ndarray | None]], n: int,
            *fields: tuple[str, int]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Time stamps and the named float fields of :func:`_batch_fixed` groups, back in input order."""
    parts, orders = got
    if orders[0] is None:  # one group, already in order
        return _stamps(parts[0]), [np.array(parts[0][name]) for name, _ in fields]
    t = np.empty(n, np.int64)
    out = [np.empty((n, width)) for _, width in fields]
    for rows, idx in zip(parts, orders, strict=True):
        t[idx] = _stamps(rows)
        for arr, (name, _) in zip(out, fields, strict=True):
            arr[idx] = rows[name]
    return t, out


def fast_imu(payloads: Sequence[bytes]) -> ImuColumns | None:
    """Vectorized ``sensor_msgs/msg/Imu`` decoding; None when the generic decoder must be used."""
    n = len(payloads)
    if n == 0:
        return ImuColumns(np.empty(0, np.int64), np.empty((0, 3)), np.empty((0, 3)))
    got = _batch_fixed(payloads, _imu_dtype, _IMU_TAIL)
    if got is None:
        return None
    t, (gyro, accel, gcov0, acov0) = _gather(got, n, ("gyro", 3), ("accel", 3), ("gcov0", 1), ("acov0", 1))
    return ImuColumns(t, gyro, accel, (gcov0[:, 0] == -1.0) | (acov0[:, 0] == -1.0))


def fast_pose_stamped(payloads: Sequence[bytes]) -> PoseColumns | None:
    """Vectorized ``geometry_msgs/msg/PoseStamped`` decoding; None when the generic decoder must be used."""
    n = len(payloads)
    if n == 0:
        return PoseColumns(np.empty(0, np.int64), np.empty((0, 3)), np.empty((0, 4)))
    got = _batch_fixed(payloads, _pose_dtype, _POSE_TAIL)
    if got is None:
        return None
    t, (pos, quat) = _gather(got, n, ("position", 3), ("quat", 4))
    return PoseColumns(t, pos, quat)


_POSE_COV = 288  # float64[36] covariance after the pose of a PoseWithCovariance
_ODOM_AFTER_POSE = 288 + 48 + 288  # pose covariance, twist, twist covariance


def fast_pose_with_covariance_stamped(payloads: Sequence[bytes]) -> PoseColumns | None:
    """Vectorized ``geometry_msgs/msg/PoseWithCovarianceStamped``; None when the generic decoder must be used."""
    n = len(payloads)
    if n == 0:
        return PoseColumns(np.empty(0, np.int64), np.empty((0, 3)), np.empty((0, 4)))
    got = _batch_fixed(payloads, functools.partial(_pose_dtype, after_pose=_POSE_COV), _POSE_TAIL + _POSE_COV)
    if got is None:
        return None
    t, (pos, quat) = _gather(got, n, ("position", 3), ("quat", 4))
    return PoseColumns(t, pos, quat)


def _fast_child_frame_pose(payloads: Sequence[bytes], after_pose: int) -> PoseColumns | None:
    """Header, child_frame_id, then a pose (7 float64) and ``after_pose`` bytes to the end of each message:
    TransformStamped (0) and Odometry (its covariance and twist); the child_frame_id string sets the offsets."""
    n = len(payloads)
    t = np.empty(n, np.int64)
    pos = np.empty((n, 3))
    quat = np.empty((n, 4))
    children: list[str] = []
    try:
        for i, b in enumerate(payloads):
            if bytes(b[:2]) != _LE:
                return None
            sec, nsec = _STAMP.unpack_from(b, 4)
            child, end = _string(b, _header_end(b))
            p = _align(end, 8)
            if p + _POSE_TAIL + after_pose != len(b):
                return None
            v = _F64x7.unpack_from(b, p)
            t[i] = _stamp_ns(sec, nsec)
            pos[i] = v[:3]
            quat[i] = v[3:]
            children.append(child)
    except (struct.error, CdrDecodeError):
        return None
    return PoseColumns(t, pos, quat, children)


def fast_odometry(payloads: Sequence[bytes]) -> PoseColumns | None:
    """``nav_msgs/msg/Odometry`` pose."""
    return _fast_child_frame_pose(payloads, _ODOM_AFTER_POSE)


def fast_tf_message(payloads: Sequence[bytes]) -> PoseColumns | None:
    """``tf2_msgs/msg/TFMessage``: one row per transform, with its message index, parent and child frames."""
    t, pos, quat, children, parents, index = [], [], [], [], [], []
    try:
        for i, b in enumerate(payloads):
            if bytes(b[:2]) != _LE:
                return None
            (count,) = _U32.unpack_from(b, 4)
            if count > (len(b) - 8) // 72:  # each transform is at least 72 bytes: a corrupt count
                return None
            pos_ = 8
            for _ in range(count):
                pos_ = _align(pos_, 4)
                sec, nsec = _STAMP.unpack_from(b, pos_)
                parent, end = _string(b, pos_ + 8)
                child, end = _string(b, end)
                p = _align(end, 8)
                if p + _POSE_TAIL > len(b):
                    return None
                v = _F64x7.unpack_from(b, p)
                t.append(_stamp_ns(sec, nsec))
                pos.append(v[:3])
                quat.append(v[3:])
                parents.append(parent)
                children.append(child)
                index.append(i)
                pos_ = p + _POSE_TAIL
            if pos_ != len(b):
                return None
    except (struct.error, CdrDecodeError):
        return None
    return PoseColumns(
        np.asarray(t, np.int64),
        np.asarray(pos, np.float64).reshape(-1, 3),
        np.asarray(quat, np.float64).reshape(-1, 4),
        children,
        parents,
        np.asarray(index, np.int64),
    )


def fast_transform_stamped(payloads: Sequence[bytes]) -> PoseColumns | None:
    """``geometry_msgs/msg/TransformStamped``."""
    return _fast_child_frame_pose(payloads, 0)


def fast_compressed_image(b: bytes) -> FrameRecord | None:
    if bytes(b[:2]) != _LE:
        return None
    try:
        sec, nsec = _STAMP.unpack_from(b, 4)
        fmt, end = _string(b, _header_end(b))
        pos = _align(end, 4)
        (n,) = _U32.unpack_from(b, pos)
        start = pos + 4
        if start + n > len(b):
            return None
    except (struct.error, CdrDecodeError):
        return None
    return FrameRecord(_stamp_ns(sec, nsec), fmt, 0, 0, bytes(b[start : start + n]))


@dataclass
class CompressedImageSpans:
    """Bulk ``sensor_msgs/msg/CompressedImage`` decoding result: where each image's bytes are."""

    t_ns: np.ndarray  # int64 header.stamp
    data_start: np.ndarray  # int64 offsets into the chunk buffer
    data_end: np.ndarray


def fast_compressed_image_batch(
    buffer: bytes, starts: np.ndarray, ends: np.ndarray
) -> CompressedImageSpans | None:
    """:func:`fast_compressed_image` for every payload ``buffer[starts[i]:ends[i]]``, without copying
    the image bytes or building a record per message: the stamps and where each image's bytes are.

    Same checks as the per-message decoder; None when any payload is not plain CDR_LE or is malformed
    (then decode per message, which falls back to the generic decoder).
    """
    unpack_u32, unpack_stamp = _U32.unpack_from, _STAMP.unpack_from
    t_ns, d0, d1 = [], [], []
    try:
        for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
            if buffer[s : s + 2] != _LE:
                return None
            sec, nsec = unpack_stamp(buffer, s + 4)
            (flen,) = unpack_u32(buffer, s + 12)
            end = 16 + flen  # payload-relative from here on
            if flen == 0 or s + end > e:
                return None
            pos = 4 + ((end - 1) // 4) * 4  # _align(end, 4)
            (n,) = unpack_u32(buffer, s + pos)
            end = pos + 4 + n
            if n == 0 or s + end > e:
                return None
            pos = 4 + ((end - 1) // 4) * 4
            (n,) = unpack_u32(buffer, s + pos)
            start = s + pos + 4
            if pos + 4 > e - s or start + n > e:
                return None
            t_ns.append(sec * 1_000_000_000 + nsec)
            d0.append(start)
            d1.append(start + n)
    except struct.error:
        return None
    return CompressedImageSpans(np.asarray(t_ns, np.int64), np.asarray(d0, np.int64), np.asarray(d1, np.int64))


@dataclass
class ImageSpans:
    """Bulk ``sensor_msgs/msg/Image`` decoding result: the fields and where each image's pixels are."""

    t_ns: np.ndarray  # int64 header.stamp
    height: np.ndarray  # int64
    width: np.ndarray
    encoding: list[str]
    is_bigendian: np.ndarray
    step: np.ndarray
    data_start: np.ndarray  # int64 offsets into the chunk buffer
    data_end: np.ndarray


def fast_image_batch(buffer: bytes, starts: np.ndarray, ends: np.ndarray) -> ImageSpans | None:
    """:func:`fast_image` for every payload ``buffer[starts[i]:ends[i]]`` without copying the pixels.

    Same checks as the per-message decoder; None when any payload is not plain CDR_LE or is malformed
    (then decode per message, which falls back to the generic decoder).
    """
    unpack_u32, unpack_stamp, unpack_2u32 = _U32.unpack_from, _STAMP.unpack_from, struct.Struct("<II").unpack_from
    t_ns, hs, ws, encs, bigs, steps, d0, d1 = [], [], [], [], [], [], [], []
    enc_cache: dict[bytes, str] = {}
    try:
        for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
            if buffer[s : s + 2] != _LE:
                return None
            sec, nsec = unpack_stamp(buffer, s + 4)
            (flen,) = unpack_u32(buffer, s + 12)
            end = 16 + flen  # payload-relative from here on
            if flen == 0 or s + end > e:
                return None
            pos = 4 + ((end - 1) // 4) * 4  # _align(end, 4)
            height, width = unpack_2u32(buffer, s + pos)
            (n,) = unpack_u32(buffer, s + pos + 8)
            end = pos + 12 + n
            if n == 0 or s + end + 1 > e:  # the encoding string and is_bigendian
                return None
            raw_enc = bytes(buffer[s + pos + 12 : s + end - 1])
            enc = enc_cache.get(raw_enc)
            if enc is None:
                enc = enc_cache[raw_enc] = raw_enc.decode("utf-8", errors="replace")
            is_big = buffer[s + end]
            pos = 4 + ((end + 1 - 1) // 4) * 4  # _align(end + 1, 4)
            step, n = unpack_2u32(buffer, s + pos)
            start = s + pos + 8
            if start + n > e:
                return None
            t_ns.append(sec * 1_000_000_000 + nsec)
            hs.append(height)
            ws.append(width)
            encs.append(enc)
            bigs.append(is_big)
            steps.append(step)
            d0.append(start)
            d1.append(start + n)
    except struct.error:
        return None

    def i64(v: list[int]) -> np.ndarray:
        return np.asarray(v, np.int64)

    return ImageSpans(i64(t_ns), i64(hs), i64(ws), encs, i64(bigs), i64(steps), i64(d0), i64(d1))


def fast_image(b: bytes) -> FrameRecord | None:
    if bytes(b[:2]) != _LE:
        return None
    try:
        sec, nsec = _STAMP.unpack_from(b, 4)
        pos = _align(_header_end(b), 4)
        height, width = struct.unpack_from("<II", b, pos)
        enc, end = _string(b, pos + 8)
        is_big = b[end]
        pos = _align(end + 1, 4)
        step, n = struct.unpack_from("<II", b, pos)
        start = pos + 8
        if start + n > len(b):
            return None
    except (struct.error, CdrDecodeError, IndexError):
        return None
    return FrameRecord(_stamp_ns(sec, nsec), enc, width, height, bytes(b[start : start + n]), step, is_big)


def fast_camera_info(b: bytes) -> CameraInfoRecord | None:
    if bytes(b[:2]) != _LE:
        return None
    try:
        sec, nsec = _STAMP.unpack_from(b, 4)
        pos = _align(_header_end(b), 4)
        height, width = struct.unpack_from("<II", b, pos)
        model, end = _string(b, pos + 8)
        pos = _align(end, 4)
        (nd,) = _U32.unpack_from(b, pos)
        pos = _align(pos + 4, 8) if nd else pos + 4
        d = list(struct.unpack_from(f"<{nd}d", b, pos))
        pos = _align(pos + 8 * nd, 8)
        k = list(struct.unpack_from("<9d", b, pos))
        p = list(struct.unpack_from("<12d", b, pos + 72 + 72))
    except (struct.error, CdrDecodeError):
        return None
    return CameraInfoRecord(_stamp_ns(sec, nsec), width, height, model, d, k, p)


# --------------------------------------------------------------------------------------------- generic


class GenericDecoder:
    """``mcap_ros2``'s dynamic decoder for one schema (slow: about 5x the raw read rate)."""

    def __init__(self, schema_name: str, schema_text: str):
        from mcap_ros2._dynamic import generate_dynamic

        types = generate_dynamic(schema_name, schema_text)
        if schema_name not in types:
            raise CdrDecodeError(f"cannot parse the ros2msg definition of {schema_name}")
        self.name = schema_name
        self._decode = types[schema_name]

    def __call__(self, payload: bytes | memoryview) -> Any:
        check_encapsulation(payload)
        try:
            return self._decode(bytes(payload))
        except Exception as exc:  # the generic decoder raises assorted errors on bad bytes
            raise CdrDecodeError(f"{type(exc).__name__}: {exc}") from exc

    def imu(self, payloads: Sequence[bytes]) -> ImuColumns:
        n = len(payloads)
        t, g, a = np.empty(n, np.int64), np.empty((n, 3)), np.empty((n, 3))
        unavailable = np.zeros(n, bool)
        for i, b in enumerate(payloads):
            m = self(b)
            t[i] = _stamp_ns(m.header.stamp.sec, m.header.stamp.nanosec)
            w, f = m.angular_velocity, m.linear_acceleration
            g[i] = (w.x, w.y, w.z)
            a[i] = (f.x, f.y, f.z)
            unavailable[i] = m.angular_velocity_covariance[0] == -1.0 or m.linear_acceleration_covariance[0] == -1.0
        return ImuColumns(t, g, a, unavailable)

    def pose_stamped(self, payloads: Sequence[bytes]) -> PoseColumns:
        n = len(payloads)
        t, p, q = np.empty(n, np.int64), np.empty((n, 3)), np.empty((n, 4))
        for i, b in enumerate(payloads):
            m = self(b)
            t[i] = _stamp_ns(m.header.stamp.sec, m.header.stamp.nanosec)
            pp, qq = m.pose.position, m.pose.orientation
            p[i] = (pp.x, pp.y, pp.z)
            q[i] = (qq.x, qq.y, qq.z, qq.w)
        return PoseColumns(t, p, q)

    def transform_stamped(self, payloads: Sequence[bytes]) -> PoseColumns:
        n = len(payloads)
        t, p, q = np.empty(n, np.int64), np.empty((n, 3)), np.empty((n, 4))
        children = []
        for i, b in enumerate(payloads):
            m = self(b)
            t[i] = _stamp_ns(m.header.stamp.sec, m.header.stamp.nanosec)
            pp, qq = m.transform.translation, m.transform.rotation
            p[i] = (pp.x, pp.y, pp.z)
            q[i] = (qq.x, qq.y, qq.z, qq.w)
            children.append(m.child_frame_id)
        return PoseColumns(t, p, q, children)

    def pose_with_covariance_stamped(self, payloads: Sequence[bytes]) -> PoseColumns:
        n = len(payloads)
        t, p, q = np.empty(n, np.int64), np.empty((n, 3)), np.empty((n, 4))
        for i, b in enumerate(payloads):
            m = self(b)
            t[i] = _stamp_ns(m.header.stamp.sec, m.header.stamp.nanosec)
            pp, qq = m.pose.pose.position, m.pose.pose.orientation
            p[i] = (pp.x, pp.y, pp.z)
            q[i] = (qq.x, qq.y, qq.z, qq.w)
        return PoseColumns(t, p, q)

    def odometry(self, payloads: Sequence[bytes]) -> PoseColumns:
        out = self.pose_with_covariance_stamped(payloads)
        out.child_frame_id = [self(b).child_frame_id for b in payloads]
        return out

    def tf_message(self, payloads: Sequence[bytes]) -> PoseColumns:
        t, p, q, children, parents, index = [], [], [], [], [], []
        for i, b in enumerate(payloads):
            for tr in self(b).transforms:
                t.append(_stamp_ns(tr.header.stamp.sec, tr.header.stamp.nanosec))
                pp, qq = tr.transform.translation, tr.transform.rotation
                p.append((pp.x, pp.y, pp.z))
                q.append((qq.x, qq.y, qq.z, qq.w))
                parents.append(tr.header.frame_id)
                children.append(tr.child_frame_id)
                index.append(i)
        return PoseColumns(
            np.asarray(t, np.int64),
            np.asarray(p, np.float64).reshape(-1, 3),
            np.asarray(q, np.float64).reshape(-1, 4),
            children,
            parents,
            np.asarray(index, np.int64),
        )

    def compressed_image(self, b: bytes) -> FrameRecord:
        m = self(b)
        t = _stamp_ns(m.header.stamp.sec, m.header.stamp.nanosec)
        return FrameRecord(t, m.format, 0, 0, bytes(m.data))

    def image(self, b: bytes) -> FrameRecord:
        m = self(b)
        return FrameRecord(
            _stamp_ns(m.header.stamp.sec, m.header.stamp.nanosec),
            m.encoding,
            int(m.width),
            int(m.height),
            bytes(m.data),
            int(m.step),
            int(m.is_bigendian),
        )

    def camera_info(self, b: bytes) -> CameraInfoRecord:
        m = self(b)
        return CameraInfoRecord(
            _stamp_ns(m.header.stamp.sec, m.header.stamp.nanosec),
            int(m.width),
            int(m.height),
            m.distortion_model,
            [float(x) for x in m.d],
            [float(x) for x in m.k],
            [float(x) for x in m.p],
        )


SUPPORTED_TYPES = {
    "imu": (ros2_msgs.IMU,),
    "camera": (ros2_msgs.COMPRESSED_IMAGE, ros2_msgs.IMAGE),
    "mocap": (
        ros2_msgs.POSE_STAMPED,
        ros2_msgs.TRANSFORM_STAMPED,
        ros2_msgs.TF_MESSAGE,
        ros2_msgs.ODOMETRY,
        ros2_msgs.POSE_WITH_COVARIANCE_STAMPED,
    ),
    "camera_info": (ros2_msgs.CAMERA_INFO,),
}


def normalize_type_name(name: str) -> str:
    """``sensor_msgs/Imu`` (ROS 1 style, some converters) -> ``sensor_msgs/msg/Imu``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


class MessageDecoder:
    """Decode the payloads of one channel: the fast path first, the generic decoder where it declines.

    ``use_fast=False`` forces the generic decoder (used by the tests that compare both).
    """

    def __init__(self, schema_name: str, schema_text: str, use_fast: bool = True):
        self.type = normalize_type_name(schema_name)
        self._schema_name, self._schema_text = schema_name, schema_text
        self._generic: GenericDecoder | None = None
        self.use_fast = use_fast
        self.fallbacks = 0  # messages that went through the generic decoder

    @property
    def generic(self) -> GenericDecoder:
        if self._generic is None:
            self._generic = GenericDecoder(self._schema_name, self._schema_text)
        return self._generic

    def imu(self, payloads: Sequence[bytes]) -> ImuColumns:
        out = fast_imu(payloads) if self.use_fast else None
        if out is None:
            self.fallbacks += len(payloads)
            out = self.generic.imu(payloads)
        return out

    def pose(self, payloads: Sequence[bytes]) -> PoseColumns:
        """Poses of any mocap type (``SUPPORTED_TYPES["mocap"]``)."""
        fast, generic = {
            ros2_msgs.POSE_STAMPED: (fast_pose_stamped, "pose_stamped"),
            ros2_msgs.TRANSFORM_STAMPED: (fast_transform_stamped, "transform_stamped"),
            ros2_msgs.TF_MESSAGE: (fast_tf_message, "tf_message"),
            ros2_msgs.ODOMETRY: (fast_odometry, "odometry"),
            ros2_msgs.POSE_WITH_COVARIANCE_STAMPED: (fast_pose_with_covariance_stamped, "pose_with_covariance_stamped"),
        }[self.type]
        out = fast(payloads) if self.use_fast else None
        if out is None:
            self.fallbacks += len(payloads)
            out = getattr(self.generic, generic)(payloads)
        return out

    def frame(self, payload: bytes) -> FrameRecord:
        if self.type == ros2_msgs.COMPRESSED_IMAGE:
            out = fast_compressed_image(payload) if self.use_fast else None
            if out is None:
                self.fallbacks += 1
                out = self.generic.compressed_image(payload)
            return out
        out = fast_image(payload) if self.use_fast else None
        if out is None:
            self.fallbacks += 1
            out = self.generic.image(payload)
        return out

    def camera_info(self, payload: bytes) -> CameraInfoRecord:
        out = fast_camera_info(payload) if self.use_fast else None
        if out is None:
            self.fallbacks += 1
            out = self.generic.camera_info(payload)
        return out
