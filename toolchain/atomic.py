"""Atomic outputs: a file or directory appears complete under its final name, or not at all.

Everything is written under a temporary name beside the target and renamed into place with
`os.replace`, so an interrupted command never leaves a half-written file that a later command would
take for complete, and a failed command leaves what was there before untouched.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

from toolchain.errors import InputError


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "wb") -> Iterator[Any]:
    """Open a temporary file beside `path`; on clean exit fsync it and rename it to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes 0600; give the usual permissions
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def finite(o: Any) -> Any:
    """NaN / infinity (an undefined metric, e.g. no leader for a headway) -> null, recursively."""
    import math

    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [finite(v) for v in o]
    return o


def write_json(path: str | Path, obj: Any) -> None:
    """Write JSON atomically; NaN and infinity are refused (they are not JSON)."""
    text = json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n"
    with atomic_file(path, "w") as f:
        f.write(text)


def _ours_temporary(name: str) -> bool:
    """A temporary atomic_file / atomic_dir leaves behind when killed: `.NAME.XXXX.partial`."""
    return name.startswith(".") and name.endswith(".partial")


def foreign_entries(path: str | Path, owned=()) -> list[str]:
    """The entries of directory `path` that are not in `owned` (hidden ones count: `.git`, `.env`;
    only our own killed temporaries are skipped), sorted; [] for a missing directory."""
    path = Path(path)
    if not path.is_dir():
        return []
    return sorted(p.name for p in path.iterdir() if p.name not in owned and not _ours_temporary(p.name))


def out_dir_or_absent(path: str | Path, holds: str = "") -> Path:
    """An output directory path: absent or a directory; a regular file there is bad input (checked
    before any work). `holds`: what goes into it, for the message."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(path, "exists and is not a directory" + (f" (--out names the directory {holds} go to)" if holds else ""))
    return path


def refuse_foreign(path: str | Path, owned, what: str) -> None:
    """An output directory may be replaced whole only when it is absent, empty, or holds nothing but
    the entries `owned` (what the command `what` writes there); anything else is refused with one
    line, never deleted."""
    path = out_dir_or_absent(path)
    foreign = foreign_entries(path, owned)
    if foreign:
        raise InputError(path, f"holds {', '.join(foreign[:3])}{' ...' if len(foreign) > 3 else ''}, which {what} did not "
                               "write: it would be deleted; choose another output directory or remove it")


@contextlib.contextmanager
def atomic_dir(path: str | Path, owned=None, what: str = "this command") -> Iterator[Path]:
    """Build a directory under a temporary name; on success swap it in place of `path`.

    An existing `path` is only removed after the new directory is complete, so a failure at any
    point leaves the previous output as it was. With `owned` (the names the command writes), an
    existing `path` holding anything else is refused before any work (`refuse_foreign`).
    """
    path = Path(path)
    if owned is not None:
        refuse_foreign(path, owned, what)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp makes 0700; give the usual permissions
    try:
        yield tmp
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def is_within(child: Path, parent: Path) -> bool:
    """True when `child` is `parent` or lies inside it (after resolving links)."""
    child, parent = Path(child).resolve(), Path(parent).resolve()
    return child == parent or parent in child.parents
