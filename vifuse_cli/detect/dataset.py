"""``vifuse detect OUT/``: frames + rig -> OUT/bearings.parquet.

Reads ``OUT/rig.yaml`` and ``OUT/frames.parquet`` (and ``OUT/camera_info.parquet`` when ingest
wrote one), streams the frames of each observer camera in time order in chunks of consecutive
frames, detects in a process pool (each worker keeps its own tracker through its chunk; the first
frame of a chunk is searched full-frame), associates landmark blobs into tracks in the main process
(sequential, cheap), and writes the bearings table atomically with a streaming writer, so memory
does not grow with the number of frames.

One row per frame and target drone, found or not; one row per frame and live landmark track.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import multiprocessing
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds

from vifuse_cli.detect.camera import CameraModel
from vifuse_cli.detect.detector import FrameDetector, FrameResult, draw_overlay
from vifuse_cli.detect.landmarks import LandmarkTracker
from vifuse_cli.detect.pairing import TargetGeometry
from vifuse_cli.errors import DatasetError, UsageError
from vifuse_cli.io.rig import CameraCalibration, Rig, load_dataset_rig
from vifuse_cli.io.store import TableWriter, read_table, table_path
from vifuse_cli.log import Progress, logger

CHUNK_FRAMES = 48
FRAME_COLUMNS = ["camera", "t_ns", "encoding", "width", "height", "data"]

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


# ------------------------------------------------------------------------------------------ workers
@dataclass(frozen=True)
class StreamSpec:
    """What a worker needs to detect in one observer camera's frames (picklable)."""

    observer: str
    camera: str
    calibration: CameraCalibration
    targets: tuple[tuple[str, tuple[tuple[float, float, float], ...], float], ...]
    landmarks: bool
    overlay_dir: str | None
    every: int
    overlay_range: tuple[int, int] | None


_WORKER_CACHE: dict[Any, FrameDetector] = {}


def _init_worker() -> None:
    cv2.setNumThreads(1)


def _detector_for(spec: StreamSpec) -> FrameDetector:
    key = (spec.observer, spec.camera)
    det = _WORKER_CACHE.get(key)
    if det is None:
        cam = CameraModel.from_calibration(spec.calibration)
        targets = [TargetGeometry(n, np.array(t, float).reshape(-1, 3), d) for n, t, d in spec.targets]
        det = FrameDetector(cam, targets, landmarks=spec.landmarks)
        _WORKER_CACHE[key] = det
    return det


def process_chunk(
    spec: StreamSpec, frames: list[tuple[int, int, str, int, int, bytes]]
) -> list[tuple[int, list[dict[str, Any]], list[dict[str, Any]]]]:
    """Detect in consecutive frames ``(index, t_ns, encoding, width, height, data)``.

    Returns per frame ``(t_cam_ns, target rows, landmark candidates)``.
    """
    det = _detector_for(spec)
    det.reset()
    cam = det.cam
    out = []
    last_t = None
    for index, t_ns, encoding, width, height, data in frames:
        if last_t is not None and t_ns <= last_t:
            det.reset()  # time went backwards: no prediction across it
        last_t = t_ns
        try:
            img = decode_frame(encoding, width, height, data)
        except UndecodableFrame:
            out.append(
                (
                    t_ns,
                    [_empty_row(spec, t_ns, name, "rejected:undecodable") for name, _, _ in spec.targets],
                    [],
                )
            )
            continue
        if img.shape[1] != cam.width or img.shape[0] != cam.height:
            raise DatasetError(
                f"frames: agent {spec.observer} camera {spec.camera} t_ns {t_ns}: image is "
                f"{img.shape[1]}x{img.shape[0]}, the calibration says {cam.width}x{cam.height}"
            )
        res = det.process(img, t_ns)
        out.append((t_ns, [_target_row(spec, cam, res, k) for k in range(len(res.targets))], res.landmarks))
        if (
            spec.overlay_dir
            and index % max(spec.every, 1) == 0
            and (spec.overlay_range is None or spec.overlay_range[0] <= index < spec.overlay_range[1])
        ):
            _write_overlay(spec, img, res, index)
    return out


def _write_overlay(spec: StreamSpec, img: np.ndarray, res: FrameResult, index: int) -> None:
    folder = Path(spec.overlay_dir)  # type: ignore[arg-type]
    name = f"{spec.observer}_{spec.camera}_{index:06d}_{res.t_cam_ns}.png"
    tmp = folder / f".tmp-{os.getpid()}-{name}"
    label = f"{spec.observer}/{spec.camera} frame {index} t_cam_ns {res.t_cam_ns}"
    if not cv2.imwrite(str(tmp), draw_overlay(img, res, label)):
        raise DatasetError(f"cannot write overlay {folder / name}")
    os.replace(tmp, folder / name)


def _shift_ns(spec: StreamSpec) -> int:
    return int(round(spec.calibration.timeshift_cam_imu * 1e9))


def _empty_row(
    spec: StreamSpec, t_cam_ns: int, target: str, status: str, mode: str = "full"
) -> dict[str, Any]:
    return {
        "observer": spec.observer,
        "camera": spec.camera,
        "t_ns": t_cam_ns + _shift_ns(spec),
        "t_cam_ns": t_cam_ns,
        "target": target,
        "status": status,
        "mode": mode,
        "n_tags": 0,
        "tag_u": [],
        "tag_v": [],
        "tag_bx": [],
        "tag_by": [],
        "tag_bz": [],
        "bx": None,
        "by": None,
        "bz": None,
        "sigma_rad": None,
    }


def _target_row(spec: StreamSpec, cam: CameraModel, res: FrameResult, k: int) -> dict[str, Any]:
    tr = res.targets[k]
    row = _empty_row(spec, res.t_cam_ns, tr.target, tr.status, tr.mode)
    if tr.blobs:
        row.update(
            n_tags=len(tr.blobs),
            tag_u=[b.u for b in tr.blobs],
            tag_v=[b.v for b in tr.blobs],
            tag_bx=tr.rays_b[:, 0].tolist(),
            tag_by=tr.rays_b[:, 1].tolist(),
            tag_bz=tr.rays_b[:, 2].tolist(),
        )
    if tr.bearing_b is not None:
        row.update(
            bx=float(tr.bearing_b[0]),
            by=float(tr.bearing_b[1]),
            bz=float(tr.bearing_b[2]),
            sigma_rad=tr.sigma_rad,
        )
    return row


def landmark_rows(
    spec: StreamSpec, tracker: LandmarkTracker, t_cam_ns: int, candidates: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """Associate one frame's landmark candidates and make their rows (``target = 'landmark:<id>'``)."""
    rows = []
    for track_id, cand in tracker.step(t_cam_ns, candidates):
        target = f"landmark:{track_id}"
        if cand is None:
            rows.append(_empty_row(spec, t_cam_ns, target, "lost"))
            continue
        row = _empty_row(spec, t_cam_ns, target, "ok")
        r = cand["ray_b"]
        row.update(
            n_tags=1,
            tag_u=[cand["u"]],
            tag_v=[cand["v"]],
            tag_bx=[float(r[0])],
            tag_by=[float(r[1])],
            tag_bz=[float(r[2])],
            bx=float(r[0]),
            by=float(r[1]),
            bz=float(r[2]),
            sigma_rad=cand["sigma_rad"],
        )
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------------------ dataset
def _calibrations(dataset: Path, rig: Rig) -> dict[tuple[str, str], CameraCalibration]:
    """Calibrations per (agent, camera): camera_info table first, the rig's camchain otherwise."""
    out: dict[tuple[str, str], CameraCalibration] = {}
    for name, agent in rig.agents.items():
        if agent.camera is not None and agent.camera.calibration is not None:
            out[(name, "cam0")] = agent.camera.calibration
    if table_path(dataset, "camera_info").exists():
        info = read_table(dataset, "camera_info").to_pylist()
        for row in info:
            key = (row["agent"], row["camera"])
            t = np.array(row["T_cam_imu"], float).reshape(4, 4) if row.get("T_cam_imu") else np.eye(4)
            try:
                out[key] = CameraCalibration(
                    tuple(float(x) for x in row["intrinsics"]),
                    str(row["distortion_model"]),
                    tuple(float(x) for x in (row["distortion"] or [])),
                    (int(row["width"]), int(row["height"])),
                    T_cam_imu=t,
                    timeshift_cam_imu=float(row["timeshift_cam_imu"] or 0.0),
                    camera_model=str(row["model"]),
                    source=row.get("source"),
                )
            except (TypeError, ValueError) as exc:
                raise DatasetError(
                    f"{table_path(dataset, 'camera_info')}: agent {key[0]} camera {key[1]}: "
                    f"invalid calibration ({exc})"
                ) from exc
    return out


def _frames_dataset(dataset: Path) -> ds.Dataset:
    path = table_path(dataset, "frames")
    if not path.exists():
        raise DatasetError(f"{path}: table 'frames' not found (run `vifuse ingest` first)")
    try:
        if path.is_dir():
            part = pa.schema([pa.field("agent", pa.string())])
            return ds.dataset(path, format="parquet", partitioning=ds.partitioning(part, flavor="hive"))
        return ds.dataset(path, format="parquet")
    except (OSError, pa.ArrowInvalid) as exc:
        raise DatasetError(f"{path}: cannot read table 'frames': {exc}") from exc


def _iter_frames(frames: ds.Dataset, agent: str, batch_rows: int) -> Iterator[tuple[str, tuple]]:
    """(camera, (t_ns, encoding, width, height, data)) in stored order, streaming by batches."""
    scanner = frames.scanner(
        columns=FRAME_COLUMNS,
        filter=ds.field("agent") == agent,
        batch_size=batch_rows,
        batch_readahead=1,  # bounded memory: at most ~2 batches of encoded frames in flight here
        fragment_readahead=1,
    )
    for batch in scanner.to_batches():
        cols = [batch.column(c).to_pylist() for c in FRAME_COLUMNS]
        yield from (
            (c, (int(t), e, int(w or 0), int(h or 0), d)) for c, t, e, w, h, d in zip(*cols, strict=True)
        )


def _parse_range(overlay_range: str | None) -> tuple[int, int] | None:
    if not overlay_range:
        return None
    try:
        a, b = overlay_range.split(":")
        lo, hi = int(a or 0), int(b) if b else 2**62
    except ValueError as exc:
        raise UsageError(
            f"--overlay-range {overlay_range!r}: expected START:END frame indices, e.g. 100:400"
        ) from exc
    if lo < 0 or hi <= lo:
        raise UsageError(f"--overlay-range {overlay_range!r}: expected 0 <= START < END")
    return lo, hi


def detect_dataset(
    dataset: Path | str,
    workers: int = 0,
    overlay: Path | str | None = None,
    every: int = 10,
    force: bool = False,
    overlay_range: str | None = None,
    chunk_frames: int = CHUNK_FRAMES,
) -> Path | None:
    """Detect the tags in every frame of ``dataset`` and write ``dataset/bearings.parquet``.

    Parameters
    ----------
    dataset : folder written by ``vifuse ingest`` (rig.yaml, frames.parquet, camera_info.parquet).
    workers : worker processes; 0 = number of cores, 1 = in this process.
    overlay : folder for PNG overlays (detections, search region, prediction); None = none.
    every : with ``overlay``, every N-th frame of each camera.
    force : detect even if the rig gives external bearings (which ingest wrote to bearings.parquet).
    overlay_range : ``"START:END"`` frame indices (per camera) to restrict the overlays to.

    Returns the table path, or None when detection was skipped (external bearings).
    """
    dataset = Path(dataset)
    if every < 1:
        raise UsageError(f"--every {every}: expected a positive number of frames")
    if workers < 0:
        raise UsageError(f"--workers {workers}: expected 0 (all cores) or a positive number")
    rig = load_dataset_rig(dataset)
    rig_path = rig.path
    if rig.bearings is not None and not force:
        logger.warning(
            f"{rig_path}: key bearings names external bearings ({rig.bearings}); ingest imported "
            "them into bearings.parquet, so detection is skipped (use --force to detect anyway and "
            "replace them)"
        )
        return None
    orange = _parse_range(overlay_range)
    overlay_dir = None
    if overlay is not None:
        overlay_dir = Path(overlay)
        try:
            overlay_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"--overlay {overlay_dir}: cannot create the folder ({exc.strerror})") from exc
    calibs = _calibrations(dataset, rig)
    frames = _frames_dataset(dataset)
    landmarks = rig.landmarks_w is not None
    n_workers = (os.cpu_count() or 1) if workers == 0 else workers
    pool = None
    if n_workers > 1:
        pool = cf.ProcessPoolExecutor(
            n_workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker
        )
    else:
        _init_worker()
    counts: dict[tuple[str, str], collections.Counter] = {}
    progress = Progress("detect")
    try:
        with TableWriter(dataset, "bearings") as writer:
            for observer, agent in rig.agents.items():
                if agent.camera is None:
                    continue
                targets = tuple(
                    (n, tuple(map(tuple, a.tags_b.tolist())), a.tag_diameter)
                    for n, a in rig.agents.items()
                    if n != observer and len(a.tags_b) >= 2
                )
                for n, a in rig.agents.items():
                    if n != observer and 0 < len(a.tags_b) < 2:
                        logger.warning(f"{rig_path}: key agents.{n}.tags: one tag only; detection needs two")
                if not targets and not landmarks:
                    continue
                _run_observer(
                    observer,
                    targets,
                    landmarks,
                    calibs,
                    frames,
                    pool,
                    n_workers,
                    writer,
                    overlay_dir,
                    every,
                    orange,
                    chunk_frames,
                    counts,
                    progress,
                    rig_path,
                )
    finally:
        progress.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    for (obs, cam), c in counts.items():
        total = c.pop("_frames", 0)
        summary = ", ".join(f"{k} {v}" for k, v in sorted(c.items()))
        logger.info(f"detect: {obs}/{cam}: {total} frames; {summary}")
    return table_path(dataset, "bearings")


def _run_observer(
    observer: str,
    targets,
    landmarks: bool,
    calibs,
    frames: ds.Dataset,
    pool,
    n_workers: int,
    writer: TableWriter,
    overlay_dir: Path | None,
    every: int,
    orange,
    chunk_frames: int,
    counts,
    progress: Progress,
    rig_path: Path,
) -> None:
    specs: dict[str, StreamSpec] = {}
    trackers: dict[str, LandmarkTracker] = {}
    pending: collections.deque = collections.deque()
    index: collections.Counter = collections.Counter()

    def spec_for(camera: str) -> StreamSpec:
        if camera not in specs:
            calib = calibs.get((observer, camera))
            if calib is None:
                raise DatasetError(
                    f"{rig_path}: agent {observer} camera {camera}: no calibration (give "
                    f"agents.{observer}.camera.camchain in the rig, or a CameraInfo topic at ingest)"
                )
            specs[camera] = StreamSpec(
                observer,
                camera,
                calib,
                targets,
                landmarks,
                str(overlay_dir) if overlay_dir else None,
                every,
                orange,
            )
            trackers[camera] = LandmarkTracker()
        return specs[camera]

    def drain(block_until: int) -> None:
        while len(pending) > block_until:
            spec, fut = pending.popleft()
            result = fut.result() if pool is not None else fut
            rows = []
            c = counts.setdefault((spec.observer, spec.camera), collections.Counter())
            for t_cam, target_rows, lm in result:
                rows.extend(target_rows)
                if spec.landmarks:
                    rows.extend(landmark_rows(spec, trackers[spec.camera], t_cam, lm))
                c["_frames"] += 1
            for r in rows:
                c[r["status"] if not r["target"].startswith("landmark:") else f"landmark {r['status']}"] += 1
            if rows:
                rows.sort(key=lambda r: (r["t_ns"], r["target"]))
                writer.write(pa.Table.from_pylist(rows))
            progress.update(len(result))

    def submit(camera: str, chunk: list) -> None:
        spec = spec_for(camera)
        if pool is not None:
            pending.append((spec, pool.submit(process_chunk, spec, chunk)))
            drain(2 * n_workers)
        else:
            pending.append((spec, process_chunk(spec, chunk)))
            drain(0)

    chunk: list = []
    chunk_camera = None
    for camera, (t_ns, enc, w, h, data) in _iter_frames(frames, observer, chunk_frames):
        if chunk and (camera != chunk_camera or len(chunk) >= chunk_frames):
            submit(chunk_camera, chunk)  # type: ignore[arg-type]
            chunk = []
        chunk_camera = camera
        chunk.append((index[camera], t_ns, enc, w, h, data))
        index[camera] += 1
    if chunk:
        submit(chunk_camera, chunk)  # type: ignore[arg-type]
    drain(0)
