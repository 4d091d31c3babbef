"""The deployable model: packed INT8 / FP16 weights -> a module with the planner's model protocol.

    packed = pack(student, policy, qparams)            # the artifact's tensors (int8, fp16, fp32)
    model = DeployModel.from_packed(cfg, norm, packed, policy, timesteps, int8_kernel="int")
    Planner(model, schedule, cfg).plan(batch)          # encode once, DDIM over model.timesteps

Packed tensor names: an INT8 linear `L` has `L.weight_int8` (int8, N x K), `L.weight_scale` (N),
`L.input_scale` (1, or one per DDIM step) and `L.bias` (fp32); a weight-only INT8 linear (`int8w`)
`L.weight_int8`, `L.weight_scale` (N, its weights' absolute maximum / 127) and `L.bias` (fp16); an FP16 or FP32 linear has
`L.weight` and `L.bias` in that dtype; every other parameter or buffer keeps its state-dict name, in
FP16 or FP32 as the policy's `params.*` entries say (the normaliser's statistics and kappa: FP32).

The deployable runs the student's own forward (teacher/denoiser.py's prepare / step split): its
precision is injected by swapping modules, never by a second copy of the forward.
"""

from __future__ import annotations

import torch
from torch import nn

from quant.fakequant import quantize_weight, scale_for
from quant.modules import ExecState, Fp16AttentionMatmul, Fp16Linear, Fp32Linear, Int8Linear, Int8WeightLinear
from quant.policy import PrecisionPolicy
from teacher.attention import AttentionMatmul
from teacher.config import ModelConfig
from teacher.model import SDDPlanner

FP32_PARAMS = ("normalizer.", ".rho")


def _linear_names(model: nn.Module) -> set[str]:
    return {n for n, m in model.named_modules() if isinstance(m, nn.Linear)}


BASIS = "normalizer.traj_basis"   # the trajectory whitening basis: stored at the precision it needs (quantize measures it)


def _param_precision(name: str, policy: PrecisionPolicy, basis: str = "fp32") -> str:
    if name == BASIS:
        return basis
    if name.startswith(FP32_PARAMS[0]) or name.endswith(FP32_PARAMS[1]):
        return "fp32"
    group = "params.encoder" if name.startswith("encoder.") else "params.denoiser"
    return policy[group]


_DT = {"fp16": torch.float16, "fp32": torch.float32}


def pack(student: SDDPlanner, policy: PrecisionPolicy, qparams: dict | None = None, basis: str = "fp32") -> dict[str, torch.Tensor]:
    """The artifact's tensors for `student` under `policy`. qparams[name] = {"input_scale": (S,),
    "weight_range": (N,)} for every INT8 layer (from calibration); `basis` the storage precision
    of the trajectory basis (fp32 | fp16; it is computed with in FP32 after loading)."""
    if basis not in _DT:
        raise ValueError(f"basis precision must be fp16 or fp32, got {basis!r}")
    policy.check_model(student)
    qparams = qparams or {}
    out: dict[str, torch.Tensor] = {}
    lin = _linear_names(student)
    mods = dict(student.named_modules())
    for name in sorted(lin):
        m = mods[name]
        prec = policy[name]
        w, b = m.weight.detach().float().cpu(), m.bias.detach().float().cpu()
        if prec == "int8":
            if name not in qparams:
                raise ValueError(f"{name}: INT8 layer has no calibrated scales")
            smooth = qparams[name].get("smooth")
            if smooth is not None:
                w = w * smooth.float()[None, :]          # x W^T = (x / s)(W s)^T
            ws = scale_for(qparams[name]["weight_range"].float())
            out[f"{name}.weight_int8"] = quantize_weight(w, ws)
            out[f"{name}.weight_scale"] = ws
            out[f"{name}.input_scale"] = torch.as_tensor(qparams[name]["input_scale"], dtype=torch.float32).reshape(-1)
            out[f"{name}.bias"] = b
            if qparams[name].get("smooth") is not None:
                out[f"{name}.input_smooth"] = qparams[name]["smooth"].float()
        elif prec == "int8w":
            ws = scale_for(w.abs().amax(dim=1))           # per output channel, the weights' own range
            out[f"{name}.weight_int8"] = quantize_weight(w, ws)
            out[f"{name}.weight_scale"] = ws
            out[f"{name}.bias"] = b.to(torch.float16)
        else:
            out[f"{name}.weight"] = w.to(_DT[prec])
            out[f"{name}.bias"] = b.to(_DT[prec])
    for key, v in student.state_dict().items():
        owner = key.rsplit(".", 1)[0]
        if owner in lin:
            continue
        out[key] = v.detach().cpu().to(_DT[_param_precision(key, policy, basis)]) if v.is_floating_point() else v.detach().cpu()
    return out


def _convert(module: nn.Module, prefix: str, packed: dict, policy: PrecisionPolicy, state: ExecState) -> None:
    """Swap, in place, every nn.Linear below `module` for the policy's deploy layer and every FP16
    attention matmul for its FP16 module (NVIDIA modelopt's way: the forward stays the model's own)."""
    for child_name, child in list(module.named_children()):
        name = f"{prefix}{child_name}"
        if isinstance(child, nn.Linear):
            setattr(module, child_name, make_linear(name, packed, policy, state))
        elif isinstance(child, AttentionMatmul):
            if policy[name] == "fp16":
                setattr(module, child_name, Fp16AttentionMatmul(name, state, child.dh))
        else:
            _convert(child, f"{name}.", packed, policy, state)


def make_linear(name: str, packed: dict, policy: PrecisionPolicy, state: ExecState):
    prec = policy[name]
    try:
        if prec == "int8":
            return Int8Linear(name, state, packed[f"{name}.weight_int8"], packed[f"{name}.weight_scale"],
                              packed[f"{name}.bias"], packed[f"{name}.input_scale"], packed.get(f"{name}.input_smooth"))
        if prec == "int8w":
            return Int8WeightLinear(name, state, packed[f"{name}.weight_int8"], packed[f"{name}.weight_scale"], packed[f"{name}.bias"])
        w, b = packed[f"{name}.weight"], packed[f"{name}.bias"]
    except KeyError as e:
        raise ValueError(f"weights lack {e.args[0]} for the {prec} layer {name}") from None
    return Fp16Linear(name, state, w, b) if prec == "fp16" else Fp32Linear(name, state, w, b)


class DeployModel(SDDPlanner):
    """The deployable: the SDD Planner with its linear and attention-matmul modules swapped for
    the policy's INT8 / FP16 / FP32 deploy modules, and the DDIM timestep list it was calibrated
    for (`timesteps`; the planner samples over it)."""

    def __init__(self, skel: SDDPlanner, state: ExecState, timesteps: list[int], policy: PrecisionPolicy):
        nn.Module.__init__(self)
        self.cfg, self.normalizer, self.encoder, self.denoiser = skel.cfg, skel.normalizer, skel.encoder, skel.denoiser
        object.__setattr__(self, "state", state)
        self.timesteps = [int(t) for t in timesteps]
        self.policy = policy
        self._step_of = {t: i for i, t in enumerate(self.timesteps)}
        self._per_step = any(m.input_scale.numel() > 1 for m in self.modules() if isinstance(m, Int8Linear))

    @classmethod
    def from_packed(cls, cfg: ModelConfig, norm_stats: dict | None, packed: dict[str, torch.Tensor], policy: PrecisionPolicy,
                    timesteps: list[int], int8_kernel: str = "emulate", fp16: str = "emulate", observe: dict | None = None) -> "DeployModel":
        with torch.random.fork_rng(devices=[]):
            skel = SDDPlanner(cfg, norm_stats)
        policy.check_model(skel)
        lin = _linear_names(skel)
        own = {k: v for k, v in skel.state_dict().items() if k.rsplit(".", 1)[0] not in lin}
        missing = sorted(set(own) - set(packed))
        if missing:
            raise ValueError(f"weights lack {missing[:3]}")
        for k, v in own.items():
            if tuple(packed[k].shape) != tuple(v.shape):
                raise ValueError(f"tensor {k} has shape {list(packed[k].shape)}, the model expects {list(v.shape)}")
        skel.load_state_dict({k: packed[k].to(v.dtype) for k, v in own.items()}, strict=False)
        state = ExecState(int8_kernel, fp16)
        if observe:
            state.observers = observe
        _convert(skel.encoder, "encoder.", packed, policy, state)
        _convert(skel.denoiser, "denoiser.", packed, policy, state)
        return cls(skel, state, timesteps, policy).eval()

    def set_modes(self, int8_kernel: str, fp16: str) -> "DeployModel":
        self.state.set_modes(int8_kernel, fp16)
        return self

    def encode(self, batch: dict[str, torch.Tensor], style: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        self.state.step = -1
        return super().encode(batch, style)

    def prepare(self, cond: dict[str, torch.Tensor], k: int) -> dict:
        self.state.step = -1
        return super().prepare(cond, k)

    def step_index(self, t: int) -> int:
        i = self._step_of.get(int(t))
        if i is None:
            if self._per_step:
                raise ValueError(f"timestep {int(t)} is not one of the deployable's DDIM timesteps {self.timesteps}")
            return 0
        return i

    def eps(self, x_t: torch.Tensor, t: torch.Tensor, prep: dict, step: int | torch.Tensor | None = None) -> torch.Tensor:
        """`step`: the index of t in `timesteps` (an int or a 0-d tensor, what a captured graph
        passes); looked up from t when None."""
        self.state.step = self.step_index(int(t.reshape(-1)[0])) if step is None else step
        try:
            return self.denoiser.step(x_t, t, prep)
        finally:
            self.state.step = -1        # outside the denoising loop (the encoder and prepare run at -1)
