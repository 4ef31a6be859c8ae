"""``vifuse detect OUT/``: frames + rig -> OUT/bearings.parquet.

Reads ``OUT/rig.yaml`` and ``OUT/frames.parquet`` (and ``OUT/camera_info.parquet`` when ingest
wrote one). The work is cut into tasks of consecutive frames of one observer camera: a task is
``(frames Parquet file, row group, row range)``, never the frame bytes, so the same task runs in
this process, on the local process pool or on a Dask worker that mounts the same file system
(:func:`vifuse_cli.parallel.map_tasks`). Each task reads its own frames
(``pq.ParquetFile.read_row_group``), starts with a fresh tracker (its first frame is searched
full-frame, as after a lost track) and returns its bearings rows as an Arrow table. The tasks are
fixed by the table's row groups and ``chunk_frames`` only, so the output does not depend on the
number of workers or the executor. Landmark candidates are associated into tracks in the main
process (sequential, cheap), and the rows are streamed into the bearings table as results arrive
(:class:`~vifuse_cli.io.store.TableWriter`, atomic), so memory does not grow with the number of
frames.

One row per frame and target drone, found or not; one row per frame and live landmark track.

The worker side (tasks, decoding, rows) lives in :mod:`.worker`, which a pool worker imports
without this module's dependencies (the store, pandas, scipy for the landmark assignment).
"""

from __future__ import annotations

import collections
import hashlib
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from vifuse_cli.detect.worker import (  # noqa: F401  (re-exported: tasks, rows, decoding)
    CHUNK_FRAMES,
    FRAME_COLUMNS,
    FrameTask,
    RowBuilder,
    StreamSpec,
    TaskResult,
    UndecodableFrame,
    _parquet_file,
    decode_frame,
    detect_task,
)
from vifuse_cli.errors import DatasetError, UsageError
from vifuse_cli.io.rig import CameraCalibration, Rig, load_dataset_rig
from vifuse_cli.io.store import TableWriter, read_table, table_path
from vifuse_cli.log import Progress, logger
from vifuse_cli.parallel import ExecutorConfig, map_tasks

if TYPE_CHECKING:
    from vifuse_cli.detect.landmarks import LandmarkTracker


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


def frame_files(dataset: Path) -> list[tuple[Path, str | None]]:
    """The frames table's Parquet files: ``(file, agent)`` for a hive folder ``agent=<a>/``, or
    ``(file, None)`` for a single file with an ``agent`` column."""
    path = table_path(dataset, "frames")
    if not path.exists():
        raise DatasetError(f"{path}: table 'frames' not found (run `vifuse ingest` first)")
    if path.is_dir():
        out = []
        for sub in sorted(p for p in path.iterdir() if p.is_dir() and p.name.startswith("agent=")):
            out += [(f, sub.name[len("agent=") :]) for f in sorted(sub.glob("*.parquet"))]
        return out
    return [(path, None)]


def plan_tasks(
    dataset: Path,
    observers: list[str],
    spec_for: Callable[[str, str], StreamSpec],
    chunk_frames: int,
) -> list[FrameTask]:
    """Cut the frames of the observer cameras into tasks: per Parquet file and row group, the runs of
    one (agent, camera), at most ``chunk_frames`` frames each. Reads only the agent and camera
    columns. Ordered by observer (``observers``, rig order), then stored order; ``spec_for(agent,
    camera)`` gives the stream's :class:`StreamSpec`.
    """
    per_agent: dict[str, list[FrameTask]] = {a: [] for a in observers}
    index: collections.Counter = collections.Counter()
    for file, agent in frame_files(dataset):
        if agent is not None and agent not in observers:
            continue
        pf = _parquet_file(str(file))
        names = pf.schema_arrow.names
        missing = [c for c in ["camera", *FRAME_COLUMNS] if c not in names]
        if agent is None and "agent" not in names:
            missing.append("agent")
        if missing:
            raise DatasetError(f"{file}: table 'frames' has no column(s) {', '.join(missing)}")
        cols = ["camera"] if agent is not None else ["agent", "camera"]
        for g in range(pf.num_row_groups):
            try:
                part = pf.read_row_group(g, columns=cols)
            except (OSError, pa.ArrowInvalid) as exc:
                raise DatasetError(f"{file}: row group {g}: cannot read frames: {exc}") from exc
            cams = part.column("camera").to_pylist()
            agents = part.column("agent").to_pylist() if agent is None else [agent] * len(cams)
            start = 0
            while start < len(cams):
                key = (agents[start], cams[start])
                stop = start + 1
                while stop < len(cams) and stop - start < chunk_frames and (agents[stop], cams[stop]) == key:
                    stop += 1
                a, cam = key
                if a in observers:
                    spec = spec_for(a, cam)
                    per_agent[a].append(FrameTask(str(file), g, start, stop, index[key], spec))
                index[key] += stop - start
                start = stop
    return [t for a in observers for t in per_agent[a]]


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
    executor: ExecutorConfig | None = None,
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
    chunk_frames : frames per task at most (the tracker restarts with a full-frame search at each).
    executor : how tasks run (``serial``, ``process`` pool, or ``dask``); default the process pool
        with ``workers``.

    Returns the table path, or None when detection was skipped (external bearings).
    """
    dataset = Path(dataset)
    if every < 1:
        raise UsageError(f"--every {every}: expected a positive number of frames")
    if workers < 0:
        raise UsageError(f"--workers {workers}: expected 0 (all cores) or a positive number")
    if chunk_frames < 1:
        raise UsageError(f"chunk_frames {chunk_frames}: expected a positive number of frames")
    config = executor or ExecutorConfig("process", workers)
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
        overlay_dir = Path(overlay).absolute()
        try:
            overlay_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"--overlay {overlay_dir}: cannot create the folder ({exc.strerror})") from exc
    calibs = _calibrations(dataset, rig)
    landmarks = rig.landmarks_w is not None
    observer_targets: dict[str, tuple] = {}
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
        if targets or landmarks:
            observer_targets[observer] = targets
    specs: dict[tuple[str, str], StreamSpec] = {}

    def spec_for(observer: str, camera: str) -> StreamSpec:
        if (observer, camera) not in specs:
            calib = calibs.get((observer, camera))
            if calib is None:
                raise DatasetError(
                    f"{rig_path}: agent {observer} camera {camera}: no calibration (give "
                    f"agents.{observer}.camera.camchain in the rig, or a CameraInfo topic at ingest)"
                )
            targets = observer_targets[observer]
            key = hashlib.sha1(pickle.dumps((observer, camera, calib, targets, landmarks))).hexdigest()
            specs[(observer, camera)] = StreamSpec(
                observer,
                camera,
                calib,
                targets,
                landmarks,
                str(overlay_dir) if overlay_dir else None,
                every,
                orange,
                key,
            )
        return specs[(observer, camera)]

    tasks = plan_tasks(dataset, list(observer_targets), spec_for, chunk_frames)
    if landmarks:
        from vifuse_cli.detect.landmarks import LandmarkTracker  # scipy.optimize: main process only, when needed

    trackers: dict[tuple[str, str], LandmarkTracker] = {}
    counts: dict[tuple[str, str], collections.Counter] = {}
    progress = Progress("detect", total=sum(t.row_stop - t.row_start for t in tasks))
    try:
        with TableWriter(dataset, "bearings") as writer:
            for task, result in zip(tasks, map_tasks(detect_task, tasks, config), strict=True):
                spec = task.spec
                key = (spec.observer, spec.camera)
                c = counts.setdefault(key, collections.Counter())
                c["_frames"] += result.n_frames
                c.update(result.counts)
                table = result.rows
                if spec.landmarks:
                    tracker = trackers.setdefault(key, LandmarkTracker())
                    lm = RowBuilder(spec)
                    for t_cam, cands in result.landmark_frames:
                        for track_id, cand in tracker.step(t_cam, cands):
                            lm.landmark(t_cam, track_id, cand)
                    c.update(f"landmark {s}" for s in lm.columns["status"])
                    table = pa.concat_tables([table, lm.table()])
                if table.num_rows:
                    writer.write(table.take(pc.sort_indices(
                        table, sort_keys=[("t_ns", "ascending"), ("target", "ascending")]
                    )))
                progress.update(result.n_frames)
    finally:
        progress.close()
    for (obs, cam), c in counts.items():
        total = c.pop("_frames", 0)
        summary = ", ".join(f"{k} {v}" for k, v in sorted(c.items()))
        logger.info(f"detect: {obs}/{cam}: {total} frames; {summary}")
    return table_path(dataset, "bearings")
