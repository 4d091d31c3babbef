"""Checks JSON messages against the official Foxglove schema definitions, as Foxglove publishes them
in the `foxglove-schemas-protobuf` package (generated from the same source as its JSON schemas).

The JSON encoding Foxglove reads differs from protobuf's own JSON mapping in one place: times and
durations are objects {sec, nsec} (the JSON schemas' `time` / `duration`), not RFC 3339 strings.
Everything else is checked field by field: no unknown field, the right JSON type for every scalar,
enums by number or name, repeated fields as arrays, nested messages recursively.
"""

from __future__ import annotations

import importlib
import math

from google.protobuf.descriptor import FieldDescriptor as FD

_INTS = {FD.TYPE_INT32, FD.TYPE_INT64, FD.TYPE_SINT32, FD.TYPE_SINT64, FD.TYPE_SFIXED32, FD.TYPE_SFIXED64}
_UINTS = {FD.TYPE_UINT32, FD.TYPE_UINT64, FD.TYPE_FIXED32, FD.TYPE_FIXED64}
_FLOATS = {FD.TYPE_DOUBLE, FD.TYPE_FLOAT}


def descriptor(schema_name: str):
    """`foxglove.SceneUpdate` -> the official message descriptor."""
    short = schema_name.split(".", 1)[1]
    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2"), short).DESCRIPTOR


def _repeated(f) -> bool:
    rep = getattr(f, "is_repeated", None)
    return bool(rep) if rep is not None else f.label == FD.LABEL_REPEATED


def _value(v, f, path: str, errors: list) -> None:
    if f.type == FD.TYPE_MESSAGE:
        full = f.message_type.full_name
        if full in ("google.protobuf.Timestamp", "google.protobuf.Duration"):
            if not isinstance(v, dict) or set(v) - {"sec", "nsec"}:
                errors.append(f"{path}: a time must be an object {{sec, nsec}}, got {v!r}")
                return
            for k in ("sec", "nsec"):
                x = v.get(k, 0)
                if not isinstance(x, int) or isinstance(x, bool):
                    errors.append(f"{path}.{k}: not an integer")
            if not 0 <= v.get("nsec", 0) < 1_000_000_000:
                errors.append(f"{path}.nsec out of range")
            if full.endswith("Timestamp") and v.get("sec", 0) < 0:
                errors.append(f"{path}.sec negative")
            return
        if not isinstance(v, dict):
            errors.append(f"{path}: expected an object for {full}")
            return
        check(v, f.message_type, path, errors)
    elif f.type == FD.TYPE_ENUM:
        names = {e.name for e in f.enum_type.values}
        numbers = {e.number for e in f.enum_type.values}
        if not ((isinstance(v, int) and not isinstance(v, bool) and v in numbers) or (isinstance(v, str) and v in names)):
            errors.append(f"{path}: {v!r} is not a {f.enum_type.full_name}")
    elif f.type in _FLOATS:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            errors.append(f"{path}: {v!r} is not a finite number")
    elif f.type in _INTS or f.type in _UINTS:
        if isinstance(v, bool) or not isinstance(v, int) or (f.type in _UINTS and v < 0):
            errors.append(f"{path}: {v!r} is not an {'unsigned ' if f.type in _UINTS else ''}integer")
    elif f.type == FD.TYPE_BOOL:
        if not isinstance(v, bool):
            errors.append(f"{path}: {v!r} is not a boolean")
    elif f.type in (FD.TYPE_STRING, FD.TYPE_BYTES):
        if not isinstance(v, str):
            errors.append(f"{path}: {v!r} is not a string")
    else:  # pragma: no cover - a type the schemas do not use
        errors.append(f"{path}: unhandled field type {f.type}")


def check(msg: dict, desc, path: str = "$", errors: list | None = None) -> list:
    errors = [] if errors is None else errors
    fields = {f.name: f for f in desc.fields}
    for k, v in msg.items():
        f = fields.get(k)
        if f is None:
            errors.append(f"{path}.{k}: no such field in {desc.full_name}")
            continue
        if _repeated(f):
            if not isinstance(v, list):
                errors.append(f"{path}.{k}: repeated field must be an array")
                continue
            for i, x in enumerate(v):
                _value(x, f, f"{path}.{k}[{i}]", errors)
        else:
            _value(v, f, f"{path}.{k}", errors)
    return errors


def schema_matches(schema: dict, desc, root: dict | None = None, path: str = "$") -> list:
    """Our channel schema (JSON Schema) names exactly the official fields, recursively."""
    root = root or schema
    if "$ref" in schema:
        schema = root["$defs"][schema["$ref"].split("/")[-1]]
    props = schema.get("properties", {})
    fields = {f.name: f for f in desc.fields}
    errors = []
    if set(props) != set(fields):
        errors.append(f"{path} ({desc.full_name}): ours {sorted(set(props) - set(fields))} extra, "
                      f"{sorted(set(fields) - set(props))} missing")
    for name in set(props) & set(fields):
        f, p = fields[name], props[name]
        if f.type == FD.TYPE_MESSAGE and not f.message_type.full_name.startswith("google.protobuf."):
            sub = p.get("items", p) if _repeated(f) else p
            errors += schema_matches(sub, f.message_type, root, f"{path}.{name}")
    return errors
