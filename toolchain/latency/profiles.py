"""Hardware profiles: TOML files in `profiles/`, every number an inline table with its source.

    [compute]  int8_tops_dense, fp16_tflops_dense, fp32_tflops, efficiency (achievable fraction)
    [memory]   bandwidth_gbps, achievable_fraction
    [launch]   eager_us, cuda_graph_us            (per kernel)
    [cpu]      cores, clock_ghz, gflops_per_core, op_dispatch_us   (the CPU-side stages)
GPU profiles also carry sm_count and clock_ghz. The `host` profile is measured on the running
machine by `sddt profile calibrate` (device = "cpu"): its matmul throughput per dtype, memory
bandwidth and per-op dispatch cost come from timings, not from a data sheet.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from toolchain.errors import InputError

PROFILE_DIR = Path(__file__).resolve().parents[2] / "profiles"
REQUIRED = {"compute": ("int8_tops_dense", "fp16_tflops_dense", "fp32_tflops", "efficiency"),
            "memory": ("bandwidth_gbps", "achievable_fraction"),
            "launch": ("eager_us", "cuda_graph_us"),
            "cpu": ("cores", "clock_ghz", "gflops_per_core", "op_dispatch_us")}


SIGNED = {"glue_us", "glue_autograd_us"}     # the replay model's residual corrections may be negative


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


def _resolve(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return PROFILE_DIR / f"{name_or_path}.toml"


def load_profile(name_or_path: str | Path) -> Profile:
    path = _resolve(name_or_path)
    if not path.is_file():
        known = ", ".join(list_profiles()) or "none"
        hint = " (run `sddt profile calibrate` first)" if str(name_or_path) == "host" else ""
        raise InputError(path, f"no such hardware profile{hint}; known: {known}")
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise InputError(path, f"cannot read the profile ({e})") from None
    values, sources = {}, {}
    for section, keys in REQUIRED.items():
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
    extra = set(doc) - {"name", "target", "power_mode", "device"} - set(REQUIRED)
    if extra:
        raise InputError(path, f"unknown profile fields {sorted(extra)}")
    return Profile(doc["name"], doc["target"], doc["power_mode"], doc["device"], values, sources, str(path))


def list_profiles() -> list[str]:
    return sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))
