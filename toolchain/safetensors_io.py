"""Weight, dataset and cache files in the safetensors format, through the reference `safetensors`
package (https://huggingface.co/docs/safetensors): its Rust reader validates the header (sizes,
offsets, dtypes, coverage of the byte buffer, file length) before any tensor is built.

This module only adds what the toolchain needs around it: files are written atomically
(`toolchain.atomic`), metadata values are checked to be strings, and every refusal by the reader
(a truncated, damaged or foreign file, an unreadable path) becomes an `InputError` naming the
file, so the CLI reports it as bad input rather than crashing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np
from safetensors import SafetensorError, safe_open
from safetensors.numpy import save as _serialize

from toolchain.atomic import atomic_file
from toolchain.errors import InputError

# What the toolchain writes; the reference format knows more (U16/U32/U64, BF16, ...).
_SUPPORTED = {np.dtype(t) for t in (np.float64, np.float32, np.float16, np.int64, np.int32, np.int16,
                                    np.int8, np.uint8, np.bool_)}


def _array(name: str, value) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.newbyteorder("=") not in _SUPPORTED:
        raise TypeError(f"tensor {name!r}: dtype {arr.dtype} has no safetensors equivalent here")
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    # the reference serializer reads the raw buffer: it must be C-contiguous (np.array keeps 0-d shapes)
    return arr if arr.flags.c_contiguous else np.array(arr, order="C")


def save(path: str | Path, tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str] | None = None) -> None:
    """Write `tensors` atomically. Metadata values must be strings (the format's rule)."""
    if metadata:
        for k, v in metadata.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise TypeError(f"metadata value for {k!r} must be str, got {type(v).__name__}")
    arrays = {name: _array(name, v) for name, v in tensors.items()}
    blob = _serialize(arrays, metadata=dict(metadata) if metadata else None)
    if metadata and len(metadata) > 1:
        blob = _sorted_metadata(blob)
    with atomic_file(path, "wb") as f:
        f.write(blob)


def _sorted_metadata(blob: bytes) -> bytes:
    """The reference writer keeps `__metadata__` in a hash map, so with more than one key its order
    (and the file's bytes, and every hash over them) changes from process to process. Put the keys
    in sorted order; same header length (only the order changes), tensors' entries and bytes as
    written."""
    import json
    import struct

    n = struct.unpack("<Q", blob[:8])[0]
    header = json.loads(blob[8:8 + n])
    header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    if len(text) > n:                    # cannot happen for a reordering; keep the reference bytes then
        return blob
    return blob[:8] + text + b" " * (n - len(text)) + blob[8 + n:]


def load(path: str | Path, mmap: bool = True) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read every tensor; return (tensors, metadata). Raises InputError on any inconsistency.

    `mmap` picks the reference reader's backend: memory-mapped (the default) or `pread`.
    """
    path = Path(path)
    try:
        with safe_open(path, framework="np", backend="mmap" if mmap else "pread") as f:
            metadata = f.metadata() or {}
            tensors = {name: f.get_tensor(name) for name in f.keys()}
    except SafetensorError as e:
        why = str(e).removeprefix("Error while deserializing header: ")
        raise InputError(path, f"not a valid safetensors file ({why})") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    except (ValueError, TypeError, KeyError) as e:   # e.g. a dtype numpy cannot represent
        raise InputError(path, f"not a usable safetensors file: {e}") from None
    return tensors, dict(metadata)
