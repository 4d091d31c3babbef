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
from toolchain import safetensors_io


def read_manifest(root: str | Path) -> dict:
    root = Path(root)
    path = root / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(root, "not a dataset directory (no manifest.json); build one with `sddt data build`") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(path, f"is not valid JSON ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("dataset_version") != DATASET_VERSION:
        raise InputError(path, f"dataset version {manifest.get('dataset_version') if isinstance(manifest, dict) else None!r} is not {DATASET_VERSION!r}")
    return manifest


def read_normalization(root: str | Path, manifest: dict | None = None) -> dict:
    root = Path(root)
    manifest = manifest or read_manifest(root)
    path = root / "normalization.json"
    if not path.exists() or sha256_file(path) != manifest.get("normalization_sha256"):
        raise InputError(path, "missing or does not match the SHA-256 in manifest.json")
    return json.loads(path.read_text())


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
