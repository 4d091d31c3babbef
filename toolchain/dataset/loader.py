"""Load a built dataset: verified shards, a torch `Dataset`, and a fast batch iterator.

Loading checks the manifest's schema version and every shard's SHA-256 (a tampered or truncated
shard is refused with `InputError`), then concatenates a split's shards in memory: a few hundred
MB for the default data, so a batch is one fancy-indexing gather per array (~1 ms), and training
never waits on the loader (see bench/bench_loader.py).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from toolchain.atomic import sha256_file
from toolchain.dataset.build import DATASET_VERSION, SPLITS
from toolchain.errors import InputError
from toolchain import safetensors_io, strict_json


def evenly_spaced(n: int, k: int) -> np.ndarray:
    """The indices of k samples spread evenly over a split of n (all n when k >= n), sorted, int64:
    the scenes every report's fixed-size check plans (validate, quantize, distill, the benches)."""
    return np.unique(np.linspace(0, n - 1, min(k, n)).astype(np.int64))


def read_manifest(root: str | Path) -> dict:
    root = Path(root)
    path = root / "manifest.json"
    if root.exists() and not root.is_dir():
        raise InputError(root, "is a file, not a dataset directory; pass the directory `sddt data build` wrote")
    if not path.is_file():
        raise InputError(root, "not a dataset directory (no manifest.json); build one with `sddt data build`")
    manifest = strict_json.load_file(path, "JSON")
    if not isinstance(manifest, dict) or manifest.get("dataset_version") != DATASET_VERSION:
        raise InputError(path, f"dataset version {manifest.get('dataset_version') if isinstance(manifest, dict) else None!r} is not {DATASET_VERSION!r}")
    _check_manifest(path, manifest)
    return manifest


def _plain_relative(name) -> bool:
    return isinstance(name, str) and bool(name) and not Path(name).is_absolute() and ".." not in Path(name).parts


def _check_manifest(path: Path, m: dict) -> None:
    """The keys the toolchain reads, with their types: a manifest without them is bad input here,
    not a KeyError in whichever command reads it first."""
    def bad(what: str):
        raise InputError(path, f"is not a dataset manifest of this toolchain: {what}")

    cfg = m.get("config")
    if not isinstance(cfg, dict) or not isinstance(cfg.get("features"), dict):
        bad("`config` (with `features`) is missing or not an object")
    splits = m.get("splits")
    if not isinstance(splits, dict):
        bad("`splits` is missing or not an object")
    for split in SPLITS:
        info = splits.get(split)
        if not isinstance(info, dict):
            bad(f"`splits.{split}` is missing or not an object")
        if not isinstance(info.get("samples"), int) or isinstance(info.get("samples"), bool) or info["samples"] < 0:
            bad(f"`splits.{split}.samples` is not a count")
        shards = info.get("shards")
        if not isinstance(shards, list):
            bad(f"`splits.{split}.shards` is missing or not a list")
        for sh in shards:
            if not (isinstance(sh, dict) and _plain_relative(sh.get("file")) and isinstance(sh.get("sha256"), str)
                    and isinstance(sh.get("samples"), int) and not isinstance(sh.get("samples"), bool) and sh["samples"] >= 0):
                bad(f"a shard of `splits.{split}` is not {{file, sha256, samples}} (got {json.dumps(sh)[:60]})")
        if sum(sh["samples"] for sh in shards) != info["samples"]:
            bad(f"`splits.{split}.samples` is not the sum of its shards' samples")
    sources = m.get("sources")
    if not isinstance(sources, list) or not all(isinstance(s, dict) and _plain_relative(s.get("file")) and isinstance(s.get("sha256"), str)
                                                and s.get("split") in SPLITS for s in sources):
        bad("`sources` is missing or not a list of {file, sha256, split}")


def read_normalization(root: str | Path, manifest: dict | None = None) -> dict:
    root = Path(root)
    manifest = manifest or read_manifest(root)
    path = root / "normalization.json"
    if not path.exists() or sha256_file(path) != manifest.get("normalization_sha256"):
        raise InputError(path, "missing or does not match the SHA-256 in manifest.json")
    return strict_json.load_file(path, "JSON")


class DriveDataset(torch.utils.data.Dataset):
    """One split of a built dataset; items are dicts of tensors (see features.py for keys)."""

    def __init__(self, root: str | Path, split: str = "train", verify: bool = True):
        if split not in SPLITS:
            raise InputError(None, f"unknown split {split!r} (choose from {', '.join(SPLITS)})")
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        self.split = split
        info = self.manifest["splits"][split]
        parts: list[dict[str, np.ndarray]] = []
        for shard in info["shards"]:
            path = self.root / shard["file"]
            if not path.exists():
                raise InputError(path, "shard listed in manifest.json is missing")
            if verify and sha256_file(path) != shard["sha256"]:
                raise InputError(path, "shard content does not match its SHA-256 in manifest.json (damaged or modified)")
            tensors, _ = safetensors_io.load(path, mmap=True)
            if len(tensors.get("style", ())) != shard["samples"]:
                raise InputError(path, "shard sample count does not match manifest.json")
            parts.append(tensors)
        if parts:
            self.arrays = {k: np.ascontiguousarray(np.concatenate([p[k] for p in parts])) for k in parts[0]}
        else:
            self.arrays = {}
        self.n = int(info["samples"])

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(np.array(v[i])) for k, v in self.arrays.items()}

    def gather(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(v[idx]) for k, v in self.arrays.items()}

    def batches(self, batch_size: int, shuffle: bool = True, seed: int = 0, drop_last: bool = False,
                epoch: int = 0) -> Iterator[dict[str, torch.Tensor]]:
        """Batches in a seeded order (the same seed and epoch give the same batches)."""
        order = np.arange(self.n)
        if shuffle:
            order = np.random.default_rng([seed, epoch]).permutation(self.n)
        stop = self.n - (self.n % batch_size if drop_last else 0)
        for start in range(0, stop, batch_size):
            yield self.gather(np.sort(order[start:start + batch_size]) if not shuffle else order[start:start + batch_size])
