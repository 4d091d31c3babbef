"""Strict JSON for every file the toolchain reads (manifests, checkpoints, reports, gates, drive-log
messages): what `json.loads` accepts but no file of ours can hold is bad input, not a crash later.

Refused, each with one line naming the file (`InputError`):
- `NaN`, `Infinity`, `-Infinity`, and numbers that overflow a float (`1e400` parses as infinity);
- integers outside int64 (a 401-digit id crashes numpy, torch and float conversion downstream);
- a key that appears twice in one object (json keeps the last one silently);
- nesting deeper than `max_depth` (json's recursion limit raises `RecursionError`);
- bytes that are not UTF-8, and anything that is not JSON.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from toolchain.errors import InputError

MAX_DEPTH = 64
INT64 = (-(1 << 63), (1 << 63) - 1)


class _Refused(ValueError):
    pass


def _pairs(pairs):
    out = dict(pairs)
    if len(out) != len(pairs):
        seen = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise _Refused(f"key {dup!r} appears twice in one object")
    return out


def _constant(name):
    raise _Refused(f"{name} is not a finite number")


def _float(text):
    v = float(text)
    if not math.isfinite(v):
        raise _Refused(f"{text} is not a finite number")
    return v


def _int(text):
    if len(text) > 20:
        raise _Refused(f"integer {text[:24]}... is out of the int64 range")
    v = int(text)
    if not INT64[0] <= v <= INT64[1]:
        raise _Refused(f"integer {text} is out of the int64 range")
    return v


# the parser hooks, for callers with a fast path of their own (the drive-log reader)
HOOKS = {"object_pairs_hook": _pairs, "parse_constant": _constant, "parse_float": _float, "parse_int": _int}


def _too_deep(obj: Any, max_depth: int) -> bool:
    """Container depth of a parsed value, walked iteratively."""
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, (dict, list)):
            if d > max_depth:
                return True
            stack.extend((v, d + 1) for v in (o.values() if isinstance(o, dict) else o))
    return False


def loads(data: str | bytes, where: str | Path | None, what: str = "JSON", max_depth: int = MAX_DEPTH) -> Any:
    """Parse strictly; `where` names the file (or file and field) in the error line."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            data = bytes(data).decode("utf-8")
        except UnicodeDecodeError as e:
            raise InputError(where, f"is not valid {what} (not UTF-8: {e.reason} at byte {e.start})") from None
    try:
        obj = json.loads(data, **HOOKS)
    except _Refused as e:
        raise InputError(where, f"is not valid {what} ({e})") from None
    except RecursionError:
        raise InputError(where, f"is not valid {what} (nested too deeply)") from None
    except (json.JSONDecodeError, ValueError) as e:
        raise InputError(where, f"is not valid {what} ({e})") from None
    if data.count("[") + data.count("{") > max_depth and _too_deep(obj, max_depth):
        raise InputError(where, f"is not valid {what} (nested deeper than {max_depth} levels)")
    return obj


def load_file(path: str | Path, what: str = "JSON", max_depth: int = MAX_DEPTH) -> Any:
    """Read and parse a file strictly; a missing or unreadable file is bad input too."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, f"is a directory, not a {what} file") from None
    except OSError as e:
        raise InputError(path, f"cannot be read ({e.strerror})") from None
    return loads(raw, path, what, max_depth)
