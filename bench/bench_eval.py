"""Evaluation throughput on a benchmark bank: one-shot scenes/s and closed-loop scenario-seconds/s
per planner (planning, tracking and scoring together), for the teacher (eager, the reference) and
the deployable (its compiled runtime, and eagerly), one process.

    python bench/bench_eval.py --run runs/default --bank runs/default/stages/bench/out/bank \
        --scenes 256 --scenarios 16 --threads 1

Prints a Markdown table and (--json) the numbers. Every planner runs on the same scenes in one
process, one after the other per chunk (the tiers' own order), so the ratios are side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="a pipeline run directory (teacher, deployable)")
    ap.add_argument("--bank", type=Path, required=True)
    ap.add_argument("--scenes", type=int, default=256, help="one-shot scenes (the bank's first N)")
    ap.add_argument("--scenarios", type=int, default=16, help="closed-loop scenarios (the bank's first N)")
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    os.environ["SDDT_THREADS"] = str(a.threads)

    import torch

    from quant.artifact import cpu_runtime, default_planner, load_artifact, planner_config
    from teacher.train import load_model
    from toolchain.dataset.features import FeatureConfig
    from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig
    from toolchain.evaluation.bank import load_bank
    from toolchain.evaluation.baselines import SDDPlannerAdapter
    from toolchain.evaluation.tiers import TierSettings, run_closed_loop_tier, run_one_shot, shard_from_env
    from toolchain.planning.planner import Planner

    shard_from_env()                                   # applies SDDT_THREADS
    deploy, man = load_artifact(a.run / "deployable", int8_kernel="int", fp16="emulate")
    deploy.state.count_calls = False
    teacher, _ = load_model(a.run / "stages" / "teacher" / "out" / "model", kinds=("sdd-teacher",))
    pcfg = planner_config(man, "manifest")
    sch = NoiseSchedule(ScheduleConfig(**man["schedule"]))
    rt, _ = cpu_runtime(man, deploy, default_planner(deploy, man))
    planners = {"teacher (eager)": SDDPlannerAdapter(Planner(teacher, sch, pcfg)),
                "deployable (aoti)": SDDPlannerAdapter(default_planner(deploy, man, engine="aoti", runtime=rt)),
                "deployable (eager)": SDDPlannerAdapter(default_planner(deploy, man))}
    bank = load_bank(a.bank)
    bank.doc = dict(bank.doc, one_shot=bank.one_shot[:a.scenes], closed_loop=bank.closed_loop[:a.scenarios])
    fcfg = FeatureConfig(**man["features"])
    st = TierSettings(chunk=a.chunk)
    one = run_one_shot(bank, planners, fcfg, st)
    closed = run_closed_loop_tier(bank, planners, fcfg, st)
    sim_s = sum(e["steps"] for e in bank.closed_loop) / 10.0
    rows = {n: {"one_shot_scenes_per_s": round(len(bank.one_shot) / one[n]["seconds"], 2),
                "closed_loop_scenario_s_per_s": round(sim_s / closed[n]["seconds"], 3)} for n in list(planners) + ["idm"]}
    meta = {"torch": torch.__version__, "threads": a.threads, "cpu": platform.processor() or platform.machine(),
            "scenes": len(bank.one_shot), "scenarios": len(bank.closed_loop), "bank": bank.digest}
    if a.json:
        print(json.dumps({"meta": meta, "throughput": rows}, indent=2))
        return
    print(f"{meta['scenes']} one-shot scenes, {meta['scenarios']} closed-loop scenarios ({sim_s:g} scenario-s), "
          f"{a.threads} thread(s), torch {meta['torch']}\n")
    print("| planner | one-shot scenes/s | closed-loop scenario-s/s |\n|---|---:|---:|")
    for n, r in rows.items():
        print(f"| {n} | {r['one_shot_scenes_per_s']} | {r['closed_loop_scenario_s_per_s']} |")


if __name__ == "__main__":
    main()
