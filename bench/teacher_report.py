"""What the teacher does on held-out scenes (docs/teacher.md; numbers on docs/results.md):

    python bench/teacher_report.py --model runs/teacher-default/model [--data DIR] [--scenes 240]

On every k-th scene of the val split, plans each scene in all three styles with the same noise
(DDIM-15, K = 16, dynamic guidance), then again with guidance off, and reports:
- mean planned speed per requested style (does the style separate the plans on the same scenes?);
- lane following: lateral distance of the plan's waypoints to the nearest lane centreline, beside
  the same measure for the logged expert futures;
- collision energy (section IV-C4, against the agents' predicted futures) of the selected plans
  with guidance dynamic vs off, and how often a plan comes within 2.5 m of a predicted agent;
- ADE / FDE of the plan for the scene's own style against the logged future.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from teacher.train import load_model
from toolchain.dataset.loader import DriveDataset, evenly_spaced
from toolchain.diffusion.samplers import SamplerSpec
from toolchain.diffusion.schedule import NoiseSchedule
from toolchain.logformat.topics import STYLES
from toolchain.planning.guidance import GuidanceConfig, agent_distances, collision_energy, speeds
from toolchain.planning.planner import Planner, PlannerConfig
from toolchain.planning.scene import scene_context


def lane_distance(xy: torch.Tensor, lanes: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B, F, 2) points, (B, L, P, 8) lane pieces -> (B, F) distance to the nearest centreline segment."""
    a = lanes[:, :, :-1, :2]
    b = lanes[:, :, 1:, :2]
    ab = b - a
    p = xy[:, :, None, None, :]
    t = (((p - a[:, None]) * ab[:, None]).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-6)[:, None]).clamp(0, 1)
    proj = a[:, None] + t[..., None] * ab[:, None]
    d = (p - proj).norm(dim=-1)                                   # (B, F, L, P-1)
    d = torch.where(valid[:, None, :, None], d, torch.full_like(d, 1e6))
    return d.flatten(2).amin(-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", default="runs/default/stages/data/out/dataset")
    ap.add_argument("--split", default="val")
    ap.add_argument("--scenes", type=int, default=240)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--sampler", default="ddim")
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--out", default=None, help="also write the report to this JSON file (atomically)")
    a = ap.parse_args()
    torch.set_grad_enabled(False)
    model, meta = load_model(a.model)
    ds = DriveDataset(a.data, a.split)
    idx = evenly_spaced(len(ds), a.scenes)
    sched = NoiseSchedule()
    spec = SamplerSpec(a.sampler, a.steps if a.sampler == "ddim" else 1000)
    planners = {m: Planner(model, sched, PlannerConfig(sampler=spec, guidance=GuidanceConfig(mode=m))) for m in ("dynamic", "off")}
    acc = {m: {s: {"speed": [], "ecol": [], "near": [], "lane": [], "fallback": []} for s in STYLES} for m in planners}
    own = {"ade": [], "fde": []}
    expert = {"speed": {s: [] for s in STYLES}, "lane": []}
    t0 = time.perf_counter()
    for start in range(0, len(idx), a.batch):
        b = ds.gather(idx[start:start + a.batch])
        n = b["style"].shape[0]
        gt = b["ego_future"][..., :2]
        expert["lane"] += lane_distance(gt, b["lanes"], b["lanes_valid"]).mean(1).tolist()
        for s_i, s in enumerate(STYLES):
            expert["speed"][s] += speeds(gt)[b["style"] == s_i].mean(1).tolist()
        for mode, p in planners.items():
            for s_i, s in enumerate(STYLES):
                st = torch.full((n,), s_i)
                out = p.plan(b, style=st, seed=1000 + start)
                plan = out.plan[..., :2]
                ctx = scene_context(b, st, plan.shape[1])
                r = acc[mode][s]
                r["speed"] += speeds(plan).mean(1).tolist()
                r["ecol"] += collision_energy(plan, ctx).tolist()
                r["near"] += (agent_distances(plan, ctx).flatten(1).amin(1) < 2.5).float().tolist()
                r["lane"] += lane_distance(plan, b["lanes"], b["lanes_valid"]).mean(1).tolist()
                r["fallback"] += out.fallback.float().tolist()
                if mode == "dynamic":
                    mine = b["style"] == s_i
                    err = (plan - gt).norm(dim=-1)
                    own["ade"] += err.mean(1)[mine].tolist()
                    own["fde"] += err[:, -1][mine].tolist()
    wall = time.perf_counter() - t0
    mean = lambda v: round(float(np.mean(v)), 3) if len(v) else None  # noqa: E731
    report = {
        "model": a.model, "split": a.split, "scenes": int(len(idx)), "sampler": f"{spec.kind}-{len(spec.build(sched).timesteps)}",
        "candidates": 16, "wall_s": round(wall, 1),
        "planned_speed": {m: {s: mean(acc[m][s]["speed"]) for s in STYLES} for m in acc},
        "expert_speed_logged": {s: mean(expert["speed"][s]) for s in STYLES},
        "style_order_holds": {m: bool(mean(acc[m]["aggressive"]["speed"]) > mean(acc[m]["normal"]["speed"]) > mean(acc[m]["conservative"]["speed"])) for m in acc},
        "lane_distance_m": {"plans": mean(sum((acc["dynamic"][s]["lane"] for s in STYLES), [])), "expert": mean(expert["lane"])},
        "collision_energy": {m: mean(sum((acc[m][s]["ecol"] for s in STYLES), [])) for m in acc},
        "collision_energy_by_style": {m: {s: mean(acc[m][s]["ecol"]) for s in STYLES} for m in acc},
        "near_2_5m_rate": {m: mean(sum((acc[m][s]["near"] for s in STYLES), [])) for m in acc},
        "fallback_rate": {m: mean(sum((acc[m][s]["fallback"] for s in STYLES), [])) for m in acc},
        "ade_fde_own_style": {"ade": mean(own["ade"]), "fde": mean(own["fde"])},
    }
    if a.out:
        from toolchain.atomic import write_json

        write_json(a.out, report)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
