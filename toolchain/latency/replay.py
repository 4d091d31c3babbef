"""Host pricing by op replay: the second host model, beside the roofline.

The roofline prices an op from its FLOPs and bytes at the host's measured matmul and elementwise
rates. On a CPU that misses most of eager PyTorch's cost for small tensors: the kernels' speed
depends on the shape far more than on the byte count (measured on this 2-core VM: a norm over a
last dimension of 2 on 51,200 elements takes ~700 us, 13 ns per element, while `exp` on 40,960
contiguous elements takes ~11 us). So the host is also priced by replay:

    t(trace) = sum over ops of  t_replay(signature)  +  glue(autograd?)      (views: view_us each)

`t_replay` is the median time of the op run in isolation on this machine with a copy of the inputs
it had in the trace (same shapes, strides, dtypes, arguments), one thread, so what it measures is
the kernel plus its dispatch from Python. `glue` is a per-op constant for what a real run pays
between ops (Python, module calls, hooks, the autograd engine), minus the replay's own call cost:
it is calibrated by `sddt profile calibrate` on a held-out eager workload (`host.glue_workload`,
not the planner) as (measured time - replay sum) / ops, once without gradients and once for a
forward + backward pass, and stored in the host profile (`[cpu] glue_us`, `glue_autograd_us`; signed:
a replayed call from Python can cost more than the same op dispatched natively). Views launch no
kernel; replaying one would time only the replay's call, so each is priced at `view_us`, the
measured cost of a view called natively (transpose, select, unsqueeze, view).
Ops whose inputs could not be kept (storage over 64 MB) fall back to the roofline price.
"""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np
import torch

from toolchain.latency.model import Trace, op_time
from toolchain.latency.profiles import Profile


def _median_call(fn, budget_s: float, max_reps: int, clock=time.perf_counter) -> float:
    fn()
    fn()                                   # warm-up: allocator, caches
    ts = []
    spent = 0.0
    while len(ts) < max_reps and (len(ts) < 5 or spent < budget_s):
        t0 = clock()
        fn()
        dt = clock() - t0
        ts.append(dt)
        spent += dt
    return float(np.median(ts))


def measure_ops(trace: Trace, budget_s: float = 0.02, max_reps: int = 25) -> list[float | None]:
    """Seconds per op signature, each replayed in isolation (None where it cannot be)."""
    out: list[float | None] = []
    with torch.no_grad():
        for sample in trace.samples:
            if sample is None:
                out.append(None)
                continue
            func, args, kwargs = sample
            try:
                out.append(_median_call(lambda: func(*args, **kwargs), budget_s, max_reps))
            except Exception:              # an op that cannot run again on copies: priced by the roofline
                out.append(None)
    return out


def eager_op_time(op, table: list[float | None], profile: Profile) -> tuple[float, bool, float]:
    """(seconds, replayed?, glue seconds) of one eagerly dispatched op: its replayed time plus the
    calibrated glue; a view at `view_us`; an op that could not be replayed at its roofline price."""
    cpu = profile.values["cpu"]
    if op.kind == "view" and "view_us" in cpu:
        return cpu["view_us"] * 1e-6, True, 0.0   # no kernel: a replayed view would measure only the replay's own call
    t = table[op.sig] if 0 <= op.sig < len(table) else None
    if t is None:
        return op_time(op, profile, "cpu"), False, 0.0
    g = (cpu.get("glue_autograd_us", cpu.get("glue_us", 0.0)) if op.autograd else cpu.get("glue_us", 0.0)) * 1e-6
    return max(0.0, t + g), True, g


def price_replay(trace: Trace, profile: Profile, table: list[float | None] | None = None) -> dict:
    """Per-stage predicted seconds from replayed op times plus the calibrated glue; the same shape
    of result as `model.price`."""
    if profile.device != "cpu":
        raise ValueError("replay pricing measures the machine it runs on: use the host profile")
    table = measure_ops(trace) if table is None else table
    out = defaultdict(lambda: {"s": 0.0, "ops": 0, "replayed": 0, "gemm_s": 0.0, "glue_s": 0.0})
    for op in trace.ops:
        t, replayed, glue = eager_op_time(op, table, profile)
        st = out[op.stage]
        st["s"] += t
        st["ops"] += 1
        st["replayed"] += int(replayed)
        st["glue_s"] += glue
        if op.kind == "gemm":
            st["gemm_s"] += t
    stages = {k: {"ms": round(v["s"] * 1e3, 4), "ops": v["ops"], "replayed": v["replayed"], "gemm_ms": round(v["gemm_s"] * 1e3, 4),
                  "glue_ms": round(v["glue_s"] * 1e3, 4), "device": "cpu"} for k, v in out.items()}
    return {"profile": profile.name, "method": "replay", "signatures": len(trace.samples), "stages": stages,
            "total_ms": round(sum(v["ms"] for v in stages.values()), 4)}
