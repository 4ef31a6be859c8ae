"""EuRoC/ASL ``mav0`` folders, CSV logs in the EuRoC layout, timestamp-named image folders, and
OptiTrack Motive CSV exports.

EuRoC layout (column headers as the dataset writes them; a leading ``#`` and spaces are ignored)::

    mav0/imu0/data.csv                     #timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_z [m s^-2]
    mav0/imu0/sensor.yaml                  T_BS, noise densities, rate_hz
    mav0/cam0/data.csv                     #timestamp [ns],filename      (+ cam0/data/<filename>)
    mav0/cam0/sensor.yaml                  T_BS, intrinsics, distortion, resolution
    mav0/state_groundtruth_estimate0/data.csv   #timestamp, p_RS_R_x [m], ..., q_RS_w [], q_RS_x [], ...
    mav0/vicon0/data.csv (+ sensor.yaml)   #timestamp [ns],p_RS_R_x [m],...,q_RS_w [],...
    mav0/mocap0/data.csv                   TUM-VI: the same columns (pose of the IMU, T_B_M = identity)

EuRoC quaternions are scalar first (w, x, y, z); the tables store x, y, z, w. The ground-truth
estimate is the pose of the IMU body B itself (T_B_M = identity); vicon0 is the pose of the marker
body, placed in B by vicon0/sensor.yaml's T_BS; TUM-VI's mocap0 is the pose of the IMU (T_B_M = identity,
or mocap0/sensor.yaml's T_BS when there is one). Pose CSVs whose header names the same columns another
way (``timestamp, px, py, pz, qw, qx, qy, qz``; ``t, x, y, z, qx, qy, qz, qw``; ``tx``, ``position_x``,
``orientation_w`` ...) are read by those names (:func:`pose_column_names`). The rig's ``mocap.position_unit``
and ``mocap.quaternion_order`` override what the header says (:func:`read_euroc_pose_csv`).

Motive CSV export (OptiTrack): seven header rows (take metadata; blank; Type; Name; ID; Rotation/Position;
``Frame,Time (Seconds),X,Y,Z,W,X,Y,Z``), rotation quaternion first, time in seconds from the take start,
world Y up. With ``up_axis: y`` (Motive's default) poses are converted to the z-up world W by the
rotation of +90 degrees about x: ``(x, y, z)_W = (x_m, -z_m, y_m)``, ``q_W_M = q_x(+90) * q_motive``.
``t_ns`` is the time from the take start in ns (Motive's wall-clock start time has no time zone):
use ``clock: per-agent`` or shift it yourself. Frames where the rigid body was not tracked (empty cells)
are left out and counted.

CSV parsing uses ``pyarrow.csv`` (C++; IMU logs are cut into blocks of lines parsed by two threads).
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import yaml

from vifuse_cli.errors import MissingStreamError, RecordingError
from vifuse_cli.io.images import jpeg_size, png_size, sniff_format
from vifuse_cli.io.rig import load_yaml_text

CSV_BLOCK = 8 << 20  # bytes per streamed CSV block

IMU_COLUMNS = ["timestamp", "w_RS_S_x", "w_RS_S_y", "w_RS_S_z", "a_RS_S_x", "a_RS_S_y", "a_RS_S_z"]
POSE_COLUMNS = ["timestamp", "p_RS_R_x", "p_RS_R_y", "p_RS_R_z", "q_RS_w", "q_RS_x", "q_RS_y", "q_RS_z"]
IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
GROUNDTRUTH_HEADER = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
    "q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
    "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
    "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)
VICON_HEADER = (
    "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"
)
CAM_HEADER = "#timestamp [ns],filename"

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}


@dataclass
class ImuBlock:
    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray


@dataclass
class PoseBlock:
    t_ns: np.ndarray
    position: np.ndarray
    quat_xyzw: np.ndarray
    left_out: dict[str, int]


@dataclass
class ImageFile:
    t_ns: int
    path: Path


# ----------------------------------------------------------------------------------------- headers


def _header_names(line: str) -> list[str]:
    """``#timestamp [ns], w_RS_S_x [rad s^-1]`` -> ``['timestamp', 'w_RS_S_x']``."""
    names = []
    for cell in line.strip().lstrip("\ufeff").split(","):
        cell = cell.strip().lstrip("#").strip()
        names.append(cell.split(" [")[0].split("[")[0].strip())
    return names


def _first_line(path: Path) -> str:
    try:
        with path.open("r", encoding="utf-8", errors="replace", newline="") as fh:
            return fh.readline()
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror or exc})") from exc


def _check_header(path: Path, expected: list[str], example: str) -> list[str]:
    line = _first_line(path)
    names = _header_names(line)
    if names[: len(expected)] != expected:
        raise RecordingError(f"{path}: line 1: expected the EuRoC header {example!r}, got {line.strip()!r}")
    return names


_TIME_NAMES = ("header_stamp", "timestamp", "t_ns", "time_ns", "timestamp_ns", "stamp", "time", "t")
_GYRO_PREFIXES = ("w_rs_s_", "angular_velocity_", "gyro_", "gyr_", "gyroscope_", "omega_", "g", "w")
_ACCEL_PREFIXES = ("a_rs_s_", "linear_acceleration_", "accel_", "acc_", "accelerometer_", "a")


def _plain_name(cell: str) -> str:
    """A header cell reduced for matching: ``%time`` -> ``time``, ``field.angular_velocity.x`` ->
    ``angular_velocity_x``, ``Gyro X (rad/s)`` -> ``gyro_x``."""
    cell = re.sub(r"\[.*?\]|\(.*?\)", "", cell.strip().lstrip("\ufeff").strip().lstrip("#%")).strip().lower()
    cell = re.sub(r"^field\.", "", cell)
    return re.sub(r"[^a-z0-9]+", "_", cell).strip("_")


def imu_column_names(line: str) -> list[str] | None:
    """Column names for an IMU CSV header that is not EuRoC's but names the same columns another common
    way (``rostopic echo -p`` / ROS 2 CSV exports: ``field.header.stamp``, ``field.angular_velocity.x``...;
    ``t, gx, gy, gz, ax, ay, az``; ``gyro_x``, ``acc_x``...): the header's cells with the seven matched
    ones renamed to :data:`IMU_COLUMNS`, or None. The three gyro (and the three accelerometer) columns
    must share one naming, so a header mixing names is not guessed at."""
    plain = [_plain_name(c) for c in line.rstrip("\r\n").split(",")]
    return _matched_columns(plain, IMU_COLUMNS, [(_GYRO_PREFIXES, IMU_COLUMNS[1:4], "xyz"),
                                                 (_ACCEL_PREFIXES, IMU_COLUMNS[4:7], "xyz")])


def _matched_columns(plain: list[str], columns: Sequence[str],
                     groups: Sequence[tuple[Sequence[str], Sequence[str], str]]) -> list[str] | None:
    """``plain`` header cells with the time cell renamed to ``columns[0]`` and, per group ``(prefixes,
    group_columns, axes)``, the first prefix naming every axis exactly once renamed to ``group_columns``;
    None unless every one of ``columns`` is matched to its own cell."""
    found: dict[str, int] = {}
    for name in _TIME_NAMES:
        if plain.count(name) == 1:
            found[columns[0]] = plain.index(name)
            break
    for prefixes, group_columns, axes in groups:
        for pre in prefixes:
            if all(plain.count(pre + axis) == 1 for axis in axes):
                for col, axis in zip(group_columns, axes, strict=True):
                    found[col] = plain.index(pre + axis)
                break
    if len(found) != len(columns) or len(set(found.values())) != len(columns):
        return None
    names = [f"_column_{i}" for i in range(len(plain))]
    for col, i in found.items():
        names[i] = col
    return names


def _stream_csv(path: Path, names: list[str], types: dict[str, pa.DataType]) -> Iterator[pa.RecordBatch]:
    read = pacsv.ReadOptions(skip_rows=1, column_names=names, block_size=CSV_BLOCK)
    convert = pacsv.ConvertOptions(column_types=types, include_columns=list(types), strings_can_be_null=False)
    try:
        reader = pacsv.open_csv(path, read_options=read, convert_options=convert)
        yield from reader
    except pa.ArrowInvalid as exc:
        raise RecordingError(csv_error_message(path, names, str(exc))) from exc
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc})") from exc


def _parallel_csv(
    path: Path,
    names: list[str],
    types: dict[str, pa.DataType],
    convert: Callable[[pa.Table], Any],
    block_bytes: int = CSV_BLOCK,
    workers: int = 2,
) -> Iterator[Any]:
    """``convert(table)`` for consecutive blocks of whole lines of a one-header-line CSV, in file order.

    The file is cut at line ends into ``block_bytes`` blocks, each parsed by ``pyarrow.csv.read_csv``
    (C++, GIL released) in a pool of ``workers`` threads: the cores parse in parallel while memory
    stays bounded by the blocks in flight (``2 * workers``). Same values as one ``open_csv`` pass
    (the format has no quoted line breaks).
    """
    from concurrent.futures import ThreadPoolExecutor

    read = pacsv.ReadOptions(column_names=names, use_threads=False, block_size=block_bytes + (1 << 16))
    conv = pacsv.ConvertOptions(column_types=types, include_columns=list(types), strings_can_be_null=False)

    def parse(block: memoryview) -> Any:
        return convert(pacsv.read_csv(pa.py_buffer(block), read_options=read, convert_options=conv))

    pool = ThreadPoolExecutor(workers, thread_name_prefix="vifuse-csv")
    inflight: list[Any] = []
    try:
        with path.open("rb") as fh:
            pos = len(fh.readline())  # the header, checked by the caller
            while True:
                data = fh.read(block_bytes)
                if not data:  # end of file: the rest, in order
                    while inflight:
                        yield inflight.pop(0).result()
                    break
                cut = data.rfind(b"\n") + 1 if len(data) == block_bytes else len(data)
                if cut == 0:  # one line longer than a block: read a longer block
                    block_bytes *= 2
                    fh.seek(pos)
                    continue
                inflight.append(pool.submit(parse, memoryview(data)[:cut]))
                pos += cut
                if cut < len(data):
                    fh.seek(pos)  # the partial last line starts the next block
                while len(inflight) > 2 * workers:
                    yield inflight.pop(0).result()
    except pa.ArrowInvalid as exc:
        raise RecordingError(csv_error_message(path, names, str(exc))) from exc
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc})") from exc
    finally:
        for f in inflight:
            f.cancel()
        pool.shutdown(wait=True)


def csv_error_message(path: Path, names: list[str], arrow_msg: str) -> str:
    """pyarrow's CSV error with the line number and the column name (pyarrow gives neither for bad cells)."""
    first = arrow_msg.split("\n")[0]
    m = re.search(r"column #(\d+).*invalid value '(.*)'", first)
    if not m:
        return f"{path}: {first}"
    col, value = int(m.group(1)), m.group(2)
    name = names[col] if col < len(names) else f"#{col + 1}"
    what = "is not a number"
    if col == 0 and re.fullmatch(r"\s*[+-]?(\d+\.\d*|\.\d+|\d+(\.\d*)?[eE][+-]?\d+)\s*", value):
        what = ("is not an integer: time stamps are integer nanoseconds (EuRoC '#timestamp [ns]'); "
                "a log in seconds must be converted")
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            cells = line.rstrip("\r\n").split(",")
            if lineno > 1 and col < len(cells) and cells[col].strip() == value.strip():
                return f"{path}: line {lineno}: column {name}: {value!r} {what}"
    return f"{path}: column {name}: {value!r} {what}"


# ----------------------------------------------------------------------------------------- IMU


def read_imu_csv(path: Path) -> Iterator[ImuBlock]:
    """A CSV IMU log in the EuRoC ``imu0/data.csv`` layout, streamed in blocks."""
    path = Path(path)
    if not path.is_file():
        raise MissingStreamError(f"{path}: IMU CSV not found")
    try:
        names = _check_header(path, IMU_COLUMNS, IMU_HEADER)
    except RecordingError:
        other = imu_column_names(_first_line(path))
        if other is None:
            raise
        names = other
    types = {IMU_COLUMNS[0]: pa.int64(), **{c: pa.float64() for c in IMU_COLUMNS[1:]}}

    def block(table: pa.Table) -> ImuBlock | None:
        if any(table.column(c).null_count for c in IMU_COLUMNS):
            return None
        cols = [table.column(c).to_numpy() for c in IMU_COLUMNS]
        return ImuBlock(cols[0], np.column_stack(cols[1:4]), np.column_stack(cols[4:7]))

    for blk in _parallel_csv(path, names, types, block):
        if blk is None:
            raise RecordingError(f"{path}: empty cells in the IMU log")
        yield blk


# ----------------------------------------------------------------------------------------- poses


_POSITION_PREFIXES = ("p_rs_r_", "position_", "pos_", "p_", "p", "t", "translation_", "")
_QUATERNION_PREFIXES = ("q_rs_", "orientation_", "quaternion_", "rotation_", "rot_", "quat_", "q_", "q")
POSITION_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}


def pose_column_names(line: str) -> list[str] | None:
    """Column names for a pose CSV header that names the EuRoC columns another common way (``timestamp, px,
    py, pz, qw, qx, qy, qz``; ``t, x, y, z, qx, qy, qz, qw``; ``tx``, ``position_x``, ``orientation_w``;
    ``rostopic echo -p`` fields): the header's cells with the eight matched ones renamed to
    :data:`POSE_COLUMNS`, or None. The three position (and the four quaternion) columns must share one naming."""
    plain = [_plain_name(c) for c in line.rstrip("\r\n").split(",")]
    plain = [re.sub(r"^(pose_)+", "", c) for c in plain]  # field.pose.position.x -> position_x
    return _matched_columns(plain, POSE_COLUMNS, [(_POSITION_PREFIXES, POSE_COLUMNS[1:4], "xyz"),
                                                  (_QUATERNION_PREFIXES, POSE_COLUMNS[4:8], "wxyz")])


def pose_csv_names(path: Path) -> list[str]:
    """The column names of a pose CSV as :func:`read_euroc_pose_csv` reads them (:data:`POSE_COLUMNS` for the
    eight it uses), or a RecordingError naming the header."""
    try:
        return _check_header(path, POSE_COLUMNS, VICON_HEADER)
    except RecordingError:
        other = pose_column_names(_first_line(path))
        if other is None:
            raise RecordingError(
                f"{path}: line 1: expected a pose CSV header: EuRoC's {VICON_HEADER!r}, or a time column "
                "and the columns x, y, z and qw, qx, qy, qz named another consistent way (px ... qw ...), "
                f"got {_first_line(path).strip()!r}") from None
        return other


def pose_csv_quaternion_order(path: Path) -> str:
    """The quaternion axes in the order the header of a pose CSV names them (``wxyz`` for EuRoC)."""
    names = pose_csv_names(path)
    return "".join(c[-1] for c in sorted(POSE_COLUMNS[4:8], key=names.index))


def read_euroc_pose_csv(path: Path, position_unit: str | None = None,
                        quaternion_order: str | None = None) -> Iterator[PoseBlock]:
    """EuRoC ``state_groundtruth_estimate0``, ``vicon0`` or TUM-VI ``mocap0`` ``data.csv`` (quaternion w
    first), or a pose CSV naming the same columns another way (:func:`pose_column_names`).

    ``position_unit`` (``m``, ``cm``, ``mm``; default m) scales the positions to metres. ``quaternion_order``
    (``wxyz`` or ``xyzw``) is the order of the four quaternion columns as they stand in the file, whatever
    their names say (for a file whose header says w first but whose writer put x first); default: by name.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingStreamError(f"{path}: motion-capture CSV not found")
    names = pose_csv_names(path)
    scale = POSITION_UNITS[position_unit or "m"]
    quat_in_file_order = sorted(POSE_COLUMNS[4:8], key=names.index)
    if quaternion_order is not None:  # the columns' positions decide, not their names
        by_axis = dict(zip(quaternion_order, quat_in_file_order, strict=True))
        xyzw = [by_axis[axis] for axis in "xyzw"]
    else:
        xyzw = [POSE_COLUMNS[5], POSE_COLUMNS[6], POSE_COLUMNS[7], POSE_COLUMNS[4]]
    types = {POSE_COLUMNS[0]: pa.int64(), **{c: pa.float64() for c in POSE_COLUMNS[1:]}}
    for batch in _stream_csv(path, names, types):
        t = batch.column(POSE_COLUMNS[0]).to_numpy(zero_copy_only=False).astype(np.int64)
        p = np.column_stack([batch.column(c).to_numpy(zero_copy_only=False) for c in POSE_COLUMNS[1:4]])
        q = np.column_stack([batch.column(c).to_numpy(zero_copy_only=False) for c in xyzw])
        yield PoseBlock(t, p * scale if scale != 1.0 else p, q, {})


_LENGTH_SCALE = {"meters": 1.0, "centimeters": 1e-2, "millimeters": 1e-3}
_Q_X90 = np.array([np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)])  # xyzw, +90 deg about x


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b for xyzw quaternions (broadcasting over rows)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def y_up_to_z_up(position: np.ndarray, quat_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Motive Y-up world -> z-up world W: rotate by +90 deg about x."""
    p = np.column_stack([position[:, 0], -position[:, 2], position[:, 1]])
    return p, quat_multiply(_Q_X90, quat_xyzw)


@dataclass
class MotiveHeader:
    metadata: dict[str, str]
    rigid_bodies: list[str]
    rot_cols: list[int]  # X, Y, Z, W column indices of the chosen body
    pos_cols: list[int]  # X, Y, Z
    time_col: int
    header_rows: int
    n_columns: int


def parse_motive_header(path: Path, rigid_body: str | None, agent: str) -> MotiveHeader:
    path = Path(path)
    try:
        with path.open("r", encoding="utf-8-sig", errors="replace", newline="") as fh:
            rows = [row for _, row in zip(range(12), csv.reader(fh), strict=False)]
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc})") from exc
    if not rows or not rows[0] or rows[0][0].strip() != "Format Version":
        raise RecordingError(
            f"{path}: line 1: expected an OptiTrack Motive CSV export (starting 'Format Version,...')"
        )
    meta = {rows[0][i].strip(): rows[0][i + 1].strip() for i in range(0, len(rows[0]) - 1, 2)}
    frame_row = next((i for i, r in enumerate(rows) if r and r[0].strip() == "Frame"), None)
    if frame_row is None or frame_row < 3:
        raise RecordingError(f"{path}: no 'Frame,Time (Seconds),...' header row in the first 12 lines")
    rot_type = meta.get("Rotation Type", "Quaternion")
    if rot_type.lower() != "quaternion":
        raise RecordingError(f"{path}: Rotation Type is {rot_type!r}; export with Rotation Type = Quaternion")
    axes = [c.strip() for c in rows[frame_row]]
    kinds = [c.strip() for c in rows[frame_row - 1]]
    # the Type / Name rows sit above the ID row (or directly above the Rotation/Position row)
    type_row = next((i for i in range(frame_row - 1) if "Rigid Body" in [c.strip() for c in rows[i]]), None)
    if type_row is None:
        raise RecordingError(f"{path}: no 'Rigid Body' columns in the export")
    types = [c.strip() for c in rows[type_row]]
    names = [c.strip() for c in rows[type_row + 1]]
    n = len(axes)

    def cell(row: list[str], i: int) -> str:
        return row[i] if i < len(row) else ""

    bodies = sorted({cell(names, i) for i in range(n) if cell(types, i) == "Rigid Body"})
    want = rigid_body or (agent if agent in bodies else (bodies[0] if len(bodies) == 1 else None))
    if want is None or want not in bodies:
        key = "rigid_body" if rigid_body else "rigid_body (not given, and no body is named after the agent)"
        raise MissingStreamError(
            f"{path}: rigid body {want or agent!r} ({key}) not in the export; "
            f"it has {', '.join(bodies) or 'none'}"
        )
    cols = [i for i in range(n) if cell(types, i) == "Rigid Body" and cell(names, i) == want]
    rot = {cell(axes, i): i for i in cols if cell(kinds, i) == "Rotation"}
    pos = {cell(axes, i): i for i in cols if cell(kinds, i) == "Position"}
    if set(rot) < {"X", "Y", "Z", "W"} or set(pos) < {"X", "Y", "Z"}:
        raise RecordingError(f"{path}: rigid body {want!r} lacks Rotation X,Y,Z,W or Position X,Y,Z columns")
    time_col = next((i for i, a in enumerate(axes) if a.startswith("Time")), 1)
    return MotiveHeader(
        meta, bodies, [rot[a] for a in "XYZW"], [pos[a] for a in "XYZ"], time_col, frame_row + 1, n
    )


def read_motive_csv(
    path: Path, rigid_body: str | None, agent: str, up_axis: str = "y", position_unit: str | None = None,
    quaternion_order: str | None = None,
) -> Iterator[PoseBlock]:
    """Poses of one rigid body from a Motive export, converted to z-up metres (see the module docstring).
    ``position_unit`` / ``quaternion_order`` (the rig's) override the export's Length Units and its
    X, Y, Z, W column names (as :func:`read_euroc_pose_csv`)."""
    path = Path(path)
    if not path.is_file():
        raise MissingStreamError(f"{path}: Motive CSV not found")
    h = parse_motive_header(path, rigid_body, agent)
    units = h.metadata.get("Length Units", "Meters").lower()
    if position_unit is not None:
        scale = POSITION_UNITS[position_unit]
    elif units not in _LENGTH_SCALE:
        raise RecordingError(
            f"{path}: Length Units {units!r} not supported (Meters, Centimeters, Millimeters)"
        )
    else:
        scale = _LENGTH_SCALE[units]
    rot_cols = h.rot_cols
    if quaternion_order is not None:
        by_axis = dict(zip(quaternion_order, sorted(h.rot_cols), strict=True))
        rot_cols = [by_axis[axis] for axis in "xyzw"]
    names = [f"c{i}" for i in range(h.n_columns)]
    wanted = [h.time_col, *rot_cols, *h.pos_cols]
    types = {names[i]: pa.float64() for i in wanted}
    read = pacsv.ReadOptions(skip_rows=h.header_rows, column_names=names, block_size=CSV_BLOCK)
    convert = pacsv.ConvertOptions(column_types=types, include_columns=[names[i] for i in wanted])
    parse = pacsv.ParseOptions(invalid_row_handler=None)
    try:
        reader = pacsv.open_csv(path, read_options=read, convert_options=convert, parse_options=parse)
        for batch in reader:
            arrs = [batch.column(names[i]).to_numpy(zero_copy_only=False) for i in wanted]
            sec = np.asarray(arrs[0], dtype=float)
            q = np.column_stack(arrs[1:5]).astype(float)
            p = np.column_stack(arrs[5:8]).astype(float) * scale
            lost = ~np.isfinite(q).all(axis=1) | ~np.isfinite(p).all(axis=1) | ~np.isfinite(sec)
            left = {"tracking_lost": int(lost.sum())} if lost.any() else {}
            keep = ~lost
            sec, q, p = sec[keep], q[keep], p[keep]
            if up_axis == "y":
                p, q = y_up_to_z_up(p, q)
            yield PoseBlock(np.round(sec * 1e9).astype(np.int64), p, q, left)
    except pa.ArrowInvalid as exc:
        raise RecordingError(csv_error_message(path, names, str(exc))) from exc


# ----------------------------------------------------------------------------------------- images


_TS_NAME = re.compile(r"^(\d+)(?:\.(\d{1,9}))?$")


def timestamp_from_name(stem: str) -> int | None:
    """``1403636579763555584`` (ns) or ``1403636579.763555584`` (s) -> int ns; None otherwise."""
    m = _TS_NAME.match(stem)
    if not m:
        return None
    whole, frac = m.groups()
    if frac is None:
        return int(whole)
    return int(whole) * 1_000_000_000 + int(frac.ljust(9, "0"))


def list_image_folder(folder: Path) -> tuple[list[ImageFile], int]:
    """Images named by their time stamp, and how many files did not parse as a time stamp."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingStreamError(f"{folder}: image folder not found")
    out, bad = [], 0
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in _IMAGE_SUFFIXES or not p.is_file():
            continue
        t = timestamp_from_name(p.stem)
        if t is None:
            bad += 1
        else:
            out.append(ImageFile(t, p))
    return out, bad


def list_euroc_cam(cam_dir: Path) -> tuple[list[ImageFile], dict[str, int]]:
    """cam0/data.csv rows -> image files (missing files counted, not raised). Without data.csv, the
    images of ``cam0/data/`` named by their time stamp (as other ASL writers leave them)."""
    csv_path = cam_dir / "data.csv"
    if not csv_path.is_file():
        if (cam_dir / "data").is_dir():
            images, bad = list_image_folder(cam_dir / "data")
            if images:
                return images, ({"not_timestamp_named": bad} if bad else {})
        raise MissingStreamError(f"{csv_path}: camera CSV not found (nor time-stamp-named images in data/)")
    names = _check_header(csv_path, ["timestamp", "filename"], CAM_HEADER)
    tbl = pacsv.read_csv(
        csv_path,
        read_options=pacsv.ReadOptions(skip_rows=1, column_names=names[:2]),
        convert_options=pacsv.ConvertOptions(column_types={names[0]: pa.int64(), names[1]: pa.string()}),
    )
    out, missing = [], 0
    for t, name in zip(tbl.column(0).to_pylist(), tbl.column(1).to_pylist(), strict=True):
        p = cam_dir / "data" / str(name).strip()
        if p.is_file():
            out.append(ImageFile(int(t), p))
        else:
            missing += 1
    return out, ({"missing_image_file": missing} if missing else {})


def read_image_file(img: ImageFile) -> tuple[str, int, int, bytes] | str:
    """(encoding, width, height, bytes) of one image file, or why it is undecodable."""
    try:
        data = img.path.read_bytes()
    except OSError as exc:
        return f"cannot read {img.path}: {exc.strerror or exc}"
    kind = sniff_format(data)
    if kind is None:
        return f"{img.path.name}: not a PNG or JPEG file"
    size = png_size(data) if kind == "png" else jpeg_size(data)
    if size is None:
        return f"{img.path.name}: unreadable {kind} header"
    return kind, size[0], size[1], data


# ----------------------------------------------------------------------------------------- mav0


@dataclass
class AslFolder:
    """Paths and calibration of one EuRoC ``mav0`` folder."""

    root: Path
    imu_csv: Path
    cam_dir: Path | None
    mocap_csv: Path | None
    mocap_kind: str | None  # 'groundtruth' | 'vicon' | 'mocap0' (TUM-VI)
    T_B_imu: np.ndarray
    T_B_cam: np.ndarray | None
    T_B_vicon: np.ndarray | None
    cam_sensor: dict[str, Any] | None
    imu_sensor: dict[str, Any] | None


def _sensor_yaml(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        doc = load_yaml_text(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, OSError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: invalid YAML ({exc})") from exc
    if not isinstance(doc, dict):
        raise RecordingError(f"{path}: expected a mapping (EuRoC sensor.yaml)")
    return doc


def _t_bs(doc: dict[str, Any] | None, path: Path) -> np.ndarray | None:
    if doc is None or "T_BS" not in doc:
        return None
    t = doc["T_BS"]
    data = t.get("data") if isinstance(t, dict) else t
    try:
        m = np.asarray(data, dtype=float).reshape(4, 4)
    except (TypeError, ValueError) as exc:
        raise RecordingError(
            f"{path}: key T_BS: expected 16 numbers (rows: 4, cols: 4, data: [...])"
        ) from exc
    return m


def find_mav0(source: Path) -> Path:
    source = Path(source)
    if (source / "imu0").is_dir():
        return source
    if (source / "mav0" / "imu0").is_dir():
        return source / "mav0"
    raise MissingStreamError(f"{source}: not an EuRoC/ASL folder (no imu0/ or mav0/imu0/)")


MOCAP_FOLDERS = ("state_groundtruth_estimate0", "vicon0", "mocap0")  # looked for in this order


def open_asl(source: Path, camera: str = "cam0") -> AslFolder:
    """The ``mav0`` folder of ``source``; ``camera`` names its camera folder (``cam0``, ``cam1`` ...)."""
    root = find_mav0(source)
    imu_sensor = _sensor_yaml(root / "imu0" / "sensor.yaml")
    t_b_imu = _t_bs(imu_sensor, root / "imu0" / "sensor.yaml")
    cam_dir = root / camera if (root / camera).is_dir() else None
    cam_sensor = _sensor_yaml(cam_dir / "sensor.yaml") if cam_dir else None
    t_b_cam = _t_bs(cam_sensor, cam_dir / "sensor.yaml") if cam_dir else None
    mocap_csv, kind, t_b_vicon = None, None, None
    gt = root / "state_groundtruth_estimate0" / "data.csv"
    vicon = root / "vicon0" / "data.csv"
    mocap0 = root / "mocap0" / "data.csv"
    if gt.is_file():
        mocap_csv, kind = gt, "groundtruth"
    elif vicon.is_file():
        mocap_csv, kind = vicon, "vicon"
        t_b_vicon = _t_bs(_sensor_yaml(root / "vicon0" / "sensor.yaml"), root / "vicon0" / "sensor.yaml")
    elif mocap0.is_file():  # TUM-VI: the pose of the IMU (a sensor.yaml T_BS, if any, places it like vicon0's)
        mocap_csv, kind = mocap0, "mocap0"
        t_b_vicon = _t_bs(_sensor_yaml(root / "mocap0" / "sensor.yaml"), root / "mocap0" / "sensor.yaml")
    return AslFolder(
        root,
        root / "imu0" / "data.csv",
        cam_dir,
        mocap_csv,
        kind,
        np.eye(4) if t_b_imu is None else t_b_imu,
        t_b_cam,
        t_b_vicon,
        cam_sensor,
        imu_sensor,
    )


_DIST = {
    "radial-tangential": "radtan",
    "radtan": "radtan",
    "plumb_bob": "radtan",
    "equidistant": "equidistant",
    "fisheye": "equidistant",
    "none": "none",
}


def camchain_from_sensor_yaml(asl: AslFolder) -> dict[str, Any]:
    """A Kalibr camchain document (as cam0) from EuRoC cam0/sensor.yaml (or the camN/ folder
    :func:`open_asl` was given), with T_cam_imu = T_C_B."""
    doc, path = asl.cam_sensor, (asl.cam_dir / "sensor.yaml") if asl.cam_dir else None
    if doc is None or asl.T_B_cam is None:
        raise MissingStreamError(
            f"{path}: EuRoC camera sensor.yaml with T_BS is needed for the calibration "
            "(or give agents.<name>.camera.camchain)"
        )
    for k in ("intrinsics", "resolution"):
        if k not in doc:
            raise RecordingError(f"{path}: key {k} is missing")
    model = str(doc.get("distortion_model", "none"))
    if model not in _DIST:
        raise RecordingError(
            f"{path}: key distortion_model: {model!r} not supported (radial-tangential, equidistant)"
        )
    t_c_b = np.linalg.inv(asl.T_B_cam) @ asl.T_B_imu  # B of vifuse is the IMU frame
    return {
        "cam0": {
            "camera_model": str(doc.get("camera_model", "pinhole")),
            "intrinsics": [float(x) for x in doc["intrinsics"]],
            "distortion_model": _DIST[model],
            "distortion_coeffs": [float(x) for x in doc.get("distortion_coefficients", [])],
            "resolution": [int(x) for x in doc["resolution"]],
            "T_cam_imu": t_c_b.tolist(),
            "timeshift_cam_imu": 0.0,
            "rostopic": "cam0",
        }
    }


def kalibr_imu_from_sensor_yaml(asl: AslFolder) -> dict[str, Any] | None:
    doc = asl.imu_sensor
    keys = [
        "gyroscope_noise_density",
        "gyroscope_random_walk",
        "accelerometer_noise_density",
        "accelerometer_random_walk",
    ]
    if doc is None or not all(k in doc for k in keys):
        return None
    out = {k: float(doc[k]) for k in keys}
    out["update_rate"] = float(doc.get("rate_hz", 200.0))
    return {"imu0": out}


def euroc_T_B_M(asl: AslFolder) -> np.ndarray:
    """T_B_M of the ASL mocap stream: identity (ground-truth estimate; TUM-VI mocap0 without a sensor.yaml),
    or T_B_imu^-1 T_B_vicon (vicon0, or mocap0 with a sensor.yaml T_BS)."""
    if asl.mocap_kind in ("vicon", "mocap0") and asl.T_B_vicon is not None:
        return np.linalg.inv(asl.T_B_imu) @ asl.T_B_vicon
    if asl.mocap_kind == "groundtruth":
        return np.eye(4)
    return np.eye(4)


def format_csv_line(values: list[Any]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(values)
    return buf.getvalue()
