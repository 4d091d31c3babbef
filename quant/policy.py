"""The precision policy: which precision every layer and attention op of the deployable runs at.

A policy is data, built once and never edited in place: `with_precision` returns a new policy.
Entries are module names of the SDD Planner (`denoiser.blocks.0.ff.fc1`) for linear layers and
`<attention module>.matmul` for the two attention matmuls and the softmax between them.

The default (paper section V-F: "the diffusion denoising pipeline was accelerated using INT8
precision, while sensitive feature extraction modules were executed in FP16"):
    denoiser linear layers inside the transformer blocks (attention projections, feed-forward,
        adaLN modulation)                                      INT8
    the encoder (the feature extraction modules), all of it    FP16
    the denoiser's input / output projections, the timestep, style, scene and route embeddings
        and the final modulation                               FP16
    every softmax and attention matmul                         FP16
    the other parameters (embeddings, LayerNorm, positional and temporal tables; entries
        `params.encoder`, `params.denoiser`)                   FP16 storage
The quantizer's sensitivity analysis then stores the FP16 linear layers that tolerate it as
weight-only INT8 (`int8w`: int8 weights with per-output-channel scales, dequantized to FP16 and
computed in FP16), within the same ADE budget: the deployable's weights shrink without
quantizing those layers' activations.
Anything not a linear layer or attention op (LayerNorm, GELU, the spatio-temporal factor products)
computes in FP32 on those FP16-stored parameters. The normaliser's statistics and the learnable
kappa stay FP32.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from types import MappingProxyType

from torch import nn

from teacher.attention import MultiHeadAttention

PRECISIONS = ("int8", "int8w", "fp16", "fp32")   # int8w: weight-only INT8 (per-channel), FP16 compute
LINEAR, MATMUL, PARAMS = "linear", "matmul", "params"
PARAM_GROUPS = ("params.encoder", "params.denoiser")   # the non-linear parameters of each part (storage precision)
_INT8_PATTERN = re.compile(r"^denoiser\.blocks\.\d+\.(self_attn\.(q|k|v|out)_proj|cross_attn\.(q|k|v|out)_proj|ff\.fc[12]|ada)$")


def layer_kind(name: str) -> str:
    """The observer group of a linear layer, by what its input is (the config picks an observer per group)."""
    if re.search(r"cross_attn\.(k|v)_proj$", name):
        return "context"        # the encoder's z_style, constant over the denoising steps
    if re.search(r"attn\.(q|k|v)_proj$", name):
        return "attn_in"        # a LayerNorm'd, modulated token
    if name.endswith("out_proj") and "attn" in name:
        return "attn_out"       # the attention context
    if name.endswith("fc1"):
        return "ff_in"
    if name.endswith("fc2"):
        return "ff_hidden"      # GELU output: long-tailed
    if name.endswith("ada"):
        return "ada"            # SiLU of the conditioning vector
    return "other"


def _policy_from(entries: dict, kinds: dict) -> "PrecisionPolicy":
    return PrecisionPolicy(MappingProxyType(entries), MappingProxyType(kinds))


@dataclass(frozen=True)
class PrecisionPolicy:
    entries: MappingProxyType          # name -> precision (read-only)
    kinds: MappingProxyType            # name -> "linear" | "matmul"

    def __post_init__(self):
        for name, p in self.entries.items():
            if p not in PRECISIONS:
                raise ValueError(f"{name}: unknown precision {p!r} (choose from {', '.join(PRECISIONS)})")
            if self.kinds.get(name) in (MATMUL, PARAMS) and p in ("int8", "int8w"):
                raise ValueError(f"{name}: {self.kinds[name]} entries are fp16 or fp32, not {p}")
        if set(self.entries) != set(self.kinds):
            raise ValueError("policy entries and kinds disagree")

    def __reduce__(self):             # read-only mappings do not pickle (the runtime build's workers take the model)
        return (_policy_from, (dict(self.entries), dict(self.kinds)))

    def __getitem__(self, name: str) -> str:
        return self.entries[name]

    def __contains__(self, name: str) -> bool:
        return name in self.entries

    def names(self, precision: str | None = None, kind: str | None = None) -> list[str]:
        return sorted(n for n, p in self.entries.items()
                      if (precision is None or p == precision) and (kind is None or self.kinds[n] == kind))

    def with_precision(self, names, precision: str) -> "PrecisionPolicy":
        names = [names] if isinstance(names, str) else list(names)
        unknown = [n for n in names if n not in self.entries]
        if unknown:
            raise KeyError(f"not in the policy: {unknown}")
        e = dict(self.entries)
        e.update({n: precision for n in names})
        return PrecisionPolicy(MappingProxyType(e), self.kinds)

    def to_dict(self) -> dict:
        return {n: {"precision": self.entries[n], "kind": self.kinds[n]} for n in sorted(self.entries)}

    @classmethod
    def from_dict(cls, d: dict) -> "PrecisionPolicy":
        try:
            return cls(MappingProxyType({n: v["precision"] for n, v in d.items()}),
                       MappingProxyType({n: v["kind"] for n, v in d.items()}))
        except (KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"malformed precision map ({e})") from None

    def check_model(self, model: nn.Module) -> None:
        """Every linear layer and attention module of `model` has an entry, and nothing else."""
        want = default_policy(model, all_fp32=True)
        if set(want.entries) != set(self.entries):
            missing = sorted(set(want.entries) - set(self.entries))[:3]
            extra = sorted(set(self.entries) - set(want.entries))[:3]
            raise ValueError(f"precision map does not fit the model (missing {missing}, unknown {extra})")


def default_policy(model: nn.Module, all_fp32: bool = False) -> PrecisionPolicy:
    entries, kinds = {}, {}
    for name, mod in model.named_modules():
        if isinstance(mod, nn.Linear):
            kinds[name] = LINEAR
            entries[name] = "fp32" if all_fp32 else ("int8" if _INT8_PATTERN.match(name) else "fp16")
        elif isinstance(mod, MultiHeadAttention):
            kinds[f"{name}.matmul"] = MATMUL
            entries[f"{name}.matmul"] = "fp32" if all_fp32 else "fp16"
    for g in PARAM_GROUPS:
        kinds[g] = PARAMS
        entries[g] = "fp32" if all_fp32 else "fp16"
    return PrecisionPolicy(MappingProxyType(entries), MappingProxyType(kinds))
