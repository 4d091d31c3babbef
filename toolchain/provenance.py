"""Where a checkpoint's or an artifact's dataset is, and whether it is still the same dataset.

A dataset's identity is its *content digest*: the SHA-256 of a canonical JSON of what the data
is (dataset version, build config, the normalisation file's hash, each split's shard names,
sample counts and hashes, the source logs' names, hashes and splits) -- and not of where it was
built or when (the dataset manifest holds the absolute logs directory, so its own file hash
changes with the run directory). Hashed records (artifact manifests) hold the content digest;
the dataset's location is an unhashed hint (a checkpoint's `dataset.path`, an artifact's
`run.json`), looked up and then verified against the digest.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from toolchain import strict_json
from toolchain.errors import InputError


def dataset_digest(data_dir: str | Path) -> str:
    """The path- and time-free content digest of a built dataset (see the module docstring)."""
    data_dir = Path(data_dir)
    mf = data_dir / "manifest.json"
    if not mf.is_file():
        raise InputError(data_dir, "not a dataset directory (no manifest.json); build one with `sddt data build`")
    m = strict_json.load_file(mf)
    try:
        body = {
            "dataset_version": m["dataset_version"], "config": m["config"],
            "normalization_sha256": m["normalization_sha256"],
            "splits": {s: [[sh["file"], sh["sha256"], sh["samples"]] for sh in v["shards"]]
                       for s, v in sorted(m["splits"].items())},
            "sources": sorted([s["file"], s["sha256"], s.get("split")] for s in m.get("sources", [])),
        }
    except (KeyError, TypeError, AttributeError) as e:
        raise InputError(mf, f"is not a dataset manifest ({type(e).__name__}: {e})") from None
    return hashlib.sha256(json.dumps(body, sort_keys=True, allow_nan=False).encode()).hexdigest()


def dataset_record(data_dir: str | Path) -> dict:
    """What a checkpoint records about its dataset: where (absolute) and what (the content digest;
    the manifest file's own hash is kept for older readers)."""
    from toolchain.atomic import sha256_file

    data_dir = Path(data_dir)
    return {"path": str(data_dir.resolve()), "content_sha256": dataset_digest(data_dir),
            "manifest_sha256": sha256_file(data_dir / "manifest.json")}


def _matches(candidate: Path, content_sha: str | None, manifest_sha: str | None) -> bool:
    from toolchain.atomic import sha256_file

    if not (candidate / "manifest.json").is_file():
        return False
    if content_sha:
        try:
            return dataset_digest(candidate) == content_sha
        except InputError:
            return False
    return bool(manifest_sha) and sha256_file(candidate / "manifest.json") == manifest_sha


def locate_dataset(override: str | Path | None, where: str | Path, paths: list, content_sha: str | None = None,
                   manifest_sha: str | None = None) -> Path:
    """`override` (an explicit --data) as is; else the first of the recorded `paths` that holds the
    recorded dataset (verified by its content digest, else by the manifest file's hash).
    A moved or different dataset is bad input naming `where` (the checkpoint / artifact)."""
    if override is not None:
        return Path(override)
    paths = [Path(p) for p in paths if p]
    if not paths or not (content_sha or manifest_sha):
        raise InputError(where, "records no dataset location; pass --data")
    for p in paths:
        if _matches(p, content_sha, manifest_sha):
            return p
    shown = next((p for p in paths if (p / "manifest.json").is_file()), paths[-1])
    state = "is missing" if not (shown / "manifest.json").is_file() else "holds a different dataset (its content hash differs)"
    raise InputError(where, f"records its dataset at {shown}, which {state} (moved or rebuilt?); pass --data")


def checkpoint_dataset(override, ckpt: str | Path, meta: dict) -> Path:
    """The dataset of a checkpoint (teacher or student): --data, else its recorded location."""
    if override is not None:
        return Path(override)
    d = meta.get("dataset") if isinstance(meta, dict) else None
    if not isinstance(d, dict) or not isinstance(d.get("path"), str):
        raise InputError(Path(ckpt) / "checkpoint.json", "records no dataset location; pass --data")
    return locate_dataset(None, Path(ckpt) / "checkpoint.json", [d["path"]], d.get("content_sha256"), d.get("manifest_sha256"))


def relative_to_dir(target: str | Path, base: str | Path) -> str:
    """target as a path relative to the directory base (both resolved), for records that survive
    moving a run directory as a whole."""
    return os.path.relpath(Path(target).resolve(), Path(base).resolve())


def run_provenance() -> dict:
    """What produced a report: the source commit, the versions, the machine, the command line and
    when (UTC). Reports carry it so a results page can name the commit and command of each number."""
    import datetime
    import platform
    import sys

    import torch

    from toolchain import __version__
    from toolchain.gitrev import git_commit

    return {"git_commit": git_commit(), "toolchain": __version__, "torch": torch.__version__, "platform": platform.platform(),
            "command": "sddt " + " ".join(sys.argv[1:]),
            "created": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
