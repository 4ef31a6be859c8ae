"""The Parquet dataset store: every stage's tables, written atomically, schema-tagged.

A dataset is a folder ``OUT/``. A table ``name`` lives in ``OUT/name.parquet``: a single file, or,
for tables whose schema has ``partition_by``, a hive-style folder (``agent=alpha/part-0.parquet``),
both readable with ``pandas.read_parquet(OUT / "name.parquet")``. Writes go to a hidden temporary
sibling that is renamed into place only once complete, so a crash never leaves half a table and
never touches the previous good one.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from vifuse_cli.errors import DatasetError, OutputError
from vifuse_cli.schemas import TableSchema, load_table_schema

COMPRESSION = "zstd"
ROW_GROUP_ROWS = 65536


def table_path(out_dir: Path | str, name: str) -> Path:
    return Path(out_dir) / f"{name}.parquet"


def _tmp_sibling(path: Path) -> Path:
    return path.with_name(f".tmp-{path.name}-{uuid.uuid4().hex[:8]}")


def _os_error(path: Path, exc: OSError) -> OutputError:
    reason = {errno.ENOSPC: "no space left on device", errno.EACCES: "permission denied",
              errno.EROFS: "read-only file system", errno.EDQUOT: "disk quota exceeded"}.get(
        exc.errno or 0, exc.strerror or str(exc))
    return OutputError(f"cannot write {path}: {reason}")


def replace_path(tmp: Path, target: Path) -> None:
    """Move ``tmp`` (file or folder) onto ``target``; the old target is removed only afterwards."""
    if target.is_dir() and not target.is_symlink():
        old = target.with_name(f".old-{target.name}-{uuid.uuid4().hex[:8]}")
        os.replace(target, old)
        os.replace(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, target)


@contextlib.contextmanager
def atomic_path(target: Path | str) -> Iterator[Path]:
    """Yield a temporary path next to ``target``; rename it onto ``target`` if the block succeeds.

    On any exception the temporary file or folder is deleted and ``target`` is untouched.
    """
    target = Path(target)
    tmp = _tmp_sibling(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        replace_path(tmp, target)
    except OSError as exc:
        _cleanup(tmp)
        raise _os_error(target, exc) from exc
    except BaseException:
        _cleanup(tmp)
        raise


def _cleanup(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists():
        path.unlink()


def write_text_atomic(path: Path | str, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: Path | str, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


def _string_columns(schema: pa.Schema) -> list[str]:
    return [f.name for f in schema if pa.types.is_string(f.type) or pa.types.is_large_string(f.type)
            or pa.types.is_dictionary(f.type)]


def _sorted(table: pa.Table, schema: TableSchema) -> pa.Table:
    keys = [k for k in schema.sort_by if k in table.column_names]
    if not keys or table.num_rows == 0:
        return table
    return table.sort_by([(k, "ascending") for k in keys])


class TableWriter:
    """Streaming writer for one table: append record batches, then :meth:`close` to commit.

    Partitioned tables get one Parquet file per partition value, written as batches arrive,
    so memory stays bounded by one batch. Batches are conformed to the schema. Rows are written
    in arrival order (callers that need sorted output sort per batch or use :func:`write_table`).
    Use as a context manager: an exception discards everything written.
    """

    def __init__(self, out_dir: Path | str, name: str, row_group_rows: int = ROW_GROUP_ROWS,
                 use_dictionary: bool | list[str] | None = None):
        self.schema = load_table_schema(name)
        self.target = table_path(out_dir, name)
        self.tmp = _tmp_sibling(self.target)
        self.row_group_rows = row_group_rows
        self._writers: dict[str, pq.ParquetWriter] = {}
        self.rows = 0
        arrow = self.schema.arrow()
        self._part = self.schema.partition_by[0] if self.schema.partition_by else None
        self._file_schema = (
            arrow.remove(arrow.get_field_index(self._part)) if self._part else arrow
        )
        # default: dictionary pages for the string columns only (agent, status, method ...). Tried on the float
        # and list columns too, they cost CPU and bytes: windows.parquet of a 60 s flight 0.13 -> 0.11 s of CPU
        # and 2.7 -> 2.3 MB, bearings.parquet 0.49 -> 0.40 MB
        self.use_dictionary = _string_columns(self._file_schema) if use_dictionary is None else use_dictionary
        try:
            Path(out_dir).mkdir(parents=True, exist_ok=True)
            if self._part:
                self.tmp.mkdir()
        except OSError as exc:
            raise _os_error(self.target, exc) from exc

    def _writer(self, key: str | None) -> pq.ParquetWriter:
        k = key or ""
        if k not in self._writers:
            if self._part:
                folder = self.tmp / f"{self._part}={key}"
                folder.mkdir(exist_ok=True)
                path = folder / "part-0.parquet"
            else:
                path = self.tmp
            self._writers[k] = pq.ParquetWriter(path, self._file_schema, compression=COMPRESSION,
                                                use_dictionary=self.use_dictionary)
        return self._writers[k]

    def write(self, table: pa.Table | pa.RecordBatch) -> None:
        if isinstance(table, pa.RecordBatch):
            table = pa.Table.from_batches([table])
        table = self.schema.conform(table)
        if table.num_rows == 0:
            return
        try:
            if self._part:
                col = table.column(self._part)
                for key in pc.unique(col).to_pylist():
                    part = table.filter(pc.equal(col, key)).drop_columns([self._part])
                    self._writer(key).write_table(part, row_group_size=self.row_group_rows)
            else:
                self._writer(None).write_table(table, row_group_size=self.row_group_rows)
        except OSError as exc:
            self.abort()
            raise _os_error(self.target, exc) from exc
        self.rows += table.num_rows

    def close(self) -> Path:
        """Finish all files and move the table into place."""
        try:
            for w in self._writers.values():
                w.close()
            if not self._writers and not self._part:  # empty table: still a valid file
                pq.write_table(self.schema.arrow().empty_table(), self.tmp, compression=COMPRESSION)
            replace_path(self.tmp, self.target)
        except OSError as exc:
            self.abort()
            raise _os_error(self.target, exc) from exc
        self._writers = {}
        return self.target

    def abort(self) -> None:
        for w in self._writers.values():
            with contextlib.suppress(Exception):
                w.close()
        self._writers = {}
        _cleanup(self.tmp)

    def __enter__(self) -> TableWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_table(table: pa.Table | Any, out_dir: Path | str, name: str,
                row_group_rows: int = ROW_GROUP_ROWS, use_dictionary: bool | list[str] | None = None) -> Path:
    """Write a whole table (pyarrow Table or pandas DataFrame) atomically, sorted by its schema.

    ``use_dictionary`` as :class:`TableWriter` (default: the string columns only).
    """
    if not isinstance(table, pa.Table):
        table = pa.Table.from_pandas(table, preserve_index=False)
    schema = load_table_schema(name)
    table = _sorted(schema.conform(table), schema)
    with TableWriter(out_dir, name, row_group_rows, use_dictionary) as writer:
        writer.write(table)
    return writer.target


def read_table(out_dir: Path | str, name: str, columns: list[str] | None = None,
               filter: Any = None) -> pa.Table:
    """Read table ``name`` from a dataset folder, conformed to its schema (partition column restored).

    ``filter`` is a pyarrow.compute expression, e.g. ``pc.field("agent") == "alpha"``.
    """
    import pyarrow.dataset as ds  # here, not at import: ~0.4 s of CPU that writers and `vifuse --help` do not need

    path = table_path(out_dir, name)
    schema = load_table_schema(name)
    if not path.exists():
        raise DatasetError(f"{path}: table {name!r} not found (run the stage that writes it first)")
    try:
        if path.is_dir():
            part = schema.partition_by[0]
            part_schema = pa.schema([pa.field(part, pa.string())])
            dataset = ds.dataset(path, format="parquet",
                                 partitioning=ds.partitioning(part_schema, flavor="hive"))
        else:
            dataset = ds.dataset(path, format="parquet")
        table = dataset.to_table(columns=columns, filter=filter)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DatasetError(f"{path}: cannot read table {name!r}: {exc}") from exc
    if columns is not None:
        return table
    return _sorted(schema.conform(table), schema)
