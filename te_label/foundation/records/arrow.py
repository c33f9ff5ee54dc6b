"""Derive Arrow schemas from the frozen record dataclasses, and convert records to rows.

Type mapping: int -> int64, float -> float64, ``Float32`` -> float32, str -> string, bool -> bool,
``tuple[float, float, float]`` -> fixed_size_list<float64>[3], ``tuple[X, ...]`` -> list<X>,
a nested dataclass -> struct, ``Optional[X]`` -> nullable X (every other field is non-null).
"""

from __future__ import annotations

import dataclasses
import functools
import types
from typing import Any, Union, get_args, get_origin, get_type_hints

import pyarrow as pa


class Float32(float):
    """Annotation marker: a float stored as float32 (e.g. sentence embeddings); values are plain floats."""


_SCALARS = {int: pa.int64(), float: pa.float64(), Float32: pa.float32(), str: pa.string(), bool: pa.bool_()}


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = get_origin(tp)
    if origin is Union or origin is types.UnionType:
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(get_args(tp)) == 2:
            return args[0], True
        raise TypeError(f"unsupported union {tp}")
    return tp, False


def arrow_type(tp: Any) -> pa.DataType:
    tp, _ = _unwrap_optional(tp)
    if tp in _SCALARS:
        return _SCALARS[tp]
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return pa.struct(schema_fields(tp))
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return pa.list_(pa.field("item", arrow_type(args[0]), nullable=False))
        if args and all(a == args[0] for a in args):
            return pa.list_(pa.field("item", arrow_type(args[0]), nullable=False), len(args))
    raise TypeError(f"no Arrow type for {tp!r}")


def schema_fields(cls: type) -> list[pa.Field]:
    hints = get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        tp, nullable = _unwrap_optional(hints[f.name])
        fields.append(pa.field(f.name, arrow_type(tp), nullable=nullable))
    return fields


def schema_of(cls: type, metadata: dict[str, str] | None = None) -> pa.Schema:
    return pa.schema(schema_fields(cls), metadata=metadata)


@functools.cache
def _field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


_PLAIN = (str, int, float, bool, type(None))


def to_row(record: Any) -> Any:
    """A record as nested plain Python values (dicts, lists) for ``pa.Table.from_pylist``."""
    if isinstance(record, _PLAIN):
        return record
    if isinstance(record, (tuple, list)):
        return [v if isinstance(v, _PLAIN) else to_row(v) for v in record]
    cls = type(record)
    if dataclasses.is_dataclass(cls):
        return {name: to_row(getattr(record, name)) for name in _field_names(cls)}
    return record


def from_row(cls: type, row: dict[str, Any]) -> Any:
    """Rebuild a record from a row (the inverse of ``to_row``)."""
    hints = get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in row and (f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING):
            continue  # a column added later, with a default: older shards read back
        kwargs[f.name] = _from_value(hints[f.name], row[f.name])
    return cls(**kwargs)


def _from_value(tp: Any, value: Any) -> Any:
    tp, _ = _unwrap_optional(tp)
    if value is None:
        return None
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return from_row(tp, value)
    if get_origin(tp) is tuple:
        args = get_args(tp)
        inner = args[0]
        return tuple(_from_value(inner, v) for v in value)
    return value


def schema_to_json(schema: pa.Schema) -> dict[str, Any]:
    """A stable, readable description of a schema (checked in under ``schemas/``)."""

    def describe(field: pa.Field) -> dict[str, Any]:
        d: dict[str, Any] = {"name": field.name, "nullable": field.nullable}
        t = field.type
        if pa.types.is_struct(t):
            d["type"] = "struct"
            d["fields"] = [describe(t.field(i)) for i in range(t.num_fields)]
        elif pa.types.is_fixed_size_list(t):
            d["type"] = f"fixed_size_list[{t.list_size}]"
            d["item"] = describe(t.value_field)
        elif pa.types.is_list(t):
            d["type"] = "list"
            d["item"] = describe(t.value_field)
        else:
            d["type"] = str(t)
        return d

    return {"fields": [describe(f) for f in schema]}


__all__ = ["Float32", "arrow_type", "schema_of", "to_row", "from_row", "schema_to_json"]
