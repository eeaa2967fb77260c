"""Arrow schemas of the intermediates, declared in ``schemas/NAME.vN.json`` and checked on write and
read, so a stage can never hand the next one a table of another shape."""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from inaf_batch.errors import SchemaError

SCHEMAS_DIR = Path(__file__).resolve().parents[1] / "schemas"  # package data; ./schemas links here

_SCALARS: dict[str, pa.DataType] = {
    "bool": pa.bool_(),
    "int8": pa.int8(),
    "int16": pa.int16(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float16": pa.float16(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "string": pa.string(),
}
_LIST = re.compile(r"^list<(\w+)>$")
_FIXED = re.compile(r"^fixed_size_list<(\w+),\s*(\d+)>$")


@dataclass(frozen=True)
class TableSchema:
    name: str
    version: int
    arrow: pa.Schema

    @property
    def tag(self) -> str:
        return f"{self.name}.v{self.version}"


def parse_type(text: str) -> pa.DataType:
    if text in _SCALARS:
        return _SCALARS[text]
    if m := _LIST.match(text):
        return pa.list_(_SCALARS[m.group(1)])
    if m := _FIXED.match(text):
        return pa.list_(_SCALARS[m.group(1)], int(m.group(2)))
    raise SchemaError(f"unknown type '{text}' in a schema file")


@functools.cache
def load_schema(name: str, version: int = 1) -> TableSchema:
    path = SCHEMAS_DIR / f"{name}.v{version}.json"
    if not path.is_file():
        raise SchemaError(f"{path}: no such schema")
    spec = json.loads(path.read_text())
    fields = [
        pa.field(f["name"], parse_type(f["type"]), nullable=bool(f.get("nullable", False)))
        for f in spec["fields"]
    ]
    meta = {b"schema": f"{name}.v{version}".encode()}
    return TableSchema(name=name, version=version, arrow=pa.schema(fields, metadata=meta))


def check(table: pa.Table | pa.RecordBatch, schema: TableSchema, where: str) -> None:
    """Raise SchemaError unless the table has exactly the schema's fields, types and nullability."""
    got = table.schema
    expected = schema.arrow
    if got.names != expected.names:
        raise SchemaError(f"{where}: columns {got.names} do not match {schema.tag} {expected.names}")
    for have, want in zip(got, expected):
        if not have.type.equals(want.type):
            raise SchemaError(f"{where}: column '{want.name}' is {have.type}, {schema.tag} says {want.type}")
        if not want.nullable and table.column(want.name).null_count:
            raise SchemaError(f"{where}: column '{want.name}' has nulls, {schema.tag} forbids them")
