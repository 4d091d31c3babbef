"""Hardware profiles: TOML files in `profiles/`, every number an inline table with its source.

    [compute]  int8_tops_dense, fp16_tflops_dense, fp32_tflops, efficiency (achievable fraction)
    [memory]   bandwidth_gbps, achievable_fraction
    [launch]   eager_us, cuda_graph_us            (per kernel)
    [cpu]      cores, clock_ghz, gflops_per_core, op_dispatch_us   (the CPU-side stages)
GPU profiles also carry sm_count and clock_ghz. The `host` profile is measured on the running
machine by `sddt profile calibrate` (device = "cpu"): its matmul throughput per dtype, memory
bandwidth and per-op dispatch cost come from timings, not from a data sheet.

Where they live: the target profiles are the repository's top-level `profiles/*.toml`, shipped in
a wheel as package data `toolchain/profiles/*.toml` (`toolchain/profiles` is a link to the
top-level directory, declared as package data in pyproject.toml) and read with importlib.resources;
an editable install or a source checkout reads `profiles/` through the same link. Nothing is
ever written there. The host calibration is the user's, not the package's: the name `host` means
`$XDG_CACHE_HOME/sddt/host.toml` (default ~/.cache/sddt/host.toml), where `sddt profile calibrate`
writes by default; `sddt validate` and the pipeline keep their own (see `validate_host_profile`).
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from toolchain.errors import InputError

HOST = "host"                   # the name of the measured host profile (never a shipped file)


def shipped_profile_dir():
    """The shipped target profiles (read-only): the package data of an installed wheel, else the
    checkout's top-level profiles/ (an editable install, tests). A Traversable (a Path on disk)."""
    data = resources.files("toolchain") / "profiles"
    if data.is_dir():
        return data
    return Path(__file__).resolve().parents[2] / "profiles"


def host_profile_path() -> Path:
    """The user's host calibration: $XDG_CACHE_HOME/sddt/host.toml (default ~/.cache/sddt/host.toml)."""
    cache = os.environ.get("XDG_CACHE_HOME") or ""
    base = Path(cache) if os.path.isabs(cache) else Path.home() / ".cache"     # the XDG spec: ignore a relative value
    return base / "sddt" / "host.toml"
REQUIRED = {"compute": ("int8_tops_dense", "fp16_tflops_dense", "fp32_tflops", "efficiency"),
            "memory": ("bandwidth_gbps", "achievable_fraction"),
            "launch": ("eager_us", "cuda_graph_us"),
            "cpu": ("cores", "clock_ghz", "gflops_per_core", "op_dispatch_us")}


OPTIONAL = {"compiled": ("call_us", "leaf_us", "kernel_us", "gemm_us", "fusion")}   # the host's compiled-path model
SIGNED = {"glue_us", "glue_autograd_us", "gemm_us"}     # the host models' residual corrections may be negative


@dataclass(frozen=True)
class Profile:
    name: str
    target: str
    power_mode: str
    device: str                 # gpu | cpu
    values: dict                # section -> key -> number
    sources: dict               # section -> key -> source text
    path: str

    def get(self, section: str, key: str) -> float:
        return float(self.values[section][key])

    def peak_ops(self, precision: str) -> float:
        """Achievable matrix throughput in ops/s for a precision (int8 | fp16 | fp32)."""
        c = self.values["compute"]
        peak = {"int8": c["int8_tops_dense"] * 1e12, "fp16": c["fp16_tflops_dense"] * 1e12, "fp32": c["fp32_tflops"] * 1e12}[precision]
        return peak * c["efficiency"]

    @property
    def bandwidth(self) -> float:
        m = self.values["memory"]
        return m["bandwidth_gbps"] * 1e9 * m["achievable_fraction"]

    def launch_s(self, cuda_graphs: bool) -> float:
        return self.get("launch", "cuda_graph_us" if cuda_graphs else "eager_us") * 1e-6

    def to_dict(self) -> dict:
        return {"name": self.name, "target": self.target, "power_mode": self.power_mode, "device": self.device,
                "values": self.values, "path": self.path}


def _resolve(name_or_path: str | Path):
    if isinstance(name_or_path, str) and name_or_path == HOST:
        return host_profile_path()
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return shipped_profile_dir() / f"{name_or_path}.toml"


def load_profile(name_or_path: str | Path) -> Profile:
    path = _resolve(name_or_path)
    if not path.is_file():
        known = ", ".join(list_profiles()) or "none"
        hint = " (run `sddt profile calibrate` first)" if str(name_or_path) == HOST else ""
        raise InputError(path, f"no such hardware profile{hint}; known: {known}")
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise InputError(path, f"cannot read the profile ({e})") from None
    values, sources = {}, {}
    sections = dict(REQUIRED, **{k: v for k, v in OPTIONAL.items() if k in doc})
    for section, keys in sections.items():
        sec = doc.get(section)
        if not isinstance(sec, dict):
            raise InputError(path, f"profile lacks the [{section}] table")
        values[section], sources[section] = {}, {}
        for key, entry in sec.items():
            if not isinstance(entry, dict) or set(entry) != {"value", "source"}:
                raise InputError(path, f"[{section}] {key} must be {{ value = ..., source = \"...\" }}")
            v, src = entry["value"], entry["source"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v == v or v in (float("inf"), float("-inf")):
                raise InputError(path, f"[{section}] {key}: value must be a finite number")
            if v < 0 and key not in SIGNED:
                raise InputError(path, f"[{section}] {key}: value must be a non-negative number")
            if not isinstance(src, str) or not src.strip():
                raise InputError(path, f"[{section}] {key}: every number needs its source")
            values[section][key], sources[section][key] = float(v), src
        missing = [k for k in keys if k not in values[section]]
        if missing:
            raise InputError(path, f"[{section}] lacks {missing}")
    for key in ("name", "target", "power_mode", "device"):
        if not isinstance(doc.get(key), str):
            raise InputError(path, f"profile lacks the string field {key!r}")
    if doc["device"] not in ("gpu", "cpu"):
        raise InputError(path, "device must be gpu or cpu")
    extra = set(doc) - {"name", "target", "power_mode", "device"} - set(sections)
    if extra:
        raise InputError(path, f"unknown profile fields {sorted(extra)}")
    return Profile(doc["name"], doc["target"], doc["power_mode"], doc["device"], values, sources, str(path))


def list_profiles() -> list[str]:
    """The shipped target profiles' names (not the host calibration: it is measured, not shipped)."""
    return sorted(p.name[:-len(".toml")] for p in shipped_profile_dir().iterdir()
                  if p.name.endswith(".toml") and p.name != f"{HOST}.toml" and p.is_file())
