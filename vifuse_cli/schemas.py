"""Load the table and file schemas from ``schemas/`` (the single source of truth).

Table schemas are small JSON documents (``<name>.schema.json``): name, version, columns with
type, unit and description, optional ``partition_by``. This module turns them into pyarrow
schemas and checks tables against them; nothing else in the code restates column lists.
File formats (the rig, summary.json, manifest.json) are JSON Schema documents
(``<name>.jsonschema.json``) validated with :mod:`jsonschema`.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import pyarrow as pa

from vifuse_cli.errors import DatasetError

_TYPES: dict[str, pa.DataType] = {
    "string": pa.string(),
    "int64": pa.int64(),
    "int32": pa.int32(),
    "float64": pa.float64(),
    "bool": pa.bool_(),
    "binary": pa.large_binary(),
    "list<float64>": pa.list_(pa.float64()),
    "list<int64>": pa.list_(pa.int64()),
    "list<string>": pa.list_(pa.string()),
}

METADATA_KEY = b"vifuse.schema"


def schema_dir() -> Path:
    """Folder holding the schema files (source tree, or ``share/vifuse/schemas`` when installed)."""
    candidates = [
        Path(__file__).resolve().parent.parent / "schemas",
        Path(sys.prefix) / "share" / "vifuse" / "schemas",
    ]
    for c in candidates:
        if (c / "imu.schema.json").is_file():
            return c
    raise FileNotFoundError(f"vifuse schemas not found in {', '.join(map(str, candidates))}")


@dataclass(frozen=True)
class Column:
    name: str
    type: str
    unit: str | None
    nullable: bool
    description: str


@dataclass(frozen=True)
class TableSchema:
    """One table's schema as loaded from ``schemas/<name>.schema.json``."""

    name: str
    version: int
    description: str
    columns: tuple[Column, ...]
    partition_by: tuple[str, ...]
    sort_by: tuple[str, ...]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.columns]

    def arrow(self) -> pa.Schema:
        """The pyarrow schema, with ``vifuse.schema = name/version`` in its metadata."""
        fields = [pa.field(c.name, _TYPES[c.type], nullable=c.nullable) for c in self.columns]
        return pa.schema(fields, metadata={METADATA_KEY: f"{self.name}/{self.version}".encode()})

    def conform(self, table: pa.Table) -> pa.Table:
        """Select, order and cast the columns of ``table`` to this schema (missing nullable -> null).

        Raises :class:`DatasetError` naming the column when a required one is missing or a
        non-nullable one holds nulls.
        """
        schema = self.arrow()
        arrays = []
        for field in schema:
            if field.name in table.column_names:
                arr = table.column(field.name)
                if not arr.type.equals(field.type):
                    arr = arr.cast(field.type)
                if not field.nullable and arr.null_count:
                    raise DatasetError(f"table {self.name!r}: column {field.name!r} has {arr.null_count} nulls")
                arrays.append(arr)
            elif field.nullable:
                arrays.append(pa.nulls(table.num_rows, type=field.type))
            else:
                raise DatasetError(f"table {self.name!r}: required column {field.name!r} is missing")
        return pa.Table.from_arrays(arrays, schema=schema)


@cache
def load_table_schema(name: str) -> TableSchema:
    path = schema_dir() / f"{name}.schema.json"
    spec = json.loads(path.read_text())
    cols = tuple(
        Column(c["name"], c["type"], c.get("unit"), bool(c.get("nullable", False)), c.get("description", ""))
        for c in spec["columns"]
    )
    unknown = [c.type for c in cols if c.type not in _TYPES]
    if unknown:
        raise ValueError(f"{path}: unknown column types {unknown}")
    return TableSchema(
        spec["name"], int(spec["version"]), spec.get("description", ""), cols,
        tuple(spec.get("partition_by", ())), tuple(spec.get("sort_by", ())),
    )


@cache
def load_json_schema(name: str) -> dict[str, Any]:
    """A JSON Schema document, ``schemas/<name>.jsonschema.json``."""
    return json.loads((schema_dir() / f"{name}.jsonschema.json").read_text())


def schema_tag(table: pa.Table | pa.Schema) -> str | None:
    """``name/version`` stored in a table's metadata, or None."""
    schema = table.schema if isinstance(table, pa.Table) else table
    meta = schema.metadata or {}
    value = meta.get(METADATA_KEY)
    return value.decode() if value else None
