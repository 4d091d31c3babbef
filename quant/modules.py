"""The deployable's layers: INT8, FP16 and FP32 linear layers and an attention block whose matmuls
run at a chosen precision, all reading one shared execution state.

Two execution paths for INT8 layers, chosen by `ExecState.int8_kernel`:
    emulate  q = clamp(round(x / s_x), -128, 127); y = b + (q @ W_q^T) * (s_x s_w), with the integer
             product computed in float32. Every partial sum is an integer below 2^24 for K <= 1024
             inputs (128 * 127 * 1024 < 2^24), so float32 holds it exactly: the emulation is
             bit-exact integer arithmetic, whatever the summation order.
    int      the same q cast to int8 and multiplied by the int8 weights with `torch._int_mm`
             (int32 accumulation), then the same rescale. The two paths agree to the last bit of
             the integer product; the rescale is the same float32 expression.
FP16 layers, by `ExecState.fp16`:
    emulate  inputs, weights and outputs rounded to FP16, products accumulated in FP32 (what FP16
             tensor cores do); used for fidelity on any device
    fp32     FP32 arithmetic on the FP16-stored weights: what runs for host latency on a CPU with no
             fast FP16 matrix kernel (this one: FP16 GEMM measured slower than FP32)
    native   real FP16 matmuls (CUDA)
`ExecState.calls` counts, per layer, which kernel ran, so a test can check that no INT8 kernel
ran for a layer the policy keeps in FP16.
"""

from __future__ import annotations

import math
from collections import defaultdict

import torch
from torch import nn
from torch.nn import functional as F

from teacher.attention import NEG
from quant.fakequant import ACT_QMAX, ACT_QMIN, quantize, round_fp16

INT8_KERNELS = ("emulate", "int")
FP16_MODES = ("emulate", "fp32", "native")
EXACT_K = 1024   # inputs per output up to which float32 holds the integer product exactly


class ExecState:
    """Mutable run-time state shared by the deployable's layers (not part of the weights)."""

    def __init__(self, int8_kernel: str = "emulate", fp16: str = "emulate"):
        self.set_modes(int8_kernel, fp16)
        self.step: int | torch.Tensor = -1          # DDIM step index; -1 outside the denoising loop
        self.observers: dict | None = None          # name -> ActivationObserver while calibrating
        self.observe_smooth: dict = {}              # name -> SmoothQuant factors the observed input is divided by
        self.calls: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.count_calls = True

    def set_modes(self, int8_kernel: str, fp16: str) -> None:
        if int8_kernel not in INT8_KERNELS:
            raise ValueError(f"int8 kernel must be one of {INT8_KERNELS}")
        if fp16 not in FP16_MODES:
            raise ValueError(f"fp16 mode must be one of {FP16_MODES}")
        self.int8_kernel, self.fp16 = int8_kernel, fp16

    def record(self, name: str, kernel: str) -> None:
        if self.count_calls:
            self.calls[name][kernel] += 1


class DeployLinear(nn.Module):
    precision = "fp32"

    def __init__(self, name: str, state: ExecState, in_features: int, out_features: int):
        super().__init__()
        self.name, self.in_features, self.out_features = name, in_features, out_features
        object.__setattr__(self, "state", state)        # shared, not a submodule


class Fp32Linear(DeployLinear):
    def __init__(self, name, state, weight: torch.Tensor, bias: torch.Tensor):
        super().__init__(name, state, weight.shape[1], weight.shape[0])
        self.register_buffer("weight", weight.float().contiguous())
        self.register_buffer("bias", bias.float().contiguous())

    def forward(self, x):
        obs = self.state.observers
        if obs is not None and self.name in obs:
            smooth = self.state.observe_smooth.get(self.name)
            obs[self.name].observe(x if smooth is None else x / smooth, int(self.state.step))
        self.state.record(self.name, "fp32")
        return F.linear(x, self.weight, self.bias)


class Fp16Linear(DeployLinear):
    precision = "fp16"

    def __init__(self, name, state, weight: torch.Tensor, bias: torch.Tensor):
        super().__init__(name, state, weight.shape[1], weight.shape[0])
        self.register_buffer("weight", weight.to(torch.float16).contiguous())
        self.register_buffer("bias", bias.to(torch.float16).contiguous())
        self._w32 = self._b32 = None

    def _f32(self):
        if self._w32 is None or self._w32.device != self.weight.device:
            self._w32, self._b32 = self.weight.float(), self.bias.float()
        return self._w32, self._b32

    def _apply(self, fn, recurse=True):
        self._w32 = self._b32 = None
        return super()._apply(fn, recurse)

    def forward(self, x):
        mode = self.state.fp16
        if mode == "native" and x.is_cuda:
            self.state.record(self.name, "fp16")
            return F.linear(x.half(), self.weight, self.bias).float()
        w, b = self._f32()
        if mode == "emulate":
            self.state.record(self.name, "fp16-emulated")
            return round_fp16(F.linear(round_fp16(x), w, b))
        self.state.record(self.name, "fp32-on-fp16-weights")
        return F.linear(x, w, b)


class Int8Linear(DeployLinear):
    """Static symmetric INT8: per-output-channel weight scales, a per-tensor input scale (one, or
    one per DDIM step, indexed by `ExecState.step`)."""

    precision = "int8"

    def __init__(self, name, state, weight_int8: torch.Tensor, weight_scale: torch.Tensor, bias: torch.Tensor,
                 input_scale: torch.Tensor, input_smooth: torch.Tensor | None = None):
        super().__init__(name, state, weight_int8.shape[1], weight_int8.shape[0])
        if weight_int8.dtype != torch.int8:
            raise ValueError(f"{name}: INT8 weights must be int8, got {weight_int8.dtype}")
        if weight_int8.shape[1] > EXACT_K:
            raise ValueError(f"{name}: {weight_int8.shape[1]} inputs exceed the exact-emulation limit {EXACT_K}")
        self.register_buffer("weight_int8", weight_int8.contiguous())
        self.register_buffer("weight_scale", weight_scale.float().contiguous())
        self.register_buffer("bias", bias.float().contiguous())
        self.register_buffer("input_scale", input_scale.float().reshape(-1).contiguous())
        # SmoothQuant factors (None: no smoothing): the input is divided per channel before
        # quantization (on the target this folds into the preceding normalisation / modulation),
        # exactly as the calibration observer divided it
        self.register_buffer("input_smooth", None if input_smooth is None else input_smooth.float().contiguous())
        self._wf = self._rescale = None

    def _apply(self, fn, recurse=True):
        self._wf = self._rescale = None
        return super()._apply(fn, recurse)

    def _scale(self) -> torch.Tensor:
        s = self.input_scale
        return s[self.state.step] if s.numel() > 1 else s[0]

    def _derived(self):
        """The step's input scale s and output rescale (s s_w), the latter computed once."""
        if self._rescale is None or self._rescale.device != self.input_scale.device:
            self._rescale = self.input_scale[:, None] * self.weight_scale[None]
        i = self.state.step if self.input_scale.numel() > 1 else 0
        return self.input_scale[i], self._rescale[i]

    def forward(self, x):
        # the one quantization expression (quant.fakequant.quantize), in both the integer and the emulated path
        s, rescale = self._derived()
        q = quantize(x if self.input_smooth is None else x / self.input_smooth, s, ACT_QMIN, ACT_QMAX)
        if self.state.int8_kernel == "int" and _int_mm_ok(q, self.out_features):
            self.state.record(self.name, "int8")
            lead = q.shape[:-1]
            acc = torch._int_mm(q.reshape(-1, self.in_features).to(torch.int8), self.weight_int8.t())
            return torch.addcmul(self.bias, acc.to(torch.float32), rescale).reshape(*lead, self.out_features)
        self.state.record(self.name, "int8-emulated")
        if self._wf is None:
            self._wf = self.weight_int8.to(torch.float32)
        return torch.addcmul(self.bias, F.linear(q, self._wf), rescale)


def _int_mm_ok(q: torch.Tensor, n: int) -> bool:
    """torch._int_mm runs any shape on the CPU; CUDA needs more than 16 rows and K, N multiples of 8."""
    if not q.is_cuda:
        return True
    return q.numel() // q.shape[-1] > 16 and q.shape[-1] % 8 == 0 and n % 8 == 0


class DeployAttention(nn.Module):
    """MultiHeadAttention (teacher/attention.py) with its projections as deploy layers, the two
    matmuls and the softmax at the policy's precision, and two deployment forms:
    precomputed keys/values (`kv`, for cross-attention to z_style, computed once per planning call)
    and `groups` (K candidates of one scene share one set of keys: no K-fold copies of z_style)."""

    def __init__(self, name: str, state: ExecState, heads: int, dim: int, q_proj, k_proj, v_proj, out_proj, matmul: str):
        super().__init__()
        self.name, self.heads, self.dim, self.dh = name, heads, dim, dim // heads
        object.__setattr__(self, "state", state)
        self.q_proj, self.k_proj, self.v_proj, self.out_proj = q_proj, k_proj, v_proj, out_proj
        self.matmul_precision = matmul

    def _r(self, x):
        return round_fp16(x) if self.matmul_precision == "fp16" and self.state.fp16 == "emulate" else x

    def _split(self, x):
        B, L, _ = x.shape
        return x.view(B, L, self.heads, self.dh).transpose(1, 2)

    def project_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._split(self.k_proj(context)), self._split(self.v_proj(context))

    def forward(self, x, context=None, key_valid=None, bias=None, scores_override=None, kv=None, key_bias=None, groups: int = 1):
        r = self._r
        emulated = self.matmul_precision == "fp16" and self.state.fp16 == "emulate"
        self.state.record(f"{self.name}.matmul", "fp16-emulated" if emulated else "fp32")
        q = self._split(self.q_proj(x))
        if kv is None:
            ctx = x if context is None else context
            k, v = self.project_kv(ctx)
        else:
            k, v = kv
        BG, H, Lq, dh = q.shape
        if groups > 1:                                   # (B*G, H, Lq, dh) -> (B, H, G*Lq, dh)
            q = q.view(BG // groups, groups, H, Lq, dh).transpose(1, 2).reshape(BG // groups, H, groups * Lq, dh)
        if scores_override is None:
            scores = r(torch.matmul(r(q), r(k).transpose(-1, -2)) / math.sqrt(self.dh))
        else:
            scores = scores_override.expand(q.shape[0], self.heads, q.shape[2], k.shape[2])
        if bias is not None:
            scores = scores + bias
        if key_valid is not None:
            scores = scores.masked_fill(~key_valid[:, None, None, :], NEG)
        if key_bias is not None:
            scores = scores + key_bias
        attn = r(torch.softmax(scores, dim=-1))
        out = r(torch.matmul(attn, r(v)))
        if groups > 1:                                   # (B, H, G*Lq, dh) -> (B*G, Lq, D)
            out = out.view(BG // groups, H, groups, Lq, dh).permute(0, 2, 3, 1, 4).reshape(BG, Lq, self.dim)
        else:
            out = out.transpose(1, 2).reshape(BG, Lq, self.dim)
        return self.out_proj(out)
