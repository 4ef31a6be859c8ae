"""windows.parquet rows <-> window objects (schemas/windows.schema.json).

:func:`window_row` turns an :class:`~vifuse_cli.window.assemble.AssembledWindow` into one row;
:func:`row_to_window` rebuilds exactly the object that was assembled (same floats: rotations are
stored as the quaternions they were converted from). :func:`read_windows` streams the table
batch by batch, so memory does not grow with the number of windows.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vifuse_cli.errors import DatasetError, UsageError
from vifuse_cli.geometry import quat_to_matrix
from vifuse_cli.schemas import load_table_schema, schema_tag
from vifuse_cli.solvers.problem import CameraObservations, CoopWindow, ImuNoiseParams, Preintegrated, SingleWindow
from vifuse_cli.window.assemble import AssembledWindow

NS = 1e-9


def table_path(out_dir: Path | str, name: str) -> Path:
    """``OUT/<name>.parquet``, as :func:`vifuse_cli.io.store.table_path` (not imported from there: the store pulls in
    pyarrow.dataset and pandas, 0.5 s of CPU in every process that only reads windows, such as a solve worker)."""
    return Path(out_dir) / f"{name}.parquet"
DIAGNOSTIC_COLUMNS = (
    "status_detail", "status_value", "n_bearings_1", "n_bearings_2", "n_sync_pairs", "accel_1_mean", "accel_1_min",
    "accel_2_mean", "accel_2_min", "rel_accel_mean_lower", "rel_accel_mean_upper", "rel_accel_min",
    "bearing_spread_1_deg", "bearing_spread_2_deg", "imu_max_gap_s",
    "measured_gyro_noise_density_1", "measured_accel_noise_density_1",
    "measured_gyro_noise_density_2", "measured_accel_noise_density_2",
)
META_COLUMNS = ("gyro_bias", "accel_bias", "bias_source", "clock_offset")


def _flat(a: np.ndarray | None) -> list | None:
    return None if a is None else np.asarray(a).reshape(-1).tolist()


def _noise_cols(prefix: str, noise: ImuNoiseParams | None) -> dict[str, Any]:
    keys = ("gyro_noise_density", "gyro_random_walk", "accel_noise_density", "accel_random_walk", "rate_hz")
    return {f"{prefix}_{k}": (None if noise is None else float(getattr(noise, k))) for k in keys}


def _meta_cols(i: str, meta: dict | None) -> dict[str, Any]:
    if meta is None:
        return {f"gyro_bias_{i}": None, f"accel_bias_{i}": None, f"bias_source_{i}": None, f"clock_offset_{i}_ns": None}
    return {f"gyro_bias_{i}": list(map(float, meta["gyro_bias"])), f"accel_bias_{i}": list(map(float, meta["accel_bias"])),
            f"bias_source_{i}": meta["bias_source"], f"clock_offset_{i}_ns": int(meta["clock_offset_ns"])}


def _camera_cols(prefix: str, obs: CameraObservations | None, quats: dict[str, np.ndarray] | None,
                 t_start_ns: int, coop: bool) -> dict[str, Any]:
    if obs is None:
        names = ["t_ns", "bearings", "sigma_rad", "tag_slots", "tag_bearings", "camera_centre", "target_tags",
                 "rot_1", "vel_1", "beta_1", "rot_2", "vel_2", "beta_2", "rot_int_1", "rot_dint_1"]
        return {f"{prefix}_{n}": None for n in names}
    t_ns = t_start_ns + np.round(obs.imu.times / NS).astype(np.int64)
    tags = obs.tag_bearings
    out = {
        f"{prefix}_t_ns": t_ns.tolist(),
        f"{prefix}_bearings": _flat(obs.bearings),
        f"{prefix}_sigma_rad": _flat(obs.sigma_rad),
        f"{prefix}_tag_slots": None if tags is None else int(tags.shape[1]),
        f"{prefix}_tag_bearings": _flat(tags),
        f"{prefix}_camera_centre": _flat(obs.camera_centre),
        f"{prefix}_target_tags": _flat(obs.target_tags),
    }
    for i in ("1", "2"):
        have = quats is not None and (i == "1" or coop)
        out[f"{prefix}_rot_{i}"] = _flat(quats[f"rot_{i}"]) if have else None
        out[f"{prefix}_vel_{i}"] = _flat(quats[f"vel_{i}"]) if have else None
        out[f"{prefix}_beta_{i}"] = _flat(quats[f"beta_{i}"]) if have else None
    for k in ("rot_int_1", "rot_dint_1"):
        out[f"{prefix}_{k}"] = _flat(quats.get(k)) if quats is not None else None
    return out


def window_row(assembled: AssembledWindow, t_end_ns: int, meta_1: dict | None = None,
               meta_2: dict | None = None) -> dict[str, Any]:
    """One windows.parquet row (a dict keyed by column name).

    ``meta_i``: ``gyro_bias``, ``accel_bias`` (3,), ``bias_source`` (str) and ``clock_offset_ns`` of agent i.
    """
    w, q, d = assembled.window, assembled.quats, assembled.diagnostics
    coop = isinstance(w, CoopWindow)
    row: dict[str, Any] = {
        "window_id": int(w.window_id), "mode": "coop" if coop else "single",
        "observer": w.observer if coop else w.agent, "target": w.target if coop else None,
        "t_start_ns": int(w.t_start_ns), "t_end_ns": int(t_end_ns), "t_ref_ns": int(w.t_ref_ns),
        "gravity": float(w.gravity), "status": d["status"],
    }
    row.update({k: d.get(k) for k in DIAGNOSTIC_COLUMNS})
    if coop:
        row.update(_camera_cols("cam1", w.cam1, q.get("cam1"), w.t_start_ns, True))
        row.update(_camera_cols("cam2", w.cam2, q.get("cam2"), w.t_start_ns, True))
        row["sync_pairs"] = _flat(w.sync_pairs)
        row["feature_ids"] = row["feature_index"] = None
        row.update(_noise_cols("imu1", w.noise_1))
        row.update(_noise_cols("imu2", w.noise_2))
    else:
        obs = CameraObservations(w.imu, w.bearings, w.sigma_rad, None, w.camera_centre, np.zeros((0, 3)))
        row.update(_camera_cols("cam1", obs, q.get("cam1"), w.t_start_ns, False))
        row["cam1_target_tags"] = None
        row.update(_camera_cols("cam2", None, None, w.t_start_ns, False))
        row["sync_pairs"] = None
        row["feature_ids"] = list(w.feature_ids)
        row["feature_index"] = _flat(w.feature_index)
        row.update(_noise_cols("imu1", w.noise))
        row.update(_noise_cols("imu2", None))
    ref = q.get("ref")
    for i in ("1", "2"):
        have = ref is not None and f"rot_{i}" in ref
        row[f"ref_rot_{i}"] = _flat(ref[f"rot_{i}"]) if have else None
        row[f"ref_vel_{i}"] = _flat(ref[f"vel_{i}"]) if have else None
        row[f"ref_beta_{i}"] = _flat(ref[f"beta_{i}"]) if have else None
    for k in ("rot_int_1", "rot_dint_1"):
        row[f"ref_{k}"] = _flat(ref.get(k)) if ref is not None else None
    row.update(_meta_cols("1", meta_1))
    row.update(_meta_cols("2", meta_2 if coop else None))
    return row


def rows_to_table(rows: list[dict[str, Any]]) -> pa.Table:
    """A batch of rows as a table with the windows schema."""
    schema = load_table_schema("windows").arrow()
    return pa.Table.from_pylist(rows, schema=schema)


# ----------------------------------------------------------------------------- reading back
def _arr(v: Any, shape: tuple[int, ...], dtype: Any = float) -> np.ndarray:
    return np.asarray(v if v is not None else [], dtype=dtype).reshape(shape)


def _rot(v: Any) -> np.ndarray:
    return quat_to_matrix(_arr(v, (-1, 4))).reshape(-1, 3, 3)


def _preint_from(row: dict, prefix: str, times: np.ndarray, coop: bool) -> Preintegrated:
    if row.get(f"{prefix}_rot_1") is None:
        return Preintegrated(times, np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    parts = [_rot(row[f"{prefix}_rot_1"]), _arr(row[f"{prefix}_vel_1"], (-1, 3)), _arr(row[f"{prefix}_beta_1"], (-1, 3))]
    if coop and row.get(f"{prefix}_rot_2") is not None:
        parts += [_rot(row[f"{prefix}_rot_2"]), _arr(row[f"{prefix}_vel_2"], (-1, 3)),
                  _arr(row[f"{prefix}_beta_2"], (-1, 3))]
    elif row.get(f"{prefix}_rot_int_1") is not None:
        parts += [None, None, None, _arr(row[f"{prefix}_rot_int_1"], (-1, 3, 3)),
                  _arr(row[f"{prefix}_rot_dint_1"], (-1, 3, 3))]
    return Preintegrated(times, *parts)


def _camera_from(row: dict, prefix: str, t_start: int) -> CameraObservations | None:
    if row.get(f"{prefix}_t_ns") is None:
        return None
    t_ns = _arr(row[f"{prefix}_t_ns"], (-1,), np.int64)
    times = (t_ns - np.int64(t_start)) * NS
    slots = row.get(f"{prefix}_tag_slots")
    tags = None if row.get(f"{prefix}_tag_bearings") is None else _arr(row[f"{prefix}_tag_bearings"], (len(t_ns), slots, 3))
    return CameraObservations(_preint_from(row, prefix, times, True), _arr(row[f"{prefix}_bearings"], (-1, 3)),
                              _arr(row[f"{prefix}_sigma_rad"], (-1,)), tags, _arr(row[f"{prefix}_camera_centre"], (3,)),
                              _arr(row[f"{prefix}_target_tags"], (-1, 3)))


def _noise_from(row: dict, prefix: str) -> ImuNoiseParams:
    keys = ("gyro_noise_density", "gyro_random_walk", "accel_noise_density", "accel_random_walk", "rate_hz")
    return ImuNoiseParams(**{k: float(row[f"{prefix}_{k}"]) for k in keys})


def _diagnostics_from(row: dict) -> dict:
    d = {k: row.get(k) for k in DIAGNOSTIC_COLUMNS}
    for i in ("1", "2"):
        for k in ("gyro_bias", "accel_bias", "bias_source"):
            d[f"{k}_{i}"] = row.get(f"{k}_{i}")
        d[f"clock_offset_{i}_ns"] = row.get(f"clock_offset_{i}_ns")
    d["status"] = row["status"]
    d["t_end_ns"] = row["t_end_ns"]
    return d


def row_to_window(row: dict) -> CoopWindow | SingleWindow:
    """The window object a windows.parquet row describes (inverse of :func:`window_row`)."""
    t0 = int(row["t_start_ns"])
    diag = _diagnostics_from(row)
    if row["mode"] == "coop":
        cam1 = _camera_from(row, "cam1", t0)
        assert cam1 is not None
        ref = _preint_from(row, "ref", np.array([(row["t_ref_ns"] - t0) * NS]), True)
        return CoopWindow(int(row["window_id"]), row["observer"], row["target"], t0, int(row["t_ref_ns"]),
                          float(row["gravity"]), cam1, _camera_from(row, "cam2", t0),
                          _arr(row["sync_pairs"], (-1, 2), np.int64), ref, _noise_from(row, "imu1"),
                          _noise_from(row, "imu2"), row["status"], diag)
    t_ns = _arr(row["cam1_t_ns"], (-1,), np.int64)
    times = (t_ns - np.int64(t0)) * NS
    ref = _preint_from(row, "ref", np.array([(row["t_ref_ns"] - t0) * NS]), False)
    return SingleWindow(int(row["window_id"]), row["observer"], t0, int(row["t_ref_ns"]), float(row["gravity"]),
                        tuple(row["feature_ids"] or ()), _arr(row["feature_index"], (-1,), np.int64),
                        _arr(row["cam1_bearings"], (-1, 3)), _arr(row["cam1_sigma_rad"], (-1,)),
                        _preint_from(row, "cam1", times, False), ref, _arr(row["cam1_camera_centre"], (3,)),
                        _noise_from(row, "imu1"), row["status"], diag)


def open_windows_table(dataset: Path | str) -> pq.ParquetFile:
    """``dataset/windows.parquet``, checked to be a windows table of this version."""
    path = table_path(dataset, "windows")
    if not path.exists():
        raise DatasetError(f"{path}: table 'windows' not found (run `vifuse window {dataset}` first)")
    try:
        pf = pq.ParquetFile(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DatasetError(f"{path}: cannot read table 'windows': {exc}") from exc
    tag = schema_tag(pf.schema_arrow)
    expected = f"windows/{load_table_schema('windows').version}"
    if tag != expected:
        raise DatasetError(f"{path}: written as {tag or 'an unknown table'}, expected {expected} (re-run vifuse window)")
    return pf


def _windows_of(batch: pa.RecordBatch | pa.Table, mode: str, only_ok: bool) -> Iterator[CoopWindow | SingleWindow]:
    for row in batch.to_pylist():
        if row["mode"] != mode or (only_ok and row["status"] != "ok"):
            continue
        yield row_to_window(row)


def read_windows(dataset: Path | str, mode: str, only_ok: bool = True,
                 batch_rows: int = 64) -> Iterator[CoopWindow | SingleWindow]:
    """Stream the windows of ``mode`` (coop | single) from ``dataset/windows.parquet``.

    Reads ``batch_rows`` rows at a time (memory flat in the number of windows). ``only_ok=False``
    also yields failing windows (``window.status`` says why; ``window.diagnostics`` has the numbers;
    windows without IMU coverage have empty preintegrated arrays).
    """
    if mode not in ("coop", "single"):
        raise UsageError(f"mode {mode!r}: expected coop or single")
    pf = open_windows_table(dataset)
    for batch in pf.iter_batches(batch_size=batch_rows):
        yield from _windows_of(batch, mode, only_ok)


def read_windows_row_group(dataset: Path | str, index: int, mode: str, only_ok: bool = True,
                           rows: tuple[int, int] | None = None) -> list[CoopWindow | SingleWindow]:
    """The windows of ``mode`` in row group ``index`` (only its rows ``start:stop`` when ``rows`` is given):
    the unit of work a solve task reads by path."""
    table = open_windows_table(dataset).read_row_group(index)
    if rows is not None:
        table = table.slice(rows[0], max(0, rows[1] - rows[0]))
    return list(_windows_of(table, mode, only_ok))


#: Windows per Parquet row group of windows.parquet: a row group is one solve task (a few seconds of work), so a
#: pool or a cluster gets several per flight and each task reads only its own rows.
WINDOWS_PER_ROW_GROUP = 4


def window_row_ranges(dataset: Path | str, mode: str, chunk: int) -> list[tuple[int, int, int]]:
    """``(row group, start, stop)`` ranges of at most ``chunk`` rows covering the rows of ``mode`` (reads only
    the ``mode`` column): solve tasks, small enough that a pool or cluster has several per flight."""
    pf = open_windows_table(dataset)
    out: list[tuple[int, int, int]] = []
    for index in range(pf.num_row_groups):
        modes = pf.read_row_group(index, columns=["mode"]).column("mode").to_pylist()
        mine = [k for k, m in enumerate(modes) if m == mode]
        if not mine:
            continue
        lo, hi = mine[0], mine[-1] + 1
        out.extend((index, a, min(a + chunk, hi)) for a in range(lo, hi, chunk))
    return out


def read_window_summary(dataset: Path | str) -> pa.Table:
    """The scalar columns of windows.parquet (ids, times, status, diagnostics): for reports."""
    path = table_path(dataset, "windows")
    if not path.exists():
        raise DatasetError(f"{path}: table 'windows' not found (run `vifuse window {dataset}` first)")
    schema = load_table_schema("windows")
    scalar = [c.name for c in schema.columns if not c.type.startswith("list")]
    return pq.read_table(path, columns=scalar)
