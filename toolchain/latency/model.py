"""The latency model: trace a module's execution into aten ops, price each op on a hardware
profile with a roofline, sum per stage.

Tracing (`trace`): a `TorchDispatchMode` sees every aten op the real execution runs; module hooks
keep the stack of modules, so each op knows the layer it belongs to and, through the deployable's
layers (`precision` attributes) or a precision map, the precision it runs at; the planner's
`stage` hook tags each op with its Table VI stage. Views (an output sharing its input's storage)
launch no kernel and move no data; on a CPU they still pay the per-op dispatch.

Pricing (`price`), per op:
    t = launch + max(FLOPs / (peak(precision) x efficiency), bytes / (bandwidth x achievable))
FLOPs: 2 M K N for matrix products (mm, addmm, bmm, baddbmm, _int_mm), one per output element
otherwise. Bytes: inputs read + output written, at the op's precision (1 byte for INT8 matrix
products, 2 for FP16, 4 for FP32; integer and boolean tensors at their own size).
Fusion assumptions, stated: on a GPU target (TensorRT-class runtime) pointwise ops fuse into the
kernel before them (no launch, no memory traffic of their own); matrix products, reductions
(softmax, LayerNorm, sums, maxima) and data movement (cat, index, gather, copies) are kernels.
Launch: per kernel, eager or with CUDA graphs (the profile's `[launch]`). On a CPU (the host
profile, and the CPU-side stages of a target) nothing fuses and every op pays the per-op dispatch
cost (`autograd_op_us` for ops autograd records or replays, the guidance's gradient); compute runs at the measured throughput of the op's dtype (FP16 layers the host runs in
FP32 are priced at FP32: the precision that actually ran).
Placement on a target: `input` and `selection` run on its CPU (one core), `encoder` and
`denoise` on its GPU (`STAGE_DEVICE`).
"""

from __future__ import annotations

import contextlib
from collections import defaultdict
from dataclasses import dataclass, field

import torch
import torch.utils._pytree as pytree
from torch.utils._python_dispatch import TorchDispatchMode

from toolchain.latency.profiles import Profile

aten = torch.ops.aten
GEMMS = {aten.mm.default: "mm", aten.addmm.default: "addmm", aten.bmm.default: "bmm", aten.baddbmm.default: "baddbmm",
         aten._int_mm.default: "int_mm"}
REDUCTIONS = ("softmax", "_softmax", "layer_norm", "native_layer_norm", "sum", "mean", "amax", "amin", "max", "min", "argmin",
              "argmax", "norm", "linalg_vector_norm", "cumsum", "cumprod", "sort", "topk", "std", "var", "all", "any")
MOVES = ("cat", "stack", "index", "gather", "scatter", "index_select", "copy_", "_to_copy", "clone", "repeat",
         "repeat_interleave", "masked_select", "nonzero", "searchsorted", "embedding", "constant_pad_nd", "flip",
         "roll", "contiguous", "cdist", "_cdist_forward", "_euclidean_dist", "randn", "normal_", "arange", "full", "zeros",
         "ones", "empty", "scalar_tensor", "fill_", "new_zeros", "new_full", "new_empty", "zeros_like", "ones_like",
         "full_like", "empty_like", "_local_scalar_dense", "lift_fresh")
STAGE_DEVICE = {"input": "cpu", "encoder": "gpu", "denoise": "gpu", "selection": "cpu"}
BYTES = {"int8": 1, "fp16": 2, "fp32": 4}


@dataclass
class Op:
    name: str
    kind: str            # gemm | reduction | move | pointwise | view
    flops: float
    bytes_in: float      # at the traced dtypes
    bytes_out: float
    precision: str       # int8 | fp16 | fp32 (the matrix precision or the scope's)
    stage: str
    layer: str
    float_fraction: float = 1.0   # share of the bytes that are floating point (rescaled by precision)
    autograd: bool = False        # recorded by autograd (grad mode on) or replayed in a backward pass
    sig: int = -1                 # index of its signature in `Trace.samples` (when the trace keeps inputs)
    program: str = ""             # the compiled program call it runs inside ("step#3"), "" outside any


def _tensors(x):
    if isinstance(x, torch.Tensor):
        yield x
    elif isinstance(x, (list, tuple)):
        for v in x:
            yield from _tensors(v)
    elif isinstance(x, dict):
        for v in x.values():
            yield from _tensors(v)


def _kind(func) -> str:
    if func in GEMMS:
        return "gemm"
    base = func._overloadpacket.__name__
    if base in REDUCTIONS:
        return "reduction"
    if base in MOVES:
        return "move"
    return "pointwise"


def _gemm_flops(func, args, out) -> float:
    name = GEMMS[func]
    a = args[0] if name in ("mm", "int_mm", "bmm") else args[1]     # addmm / baddbmm: (input, a, b)
    return 2.0 * out.numel() * a.shape[-1]


def _signature(x):
    if isinstance(x, torch.Tensor):
        return ("T", tuple(x.shape), tuple(x.stride()), x.storage_offset(), str(x.dtype), x.device.type)
    if isinstance(x, (list, tuple)):
        return tuple(_signature(v) for v in x)
    if isinstance(x, dict):
        return tuple((k, _signature(v)) for k, v in sorted(x.items()))
    return repr(x)


def _copy(x):
    """A copy with the same storage layout (strides, offset, overlap of expanded tensors)."""
    if isinstance(x, torch.Tensor):
        st = x.untyped_storage()
        if st.nbytes() > MAX_SAMPLE_BYTES:
            raise ValueError("too large to keep")
        return torch.empty(0, dtype=x.dtype, device=x.device).set_(st.clone(), x.storage_offset(), x.size(), x.stride())
    if isinstance(x, (list, tuple)):
        return type(x)(_copy(v) for v in x)
    if isinstance(x, dict):
        return {k: _copy(v) for k, v in x.items()}
    return x


MAX_SAMPLE_BYTES = 64 << 20


class _Tracer(TorchDispatchMode):
    def __init__(self, scope, keep_inputs: bool = False):
        super().__init__()
        self.scope = scope
        self.ops: list[Op] = []
        self.keep = keep_inputs
        self.sig_index: dict = {}
        self.samples: list = []      # per signature: (func, args, kwargs) copies of the first call's inputs, or None

    def _sample(self, func, args, kwargs) -> int:
        key = (func, _signature(args), _signature(kwargs))
        i = self.sig_index.get(key)
        if i is None:
            try:
                sample = (func, _copy(args), _copy(kwargs))
            except (ValueError, RuntimeError):
                sample = None
            i = self.sig_index[key] = len(self.samples)
            self.samples.append(sample)
        return i

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        sig = self._sample(func, args, kwargs) if self.keep else -1     # before the call: in-place ops change inputs
        out = func(*args, **kwargs)
        ins = list(_tensors(args)) + list(_tensors(kwargs))
        outs = list(_tensors(out))
        view = False
        if outs and ins:
            ptrs = {t.untyped_storage().data_ptr() for t in ins if t.device.type != "meta"}
            view = all(o.untyped_storage().data_ptr() in ptrs for o in outs) and func._overloadpacket.__name__[-1] != "_"
        kind = "view" if view else _kind(func)     # a view: no kernel, no traffic (a CPU still dispatches it)
        flops = _gemm_flops(func, args, outs[0]) if kind == "gemm" else 0.0 if view else float(sum(o.numel() for o in outs))
        b_in = 0.0 if view else float(sum(t.numel() * t.element_size() for t in ins))
        b_out = 0.0 if view else float(sum(o.numel() * o.element_size() for o in outs))
        fl = [t for t in ins + outs if t.is_floating_point()]
        frac = (sum(t.numel() * t.element_size() for t in fl) / max(1.0, b_in + b_out))
        stage, layer, prec = self.scope.current(kind, func)
        grad = torch.is_grad_enabled() or torch._C._current_graph_task_id() != -1
        self.ops.append(Op(func._overloadpacket.__name__, kind, flops, b_in, b_out, prec, stage, layer, frac, grad, sig,
                           self.scope.program))
        return out


class _Scope:
    """Module stack and stage while tracing."""

    def __init__(self, default_precision: str, precision_map: dict | None):
        self.modules: list[tuple[str, torch.nn.Module]] = []
        self.stage = "all"
        self.program = ""
        self.calls: dict[str, int] = {}
        self.leaves: dict[str, int] = {}       # per program call: its input and output tensors
        self.default = default_precision
        self.map = precision_map or {}

    def current(self, kind, func) -> tuple[str, str, str]:
        layer = self.modules[-1][0] if self.modules else ""
        prec = self.default
        for name, m in reversed(self.modules):
            p = getattr(m, "precision", None)            # the deployable's linear layers
            if p is not None:
                prec = p
                break
            mp = getattr(m, "matmul_precision", None)    # the deployable's attention matmuls
            if mp is not None and kind in ("gemm", "reduction"):
                prec = mp
                break
            if name in self.map:
                prec = self.map[name]
                break
        if prec == "int8" and kind != "gemm":
            prec = "fp16" if self.default == "fp16" else "fp32"    # quantize / rescale around an INT8 product
        return self.stage, layer, prec


@dataclass
class Trace:
    ops: list[Op] = field(default_factory=list)
    samples: list = field(default_factory=list)    # with keep_inputs: per op signature, copies of its inputs
    scope: object = None

    def programs(self, fns: dict) -> dict:
        """`fns` (name -> callable) wrapped so the ops each call runs are tagged with the call
        ("step#0", "step#1", ...): what a compiled runtime runs as one program call
        (`toolchain.latency.compiled`). Ops outside every call stay untagged (eager glue)."""
        scope = self.scope

        def wrap(name, fn):
            def call(*a, **k):
                n = scope.calls.get(name, 0)
                scope.calls[name] = n + 1
                prev, scope.program = scope.program, f"{name}#{n}"
                try:
                    out = fn(*a, **k)
                finally:
                    scope.program = prev
                scope.leaves[f"{name}#{n}"] = sum(torch.is_tensor(v) for v in pytree.tree_leaves((a, k, out)))
                return out
            return call
        return {k: wrap(k, f) for k, f in fns.items()}

    def stages(self) -> list[str]:
        seen = []
        for o in self.ops:
            if o.stage not in seen:
                seen.append(o.stage)
        return seen


@contextlib.contextmanager
def tracing(modules: list[torch.nn.Module], default_precision: str = "fp32", precision_map: dict | None = None,
            keep_inputs: bool = False):
    """Trace everything run inside; yields (trace, stage) where `stage(name)` is a context manager.
    `keep_inputs` keeps a copy of the inputs of each distinct op signature (shapes, strides, dtypes,
    arguments) so `toolchain.latency.replay` can time the op in isolation."""
    scope = _Scope(default_precision, precision_map)
    handles = []

    def pop(mod, a, o):
        scope.modules.pop()          # (returns None: a forward hook's return value would replace the output)

    for root in modules:
        for name, m in root.named_modules():
            label = getattr(m, "name", None) or name
            handles.append(m.register_forward_pre_hook(lambda mod, a, label=label: scope.modules.append((label, mod)) and None))
            handles.append(m.register_forward_hook(pop))

    @contextlib.contextmanager
    def stage(name: str):
        prev, scope.stage = scope.stage, name
        try:
            yield
        finally:
            scope.stage = prev

    tracer = _Tracer(scope, keep_inputs)
    trace = Trace(tracer.ops, tracer.samples, scope)
    try:
        with tracer:
            yield trace, stage
    finally:
        for h in handles:
            h.remove()


def op_time(op: Op, profile: Profile, device: str, cuda_graphs: bool = False, host_dtype_of=None) -> float:
    """Seconds for one op on `device` ('gpu' or 'cpu') of `profile`."""
    if device == "gpu":
        if op.kind in ("pointwise", "view"):
            return 0.0                                   # fused into the kernel before it / no kernel at all
        scale = BYTES[op.precision] / 4.0
        nbytes = (op.bytes_in + op.bytes_out) * (op.float_fraction * scale + (1 - op.float_fraction))
        peak = profile.peak_ops(op.precision) if op.kind == "gemm" else profile.get("compute", "fp32_tflops") * 1e12
        return profile.launch_s(cuda_graphs) + max(op.flops / peak, nbytes / profile.bandwidth)
    # CPU: every op dispatches; compute at the throughput of the dtype that actually ran
    nbytes = op.bytes_in + op.bytes_out
    if profile.device == "cpu":                          # the host profile: measured throughputs
        prec = op.precision if op.kind == "gemm" and op.name == "int_mm" else "fp32"
        if op.kind == "gemm":
            rate = profile.peak_ops(prec)
        else:                                            # elementwise: measured elements / s (one "flop" per element)
            rate = profile.values["cpu"].get("elementwise_gelems", profile.get("compute", "fp32_tflops") * 1e3) * 1e9
        bw = profile.bandwidth
    else:                                                # a target's CPU cores (one core for a stage)
        rate = profile.get("cpu", "gflops_per_core") * 1e9
        bw = profile.bandwidth
    cpu = profile.values["cpu"]
    dispatch = cpu.get("autograd_op_us", cpu["op_dispatch_us"]) if op.autograd else cpu["op_dispatch_us"]
    return dispatch * 1e-6 + max(op.flops / rate, nbytes / bw)


def price(trace: Trace, profile: Profile, cuda_graphs: bool = False, placement: dict | None = None) -> dict:
    """Per-stage predicted seconds, op counts and the slowest ops."""
    placement = dict(STAGE_DEVICE, **(placement or {}))
    out = defaultdict(lambda: {"s": 0.0, "ops": 0, "kernels": 0, "gemm_s": 0.0})
    for op in trace.ops:
        dev = "cpu" if profile.device == "cpu" else placement.get(op.stage, "gpu")
        t = op_time(op, profile, dev, cuda_graphs)
        st = out[op.stage]
        st["s"] += t
        st["ops"] += 1
        st["kernels"] += int(t > 0)
        if op.kind == "gemm":
            st["gemm_s"] += t
    stages = {k: {"ms": round(v["s"] * 1e3, 4), "ops": v["ops"], "kernels": v["kernels"], "gemm_ms": round(v["gemm_s"] * 1e3, 4),
                  "device": "cpu" if profile.device == "cpu" else placement.get(k, "gpu")} for k, v in out.items()}
    return {"profile": profile.name, "cuda_graphs": cuda_graphs, "stages": stages,
            "total_ms": round(sum(v["ms"] for v in stages.values()), 4)}


def predict(fn, modules: list[torch.nn.Module], profile: Profile, precision_map: dict | None = None,
            default_precision: str = "fp32", cuda_graphs: bool = False) -> dict:
    """Predict any callable's latency: `fn(stage)` runs the work (calling `stage(name)` around
    parts it wants reported separately; untagged work lands in stage 'all'); `modules` are hooked
    for layer names and precisions; `precision_map` maps module names to int8 | fp16 | fp32."""
    with torch.no_grad(), tracing(modules, default_precision, precision_map) as (trace, stage):
        fn(stage)
    return price(trace, profile, cuda_graphs)
