"""``vifuse ingest RIG.yaml --out OUT/``: every recording the rig names -> one Parquet dataset.

Output (see ``schemas/``): ``imu``, ``frames``, ``mocap`` (hive-partitioned by agent), ``camera_info``,
``bearings`` (only with an external bearings CSV), ``rig.yaml`` (normalized: absolute paths, the Kalibr
files copied to ``calibration/``, or written there from EuRoC sensor.yaml / ROS CameraInfo) and
``manifest.json`` (``schemas/manifest.jsonschema.json``).

Behaviour:

- **Lossless**: every message of a rig stream lands in a table or is counted in the manifest under
  ``left_out`` with a reason (``nan_or_inf``, ``duplicate_timestamp``, ``undecodable_image``,
  ``undecodable_message``, ``invalid_quaternion``, ``tracking_lost``, ``corrupt_chunk``...); messages of
  topics the rig does not name are counted under ``unknown_topic``. Out-of-order time stamps are
  sorted (``repaired.out_of_order_sorted``), never dropped. Duplicates: the first in file order is kept;
  mocap poses that share a time stamp but differ (which is right cannot be told) are all left out
  (``duplicate_timestamp_conflicting``, warned), so the truth interpolates between their neighbours.
- **Checked**: a mocap pose file in the EuRoC layout (CSV or ASL) is checked against the agent's IMU for
  its position unit and quaternion order (:mod:`vifuse_cli.io.mocap_checks`); what the data show clearly
  is applied with a warning naming the file (``repaired.position_unit_*``, ``repaired.quaternion_order_*``),
  unless the rig states ``mocap.position_unit`` / ``mocap.quaternion_order``.
- **Split IMU topics**: ``imu.accel_topic`` + ``imu.gyro_topic`` (Intel RealSense) are merged onto the gyro
  stamps, the accelerometer linearly interpolated (``left_out.outside_accel_span`` / ``accel_gap``).
- **Streaming**: sources are read in bounded batches. IMU and mocap rows go to scratch Parquet
  files and are sorted per agent at the end holding only their numeric columns; frames go to an
  uncompressed scratch file per camera with small row groups, and are re-emitted in time order by reading
  only the row groups each output slice needs. Memory does not grow with the image data.
- **Atomic**: the whole dataset is built in a hidden sibling folder renamed onto OUT at the end; a failed
  ingest leaves a previous OUT untouched. An existing OUT that is not a vifuse dataset is never replaced.
- **Repeatable**: same inputs, same tables (no wall-clock value in any table).
"""

from __future__ import annotations

import contextlib
import difflib
import hashlib
import heapq
import logging
import os
import shutil
from collections import defaultdict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import yaml

from vifuse_cli import __version__
from vifuse_cli.errors import MissingStreamError, OutputError, RecordingError, RigError
from vifuse_cli.io import asl as asl_io
from vifuse_cli.io import mocap_checks, ros2_msgs
from vifuse_cli.io.bearings_csv import read_bearings_csv
from vifuse_cli.io.cdr import (
    SUPPORTED_TYPES,
    CameraInfoRecord,
    CdrDecodeError,
    ImuColumns,
    MessageDecoder,
    UnsupportedEncapsulationError,
    fast_compressed_image,
    fast_compressed_image_batch,
    fast_image_batch,
    normalize_type_name,
)
from vifuse_cli.io.images import (
    RAW_CHANNELS,
    YUV422_TO_BGR,
    JpegSizeCache,
    check_compressed,
    check_compressed_batch,
    check_raw,
    yuv422_to_bgr8,
)
from vifuse_cli.io.mcap_reader import Batch, ChannelInfo, McapFile, describe_topics, mcap_files
from vifuse_cli.io.rig import (
    AgentConfig,
    CameraConfig,
    MocapConfig,
    Rig,
    load_kalibr_camchain,
    load_rig,
    load_yaml_text,
    validate_rig_document,
)
from vifuse_cli.io.store import TableWriter, atomic_path, write_json_atomic, write_table
from vifuse_cli.schemas import load_json_schema

logger = logging.getLogger("vifuse")

DUPLICATE_WARN_FRACTION = 100  # warn when more than 1 in this many IMU/mocap samples repeat a time stamp
SCRATCH_ROWS = 65536  # IMU/mocap rows buffered per agent before a scratch write
IMU_MERGE = 4096  # IMU messages of one channel decoded together (a chunk holds a few dozen: per-call costs)
FRAME_GROUP = 128  # frames per row group (scratch and output): streaming readers load one at a time
FRAME_GROUP_BYTES = 16 << 20  # ... or fewer: a row group is closed once its image bytes reach this
FRAME_WRITES_IN_FLIGHT = 2  # row groups queued for the writer thread, over all camera streams
REORDER_FRAMES = 256  # reorder buffer: at most this many frames per camera stream
REORDER_BYTES = 64 << 20  # ... and at most this many image bytes over all camera streams together
KEEP_CHUNK_FRACTION = 4  # frames reference their chunk buffer when their bytes are >= 1/4 of it, else copied
CAMERA = "cam0"
SUPPORTED_SCHEMA_ENCODING = "ros2msg"
SUPPORTED_MESSAGE_ENCODING = "cdr"

SPLIT_IMU_KINDS = {"imu_accel": "accel", "imu_gyro": "gyro"}  # Role.kind -> half of a split IMU
SHAREABLE_MOCAP_TYPES = (ros2_msgs.TRANSFORM_STAMPED, ros2_msgs.TF_MESSAGE)  # rows go by child_frame_id

ZERO_STAMP = "zero_header_stamp_log_time_used"  # repaired: header.stamp 0 (driver never set it) -> log time

_IMU_COLS = ["t_ns", "gx", "gy", "gz", "ax", "ay", "az", "log_t_ns"]
_MOCAP_COLS = ["t_ns", "px", "py", "pz", "qx", "qy", "qz", "qw", "log_t_ns"]
_VECTOR_COLS = ["t_ns", "x", "y", "z", "log_t_ns"]  # one half of a split IMU (accel_topic / gyro_topic)
SPLIT_IMU_MAX_GAP = 5.0  # an accelerometer gap over this many median intervals is not interpolated across
DUPLICATE_POSITION_TOL = 1e-6  # m: mocap poses at one stamp closer than this (and ...
DUPLICATE_ANGLE_TOL = 1e-6  # rad: ... than this) are one pose sent twice, not a conflict


# ============================================================================================ accounting


@dataclass
class StreamStats:
    """Per-stream bookkeeping for the manifest: ``agent/imu``, ``alpha/mocap``, ``alpha/cam0``..."""

    source: str
    received: int = 0
    rows: int = 0
    t_min_ns: int | None = None
    t_max_ns: int | None = None
    left_out: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    repaired: dict[str, int] = field(default_factory=lambda: defaultdict(int))


class Accounting:
    def __init__(self) -> None:
        self.streams: dict[str, StreamStats] = {}
        self.warnings: list[str] = []
        self.unknown_topics: dict[str, dict[str, Any]] = {}

    def stream(self, key: str, source: str = "") -> StreamStats:
        if key not in self.streams:
            self.streams[key] = StreamStats(source)
        return self.streams[key]

    def warn(self, msg: str) -> None:
        logger.warning(msg)
        self.warnings.append(msg)


# ============================================================================================ collectors


class NumericCollector:
    """IMU or mocap rows of every agent: scratch Parquet per agent, sorted + deduplicated at the end."""

    def __init__(self, scratch: Path, table: str, columns: list[str], acct: Accounting):
        self.scratch = scratch / table
        self.scratch.mkdir(parents=True, exist_ok=True)
        self.table, self.columns, self.acct = table, columns, acct
        self._schema = pa.schema([pa.field(c, pa.int64() if c.endswith("t_ns") else pa.float64()) for c in columns])
        self._writers: dict[str, pq.ParquetWriter] = {}
        self._buffers: dict[str, list[dict[str, Any]]] = {}
        self._buffered: dict[str, int] = {}
        self.agents: list[str] = []
        self.rate_p95: dict[str, float] = {}  # agent -> 95th percentile of its rotation rate, rad/s (see finish)
        self.kept: dict[str, pa.Table] = {}  # agent -> its sorted rows, for the agents finish was asked to keep

    def add(self, agent: str, cols: dict[str, np.ndarray], stream_key: str) -> None:
        st = self.acct.stream(stream_key)
        n = len(cols["t_ns"])
        st.received += n
        if n == 0:
            return
        value_cols = [c for c in self.columns if c not in ("t_ns", "log_t_ns")]
        finite = np.ones(n, bool)
        for c in value_cols:
            finite &= np.isfinite(cols[c])
        keep = finite
        if not finite.all():
            st.left_out["nan_or_inf"] += int((~finite).sum())
        if self.table == "mocap":
            qn = np.sqrt(sum(np.square(cols[c]) for c in ("qx", "qy", "qz", "qw")))
            bad_q = finite & ~((qn > 0.5) & (qn < 2.0))
            if bad_q.any():
                st.left_out["invalid_quaternion"] += int(bad_q.sum())
            keep = finite & ~bad_q
        all_kept = bool(keep.all())
        m = n if all_kept else int(keep.sum())
        if m == 0:
            return
        if agent not in self._buffers:
            self._buffers[agent] = []
            self._buffered[agent] = 0
            self.agents.append(agent)
        block = {}
        for c in self.columns:
            v = cols.get(c)
            if v is None:  # log_t_ns absent (CSV sources)
                block[c] = None
            else:
                v = np.asarray(v)  # callers hand over fresh arrays: kept as is until the flush copies them
                block[c] = v if all_kept else v[keep]
        block["_n"] = m  # type: ignore[assignment]
        self._buffers[agent].append(block)
        self._buffered[agent] += m
        if self._buffered[agent] >= SCRATCH_ROWS:
            self._flush(agent)

    def _flush(self, agent: str) -> None:
        blocks = self._buffers.get(agent)
        if not blocks:
            return
        arrays = []
        for c in self.columns:
            f = self._schema.field(c)
            if all(b[c] is not None for b in blocks):  # one numpy concatenation, one zero-copy Arrow array
                arrays.append(pa.array(np.concatenate([b[c] for b in blocks]), type=f.type))
                continue
            parts = [pa.array(b[c], type=f.type) if b[c] is not None else pa.nulls(b["_n"], f.type) for b in blocks]
            arrays.append(pa.chunked_array(parts, type=f.type).combine_chunks())
        if agent not in self._writers:
            self._writers[agent] = pq.ParquetWriter(
                self.scratch / f"{agent}.parquet", self._schema, compression="none", use_dictionary=False
            )
        self._writers[agent].write_table(pa.Table.from_arrays(arrays, schema=self._schema))
        self._buffers[agent] = []
        self._buffered[agent] = 0

    def sorted_table(self, agent: str, key: str) -> pa.Table:
        """The agent's rows in time order, duplicates resolved (counted and warned on stream ``key``)."""
        self._flush(agent)
        writer = self._writers.pop(agent, None)
        if writer is not None:
            writer.close()
        st = self.acct.stream(key)
        tbl = pq.read_table(self.scratch / f"{agent}.parquet")
        t = tbl.column("t_ns").to_numpy()
        if self.table == "mocap":
            order, ooo, dup, conflicts = sort_and_resolve_pose_duplicates(
                t, np.column_stack([tbl.column(c).to_numpy() for c in ("px", "py", "pz")]),
                np.column_stack([tbl.column(c).to_numpy() for c in ("qx", "qy", "qz", "qw")]))
        else:
            order, ooo, dup = sort_and_dedupe(t)
            conflicts = None
        if ooo:
            st.repaired["out_of_order_sorted"] += ooo
        if dup:
            st.left_out["duplicate_timestamp"] += dup
            if dup * DUPLICATE_WARN_FRACTION > len(t):
                self.acct.warn(
                    f"{key}: {dup} of {len(t)} {self.table} samples repeat an earlier "
                    "time stamp and are left out (only the first of each is kept): does the driver "
                    "stamp several samples with one time?"
                )
        if conflicts is not None:
            st.left_out["duplicate_timestamp_conflicting"] += conflicts.rows
            self.acct.warn(
                f"{key} ({st.source}): {conflicts.stamps} time stamps carry {conflicts.rows} different poses "
                f"(the first at t_ns {conflicts.first_t_ns}; up to {conflicts.max_position_m * 1e3:.3g} mm and "
                f"{np.degrees(conflicts.max_angle_rad):.3g} deg apart): which pose belongs to the stamp cannot "
                "be told, so all of them are left out and the truth interpolates between their neighbours"
                + (": does the driver stamp several poses with one time?"
                   if conflicts.rows * DUPLICATE_WARN_FRACTION > len(t) else "")
            )
        return tbl.take(pa.array(order))

    def finish(self, out_dir: Path, stream_key: Callable[[str], str],
               transform: Callable[[str, pa.Table], pa.Table] | None = None,
               keep: Sequence[str] = ()) -> dict[str, int]:
        """Write the table: every agent's rows sorted, duplicates resolved, then ``transform(agent, rows)``
        (the mocap file checks). The sorted rows of the agents in ``keep`` stay in ``self.kept``."""
        rows: dict[str, int] = {}
        with TableWriter(out_dir, self.table, use_dictionary=False) as writer:
            for agent in sorted(self.agents):
                st = self.acct.stream(stream_key(agent))
                tbl = self.sorted_table(agent, stream_key(agent))
                if transform is not None:
                    tbl = transform(agent, tbl)
                if agent in keep:
                    self.kept[agent] = tbl
                tbl = tbl.append_column("agent", pa.array([agent] * tbl.num_rows, pa.string()))
                writer.write(tbl)
                st.rows = tbl.num_rows
                rows[agent] = tbl.num_rows
                rate = rotation_rate_p95(tbl, self.table)
                if rate is not None:
                    self.rate_p95[agent] = rate
                if tbl.num_rows:
                    ts = tbl.column("t_ns").to_numpy()
                    st.t_min_ns, st.t_max_ns = int(ts[0]), int(ts[-1])
                del tbl
        return rows


def binary_column(refs: Sequence[tuple[Any, int, int]], type_: pa.DataType = pa.large_binary()) -> pa.ChunkedArray:
    """A binary column from ``(buffer, offset, length)`` references, without copying any bytes.

    Consecutive references that are adjacent in the same buffer (frames of one chunk, in order) become
    one Arrow array over that buffer; every other reference becomes a one-value array over its own
    buffer. All arrays share one offsets buffer (each starts at its own position in it), so a row group
    of frames scattered over many chunk buffers costs one small numpy array, not a copy of the images.
    ``pa.binary()`` (32-bit offsets) is built the same way when every offset fits, which is always the
    case for chunk buffers and single images: a cast from ``large_binary`` would copy every image.
    """
    bounds: list[int] = []  # value boundaries of every run, run after run
    runs: list[list[Any]] = []  # [buffer, first index in bounds, number of values]
    last_buf, last_end = None, -1
    for buf, off, n in refs:
        if buf is last_buf and off == last_end:
            runs[-1][2] += 1
        else:
            runs.append([buf, len(bounds), 1])
            bounds.append(off)
        last_buf, last_end = buf, off + n
        bounds.append(last_end)
    small = type_ == pa.binary() and (not bounds or max(bounds) < 2**31)
    built = pa.binary() if small else pa.large_binary()
    offsets = pa.py_buffer(np.asarray(bounds, np.int32 if small else np.int64))
    data_buffers: dict[int, pa.Buffer] = {}
    chunks = []
    for buf, first, count in runs:
        data = data_buffers.get(id(buf))
        if data is None:
            data = data_buffers[id(buf)] = pa.py_buffer(buf)
        chunks.append(pa.Array.from_buffers(built, count, [None, offsets, data], 0, first))
    col = pa.chunked_array(chunks, type=built)
    return col if built == type_ else col.cast(type_)


GYRO_FULL_SCALE = np.deg2rad(2000.0)  # rad/s: the largest range of common MEMS gyros (+-2000 deg/s)
RATE_SAMPLE = 200_000  # rows used for the rotation-rate percentiles (evenly spread over the flight)


def rotation_rate_p95(tbl: pa.Table, table: str) -> float | None:
    """95th percentile of an agent's rotation rate in rad/s: ``|gyro|`` for the IMU, the angle between
    consecutive mocap orientations over their time step for mocap. For the unit checks of
    :meth:`Ingest.check_units`; None when there are too few rows."""
    n = tbl.num_rows
    step = max(1, n // RATE_SAMPLE)
    if table == "imu":
        if n < 10:
            return None
        w = np.column_stack([tbl.column(c).to_numpy()[::step] for c in ("gx", "gy", "gz")])
        return float(np.percentile(np.linalg.norm(w, axis=1), 95))
    if table == "mocap" and n >= 20:
        idx = np.arange(0, n - 1, step)
        q = np.column_stack([tbl.column(c).to_numpy() for c in ("qx", "qy", "qz", "qw")])
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        t = tbl.column("t_ns").to_numpy()
        dt = (t[idx + 1] - t[idx]) * 1e-9
        dot = np.clip(np.abs(np.sum(q[idx] * q[idx + 1], axis=1)), 0.0, 1.0)
        ok = dt > 0
        if ok.sum() < 10:
            return None
        return float(np.percentile(2.0 * np.arccos(dot[ok]) / dt[ok], 95))
    return None


def stamp_or_log_time(t_ns: np.ndarray, log_t_ns: np.ndarray, st: StreamStats) -> np.ndarray:
    """``header.stamp`` times, with the recorder's log time where the stamp is 0.

    Some drivers never fill ``header.stamp`` (it stays 0 s 0 ns): without this every message would share
    one time and all but one be left out as duplicates. Counted in ``repaired[ZERO_STAMP]``.
    """
    zero = t_ns == 0
    if not zero.any():
        return t_ns
    st.repaired[ZERO_STAMP] += int(zero.sum())
    return np.where(zero, np.asarray(log_t_ns, np.int64), t_ns)


@dataclass
class PoseConflicts:
    """Mocap time stamps that carry different poses (:func:`sort_and_resolve_pose_duplicates`)."""

    stamps: int  # time stamps with more than one distinct pose
    rows: int  # rows at those stamps (all left out)
    first_t_ns: int
    max_position_m: float
    max_angle_rad: float


def sort_and_resolve_pose_duplicates(t: np.ndarray, position: np.ndarray, quat_xyzw: np.ndarray,
                                     ) -> tuple[np.ndarray, int, int, PoseConflicts | None]:
    """:func:`sort_and_dedupe` for poses: rows repeating a stamp *and* its pose (within
    ``DUPLICATE_POSITION_TOL`` / ``DUPLICATE_ANGLE_TOL``, quaternion sign ignored: a message sent twice)
    keep the first; a stamp with different poses keeps none of them (which is the pose at that time cannot
    be told; its neighbours still give the truth there).

    Returns (indices kept in time order, rows out of order, identical repeats left out, the conflicts or None).
    """
    t = np.asarray(t, dtype=np.int64)
    if len(t) == 0:
        return np.empty(0, np.int64), 0, 0, None
    ooo = int(np.count_nonzero(t[1:] < np.maximum.accumulate(t)[:-1]))
    order = np.argsort(t, kind="stable")
    ts = t[order]
    new_stamp = np.concatenate([[True], ts[1:] != ts[:-1]])
    if new_stamp.all():
        return order, ooo, 0, None
    group = np.cumsum(new_stamp) - 1
    first = order[np.flatnonzero(new_stamp)][group]  # each row's first row of its stamp
    p, q = np.asarray(position, dtype=float), np.asarray(quat_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    dp = np.linalg.norm(p[order] - p[first], axis=1)
    dot = np.clip(np.abs(np.sum(q[order] * q[first], axis=1)), 0.0, 1.0)
    angle = 2.0 * np.arccos(dot)
    differs = (dp > DUPLICATE_POSITION_TOL) | (angle > DUPLICATE_ANGLE_TOL)
    conflicting_group = np.zeros(int(group[-1]) + 1, bool)
    conflicting_group[group[differs]] = True
    in_conflict = conflicting_group[group]
    keep = new_stamp & ~in_conflict
    identical = int(np.count_nonzero(~new_stamp & ~in_conflict))
    conflicts = None
    if in_conflict.any():
        conflicts = PoseConflicts(int(conflicting_group.sum()), int(in_conflict.sum()), int(ts[in_conflict][0]),
                                  float(dp[in_conflict].max()), float(angle[in_conflict].max()))
    return order[keep], ooo, identical, conflicts


def sort_and_dedupe(t: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Stable time order, keeping the first of equal time stamps.

    Returns (indices into ``t`` to keep, in output order; rows that arrived out of order; duplicates).
    A row is out of order when its time is below the maximum of the rows before it.
    """
    t = np.asarray(t, dtype=np.int64)
    if len(t) == 0:
        return np.empty(0, np.int64), 0, 0
    running = np.maximum.accumulate(t)
    ooo = int(np.count_nonzero(t[1:] < running[:-1]))
    order = np.argsort(t, kind="stable")
    ts = t[order]
    dup = np.zeros(len(t), bool)
    dup[1:] = ts[1:] == ts[:-1]
    return order[~dup], ooo, int(dup.sum())


class _PendingMessages:
    """Messages of one channel collected over several chunks, to be decoded in one call.

    The payloads are copied out of the chunk buffers (IMU messages are a few hundred bytes), so
    collecting them never keeps a chunk buffer from being reused. :meth:`take` returns them in file
    order as one :class:`Batch`: decoding it gives the same rows as decoding the chunks' batches one
    by one.
    """

    def __init__(self, channel: ChannelInfo) -> None:
        self.channel = channel
        self.log_t: list[np.ndarray] = []
        self.payloads: list[bytes] = []
        self.n = 0

    def add(self, batch: Batch) -> int:
        self.log_t.append(batch.log_t_ns)
        self.payloads.extend([bytes(p) for p in batch.payloads])
        self.n += len(batch)
        return self.n

    def take(self) -> Batch:
        merged = Batch(self.channel, np.concatenate(self.log_t), list(self.payloads))
        self.log_t, self.payloads, self.n = [], [], 0
        return merged


class FrameCollector:
    """Encoded frames per agent, written straight into ``frames.parquet/agent=<a>/part-0.parquet``.

    Frames pass through a reorder buffer (a heap on ``t_ns`` per agent), so stamps that are locally out
    of order come out sorted without a second copy of the image bytes. The buffer is bounded twice: at
    most ``window`` frames per agent, and at most ``max_bytes`` image bytes over all agents together
    (when a new frame would exceed it, the oldest frame of the agent holding the most bytes is written
    out first): 256 small JPEGs are 15 MB, but 256 raw 640x480 rgb8 frames are 236 MB. A frame older
    than one already written (disorder deeper than the buffer) goes to a scratch file, and at the end
    that agent's output and the scratch are merged by an external sort that reads one row group at a
    time. Row groups hold ``FRAME_GROUP`` frames or fewer, closed early once their image bytes reach
    ``FRAME_GROUP_BYTES``, so a streaming reader (and the writer's queue) never holds more than a few
    tens of MB of images whatever the frame size. The ``data`` column is stored uncompressed (JPEG/PNG
    do not compress; zstd on them only costs time); the other columns use zstd like every table.
    """

    def __init__(
        self,
        out_dir: Path,
        scratch: Path,
        acct: Accounting,
        window: int = REORDER_FRAMES,
        max_bytes: int = REORDER_BYTES,
        group_bytes: int = FRAME_GROUP_BYTES,
    ):
        from vifuse_cli.schemas import load_table_schema

        self.schema = load_table_schema("frames")
        arrow = self.schema.arrow()
        self.file_schema = arrow.remove(arrow.get_field_index("agent"))
        self.folder = out_dir / "frames.parquet"
        self.scratch = scratch / "frames"
        self.acct, self.window, self.max_bytes, self.group_bytes = acct, window, max_bytes, group_bytes
        self.buffered_bytes = 0  # image bytes in the reorder buffers of all streams
        self.compression = {f.name: ("none" if f.name == "data" else "zstd") for f in self.file_schema}
        self._streams: dict[str, _FrameStream] = {}
        self.inflight: list[Any] = []  # futures of row-group writes (all streams), oldest first
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vifuse-frames")

    def output_writer(self, path: Path) -> pq.ParquetWriter:
        """Parquet writer for one agent's frames: no dictionary or statistics on the image bytes."""
        small = [f.name for f in self.file_schema if f.name != "data"]
        return pq.ParquetWriter(
            path, self.file_schema, compression=self.compression, use_dictionary=small, write_statistics=small
        )

    def add(
        self,
        agent: str,
        camera: str,
        t_ns: int,
        log_t_ns: int | None,
        encoding: str,
        width: int,
        height: int,
        data: bytes,
        stream_key: str,
    ) -> None:
        self.add_span(agent, camera, t_ns, log_t_ns, encoding, width, height, data, 0, len(data), stream_key)

    def add_span(
        self,
        agent: str,
        camera: str,
        t_ns: int,
        log_t_ns: int | None,
        encoding: str,
        width: int,
        height: int,
        buffer: Any,
        start: int,
        length: int,
        stream_key: str,
    ) -> None:
        """One frame whose bytes are ``buffer[start:start + length]`` (kept as a reference, see add_many)."""
        st = self._streams.get(agent)
        if st is None:
            st = self._streams[agent] = _FrameStream(self, agent, self.acct.stream(stream_key))
        st.add((t_ns, log_t_ns, camera, encoding, width, height, (buffer, start, length)))

    def add_many(
        self,
        agent: str,
        camera: str,
        t_ns: np.ndarray,
        log_t_ns: np.ndarray,
        encodings: Sequence[str],
        widths: np.ndarray,
        heights: np.ndarray,
        buffer: Any,
        starts: np.ndarray,
        ends: np.ndarray,
        stream_key: str,
    ) -> None:
        """Frames whose bytes are ``buffer[starts[i]:ends[i]]``, kept as references into ``buffer``
        (which must not change while referenced, like a chunk :attr:`Batch.buffer`): it stays alive
        until those rows are written."""
        st = self._streams.get(agent)
        if st is None:
            st = self._streams[agent] = _FrameStream(self, agent, self.acct.stream(stream_key))
        add = st.add
        for t, lt, enc, w, h, s, e in zip(
            t_ns.tolist(), log_t_ns.tolist(), encodings, widths.tolist(), heights.tolist(),
            starts.tolist(), ends.tolist(), strict=True
        ):
            add((t, lt, camera, enc, w, h, (buffer, s, e - s)))

    def finish(self) -> dict[str, int]:
        self.folder.mkdir(parents=True, exist_ok=True)
        rows = {}
        try:
            for agent in sorted(self._streams):
                rows[agent] = self._streams[agent].finish()
        finally:
            self.close()
        return rows

    def close(self) -> None:
        """Wait for queued writes and close every file (also on errors, so the temp folder can go)."""
        for f in self.inflight:
            with contextlib.suppress(Exception):
                f.result()
        self.inflight = []
        self.pool.shutdown(wait=True)
        for st in self._streams.values():
            for w in (st.writer, st.late):
                if w is not None:
                    with contextlib.suppress(Exception):
                        w.close()


class _FrameStream:
    def __init__(self, owner: FrameCollector, agent: str, stats: StreamStats):
        self.owner, self.agent, self.stats = owner, agent, stats
        self.heap: list[tuple[int, int, tuple]] = []
        self.heap_bytes = 0  # image bytes in the heap (counted in owner.buffered_bytes too)
        self.seq = 0
        self.max_in = None
        self.last_out: int | None = None
        self.pending: list[tuple] = []
        self.pending_bytes = 0
        self.writer: pq.ParquetWriter | None = None
        self.late: pq.ParquetWriter | None = None
        self.late_rows: list[tuple] = []
        self.late_bytes = 0
        self.rows = 0
        self.t_min: int | None = None
        folder = owner.folder / f"agent={agent}"
        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / "part-0.parquet"

    def add(self, row: tuple) -> None:
        t = row[0]
        if self.max_in is not None and t < self.max_in:
            self.stats.repaired["out_of_order_sorted"] += 1
        self.max_in = t if self.max_in is None else max(self.max_in, t)
        if self.last_out is not None and t <= self.last_out:
            if t == self.last_out:
                self.stats.left_out["duplicate_timestamp"] += 1
            else:  # deeper disorder than the window: merged at the end
                self.late_rows.append(row)
                self.late_bytes += row[6][2]
                if len(self.late_rows) >= FRAME_GROUP or self.late_bytes >= self.owner.group_bytes:
                    self._write_late()
            return
        heapq.heappush(self.heap, (t, self.seq, row))
        self.seq += 1
        n = row[6][2]
        self.heap_bytes += n
        owner = self.owner
        owner.buffered_bytes += n
        if len(self.heap) > owner.window:
            self.pop()
        while owner.buffered_bytes > owner.max_bytes:
            fullest = max(owner._streams.values(), key=lambda s: s.heap_bytes)
            if not fullest.heap:
                break
            fullest.pop()

    def pop(self) -> None:
        """Write out the oldest frame of the reorder buffer."""
        row = heapq.heappop(self.heap)[2]
        self.heap_bytes -= row[6][2]
        self.owner.buffered_bytes -= row[6][2]
        self._emit(row)

    def _emit(self, row: tuple) -> None:
        if self.last_out is not None and row[0] == self.last_out:
            self.stats.left_out["duplicate_timestamp"] += 1
            return
        self.last_out = row[0]
        if self.t_min is None:
            self.t_min = row[0]
        self.pending.append(row)
        self.pending_bytes += row[6][2]
        if len(self.pending) >= FRAME_GROUP or self.pending_bytes >= self.owner.group_bytes:
            self._write_pending()

    def _table(self, rows: list[tuple]) -> pa.Table:
        cols = list(zip(*rows, strict=True))
        names = ["t_ns", "log_t_ns", "camera", "encoding", "width", "height", "data"]
        schema = self.owner.file_schema
        arrays: dict[str, Any] = {
            n: pa.chunked_array([pa.array(c, type=schema.field(n).type)])
            for n, c in zip(names[:-1], cols[:-1], strict=True)
        }
        arrays["data"] = binary_column(cols[-1], schema.field("data").type)
        return pa.Table.from_arrays([arrays[f.name] for f in schema], schema=schema)

    def _write_pending(self) -> None:
        if not self.pending:
            return
        if self.writer is None:
            self.writer = self.owner.output_writer(self.path)
        table = self._table(self.pending)
        # pyarrow writes without the GIL: a writer thread overlaps the image bytes' I/O with reading;
        # at most FRAME_WRITES_IN_FLIGHT row groups queued over all streams, in order (one worker)
        inflight = self.owner.inflight
        while len(inflight) >= FRAME_WRITES_IN_FLIGHT:
            inflight.pop(0).result()
        inflight.append(self.owner.pool.submit(self.writer.write_table, table, row_group_size=FRAME_GROUP))
        self.rows += len(self.pending)
        self.pending = []
        self.pending_bytes = 0

    def _write_late(self) -> None:
        if not self.late_rows:
            return
        if self.late is None:
            self.owner.scratch.mkdir(parents=True, exist_ok=True)
            self.late = pq.ParquetWriter(
                self.owner.scratch / f"{self.agent}-late.parquet",
                self.owner.file_schema,
                compression="none",
                use_dictionary=False,
            )
        self.late.write_table(self._table(self.late_rows), row_group_size=FRAME_GROUP)
        self.late_rows = []
        self.late_bytes = 0

    def finish(self) -> int:
        while self.heap:
            self.pop()
        self._write_pending()
        inflight = self.owner.inflight
        while inflight:  # FIFO: this stream's row groups are written once every earlier one is
            inflight.pop(0).result()
        if self.writer is not None:
            self.writer.close()
        self._write_late()
        if self.late is not None:
            self.late.close()
            self._merge_late()
        self.stats.rows = self.rows
        if self.rows:
            t = pq.read_table(self.path, columns=["t_ns"]).column("t_ns")
            self.stats.t_min_ns, self.stats.t_max_ns = int(t[0].as_py()), int(t[-1].as_py())
        return self.rows

    def _merge_late(self) -> None:
        """External sort of (written output + late frames), one row group of each at a time."""
        scratch = self.owner.scratch
        sorted_path = scratch / f"{self.agent}-streamed.parquet"
        if self.path.exists():
            os.replace(self.path, sorted_path)
        files = [pq.ParquetFile(f) for f in (sorted_path, scratch / f"{self.agent}-late.parquet") if f.exists()]
        t = np.concatenate([f.read(columns=["t_ns"]).column("t_ns").to_numpy() for f in files])
        order, _, dup = sort_and_dedupe(t)
        if dup:
            self.stats.left_out["duplicate_timestamp"] += dup
        starts, groups = [0], []
        row_bytes = 1.0  # largest mean bytes per frame of any row group: sizes the output row groups
        for fi, f in enumerate(files):
            for g in range(f.num_row_groups):
                groups.append((fi, g))
                md = f.metadata.row_group(g)
                starts.append(starts[-1] + md.num_rows)
                if md.num_rows:
                    row_bytes = max(row_bytes, md.total_byte_size / md.num_rows)
        starts_arr = np.asarray(starts)
        per_group = int(max(1, min(FRAME_GROUP, self.owner.group_bytes // row_bytes)))
        writer = self.owner.output_writer(self.path)
        cache: dict[int, pa.Table] = {}
        for s in range(0, len(order), per_group):
            idx = order[s : s + per_group]
            need = np.unique(np.searchsorted(starts_arr, idx, side="right") - 1)
            for g in [g for g in cache if g not in need]:
                del cache[g]
            for g in need:
                if int(g) not in cache:
                    fi, rg = groups[int(g)]
                    cache[int(g)] = files[fi].read_row_group(rg)
            base = pa.concat_tables([cache[int(g)] for g in need])
            local = np.concatenate([np.arange(starts_arr[g], starts_arr[g + 1]) for g in need])
            writer.write_table(base.take(pa.array(np.searchsorted(local, idx))), row_group_size=FRAME_GROUP)
        writer.close()
        self.rows = len(order)


# ============================================================================================ plan


@dataclass
class Role:
    agent: str
    kind: str  # imu | camera | mocap | camera_info
    key: str  # rig key, for messages


@dataclass
class CameraCal:
    """Calibration resolved for one agent's camera, and where it came from."""

    camchain_doc: dict[str, Any] | None = None  # Kalibr camchain document (written to OUT/calibration)
    source: str = ""
    from_camera_info: bool = False


class Ingest:
    def __init__(self, rig: Rig, final_out: Path, tmp: Path, on_corrupt: str):
        self.rig, self.final_out, self.tmp, self.on_corrupt = rig, final_out, tmp, on_corrupt
        self.scratch = tmp / ".scratch"
        self.acct = Accounting()
        self.imu = NumericCollector(self.scratch, "imu", _IMU_COLS, self.acct)
        self.mocap = NumericCollector(self.scratch, "mocap", _MOCAP_COLS, self.acct)
        self.frames = FrameCollector(tmp, self.scratch, self.acct)
        self.inputs: list[dict[str, Any]] = []
        self.pending_hashes: list[tuple[dict[str, Any], McapFile, Any]] = []  # (input entry, file, hasher)
        self.cal: dict[str, CameraCal] = {}
        self.imu_kalibr: dict[str, dict[str, Any]] = {}
        self.t_b_m: dict[str, np.ndarray] = {}
        self.camera_info_msgs: dict[str, CameraInfoRecord] = {}
        self.mcap_reports: list[dict[str, Any]] = []
        self.jpeg_caches: dict[str, JpegSizeCache] = {}
        self.child_frames: dict[str, dict[str, str]] = {}  # by-child mocap topic -> child frame -> its parent
        self.bad_images: dict[str, tuple[str, str]] = {}  # agent -> (format field, why) of its first bad frame
        self.split_imu = {half: NumericCollector(self.scratch, f"imu_{half}", _VECTOR_COLS, self.acct)
                          for half in ("accel", "gyro")}  # imu.accel_topic / imu.gyro_topic, merged in read_mcap
        self.mocap_files: dict[str, tuple[Path, str]] = {}  # agent -> (pose file, format) for check_mocap_file
        self.mocap_assumed: dict[str, dict[str, str]] = {}  # agent -> what check_mocap_file found and applied

    # ---------------------------------------------------------------- inputs

    def add_input(
        self, path: Path, kind: str, sha: str | None = None, size: int | None = None, **extra: Any
    ) -> dict[str, Any]:
        """The manifest entry of an input (added once per path)."""
        path = Path(path)
        for entry in self.inputs:
            if entry["path"] == str(path):
                return entry
        if sha is None:
            sha, size = sha256_file(path)
        self.inputs.append({"path": str(path), "kind": kind, "size": int(size or 0), "sha256": sha, **extra})
        return self.inputs[-1]

    def finish_input_hashes(self) -> None:
        """The sha256 of the MCAP inputs, hashed while the rest of the ingest went on."""
        for entry, mf, hasher in self.pending_hashes:
            if mf.wait_for_hash():
                entry["sha256"], entry["size"] = hasher.hexdigest(), mf.size
            else:  # the scan's hash does not cover the file (it changed while being read): hash it again
                entry["sha256"], entry["size"] = sha256_file(Path(entry["path"]))
        self.pending_hashes = []

    # ---------------------------------------------------------------- run

    def run(self) -> None:
        try:
            self._run()
        finally:
            self.frames.close()  # no-op after a normal finish; on errors stops the writer thread
            for _, mf, _ in self.pending_hashes:  # on errors: stop the hash threads still running
                mf.cancel_hash()

    def _run(self) -> None:
        self.rig = rig = with_empty_blocks(self.rig)
        for name, a in rig.agents.items():
            if a.mocap is not None:
                self.t_b_m[name] = a.mocap.T_B_M
        mcap_groups: dict[Path, list[AgentConfig]] = defaultdict(list)
        for a in rig.agents.values():
            if a.source_kind == "mcap":
                mcap_groups[a.source].append(a)
            elif a.source_kind == "asl":
                self.read_asl_agent(a)
            else:
                self.read_csv_agent(a)
            self.read_file_overrides(a)
        for path, agents in mcap_groups.items():
            self.read_mcap(path, agents)
        for name, a in rig.agents.items():
            if a.camera is not None and name not in self.cal:
                self.resolve_camera_calibration(a)
        self.write_all()

    # ---------------------------------------------------------------- MCAP

    def mcap_roles(self, path: Path, agents: list[AgentConfig]) -> dict[str, list[Role]]:
        roles: dict[str, list[Role]] = defaultdict(list)
        for a in agents:
            k = f"agents.{a.name}"
            if a.imu.file is None and a.imu.split_topics:
                roles[a.imu.accel_topic].append(Role(a.name, "imu_accel", f"{k}.imu.accel_topic"))  # type: ignore[index]
                roles[a.imu.gyro_topic].append(Role(a.name, "imu_gyro", f"{k}.imu.gyro_topic"))  # type: ignore[index]
            elif a.imu.file is None:
                if not a.imu.topic:
                    raise RigError(
                        f"{self.rig.path}: key {k}.imu.topic is required: {path.name} is an MCAP file "
                        "(or give imu.file, a CSV log, or imu.accel_topic + imu.gyro_topic)"
                    )
                roles[a.imu.topic].append(Role(a.name, "imu", f"{k}.imu.topic"))
            if a.camera is not None and a.camera.folder is None:
                if not a.camera.topic:
                    raise RigError(
                        f"{self.rig.path}: key {k}.camera.topic is required for an MCAP source "
                        "(or give camera.folder, or omit camera)"
                    )
                roles[a.camera.topic].append(Role(a.name, "camera", f"{k}.camera.topic"))
                if a.camera.camera_info_topic:
                    roles[a.camera.camera_info_topic].append(Role(a.name, "camera_info", f"{k}.camera.camera_info_topic"))
            if a.mocap is not None and a.mocap.file is None:
                if not a.mocap.topic:
                    raise RigError(
                        f"{self.rig.path}: key {k}.mocap.topic is required for an MCAP source (or give mocap.file, or omit mocap)"
                    )
                roles[a.mocap.topic].append(Role(a.name, "mocap", f"{k}.mocap.topic"))
        for topic, rs in roles.items():
            kinds = {r.kind for r in rs}
            if len(kinds) > 1:
                raise RigError(f"{self.rig.path}: topic {topic} is used as both {' and '.join(sorted(kinds))}")
            if len(rs) > 1 and rs[0].kind != "mocap":
                raise RigError(
                    f"{self.rig.path}: topic {topic} is named by several agents "
                    f"({', '.join(r.agent for r in rs)}); only a TransformStamped or TFMessage mocap topic "
                    "can be shared (told apart by child_frame_id)"
                )
        return roles

    def check_channel(self, path: Path, ch: ChannelInfo, roles: list[Role], shared_types: set[str]) -> None:
        r = roles[0]
        if ch.schema_encoding != SUPPORTED_SCHEMA_ENCODING or ch.message_encoding != SUPPORTED_MESSAGE_ENCODING:
            raise RecordingError(
                f"{path}: topic {ch.topic} ({r.key}) has schema encoding {ch.schema_encoding or 'none'!r} "
                "and "
                f"message encoding {ch.message_encoding!r}; only ROS 2 'ros2msg' schemas with 'cdr' messages "
                "are supported (ros2idl, protobuf, json... are not)"
                + (
                    "; this MCAP holds ROS 1 messages (converted from a .bag?): convert them to ROS 2 "
                    "(e.g. with rosbags-convert)"
                    if ch.schema_encoding == "ros1msg" or ch.message_encoding == "ros1"
                    else ""
                )
            )
        ty = normalize_type_name(ch.schema_name)
        expected = SUPPORTED_TYPES["imu" if r.kind in SPLIT_IMU_KINDS else r.kind]
        if ty not in expected:
            raise RecordingError(
                f"{path}: topic {ch.topic} ({r.key}) has type {ch.schema_name}; expected {' or '.join(expected)}"
            )
        if len(roles) > 1 and ty not in SHAREABLE_MOCAP_TYPES:
            raise RigError(
                f"{self.rig.path}: topic {ch.topic} ({ty}) is named by several agents "
                f"({', '.join(x.agent for x in roles)}); only a TransformStamped or TFMessage topic can be "
                "shared (told apart by child_frame_id)"
            )

    def warn_zero_stamps(self, source: Path, roles: dict[str, list[Role]]) -> None:
        """One warning per stream whose messages had ``header.stamp = 0`` (their log time was used)."""
        for topic, rs in roles.items():
            for r in rs:
                st = self.acct.streams.get(self.key_for(r))
                n = st.repaired.get(ZERO_STAMP, 0) if st is not None else 0
                if n:
                    self.acct.warn(
                        f"{source}: topic {topic} ({r.key}): {n} of {st.received} messages have header.stamp = 0 "
                        "(the driver does not stamp them): their recorder log time is used instead"
                    )

    def missing_topic_error(
        self, path: Path, topics: dict[str, ChannelInfo], topic: str, role: Role
    ) -> MissingStreamError:
        what = "the file" if path.is_file() else "the recording's files"
        return MissingStreamError(
            f"{path}: topic {topic} ({role.key}) is not in {what}{_topic_hint(topic, topics)}; "
            f"it has {describe_topics(topics)}"
        )

    def read_mcap(self, source: Path, agents: list[AgentConfig]) -> None:
        """An MCAP file, or a rosbag2 folder of split MCAP files (read in order, as one recording)."""
        roles = self.mcap_roles(source, agents)
        files = mcap_files(source)
        topics: dict[str, ChannelInfo] = {}
        for path in files:
            topics.update(self.read_mcap_file(path, agents, roles, early_topic_check=len(files) == 1))
        for topic, rs in roles.items():
            if topic not in topics and rs[0].kind != "camera_info":
                raise self.missing_topic_error(source, topics, topic, rs[0])
        for a in agents:
            if a.imu.file is None and a.imu.split_topics:
                self.merge_split_imu(a)
        self.check_cameras_usable(source, roles)
        self.warn_zero_stamps(source, roles)
        self.check_child_frames_found(source, roles, {t: normalize_type_name(c.schema_name) for t, c in topics.items()})

    def read_mcap_file(
        self, path: Path, agents: list[AgentConfig], roles: dict[str, list[Role]], early_topic_check: bool
    ) -> dict[str, ChannelInfo]:
        """One MCAP file of an agent group's source; returns the topics it has."""
        mf = McapFile(path, on_corrupt=self.on_corrupt)
        # camera_info auto-discovery when a camera has no camchain and no explicit topic
        summary = mf.summary_topics()
        for a in agents:
            if (
                a.camera is not None
                and a.camera.calibration is None
                and not a.camera.camera_info_topic
                and a.camera.folder is None
                and summary is not None
            ):
                guess = guess_camera_info_topic(a.camera.topic or "", summary)
                if guess and guess not in roles:
                    roles[guess].append(Role(a.name, "camera_info", f"agents.{a.name}.camera (CameraInfo {guess})"))
        if summary is not None:
            for topic, rs in roles.items():
                if topic not in summary:
                    if early_topic_check:
                        raise self.missing_topic_error(path, summary, topic, rs[0])
                    continue
                self.check_channel(path, summary[topic], rs, set())
        hasher = hashlib.sha256()  # fed by a worker thread while the file is scanned (McapFile.iter_batches)
        decoders: dict[int, MessageDecoder] = {}
        checked: set[int] = set()
        imu_pending: dict[int, _PendingMessages] = {}  # IMU batches merged over chunks, per channel

        def dispatch(batch: Batch, dec: MessageDecoder, rs: list[Role]) -> None:
            try:
                self.dispatch(path, batch, dec, rs)
            except UnsupportedEncapsulationError as exc:
                raise RecordingError(f"{path}: topic {batch.channel.topic} ({rs[0].key}): {exc}") from exc

        for batch in mf.iter_batches(roles, hasher=hasher, wait_for_hash=False):
            ch = batch.channel
            rs = roles[ch.topic]
            if ch.id not in checked:
                self.check_channel(path, ch, rs, set())
                checked.add(ch.id)
            dec = decoders.get(ch.id)
            if dec is None:
                dec = decoders[ch.id] = MessageDecoder(ch.schema_name, ch.schema_text)
            if rs[0].kind == "imu" or rs[0].kind in SPLIT_IMU_KINDS:
                pend = imu_pending.setdefault(ch.id, _PendingMessages(ch))
                if pend.add(batch) >= IMU_MERGE:
                    dispatch(pend.take(), dec, rs)
                continue
            dispatch(batch, dec, rs)
        for cid, pend in imu_pending.items():
            if pend.n:
                dispatch(pend.take(), decoders[cid], roles[pend.channel.topic])
        rep = mf.report
        truncated = None
        if rep.truncated_at is not None:
            truncated = {"at_offset": rep.truncated_at, "bytes_unread": rep.truncated_bytes}
            self.acct.warn(
                f"{path}: truncated recording (no summary or footer): read up to byte "
                f"{rep.truncated_at} of {mf.size}, {rep.truncated_bytes} bytes after the last complete "
                "record left out"
            )
        for topic, n in sorted(rep.other_topics.items()):
            ch = rep.topics.get(topic)
            self.acct.unknown_topics[topic] = {
                "type": ch.schema_name if ch else "",
                "count": int(n),
                "source": str(path),
            }
        corrupt = []
        for cc in rep.corrupt_chunks:
            corrupt.append({"offset": cc.offset, "reason": cc.reason, "lost": dict(cc.lost)})
            self.acct.warn(
                f"{path}: corrupt chunk at byte offset {cc.offset} left out ({cc.reason}); "
                f"lost {sum(v for k, v in cc.lost.items() if not k.startswith('<'))} messages"
            )
            for topic, n in cc.lost.items():
                if topic in roles:
                    r = roles[topic][0]
                    self.acct.stream(self.key_for(r), str(path)).left_out["corrupt_chunk"] += n
                elif rep.summary_counts is None and not topic.startswith("<"):
                    # no summary: unknown-topic messages inside the lost chunk were never counted
                    u = self.acct.unknown_topics.setdefault(topic, {"type": "", "count": 0, "source": str(path)})
                    u["count"] += n
        topic_counts = {}
        for topic in roles:
            exp = rep.summary_counts.get(topic) if rep.summary_counts else None
            topic_counts[topic] = {
                "messages": int(rep.delivered.get(topic, 0)),
                "summary_count": exp,
                "type": rep.topics[topic].schema_name if topic in rep.topics else None,
            }
        entry = self.add_input(
            path,
            "mcap",
            sha="",  # the hash is still running: filled in by finish_input_hashes
            size=mf.size,
            has_summary=rep.has_summary,
            truncated=truncated,
            corrupt_chunks=corrupt,
            topics=topic_counts,
            fallback_decoded=int(sum(d.fallbacks for d in decoders.values())),
        )
        self.pending_hashes.append((entry, mf, hasher))
        return dict(rep.topics)

    def key_for(self, r: Role) -> str:
        return {
            "imu": f"{r.agent}/imu",
            "mocap": f"{r.agent}/mocap",
            "camera": f"{r.agent}/{CAMERA}",
            "camera_info": f"{r.agent}/camera_info",
            "imu_accel": f"{r.agent}/accel",
            "imu_gyro": f"{r.agent}/gyro",
        }[r.kind]

    def dispatch(self, path: Path, batch: Batch, dec: MessageDecoder, roles: list[Role]) -> None:
        r = roles[0]
        src = f"{path}:{batch.channel.topic}"
        if r.kind in SPLIT_IMU_KINDS:
            cols, bad = decode_robust(dec.imu, batch.payloads)
            st = self.acct.stream(self.key_for(r), src)
            if bad:
                st.received += len(bad)
                st.left_out["undecodable_message"] += len(bad)
            if cols is None:
                return
            log_t = np.delete(batch.log_t_ns, bad) if bad else batch.log_t_ns
            values = cols.accel if r.kind == "imu_accel" else cols.gyro  # the half this topic fills
            self.split_imu[SPLIT_IMU_KINDS[r.kind]].add(
                r.agent, {"t_ns": stamp_or_log_time(cols.t_ns, log_t, st), "x": values[:, 0].copy(),
                          "y": values[:, 1].copy(), "z": values[:, 2].copy(), "log_t_ns": log_t}, self.key_for(r))
        elif r.kind == "imu":
            cols, bad = decode_robust(dec.imu, batch.payloads)
            st = self.acct.stream(self.key_for(r), src)
            if bad:
                st.received += len(bad)
                st.left_out["undecodable_message"] += len(bad)
            log_t = np.delete(batch.log_t_ns, bad) if bad else batch.log_t_ns
            if cols is not None and cols.unavailable is not None and cols.unavailable.any():
                # REP 145 covariance[0] = -1: this IMU gives no gyro or no accelerometer values
                n_bad = int(cols.unavailable.sum())
                st.received += n_bad
                st.left_out["imu_field_unavailable"] += n_bad
                keep = ~cols.unavailable
                cols = ImuColumns(cols.t_ns[keep], cols.gyro[keep], cols.accel[keep])
                log_t = log_t[keep]
            if cols is not None:
                self.imu.add(
                    r.agent,
                    {
                        "t_ns": stamp_or_log_time(cols.t_ns, log_t, st),
                        "gx": cols.gyro[:, 0],
                        "gy": cols.gyro[:, 1],
                        "gz": cols.gyro[:, 2],
                        "ax": cols.accel[:, 0],
                        "ay": cols.accel[:, 1],
                        "az": cols.accel[:, 2],
                        "log_t_ns": log_t,
                    },
                    self.key_for(r),
                )
        elif r.kind == "mocap":
            cols, bad = decode_robust(dec.pose, batch.payloads)
            log_t = np.delete(batch.log_t_ns, bad) if bad else batch.log_t_ns
            if bad:
                st = self.acct.stream(self.key_for(r), src)
                st.received += len(bad)
                st.left_out["undecodable_message"] += len(bad)
            if cols is None:
                return
            if cols.msg_index is not None:  # TFMessage: several transforms per message
                log_t = log_t[cols.msg_index]
            if not self.by_child_frame(dec.type, roles):
                targets = [(r, np.ones(len(cols.t_ns), bool))]
            else:
                child = np.asarray(cols.child_frame_id or [""] * len(cols.t_ns), dtype=object)
                seen = self.child_frames.setdefault(batch.channel.topic, {})
                parents = cols.frame_id or [""] * len(child)
                for c, par in zip(child.tolist(), parents, strict=True):
                    if c not in seen:
                        seen[c] = par
                targets, claimed = [], np.zeros(len(child), bool)
                for rr in roles:
                    a = self.rig.agents[rr.agent]
                    want = (a.mocap.rigid_body if a.mocap and a.mocap.rigid_body else rr.agent).lstrip("/")
                    m = np.array([str(c).lstrip("/") == want for c in child], bool)
                    targets.append((rr, m))
                    claimed |= m
                if (~claimed).any():
                    for c in sorted({str(x) for x in child[~claimed]}):
                        n = int(np.sum(child[~claimed] == c))
                        u = self.acct.unknown_topics.setdefault(
                            f"{batch.channel.topic} child_frame_id={c}",
                            {"type": batch.channel.schema_name, "count": 0, "source": str(path)},
                        )
                        u["count"] += n
            for rr, m in targets:
                self.mocap.add(
                    rr.agent,
                    {
                        "t_ns": stamp_or_log_time(cols.t_ns[m], log_t[m], self.acct.stream(self.key_for(rr), src)),
                        "px": cols.position[m, 0],
                        "py": cols.position[m, 1],
                        "pz": cols.position[m, 2],
                        "qx": cols.quat_xyzw[m, 0],
                        "qy": cols.quat_xyzw[m, 1],
                        "qz": cols.quat_xyzw[m, 2],
                        "qw": cols.quat_xyzw[m, 3],
                        "log_t_ns": log_t[m],
                    },
                    self.key_for(rr),
                )
        elif r.kind == "camera":
            st = self.acct.stream(self.key_for(r), src)
            if dec.type == ros2_msgs.COMPRESSED_IMAGE and self.add_compressed_batch(batch, dec, r, st):
                return
            if dec.type == ros2_msgs.IMAGE and self.add_raw_batch(batch, dec, r, st):
                return
            for log_t, p in zip(batch.log_t_ns.tolist(), batch.payloads, strict=True):
                st.received += 1
                try:
                    fr = dec.frame(p)
                except CdrDecodeError:
                    st.left_out["undecodable_message"] += 1
                    continue
                if dec.type == ros2_msgs.COMPRESSED_IMAGE:
                    chk = check_compressed(fr.encoding, fr.data)
                    if isinstance(chk, str):
                        st.left_out["undecodable_image"] += 1
                        self.note_bad_image(r, fr.encoding, chk)
                        continue
                    enc, w, h = chk
                else:
                    why = check_raw(fr.encoding, fr.width, fr.height, fr.step, len(fr.data))
                    if why is not None:
                        st.left_out["undecodable_image"] += 1
                        self.note_bad_image(r, fr.encoding, why)
                        continue
                    enc, w, h = fr.encoding.lower(), fr.width, fr.height
                    fr.data = raw_pixels(enc, w, h, fr.step, fr.is_bigendian, fr.data, st)
                    enc, fr.data = stored_pixels(enc, w, h, fr.data, st)
                t = fr.t_ns
                if t == 0:  # a driver that never sets header.stamp
                    t = int(log_t)
                    st.repaired[ZERO_STAMP] += 1
                self.frames.add(r.agent, CAMERA, t, int(log_t), enc, w, h, fr.data, self.key_for(r))
        elif r.kind == "camera_info":
            st = self.acct.stream(self.key_for(r), src)
            for p in batch.payloads:
                st.received += 1
                try:
                    ci = dec.camera_info(p)
                except CdrDecodeError:
                    st.left_out["undecodable_message"] += 1
                    continue
                first = self.camera_info_msgs.get(r.agent)
                if first is None:
                    self.camera_info_msgs[r.agent] = ci
                    st.rows += 1
                elif (ci.width, ci.height, ci.distortion_model, ci.d, ci.k) == (
                    first.width,
                    first.height,
                    first.distortion_model,
                    first.d,
                    first.k,
                ):
                    st.repaired["repeated_camera_info_merged"] += 1
                else:
                    st.left_out["camera_info_changed"] += 1

    def merge_split_imu(self, a: AgentConfig) -> None:
        """``imu.accel_topic`` + ``imu.gyro_topic`` -> the agent's IMU rows: one per gyro sample, with the
        accelerometer linearly interpolated at its stamp. Gyro samples outside the accelerometer's span
        (``outside_accel_span``) or inside an accelerometer gap of over ``SPLIT_IMU_MAX_GAP`` median
        intervals (``accel_gap``) are left out, counted on ``<agent>/imu``."""
        name, key = a.name, f"{a.name}/imu"
        halves = {}
        for half, topic in (("accel", a.imu.accel_topic), ("gyro", a.imu.gyro_topic)):
            coll = self.split_imu[half]
            if name not in coll.agents:
                raise RecordingError(f"{a.source}: topic {topic} (agents.{name}.imu.{half}_topic) has no samples")
            halves[half] = coll.sorted_table(name, f"{name}/{half}")
            half_st = self.acct.stream(f"{name}/{half}")  # rows: the samples used for the merge
            half_st.rows = halves[half].num_rows
            if half_st.rows:
                ts = halves[half].column("t_ns").to_numpy()
                half_st.t_min_ns, half_st.t_max_ns = int(ts[0]), int(ts[-1])
        acc, gyr = halves["accel"], halves["gyro"]
        st = self.acct.stream(key, f"{a.source}:{a.imu.gyro_topic} + {a.imu.accel_topic}")
        t_a, t_g = acc.column("t_ns").to_numpy(), gyr.column("t_ns").to_numpy()
        if t_a.size < 2:
            raise RecordingError(f"{a.source}: topic {a.imu.accel_topic} (agents.{name}.imu.accel_topic) has "
                                 f"{t_a.size} usable sample(s): at least 2 are needed to interpolate the accelerometer")
        rel_a, rel_g = (t_a - t_a[0]).astype(float), (t_g - t_a[0]).astype(float)
        inside = (t_g >= t_a[0]) & (t_g <= t_a[-1])
        k = np.clip(np.searchsorted(t_a, t_g, side="right"), 1, t_a.size - 1)
        gap = (t_a[k] - t_a[k - 1]) > SPLIT_IMU_MAX_GAP * float(np.median(np.diff(t_a)))
        keep = inside & ~gap
        for reason, n in (("outside_accel_span", int((~inside).sum())), ("accel_gap", int((inside & gap).sum()))):
            if n:
                st.received += n
                st.left_out[reason] += n
        if (~inside).sum() * DUPLICATE_WARN_FRACTION > t_g.size or (inside & gap).any():
            self.acct.warn(
                f"agents.{name}.imu: {int((~keep).sum())} of {t_g.size} gyro samples ({a.imu.gyro_topic}) have no "
                f"accelerometer sample ({a.imu.accel_topic}) on both sides within {SPLIT_IMU_MAX_GAP:g} median "
                "intervals and are left out"
            )
        cols = {"t_ns": t_g[keep]}
        for axis in "xyz":
            cols[f"g{axis}"] = gyr.column(axis).to_numpy()[keep]
            cols[f"a{axis}"] = np.interp(rel_g[keep], rel_a, acc.column(axis).to_numpy())
        log_t = gyr.column("log_t_ns")
        cols["log_t_ns"] = log_t.to_numpy()[keep] if log_t.null_count == 0 else None  # type: ignore[assignment]
        self.imu.add(name, cols, key)

    @staticmethod
    def by_child_frame(msg_type: str, roles: list[Role]) -> bool:
        """Whether a mocap topic's poses go to agents by ``child_frame_id``: always for TFMessage (``/tf``
        carries every frame of the tree), and for a TransformStamped topic named by several agents."""
        return msg_type == ros2_msgs.TF_MESSAGE or len(roles) > 1

    def check_child_frames_found(self, path: Path, roles: dict[str, list[Role]], types: dict[str, str]) -> None:
        """Every agent reading a mocap topic by child_frame_id got poses, or an error lists the frames seen."""
        for topic, rs in roles.items():
            if rs[0].kind != "mocap" or not self.by_child_frame(types.get(topic, ""), rs):
                continue
            for r in rs:
                st = self.acct.streams.get(self.key_for(r))
                if st is not None and st.received > 0:
                    continue
                a = self.rig.agents[r.agent]
                want = a.mocap.rigid_body if a.mocap and a.mocap.rigid_body else r.agent
                seen = self.child_frames.get(topic, {})
                frames = ", ".join(f"{c} (parent {p or '?'})" for c, p in sorted(seen.items())) or "none"
                raise MissingStreamError(
                    f"{path}: topic {topic} ({r.key}): no transform has child_frame_id {want!r} "
                    f"(agents.{r.agent}.mocap.rigid_body, default the agent name); child frames on the topic: {frames}"
                )

    def note_bad_image(self, r: Role, fmt: str, why: str) -> None:
        """Keep the first reason an agent's frame was undecodable (see :meth:`check_cameras_usable`)."""
        self.bad_images.setdefault(r.agent, (fmt, why))

    def check_cameras_usable(self, path: Path, roles: dict[str, list[Role]]) -> None:
        """A camera topic none of whose frames is usable is a wrong rig or an unsupported format (depth,
        video, an unknown raw encoding): an error naming it, not a stream of left-out frames."""
        for topic, rs in roles.items():
            r = rs[0]
            if r.kind != "camera":
                continue
            st = self.acct.streams.get(self.key_for(r))
            if st is None or st.received == 0 or st.left_out.get("undecodable_image", 0) < st.received:
                continue
            fmt, why = self.bad_images.get(r.agent, ("", "undecodable"))
            raise RecordingError(
                f"{path}: topic {topic} ({r.key}): none of its {st.received} frames is usable: {why} "
                f"(format/encoding field {fmt!r}); vifuse reads JPEG or PNG CompressedImage and raw Image "
                f"({', '.join(sorted(RAW_CHANNELS))})"
            )

    def add_raw_batch(self, batch: Batch, dec: MessageDecoder, r: Role, st: StreamStats) -> bool:
        """Image frames of one chunk in bulk, the pixels left in the chunk buffer (referenced, not copied)
        when their rows are tightly packed; False (nothing done) when the per-message path must decode."""
        if batch.buffer is None or not dec.use_fast:
            return False
        sp = fast_image_batch(batch.buffer, batch.starts, batch.ends)
        if sp is None:
            return False
        n = len(sp.t_ns)
        st.received += n
        buffer = batch.buffer
        frame_bytes = int((sp.data_end - sp.data_start).sum())
        copy_out = frame_bytes * KEEP_CHUNK_FRACTION < len(buffer)  # see add_compressed_batch
        view = memoryview(buffer)
        key = self.key_for(r)
        add = self.frames.add_span
        for i, (t, lt, h, w, enc, big, step, a, b) in enumerate(
            zip(
                sp.t_ns.tolist(), batch.log_t_ns.tolist(), sp.height.tolist(), sp.width.tolist(), sp.encoding,
                sp.is_bigendian.tolist(), sp.step.tolist(), sp.data_start.tolist(), sp.data_end.tolist(),
                strict=True,
            )
        ):
            why = check_raw(enc, w, h, step, b - a)
            if why is not None:
                st.left_out["undecodable_image"] += 1
                self.note_bad_image(r, enc, why)
                continue
            enc = sp.encoding[i].lower()
            if t == 0:  # a driver that never sets header.stamp
                t = lt
                st.repaired[ZERO_STAMP] += 1
            if step == w * _raw_channels(enc) and not (big and enc in BIG_ENDIAN_SENSITIVE) and enc not in YUV422_TO_BGR:
                if copy_out:
                    add(r.agent, CAMERA, t, lt, enc, w, h, bytes(view[a:b]), 0, b - a, key)
                else:
                    add(r.agent, CAMERA, t, lt, enc, w, h, buffer, a, b - a, key)
                continue
            data = raw_pixels(enc, w, h, step, big, view[a:b], st)
            enc, data = stored_pixels(enc, w, h, data, st)
            add(r.agent, CAMERA, t, lt, enc, w, h, data, 0, len(data), key)
        return True

    def add_compressed_batch(self, batch: Batch, dec: MessageDecoder, r: Role, st: StreamStats) -> bool:
        """CompressedImage frames of one chunk in bulk: stamps and image spans by numpy, the image bytes
        left in the chunk buffer (referenced, not copied). False (nothing done) when the batch needs the
        per-message path (not chunk-backed, or a payload the bulk decoder declines)."""
        if batch.buffer is None or not dec.use_fast:
            return False
        spans = fast_compressed_image_batch(batch.buffer, batch.starts, batch.ends)
        if spans is None:
            return False
        cache = self.jpeg_caches.setdefault(r.agent, JpegSizeCache())
        valid, encodings, widths, heights = check_compressed_batch(
            batch.buffer, spans.data_start, spans.data_end, cache
        )
        n = len(valid)
        st.received += n
        if not valid.all():
            st.left_out["undecodable_image"] += int(n - valid.sum())
            if r.agent not in self.bad_images:  # the reason, for the error when no frame is usable
                i = int(np.flatnonzero(~valid)[0])
                fr = fast_compressed_image(bytes(memoryview(batch.buffer)[batch.starts[i] : batch.ends[i]]))
                if fr is not None:
                    self.note_bad_image(r, fr.encoding, str(check_compressed(fr.encoding, fr.data)))
            keep = np.flatnonzero(valid)
            encodings = [encodings[i] for i in keep]
        else:
            keep = slice(None)
        start, end = spans.data_start[keep], spans.data_end[keep]
        if len(start) == 0:
            return True
        # the frames keep references into the chunk buffer (no copy of the image bytes) when they are a
        # good part of it; when they are a small part (a few small images among many other messages),
        # they are copied out, so the frames waiting to be written never pin much more than their own size
        buffer, sizes = batch.buffer, end - start
        if int(sizes.sum()) * KEEP_CHUNK_FRACTION < len(buffer):
            view = memoryview(buffer)
            buffer = b"".join([view[a:b] for a, b in zip(start.tolist(), end.tolist(), strict=True)])
            end = np.cumsum(sizes)
            start = end - sizes
        log_t = batch.log_t_ns[keep]
        self.frames.add_many(
            r.agent,
            CAMERA,
            stamp_or_log_time(spans.t_ns[keep], log_t, st),
            log_t,
            encodings,
            widths[keep],
            heights[keep],
            buffer,
            start,
            end,
            self.key_for(r),
        )
        return True

    # ---------------------------------------------------------------- ASL / CSV

    def read_asl_agent(self, a: AgentConfig) -> None:
        folder = asl_io.open_asl(a.source, a.camera.cam if a.camera is not None else "cam0")
        name = a.name
        if a.imu.file is None:
            self.read_imu_csv(name, folder.imu_csv)
        if a.imu.kalibr is None:
            doc = asl_io.kalibr_imu_from_sensor_yaml(folder)
            if doc is not None:
                self.imu_kalibr[name] = doc
                self.add_input(folder.root / "imu0" / "sensor.yaml", "euroc_sensor_yaml")
        if a.camera is not None and a.camera.folder is None:
            if folder.cam_dir is None:
                have = sorted(p.name for p in folder.root.glob("cam*") if p.is_dir())
                raise MissingStreamError(
                    f"{folder.root}: no {a.camera.cam}/ folder for agents.{name}.camera (it has "
                    f"{', '.join(have) or 'no camera folder'}; omit camera, choose one with camera.cam, or give "
                    "camera.folder)"
                )
            images, left = asl_io.list_euroc_cam(folder.cam_dir)
            if (folder.cam_dir / "data.csv").is_file():  # else the images of data/, named by time stamp
                self.add_input(folder.cam_dir / "data.csv", "euroc_cam_csv")
            self.read_images(name, images, left, str(folder.cam_dir))
            if a.camera.calibration is None:
                self.cal[name] = CameraCal(asl_io.camchain_from_sensor_yaml(folder), str(folder.cam_dir / "sensor.yaml"))
                self.add_input(folder.cam_dir / "sensor.yaml", "euroc_sensor_yaml")
        if a.mocap is None or a.mocap.file is None:
            if folder.mocap_csv is not None:
                self.read_pose_csv(name, folder.mocap_csv, "euroc")
                explicit = (self.rig.raw["agents"][name].get("mocap") or {}).get("T_B_M") is not None
                t_b_m = asl_io.euroc_T_B_M(folder)
                if explicit and not np.allclose(a.mocap.T_B_M, t_b_m):  # type: ignore[union-attr]
                    self.acct.warn(
                        f"agents.{name}.mocap.T_B_M is ignored for the ASL {folder.mocap_kind} stream "
                        f"({folder.mocap_csv}): it is the pose of "
                        + (
                            "B itself (identity)"
                            if folder.mocap_kind == "groundtruth" or (folder.mocap_kind == "mocap0" and folder.T_B_vicon is None)
                            else f"the body given by {folder.mocap_csv.parent.name}/sensor.yaml T_BS"
                        )
                    )
                self.t_b_m[name] = t_b_m
            elif a.mocap is not None:
                raise MissingStreamError(
                    f"{folder.root}: agents.{name}.mocap is given but the folder has none of "
                    + ", ".join(f"{d}/data.csv" for d in asl_io.MOCAP_FOLDERS) + " (or give mocap.file)"
                )

    def read_csv_agent(self, a: AgentConfig) -> None:
        if a.imu.file is None:
            src = a.source
            if src.is_file():
                return self.read_imu_csv(a.name, src)
            raise RigError(
                f"{self.rig.path}: key agents.{a.name}.imu.file is required: the source {src} is "
                "neither an MCAP file nor an EuRoC/ASL folder"
            )

    def read_file_overrides(self, a: AgentConfig) -> None:
        """imu.file, camera.folder, mocap.file: used whatever the source kind."""
        if a.imu.file is not None:
            self.read_imu_csv(a.name, a.imu.file)
        if a.camera is not None and a.camera.folder is not None:
            images, bad = asl_io.list_image_folder(a.camera.folder)
            self.read_images(a.name, images, {"not_timestamp_named": bad} if bad else {}, str(a.camera.folder))
        if a.mocap is not None and a.mocap.file is not None:
            fmt = a.mocap.format or detect_mocap_format(a.mocap.file)
            self.read_pose_csv(a.name, a.mocap.file, fmt)

    def read_imu_csv(self, agent: str, path: Path) -> None:
        key = f"{agent}/imu"
        self.acct.stream(key, str(path))
        for blk in asl_io.read_imu_csv(path):
            self.imu.add(
                agent,
                {
                    "t_ns": blk.t_ns,
                    "gx": blk.gyro[:, 0],
                    "gy": blk.gyro[:, 1],
                    "gz": blk.gyro[:, 2],
                    "ax": blk.accel[:, 0],
                    "ay": blk.accel[:, 1],
                    "az": blk.accel[:, 2],
                    "log_t_ns": None,
                },
                key,
            )
        self.add_input(path, "imu_csv")

    def read_pose_csv(self, agent: str, path: Path, fmt: str) -> None:
        key = f"{agent}/mocap"
        st = self.acct.stream(key, str(path))
        m = self.rig.agents[agent].mocap
        unit, order = (m.position_unit, m.quaternion_order) if m is not None else (None, None)
        if fmt == "motive":
            blocks = asl_io.read_motive_csv(path, m.rigid_body if m else None, agent, m.up_axis if m else "y",
                                            unit, order)
        else:
            blocks = asl_io.read_euroc_pose_csv(path, unit, order)
            self.mocap_files[agent] = (Path(path), fmt)
        for blk in blocks:
            for reason, n in blk.left_out.items():
                st.received += n
                st.left_out[reason] += n
            self.mocap.add(
                agent,
                {
                    "t_ns": blk.t_ns,
                    "px": blk.position[:, 0],
                    "py": blk.position[:, 1],
                    "pz": blk.position[:, 2],
                    "qx": blk.quat_xyzw[:, 0],
                    "qy": blk.quat_xyzw[:, 1],
                    "qz": blk.quat_xyzw[:, 2],
                    "qw": blk.quat_xyzw[:, 3],
                    "log_t_ns": None,
                },
                key,
            )
        self.add_input(path, f"mocap_csv_{fmt}")

    def read_images(self, agent: str, images: Sequence[asl_io.ImageFile], left: dict[str, int], folder: str) -> None:
        st = self.acct.stream(f"{agent}/{CAMERA}", folder)
        for reason, n in left.items():
            st.received += n
            st.left_out[reason] += n
        sha = hashlib.sha256()
        total = 0
        for img in images:
            st.received += 1
            got = asl_io.read_image_file(img)
            if isinstance(got, str):
                st.left_out["undecodable_image"] += 1
                continue
            enc, w, h, data = got
            sha.update(img.path.name.encode() + b"\0" + hashlib.sha256(data).digest())
            total += len(data)
            self.frames.add(agent, CAMERA, img.t_ns, None, enc, w, h, data, f"{agent}/{CAMERA}")
        self.add_input(Path(folder), "image_folder", sha=sha.hexdigest(), size=total, files=len(images))

    # ---------------------------------------------------------------- calibration

    def resolve_camera_calibration(self, a: AgentConfig) -> None:
        assert a.camera is not None
        if a.camera.calibration is not None:
            doc = load_yaml_text(a.camera.camchain.read_text(encoding="utf-8"))  # type: ignore[union-attr]
            if a.camera.cam != CAMERA:  # the chosen camera becomes the dataset's cam0 (its pose to the IMU kept)
                block = {k: v for k, v in doc[a.camera.cam].items() if k not in ("T_cn_cnm1", "T_cam_imu")}
                doc = {CAMERA: block}
            # T_cam_imu as loaded (an OpenCV matrix as a list; a rounded rotation block made orthonormal)
            doc[CAMERA]["T_cam_imu"] = a.camera.calibration.T_cam_imu.tolist()
            self.cal[a.name] = CameraCal(doc, str(a.camera.camchain))
            self.add_input(a.camera.camchain, "kalibr_camchain")  # type: ignore[arg-type]
            return
        ci = self.camera_info_msgs.get(a.name)
        if ci is None:
            raise RigError(
                f"{self.rig.path}: key agents.{a.name}.camera: no calibration: give camchain (Kalibr) "
                "or camera_info_topic (sensor_msgs/msg/CameraInfo); none was found next to "
                f"{a.camera.topic or a.camera.folder}"
            )
        doc = camchain_from_camera_info(ci, f"agents.{a.name}.camera")
        self.cal[a.name] = CameraCal(doc, "sensor_msgs/msg/CameraInfo", from_camera_info=True)
        self.acct.warn(
            f"agents.{a.name}.camera: calibration from CameraInfo, which has no camera-IMU extrinsics: "
            "T_cam_imu = identity, timeshift 0 (give a Kalibr camchain for real extrinsics)"
        )

    # ---------------------------------------------------------------- output

    def write_all(self) -> None:
        out, final = self.tmp, self.final_out
        rows: dict[str, dict[str, int]] = {}
        rows["imu"] = self.imu.finish(out, lambda a: f"{a}/imu", keep=list(self.mocap_files))
        rows["mocap"] = self.mocap.finish(out, lambda a: f"{a}/mocap", transform=self.check_mocap_file)
        self.imu.kept.clear()
        rows["frames"] = self.frames.finish()
        self.check_units()
        self.check_time_overlap()
        for name, a in self.rig.agents.items():
            st = self.acct.streams.get(f"{name}/imu")
            if st is None or st.rows == 0:
                why = ""
                if st is not None and st.left_out.get("imu_field_unavailable"):
                    why = (
                        f" ({st.left_out['imu_field_unavailable']} messages have angular_velocity_covariance[0] or "
                        "linear_acceleration_covariance[0] = -1: the IMU reports no gyro or no accelerometer)"
                    )
                raise RecordingError(f"agents.{name}.imu: no IMU samples in {self._imu_source(a)}{why}")
        cal_dir = out / "calibration"
        cal_dir.mkdir()
        cam_rows = []
        norm_agents: dict[str, Any] = {}
        for name, a in self.rig.agents.items():
            raw = self.rig.raw["agents"][name]
            doc: dict[str, Any] = {"source": str(a.source)}
            imu: dict[str, Any] = {}
            if a.imu.topic and a.source_kind == "mcap" and a.imu.file is None:
                imu["topic"] = a.imu.topic
            if a.imu.split_topics and a.source_kind == "mcap" and a.imu.file is None:
                imu["accel_topic"], imu["gyro_topic"] = a.imu.accel_topic, a.imu.gyro_topic
            if a.imu.file is not None:
                imu["file"] = str(a.imu.file)
            kalibr = self.imu_kalibr.get(name)
            if a.imu.kalibr is not None:
                dst = cal_dir / f"{name}-imu.yaml"
                shutil.copyfile(a.imu.kalibr, dst)
                self.add_input(a.imu.kalibr, "kalibr_imu")
                imu["kalibr"] = str(final / "calibration" / dst.name)
            elif kalibr is not None:
                dst = cal_dir / f"{name}-imu.yaml"
                dst.write_text(yaml.safe_dump(kalibr, sort_keys=False), encoding="utf-8")
                imu["kalibr"] = str(final / "calibration" / dst.name)
            doc["imu"] = imu
            if a.camera is not None:
                cal = self.cal[name]
                dst = cal_dir / f"{name}-camchain.yaml"
                dst.write_text(yaml.safe_dump(cal.camchain_doc, sort_keys=False), encoding="utf-8")
                calib = load_kalibr_camchain(dst)  # validates what we wrote / copied
                cam: dict[str, Any] = {"camchain": str(final / "calibration" / dst.name)}
                if a.camera.topic and a.camera.folder is None and a.source_kind == "mcap":
                    cam["topic"] = a.camera.topic
                if a.camera.folder is not None:
                    cam["folder"] = str(a.camera.folder)
                if a.camera.camera_info_topic:
                    cam["camera_info_topic"] = a.camera.camera_info_topic
                doc["camera"] = cam
                cam_rows.append(
                    {
                        "agent": name,
                        "camera": CAMERA,
                        "model": calib.camera_model,
                        "distortion_model": calib.distortion_model,
                        "width": calib.resolution[0],
                        "height": calib.resolution[1],
                        "intrinsics": list(calib.intrinsics),
                        "distortion": list(calib.distortion),
                        "T_cam_imu": calib.T_cam_imu.ravel().tolist(),
                        "timeshift_cam_imu": calib.timeshift_cam_imu,
                        "source": cal.source,
                    }
                )
            doc["tags"] = a.tags_b.tolist()
            doc["tag_diameter"] = a.tag_diameter
            if a.mocap is not None or name in self.t_b_m:
                mocap: dict[str, Any] = {}
                if a.mocap is not None:
                    if a.mocap.topic and a.mocap.file is None and a.source_kind == "mcap":
                        mocap["topic"] = a.mocap.topic
                    if a.mocap.file is not None:
                        mocap["file"] = str(a.mocap.file)
                        mocap["format"] = a.mocap.format or detect_mocap_format(a.mocap.file)
                    if a.mocap.rigid_body:
                        mocap["rigid_body"] = a.mocap.rigid_body
                    if raw.get("mocap", {}).get("up_axis"):
                        mocap["up_axis"] = a.mocap.up_axis
                mocap.update(self.mocap_assumed.get(name, {}))  # the unit / order the file was read with
                mocap["T_B_M"] = np.asarray(self.t_b_m.get(name, np.eye(4))).tolist()
                doc["mocap"] = mocap
            norm_agents[name] = doc
        camera_info_tbl = pa.Table.from_pylist(cam_rows) if cam_rows else None
        if camera_info_tbl is None:
            from vifuse_cli.schemas import load_table_schema

            camera_info_tbl = load_table_schema("camera_info").arrow().empty_table()
        write_table(camera_info_tbl, out, "camera_info")
        rows["camera_info"] = {r["agent"]: 1 for r in cam_rows}
        bearings_info = None
        if self.rig.bearings is not None:
            res = read_bearings_csv(self.rig.bearings, self.rig.agent_names)
            write_table(res.table, out, "bearings")
            self.add_input(self.rig.bearings, "bearings_csv")
            counts: dict[str, int] = defaultdict(int)
            for o in res.table.column("observer").to_pylist():
                counts[o] += 1
            rows["bearings"] = dict(counts)
            bearings_info = {
                "rows_in": res.rows_in,
                "rows": res.table.num_rows,
                "left_out": res.left_out,
                "repaired": res.repaired,
            }
            if res.table.num_rows:
                t = res.table.column("t_ns").to_numpy()
                bearings_info["t_min_ns"], bearings_info["t_max_ns"] = int(t.min()), int(t.max())
        norm = {
            "vifuse_rig": 1,
            "gravity": self.rig.gravity,
            "clock": self.rig.clock,
            "agents": norm_agents,
            "bearings": str(self.rig.bearings) if self.rig.bearings else None,
            "landmarks": self.rig.landmarks_w.tolist() if self.rig.landmarks_w is not None else None,
        }
        validate_rig_document(norm, out / "rig.yaml")
        (out / "rig.yaml").write_text(
            "# normalized by vifuse ingest from "
            + str(self.rig.path)
            + "\n"
            + yaml.safe_dump(norm, sort_keys=False, default_flow_style=None),
            encoding="utf-8",
        )
        self.add_input(self.rig.path, "rig")
        self.finish_input_hashes()
        manifest = self.manifest(rows, bearings_info)
        jsonschema.Draft202012Validator(load_json_schema("manifest")).validate(manifest)
        write_json_atomic(out / "manifest.json", manifest)

    def check_mocap_file(self, agent: str, tbl: pa.Table) -> pa.Table:
        """The agent's mocap rows (time order), with the position unit and quaternion order its pose file
        shows against the IMU (:mod:`vifuse_cli.io.mocap_checks`) when they differ from how it was read:
        applied, warned about (naming the file, the evidence and the rig key that says it), and recorded in
        ``repaired`` and the normalized rig. A unit or order the rig states is not second-guessed."""
        if agent not in self.mocap_files or agent not in self.imu.kept or tbl.num_rows < 20:
            return tbl
        path, _ = self.mocap_files[agent]
        cfg = self.rig.agents[agent].mocap
        key = f"agents.{agent}.mocap"
        imu_tbl = self.imu.kept[agent]
        imu = mocap_checks.ImuSamples(
            imu_tbl.column("t_ns").to_numpy(),
            np.column_stack([imu_tbl.column(c).to_numpy() for c in ("gx", "gy", "gz")]),
            np.column_stack([imu_tbl.column(c).to_numpy() for c in ("ax", "ay", "az")]))
        t = tbl.column("t_ns").to_numpy()
        p = np.column_stack([tbl.column(c).to_numpy() for c in ("px", "py", "pz")])
        q = np.column_stack([tbl.column(c).to_numpy() for c in ("qx", "qy", "qz", "qw")])
        overlap = min(t[-1], imu.t_ns[-1]) - max(t[0], imu.t_ns[0])
        common = overlap > 0.5 * (t[-1] - t[0])  # one clock, or within the window stage's +-0.5 s
        offset = mocap_checks.stream_offset(t, q, imu) if common else None
        st = self.acct.stream(f"{agent}/mocap")
        assumed: dict[str, str] = {}
        r_b_m = self.t_b_m[agent][:3, :3]
        rotation_trusted = cfg is not None and cfg.quaternion_order is not None
        order_read = asl_io.pose_csv_quaternion_order(path)  # the header's order: the file was read by name
        if (cfg is None or cfg.quaternion_order is None) and order_read in ("wxyz", "xyzw"):
            other = "xyzw" if order_read == "wxyz" else "wxyz"
            misfits_q = mocap_checks.quaternion_order_misfits(t, q, order_read, r_b_m, imu, self.rig.gravity, offset)
            verdict, evidence = mocap_checks.decide_quaternion_order(misfits_q)
            rotation_trusted = verdict in ("keep", "swap")
            if verdict == "swap":
                q = mocap_checks.other_order(q, order_read)
                assumed["quaternion_order"] = other
                st.repaired[f"quaternion_order_{other}_not_{order_read}"] += len(t)
                self.acct.warn(
                    f"{path}: the quaternion columns hold {', '.join(other)} although the header names them "
                    f"{', '.join(order_read)}: the mocap orientations agree with the IMU only read that way "
                    f"(misfit, 0 = agreement, {evidence}); they are read as {', '.join(other)} (set "
                    f"{key}.quaternion_order: {other} to say so, or {order_read} to keep the header's order)")
            elif verdict == "neither":
                self.acct.warn(
                    f"{path}: the mocap rotations agree with the gyro in neither quaternion order ({evidence}): is "
                    f"{key}.T_B_M (the pose of the mocap body in the IMU frame) right, and the gyro in rad/s?")
        if cfg is None or cfg.position_unit is None:
            misfits = mocap_checks.position_unit_misfits(t, p, imu, self.rig.gravity, common)
            vector = (mocap_checks.position_unit_vector_misfits(t, p, q, r_b_m, imu, self.rig.gravity, offset)
                      if offset is not None and rotation_trusted else None)
            unit = mocap_checks.decide_position_unit(misfits, vector)
            if unit is not None and misfits is not None:
                found = (f"read in metres, the mocap's accelerations miss the accelerometer's by {misfits['m']:.3g} "
                         "m/s^2 (largest gap of the 10/50/90 % quantiles of |a - g|), in "
                         + ", in ".join(f"{u} by {misfits[u]:.2g}" for u in ("cm", "mm")))
                if unit == "ambiguous":
                    raise RecordingError(
                        f"{path}: the positions are not in metres ({found}), and whether they are in cm or mm "
                        f"cannot be told from this recording: set {key}.position_unit (m, cm or mm) in the rig")
                p = p * mocap_checks.POSITION_FACTORS[unit]
                assumed["position_unit"] = unit
                st.repaired[f"position_unit_{unit}_to_m"] += len(t)
                self.acct.warn(
                    f"{path}: the positions are in {unit}, not metres ({found}); they are converted to metres "
                    f"(set {key}.position_unit: {unit} to say so, or m to keep them as they are)")
        if not assumed:
            return tbl
        self.mocap_assumed[agent] = assumed
        columns = {"px": p[:, 0], "py": p[:, 1], "pz": p[:, 2], "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2],
                   "qw": q[:, 3]}
        for name, values in columns.items():
            tbl = tbl.set_column(tbl.schema.get_field_index(name), name, pa.array(values, pa.float64()))
        return tbl

    def check_units(self) -> None:
        """Warn when an IMU's gyro looks like deg/s: rates beyond any MEMS gyro's range in rad/s, or
        about 57 (180/pi) times the rotation rate the motion capture shows."""
        for name in self.rig.agents:
            gyro = self.imu.rate_p95.get(name)
            if gyro is None:
                continue
            mocap = self.mocap.rate_p95.get(name)
            why = None
            if gyro > GYRO_FULL_SCALE:
                why = (f"95 % of |gyro| is up to {gyro:.1f}, beyond the +-{GYRO_FULL_SCALE:.1f} rad/s "
                       "(2000 deg/s) range of MEMS gyros")
            elif mocap is not None and mocap > 0.2 and 30.0 < gyro / mocap < 110.0:
                why = (f"|gyro| (95th percentile {gyro:.2f}) is {gyro / mocap:.0f} times the rotation rate "
                       f"of the motion capture ({mocap:.2f} rad/s); deg/s is 57.3 times rad/s")
            if why:
                self.acct.warn(
                    f"agents.{name}.imu: the gyro looks like deg/s, vifuse expects rad/s (sensor_msgs/Imu "
                    f"angular_velocity, EuRoC w_RS_S): {why}"
                )

    def check_time_overlap(self) -> None:
        """Warn when an agent's streams do not overlap in time: a camera or IMU stamped on another clock
        (e.g. time since boot against wall time) gives windows with no bearings or no truth."""
        def span(key: str) -> tuple[int, int] | None:
            st = self.acct.streams.get(key)
            if st is None or not st.rows or st.t_min_ns is None or st.t_max_ns is None:
                return None
            return st.t_min_ns, st.t_max_ns

        def fmt(sp: tuple[int, int]) -> str:
            return f"[{sp[0] * 1e-9:.3f}, {sp[1] * 1e-9:.3f}] s"

        for name in self.rig.agents:
            imu = span(f"{name}/imu")
            if imu is None:
                continue
            others = [(f"{name}/{CAMERA}", "camera")]
            if self.rig.clock == "common":  # per-agent: mocap is on its own clock by design
                others.append((f"{name}/mocap", "mocap"))
            for key, what in others:
                sp = span(key)
                if sp is not None and (sp[1] < imu[0] or sp[0] > imu[1]):
                    hint = "" if what == "camera" else " (or set clock: per-agent in the rig)"
                    self.acct.warn(
                        f"agents.{name}: the {what} stream {fmt(sp)} and the IMU {fmt(imu)} do not overlap in "
                        f"time: they are stamped on different clocks{hint}"
                    )

    def _imu_source(self, a: AgentConfig) -> str:
        if a.imu.file is not None:
            return str(a.imu.file)
        if a.source_kind == "mcap" and a.imu.split_topics:
            return f"{a.source} topics {a.imu.gyro_topic} + {a.imu.accel_topic}"
        if a.source_kind == "mcap":
            return f"{a.source} topic {a.imu.topic}"
        return str(a.source)

    def manifest(self, rows: dict[str, dict[str, int]], bearings: dict[str, Any] | None) -> dict[str, Any]:
        left: dict[str, dict[str, int]] = defaultdict(dict)
        repaired: dict[str, dict[str, int]] = defaultdict(dict)
        streams = {}
        for key, st in sorted(self.acct.streams.items()):
            for reason, n in st.left_out.items():
                if n:
                    left[reason][key] = int(n)
            for reason, n in st.repaired.items():
                if n:
                    repaired[reason][key] = int(n)
            streams[key] = {
                "source": st.source,
                "received": int(st.received),
                "rows": int(st.rows),
                "t_min_ns": st.t_min_ns,
                "t_max_ns": st.t_max_ns,
                "left_out": {k: int(v) for k, v in st.left_out.items() if v},
                "repaired": {k: int(v) for k, v in st.repaired.items() if v},
            }
        if self.acct.unknown_topics:
            left["unknown_topic"] = {t: int(u["count"]) for t, u in sorted(self.acct.unknown_topics.items())}
        for inp in self.inputs:
            if inp.get("truncated"):
                left["truncated"][inp["path"]] = 1
        if bearings:
            for reason, n in bearings["left_out"].items():
                left[reason]["bearings"] = int(n)
            for reason, n in bearings["repaired"].items():
                repaired[reason]["bearings"] = int(n)
        return {
            "vifuse_manifest": 1,
            "tool": {"name": "vifuse", "version": __version__},
            "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "rig": str(self.rig.path),
            "inputs": self.inputs,
            "rows": {t: dict(sorted(v.items())) for t, v in rows.items()},
            "streams": streams,
            "bearings": bearings,
            "left_out": {k: dict(sorted(v.items())) for k, v in sorted(left.items())},
            "repaired": {k: dict(sorted(v.items())) for k, v in sorted(repaired.items())},
            "unknown_topics": self.acct.unknown_topics,
            "warnings": self.acct.warnings,
        }


# ============================================================================================ helpers


def with_empty_blocks(rig: Rig) -> Rig:
    """``camera: {}`` / ``mocap: {}`` in the rig mean "this agent has one, found in its source" (e.g. an ASL
    folder's cam0 and ground truth); the rig loader reads an empty block as absent."""
    for name, a in rig.agents.items():
        raw = rig.raw["agents"][name]
        if a.camera is None and raw.get("camera") == {}:
            a = replace(a, camera=CameraConfig(None, None, None, None, None))
        if a.mocap is None and raw.get("mocap") == {}:
            a = replace(a, mocap=MocapConfig(None, None, None, None, "y", np.eye(4)))
        rig = rig.with_agent(a)
    return rig


def _raw_channels(enc: str) -> int:
    return RAW_CHANNELS[enc]


def repack_rows(data: bytes | memoryview, height: int, step: int, row_bytes: int) -> bytes:
    arr = np.frombuffer(data, np.uint8).reshape(height, step)
    return np.ascontiguousarray(arr[:, :row_bytes]).tobytes()


BIG_ENDIAN_SENSITIVE = {"mono16", "16uc1"}  # raw encodings whose pixels are multi-byte


def raw_pixels(
    enc: str, width: int, height: int, step: int, is_bigendian: int, data: bytes | memoryview, st: StreamStats
) -> bytes | memoryview:
    """Raw pixels as the frames table stores them: rows tightly packed (width x bytes per pixel) and
    16-bit values little endian. ``enc`` is lower case and ``data`` passed :func:`check_raw`."""
    row_bytes = width * _raw_channels(enc)
    if step != row_bytes:
        data = repack_rows(data, height, step, row_bytes)
        st.repaired["row_padding_removed"] += 1
    if is_bigendian and enc in BIG_ENDIAN_SENSITIVE:
        data = np.frombuffer(data, ">u2").astype("<u2").tobytes()
        st.repaired["big_endian_pixels_swapped"] += 1
    return data


def stored_pixels(
    enc: str, width: int, height: int, data: bytes | memoryview, st: StreamStats
) -> tuple[str, bytes | memoryview]:
    """(encoding, pixels) as the frames table stores them: YUV 4:2:2 (which the detector does not read)
    converted to bgr8, counted in ``repaired.yuv422_converted_to_bgr8``; every other encoding as it is."""
    if enc in YUV422_TO_BGR:
        st.repaired["yuv422_converted_to_bgr8"] += 1
        return "bgr8", yuv422_to_bgr8(enc, width, height, data)
    return enc, data


def decode_robust(fn: Callable[[list[bytes]], Any], payloads: list[bytes]) -> tuple[Any, list[int]]:
    """Decode a batch; when it fails, decode one by one and return the indices that do not decode."""
    try:
        return fn(payloads), []
    except CdrDecodeError:
        pass
    good, bad = [], []
    for i, p in enumerate(payloads):
        try:
            fn([p])
            good.append(p)
        except CdrDecodeError:
            bad.append(i)
    return (fn(good) if good else None), bad


def _topic_hint(topic: str, topics: dict[str, ChannelInfo]) -> str:
    """' (did you mean /imu0?)' when the rig's name differs from one in the file only by slashes or case."""
    def key(name: str) -> str:
        return name.strip("/").lower()

    close = [t for t in topics if key(t) == key(topic)]
    if not close:
        close = difflib.get_close_matches(topic, list(topics), n=1, cutoff=0.8)
    return f" (did you mean {close[0]}?)" if close else ""


def guess_camera_info_topic(image_topic: str, topics: dict[str, ChannelInfo]) -> str | None:
    """``/alpha/camera/image_raw/compressed`` -> ``/alpha/camera/camera_info`` if that is CameraInfo."""
    ns = image_topic
    for suffix in (
        "/compressed",
        "/image_raw",
        "/image_rect_color",
        "/image_rect",
        "/image_color",
        "/image_mono",
        "/image",
    ):
        if ns.endswith(suffix):
            ns = ns[: -len(suffix)]
    cand = f"{ns}/camera_info"
    ch = topics.get(cand)
    if ch is not None and normalize_type_name(ch.schema_name) == ros2_msgs.CAMERA_INFO:
        return cand
    return None


_CI_MODELS = {
    "plumb_bob": "radtan",
    "radtan": "radtan",
    "rational_polynomial": "radtan",  # k1 k2 p1 p2 k3 k4 k5 k6: plumb_bob when k4 = k5 = k6 = 0
    "equidistant": "equidistant",
    "fisheye": "equidistant",
    "none": "none",
    "": "none",
}


def camchain_from_camera_info(ci: CameraInfoRecord, key: str) -> dict[str, Any]:
    """A Kalibr camchain (cam0) from a ROS CameraInfo: K -> intrinsics, plumb_bob -> radtan."""
    model = ci.distortion_model.lower()
    if model not in _CI_MODELS:
        raise RecordingError(
            f"{key}: CameraInfo distortion_model {ci.distortion_model!r} is not supported (plumb_bob, "
            "rational_polynomial without k4-k6, equidistant); give a Kalibr camchain"
        )
    dmodel = _CI_MODELS[model]
    d = list(ci.d)
    if model == "rational_polynomial":
        if len(d) < 8 or any(x != 0.0 for x in d[5:]):
            raise RecordingError(
                f"{key}: CameraInfo rational_polynomial with k4, k5, k6 = {d[5:8]} is not supported (only its "
                "plumb_bob part: k4 = k5 = k6 = 0); give a Kalibr camchain (radtan or equidistant)"
            )
        d = d[:5]
    if not d:  # no coefficients (drivers of rectified or uncalibrated-distortion cameras): no distortion
        dmodel = "none"
    if dmodel == "none":
        if any(d):
            raise RecordingError(f"{key}: CameraInfo distortion_model {ci.distortion_model!r} with coefficients {d}")
        d = []
    elif dmodel == "radtan":
        if len(d) == 5 and d[4] == 0.0:
            d = d[:4]
        if len(d) not in (4, 5):
            raise RecordingError(f"{key}: CameraInfo plumb_bob needs 4 or 5 coefficients, got {len(d)}")
    elif len(d) != 4:
        raise RecordingError(f"{key}: CameraInfo equidistant needs 4 coefficients, got {len(d)}")
    k = ci.k
    if not all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
        raise RecordingError(f"{key}: CameraInfo K has no positive focal lengths ({k})")
    return {
        "cam0": {
            "camera_model": "pinhole",
            "intrinsics": [k[0], k[4], k[2], k[5]],
            "distortion_model": dmodel,
            "distortion_coeffs": d,
            "resolution": [int(ci.width), int(ci.height)],
            "T_cam_imu": np.eye(4).tolist(),
            "timeshift_cam_imu": 0.0,
        }
    }


def detect_mocap_format(path: Path) -> str:
    line = asl_io._first_line(Path(path))
    return "motive" if line.startswith("Format Version") else "euroc"


def sha256_file(path: Path, h: Any = None) -> tuple[str, int]:
    h = h or hashlib.sha256()
    size = 0
    try:
        with Path(path).open("rb") as fh:
            while True:
                block = fh.read(1 << 20)
                if not block:
                    break
                size += len(block)
                h.update(block)
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    return h.hexdigest(), size


def _check_out(out: Path, rig: Rig) -> None:
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "manifest.json").is_file():
        raise OutputError(
            f"{out}: exists, is not empty and is not a vifuse dataset (no manifest.json); "
            "refusing to replace it - choose a new --out folder"
        )
    for a in rig.agents.values():
        for p in (a.source, a.imu.file, a.imu.kalibr, a.camera.camchain if a.camera else None):
            if p is not None and out.is_dir() and (Path(p).absolute() == out or out in Path(p).absolute().parents):
                raise OutputError(f"{out}: holds the input {p}; choose a --out folder outside the recording")


def ingest(rig_path: Path | str, out_dir: Path | str, on_corrupt: str = "error") -> Path:
    """Read every source of the rig into the dataset folder ``out_dir`` (replaced atomically).

    Parameters
    ----------
    rig_path
        The rig YAML (``schemas/rig.jsonschema.json``).
    out_dir
        Dataset folder to write. A previous dataset there is replaced only when the new one is complete.
    on_corrupt
        ``"error"`` (default) or ``"skip"``: what a corrupt MCAP chunk does.

    Returns
    -------
    Path
        ``out_dir``.
    """
    rig = load_rig(rig_path)
    out = Path(out_dir).expanduser().absolute()
    _check_out(out, rig)
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        job = Ingest(rig, out, tmp, on_corrupt)
        job.run()
        shutil.rmtree(job.scratch, ignore_errors=True)
    rows = ", ".join(f"{k} {sum(v.values())}" for k, v in job_rows(out).items())
    logger.info(f"ingest: wrote {out} (rows: {rows}; see manifest.json)")
    return out


def job_rows(out: Path) -> dict[str, dict[str, int]]:
    import json

    return json.loads((out / "manifest.json").read_text())["rows"]
