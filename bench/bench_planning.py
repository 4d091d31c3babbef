"""The deployable's planning call, eager vs compiled, side by side in one run (results on docs/results.md):

    python bench/bench_planning.py --artifact runs/default/deployable --teacher runs/default/stages/teacher/out/model

One thread (one CPU core), K and DDIM steps from the manifest, guidance on, val
scenes, the same noise for every engine. Engines alternate call by call so machine noise hits all
alike; medians. Compile time is reported apart: the runtime's build time (cold, recorded when it
was compiled into the cache) and its load time here (cached). Rows:
    deployable eager      the reference path (every op dispatched from Python)
    deployable aoti       the AOTInductor package `sddt export` compiled (what `--artifact` runs)
    deployable compile    torch.compile of the same four stages (optional: --compile; it compiles here)
    1 scene, and 16 scenes in one batch (per scene); teacher DDPM-1000 eager, 1 scene.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(__file__))
from bench_quant import interleaved  # noqa: E402

from quant.artifact import cpu_runtime  # noqa: E402
from quant.deployable import Deployable  # noqa: E402
from teacher.train import load_model  # noqa: E402
from toolchain.dataset.loader import DriveDataset  # noqa: E402
from toolchain.diffusion.samplers import SamplerSpec  # noqa: E402
from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig  # noqa: E402
from toolchain.planning.planner import Planner  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifact", default="runs/default/deployable")
    ap.add_argument("--teacher", default="runs/default/stages/teacher/out/model")
    ap.add_argument("--data", default=None, help="the dataset (default: the one the artifact records)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--ddpm-repeats", type=int, default=2, help="teacher DDPM-1000 calls (about 10 s each)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compile", action="store_true", help="also time torch.compile (compiles here: minutes cold)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dep = Deployable.open(a.artifact, int8_kernel="int", fp16="emulate")
    data = a.data or dep.dataset()
    model, manifest = dep.model, dep.manifest
    model.state.count_calls = False
    eager = dep.planner("eager")
    t0 = time.perf_counter()
    _, rec = cpu_runtime(manifest, model, eager)            # built (cold) or loaded (cached): its record and load time
    load_s = time.perf_counter() - t0
    planners = {"deployable eager": eager, "deployable aoti": dep.planner("aoti")}
    compile_s = None
    val = DriveDataset(data, "val")
    one = val.gather(np.arange(1))
    many = val.gather(np.arange(min(16, len(val))))
    if a.compile:
        planners["deployable compile"] = dep.planner("compile")
        t0 = time.perf_counter()
        planners["deployable compile"].plan(one, seed=0)
        planners["deployable compile"].plan(many, seed=0)
        compile_s = time.perf_counter() - t0
    res = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "threads": a.threads,
                       "torch": torch.__version__},
           "artifact": str(a.artifact), "manifest_sha256": manifest["manifest_sha256"][:16],
           "candidates": eager.cfg.num_candidates, "steps": len(manifest["timesteps"]), "guidance": eager.cfg.guidance.mode,
           "runtime": {"build_s_cold": rec.get("build_s"), "load_s_cached": round(load_s, 2), "key": rec and rec.get("sha256", "")[:16]},
           "torch_compile_s_here": None if compile_s is None else round(compile_s, 1)}
    seeds = iter(range(10**6))
    one_ms = interleaved({k: (lambda p=p: p.plan(one, seed=next(seeds))) for k, p in planners.items()}, a.repeats)
    many_ms = interleaved({k: (lambda p=p: p.plan(many, seed=next(seeds))) for k, p in planners.items()}, max(3, a.repeats // 4))
    res["one_scene_ms"] = {k: round(v * 1e3, 2) for k, v in one_ms.items()}
    res["per_scene_ms_batched"] = {k: round(v * 1e3 / many["style"].shape[0], 2) for k, v in many_ms.items()}
    res["scenes_batched"] = int(many["style"].shape[0])
    teacher, _ = load_model(a.teacher)
    from dataclasses import replace
    tcfg = replace(eager.cfg, sampler=SamplerSpec("ddpm", 1000))
    tp = Planner(teacher, NoiseSchedule(ScheduleConfig(**manifest["schedule"])), tcfg)
    ts = []
    for r in range(a.ddpm_repeats):
        t0 = time.perf_counter()
        tp.plan(one, seed=r)
        ts.append(time.perf_counter() - t0)
    res["teacher_ddpm1000_one_scene_ms"] = round(float(np.median(ts)) * 1e3, 1)
    res["ratio_teacher_ddpm_over_deployable_aoti"] = round(res["teacher_ddpm1000_one_scene_ms"] / res["one_scene_ms"]["deployable aoti"], 1)
    res["speedup_aoti_over_eager"] = {"one_scene": round(one_ms["deployable eager"] / one_ms["deployable aoti"], 2),
                                      "batched": round(many_ms["deployable eager"] / many_ms["deployable aoti"], 2)}
    if a.json:
        print(json.dumps(res, indent=2))
        return
    print(f"{res['machine']}; K = {res['candidates']}, DDIM-{res['steps']}, guidance {res['guidance']}")
    print(f"runtime: built cold in {res['runtime']['build_s_cold']} s (at export), loaded from the cache in {res['runtime']['load_s_cached']} s")
    print("| engine | 1 scene (ms) | per scene, 16 batched (ms) |\n|---|---:|---:|")
    for k in planners:
        print(f"| {k} | {res['one_scene_ms'][k]} | {res['per_scene_ms_batched'][k]} |")
    print(f"teacher DDPM-1000, 1 scene: {res['teacher_ddpm1000_one_scene_ms']} ms "
          f"({res['ratio_teacher_ddpm_over_deployable_aoti']}x the deployable's aoti call)")


if __name__ == "__main__":
    main()
