"""The deployable's layers: INT8, weight-only INT8, FP16 and FP32 linear layers and an attention block whose matmuls
run at a chosen precision (`Fp16AttentionMatmul`), all reading one shared execution state. They
replace the full-precision model's `nn.Linear` and `AttentionMatmul` modules in place
(quant/deploy.py): the deployable runs the teacher's and student's forward, not a copy of it.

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

from quant.fakequant import ACT_QMAX, ACT_QMIN, dequantize, quantize, round_fp16

INT8_KERNELS = ("emulate", "int")
FP16_MODES = ("emulate", "fp32", "native")
EXACT_K = 1024   # inputs per output up to which float32 holds the integer product exactly


def _int_counts() -> defaultdict:
    return defaultdict(int)       # module-level (not a lambda): the state pickles to a build worker


class ExecState:
    """Mutable run-time state shared by the deployable's layers (not part of the weights)."""

    def __init__(self, int8_kernel: str = "emulate", fp16: str = "emulate"):
        self.set_modes(int8_kernel, fp16)
        self.step: int | torch.Tensor = -1          # DDIM step index (an int, or a 0-d tensor in a captured graph);
                                                    # -1 outside the denoising loop
        self.observers: dict | None = None          # name -> ActivationObserver while calibrating
        self.observe_smooth: dict = {}              # name -> SmoothQuant factors the observed input is divided by
        self.calls: dict[str, dict[str, int]] = defaultdict(_int_counts)
        self.count_calls = True

    def set_modes(self, int8_kernel: str, fp16: str) -> None:
        if int8_kernel not in INT8_KERNELS:
            raise ValueError(f"int8 kernel must be one of {INT8_KERNELS}")
        if fp16 not in FP16_MODES:
            raise ValueError(f"fp16 mode must be one of {FP16_MODES}")
        self.int8_kernel, self.fp16 = int8_kernel, fp16

    def record(self, name: str, kernel: str) -> None:
        if self.count_calls and not torch.compiler.is_compiling():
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
        # the FP32 values of the FP16-stored weights, made once (not part of the artifact's tensors)
        self.register_buffer("weight_f32", self.weight.float(), persistent=False)
        self.register_buffer("bias_f32", self.bias.float(), persistent=False)

    def forward(self, x):
        mode = self.state.fp16
        if mode == "native" and x.is_cuda:
            self.state.record(self.name, "fp16")
            return F.linear(x.half(), self.weight, self.bias).float()
        w, b = self.weight_f32, self.bias_f32
        if mode == "emulate":
            self.state.record(self.name, "fp16-emulated")
            return round_fp16(F.linear(round_fp16(x), w, b))
        self.state.record(self.name, "fp32-on-fp16-weights")
        return F.linear(x, w, b)


class Int8WeightLinear(Fp16Linear):
    """Weight-only INT8 (the policy's `int8w`): the weights stored as int8 with a per-output-channel
    scale, dequantized once when the layer is built to the FP16 weights it computes with (as
    Fp16Linear, in every FP16 mode): half the FP16 storage, no activation quantization, so the
    error is the weights' rounding alone (at most s_w / 2 per weight)."""

    def __init__(self, name, state, weight_int8: torch.Tensor, weight_scale: torch.Tensor, bias: torch.Tensor):
        if weight_int8.dtype != torch.int8:
            raise ValueError(f"{name}: weight-only INT8 weights must be int8, got {weight_int8.dtype}")
        if weight_scale.shape != (weight_int8.shape[0],):
            raise ValueError(f"{name}: {tuple(weight_scale.shape)} weight scales for {weight_int8.shape[0]} output channels")
        super().__init__(name, state, dequantize(weight_int8, weight_scale.float()[:, None]), bias)
        self.register_buffer("weight_int8", weight_int8.contiguous())
        self.register_buffer("weight_scale", weight_scale.float().contiguous())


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
        # derived once (not part of the artifact's tensors): the output rescale s_x s_w per step and
        # the integer weights as float32 for the emulated path
        self.register_buffer("rescale", self.input_scale[:, None] * self.weight_scale[None], persistent=False)
        self.register_buffer("weight_f32", self.weight_int8.to(torch.float32), persistent=False)

    def _derived(self):
        """The step's input scale s and output rescale (s s_w): one per DDIM step (indexed by
        `ExecState.step`, an int or a 0-d tensor) or one for all steps."""
        i = 0 if self.input_scale.numel() == 1 else self.state.step
        return self.input_scale[i], self.rescale[i]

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
        return torch.addcmul(self.bias, F.linear(q, self.weight_f32), rescale)


def _int_mm_ok(q: torch.Tensor, n: int) -> bool:
    """torch._int_mm runs any shape on the CPU; CUDA needs more than 16 rows and K, N multiples of 8."""
    if not q.is_cuda:
        return True
    return q.numel() // q.shape[-1] > 16 and q.shape[-1] % 8 == 0 and n % 8 == 0


class Fp16AttentionMatmul(nn.Module):
    """teacher.attention.AttentionMatmul at FP16 (the policy's `<attention>.matmul` entry): under
    `ExecState.fp16 == "emulate"` its inputs, scores, softmax and output are rounded to FP16 (FP32
    accumulation); otherwise it computes in FP32, as the reference module does."""

    precision = "fp16"

    def __init__(self, name: str, state: ExecState, dh: int):
        super().__init__()
        self.name, self.dh = name, dh
        object.__setattr__(self, "state", state)

    def forward(self, q, k, v, bias=None, scores_override=None):
        emulate = self.state.fp16 == "emulate"
        self.state.record(self.name, "fp16-emulated" if emulate else "fp32")
        r = round_fp16 if emulate else (lambda x: x)
        if scores_override is None:
            scores = r(torch.matmul(r(q), r(k).transpose(-1, -2)) / math.sqrt(self.dh))
        else:
            scores = scores_override.expand(q.shape[0], q.shape[1], q.shape[2], k.shape[2])
        if bias is not None:
            scores = scores + bias
        return r(torch.matmul(r(torch.softmax(scores, dim=-1)), r(v)))
