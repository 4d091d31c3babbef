"""The quantization stage's configuration: a frozen dataclass, read from a TOML `[quantize]` table
(unknown keys are errors) or built from the defaults and CLI overrides."""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from toolchain.defaults import CANDIDATES
from quant.observers import COMBINE_RULES, OBSERVERS
from toolchain.errors import InputError

LAYER_KINDS = ("attn_in", "context", "attn_out", "ff_in", "ff_hidden", "ada", "other")


@dataclass(frozen=True)
class QuantConfig:
    calib_scenes: int = 128          # train-split scenes the calibration plans (at least 128 for stable ranges)
    calib_batch: int = 16            # scenes per planning call during calibration
    candidates: int = CANDIDATES     # K, as deployed
    steps: int | None = None         # DDIM steps; None: the student's deployment timesteps (its checkpoint's
    spacing: str | None = None       # `deploy` record; DDIM-15 trailing for a teacher). Set, they must agree with it.
    guidance: str = "dynamic"        # calibration runs the deployment loop, guidance included
    seed: int = 0                    # scene choice and sampler noise
    combine: str = "max"             # how the 15 per-step ranges become a scale: max | mean | pooled | per-step
    weight_observer: str = "minmax"  # per output channel: minmax | mse
    observers: tuple = (("attn_in", "minmax"), ("context", "minmax"), ("attn_out", "percentile"),
                        ("ff_in", "minmax"), ("ff_hidden", "mse"), ("ada", "minmax"), ("other", "minmax"))
    smooth_alpha: float = 0.5        # SmoothQuant migration strength (0: no smoothing)
    percentile: float = 99.99
    samples_per_step: int = 32768    # |x| values an observer keeps per step (deterministic subsample)
    sensitivity: bool = True         # one-layer-at-a-time sensitivity analysis and the FP16 fallback
    sensitivity_scenes: int = 32     # calibration scenes the sensitivity analysis plans
    weight_only: bool = True         # FP16 linear layers that keep the budget stored weight-only INT8 (needs sensitivity)
    budget_ade: float = 0.05         # m: median ADE of the selected plan vs the FP32 student it must meet
    report_scenes: int = 64          # val scenes of the final fidelity report

    def __post_init__(self):
        for name in ("sensitivity", "weight_only"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.combine not in COMBINE_RULES:
            raise ValueError(f"combine must be one of {COMBINE_RULES}, got {self.combine!r}")
        if self.weight_observer not in ("minmax", "mse"):
            raise ValueError(f"weight_observer must be minmax or mse, got {self.weight_observer!r}")
        obs = dict(self.observers)
        bad = {k: v for k, v in obs.items() if k not in LAYER_KINDS or v not in OBSERVERS}
        if bad:
            raise ValueError(f"observers: unknown layer kinds or observers {bad} (kinds {LAYER_KINDS}, observers {OBSERVERS})")
        if min(self.calib_scenes, self.calib_batch, self.candidates, self.samples_per_step,
               1 if self.steps is None else self.steps) < 1:
            raise ValueError("calib_scenes, calib_batch, candidates, steps and samples_per_step must be >= 1")
        if self.spacing not in (None, "trailing", "leading", "linspace"):
            raise ValueError(f"spacing must be trailing, leading or linspace, got {self.spacing!r}")
        if self.guidance not in ("off", "fixed", "dynamic"):
            raise ValueError(f"guidance must be off, fixed or dynamic, got {self.guidance!r}")
        if not 0 <= self.smooth_alpha <= 1:
            raise ValueError("smooth_alpha must be in [0, 1]")
        if self.budget_ade <= 0 or not 0 < self.percentile <= 100:
            raise ValueError("budget_ade must be > 0 and percentile in (0, 100]")

    def observer_for(self, kind: str) -> str:
        return dict(self.observers).get(kind, "minmax")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["observers"] = dict(self.observers)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "QuantConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown quantize keys {sorted(unknown)}")
        d = dict(d)
        if "observers" in d:
            base = dict(cls.observers)
            base.update(d["observers"])
            d["observers"] = tuple(sorted(base.items()))
        return cls(**d)


def load_quant_config(path: Path | None, **overrides) -> QuantConfig:
    d: dict = {}
    if path is not None:
        try:
            doc = tomllib.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise InputError(path, f"cannot read the quantize config ({e})") from None
        extra = set(doc) - {"quantize"}
        if extra:
            raise InputError(path, f"unknown tables {sorted(extra)} (expected [quantize])")
        d = dict(doc.get("quantize", {}))
    try:
        cfg = QuantConfig.from_dict(d)
        return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    except (TypeError, ValueError) as e:
        raise InputError(path, str(e)) from None
