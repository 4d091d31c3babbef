"""A compiled validator for the subset of JSON Schema (draft 2020-12) our channel schemas use.

Why not the `jsonschema` package: it is not among the runtime dependencies, and validating every
message of an hour of driving through an interpreter of the full standard is slow. The schema is
compiled once into nested closures; validation walks the value once. The tests check that this
validator and the reference `jsonschema` agree on our schemas, on valid and on broken messages.

Supported keywords: type, properties, required, additionalProperties (boolean), items, minItems,
maxItems, enum, const, oneOf, minimum, maximum, exclusiveMinimum, exclusiveMaximum, minLength,
$ref to `#/$defs/...`. Annotations (title, description, $comment, $schema, $id, default,
examples) are ignored. Any other keyword is refused when the schema is compiled, so a schema never
silently means less than it says. Numbers must be finite: NaN and infinity are not JSON.
"""

from __future__ import annotations

import math
from typing import Any, Callable

Check = Callable[[Any, str, list], None]

_ANNOTATIONS = {"title", "description", "$comment", "$schema", "$id", "default", "examples", "$defs", "definitions"}
_KEYWORDS = {
    "type", "properties", "required", "additionalProperties", "items", "minItems", "maxItems",
    "enum", "const", "oneOf", "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum",
    "minLength", "$ref",
}


class SchemaError(ValueError):
    """The schema itself uses something this validator does not implement."""


class _Stop(Exception):
    pass


def _is_type(value: Any, t: str) -> bool:
    if t == "object":
        return isinstance(value, dict)
    if t == "array":
        return isinstance(value, list)
    if t == "string":
        return isinstance(value, str)
    if t == "boolean":
        return isinstance(value, bool)
    if t == "null":
        return value is None
    if t == "integer":
        return (isinstance(value, int) and not isinstance(value, bool)) or (
            isinstance(value, float) and math.isfinite(value) and value.is_integer()
        )
    if t == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    raise SchemaError(f"unknown type {t!r}")


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


class Validator:
    """`Validator(schema).errors(value)` lists problems as `$.path: message` strings."""

    def __init__(self, schema: dict):
        self.root = schema
        self._refs: dict[str, Check] = {}
        self._check = self._compile(schema)

    # -- compilation -------------------------------------------------------------------------
    def _compile(self, s: dict) -> Check:
        if not isinstance(s, dict):
            raise SchemaError(f"schema node must be an object, got {s!r}")
        unknown = set(s) - _KEYWORDS - _ANNOTATIONS
        if unknown:
            raise SchemaError(f"unsupported schema keywords {sorted(unknown)}")
        checks: list[Check] = []

        if "$ref" in s:
            checks.append(self._compile_ref(s["$ref"]))
        if "type" in s:
            types = s["type"] if isinstance(s["type"], list) else [s["type"]]
            for t in types:
                _is_type(None, t)  # raises on unknown names

            def check_type(v, p, errs, types=types):
                if not any(_is_type(v, t) for t in types):
                    errs.append(f"{p}: expected {' or '.join(types)}, got {type(v).__name__} {_describe(v)}")
                    raise _Stop
                if isinstance(v, float) and not math.isfinite(v):
                    errs.append(f"{p}: {v} is not a finite number")
                    raise _Stop

            checks.append(check_type)
        if "enum" in s:
            allowed = list(s["enum"])

            def check_enum(v, p, errs, allowed=allowed):
                if not any(v == a and type(v) is type(a) for a in allowed):
                    errs.append(f"{p}: {_describe(v)} is not one of {allowed}")

            checks.append(check_enum)
        if "const" in s:
            const = s["const"]

            def check_const(v, p, errs, const=const):
                if not (v == const and type(v) is type(const)):
                    errs.append(f"{p}: expected {const!r}, got {_describe(v)}")

            checks.append(check_const)
        if "oneOf" in s:
            subs = [self._compile(x) for x in s["oneOf"]]

            def check_one_of(v, p, errs, subs=subs):
                n = 0
                for sub in subs:
                    e: list = []
                    try:
                        sub(v, p, e)
                    except _Stop:
                        pass
                    n += not e
                if n != 1:
                    errs.append(f"{p}: {_describe(v)} matches {n} of the allowed alternatives, not exactly one")

            checks.append(check_one_of)
        for kw, op, word in (
            ("minimum", lambda a, b: a < b, "below the minimum"),
            ("maximum", lambda a, b: a > b, "above the maximum"),
            ("exclusiveMinimum", lambda a, b: a <= b, "not above the exclusive minimum"),
            ("exclusiveMaximum", lambda a, b: a >= b, "not below the exclusive maximum"),
        ):
            if kw in s:
                bound = s[kw]

                def check_bound(v, p, errs, bound=bound, op=op, word=word):
                    if isinstance(v, (int, float)) and not isinstance(v, bool) and op(v, bound):
                        errs.append(f"{p}: {_describe(v)} is {word} {bound}")

                checks.append(check_bound)
        if "minLength" in s:
            n = s["minLength"]

            def check_min_len(v, p, errs, n=n):
                if isinstance(v, str) and len(v) < n:
                    errs.append(f"{p}: string shorter than {n}")

            checks.append(check_min_len)
        if "properties" in s or "required" in s or "additionalProperties" in s:
            props = {k: self._compile(v) for k, v in s.get("properties", {}).items()}
            required = list(s.get("required", []))
            additional = s.get("additionalProperties", True)
            if not isinstance(additional, bool):
                raise SchemaError("additionalProperties must be a boolean here")

            def check_object(v, p, errs, props=props, required=required, additional=additional):
                if not isinstance(v, dict):
                    return
                for k in required:
                    if k not in v:
                        errs.append(f"{p}: missing required property {k!r}")
                for k, item in v.items():
                    sub = props.get(k)
                    if sub is not None:
                        try:
                            sub(item, f"{p}.{k}", errs)
                        except _Stop:
                            pass
                    elif not additional:
                        errs.append(f"{p}: unexpected property {k!r}")

            checks.append(check_object)
        if "items" in s or "minItems" in s or "maxItems" in s:
            item_check = self._compile(s["items"]) if "items" in s else None
            lo, hi = s.get("minItems"), s.get("maxItems")

            def check_array(v, p, errs, item_check=item_check, lo=lo, hi=hi):
                if not isinstance(v, list):
                    return
                if lo is not None and len(v) < lo:
                    errs.append(f"{p}: {len(v)} items, fewer than the minimum {lo}")
                if hi is not None and len(v) > hi:
                    errs.append(f"{p}: {len(v)} items, more than the maximum {hi}")
                if item_check is not None:
                    for i, item in enumerate(v):
                        try:
                            item_check(item, f"{p}[{i}]", errs)
                        except _Stop:
                            pass

            checks.append(check_array)

        if len(checks) == 1:
            return checks[0]

        def check_all(v, p, errs, checks=tuple(checks)):
            for c in checks:
                c(v, p, errs)

        return check_all

    def _compile_ref(self, ref: str) -> Check:
        for prefix, key in (("#/$defs/", "$defs"), ("#/definitions/", "definitions")):
            if ref.startswith(prefix):
                name = ref[len(prefix):]
                break
        else:
            raise SchemaError(f"only local $refs are supported, got {ref!r}")

        def check_ref(v, p, errs, name=name, key=key):
            compiled = self._refs.get(ref)
            if compiled is None:
                try:
                    target = self.root[key][name]
                except KeyError:
                    raise SchemaError(f"unresolvable $ref {ref!r}") from None
                compiled = self._refs[ref] = self._compile(target)
            compiled(v, p, errs)

        return check_ref

    # -- use -------------------------------------------------------------------------------
    def errors(self, value: Any) -> list[str]:
        errs: list[str] = []
        try:
            self._check(value, "$", errs)
        except _Stop:
            pass
        return errs
