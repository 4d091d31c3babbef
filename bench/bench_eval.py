"""Evaluation throughput on a benchmark bank: one-shot scenes/s and closed-loop scenario-seconds/s
per planner (planning, tracking and scoring together), for the teacher (eager, the reference) and
the deployable (its compiled runtime, and eagerly), one process.

    python bench/bench_eval.py --run runs/default --bank runs/default/stages/bench/out/bank \
        --scenes 256 --scenarios 16 --threads 1

Prints a Markdown table and (--json) the numbers. Every planner runs on the same scenes in one
process, one after the other per chunk (the tiers' own order), so the ratios are side by side.
`--profile` adds where each tier's time goes (wall seconds per part, all planners together): the
diffusion planners' calls split into the network (input, encoder, denoising steps with guidance)
and selection, and around them reading the logs, the per-log lane tables, the feature cut, the IDM
baseline, the tracker and the scoring.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import platform
import time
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
    ap.add_argument("--profile", action="store_true", help="also time the parts of each tier")
    ap.add_argument("--teacher-aoti", action="store_true",
                    help="also the teacher through an AOTInductor runtime of its own (built here: about a minute)")
    a = ap.parse_args()
    os.environ["SDDT_THREADS"] = str(a.threads)

    import torch

    from quant.deployable import Deployable
    from teacher.train import load_model
    from toolchain.dataset.features import FeatureConfig
    from toolchain.evaluation.bank import load_bank
    from toolchain.evaluation.baselines import SDDPlannerAdapter
    from toolchain.evaluation.tiers import TierSettings, run_closed_loop_tier, run_one_shot, shard_from_env
    from toolchain.planning.planner import Planner

    shard_from_env()                                   # applies SDDT_THREADS
    dep = Deployable.open(a.run / "deployable", int8_kernel="int", fp16="emulate")
    deploy, man, pcfg, sch = dep.model, dep.manifest, dep.config, dep.schedule
    deploy.state.count_calls = False
    teacher, _ = load_model(a.run / "stages" / "teacher" / "out" / "model", kinds=("sdd-teacher",))
    planners = {"teacher (eager)": SDDPlannerAdapter(Planner(teacher, sch, pcfg)),
                "deployable (aoti)": SDDPlannerAdapter(dep.planner("aoti")),
                "deployable (eager)": SDDPlannerAdapter(dep.planner("eager"))}
    if a.teacher_aoti:
        import tempfile

        from quant.artifact import example_batch
        from toolchain.planning.runtime import B_EXAMPLE, AotiRuntime, build_runtime

        eager = Planner(teacher, sch, pcfg)
        ex = {k: v.repeat_interleave(B_EXAMPLE, 0) for k, v in example_batch(teacher.cfg).items()}
        path = Path(tempfile.mkdtemp()) / "teacher.pt2"
        build_runtime(eager, ex, path)
        planners["teacher (aoti)"] = SDDPlannerAdapter(Planner(teacher, sch, pcfg, engine="aoti", runtime=AotiRuntime(path, eager, ex)))
    bank = load_bank(a.bank)
    bank.doc = dict(bank.doc, one_shot=bank.one_shot[:a.scenes], closed_loop=bank.closed_loop[:a.scenarios])
    fcfg = FeatureConfig(**man["features"])
    st = TierSettings(chunk=a.chunk)
    parts = Parts() if a.profile else None
    t0 = time.perf_counter()
    one = run_one_shot(bank, planners, fcfg, st)
    t1 = time.perf_counter()
    one_parts = parts.take(t1 - t0) if parts else None
    closed = run_closed_loop_tier(bank, planners, fcfg, st)
    closed_parts = parts.take(time.perf_counter() - t1) if parts else None
    sim_s = sum(e["steps"] for e in bank.closed_loop) / 10.0
    rows = {n: {"one_shot_scenes_per_s": round(len(bank.one_shot) / one[n]["seconds"], 2),
                "closed_loop_scenario_s_per_s": round(sim_s / closed[n]["seconds"], 3)} for n in list(planners) + ["idm"]}
    meta = {"torch": torch.__version__, "threads": a.threads, "cpu": platform.processor() or platform.machine(),
            "scenes": len(bank.one_shot), "scenarios": len(bank.closed_loop), "bank": bank.digest}
    profile = {"one_shot": one_parts, "closed_loop": closed_parts} if parts else None
    if a.json:
        print(json.dumps({"meta": meta, "throughput": rows, **({"profile": profile} if profile else {})}, indent=2))
        return
    print(f"{meta['scenes']} one-shot scenes, {meta['scenarios']} closed-loop scenarios ({sim_s:g} scenario-s), "
          f"{a.threads} thread(s), torch {meta['torch']}\n")
    print("| planner | one-shot scenes/s | closed-loop scenario-s/s |\n|---|---:|---:|")
    for n, r in rows.items():
        print(f"| {n} | {r['one_shot_scenes_per_s']} | {r['closed_loop_scenario_s_per_s']} |")
    if profile:
        print("\n| part | one-shot s | share | closed loop s | share |\n|---|---:|---:|---:|---:|")
        for k in profile["one_shot"]:
            o, c = profile["one_shot"][k], profile["closed_loop"][k]
            print(f"| {k} | {o['s']} | {o['share']:.1%} | {c['s']} | {c['share']:.1%} |")


class Parts:
    """Wall seconds spent in the tiers' parts, by wrapping the functions that do them (none of the
    wrapped calls nests inside another, so the parts add up; the rest is `other`)."""

    def __init__(self):
        from toolchain.dataset import features
        from toolchain.evaluation import bank, baselines, closed_loop, tiers

        self.s: dict[str, float] = {}
        targets = [("read logs", bank.Bank, "log"), ("lane tables", features.SampleExtractor, "__init__"),
                   ("feature cut", features.SampleExtractor, "sample"), ("IDM baseline", baselines.IDMPlanner, "plan"),
                   ("tracker", closed_loop, "_track"),
                   ("tracker", tiers, "_track"), ("scoring", tiers, "score_trajectory"),
                   ("scoring", tiers, "route_progress"), ("scoring", tiers, "style_statistics"),
                   ("scoring", tiers, "displacement_errors")]
        for part, owner, name in targets:
            setattr(owner, name, self._timed(part, getattr(owner, name)))
        self._timed_plan(baselines.SDDPlannerAdapter)

    def _timed(self, part, fn):
        def wrapper(*args, **kw):
            t = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                self.s[part] = self.s.get(part, 0.0) + time.perf_counter() - t
        return functools.wraps(fn)(wrapper)

    def _timed_plan(self, cls):
        """The diffusion planners' calls timed per stage (the planner's own `stage` hook): input,
        encoder and denoising (with guidance) are the network; selection apart."""
        parts = self

        @contextlib.contextmanager
        def stage(name):
            t = time.perf_counter()
            yield
            part = "selection" if name == "selection" else "network"
            parts.s[part] = parts.s.get(part, 0.0) + time.perf_counter() - t

        def plan_output(obj, batch, style=None, seed: int = 0):
            b = {k: v.to(obj.device) for k, v in batch.items()}
            return obj.planner.plan(b, style=None if style is None else style.to(obj.device), seed=seed, stage=stage)
        cls.plan_output = plan_output

    def take(self, wall: float) -> dict:
        order = ("network", "selection", "read logs", "lane tables", "feature cut", "IDM baseline", "tracker", "scoring")
        got = {k: self.s.get(k, 0.0) for k in order}
        got["other"] = wall - sum(got.values())
        self.s = {}
        return {k: {"s": round(v, 2), "share": round(v / wall, 4)} for k, v in got.items()}


if __name__ == "__main__":
    main()
