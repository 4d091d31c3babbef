"""Teacher vs student planning latency on this machine, side by side in one run (results on
docs/results.md):

    python bench/bench_student.py --teacher runs/default/stages/teacher/out/model --student runs/default/stages/distill/out/model

One planning call = encoder once + DDIM-15 denoising of K = 16 candidates with dynamic guidance,
feasibility and selection, for 1 scene and for a batch of 16 scenes. The two models alternate
call by call so that machine noise hits both alike; the ratio is of the medians.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from teacher.train import load_model
from toolchain.dataset.loader import DriveDataset
from toolchain.diffusion.samplers import SamplerSpec
from toolchain.diffusion.schedule import NoiseSchedule
from toolchain.planning.planner import Planner, PlannerConfig

MACHINE = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "torch": torch.__version__,
           "threads": torch.get_num_threads()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--teacher", default="runs/default/stages/teacher/out/model")
    ap.add_argument("--student", default="runs/default/stages/distill/out/model")
    ap.add_argument("--data", default="runs/default/stages/data/out/dataset")
    ap.add_argument("--repeats", type=int, default=20)
    a = ap.parse_args()
    torch.set_grad_enabled(False)
    models = {"teacher": load_model(a.teacher)[0], "student": load_model(a.student)[0]}
    ds = DriveDataset(a.data, "val")
    sched = NoiseSchedule()
    for scenes in (1, 16):
        b = ds.gather(np.arange(scenes))
        planners = {k: Planner(m, sched, PlannerConfig(num_candidates=16, sampler=SamplerSpec("ddim", 15))) for k, m in models.items()}
        for p in planners.values():
            p.plan(b, seed=0)
        times = {k: [] for k in planners}
        for r in range(a.repeats):
            for k, p in planners.items():
                t0 = time.perf_counter()
                p.plan(b, seed=r)
                times[k].append(time.perf_counter() - t0)
        med = {k: float(np.median(v)) for k, v in times.items()}
        print(json.dumps({"bench": "plan_latency", "sampler": "ddim", "steps": 15, "candidates": 16, "scenes": scenes,
                          **{f"{k}_ms_p50": round(1000 * v, 1) for k, v in med.items()},
                          "teacher_over_student": round(med["teacher"] / med["student"], 2), "runs": a.repeats, **MACHINE}))


if __name__ == "__main__":
    main()
