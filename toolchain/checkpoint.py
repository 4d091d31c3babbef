"""Checkpoints as a directory of safetensors + JSON; never pickle.

    CKPT/checkpoint.json     kind, configs, normalisation statistics, training summary, the
                             SHA-256 and tensor names of every safetensors file
    CKPT/model.safetensors   the weights used for planning (EMA weights for a trained model)
    CKPT/train_state.safetensors   (resumable checkpoints) raw weights, optimizer state, EMA

Loading verifies every hash and the tensor shapes against the freshly built module, and refuses
a mismatch with one clear line naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from toolchain import __version__, safetensors_io, strict_json
from toolchain.atomic import atomic_dir, sha256_file, write_json
from toolchain.errors import InputError

CHECKPOINT_VERSION = "1"
CHECKPOINT_ENTRIES = ("checkpoint.json", "model.safetensors", "train_state.safetensors")   # all a checkpoint holds


def state_to_numpy(state: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().contiguous().numpy() for k, v in state.items()}


def save_checkpoint(path: str | Path, meta: dict, tensors: dict[str, dict[str, torch.Tensor]]) -> Path:
    """Write a checkpoint directory atomically. `tensors` maps file stem -> state dict."""
    path = Path(path)
    owned = CHECKPOINT_ENTRIES + tuple(f"{stem}.safetensors" for stem in tensors)
    with atomic_dir(path, owned, "a checkpoint save") as tmp:
        files = {}
        for stem, state in tensors.items():
            name = f"{stem}.safetensors"
            safetensors_io.save(tmp / name, state_to_numpy(state), {"checkpoint_version": CHECKPOINT_VERSION})
            files[stem] = {"file": name, "sha256": sha256_file(tmp / name), "tensors": sorted(state)}
        write_json(tmp / "checkpoint.json", dict(meta, checkpoint_version=CHECKPOINT_VERSION,
                                                  toolchain_version=__version__, torch_version=torch.__version__,
                                                  files=files))
    return path


def resolve(path: str | Path) -> Path:
    """A checkpoint directory, or its checkpoint.json."""
    p = Path(path)
    if p.is_file() and p.name == "checkpoint.json":
        p = p.parent
    if not (p / "checkpoint.json").is_file():
        raise InputError(path, "not a checkpoint (no checkpoint.json); pass the directory `sddt train-teacher` wrote")
    return p


REQUIRED_OBJECTS = ("model_config", "schedule", "normalization", "features", "files")


def read_meta(path: str | Path) -> dict:
    """checkpoint.json, parsed strictly and checked against the schema every loader relies on:
    kind, the configs as objects, a valid noise schedule, and `files` mapping each stem to
    {file (a name in the checkpoint directory), sha256, tensors}."""
    p = resolve(path)
    where = p / "checkpoint.json"
    meta = strict_json.load_file(where, "JSON")
    if not isinstance(meta, dict) or meta.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise InputError(where, "unknown checkpoint version")
    if not isinstance(meta.get("kind"), str):
        raise InputError(where, "has no checkpoint `kind`")
    for k in REQUIRED_OBJECTS:
        if not isinstance(meta.get(k), dict):
            raise InputError(where, f"`{k}` is missing or not an object")
    from toolchain.diffusion.schedule import ScheduleConfig

    try:
        ScheduleConfig(**meta["schedule"])
    except (TypeError, ValueError) as e:
        raise InputError(where, f"`schedule` is not a valid noise schedule ({e})") from None
    for stem, entry in meta["files"].items():
        ok = (isinstance(entry, dict) and isinstance(entry.get("file"), str) and entry["file"] == Path(entry["file"]).name
              and entry["file"] not in ("", ".", "..") and isinstance(entry.get("sha256"), str)
              and isinstance(entry.get("tensors"), list) and all(isinstance(t, str) for t in entry["tensors"]))
        if not ok:
            raise InputError(where, f"`files.{stem}` is not {{file (a name in the checkpoint directory), sha256, tensors}}")
    return meta


def load_tensors(path: str | Path, stem: str, meta: dict | None = None) -> dict[str, torch.Tensor]:
    p = resolve(path)
    meta = meta or read_meta(p)
    entry = meta.get("files", {}).get(stem)
    if entry is None:
        raise InputError(p, f"checkpoint has no {stem!r} tensors")
    f = p / entry["file"]
    if not f.exists():
        raise InputError(f, "listed in checkpoint.json but missing")
    if sha256_file(f) != entry["sha256"]:
        raise InputError(f, "content does not match its SHA-256 in checkpoint.json (damaged or modified)")
    arrays, _ = safetensors_io.load(f, mmap=False)
    if sorted(arrays) != entry["tensors"]:
        raise InputError(f, "tensor names do not match checkpoint.json")
    return {k: torch.from_numpy(np.array(v)) for k, v in arrays.items()}


def load_into(module: torch.nn.Module, state: dict[str, torch.Tensor], where: str | Path) -> None:
    """Load a state dict, refusing missing/unexpected names and shape mismatches with one line."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise InputError(where, f"weights do not fit the configured model (missing {missing[:3]}, unexpected {unexpected[:3]})")
    for k, v in state.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise InputError(where, f"tensor {k} has shape {list(v.shape)}, the configured model expects {list(own[k].shape)}")
    module.load_state_dict(state)
