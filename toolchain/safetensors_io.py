"""The safetensors file format, read and written with numpy only (no pickle, no extra dependency).

Layout (https://huggingface.co/docs/safetensors): an unsigned little-endian 64-bit header length
N, N bytes of JSON `{name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__":
{str: str}}`, then the tensor bytes, little-endian, row-major, offsets relative to the end of the
header. The tests check files written here against the reference `safetensors` package.

Reading validates the header completely (sizes, offsets, dtypes, coverage of the byte buffer) and
raises `InputError` naming the file on any inconsistency, so a truncated or foreign file is refused
instead of producing garbage tensors. Reads are memory-mapped by default.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Mapping

import numpy as np

from toolchain.atomic import atomic_file
from toolchain.errors import InputError

_DTYPES: dict[str, np.dtype] = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("?"),
}
_NAMES = {v: k for k, v in _DTYPES.items()}
_MAX_HEADER = 100 * 1024 * 1024  # the reference implementation's limit


def _dtype_name(arr: np.ndarray) -> str:
    dt = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
    try:
        return _NAMES[np.dtype(dt)]
    except KeyError:
        raise TypeError(f"dtype {arr.dtype} has no safetensors equivalent") from None


def save(path: str | Path, tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str] | None = None) -> None:
    """Write `tensors` atomically. Metadata values must be strings (the format's rule)."""
    header: dict[str, object] = {}
    if metadata:
        for k, v in metadata.items():
            if not isinstance(v, str):
                raise TypeError(f"metadata value for {k!r} must be str, got {type(v).__name__}")
        header["__metadata__"] = dict(metadata)
    arrays = []
    offset = 0
    # Widest dtypes first so every tensor starts aligned to its item size in a memory map.
    order = sorted(tensors, key=lambda k: (-np.asarray(tensors[k]).dtype.itemsize, k))
    for name in order:
        arr = np.asarray(tensors[name])
        arr = arr if arr.flags.c_contiguous else np.array(arr, order="C")  # (keeps 0-d shapes)
        dname = _dtype_name(arr)
        arr = arr.astype(_DTYPES[dname], copy=False)
        nbytes = arr.nbytes
        header[name] = {"dtype": dname, "shape": list(arr.shape), "data_offsets": [offset, offset + nbytes]}
        arrays.append(arr)
        offset += nbytes
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * ((8 - len(blob) % 8) % 8)  # pad so the data starts 8-byte aligned
    with atomic_file(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for arr in arrays:
            f.write(arr.tobytes(order="C"))


def read_header(path: str | Path) -> tuple[dict, int, int]:
    """Return (header dict, data start offset, file size) after validating the framing."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            raw = f.read(8)
            if len(raw) < 8:
                raise InputError(path, "not a safetensors file (shorter than its 8-byte header length)")
            (n,) = struct.unpack("<Q", raw)
            if n > _MAX_HEADER or 8 + n > size:
                raise InputError(path, f"not a safetensors file or truncated (header length {n}, file size {size})")
            text = f.read(n)
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    try:
        header = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise InputError(path, "not a safetensors file (header is not JSON)") from None
    if not isinstance(header, dict):
        raise InputError(path, "not a safetensors file (header is not a JSON object)")
    return header, 8 + n, size


def load(path: str | Path, mmap: bool = True) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read every tensor; return (tensors, metadata). Raises InputError on any inconsistency."""
    path = Path(path)
    header, start, size = read_header(path)
    metadata = header.pop("__metadata__", {}) or {}
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise InputError(path, "safetensors __metadata__ must map strings to strings")
    spans = []
    specs = {}
    for name, spec in header.items():
        try:
            dt = _DTYPES[spec["dtype"]]
            shape = tuple(int(s) for s in spec["shape"])
            b, e = (int(x) for x in spec["data_offsets"])
        except (KeyError, TypeError, ValueError):
            raise InputError(path, f"tensor {name!r}: malformed or unsupported header entry {spec!r}") from None
        if any(s < 0 for s in shape) or not 0 <= b <= e:
            raise InputError(path, f"tensor {name!r}: invalid shape or offsets")
        if (e - b) != int(np.prod(shape, dtype=np.int64)) * dt.itemsize:
            raise InputError(path, f"tensor {name!r}: {e - b} bytes do not match shape {list(shape)} of {spec['dtype']}")
        spans.append((b, e, name))
        specs[name] = (dt, shape, b, e)
    spans.sort()
    pos = 0
    for b, e, name in spans:
        if b != pos:
            raise InputError(path, f"tensor {name!r}: byte buffer has a hole or overlap at offset {pos}")
        pos = e
    if start + pos != size:
        raise InputError(path, f"file size {size} does not match the header ({start + pos} bytes expected): truncated or padded")
    tensors: dict[str, np.ndarray] = {}
    if mmap and pos > 0:
        buf = np.memmap(path, dtype=np.uint8, mode="r", offset=start, shape=(pos,))
    else:
        with open(path, "rb") as f:
            f.seek(start)
            buf = np.frombuffer(f.read(pos), dtype=np.uint8)
    for name, (dt, shape, b, e) in specs.items():
        tensors[name] = buf[b:e].view(dt).reshape(shape)
    return tensors, metadata
