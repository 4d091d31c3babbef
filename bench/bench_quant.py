"""INT8 deployable vs FP32 on this CPU, side by side in one run (results on docs/results.md):

    python bench/bench_quant.py --artifact runs/default/deployable --student runs/default/stages/distill/out/model \
        --teacher runs/default/stages/teacher/out/model

1. One denoiser step (K = 16 candidates, 1 and 16 scenes): the FP32 student as trained; the FP32
   deployable graph (the same restructured step, every layer FP32: what the restructuring alone
   buys); the deployable with real INT8 kernels (torch._int_mm; FP16 layers run FP32 arithmetic on
   their FP16 weights, see docs/quantization.md); and its bit-exact emulation. Runs alternate so machine noise
   hits all alike; ratios are of medians.
2. One whole planning call for one scene (encoder once + 15 DDIM steps with guidance + selection):
   the deployable, the FP32 student with DDIM-15, and the teacher with DDPM-1000.
3. Sizes: the deployable's weights vs the FP32 student's.
4. One linear layer at the default student's and the paper's widths (2,560 rows: 16 scenes x 16
   candidates x 10 tokens): FP32 `F.linear`, the INT8 matrix product alone (`torch._int_mm`), and
   the whole INT8 layer (quantize the input, integer product, rescale + bias): where INT8 starts
   to pay on this CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from quant.artifact import load_artifact
from quant.deploy import DeployModel, pack
from quant.modules import ExecState, Int8Linear
from quant.policy import default_policy
from teacher.train import load_model
from toolchain.dataset.loader import DriveDataset
from toolchain.diffusion.samplers import SamplerSpec
from toolchain.diffusion.schedule import NoiseSchedule
from toolchain.planning.planner import Planner, PlannerConfig

MACHINE = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "torch": torch.__version__,
           "threads": torch.get_num_threads()}


def interleaved(fns: dict, repeats: int) -> dict:
    for f in fns.values():
        f()
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifact", default="runs/default/deployable")
    ap.add_argument("--student", default="runs/default/stages/distill/out/model")
    ap.add_argument("--teacher", default="runs/default/stages/teacher/out/model")
    ap.add_argument("--data", default="runs/default/stages/data/out/dataset")
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--plan-repeats", type=int, default=10)
    ap.add_argument("--ddpm-repeats", type=int, default=3)
    a = ap.parse_args()
    torch.set_grad_enabled(False)
    student, smeta = load_model(a.student)
    deploy, manifest = load_artifact(a.artifact, int8_kernel="int", fp16="fp32")
    emulated, _ = load_artifact(a.artifact, int8_kernel="emulate", fp16="emulate")
    for m in (deploy, emulated):
        m.state.count_calls = False
    fp32 = default_policy(student, all_fp32=True)
    graph32 = DeployModel.from_packed(student.cfg, smeta["normalization"], pack(student, fp32), fp32, deploy.timesteps)
    graph32.state.count_calls = False
    ds = DriveDataset(a.data, "val")
    K = 16
    t_mid = deploy.timesteps[len(deploy.timesteps) // 2]
    for scenes in (1, 16):
        b = ds.gather(np.arange(scenes))
        x = torch.randn(scenes * K, student.cfg.future, 2, generator=torch.Generator().manual_seed(0))
        t = torch.full((scenes * K,), t_mid, dtype=torch.long)
        conds = {n: m.prepare(m.encode(b), K) for n, m in
                 (("fp32_student", student), ("fp32_graph", graph32), ("int8", deploy), ("int8_emulated", emulated))}
        models = {"fp32_student": student, "fp32_graph": graph32, "int8": deploy, "int8_emulated": emulated}
        med = interleaved({n: (lambda m=m, c=conds[n]: m.eps(x, t, c)) for n, m in models.items()}, a.repeats)
        print(json.dumps({"bench": "denoiser_step", "scenes": scenes, "candidates": K,
                          **{f"{k}_ms_p50": round(1000 * v, 3) for k, v in med.items()},
                          "int8_vs_fp32_student": round(med["fp32_student"] / med["int8"], 2),
                          "int8_vs_fp32_same_graph": round(med["fp32_graph"] / med["int8"], 2),
                          "graph_alone": round(med["fp32_student"] / med["fp32_graph"], 2), "runs": a.repeats, **MACHINE}), flush=True)
    sched = NoiseSchedule()
    b = ds.gather(np.arange(1))
    ddim = PlannerConfig(num_candidates=K, sampler=SamplerSpec("ddim", 15))
    plans = {"deployable": Planner(deploy, sched, ddim), "fp32_student_ddim15": Planner(student, sched, ddim)}
    med = interleaved({n: (lambda p=p: p.plan(b, seed=0)) for n, p in plans.items()}, a.plan_repeats)
    row = {"bench": "plan_call", "scenes": 1, "candidates": K, **{f"{k}_ms_p50": round(1000 * v, 1) for k, v in med.items()},
           "student_over_deployable": round(med["fp32_student_ddim15"] / med["deployable"], 2)}
    if a.teacher and a.ddpm_repeats > 0:
        teacher, _ = load_model(a.teacher)
        tp = Planner(teacher, sched, PlannerConfig(num_candidates=K, sampler=SamplerSpec("ddpm", 1000)))
        tmed = interleaved({"teacher": lambda: tp.plan(b, seed=0)}, a.ddpm_repeats)["teacher"]
        row.update({"teacher_ddpm1000_ms_p50": round(1000 * tmed, 1), "teacher_ddpm1000_over_deployable": round(tmed / med["deployable"], 1),
                    "teacher_runs": a.ddpm_repeats})
    print(json.dumps(dict(row, runs=a.plan_repeats, **MACHINE)), flush=True)
    sfile = os.path.join(a.student, "model.safetensors")
    wfile = os.path.join(a.artifact, "weights.safetensors")
    print(json.dumps({"bench": "size", "fp32_student_weights_bytes": os.path.getsize(sfile), "deployable_weights_bytes": os.path.getsize(wfile),
                      "ratio": round(os.path.getsize(sfile) / os.path.getsize(wfile), 2),
                      "artifact_dir_bytes": sum(os.path.getsize(os.path.join(a.artifact, f)) for f in os.listdir(a.artifact)),
                      "int8_linear_layers": sum(1 for v in manifest["policy"].values() if v["precision"] == "int8")}))

    layer_sweep(a.repeats)


def layer_sweep(repeats: int) -> None:
    g = torch.Generator().manual_seed(0)
    state = ExecState("int", "fp32")
    state.count_calls = False
    for k, n, width in ((32, 32, "student"), (32, 128, "student"), (128, 32, "student"), (128, 128, "paper"),
                        (128, 512, "paper"), (512, 128, "paper")):
        x = torch.randn(2560, k, generator=g)
        w, b = torch.randn(n, k, generator=g) * 0.1, torch.randn(n, generator=g)
        ws = w.abs().amax(1) / 127
        wq = torch.round(w / ws[:, None]).clamp(-127, 127).to(torch.int8)
        lin = Int8Linear("bench", state, wq, ws, b, x.abs().max()[None] / 127)
        xq = torch.round(x / (x.abs().max() / 127)).clamp(-128, 127).to(torch.int8)
        med = interleaved({"fp32": lambda: torch.nn.functional.linear(x, w, b), "int_mm": lambda: torch._int_mm(xq, wq.t()),
                           "int8_layer": lambda: lin(x)}, repeats * 4)
        print(json.dumps({"bench": "linear_layer", "rows": 2560, "in": k, "out": n, "width": width,
                          **{f"{kk}_us_p50": round(1e6 * v, 1) for kk, v in med.items()},
                          "int_mm_vs_fp32": round(med["fp32"] / med["int_mm"], 2),
                          "int8_layer_vs_fp32": round(med["fp32"] / med["int8_layer"], 2), **MACHINE}), flush=True)


if __name__ == "__main__":
    main()
