"""The worker side of ``vifuse detect``: one task = frames of one observer camera -> bearings rows.

Kept apart from :mod:`.dataset` (planning, landmark association, writing) so that a worker
process imports only what a task needs: numpy, OpenCV, pyarrow.parquet and the detector, not
pandas, scipy or the dataset store (measured: the import of :mod:`.dataset` is ~1.3 s of CPU per
spawned worker, most of it scipy.optimize, pandas and pyarrow.dataset; this module ~0.5 s).

A task is ``(frames Parquet file, row group, row range)``, never the frame bytes: it reads its own
frames (``pq.ParquetFile.read_row_group``, the file kept open per worker), starts with a fresh
tracker (its first frame is searched full-frame, as after a lost track), decodes and detects frame
by frame and returns its bearings rows as an Arrow table. A worker keeps one detector (camera
model, lens tables) per stream key and the open Parquet file across tasks. (``cv2.imdecode`` has no
output-buffer argument in Python, so each frame is decoded into a new array.)
"""

from __future__ import annotations

import collections
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.detect.detector import FrameDetector, FrameResult, draw_overlay
from vifuse_cli.detect.pairing import TargetGeometry
from vifuse_cli.detect.segment import jpeg_chroma_step
from vifuse_cli.errors import DatasetError
from vifuse_cli.io.rig import CameraCalibration
from vifuse_cli.parallel import tune_malloc
from vifuse_cli.schemas import load_table_schema

CHUNK_FRAMES = 128  # frames per task (ingest writes row groups of 128 frames)
FRAME_COLUMNS = ["t_ns", "encoding", "width", "height", "data"]

# ROS sensor_msgs/Image Bayer encodings -> OpenCV conversion (as cv_bridge maps them)
_BAYER = {
    "bayer_rggb8": cv2.COLOR_BayerBG2BGR,
    "bayer_bggr8": cv2.COLOR_BayerRG2BGR,
    "bayer_gbrg8": cv2.COLOR_BayerGR2BGR,
    "bayer_grbg8": cv2.COLOR_BayerGB2BGR,
}
_MONO = {"mono8", "8uc1", "mono16", "16uc1"}


class UndecodableFrame(Exception):
    pass


def decode_frame(encoding: str, width: int, height: int, data: bytes) -> np.ndarray:
    """Frame bytes -> BGR uint8 image. Compressed (jpeg/png, incl. ROS ``"rgb8; jpeg compressed bgr8"``)
    or raw ``bgr8``/``rgb8``/``bgra8``/``rgba8``/Bayer rows. Raises :class:`UndecodableFrame` for
    corrupt bytes, :class:`DatasetError` for encodings that cannot carry red (mono)."""
    enc = (encoding or "").strip().lower()
    if "jpeg" in enc or "jpg" in enc or "png" in enc or enc in ("compressed", ""):
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise UndecodableFrame("cannot decode compressed image")
        return img
    if enc in _MONO:
        raise DatasetError(f"frames encoding {encoding!r}: the red tags need a colour camera")
    channels = {"bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4}.get(enc, 1 if enc in _BAYER else 0)
    if channels == 0:
        raise DatasetError(
            f"frames encoding {encoding!r} is not supported (expected jpeg, png, bgr8, rgb8, "
            "bgra8, rgba8 or bayer_*8)"
        )
    buf = np.frombuffer(data, np.uint8)
    if width <= 0 or height <= 0 or buf.size < width * height * channels:
        raise UndecodableFrame(f"{buf.size} bytes for a {width}x{height} {encoding} image")
    step = buf.size // height
    img = buf[: step * height].reshape(height, step)[:, : width * channels].reshape(height, width, channels)
    if enc == "bgr8":
        return np.ascontiguousarray(img)
    if enc == "rgb8":
        return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if enc == "bgra8":
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if enc == "rgba8":
        return cv2.cvtColor(img, cv2.COLOR_RGBA2BGR)
    return cv2.cvtColor(img[..., 0], _BAYER[enc])


# ------------------------------------------------------------------------------------------ tasks
@dataclass(frozen=True)
class StreamSpec:
    """What a worker needs to detect in one observer camera's frames (small, picklable).

    ``key`` fingerprints the calibration and targets: workers cache one detector per key (a Dask
    worker outlives one ``detect`` run, and another dataset may reuse the agent names).
    """

    observer: str
    camera: str
    calibration: CameraCalibration
    targets: tuple[tuple[str, tuple[tuple[float, float, float], ...], float], ...]
    landmarks: bool
    overlay_dir: str | None
    every: int
    overlay_range: tuple[int, int] | None
    key: str = ""


@dataclass(frozen=True)
class FrameTask:
    """Frames ``[row_start, row_stop)`` of row group ``row_group`` of the Parquet file ``path``: all
    of one observer camera, in stored (time) order. ``first_index`` is the camera's frame index of
    the first row (overlay file names and ``--overlay-range``)."""

    path: str
    row_group: int
    row_start: int
    row_stop: int
    first_index: int
    spec: StreamSpec


@dataclass
class TaskResult:
    """Bearings rows of the target drones (Arrow, bearings schema), the landmark candidates of
    every frame when landmarks are enabled, and the status counts."""

    rows: pa.Table
    landmark_frames: list[tuple[int, list[dict[str, Any]]]] = field(default_factory=list)
    n_frames: int = 0
    counts: dict[str, int] = field(default_factory=dict)


_WORKER_CACHE: dict[str, FrameDetector] = {}
_PARQUET_CACHE: dict[tuple[str, int, int], pq.ParquetFile] = {}


def _detector_for(spec: StreamSpec) -> FrameDetector:
    det = _WORKER_CACHE.get(spec.key)
    if det is None:
        cam = CameraModel.from_calibration(spec.calibration)
        targets = [TargetGeometry(n, np.array(t, float).reshape(-1, 3), d) for n, t, d in spec.targets]
        det = FrameDetector(cam, targets, landmarks=spec.landmarks)
        if len(_WORKER_CACHE) >= 8:
            _WORKER_CACHE.clear()
        _WORKER_CACHE[spec.key] = det
    return det


def _parquet_file(path: str) -> pq.ParquetFile:
    """The open file (one per worker, reused by the tasks on the same file while it is unchanged)."""
    try:
        st = os.stat(path)
        key = (path, st.st_mtime_ns, st.st_size)
        pf = _PARQUET_CACHE.get(key)
        if pf is None:
            pf = pq.ParquetFile(path)
            _PARQUET_CACHE.clear()
            _PARQUET_CACHE[key] = pf
    except (OSError, pa.ArrowInvalid) as exc:
        raise DatasetError(f"{path}: cannot read table 'frames': {exc}") from exc
    return pf


def _compression_step(encoding: str | None, data: pa.Buffer) -> float | None:
    """:func:`jpeg_chroma_step` of a JPEG frame (told by its bytes), 0 for raw or PNG frames, None
    (the detector's default) for a JPEG whose header has no table."""
    enc = (encoding or "").strip().lower()
    if "jpeg" in enc or "jpg" in enc or "png" in enc or enc in ("compressed", ""):
        view = memoryview(data).cast("B")  # pyarrow buffers export signed bytes
        return 0.0 if view[:8].tobytes() == b"\x89PNG\r\n\x1a\n" else jpeg_chroma_step(view)
    return 0.0


def detect_task(task: FrameTask) -> TaskResult:
    """Run one task: read its frames from the Parquet file by path, detect, return the rows."""
    cv2.setNumThreads(1)
    tune_malloc()  # the frame-sized buffers stay on the heap between frames (12-20 % less CPU)
    spec = task.spec
    det = _detector_for(spec)
    det.reset()
    cam = det.cam
    pf = _parquet_file(task.path)
    try:
        frames = pf.read_row_group(task.row_group, columns=FRAME_COLUMNS)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DatasetError(f"{task.path}: row group {task.row_group}: cannot read frames: {exc}") from exc
    frames = frames.slice(task.row_start, task.row_stop - task.row_start)
    t_list = frames.column("t_ns").to_pylist()
    enc_list = frames.column("encoding").to_pylist()
    w_list = frames.column("width").to_pylist()
    h_list = frames.column("height").to_pylist()
    data = frames.column("data").combine_chunks()
    rows = RowBuilder(spec)
    result = TaskResult(pa.table({}), n_frames=len(t_list))
    last_t = None
    names = [name for name, _, _ in spec.targets]
    for k, t_ns in enumerate(t_list):
        if t_ns is None:
            raise DatasetError(f"{task.path}: row group {task.row_group}: frame with a null t_ns")
        index = task.first_index + k
        if last_t is not None and t_ns <= last_t:
            det.reset()  # time went backwards: no prediction across it
        last_t = t_ns
        buf = data[k].as_buffer()
        try:
            if buf is None:
                raise UndecodableFrame("no image bytes")
            img = decode_frame(enc_list[k], int(w_list[k] or 0), int(h_list[k] or 0), buf)
            if k == 0 or enc_list[k] != enc_list[k - 1]:
                # the centroid covariance's compression term: the stream's JPEG quantization (one
                # header read per task; a stream keeps its quality), 0 for lossless frames
                det.compression_step_dn = _compression_step(enc_list[k], buf)
        except UndecodableFrame:
            for name in names:
                rows.empty(t_ns, name, "rejected:undecodable")
            if spec.landmarks:
                result.landmark_frames.append((t_ns, []))
            continue
        if img.shape[1] != cam.width or img.shape[0] != cam.height:
            raise DatasetError(
                f"frames: agent {spec.observer} camera {spec.camera} t_ns {t_ns}: image is "
                f"{img.shape[1]}x{img.shape[0]}, the calibration says {cam.width}x{cam.height}"
            )
        res = det.process(img, t_ns)
        for tr in res.targets:
            rows.target(res.t_cam_ns, tr)
        if spec.landmarks:
            result.landmark_frames.append((t_ns, res.landmarks))
        if (
            spec.overlay_dir
            and index % max(spec.every, 1) == 0
            and (spec.overlay_range is None or spec.overlay_range[0] <= index < spec.overlay_range[1])
        ):
            _write_overlay(spec, img, res, index)
    result.rows = rows.table()
    result.counts = dict(collections.Counter(rows.columns["status"]))
    return result


def _write_overlay(spec: StreamSpec, img: np.ndarray, res: FrameResult, index: int) -> None:
    folder = Path(spec.overlay_dir)  # type: ignore[arg-type]
    name = f"{spec.observer}_{spec.camera}_{index:06d}_{res.t_cam_ns}.png"
    tmp = folder / f".tmp-{os.getpid()}-{name}"
    label = f"{spec.observer}/{spec.camera} frame {index} t_cam_ns {res.t_cam_ns}"
    if not cv2.imwrite(str(tmp), draw_overlay(img, res, label)):
        raise DatasetError(f"cannot write overlay {folder / name}")
    os.replace(tmp, folder / name)


# ------------------------------------------------------------------------------------------ rows
_COLUMNS = [f.name for f in load_table_schema("bearings").arrow()]


class RowBuilder:
    """Bearings rows of one observer camera, accumulated column-wise (no per-row dicts)."""

    def __init__(self, spec: StreamSpec):
        self.spec = spec
        self.shift_ns = int(round(spec.calibration.timeshift_cam_imu * 1e9))
        self.columns: dict[str, list] = {c: [] for c in _COLUMNS}

    def _row(
        self, t_cam_ns: int, target: str, status: str, mode: str, n_tags: int, tag_u, tag_v, rays, bearing, sigma
    ) -> None:
        c = self.columns
        c["observer"].append(self.spec.observer)
        c["camera"].append(self.spec.camera)
        c["t_ns"].append(t_cam_ns + self.shift_ns)
        c["t_cam_ns"].append(t_cam_ns)
        c["target"].append(target)
        c["status"].append(status)
        c["mode"].append(mode)
        c["n_tags"].append(n_tags)
        c["tag_u"].append(tag_u)
        c["tag_v"].append(tag_v)
        if rays is None:
            c["tag_bx"].append([])
            c["tag_by"].append([])
            c["tag_bz"].append([])
        else:
            c["tag_bx"].append(rays[:, 0].tolist())
            c["tag_by"].append(rays[:, 1].tolist())
            c["tag_bz"].append(rays[:, 2].tolist())
        if bearing is None:
            c["bx"].append(None)
            c["by"].append(None)
            c["bz"].append(None)
        else:
            c["bx"].append(float(bearing[0]))
            c["by"].append(float(bearing[1]))
            c["bz"].append(float(bearing[2]))
        c["sigma_rad"].append(sigma)

    def empty(self, t_cam_ns: int, target: str, status: str, mode: str = "full") -> None:
        self._row(t_cam_ns, target, status, mode, 0, [], [], None, None, None)

    def target(self, t_cam_ns: int, tr) -> None:
        """A :class:`~vifuse_cli.detect.detector.TargetResult` row."""
        if tr.blobs:
            self._row(
                t_cam_ns,
                tr.target,
                tr.status,
                tr.mode,
                len(tr.blobs),
                [b.u for b in tr.blobs],
                [b.v for b in tr.blobs],
                np.asarray(tr.rays_b),
                tr.bearing_b,
                tr.sigma_rad,
            )
        else:
            self.empty(t_cam_ns, tr.target, tr.status, tr.mode)

    def landmark(self, t_cam_ns: int, track_id: int, cand: dict[str, Any] | None) -> None:
        target = f"landmark:{track_id}"
        if cand is None:
            self.empty(t_cam_ns, target, "lost")
            return
        r = np.asarray(cand["ray_b"], float).reshape(1, 3)
        self._row(t_cam_ns, target, "ok", "full", 1, [cand["u"]], [cand["v"]], r, r[0], cand["sigma_rad"])

    def table(self) -> pa.Table:
        return pa.table(self.columns, schema=load_table_schema("bearings").arrow())
