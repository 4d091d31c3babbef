"""`sddt data build LOGS_DIR --out DIR`: drive logs -> sharded training samples.

Output (written under a temporary name and swapped in only when complete):

    DIR/manifest.json        schema version, build config, source logs (SHA-256), splits with
                             sample counts per style, shard files with their SHA-256
    DIR/normalization.json   per-channel mean / std from the train split (valid entries only)
    DIR/{train,val,test}/shard-NNNNN.safetensors

Splits are made by scene group (the logs of one scene, e.g. its three style variants, stay
together; a log without a scene group is its own group), never by frame, stratified by scene
kind, deterministic for the split seed. `only_split="test"` (or "val") puts every log in that one
split: an evaluation-only dataset, with empty train / val splits and no normalization.json (the
models evaluated on it normalise with the statistics of their own training data).

An existing DIR is replaced only when it is empty or holds nothing but a dataset this command
wrote (its manifest.json and the files a build writes); anything else is refused, and with
`force=True` the dataset's files are written into DIR beside the others, which are left alone.
"""

from __future__ import annotations

import contextlib
import hashlib
import multiprocessing as mp
import os
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from toolchain import __version__
from toolchain.atomic import atomic_dir, foreign_entries, is_within, out_dir_or_absent, sha256_file, write_json
from toolchain.dataset.features import FeatureConfig, SampleExtractor, empty_sample, sample_frames
from toolchain.errors import InputError
from toolchain.logformat.reader import read_log
from toolchain.logformat.topics import STYLES
from toolchain.progress import Progress
from toolchain import safetensors_io, strict_json

DATASET_VERSION = "1"
SPLITS = ("train", "val", "test")
# What a build writes into its directory (and so may replace).
OWN_ENTRIES = ("manifest.json", "normalization.json") + SPLITS
# Channels normalised (mean/std over valid entries); the rest are masks, labels and indices.
NORMALIZED = {
    "ego_hist": "ego_hist_mask",
    "ego_future": None,
    "agents": "agents_mask",
    "lanes": "lanes_valid",
    "lanes_attr": "lanes_valid",
    "lights": "lights_valid",
}


@dataclass(frozen=True)
class BuildConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    val_fraction: float = 0.1
    test_fraction: float = 0.1
    split_seed: int = 0
    shard_size: int = 2048
    only_split: str | None = None  # "test" or "val": every log goes there (an evaluation-only dataset)

    def __post_init__(self):
        if not (0 <= self.val_fraction < 1 and 0 <= self.test_fraction < 1 and self.val_fraction + self.test_fraction < 1):
            raise ValueError("val and test fractions must be in [0, 1) and leave room for train")
        if self.shard_size < 1:
            raise ValueError("shard_size must be positive")
        if self.only_split not in (None, "test", "val"):
            raise ValueError(f"only_split must be 'test' or 'val' (an evaluation-only dataset), not {self.only_split!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["features"] = self.features.to_dict()
        if d["only_split"] is None:
            del d["only_split"]  # manifests of ordinary builds stay as they were
        return d


def _log_samples(args) -> dict:
    """Worker: read one log and cut its samples (returns stacked arrays and a report)."""
    path, index, fcfg, recover = args
    log = read_log(path, recover=recover)
    ex = SampleExtractor(log, fcfg, index)
    frames = sample_frames(log, fcfg)
    samples = [ex.sample(f) for f in frames]
    stacked = {k: np.stack([s[k] for s in samples]) for k in samples[0]} if samples else None
    truncated = int(sum(int((log.objects_at(f).stop - log.objects_at(f).start) > fcfg.max_agents) for f in frames))
    return {
        "path": str(path), "samples": stacked, "count": len(samples),
        "group": log.info.get("scene_index", Path(path).stem), "kind": log.info.get("scene", "unknown"),
        "style": log.main_style,
        "warnings": log.warnings, "recovery": None if log.recovery is None else asdict(log.recovery),
        "recovery_summary": None if log.recovery is None else log.recovery.summary(),
        "agents_truncated": truncated,
    }


def assign_splits(groups: dict[str, str], cfg: BuildConfig) -> dict[str, str]:
    """group -> split, stratified by kind, by a seeded hash order."""
    if cfg.only_split is not None:
        return {g: cfg.only_split for g in groups}
    by_kind: dict[str, list[str]] = {}
    for g, kind in groups.items():
        by_kind.setdefault(kind, []).append(g)
    out: dict[str, str] = {}
    for kind, gs in sorted(by_kind.items()):
        gs = sorted(gs, key=lambda g: hashlib.sha256(f"{cfg.split_seed}:{g}".encode()).hexdigest())
        for i, g in enumerate(gs):
            q = (i + 0.5) / len(gs)
            out[g] = "test" if q < cfg.test_fraction else ("val" if q < cfg.test_fraction + cfg.val_fraction else "train")
    # Small sets: make sure each requested split gets a group when there are enough groups.
    ordered = sorted(out, key=lambda g: hashlib.sha256(f"{cfg.split_seed}:{g}".encode()).hexdigest())
    for split, frac in (("test", cfg.test_fraction), ("val", cfg.val_fraction)):
        if frac > 0 and split not in out.values() and len(ordered) >= 3:
            for g in ordered:
                if out[g] == "train" and sum(v == "train" for v in out.values()) > 1:
                    out[g] = split
                    break
    return out


def _normalization(train: dict[str, np.ndarray]) -> dict:
    stats = {}
    for key, mask_key in NORMALIZED.items():
        x = train[key].astype(np.float64)
        c = x.shape[-1]
        if mask_key is None:
            flat = x.reshape(-1, c)
        else:
            m = train[mask_key]
            m = np.broadcast_to(m.reshape(m.shape + (1,) * (x.ndim - 1 - m.ndim)), x.shape[:-1])
            flat = x[m]
        if len(flat) == 0:
            mean, std = np.zeros(c), np.ones(c)
        else:
            mean, std = flat.mean(axis=0), flat.std(axis=0)
        stats[key] = {"mean": [round(float(v), 6) for v in mean], "std": [round(float(max(v, 1e-3)), 6) for v in std]}
    stats["ego_future_pca"] = trajectory_pca(train["ego_future"][..., :2])
    return stats


def trajectory_pca(fut: np.ndarray, floor: float = 1e-3) -> dict:
    """Whitening basis of the target trajectories (S, F, 2): mean (2F), orthonormal components
    (2F x 2F, columns by decreasing variance) and their standard deviations (floored at `floor`
    metres). The diffusion models run in these whitened coordinates: a linear, invertible change
    of variables in which every coordinate has unit variance on the train split, so the residual
    error of a denoising step lands in the directions the data actually varies in (smooth
    motions), not as independent jitter on each waypoint."""
    x = fut.reshape(len(fut), -1).astype(np.float64)
    mean = x.mean(axis=0)
    cov = np.cov(x - mean, rowvar=False) if len(x) > 1 else np.eye(x.shape[1])
    vals, vecs = np.linalg.eigh(cov)
    order = np.argsort(vals)[::-1]
    vals, vecs = vals[order], vecs[:, order]
    vecs = vecs * np.where(vecs[np.abs(vecs).argmax(axis=0), np.arange(vecs.shape[1])] < 0, -1.0, 1.0)  # sign convention
    return {"mean": np.round(mean, 6).tolist(), "components": np.round(vecs, 8).tolist(),
            "std": np.round(np.maximum(np.sqrt(np.maximum(vals, 0.0)), floor), 6).tolist()}


def _manifest_is_ours(out: Path) -> bool:
    """`out/manifest.json` is a dataset manifest written by `build`."""
    try:
        m = strict_json.load_file(out / "manifest.json")
    except InputError:
        return False
    return bool(isinstance(m, dict) and m.get("dataset_version") == DATASET_VERSION and isinstance(m.get("splits"), dict)
                and isinstance(m.get("sources"), list))


def _is_own_dataset(out: Path) -> bool:
    """`out` holds only a dataset written by `build` (recognised by its manifest.json)."""
    if not _manifest_is_ours(out):
        return False
    return not foreign_entries(out, OWN_ENTRIES)     # hidden entries (.git, .env) are not ours either


def check_output_dir(out: Path, force: bool = False) -> bool:
    """Whether `out` may be replaced whole (absent, empty, or our own dataset); False with `force`
    when it holds other things (the dataset is then written beside them). Else InputError."""
    if not out_dir_or_absent(out).is_dir():
        return True
    entries = foreign_entries(out)
    if not entries or _is_own_dataset(out):
        return True
    if force:
        # beside other files: our entries are replaced, so they must be a dataset's of ours, not the user's
        clash = [n for n in OWN_ENTRIES if (out / n).exists()]
        if clash and not _manifest_is_ours(out):
            raise InputError(out, f"holds {', '.join(clash)}, which no dataset manifest of ours lists: --force would replace "
                                  "them; choose another --out")
        return False
    raise InputError(out, f"is not empty and not a dataset written by `sddt data build` (contains {sorted(entries)[:3]}); "
                          "choose another --out, or pass --force to write the dataset beside those files (they are left alone)")


@contextlib.contextmanager
def _write_beside(out: Path):
    """Like atomic_dir, but into an existing directory holding other files: the dataset is built
    under a temporary name inside it, then each of OWN_ENTRIES is swapped in; nothing else is touched."""
    tmp = Path(tempfile.mkdtemp(prefix=".sddt-build.", suffix=".partial", dir=out))
    try:
        yield tmp
        old = out / "manifest.json"
        if old.exists():  # the old dataset stops being one first, so a crash mid-swap is not mistaken for complete
            old.unlink()
        for name in OWN_ENTRIES[::-1]:  # manifest.json last
            src, dst = tmp / name, out / name
            if dst.is_dir() and not dst.is_symlink():
                gone = out / f".{name}.old-{os.getpid()}"
                os.replace(dst, gone)
                shutil.rmtree(gone, ignore_errors=True)
            elif dst.exists() or dst.is_symlink():
                dst.unlink()
            if src.exists():
                os.replace(src, dst)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def build(logs_dir: str | Path, out_dir: str | Path, cfg: BuildConfig | None = None, recover: bool = False,
          workers: int | None = None, quiet: bool = False, force: bool = False) -> dict:
    cfg = cfg or BuildConfig()
    logs_dir, out = Path(logs_dir), Path(out_dir)
    if not logs_dir.is_dir():
        raise InputError(logs_dir, "is not a directory of drive logs")
    files = sorted(p for p in logs_dir.iterdir() if p.suffix == ".mcap" and p.is_file() and not p.name.startswith("."))
    if not files:
        raise InputError(logs_dir, "contains no .mcap drive logs")
    if is_within(out, logs_dir) or is_within(logs_dir, out):
        raise InputError(out, f"output must not be inside the input directory {logs_dir} (or contain it): inputs are never overwritten")
    replace_whole = check_output_dir(out, force)
    workers = workers or min(os.cpu_count() or 1, 8)
    jobs = [(str(p), i, cfg.features, recover) for i, p in enumerate(files)]
    results = []
    with Progress(len(files), "build", unit="log", quiet=quiet) as bar:
        if workers > 1 and len(files) > 1:
            with ProcessPoolExecutor(min(workers, len(files)), mp_context=mp.get_context("spawn")) as pool:
                for r in pool.map(_log_samples, jobs):
                    results.append(r)
                    bar.update(1, samples=sum(x["count"] for x in results))
        else:
            for j in jobs:
                results.append(_log_samples(j))
                bar.update(1, samples=sum(x["count"] for x in results))
    groups = {r["group"]: r["kind"] for r in results}
    split_of_group = assign_splits(groups, cfg)
    by_split: dict[str, list[dict]] = {s: [] for s in SPLITS}
    for r in results:
        by_split[split_of_group[r["group"]]].append(r)
    template = empty_sample(cfg.features)
    merged: dict[str, dict[str, np.ndarray]] = {}
    for split in SPLITS:
        parts = [r["samples"] for r in by_split[split] if r["samples"] is not None]
        merged[split] = {k: (np.concatenate([p[k] for p in parts]) if parts else np.zeros((0,) + v.shape, v.dtype))
                         for k, v in template.items()}
    if cfg.only_split is not None:
        if len(merged[cfg.only_split]["style"]) == 0:
            raise InputError(logs_dir, f"the {cfg.only_split} split has no samples (logs shorter than the "
                                       f"{cfg.features.history / 10:g} s of history plus {cfg.features.future / 10:g} s of future a sample needs?)")
    elif len(merged["train"]["style"]) == 0:
        if not by_split["train"]:
            raise InputError(logs_dir, f"no scene group went to the train split ({len(groups)} group(s)); "
                                       "use more logs or lower --val-fraction / --test-fraction "
                                       "(or --split test for an evaluation-only dataset)")
        raise InputError(logs_dir, "the train split has no samples (logs shorter than the "
                                   f"{cfg.features.history / 10:g} s of history plus {cfg.features.future / 10:g} s of future a sample needs?)")
    # An evaluation-only dataset has no train split to compute statistics from (none are recorded).
    norm = None if cfg.only_split is not None else _normalization(merged["train"])
    manifest: dict = {
        "dataset_version": DATASET_VERSION,
        "toolchain_version": __version__,
        "config": cfg.to_dict(),
        "styles": list(STYLES),
        "logs_dir": str(logs_dir.resolve()),
        "sources": [{"file": Path(r["path"]).name, "sha256": sha256_file(r["path"]), "split": split_of_group[r["group"]],
                     "group": r["group"], "kind": r["kind"], "samples": r["count"],
                     **({"recovery": r["recovery"]} if r["recovery"] else {})} for r in results],
        "splits": {},
        "agents_truncated_samples": int(sum(r["agents_truncated"] for r in results)),
        "warnings": sorted({w for r in results for w in r["warnings"]}),
    }
    with (atomic_dir(out) if replace_whole else _write_beside(out)) as tmp:
        for split in SPLITS:
            data = merged[split]
            n = len(data["style"])
            shards = []
            (tmp / split).mkdir()
            for k, start in enumerate(range(0, n, cfg.shard_size)):
                name = f"{split}/shard-{k:05d}.safetensors"
                chunk = {key: v[start:start + cfg.shard_size] for key, v in data.items()}
                safetensors_io.save(tmp / name, chunk, {"dataset_version": DATASET_VERSION, "split": split})
                shards.append({"file": name, "samples": int(len(chunk["style"])), "sha256": sha256_file(tmp / name)})
            counts = np.bincount(data["style"], minlength=len(STYLES)) if n else np.zeros(len(STYLES), int)
            manifest["splits"][split] = {
                "samples": int(n), "logs": len(by_split[split]),
                "per_style": {s: int(c) for s, c in zip(STYLES, counts)}, "shards": shards,
            }
        if norm is not None:
            write_json(tmp / "normalization.json", norm)
            manifest["normalization_sha256"] = sha256_file(tmp / "normalization.json")
        else:
            manifest["normalization_sha256"] = None
            manifest["evaluation_only"] = True
        write_json(tmp / "manifest.json", manifest)
    manifest["recovered"] = [{"file": Path(r["path"]).name, "summary": r["recovery_summary"]} for r in results if r["recovery_summary"]]
    return manifest
